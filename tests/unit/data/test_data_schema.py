"""The demo store's schema: fields, metadata, the writer's zero filling and the reader."""

from __future__ import annotations

import numpy as np
import pytest

from lifd.data.schema import (
    SCHEMA_VERSION,
    DemoMeta,
    DemoReader,
    demo_fields,
    gripper_from_width,
    parse_resolution,
    width_from_gripper,
    write_demo,
)
from lifd.data.store import EpisodeStore, Field
from lifd.errors import (
    ConfigError,
    InvalidInputError,
    SchemaMismatchError,
    ShapeError,
    UnknownFieldError,
)

VIEWS = ("front", "top")


def _meta(steps, **kw):
    base = {
        "suite": "ur5e",
        "task": "OM",
        "instruction": "take the pink block out of the bowl",
        "index": 0,
        "seed": 7,
        "success": True,
        "attempts": 1,
        "steps": steps,
        "cameras": VIEWS,
        "resolution": (32, 24),
        "view_resolution": (20, 16),
        "view_every": 3,
        "base_seed": 0,
        "lifd_version": "test",
        "schema_version": SCHEMA_VERSION,
        "extra": {"world_from_base": np.eye(4).tolist()},
    }
    base.update(kw)
    return DemoMeta(**base)


def _episode(rng, steps=8, view_every=3, v=2):
    data = {
        "rgb": rng.integers(0, 255, (steps, 24, 32, 3), dtype=np.uint8),
        "proprio": rng.normal(size=(steps, 13)).astype(np.float32),
        "action": rng.normal(size=(steps, 7)).astype(np.float32),
    }
    idx = np.arange(0, steps, view_every)
    s = len(idx)
    pose = np.tile(np.eye(4, dtype=np.float32), (s, v, 1, 1))
    pose[..., :3, 3] = rng.normal(size=(s, v, 3))
    views = {
        "step": idx,
        "views_rgb": rng.integers(1, 255, (s, v, 16, 20, 3), dtype=np.uint8),
        "views_depth": rng.uniform(0.5, 2.0, (s, v, 16, 20)).astype(np.float16),
        "intrinsics": np.tile(np.eye(3, dtype=np.float32) * 20, (s, v, 1, 1)),
        "extrinsics": pose,
    }
    return data, views


def test_demo_fields_follow_the_documented_table():
    fields = demo_fields("ur5e", (32, 24), VIEWS, view_resolution=20)
    by_name = {f.name: f for f in fields}
    assert [f.name for f in fields] == [
        "rgb",
        "proprio",
        "action",
        "has_views",
        "views_rgb",
        "views_depth",
        "intrinsics",
        "extrinsics",
    ]
    assert by_name["rgb"].shape == (24, 32, 3)  # (H, W, 3) from (W, H)
    assert by_name["rgb"].compression == "lz4"
    assert by_name["proprio"].shape == (13,)
    assert by_name["action"].shape == (7,)
    assert by_name["views_rgb"].shape == (2, 20, 20, 3)
    assert by_name["views_depth"].dtype == "f16"
    assert by_name["extrinsics"].shape == (2, 4, 4)
    assert by_name["has_views"].shape == ()
    # No views: only the policy stream; a custom suite gives its own sizes.
    bare = demo_fields("mine", 16, [], proprio_dim=4, action_dim=4)
    assert [(f.name, f.shape) for f in bare] == [
        ("rgb", (16, 16, 3)),
        ("proprio", (4,)),
        ("action", (4,)),
    ]
    assert demo_fields("metaworld", 16, [])[1].shape == (4,)


@pytest.mark.parametrize(
    ("value", "expected"),
    [(96, (96, 96)), ("112", (112, 112)), ("128x96", (128, 96)), ((64, 48), (64, 48))],
)
def test_resolutions_parse(value, expected):
    assert parse_resolution(value) == expected


@pytest.mark.parametrize("value", [0, 8, 5000, "big", "64x", (64, 48, 3), True, (64.5, 64)])
def test_impossible_resolutions_are_refused(value):
    with pytest.raises(ConfigError, match="resolution"):
        parse_resolution(value)


def test_bad_schema_arguments():
    with pytest.raises(ConfigError, match="unknown suite 'nope'"):
        demo_fields("nope", 64, [])
    with pytest.raises(ConfigError, match="distinct"):
        demo_fields("ur5e", 64, ["front", "front"])
    with pytest.raises(ConfigError, match="positive"):
        demo_fields("ur5e", 64, [], proprio_dim=0)


def test_gripper_normalisation_round_trips():
    w = np.array([0.0, 0.02, 0.085, 0.1])
    g = gripper_from_width(w, 0.085)
    np.testing.assert_allclose(g, [0.0, 0.02 / 0.085, 1.0, 1.0])  # clipped at fully open
    np.testing.assert_allclose(width_from_gripper(g[:3], 0.085), w[:3])


