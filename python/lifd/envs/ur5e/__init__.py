"""The procedural UR5e: a MuJoCo arm built from Universal Robots' published DH parameters.

`model` builds the arm, a parallel-jaw gripper, a table, a floor and a light with
`mujoco.MjSpec` (no meshes, no downloaded model), so that the MuJoCo kinematic chain *is* the
standard-DH chain of docs/design.md §7. The same arm is the robot behind the tabletop task families
and the simulated UR5e that speaks RTDE (`lifd sim-robot`).

Typical use::

    from lifd.envs.ur5e import model as ur5e

    spec = ur5e.make_spec()  # add objects and cameras here
    mj_model, handles = ur5e.build_model(spec=spec)
"""
