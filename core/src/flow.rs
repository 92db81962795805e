//! The flow stage: frame queue in, 3 x 36 x 6 point flow out (p2m-reference.md section 4;
//! the third channel, the change of range, is beyond the paper).
//!
//! # Contract
//!
//! Each tick the stage quantises the new flow frame to a [`GreyFrame`], pushes it on the
//! 28-frame queue (filled with copies of the first frame at start-up or after a reset),
//! and hands the estimator the pair `image0 = frames [0, 1, 2]` (oldest) and
//! `image1 = frames [25, 26, 27]` (newest), 25 ticks = 0.5 s apart. The estimator returns a
//! [`RawFlow`]: the displacement from `image0` to `image1` in pixels of the 96 x 16 frame,
//! resampled to 36 x 6, channel 0 along elevation, channel 1 along azimuth (increasing
//! index). The stage averages the last 5 raw flows (queue filled with copies at start) and
//! divides channel 0 by 3.6 and channel 1 by 0.6: the [`PointFlow`], channels 1 and 2 of the
//! policy input (its channel 2, the change of range / 2.5 m, is the range-flow layout's
//! channel 3).
//!
//! The reference averages at 96 x 16 and then resizes; the resize is linear, so averaging
//! the resized flows is the same up to f32 rounding, and it keeps the queue small.
//!
//! Any [`FlowEstimator`] plugs in: the [`BlockMatcher`] here (the baseline), the int8 network,
//! or a float model through the shell's ONNX backend.

use crate::dims::*;
use crate::image::{FineGrid, FlowFrame, GreyFrame, FRAME_TO_MAP};
use crate::queue::PrimedRing;

/// Three grey frames stacked as channels.
pub type FrameStack<'a> = [&'a GreyFrame; STACK];

/// An estimator's output, `[channel][azimuth 36][elevation 6]`: channel 0 and 1 the
/// displacement `image0 -> image1` in 96 x 16-frame pixels (0 = elevation, 1 = azimuth),
/// channel 2 the change of range of the cell's point over the pair in metres (positive:
/// receding; see [`crate::rangeflow`]). An estimator of the 2-D flow alone leaves channel 2
/// at zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawFlow(pub [[[f32; MAP_H]; MAP_W]; FLOW_CHANNELS]);

impl RawFlow {
    /// No motion.
    pub const ZERO: RawFlow = RawFlow([[[0.0; MAP_H]; MAP_W]; FLOW_CHANNELS]);
}

/// The stage's output: the 5-tick mean flow with channel 0 (elevation) divided by
/// [`FLOW_SCALE_EL`], channel 1 (azimuth) by [`FLOW_SCALE_AZ`] (the paper's policy input
/// channels 1 and 2) and channel 2 (range change) by [`FLOW_SCALE_RANGE_M`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointFlow(pub [[[f32; MAP_H]; MAP_W]; FLOW_CHANNELS]);

impl PointFlow {
    /// No motion.
    pub const ZERO: PointFlow = PointFlow([[[0.0; MAP_H]; MAP_W]; FLOW_CHANNELS]);
}

/// A point-flow estimator: two frame stacks in, a [`RawFlow`] out (every channel written:
/// one it does not estimate as zero). Must not fail or allocate; every output value must
/// be finite.
pub trait FlowEstimator {
    /// Estimates the flow from `image0` (older) to `image1` (newer).
    fn estimate(&mut self, image0: &FrameStack<'_>, image1: &FrameStack<'_>, out: &mut RawFlow);

    /// Which channels it estimates (the others it writes as zero). A pipeline refuses a
    /// range-flow policy behind an estimator of [`FlowKind::Image`], which would feed it a
    /// range change of zero as if nothing moved along the line of sight.
    fn kind(&self) -> FlowKind {
        FlowKind::Image
    }

