//! `p2m-train policy`: the student policy, warm-started by imitation (of the map planner on
//! the student's own input, or of the privileged expert).
//!
//! Stages (each in the configuration): behaviour cloning (the expert flies, with command
//! noise), then DAgger iterations (the student flies part of the time, the expert labels
//! every tick), each followed by a fit on all data so far and an evaluation on held-out
//! benchmark worlds. Every stage leaves a checkpoint in the run directory (its data, its
//! weights, its metrics); a stopped run started again resumes after the last finished stage.
//! The last stage's policy is exported (core model file and ONNX) with its model card.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::ProgressBar;
use p2m_core::assoc::AssocConfig;
use p2m_core::flow::FlowEstimator as _;
use p2m_core::nn::{ObsLayout, Policy, ACTION_LEN, STATE_LEN};
use p2m_core::pipeline::A_REF_M_S2;
use p2m_sim::bench::{report, run_row, trial_seed, RowReport, RunOptions};
use p2m_sim::episode::{Controller, Outcome};
use p2m_sim::policy::PolicyController;
use p2m_sim::scenario::{self, Scenario};
use serde::{Deserialize, Serialize};
use tch::nn::OptimizerConfig;
use tch::{Device, Kind, Tensor};

use crate::imitation::{
    collect, Dataset, FlowSpec, Job, MapLabels, StudentFlow, Teacher, LIDAR_LEN,
};
use crate::policynet::{PolicyNet, ACTION_WIDTH, LIDAR_SHAPE, STATE_WIDTH};

mod augment;
mod card;
mod eval;
mod fit;

use crate::progress::{bar, Log};
pub use augment::{avoidance, mirror_bin};
use augment::{mirror, rotate};
pub use card::card;
use eval::evaluate_stage;
pub use eval::{core_agreement, evaluate};
use fit::{fit, tensors, Tensors};

/// The training configuration (TOML; unknown keys are errors naming the key).
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Seed of everything (initialisation, worlds, mixing, noise).
    pub seed: u64,
    /// Worker threads for flights (0: every core).
    #[serde(default)]
    pub threads: usize,
    /// The student's flow stage: an int8 flow model file, "association" (motion by
    /// association, `p2m_core::assoc`), "association-rigid" (the same with each compact
    /// surface moved as one body), either with "-TICKS" for another interval than 10 ticks
    /// ("association-rigid-7"), or "none" (flow channels zero).
    pub flow: String,
    /// The observation the policy reads: "paper" (3 x 36 x 6, the default) or "range-flow"
    /// (4 x 36 x 6: the paper's channels and the change of range, which needs a range-flow
    /// `flow` model, or "none" for the ablation).
    #[serde(default = "paper_obs")]
    pub obs: String,
    /// Checkpoints and logs.
    pub run_dir: PathBuf,
    /// The policy model file to write.
    pub out: PathBuf,
    /// The policy as ONNX.
    pub onnx: PathBuf,
    /// The model card.
    pub card: PathBuf,
    /// Training worlds (scenario files or built-in names) with their weights.
    pub worlds: Vec<World>,
    /// The fit.
    pub fit: Fit,
    /// The stages, in order.
    pub stage: Vec<Stage>,
    /// Evaluation after each stage and at the end.
    pub eval: Eval,
    /// PPO fine-tuning with the paper's reward after the imitation stages (optional).
    #[serde(default)]
    pub ppo: Option<crate::ppo::Ppo>,
    /// The teacher plans only against the obstacles the drone's LiDAR has seen in the last
    /// 0.5 s ([`p2m_sim::expert::ExpertParams::visible_only`]), so its labels do not depend
    /// on what the student cannot see.
    #[serde(default)]
    pub expert_visible_only: bool,
    /// The labels come from the map planner on the student's own input
    /// ([`p2m_sim::mapplan`]) instead of the privileged expert.
    #[serde(default)]
    pub map_teacher: bool,
    /// The map planner labels with the discs' true motion
    /// ([`p2m_sim::mapplan::plan_knowing_motion`]): the map's geometry, and the velocity
    /// the flow is meant to show, along the line of sight too. Needs `map_teacher`.
    #[serde(default)]
    pub map_teacher_knows_motion: bool,
    /// The map planner reads each disc's motion along the line of sight from the student's
    /// change-of-range channel ([`p2m_sim::mapplan::range_channel`], as `p2m bench
    /// --controller map-expert-range` does), so every label is a function of the student's
    /// input. Needs `map_teacher` and a range-flow `obs`; not with `map_teacher_knows_motion`.
    /// Behind `flow = "none"` the channel is zero and the teacher plans as if nothing moved
    /// along the line of sight (the shipped recipe's ablation, train/policy-noflow-reads.toml).
    #[serde(default)]
    pub map_teacher_reads_range: bool,
}

