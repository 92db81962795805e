//! The flow network as float ONNX, and flow models run by tract-onnx as a flow-stage
//! estimator (the float backend).
//!
//! * [`export_flow`] writes the float weights of p2m's flow network (`p2m_core::qflow`'s
//!   architecture, before quantisation) as an opset-17 graph: inputs `image0` and `image1`
//!   `[1, 3, 96, 16]` (grey values 0..255), output `flow` `[1, C, 36, 6]` (96 x 16 pixels,
//!   channel 0 elevation, 1 azimuth; with range flow, C = 3, channel 2 the change of range
//!   over the pair in metres). Circular padding is a Concat of Slices; the
//!   correlation is 99 Slice/Mul/ReduceSum; the resize to 36 x 6 a MatMul with the core's
//!   bilinear map.
//! * [`TractFlow`] runs such a model, or any model with NeuFlow's contract (two
//!   `[1, 3, 96, 16]` stacks in, `[1, 2, 96, 16]` pixel flow out, resized here to 36 x 6 with
//!   the stage's bilinear resize), behind `p2m_core::flow::FlowEstimator`; a third output
//!   channel is read as the change of range.

use p2m_core::dims::{FRAME_H, FRAME_W, MAP_H, MAP_W, STACK};
use p2m_core::flow::{FlowEstimator, FrameStack, RawFlow};
use p2m_core::image::{Resize, FRAME_TO_MAP};
use p2m_core::qflow::{CORR, DEC, ENC, OUT_FLOW, OUT_RANGE, QH, QW, R_AZ, R_EL};
use prost::Message;
use tract_onnx::pb;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::bail;

use crate::graph::{attr_int, attr_ints, model_bytes, node, tensor, value_info};

/// One float layer: weights `[out, in, k, k]` and biases.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatLayer {
    /// Weights, row-major `[out][in][k_az][k_el]`.
    pub w: Vec<f32>,
    /// Biases.
    pub b: Vec<f32>,
}

/// The float flow network: e1, e2, e3, d1 (over [correlation, features]), d2, d3.
#[derive(Debug, Clone, PartialEq)]
pub struct FlowFloat {
    /// The six layers in order.
    pub layers: [FloatLayer; 6],
}

impl FlowFloat {
    /// d3's outputs (its biases): 2, or 3 with range flow.
    pub fn outputs(&self) -> usize {
        self.layers[5].b.len()
    }
}

/// `(out, in, k)` of each layer in the paper's form; d3's out is the model's outputs
/// ([`OUT_FLOW`] or [`OUT_RANGE`]).
pub const FLOW_LAYERS: [(usize, usize, usize); 6] = [
    (ENC, STACK, 3),
    (ENC, ENC, 3),
    (ENC, ENC, 3),
    (DEC, CORR + ENC, 1),
    (DEC, DEC, 3),
    (OUT_FLOW, DEC, 3),
];

fn tensor_i64(name: &str, v: &[i64]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.into(),
        dims: vec![v.len() as i64],
        data_type: pb::tensor_proto::DataType::Int64 as i32,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

struct Builder {
    nodes: Vec<pb::NodeProto>,
    inits: Vec<pb::TensorProto>,
    n: usize,
}

impl Builder {
    fn name(&mut self, what: &str) -> String {
        self.n += 1;
        format!("{what}_{}", self.n)
    }
    fn konst(&mut self, v: &[i64]) -> String {
        let n = self.name("k");
        self.inits.push(tensor_i64(&n, v));
        n
    }
    fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<pb::AttributeProto>) -> String {
        let out = self.name(&op.to_lowercase());
        self.nodes.push(node(op, &out, inputs, &out, attrs));
        out
    }
    fn slice(&mut self, x: &str, axis: i64, start: i64, end: i64) -> String {
        let (s, e, a) = (self.konst(&[start]), self.konst(&[end]), self.konst(&[axis]));
        self.op("Slice", &[x, &s, &e, &a], vec![])
    }
    /// Circular azimuth padding by `p` and zero elevation padding by `q` (dims 2 and 3).
    fn pad(&mut self, x: &str, p: i64, w: i64, q: i64) -> String {
        let x = if p > 0 {
            let l = self.slice(x, 2, w - p, w);
            let r = self.slice(x, 2, 0, p);
            self.op("Concat", &[&l, x, &r], vec![attr_int("axis", 2)])
        } else {
            x.to_string()
        };
        if q == 0 {
            return x;
        }
        let pads = self.konst(&[0, 0, 0, q, 0, 0, 0, q]);
        self.op("Pad", &[&x, &pads], vec![])
    }
    fn conv(&mut self, x: &str, layer: usize, stride: i64) -> String {
        let (w, b) = (format!("l{layer}.w"), format!("l{layer}.b"));
        let k = FLOW_LAYERS[layer].2 as i64;
        self.op(
            "Conv",
            &[x, &w, &b],
            vec![attr_ints("kernel_shape", &[k, k]), attr_ints("strides", &[stride, stride])],
        )
    }
    fn encoder(&mut self, x: &str) -> String {
        let x = self.pad(x, 1, FRAME_W as i64, 1);
        let x = self.conv(&x, 0, 2);
        let x = self.op("Relu", &[&x], vec![]);
        let x = self.pad(&x, 1, QW as i64, 1);
        let x = self.conv(&x, 1, 1);
        let x = self.op("Relu", &[&x], vec![]);
        let x = self.pad(&x, 1, QW as i64, 1);
        self.conv(&x, 2, 1)
    }
}

