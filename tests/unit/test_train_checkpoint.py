"""Training checkpoints: atomic, resumable, and never half-visible."""

from __future__ import annotations

import json

import pytest
import torch

from lifd.errors import CheckpointError
from lifd.train import checkpoint as ckpt_mod
from lifd.train.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint


def _save(run, step, value=1.0, **kw):
    model = {"w": torch.full((2, 3), value), "b": torch.arange(3.0)}
    optim = {
        "optimizer": {"state": {}, "param_groups": [{"lr": 0.1}]},
        "rng": torch.get_rng_state(),
    }
    return save_checkpoint(run, step, model, optim, {"loss": value}, **kw)


def test_round_trip(tmp_path):
    path = _save(tmp_path, 10, 2.5)
    assert latest_checkpoint(tmp_path) == path
    ck = load_checkpoint(path)
    assert ck.step == 10
    assert ck.state["loss"] == 2.5
    assert torch.equal(ck.model["w"], torch.full((2, 3), 2.5))
    assert ck.optim["optimizer"]["param_groups"][0]["lr"] == 0.1
    assert torch.equal(ck.optim["rng"], torch.get_rng_state())


def test_only_the_newest_keep_checkpoints_survive(tmp_path):
    for step in (1, 2, 3, 4):
        _save(tmp_path, step, keep=2)
    names = sorted(p.name for p in tmp_path.glob("ckpt-*"))
    assert names == ["ckpt-00000003", "ckpt-00000004"]
    assert latest_checkpoint(tmp_path).name == "ckpt-00000004"


def test_a_crash_while_writing_leaves_the_previous_checkpoint_live(tmp_path, monkeypatch):
    good = _save(tmp_path, 5, 1.0)

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(ckpt_mod.torch, "save", boom)
    with pytest.raises(OSError, match="disk full"):
        _save(tmp_path, 6, 9.0)
    assert latest_checkpoint(tmp_path) == good
    assert load_checkpoint(good).state["loss"] == 1.0
    assert not (tmp_path / "ckpt-00000006").exists()


def test_no_checkpoint_and_a_dangling_pointer_mean_none(tmp_path):
    assert latest_checkpoint(tmp_path) is None
    (tmp_path / "latest").write_text("ckpt-00000099")
    assert latest_checkpoint(tmp_path) is None


def test_damaged_checkpoint_raises_checkpoint_error(tmp_path):
    path = _save(tmp_path, 1)
    (path / "model.safetensors").write_bytes(b"\x00" * 16)
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_checkpoint(path)


def test_state_json_is_readable_by_hand(tmp_path):
    path = _save(tmp_path, 3, 0.5)
    assert json.loads((path / "state.json").read_text()) == {"step": 3, "loss": 0.5}
