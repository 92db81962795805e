//! ONNX both ways for the policy, and the tract-onnx float backend.
//!
//! * [`export`] writes the policy as an opset-17 ONNX graph (Conv, Elu, Flatten, Gemm,
//!   LayerNormalization, Concat, LeakyRelu), inputs `lidar` `[N, C, 36, 6]` (C = 3, the
//!   paper's layout, or 4, range flow: [`ObsLayout`]) and `state` `[N, 9]`, output `action`
//!   `[N, 3]`, with tract-onnx's protobuf types.
//! * [`import`] reads an ONNX policy with the released architecture, such as what
//!   `torch.onnx.export` writes at opset 17, matched by graph structure (the op sequence from
//!   the 4-D input, shapes and attributes), not by names; its layout is the input channels of
//!   its first convolution. Anything else is refused with a message naming the node.
//! * [`TractPolicy`] runs an ONNX policy through tract-onnx (the `--backend onnx` path).

use std::collections::HashMap;

use p2m_core::nn::*;
use prost::Message;
use tract_onnx::pb;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::{bail, format_err};

use crate::graph::{attr_float, attr_int, attr_ints, model_bytes, node, tensor, value_info};

/// The policy as ONNX bytes.
pub fn export(w: &PolicyWeights) -> Vec<u8> {
    let mut nodes = Vec::new();
    let mut inits = Vec::new();
    for ((name, shape), (_, data)) in w.shapes().iter().zip(w.tensors()) {
        let dims: Vec<i64> = shape.iter().map(|d| *d as i64).collect();
        inits.push(tensor(name, &dims, data));
    }
    let convs = [("conv1", [1, 1]), ("conv2", [2, 1]), ("conv3", [2, 2])];
    let mut x = "lidar".to_string();
    for (i, (c, s)) in convs.iter().enumerate() {
        let out = format!("{c}_out");
        nodes.push(node(
            "Conv",
            c,
            &[&x, &format!("{c}.weight"), &format!("{c}.bias")],
            &out,
            vec![
                attr_ints("kernel_shape", &[KW as i64, KH as i64]),
                attr_ints("strides", &[s[0], s[1]]),
                attr_ints("pads", &[PW as i64, PH as i64, PW as i64, PH as i64]),
            ],
        ));
        let act = format!("elu{}", i + 1);
        nodes.push(node("Elu", &act, &[&out], &act, vec![attr_float("alpha", 1.0)]));
        x = act;
    }
    nodes.push(node("Flatten", "flatten", &[&x], "flat", vec![attr_int("axis", 1)]));
    let gemm = |name: &str, input: &str, out: &str| {
        node(
            "Gemm",
            name,
            &[input, &format!("{name}.weight"), &format!("{name}.bias")],
            out,
            vec![attr_int("transB", 1)],
        )
    };
    let ln = |name: &str, input: &str, out: &str| {
        node(
            "LayerNormalization",
            name,
            &[input, &format!("{name}.weight"), &format!("{name}.bias")],
            out,
            vec![attr_int("axis", -1), attr_float("epsilon", LN_EPS)],
        )
    };
    nodes.push(gemm("fc", "flat", "fc_out"));
    nodes.push(ln("ln0", "fc_out", "feat"));
    nodes.push(node("Concat", "concat", &["feat", "state"], "cat", vec![attr_int("axis", 1)]));
    let mut h = "cat".to_string();
    for (m, l) in [("mlp1", "ln1"), ("mlp2", "ln2")] {
        nodes.push(gemm(m, &h, &format!("{m}_out")));
        nodes.push(node(
            "LeakyRelu",
            &format!("{m}_act"),
            &[&format!("{m}_out")],
            &format!("{m}_act"),
            vec![attr_float("alpha", LEAKY_SLOPE)],
        ));
        nodes.push(ln(l, &format!("{m}_act"), &format!("{l}_out")));
        h = format!("{l}_out");
    }
    nodes.push(gemm("actor", &h, "action"));
    let graph = pb::GraphProto {
        name: "p2m_policy".into(),
        node: nodes,
        initializer: inits,
        input: vec![
            value_info("lidar", &[None, Some(w.layout().channels() as i64), Some(36), Some(6)]),
            value_info("state", &[None, Some(STATE_LEN as i64)]),
        ],
        output: vec![value_info("action", &[None, Some(ACTION_LEN as i64)])],
        ..Default::default()
    };
    model_bytes(graph)
}

