//! The flow network's fast path on aarch64 cores with the dot-product instructions
//! (FEAT_DotProd: Cortex-A55, A75, A76, A78AE of the Jetson Orin, Neoverse and later):
//! channels in quads, for `sdot`.
//!
//! `sdot vd.4s, vn.16b, vm.4b[j]` multiplies the sixteen signed bytes of `vn` by the four
//! signed bytes of lane `j` of `vm` and adds each group of four products to one of four
//! int32 lanes, exactly (no saturation): sixteen multiply-accumulates an instruction,
//! where the plain-NEON pair kernels of the portable family (`smull`, `smull2`, `addp` on
//! `i16` pairs) spend three instructions on eight.
//!
//! A map is held as planes of channel quads, `[quad][row][column][4]` bytes (int8 bit
//! patterns), rows along elevation, the layout of the AVX-512 VNNI family (`quads.rs`); four
//! columns of a quad are one vector. `sdot` is signed by signed, so every map is read as it
//! is but the frames (unsigned, 0..=255), which are stored offset by -128 with
//! `128 sum w` folded into e1's biases (the elevation padding, zero in the reference, is
//! then -128). A weight vector holds one tap of one input quad for four output channels,
//! lane `j` the weights of output channel `j`: one load feeds four `sdot` per input vector.
//! The correlation is `sdot` of image0's and image1's features, vector by vector.
//! The integer sums are the reference kernels' exactly: the tests hold the whole network to
//! [`crate::qnn`] bit for bit (under qemu-aarch64 in `.ci/cross`, `-cpu max` and a core
//! without dotprod).
//!
//! `sdot` is written with `asm!`: `core::arch::aarch64::vdotq_laneq_s32` is still unstable
//! (`stdarch_neon_dotprod`). Each use takes a [`Dotprod`], the token that the CPU has the
//! instructions, so no safe code reaches one elsewhere.

use core::arch::aarch64::{int32x4_t, int8x16_t};
use core::arch::asm;
use core::sync::atomic::{AtomicBool, Ordering};

#[cfg(test)]
pub use super::quadmaps::features_from;
pub use super::quadmaps::Features;
use super::quadmaps::{fill_phases, pad_features, Padded, Quads, CQ, D1Q, DQ, EQ, FC, FR, PC, PR};
use super::{QFlowWeights, CORR, DEC, ENC, OUT_SLOTS, QH, QW, R_EL};
use crate::dims::{FRAME_H, FRAME_W, STACK};
use crate::qpair::{
    apply_lanes_narrow, block, segment, wrap_columns, Scale, Tap, TAPS_1X1, TAPS_S1, TAPS_S2,
};

/// What the shell told the core about the CPU ([`super::declare_dotprod`]).
static DECLARED: AtomicBool = AtomicBool::new(false);

/// Whether [`super::declare_dotprod`] was called.
#[cfg(test)]
pub fn declared() -> bool {
    DECLARED.load(Ordering::Relaxed)
}

/// The right to run the dot-product instructions: this CPU has them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dotprod(());

impl Dotprod {
    /// The token, where the build targets FEAT_DotProd (`-C target-feature=+dotprod`, or a
    /// `target-cpu` that has it) or the shell declared that the CPU has it.
    pub fn detect() -> Option<Dotprod> {
        (cfg!(target_feature = "dotprod") || DECLARED.load(Ordering::Relaxed))
            .then_some(Dotprod(()))
    }

    /// Records that the CPU has FEAT_DotProd (the promise of [`super::declare_dotprod`]'s
    /// caller).
    pub(super) fn declare() {
        DECLARED.store(true, Ordering::Relaxed);
    }
}

