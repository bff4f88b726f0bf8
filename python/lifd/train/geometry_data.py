"""Stage 1's data from demo stores: the worlds' training views as :class:`GeometryBatch` es.

Every demo store (:mod:`lifd.data.schema`) records, every ``view_every``-th step, the seven
training views' RGB, metric depth, intrinsics and world-from-camera extrinsics, all rendered at
the same simulator instant. :class:`StoreGeometrySource` turns such steps into the batches that
:mod:`lifd.look.synthetic` makes from procedural scenes and stage 1
(:func:`lifd.train.look.train_look`) consumes; :class:`MixedGeometrySource` mixes the two kinds
by a weight. Whatever suite wrote the store (the UR5e families, MetaWorld) makes no difference.

Why this module lives in ``lifd.train``: it reads stores through :class:`lifd.data.schema.
DemoReader`, the schema of what ``lifd data generate`` writes, which is more than the store
foundation (:mod:`lifd.data.store`) the neural stages may import; only a trainer needs it.

One batch element is one stored view step of one episode:

- **Drawing.** A store is chosen uniformly, then one of its tasks uniformly, then one view step
  of that task's training episodes uniformly, so every store and every task weigh the same
  whatever their episode counts. Frame 0 is always the anchor (``front``, the policy camera:
  VGGT's world frame, as the teacher's anchor); the other S - 1 frames are a random ordered
  subset of the step's other views, so every view takes every position.
- **Images.** RGB goes through the one image path into E (:func:`lifd.look.images.
  images_to_tensor`), resized to ``encoder.image_size``.
- **Depth and cameras.** Depth (0 where a pixel sees nothing, also beyond ``max_depth``) is
  resampled to the same size by nearest neighbour (sampling at the target pixel's centre, never
  mixing a foreground and a background depth); the intrinsics move to the encoder's continuous
  pixel convention (principal point + 0.5, :func:`lifd.envs.cameras.to_look_intrinsics`) and
  scale with the image. The stored world-from-camera poses become camera-from-world and are
  re-expressed in the anchor's frame, so frame 0 is ``[I | 0]``.
- **Point maps.** Each valid pixel's centre is unprojected with its (resampled) depth and the
  (scaled) intrinsics and carried into the anchor's frame: point maps agree with depth and
  cameras exactly, by construction.
- **Tracks.** The stores record no point tracks (the generator writes RGB-D and cameras only).
  All views of a step are rendered at one instant, so a surface point's track across the frames
  is a projection: ``num_tracks`` anchor pixels that see a surface are unprojected and projected
  into every frame; a frame sees the point when it lands inside the image and that frame's own
  depth there agrees (within 2 % + 1 cm, as :mod:`lifd.look.synthetic`), the depth test the
  renderer's body-point projection makes. Derived tracks keep the track loss (eq. 9's
  ``lambda_track`` term) on real images instead of switching it off; their only error is the
  depth's float16 rounding and the nearest-pixel depth lookup.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

from lifd.data.schema import DemoReader
from lifd.errors import ConfigError, InvalidInputError, SchemaMismatchError
from lifd.look.images import images_to_tensor
from lifd.look.synthetic import GeometryBatch, synthetic_scenes

__all__ = [
    "MixedGeometrySource",
    "StoreGeometrySource",
    "cat_batches",
    "tracks_from_depth",
]

_VIEW_FIELDS = ("has_views", "views_rgb", "views_depth", "intrinsics", "extrinsics")
# Seeds of held-out draws start here, as stage 1's procedural held-out scenes.
_HELD_OUT_SEED = 1_000_000_000


@dataclass(frozen=True)
class _Frame:
    """One stored view step: the store, the episode, the step, the anchor's view index."""

    store: int
    episode: int
    step: int
    anchor: int
    others: tuple[int, ...]


def cat_batches(batches: Sequence[GeometryBatch]) -> GeometryBatch:
    """Concatenate batches along B (same S, H, W and number of tracks).

    Args:
        batches: at least one batch.

    Returns:
        One :class:`GeometryBatch` of the summed batch size.
    """
    if len(batches) == 1:
        return batches[0]
    parts = [vars(b) for b in batches]
    return GeometryBatch(**{k: torch.cat([p[k] for p in parts]) for k in parts[0]})