def test_meta_round_trips_and_refuses_foreign_metadata():
    meta = _meta(8)
    d = meta.to_dict()
    assert d["cameras"] == list(VIEWS)
    assert d["world_from_base"] == np.eye(4).tolist()
    assert DemoMeta.from_dict(d) == meta
    with pytest.raises(SchemaMismatchError, match="seed"):
        DemoMeta.from_dict({k: v for k, v in d.items() if k != "seed"})


def test_write_and_read_back_with_zero_filled_views(tmp_path):
    rng = np.random.default_rng(0)
    fields = demo_fields("ur5e", (32, 24), VIEWS, view_resolution=(20, 16))
    data, views = _episode(rng)
    with EpisodeStore.create(tmp_path / "demos", fields) as store:
        # Small chunks: the zero filling crosses chunk boundaries.
        assert write_demo(store, _meta(8), data, views, chunk=3) == 0
        assert write_demo(store, _meta(8, index=1, task="SA"), data, views) == 1
    reader = DemoReader(tmp_path / "demos")
    assert len(reader) == 2
    assert reader.has_views
    assert reader.episodes(task="SA") == [1]
    assert reader.meta(0).seed == 7
    ep = reader.store.episode(0)
    np.testing.assert_array_equal(ep["rgb"], data["rgb"])
    np.testing.assert_array_equal(ep["action"], data["action"])
    np.testing.assert_array_equal(ep["has_views"], [1, 0, 0, 1, 0, 0, 1, 0])
    np.testing.assert_array_equal(reader.view_steps(0), [0, 3, 6])
    assert not ep["views_rgb"][1].any()
    assert not ep["extrinsics"][5].any()
    got = reader.views(0)
    np.testing.assert_array_equal(got["views_rgb"], views["views_rgb"])
    np.testing.assert_array_equal(got["extrinsics"], views["extrinsics"])
    assert got["views_depth"].dtype == np.float32
    np.testing.assert_array_equal(got["views_depth"], views["views_depth"].astype(np.float32))
    one = reader.views(1, [3])
    assert one["views_rgb"].shape == (1, 2, 16, 20, 3)
    with pytest.raises(InvalidInputError, match=r"steps \[4\] carry no training views"):
        reader.views(0, [4])


def test_a_rejected_episode_is_aborted_and_earlier_ones_stay(tmp_path):
    rng = np.random.default_rng(1)
    fields = demo_fields("ur5e", (32, 24), VIEWS, view_resolution=(20, 16))
    data, views = _episode(rng)
    with EpisodeStore.create(tmp_path / "demos", fields) as store:
        write_demo(store, _meta(8), data, views)
        broken = dict(data, proprio=data["proprio"][:, :5])  # wrong width, found mid-write
        with pytest.raises(ShapeError, match="proprio"):
            write_demo(store, _meta(8, index=1), broken, views, chunk=4)
        with pytest.raises(InvalidInputError, match="give views"):
            write_demo(store, _meta(8, index=1), data)
        with pytest.raises(InvalidInputError, match=r"meta\.steps"):
            write_demo(store, _meta(5, index=1), data, views)
        bad_steps = dict(views, step=np.array([0, 9, 3]))
        with pytest.raises(InvalidInputError, match="increase"):
            write_demo(store, _meta(8, index=1), data, bad_steps)
        write_demo(store, _meta(8, index=2), data, views)  # the store still works
    reader = DemoReader(tmp_path / "demos")
    assert [reader.meta(i).index for i in range(len(reader))] == [0, 2]
    reader.store.verify()


def test_reader_refuses_other_stores_and_view_less_ones(tmp_path):
    with EpisodeStore.create(tmp_path / "other", [Field("x", "f32", (2,))]) as store:
        store.begin_episode({})
        store.append({"x": np.zeros(2, np.float32)})
        store.end_episode()
    with pytest.raises(SchemaMismatchError, match="not a demo store"):
        DemoReader(tmp_path / "other")
    rng = np.random.default_rng(2)
    data, _ = _episode(rng)
    with EpisodeStore.create(tmp_path / "bare", demo_fields("ur5e", (32, 24), [])) as store:
        write_demo(store, _meta(8, cameras=()), data)
        with pytest.raises(InvalidInputError, match="no training-view fields"):
            write_demo(store, _meta(8), data, _episode(rng)[1])
    reader = DemoReader(tmp_path / "bare")
    assert not reader.has_views
    assert reader.view_steps(0).size == 0
    with pytest.raises(UnknownFieldError, match="no training views"):
        reader.views(0)