/// `acc` plus, in each lane `g`, the dot product of bytes `4g..4g + 4` of `x` with bytes
/// `4 L..4 L + 4` of `w`.
#[inline(always)]
#[allow(unsafe_code)]
fn dot_lane<const L: i32>(_: Dotprod, mut acc: int32x4_t, x: int8x16_t, w: int8x16_t) -> int32x4_t {
    // SAFETY: `sdot` reads and writes registers only; the token says the CPU has it.
    unsafe {
        asm!(
            "sdot {a:v}.4s, {x:v}.16b, {w:v}.4b[{l}]",
            a = inout(vreg) acc, x = in(vreg) x, w = in(vreg) w, l = const L,
            options(pure, nomem, nostack, preserves_flags),
        );
    }
    acc
}

/// `acc` plus, in each lane `g`, the dot product of bytes `4g..4g + 4` of `x` and of `y`.
#[inline(always)]
#[allow(unsafe_code)]
fn dot(_: Dotprod, mut acc: int32x4_t, x: int8x16_t, y: int8x16_t) -> int32x4_t {
    // SAFETY: as in `dot_lane`.
    unsafe {
        asm!(
            "sdot {a:v}.4s, {x:v}.16b, {y:v}.16b",
            a = inout(vreg) acc, x = in(vreg) x, y = in(vreg) y,
            options(pure, nomem, nostack, preserves_flags),
        );
    }
    acc
}

/// Columns per vector.
const VQ: usize = 4;

// Tiles: `NV` vectors (`4 NV` columns) of one output row for four output channels (one
// weight vector), every sum in a register across all input quads and taps: 16 sums, 4
// input vectors and a weight vector of the 32 NEON registers, so no spill whatever the
// compiler keeps beside them. Chosen by register count, not by measurement: this project
// has no aarch64 machine to time on (qemu's timings say nothing about a core); the flow
// card has the instruction count and an estimate for a Cortex-A78AE.
/// Vectors per tile of the convolutions.
const NV: usize = 4;
/// Columns per tile of the convolutions.
const TW: usize = NV * VQ;
/// Displacements per tile of the correlation.
const CORR_CB: usize = 4;
/// Vectors per tile of the correlation.
const CORR_NV: usize = 4;
/// Columns per tile of the correlation.
const CORR_TW: usize = CORR_NV * VQ;

/// `sdot` per tile row of `nb` blocks of four output channels over `nq` input quads and
/// `taps` taps, for every output row.
const fn conv_sdots(nb: usize, nq: usize, taps: usize) -> usize {
    QH * (QW / TW) * nb * nq * taps * NV * 4
}

/// `sdot` instructions per cached tick (one encoder, the correlation, the decoder), from
/// the loops below: e1 10 368, e2 and e3 31 104 each, the correlation 28 512 (its 99 real
/// displacements), d1 43 008, d2 55 296, d3 13 824. Each is sixteen multiply-accumulates:
/// 3.41 M, the network's 3.2 M and the padding lanes (e1's fourth frame, d3's fourth slot).
/// The flow card's estimate for a Cortex-A78AE starts from it.
pub const SDOT_PER_TICK: usize = conv_sdots(ENC / 4, 1, 9)
    + 2 * conv_sdots(ENC / 4, EQ, 9)
    + QH * (QW / CORR_TW) * EQ * CORR * CORR_NV
    + conv_sdots(DEC / 4, D1Q, 1)
    + conv_sdots(DEC / 4, DQ, 9)
    + conv_sdots(OUT_SLOTS / 4, DQ, 9);

const _: () = assert!(SDOT_PER_TICK == 213_216);

const _: () = {
    assert!(QW.is_multiple_of(TW) && QW.is_multiple_of(CORR_TW) && STACK <= 4);
    assert!(ENC.is_multiple_of(4) && DEC.is_multiple_of(4) && OUT_SLOTS == 4);
    assert!(CORR_CB == 4);
};

/// Four output channels' weights for one tap of one input quad: bytes `4j..4j + 4` are
/// output channel `j`'s weights for the quad's four input channels.
type W4 = [u8; 16];

