//! Integer kernels of the int8 networks.
//!
//! Scheme (TFLite's int8 specification, symmetric): weights are int8 per output channel with
//! zero point 0, activations int8 with zero point 0 (ReLU outputs 0..=127), the first layer
//! reads the grey frames as they are (u8 0..=255), accumulators are int32 with an int32
//! bias. An accumulator is brought back to int8 by a per-channel real multiplier
//! `M = m0 * 2^-31 * 2^-shift` with `m0` in `[2^30, 2^31)` and `shift` in `0..=31`
//! (so `M < 1`), computed exactly as TFLite's `MultiplyByQuantizedMultiplier` for a right
//! shift: [`srdhm`] (saturating rounding doubling high multiply, which rounds halves up,
//! towards +infinity) then [`rdbpot`] (rounding divide by a power of two, which rounds halves
//! away from zero), then a clamp. Every step is integer arithmetic, so every target computes the same bits.
//!
//! Layouts are the core's: `[channel][azimuth][elevation]`; 3 x 3 convolutions pad the
//! azimuth circularly (the image is a 360-degree panorama) and the elevation with zeros.
//! These are the reference kernels; a faster kernel must match them bit for bit.

/// Smallest accepted `m0` (the multiplier's mantissa is normalised).
pub const M0_MIN: i32 = 1 << 30;
/// Largest accepted right shift.
pub const SHIFT_MAX: i32 = 31;

/// Whether `(m0, shift)` is a multiplier the kernels accept.
pub const fn valid_multiplier(m0: i32, shift: i32) -> bool {
    m0 >= M0_MIN && shift >= 0 && shift <= SHIFT_MAX
}

/// TFLite's (gemmlowp's) `SaturatingRoundingDoublingHighMul`: `floor(a * b / 2^31 + 1/2)`
/// (halves rounded up), saturating the one overflowing case.
#[inline(always)]
pub fn srdhm(a: i32, b: i32) -> i32 {
    if a == i32::MIN && b == i32::MIN {
        return i32::MAX;
    }
    let ab = i64::from(a) * i64::from(b);
    let nudge: i64 = if ab >= 0 { 1 << 30 } else { 1 - (1 << 30) };
    // Division truncates towards zero, as gemmlowp's.
    ((ab + nudge) / (1i64 << 31)) as i32
}

/// TFLite's `RoundingDivideByPOT`: `x / 2^exp`, halves away from zero; `exp` in 0..=31.
#[inline(always)]
pub fn rdbpot(x: i32, exp: u32) -> i32 {
    let exp = exp.min(31);
    let mask = ((1i64 << exp) - 1) as i32;
    let remainder = x & mask;
    let threshold = (mask >> 1) + i32::from(x < 0);
    (x >> exp) + i32::from(remainder > threshold)
}

/// `acc * m0 * 2^-31 * 2^-shift`, TFLite-rounded.
#[inline(always)]
pub fn requantize(acc: i32, m0: i32, shift: u8) -> i32 {
    rdbpot(srdhm(acc, m0), u32::from(shift))
}

/// A requantised value clamped to int8, to `0..=127` with `relu`.
#[inline(always)]
pub fn to_i8(v: i32, relu: bool) -> i8 {
    v.clamp(if relu { 0 } else { -128 }, 127) as i8
}

/// One requantisation per output channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Requant<const CO: usize> {
    /// Bias, added to the accumulator.
    pub bias: [i32; CO],
    /// Multiplier mantissas.
    pub m0: [i32; CO],
    /// Right shifts.
    pub shift: [u8; CO],
}

impl<const CO: usize> Requant<CO> {
    /// All zero (an unloaded layer; its outputs are 0).
    pub const ZERO: Self = Requant { bias: [0; CO], m0: [0; CO], shift: [0; CO] };
}

/// The accumulator of a 3 x 3 convolution at output `(a, e)`, stride `S`, for output
/// channel `co`: input taps `(S a + ka - 1) mod IW` and `S e + ke - 1` (zero outside).
#[inline(always)]
fn conv3x3_acc<
    T: Copy + Into<i32>,
    const CI: usize,
    const IW: usize,
    const IH: usize,
    const S: usize,
>(
    input: &[[[T; IH]; IW]; CI],
    w: &[[[i8; 3]; 3]; CI],
    a: usize,
    e: usize,
) -> i32 {
    let mut acc = 0i32;
    for ka in 0..3 {
        let ia = (S * a + IW + ka - 1) % IW;
        for ke in 0..3 {
            let ie = S * e + ke;
            if ie == 0 || ie > IH {
                continue;
            }
            let ie = ie - 1;
            for ci in 0..CI {
                acc += input[ci][ia][ie].into() * i32::from(w[ci][ka][ke]);
            }
        }
    }
    acc
}

