"""`lifd deploy` end to end against the task simulator (`lifd sim-robot --task OM`).

The simulator runs as a subprocess on OS-chosen ports (``--free-ports``); `lifd deploy` runs as
a subprocess too (the command a user types) or in-process where a test needs its own policy.
Checks: the arm moves and the task is judged from the simulator's camera endpoint, every
episode lands in the store with its timing, and bad input (a policy's NaN, an unreachable
robot, a wrong checkpoint) gives a clear error, a still arm and no lost episode. The slow test
is the deployment's acceptance check at small scale: the same episodes through `lifd deploy`
and `lifd eval`.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from lifd.data.store import EpisodeStore
from lifd.deploy.camera import SimCamera
from lifd.deploy.runner import DeployConfig, deploy
from lifd.errors import NonFiniteError
from lifd.eval.seeds import episode_seed

pytestmark = pytest.mark.robot

HOST = "127.0.0.1"
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
TOLERANT = "50"
"""Silence-fault threshold [periods]: the simulator is a Python process on a shared machine."""


class TaskSim:
    """``lifd sim-robot --task OM`` on free ports."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "lifd.cli.sim_robot_cmd",
                "--free-ports",
                "--frequency",
                "125",
                "--task",
                "OM",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=ENV,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        m = re.search(r"rtde (\d+) dashboard (\d+) script ([\d ]+) camera (\d+)", line)
        if m is None:
            self.stop()
            pytest.fail(f"the task simulator did not start: {line!r}")
        self.rtde, self.dashboard = int(m[1]), int(m[2])
        self.script, self.camera = int(m[3].split()[-1]), int(m[4])

    def ports(self) -> list[str]:
        return [
            "--rtde-port",
            str(self.rtde),
            "--dashboard-port",
            str(self.dashboard),
            "--script-port",
            str(self.script),
            "--camera",
            f"sim://{HOST}:{self.camera}",
            "--silence-fault",
            TOLERANT,
        ]

    def config(self, out: Path, **kw) -> DeployConfig:
        return DeployConfig(
            camera=f"sim://{HOST}:{self.camera}",
            rtde_port=self.rtde,
            dashboard_port=self.dashboard,
            script_port=self.script,
            silence_fault=float(TOLERANT),
            out=str(out),
            progress=False,
            **kw,
        )

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()


@pytest.fixture(scope="module")
def sim() -> Iterator[TaskSim]:
    s = TaskSim()
    yield s
    s.stop()


def run_deploy(sim: TaskSim, out: Path, *args: str, timeout: float = 240) -> tuple[int, str, str]:
    cmd = [sys.executable, "-m", "lifd.cli.main", "deploy", *sim.ports(), "--quiet"]
    cmd += ["--out", str(out), *args]
    p = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=timeout, check=False)
    return p.returncode, p.stdout, p.stderr


