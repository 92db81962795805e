//! The network on [`crate::qpair`]'s kernels: maps as channel pairs (every target without
//! AVX-512 VNNI, and any with `P2M_PORTABLE_KERNELS=1` at build time).

use super::*;
use crate::qpair::{
    block, corr_row, pack3x3, phase_index, put_run, requant_block, row_sums, wrap_columns, PairOps,
    Plane, Plane8, Scale, Tap, Wide, TAPS_1X1, TAPS_S1, TAPS_S2, V,
};

/// Channel pairs of the encoder's maps.
const EP: usize = ENC / 2;
/// Channel pairs of the decoder's maps.
const DP: usize = DEC / 2;
/// Channel pairs of the frame stack (the last one's partner is zero).
const SP: usize = STACK.div_ceil(2);
/// Channel pairs of the correlation (the last one's partner is zero).
const CP: usize = CORR.div_ceil(2);
/// Channel pairs of d1's input: the correlation's, then image0's features.
const D1P: usize = CP + EP;
// The portable family's tiles (`Wide`): one output row's `NV V` columns for a block of
// output channels, every sum in a register across all taps. Chosen by measurement on the
// Zen 4 machine with AVX-512 (32 vector registers; `cargo bench -p p2m-benches --bench
// flow`, cached tick, native build): encoder 6 channels x 3 vectors 69-72 us against 4 x 6
// (24 sums, with spills) 80 us; decoder 8 x 3 against 4 x 6, 8 x 2 and 16 x 1 (70-80 us);
// the correlation 2 x 6 (each displacement's vectors read image1 at their own offset) 68 us
// against 4 x 3 72-74 us and 10 x 2 106 us. The AVX2 family's are in `avx2.rs`.
/// Output channels per tile of the encoder's layers.
const ENC_CB: usize = 6;
/// Output channels per tile of d1 and d2.
const DEC_CB: usize = 8;
/// Vectors per tile of the convolutions.
const NV: usize = 3;
/// Columns per tile of the convolutions.
const TW: usize = NV * V;
/// Channels per tile of the correlation.
const CORR_CB: usize = 2;
/// Vectors per tile of the correlation.
const CORR_NV: usize = 6;
/// Columns per tile of the correlation.
const CORR_TW: usize = CORR_NV * V;
/// Rows and columns of the stride-2 layer's phase planes.
const PR: usize = (FRAME_H + 2) / 2;
/// See [`PR`].
const PC: usize = (FRAME_W + 2) / 2;

const _: () = {
    assert!(ENC.is_multiple_of(2) && DEC.is_multiple_of(2) && OUT_SLOTS.is_multiple_of(2));
    // The phase planes hold every padded cell: output (a, e) of the stride-2 layer reads
    // padded (2a + ka, 2e + ke), phase row e + ke / 2 <= QH, column a + ka / 2 <= QW.
    assert!(PR == QH + 1 && PC == QW + 1);
};

/// A map padded by one cell each side, as channel pairs.
type Padded2 = Plane<{ QH + 2 }, { QW + 2 }>;

/// Encoded features as the cache keeps them: channel pairs, int8, rows along elevation.
pub type Features = [Plane8<QH, QW>; EP];

/// The weights as the fast kernels read them: channel pairs `[out][pair][tap]`.
#[derive(Clone)]
pub(super) struct Packed {
    e1: [[[[i16; 2]; 9]; SP]; ENC],
    e2: [[[[i16; 2]; 9]; EP]; ENC],
    e3: [[[[i16; 2]; 9]; EP]; ENC],
    d1: [[[[i16; 2]; 1]; D1P]; DEC],
    d2: [[[[i16; 2]; 9]; DP]; DEC],
    d3: [[[[i16; 2]; 9]; DP]; OUT_SLOTS],
    /// The requantisations of e1, e2, e3, d1, d2 (d1 and d2 have DEC channels, the encoder's
    /// layers the first ENC), and the correlation's.
    scales: [[Scale; DEC]; 5],
    corr: Scale,
}

impl Packed {
    pub(super) const ZERO: Packed = Packed {
        e1: [[[[0; 2]; 9]; SP]; ENC],
        e2: [[[[0; 2]; 9]; EP]; ENC],
        e3: [[[[0; 2]; 9]; EP]; ENC],
        d1: [[[[0; 2]; 1]; D1P]; DEC],
        d2: [[[[0; 2]; 9]; DP]; DEC],
        d3: [[[[0; 2]; 9]; DP]; OUT_SLOTS],
        scales: [[Scale::new(0, 0); DEC]; 5],
        corr: Scale::new(0, 0),
    };

