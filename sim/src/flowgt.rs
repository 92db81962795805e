//! Exact ground-truth point flow, and the flow evaluation.
//!
//! The flow stage (p2m-reference.md section 4) sees `image0` = queue frames [0, 1, 2] and
//! `image1` = frames [25, 26, 27]; its estimator returns the displacement from `image0` to
//! `image1` in 96 x 16-frame pixels, resampled to 36 x 6, channel 0 along elevation and
//! channel 1 along azimuth. The truth for a 36 x 6 cell is the displacement of the point the
//! distance map shows there (the nearest in-band hit of its 3 x 3 fine cells) from the middle
//! frame of `image0` (queue index 1, 26 ticks ago) to the middle frame of `image1` (index
//! 26, one tick ago), 25 ticks = 0.5 s: the hit point moves with its object (exactly as the
//! simulator moved it), the drone moves as it flew, and the point's azimuth and elevation
//! seen from the drone at each instant give the displacement, azimuth wrapped to
//! (-48, 48] pixels. Cells with no in-band hit at the older instant are `Empty`; a cell is
//! `Moving` when its point lies on a moving obstacle, else `Static` (ego motion only).
//!
//! The range-flow truth is the change of range of the same point over the same 0.5 s (its
//! distance from the drone at the newer instant minus at the older, positive receding);
//! a cell is `visible` when the newer instant's scan sees that point (in view, nothing
//! nearer in its direction): the cells no estimator can know are the others. Errors are
//! reported as range rates, m/s (the change over [`PAIR_S`]).

use p2m_core::assoc::{motion, AssocConfig, Scratch};
use p2m_core::dims::{
    D_MAX_M, FINE_H, FINE_W, FOV_EL_MAX_DEG, FOV_EL_MIN_DEG, FRAME_H, FRAME_QUEUE_LEN, FRAME_W,
    MAP_H, MAP_W, POOL,
};
use p2m_core::flow::{FlowEstimator, FlowStage, RawFlow};
use p2m_core::image::{FineGrid, FlowFrame};
pub use p2m_core::rangeflow::PAIR_S;
use p2m_core::rangeflow::{range_change_along, RangeChange};
use serde::Serialize;
use std::collections::VecDeque;

use crate::episode::{fly_observed, Controller};
use crate::expert::Expert;
use crate::lidar::{GridCaster, GridScan, Scene};
use crate::scenario::Scenario;
use crate::vehicle::Vehicle;
use crate::world::{World, GROUND_ID, NO_OBJECT};

/// What a 36 x 6 cell shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CellClass {
    /// No in-band hit.
    Empty,
    /// Ground or a static obstacle: only the drone's motion moves it.
    Static,
    /// A moving obstacle.
    Moving,
}

/// The truth for one tick's pair.
#[derive(Debug, Clone, PartialEq)]
pub struct FlowTruth {
    /// The truth of the stage's three channels per cell: displacement in 96 x 16-frame
    /// pixels (channel 0 elevation, 1 azimuth) and the change of range of the cell's point
    /// over the pair, m (channel 2, positive: receding; [`FlowTruth::range`]).
    pub flow: RawFlow,
    /// What each cell shows.
    pub class: [[CellClass; MAP_H]; MAP_W],
    /// Whether the newer instant's scan sees the cell's point.
    pub visible: [[bool; MAP_H]; MAP_W],
}

impl FlowTruth {
    /// The change of range of each cell's point over the pair, m (channel 2 of the flow).
    pub fn range(&self) -> RangeChange {
        RangeChange(self.flow.0[2])
    }
}

/// How far nearer than the followed point a newer hit in its direction may be and still be
/// that point (the scan's ray is the cell's centre, not the point's own direction), m.
pub const VISIBLE_TOL_M: f64 = 0.25;