def tracks_from_depth(
    depth: Tensor,
    world_points: Tensor,
    valid: Tensor,
    extrinsics: Tensor,
    intrinsics: Tensor,
    num_tracks: int,
    generator: torch.Generator,
) -> tuple[Tensor, Tensor, Tensor]:
    """Tracks of anchor pixels through every frame of one static multi-view set, with visibility.

    ``num_tracks`` anchor pixels that see a surface are drawn (without replacement; pixels
    without a surface only when too few have one, and then marked invisible), their surface
    points (``world_points`` of frame 0) projected into every frame, and a frame sees a point
    when it projects inside the image, in front of the camera, and the frame's depth at that
    pixel agrees within ``2 % z + 1 cm``.

    Args:
        depth: (S, H, W) depth along each optical axis (0 where invalid).
        world_points: (S, H, W, 3) in frame 0's coordinates.
        valid: (S, H, W) bool.
        extrinsics: (S, 3, 4) camera-from-frame-0.
        intrinsics: (S, 3, 3) in continuous pixel coordinates (pixel centres at index + 0.5).
        num_tracks: N.
        generator: the draw of query pixels.

    Returns:
        ``query_points`` (N, 2) pixel (x, y) centres in frame 0, ``tracks`` (S, N, 2) and
        ``track_visible`` (S, N) bool (frame 0 is the query itself, visible where valid).
    """
    views, height, width = depth.shape
    flat_valid = valid[0].reshape(-1)
    weights = flat_valid.to(torch.float32) + 1e-12
    idx = torch.multinomial(weights, num_tracks, replacement=False, generator=generator)  # (N,)
    rows, cols = idx // width, idx % width
    query = torch.stack((cols.to(torch.float32) + 0.5, rows.to(torch.float32) + 0.5), dim=-1)
    anchor = world_points[0].reshape(-1, 3)[idx]  # (N, 3)
    rot, trans = extrinsics[..., :3], extrinsics[..., 3]
    cam = anchor[None] @ rot.transpose(-1, -2) + trans[:, None]  # (S, N, 3)
    z = cam[..., 2]
    proj = cam @ intrinsics.transpose(-1, -2)
    uv = proj[..., :2] / z.clamp(min=1e-6)[..., None]
    inside = (z > 1e-3) & (uv[..., 0] >= 0) & (uv[..., 0] < width) & (uv[..., 1] >= 0)
    inside &= uv[..., 1] < height
    col = uv[..., 0].floor().clamp(0, width - 1).long()
    row = uv[..., 1].floor().clamp(0, height - 1).long()
    seen = depth.reshape(views, -1).gather(1, row * width + col)
    seen_valid = valid.reshape(views, -1).gather(1, row * width + col)
    query_valid = flat_valid[idx]  # (N,)
    visible = inside & seen_valid & ((seen - z).abs() < 0.02 * z + 0.01) & query_valid[None]
    tracks = torch.where(inside[..., None], uv, torch.zeros_like(uv))
    tracks[0] = query
    visible[0] = query_valid
    return query, tracks, visible


def _missing_fields(reader: DemoReader) -> list[str]:
    names = {f.name for f in reader.store.fields}
    return [n for n in _VIEW_FIELDS if n not in names]