/// The 48 x 8 -> 36 x 6 bilinear map of the core as a `[384, 216]` matrix (input index
/// `a * 8 + e`, output `i * 6 + j`).
pub fn resize_matrix_t() -> Vec<f32> {
    let r: Resize<QW, QH, MAP_W, MAP_H> = Resize::new();
    let mut m = vec![0f32; QW * QH * MAP_W * MAP_H];
    for a in 0..QW {
        for e in 0..QH {
            let mut src = [[0f32; QH]; QW];
            src[a][e] = 1.0;
            let mut dst = [[0f32; MAP_H]; MAP_W];
            r.apply(&src, &mut dst);
            for i in 0..MAP_W {
                for j in 0..MAP_H {
                    m[(a * QH + e) * (MAP_W * MAP_H) + i * MAP_H + j] = dst[i][j];
                }
            }
        }
    }
    m
}

/// The float flow network as ONNX bytes.
pub fn export_flow(w: &FlowFloat) -> Vec<u8> {
    let mut b = Builder { nodes: Vec::new(), inits: Vec::new(), n: 0 };
    let out = w.outputs();
    for (i, (l, &(o, c, k))) in w.layers.iter().zip(&FLOW_LAYERS).enumerate() {
        let o = if i == 5 { out } else { o };
        b.inits.push(tensor(&format!("l{i}.w"), &[o as i64, c as i64, k as i64, k as i64], &l.w));
        b.inits.push(tensor(&format!("l{i}.b"), &[o as i64], &l.b));
    }
    b.inits.push(tensor("inv255", &[1], &[1.0 / 255.0]));
    b.inits.push(tensor(
        "resize_t",
        &[(QW * QH) as i64, (MAP_W * MAP_H) as i64],
        &resize_matrix_t(),
    ));
    let x0 = b.op("Mul", &["image0", "inv255"], vec![]);
    let x1 = b.op("Mul", &["image1", "inv255"], vec![]);
    let f0 = b.encoder(&x0);
    let f1 = b.encoder(&x1);
    // Correlation: f1 padded circularly by R_AZ and by R_EL zeros, then every shift.
    let f1p = b.pad(&f1, R_AZ as i64, QW as i64, R_EL as i64);
    let axes = b.konst(&[1]);
    let mut corr = Vec::with_capacity(CORR);
    for da in 0..2 * R_AZ + 1 {
        let shifted = b.slice(&f1p, 2, da as i64, (da + QW) as i64);
        for de in 0..2 * R_EL + 1 {
            let s = b.slice(&shifted, 3, de as i64, (de + QH) as i64);
            let m = b.op("Mul", &[&f0, &s], vec![]);
            corr.push(b.op("ReduceSum", &[&m, &axes], vec![attr_int("keepdims", 1)]));
        }
    }
    let refs: Vec<&str> = corr.iter().map(String::as_str).collect();
    let c = b.op("Concat", &refs, vec![attr_int("axis", 1)]);
    let x = b.op("Concat", &[&c, &f0], vec![attr_int("axis", 1)]);
    let x = b.conv(&x, 3, 1);
    let x = b.op("Relu", &[&x], vec![]);
    let x = b.pad(&x, 1, QW as i64, 1);
    let x = b.conv(&x, 4, 1);
    let x = b.op("Relu", &[&x], vec![]);
    let x = b.pad(&x, 1, QW as i64, 1);
    let x = b.conv(&x, 5, 1);
    let flat = b.konst(&[out as i64, (QW * QH) as i64]);
    let x = b.op("Reshape", &[&x, &flat], vec![]);
    let x = b.op("MatMul", &[&x, "resize_t"], vec![]);
    let shape = b.konst(&[1, out as i64, MAP_W as i64, MAP_H as i64]);
    b.nodes.push(node("Reshape", "flow", &[&x, &shape], "flow", vec![]));
    let stack = [Some(1), Some(STACK as i64), Some(FRAME_W as i64), Some(FRAME_H as i64)];
    let graph = pb::GraphProto {
        name: "p2m_flow".into(),
        node: b.nodes,
        initializer: b.inits,
        input: vec![value_info("image0", &stack), value_info("image1", &stack)],
        output: vec![value_info(
            "flow",
            &[Some(1), Some(out as i64), Some(MAP_W as i64), Some(MAP_H as i64)],
        )],
        ..Default::default()
    };
    model_bytes(graph)
}