@pytest.fixture(scope="module")
def expert_run(sim, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("deploy") / "expert"
    code, stdout, stderr = run_deploy(sim, out, "--policy", "expert", "--episodes", "2")
    assert code == 0, stderr
    return out, json.loads(stdout)


def test_expert_moves_the_arm_and_episodes_are_recorded_and_judged(expert_run):
    out, summary = expert_run
    assert summary["episodes"] == 2
    assert json.loads((out / "deploy.json").read_text()) == summary
    store = EpisodeStore.open(out / "episodes")
    assert len(store) == 2
    for i, ep in enumerate(store):
        meta = ep.meta
        assert meta["seed"] == episode_seed(0, "OM", i)
        assert meta["success"] == summary["per_episode"][i]["success"]
        assert meta["outcome"] in ("success", "failed", "step_limit")
        tcp = ep["proprio"][:, 6:9]
        assert np.linalg.norm(tcp - tcp[0], axis=1).max() > 0.05  # it reached for the block
        assert ep["rgb"].shape[1:] == (112, 112, 3)
        cap, send, due = ep["capture_time"], ep["send_time"], ep["target_time"]
        assert np.all(np.diff(cap) > 0)
        assert np.all(send > cap)
        assert np.all(due > send)
        gripper = ep["proprio"][:, 12]
        assert gripper.min() < 0.5 < gripper.max()  # it closed on the block over register 40
    # The summary's rate is the episodes' own judgement. Not asserted here: that the mirrored
    # expert solves both. In the full robot tier on a quiet machine it once ran out of its 300
    # steps after grasping; the slow deploy-vs-eval test compares the rates.
    per_episode = [bool(e["success"]) for e in summary["per_episode"]]
    assert summary["success"]["mean"] == pytest.approx(sum(per_episode) / len(per_episode))
    assert summary["scheduling"]["steps"] == sum(len(ep["action"]) for ep in store)
    assert summary["per_episode"][0]["loop"]["ticks"] > 0


class MovesThenNaN:
    """Steps the TCP 1 cm down per step, then answers NaN at step ``bad``."""

    def __init__(self, bad: int) -> None:
        self.bad = bad
        self.step = 0
        self.start: np.ndarray | None = None

    def reset(self, instruction=None) -> None:
        self.step = 0
        self.start = None

    def act(self, obs) -> np.ndarray:
        if self.start is None:
            self.start = np.asarray(obs["proprio"][6:13], np.float64).copy()
        self.step += 1
        if self.step > self.bad:
            return np.full(7, np.nan)
        a = self.start.copy()
        a[2] -= 0.01 * self.step
        return a


def arm_q(sim: TaskSim) -> np.ndarray:
    cam = SimCamera(HOST, sim.camera)
    try:
        return np.asarray(cam.read(0.0).scene["qpos"][:6])
    finally:
        cam.close()


def test_a_nan_action_stops_the_arm_and_keeps_what_was_recorded(sim, tmp_path):
    policy = MovesThenNaN(bad=3)
    cfg = sim.config(tmp_path / "nan", policy="moves-then-nan", episodes=3, max_steps=8)
    # episode 0 ends at step 3 with NaN: the run stops there
    result = deploy(cfg, policy=policy)
    assert isinstance(result.error, NonFiniteError)
    assert "step 3" in str(result.error)
    assert result.summary["error"].startswith("NonFiniteError")
    store = EpisodeStore.open(tmp_path / "nan" / "episodes")
    assert len(store) == 1  # the cut episode, its 3 good steps
    assert store.meta(0)["outcome"] == "error"
    assert "non-finite" in store.meta(0)["error"]
    assert len(store.episode(0)["action"]) == 3
    # the arm holds still afterwards
    q0 = arm_q(sim)
    time.sleep(0.5)
    assert np.abs(arm_q(sim) - q0).max() < 1e-3


def test_unreachable_robot_and_wrong_checkpoint_lose_nothing(sim, expert_run, tmp_path):
    out = tmp_path / "again"
    shutil.copytree(expert_run[0], out)
    with socket.socket() as s:
        s.bind((HOST, 0))
        dead = s.getsockname()[1]
    code, _, err = run_deploy(sim, out, "--policy", "hold", "--rtde-port", str(dead))
    assert code == 2
    assert f"robot at {HOST} (RTDE port {dead}" in err
    assert "cannot be reached" in err
    ckpt = tmp_path / "mw"
    ckpt.mkdir()
    (ckpt / "lifd_checkpoint.json").write_text(
        json.dumps({"format": "lifd.model", "format_version": 1, "preset": "tiny",
                    "action_dim": 4, "proprio_dim": 13})
    )  # fmt: skip
    code, _, err = run_deploy(sim, out, "--policy", str(ckpt))
    assert code == 2
    assert "action_dim = 4" in err
    assert len(EpisodeStore.open(out / "episodes")) == 2  # the earlier run's episodes


@pytest.mark.slow
def test_deploy_and_eval_agree_within_their_standard_errors(sim, tmp_path):
    """Deployment agrees with evaluation, with the scripted expert (no trained policy needed).

    Same task (OM), same 6 episodes (base seed 0, rollouts 0-5), once through the simulator,
    the Rust loop and RTDE, once through ``lifd eval``'s environment stepping.
    """
    n = "6"
    code, stdout, stderr = run_deploy(
        sim, tmp_path / "dep", "--policy", "expert", "--episodes", n, timeout=580
    )
    assert code == 0, stderr
    dep = json.loads(stdout)["success"]
    p = subprocess.run(
        [sys.executable, "-m", "lifd.cli.main", "eval", "--policy", "expert", "--baselines",
         "none", "--tasks", "OM", "--seeds", "1", "--rollouts", n, "--quiet", "--no-record",
         "--videos", "0", "--out", str(tmp_path / "eval")],
        capture_output=True, text=True, env=ENV, timeout=580, check=False,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    report = json.loads((tmp_path / "eval" / "eval.json").read_text())
    (group,) = [g for g in report["groups"] if g["method"] == "expert"]
    ev = group["tasks"]["OM"]["success"]
    se = (dep["se"] or 0.0) + (ev["se"] or 0.0)
    assert abs(dep["mean"] - ev["mean"]) <= se + 1e-9, (dep, ev)
    # the very same episodes: eval's reset seeds are deploy's
    seeds = [r["episode_seed"] for r in report["rollouts"]]
    assert seeds == [episode_seed(0, "OM", i) for i in range(int(n))]


@pytest.mark.slow
def test_a_checkpoint_runs_through_deploy(sim, tmp_path):
    """An (untrained) tiny checkpoint goes the whole way: checks, warm-up, steps, recording."""
    torch = pytest.importorskip("torch")
    from lifd.config import preset
    from lifd.model import LifdModel

    torch.manual_seed(0)
    LifdModel(preset("tiny")).save(tmp_path / "ckpt")
    out = tmp_path / "dep"
    code, _, err = run_deploy(sim, out, "--policy", str(tmp_path / "ckpt"), "--preset", "base")
    assert code == 2
    assert "preset 'tiny'" in err
    code, stdout, err = run_deploy(
        sim, out, "--policy", str(tmp_path / "ckpt"), "--preset", "tiny", "--steps", "2",
        "--max-steps", "3", "--resolution", "96", timeout=580,
    )  # fmt: skip
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["per_episode"][0]["steps"] == 3
    ep = EpisodeStore.open(out / "episodes").episode(0)
    assert ep["rgb"].shape == (3, 96, 96, 3)
    assert np.isfinite(ep["action"]).all()


def test_the_loop_reads_the_gripper_opening_from_its_register(sim):
    from lifd.control.registers import GRIPPER_REGISTER
    from lifd.control.robot import UR5eController
    from lifd.deploy.gripper import RtdeGripper

    kw = {
        "rtde_port": sim.rtde,
        "script_port": sim.script,
        "dashboard_port": sim.dashboard,
        "silence_fault": float(TOLERANT),
    }
    with UR5eController(HOST, **kw) as robot:
        assert robot.state().gripper is None
    with UR5eController(HOST, gripper_register=GRIPPER_REGISTER, **kw) as robot:
        gripper = RtdeGripper(HOST, sim.rtde)
        try:
            start = robot.state().gripper
            assert start is not None
            assert start == pytest.approx(gripper.opening(), abs=0.05)
            target = 0.0 if start > 0.5 else 1.0
            gripper.command(target)
            deadline = time.monotonic() + 10.0
            while abs(robot.state().gripper - target) > 0.1 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert robot.state().gripper == pytest.approx(target, abs=0.1)
            assert robot.state().gripper == pytest.approx(gripper.opening(), abs=0.05)
            gripper.command(start)  # as the other tests found it
            deadline = time.monotonic() + 10.0
            while abs(robot.state().gripper - start) > 0.1 and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            gripper.close()
        history = robot.history()
        assert np.isfinite(history["gripper"]).all()
        assert history["gripper"].min() < 0.5 < history["gripper"].max()
