//! The policy trainer's parts: its configuration, its datasets, the teacher and the export
//! of the trained network to the core.

use p2m_core::nn::{ACTION_LEN, STATE_LEN};
use p2m_sim::episode::fly;
use p2m_sim::scenario::builtin;
use p2m_train::imitation::{
    collect, Dataset, FlowSpec, Job, MapLabels, StudentFlow, Teacher, LIDAR_LEN,
};
use p2m_train::policy_train::{core_agreement, jobs, Config};
use p2m_train::policynet::{PolicyNet, TCH_VS_CORE_M_S2};
use std::path::Path;

fn root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

/// A variant's own outputs and run directory, all named `name`: training it resumes
/// nothing of another run and overwrites none of its files.
fn assert_outputs(c: &Config, name: &str) {
    assert_eq!(
        (c.out.as_path(), c.onnx.as_path(), c.card.as_path(), c.run_dir.as_path()),
        (
            Path::new(&format!("models/{name}.p2mm")),
            Path::new(&format!("models/{name}.onnx")),
            Path::new(&format!("models/{name}.md")),
            Path::new(&format!("out/train/{name}"))
        )
    );
}

/// The seed, threads, PPO and expert settings of `c` are `base`'s.
fn assert_same_run_settings(c: &Config, base: &Config) {
    assert_eq!(
        (c.seed, c.threads, &c.ppo, c.expert_visible_only),
        (base.seed, base.threads, &base.ppo, base.expert_visible_only)
    );
}

fn shipped_config() -> String {
    std::fs::read_to_string(root().join("train/policy.toml")).unwrap()
}

