//! Zero allocations per tick, proved with a counting global allocator over 1 000 ticks of
//! the geometry and the flow stage at the Mid-360's rate. (The core has no `alloc` at all;
//! this checks that nothing sneaks one in through a dependency.)

#![allow(unsafe_code)] // a GlobalAlloc impl is unsafe by definition

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use p2m_core::dims::TICK_US;
use p2m_core::{
    BlockMatcher, FlowStage, Geometry, GeometryConfig, Pipeline, PointBatch, Pose, Quat,
    VehicleState,
};

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn ticks_do_not_allocate() {
    // One test function, so nothing else allocates while the counter runs. The pipeline is
    // built in place on a thread with a large stack.
    std::thread::Builder::new()
        .stack_size(64 << 20)
        .spawn(|| {
            geometry_and_flow();
            whole_pipeline();
            int8_flow_stage();
        })
        .unwrap()
        .join()
        .unwrap();
}

fn whole_pipeline() {
    let model =
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../fixtures/policy/policy.p2mm"))
            .unwrap();
    let mut p = Box::new(Pipeline::blank(BlockMatcher::new()));
    p.configure(&GeometryConfig::DEFAULT, &model).unwrap();
    let pts: Vec<[f32; 3]> = (0..4_000)
        .map(|i| {
            let a = i as f32 * 0.0157;
            let r = 1.0 + (i % 89) as f32 * 0.1;
            [r * a.cos(), r * a.sin(), ((i % 13) as f32 - 6.0) * 0.1]
        })
        .collect();
    let mut batches = Vec::with_capacity(42);
    let before = ALLOCS.load(Ordering::SeqCst);
    let mut policy_ticks = 0;
    for k in 1..=1_000i64 {
        batches.clear();
        let now = k * TICK_US;
        let pose = Pose { position_m: [0.0, 0.01 * k as f32, 2.0], attitude: Quat::IDENTITY };
        for c in pts.chunks(96) {
            batches.push(PointBatch { time_us: now, pose, points: c });
        }
        let s = VehicleState {
            time_us: now,
            position_m: pose.position_m,
            velocity_m_s: [0.0, 0.5, 0.0],
            attitude: Quat::IDENTITY,
        };
        let c = p.tick(now, &batches, &s, [0.0, 40.0, 2.0]);
        policy_ticks += c.status.policy_command as u32;
    }
    let during = ALLOCS.load(Ordering::SeqCst) - before;
    assert_eq!(during, 0, "{during} allocations in 1 000 pipeline ticks");
    assert!(policy_ticks > 900, "{policy_ticks}");
}

fn int8_flow_stage() {
    use p2m_core::qflow::Kernels;
    #[cfg(target_arch = "aarch64")]
    if std::arch::is_aarch64_feature_detected!("dotprod") {
        // SAFETY: std asked the operating system.
        unsafe { p2m_core::qflow::declare_dotprod() }
    }
    for k in Kernels::ALL.into_iter().filter(|k| k.available()) {
        // The paper-form network and the range-flow one (three outputs).
        for fixture in ["flow", "flow-range"] {
            int8_flow_stage_on(k, fixture);
        }
    }
}

fn int8_flow_stage_on(k: p2m_core::qflow::Kernels, fixture: &str) {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../fixtures/");
    let model = std::fs::read(format!("{dir}{fixture}/model.p2mm")).unwrap();
    let mut net = Box::new(p2m_core::qflow::QFlow::ZERO);
    net.select(k).unwrap();
    net.load(&model).unwrap();
    let mut stage = Box::new(FlowStage::new(*net));
    let mut frame = p2m_core::FlowFrame::EMPTY;
    let before = ALLOCS.load(Ordering::SeqCst);
    for k in 0..200usize {
        for (a, col) in frame.0.iter_mut().enumerate() {
            for (e, v) in col.iter_mut().enumerate() {
                *v = (((a + k) * 7 + e * 13) % 251) as f32;
            }
        }
        stage.tick(&frame);
    }
    let during = ALLOCS.load(Ordering::SeqCst) - before;
    assert_eq!(during, 0, "{k}, {fixture}: {during} allocations in 200 int8 flow-stage ticks");
    assert!(stage.estimator().reused > 150, "the cache works: {}", stage.estimator().reused);
}

fn geometry_and_flow() {
    // Inputs prepared up front: 4 000 points per tick in 96-point batches, bad ones included.
    let mut pts = Vec::with_capacity(4_000);
    let mut s = 1u32;
    for i in 0..4_000 {
        s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        let a = (s >> 8) as f32 / (1u32 << 24) as f32 * std::f32::consts::TAU;
        let r = 0.5 + (i % 97) as f32 * 0.12;
        let z = ((i % 23) as f32 - 8.0) * 0.15;
        pts.push(if i % 500 == 0 { [f32::NAN, 0.0, 0.0] } else { [r * a.cos(), r * a.sin(), z] });
    }
    let mut geo = Box::new(Geometry::new(&GeometryConfig::DEFAULT).unwrap());
    let mut flow = Box::new(FlowStage::new(BlockMatcher::new()));
    let mut assoc = Box::new(FlowStage::new(p2m_core::Associator::DEFAULT));
    let mut batches = Vec::with_capacity(42);
    let before = ALLOCS.load(Ordering::SeqCst);
    for k in 1..=1_000i64 {
        batches.clear();
        let now = k * TICK_US;
        let yaw = k as f32 * 0.01;
        let pose = Pose {
            position_m: [0.01 * k as f32, 0.0, 2.0],
            attitude: Quat { w: (yaw / 2.0).cos(), x: 0.0, y: 0.0, z: (yaw / 2.0).sin() },
        };
        for (i, c) in pts.chunks(96).enumerate() {
            batches.push(PointBatch { time_us: now - TICK_US + i as i64 * 400, pose, points: c });
        }
        let rep = geo.tick(now, pose.position_m, &batches);
        assert!(rep.points_kept > 0);
        flow.tick(geo.flow_frame());
        assoc.tick_observed(geo.flow_frame(), geo.fine(), pose.position_m);
    }
    let during = ALLOCS.load(Ordering::SeqCst) - before;
    assert_eq!(during, 0, "{during} allocations in 1 000 ticks");
    // Motion by association ran on a full history (the scene is static but for the drone).
    assert!(assoc.raw().0[2].iter().flatten().any(|w| *w != 0.0));
}
