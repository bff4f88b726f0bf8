"""Frozen-feature caches of a demo store: LST, teacher targets and sampled scenes per step.

Shapes: T steps of an episode, K training-view steps of it, V views, N LST tokens, M scene
tokens, d width, P proprioception, A action, L language width.

The encoder E is frozen after stage 1 and the teacher after stage 2, so what they compute from a
demo store never changes within later stages: it is computed once and kept in episode stores
(``lifd.data.store``, window sampling in Rust) beside the run. Each cache is a folder named by
a key that hashes everything its content depends on, so a changed store, other weights or
another resolution make a new cache instead of reusing a stale one:

- ``frames-<key>``: per policy step ``lst`` (N, d), ``proprio`` (P,), ``action`` (A,),
  ``language`` (L,) and ``view_row`` (row of the step in the views cache, -1 without views);
  key = demo store content + encoder weights + image size + language encoder + occluded
  copies. Each demo episode is one frames episode (metadata ``source`` = its demo index,
  ``occluded`` = 0), followed by its occluded copies (``occluded`` = 1, 2, ...: the same steps
  with the policy image covered by random gray squares, see :func:`build_frames`).
- ``views-<key>`` (same key): per training-view step ``views_lst`` (V, N, d) and ``step``, one
  episode per frames episode (a copy repeats its source's views: the teacher sees every scene
  unmasked).
- ``targets-<key>``: aligned with the frames, ``target`` (M, d) = ``S*_t`` and ``target_mask``
  (true on steps with training views); key = frames key + teacher weights.
- ``scenes-<key>``: aligned with the frames, ``scene`` (M, d): Imagine's ``Ŝ_t`` with memory
  carried from each episode's first step, as deployed; key = frames key + Imagine weights +
  J + CFG weight + seed.

A cache is built in a temporary folder and renamed into place when whole, so an interrupted
build leaves no half cache that a later run would trust.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn
from tqdm import tqdm

from lifd.data.store import EpisodeStore, Field
from lifd.envs.occlusion import MAX_OCCLUDED_FRACTION, occlude_squares
from lifd.errors import InvalidInputError, UnknownFieldError
from lifd.imagine.model import Imagine
from lifd.look.images import images_to_tensor

__all__ = [
    "DemoFields",
    "build_frames",
    "build_scenes",
    "build_targets",
    "file_fingerprint",
    "module_fingerprint",
    "open_cache",
    "store_fingerprint",
]

_FORMAT = "lifd-train-cache-1"


@dataclass(frozen=True)
class DemoFields:
    """Names of the demo store's fields and metadata that the caches read.

    Attributes:
        rgb: (H, W, 3) u8 policy (anchor) view per step.
        proprio: (P,) f32 proprioception per step.
        action: (A,) f32 demonstrated action per step.
        has_views: () u8 / bool, nonzero on steps that carry training views.
        views: (V, H, W, 3) u8 training views, anchor first (zero on other steps).
        instruction: episode metadata key of the instruction string.
    """

    rgb: str = "rgb"
    proprio: str = "proprio"
    action: str = "action"
    has_views: str = "has_views"
    views: str = "views_rgb"
    instruction: str = "instruction"


def store_fingerprint(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a store folder's content: every file's relative name and bytes."""
    root = Path(path)
    digest = hashlib.sha256(_FORMAT.encode())
    for file in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = file.relative_to(root).as_posix()
        if rel.startswith(".") or "/." in rel:
            continue  # lock files and temporaries of a writer are not content
        digest.update(rel.encode() + b"\0")
        with file.open("rb") as f:
            while chunk := f.read(1 << 20):
                digest.update(chunk)
    return digest.hexdigest()


def module_fingerprint(module: nn.Module | None) -> str:
    """SHA-256 of a module's state dict (names, dtypes, shapes, bytes); ``"none"`` for None."""
    if module is None:
        return "none"
    digest = hashlib.sha256()
    for name, value in sorted(module.state_dict().items()):
        t = value.detach().cpu().contiguous()
        digest.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return digest.hexdigest()


def file_fingerprint(*parts: str) -> str:
    """A short cache key from the fingerprints and settings it depends on."""
    return hashlib.sha256("\n".join((_FORMAT, *parts)).encode()).hexdigest()[:20]


