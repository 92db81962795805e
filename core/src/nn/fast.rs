//! The policy's fast kernels: the reference's sums in the reference's order, laid out to
//! vectorise (output channels innermost, blocked dense layers), each run through
//! [`crate::isa::vectorised`].

use super::*;

/// The same convolution vectorised across output channels: weights transposed to
/// `[ci][kw][kh][co]`, and for each output position the `CO` sums advance together over the
/// taps in the reference's order, skipping the same padding taps: identical bits to
/// [`conv2d_ref`]. Interior positions go in groups of eight, whose sums advance side by
/// side.
pub fn conv2d_co<
    const CI: usize,
    const CO: usize,
    const IW: usize,
    const IH: usize,
    const OW: usize,
    const OH: usize,
    const SW: usize,
    const SH: usize,
>(
    input: &[[[f32; IH]; IW]; CI],
    wt: &[[[[f32; CO]; KH]; KW]; CI],
    b: &[f32; CO],
    out: &mut [[[f32; OH]; OW]; CO],
) {
    crate::isa::vectorised(
        #[inline(always)]
        || conv2d_co_on::<CI, CO, IW, IH, OW, OH, SW, SH>(input, wt, b, out),
    )
}

/// [`conv2d_co`]'s body, inlined into each instruction set's copy (`core/src/isa.rs`).
#[inline(always)]
fn conv2d_co_on<
    const CI: usize,
    const CO: usize,
    const IW: usize,
    const IH: usize,
    const OW: usize,
    const OH: usize,
    const SW: usize,
    const SH: usize,
>(
    input: &[[[f32; IH]; IW]; CI],
    wt: &[[[[f32; CO]; KH]; KW]; CI],
    b: &[f32; CO],
    out: &mut [[[f32; OH]; OW]; CO],
) {
    const { assert!(OW == conv_out(IW, KW, SW, PW) && OH == conv_out(IH, KH, SH, PH)) };
    // Columns whose taps all fall inside the input along azimuth.
    let inside = |ow: usize| ow * SW >= PW && ow * SW + KW <= IW + PW;
    for oh in 0..OH {
        let kh_lo = PH.saturating_sub(oh * SH);
        let kh_hi = (IH + PH - oh * SH).min(KH);
        let mut ow = 0;
        while ow < OW {
            if ow + CONV_BLOCK <= OW && inside(ow) && inside(ow + CONV_BLOCK - 1) {
                // CONV_BLOCK positions at once: their sums are independent chains (one
                // position's sums alone would wait on the adder's latency at every tap),
                // each in the reference's order.
                // Interior rows with a fixed trip count (a constant range), which unrolls.
                let acc = if kh_lo == 0 && kh_hi == KH {
                    conv_block::<CI, CO, IW, IH, SW, SH>(input, wt, b, ow, oh, 0, KH)
                } else {
                    conv_block::<CI, CO, IW, IH, SW, SH>(input, wt, b, ow, oh, kh_lo, kh_hi)
                };
                for (p, a) in acc.iter().enumerate() {
                    for co in 0..CO {
                        out[co][ow + p][oh] = a[co];
                    }
                }
                ow += CONV_BLOCK;
                continue;
            }
            let kw_lo = PW.saturating_sub(ow * SW);
            let kw_hi = (IW + PW - ow * SW).min(KW);
            let mut acc = *b;
            for ci in 0..CI {
                for kw in kw_lo..kw_hi {
                    let xc = &input[ci][ow * SW + kw - PW];
                    let wk = &wt[ci][kw];
                    for kh in kh_lo..kh_hi {
                        let x = xc[oh * SH + kh - PH];
                        for (a, w) in acc.iter_mut().zip(wk[kh].iter()) {
                            *a += *w * x;
                        }
                    }
                }
            }
            for co in 0..CO {
                out[co][ow][oh] = acc[co];
            }
            ow += 1;
        }
    }
}

/// Output positions [`conv2d_co`] computes together.
const CONV_BLOCK: usize = 8;

/// The sums of [`CONV_BLOCK`] interior positions from column `ow` of output row `oh`, over
/// the kernel rows `kh_lo..kh_hi`. A function, not a closure: a closure is left to the
/// inliner, which kept this one a function of its own, compiled for the build's baseline
/// rather than for the copy's vectors (the policy 17.8 against 14.5 us for a native build,
/// on a Zen 5 with the AVX-512 copy).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn conv_block<
    const CI: usize,
    const CO: usize,
    const IW: usize,
    const IH: usize,
    const SW: usize,
    const SH: usize,
>(
    input: &[[[f32; IH]; IW]; CI],
    wt: &[[[[f32; CO]; KH]; KW]; CI],
    b: &[f32; CO],
    ow: usize,
    oh: usize,
    kh_lo: usize,
    kh_hi: usize,
) -> [[f32; CO]; CONV_BLOCK] {
    let mut acc = [*b; CONV_BLOCK];
    for ci in 0..CI {
        for kw in 0..KW {
            let wk = &wt[ci][kw];
            for kh in kh_lo..kh_hi {
                let ih = oh * SH + kh - PH;
                for (p, acc_p) in acc.iter_mut().enumerate() {
                    let x = input[ci][(ow + p) * SW + kw - PW][ih];
                    for (a, w) in acc_p.iter_mut().zip(wk[kh].iter()) {
                        *a += *w * x;
                    }
                }
            }
        }
    }
    acc
}

