//! The int8 point-flow network ("range-flow-q"), a [`FlowEstimator`] for the flow stage.
//!
//! ```text
//! stack (3 grey frames, 96 x 16, u8)
//!   -> e1: 3x3 conv stride 2, 3 -> 12, ReLU          (48 x 8)
//!   -> e2: 3x3 conv, 12 -> 12, ReLU
//!   -> e3: 3x3 conv, 12 -> 12, linear: the features
//! features(image0), features(image1)
//!   -> correlation over azimuth -16..=16 (circular) x elevation -1..=1: 99 channels
//!   -> d1: 1x1 conv over [correlation, features(image0)] (111) -> 16, ReLU
//!   -> d2: 3x3 conv, 16 -> 16, ReLU
//!   -> d3: 3x3 conv, 16 -> 2 or 3, int32, times the per-channel output scale: flow in
//!      96 x 16 pixels at 48 x 8, channel 0 elevation, 1 azimuth, and where the model has
//!      it, channel 2 the change of range over the pair in metres
//!   -> bilinear 48 x 8 -> 36 x 6 (align_corners = False): the stage's RawFlow
//! ```
//!
//! The model file declares d3's outputs ([`QFlowWeights::outputs`]): 2 ([`OUT_FLOW`], the
//! paper's optical flow) or 3 ([`OUT_RANGE`], range flow: the third channel estimates
//! what `crate::rangeflow`'s baseline computes from the frames, trained on the exact
//! change of range). Every family computes [`OUT_SLOTS`] d3 channels, the slots past the
//! model's outputs with zero weights, so both layouts run the same kernels and give the
//! same integers on every family.
//!
//! The azimuth search of +-16 cells at 48 x 8 is +-32 pixels of the 96 x 16 frame: the
//! simulator's exact flow has its 99th percentile near 25-28 pixels over the stage's 0.5 s
//! (`p2m flow-eval`), far beyond block matching's +-6.
//!
//! The features of `image1` are kept for 26 ticks: 25 ticks later the same three frames are
//! the stage's `image0` and their features are reused (checked by comparing the frames, so a
//! reset or the start-up copies are recomputed, never wrong). Per tick that is one encoder
//! (1.12 M multiply-accumulates), the correlation (0.46 M) and the decoder (1.6 M).
//!
//! The estimator runs one family of fast kernels ([`Kernels`]), chosen once when a model is
//! loaded (the fastest this CPU has, or the one [`QFlow::select`] asked for) and kept in the
//! estimator: on x86_64 with AVX-512 VNNI the quad kernels (`qflow/quads.rs`: maps as
//! channel quads of bytes, `vpdpbusd` on 512 bits), with AVX-VNNI but no AVX-512 the same
//! kernels on 256 bits, with AVX2 alone the pair kernels on 256-bit vectors
//! (`qflow/avx2.rs`), on aarch64 with the dot-product instructions the quad kernels on
//! NEON (`qflow/sdot.rs`, `sdot`; [`declare_dotprod`] says the CPU has them, or a build for
//! such a CPU), elsewhere the portable pair kernels of [`crate::qpair`] (maps as channel
//! pairs, rows along elevation, the cached features as int8 pairs; `qflow/pairs.rs`; plain
//! NEON on aarch64). `P2M_PORTABLE_KERNELS=1` at build time pins the portable family (no
//! fast family is compiled: firmware that wants one code path).
//! [`QFlow::run_reference`] runs the reference kernels of [`crate::qnn`] on the core's
//! usual layout, and the tests hold every family to the same integers.

use crate::dims::{FRAME_H, FRAME_W, MAP_H, MAP_W, STACK};
use crate::flow::{FlowEstimator, FlowKind, FrameStack, RawFlow};
use crate::image::{GreyFrame, Resize};
use crate::model::{Dtype, ModelError, ModelKind, ModelView};
use crate::qnn::{conv1x1_cat, conv3x3, conv3x3_raw, correlate, valid_multiplier, Requant};
use crate::qpair::Scale;

#[cfg(p2m_fast_x86)]
mod avx2;
mod kernels;
mod pairs;
#[cfg(any(p2m_fast_x86, p2m_fast_arm))]
mod quadmaps;
#[cfg(p2m_fast_x86)]
mod quads;
#[cfg(p2m_fast_arm)]
mod sdot;
mod weights;

pub use kernels::{declare_dotprod, Kernels, Unavailable};
pub use weights::{QFlowWeights, QFLOW_TENSORS};

/// Feature map width (azimuth).
pub const QW: usize = FRAME_W / 2;
/// Feature map height (elevation).
pub const QH: usize = FRAME_H / 2;
/// Encoder channels.
pub const ENC: usize = 12;
/// Correlation radius along azimuth, feature cells.
pub const R_AZ: usize = 16;
/// Correlation radius along elevation, feature cells.
pub const R_EL: usize = 1;
/// Correlation channels.
pub const CORR: usize = (2 * R_AZ + 1) * (2 * R_EL + 1);
/// Decoder channels.
pub const DEC: usize = 16;
/// d3's outputs in the paper's form: elevation and azimuth flow.
pub const OUT_FLOW: usize = 2;
/// d3's outputs with range flow: elevation, azimuth, change of range.
pub const OUT_RANGE: usize = 3;
/// d3 channels every kernel family computes (the pair families take output channels in
/// pairs); slots past a model's outputs hold zero weights.
pub const OUT_SLOTS: usize = 4;
/// Largest bias magnitude a file may hold: with every accumulator below 2^22 in magnitude
/// (at most 144 products of 128 x 128, or 27 of 255 x 128), bias plus sum cannot overflow
/// i32.
pub const BIAS_MAX: i32 = 1 << 30;

