//! Bindings of `lifd_core::sci`: assignment, matched cosine, SCI and its summaries.

use lifd_core::sci::cosine::{matched_cosine as core_matched_cosine, MatchedCosine};
use lifd_core::sci::index::{self, MaskProtocol};
use lifd_core::sci::kernels::Float;
use lifd_core::sci::lsap::{linear_sum_assignment as core_lsap, Workspace};
use ndarray::{ArrayViewD, Axis, Ix2, Ix4};
use numpy::{
    IntoPyArray, PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArray1, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::errors::{raise, InvalidDtypeError, InvalidInputError, ShapeError};

/// `(row_ind, col_ind)` as returned to Python.
type IndexPair<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>);

/// `(task, mean, count)` of one task.
type TaskEntry = (String, f64, usize);

/// A float array borrowed from numpy without a copy.
enum Floats<'py> {
    F32(numpy::PyReadonlyArrayDyn<'py, f32>),
    F64(numpy::PyReadonlyArrayDyn<'py, f64>),
}

fn floats<'py>(obj: &Bound<'py, PyAny>, name: &str) -> PyResult<Floats<'py>> {
    if let Ok(a) = obj.cast::<PyArrayDyn<f32>>() {
        return Ok(Floats::F32(a.readonly()));
    }
    if let Ok(a) = obj.cast::<PyArrayDyn<f64>>() {
        return Ok(Floats::F64(a.readonly()));
    }
    match obj.cast::<PyUntypedArray>() {
        Ok(a) => Err(InvalidDtypeError::new_err(format!(
            "{name} has dtype {}; pass float32 or float64",
            a.dtype().str()?
        ))),
        Err(_) => Err(PyTypeError::new_err(format!(
            "{name} must be a numpy array, got {}",
            obj.get_type().name()?
        ))),
    }
}

fn rank_error(name: &str, want: &str, shape: &[usize]) -> PyErr {
    ShapeError::new_err(format!(
        "{name} must have shape {want}, got {} dims {shape:?}",
        shape.len()
    ))
}

/// Solve a rectangular linear sum assignment problem exactly.
///
/// Args:
///     cost: (R, C) float32 or float64 cost matrix; +inf forbids a pair.
///     maximize: maximise the total instead of minimising it.
///
/// Returns:
///     (row_ind, col_ind), int64 arrays of length min(R, C), rows ascending: the layout of
///     scipy.optimize.linear_sum_assignment, with the same optimal total.
#[pyfunction]
#[pyo3(signature = (cost, maximize = false))]
fn linear_sum_assignment<'py>(
    py: Python<'py>,
    cost: &Bound<'py, PyAny>,
    maximize: bool,
) -> PyResult<IndexPair<'py>> {
    fn solve<T: Float>(v: ArrayViewD<'_, T>, maximize: bool) -> PyResult<(Vec<i64>, Vec<i64>)> {
        let shape = v.shape().to_vec();
        let v = v
            .into_dimensionality::<Ix2>()
            .map_err(|_| rank_error("cost", "(R, C)", &shape))?;
        let a = raise(core_lsap(v, maximize, &mut Workspace::new()))?;
        let to_i64 = |x: Vec<usize>| x.into_iter().map(|i| i as i64).collect();
        Ok((to_i64(a.rows), to_i64(a.cols)))
    }
    let (rows, cols) = match floats(cost, "cost")? {
        Floats::F32(a) => {
            let v = a.as_array();
            py.detach(|| solve(v, maximize))?
        }
        Floats::F64(a) => {
            let v = a.as_array();
            py.detach(|| solve(v, maximize))?
        }
    };
    Ok((rows.into_pyarray(py), cols.into_pyarray(py)))
}

fn as_batch<'a, T>(v: ArrayViewD<'a, T>, name: &str) -> PyResult<ndarray::ArrayView4<'a, T>> {
    let shape = v.shape().to_vec();
    let v = match v.ndim() {
        3 => v.insert_axis(Axis(0)),
        4 => v,
        _ => return Err(rank_error(name, "(H, M, d) or (B, H, M, d)", &shape)),
    };
    v.into_dimensionality::<Ix4>()
        .map_err(|_| rank_error(name, "(B, H, M, d)", &shape))
}

/// Hungarian-matched cosine c_t of generated and teacher scene tokens at every step.
///
/// Args:
///     generated: (H, M_gen, d) or (B, H, M_gen, d) float32/float64, any strides; read in place.
///     teacher: (H, M_teacher, d) or (B, H, M_teacher, d), same rank and dtype as generated.
///     return_permutation: also return, for every teacher token m, the generated token matched
///         to it (-1 where M_gen < M_teacher leaves it unmatched).
///
/// Returns:
///     (c, permutation or None, shortcut): c is float64 (H,) or (B, H); permutation is
///     int64 (H, M_teacher) or (B, H, M_teacher); shortcut is bool (H,) or (B, H), true where
///     the step's assignment was settled without the solver (each row's best column distinct).
#[pyfunction]
#[pyo3(signature = (generated, teacher, return_permutation = false))]
fn matched_cosine<'py>(
    py: Python<'py>,
    generated: &Bound<'py, PyAny>,
    teacher: &Bound<'py, PyAny>,
    return_permutation: bool,
) -> PyResult<Bound<'py, PyTuple>> {
    fn run<T: Float>(
        py: Python<'_>,
        g: ArrayViewD<'_, T>,
        t: ArrayViewD<'_, T>,
        perm: bool,
    ) -> PyResult<MatchedCosine> {
        if g.ndim() != t.ndim() {
            return Err(ShapeError::new_err(format!(
                "generated has {} dims {:?} but teacher has {} dims {:?}; give both as \
                 (H, M, d) or both as (B, H, M, d)",
                g.ndim(),
                g.shape(),
                t.ndim(),
                t.shape()
            )));
        }
        let g = as_batch(g, "generated")?;
        let t = as_batch(t, "teacher")?;
        py.detach(|| raise(core_matched_cosine(g, t, perm)))
    }
    let batched = generated
        .cast::<PyUntypedArray>()
        .is_ok_and(|a| a.ndim() == 4);
    let out = match (floats(generated, "generated")?, floats(teacher, "teacher")?) {
        (Floats::F32(g), Floats::F32(t)) => {
            run(py, g.as_array(), t.as_array(), return_permutation)?
        }
        (Floats::F64(g), Floats::F64(t)) => {
            run(py, g.as_array(), t.as_array(), return_permutation)?
        }
        (g, _) => {
            let (gd, td) = if matches!(g, Floats::F32(_)) {
                ("float32", "float64")
            } else {
                ("float64", "float32")
            };
            return Err(InvalidDtypeError::new_err(format!(
                "generated is {gd} but teacher is {td}; pass both with the same dtype"
            )));
        }
    };
    // A (H, M, d) input gets its leading batch axis taken off again.
    let c = unbatch(py, out.c, batched);
    let shortcut = unbatch(py, out.shortcut, batched);
    let perm = match out.permutation {
        Some(p) => unbatch(py, p, batched),
        None => py.None().into_bound(py),
    };
    PyTuple::new(py, [c, perm, shortcut])
}

