//! Criterion benchmarks of the SCI core: the LSAP alone for M in {16, 64, 256}, and the whole
//! matched-cosine step. The Python side-by-side comparison against numpy + scipy lives in
//! `benches/python/bench_sci.py`.
#![allow(missing_docs)]

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use lifd_benches::{noisy_permutation, uniform};
use lifd_core::sci::cosine::matched_cosine;
use lifd_core::sci::lsap::{linear_sum_assignment, Workspace};
use ndarray::Array2;

fn lsap(c: &mut Criterion) {
    let mut group = c.benchmark_group("lsap_random_square");
    for m in [16_usize, 64, 256] {
        let flat = uniform(m * m, 42);
        let cost = Array2::from_shape_vec((m, m), flat).expect("shape");
        group.throughput(Throughput::Elements(1));
        group.bench_with_input(BenchmarkId::from_parameter(m), &cost, |b, cost| {
            let mut ws = Workspace::new();
            b.iter(|| linear_sum_assignment(cost.view(), false, &mut ws).expect("solve"));
        });
    }
    group.finish();
}

fn matched(c: &mut Criterion) {
    let mut group = c.benchmark_group("matched_cosine_f32_h16");
    group.sample_size(10);
    for (m, d) in [(64_usize, 256_usize), (256, 1024)] {
        let h = 16;
        for regime in ["noisy_permutation", "random"] {
            let (g, t) = if regime == "random" {
                (to_f32(uniform(h * m * d, 1)), to_f32(uniform(h * m * d, 2)))
            } else {
                noisy_permutation(h, m, d, 0.1, 3)
            };
            let g = ndarray::Array4::from_shape_vec((1, h, m, d), g);
            let t = ndarray::Array4::from_shape_vec((1, h, m, d), t);
            let (g, t) = (g.expect("shape"), t.expect("shape"));
            group.throughput(Throughput::Elements(h as u64));
            group.bench_function(BenchmarkId::new(regime, format!("M{m}_d{d}")), |b| {
                b.iter(|| matched_cosine(g.view(), t.view(), false).expect("match"));
            });
        }
    }
    group.finish();
}

fn to_f32(x: Vec<f64>) -> Vec<f32> {
    x.into_iter().map(|v| v as f32).collect()
}

criterion_group!(benches, lsap, matched);
criterion_main!(benches);
