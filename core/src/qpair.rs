//! The fast int8 kernels: channels in pairs, for the CPUs' 16-bit dot-product instructions.
//!
//! A map is held as planes of channel pairs, `[pair][row][column][2]` as `i16`, rows along
//! elevation and columns along azimuth (the transpose of the reference kernels'
//! `[channel][azimuth][elevation]`, so a row of the 48 x 8 feature maps is 48 columns, six
//! vectors of [`V`] columns). Eight columns of one pair are 16 `i16`, one vector, and
//! [`wide::i16x16::dot`] against a weight pair repeated eight times gives eight outputs' sums
//! over both channels at once: one instruction with AVX2 (`vpmaddwd`, and with the add one
//! `vpdpwssd` where the CPU has AVX-VNNI or AVX-512 VNNI), two `pmaddwd` with SSE2 only, two
//! each of `smull`, `smull2` and `addp` on NEON, where the reference order costs a multiply,
//! two widenings and two adds per 16 products. A kernel computes one output row for a block of
//! output channels with every sum in a register across all input pairs and taps; the integer sums
//! are exact, so the order does not change the bits, and the tests hold every kernel here to the
//! reference kernels of [`crate::qnn`] bit for bit.
//!
//! Odd channel counts are padded with a channel of zeros (zero weights, zero inputs).
//!
//! The kernels are written once over [`PairOps`], the few vector operations they need:
//! [`Wide`] is the portable family (the `wide` crate: SSE2 on a baseline x86_64 build, NEON
//! on aarch64), `avx2::Avx2` the same instructions on 256 bits where the CPU has AVX2
//! (detected at run time). A family's entry point carries its `#[target_feature]`, and
//! every kernel here is `#[inline(always)]`, so the whole network is compiled for it.

use wide::{i16x16, i32x8};

#[cfg(p2m_fast_x86)]
pub mod avx2;

/// The vector operations of the pair kernels: `X` holds eight columns of one channel pair
/// (16 `i16`), `S` eight `i32` sums. A value of the type is the right to run them (a
/// zero-sized token).
pub trait PairOps: Copy {
    /// Eight columns of one channel pair.
    type X: Copy;
    /// Eight sums.
    type S: Copy;
    /// The vector of `a`.
    fn load(self, a: &[i16; 2 * V]) -> Self::X;
    /// Zeros.
    fn zero(self) -> Self::X;
    /// A weight pair repeated across a vector.
    fn splat_pair(self, w: [i16; 2]) -> Self::X;
    /// `v` in every sum.
    fn splat_sum(self, v: i32) -> Self::S;
    /// `acc` plus, per lane, the dot product of the lane's pair in `x` and in `w`
    /// (`vpmaddwd` and `vpaddd`; exact: two products of `i16` and their sum fit `i32`).
    fn dot_add(self, acc: Self::S, x: Self::X, w: Self::X) -> Self::S;
    /// The sums as `wide`'s vector (the same 256 bits).
    fn sums(self, s: Self::S) -> i32x8;
    /// Two channels' eight sums requantised (by `sx` and `sy`, clamped as `relu` says) and
    /// interleaved as one run of a channel pair, `[x0, y0, x1, y1, ...]`: exactly
    /// [`Scale::apply`] lane by lane.
    #[inline(always)]
    fn requant_pair(self, x: i32x8, y: i32x8, sx: Scale, sy: Scale, relu: bool) -> [i16; 2 * V] {
        let (mut qx, mut qy) = ([0i32; V], [0i32; V]);
        apply_lanes_narrow(&x.to_array(), sx, relu, &mut qx);
        apply_lanes_narrow(&y.to_array(), sy, relu, &mut qy);
        let mut words = [0i32; V];
        for l in 0..V {
            let (x, y) = (qx[l] & 0xffff, qy[l] & 0xffff);
            // One i32 holding the two i16 in memory order.
            words[l] = if cfg!(target_endian = "little") { x | (y << 16) } else { (x << 16) | y };
        }
        bytemuck::cast(words)
    }
}

/// The portable family: `wide`'s vectors, whatever the target's baseline compiles them to.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Wide;

impl PairOps for Wide {
    type X = i16x16;
    type S = i32x8;
    #[inline(always)]
    fn load(self, a: &[i16; 2 * V]) -> i16x16 {
        i16x16::new(*a)
    }
    #[inline(always)]
    fn zero(self) -> i16x16 {
        i16x16::splat(0)
    }
    #[inline(always)]
    fn splat_pair(self, w: [i16; 2]) -> i16x16 {
        bytemuck::cast(i32x8::splat(bytemuck::cast::<[i16; 2], i32>(w)))
    }
    #[inline(always)]
    fn splat_sum(self, v: i32) -> i32x8 {
        i32x8::splat(v)
    }
    #[inline(always)]
    fn dot_add(self, acc: i32x8, x: i16x16, w: i16x16) -> i32x8 {
        acc + x.dot(w)
    }
    #[inline(always)]
    fn sums(self, s: i32x8) -> i32x8 {
        s
    }
}

