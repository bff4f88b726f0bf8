"""The Look encoder's geometric losses (paper eq. 9-11).

``L_enc = L_cam + L_depth + L_pmap + lambda_track * L_track`` with, per view ``v``:

- ``L_cam = sum_v rho_delta(g_v - g_v^gt)`` on the 9-d pose encoding, where ``rho_delta`` is the
  Huber function of the residual *vector's* Euclidean norm (not an elementwise Huber):
  ``|r|^2 / (2 delta)`` if ``|r| <= delta``, else ``|r| - delta / 2``.
- ``L_track = sum_{j,v} |y_hat_{j,v} - y^gt_{j,v}|_2`` over tracks ``j``.
- ``L_dense`` (once for depth, once for point maps)
  ``= sum_v [ |sigma_v * (Y_hat_v - Y_v)|_1 + |sigma_v * (grad Y_hat_v - grad Y_v)|_1
  - lambda_conf sum_p log sigma_{v,p} ]``.

Our reading, where the paper leaves room:

- ``sigma`` is the head's confidence output exactly as VGGT emits it, ``1 + exp(c) > 0``
  (``depth_conf``, ``world_points_conf``). The paper calls it "softplus weights"; we keep VGGT's
  activation so that official weights keep their meaning. Any positive ``sigma`` is accepted.
- ``grad`` is the forward finite difference along x (width) and along y (height); the
  difference between pixels ``p`` and its right / lower neighbour is weighted by ``sigma`` at
  ``p`` (the left / top pixel). The L1 norm runs over both directions and all channels.
- Normalisation (ours): each per-view pixel sum (value, gradient and log-confidence terms alike)
  is divided by the number of valid pixels of that view, so the image size does not change the
  balance between the terms or against ``L_cam``; tracks are averaged over the visible tracks of
  the view. Per-view losses are summed over views (the paper's ``sum_v``) and averaged over the
  batch. ``L_cam`` is summed over views and averaged over the batch.
- Masks: a dense pixel counts only where ``valid`` is True, a gradient pair only if both its
  pixels are valid, a track point only where ``visible`` is True. A view with no valid pixel (or
  no visible track) contributes 0. Invalid entries of the targets may hold anything, NaN
  included: they are replaced before any arithmetic reaches the gradients.

16-bit inputs are promoted to float32 (sums over many pixels lose too much in 16 bits).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch

from lifd.errors import InvalidDtypeError, InvalidInputError, ShapeError

__all__ = [
    "camera_loss",
    "dense_loss",
    "encoder_loss",
    "huber",
    "track_loss",
]


# ---- checks ------------------------------------------------------------------------------------


def _shape(x: torch.Tensor) -> tuple[int, ...]:
    return tuple(x.shape)


def _check_rank(name: str, x: torch.Tensor, dims: str) -> None:
    """Raise :class:`ShapeError` unless ``x`` has one axis per letter group of ``dims``."""
    want = len(dims.split(","))
    if x.dim() != want:
        raise ShapeError(f"{name} must have shape ({dims}), got {_shape(x)}")


def _check_same(name: str, x: torch.Tensor, ref_name: str, ref: tuple[int, ...]) -> None:
    if _shape(x) != ref:
        raise ShapeError(f"{name} must have shape {ref} (as {ref_name}), got {_shape(x)}")


def _check_mask(name: str, mask: torch.Tensor, ref_name: str, ref: tuple[int, ...]) -> None:
    if mask.dtype != torch.bool:
        raise InvalidDtypeError(f"{name} must be a bool mask, got {mask.dtype}")
    _check_same(name, mask, ref_name, ref)


def _check_non_negative(name: str, value: float) -> None:
    if not math.isfinite(value) or value < 0:
        raise InvalidInputError(f"{name} must be finite and >= 0, got {value!r}")


def _check_positive_conf(name: str, conf: torch.Tensor) -> None:
    # A data-dependent check (one device sync per call): log(sigma) needs sigma > 0, and a
    # non-positive confidence means the head's activation is not what this loss assumes.
    bad = ~(conf > 0)
    if bool(bad.any()):
        raise InvalidInputError(
            f"{name} must be > 0 everywhere (a confidence sigma); found {int(bad.sum())} "
            "values <= 0 or NaN"
        )


def _f32(x: torch.Tensor) -> torch.Tensor:
    """Promote 16-bit floats to float32; other dtypes pass through."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def _safe_norm(x: torch.Tensor) -> torch.Tensor:
    """``|x|_2`` over the last axis, with gradient 0 (not NaN) at ``x = 0``."""
    sq = (x * x).sum(-1)
    pos = sq > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), 0.0)