/// A float ONNX flow model run by tract-onnx as a flow-stage estimator.
pub struct TractFlow {
    plan: std::sync::Arc<TypedRunnableModel>,
    full: bool,
    channels: usize,
    /// Ticks whose inference failed (they read as zero flow).
    pub failures: u64,
}

impl TractFlow {
    /// Loads and optimises a flow model: two `[1, 3, 96, 16]` inputs, output `[1, C, 96, 16]`
    /// (NeuFlow's contract, C = 2) or `[1, C, 36, 6]`, C = 2 or 3 (the third channel: the
    /// change of range, m).
    ///
    /// # Errors
    /// tract's error, or an output of another shape.
    pub fn load(bytes: &[u8]) -> TractResult<Self> {
        let proto = pb::ModelProto::decode(bytes)?;
        let mut model = tract_onnx::onnx().model_for_proto_model(&proto)?;
        let fact: InferenceFact = f32::fact([1, STACK, FRAME_W, FRAME_H]).into();
        model = model.with_input_fact(0, fact.clone())?.with_input_fact(1, fact)?;
        let typed = model.into_optimized()?;
        let out = typed.output_fact(0)?.shape.as_concrete().map(|s| s.to_vec());
        let (full, channels) = match out.as_deref() {
            Some([1, c, w, h]) if (OUT_FLOW..=OUT_RANGE).contains(c) => match (*w, *h) {
                (FRAME_W, FRAME_H) => (true, *c),
                (MAP_W, MAP_H) => (false, *c),
                _ => bail!("a flow model must output [1, 2 or 3, 96 or 36, 16 or 6], not {out:?}"),
            },
            other => {
                bail!("a flow model must output [1, 2 or 3, 96, 16] or [1, 2 or 3, 36, 6], not {other:?}")
            }
        };
        Ok(TractFlow { plan: typed.into_runnable()?, full, channels, failures: 0 })
    }

    /// Whether the model estimates the change of range (a third output channel).
    #[must_use]
    pub fn range_flow(&self) -> bool {
        self.channels == OUT_RANGE
    }

    /// Another estimator on the same loaded plan, with its own failure count: workers and
    /// trials share one load (tract's optimisation of the model is the expensive part, tens
    /// of seconds in an unoptimised test build).
    #[must_use]
    pub fn share(&self) -> Self {
        TractFlow {
            plan: std::sync::Arc::clone(&self.plan),
            full: self.full,
            channels: self.channels,
            failures: 0,
        }
    }

    fn run(
        &self,
        image0: &FrameStack<'_>,
        image1: &FrameStack<'_>,
        out: &mut RawFlow,
    ) -> TractResult<()> {
        let t = |s: &FrameStack<'_>| -> TractResult<TValue> {
            let v: Vec<f32> =
                s.iter().flat_map(|g| g.0.iter().flatten().map(|&x| f32::from(x))).collect();
            Ok(tract_ndarray::Array4::from_shape_vec((1, STACK, FRAME_W, FRAME_H), v)?
                .into_tensor()
                .into())
        };
        let res = self.plan.run(tvec!(t(image0)?, t(image1)?))?;
        let v = res[0].to_plain_array_view::<f32>()?;
        let v: Vec<f32> = v.iter().copied().collect();
        *out = RawFlow::ZERO;
        for c in 0..self.channels {
            if self.full {
                let mut px = [[0f32; FRAME_H]; FRAME_W];
                px.as_flattened_mut()
                    .copy_from_slice(&v[c * FRAME_W * FRAME_H..(c + 1) * FRAME_W * FRAME_H]);
                FRAME_TO_MAP.apply(&px, &mut out.0[c]);
            } else {
                out.0[c]
                    .as_flattened_mut()
                    .copy_from_slice(&v[c * MAP_W * MAP_H..(c + 1) * MAP_W * MAP_H]);
            }
        }
        Ok(())
    }
}

impl FlowEstimator for TractFlow {
    fn kind(&self) -> p2m_core::flow::FlowKind {
        if self.range_flow() {
            p2m_core::flow::FlowKind::ImageAndRange
        } else {
            p2m_core::flow::FlowKind::Image
        }
    }

    fn estimate(&mut self, image0: &FrameStack<'_>, image1: &FrameStack<'_>, out: &mut RawFlow) {
        if let Err(e) = self.run(image0, image1, out) {
            // Counted, logged once; the stage reads it as no motion.
            self.failures += 1;
            if self.failures == 1 {
                eprintln!("p2m: flow model inference failed ({e}); those ticks read as zero flow");
            }
            *out = RawFlow::ZERO;
        }
    }
}
