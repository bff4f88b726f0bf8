"""LifdModel: composition shapes, per-stage freezing and gradients, the checkpoint folder."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from lifd.config import apply_overrides, preset
from lifd.config import save as save_config
from lifd.errors import CheckpointError, InvalidInputError, NonFiniteError, ShapeError
from lifd.model import CHECKPOINT_RECORD, CONFIG_FILE, WEIGHTS_FILE, LifdModel

STAGES = ("teacher", "imagine", "policy", "joint")


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """One intra-op thread: on a shared 2-core machine more threads only contend (10x slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_model(seed: int = 0) -> LifdModel:
    torch.manual_seed(seed)
    return LifdModel(preset("tiny"))


def ids(params: list[nn.Parameter]) -> set[int]:
    return {id(p) for p in params}


def test_every_path_has_the_documented_shape() -> None:
    model = tiny_model().eval()
    cfg = model.config
    b, n, d, m = 2, cfg.num_tokens, cfg.d, cfg.teacher.num_queries
    images = torch.rand(b, 3, cfg.encoder.image_size, cfg.encoder.image_size)
    lst = model.lst(images)
    assert lst.shape == (b, n, d)
    views = torch.randn(b, cfg.teacher.num_views, n, d)
    assert model.teacher_targets(views).shape == (b, m, d)
    memory, context = model.imagine.step(lst)
    assert memory.shape == (b, n, d)
    scene = model.imagine.sample(context, 2)
    assert scene.shape == (b, m, d)
    proprio = torch.randn(b, cfg.policy.proprio_dim)
    language = torch.randn(b, cfg.policy.language_dim)
    action, focus = model.act_from_scene(scene, proprio, language)
    assert action.shape == (b, cfg.policy.action_dim)
    assert focus.features.shape == (b, cfg.focus.num_slots * d)
    assert focus.slots is not None
    assert focus.slots.shape == (b, cfg.focus.num_slots, d)
    assert focus.attention is not None
    assert focus.attention.shape == (b, cfg.focus.num_slots, m)


def test_lst_is_computed_without_gradient_while_the_encoder_is_frozen() -> None:
    model = tiny_model()
    images = torch.rand(1, 3, 112, 112, requires_grad=True)
    assert not model.lst(images).requires_grad
    assert not any(p.requires_grad for p in model.encoder.parameters())
    with pytest.raises(ShapeError, match="B, 3, H, W"):
        model.lst(torch.rand(3, 112, 112))


def test_stage_parameter_sets_partition_the_trainable_model() -> None:
    model = tiny_model()
    sets = {stage: ids(model.stage_parameters(stage)) for stage in STAGES}
    assert sets["teacher"]
    assert sets["imagine"]
    assert sets["policy"]
    assert not sets["teacher"] & sets["imagine"]
    assert not sets["imagine"] & sets["policy"]
    assert not sets["teacher"] & sets["policy"]
    assert sets["joint"] == sets["teacher"] | sets["imagine"] | sets["policy"]
    frozen = ids(list(model.encoder.parameters())) | ids(list(model.teacher.target.parameters()))
    assert not sets["joint"] & frozen
    # Everything else (no parameter forgotten): joint plus the frozen parts is the whole model.
    assert sets["joint"] | frozen == ids(list(model.parameters()))
    with pytest.raises(InvalidInputError, match="stage must be one of"):
        model.stage_parameters("encoder")  # type: ignore[arg-type]


def summed_loss(model: LifdModel) -> torch.Tensor:
    """A loss that reaches every trainable part (and, through graphs, the frozen ones)."""
    cfg = model.config
    gen = torch.Generator().manual_seed(1)
    b, n, d = 2, cfg.num_tokens, cfg.d
    views = torch.randn(b, cfg.teacher.num_views, n, d, generator=gen)
    images = torch.rand(b, 3, 112, 112, generator=gen)
    distill = model.teacher.distillation_loss(views, [0, 1], [0, 2])
    online = model.teacher.online(views)  # (B, M, d), graph into the teacher
    lst = model.lst(images)
    memory, _ = model.imagine.step(lst)
    _, context = model.imagine.step(lst + 0.1, memory)  # second step: the GRU state is non-zero
    rf = model.imagine.loss(
        context.lst,
        context.readout,
        online,
        generator=gen,
        drop_mask=torch.tensor([True, False]),  # reaches the null condition too
    )
    proprio = torch.randn(b, cfg.policy.proprio_dim, generator=gen)
    language = torch.randn(b, cfg.policy.language_dim, generator=gen)
    action, _ = model.act_from_scene(online, proprio, language, generator=gen)
    return distill + rf + action.abs().mean()


@pytest.mark.parametrize("stage", STAGES)
def test_freeze_for_lets_gradients_reach_exactly_the_stage(stage: str) -> None:
    model = tiny_model()
    trainable = model.freeze_for(stage)  # type: ignore[arg-type]
    assert ids(trainable) == ids(model.stage_parameters(stage))  # type: ignore[arg-type]
    model.train()
    summed_loss(model).backward()
    wanted = ids(trainable)
    for name, p in model.named_parameters():
        if id(p) in wanted:
            assert p.requires_grad, name
            assert p.grad is not None, f"{stage}: {name} got no gradient"
        else:
            assert not p.requires_grad, name
            assert p.grad is None, f"{stage}: frozen {name} got a gradient"


def test_frozen_parts_stay_in_eval_mode() -> None:
    model = tiny_model()
    model.freeze_for("policy")
    model.train()
    assert model.readout.training
    assert model.head.training
    assert not model.imagine.training
    assert not model.teacher.training
    assert not model.encoder.training
    model.freeze_for("imagine")
    model.train()
    assert model.imagine.training
    assert not model.readout.training
    assert not model.head.training
    model.eval()
    assert not model.imagine.training


def test_normalization_statistics_are_checked_and_invert() -> None:
    model = tiny_model()
    a, p = model.config.policy.action_dim, model.config.policy.proprio_dim
    mean, std = torch.randn(a), torch.rand(a) + 0.5
    model.set_normalization(action_mean=mean, action_std=std, proprio_std=torch.full((p,), 2.0))
    action = torch.randn(3, a)
    assert torch.allclose(model.normalize_action(model.denormalize_action(action)), action)
    assert torch.allclose(model.denormalize_action(action), action * std + mean)
    assert torch.allclose(model.normalize_proprio(torch.ones(p)), torch.full((p,), 0.5))
    with pytest.raises(ShapeError, match="action_mean"):
        model.set_normalization(action_mean=torch.zeros(a + 1))
    with pytest.raises(InvalidInputError, match="proprio_std must be > 0"):
        model.set_normalization(proprio_std=torch.zeros(p))
    with pytest.raises(NonFiniteError, match="action_std"):
        model.set_normalization(action_std=torch.full((a,), float("nan")))
    assert torch.equal(model.action_mean, mean)  # failed calls changed nothing


def reference_outputs(model: LifdModel) -> tuple[torch.Tensor, torch.Tensor]:
    cfg = model.config
    gen = torch.Generator().manual_seed(3)
    images = torch.rand(1, 3, 112, 112, generator=gen)
    noise = torch.randn(1, cfg.teacher.num_queries, cfg.d, generator=gen)
    with torch.no_grad():
        _, context = model.imagine.step(model.lst(images))
        scene = model.imagine.sample(context, 3, noise=noise)
        proprio = model.normalize_proprio(torch.randn(1, cfg.policy.proprio_dim, generator=gen))
        action, _ = model.act_from_scene(scene, proprio, torch.randn(1, cfg.policy.language_dim))
    return scene, model.denormalize_action(action)


def saved_model(tmp_path: Path) -> tuple[LifdModel, Path]:
    model = tiny_model(seed=5).eval()
    a = model.config.policy.action_dim
    model.set_normalization(action_mean=torch.randn(a), action_std=torch.rand(a) + 0.1)
    return model, model.save(tmp_path / "ckpt")


def test_save_load_round_trip_gives_identical_outputs(tmp_path: Path) -> None:
    model, folder = saved_model(tmp_path)
    assert {p.name for p in folder.iterdir()} == {WEIGHTS_FILE, CONFIG_FILE, CHECKPOINT_RECORD}
    record = json.loads((folder / CHECKPOINT_RECORD).read_text())
    assert record["preset"] == "tiny"
    assert record["format_version"] == 1
    assert record["action_dim"] == 7
    assert record["proprio_dim"] == 13
    loaded = LifdModel.load(folder, preset="tiny")
    assert loaded.config == model.config
    assert not loaded.training
    before, after = model.state_dict(), loaded.state_dict()
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)
    torch.manual_seed(0)
    scene_a, action_a = reference_outputs(model)
    torch.manual_seed(0)
    scene_b, action_b = reference_outputs(loaded)
    assert torch.equal(scene_a, scene_b)
    assert torch.equal(action_a, action_b)