    /// The tick's fine grid and the drone's position (world, m), before
    /// [`FlowEstimator::estimate`] (from [`FlowStage::tick_observed`]; the pipeline calls
    /// that). The frame estimators ignore it; [`crate::assoc::Associator`] reads only this.
    fn observe(&mut self, fine: &FineGrid, position_m: [f32; 3]) {
        let _ = (fine, position_m);
    }

    /// Forgets whatever it keeps of earlier ticks ([`FlowStage::reset`] calls it).
    fn reset(&mut self) {}

    /// Whether the stage reports the mean of its last [`FLOW_AVG_LEN`] estimates (the
    /// paper's 5-tick mean), or its last estimate alone (an estimator that smooths its own).
    fn averaged(&self) -> bool {
        true
    }
}

/// The name a policy file declares ([`crate::model::ModelView::flow_stage`]) for the flow
/// stage `flow`, named as `models.flow`, `p2m bench --flow` and the trainer's `flow` name
/// one: `flow` itself where it is an association stage ([`crate::assoc::AssocConfig::named`]),
/// `none` or `block`; `network` for anything else (a file: an int8 flow network).
pub fn declared_flow_stage(flow: &str) -> &str {
    if crate::assoc::AssocConfig::named(flow).is_some() || matches!(flow, "none" | "block") {
        flow
    } else {
        "network"
    }
}

/// Whether `name` is a flow stage a policy file may declare: one [`declared_flow_stage`]
/// gives (`network` among them); a file's name is not one.
pub fn flow_stage_known(name: &str) -> bool {
    declared_flow_stage(name) == name
}

/// Whether the flow stage `flow` (named as [`declared_flow_stage`] takes it) is the one a
/// policy file declares as `declared`: the same association config however written
/// (`association-rigid` is `association-rigid-10`), `none` for `none`, `block` for `block`,
/// any file for `network`. A declared name this build does not know matches nothing.
pub fn flow_stage_matches(declared: &str, flow: &str) -> bool {
    use crate::assoc::AssocConfig;
    match (AssocConfig::named(declared), AssocConfig::named(flow)) {
        (Some(a), Some(b)) => a == b,
        (Some(_), None) | (None, Some(_)) => false,
        (None, None) => match declared {
            "none" | "block" => flow == declared,
            "network" => !matches!(flow, "none" | "block"),
            _ => false,
        },
    }
}

/// What a [`FlowEstimator`] fills in of a [`RawFlow`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlowKind {
    /// Nothing: every channel zero (the ablation without flow, [`NoFlow`]).
    None,
    /// The image displacement (channels 0 and 1); the range change stays zero.
    Image,
    /// The displacement and the change of range (channels 0, 1 and 2).
    ImageAndRange,
}

/// Search radius of the block matcher along azimuth, pixels.
pub const BM_RADIUS_AZ: usize = 6;
/// Search radius along elevation, pixels.
pub const BM_RADIUS_EL: usize = 2;
/// Block half-width along azimuth (block = 5 pixels).
pub const BM_HALF_AZ: usize = 2;
/// Block half-height along elevation (block = 3 pixels).
pub const BM_HALF_EL: usize = 1;
const BM_CANDIDATES: usize = (2 * BM_RADIUS_AZ + 1) * (2 * BM_RADIUS_EL + 1);

const _: () = {
    // The displacements must fit i8 and stay inside one wrap of the frame.
    assert!(BM_RADIUS_AZ < FRAME_W / 2 && BM_RADIUS_EL < FRAME_H / 2);
};

