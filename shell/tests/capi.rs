//! The C ABI end to end: builds `capi/` (a no_std staticlib, its own workspace), compiles
//! `capi/tests/check.c` with gcc against `capi/include/p2m.h`, and runs it on the recorded
//! tick sequence: every command must equal the Rust pipeline's bit for bit, and the header's
//! sizes must equal the library's, for each storage type (block matching, the int8 flow
//! network, motion by association).

use std::path::Path;
use std::process::Command;

#[test]
fn c_program_reproduces_the_rust_pipeline() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let target = root.join("target/capi");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let st = Command::new(cargo)
        .args(["build", "--release", "--quiet", "--manifest-path"])
        .arg(root.join("capi/Cargo.toml"))
        .arg("--target-dir")
        .arg(&target)
        .status()
        .unwrap();
    assert!(st.success(), "building capi failed");
    let exe = target.join("check");
    let st = Command::new("gcc")
        .args(["-O2", "-std=c11", "-Wall", "-Wextra", "-Werror", "-I"])
        .arg(root.join("capi/include"))
        .arg(root.join("capi/tests/check.c"))
        .arg(target.join("release/libp2m_capi.a"))
        .arg("-o")
        .arg(&exe)
        .status()
        .expect("gcc");
    assert!(st.success(), "gcc failed");
    let fx = root.join("fixtures");
    let out = Command::new(&exe)
        .arg(fx.join("policy/policy.p2mm"))
        .arg(fx.join("capi/ticks.bin"))
        .arg(fx.join("capi/expected.bin"))
        .arg(fx.join("policy-range/policy.p2mm"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("80 ticks") && text.contains("0 mismatches"), "{text}");
    assert!(text.contains("range-flow policy refused (P2M_ERR_LAYOUT)"), "{text}");
    // The flow stage a policy file declares: the shipped one's, none (the fixtures), and a
    // damaged file refused.
    let damaged = target.join("damaged.p2mm");
    let mut bytes = std::fs::read(root.join("models/policy.p2mm")).unwrap();
    bytes.truncate(bytes.len() - 1);
    std::fs::write(&damaged, bytes).unwrap();
    let out = Command::new(&exe)
        .arg("--flow-stage")
        .arg(root.join("models/policy.p2mm"))
        .arg(fx.join("policy/policy.p2mm"))
        .arg(&damaged)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(
        text,
        "flow stage: association-rigid-7\nflow stage: (none)\nflow stage: refused (P2M_ERR_MODEL)\n"
    );
    // The int8 pipeline: the range-flow policy behind the range-flow network, bit for bit,
    // and refused behind the paper's network.
    let out = Command::new(&exe)
        .arg("--int8")
        .arg(fx.join("policy-range/policy.p2mm"))
        .arg(root.join("models/flow-range.p2mm"))
        .arg(fx.join("capi/ticks.bin"))
        .arg(fx.join("capi/expected_range.bin"))
        .arg(root.join("models/flow.p2mm"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("int8: 80 ticks") && text.contains("0 mismatches"), "{text}");
    assert!(text.contains("refused (P2M_ERR_LAYOUT)"), "{text}");
    // Motion by association, behind a policy of either layout, with rigid bodies, and
    // by name over another interval.
    for (model, expected, form) in [
        ("policy-range/policy.p2mm", "capi/expected_assoc.bin", None),
        ("policy/policy.p2mm", "capi/expected_assoc_paper.bin", None),
        ("policy-range/policy.p2mm", "capi/expected_assoc_rigid.bin", Some(["--rigid"].as_slice())),
        (
            "policy-range/policy.p2mm",
            "capi/expected_assoc_rigid7.bin",
            Some(["--named", "association-rigid-7"].as_slice()),
        ),
    ] {
        let out = Command::new(&exe)
            .arg("--assoc")
            .arg(fx.join(model))
            .arg(fx.join("capi/ticks.bin"))
            .arg(fx.join(expected))
            .args(form.unwrap_or_default())
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{model}: {text}{}", String::from_utf8_lossy(&out.stderr));
        let (name, named) = match form {
            None => ("assoc: 80 ticks", Some("assoc named association: 80 ticks")),
            Some(["--rigid"]) => {
                ("assoc rigid: 80 ticks", Some("assoc named association-rigid: 80 ticks"))
            }
            Some(_) => ("assoc named association-rigid-7: 80 ticks", None),
        };
        assert!(text.contains(name), "{text}");
        for l in text.lines().filter(|l| l.contains(" ticks, ")) {
            assert!(l.ends_with(" 0 mismatches"), "{text}");
        }
        if let Some(named) = named {
            assert!(text.contains(named), "{text}");
        }
        if form.is_none() {
            assert!(text.contains("assoc P2M_MOTION_NEAREST: 80 ticks"), "{text}");
        }
    }
}
