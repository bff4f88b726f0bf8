"""Training logs: a JSON-lines file and TensorBoard scalars, written by rank 0 only."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from types import TracebackType
from typing import Any

__all__ = ["RunLog"]


class RunLog:
    """``metrics.jsonl`` plus TensorBoard events in ``<run>/tb`` (rank 0; others write nothing).

    Args:
        out_dir: the run folder.
        enabled: False on ranks other than 0.
        tensorboard: also write TensorBoard events (skipped with a note when the
            ``tensorboard`` package is missing).
    """

    def __init__(self, out_dir: Path, *, enabled: bool = True, tensorboard: bool = True) -> None:
        self.enabled = enabled
        self._file = (out_dir / "metrics.jsonl").open("a") if enabled else None
        self._writer: Any = None
        if enabled and tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # pragma: no cover - tensorboard is a declared dependency
                warnings.warn("tensorboard is not installed: no TensorBoard events", stacklevel=2)
            else:
                self._writer = SummaryWriter(log_dir=str(out_dir / "tb"))

    def scalars(self, step: int, values: dict[str, float], prefix: str = "train") -> None:
        """Log scalars of one step: a JSON line and one TensorBoard scalar each."""
        if not self.enabled:
            return
        assert self._file is not None
        self._file.write(json.dumps({"step": step, **values}) + "\n")
        self._file.flush()
        if self._writer is not None:
            for key, value in values.items():
                self._writer.add_scalar(f"{prefix}/{key}", value, step)

    def close(self) -> None:
        """Flush and close both outputs."""
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> RunLog:
        """Context manager entry."""
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Closes the log."""
        self.close()
