//! The reference kernels: the specification every faster kernel reproduces bit for bit.

use super::*;

/// A 2-D convolution, reference loops. `w` is `[co][ci][kw][kh]` flattened; padding is zero.
///
/// # Panics
/// Never for the sizes the types allow: the shape relation is a compile-time assert and `w`'s
/// length is fixed by the type.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_ref<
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
    w: &[[[[f32; KH]; KW]; CI]; CO],
    b: &[f32; CO],
    out: &mut [[[f32; OH]; OW]; CO],
) {
    const { assert!(OW == conv_out(IW, KW, SW, PW) && OH == conv_out(IH, KH, SH, PH)) };
    for co in 0..CO {
        for ow in 0..OW {
            for oh in 0..OH {
                let mut acc = b[co];
                for ci in 0..CI {
                    for kw in 0..KW {
                        let iw = (ow * SW + kw) as isize - PW as isize;
                        if iw < 0 || iw >= IW as isize {
                            continue;
                        }
                        for kh in 0..KH {
                            let ih = (oh * SH + kh) as isize - PH as isize;
                            if ih < 0 || ih >= IH as isize {
                                continue;
                            }
                            acc += w[co][ci][kw][kh] * input[ci][iw as usize][ih as usize];
                        }
                    }
                }
                out[co][ow][oh] = acc;
            }
        }
    }
}

/// `y = W x + b`, reference loop; `w` is `[out][in]`.
pub fn dense_ref<const I: usize, const O: usize>(
    x: &[f32; I],
    w: &[[f32; I]; O],
    b: &[f32; O],
    y: &mut [f32; O],
) {
    for o in 0..O {
        let mut acc = b[o];
        for i in 0..I {
            acc += w[o][i] * x[i];
        }
        y[o] = acc;
    }
}
