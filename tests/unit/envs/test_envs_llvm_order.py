"""Rendering and then training in one process must not crash (Mesa's LLVM vs Triton's)."""

from __future__ import annotations

import os
import subprocess
import sys

SCRIPT = """
import lifd.envs  # must come first: it loads Triton before any GL context exists
import mujoco, torch
m = mujoco.MjModel.from_xml_string(
    "<mujoco><worldbody><light pos='0 0 3'/><geom type='box' size='.1 .1 .1'/></worldbody></mujoco>"
)
d = mujoco.MjData(m)
r = mujoco.Renderer(m, 32, 32)
mujoco.mj_forward(m, d)
r.update_scene(d)
first = r.render().mean()
torch.optim.AdamW([torch.nn.Parameter(torch.zeros(3))])  # imports torch._dynamo -> triton
r.update_scene(d)
assert r.render().mean() == first
r.close()
print("ok")
"""


def test_render_then_optimiser_in_one_process():
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().endswith("ok")