/// Packs weights `[co][ci][k_az][k_el]` into `[co / 4][quad][tap]` (tap `3 ka + ke`),
/// missing channels zero.
fn pack3x3<const CI: usize, const CO: usize, const NQ: usize, const NB: usize>(
    w: &[[[[i8; 3]; 3]; CI]; CO],
    out: &mut [[[W4; 9]; NQ]; NB],
) {
    for (b, ob) in out.iter_mut().enumerate() {
        for (k, quad) in ob.iter_mut().enumerate() {
            for (t, v) in quad.iter_mut().enumerate() {
                *v = core::array::from_fn(|i| {
                    let (co, ci) = (4 * b + i / 4, 4 * k + i % 4);
                    w.get(co).and_then(|wc| wc.get(ci)).map_or(0, |k3| k3[t / 3][t % 3] as u8)
                });
            }
        }
    }
}

/// The weights as the kernels read them.
#[derive(Clone)]
pub struct Packed {
    e1: [[[W4; 9]; 1]; ENC / 4],
    /// e1's biases plus 128 times the sum of its weights (its input is offset by -128).
    e1_bias: [i32; ENC],
    e2: [[[W4; 9]; EQ]; ENC / 4],
    e3: [[[W4; 9]; EQ]; ENC / 4],
    d1: [[[W4; 1]; D1Q]; DEC / 4],
    d2: [[[W4; 9]; DQ]; DEC / 4],
    d3: [[[W4; 9]; DQ]; OUT_SLOTS / 4],
    /// The requantisations of e1, e2, e3, d1, d2 (the encoder's layers the first ENC).
    scales: [[Scale; DEC]; 5],
    corr: Scale,
}

impl Packed {
    /// Nothing packed.
    pub const ZERO: Packed = Packed {
        e1: [[[[0; 16]; 9]; 1]; ENC / 4],
        e1_bias: [0; ENC],
        e2: [[[[0; 16]; 9]; EQ]; ENC / 4],
        e3: [[[[0; 16]; 9]; EQ]; ENC / 4],
        d1: [[[[0; 16]; 1]; D1Q]; DEC / 4],
        d2: [[[[0; 16]; 9]; DQ]; DEC / 4],
        d3: [[[[0; 16]; 9]; DQ]; OUT_SLOTS / 4],
        scales: [[Scale::new(0, 0); DEC]; 5],
        corr: Scale::new(0, 0),
    };

    /// Packs `w`.
    pub fn pack(&mut self, w: &QFlowWeights) {
        pack3x3(&w.e1_w, &mut self.e1);
        pack3x3(&w.e2_w, &mut self.e2);
        pack3x3(&w.e3_w, &mut self.e3);
        pack3x3(&w.d2_w, &mut self.d2);
        pack3x3(&w.d3_w, &mut self.d3);
        (self.scales, self.corr) = w.scales();
        for (co, b) in self.e1_bias.iter_mut().enumerate() {
            let sum: i32 =
                w.e1_w[co].as_flattened().as_flattened().iter().map(|&x| i32::from(x)).sum();
            // |bias| <= 2^30 and |sum| <= 27 x 128: no overflow.
            *b = w.e1.bias[co] + 128 * sum;
        }
        for (b, ob) in self.d1.iter_mut().enumerate() {
            // Quads 0..CQ are the correlation's channels (the last one's fourth is zero),
            // then the features'.
            for (k, q) in ob.iter_mut().enumerate() {
                q[0] = core::array::from_fn(|i| {
                    let (co, c) = (4 * b + i / 4, 4 * k + i % 4);
                    let (wc, wf) = (&w.d1_wc[co], &w.d1_wf[co]);
                    let v = if c < 4 * CQ { wc.get(c) } else { wf.get(c - 4 * CQ) };
                    v.copied().unwrap_or(0) as u8
                });
            }
        }
    }
}

/// The kernels' maps (about 80 KiB).
#[derive(Clone)]
pub struct Maps {
    /// The padded frame stack's four phases (one quad: the three frames offset by -128 and
    /// a byte the zero weights ignore); the padding rows hold -128, the reference's zero.
    phases: [Quads<PR, PC>; 4],
    e1: [Padded; EQ],
    e2: [Padded; EQ],
    /// image1's features padded by the correlation's radii (azimuth circular, elevation
    /// zero).
    f1p: [Quads<FR, FC>; EQ],
    /// d1's input: the correlation's quads, then image0's features.
    d1in: [Quads<QH, QW>; D1Q],
    d1: [Padded; DQ],
    d2: [Padded; DQ],
}