/// Why an ONNX graph was refused: which node, and what was wrong.
#[derive(Debug)]
pub struct ImportError(pub String);

impl std::fmt::Display for ImportError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

struct Graph<'a> {
    g: &'a pb::GraphProto,
    inits: HashMap<&'a str, &'a pb::TensorProto>,
    consumers: HashMap<&'a str, Vec<usize>>,
}

fn describe(i: usize, n: &pb::NodeProto) -> String {
    format!("node {i} ('{}', '{}')", n.op_type, n.name)
}

fn tensor_f32(t: &pb::TensorProto) -> Result<Vec<f32>, String> {
    if t.data_type != pb::tensor_proto::DataType::Float as i32 {
        return Err(format!("initializer '{}' is not float32", t.name));
    }
    if !t.raw_data.is_empty() {
        if !t.raw_data.len().is_multiple_of(4) {
            return Err(format!("initializer '{}' has a truncated raw_data", t.name));
        }
        Ok(t.raw_data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    } else {
        Ok(t.float_data.clone())
    }
}

impl<'a> Graph<'a> {
    fn new(g: &'a pb::GraphProto) -> Self {
        let inits = g.initializer.iter().map(|t| (t.name.as_str(), t)).collect();
        let mut consumers: HashMap<&str, Vec<usize>> = HashMap::new();
        for (i, n) in g.node.iter().enumerate() {
            for inp in &n.input {
                consumers.entry(inp.as_str()).or_default().push(i);
            }
        }
        Graph { g, inits, consumers }
    }

    /// The nodes reading `value`.
    fn users(&self, value: &str) -> Vec<usize> {
        self.consumers.get(value).cloned().unwrap_or_default()
    }

    /// The single node of `op` reading `value`.
    fn next(&self, value: &str, op: &str, what: &str) -> Result<usize, ImportError> {
        let users = self.users(value);
        let matching: Vec<usize> =
            users.iter().copied().filter(|i| self.g.node[*i].op_type == op).collect();
        match matching.as_slice() {
            [i] => Ok(*i),
            [] => Err(ImportError(match users.first() {
                Some(u) => format!(
                    "{}: expected {op} ({what}) after '{value}'",
                    describe(*u, &self.g.node[*u])
                ),
                None => format!("'{value}' has no consumer: expected {op} ({what})"),
            })),
            _ => Err(ImportError(format!(
                "'{value}' feeds {} {op} nodes; expected one ({what})",
                matching.len()
            ))),
        }
    }

    fn weight(&self, i: usize, k: usize, dims: &[i64]) -> Result<Vec<f32>, ImportError> {
        let n = &self.g.node[i];
        let name = n
            .input
            .get(k)
            .ok_or_else(|| ImportError(format!("{}: input {k} missing", describe(i, n))))?;
        let t = self.inits.get(name.as_str()).ok_or_else(|| {
            ImportError(format!(
                "{}: input '{name}' is not an initializer (constant weights expected)",
                describe(i, n)
            ))
        })?;
        if t.dims != dims {
            return Err(ImportError(format!(
                "{}: '{name}' has shape {:?}, expected {dims:?}",
                describe(i, n),
                t.dims
            )));
        }
        let v = tensor_f32(t).map_err(|e| ImportError(format!("{}: {e}", describe(i, n))))?;
        if v.len() as i64 != dims.iter().product::<i64>() {
            return Err(ImportError(format!(
                "{}: '{name}' holds {} values",
                describe(i, n),
                v.len()
            )));
        }
        Ok(v)
    }

    fn attr(&self, i: usize, name: &str) -> Option<&'a pb::AttributeProto> {
        self.g.node[i].attribute.iter().find(|a| a.name == name)
    }

    fn check(&self, i: usize, ok: bool, what: &str) -> Result<(), ImportError> {
        if ok {
            Ok(())
        } else {
            Err(ImportError(format!("{}: {what}", describe(i, &self.g.node[i]))))
        }
    }

    fn out(&self, i: usize) -> &'a str {
        self.g.node[i].output.first().map(String::as_str).unwrap_or("")
    }
}

