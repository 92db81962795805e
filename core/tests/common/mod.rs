//! Shared by the fixture tests and the recorder (`fixtures/record`, which includes this file
//! by path): load a case of `fixtures/geometry/` and run the core on it.
//!
//! The layouts are described in `fixtures/gen_geometry.py`.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use p2m_core::{
    classify, raycast, BlockMatcher, DistanceMap, FineGrid, FlowFrame, FlowStage, Geometry,
    GeometryConfig, Mount, Nearest, PointBatch, Pose, Quat,
};

/// Fixture tolerances, in one place (cited by the README and the issue notes).
pub mod tol {
    /// Raycast cases: |core - reference| distance, metres. The core rounds a correctly
    /// rounded f64 distance to f32 (<= 0.5 ulp = 4.8e-7 m at 10 m).
    pub const RAYCAST_DIST_M: f64 = 2e-6;
    /// Window cases: the core stores hits to the millimetre (<= 0.87 mm) and transforms in
    /// f32; the reference is f64 throughout.
    pub const WINDOW_DIST_M: f64 = 1.5e-3;
    /// Distance-map values are distances / d_max; frames are distances * 25.5. Each gets
    /// the distance tolerance scaled so, plus f32 rounding of the value itself.
    pub fn map(dist_tol: f64) -> f64 {
        dist_tol / 10.0 + 1e-6
    }
    /// See [`map`].
    pub fn frame(dist_tol: f64) -> f64 {
        dist_tol * 25.5 + 1e-4
    }
    /// Policy actions, core (f32) against the NumPy float64 reference: absolute part plus
    /// a part relative to the action's magnitude (f32 sums over up to 432 terms and three
    /// LayerNorms).
    pub const POLICY_ABS: f64 = 1e-4;
    /// See [`POLICY_ABS`].
    pub const POLICY_REL: f64 = 1e-4;
}

/// The int8 flow network's fixtures `(directory, shipped model it records, d3 outputs)`:
/// the paper's form and range flow.
pub const FLOW_FIXTURES: [(&str, &str, usize); 2] =
    [("flow", "flow.p2mm", 2), ("flow-range", "flow-range.p2mm", 3)];

/// The directory of flow fixture `name`.
pub fn flow_dir(name: &str) -> PathBuf {
    fixtures_dir().join("..").join(name)
}

/// Bytes of one 3-frame stack.
pub const FLOW_STACK: usize = 3 * p2m_core::dims::FRAME_LEN;

/// Runs the int8 flow network of `dir/model.p2mm` on every pair of `dir/stacks.bin` with
/// the kernels `k`: d3's accumulators (without the cache) and the raw flow (through the
/// estimator), each with as many channels as the model has outputs (two for the paper's
/// form, three with range flow).
pub fn run_flow(dir: &Path, k: p2m_core::qflow::Kernels) -> (Vec<i32>, Vec<f32>) {
    use p2m_core::flow::{FlowEstimator, RawFlow};
    use p2m_core::image::GreyFrame;
    use p2m_core::qflow::QFlow;
    let model = std::fs::read(dir.join("model.p2mm")).unwrap();
    let stacks = bytes(dir, "stacks");
    let frame = |k: usize| {
        let mut g = GreyFrame::EMPTY;
        g.0.as_flattened_mut().copy_from_slice(
            &stacks[k * p2m_core::dims::FRAME_LEN..(k + 1) * p2m_core::dims::FRAME_LEN],
        );
        g
    };
    let (mut acc, mut raw) = (Vec::new(), Vec::new());
    for pair in 0..stacks.len() / (2 * FLOW_STACK) {
        let f: Vec<GreyFrame> = (0..6).map(|k| frame(6 * pair + k)).collect();
        let mut q = Box::new(QFlow::ZERO);
        q.select(k).unwrap();
        q.load(&model).unwrap();
        q.run_uncached(&[&f[0], &f[1], &f[2]], &[&f[3], &f[4], &f[5]]);
        acc.extend(q.last_accumulators().as_flattened().as_flattened());
        let mut q = Box::new(QFlow::ZERO);
        q.select(k).unwrap();
        q.load(&model).unwrap();
        let mut out = RawFlow::ZERO;
        q.estimate(&[&f[0], &f[1], &f[2]], &[&f[3], &f[4], &f[5]], &mut out);
        raw.extend(out.0[..q.weights().outputs()].iter().flatten().flatten());
    }
    (acc, raw)
}