/// Candidate displacements `(d_az, d_el)`, zero first, then by squared length, so the
/// smallest motion wins ties (textureless and empty regions read zero flow).
const fn candidates() -> [(i8, i8); BM_CANDIDATES] {
    let mut out = [(0i8, 0i8); BM_CANDIDATES];
    let mut n = 0;
    let (ra, re) = (BM_RADIUS_AZ as i32, BM_RADIUS_EL as i32);
    let mut len2 = 0;
    while len2 <= ra * ra + re * re {
        let mut da = -ra;
        while da <= ra {
            let mut de = -re;
            while de <= re {
                if da * da + de * de == len2 {
                    out[n] = (da as i8, de as i8);
                    n += 1;
                }
                de += 1;
            }
            da += 1;
        }
        len2 += 1;
    }
    assert!(n == BM_CANDIDATES);
    out
}
/// Integer block matching between the two stacks: the classical baseline flow estimator.
///
/// For every pixel of `image0` it searches displacements up to +-6 (azimuth, circular) and
/// +-2 (elevation, zero outside the frame) pixels for the smallest sum of absolute
/// differences over a 5 x 3 block and all three channels (the first of the smallest in
/// [`BM_ORDER`], so zero motion wins ties), then resamples the integer displacement field
/// bilinearly to 36 x 6. Pure integer arithmetic up to that resample; the same bits on every
/// target.
///
/// [`block_match_reference`] is the specification: plain loops, obviously right. This
/// implementation gets the same answer (a test holds it to that) from flat, contiguous
/// passes over the whole frame per candidate, which the compiler vectorises: `image1` is
/// kept once per elevation shift, circularly padded in azimuth, so a candidate's pixels are
/// one contiguous run; per-pixel costs, the elevation box (masked at the frame's edges)
/// and the azimuth box (from wrap columns) follow as whole-frame loops without a
/// loop-carried dependency, and the best candidate is kept by masks, not branches.
#[derive(Clone)]
pub struct BlockMatcher {
    /// `image1` per channel and elevation shift `de + BM_RADIUS_EL`: column `hp` holds
    /// image1's column `(hp - BM_RADIUS_AZ) mod W` moved by `de` rows (zero where that
    /// leaves the frame), so candidate `(da, de)` reads a frame's worth of contiguous bytes from
    /// column `BM_RADIUS_AZ + da`.
    shifted: [[[u8; SHIFTED_LEN]; EL_SHIFTS]; STACK],
    /// Per-pixel costs of one candidate at `[1 + h * FRAME_H + v]`, with a guard each end.
    pix: [u16; PIXELS + 2],
    /// Elevation box sums with [`BM_HALF_AZ`] azimuth wrap columns each side.
    el: [u16; (FRAME_W + 2 * BM_HALF_AZ) * FRAME_H],
    best: [u16; PIXELS],
    /// Index into [`BM_ORDER`] of each pixel's best candidate so far.
    best_k: [u8; PIXELS],
    disp: [[(i8, i8); FRAME_H]; FRAME_W],
    field: [[[f32; FRAME_H]; FRAME_W]; 2],
}

const PADDED_W: usize = FRAME_W + 2 * BM_RADIUS_AZ;
/// Pixels of a frame.
const PIXELS: usize = FRAME_W * FRAME_H;
const SHIFTED_LEN: usize = PADDED_W * FRAME_H;
const EL_SHIFTS: usize = 2 * BM_RADIUS_EL + 1;
/// Pixels per block of the elevation box: two columns.
const BOX_BLOCK: usize = 2 * FRAME_H;
/// Masks of the elevation box: the row above exists (all ones) or not (zero)...
const ABOVE: [u16; BOX_BLOCK] = row_masks(0);
/// ...and the row below.
const BELOW: [u16; BOX_BLOCK] = row_masks(FRAME_H - 1);

/// All ones except where the row within the column is `edge`.
const fn row_masks(edge: usize) -> [u16; BOX_BLOCK] {
    let mut m = [u16::MAX; BOX_BLOCK];
    let mut j = 0;
    while j < BOX_BLOCK {
        if j % FRAME_H == edge {
            m[j] = 0;
        }
        j += 1;
    }
    m
}

const _: () = {
    assert!(BM_CANDIDATES <= 256, "candidate indices are u8");
    // The fast kernel sums in u16: 3 channels x 255 x 15 block pixels.
    assert!(STACK * 255 * (2 * BM_HALF_AZ + 1) * (2 * BM_HALF_EL + 1) < u16::MAX as usize);
    assert!(BM_HALF_EL == 1, "the elevation box is written for 3 rows");
    assert!(BM_HALF_AZ == 2, "the azimuth box is written for 5 columns");
    assert!(STACK == 3, "the per-pixel costs are written for three channels");
    assert!(PIXELS.is_multiple_of(BOX_BLOCK));
};