# ---- terms -------------------------------------------------------------------------------------


def huber(residual: torch.Tensor, delta: float) -> torch.Tensor:
    """The paper's Huber function of a residual vector's Euclidean norm.

    ``rho(r) = |r|^2 / (2 delta)`` if ``|r|_2 <= delta``, else ``|r|_2 - delta / 2``: continuous
    with a continuous first derivative at ``|r| = delta``, and with gradient 0 at ``r = 0``.

    Args:
        residual: ``(..., D)`` residual vectors.
        delta: threshold ``> 0``.

    Returns:
        ``(...)`` one value per vector.

    Raises:
        InvalidInputError: ``delta`` is not finite and > 0.
        ShapeError: ``residual`` is 0-dimensional.
    """
    if not math.isfinite(delta) or delta <= 0:
        raise InvalidInputError(f"huber delta must be finite and > 0, got {delta!r}")
    if residual.dim() == 0:
        raise ShapeError("residual must have shape (..., D), got a scalar")
    sq = (residual * residual).sum(-1)  # |r|^2
    inside = sq <= delta * delta
    quadratic = sq / (2 * delta)
    # sqrt only of values > delta^2 on the branch that uses it, so its gradient stays finite.
    linear = torch.sqrt(torch.where(inside, torch.full_like(sq, delta * delta), sq)) - delta / 2
    return torch.where(inside, quadratic, linear)


def camera_loss(pred: torch.Tensor, target: torch.Tensor, *, delta: float) -> torch.Tensor:
    """``L_cam``: Huber of each view's 9-d pose-encoding residual, summed over views.

    Args:
        pred: ``(B, S, 9)`` predicted pose encodings (VGGT's ``pose_enc``).
        target: ``(B, S, 9)`` ground-truth encodings (see :mod:`lifd.look.geometry`).
        delta: Huber threshold ``> 0``.

    Returns:
        ``()`` sum over views, mean over the batch.

    Raises:
        ShapeError: the shapes are not ``(B, S, 9)`` or differ.
    """
    return _camera_loss(pred, target, delta, ("pred", "target"))


def _camera_loss(
    pred: torch.Tensor, target: torch.Tensor, delta: float, names: tuple[str, str]
) -> torch.Tensor:
    _check_rank(names[0], pred, "B, S, 9")
    if pred.shape[-1] != 9:
        raise ShapeError(f"{names[0]} must have shape (B, S, 9), got {_shape(pred)}")
    _check_same(names[1], target, names[0], _shape(pred))
    per_view = huber(_f32(pred) - _f32(target), delta)  # (B, S)
    return per_view.sum(1).mean()


def track_loss(
    pred: torch.Tensor, target: torch.Tensor, *, visible: torch.Tensor | None = None
) -> torch.Tensor:
    """``L_track``: Euclidean distance between predicted and true track points.

    Args:
        pred: ``(B, S, N, 2)`` predicted pixel positions of N tracks in S views (VGGT's
            ``track``).
        target: ``(B, S, N, 2)`` true positions; entries where ``visible`` is False are ignored
            (they may be NaN).
        visible: ``(B, S, N)`` bool, which points count; None means all.

    Returns:
        ``()`` per view the mean over its visible tracks (0 if none), summed over views, mean
        over the batch.

    Raises:
        ShapeError: mismatched shapes.
        InvalidDtypeError: ``visible`` is not bool.
    """
    return _track_loss(pred, target, visible, ("pred", "target", "visible"))


def _track_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    visible: torch.Tensor | None,
    names: tuple[str, str, str],
) -> torch.Tensor:
    _check_rank(names[0], pred, "B, S, N, 2")
    if pred.shape[-1] != 2:
        raise ShapeError(f"{names[0]} must have shape (B, S, N, 2), got {_shape(pred)}")
    _check_same(names[1], target, names[0], _shape(pred))
    residual = _f32(pred) - _f32(target)  # (B, S, N, 2)
    if visible is None:
        dist = _safe_norm(residual)  # (B, S, N)
        count = torch.full(pred.shape[:2], pred.shape[2], device=pred.device)
    else:
        _check_mask(names[2], visible, names[0], _shape(pred)[:3])
        residual = torch.where(visible[..., None], residual, 0.0)
        dist = _safe_norm(residual)  # (B, S, N), 0 where not visible
        count = visible.sum(-1)  # (B, S)
    per_view = dist.sum(-1) / count.clamp_min(1)  # (B, S)
    return per_view.sum(1).mean()


