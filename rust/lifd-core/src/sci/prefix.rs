//! An exact certificate that settles a step from a quarter of the token dimensions.
//!
//! Split each unit token into the blocks of [`BLOCK`] adjacent dimensions that carry the most
//! energy in this step (the "prefix", about `d/4` dimensions) and the rest. For rows `i` and
//! columns `j`, Cauchy–Schwarz on the rest bounds the full cosine: `cos(i, j) <= p_ij + r_i r_j`,
//! where `p_ij` is the prefix dot product and `r_i`, `r_j` are the norms of the rest. Let `j*`
//! be row `i`'s best prefix column and `e*` its exact cosine. If every other column has
//! `p_ij + r_i r_j + margin < e*`, then `j*` is row `i`'s unique best column; if that holds for
//! every row and the `j*` are distinct, the row-wise argmax assignment is optimal, exactly as
//! the full-matrix shortcut would find, at a quarter of its matrix product and without ever
//! writing unit copies of the tokens (the prefix is gathered from the raw tokens in place and
//! scaled on the way). `margin` covers the rounding of the prefix GEMM (`4(k+2)u`) and of the
//! rest norms.
//!
//! Teacher tokens that are a noisy permutation of the generated ones (a good model) pass almost
//! always; unrelated tokens fail at the first row, which costs little, and a thread that saw a
//! failure skips the test for the next [`RETRY_AFTER`] steps.

use ndarray::{s, Array2, ArrayView2};

use super::kernels::{argmax, dot_slices, Float, Tokens};

/// Steps a thread skips the certificate for after it failed once.
pub const RETRY_AFTER: usize = 16;

/// Below this token width the full product is cheap enough; the certificate is not tried.
const MIN_WIDTH: usize = 32;

/// Dimensions are chosen in blocks of this many adjacent ones (64 bytes of `f32`).
pub const BLOCK: usize = 16;

/// Reusable buffers and the retry state of one thread.
#[derive(Debug)]
pub struct PrefixBound<T> {
    block_energy: Vec<f64>,
    order: Vec<usize>,
    blocks: Vec<(usize, usize)>,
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
            block_energy: Vec::new(),
            order: Vec::new(),
            blocks: Vec::new(),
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