/// Ticks between the stage's two stacks plus one: how many encoded stacks are kept.
pub const CACHE: usize = crate::dims::FLOW_GAP + 1;

const _: () = {
    assert!(OUT_SLOTS >= OUT_RANGE && crate::dims::FLOW_CHANNELS == OUT_RANGE);
    assert!(FRAME_W.is_multiple_of(2) && FRAME_H.is_multiple_of(2));
    assert!(2 * R_AZ < QW && R_EL < QH);
};

type Feat<const C: usize> = [[[i8; QH]; QW]; C];
type Stack = [[[u8; FRAME_H]; FRAME_W]; STACK];

/// The reference kernels' intermediate maps.
#[derive(Clone)]
struct Scratch {
    e1: Feat<ENC>,
    e2: Feat<ENC>,
    corr: Feat<CORR>,
    d1: Feat<DEC>,
    d2: Feat<DEC>,
    acc: [[[i32; QH]; QW]; OUT_SLOTS],
    flow: [[[f32; QH]; QW]; OUT_SLOTS],
}

/// Bytes of one stack's encoded features, in the running family's layout.
const FEATURE_BYTES: usize = ENC * QW * QH;

/// Encoded features as the cache keeps them: bytes every family reads in its own layout
/// (channel pairs of `i8` for the pair families, channel quads for the quad family).
type Features = [u8; FEATURE_BYTES];

const NO_FEATURES: Features = [0; FEATURE_BYTES];

const _: () = {
    assert!(core::mem::size_of::<pairs::Features>() == FEATURE_BYTES);
    #[cfg(p2m_fast_x86)]
    assert!(core::mem::size_of::<quads::Features>() == FEATURE_BYTES);
    #[cfg(p2m_fast_arm)]
    assert!(core::mem::size_of::<sdot::Features>() == FEATURE_BYTES);
};

/// The fast kernels of one family with their packed weights and maps.
// No heap in core: the estimator holds the largest family's maps (190 KB; the whole
// estimator stays under 512 KiB, a test holds it) whichever family runs.
#[allow(clippy::large_enum_variant)]
#[derive(Clone)]
enum Engine {
    /// The pair families (portable and AVX2 share layouts, packing and glue).
    Pairs { ops: PairFamily, packed: pairs::Packed, maps: pairs::Maps },
    /// The quad families (AVX-512 VNNI, AVX-VNNI: one layout, packing and glue).
    #[cfg(p2m_fast_x86)]
    Quads { isa: quads::Quad, packed: quads::Packed, maps: quads::Maps },
    /// The quad family on aarch64 (NEON with the dot-product instructions).
    #[cfg(p2m_fast_arm)]
    Sdot { dot: sdot::Dotprod, packed: sdot::Packed, maps: sdot::Maps },
}

/// Which instructions run the pair kernels (a token for the ones that need the CPU's word).
#[derive(Clone, Copy)]
enum PairFamily {
    Portable,
    #[cfg(p2m_fast_x86)]
    Avx2(crate::qpair::avx2::Avx2),
}

impl Engine {
    const PORTABLE: Engine = Engine::Pairs {
        ops: PairFamily::Portable,
        packed: pairs::Packed::ZERO,
        maps: pairs::Maps::ZERO,
    };

    /// The engine of `k`, with nothing packed; `None` where `k` is not available.
    fn new(k: Kernels) -> Option<Engine> {
        match k {
            Kernels::Portable => Some(Engine::PORTABLE),
            #[cfg(p2m_fast_x86)]
            Kernels::Avx2 => crate::qpair::avx2::Avx2::detect().map(|a| Engine::Pairs {
                ops: PairFamily::Avx2(a),
                packed: pairs::Packed::ZERO,
                maps: pairs::Maps::ZERO,
            }),
            #[cfg(p2m_fast_x86)]
            Kernels::AvxVnni => quads::AvxVnni::detect().map(|o| Engine::Quads {
                isa: quads::Quad::Avx(o),
                packed: quads::Packed::ZERO,
                maps: quads::Maps::ZERO,
            }),
            #[cfg(p2m_fast_x86)]
            Kernels::Avx512Vnni => quads::Vnni::detect().map(|o| Engine::Quads {
                isa: quads::Quad::Avx512(o),
                packed: quads::Packed::ZERO,
                maps: quads::Maps::ZERO,
            }),
            #[cfg(p2m_fast_arm)]
            Kernels::NeonDotprod => sdot::Dotprod::detect().map(|dot| Engine::Sdot {
                dot,
                packed: sdot::Packed::ZERO,
                maps: sdot::Maps::ZERO,
            }),
            #[allow(unreachable_patterns)]
            _ => None,
        }
    }

    fn kernels(&self) -> Kernels {
        match self {
            Engine::Pairs { ops: PairFamily::Portable, .. } => Kernels::Portable,
            #[cfg(p2m_fast_x86)]
            Engine::Pairs { ops: PairFamily::Avx2(_), .. } => Kernels::Avx2,
            #[cfg(p2m_fast_x86)]
            Engine::Quads { isa: quads::Quad::Avx(_), .. } => Kernels::AvxVnni,
            #[cfg(p2m_fast_x86)]
            Engine::Quads { isa: quads::Quad::Avx512(_), .. } => Kernels::Avx512Vnni,
            #[cfg(p2m_fast_arm)]
            Engine::Sdot { .. } => Kernels::NeonDotprod,
        }
    }

