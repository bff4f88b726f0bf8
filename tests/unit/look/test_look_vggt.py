"""GeoVGGT against the official VGGT: exact state-dict layout and the tiny reference outputs."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lifd.config import preset
from lifd.errors import InvalidDtypeError, NonFiniteError, ShapeError
from lifd.look import dpt
from lifd.look.vggt import GeoVGGT

ART = Path(__file__).resolve().parents[2] / "artifacts" / "vggt"
DENSE = {"atol": 2e-5, "rtol": 1e-4}
TRACK = {"atol": 1e-4, "rtol": 1e-4}


def manifest(name: str) -> dict[str, tuple[tuple[int, ...], str]]:
    tensors = json.loads((ART / name).read_text())["tensors"]
    return {t["name"]: (tuple(t["shape"]), t["dtype"]) for t in tensors}


def layout(model: torch.nn.Module) -> dict[str, tuple[tuple[int, ...], str]]:
    return {
        k: (tuple(v.shape), str(v.dtype).removeprefix("torch."))
        for k, v in model.state_dict().items()
    }


def test_paper_preset_has_exactly_the_vggt_1b_state_dict():
    expected = manifest("vggt_1b_state_dict.json")
    with torch.device("meta"):
        model = GeoVGGT(preset("paper").encoder)
    got = layout(model)
    assert sorted(set(expected) - set(got)) == []
    assert sorted(set(got) - set(expected)) == []
    mismatched = {k: (got[k], expected[k]) for k in expected if got[k] != expected[k]}
    assert mismatched == {}
    assert sum(v.numel() for v in model.state_dict().values()) == 1_256_537_516
    assert not model.aggregator.patch_embed.mask_token.requires_grad


def test_tiny_preset_has_exactly_the_tiny_reference_state_dict():
    assert layout(GeoVGGT(preset("tiny").encoder)) == manifest("vggt_tiny_state_dict.json")


@pytest.fixture(scope="module")
def tiny() -> GeoVGGT:
    model = GeoVGGT(preset("tiny").encoder)
    model.load_state_dict(load_file(ART / "tiny_reference_weights.safetensors"), strict=True)
    return model.eval()


@pytest.fixture(scope="module")
def ref() -> dict[str, torch.Tensor]:
    return load_file(ART / "tiny_reference_io.safetensors")


@pytest.fixture(scope="module")
def case1(tiny: GeoVGGT, ref: dict[str, torch.Tensor]):
    with torch.no_grad():
        return tiny(ref["case1.images"], ref["case1.query_points"])


def test_aggregator_tokens_match_reference(case1, ref):
    assert len(case1.layers) == 6
    for i, layer in enumerate(case1.layers):
        torch.testing.assert_close(layer, ref[f"case1.inter.aggregated_tokens.{i}"], **DENSE)


def test_patch_embedding_matches_reference(tiny, ref):
    agg = tiny.aggregator
    x = ((ref["case1.images"] - agg.mean) / agg.std).reshape(2, 3, 84, 126)
    with torch.no_grad():
        tokens = agg.patch_embed(x)
    torch.testing.assert_close(tokens, ref["case1.inter.patch_embed_x_norm_patchtokens"], **DENSE)


def test_pose_encodings_match_reference_per_iteration(case1, ref):
    assert len(case1.pose_enc_list) == 4
    for i, pose in enumerate(case1.pose_enc_list):
        torch.testing.assert_close(pose, ref[f"case1.pose_enc_list.{i}"], **DENSE)
    torch.testing.assert_close(case1.pose_enc, ref["case1.pose_enc"], **DENSE)


@pytest.mark.parametrize("name", ["depth", "depth_conf", "world_points", "world_points_conf"])
def test_dense_outputs_match_reference(case1, ref, name):
    torch.testing.assert_close(getattr(case1, name), ref[f"case1.{name}"], **DENSE)


def test_tracks_match_reference(case1, ref):
    for i, track in enumerate(case1.track_list):
        torch.testing.assert_close(track, ref[f"case1.track_list.{i}"], **TRACK)
    torch.testing.assert_close(case1.track, ref["case1.track"], **TRACK)
    torch.testing.assert_close(case1.vis, ref["case1.vis"], **TRACK)
    torch.testing.assert_close(case1.conf, ref["case1.conf"], **TRACK)


def test_as_dict_uses_vggt_names(case1):
    names = set(case1.as_dict())
    assert {"pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"} <= names
    assert {"track", "vis", "conf"} <= names


def test_batch_items_are_independent_and_square_input_skips_interpolation(tiny):
    # Like the reference's case2: square 112 px (the positional table is used as is), B=2, S=3.
    images = torch.rand(2, 3, 3, 112, 112, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        both = tiny(images)
        first = tiny(images[:1])
    torch.testing.assert_close(both.depth[:1], first.depth, **DENSE)
    torch.testing.assert_close(both.pose_enc[:1], first.pose_enc, **DENSE)
    assert both.depth.shape == (2, 3, 112, 112, 1)
    assert both.world_points.shape == (2, 3, 112, 112, 3)


def test_frame_chunking_does_not_change_dense_values(tiny, monkeypatch):
    images = torch.rand(1, 3, 3, 56, 84, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        whole = tiny(images).depth
        monkeypatch.setattr(dpt, "_FRAME_CHUNK", 1)
        chunked = tiny(images).depth
    torch.testing.assert_close(chunked, whole, atol=1e-6, rtol=1e-6)


def test_first_frame_defines_the_world_frame(tiny):
    # Frame 0 has its own camera/register tokens, so swapping frames changes the cameras.
    images = torch.rand(1, 2, 3, 28, 28, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        a = tiny(images).pose_enc
        b = tiny(images.flip(1)).pose_enc
    assert not torch.allclose(a, b.flip(1), atol=1e-3)


def test_heads_can_be_left_out():
    model = GeoVGGT(preset("tiny").encoder, heads=("depth",))
    assert model.camera_head is None
    assert model.track_head is None
    out = model(torch.rand(1, 1, 3, 28, 28))
    assert out.pose_enc is None
    assert out.depth is not None
    with pytest.raises(ValueError, match="unknown heads"):
        GeoVGGT(preset("tiny").encoder, heads=("camera", "normals"))


@pytest.mark.parametrize(
    ("images", "error", "match"),
    [
        (torch.rand(3, 28, 28), ShapeError, r"\(S, 3, H, W\)"),
        (torch.rand(1, 1, 4, 28, 28), ShapeError, r"\(S, 3, H, W\)"),
        (torch.rand(1, 1, 3, 30, 28), ShapeError, "multiples of the patch size 14"),
        (torch.rand(1, 0, 3, 28, 28), ShapeError, "empty"),
        (torch.full((1, 1, 3, 28, 28), float("nan")), NonFiniteError, "NaN"),
        (torch.zeros(1, 1, 3, 28, 28, dtype=torch.uint8), InvalidDtypeError, "floating point"),
    ],
)
def test_bad_images_raise_clear_errors(tiny, images, error, match):
    with pytest.raises(error, match=match):
        tiny(images)


@pytest.mark.parametrize(
    ("queries", "error", "match"),
    [
        (torch.rand(2, 3, 2), ShapeError, "query_points"),
        (torch.rand(1, 3, 3), ShapeError, "query_points"),
        (torch.rand(1, 0, 2), ShapeError, "empty"),
        (torch.tensor([[[1.0, float("inf")]]]), NonFiniteError, "query_points"),
    ],
)
def test_bad_query_points_raise_clear_errors(tiny, queries, error, match):
    with pytest.raises(error, match=match):
        tiny(torch.rand(1, 2, 3, 28, 28), queries)


def test_a_positional_table_of_the_training_size_serves_another_input_size():
    # The paper preset feeds 224 px to VGGT-1B's 518 px table; the tiny reference weights
    # (a 112 px table) at 56 px input exercise the same path cheaply.
    cfg = replace(preset("tiny").encoder, image_size=56, pos_embed_size=112)
    model = GeoVGGT(cfg)
    assert layout(model) == manifest("vggt_tiny_state_dict.json")
    model.load_state_dict(load_file(ART / "tiny_reference_weights.safetensors"), strict=True)
    with torch.no_grad():
        out = model.eval()(torch.rand(1, 2, 3, 56, 56))
    assert out.depth is not None
    assert out.depth.shape[:4] == (1, 2, 56, 56)
    assert torch.isfinite(out.depth).all()
