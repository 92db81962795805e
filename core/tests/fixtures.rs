//! Golden fixtures: the core against the independent NumPy reference (within the
//! tolerances of `common::tol`), and against its own recorded outputs (bit for bit, on
//! every target this test runs on: x86_64 and, in CI, aarch64 under qemu).
//!
//! A plain `main` (`harness = false`): libtest's runner from Debian's Rust 1.96 spins
//! forever under Debian's qemu-aarch64 7.2 before running the first test (even an empty
//! `assert_eq!(1 + 1, 2)`), while ordinary binaries run fine; this binary runs on both.

mod common;

use common::*;
use p2m_core::qflow::Kernels;

fn close(what: &str, case: &str, got: &[f32], want: &[f32], tol: f64) -> usize {
    assert_eq!(got.len(), want.len(), "{case}/{what}: length");
    let mut bad = Vec::new();
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        if (*g as f64 - *w as f64).abs() > tol {
            bad.push((i, *g, *w));
        }
    }
    assert!(
        bad.is_empty(),
        "{case}/{what}: {} values off by more than {tol}; first: {:?}",
        bad.len(),
        &bad[..bad.len().min(5)]
    );
    got.len()
}

fn bits(what: &str, case: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{case}/{what}: length");
    let bad: Vec<_> = got
        .iter()
        .zip(want)
        .enumerate()
        .filter(|(_, (g, w))| g.to_bits() != w.to_bits())
        .map(|(i, (g, w))| (i, *g, *w))
        .take(5)
        .collect();
    assert!(
        bad.is_empty(),
        "{case}/{what}: not bit-identical to the recorded core output; first: {bad:?}"
    );
}

fn every_case_matches_the_reference_and_the_recorded_core() {
    let names = case_names();
    assert!(names.len() >= 10, "cases.txt lists {} cases", names.len());
    for name in &names {
        let dir = fixtures_dir().join(name);
        let out = run_case(&dir);
        let window = has(&dir, "ticks");
        let tol = if window { tol::WINDOW_DIST_M } else { tol::RAYCAST_DIST_M };

        // Against the independent reference.
        assert_eq!(out.counts, i64s(&dir, "ref_counts"), "{name}: drop counts / kept");
        close("fine", name, &out.fine, &f32s(&dir, "ref_fine"), tol);
        close("dmap", name, &out.dmap, &f32s(&dir, "ref_dmap"), tol::map(tol));
        close("frame", name, &out.frame, &f32s(&dir, "ref_frame"), tol::frame(tol));
        if !window {
            let want = i32s(&dir, "ref_bins");
            let bad: Vec<_> = out
                .bins
                .iter()
                .zip(&want)
                .enumerate()
                .filter(|(_, (g, w))| g != w)
                .map(|(i, (g, w))| (i, points(&dir)[i], *g, *w))
                .take(5)
                .collect();
            assert!(bad.is_empty(), "{name}: partition / drop reason differs: {bad:?}");
        }

        // Against the core's own recorded outputs, bit for bit.
        bits("fine", name, &out.fine, &f32s(&dir, "core_fine"));
        bits("dmap", name, &out.dmap, &f32s(&dir, "core_dmap"));
        bits("frame", name, &out.frame, &f32s(&dir, "core_frame"));
        assert_eq!(out.counts, i64s(&dir, "core_counts"), "{name}: recorded counts");
        if window {
            bits("flow", name, &out.flow, &f32s(&dir, "core_flow"));
        } else {
            assert_eq!(out.bins, i32s(&dir, "core_bins"), "{name}: recorded bins");
        }
    }
}

fn the_fixture_set_covers_what_it_claims() {
    let dir = fixtures_dir();
    let counts = |c: &str| i64s(&dir.join(c), "ref_counts");
    // Bad points of every kind are present and counted.
    let mixed = counts("random_mixed");
    assert!(mixed[..6].iter().all(|c| *c > 0), "random_mixed lacks a drop reason: {mixed:?}");
    let all_bad = counts("all_bad");
    assert_eq!(all_bad[6], 0);
    assert!(f32s(&dir.join("all_bad"), "ref_fine").iter().all(|d| *d == 10.0));
    // Saturated: every partition occupied.
    assert!(f32s(&dir.join("saturated"), "ref_fine").iter().all(|d| *d < 0.4));
    // Moving: the window is exercised (ticks beyond the window length).
    assert!(f64s(&dir.join("moving"), "ticks").len() / 4 > 5);
}

fn policy_matches_the_reference_and_the_recorded_core() {
    for (name, layout) in POLICY_FIXTURES {
        policy_fixture_matches(name, layout);
    }
}

