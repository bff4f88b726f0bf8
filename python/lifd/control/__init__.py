"""Robot control: the real-time UR5e controller, the RTDE wire format and the simulated UR5e.

* `robot`: `UR5eController` / `ControlLimits`, the Python handle on the Rust real-time loop
  (``lifd._core.RobotLoop``: RTDE session, our ``lifd_servo`` program, jerk-limited streaming).
* `rtde_wire`: a pure-Python RTDE codec (framing, payloads, field types, recipes and the
  controller's variable table), independent of the Rust codec in ``lifd._core`` so that the
  two implementations check each other.
* `sim_robot`: the simulated arm: MuJoCo physics, the servoj reference filter, joint moves,
  UR5e kinematics in plain floats.
* `sim_state`, `sim_controller`: the controller tick (modes, safety, registers, program,
  deterministic clock) and the `Snapshot` every recipe is packed from.
* `sim_programs`: emulators of the URScript programs clients upload (our ``lifd_servo``
  program and ur_rtde's ``rtde_control`` script) and the script-port parser.
* `sim_rtde`, `sim_dashboard`, `sim_server`: the network face: RTDE on 30004, dashboard on
  29999, script ingest on 30001-30003, fault injection. ``lifd sim-robot`` runs it.
"""