class StoreGeometrySource:
    """Stage-1 batches from the training views of one or more demo stores.

    The module docstring says how a batch element is drawn and converted. Episodes are split
    once, per store and task, into training and held-out ones (a task with one episode keeps it
    for training); :meth:`__call__` draws from the training episodes, :meth:`held_out` from the
    held-out ones.

    Args:
        stores: demo store folders, each with training views.
        image_size: the encoder's square input side (``encoder.image_size``).
        views: S frames per element, the anchor first; at most the stores' view count.
        num_tracks: N tracks per element.
        anchor: the anchor camera's name (``front``, the policy camera).
        held_out: fraction of each task's episodes held out, in [0, 1).
        max_depth: depth beyond this [m] counts as background (invalid); 0: no limit.
        seed: the split and every draw derive from it.

    Raises:
        SchemaMismatchError: a store without training views (the message names the store and
            the missing fields) or an episode that lacks the anchor view or has too few views.
        ConfigError: no store, a store without any view step, or a bad count.
        StoreIOError: a folder that is not a store.
    """

    def __init__(
        self,
        stores: Sequence[str | os.PathLike[str]],
        *,
        image_size: int,
        views: int,
        num_tracks: int = 16,
        anchor: str = "front",
        held_out: float = 0.2,
        max_depth: float = 0.0,
        seed: int = 0,
    ) -> None:
        if not stores:
            raise ConfigError("StoreGeometrySource needs at least one demo store")
        if views < 1 or num_tracks < 1 or image_size < 1:
            raise ConfigError(
                f"need views, num_tracks and image_size >= 1, got {views}, {num_tracks}, "
                f"{image_size}"
            )
        if not 0.0 <= held_out < 1.0:
            raise ConfigError(f"held_out must be in [0, 1), got {held_out}")
        self.paths = [Path(p) for p in stores]
        self.image_size, self.views, self.num_tracks = image_size, views, num_tracks
        self.max_depth, self.seed, self.anchor = max_depth, seed, anchor
        self.readers: list[DemoReader] = []
        # Per store: task -> (training frames, held-out frames).
        self.train_groups: list[list[list[_Frame]]] = []
        self.held_groups: list[list[list[_Frame]]] = []
        rng = np.random.default_rng(seed)
        for s, path in enumerate(self.paths):
            reader = DemoReader(path)
            missing = _missing_fields(reader)
            if missing:
                raise SchemaMismatchError(
                    f"demo store {str(path)!r} has no training views for stage 1: it lacks the "
                    f"field(s) {missing} (generate it with views, e.g. lifd data generate "
                    "--views ...)"
                )
            self.readers.append(reader)
            tasks: dict[str, list[int]] = {}
            for i in reader.episodes(success=None):
                tasks.setdefault(reader.meta(i).task, []).append(i)
            train: list[list[_Frame]] = []
            held: list[list[_Frame]] = []
            for task in sorted(tasks):
                episodes = [int(e) for e in rng.permutation(tasks[task])]
                n_held = math.floor(held_out * len(episodes)) if len(episodes) > 1 else 0
                if held_out > 0 and len(episodes) > 1:
                    n_held = max(1, n_held)
                frames = [self._frames(s, e) for e in episodes]
                t = [f for fs in frames[n_held:] for f in fs]
                h = [f for fs in frames[:n_held] for f in fs]
                if t:
                    train.append(t)
                if h:
                    held.append(h)
            if not train:
                raise ConfigError(f"demo store {str(path)!r} has no step with training views")
            self.train_groups.append(train)
            self.held_groups.append(held)

    def _frames(self, store: int, episode: int) -> list[_Frame]:
        reader = self.readers[store]
        cameras = reader.meta(episode).cameras
        where = f"demo store {str(self.paths[store])!r}, episode {episode}"
        if self.anchor not in cameras:
            raise SchemaMismatchError(
                f"{where}: no anchor view {self.anchor!r} among its views {list(cameras)}"
            )
        if len(cameras) < self.views:
            raise SchemaMismatchError(
                f"{where}: {len(cameras)} training views, fewer than the {self.views} frames "
                "asked for"
            )
        a = cameras.index(self.anchor)
        others = tuple(i for i in range(len(cameras)) if i != a)
        return [_Frame(store, episode, int(t), a, others) for t in reader.view_steps(episode)]

    @property
    def has_held_out(self) -> bool:
        """Whether some task of some store holds episodes out."""
        return any(self.held_groups)

    def describe(self) -> list[dict[str, Any]]:
        """Per store: path, episodes and view steps drawn from (training / held out), tasks."""
        out = []
        for path, train, held in zip(self.paths, self.train_groups, self.held_groups, strict=True):
            out.append(
                {
                    "path": str(path),
                    "tasks": len(train),
                    "train_frames": sum(len(g) for g in train),
                    "held_out_frames": sum(len(g) for g in held),
                }
            )
        return out

    def draw(
        self, batch: int, seed: int, *, held_out: bool = False, store: int | None = None
    ) -> GeometryBatch:
        """``batch`` elements drawn with their own generator seeded by ``seed``.

        Args:
            batch: B > 0.
            seed: the same seed gives the same batch.
            held_out: draw from the held-out episodes (falls back to the training ones where
                no task holds any out).
            store: draw from this store (index into ``stores``) only; None: all of them.

        Returns:
            A :class:`GeometryBatch` of B elements, S = ``views`` frames each, the anchor first,
            at ``image_size`` px.
        """
        gen = torch.Generator().manual_seed(seed)
        groups = self.held_groups if held_out and self.has_held_out else self.train_groups
        stores = [i for i, g in enumerate(groups) if g and store in (None, i)]
        if not stores:
            raise ConfigError(f"demo store {store} holds no episodes to draw from")
        items = []
        for _ in range(batch):
            s = stores[int(torch.randint(len(stores), (1,), generator=gen))]
            task = groups[s][int(torch.randint(len(groups[s]), (1,), generator=gen))]
            frame = task[int(torch.randint(len(task), (1,), generator=gen))]
            order = torch.randperm(len(frame.others), generator=gen)[: self.views - 1]
            chosen = [frame.anchor, *(frame.others[int(i)] for i in order)]
            items.append(self._element(frame, chosen, gen))
        return cat_batches(items)

    def __call__(self, step: int) -> GeometryBatch:
        """Not used directly by stage 1 (see :class:`MixedGeometrySource`); one element."""
        return self.draw(1, self.seed * 10_000_019 + step)

    def read(
        self,
        episode: int,
        step: int,
        cameras: Sequence[str] | None = None,
        *,
        store: int = 0,
        seed: int = 0,
    ) -> GeometryBatch:
        """One stored view step as a batch of one, the anchor first.

        Args:
            episode: the episode in store ``store``.
            step: a step of it that carries training views.
            cameras: the other frames' camera names in order (default: all the episode's
                other views in stored order).
            store: index into ``stores``.
            seed: the draw of the track queries.

        Returns:
            A :class:`GeometryBatch` with B = 1 and S = 1 + len(cameras).

        Raises:
            InvalidInputError: a step without views or an unknown camera name.
        """
        frames = {f.step: f for f in self._frames(store, episode)}
        frame = frames.get(int(step))
        if frame is None:
            raise InvalidInputError(f"episode {episode}, step {step} carries no training views")
        names = self.readers[store].meta(episode).cameras
        if cameras is None:
            chosen = [frame.anchor, *frame.others]
        else:
            unknown = [c for c in cameras if c not in names or c == self.anchor]
            if unknown:
                raise InvalidInputError(
                    f"cameras {unknown} are not among the non-anchor views {list(names)}"
                )
            chosen = [frame.anchor, *(names.index(c) for c in cameras)]
        return self._element(frame, chosen, torch.Generator().manual_seed(seed))

    def held_out(self, count: int, batch: int, *, store: int | None = None) -> list[GeometryBatch]:
        """``count`` fixed held-out batches of ``batch`` elements (unseen seeds).

        Args:
            count: batches.
            batch: B per batch.
            store: only this store's held-out episodes (per-suite scores); None: all stores.
        """
        return [
            self.draw(batch, _HELD_OUT_SEED + i, held_out=True, store=store) for i in range(count)
        ]

    def _element(self, frame: _Frame, chosen: list[int], gen: torch.Generator) -> GeometryBatch:
        """One element: the chosen views of one stored step as a batch of one."""
        store = self.readers[frame.store].store
        t, e = frame.step, frame.episode
        pick = np.asarray(chosen)
        rgb = np.asarray(store.read(e, "views_rgb", t, t + 1))[0][pick]  # (S, h, w, 3)
        depth_np = np.asarray(store.read(e, "views_depth", t, t + 1))[0][pick]
        k_np = np.asarray(store.read(e, "intrinsics", t, t + 1))[0][pick]
        pose_np = np.asarray(store.read(e, "extrinsics", t, t + 1))[0][pick]  # world-from-cam
        size = self.image_size
        images = images_to_tensor(rgb, size)  # (S, 3, size, size)
        h, w = depth_np.shape[-2:]
        depth = torch.from_numpy(depth_np.astype(np.float32))
        depth = torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0).clamp(min=0.0)
        if (h, w) != (size, size):
            depth = F.interpolate(depth[:, None], size=(size, size), mode="nearest-exact")[:, 0]
        valid = depth > 0
        if self.max_depth > 0:
            valid &= depth <= self.max_depth
        depth = torch.where(valid, depth, torch.zeros_like(depth))

        # Intrinsics: pixel-index convention (centres at integers) -> continuous (+ 0.5), then
        # scaled with the image (continuous coordinates scale linearly).
        k = torch.from_numpy(k_np.astype(np.float64))
        k[:, 0, 2] += 0.5
        k[:, 1, 2] += 0.5
        k[:, 0] *= size / w
        k[:, 1] *= size / h
        # World-from-camera -> camera-from-world, then relative to the anchor (frame 0).
        pose = torch.from_numpy(pose_np.astype(np.float64))
        rot = pose[:, :3, :3].transpose(-1, -2)  # (S, 3, 3) camera-from-world
        trans = -(rot @ pose[:, :3, 3:])[..., 0]
        r0, t0 = rot[:1], trans[:1]
        rel_rot = rot @ r0.transpose(-1, -2)
        rel_trans = trans - (rel_rot @ t0[..., None])[..., 0]
        extrinsics = torch.cat((rel_rot, rel_trans[..., None]), dim=-1)  # (S, 3, 4)

        # Point maps: unproject pixel centres with depth, carry into frame 0.
        jj, ii = torch.meshgrid(
            torch.arange(size, dtype=torch.float64) + 0.5,
            torch.arange(size, dtype=torch.float64) + 0.5,
            indexing="xy",
        )
        pix = torch.stack((jj, ii, torch.ones_like(jj)), dim=-1).reshape(-1, 3)  # (HW, 3)
        rays = pix @ torch.linalg.inv(k).transpose(-1, -2)  # (S, HW, 3), z = 1
        cam_pts = rays * depth.reshape(len(chosen), -1, 1).to(torch.float64)
        points = (cam_pts - rel_trans[:, None]) @ rel_rot  # R^T (x - t) for each row
        points = points * valid.reshape(len(chosen), -1, 1)
        world_points = points.reshape(len(chosen), size, size, 3).to(torch.float32)

        ext32, k32 = extrinsics.to(torch.float32), k.to(torch.float32)
        query, tracks, visible = tracks_from_depth(
            depth, world_points, valid, ext32, k32, self.num_tracks, gen
        )
        return GeometryBatch(
            images=images[None].contiguous(),
            depth=depth[None],
            world_points=world_points[None],
            valid=valid[None],
            extrinsics=ext32[None],
            intrinsics=k32[None],
            query_points=query[None],
            tracks=tracks[None],
            track_visible=visible[None],
        )