#[test]
fn the_shipped_configurations_parse_and_typos_name_their_key() {
    let text = shipped_config();
    let read = |f: &str| std::fs::read_to_string(root().join(f)).unwrap();
    let parse = |f: &str| Config::parse(&read(f), f).unwrap();
    let c = parse("train/paper/policy.toml");
    assert!(c.stage.len() >= 2 && c.stage[0].beta == 1.0);
    assert_eq!(c.layout(), Some(p2m_core::nn::ObsLayout::Paper), "the paper's observation");
    assert_eq!(c.flow, "models/flow.p2mm");
    assert_eq!(c.flow_stage(), "network", "its models declare an int8 flow network");
    let n = parse("train/paper/policy-noflow.toml");
    assert_eq!(n.flow, "none");
    assert_eq!(n.flow_stage(), "none");
    // The ablation differs from the paper-layout policy in the flow and the outputs only.
    assert_eq!((&n.worlds, &n.fit, &n.stage, &n.eval), (&c.worlds, &c.fit, &c.stage, &c.eval));
    assert_eq!((n.map_teacher, n.map_teacher_knows_motion), (c.map_teacher, false));
    // The experiment with a teacher knowing the motion differs in that and the outputs.
    let m = parse("train/policy-motion.toml");
    assert!(m.map_teacher && m.map_teacher_knows_motion && !c.map_teacher_knows_motion);
    assert_eq!((&m.flow, &m.worlds, &m.fit, &m.stage), (&c.flow, &c.worlds, &c.fit, &c.stage));
    // The range-flow policy: the observation, its flow network and the knowing teacher.
    let rt = read("train/policy-range.toml");
    let r = Config::parse(&rt, "policy-range.toml").unwrap();
    assert_eq!(r.layout(), Some(p2m_core::nn::ObsLayout::RangeFlow));
    assert_eq!(r.flow, "models/flow-range.p2mm");
    assert!(r.map_teacher && r.map_teacher_knows_motion);
    assert_eq!((&r.worlds, &r.fit, &r.stage, &r.eval), (&c.worlds, &c.fit, &c.stage, &c.eval));
    // The default until 2026-12-25: that observation and teacher on motion by association
    // with rigid bodies, the range-flow policy's stages and more of DAgger.
    let a = parse("train/policy-rigid10.toml");
    assert_eq!(a.layout(), Some(p2m_core::nn::ObsLayout::RangeFlow));
    assert_eq!(a.flow, "association-rigid");
    assert_eq!(a.flow_spec(), Ok(FlowSpec::Association(p2m_core::assoc::AssocConfig::RIGID)));
    assert!(a.map_teacher && a.map_teacher_knows_motion);
    assert_eq!((&a.worlds, &a.fit, &a.eval), (&c.worlds, &c.fit, &c.eval));
    assert!(a.stage.len() > r.stage.len() && a.stage[..r.stage.len()] == r.stage[..]);
    assert_outputs(&a, "policy-rigid10");
    // Its ablation without flow differs in the flow and the outputs only.
    let an = parse("train/policy-noflow.toml");
    assert_eq!(an.flow, "none");
    assert_eq!(an.layout(), a.layout());
    assert_eq!(
        (&an.worlds, &an.fit, &an.stage, &an.eval, an.map_teacher, an.map_teacher_knows_motion),
        (&a.worlds, &a.fit, &a.stage, &a.eval, a.map_teacher, a.map_teacher_knows_motion)
    );
    // The same recipe on the nearest matches (the default before rigid bodies) differs in
    // the flow and the outputs only, and its flow stage is the nearest matches.
    let g = parse("train/policy-nearest.toml");
    assert_eq!(g.flow, "association");
    assert_eq!(g.flow_spec(), Ok(FlowSpec::Association(p2m_core::assoc::AssocConfig::DEFAULT)));
    assert_eq!(
        (&g.obs, &g.worlds, &g.fit, &g.stage, &g.eval, g.map_teacher, g.map_teacher_knows_motion),
        (&a.obs, &a.worlds, &a.fit, &a.stage, &a.eval, a.map_teacher, a.map_teacher_knows_motion)
    );
    assert_outputs(&g, "policy-nearest");
    // That recipe over 7 ticks: the flow stage and the outputs differ, nothing else.
    let r7 = parse("train/policy-rigid7.toml");
    assert_eq!(r7.flow, "association-rigid-7");
    assert_eq!(r7.flow_stage(), "association-rigid-7");
    let rigid7 =
        p2m_core::assoc::AssocConfig { gap_ticks: 7, ..p2m_core::assoc::AssocConfig::RIGID };
    assert_eq!(r7.flow_spec(), Ok(FlowSpec::Association(rigid7)));
    assert_eq!(
        (
            &r7.obs,
            &r7.worlds,
            &r7.fit,
            &r7.stage,
            &r7.eval,
            r7.map_teacher,
            r7.map_teacher_knows_motion
        ),
        (&a.obs, &a.worlds, &a.fit, &a.stage, &a.eval, a.map_teacher, a.map_teacher_knows_motion)
    );
    assert_same_run_settings(&r7, &a);
    assert_outputs(&r7, "policy-rigid7");
    // The shipped policy (the default): the same on 7 ticks with the teacher reading the
    // change of range, so the teacher and the outputs differ, nothing else; its outputs are
    // the shipped names and its run directory `out/train/policy`.
    let rd = Config::parse(&text, "policy.toml").unwrap();
    assert_eq!(rd.layout(), Some(p2m_core::nn::ObsLayout::RangeFlow), "the default");
    assert!(rd.map_teacher && rd.map_teacher_reads_range && !rd.map_teacher_knows_motion);
    assert!(!r7.map_teacher_reads_range && !a.map_teacher_reads_range);
    assert_eq!((rd.map_labels(), r7.map_labels()), (MapLabels::ReadsRange, MapLabels::KnowsMotion));
    assert_eq!(
        (&rd.flow, &rd.obs, &rd.worlds, &rd.fit, &rd.stage, &rd.eval),
        (&r7.flow, &r7.obs, &r7.worlds, &r7.fit, &r7.stage, &r7.eval)
    );
    assert_same_run_settings(&rd, &r7);
    assert_outputs(&rd, "policy");
    // Its ablation without flow differs in the flow and the outputs only: its teacher reads
    // the same zero channels, so its labels stay a function of the student's input.
    let rn = parse("train/policy-noflow-reads.toml");
    assert_eq!(rn.flow, "none");
    assert_eq!(rn.flow_spec(), Ok(FlowSpec::None));
    assert_eq!(rn.map_labels(), MapLabels::ReadsRange);
    assert_eq!(
        (&rn.obs, &rn.worlds, &rn.fit, &rn.stage, &rn.eval),
        (&rd.obs, &rd.worlds, &rd.fit, &rd.stage, &rd.eval)
    );
    assert_same_run_settings(&rn, &rd);
    assert_eq!(
        (rn.out.as_path(), rn.onnx.as_path(), rn.card.as_path(), rn.run_dir.as_path()),
        (
            Path::new("models/ablations/policy-noflow-reads.p2mm"),
            Path::new("models/ablations/policy-noflow-reads.onnx"),
            Path::new("models/ablations/policy-noflow-reads.md"),
            Path::new("out/train/policy-noflow-reads")
        )
    );
    // Reading the change of range needs the map teacher, not knowing the motion, and the
    // range-flow layout.
    let reads = &text;
    for (from, to) in [
        ("map_teacher_knows_motion = false", "map_teacher_knows_motion = true"),
        ("map_teacher = true", "map_teacher = false"),
        ("obs = \"range-flow\"", "obs = \"paper\""),
    ] {
        let e = Config::parse(&reads.replacen(from, to, 1), "p.toml").unwrap_err();
        assert!(e.contains("key `map_teacher_reads_range`"), "{to}: {e}");
    }
    let e = Config::parse(
        &text.replacen("flow = \"association-rigid-7\"\n", "flow = \"association-rigid-0\"\n", 1),
        "p.toml",
    )
    .and_then(|c| c.flow_spec().map(|_| ()))
    .unwrap_err();
    assert!(e.contains("association-rigid-0: ") && e.contains("flow stage is named"), "{e}");
    let e = Config::parse(&rt.replacen("obs = \"range-flow\"\n", "obs = \"range\"\n", 1), "p.toml")
        .unwrap_err();
    assert!(e.contains("key `obs`") && e.contains("\"range\""), "{e}");

    let e = Config::parse(&text.replacen("noise_m_s2", "noise_ms2", 1), "p.toml").unwrap_err();
    assert!(e.starts_with("p.toml: key `stage[0]") && e.contains("noise_ms2"), "{e}");
    let e = Config::parse(&text.replacen("beta = 0.5", "beta = 1.5", 1), "p.toml").unwrap_err();
    assert!(e.contains("key `stage[1].beta`") && e.contains("1.5"), "{e}");
    let e = Config::parse(&text.replacen("weight = 2", "weight = 0", 1), "p.toml").unwrap_err();
    assert!(e.contains("key `worlds[1].weight`"), "{e}");
    let e = Config::parse(&text.replacen("batch = 256", "batch = \"x\"", 1), "p.toml").unwrap_err();
    assert!(e.contains("key `fit.batch`"), "{e}");
    let e = Config::parse(&text.replacen("rotate_bins = 3", "rotate_bins = 19", 1), "p.toml")
        .unwrap_err();
    assert!(e.contains("key `fit.rotate_bins`") && e.contains("19"), "{e}");
    let e = Config::parse(&text.replacen("avoid_weight = 4.0", "avoid_weight = -1.0", 1), "p.toml")
        .unwrap_err();
    assert!(e.contains("key `fit.avoid_weight`"), "{e}");
    // The map planner's known motion needs the map planner.
    let knows = read("train/policy-rigid10.toml");
    let no_map = knows.replacen("map_teacher = true", "map_teacher = false", 1).replacen(
        "map_teacher_knows_motion = true\n",
        "",
        1,
    );
    let no_map = format!("map_teacher_knows_motion = true\n{no_map}");
    let e = Config::parse(&no_map, "p.toml").unwrap_err();
    assert!(e.contains("key `map_teacher_knows_motion`"), "{e}");
    // The r_dobs ablations (train/dobs-ablation.sh): the paper-layout configuration and the
    // PPO section, with each convention the script writes into it.
    let ppo = read("train/ppo-section.toml");
    let paper = read("train/paper/policy.toml");
    for dobs in ["paper", "off", "release"] {
        let section = ppo.replace("dobs = \"paper\"", &format!("dobs = \"{dobs}\""));
        let a = Config::parse(&format!("{paper}\n{section}"), "ppo.toml").unwrap();
        let p = a.ppo.as_ref().unwrap();
        assert_eq!(p.dobs, dobs);
        assert!(p.dobs().is_ok());
        assert_eq!((&a.worlds, &a.fit, &a.stage, &a.eval), (&c.worlds, &c.fit, &c.stage, &c.eval));
    }
}