pub fn policy_dir() -> PathBuf {
    fixtures_dir().join("../policy")
}

/// The policy fixtures, one per observation layout: directory (beside `policy/`) and
/// layout. `fixtures/gen_policy.py --layout paper|range` writes them.
pub const POLICY_FIXTURES: [(&str, p2m_core::nn::ObsLayout); 2] = [
    ("policy", p2m_core::nn::ObsLayout::Paper),
    ("policy-range", p2m_core::nn::ObsLayout::RangeFlow),
];

/// The directory of policy fixture `name`.
pub fn policy_fixture_dir(name: &str) -> PathBuf {
    fixtures_dir().join("..").join(name)
}

/// The paper-layout fixture's weights, loaded in model-file order.
pub fn policy_weights(dir: &Path) -> Box<p2m_core::nn::PolicyWeights> {
    policy_weights_of(dir, p2m_core::nn::ObsLayout::Paper)
}

/// A fixture's weights for `layout`, loaded in model-file order.
pub fn policy_weights_of(
    dir: &Path,
    layout: p2m_core::nn::ObsLayout,
) -> Box<p2m_core::nn::PolicyWeights> {
    let flat = f32s(dir, "weights");
    let mut w = Box::new(p2m_core::nn::PolicyWeights::zero(layout));
    let mut at = 0;
    for (_, t) in w.tensors_mut() {
        t.copy_from_slice(&flat[at..at + t.len()]);
        at += t.len();
    }
    assert_eq!(at, flat.len(), "weights.bin length");
    w
}

/// Runs the core's reference forward pass over every observation of a fixture of `layout`
/// (its lidar.bin holds that layout's channels; the rest of the core's input stays zero).
pub fn run_policy(dir: &Path, layout: p2m_core::nn::ObsLayout) -> Vec<f32> {
    use p2m_core::nn::*;
    let w = policy_weights_of(dir, layout);
    let lidar = f32s(dir, "lidar");
    let state = f32s(dir, "state");
    let mut policy = Box::new(Policy::ZERO);
    Policy::prepare(&w, &mut policy);
    let mut scratch = Box::new(PolicyScratch::new());
    let n = state.len() / STATE_LEN;
    let mut out = Vec::with_capacity(n * ACTION_LEN);
    let per = layout.channels() * p2m_core::dims::MAP_W * p2m_core::dims::MAP_H;
    for i in 0..n {
        let mut obs: Lidar = [[[0.0; 6]; 36]; OBS_C_MAX];
        obs.as_flattened_mut().as_flattened_mut()[..per]
            .copy_from_slice(&lidar[i * per..(i + 1) * per]);
        let st: [f32; STATE_LEN] = state[i * STATE_LEN..(i + 1) * STATE_LEN].try_into().unwrap();
        let fast = policy.forward(&obs, &st);
        assert_eq!(fast, policy_forward_ref(&w, &obs, &st, &mut scratch), "fast != reference");
        out.extend(fast);
    }
    out
}

pub fn fixtures_dir() -> PathBuf {
    // From core/ (the tests) or fixtures/record/ (the recorder).
    let base = Path::new(env!("CARGO_MANIFEST_DIR"));
    let from_core = base.join("../fixtures/geometry");
    if from_core.is_dir() {
        from_core
    } else {
        base.join("../geometry")
    }
}

pub fn case_names() -> Vec<String> {
    let txt = std::fs::read_to_string(fixtures_dir().join("cases.txt")).expect("cases.txt");
    txt.lines().filter(|l| !l.trim().is_empty()).map(|l| l.trim().to_string()).collect()
}

fn bytes(dir: &Path, name: &str) -> Vec<u8> {
    let p = dir.join(format!("{name}.bin"));
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

pub fn bytes_len(dir: &Path, name: &str) -> usize {
    bytes(dir, name).len()
}

pub fn has(dir: &Path, name: &str) -> bool {
    dir.join(format!("{name}.bin")).exists()
}

pub fn f32s(dir: &Path, name: &str) -> Vec<f32> {
    bytes(dir, name).chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
}
pub fn f64s(dir: &Path, name: &str) -> Vec<f64> {
    bytes(dir, name).chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()
}
pub fn i32s(dir: &Path, name: &str) -> Vec<i32> {
    bytes(dir, name).chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().unwrap())).collect()
}
pub fn i64s(dir: &Path, name: &str) -> Vec<i64> {
    bytes(dir, name).chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect()
}

