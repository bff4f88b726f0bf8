"""Tests of lifd.look.tracker against the upstream VGGT reference data (tests/artifacts/vggt)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lifd.errors import (
    ConfigError,
    InvalidDtypeError,
    InvalidInputError,
    NonFiniteError,
    ShapeError,
)
from lifd.look.tracker import Tracker

ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts" / "vggt"
PREFIX = "track_head.tracker."
TINY = {"latent_dim": 16, "hidden_size": 32, "corr_levels": 4, "corr_radius": 2}
ONE_B = {"latent_dim": 128, "hidden_size": 384, "corr_levels": 7, "corr_radius": 4}


def _manifest(name: str) -> dict[str, tuple[list[int], str]]:
    tensors = json.loads((ARTIFACTS / name).read_text())["tensors"]
    return {
        t["name"][len(PREFIX) :]: (t["shape"], t["dtype"])
        for t in tensors
        if t["name"].startswith(PREFIX)
    }


@pytest.fixture(scope="module")
def reference_io() -> dict[str, torch.Tensor]:
    return load_file(ARTIFACTS / "tiny_reference_io.safetensors")


@pytest.fixture(scope="module")
def tiny_tracker() -> Tracker:
    weights = load_file(ARTIFACTS / "tiny_reference_weights.safetensors")
    state = {k[len(PREFIX) :]: v for k, v in weights.items() if k.startswith(PREFIX)}
    tracker = Tracker(**TINY)
    tracker.load_state_dict(state, strict=True)
    return tracker.eval()


def test_matches_upstream_outputs(tiny_tracker, reference_io):
    query = reference_io["case1.query_points"]  # (1, 3, 2), images 84 x 126
    fmaps = reference_io["case1.inter.track_feature_maps"]  # (1, 2, 16, 42, 63)
    with torch.no_grad():
        coords, vis, conf = tiny_tracker(query, fmaps, iters=4)
    assert len(coords) == 4
    for i, estimate in enumerate(coords):
        expected = reference_io[f"case1.track_list.{i}"]
        torch.testing.assert_close(estimate, expected, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(coords[-1], reference_io["case1.track"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(vis, reference_io["case1.vis"], atol=1e-4, rtol=1e-4)
    assert conf is not None
    torch.testing.assert_close(conf, reference_io["case1.conf"], atol=1e-4, rtol=1e-4)


def test_frame_zero_is_the_query_and_batch_items_are_independent(tiny_tracker, reference_io):
    query = reference_io["case1.query_points"]
    fmaps = reference_io["case1.inter.track_feature_maps"]
    # Item 1 tracks other points on reversed frames; item 0 must not notice it is batched.
    query_b = torch.cat([query, torch.tensor([[[5.0, 70.0], [120.0, 10.0], [60.5, 3.25]]])])
    fmaps_b = torch.cat([fmaps, fmaps.flip(1)])
    with torch.no_grad():
        single, vis1, _ = tiny_tracker(query, fmaps, iters=2)
        batched, vis2, _ = tiny_tracker(query_b, fmaps_b, iters=2)
    torch.testing.assert_close(batched[-1][:1], single[-1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(vis2[:1], vis1, atol=1e-5, rtol=1e-5)
    for estimate in batched:
        torch.testing.assert_close(estimate[:, 0], query_b, atol=1e-5, rtol=0)
    # Frame 1 of item 1 is a different frame from its frame 0, so the point must have moved.
    assert not torch.allclose(batched[-1][1, 1], query_b[1], atol=1e-3)


def test_state_dict_order_matches_tiny_manifest():
    manifest = _manifest("vggt_tiny_state_dict.json")
    state = Tracker(**TINY).state_dict()
    assert list(state) == list(manifest)
    assert {k: list(v.shape) for k, v in state.items()} == {k: s for k, (s, _) in manifest.items()}


def test_1b_tracker_matches_checkpoint_manifest():
    manifest = _manifest("vggt_1b_state_dict.json")
    assert len(manifest) > 200  # the 1B manifest really lists the tracker
    with torch.device("meta"):
        tracker = Tracker(**ONE_B)
    state = tracker.state_dict()
    assert set(state) == set(manifest)
    for key, tensor in state.items():
        shape, dtype = manifest[key]
        assert list(tensor.shape) == shape, key
        assert str(tensor.dtype) == f"torch.{dtype}", key


def test_without_conf_head():
    tracker = Tracker(**TINY, predict_conf=False).eval()
    assert not any(k.startswith("conf_predictor") for k in tracker.state_dict())
    with torch.no_grad():
        coords, vis, conf = tracker(torch.tensor([[[3.0, 4.0]]]), torch.randn(1, 3, 16, 8, 10))
    assert conf is None
    assert vis.shape == (1, 3, 1)
    assert coords[0].shape == (1, 3, 1, 2)


def test_gradients_reach_the_features():
    torch.manual_seed(0)
    tracker = Tracker(**TINY)
    fmaps = torch.randn(1, 2, 16, 8, 10, requires_grad=True)
    coords, vis, conf = tracker(torch.tensor([[[3.0, 4.0], [7.5, 2.0]]]), fmaps, iters=2)
    assert conf is not None
    (coords[-1].sum() + vis.sum() + conf.sum()).backward()
    assert fmaps.grad is not None
    assert float(fmaps.grad.abs().sum()) > 0
    assert tracker.query_ref_token.grad is not None


GOOD_Q = torch.zeros(1, 3, 2)
GOOD_F = torch.zeros(1, 2, 16, 6, 7)


@pytest.mark.parametrize(
    ("query", "fmaps", "iters", "error", "match"),
    [
        (torch.zeros(3, 2), GOOD_F, 1, ShapeError, "query_points"),
        (torch.zeros(1, 3, 3), GOOD_F, 1, ShapeError, "query_points"),
        (GOOD_Q, torch.zeros(2, 16, 6, 7), 1, ShapeError, "fmaps"),
        (GOOD_Q, torch.zeros(1, 2, 8, 6, 7), 1, ShapeError, "fmaps"),
        (GOOD_Q, torch.zeros(2, 2, 16, 6, 7), 1, ShapeError, "batch"),
        (torch.zeros(1, 0, 2), GOOD_F, 1, ShapeError, "empty"),
        (GOOD_Q, torch.zeros(1, 2, 16, 6, 7, dtype=torch.int64), 1, InvalidDtypeError, "fmaps"),
        (GOOD_Q.numpy(), GOOD_F, 1, InvalidDtypeError, "query_points"),
        (torch.tensor([[[1.0, float("nan")]]]), GOOD_F, 1, NonFiniteError, "query_points"),
        (torch.tensor([[[float("inf"), 1.0]]]), GOOD_F, 1, NonFiniteError, "query_points"),
        (GOOD_Q, GOOD_F, 0, InvalidInputError, "iters"),
    ],
)
def test_bad_inputs_raise_named_errors(query, fmaps, iters, error, match):
    tracker = Tracker(**TINY)
    with pytest.raises(error, match=match):
        tracker(query, fmaps, iters=iters)


def test_bad_config_raises():
    with pytest.raises(ConfigError, match="num_heads"):
        Tracker(**{**TINY, "hidden_size": 30})
    with pytest.raises(ConfigError, match="latent_dim"):
        Tracker(**{**TINY, "latent_dim": 18})
    with pytest.raises(ConfigError, match="corr_levels"):
        Tracker(**{**TINY, "corr_levels": 0})
