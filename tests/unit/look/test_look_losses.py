"""Encoder losses (paper eq. 9-11) against direct loop-based computations."""

from __future__ import annotations

import math

import pytest
import torch

from lifd.errors import InvalidDtypeError, InvalidInputError, ShapeError
from lifd.look.losses import camera_loss, dense_loss, encoder_loss, huber, track_loss

F64 = torch.float64


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ---- independent reference implementations (plain python loops over views and pixels) ----


def ref_rho(r: list[float], delta: float) -> float:
    n = math.sqrt(sum(v * v for v in r))
    return n * n / (2 * delta) if n <= delta else n - delta / 2


def ref_camera(pred: torch.Tensor, target: torch.Tensor, delta: float) -> float:
    b_n, s_n, _ = pred.shape
    total = 0.0
    for b in range(b_n):
        for v in range(s_n):
            total += ref_rho((pred[b, v] - target[b, v]).tolist(), delta)
    return total / b_n


def ref_track(pred: torch.Tensor, target: torch.Tensor, visible: torch.Tensor | None) -> float:
    b_n, s_n, n_n, _ = pred.shape
    total = 0.0
    for b in range(b_n):
        for v in range(s_n):
            acc, count = 0.0, 0
            for j in range(n_n):
                if visible is not None and not visible[b, v, j]:
                    continue
                dx, dy = (pred[b, v, j] - target[b, v, j]).tolist()
                acc += math.hypot(dx, dy)
                count += 1
            total += acc / count if count else 0.0
    return total / b_n


def ref_dense(
    pred: torch.Tensor,
    target: torch.Tensor,
    conf: torch.Tensor,
    lambda_conf: float,
    valid: torch.Tensor | None,
) -> float:
    b_n, s_n, h_n, w_n, c_n = pred.shape

    def ok(b: int, v: int, y: int, x: int) -> bool:
        return valid is None or bool(valid[b, v, y, x])

    total = 0.0
    for b in range(b_n):
        for v in range(s_n):
            acc, count = 0.0, 0
            for y in range(h_n):
                for x in range(w_n):
                    if not ok(b, v, y, x):
                        continue
                    count += 1
                    s = conf[b, v, y, x].item()
                    for c in range(c_n):
                        acc += s * abs(pred[b, v, y, x, c].item() - target[b, v, y, x, c].item())
                    acc -= lambda_conf * math.log(s)
                    for dy, dx in ((0, 1), (1, 0)):
                        y2, x2 = y + dy, x + dx
                        if y2 >= h_n or x2 >= w_n or not ok(b, v, y2, x2):
                            continue
                        for c in range(c_n):
                            gp = pred[b, v, y2, x2, c].item() - pred[b, v, y, x, c].item()
                            gt = target[b, v, y2, x2, c].item() - target[b, v, y, x, c].item()
                            acc += s * abs(gp - gt)
            total += acc / count if count else 0.0
    return total / b_n


def dense_inputs(seed: int, c: int = 3, shape: tuple[int, ...] = (2, 3, 4, 5)):
    g = gen(seed)
    pred = torch.randn(*shape, c, generator=g, dtype=F64)
    target = torch.randn(*shape, c, generator=g, dtype=F64)
    conf = 1 + torch.exp(torch.randn(*shape, generator=g, dtype=F64))
    return pred, target, conf


# ---- huber ----


def test_huber_branches_and_continuity():
    delta = 0.5
    small = torch.tensor([0.3, 0.2], dtype=F64)  # |r| = 0.36 < delta
    large = torch.tensor([1.2, -0.9], dtype=F64)  # |r| = 1.5 > delta
    assert huber(small, delta).item() == pytest.approx(0.13 / (2 * delta))
    assert huber(large, delta).item() == pytest.approx(1.5 - delta / 2)
    # Not elementwise: the branch depends on the vector's norm, not on each component.
    mixed = torch.tensor([0.4, 0.4], dtype=F64)  # each < delta, norm 0.566 > delta
    assert huber(mixed, delta).item() == pytest.approx(math.sqrt(0.32) - delta / 2)
    # Continuous value and slope at |r| = delta.
    direction = torch.tensor([0.6, 0.8], dtype=F64)
    eps = 1e-7
    below = huber(direction * (delta - eps), delta).item()
    above = huber(direction * (delta + eps), delta).item()
    assert below == pytest.approx(delta / 2, abs=1e-6)
    assert above == pytest.approx(delta / 2, abs=1e-6)
    grads = []
    for scale in (delta - 1e-6, delta + 1e-6):
        r = (direction * scale).requires_grad_(True)
        huber(r, delta).backward()
        assert r.grad is not None
        grads.append(r.grad)
    torch.testing.assert_close(grads[0], grads[1], atol=1e-5, rtol=0)


