"""Side-by-side benchmark of random window sampling from an episode store, in one run.

Measures, for recurrent (BPTT) training, windows per second for ``(B, T)`` windows (default
B=64, T=16) of ``rgb`` uint8 (224, 224, 3) + ``proprio`` float32 (8,) + ``action`` float32 (7,)
drawn uniformly over valid start steps (a window lies fully inside one episode) from a store of
200 episodes x 150 steps (4.2 GiB), and append throughput in steps per second. Backends:

- ``h5py``: robomimic-style reads from a robomimic/LIBERO-layout HDF5 file
  (``data/demo_{i}/obs/rgb``, ``data/demo_{i}/obs/proprio``, ``data/demo_{i}/actions``), one
  ``dataset[start:start + T]`` slice per window and field, stacked into the batch. The file is
  written the way robomimic's ``dataset_states_to_obs.py`` (without ``--compress``) and LIBERO's
  ``create_dataset.py`` write it: ``create_dataset(name, data=array)`` with no chunking and no
  compression, i.e. the contiguous layout (``--h5-layout`` picks h5py auto-chunking or gzip).
  Its append throughput is the episode-by-episode write of that file.
- ``numpy``: every field of every episode concatenated into one in-RAM array, windows gathered
  with one fancy index per field: the practical limit.
- ``lifd``: ``lifd.data.EpisodeStore`` on disk (append with begin/extend/end per episode, read
  with ``gather_windows``), when the package provides it; skipped with a note otherwise.
- ``torchrl``: torchrl's replay-buffer storage on memory-mapped files
  (``LazyMemmapStorage(max_size=steps, scratch_dir=...)``), appended through
  ``ReplayBuffer.extend`` with one ``TensorDict`` per episode (the fields plus an ``episode`` id,
  ``batch_size=[T_e]``). It gathers the given windows through the storage's indexing
  (``storage[flat step indices]``, reshaped to ``(B, T, ...)``), so it is checked and timed on the
  same windows as the others.
- ``torchrl SliceSampler``: the same buffer's native sampling path,
  ``ReplayBuffer(storage, sampler=SliceSampler(slice_len=T, traj_key="episode",
  cache_values=True, truncated_key=None), batch_size=B*T).sample()`` (``truncated_key=None``:
  with the default the sampler reads every field of the sampled steps a second time only to mark
  slice ends). It draws its own slices, so it is timed but not checked against the numpy gather.
  Both torchrl rows need ``torchrl`` and ``tensordict`` importable (imported lazily); they are
  skipped with a note otherwise.

``--compressed`` runs the compressed-rgb case instead: frames rendered like a simulator's
camera (a shaded wall and a perspective checkered floor, four lit spheres moving smoothly with
specular highlights) plus Gaussian sensor noise of ``--noise`` grey levels (default 2, a
camera; 0 is a noiseless render), against which it compares

- ``lifd``: the uncompressed store (as above);
- ``lifd lz4``: the same store with ``Field("rgb", ..., compression="lz4")`` (one LZ4 chunk per
  step, decoded in parallel over the windows);
- ``h5py gzip`` and ``h5py lzf``: the robomimic/LIBERO layout with h5py's gzip (level 4, what
  robomimic's ``--compress`` gives) and lzf filters, chunked one step per chunk for ``rgb``
  (the best case for window reads: a window decodes exactly its own frames; h5py's automatic
  chunks would cut frames into pieces and decode them several times) and automatically for the
  small fields;
- ``numpy``: the in-RAM limit, as above.

The table then also reports the bytes each backend's files take and the ratio to the raw data.

The measured table (backends, file ratios, append rates) is in docs/experiments.md.

Every backend gathers the same (episode, start) indices in a repetition, and every backend's
arrays are checked bit-identical to the numpy gather once before timing (except ``torchrl
SliceSampler``, see above). The HDF5 file and the stores are read right after being written, so
their pages are in the page cache unless ``--drop-cache`` (root only) drops it before each on-disk
timing.

Run ``python benches/python/bench_buffer.py`` (full size: about 4.2 GiB in RAM and up to
3 x 4.2 GiB on disk under ``--dir``: HDF5, lifd, torchrl) or ``python
benches/python/bench_buffer.py --small`` (20 x 50, a few seconds); ``--help`` lists the options.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import h5py
import numpy as np
from numpy.typing import NDArray

I64 = NDArray[np.int64]
Batch = dict[str, np.ndarray]

IMAGE = (224, 224, 3)
# name, numpy dtype, lifd dtype, per-step shape, HDF5 path inside data/demo_{i}/
FIELDS: list[tuple[str, type[np.generic], str, tuple[int, ...], str]] = [
    ("rgb", np.uint8, "u8", IMAGE, "obs/rgb"),
    ("proprio", np.float32, "f32", (8,), "obs/proprio"),
    ("action", np.float32, "f32", (7,), "actions"),
]
NAMES = [f[0] for f in FIELDS]


# --------------------------------------------------------------------------------------------
# synthetic data


@dataclass
class Data:
    """All episodes, one preallocated array per field; episode ``i`` is rows ``offsets[i]:``."""

    arrays: dict[str, np.ndarray]
    lengths: I64
    offsets: I64

    @property
    def steps(self) -> int:
        return int(self.offsets[-1])

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.arrays.values())

    def episode(self, i: int) -> Batch:
        """Views (no copy) of episode ``i``'s rows."""
        lo, hi = int(self.offsets[i]), int(self.offsets[i + 1])
        return {k: a[lo:hi] for k, a in self.arrays.items()}


