//! What is evaluated is what flies: the training side's integer forward pass and the core's
//! int8 kernels give identical integers on the same input, and the core's flow agrees with
//! the fake-quantised float network: for the paper's two outputs and for range flow's three.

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

/// A briefly calibrated network: random weights, activation maxima from real frames; with
/// the range-change output if `range`.
fn calibrated(val: &[Sample], range: bool) -> FlowNet {
    let mut net = FlowNet::with_outputs(7, range);
    let (s0, s1) = float_stacks(val);
    for _ in 0..3 {
        let _ = net.forward(&s0, &s1, true);
    }
    net.qat = true;
    net
}

fn model_file(q: &QFlowWeights) -> Vec<u8> {
    let mut buf = vec![0u8; QFlowWeights::FILE_LEN];
    let n = q.encode(&mut buf).unwrap();
    buf.truncate(n);
    buf
}

/// The float network's flows `[N, C, 36, 6]`, flattened.
fn torch_flows(net: &mut FlowNet, val: &[Sample]) -> Vec<f32> {
    let (s0, s1) = float_stacks(val);
    let _g = tch::no_grad_guard();
    Vec::try_from(net.forward(&s0, &s1, false).flatten(0, -1)).unwrap()
}

#[test]
fn training_side_integers_equal_the_core_kernels() {
    let val = samples();
    for range in [false, true] {
        training_side_integers_equal_the_core_kernels_with(&val, range);
    }
}

fn training_side_integers_equal_the_core_kernels_with(val: &[Sample], range: bool) {
    let net = calibrated(val, range);
    let q: Box<QFlowWeights> = net.export().unwrap();
    assert_eq!(q.range_flow, range);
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
        assert_eq!(&acc[k * per..(k + 1) * per], &mine[..], "sample {k}, range {range}");
        nonzero += mine.iter().filter(|&&x| x != 0).count();
    }
    assert!(nonzero > n * 100, "the network computes something: {nonzero}");
}

#[test]
fn core_flow_agrees_with_the_fake_quantised_network() {
    let val = samples();
    for range in [false, true] {
        let mut net = calibrated(&val, range);
        let buf = model_file(&net.export().unwrap());
        let fake = torch_flows(&mut net, &val);
        let c = net.outputs();
        let per = c * 216;
        // Per channel: the range change (m) has its own scale.
        for ch in 0..c {
            let of = |k: usize| &fake[k * per + ch * 216..k * per + (ch + 1) * 216];
            let scale = (0..val.len())
                .flat_map(|k| of(k).iter().map(|x| f64::from(x.abs())))
                .fold(1e-6, f64::max);
            let mut worst = 0f64;
            for (k, v) in val.iter().enumerate() {
                let mut core = Box::new(QFlow::ZERO);
                core.load(&buf).unwrap();
                let raw = estimate(core.as_mut(), v);
                for (x, y) in raw.0[ch].as_flattened().iter().zip(of(k)) {
                    worst = worst.max(f64::from(x - y).abs());
                }
            }
            // Fake quantisation rounds halves to even where the integers round them up or
            // away, so the two differ by a few output steps at most.
            assert!(worst <= 0.05 * scale, "range {range}, channel {ch}: worst {worst} of {scale}");
        }
    }
}

#[test]
fn the_float_onnx_model_through_tract_matches_tch() {
    let val = samples();
    for range in [false, true] {
        let mut net = calibrated(&val, range);
        net.qat = false;
        let onnx = p2m_tract::flow::export_flow(&net.float_weights());
        let mut tract = p2m_tract::flow::TractFlow::load(&onnx).unwrap();
        assert_eq!(tract.range_flow(), range);
        let torch = torch_flows(&mut net, &val);
        let per = net.outputs() * 216;
        let mut worst = 0f32;
        for (k, v) in val.iter().enumerate() {
            let raw = estimate(&mut tract, v);
            let mine = &raw.0[..net.outputs()];
            for (x, y) in mine.iter().flatten().flatten().zip(&torch[k * per..(k + 1) * per]) {
                worst = worst.max((x - y).abs() / (1.0 + y.abs()));
            }
            if !range {
                assert!(raw.0[2].as_flattened().iter().all(|&v| v == 0.0), "no third channel");
            }
        }
        assert_eq!(tract.failures, 0);
        assert!(worst < 1e-3, "range {range}: tract vs tch: {worst}");
    }
}