fn paper_obs() -> String {
    "paper".into()
}

/// A range-flow policy needs a flow stage that gives the change of range (or none, the
/// ablation): behind one that does not, its fourth channel would read zero, as if nothing
/// moved along the line of sight.
///
/// # Errors
/// The layout and the flow stage do not go together; `name` is the flow model's.
pub fn check_flow(layout: ObsLayout, flow: &StudentFlow, name: &str) -> Result<(), String> {
    if !layout.accepts(flow.kind()) {
        return Err(format!(
            "obs = \"range-flow\" needs a flow model with a range channel (or \"none\"); {name} has none"
        ));
    }
    Ok(())
}

/// A training world.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct World {
    /// A scenario file or a built-in name.
    pub scenario: String,
    /// Relative share of the flights.
    pub weight: u32,
}

/// How each stage fits the aggregated data.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Fit {
    /// Samples per step.
    pub batch: usize,
    /// Adam learning rate at the start of each stage.
    pub lr: f64,
    /// Learning rate at the end of each stage (cosine decay).
    pub lr_final: f64,
    /// Weight of the vertical component in the loss.
    pub z_weight: f64,
    /// Decoupled weight decay (AdamW).
    #[serde(default)]
    pub weight_decay: f64,
    /// Hold the weights of the last-action inputs at zero (see
    /// [`PolicyNet::ignore_last_action`]).
    #[serde(default)]
    pub ignore_last_action: bool,
    /// Add every sample's mirror image (x -> -x: see `mirror`) to the training data.
    #[serde(default)]
    pub mirror: bool,
    /// Rotate every minibatch about the vertical by a random whole number of distance-map
    /// bins in `-rotate_bins..=rotate_bins` (10 degrees each; see `rotate`).
    #[serde(default)]
    pub rotate_bins: u32,
    /// Weight of the ticks where the expert avoids something: each sample's squared error
    /// counts `1 + avoid_weight * x`, `x` the distance of the label from the expert's
    /// obstacle-free command (see [`avoidance`]) over 8 m/s^2, at most 1.
    #[serde(default)]
    pub avoid_weight: f64,
}

/// One stage: fly, record, fit.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Stage {
    /// Its name (checkpoint files carry it).
    pub name: String,
    /// Flights to record.
    pub flights: usize,
    /// Probability that the expert flies a segment (1: behaviour cloning).
    pub beta: f64,
    /// Noise on the expert's flown command, m/s^2 (standard deviation).
    pub noise_m_s2: f64,
    /// Passes over all data recorded so far.
    pub epochs: usize,
    /// The expert replans from the velocity flown on every tick (see
    /// [`Teacher::relabel_every_tick`]) instead of keeping its own plan.
    #[serde(default)]
    pub relabel_every_tick: bool,
}

/// Evaluation on benchmark worlds with seeds of its own (never the benchmark's).
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Eval {
    /// Rows (built-in names).
    pub rows: Vec<String>,
    /// Trials per row after each stage.
    pub trials: usize,
    /// Row seed.
    pub seed: u64,
}

