//! `p2m fly` refuses to start on a bad configuration or model, naming the key or file, and
//! `--dry-run` says what it would connect to.

use std::path::Path;
use std::process::Command;

fn p2m(args: &[&str]) -> (i32, String, String) {
    p2m_with(args, None)
}

/// `p2m` with `P2M_FLOW_KERNELS` set to `kernels`, or unset.
fn p2m_with(args: &[&str], kernels: Option<&str>) -> (i32, String, String) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_p2m"));
    cmd.current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("..")).args(args);
    match kernels {
        Some(k) => cmd.env("P2M_FLOW_KERNELS", k),
        None => cmd.env_remove("P2M_FLOW_KERNELS"),
    };
    let out = cmd.output().expect("p2m");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write");
    p.display().to_string()
}

#[test]
fn dry_run_validates_and_names_what_is_wrong() {
    let dir = std::env::temp_dir().join(format!("p2m-flycfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = write(
        &dir,
        "good.toml",
        "[px4]\nconnection = \"serial:/dev/ttyTHS1:921600\"\n[flight]\ngoal_m = [10.0, 0.0, 2.0]\n",
    );
    let (rc, out, err) = p2m(&["fly", "--config", &good, "--dry-run"]);
    assert_eq!(rc, 0, "{err}");
    assert!(
        out.contains("valid")
            && out.contains("serial:/dev/ttyTHS1:921600")
            && out.contains("192.168.1.100"),
        "{out}"
    );

    let typo =
        write(&dir, "typo.toml", "[flight]\ngoal_m = [10.0, 0.0, 2.0]\ngoal_raduis_m = 2.0\n");
    let (rc, _, err) = p2m(&["fly", "--config", &typo, "--dry-run"]);
    assert_eq!(rc, 2);
    assert!(err.contains("typo.toml") && err.contains("goal_raduis_m"), "the key is named: {err}");

    let nogoal = write(&dir, "nogoal.toml", "");
    let (rc, _, err) = p2m(&["fly", "--config", &nogoal, "--dry-run"]);
    assert_eq!(rc, 2);
    assert!(err.contains("flight.goal_m"), "{err}");
    let (rc, _, _) = p2m(&["fly", "--config", &nogoal, "--dry-run", "--goal", "1,2,3"]);
    assert_eq!(rc, 0, "--goal gives the goal");

    // `[realtime]`: what this machine would refuse is said; under `required` it is an error.
    // Core 1023 is on no machine this runs on.
    let absent = "[flight]\ngoal_m = [10.0, 0.0, 2.0]\n[realtime]\ncpu = 1023\n";
    let rt = write(&dir, "rt.toml", absent);
    let (rc, out, err) = p2m(&["fly", "--config", &rt, "--dry-run"]);
    assert_eq!(rc, 0, "{err}");
    assert!(
        out.contains("core 1023")
            && out.contains("would fly without it: realtime.cpu: pinning the loop to core 1023"),
        "{out}"
    );
    let rt = write(&dir, "rt-required.toml", &format!("{absent}required = true\n"));
    let (rc, out, err) = p2m(&["fly", "--config", &rt, "--dry-run"]);
    assert_eq!(rc, 2, "{out}");
    assert!(err.contains("realtime.cpu") && err.contains("realtime.required"), "{err}");
    // The first core this process may run on (Linux's /proc).
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let first = status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .and_then(|l| l.trim().split([',', '-']).next().map(str::to_owned))
        .unwrap_or_else(|| "0".into());
    let text = format!("[flight]\ngoal_m = [1.0, 0.0, 2.0]\n[realtime]\ncpu = {first}\n");
    let rt = write(&dir, "rt-first.toml", &text);
    let (rc, out, err) = p2m(&["fly", "--config", &rt, "--dry-run"]);
    assert!(rc == 0 && !out.contains("would fly without it"), "core {first}: {out}{err}");
}

#[test]
fn the_dry_run_names_the_flow_kernels_and_a_bad_choice_is_refused() {
    use p2m_core::qflow::Kernels;
    let dir = std::env::temp_dir().join(format!("p2m-flykernels-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // The paper-layout policy, whose flow stage is the int8 network where `models.flow` is
    // unset.
    let base = |kernels: &str| {
        format!(
            "[models]\npolicy = \"models/paper/policy.p2mm\"\n{kernels}\
             [flight]\ngoal_m = [10.0, 0.0, 2.0]\n"
        )
    };
    let auto = write(&dir, "auto.toml", &base(""));
    let (rc, out, err) = p2m(&["fly", "--config", &auto, "--dry-run"]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains(&format!("flow kernels {} (available here: ", Kernels::best())), "{out}");
    // The environment forces the fallback path; the configuration chooses one too.
    let (rc, out, err) = p2m_with(&["fly", "--config", &auto, "--dry-run"], Some("portable"));
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("flow kernels portable ("), "{out}");
    let pinned = write(&dir, "pinned.toml", &base("flow_kernels = \"portable\"\n"));
    let (rc, out, _) = p2m(&["fly", "--config", &pinned, "--dry-run"]);
    assert_eq!(rc, 0);
    assert!(out.contains("flow kernels portable ("), "{out}");
    // A typo is refused whatever the flow stage: here the shipped policy's, association
    // with rigid bodies.
    let typo = write(
        &dir,
        "typo.toml",
        "[models]\nflow_kernels = \"avx3\"\n[flight]\ngoal_m = [10.0, 0.0, 2.0]\n",
    );
    let (rc, _, err) = p2m(&["fly", "--config", &typo, "--dry-run"]);
    assert_eq!(rc, 2);
    assert!(err.contains("models.flow_kernels") && err.contains("\"avx3\""), "{err}");
    let (rc, _, err) = p2m_with(&["fly", "--config", &auto, "--dry-run"], Some("sse9"));
    assert_eq!(rc, 2);
    assert!(err.contains("P2M_FLOW_KERNELS") && err.contains("\"sse9\""), "{err}");
    // A family this CPU lacks is refused by name, not run.
    if let Some(k) = Kernels::ALL.into_iter().find(|k| !k.available()) {
        let (rc, _, err) = p2m_with(&["fly", "--config", &auto, "--dry-run"], Some(k.name()));
        assert_eq!(rc, 2);
        assert!(err.contains(k.name()) && err.contains("not available"), "{err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The dry run names the policy's observation layout and flow stage (the shipped range-flow
/// policy on association with rigid bodies by default, a paper-layout policy on the int8 network),
/// and refuses a range-flow policy behind a flow stage that gives no change of range.
#[test]
fn the_dry_run_names_the_layout_and_refuses_a_flow_stage_without_range() {
    let dir = std::env::temp_dir().join(format!("p2m-flylayout-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let base = "[flight]\ngoal_m = [10.0, 0.0, 2.0]\n";
    let shipped = write(&dir, "shipped.toml", base);
    let (rc, out, err) = p2m(&["fly", "--config", &shipped, "--dry-run"]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("the policy reads the range-flow-4x36x6 observation"), "{out}");
    assert!(out.contains("policy models/policy.p2mm, flow association-rigid-7;"), "{out}");
    let paper = write(
        &dir,
        "paper.toml",
        &format!("[models]\npolicy = \"models/paper/policy.p2mm\"\n{base}"),
    );
    let (rc, out, err) = p2m(&["fly", "--config", &paper, "--dry-run"]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("the policy reads the paper-3x36x6 observation"), "{out}");
    assert!(out.contains("flow models/flow.p2mm;"), "{out}");
    let models = |flow: &str| {
        format!(
            "[models]\npolicy = \"fixtures/policy-range/policy.p2mm\"\nflow = \"{flow}\"\n{base}"
        )
    };
    let range = write(&dir, "range.toml", &models("models/flow-range.p2mm"));
    let (rc, out, err) = p2m(&["fly", "--config", &range, "--dry-run"]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("the policy reads the range-flow-4x36x6 observation"), "{out}");
    // Motion by association on the nearest matches gives the change of range too.
    let nearest = write(&dir, "nearest.toml", &models("association"));
    let (rc, out, err) = p2m(&["fly", "--config", &nearest, "--dry-run"]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("flow association;"), "{out}");
    // Another interval is named as such; one out of range is refused, naming the names.
    let rigid7 = write(&dir, "rigid7.toml", &models("association-rigid-7"));
    let (rc, out, err) = p2m(&["fly", "--config", &rigid7, "--dry-run"]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("flow association-rigid-7;"), "{out}");
    let typo = write(&dir, "typo.toml", &models("association-rigid-0"));
    let (rc, _, err) = p2m(&["fly", "--config", &typo, "--dry-run"]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("models.flow association-rigid-0: "), "{err}");
    assert!(err.contains("an association flow stage is named association or"), "{err}");
    for flow in ["models/flow.p2mm", "block"] {
        let bad = write(&dir, "bad.toml", &models(flow));
        let (rc, _, err) = p2m(&["fly", "--config", &bad, "--dry-run"]);
        assert_eq!(rc, 2, "{flow}");
        assert!(
            err.contains("models.policy")
                && err.contains("no change of range")
                && err.contains(flow),
            "{err}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_model_that_fails_to_load_refuses_to_start() {
    let dir = std::env::temp_dir().join(format!("p2m-flymodel-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let policy = std::fs::read(root.join("models/policy.p2mm")).expect("shipped policy");
    let cut = dir.join("truncated.p2mm");
    std::fs::write(&cut, &policy[..policy.len() / 2]).unwrap();
    let flow = std::fs::read(root.join("models/flow.p2mm")).expect("shipped flow");
    let mut bad_flow = flow.clone();
    let mid = bad_flow.len() / 2;
    bad_flow[mid] ^= 0xff;
    let bf = dir.join("flipped-flow.p2mm");
    std::fs::write(&bf, &bad_flow).unwrap();
    // No sensor, no autopilot: a refusal must come before anything is opened.
    for (key, file, cfg) in [
        (
            "models.policy",
            cut.display().to_string(),
            format!(
                "[models]\npolicy = \"{}\"\n[flight]\ngoal_m = [1.0, 0.0, 2.0]\n",
                cut.display()
            ),
        ),
        (
            "models.flow",
            bf.display().to_string(),
            // Behind the paper-layout policy, which declares an int8 network: the file's
            // damage is what is refused, not the choice of stage.
            format!(
                "[models]\npolicy = \"models/paper/policy.p2mm\"\nflow = \"{}\"\n\
                 [flight]\ngoal_m = [1.0, 0.0, 2.0]\n",
                bf.display()
            ),
        ),
    ] {
        let c = write(&dir, "m.toml", &cfg);
        for extra in [&["--dry-run"][..], &["--duration", "1"][..]] {
            let mut args = vec!["fly", "--config", &c];
            args.extend_from_slice(extra);
            let (rc, _, err) = p2m(&args);
            assert_eq!(rc, 2, "{args:?}: {err}");
            assert!(
                err.contains(key) && err.contains(&file) && !err.contains("trained behind"),
                "{args:?} names the key and the file: {err}"
            );
        }
    }
}

#[test]
fn fly_replay_and_sitl_help_explain_every_flag() {
    for (cmd, flags, long) in [
        (
            "fly",
            &[
                "--config",
                "--goal",
                "--dry-run",
                "--engage",
                "--arm",
                "--duration",
                "--exit-after-goal",
                "--record",
                "--summary",
            ][..],
            "Exit codes",
        ),
        ("replay", &["--config", "--mavlink", "--goal", "--out"][..], "deterministically"),
        (
            "sitl",
            &[
                "--row",
                "--scenario",
                "--seed",
                "--px4",
                "--sensor-ip",
                "--pilot-offboard-after",
                "--write-config",
                "--fault-lidar-stop",
                "--fault-flood",
                "--fault-leave-offboard",
            ][..],
            "socat",
        ),
    ] {
        let (rc, out, _) = p2m(&[cmd, "--help"]);
        assert_eq!(rc, 0);
        assert!(out.contains(long), "{cmd} --help has the long description: {out}");
        for f in flags {
            let line = out
                .lines()
                .position(|l| l.trim_start().starts_with(f))
                .unwrap_or_else(|| panic!("{cmd} --help lists {f}"));
            // clap puts the explanation on the flag's line or the next ones.
            let text: String = out.lines().skip(line).take(3).collect::<Vec<_>>().join(" ");
            assert!(text.split_whitespace().count() > 4, "{cmd} {f} is explained: {text}");
        }
    }
}

/// The flow stage a policy file declares is the one it flies behind where `models.flow` is
/// unset; `models.flow` naming another is refused, naming both.
#[test]
fn a_declared_flow_stage_is_flown_and_another_refused() {
    let dir = std::env::temp_dir().join(format!("p2m-flydeclared-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let policy = dir.join("declared.p2mm");
    let (rc, _, err) = p2m(&[
        "model",
        "flow-stage",
        "models/policy.p2mm",
        "--set",
        "association-rigid",
        "--out",
        policy.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    let cfg = |flow: &str| {
        format!(
            "[models]\npolicy = \"{}\"\n{flow}[flight]\ngoal_m = [10.0, 0.0, 2.0]\n",
            policy.display()
        )
    };
    let unset = write(&dir, "unset.toml", &cfg(""));
    let (rc, out, err) = p2m(&["fly", "--config", &unset, "--dry-run"]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("flow association-rigid;"), "the declared stage flies: {out}");
    assert!(out.contains("trained behind flow stage association-rigid"), "{out}");
    // The same stage however written flies; another is refused.
    let same = write(&dir, "same.toml", &cfg("flow = \"association-rigid-10\"\n"));
    let (rc, _, err) = p2m(&["fly", "--config", &same, "--dry-run"]);
    assert_eq!(rc, 0, "{err}");
    let other = write(&dir, "other.toml", &cfg("flow = \"association-rigid-7\"\n"));
    let (rc, _, err) = p2m(&["fly", "--config", &other, "--dry-run"]);
    assert_eq!(rc, 2);
    assert!(
        err.contains("models.flow association-rigid-7")
            && err.contains("trained behind association-rigid"),
        "{err}"
    );
    // A file that declares none flies its layout's default, as before.
    let (rc, out, err) = p2m(&[
        "fly",
        "--config",
        &write(
            &dir,
            "old.toml",
            &cfg("").replace(&policy.display().to_string(), "fixtures/policy-range/policy.p2mm"),
        ),
        "--dry-run",
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("does not name its flow stage: association-rigid-7"), "{out}");
    // A range-flow policy declaring a network it does not name needs models.flow.
    let (rc, _, err) = p2m(&["model", "flow-stage", policy.to_str().unwrap(), "--set", "network"]);
    assert_eq!(rc, 0, "{err}");
    let (rc, _, err) = p2m(&["fly", "--config", &unset, "--dry-run"]);
    assert_eq!(rc, 2);
    assert!(err.contains("int8 flow network") && err.contains("models.flow"), "{err}");
    let net = write(&dir, "net.toml", &cfg("flow = \"models/flow-range.p2mm\"\n"));
    let (rc, out, err) = p2m(&["fly", "--config", &net, "--dry-run"]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("flow models/flow-range.p2mm;"), "{out}");
}