/// 3 x 3 convolution, stride `S`, requantised to int8 (`relu`: clamped at 0).
pub fn conv3x3<
    T: Copy + Into<i32>,
    const CI: usize,
    const IW: usize,
    const IH: usize,
    const CO: usize,
    const OW: usize,
    const OH: usize,
    const S: usize,
>(
    input: &[[[T; IH]; IW]; CI],
    w: &[[[[i8; 3]; 3]; CI]; CO],
    rq: &Requant<CO>,
    relu: bool,
    out: &mut [[[i8; OH]; OW]; CO],
) {
    for co in 0..CO {
        for a in 0..OW {
            for e in 0..OH {
                let acc = conv3x3_acc::<T, CI, IW, IH, S>(input, &w[co], a, e) + rq.bias[co];
                out[co][a][e] = to_i8(requantize(acc, rq.m0[co], rq.shift[co]), relu);
            }
        }
    }
}

/// 3 x 3 convolution, stride 1, returning the int32 accumulators plus bias (a network's
/// last layer).
pub fn conv3x3_raw<const CI: usize, const W: usize, const H: usize, const CO: usize>(
    input: &[[[i8; H]; W]; CI],
    w: &[[[[i8; 3]; 3]; CI]; CO],
    bias: &[i32; CO],
    out: &mut [[[i32; H]; W]; CO],
) {
    for co in 0..CO {
        for a in 0..W {
            for e in 0..H {
                out[co][a][e] = conv3x3_acc::<i8, CI, W, H, 1>(input, &w[co], a, e) + bias[co];
            }
        }
    }
}

/// 1 x 1 convolution over two inputs taken as one concatenation (`x` channels first, then
/// `y`), requantised to int8.
pub fn conv1x1_cat<
    const CX: usize,
    const CY: usize,
    const W: usize,
    const H: usize,
    const CO: usize,
>(
    x: &[[[i8; H]; W]; CX],
    y: &[[[i8; H]; W]; CY],
    wx: &[[i8; CX]; CO],
    wy: &[[i8; CY]; CO],
    rq: &Requant<CO>,
    relu: bool,
    out: &mut [[[i8; H]; W]; CO],
) {
    for co in 0..CO {
        for a in 0..W {
            for e in 0..H {
                let mut acc = rq.bias[co];
                for c in 0..CX {
                    acc += i32::from(x[c][a][e]) * i32::from(wx[co][c]);
                }
                for c in 0..CY {
                    acc += i32::from(y[c][a][e]) * i32::from(wy[co][c]);
                }
                out[co][a][e] = to_i8(requantize(acc, rq.m0[co], rq.shift[co]), relu);
            }
        }
    }
}

/// Correlation of two feature maps over displacements `da` in `-RA..=RA` (azimuth,
/// circular) and `de` in `-RE..=RE` (elevation, zero outside): output channel
/// `(da + RA) * (2 RE + 1) + (de + RE)` holds `sum_c f0[c][a][e] f1[c][a + da][e + de]`,
/// requantised to int8 with one multiplier. `K` must be `(2 RA + 1)(2 RE + 1)`.
pub fn correlate<
    const C: usize,
    const W: usize,
    const H: usize,
    const RA: usize,
    const RE: usize,
    const K: usize,
>(
    f0: &[[[i8; H]; W]; C],
    f1: &[[[i8; H]; W]; C],
    m0: i32,
    shift: u8,
    out: &mut [[[i8; H]; W]; K],
) {
    let ne = 2 * RE + 1;
    for da in 0..2 * RA + 1 {
        for de in 0..ne {
            let k = da * ne + de;
            for a in 0..W {
                let a1 = (a + W + da - RA) % W;
                for e in 0..H {
                    let e1 = e + de;
                    let acc = if e1 < RE || e1 >= H + RE {
                        0
                    } else {
                        let e1 = e1 - RE;
                        let mut acc = 0i32;
                        for c in 0..C {
                            acc += i32::from(f0[c][a][e]) * i32::from(f1[c][a1][e1]);
                        }
                        acc
                    };
                    out[k][a][e] = to_i8(requantize(acc, m0, shift), false);
                }
            }
        }
    }
}

/// Copies `x` into `out` with one cell of padding on each side: azimuth circular,
/// elevation zero (`PW = W + 2`, `PH = H + 2`).
pub fn pad1<
    T: Copy + Default,
    const C: usize,
    const W: usize,
    const H: usize,
    const PW: usize,
    const PH: usize,
>(
    x: &[[[T; H]; W]; C],
    out: &mut [[[T; PH]; PW]; C],
) {
    const { assert!(PW == W + 2 && PH == H + 2) };
    for c in 0..C {
        for pa in 0..PW {
            let a = (pa + W - 1) % W;
            out[c][pa][0] = T::default();
            out[c][pa][PH - 1] = T::default();
            out[c][pa][1..=H].copy_from_slice(&x[c][a]);
        }
    }
}

