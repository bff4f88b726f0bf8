"""Stage 1 training: the loop runs, writes its files, resumes, and (slow) lowers every loss."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file
from train_helpers import split_options

from lifd.cli.main import main
from lifd.config import apply_overrides, preset
from lifd.layers.lora import read_lora_config
from lifd.look.encoder import LookEncoder
from lifd.train.look import synthetic_source, train_look

# A small model on small images keeps the fast tests fast; the slow test uses the tiny preset.
SMALL = ["encoder.image_size=28", "encoder.depth=4", "encoder.patch_embed_depth=1"]
SMALL += ["encoder.dpt_layers=[0,1,2,3]"]


@pytest.fixture(scope="module")
def small():
    return apply_overrides(preset("tiny"), SMALL)


def test_run_writes_weights_adapters_log_and_report(tmp_path, small):
    run = train_look(
        small,
        tmp_path,
        **split_options(steps=3, batch_size=1, views=2, checkpoint_every=2, progress=False),
    )
    assert run.steps == 3
    assert {"loss", "loss_cam", "loss_depth", "loss_pmap", "loss_track"} <= set(run.before)
    assert {"depth_abs_rel", "rotation_error_deg"} <= set(run.after)
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [2, 3]
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["before"] == run.before
    assert read_lora_config(tmp_path / "lora.safetensors").rank == small.encoder.lora_rank
    # The saved encoder loads strictly into a fresh one.
    fresh = LookEncoder(small.encoder)
    fresh.load_state_dict(load_file(tmp_path / "encoder.safetensors"), strict=True)


def test_only_adapters_and_heads_change(tmp_path, small):
    torch.manual_seed(small.train.seed)
    initial = LookEncoder(small.encoder).state_dict()
    train_look(small, tmp_path, **split_options(steps=2, batch_size=1, views=2, progress=False))
    trained = load_file(tmp_path / "encoder.safetensors")
    changed = {k for k in initial if not torch.equal(initial[k], trained[k])}
    assert any(k.startswith("lora.") for k in changed)
    assert any(k.startswith("vggt.depth_head.") for k in changed)
    assert not any(k.startswith("vggt.aggregator.") for k in changed)
    assert not any(k.startswith("lst_proj.") for k in changed)


def test_resume_after_a_crash_matches_an_uninterrupted_run(tmp_path, small):
    source = synthetic_source(small, 1, 2)

    def crashing(step):
        if step == 3:
            raise RuntimeError("killed")
        return source(step)

    kw = split_options(steps=5, batch_size=1, views=2, checkpoint_every=1, progress=False)
    with pytest.raises(RuntimeError, match="killed"):
        train_look(small, tmp_path, data=crashing, **kw)
    resumed = train_look(small, tmp_path, **kw)
    assert resumed.resumed_from == 3
    steps = [json.loads(x)["step"] for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5]
    straight = tmp_path / "straight"
    uninterrupted = train_look(small, straight, **kw)
    assert resumed.before == uninterrupted.before
    a, b = load_file(tmp_path / "encoder.safetensors"), load_file(straight / "encoder.safetensors")
    for key in a:
        torch.testing.assert_close(a[key], b[key], atol=1e-6, rtol=1e-5)


def test_cli_trains_and_prints_the_before_after_table(tmp_path, capsys):
    args = ["train", "look", "--steps", "1", "--batch-size", "1", "--views", "2", "--quiet"]
    args += ["--out", str(tmp_path)] + [x for s in SMALL for x in ("--set", s)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "depth abs-rel error" in out
    assert "camera rotation error [deg]" in out


def test_cli_rejects_bad_counts(tmp_path, capsys):
    assert main(["train", "look", "--steps", "0", "--out", str(tmp_path)]) == 2
    assert "--steps must be > 0" in capsys.readouterr().err


@pytest.mark.slow
def test_short_tiny_run_lowers_every_loss_term_on_held_out_scenes(tmp_path):
    run = train_look(
        preset("tiny"), tmp_path, **split_options(steps=40, batch_size=2, views=4, progress=False)
    )
    for key in ("loss", "loss_cam", "loss_depth", "loss_pmap", "loss_track", "depth_abs_rel"):
        assert run.after[key] < run.before[key], key
