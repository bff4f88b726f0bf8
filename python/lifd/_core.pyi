# Hand-written stub of the native module (rust/lifd-py); CI checks it with mypy.stubtest.
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "__version__",
    "linear_sum_assignment",
    "mask_summary",
    "matched_cosine",
    "sci_from_cosine",
    "task_mean",
]

__version__: str

def linear_sum_assignment(
    cost: NDArray[np.float32] | NDArray[np.float64], maximize: bool = False
) -> tuple[NDArray[np.int64], NDArray[np.int64]]: ...
def matched_cosine(
    generated: NDArray[np.float32] | NDArray[np.float64],
    teacher: NDArray[np.float32] | NDArray[np.float64],
    return_permutation: bool = False,
) -> tuple[NDArray[np.float64], NDArray[np.int64] | None, NDArray[np.bool_]]: ...
def sci_from_cosine(c: NDArray[np.float64], warmup: int = 10) -> NDArray[np.float64]: ...
def mask_summary(
    sci_t: NDArray[np.float64],
    pre: list[int] = ...,
    mask: list[int] = ...,
    release: int = 24,
    tolerance: float = 1.2,
) -> tuple[float, float, int | None, int | None]: ...
def task_mean(
    values: list[float], tasks: list[str]
) -> tuple[float, list[tuple[str, float, int]]]: ...
