//! Arbitrary batches, poses, positions and times through the geometry tick and the flow
//! stage: no panic, outputs in their ranges.
#![no_main]

use libfuzzer_sys::fuzz_target;
use p2m_core::{BlockMatcher, FlowStage, Geometry, GeometryConfig, PointBatch, Pose, Quat};

fn f(b: &[u8], o: usize) -> f32 {
    f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}

fuzz_target!(|data: &[u8]| {
    let mut geo = Box::new(Geometry::new(&GeometryConfig::DEFAULT).unwrap());
    let mut flow = Box::new(FlowStage::new(BlockMatcher::new()));
    // Each tick: 8 bytes time, 12 position, 16 attitude, then up to 16 points.
    for tick in data.chunks(36 + 16 * 12) {
        if tick.len() < 36 {
            break;
        }
        let t = i64::from_le_bytes(tick[..8].try_into().unwrap()) % 10_000_000_000;
        let pos = [f(tick, 8), f(tick, 12), f(tick, 16)];
        let q = Quat { w: f(tick, 20), x: f(tick, 24), y: f(tick, 28), z: f(tick, 32) };
        let pts: Vec<[f32; 3]> =
            tick[36..].chunks_exact(12).map(|c| [f(c, 0), f(c, 4), f(c, 8)]).collect();
        let b =
            [PointBatch { time_us: t, pose: Pose { position_m: pos, attitude: q }, points: &pts }];
        let rep = geo.tick(t, pos, &b);
        assert!(rep.points_kept <= pts.len() as u32);
        assert!(geo.fine().0.iter().flatten().all(|d| (0.0..=10.0).contains(d)));
        assert!(geo.distance_map().0.iter().flatten().all(|v| (0.0..=1.0).contains(v)));
        let pf = flow.tick(geo.flow_frame());
        assert!(pf.0.iter().flatten().flatten().all(|v| v.is_finite()));
    }
});
