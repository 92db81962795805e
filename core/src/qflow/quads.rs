//! The flow network's fast paths on x86_64 CPUs with VNNI: channels in quads, for
//! `vpdpbusd`, on 512-bit vectors (AVX-512 VNNI) or on 256-bit ones (AVX-VNNI).
//!
//! Chosen at run time: [`Vnni`] is the token of CPUID's `avx512f`, `avx512bw` and
//! `avx512vnni` (Ice Lake, Sapphire Rapids, Zen 4 and later), [`AvxVnni`] of `avxvnni` with
//! AVX2 (the VEX form: Alder Lake and later desktop and laptop cores, which have no
//! AVX-512; Zen 5 has both, and runs the 512-bit family).
//! `vpdpbusd` multiplies unsigned bytes by signed bytes and adds each four adjacent
//! products to one int32 lane, exactly (no saturation): on 512 bits one instruction is 64
//! multiply-accumulates, four times the pair kernels' `vpmaddwd` on 256 bits; on 256 bits,
//! 32.
//!
//! A map is held as planes of channel quads, `[quad][row][column][4]` bytes, rows along
//! elevation; [`QuadOps::VQ`] columns of a quad are one vector. The unsigned operand is the
//! map: frames and ReLU outputs as they are, signed maps (the correlation, image0's
//! features) offset by 128, with `-128 sum w` folded into the next layer's biases. The
//! signed operand is the weights, or for the correlation image1's features as they are,
//! with `-128 sum f1` over all twelve channels of the displaced cell (a plane computed per
//! tick) as the sums' start.
//! The integer sums are the reference kernels' exactly: the tests hold the whole network
//! to [`crate::qnn`] bit for bit.
//!
//! The kernels are written once, generic over [`QuadOps`] and their tiles, and compiled
//! for each family by its two `#[target_feature]` entry points (everything they call is
//! `#[inline(always)]`). Two calls are `unsafe`: [`encode`] and [`decode`] call those entry
//! points, sound because they take a [`Quad`], which holds a family's token, and a token
//! exists only where the CPU has its features.

use core::arch::x86_64::{
    __m256i, __m512i, _mm256_dpbusd_avx_epi32, _mm256_set1_epi32, _mm256_setzero_si256,
    _mm512_dpbusd_epi32, _mm512_set1_epi32, _mm512_setzero_si512,
};

#[cfg(test)]
pub use super::quadmaps::features_from;
pub use super::quadmaps::Features;
use super::quadmaps::{fill_phases, pad_features, Padded, Quads, CQ, D1Q, DQ, EQ, FC, FR, PC, PR};
use super::{QFlowWeights, CORR, DEC, ENC, OUT_SLOTS, QH, QW, R_EL};
use crate::dims::{FRAME_H, FRAME_W, STACK};
use crate::qpair::{
    apply_lanes, apply_lanes_narrow, block, segment, wrap_columns, Scale, Tap, TAPS_1X1, TAPS_S1,
    TAPS_S2,
};

cpufeatures::new!(cpuid_vnni, "avx512f", "avx512bw", "avx512vnni");
cpufeatures::new!(
    cpuid_avx_vnni,
    "avx2",
    "avxvnni",
    "bmi1",
    "bmi2",
    "fma",
    "lzcnt",
    "movbe",
    "f16c"
);

/// The right to run AVX-512 VNNI instructions: this CPU has them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Vnni(());

impl Vnni {
    /// The token, where this CPU has AVX-512 F, BW and VNNI with the OS saving their state
    /// (CPUID once, then a cached answer).
    pub fn detect() -> Option<Vnni> {
        cpuid_vnni::get().then_some(Vnni(()))
    }
}

/// The right to run AVX-VNNI (`vpdpbusd` in its 256-bit VEX form) and AVX2: this CPU has
/// them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AvxVnni(());

impl AvxVnni {
    /// The token, where this CPU has AVX-VNNI and the rest of x86-64-v3 with the OS saving
    /// the vector state (CPUID once, then a cached answer).
    pub fn detect() -> Option<AvxVnni> {
        cpuid_avx_vnni::get().then_some(AvxVnni(()))
    }
}

