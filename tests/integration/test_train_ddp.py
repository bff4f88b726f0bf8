"""DDP under torchrun: two gloo processes train with averaged gradients, rank 0 writes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from lifd.train.fixture import synthetic_demo_store

pytestmark = pytest.mark.slow

WORKER = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path

    import torch

    from lifd.config import apply_overrides, preset
    from lifd.train.distributed import all_equal, init_from_env, shutdown
    from lifd.train.fixture import SMALL_OVERRIDES
    from lifd.train.imagine import train_imagine
    from lifd.train.options import RunOptions, StoreOptions
    from lifd.train.parts import fresh_imagine

    store, out = sys.argv[1], Path(sys.argv[2])
    cfg = apply_overrides(preset("tiny"), list(SMALL_OVERRIDES))
    where = init_from_env(device="cpu")
    run = train_imagine(
        cfg, store, out / "run",
        options=RunOptions(
            steps=3, batch_size=2, checkpoint_every=1, progress=False, where=where, evaluate=False
        ),
        demos=StoreOptions(window=3, language="hashed"),
    )
    assert run.model is not None
    flat = torch.cat([p.detach().reshape(-1) for p in run.model.parameters()])
    same = all_equal(flat, where)  # this rank's own replica against the other's
    start = fresh_imagine(cfg)
    moved = not torch.equal(flat, torch.cat([p.reshape(-1) for p in start.parameters()]))
    (out / f"rank{where.rank}.json").write_text(
        json.dumps({"rank": where.rank, "world": where.world, "equal": same, "moved": moved})
    )
    shutdown()
    """
)


def torchrun(tmp_path, source: str, *args: object) -> None:
    """Run ``source`` as a script in two gloo processes under torchrun; fail with its stderr."""
    script = tmp_path / "worker.py"
    script.write_text(source)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    done = subprocess.run(
        [*cmd, str(script), *map(str, args)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-4000:]


def test_two_gloo_processes_stay_in_step_and_only_rank_zero_writes(tmp_path):
    store = synthetic_demo_store(tmp_path / "demos", episodes=4, steps=6)
    torchrun(tmp_path, WORKER, store, tmp_path)
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["world"] for r in ranks] == [2, 2]
    assert all(r["equal"] for r in ranks)  # DDP kept both replicas identical
    assert all(r["moved"] for r in ranks)  # and they trained
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["world_size"] == 2
    rows = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in rows] == [1, 2, 3]  # one writer, no duplicates


STAGED = textwrap.dedent(
    """
    import sys

    from lifd.config import apply_overrides, preset
    from lifd.train.distributed import init_from_env, shutdown
    from lifd.train.fixture import SMALL_OVERRIDES
    from lifd.train.joint import train_joint
    from lifd.train.options import RunOptions, StoreOptions
    from lifd.train.staged import train_staged

    cfg = apply_overrides(preset("tiny"), list(SMALL_OVERRIDES))
    where = init_from_env(device="cpu")
    options = RunOptions(steps=3, batch_size=2, progress=False, where=where)
    demos = StoreOptions(window=3, language="hashed")
    train_staged(cfg, sys.argv[1], sys.argv[2], look_steps=0, options=options, demos=demos)
    train_joint(
        cfg, sys.argv[1], sys.argv[2] + "-joint", options=options,
        demos=StoreOptions(window=3, language="hashed", cache_dir=sys.argv[2] + "/cache"),
    )
    shutdown()
    """
)


def test_staged_and_joint_under_torchrun_train_their_recurrent_stages_on_both_ranks(tmp_path):
    store = synthetic_demo_store(tmp_path / "demos", episodes=4, steps=6)
    torchrun(tmp_path, STAGED, store, tmp_path / "run")
    run = tmp_path / "run"
    # The teacher runs on rank 0 alone; Imagine, the policy and FiLM-only's policy (which trains
    # its Imagine through the policy's loss) on both.
    for stage in ("imagine", "policy", "policy-film-only"):
        assert json.loads((run / stage / "report.json").read_text())["world_size"] == 2, stage
    report = json.loads((run / "report.json").read_text())
    assert set(report["sci"]) == {"untrained", "statistics_only", "film_only", "trained"}
    assert (run / "policy-film-only" / "imagine.safetensors").is_file()
    joint = json.loads((tmp_path / "run-joint" / "report.json").read_text())
    assert joint["world_size"] == 2
    assert (tmp_path / "run-joint" / "model" / "model.safetensors").is_file()