def dense_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    conf: torch.Tensor,
    *,
    lambda_conf: float,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """``L_dense``: confidence-weighted L1 on values and on spatial gradients, minus log-conf.

    Per view ``v`` with valid pixels ``P_v``::

        ( sum_{p in P_v} sigma_p |Y_hat_p - Y_p|_1
          + sum_{x-pairs (p, p+x) in P_v} sigma_p |(Y_hat_{p+x} - Y_hat_p) - (Y_{p+x} - Y_p)|_1
          + sum_{y-pairs (p, p+y) in P_v} sigma_p |(Y_hat_{p+y} - Y_hat_p) - (Y_{p+y} - Y_p)|_1
          - lambda_conf sum_{p in P_v} log sigma_p ) / |P_v|

    (``|.|_1`` over the C channels; 0 for a view with no valid pixel), summed over views and
    averaged over the batch. See the module docstring for why these choices.

    Args:
        pred: ``(B, S, H, W, C)`` predicted maps (depth: C = 1, point maps: C = 3).
        target: ``(B, S, H, W, C)`` true maps; entries where ``valid`` is False are ignored (they
            may be NaN or inf).
        conf: ``(B, S, H, W)`` confidence ``sigma > 0`` (VGGT's ``*_conf``, ``1 + exp(c)``).
        lambda_conf: weight ``>= 0`` of the log-confidence regulariser (paper: > 0).
        valid: ``(B, S, H, W)`` bool, which pixels have ground truth; None means all.

    Returns:
        ``()`` the loss.

    Raises:
        ShapeError: mismatched shapes.
        InvalidInputError: ``conf`` has a value <= 0 or NaN, or ``lambda_conf`` < 0.
        InvalidDtypeError: ``valid`` is not bool.
    """
    return _dense_loss(pred, target, conf, valid, lambda_conf, ("pred", "target", "conf", "valid"))


def _dense_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    conf: torch.Tensor,
    valid: torch.Tensor | None,
    lambda_conf: float,
    names: tuple[str, str, str, str],
) -> torch.Tensor:
    _check_non_negative("lambda_conf", lambda_conf)
    _check_rank(names[0], pred, "B, S, H, W, C")
    _check_same(names[1], target, names[0], _shape(pred))
    _check_same(names[2], conf, f"{names[0]} without its channel axis", _shape(pred)[:4])
    _check_positive_conf(names[2], conf)
    pred, target, conf = _f32(pred), _f32(target), _f32(conf)
    if valid is None:
        valid = torch.ones(pred.shape[:4], dtype=torch.bool, device=pred.device)
    else:
        _check_mask(names[3], valid, names[0], _shape(pred)[:4])

    # The error is zeroed (by where, which passes no gradient to the other branch) at invalid
    # pixels, so NaN or inf in the target there never reaches a sum or a gradient.
    err = torch.where(valid[..., None], pred - target, 0.0)  # (B, S, H, W, C)
    value = torch.where(valid, conf * err.abs().sum(-1), 0.0).sum((-1, -2))  # (B, S)

    # Forward differences of the error = differences of pred minus differences of target; a
    # pair counts only if both pixels are valid, and is weighted by sigma at its left/top pixel.
    gx = err[:, :, :, 1:] - err[:, :, :, :-1]  # (B, S, H, W-1, C)
    vx = valid[:, :, :, 1:] & valid[:, :, :, :-1]  # (B, S, H, W-1)
    grad_x = torch.where(vx, conf[:, :, :, :-1] * gx.abs().sum(-1), 0.0).sum((-1, -2))
    gy = err[:, :, 1:] - err[:, :, :-1]  # (B, S, H-1, W, C)
    vy = valid[:, :, 1:] & valid[:, :, :-1]  # (B, S, H-1, W)
    grad_y = torch.where(vy, conf[:, :, :-1] * gy.abs().sum(-1), 0.0).sum((-1, -2))

    log_conf = torch.where(valid, torch.log(conf), 0.0).sum((-1, -2))  # (B, S)
    count = valid.sum((-1, -2)).clamp_min(1)  # (B, S)
    per_view = (value + grad_x + grad_y - lambda_conf * log_conf) / count  # (B, S)
    return per_view.sum(1).mean()