/// The accumulators of a 3 x 3 convolution (stride `S`) of the padded input
/// ([`pad1`]) for one output channel, bias included: the same sums as the reference kernel,
/// organised so the innermost loop runs along elevation over contiguous memory with one
/// weight (it vectorises).
#[inline(always)]
fn conv3x3_channel<
    T: Copy + Into<i16>,
    const CI: usize,
    const PW: usize,
    const PH: usize,
    const OW: usize,
    const OH: usize,
    const S: usize,
>(
    padded: &[[[T; PH]; PW]; CI],
    w: &[[[i8; 3]; 3]; CI],
    bias: i32,
    acc: &mut [[i32; OH]; OW],
    flat: &mut [i32; FLAT_MAX],
) {
    // Resolved at compile time per instance.
    if S == 1 && PW == OW + 2 && PH == OH + 2 && OW * PH + OH >= TILE + PH && PW * PH <= FLAT_MAX {
        conv3x3_channel_s1::<T, CI, PW, PH, OW, OH>(padded, w, bias, acc, flat);
        return;
    }
    for row in acc.iter_mut() {
        row.fill(bias);
    }
    for ci in 0..CI {
        for ka in 0..3 {
            for ke in 0..3 {
                // Products of an int8 weight and an 8-bit input fit i16 (|255 x 128| < 2^15):
                // multiplying in i16 and widening the product keeps the sums exact.
                let wv = i16::from(w[ci][ka][ke]);
                for a in 0..OW {
                    let src = &padded[ci][S * a + ka];
                    let dst = &mut acc[a];
                    for e in 0..OH {
                        dst[e] += i32::from(src[S * e + ke].into() * wv);
                    }
                }
            }
        }
    }
}

/// Scratch of the fast kernels' row sweeps (about 20 KiB), kept with the network's other
/// buffers rather than on the stack of every call.
#[derive(Clone)]
pub struct Sweep {
    flat: [i32; FLAT_MAX],
    phase: [[[i16; FLAT_MAX]; 4]; S2_CI_MAX],
    f0s: [[i8; FLAT_MAX]; CORR_C_MAX],
}

impl Sweep {
    /// Zeroed scratch.
    pub const ZERO: Sweep = Sweep {
        flat: [0; FLAT_MAX],
        phase: [[[0; FLAT_MAX]; 4]; S2_CI_MAX],
        f0s: [[0; FLAT_MAX]; CORR_C_MAX],
    };
}

/// Outputs per register tile of [`conv3x3_channel_s1`].
const TILE: usize = 64;
/// The largest padded plane [`conv3x3_channel_s1`] handles (the flow network's is 50 x 10).
const FLAT_MAX: usize = 512;

/// The row sweep shared by the fast kernels: whole tiles of [`TILE`] outputs covering
/// `0..n` (the last starts at `n - TILE`, overlapping the one before, which writes the same
/// values), each started at `init`, filled by `tile(j0, sums)` with the sums in registers,
/// and stored at `flat[j0..]`.
#[inline(always)]
fn sweep_tiles(
    n: usize,
    init: i32,
    flat: &mut [i32; FLAT_MAX],
    mut tile: impl FnMut(usize, &mut [i32; TILE]),
) {
    let mut next = 0;
    while next < n {
        let j0 = next.min(n.saturating_sub(TILE));
        let mut t = [init; TILE];
        tile(j0, &mut t);
        if let Some(dst) = flat[j0.min(FLAT_MAX)..].first_chunk_mut::<TILE>() {
            *dst = t;
        }
        next = j0 + TILE;
    }
}

/// One tap of a sweep: `t[l] += src[off + l] * wv` (exact: the product fits i16).
#[inline(always)]
fn tap<T: Copy + Into<i16>>(t: &mut [i32; TILE], src: &[T], off: usize, wv: i16) {
    if let Some(x) = src[off.min(src.len())..].first_chunk::<TILE>() {
        for l in 0..TILE {
            t[l] += i32::from(x[l].into() * wv);
        }
    }
}

/// [`conv3x3_channel`] at stride 1, by rows of the padded plane: computed at the padded
/// row stride `PH` (two wasted outputs per row), output `j = a PH + e` reads input
/// `j + ka PH + ke` for every tap, so each tap is one contiguous sweep. The outputs go in
/// tiles of [`TILE`] sums held in registers across all `9 CI` taps; integer sums, so the
/// order does not change the bits.
#[inline(always)]
fn conv3x3_channel_s1<
    T: Copy + Into<i16>,
    const CI: usize,
    const PW: usize,
    const PH: usize,
    const OW: usize,
    const OH: usize,
