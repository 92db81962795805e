//! The flow network on the training side (tch): the float model with quantisation-aware
//! training, its export to the core's int8 model, and an integer forward pass that computes
//! exactly the core kernels' integers (`p2m_core::qflow`, `p2m_core::qnn`).
//!
//! Quantisation (see `p2m_core::qnn`): weights int8 per output channel, symmetric; every
//! activation int8, symmetric, with a scale fixed at the end of the float phase from a
//! running maximum; the input is the grey value itself (scale 1/255 on g/255). The 1x1 layer
//! reads the correlation and the features as one integer vector: its feature weights are
//! quantised as `w * s_f / s_c` so both halves share the correlation's scale.
//!
//! d3 has two outputs (the paper's optical flow) or three (range flow: the third is the
//! change of range over the pair, metres), as [`FlowNet::new`] is asked.

use p2m_core::dims::{FRAME_H, FRAME_W, MAP_H, MAP_W, STACK};
use p2m_core::qflow::{QFlowWeights, CORR, DEC, ENC, OUT_FLOW, OUT_RANGE, QH, QW, R_AZ, R_EL};
use p2m_core::qnn::Requant;
use tch::nn::{self, Init};
use tch::{Kind, Tensor};

/// Quantisation points, in order: e1, e2, e3 (features), correlation, d1, d2.
pub const POINTS: usize = 6;

/// The float network and its activation scales.
pub struct FlowNet {
    /// The parameters.
    pub vs: nn::VarStore,
    w: Vec<(Tensor, Tensor)>,
    /// d3's range-change row (weights, bias), in a range-flow network.
    range_row: Option<(Tensor, Tensor)>,
    /// Running maxima of each quantisation point's activation.
    pub amax: [f64; POINTS],
    /// Fake-quantise (weights and activations) in the forward pass; the scales are frozen.
    pub qat: bool,
    resize: Tensor,
    outputs: usize,
}

/// Layer shapes `(out, in, k)`; d3's out is the network's outputs.
const LAYERS: [(i64, i64, i64); 6] = [
    (ENC as i64, STACK as i64, 3),
    (ENC as i64, ENC as i64, 3),
    (ENC as i64, ENC as i64, 3),
    (DEC as i64, (CORR + ENC) as i64, 1),
    (DEC as i64, DEC as i64, 3),
    (OUT_FLOW as i64, DEC as i64, 3),
];

/// The core's 48 x 8 -> 36 x 6 bilinear map as a `[384, 216]` matrix.
fn resize_matrix() -> Tensor {
    Tensor::from_slice(&p2m_tract::flow::resize_matrix_t())
        .view([(QW * QH) as i64, (MAP_W * MAP_H) as i64])
}

/// Pads azimuth (dim 2) circularly and elevation (dim 3) with zeros, by one.
fn pad(x: &Tensor) -> Tensor {
    let w = x.size()[2];
    let x = Tensor::cat(&[x.narrow(2, w - 1, 1), x.shallow_clone(), x.narrow(2, 0, 1)], 2);
    x.constant_pad_nd([1, 1, 0, 0])
}

/// Straight-through fake quantisation to `lo..=hi` steps of `scale`.
fn fq(x: &Tensor, scale: f64, lo: f64, hi: f64) -> Tensor {
    let q = (x / scale).round().clamp(lo, hi) * scale;
    x + (q - x).detach()
}

/// Per-output-channel weight scale: max |w| / 127 (at least a tiny positive value).
fn weight_scale(w: &Tensor) -> Tensor {
    let n = w.size()[0];
    w.abs().view([n, -1]).amax([1], false).clamp_min(1e-8) / 127.0
}

fn fq_weight(w: &Tensor) -> Tensor {
    let n = w.size()[0];
    let s = weight_scale(w).detach().view([n, 1, 1, 1]);
    let q = (w / &s).round().clamp(-127.0, 127.0) * &s;
    w + (q - w).detach()
}

/// The correlation of `f0` with `f1` over the core's displacements, summed in `kind`:
/// `[N, 99, 48, 8]`.
fn correlate(f0: &Tensor, f1: &Tensor, kind: Kind) -> Tensor {
    let f1p = f1.constant_pad_nd([R_EL as i64, R_EL as i64, 0, 0]);
    let mut out = Vec::with_capacity(CORR);
    for da in -(R_AZ as i64)..=(R_AZ as i64) {
        let r = f1p.roll([-da], [2]);
        for de in 0..(2 * R_EL + 1) as i64 {
            out.push((f0 * r.narrow(3, de, QH as i64)).sum_dim_intlist(1, false, kind));
        }
    }
    Tensor::stack(&out, 1)
}

