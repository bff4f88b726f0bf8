"""The RTDE register map lifd's client and the simulated UR5e share.

Our servo program (``lifd_servo``, uploaded by the Rust loop) owns the registers from
`SERVO_REGISTER_BASE` on (ten inputs, three outputs; `lifd.sim.programs` has the protocol).
The gripper is a separate channel of double registers: the client writes the wanted opening in
[0, 1] (0 shut, 1 fully open, the action's unit) to `GRIPPER_INPUT` and reads the measured
opening, same unit, from `GRIPPER_OUTPUT`. The simulator drives its jaws from them; on a real
UR5e a URScript thread must forward them to the gripper (not part of lifd).
"""

from __future__ import annotations

__all__ = ["GRIPPER_INPUT", "GRIPPER_OUTPUT", "GRIPPER_REGISTER", "SERVO_REGISTER_BASE"]

SERVO_REGISTER_BASE = 24
"""First RTDE register of the ``lifd_servo`` protocol (the default base)."""
GRIPPER_REGISTER = 40
"""RTDE register number of the gripper channel (input: command, output: measurement); it does
not meet the servo program's registers with the default base."""
GRIPPER_INPUT = f"input_double_register_{GRIPPER_REGISTER}"
"""The commanded gripper opening in [0, 1] (an RTDE input field)."""
GRIPPER_OUTPUT = f"output_double_register_{GRIPPER_REGISTER}"
"""The measured gripper opening in [0, 1] (an RTDE output field)."""