>(
    padded: &[[[T; PH]; PW]; CI],
    w: &[[[i8; 3]; 3]; CI],
    bias: i32,
    acc: &mut [[i32; OH]; OW],
    flat: &mut [i32; FLAT_MAX],
) {
    // The caller checked PW = OW + 2, PH = OH + 2, (OW - 1) PH + OH >= TILE and
    // PW PH <= FLAT_MAX. The last output is j = (OW - 1) PH + OH - 1; its last tap reads
    // the plane's last value.
    let n = (OW - 1) * PH + OH;
    sweep_tiles(n, bias, flat, |j0, t| {
        for ci in 0..CI {
            let plane = padded[ci].as_flattened();
            for ka in 0..3 {
                for ke in 0..3 {
                    tap(t, plane, j0 + ka * PH + ke, i16::from(w[ci][ka][ke]));
                }
            }
        }
    });
    for (a, row) in acc.iter_mut().enumerate() {
        row.copy_from_slice(&flat[a * PH..a * PH + OH]);
    }
}

/// Requantises one output channel's accumulators into `out`.
#[inline(always)]
fn store<const W: usize, const H: usize>(
    acc: &[[i32; H]; W],
    m0: i32,
    shift: u8,
    relu: bool,
    out: &mut [[i8; H]; W],
) {
    for a in 0..W {
        for e in 0..H {
            out[a][e] = to_i8(requantize(acc[a][e], m0, shift), relu);
        }
    }
}

/// [`conv3x3`] on a padded input ([`pad1`]); the same bits, faster.
pub fn conv3x3_fast<
    T: Copy + Into<i16>,
    const CI: usize,
    const PW: usize,
    const PH: usize,
    const CO: usize,
    const OW: usize,
    const OH: usize,
    const S: usize,
>(
    padded: &[[[T; PH]; PW]; CI],
    w: &[[[[i8; 3]; 3]; CI]; CO],
    rq: &Requant<CO>,
    relu: bool,
    acc: &mut [[i32; OH]; OW],
    sweep: &mut Sweep,
    out: &mut [[[i8; OH]; OW]; CO],
) {
    if S == 2 && conv3x3_s2(padded, w, rq, relu, acc, sweep, out) {
        return;
    }
    for co in 0..CO {
        conv3x3_channel::<T, CI, PW, PH, OW, OH, S>(
            padded,
            &w[co],
            rq.bias[co],
            acc,
            &mut sweep.flat,
        );
        store(acc, rq.m0[co], rq.shift[co], relu, &mut out[co]);
    }
}

/// Input channels [`conv3x3_s2`] takes (the flow network's first layer has 3; more take
/// the plain loops).
const S2_CI_MAX: usize = 3;

/// [`conv3x3_fast`] at stride 2: the padded input split once into its four phases (even
/// or odd column, even or odd row), each a `(OW + 1) x (OH + 1)` plane in which every tap
/// `(ka, ke)` reads phase `(ka mod 2, ke mod 2)` at offset `(ka / 2, ke / 2)` with stride
/// one; then the row sweep of `conv3x3_channel_s1` at the phase planes' row stride.
/// Returns `false`, having done nothing, for sizes it does not take (resolved at compile
/// time per instance).
#[inline(always)]
fn conv3x3_s2<
    T: Copy + Into<i16>,
    const CI: usize,
    const PW: usize,
    const PH: usize,
    const CO: usize,
    const OW: usize,
    const OH: usize,
>(
    padded: &[[[T; PH]; PW]; CI],
    w: &[[[[i8; 3]; 3]; CI]; CO],
    rq: &Requant<CO>,
    relu: bool,
    acc: &mut [[i32; OH]; OW],
    sweep: &mut Sweep,
    out: &mut [[[i8; OH]; OW]; CO],
) -> bool {
    let (qw, qh) = (OW + 1, OH + 1);
    let n = (qw * qh).saturating_sub(qh + 1);
    if PW != 2 * qw || PH != 2 * qh || CI > S2_CI_MAX || qw * qh > FLAT_MAX || n < TILE {
        return false;
    }
    let Sweep { flat, phase, .. } = sweep;
    for (ci, plane) in padded.iter().enumerate().take(S2_CI_MAX) {
        for (pa, col) in plane.iter().enumerate() {
            for (pe, x) in col.iter().enumerate() {
                let dst = &mut phase[ci][(pa % 2) * 2 + pe % 2];
                dst[((pa / 2) * qh + pe / 2).min(FLAT_MAX - 1)] = (*x).into();
            }
        }
    }
    for co in 0..CO {
        sweep_tiles(n, rq.bias[co], flat, |j0, t| {
            for ci in 0..CI.min(S2_CI_MAX) {
                for ka in 0..3 {
                    for ke in 0..3 {
                        let src = &phase[ci][(ka % 2) * 2 + ke % 2];
                        tap(t, src, j0 + (ka / 2) * qh + ke / 2, i16::from(w[co][ci][ka][ke]));
                    }
                }
            }
        });
        for (a, row) in acc.iter_mut().enumerate() {
            row.copy_from_slice(&flat[a * qh..a * qh + OH]);
        }
        store(acc, rq.m0[co], rq.shift[co], relu, &mut out[co]);
    }
    true
}

