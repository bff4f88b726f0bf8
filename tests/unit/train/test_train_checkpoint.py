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


class _NotAllowed:
    """A class torch's weights-only unpickler refuses to build."""


def test_unsafe_optim_file_is_refused_by_name(tmp_path):
    path = _save(tmp_path, 3)
    torch.save({"optimizer": _NotAllowed()}, path / "optim.pt")
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    message = str(info.value)
    assert str(path / "optim.pt") in message
    assert "unsafe" in message
    assert "weights_only=False" not in message


def test_garbage_parts_are_checkpoint_errors(tmp_path):
    path = _save(tmp_path, 3)
    (path / "optim.pt").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match=r"optim\.pt"):
        load_checkpoint(path)
    path = _save(tmp_path, 4)
    (path / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match=r"model\.safetensors"):
        load_checkpoint(path)
    path = _save(tmp_path, 5)
    (path / "state.json").write_text("[1, 2]")
    with pytest.raises(CheckpointError, match=r"state\.json"):
        load_checkpoint(path)


@pytest.mark.parametrize("pointer", ["../elsewhere", "/tmp", "ckpt-00000001/../../x", ".", ""])
def test_latest_pointing_outside_the_run_is_refused(tmp_path, pointer):
    run = tmp_path / "run"
    _save(run, 1)
    outside = tmp_path / "elsewhere"
    _save(outside, 1)  # a complete checkpoint folder of another run, should latest name it
    (tmp_path / "x").mkdir()
    (run / "latest").write_text(pointer)
    with pytest.raises(CheckpointError, match="latest"):
        latest_checkpoint(run)


def test_resuming_into_another_module_is_a_checkpoint_error(tmp_path):
    from lifd.train.checkpoint import restore_training, save_training

    small = torch.nn.Linear(2, 3)
    opt = torch.optim.SGD(small.parameters(), lr=0.1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
    save_training(tmp_path, 1, small, opt, sched, torch.get_rng_state(), {})
    big = torch.nn.Linear(4, 3)
    opt = torch.optim.SGD(big.parameters(), lr=0.1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
    with pytest.raises(CheckpointError, match="does not fit"):
        restore_training(tmp_path, big, opt, sched)
