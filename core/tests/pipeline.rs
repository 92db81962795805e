//! The whole tick: configuration, the policy command, and the safe command on every kind of
//! stale or bad input.

mod common;

use p2m_core::dims::TICK_US;
use p2m_core::flow::FlowEstimator;
use p2m_core::nn::{Policy, PolicyWeights};
use p2m_core::pipeline::{brake, BRAKE_LIMIT_M_S2};
use p2m_core::qflow::QFlow;
use p2m_core::{BlockMatcher, GeometryConfig, Pipeline, PointBatch, Pose, Quat, VehicleState};

fn model_bytes(w: &PolicyWeights) -> Vec<u8> {
    let mut buf = vec![0u8; w.file_len()];
    w.encode(&mut buf).unwrap();
    buf
}

fn points() -> Vec<[f32; 3]> {
    (0..600)
        .map(|i| {
            let a = i as f32 * 0.37;
            let r = 2.0 + (i % 7) as f32;
            [r * a.cos(), r * a.sin(), 0.2 * ((i % 5) as f32 - 2.0)]
        })
        .collect()
}

fn state(t: i64, v: [f32; 3]) -> VehicleState {
    VehicleState {
        time_us: t,
        position_m: [0.0, 0.0, 2.0],
        velocity_m_s: v,
        attitude: Quat::IDENTITY,
    }
}

/// Runs `f` on a thread with room for the 1.5 MB pipeline built in place.
fn big_stack(f: impl FnOnce() + Send + 'static) {
    std::thread::Builder::new().stack_size(64 << 20).spawn(f).unwrap().join().unwrap();
}

#[test]
fn commands_come_from_the_policy_only_when_everything_is_fresh() {
    big_stack(|| {
        let w = common::policy_weights(&common::policy_dir());
        let bytes = model_bytes(&w);
        let mut p = Box::new(Pipeline::blank(BlockMatcher::new()));
        let pts = points();
        let goal = [0.0, 30.0, 2.0];
        let batch = |t| PointBatch {
            time_us: t,
            pose: Pose { position_m: [0.0, 0.0, 2.0], attitude: Quat::IDENTITY },
            points: &pts,
        };

        // Unconfigured: brake.
        let c = p.tick(0, &[batch(0)], &state(0, [1.0, 0.0, 0.0]), goal);
        assert!(c.status.not_configured && !c.status.policy_command);
        assert_eq!(c.accel_m_s2, brake(&[1.0, 0.0, 0.0]));

        // A damaged model is refused, naming the problem.
        let mut bad = bytes.clone();
        bad[500] ^= 4;
        let e = p.configure(&GeometryConfig::DEFAULT, &bad).unwrap_err();
        assert!(e.to_string().contains("checksum"), "{e}");
        assert!(p.configure(&GeometryConfig::DEFAULT, &bytes[..100]).is_err());
        p.configure(&GeometryConfig::DEFAULT, &bytes).unwrap();

        // Fresh inputs: the policy's command, equal to a forward pass on the same inputs.
        let mut check = Box::new(Policy::ZERO);
        Policy::prepare(&w, &mut check);
        let mut t = 0;
        let mut last = [0.0f32; 3];
        for k in 0..40 {
            t = k * TICK_US;
            let s = state(t, [0.5, 1.0, 0.0]);
            let c = p.tick(t, &[batch(t)], &s, goal);
            assert!(c.status.policy_command, "tick {k}: {:?}", c.status);
            let obs =
                [0.0, 1.0, 0.0, 0.1, 0.2, 0.0, last[0] / 10.0, last[1] / 10.0, last[2] / 10.0];
            assert_eq!(p.state_input(), &obs);
            let want = check.forward(p.lidar(), &obs);
            assert_eq!(c.accel_m_s2, want);
            last = c.accel_m_s2;
            // Every fifth tick a supervisor sends something else: the next tick's last
            // action is what was sent; a NaN override is ignored.
            if k % 5 == 4 {
                last = [1.0, -2.0, 0.5];
                p.commanded(last);
                p.commanded([f32::NAN, 0.0, 0.0]);
            }
        }

        // Stale state: brake, flagged.
        t += TICK_US;
        let c = p.tick(t, &[batch(t)], &state(t - 150_000, [2.0, 0.0, 0.0]), goal);
        assert!(c.status.state_stale && !c.status.policy_command);
        assert_eq!(c.accel_m_s2, [-4.0, 0.0, 0.0]);
        // A state from the future is stale too.
        let c = p.tick(t, &[batch(t)], &state(t + 50_000, [0.0; 3]), goal);
        assert!(c.status.state_stale);

        // NaN velocity: bad state, zero command.
        t += TICK_US;
        let c = p.tick(t, &[batch(t)], &state(t, [f32::NAN, 0.0, 0.0]), goal);
        assert!(c.status.state_bad && c.accel_m_s2 == [0.0; 3]);

        // LiDAR silent for more than 100 ms: brake, clamped.
        let mut c = p.tick(t, &[], &state(t, [0.0; 3]), goal);
        for _ in 0..6 {
            t += TICK_US;
            c = p.tick(t, &[], &state(t, [10.0, 0.0, 0.0]), goal);
        }
        assert!(c.status.lidar_stale && !c.status.policy_command);
        assert!((c.accel_m_s2[0] + BRAKE_LIMIT_M_S2).abs() < 1e-6);

        // A NaN goal.
        t += TICK_US;
        let c = p.tick(t, &[batch(t)], &state(t, [0.0; 3]), [f32::NAN, 0.0, 0.0]);
        assert!(c.status.goal_bad && !c.status.policy_command);
        assert!(p.counters().safe_commands >= 6);
    });
}