#[test]
fn stage_flights_are_seeded_and_follow_the_weights() {
    let c = Config::parse(&shipped_config(), "p").unwrap();
    let w: Vec<_> = c
        .worlds
        .iter()
        .map(|w| (p2m_sim::scenario::Scenario::load(&root().join(&w.scenario)).unwrap(), w.weight))
        .collect();
    let a = jobs(&w, 0, 1, 40);
    let b = jobs(&w, 0, 1, 40);
    let seeds = |j: &[Job]| j.iter().map(|j| j.seed).collect::<Vec<_>>();
    assert_eq!(seeds(&a), seeds(&b));
    assert_ne!(seeds(&a), seeds(&jobs(&w, 0, 2, 40)), "each stage flies other worlds");
    assert_ne!(seeds(&a), seeds(&jobs(&w, 1, 1, 40)), "and each seed");
    // Every whole cycle of flights holds each world as often as its weight says.
    let total: usize = w.iter().map(|x| x.1 as usize).sum();
    let cycle = jobs(&w, 0, 1, 3 * total);
    for (s, weight) in &w {
        let n = cycle.iter().filter(|j| j.scenario.name == s.name).count();
        assert_eq!(n, 3 * *weight as usize, "{}", s.name);
    }
}

#[test]
fn datasets_round_trip_and_truncated_files_are_refused() {
    let n = 3;
    let d = Dataset {
        lidar: (0..n * LIDAR_LEN).map(|i| i as f32 * 0.5).collect(),
        state: (0..n * STATE_LEN).map(|i| -(i as f32)).collect(),
        action: (0..n * ACTION_LEN).map(|i| i as f32 + 0.25).collect(),
    };
    let dir = std::env::temp_dir().join(format!("p2m-train-ds-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("d.data");
    d.save(&f).unwrap();
    assert_eq!(Dataset::load(&f).unwrap(), d);
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() - 4]).unwrap();
    assert!(Dataset::load(&f).unwrap_err().to_string().contains("truncated"));
    std::fs::write(&f, b"P2MFLOW1xxxxxxxx").unwrap();
    assert!(Dataset::load(&f).unwrap_err().to_string().contains("not a p2m imitation dataset"));
}

