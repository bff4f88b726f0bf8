"""The ROI-mask intervention (paper's cup-intervention figure, appendix B).

A fixed gray ROI covers the policy image at steps 12-24 and is released after step 24. The
frozen teacher sees the unmasked views at every step. Per rollout the stepwise ``SCI_t = 1 -
c_t`` is summarised by `lifd.sci.mask_summary` (Rust): ``SCI_pre`` (mean at {0, 4, 8}),
``ΔSCI_mask`` (mean at {12, 16, 20, 24} minus ``SCI_pre``) and ``T_rec`` (first step after 24
with ``SCI_t <= 1.2 SCI_pre``, minus 24). Our reading of the aggregation: the figure's curve is
the mean over rollouts of the stepwise values (each computed before averaging, as the paper
says); the summaries are computed per rollout and reported as mean ± SE over rollouts
(``T_rec`` over the rollouts that recover, with the recovered count beside it), and, as a check,
also on the mean curve. Episodes should run past the release without stopping at success
(`lifd.eval.envs.EnvSpec.stop_on_success` False); a rollout too short for the protocol is
counted and left out.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from lifd import sci
from lifd.envs.occlusion import RoiMask
from lifd.errors import ConfigError, InvalidInputError
from lifd.eval.diagnostics import Diagnostic, RunSettings, write_diagnostic
from lifd.eval.plots import stepwise_plot
from lifd.eval.policies import PolicyFactory
from lifd.eval.rollout import Perturbation, RolloutResult
from lifd.eval.stats import mean_se

__all__ = ["mean_curve", "roi_mask_diagnostic", "summarize_masked"]


def mean_curve(curves: list[npt.NDArray[np.float64]]) -> npt.NDArray[np.float64]:
    """(H_max,) mean over rollouts of stepwise curves of unequal length (NaN-padded)."""
    if not curves:
        return np.zeros(0)
    h = max(c.shape[0] for c in curves)
    padded = np.full((len(curves), h), np.nan)
    for i, c in enumerate(curves):
        padded[i, : c.shape[0]] = c
    counts = np.isfinite(padded).sum(axis=0)
    sums = np.nansum(padded, axis=0)
    out: npt.NDArray[np.float64] = sums / np.maximum(counts, 1)
    return out


def _stat(values: list[float]) -> dict[str, Any]:
    if not values:
        return {"mean": None, "se": None, "n": 0}
    m, se = mean_se(values)
    return {"mean": m, "se": None if np.isnan(se) else se, "n": len(values)}


def summarize_masked(
    rollouts: list[RolloutResult], protocol: sci.MaskProtocol | None = None
) -> dict[str, Any]:
    """ROI-mask summaries of one method's rollouts.

    Returns:
        ``{"per_rollout": [{"episode", "sci_pre", "delta_mask", "recovery_step", "t_rec"}],
        "sci_pre", "delta_mask", "t_rec": {"mean", "se", "n"}, "recovered": int, "scored": int,
        "skipped": int, "mean_curve": [...], "curve_summary": {...} or None}``.
    """
    protocol = protocol or sci.MaskProtocol()
    per: list[dict[str, Any]] = []
    curves: list[npt.NDArray[np.float64]] = []
    skipped = 0
    for r in rollouts:
        curve = r.stepwise_sci
        if curve is None:
            skipped += 1
            continue
        curves.append(curve)
        try:
            s = sci.mask_summary(curve, protocol)
        except InvalidInputError:
            skipped += 1
            continue
        per.append(
            {
                "episode": r.key.name,
                "sci_pre": s.sci_pre,
                "delta_mask": s.delta_mask,
                "recovery_step": s.recovery_step,
                "t_rec": s.t_rec,
            }
        )
    curve = mean_curve(curves)
    try:
        cs = sci.mask_summary(curve, protocol) if curve.size else None
    except InvalidInputError:
        cs = None
    return {
        "per_rollout": per,
        "sci_pre": _stat([p["sci_pre"] for p in per]),
        "delta_mask": _stat([p["delta_mask"] for p in per]),
        "t_rec": _stat([float(p["t_rec"]) for p in per if p["t_rec"] is not None]),
        "recovered": sum(p["t_rec"] is not None for p in per),
        "scored": len(per),
        "skipped": skipped,
        "mean_curve": curve.tolist(),
        "curve_summary": None
        if cs is None
        else {
            "sci_pre": cs.sci_pre,
            "delta_mask": cs.delta_mask,
            "recovery_step": cs.recovery_step,
            "t_rec": cs.t_rec,
        },
    }


def _fmt(stat: Mapping[str, Any], digits: int = 3) -> str:
    if stat["mean"] is None:
        return "-"
    m = f"{stat['mean']:.{digits}f}"
    return m if stat["se"] is None else f"{m} ± {stat['se']:.{digits}f}"


def roi_mask_diagnostic(
    methods: Mapping[str, PolicyFactory],
    settings: RunSettings,
    out_dir: str | os.PathLike[str],
    *,
    roi: RoiMask | None = None,
    protocol: sci.MaskProtocol | None = None,
) -> Diagnostic:
    """Stepwise SCI, ΔSCI_mask and T_rec for each policy (full, no-memory, no-anchor, ...).

    Args:
        methods: ``{label: factory}``.
        settings: rollouts; a teacher is required.
        out_dir: the output folder.
        roi: the mask (default: the central quarter at steps 12-24).
        protocol: the summary steps (default: the paper's, matching ``roi``'s release).

    Raises:
        ConfigError: no teacher.
    """
    if settings.teacher is None:
        raise ConfigError("the ROI-mask diagnostic needs a teacher (a checkpoint with one)")
    mask = roi or RoiMask()
    proto = protocol or sci.MaskProtocol(release=mask.last_step)
    results = settings.run(methods, [Perturbation(roi=mask)])
    per_method = {
        m: summarize_masked([r for r in results if r.method == m], proto) for m in methods
    }
    header = ["policy", "SCI_pre", "ΔSCI_mask", "T_rec [steps]", "recovered", "success %"]
    rows: list[list[object]] = []
    for m, s in per_method.items():
        mine = [r for r in results if r.method == m]
        rate = 100 * float(np.mean([r.success for r in mine])) if mine else float("nan")
        rows.append(
            [
                m,
                _fmt(s["sci_pre"]),
                _fmt(s["delta_mask"]),
                _fmt(s["t_rec"], 1),
                f"{s['recovered']}/{s['scored']}",
                f"{rate:.1f}",
            ]
        )
    data = {
        "context": settings.context,
        "roi": {"box": list(mask.box), "steps": [mask.first_step, mask.last_step]},
        "protocol": {
            "pre": list(proto.pre),
            "mask": list(proto.mask),
            "release": proto.release,
            "tolerance": proto.tolerance,
        },
        "methods": per_method,
        "rollouts": [r.summary() for r in results],
    }
    diag = Diagnostic(
        "roi_mask",
        header,
        rows,
        data,
        notes=[
            f"Gray ROI {mask.box} on the policy image at steps {mask.first_step}-{mask.last_step}; "
            "summaries per rollout, mean ± SE over rollouts (T_rec over recovered rollouts)."
        ],
    )
    curves = {m: np.asarray(s["mean_curve"]) for m, s in per_method.items()}
    diag.paths.append(
        stepwise_plot(
            Path(out_dir) / "roi_mask.png",
            curves,
            shade=(mask.first_step, mask.last_step),
            title="ROI mask: stepwise SCI",
        )
    )
    return write_diagnostic(diag, out_dir)