impl Config {
    /// Reads and checks a configuration file.
    ///
    /// # Errors
    /// The file, the key and what is wrong with it.
    pub fn load(path: &Path) -> Result<Config, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses and checks `text` (named `file` in errors).
    ///
    /// # Errors
    /// The key and what is wrong with it.
    pub fn parse(text: &str, file: &str) -> Result<Config, String> {
        let c: Config = p2m_sim::config::parse_toml(text, file)?;
        let bad = |k: &str, m: String| Err(p2m_sim::config::bad_key(file, k, m));
        if c.worlds.is_empty() {
            return bad("worlds", "name at least one training world".into());
        }
        for (i, w) in c.worlds.iter().enumerate() {
            if w.weight == 0 {
                return bad(&format!("worlds[{i}].weight"), "must be at least 1".into());
            }
        }
        if c.stage.is_empty() {
            return bad("stage", "name at least one stage".into());
        }
        for (i, s) in c.stage.iter().enumerate() {
            if !(0.0..=1.0).contains(&s.beta) {
                return bad(
                    &format!("stage[{i}].beta"),
                    format!("must be in 0..=1, got {}", s.beta),
                );
            }
            if s.flights == 0 || s.epochs == 0 {
                return bad(&format!("stage[{i}]"), "flights and epochs must be at least 1".into());
            }
            if !(s.noise_m_s2 >= 0.0 && s.noise_m_s2.is_finite()) {
                return bad(&format!("stage[{i}].noise_m_s2"), "must be finite and >= 0".into());
            }
            if s.name.is_empty()
                || !s.name.chars().all(|ch| ch.is_ascii_alphanumeric() || ch == '-')
            {
                return bad(&format!("stage[{i}].name"), "letters, digits and '-' only".into());
            }
        }
        if let Some(p) = &c.ppo {
            if p.dobs().is_err() {
                return bad(
                    "ppo.dobs",
                    format!("\"paper\", \"release\" or \"off\", got \"{}\"", p.dobs),
                );
            }
            if p.envs == 0 || p.horizon == 0 || p.epochs == 0 || p.minibatches == 0 {
                return bad(
                    "ppo",
                    "envs, horizon, epochs and minibatches must be at least 1".into(),
                );
            }
            if !(p.lr > 0.0 && (0.0..1.0).contains(&p.gamma) && (0.0..=1.0).contains(&p.lambda)) {
                return bad("ppo", "lr > 0, gamma in [0, 1), lambda in [0, 1]".into());
            }
        }
        if c.layout().is_none() {
            return bad("obs", format!("\"paper\" or \"range-flow\", got \"{}\"", c.obs));
        }
        if c.map_teacher_knows_motion && !c.map_teacher {
            return bad("map_teacher_knows_motion", "needs map_teacher = true".into());
        }
        if c.map_teacher_reads_range && (!c.map_teacher || c.map_teacher_knows_motion) {
            return bad(
                "map_teacher_reads_range",
                "needs map_teacher = true and map_teacher_knows_motion = false".into(),
            );
        }
        if c.map_teacher_reads_range && c.layout() != Some(ObsLayout::RangeFlow) {
            return bad("map_teacher_reads_range", "needs obs = \"range-flow\"".into());
        }
        if c.fit.batch == 0 || !(c.fit.lr > 0.0 && c.fit.lr_final > 0.0) {
            return bad("fit", "batch and learning rates must be positive".into());
        }
        if c.fit.rotate_bins > 18 {
            return bad(
                "fit.rotate_bins",
                format!("at most 18 (half a turn), got {}", c.fit.rotate_bins),
            );
        }
        if !(c.fit.avoid_weight >= 0.0 && c.fit.avoid_weight.is_finite()) {
            return bad(
                "fit.avoid_weight",
                format!("must be finite and >= 0, got {}", c.fit.avoid_weight),
            );
        }
        Ok(c)
    }

    /// The training worlds, loaded (files relative to the working directory).
    ///
    /// # Errors
    /// A world that does not load.
    pub fn worlds(&self) -> Result<Vec<(Scenario, u32)>, String> {
        self.worlds
            .iter()
            .map(|w| {
                let s = if w.scenario.ends_with(".toml") {
                    Scenario::load(Path::new(&w.scenario))
                } else {
                    scenario::builtin(&w.scenario)
                };
                s.map(|s| (s, w.weight)).map_err(|e| e.to_string())
            })
            .collect()
    }

    /// What the map teacher plans with, from `map_teacher_knows_motion` and
    /// `map_teacher_reads_range` (at most one of them, checked by [`Config::parse`]).
    pub fn map_labels(&self) -> MapLabels {
        match (self.map_teacher_knows_motion, self.map_teacher_reads_range) {
            (true, _) => MapLabels::KnowsMotion,
            (false, true) => MapLabels::ReadsRange,
            (false, false) => MapLabels::Input,
        }
    }

    /// The observation layout `obs` names (`None`: neither name).
    pub fn layout(&self) -> Option<ObsLayout> {
        match self.obs.as_str() {
            "paper" => Some(ObsLayout::Paper),
            "range-flow" => Some(ObsLayout::RangeFlow),
            _ => None,
        }
    }

    /// The name its models declare for the flow stage they train behind
    /// ([`p2m_core::flow::declared_flow_stage`] of `flow`).
    pub fn flow_stage(&self) -> &str {
        p2m_core::flow::declared_flow_stage(&self.flow)
    }