/// A teacher with beta 1 and no noise flies the expert's own flight, tick for tick (the
/// expert keeps its plan on the ticks it flies), and records one sample per tick with
/// complete inputs, labelled with what flew.
#[test]
fn a_teacher_records_the_students_inputs_with_the_experts_labels() {
    let scn = builtin("t1-7d7s").unwrap();
    let flow = std::fs::read(root().join("models/flow.p2mm")).unwrap();
    let student = PolicyNet::new(3, tch::Device::Cpu).model_file("network").unwrap();
    let job = Job { scenario: scn.clone(), seed: 11 };
    let make = |j: &Job| {
        Teacher::new(
            &student,
            StudentFlow::load(&FlowSpec::Model(flow.clone()))?,
            &j.scenario,
            1.0,
            0.0,
            5,
        )
    };
    let (d, flights) = collect(std::slice::from_ref(&job), 1, &make, &|| {}).unwrap();
    let mut expert = p2m_sim::expert::Expert::default();
    let alone = fly(&scn, 11, &mut expert, false);
    assert_eq!(flights[0].outcome, alone.outcome);
    assert_eq!(flights[0].duration_s, alone.duration_s);
    assert_eq!(flights[0].path_length_m, alone.path_length_m, "the same path, to the bit");
    assert_eq!(flights[0].min_clearance_m, alone.min_clearance_m);
    let ticks = (flights[0].duration_s / 0.02).round() as usize;
    // Every controller tick but the first (no LiDAR yet) is a sample.
    assert_eq!(d.len(), ticks - 1, "{} samples, {} ticks", d.len(), ticks);
    assert_eq!(d.lidar.len(), d.len() * LIDAR_LEN);
    // The last-action input is the expert's previous command: what really flew; the
    // labels are its horizontal command and the vertical damping.
    for i in 1..d.len().min(200) {
        for k in 0..2 {
            let last = d.state[i * STATE_LEN + 6 + k];
            assert!((last - d.action[(i - 1) * ACTION_LEN + k] / 10.0).abs() < 1e-6, "sample {i}");
        }
        let vz = f64::from(d.state[i * STATE_LEN + 5]) * 5.0;
        let want = p2m_train::imitation::vertical_label(vz);
        assert!((f64::from(d.action[i * ACTION_LEN + 2]) - want).abs() < 1e-4, "sample {i}");
    }
    // The distance map is the core's: values in [0, 1], some obstacle in view.
    let dmap = &d.lidar[..216];
    assert!(dmap.iter().all(|v| (0.0..=1.0).contains(v)) && dmap.iter().any(|&v| v > 0.0));

    // In a DAgger flight (beta 0.5, noise), replanned from the velocity flown on every
    // tick, the expert's labels jump more from one tick to the next than the plan it keeps
    // (1.29x on this flight).
    let (flow, student) = (&flow, &student);
    let dagger = |every: bool| {
        move |j: &Job| {
            let flow = StudentFlow::load(&FlowSpec::Model(flow.clone()))?;
            let mut t = Teacher::new(student, flow, &j.scenario, 0.5, 1.0, 5)?;
            t.relabel_every_tick = every;
            Ok(t)
        }
    };
    let (d, _) = collect(std::slice::from_ref(&job), 1, &dagger(false), &|| {}).unwrap();
    let (r, _) = collect(std::slice::from_ref(&job), 1, &dagger(true), &|| {}).unwrap();
    let jumps = |d: &Dataset| {
        let a = &d.action;
        (1..d.len())
            .map(|i| f64::from((a[i * 3] - a[i * 3 - 3]).hypot(a[i * 3 + 1] - a[i * 3 - 2])))
            .sum::<f64>()
            / d.len() as f64
    };
    let (own, every) = (jumps(&d), jumps(&r));
    assert!(every > 1.15 * own, "mean label jump: own plan {own:.3}, every tick {every:.3} m/s^2");
}

