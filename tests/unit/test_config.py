"""Tests of lifd.config: presets, validation, strict loading, files and overrides."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import stat
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import yaml

from lifd.config import (
    PRESETS,
    AblationConfig,
    ConfigSection,
    EncoderConfig,
    FocusConfig,
    ImagineConfig,
    LifdConfig,
    PolicyConfig,
    SciConfig,
    TeacherConfig,
    TrainConfig,
    apply_overrides,
    from_dict,
    load,
    preset,
    save,
    to_dict,
)
from lifd.errors import ConfigError, InvalidInputError

SECTIONS = (
    EncoderConfig,
    TeacherConfig,
    ImagineConfig,
    FocusConfig,
    PolicyConfig,
    AblationConfig,
    SciConfig,
    TrainConfig,
    LifdConfig,
)


def flatten(d: dict[str, object], prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in d.items():
        path = f"{prefix}.{key}" if prefix else key
        if isinstance(value, dict):
            out.update(flatten(value, path))
        else:
            out[path] = value
    return out


def changed_paths(a: LifdConfig, b: LifdConfig) -> set[str]:
    fa, fb = flatten(to_dict(a)), flatten(to_dict(b))
    assert fa.keys() == fb.keys()
    return {k for k in fa if fa[k] != fb[k]}


# ----------------------------------------------------------------------------- presets


def test_preset_names() -> None:
    assert PRESETS == ("tiny", "base", "paper")


@pytest.mark.parametrize("name", PRESETS)
def test_presets_build_and_validate(name: str) -> None:
    cfg = preset(name)
    assert isinstance(cfg, LifdConfig)
    assert cfg.name == name
    # Rebuilding through the validating constructor accepts it unchanged.
    assert dataclasses.replace(cfg) == cfg
    assert cfg.num_tokens == (cfg.encoder.image_size // cfg.encoder.patch_size) ** 2
    assert cfg.d == cfg.encoder.lst_dim
    for heads in (cfg.teacher.num_heads, cfg.imagine.dit_heads, cfg.imagine.memory_heads):
        assert cfg.d % heads == 0
    assert cfg.encoder.embed_dim % cfg.encoder.num_heads == 0


def test_preset_returns_fresh_equal_configs() -> None:
    assert preset("tiny") == preset("tiny")
    assert preset("base") == LifdConfig()
    assert preset("tiny") != preset("base")


def test_base_matches_design_section_2() -> None:
    cfg = preset("base")
    assert cfg.encoder.image_size == 224
    assert cfg.encoder.patch_size == 14
    assert cfg.encoder.grid_size == 16
    assert cfg.num_tokens == 256
    assert cfg.d == 256
    assert cfg.teacher.num_queries == 64
    assert cfg.teacher.depth == 4
    assert cfg.teacher.num_views == 7
    assert cfg.teacher.view_names == (
        "front",
        "top",
        "back",
        "left",
        "right",
        "front_left",
        "front_right",
    )
    assert cfg.teacher.anchor_view == "front"
    assert (cfg.teacher.ema_beta_start, cfg.teacher.ema_beta_end) == (0.99, 0.999)
    assert (cfg.imagine.alpha_min, cfg.imagine.alpha_max) == (0.2, 0.8)
    assert (cfg.imagine.dit_depth, cfg.imagine.dit_heads) == (6, 8)
    assert cfg.imagine.p_drop == 0.1
    assert cfg.imagine.cfg_weight == 1.5
    assert cfg.imagine.euler_steps == 50
    assert cfg.imagine.u_sampling == "uniform"
    assert (cfg.focus.num_slots, cfg.focus.iterations) == (8, 3)
    assert cfg.focus.eps_attn > 0
    assert cfg.policy.lambda_tv == 0.01
    assert cfg.policy.language_dim == 384
    assert cfg.sci.warmup == 10
    assert cfg.sci.pre_steps == (0, 4, 8)
    assert cfg.sci.mask_steps == (12, 16, 20, 24)
    assert cfg.sci.release_step == 24
    assert cfg.sci.recovery_tolerance == 1.2
    assert cfg.train.schedule == "staged"
    assert not any(flatten(to_dict(cfg.ablation)).values())


def test_paper_preset_is_vggt_1b_backbone_on_base() -> None:
    paper, base = preset("paper"), preset("base")
    enc = paper.encoder
    assert (enc.embed_dim, enc.depth, enc.num_heads) == (1024, 24, 16)
    # The paper's 224 px input; 518 px only sizes the positional table (VGGT-1B's training
    # resolution, so its checkpoint loads).
    assert (enc.patch_size, enc.image_size, enc.num_register_tokens) == (14, 224, 4)
    assert enc.pos_embed_size == 518
    assert enc.patch_embed_depth == 24
    assert enc.camera_trunk_depth == 4
    assert enc.dpt_layers == (4, 11, 17, 23)
    assert enc.dpt_out_channels == (256, 512, 1024, 1024)
    assert paper.num_tokens == 16 * 16
    assert paper.d == base.d == 256
    # Everything but the encoder is base.
    for section in ("teacher", "imagine", "focus", "policy", "ablation", "sci", "train"):
        assert getattr(paper, section) == getattr(base, section), section


def test_tiny_preset_is_smaller_than_base() -> None:
    tiny, base = preset("tiny"), preset("base")
    assert tiny.encoder.embed_dim < base.encoder.embed_dim
    assert tiny.d < base.d
    assert tiny.num_tokens < base.num_tokens
    assert tiny.teacher.num_queries < base.teacher.num_queries
    assert tiny.imagine.dit_depth < base.imagine.dit_depth
    assert tiny.train.steps < base.train.steps
    assert tiny.num_tokens == (112 // 14) ** 2


def test_tiny_encoder_matches_vggt_tiny_reference() -> None:
    # shared/reference/vggt/vggt_tiny_state_dict.json -> config
    enc = preset("tiny").encoder
    assert (enc.image_size, enc.patch_size, enc.embed_dim) == (112, 14, 64)
    assert (enc.depth, enc.num_heads, enc.num_register_tokens) == (6, 4, 4)
    assert enc.patch_embed_depth == 2
    assert enc.camera_trunk_depth == 2
    assert enc.dpt_features == 32
    assert enc.dpt_out_channels == (16, 32, 64, 64)
    assert enc.dpt_layers == (1, 3, 4, 5)
    assert (enc.track_features, enc.track_hidden) == (16, 32)
    assert (enc.track_corr_levels, enc.track_corr_radius, enc.track_iters) == (4, 2, 4)


@pytest.mark.parametrize("name", ["nope", "Base", "", "tiny "])
def test_unknown_preset_lists_valid_names(name: str) -> None:
    with pytest.raises(ConfigError, match="valid presets: tiny, base, paper") as info:
        preset(name)
    assert repr(name) in str(info.value)


def test_config_error_is_a_value_error() -> None:
    assert issubclass(ConfigError, InvalidInputError)
    with pytest.raises(ValueError, match=re.escape("imagine.alpha_min")):
        ImagineConfig(alpha_min=0.9)


@pytest.mark.parametrize("cls", SECTIONS)
def test_every_field_is_annotated_and_has_a_default(cls: type[ConfigSection]) -> None:
    instance = cls()
    for f in dataclasses.fields(cls):
        assert f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        assert f.type, f.name
        assert hasattr(instance, f.name)


def test_configs_are_frozen_and_hashable() -> None:
    cfg = preset("tiny")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.imagine.dit_depth = 9  # type: ignore[misc]
    assert hash(cfg) == hash(preset("tiny"))


def test_construction_coerces_canonical_types() -> None:
    imagine = ImagineConfig(cfg_weight=2, alpha_min=0)
    assert type(imagine.cfg_weight) is float
    assert type(imagine.alpha_min) is float
    sci = SciConfig(pre_steps=[0, 2])  # type: ignore[arg-type]
    assert sci.pre_steps == (0, 2)
    assert isinstance(sci.pre_steps, tuple)


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("section", "key", "value"),
    [
        ("encoder", "image_size", 225),
        ("encoder", "image_size", 0),
        ("encoder", "patch_size", -14),
        ("encoder", "embed_dim", 385),
        ("encoder", "num_register_tokens", -1),
        ("encoder", "lora_dropout", 1.0),
        ("encoder", "lst_dim", 0),
        ("encoder", "dpt_layers", [2, 5, 8, 12]),
        ("encoder", "dpt_layers", [5, 2, 8, 11]),
        ("encoder", "dpt_out_channels", [1, 2, 3]),
        ("encoder", "lambda_conf", 0.0),
        ("teacher", "num_queries", 0),
        ("teacher", "ema_beta_start", 0.9995),
        ("teacher", "ema_beta_start", 0.0),
        ("teacher", "ema_beta_end", 1.0),
        ("teacher", "view_names", ["front"]),
        ("teacher", "view_names", ["front", "top", "front"]),
        ("imagine", "alpha_min", 0.9),
        ("imagine", "alpha_min", -0.1),
        ("imagine", "alpha_max", 1.5),
        ("imagine", "p_drop", 1.0),
        ("imagine", "p_drop", -0.1),
        ("imagine", "cfg_weight", -1.0),
        ("imagine", "euler_steps", 0),
        ("imagine", "dit_depth", 0),
        ("imagine", "time_embed_dim", 33),
        ("focus", "num_slots", 0),
        ("focus", "iterations", -3),
        ("focus", "eps_attn", 0.0),
        ("policy", "hidden_sizes", []),
        ("policy", "hidden_sizes", [64, 0]),
        ("policy", "lambda_tv", -0.01),
        ("policy", "action_dim", 0),
        ("sci", "warmup", -1),
        ("sci", "pre_steps", []),
        ("sci", "pre_steps", [0, 8, 4]),
        ("sci", "pre_steps", [0, 4, 12]),
        ("sci", "mask_steps", [12, 16, 20, 28]),
        ("sci", "release_step", 20),
        ("sci", "recovery_tolerance", 0.0),
        ("train", "batch_size", 0),
        ("train", "lr", 0.0),
        ("train", "steps", 0),
        ("train", "seed", -1),
        ("train", "lr", float("inf")),
        ("train", "lr", float("nan")),
    ],
)
def test_out_of_range_values_name_the_field(section: str, key: str, value: object) -> None:
    with pytest.raises(ConfigError, match=rf"\b{section}\.{key}\b"):
        from_dict({section: {key: value}})


def test_empty_name_rejected() -> None:
    with pytest.raises(ConfigError, match="name"):
        from_dict({"name": "  "})


@pytest.mark.parametrize(
    ("data", "path"),
    [
        ({"teacher": {"num_heads": 7}}, "teacher.num_heads"),
        ({"imagine": {"dit_heads": 3}}, "imagine.dit_heads"),
        ({"imagine": {"memory_heads": 5}}, "imagine.memory_heads"),
        ({"encoder": {"lst_dim": 100}}, "teacher.num_heads"),  # 100 % 8 != 0
    ],
)
def test_attention_heads_must_divide_d(data: dict[str, object], path: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(path)):
        from_dict(data)


# ----------------------------------------------------------------------------- ablations


@pytest.mark.parametrize("switch", [f.name for f in dataclasses.fields(AblationConfig)])
def test_each_ablation_alone_is_valid(switch: str) -> None:
    cfg = from_dict({"ablation": {switch: True}})
    assert getattr(cfg.ablation, switch) is True
    assert changed_paths(preset("base"), cfg) == {f"ablation.{switch}"}


def test_six_ablation_switches() -> None:
    names = {f.name for f in dataclasses.fields(AblationConfig)}
    assert names == {
        "no_anchor",
        "film_only",
        "half_blind_teacher",
        "no_memory",
        "no_slots",
        "no_cfg",
    }


@pytest.mark.parametrize(
    "pair", [("no_anchor", "no_memory"), ("film_only", "no_cfg")], ids=lambda p: "+".join(p)
)
def test_conflicting_ablations_rejected(pair: tuple[str, str]) -> None:
    a, b = pair
    with pytest.raises(ConfigError) as info:
        AblationConfig(**{a: True, b: True})
    assert f"ablation.{a}" in str(info.value)
    assert f"ablation.{b}" in str(info.value)
    with pytest.raises(ConfigError, match=re.escape(f"ablation.{a}")):
        apply_overrides(preset("tiny"), [f"ablation.{a}=true", f"ablation.{b}=true"])


def test_ablations_change_effective_alpha_and_guidance() -> None:
    base = preset("base")
    assert base.alpha_bounds == (0.2, 0.8)
    assert base.guidance_weight == 1.5
    assert from_dict({"ablation": {"no_anchor": True}}).alpha_bounds == (0.0, 0.0)
    assert from_dict({"ablation": {"no_memory": True}}).alpha_bounds == (1.0, 1.0)
    no_cfg = from_dict({"ablation": {"no_cfg": True}})
    assert no_cfg.guidance_weight == 0.0
    assert no_cfg.imagine.p_drop == 0.1  # dropout kept in training


# ----------------------------------------------------------------------------- dictionaries


@pytest.mark.parametrize("name", PRESETS)
def test_to_dict_is_plain_and_round_trips(name: str) -> None:
    cfg = preset(name)
    d = to_dict(cfg)
    assert json.loads(json.dumps(d)) == d
    assert yaml.safe_load(yaml.safe_dump(d)) == d
    assert isinstance(d["sci"]["pre_steps"], list)
    assert isinstance(d["teacher"]["view_names"], list)
    assert list(d) == [f.name for f in dataclasses.fields(LifdConfig)]
    assert from_dict(d) == cfg


def test_from_dict_preset_with_one_override() -> None:
    cfg = from_dict({"preset": "tiny", "imagine": {"dit_depth": 3}})
    tiny = preset("tiny")
    assert cfg.imagine.dit_depth == 3
    assert cfg == dataclasses.replace(tiny, imagine=dataclasses.replace(tiny.imagine, dit_depth=3))
    assert changed_paths(tiny, cfg) == {"imagine.dit_depth"}
    assert cfg.name == "tiny"


def test_from_dict_defaults() -> None:
    assert from_dict({}) == preset("base")
    assert from_dict({}, default="tiny") == preset("tiny")
    start = preset("paper")
    assert from_dict({"focus": {"num_slots": 5}}, default=start).encoder == start.encoder
    # A preset key in the data wins over the default.
    assert from_dict({"preset": "tiny"}, default="paper") == preset("tiny")


@pytest.mark.parametrize(
    ("data", "path", "valid"),
    [
        ({"imagine": {"dit_deep": 3}}, "imagine.dit_deep", "dit_depth"),
        ({"focus": {"slots": 3}}, "focus.slots", "num_slots"),
        ({"imagin": {"dit_depth": 3}}, "imagin", "imagine"),
        ({"preset": "tiny", "extra": 1}, "extra", "train"),
    ],
)
def test_unknown_keys_name_path_and_valid_keys(
    data: dict[str, object], path: str, valid: str
) -> None:
    with pytest.raises(ConfigError, match="unknown config key") as info:
        from_dict(data)
    message = str(info.value)
    assert repr(path) in message
    assert valid in message


@pytest.mark.parametrize(
    ("data", "path"),
    [
        ({"imagine": {"dit_depth": "six"}}, "imagine.dit_depth"),
        ({"imagine": {"dit_depth": 6.0}}, "imagine.dit_depth"),
        ({"focus": {"num_slots": True}}, "focus.num_slots"),
        ({"imagine": {"cfg_weight": True}}, "imagine.cfg_weight"),
        ({"imagine": {"cfg_weight": "1.5"}}, "imagine.cfg_weight"),
        ({"ablation": {"no_cfg": 1}}, "ablation.no_cfg"),
        ({"ablation": {"no_cfg": "true"}}, "ablation.no_cfg"),
        ({"sci": {"pre_steps": 0}}, "sci.pre_steps"),
        ({"sci": {"pre_steps": [0, "4"]}}, "sci.pre_steps[1]"),
        ({"train": {"schedule": "parallel"}}, "train.schedule"),
        ({"name": 3}, "name"),
        ({"imagine": 3}, "imagine"),
        ({"imagine": None}, "imagine"),
        ({"preset": 1}, "preset"),
    ],
)
def test_wrong_types_name_the_field(data: dict[str, object], path: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(path)):
        from_dict(data)


def test_int_accepted_for_float_and_stored_as_float() -> None:
    cfg = from_dict({"imagine": {"cfg_weight": 2, "alpha_max": 1}, "train": {"lr": 1}})
    assert cfg.imagine.cfg_weight == 2.0
    assert type(cfg.imagine.cfg_weight) is float
    assert type(cfg.train.lr) is float


def test_schedule_literal_accepts_joint() -> None:
    assert from_dict({"train": {"schedule": "joint"}}).train.schedule == "joint"


def test_non_mapping_rejected() -> None:
    with pytest.raises(ConfigError, match="mapping"):
        from_dict([1, 2])  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- files


@pytest.mark.parametrize("suffix", [".yaml", ".yml", ".json"])
@pytest.mark.parametrize("name", PRESETS)
def test_save_load_round_trip(tmp_path: Path, name: str, suffix: str) -> None:
    cfg = apply_overrides(
        preset(name),
        ["name=run-1", "sci.pre_steps=[1,3]", "ablation.no_slots=true", "focus.eps_attn=1e-6"],
    )
    path = tmp_path / f"cfg{suffix}"
    save(cfg, path)
    assert load(path) == cfg
    assert load(str(path)) == cfg
    assert sorted(os.listdir(tmp_path)) == [path.name]


def test_saved_files_are_plain_yaml_and_json(tmp_path: Path) -> None:
    cfg = preset("tiny")
    save(cfg, tmp_path / "c.yaml")
    save(cfg, tmp_path / "c.json")
    assert yaml.safe_load((tmp_path / "c.yaml").read_text()) == to_dict(cfg)
    assert json.loads((tmp_path / "c.json").read_text()) == to_dict(cfg)


def test_load_partial_file_with_preset(tmp_path: Path) -> None:
    path = tmp_path / "partial.yaml"
    path.write_text("preset: tiny\nimagine:\n  dit_depth: 3\n")
    cfg = load(path)
    assert changed_paths(preset("tiny"), cfg) == {"imagine.dit_depth"}


def test_save_replaces_existing_file_atomically(tmp_path: Path) -> None:
    path = tmp_path / "cfg.yaml"
    save(preset("tiny"), path)
    save(preset("base"), path)
    assert load(path) == preset("base")
    assert os.listdir(tmp_path) == ["cfg.yaml"]


def test_failed_save_keeps_old_file_and_leaves_no_temp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "cfg.json"
    save(preset("tiny"), path)
    before = path.read_bytes()

    def boom(src: object, dst: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        save(preset("base"), path)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["cfg.json"]


@pytest.mark.parametrize("suffix", [".txt", ".toml", ""])
def test_unsupported_suffix(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"cfg{suffix}"
    with pytest.raises(ConfigError, match=r"\.yaml, \.yml or \.json"):
        save(preset("tiny"), path)
    assert os.listdir(tmp_path) == []
    path.write_text("{}")
    with pytest.raises(ConfigError, match=r"\.yaml, \.yml or \.json"):
        load(path)


def test_load_missing_file_names_it(tmp_path: Path) -> None:
    path = tmp_path / "absent.yaml"
    with pytest.raises(ConfigError, match=re.escape("absent.yaml")) as info:
        load(path)
    assert "does not exist" in str(info.value)


@pytest.mark.parametrize(
    ("filename", "text"),
    [
        ("bad.yaml", "imagine: [unclosed\n"),
        ("bad.yml", "a: b: c\n"),
        ("bad.json", '{"imagine": '),
        ("list.yaml", "- 1\n- 2\n"),
        ("empty.yaml", ""),
        ("scalar.json", "3"),
    ],
)
def test_load_malformed_file_names_it(tmp_path: Path, filename: str, text: str) -> None:
    path = tmp_path / filename
    path.write_text(text)
    with pytest.raises(ConfigError, match=re.escape(filename)):
        load(path)


def test_load_invalid_content_names_file_and_key(tmp_path: Path) -> None:
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({"imagine": {"dit_deep": 3}}))
    with pytest.raises(ConfigError, match=re.escape("cfg.json")) as info:
        load(path)
    assert "imagine.dit_deep" in str(info.value)


def test_yaml_float_without_dot_gets_a_hint(tmp_path: Path) -> None:
    path = tmp_path / "cfg.yaml"
    path.write_text("train:\n  lr: 1e-4\n")
    with pytest.raises(ConfigError, match=r"train\.lr.*1\.0e-4"):
        load(path)


# ----------------------------------------------------------------------------- overrides


def test_overrides_change_exactly_the_named_fields() -> None:
    base = preset("base")
    cfg = apply_overrides(
        base, ["imagine.dit_depth=4", "ablation.no_cfg=true", "sci.pre_steps=[0,2,6]"]
    )
    assert cfg.imagine.dit_depth == 4
    assert cfg.ablation.no_cfg is True
    assert cfg.sci.pre_steps == (0, 2, 6)
    assert changed_paths(base, cfg) == {"imagine.dit_depth", "ablation.no_cfg", "sci.pre_steps"}
    assert base == preset("base")  # the input is untouched


def test_override_with_same_value_changes_nothing() -> None:
    base = preset("base")
    assert apply_overrides(base, ["sci.pre_steps=[0,4,8]"]) == base
    assert apply_overrides(base, []) == base


def test_override_value_parsing() -> None:
    cfg = apply_overrides(
        preset("tiny"),
        [
            "train.lr=1e-4",
            "imagine.cfg_weight=2",
            "name=2024",
            "train.schedule=joint",
            "teacher.view_names=[front, left]",
            "policy.hidden_sizes=[32]",
            "imagine.p_drop = 0.25",
        ],
    )
    assert cfg.train.lr == pytest.approx(1e-4)
    assert type(cfg.imagine.cfg_weight) is float
    assert cfg.name == "2024"
    assert cfg.train.schedule == "joint"
    assert cfg.teacher.view_names == ("front", "left")
    assert cfg.teacher.num_views == 2
    assert cfg.policy.hidden_sizes == (32,)
    assert cfg.imagine.p_drop == 0.25


def test_later_override_wins() -> None:
    cfg = apply_overrides(preset("tiny"), ["imagine.dit_depth=3", "imagine.dit_depth=5"])
    assert cfg.imagine.dit_depth == 5


def test_overrides_are_validated_together_not_in_order() -> None:
    start = from_dict({"ablation": {"no_anchor": True}})
    for order in (
        ["ablation.no_anchor=false", "ablation.no_memory=true"],
        ["ablation.no_memory=true", "ablation.no_anchor=false"],
    ):
        cfg = apply_overrides(start, order)
        assert (cfg.ablation.no_anchor, cfg.ablation.no_memory) == (False, True)


@pytest.mark.parametrize(
    "override",
    [
        "imagine.dit_depth",  # no '='
        "=4",
        "imagine.nope=1",
        "nope.dit_depth=1",
        "imagine=3",
        "imagine.dit_depth.x=3",
        "imagine.dit_depth=abc",
        "imagine.dit_depth=4.5",
        "imagine.dit_depth=true",
        "ablation.no_cfg=maybe",
        "sci.pre_steps=[0, x]",
        "train.schedule=parallel",
        "train.lr=[1",
        "imagine.alpha_min=0.95",
        "imagine.p_drop=1",
    ],
)
def test_bad_override_names_the_override(override: str) -> None:
    with pytest.raises(ConfigError) as info:
        apply_overrides(preset("tiny"), ["focus.num_slots=5", override])
    assert override in str(info.value)


def test_override_errors_name_the_field() -> None:
    with pytest.raises(ConfigError, match=re.escape("imagine.alpha_min")):
        apply_overrides(preset("tiny"), ["imagine.alpha_min=0.95"])
    with pytest.raises(ConfigError, match="valid keys in 'imagine'"):
        apply_overrides(preset("tiny"), ["imagine.nope=1"])


def test_overrides_must_be_a_list_not_a_string() -> None:
    with pytest.raises(ConfigError, match="list"):
        apply_overrides(preset("tiny"), "imagine.dit_depth=4")


@pytest.fixture
def umask() -> Iterator[Callable[[int], None]]:
    """Set the process umask for one test; the old one is restored afterwards."""
    old = os.umask(0o022)
    os.umask(old)

    def set_umask(value: int) -> None:
        os.umask(value)

    yield set_umask
    os.umask(old)


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_every_atomic_write_follows_the_umask(
    tmp_path: Path, umask: Callable[[int], None], mask: int
) -> None:
    import torch

    from lifd.files import save_tensors_atomic, write_bytes_atomic, write_text_atomic

    umask(mask)
    expected = 0o666 & ~mask
    save(preset("tiny"), tmp_path / "config.yaml")
    save(preset("tiny"), tmp_path / "config.json")
    write_bytes_atomic(tmp_path / "a.bin", b"x")
    write_text_atomic(tmp_path / "record.json", "{}")
    save_tensors_atomic({"w": torch.zeros(2)}, tmp_path / "w.safetensors")
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir()}
    assert modes == dict.fromkeys(modes, expected)
    assert len(modes) == 5


def test_replaced_files_keep_their_permissions(
    tmp_path: Path, umask: Callable[[int], None]
) -> None:
    umask(0o022)
    path = tmp_path / "config.yaml"
    save(preset("tiny"), path)
    path.chmod(0o640)
    save(preset("base"), path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640


def test_save_into_a_missing_folder_names_the_file_not_a_temp(tmp_path: Path) -> None:
    target = tmp_path / "missing" / "cfg.yaml"
    with pytest.raises(ConfigError, match="missing") as info:
        save(preset("tiny"), target)
    assert str(target) in str(info.value)
    assert ".tmp" not in str(info.value)