/// Whether `scan` sees the point `q` (world, m) at range `r`: in the field of view, within
/// `d_max`, and its direction's ray hits nothing more than [`VISIBLE_TOL_M`] nearer.
fn sees(scan: &GridScan, q: [f64; 3], r: f64) -> bool {
    let d = [q[0] - scan.origin[0], q[1] - scan.origin[1], q[2] - scan.origin[2]];
    let az = d[1].atan2(d[0]).rem_euclid(std::f64::consts::TAU);
    let el = d[2].atan2(d[0].hypot(d[1])).to_degrees();
    let h = (az / std::f64::consts::TAU * FINE_W as f64) as usize;
    let v = (el - FOV_EL_MIN_DEG) / (FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) * FINE_H as f64;
    if !(0.0..FINE_H as f64).contains(&v) || r >= f64::from(D_MAX_M) {
        return false;
    }
    f64::from(scan.range_m[h.min(FINE_W - 1)][v as usize]) >= r - VISIBLE_TOL_M
}

/// Pixels per radian of the 96 x 16 frame, (elevation, azimuth).
pub fn px_per_rad() -> (f64, f64) {
    let el = FRAME_H as f64 / (FOV_EL_MAX_DEG - FOV_EL_MIN_DEG).to_radians();
    let az = FRAME_W as f64 / std::f64::consts::TAU;
    (el, az)
}

/// Displacement (elevation, azimuth) in frame pixels of a point seen along `old` and then
/// along `new` (vectors from the drone), azimuth wrapped to (-48, 48].
pub fn displacement_px(old: [f64; 3], new: [f64; 3]) -> [f64; 2] {
    let el = |v: [f64; 3]| v[2].atan2((v[0] * v[0] + v[1] * v[1]).sqrt());
    let az = |v: [f64; 3]| v[1].atan2(v[0]);
    let (k_el, k_az) = px_per_rad();
    let mut d_az = (az(new) - az(old)) * k_az;
    let w = FRAME_W as f64;
    d_az = d_az.rem_euclid(w);
    if d_az > 0.5 * w {
        d_az -= w;
    }
    [(el(new) - el(old)) * k_el, d_az]
}

struct Snapshot {
    scan: GridScan,
    fine: FineGrid,
    obstacles: Vec<[f64; 2]>,
}

/// Records the world every tick and yields the truth for the stage's current pair.
pub struct FlowRecorder {
    hist: VecDeque<Snapshot>,
    moving: Vec<bool>,
    scene: Scene,
}

impl Default for FlowRecorder {
    fn default() -> Self {
        Self::new()
    }
}

impl FlowRecorder {
    /// Nothing recorded yet.
    pub fn new() -> Self {
        FlowRecorder {
            hist: VecDeque::with_capacity(FRAME_QUEUE_LEN + 1),
            moving: Vec::new(),
            scene: Scene::new(),
        }
    }

    /// Records this tick (the grid caster from the drone at `drone`); returns the fine grid
    /// the stage's frame is made of.
    pub fn record(&mut self, world: &World, drone: [f64; 3]) -> &FineGrid {
        if self.moving.len() != world.obstacles.len() {
            self.moving = world.obstacles.iter().map(|o| o.is_dynamic()).collect();
        }
        self.scene.gather(world, [drone[0], drone[1]], f64::from(D_MAX_M), 0.0, 0.0);
        let scan = GridCaster::scan(&self.scene, drone);
        let fine = scan.fine_grid();
        let mut snap = if self.hist.len() == FRAME_QUEUE_LEN {
            self.hist.pop_front().map(|mut s| {
                s.obstacles.clear();
                s
            })
        } else {
            None
        }
        .unwrap_or(Snapshot { scan: scan.clone(), fine, obstacles: Vec::new() });
        snap.scan = scan;
        snap.fine = fine;
        snap.obstacles.extend(world.obstacles.iter().map(|o| o.pos));
        self.hist.push_back(snap);
        &self.hist[self.hist.len() - 1].fine
    }

    /// Motion by association ([`p2m_core::assoc::motion`], `cfg`'s window, gate and median)
    /// in the truth's terms: the older instant's cells followed into the grid
    /// [`AssocConfig::gap_ticks`] after it, each grid placed from where the drone was, and
    /// scaled to the pair's spacing ([`AssocConfig::to_pair`]) as the flow stage's
    /// [`p2m_core::assoc::Associator`] scales the motion it reports; once a whole queue is
    /// recorded. So the row scores the interval the stage flies with (before 2026-12-25 it
    /// followed the cells across the whole pair whatever the interval).
    pub fn associated(&self, cfg: &AssocConfig, s: &mut Scratch, out: &mut RawFlow) -> bool {
        if self.hist.len() < FRAME_QUEUE_LEN {
            return false;
        }
        let (old, new) = (&self.hist[1], &self.hist[1 + cfg.gap()]);
        let pos = |o: [f64; 3]| o.map(|x| x as f32);
        motion(&old.fine, pos(old.scan.origin), &new.fine, pos(new.scan.origin), cfg, s, out);
        // From the newer match to the older point, negated: from the older point on.
        let k = cfg.to_pair();
        out.0.iter_mut().flatten().flatten().for_each(|x| *x = -(*x * k));
        true
    }