pub fn write_f32(dir: &Path, name: &str, v: &[f32]) {
    let b: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(dir.join(format!("{name}.bin")), b).unwrap();
}
pub fn write_i32(dir: &Path, name: &str, v: &[i32]) {
    let b: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(dir.join(format!("{name}.bin")), b).unwrap();
}
pub fn write_i64(dir: &Path, name: &str, v: &[i64]) {
    let b: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(dir.join(format!("{name}.bin")), b).unwrap();
}

/// What the core produced for a case, per tick, flattened in the fixtures' layouts.
#[derive(Default)]
pub struct Outputs {
    pub fine: Vec<f32>,
    pub dmap: Vec<f32>,
    pub frame: Vec<f32>,
    pub counts: Vec<i64>,
    /// Raycast cases only.
    pub bins: Vec<i32>,
    /// Window cases only: the block-matching point flow after each tick.
    pub flow: Vec<f32>,
}

impl Outputs {
    fn push_images(&mut self, fine: &FineGrid, dmap: &DistanceMap, frame: &FlowFrame) {
        self.fine.extend(fine.0.iter().flatten());
        self.dmap.extend(dmap.0.iter().flatten());
        self.frame.extend(frame.0.iter().flatten());
    }
}

pub fn points(dir: &Path) -> Vec<[f32; 3]> {
    f32s(dir, "points").chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// Runs the core on a case.
pub fn run_case(dir: &Path) -> Outputs {
    let pts = points(dir);
    let mut out = Outputs::default();
    if !has(dir, "ticks") {
        let mut nearest = Nearest::new();
        let mut fine = FineGrid::EMPTY;
        let drops = raycast(&pts, &mut nearest, &mut fine);
        let dmap = DistanceMap::from_fine(&fine);
        out.push_images(&fine, &dmap, &FlowFrame::from_fine(&fine));
        out.bins = pts
            .iter()
            .map(|p| match classify(*p) {
                Ok(h) => h.cell as i32,
                Err(r) => -(r.code() as i32),
            })
            .collect();
        let kept = out.bins.iter().filter(|b| **b >= 0).count() as i64;
        out.counts = drops.as_array().iter().map(|c| *c as i64).chain([kept]).collect();
        return out;
    }
    let cfg = f64s(dir, "config");
    let mount = Mount {
        rotation: Quat { w: cfg[1] as f32, x: cfg[2] as f32, y: cfg[3] as f32, z: cfg[4] as f32 },
        offset_m: [cfg[5] as f32, cfg[6] as f32, cfg[7] as f32],
    };
    let mut geo = Geometry::new(&GeometryConfig { window_ms: cfg[0] as u32, mount }).unwrap();
    let mut flow = FlowStage::new(BlockMatcher::new());
    let ticks = f64s(dir, "ticks");
    let batches = f64s(dir, "batches");
    for (ti, t) in ticks.chunks_exact(4).enumerate() {
        let bs: Vec<PointBatch<'_>> = batches
            .chunks_exact(11)
            .filter(|b| b[0] as usize == ti)
            .map(|b| {
                let (first, n) = (b[9] as usize, b[10] as usize);
                PointBatch {
                    time_us: b[1] as i64,
                    pose: Pose {
                        position_m: [b[2] as f32, b[3] as f32, b[4] as f32],
                        attitude: Quat {
                            w: b[5] as f32,
                            x: b[6] as f32,
                            y: b[7] as f32,
                            z: b[8] as f32,
                        },
                    },
                    points: &pts[first..first + n],
                }
            })
            .collect();
        let rep = geo.tick(t[0] as i64, [t[1] as f32, t[2] as f32, t[3] as f32], &bs);
        out.push_images(geo.fine(), geo.distance_map(), geo.flow_frame());
        out.counts.extend(rep.drops.as_array().iter().map(|c| *c as i64));
        out.counts.push(rep.points_kept as i64);
        let pf = flow.tick(geo.flow_frame());
        // The paper's two channels (block matching estimates no change of range).
        out.flow.extend(pf.0[..2].iter().flatten().flatten());
    }
    out
}

/// Tells the core what std detects on aarch64 (as the shell does), so that the
/// dot-product family runs where the CPU has it.
pub fn declare_what_std_detects() {
    #[cfg(target_arch = "aarch64")]
    if std::arch::is_aarch64_feature_detected!("dotprod") {
        // SAFETY: std asked the operating system.
        #[allow(unsafe_code)]
        unsafe {
            p2m_core::qflow::declare_dotprod()
        }
    }
}
