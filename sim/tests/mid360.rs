//! The Mid-360 emulation's point rate and packet timing match the spec: 200 000 points/s,
//! 96-point packets every 0.48 ms, shots 5 us apart, body-frame points.

use p2m_sim::episode::DT_NS;
use p2m_sim::lidar::*;
use p2m_sim::world::{Footprint, Motion, Obstacle, World, NO_OBJECT};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn world() -> World {
    let wall = |x: f64, y: f64, hx: f64, hy: f64| {
        Obstacle::new(Footprint::rect([hx, hy], 0.0), [0.0, 20.0], [x, y], Motion::Static)
    };
    // A 12 m square room with walls high enough to catch every shot.
    World::new(
        vec![
            wall(6.0, 0.0, 0.1, 6.0),
            wall(-6.0, 0.0, 0.1, 6.0),
            wall(0.0, 6.0, 6.0, 0.1),
            wall(0.0, -6.0, 6.0, 0.1),
        ],
        ChaCha8Rng::seed_from_u64(0),
    )
}

#[test]
fn point_rate_and_packet_timing() {
    let w = world();
    let mut scene = Scene::new();
    scene.gather(&w, [0.0, 0.0], 40.0, 0.5, 1.0);
    let mut mid = Mid360::new(Mid360Params::default());
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let level =
        SensorPose { position_m: [0.0, 0.0, 2.0], rotation: quat_matrix([1.0, 0.0, 0.0, 0.0]) };
    let mut packets = Vec::new();
    // One second, tick by tick.
    for k in 1..=50u64 {
        mid.scan_until(k * DT_NS, &scene, |_| level, &mut rng, &mut packets);
    }
    // 200 000 points in 96-point packets: 2083.33 packets, the first at 0.
    assert_eq!(packets.len(), 2084);
    let points = packets.len() * MID360_PACKET_POINTS;
    assert!((points as i64 - 200_000).abs() < MID360_PACKET_POINTS as i64);
    for (i, p) in packets.iter().enumerate() {
        assert_eq!(p.time_ns, i as u64 * 480_000, "packets every 0.48 ms");
        assert_eq!(p.interval_ns, 95 * 5_000, "shots 5 us apart");
    }
    // Every shot in a closed room returns (less the dropouts), from the sensor origin, within
    // the range noise of the true surface.
    let returned =
        packets.iter().flat_map(|p| p.object.iter()).filter(|&&o| o != NO_OBJECT).count();
    let frac = returned as f64 / points as f64;
    assert!((0.98..1.0).contains(&frac), "returns {frac}");
    for p in &packets {
        for i in 0..MID360_PACKET_POINTS {
            if p.object[i] == NO_OBJECT {
                assert_eq!(p.points[i], [0.0; 3], "no return is sent as zeros");
                continue;
            }
            let q = p.points[i].map(f64::from);
            let r = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
            let w = p.world_m[i];
            let truth = (w[0].powi(2) + w[1].powi(2) + (w[2] - 2.0).powi(2)).sqrt();
            assert!((r - truth).abs() < 0.15, "noise 2 cm sigma: {r} vs {truth}");
            assert!(r >= 0.1, "blind zone");
        }
    }
}

#[test]
fn a_tilted_vehicle_tilts_the_field_of_view() {
    let w = world();
    let mut scene = Scene::new();
    scene.gather(&w, [0.0, 0.0], 40.0, 0.5, 1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut el_range = |q: [f64; 4]| {
        let mut mid = Mid360::new(Mid360Params {
            range_noise_m: 0.0,
            dropout: 0.0,
            ..Mid360Params::default()
        });
        let pose = SensorPose { position_m: [0.0, 0.0, 2.0], rotation: quat_matrix(q) };
        let mut pk = Vec::new();
        mid.scan_until(100_000_000, &scene, |_| pose, &mut rng, &mut pk);
        let mut lo = f64::INFINITY;
        for p in &pk {
            for i in 0..MID360_PACKET_POINTS {
                if p.object[i] != NO_OBJECT {
                    let d = p.world_m[i];
                    let v = [d[0], d[1], d[2] - 2.0];
                    lo = lo.min((v[2] / (v[0].hypot(v[1]))).atan().to_degrees());
                }
            }
        }
        lo
    };
    let level = el_range([1.0, 0.0, 0.0, 0.0]);
    assert!((level + 7.0).abs() < 0.5, "lowest world elevation when level: {level}");
    // Pitched 20 degrees nose down: the lowest ray now looks 27 degrees down.
    let h = 10f64.to_radians();
    let pitched = el_range([h.cos(), 0.0, h.sin(), 0.0]);
    assert!((pitched + 27.0).abs() < 1.0, "{pitched}");
}
