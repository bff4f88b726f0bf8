//! Exact rectangular linear sum assignment by shortest augmenting paths.
//!
//! The solver is the Jonker–Volgenant family's shortest-augmenting-path method in the form Crouse
//! describes for rectangular problems ("On implementing 2D rectangular assignment algorithms",
//! IEEE TAES 2016): one Dijkstra search over reduced costs per row, dual variables kept so that
//! reduced costs stay non-negative, all arithmetic in `f64`. It returns the same optimum as
//! `scipy.optimize.linear_sum_assignment` (ties may pick a different assignment of equal cost).
//!
//! Rows are the smaller side: a tall matrix is solved transposed and the answer mapped back.

use ndarray::ArrayView2;

use crate::{InputError, Result};

const NONE: usize = usize::MAX;

/// Reusable buffers of the solver, so that solving one matrix per time step allocates nothing
/// after the first step of a given size.
#[derive(Debug, Default, Clone)]
pub struct Workspace {
    /// Row-major `(rows, cols)` costs, `rows <= cols`.
    cost: Vec<f64>,
    u: Vec<f64>,
    v: Vec<f64>,
    shortest: Vec<f64>,
    path: Vec<usize>,
    col_for_row: Vec<usize>,
    row_for_col: Vec<usize>,
    key: Vec<f64>,
    settled: Vec<f64>,
    visited_rows: Vec<usize>,
    visited_cols: Vec<usize>,
}

impl Workspace {
    /// A workspace with no buffers yet; they grow to the largest problem solved with it.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Loads an `(rows, cols)` problem with `rows <= cols` whose entry `(r, c)` is
    /// `entry(r, c)`, checking every entry. `maximize` negates the costs.
    fn load(
        &mut self,
        rows: usize,
        cols: usize,
        maximize: bool,
        mut entry: impl FnMut(usize, usize) -> f64,
        describe: impl Fn(usize, usize) -> String,
    ) -> Result<()> {
        debug_assert!(rows <= cols);
        self.cost.clear();
        self.cost.reserve(rows * cols);
        for r in 0..rows {
            for c in 0..cols {
                let x = entry(r, c);
                let x = if maximize { -x } else { x };
                // +inf forbids a pair; NaN and -inf have no meaning as a cost.
                if x.is_nan() || x == f64::NEG_INFINITY {
                    return Err(InputError::NonFinite {
                        name: "cost matrix".into(),
                        location: describe(r, c),
                    }
                    .into());
                }
                self.cost.push(x);
            }
        }
        Ok(())
    }

    /// Solves the loaded `(rows, cols)` problem; afterwards `col_for_row[r]` is row `r`'s column.
    fn solve_loaded(&mut self, rows: usize, cols: usize) -> Result<()> {
        self.u.clear();
        self.u.resize(rows, 0.0);
        self.v.clear();
        self.v.resize(cols, 0.0);
        self.col_for_row.clear();
        self.col_for_row.resize(rows, NONE);
        self.row_for_col.clear();
        self.row_for_col.resize(cols, NONE);
        self.shortest.clear();
        self.shortest.resize(cols, f64::INFINITY);
        self.path.clear();
        self.path.resize(cols, NONE);
        self.visited_rows.clear();
        self.visited_cols.clear();
        self.reduce_rows(rows, cols)?;
        for start in 0..rows {
            if self.col_for_row[start] != NONE {
                continue;
            }
            let (sink, min_val) = self.shortest_path(start, cols)?;
            self.update_duals(start, min_val);
            self.augment(start, sink);
        }
        Ok(())
    }

    /// Row reduction: `u_i = min_j c_ij`, `v = 0`, and each row takes its cheapest column when
    /// that column is still free. Reduced costs stay non-negative, matched pairs are tight and
    /// every column with `v_j != 0` is matched, so the duals are feasible for the rectangular
    /// problem too and the augmenting phase that follows stays exact. (Column reduction would
    /// be stronger for square matrices but breaks `v_j <= 0` on unmatched columns when
    /// `rows < cols`.) Rows whose cheapest columns are all distinct finish here.
    fn reduce_rows(&mut self, rows: usize, cols: usize) -> Result<()> {
        for i in 0..rows {
            let row = &self.cost[i * cols..(i + 1) * cols];
            let mut at = 0;
            for (j, &c) in row.iter().enumerate() {
                if c < row[at] {
                    at = j;
                }
            }
            if row[at] == f64::INFINITY {
                return Err(InputError::Infeasible.into());
            }
            self.u[i] = row[at];
            if self.row_for_col[at] == NONE {
                self.row_for_col[at] = i;
                self.col_for_row[i] = at;
            }
        }
        Ok(())
    }