impl Maps {
    /// Empty maps (the phases' padding set).
    pub const ZERO: Maps = Maps {
        phases: [[[[0x80; 4]; PC]; PR]; 4],
        e1: [[[[0; 4]; QW + 2]; QH + 2]; EQ],
        e2: [[[[0; 4]; QW + 2]; QH + 2]; EQ],
        f1p: [[[[0; 4]; FC]; FR]; EQ],
        d1in: [[[[0; 4]; QW]; QH]; D1Q],
        d1: [[[[0; 4]; QW + 2]; QH + 2]; DQ],
        d2: [[[[0; 4]; QW + 2]; QH + 2]; DQ],
    };
}

/// Vector `v` (columns `VQ v..VQ v + VQ`) of a row segment, zero past its end.
#[inline(always)]
fn load<const W: usize>(seg: &[[u8; 4]; W], v: usize) -> int8x16_t {
    match seg.as_flattened().get(4 * VQ * v..).and_then(|r| r.first_chunk::<{ 4 * VQ }>()) {
        Some(a) => bytemuck::cast(*a),
        None => bytemuck::cast([0u8; 16]),
    }
}

/// The sums of one tile (columns `col..col + TW` of output row `row`) for the four output
/// channels of weight block `w` (`[quad][tap]`), each started at its bias: over `NQ` input
/// quads and the taps, tap `t` of quad `k` reading plane `G k + taps[t].plane` of `x` at
/// row `row + taps[t].row`, columns from `col + taps[t].col`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn tile_sums<const R: usize, const C: usize, const NQ: usize, const T: usize, const G: usize>(
    o: Dotprod,
    x: &[Quads<R, C>],
    taps: &[Tap; T],
    w: &[[W4; T]; NQ],
    bias: [i32; 4],
    row: usize,
    col: usize,
) -> [[int32x4_t; NV]; 4] {
    let mut acc: [[int32x4_t; NV]; 4] =
        core::array::from_fn(|c| [bytemuck::cast([bias[c]; 4]); NV]);
    for (k, wk) in w.iter().enumerate() {
        for (tap, wt) in taps.iter().zip(wk) {
            let r = x.get(G * k + tap.plane).and_then(|p| p.get(row + tap.row));
            let Some(seg) = segment::<_, TW>(r.map(|r| &r[..]), col + tap.col) else { continue };
            let wv: int8x16_t = bytemuck::cast(*wt);
            for v in 0..NV {
                let xv = load(seg, v);
                acc[0][v] = dot_lane::<0>(o, acc[0][v], xv, wv);
                acc[1][v] = dot_lane::<1>(o, acc[1][v], xv, wv);
                acc[2][v] = dot_lane::<2>(o, acc[2][v], xv, wv);
                acc[3][v] = dot_lane::<3>(o, acc[3][v], xv, wv);
            }
        }
    }
    acc
}

/// Requantises a tile's four channels by `scales` into one quad's run of `W` columns: byte
/// `j` of a column is channel `j`, requantised, as an int8 bit pattern. With
/// [`Scale::apply_narrow`] (the same values as [`Scale::apply`]) on 32-bit lanes: a tick
/// requantises about 64 500 values, most of them the correlation's.
#[inline(always)]
fn requant_quad<const N: usize, const W: usize>(
    acc: &[[int32x4_t; N]; 4],
    scales: &[Scale; 4],
    relu: bool,
) -> [[u8; 4]; W] {
    let mut q = [[0i32; W]; 4];
    for (i, q) in q.iter_mut().enumerate() {
        let a: [[i32; 4]; N] = bytemuck::cast(acc[i]);
        apply_lanes_narrow(a.as_flattened(), scales[i], relu, q);
    }
    core::array::from_fn(|l| core::array::from_fn(|i| q[i][l] as u8))
}

