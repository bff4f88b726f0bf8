"""``lifd sci``: the Scene Contradiction Index of token episodes stored as ``.npy`` files."""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lifd import sci
from lifd.cli.table import format_table
from lifd.errors import InvalidInputError, ShapeError
from lifd.files import write_text_atomic


def register(sub: Any) -> None:  # noqa: ANN401 - argparse's subparsers action is private
    """Registers ``lifd sci``."""
    parser = sub.add_parser(
        "sci",
        help="SCI of generated vs teacher tokens (.npy files)",
        description="Each file holds (H, M, d) for one episode or (B, H, M, d) for several; "
        "files are memory-mapped and scored episode by episode, so they may exceed memory.",
    )
    parser.add_argument("generated", help=".npy of generated tokens")
    parser.add_argument("teacher", help=".npy of teacher tokens (same shape except M)")
    parser.add_argument("--warmup", type=int, default=sci.DEFAULT_WARMUP, help="W (default 10)")
    parser.add_argument("--json", metavar="PATH", help="also write per-episode results as JSON")
    parser.set_defaults(run=run)


_NPY_MAGIC = b"\x93NUMPY"


def _open(path: str) -> NDArray[Any]:
    p = Path(path)
    if not p.is_file():
        raise InvalidInputError(f"no such file: {path}")
    try:
        with open(p, "rb") as f:
            magic = f.read(len(_NPY_MAGIC))
    except OSError as e:
        raise InvalidInputError(f"cannot read {path}: {e}") from e
    if magic != _NPY_MAGIC:
        # np.load takes any other file for a pickle and says so; it is simply not a .npy file
        raise InvalidInputError(f"{path} is not a .npy file (no NumPy header)")
    try:
        arr: NDArray[Any] = np.load(p, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise InvalidInputError(f"{path} is not a readable .npy array: {e}") from e
    return arr


def _check_json_target(path: str) -> None:
    """Refuse a ``--json`` destination that cannot be written, before any scoring."""
    parent = Path(path).parent
    if not parent.is_dir():
        raise InvalidInputError(f"--json {path}: folder {parent} does not exist")
    if Path(path).is_dir():
        raise InvalidInputError(f"--json {path} is a folder")


def run(args: argparse.Namespace) -> int:
    """Executes ``lifd sci``."""
    if args.json:
        _check_json_target(args.json)
    g, t = _open(args.generated), _open(args.teacher)
    if g.ndim != t.ndim or g.ndim not in (3, 4):
        raise ShapeError(
            f"generated {g.shape} and teacher {t.shape} must both be (H, M, d) or (B, H, M, d)"
        )
    if g.ndim == 3:
        g, t = g[None], t[None]
    if g.shape[0] != t.shape[0]:
        raise ShapeError(f"generated has {g.shape[0]} episodes but teacher has {t.shape[0]}")
    if g.shape[0] == 0:
        raise ShapeError(f"no episodes: generated {g.shape} and teacher {t.shape} have B = 0")

    def pairs() -> Iterator[tuple[NDArray[Any], NDArray[Any]]]:
        for b in range(g.shape[0]):
            yield g[b], t[b]

    results = list(
        sci.stream_scene_contradiction(pairs(), warmup=args.warmup, progress=g.shape[0] > 1)
    )
    rows = [[b, float(r.sci), float(r.c.mean()), int(r.c.shape[0])] for b, r in enumerate(results)]
    print(format_table(["episode", f"SCI (W={args.warmup})", "mean c_t", "H"], rows))
    print(f"\nmean SCI over {len(results)} episode(s): {np.mean([r.sci for r in results]):.4f}")
    if args.json:
        payload = [{"episode": b, "sci": r.sci, "c": r.c.tolist()} for b, r in enumerate(results)]
        try:
            write_text_atomic(args.json, json.dumps(payload) + "\n")
        except OSError as e:
            raise InvalidInputError(f"cannot write --json {args.json}: {e}") from e
        print(f"wrote {args.json}")
    return 0
