//! Arbitrary batches, poses, positions and times through the geometry tick and the flow
//! stage: no panic, outputs in their ranges.
//!
//! The input is cheap to run: at most [`TICKS`] ticks, the flow stage on the last one, the
//! geometry and the flow stage reset instead of rebuilt, and the block matcher (most of a
//! run's time under the fuzzer's instrumentation: the old shape, every tick through it,
//! made about 320 runs/s) only where the first tick's format byte asks for it (bit 1);
//! otherwise the stage runs its queue and mean on no flow. Each tick: 8 bytes time, 12
//! position, 16 attitude, 1 byte format, then points: with format bit 0 clear, 6-byte points
//! (i16 x, y, z in cm: anywhere within 327 m, most in the grid's range), with it set raw f32
//! triples (NaN, infinities, absurd values).
#![no_main]

use std::cell::RefCell;

use libfuzzer_sys::fuzz_target;
use p2m_core::{BlockMatcher, FlowStage, Geometry, GeometryConfig, NoFlow, PointBatch, Pose, Quat};

/// Ticks per input at most.
const TICKS: usize = 4;
/// Points per tick at most.
const POINTS: usize = 96;

fn f(b: &[u8], o: usize) -> f32 {
    f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}

thread_local! {
    #[allow(clippy::type_complexity)]
    static STAGES: RefCell<(Box<Geometry>, Box<FlowStage<BlockMatcher>>, Box<FlowStage<NoFlow>>)> =
        RefCell::new((
            Box::new(Geometry::new(&GeometryConfig::DEFAULT).unwrap()),
            Box::new(FlowStage::new(BlockMatcher::new())),
            Box::new(FlowStage::new(NoFlow)),
        ));
}

fuzz_target!(|data: &[u8]| {
    STAGES.with_borrow_mut(|(geo, matcher, none)| {
        geo.reset();
        matcher.reset();
        none.reset();
        let block_matching = data.get(36).is_some_and(|f| f & 2 != 0);
        let mut rest = data;
        for tick in 0..TICKS {
            if rest.len() < 37 {
                break;
            }
            let (head, tail) = rest.split_at(37);
            let t = i64::from_le_bytes(head[..8].try_into().unwrap()) % 10_000_000_000;
            let pos = [f(head, 8), f(head, 12), f(head, 16)];
            let q = Quat { w: f(head, 20), x: f(head, 24), y: f(head, 28), z: f(head, 32) };
            let raw = head[36] & 1 == 1;
            let size = if raw { 12 } else { 6 };
            let n = (tail.len() / size).min(POINTS);
            let (pts, next) = tail.split_at(n * size);
            rest = next;
            let pts: Vec<[f32; 3]> = if raw {
                pts.chunks_exact(12).map(|c| [f(c, 0), f(c, 4), f(c, 8)]).collect()
            } else {
                let cm =
                    |c: &[u8], o: usize| f32::from(i16::from_le_bytes([c[o], c[o + 1]])) * 0.01;
                pts.chunks_exact(6).map(|c| [cm(c, 0), cm(c, 2), cm(c, 4)]).collect()
            };
            let b = [PointBatch {
                time_us: t,
                pose: Pose { position_m: pos, attitude: q },
                points: &pts,
            }];
            let rep = geo.tick(t, pos, &b);
            assert!(rep.points_kept <= pts.len() as u32);
            assert!(geo.fine().0.iter().flatten().all(|d| (0.0..=10.0).contains(d)));
            assert!(geo.distance_map().0.iter().flatten().all(|v| (0.0..=1.0).contains(v)));
            if tick + 1 == TICKS || rest.len() < 37 {
                let pf = if block_matching {
                    matcher.tick(geo.flow_frame())
                } else {
                    none.tick(geo.flow_frame())
                };
                assert!(pf.0.iter().flatten().flatten().all(|v| v.is_finite()));
            }
        }
    });
});