def test_an_ablated_model_round_trips_with_its_switches(tmp_path: Path) -> None:
    cfg = apply_overrides(preset("tiny"), ["ablation.film_only=true", "ablation.no_slots=true"])
    torch.manual_seed(0)
    model = LifdModel(cfg)
    folder = model.save(tmp_path / "ablated")
    record = json.loads((folder / CHECKPOINT_RECORD).read_text())
    assert record["ablation"]["film_only"] is True
    assert record["ablation"]["no_slots"] is True
    assert record["ablation"]["no_cfg"] is False
    loaded = LifdModel.load(folder)
    assert loaded.config.ablation == cfg.ablation
    assert loaded.imagine.dit is None
    state = loaded.state_dict()
    assert all(torch.equal(v, state[k]) for k, v in model.state_dict().items())


def test_loading_another_preset_or_version_raises(tmp_path: Path) -> None:
    _, folder = saved_model(tmp_path)
    with pytest.raises(CheckpointError, match="preset 'tiny', not the expected 'base'"):
        LifdModel.load(folder, preset="base")
    path = folder / CHECKPOINT_RECORD
    good = json.loads(path.read_text())
    for key, value, message in (
        ("format_version", 2, "format version 2"),
        ("lifd_version", "99.0.0", "written by lifd '99.0.0'"),
        ("lifd_version", "garbage", "written by lifd 'garbage'"),
        ("action_dim", 4, "action_dim = 4"),
    ):
        path.write_text(json.dumps({**good, key: value}))
        with pytest.raises(CheckpointError, match=message):
            LifdModel.load(folder)
    path.write_text(json.dumps(good))
    LifdModel.load(folder)  # restored: loads again


