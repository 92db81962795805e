//! The simulator's training step (grid caster, 40 moving obstacles, rewards), envs stepped
//! in parallel on every core, beside the same step with the reference scan (every ray
//! against every obstacle).
//!
//! Throughput is in environment steps per second (criterion's "elements").

#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use p2m_sim::env::GridEnv;
use p2m_sim::lidar::grid_scan_reference;
use p2m_sim::reward::DobsConvention;
use p2m_sim::scenario::builtin;

const ENVS: usize = 64;
const STEPS: usize = 10;

fn envs() -> Vec<GridEnv> {
    let scn = builtin("training").expect("shipped scenario");
    (0..ENVS as u64).map(|s| GridEnv::new(&scn, s, DobsConvention::Paper)).collect()
}

fn threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn step_all(envs: &mut [GridEnv], reference: bool) {
    let per = envs.len().div_ceil(threads());
    std::thread::scope(|s| {
        for chunk in envs.chunks_mut(per) {
            s.spawn(move || {
                for e in chunk {
                    for _ in 0..STEPS {
                        // A gentle push towards the goal; terminations are ignored (the cost
                        // of a step does not depend on them).
                        let g = [e.goal[0] - e.vehicle.p[0], e.goal[1] - e.vehicle.p[1]];
                        let n = g[0].hypot(g[1]).max(1e-6);
                        let step = e.step([g[0] / n, g[1] / n, 0.0]);
                        std::hint::black_box(step);
                        if reference {
                            std::hint::black_box(grid_scan_reference(&e.world, e.vehicle.p));
                        }
                    }
                }
            });
        }
    });
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("sim_step");
    g.throughput(Throughput::Elements((ENVS * STEPS) as u64));
    g.sample_size(20);
    let mut e = envs();
    g.bench_function(BenchmarkId::new("grid_caster", format!("{} threads", threads())), |b| {
        b.iter(|| step_all(&mut e, false))
    });
    let mut e = envs();
    g.bench_function(
        BenchmarkId::new("grid_caster_plus_reference_scan", format!("{} threads", threads())),
        |b| b.iter(|| step_all(&mut e, true)),
    );
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