def test_huber_gradient_finite_at_zero():
    r = torch.zeros(4, 9, requires_grad=True)
    huber(r, 1.0).sum().backward()
    assert r.grad is not None
    assert torch.equal(r.grad, torch.zeros(4, 9))


def test_huber_bad_delta():
    with pytest.raises(InvalidInputError, match="delta"):
        huber(torch.zeros(3), 0.0)


# ---- camera ----


def test_camera_loss_matches_loops():
    g = gen(0)
    pred = torch.randn(3, 4, 9, generator=g, dtype=F64)
    # Residual norms from ~0.15 to ~6: both branches for each delta below.
    scale = torch.tensor([0.05, 2.0, 0.3], dtype=F64)[:, None, None]
    target = pred + torch.randn(3, 4, 9, generator=g, dtype=F64) * scale
    for delta in (0.1, 1.0, 10.0):
        expected = ref_camera(pred, target, delta)
        assert camera_loss(pred, target, delta=delta).item() == pytest.approx(expected, rel=1e-12)


def test_camera_loss_shapes():
    with pytest.raises(ShapeError, match="target"):
        camera_loss(torch.zeros(2, 3, 9), torch.zeros(2, 4, 9), delta=1.0)
    with pytest.raises(ShapeError, match="pred"):
        camera_loss(torch.zeros(2, 3, 7), torch.zeros(2, 3, 7), delta=1.0)


# ---- track ----


def test_track_loss_matches_loops():
    g = gen(1)
    pred = torch.randn(2, 3, 5, 2, generator=g, dtype=F64) * 10
    target = torch.randn(2, 3, 5, 2, generator=g, dtype=F64) * 10
    assert track_loss(pred, target).item() == pytest.approx(ref_track(pred, target, None))
    visible = torch.rand(2, 3, 5, generator=g) > 0.4
    visible[1, 2] = False  # a view without visible tracks contributes 0
    target_nan = torch.where(visible[..., None], target, torch.nan)
    got = track_loss(pred, target_nan, visible=visible)
    assert got.item() == pytest.approx(ref_track(pred, target, visible))


def test_track_loss_gradients_finite():
    g = gen(2)
    target = torch.randn(1, 2, 4, 2, generator=g)
    pred = target.clone().requires_grad_(True)  # zero residual: the norm's kink
    visible = torch.tensor([[[True, False, True, True], [False, False, False, False]]])
    track_loss(pred, torch.where(visible[..., None], target, torch.nan), visible=visible).backward()
    assert pred.grad is not None
    assert torch.isfinite(pred.grad).all()


def test_track_loss_bad_inputs():
    with pytest.raises(ShapeError, match="visible"):
        track_loss(
            torch.zeros(1, 2, 3, 2), torch.zeros(1, 2, 3, 2), visible=torch.ones(1, 2, 4) > 0
        )
    with pytest.raises(InvalidDtypeError, match="visible"):
        track_loss(torch.zeros(1, 2, 3, 2), torch.zeros(1, 2, 3, 2), visible=torch.ones(1, 2, 3))


# ---- dense ----


@pytest.mark.parametrize("channels", [1, 3])
def test_dense_loss_matches_loops(channels: int):
    pred, target, conf = dense_inputs(3, c=channels)
    got = dense_loss(pred, target, conf, lambda_conf=0.3)
    assert got.item() == pytest.approx(ref_dense(pred, target, conf, 0.3, None), rel=1e-12)


