"""HDF5 interop: robomimic / LIBERO demo files to and from an :class:`EpisodeStore`.

The file layout (robomimic's "dataset structure"; LIBERO writes the same with more attributes)::

    data                  group; attrs total (steps in the file), env_args (a JSON string), and
                          in LIBERO also problem_info, bddl_file_content, env_name, num_demos, ...
      demo_0              group; attr num_samples (T); LIBERO adds init_state, model_file
        actions           (T, A)
        rewards           (T,)       optional
        dones             (T,)       optional
        states            (T, S)     optional: flattened simulator states
        obs/<key>         (T, ...)   e.g. agentview_rgb u8 (T, 128, 128, 3), joint_states f64 (T, 7)
        next_obs/<key>    (T, ...)   optional; not imported (it is obs shifted by one step)
      demo_1, ...
    mask                  group, optional: mask/<filter key> holds the names of the demos of a
                          split (e.g. train, valid)

How a file maps to a store (:func:`import_hdf5`):

- fields: ``obs_<key>`` for every ``obs/<key>`` (characters outside ``[A-Za-z0-9_]`` become
  ``_``), ``action`` from ``actions``, ``reward`` and ``done`` (one value per step: ``(T,)``, or
  ``(T, 1)`` squeezed) when the file has them, ``state`` with ``include_states``. Per-step
  shapes are the datasets' shapes without the time axis.
- dtypes are kept: uint8 -> u8, int32 -> i32, int64 -> i64, float16/32/64 -> f16/f32/f64,
  bool -> bool. Narrow integers are widened without loss (int8, int16, uint16 -> i32;
  uint32 -> i64); anything else (uint64, complex, strings, compound types) is refused.
- episodes: one per ``data/demo_<i>`` group, in numeric order (demo_2 before demo_10); other
  members of ``data`` are ignored, and so are other datasets of a demo (``next_obs``, LIBERO's
  ``robot_states``). A demo without steps is refused: a store episode has at least one.
- metadata of each episode: ``"env_args"`` (``data.attrs["env_args"]``, decoded from JSON
  when it parses) and ``"file_attrs"`` (the other attributes of ``data`` except ``total``),
  each attribute only when its JSON text is under :data:`FILE_ATTR_LIMIT` bytes (a larger one
  is skipped with a warning, as it would be copied into every episode); then every attribute of
  the demo group, made JSON-safe (numpy scalars -> Python numbers, arrays -> nested lists,
  bytes -> str, NaN/inf and empty attributes -> None; a demo attribute wins over a ``data`` one
  of the same name); ``"filter_keys"`` (the sorted names of the masks listing the demo) when
  the file has a ``mask`` group; and ``"source"`` (the file's name) and ``"demo"`` (the group's
  name), which override attributes of the same name.

How a store maps to a file (:func:`export_hdf5`): the reverse, so that importing an exported
file gives back bit-identical arrays and equal metadata (except ``source`` and ``demo``, which
name the new file and group). Metadata values that are a string, a bool, a 64-bit int, a float or
a rectangular list of numbers become attributes of the demo group; the rest go into one JSON
string attribute ``lifd_meta``, which :func:`import_hdf5` unpacks again.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import math
import os
import re
import secrets
import shutil
import sys
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from lifd.data.store import DTypeName, Episode, EpisodeStore, Field
from lifd.errors import InvalidInputError, LifdError, StoreIOError, UnknownFieldError

__all__ = ["FILE_ATTR_LIMIT", "export_hdf5", "import_hdf5"]

FILE_ATTR_LIMIT = 64 * 1024
"""Largest JSON text (bytes) of a ``data`` attribute that is copied into every episode's meta."""

_DEMO = re.compile(r"demo_(\d+)")
_NOT_NAME = re.compile(r"[^A-Za-z0-9_]")
_MAX_NAME = 64
_READ_BYTES = 64 * 1024 * 1024  # steps read per extend() call: about this many bytes
_META_ATTR = "lifd_meta"
_MISSING = object()