    fn pack(&mut self, w: &QFlowWeights) {
        match self {
            Engine::Pairs { packed, .. } => packed.pack(w),
            #[cfg(p2m_fast_x86)]
            Engine::Quads { packed, .. } => packed.pack(w),
            #[cfg(p2m_fast_arm)]
            Engine::Sdot { packed, .. } => packed.pack(w),
        }
    }

    /// The encoder on `stack`, features into `out`.
    fn encode(&mut self, q: &QFlowWeights, stack: &Stack, out: &mut Features) {
        match self {
            Engine::Pairs { ops, packed, maps } => {
                let out = bytemuck::cast_mut(out);
                match *ops {
                    PairFamily::Portable => pairs::encode_portable(packed, q, maps, stack, out),
                    #[cfg(p2m_fast_x86)]
                    PairFamily::Avx2(o) => avx2::encode(o, packed, q, maps, stack, out),
                }
            }
            #[cfg(p2m_fast_x86)]
            Engine::Quads { isa, packed, maps } => {
                quads::encode(*isa, packed, q, maps, stack, bytemuck::cast_mut(out))
            }
            #[cfg(p2m_fast_arm)]
            Engine::Sdot { dot, packed, maps } => {
                sdot::encode(*dot, packed, q, maps, stack, bytemuck::cast_mut(out))
            }
        }
    }

    /// The decoder on two encodings: d3's accumulators into `acc`.
    fn decode(
        &mut self,
        q: &QFlowWeights,
        f0: &Features,
        f1: &Features,
        acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
    ) {
        match self {
            Engine::Pairs { ops, packed, maps } => {
                let (f0, f1) = (bytemuck::cast_ref(f0), bytemuck::cast_ref(f1));
                match *ops {
                    PairFamily::Portable => pairs::decode_portable(packed, q, maps, f0, f1, acc),
                    #[cfg(p2m_fast_x86)]
                    PairFamily::Avx2(o) => avx2::decode(o, packed, q, maps, f0, f1, acc),
                }
            }
            #[cfg(p2m_fast_x86)]
            Engine::Quads { isa, packed, maps } => {
                let (f0, f1) = (bytemuck::cast_ref(f0), bytemuck::cast_ref(f1));
                quads::decode(*isa, packed, q, maps, f0, f1, acc)
            }
            #[cfg(p2m_fast_arm)]
            Engine::Sdot { dot, packed, maps } => {
                let (f0, f1) = (bytemuck::cast_ref(f0), bytemuck::cast_ref(f1));
                sdot::decode(*dot, packed, q, maps, f0, f1, acc)
            }
        }
    }

    /// Reference-layout features in this family's layout.
    #[cfg(test)]
    fn features_from(&self, f: &Feat<ENC>) -> Features {
        match self {
            Engine::Pairs { .. } => bytemuck::cast(pairs::features_from(f)),
            #[cfg(p2m_fast_x86)]
            Engine::Quads { .. } => bytemuck::cast(quads::features_from(f)),
            #[cfg(p2m_fast_arm)]
            Engine::Sdot { .. } => bytemuck::cast(sdot::features_from(f)),
        }
    }
}

/// One cached encoding: the stack it was computed from and its features.
#[derive(Clone)]
struct Cached {
    valid: bool,
    stack: Stack,
    feat: Features,
}

impl Cached {
    const EMPTY: Cached =
        Cached { valid: false, stack: [[[0; FRAME_H]; FRAME_W]; STACK], feat: NO_FEATURES };
}

/// The int8 flow network as an estimator: weights (as loaded and as the fast kernels read
/// them), the feature cache (26 stacks and their features, 240 KB), the fast kernels' maps
/// and the reference kernels' scratch; under 512 KiB in all (a test holds it there): keep
/// it in a `static` or a `Box`.
#[derive(Clone)]
pub struct QFlow {
    w: QFlowWeights,
    /// The family asked for by [`QFlow::select`]; `None`: the best, chosen at [`QFlow::load`].
    asked: Option<Kernels>,
    engine: Engine,
    cache: [Cached; CACHE],
    tick: usize,
    s: Scratch,
    /// image0's frames and features when the cache does not hold them (kept here, not on
    /// the stack of a tick).
    stack0: Stack,
    feat0: Features,
    /// Encodings computed, and reused from the cache.
    pub encodes: u32,
    /// Encodings found in the cache.
    pub reused: u32,
}

static TO_MAP: Resize<QW, QH, MAP_W, MAP_H> = Resize::new();

/// Copies a frame stack's frames into `dst`.
fn copy_stack(dst: &mut Stack, s: &FrameStack<'_>) {
    for (d, g) in dst.iter_mut().zip(s.iter()) {
        *d = g.0;
    }
}

/// Whether `a` holds the frames of `s`.
fn same_stack(a: &Stack, s: &FrameStack<'_>) -> bool {
    a.iter().zip(s.iter()).all(|(x, g)| *x == g.0)
}

fn stack_of(s: &FrameStack<'_>) -> Stack {
    let f = |g: &GreyFrame| g.0;
    [f(s[0]), f(s[1]), f(s[2])]
}