Encode = Callable[[Tensor], Tensor]
"""(B, 3, H, W) images in [0, 1] -> (B, N, d) LST."""


def _batched(fn: Encode, x: Tensor, chunk: int) -> Tensor:
    if x.shape[0] == 0:
        raise InvalidInputError("nothing to encode")
    return torch.cat([fn(x[i : i + chunk]) for i in range(0, x.shape[0], chunk)])


def _build(final: Path, write: Callable[[Path], None]) -> Path:
    """Run ``write(tmp)`` and rename the finished folder to ``final``."""
    if final.is_dir():
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        write(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        os.replace(tmp, final)
    except OSError:  # another process finished the same cache first
        shutil.rmtree(tmp, ignore_errors=True)
    return final


def _check_demo(store: EpisodeStore, names: DemoFields) -> None:
    have = {f.name for f in store.fields}
    for name in (names.rgb, names.proprio, names.action, names.has_views, names.views):
        if name not in have:
            raise UnknownFieldError(
                f"the demo store {store.path!r} has no field {name!r} (fields: {sorted(have)})"
            )
    if len(store) == 0:
        raise InvalidInputError(f"the demo store {store.path!r} holds no episode")


def open_cache(path: str | os.PathLike[str]) -> EpisodeStore:
    """Open a finished cache folder read-only."""
    return EpisodeStore.open(path)


@torch.no_grad()
def build_frames(
    demo_path: str | os.PathLike[str],
    cache_root: str | os.PathLike[str],
    encode: Encode,
    encoder_key: str,
    image_size: int,
    language: Callable[[str], Tensor],
    language_key: str,
    *,
    names: DemoFields = DemoFields(),
    chunk: int = 64,
    occluded_copies: int = 0,
    progress: bool = False,
) -> tuple[Path, Path]:
    """LST of every policy frame and of every training view of a demo store (cached).

    With ``occluded_copies`` = k > 0 every demo episode is followed by k copies whose policy
    images are covered by random gray squares (the evaluation's occluders,
    ``lifd.envs.occlusion.occlude_squares``, one square), a fresh mask per step covering a
    fraction drawn uniformly from [0, 0.6] (the occlusion sweep's range). Proprioception,
    actions and training views are the source's, so Imagine learns to complete the scene
    toward the unmasked teacher's targets from what its memory kept (ours; the paper names no
    training augmentation). The masks are drawn from a generator seeded by (demo index, copy),
    so a rebuilt cache is identical.

    Args:
        demo_path: the demo store folder.
        cache_root: where cache folders live.
        encode: the frozen E, (B, 3, S, S) -> (B, N, d).
        encoder_key: fingerprint of E's weights (:func:`module_fingerprint`).
        image_size: S, the encoder's input size; frames are resized to it.
        language: instruction -> (L,) embedding ``e_L``.
        language_key: the language encoder's id.
        names: the demo store's field names.
        chunk: images per encoder call.
        occluded_copies: occluded copies of each demo episode (>= 0).
        progress: show a progress bar.

    Returns:
        ``(frames folder, views folder)``.

    Raises:
        InvalidInputError: A negative or non-integer ``occluded_copies``.
    """
    if isinstance(occluded_copies, bool) or not isinstance(occluded_copies, int):
        raise InvalidInputError(f"occluded_copies must be an int, got {occluded_copies!r}")
    if occluded_copies < 0:
        raise InvalidInputError(f"occluded_copies must be >= 0, got {occluded_copies}")
    demo = EpisodeStore.open(demo_path)
    _check_demo(demo, names)
    parts = [store_fingerprint(demo_path), encoder_key, str(image_size), language_key]
    if occluded_copies:  # keeps the key of caches built before copies existed
        parts.append(f"occluded-{occluded_copies}")
    key = file_fingerprint(*parts)
    root = Path(cache_root)
    frames_dir, views_dir = root / f"frames-{key}", root / f"views-{key}"
    if frames_dir.is_dir() and views_dir.is_dir():
        return frames_dir, views_dir
    fields = {f.name: f for f in demo.fields}
    views_shape = fields[names.views].shape
    probe = encode(images_to_tensor(np.zeros((1, 1, 1, 3), np.uint8), image_size))
    n, d = probe.shape[-2:]
    lang_dim = int(language("probe").shape[-1])
    frame_fields = [
        Field("lst", "f32", (n, d)),
        Field("proprio", "f32", fields[names.proprio].shape),
        Field("action", "f32", fields[names.action].shape),
        Field("language", "f32", (lang_dim,)),
        Field("view_row", "i64"),
    ]
    view_fields = [Field("views_lst", "f32", (views_shape[0], n, d)), Field("step", "i64")]

    def write(frames_tmp: Path) -> None:
        views_tmp = views_dir.with_name(f".{views_dir.name}.{os.getpid()}.build")
        shutil.rmtree(views_tmp, ignore_errors=True)
        with (
            EpisodeStore.create(frames_tmp / "store", frame_fields) as fout,
            EpisodeStore.create(views_tmp / "store", view_fields) as vout,
        ):
            for index in tqdm(range(len(demo)), desc="encode demos", disable=not progress):
                meta = demo.meta(index)
                instruction = str(meta.get(names.instruction, ""))
                raw = np.asarray(demo.read(index, names.rgb))  # (T, H, W, 3)
                has = np.asarray(demo.read(index, names.has_views)).reshape(-1) != 0
                steps = np.flatnonzero(has)
                view_row = np.full(len(has), -1, np.int64)
                view_row[steps] = np.arange(len(steps))
                views_lst = None
                if len(steps):
                    views = np.concatenate(  # (K, V, H, W, 3), one decoded step each
                        [demo.read(index, names.views, int(s), int(s) + 1) for s in steps]
                    )
                    imgs = images_to_tensor(views, image_size)
                    flat = _batched(encode, imgs.flatten(0, 1), chunk)
                    views_lst = flat.reshape(len(steps), -1, n, d).numpy()
                emb = language(instruction) if instruction else torch.zeros(lang_dim)
                common = {
                    "proprio": np.asarray(demo.read(index, names.proprio), np.float32),
                    "action": np.asarray(demo.read(index, names.action), np.float32),
                    "language": np.repeat(emb.numpy()[None], len(has), axis=0),
                    "view_row": view_row,
                }
                for copy in range(occluded_copies + 1):
                    images = raw if copy == 0 else _occluded(raw, index, copy)
                    lst = _batched(encode, images_to_tensor(images, image_size), chunk)
                    vout.begin_episode({"source": index, "occluded": copy})
                    if views_lst is not None:
                        vout.extend({"views_lst": views_lst, "step": steps.astype(np.int64)})
                    vout.end_episode()
                    head = {"source": index, "occluded": copy, "instruction": instruction}
                    fout.begin_episode({**head, **_small(meta)})
                    fout.extend({"lst": lst.float().numpy(), **common})
                    fout.end_episode()
        _build(views_dir, lambda tmp: _move_into(views_tmp, tmp))
        shutil.rmtree(views_tmp, ignore_errors=True)

    _build(frames_dir, write)
    return frames_dir, views_dir


def _occluded(images: NDArray[np.uint8], index: int, copy: int) -> NDArray[np.uint8]:
    """(T, H, W, 3) images, each covered by one gray square of a fraction ~ U(0, 0.6)."""
    rng = np.random.default_rng([index, copy, 0x0CC])
    out = np.empty_like(images)
    for t, image in enumerate(images):
        fraction = float(rng.uniform(0.0, MAX_OCCLUDED_FRACTION))
        out[t] = occlude_squares(image, fraction, seed=rng).images
    return out


def _move_into(src: Path, dst: Path) -> None:
    for item in src.iterdir():
        os.replace(item, dst / item.name)
    src.rmdir()


def _small(meta: dict[str, Any]) -> dict[str, Any]:
    """The metadata worth copying into a cache (task, seed, success)."""
    return {k: meta[k] for k in ("task", "seed", "success", "suite") if k in meta}


def iter_view_rows(views: EpisodeStore) -> Iterator[tuple[int, Tensor]]:
    """(episode, (K, V, N, d) view LST) of every episode of a views cache (K may be 0)."""
    for index in range(len(views)):
        if views.lengths[index] == 0:
            continue
        yield index, torch.from_numpy(np.array(views.read(index, "views_lst")))


@torch.no_grad()
def build_targets(
    frames_dir: Path,
    views_dir: Path,
    targets: Callable[[Tensor], Tensor],
    teacher_key: str,
    *,
    chunk: int = 64,
    progress: bool = False,
) -> Path:
    """``S*_t`` of every training-view step, aligned with the frames cache.

    Args:
        frames_dir: from :func:`build_frames`.
        views_dir: from :func:`build_frames`.
        targets: the frozen teacher, (B, V, N, d) -> (B, M, d).
        teacher_key: fingerprint of the teacher's weights.
        chunk: view sets per teacher call.
        progress: show a progress bar.

    Returns:
        The targets folder (fields ``target`` (M, d) f32 and ``target_mask`` bool).
    """
    final = frames_dir.parent / f"targets-{file_fingerprint(frames_dir.name, teacher_key)}"
    if final.is_dir():
        return final
    frames, views = open_cache(frames_dir / "store"), open_cache(views_dir / "store")
    first = next(iter_view_rows(views), None)
    if first is None:
        raise InvalidInputError("the demo store has no step with training views")
    m, d = targets(first[1][:1]).shape[-2:]

    def write(tmp: Path) -> None:
        fields = [Field("target", "f32", (m, d)), Field("target_mask", "bool")]
        with EpisodeStore.create(tmp / "store", fields) as out:
            for index in tqdm(range(len(frames)), desc="teacher targets", disable=not progress):
                length = int(frames.lengths[index])
                target = np.zeros((length, m, d), np.float32)
                mask = np.zeros(length, np.bool_)
                if views.lengths[index]:
                    rows = torch.from_numpy(np.array(views.read(index, "views_lst")))
                    steps = np.asarray(views.read(index, "step"))
                    s = _batched(targets, rows, chunk)
                    target[steps] = s.float().numpy()
                    mask[steps] = True
                out.begin_episode({"source": index})
                out.extend({"target": target, "target_mask": mask})
                out.end_episode()

    return _build(final, write)


@torch.no_grad()
def build_scenes(
    frames_dir: Path,
    imagine: Imagine,
    imagine_key: str,
    *,
    steps: int,
    cfg_weight: float | None = None,
    seed: int = 0,
    batch: int = 32,
    progress: bool = False,
) -> Path:
    """Imagine's ``Ŝ_t`` of every frame, memory carried from each episode's first step.

    Args:
        frames_dir: from :func:`build_frames`.
        imagine: the frozen Imagine (eval mode for the call).
        imagine_key: fingerprint of its weights.
        steps: J Euler steps.
        cfg_weight: w (default the config's).
        seed: start-noise seed (one generator over the whole cache).
        batch: episodes run side by side.
        progress: show a progress bar.

    Returns:
        The scenes folder (field ``scene`` (M, d) f32, same episodes and lengths as the frames).
    """
    w = imagine.config.guidance_weight if cfg_weight is None else cfg_weight
    key = file_fingerprint(frames_dir.name, imagine_key, str(steps), repr(w), str(seed))
    final = frames_dir.parent / f"scenes-{key}"
    if final.is_dir():
        return final
    frames = open_cache(frames_dir / "store")
    m, d = imagine.num_scene_tokens, imagine.dim
    device = next(imagine.parameters()).device

    def write(tmp: Path) -> None:
        was = imagine.training
        imagine.eval()
        gen = torch.Generator(device=device).manual_seed(seed)
        lengths = frames.lengths
        with EpisodeStore.create(tmp / "store", [Field("scene", "f32", (m, d))]) as out:
            for lo in tqdm(range(0, len(frames), batch), desc="scenes", disable=not progress):
                eps = np.arange(lo, min(lo + batch, len(frames)))
                horizon = int(lengths[eps].max())
                lst = frames.gather_windows(eps, np.zeros_like(eps), horizon, ["lst"])
                tokens = torch.from_numpy(lst.data["lst"]).to(device)  # (E, H, N, d)
                scenes = torch.zeros(len(eps), horizon, m, d)
                memory = None
                for t in range(horizon):
                    memory, ctx = imagine.step(tokens[:, t], memory)
                    scenes[:, t] = imagine.sample(ctx, steps, w, generator=gen).float().cpu()
                for row, index in enumerate(eps):
                    out.begin_episode({"source": int(index)})
                    out.extend({"scene": scenes[row, : int(lengths[index])].numpy()})
                    out.end_episode()
        imagine.train(was)

    return _build(final, write)
