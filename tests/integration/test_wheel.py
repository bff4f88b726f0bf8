"""The release wheel installs into a fresh virtual environment and works outside the checkout."""

import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_release_wheel_installs_and_runs(tmp_path):
    dist = tmp_path / "dist"
    subprocess.run(
        [sys.executable, "-m", "maturin", "build", "--release", "--out", str(dist)],
        cwd=ROOT,
        check=True,
        capture_output=True,
    )
    wheels = list(dist.glob("lifd-*.whl"))
    assert len(wheels) == 1, wheels
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    subprocess.run(
        [str(py), "-m", "pip", "install", "-q", str(wheels[0])], check=True, capture_output=True
    )
    probe = (
        "import lifd, lifd._core, numpy as np; "
        "from lifd.sci import scene_contradiction; "
        "g = np.random.default_rng(0).standard_normal((12, 4, 8)).astype(np.float32); "
        "r = scene_contradiction(g, g[:, ::-1].copy()); "
        "assert abs(r.sci) < 1e-12, r.sci; "
        "print(lifd.__file__)"
    )
    # Run from outside the checkout, so python/ cannot shadow the installed package.
    out = subprocess.run(
        [str(py), "-c", probe], cwd=tmp_path, check=True, capture_output=True, text=True
    )
    assert str(env_dir) in out.stdout
    help_text = subprocess.run(
        [str(env_dir / "bin" / "lifd"), "--help"],
        cwd=tmp_path,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    assert "demo" in help_text