/// The encoder with the reference kernels.
fn encode_reference(w: &QFlowWeights, s: &mut Scratch, stack: &Stack, out: &mut Feat<ENC>) {
    conv3x3::<u8, STACK, FRAME_W, FRAME_H, ENC, QW, QH, 2>(stack, &w.e1_w, &w.e1, true, &mut s.e1);
    conv3x3::<i8, ENC, QW, QH, ENC, QW, QH, 1>(&s.e1, &w.e2_w, &w.e2, true, &mut s.e2);
    conv3x3::<i8, ENC, QW, QH, ENC, QW, QH, 1>(&s.e2, &w.e3_w, &w.e3, false, out);
}

impl QFlow {
    /// A network with zero weights (outputs zero flow) until [`QFlow::load`].
    pub const ZERO: QFlow = QFlow {
        w: QFlowWeights::ZERO,
        asked: None,
        engine: Engine::PORTABLE,
        cache: [Cached::EMPTY; CACHE],
        tick: 0,
        s: Scratch {
            e1: [[[0; QH]; QW]; ENC],
            e2: [[[0; QH]; QW]; ENC],
            corr: [[[0; QH]; QW]; CORR],
            d1: [[[0; QH]; QW]; DEC],
            d2: [[[0; QH]; QW]; DEC],
            acc: [[[0; QH]; QW]; OUT_SLOTS],
            flow: [[[0.0; QH]; QW]; OUT_SLOTS],
        },
        stack0: [[[0; FRAME_H]; FRAME_W]; STACK],
        feat0: NO_FEATURES,
        encodes: 0,
        reused: 0,
    };

    /// Loads a flow model file (see [`QFlowWeights::load`]) and empties the cache. The
    /// kernels are the family [`QFlow::select`] asked for, or else the fastest this CPU has
    /// ([`Kernels::best`], decided here, once).
    ///
    /// # Errors
    /// The first problem, typed; the network is then unchanged.
    pub fn load(&mut self, bytes: &[u8]) -> Result<(), ModelError> {
        let view = ModelView::parse(bytes)?;
        let mut w = QFlowWeights::ZERO;
        w.load(&view)?;
        self.w = w;
        let k = self.asked.unwrap_or_else(Kernels::best);
        if self.engine.kernels() != k {
            // `k` is available: `select` checked it, `best` returns an available family.
            self.engine = Engine::new(k).unwrap_or(Engine::PORTABLE);
        }
        self.repack();
        Ok(())
    }

    /// Runs the kernels of family `k` from now on (the same integers, at its speed), for a
    /// model loaded before or after.
    ///
    /// # Errors
    /// [`Unavailable`] where this build or CPU has no such family; nothing changes then.
    pub fn select(&mut self, k: Kernels) -> Result<(), Unavailable> {
        self.engine = Engine::new(k).ok_or(Unavailable(k))?;
        self.asked = Some(k);
        self.repack();
        Ok(())
    }

    /// The family the estimator runs.
    pub fn kernels(&self) -> Kernels {
        self.engine.kernels()
    }

    /// Packs the weights for the engine and empties the cache (its features are in the
    /// engine's layout).
    fn repack(&mut self) {
        self.engine.pack(&self.w);
        for c in &mut self.cache {
            c.valid = false;
        }
    }

    /// The weights.
    pub fn weights(&self) -> &QFlowWeights {
        &self.w
    }

    /// The last d3 accumulators of the model's outputs (for bit-exact comparisons with the
    /// trainer).
    pub fn last_accumulators(&self) -> &[[[i32; QH]; QW]] {
        &self.s.acc[..self.w.outputs()]
    }

    /// The last outputs at 48 x 8: flow in pixels, range change in metres.
    pub fn last_flow(&self) -> &[[[f32; QH]; QW]] {
        &self.s.flow[..self.w.outputs()]
    }

    /// The decoder on two encodings with the reference kernels.
    fn decode_reference(w: &QFlowWeights, s: &mut Scratch, f0: &Feat<ENC>, f1: &Feat<ENC>) {
        correlate::<ENC, QW, QH, R_AZ, R_EL, CORR>(f0, f1, w.corr_m0, w.corr_shift, &mut s.corr);
        conv1x1_cat::<CORR, ENC, QW, QH, DEC>(
            &s.corr, f0, &w.d1_wc, &w.d1_wf, &w.d1, true, &mut s.d1,
        );
        conv3x3::<i8, DEC, QW, QH, DEC, QW, QH, 1>(&s.d1, &w.d2_w, &w.d2, true, &mut s.d2);
        conv3x3_raw::<DEC, QW, QH, OUT_SLOTS>(&s.d2, &w.d3_w, &w.d3_b, &mut s.acc);
    }

    /// The whole network on two stacks with the reference kernels, no cache; the
    /// accumulators are then in [`QFlow::last_accumulators`] (tests hold the fast path to it).
    pub fn run_reference(&mut self, image0: &FrameStack<'_>, image1: &FrameStack<'_>) {
        let (s0, s1) = (stack_of(image0), stack_of(image1));
        let mut f0 = [[[0; QH]; QW]; ENC];
        let mut f1 = [[[0; QH]; QW]; ENC];
        encode_reference(&self.w, &mut self.s, &s0, &mut f0);
        encode_reference(&self.w, &mut self.s, &s1, &mut f1);
        Self::decode_reference(&self.w, &mut self.s, &f0, &f1);
    }