impl FlowNet {
    /// A new network of the paper's form (two outputs), initialised from `seed`.
    pub fn new(seed: i64) -> Self {
        Self::with_outputs(seed, false)
    }

    /// A new network, initialised from `seed`, with the range-change output if `range`.
    /// The range output's weights are drawn after every other parameter, so a paper-form
    /// and a range-flow network of one seed start from the same flow weights.
    pub fn with_outputs(seed: i64, range: bool) -> Self {
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let root = vs.root();
        let w: Vec<(Tensor, Tensor)> = LAYERS
            .iter()
            .enumerate()
            .map(|(i, &(o, c, k))| {
                let fan_in = (c * k * k) as f64;
                let std = (2.0 / fan_in).sqrt();
                let w = root.var(
                    &format!("l{i}_w"),
                    &[o, c, k, k],
                    Init::Randn { mean: 0.0, stdev: std },
                );
                let b = root.var(&format!("l{i}_b"), &[o], Init::Const(0.0));
                (w, b)
            })
            .collect();
        let range_row = range.then(|| {
            let (_, c, k) = LAYERS[5];
            let std = (2.0 / (c * k * k) as f64).sqrt();
            let wr = root.var("l5r_w", &[1, c, k, k], Init::Randn { mean: 0.0, stdev: std });
            (wr, root.var("l5r_b", &[1], Init::Const(0.0)))
        });
        let outputs = if range { OUT_RANGE } else { OUT_FLOW };
        FlowNet {
            vs,
            w,
            range_row,
            amax: [0.0; POINTS],
            qat: false,
            resize: resize_matrix(),
            outputs,
        }
    }

    /// Layer `i`'s weights and biases; d3's with the range row after the flow rows.
    fn layer(&self, i: usize) -> (Tensor, Tensor) {
        let (w, b) = &self.w[i];
        match (&self.range_row, i) {
            (Some((wr, br)), 5) => (Tensor::cat(&[w, wr], 0), Tensor::cat(&[b, br], 0)),
            _ => (w.shallow_clone(), b.shallow_clone()),
        }
    }

    /// d3's outputs: 2, or 3 with range flow.
    pub fn outputs(&self) -> usize {
        self.outputs
    }

    fn scale(&self, i: usize) -> f64 {
        (self.amax[i] / 127.0).max(1e-8)
    }

    fn point(&mut self, i: usize, x: Tensor, relu: bool, train: bool) -> Tensor {
        if train && !self.qat {
            let m = f64::try_from(x.abs().max().detach()).unwrap_or(0.0);
            self.amax[i] = if self.amax[i] == 0.0 { m } else { 0.99 * self.amax[i] + 0.01 * m };
        }
        if self.qat {
            fq(&x, self.scale(i), if relu { 0.0 } else { -128.0 }, 127.0)
        } else {
            x
        }
    }

    fn conv(&self, i: usize, x: &Tensor, stride: i64) -> Tensor {
        let (w, b) = self.layer(i);
        let w = if self.qat { fq_weight(&w) } else { w };
        let x = if LAYERS[i].2 == 3 { pad(x) } else { x.shallow_clone() };
        x.conv2d(&w, Some(&b), [stride, stride], [0, 0], [1, 1], 1)
    }

    fn encode(&mut self, s: &Tensor, train: bool) -> Tensor {
        let x = self.conv(0, s, 2).relu();
        let x = self.point(0, x, true, train);
        let x = self.conv(1, &x, 1).relu();
        let x = self.point(1, x, true, train);
        let x = self.conv(2, &x, 1);
        self.point(2, x, false, train)
    }

