"""Robot control: the real-time UR5e client and the RTDE facts it shares with the simulator.

* `robot`: `UR5eController` / `ControlLimits`, the Python handle on the Rust real-time loop
  (``lifd._core.RobotLoop``: RTDE session, our ``lifd_servo`` program, jerk-limited streaming).
* `rtde_wire`: a pure-Python RTDE codec (framing, payloads, field types, recipes and the
  controller's variable table), independent of the Rust codec in ``lifd._core`` so that the
  two implementations check each other.
* `registers`: the RTDE register map (servo program, gripper channel).

The simulated UR5e that speaks the same protocol is `lifd.sim`; nothing here imports MuJoCo.
"""