# (numpy kind, itemsize) -> store dtype; the integer entries that widen lose nothing.
_DTYPES: dict[tuple[str, int], DTypeName] = {
    ("b", 1): "bool",
    ("u", 1): "u8",
    ("u", 2): "i32",
    ("u", 4): "i64",
    ("i", 1): "i32",
    ("i", 2): "i32",
    ("i", 4): "i32",
    ("i", 8): "i64",
    ("f", 2): "f16",
    ("f", 4): "f32",
    ("f", 8): "f64",
}


def _h5py() -> ModuleType:
    """The h5py module, imported on first use (it is an optional dependency)."""
    try:
        return importlib.import_module("h5py")
    except ImportError as e:  # pragma: no cover - h5py is in the dev and test environments
        raise ImportError("HDF5 import/export needs h5py: pip install h5py") from e


# --- import ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Source:
    """One store field and the dataset, relative to a demo group, it is read from."""

    path: str
    field: Field
    file_shape: tuple[int, ...]  # per step in the file: field.shape, or (1,) for a scalar


def import_hdf5(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    obs_keys: Sequence[str] | None = None,
    include_states: bool = False,
    allow_nan: bool = False,
    progress: bool = True,
) -> EpisodeStore:
    """Creates a store at ``dst`` from a robomimic or LIBERO HDF5 demo file.

    The whole file is checked before anything is written: every demo must have the same obs keys
    with the same per-step shapes and dtypes, and all of a demo's datasets the same number of
    steps (equal to its ``num_samples`` attribute, where there is one). If the import fails
    part-way (an unreadable chunk, NaN in a float dataset, an interrupt), the partial store is
    removed again. See the module docstring for how datasets and attributes are mapped.

    Args:
        src: the HDF5 file.
        dst: the store's directory: absent or empty.
        obs_keys: which ``obs/<key>`` datasets to import (default: all); only these need to agree
            across demos.
        include_states: also import ``states`` (the simulator states) as field ``state``.
        allow_nan: create float fields that accept NaN (the store rejects NaN by default).
        progress: show a progress bar over the demos on stderr.

    Returns:
        The new store (committed and closed for writing; readable).

    Raises:
        StoreIOError: ``src`` is missing or cannot be read.
        InvalidInputError: ``src`` is not HDF5, has no ``data`` group or no demos, or its demos
            are inconsistent or hold a dtype the store cannot hold; the message names the demo
            and the key.
        NonFiniteError: NaN in a float dataset without ``allow_nan`` (named by demo and key).
        StoreStateError: ``dst`` is a non-empty directory.
    """
    h5py = _h5py()
    if isinstance(obs_keys, str):
        raise InvalidInputError(f"obs_keys must be a sequence of keys, got the string {obs_keys!r}")
    path = Path(os.fspath(src))
    label = path.name
    with _open_h5(h5py, path) as f:
        try:
            return _import(h5py, f, label, dst, obs_keys, include_states, allow_nan, progress)
        except OSError as e:
            if isinstance(e, LifdError):
                raise
            raise StoreIOError(f"cannot read {path}: {e}") from e