    /// Dijkstra over columns from the free row `start`; returns the free column reached first
    /// (the sink) and the length of the shortest augmenting path.
    ///
    /// Each step relaxes every column with one branch-free pass over contiguous arrays (settled
    /// columns carry `+inf` in `settled` and never change), then takes the nearest unsettled
    /// column with a second pass; both vectorise, which beats walking a shrinking index list.
    fn shortest_path(&mut self, start: usize, cols: usize) -> Result<(usize, f64)> {
        self.shortest.fill(f64::INFINITY);
        self.key.clear();
        self.key.resize(cols, f64::INFINITY);
        self.settled.clear();
        self.settled.resize(cols, 0.0);
        self.visited_cols.clear();
        self.visited_rows.clear();

        let mut min_val = 0.0_f64;
        let mut i = start;
        loop {
            self.visited_rows.push(i);
            let row = &self.cost[i * cols..(i + 1) * cols];
            let base = min_val - self.u[i];
            let lanes = row.iter().zip(&self.v).zip(&self.settled);
            let state = self
                .shortest
                .iter_mut()
                .zip(self.key.iter_mut())
                .zip(self.path.iter_mut());
            for (((&c, &vj), &done), ((sh, key), path)) in lanes.zip(state) {
                let reduced = base + c - vj + done;
                let better = reduced < *sh;
                *sh = if better { reduced } else { *sh };
                *key = if better { reduced } else { *key };
                *path = if better { i } else { *path };
            }
            let lowest = self.key.iter().copied().fold(f64::INFINITY, f64::min);
            if lowest == f64::INFINITY {
                return Err(InputError::Infeasible.into());
            }
            let j = self.key.iter().position(|&k| k <= lowest).unwrap_or(0);
            min_val = lowest;
            self.key[j] = f64::INFINITY;
            self.settled[j] = f64::INFINITY;
            self.visited_cols.push(j);
            if self.row_for_col[j] == NONE {
                return Ok((j, min_val));
            }
            i = self.row_for_col[j];
        }
    }

    /// Keeps reduced costs non-negative and tight along the tree just searched.
    fn update_duals(&mut self, start: usize, min_val: f64) {
        self.u[start] += min_val;
        for &i in &self.visited_rows {
            if i != start {
                self.u[i] += min_val - self.shortest[self.col_for_row[i]];
            }
        }
        for &j in &self.visited_cols {
            self.v[j] -= min_val - self.shortest[j];
        }
    }

    /// Flips the matching along the path from `sink` back to `start`.
    fn augment(&mut self, start: usize, sink: usize) {
        let mut j = sink;
        loop {
            let i = self.path[j];
            self.row_for_col[j] = i;
            let previous = std::mem::replace(&mut self.col_for_row[i], j);
            if i == start {
                break;
            }
            j = previous;
        }
    }
}

/// An optimal assignment: `rows[k]` is matched to `cols[k]`, `rows` ascending, and
/// `rows.len() == min(R, C)`, the layout `scipy.optimize.linear_sum_assignment` returns.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Assignment {
    /// Row indices, ascending.
    pub rows: Vec<usize>,
    /// The column matched to each entry of `rows`.
    pub cols: Vec<usize>,
}

