"""Staged and Joint take their standardisations from one place, and Joint's policy reads J steps."""

from __future__ import annotations

import torch
from safetensors.torch import save_file
from train_helpers import run_kwargs, stage_fixtures

from lifd.model import LifdModel
from lifd.policy.trained import read_trained_with
from lifd.train.imagine import train_imagine
from lifd.train.joint import _completed_scene, train_joint
from lifd.train.parts import fresh_imagine
from lifd.train.policy import train_policy
from lifd.train.statistics import store_trained_with

one_thread, cfg, store, cache = stage_fixtures("statistics")

_IMAGINE_STATS = ("lst_mean", "lst_std", "target_mean", "target_scale")


def test_joint_and_staged_compute_identical_statistics_from_the_same_store(
    tmp_path, cfg, store, cache
):
    quiet = run_kwargs(cache, steps=1, evaluate=False)
    # Staged's stage 3 with the fresh teacher: Joint's teacher at step 0 is the same init.
    staged = train_imagine(cfg, store, tmp_path / "imagine", **quiet)
    joint = train_joint(cfg, store, tmp_path / "joint", scene_steps=3, **quiet)
    model = LifdModel.load(joint.out_dir / "model")
    assert staged.model is not None
    for name in _IMAGINE_STATS:
        want = getattr(staged.model, name).cpu()
        assert not torch.equal(want, getattr(fresh_imagine(cfg), name))  # set, not the identity
        assert torch.equal(getattr(model.imagine, name), want), name
    # Staged's stage 4 on the Imagine Joint started from (fresh weights, the same statistics).
    start = fresh_imagine(cfg)
    for name in _IMAGINE_STATS:
        getattr(start, name).copy_(getattr(staged.model, name))
    save_file(start.state_dict(), tmp_path / "start.safetensors")
    policy = train_policy(
        cfg,
        store,
        tmp_path / "policy",
        imagine_path=tmp_path / "start.safetensors",
        scene_steps=3,
        **quiet,
    )
    staged_model = LifdModel.load(policy.out_dir / "model")
    for name in ("scene_mean", "scene_std"):
        want = getattr(staged_model.readout, name)
        assert not torch.equal(want, getattr(LifdModel(cfg).readout, name))
        assert torch.equal(getattr(model.readout, name), want), name


def test_joint_policy_reads_the_sampler_s_j_step_guided_scene(cfg):
    imagine = fresh_imagine(cfg).eval()
    lst = torch.randn(2, cfg.num_tokens, cfg.d)
    _, ctx = imagine.step(lst)
    shape = (2, imagine.num_scene_tokens, imagine.dim)
    noise = torch.randn(shape, generator=torch.Generator().manual_seed(5))
    for steps, weight in ((4, 1.5), (3, 0.0)):
        got = _completed_scene(imagine, ctx, torch.Generator().manual_seed(5), steps, weight)
        want = imagine.sample(ctx, steps, weight, noise=noise)
        assert got.requires_grad
        torch.testing.assert_close(got.detach(), want, rtol=1e-4, atol=1e-5)


def test_exported_models_record_what_their_policy_was_trained_with(tmp_path, cfg, store, cache):
    run = train_joint(cfg, store, tmp_path / "joint", **run_kwargs(cache, steps=1, evaluate=False))
    trained = read_trained_with(run.out_dir / "model")
    assert trained == store_trained_with(cfg, store, 4, "joint")
    assert trained is not None
    assert trained.scene_steps == 4
    assert trained.cfg_weight == cfg.guidance_weight
    assert trained.schedule == "joint"
    assert LifdModel.load(run.out_dir / "model").trained_with == trained.to_dict()
