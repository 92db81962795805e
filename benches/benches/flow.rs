//! The flow stage's estimators per tick, in the same run: the shipped int8 network
//! (`models/flow.p2mm`) in its steady state (a sliding queue, so image0's features come from
//! the cache) on the family of kernels a flight would pick (`int8_network_cached`) and on
//! every family this CPU has (`int8_network_cached_<family>`), the same network without the
//! cache and with the reference kernels, the range-flow network (`models/flow-range.p2mm`,
//! a third output: `int8_range_network_cached`), and the peers: core block matching and the
//! float twin (`models/flow.onnx`) through tract-onnx; and motion by association
//! (`p2m_core::assoc`, `association`: each tick's fine grid and position observed, then the
//! estimate), which reads no frames.
//!
//!     cargo bench -p p2m-benches --bench flow

#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{criterion_group, criterion_main, Criterion};
use p2m_core::assoc::{AssocConfig, Associator};
use p2m_core::dims::{FINE_H, FINE_W, FRAME_QUEUE_LEN};
use p2m_core::flow::{BlockMatcher, FlowEstimator, RawFlow};
use p2m_core::image::{FineGrid, GreyFrame};
use p2m_core::qflow::{Kernels, QFlow};
use p2m_tract::flow::TractFlow;

/// A sequence of textured frames drifting in azimuth.
fn frames(n: usize) -> Vec<GreyFrame> {
    let mut x = 0x9e37_79b9u32;
    let mut tex = [[0u8; 16]; 96];
    for v in tex.as_flattened_mut() {
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        *v = if x.is_multiple_of(4) { 0 } else { (x >> 8) as u8 };
    }
    (0..n)
        .map(|k| {
            let mut g = GreyFrame::EMPTY;
            for a in 0..96 {
                g.0[a] = tex[(a + k / 3) % 96];
            }
            g
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    // What std detects on aarch64 (the dot-product family), as the shell tells the core.
    #[cfg(target_arch = "aarch64")]
    if std::arch::is_aarch64_feature_detected!("dotprod") {
        // SAFETY: std asked the operating system.
        #[allow(unsafe_code)]
        unsafe {
            p2m_core::qflow::declare_dotprod()
        }
    }
    let model = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/flow.p2mm"))
        .expect("models/flow.p2mm");
    let seq = frames(FRAME_QUEUE_LEN + 400);
    let mut g = c.benchmark_group("flow_stage_tick");
    let mut net = Box::new(QFlow::ZERO);
    net.load(&model).expect("a valid model");
    let avail: Vec<Kernels> = Kernels::ALL.into_iter().filter(|k| k.available()).collect();
    eprintln!("flow kernels: {} chosen; on this CPU: {avail:?}", net.kernels());
    let mut out = RawFlow::ZERO;
    let mut t = 0usize;
    let n = FRAME_QUEUE_LEN;
    g.bench_function("int8_network_cached", |b| {
        b.iter(|| {
            let q = &seq[t % 400..t % 400 + n];
            t += 1;
            net.estimate(&[&q[0], &q[1], &q[2]], &[&q[n - 3], &q[n - 2], &q[n - 1]], &mut out);
        })
    });
    for k in avail {
        let mut fam = Box::new(QFlow::ZERO);
        fam.select(k).expect("an available family");
        fam.load(&model).expect("a valid model");
        g.bench_function(format!("int8_network_cached_{}", k.name()), |b| {
            b.iter(|| {
                let q = &seq[t % 400..t % 400 + n];
                t += 1;
                fam.estimate(&[&q[0], &q[1], &q[2]], &[&q[n - 3], &q[n - 2], &q[n - 1]], &mut out);
            })
        });
    }
    let range = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/flow-range.p2mm"))
        .expect("models/flow-range.p2mm");
    let mut rnet = Box::new(QFlow::ZERO);
    rnet.select(net.kernels()).expect("the family the paper-form network runs");
    rnet.load(&range).expect("a valid model");
    g.bench_function("int8_range_network_cached", |b| {
        b.iter(|| {
            let q = &seq[t % 400..t % 400 + n];
            t += 1;
            rnet.estimate(&[&q[0], &q[1], &q[2]], &[&q[n - 3], &q[n - 2], &q[n - 1]], &mut out);
        })
    });
    g.bench_function("int8_network_uncached", |b| {
        b.iter(|| {
            let q = &seq[t % 400..t % 400 + n];
            t += 1;
            net.run_uncached(&[&q[0], &q[1], &q[2]], &[&q[n - 3], &q[n - 2], &q[n - 1]]);
        })
    });
    g.bench_function("int8_network_reference_kernels", |b| {
        b.iter(|| {
            let q = &seq[t % 400..t % 400 + n];
            t += 1;
            net.run_reference(&[&q[0], &q[1], &q[2]], &[&q[n - 3], &q[n - 2], &q[n - 1]]);
        })
    });
    let mut bm = BlockMatcher::new();
    g.bench_function("block_matching", |b| {
        b.iter(|| {
            let q = &seq[t % 400..t % 400 + n];
            t += 1;
            bm.estimate(&[&q[0], &q[1], &q[2]], &[&q[n - 3], &q[n - 2], &q[n - 1]], &mut out);
        })
    });
    // Fine grids of a textured scene drifting in azimuth (three in four cells hit, 1-9 m),
    // seen from a drone flying 2 m/s.
    let grids: Vec<FineGrid> = (0..400)
        .map(|k| {
            let mut g = FineGrid::EMPTY;
            for h in 0..FINE_W {
                for v in 0..FINE_H {
                    let x = ((h + k / 3) * 2_654_435_761 + v * 40_503) % 1_000;
                    if x % 4 != 0 {
                        g.0[h][v] = 1.0 + (x % 800) as f32 / 100.0;
                    }
                }
            }
            g
        })
        .collect();
    // The nearest matches, then with each compact surface moved as one body (`Motion::Rigid`,
    // both grids segmented every tick; the shipped policy's stage is the same over 7 ticks
    // in place of 10, the same work a tick).
    for (name, cfg) in
        [("association", AssocConfig::DEFAULT), ("association_rigid", AssocConfig::RIGID)]
    {
        let mut assoc = Box::new(Associator::new(cfg).expect("a valid config"));
        g.bench_function(name, |b| {
            b.iter(|| {
                let k = t % 400;
                t += 1;
                assoc.observe(&grids[k], [0.04 * k as f32, 0.0, 2.0]);
                let q = &seq[k..k + n];
                let (i0, i1) = (&[&q[0], &q[1], &q[2]], &[&q[n - 3], &q[n - 2], &q[n - 1]]);
                assoc.estimate(i0, i1, &mut out);
            })
        });
    }
    let onnx = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/flow.onnx"))
        .expect("models/flow.onnx");
    let mut float = TractFlow::load(&onnx).expect("a valid ONNX flow model");
    g.bench_function("tract_onnx_float", |b| {
        b.iter(|| {
            let q = &seq[t % 400..t % 400 + n];
            t += 1;
            float.estimate(&[&q[0], &q[1], &q[2]], &[&q[n - 3], &q[n - 2], &q[n - 1]], &mut out);
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