/// Columns per vector.
pub const V: usize = 8;

/// One plane of channel pairs: `R` rows by `C` columns.
pub type Plane<const R: usize, const C: usize> = [[[i16; 2]; C]; R];

/// One plane of channel pairs as int8 (the cached features), `R` rows by `C` columns.
pub type Plane8<const R: usize, const C: usize> = [[[i8; 2]; C]; R];

/// A tap of a convolution: which plane of a pair's group (the stride-2 layer's phases), and
/// the row and column offsets it reads at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tap {
    /// Plane within the pair's group of `G` planes.
    pub plane: usize,
    /// Row offset.
    pub row: usize,
    /// Column offset.
    pub col: usize,
}

/// The taps of a 3 x 3 convolution at stride 1 on a plane padded by one cell each side, in
/// the weights' `[k_az][k_el]` order: tap `3 ka + ke` reads row `+ke`, column `+ka`.
pub const TAPS_S1: [Tap; 9] = {
    let mut t = [Tap { plane: 0, row: 0, col: 0 }; 9];
    let mut i = 0;
    while i < 9 {
        t[i] = Tap { plane: 0, row: i % 3, col: i / 3 };
        i += 1;
    }
    t
};

/// The taps of a 3 x 3 convolution at stride 2 on the four phase planes of a padded input
/// ([`phase_index`]): tap `(ka, ke)` reads phase `(ka mod 2, ke mod 2)` at row `+ke / 2`,
/// column `+ka / 2`.
pub const TAPS_S2: [Tap; 9] = {
    let mut t = [Tap { plane: 0, row: 0, col: 0 }; 9];
    let mut i = 0;
    while i < 9 {
        let (ka, ke) = (i / 3, i % 3);
        t[i] = Tap { plane: phase_index(ka, ke), row: ke / 2, col: ka / 2 };
        i += 1;
    }
    t
};

/// The one tap of a 1 x 1 convolution.
pub const TAPS_1X1: [Tap; 1] = [Tap { plane: 0, row: 0, col: 0 }];

/// The phase plane of padded column `pa` and row `pe` of a stride-2 layer's input: the
/// input splits into four planes (even or odd column, even or odd row), each tap of the
/// convolution then reads one of them with stride one.
pub const fn phase_index(pa: usize, pe: usize) -> usize {
    (pa % 2) * 2 + pe % 2
}

/// Packs weights `[co][ci][k_az][k_el]` into pairs `[co][pair][tap]` (tap `3 ka + ke`), the
/// missing partner of an odd last channel zero.
pub fn pack3x3<const CI: usize, const CO: usize, const NP: usize>(
    w: &[[[[i8; 3]; 3]; CI]; CO],
    out: &mut [[[[i16; 2]; 9]; NP]; CO],
) {
    const { assert!(NP == CI.div_ceil(2)) };
    for (o, wc) in out.iter_mut().zip(w) {
        for (k, pair) in o.iter_mut().enumerate() {
            for (t, p) in pair.iter_mut().enumerate() {
                let get = |c: usize| wc.get(c).map_or(0, |k3| i16::from(k3[t / 3][t % 3]));
                *p = [get(2 * k), get(2 * k + 1)];
            }
        }
    }
}

/// Vector `v` of a row segment (columns `V v..V v + V`).
#[inline(always)]
fn load<O: PairOps, const W: usize>(o: O, seg: &[[i16; 2]; W], v: usize) -> O::X {
    // The segment's length is a constant: with `v` unrolled the check folds away.
    match seg.as_flattened().get(2 * V * v..).and_then(|r| r.first_chunk::<{ 2 * V }>()) {
        Some(a) => o.load(a),
        None => o.zero(),
    }
}

/// The segment of `W` columns of `row` from column `col`.
#[inline(always)]
pub fn segment<T, const W: usize>(row: Option<&[T]>, col: usize) -> Option<&[T; W]> {
    row?.get(col..)?.first_chunk::<W>()
}

/// A tile's sums as `wide`'s vectors (loops, not `array::map`, which is not inlined into a
/// family's `#[target_feature]` entry point and would take the tile through memory).
#[inline(always)]
fn sums<O: PairOps, const NV: usize, const CB: usize>(
    o: O,
    acc: &[[O::S; NV]; CB],
) -> [[i32x8; NV]; CB] {
    let mut out = [[i32x8::splat(0); NV]; CB];
    for (d, s) in out.iter_mut().zip(acc) {
        for (d, s) in d.iter_mut().zip(s) {
            *d = o.sums(*s);
        }
    }
    out
}