/// [`conv3x3_raw`] on a padded input; the same bits, faster.
pub fn conv3x3_raw_fast<
    const CI: usize,
    const PW: usize,
    const PH: usize,
    const CO: usize,
    const W: usize,
    const H: usize,
>(
    padded: &[[[i8; PH]; PW]; CI],
    w: &[[[[i8; 3]; 3]; CI]; CO],
    bias: &[i32; CO],
    out: &mut [[[i32; H]; W]; CO],
    sweep: &mut Sweep,
) {
    for co in 0..CO {
        conv3x3_channel::<i8, CI, PW, PH, W, H, 1>(
            padded,
            &w[co],
            bias[co],
            &mut out[co],
            &mut sweep.flat,
        );
    }
}

/// [`conv1x1_cat`], the same bits, faster (one weight against a whole channel at a time).
// Two inputs, their two weight blocks, the requantisation, a scratch plane and the output:
// grouping them would only hide what the kernel reads.
#[allow(clippy::too_many_arguments)]
pub fn conv1x1_cat_fast<
    const CX: usize,
    const CY: usize,
    const W: usize,
    const H: usize,
    const CO: usize,
>(
    x: &[[[i8; H]; W]; CX],
    y: &[[[i8; H]; W]; CY],
    wx: &[[i8; CX]; CO],
    wy: &[[i8; CY]; CO],
    rq: &Requant<CO>,
    relu: bool,
    acc: &mut [[i32; H]; W],
    out: &mut [[[i8; H]; W]; CO],
) {
    for co in 0..CO {
        for row in acc.iter_mut() {
            row.fill(rq.bias[co]);
        }
        // Each plane as one contiguous run of W H values (it vectorises whole).
        let mut add = |m: &[[i8; H]; W], wv: i16| {
            for (d, x) in acc.as_flattened_mut().iter_mut().zip(m.as_flattened()) {
                *d += i32::from(i16::from(*x) * wv);
            }
        };
        for c in 0..CX {
            add(&x[c], i16::from(wx[co][c]));
        }
        for c in 0..CY {
            add(&y[c], i16::from(wy[co][c]));
        }
        store(acc, rq.m0[co], rq.shift[co], relu, &mut out[co]);
    }
}

/// [`correlate`] with `f1` padded by `RA` cells of azimuth (circular) and `RE` of elevation
/// (zero) on each side (`PW = W + 2 RA`, `PH = H + 2 RE`); the same bits, faster.
// Two feature maps, the padded copy, the requantisation, two scratch buffers and the
// output: grouping them would only hide what the kernel reads.
#[allow(clippy::too_many_arguments)]
pub fn correlate_fast<
    const C: usize,
    const W: usize,
    const H: usize,
    const PW: usize,
    const PH: usize,
    const RA: usize,
    const RE: usize,
    const K: usize,
>(
    f0: &[[[i8; H]; W]; C],
    f1: &[[[i8; H]; W]; C],
    f1p: &mut [[[i8; PH]; PW]; C],
    m0: i32,
    shift: u8,
    acc: &mut [[i32; H]; W],
    sweep: &mut Sweep,
    out: &mut [[[i8; H]; W]; K],
) {
    const { assert!(PW == W + 2 * RA && PH == H + 2 * RE && K == (2 * RA + 1) * (2 * RE + 1)) };
    for c in 0..C {
        for pa in 0..PW {
            let a = (pa + W * (RA / W + 1) - RA) % W;
            f1p[c][pa] = [0; PH];
            f1p[c][pa][RE..RE + H].copy_from_slice(&f1[c][a]);
        }
    }
    let ne = 2 * RE + 1;
    // By rows of the padded plane, as `conv3x3_channel_s1`: f0 laid out at f1p's row
    // stride PH (zeros between rows), output j = a PH + e reads f0 at j and f1p at
    // j + da PH + de, every displacement a contiguous sweep in register tiles.
    let n = (W * PH + H).saturating_sub(PH);
    if C <= CORR_C_MAX && W * PH <= FLAT_MAX && n >= TILE {
        let Sweep { flat, f0s, .. } = sweep;
        for (c, plane) in f0s.iter_mut().enumerate().take(C) {
            for a in 0..W {
                plane[a * PH..a * PH + H].copy_from_slice(&f0[c][a]);
            }
        }
        for da in 0..2 * RA + 1 {
            for de in 0..ne {
                sweep_tiles(n, 0, flat, |j0, t| {
                    for (c, f0c) in f0s.iter().enumerate().take(C) {
                        let f1c = f1p[c].as_flattened();
                        let off = (j0 + da * PH + de).min(f1c.len());
                        let (Some(x), Some(y)) =
                            (f0c[j0..].first_chunk::<TILE>(), f1c[off..].first_chunk::<TILE>())
                        else {
                            continue;
                        };
                        for l in 0..TILE {
                            t[l] += i32::from(i16::from(x[l]) * i16::from(y[l]));
                        }
                    }
                });
                for (a, row) in acc.iter_mut().enumerate() {
                    row.copy_from_slice(&flat[a * PH..a * PH + H]);
                }
                store(acc, m0, shift, false, &mut out[da * ne + de]);
            }
        }
        return;
    }
    for da in 0..2 * RA + 1 {
        for de in 0..ne {
            for row in acc.iter_mut() {
                row.fill(0);
            }
            for c in 0..C {
                for a in 0..W {
                    let src = &f1p[c][a + da];
                    let f = &f0[c][a];
                    let dst = &mut acc[a];
                    for e in 0..H {
                        dst[e] += i32::from(i16::from(f[e]) * i16::from(src[e + de]));
                    }
                }
            }
            store(acc, m0, shift, false, &mut out[da * ne + de]);
        }
    }
}