/// A 3 x 3 convolution (or a 1 x 1 with [`TAPS_1X1`]) of `x` by blocks of four output
/// channels, requantised by `scales`: each tile's run goes to `put(quad, row, column, run)`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn conv_tiles<
    const R: usize,
    const C: usize,
    const NQ: usize,
    const T: usize,
    const G: usize,
    const NB: usize,
>(
    o: Dotprod,
    x: &[Quads<R, C>],
    taps: &[Tap; T],
    w: &[[[W4; T]; NQ]; NB],
    bias: &[i32],
    scales: &[Scale],
    relu: bool,
    mut put: impl FnMut(usize, usize, usize, &[[u8; 4]; TW]),
) {
    for e in 0..QH {
        for (b, wb) in w.iter().enumerate() {
            for col in (0..QW).step_by(TW) {
                let acc = tile_sums::<R, C, NQ, T, G>(o, x, taps, wb, block(bias, 4 * b), e, col);
                put(b, e, col, &requant_quad(&acc, &block(scales, 4 * b), relu));
            }
        }
    }
}

/// [`conv_tiles`] with ReLU into the interior of the padded planes `out` (one cell each
/// side, columns circular, rows zero).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn conv_padded<
    const R: usize,
    const C: usize,
    const NQ: usize,
    const T: usize,
    const G: usize,
    const NB: usize,
>(
    o: Dotprod,
    x: &[Quads<R, C>],
    taps: &[Tap; T],
    w: &[[[W4; T]; NQ]; NB],
    bias: &[i32],
    scales: &[Scale],
    out: &mut [Padded],
) {
    conv_tiles::<R, C, NQ, T, G, NB>(o, x, taps, w, bias, scales, true, |k, e, col, run| {
        if let Some(row) = out.get_mut(k).and_then(|p| p.get_mut(e + 1)) {
            if let Some(dst) = row.get_mut(1 + col..).and_then(|r| r.first_chunk_mut()) {
                *dst = *run;
            }
        }
    });
    out.iter_mut().for_each(wrap_columns);
}

#[inline(always)]
fn encode_with(
    o: Dotprod,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    stack: &[[[u8; FRAME_H]; FRAME_W]; STACK],
    out: &mut Features,
) {
    // The frames offset by -128 (the padding rows hold -128 from `Maps::ZERO`).
    fill_phases(stack, &mut m.phases, 0x80);
    conv_padded::<PR, PC, 1, 9, 4, { ENC / 4 }>(
        o,
        &m.phases,
        &TAPS_S2,
        &w.e1,
        &w.e1_bias,
        &w.scales[0],
        &mut m.e1,
    );
    conv_padded::<{ QH + 2 }, { QW + 2 }, EQ, 9, 1, { ENC / 4 }>(
        o,
        &m.e1,
        &TAPS_S1,
        &w.e2,
        &q.e2.bias,
        &w.scales[1],
        &mut m.e2,
    );
    // Linear, kept as int8 bit patterns.
    conv_tiles::<{ QH + 2 }, { QW + 2 }, EQ, 9, 1, { ENC / 4 }>(
        o,
        &m.e2,
        &TAPS_S1,
        &w.e3,
        &q.e3.bias,
        &w.scales[2],
        false,
        |k, e, col, run| {
            if let Some(dst) = out
                .get_mut(k)
                .and_then(|p| p.get_mut(e))
                .and_then(|r| r.get_mut(col..))
                .and_then(|r| r.first_chunk_mut())
            {
                *dst = *run;
            }
        },
    );
}