/// The sums of `NV` vectors of [`V`] output columns from column `col0` of one output row
/// (`W = NV V` columns), for the `CB` output channels of `w` (`[channel][pair][tap]`), each
/// started at its bias: over `NP` input pairs and the taps, tap `t` of pair `k` reading
/// plane `G k + taps[t].plane` of `x` at row `row + taps[t].row`, columns from
/// `col0 + taps[t].col`.
#[inline(always)]
// The sizes are the const parameters, the data the arguments: grouping them would only
// hide what the kernel reads.
#[allow(clippy::too_many_arguments)]
pub fn row_sums<
    O: PairOps,
    const R: usize,
    const C: usize,
    const NP: usize,
    const T: usize,
    const G: usize,
    const CB: usize,
    const NV: usize,
    const W: usize,
>(
    o: O,
    x: &[Plane<R, C>],
    taps: &[Tap; T],
    w: &[[[[i16; 2]; T]; NP]; CB],
    bias: &[i32; CB],
    row: usize,
    col0: usize,
) -> [[i32x8; NV]; CB] {
    const { assert!(W == NV * V) };
    let mut acc: [[O::S; NV]; CB] = core::array::from_fn(|c| [o.splat_sum(bias[c]); NV]);
    for k in 0..NP {
        for (t, tap) in taps.iter().enumerate() {
            let r = x.get(G * k + tap.plane).and_then(|p| p.get(row + tap.row));
            let Some(seg) = segment::<_, W>(r.map(|r| &r[..]), col0 + tap.col) else { continue };
            let xs: [O::X; NV] = core::array::from_fn(|v| load(o, seg, v));
            for c in 0..CB {
                let wv = o.splat_pair(w[c][k][t]);
                for v in 0..NV {
                    acc[c][v] = o.dot_add(acc[c][v], xs[v], wv);
                }
            }
        }
    }
    sums(o, &acc)
}

/// The correlation of `NV` vectors of one output row from column `col0` (`W = NV V`
/// columns) for channels `d0..d0 + CB`: channel `d` is the displacement
/// `(da, de) = (d / ne, d mod ne)` and its sum at column `a` is
/// `sum_k f0[k][row][a] . f1p[k][row + de][a + da]` over the `NP` pairs (`f1p` padded so
/// every displacement is a non-negative offset). Channels at or past `nd` are zero.
#[inline(always)]
// As `row_sums`.
#[allow(clippy::too_many_arguments)]
pub fn corr_row<
    O: PairOps,
    const R0: usize,
    const C0: usize,
    const R1: usize,
    const C1: usize,
    const NP: usize,
    const CB: usize,
    const NV: usize,
    const W: usize,
>(
    o: O,
    f0: &[Plane<R0, C0>; NP],
    f1p: &[Plane<R1, C1>; NP],
    ne: usize,
    nd: usize,
    d0: usize,
    row: usize,
    col0: usize,
) -> [[i32x8; NV]; CB] {
    const { assert!(W == NV * V) };
    let ne = ne.max(1);
    let mut acc = [[o.splat_sum(0); NV]; CB];
    for k in 0..NP {
        let Some(s0) = segment::<_, W>(f0[k].get(row).map(|r| &r[..]), col0) else { continue };
        let xs: [O::X; NV] = core::array::from_fn(|v| load(o, s0, v));
        for (c, a) in acc.iter_mut().enumerate() {
            let d = d0 + c;
            let r1 = f1p[k].get(row + d % ne).map(|r| &r[..]);
            let (true, Some(s1)) = (d < nd, segment::<_, W>(r1, col0 + d / ne)) else { continue };
            for v in 0..NV {
                a[v] = o.dot_add(a[v], xs[v], load(o, s1, v));
            }
        }
    }
    sums(o, &acc)
}

/// A requantisation as the fast kernels apply it: TFLite's, rewritten for vector lanes
/// (one 64-bit product, a select, an add and a shift) and exactly equal to
/// `to_i8(requantize(acc, m0, shift), relu)` for every `acc` and valid `(m0, shift)`
/// (tested). With `p = acc m0` and `s = shift`:
///
/// * `x = srdhm(acc, m0)` with `m0 > 0` is `floor((p + 2^30) / 2^31)` for either sign
///   (gemmlowp's nudge `1 - 2^30` and truncating division on a negative product are the
///   ceiling of `(p + 1 - 2^30) / 2^31`, the same floor);
/// * `rdbpot(x, s)` is `floor((x + h) / 2^s)` with `h = 2^(s-1) - [x < 0]` for `s >= 1`
///   and `h = 0` for `s = 0` (with `x = q 2^s + r`, both add one to `q` exactly when
///   `r >= 2^(s-1) + [x < 0]`);
/// * `floor((floor(y) + h) / 2^s) = floor((y + h) / 2^s)` for integer `h`, so the result is
///   `(p + 2^30 + h 2^31) >> (31 + s)`, and `x < 0` exactly when `p < -2^30`. Every
///   intermediate stays below 2^63 in magnitude.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Scale {
    /// Kept as `i32`: the compiler then multiplies two sign-extended words (`vpmuldq`), not
    /// two 64-bit lanes (`vpmullq`, several times slower).
    m0: i32,
    /// `2^30 + h 2^31` for `x >= 0`.
    c_pos: i64,
    /// `2^30 + h 2^31` for `x < 0`.
    c_neg: i64,
    /// `31 + shift`.
    shift: u32,
    /// `2^shift - 1`: the bits `rdbpot` drops.
    mask: i32,
    /// `mask / 2`: the largest dropped part rounded down, for a non-negative value.
    half_mask: i32,
}