/// A byte-quad family: its token.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quad {
    /// 512-bit vectors, AVX-512 VNNI.
    Avx512(Vnni),
    /// 256-bit vectors, AVX-VNNI.
    Avx(AvxVnni),
}

/// The instructions the byte-quad kernels are written in. Every method is
/// `#[inline(always)]`: it compiles into the family's entry point, which has the features.
pub trait QuadOps: Copy {
    /// [`QuadOps::VQ`] int32 sums, or as many columns of a quad's bytes.
    type V: Copy + bytemuck::Pod;
    /// Columns (int32 lanes) per vector.
    const VQ: usize;
    /// Zeros.
    fn zero(self) -> Self::V;
    /// `w` in every lane.
    fn splat(self, w: i32) -> Self::V;
    /// `acc` plus, per lane, the dot product of `x`'s four unsigned bytes and `w`'s four
    /// signed ones (`vpdpbusd`).
    fn dot(self, acc: Self::V, x: Self::V, w: Self::V) -> Self::V;
    /// Vector `v` (columns `VQ v..VQ v + VQ`) of a row, zero where the row ends first.
    fn load(self, row: &[[u8; 4]], v: usize) -> Self::V;
    /// `acc` requantised by `s` into `out`, lane by lane: exactly [`Scale::apply`].
    #[inline(always)]
    fn requant(self, acc: &[i32], s: Scale, relu: bool, out: &mut [i32]) {
        apply_lanes(acc, s, relu, out);
    }
}

impl QuadOps for Vnni {
    type V = __m512i;
    const VQ: usize = 16;
    #[inline(always)]
    #[allow(unsafe_code)]
    fn zero(self) -> __m512i {
        // SAFETY: `self` exists, so this CPU has AVX-512 F, BW and VNNI (`Vnni::detect`).
        unsafe { zero512() }
    }
    #[inline(always)]
    #[allow(unsafe_code)]
    fn splat(self, w: i32) -> __m512i {
        // SAFETY: as in `zero`.
        unsafe { splat512(w) }
    }
    #[inline(always)]
    #[allow(unsafe_code)]
    fn dot(self, acc: __m512i, x: __m512i, w: __m512i) -> __m512i {
        // SAFETY: as in `zero`.
        unsafe { dot512(acc, x, w) }
    }
    #[inline(always)]
    fn load(self, row: &[[u8; 4]], v: usize) -> __m512i {
        match row.as_flattened().get(64 * v..).and_then(|r| r.first_chunk::<64>()) {
            Some(a) => bytemuck::cast(*a),
            None => self.zero(),
        }
    }
}

#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn zero512() -> __m512i {
    _mm512_setzero_si512()
}

#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn splat512(w: i32) -> __m512i {
    _mm512_set1_epi32(w)
}

#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn dot512(acc: __m512i, x: __m512i, w: __m512i) -> __m512i {
    _mm512_dpbusd_epi32(acc, x, w)
}

impl QuadOps for AvxVnni {
    type V = __m256i;
    const VQ: usize = 8;
    #[inline(always)]
    #[allow(unsafe_code)]
    fn zero(self) -> __m256i {
        // SAFETY: `self` exists, so this CPU has AVX-VNNI and AVX2 (`AvxVnni::detect`).
        unsafe { zero256() }
    }
    #[inline(always)]
    #[allow(unsafe_code)]
    fn splat(self, w: i32) -> __m256i {
        // SAFETY: as in `zero`.
        unsafe { splat256(w) }
    }
    #[inline(always)]
    #[allow(unsafe_code)]
    fn dot(self, acc: __m256i, x: __m256i, w: __m256i) -> __m256i {
        // SAFETY: as in `zero`.
        unsafe { dot256(acc, x, w) }
    }
    #[inline(always)]
    fn load(self, row: &[[u8; 4]], v: usize) -> __m256i {
        match row.as_flattened().get(32 * v..).and_then(|r| r.first_chunk::<32>()) {
            Some(a) => bytemuck::cast(*a),
            None => self.zero(),
        }
    }
    /// AVX2 has no 64-bit arithmetic shift, which [`Scale::apply`] takes:
    /// [`Scale::apply_narrow`], the same values, as the AVX2 pair family does.
    #[inline(always)]
    fn requant(self, acc: &[i32], s: Scale, relu: bool, out: &mut [i32]) {
        apply_lanes_narrow(acc, s, relu, out);
    }
}

