//! An exact certificate that settles a step from a quarter of the token dimensions.
//!
//! Split each unit token into the `k` dimensions that carry the most energy in this step (the
//! "prefix") and the rest. For rows `i` and columns `j`, Cauchy–Schwarz on the rest bounds the
//! full cosine: `cos(i, j) <= p_ij + r_i r_j`, where `p_ij` is the prefix dot product and `r_i`,
//! `r_j` are the norms of the rest. Let `j*` be row `i`'s best prefix column and `e*` its exact
//! cosine. If every other column has `p_ij + r_i r_j + margin < e*`, then `j*` is row `i`'s
//! unique best column; if that holds for every row and the `j*` are distinct, the row-wise
//! argmax assignment is optimal, exactly as the full-matrix shortcut would find, at about a
//! quarter of its matrix product. `margin` covers the rounding of the prefix GEMM (`4(k+2)u`)
//! and of the rest norms.
//!
//! Teacher tokens that are a noisy permutation of the generated ones (a good model) pass almost
//! always; unrelated tokens fail at the first row, which costs little, and a thread that saw a
//! failure skips the test for the next [`RETRY_AFTER`] steps.

use ndarray::Array2;

use super::kernels::{argmax, Float, UnitTokens};

/// Steps a thread skips the certificate for after it failed once.
pub const RETRY_AFTER: usize = 16;

/// Below this token width the full product is cheap enough; the certificate is not tried.
const MIN_WIDTH: usize = 32;

/// Reusable buffers and the retry state of one thread.
#[derive(Debug)]
pub struct PrefixBound<T> {
    dims: Vec<usize>,
    rows_k: Array2<T>,
    cols_k: Array2<T>,
    rows_rest: Vec<f64>,
    cols_rest: Vec<f64>,
    partial: Array2<T>,
    taken: Vec<bool>,
    skip: usize,
}

impl<T: Float> Default for PrefixBound<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Float> PrefixBound<T> {
    /// Empty buffers; they grow to the first step's size.
    #[must_use]
    pub fn new() -> Self {
        Self {
            dims: Vec::new(),
            rows_k: Array2::zeros((0, 0)),
            cols_k: Array2::zeros((0, 0)),
            rows_rest: Vec::new(),
            cols_rest: Vec::new(),
            partial: Array2::zeros((0, 0)),
            taken: Vec::new(),
            skip: 0,
        }
    }

    /// Whether to try the certificate on this step (false for a while after a failure).
    pub fn should_try(&mut self) -> bool {
        if self.skip > 0 {
            self.skip -= 1;
            return false;
        }
        true
    }

    /// Records the outcome of a try.
    pub fn record(&mut self, certified: bool) {
        if !certified {
            self.skip = RETRY_AFTER;
        }
    }

    /// Tries to certify the row-wise argmax of `rows · colsᵀ` as the optimal assignment.
    ///
    /// Args: `rows: (nr, d)` and `cols: (nc, d)` unit tokens; `energy: (d,)` the summed squares
    /// of both per dimension; `exact(i, j)` the exact `f64` cosine of row `i` and column `j`
    /// from the raw tokens.
    ///
    /// Returns `Σ_i exact(i, j*_i)` with `assignment[i] = j*_i`, or `None` when the bound does
    /// not settle the step (then the caller computes the full matrix).
    pub fn certify(
        &mut self,
        rows: &UnitTokens<T>,
        cols: &UnitTokens<T>,
        energy: &[f64],
        exact: impl Fn(usize, usize) -> f64,
        assignment: &mut Vec<usize>,
    ) -> Option<f64> {
        let ((nr, d), (nc, _)) = (rows.unit.dim(), cols.unit.dim());
        if d < MIN_WIDTH {
            return None;
        }
        let k = (d / 4).max(16);
        self.select_dims(energy, k);
        gather(rows, &self.dims, &mut self.rows_k, &mut self.rows_rest);
        gather(cols, &self.dims, &mut self.cols_k, &mut self.cols_rest);
        if self.partial.dim() != (nr, nc) {
            self.partial = Array2::zeros((nr, nc));
        }
        T::gemm_nt(self.rows_k.view(), self.cols_k.view(), &mut self.partial);

        let margin = 4.0 * (k as f64 + 2.0) * T::UNIT_ROUNDOFF + 1e-6;
        self.taken.clear();
        self.taken.resize(nc, false);
        assignment.clear();
        let mut total = 0.0;
        for (i, row) in self.partial.outer_iter().enumerate() {
            let row = row.to_slice()?;
            let best = argmax(row);
            if std::mem::replace(&mut self.taken[best], true) {
                return None;
            }
            let e = exact(i, best);
            let threshold = e - margin;
            let ri = self.rows_rest[i];
            let beaten = row
                .iter()
                .zip(&self.cols_rest)
                .enumerate()
                .any(|(j, (&p, &rj))| j != best && Into::<f64>::into(p) + ri * rj >= threshold);
            if beaten {
                return None;
            }
            assignment.push(best);
            total += e;
        }
        Some(total)
    }

