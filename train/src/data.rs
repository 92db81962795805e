//! Training data for the flow network, generated on the fly: the expert flies seeded worlds,
//! the grid caster images them into the flow stage's frame queue, and the simulator's exact
//! flow (`p2m_sim::flowgt`) labels every tick's pair.

use p2m_core::dims::{MAP_H, MAP_W, STACK};
use p2m_core::flow::{FlowEstimator, FlowStage, FrameStack, NoFlow, RawFlow};
use p2m_core::image::{FlowFrame, GreyFrame};
use p2m_sim::bench::trial_seed;
use p2m_sim::episode::{fly_observed, Controller};
use p2m_sim::expert::{Expert, ExpertParams};
use p2m_sim::flowgt::{CellClass, FlowRecorder};
use p2m_sim::scenario::Scenario;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Cells of the target.
pub const CELLS: usize = MAP_W * MAP_H;
/// Loss weight of empty cells (target zero flow).
pub const EMPTY_WEIGHT: f32 = 0.2;

/// One labelled pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// image0, `[frame][azimuth][elevation]` grey values.
    pub s0: Vec<u8>,
    /// image1.
    pub s1: Vec<u8>,
    /// True flow `[channel 3][azimuth 36][elevation 6]`: 96 x 16 pixels (elevation,
    /// azimuth), then the change of range over the pair, m.
    pub flow: Vec<f32>,
    /// What each cell shows (0 empty, 1 static, 2 moving).
    pub class: Vec<u8>,
}

impl Sample {
    /// The two stacks as grey frames.
    pub fn frames(&self) -> ([GreyFrame; STACK], [GreyFrame; STACK]) {
        let grey = |bytes: &[u8], k: usize| {
            let mut g = GreyFrame::EMPTY;
            let n = g.0.as_flattened().len();
            g.0.as_flattened_mut().copy_from_slice(&bytes[k * n..(k + 1) * n]);
            g
        };
        (core::array::from_fn(|k| grey(&self.s0, k)), core::array::from_fn(|k| grey(&self.s1, k)))
    }
}

/// `est`'s raw flow for one sample's pair.
pub fn estimate(est: &mut dyn FlowEstimator, v: &Sample) -> RawFlow {
    let (a, b) = v.frames();
    let mut raw = RawFlow::ZERO;
    est.estimate(&[&a[0], &a[1], &a[2]], &[&b[0], &b[1], &b[2]], &mut raw);
    raw
}

/// `est`'s raw flows for every sample, `[N, 3, 36, 6]` flattened.
pub fn estimate_all(est: &mut dyn FlowEstimator, val: &[Sample]) -> Vec<f32> {
    val.iter().flat_map(|v| estimate(est, v).0.into_iter().flatten().flatten()).collect()
}

fn flatten(s: &FrameStack<'_>) -> Vec<u8> {
    s.iter().flat_map(|g| g.0.iter().flatten().copied()).collect()
}

/// Flies trials of `scn` (trial seeds from `seed`, the expert's cruise speed drawn from
/// 1-5 m/s per trial so the flow covers slow and fast flight) and hands every `every`-th
/// labelled tick to `sink` until it returns false.
pub fn generate(scn: &Scenario, seed: u64, every: u64, sink: &mut dyn FnMut(Sample) -> bool) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut more = true;
    let mut trial = 0u64;
    while more {
        let cruise = rng.gen_range(1.0..5.0);
        let mut expert: Box<dyn Controller> =
            Box::new(Expert::new(ExpertParams { cruise_m_s: cruise, ..ExpertParams::default() }));
        let mut rec = FlowRecorder::new();
        let mut stage = Box::new(FlowStage::new(NoFlow));
        let mut tick = 0u64;
        let mut observe = |world: &p2m_sim::world::World, veh: &p2m_sim::vehicle::Vehicle| {
            if !more {
                return;
            }
            let fine = *rec.record(world, veh.p);
            stage.tick(&FlowFrame::from_fine(&fine));
            tick += 1;
            if !tick.is_multiple_of(every.max(1)) {
                return;
            }
            if let Some(t) = rec.truth() {
                let (i0, i1) = stage.pair();
                let flow: Vec<f32> = t.flow.0.iter().flatten().flatten().copied().collect();
                let class = t
                    .class
                    .iter()
                    .flatten()
                    .map(|c| match c {
                        CellClass::Empty => 0,
                        CellClass::Static => 1,
                        CellClass::Moving => 2,
                    })
                    .collect();
                more = sink(Sample { s0: flatten(&i0), s1: flatten(&i1), flow, class });
            }
        };
        fly_observed(scn, trial_seed(seed, trial), expert.as_mut(), false, &mut observe);
        trial += 1;
    }
}

/// `n` samples of `scn` from `seed` (a fixed validation set).
pub fn collect(scn: &Scenario, seed: u64, every: u64, n: usize) -> Vec<Sample> {
    let mut out = Vec::with_capacity(n);
    generate(scn, seed, every, &mut |s| {
        out.push(s);
        out.len() < n
    });
    out
}