/// One flight of `row` (trial seed `seed`) flown and labelled by the map planner planning
/// with `teach`, with an untrained student: the row, the planner's settings, the recording
/// and the flight.
fn map_taught(
    row: &str,
    seed: u64,
    teach: MapLabels,
) -> (
    p2m_sim::scenario::Scenario,
    p2m_sim::mapplan::MapPlannerParams,
    Dataset,
    Vec<p2m_sim::episode::Flight>,
) {
    use p2m_core::nn::ObsLayout;
    let scn = builtin(row).unwrap();
    let (spec, layout) = if teach == MapLabels::ReadsRange {
        let rigid7 = p2m_core::assoc::AssocConfig::named("association-rigid-7").unwrap();
        (FlowSpec::Association(rigid7), ObsLayout::RangeFlow)
    } else {
        (FlowSpec::Model(std::fs::read(root().join("models/flow.p2mm")).unwrap()), ObsLayout::Paper)
    };
    let stage = if teach == MapLabels::ReadsRange { "association-rigid-7" } else { "network" };
    let student = PolicyNet::with_layout(3, tch::Device::Cpu, layout).model_file(stage).unwrap();
    let job = Job { scenario: scn.clone(), seed };
    let prm = p2m_sim::mapplan::MapPlannerParams::default();
    let make = |j: &Job| {
        let flow = StudentFlow::load(&spec)?;
        let mut t = Teacher::new(&student, flow, &j.scenario, 1.0, 0.0, 5)?;
        t.map = Some(prm);
        t.map_labels = teach;
        Ok(t)
    };
    let (d, flights) = collect(std::slice::from_ref(&job), 1, &make, &|| {}).unwrap();
    (scn, prm, d, flights)
}

/// Sample `i` of a recording: the policy's LiDAR input and state.
fn sample(d: &Dataset, i: usize) -> (p2m_core::nn::Lidar, [f32; STATE_LEN]) {
    let mut lidar: p2m_core::nn::Lidar = [[[0.0; 6]; 36]; p2m_core::nn::OBS_C_MAX];
    for (k, v) in lidar.as_flattened_mut().as_flattened_mut().iter_mut().enumerate() {
        *v = d.lidar[i * LIDAR_LEN + k];
    }
    let state = d.state[i * STATE_LEN..][..STATE_LEN].try_into().unwrap();
    (lidar, state)
}