    pub(super) fn pack(&mut self, w: &QFlowWeights) {
        pack3x3(&w.e1_w, &mut self.e1);
        pack3x3(&w.e2_w, &mut self.e2);
        pack3x3(&w.e3_w, &mut self.e3);
        pack3x3(&w.d2_w, &mut self.d2);
        pack3x3(&w.d3_w, &mut self.d3);
        (self.scales, self.corr) = w.scales();
        for (co, d1) in self.d1.iter_mut().enumerate() {
            let (wc, wf) = (&w.d1_wc[co], &w.d1_wf[co]);
            for (k, p) in d1.iter_mut().enumerate() {
                let get = |c: usize| {
                    let v = if k < CP { wc.get(c) } else { wf.get(c - 2 * CP) };
                    v.map_or(0, |x| i16::from(*x))
                };
                p[0] = [get(2 * k), get(2 * k + 1)];
            }
        }
    }
}

/// The fast kernels' maps, as channel pairs (about 170 KiB).
#[derive(Clone)]
pub(super) struct Maps {
    /// The padded frame stack's four phases per pair, pair-major.
    phases: [Plane<PR, PC>; 4 * SP],
    e1: [Padded2; EP],
    e2: [Padded2; EP],
    /// image1's features padded by the correlation's radii (azimuth circular, elevation
    /// zero).
    f1p: [Plane<{ QH + 2 * R_EL }, { QW + 2 * R_AZ }>; EP],
    /// d1's input: the correlation's pairs, then image0's features.
    d1in: [Plane<QH, QW>; D1P],
    d1: [Padded2; DP],
    d2: [Padded2; DP],
}

impl Maps {
    pub(super) const ZERO: Maps = Maps {
        phases: [[[[0; 2]; PC]; PR]; 4 * SP],
        e1: [[[[0; 2]; QW + 2]; QH + 2]; EP],
        e2: [[[[0; 2]; QW + 2]; QH + 2]; EP],
        f1p: [[[[0; 2]; QW + 2 * R_AZ]; QH + 2 * R_EL]; EP],
        d1in: [[[[0; 2]; QW]; QH]; D1P],
        d1: [[[[0; 2]; QW + 2]; QH + 2]; DP],
        d2: [[[[0; 2]; QW + 2]; QH + 2]; DP],
    };
}

/// A block of `N` output channels' weights, `w[co..co + N]`.
#[inline(always)]
fn wblock<T, const N: usize>(w: &[T], co: usize) -> Option<&[T; N]> {
    w.get(co..).and_then(|s| s.first_chunk::<N>())
}

/// A 3 x 3 convolution (or a 1 x 1 with [`TAPS_1X1`]) of `x` by row tiles of `CB` output
/// channels, requantised by `scales`: each run goes to `put(pair, row, column, run)`.
// The input, its taps, the packed weights, bias and requantisation, ReLU and the output.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn conv_tiles<
    O: PairOps,
    const R: usize,
    const C: usize,
    const NP: usize,
    const T: usize,
    const G: usize,
    const CO: usize,
    const CB: usize,
    const NV: usize,
    const TW: usize,
>(
    o: O,
    x: &[Plane<R, C>],
    taps: &[Tap; T],
    w: &[[[[i16; 2]; T]; NP]; CO],
    bias: &[i32; CO],
    scales: &[Scale],
    relu: bool,
    mut put: impl FnMut(usize, usize, usize, &[i16; 2 * V]),
) {
    for e in 0..QH {
        for c0 in (0..QW).step_by(TW) {
            for co in (0..CO).step_by(CB) {
                let Some(wb) = wblock::<_, CB>(w, co) else { continue };
                let bias = block(bias, co);
                let acc = row_sums::<O, R, C, NP, T, G, CB, NV, TW>(o, x, taps, wb, &bias, e, c0);
                requant_block(o, &acc, &block(scales, co), relu, |j, v, run| {
                    put(co / 2 + j, e, c0 + V * v, &run);
                });
            }
        }
    }
}