    /// Flow at 36 x 6 `[N, C, 36, 6]` (96 x 16 pixels; with range flow, C = 3, channel 2
    /// the change of range in metres) from two stacks `[N, 3, 96, 16]` of grey values
    /// divided by 255.
    pub fn forward(&mut self, s0: &Tensor, s1: &Tensor, train: bool) -> Tensor {
        let f0 = self.encode(s0, train);
        let f1 = self.encode(s1, train);
        let c = correlate(&f0, &f1, Kind::Float);
        let c = self.point(3, c, false, train);
        let x = Tensor::cat(&[c, f0], 1);
        let x = if self.qat {
            // The feature half of d1's weights is quantised in the correlation's units.
            let r = self.scale(2) / self.scale(3);
            let (w, b) = &self.w[3];
            let wc = w.narrow(1, 0, CORR as i64);
            let wf = w.narrow(1, CORR as i64, ENC as i64) * r;
            let wq = fq_weight(&Tensor::cat(&[wc, wf], 1));
            let wq = Tensor::cat(
                &[wq.narrow(1, 0, CORR as i64), wq.narrow(1, CORR as i64, ENC as i64) / r],
                1,
            );
            x.conv2d(&wq, Some(b), [1, 1], [0, 0], [1, 1], 1)
        } else {
            self.conv(3, &x, 1)
        }
        .relu();
        let x = self.point(4, x, true, train);
        let x = self.conv(4, &x, 1).relu();
        let x = self.point(5, x, true, train);
        let flow = self.conv(5, &x, 1); // [N, C, 48, 8]
        let (n, c) = (flow.size()[0], self.outputs as i64);
        flow.view([n * c, (QW * QH) as i64]).matmul(&self.resize).view([
            n,
            c,
            MAP_W as i64,
            MAP_H as i64,
        ])
    }

    /// The float weights (as trained; no quantisation) for the ONNX export.
    pub fn float_weights(&self) -> p2m_tract::flow::FlowFloat {
        let layer = |i: usize| {
            let (w, b) = self.layer(i);
            let f = |t: &Tensor| {
                Vec::<f32>::try_from(t.detach().to_kind(Kind::Float).flatten(0, -1))
                    .unwrap_or_default()
            };
            p2m_tract::flow::FloatLayer { w: f(&w), b: f(&b) }
        };
        p2m_tract::flow::FlowFloat { layers: core::array::from_fn(layer) }
    }

    /// The core's int8 network from the weights and the frozen scales.
    ///
    /// # Errors
    /// A multiplier that does not fit the kernels (a scale is degenerate).
    pub fn export(&self) -> Result<Box<QFlowWeights>, String> {
        let mut q = Box::new(QFlowWeights::ZERO);
        q.range_flow = self.outputs == OUT_RANGE;
        let s_in = [1.0 / 255.0, self.scale(0), self.scale(1), 0.0, self.scale(3), self.scale(4)];
        let s_out =
            [self.scale(0), self.scale(1), self.scale(2), 0.0, self.scale(4), self.scale(5)];
        let weights = |i: usize, rescale_f0: Option<f64>| -> (Vec<i8>, Vec<f64>, Vec<f32>) {
            let (w, b) = self.layer(i);
            let mut w = w.detach().to_kind(Kind::Double);
            if let Some(r) = rescale_f0 {
                let wc = w.narrow(1, 0, CORR as i64);
                let wf = w.narrow(1, CORR as i64, ENC as i64) * r;
                w = Tensor::cat(&[wc, wf], 1);
            }
            let n = w.size()[0];
            let s = weight_scale(&w);
            let wi = (&w / s.view([n, 1, 1, 1])).round().clamp(-127.0, 127.0).to_kind(Kind::Int8);
            let wi: Vec<i8> = Vec::try_from(wi.flatten(0, -1)).unwrap_or_default();
            let s: Vec<f64> = Vec::try_from(s).unwrap_or_default();
            let b: Vec<f32> = Vec::try_from(b.detach().to_kind(Kind::Float)).unwrap_or_default();
            (wi, s, b)
        };
        fn rq<const C: usize>(
            sw: &[f64],
            b: &[f32],
            s_in: f64,
            s_out: f64,
        ) -> Result<Requant<C>, String> {
            let mut r = Requant::<C>::ZERO;
            for c in 0..C {
                let acc_scale = s_in * sw[c];
                r.bias[c] = (f64::from(b[c]) / acc_scale).round() as i32;
                let (m0, sh) = quantize_multiplier(acc_scale / s_out)?;
                r.m0[c] = m0;
                r.shift[c] = sh;
            }
            Ok(r)
        }
        let (w, s, b) = weights(0, None);
        fill(q.e1_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(), &w);
        q.e1 = rq(&s, &b, s_in[0], s_out[0])?;
        let (w, s, b) = weights(1, None);
        fill(q.e2_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(), &w);
        q.e2 = rq(&s, &b, s_in[1], s_out[1])?;
        let (w, s, b) = weights(2, None);
        fill(q.e3_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(), &w);
        q.e3 = rq(&s, &b, s_in[2], s_out[2])?;
        let sf = self.scale(2);
        let (m0, sh) = quantize_multiplier(sf * sf / self.scale(3))?;
        q.corr_m0 = m0;
        q.corr_shift = sh;
        let (w, s, b) = weights(3, Some(sf / self.scale(3)));
        let k = CORR + ENC;
        for co in 0..DEC {
            q.d1_wc[co].copy_from_slice(&w[co * k..co * k + CORR]);
            q.d1_wf[co].copy_from_slice(&w[co * k + CORR..(co + 1) * k]);
        }
        q.d1 = rq(&s, &b, self.scale(3), s_out[4])?;
        let (w, s, b) = weights(4, None);
        fill(q.d2_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(), &w);
        q.d2 = rq(&s, &b, s_in[5], s_out[5])?;
        let (w, s, b) = weights(5, None);
        let n = self.outputs;
        fill(q.d3_w[..n].as_flattened_mut().as_flattened_mut().as_flattened_mut(), &w);
        let s_d2 = self.scale(5);
        for c in 0..n {
            q.d3_b[c] = (f64::from(b[c]) / (s_d2 * s[c])).round() as i32;
            q.out_scale[c] = (s_d2 * s[c]) as f32;
        }
        Ok(q)
    }
}

