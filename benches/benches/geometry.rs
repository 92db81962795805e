//! Geometry benches, each beside its naive baseline (`p2m_benches`), in the same run.
//!
//!     cargo bench -p p2m-benches --bench geometry

#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use p2m_benches::*;
use p2m_core::dims::*;
use p2m_core::flow::{block_match_reference, FlowEstimator};
use p2m_core::{
    raycast, BlockMatcher, DistanceMap, FineGrid, FlowFrame, Geometry, GeometryConfig, GreyFrame,
    Nearest, PointBatch, RawFlow,
};

/// Point sets cycled through, so the branch predictor cannot learn one set's order (with a
/// single repeated set, the same code measures about twice as fast).
const SETS: usize = 16;

fn bench_raycast(c: &mut Criterion) {
    for n in [4_000usize, 20_000] {
        let sets: Vec<Vec<[f32; 3]>> =
            (0..SETS).map(|s| relative_points(1 + s as u64, n)).collect();
        let mut g = c.benchmark_group(format!("raycast/{n}"));
        g.throughput(Throughput::Elements(n as u64));
        let mut nearest = Nearest::new();
        let mut grid = FineGrid::EMPTY;
        let mut k = 0;
        g.bench_function("core", |b| {
            b.iter(|| {
                k += 1;
                raycast(black_box(&sets[k % SETS]), &mut nearest, &mut grid)
            })
        });
        g.bench_function("naive", |b| {
            b.iter(|| {
                k += 1;
                naive_raycast(black_box(&sets[k % SETS]), &mut grid)
            })
        });
        g.finish();
    }
}

fn sample_fine() -> FineGrid {
    let mut grid = FineGrid::EMPTY;
    raycast(&relative_points(2, 20_000), &mut Nearest::new(), &mut grid);
    grid
}

fn bench_pool_resize(c: &mut Criterion) {
    let fine = sample_fine();
    let mut g = c.benchmark_group("min_pool");
    g.bench_function("core", |b| b.iter(|| DistanceMap::from_fine(black_box(&fine))));
    let mut out = [0.0f32; MAP_W * MAP_H];
    g.bench_function("naive", |b| b.iter(|| naive_min_pool(black_box(&fine), &mut out)));
    g.finish();

    let mut g = c.benchmark_group("resize");
    g.bench_function("core", |b| b.iter(|| FlowFrame::from_fine(black_box(&fine))));
    let mut dst = [[0.0f32; FRAME_H]; FRAME_W];
    g.bench_function("naive", |b| {
        b.iter(|| {
            let mut grey = [[0.0f32; FINE_H]; FINE_W];
            for (gc, fc) in grey.iter_mut().zip(fine.0.iter()) {
                for (gv, d) in gc.iter_mut().zip(fc.iter()) {
                    *gv = (D_MAX_M - d) / D_MAX_M * 255.0;
                }
            }
            naive_resize(black_box(&grey), &mut dst)
        })
    });
    g.finish();
}

fn frames() -> ([GreyFrame; 3], [GreyFrame; 3]) {
    let mut a = [GreyFrame::EMPTY; 3];
    let mut b = [GreyFrame::EMPTY; 3];
    for k in 0..3 {
        let mut grid = FineGrid::EMPTY;
        raycast(&relative_points(10 + k as u64, 6_000), &mut Nearest::new(), &mut grid);
        a[k] = FlowFrame::from_fine(&grid).quantise();
        // The newer stack: the same scene turned by 3 pixels.
        for h in 0..FRAME_W {
            b[k].0[(h + 3) % FRAME_W] = a[k].0[h];
        }
    }
    (a, b)
}

fn bench_block_matching(c: &mut Criterion) {
    let (a, b) = frames();
    let mut g = c.benchmark_group("block_matching");
    let mut bm = BlockMatcher::new();
    let mut out = RawFlow::ZERO;
    g.bench_function("core", |bch| {
        bch.iter(|| bm.estimate(&[&a[0], &a[1], &a[2]], &[&b[0], &b[1], &b[2]], &mut out))
    });
    let mut disp = [[(0i8, 0i8); FRAME_H]; FRAME_W];
    g.bench_function("reference", |bch| {
        bch.iter(|| {
            block_match_reference(
                black_box(&[&a[0], &a[1], &a[2]]),
                &[&b[0], &b[1], &b[2]],
                &mut disp,
            )
        })
    });
    g.finish();
}

/// Pre-generated ticks: 4 000 new points per 20 ms tick in 96-point batches, each with the
/// pose at its own time.
struct Ticks {
    points: Vec<Vec<[f32; 3]>>,
}

const TICK_POINTS: usize = 4_000;
const BATCH: usize = 96;

impl Ticks {
    fn new(n: usize) -> Self {
        let mut rng = Rng::new(99);
        Ticks { points: (0..n).map(|_| scan_points(&mut rng, TICK_POINTS)).collect() }
    }
}

fn bench_tick(c: &mut Criterion) {
    let ticks = Ticks::new(32);
    let mut g = c.benchmark_group("geometry_tick");
    g.throughput(Throughput::Elements(TICK_POINTS as u64));
    let mut geo = Geometry::new(&GeometryConfig::DEFAULT).unwrap();
    let mut k = 0u64;
    g.bench_function(BenchmarkId::new("core", "4000pts_100ms"), |b| {
        b.iter(|| {
            k += 1;
            let now = k as i64 * TICK_US;
            let pts = &ticks.points[k as usize % ticks.points.len()];
            let mut batches = [PointBatch { time_us: 0, pose: pose_at(0), points: &[] }; 42];
            for (i, chunk) in pts.chunks(BATCH).enumerate() {
                let t = now - TICK_US + (i as i64 + 1) * TICK_US / 42;
                batches[i] = PointBatch { time_us: t, pose: pose_at(k), points: chunk };
            }
            let n = pts.chunks(BATCH).count();
            geo.tick(now, pose_at(k).position_m, black_box(&batches[..n]))
        })
    });
    let mut naive = NaiveWindow::new(100, 8 * TICK_POINTS);
    let mut k = 0u64;
    g.bench_function(BenchmarkId::new("naive", "4000pts_100ms"), |b| {
        b.iter(|| {
            k += 1;
            let now = k as i64 * TICK_US;
            let pts = &ticks.points[k as usize % ticks.points.len()];
            let batches: Vec<(i64, _, &[[f32; 3]])> =
                pts.chunks(BATCH).map(|ch| (now - TICK_US / 2, pose_at(k), ch)).collect();
            naive.tick(now, pose_at(k).position_m, black_box(&batches))
        })
    });
    g.finish();
}

criterion_group!(benches, bench_raycast, bench_pool_resize, bench_block_matching, bench_tick);
criterion_main!(benches);