def test_dense_loss_with_mask_matches_loops():
    pred, target, conf = dense_inputs(4)
    valid = torch.rand(pred.shape[:4], generator=gen(5)) > 0.3
    valid[0, 1] = False  # an empty view contributes 0
    expected = ref_dense(pred, target, conf, 0.2, valid)
    target_bad = torch.where(valid[..., None], target, torch.inf)
    target_bad[..., 0] = torch.where(valid, target_bad[..., 0], torch.nan)
    pred.requires_grad_(True)
    conf.requires_grad_(True)
    got = dense_loss(pred, target_bad, conf, lambda_conf=0.2, valid=valid)
    assert got.item() == pytest.approx(expected, rel=1e-12)
    got.backward()
    assert pred.grad is not None
    assert conf.grad is not None
    assert torch.isfinite(pred.grad).all()
    assert torch.isfinite(conf.grad).all()
    # Invalid pixels get no gradient.
    assert (pred.grad[~valid] == 0).all()
    assert (conf.grad[~valid] == 0).all()


def test_dense_gradient_term_alone():
    # Target = pred + constant: the value term sees the offset, the gradient term sees nothing.
    pred = torch.randn(1, 1, 3, 4, 1, generator=gen(6), dtype=F64)
    conf = torch.full((1, 1, 3, 4), 2.0, dtype=F64)
    got = dense_loss(pred, pred + 0.5, conf, lambda_conf=0.0)
    assert got.item() == pytest.approx(2.0 * 0.5)
    # A ramp along x with the wrong slope: only the gradient term differs from the value term.
    ramp = torch.arange(4, dtype=F64).expand(1, 1, 3, 4)[..., None]
    got = dense_loss(2 * ramp, ramp, torch.ones(1, 1, 3, 4, dtype=F64), lambda_conf=0.0)
    value = ramp.sum().item() / 12
    grad = 3 * 3 * 1.0 / 12  # 3 rows x 3 x-pairs, each |2 - 1|; y-pairs agree
    assert got.item() == pytest.approx(value + grad)


def test_dense_all_invalid_is_zero():
    pred, target, conf = dense_inputs(7)
    pred.requires_grad_(True)
    valid = torch.zeros(pred.shape[:4], dtype=torch.bool)
    got = dense_loss(pred, target * torch.nan, conf, lambda_conf=1.0, valid=valid)
    assert got.item() == 0.0
    got.backward()
    assert pred.grad is not None
    assert torch.equal(pred.grad, torch.zeros_like(pred))


def test_dense_gradient_finite_at_zero_residual():
    pred, _, conf = dense_inputs(8)
    target = pred.clone()
    pred.requires_grad_(True)
    dense_loss(pred, target, conf, lambda_conf=0.1).backward()
    assert pred.grad is not None
    assert torch.isfinite(pred.grad).all()


def test_dense_bad_inputs():
    pred, target, conf = dense_inputs(9)
    with pytest.raises(ShapeError, match="conf"):
        dense_loss(pred, target, conf[..., :-1], lambda_conf=0.1)
    with pytest.raises(ShapeError, match="target"):
        dense_loss(pred, target[..., :1], conf, lambda_conf=0.1)
    with pytest.raises(InvalidInputError, match="conf must be > 0"):
        dense_loss(pred, target, conf - 2.0, lambda_conf=0.1)
    with pytest.raises(InvalidDtypeError, match="valid"):
        dense_loss(pred, target, conf, lambda_conf=0.1, valid=torch.ones(pred.shape[:4]))
    with pytest.raises(InvalidInputError, match="lambda_conf"):
        dense_loss(pred, target, conf, lambda_conf=-1.0)


# ---- encoder loss ----


def full_batch(seed: int):
    g = gen(seed)
    b, s, h, w, n = 2, 3, 4, 5, 6
    pred = {
        "pose_enc": torch.randn(b, s, 9, generator=g, dtype=F64),
        "depth": torch.rand(b, s, h, w, 1, generator=g, dtype=F64) + 0.5,
        "depth_conf": 1 + torch.rand(b, s, h, w, generator=g, dtype=F64),
        "world_points": torch.randn(b, s, h, w, 3, generator=g, dtype=F64),
        "world_points_conf": 1 + torch.rand(b, s, h, w, generator=g, dtype=F64),
        "track": torch.randn(b, s, n, 2, generator=g, dtype=F64),
        "pose_enc_list": [torch.zeros(1)],  # type: ignore[dict-item]  # ignored extra output
    }
    target = {
        "pose_enc": torch.randn(b, s, 9, generator=g, dtype=F64),
        "depth": torch.rand(b, s, h, w, 1, generator=g, dtype=F64) + 0.5,
        "world_points": torch.randn(b, s, h, w, 3, generator=g, dtype=F64),
        "track": torch.randn(b, s, n, 2, generator=g, dtype=F64),
        "valid": torch.rand(b, s, h, w, generator=g) > 0.2,
        "track_visible": torch.rand(b, s, n, generator=g) > 0.3,
    }
    return pred, target


