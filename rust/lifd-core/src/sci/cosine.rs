//! Per-step Hungarian-matched cosine between generated and teacher scene tokens.
//!
//! For each step the cosine matrix of the two token sets is one matrix product of the
//! row-normalised tokens (a blocked GEMM from `ndarray`/`matrixmultiply`, in the input's own
//! precision). When every row's best column is distinct that choice is already optimal (each
//! row attains its own maximum); otherwise the exact solver of [`super::lsap`] runs on it. The
//! matched cosines are then recomputed from the raw tokens in `f64`, so `c_t` carries no more
//! than the matching's rounding. Steps run in parallel on rayon's pool.
//!
//! Our reading where the paper is silent: with `M_gen != M_teacher` the smaller side is matched
//! into the larger and `c_t` is the mean over the `min(M_gen, M_teacher)` matched pairs.

use ndarray::linalg::general_mat_mul;
use ndarray::{s, Array2, Array3, ArrayView2, ArrayView4, Axis, LinalgScalar};
use rayon::prelude::*;

use super::lsap::{solve_row_major, Workspace};
use crate::{Error, Result};

/// The float types the SCI accepts: `f32` and `f64`.
pub trait Float: LinalgScalar + Send + Sync + Into<f64> + PartialOrd {
    /// Rounds an `f64` to this type.
    fn from_f64(x: f64) -> Self;
}

impl Float for f32 {
    fn from_f64(x: f64) -> Self {
        x as f32
    }
}

impl Float for f64 {
    fn from_f64(x: f64) -> Self {
        x
    }
}

/// Matched cosines of a batch of episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchedCosine {
    /// `(B, H)`: `c_t` of every episode and step.
    pub c: Array2<f64>,
    /// `(B, H, M_teacher)`: for each teacher token `m`, the generated token `Π_t(m)` matched to
    /// it, or `-1` where `M_gen < M_teacher` left it unmatched. Present when asked for.
    pub permutation: Option<Array3<i64>>,
    /// How many steps were settled by the distinct-argmax shortcut (the rest ran the solver).
    pub shortcut_steps: usize,
}

/// Per-thread buffers, so a step allocates nothing once the thread has seen one step.
struct Scratch<T> {
    rows: Array2<T>,
    cols: Array2<T>,
    sim: Array2<T>,
    cost: Vec<f64>,
    best: Vec<usize>,
    taken: Vec<bool>,
    assignment: Vec<usize>,
    rows_norm: Vec<f64>,
    cols_norm: Vec<f64>,
    lsap: Workspace,
}

impl<T: Float> Scratch<T> {
    fn new() -> Self {
        Self {
            rows: Array2::zeros((0, 0)),
            cols: Array2::zeros((0, 0)),
            sim: Array2::zeros((0, 0)),
            cost: Vec::new(),
            best: Vec::new(),
            taken: Vec::new(),
            assignment: Vec::new(),
            rows_norm: Vec::new(),
            cols_norm: Vec::new(),
            lsap: Workspace::new(),
        }
    }
}

/// Euclidean norm in `f64`, scaled so that large finite entries cannot overflow; `None` when an
/// entry is NaN or infinite.
fn norm<T: Float>(x: ndarray::ArrayView1<'_, T>) -> Option<f64> {
    let mut peak = 0.0_f64;
    for &e in x {
        let e: f64 = e.into();
        if !e.is_finite() {
            return None;
        }
        peak = peak.max(e.abs());
    }
    if peak == 0.0 {
        return Some(0.0);
    }
    let sum: f64 = x
        .iter()
        .map(|&e| {
            let e = Into::<f64>::into(e) / peak;
            e * e
        })
        .sum();
    Some(peak * sum.sqrt())
}

/// Checks every token of one step, writes their norms into `norms` and the unit tokens into `out`.
fn normalise<T: Float>(
    tokens: ArrayView2<'_, T>,
    name: &str,
    episode: usize,
    step: usize,
    norms: &mut Vec<f64>,
    out: &mut Array2<T>,
) -> Result<()> {
    let location = |m: usize| format!("episode {episode}, step {step}, token {m}");
    if out.dim() != tokens.dim() {
        *out = Array2::zeros(tokens.dim());
    }
    norms.clear();
    for (m, (row, mut dst)) in tokens.outer_iter().zip(out.outer_iter_mut()).enumerate() {
        let n = norm(row).ok_or_else(|| Error::NonFinite {
            name: name.to_owned(),
            location: location(m),
        })?;
        if n == 0.0 {
            return Err(Error::ZeroNorm {
                name: name.to_owned(),
                location: location(m),
            });
        }
        let inv = 1.0 / n;
        for (d, &e) in dst.iter_mut().zip(row) {
            *d = T::from_f64(Into::<f64>::into(e) * inv);
        }
        norms.push(n);
    }
    Ok(())
}

