//! Per-step Hungarian-matched cosine between generated and teacher scene tokens.
//!
//! Each step first tries the certificate of [`super::prefix`], which settles most steps of a
//! well-matched episode from a quarter of the dimensions. Otherwise the full cosine matrix is
//! one matrix product of the unit tokens (faer's GEMM, in the input's own precision); when
//! every row's best column is distinct that choice is already optimal (each row attains its own
//! maximum), else the exact solver of [`super::lsap`] runs on it. The matched cosines are
//! recomputed in `f64` (from the raw tokens for `f32`, from the unit tokens for `f64`), so
//! `c_t` carries no more than the matching's rounding. Steps run in parallel on rayon's pool.
//!
//! Our reading where the paper is silent: with `M_gen != M_teacher` the smaller side is matched
//! into the larger and `c_t` is the mean over the `min(M_gen, M_teacher)` matched pairs.

use ndarray::{s, Array2, Array3, ArrayView2, ArrayView4, Axis};
use rayon::prelude::*;

use super::kernels::{argmax, dot_f64, Float, Tokens};
use super::lsap::{solve_row_major, Workspace};
use super::prefix::PrefixBound;
use crate::{InputError, Result};

/// Matched cosines of a batch of episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchedCosine {
    /// `(B, H)`: `c_t` of every episode and step.
    pub c: Array2<f64>,
    /// `(B, H, M_teacher)`: for each teacher token `m`, the generated token `Π_t(m)` matched to
    /// it, or `-1` where `M_gen < M_teacher` left it unmatched. Present when asked for.
    pub permutation: Option<Array3<i64>>,
    /// `(B, H)`: true where the distinct-argmax shortcut settled the step (false: the solver ran).
    pub shortcut: Array2<bool>,
}

/// Per-thread buffers, so a step allocates nothing once the thread has seen one step.
struct Scratch<T> {
    rows: Tokens<T>,
    cols: Tokens<T>,
    energy: Vec<f64>,
    sim: Array2<T>,
    cost: Vec<f64>,
    best: Vec<usize>,
    taken: Vec<bool>,
    assignment: Vec<usize>,
    lsap: Workspace,
    prefix: PrefixBound<T>,
}

impl<T: Float> Scratch<T> {
    fn new() -> Self {
        Self {
            rows: Tokens::new(),
            cols: Tokens::new(),
            energy: Vec::new(),
            sim: Array2::zeros((0, 0)),
            cost: Vec::new(),
            best: Vec::new(),
            taken: Vec::new(),
            assignment: Vec::new(),
            lsap: Workspace::new(),
            prefix: PrefixBound::new(),
        }
    }
}

/// One step: returns `c_t` and writes the assignment of the smaller side (`rows`) into
/// `scratch.assignment`; the bool is true when no solver run was needed.
fn match_step<T: Float>(
    rows: ArrayView2<'_, T>,
    cols: ArrayView2<'_, T>,
    names: (&str, &str),
    at: (usize, usize),
    sc: &mut Scratch<T>,
) -> Result<(f64, bool)> {
    sc.energy.clear();
    sc.energy.resize(rows.ncols(), 0.0);
    sc.rows.measure(rows, names.0, at, &mut sc.energy)?;
    sc.cols.measure(cols, names.1, at, &mut sc.energy)?;
    let (nr, nc) = (rows.nrows(), cols.nrows());

    // First try to certify the row-wise argmax from a quarter of the dimensions, reading the
    // raw tokens in place (no unit copies are made unless this fails).
    if sc.rows.normal_range && sc.cols.normal_range && sc.prefix.should_try() {
        let (ru, cu) = (&sc.rows, &sc.cols);
        let exact = |r: usize, c: usize| -> f64 {
            dot_f64(rows.row(r), cols.row(c)) / (ru.norms[r] * cu.norms[c])
        };
        let certified = sc.prefix.certify(
            (rows, ru),
            (cols, cu),
            &sc.energy,
            exact,
            &mut sc.assignment,
        );
        sc.prefix.record(certified.is_some());
        if let Some(total) = certified {
            return Ok((total / nr as f64, true));
        }
    }

    sc.rows.normalise(rows);
    sc.cols.normalise(cols);
    if sc.sim.dim() != (nr, nc) {
        sc.sim = Array2::zeros((nr, nc));
    }
    // (nr, d) · (d, nc) -> (nr, nc) cosine matrix.
    T::gemm_nt(sc.rows.unit.view(), sc.cols.unit.view(), &mut sc.sim);
    sc.best.clear();
    sc.best.extend(
        sc.sim
            .outer_iter()
            .map(|row| argmax(row.as_slice().unwrap_or(&[]))),
    );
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
    let (ru, cu) = (&sc.rows, &sc.cols);
    let exact = |r: usize, c: usize| -> f64 {
        if T::EXACT_FROM_RAW {
            dot_f64(rows.row(r), cols.row(c)) / (ru.norms[r] * cu.norms[c])
        } else {
            dot_f64(ru.unit.row(r), cu.unit.row(c))
        }
    };
    let total: f64 = sc
        .assignment
        .iter()
        .enumerate()
        .map(|(r, &c)| exact(r, c))
        .sum();
    Ok((total / nr as f64, distinct))
}

