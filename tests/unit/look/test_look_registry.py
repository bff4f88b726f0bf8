"""Shipped weights by name: the registry resolves a name to exactly the recorded bytes."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch
from safetensors.torch import save_file

from lifd.config import apply_overrides, preset
from lifd.errors import CheckpointError, ConfigError
from lifd.look.encoder import LookEncoder
from lifd.look.provenance import describe_start, sha256_file, starting_weights
from lifd.look.registry import (
    ENV_VAR,
    PACKAGE_DIR,
    is_weights_name,
    register_weights,
    resolve_weights,
    shipped_weights,
)
from lifd.train.fixture import SMALL_OVERRIDES

NAME = "lifd-test-geo"


@pytest.fixture(scope="module")
def enc_cfg():
    return apply_overrides(preset("tiny"), list(SMALL_OVERRIDES)).encoder


@pytest.fixture
def registry(tmp_path, monkeypatch, enc_cfg):
    """A registry folder holding one set of weights, found through ``LIFD_WEIGHTS_PATH``."""
    torch.manual_seed(7)
    made = LookEncoder(replace(enc_cfg, lora_rank=0))
    source = tmp_path / "backbone.safetensors"
    save_file(made.vggt.state_dict(), source)
    folder = tmp_path / "registry"
    record = {"preset": "tiny", "recipe": {"name": "test"}, "data_seeds": [0], "commit": "abc"}
    entry = register_weights(source, NAME, record, folder)
    monkeypatch.setenv(ENV_VAR, str(folder))
    return entry


def _reference(encoder: LookEncoder, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(3)
    images = torch.rand(2, 3, size, size, generator=gen)
    encoder.eval()
    with torch.no_grad():
        out = encoder(images)
        assert out.depth is not None
        return out.depth, encoder.encode(images)


def test_a_name_loads_exactly_its_recorded_bytes(registry, enc_cfg):
    assert registry.sha256 == sha256_file(registry.path)
    assert registry.bytes == registry.path.stat().st_size
    assert json.loads(registry.path.with_suffix(".json").read_text())["commit"] == "abc"
    assert NAME in shipped_weights()
    # The reference: the same file loaded by its path.
    torch.manual_seed(1)
    by_path = LookEncoder(enc_cfg)
    by_path.load_backbone(registry.path)
    torch.manual_seed(1)
    by_name = LookEncoder(replace(enc_cfg, weights=NAME))
    by_name.load_backbone(NAME)
    for got, want in zip(
        _reference(by_name, enc_cfg.image_size),
        _reference(by_path, enc_cfg.image_size),
        strict=True,
    ):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
    start = by_name.origin["start"]
    assert start["kind"] == "shipped"
    assert start["name"] == NAME
    assert start["sha256"] == registry.sha256
    assert start["commit"] == "abc"
    assert describe_start(start) == f"shipped {NAME} sha256 {registry.sha256}"
    assert describe_start(starting_weights("")) == "random init"


def test_an_extra_folder_argument_registers_too(tmp_path, registry, monkeypatch):
    monkeypatch.delenv(ENV_VAR)
    assert NAME not in shipped_weights()
    resolved = resolve_weights(NAME, extra=[registry.path.parent])
    assert resolved is not None
    assert resolved.shipped is not None
    assert resolved.path == registry.path


def test_an_unknown_name_lists_the_shipped_ones(registry):
    with pytest.raises(ConfigError, match=f"lifd-nope.*shipped: .*{NAME}"):
        resolve_weights("lifd-nope")


def test_a_changed_file_is_a_checkpoint_error(registry, enc_cfg):
    data = bytearray(registry.path.read_bytes())
    data[-1] ^= 0xFF
    registry.path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="do not match their record"):
        resolve_weights(NAME)
    with pytest.raises(CheckpointError, match="do not match their record"):
        LookEncoder(enc_cfg).load_backbone(NAME)


def test_paths_stay_paths(tmp_path):
    assert resolve_weights("") is None
    assert not is_weights_name("model.safetensors")
    assert not is_weights_name("runs/look/backbone")
    assert is_weights_name("lifd-tiny-geo")
    resolved = resolve_weights(str(tmp_path / "model.safetensors"))
    assert resolved is not None
    assert resolved.shipped is None


def test_the_package_registry_is_package_data():
    # The folder exists in the source tree (maturin packs python/lifd whole); whatever it
    # holds has a readable record.
    assert PACKAGE_DIR.is_dir()
    for entry in shipped_weights().values():
        assert entry.sha256
