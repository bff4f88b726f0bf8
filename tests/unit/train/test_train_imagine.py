"""Stage 3 training: recurrent windows toward the teacher, run folder, exact resume, CLI."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file
from train_helpers import run_kwargs, stage_fixtures

from lifd.cli.main import main
from lifd.config import apply_overrides
from lifd.errors import ConfigError
from lifd.imagine.model import Imagine
from lifd.train.fixture import SMALL_OVERRIDES
from lifd.train.imagine import imagine_window_loss, train_imagine

one_thread, cfg, store, cache = stage_fixtures("imagine")


def test_memory_carries_gradient_back_through_the_window(cfg):
    torch.manual_seed(0)
    imagine = Imagine(cfg).train()
    n, d, m = cfg.num_tokens, cfg.d, cfg.teacher.num_queries
    lst = torch.randn(2, 4, n, d, requires_grad=True)
    mask = torch.zeros(2, 4, dtype=torch.bool)
    mask[:, 3] = True  # a target at the last step only
    gen = torch.Generator().manual_seed(0)
    loss, count = imagine_window_loss(imagine, lst, torch.randn(2, 4, m, d), mask, gen)
    torch.autograd.backward(loss)
    assert count == 2
    assert lst.grad is not None
    assert lst.grad[:, 0].abs().sum() > 0  # step 0 reaches the loss through m_t only
    empty, none = imagine_window_loss(imagine, lst, torch.zeros(2, 4, m, d), mask & False, gen)
    assert none == 0
    assert float(empty.detach()) == 0.0
    assert empty.requires_grad  # still a graph, for autograd and DDP


def test_run_writes_its_folder_and_scores_held_out_episodes(tmp_path, cfg, store, cache):
    run = train_imagine(cfg, store, tmp_path, **run_kwargs(cache, steps=3, checkpoint_every=2))
    for key in ("sci", "loss", "targets"):
        assert key in run.before
        assert key in run.after
    assert 0.0 <= run.after["sci"] <= 2.0
    imagine = Imagine(cfg)
    imagine.load_state_dict(load_file(tmp_path / "imagine.safetensors"), strict=True)
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["after"] == run.after
    assert report["world_size"] == 1
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert all(r["loss"] == r["loss"] for r in rows)  # finite, not NaN
    assert any((tmp_path / "tb").iterdir())  # TensorBoard events
    assert (tmp_path / "latest").read_text() == "ckpt-00000003"


def test_resume_after_an_interruption_gives_the_same_weights(tmp_path, cfg, store, cache):
    kw = run_kwargs(cache, checkpoint_every=1, evaluate=False)
    train_imagine(cfg, store, tmp_path / "straight", **kw)
    broken = run_kwargs(cache, checkpoint_every=1, evaluate=False, stop_after=2)
    train_imagine(cfg, store, tmp_path / "broken", **broken)
    assert (tmp_path / "broken" / "latest").read_text() == "ckpt-00000002"
    again = train_imagine(cfg, store, tmp_path / "broken", **kw)
    assert again.resumed_from == 2
    a = load_file(tmp_path / "straight" / "imagine.safetensors")
    b = load_file(tmp_path / "broken" / "imagine.safetensors")
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    fresh = Imagine(cfg).state_dict()
    assert any(not torch.equal(a[k], fresh[k]) for k in a)  # it did train


def test_cli_trains_imagine_and_refuses_a_missing_store(tmp_path, store, cache, capsys):
    args = ["train", "imagine", "--store", str(store), "--out", str(tmp_path / "run")]
    args += ["--cache", str(cache), "--steps", "1", "--batch-size", "2", "--window", "2"]
    args += ["--language", "hashed", "--quiet", "--preset", "tiny", "--from-scratch"]
    for item in SMALL_OVERRIDES:
        args += ["--set", item]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "sci" in out
    assert (tmp_path / "run" / "imagine.safetensors").is_file()
    assert main(["train", "imagine", "--out", str(tmp_path / "x")]) != 0
    assert "needs --store" in capsys.readouterr().err


def test_film_only_has_no_stage_3(tmp_path, cfg, store, cache):
    film = apply_overrides(cfg, ["ablation.film_only=true"])
    with pytest.raises(ConfigError, match="lifd train policy"):
        train_imagine(film, store, tmp_path / "film", **run_kwargs(cache))
    assert not (tmp_path / "film").exists()
