//! Reference f32 kernels of the policy network, and the network itself
//! (p2m-reference.md section 6).
//!
//! These are the specification: plain loops in PyTorch's layouts (conv weights
//! `[out][in][kw][kh]` over tensors `[c][w][h]`, linear weights `[out][in]`), summed in a fixed
//! order with no fused multiply-add, so every target produces the same bits. A faster kernel
//! must reproduce them.
//!
//! Approximate functions and their error bounds (tested against f64 in `tests`):
//! - ELU's negative side uses [`expm1_nonpos`], branch-free so it vectorises: relative error
//!   at most [`EXPM1_REL_BOUND`] (worst seen 1.4e-7, near -ln2 / 2) against f64 `e^x - 1`, checked on every f32 of
//!   a dense sweep of [-100, 0], around each switch of its range reduction and in the tail.
//! - LayerNorm uses `libm::sqrtf`, correctly rounded (IEEE), so exact.

use crate::dims::{MAP_H, MAP_W};
use crate::model::{ModelError, ModelKind, ModelView};

/// A shape padded with ones to rank 4.
const fn shape4(s: &[u32]) -> [u32; 4] {
    let mut out = [1u32; 4];
    let mut i = 0;
    while i < s.len() && i < 4 {
        out[i] = s[i];
        i += 1;
    }
    out
}

/// Policy input channels (distance map, elevation flow, azimuth flow).
pub const OBS_C: usize = 3;
/// State values: unit vector to the goal (3), velocity / 5 (3), last action / 10 (3).
pub const STATE_LEN: usize = 9;
/// Action: world-frame acceleration command, m/s^2.
pub const ACTION_LEN: usize = 3;

/// Conv1: 3 -> 4, kernel (5, 3), stride (1, 1), pad (2, 1).
pub const C1: usize = 4;
/// Conv2: 4 -> 16, stride (2, 1).
pub const C2: usize = 16;
/// Conv3: 16 -> 16, stride (2, 2).
pub const C3: usize = 16;
/// Kernel width (azimuth).
pub const KW: usize = 5;
/// Kernel height (elevation).
pub const KH: usize = 3;
/// Padding along azimuth.
pub const PW: usize = 2;
/// Padding along elevation.
pub const PH: usize = 1;

/// Output size of a convolution along one axis.
pub const fn conv_out(input: usize, k: usize, stride: usize, pad: usize) -> usize {
    (input + 2 * pad - k) / stride + 1
}

/// Conv1 output width and height.
pub const W1: usize = conv_out(MAP_W, KW, 1, PW);
/// Conv1 output height.
pub const H1: usize = conv_out(MAP_H, KH, 1, PH);
/// Conv2 output width.
pub const W2: usize = conv_out(W1, KW, 2, PW);
/// Conv2 output height.
pub const H2: usize = conv_out(H1, KH, 1, PH);
/// Conv3 output width.
pub const W3: usize = conv_out(W2, KW, 2, PW);
/// Conv3 output height.
pub const H3: usize = conv_out(H2, KH, 2, PH);
/// Flattened feature length (order c, w, h).
pub const FLAT: usize = C3 * W3 * H3;
/// Encoder output width.
pub const FEAT: usize = 128;
/// MLP width.
pub const HIDDEN: usize = 256;
/// LayerNorm epsilon.
pub const LN_EPS: f32 = 1e-5;
/// LeakyReLU negative slope.
pub const LEAKY_SLOPE: f32 = 0.01;

const _: () = {
    assert!(W1 == 36 && H1 == 6);
    assert!(W2 == 18 && H2 == 6);
    assert!(W3 == 9 && H3 == 3);
    assert!(FLAT == 432, "spec: flatten to 432");
};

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
                let block = |kh_lo: usize, kh_hi: usize| {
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
                };
                // Interior rows with a fixed trip count, which unrolls.
                let acc =
                    if kh_lo == 0 && kh_hi == KH { block(0, KH) } else { block(kh_lo, kh_hi) };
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

