"""Tests of lifd.errors: the hierarchy, and that the native core raises exactly these classes."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

import lifd
import lifd.errors
from lifd import _core, sci
from lifd.errors import (
    CameraError,
    CheckpointError,
    ConfigError,
    CorruptDataError,
    GenerationError,
    GLUnavailableError,
    GripperError,
    InfeasibleAssignmentError,
    InvalidDtypeError,
    InvalidInputError,
    LifdError,
    MetaWorldUnavailableError,
    NonFiniteError,
    RobotConnectionError,
    RobotError,
    RobotFaultError,
    RtdeWireError,
    SchemaMismatchError,
    ShapeError,
    StoreError,
    StoreIOError,
    StoreStateError,
    UnknownFieldError,
    ZeroNormError,
)

ALL = (
    CameraError,
    CheckpointError,
    ConfigError,
    CorruptDataError,
    GenerationError,
    GLUnavailableError,
    GripperError,
    InfeasibleAssignmentError,
    InvalidDtypeError,
    InvalidInputError,
    MetaWorldUnavailableError,
    NonFiniteError,
    RobotConnectionError,
    RobotError,
    RobotFaultError,
    RtdeWireError,
    SchemaMismatchError,
    ShapeError,
    StoreError,
    StoreIOError,
    StoreStateError,
    UnknownFieldError,
    ZeroNormError,
)

# ============================================================================ hierarchy


def test_all_lists_every_class():
    public = {
        name
        for name, obj in vars(lifd.errors).items()
        if inspect.isclass(obj) and issubclass(obj, BaseException)
    }
    assert set(lifd.errors.__all__) == public
    assert public == {cls.__name__ for cls in ALL} | {"LifdError"}


def test_lifd_error_is_a_plain_exception():
    assert issubclass(LifdError, Exception)
    assert not issubclass(LifdError, ValueError)
    assert not issubclass(LifdError, TypeError)


@pytest.mark.parametrize("cls", ALL)
def test_every_class_is_a_lifd_error(cls: type[Exception]):
    assert issubclass(cls, LifdError)
    assert cls.__module__ == "lifd.errors"


@pytest.mark.parametrize(
    "cls", [InvalidInputError, ShapeError, NonFiniteError, ZeroNormError, ConfigError]
)
def test_value_errors(cls: type[Exception]):
    assert issubclass(cls, ValueError)
    assert issubclass(cls, InvalidInputError)
    assert not issubclass(cls, TypeError)


def test_dtype_error_is_a_type_error():
    assert issubclass(InvalidDtypeError, TypeError)
    assert not issubclass(InvalidDtypeError, ValueError)
    assert not issubclass(InvalidDtypeError, InvalidInputError)


@pytest.mark.parametrize(
    ("cls", "bases"),
    [
        (RtdeWireError, (InvalidInputError,)),
        (MetaWorldUnavailableError, (ConfigError,)),
        (GenerationError, (LifdError, RuntimeError)),
        (GLUnavailableError, (LifdError, RuntimeError)),
        (RobotError, (LifdError,)),
        (RobotConnectionError, (RobotError, ConnectionError)),
        (RobotFaultError, (RobotError, RuntimeError)),
        (CameraError, (LifdError, ConnectionError)),
        (GripperError, (LifdError, ConnectionError)),
    ],
)
def test_the_classes_moved_here_keep_their_bases(cls: type[Exception], bases: tuple[type, ...]):
    assert cls.__bases__ == bases


def test_infeasible_is_a_value_error_but_not_invalid_input():
    assert issubclass(InfeasibleAssignmentError, ValueError)
    assert not issubclass(InfeasibleAssignmentError, InvalidInputError)
    assert not issubclass(InfeasibleAssignmentError, TypeError)


@pytest.mark.parametrize(
    ("cls", "bases"),
    [
        (LifdError, (Exception,)),
        (InvalidInputError, (LifdError, ValueError)),
        (ShapeError, (InvalidInputError,)),
        (NonFiniteError, (InvalidInputError,)),
        (ZeroNormError, (InvalidInputError,)),
        (ConfigError, (InvalidInputError,)),
        (InvalidDtypeError, (LifdError, TypeError)),
        (InfeasibleAssignmentError, (LifdError, ValueError)),
        (CheckpointError, (LifdError, ValueError)),
        (UnknownFieldError, (InvalidInputError, KeyError)),
        (StoreError, (LifdError,)),
        (StoreIOError, (StoreError, OSError)),
        (CorruptDataError, (StoreError,)),
        (StoreStateError, (StoreError,)),
        (SchemaMismatchError, (StoreError, ValueError)),
    ],
)
def test_direct_bases(cls: type[Exception], bases: tuple[type, ...]):
    assert cls.__bases__ == bases


def test_package_reexports_the_base_class():
    assert lifd.LifdError is lifd.errors.LifdError
    assert "LifdError" in lifd.__all__


@pytest.mark.parametrize("cls", [LifdError, *ALL])
def test_classes_can_be_raised_and_caught_as_builtins(cls: type[Exception]):
    with pytest.raises(LifdError, match="boom"):
        raise cls("boom")
    builtin = {
        InvalidDtypeError: TypeError,
        StoreIOError: OSError,
        StoreError: None,
        StoreStateError: None,
        CorruptDataError: None,
        GenerationError: RuntimeError,
        GLUnavailableError: RuntimeError,
        RobotError: None,
        RobotConnectionError: ConnectionError,
        RobotFaultError: RuntimeError,
        CameraError: ConnectionError,
        GripperError: ConnectionError,
    }.get(cls, ValueError)
    if cls is not LifdError and builtin is not None:
        with pytest.raises(builtin):
            raise cls("boom")


# ============================================================================ native core


def _ep(h: int = 12, m: int = 3, d: int = 4, dtype: type = np.float64) -> np.ndarray:
    return np.random.default_rng(0).standard_normal((h, m, d)).astype(dtype)


def _with(a: np.ndarray, index: tuple[int, ...], value: float) -> np.ndarray:
    a = a.copy()
    a[index] = value
    return a


NATIVE_CASES: list[tuple[str, Callable[[], Any], type[Exception], str]] = [
    (
        "matched_cosine mismatched d",
        lambda: _core.matched_cosine(_ep(d=4), _ep(d=5)),
        ShapeError,
        "token width d",
    ),
    (
        "matched_cosine mismatched rank",
        lambda: _core.matched_cosine(_ep(), _ep()[None]),
        ShapeError,
        "dims",
    ),
    (
        "matched_cosine empty",
        lambda: _core.matched_cosine(np.ones((12, 0, 4)), np.ones((12, 3, 4))),
        ShapeError,
        "empty",
    ),
    (
        "matched_cosine NaN",
        lambda: _core.matched_cosine(_with(_ep(), (2, 1, 0), np.nan), _ep()),
        NonFiniteError,
        "episode 0, step 2, token 1",
    ),
    (
        "matched_cosine zero norm",
        lambda: _core.matched_cosine(_ep(), _with(_ep(), (4, 0), 0.0)),
        ZeroNormError,
        "zero-norm",
    ),
    (
        "matched_cosine int dtype",
        lambda: _core.matched_cosine(np.ones((12, 3, 4), np.int64), _ep()),
        InvalidDtypeError,
        "int64",
    ),
    (
        "matched_cosine dtype mismatch",
        lambda: _core.matched_cosine(_ep(dtype=np.float32), _ep()),
        InvalidDtypeError,
        "same dtype",
    ),
    (
        "sci_from_cosine H <= W",
        lambda: _core.sci_from_cosine(np.ones(5), 10),
        InvalidInputError,
        "H > W",
    ),
    (
        "sci_from_cosine NaN",
        lambda: _core.sci_from_cosine(np.array([1.0, np.nan]), 0),
        NonFiniteError,
        "step 1",
    ),
    (
        "mask_summary step outside",
        lambda: _core.mask_summary(np.ones(3)),
        InvalidInputError,
        "outside",
    ),
    (
        "linear_sum_assignment infeasible",
        lambda: _core.linear_sum_assignment(np.array([[np.inf, np.inf], [1.0, 2.0]])),
        InfeasibleAssignmentError,
        "infeasible",
    ),
    (
        "linear_sum_assignment NaN",
        lambda: _core.linear_sum_assignment(np.array([[np.nan]])),
        NonFiniteError,
        "row 0, column 0",
    ),
    (
        "linear_sum_assignment rank",
        lambda: _core.linear_sum_assignment(np.ones((2, 2, 2))),
        ShapeError,
        r"\(R, C\)",
    ),
    (
        "linear_sum_assignment dtype",
        lambda: _core.linear_sum_assignment(np.ones((2, 2), np.int32)),
        InvalidDtypeError,
        "int32",
    ),
    (
        "task_mean length mismatch",
        lambda: _core.task_mean([1.0], []),
        ShapeError,
        "1 values but 0",
    ),
    (
        "task_mean NaN",
        lambda: _core.task_mean([float("nan")], ["a"]),
        NonFiniteError,
        "index 0",
    ),
]


@pytest.mark.parametrize(
    ("call", "cls", "match"),
    [case[1:] for case in NATIVE_CASES],
    ids=[case[0] for case in NATIVE_CASES],
)
def test_native_core_raises_the_python_classes(
    call: Callable[[], Any], cls: type[Exception], match: str
):
    with pytest.raises(cls, match=match) as info:
        call()
    assert type(info.value) is cls
    assert isinstance(info.value, LifdError)


def test_native_shape_error_is_caught_by_class():
    caught = None
    try:
        _core.matched_cosine(_ep(d=4), _ep(d=6))
    except lifd.errors.ShapeError as e:
        caught = e
    assert caught is not None
    assert type(caught) is lifd.errors.ShapeError
    with pytest.raises(ValueError, match="token width d") as info:  # the built-in base works
        _core.matched_cosine(_ep(d=4), _ep(d=6))
    assert isinstance(info.value, lifd.errors.InvalidInputError)


# ============================================================================ no panics


def _safely(call: Callable[[], Any]) -> Any:
    """Runs call; returns its result or the LifdError/TypeError it raised. Anything else fails
    the test; in particular a Rust panic surfacing as pyo3_runtime.PanicException."""
    try:
        return call()
    except (LifdError, TypeError) as e:
        raised: BaseException = e
    except BaseException as e:  # PanicException derives from BaseException
        pytest.fail(f"{type(e).__module__}.{type(e).__name__} escaped: {e}")
    assert type(raised).__name__ != "PanicException"
    return raised


def _huge(dtype: type, value: float) -> np.ndarray:
    a = np.full((11, 3, 4), value, dtype=dtype)
    a[:, 1, 0] *= -1
    a[:, 2, 1] *= -1
    return a


ODD_INPUTS: dict[str, Any] = {
    "zero_d_array": np.array(1.0),
    "numpy_scalar": np.float64(1.0),
    "object_array": np.empty((11, 3, 4), dtype=object),
    "none": None,
    "string": "tokens",
    "nested_list": [[[1.0, 2.0]]],
    "five_d": np.ones((1, 11, 3, 4, 1)),
    "huge_f64": _huge(np.float64, 1e300),
    "max_f64": _huge(np.float64, np.finfo(np.float64).max),
    "subnormal_f64": _huge(np.float64, 5e-324),
    "tiny_f64": _huge(np.float64, 1e-310),
    "max_f32": _huge(np.float32, np.finfo(np.float32).max),
    "subnormal_f32": _huge(np.float32, 1e-45),
    "float16": np.ones((11, 3, 4), dtype=np.float16),
    "complex": np.ones((11, 3, 4), dtype=np.complex128),
    "single_token": np.ones((11, 1, 1)),
}


def _check_cosine_result(out: Any, what: str) -> None:
    if isinstance(out, BaseException):
        return
    c = out[0] if isinstance(out, tuple) else out.c
    assert np.all(np.isfinite(c)), f"{what}: finite input gave non-finite c_t {c}"
    assert np.all(np.abs(c) <= 1.0 + 1e-12), f"{what}: |c_t| > 1: {c}"


@pytest.mark.parametrize("name", ODD_INPUTS)
def test_matched_cosine_never_panics(name: str):
    x = ODD_INPUTS[name]
    _check_cosine_result(_safely(lambda: _core.matched_cosine(x, x, True)), name)
    _check_cosine_result(_safely(lambda: sci.scene_contradiction(x, x)), name)
    if isinstance(x, np.ndarray) and x.ndim == 3 and x.dtype in (np.float32, np.float64):
        other = np.random.default_rng(0).standard_normal(x.shape).astype(x.dtype)
        _check_cosine_result(_safely(lambda: _core.matched_cosine(x, other, True)), name)
        _check_cosine_result(_safely(lambda: sci.scene_contradiction(other, x, warmup=0)), name)


LSA_INPUTS: dict[str, Any] = {
    "zero_d": np.array(1.0),
    "object": np.empty((2, 2), dtype=object),
    "none": None,
    "huge": np.array([[1e308, -1e308, 0.0], [-1e308, 1e308, 1e308], [0.0, 0.0, -1e308]]),
    "max": np.full((3, 4), np.finfo(np.float64).max),
    "max_mixed": np.array([[np.finfo(np.float64).max, -np.finfo(np.float64).max], [0.0, 1.0]]),
    "subnormal": np.full((3, 3), 5e-324),
    "all_forbidden": np.full((3, 3), np.inf),
    "neg_inf": np.full((2, 2), -np.inf),
    "empty_rows": np.ones((0, 5)),
    "one_by_many": np.arange(50.0)[None],
    "f32_max": np.full((3, 3), np.finfo(np.float32).max, dtype=np.float32),
}


@pytest.mark.parametrize("name", LSA_INPUTS)
@pytest.mark.parametrize("maximize", [False, True])
def test_linear_sum_assignment_never_panics(name: str, maximize: bool):
    x = LSA_INPUTS[name]
    for fn in (_core.linear_sum_assignment, sci.linear_sum_assignment):
        out = _safely(lambda fn=fn: fn(x, maximize))
        if not isinstance(out, BaseException):
            rows, cols = out
            assert rows.shape == cols.shape
            assert len(set(cols.tolist())) == len(cols)


@pytest.mark.parametrize(
    "call",
    [
        lambda: _core.sci_from_cosine(np.array(1.0), 0),
        lambda: _core.sci_from_cosine(np.ones((2, 2, 2)), 0),
        lambda: _core.sci_from_cosine(np.ones(3, dtype=np.float32), 0),
        lambda: _core.sci_from_cosine(np.full(3, 1e308), 0),
        lambda: _core.mask_summary(np.ones(40), [], [], 0, 1.0),
        lambda: _core.mask_summary(np.ones(40), [0], [1], 39, 1e308),
        lambda: _core.mask_summary(np.ones(40), [10**6], [1], 2, 1.0),
        lambda: _core.mask_summary(np.ones(0)),
        lambda: _core.task_mean([1e308, 1e308], ["a", "a"]),
        lambda: _core.task_mean([], []),
        lambda: _core.task_mean([1.0], [""]),
        lambda: sci.mask_summary(None),
        lambda: sci.task_mean(None, None),
    ],
)
def test_summaries_never_panic(call: Callable[[], Any]):
    _safely(call)


def test_every_exception_class_lives_in_lifd_errors():
    """One hierarchy: an exception class defined anywhere else in the package is a defect."""
    import importlib
    import inspect
    import pkgutil

    import lifd
    import lifd.errors

    elsewhere = []
    for info in pkgutil.walk_packages(lifd.__path__, "lifd."):
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            if (
                inspect.isclass(obj)
                and issubclass(obj, BaseException)
                and obj.__module__ == info.name
                and info.name != "lifd.errors"
            ):
                elsewhere.append(f"{info.name}.{name}")
    assert elsewhere == []
    exported = {getattr(lifd.errors, n) for n in lifd.errors.__all__}
    defined = {
        obj
        for obj in vars(lifd.errors).values()
        if inspect.isclass(obj) and issubclass(obj, Exception) and obj.__module__ == "lifd.errors"
    }
    assert defined == exported
