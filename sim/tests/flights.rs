//! Flights are deterministic, and a policy flies through the real core pipeline on the
//! emulated Mid-360.

use p2m_core::pipeline::FLAG_POLICY_COMMAND;
use p2m_sim::episode::{fly, Controller, Hover, Outcome};
use p2m_sim::expert::Expert;
use p2m_sim::policy::PolicyController;
use p2m_sim::scenario::builtin;

fn fixture_policy() -> Vec<u8> {
    let p = concat!(env!("CARGO_MANIFEST_DIR"), "/../fixtures/policy/policy.p2mm");
    std::fs::read(p).expect("fixtures/policy/policy.p2mm")
}

#[test]
fn the_same_seed_flies_the_same_flight_bit_for_bit() {
    let scn = builtin("t1-13d13s").unwrap();
    let a = fly(&scn, 11, &mut Expert::default(), true);
    let b = fly(&scn, 11, &mut Expert::default(), true);
    assert_eq!(a.trace, b.trace, "paths and obstacle traces");
    assert_eq!(serde_json::to_string(&a).unwrap(), serde_json::to_string(&b).unwrap());
    let c = fly(&scn, 12, &mut Expert::default(), true);
    assert_ne!(a.trace, c.trace, "another seed, another flight");
}

#[test]
fn a_policy_flies_through_the_core_pipeline_on_the_mid360() {
    let mut scn = builtin("t1-7d7s").unwrap();
    scn.max_steps = 100;
    let model = fixture_policy();
    let mut ctrl = PolicyController::new("fixture", &model, &scn.lidar).unwrap();
    let a = fly(&scn, 3, &mut ctrl, true);
    let c = *ctrl.counters();
    // One pipeline tick per control tick; the trace also holds the final state when the
    // flight ended before the step limit.
    let n = a.trace.as_ref().unwrap().drone.len();
    let expect = if a.outcome == Outcome::Timeout { n } else { n - 1 };
    assert_eq!(c.ticks as usize, expect, "{:?}", a.outcome);
    assert!(c.ticks > 20, "the random fixture policy flies for a while: {}", c.ticks);
    // The first tick has no points yet (the sensor's first packets arrive with the second);
    // after that every tick is a policy command.
    assert_eq!(c.lidar_stale, 1, "{c:?}");
    assert_eq!(c.safe_commands, 1, "{c:?}");
    assert!(ctrl.last_flags() & FLAG_POLICY_COMMAND != 0);
    // The pipeline saw the world: some cell of the distance map is occupied (the side walls
    // are within 5 m).
    let occupied =
        ctrl.pipeline().geometry().distance_map().0.iter().flatten().filter(|&&v| v > 0.0).count();
    assert!(occupied > 5, "occupied cells: {occupied}");
    let mut again = PolicyController::new("fixture", &model, &scn.lidar).unwrap();
    let b = fly(&scn, 3, &mut again, true);
    assert_eq!(a.trace, b.trace, "the Mid-360, the pipeline and the policy are deterministic too");
}

#[test]
fn hovering_times_out_without_collision() {
    let mut scn = builtin("t1-44s").unwrap();
    scn.max_steps = 200;
    let mut h = Hover;
    assert!(!h.needs_lidar());
    let f = fly(&scn, 1, &mut h, false);
    assert_eq!(f.outcome, Outcome::Timeout);
    assert!(f.path_length_m < 1e-9);
}
