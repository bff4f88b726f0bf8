"""Each ablation switch of paper Table II changes exactly the path it names (docs/design.md §3).

Two kinds of check:

- *Wiring*: perturb one input and see which outputs move (no_anchor ignores the current LST
  given the memory readout, no_memory ignores the memory readout, half-blind targets ignore the
  support views, FiLM-only ignores the noise, no_cfg never runs the unconditional branch).
- *Nothing else*: an ablated model given the full model's weights (every key they share)
  reproduces the full model on every path but the named one.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import pytest
import torch

from lifd.config import apply_overrides, preset
from lifd.focus.slots import GlobalReadout, SlotAttention
from lifd.imagine.model import ImagineContext
from lifd.model import LifdModel

SWITCHES = ("no_anchor", "no_memory", "film_only", "half_blind_teacher", "no_slots", "no_cfg")
# The one path each switch may change: lst, targets, sample (Imagine), policy (Focus + Do).
CHANGES = {
    "no_anchor": "sample",
    "no_memory": "sample",
    "film_only": "sample",
    "half_blind_teacher": "targets",
    "no_slots": "policy",
    "no_cfg": "sample",
}


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """One intra-op thread: on a shared 2-core machine more threads only contend (10x slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def model_with(*switches: str, seed: int = 0) -> LifdModel:
    cfg = apply_overrides(preset("tiny"), [f"ablation.{s}=true" for s in switches])
    torch.manual_seed(seed)
    return LifdModel(cfg).eval()


@dataclass
class Inputs:
    images: torch.Tensor  # (B, 3, H, W)
    views: torch.Tensor  # (B, V, N, d)
    noise: torch.Tensor  # (B, M, d)
    scene: torch.Tensor  # (B, M, d)
    proprio: torch.Tensor  # (B, P)
    language: torch.Tensor  # (B, E)


def inputs(model: LifdModel, seed: int = 0) -> Inputs:
    cfg = model.config
    g = torch.Generator().manual_seed(seed)
    b, n, d, m = 2, cfg.num_tokens, cfg.d, cfg.teacher.num_queries
    return Inputs(
        images=torch.rand(b, 3, 112, 112, generator=g),
        views=torch.randn(b, cfg.teacher.num_views, n, d, generator=g),
        noise=torch.randn(b, m, d, generator=g),
        scene=torch.randn(b, m, d, generator=g),
        proprio=torch.randn(b, cfg.policy.proprio_dim, generator=g),
        language=torch.randn(b, cfg.policy.language_dim, generator=g),
    )


def paths(model: LifdModel, x: Inputs) -> dict[str, torch.Tensor]:
    with torch.no_grad():
        lst = model.lst(x.images)
        memory, _ = model.imagine.step(lst)
        _, context = model.imagine.step(lst.flip(0), memory)
        action, _ = model.act_from_scene(x.scene, x.proprio, x.language)
        return {
            "lst": lst,
            "targets": model.teacher_targets(x.views),
            "sample": model.imagine.sample(context, 3, noise=x.noise),
            "policy": action,
        }


def context_of(model: LifdModel, x: Inputs) -> ImagineContext:
    with torch.no_grad():
        lst = model.lst(x.images)
        memory, _ = model.imagine.step(lst)
        _, context = model.imagine.step(lst.flip(0), memory)
    return context


@pytest.mark.parametrize("switch", SWITCHES)
def test_a_switch_changes_only_the_path_it_names(switch: str) -> None:
    full = model_with()
    ablated = model_with(switch, seed=1)
    own = ablated.state_dict()
    shared = {k: v for k, v in full.state_dict().items() if k in own}
    assert len(shared) > 0.5 * len(own)
    ablated.load_state_dict(shared, strict=False)
    x = inputs(full)
    reference, changed = paths(full, x), paths(ablated, x)
    for name, value in reference.items():
        same = torch.allclose(value, changed[name], atol=1e-5)
        if name == CHANGES[switch]:
            assert not same, f"{switch} should change {name}"
        else:
            assert same, f"{switch} must not change {name}"


def test_switches_keep_the_other_parts_identical_in_structure() -> None:
    full = {k: v.shape for k, v in model_with().state_dict().items()}
    for switch in SWITCHES:
        own = {k: v.shape for k, v in model_with(switch).state_dict().items()}
        part = {"film_only": "imagine.", "no_slots": "readout."}.get(switch)
        if part is None:
            assert own == full, switch  # a change of behaviour, not of parameters
        else:
            outside = {k: s for k, s in full.items() if not k.startswith(part)}
            assert {k: s for k, s in own.items() if not k.startswith(part)} == outside
            assert {k for k in own if k.startswith(part)} != {k for k in full if k.startswith(part)}


def perturbed(context: ImagineContext, which: str) -> ImagineContext:
    g = torch.Generator().manual_seed(9)
    lst, readout = context.lst, context.readout
    if which == "lst":
        lst = lst + torch.randn(lst.shape, generator=g)
    else:
        readout = readout + torch.randn(readout.shape, generator=g)
    return ImagineContext(lst, readout)


@pytest.mark.parametrize(
    ("switch", "ignored", "used"),
    [("no_anchor", "lst", "readout"), ("no_memory", "readout", "lst")],
)
def test_agca_ablations_ignore_one_stream(switch: str, ignored: str, used: str) -> None:
    for model, ignores in ((model_with(switch), True), (model_with(), False)):
        x = inputs(model)
        context = context_of(model, x)
        base = model.imagine.sample(context, 3, noise=x.noise)
        moved = model.imagine.sample(perturbed(context, ignored), 3, noise=x.noise)
        naive = model.imagine.sample_naive(perturbed(context, ignored), 3, noise=x.noise)
        assert torch.equal(base, moved) == ignores, (switch, ignores)
        assert torch.allclose(base, naive, atol=1e-4) == ignores
        other = model.imagine.sample(perturbed(context, used), 3, noise=x.noise)
        assert not torch.allclose(base, other, atol=1e-5)  # the kept stream still matters
    # The ignored stream is not even evaluated: NaN there cannot leak in.
    model = model_with(switch)
    x = inputs(model)
    context = context_of(model, x)
    nan = torch.full_like(getattr(context, ignored), float("nan"))
    poisoned = ImagineContext(**{"lst": context.lst, "readout": context.readout, ignored: nan})
    assert torch.isfinite(model.imagine.sample(poisoned, 3, noise=x.noise)).all()


def test_half_blind_targets_ignore_the_support_views() -> None:
    for model, blind in ((model_with("half_blind_teacher"), True), (model_with(), False)):
        x = inputs(model)
        base = model.teacher_targets(x.views)
        support = x.views.clone()
        support[:, 1:] += torch.randn_like(support[:, 1:])
        assert torch.equal(model.teacher_targets(support), base) == blind
        anchor = x.views.clone()
        anchor[:, 0] += torch.randn_like(anchor[:, 0])
        assert not torch.allclose(model.teacher_targets(anchor), base)
    # Its distillation loss also sees the anchor alone, whatever subsets are drawn.
    blind_model = model_with("half_blind_teacher")
    views = inputs(blind_model).views
    assert torch.equal(
        blind_model.teacher.distillation_loss(views, [0, 1, 2], [0, 3]),
        blind_model.teacher.distillation_loss(views, [0], [0]),
    )


def test_film_only_is_deterministic_and_ignores_noise_and_steps() -> None:
    model = model_with("film_only")
    assert model.imagine.dit is None
    assert model.imagine.readout is not None
    x = inputs(model)
    context = context_of(model, x)
    a = model.imagine.sample(context, 3, noise=x.noise)
    b = model.imagine.sample(context, 7, noise=torch.randn_like(x.noise))
    c = model.imagine.sample(context)  # noise drawn from the global generator
    assert torch.equal(a, b)
    assert torch.equal(a, c)
    full = model_with()
    context = context_of(full, x)
    assert not torch.allclose(
        full.imagine.sample(context, 3, noise=x.noise),
        full.imagine.sample(context, 3, noise=torch.randn_like(x.noise)),
    )


def test_no_cfg_never_runs_the_unconditional_branch() -> None:
    model = model_with("no_cfg")
    assert model.imagine.dit is not None
    x = inputs(model)
    context = context_of(model, x)
    seen: list[int] = []
    handle = model.imagine.dit.blocks[0].register_forward_pre_hook(
        lambda _m, args: seen.append(int(args[0].shape[0]))
    )
    nulls: list[int] = []
    original = model.imagine.fusion.null_condition

    def spy(batch: int) -> torch.Tensor:
        nulls.append(batch)
        return original(batch)

    model.imagine.fusion.null_condition = spy  # type: ignore[method-assign]
    try:
        fast = model.imagine.sample(context, 3, noise=x.noise)
        naive = model.imagine.sample_naive(context, 3, noise=x.noise)
    finally:
        handle.remove()
        del model.imagine.fusion.null_condition
    assert seen == [2] * 6  # B = 2 rows per evaluation, never 2B
    assert nulls == []
    assert torch.allclose(fast, naive, atol=1e-4)
    # Equal to the full model's conditional field alone, with the same weights.
    full = model_with()
    full.load_state_dict(model.state_dict())
    assert torch.allclose(full.imagine.sample(context, 3, 0.0, noise=x.noise), fast, atol=1e-6)
    # Training keeps condition dropout: the loss draws a mask and applies it.
    model.train()
    calls: list[int] = []
    drop = model.imagine.fusion.drop

    def drop_spy(cond: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        calls.append(int(mask.shape[0]))
        return drop(cond, mask)

    model.imagine.fusion.drop = drop_spy  # type: ignore[method-assign]
    target = torch.randn_like(x.noise)
    model.imagine.loss(context.lst, context.readout, target)
    assert calls == [2 * model.imagine.config.imagine.flow_draws]  # one per (u, X_0) draw


def test_no_slots_uses_the_global_readout_of_the_same_width() -> None:
    model, full = model_with("no_slots"), model_with()
    assert isinstance(model.readout, GlobalReadout)
    assert isinstance(full.readout, SlotAttention)
    x = inputs(model)
    action, focus = model.act_from_scene(x.scene, x.proprio, x.language)
    _, slots = full.act_from_scene(x.scene, x.proprio, x.language)
    assert focus.slots is None
    assert focus.attention is None
    assert focus.features.shape == slots.features.shape
    assert action.shape == (2, model.config.policy.action_dim)
    # The global readout sees the token mean only: a change of the tokens that keeps their
    # mean moves the slot model's action but not this one's.
    wiggle = torch.randn_like(x.scene)
    same_mean = x.scene + wiggle - wiggle.mean(dim=1, keepdim=True)
    again, _ = model.act_from_scene(same_mean, x.proprio, x.language)
    assert torch.allclose(action, again, atol=1e-5)
    full_action, _ = full.act_from_scene(x.scene, x.proprio, x.language)
    full_again, _ = full.act_from_scene(same_mean, x.proprio, x.language)
    assert not torch.allclose(full_action, full_again, atol=1e-5)