fn dot_f64<T: Float>(a: ndarray::ArrayView1<'_, T>, b: ndarray::ArrayView1<'_, T>) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| Into::<f64>::into(x) * Into::<f64>::into(y))
        .sum()
}

/// One step: returns `c_t` and writes the assignment of the smaller side (`rows`) into
/// `scratch.assignment`; the bool is true when the shortcut settled it.
fn match_step<T: Float>(
    rows: ArrayView2<'_, T>,
    cols: ArrayView2<'_, T>,
    names: (&str, &str),
    (episode, step): (usize, usize),
    sc: &mut Scratch<T>,
) -> Result<(f64, bool)> {
    normalise(
        rows,
        names.0,
        episode,
        step,
        &mut sc.rows_norm,
        &mut sc.rows,
    )?;
    normalise(
        cols,
        names.1,
        episode,
        step,
        &mut sc.cols_norm,
        &mut sc.cols,
    )?;
    let (nr, nc) = (rows.nrows(), cols.nrows());
    if sc.sim.dim() != (nr, nc) {
        sc.sim = Array2::zeros((nr, nc));
    }
    // (nr, d) · (d, nc) -> (nr, nc) cosine matrix.
    general_mat_mul(T::one(), &sc.rows, &sc.cols.t(), T::zero(), &mut sc.sim);

    sc.best.clear();
    for row in sc.sim.outer_iter() {
        let mut at = 0;
        for (j, &x) in row.iter().enumerate() {
            if x > row[at] {
                at = j;
            }
        }
        sc.best.push(at);
    }
    sc.taken.clear();
    sc.taken.resize(nc, false);
    let distinct = sc
        .best
        .iter()
        .all(|&j| !std::mem::replace(&mut sc.taken[j], true));
    if distinct {
        // Each row takes its own maximum and no two collide: no assignment can do better.
        sc.assignment.clear();
        sc.assignment.extend_from_slice(&sc.best);
    } else {
        sc.cost.clear();
        sc.cost
            .extend(sc.sim.iter().map(|&x| -Into::<f64>::into(x)));
        solve_row_major(&sc.cost, nr, nc, &mut sc.lsap, &mut sc.assignment)?;
    }
    let total: f64 = sc
        .assignment
        .iter()
        .enumerate()
        .map(|(r, &c)| dot_f64(rows.row(r), cols.row(c)) / (sc.rows_norm[r] * sc.cols_norm[c]))
        .sum();
    Ok((total / nr as f64, distinct))
}

/// Matched cosine `c_t` for every step of a batch of episodes.
///
/// Args: `generated` `(B, H, M_gen, d)` and `teacher` `(B, H, M_teacher, d)`, any strides.
/// `permutation`: also return `Π_t` (see [`MatchedCosine::permutation`]).
///
/// # Errors
/// [`Error::Shape`] when `B`, `H` or `d` differ, [`Error::Empty`] for a zero-length axis,
/// [`Error::NonFinite`] / [`Error::ZeroNorm`] naming the first offending token (in episode,
/// step, token order).
pub fn matched_cosine<T: Float>(
    generated: ArrayView4<'_, T>,
    teacher: ArrayView4<'_, T>,
    permutation: bool,
) -> Result<MatchedCosine> {
    let (b, h, mg, d) = generated.dim();
    let (tb, th, mt, td) = teacher.dim();
    for (name, shape) in [
        ("generated", generated.shape()),
        ("teacher", teacher.shape()),
    ] {
        if shape.contains(&0) {
            return Err(Error::Empty {
                name: name.into(),
                shape: shape.to_vec(),
            });
        }
    }
    if (b, h, d) != (tb, th, td) {
        return Err(Error::Shape(format!(
            "generated (B, H, M, d) = {:?} and teacher {:?} must agree on episodes B, steps H \
             and token width d",
            generated.shape(),
            teacher.shape()
        )));
    }
    // Rows are the smaller token set, so the solver always sees a wide matrix.
    let teacher_rows = mt <= mg;
    let names = if teacher_rows {
        ("teacher", "generated")
    } else {
        ("generated", "teacher")
    };
    let results: Vec<Result<(f64, bool, Vec<usize>)>> = (0..b * h)
        .into_par_iter()
        .map_init(Scratch::<T>::new, |sc, k| {
            let (e, t) = (k / h, k % h);
            let g = generated.slice(s![e, t, .., ..]);
            let s_ = teacher.slice(s![e, t, .., ..]);
            let (rows, cols) = if teacher_rows { (s_, g) } else { (g, s_) };
            let (c, shortcut) = match_step(rows, cols, names, (e, t), sc)?;
            let assignment = if permutation {
                sc.assignment.clone()
            } else {
                Vec::new()
            };
            Ok((c, shortcut, assignment))
        })
        .collect();

    let mut c = Array2::zeros((b, h));
    let mut perm = permutation.then(|| Array3::from_elem((b, h, mt), -1_i64));
    let mut shortcut_steps = 0;
    for (k, result) in results.into_iter().enumerate() {
        let (value, shortcut, assignment) = result?;
        let (e, t) = (k / h, k % h);
        c[[e, t]] = value;
        shortcut_steps += usize::from(shortcut);
        if let Some(p) = perm.as_mut() {
            let mut lane = p.index_axis_mut(Axis(0), e);
            let mut lane = lane.index_axis_mut(Axis(0), t);
            for (r, &col) in assignment.iter().enumerate() {
                if teacher_rows {
                    lane[r] = col as i64;
                } else {
                    lane[col] = r as i64;
                }
            }
        }
    }
    Ok(MatchedCosine {
        c,
        permutation: perm,
        shortcut_steps,
    })
}