impl Scale {
    /// The requantisation by `m0 2^-31 2^-shift` (a multiplier
    /// [`crate::qnn::valid_multiplier`] accepts; others are clamped into its range).
    pub const fn new(m0: i32, shift: u8) -> Scale {
        let m0 = if m0 < crate::qnn::M0_MIN { crate::qnn::M0_MIN } else { m0 };
        let shift = if shift > 31 { 31 } else { shift as u32 };
        let half = (1i64 << shift) >> 1;
        let neg = if shift > 0 { 1 } else { 0 };
        Scale {
            m0,
            c_pos: (1 << 30) + (half << 31),
            c_neg: (1 << 30) + ((half - neg) << 31),
            shift: 31 + shift,
            mask: ((1i64 << shift) - 1) as i32,
            half_mask: (((1i64 << shift) - 1) >> 1) as i32,
        }
    }

    /// `acc` requantised and clamped to int8 (to `0..=127` with `relu`).
    #[inline(always)]
    pub fn apply(&self, acc: i32, relu: bool) -> i32 {
        let p = i64::from(acc) * i64::from(self.m0);
        let c = if p < -(1 << 30) { self.c_neg } else { self.c_pos };
        // The rounded quotient fits i32 (|result| <= |srdhm| < 2^31): the narrowing is exact.
        (((p + c) >> self.shift) as i32).clamp(if relu { 0 } else { -128 }, 127)
    }
}

/// `acc` requantised by `s`, lane by lane (one loop over contiguous lanes: it vectorises).
#[inline(always)]
pub fn apply_lanes(acc: &[i32], s: Scale, relu: bool, out: &mut [i32]) {
    for (o, a) in out.iter_mut().zip(acc) {
        *o = s.apply(*a, relu);
    }
}

impl Scale {
    /// The same value as [`Scale::apply`], with the 64-bit product its only 64-bit step:
    /// `srdhm` is bits 31..62 of `acc m0 + 2^30` (it fits `i32`, so a logical shift's low
    /// word is the arithmetic shift's), then TFLite's `rdbpot` on 32-bit lanes (`x >> s`
    /// plus one where the dropped bits exceed half, less one for a negative `x`). AVX2 has
    /// no 64-bit arithmetic shift, which `apply` needs: its pair kernels requantise with
    /// this (about 43 of 149 us of the cached tick with `apply`, measured on Zen 3).
    #[inline(always)]
    pub fn apply_narrow(&self, acc: i32, relu: bool) -> i32 {
        let p = i64::from(acc) * i64::from(self.m0);
        // |p| < 2^62: the sum cannot overflow.
        let x = (((p + (1 << 30)) as u64) >> 31) as u32 as i32;
        let dropped = x & self.mask;
        // `x >> 31` is -1 for a negative x: its halves round away from zero too.
        let threshold = self.half_mask - (x >> 31);
        ((x >> (self.shift - 31)) + i32::from(dropped > threshold))
            .clamp(if relu { 0 } else { -128 }, 127)
    }
}

/// [`apply_lanes`] with [`Scale::apply_narrow`].
#[inline(always)]
pub fn apply_lanes_narrow(acc: &[i32], s: Scale, relu: bool, out: &mut [i32]) {
    for (o, a) in out.iter_mut().zip(acc) {
        *o = s.apply_narrow(*a, relu);
    }
}

/// Requantises the `CB` channels of a row block (`CB` even) and hands each pair's runs to
/// `put(pair of the block, vector, run)`: run `v` holds both channels' eight columns
/// interleaved, `[x0, y0, x1, y1, ...]`.
#[inline(always)]
pub fn requant_block<O: PairOps, const CB: usize, const NV: usize>(
    o: O,
    acc: &[[i32x8; NV]; CB],
    scales: &[Scale; CB],
    relu: bool,
    mut put: impl FnMut(usize, usize, [i16; 2 * V]),
) {
    const { assert!(CB.is_multiple_of(2)) };
    for j in 0..CB / 2 {
        for v in 0..NV {
            let run = o.requant_pair(
                acc[2 * j][v],
                acc[2 * j + 1][v],
                scales[2 * j],
                scales[2 * j + 1],
                relu,
            );
            put(j, v, run);
        }
    }
}

/// Writes a run of `2 V` values (eight columns of one pair) at column `col` of `row`.
#[inline(always)]
pub fn put_run<T: Copy>(row: &mut [[T; 2]], col: usize, run: &[T; 2 * V]) {
    if let Some(dst) = row.get_mut(col..).and_then(|r| r.as_flattened_mut().first_chunk_mut()) {
        *dst = *run;
    }
}