#[inline]
#[target_feature(enable = "avx2,avxvnni,bmi1,bmi2,fma,lzcnt,movbe,f16c")]
fn zero256() -> __m256i {
    _mm256_setzero_si256()
}

#[inline]
#[target_feature(enable = "avx2,avxvnni,bmi1,bmi2,fma,lzcnt,movbe,f16c")]
fn splat256(w: i32) -> __m256i {
    _mm256_set1_epi32(w)
}

#[inline]
#[target_feature(enable = "avx2,avxvnni,bmi1,bmi2,fma,lzcnt,movbe,f16c")]
fn dot256(acc: __m256i, x: __m256i, w: __m256i) -> __m256i {
    _mm256_dpbusd_avx_epi32(acc, x, w)
}

/// The sums of a tile as int32 lanes.
#[inline(always)]
fn lanes<V: bytemuck::Pod>(v: &[V]) -> &[i32] {
    bytemuck::try_cast_slice(v).unwrap_or(&[])
}

/// Four weights as the word `vpdpbusd` reads (their bytes in memory order).
fn word(w: [i8; 4]) -> i32 {
    i32::from_le_bytes(w.map(|x| x as u8))
}

/// Packs weights `[co][ci][k_az][k_el]` into quads `[co][quad][tap]` (tap `3 ka + ke`),
/// missing channels zero.
fn pack3x3<const CI: usize, const CO: usize, const NQ: usize>(
    w: &[[[[i8; 3]; 3]; CI]; CO],
    out: &mut [[[i32; 9]; NQ]; CO],
) {
    for (o, wc) in out.iter_mut().zip(w) {
        for (k, quad) in o.iter_mut().enumerate() {
            for (t, q) in quad.iter_mut().enumerate() {
                let get = |c: usize| wc.get(c).map_or(0, |k3| k3[t / 3][t % 3]);
                *q = word(core::array::from_fn(|j| get(4 * k + j)));
            }
        }
    }
}

/// The weights as the kernels read them.
#[derive(Clone)]
pub struct Packed {
    e1: [[[i32; 9]; 1]; ENC],
    e2: [[[i32; 9]; EQ]; ENC],
    e3: [[[i32; 9]; EQ]; ENC],
    d1: [[[i32; 1]; D1Q]; DEC],
    /// d1's biases less 128 times the sum of its weights (its input is offset by 128).
    d1_bias: [i32; DEC],
    d2: [[[i32; 9]; DQ]; DEC],
    d3: [[[i32; 9]; DQ]; OUT_SLOTS],
    /// The requantisations of e1, e2, e3, d1, d2 (the encoder's layers the first ENC).
    scales: [[Scale; DEC]; 5],
    corr: Scale,
}

impl Packed {
    /// Nothing packed.
    pub const ZERO: Packed = Packed {
        e1: [[[0; 9]; 1]; ENC],
        e2: [[[0; 9]; EQ]; ENC],
        e3: [[[0; 9]; EQ]; ENC],
        d1: [[[0; 1]; D1Q]; DEC],
        d1_bias: [0; DEC],
        d2: [[[0; 9]; DQ]; DEC],
        d3: [[[0; 9]; DQ]; OUT_SLOTS],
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
        for co in 0..DEC {
            let (wc, wf) = (&w.d1_wc[co], &w.d1_wf[co]);
            // Quads 0..CQ are the correlation's channels (the last one's fourth is zero),
            // then the features'.
            let get = |c: usize| {
                let v = if c < 4 * CQ { wc.get(c) } else { wf.get(c - 4 * CQ) };
                v.copied().unwrap_or(0)
            };
            for (k, q) in self.d1[co].iter_mut().enumerate() {
                q[0] = word(core::array::from_fn(|j| get(4 * k + j)));
            }
            let sum: i32 = wc.iter().chain(wf).map(|&x| i32::from(x)).sum();
            // |bias| <= 2^30 and |sum| <= 111 x 128: no overflow.
            self.d1_bias[co] = w.d1.bias[co] - 128 * sum;
        }
    }
}