    /// Picks the `k` dimensions with the largest `energy`.
    fn select_dims(&mut self, energy: &[f64], k: usize) {
        self.dims.clear();
        self.dims.extend(0..energy.len());
        self.dims
            .select_nth_unstable_by(k - 1, |&a, &b| energy[b].total_cmp(&energy[a]));
        self.dims.truncate(k);
        self.dims.sort_unstable();
    }
}

/// Copies the chosen dimensions of each unit token into `out: (n, k)` and writes the norm of
/// the remaining dimensions into `rest`.
fn gather<T: Float>(
    tokens: &UnitTokens<T>,
    dims: &[usize],
    out: &mut Array2<T>,
    rest: &mut Vec<f64>,
) {
    let (n, k) = (tokens.unit.nrows(), dims.len());
    if out.dim() != (n, k) {
        *out = Array2::zeros((n, k));
    }
    rest.clear();
    for ((token, mut dst), &total) in tokens
        .unit
        .outer_iter()
        .zip(out.outer_iter_mut())
        .zip(&tokens.unit_sq)
    {
        let mut kept = 0.0_f64;
        for (slot, &j) in dst.iter_mut().zip(dims) {
            let x = token[j];
            *slot = x;
            let x: f64 = x.into();
            kept += x * x;
        }
        rest.push((total - kept).max(0.0).sqrt());
    }
}

#[cfg(test)]
mod tests {
    use ndarray::{Array2, ArrayView2};

    use super::*;

    fn random(n: usize, d: usize, seed: u64) -> Array2<f64> {
        let mut s = seed;
        Array2::from_shape_fn((n, d), |_| {
            s = s
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (s >> 11) as f64 / (1_u64 << 53) as f64 - 0.5
        })
    }

    fn units(a: ArrayView2<'_, f64>, energy: &mut [f64]) -> UnitTokens<f64> {
        let mut u = UnitTokens::new();
        u.load(a, "x", (0, 0), energy).unwrap();
        u
    }

    fn try_certify(t: &Array2<f64>, g: &Array2<f64>, a: &mut Vec<usize>) -> Option<f64> {
        let mut energy = vec![0.0; t.ncols()];
        let (tu, gu) = (units(t.view(), &mut energy), units(g.view(), &mut energy));
        let exact = |i: usize, j: usize| t.row(i).dot(&g.row(j)) / (tu.norms[i] * gu.norms[j]);
        PrefixBound::<f64>::new().certify(&tu, &gu, &energy, exact, a)
    }

    #[test]
    fn certifies_a_noisy_permutation_and_refuses_unrelated_tokens() {
        let g = random(32, 256, 1);
        let noise = random(32, 256, 9);
        let order: Vec<usize> = (0..32).rev().collect();
        let mut t = Array2::zeros((32, 256));
        for (i, &j) in order.iter().enumerate() {
            t.row_mut(i).assign(&(&g.row(j) + &(0.3 * &noise.row(i))));
        }
        let mut a = Vec::new();
        let total = try_certify(&t, &g, &mut a).expect("certified");
        assert_eq!(a, order);
        let direct: f64 = order
            .iter()
            .enumerate()
            .map(|(i, &j)| {
                t.row(i).dot(&g.row(j)) / (t.row(i).dot(&t.row(i)) * g.row(j).dot(&g.row(j))).sqrt()
            })
            .sum();
        assert!((total - direct).abs() < 1e-12);

        let u = random(32, 256, 2);
        assert!(try_certify(&u, &g, &mut a).is_none());
    }

    #[test]
    fn near_ties_are_left_to_the_full_matrix() {
        // Two generated tokens almost equal: the bound cannot separate them.
        let mut g = random(8, 64, 3);
        let row0 = g.row(0).to_owned();
        g.row_mut(1).assign(&(&row0 + 1e-9));
        let t = g.clone();
        let mut a = Vec::new();
        assert!(try_certify(&t, &g, &mut a).is_none());
    }

    #[test]
    fn retries_only_after_a_pause() {
        let mut pb = PrefixBound::<f32>::new();
        assert!(pb.should_try());
        pb.record(false);
        for _ in 0..RETRY_AFTER {
            assert!(!pb.should_try());
        }
        assert!(pb.should_try());
    }
}
