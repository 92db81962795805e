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
//! away from zero), then a clamp. Every step is integer arithmetic, so every target computes the
//! same bits.
//!
//! Layouts are the core's: `[channel][azimuth][elevation]`; 3 x 3 convolutions pad the
//! azimuth circularly (the image is a 360-degree panorama) and the elevation with zeros.
//! These are the reference kernels; the fast ones ([`crate::qpair`], and `qflow`'s quads on AVX-512
//! VNNI) match them bit for bit.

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
