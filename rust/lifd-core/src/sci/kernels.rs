//! Numeric kernels of the SCI: `f64` reductions over `f32`/`f64` tokens, row normalisation and
//! the `A · Bᵀ` matrix product (faer's GEMM, which dispatches to AVX2/AVX-512 at run time).

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use ndarray::{Array2, ArrayView1, ArrayView2, LinalgScalar};

use crate::{Error, InputError, Result};

/// The float types the SCI accepts: `f32` and `f64`.
pub trait Float: LinalgScalar + Send + Sync + Into<f64> + PartialOrd {
    /// Unit roundoff of the type (half the machine epsilon).
    const UNIT_ROUNDOFF: f64;
    /// Whether unit tokens of this type are too coarse for the exact `c_t`, which is then taken
    /// from the raw tokens and their norms (safe for `f32`: its squares cannot overflow `f64`).
    /// For `f64` the unit tokens themselves are exact to rounding and immune to overflow.
    const EXACT_FROM_RAW: bool;
    /// Rounds an `f64` to this type.
    fn from_f64(x: f64) -> Self;
    /// `out = a · bᵀ` for row-major `a: (m, k)`, `b: (n, k)`, `out: (m, n)`, single-threaded
    /// (the SCI threads over steps instead).
    fn gemm_nt(a: ArrayView2<'_, Self>, b: ArrayView2<'_, Self>, out: &mut Array2<Self>);
}

macro_rules! impl_float {
    ($t:ty) => {
        impl Float for $t {
            const UNIT_ROUNDOFF: f64 = <$t>::EPSILON as f64 / 2.0;
            const EXACT_FROM_RAW: bool = std::mem::size_of::<$t>() < 8;

            fn from_f64(x: f64) -> Self {
                x as $t
            }

            fn gemm_nt(a: ArrayView2<'_, Self>, b: ArrayView2<'_, Self>, out: &mut Array2<Self>) {
                gemm_nt_views(a, b, out);
            }
        }
    };
}

fn gemm_nt_views<T>(a: ArrayView2<'_, T>, b: ArrayView2<'_, T>, out: &mut Array2<T>)
where
    T: faer::traits::ComplexField + LinalgScalar,
{
    let ((m, k), (n, _)) = (a.dim(), b.dim());
    if out.dim() != (m, n) || !out.is_standard_layout() {
        *out = Array2::zeros((m, n));
    }
    // The SCI passes owned row-major scratch, so these borrow; anything else is copied once.
    let (a, b) = (a.as_standard_layout(), b.as_standard_layout());
    let (Some(a), Some(b), Some(dst)) = (a.as_slice(), b.as_slice(), out.as_slice_mut()) else {
        return; // unreachable: standard-layout arrays always have a slice
    };
    let fa = MatRef::from_row_major_slice(a, m, k);
    let fb = MatRef::from_row_major_slice(b, n, k);
    let fc = MatMut::from_row_major_slice_mut(dst, m, n);
    matmul(fc, Accum::Replace, fa, fb.transpose(), T::one(), Par::Seq);
}

impl_float!(f32);
impl_float!(f64);

/// Index of the largest entry (the first of equals); 0 for an empty slice.
#[must_use]
pub fn argmax<T: PartialOrd + Copy>(x: &[T]) -> usize {
    let mut at = 0;
    for (j, v) in x.iter().enumerate() {
        if *v > x[at] {
            at = j;
        }
    }
    at
}

/// Independent accumulators per reduction: enough to hide the add latency and let the compiler
/// vectorise the `f64` sums.
const LANES: usize = 8;

