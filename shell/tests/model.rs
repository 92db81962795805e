//! `p2m model`: ONNX both ways and both backends, through the real binary, on the policy
//! fixture (seeded random weights, 1 000 observations).

use std::path::{Path, PathBuf};
use std::process::Command;

use prost::Message;
use tract_onnx::pb;

/// |tract - core| on an action (f32 graphs, different summation orders); the fixture's
/// worst case is 1.2e-5. The one tolerance for the float backend.
const TRACT_ABS: f32 = 1e-4;
const TRACT_REL: f32 = 1e-4;

fn p2m(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_p2m")).args(args).output().unwrap()
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("p2m-model-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn f32s(path: &Path) -> Vec<f32> {
    std::fs::read(path)
        .unwrap()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn write_npy(path: &Path, shape: &[u64], data: &[f32]) {
    use npyz::WriterBuilder;
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = npyz::WriteOptions::<f32>::new()
        .default_dtype()
        .shape(shape)
        .writer(&mut f)
        .begin_nd()
        .unwrap();
    w.extend(data.iter().copied()).unwrap();
    w.finish().unwrap();
}

fn read_npy(path: &Path) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap();
    npyz::NpyFile::new(&bytes[..]).unwrap().into_vec::<f32>().unwrap()
}

fn ok(o: &std::process::Output) {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// Both observation layouts: the paper's (fixtures/policy) and range flow
/// (fixtures/policy-range, 4 input channels).
#[test]
fn export_import_and_both_backends_agree() {
    for (name, channels) in [("policy", 3u64), ("policy-range", 4)] {
        export_import_and_run(name, channels);
    }
}

fn export_import_and_run(name: &str, channels: u64) {
    let d = tmp(&format!("agree-{name}"));
    let fx = repo().join("fixtures").join(name);
    let model = fx.join("policy.p2mm");
    let onnx = d.join("p.onnx");
    let o = p2m(&["model", "export", model.to_str().unwrap(), "--out", onnx.to_str().unwrap()]);
    ok(&o);
    let layout = if channels == 4 { "range-flow-4x36x6" } else { "paper-3x36x6" };
    assert!(String::from_utf8_lossy(&o.stdout).contains(layout), "export names the layout");
    let back = d.join("back.p2mm");
    ok(&p2m(&["model", "import", onnx.to_str().unwrap(), "--out", back.to_str().unwrap()]));
    assert_eq!(
        std::fs::read(&back).unwrap(),
        std::fs::read(&model).unwrap(),
        "import(export(m)) != m"
    );

    let (l, s) = (d.join("L.npy"), d.join("S.npy"));
    write_npy(&l, &[1000, channels, 36, 6], &f32s(&fx.join("lidar.bin")));
    write_npy(&s, &[1000, 9], &f32s(&fx.join("state.bin")));
    let (ac, ao) = (d.join("core.npy"), d.join("onnx.npy"));
    let args = |m: &Path, out: &Path, backend: &str| {
        p2m(&[
            "model",
            "run",
            m.to_str().unwrap(),
            "--lidar",
            l.to_str().unwrap(),
            "--state",
            s.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--backend",
            backend,
        ])
    };
    ok(&args(&model, &ac, "core"));
    ok(&args(&onnx, &ao, "onnx"));
    let core = read_npy(&ac);
    let tract = read_npy(&ao);
    assert_eq!(core.len(), 3000);
    // The core backend flies the recorded bits; tract agrees within the tolerance.
    assert_eq!(core, f32s(&fx.join("core_action.bin")));
    for (i, (c, t)) in core.iter().zip(&tract).enumerate() {
        assert!(
            (c - t).abs() <= TRACT_ABS + TRACT_REL * c.abs(),
            "action {i}: core {c}, tract {t}"
        );
    }
    // An ONNX model runs on the core backend too (imported on the fly).
    let ac2 = d.join("core2.npy");
    ok(&args(&onnx, &ac2, "core"));
    assert_eq!(read_npy(&ac2), core);
    // Observations of the other layout are refused, naming the model's.
    let wrong = d.join("wrong.npy");
    let other = 7 - channels;
    write_npy(&wrong, &[1, other, 36, 6], &vec![0.0; other as usize * 216]);
    let o = p2m(&[
        "model",
        "run",
        model.to_str().unwrap(),
        "--lidar",
        wrong.to_str().unwrap(),
        "--state",
        s.to_str().unwrap(),
        "--out",
        d.join("x.npy").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains(layout) && e.contains(&format!("expected [N, {channels}, 36, 6]")), "{e}");
}

fn exported() -> pb::ModelProto {
    let d = tmp("exp");
    let onnx = d.join("p.onnx");
    let model = repo().join("fixtures/policy/policy.p2mm");
    ok(&p2m(&["model", "export", model.to_str().unwrap(), "--out", onnx.to_str().unwrap()]));
    pb::ModelProto::decode(&std::fs::read(onnx).unwrap()[..]).unwrap()
}

fn import_err(m: &pb::ModelProto, name: &str) -> String {
    let d = tmp(name);
    let f = d.join("bad.onnx");
    std::fs::write(&f, m.encode_to_vec()).unwrap();
    let o = p2m(&["model", "import", f.to_str().unwrap(), "--out", d.join("x").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    String::from_utf8(o.stderr).unwrap()
}

#[test]
fn unsupported_graphs_are_refused_naming_the_node() {
    // An activation that is not the released one.
    let mut m = exported();
    let g = m.graph.as_mut().unwrap();
    let elu = g.node.iter_mut().find(|n| n.name == "elu2").unwrap();
    elu.op_type = "Relu".into();
    let e = import_err(&m, "relu");
    assert!(e.contains("node 3 ('Relu', 'elu2')") && e.contains("expected Elu"), "{e}");

    // A wrong stride.
    let mut m = exported();
    let g = m.graph.as_mut().unwrap();
    let conv = g.node.iter_mut().find(|n| n.name == "conv2").unwrap();
    conv.attribute.iter_mut().find(|a| a.name == "strides").unwrap().ints = vec![1, 1];
    let e = import_err(&m, "stride");
    assert!(e.contains("('Conv', 'conv2')") && e.contains("strides"), "{e}");

    // A mis-shaped weight.
    let mut m = exported();
    let g = m.graph.as_mut().unwrap();
    let t = g.initializer.iter_mut().find(|t| t.name == "fc.weight").unwrap();
    t.dims = vec![64, 864];
    let e = import_err(&m, "shape");
    assert!(e.contains("('Gemm', 'fc')") && e.contains("[64, 864]"), "{e}");

    // Renamed everything: structure, not names, is what is matched.
    let mut m = exported();
    let g = m.graph.as_mut().unwrap();
    let rename = |s: &mut String| *s = format!("onnx::{}_{}", s.replace('.', "_"), s.len());
    for n in g.node.iter_mut() {
        rename(&mut n.name);
        n.input.iter_mut().for_each(rename);
        n.output.iter_mut().for_each(rename);
    }
    g.initializer.iter_mut().for_each(|t| rename(&mut t.name));
    g.input.iter_mut().for_each(|v| rename(&mut v.name));
    g.output.iter_mut().for_each(|v| rename(&mut v.name));
    let d = tmp("renamed");
    let f = d.join("r.onnx");
    std::fs::write(&f, m.encode_to_vec()).unwrap();
    let out = d.join("r.p2mm");
    ok(&p2m(&["model", "import", f.to_str().unwrap(), "--out", out.to_str().unwrap()]));
    assert_eq!(
        std::fs::read(out).unwrap(),
        std::fs::read(repo().join("fixtures/policy/policy.p2mm")).unwrap()
    );

    // Not ONNX at all; a damaged core file.
    let d = tmp("junk");
    let f = d.join("junk.onnx");
    std::fs::write(&f, b"\x08\xff\xff\xff garbage").unwrap();
    let o = p2m(&["model", "import", f.to_str().unwrap(), "--out", d.join("x").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let mut core = std::fs::read(repo().join("fixtures/policy/policy.p2mm")).unwrap();
    core.truncate(1000);
    let f = d.join("trunc.p2mm");
    std::fs::write(&f, core).unwrap();
    let o =
        p2m(&["model", "export", f.to_str().unwrap(), "--out", d.join("x.onnx").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("truncated"));
}

/// A policy file may declare the flow stage it was trained behind: `p2m model flow-stage`
/// prints it and, with --set, writes it with every other tensor kept in its order and
/// values; `import --flow-stage` writes it; a name no flow stage has is refused.
#[test]
fn a_policy_file_declares_its_flow_stage() {
    use p2m_core::model::{ModelView, FLOW_STAGE_TENSOR};
    let d = tmp("flow-stage");
    let model = repo().join("fixtures/policy-range/policy.p2mm");
    let m = model.to_str().unwrap();
    let stdout = |o: &std::process::Output| String::from_utf8_lossy(&o.stdout).trim().to_string();
    let o = p2m(&["model", "flow-stage", m]);
    ok(&o);
    assert_eq!(stdout(&o), "(none declared)");
    let named = d.join("named.p2mm");
    let n = named.to_str().unwrap();
    ok(&p2m(&["model", "flow-stage", m, "--set", "association-rigid-7", "--out", n]));
    let o = p2m(&["model", "flow-stage", n]);
    ok(&o);
    assert_eq!(stdout(&o), "association-rigid-7");
    let (a, b) = (std::fs::read(&model).unwrap(), std::fs::read(&named).unwrap());
    let (va, vb) = (ModelView::parse(&a).unwrap(), ModelView::parse(&b).unwrap());
    assert_eq!(vb.len(), va.len() + 1);
    for i in 0..va.len() {
        let (x, y) = (va.entry(i).unwrap(), vb.entry(i).unwrap());
        assert_eq!((x.name(), x.dtype, x.shape, x.rank), (y.name(), y.dtype, y.shape, y.rank));
        let bits =
            |t: &p2m_core::model::TensorView<'_>| t.f32s().map(f32::to_bits).collect::<Vec<_>>();
        assert_eq!(bits(&x), bits(&y), "tensor {} kept", x.name());
    }
    assert_eq!(vb.entry(va.len()).unwrap().name(), FLOW_STAGE_TENSOR);
    // Set again in place: the one declaration replaced, not added.
    ok(&p2m(&["model", "flow-stage", n, "--set", "none"]));
    let c = std::fs::read(&named).unwrap();
    let vc = ModelView::parse(&c).unwrap();
    assert_eq!((vc.len(), vc.flow_stage()), (vb.len(), Ok(Some("none"))));
    // A name that is no flow stage: refused, the file untouched.
    let o = p2m(&["model", "flow-stage", n, "--set", "warp-drive"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("\"warp-drive\""));
    assert_eq!(std::fs::read(&named).unwrap(), c);
    // Through ONNX, which does not carry it, and back with it.
    let onnx = d.join("p.onnx");
    ok(&p2m(&["model", "export", m, "--out", onnx.to_str().unwrap()]));
    let back = d.join("back.p2mm");
    let bk = back.to_str().unwrap();
    let args = ["model", "import", onnx.to_str().unwrap(), "--out", bk, "--flow-stage", "network"];
    ok(&p2m(&args));
    let o = p2m(&["model", "flow-stage", bk]);
    assert_eq!(stdout(&o), "network");
}

/// `file` (a policy model file) re-written with `extra` tensors appended.
fn with_tensors(file: &Path, extra: &[p2m_core::model::TensorOut<'_>]) -> Vec<u8> {
    use p2m_core::model::{encode, encoded_len, ModelKind, ModelView, TensorOut};
    let bytes = std::fs::read(file).unwrap();
    let view = ModelView::parse(&bytes).unwrap();
    let kept: Vec<(String, Vec<u32>, Vec<f32>)> = (0..view.len())
        .map(|i| {
            let t = view.entry(i).unwrap();
            (t.name().to_string(), t.shape[..usize::from(t.rank)].to_vec(), t.f32s().collect())
        })
        .collect();
    let mut list: Vec<TensorOut<'_>> = kept
        .iter()
        .map(|(n, s, d)| TensorOut { name: n, shape: s, data: d.as_slice().into() })
        .collect();
    list.extend_from_slice(extra);
    let mut buf = vec![0u8; encoded_len(&list)];
    let n = encode(ModelKind::Policy, &list, &mut buf).unwrap();
    buf.truncate(n);
    buf
}

/// `p2m model flow-stage --set` keeps tensors of every element type, mends a malformed
/// declaration, and refuses a file that is no policy; --out needs --set.
#[test]
fn setting_a_flow_stage_keeps_every_tensor_and_mends_a_bad_one() {
    use p2m_core::model::{ModelView, TensorData, TensorOut, FLOW_STAGE_TENSOR};
    let d = tmp("flow-stage-types");
    let fixture = repo().join("fixtures/policy-range/policy.p2mm");
    let (bytes, words) = ([-3i8, 0, 7, 127], [i32::MIN, -1, 0, i32::MAX]);
    // A declaration with a NUL in it: the loader refuses the file.
    let nul = [b'n' as i8, 0];
    let extra = [
        TensorOut { name: "extra.i8", shape: &[4], data: TensorData::I8(&bytes) },
        TensorOut { name: "extra.i32", shape: &[2, 2], data: TensorData::I32(&words) },
        TensorOut { name: FLOW_STAGE_TENSOR, shape: &[2], data: TensorData::I8(&nul) },
    ];
    let bad = d.join("bad.p2mm");
    std::fs::write(&bad, with_tensors(&fixture, &extra)).unwrap();
    let b = bad.to_str().unwrap();
    let o = p2m(&["model", "flow-stage", b]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("flow_stage"), "the tensor is named");
    ok(&p2m(&["model", "flow-stage", b, "--set", "association-rigid"]));
    let new = std::fs::read(&bad).unwrap();
    let v = ModelView::parse(&new).unwrap();
    assert_eq!(v.flow_stage(), Ok(Some("association-rigid")));
    let find = |name: &str| v.find(name).unwrap();
    assert_eq!(find("extra.i8").i8s().collect::<Vec<_>>(), bytes);
    assert_eq!(find("extra.i32").i32s().collect::<Vec<_>>(), words);
    assert_eq!((find("extra.i32").rank, find("extra.i32").shape), (2, [2, 2, 1, 1]));
    let mut w = Box::new(p2m_core::nn::PolicyWeights::ZERO);
    w.load(&v).unwrap();
    // Not a policy: the flow network.
    let net = repo().join("models/flow.p2mm");
    for args in [&[][..], &["--set", "none", "--out", "/dev/null"][..]] {
        let o = p2m(&[&["model", "flow-stage", net.to_str().unwrap()][..], args].concat());
        assert!(!o.status.success());
        assert!(String::from_utf8_lossy(&o.stderr).contains("not a policy"), "{o:?}");
    }
    let o = p2m(&["model", "flow-stage", b, "--out", "/dev/null"]);
    assert!(!o.status.success(), "--out without --set");
}