#[inline(always)]
fn decode_with(
    o: Dotprod,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    f0: &Features,
    f1: &Features,
    acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
) {
    let (corr, f0d) = m.d1in.split_at_mut(CQ);
    f0d.copy_from_slice(f0);
    pad_features(f1, &mut m.f1p);
    let ne = 2 * R_EL + 1;
    for e in 0..QH {
        for d0 in (0..4 * CQ).step_by(CORR_CB) {
            for col in (0..QW).step_by(CORR_TW) {
                // Displacement d = (d / ne, d mod ne) reads image1 at row e + d mod ne,
                // columns from col + d / ne; channels past CORR stay zero.
                let mut sums = [[bytemuck::cast::<_, int32x4_t>([0i32; 4]); CORR_NV]; CORR_CB];
                for (f0k, f1k) in f0.iter().zip(&m.f1p) {
                    let Some(s0) = segment::<_, CORR_TW>(f0k.get(e).map(|r| &r[..]), col) else {
                        continue;
                    };
                    let xs: [int8x16_t; CORR_NV] = core::array::from_fn(|v| load(s0, v));
                    for (c, s) in sums.iter_mut().enumerate() {
                        let d = d0 + c;
                        let r1 = f1k.get(e + d % ne).map(|r| &r[..]);
                        let (true, Some(s1)) = (d < CORR, segment::<_, CORR_TW>(r1, col + d / ne))
                        else {
                            continue;
                        };
                        for v in 0..CORR_NV {
                            s[v] = dot(o, s[v], xs[v], load(s1, v));
                        }
                    }
                }
                let run = requant_quad::<CORR_NV, CORR_TW>(&sums, &[w.corr; CORR_CB], false);
                if let Some(dst) = corr
                    .get_mut(d0 / 4)
                    .and_then(|p| p.get_mut(e))
                    .and_then(|r| r.get_mut(col..))
                    .and_then(|r| r.first_chunk_mut())
                {
                    *dst = run;
                }
            }
        }
    }
    conv_padded::<QH, QW, D1Q, 1, 1, { DEC / 4 }>(
        o,
        &m.d1in,
        &TAPS_1X1,
        &w.d1,
        &q.d1.bias,
        &w.scales[3],
        &mut m.d1,
    );
    conv_padded::<{ QH + 2 }, { QW + 2 }, DQ, 9, 1, { DEC / 4 }>(
        o,
        &m.d1,
        &TAPS_S1,
        &w.d2,
        &q.d2.bias,
        &w.scales[4],
        &mut m.d2,
    );
    for e in 0..QH {
        for col in (0..QW).step_by(TW) {
            let sums = tile_sums::<{ QH + 2 }, { QW + 2 }, DQ, 9, 1>(
                o,
                &m.d2,
                &TAPS_S1,
                &w.d3[0],
                block(&q.d3_b, 0),
                e,
                col,
            );
            for (c, s) in sums.iter().enumerate() {
                let s: [[i32; 4]; NV] = bytemuck::cast(*s);
                for (a, x) in s.as_flattened().iter().enumerate() {
                    acc[c][col + a][e] = *x;
                }
            }
        }
    }
}

#[target_feature(enable = "neon,dotprod")]
fn encode_dotprod(
    o: Dotprod,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    stack: &[[[u8; FRAME_H]; FRAME_W]; STACK],
    out: &mut Features,
) {
    encode_with(o, w, q, m, stack, out);
}

#[target_feature(enable = "neon,dotprod")]
fn decode_dotprod(
    o: Dotprod,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    f0: &Features,
    f1: &Features,
    acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
) {
    decode_with(o, w, q, m, f0, f1, acc);
}

/// The encoder (the same integers as the reference kernels).
#[allow(unsafe_code)]
pub fn encode(
    o: Dotprod,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    stack: &[[[u8; FRAME_H]; FRAME_W]; STACK],
    out: &mut Features,
) {
    // SAFETY: a `#[target_feature]` function requires only that the CPU has the features;
    // `o` exists, so it has (`Dotprod::detect`).
    unsafe { encode_dotprod(o, w, q, m, stack, out) }
}

/// The decoder on two encodings: d3's accumulators into `acc`.
#[allow(unsafe_code)]
pub fn decode(
    o: Dotprod,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    f0: &Features,
    f1: &Features,
    acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
) {
    // SAFETY: as in `encode`.
    unsafe { decode_dotprod(o, w, q, m, f0, f1, acc) }
}