/// A step index or count from Python: negative values are refused by name.
fn step_index(t: i64, what: &str) -> PyResult<usize> {
    usize::try_from(t)
        .map_err(|_| InvalidInputError::new_err(format!("{what} must be >= 0, got {t}")))
}

fn unbatch<T: numpy::Element, D: ndarray::RemoveAxis>(
    py: Python<'_>,
    a: ndarray::Array<T, D>,
    batched: bool,
) -> Bound<'_, PyAny> {
    if batched {
        a.into_pyarray(py).into_any()
    } else {
        a.index_axis_move(Axis(0), 0).into_pyarray(py).into_any()
    }
}

/// SCI = 1 - mean of c_t over the steps t >= warmup, of each episode.
///
/// Args:
///     c: float64 (H,) or (B, H) matched cosines.
///     warmup: W, the number of leading steps left out (paper: 10).
///
/// Returns:
///     float64 (B,) array of SCI values (one per episode; B = 1 for a (H,) input).
#[pyfunction]
#[pyo3(signature = (c, warmup = 10))]
fn sci_from_cosine<'py>(
    py: Python<'py>,
    c: numpy::PyReadonlyArrayDyn<'py, f64>,
    warmup: i64,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let warmup = step_index(warmup, "warmup")?;
    let v = c.as_array();
    let v = match v.ndim() {
        1 => v.insert_axis(Axis(0)),
        2 => v,
        _ => return Err(rank_error("c", "(H,) or (B, H)", v.shape())),
    };
    let v = v
        .into_dimensionality::<Ix2>()
        .map_err(|_| rank_error("c", "(B, H)", &[]))?;
    let out = v
        .outer_iter()
        .map(|row| raise(index::sci(row, warmup)))
        .collect::<PyResult<Vec<_>>>()?;
    Ok(out.into_pyarray(py))
}

/// ROI-mask summaries of one stepwise SCI curve (paper appendix B).
///
/// Args:
///     sci_t: float64 (H,) stepwise SCI, 1 - c_t.
///     pre: steps averaged into SCI_pre.
///     mask: steps averaged into the masked level.
///     release: last masked step; recovery is searched after it.
///     tolerance: recovered once SCI_t <= tolerance * SCI_pre.
///
/// Returns:
///     (sci_pre, delta_mask, recovery_step or None, t_rec or None).
#[pyfunction]
#[pyo3(signature = (sci_t, pre = vec![0, 4, 8], mask = vec![12, 16, 20, 24], release = 24, tolerance = 1.2))]
fn mask_summary(
    sci_t: PyReadonlyArray1<'_, f64>,
    pre: Vec<i64>,
    mask: Vec<i64>,
    release: i64,
    tolerance: f64,
) -> PyResult<(f64, f64, Option<usize>, Option<usize>)> {
    let steps = |v: Vec<i64>, what: &str| -> PyResult<Vec<usize>> {
        v.into_iter().map(|t| step_index(t, what)).collect()
    };
    let protocol = MaskProtocol {
        pre: steps(pre, "pre-mask step")?,
        mask: steps(mask, "mask step")?,
        release: step_index(release, "release step")?,
        tolerance,
    };
    let m = raise(index::mask_summary(sci_t.as_array(), &protocol))?;
    Ok((m.sci_pre, m.delta_mask, m.recovery_step, m.t_rec))
}

/// Average values within each task, then equally across tasks.
///
/// Args:
///     values: one float per rollout.
///     tasks: one task label per rollout.
///
/// Returns:
///     (overall, [(task, mean, count), ...]) with tasks in order of first appearance.
#[pyfunction]
fn task_mean(values: Vec<f64>, tasks: Vec<String>) -> PyResult<(f64, Vec<TaskEntry>)> {
    let t = raise(index::task_mean(&values, &tasks))?;
    Ok((t.overall, t.per_task))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(linear_sum_assignment, m)?)?;
    m.add_function(wrap_pyfunction!(matched_cosine, m)?)?;
    m.add_function(wrap_pyfunction!(sci_from_cosine, m)?)?;
    m.add_function(wrap_pyfunction!(mask_summary, m)?)?;
    m.add_function(wrap_pyfunction!(task_mean, m)?)?;
    Ok(())
}