fn copy(dst: &mut [f32], src: &[f32]) {
    dst.copy_from_slice(src);
}

/// Reads an ONNX policy into core weights.
///
/// # Errors
/// An [`ImportError`] naming the node (or the graph part) that does not fit.
pub fn import(bytes: &[u8]) -> Result<Box<PolicyWeights>, ImportError> {
    let model = pb::ModelProto::decode(bytes)
        .map_err(|e| ImportError(format!("not an ONNX model: {e}")))?;
    let g = model.graph.as_ref().ok_or_else(|| ImportError("the model has no graph".into()))?;
    let graph = Graph::new(g);
    let inputs: Vec<&pb::ValueInfoProto> =
        g.input.iter().filter(|v| !graph.inits.contains_key(v.name.as_str())).collect();
    let rank = |v: &pb::ValueInfoProto| match &v.r#type {
        Some(pb::TypeProto { value: Some(pb::type_proto::Value::TensorType(t)), .. }) => {
            t.shape.as_ref().map(|s| s.dim.len())
        }
        _ => None,
    };
    let lidar = inputs
        .iter()
        .find(|v| rank(v) == Some(4))
        .ok_or_else(|| ImportError("no 4-D graph input (lidar [N, 3 | 4, 36, 6])".into()))?;
    let state = inputs
        .iter()
        .find(|v| rank(v) == Some(2))
        .ok_or_else(|| ImportError("no 2-D graph input (state [N, 9])".into()))?;
    let layout = layout_of(&graph, lidar.name.as_str())?;
    let mut w = Box::new(PolicyWeights::zero(layout));

    let mut x = lidar.name.as_str();
    let conv_specs: [(&str, [i64; 4], [i64; 2]); 3] = [
        ("conv1", [C1 as i64, layout.channels() as i64, KW as i64, KH as i64], [1, 1]),
        ("conv2", [C2 as i64, C1 as i64, KW as i64, KH as i64], [2, 1]),
        ("conv3", [C3 as i64, C2 as i64, KW as i64, KH as i64], [2, 2]),
    ];
    let mut conv_w: Vec<(Vec<f32>, Vec<f32>)> = Vec::new();
    for (what, dims, strides) in conv_specs {
        let i = graph.next(x, "Conv", what)?;
        let ints = |n: &str| graph.attr(i, n).map(|a| a.ints.clone());
        graph.check(
            i,
            ints("strides").unwrap_or(vec![1, 1]) == strides,
            &format!("{what}: strides must be {strides:?}"),
        )?;
        graph.check(
            i,
            ints("pads").unwrap_or(vec![0; 4]) == [PW as i64, PH as i64, PW as i64, PH as i64],
            &format!("{what}: pads must be [2, 1, 2, 1]"),
        )?;
        graph.check(i, ints("dilations").is_none_or(|d| d == [1, 1]), "dilations must be 1")?;
        graph.check(i, graph.attr(i, "group").is_none_or(|a| a.i == 1), "group must be 1")?;
        let wv = graph.weight(i, 1, &dims)?;
        let bv = graph.weight(i, 2, &dims[..1])?;
        conv_w.push((wv, bv));
        let e = graph.next(graph.out(i), "Elu", what)?;
        graph.check(
            e,
            graph.attr(e, "alpha").is_none_or(|a| (a.f - 1.0).abs() < 1e-6),
            "Elu alpha must be 1",
        )?;
        x = graph.out(e);
    }
    copy(w.conv1_w.as_flat_mut(), &conv_w[0].0);
    copy(&mut w.conv1_b, &conv_w[0].1);
    copy(w.conv2_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(), &conv_w[1].0);
    copy(&mut w.conv2_b, &conv_w[1].1);
    copy(w.conv3_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(), &conv_w[2].0);
    copy(&mut w.conv3_b, &conv_w[2].1);

    let users = graph.users(x);
    let f = *users
        .first()
        .ok_or_else(|| ImportError(format!("'{x}' has no consumer: expected Flatten")))?;
    let fnode = &g.node[f];
    graph.check(
        f,
        fnode.op_type == "Flatten" || fnode.op_type == "Reshape",
        "expected Flatten (or Reshape) after conv3",
    )?;
    if fnode.op_type == "Flatten" {
        graph.check(f, graph.attr(f, "axis").is_none_or(|a| a.i == 1), "Flatten axis must be 1")?;
    }
    x = graph.out(f);

    let linear = |x: &str,
                  what: &str,
                  o: usize,
                  i_dim: usize|
     -> Result<(usize, Vec<f32>, Vec<f32>), ImportError> {
        let i = graph.next(x, "Gemm", what)?;
        linear_at(&graph, i, o, i_dim)
    };
    let layer_norm =
        |x: &str, what: &str, n: usize| -> Result<(usize, Vec<f32>, Vec<f32>), ImportError> {
            let i = graph.next(x, "LayerNormalization", what)?;
            graph.check(
                i,
                graph.attr(i, "axis").is_none_or(|a| a.i == -1 || a.i == 1),
                "LayerNormalization axis must be -1",
            )?;
            graph.check(
                i,
                graph.attr(i, "epsilon").is_none_or(|a| (a.f - LN_EPS).abs() < 1e-9),
                "LayerNormalization epsilon must be 1e-5",
            )?;
            Ok((i, graph.weight(i, 1, &[n as i64])?, graph.weight(i, 2, &[n as i64])?))
        };

    let (i, wv, bv) = linear(x, "fc", FEAT, FLAT)?;
    copy(w.fc_w.as_flattened_mut(), &wv);
    copy(&mut w.fc_b, &bv);
    let (i, g0, b0) = layer_norm(graph.out(i), "ln0", FEAT)?;
    copy(&mut w.ln0_g, &g0);
    copy(&mut w.ln0_b, &b0);
    let c = graph.next(graph.out(i), "Concat", "features with state")?;
    graph.check(
        c,
        graph.attr(c, "axis").is_none_or(|a| a.i == 1 || a.i == -1),
        "Concat axis must be 1",
    )?;
    graph.check(
        c,
        g.node[c].input == [graph.out(i), state.name.as_str()],
        "Concat must be [features, state]",
    )?;
    let mut x = graph.out(c);
    let hidden = [(FEAT + STATE_LEN, "mlp1", "ln1"), (HIDDEN, "mlp2", "ln2")];
    for (k, (i_dim, m, l)) in hidden.iter().enumerate() {
        let (i, wv, bv) = linear(x, m, HIDDEN, *i_dim)?;
        let a = graph.next(graph.out(i), "LeakyRelu", m)?;
        graph.check(
            a,
            graph.attr(a, "alpha").is_some_and(|v| (v.f - LEAKY_SLOPE).abs() < 1e-7),
            "LeakyRelu alpha must be 0.01",
        )?;
        let (j, gv, bb) = layer_norm(graph.out(a), l, HIDDEN)?;
        if k == 0 {
            copy(w.mlp1_w.as_flattened_mut(), &wv);
            copy(&mut w.mlp1_b, &bv);
            copy(&mut w.ln1_g, &gv);
            copy(&mut w.ln1_b, &bb);
        } else {
            copy(w.mlp2_w.as_flattened_mut(), &wv);
            copy(&mut w.mlp2_b, &bv);
            copy(&mut w.ln2_g, &gv);
            copy(&mut w.ln2_b, &bb);
        }
        x = graph.out(j);
    }
    // The actor head: the Gemm with 3 outputs (a critic head with 1 may sit beside it).
    let heads: Vec<usize> =
        graph.users(x).into_iter().filter(|i| g.node[*i].op_type == "Gemm").collect();
    let actor = heads
        .iter()
        .copied()
        .find(|i| {
            g.node[*i]
                .input
                .get(2)
                .and_then(|b| graph.inits.get(b.as_str()))
                .is_some_and(|t| t.dims == [ACTION_LEN as i64])
        })
        .ok_or_else(|| {
            ImportError(format!("no Gemm with 3 outputs (the actor head) after '{x}'"))
        })?;
    let (_, wv, bv) = linear_at(&graph, actor, ACTION_LEN, HIDDEN)?;
    copy(w.actor_w.as_flattened_mut(), &wv);
    copy(&mut w.actor_b, &bv);
    if w.tensors().iter().any(|(_, t)| t.iter().any(|v| !v.is_finite())) {
        return Err(ImportError("a weight is NaN or infinite".into()));
    }
    Ok(w)
}

