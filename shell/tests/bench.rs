//! `p2m bench` and `p2m demo` end to end: the real binary.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn p2m() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_p2m"));
    // The kernels are chosen here unless a test says otherwise.
    c.current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("..")).env_remove("P2M_FLOW_KERNELS");
    c
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("p2m-bench-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn ok(o: Output) -> String {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

/// Table II's fast row cut to its first 8 m (`short.toml` in `dir`): the tests that run
/// tract's float flow network on every tick, unoptimised in test builds, fly this one.
fn short_fast_row(dir: &Path) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let text = std::fs::read_to_string(root.join("sim/scenarios/t2-fast.toml")).unwrap();
    let (name, goal) = ("name = \"t2-fast\"", "goal = [0.0, 15.0, 2.0]");
    assert!(text.contains(name) && text.contains(goal), "t2-fast.toml changed");
    let text =
        text.replace(name, "name = \"t2-fast-short\"").replace(goal, "goal = [0.0, -7.0, 2.0]");
    let f = dir.join("short.toml");
    std::fs::write(&f, text).unwrap();
    f
}

/// `p2m bench --row t1-13d13s --trials 6 --no-timing` with this seed and threads, JSON to
/// `file`; the table and the JSON bytes.
fn bench_json(dir: &Path, file: &str, seed: u64, threads: usize) -> (String, Vec<u8>) {
    let f = dir.join(file);
    let o = p2m()
        .args(["bench", "--row", "t1-13d13s", "--trials", "6", "--no-timing", "--quiet"])
        .args(["--controller", "expert"])
        .args(["--seed", &seed.to_string(), "--threads", &threads.to_string(), "--json"])
        .arg(&f)
        .output()
        .unwrap();
    (ok(o), std::fs::read(f).unwrap())
}

#[test]
fn the_same_row_and_seed_give_identical_json() {
    let d = tmp("same");
    let (table, a) = bench_json(&d, "a.json", 5, 2);
    // Different thread counts too: the trials do not depend on who flies them.
    let (_, b) = bench_json(&d, "b.json", 5, 1);
    assert_eq!(a, b, "byte-identical JSON");
    assert!(table.contains("| t1-13d13s | expert | 6 |"), "{table}");
    let v: serde_json::Value = serde_json::from_slice(&a).unwrap();
    let row = &v[0];
    for k in [
        "row",
        "controller",
        "trials",
        "success_rate",
        "avg_speed",
        "t_p_ms",
        "path_ratio",
        "safety_distance",
        "min_clearance",
        "trials_detail",
    ] {
        assert!(row.get(k).is_some(), "key {k} in {row}");
    }
    let detail = row["trials_detail"].as_array().unwrap();
    assert_eq!(detail.len(), 6);
    for t in detail {
        for k in ["seed", "outcome", "duration", "path_length"] {
            assert!(t.get(k).is_some(), "trial key {k}");
        }
    }
    // Another seed flies other trials.
    let (_, c) = bench_json(&d, "c.json", 6, 2);
    assert_ne!(a, c);
}