/// `Σ a_k b_k` in `f64` over two equally long slices.
#[must_use]
pub fn dot_slices<T: Float>(a: &[T], b: &[T]) -> f64 {
    let mut acc = [0.0_f64; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(&x, &y)| x.into() * y.into())
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..LANES {
            acc[k] += Into::<f64>::into(x[k]) * Into::<f64>::into(y[k]);
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// `Σ a_k b_k` in `f64` over two rows of any stride.
#[must_use]
pub fn dot_f64<T: Float>(a: ArrayView1<'_, T>, b: ArrayView1<'_, T>) -> f64 {
    match (a.as_slice(), b.as_slice()) {
        (Some(a), Some(b)) => dot_slices(a, b),
        _ => a
            .iter()
            .zip(b)
            .map(|(&x, &y)| Into::<f64>::into(x) * Into::<f64>::into(y))
            .sum(),
    }
}

/// Euclidean norm in `f64`; `None` when an entry is NaN or infinite. Squares of `f32` entries
/// cannot overflow an `f64` sum; extreme `f64` entries fall back to a scaled sum.
#[must_use]
pub fn norm<T: Float>(x: ArrayView1<'_, T>) -> Option<f64> {
    let sum = dot_f64(x, x);
    if sum.is_finite() && sum > 1e-280 {
        return Some(sum.sqrt());
    }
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
    let scaled: f64 = x
        .iter()
        .map(|&e| (Into::<f64>::into(e) / peak).powi(2))
        .sum();
    Some(peak * scaled.sqrt())
}

/// One step's token set: norms always, unit tokens only when the full matrix is needed.
#[derive(Debug)]
pub struct Tokens<T> {
    /// `(M,)` Euclidean norms of the raw tokens, in `f64`.
    pub norms: Vec<f64>,
    /// `(M,)` `Σ_k x_k²` of the raw tokens in `f64` (`norms²` up to rounding).
    pub sq: Vec<f64>,
    /// Whether every `sq` is a normal positive `f64`, so raw dot products divided by the norms
    /// neither overflow nor underflow (always true for `f32` input).
    pub normal_range: bool,
    /// `(M, d)` row-major unit tokens, rounded to `T`; filled by [`Tokens::normalise`].
    pub unit: Array2<T>,
}

impl<T: Float> Tokens<T> {
    /// Empty buffers.
    #[must_use]
    pub fn new() -> Self {
        Self {
            norms: Vec::new(),
            sq: Vec::new(),
            normal_range: true,
            unit: Array2::zeros((0, 0)),
        }
    }

    /// Checks every token of `tokens: (M, d)` and stores its norm; adds each token's squares,
    /// divided by its squared norm, into `energy: (d,)`.
    ///
    /// # Errors
    /// [`InputError::NonFinite`] or [`InputError::ZeroNorm`] naming the first bad token.
    pub fn measure(
        &mut self,
        tokens: ArrayView2<'_, T>,
        name: &str,
        (episode, step): (usize, usize),
        energy: &mut [f64],
    ) -> Result<()> {
        let location = |m: usize| format!("episode {episode}, step {step}, token {m}");
        self.norms.clear();
        self.sq.clear();
        self.normal_range = true;
        for (m, row) in tokens.outer_iter().enumerate() {
            let sq = dot_f64(row, row);
            let normal = sq.is_finite() && sq > 1e-280;
            // Only extreme or non-finite tokens take the slower, scaled norm.
            let n = if normal { Some(sq.sqrt()) } else { norm(row) }.ok_or_else(|| {
                Error::Input(InputError::NonFinite {
                    name: name.to_owned(),
                    location: location(m),
                })
            })?;
            if n == 0.0 {
                return Err(Error::Input(InputError::ZeroNorm {
                    name: name.to_owned(),
                    location: location(m),
                }));
            }
            self.normal_range &= normal;
            // The token is in L1 now; a second loop keeps both vectorised.
            let inv_sq = 1.0 / sq;
            match row.as_slice() {
                Some(src) => {
                    for (e, &x) in energy.iter_mut().zip(src) {
                        let x: f64 = x.into();
                        *e += x * x * inv_sq;
                    }
                }
                None => {
                    for (e, &x) in energy.iter_mut().zip(row) {
                        let x: f64 = x.into();
                        *e += x * x * inv_sq;
                    }
                }
            }
            self.norms.push(n);
            self.sq.push(sq);
        }
        Ok(())
    }

    /// Writes the unit tokens of `tokens: (M, d)`, whose norms [`Tokens::measure`] stored.
    pub fn normalise(&mut self, tokens: ArrayView2<'_, T>) {
        if self.unit.dim() != tokens.dim() {
            self.unit = Array2::zeros(tokens.dim());
        }
        for ((row, mut dst), &n) in tokens
            .outer_iter()
            .zip(self.unit.outer_iter_mut())
            .zip(&self.norms)
        {
            let inv = 1.0 / n;
            if !inv.is_finite() {
                // A subnormal norm: 1/n overflows, so divide instead (rare, slower).
                for (d, &x) in dst.iter_mut().zip(row) {
                    *d = T::from_f64(Into::<f64>::into(x) / n);
                }
            } else if let (Some(dst), Some(src)) = (dst.as_slice_mut(), row.as_slice()) {
                for (d, &x) in dst.iter_mut().zip(src) {
                    *d = T::from_f64(Into::<f64>::into(x) * inv);
                }
            } else {
                for (d, &x) in dst.iter_mut().zip(row) {
                    *d = T::from_f64(Into::<f64>::into(x) * inv);
                }
            }
        }
    }
}

impl<T: Float> Default for Tokens<T> {
    fn default() -> Self {
        Self::new()
    }
}