/// Solves `min Σ cost[r, π(r)]` (or `max` with `maximize`) over one-to-one assignments of the
/// smaller side of a dense `(R, C)` cost matrix into the larger.
///
/// `+inf` marks a forbidden pair (`-inf` when maximising). Strides are free: a transposed or
/// sliced view is read in place.
///
/// # Errors
/// [`InputError::NonFinite`] for NaN or `-inf` (`+inf` when maximising), [`InputError::Infeasible`]
/// when every complete assignment uses a forbidden pair. An empty matrix is a valid problem with an
/// empty answer.
pub fn linear_sum_assignment<T>(
    cost: ArrayView2<'_, T>,
    maximize: bool,
    workspace: &mut Workspace,
) -> Result<Assignment>
where
    T: Copy + Into<f64>,
{
    let (nr, nc) = cost.dim();
    if nr == 0 || nc == 0 {
        return Ok(Assignment {
            rows: Vec::new(),
            cols: Vec::new(),
        });
    }
    let describe = |r: usize, c: usize| format!("row {r}, column {c}");
    if nr <= nc {
        workspace.load(nr, nc, maximize, |r, c| cost[[r, c]].into(), describe)?;
        workspace.solve_loaded(nr, nc)?;
        Ok(Assignment {
            rows: (0..nr).collect(),
            cols: workspace.col_for_row.clone(),
        })
    } else {
        workspace.load(
            nc,
            nr,
            maximize,
            |r, c| cost[[c, r]].into(),
            |r, c| describe(c, r),
        )?;
        workspace.solve_loaded(nc, nr)?;
        // Solved transposed: column c of the original got row col_for_row[c].
        let mut pairs: Vec<(usize, usize)> = workspace
            .col_for_row
            .iter()
            .enumerate()
            .map(|(c, &r)| (r, c))
            .collect();
        pairs.sort_unstable();
        Ok(Assignment {
            rows: pairs.iter().map(|p| p.0).collect(),
            cols: pairs.iter().map(|p| p.1).collect(),
        })
    }
}

/// Solves a row-major `(rows, cols)` problem with `rows <= cols` already held as `f64` in
/// `cost`, writing each row's column into `out`. This is the hot path of the SCI, which builds
/// its cost matrix with the smaller side as rows.
///
/// # Errors
/// As [`linear_sum_assignment`].
pub fn solve_row_major(
    cost: &[f64],
    rows: usize,
    cols: usize,
    workspace: &mut Workspace,
    out: &mut Vec<usize>,
) -> Result<()> {
    if rows > cols || cost.len() != rows * cols {
        return Err(InputError::Shape(format!(
            "solve_row_major needs rows <= cols and rows*cols costs, got {rows}x{cols} with {}",
            cost.len()
        ))
        .into());
    }
    workspace.load(
        rows,
        cols,
        false,
        |r, c| cost[r * cols + c],
        |r, c| format!("row {r}, column {c}"),
    )?;
    workspace.solve_loaded(rows, cols)?;
    out.clear();
    out.extend_from_slice(&workspace.col_for_row);
    Ok(())
}

#[cfg(test)]
mod tests {
    use ndarray::{array, Array2};

    use super::*;
    use crate::Error;

    fn total(cost: &Array2<f64>, a: &Assignment) -> f64 {
        a.rows
            .iter()
            .zip(&a.cols)
            .map(|(&r, &c)| cost[[r, c]])
            .sum()
    }

    fn search(c: &Array2<f64>, r: usize, used: &mut [bool], acc: f64, best: &mut f64) {
        if r == c.nrows() {
            *best = best.min(acc);
            return;
        }
        for j in 0..c.ncols() {
            if !used[j] {
                used[j] = true;
                search(c, r + 1, used, acc + c[[r, j]], best);
                used[j] = false;
            }
        }
    }

    /// Smallest total over every injective map of the smaller side, by enumeration.
    fn brute_force(cost: &Array2<f64>) -> f64 {
        let c = if cost.nrows() <= cost.ncols() {
            cost.clone()
        } else {
            cost.t().to_owned()
        };
        let mut best = f64::INFINITY;
        search(&c, 0, &mut vec![false; c.ncols()], 0.0, &mut best);
        best
    }

    #[test]
    fn solves_a_known_square_problem() {
        let cost = array![[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]];
        let a = linear_sum_assignment(cost.view(), false, &mut Workspace::new()).unwrap();
        assert_eq!(a.rows, vec![0, 1, 2]);
        assert_eq!(a.cols, vec![1, 0, 2]);
        assert!((total(&cost, &a) - 5.0).abs() < 1e-12);
    }