    /// Tries to certify the row-wise argmax of the cosine matrix as the optimal assignment.
    ///
    /// Args: `rows: ((nr, d) raw tokens, their norms)` and `cols` likewise, with every squared
    /// norm in the normal `f64` range; `energy: (d,)` the per-dimension squares of the unit
    /// tokens of both sets; `exact(i, j)` the exact `f64` cosine of row `i` and column `j`.
    ///
    /// Returns `Σ_i exact(i, j*_i)` with `assignment[i] = j*_i`, or `None` when the bound does
    /// not settle the step (then the caller computes the full matrix).
    pub fn certify(
        &mut self,
        rows: (ArrayView2<'_, T>, &Tokens<T>),
        cols: (ArrayView2<'_, T>, &Tokens<T>),
        energy: &[f64],
        exact: impl Fn(usize, usize) -> f64,
        assignment: &mut Vec<usize>,
    ) -> Option<f64> {
        let ((nr, d), (nc, _)) = (rows.0.dim(), cols.0.dim());
        if d < MIN_WIDTH {
            return None;
        }
        self.select_blocks(energy, (d / 4).max(BLOCK));
        gather(rows, &self.blocks, &mut self.rows_k, &mut self.rows_rest);
        gather(cols, &self.blocks, &mut self.cols_k, &mut self.cols_rest);
        let k = self.rows_k.ncols();
        if self.partial.dim() != (nr, nc) {
            self.partial = Array2::zeros((nr, nc));
        }
        // (nr, k) · (k, nc) -> (nr, nc) prefix cosines.
        T::gemm_nt(self.rows_k.view(), self.cols_k.view(), &mut self.partial);

        let margin = 4.0 * (k as f64 + 2.0) * T::UNIT_ROUNDOFF + 1e-6;
        self.taken.clear();
        self.taken.resize(nc, false);
        assignment.clear();
        let mut total = 0.0;
        for (i, mut row) in self.partial.outer_iter_mut().enumerate() {
            let row = row.as_slice_mut()?;
            let best = argmax(row);
            if std::mem::replace(&mut self.taken[best], true) {
                return None;
            }
            let e = exact(i, best);
            let threshold = e - margin;
            let ri = self.rows_rest[i];
            // The largest bound over the other columns (the row is scratch, so the best one is
            // knocked out in place). Every input is finite and of unit scale, so no NaN arises.
            row[best] = T::from_f64(f64::NEG_INFINITY);
            let top = max_bound(row, &self.cols_rest, ri);
            if top.partial_cmp(&threshold) != Some(std::cmp::Ordering::Less) {
                return None;
            }
            assignment.push(best);
            total += e;
        }
        Some(total)
    }

    /// Picks the blocks of [`BLOCK`] adjacent dimensions with the largest summed `energy`
    /// until they hold at least `k` dimensions. Whole blocks keep the gather to a quarter of
    /// each token's cache lines.
    fn select_blocks(&mut self, energy: &[f64], k: usize) {
        let d = energy.len();
        let count = d.div_ceil(BLOCK);
        let take = k.div_ceil(BLOCK).min(count);
        self.block_energy.clear();
        self.block_energy
            .extend(energy.chunks(BLOCK).map(|c| c.iter().sum::<f64>()));
        self.order.clear();
        self.order.extend(0..count);
        let e = &self.block_energy;
        self.order
            .select_nth_unstable_by(take - 1, |&a, &b| e[b].total_cmp(&e[a]));
        self.order.truncate(take);
        self.order.sort_unstable();
        self.blocks.clear();
        self.blocks.extend(
            self.order
                .iter()
                .map(|&b| (b * BLOCK, ((b + 1) * BLOCK).min(d))),
        );
    }
}

/// `max_j (p_j + ri · r_j)` in `f64`, in eight independent lanes so that it vectorises.
fn max_bound<T: Float>(p: &[T], r: &[f64], ri: f64) -> f64 {
    const LANES: usize = 8;
    let mut top = [f64::NEG_INFINITY; LANES];
    let (pc, rc) = (p.chunks_exact(LANES), r.chunks_exact(LANES));
    let tail = pc
        .remainder()
        .iter()
        .zip(rc.remainder())
        .map(|(&x, &rj)| Into::<f64>::into(x) + ri * rj)
        .fold(f64::NEG_INFINITY, f64::max);
    for (x, rj) in pc.zip(rc) {
        for k in 0..LANES {
            top[k] = top[k].max(Into::<f64>::into(x[k]) + ri * rj[k]);
        }
    }
    top.iter().copied().fold(tail, f64::max)
}

/// Copies the chosen dimension ranges of each token, scaled to unit norm, into `out: (n, k)`,
/// and writes the norm of the remaining dimensions of the unit token into `rest`.
fn gather<T: Float>(
    (raw, tokens): (ArrayView2<'_, T>, &Tokens<T>),
    blocks: &[(usize, usize)],
    out: &mut Array2<T>,
    rest: &mut Vec<f64>,
) {
    let n = raw.nrows();
    let k: usize = blocks.iter().map(|(a, b)| b - a).sum();
    if out.dim() != (n, k) {
        *out = Array2::zeros((n, k));
    }
    rest.clear();
    for (m, (token, mut dst)) in raw.outer_iter().zip(out.outer_iter_mut()).enumerate() {
        let inv = 1.0 / tokens.norms[m];
        let mut kept = 0.0_f64;
        let mut at = 0;
        let dst = dst.as_slice_mut().unwrap_or(&mut []);
        for &(a, b) in blocks {
            let span = &mut dst[at..at + (b - a)];
            if let Some(src) = token.as_slice() {
                let src = &src[a..b];
                kept += dot_slices(src, src);
                for (o, &x) in span.iter_mut().zip(src) {
                    *o = T::from_f64(Into::<f64>::into(x) * inv);
                }
            } else {
                for (o, &x) in span.iter_mut().zip(token.slice(s![a..b])) {
                    let x: f64 = x.into();
                    kept += x * x;
                    *o = T::from_f64(x * inv);
                }
            }
            at += b - a;
        }
        // Both sums are of the same raw squares, so the difference is accurate to rounding.
        let sq = tokens.sq[m];
        rest.push(((sq - kept) / sq).max(0.0).sqrt());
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

    fn measured(a: ArrayView2<'_, f64>, energy: &mut [f64]) -> Tokens<f64> {
        let mut u = Tokens::new();
        u.measure(a, "x", (0, 0), energy).unwrap();
        u
    }

    fn try_certify(t: &Array2<f64>, g: &Array2<f64>, a: &mut Vec<usize>) -> Option<f64> {
        let mut energy = vec![0.0; t.ncols()];
        let (tu, gu) = (
            measured(t.view(), &mut energy),
            measured(g.view(), &mut energy),
        );
        let exact = |i: usize, j: usize| t.row(i).dot(&g.row(j)) / (tu.norms[i] * gu.norms[j]);
        PrefixBound::<f64>::new().certify((t.view(), &tu), (g.view(), &gu), &energy, exact, a)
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