/// The kernels' maps (about 89 KiB).
#[derive(Clone)]
pub struct Maps {
    /// The padded frame stack's four phases (one quad: the three frames and a zero).
    phases: [Quads<PR, PC>; 4],
    e1: [Padded; EQ],
    e2: [Padded; EQ],
    /// image1's features padded by the correlation's radii (azimuth circular, elevation
    /// zero), as they are.
    f1p: [Quads<FR, FC>; EQ],
    /// `-128` times the sum of `f1p`'s channels at each cell: the correlation's start.
    f1_start: [[i32; FC]; FR],
    /// d1's input: the correlation's quads, then image0's features, offset by 128.
    d1in: [Quads<QH, QW>; D1Q],
    d1: [Padded; DQ],
    d2: [Padded; DQ],
}

impl Maps {
    /// All zero.
    pub const ZERO: Maps = Maps {
        phases: [[[[0; 4]; PC]; PR]; 4],
        e1: [[[[0; 4]; QW + 2]; QH + 2]; EQ],
        e2: [[[[0; 4]; QW + 2]; QH + 2]; EQ],
        f1p: [[[[0; 4]; FC]; FR]; EQ],
        f1_start: [[0; FC]; FR],
        d1in: [[[[0; 4]; QW]; QH]; D1Q],
        d1: [[[[0; 4]; QW + 2]; QH + 2]; DQ],
        d2: [[[[0; 4]; QW + 2]; QH + 2]; DQ],
    };
}

// Tiles: a tile is `CB` output channels by `NT` vectors of one output row, every sum of it
// in a register with its input vectors and a weight. The rows are 48 columns: 3 vectors on
// 512 bits, 6 on 256.
//
// AVX-512 VNNI (32 vector registers): whole rows; the encoder's layers 4 channels x 3
// vectors, d1 and d2 8 x 3, the correlation 4 displacements x 3.
const VNNI_ENC_CB: usize = 4;
const VNNI_DEC_CB: usize = 8;
const VNNI_NT: usize = 3;
const VNNI_CORR_CB: usize = 4;
const VNNI_CORR_NT: usize = 3;
// AVX-VNNI (16 vector registers): half rows, 4 channels x 3 vectors (12 sums, 3 inputs
// and a weight) for every layer and for the correlation. Measured on a Zen 5 EPYC (2
// vCPUs, AVX-512 too, the VEX code limited to 16 registers), cached tick of the shipped
// model, a timing loop, the binaries run in turn twice, as (encoder channels, decoder
// channels, vectors; correlation displacements, vectors): (4, 4, 3; 4, 3) 37.0 and 38.4 us,
// (4, 4, 3; 4, 2) 37.3 and 38.1, (4, 4, 2; 4, 2) 43.1 and 43.2, (4, 4, 6; 4, 3) 47.0 and
// 50.0 (24 sums: spills). Channels come in quads, so 4 or 12 per tile: 12 would spill.
const AVX_ENC_CB: usize = 4;
const AVX_DEC_CB: usize = 4;
const AVX_NT: usize = 3;
const AVX_CORR_CB: usize = 4;
const AVX_CORR_NT: usize = 3;

const _: () = {
    assert!(QW.is_multiple_of(16) && FC.is_multiple_of(16) && STACK <= 4);
    assert!(QW.is_multiple_of(16 * VNNI_NT) && QW.is_multiple_of(16 * VNNI_CORR_NT));
    assert!(QW.is_multiple_of(8 * AVX_NT) && QW.is_multiple_of(8 * AVX_CORR_NT));
    assert!(ENC.is_multiple_of(VNNI_ENC_CB) && DEC.is_multiple_of(VNNI_DEC_CB));
    assert!(ENC.is_multiple_of(AVX_ENC_CB) && DEC.is_multiple_of(AVX_DEC_CB));
    assert!(VNNI_ENC_CB.is_multiple_of(4) && VNNI_DEC_CB.is_multiple_of(4));
    assert!(AVX_ENC_CB.is_multiple_of(4) && AVX_DEC_CB.is_multiple_of(4));
    assert!(VNNI_CORR_CB == 4 && AVX_CORR_CB == 4 && OUT_SLOTS == 4);
};