#[test]
fn an_out_of_range_output_never_leaves_the_tick() {
    big_stack(|| {
        let mut w = common::policy_weights(&common::policy_dir());
        w.actor_b = [100.0, 0.0, 0.0];
        let mut p = Box::new(Pipeline::blank(BlockMatcher::new()));
        p.configure(&GeometryConfig::DEFAULT, &model_bytes(&w)).unwrap();
        let pts = points();
        let b = [PointBatch {
            time_us: 0,
            pose: Pose { position_m: [0.0, 0.0, 2.0], attitude: Quat::IDENTITY },
            points: &pts,
        }];
        let c = p.tick(0, &b, &state(0, [1.0, 0.0, 0.0]), [0.0, 10.0, 2.0]);
        assert!(c.status.output_bad && !c.status.policy_command);
        assert_eq!(c.accel_m_s2, brake(&[1.0, 0.0, 0.0]));
        assert_eq!(p.counters().output_bad, 1);
    });
}

/// Stack used by a tick, measured by running ticks on a thread whose whole stack is 32 KiB
/// (Linux's minimum is 16 KiB): an overflow would abort the test binary. The pipeline itself
/// lives on the heap. With either flow stage: block matching and the shipped int8 network.
fn ticks_in_32_kib<E: FlowEstimator + Send + 'static>(make: impl FnOnce() -> E + Send + 'static) {
    let w = common::policy_weights(&common::policy_dir());
    let bytes = model_bytes(&w);
    let mut p = std::thread::Builder::new()
        .stack_size(64 << 20)
        .spawn(move || {
            let mut p = Box::new(Pipeline::blank(make()));
            p.configure(&GeometryConfig::DEFAULT, &bytes).unwrap();
            p
        })
        .unwrap()
        .join()
        .unwrap();
    let pts = points();
    let done = std::thread::Builder::new()
        .stack_size(32 * 1024)
        .spawn(move || {
            let mut ok = 0;
            for k in 0..30 {
                let t = k * TICK_US;
                let pose = Pose { position_m: [0.0, 0.0, 2.0], attitude: Quat::IDENTITY };
                let b = [PointBatch { time_us: t, pose, points: &pts }];
                let c = p.tick(t, &b, &state(t, [0.3, 0.0, 0.0]), [0.0, 20.0, 2.0]);
                ok += c.status.policy_command as u32;
            }
            ok
        })
        .unwrap()
        .join()
        .unwrap();
    assert_eq!(done, 30);
}

#[test]
fn a_tick_fits_in_a_32_kib_stack() {
    ticks_in_32_kib(BlockMatcher::new);
}

#[test]
fn a_tick_with_the_int8_flow_network_fits_in_a_32_kib_stack() {
    let model = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/flow.p2mm"))
        .expect("models/flow.p2mm");
    ticks_in_32_kib(move || {
        let mut net = QFlow::ZERO;
        net.load(&model).expect("the shipped flow model loads");
        net
    });
}