# ---- the encoder loss --------------------------------------------------------------------------

_DENSE_TERMS = (("depth", "depth", "depth_conf"), ("pmap", "world_points", "world_points_conf"))
"""(term name, value key, confidence key) of the two dense heads, in VGGT's output names."""


def _need(target: Mapping[str, torch.Tensor], key: str, why: str) -> torch.Tensor:
    if key not in target:
        raise InvalidInputError(f"target[{key!r}] is missing but {why}")
    return target[key]


def encoder_loss(
    pred: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    *,
    lambda_track: float,
    lambda_conf: float,
    huber_delta: float,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``L_enc = L_cam + L_depth + L_pmap + lambda_track L_track`` (paper eq. 9).

    A term runs when ``pred`` holds its prediction; the target must then hold its ground truth.
    Terms whose prediction is absent are skipped (a disabled head, or no query points for the
    tracker), even if the target has them.

    Args:
        pred: the model outputs under VGGT's names: ``pose_enc`` ``(B, S, 9)``,
            ``depth`` ``(B, S, H, W, 1)`` with ``depth_conf`` ``(B, S, H, W)``,
            ``world_points`` ``(B, S, H, W, 3)`` with ``world_points_conf`` ``(B, S, H, W)``,
            ``track`` ``(B, S, N, 2)``. Other keys are ignored.
        target: ``pose_enc`` ``(B, S, 9)``, ``depth`` ``(B, S, H, W, 1)``, ``world_points``
            ``(B, S, H, W, 3)``, ``track`` ``(B, S, N, 2)``, and optionally ``valid``
            ``(B, S, H, W)`` bool (pixels with depth and points) and ``track_visible``
            ``(B, S, N)`` bool.
        lambda_track: weight ``>= 0`` of the track term.
        lambda_conf: weight ``>= 0`` of the dense log-confidence regulariser.
        huber_delta: Huber threshold ``> 0`` of the camera term.

    Returns:
        ``total``: ``()`` the weighted sum; ``parts``: the unweighted terms that ran, among
        ``"cam"``, ``"depth"``, ``"pmap"``, ``"track"`` (each ``()``).

    Raises:
        InvalidInputError: a prediction without its target (or a dense prediction without its
            confidence); no term at all; a bad weight or a non-positive confidence.
        ShapeError: mismatched shapes (the message names the key).
        InvalidDtypeError: a mask that is not bool.
    """
    _check_non_negative("lambda_track", lambda_track)
    _check_non_negative("lambda_conf", lambda_conf)
    parts: dict[str, torch.Tensor] = {}
    if "pose_enc" in pred:
        parts["cam"] = _camera_loss(
            pred["pose_enc"],
            _need(target, "pose_enc", "pred has 'pose_enc'"),
            huber_delta,
            ("pred['pose_enc']", "target['pose_enc']"),
        )
    for term, key, conf_key in _DENSE_TERMS:
        if key not in pred:
            continue
        if conf_key not in pred:
            raise InvalidInputError(
                f"pred[{conf_key!r}] is missing but pred has {key!r} (the dense loss needs both)"
            )
        parts[term] = _dense_loss(
            pred[key],
            _need(target, key, f"pred has {key!r}"),
            pred[conf_key],
            target.get("valid"),
            lambda_conf,
            (f"pred[{key!r}]", f"target[{key!r}]", f"pred[{conf_key!r}]", "target['valid']"),
        )
    if "track" in pred:
        parts["track"] = _track_loss(
            pred["track"],
            _need(target, "track", "pred has 'track'"),
            target.get("track_visible"),
            ("pred['track']", "target['track']", "target['track_visible']"),
        )
    if not parts:
        raise InvalidInputError(
            "encoder_loss: pred holds none of 'pose_enc', 'depth', 'world_points', 'track'"
        )
    weights = {"track": lambda_track}
    terms = [weights.get(k, 1.0) * v for k, v in parts.items()]
    total = torch.stack(terms).sum()
    return total, parts
