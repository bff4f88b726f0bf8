"""The layering the package promises at run time (import-linter checks the static imports)."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import numpy as np

cv2 = __import__("pytest").importorskip("cv2")

_PROBE = """
import sys
from lifd.cli.main import main
code = main(sys.argv[1:])
loaded = sorted(m for m in sys.modules if m == "mujoco" or m.startswith(("lifd.sim", "lifd.envs")))
print("LOADED", loaded)
print("EXIT", code)
"""


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_deploy_on_a_real_robot_never_loads_the_simulator(tmp_path: Path):
    video = tmp_path / "camera.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for i in range(5):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    port = _closed_port()
    args = [
        "deploy", "--policy", "hold", "--robot", "127.0.0.1", "--camera", f"opencv:{video}",
        "--rtde-port", str(port), "--dashboard-port", str(port), "--script-port", str(port),
        "--no-gripper", "--episodes", "1", "--out", str(tmp_path / "out"), "--quiet",
    ]  # fmt: skip
    run = subprocess.run(
        [sys.executable, "-c", _PROBE, *args], capture_output=True, text=True, timeout=120
    )
    out = run.stdout + run.stderr
    assert "cannot" in out.lower() or "refused" in out.lower(), out  # it got as far as the robot
    assert "LOADED []" in out, out