#[test]
fn the_shipped_policy_flies_by_default_deterministically() {
    let d = tmp("policy");
    let run = |threads: &str, f: &str, extra: &[&str]| {
        let t = ok(p2m()
            .args(["bench", "--row", "t1-7d7s", "--trials", "3", "--no-timing", "--quiet"])
            .args(extra)
            .args(["--threads", threads, "--json"])
            .arg(d.join(f))
            .output()
            .unwrap());
        let json = std::fs::read(d.join(f)).unwrap();
        let v: serde_json::Value = serde_json::from_slice(&json).unwrap();
        (t, json, v)
    };
    // The shipped policy reads the range-flow observation, on motion by association with
    // rigid bodies over 7 ticks where no flow stage is named.
    let (table, a, v) = run("2", "a.json", &[]);
    // The default's trials (the JSON less the flow stage's name, which differs by itself).
    let trials = v[0]["trials_detail"].clone();
    assert!(trials.as_array().is_some_and(|t| t.len() == 3), "{}", v[0]);
    assert!(table.contains("| t1-7d7s | policy | 3 |"), "{table}");
    assert!(
        table.contains("the range-flow-4x36x6 observation, flow stage association-rigid-7"),
        "{table}"
    );
    assert_eq!(v[0]["obs_layout"], "range-flow-4x36x6", "{}", v[0]);
    assert_eq!(v[0]["flow"], "association-rigid-7", "{}", v[0]);
    assert!(v[0].get("flow_kernels").is_none(), "no int8 network: {}", v[0]);
    let (_, b, _) = run("1", "b.json", &[]);
    assert_eq!(a, b, "the policy's trials are byte-identical across thread counts");
    let (_, named, _) = run("2", "named.json", &["--flow", "association-rigid-7"]);
    assert_eq!(a, named, "association-rigid-7 is the default flow stage");
    // The nearest matches are another flow stage of the same layout: named as such, other
    // flights (the same trials as the default's would mean the name did not reach the
    // stage).
    let (t, _, v) = run("2", "nearest.json", &["--flow", "association"]);
    assert!(t.contains("flow stage association\n"), "{t}");
    assert_eq!(v[0]["flow"], "association", "{}", v[0]);
    assert_ne!(trials, v[0]["trials_detail"]);
    // Another interval is another flow stage too; one out of range is refused by name.
    let (t, _, v) = run("2", "rigid10.json", &["--flow", "association-rigid"]);
    assert!(t.contains("flow stage association-rigid\n"), "{t}");
    assert_eq!(v[0]["flow"], "association-rigid", "{}", v[0]);
    assert_ne!(trials, v[0]["trials_detail"]);
    let out = p2m()
        .args(["bench", "--row", "t1-7d7s", "--trials", "1", "--flow", "association-rigid-26"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("--flow association-rigid-26: "), "{err}");
    assert!(err.contains("an association flow stage is named association or association-rigid"));
    // Without flow it is another policy input, so other flights.
    let (t, c, _) = run("2", "c.json", &["--flow", "none"]);
    assert!(t.contains("| t1-7d7s | policy | 3 |"), "{t}");
    assert_ne!(a, c);
    // The paper-layout policy flies the int8 flow network by default; its kernels are
    // named, and the portable ones, forced, fly the same trials bit for bit.
    let paper = ["--controller", "models/paper/policy.p2mm"];
    let (table, _, mut v) = run("2", "paper.json", &paper);
    assert!(table.contains("the paper-3x36x6 observation, flow stage models/flow.p2mm"), "{table}");
    let best = p2m_core::qflow::Kernels::best().name();
    assert_eq!(v[0]["flow_kernels"], best, "{}", v[0]);
    ok(p2m()
        .args(["bench", "--row", "t1-7d7s", "--trials", "3", "--no-timing", "--quiet"])
        .args(paper)
        .args(["--threads", "2", "--json"])
        .arg(d.join("portable.json"))
        .env("P2M_FLOW_KERNELS", "portable")
        .output()
        .unwrap());
    let mut w: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("portable.json")).unwrap()).unwrap();
    assert_eq!(w[0]["flow_kernels"], "portable");
    v[0]["flow_kernels"] = serde_json::Value::Null;
    w[0]["flow_kernels"] = serde_json::Value::Null;
    assert_eq!(v, w, "every kernel family flies the same trials");
}

#[test]
fn timing_is_measured_by_default() {
    let d = tmp("timing");
    ok(p2m()
        .args(["bench", "--row", "t1-7d7s", "--trials", "2", "--quiet", "--json"])
        .arg(d.join("t.json"))
        .output()
        .unwrap());
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("t.json")).unwrap()).unwrap();
    let tp = v[0]["t_p_ms"].as_f64().expect("t_p_ms measured");
    assert!(tp > 0.0 && tp < 100.0, "{tp}");
}