fn block_weights<const I: usize, const O: usize, const NB: usize>(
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

/// The policy's weights, in PyTorch's layouts (the names are those of the model file).
#[derive(Clone)]
#[allow(missing_docs)]
pub struct PolicyWeights {
    pub conv1_w: [[[[f32; KH]; KW]; OBS_C]; C1],
    pub conv1_b: [f32; C1],
    pub conv2_w: [[[[f32; KH]; KW]; C1]; C2],
    pub conv2_b: [f32; C2],
    pub conv3_w: [[[[f32; KH]; KW]; C2]; C3],
    pub conv3_b: [f32; C3],
    pub fc_w: [[f32; FLAT]; FEAT],
    pub fc_b: [f32; FEAT],
    pub ln0_g: [f32; FEAT],
    pub ln0_b: [f32; FEAT],
    pub mlp1_w: [[f32; FEAT + STATE_LEN]; HIDDEN],
    pub mlp1_b: [f32; HIDDEN],
    pub ln1_g: [f32; HIDDEN],
    pub ln1_b: [f32; HIDDEN],
    pub mlp2_w: [[f32; HIDDEN]; HIDDEN],
    pub mlp2_b: [f32; HIDDEN],
    pub ln2_g: [f32; HIDDEN],
    pub ln2_b: [f32; HIDDEN],
    pub actor_w: [[f32; HIDDEN]; ACTION_LEN],
    pub actor_b: [f32; ACTION_LEN],
}

impl PolicyWeights {
    /// All zeros (fill before use).
    pub const ZERO: PolicyWeights = PolicyWeights {
        conv1_w: [[[[0.0; KH]; KW]; OBS_C]; C1],
        conv1_b: [0.0; C1],
        conv2_w: [[[[0.0; KH]; KW]; C1]; C2],
        conv2_b: [0.0; C2],
        conv3_w: [[[[0.0; KH]; KW]; C2]; C3],
        conv3_b: [0.0; C3],
        fc_w: [[0.0; FLAT]; FEAT],
        fc_b: [0.0; FEAT],
        ln0_g: [0.0; FEAT],
        ln0_b: [0.0; FEAT],
        mlp1_w: [[0.0; FEAT + STATE_LEN]; HIDDEN],
        mlp1_b: [0.0; HIDDEN],
        ln1_g: [0.0; HIDDEN],
        ln1_b: [0.0; HIDDEN],
        mlp2_w: [[0.0; HIDDEN]; HIDDEN],
        mlp2_b: [0.0; HIDDEN],
        ln2_g: [0.0; HIDDEN],
        ln2_b: [0.0; HIDDEN],
        actor_w: [[0.0; HIDDEN]; ACTION_LEN],
        actor_b: [0.0; ACTION_LEN],
    };

    /// Every tensor as a flat mutable slice, in model-file order (PyTorch names).
    pub fn tensors_mut(&mut self) -> [(&'static str, &mut [f32]); 20] {
        [
            ("conv1.weight", self.conv1_w.as_flattened_mut().as_flattened_mut().as_flattened_mut()),
            ("conv1.bias", &mut self.conv1_b),
            ("conv2.weight", self.conv2_w.as_flattened_mut().as_flattened_mut().as_flattened_mut()),
            ("conv2.bias", &mut self.conv2_b),
            ("conv3.weight", self.conv3_w.as_flattened_mut().as_flattened_mut().as_flattened_mut()),
            ("conv3.bias", &mut self.conv3_b),
            ("fc.weight", self.fc_w.as_flattened_mut()),
            ("fc.bias", &mut self.fc_b),
            ("ln0.weight", &mut self.ln0_g),
            ("ln0.bias", &mut self.ln0_b),
            ("mlp1.weight", self.mlp1_w.as_flattened_mut()),
            ("mlp1.bias", &mut self.mlp1_b),
            ("ln1.weight", &mut self.ln1_g),
            ("ln1.bias", &mut self.ln1_b),
            ("mlp2.weight", self.mlp2_w.as_flattened_mut()),
            ("mlp2.bias", &mut self.mlp2_b),
            ("ln2.weight", &mut self.ln2_g),
            ("ln2.bias", &mut self.ln2_b),
            ("actor.weight", self.actor_w.as_flattened_mut()),
            ("actor.bias", &mut self.actor_b),
        ]
    }

    /// Every tensor's model-file name and shape (PyTorch's), in file order.
    pub const SHAPES: [(&'static str, &'static [u32]); 20] = [
        ("conv1.weight", &[C1 as u32, OBS_C as u32, KW as u32, KH as u32]),
        ("conv1.bias", &[C1 as u32]),
        ("conv2.weight", &[C2 as u32, C1 as u32, KW as u32, KH as u32]),
        ("conv2.bias", &[C2 as u32]),
        ("conv3.weight", &[C3 as u32, C2 as u32, KW as u32, KH as u32]),
        ("conv3.bias", &[C3 as u32]),
        ("fc.weight", &[FEAT as u32, FLAT as u32]),
        ("fc.bias", &[FEAT as u32]),
        ("ln0.weight", &[FEAT as u32]),
        ("ln0.bias", &[FEAT as u32]),
        ("mlp1.weight", &[HIDDEN as u32, (FEAT + STATE_LEN) as u32]),
        ("mlp1.bias", &[HIDDEN as u32]),
        ("ln1.weight", &[HIDDEN as u32]),
        ("ln1.bias", &[HIDDEN as u32]),
        ("mlp2.weight", &[HIDDEN as u32, HIDDEN as u32]),
        ("mlp2.bias", &[HIDDEN as u32]),
        ("ln2.weight", &[HIDDEN as u32]),
        ("ln2.bias", &[HIDDEN as u32]),
        ("actor.weight", &[ACTION_LEN as u32, HIDDEN as u32]),
        ("actor.bias", &[ACTION_LEN as u32]),
    ];

    /// Tensors carried in a policy file but not evaluated at run time (PPO's critic head
    /// and the action log-std); checked when present.
    pub const CARRIED: [(&'static str, &'static [u32]); 3] = [
        ("critic.weight", &[1, HIDDEN as u32]),
        ("critic.bias", &[1]),
        ("log_std", &[ACTION_LEN as u32]),
    ];

    /// Every tensor as a flat slice, in model-file order.
    pub fn tensors(&self) -> [(&'static str, &[f32]); 20] {
        [
            ("conv1.weight", self.conv1_w.as_flattened().as_flattened().as_flattened()),
            ("conv1.bias", &self.conv1_b),
            ("conv2.weight", self.conv2_w.as_flattened().as_flattened().as_flattened()),
            ("conv2.bias", &self.conv2_b),
            ("conv3.weight", self.conv3_w.as_flattened().as_flattened().as_flattened()),
            ("conv3.bias", &self.conv3_b),
            ("fc.weight", self.fc_w.as_flattened()),
            ("fc.bias", &self.fc_b),
            ("ln0.weight", &self.ln0_g),
            ("ln0.bias", &self.ln0_b),
            ("mlp1.weight", self.mlp1_w.as_flattened()),
            ("mlp1.bias", &self.mlp1_b),
            ("ln1.weight", &self.ln1_g),
            ("ln1.bias", &self.ln1_b),
            ("mlp2.weight", self.mlp2_w.as_flattened()),
            ("mlp2.bias", &self.mlp2_b),
            ("ln2.weight", &self.ln2_g),
            ("ln2.bias", &self.ln2_b),
            ("actor.weight", self.actor_w.as_flattened()),
            ("actor.bias", &self.actor_b),
        ]
    }

    /// Bytes of the policy's model file as [`PolicyWeights::encode`] writes it.
    pub const FILE_LEN: usize = {
        let mut len: usize = 0;
        let mut i = 0;
        while i < Self::SHAPES.len() {
            let shape = Self::SHAPES[i].1;
            let mut n = 1;
            let mut d = 0;
            while d < shape.len() {
                n *= shape[d] as usize;
                d += 1;
            }
            len = len.div_ceil(crate::model::TENSOR_ALIGN) * crate::model::TENSOR_ALIGN + 4 * n;
            i += 1;
        }
        let table = crate::model::HEADER_LEN + Self::SHAPES.len() * crate::model::ENTRY_LEN;
        table.div_ceil(crate::model::DATA_ALIGN) * crate::model::DATA_ALIGN
            + len.div_ceil(crate::model::TENSOR_ALIGN) * crate::model::TENSOR_ALIGN
    };

    /// Writes the weights as a core policy model file into `out` (at least
    /// [`Self::FILE_LEN`] bytes); returns its length. No allocation.
    ///
    /// # Errors
    /// [`EncodeError::BufferTooSmall`](crate::model::EncodeError) for a short buffer.
    pub fn encode(&self, out: &mut [u8]) -> Result<usize, crate::model::EncodeError> {
        let t = self.tensors();
        let list: [crate::model::TensorOut<'_>; 20] =
            core::array::from_fn(|i| crate::model::TensorOut {
                name: Self::SHAPES[i].0,
                shape: Self::SHAPES[i].1,
                data: t[i].1.into(),
            });
        crate::model::encode(ModelKind::Policy, &list, out)
    }

    /// Loads the weights from a checked policy file: the kind, every name and shape of
    /// [`Self::SHAPES`] (and of [`Self::CARRIED`] where present), every value finite.
    ///
    /// # Errors
    /// The first problem, as a [`ModelError`]; `self` may then be partly overwritten.
    pub fn load(&mut self, view: &ModelView<'_>) -> Result<(), ModelError> {
        if view.kind() != ModelKind::Policy.code() {
            return Err(ModelError::WrongKind {
                expected: ModelKind::Policy.code(),
                got: view.kind(),
            });
        }
        for (name, shape) in Self::CARRIED {
            if view.find(name).is_some() {
                view.f32_tensor(name, shape4(shape))?;
            }
        }
        for ((name, shape), (_, dst)) in Self::SHAPES.iter().zip(self.tensors_mut()) {
            let t = view.f32_tensor(name, shape4(shape))?;
            for (d, v) in dst.iter_mut().zip(t.f32s()) {
                *d = v;
            }
        }
        Ok(())
    }

    /// Number of parameters evaluated at run time.
    pub const PARAMS: usize = C1 * OBS_C * KW * KH
        + C1
        + C2 * C1 * KW * KH
        + C2
        + C3 * C2 * KW * KH
        + C3
        + FEAT * FLAT
        + 3 * FEAT
        + HIDDEN * (FEAT + STATE_LEN)
        + 3 * HIDDEN
        + HIDDEN * HIDDEN
        + 3 * HIDDEN
        + ACTION_LEN * HIDDEN
        + ACTION_LEN;
}

/// The policy input: `[channel][azimuth 36][elevation 6]`.
pub type Lidar = [[[f32; MAP_H]; MAP_W]; OBS_C];

/// Activations of one forward pass (no allocation; about 6 KiB).
#[derive(Clone)]
pub struct PolicyScratch {
    a1: [[[f32; H1]; W1]; C1],
    a2: [[[f32; H2]; W2]; C2],
    a3: [[[f32; H3]; W3]; C3],
    feat: [f32; FEAT],
    cat: [f32; FEAT + STATE_LEN],
    h1: [f32; HIDDEN],
    h2: [f32; HIDDEN],
}

impl Default for PolicyScratch {
    fn default() -> Self {
        Self::new()
    }
}

impl PolicyScratch {
    /// Zeroed.
    pub const fn new() -> Self {
        PolicyScratch {
            a1: [[[0.0; H1]; W1]; C1],
            a2: [[[0.0; H2]; W2]; C2],
            a3: [[[0.0; H3]; W3]; C3],
            feat: [0.0; FEAT],
            cat: [0.0; FEAT + STATE_LEN],
            h1: [0.0; HIDDEN],
            h2: [0.0; HIDDEN],
        }
    }
}

fn elu3<const C: usize, const W: usize, const H: usize>(a: &mut [[[f32; H]; W]; C]) {
    elu(a.as_flattened_mut().as_flattened_mut());
}

/// The layers after the convolutions, shared by both forward passes: flatten, encoder
/// linear + LayerNorm, concat the state, two LeakyReLU + LayerNorm layers, the actor. Each
/// `dense_*` runs one linear layer (weights and bias from `w` or the caller's layout).
#[allow(clippy::too_many_arguments)]
fn forward_tail(
    w: &PolicyWeights,
    s: &mut PolicyScratch,
    state: &[f32; STATE_LEN],
    dense_fc: impl FnOnce(&[f32; FLAT], &mut [f32; FEAT]),
    dense_mlp1: impl FnOnce(&[f32; FEAT + STATE_LEN], &mut [f32; HIDDEN]),
    dense_mlp2: impl FnOnce(&[f32; HIDDEN], &mut [f32; HIDDEN]),
    dense_actor: impl FnOnce(&[f32; HIDDEN], &mut [f32; ACTION_LEN]),
) -> [f32; ACTION_LEN] {
    let mut flat = [0.0f32; FLAT];
    flat.copy_from_slice(s.a3.as_flattened().as_flattened());
    dense_fc(&flat, &mut s.feat);
    layer_norm(&mut s.feat, &w.ln0_g, &w.ln0_b);
    s.cat[..FEAT].copy_from_slice(&s.feat);
    s.cat[FEAT..].copy_from_slice(state);
    dense_mlp1(&s.cat, &mut s.h1);
    leaky_relu(&mut s.h1);
    layer_norm(&mut s.h1, &w.ln1_g, &w.ln1_b);
    dense_mlp2(&s.h1, &mut s.h2);
    leaky_relu(&mut s.h2);
    layer_norm(&mut s.h2, &w.ln2_g, &w.ln2_b);
    let mut a = [0.0f32; ACTION_LEN];
    dense_actor(&s.h2, &mut a);
    a
}

/// The policy mean: the reference forward pass.
pub fn policy_forward_ref(
    w: &PolicyWeights,
    lidar: &Lidar,
    state: &[f32; STATE_LEN],
    s: &mut PolicyScratch,
) -> [f32; ACTION_LEN] {
    conv2d_ref::<OBS_C, C1, MAP_W, MAP_H, W1, H1, 1, 1>(lidar, &w.conv1_w, &w.conv1_b, &mut s.a1);
    elu3(&mut s.a1);
    conv2d_ref::<C1, C2, W1, H1, W2, H2, 2, 1>(&s.a1, &w.conv2_w, &w.conv2_b, &mut s.a2);
    elu3(&mut s.a2);
    conv2d_ref::<C2, C3, W2, H2, W3, H3, 2, 2>(&s.a2, &w.conv3_w, &w.conv3_b, &mut s.a3);
    elu3(&mut s.a3);
    forward_tail(
        w,
        s,
        state,
        |x, y| dense_ref(x, &w.fc_w, &w.fc_b, y),
        |x, y| dense_ref(x, &w.mlp1_w, &w.mlp1_b, y),
        |x, y| dense_ref(x, &w.mlp2_w, &w.mlp2_b, y),
        |x, y| dense_ref(x, &w.actor_w, &w.actor_b, y),
    )
}

fn transpose<const I: usize, const O: usize>(w: &[[f32; I]; O], t: &mut [[f32; O]; I]) {
    for o in 0..O {
        for i in 0..I {
            t[i][o] = w[o][i];
        }
    }
}

/// The policy prepared for fast inference: dense weights transposed once, kernels that give
/// the reference's bits ([`policy_forward_ref`]) several times faster.
#[derive(Clone)]
pub struct Policy {
    w: PolicyWeights,
    conv1_t: [[[[f32; C1]; KH]; KW]; OBS_C],
    conv2_t: [[[[f32; C2]; KH]; KW]; C1],
    conv3_t: [[[[f32; C3]; KH]; KW]; C2],
    fc_t: [[[f32; DENSE_BLOCK]; FLAT]; FEAT / DENSE_BLOCK],
    mlp1_t: [[[f32; DENSE_BLOCK]; FEAT + STATE_LEN]; HIDDEN / DENSE_BLOCK],
    mlp2_t: [[[f32; DENSE_BLOCK]; HIDDEN]; HIDDEN / DENSE_BLOCK],
    actor_t: [[f32; ACTION_LEN]; HIDDEN],
    s: PolicyScratch,
}

impl Policy {
    /// Prepares `w` (about 1.3 MB: keep it in a `static` or a `Box`).
    pub fn prepare(w: &PolicyWeights, out: &mut Policy) {
        out.w = w.clone();
        out.transpose_all();
    }

    /// Loads the weights of a checked policy file in place (see [`PolicyWeights::load`])
    /// and prepares them, without a second copy of the weights.
    ///
    /// # Errors
    /// The first problem, as a [`ModelError`]; the policy must not be used then.
    pub fn load(&mut self, view: &ModelView<'_>) -> Result<(), ModelError> {
        self.w.load(view)?;
        self.transpose_all();
        Ok(())
    }

    fn transpose_all(&mut self) {
        let w = &self.w;
        conv_weights_t(&w.conv1_w, &mut self.conv1_t);
        conv_weights_t(&w.conv2_w, &mut self.conv2_t);
        conv_weights_t(&w.conv3_w, &mut self.conv3_t);
        block_weights(&w.fc_w, &mut self.fc_t);
        block_weights(&w.mlp1_w, &mut self.mlp1_t);
        block_weights(&w.mlp2_w, &mut self.mlp2_t);
        transpose(&w.actor_w, &mut self.actor_t);
    }

    /// All zeros, to be filled by [`Policy::prepare`].
    pub const ZERO: Policy = Policy {
        w: PolicyWeights::ZERO,
        conv1_t: [[[[0.0; C1]; KH]; KW]; OBS_C],
        conv2_t: [[[[0.0; C2]; KH]; KW]; C1],
        conv3_t: [[[[0.0; C3]; KH]; KW]; C2],
        fc_t: [[[0.0; DENSE_BLOCK]; FLAT]; FEAT / DENSE_BLOCK],
        mlp1_t: [[[0.0; DENSE_BLOCK]; FEAT + STATE_LEN]; HIDDEN / DENSE_BLOCK],
        mlp2_t: [[[0.0; DENSE_BLOCK]; HIDDEN]; HIDDEN / DENSE_BLOCK],
        actor_t: [[0.0; ACTION_LEN]; HIDDEN],
        s: PolicyScratch::new(),
    };

    /// The policy mean for one observation; the same bits as [`policy_forward_ref`].
    pub fn forward(&mut self, lidar: &Lidar, state: &[f32; STATE_LEN]) -> [f32; ACTION_LEN] {
        let (w, s) = (&self.w, &mut self.s);
        conv2d_co::<OBS_C, C1, MAP_W, MAP_H, W1, H1, 1, 1>(
            lidar,
            &self.conv1_t,
            &w.conv1_b,
            &mut s.a1,
        );
        elu3(&mut s.a1);
        conv2d_co::<C1, C2, W1, H1, W2, H2, 2, 1>(&s.a1, &self.conv2_t, &w.conv2_b, &mut s.a2);
        elu3(&mut s.a2);
        conv2d_co::<C2, C3, W2, H2, W3, H3, 2, 2>(&s.a2, &self.conv3_t, &w.conv3_b, &mut s.a3);
        elu3(&mut s.a3);
        forward_tail(
            w,
            s,
            state,
            |x, y| dense_blocked(x, &self.fc_t, &w.fc_b, y),
            |x, y| dense_blocked(x, &self.mlp1_t, &w.mlp1_b, y),
            |x, y| dense_blocked(x, &self.mlp2_t, &w.mlp2_b, y),
            |x, y| dense_t(x, &self.actor_t, &w.actor_b, y),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::boxed::Box;

    fn seeded(seed: u64) -> impl FnMut() -> f32 {
        let mut s = seed | 1;
        move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.4
        }
    }

    /// The fast kernels give the reference's bits: every layer shape of the network, odd
    /// shapes, and whole forward passes.
    #[test]
    fn fast_kernels_are_bit_identical_to_the_reference() {
        let mut r = seeded(7);
        let mut input = [[[0.0f32; 6]; 36]; 3];
        input.as_flattened_mut().as_flattened_mut().iter_mut().for_each(|v| *v = r());
        let mut w = [[[[0.0f32; KH]; KW]; 3]; 5];
        w.as_flattened_mut()
            .as_flattened_mut()
            .as_flattened_mut()
            .iter_mut()
            .for_each(|v| *v = r());
        let b = [0.1, -0.2, 0.3, 0.0, 1.0];
        let (mut a, mut c) = ([[[0.0f32; 3]; 18]; 5], [[[0.0f32; 3]; 18]; 5]);
        let mut wt = [[[[0.0f32; 5]; KH]; KW]; 3];
        conv_weights_t(&w, &mut wt);
        conv2d_ref::<3, 5, 36, 6, 18, 3, 2, 2>(&input, &w, &b, &mut a);
        conv2d_co::<3, 5, 36, 6, 18, 3, 2, 2>(&input, &wt, &b, &mut c);
        assert_eq!(a, c);
        let (mut a, mut c) = ([[[0.0f32; 6]; 36]; 5], [[[0.0f32; 6]; 36]; 5]);
        conv2d_ref::<3, 5, 36, 6, 36, 6, 1, 1>(&input, &w, &b, &mut a);
        conv2d_co::<3, 5, 36, 6, 36, 6, 1, 1>(&input, &wt, &b, &mut c);
        assert_eq!(a, c);

        let pw = random_weights(7);
        let mut p = Box::new(Policy::ZERO);
        Policy::prepare(&pw, &mut p);
        let mut s = Box::new(PolicyScratch::new());
        for _ in 0..50 {
            let mut obs: Lidar = [[[0.0; 6]; 36]; 3];
            obs.as_flattened_mut().as_flattened_mut().iter_mut().for_each(|v| *v = 2.5 * r());
            let st: [f32; STATE_LEN] = core::array::from_fn(|_| 4.0 * r());
            let want = policy_forward_ref(&pw, &obs, &st, &mut s);
            let got = p.forward(&obs, &st);
            assert_eq!(got.map(f32::to_bits), want.map(f32::to_bits));
        }
    }

    fn random_weights(seed: u64) -> Box<PolicyWeights> {
        let mut r = seeded(seed);
        let mut pw = Box::new(PolicyWeights::ZERO);
        for (name, t) in pw.tensors_mut() {
            let gain = name.starts_with("ln") && name.ends_with("weight");
            t.iter_mut().for_each(|v| *v = if gain { 1.0 + r() } else { r() });
        }
        pw
    }

    fn encode_policy(
        w: &PolicyWeights,
        extra: &[crate::model::TensorOut<'_>],
    ) -> std::vec::Vec<u8> {
        use crate::model::{encode, encoded_len, TensorOut};
        let mut list: std::vec::Vec<TensorOut<'_>> = PolicyWeights::SHAPES
            .iter()
            .zip(w.tensors())
            .map(|((name, shape), (_, data))| TensorOut { name, shape, data: data.into() })
            .collect();
        list.extend_from_slice(extra);
        let mut buf = std::vec![0u8; encoded_len(&list)];
        let n = encode(ModelKind::Policy, &list, &mut buf).unwrap();
        assert_eq!(n, buf.len());
        buf
    }

    #[test]
    fn model_file_round_trips() {
        let w = random_weights(11);
        let critic = [0.5f32; HIDDEN];
        let extra = [crate::model::TensorOut {
            name: "critic.weight",
            shape: &[1, HIDDEN as u32],
            data: (&critic[..]).into(),
        }];
        let bytes = encode_policy(&w, &extra);
        let view = ModelView::parse(&bytes).unwrap();
        assert_eq!(view.len(), 21);
        let mut back = Box::new(PolicyWeights::ZERO);
        back.load(&view).unwrap();
        for ((_, a), (_, b)) in w.tensors().iter().zip(back.tensors()) {
            assert_eq!(*a, b);
        }
    }

    #[test]
    fn damaged_model_files_are_refused_with_typed_errors() {
        use crate::model::ModelError as E;
        let w = random_weights(12);
        let good = encode_policy(&w, &[]);
        let mut out = Box::new(PolicyWeights::ZERO);
        let load =
            |b: &[u8], out: &mut PolicyWeights| ModelView::parse(b).and_then(|v| out.load(&v));
        // Truncated at many lengths, including inside the header and the table.
        for cut in (0..good.len()).step_by(997).chain([0, 7, 63, 64, 100, good.len() - 1]) {
            match load(&good[..cut], &mut out) {
                Err(E::Truncated { .. }) => {}
                other => panic!("cut at {cut}: {other:?}"),
            }
        }
        // Any single flipped bit is caught (by the checksum, or before it).
        for (k, pos) in (0..good.len()).step_by(331).enumerate() {
            let mut b = good.clone();
            b[pos] ^= 1 << (k % 8);
            assert!(load(&b, &mut out).is_err(), "flip at {pos} accepted");
        }
        let mut b = good.clone();
        b[8] = 2;
        assert_eq!(load(&b, &mut out), Err(E::UnsupportedVersion { got: 2 }));
        let mut b = good.clone();
        b[0] = b'Q';
        assert_eq!(load(&b, &mut out), Err(E::BadMagic));
        // Wrong shape: a user's checkpoint with an 8-channel first conv.
        let mut wrong = std::vec::Vec::new();
        for ((name, shape), (_, data)) in PolicyWeights::SHAPES.iter().zip(w.tensors()) {
            wrong.push((name, if *name == "conv1.bias" { &[2u32, 2][..] } else { *shape }, data));
        }
        let list: std::vec::Vec<_> = wrong
            .iter()
            .map(|(n, s, d)| crate::model::TensorOut { name: n, shape: s, data: (*d).into() })
            .collect();
        let mut buf = std::vec![0u8; crate::model::encoded_len(&list)];
        crate::model::encode(ModelKind::Policy, &list, &mut buf).unwrap();
        assert_eq!(
            load(&buf, &mut out),
            Err(E::WrongShape { name: "conv1.bias", expected: [4, 1, 1, 1], got: [2, 2, 1, 1] })
        );
        // A NaN weight.
        let mut nan = w.clone();
        nan.mlp2_w[3][7] = f32::NAN;
        assert_eq!(
            load(&encode_policy(&nan, &[]), &mut out),
            Err(E::NonFinite { name: "mlp2.weight", index: 3 * HIDDEN + 7 })
        );
        // A missing tensor.
        let list: std::vec::Vec<_> = PolicyWeights::SHAPES
            .iter()
            .zip(w.tensors())
            .filter(|((n, _), _)| *n != "ln2.bias")
            .map(|((name, shape), (_, data))| crate::model::TensorOut {
                name,
                shape,
                data: data.into(),
            })
            .collect();
        let mut buf = std::vec![0u8; crate::model::encoded_len(&list)];
        crate::model::encode(ModelKind::Policy, &list, &mut buf).unwrap();
        assert_eq!(load(&buf, &mut out), Err(E::MissingTensor("ln2.bias")));
        // A carried tensor of the wrong shape.
        let bad_std = [0.0f32; 4];
        let extra =
            [crate::model::TensorOut { name: "log_std", shape: &[4], data: (&bad_std[..]).into() }];
        assert!(matches!(
            load(&encode_policy(&w, &extra), &mut out),
            Err(E::WrongShape { name: "log_std", .. })
        ));
    }

    #[test]
    fn shapes_and_parameter_count_match_the_spec() {
        // ml-stack.md counts 163 868 parameters for the actor and critic heads (log-std
        // not included); the run-time path is that minus the critic head (256 + 1).
        assert_eq!(PolicyWeights::PARAMS + HIDDEN + 1, 163_868);
    }

    fn expm1_rel_error(x: f32) -> f64 {
        let got = expm1_nonpos(x) as f64;
        let want = libm::expm1(x as f64);
        if want != 0.0 {
            ((got - want) / want).abs()
        } else {
            got.abs()
        }
    }

    #[test]
    fn elu_error_bound_against_f64() {
        // A dense sweep of [-100, 0], then every f32 within 64 steps of each switch of the
        // range reduction ((k + 1/2) ln 2), of 0 (tiny and subnormal values) and of the
        // clamp at -88.
        let mut worst = (0.0f64, 0.0f32);
        let mut check = |x: f32| {
            let e = expm1_rel_error(x);
            if e > worst.0 {
                worst = (e, x);
            }
        };
        for i in 0..=1_000_000 {
            check(-100.0 * i as f32 / 1_000_000.0);
        }
        let mut edges: std::vec::Vec<f32> = (0..130)
            .map(|k| -((k as f64 + 0.5) * core::f64::consts::LN_2) as f32)
            .chain([-0.0f32, -88.0, -f32::MIN_POSITIVE, -1e-30])
            .collect();
        edges.push(-f32::from_bits(1));
        for e in edges {
            let mut x = e;
            for _ in 0..64 {
                check(x);
                x = f32::from_bits(x.to_bits() + 1).max(-1e9); // one step away from 0
            }
            let mut x = e;
            for _ in 0..64 {
                check(x);
                x = if x == 0.0 { -f32::from_bits(1) } else { f32::from_bits(x.to_bits() - 1) };
            }
        }
        assert!(
            worst.0 <= EXPM1_REL_BOUND,
            "expm1_nonpos relative error {} at {}",
            worst.0,
            worst.1
        );
        // The tail is -1, the nearest f32 to e^x - 1 there.
        assert_eq!(expm1_nonpos(-200.0), -1.0);
        assert_eq!(expm1_nonpos(f32::NEG_INFINITY), -1.0);
        // Positive side: identity, exact; NaN stays NaN.
        let mut v = [0.5f32, 3.0, 1e-30, f32::NAN];
        elu(&mut v);
        assert_eq!(v[..3], [0.5, 3.0, 1e-30]);
        assert!(v[3].is_nan());
        // The bound is not loose by orders of magnitude: some input comes within 4x of it.
        assert!(worst.0 > EXPM1_REL_BOUND / 4.0, "bound {EXPM1_REL_BOUND} vs worst {}", worst.0);
    }

    #[test]
    fn layer_norm_normalises() {
        let mut x = [1.0f32, 2.0, 3.0, 4.0];
        layer_norm(&mut x, &[1.0; 4], &[0.0; 4]);
        let mean: f32 = x.iter().sum::<f32>() / 4.0;
        let var: f32 = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / 4.0;
        assert!(mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-4, "{mean} {var}");
    }

    #[test]
    fn conv_matches_a_hand_computed_value() {
        // One input channel of ones, one output, all-ones kernel: an interior output sums
        // the 15 taps, a corner output only the 3 x 2 in-frame ones.
        let input = [[[1.0f32; 6]; 36]; 1];
        let w = [[[[1.0f32; KH]; KW]; 1]; 1];
        let mut out = [[[0.0f32; 6]; 36]; 1];
        conv2d_ref::<1, 1, 36, 6, 36, 6, 1, 1>(&input, &w, &[0.5], &mut out);
        assert_eq!(out[0][10][3], 15.5);
        assert_eq!(out[0][0][0], 6.5);
    }
}