    #[test]
    fn maximize_picks_the_largest_total() {
        let cost = array![[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]];
        let a = linear_sum_assignment(cost.view(), true, &mut Workspace::new()).unwrap();
        assert!((total(&cost, &a) - 11.0).abs() < 1e-12);
    }

    #[test]
    fn tall_and_wide_matrices_match_brute_force() {
        let mut seed = 7_u64;
        let mut next = move || {
            seed = seed
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (seed >> 11) as f64 / (1_u64 << 53) as f64
        };
        let mut ws = Workspace::new();
        for (nr, nc) in [
            (1, 1),
            (1, 5),
            (5, 1),
            (3, 7),
            (7, 3),
            (6, 6),
            (7, 7),
            (4, 6),
        ] {
            for _ in 0..20 {
                let cost = Array2::from_shape_fn((nr, nc), |_| (next() * 10.0).round());
                let a = linear_sum_assignment(cost.view(), false, &mut ws).unwrap();
                assert_eq!(a.rows.len(), nr.min(nc));
                let mut seen = a.cols.clone();
                seen.sort_unstable();
                seen.dedup();
                assert_eq!(seen.len(), a.cols.len(), "columns must be distinct");
                assert!((total(&cost, &a) - brute_force(&cost)).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn forbidden_pairs_are_avoided_and_infeasible_is_reported() {
        let inf = f64::INFINITY;
        let cost = array![[inf, 1.0], [2.0, inf]];
        let a = linear_sum_assignment(cost.view(), false, &mut Workspace::new()).unwrap();
        assert_eq!(a.cols, vec![1, 0]);
        let cost = array![[inf, inf], [2.0, inf]];
        let err = linear_sum_assignment(cost.view(), false, &mut Workspace::new()).unwrap_err();
        assert_eq!(err, Error::Input(InputError::Infeasible));
    }

    #[test]
    fn nan_and_negative_infinity_are_rejected_with_their_position() {
        let cost = array![[1.0, 2.0], [f64::NAN, 0.0]];
        let err = linear_sum_assignment(cost.view(), false, &mut Workspace::new()).unwrap_err();
        assert!(err.to_string().contains("row 1, column 0"), "{err}");
        let cost = array![[1.0, f64::NEG_INFINITY]];
        assert!(linear_sum_assignment(cost.view(), false, &mut Workspace::new()).is_err());
        let cost = array![[1.0, f64::INFINITY]];
        assert!(linear_sum_assignment(cost.view(), true, &mut Workspace::new()).is_err());
    }

    proptest::proptest! {
        /// Any shape up to 6x6, integer costs in a small range (many ties) or reals: the total
        /// equals the brute-force optimum and the assignment is one-to-one.
        #[test]
        fn matches_brute_force_on_any_small_matrix(
            nr in 1_usize..=6,
            nc in 1_usize..=6,
            ints in proptest::bool::ANY,
            seed in proptest::num::u64::ANY,
        ) {
            let mut s = seed | 1;
            let cost = Array2::from_shape_fn((nr, nc), |_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                let x = (s >> 11) as f64 / (1_u64 << 53) as f64;
                if ints { (x * 4.0).floor() } else { x * 100.0 - 50.0 }
            });
            let a = linear_sum_assignment(cost.view(), false, &mut Workspace::new()).unwrap();
            let mut cols = a.cols.clone();
            cols.sort_unstable();
            cols.dedup();
            proptest::prop_assert_eq!(cols.len(), nr.min(nc));
            proptest::prop_assert!((total(&cost, &a) - brute_force(&cost)).abs() < 1e-9);
        }
    }

    #[test]
    fn empty_matrix_has_empty_answer() {
        let cost = Array2::<f64>::zeros((0, 4));
        let a = linear_sum_assignment(cost.view(), false, &mut Workspace::new()).unwrap();
        assert!(a.rows.is_empty() && a.cols.is_empty());
    }

    #[test]
    fn strided_views_are_read_in_place() {
        let cost = array![[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]];
        let t = cost.t();
        let a = linear_sum_assignment(t, false, &mut Workspace::new()).unwrap();
        let owned = t.to_owned();
        assert!((total(&owned, &a) - 5.0).abs() < 1e-12);
    }
}