    /// The truth for the pair of the last recorded tick, once a whole queue is recorded.
    pub fn truth(&self) -> Option<FlowTruth> {
        if self.hist.len() < FRAME_QUEUE_LEN {
            return None;
        }
        let old = &self.hist[1];
        let new = &self.hist[FRAME_QUEUE_LEN - 2];
        let mut t = FlowTruth {
            flow: RawFlow::ZERO,
            class: [[CellClass::Empty; MAP_H]; MAP_W],
            visible: [[false; MAP_H]; MAP_W],
        };
        for i in 0..MAP_W {
            for j in 0..MAP_H {
                // The hit the distance map shows: the nearest in-band one of the block.
                let mut best: Option<(f32, usize, usize)> = None;
                for h in POOL * i..POOL * i + POOL {
                    for v in POOL * j..POOL * j + POOL {
                        let d = old.fine.0[h][v];
                        if d < D_MAX_M && best.is_none_or(|b| d < b.0) {
                            best = Some((d, h, v));
                        }
                    }
                }
                let Some((_, h, v)) = best else { continue };
                let id = old.scan.object[h][v];
                let p = old.scan.point(h, v);
                let mut q = p;
                let moving = id != NO_OBJECT
                    && id != GROUND_ID
                    && self.moving.get(id as usize).copied().unwrap_or(false);
                if moving {
                    let (a, b) = (old.obstacles[id as usize], new.obstacles[id as usize]);
                    q = [p[0] + b[0] - a[0], p[1] + b[1] - a[1], p[2]];
                }
                let o0 = old.scan.origin;
                let o1 = new.scan.origin;
                let (a, b) = (
                    [p[0] - o0[0], p[1] - o0[1], p[2] - o0[2]],
                    [q[0] - o1[0], q[1] - o1[1], q[2] - o1[2]],
                );
                let d = displacement_px(a, b);
                t.flow.0[0][i][j] = d[0] as f32;
                t.flow.0[1][i][j] = d[1] as f32;
                let norm = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                let (r0, r1) = (norm(a), norm(b));
                t.flow.0[2][i][j] = (r1 - r0) as f32;
                t.visible[i][j] = sees(&new.scan, q, r1);
                t.class[i][j] = if moving { CellClass::Moving } else { CellClass::Static };
            }
        }
        Some(t)
    }
}

/// Sum and count of end-point errors.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Epe {
    /// Sum of errors, pixels.
    pub sum: f64,
    /// Cells.
    pub n: u64,
}

impl Epe {
    /// Adds one error.
    pub fn add(&mut self, e: f64) {
        self.sum += e;
        self.n += 1;
    }
    /// The mean (0 with no cells).
    pub fn mean(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            self.sum / self.n as f64
        }
    }
    /// Merges another.
    pub fn merge(&mut self, o: &Epe) {
        self.sum += o.sum;
        self.n += o.n;
    }
}

/// End-point errors of one estimator, split by what the cells show.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct EpeSplit {
    /// Static-world cells (ego motion only).
    pub static_world: Epe,
    /// Moving-obstacle cells.
    pub moving: Epe,
}

impl EpeSplit {
    /// Adds the errors of `est` against `truth`.
    pub fn add(&mut self, est: &RawFlow, truth: &FlowTruth) {
        for i in 0..MAP_W {
            for j in 0..MAP_H {
                let e = f64::from(est.0[0][i][j] - truth.flow.0[0][i][j])
                    .hypot(f64::from(est.0[1][i][j] - truth.flow.0[1][i][j]));
                match truth.class[i][j] {
                    CellClass::Empty => {}
                    CellClass::Static => self.static_world.add(e),
                    CellClass::Moving => self.moving.add(e),
                }
            }
        }
    }
    /// Merges another.
    pub fn merge(&mut self, o: &EpeSplit) {
        self.static_world.merge(&o.static_world);
        self.moving.merge(&o.moving);
    }
}