/// Sample `i`'s horizontal label is the planner's command `want`.
fn assert_label(d: &Dataset, i: usize, want: [f64; 3]) {
    for k in 0..2 {
        let got = f64::from(d.action[i * ACTION_LEN + k]);
        assert!((got - want[k]).abs() < 1e-4, "sample {i}: label {got}, planner {}", want[k]);
    }
}

/// Taught by the map planner, every label is the planner's command on the very input
/// recorded with it (so a network can fit it exactly), and the teacher flies those labels.
#[test]
fn the_map_teachers_labels_are_a_function_of_the_recorded_input() {
    let (scn, prm, d, flights) = map_taught("t1-7d7s", 11, MapLabels::Input);
    assert!(d.len() > 100, "{} samples", d.len());
    let mut moved = 0;
    for i in 0..d.len() {
        let (lidar, state) = sample(&d, i);
        let want = p2m_sim::mapplan::plan(&prm, &scn.vehicle, &lidar, &state);
        assert_label(&d, i, want);
        // What flew is the label: the next sample's last action.
        if i + 1 < d.len() {
            let last = f64::from(d.state[(i + 1) * STATE_LEN + 6]) * 10.0;
            assert!((last - want[0]).abs() < 1e-3, "sample {i}");
        }
        moved += usize::from(want[0].hypot(want[1]) > 1.0);
    }
    assert!(moved > 50, "the planner commanded something on {moved} ticks");
    assert!(flights[0].path_length_m > 5.0, "it flew: {:?}", flights[0].outcome);
}

/// Reading the change of range (`map_teacher_reads_range`), every label is the planner's
/// command on the recorded input with each disc's motion along the line of sight from that
/// input's fourth channel, and among movers it differs from the planner's without it.
#[test]
fn the_map_teacher_reading_the_range_labels_from_the_recorded_input() {
    use p2m_core::dims::FLOW_SCALE_RANGE_M;
    use p2m_core::rangeflow::RangeChange;
    let (scn, prm, d, _) = map_taught("t1-25d", 4, MapLabels::ReadsRange);
    assert!(d.len() > 100, "{} samples", d.len());
    let mut differ = 0;
    for i in 0..d.len() {
        let (lidar, state) = sample(&d, i);
        let mut range = RangeChange(lidar[3]);
        range.0.iter_mut().flatten().for_each(|x| *x *= FLOW_SCALE_RANGE_M);
        let want = p2m_sim::mapplan::plan_with_range(&prm, &scn.vehicle, &lidar, &state, &range);
        assert_label(&d, i, want);
        let blind = p2m_sim::mapplan::plan(&prm, &scn.vehicle, &lidar, &state);
        differ += usize::from((want[0] - blind[0]).hypot(want[1] - blind[1]) > 0.5);
    }
    assert!(differ > 0, "the change of range changed no label of {}", d.len());
}

/// Knowing the motion (`map_teacher_knows_motion`), the map planner's labels part from the
/// ones it would give on the input alone where movers are in view.
#[test]
fn the_map_teacher_knowing_the_motion_labels_otherwise_among_movers() {
    let (scn, prm, d, _) = map_taught("t1-25d", 4, MapLabels::KnowsMotion);
    assert!(d.len() > 100, "{} samples", d.len());
    let mut differ = 0;
    for i in 0..d.len() {
        let (lidar, state) = sample(&d, i);
        let blind = p2m_sim::mapplan::plan(&prm, &scn.vehicle, &lidar, &state);
        let got = [0, 1].map(|k| f64::from(d.action[i * ACTION_LEN + k]));
        assert!(got.iter().all(|x| x.is_finite()), "sample {i}: {got:?}");
        differ += usize::from((got[0] - blind[0]).hypot(got[1] - blind[1]) > 0.5);
    }
    assert!(differ * 20 > d.len(), "labels differ on {differ} of {} ticks", d.len());
}

/// Both observation layouts: the exported file declares the network's, and the core runs
/// it as the network does (the range-flow one reading the fourth channel, the paper's not).
#[test]
fn the_exported_policy_is_the_trained_network_in_the_core() {
    use p2m_core::nn::ObsLayout;
    for layout in ObsLayout::ALL {
        exported_matches_core(layout);
    }
}

