//! The activations and the normalisation, with their error bounds (see the module docs of
//! [`nn`](super)).

use super::*;

/// Relative error bound of [`expm1_nonpos`] against the exact `e^x - 1` (tested).
pub const EXPM1_REL_BOUND: f64 = 2e-7;

/// `e^x - 1` for `x <= 0`, in basic f32 operations without a branch (so a loop of it
/// vectorises; libm's `expm1f` branches per value and stays scalar).
///
/// Range reduction `x = k ln2 + r`, `|r| <= ln2 / 2`, with `k` rounded to nearest and
/// `ln2` split in two (Cody and Waite: `k * LN2_HI` is exact for `|k| < 2^15`); `e^r - 1`
/// by its Taylor polynomial to degree 7 (truncation below `6e-9` relative); the result
/// `2^k (1 + p) - 1`, or `p` itself when `k = 0`, so no cancellation near 0. Inputs below
/// -88 (and -inf) give -1, the nearest f32; NaN gives an arbitrary value (the caller keeps
/// NaN). Relative error at most [`EXPM1_REL_BOUND`].
#[inline(always)]
pub fn expm1_nonpos(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23: round to nearest integer
    const INV_LN2: f32 = core::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4; // 0x3f318000: 9 significant bits
    const LN2_LO: f32 = -2.121_944_4e-4; // ln 2 - LN2_HI
    let x = x.clamp(-88.0, 0.0);
    let kr = x * INV_LN2 + MAGIC;
    let k = kr - MAGIC;
    let ki = (kr.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let p = r + r
        * r
        * (0.5
            + r * (1.0 / 6.0
                + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0))))));
    // 2^k for k in -127..=0 (2^-127 underflows to 0: the result is then -1, correct).
    let scale = f32::from_bits((ki.clamp(-127, 0) + 127) as u32 * (1 << 23));
    let big = scale * (1.0 + p) - 1.0;
    if ki == 0 {
        p
    } else {
        big
    }
}

/// ELU with alpha = 1, in place (NaN stays NaN).
pub fn elu(x: &mut [f32]) {
    crate::isa::vectorised(
        #[inline(always)]
        || elu_on(x),
    )
}

/// [`elu`]'s body, inlined into each instruction set's copy (`core/src/isa.rs`).
#[inline(always)]
fn elu_on(x: &mut [f32]) {
    for v in x.iter_mut() {
        let e = expm1_nonpos(*v);
        *v = if *v <= 0.0 { e } else { *v };
    }
}

/// LeakyReLU with slope [`LEAKY_SLOPE`], in place.
pub fn leaky_relu<const N: usize>(x: &mut [f32; N]) {
    for v in x.iter_mut() {
        if *v < 0.0 {
            *v *= LEAKY_SLOPE;
        }
    }
}

/// LayerNorm over the whole vector (biased variance, as PyTorch), with affine `g`, `b`.
pub fn layer_norm<const N: usize>(x: &mut [f32; N], g: &[f32; N], b: &[f32; N]) {
    let mut sum = 0.0f32;
    for v in x.iter() {
        sum += *v;
    }
    let mean = sum / N as f32;
    let mut var = 0.0f32;
    for v in x.iter() {
        let d = *v - mean;
        var += d * d;
    }
    let inv = 1.0 / libm::sqrtf(var / N as f32 + LN_EPS);
    for i in 0..N {
        x[i] = (x[i] - mean) * inv * g[i] + b[i];
    }
}
