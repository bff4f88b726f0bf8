"""Tests of lifd.sci: the assignment solver, the matched cosine / SCI and its summaries.

Every numeric result is checked against an independent float64 reference built from numpy and
``scipy.optimize.linear_sum_assignment`` (and, for small square problems, brute force).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from numpy.typing import NDArray

from lifd import _core
from lifd.errors import (
    InfeasibleAssignmentError,
    InvalidDtypeError,
    InvalidInputError,
    LifdError,
    NonFiniteError,
    ShapeError,
    ZeroNormError,
)
from lifd.sci import (
    DEFAULT_WARMUP,
    EpisodeSci,
    MaskProtocol,
    MaskSummary,
    TaskMean,
    linear_sum_assignment,
    mask_summary,
    scene_contradiction,
    scene_contradiction_batch,
    stream_scene_contradiction,
    task_mean,
)

FAST = settings(max_examples=60, deadline=None, database=None)
FLOATS = (np.float32, np.float64)
# c_t against the f64 reference: the f32 path matches in f32 and then recomputes in f64.
TOL = {np.float32: 1e-6, np.float64: 1e-12}
W = DEFAULT_WARMUP


# ============================================================================ references


def lsa_total(cost: NDArray[np.float64], rows: NDArray[np.int64], cols: NDArray[np.int64]) -> float:
    return float(np.asarray(cost, dtype=np.float64)[rows, cols].sum())


def assert_valid_assignment(
    rows: NDArray[np.int64], cols: NDArray[np.int64], shape: tuple[int, int]
) -> None:
    r, c = shape
    k = min(r, c)
    assert rows.dtype == np.int64
    assert cols.dtype == np.int64
    assert rows.shape == (k,)
    assert cols.shape == (k,)
    assert np.all(np.diff(rows) > 0), f"rows not strictly ascending: {rows}"
    assert len(set(cols.tolist())) == k, f"columns not distinct: {cols}"
    if k:
        assert rows.min() >= 0
        assert rows.max() < r
        assert cols.min() >= 0
        assert cols.max() < c
    if r <= c:
        np.testing.assert_array_equal(rows, np.arange(r))
    else:
        np.testing.assert_array_equal(np.sort(cols), np.arange(c))


def assert_same_optimum(cost: NDArray[np.floating], *, maximize: bool = False) -> None:
    """Our solver against scipy: valid layout and the same optimal total."""
    cost64 = np.asarray(cost, dtype=np.float64)
    rows, cols = linear_sum_assignment(cost, maximize=maximize)
    assert_valid_assignment(rows, cols, cost64.shape)
    ref_rows, ref_cols = scipy.optimize.linear_sum_assignment(cost64, maximize=maximize)
    ours, ref = lsa_total(cost64, rows, cols), lsa_total(cost64, ref_rows, ref_cols)
    finite = cost64[np.isfinite(cost64)]
    scale = float(np.abs(finite).max()) if finite.size else 1.0
    atol = 1e-12 * max(scale, 1e-300) * max(min(cost64.shape), 1)
    assert np.isclose(ours, ref, rtol=1e-12, atol=atol), (ours, ref, rows, cols)


def brute_force_min(cost: NDArray[np.float64]) -> float:
    n = cost.shape[0]
    perms = np.array(list(itertools.permutations(range(n))), dtype=np.int64)
    return float(cost[np.arange(n), perms].sum(axis=1).min())


def reference_matching(
    generated: NDArray[np.floating], teacher: NDArray[np.floating]
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """f64 numpy+scipy c_t and Π_t of one (H, M, d) episode."""
    g = np.asarray(generated, dtype=np.float64)
    t = np.asarray(teacher, dtype=np.float64)
    h, _, mt = g.shape[0], g.shape[1], t.shape[1]
    c = np.empty(h)
    perm = np.full((h, mt), -1, dtype=np.int64)
    for s in range(h):
        gu = g[s] / np.linalg.norm(g[s], axis=1, keepdims=True)
        tu = t[s] / np.linalg.norm(t[s], axis=1, keepdims=True)
        cos = gu @ tu.T  # (M_gen, M_teacher)
        r, k = scipy.optimize.linear_sum_assignment(cos, maximize=True)
        c[s] = cos[r, k].mean()
        perm[s, k] = r
    return c, perm


def matched_mean(
    generated: NDArray[np.floating], teacher: NDArray[np.floating], perm: NDArray[np.int64]
) -> NDArray[np.float64]:
    """c_t implied by a returned permutation (f64, from the raw tokens)."""
    g = np.asarray(generated, dtype=np.float64)
    t = np.asarray(teacher, dtype=np.float64)
    out = np.empty(g.shape[0])
    for s in range(g.shape[0]):
        m = np.flatnonzero(perm[s] >= 0)
        a, b = g[s, perm[s, m]], t[s, m]
        cos = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        out[s] = cos.mean()
    return out


def assert_valid_permutation(perm: NDArray[np.int64], m_gen: int, m_teacher: int) -> None:
    assert perm.dtype == np.int64
    assert perm.shape[1] == m_teacher
    for lane in perm:
        matched = lane[lane >= 0]
        assert np.all(lane >= -1)
        assert matched.size == min(m_gen, m_teacher)
        assert len(set(matched.tolist())) == matched.size, f"generated token reused: {lane}"
        assert np.all(matched < m_gen)
        if m_gen < m_teacher:
            np.testing.assert_array_equal(np.sort(matched), np.arange(m_gen))


def check_episode(
    generated: NDArray[np.floating],
    teacher: NDArray[np.floating],
    *,
    warmup: int = W,
    perm_exact: NDArray[np.int64] | None = None,
) -> EpisodeSci:
    """Runs scene_contradiction and checks c, SCI, stepwise and Π against the reference."""
    res = scene_contradiction(generated, teacher, warmup=warmup, return_permutation=True)
    tol = TOL[generated.dtype.type]
    ref_c, _ = reference_matching(generated, teacher)
    h, mg, mt = generated.shape[0], generated.shape[1], teacher.shape[1]
    assert res.c.dtype == np.float64
    assert res.c.shape == (h,)
    np.testing.assert_allclose(res.c, ref_c, rtol=0, atol=tol)
    assert res.warmup == warmup
    assert math.isclose(res.sci, 1.0 - float(np.mean(ref_c[warmup:])), rel_tol=0, abs_tol=tol)
    assert res.sci == pytest.approx(1.0 - float(np.mean(res.c[warmup:])), abs=1e-15)
    np.testing.assert_array_equal(res.stepwise, 1.0 - res.c)
    assert res.permutation is not None
    assert res.permutation.shape == (h, mt)
    assert_valid_permutation(res.permutation, mg, mt)
    # The permutation is the one the c_t was computed with.
    np.testing.assert_allclose(matched_mean(generated, teacher, res.permutation), res.c, atol=1e-12)
    assert 0 <= res.shortcut_steps <= h
    if perm_exact is not None:
        np.testing.assert_array_equal(res.permutation, perm_exact)
    return res


def noisy_permutation(
    rng: np.random.Generator, generated: NDArray[np.floating], noise: float
) -> tuple[NDArray[np.floating], NDArray[np.int64]]:
    """Teacher tokens: a per-step permutation of the generated ones plus relative noise."""
    h, m, d = generated.shape
    perm = np.stack([rng.permutation(m) for _ in range(h)]).astype(np.int64)
    teacher = np.take_along_axis(generated, perm[:, :, None], axis=1).astype(np.float64)
    scale = np.linalg.norm(teacher, axis=2, keepdims=True) / math.sqrt(d)
    teacher = teacher + noise * scale * rng.standard_normal(teacher.shape)
    return teacher.astype(generated.dtype), perm


def tokens(rng: np.random.Generator, shape: tuple[int, ...], dtype: type) -> NDArray[np.floating]:
    return rng.standard_normal(shape).astype(dtype)


# ============================================================================ linear_sum_assignment

shapes = st.tuples(st.integers(1, 8), st.integers(1, 8))
bounded64 = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, width=64)
bounded32 = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, width=32)


@FAST
@given(data=st.data(), shape=shapes, maximize=st.booleans())
def test_lsa_matches_scipy_on_float64(data: st.DataObject, shape: tuple[int, int], maximize: bool):
    cost = data.draw(hnp.arrays(np.float64, shape, elements=bounded64))
    assert_same_optimum(cost, maximize=maximize)


@FAST
@given(data=st.data(), shape=shapes, maximize=st.booleans())
def test_lsa_matches_scipy_on_float32(data: st.DataObject, shape: tuple[int, int], maximize: bool):
    cost = data.draw(hnp.arrays(np.float32, shape, elements=bounded32))
    assert_same_optimum(cost, maximize=maximize)


@FAST
@given(seed=st.integers(0, 2**32 - 1), shape=shapes, maximize=st.booleans())
def test_lsa_matches_scipy_on_random_normal(seed: int, shape: tuple[int, int], maximize: bool):
    cost = np.random.default_rng(seed).standard_normal(shape)
    assert_same_optimum(cost, maximize=maximize)


@FAST
@given(
    data=st.data(),
    shape=shapes,
    maximize=st.booleans(),
    high=st.integers(0, 3),
    dtype=st.sampled_from(FLOATS),
)
def test_lsa_matches_scipy_on_integer_valued_ties(
    data: st.DataObject, shape: tuple[int, int], maximize: bool, high: int, dtype: type
):
    cost = data.draw(hnp.arrays(np.int64, shape, elements=st.integers(0, high))).astype(dtype)
    assert_same_optimum(cost, maximize=maximize)


@FAST
@given(shape=shapes, value=bounded64, maximize=st.booleans())
def test_lsa_constant_matrix(shape: tuple[int, int], value: float, maximize: bool):
    cost = np.full(shape, value)
    assert_same_optimum(cost, maximize=maximize)
    rows, cols = linear_sum_assignment(cost, maximize=maximize)
    assert lsa_total(cost, rows, cols) == pytest.approx(value * min(shape), rel=1e-12, abs=1e-300)


@pytest.mark.parametrize("shape", [(2, 7), (7, 2), (1, 8), (8, 1), (3, 5), (5, 3)])
@pytest.mark.parametrize("maximize", [False, True])
def test_lsa_rectangular_both_ways(shape: tuple[int, int], maximize: bool):
    rng = np.random.default_rng(hash(shape) % 2**32)
    for _ in range(10):
        assert_same_optimum(rng.uniform(-5, 5, shape), maximize=maximize)


@pytest.mark.parametrize("n", range(1, 8))
def test_lsa_brute_force_square(n: int):
    rng = np.random.default_rng(100 + n)
    for trial in range(6):
        cost = rng.uniform(-1, 1, (n, n)) if trial % 2 else rng.integers(0, 3, (n, n)) * 1.0
        rows, cols = linear_sum_assignment(cost)
        assert_valid_assignment(rows, cols, (n, n))
        assert lsa_total(cost, rows, cols) == pytest.approx(brute_force_min(cost), abs=1e-12)
        rows, cols = linear_sum_assignment(cost, maximize=True)
        assert lsa_total(cost, rows, cols) == pytest.approx(-brute_force_min(-cost), abs=1e-12)


def test_lsa_known_problem():
    cost = np.array([[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]])
    rows, cols = linear_sum_assignment(cost)
    np.testing.assert_array_equal(rows, [0, 1, 2])
    np.testing.assert_array_equal(cols, [1, 0, 2])
    rows, cols = linear_sum_assignment(cost, maximize=True)
    assert lsa_total(cost, rows, cols) == 11.0


@FAST
@given(
    seed=st.integers(0, 2**32 - 1),
    shape=shapes,
    p_forbid=st.sampled_from([0.1, 0.3, 0.5, 0.8]),
    maximize=st.booleans(),
)
def test_lsa_forbidden_entries_feasible_or_infeasible(
    seed: int, shape: tuple[int, int], p_forbid: float, maximize: bool
):
    rng = np.random.default_rng(seed)
    cost = rng.uniform(-3, 3, shape)
    cost[rng.random(shape) < p_forbid] = -np.inf if maximize else np.inf
    try:
        ref_rows, ref_cols = scipy.optimize.linear_sum_assignment(cost, maximize=maximize)
    except ValueError as e:
        scipy_error = str(e)
    else:
        scipy_error = ""
    if scipy_error:
        assert "infeasible" in scipy_error
        with pytest.raises(InfeasibleAssignmentError, match="infeasible"):
            linear_sum_assignment(cost, maximize=maximize)
        return
    rows, cols = linear_sum_assignment(cost, maximize=maximize)
    assert_valid_assignment(rows, cols, shape)
    assert np.all(np.isfinite(cost[rows, cols])), "a forbidden pair was used"
    assert lsa_total(cost, rows, cols) == pytest.approx(
        lsa_total(cost, ref_rows, ref_cols), rel=1e-12, abs=1e-12
    )


def test_lsa_forbidden_pairs_are_avoided():
    inf = np.inf
    rows, cols = linear_sum_assignment(np.array([[inf, 1.0], [2.0, inf]]))
    np.testing.assert_array_equal(cols, [1, 0])
    # A tall matrix whose forbidden row can stay unmatched is feasible.
    cost = np.array([[inf, inf], [1.0, 2.0], [3.0, 5.0]])
    rows, cols = linear_sum_assignment(cost)
    np.testing.assert_array_equal(rows, [1, 2])
    np.testing.assert_array_equal(cols, [1, 0])
    # -inf forbids a pair when maximising.
    rows, cols = linear_sum_assignment(np.array([[1.0, -inf], [-inf, 0.5]]), maximize=True)
    np.testing.assert_array_equal(cols, [0, 1])


@pytest.mark.parametrize(
    "cost",
    [
        [[np.inf, np.inf], [1.0, np.inf]],
        [[np.inf]],
        [[np.inf, np.inf, np.inf], [1.0, 2.0, 3.0]],
        [[np.inf, 1.0], [np.inf, 2.0], [np.inf, 3.0]],
    ],
)
def test_lsa_infeasible(cost: list[list[float]]):
    with pytest.raises(InfeasibleAssignmentError, match="infeasible") as info:
        linear_sum_assignment(np.array(cost))
    assert isinstance(info.value, ValueError)
    assert isinstance(info.value, LifdError)


@pytest.mark.parametrize(
    ("cost", "maximize", "where"),
    [
        ([[1.0, 2.0], [np.nan, 0.0]], False, "row 1, column 0"),
        ([[1.0, -np.inf]], False, "row 0, column 1"),
        ([[1.0, np.inf]], True, "row 0, column 1"),
        ([[np.nan], [1.0], [2.0]], False, "row 0, column 0"),
        ([[0.0, 1.0, 2.0], [3.0, 4.0, np.nan]], False, "row 1, column 2"),
    ],
)
def test_lsa_non_finite(cost: list[list[float]], maximize: bool, where: str):
    for dtype in FLOATS:
        with pytest.raises(NonFiniteError, match=where):
            linear_sum_assignment(np.array(cost, dtype=dtype), maximize=maximize)


@pytest.mark.parametrize(
    "view",
    [
        lambda a: a.T,
        lambda a: a[::2, ::-1],
        lambda a: a[:, 1::3],
        lambda a: np.asfortranarray(a),
        lambda a: a[::-1].T[::2],
    ],
)
@pytest.mark.parametrize("dtype", FLOATS)
def test_lsa_non_contiguous_input(view, dtype: type):
    rng = np.random.default_rng(5)
    for _ in range(5):
        a = view(rng.standard_normal((9, 7)).astype(dtype))
        contiguous = np.ascontiguousarray(a)
        rows, cols = linear_sum_assignment(a)
        rows_c, cols_c = linear_sum_assignment(contiguous)
        np.testing.assert_array_equal(rows, rows_c)
        np.testing.assert_array_equal(cols, cols_c)
        assert_same_optimum(a)


@pytest.mark.parametrize(
    "dtype", [np.int64, np.int32, np.uint8, np.bool_, np.float16, np.complex128]
)
def test_lsa_wrong_dtype(dtype: type):
    with pytest.raises(InvalidDtypeError, match=f"dtype {np.dtype(dtype)}") as info:
        linear_sum_assignment(np.ones((2, 2), dtype=dtype))
    assert isinstance(info.value, TypeError)


def test_lsa_integer_list_is_rejected_and_float_list_accepted():
    # lifd.sci passes lists through np.asarray without a dtype: ints stay ints and are refused.
    with pytest.raises(InvalidDtypeError, match="int64"):
        linear_sum_assignment([[1, 2], [3, 4]])
    _, cols = linear_sum_assignment([[1.0, 2.0], [3.0, 0.0]])
    np.testing.assert_array_equal(cols, [0, 1])


@pytest.mark.parametrize("shape", [(3,), (2, 2, 2), (), (1, 1, 1, 1)])
def test_lsa_wrong_rank(shape: tuple[int, ...]):
    with pytest.raises(ShapeError, match=r"\(R, C\)"):
        linear_sum_assignment(np.ones(shape))


@pytest.mark.parametrize("shape", [(0, 3), (3, 0), (0, 0)])
def test_lsa_empty(shape: tuple[int, int]):
    rows, cols = linear_sum_assignment(np.ones(shape))
    assert rows.shape == (0,)
    assert cols.shape == (0,)
    assert rows.dtype == np.int64
    assert cols.dtype == np.int64


# ============================================================================ matched cosine / SCI


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [3, 8, 96, 256])
def test_random_tokens_match_reference(dtype: type, d: int):
    rng = np.random.default_rng(d)
    g = tokens(rng, (14, 6, d), dtype)
    t = tokens(rng, (14, 6, d), dtype)
    check_episode(g, t)
    check_episode(g, t, warmup=0)
    check_episode(g, t, warmup=13)


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize(("d", "m"), [(3, 4), (16, 8), (32, 8), (96, 12), (256, 16)])
def test_noisy_permutation_recovers_the_permutation(dtype: type, d: int, m: int):
    rng = np.random.default_rng(1000 + d)
    g = tokens(rng, (16, m, d), dtype)
    t, perm = noisy_permutation(rng, g, noise=1e-3)
    res = check_episode(g, t, perm_exact=perm)
    assert np.all(res.c > 0.99)
    assert res.sci < 0.01


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [3, 33, 96, 256])
def test_noisy_permutation_larger_noise(dtype: type, d: int):
    # Enough noise that some steps need the solver and the certificate fails on some.
    rng = np.random.default_rng(2000 + d)
    g = tokens(rng, (24, 10, d), dtype)
    t, _ = noisy_permutation(rng, g, noise=0.8)
    check_episode(g, t)


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [3, 32, 96, 256])
def test_exact_permutation_has_c_one(dtype: type, d: int):
    rng = np.random.default_rng(3000 + d)
    g = tokens(rng, (12, 7, d), dtype)
    perm = np.stack([rng.permutation(7) for _ in range(12)]).astype(np.int64)
    t = np.take_along_axis(g, perm[:, :, None], axis=1)
    for teacher in (t, (t * 3.5).astype(dtype)):  # cosine ignores scale
        res = scene_contradiction(g, teacher, return_permutation=True)
        np.testing.assert_allclose(res.c, 1.0, rtol=0, atol=1e-12)
        assert res.sci == pytest.approx(0.0, abs=1e-12)
        np.testing.assert_array_equal(res.permutation, perm)
        # Every row's best column is its own copy: no step needs the solver.
        assert res.shortcut_steps == 12


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [3, 64])
def test_duplicate_tokens(dtype: type, d: int):
    rng = np.random.default_rng(4000 + d)
    g = tokens(rng, (12, 6, d), dtype)
    g[:, 1] = g[:, 0]
    g[:, 4] = g[:, 0]
    g[:, 5] = g[:, 2]
    t = tokens(rng, (12, 6, d), dtype)
    check_episode(g, t)
    check_episode(t, g)
    # Teacher is the generated set itself: every teacher token gets an identical token.
    res = check_episode(g, g.copy())
    np.testing.assert_allclose(res.c, 1.0, atol=1e-12)
    assert res.permutation is not None
    matched = np.take_along_axis(g, res.permutation[:, :, None], axis=1)
    np.testing.assert_array_equal(matched, g)


@pytest.mark.parametrize("dtype", FLOATS)
def test_all_tokens_identical(dtype: type):
    rng = np.random.default_rng(7)
    g = np.broadcast_to(tokens(rng, (12, 1, 5), dtype), (12, 4, 5)).copy()
    t = tokens(rng, (12, 3, 5), dtype)
    check_episode(g, t)
    check_episode(t, g)


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize(("mg", "mt"), [(3, 7), (7, 3), (1, 5), (5, 1), (2, 3)])
@pytest.mark.parametrize("d", [4, 96])
def test_rectangular_token_sets(dtype: type, mg: int, mt: int, d: int):
    rng = np.random.default_rng(mg * 100 + mt * 10 + d)
    g = tokens(rng, (12, mg, d), dtype)
    t = tokens(rng, (12, mt, d), dtype)
    res = check_episode(g, t)
    assert res.permutation is not None
    unmatched = (res.permutation == -1).sum(axis=1)
    np.testing.assert_array_equal(unmatched, max(mt - mg, 0))


@pytest.mark.parametrize("dtype", FLOATS)
def test_rectangular_subset_is_found(dtype: type):
    # Generated tokens are a noisy subset of the teacher's: c ≈ 1 over the min(M) matched pairs.
    rng = np.random.default_rng(11)
    t = tokens(rng, (12, 8, 40), dtype)
    keep = np.array([6, 1, 3])
    g = (t[:, keep] + 1e-4 * rng.standard_normal((12, 3, 40))).astype(dtype)
    res = check_episode(g, t)
    assert res.permutation is not None
    expected = np.full(8, -1)
    expected[keep] = np.arange(3)
    np.testing.assert_array_equal(res.permutation, np.broadcast_to(expected, (12, 8)))
    assert np.all(res.c > 0.999)
    # And the other way round: every teacher token is matched.
    res = check_episode(t, g)
    np.testing.assert_array_equal(res.permutation, np.broadcast_to(keep, (12, 3)))


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [32, 96, 256])
def test_mixed_steps_exercise_both_paths(dtype: type, d: int):
    # Noisy-permutation steps (certificate) interleaved with unrelated steps (full matrix).
    rng = np.random.default_rng(5000 + d)
    h, m = 48, 10
    g = tokens(rng, (h, m, d), dtype)
    t, perm = noisy_permutation(rng, g, noise=0.05)
    unrelated = np.arange(h) % 5 == 2
    t[unrelated] = tokens(rng, (int(unrelated.sum()), m, d), dtype)
    res = check_episode(g, t)
    assert res.permutation is not None
    np.testing.assert_array_equal(res.permutation[~unrelated], perm[~unrelated])


@pytest.mark.parametrize("dtype", FLOATS)
def test_near_ties_between_generated_tokens(dtype: type):
    rng = np.random.default_rng(12)
    base = rng.standard_normal((12, 1, 64))
    g = (base + 1e-3 * rng.standard_normal((12, 6, 64))).astype(dtype)
    t = (base + 1e-3 * rng.standard_normal((12, 6, 64))).astype(dtype)
    check_episode(g, t)


@FAST
@given(
    seed=st.integers(0, 2**32 - 1),
    h=st.integers(1, 5),
    mg=st.integers(1, 7),
    mt=st.integers(1, 7),
    d=st.sampled_from([1, 2, 3, 8, 33, 64]),
    dtype=st.sampled_from(FLOATS),
    mode=st.sampled_from(["random", "noisy", "integer"]),
    data=st.data(),
)
def test_property_matches_reference(
    seed: int, h: int, mg: int, mt: int, d: int, dtype: type, mode: str, data: st.DataObject
):
    rng = np.random.default_rng(seed)
    g = tokens(rng, (h, mg, d), dtype)
    if mode == "noisy":
        t, _ = noisy_permutation(rng, g, noise=0.1)
        t = t[:, :mt] if mt <= mg else np.concatenate([t, tokens(rng, (h, mt - mg, d), dtype)], 1)
    elif mode == "integer":
        # Small integer coordinates: many exact ties in the cosine matrix.
        g = rng.integers(1, 3, (h, mg, d)).astype(dtype)
        t = rng.integers(1, 3, (h, mt, d)).astype(dtype)
    else:
        t = tokens(rng, (h, mt, d), dtype)
    warmup = data.draw(st.integers(0, h - 1))
    check_episode(g, t, warmup=warmup)


def test_sci_is_one_minus_the_mean_after_warmup():
    rng = np.random.default_rng(13)
    g = tokens(rng, (30, 5, 8), np.float64)
    t = tokens(rng, (30, 5, 8), np.float64)
    for warmup in (0, 1, 10, 29):
        res = scene_contradiction(g, t, warmup=warmup)
        assert res.sci == pytest.approx(1.0 - res.c[warmup:].mean(), abs=1e-15)
        assert res.warmup == warmup
    assert scene_contradiction(g, t).warmup == 10
    # Changing steps before the warm-up leaves the SCI unchanged.
    g2 = g.copy()
    g2[:W] = tokens(rng, (W, 5, 8), np.float64)
    assert scene_contradiction(g2, t).sci == pytest.approx(scene_contradiction(g, t).sci, abs=1e-15)
    assert scene_contradiction(g2, t, warmup=0).sci != pytest.approx(
        scene_contradiction(g, t, warmup=0).sci, abs=1e-9
    )


def test_episode_sci_fields():
    rng = np.random.default_rng(14)
    g = tokens(rng, (12, 3, 4), np.float64)
    res = scene_contradiction(g, g)
    assert isinstance(res, EpisodeSci)
    assert res.permutation is None
    assert isinstance(res.sci, float)
    assert isinstance(res.shortcut_steps, int)
    np.testing.assert_array_equal(res.stepwise, 1.0 - res.c)
    assert res.stepwise.dtype == np.float64


@pytest.mark.parametrize("dtype", FLOATS)
def test_batch_equals_per_episode(dtype: type):
    rng = np.random.default_rng(15)
    b, h, mg, mt, d = 4, 13, 6, 5, 40
    g = tokens(rng, (b, h, mg, d), dtype)
    t = tokens(rng, (b, h, mt, d), dtype)
    t[1, :, :, :] = np.take_along_axis(g[1], rng.permutation(mg)[None, :mt, None], axis=1)
    batch = scene_contradiction_batch(g, t, return_permutation=True, warmup=3)
    assert len(batch) == b
    for e in range(b):
        single = scene_contradiction(g[e], t[e], return_permutation=True, warmup=3)
        np.testing.assert_allclose(batch[e].c, single.c, rtol=0, atol=1e-12)
        assert batch[e].sci == pytest.approx(single.sci, abs=1e-12)
        np.testing.assert_array_equal(batch[e].permutation, single.permutation)
        assert batch[e].warmup == 3
        ref_c, _ = reference_matching(g[e], t[e])
        np.testing.assert_allclose(batch[e].c, ref_c, atol=TOL[dtype])


@pytest.mark.parametrize("dtype", FLOATS)
def test_core_matched_cosine_layouts(dtype: type):
    rng = np.random.default_rng(16)
    g = tokens(rng, (2, 12, 4, 6), dtype)
    t = tokens(rng, (2, 12, 3, 6), dtype)
    c, perm, shortcut = _core.matched_cosine(g, t, True)
    assert c.shape == (2, 12)
    assert c.dtype == np.float64
    assert perm.shape == (2, 12, 3)
    assert perm.dtype == np.int64
    assert shortcut.shape == (2, 12)
    assert shortcut.dtype == np.bool_
    c1, perm1, shortcut1 = _core.matched_cosine(g[1], t[1], True)
    assert c1.shape == (12,)
    assert perm1.shape == (12, 3)
    assert shortcut1.shape == (12,)
    np.testing.assert_allclose(c1, c[1], atol=1e-12)
    np.testing.assert_array_equal(perm1, perm[1])
    c_np, perm_none, _ = _core.matched_cosine(g, t)
    assert perm_none is None
    np.testing.assert_array_equal(c_np, c)
    ref_c, _ = reference_matching(g[0], t[0])
    np.testing.assert_allclose(c[0], ref_c, atol=TOL[dtype])
    sci = _core.sci_from_cosine(c, 10)
    np.testing.assert_allclose(sci, 1.0 - c[:, 10:].mean(axis=1), atol=1e-15)
    np.testing.assert_allclose(_core.sci_from_cosine(c[0]), [1.0 - c[0, 10:].mean()], atol=1e-15)


STRIDED_VIEWS = {
    "every_other_dim": lambda a: a[..., ::2],
    "reversed_steps": lambda a: a[::-1],
    "transposed_copy": lambda a: np.ascontiguousarray(np.moveaxis(a, -1, 0)).transpose(
        *range(1, a.ndim), 0
    ),
    "fortran": np.asfortranarray,
    "token_slice": lambda a: a[..., 1:, :],
}


@pytest.mark.parametrize("view", STRIDED_VIEWS.values(), ids=STRIDED_VIEWS.keys())
@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [6, 80])
def test_strided_inputs_match_contiguous(view, dtype: type, d: int):
    rng = np.random.default_rng(17)
    g_full = tokens(rng, (13, 6, 2 * d), dtype)
    t_full, _ = noisy_permutation(rng, g_full, noise=0.3)
    g, t = view(g_full), view(t_full)
    assert not (g.flags.c_contiguous and t.flags.c_contiguous)
    gc, tc = np.ascontiguousarray(g), np.ascontiguousarray(t)
    a = scene_contradiction(g, t, return_permutation=True)
    b = scene_contradiction(gc, tc, return_permutation=True)
    np.testing.assert_allclose(a.c, b.c, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(a.permutation, b.permutation)
    assert a.sci == pytest.approx(b.sci, abs=1e-12)
    # Only one side strided, and the batch entry point.
    c = scene_contradiction(g, tc)
    np.testing.assert_allclose(c.c, b.c, atol=1e-12)
    # A strided (B, H, M, d) batch: every other slot of a wider buffer.
    buf = np.zeros((2, *tc.shape[:-1], 2 * tc.shape[-1]), dtype=dtype)
    buf[..., ::2] = tc
    batch = scene_contradiction_batch(np.stack([gc, gc]), buf[..., ::2])
    np.testing.assert_allclose(batch[1].c, b.c, atol=1e-12)


@pytest.mark.parametrize("dtype", FLOATS)
def test_memmap_input(tmp_path: Path, dtype: type):
    rng = np.random.default_rng(18)
    g = tokens(rng, (12, 5, 16), dtype)
    t = tokens(rng, (12, 5, 16), dtype)
    gp, tp = tmp_path / "g.npy", tmp_path / "t.npy"
    np.save(gp, g)
    np.save(tp, t)
    gm = np.load(gp, mmap_mode="r")
    tm = np.load(tp, mmap_mode="r")
    assert isinstance(gm, np.memmap)
    expected = scene_contradiction(g, t, return_permutation=True)
    got = scene_contradiction(gm, tm, return_permutation=True)
    np.testing.assert_array_equal(got.c, expected.c)
    np.testing.assert_array_equal(got.permutation, expected.permutation)
    raw = np.memmap(tmp_path / "raw.bin", dtype=dtype, mode="w+", shape=g.shape)
    raw[:] = g
    raw.flush()
    ro = np.memmap(tmp_path / "raw.bin", dtype=dtype, mode="r", shape=g.shape)
    np.testing.assert_array_equal(scene_contradiction(ro, t).c, expected.c)
    del raw, ro, gm, tm


def test_stream_matches_individual_calls():
    rng = np.random.default_rng(19)
    episodes = [
        (tokens(rng, (h, mg, d), dt), tokens(rng, (h, mt, d), dt))
        for h, mg, mt, d, dt in [
            (11, 3, 3, 4, np.float64),
            (15, 5, 2, 40, np.float32),
            (12, 2, 6, 7, np.float64),
        ]
    ]
    consumed: list[int] = []

    def source() -> Iterator[tuple[NDArray[np.floating], NDArray[np.floating]]]:
        for i, pair in enumerate(episodes):
            consumed.append(i)
            yield pair

    stream = stream_scene_contradiction(source(), return_permutation=True)
    assert consumed == []  # lazy
    got = list(stream)
    assert len(got) == len(episodes)
    for res, (g, t) in zip(got, episodes, strict=True):
        single = scene_contradiction(g, t, return_permutation=True)
        np.testing.assert_array_equal(res.c, single.c)
        np.testing.assert_array_equal(res.permutation, single.permutation)
        assert res.sci == single.sci
        assert res.c.shape == (g.shape[0],)
    warm = list(stream_scene_contradiction(iter(episodes), warmup=2))
    assert [r.warmup for r in warm] == [2, 2, 2]
    assert all(r.permutation is None for r in warm)
    assert warm[0].sci == pytest.approx(1.0 - warm[0].c[2:].mean(), abs=1e-15)


def test_stream_progress_bar(capsys: pytest.CaptureFixture[str]):
    rng = np.random.default_rng(20)
    pairs = [(tokens(rng, (11, 2, 3), np.float64),) * 2 for _ in range(3)]
    got = list(stream_scene_contradiction(pairs, progress=True))
    assert len(got) == 3
    assert "SCI" in capsys.readouterr().err


def test_python_list_input():
    rng = np.random.default_rng(21)
    g = tokens(rng, (11, 3, 4), np.float64)
    t = tokens(rng, (11, 3, 4), np.float64)
    # Lists of floats go through np.asarray as float64 and give the array answer.
    from_lists = scene_contradiction(g.tolist(), t.tolist())
    np.testing.assert_array_equal(from_lists.c, scene_contradiction(g, t).c)
    # Lists of ints become int64 arrays, which the core refuses by name.
    ints = np.ones((11, 3, 4), dtype=np.int64).tolist()
    with pytest.raises(InvalidDtypeError, match="int64"):
        scene_contradiction(ints, ints)
    # The native function itself wants numpy arrays.
    with pytest.raises(TypeError, match="numpy array"):
        _core.matched_cosine(g.tolist(), t)


@pytest.mark.parametrize("scale", [1e-150, 1e150, 1e-200, 1e200, 1e300, 1e-310])
def test_cosine_is_scale_invariant_for_extreme_finite_float64(scale: float):
    """Finite, non-zero tokens have a defined cosine however large or small they are."""
    rng = np.random.default_rng(22)
    g = tokens(rng, (12, 4, 5), np.float64)
    t = tokens(rng, (12, 4, 5), np.float64)
    base = scene_contradiction(g, t, return_permutation=True)
    c, perm, _ = _core.matched_cosine(g * scale, t * scale, True)
    np.testing.assert_allclose(c, base.c, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(perm, base.permutation)
    res = scene_contradiction(g * scale, t * scale)
    assert res.sci == pytest.approx(base.sci, abs=1e-12)


def test_one_side_extreme_scale():
    rng = np.random.default_rng(23)
    g = tokens(rng, (12, 4, 5), np.float64)
    t = tokens(rng, (12, 4, 5), np.float64)
    base = scene_contradiction(g, t).c
    np.testing.assert_allclose(scene_contradiction(g * 1e150, t).c, base, atol=1e-12)
    np.testing.assert_allclose(scene_contradiction(g * 1e300, t * 1e-300).c, base, atol=1e-12)
    big32 = (g / np.abs(g).max() * 3e38).astype(np.float32)
    ref, _ = reference_matching(big32, t.astype(np.float32))
    np.testing.assert_allclose(scene_contradiction(big32, t.astype(np.float32)).c, ref, atol=1e-6)


# ============================================================================ bad input


def ep(h: int = 12, m: int = 3, d: int = 4, dtype: type = np.float64, seed: int = 0):
    return tokens(np.random.default_rng(seed), (h, m, d), dtype)


@pytest.mark.parametrize(
    ("g_shape", "t_shape"),
    [((12, 3), (12, 3)), ((12, 3, 4, 1, 1), (12, 3, 4, 1, 1)), ((12, 3, 4), (1, 12, 3, 4))],
)
def test_wrong_rank(g_shape: tuple[int, ...], t_shape: tuple[int, ...]):
    with pytest.raises(ShapeError, match=r"\(H, M, d\)"):
        scene_contradiction(np.ones(g_shape), np.ones(t_shape))
    with pytest.raises(ShapeError, match="dims"):
        _core.matched_cosine(np.ones(g_shape), np.ones(t_shape))


def test_wrong_rank_batch():
    with pytest.raises(ShapeError, match=r"\(B, H, M, d\)"):
        scene_contradiction_batch(ep(), ep())


def test_mismatched_d_h_and_b():
    with pytest.raises(ShapeError, match="token width d"):
        scene_contradiction(ep(d=4), ep(d=5))
    with pytest.raises(ShapeError, match="steps H"):
        scene_contradiction(ep(h=12), ep(h=13))
    with pytest.raises(ShapeError, match=r"\[1, 12, 3, 4\].*\[1, 11, 3, 4\]"):
        scene_contradiction(ep(h=12), ep(h=11))
    with pytest.raises(ShapeError, match="episodes B"):
        scene_contradiction_batch(np.stack([ep(), ep()]), ep()[None])


@pytest.mark.parametrize("shape", [(0, 3, 4), (12, 0, 4), (12, 3, 0)])
@pytest.mark.parametrize("side", ["generated", "teacher"])
def test_empty_axes(shape: tuple[int, ...], side: str):
    empty, full = np.ones(shape), ep()
    g, t = (empty, full) if side == "generated" else (full, empty)
    with pytest.raises(ShapeError, match=f"{side} is empty"):
        scene_contradiction(g, t)
    with pytest.raises(ShapeError, match="empty"):
        _core.matched_cosine(g, t)


def test_empty_batch():
    with pytest.raises(ShapeError, match="empty"):
        scene_contradiction_batch(np.ones((0, 12, 3, 4)), np.ones((0, 12, 3, 4)))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("side", ["generated", "teacher"])
@pytest.mark.parametrize("dtype", FLOATS)
def test_non_finite_tokens_are_located(bad: float, side: str, dtype: type):
    g, t = ep(dtype=dtype, seed=1), ep(dtype=dtype, seed=2)
    (g if side == "generated" else t)[7, 2, 1] = bad
    with pytest.raises(NonFiniteError, match=f"{side} .*episode 0, step 7, token 2"):
        scene_contradiction(g, t)
    batch_g, batch_t = np.stack([ep(dtype=dtype), g]), np.stack([ep(dtype=dtype), t])
    with pytest.raises(NonFiniteError, match="episode 1, step 7, token 2"):
        scene_contradiction_batch(batch_g, batch_t)


@pytest.mark.parametrize("side", ["generated", "teacher"])
@pytest.mark.parametrize("dtype", FLOATS)
def test_zero_norm_token(side: str, dtype: type):
    g, t = ep(dtype=dtype, seed=1), ep(dtype=dtype, seed=2)
    (g if side == "generated" else t)[11, 0] = 0.0
    with pytest.raises(ZeroNormError, match=f"{side} has a zero-norm token at .*step 11, token 0"):
        scene_contradiction(g, t)


def test_first_bad_token_is_reported():
    g, t = ep(seed=1), ep(seed=2)
    g[9, 1] = np.nan
    g[3, 2] = np.nan
    with pytest.raises(NonFiniteError, match="step 3, token 2"):
        scene_contradiction(g, t)


@pytest.mark.parametrize(("h", "warmup"), [(10, 10), (5, 10), (3, 3), (1, 1)])
def test_h_not_above_warmup(h: int, warmup: int):
    with pytest.raises(InvalidInputError, match=f"H = {h}.*W = {warmup}"):
        scene_contradiction(ep(h=h), ep(h=h), warmup=warmup)
    with pytest.raises(InvalidInputError, match="H > W"):
        _core.sci_from_cosine(np.ones(h), warmup)


def test_negative_warmup():
    with pytest.raises(InvalidInputError, match="warmup must be >= 0"):
        scene_contradiction(ep(), ep(), warmup=-1)


def test_sci_from_cosine_rejects_non_finite():
    c = np.ones(12)
    c[11] = np.nan
    with pytest.raises(NonFiniteError, match="step 11"):
        _core.sci_from_cosine(c, 10)


@pytest.mark.parametrize(("gd", "td"), [(np.float32, np.float64), (np.float64, np.float32)])
def test_dtype_mismatch(gd: type, td: type):
    with pytest.raises(InvalidDtypeError, match="same dtype") as info:
        scene_contradiction(ep(dtype=gd), ep(dtype=td))
    assert isinstance(info.value, TypeError)
    assert np.dtype(gd).name in str(info.value)


@pytest.mark.parametrize("dtype", [np.int64, np.int32, np.float16, np.bool_, np.complex64, object])
@pytest.mark.parametrize("side", ["generated", "teacher"])
def test_wrong_dtype(dtype: type, side: str):
    bad = np.ones((12, 3, 4), dtype=dtype)
    g, t = (bad, ep()) if side == "generated" else (ep(), bad)
    with pytest.raises(InvalidDtypeError, match=f"{side} has dtype") as info:
        scene_contradiction(g, t)
    assert isinstance(info.value, TypeError)


# ============================================================================ mask_summary


def paper_curve() -> NDArray[np.float64]:
    curve = np.full(40, 0.5)
    curve[[0, 4, 8]] = 0.25  # SCI_pre = 0.25
    curve[[12, 16, 20, 24]] = [0.75, 0.5, 1.0, 0.75]  # masked mean 0.75
    curve[1] = 0.9  # steps outside the sets are not read
    return curve


def test_mask_summary_paper_defaults():
    curve = paper_curve()
    curve[29] = 0.3  # == 1.2 · 0.25 exactly in floating point: recovered (<=)
    assert 1.2 * 0.25 == 0.3
    s = mask_summary(curve)
    assert isinstance(s, MaskSummary)
    assert s.sci_pre == 0.25
    assert s.delta_mask == 0.5
    assert s.recovery_step == 29
    assert s.t_rec == 5
    assert mask_summary(curve, MaskProtocol()) == s
    assert MaskProtocol() == MaskProtocol(
        pre=(0, 4, 8), mask=(12, 16, 20, 24), release=24, tolerance=1.2
    )


def test_mask_summary_threshold_is_inclusive_and_strictly_after_release():
    curve = paper_curve()
    curve[29] = np.nextafter(0.3, 1.0)  # just above the threshold
    curve[33] = 0.1
    s = mask_summary(curve)
    assert s.recovery_step == 33
    assert s.t_rec == 9
    curve[25] = 0.3
    assert mask_summary(curve).t_rec == 1
    # A low value at the release step itself is not a recovery.
    p = MaskProtocol(pre=(0,), mask=(1,), release=2, tolerance=1.0)
    s = mask_summary(np.array([0.2, 0.9, 0.1, 0.5, 0.2]), p)
    assert s.recovery_step == 4
    assert s.t_rec == 2


def test_mask_summary_never_recovers():
    s = mask_summary(paper_curve())
    assert s.recovery_step is None
    assert s.t_rec is None
    assert s.sci_pre == 0.25
    # The last step is the release: nothing after it to search.
    s = mask_summary(paper_curve()[:25])
    assert s.recovery_step is None
    assert s.t_rec is None


def test_mask_summary_custom_protocol():
    curve = np.array([0.1, 0.3, 0.2, 0.8, 0.6, 0.45, 0.39, 0.1])
    p = MaskProtocol(pre=(1, 2), mask=(3, 4), release=4, tolerance=1.5)
    s = mask_summary(curve, p)
    assert s.sci_pre == pytest.approx(0.25)
    assert s.delta_mask == pytest.approx(0.7 - 0.25)
    # Threshold 1.5 · 0.25 = 0.375: steps 5 (0.45) and 6 (0.39) are above it, step 7 is not.
    assert s.recovery_step == 7
    assert s.t_rec == 3


def test_mask_summary_of_an_episode():
    rng = np.random.default_rng(24)
    g = tokens(rng, (40, 4, 6), np.float64)
    t, _ = noisy_permutation(rng, g, noise=0.2)
    t[12:25] = tokens(rng, (13, 4, 6), np.float64)
    res = scene_contradiction(g, t)
    s = mask_summary(res.stepwise)
    st_ = res.stepwise
    pre = st_[[0, 4, 8]].mean()
    assert s.sci_pre == pytest.approx(pre, abs=1e-15)
    assert s.delta_mask == pytest.approx(st_[[12, 16, 20, 24]].mean() - pre, abs=1e-15)
    after = [t for t in range(25, 40) if st_[t] <= 1.2 * pre]
    assert s.recovery_step == (after[0] if after else None)
    assert s.t_rec == (after[0] - 24 if after else None)


@pytest.mark.parametrize(
    ("protocol", "h", "match"),
    [
        (MaskProtocol(), 20, "mask step 20 is outside an episode of H = 20"),
        (MaskProtocol(), 8, "pre-mask step 8 is outside"),
        (MaskProtocol(pre=(0, 40)), 40, "pre-mask step 40"),
        (MaskProtocol(release=40), 40, "release step 40"),
        (MaskProtocol(pre=()), 40, "pre-mask step set is empty"),
        (MaskProtocol(mask=()), 40, "mask step set is empty"),
        (MaskProtocol(tolerance=0.0), 40, "tolerance"),
        (MaskProtocol(tolerance=-1.2), 40, "tolerance"),
        (MaskProtocol(tolerance=float("nan")), 40, "tolerance"),
        (MaskProtocol(tolerance=float("inf")), 40, "tolerance"),
    ],
)
def test_mask_summary_invalid_protocol(protocol: MaskProtocol, h: int, match: str):
    with pytest.raises(InvalidInputError, match=match):
        mask_summary(np.full(h, 0.5), protocol)


@pytest.mark.parametrize(
    "protocol",
    [MaskProtocol(pre=(-1, 0)), MaskProtocol(mask=(12, -4)), MaskProtocol(release=-1)],
)
def test_mask_summary_negative_step_is_invalid_input(protocol: MaskProtocol):
    # A negative step is outside the episode (documented: InvalidInputError).
    with pytest.raises(InvalidInputError, match="step"):
        mask_summary(np.full(40, 0.5), protocol)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_mask_summary_non_finite(bad: float):
    curve = paper_curve()
    curve[7] = bad
    with pytest.raises(NonFiniteError, match="step 7"):
        mask_summary(curve)


def test_mask_summary_wrong_rank():
    with pytest.raises(ShapeError, match=r"\(H,\)"):
        mask_summary(np.full((4, 10), 0.5))


def test_mask_summary_accepts_lists_and_float32():
    curve = paper_curve()
    assert mask_summary(curve.tolist()) == mask_summary(curve)
    assert mask_summary(curve.astype(np.float32)) == mask_summary(curve)


# ============================================================================ task_mean


def test_task_mean_weights_tasks_equally():
    m = task_mean([1.0, 1.0, 1.0, 0.0], ["a", "a", "a", "b"])
    assert isinstance(m, TaskMean)
    assert m.overall == 0.5
    assert m.per_task == {"a": (1.0, 3), "b": (0.0, 1)}
    assert np.mean([1.0, 1.0, 1.0, 0.0]) == 0.75  # the unweighted mean differs


def test_task_mean_order_of_first_appearance():
    m = task_mean([0.1, 0.2, 0.3, 0.4, 0.5], ["b", "a", "b", "c", "a"])
    assert list(m.per_task) == ["b", "a", "c"]
    assert m.per_task["b"] == (pytest.approx(0.2), 2)
    assert m.per_task["a"] == (pytest.approx(0.35), 2)
    assert m.per_task["c"] == (pytest.approx(0.4), 1)
    assert m.overall == pytest.approx((0.2 + 0.35 + 0.4) / 3)


@FAST
@given(
    values=st.lists(st.floats(-10, 10, allow_nan=False), min_size=1, max_size=30),
    data=st.data(),
)
def test_task_mean_property(values: list[float], data: st.DataObject):
    tasks = data.draw(st.lists(st.sampled_from("pqrs"), min_size=len(values), max_size=len(values)))
    m = task_mean(values, tasks)
    order = list(dict.fromkeys(tasks))
    assert list(m.per_task) == order
    for task in order:
        vs = [v for v, k in zip(values, tasks, strict=True) if k == task]
        mean, count = m.per_task[task]
        assert count == len(vs)
        assert mean == pytest.approx(sum(vs) / len(vs), rel=1e-12, abs=1e-12)
    expected = sum(m.per_task[k][0] for k in order) / len(order)
    assert m.overall == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_task_mean_accepts_numpy_and_non_str_labels():
    m = task_mean(np.array([1.0, 2.0, 3.0]), [1, 2, 1])
    assert m.per_task == {"1": (2.0, 2), "2": (2.0, 1)}
    assert m.overall == 2.0


@pytest.mark.parametrize(
    ("values", "tasks"), [([1.0, 2.0], ["a"]), ([1.0], ["a", "b"]), ([], ["a"])]
)
def test_task_mean_length_mismatch(values: list[float], tasks: list[str]):
    with pytest.raises(ShapeError, match=f"got {len(values)} values but {len(tasks)} task labels"):
        task_mean(values, tasks)


def test_task_mean_empty_is_the_documented_shape_error():
    # task_mean's docstring: "ShapeError: lengths differ or nothing is given."
    with pytest.raises(ShapeError, match="values is empty"):
        task_mean([], [])


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_task_mean_non_finite(bad: float):
    with pytest.raises(NonFiniteError, match="index 1"):
        task_mean([0.5, bad, 0.2], ["a", "b", "a"])