/// [`conv_tiles`] into the interior of the padded pair planes `out` (one cell each side,
/// columns circular, rows zero).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn conv_pairs<
    O: PairOps,
    const R: usize,
    const C: usize,
    const NP: usize,
    const T: usize,
    const G: usize,
    const CO: usize,
    const RO: usize,
    const CL: usize,
    const CB: usize,
    const NV: usize,
    const TW: usize,
>(
    o: O,
    x: &[Plane<R, C>],
    taps: &[Tap; T],
    w: &[[[[i16; 2]; T]; NP]; CO],
    bias: &[i32; CO],
    scales: &[Scale],
    relu: bool,
    out: &mut [Plane<RO, CL>],
) {
    conv_tiles::<O, R, C, NP, T, G, CO, CB, NV, TW>(
        o,
        x,
        taps,
        w,
        bias,
        scales,
        relu,
        |k, e, a, run| {
            if let Some(row) = out.get_mut(k).and_then(|p| p.get_mut(e + 1)) {
                put_run(row, a + 1, run);
            }
        },
    );
    out.iter_mut().for_each(wrap_columns);
}

/// The encoder with the pair kernels of `o`, tiles of `ECB` output channels by `NV` vectors
/// (`TW` columns): the same integers as [`encode_reference`].
#[inline(always)]
pub(super) fn encode<O: PairOps, const ECB: usize, const NV: usize, const TW: usize>(
    o: O,
    w: &Packed,
    q: &QFlowWeights,
    p: &mut Maps,
    stack: &Stack,
    out: &mut Features,
) {
    // Whole tiles cover the layers' rows and channels (`requant_block` takes channel pairs).
    const { assert!(TW == NV * V && QW.is_multiple_of(TW) && ENC.is_multiple_of(ECB)) };
    const { assert!(ECB.is_multiple_of(2)) };
    // The padded stack's phases: padded column pa = a + 1 (circular), row pe = e + 1 (the
    // zero rows are never written).
    for (c, frame) in stack.iter().enumerate() {
        let (k, s) = (c / 2, c % 2);
        for pa in 0..FRAME_W + 2 {
            let col = &frame[(pa + FRAME_W - 1) % FRAME_W];
            for (e, &x) in col.iter().enumerate() {
                let pe = e + 1;
                if let Some(ph) = p.phases.get_mut(4 * k + phase_index(pa, pe)) {
                    ph[pe / 2][pa / 2][s] = i16::from(x);
                }
            }
        }
    }
    conv_pairs::<O, PR, PC, SP, 9, 4, ENC, { QH + 2 }, { QW + 2 }, ECB, NV, TW>(
        o,
        &p.phases,
        &TAPS_S2,
        &w.e1,
        &q.e1.bias,
        &w.scales[0],
        true,
        &mut p.e1,
    );
    conv_pairs::<O, { QH + 2 }, { QW + 2 }, EP, 9, 1, ENC, { QH + 2 }, { QW + 2 }, ECB, NV, TW>(
        o,
        &p.e1,
        &TAPS_S1,
        &w.e2,
        &q.e2.bias,
        &w.scales[1],
        true,
        &mut p.e2,
    );
    conv_tiles::<O, { QH + 2 }, { QW + 2 }, EP, 9, 1, ENC, ECB, NV, TW>(
        o,
        &p.e2,
        &TAPS_S1,
        &w.e3,
        &q.e3.bias,
        &w.scales[2],
        false,
        |k, e, a, run| {
            if let Some(row) = out.get_mut(k).and_then(|p| p.get_mut(e)) {
                // Requantised to int8 already: the narrowing is exact.
                put_run(row, a, &run.map(|x| x as i8));
            }
        },
    );
}

/// The decoder with the pair kernels of `o` on two encodings, d3's accumulators into `acc`:
/// tiles of `DCB` output channels by `NV` vectors (`TW` columns), the correlation's of
/// `CCB` displacements by `CNV` vectors (`CTW` columns).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn decode<
    O: PairOps,
    const DCB: usize,
    const NV: usize,
    const TW: usize,
    const CCB: usize,
    const CNV: usize,
    const CTW: usize,