/// The observation layout of the graph: the input channels of the first convolution's
/// weights (3 or 4).
fn layout_of(graph: &Graph<'_>, lidar: &str) -> Result<ObsLayout, ImportError> {
    let i = graph.next(lidar, "Conv", "conv1")?;
    let dims = graph.g.node[i]
        .input
        .get(1)
        .and_then(|n| graph.inits.get(n.as_str()))
        .map(|t| t.dims.clone())
        .unwrap_or_default();
    let channels = dims.get(1).copied().unwrap_or(0);
    ObsLayout::from_channels(channels as usize).ok_or_else(|| {
        ImportError(format!(
            "{}: weights of shape {dims:?}: expected {} or {} input channels (the paper's \
             layout or range flow)",
            describe(i, &graph.g.node[i]),
            OBS_C,
            OBS_C_RANGE
        ))
    })
}

/// The weights of the linear layer at Gemm node `i`: transB = 1 (PyTorch), or transB = 0
/// with `[in, out]` weights; alpha = beta = 1, transA = 0.
fn linear_at(
    graph: &Graph<'_>,
    i: usize,
    o: usize,
    i_dim: usize,
) -> Result<(usize, Vec<f32>, Vec<f32>), ImportError> {
    let trans_b = graph.attr(i, "transB").map_or(0, |a| a.i);
    let alpha = graph.attr(i, "alpha").map_or(1.0, |a| a.f);
    let beta = graph.attr(i, "beta").map_or(1.0, |a| a.f);
    graph.check(i, alpha == 1.0 && beta == 1.0, "Gemm alpha and beta must be 1")?;
    graph.check(i, graph.attr(i, "transA").is_none_or(|a| a.i == 0), "Gemm transA must be 0")?;
    let wv = if trans_b == 1 {
        graph.weight(i, 1, &[o as i64, i_dim as i64])?
    } else {
        let t = graph.weight(i, 1, &[i_dim as i64, o as i64])?;
        let mut out = vec![0.0; o * i_dim];
        for r in 0..i_dim {
            for c in 0..o {
                out[c * i_dim + r] = t[r * o + c];
            }
        }
        out
    };
    let bv = graph.weight(i, 2, &[o as i64])?;
    Ok((i, wv, bv))
}