/// Search order of the block matcher: `(d_az, d_el)`, zero first, then by squared length.
pub static BM_ORDER: [(i8, i8); BM_CANDIDATES] = candidates();

impl Default for BlockMatcher {
    fn default() -> Self {
        Self::new()
    }
}

impl BlockMatcher {
    /// A matcher with zeroed scratch.
    pub const fn new() -> Self {
        BlockMatcher {
            shifted: [[[0; SHIFTED_LEN]; EL_SHIFTS]; STACK],
            pix: [0; PIXELS + 2],
            el: [0; (FRAME_W + 2 * BM_HALF_AZ) * FRAME_H],
            best: [0; PIXELS],
            best_k: [0; PIXELS],
            disp: [[(0, 0); FRAME_H]; FRAME_W],
            field: [[[0.0; FRAME_H]; FRAME_W]; 2],
        }
    }

    /// The integer displacement `(d_az, d_el)` chosen for each 96 x 16 pixel by the last
    /// call.
    pub fn displacements(&self) -> &[[(i8, i8); FRAME_H]; FRAME_W] {
        &self.disp
    }

    /// Integer displacements only (no resample): what [`block_match_reference`] computes.
    pub fn match_pixels(&mut self, image0: &FrameStack<'_>, image1: &FrameStack<'_>) {
        crate::isa::vectorised(
            #[inline(always)]
            || self.match_on(image0, image1),
        )
    }

    /// [`BlockMatcher::match_pixels`]'s body, inlined into each instruction set's copy.
    #[inline(always)]
    fn match_on(&mut self, image0: &FrameStack<'_>, image1: &FrameStack<'_>) {
        // A column is one u128 (little-endian: row 0 in the low byte); moving it by `de`
        // rows is a shift that brings in zero rows.
        const _: () = assert!(FRAME_H == 16, "a column is one u128");
        for (planes, img) in self.shifted.iter_mut().zip(image1.iter()) {
            for hp in 0..PADDED_W {
                let col = u128::from_le_bytes(img.0[(hp + FRAME_W - BM_RADIUS_AZ) % FRAME_W]);
                for (s, plane) in planes.iter_mut().enumerate() {
                    let de = s as i32 - BM_RADIUS_EL as i32;
                    let moved = if de >= 0 { col >> (8 * de) } else { col << (8 * -de) };
                    plane[hp * FRAME_H..hp * FRAME_H + FRAME_H]
                        .copy_from_slice(&moved.to_le_bytes());
                }
            }
        }
        let a = image0.map(|f| f.0.as_flattened());
        self.best = [u16::MAX; PIXELS];
        self.best_k = [0; PIXELS];
        for (k, &(da, de)) in BM_ORDER.iter().enumerate() {
            let off = (BM_RADIUS_AZ as isize + da as isize) as usize * FRAME_H;
            let s = (BM_RADIUS_EL as isize + de as isize) as usize;
            let b = [0, 1, 2].map(|c| &self.shifted[c][s][off..off + PIXELS]);
            // Per-pixel sums of absolute differences over the three channels.
            let pix = &mut self.pix[1..=PIXELS];
            for i in 0..PIXELS {
                pix[i] = a[0][i].abs_diff(b[0][i]) as u16
                    + a[1][i].abs_diff(b[1][i]) as u16
                    + a[2][i].abs_diff(b[2][i]) as u16;
            }
            // Elevation box: three rows, those outside the frame masked off; two columns
            // per block.
            let wrap = BM_HALF_AZ * FRAME_H;
            let (pix, el) = (&self.pix, &mut self.el[wrap..wrap + PIXELS]);
            for (blk, e) in el.as_chunks_mut::<BOX_BLOCK>().0.iter_mut().enumerate() {
                let Some(p) = pix[blk * BOX_BLOCK..].first_chunk::<{ BOX_BLOCK + 2 }>() else {
                    continue; // never: `pix` has the guards
                };
                for j in 0..BOX_BLOCK {
                    e[j] = p[j + 1] + (p[j] & ABOVE[j]) + (p[j + 2] & BELOW[j]);
                }
            }
            self.el.copy_within(FRAME_W * FRAME_H..FRAME_W * FRAME_H + wrap, 0);
            self.el.copy_within(wrap..2 * wrap, FRAME_W * FRAME_H + wrap);
            // Azimuth box over the wrap columns, then keep the first smallest.
            let kk = k as u8;
            let el = &self.el;
            for i in 0..PIXELS {
                let sum = el[i]
                    + el[i + FRAME_H]
                    + el[i + 2 * FRAME_H]
                    + el[i + 3 * FRAME_H]
                    + el[i + 4 * FRAME_H];
                let better = ((sum < self.best[i]) as u8).wrapping_neg();
                self.best_k[i] = (kk & better) | (self.best_k[i] & !better);
                self.best[i] = self.best[i].min(sum);
            }
        }
        for (h, col) in self.disp.iter_mut().enumerate() {
            for (v, d) in col.iter_mut().enumerate() {
                *d = BM_ORDER[self.best_k[h * FRAME_H + v] as usize % BM_CANDIDATES];
            }
        }
    }
}