/// The sums of one tile: columns from vector `v0` of output row `row`, for the `CB` output
/// channels of `w` (`[channel][quad][tap]`), each started at its bias: over `NQ` input
/// quads and the taps, tap `t` of quad `k` reading plane `G k + taps[t].plane` of `x` at
/// row `row + taps[t].row`, columns from `taps[t].col`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn tile_sums<
    O: QuadOps,
    const R: usize,
    const C: usize,
    const NQ: usize,
    const T: usize,
    const G: usize,
    const CB: usize,
    const NT: usize,
>(
    o: O,
    x: &[Quads<R, C>],
    taps: &[Tap; T],
    w: &[[[i32; T]; NQ]; CB],
    bias: &[i32; CB],
    row: usize,
    v0: usize,
) -> [[O::V; NT]; CB] {
    // Loops, not `array::from_fn`, whose closures are not compiled into the entry point.
    let mut acc = [[o.zero(); NT]; CB];
    for (a, &b) in acc.iter_mut().zip(bias) {
        for a in a.iter_mut() {
            *a = o.splat(b);
        }
    }
    for k in 0..NQ {
        for (t, tap) in taps.iter().enumerate() {
            let r = x.get(G * k + tap.plane).and_then(|p| p.get(row + tap.row));
            let Some(seg) = segment::<_, QW>(r.map(|r| &r[..]), tap.col) else { continue };
            let mut xs = [o.zero(); NT];
            for (v, xv) in xs.iter_mut().enumerate() {
                *xv = o.load(seg, v0 + v);
            }
            for c in 0..CB {
                let wv = o.splat(w[c][k][t]);
                for v in 0..NT {
                    acc[c][v] = o.dot(acc[c][v], xs[v], wv);
                }
            }
        }
    }
    acc
}

/// Requantises a tile's `CB` channels (`CB` a multiple of four) by `scales` and hands each
/// quad's run of the tile's columns to `put(quad of the block, run)`: byte `j` of a column
/// is channel `4 quad + j`, requantised, plus `off`, modulo 256 (`off` 128 for a signed
/// map the next layer reads offset, 0 for a ReLU map or a signed one kept as bit patterns).
#[inline(always)]
fn requant_quads<O: QuadOps, const CB: usize, const NT: usize>(
    o: O,
    acc: &[[O::V; NT]; CB],
    scales: &[Scale; CB],
    relu: bool,
    off: i32,
    mut put: impl FnMut(usize, &[[u8; 4]]),
) {
    for j in 0..CB / 4 {
        let mut q = [[0i32; QW]; 4];
        for (i, q) in q.iter_mut().enumerate() {
            o.requant(lanes(&acc[4 * j + i]), scales[4 * j + i], relu, q);
        }
        // The tile's columns only (half a row for AVX-VNNI).
        let n = (NT * O::VQ).min(QW);
        let mut words = [[0u8; 4]; QW];
        for (l, wd) in words[..n].iter_mut().enumerate() {
            let b = |i: usize| ((q[i][l] + off) & 0xff) as u8;
            *wd = [b(0), b(1), b(2), b(3)];
        }
        put(j, &words[..n]);
    }
}

/// A 3 x 3 convolution (or a 1 x 1 with [`TAPS_1X1`]) of `x` by tiles of `CB` output
/// channels and `NT` vectors, requantised by `scales` (see [`requant_quads`] for `relu` and
/// `off`): each quad's run goes to `put(quad, row, first column, run)`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn conv_rows<
    O: QuadOps,
    const R: usize,
    const C: usize,
    const NQ: usize,
    const T: usize,
    const G: usize,
    const CO: usize,
    const CB: usize,
    const NT: usize,