def _import(
    h5py: ModuleType,
    f: Any,  # noqa: ANN401 - an h5py.File
    label: str,
    dst: str | os.PathLike[str],
    obs_keys: Sequence[str] | None,
    include_states: bool,
    allow_nan: bool,
    progress: bool,
) -> EpisodeStore:
    data = f.get("data")
    if not isinstance(data, h5py.Group):
        raise InvalidInputError(
            f"{label} has no 'data' group; it is not a robomimic/LIBERO demo file"
        )
    demos = _demo_names(data)
    if not demos:
        raise InvalidInputError(f"{label}: 'data' has no demo_<i> groups")
    sources = _plan(h5py, data, demos[0], obs_keys, include_states, allow_nan, label)
    lengths = [
        _check_demo(h5py, data, name, demos[0], sources, obs_keys is None, label) for name in demos
    ]
    file_meta = _file_meta(data, label)
    masks = _read_masks(h5py, f, label)

    out = Path(os.fspath(dst))
    existed = out.exists()
    store = EpisodeStore.create(out, [s.field for s in sources])
    try:
        with tqdm(
            list(zip(demos, lengths, strict=True)),
            desc=f"import {label}",
            unit="demo",
            file=sys.stderr,
            disable=not progress,
        ) as bar:
            for name, length in bar:
                grp = data[name]
                meta = _demo_meta(grp, name, label, file_meta, masks)
                _copy_demo(store, grp, name, length, sources, meta, label)
    except BaseException:
        store.close()
        _discard(out, existed)
        raise
    store.close()
    return store


def _open_h5(h5py: ModuleType, path: Path) -> Any:  # noqa: ANN401 - an h5py.File
    """``path`` opened read-only, with lifd errors for a missing, unreadable or foreign file."""
    if not path.exists():
        raise StoreIOError(f"no such file: {path}")
    if path.is_dir():
        raise StoreIOError(f"{path} is a directory, not an HDF5 file")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        if not os.access(path, os.R_OK):
            raise StoreIOError(f"cannot read {path}: permission denied") from e
        try:
            is_hdf5 = bool(h5py.is_hdf5(path))
        except OSError:
            is_hdf5 = True
        if not is_hdf5:
            raise InvalidInputError(f"{path} is not an HDF5 file") from e
        raise StoreIOError(f"cannot open {path} as HDF5: {e}") from e


def _demo_names(data: Any) -> list[str]:  # noqa: ANN401 - an h5py.Group
    """The ``demo_<i>`` members of ``data``, in numeric order."""
    found = [(int(m.group(1)), name) for name in data if (m := _DEMO.fullmatch(name))]
    return [name for _, name in sorted(found)]


def _field_name(key: str, label: str) -> str:
    name = "obs_" + _NOT_NAME.sub("_", key)
    if len(name) > _MAX_NAME:
        raise InvalidInputError(
            f"{label}: obs key {key!r} gives field name {name!r}, longer than {_MAX_NAME} "
            "characters; leave it out with obs_keys"
        )
    return name


def _store_dtype(dtype: np.dtype[Any], where: str) -> DTypeName:
    """The store dtype that holds ``dtype`` without loss."""
    name = _DTYPES.get((dtype.kind, dtype.itemsize))
    if name is None or dtype.fields is not None or dtype.subdtype is not None:
        what = "variable-length strings or objects" if dtype.kind == "O" else str(dtype)
        raise InvalidInputError(
            f"{where} has dtype {what}, which the store cannot hold; supported: bool, uint8, "
            "(u)int8/16/32, int64 and float16/32/64"
        )
    return name


def _dataset(h5py: ModuleType, grp: Any, name: str, path: str, label: str) -> Any:  # noqa: ANN401
    """The dataset ``path`` of demo ``name``, which must hold at least a time axis."""
    where = f"{label}: data/{name}/{path}"
    obj = grp.get(path)
    if obj is None:
        raise InvalidInputError(f"{where} is missing")
    if not isinstance(obj, h5py.Dataset):
        raise InvalidInputError(f"{where} is a group, expected a (T, ...) dataset")
    if obj.ndim == 0:
        raise InvalidInputError(f"{where} is a scalar, expected a (T, ...) dataset")
    return obj