#[test]
fn a_bad_scenario_file_is_refused_naming_file_and_key() {
    let d = tmp("bad");
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../sim/scenarios/t1-7d7s.toml"),
    )
    .unwrap();
    let f = d.join("typo.toml");
    std::fs::write(&f, text.replace("radius_m = [0.4", "raduis_m = [0.4")).unwrap();
    let o = p2m().args(["bench", "--trials", "1", "--scenario"]).arg(&f).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("typo.toml") && e.contains("movers[0]") && e.contains("raduis_m"), "{e}");
    assert_eq!(e.lines().count(), 1, "one line: {e}");
    let o = p2m().args(["bench", "--row", "t9-nope"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("t1-7d7s"), "lists the rows");
}

#[test]
fn a_policy_model_flies_and_a_broken_one_is_refused() {
    let d = tmp("policy");
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/policy/policy.p2mm");
    let out = ok(p2m()
        .args(["bench", "--row", "t1-7d7s", "--trials", "2", "--quiet", "--controller"])
        .arg(&model)
        .args(["--plot"])
        .arg(&d)
        .output()
        .unwrap());
    assert!(out.contains("| t1-7d7s | policy | 2 |"), "{out}");
    assert!(d.join("t1-7d7s.svg").is_file());
    // The same policy with block matching, and with the float ONNX flow model through
    // tract, as the flow stage.
    let short = short_fast_row(&d);
    for flow in ["block", "models/flow.onnx"] {
        let out = ok(p2m()
            .args(["bench", "--trials", "1", "--quiet", "--flow", flow, "--scenario"])
            .arg(&short)
            .arg("--controller")
            .arg(&model)
            .output()
            .unwrap());
        assert!(out.contains("| t2-fast-short | policy | 1 |"), "{flow}: {out}");
    }
    let o = p2m()
        .args(["bench", "--row", "t1-7d7s", "--trials", "1", "--flow", "nope.onnx", "--controller"])
        .arg(&model)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("nope.onnx"));
    let broken = d.join("broken.p2mm");
    let bytes = std::fs::read(&model).unwrap();
    std::fs::write(&broken, &bytes[..bytes.len() / 2]).unwrap();
    let o = p2m()
        .args(["bench", "--row", "t1-7d7s", "--trials", "1", "--controller"])
        .arg(&broken)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("broken.p2mm"));
}

#[test]
fn demo_prints_a_table_and_writes_plots() {
    let d = tmp("demo");
    let out = ok(p2m().args(["demo", "--trials", "2", "--out"]).arg(&d).output().unwrap());
    let first = out.lines().next().unwrap();
    assert!(first.contains("shipped policy"), "says what flies: {first}");
    assert!(out.contains("| row | controller |") && out.contains("| t1-7d7s | policy |"), "{out}");
    for row in ["t1-7d7s", "t1-25d19s", "t2-fast"] {
        let svg = std::fs::read_to_string(d.join(format!("{row}.svg"))).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("polyline"), "{row}");
    }
    assert!(d.join("demo.json").is_file());
}