>(
    o: O,
    x: &[Quads<R, C>],
    taps: &[Tap; T],
    w: &[[[i32; T]; NQ]; CO],
    bias: &[i32; CO],
    scales: &[Scale],
    relu: bool,
    off: i32,
    mut put: impl FnMut(usize, usize, usize, &[[u8; 4]]),
) {
    for e in 0..QH {
        for v0 in (0..QW / O::VQ).step_by(NT) {
            for co in (0..CO).step_by(CB) {
                let Some(wb) = w.get(co..).and_then(|s| s.first_chunk::<CB>()) else { continue };
                let acc =
                    tile_sums::<O, R, C, NQ, T, G, CB, NT>(o, x, taps, wb, &block(bias, co), e, v0);
                requant_quads(o, &acc, &block(scales, co), relu, off, |j, run| {
                    put(co / 4 + j, e, v0 * O::VQ, run)
                });
            }
        }
    }
}

/// [`conv_rows`] with ReLU into the interior of the padded planes `out` (one cell each
/// side, columns circular, rows zero).
#[inline(always)]
fn conv_padded<
    O: QuadOps,
    const R: usize,
    const C: usize,
    const NQ: usize,
    const T: usize,
    const G: usize,
    const CO: usize,
    const CB: usize,
    const NT: usize,
>(
    o: O,
    x: &[Quads<R, C>],
    taps: &[Tap; T],
    w: &[[[i32; T]; NQ]; CO],
    bias: &[i32; CO],
    scales: &[Scale],
    out: &mut [Padded],
) {
    conv_rows::<O, R, C, NQ, T, G, CO, CB, NT>(
        o,
        x,
        taps,
        w,
        bias,
        scales,
        true,
        0,
        |k, e, a, run| {
            let row = out.get_mut(k).and_then(|p| p.get_mut(e + 1));
            if let Some(dst) = row.and_then(|r| r.get_mut(1 + a..1 + a + run.len())) {
                dst.copy_from_slice(run);
            }
        },
    );
    out.iter_mut().for_each(wrap_columns);
}

/// The encoder, tiles `CB` channels by `NT` vectors.
#[inline(always)]
fn encode_quads<O: QuadOps, const CB: usize, const NT: usize>(
    o: O,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    stack: &[[[u8; FRAME_H]; FRAME_W]; STACK],
    out: &mut Features,
) {
    // The frames as they are (unsigned bytes); the padding rows and the fourth byte zero.
    fill_phases(stack, &mut m.phases, 0);
    conv_padded::<O, PR, PC, 1, 9, 4, ENC, CB, NT>(
        o,
        &m.phases,
        &TAPS_S2,
        &w.e1,
        &q.e1.bias,
        &w.scales[0],
        &mut m.e1,
    );
    conv_padded::<O, { QH + 2 }, { QW + 2 }, EQ, 9, 1, ENC, CB, NT>(
        o,
        &m.e1,
        &TAPS_S1,
        &w.e2,
        &q.e2.bias,
        &w.scales[1],
        &mut m.e2,
    );
    // Linear, kept as int8 bit patterns.
    conv_rows::<O, { QH + 2 }, { QW + 2 }, EQ, 9, 1, ENC, CB, NT>(
        o,
        &m.e2,
        &TAPS_S1,
        &w.e3,
        &q.e3.bias,
        &w.scales[2],
        false,
        0,
        |k, e, a, run| {
            let row = out.get_mut(k).and_then(|p| p.get_mut(e));
            if let Some(dst) = row.and_then(|r| r.get_mut(a..a + run.len())) {
                dst.copy_from_slice(run);
            }
        },
    );
}

