"""Stage 1 from demo stores: batches, geometry, anchor, mixing, errors, one training step."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from geometry_store import procedural_view_store

from lifd.cli.main import main
from lifd.config import apply_overrides, preset
from lifd.data.schema import demo_fields
from lifd.data.store import EpisodeStore
from lifd.errors import ConfigError, SchemaMismatchError
from lifd.look.synthetic import synthetic_scenes
from lifd.train.geometry_data import MixedGeometrySource, StoreGeometrySource
from lifd.train.look import synthetic_source, train_look
from lifd.train.options import RunOptions

SMALL = ["encoder.image_size=28", "encoder.depth=4", "encoder.patch_embed_depth=1"]
SMALL += ["encoder.dpt_layers=[0,1,2,3]"]


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def views_store(tmp_path_factory):
    """3 episodes x 2 steps of procedural scenes, 7 views, 28 px, tasks A and B."""
    return procedural_view_store(tmp_path_factory.mktemp("views") / "store")


@pytest.fixture(scope="module")
def small():
    return apply_overrides(preset("tiny"), SMALL)


def test_batches_have_the_procedural_sources_shapes(views_store):
    path, _ = views_store
    source = StoreGeometrySource([path], image_size=28, views=4, seed=1)
    got = source.draw(3, seed=5)
    ref = synthetic_scenes(3, 4, 28)
    for name, value in vars(ref).items():
        assert getattr(got, name).shape == value.shape, name
        assert getattr(got, name).dtype == value.dtype, name
    assert got.images.min() >= 0
    assert got.images.max() <= 1
    for name in ("depth", "world_points", "extrinsics", "intrinsics", "tracks"):
        assert torch.isfinite(getattr(got, name)).all(), name
    # Frame 0 is the world frame.
    eye = torch.cat((torch.eye(3), torch.zeros(3, 1)), -1)
    torch.testing.assert_close(got.extrinsics[:, 0], eye.expand(3, 3, 4), atol=1e-5, rtol=0)
    assert got.pose_enc.shape == (3, 4, 9)
    # The same seed gives the same batch.
    again = source.draw(3, seed=5)
    assert all(torch.equal(getattr(got, k), getattr(again, k)) for k in vars(got))


def test_a_stored_step_reproduces_the_exact_scene(views_store):
    # The store keeps the schema's conventions (pixel-index intrinsics, world-from-camera poses
    # in a world that is not camera 0's); reading it back gives the scene's own geometry.
    path, scenes = views_store
    source = StoreGeometrySource([path], image_size=28, views=7, held_out=0.0)
    got = source.read(1, 1)
    ref = scenes[(1, 1)]
    torch.testing.assert_close(got.images, ref.images, atol=0.5 / 255 + 1e-6, rtol=0)
    assert torch.equal(got.valid, ref.valid)
    torch.testing.assert_close(got.depth, ref.depth, rtol=1e-3, atol=1e-4)
    torch.testing.assert_close(got.intrinsics, ref.intrinsics)
    torch.testing.assert_close(got.extrinsics, ref.extrinsics, atol=1e-4, rtol=0)
    torch.testing.assert_close(got.world_points, ref.world_points, atol=5e-3, rtol=0)


def test_point_maps_agree_with_depth_and_cameras(views_store):
    path, _ = views_store
    batch = StoreGeometrySource([path], image_size=28, views=5, seed=3).draw(2, seed=11)
    rng = np.random.default_rng(0)
    checked = 0
    for b in range(2):
        for s in range(5):
            k_inv = torch.linalg.inv(batch.intrinsics[b, s].double())
            rot = batch.extrinsics[b, s, :, :3].double()
            trans = batch.extrinsics[b, s, :, 3].double()
            for i, j in rng.integers(0, 28, (20, 2)):
                d = float(batch.depth[b, s, i, j])
                if not batch.valid[b, s, i, j]:
                    assert d == 0.0
                    assert torch.equal(batch.world_points[b, s, i, j], torch.zeros(3))
                    continue
                cam = d * (k_inv @ torch.tensor([j + 0.5, i + 0.5, 1.0], dtype=torch.float64))
                first = rot.T @ (cam - trans)  # camera s -> frame 0
                torch.testing.assert_close(
                    batch.world_points[b, s, i, j].double(), first, atol=1e-5, rtol=1e-5
                )
                checked += 1
    assert checked > 50


def test_tracks_follow_the_surface_point_and_its_visibility(views_store):
    path, _ = views_store
    batch = StoreGeometrySource([path], image_size=28, views=7, seed=2).draw(2, seed=4)
    b, s_, n = batch.track_visible.shape
    anchor_pts = batch.world_points[:, 0].reshape(b, -1, 3)
    for e in range(b):
        q = batch.query_points[e]
        idx = (q[:, 1].floor() * 28 + q[:, 0].floor()).long()
        torch.testing.assert_close(batch.tracks[e, 0], q)
        point = anchor_pts[e, idx]  # (N, 3) the queries' surface points, frame 0
        for s in range(1, s_):
            rot, trans = batch.extrinsics[e, s, :, :3], batch.extrinsics[e, s, :, 3]
            cam = point @ rot.T + trans
            uv = (cam @ batch.intrinsics[e, s].T)[:, :2] / cam[:, 2:]
            for t in range(n):
                if not batch.track_visible[e, s, t]:
                    continue
                torch.testing.assert_close(batch.tracks[e, s, t], uv[t], atol=1e-3, rtol=0)
                x, y = batch.tracks[e, s, t].floor().long().tolist()
                # Frame s sees a surface at the point's depth where the track lands.
                z = float(cam[t, 2])
                assert abs(float(batch.depth[e, s, y, x]) - z) < 0.02 * z + 0.01
    assert batch.track_visible[:, 1:].any()
    assert not batch.track_visible[:, 1:].all()  # some points leave the view or are hidden


def test_the_anchor_comes_first_wherever_it_is_stored(tmp_path):
    names = ("top", "back", "front", "left")
    path, scenes = procedural_view_store(tmp_path / "s", episodes=2, views=4, names=names)
    source = StoreGeometrySource([path], image_size=28, views=3, seed=0)
    # The scene's camera 0 is stored first ("top" here); the anchor "front" is stored third.
    stored_front = {k: v.images[0, 2] for k, v in scenes.items()}
    batch = source.draw(6, seed=1)
    for e in range(6):
        first = batch.images[e, 0]
        assert any(torch.allclose(first, im, atol=1e-2) for im in stored_front.values())
    ep = source.read(0, 0, ["left"])
    torch.testing.assert_close(ep.images[0, 0], scenes[(0, 0)].images[0, 2], atol=1e-2, rtol=0)
    torch.testing.assert_close(ep.images[0, 1], scenes[(0, 0)].images[0, 3], atol=1e-2, rtol=0)


def test_draws_cover_every_task_and_view_and_hold_episodes_out(views_store):
    path, scenes = views_store
    source = StoreGeometrySource([path], image_size=28, views=2, seed=0, held_out=0.4)
    (row,) = source.describe()
    assert row["tasks"] == 2
    assert row["held_out_frames"] > 0
    assert row["train_frames"] + row["held_out_frames"] == len(scenes)
    # Frame 1 takes each of the six other views across draws.
    firsts = {k: v.images[0] for k, v in scenes.items()}
    seen = set()
    batch = source.draw(40, seed=3)
    for e in range(40):
        for img in firsts.values():
            for v in range(1, 7):
                if torch.allclose(batch.images[e, 1], img[v], atol=1e-2):
                    seen.add(v)
    assert seen == set(range(1, 7))


def test_a_mixed_source_draws_both_kinds_by_the_weight(views_store, small):
    path, _ = views_store
    stores = StoreGeometrySource([path], image_size=28, views=3, seed=0)
    mixed = MixedGeometrySource(
        stores, procedural_weight=0.3, batch_size=8, views=3, image_size=28, seed=0
    )
    counts = [mixed.counts(i) for i in range(200)]
    share = sum(p for p, _ in counts) / (8 * 200)
    assert abs(share - 0.3) < 4 * math.sqrt(0.3 * 0.7 / 1600)
    assert all(p + s == 8 for p, s in counts)
    step = next(i for i, (p, s) in enumerate(counts) if p and s)
    batch = mixed(step)
    p, _ = counts[step]
    proc = synthetic_scenes(p, 3, 28, seed=step)
    assert torch.equal(batch.images[:p], proc.images)  # procedural first, the seed of the step
    assert batch.images.shape[0] == 8
    rows = mixed.describe()
    assert [r["source"] for r in rows] == ["procedural", "store"]
    assert [r["weight"] for r in rows] == pytest.approx([0.3, 0.7])
    # Weight 1 is stage 1's procedural default, batch for batch.
    alone = MixedGeometrySource(
        None, procedural_weight=1.0, batch_size=2, views=3, image_size=28, seed=0
    )
    ref = synthetic_source(small, 2, 3)(7)
    assert torch.equal(alone(7).images, ref.images)
    only = MixedGeometrySource(
        stores, procedural_weight=0.0, batch_size=4, views=3, image_size=28, seed=0
    )
    assert only.counts(3) == (0, 4)
    with pytest.raises(ConfigError, match="none was given"):
        MixedGeometrySource(
            None, procedural_weight=0.5, batch_size=2, views=3, image_size=28, seed=0
        )


def test_a_store_without_views_or_anchor_is_refused_by_name(tmp_path, views_store):
    bare = tmp_path / "bare"
    EpisodeStore.create(bare, demo_fields("ur5e", 16, ())).close()
    with pytest.raises(SchemaMismatchError, match=r"bare.*views_rgb"):
        StoreGeometrySource([bare], image_size=28, views=2)
    path, _ = views_store
    with pytest.raises(SchemaMismatchError, match="anchor view 'nowhere'"):
        StoreGeometrySource([path], image_size=28, views=2, anchor="nowhere")
    with pytest.raises(SchemaMismatchError, match="fewer than the 8 frames"):
        StoreGeometrySource([path], image_size=28, views=8)


def test_one_stage_1_step_on_stored_views_is_finite_and_reported(tmp_path, views_store, small):
    path, _ = views_store
    run = train_look(
        small,
        tmp_path / "run",
        views=3,
        held_out=1,
        stores=[path],
        procedural_weight=0.5,
        options=RunOptions(steps=1, batch_size=2, progress=False),
    )
    for metrics in (run.before, run.after, run.history[0]):
        assert all(math.isfinite(v) for v in metrics.values()), metrics
    assert {"loss_cam", "loss_depth", "loss_pmap", "loss_track"} <= set(run.history[0])
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    enc = report["encoder"]
    assert enc["start"] == {"kind": "random init"}
    assert enc["adaptation"]["steps"] == 1
    assert enc["adaptation"]["trains"] == "lora + heads"
    data = enc["adaptation"]["data"]
    assert [(d["source"], d["weight"]) for d in data] == [("procedural", 0.5), ("store", 0.5)]
    assert data[1]["path"] == str(path)


def test_a_procedural_run_reports_its_source_and_a_file_start(tmp_path, small):
    weights = tmp_path / "w.safetensors"
    weights.write_bytes(b"not read here")
    from lifd.look.provenance import sha256_file, starting_weights

    start = starting_weights(str(weights))
    assert start == {"kind": "file", "path": str(weights), "sha256": sha256_file(weights)}
    run = train_look(
        small,
        tmp_path / "run",
        views=2,
        held_out=1,
        options=RunOptions(steps=1, batch_size=1, progress=False),
    )
    report = json.loads((run.out_dir / "report.json").read_text())
    assert report["encoder"]["adaptation"]["data"] == [{"source": "procedural", "weight": 1.0}]


def test_cli_trains_on_several_stores_and_names_a_store_without_views(
    tmp_path, views_store, capsys
):
    path, _ = views_store
    other, _ = procedural_view_store(tmp_path / "other", episodes=2, views=3, seed=1)
    out = tmp_path / "run"
    sets = [a for s in SMALL for a in ("--set", s)]
    args = ["train", "look", "--store", str(path), "--store", str(other), "--views", "3"]
    args += ["--procedural-weight", "0.25", "--steps", "1", "--batch-size", "2", "--quiet"]
    assert main([*args, "--out", str(out), "--preset", "tiny", *sets]) == 0
    data = json.loads((out / "report.json").read_text())["encoder"]["adaptation"]["data"]
    assert [d["weight"] for d in data] == pytest.approx([0.25, 0.375, 0.375])
    assert "procedural 0.25" in capsys.readouterr().out
    bare = tmp_path / "bare"
    EpisodeStore.create(bare, demo_fields("ur5e", 16, ())).close()
    code = main(["train", "look", "--store", str(bare), "--out", str(tmp_path / "x"), *sets])
    assert code != 0
    err = capsys.readouterr().err
    assert "bare" in err
    assert "views_depth" in err
    code = main(["train", "look", "--procedural-weight", "0.5", "--out", str(tmp_path / "y")])
    assert code != 0
    assert "--procedural-weight" in capsys.readouterr().err


@pytest.mark.slow  # a real UR5e store (MuJoCo episodes) and 40 stage-1 steps
def test_stage_1_on_a_generated_store_lowers_every_loss_and_the_held_out_depth_error(
    tmp_path, small, no_gl
):
    pytest.importorskip("mujoco")
    from lifd.data.generate import GenerateConfig, generate
    from lifd.errors import GLUnavailableError

    gen = GenerateConfig(
        tasks=("LR", "OM"), demos=2, resolution=(32, 32), view_resolution=(56, 56), view_every=8
    )
    try:
        generate(gen, tmp_path / "demos", progress=False)
    except GLUnavailableError as exc:  # pragma: no cover (machines without EGL/OSMesa)
        no_gl(exc)
    torch.manual_seed(0)
    run = train_look(
        small,
        tmp_path / "run",
        views=3,
        held_out=2,
        stores=[tmp_path / "demos"],
        options=RunOptions(steps=40, batch_size=4, progress=False),
    )
    for key in ("loss", "loss_cam", "loss_depth", "loss_pmap", "loss_track"):
        first = sum(r[key] for r in run.history[:5]) / 5
        last = sum(r[key] for r in run.history[-5:]) / 5
        assert last < first, (key, first, last)
    assert run.after["depth_abs_rel"] < run.before["depth_abs_rel"]
    assert run.after["loss"] < run.before["loss"]
    data = run.encoder["adaptation"]["data"]
    assert [d["source"] for d in data] == ["store"]
    assert data[0]["held_out_frames"] > 0
