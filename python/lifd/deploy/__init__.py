"""``lifd deploy``: a trained policy (or a baseline) on the UR5e through the Rust control loop.

Design: the policy runs in this process at its own rate (5-15 Hz);
the Rust loop (`lifd.control.robot.UR5eController`) turns its timestamped end-effector
waypoints into a jerk-limited 125 Hz joint stream over RTDE. Pieces, one module each:

* `lifd.deploy.camera`: the image source (the task simulator's camera endpoint, ``sim://``,
  or an OpenCV camera, ``opencv:``), frames stamped with their capture time in host time;
* `lifd.deploy.gripper`: the gripper over a second RTDE session (registers 40);
* `lifd.deploy.timing`: Diffusion Policy's latency compensation (actions stamped from the
  observation time, late ones dropped and counted), pure;
* `lifd.deploy.policies`: checkpoint folders (checked before loading), ``hold``, and against
  the simulator ``expert`` (on a mirror of the simulator's world) and ``random``;
* `lifd.deploy.recorder`: every episode into an episode store, committed per episode;
* `lifd.deploy.options`: `DeployConfig`, the flags, checked;
* `lifd.deploy.runner`: the loop and its stop-on-every-exit-path handling;
* `lifd.deploy.report`: per-episode outcomes and the JSON summary.

The simulator side is `lifd.sim.task` (``lifd sim-robot --task``).
"""