fn fill(dst: &mut [i8], src: &[i8]) {
    dst.copy_from_slice(&src[..dst.len()]);
}

/// TFLite's `QuantizeMultiplier` for `0 < m < 1`: `m = m0 2^-31 2^-shift`, `m0` in
/// `[2^30, 2^31)`.
///
/// # Errors
/// `m` outside `(2^-32, 1)`.
pub fn quantize_multiplier(m: f64) -> Result<(i32, u8), String> {
    if !(m.is_finite() && m > 0.0 && m < 1.0) {
        return Err(format!("multiplier {m} outside (0, 1)"));
    }
    let mut shift = 0i32;
    let mut f = m;
    while f < 0.5 {
        f *= 2.0;
        shift += 1;
    }
    let mut m0 = (f * f64::from(1u32 << 31)).round() as i64;
    if m0 == 1i64 << 31 {
        m0 /= 2;
        shift -= 1;
    }
    if !(0..=31).contains(&shift) {
        return Err(format!("multiplier {m} needs a shift of {shift}"));
    }
    Ok((m0 as i32, shift as u8))
}

/// Tensors of stacks `[N, 3, 96, 16]` from flat `[frame][azimuth][elevation]` bytes.
pub fn stacks(bytes: &[u8], n: usize) -> Tensor {
    Tensor::from_slice(bytes).view([n as i64, STACK as i64, FRAME_W as i64, FRAME_H as i64])
}

/// The core's integers, computed on the training side: the int8 network of `q` on stacks
/// `[N, 3, 96, 16]` (u8), returning d3's int32 accumulators `[N, C, 48, 8]` (C the model's
/// outputs) as i64. The
/// convolutions run in f64 on integer values (exact: every sum is far below 2^53), the
/// requantisation in i64 exactly as `p2m_core::qnn`.
pub fn forward_int(q: &QFlowWeights, s0: &Tensor, s1: &Tensor) -> Tensor {
    let t4 = |v: &[i8], s: [i64; 4]| Tensor::from_slice(v).to_kind(Kind::Double).view(s);
    let e1w =
        t4(q.e1_w.as_flattened().as_flattened().as_flattened(), [ENC as i64, STACK as i64, 3, 3]);
    let e2w =
        t4(q.e2_w.as_flattened().as_flattened().as_flattened(), [ENC as i64, ENC as i64, 3, 3]);
    let e3w =
        t4(q.e3_w.as_flattened().as_flattened().as_flattened(), [ENC as i64, ENC as i64, 3, 3]);
    let conv = |x: &Tensor, w: &Tensor, stride: i64| {
        pad(x).conv2d::<Tensor>(w, None, [stride, stride], [0, 0], [1, 1], 1)
    };
    let enc = |s: &Tensor| {
        let x = s.to_kind(Kind::Double);
        let x = requant_t(&conv(&x, &e1w, 2), &q.e1, true);
        let x = requant_t(&conv(&x, &e2w, 1), &q.e2, true);
        requant_t(&conv(&x, &e3w, 1), &q.e3, false)
    };
    let f0 = enc(s0);
    let f1 = enc(s1);
    let corr = correlate(&f0, &f1, Kind::Double);
    let one = Requant::<1> { bias: [0], m0: [q.corr_m0], shift: [q.corr_shift] };
    let n = corr.size()[0];
    let corr = requant_t(&corr.view([n * CORR as i64, 1, QW as i64, QH as i64]), &one, false)
        .view([n, CORR as i64, QW as i64, QH as i64]);
    let mut d1 = vec![0i8; DEC * (CORR + ENC)];
    for co in 0..DEC {
        d1[co * (CORR + ENC)..co * (CORR + ENC) + CORR].copy_from_slice(&q.d1_wc[co]);
        d1[co * (CORR + ENC) + CORR..(co + 1) * (CORR + ENC)].copy_from_slice(&q.d1_wf[co]);
    }
    let d1w = t4(&d1, [DEC as i64, (CORR + ENC) as i64, 1, 1]);
    let x = Tensor::cat(&[corr, f0], 1).conv2d::<Tensor>(&d1w, None, [1, 1], [0, 0], [1, 1], 1);
    let x = requant_t(&x, &q.d1, true);
    let d2w =
        t4(q.d2_w.as_flattened().as_flattened().as_flattened(), [DEC as i64, DEC as i64, 3, 3]);
    let x = requant_t(&conv(&x, &d2w, 1), &q.d2, true);
    let n = q.outputs();
    let d3w =
        t4(q.d3_w[..n].as_flattened().as_flattened().as_flattened(), [n as i64, DEC as i64, 3, 3]);
    let b = Tensor::from_slice(&q.d3_b[..n]).to_kind(Kind::Int64).view([1, n as i64, 1, 1]);
    conv(&x, &d3w, 1).round().to_kind(Kind::Int64) + b
}

