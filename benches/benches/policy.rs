//! Policy forward pass benches: the core's kernels, the reference kernels, and tract-onnx on
//! the same model exported to ONNX.
//!
//!     cargo bench -p p2m-benches --bench policy

#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use p2m_benches::Rng;
use p2m_core::nn::*;

fn weights(rng: &mut Rng, layout: ObsLayout) -> Box<PolicyWeights> {
    let mut w = Box::new(PolicyWeights::zero(layout));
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
    let w = weights(&mut rng, ObsLayout::Paper);
    let mut lidar: Lidar = [[[0.0; 6]; 36]; OBS_C_MAX];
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
    // The range-flow layout (4 input channels): only conv1 grows.
    let mut pr = Box::new(Policy::ZERO);
    Policy::prepare(&weights(&mut rng, ObsLayout::RangeFlow), &mut pr);
    g.bench_function("core-range-flow", |b| b.iter(|| pr.forward(black_box(&lidar), &state)));
    // The same model through tract-onnx, in the same process.
    let t = p2m_tract::policy::TractPolicy::load(&p2m_tract::policy::export(&w)).unwrap();
    let (a, b) = (p.forward(&lidar, &state), t.run(&lidar, &state).unwrap());
    assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4), "{a:?} {b:?}");
    g.bench_function("tract-onnx", |bch| bch.iter(|| t.run(black_box(&lidar), &state).unwrap()));
    g.finish();
}

/// The whole tick: 4 000 new points in 96-point batches, 100 ms window, the flow stage,
/// policy: block matching behind a paper-layout policy, and motion by association with rigid
/// bodies (the shipped configuration's flow stage, there over 7 ticks in place of these 10,
/// the same work a tick) behind a range-flow policy (both
/// with the fixtures' seeded weights, which cost what trained ones do).
fn bench_pipeline(c: &mut Criterion) {
    use p2m_core::assoc::AssocConfig;
    use p2m_core::{Associator, BlockMatcher, GeometryConfig, Pipeline};
    let read = |f: &str| std::fs::read(format!("{}/../{f}", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let mut p = Box::new(Pipeline::blank(BlockMatcher::new()));
    p.configure(&GeometryConfig::DEFAULT, &read("fixtures/policy/policy.p2mm")).unwrap();
    bench_tick(c, "pipeline_tick/4000pts_blockmatching", &mut p);
    let rigid = Associator::new(AssocConfig::RIGID).expect("a valid config");
    let mut p = Box::new(Pipeline::blank(rigid));
    p.configure(&GeometryConfig::DEFAULT, &read("fixtures/policy-range/policy.p2mm")).unwrap();
    bench_tick(c, "pipeline_tick/4000pts_association_rigid", &mut p);
}

fn bench_tick<E: p2m_core::FlowEstimator>(
    c: &mut Criterion,
    name: &str,
    p: &mut p2m_core::Pipeline<E>,
) {
    use p2m_benches::{pose_at, scan_points};
    use p2m_core::dims::TICK_US;
    use p2m_core::{PointBatch, VehicleState};
    let mut rng = Rng::new(99);
    let ticks: Vec<Vec<[f32; 3]>> = (0..16).map(|_| scan_points(&mut rng, 4_000)).collect();
    let mut k = 0u64;
    c.bench_function(name, |b| {
        b.iter(|| {
            k += 1;
            let now = k as i64 * TICK_US;
            let pose = pose_at(k);
            let pts = &ticks[k as usize % ticks.len()];
            let mut batches = [PointBatch { time_us: now, pose, points: &[] }; 42];
            let n = pts.chunks(96).count();
            for (i, ch) in pts.chunks(96).enumerate() {
                batches[i] = PointBatch {
                    time_us: now - TICK_US + (i as i64 + 1) * TICK_US / 42,
                    pose,
                    points: ch,
                };
            }
            let s = VehicleState {
                time_us: now,
                position_m: pose.position_m,
                velocity_m_s: [0.0, 0.5, 0.0],
                attitude: pose.attitude,
            };
            p.tick(now, black_box(&batches[..n]), &s, [0.0, 40.0, 2.0])
        })
    });
}

/// Loading a policy model file: parse and check (CRC-64 over 655 KB, table, names, shapes,
/// finiteness), copy, transpose.
fn bench_model_load(c: &mut Criterion) {
    let bytes =
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../fixtures/policy/policy.p2mm"))
            .unwrap();
    let mut p = Box::new(Policy::ZERO);
    c.bench_function("model_load/policy_655KB", |b| {
        b.iter(|| {
            let view = p2m_core::model::ModelView::parse(black_box(&bytes)).unwrap();
            p.load(&view).unwrap();
        })
    });
}

criterion_group!(benches, bench_policy, bench_pipeline, bench_model_load);
criterion_main!(benches);
