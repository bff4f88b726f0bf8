//! Deterministic inputs shared by the criterion benchmarks, and the baselines they compare
//! against ([`dp_baseline`]: Diffusion Policy's pose interpolator, `docs/dp-baseline.md`).

pub mod dp_baseline;

/// `n` uniform numbers in `[-0.5, 0.5)` from a fixed-seed LCG (no `rand` dependency needed).
#[must_use]
pub fn uniform(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (s >> 11) as f64 / (1_u64 << 53) as f64 - 0.5
        })
        .collect()
}

/// An `(h, m, d)` generated episode and a teacher that is a per-step permutation of it plus
/// uniform noise of amplitude `noise`, both row-major `f32`.
#[must_use]
pub fn noisy_permutation(
    h: usize,
    m: usize,
    d: usize,
    noise: f64,
    seed: u64,
) -> (Vec<f32>, Vec<f32>) {
    let g = uniform(h * m * d, seed);
    let n = uniform(h * m * d, seed + 1);
    let order = uniform(h * m, seed + 2);
    let mut t = vec![0.0_f32; h * m * d];
    for step in 0..h {
        let mut idx: Vec<usize> = (0..m).collect();
        idx.sort_by(|&a, &b| order[step * m + a].total_cmp(&order[step * m + b]));
        for (dst, &src) in idx.iter().enumerate() {
            for k in 0..d {
                let at = (step * m + dst) * d + k;
                t[at] = (g[(step * m + src) * d + k] + noise * n[at]) as f32;
            }
        }
    }
    (g.into_iter().map(|v| v as f32).collect(), t)
}