    /// Runs the whole network on two stacks without the cache; the accumulators are then in
    /// [`QFlow::last_accumulators`].
    pub fn run_uncached(&mut self, image0: &FrameStack<'_>, image1: &FrameStack<'_>) {
        let (s0, s1) = (stack_of(image0), stack_of(image1));
        let (mut f0, mut f1) = (NO_FEATURES, NO_FEATURES);
        let QFlow { w, engine, s, .. } = self;
        engine.encode(w, &s0, &mut f0);
        engine.encode(w, &s1, &mut f1);
        engine.decode(w, &f0, &f1, &mut s.acc);
    }
}

impl FlowEstimator for QFlow {
    fn kind(&self) -> FlowKind {
        if self.w.range_flow {
            FlowKind::ImageAndRange
        } else {
            FlowKind::Image
        }
    }

    fn estimate(&mut self, image0: &FrameStack<'_>, image1: &FrameStack<'_>, out: &mut RawFlow) {
        // The slot of this tick, and the one written CACHE - 1 = 25 ticks ago (the tick is
        // kept modulo CACHE: no counter to overflow in a long flight).
        let now = self.tick % CACHE;
        let then = (now + 1) % CACHE;
        self.tick = then;
        // In place, field by field: a tick's stack holds no copy of frames or features.
        let QFlow { w, engine, cache, s, stack0, feat0, encodes, reused, .. } = self;
        // image1's features, cached for when these frames are image0.
        let slot = &mut cache[now];
        copy_stack(&mut slot.stack, image1);
        engine.encode(w, &slot.stack, &mut slot.feat);
        slot.valid = true;
        *encodes = encodes.saturating_add(1);
        let (old, new) = (&cache[then], &cache[now]);
        let f0 = if old.valid && same_stack(&old.stack, image0) {
            *reused = reused.saturating_add(1);
            &old.feat
        } else if same_stack(&new.stack, image0) {
            &new.feat
        } else {
            copy_stack(stack0, image0);
            engine.encode(w, stack0, feat0);
            *encodes = encodes.saturating_add(1);
            &*feat0
        };
        engine.decode(w, f0, &new.feat, &mut s.acc);
        let n = self.w.outputs();
        for c in 0..n {
            for a in 0..QW {
                for e in 0..QH {
                    self.s.flow[c][a][e] = self.s.acc[c][a][e] as f32 * self.w.out_scale[c];
                }
            }
            TO_MAP.apply(&self.s.flow[c], &mut out.0[c]);
        }
        for ch in out.0.iter_mut().skip(n) {
            *ch = [[0.0; MAP_H]; MAP_W];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::boxed::Box;
    use std::vec;

    fn rng(seed: u32) -> impl FnMut() -> u32 {
        let mut x = seed.wrapping_mul(2_654_435_761) | 1;
        move || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            x
        }
    }

    /// Random weights (shifts to be calibrated: [`calibrate`]); odd seeds give range-flow
    /// models (three outputs), even seeds the paper's two.
    fn random_weights(seed: u32) -> Box<QFlowWeights> {
        let mut r = rng(seed);
        let mut w = Box::new(QFlowWeights::ZERO);
        w.range_flow = seed % 2 == 1;
        let n = w.outputs();
        let mut small = || ((r() % 61) as i32 - 30) as i8;
        for v in w.e1_w.as_flattened_mut().as_flattened_mut().as_flattened_mut() {
            *v = small();
        }
        for v in w.e2_w.as_flattened_mut().as_flattened_mut().as_flattened_mut() {
            *v = small();
        }
        for v in w.e3_w.as_flattened_mut().as_flattened_mut().as_flattened_mut() {
            *v = small();
        }
        for v in w.d1_wc.as_flattened_mut() {
            *v = small();
        }
        for v in w.d1_wf.as_flattened_mut() {
            *v = small();
        }
        for v in w.d2_w.as_flattened_mut().as_flattened_mut().as_flattened_mut() {
            *v = small();
        }
        for v in w.d3_w[..n].as_flattened_mut().as_flattened_mut().as_flattened_mut() {
            *v = small();
        }
        let mut r = rng(seed ^ 77);
        fn set<const C: usize>(q: &mut Requant<C>, r: &mut impl FnMut() -> u32, shift: u8) {
            for c in 0..C {
                q.bias[c] = (r() % 2001) as i32 - 1000;
                q.m0[c] = (1 << 30) + (r() >> 2) as i32;
                q.shift[c] = shift;
            }
        }
        set(&mut w.e1, &mut r, 9);
        set(&mut w.e2, &mut r, 9);
        set(&mut w.e3, &mut r, 9);
        set(&mut w.d1, &mut r, 9);
        set(&mut w.d2, &mut r, 9);
        w.corr_m0 = 1 << 30;
        w.corr_shift = 9;
        w.d3_b[..n].copy_from_slice(&[100, -100, 50][..n]);
        w.out_scale[..n].copy_from_slice(&[1e-3, 2e-3, 5e-4][..n]);
        w
    }

    /// The share of a map's values that are neither zero nor at the int8 clamp.
    fn informative(m: &[i8]) -> f64 {
        m.iter().filter(|&&v| v != 0 && v != 127 && v != -128).count() as f64 / m.len() as f64
    }

    /// Calibrates `w`'s right shifts on two stacks, layer by layer as a quantiser would: the
    /// shift that leaves the most of the layer's outputs neither zero nor clamped (e3, whose
    /// map the scratch does not keep, takes e2's).
    fn calibrate(w: &mut QFlowWeights, a: &FrameStack<'_>, b: &FrameStack<'_>) {
        let mut q = Box::new(QFlow::ZERO);
        for layer in 0..5 {
            let mut best = (-1.0, 0u8);
            for shift in 0..24u8 {
                match layer {
                    0 => w.e1.shift = [shift; ENC],
                    1 => w.e2.shift = [shift; ENC],
                    2 => w.corr_shift = shift,
                    3 => w.d1.shift = [shift; DEC],
                    _ => w.d2.shift = [shift; DEC],
                }
                w.e3.shift = w.e2.shift;
                q.w = w.clone();
                q.run_reference(a, b);
                let m: &[i8] = match layer {
                    0 => q.s.e1.as_flattened().as_flattened(),
                    1 => q.s.e2.as_flattened().as_flattened(),
                    2 => q.s.corr.as_flattened().as_flattened(),
                    3 => q.s.d1.as_flattened().as_flattened(),
                    _ => q.s.d2.as_flattened().as_flattened(),
                };
                let f = informative(m);
                if f > best.0 {
                    best = (f, shift);
                }
            }
            match layer {
                0 => w.e1.shift = [best.1; ENC],
                1 => w.e2.shift = [best.1; ENC],
                2 => w.corr_shift = best.1,
                3 => w.d1.shift = [best.1; DEC],
                _ => w.d2.shift = [best.1; DEC],
            }
            w.e3.shift = w.e2.shift;
        }
    }

    /// Asserts that each requantised map of the last reference run (image1's encoder layers,
    /// the correlation, d1, d2) is active: at least 30 % nonzero, at most 20 % at the int8
    /// clamp, and at least 16 distinct values, so that a wrong index in any layer of the fast
    /// path changes the integers the tests compare.
    fn assert_active(q: &QFlow, what: &str) {
        let maps: [(&str, &[i8]); 5] = [
            ("e1", q.s.e1.as_flattened().as_flattened()),
            ("e2", q.s.e2.as_flattened().as_flattened()),
            ("corr", q.s.corr.as_flattened().as_flattened()),
            ("d1", q.s.d1.as_flattened().as_flattened()),
            ("d2", q.s.d2.as_flattened().as_flattened()),
        ];
        for (name, m) in maps {
            let n = m.len() as f64;
            let nonzero = m.iter().filter(|&&v| v != 0).count() as f64 / n;
            let clamped = m.iter().filter(|&&v| v == 127 || v == -128).count() as f64 / n;
            let mut seen = [false; 256];
            m.iter().for_each(|&v| seen[(i16::from(v) + 128) as usize] = true);
            let distinct = seen.iter().filter(|&&b| b).count();
            assert!(
                nonzero >= 0.3 && clamped <= 0.2 && distinct >= 16,
                "{what}: {name} {:.0} % nonzero, {:.0} % clamped, {distinct} values",
                100.0 * nonzero,
                100.0 * clamped
            );
        }
    }

    fn frames(seed: u32) -> [GreyFrame; 3] {
        let mut r = rng(seed);
        core::array::from_fn(|_| {
            let mut g = GreyFrame::EMPTY;
            for v in g.0.as_flattened_mut() {
                *v = (r() & 0xff) as u8;
            }
            g
        })
    }

    fn file(w: &QFlowWeights) -> std::vec::Vec<u8> {
        let mut buf = vec![0u8; QFlowWeights::FILE_LEN];
        let n = w.encode(&mut buf).unwrap();
        assert_eq!(n, w.file_len());
        buf.truncate(n);
        buf
    }

    #[test]
    fn the_estimator_stays_small() {
        // Weights (as loaded and as the fast kernels read them), the encoder cache and every
        // buffer of a tick: the fast kernels' maps (pair planes about 170 KiB, quad planes
        // about 89 KiB) and the reference kernels' maps, held here rather than on a tick's
        // stack.
        let n = core::mem::size_of::<QFlow>();
        assert!(n < 512 * 1024, "{n} bytes");
    }

    #[test]
    fn model_file_round_trips() {
        for seed in [2, 3] {
            let w = random_weights(seed);
            let mut q = Box::new(QFlow::ZERO);
            q.load(&file(&w)).unwrap();
            assert_eq!(q.weights(), &*w);
            assert_eq!(q.weights().outputs(), if seed == 3 { OUT_RANGE } else { OUT_FLOW });
        }
        assert!(QFlowWeights::ZERO.file_len() < QFlowWeights::FILE_LEN);
    }

    #[test]
    fn the_range_output_leaves_the_flow_integers_alone_and_a_paper_model_reads_zero_change() {
        // One range-flow model, and the same model without its third output: channels 0
        // and 1 are the same integers; only the range-flow model writes channel 2.
        let mut w = random_weights(7);
        let (a, b) = (frames(20), frames(21));
        let (a, b) = ([&a[0], &a[1], &a[2]], [&b[0], &b[1], &b[2]]);
        calibrate(&mut w, &a, &b);
        let mut paper = w.clone();
        paper.range_flow = false;
        paper.d3_w[2] = [[[0; 3]; 3]; DEC];
        paper.d3_b[2] = 0;
        paper.out_scale[2] = 0.0;
        let (mut qr, mut qp) = (Box::new(QFlow::ZERO), Box::new(QFlow::ZERO));
        qr.load(&file(&w)).unwrap();
        qp.load(&file(&paper)).unwrap();
        let (mut out_r, mut out_p) = (RawFlow::ZERO, RawFlow::ZERO);
        out_p.0[2] = [[9.0; MAP_H]; MAP_W];
        qr.estimate(&a, &b, &mut out_r);
        qp.estimate(&a, &b, &mut out_p);
        assert_eq!(qr.last_accumulators().len(), OUT_RANGE);
        assert_eq!(qp.last_accumulators().len(), OUT_FLOW);
        assert_eq!(&qr.last_accumulators()[..OUT_FLOW], qp.last_accumulators());
        assert_eq!(out_r.0[..2], out_p.0[..2]);
        assert!(out_p.0[2].as_flattened().iter().all(|&v| v == 0.0), "written as zero");
        let range = out_r.0[2].as_flattened();
        assert!(range.iter().all(|v| v.is_finite()) && range.iter().any(|&v| v != 0.0));
        // A d3 of four outputs is neither form: named against the paper's.
        let mut buf = vec![0u8; QFlowWeights::FILE_LEN + 1024];
        let n = w.encode_with(OUT_SLOTS, &mut buf).unwrap();
        assert_eq!(
            qp.load(&buf[..n]),
            Err(ModelError::WrongShape {
                name: "d3.w",
                expected: [OUT_FLOW as u32, DEC as u32, 3, 3],
                got: [OUT_SLOTS as u32, DEC as u32, 3, 3]
            })
        );
    }

    #[test]
    fn bad_files_get_typed_errors() {
        let w = random_weights(4);
        let mut q = Box::new(QFlow::ZERO);
        let mut bad = w.clone();
        bad.d2.m0[5] = 12;
        assert_eq!(
            q.load(&file(&bad)),
            Err(ModelError::OutOfRange { name: "d2.rq", index: DEC + 5 })
        );
        let mut bad = w.clone();
        bad.e1.shift[2] = 40;
        assert_eq!(
            q.load(&file(&bad)),
            Err(ModelError::OutOfRange { name: "e1.rq", index: 2 * ENC + 2 })
        );
        let mut bad = w.clone();
        bad.d1.bias[3] = i32::MIN;
        assert_eq!(q.load(&file(&bad)), Err(ModelError::OutOfRange { name: "d1.rq", index: 3 }));
        let mut bad = w.clone();
        bad.corr_shift = 32;
        assert_eq!(q.load(&file(&bad)), Err(ModelError::OutOfRange { name: "corr.rq", index: 1 }));
        let mut bad = w.clone();
        bad.out_scale[1] = f32::NAN;
        assert_eq!(
            q.load(&file(&bad)),
            Err(ModelError::OutOfRange { name: "out.scale", index: 1 })
        );
        // A policy file is the wrong kind; a truncated file is refused; a wrong shape is named.
        let f = file(&w);
        assert!(matches!(q.load(&f[..f.len() - 9]), Err(ModelError::Truncated { .. })));
        let mut kind = f.clone();
        kind[10] = 1;
        assert!(matches!(
            q.load(&kind),
            Err(ModelError::ChecksumMismatch { .. }) | Err(ModelError::WrongKind { .. })
        ));
        let e1 = [0i8; 4 * 3 * 3 * 3];
        let list = [crate::model::TensorOut {
            name: "e1.w",
            shape: &[4, 3, 3, 3],
            data: crate::model::TensorData::I8(&e1),
        }];
        let mut buf = vec![0u8; crate::model::encoded_len(&list)];
        crate::model::encode(ModelKind::Flow, &list, &mut buf).unwrap();
        assert_eq!(
            q.load(&buf),
            Err(ModelError::WrongShape {
                name: "e1.w",
                expected: [ENC as u32, 3, 3, 3],
                got: [4, 3, 3, 3]
            })
        );
        // After every refusal the loaded network is unchanged (still zero).
        assert_eq!(q.weights(), &QFlowWeights::ZERO);
    }

    /// The families this CPU runs (the portable one always), with what std detects on
    /// aarch64 declared.
    fn families() -> std::vec::Vec<Kernels> {
        declare_what_std_detects();
        let k: std::vec::Vec<Kernels> =
            Kernels::ALL.into_iter().filter(|k| k.available()).collect();
        std::eprintln!("qflow: testing the {k:?} kernels (the others are not on this CPU)");
        k
    }

    /// On aarch64, tells the core what std detects (as the shell does).
    pub(crate) fn declare_what_std_detects() {
        #[cfg(target_arch = "aarch64")]
        if std::arch::is_aarch64_feature_detected!("dotprod") {
            // SAFETY: std asked the operating system.
            #[allow(unsafe_code)]
            unsafe {
                declare_dotprod()
            }
        }
    }

    #[test]
    fn a_family_runs_where_it_is_available_and_is_refused_elsewhere() {
        let mut q = Box::new(QFlow::ZERO);
        for k in Kernels::ALL {
            match q.select(k) {
                Ok(()) => assert_eq!(q.kernels(), k),
                Err(e) => assert!(!k.available() && e == Unavailable(k), "{k}"),
            }
        }
        let mut q = Box::new(QFlow::ZERO);
        q.load(&file(&random_weights(1))).unwrap();
        assert_eq!(q.kernels(), Kernels::best(), "load picks the best unless asked");
        q.select(Kernels::Portable).unwrap();
        q.load(&file(&random_weights(2))).unwrap();
        assert_eq!(q.kernels(), Kernels::Portable, "a family asked for is kept across loads");
    }

    #[test]
    fn fast_kernels_give_the_reference_integers() {
        for k in families() {
            fast_kernels_give_the_reference_integers_with(k);
        }
    }

    fn fast_kernels_give_the_reference_integers_with(k: Kernels) {
        for seed in 0..4 {
            let mut w = random_weights(10 + seed);
            let (a, b) = (frames(seed * 2), frames(seed * 2 + 1));
            calibrate(&mut w, &[&a[0], &a[1], &a[2]], &[&b[0], &b[1], &b[2]]);
            let f = file(&w);
            let mut q = Box::new(QFlow::ZERO);
            q.select(k).unwrap();
            q.load(&f).unwrap();
            q.run_reference(&[&a[0], &a[1], &a[2]], &[&b[0], &b[1], &b[2]]);
            assert_active(&q, &std::format!("seed {seed}"));
            let want = q.last_accumulators().to_vec();
            q.run_uncached(&[&a[0], &a[1], &a[2]], &[&b[0], &b[1], &b[2]]);
            assert_eq!(q.last_accumulators(), want.as_slice(), "{k}, seed {seed}");
        }
    }

    #[test]
    fn the_fast_decoder_matches_the_reference_at_the_int8_extremes() {
        for k in families() {
            the_fast_decoder_matches_the_reference_at_the_int8_extremes_with(k);
        }
    }

    fn the_fast_decoder_matches_the_reference_at_the_int8_extremes_with(k: Kernels) {
        // Features and d1 weights at -128 and 127 (the quad kernels read signed maps offset
        // by 128 and fold -128 sum w into d1's biases; a saturated correlation channel is
        // -128 or 127 too): random values, then blocks of each extreme.
        for seed in 0..3u32 {
            let mut w = random_weights(40 + seed);
            let mut r = rng(seed + 90);
            for (i, v) in w.d1_wc.as_flattened_mut().iter_mut().enumerate() {
                *v = [-128, 127, (r() >> 24) as i8][i % 3];
            }
            for v in w.d1_wf.as_flattened_mut() {
                *v = if r().is_multiple_of(2) { -128 } else { 127 };
            }
            // A small correlation scale: most correlation channels saturate.
            w.corr_shift = 2;
            let mut f = Box::new([[[[0i8; QH]; QW]; ENC]; 2]);
            for (i, v) in
                f.as_flattened_mut().as_flattened_mut().as_flattened_mut().iter_mut().enumerate()
            {
                *v = match (i / 7) % 4 {
                    0 => -128,
                    1 => 127,
                    _ => (r() >> 24) as i8,
                };
            }
            let mut q = Box::new(QFlow::ZERO);
            q.select(k).unwrap();
            q.load(&file(&w)).unwrap();
            QFlow::decode_reference(&q.w, &mut q.s, &f[0], &f[1]);
            let want = q.s.acc;
            let corr = q.s.corr.as_flattened().as_flattened();
            assert!(corr.contains(&-128) && corr.contains(&127), "the correlation saturates");
            let d1 = informative(q.s.d1.as_flattened().as_flattened());
            // (0.25-0.27 measured: about half of a ReLU map is zero.)
            assert!(d1 > 0.15, "d1 is active: {d1:.2} of its values informative");
            let (f0, f1) = (q.engine.features_from(&f[0]), q.engine.features_from(&f[1]));
            let QFlow { w: qw, engine, s, .. } = &mut *q;
            engine.decode(qw, &f0, &f1, &mut s.acc);
            assert_eq!(s.acc, want, "{k}, seed {seed}");
        }
    }

    #[test]
    fn the_cache_gives_the_reference_integers() {
        for k in families() {
            the_cache_gives_the_reference_integers_with(k);
        }
    }

    fn the_cache_gives_the_reference_integers_with(k: Kernels) {
        let mut w = random_weights(5);
        let seq: std::vec::Vec<GreyFrame> = (0..20).flat_map(frames).collect();
        calibrate(&mut w, &[&seq[0], &seq[1], &seq[2]], &[&seq[25], &seq[26], &seq[27]]);
        let f = file(&w);
        let mut cached = Box::new(QFlow::ZERO);
        cached.select(k).unwrap();
        cached.load(&f).unwrap();
        let mut reference = Box::new(QFlow::ZERO);
        reference.load(&f).unwrap();
        // A queue of 28 distinct frames sliding by one each tick, as the stage does; each
        // tick against the reference kernels, which never touch the fast path's maps.
        let mut out = RawFlow::ZERO;
        for t in 0..30 {
            let q = &seq[t..t + 28];
            let (i0, i1) = ([&q[0], &q[1], &q[2]], [&q[25], &q[26], &q[27]]);
            cached.estimate(&i0, &i1, &mut out);
            reference.run_reference(&i0, &i1);
            assert_eq!(cached.last_accumulators(), reference.last_accumulators(), "tick {t}");
        }
        assert_active(&reference, "the last tick");
        // From tick 25 on image0 was image1 25 ticks earlier: reused, not re-encoded.
        assert_eq!(cached.reused, 5);
        assert!(out.0.iter().flatten().flatten().all(|v| v.is_finite()));
    }
}