fn policy_fixture_matches(name: &str, layout: p2m_core::nn::ObsLayout) {
    let dir = policy_fixture_dir(name);
    let got = run_policy(&dir, layout);
    let want = f32s(&dir, "ref_action");
    assert_eq!(got.len(), want.len());
    assert!(got.len() >= 3000, "at least 1 000 observations");
    let mut worst = 0.0f64;
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        let err = (*g as f64 - *w as f64).abs();
        let tol = tol::POLICY_ABS + tol::POLICY_REL * (*w as f64).abs();
        assert!(err <= tol, "{name} action {i}: core {g} reference {w} (tolerance {tol})");
        worst = worst.max(err);
    }
    println!("fixtures: {name} ({layout}), worst |core - reference| = {worst:.2e}");
    bits("policy", name, &got, &f32s(&dir, "core_action"));
}

/// Every kernel family this CPU and build have (`P2M_FLOW_KERNELS=<name>` runs just that
/// one, and fails where it is not available).
fn flow_families() -> Vec<Kernels> {
    match std::env::var("P2M_FLOW_KERNELS") {
        Ok(name) => {
            let k = Kernels::from_name(&name).unwrap_or_else(|| panic!("P2M_FLOW_KERNELS={name}"));
            assert!(k.available(), "P2M_FLOW_KERNELS={name}: not on this CPU or build");
            vec![k]
        }
        Err(_) => Kernels::ALL.into_iter().filter(|k| k.available()).collect(),
    }
}

fn flow_network_matches_the_recorded_core() {
    let families = flow_families();
    for (name, _, outputs) in FLOW_FIXTURES {
        let dir = flow_dir(name);
        let pairs = bytes_len(&dir, "stacks") / (2 * FLOW_STACK);
        assert!(pairs >= 16, "{name}: at least 16 pairs: {pairs}");
        for &k in &families {
            let (acc, raw) = run_flow(&dir, k);
            assert_eq!(acc.len(), pairs * outputs * 48 * 8, "{name}: {outputs} outputs");
            assert_eq!(acc, i32s(&dir, "core_acc"), "{name}, {k}: d3 accumulators, bit for bit");
            bits(name, k.name(), &raw, &f32s(&dir, "core_raw"));
            assert!(acc.iter().filter(|&&a| a != 0).count() > acc.len() / 2, "{name}: idle");
        }
    }
    println!("fixtures: flow networks (both forms) bit for bit on the {families:?} kernels");
}

/// One tick of `fixtures/capi/ticks.bin` (written by `fixtures/record`'s `capi_ticks`).
struct CapiTick {
    now_us: i64,
    state: p2m_core::VehicleState,
    goal: [f32; 3],
    points: Vec<[f32; 3]>,
}

fn capi_ticks() -> Vec<CapiTick> {
    let b =
        std::fs::read(fixtures_dir().join("../capi/ticks.bin")).expect("fixtures/capi/ticks.bin");
    let mut rest: &[u8] = &b;
    let mut take = |n: usize| {
        let (s, r) = rest.split_at(n);
        rest = r;
        s
    };
    let mut ticks = Vec::new();
    for _ in 0..80 {
        let now_us = i64::from_le_bytes(take(8).try_into().unwrap());
        let time_us = i64::from_le_bytes(take(8).try_into().unwrap());
        let f: Vec<f32> =
            (0..13).map(|_| f32::from_le_bytes(take(4).try_into().unwrap())).collect();
        let n = u32::from_le_bytes(take(4).try_into().unwrap()) as usize;
        let points = (0..n)
            .map(|_| core::array::from_fn(|_| f32::from_le_bytes(take(4).try_into().unwrap())))
            .collect();
        let state = p2m_core::VehicleState {
            time_us,
            position_m: [f[0], f[1], f[2]],
            velocity_m_s: [f[3], f[4], f[5]],
            attitude: p2m_core::Quat::from_wxyz([f[6], f[7], f[8], f[9]]),
        };
        ticks.push(CapiTick { now_us, state, goal: [f[10], f[11], f[12]], points });
    }
    assert!(rest.is_empty(), "fixtures/capi/ticks.bin: {} bytes after 80 ticks", rest.len());
    ticks
}