/// Transposes conv weights `[co][ci][kw][kh]` to `[ci][kw][kh][co]` for [`conv2d_co`].
pub fn conv_weights_t<const CI: usize, const CO: usize>(
    w: &[[[[f32; KH]; KW]; CI]; CO],
    t: &mut [[[[f32; CO]; KH]; KW]; CI],
) {
    for co in 0..CO {
        for ci in 0..CI {
            for kw in 0..KW {
                for kh in 0..KH {
                    t[ci][kw][kh][co] = w[co][ci][kw][kh];
                }
            }
        }
    }
}

/// `y = W x + b` from the transposed weights `wt = W^T` (`[in][out]`): for each input, add
/// its column to all outputs. Each output sums in the same order as [`dense_ref`] (bias, then
/// inputs 0, 1, ...), so the bits are identical; the inner loop vectorises across outputs.
pub fn dense_t<const I: usize, const O: usize>(
    x: &[f32; I],
    wt: &[[f32; O]; I],
    b: &[f32; O],
    y: &mut [f32; O],
) {
    crate::isa::vectorised(
        #[inline(always)]
        || dense_t_on(x, wt, b, y),
    )
}

/// [`dense_t`]'s body, inlined into each instruction set's copy (`core/src/isa.rs`).
#[inline(always)]
fn dense_t_on<const I: usize, const O: usize>(
    x: &[f32; I],
    wt: &[[f32; O]; I],
    b: &[f32; O],
    y: &mut [f32; O],
) {
    // Blocks of outputs small enough to stay in registers across all inputs.
    const BLOCK: usize = 32;
    let mut o0 = 0;
    while o0 + BLOCK <= O {
        let mut acc = [0.0f32; BLOCK];
        acc.copy_from_slice(&b[o0..o0 + BLOCK]);
        for (xi, col) in x.iter().zip(wt.iter()) {
            for (a, w) in acc.iter_mut().zip(col[o0..o0 + BLOCK].iter()) {
                *a += *w * *xi;
            }
        }
        y[o0..o0 + BLOCK].copy_from_slice(&acc);
        o0 += BLOCK;
    }
    for o in o0..O {
        let mut acc = b[o];
        for (xi, col) in x.iter().zip(wt.iter()) {
            acc += col[o] * *xi;
        }
        y[o] = acc;
    }
}

/// Output block of [`dense_blocked`]: sums kept in registers while the weights stream, as
/// many as the target's vector registers hold with room for the loads (32 x 512 bits with
/// AVX-512, 16 x 256 with AVX, 16 or 32 x 128 with SSE or NEON). The block changes the
/// layout, never the order of any sum.
pub const DENSE_BLOCK: usize = if cfg!(target_feature = "avx512f") { 128 } else { 32 };

/// `y = W x + b` with the weights in output blocks, `wb[k][i][j] = W[k * 32 + j][i]`: each
/// block's 32 sums stay in registers while its weights stream contiguously. Each output sums
/// in [`dense_ref`]'s order, so the bits are identical.
pub fn dense_blocked<const I: usize, const O: usize, const NB: usize>(
    x: &[f32; I],
    wb: &[[[f32; DENSE_BLOCK]; I]; NB],
    b: &[f32; O],
    y: &mut [f32; O],
) {
    crate::isa::vectorised(
        #[inline(always)]
        || dense_blocked_on(x, wb, b, y),
    )
}

/// [`dense_blocked`]'s body, inlined into each instruction set's copy (`core/src/isa.rs`).
#[inline(always)]
fn dense_blocked_on<const I: usize, const O: usize, const NB: usize>(
    x: &[f32; I],
    wb: &[[[f32; DENSE_BLOCK]; I]; NB],
    b: &[f32; O],
    y: &mut [f32; O],
) {
    const { assert!(NB * DENSE_BLOCK == O) };
    for (k, block) in wb.iter().enumerate() {
        let mut acc = [0.0f32; DENSE_BLOCK];
        acc.copy_from_slice(&b[k * DENSE_BLOCK..(k + 1) * DENSE_BLOCK]);
        for (xi, wrow) in x.iter().zip(block.iter()) {
            for (a, w) in acc.iter_mut().zip(wrow.iter()) {
                *a += *w * *xi;
            }
        }
        y[k * DENSE_BLOCK..(k + 1) * DENSE_BLOCK].copy_from_slice(&acc);
    }
}

pub(super) fn block_weights<const I: usize, const O: usize, const NB: usize>(
    w: &[[f32; I]; O],
    out: &mut [[[f32; DENSE_BLOCK]; I]; NB],
) {
    for (k, block) in out.iter_mut().enumerate() {
        for (i, row) in block.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = w[k * DENSE_BLOCK + j][i];
            }
        }
    }
}