class MixedGeometrySource:
    """Stage-1 batches mixing procedural scenes and stored view steps by a weight.

    Each element of step ``i``'s batch is procedural with probability ``procedural_weight``
    (the count is a binomial draw seeded by ``seed`` and ``i``), else a stored step; the
    procedural elements come first. With weight 1 (or no stores) this is exactly stage 1's
    default procedural source; a resumed run sees the same batches as an uninterrupted one.

    Args:
        stores: the store source, or None (procedural only).
        procedural_weight: in [0, 1]; must be 1 without stores.
        batch_size: B.
        views: S (the store source's ``views`` when it is given).
        image_size: the encoder's input side.
        seed: ``train.seed``.
        num_tracks: N (the store source's when it is given).

    Raises:
        ConfigError: a weight outside [0, 1], a weight below 1 without stores, or sizes that
            disagree with the store source's.
    """

    def __init__(
        self,
        stores: StoreGeometrySource | None,
        *,
        procedural_weight: float,
        batch_size: int,
        views: int,
        image_size: int,
        seed: int,
        num_tracks: int = 16,
    ) -> None:
        if not 0.0 <= procedural_weight <= 1.0:
            raise ConfigError(f"the procedural weight must be in [0, 1], got {procedural_weight}")
        if stores is None and procedural_weight < 1.0:
            raise ConfigError(
                f"a procedural weight of {procedural_weight} leaves the rest to demo stores, "
                "but none was given"
            )
        if stores is not None and (
            (stores.views, stores.image_size, stores.num_tracks) != (views, image_size, num_tracks)
        ):
            raise ConfigError(
                f"the store source makes {stores.views} frames at {stores.image_size} px with "
                f"{stores.num_tracks} tracks, but {views}, {image_size}, {num_tracks} were asked"
            )
        self.stores, self.weight = stores, procedural_weight
        self.batch_size, self.views, self.image_size = batch_size, views, image_size
        self.seed, self.num_tracks = seed, num_tracks

    def counts(self, step: int) -> tuple[int, int]:
        """(procedural, stored) element counts of step ``step``'s batch."""
        if self.stores is None or self.weight >= 1.0:
            return self.batch_size, 0
        if self.weight <= 0.0:
            return 0, self.batch_size
        gen = torch.Generator().manual_seed(self.seed * 7_919 + step)
        draws = torch.rand(self.batch_size, generator=gen) < self.weight
        n = int(draws.sum())
        return n, self.batch_size - n

    def __call__(self, step: int) -> GeometryBatch:
        """Step ``step``'s training batch: (B, S, ...) as :class:`GeometryBatch` documents."""
        n_proc, n_store = self.counts(step)
        step_seed = self.seed * 10_000_019 + step
        parts = []
        if n_proc:
            parts.append(
                synthetic_scenes(
                    n_proc, self.views, self.image_size, num_tracks=self.num_tracks, seed=step_seed
                )
            )
        if n_store and self.stores is not None:
            parts.append(self.stores.draw(n_store, step_seed))
        return cat_batches(parts)

    def describe(self) -> list[dict[str, Any]]:
        """The data sources with their weights, for the run's report.

        Every store has an equal share of ``1 - procedural_weight`` (stores are drawn
        uniformly).
        """
        out: list[dict[str, Any]] = []
        if self.weight > 0:
            out.append({"source": "procedural", "weight": self.weight})
        if self.stores is not None and self.weight < 1.0:
            share = (1.0 - self.weight) / len(self.stores.paths)
            for row in self.stores.describe():
                out.append({"source": "store", "weight": share, **row})
        return out
