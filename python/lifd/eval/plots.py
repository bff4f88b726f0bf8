"""PNG plots of the diagnostics (matplotlib with the non-interactive Agg backend)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["bar_plot", "curve_plot", "stepwise_plot"]


def _pyplot() -> Any:  # noqa: ANN401 - matplotlib.pyplot has no useful static type here
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | os.PathLike[str]) -> Path:  # noqa: ANN401
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    _pyplot().close(fig)
    return out


def curve_plot(
    path: str | os.PathLike[str],
    x: Sequence[float],
    left: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    *,
    right: Mapping[str, Sequence[float | None]] | None = None,
    xlabel: str,
    left_label: str,
    right_label: str = "SCI",
    title: str = "",
) -> Path:
    """Lines with error bars on the left axis and optional lines on a right axis.

    Args:
        path: the PNG file.
        x: (K,) x values.
        left: ``{label: ((K,) means, (K,) standard errors)}`` (NaN SE: no bar).
        right: ``{label: (K,) values}`` drawn dashed on a second axis (None: skipped points).
        xlabel: the x axis title.
        left_label: the left axis title.
        right_label: the right axis title.
        title: the figure title.

    Returns:
        The path written.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for label, (mean, se) in left.items():
        ax.errorbar(
            x,
            mean,
            yerr=np.nan_to_num(np.asarray(se, dtype=float)),
            marker="o",
            capsize=3,
            label=label,
        )
    ax.set_xlabel(xlabel)
    ax.set_ylabel(left_label)
    handles, labels = ax.get_legend_handles_labels()
    if right:
        ax2 = ax.twinx()
        for label, values in right.items():
            v = np.array([np.nan if y is None else y for y in values], dtype=float)
            ax2.plot(x, v, linestyle="--", marker="s", label=f"{label} ({right_label})")
        ax2.set_ylabel(right_label)
        h2, l2 = ax2.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
    if handles:
        ax.legend(handles, labels, fontsize=8, loc="best")
    ax.set_title(title)
    return _save(fig, path)


def bar_plot(
    path: str | os.PathLike[str],
    groups: Sequence[str],
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    *,
    ylabel: str,
    title: str = "",
) -> Path:
    """Grouped bars with error bars.

    Args:
        path: the PNG file.
        groups: (G,) group names along x.
        series: ``{label: ((G,) means, (G,) standard errors)}``.
        ylabel: the y axis title.
        title: the figure title.

    Returns:
        The path written.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(max(4.0, 1.2 * len(groups) * max(1, len(series))), 4.0))
    n = max(1, len(series))
    width = 0.8 / n
    xs = np.arange(len(groups), dtype=float)
    for k, (label, (mean, se)) in enumerate(series.items()):
        ax.bar(
            xs + (k - (n - 1) / 2) * width,
            np.nan_to_num(np.asarray(mean, dtype=float)),
            width,
            yerr=np.nan_to_num(np.asarray(se, dtype=float)),
            capsize=3,
            label=label,
        )
    ax.set_xticks(xs, list(groups))
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if series:
        ax.legend(fontsize=8)
    return _save(fig, path)


def stepwise_plot(
    path: str | os.PathLike[str],
    curves: Mapping[str, npt.ArrayLike],
    *,
    shade: tuple[int, int] | None = None,
    ylabel: str = "SCI_t",
    title: str = "",
) -> Path:
    """Stepwise curves (e.g. the ROI-mask SCI_t), with an optional shaded step range.

    Args:
        path: the PNG file.
        curves: ``{label: (H,) values}``.
        shade: ``(first, last)`` steps to shade (inclusive), e.g. the masked steps.
        ylabel: the y axis title.
        title: the figure title.

    Returns:
        The path written.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    if shade is not None:
        ax.axvspan(shade[0], shade[1], color="0.85", label="masked")
    for label, values in curves.items():
        v = np.asarray(values, dtype=float)
        ax.plot(np.arange(v.shape[0]), v, label=label)
    ax.set_xlabel("control step t")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)