/// The decoder on two encodings, d3's accumulators into `acc`: d1 and d2 in tiles of `CB`
/// channels by `NT` vectors, the correlation in tiles of `XB` displacements by `XT`
/// vectors.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn decode_quads<O: QuadOps, const CB: usize, const NT: usize, const XB: usize, const XT: usize>(
    o: O,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    f0: &Features,
    f1: &Features,
    acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
) {
    let vq = O::VQ;
    let (corr, f0u) = m.d1in.split_at_mut(CQ);
    for k in 0..EQ {
        for e in 0..QH {
            // image0's features offset by 128 (the bit pattern's top bit flipped).
            if let Some(d) = f0u.get_mut(k) {
                for (d, s) in d[e].iter_mut().zip(&f0[k][e]) {
                    *d = s.map(|b| b ^ 0x80);
                }
            }
        }
    }
    pad_features(f1, &mut m.f1p);
    // The starts, a vector of cells at once: 128 (an unsigned byte) times each of image1's
    // bytes.
    let k128 = o.splat(0x8080_8080_u32 as i32);
    for (r, start) in m.f1_start.iter_mut().enumerate() {
        for v in 0..FC / vq {
            let mut s = o.zero();
            for row in m.f1p.iter().filter_map(|p| p.get(r)) {
                s = o.dot(s, k128, o.load(row, v));
            }
            if let Some(d) = start.get_mut(vq * v..vq * v + vq) {
                for (d, x) in d.iter_mut().zip(lanes(core::slice::from_ref(&s))) {
                    // At most 12 x 128 x 128 in magnitude.
                    *d = -x;
                }
            }
        }
    }
    let Some(f0u) = f0u.first_chunk::<EQ>() else { return };
    let ne = 2 * R_EL + 1;
    for e in 0..QH {
        for v0 in (0..QW / vq).step_by(XT) {
            for d0 in (0..4 * CQ).step_by(XB) {
                // Displacement d = (d / ne, d mod ne) reads image1 at row e + d mod ne,
                // columns from d / ne; channels past CORR are zero.
                let mut sums = [[o.zero(); XT]; XB];
                for (c, s) in sums.iter_mut().enumerate() {
                    let d = d0 + c;
                    let start = m.f1_start.get(e + d % ne).and_then(|r| r.get(d / ne..));
                    let (true, Some(start)) = (d < CORR, start) else { continue };
                    for (v, s) in s.iter_mut().enumerate() {
                        *s = o.load(bytemuck::cast_slice(start), v0 + v);
                    }
                }
                for k in 0..EQ {
                    let mut xs = [o.zero(); XT];
                    for (v, x) in xs.iter_mut().enumerate() {
                        *x = o.load(&f0u[k][e], v0 + v);
                    }
                    for (c, s) in sums.iter_mut().enumerate() {
                        let d = d0 + c;
                        let r1 = m.f1p[k].get(e + d % ne).map(|r| &r[..]);
                        let (true, Some(s1)) = (d < CORR, segment::<_, QW>(r1, d / ne)) else {
                            continue;
                        };
                        for v in 0..XT {
                            s[v] = o.dot(s[v], xs[v], o.load(s1, v0 + v));
                        }
                    }
                }
                requant_quads(o, &sums, &[w.corr; XB], false, 128, |_, run| {
                    let row = corr.get_mut(d0 / 4).and_then(|p| p.get_mut(e));
                    if let Some(dst) = row.and_then(|r| r.get_mut(v0 * vq..v0 * vq + run.len())) {
                        dst.copy_from_slice(run);
                    }
                });
            }
        }
    }
    conv_padded::<O, QH, QW, D1Q, 1, 1, DEC, CB, NT>(
        o,
        &m.d1in,
        &TAPS_1X1,
        &w.d1,
        &w.d1_bias,
        &w.scales[3],
        &mut m.d1,
    );
    conv_padded::<O, { QH + 2 }, { QW + 2 }, DQ, 9, 1, DEC, CB, NT>(
        o,
        &m.d1,
        &TAPS_S1,
        &w.d2,
        &q.d2.bias,
        &w.scales[4],
        &mut m.d2,
    );
    for e in 0..QH {
        for v0 in (0..QW / vq).step_by(NT) {
            let sums = tile_sums::<O, { QH + 2 }, { QW + 2 }, DQ, 9, 1, OUT_SLOTS, NT>(
                o, &m.d2, &TAPS_S1, &w.d3, &q.d3_b, e, v0,
            );
            for (c, s) in sums.iter().enumerate() {
                let cols = acc[c].get_mut(v0 * vq..).unwrap_or_default();
                for (a, x) in cols.iter_mut().zip(lanes(s)) {
                    a[e] = *x;
                }
            }
        }
    }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn encode_vnni(
    o: Vnni,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    stack: &[[[u8; FRAME_H]; FRAME_W]; STACK],
    out: &mut Features,
) {
    encode_quads::<Vnni, VNNI_ENC_CB, VNNI_NT>(o, w, q, m, stack, out);
}

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn decode_vnni(
    o: Vnni,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    f0: &Features,
    f1: &Features,
    acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
) {
    decode_quads::<Vnni, VNNI_DEC_CB, VNNI_NT, VNNI_CORR_CB, VNNI_CORR_NT>(o, w, q, m, f0, f1, acc);
}

#[target_feature(enable = "avx2,avxvnni,bmi1,bmi2,fma,lzcnt,movbe,f16c")]
fn encode_avx_vnni(
    o: AvxVnni,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    stack: &[[[u8; FRAME_H]; FRAME_W]; STACK],
    out: &mut Features,
) {
    encode_quads::<AvxVnni, AVX_ENC_CB, AVX_NT>(o, w, q, m, stack, out);
}

#[target_feature(enable = "avx2,avxvnni,bmi1,bmi2,fma,lzcnt,movbe,f16c")]
fn decode_avx_vnni(
    o: AvxVnni,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    f0: &Features,
    f1: &Features,
    acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
) {
    decode_quads::<AvxVnni, AVX_DEC_CB, AVX_NT, AVX_CORR_CB, AVX_CORR_NT>(o, w, q, m, f0, f1, acc);
}

/// The encoder (the same integers as the reference kernels).
#[allow(unsafe_code)]
pub fn encode(
    isa: Quad,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    stack: &[[[u8; FRAME_H]; FRAME_W]; STACK],
    out: &mut Features,
) {
    // SAFETY: the only requirement of a `#[target_feature]` function is that the CPU has
    // the features; a token exists only where it has (`Vnni::detect`, `AvxVnni::detect`).
    unsafe {
        match isa {
            Quad::Avx512(o) => encode_vnni(o, w, q, m, stack, out),
            Quad::Avx(o) => encode_avx_vnni(o, w, q, m, stack, out),
        }
    }
}

/// The decoder on two encodings: d3's accumulators into `acc`.
#[allow(unsafe_code)]
pub fn decode(
    isa: Quad,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    f0: &Features,
    f1: &Features,
    acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
) {
    // SAFETY: as in `encode`.
    unsafe {
        match isa {
            Quad::Avx512(o) => decode_vnni(o, w, q, m, f0, f1, acc),
            Quad::Avx(o) => decode_avx_vnni(o, w, q, m, f0, f1, acc),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `vpdpbusd` of `x` and `w` on every lane of one vector of family `o`, from `acc`.
    fn dot_lanes<O: QuadOps>(o: O, acc: i32, x: [u8; 4], w: [i8; 4]) -> std::vec::Vec<i32> {
        let row = [x; 16];
        let s = o.dot(o.splat(acc), o.load(&row, 0), o.splat(word(w)));
        lanes(core::slice::from_ref(&s)).to_vec()
    }

    #[test]
    fn both_widths_add_four_exact_products_per_lane() {
        let cases = [([255; 4], [-128i8; 4], 7), ([255, 0, 255, 1], [127, -128, -128, 127], -3)];
        let mut ran = 0;
        for (x, w, acc) in cases {
            let want = acc + (0..4).map(|j| i32::from(x[j]) * i32::from(w[j])).sum::<i32>();
            if let Some(o) = Vnni::detect() {
                assert_eq!(dot_lanes(o, acc, x, w), [want; 16]);
                ran += 1;
            }
            if let Some(o) = AvxVnni::detect() {
                assert_eq!(dot_lanes(o, acc, x, w), [want; 8]);
                ran += 1;
            }
        }
        if ran == 0 {
            std::eprintln!("no VNNI on this CPU: nothing to run (the families' tests say so too)");
        }
    }

    #[test]
    fn the_tokens_exist_exactly_where_std_detects_their_features() {
        use std::is_x86_feature_detected as has;
        let v3 = has!("bmi1") && has!("bmi2") && has!("fma") && has!("lzcnt") && has!("movbe");
        let avx = has!("avx2") && has!("avxvnni") && has!("f16c") && v3;
        assert_eq!(AvxVnni::detect().is_some(), avx);
        let vnni = has!("avx512f") && has!("avx512bw") && has!("avx512vnni");
        assert_eq!(Vnni::detect().is_some(), vnni);
    }
}