#[cfg(test)]
mod tests {
    use ndarray::{Array, Array4};

    use super::*;

    fn lcg(seed: u64) -> impl FnMut() -> f64 {
        let mut s = seed;
        move || {
            s = s
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (s >> 11) as f64 / (1_u64 << 53) as f64 - 0.5
        }
    }

    fn random(shape: (usize, usize, usize, usize), seed: u64) -> Array4<f64> {
        let mut next = lcg(seed);
        Array::from_shape_fn(shape, |_| next())
    }

    #[test]
    fn a_permuted_copy_matches_perfectly_and_recovers_the_permutation() {
        let g = random((2, 3, 5, 8), 1);
        let order = [3_i64, 0, 4, 1, 2];
        let mut s = g.clone();
        for (m, &src) in order.iter().enumerate() {
            s.slice_mut(s![.., .., m, ..])
                .assign(&g.slice(s![.., .., src as usize, ..]));
        }
        let out = matched_cosine(g.view(), s.view(), true).unwrap();
        for &c in &out.c {
            assert!((c - 1.0).abs() < 1e-12);
        }
        let p = out.permutation.unwrap();
        for (m, &src) in order.iter().enumerate() {
            assert_eq!(p[[1, 2, m]], src);
        }
    }

    #[test]
    fn scale_does_not_change_the_cosine() {
        let g = random((1, 2, 4, 6), 2);
        let s = random((1, 2, 4, 6), 3);
        let a = matched_cosine(g.view(), s.view(), false).unwrap();
        let big = g.mapv(|x| x * 1e150);
        let b = matched_cosine(big.view(), s.view(), false).unwrap();
        for (x, y) in a.c.iter().zip(&b.c) {
            assert!((x - y).abs() < 1e-12);
        }
    }

    #[test]
    fn rectangular_sides_leave_teacher_tokens_unmatched() {
        let g = random((1, 1, 3, 4), 4);
        let s = random((1, 1, 5, 4), 5);
        let out = matched_cosine(g.view(), s.view(), true).unwrap();
        let p = out.permutation.unwrap();
        assert_eq!(p.iter().filter(|&&x| x == -1).count(), 2);
        let mut matched: Vec<i64> = p.iter().copied().filter(|&x| x >= 0).collect();
        matched.sort_unstable();
        assert_eq!(matched, vec![0, 1, 2]);
    }

    #[test]
    fn bad_tokens_are_named_by_position() {
        let g = random((1, 2, 3, 4), 6);
        let mut s = random((1, 2, 3, 4), 7);
        s[[0, 1, 2, 0]] = f64::NAN;
        let err = matched_cosine(g.view(), s.view(), false).unwrap_err();
        assert_eq!(
            err,
            Error::NonFinite {
                name: "teacher".into(),
                location: "episode 0, step 1, token 2".into()
            }
        );
        s[[0, 1, 2, 0]] = 0.0;
        s.slice_mut(s![0, 0, 1, ..]).fill(0.0);
        let err = matched_cosine(g.view(), s.view(), false).unwrap_err();
        assert!(matches!(err, Error::ZeroNorm { .. }), "{err}");
    }

    #[test]
    fn mismatched_and_empty_shapes_are_rejected() {
        let g = random((1, 2, 3, 4), 8);
        let s = random((1, 2, 3, 5), 9);
        assert!(matches!(
            matched_cosine(g.view(), s.view(), false),
            Err(Error::Shape(_))
        ));
        let e = Array4::<f64>::zeros((1, 0, 3, 4));
        assert!(matches!(
            matched_cosine(e.view(), e.view(), false),
            Err(Error::Empty { .. })
        ));
    }
}
