//! The flow network's fast path on CPUs with AVX-512 VNNI: channels in quads, for
//! `vpdpbusd`.
//!
//! Chosen at run time where CPUID reports `avx512f`, `avx512bw` and `avx512vnni` (Ice Lake,
//! Sapphire Rapids, Zen 4 and later): [`Vnni`] is the token of that answer.
//! `vpdpbusd` multiplies 64 unsigned bytes by 64 signed bytes and adds each four adjacent
//! products to one of 16 int32 lanes, exactly (no saturation): one instruction is 64
//! multiply-accumulates, four times the pair kernels' `vpdpwssd` on 256 bits.
//!
//! A map is held as planes of channel quads, `[quad][row][column][4]` bytes, rows along
//! elevation; sixteen columns of a quad are one vector. The unsigned operand is the map:
//! frames and ReLU outputs as they are, signed maps (the correlation, image0's features)
//! offset by 128, with `-128 sum w` folded into the next layer's biases. The signed operand
//! is the weights, or for the correlation image1's features as they are, with
//! `-128 sum f1` over all twelve channels of the displaced cell (a plane computed per tick)
//! as the sums' start.
//! The integer sums are the reference kernels' exactly: the tests hold the whole network
//! to [`crate::qnn`] bit for bit.
//!
//! Two calls are `unsafe`: [`encode`] and [`decode`] call the `#[target_feature]` kernels,
//! sound because they take a [`Vnni`], which exists only where the CPU has those features.

use core::arch::x86_64::{__m512i, _mm512_dpbusd_epi32, _mm512_set1_epi32, _mm512_setzero_si512};

#[cfg(test)]
pub use super::quadmaps::features_from;
pub use super::quadmaps::Features;
use super::quadmaps::{fill_phases, pad_features, Padded, Quads, CQ, D1Q, DQ, EQ, FC, FR, PC, PR};
use super::{QFlowWeights, CORR, DEC, ENC, OUT_SLOTS, QH, QW, R_EL};
use crate::dims::{FRAME_H, FRAME_W, STACK};
use crate::qpair::{
    apply_lanes, block, segment, wrap_columns, Scale, Tap, TAPS_1X1, TAPS_S1, TAPS_S2,
};

cpufeatures::new!(cpuid_vnni, "avx512f", "avx512bw", "avx512vnni");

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

/// Columns per vector.
const VQ: usize = 16;
/// Vectors per output row (every kernel computes whole rows).
const NV: usize = QW / VQ;

// Output channels per block: the encoder's layers 4 x 3 vectors, d1 and d2 8 x 3, the
// correlation 4 displacements x 3 (every sum in a register; 32 vector registers).
const ENC_CB: usize = 4;
const DEC_CB: usize = 8;
const CORR_CB: usize = 4;

const _: () = {
    assert!(QW.is_multiple_of(VQ) && FC.is_multiple_of(VQ) && STACK <= 4);
    assert!(ENC.is_multiple_of(ENC_CB) && DEC.is_multiple_of(DEC_CB) && OUT_SLOTS <= DEC_CB);
    assert!(ENC_CB.is_multiple_of(4) && DEC_CB.is_multiple_of(4) && CORR_CB == 4);
};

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

/// Vector `v` (columns `VQ v..VQ v + VQ`) of a row segment, zero past its end.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn load<const W: usize>(seg: &[[u8; 4]; W], v: usize) -> __m512i {
    match seg.as_flattened().get(4 * VQ * v..).and_then(|r| r.first_chunk::<{ 4 * VQ }>()) {
        Some(a) => bytemuck::cast(*a),
        None => _mm512_setzero_si512(),
    }
}

/// The sums of one output row (all [`QW`] columns) for the `CB` output channels of `w`
/// (`[channel][quad][tap]`), each started at its bias: over `NQ` input quads and the taps,
/// tap `t` of quad `k` reading plane `G k + taps[t].plane` of `x` at row
/// `row + taps[t].row`, columns from `taps[t].col`.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn row_sums<
    const R: usize,
    const C: usize,
    const NQ: usize,
    const T: usize,
    const G: usize,
    const CB: usize,
>(
    x: &[Quads<R, C>],
    taps: &[Tap; T],
    w: &[[[i32; T]; NQ]; CB],
    bias: &[i32; CB],
    row: usize,
) -> [[__m512i; NV]; CB] {
    let mut acc: [[__m512i; NV]; CB] = core::array::from_fn(|c| [_mm512_set1_epi32(bias[c]); NV]);
    for k in 0..NQ {
        for (t, tap) in taps.iter().enumerate() {
            let r = x.get(G * k + tap.plane).and_then(|p| p.get(row + tap.row));
            let Some(seg) = segment::<_, QW>(r.map(|r| &r[..]), tap.col) else { continue };
            let xs: [__m512i; NV] = core::array::from_fn(|v| load(seg, v));
            for c in 0..CB {
                let wv = _mm512_set1_epi32(w[c][k][t]);
                for v in 0..NV {
                    acc[c][v] = _mm512_dpbusd_epi32(acc[c][v], xs[v], wv);
                }
            }
        }
    }
    acc
}