/// Magnitudes of true displacements and range rates, for the statistics.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TruthStats {
    /// |elevation| and |azimuth| displacement of static cells, pixels.
    pub static_world: (Vec<f32>, Vec<f32>),
    /// The same for moving cells.
    pub moving: (Vec<f32>, Vec<f32>),
    /// Range rates of static cells, m/s (signed).
    pub rate_static: Vec<f32>,
    /// Range rates of moving cells, m/s (signed).
    pub rate_moving: Vec<f32>,
    /// Cells whose point the newer scan does not see, static and moving.
    pub hidden: (u64, u64),
}

impl TruthStats {
    /// Adds a tick's truth.
    pub fn add(&mut self, t: &FlowTruth) {
        for i in 0..MAP_W {
            for j in 0..MAP_H {
                let (el, az) = (t.flow.0[0][i][j].abs(), t.flow.0[1][i][j].abs());
                let rate = t.flow.0[2][i][j] / PAIR_S;
                let hidden = u64::from(!t.visible[i][j]);
                let dst = match t.class[i][j] {
                    CellClass::Empty => continue,
                    CellClass::Static => {
                        self.rate_static.push(rate);
                        self.hidden.0 += hidden;
                        &mut self.static_world
                    }
                    CellClass::Moving => {
                        self.rate_moving.push(rate);
                        self.hidden.1 += hidden;
                        &mut self.moving
                    }
                };
                dst.0.push(el);
                dst.1.push(az);
            }
        }
    }

    /// Merges another.
    pub fn merge(&mut self, o: TruthStats) {
        self.static_world.0.extend(o.static_world.0);
        self.static_world.1.extend(o.static_world.1);
        self.moving.0.extend(o.moving.0);
        self.moving.1.extend(o.moving.1);
        self.rate_static.extend(o.rate_static);
        self.rate_moving.extend(o.rate_moving);
        self.hidden.0 += o.hidden.0;
        self.hidden.1 += o.hidden.1;
    }
}

/// Squared and absolute range-rate errors, m/s.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct RateErr {
    /// Sum of squared errors, (m/s)^2.
    pub sq: f64,
    /// Sum of absolute errors, m/s.
    pub abs: f64,
    /// Cells.
    pub n: u64,
}

impl RateErr {
    fn add(&mut self, e: f64) {
        self.sq += e * e;
        self.abs += e.abs();
        self.n += 1;
    }
    /// Root mean square, m/s (0 with no cells).
    pub fn rms(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            (self.sq / self.n as f64).sqrt()
        }
    }
    /// Mean absolute error, m/s (0 with no cells).
    pub fn mae(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            self.abs / self.n as f64
        }
    }
    fn merge(&mut self, o: &RateErr) {
        self.sq += o.sq;
        self.abs += o.abs;
        self.n += o.n;
    }
}

/// Range-rate errors of one estimator, split by what the cells show, on every non-empty
/// cell and on the cells the newer scan sees.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct RateSplit {
    /// Static cells.
    pub static_world: RateErr,
    /// Moving cells.
    pub moving: RateErr,
    /// Static cells the newer scan sees.
    pub static_visible: RateErr,
    /// Moving cells the newer scan sees.
    pub moving_visible: RateErr,
}

impl RateSplit {
    /// Adds the errors of `est` (change of range over the pair, m) against `truth`.
    pub fn add(&mut self, est: &RangeChange, truth: &FlowTruth) {
        for i in 0..MAP_W {
            for j in 0..MAP_H {
                let e = f64::from(est.0[i][j] - truth.flow.0[2][i][j]) / f64::from(PAIR_S);
                let (all, seen) = match truth.class[i][j] {
                    CellClass::Empty => continue,
                    CellClass::Static => (&mut self.static_world, &mut self.static_visible),
                    CellClass::Moving => (&mut self.moving, &mut self.moving_visible),
                };
                all.add(e);
                if truth.visible[i][j] {
                    seen.add(e);
                }
            }
        }
    }
    /// Merges another.
    pub fn merge(&mut self, o: &RateSplit) {
        self.static_world.merge(&o.static_world);
        self.moving.merge(&o.moving);
        self.static_visible.merge(&o.static_visible);
        self.moving_visible.merge(&o.moving_visible);
    }
}