def _plan(
    h5py: ModuleType,
    data: Any,  # noqa: ANN401 - an h5py.Group
    first: str,
    obs_keys: Sequence[str] | None,
    include_states: bool,
    allow_nan: bool,
    label: str,
) -> list[_Source]:
    """The store's fields, from the first demo."""
    grp = data[first]
    if not isinstance(grp, h5py.Group):
        raise InvalidInputError(f"{label}: data/{first} is not a group")
    obs = grp.get("obs")
    available = list(obs) if isinstance(obs, h5py.Group) else []
    if obs_keys is None:
        keys = available
    else:
        keys = list(obs_keys)
        if len(set(keys)) != len(keys):
            raise InvalidInputError(f"obs_keys has duplicates: {keys}")
        for key in keys:
            if key not in available:
                raise InvalidInputError(
                    f"{label}: data/{first} has no obs key {key!r}; it has {available}"
                )
    paths: list[tuple[str, str]] = []
    names: dict[str, str] = {}
    for key in keys:
        name = _field_name(key, label)
        if name in names:
            raise InvalidInputError(
                f"{label}: obs keys {names[name]!r} and {key!r} both map to field {name!r}"
            )
        names[name] = key
        paths.append((f"obs/{key}", name))
    paths.append(("actions", "action"))
    paths += [(p, n) for p, n in (("rewards", "reward"), ("dones", "done")) if p in grp]
    if include_states:
        paths.append(("states", "state"))
    sources = []
    for path, name in paths:
        ds = _dataset(h5py, grp, first, path, label)
        dtype = _store_dtype(ds.dtype, f"{label}: data/{first}/{path}")
        shape = tuple(int(s) for s in ds.shape[1:])
        if 0 in shape:
            raise InvalidInputError(
                f"{label}: data/{first}/{path} has an empty per-step shape {shape}"
            )
        per_step = shape
        if path in ("rewards", "dones"):  # a scalar per step: (T,), or (T, 1) squeezed
            if shape not in ((), (1,)):
                raise InvalidInputError(
                    f"{label}: data/{first}/{path} has shape {tuple(ds.shape)}, expected (T,)"
                )
            per_step = ()
        nan = allow_nan and dtype in ("f16", "f32", "f64")
        sources.append(_Source(path, Field(name, dtype, per_step, allow_nan=nan), shape))
    return sources


def _check_demo(
    h5py: ModuleType,
    data: Any,  # noqa: ANN401 - an h5py.Group
    name: str,
    first: str,
    sources: Sequence[_Source],
    all_obs: bool,
    label: str,
) -> int:
    """Checks demo ``name`` against the plan made from ``first``; returns its length."""
    grp, ref = data[name], data[first]
    if not isinstance(grp, h5py.Group):
        raise InvalidInputError(f"{label}: data/{name} is not a group")
    if all_obs:
        mine, theirs = _obs_keys(h5py, grp), _obs_keys(h5py, ref)
        if mine != theirs:
            raise InvalidInputError(
                f"{label}: data/{name} has other obs keys than data/{first}: missing "
                f"{sorted(theirs - mine)}, extra {sorted(mine - theirs)}"
            )
    for optional in ("rewards", "dones"):
        if (optional in grp) != (optional in ref):
            has, lacks = (name, first) if optional in grp else (first, name)
            raise InvalidInputError(
                f"{label}: data/{has} has '{optional}' but data/{lacks} does not"
            )
    length: int | None = None
    for src in sources:
        ds = _dataset(h5py, grp, name, src.path, label)
        where = f"{label}: data/{name}/{src.path}"
        dtype = _store_dtype(ds.dtype, where)
        shape = tuple(int(s) for s in ds.shape[1:])
        if dtype != src.field.dtype or shape != src.file_shape:
            ref_ds = ref[src.path]
            raise InvalidInputError(
                f"{where} is {ds.dtype} with per-step shape {shape}, but data/{first}/{src.path} "
                f"is {ref_ds.dtype} with {src.file_shape}"
            )
        steps = int(ds.shape[0])
        if length is None:
            length = steps
        elif steps != length:
            raise InvalidInputError(
                f"{where} has {steps} steps but data/{name}/{sources[0].path} has {length}"
            )
    assert length is not None  # sources always hold actions
    if "num_samples" in grp.attrs:
        declared = _json_safe(grp.attrs["num_samples"])
        if declared != length:
            raise InvalidInputError(
                f"{label}: data/{name} has num_samples = {declared} but its datasets have "
                f"{length} steps"
            )
    if length == 0:
        raise InvalidInputError(f"{label}: data/{name} has no steps; a store episode needs one")
    return length