/// The block matcher's specification: for each pixel, each candidate in [`BM_ORDER`], the
/// block sum written out directly; the first smallest wins.
pub fn block_match_reference(
    image0: &FrameStack<'_>,
    image1: &FrameStack<'_>,
    disp: &mut [[(i8, i8); FRAME_H]; FRAME_W],
) {
    let (w, hgt) = (FRAME_W as isize, FRAME_H as isize);
    for h in 0..w {
        for v in 0..hgt {
            let mut best = (u32::MAX, (0i8, 0i8));
            for &(da, de) in BM_ORDER.iter() {
                let mut sad = 0u32;
                for a in -(BM_HALF_AZ as isize)..=BM_HALF_AZ as isize {
                    for b in -(BM_HALF_EL as isize)..=BM_HALF_EL as isize {
                        let vv = v + b;
                        if !(0..hgt).contains(&vv) {
                            continue; // block rows outside the frame count nothing
                        }
                        let h0 = (h + a).rem_euclid(w) as usize;
                        let h1 = (h + a + da as isize).rem_euclid(w) as usize;
                        let v1 = vv + de as isize;
                        for c in 0..STACK {
                            let p0 = image0[c].0[h0][vv as usize];
                            let p1 = if (0..hgt).contains(&v1) {
                                image1[c].0[h1][v1 as usize]
                            } else {
                                0
                            };
                            sad += p0.abs_diff(p1) as u32;
                        }
                    }
                }
                if sad < best.0 {
                    best = (sad, (da, de));
                }
            }
            disp[h as usize][v as usize] = best.1;
        }
    }
}

impl FlowEstimator for BlockMatcher {
    fn estimate(&mut self, image0: &FrameStack<'_>, image1: &FrameStack<'_>, out: &mut RawFlow) {
        self.match_pixels(image0, image1);
        for h in 0..FRAME_W {
            for v in 0..FRAME_H {
                let (da, de) = self.disp[h][v];
                self.field[0][h][v] = de as f32;
                self.field[1][h][v] = da as f32;
            }
        }
        FRAME_TO_MAP.apply(&self.field[0], &mut out.0[0]);
        FRAME_TO_MAP.apply(&self.field[1], &mut out.0[1]);
        out.0[2] = [[0.0; MAP_H]; MAP_W];
    }
}

/// No flow at all: the "without flow" ablation (every flow channel of the policy input zero
/// in training and in test).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NoFlow;

