"""The UR5e controller's Python API without a robot: limits, target checks, connection errors."""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest

from lifd import _core
from lifd.control.robot import (
    ControlLimits,
    RobotConnectionError,
    UR5eController,
    resolve_target,
)
from lifd.errors import ConfigError, InvalidInputError, NonFiniteError, ShapeError

HOME = np.array([0.0, -1.2, 1.4, -1.8, -1.5708, 0.3])
TCP = (0.0, 0.0, 0.12, 0.0, 0.0, 0.0)


def _tcp_pose(q: np.ndarray) -> np.ndarray:
    """The flange pose moved 0.12 m along the tool z axis (the simulator's TCP)."""
    from scipy.spatial.transform import Rotation

    flange = np.asarray(_core.ur5e_forward(list(q)))
    rot = Rotation.from_rotvec(flange[3:])
    pos = flange[:3] + rot.apply([0.0, 0.0, 0.12])
    return np.concatenate([pos, flange[3:]])


def test_default_limits_are_the_ur5e_values():
    lim = ControlLimits()
    assert lim.velocity == (math.pi,) * 6
    assert lim.acceleration == (math.pi,) * 6
    assert lim.jerk == (10 * math.pi,) * 6
    assert lim.position_min == (-2 * math.pi,) * 6
    assert lim.position_max == (2 * math.pi,) * 6
    assert len(lim.workspace_min) == len(lim.workspace_max) == 3


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"velocity": -1.0}, ConfigError, "velocity"),
        ({"jerk": [1, 2, 3]}, ShapeError, r"jerk .*\(6,\)"),
        ({"acceleration": [1.0, 1.0, 1.0, math.nan, 1.0, 1.0]}, NonFiniteError, "acceleration"),
        ({"position_min": 1.0, "position_max": 0.5}, ConfigError, "joint 0"),
        ({"workspace_min": (0, 0, 1), "workspace_max": (1, 1, 1)}, ConfigError, "axis 2"),
        ({"command_timeout": 0.0}, ConfigError, "command_timeout"),
    ],
)
def test_bad_limits_raise_clear_errors(kwargs, error, match):
    with pytest.raises(error, match=match):
        ControlLimits(**kwargs)


def test_tcp_target_resolves_to_the_nearest_joints():
    pose = _tcp_pose(HOME)
    q = resolve_target(pose, "tcp", q_seed=HOME + 0.01, tcp_offset=TCP)
    np.testing.assert_allclose(q, HOME, atol=1e-9)
    # Without the TCP offset the same pose needs other joints.
    other = resolve_target(pose, "tcp", q_seed=HOME)
    assert np.max(np.abs(other - HOME)) > 1e-3


def test_joint_target_passes_through():
    q = resolve_target(HOME, "joint", q_seed=HOME)
    np.testing.assert_array_equal(q, HOME)


@pytest.mark.parametrize(
    ("target", "frame", "error", "match"),
    [
        ([0.3, 0.0, 0.3, math.nan, 0.0, 0.0], "tcp", NonFiniteError, "element 3"),
        ([0.3, 0.0, 0.3, 0.0, math.inf, 0.0], "joint", NonFiniteError, "element 4"),
        ([0.3, 0.0, 0.3], "tcp", ShapeError, r"\(6,\)"),
        (np.zeros((2, 6)), "joint", ShapeError, r"\(6,\)"),
        ([0.85, 0.0, 0.9, 0.0, 3.1, 0.0], "tcp", InvalidInputError, "unreachable"),
        ([0.3, 0.0, -0.5, 0.0, 3.1, 0.0], "tcp", InvalidInputError, "workspace"),
        ([0.0, -1.2, 7.0, -1.8, -1.5, 0.0], "joint", InvalidInputError, "joint 2"),
        ([0.3, 0.0, 0.3, 0.0, 3.1, 0.0], "base", InvalidInputError, "frame"),
    ],
)
def test_bad_targets_raise_clear_errors(target, frame, error, match):
    with pytest.raises(error, match=match):
        resolve_target(target, frame, q_seed=HOME)