/// Fills the circular padding of a plane padded by one column each side: column 0 is the
/// last interior column, column `C - 1` the first.
pub fn wrap_columns<T: Copy, const R: usize, const C: usize>(p: &mut [[T; C]; R]) {
    const { assert!(C >= 3) };
    for row in p.iter_mut() {
        row[0] = row[C - 2];
        row[C - 1] = row[1];
    }
}

/// The first `N` of a block's values (the block starting at `at`), zeros past the end.
#[inline(always)]
pub fn block<T: Copy + Default, const N: usize>(v: &[T], at: usize) -> [T; N] {
    core::array::from_fn(|i| v.get(at + i).copied().unwrap_or_default())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qnn::{conv3x3, conv3x3_raw, correlate, requantize, to_i8, Requant, M0_MIN};
    use std::boxed::Box;
    use std::vec;
    use std::vec::Vec;

    /// Runs the generic check `$f` with every family this CPU has: [`Wide`] always, `Avx2`
    /// where detected (the detector itself is held to std's in `avx2`'s tests).
    macro_rules! every_family {
        ($f:ident) => {{
            $f(Wide);
            #[cfg(p2m_fast_x86)]
            match avx2::Avx2::detect() {
                Some(a) => $f(a),
                None => std::eprintln!("qpair: no AVX2 on this CPU; its kernels are not run here"),
            }
        }};
    }

    fn fill(v: &mut [i8], seed: u32) {
        let mut x = seed.wrapping_mul(2_654_435_761) | 1;
        for b in v.iter_mut() {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            *b = (x >> 24) as i8;
        }
    }

    /// `x` (`[channel][azimuth][elevation]`) as pair planes, `pad` cells each side (columns
    /// circular, rows zero).
    fn pairs_of<
        T: Copy + Into<i16>,
        const C: usize,
        const W: usize,
        const H: usize,
        const R: usize,
        const CL: usize,
    >(
        x: &[[[T; H]; W]; C],
        pad: usize,
    ) -> Vec<Plane<R, CL>> {
        let mut out = vec![[[[0i16; 2]; CL]; R]; C.div_ceil(2)];
        for c in 0..C {
            for pc in 0..CL {
                let a = (pc + W - pad) % W;
                for e in 0..H {
                    out[c / 2][e + pad][pc][c % 2] = x[c][a][e].into();
                }
            }
        }
        out
    }

    /// The lanes of a row block as `[channel][azimuth]` values.
    fn lanes<const CB: usize, const NV: usize>(acc: &[[i32x8; NV]; CB]) -> Vec<Vec<i32>> {
        acc.iter().map(|c| c.iter().flat_map(|v| v.to_array()).collect()).collect()
    }

    /// Every tile of `row_sums` (`CB` channels x `W` columns) over 12 input channels against
    /// the reference accumulators `want` of 12 output channels.
    fn check_tiles<O: PairOps, const CB: usize, const NV: usize, const W: usize>(
        o: O,
        planes: &[Plane<10, 50>],
        packed: &[[[[i16; 2]; 9]; 6]; 12],
        bias: &[i32; 12],
        want: &[[[i32; 8]; 48]; 12],
    ) {
        for e in 0..8 {
            for c0 in (0..48).step_by(W) {
                for co in (0..12).step_by(CB) {
                    let (wb, b) =
                        (packed[co..].first_chunk().unwrap(), bias[co..].first_chunk().unwrap());
                    let got = lanes(&row_sums::<O, 10, 50, 6, 9, 1, CB, NV, W>(
                        o, planes, &TAPS_S1, wb, b, e, c0,
                    ));
                    for c in 0..CB {
                        for i in 0..W {
                            let (o, a) = (co + c, c0 + i);
                            assert_eq!(got[c][i], want[o][a][e], "{CB} x {W}: co {o} a {a} e {e}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn stride_one_sums_are_the_reference_accumulators() {
        every_family!(stride_one_sums_are_the_reference_accumulators_with);
    }

    fn stride_one_sums_are_the_reference_accumulators_with<O: PairOps>(o: O) {
        // 48 x 8 as the network's maps, 12 channels (6 pairs), in every tile shape the network
        // uses and a few more; then 5 channels (an odd one padded with zeros). Random inputs
        // and weights with the extremes.
        for seed in 1..4u32 {
            let mut x = Box::new([[[0i8; 8]; 48]; 12]);
            fill(x.as_flattened_mut().as_flattened_mut(), seed);
            x[0][0][0] = -128;
            x[11][47][7] = -128;
            x[3][20][4] = 127;
            let mut w = Box::new([[[[0i8; 3]; 3]; 12]; 12]);
            fill(w.as_flattened_mut().as_flattened_mut().as_flattened_mut(), seed * 7);
            w[0][0][0][0] = -128;
            w[3][11][2][2] = -128;
            let bias: [i32; 12] = core::array::from_fn(|c| (c as i32 - 6) * 50_001);
            let mut want = Box::new([[[0i32; 8]; 48]; 12]);
            conv3x3_raw::<12, 48, 8, 12>(&x, &w, &bias, &mut want);
            let planes = pairs_of::<i8, 12, 48, 8, 10, 50>(&x, 1);
            let mut packed = Box::new([[[[0i16; 2]; 9]; 6]; 12]);
            pack3x3(&w, &mut packed);
            check_tiles::<O, 4, 6, 48>(o, &planes, &packed, &bias, &want);
            check_tiles::<O, 6, 3, 24>(o, &planes, &packed, &bias, &want);
            check_tiles::<O, 2, 6, 48>(o, &planes, &packed, &bias, &want);
            check_tiles::<O, 12, 2, 16>(o, &planes, &packed, &bias, &want);
            check_tiles::<O, 4, 1, 8>(o, &planes, &packed, &bias, &want);
            // Five channels: the third pair's partner is zero in both inputs and weights.
            let x5: Box<[[[i8; 8]; 48]; 5]> = Box::new(core::array::from_fn(|c| x[c]));
            let w5: [[[[i8; 3]; 3]; 5]; 2] =
                core::array::from_fn(|o| core::array::from_fn(|c| w[o][c]));
            let mut want = Box::new([[[0i32; 8]; 48]; 2]);
            conv3x3_raw::<5, 48, 8, 2>(&x5, &w5, &[1, -1], &mut want);
            let planes = pairs_of::<i8, 5, 48, 8, 10, 50>(&x5, 1);
            let mut packed = [[[[0i16; 2]; 9]; 3]; 2];
            pack3x3(&w5, &mut packed);
            for e in 0..8 {
                let got = lanes(&row_sums::<O, 10, 50, 3, 9, 1, 2, 6, 48>(
                    o,
                    &planes,
                    &TAPS_S1,
                    &packed,
                    &[1, -1],
                    e,
                    0,
                ));
                for co in 0..2 {
                    for a in 0..48 {
                        assert_eq!(got[co][a], want[co][a][e], "five channels, seed {seed}");
                    }
                }
            }
        }
    }

    #[test]
    fn stride_two_phases_give_the_reference_layer() {
        every_family!(stride_two_phases_give_the_reference_layer_with);
    }

    fn stride_two_phases_give_the_reference_layer_with<O: PairOps>(o: O) {
        // The first layer's sizes: 3 u8 frames of 96 x 16 -> 48 x 8, requantised with ReLU.
        for seed in 1..4u32 {
            let mut x = Box::new([[[0i8; 16]; 96]; 3]);
            fill(x.as_flattened_mut().as_flattened_mut(), seed * 3);
            let mut xu = Box::new(x.map(|c| c.map(|r| r.map(|v| v as u8))));
            xu[0][95][15] = 255;
            xu[2][0][0] = 255;
            let mut w = Box::new([[[[0i8; 3]; 3]; 3]; 4]);
            fill(w.as_flattened_mut().as_flattened_mut().as_flattened_mut(), seed * 11);
            w[1][2][0][1] = -128;
            let rq = Requant {
                bias: [-9, 400, 0, 3],
                m0: [M0_MIN + 17, i32::MAX, 1_500_000_000, M0_MIN],
                // Sums of 27 products reach about 5e4: these keep most outputs inside int8.
                shift: [9, 10, 8, 11],
            };
            let mut want = Box::new([[[0i8; 8]; 48]; 4]);
            conv3x3::<u8, 3, 96, 16, 4, 48, 8, 2>(&xu, &w, &rq, true, &mut want);
            let mut phases = vec![[[[0i16; 2]; 49]; 9]; 8];
            for c in 0..3 {
                for pa in 0..98 {
                    for e in 0..16 {
                        let pe = e + 1;
                        phases[4 * (c / 2) + phase_index(pa, pe)][pe / 2][pa / 2][c % 2] =
                            i16::from(xu[c][(pa + 95) % 96][e]);
                    }
                }
            }
            let mut packed = [[[[0i16; 2]; 9]; 2]; 4];
            pack3x3(&w, &mut packed);
            for e in 0..8 {
                let acc = row_sums::<O, 9, 49, 2, 9, 4, 4, 6, 48>(
                    o, &phases, &TAPS_S2, &packed, &rq.bias, e, 0,
                );
                let scales: [Scale; 4] =
                    core::array::from_fn(|c| Scale::new(rq.m0[c], rq.shift[c]));
                requant_block(o, &acc, &scales, true, |j, v, run| {
                    for l in 0..V {
                        for s in 0..2 {
                            let (co, a) = (2 * j + s, V * v + l);
                            assert_eq!(
                                run[2 * l + s],
                                i16::from(want[co][a][e]),
                                "seed {seed} co {co} a {a} e {e}"
                            );
                        }
                    }
                });
            }
        }
    }

    #[test]
    fn one_by_one_sums_are_the_reference_accumulators() {
        every_family!(one_by_one_sums_are_the_reference_accumulators_with);
    }

    fn one_by_one_sums_are_the_reference_accumulators_with<O: PairOps>(o: O) {
        // d1's fan-in: 111 input channels (56 pairs, the last one's partner zero) at 48 x 8.
        let mut x = Box::new([[[0i8; 8]; 48]; 111]);
        fill(x.as_flattened_mut().as_flattened_mut(), 5);
        x[110][47][7] = -128;
        let mut w = Box::new([[[[0i8; 3]; 3]; 111]; 4]);
        fill(w.as_flattened_mut().as_flattened_mut().as_flattened_mut(), 9);
        // As a 3 x 3 convolution whose only nonzero tap is the centre.
        for o in w.iter_mut() {
            for c in o.iter_mut() {
                let centre = c[1][1];
                *c = [[0; 3]; 3];
                c[1][1] = centre;
            }
        }
        let mut want = Box::new([[[0i32; 8]; 48]; 4]);
        conv3x3_raw::<111, 48, 8, 4>(&x, &w, &[0, 1, 2, 3], &mut want);
        let planes = pairs_of::<i8, 111, 48, 8, 8, 48>(&x, 0);
        let packed: [[[[i16; 2]; 1]; 56]; 4] = core::array::from_fn(|o| {
            core::array::from_fn(|k| {
                let get = |c: usize| w[o].get(c).map_or(0, |k3| i16::from(k3[1][1]));
                [[get(2 * k), get(2 * k + 1)]]
            })
        });
        for e in 0..8 {
            let got = lanes(&row_sums::<O, 8, 48, 56, 1, 1, 4, 6, 48>(
                o,
                &planes,
                &TAPS_1X1,
                &packed,
                &[0, 1, 2, 3],
                e,
                0,
            ));
            for co in 0..4 {
                for a in 0..48 {
                    assert_eq!(got[co][a], want[co][a][e], "co {co} a {a} e {e}");
                }
            }
        }
    }

    /// Every tile of `corr_row` (`CB` displacements x `W` columns) against the reference
    /// correlation `want`; returns how many outputs are neither zero nor clamped.
    fn check_corr<O: PairOps, const CB: usize, const NV: usize, const W: usize>(
        o: O,
        p0: &[Plane<8, 48>; 6],
        p1: &[Plane<10, 80>; 6],
        s: Scale,
        want: &[[[i8; 8]; 48]; 99],
    ) -> usize {
        let mut informative = 0;
        for e in 0..8 {
            for c0 in (0..48).step_by(W) {
                for d0 in (0..100).step_by(CB) {
                    let acc =
                        corr_row::<O, 8, 48, 10, 80, 6, CB, NV, W>(o, p0, p1, 3, 99, d0, e, c0);
                    requant_block(o, &acc, &[s; CB], false, |j, v, run| {
                        for l in 0..V {
                            for k in 0..2 {
                                let (d, a) = (d0 + 2 * j + k, c0 + V * v + l);
                                let w = want.get(d).map_or(0, |m| i16::from(m[a][e]));
                                assert_eq!(run[2 * l + k], w, "{CB} x {W}: d {d} a {a} e {e}");
                                informative += usize::from(w != 0 && w != 127 && w != -128);
                            }
                        }
                    });
                }
            }
        }
        informative
    }

    #[test]
    fn correlation_rows_give_the_reference_correlation() {
        every_family!(correlation_rows_give_the_reference_correlation_with);
    }

    fn correlation_rows_give_the_reference_correlation_with<O: PairOps>(o: O) {
        // The network's correlation: 12 channels, azimuth -16..=16 (circular) x elevation
        // -1..=1 at 48 x 8, 99 channels, requantised; the network's tile and others.
        for seed in 1..3u32 {
            let (mut f0, mut f1) = (Box::new([[[0i8; 8]; 48]; 12]), Box::new([[[0i8; 8]; 48]; 12]));
            fill(f0.as_flattened_mut().as_flattened_mut(), seed * 13);
            fill(f1.as_flattened_mut().as_flattened_mut(), seed * 17);
            f0[0][0][0] = -128;
            f1[0][47][1] = -128;
            // Sums of 12 products of random int8 reach about 2e4: most outputs stay inside.
            let (m0, shift) = (M0_MIN + 99, 8);
            let mut want = Box::new([[[0i8; 8]; 48]; 99]);
            correlate::<12, 48, 8, 16, 1, 99>(&f0, &f1, m0, shift, &mut want);
            let p0: Vec<Plane<8, 48>> = pairs_of::<i8, 12, 48, 8, 8, 48>(&f0, 0);
            let mut p1 = vec![[[[0i16; 2]; 80]; 10]; 6];
            for c in 0..12 {
                for pa in 0..80 {
                    for e in 0..8 {
                        p1[c / 2][e + 1][pa][c % 2] = i16::from(f1[c][(pa + 32) % 48][e]);
                    }
                }
            }
            let (p0, p1): (&[Plane<8, 48>; 6], &[Plane<10, 80>; 6]) =
                (p0.first_chunk().unwrap(), p1.first_chunk().unwrap());
            let s = Scale::new(m0, shift);
            let n = check_corr::<O, 2, 6, 48>(o, p0, p1, s, &want);
            assert!(n > 25_000, "most of the 38 016 outputs are informative: {n}");
            check_corr::<O, 4, 3, 24>(o, p0, p1, s, &want);
            check_corr::<O, 10, 2, 16>(o, p0, p1, s, &want);
        }
    }

    #[test]
    fn the_lane_requantisation_is_tflites() {
        // Every shift, the extreme and some ordinary mantissas, accumulators at the extremes,
        // around every rounding boundary of small shifts, and random.
        let mut accs = vec![0, 1, -1, 2, -2, i32::MAX, i32::MIN, i32::MIN + 1, 1 << 30, -(1 << 30)];
        for k in 0..24 {
            for d in -3..=3 {
                accs.push((1i32 << k).saturating_add(d));
                accs.push((-(1i32 << k)).saturating_add(d));
                accs.push((3i32 << k).saturating_add(d));
            }
        }
        let mut x = 0x1234_5678u32;
        for _ in 0..2000 {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            accs.push(x as i32 >> (x % 12));
        }
        let mut m0s = vec![M0_MIN, M0_MIN + 1, 1_518_500_250, i32::MAX - 1, i32::MAX];
        for _ in 0..20 {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            m0s.push(M0_MIN + (x >> 2) as i32);
        }
        for m0 in &m0s {
            for shift in 0..=31u8 {
                let s = Scale::new(*m0, shift);
                for &acc in &accs {
                    for relu in [false, true] {
                        let want = i32::from(to_i8(requantize(acc, *m0, shift), relu));
                        assert_eq!(s.apply(acc, relu), want, "acc {acc} m0 {m0} shift {shift}");
                        let narrow = s.apply_narrow(acc, relu);
                        assert_eq!(narrow, want, "narrow: acc {acc} m0 {m0} shift {shift}");
                    }
                }
            }
        }
        requant_pairs_are_tflites(&accs, &m0s, Wide);
        #[cfg(p2m_fast_x86)]
        if let Some(a) = avx2::Avx2::detect() {
            requant_pairs_are_tflites(&accs, &m0s, a);
        }
    }

    /// Every family's `requant_pair` against TFLite's scalar requantisation: eight
    /// accumulators at a time, the second channel by another multiplier and shift.
    fn requant_pairs_are_tflites<O: PairOps>(accs: &[i32], m0s: &[i32], o: O) {
        for (i, &m0) in m0s.iter().enumerate() {
            let m1 = m0s[(i + 1) % m0s.len()];
            for shift in 0..=31u8 {
                let (sx, sy) = (Scale::new(m0, shift), Scale::new(m1, 31 - shift));
                for chunk in accs.chunks_exact(V) {
                    let x: [i32; V] = chunk.try_into().unwrap();
                    let y: [i32; V] = core::array::from_fn(|l| x[V - 1 - l].wrapping_neg());
                    for relu in [false, true] {
                        let run = o.requant_pair(i32x8::new(x), i32x8::new(y), sx, sy, relu);
                        for l in 0..V {
                            let want = [
                                to_i8(requantize(x[l], m0, shift), relu),
                                to_i8(requantize(y[l], m1, 31 - shift), relu),
                            ];
                            assert_eq!([run[2 * l], run[2 * l + 1]], want.map(i16::from));
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn block_requantisation_is_the_scalar_one_interleaved() {
        let a = [
            i32x8::new([0, 1, -1, i32::MAX, i32::MIN, 123_456, -98_765, 1 << 20]),
            i32x8::new([3, -3, 1 << 25, -(1 << 25), 1000, -1000, 5, 6]),
        ];
        let b = [
            i32x8::new([7, -7, 1 << 29, -(1 << 29), 64, -64, 65, -65]),
            i32x8::new([i32::MIN, i32::MAX, 0, 1, 2, 3, 4, 5]),
        ];
        for (m0, shift) in [([M0_MIN, i32::MAX], [0, 31]), ([1_500_000_000, M0_MIN + 1], [7, 3])] {
            let scales = [Scale::new(m0[0], shift[0]), Scale::new(m0[1], shift[1])];
            for relu in [false, true] {
                let mut runs = 0;
                requant_block(Wide, &[a, b], &scales, relu, |j, v, run| {
                    assert_eq!(j, 0);
                    for l in 0..V {
                        let x = to_i8(requantize(a[v].to_array()[l], m0[0], shift[0]), relu);
                        let y = to_i8(requantize(b[v].to_array()[l], m0[1], shift[1]), relu);
                        assert_eq!([run[2 * l], run[2 * l + 1]], [i16::from(x), i16::from(y)]);
                    }
                    runs += 1;
                });
                assert_eq!(runs, 2);
            }
        }
    }
}