>(
    o: O,
    w: &Packed,
    q: &QFlowWeights,
    p: &mut Maps,
    f0: &Features,
    f1: &Features,
    acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
) {
    const { assert!(TW == NV * V && QW.is_multiple_of(TW) && DEC.is_multiple_of(DCB)) };
    const { assert!(CTW == CNV * V && QW.is_multiple_of(CTW) && (2 * CP).is_multiple_of(CCB)) };
    const { assert!(DCB.is_multiple_of(2) && CCB.is_multiple_of(2)) };
    let widen = |d: &mut [[i16; 2]], s: &[[i8; 2]]| {
        for (d, s) in d.iter_mut().zip(s) {
            *d = s.map(i16::from);
        }
    };
    let (corr, f0p) = p.d1in.split_at_mut(CP);
    for k in 0..EP {
        for e in 0..QH {
            if let Some(d) = f0p.get_mut(k) {
                widen(&mut d[e], &f0[k][e]);
            }
            // Padded column pa holds azimuth (pa - R_AZ) mod QW, in three runs.
            let row = &mut p.f1p[k][e + R_EL];
            let src = &f1[k][e];
            widen(&mut row[..R_AZ], &src[QW - R_AZ..]);
            widen(&mut row[R_AZ..R_AZ + QW], src);
            widen(&mut row[R_AZ + QW..], &src[..R_AZ]);
        }
    }
    let Some(f0p) = f0p.first_chunk::<EP>() else { return };
    let ne = 2 * R_EL + 1;
    for e in 0..QH {
        for c0 in (0..QW).step_by(CTW) {
            for d0 in (0..2 * CP).step_by(CCB) {
                let sums =
                    corr_row::<O, QH, QW, { QH + 2 * R_EL }, { QW + 2 * R_AZ }, EP, CCB, CNV, CTW>(
                        o, f0p, &p.f1p, ne, CORR, d0, e, c0,
                    );
                requant_block(o, &sums, &[w.corr; CCB], false, |j, v, run| {
                    if let Some(row) = corr.get_mut(d0 / 2 + j).and_then(|p| p.get_mut(e)) {
                        put_run(row, c0 + V * v, &run);
                    }
                });
            }
        }
    }
    conv_pairs::<O, QH, QW, D1P, 1, 1, DEC, { QH + 2 }, { QW + 2 }, DCB, NV, TW>(
        o,
        &p.d1in,
        &TAPS_1X1,
        &w.d1,
        &q.d1.bias,
        &w.scales[3],
        true,
        &mut p.d1,
    );
    conv_pairs::<O, { QH + 2 }, { QW + 2 }, DP, 9, 1, DEC, { QH + 2 }, { QW + 2 }, DCB, NV, TW>(
        o,
        &p.d1,
        &TAPS_S1,
        &w.d2,
        &q.d2.bias,
        &w.scales[4],
        true,
        &mut p.d2,
    );
    for e in 0..QH {
        let sums = row_sums::<O, { QH + 2 }, { QW + 2 }, DP, 9, 1, OUT_SLOTS, { QW / V }, QW>(
            o, &p.d2, &TAPS_S1, &w.d3, &q.d3_b, e, 0,
        );
        for (c, s) in sums.iter().enumerate() {
            let s: [i32; QW] = bytemuck::cast(*s);
            for (a, x) in s.iter().enumerate() {
                acc[c][a][e] = *x;
            }
        }
    }
}

/// The encoder on the portable family.
pub(super) fn encode_portable(
    w: &Packed,
    q: &QFlowWeights,
    p: &mut Maps,
    stack: &Stack,
    out: &mut Features,
) {
    encode::<Wide, ENC_CB, NV, TW>(Wide, w, q, p, stack, out);
}

/// The decoder on the portable family.
pub(super) fn decode_portable(
    w: &Packed,
    q: &QFlowWeights,
    p: &mut Maps,
    f0: &Features,
    f1: &Features,
    acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
) {
    decode::<Wide, DEC_CB, NV, TW, CORR_CB, CORR_NV, CORR_TW>(Wide, w, q, p, f0, f1, acc);
}

/// Reference-layout features (`[channel][azimuth][elevation]`) as the cache keeps them.
#[cfg(test)]
pub(super) fn features_from(f: &[[[i8; QH]; QW]; ENC]) -> Features {
    let mut out: Features = [[[[0; 2]; QW]; QH]; EP];
    for (c, fc) in f.iter().enumerate() {
        for (a, col) in fc.iter().enumerate() {
            for (e, &x) in col.iter().enumerate() {
                out[c / 2][e][a][c % 2] = x;
            }
        }
    }
    out
}