/// Matched cosine `c_t` for every step of a batch of episodes.
///
/// Args: `generated` `(B, H, M_gen, d)` and `teacher` `(B, H, M_teacher, d)`, any strides.
/// `permutation`: also return `Π_t` (see [`MatchedCosine::permutation`]).
///
/// # Errors
/// [`InputError::Shape`] when `B`, `H` or `d` differ, [`InputError::Empty`] for a zero-length axis,
/// [`InputError::NonFinite`] / [`InputError::ZeroNorm`] naming the first offending token (in
/// episode, step, token order).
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
            return Err(InputError::Empty {
                name: name.into(),
                shape: shape.to_vec(),
            }
            .into());
        }
    }
    if (b, h, d) != (tb, th, td) {
        return Err(InputError::Shape(format!(
            "generated (B, H, M, d) = {:?} and teacher {:?} must agree on episodes B, steps H \
             and token width d",
            generated.shape(),
            teacher.shape()
        ))
        .into());
    }
    // Rows are the smaller token set, so the solver always sees a wide matrix.
    let teacher_rows = mt <= mg;
    let names = if teacher_rows {
        ("teacher", "generated")
    } else {
        ("generated", "teacher")
    };
    let results: Vec<Result<(f64, bool, Vec<usize>)>> = crate::pool::install(|| {
        (0..b * h)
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
            .collect()
    });

    let mut c = Array2::zeros((b, h));
    let mut perm = permutation.then(|| Array3::from_elem((b, h, mt), -1_i64));
    let mut shortcut_at = Array2::from_elem((b, h), false);
    for (k, result) in results.into_iter().enumerate() {
        let (value, shortcut, assignment) = result?;
        let (e, t) = (k / h, k % h);
        c[[e, t]] = value;
        shortcut_at[[e, t]] = shortcut;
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
        shortcut: shortcut_at,
    })
}

#[cfg(test)]
mod tests {
    use ndarray::{Array, Array4};

    use super::*;
    use crate::Error;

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
            Error::Input(InputError::NonFinite {
                name: "teacher".into(),
                location: "episode 0, step 1, token 2".into()
            })
        );
        s[[0, 1, 2, 0]] = 0.0;
        s.slice_mut(s![0, 0, 1, ..]).fill(0.0);
        let err = matched_cosine(g.view(), s.view(), false).unwrap_err();
        assert!(
            matches!(err, Error::Input(InputError::ZeroNorm { .. })),
            "{err}"
        );
    }

    #[test]
    fn mismatched_and_empty_shapes_are_rejected() {
        let g = random((1, 2, 3, 4), 8);
        let s = random((1, 2, 3, 5), 9);
        assert!(matches!(
            matched_cosine(g.view(), s.view(), false),
            Err(Error::Input(InputError::Shape(_)))
        ));
        let e = Array4::<f64>::zeros((1, 0, 3, 4));
        assert!(matches!(
            matched_cosine(e.view(), e.view(), false),
            Err(Error::Input(InputError::Empty { .. }))
        ));
    }
}
