"""The Joint schedule: one summed objective over teacher, Imagine, slots and policy; EMA; resume."""

from __future__ import annotations

import json

import torch
from safetensors.torch import load_file
from train_helpers import run_kwargs, stage_fixtures

from lifd.look.teacher import Teacher
from lifd.model import LifdModel
from lifd.train.distributed import Dist
from lifd.train.joint import JointBatches, JointObjective, JointParts, train_joint
from lifd.train.parts import fresh_imagine, frozen_encoder, prepare_caches
from lifd.train.policy import chunking, fresh_policy
from lifd.train.windows import TrainData

one_thread, cfg, store, cache = stage_fixtures("joint")


def caches_of(cfg, store, cache):
    """The frames and views caches of ``store`` under an unadapted E."""
    encoder = frozen_encoder(cfg, None)
    return prepare_caches(
        cfg, store, cache, encoder, None, language="hashed", where=Dist(), progress=False
    )


def test_one_step_reaches_every_trained_part_and_not_the_ema(cfg, store, cache):
    caches = caches_of(cfg, store, cache)
    data = TrainData(caches.frames, held_out=0.25, seed=0, **chunking(cfg))
    views = data.view_lst(caches.views)
    parts = JointParts(
        Teacher(cfg.teacher, cfg.d), fresh_imagine(cfg), fresh_policy(cfg, data.normalizer())
    ).train()
    batches = JointBatches(data, views, batch=3, window=4, steps=10, seed=0, where=Dist())
    batch = batches(0)
    again = batches(0)
    assert torch.equal(batch.distill_views, again.distill_views)  # a function of the step
    assert batch.subset_a[0] == 0
    assert batch.subset_b[0] == 0
    assert batch.target_views.shape[0] == int(batch.target_mask.sum()) > 0
    weight = cfg.focus.reconstruction_weight
    loss, scalars = JointObjective(parts, cfg.policy.lambda_tv, weight)(batch, torch.Generator())
    assert set(scalars) == {"distill", "rf", "l1", "smooth", "gripper", "recon"}
    assert weight > 0
    assert scalars["recon"] > 0
    torch.autograd.backward(loss)

    def reached(module):
        return any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())

    assert reached(parts.teacher.online)
    assert reached(parts.teacher.predictor)
    assert reached(parts.imagine.memory)
    assert reached(parts.imagine.dit)
    assert reached(parts.policy.readout)
    assert reached(parts.policy.head)
    assert reached(parts.policy.decoder)
    assert all(p.grad is None for p in parts.teacher.target.parameters())


def test_run_writes_its_parts_and_resumes_exactly(tmp_path, cfg, store, cache):
    kw = run_kwargs(cache, checkpoint_every=2)
    run = train_joint(cfg, store, tmp_path / "a", **kw)
    for key in ("teacher_disagreement", "imagine_sci", "policy_l1"):
        assert key in run.before
        assert key in run.after
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert report["after"] == run.after
    model = LifdModel.load(tmp_path / "a" / "model")
    teacher = load_file(tmp_path / "a" / "teacher.safetensors")
    assert torch.equal(model.teacher.target.queries, teacher["target.queries"])
    fresh = Teacher(cfg.teacher, cfg.d).state_dict()
    assert not torch.equal(teacher["target.queries"], fresh["target.queries"])  # EMA moved
    quiet = run_kwargs(cache, checkpoint_every=2, evaluate=False)
    train_joint(
        cfg,
        store,
        tmp_path / "b",
        **run_kwargs(cache, checkpoint_every=2, evaluate=False, stop_after=3),
    )
    again = train_joint(cfg, store, tmp_path / "b", **quiet)
    assert again.resumed_from == 3
    other = load_file(tmp_path / "b" / "teacher.safetensors")
    assert all(torch.equal(teacher[k], other[k]) for k in teacher)
    a = load_file(tmp_path / "a" / "policy.safetensors")
    b = load_file(tmp_path / "b" / "policy.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_film_only_joint_has_no_rf_term_and_trains_the_readout_by_the_policy(cfg, store, cache):
    from lifd.config import apply_overrides

    film = apply_overrides(cfg, ["ablation.film_only=true"])
    caches = caches_of(film, store, cache)
    data = TrainData(caches.frames, held_out=0.25, seed=0, **chunking(film))
    parts = JointParts(
        Teacher(film.teacher, film.d), fresh_imagine(film), fresh_policy(film, data.normalizer())
    ).train()
    batch = JointBatches(data, data.view_lst(caches.views), 3, 4, 10, 0, Dist())(0)
    assert int(batch.target_mask.sum()) > 0  # targets exist; FiLM-only does not regress on them
    loss, scalars = JointObjective(parts, film.policy.lambda_tv)(batch, torch.Generator())
    assert float(scalars["rf"]) == 0.0
    torch.autograd.backward(loss)
    for part in (parts.imagine.memory, parts.imagine.fusion, parts.imagine.readout):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in part.parameters())