impl FlowEstimator for NoFlow {
    fn estimate(&mut self, _: &FrameStack<'_>, _: &FrameStack<'_>, out: &mut RawFlow) {
        *out = RawFlow::ZERO;
    }

    fn kind(&self) -> FlowKind {
        FlowKind::None
    }
}

/// The oldest three frames and the newest three.
fn pair_of(f: &PrimedRing<GreyFrame, FRAME_QUEUE_LEN>) -> (FrameStack<'_>, FrameStack<'_>) {
    let n = FRAME_QUEUE_LEN;
    ([f.get(0), f.get(1), f.get(2)], [f.get(n - 3), f.get(n - 2), f.get(n - 1)])
}

/// The whole flow stage: frame queue, estimator, 5-flow average, scaling.
#[derive(Clone)]
pub struct FlowStage<E> {
    frames: PrimedRing<GreyFrame, FRAME_QUEUE_LEN>,
    flows: PrimedRing<RawFlow, FLOW_AVG_LEN>,
    estimator: E,
    raw: RawFlow,
    out: PointFlow,
}

impl<E: FlowEstimator> FlowStage<E> {
    /// A stage around `estimator`, unprimed.
    pub const fn new(estimator: E) -> Self {
        FlowStage {
            frames: PrimedRing::new(GreyFrame::EMPTY),
            flows: PrimedRing::new(RawFlow::ZERO),
            estimator,
            raw: RawFlow::ZERO,
            out: PointFlow::ZERO,
        }
    }

    /// Empties both queues: the next tick refills them with copies of its frame and flow.
    pub fn reset(&mut self) {
        self.frames.reset();
        self.flows.reset();
        self.estimator.reset();
    }

    /// The frame queue (index 0 oldest).
    pub fn frames(&self) -> &PrimedRing<GreyFrame, FRAME_QUEUE_LEN> {
        &self.frames
    }

    /// The estimator.
    pub fn estimator(&self) -> &E {
        &self.estimator
    }

    /// The estimator, to change in place (for example to load a flow network's weights into
    /// a stage built where it will live); [`FlowStage::reset`] it afterwards.
    pub fn estimator_mut(&mut self) -> &mut E {
        &mut self.estimator
    }

    /// The last raw flow.
    pub fn raw(&self) -> &RawFlow {
        &self.raw
    }

    /// The last point flow.
    pub fn point_flow(&self) -> &PointFlow {
        &self.out
    }

    /// The pair the estimator sees: `(image0, image1)`.
    pub fn pair(&self) -> (FrameStack<'_>, FrameStack<'_>) {
        pair_of(&self.frames)
    }

    /// [`FlowStage::tick`], the estimator first shown the tick's fine grid and position
    /// ([`FlowEstimator::observe`]): what the pipeline runs.
    pub fn tick_observed(
        &mut self,
        frame: &FlowFrame,
        fine: &FineGrid,
        position_m: [f32; 3],
    ) -> &PointFlow {
        self.estimator.observe(fine, position_m);
        self.tick(frame)
    }