class Renderer:
    """Frames like a simulator camera's: shaded wall, perspective checkered floor, lit spheres.

    Four spheres per episode (random size, colour, start and velocity) move smoothly; each is
    Lambert-shaded with a specular highlight. Gaussian sensor noise of ``noise`` grey levels
    (from a bank of 8 noise frames, cycled) is added before rounding to uint8.
    """

    def __init__(self, noise: float, seed: int) -> None:
        h, w, _ = IMAGE
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        self.yy, self.xx = yy, xx
        horizon = 0.45 * h
        wall = np.stack([150 + 30 * xx / w, 160 + 20 * yy / h, 175 + 0 * xx], axis=-1)
        depth = np.maximum(yy - horizon, 1.0)
        u, v = (xx - w / 2) / depth * 40, 2000 / depth
        checker = ((np.floor(u / 8) + np.floor(v / 8)) % 2) * 18
        floor = np.stack([110 + checker, 90 + checker, 70 + checker / 2], axis=-1)
        floor *= (0.6 + 0.4 * yy / h)[..., None]
        self.background = np.where((yy > horizon)[..., None], floor, wall).astype(np.float32)
        rng = np.random.default_rng(seed)
        self.noise = (noise * rng.standard_normal((8, h, w, 3))).astype(np.float32)
        self.light = np.array([-0.5, -0.6, 0.62], np.float32)

    def episode(self, out: np.ndarray, seed: int) -> None:
        """Renders ``len(out)`` steps of one episode into ``out`` (T, H, W, 3) uint8."""
        h, w, _ = IMAGE
        rng = np.random.default_rng(seed)
        pos = rng.uniform([40, 110], [184, 200], size=(4, 2))
        vel = rng.uniform(-0.6, 0.6, size=(4, 2))
        radius = rng.uniform(10, 28, size=4)
        colour = rng.uniform(40, 230, size=(4, 3)).astype(np.float32)
        lx, ly, lz = self.light
        for t in range(len(out)):
            img = self.background.copy()
            centres = pos + vel * t
            for j in np.argsort(centres[:, 1]):  # far (higher up) first
                (cx, cy), r = centres[j], radius[j]
                y0, y1 = max(int(cy - r), 0), min(int(cy + r) + 1, h)
                x0, x1 = max(int(cx - r), 0), min(int(cx + r) + 1, w)
                if y0 >= y1 or x0 >= x1:
                    continue
                dx = (self.xx[y0:y1, x0:x1] - cx) / r
                dy = (self.yy[y0:y1, x0:x1] - cy) / r
                d2 = dx * dx + dy * dy
                nz = np.sqrt(np.maximum(1 - d2, 0))
                shade = np.clip(dx * lx + dy * ly + nz * lz, 0.15, 1)
                patch = colour[j] * shade[..., None] + (shade**30 * 120)[..., None]
                region = img[y0:y1, x0:x1]
                region[:] = np.where((d2 < 1)[..., None], patch, region)
            img += self.noise[(t + seed) % len(self.noise)]
            np.clip(img, 0, 255, out=img)
            out[t] = img  # float -> uint8 truncation, after clipping