def test_a_config_that_disagrees_with_the_record_raises(tmp_path: Path) -> None:
    _, folder = saved_model(tmp_path)
    cfg = apply_overrides(preset("tiny"), ["policy.action_dim=4"])
    save_config(cfg, folder / CONFIG_FILE)
    with pytest.raises(CheckpointError, match=r"action_dim = 7 but config\.yaml gives 4"):
        LifdModel.load(folder)


def test_missing_unexpected_or_misshaped_weights_raise(tmp_path: Path) -> None:
    _, folder = saved_model(tmp_path)
    weights = folder / WEIGHTS_FILE
    good = load_file(weights)
    key = "head.mlp.0.weight"
    cases = (
        ({k: v for k, v in good.items() if k != key}, f"missing keys: {key}"),
        ({**good, "extra.weight": torch.zeros(2)}, "unexpected keys: extra.weight"),
        ({**good, key: torch.zeros(3, 3)}, rf"mis-shaped keys: {key} \(3, 3\)"),
    )
    for state, message in cases:
        save_file(state, weights)
        with pytest.raises(CheckpointError, match=message):
            LifdModel.load(folder)
    weights.write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="cannot read weights"):
        LifdModel.load(folder)
    weights.unlink()
    with pytest.raises(CheckpointError, match="does not exist"):
        LifdModel.load(folder)


def test_a_folder_without_a_record_is_not_a_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="not a model checkpoint"):
        LifdModel.load(tmp_path)
    (tmp_path / CHECKPOINT_RECORD).write_text("{not json")
    with pytest.raises(CheckpointError, match="cannot read"):
        LifdModel.load(tmp_path)


def test_load_encoder_skips_heads_and_checks_keys(tmp_path: Path) -> None:
    source = tiny_model(seed=1)
    target = tiny_model(seed=2)
    state = {k: v.clone() for k, v in source.encoder.state_dict().items()}
    path = tmp_path / "encoder.safetensors"
    save_file({**state, "vggt.depth_head.extra": torch.zeros(1)}, path)
    target.load_encoder(path)
    images = torch.rand(1, 3, 112, 112)
    assert torch.equal(target.lst(images), source.lst(images))
    assert not any(p.requires_grad for p in target.encoder.parameters())
    missing = next(iter(state))
    save_file({k: v for k, v in state.items() if k != missing}, path)
    with pytest.raises(CheckpointError, match="missing keys"):
        target.load_encoder(path)
