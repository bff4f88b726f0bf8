"""Stage 2 training: the loop runs on cached views, writes its files, resumes, reports."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from lifd.cli.main import main
from lifd.config import apply_overrides, preset
from lifd.look.teacher import Teacher
from lifd.train.options import RunOptions
from lifd.train.teacher import train_teacher

ONE_STEP = RunOptions(steps=1, progress=False)

SMALL = ["encoder.image_size=28", "encoder.depth=4", "encoder.patch_embed_depth=1"]
SMALL += ["encoder.dpt_layers=[0,1,2,3]", "teacher.view_names=[front,top,left]"]


@pytest.fixture(scope="module")
def small():
    return apply_overrides(preset("tiny"), SMALL)


def pools(cfg, seed=0):
    g = torch.Generator().manual_seed(seed)
    scene = torch.randn(24, 1, 4, cfg.d, generator=g)
    views = scene + 0.3 * torch.randn(24, cfg.teacher.num_views, 4, cfg.d, generator=g)
    return views[:16], [views[16:]]


def test_run_lowers_disagreement_and_writes_its_files(tmp_path, small):
    pool, held = pools(small)
    run = train_teacher(
        small,
        tmp_path,
        pool=pool,
        held_out_pool=held,
        options=RunOptions(steps=30, batch_size=8, checkpoint_every=10, progress=False),
    )
    assert run.after["disagreement"] < run.before["disagreement"]
    assert run.after["effective_rank"] > 2
    teacher = Teacher(small.teacher, small.d)
    teacher.load_state_dict(load_file(tmp_path / "teacher.safetensors"), strict=True)
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["after"] == run.after
    steps = [json.loads(x)["step"] for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert steps == [10, 20, 30]


def test_resume_after_a_crash_matches_an_uninterrupted_run(tmp_path, small, monkeypatch):
    pool, held = pools(small)
    kw = {
        "pool": pool,
        "held_out_pool": held,
        "options": RunOptions(steps=6, batch_size=4, checkpoint_every=1, progress=False),
    }
    calls = {"n": 0}
    real = Teacher.update_target

    def crash_at_four(self, beta):
        calls["n"] += 1
        if calls["n"] == 4:
            raise RuntimeError("killed")
        real(self, beta)

    monkeypatch.setattr(Teacher, "update_target", crash_at_four)
    with pytest.raises(RuntimeError, match="killed"):
        train_teacher(small, tmp_path / "a", **kw)
    monkeypatch.setattr(Teacher, "update_target", real)
    resumed = train_teacher(small, tmp_path / "a", **kw)
    assert resumed.resumed_from == 3
    straight = train_teacher(small, tmp_path / "b", **kw)
    assert resumed.after == pytest.approx(straight.after, rel=1e-5)
    a = load_file(tmp_path / "a" / "teacher.safetensors")
    b = load_file(tmp_path / "b" / "teacher.safetensors")
    for key in a:
        torch.testing.assert_close(a[key], b[key], atol=1e-6, rtol=1e-5)


def test_cli_encodes_procedural_scenes_and_prints_the_table(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no runs/look-tiny/ here: the teacher reads an unadapted E
    args = ["train", "teacher", "--steps", "2", "--batch-size", "2", "--quiet", "--fresh"]
    args += ["--out", str(tmp_path / "t")] + [x for s in SMALL for x in ("--set", s)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "unadapted E" in out
    assert "two-subset disagreement" in out


@pytest.mark.parametrize("content", [b"", b"not a safetensors file at all", b"\xff" * 64])
def test_a_garbage_encoder_file_is_a_checkpoint_error_naming_it(tmp_path, small, content):
    from lifd.errors import CheckpointError

    bad = tmp_path / "encoder.safetensors"
    bad.write_bytes(content)
    with pytest.raises(CheckpointError, match=r"encoder\.safetensors"):
        train_teacher(small, tmp_path / "run", encoder_path=bad, options=ONE_STEP)


def test_an_encoder_file_of_another_config_is_a_checkpoint_error(tmp_path, small):
    from safetensors.torch import save_file

    from lifd.errors import CheckpointError

    other = tmp_path / "encoder.safetensors"
    save_file({"patch_embed.weight": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="does not fit the encoder"):
        train_teacher(small, tmp_path / "run", encoder_path=other, options=ONE_STEP)