fn exported_matches_core(layout: p2m_core::nn::ObsLayout) {
    let net = PolicyNet::with_layout(7, tch::Device::Cpu, layout);
    assert_eq!(net.layout(), layout);
    // Make the mean head matter (it starts 100x small).
    tch::no_grad(|| {
        for (name, mut t) in net.vs.variables() {
            if name.starts_with("actor") {
                t.copy_(&(&t * 100.0));
            }
        }
    });
    let model = net.model_file("association-rigid-7").unwrap();
    let n = 64;
    let mut rng = 1u64;
    let mut next = || {
        rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((rng >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    };
    let d = Dataset {
        lidar: (0..n * LIDAR_LEN).map(|_| next()).collect(),
        state: (0..n * STATE_LEN).map(|_| next()).collect(),
        action: vec![0.0; n * ACTION_LEN],
    };
    let view = p2m_core::model::ModelView::parse(&model).unwrap();
    let mut w = Box::new(p2m_core::nn::PolicyWeights::ZERO);
    w.load(&view).unwrap();
    assert_eq!(w.layout(), layout, "the file declares the layout");
    assert_eq!(view.flow_stage(), Ok(Some("association-rigid-7")), "and its flow stage");
    let e = net.model_file("with space").unwrap_err();
    assert!(e.starts_with("flow stage \"with space\""), "refused before encoding: {e}");
    let worst = core_agreement(&net, &model, &d, n).unwrap();
    assert!(worst <= TCH_VS_CORE_M_S2, "{layout}: {worst:e}");
    // And it is a real comparison: another network's file disagrees.
    let other = PolicyNet::with_layout(8, tch::Device::Cpu, layout);
    let mismatch = core_agreement(&other, &model, &d, n).unwrap();
    assert!(mismatch > 100.0 * TCH_VS_CORE_M_S2, "{layout}: {mismatch:e}");
    // The fourth channel: read by the range-flow network alone, on both sides.
    let mut zeroed = d.clone();
    let per = 36 * 6;
    for i in 0..n {
        zeroed.lidar[i * LIDAR_LEN + 3 * per..(i + 1) * LIDAR_LEN].fill(0.0);
    }
    let a = tch::no_grad(|| {
        let t = |d: &Dataset| {
            let l = tch::Tensor::from_slice(&d.lidar).view(p2m_train::policynet::LIDAR_SHAPE);
            let s = tch::Tensor::from_slice(&d.state).view([n as i64, STATE_LEN as i64]);
            net.forward(&l, &s)
        };
        (t(&d) - t(&zeroed)).abs().max().double_value(&[])
    });
    match layout {
        p2m_core::nn::ObsLayout::Paper => assert_eq!(a, 0.0),
        p2m_core::nn::ObsLayout::RangeFlow => assert!(a > 1e-3, "channel 3 changes nothing"),
    }
    assert!(core_agreement(&net, &model, &zeroed, n).unwrap() <= TCH_VS_CORE_M_S2);
}

/// The mirror augmentation's bin map is the core raycast's: a point and its x -> -x image
/// land in distance-map bins the mirror maps onto each other, all round.
#[test]
fn the_mirror_follows_the_cores_azimuth_bins() {
    use p2m_core::dims::{FINE_W, MAP_W};
    use p2m_train::policy_train::mirror_bin;
    let pool = FINE_W / MAP_W;
    for k in 0..720 {
        let a = (k as f64 + 0.37) * std::f64::consts::TAU / 720.0;
        let (x, y) = (5.0 * a.cos() as f32, 5.0 * a.sin() as f32);
        let h = p2m_core::raycast::classify([x, y, 0.5]).unwrap().h() / pool;
        let m = p2m_core::raycast::classify([-x, y, 0.5]).unwrap().h() / pool;
        assert_eq!(mirror_bin(h), m, "angle {a}");
        assert_eq!(mirror_bin(m), h);
    }
}

/// A few PPO iterations on two environments run, log every reward term, change the
/// policy and leave a model file the core loads; the configuration's `ppo.dobs` is checked.
#[test]
fn ppo_fine_tuning_runs_and_logs_every_term() {
    use p2m_train::ppo::{finetune, IterLog, Ppo};
    let ppo = Ppo {
        frames: 96,
        envs: 2,
        horizon: 16,
        epochs: 2,
        minibatches: 2,
        clip: 0.1,
        entropy: 1e-3,
        gamma: 0.99,
        lambda: 0.95,
        lr: 5e-4,
        log_std: -1.0,
        critic_warmup: 1,
        bc_weight: 0.0,
        dobs: "paper".into(),
    };
    let scn =
        p2m_sim::scenario::Scenario::load(&root().join("train/scenarios/corridor-light.toml"))
            .unwrap();
    // A range-flow network behind the paper's flow network (no change of range) is refused.
    let flow = std::fs::read(root().join("models/flow.p2mm")).unwrap();
    let range = PolicyNet::with_layout(1, tch::Device::Cpu, p2m_core::nn::ObsLayout::RangeFlow);
    let bar = indicatif::ProgressBar::hidden();
    let e = finetune(
        &range,
        &ppo,
        &[(scn.clone(), 1)],
        &FlowSpec::Model(flow.clone()),
        3,
        None,
        2,
        &bar,
        &mut |_| {},
    )
    .unwrap_err();
    assert!(e.contains("range channel"), "{e}");
    let net = PolicyNet::new(1, tch::Device::Cpu);
    let before = net.model_file("none").unwrap();
    let mut logs: Vec<IterLog> = Vec::new();
    let bar = indicatif::ProgressBar::hidden();
    finetune(&net, &ppo, &[(scn, 1)], &FlowSpec::None, 3, None, 2, &bar, &mut |l| {
        logs.push(l.clone())
    })
    .unwrap();
    assert_eq!(logs.len(), 3, "96 frames in iterations of 2 x 16");
    assert_eq!(logs[2].frames, 96);
    for l in &logs {
        assert!(
            l.reward.is_finite() && l.value_loss.is_finite() && l.policy_loss.is_finite(),
            "{l:?}"
        );
        // r_v, r_a and r_h are bands in (0, ln 2], r_j is in (0, 1].
        for t in [l.terms[0], l.terms[1], l.terms[3]] {
            assert!(t > 0.0 && t <= std::f64::consts::LN_2 + 1e-9, "{l:?}");
        }
        assert!(l.terms[2] > 0.0 && l.terms[2] <= 1.0, "{l:?}");
        assert!((l.std - (-1.0f64).exp()).abs() < 0.05, "log-std starts where configured: {l:?}");
    }
    let after = net.model_file("none").unwrap();
    assert_ne!(before, after, "PPO changed the policy");

    let text = shipped_config() + "\n[ppo]\nframes = 10\nenvs = 2\nhorizon = 4\nepochs = 1\nminibatches = 1\nclip = 0.1\nentropy = 0.001\ngamma = 0.99\nlambda = 0.95\nlr = 1e-4\nlog_std = -1.0\ncritic_warmup = 0\nbc_weight = 0.5\ndobs = \"sideways\"\n";
    let e = Config::parse(&text, "p.toml").unwrap_err();
    assert!(e.contains("key `ppo.dobs`") && e.contains("sideways"), "{e}");
    assert!(Config::parse(&text.replace("\"sideways\"", "\"release\""), "p.toml")
        .unwrap()
        .ppo
        .is_some());
}

/// Every shipped policy declares the flow stage its recipe trains behind (the trainer
/// writes it; the files trained by earlier builds were given it by `p2m model flow-stage
/// --set`), so it flies behind that one by default.
#[test]
fn each_shipped_policy_declares_its_recipes_flow_stage() {
    let mut checked = 0;
    let dirs = [root().join("train"), root().join("train/paper")];
    for entry in dirs.iter().flat_map(|d| std::fs::read_dir(d).unwrap()) {
        let path = entry.unwrap().path();
        let Ok(text) = std::fs::read_to_string(&path) else { continue };
        if path.extension().is_none_or(|e| e != "toml") || !text.contains("[[stage]]") {
            continue;
        }
        let c = Config::parse(&text, &path.display().to_string()).unwrap();
        let model = root().join(&c.out);
        // Outputs outside models/ are experiments, not shipped.
        if !c.out.starts_with("models") || !model.exists() {
            continue;
        }
        let bytes = std::fs::read(&model).unwrap();
        let view = p2m_core::model::ModelView::parse(&bytes).unwrap();
        assert_eq!(view.flow_stage(), Ok(Some(c.flow_stage())), "{}", c.out.display());
        checked += 1;
    }
    assert!(checked >= 8, "the shipped policies were found: {checked}");
}