/// The `q` quantile (0..=1) of `v` (nearest rank; 0 when empty).
pub fn quantile(v: &[f32], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f32::total_cmp);
    let k = ((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1;
    f64::from(s[k])
}

/// One trial's flow evaluation: the expert flies it; at every tick with a full queue each
/// estimator's raw flow is scored against the truth.
pub struct TrialFlow {
    /// Per estimator (in the order given), the errors.
    pub epe: Vec<EpeSplit>,
    /// Zero flow's errors (the magnitude of the truth).
    pub zero: EpeSplit,
    /// Per estimator, the range-rate errors of the baseline along its flow
    /// ([`range_change_along`]).
    pub rate: Vec<RateSplit>,
    /// Per estimator, the range-rate errors of its own range-change channel (channel 2 of
    /// its raw flow; zero change for an estimator of the 2-D flow alone).
    pub rate_own: Vec<RateSplit>,
    /// Zero range change's errors.
    pub rate_zero: RateSplit,
    /// The baseline along the true flow: what it gives with a perfect 2-D flow.
    pub rate_true_flow: RateSplit,
    /// End-point errors of motion by association ([`FlowRecorder::associated`]).
    pub epe_associated: EpeSplit,
    /// Its range-rate errors.
    pub rate_associated: RateSplit,
    /// The truth's statistics.
    pub stats: TruthStats,
    /// Ticks scored.
    pub ticks: u64,
}

/// Flies one trial of `scn` with the expert and scores `estimators` on it, and motion by
/// association with `association`.
pub fn evaluate_trial(
    scn: &Scenario,
    seed: u64,
    estimators: &mut [&mut dyn FlowEstimator],
    association: &AssocConfig,
) -> TrialFlow {
    let mut rec = FlowRecorder::new();
    let mut stages: Vec<FlowStage<EstimatorRef<'_, '_>>> =
        estimators.iter_mut().map(|e| FlowStage::new(EstimatorRef(&mut **e))).collect();
    let mut out = TrialFlow {
        epe: vec![EpeSplit::default(); stages.len()],
        zero: EpeSplit::default(),
        rate: vec![RateSplit::default(); stages.len()],
        rate_own: vec![RateSplit::default(); stages.len()],
        rate_zero: RateSplit::default(),
        rate_true_flow: RateSplit::default(),
        epe_associated: EpeSplit::default(),
        rate_associated: RateSplit::default(),
        stats: TruthStats::default(),
        ticks: 0,
    };
    let mut scratch = Scratch::ZERO;
    let mut assoc = RawFlow::ZERO;
    let mut observe = |world: &World, veh: &Vehicle| {
        let fine = *rec.record(world, veh.p);
        let frame = FlowFrame::from_fine(&fine);
        for s in stages.iter_mut() {
            s.tick(&frame);
        }
        if let Some(t) = rec.truth() {
            let mut w = RangeChange::ZERO;
            for (k, s) in stages.iter().enumerate() {
                out.epe[k].add(s.raw(), &t);
                let (image0, image1) = s.pair();
                range_change_along(&image0, &image1, s.raw(), &mut w);
                out.rate[k].add(&w, &t);
                out.rate_own[k].add(&RangeChange(s.raw().0[2]), &t);
            }
            out.zero.add(&RawFlow::ZERO, &t);
            out.rate_zero.add(&RangeChange::ZERO, &t);
            if let Some(s) = stages.first() {
                let (image0, image1) = s.pair();
                range_change_along(&image0, &image1, &t.flow, &mut w);
                out.rate_true_flow.add(&w, &t);
            }
            if rec.associated(association, &mut scratch, &mut assoc) {
                out.epe_associated.add(&assoc, &t);
                out.rate_associated.add(&RangeChange(assoc.0[2]), &t);
            }
            out.stats.add(&t);
            out.ticks += 1;
        }
    };
    let mut expert: Box<dyn Controller> = Box::new(Expert::default());
    fly_observed(scn, seed, expert.as_mut(), false, &mut observe);
    out
}

/// Borrows an estimator into a stage.
struct EstimatorRef<'a, 'b>(&'a mut (dyn FlowEstimator + 'b));