/// An ONNX policy run by tract-onnx, batch 1.
pub struct TractPolicy {
    plan: std::sync::Arc<TypedRunnableModel>,
    lidar_first: bool,
    layout: ObsLayout,
}

impl TractPolicy {
    /// Loads and optimises an ONNX policy (inputs: one 4-D lidar, one 2-D state), of either
    /// layout (the first convolution's input channels).
    ///
    /// # Errors
    /// tract's error, with context.
    pub fn load(bytes: &[u8]) -> TractResult<Self> {
        let proto = pb::ModelProto::decode(bytes)?;
        let graph = proto.graph.as_ref().ok_or_else(|| format_err!("the model has no graph"))?;
        let inits: std::collections::HashSet<&str> =
            graph.initializer.iter().map(|t| t.name.as_str()).collect();
        let inputs: Vec<&pb::ValueInfoProto> =
            graph.input.iter().filter(|v| !inits.contains(v.name.as_str())).collect();
        let is4 = |v: &pb::ValueInfoProto| {
            matches!(&v.r#type, Some(pb::TypeProto { value: Some(pb::type_proto::Value::TensorType(t)), .. })
                if t.shape.as_ref().is_some_and(|s| s.dim.len() == 4))
        };
        let lidar_first = inputs.first().is_some_and(|v| is4(v));
        let lidar = inputs
            .iter()
            .find(|v| is4(v))
            .ok_or_else(|| format_err!("no 4-D graph input (lidar [N, 3 | 4, 36, 6])"))?;
        // The input's declared channels where static, else the first convolution's.
        let declared = match &lidar.r#type {
            Some(pb::TypeProto { value: Some(pb::type_proto::Value::TensorType(t)), .. }) => t
                .shape
                .as_ref()
                .and_then(|s| s.dim.get(1))
                .and_then(|d| match d.value {
                    Some(pb::tensor_shape_proto::dimension::Value::DimValue(c)) => Some(c),
                    _ => None,
                })
                .and_then(|c| ObsLayout::from_channels(c as usize)),
            _ => None,
        };
        let layout = match declared {
            Some(l) => l,
            None => layout_of(&Graph::new(graph), lidar.name.as_str())
                .map_err(|e| format_err!("{e}"))?,
        };
        let mut model = tract_onnx::onnx().model_for_proto_model(&proto)?;
        let lidar_fact = f32::fact([1, layout.channels(), 36, 6]).into();
        let state_fact = f32::fact([1, STATE_LEN]).into();
        let (f0, f1) =
            if lidar_first { (lidar_fact, state_fact) } else { (state_fact, lidar_fact) };
        model = model.with_input_fact(0, f0)?.with_input_fact(1, f1)?;
        let plan = model.into_optimized()?.into_runnable()?;
        Ok(TractPolicy { plan, lidar_first, layout })
    }

    /// The observation layout the model reads.
    pub fn layout(&self) -> ObsLayout {
        self.layout
    }

    /// The action for one observation.
    ///
    /// # Errors
    /// tract's error.
    pub fn run(&self, lidar: &Lidar, state: &[f32; STATE_LEN]) -> TractResult<[f32; ACTION_LEN]> {
        let c = self.layout.channels();
        let l = tract_ndarray::Array4::from_shape_vec(
            (1, c, 36, 6),
            lidar[..c].as_flattened().as_flattened().to_vec(),
        )?;
        let s = tract_ndarray::Array2::from_shape_vec((1, STATE_LEN), state.to_vec())?;
        let (a, b): (TValue, TValue) = (l.into_tensor().into(), s.into_tensor().into());
        let inputs = if self.lidar_first { tvec!(a, b) } else { tvec!(b, a) };
        let out = self.plan.run(inputs)?;
        let v = out[0].to_plain_array_view::<f32>()?;
        let v: Vec<f32> = v.iter().copied().collect();
        if v.len() != ACTION_LEN {
            bail!("the model returned {} values, expected {ACTION_LEN}", v.len());
        }
        Ok([v[0], v[1], v[2]])
    }
}