#[test]
fn flow_eval_scores_the_estimators_against_the_truth() {
    let d = tmp("flow");
    // `where_` is `--row NAME` or `--scenario FILE`; `float` names the float model.
    let run = |f: &str, where_: [&std::ffi::OsStr; 2], trials: &str, float: &str| {
        let out = ok(p2m()
            .args(["flow-eval", "--trials", trials, "--quiet", "--float-model", float])
            .args(where_)
            .arg("--json")
            .arg(d.join(f))
            .output()
            .unwrap());
        (out, std::fs::read(d.join(f)).unwrap())
    };
    let fast = ["--row".as_ref(), "t2-fast".as_ref()];
    let (table, a) = run("a.json", fast, "2", "none");
    assert!(table.contains("| t2-fast |"), "{table}");
    assert!(
        table.contains("int8 net, range net, association (rigid, 7 ticks) |")
            && !table.contains("float net"),
        "{table}"
    );
    let v: serde_json::Value = serde_json::from_slice(&a).unwrap();
    let row = &v[0];
    assert!(row["ticks"].as_u64().unwrap() > 100);
    let est = row["estimators"].as_array().unwrap();
    assert_eq!(est.len(), 5, "no float row with --float-model none; range net, association");
    assert_eq!(est[0]["estimator"], "zero");
    assert_eq!(est[1]["estimator"], "block_matching");
    // t2-fast is all movers: both kinds of cells are seen, and the truth moves.
    let t = &row["truth"];
    assert!(
        t["cells_moving"].as_u64().unwrap() > 1000 && t["cells_static"].as_u64().unwrap() > 1000
    );
    assert!(t["p99_az_moving"].as_f64().unwrap() > 1.0);
    // Zero flow's error is the truth's size: positive.
    assert!(est[0]["epe_moving"].as_f64().unwrap() > 0.5);
    // The shipped int8 network beats block matching clearly on moving obstacles here
    // (about 0.44 of its error over 10 trials; the model card has the table).
    assert_eq!(est[2]["estimator"], "int8_network");
    let (net, bm) =
        (est[2]["epe_moving"].as_f64().unwrap(), est[1]["epe_moving"].as_f64().unwrap());
    assert!(net < 0.6 * bm, "int8 {net} vs block matching {bm}");
    // Range rate (m/s): every estimator's entry has it; zero change is off by exactly the
    // truth's own rms, which on movers is well above a walking pace's noise.
    assert!(table.contains("Range rate, m/s"), "{table}");
    for e in est {
        for k in ["range_rate_rms_moving", "range_rate_rms_static"] {
            assert!(e[k].as_f64().is_some_and(|v| v.is_finite() && v >= 0.0), "{k}: {e}");
        }
    }
    let truth_rms = t["range_rate_rms_moving"].as_f64().unwrap();
    assert!(truth_rms > 0.5, "movers near and recede: {truth_rms}");
    let zero_rms = est[0]["range_rate_rms_moving"].as_f64().unwrap();
    assert!((zero_rms - truth_rms).abs() < 1e-9, "zero {zero_rms} vs truth {truth_rms}");
    assert_eq!(est[1]["range_rate"], "baseline along its flow");
    assert!(row["range_rate_true_flow"]["rms_moving"].as_f64().is_some_and(|v| v > 0.0));
    // The shipped range-flow network (models/flow-range.p2mm) is scored on its own third
    // channel and beats zero change on the movers (0.95 against 1.49 m/s rms over 10
    // trials; the flow card has the table).
    assert_eq!(est[3]["estimator"], "range_network");
    assert_eq!(est[3]["range_rate"], "its range channel");
    let range_rms = est[3]["range_rate_rms_moving"].as_f64().unwrap();
    assert!(range_rms < 0.8 * zero_rms, "range network {range_rms} vs zero {zero_rms}");
    // Motion by association with rigid bodies over 7 ticks (the fine grids and positions, no
    // frames; the shipped policy's flow stage, scored as the stage flies it: its 7-tick motion
    // scaled to the pair) is the last row, on its own channel; its change of range is well
    // inside zero change's on moving and static cells (0.85 and 0.79 against 1.49 and 1.17
    // m/s rms over 10 trials) and inside the range network's (0.95 and 0.90; on these two
    // trials 0.80 and 0.81 against 0.90 and 0.88).
    assert_eq!(est[4]["estimator"], "association_rigid_7");
    assert_eq!(est[4]["range_rate"], "its range channel");
    let rms = |k: usize, c: &str| est[k][c].as_f64().unwrap();
    let (a_m, a_s) = (rms(4, "range_rate_rms_moving"), rms(4, "range_rate_rms_static"));
    assert!(a_m < 0.8 * zero_rms, "association (rigid, 7 ticks) {a_m} vs zero {zero_rms}");
    let zero_static = rms(0, "range_rate_rms_static");
    assert!(a_s < 0.8 * zero_static, "association static {a_s} vs zero {zero_static}");
    assert!(a_m < range_rms, "association {a_m} vs range network {range_rms}");
    let range_static = rms(3, "range_rate_rms_static");
    assert!(a_s < range_static, "association static {a_s} vs range network {range_static}");
    // With the nearest matches over the same interval (`--association association-7`)
    // association's movers are further from the truth (3.09 against 2.31 pixels on these
    // two trials): each compact surface moved as one body reads the motion across the line
    // of sight; the other rows are the same estimators on the same flights, so the same
    // numbers.
    let out = ok(p2m()
        .args(["flow-eval", "--trials", "2", "--quiet", "--float-model", "none"])
        .args(["--row", "t2-fast", "--association", "association-7", "--json"])
        .arg(d.join("nearest.json"))
        .output()
        .unwrap());
    assert!(
        out.contains("| t2-fast |") && out.contains("range net, association (7 ticks) |"),
        "{out}"
    );
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("nearest.json")).unwrap()).unwrap();
    let nearest = r[0]["estimators"].as_array().unwrap();
    assert_eq!(nearest[..4], est[..4]);
    assert_eq!(nearest[4]["estimator"], "association_7");
    let (body, near) = (rms(4, "epe_moving"), nearest[4]["epe_moving"].as_f64().unwrap());
    assert!(body < 0.9 * near, "rigid {body} against nearest {near} pixels");
    // A name that is no association flow stage is refused, naming the flag, before any
    // flight.
    let out = p2m()
        .args(["flow-eval", "--row", "t2-fast", "--trials", "1", "--quiet"])
        .args(["--association", "association-rigid-0"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("--association association-rigid-0: not an association flow stage"),
        "{err}"
    );

    // The float network it was quantised from (models/flow.onnx through tract, unoptimised
    // in test builds: on a short flight): issue 5 asks the int8 one to be within 10 % of
    // it; they agree to about 1 %.
    let short = short_fast_row(&d);
    let short = ["--scenario".as_ref(), short.as_os_str()];
    let (table, b) = run("b.json", short, "1", "models/flow.onnx");
    assert!(
        table.contains("| t2-fast-short |")
            && table.contains("float net, range net, association (rigid, 7 ticks) |"),
        "{table}"
    );
    let b: serde_json::Value = serde_json::from_slice(&b).unwrap();
    let row = &b[0];
    assert!(row["ticks"].as_u64().unwrap() > 50, "{row}");
    let est = row["estimators"].as_array().unwrap();
    assert_eq!(est[3]["estimator"], "float_network");
    assert_eq!(row["float_failures"], 0);
    for k in ["epe_static", "epe_moving"] {
        let (q, f) = (est[2][k].as_f64().unwrap(), est[3][k].as_f64().unwrap());
        assert!((q - f).abs() <= 0.1 * f, "{k}: int8 {q} vs float {f}");
    }
    // Without the float model the row is left out and the others are the same bytes (the
    // runs are deterministic, and the float network does not disturb them).
    let (_, c) = run("c.json", short, "1", "none");
    let c: serde_json::Value = serde_json::from_slice(&c).unwrap();
    assert_eq!(c[0]["estimators"].as_array().unwrap()[..3], est[..3], "deterministic");
    for k in ["ticks", "truth", "float_failures"] {
        assert_eq!(c[0][k], row[k], "{k} deterministic");
    }
    // A paper-form network as the range model is refused, naming the file.
    let out = p2m()
        .args(["flow-eval", "--row", "t2-fast", "--trials", "1", "--quiet"])
        .args(["--float-model", "none", "--range-model", "models/flow.p2mm"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("models/flow.p2mm: a flow model of the paper's form"),
        "{err}"
    );
    // A float model that is not ONNX is refused by name.
    let bad = d.join("bad.onnx");
    std::fs::write(&bad, b"not a model").unwrap();
    let out = p2m()
        .args(["flow-eval", "--row", "t2-fast", "--trials", "1", "--quiet", "--float-model"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.onnx"), "{err}");
}

/// A range-flow policy (4 x 36 x 6) flies behind the range-flow network and says so; behind
/// a flow stage without a change of range it is refused, naming `--flow`.
#[test]
fn a_range_flow_policy_needs_a_range_flow_stage() {
    let d = tmp("range-layout");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let model = root.join("fixtures/policy-range/policy.p2mm");
    let json = d.join("r.json");
    let short = short_fast_row(&d);
    let out = ok(p2m()
        .args(["bench", "--trials", "1", "--quiet", "--no-timing", "--scenario"])
        .arg(&short)
        .args(["--flow", "models/flow-range.p2mm", "--json"])
        .arg(&json)
        .arg("--controller")
        .arg(&model)
        .output()
        .unwrap());
    assert!(out.contains("| t2-fast-short | policy | 1 |"), "{out}");
    assert!(out.contains("policy: the range-flow-4x36x6 observation"), "{out}");
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(rows[0]["obs_layout"], "range-flow-4x36x6");
    // Motion by association gives the change of range too.
    let out = ok(p2m()
        .args(["bench", "--trials", "1", "--quiet", "--no-timing", "--scenario"])
        .arg(&short)
        .args(["--flow", "association", "--controller"])
        .arg(&model)
        .output()
        .unwrap());
    assert!(out.contains("| t2-fast-short | policy | 1 |"), "{out}");
    // The map planner sees through the shipped range-flow policy's pipeline on its flow
    // stage by default, and through the paper-layout one's behind a flow stage without range.
    for (flow, layout) in [(None, "range-flow-4x36x6"), (Some("models/flow.p2mm"), "paper-3x36x6")]
    {
        let mut c = p2m();
        c.args(["bench", "--trials", "1", "--quiet", "--no-timing", "--scenario"])
            .arg(&short)
            .args(["--controller", "map-expert"]);
        if let Some(f) = flow {
            c.args(["--flow", f]);
        }
        let out = ok(c.output().unwrap());
        let stage = flow.unwrap_or("association-rigid-7");
        assert!(
            out.contains(&format!("map-expert: the {layout} observation, flow stage {stage}")),
            "{flow:?}: {out}"
        );
    }
    for flow in ["block", "models/flow.p2mm"] {
        let o = p2m()
            .args(["bench", "--row", "t1-7d7s", "--trials", "1", "--flow", flow, "--controller"])
            .arg(&model)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{flow}");
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains("range-flow-4x36x6") && e.contains(&format!("--flow {flow}")), "{e}");
    }
}

/// A policy file's declared flow stage is the one it flies behind by default; `--flow`
/// naming another flies that one, with a note naming both.
#[test]
fn a_policy_flies_behind_the_flow_stage_it_declares() {
    let d = tmp("declared");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let model = d.join("declared.p2mm");
    ok(p2m()
        .args(["model", "flow-stage"])
        .arg(root.join("fixtures/policy-range/policy.p2mm"))
        .args(["--set", "association", "--out"])
        .arg(&model)
        .output()
        .unwrap());
    let short = short_fast_row(&d);
    let run = |flow: Option<&str>| {
        let json = d.join("r.json");
        let mut c = p2m();
        c.args(["bench", "--trials", "1", "--quiet", "--no-timing", "--scenario"]).arg(&short);
        if let Some(f) = flow {
            c.args(["--flow", f]);
        }
        let o = c.arg("--json").arg(&json).arg("--controller").arg(&model).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        ok(o);
        let rows: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        (rows[0]["flow"].as_str().unwrap_or("").to_string(), err)
    };
    let (flow, err) = run(None);
    assert_eq!(flow, "association", "the declared stage, not the layout's default");
    assert!(!err.contains("note"), "{err}");
    let (flow, err) = run(Some("none"));
    assert_eq!(flow, "none");
    assert!(
        err.contains("trained behind flow stage association") && err.contains("--flow none"),
        "{err}"
    );
    // A range-flow policy trained behind a network it does not name: refused without one.
    ok(p2m()
        .args(["model", "flow-stage"])
        .arg(&model)
        .args(["--set", "network"])
        .output()
        .unwrap());
    let o = p2m()
        .args(["bench", "--trials", "1", "--quiet", "--no-timing", "--scenario"])
        .arg(&short)
        .arg("--controller")
        .arg(&model)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("int8 flow network"), "{err}");
    let (flow, _) = run(Some("models/flow-range.p2mm"));
    assert_eq!(flow, "models/flow-range.p2mm");
}