def test_workspace_box_applies_to_joint_targets():
    small = ControlLimits(workspace_min=(-0.1, -0.1, 0.0), workspace_max=(0.1, 0.1, 0.2))
    with pytest.raises(InvalidInputError, match="workspace box"):
        resolve_target(HOME, "joint", q_seed=HOME, limits=small)


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_unreachable_controller_raises_connection_error():
    port = _closed_port()
    with pytest.raises(RobotConnectionError, match=f"127.0.0.1:{port}"):
        UR5eController("127.0.0.1", rtde_port=port, connect_timeout=0.5)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"frequency": 1000.0}, "frequency"),
        ({"lookahead": 0.5}, "lookahead"),
        ({"gain": 10.0}, "gain"),
        ({"register_base": 40}, "register base"),
        ({"gripper_register": 48}, "gripper_register must be an output double register"),
        ({"gripper_register": True}, "gripper_register must be an output double register"),
        ({"gripper_register": 2.0}, "gripper_register must be an output double register"),
        # The servo program writes its echo time to output double register 24 (the base).
        ({"gripper_register": 24}, r"does not write \(output_double_register_24\), got 24"),
    ],
)
def test_bad_controller_parameters_fail_before_connecting(kwargs, match):
    # The port is closed: a connection attempt would raise RobotConnectionError instead.
    with pytest.raises(InvalidInputError, match=match):
        UR5eController("127.0.0.1", rtde_port=_closed_port(), **kwargs)


@pytest.mark.parametrize("bad", [0, 100, -1, 1.5, "10", True, 50.0])
def test_bad_rt_priority_raises_a_clear_error(bad):
    with pytest.raises(ConfigError, match="rt_priority must be an int SCHED_FIFO priority"):
        ControlLimits(rt_priority=bad)


def test_rt_priority_is_kept_as_a_plain_int():
    assert ControlLimits().rt_priority is None
    for p in (1, 99, np.int64(40)):
        lim = ControlLimits(rt_priority=p)
        assert lim.rt_priority == int(p)
        assert type(lim.rt_priority) is int


@pytest.mark.parametrize("bad", [0, 100])
def test_native_loop_checks_rt_priority_before_connecting(bad):
    # Bypasses the Python check: the Rust validation must refuse it (not a connection error).
    lim = ControlLimits().as_arrays()
    with pytest.raises(InvalidInputError, match=f"rt_priority .*got {bad}"):
        _core.RobotLoop(
            "127.0.0.1",
            125.0,
            *(list(lim[k]) for k in ("position_min", "position_max", "velocity")),
            *(list(lim[k]) for k in ("acceleration", "jerk", "workspace_min", "workspace_max")),
            rtde_port=_closed_port(),
            rt_priority=bad,
        )


_CONNECT_AT_PRIORITY = """
import sys
from lifd.control.robot import ControlLimits, UR5eController
from lifd.errors import RobotConnectionError
try:
    UR5eController("127.0.0.1", rtde_port=int(sys.argv[1]), connect_timeout=0.5,
                   limits=ControlLimits(rt_priority=20))
except RobotConnectionError as e:
    print(e)
"""


def test_refused_rt_priority_names_the_missing_capability():
    # A child without CAP_SYS_NICE and with an rtprio limit of 0 cannot get SCHED_FIFO: it
    # must fail with the capability named, before trying the (closed) port.
    import resource
    import shutil
    import subprocess
    import sys

    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("setpriv (util-linux) is needed to drop CAP_SYS_NICE")

    def no_rtprio() -> None:
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))

    port = _closed_port()
    cmd = [setpriv, "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice"]
    out = subprocess.run(
        [*cmd, sys.executable, "-c", _CONNECT_AT_PRIORITY, str(port)],
        capture_output=True,
        text=True,
        timeout=60,
        preexec_fn=no_rtprio,
        check=False,
    )
    if out.returncode != 0 and "setpriv" in out.stderr:
        pytest.skip(f"setpriv cannot drop capabilities here: {out.stderr.strip()}")
    assert out.returncode == 0, out.stderr
    assert "SCHED_FIFO priority 20" in out.stdout, out.stdout
    assert "CAP_SYS_NICE" in out.stdout, out.stdout
    assert "ulimit -r 20" in out.stdout, out.stdout
    assert f":{port}" not in out.stdout, out.stdout