def generate(episodes: int, steps: int, seed: int, render_noise: float | None = None) -> Data:
    """Deterministic episodes, written episode by episode into preallocated arrays.

    Frames are a cheap gradient pattern shifted per step and episode plus uniform noise in
    [0, 32), so the full-size set never needs more than one extra episode of temporaries; with
    ``render_noise`` they are :class:`Renderer` frames with that much sensor noise instead.
    """
    lengths = np.full(episodes, steps, dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    n = int(offsets[-1])
    arrays = {name: np.empty((n, *shape), dtype=dt) for name, dt, _, shape, _ in FIELDS}
    yy, xx = np.mgrid[0 : IMAGE[0], 0 : IMAGE[1]]
    base = np.stack([xx, yy, (xx + yy) // 2], axis=-1).astype(np.uint8)
    renderer = None if render_noise is None else Renderer(render_noise, seed)
    data = Data(arrays, lengths, offsets)
    for i in range(episodes):
        rng = np.random.default_rng([seed, i])
        ep = data.episode(i)
        length = int(lengths[i])
        if renderer is not None:
            renderer.episode(ep["rgb"], seed * 100_003 + i)
        else:
            shift = ((np.arange(length) * 3 + i * 17) % 256).astype(np.uint8)
            np.add(base[None], shift[:, None, None, None], out=ep["rgb"])
            ep["rgb"] += rng.integers(0, 32, size=ep["rgb"].shape, dtype=np.uint8)
        ep["proprio"][:] = np.cumsum(0.01 * rng.standard_normal((length, 8)), axis=0)
        ep["action"][:] = rng.uniform(-1.0, 1.0, (length, 7))
    return data


def draw_windows(
    lengths: I64, batch: int, window: int, rng: np.random.Generator
) -> tuple[I64, I64]:
    """``batch`` (episode, start) pairs, uniform over every start whose window fits its episode."""
    valid = np.maximum(lengths - window + 1, 0)
    cum = np.cumsum(valid)
    if cum[-1] == 0:
        raise SystemExit(f"no episode holds a window of {window} steps")
    g = rng.integers(0, cum[-1], size=batch)
    episodes = np.searchsorted(cum, g, side="right").astype(np.int64)
    starts = (g - (cum[episodes] - valid[episodes])).astype(np.int64)
    return episodes, starts


# --------------------------------------------------------------------------------------------
# backends


class Backend:
    """One way to store episodes and gather windows from them."""

    name = "?"
    on_disk = False
    checked = True  # gathers the windows it is given, so verify() compares it to the source
    optional = False  # a setup failure skips it with a note instead of failing the run

    def __init__(self) -> None:
        self.lengths: I64 = np.zeros(0, dtype=np.int64)
        self.append_steps_s: float | None = None  # steps/s until the writer is closed
        self.append_fsync_steps_s: float | None = None  # the same, including an fsync of it all
        self.disk_bytes: int | None = None  # bytes of its files, for on-disk backends
        self.note = ""

    def setup(self, directory: Path, data: Data) -> None:
        raise NotImplementedError

    def gather(self, episodes: I64, starts: I64, window: int) -> Batch:
        """Arrays ``(B, T, ...)`` per field for the given windows."""
        raise NotImplementedError

    def sample(self, batch: int, window: int, rng: np.random.Generator) -> Batch:
        return self.gather(*draw_windows(self.lengths, batch, window, rng), window)

    def close(self) -> None:
        pass


class NumpyBackend(Backend):
    name = "numpy"

    def setup(self, directory: Path, data: Data) -> None:
        del directory
        self.arrays, self.offsets, self.lengths = data.arrays, data.offsets, data.lengths
        self.note = "in RAM, concatenated; append n/a"

    def gather(self, episodes: I64, starts: I64, window: int) -> Batch:
        rows = (self.offsets[episodes] + starts)[:, None] + np.arange(window)
        return {k: a[rows] for k, a in self.arrays.items()}


class H5pyBackend(Backend):
    name = "h5py"
    on_disk = True
    LAYOUTS: ClassVar[dict[str, dict[str, Any]]] = {
        "contiguous": {},
        "chunked": {"chunks": True},
        "gzip": {"compression": "gzip"},
    }
    # The compressed-rgb case: filters, rgb chunked one step per chunk (see the module doc).
    FILTERS: ClassVar[dict[str, dict[str, Any]]] = {
        "gzip": {"compression": "gzip", "compression_opts": 4},
        "lzf": {"compression": "lzf"},
    }

    def __init__(
        self, layout: str, step_chunks: bool = False, cache_bytes: int | None = None
    ) -> None:
        super().__init__()
        self.layout = layout
        self.step_chunks = step_chunks
        self.cache_bytes = cache_bytes  # HDF5's chunk cache per open dataset (None: default)
        if step_chunks:
            self.name = f"h5py {layout}"

    def dataset_kwargs(self, name: str) -> dict[str, Any]:
        if not self.step_chunks:
            return self.LAYOUTS[self.layout]
        kwargs = dict(self.FILTERS[self.layout])
        kwargs["chunks"] = (1, *IMAGE) if name == "rgb" else True
        return kwargs

    def setup(self, directory: Path, data: Data) -> None:
        self.lengths = data.lengths
        path = directory / f"demos-{self.layout}.hdf5"
        start = time.perf_counter()
        with h5py.File(path, "w") as f:
            grp = f.create_group("data")
            for i in range(len(data.lengths)):
                ep = data.episode(i)
                demo = grp.create_group(f"demo_{i}")
                for name, _, _, _, h5name in FIELDS:
                    demo.create_dataset(h5name, data=ep[name], **self.dataset_kwargs(name))
                demo.attrs["num_samples"] = int(data.lengths[i])
            grp.attrs["total"] = data.steps
        written = time.perf_counter()
        fsync_tree(path)
        synced = time.perf_counter()
        self.append_steps_s = data.steps / (written - start)
        self.append_fsync_steps_s = data.steps / (synced - start)
        self.disk_bytes = tree_bytes(path)
        cache = {} if self.cache_bytes is None else {"rdcc_nbytes": self.cache_bytes}
        self.file = h5py.File(path, "r", **cache)
        # Dataset handles looked up once (robomimic looks the path up per read: a few us more).
        self.datasets = [
            [self.file[f"data/demo_{i}/{h5name}"] for _, _, _, _, h5name in FIELDS]
            for i in range(len(data.lengths))
        ]
        layout = self.datasets[0][0].id.get_create_plist().get_layout()
        kind = {h5py.h5d.CONTIGUOUS: "contiguous", h5py.h5d.CHUNKED: "chunked"}.get(layout, "?")
        chunks = self.datasets[0][0].chunks
        self.note = f"{kind} layout" + (f", rgb chunks {chunks}" if chunks else "")
        if self.step_chunks:
            cache_bytes = self.datasets[0][0].id.get_access_plist().get_chunk_cache()[1]
            self.note += (
                f", {self.layout} on every field, chunk cache {cache_bytes / 2**20:g} MiB per "
                "dataset (decoded chunks that later windows re-read)"
            )
        elif self.layout == "gzip":
            self.note += ", gzip"

    def gather(self, episodes: I64, starts: I64, window: int) -> Batch:
        b = len(episodes)
        out = {name: np.empty((b, window, *shape), dtype=dt) for name, dt, _, shape, _ in FIELDS}
        for j, (e, s) in enumerate(zip(episodes.tolist(), starts.tolist(), strict=True)):
            for (name, *_), ds in zip(FIELDS, self.datasets[e], strict=True):
                out[name][j] = ds[s : s + window]
        return out

    def close(self) -> None:
        if hasattr(self, "file"):
            self.file.close()


class LifdBackend(Backend):
    name = "lifd"
    on_disk = True
    optional = True

    def __init__(self, module: Any, rgb_compression: str | None = None) -> None:
        super().__init__()
        self.module = module
        self.rgb_compression = rgb_compression
        if rgb_compression is not None:
            self.name = f"lifd {rgb_compression}"

    def setup(self, directory: Path, data: Data) -> None:
        self.lengths = data.lengths
        store_cls, field_cls = self.module.EpisodeStore, self.module.Field
        path = str(directory / f"lifd_store_{self.rgb_compression or 'raw'}")
        schema = [
            field_cls(name, dt, shape)
            if name != "rgb" or self.rgb_compression is None
            else field_cls(name, dt, shape, compression=self.rgb_compression)
            for name, _, dt, shape, _ in FIELDS
        ]
        start = time.perf_counter()
        store = store_cls.create(path, schema)
        for i in range(len(data.lengths)):
            store.begin_episode({"task": "bench", "seed": i})
            store.extend(data.episode(i))
            store.end_episode()
        close = getattr(store, "close", None)
        if callable(close):
            close()
        del store
        written = time.perf_counter()
        fsync_tree(Path(path))
        synced = time.perf_counter()
        self.append_steps_s = data.steps / (written - start)
        self.append_fsync_steps_s = data.steps / (synced - start)
        self.disk_bytes = tree_bytes(Path(path))
        self.reader = store_cls.open(path)
        self.note = "lifd.data.EpisodeStore, on disk"
        if self.rgb_compression is not None:
            self.note += f", rgb {self.rgb_compression} (one chunk per step)"

    def gather(self, episodes: I64, starts: I64, window: int) -> Batch:
        w = self.reader.gather_windows(episodes, starts, window, NAMES)
        return {k: w.data[k] for k in NAMES}

    def close(self) -> None:
        close = getattr(getattr(self, "reader", None), "close", None)
        if callable(close):
            close()


class TorchrlBackend(Backend):
    """torchrl's ``LazyMemmapStorage`` behind a ``ReplayBuffer``, windows gathered by index."""

    name = "torchrl"
    on_disk = True
    optional = True

    def __init__(self, modules: dict[str, Any], batch: int, window: int) -> None:
        super().__init__()
        self.m = modules
        self.batch, self.window = batch, window

    def setup(self, directory: Path, data: Data) -> None:
        torch, td_cls, trd = self.m["torch"], self.m["TensorDict"], self.m["data"]
        self.lengths, self.offsets = data.lengths, data.offsets
        scratch = directory / "torchrl"
        start = time.perf_counter()
        self.storage = trd.LazyMemmapStorage(max_size=data.steps, scratch_dir=str(scratch))
        self.rb = trd.ReplayBuffer(
            storage=self.storage,
            # cache_values: the store is static while sampling, so the episode boundaries are
            # computed once; truncated_key=None: otherwise the sampler itself reads every field
            # of the sampled steps once more (storage[index]) just to mark slice ends.
            sampler=trd.SliceSampler(
                slice_len=self.window,
                traj_key="episode",
                cache_values=True,
                truncated_key=None,
            ),
            batch_size=self.batch * self.window,
        )
        for i in range(len(data.lengths)):
            ep = data.episode(i)
            n = int(data.lengths[i])
            fields = {k: torch.from_numpy(v) for k, v in ep.items()}
            fields["episode"] = torch.full((n,), i, dtype=torch.int64)
            self.rb.extend(td_cls(fields, batch_size=[n]))
        written = time.perf_counter()
        fsync_tree(scratch)
        synced = time.perf_counter()
        self.append_steps_s = data.steps / (written - start)
        self.append_fsync_steps_s = data.steps / (synced - start)
        self.disk_bytes = tree_bytes(scratch)
        self.note = "LazyMemmapStorage, storage[flat step indices] of the given windows"

    def gather(self, episodes: I64, starts: I64, window: int) -> Batch:
        rows = (self.offsets[episodes] + starts)[:, None] + np.arange(window)
        td = self.storage[self.m["torch"].from_numpy(rows.reshape(-1))]
        b = len(episodes)
        return {k: td[k].numpy().reshape(b, window, *td[k].shape[1:]) for k in NAMES}

    def close(self) -> None:
        self.__dict__.pop("rb", None)
        self.__dict__.pop("storage", None)


class TorchrlSliceBackend(Backend):
    """The same buffer's native ``SliceSampler``: it draws its own slices (not checked)."""

    name = "torchrl SliceSampler"
    on_disk = True
    checked = False
    optional = True

    def __init__(self, parent: TorchrlBackend) -> None:
        super().__init__()
        self.parent = parent

    def setup(self, directory: Path, data: Data) -> None:
        del directory
        if not hasattr(self.parent, "rb"):
            raise RuntimeError("the torchrl storage was not set up")
        self.lengths = data.lengths
        self.note = (
            "rb.sample(), cache_values=True, truncated_key=None; draws its own windows: "
            "timed, not checked; append n/a (same storage)"
        )

    def gather(self, episodes: I64, starts: I64, window: int) -> Batch:
        b = len(episodes)
        check(
            (b, window) == (self.parent.batch, self.parent.window),
            "SliceSampler: the buffer was built for another (B, T)",
        )
        td = self.parent.rb.sample()
        return {k: td[k].numpy().reshape(b, window, *td[k].shape[1:]) for k in NAMES}


def torchrl_modules() -> tuple[dict[str, Any] | None, str]:
    """torch, tensordict and torchrl.data when they import; else a note saying why not."""
    try:
        import logging

        import tensordict
        import torch
        import torchrl
        import torchrl.data

        logging.getLogger("torchrl").setLevel(logging.WARNING)  # "Initialized ..." INFO lines
    except Exception as e:  # not installed here: skip, do not fail the other backends
        return None, f"torchrl skipped: import failed ({type(e).__name__}: {e})"
    return {
        "torch": torch,
        "TensorDict": tensordict.TensorDict,
        "data": torchrl.data,
        "versions": f"torchrl {torchrl.__version__}, tensordict {tensordict.__version__}, "
        f"torch {torch.__version__} ({torch.get_num_threads()} threads)",
    }, ""


def lifd_backend() -> tuple[Backend | None, str]:
    """Ours, when ``lifd.data`` has ``EpisodeStore`` and ``Field``; else a note saying why not."""
    try:
        import lifd.data as ld
    except Exception as e:  # not built yet, or half written: skip, do not fail the baselines
        return None, f"lifd skipped: import lifd.data failed ({type(e).__name__}: {e})"
    missing = [a for a in ("EpisodeStore", "Field") if not hasattr(ld, a)]
    if not missing:
        missing = [
            f"EpisodeStore.{a}" for a in ("create", "open") if not hasattr(ld.EpisodeStore, a)
        ]
    if missing:
        return None, f"lifd skipped: lifd.data lacks {', '.join(missing)}"
    return LifdBackend(ld), ""


# --------------------------------------------------------------------------------------------
# helpers


def tree_bytes(path: Path) -> int:
    """Bytes of a file, or of every file under a directory."""
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def fsync_tree(path: Path) -> None:
    """fsync a file, or every file under a directory and the directories themselves."""
    paths = [path] if path.is_file() else [path, *sorted(path.rglob("*"))]
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def drop_caches() -> str:
    if os.geteuid() != 0:
        return "not root: page cache left as is"
    os.sync()
    try:
        with open("/proc/sys/vm/drop_caches", "w") as f:
            f.write("3\n")
    except OSError as e:
        return f"could not drop the page cache ({e})"
    return "dropped"


def machine() -> str:
    cpu = platform.processor() or "unknown cpu"
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    mem = ""
    with contextlib.suppress(OSError, ValueError), open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemTotal:"):
                mem = f", {int(line.split()[1]) / 2**20:.1f} GiB RAM"
                break
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return (
        f"machine: {cpu}, {os.cpu_count()} logical cores ({usable} usable){mem}, "
        f"{platform.system()} {platform.release()} {platform.machine()}"
    )


def versions(torchrl: dict[str, Any] | None) -> str:
    parts = [
        f"python {platform.python_version()}",
        f"numpy {np.__version__}",
        f"h5py {h5py.__version__}",
        f"HDF5 {h5py.version.hdf5_version}",
    ]
    try:
        import lifd

        parts.append(f"lifd {getattr(lifd, '__version__', '?')}")
    except Exception as e:
        parts.append(f"lifd not importable ({type(e).__name__})")
    if torchrl is not None:
        parts.append(torchrl["versions"])
    return ", ".join(parts)


def check(ok: bool, message: str) -> None:
    if not ok:
        raise AssertionError(message)


def verify(backends: list[Backend], data: Data, window: int, batch: int, seed: int) -> None:
    """Every backend returns, bit for bit, the windows sliced straight from the source arrays.

    Fails loudly (also under ``python -O``), so the timings never compare different work.
    """
    episodes, starts = draw_windows(data.lengths, batch, window, np.random.default_rng([seed, 99]))
    check(bool(np.all(starts >= 0)), "a window starts before its episode")
    check(bool(np.all(starts + window <= data.lengths[episodes])), "a window ends past its episode")
    ep_list, st_list = episodes.tolist(), starts.tolist()
    expected = {
        name: np.stack(
            [data.episode(e)[name][s : s + window] for e, s in zip(ep_list, st_list, strict=True)]
        )
        for name in NAMES
    }
    for b in backends:
        if not b.checked:
            continue
        got = b.gather(episodes, starts, window)
        check(sorted(got) == sorted(NAMES), f"{b.name}: fields {sorted(got)}")
        for name in NAMES:
            g, x = np.asarray(got[name]), expected[name]
            check(g.shape == x.shape, f"{b.name}.{name}: shape {g.shape} != {x.shape}")
            check(g.dtype == x.dtype, f"{b.name}.{name}: dtype {g.dtype} != {x.dtype}")
            check(np.array_equal(g, x), f"{b.name}.{name}: values differ from the source")


def fmt(x: float | None, spec: str = ",.0f") -> str:
    return "n/a" if x is None else format(x, spec)


# --------------------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--steps", type=int, default=150, help="steps per episode")
    parser.add_argument("--batch", type=int, default=64, help="B, windows per batch")
    parser.add_argument("--window", type=int, default=16, help="T, steps per window")
    parser.add_argument("--repeat", type=int, default=3, help="best of this many repetitions")
    parser.add_argument("--batches", type=int, default=20, help="batches per repetition")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--dir",
        type=Path,
        default=None,
        help="where the HDF5 file and the store go (in a fresh subdirectory removed at the end); "
        "default: the system temp directory",
    )
    parser.add_argument("--keep", action="store_true", help="keep the files written under --dir")
    parser.add_argument(
        "--small", action="store_true", help="20 episodes x 50 steps, a quick smoke run"
    )
    parser.add_argument(
        "--h5-layout",
        choices=sorted(H5pyBackend.LAYOUTS),
        default="contiguous",
        help="contiguous: robomimic/LIBERO default; chunked: h5py auto chunks; gzip: "
        "robomimic --compress",
    )
    parser.add_argument(
        "--compressed",
        action="store_true",
        help="the compressed-rgb case: rendered frames; lifd raw and lz4 against h5py gzip and "
        "lzf (see the module doc)",
    )
    parser.add_argument(
        "--noise",
        type=float,
        default=2.0,
        help="--compressed: sensor noise of the rendered frames, in grey levels (0: a clean "
        "render)",
    )
    parser.add_argument(
        "--h5-chunk-cache",
        type=float,
        default=None,
        help="--compressed: HDF5 chunk cache per open dataset in MiB (default: HDF5's, 8 MiB in "
        "HDF5 2.0); it holds decoded frames, so it helps while the data fits in it",
    )
    parser.add_argument(
        "--drop-cache",
        action="store_true",
        help="as root: sync and drop the page cache before every on-disk timing (no-op otherwise)",
    )
    args = parser.parse_args()
    if args.small:
        args.episodes, args.steps = 20, 50

    ours, skip_note = lifd_backend()
    trl, trl_note = (None, "") if args.compressed else torchrl_modules()
    print(machine())
    print(versions(trl))

    backends: list[Backend]
    if args.compressed:
        # h5py gzip first: every ratio column is against the first backend.
        cache = None if args.h5_chunk_cache is None else int(args.h5_chunk_cache * 2**20)
        backends = [
            H5pyBackend("gzip", True, cache),
            H5pyBackend("lzf", True, cache),
            NumpyBackend(),
        ]
        if ours is not None:
            backends += [ours, LifdBackend(ours.module, "lz4")]  # type: ignore[attr-defined]
    else:
        backends = [H5pyBackend(args.h5_layout), NumpyBackend()]
        if ours is not None:
            backends.append(ours)
        if trl is not None:
            trl_backend = TorchrlBackend(trl, args.batch, args.window)
            backends += [trl_backend, TorchrlSliceBackend(trl_backend)]

    parent = args.dir
    if parent is not None:
        parent.mkdir(parents=True, exist_ok=True)
    workdir = Path(tempfile.mkdtemp(prefix="bench_buffer-", dir=parent))
    try:
        start = time.perf_counter()
        data = generate(
            args.episodes, args.steps, args.seed, args.noise if args.compressed else None
        )
        t_gen = time.perf_counter() - start
        window_bytes = args.window * sum(
            int(np.prod(shape)) * np.dtype(dt).itemsize for _, dt, _, shape, _ in FIELDS
        )
        print(
            f"data: {args.episodes} episodes x {args.steps} steps = {data.steps:,} steps, "
            f"{data.nbytes / 2**30:.2f} GiB (rgb u8 {IMAGE}, proprio f32 (8,), action f32 (7,)); "
            f"generated in {t_gen:.1f} s"
        )
        if args.compressed:
            print(
                f"rgb: rendered frames (shaded wall and floor, 4 lit moving spheres) + Gaussian "
                f"noise sigma={args.noise:g} grey levels"
            )
        usage = shutil.disk_usage(workdir)
        print(f"files: {workdir} ({usage.free / 2**30:.0f} GiB free there)")
        print(
            f"windows: B={args.batch} x T={args.window} ({window_bytes * args.batch / 2**20:.1f} "
            f"MiB per batch), uniform over valid starts, {args.batches} batches per repetition, "
            f"best of {args.repeat}"
        )
        for note in (skip_note, trl_note):
            if note:
                print(note)

        ready: list[Backend] = []
        for b in backends:
            try:
                b.setup(workdir, data)
            except Exception as e:
                if not b.optional:
                    raise
                print(f"{b.name} skipped: setup failed ({type(e).__name__}: {e})")
                b.close()
                continue
            ready.append(b)

        verify(ready, data, args.window, args.batch, args.seed)
        print(
            f"checked: {', '.join(b.name for b in ready if b.checked)} return identical windows"
            + "".join(f"; {b.name}: not checked (draws its own)" for b in ready if not b.checked)
        )

        if args.drop_cache:
            print(f"page cache: --drop-cache: {drop_caches()} before every on-disk timing")
        else:
            print(
                "page cache: WARM - the HDF5 file and the stores were just written and are "
                "read from the page cache (pass --drop-cache as root for cold reads)"
            )

        best = {b.name: float("inf") for b in ready}
        for rep in range(args.repeat):
            rng = np.random.default_rng([args.seed, 1000 + rep])
            batches = [
                draw_windows(data.lengths, args.batch, args.window, rng)
                for _ in range(args.batches)
            ]
            k = rep % len(ready)  # rotate the order, so no backend always runs first
            for b in ready[k:] + ready[:k]:
                if args.drop_cache and b.on_disk:
                    drop_caches()
                start = time.perf_counter()
                for episodes, starts in batches:
                    out = b.gather(episodes, starts, args.window)
                    del out
                best[b.name] = min(best[b.name], time.perf_counter() - start)

        n_windows = args.batches * args.batch
        rate = {name: n_windows / t for name, t in best.items()}
        w = max(8, *(len(b.name) + 1 for b in ready))
        first = ready[0].name
        header = (
            f"{'backend':<{w}}{'disk MiB':>10}{'ratio':>7}{'append steps/s':>16}{'+fsync':>10}"
            f"{'MiB/s':>8}{'windows/s':>11}{'GiB/s':>8}{'vs ' + first:>{len(first) + 5}}"
            f"{'vs numpy':>10}  notes"
        )
        print()
        print(header)
        print("-" * len(header))
        step_bytes = data.nbytes / data.steps
        for b in ready:
            r = rate[b.name]
            mib = None if b.append_steps_s is None else b.append_steps_s * step_bytes / 2**20
            disk = None if b.disk_bytes is None else b.disk_bytes / 2**20
            ratio = None if b.disk_bytes is None else data.nbytes / b.disk_bytes
            print(
                f"{b.name:<{w}}{fmt(disk):>10}{fmt(ratio, '.2f'):>7}"
                f"{fmt(b.append_steps_s):>16}{fmt(b.append_fsync_steps_s):>10}"
                f"{fmt(mib):>8}{r:>11,.0f}{r * window_bytes / 2**30:>8.2f}"
                f"{r / rate[first]:>{len(first) + 4}.2f}x{r / rate['numpy']:>9.2f}x  {b.note}"
            )
        print(
            "\nappend: steps/s from create to the writer closed (page cache), '+fsync' until all "
            "its files are fsynced; windows/s: best repetition; disk MiB: all its files; ratio: "
            "raw data bytes / disk bytes"
        )
        for b in ready:
            b.close()
    finally:
        if args.keep and args.dir is not None:
            print(f"kept {workdir}")
        else:
            shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    main()