def _obs_keys(h5py: ModuleType, grp: Any) -> set[str]:  # noqa: ANN401 - an h5py.Group
    obs = grp.get("obs")
    return set(obs) if isinstance(obs, h5py.Group) else set()


def _file_meta(data: Any, label: str) -> dict[str, object]:  # noqa: ANN401 - an h5py.Group
    """``env_args`` and ``file_attrs`` from the attributes of ``data`` (small ones only)."""
    out: dict[str, object] = {}
    others: dict[str, object] = {}
    for key, value in _read_attrs(data, f"{label}: data").items():
        if key == "total":
            continue
        size = len(json.dumps(value).encode())
        if size >= FILE_ATTR_LIMIT:
            warnings.warn(
                f"{label}: data.attrs[{key!r}] has {size} bytes of JSON, at least "
                f"{FILE_ATTR_LIMIT}; not copied into the episodes' metadata",
                stacklevel=4,
            )
            continue
        if key == "env_args":
            out["env_args"] = _maybe_json(value)
        else:
            others[key] = value
    if others:
        out["file_attrs"] = others
    return out


def _maybe_json(value: object) -> object:
    if isinstance(value, str):
        try:
            decoded: object = json.loads(value)
        except ValueError:
            return value
        return decoded
    return value


def _read_masks(h5py: ModuleType, f: Any, label: str) -> dict[str, set[str]] | None:  # noqa: ANN401
    """Filter key -> demo names, or None without a ``mask`` group."""
    mask = f.get("mask")
    if not isinstance(mask, h5py.Group):
        return None
    out: dict[str, set[str]] = {}
    for key in mask:
        ds = mask[key]
        if isinstance(ds, h5py.Dataset):
            try:
                names = np.atleast_1d(ds[()]).tolist()
            except OSError as e:
                raise StoreIOError(f"{label}: cannot read mask/{key}: {e}") from e
            out[key] = {_text(n) for n in names}
    return out


def _demo_meta(
    grp: Any,  # noqa: ANN401 - an h5py.Group
    name: str,
    label: str,
    file_meta: Mapping[str, object],
    masks: Mapping[str, set[str]] | None,
) -> dict[str, object]:
    meta: dict[str, object] = dict(file_meta)
    packed: object = None
    for key, value in _read_attrs(grp, f"{label}: data/{name}").items():
        if key == _META_ATTR and isinstance(value, str):
            packed = _maybe_json(value)
            if isinstance(packed, dict):
                continue
        meta[key] = value
    if isinstance(packed, dict):
        meta.update(packed)
    if masks is not None:
        meta["filter_keys"] = sorted(k for k, names in masks.items() if name in names)
    meta["source"] = label
    meta["demo"] = name
    return meta


def _read_attrs(obj: Any, where: str) -> dict[str, object]:  # noqa: ANN401 - an h5py object
    """The attributes of ``obj``, JSON-safe; an unreadable one is skipped with a warning."""
    out: dict[str, object] = {}
    for key in obj.attrs:
        try:
            value = obj.attrs[key]
        except (OSError, TypeError, ValueError) as e:
            warnings.warn(f"{where}: attribute {key!r} cannot be read ({e}); skipped", stacklevel=5)
            continue
        out[str(key)] = _json_safe(value)
    return out


def _text(value: object) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    return str(value)


def _json_safe(value: object) -> object:
    """``value`` (an h5py attribute) as plain JSON data."""
    if isinstance(value, bytes | str):
        return _text(value)
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if value is None or type(value).__name__ == "Empty":  # h5py.Empty: a null attribute
        return None
    return str(value)