/// `p2m_core::qnn::requantize` and the int8 clamp on integer-valued f64 accumulators
/// `[N, C, W, H]` (bias added here), in i64; returns f64 integer values.
fn requant_t<const C: usize>(acc: &Tensor, r: &Requant<C>, relu: bool) -> Tensor {
    let c = |v: Vec<i64>| Tensor::from_slice(&v).view([1, C as i64, 1, 1]);
    let bias = c(r.bias.iter().map(|&x| i64::from(x)).collect());
    let m0 = c(r.m0.iter().map(|&x| i64::from(x)).collect());
    let shift = c(r.shift.iter().map(|&x| i64::from(x)).collect());
    // The accumulator as i32 arithmetic would hold it (every sum here fits).
    let a = acc.round().to_kind(Kind::Int64) + bias;
    let ab = &a * &m0;
    let nudge = ab.ge(0).to_kind(Kind::Int64) * (1i64 << 30)
        + ab.lt(0).to_kind(Kind::Int64) * (1 - (1i64 << 30));
    let high = (ab + nudge).g_div_scalar_mode(1i64 << 31, "trunc");
    let one = Tensor::ones_like(&shift);
    let mask = (one.bitwise_left_shift(&shift)) - 1;
    let remainder = high.bitwise_and_tensor(&mask);
    let threshold =
        mask.bitwise_right_shift(&Tensor::ones_like(&mask)) + high.lt(0).to_kind(Kind::Int64);
    let out =
        high.bitwise_right_shift(&shift) + remainder.gt_tensor(&threshold).to_kind(Kind::Int64);
    out.clamp(if relu { 0 } else { -128 }, 127).to_kind(Kind::Double)
}

/// The flow `[N, C, 48, 8]` in pixels (and metres, channel 2) from d3's accumulators.
pub fn dequantise(q: &QFlowWeights, acc: &Tensor) -> Tensor {
    let n = q.outputs();
    let s = Tensor::from_slice(&q.out_scale[..n]).view([1, n as i64, 1, 1]);
    acc.to_kind(Kind::Float) * s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantize_multiplier_is_tflites() {
        assert_eq!(quantize_multiplier(0.5).unwrap(), (1 << 30, 0));
        assert_eq!(quantize_multiplier(0.25).unwrap(), (1 << 30, 1));
        let (m0, sh) = quantize_multiplier(0.3).unwrap();
        assert!((f64::from(m0) / f64::from(1u32 << 31) / f64::from(1u32 << sh) - 0.3).abs() < 1e-9);
        assert!(quantize_multiplier(1.5).is_err());
        assert!(quantize_multiplier(0.0).is_err());
    }

    #[test]
    fn resize_matrix_maps_constants_to_constants() {
        let m = resize_matrix();
        let ones = Tensor::ones([(QW * QH) as i64], (Kind::Float, tch::Device::Cpu));
        let out = m.tr().mv(&ones);
        let max = f64::try_from((out - 1.0).abs().max()).unwrap();
        assert!(max < 1e-5, "{max}");
    }
}
