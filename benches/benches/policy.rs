//! Policy forward pass benches.
//!
//!     cargo bench -p p2m-benches --bench policy

#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use p2m_benches::Rng;
use p2m_core::nn::*;

fn weights(rng: &mut Rng) -> Box<PolicyWeights> {
    let mut w = Box::new(PolicyWeights::ZERO);
    for (name, t) in w.tensors_mut() {
        let ln_gain = name.starts_with("ln") && name.ends_with("weight");
        for v in t.iter_mut() {
            *v = if ln_gain { 1.0 } else { rng.range(-0.1, 0.1) };
        }
    }
    w
}

fn bench_policy(c: &mut Criterion) {
    let mut rng = Rng::new(5);
    let w = weights(&mut rng);
    let mut lidar: Lidar = [[[0.0; 6]; 36]; 3];
    for v in lidar.as_flattened_mut().as_flattened_mut() {
        *v = rng.range(0.0, 1.0);
    }
    let state = [0.5f32; STATE_LEN];
    let mut s = Box::new(PolicyScratch::new());
    let mut g = c.benchmark_group("policy_forward");
    g.bench_function("reference", |b| {
        b.iter(|| policy_forward_ref(&w, black_box(&lidar), &state, &mut s))
    });
    let mut p = Box::new(Policy::ZERO);
    Policy::prepare(&w, &mut p);
    g.bench_function("core", |b| b.iter(|| p.forward(black_box(&lidar), &state)));
    g.finish();
}

criterion_group!(benches, bench_policy);
criterion_main!(benches);