def _copy_demo(
    store: EpisodeStore,
    grp: Any,  # noqa: ANN401 - an h5py.Group
    name: str,
    length: int,
    sources: Sequence[_Source],
    meta: Mapping[str, object],
    label: str,
) -> None:
    """Writes one demo as one episode, in chunks of about ``_READ_BYTES``."""
    step_bytes = sum(s.field.numpy_dtype.itemsize * math.prod(s.field.shape) for s in sources)
    chunk = max(1, _READ_BYTES // max(1, step_bytes))
    with _context(f"{label}: data/{name}"):
        store.begin_episode(meta)
    for start in range(0, length, chunk):
        stop = min(length, start + chunk)
        batch: dict[str, NDArray[Any]] = {}
        for src in sources:
            try:
                values = np.asarray(grp[src.path][start:stop])
            except OSError as e:
                raise StoreIOError(
                    f"{label}: cannot read data/{name}/{src.path} steps {start}:{stop}: {e}"
                ) from e
            values = values.reshape(stop - start, *src.field.shape)
            batch[src.field.name] = values.astype(src.field.numpy_dtype, copy=False)
        with _context(f"{label}: data/{name}"):
            store.extend(batch)
    store.end_episode()


@contextlib.contextmanager
def _context(where: str) -> Iterator[None]:
    """Re-raises a lifd error with ``where`` (the demo) in front of its message."""
    try:
        yield
    except LifdError as e:
        try:
            again = type(e)(f"{where}: {e}")
        except TypeError:  # pragma: no cover - every lifd error takes one message
            raise e from None
        raise again from e


def _discard(path: Path, existed: bool) -> None:
    """Removes a store left half-written: the directory, or its contents if it was there."""
    if not existed:
        shutil.rmtree(path, ignore_errors=True)
        return
    for child in path.iterdir():
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                child.unlink()


# --- export ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Layout:
    """Which store field goes to which dataset of a demo group."""

    action: str
    reward: str | None
    done: str | None
    state: str | None
    obs: tuple[tuple[str, str], ...]  # (field, obs key)


def export_hdf5(
    store: EpisodeStore,
    dst: str | os.PathLike[str],
    *,
    obs_fields: Sequence[str] | None = None,
    action_field: str = "action",
    reward_field: str | None = "reward",
    done_field: str | None = "done",
) -> None:
    """Writes the store's episodes as a robomimic-style HDF5 file (``data/demo_<i>``).

    Episode ``i`` becomes ``data/demo_<i>`` with ``actions``, ``rewards``, ``dones``, ``states``
    (from a field named ``state``) and ``obs/<key>`` (every other field, or ``obs_fields``; the key
    is the field name without an ``obs_`` prefix), attribute ``num_samples`` and the episode's
    metadata as attributes (see the module docstring). A store without a reward field gets
    ``rewards`` of float64 zeros, one without a done field ``dones`` of int64 zeros with a 1 on the
    last step. ``env_args`` and ``file_attrs`` shared by all episodes go back to ``data``'s
    attributes, ``filter_keys`` back to the ``mask`` group; ``data.attrs["total"]`` is the total
    number of steps.

    The file is written to a temporary file in ``dst``'s directory and renamed onto ``dst`` at
    the end, so ``dst`` is either the old file (if any) or the complete new one, never a part.

    Args:
        store: the store to export (all committed episodes).
        dst: the HDF5 file to write (replaced if it exists).
        obs_fields: the fields to write under ``obs`` (default: all but the action, reward, done
            and state fields).
        action_field: the field written as ``actions``.
        reward_field: the field written as ``rewards``; None, or the default name when the store
            has no such field, writes zeros.
        done_field: the field written as ``dones``; None, or the default name when the store has
            no such field, writes zeros with a final 1.

    Raises:
        UnknownFieldError: a named field the store lacks.
        InvalidInputError: a field named twice, two fields with the same obs key, or
            ``obs_fields`` given as one string.
        StoreIOError: the file cannot be written.
    """
    h5py = _h5py()
    if isinstance(obs_fields, str):
        raise InvalidInputError(f"obs_fields must be a sequence of names, got {obs_fields!r}")
    layout = _layout(store, obs_fields, action_field, reward_field, done_field)
    metas = [store.meta(i) for i in range(len(store))]
    shared = _shared_file_meta(metas)
    masks = _mask_lists(metas)
    skip = set(shared) | ({"filter_keys"} if masks is not None else set())

    out = Path(os.fspath(dst))
    parent = out.parent
    try:
        tmp = _temp_file(parent, out.name)
    except OSError as e:
        raise StoreIOError(f"cannot write {out}: {e}") from e
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            for i, meta in enumerate(metas):
                _write_demo(data, f"demo_{i}", store.episode(i), layout, meta, skip)
            data.attrs["total"] = int(np.sum(store.lengths, dtype=np.int64))
            for key, value in shared.items():
                if key == "env_args":
                    data.attrs["env_args"] = value if isinstance(value, str) else json.dumps(value)
                else:
                    assert isinstance(value, dict)
                    for k, v in value.items():
                        if k not in ("total", "env_args"):
                            data.attrs[k] = _attr_value(h5py, v)
            if masks is not None:
                mask = f.create_group("mask")
                for key, names in sorted(masks.items()):
                    mask.create_dataset(key, data=np.array(names, dtype="S"))
        _fsync(tmp)
        os.replace(tmp, out)
    except BaseException as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(e, OSError) and not isinstance(e, LifdError):
            raise StoreIOError(f"cannot write {out}: {e}") from e
        raise
    _fsync(parent)


def _layout(
    store: EpisodeStore,
    obs_fields: Sequence[str] | None,
    action_field: str,
    reward_field: str | None,
    done_field: str | None,
) -> _Layout:
    names = [f.name for f in store.fields]

    def need(name: str) -> str:
        if name not in names:
            raise UnknownFieldError(f"no field {name!r} in this store; fields: {names}")
        return name

    def maybe(name: str | None, default: str) -> str | None:
        if name is None or (name == default and name not in names):
            return None
        return need(name)

    action = need(action_field)
    reward = maybe(reward_field, "reward")
    done = maybe(done_field, "done")
    used = [n for n in (action, reward, done) if n is not None]
    if len(set(used)) != len(used):
        raise InvalidInputError(f"a field is named for two roles: {used}")
    if obs_fields is None:
        state = "state" if "state" in names and "state" not in used else None
        obs = [n for n in names if n not in used and n != state]
    else:
        obs = [need(n) for n in obs_fields]
        if len(set(obs)) != len(obs):
            raise InvalidInputError(f"obs_fields has duplicates: {list(obs)}")
        twice = sorted(set(obs) & set(used))
        if twice:
            raise InvalidInputError(f"fields {twice} are written as actions/rewards/dones already")
        state = "state" if "state" in names and "state" not in used + obs else None
    keys: dict[str, str] = {}
    for name in obs:
        key = name[4:] if name.startswith("obs_") and len(name) > 4 else name
        if key in keys:
            raise InvalidInputError(
                f"fields {keys[key]!r} and {name!r} would both be written as obs/{key}"
            )
        keys[key] = name
    pairs = tuple((name, key) for key, name in keys.items())
    return _Layout(action=action, reward=reward, done=done, state=state, obs=pairs)


def _write_demo(
    data: Any,  # noqa: ANN401 - an h5py.Group
    name: str,
    episode: Episode,
    layout: _Layout,
    meta: Mapping[str, Any],
    skip: set[str],
) -> None:
    """Writes one episode as ``data/<name>``."""
    h5py = _h5py()
    steps = episode.length
    grp = data.create_group(name)
    grp.create_dataset("actions", data=np.asarray(episode[layout.action]))
    if layout.reward is not None:
        rewards: NDArray[Any] = np.asarray(episode[layout.reward])
    else:
        rewards = np.zeros(steps, dtype=np.float64)
    grp.create_dataset("rewards", data=rewards)
    if layout.done is not None:
        dones: NDArray[Any] = np.asarray(episode[layout.done])
    else:
        dones = np.zeros(steps, dtype=np.int64)
        dones[-1] = 1
    grp.create_dataset("dones", data=dones)
    if layout.state is not None:
        grp.create_dataset("states", data=np.asarray(episode[layout.state]))
    obs = grp.create_group("obs")
    for field, key in layout.obs:
        obs.create_dataset(key, data=np.asarray(episode[field]))
    packed: dict[str, Any] = {}
    for key, value in meta.items():
        if key in skip or key == "num_samples":
            continue
        attr = _attr_value(h5py, value) if key != _META_ATTR and _plain_key(key) else _MISSING
        if attr is _MISSING:
            packed[key] = value
        else:
            grp.attrs[key] = attr
    grp.attrs["num_samples"] = steps
    if packed:
        grp.attrs[_META_ATTR] = json.dumps(packed, allow_nan=False)


def _plain_key(key: str) -> bool:
    return bool(key) and "/" not in key and "\0" not in key and key != "."


def _attr_value(h5py: ModuleType, value: object) -> object:
    """``value`` as an HDF5 attribute that reads back (through _json_safe) equal, or _MISSING."""
    if value is None:
        return h5py.Empty("f8")
    if isinstance(value, str):
        return value if "\0" not in value else _MISSING
    if isinstance(value, bool | float):
        return value
    if isinstance(value, int):
        return value if -(2**63) <= value < 2**63 else _MISSING
    if isinstance(value, list) and value:
        try:
            arr = np.asarray(value)
        except ValueError:  # ragged
            return _MISSING
        if arr.dtype.kind in "bif" and arr.size and _json_safe(arr) == value:
            return arr
    return _MISSING


def _shared_file_meta(metas: Sequence[Mapping[str, Any]]) -> dict[str, object]:
    """``env_args`` / ``file_attrs`` equal in every episode (and writable to ``data``)."""
    out: dict[str, object] = {}
    if not metas:
        return out
    for key in ("env_args", "file_attrs"):
        first = metas[0].get(key, _MISSING)
        if first is _MISSING or any(m.get(key, _MISSING) != first for m in metas[1:]):
            continue
        if key == "file_attrs":
            h5py = _h5py()
            if not isinstance(first, dict) or any(
                k in ("total", "env_args") or not _plain_key(k) or _attr_value(h5py, v) is _MISSING
                for k, v in first.items()
            ):
                continue
        elif first is None:
            continue
        out[key] = first
    return out


def _mask_lists(metas: Sequence[Mapping[str, Any]]) -> dict[str, list[str]] | None:
    """Filter key -> demo names from the episodes' ``filter_keys``, or None if none has any."""
    lists = [m.get("filter_keys", _MISSING) for m in metas]
    if all(v is _MISSING for v in lists):
        return None
    valid = all(
        v is _MISSING
        or (isinstance(v, list) and all(isinstance(k, str) and _plain_key(k) for k in v))
        for v in lists
    )
    if not valid:
        return None
    out: dict[str, list[str]] = {}
    for i, keys in enumerate(lists):
        if isinstance(keys, list):
            for k in keys:
                out.setdefault(k, []).append(f"demo_{i}")
    return out


def _temp_file(parent: Path, name: str) -> Path:
    """A new empty file ``.<name>.<random>.tmp`` in ``parent`` (mode 0o666 less the umask)."""
    while True:
        path = parent / f".{name}.{secrets.token_hex(6)}.tmp"
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:  # pragma: no cover - 48 random bits
            continue
        os.close(fd)
        return path


def _fsync(path: Path) -> None:
    """Flushes a file or directory to disk (best effort for directories)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        if not path.is_dir():
            raise
    finally:
        os.close(fd)