/// The most feature channels [`correlate_fast`]'s row sweep takes (the network has 12;
/// more take the plain loops).
const CORR_C_MAX: usize = 12;

#[cfg(test)]
mod tests {
    use super::*;

    /// `floor(acc m0 / 2^31 + 1/2)`, then that over `2^shift` with halves away from zero,
    /// in exact i128 arithmetic.
    fn requant_i128(acc: i32, m0: i32, shift: u8) -> i32 {
        let high = (i128::from(acc) * i128::from(m0) + (1i128 << 30)).div_euclid(1i128 << 31);
        let d = 1i128 << shift;
        let (q, r) = (high / d, high % d);
        (if 2 * r.abs() >= d && d > 1 { q + high.signum() } else { q }) as i32
    }

    #[test]
    fn requantisation_rounds_as_tflite() {
        // 0.5 exactly: m0 = 2^30 is M = 0.5.
        // The multiply rounds halves up.
        assert_eq!(requantize(3, 1 << 30, 0), 2, "1.5 -> 2");
        assert_eq!(requantize(-3, 1 << 30, 0), -1, "-1.5 -> -1");
        assert_eq!(requantize(-1, 1 << 30, 0), 0, "-0.5 -> 0");
        // The shift rounds halves away from zero: 6 * 0.5 = 3, 3 / 2 = 1.5 -> 2.
        assert_eq!(
            requantize(5, 1 << 30, 1),
            2,
            "2.5 -> 3, then 3 / 2 = 1.5 -> 2: TFLite's double rounding"
        );
        assert_eq!(requantize(6, 1 << 30, 1), 2, "3 / 2 = 1.5 -> 2");
        assert_eq!(requantize(-6, 1 << 30, 1), -2, "-3 / 2 = -1.5 -> -2");
        assert_eq!(requantize(-10, 1 << 30, 2), -1, "-5 / 4 = -1.25 -> -1");
        assert_eq!(srdhm(i32::MIN, i32::MIN), i32::MAX, "the one saturating case");
    }