def test_encoder_loss_sums_the_terms():
    pred, target = full_batch(10)
    total, parts = encoder_loss(pred, target, lambda_track=0.05, lambda_conf=0.2, huber_delta=1.0)
    assert set(parts) == {"cam", "depth", "pmap", "track"}
    cam = ref_camera(pred["pose_enc"], target["pose_enc"], 1.0)
    depth = ref_dense(pred["depth"], target["depth"], pred["depth_conf"], 0.2, target["valid"])
    pmap = ref_dense(
        pred["world_points"],
        target["world_points"],
        pred["world_points_conf"],
        0.2,
        target["valid"],
    )
    track = ref_track(pred["track"], target["track"], target["track_visible"])
    assert parts["cam"].item() == pytest.approx(cam, rel=1e-12)
    assert parts["depth"].item() == pytest.approx(depth, rel=1e-12)
    assert parts["pmap"].item() == pytest.approx(pmap, rel=1e-12)
    assert parts["track"].item() == pytest.approx(track, rel=1e-12)
    assert total.item() == pytest.approx(cam + depth + pmap + 0.05 * track, rel=1e-12)


def test_encoder_loss_skips_absent_terms():
    pred, target = full_batch(11)
    del pred["track"], pred["world_points"], pred["world_points_conf"]
    total, parts = encoder_loss(pred, target, lambda_track=0.05, lambda_conf=0.2, huber_delta=1.0)
    assert set(parts) == {"cam", "depth"}
    assert total.item() == pytest.approx((parts["cam"] + parts["depth"]).item())
    # Absent on both sides is fine too.
    del target["track"]
    _, parts = encoder_loss(pred, target, lambda_track=0.05, lambda_conf=0.2, huber_delta=1.0)
    assert set(parts) == {"cam", "depth"}


def test_encoder_loss_errors_name_the_key():
    kw = {"lambda_track": 0.05, "lambda_conf": 0.2, "huber_delta": 1.0}
    pred, target = full_batch(12)
    del target["world_points"]
    with pytest.raises(InvalidInputError, match=r"target\['world_points'\]"):
        encoder_loss(pred, target, **kw)
    pred, target = full_batch(12)
    del pred["depth_conf"]
    with pytest.raises(InvalidInputError, match=r"pred\['depth_conf'\]"):
        encoder_loss(pred, target, **kw)
    pred, target = full_batch(12)
    target["depth"] = target["depth"][..., 0]
    with pytest.raises(ShapeError, match=r"target\['depth'\]"):
        encoder_loss(pred, target, **kw)
    pred, target = full_batch(12)
    pred["world_points_conf"] = pred["world_points_conf"] - 1.5
    with pytest.raises(InvalidInputError, match=r"pred\['world_points_conf'\] must be > 0"):
        encoder_loss(pred, target, **kw)
    pred, target = full_batch(12)
    target["track_visible"] = target["track_visible"][..., :2]
    with pytest.raises(ShapeError, match=r"target\['track_visible'\]"):
        encoder_loss(pred, target, **kw)
    with pytest.raises(InvalidInputError, match="none of"):
        encoder_loss({}, target, **kw)


def test_encoder_loss_backward_and_half_precision():
    pred, target = full_batch(13)
    pred = {k: v.float().requires_grad_(True) for k, v in pred.items() if k != "pose_enc_list"}
    target = {k: v.float() if v.is_floating_point() else v for k, v in target.items()}
    total, _ = encoder_loss(pred, target, lambda_track=0.05, lambda_conf=0.2, huber_delta=1.0)
    total.backward()
    for k, v in pred.items():
        assert v.grad is not None, k
        assert torch.isfinite(v.grad).all(), k
    half = {k: v.detach().bfloat16() for k, v in pred.items()}
    total16, _ = encoder_loss(half, target, lambda_track=0.05, lambda_conf=0.2, huber_delta=1.0)
    assert total16.dtype == torch.float32