/// Requantises a row block's `CB` channels (`CB` a multiple of four) by `scales` and hands
/// each quad's row to `put(quad of the block, row)`: byte `j` of a column is channel
/// `4 quad + j`, requantised, plus `off`, modulo 256 (`off` 128 for a signed map the next
/// layer reads offset, 0 for a ReLU map or a signed one kept as bit patterns).
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn requant_quads<const CB: usize>(
    acc: &[[__m512i; NV]; CB],
    scales: &[Scale; CB],
    relu: bool,
    off: i32,
    mut put: impl FnMut(usize, &[[u8; 4]; QW]),
) {
    for j in 0..CB / 4 {
        let mut q = [[0i32; QW]; 4];
        for (i, q) in q.iter_mut().enumerate() {
            let a: [i32; QW] = bytemuck::cast(acc[4 * j + i]);
            apply_lanes(&a, scales[4 * j + i], relu, q);
        }
        let words: [u32; QW] = core::array::from_fn(|l| {
            let b = |i: usize| ((q[i][l] + off) & 0xff) as u32;
            b(0) | (b(1) << 8) | (b(2) << 16) | (b(3) << 24)
        });
        put(j, &bytemuck::cast(words));
    }
}

/// A 3 x 3 convolution (or a 1 x 1 with [`TAPS_1X1`]) of `x` by blocks of `CB` output
/// channels, requantised by `scales` (see [`requant_quads`] for `relu` and `off`): each
/// quad's output row goes to `put(quad, row, run)`.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
#[allow(clippy::too_many_arguments)]
fn conv_rows<
    const R: usize,
    const C: usize,
    const NQ: usize,
    const T: usize,
    const G: usize,
    const CO: usize,
    const CB: usize,
>(
    x: &[Quads<R, C>],
    taps: &[Tap; T],
    w: &[[[i32; T]; NQ]; CO],
    bias: &[i32; CO],
    scales: &[Scale],
    relu: bool,
    off: i32,
    mut put: impl FnMut(usize, usize, &[[u8; 4]; QW]),
) {
    for e in 0..QH {
        for co in (0..CO).step_by(CB) {
            let Some(wb) = w.get(co..).and_then(|s| s.first_chunk::<CB>()) else { continue };
            let acc = row_sums::<R, C, NQ, T, G, CB>(x, taps, wb, &block(bias, co), e);
            requant_quads(&acc, &block(scales, co), relu, off, |j, run| put(co / 4 + j, e, run));
        }
    }
}

/// [`conv_rows`] with ReLU into the interior of the padded planes `out` (one cell each
/// side, columns circular, rows zero).
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn conv_padded<
    const R: usize,
    const C: usize,
    const NQ: usize,
    const T: usize,
    const G: usize,
    const CO: usize,
    const CB: usize,