/// A range-flow policy (4 x 36 x 6, declared by its file) behind the range-flow network:
/// the tick feeds the network's range change as the fourth channel, and the command is the
/// policy's on exactly that input. The paper-layout policy behind the same network never
/// reads it.
#[test]
fn a_range_flow_policy_reads_the_range_change_channel() {
    let model = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/flow-range.p2mm"))
        .expect("models/flow-range.p2mm");
    big_stack(move || {
        use p2m_core::nn::ObsLayout;
        let dir = common::policy_fixture_dir("policy-range");
        let w = common::policy_weights_of(&dir, ObsLayout::RangeFlow);
        let mut net = QFlow::ZERO;
        net.load(&model).unwrap();
        let mut p = Box::new(Pipeline::blank(net));
        p.configure(&GeometryConfig::DEFAULT, &model_bytes(&w)).unwrap();
        assert_eq!(p.obs_layout(), ObsLayout::RangeFlow);
        let mut check = Box::new(Policy::ZERO);
        Policy::prepare(&w, &mut check);
        assert_eq!(check.layout(), ObsLayout::RangeFlow);
        let pts = points();
        let mut moving = 0;
        for k in 0..60i64 {
            let t = k * TICK_US;
            // The drone moves along y, so the range of every point changes.
            let pos = [0.0, 0.04 * k as f32, 2.0];
            let pose = Pose { position_m: pos, attitude: Quat::IDENTITY };
            let b = [PointBatch { time_us: t, pose, points: &pts }];
            let s = VehicleState { position_m: pos, ..state(t, [0.0, 2.0, 0.0]) };
            let c = p.tick(t, &b, &s, [0.0, 30.0, 2.0]);
            assert!(c.status.policy_command, "tick {k}: {:?}", c.status);
            assert_eq!(p.lidar()[3], p.flow().point_flow().0[2], "tick {k}");
            moving += p.lidar()[3].as_flattened().iter().any(|v| *v != 0.0) as u32;
            assert_eq!(c.accel_m_s2, check.forward(p.lidar(), p.state_input()), "tick {k}");
        }
        assert!(moving > 20, "the range channel was zero on {} ticks of 60", 60 - moving);
    });
}

#[test]
fn a_tick_with_motion_by_association_fits_in_a_32_kib_stack() {
    ticks_in_32_kib(|| p2m_core::Associator::DEFAULT);
}

/// Motion by association behind a range-flow policy: the pipeline shows the associator each
/// tick's fine grid and position, and the fourth channel is the change of range of a static
/// scene as the drone flies through it (nearing ahead, receding behind), with no network.
#[test]
fn motion_by_association_feeds_a_range_flow_policy() {
    big_stack(move || {
        use p2m_core::dims::{FLOW_SCALE_RANGE_M, MAP_W};
        use p2m_core::nn::ObsLayout;
        let dir = common::policy_fixture_dir("policy-range");
        let w = common::policy_weights_of(&dir, ObsLayout::RangeFlow);
        let mut p = Box::new(Pipeline::blank(p2m_core::Associator::DEFAULT));
        p.configure(&GeometryConfig::DEFAULT, &model_bytes(&w)).unwrap();
        assert_eq!(p.obs_layout(), ObsLayout::RangeFlow);
        // A static scene of columns around the start; the drone flies along +y at 2 m/s.
        let world: Vec<[f32; 3]> = points().iter().map(|q| [q[0], q[1], q[2] + 2.0]).collect();
        let mut rel = vec![[0.0f32; 3]; world.len()];
        for k in 0..40i64 {
            let t = k * TICK_US;
            let pos = [0.0, 0.04 * k as f32, 2.0];
            for (r, q) in rel.iter_mut().zip(&world) {
                *r = [q[0] - pos[0], q[1] - pos[1], q[2] - pos[2]];
            }
            let pose = Pose { position_m: pos, attitude: Quat::IDENTITY };
            let b = [PointBatch { time_us: t, pose, points: &rel }];
            let s = VehicleState { position_m: pos, ..state(t, [0.0, 2.0, 0.0]) };
            let c = p.tick(t, &b, &s, [0.0, 30.0, 2.0]);
            assert!(c.status.policy_command, "tick {k}: {:?}", c.status);
        }
        // 2 m/s over the pair's 0.5 s is 1 m: -1 / 2.5 ahead (azimuth 90 degrees, sector
        // 9), +1 / 2.5 behind (sector 27), where the sector sees a column (less in the rows
        // that see a column's point well above or below the drone: cos of the elevation).
        let want = 2.0 * 0.5 / FLOW_SCALE_RANGE_M;
        let ch = &p.lidar()[3];
        let seen = |i: usize| {
            let mut v = ch[i].iter().copied().filter(|v| *v != 0.0).collect::<Vec<_>>();
            v.sort_by(f32::total_cmp);
            v
        };
        let (ahead, behind) = (seen(MAP_W / 4), seen(3 * MAP_W / 4));
        assert!(!ahead.is_empty() && !behind.is_empty(), "{ch:?}");
        assert!((ahead[ahead.len() / 2] + want).abs() < 0.05, "ahead {ahead:?}");
        assert!((behind[behind.len() / 2] - want).abs() < 0.05, "behind {behind:?}");
        assert!(ahead.iter().all(|v| (-want - 0.05..0.0).contains(v)), "ahead {ahead:?}");
        assert!(behind.iter().all(|v| (0.0..want + 0.05).contains(v)), "behind {behind:?}");
    });
}
