//! What is evaluated is what flies: the training side's integer forward pass and the core's
//! int8 kernels give identical integers on the same input, and the core's flow agrees with
//! the fake-quantised float network.

use p2m_core::qflow::{QFlow, QFlowWeights};
use p2m_sim::scenario::builtin;
use p2m_train::data::{collect, estimate, Sample};
use p2m_train::flownet::{forward_int, stacks, FlowNet};
use tch::{Kind, Tensor};

/// A validation set's stacks as float tensors `[N, 3, 96, 16]` of grey / 255.
fn float_stacks(val: &[Sample]) -> (Tensor, Tensor) {
    let n = val.len();
    let t = |f: &dyn Fn(&Sample) -> &Vec<u8>| {
        stacks(&val.iter().flat_map(|s| f(s).clone()).collect::<Vec<_>>(), n).to_kind(Kind::Float)
            / 255.0
    };
    (t(&|s| &s.s0), t(&|s| &s.s1))
}

fn samples() -> Vec<Sample> {
    collect(&builtin("t2-fast").unwrap(), 3, 5, 24)
}

/// A briefly calibrated network: random weights, activation maxima from real frames.
fn calibrated(val: &[Sample]) -> FlowNet {
    let mut net = FlowNet::new(7);
    let (s0, s1) = float_stacks(val);
    for _ in 0..3 {
        let _ = net.forward(&s0, &s1, true);
    }
    net.qat = true;
    net
}

fn model_file(q: &QFlowWeights) -> Vec<u8> {
    let mut buf = vec![0u8; QFlowWeights::FILE_LEN];
    q.encode(&mut buf).unwrap();
    buf
}

/// The float network's flows `[N, 2, 36, 6]`, flattened.
fn torch_flows(net: &mut FlowNet, val: &[Sample]) -> Vec<f32> {
    let (s0, s1) = float_stacks(val);
    let _g = tch::no_grad_guard();
    Vec::try_from(net.forward(&s0, &s1, false).flatten(0, -1)).unwrap()
}

#[test]
fn training_side_integers_equal_the_core_kernels() {
    let val = samples();
    let net = calibrated(&val);
    let q: Box<QFlowWeights> = net.export().unwrap();
    let buf = model_file(&q);
    let n = val.len();
    let s0 = stacks(&val.iter().flat_map(|s| s.s0.clone()).collect::<Vec<_>>(), n);
    let s1 = stacks(&val.iter().flat_map(|s| s.s1.clone()).collect::<Vec<_>>(), n);
    let acc: Vec<i64> = Vec::try_from(forward_int(&q, &s0, &s1).flatten(0, -1)).unwrap();
    let per = acc.len() / n;
    let mut nonzero = 0;
    for (k, v) in val.iter().enumerate() {
        let mut core = Box::new(QFlow::ZERO);
        core.load(&buf).unwrap();
        let (a, b) = v.frames();
        core.run_uncached(&[&a[0], &a[1], &a[2]], &[&b[0], &b[1], &b[2]]);
        let mine: Vec<i64> = core
            .last_accumulators()
            .as_flattened()
            .as_flattened()
            .iter()
            .map(|&x| i64::from(x))
            .collect();
        assert_eq!(&acc[k * per..(k + 1) * per], &mine[..], "sample {k}");
        nonzero += mine.iter().filter(|&&x| x != 0).count();
    }
    assert!(nonzero > n * 100, "the network computes something: {nonzero}");
}

#[test]
fn core_flow_agrees_with_the_fake_quantised_network() {
    let val = samples();
    let mut net = calibrated(&val);
    let buf = model_file(&net.export().unwrap());
    let fake = torch_flows(&mut net, &val);
    let scale = f64::try_from(Tensor::from_slice(&fake).abs().max()).unwrap().max(1e-6);
    let mut worst = 0f64;
    for (k, v) in val.iter().enumerate() {
        let mut core = Box::new(QFlow::ZERO);
        core.load(&buf).unwrap();
        let raw = estimate(core.as_mut(), v);
        for (x, y) in raw.0.iter().flatten().flatten().zip(&fake[k * 432..(k + 1) * 432]) {
            worst = worst.max(f64::from(x - y).abs());
        }
    }
    // Fake quantisation rounds halves to even where the integers round them up or away, so
    // the two differ by a few output steps at most.
    assert!(worst <= 0.05 * scale, "worst {worst} of {scale}");
}

#[test]
fn the_float_onnx_model_through_tract_matches_tch() {
    let val = samples();
    let mut net = calibrated(&val);
    net.qat = false;
    let onnx = p2m_tract::flow::export_flow(&net.float_weights());
    let mut tract = p2m_tract::flow::TractFlow::load(&onnx).unwrap();
    let torch = torch_flows(&mut net, &val);
    let mut worst = 0f32;
    for (k, v) in val.iter().enumerate() {
        let raw = estimate(&mut tract, v);
        for (x, y) in raw.0.iter().flatten().flatten().zip(&torch[k * 432..(k + 1) * 432]) {
            worst = worst.max((x - y).abs() / (1.0 + y.abs()));
        }
    }
    assert_eq!(tract.failures, 0);
    assert!(worst < 1e-3, "tract vs tch: {worst}");
}