    #[test]
    fn requantisation_matches_the_exact_reference() {
        let mut x = 0x1234_5678u32;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            x
        };
        for _ in 0..200_000 {
            let acc = (next() as i32) >> (next() % 24);
            let m0 = M0_MIN + (next() >> 2) as i32;
            let shift = (next() % 20) as u8;
            assert_eq!(
                requantize(acc, m0, shift),
                requant_i128(acc, m0, shift),
                "{acc} {m0} {shift}"
            );
        }
    }

    #[test]
    fn conv3x3_wraps_azimuth_and_zero_pads_elevation() {
        // One input channel, an impulse at azimuth 0, elevation 0; weight 1 at every tap.
        let mut input = [[[0u8; 4]; 6]; 1];
        input[0][0][0] = 10;
        let w = [[[[1i8; 3]; 3]; 1]; 1];
        let rq = Requant { bias: [0], m0: [i32::MAX], shift: [0] };
        let mut out = [[[0i8; 4]; 6]; 1];
        conv3x3::<u8, 1, 6, 4, 1, 6, 4, 1>(&input, &w, &rq, false, &mut out);
        // M = (2^31 - 1) / 2^31: 10 stays 10.
        for (a, e) in [(0, 0), (1, 0), (5, 0), (0, 1), (5, 1)] {
            assert_eq!(out[0][a][e], 10, "({a}, {e})");
        }
        assert_eq!(out[0][2][0], 0);
        assert_eq!(out[0][0][2], 0);
        // Stride 2: output (0, 0) covers the impulse, output (1, 0) covers azimuths 1..=3.
        let mut half = [[[0i8; 2]; 3]; 1];
        conv3x3::<u8, 1, 6, 4, 1, 3, 2, 2>(&input, &w, &rq, false, &mut half);
        // Output a covers azimuths 2a - 1 ..= 2a + 1: output 0 covers 5, 0, 1 (wrapping).
        assert_eq!(half[0][0][0], 10);
        assert_eq!(half[0][1][0], 0);
        assert_eq!(half[0][2][0], 0);
        let mut last = [[[0u8; 4]; 6]; 1];
        last[0][5][0] = 7;
        conv3x3::<u8, 1, 6, 4, 1, 3, 2, 2>(&last, &w, &rq, false, &mut half);
        assert_eq!(
            (half[0][0][0], half[0][2][0]),
            (7, 7),
            "azimuth 5 is in windows 0 (wrapped) and 2"
        );
    }

    fn fill(v: &mut [i8], seed: u32) {
        let mut x = seed | 1;
        for b in v.iter_mut() {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            *b = (x >> 24) as i8;
        }
    }

    #[test]
    fn row_sweeps_match_the_reference_at_the_network_sizes() {
        let mut sw = std::boxed::Box::new(Sweep::ZERO);
        // The sizes where the fast kernels take their row sweeps and stride-2 phases (the
        // small maps of the test below take the plain loops): 96 x 16 u8 -> 48 x 8, and
        // 48 x 8 stride 1 with 12 channels, random values with the extremes.
        use std::boxed::Box;
        for seed in 1..4u32 {
            let mut x = Box::new([[[0i8; 16]; 96]; 3]);
            fill(x.as_flattened_mut().as_flattened_mut(), seed * 3);
            let xu = x.map(|c| c.map(|r| r.map(|v| v as u8)));
            let mut w = [[[[0i8; 3]; 3]; 3]; 12];
            fill(w.as_flattened_mut().as_flattened_mut().as_flattened_mut(), seed * 11);
            w[0][0][0][0] = -128;
            let rq = Requant { bias: [-9; 12], m0: [M0_MIN + 17; 12], shift: [6; 12] };
            let mut pu = Box::new([[[0u8; 18]; 98]; 3]);
            pad1(&xu, &mut pu);
            let (mut a, mut b) = (Box::new([[[0i8; 8]; 48]; 12]), Box::new([[[0i8; 8]; 48]; 12]));
            let mut acc = [[0i32; 8]; 48];
            conv3x3::<u8, 3, 96, 16, 12, 48, 8, 2>(&xu, &w, &rq, true, &mut a);
            conv3x3_fast::<u8, 3, 98, 18, 12, 48, 8, 2>(
                &pu, &w, &rq, true, &mut acc, &mut sw, &mut b,
            );
            assert_eq!(a, b, "u8 stride 2 at 96 x 16, seed {seed}");

            let f = Box::new(*a);
            let mut w12 = Box::new([[[[0i8; 3]; 3]; 12]; 12]);
            fill(w12.as_flattened_mut().as_flattened_mut().as_flattened_mut(), seed * 5);
            let mut p = Box::new([[[0i8; 10]; 50]; 12]);
            pad1(&f, &mut p);
            let mut c = Box::new([[[0i8; 8]; 48]; 12]);
            conv3x3::<i8, 12, 48, 8, 12, 48, 8, 1>(&f, &w12, &rq, false, &mut a);
            conv3x3_fast::<i8, 12, 50, 10, 12, 48, 8, 1>(
                &p, &w12, &rq, false, &mut acc, &mut sw, &mut c,
            );
            assert_eq!(a, c, "stride 1 at 48 x 8, seed {seed}");
        }
    }

    #[test]
    fn fast_kernels_match_the_reference_bit_for_bit() {
        let mut sw = std::boxed::Box::new(Sweep::ZERO);
        use std::boxed::Box;
        // Random inputs and weights, including the extremes; 16 x 8 maps, 5 channels.
        for seed in 1..6u32 {
            let mut x = Box::new([[[0i8; 8]; 16]; 5]);
            fill(x.as_flattened_mut().as_flattened_mut(), seed);
            x[0][0][0] = -128;
            x[1][3][7] = 127;
            let mut w = [[[[0i8; 3]; 3]; 5]; 4];
            fill(w.as_flattened_mut().as_flattened_mut().as_flattened_mut(), seed * 7);
            let rq = Requant {
                bias: [5, -300, 0, 77],
                m0: [M0_MIN, i32::MAX, 1_500_000_000, M0_MIN + 3],
                shift: [7, 9, 0, 12],
            };
            let mut p = Box::new([[[0i8; 10]; 18]; 5]);
            pad1(&x, &mut p);
            let mut acc = [[0i32; 8]; 16];
            for relu in [false, true] {
                let (mut a, mut b) = ([[[0i8; 8]; 16]; 4], [[[0i8; 8]; 16]; 4]);
                conv3x3::<i8, 5, 16, 8, 4, 16, 8, 1>(&x, &w, &rq, relu, &mut a);
                conv3x3_fast::<i8, 5, 18, 10, 4, 16, 8, 1>(
                    &p, &w, &rq, relu, &mut acc, &mut sw, &mut b,
                );
                assert_eq!(a, b, "stride 1, seed {seed}");
                let (mut a, mut b) = ([[[0i8; 4]; 8]; 4], [[[0i8; 4]; 8]; 4]);
                let mut acc2 = [[0i32; 4]; 8];
                conv3x3::<i8, 5, 16, 8, 4, 8, 4, 2>(&x, &w, &rq, relu, &mut a);
                conv3x3_fast::<i8, 5, 18, 10, 4, 8, 4, 2>(
                    &p, &w, &rq, relu, &mut acc2, &mut sw, &mut b,
                );
                assert_eq!(a, b, "stride 2, seed {seed}");
            }
            let (mut a, mut b) = ([[[0i32; 8]; 16]; 4], [[[0i32; 8]; 16]; 4]);
            conv3x3_raw::<5, 16, 8, 4>(&x, &w, &rq.bias, &mut a);
            conv3x3_raw_fast::<5, 18, 10, 4, 16, 8>(&p, &w, &rq.bias, &mut b, &mut sw);
            assert_eq!(a, b, "raw, seed {seed}");
            // u8 input.
            let xu = x.map(|c| c.map(|r| r.map(|v| v as u8)));
            let mut pu = Box::new([[[0u8; 10]; 18]; 5]);
            pad1(&xu, &mut pu);
            let (mut a, mut b) = ([[[0i8; 4]; 8]; 4], [[[0i8; 4]; 8]; 4]);
            let mut acc2 = [[0i32; 4]; 8];
            conv3x3::<u8, 5, 16, 8, 4, 8, 4, 2>(&xu, &w, &rq, true, &mut a);
            conv3x3_fast::<u8, 5, 18, 10, 4, 8, 4, 2>(
                &pu, &w, &rq, true, &mut acc2, &mut sw, &mut b,
            );
            assert_eq!(a, b, "u8 stride 2, seed {seed}");
            // 1 x 1 over a concatenation.
            let mut y = [[[0i8; 8]; 16]; 3];
            fill(y.as_flattened_mut().as_flattened_mut(), seed * 13);
            let mut wx = [[0i8; 5]; 4];
            let mut wy = [[0i8; 3]; 4];
            fill(wx.as_flattened_mut(), seed * 17);
            fill(wy.as_flattened_mut(), seed * 19);
            let (mut a, mut b) = ([[[0i8; 8]; 16]; 4], [[[0i8; 8]; 16]; 4]);
            conv1x1_cat::<5, 3, 16, 8, 4>(&x, &y, &wx, &wy, &rq, true, &mut a);
            conv1x1_cat_fast::<5, 3, 16, 8, 4>(&x, &y, &wx, &wy, &rq, true, &mut acc, &mut b);
            assert_eq!(a, b, "1x1, seed {seed}");
            // Correlation, radius 3 x 1 on 16 x 8, wrapping.
            let mut f1 = Box::new([[[0i8; 8]; 16]; 5]);
            fill(f1.as_flattened_mut().as_flattened_mut(), seed * 23);
            let mut f1p = Box::new([[[0i8; 10]; 22]; 5]);
            let (mut a, mut b) = (Box::new([[[0i8; 8]; 16]; 21]), Box::new([[[0i8; 8]; 16]; 21]));
            correlate::<5, 16, 8, 3, 1, 21>(&x, &f1, 1 << 30, 5, &mut a);
            correlate_fast::<5, 16, 8, 22, 10, 3, 1, 21>(
                &x,
                &f1,
                &mut f1p,
                1 << 30,
                5,
                &mut acc,
                &mut sw,
                &mut b,
            );
            assert_eq!(a, b, "correlation, seed {seed}");
        }
    }

    #[test]
    fn correlation_finds_the_shift() {
        // Features: f1 is f0 shifted by +2 in azimuth and +1 in elevation.
        let mut f0 = [[[0i8; 4]; 8]; 2];
        let mut f1 = [[[0i8; 4]; 8]; 2];
        f0[0][3][1] = 10;
        f0[1][3][1] = -5;
        f1[0][5][2] = 10;
        f1[1][5][2] = -5;
        let mut out = [[[0i8; 4]; 8]; 15];
        correlate::<2, 8, 4, 2, 1, 15>(&f0, &f1, i32::MAX, 0, &mut out);
        // da = +2 -> index 4, de = +1 -> index 2: channel 4 * 3 + 2.
        assert_eq!(out[14][3][1], 125, "10*10 + 5*5");
        let others: i32 = (0..15).filter(|&k| k != 14).map(|k| i32::from(out[k][3][1])).sum();
        assert_eq!(others, 0);
    }
}