impl FlowEstimator for EstimatorRef<'_, '_> {
    fn estimate(
        &mut self,
        image0: &p2m_core::flow::FrameStack<'_>,
        image1: &p2m_core::flow::FrameStack<'_>,
        out: &mut RawFlow,
    ) {
        self.0.estimate(image0, image1, out);
    }

    fn kind(&self) -> p2m_core::flow::FlowKind {
        self.0.kind()
    }

    fn observe(&mut self, fine: &FineGrid, position_m: [f32; 3]) {
        self.0.observe(fine, position_m);
    }

    fn reset(&mut self) {
        self.0.reset();
    }
}

const _: () = assert!(FINE_W == MAP_W * POOL && FINE_H == MAP_H * POOL);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{Footprint, Motion, Obstacle};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn displacement_units_and_wrap() {
        // A point straight ahead moving 3.75 degrees left: one azimuth pixel.
        let a = 3.75f64.to_radians();
        let d = displacement_px([1.0, 0.0, 0.0], [a.cos(), a.sin(), 0.0]);
        assert!((d[1] - 1.0).abs() < 1e-9 && d[0].abs() < 1e-12, "{d:?}");
        // Across the 0/360 seam: from 359 to 1 degree is +2 degrees.
        let (b0, b1) = ((-1.0f64).to_radians(), 1.0f64.to_radians());
        let d = displacement_px([b0.cos(), b0.sin(), 0.0], [b1.cos(), b1.sin(), 0.0]);
        assert!((d[1] - 2.0 / 3.75).abs() < 1e-9, "{d:?}");
        // Up by 59/16 degrees: one elevation pixel.
        let e = (59.0f64 / 16.0).to_radians();
        let d = displacement_px([1.0, 0.0, 0.0], [e.cos(), 0.0, e.sin()]);
        assert!((d[0] - 1.0).abs() < 1e-9, "{d:?}");
    }

    #[test]
    fn a_column_crossing_in_front_has_the_flow_of_its_motion() {
        // A column 5 m ahead (+x) moving +y at 1 m/s; the drone hovers at the origin.
        let mut c = Obstacle::new(
            Footprint::Cylinder { radius: 0.3 },
            [0.0, 4.0],
            [5.0, -0.25],
            Motion::Static,
        );
        c.motion = Motion::SuddenStop {
            velocity: [0.0, 1.0],
            stop_rate: 0.0,
            stopped_for: 0.0,
            bounds: crate::world::Rect { x: [-50.0, 50.0], y: [-50.0, 50.0] },
        };
        let mut w = World::new(vec![c], ChaCha8Rng::seed_from_u64(0));
        let mut rec = FlowRecorder::new();
        for _ in 0..FRAME_QUEUE_LEN {
            rec.record(&w, [0.0, 0.0, 2.0]);
            w.step(0.02, [0.0, 0.0]);
        }
        let t = rec.truth().unwrap();
        // It moved 0.5 m in 0.5 s at about 5 m: atan(0.5 / 5) = 5.7 degrees, 1.5 pixels.
        let cell = (0..MAP_W).find(|&i| t.class[i][1] == CellClass::Moving).expect("a moving cell");
        let az = t.flow.0[1][cell][1];
        assert!(az > 1.2 && az < 1.8, "azimuth flow {az}");
        assert!(t.flow.0[0][cell][1].abs() < 0.2);
        // Everything else at that height is empty: the ground is below the band.
        let moving = t.class.iter().flatten().filter(|&&c| c == CellClass::Moving).count();
        assert!(moving >= 1 && moving <= 6, "{moving}");
    }

    #[test]
    fn ego_motion_moves_static_points() {
        // A static wall 4 m ahead; the drone flies towards it at 2 m/s: points off-axis
        // move outwards in azimuth, static class.
        let wall = Obstacle::new(
            Footprint::rect([0.1, 20.0], 0.0),
            [0.0, 4.0],
            [4.0, 0.0],
            Motion::Static,
        );
        let w = World::new(vec![wall], ChaCha8Rng::seed_from_u64(0));
        let mut rec = FlowRecorder::new();
        for k in 0..FRAME_QUEUE_LEN {
            rec.record(&w, [0.04 * k as f64, 0.0, 2.0]);
        }
        let t = rec.truth().unwrap();
        // The cell at 45 degrees (azimuth cell 4 covers 30-40 degrees) moves to larger azimuth.
        assert_eq!(t.class[4][1], CellClass::Static);
        assert!(t.flow.0[1][4][1] > 0.3, "{}", t.flow.0[1][4][1]);
        // And its mirror image to smaller azimuth.
        assert!(t.flow.0[1][MAP_W - 5][1] < -0.3);
        // Straight ahead the wall nears by the 1 m flown in 0.5 s: -2 m/s, seen at both.
        let w = t.flow.0[2][0][1];
        assert!((w + 1.0).abs() < 0.02, "{w}");
        assert!(t.visible[0][1]);
    }

    #[test]
    fn a_mover_nearing_along_the_line_of_sight_has_its_range_rate() {
        // A column 6 m ahead coming straight at the hovering drone at 2 m/s, in front of a
        // static wall at 9 m.
        let mut c = Obstacle::new(
            Footprint::Cylinder { radius: 0.4 },
            [0.0, 4.0],
            [6.0, 0.0],
            Motion::Static,
        );
        c.motion = Motion::SuddenStop {
            velocity: [-2.0, 0.0],
            stop_rate: 0.0,
            stopped_for: 0.0,
            bounds: crate::world::Rect { x: [-50.0, 50.0], y: [-50.0, 50.0] },
        };
        let wall = Obstacle::new(
            Footprint::rect([0.1, 20.0], 0.0),
            [0.0, 4.0],
            [9.0, 0.0],
            Motion::Static,
        );
        let mut w = World::new(vec![c, wall], ChaCha8Rng::seed_from_u64(0));
        let mut rec = FlowRecorder::new();
        for _ in 0..FRAME_QUEUE_LEN {
            rec.record(&w, [0.0, 0.0, 2.0]);
            w.step(0.02, [0.0, 0.0]);
        }
        let t = rec.truth().unwrap();
        // The mover's cell: nearer by 1 m over the pair (-2 m/s), nearly no displacement.
        let cells: Vec<usize> =
            (0..MAP_W).filter(|&i| t.class[i][1] == CellClass::Moving).collect();
        assert!(!cells.is_empty());
        for &i in &cells {
            let (r, az) = (t.flow.0[2][i][1], t.flow.0[1][i][1]);
            assert!((r + 1.0).abs() < 0.05 && az.abs() < 0.5, "cell {i}: {r} m, {az} px");
            assert!(t.visible[i][1]);
        }
        // The wall is static with no range change; the stats carry the rates.
        let mut stats = TruthStats::default();
        stats.add(&t);
        assert!(stats.rate_moving.iter().all(|r| (r + 2.0).abs() < 0.1), "{:?}", stats.rate_moving);
        assert!(stats.rate_static.iter().all(|r| r.abs() < 0.05));
        // Scored: zero change is off by the mover's own rate; the truth by nothing.
        let mut e = RateSplit::default();
        e.add(&RangeChange::ZERO, &t);
        assert!((e.moving.rms() - 2.0).abs() < 0.1 && e.static_world.rms() < 0.05);
        let mut e = RateSplit::default();
        e.add(&t.range(), &t);
        assert_eq!((e.moving.rms(), e.static_world.rms()), (0.0, 0.0));
        // Motion by association reads the same change over the pair whatever its interval,
        // as the flow stage scales it: over 7 and 10 ticks scaled by 25 / 7 and 25 / 10 (not
        // the 0.28 and 0.4 m those intervals see), and over the whole pair.
        for gap in [7u8, 10, 25] {
            let cfg = AssocConfig { gap_ticks: gap, ..AssocConfig::DEFAULT };
            let (mut s, mut out) = (Scratch::ZERO, RawFlow::ZERO);
            assert!(rec.associated(&cfg, &mut s, &mut out));
            for &i in &cells {
                let r = out.0[2][i][1];
                assert!((r + 1.0).abs() < 0.1, "over {gap} ticks, cell {i}: {r} m");
            }
        }
    }
}