    /// The flow model bytes (`None` for "none").
    ///
    /// # Errors
    /// The file cannot be read.
    pub fn flow_spec(&self) -> Result<FlowSpec, String> {
        match (self.flow.as_str(), AssocConfig::named(&self.flow)) {
            (_, Some(c)) => Ok(FlowSpec::Association(c)),
            ("none", _) => Ok(FlowSpec::None),
            (f, None) => std::fs::read(f)
                .map(FlowSpec::Model)
                .map_err(|e| format!("{f}: {e}{}", AssocConfig::name_hint(f))),
        }
    }
}

/// The flights of stage `k`: worlds in proportion to their weights, interleaved, each with
/// a seed of its own.
pub fn jobs(worlds: &[(Scenario, u32)], seed: u64, k: usize, flights: usize) -> Vec<Job> {
    let cycle: Vec<&Scenario> =
        worlds.iter().flat_map(|(s, w)| std::iter::repeat_n(s, *w as usize)).collect();
    let stage_seed = trial_seed(seed ^ 0x7a11_5eed, k as u64);
    (0..flights)
        .map(|i| Job {
            scenario: cycle[i % cycle.len()].clone(),
            seed: trial_seed(stage_seed, i as u64),
        })
        .collect()
}

/// What a stage measured.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct StageReport {
    /// The stage.
    pub name: String,
    /// Frames (policy inputs) recorded in this stage.
    pub frames: usize,
    /// Frames of all stages so far.
    pub frames_total: usize,
    /// Success of the recorded flights (expert and student mixed).
    pub flown_success: f64,
    /// Collection wall time, s.
    pub collect_s: f64,
    /// Fit wall time, s.
    pub fit_s: f64,
    /// Evaluation wall time, s.
    pub eval_s: f64,
    /// Training loss of the last epoch (mean squared error in units of 10 m/s^2).
    pub loss: f64,
    /// Held-out loss after it (the last 5 % of every stage's flights so far).
    pub val_loss: f64,
    /// Success rate per evaluation row.
    pub eval: BTreeMap<String, f64>,
    /// Mean speed of successful trials per evaluation row, m/s.
    pub eval_speed: BTreeMap<String, f64>,
}

fn write_report(path: &Path, rep: &StageReport) -> Result<(), String> {
    write(path, serde_json::to_string_pretty(rep).map_err(|e| e.to_string())?.as_bytes())
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), String> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
    }
    std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()))
}