>(
    x: &[Quads<R, C>],
    taps: &[Tap; T],
    w: &[[[i32; T]; NQ]; CO],
    bias: &[i32; CO],
    scales: &[Scale],
    out: &mut [Padded],
) {
    conv_rows::<R, C, NQ, T, G, CO, CB>(x, taps, w, bias, scales, true, 0, |k, e, run| {
        if let Some(row) = out.get_mut(k).and_then(|p| p.get_mut(e + 1)) {
            if let Some(dst) = row.get_mut(1..).and_then(|r| r.first_chunk_mut()) {
                *dst = *run;
            }
        }
    });
    out.iter_mut().for_each(wrap_columns);
}

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn encode_vnni(
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    stack: &[[[u8; FRAME_H]; FRAME_W]; STACK],
    out: &mut Features,
) {
    // The frames as they are (unsigned bytes); the padding rows and the fourth byte zero.
    fill_phases(stack, &mut m.phases, 0);
    conv_padded::<PR, PC, 1, 9, 4, ENC, ENC_CB>(
        &m.phases,
        &TAPS_S2,
        &w.e1,
        &q.e1.bias,
        &w.scales[0],
        &mut m.e1,
    );
    conv_padded::<{ QH + 2 }, { QW + 2 }, EQ, 9, 1, ENC, ENC_CB>(
        &m.e1,
        &TAPS_S1,
        &w.e2,
        &q.e2.bias,
        &w.scales[1],
        &mut m.e2,
    );
    // Linear, kept as int8 bit patterns.
    conv_rows::<{ QH + 2 }, { QW + 2 }, EQ, 9, 1, ENC, ENC_CB>(
        &m.e2,
        &TAPS_S1,
        &w.e3,
        &q.e3.bias,
        &w.scales[2],
        false,
        0,
        |k, e, run| {
            if let Some(row) = out.get_mut(k).and_then(|p| p.get_mut(e)) {
                *row = *run;
            }
        },
    );
}

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn decode_vnni(
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    f0: &Features,
    f1: &Features,
    acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
) {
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
    // The starts, 16 cells at once: 128 (an unsigned byte) times each of image1's bytes.
    let k128 = _mm512_set1_epi32(0x8080_8080_u32 as i32);
    for (r, start) in m.f1_start.iter_mut().enumerate() {
        let mut s = [_mm512_setzero_si512(); FC / VQ];
        for row in m.f1p.iter().filter_map(|p| p.get(r)) {
            for (v, s) in s.iter_mut().enumerate() {
                *s = _mm512_dpbusd_epi32(*s, k128, load(row, v));
            }
        }
        let s: [i32; FC] = bytemuck::cast(s);
        for (d, x) in start.iter_mut().zip(s) {
            // At most 12 x 128 x 128 in magnitude.
            *d = -x;
        }
    }
    let Some(f0u) = f0u.first_chunk::<EQ>() else { return };
    let ne = 2 * R_EL + 1;
    for e in 0..QH {
        for d0 in (0..4 * CQ).step_by(CORR_CB) {
            // Displacement d = (d / ne, d mod ne) reads image1 at row e + d mod ne, columns
            // from d / ne; channels past CORR are zero.
            let mut sums = [[_mm512_setzero_si512(); NV]; CORR_CB];
            for (c, s) in sums.iter_mut().enumerate() {
                let d = d0 + c;
                let Some(start) = m.f1_start.get(e + d % ne).and_then(|r| r.get(d / ne..)) else {
                    continue;
                };
                if d >= CORR {
                    continue;
                }
                for (v, s) in s.iter_mut().enumerate() {
                    if let Some(x) = start.get(VQ * v..).and_then(|x| x.first_chunk::<VQ>()) {
                        *s = bytemuck::cast(*x);
                    }
                }
            }
            for k in 0..EQ {
                let xs: [__m512i; NV] = core::array::from_fn(|v| load(&f0u[k][e], v));
                for (c, s) in sums.iter_mut().enumerate() {
                    let d = d0 + c;
                    let r1 = m.f1p[k].get(e + d % ne).map(|r| &r[..]);
                    let (true, Some(s1)) = (d < CORR, segment::<_, QW>(r1, d / ne)) else {
                        continue;
                    };
                    for v in 0..NV {
                        s[v] = _mm512_dpbusd_epi32(s[v], xs[v], load(s1, v));
                    }
                }
            }
            requant_quads(&sums, &[w.corr; CORR_CB], false, 128, |_, run| {
                if let Some(row) = corr.get_mut(d0 / 4).and_then(|p| p.get_mut(e)) {
                    *row = *run;
                }
            });
        }
    }
    conv_padded::<QH, QW, D1Q, 1, 1, DEC, DEC_CB>(
        &m.d1in,
        &TAPS_1X1,
        &w.d1,
        &w.d1_bias,
        &w.scales[3],
        &mut m.d1,
    );
    conv_padded::<{ QH + 2 }, { QW + 2 }, DQ, 9, 1, DEC, DEC_CB>(
        &m.d1,
        &TAPS_S1,
        &w.d2,
        &q.d2.bias,
        &w.scales[4],
        &mut m.d2,
    );
    for e in 0..QH {
        let sums = row_sums::<{ QH + 2 }, { QW + 2 }, DQ, 9, 1, OUT_SLOTS>(
            &m.d2, &TAPS_S1, &w.d3, &q.d3_b, e,
        );
        for (c, s) in sums.iter().enumerate() {
            let s: [i32; QW] = bytemuck::cast(*s);
            for (a, x) in s.iter().enumerate() {
                acc[c][a][e] = *x;
            }
        }
    }
}

/// The encoder (the same integers as the reference kernels).
#[allow(unsafe_code)]
pub fn encode(
    _: Vnni,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    stack: &[[[u8; FRAME_H]; FRAME_W]; STACK],
    out: &mut Features,
) {
    // SAFETY: the only requirement of a `#[target_feature]` function is that the CPU has
    // the features; a `Vnni` exists only where it has (`Vnni::detect`).
    unsafe { encode_vnni(w, q, m, stack, out) }
}

/// The decoder on two encodings: d3's accumulators into `acc`.
#[allow(unsafe_code)]
pub fn decode(
    _: Vnni,
    w: &Packed,
    q: &QFlowWeights,
    m: &mut Maps,
    f0: &Features,
    f1: &Features,
    acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
) {
    // SAFETY: as in `encode`.
    unsafe { decode_vnni(w, q, m, f0, f1, acc) }
}
