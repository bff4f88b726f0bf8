"""The simulated UR5e: a MuJoCo arm behind a controller that speaks RTDE (`lifd sim-robot`).

Layers, each importing only those above it in this list:

* `robot`: the arm: MuJoCo physics, the servoj reference filter, joint moves;
* `state`: controller modes, safety bits and the `Snapshot` every RTDE recipe is packed from;
* `controller`: the tick thread (modes, safety, registers, the running `Program`, a
  deterministic clock); `programs`: emulators of the URScript programs clients upload;
* `faults`, `timing`: fault-injection switches and the optional per-package timing record;
* `rtde`, `dashboard`: one RTDE session per connection, the dashboard's text commands;
* `server`: `SimServer`, the network face (RTDE 30004, dashboard 29999, script 30001-30003);
* `task`, `camera`: a tabletop task whose arm is the controller's arm, and its camera endpoint;
* `app`: `TaskSimulator`, the composition root of a task simulator.

The register map shared with the real client is `lifd.control.registers`; the wire format is
`lifd.control.rtde_wire`. Nothing under `lifd.control` imports this package.
"""