/// Runs (or resumes) the whole training of `cfg`; returns the stage reports.
///
/// A seeded run is reproduced bit for bit on one machine, resumed or not, as long as nothing
/// else in the process draws from libtorch's random generator meanwhile: that generator
/// (weight initialisation, minibatch order) is global to the process. `p2m-train` runs one
/// training per process.
///
/// # Errors
/// A configuration, world, model or file problem.
pub fn train(cfg: &Config, config_path: &Path) -> Result<Vec<StageReport>, String> {
    let started = Instant::now();
    let device = Device::cuda_if_available();
    let threads = if cfg.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        cfg.threads
    };
    if device == Device::Cpu {
        tch::set_num_threads(threads as i32);
    }
    std::fs::create_dir_all(&cfg.run_dir).map_err(|e| format!("{}: {e}", cfg.run_dir.display()))?;
    let log_path = cfg.run_dir.join("log.txt");
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(|e| format!("{}: {e}", log_path.display()))?;
    let mut log = Log { file };
    let worlds = cfg.worlds()?;
    let flow = cfg.flow_spec()?;
    let layout = cfg.layout().unwrap_or(ObsLayout::Paper);
    check_flow(layout, &StudentFlow::load(&flow)?, &cfg.flow)?;
    log.say(&format!(
        "policy: config {} seed {} flow {} obs {layout} device {:?} threads {threads}",
        config_path.display(),
        cfg.seed,
        cfg.flow,
        device
    ));

    let mut net = PolicyNet::with_layout(cfg.seed as i64, device, layout);
    net.ignore_last_action = cfg.fit.ignore_last_action;
    let mut all = Dataset::default();
    let mut val = Dataset::default();
    let mut reports: Vec<StageReport> = Vec::new();
    for (k, st) in cfg.stage.iter().enumerate() {
        let ck = |ext: &str| cfg.run_dir.join(format!("{}-{}.{ext}", k, st.name));
        let data_path = ck("data");
        let val_path = ck("val");
        let net_path = ck("ot");
        let rep_path = ck("json");
        let mut rep = StageReport { name: st.name.clone(), ..StageReport::default() };

        // Collect (or reload) this stage's flights.
        let t0 = Instant::now();
        let collect_path = ck("collect.json");
        let (d, v) = if let (Ok(d), Ok(v)) = (Dataset::load(&data_path), Dataset::load(&val_path)) {
            log.say(&format!("stage {}: reusing {} recorded frames", st.name, d.len() + v.len()));
            // What the recording measured when it was made.
            if let Some((s, t)) = std::fs::read_to_string(&collect_path)
                .ok()
                .and_then(|t| serde_json::from_str::<(f64, f64)>(&t).ok())
            {
                (rep.flown_success, rep.collect_s) = (s, t);
            }
            (d, v)
        } else {
            let student = net.model_file(cfg.flow_stage())?;
            let js = jobs(&worlds, cfg.seed, k, st.flights);
            let b = bar(js.len(), "flights");
            b.set_prefix(st.name.clone());
            let flow_ref = &flow;
            let make = |j: &Job| {
                let mut t = Teacher::new(
                    &student,
                    StudentFlow::load(flow_ref)?,
                    &j.scenario,
                    st.beta,
                    st.noise_m_s2,
                    j.seed ^ 0x00da_66e5,
                )?;
                t.relabel_every_tick = st.relabel_every_tick;
                if cfg.expert_visible_only {
                    t.expert = p2m_sim::expert::Expert::new(p2m_sim::expert::ExpertParams {
                        visible_only: true,
                        ..p2m_sim::expert::ExpertParams::default()
                    });
                }
                if cfg.map_teacher {
                    t.map = Some(p2m_sim::mapplan::MapPlannerParams::default());
                    t.map_labels = cfg.map_labels();
                }
                Ok(t)
            };
            // The last 5 % of the flights are held out for the validation loss.
            let n_val = (js.len() / 20).max(1).min(js.len() - 1);
            let (dt, ft) = collect(&js[..js.len() - n_val], threads, &make, &|| b.inc(1))?;
            let (dv, fv) = collect(&js[js.len() - n_val..], threads, &make, &|| b.inc(1))?;
            b.finish_and_clear();
            let ok = ft.iter().chain(&fv).filter(|f| f.outcome == Outcome::Success).count();
            rep.flown_success = ok as f64 / (ft.len() + fv.len()) as f64;
            dt.save(&data_path).map_err(|e| format!("{}: {e}", data_path.display()))?;
            dv.save(&val_path).map_err(|e| format!("{}: {e}", val_path.display()))?;
            rep.collect_s = t0.elapsed().as_secs_f64();
            write(&collect_path, format!("[{}, {}]", rep.flown_success, rep.collect_s).as_bytes())?;
            (dt, dv)
        };
        rep.frames = d.len() + v.len();
        all.extend(&d);
        val.extend(&v);
        rep.frames_total = all.len() + val.len();

        if let Ok(text) = std::fs::read_to_string(&rep_path) {
            if let Ok(r) = serde_json::from_str::<StageReport>(&text) {
                net.vs.load(&net_path).map_err(|e| format!("{}: {e}", net_path.display()))?;
                log.say(&format!(
                    "stage {}: done before, resumed from {}",
                    st.name,
                    net_path.display()
                ));
                reports.push(r);
                continue;
            }
        }

        // Fit on everything so far.
        let t1 = Instant::now();
        let mut tr = tensors(&all, device);
        if cfg.fit.mirror {
            let m = mirror(&tr);
            tr = Tensors {
                lidar: Tensor::cat(&[&tr.lidar, &m.lidar], 0),
                state: Tensor::cat(&[&tr.state, &m.state], 0),
                action: Tensor::cat(&[&tr.action, &m.action], 0),
            };
        }
        let tv = tensors(&val, device);
        let b = bar(st.epochs, "epochs");
        b.set_prefix(st.name.clone());
        (rep.loss, rep.val_loss) = fit(
            &net,
            &cfg.fit,
            &tr,
            &tv,
            st.epochs,
            trial_seed(cfg.seed, 1000 + k as u64),
            &b,
            &mut |m| log.say(m),
        )?;
        b.finish_and_clear();
        drop(tr);
        rep.fit_s = t1.elapsed().as_secs_f64();
        net.vs.save(&net_path).map_err(|e| format!("{}: {e}", net_path.display()))?;

        // Evaluate.
        evaluate_stage(&net, cfg, &flow, threads, &ck("p2mm"), &mut rep)?;
        log.say(&format!(
            "stage {}: {} frames ({} total), flown success {:.2}, loss {:.4} val {:.4}, collect {:.0} s fit {:.0} s eval {:.0} s; eval success {:?} speed {:?} ({:.0} s since start)",
            rep.name, rep.frames, rep.frames_total, rep.flown_success, rep.loss, rep.val_loss,
            rep.collect_s, rep.fit_s, rep.eval_s, rep.eval, rep.eval_speed, started.elapsed().as_secs_f64()
        ));
        write_report(&rep_path, &rep)?;
        reports.push(rep);
    }

    if let Some(ppo) = &cfg.ppo {
        let rep_path = cfg.run_dir.join("ppo.json");
        let net_path = cfg.run_dir.join("ppo.ot");
        let done = std::fs::read_to_string(&rep_path)
            .ok()
            .and_then(|t| serde_json::from_str::<StageReport>(&t).ok());
        if let Some(r) = done {
            net.vs.load(&net_path).map_err(|e| format!("{}: {e}", net_path.display()))?;
            log.say(&format!("ppo: done before, resumed from {}", net_path.display()));
            reports.push(r);
        } else {
            let t1 = Instant::now();
            let mut rep =
                StageReport { name: "ppo".into(), frames: ppo.frames, ..StageReport::default() };
            rep.frames_total = all.len() + val.len() + ppo.frames;
            let bc = (ppo.bc_weight > 0.0).then(|| {
                let t = tensors(&all, device);
                crate::ppo::BcData { lidar: t.lidar, state: t.state, action: t.action }
            });
            let b = bar(ppo.frames, "frames");
            b.set_prefix("ppo".to_string());
            let mut iter_log = std::fs::File::create(cfg.run_dir.join("ppo-iters.jsonl"))
                .map_err(|e| format!("ppo-iters.jsonl: {e}"))?;
            let mut last = crate::ppo::IterLog::default();
            let mut k = 0usize;
            crate::ppo::finetune(
                &net,
                ppo,
                &worlds,
                &flow,
                trial_seed(cfg.seed, 77),
                bc.as_ref(),
                threads,
                &b,
                &mut |l| {
                    let _ = writeln!(iter_log, "{}", serde_json::to_string(l).unwrap_or_default());
                    if k.is_multiple_of(20) {
                        eprintln!(
                            "ppo: {} frames reward {:.3} terms v {:.3} a {:.3} j {:.3} h {:.3} goal {:.3} safety {:.3} dobs {:.3}; episodes {} success {} terminated {}; losses pi {:.4} v {:.4} bc {:.4}; std {:.3}",
                            l.frames, l.reward, l.terms[0], l.terms[1], l.terms[2], l.terms[3], l.terms[4], l.terms[5], l.terms[6],
                            l.episodes, l.successes, l.terminated, l.policy_loss, l.value_loss, l.bc_loss, l.std
                        );
                    }
                    k += 1;
                    last = l.clone();
                },
            )?;
            b.finish_and_clear();
            rep.fit_s = t1.elapsed().as_secs_f64();
            rep.loss = last.bc_loss;
            net.vs.save(&net_path).map_err(|e| format!("{}: {e}", net_path.display()))?;
            evaluate_stage(&net, cfg, &flow, threads, &cfg.run_dir.join("ppo.p2mm"), &mut rep)?;
            log.say(&format!(
                "ppo: {} frames in {:.0} s, last reward {:.3}; eval success {:?} speed {:?} ({:.0} s since start)",
                ppo.frames, rep.fit_s, last.reward, rep.eval, rep.eval_speed, started.elapsed().as_secs_f64()
            ));
            write_report(&rep_path, &rep)?;
            reports.push(rep);
        }
    }

    // Export.
    let model = net.model_file(cfg.flow_stage())?;
    write(&cfg.out, &model)?;
    let w = net.weights()?;
    write(&cfg.onnx, &p2m_tract::policy::export(&w))?;
    let worst = core_agreement(&net, &model, &val, 2000)?;
    if worst.is_nan() || worst > crate::policynet::TCH_VS_CORE_M_S2 {
        return Err(format!(
            "the core's forward pass differs from the trained network's by {worst:e} m/s^2"
        ));
    }
    log.say(&format!(
        "exported {} and {}; core forward vs tch on {} held-out inputs: max |diff| {worst:.2e} m/s^2",
        cfg.out.display(),
        cfg.onnx.display(),
        val.len().min(2000)
    ));
    Ok(reports)
}
