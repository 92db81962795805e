//! The kernels against the reference and f64, the network against its reference forward pass.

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
    w.as_flattened_mut().as_flattened_mut().as_flattened_mut().iter_mut().for_each(|v| *v = r());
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
        let mut obs: Lidar = [[[0.0; 6]; 36]; OBS_C_MAX];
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

fn encode_policy(w: &PolicyWeights, extra: &[crate::model::TensorOut<'_>]) -> std::vec::Vec<u8> {
    use crate::model::{encode, encoded_len, TensorOut};
    let mut list: std::vec::Vec<TensorOut<'_>> = w
        .shapes()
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
    let load = |b: &[u8], out: &mut PolicyWeights| ModelView::parse(b).and_then(|v| out.load(&v));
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
    let shapes = w.shapes();
    for ((name, shape), (_, data)) in shapes.iter().zip(w.tensors()) {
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
    let list: std::vec::Vec<_> = w
        .shapes()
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
    assert!(worst.0 <= EXPM1_REL_BOUND, "expm1_nonpos relative error {} at {}", worst.0, worst.1);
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

/// Both layouts: the fast pass gives the reference's bits; a paper-layout policy never
/// reads the fourth channel, and a range-flow one does.
#[test]
fn each_layout_reads_its_own_channels() {
    let mut r = seeded(21);
    for layout in ObsLayout::ALL {
        let mut pw = Box::new(PolicyWeights::zero(layout));
        for (name, t) in pw.tensors_mut() {
            let gain = name.starts_with("ln") && name.ends_with("weight");
            t.iter_mut().for_each(|v| *v = if gain { 1.0 + r() } else { r() });
        }
        assert_eq!(pw.tensors()[0].1.len(), C1 * layout.channels() * KW * KH);
        assert_eq!(pw.shapes()[0].1[1] as usize, layout.channels());
        let mut p = Box::new(Policy::ZERO);
        Policy::prepare(&pw, &mut p);
        assert_eq!(p.layout(), layout);
        let mut s = Box::new(PolicyScratch::new());
        let mut changed = 0;
        for _ in 0..20 {
            let mut obs: Lidar = [[[0.0; 6]; 36]; OBS_C_MAX];
            obs.as_flattened_mut().as_flattened_mut().iter_mut().for_each(|v| *v = 2.5 * r());
            let st: [f32; STATE_LEN] = core::array::from_fn(|_| 4.0 * r());
            let want = policy_forward_ref(&pw, &obs, &st, &mut s);
            assert_eq!(p.forward(&obs, &st).map(f32::to_bits), want.map(f32::to_bits));
            let mut other = obs;
            other[3].as_flattened_mut().iter_mut().for_each(|v| *v = 2.5 * r());
            let got = p.forward(&other, &st);
            assert_eq!(
                got.map(f32::to_bits),
                policy_forward_ref(&pw, &other, &st, &mut s).map(f32::to_bits)
            );
            changed += (got != want) as u32;
        }
        match layout {
            ObsLayout::Paper => assert_eq!(changed, 0, "the paper layout read channel 3"),
            ObsLayout::RangeFlow => assert_eq!(changed, 20, "channel 3 was ignored"),
        }
    }
}

/// A model file declares its layout; the file round-trips it, and a layout with another
/// channel count is refused against the paper's shape.
#[test]
fn the_model_file_declares_the_layout() {
    use crate::model::ModelError as E;
    let mut r = seeded(5);
    for layout in ObsLayout::ALL {
        let mut w = Box::new(PolicyWeights::zero(layout));
        w.tensors_mut().into_iter().for_each(|(_, t)| t.iter_mut().for_each(|v| *v = r()));
        let mut buf = std::vec![0u8; PolicyWeights::MAX_FILE_LEN];
        let n = w.encode(&mut buf).unwrap();
        assert_eq!(n, layout.file_len());
        assert_eq!(n, w.file_len());
        // Loaded into weights of the other layout: the file's wins.
        let mut back = Box::new(PolicyWeights::zero(ObsLayout::ALL[1 - layout as usize]));
        back.load(&ModelView::parse(&buf[..n]).unwrap()).unwrap();
        assert_eq!(back.layout(), layout);
        for ((_, a), (_, b)) in w.tensors().iter().zip(back.tensors()) {
            assert_eq!(*a, b);
        }
    }
    assert!(ObsLayout::Paper.file_len() < ObsLayout::RangeFlow.file_len());
    assert_eq!(ObsLayout::RangeFlow.params() - ObsLayout::Paper.params(), C1 * KW * KH);
    // Five input channels: refused, naming the paper's shape.
    let w = random_weights(3);
    let conv5 = [0.1f32; C1 * 5 * KW * KH];
    let shape5 = [C1 as u32, 5, KW as u32, KH as u32];
    let list: std::vec::Vec<_> = w
        .shapes()
        .iter()
        .zip(w.tensors())
        .map(|((name, shape), (_, data))| {
            if *name == "conv1.weight" {
                crate::model::TensorOut { name, shape: &shape5, data: (&conv5[..]).into() }
            } else {
                crate::model::TensorOut { name, shape, data: data.into() }
            }
        })
        .collect();
    let mut buf = std::vec![0u8; crate::model::encoded_len(&list)];
    crate::model::encode(ModelKind::Policy, &list, &mut buf).unwrap();
    let mut out = Box::new(PolicyWeights::ZERO);
    assert_eq!(
        out.load(&ModelView::parse(&buf).unwrap()),
        Err(E::WrongShape { name: "conv1.weight", expected: [4, 3, 5, 3], got: [4, 5, 5, 3] })
    );
}

#[test]
fn a_policy_file_names_its_flow_stage_or_none() {
    use crate::model::{ModelError as E, TensorData, TensorOut, FLOW_STAGE_MAX, FLOW_STAGE_TENSOR};
    let w = random_weights(13);
    // Without a name: the file encode writes, byte for byte, and no flow stage.
    let mut plain = std::vec![0u8; w.file_len()];
    w.encode(&mut plain).unwrap();
    let mut same = std::vec![0u8; w.file_len_naming(None)];
    assert_eq!(w.encode_naming(None, &mut same), Ok(plain.len()));
    assert_eq!(plain, same);
    assert_eq!(ModelView::parse(&plain).unwrap().flow_stage(), Ok(None));
    // With one: the same weights, and the name back.
    let name = "association-rigid-7";
    let mut named = std::vec![0u8; w.file_len_naming(Some(name))];
    assert_eq!(w.encode_naming(Some(name), &mut named), Ok(named.len()));
    let view = ModelView::parse(&named).unwrap();
    assert_eq!(view.flow_stage(), Ok(Some(name)));
    let mut back = Box::new(PolicyWeights::ZERO);
    back.load(&view).unwrap();
    for ((_, a), (_, b)) in w.tensors().iter().zip(back.tensors()) {
        assert_eq!(*a, b);
    }
    // A name the format cannot carry is refused when writing.
    let long = "a".repeat(FLOW_STAGE_MAX + 1);
    for bad in ["", "with space", "caf\u{e9}", long.as_str()] {
        let mut buf = std::vec![0u8; w.file_len_naming(Some(bad)).max(w.file_len())];
        let got = w.encode_naming(Some(bad), &mut buf);
        assert_eq!(got, Err(crate::model::EncodeError::BadTensor { index: 20 }), "{bad:?}");
    }
    // And when reading, as typed errors: a file written by other means.
    let with = |data: TensorData<'_>, shape: &[u32]| {
        let t = TensorOut { name: FLOW_STAGE_TENSOR, shape, data };
        let bytes = encode_policy(&w, &[t]);
        let view = ModelView::parse(&bytes).unwrap();
        let mut out = Box::new(PolicyWeights::ZERO);
        (view.flow_stage().map(|f| f.map(std::string::String::from)), out.load(&view))
    };
    let nul = [b'n' as i8, 0, b'o' as i8];
    let got = with(TensorData::I8(&nul), &[3]);
    let e = E::BadName { name: FLOW_STAGE_TENSOR, index: 1 };
    assert_eq!(got, (Err(e), Err(e)));
    let long = [b'x' as i8; FLOW_STAGE_MAX + 1];
    let got = with(TensorData::I8(&long), &[FLOW_STAGE_MAX as u32 + 1]);
    let e = E::BadName { name: FLOW_STAGE_TENSOR, index: FLOW_STAGE_MAX + 1 };
    assert_eq!(got, (Err(e), Err(e)));
    let two = [b'n' as i8; 4];
    let got = with(TensorData::I8(&two), &[2, 2]);
    assert!(matches!(got.0, Err(E::WrongShape { name: FLOW_STAGE_TENSOR, .. })), "{got:?}");
    let floats = [1.0f32; 2];
    let got = with(TensorData::F32(&floats), &[2]);
    assert_eq!(got, (Err(E::WrongDtype(FLOW_STAGE_TENSOR)), Err(E::WrongDtype(FLOW_STAGE_TENSOR))));
}