/// The recorded ticks through `p`: each command's bytes as the C ABI writes them.
fn replay_capi<E: p2m_core::FlowEstimator>(
    p: &mut p2m_core::Pipeline<E>,
    ticks: &[CapiTick],
) -> (Vec<u8>, usize) {
    let (mut out, mut policy) = (Vec::new(), 0);
    for t in ticks {
        let b = [p2m_core::PointBatch {
            time_us: t.now_us,
            pose: p2m_core::Pose { position_m: t.state.position_m, attitude: t.state.attitude },
            points: &t.points,
        }];
        let c = p.tick(t.now_us, &b, &t.state, t.goal);
        let flags = c.status.flags();
        policy += usize::from(flags & p2m_core::pipeline::FLAG_POLICY_COMMAND != 0);
        c.accel_m_s2.iter().for_each(|v| out.extend(v.to_le_bytes()));
        out.extend(flags.to_le_bytes());
    }
    (out, policy)
}

/// The whole tick on the C ABI fixture's sequence, for each flow stage: block matching, the
/// range-flow network, and motion by association behind either layout, bit for bit against
/// the commands recorded on x86_64 (`fixtures/capi/expected*.bin`).
fn pipeline_ticks_match_the_recorded_commands() {
    // On the main thread (8 MiB of stack for the pipelines on their way into their boxes):
    // a spawned thread never starts under Debian's qemu-aarch64 7.2 (as libtest's do not).
    use p2m_core::{BlockMatcher, GeometryConfig, Pipeline};
    let ticks = capi_ticks();
    let read = |p: &str| std::fs::read(fixtures_dir().join("..").join(p)).expect(p);
    let (paper, range) = (read("policy/policy.p2mm"), read("policy-range/policy.p2mm"));
    let cfg = GeometryConfig::DEFAULT;
    let check = |what: &str, (got, policy): (Vec<u8>, usize), file: &str| {
        assert!(got == read(file), "{what}: the commands differ from {file}");
        assert!(policy >= 40, "{what}: {policy} policy commands in 80 ticks");
        println!(
            "fixtures: pipeline tick, {what}: 80 ticks ({policy} policy commands) bit for bit"
        );
    };
    let mut p = Box::new(Pipeline::blank(BlockMatcher::new()));
    p.configure(&cfg, &paper).unwrap();
    check("block matching", replay_capi(&mut p, &ticks), "capi/expected.bin");
    drop(p);
    let mut q = Box::new(Pipeline::blank(p2m_core::qflow::QFlow::ZERO));
    q.estimator_mut().load(&read("../models/flow-range.p2mm")).unwrap();
    q.configure(&cfg, &range).unwrap();
    check("range-flow network", replay_capi(&mut q, &ticks), "capi/expected_range.bin");
    drop(q);
    use p2m_core::assoc::{AssocConfig, Associator};
    // Rigid bodies fly other commands than the nearest matches on these ticks (else the
    // recorder could have recorded one config twice).
    assert_ne!(read("capi/expected_assoc.bin"), read("capi/expected_assoc_rigid.bin"));
    assert_ne!(read("capi/expected_assoc_rigid.bin"), read("capi/expected_assoc_rigid7.bin"));
    let rigid7 = AssocConfig::named("association-rigid-7").unwrap();
    for (policy, assoc, file) in [
        (&range, AssocConfig::DEFAULT, "capi/expected_assoc.bin"),
        (&paper, AssocConfig::DEFAULT, "capi/expected_assoc_paper.bin"),
        (&range, AssocConfig::RIGID, "capi/expected_assoc_rigid.bin"),
        (&range, rigid7, "capi/expected_assoc_rigid7.bin"),
    ] {
        let mut a = Box::new(Pipeline::blank(Associator::new(assoc).unwrap()));
        a.configure(&cfg, policy).unwrap();
        check(&format!("association, {file}"), replay_capi(&mut a, &ticks), file);
    }
}

fn main() {
    declare_what_std_detects();
    let checks: [(&str, fn()); 5] = [
        ("pipeline_ticks_match_the_recorded_commands", pipeline_ticks_match_the_recorded_commands),
        ("flow_network_matches_the_recorded_core", flow_network_matches_the_recorded_core),
        (
            "policy_matches_the_reference_and_the_recorded_core",
            policy_matches_the_reference_and_the_recorded_core,
        ),
        (
            "every_case_matches_the_reference_and_the_recorded_core",
            every_case_matches_the_reference_and_the_recorded_core,
        ),
        ("the_fixture_set_covers_what_it_claims", the_fixture_set_covers_what_it_claims),
    ];
    for (name, f) in checks {
        f();
        println!("fixtures: {name} ... ok");
    }
    println!(
        "fixtures: {} cases, all checks passed on {}",
        case_names().len(),
        std::env::consts::ARCH
    );
}