    /// Pushes the tick's frame and returns the point flow.
    pub fn tick(&mut self, frame: &FlowFrame) -> &PointFlow {
        self.frames.push(frame.quantise());
        let (image0, image1) = pair_of(&self.frames);
        self.estimator.estimate(&image0, &image1, &mut self.raw);
        // An estimator must return finite values; a non-finite one reads as no motion.
        for v in self.raw.0.iter_mut().flatten().flatten() {
            if !v.is_finite() {
                *v = 0.0;
            }
        }
        self.flows.push(self.raw);
        let scale: [f32; FLOW_CHANNELS] = [FLOW_SCALE_EL, FLOW_SCALE_AZ, FLOW_SCALE_RANGE_M];
        let mean = self.estimator.averaged();
        for (ch, s) in scale.iter().enumerate() {
            for w in 0..MAP_W {
                for h in 0..MAP_H {
                    self.out.0[ch][w][h] = if mean {
                        let mut sum = 0.0f32;
                        for fl in self.flows.iter() {
                            sum += fl.0[ch][w][h];
                        }
                        sum / FLOW_AVG_LEN as f32 / s
                    } else {
                        self.raw.0[ch][w][h] / s
                    };
                }
            }
        }
        &self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_declared_flow_stage_matches_the_same_stage_however_named() {
        use super::{declared_flow_stage as name, flow_stage_matches as same};
        assert_eq!(name("association-rigid-7"), "association-rigid-7");
        assert_eq!(name("none"), "none");
        assert_eq!(name("block"), "block");
        assert_eq!(name("models/flow.p2mm"), "network");
        assert_eq!(name("association-rigid-0"), "network", "not a stage: a file of that name");
        assert!(same("association-rigid", "association-rigid-10"));
        assert!(same("association-rigid-7", "association-rigid-7"));
        assert!(!same("association-rigid-7", "association-rigid"));
        assert!(!same("association-rigid-7", "association-7"));
        assert!(!same("association-rigid-7", "none"));
        assert!(same("none", "none") && !same("none", "block") && !same("none", "x.p2mm"));
        assert!(same("network", "models/flow.p2mm") && !same("network", "none"));
        assert!(!same("network", "association-rigid-7"));
        assert!(!same("warp-drive", "warp-drive"), "an unknown declaration matches nothing");
    }

    /// A fully textured frame (hashed grey levels), shifted by whole pixels.
    fn scene(shift_az: isize, shift_el: isize) -> GreyFrame {
        let mut f = GreyFrame::EMPTY;
        for h in 0..FRAME_W {
            for v in 0..FRAME_H {
                let hs = (h as isize - shift_az).rem_euclid(FRAME_W as isize) as usize;
                let vs = v as isize - shift_el;
                if !(0..FRAME_H as isize).contains(&vs) {
                    continue;
                }
                let vs = vs as usize;
                let x = (hs as u32).wrapping_mul(2_654_435_761) ^ (vs as u32).wrapping_mul(40_503);
                f.0[h][v] = (x.wrapping_mul(0x9E37_79B9) >> 24) as u8 | 1;
            }
        }
        f
    }

    #[test]
    fn recovers_a_known_shift_including_wraparound() {
        let mut bm = BlockMatcher::new();
        let a = scene(0, 0);
        let b = scene(3, 1);
        let mut out = RawFlow::ZERO;
        bm.estimate(&[&a, &a, &a], &[&b, &b, &b], &mut out);
        let d = bm.displacements();
        let mut right = 0;
        for h in 0..FRAME_W {
            for v in 2..FRAME_H - 2 {
                if d[h][v] == (3, 1) {
                    right += 1;
                }
            }
        }
        assert!(right > (FRAME_W * (FRAME_H - 4)) * 95 / 100, "{right}");
        // Wrapped columns (h near 0 and 95) included.
        assert_eq!(d[0][8], (3, 1));
        assert_eq!(d[95][8], (3, 1));
        let mean_az: f32 = out.0[1].iter().flatten().sum::<f32>() / (MAP_W * MAP_H) as f32;
        assert!((mean_az - 3.0).abs() < 0.3, "{mean_az}");
    }

    /// The fast kernel agrees with the reference on random, sparse and shifted frames.
    #[test]
    fn fast_kernel_matches_reference() {
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let mut bm = BlockMatcher::new();
        let mut want = [[(0i8, 0i8); FRAME_H]; FRAME_W];
        for case in 0..12 {
            let mut frames = [GreyFrame::EMPTY; 6];
            for f in frames.iter_mut() {
                for h in 0..FRAME_W {
                    for v in 0..FRAME_H {
                        let r = next();
                        f.0[h][v] = match case % 4 {
                            0 => r as u8,
                            1 => {
                                if r % 5 == 0 {
                                    (r >> 8) as u8
                                } else {
                                    0
                                }
                            }
                            2 => {
                                if (h / 8 + v / 4) % 2 == 0 {
                                    200
                                } else {
                                    10
                                }
                            }
                            _ => 255,
                        };
                    }
                }
            }
            if case % 3 == 0 {
                // A shifted copy, so there is a true displacement to find.
                for k in 0..3 {
                    frames[3 + k] = scene(0, 0);
                    frames[k] = scene(-2, 1);
                }
            }
            let (a, b) = frames.split_at(3);
            let s0 = [&a[0], &a[1], &a[2]];
            let s1 = [&b[0], &b[1], &b[2]];
            bm.match_pixels(&s0, &s1);
            block_match_reference(&s0, &s1, &mut want);
            assert_eq!(bm.displacements(), &want, "case {case}");
        }
    }

    #[test]
    fn empty_frames_give_zero_flow() {
        let mut bm = BlockMatcher::new();
        let e = GreyFrame::EMPTY;
        let mut out = RawFlow([[[9.0; MAP_H]; MAP_W]; FLOW_CHANNELS]);
        bm.estimate(&[&e, &e, &e], &[&e, &e, &e], &mut out);
        assert_eq!(out, RawFlow::ZERO);
    }

    #[test]
    fn stage_starts_with_no_motion_and_scales_channels() {
        struct Constant;
        impl FlowEstimator for Constant {
            fn estimate(&mut self, _: &FrameStack<'_>, _: &FrameStack<'_>, out: &mut RawFlow) {
                *out =
                    RawFlow([[[3.6; MAP_H]; MAP_W], [[0.6; MAP_H]; MAP_W], [[-5.0; MAP_H]; MAP_W]]);
            }
        }
        let mut st = FlowStage::new(Constant);
        let pf = *st.tick(&FlowFrame::EMPTY);
        assert!(pf.0[0].iter().flatten().all(|v| (*v - 1.0).abs() < 1e-6));
        assert!(pf.0[1].iter().flatten().all(|v| (*v - 1.0).abs() < 1e-6));
        assert!(pf.0[2].iter().flatten().all(|v| (*v + 2.0).abs() < 1e-6), "-5 m / 2.5 m");

        let mut st = FlowStage::new(BlockMatcher::new());
        let mut f = FlowFrame::EMPTY;
        f.0[10][5] = 200.0;
        st.tick(&f);
        assert!(st.frames().iter().all(|g| g.0[10][5] == 200));
        assert_eq!(*st.point_flow(), PointFlow::ZERO);
        st.reset();
        st.tick(&FlowFrame::EMPTY);
        assert!(st.frames().iter().all(|g| *g == GreyFrame::EMPTY));
    }

    #[test]
    fn an_estimator_that_smooths_its_own_is_reported_without_the_mean() {
        /// Reports the tick count on every channel; `mean` says whether the stage averages.
        struct Count(f32, bool);
        impl FlowEstimator for Count {
            fn estimate(&mut self, _: &FrameStack<'_>, _: &FrameStack<'_>, out: &mut RawFlow) {
                self.0 += 1.0;
                *out = RawFlow([[[self.0; MAP_H]; MAP_W]; FLOW_CHANNELS]);
            }
            fn averaged(&self) -> bool {
                self.1
            }
        }
        let (mut mean, mut last) =
            (FlowStage::new(Count(0.0, true)), FlowStage::new(Count(0.0, false)));
        for _ in 0..10 {
            mean.tick(&FlowFrame::EMPTY);
            last.tick(&FlowFrame::EMPTY);
        }
        // Ticks 6..=10 averaged: 8; the last alone: 10 (in the scaled units).
        assert!((mean.point_flow().0[0][0][0] * FLOW_SCALE_EL - 8.0).abs() < 1e-5);
        assert!((last.point_flow().0[0][0][0] * FLOW_SCALE_EL - 10.0).abs() < 1e-5);
        assert!((last.point_flow().0[2][3][1] * FLOW_SCALE_RANGE_M - 10.0).abs() < 1e-5);
    }
}
