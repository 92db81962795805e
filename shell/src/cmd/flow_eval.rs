//! `p2m flow-eval`: end-point error of the flow estimators against the simulator's exact
//! flow on held-out worlds, split into static-world and moving-obstacle cells, and the
//! range-rate error of the range-flow estimators (zero, the core's no-learning baseline
//! along each estimator's flow, a range-flow network's own channel, motion by association)
//! against the exact change of range.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use indicatif::{ProgressBar, ProgressStyle};
use p2m_core::flow::{BlockMatcher, FlowEstimator};
use p2m_core::qflow::QFlow;
use p2m_sim::bench::trial_seed;
use p2m_sim::flowgt::{evaluate_trial, quantile, EpeSplit, RateErr, RateSplit, TruthStats};
use p2m_sim::scenario::Scenario;
use p2m_tract::flow::TractFlow;
use serde::Serialize;

/// Score the flow estimators (zero flow, core block matching, the int8 network, and the
/// float network it was quantised from, through tract) against exact ground-truth flow:
/// the expert flies held-out worlds, the grid caster images them, and each tick's raw
/// 36 x 6 flow (96 x 16-pixel displacements over 0.5 s) is compared with the truth (see the
/// p2m-sim crate's `flowgt` module for its definition).
///
/// Range flow (the motion along the line of sight): each row's range-rate error, m/s, of
/// zero change and of the core's baseline along each estimator's flow
/// (`p2m_core::rangeflow::range_change_along`), against the exact change of range of each
/// cell's point over the pair, on every cell and on the cells whose point the newer scan
/// still sees; `baseline along the true flow` is what the baseline gives with a perfect 2-D
/// flow. A network with a range-change output (`--range-model`, or a range-flow model as
/// `--flow-model`) is scored on its own third channel instead.
///
/// The last row, `association_rigid_7` by default (the shipped policy's flow stage; the row
/// is named after `--association`), is motion by association in space (`p2m_core::assoc`),
/// in the truth's terms: each older instant's cell followed into the fine grid the stage's
/// interval later (the grids placed from the drone's positions) and scaled to the pair's
/// spacing as the stage scales it, all three channels its own.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Rows (scenarios) to evaluate on; repeatable. Default (without `--row` and
    /// `--scenario`): worlds and motions the flow network never trains on.
    #[arg(long, value_name = "NAME")]
    pub row: Vec<String>,
    /// A scenario file of your own (TOML, as in sim/scenarios/); repeatable, after the rows.
    #[arg(long, value_name = "FILE")]
    pub scenario: Vec<PathBuf>,
    /// Trials per row.
    #[arg(long, default_value_t = 10)]
    pub trials: usize,
    /// Row seed.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Write the results as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Worker threads (default: every core).
    #[arg(long)]
    pub threads: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// The int8 flow network to score (a P2MMODEL flow file).
    #[arg(long, value_name = "FILE", default_value = "models/flow.p2mm")]
    pub flow_model: PathBuf,
    /// The float network to score beside it, as ONNX run by tract (`none`: no float row).
    #[arg(long, value_name = "FILE|none", default_value = "models/flow.onnx")]
    pub float_model: PathBuf,
    /// An int8 range-flow network (three outputs) to score as one more row, its range rate
    /// from its own third channel (`none`: no such row).
    #[arg(long, value_name = "FILE|none", default_value = "models/flow-range.p2mm")]
    pub range_model: PathBuf,
    /// The last row's motion by association, named as `p2m bench --flow` names it
    /// (`association[-rigid][-TICKS]`; the row is the name with `_` for `-`): by default the
    /// shipped policy's, `association-rigid-7` (each compact surface moved as one body,
    /// `p2m_core::assoc::Motion::Rigid`, over 7 ticks); `rigid` and `nearest` are short for
    /// `association-rigid` and `association` (the nearest matches), over 10 ticks.
    #[arg(long, value_name = "rigid|nearest|NAME", default_value = crate::shipped::SHIPPED_ASSOCIATION)]
    pub association: String,
}

/// The rows flow-eval uses by default: benchmark motion and the held-out motions.
pub const EVAL_ROWS: [&str; 6] =
    ["t1-13d13s", "t2-fast", "held-walk", "held-walk-tall", "held-stop", "held-thrown"];

/// Estimator names, in the order of the JSON (`float_network` only with a float model,
/// `range_network` only with a range model); motion by association in space
/// (`p2m_core::assoc`, reading the fine grids and positions, not the frames) is always last,
/// named after `--association` (`association_rigid_7`, `association`, ...).
const ESTIMATORS: [&str; 5] =
    ["zero", "block_matching", "int8_network", "float_network", "range_network"];

#[derive(Serialize)]
struct EstimatorRow {
    estimator: String,
    epe_static: f64,
    epe_moving: f64,
    /// How this row's range rate is estimated.
    range_rate: &'static str,
    range_rate_rms_static: f64,
    range_rate_rms_moving: f64,
    range_rate_mae_static: f64,
    range_rate_mae_moving: f64,
    range_rate_rms_static_visible: f64,
    range_rate_rms_moving_visible: f64,
}

/// Range-rate errors, m/s, as the JSON has them.
#[derive(Serialize)]
struct RateRow {
    rms_static: f64,
    rms_moving: f64,
    mae_static: f64,
    mae_moving: f64,
    rms_static_visible: f64,
    rms_moving_visible: f64,
}

fn rate_row(r: &RateSplit) -> RateRow {
    RateRow {
        rms_static: r.static_world.rms(),
        rms_moving: r.moving.rms(),
        mae_static: r.static_world.mae(),
        mae_moving: r.moving.mae(),
        rms_static_visible: r.static_visible.rms(),
        rms_moving_visible: r.moving_visible.rms(),
    }
}

#[derive(Serialize)]
struct TruthRow {
    cells_static: usize,
    cells_moving: usize,
    p50_el_static: f64,
    p50_az_static: f64,
    p99_el_static: f64,
    p99_az_static: f64,
    p50_el_moving: f64,
    p50_az_moving: f64,
    p99_el_moving: f64,
    p99_az_moving: f64,
    max_az_moving: f64,
    /// Range rate of static and moving cells, m/s: rms, p50 and p99 of its magnitude.
    range_rate_rms_static: f64,
    range_rate_rms_moving: f64,
    range_rate_p50_static: f64,
    range_rate_p99_static: f64,
    range_rate_p50_moving: f64,
    range_rate_p99_moving: f64,
    /// Fraction of static and moving cells whose point the newer scan does not see.
    hidden_static: f64,
    hidden_moving: f64,
}

#[derive(Serialize)]
struct Row {
    row: String,
    trials: usize,
    seed: u64,
    ticks: u64,
    estimators: Vec<EstimatorRow>,
    /// Ticks whose float-network inference failed (scored as zero flow).
    float_failures: usize,
    truth: TruthRow,
    /// The range-flow baseline along the true 2-D flow.
    range_rate_true_flow: RateRow,
}

fn rms(v: &[f32]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    (v.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
}

fn truth_row(s: &TruthStats) -> TruthRow {
    let abs = |v: &[f32]| v.iter().map(|x| x.abs()).collect::<Vec<f32>>();
    let (rs, rm) = (abs(&s.rate_static), abs(&s.rate_moving));
    let frac = |k: u64, n: usize| if n == 0 { 0.0 } else { k as f64 / n as f64 };
    TruthRow {
        range_rate_rms_static: rms(&s.rate_static),
        range_rate_rms_moving: rms(&s.rate_moving),
        range_rate_p50_static: quantile(&rs, 0.5),
        range_rate_p99_static: quantile(&rs, 0.99),
        range_rate_p50_moving: quantile(&rm, 0.5),
        range_rate_p99_moving: quantile(&rm, 0.99),
        hidden_static: frac(s.hidden.0, s.rate_static.len()),
        hidden_moving: frac(s.hidden.1, s.rate_moving.len()),
        cells_static: s.static_world.0.len(),
        cells_moving: s.moving.0.len(),
        p50_el_static: quantile(&s.static_world.0, 0.5),
        p50_az_static: quantile(&s.static_world.1, 0.5),
        p99_el_static: quantile(&s.static_world.0, 0.99),
        p99_az_static: quantile(&s.static_world.1, 0.99),
        p50_el_moving: quantile(&s.moving.0, 0.5),
        p50_az_moving: quantile(&s.moving.1, 0.5),
        p99_el_moving: quantile(&s.moving.0, 0.99),
        p99_az_moving: quantile(&s.moving.1, 0.99),
        max_az_moving: quantile(&s.moving.1, 1.0),
    }
}

struct Acc {
    epe: Vec<EpeSplit>,
    rate: Vec<RateSplit>,
    rate_own: Vec<RateSplit>,
    rate_true_flow: RateSplit,
    stats: TruthStats,
    ticks: u64,
}

/// The models the workers use: the int8 file (each loads it; checked by `run`) and the float
/// ONNX, if any, loaded once by `run` (each worker shares that plan).
struct Models {
    int8: Vec<u8>,
    /// The int8 network's kernels (every family gives the same integers).
    kernels: p2m_core::qflow::Kernels,
    float: Option<TractFlow>,
    /// The range-flow network's file, if any (checked by `run`).
    range: Option<Vec<u8>>,
    /// Whether each estimator's range rate is its own channel (else zero or the baseline).
    own_range: Vec<bool>,
    /// The estimators' names, in order.
    names: Vec<String>,
    /// The last row's config of motion by association (`--association`).
    association: p2m_core::assoc::AssocConfig,
}

fn evaluate_row(scn: &Scenario, a: &Args, m: &Models, threads: usize, bar: &ProgressBar) -> Row {
    let n_est = m.names.len();
    let next = AtomicUsize::new(0);
    let failures = AtomicUsize::new(0);
    let acc = Mutex::new(Acc {
        epe: vec![EpeSplit::default(); n_est],
        rate: vec![RateSplit::default(); n_est],
        rate_own: vec![RateSplit::default(); n_est],
        rate_true_flow: RateSplit::default(),
        stats: TruthStats::default(),
        ticks: 0,
    });
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                let mut bm = BlockMatcher::new();
                // The int8 files and kernels are checked by the caller; the float network's
                // failed ticks are counted and reported.
                let int8 = |bytes: &[u8]| {
                    let mut q = Box::new(QFlow::ZERO);
                    let _ = q.select(m.kernels);
                    let _ = q.load(bytes);
                    q
                };
                let mut net = int8(&m.int8);
                let mut float = m.float.as_ref().map(TractFlow::share);
                let mut range = m.range.as_deref().map(int8);
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= a.trials {
                        break;
                    }
                    let mut ests: Vec<&mut dyn FlowEstimator> = vec![&mut bm, net.as_mut()];
                    if let Some(f) = float.as_mut() {
                        ests.push(f);
                    }
                    if let Some(r) = range.as_mut() {
                        ests.push(r.as_mut());
                    }
                    let t = evaluate_trial(
                        scn,
                        trial_seed(a.seed, i as u64),
                        &mut ests,
                        &m.association,
                    );
                    if let Ok(mut g) = acc.lock() {
                        // Association: the last row, its range rate its own.
                        let last = n_est - 1;
                        g.epe[last].merge(&t.epe_associated);
                        g.rate[last].merge(&t.rate_associated);
                        g.rate_own[last].merge(&t.rate_associated);
                        g.epe[0].merge(&t.zero);
                        g.rate[0].merge(&t.rate_zero);
                        g.rate_own[0].merge(&t.rate_zero);
                        g.rate_true_flow.merge(&t.rate_true_flow);
                        for (k, ((e, r), o)) in
                            t.epe.iter().zip(&t.rate).zip(&t.rate_own).enumerate()
                        {
                            g.epe[k + 1].merge(e);
                            g.rate[k + 1].merge(r);
                            g.rate_own[k + 1].merge(o);
                        }
                        g.stats.merge(t.stats);
                        g.ticks += t.ticks;
                    }
                    bar.inc(1);
                }
                let lost = float.as_ref().map_or(0, |f| f.failures as usize);
                failures.fetch_add(lost, Ordering::Relaxed);
            });
        }
    });
    let acc = acc.into_inner().unwrap_or_else(|e| e.into_inner());
    let lost = failures.into_inner();
    if lost > 0 {
        eprintln!(
            "p2m flow-eval: {}: {lost} float-network ticks failed and scored as zero flow",
            scn.name
        );
    }
    Row {
        float_failures: lost,
        row: scn.name.clone(),
        trials: a.trials,
        seed: a.seed,
        ticks: acc.ticks,
        estimators: m
            .names
            .iter()
            .zip(&acc.epe)
            .enumerate()
            .map(|(k, (n, e))| {
                let v = |x: &RateErr| x.rms();
                let own = m.own_range[k];
                let r = if own { &acc.rate_own[k] } else { &acc.rate[k] };
                EstimatorRow {
                    estimator: n.to_string(),
                    epe_static: e.static_world.mean(),
                    epe_moving: e.moving.mean(),
                    range_rate: match (k, own) {
                        (0, _) => "zero",
                        (_, true) => "its range channel",
                        _ => "baseline along its flow",
                    },
                    range_rate_rms_static: v(&r.static_world),
                    range_rate_rms_moving: v(&r.moving),
                    range_rate_mae_static: r.static_world.mae(),
                    range_rate_mae_moving: r.moving.mae(),
                    range_rate_rms_static_visible: v(&r.static_visible),
                    range_rate_rms_moving_visible: v(&r.moving_visible),
                }
            })
            .collect(),
        truth: truth_row(&acc.stats),
        range_rate_true_flow: rate_row(&acc.rate_true_flow),
    }
}

/// Runs the command.
pub fn run(a: &Args) -> Result<(), String> {
    if a.trials == 0 {
        return Err("--trials must be at least 1".into());
    }
    let names: Vec<String> = if a.row.is_empty() && a.scenario.is_empty() {
        EVAL_ROWS.iter().map(|s| s.to_string()).collect()
    } else {
        a.row.clone()
    };
    let scns = super::bench::load_scenarios(&names, &a.scenario)?;
    let threads = a
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .max(1);
    let bar = if a.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new((a.trials * scns.len()) as u64)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "flow-eval [{bar:40}] {pos}/{len} trials {elapsed} (eta {eta})",
        )
        .map_err(|e| e.to_string())?
        .progress_chars("=> "),
    );
    let int8 =
        std::fs::read(&a.flow_model).map_err(|e| format!("{}: {e}", a.flow_model.display()))?;
    let kernels = crate::flow_kernels::choice("auto")?;
    let probe = crate::flow_kernels::load(&int8, kernels)
        .map_err(|e| format!("{}: {e}", a.flow_model.display()))?;
    let float = if a.float_model.as_os_str() == "none" {
        None
    } else {
        let f = &a.float_model;
        let bytes = std::fs::read(f).map_err(|e| format!("{}: {e}", f.display()))?;
        Some(TractFlow::load(&bytes).map_err(|e| format!("{}: {e}", f.display()))?)
    };
    let range = if a.range_model.as_os_str() == "none" {
        None
    } else {
        let f = &a.range_model;
        let bytes = std::fs::read(f).map_err(|e| format!("{}: {e}", f.display()))?;
        let q = crate::flow_kernels::load(&bytes, kernels)
            .map_err(|e| format!("{}: {e}", f.display()))?;
        if !q.weights().range_flow {
            return Err(format!(
                "{}: a flow model of the paper's form (two outputs), not a range-flow one",
                f.display()
            ));
        }
        Some(bytes)
    };
    let mut names: Vec<String> = ESTIMATORS[..3].iter().map(|s| s.to_string()).collect();
    let mut own_range = vec![false, false, probe.weights().range_flow];
    if let Some(f) = &float {
        names.push(ESTIMATORS[3].into());
        own_range.push(f.range_flow());
    }
    if range.is_some() {
        names.push(ESTIMATORS[4].into());
        own_range.push(true);
    }
    // Named by how it ran, so a JSON file says which.
    let full = match a.association.as_str() {
        "rigid" => "association-rigid",
        "nearest" => "association",
        n => n,
    };
    let association = p2m_core::assoc::AssocConfig::named(full).ok_or_else(|| {
        format!(
            "--association {}: not an association flow stage{}",
            a.association,
            p2m_core::assoc::AssocConfig::name_hint(full)
        )
    })?;
    names.push(full.replace('-', "_"));
    own_range.push(true);
    let models =
        Models { int8, kernels: probe.kernels(), float, range, own_range, names, association };
    let rows: Vec<Row> = scns.iter().map(|s| evaluate_row(s, a, &models, threads, &bar)).collect();
    bar.finish_and_clear();
    let pretty = |n: &str| match n.strip_prefix("association_") {
        // `association_rigid_7`: "association (rigid, 7 ticks)".
        Some(how) => {
            let how = how.split('_').map(|w| match w.parse::<u8>() {
                Ok(t) => format!("{t} ticks"),
                Err(_) => w.to_string(),
            });
            format!("association ({})", how.collect::<Vec<_>>().join(", "))
        }
        None if n == "block_matching" => "block matching".to_string(),
        None => n.replace("_network", " net"),
    };
    let names = models.names.iter().map(|n| pretty(n)).collect::<Vec<_>>().join(", ");
    println!("| row | ticks | cells static / moving | EPE px static: {names} | EPE px moving: {names} | truth p99 px static el, az | truth p99 px moving el, az |");
    println!("|---|---|---|---|---|---|---|");
    let list = |f: &dyn Fn(&EstimatorRow) -> f64, r: &Row| {
        r.estimators.iter().map(|e| format!("{:.3}", f(e))).collect::<Vec<_>>().join(", ")
    };
    for r in &rows {
        println!(
            "| {} | {} | {} / {} | {} | {} | {:.2}, {:.2} | {:.2}, {:.2} |",
            r.row,
            r.ticks,
            r.truth.cells_static,
            r.truth.cells_moving,
            list(&|e| e.epe_static, r),
            list(&|e| e.epe_moving, r),
            r.truth.p99_el_static,
            r.truth.p99_az_static,
            r.truth.p99_el_moving,
            r.truth.p99_az_moving,
        );
    }
    println!();
    println!("Range rate, m/s (zero, then the core's baseline along each estimator's flow or, for a network with a range output, its own channel, then the baseline along the true flow): rms on moving cells (on those the newer scan sees), rms on static cells, and the truth's rms and p99 |rate| on moving cells.");
    println!();
    println!("| row | rms moving: {names}, true flow | rms moving, visible | rms static | mae moving | truth moving rms, p99 | hidden moving |");
    println!("|---|---|---|---|---|---|---|");
    for r in &rows {
        let f = |g: &dyn Fn(&EstimatorRow) -> f64, t: f64| {
            let mut v: Vec<String> = r.estimators.iter().map(|e| format!("{:.2}", g(e))).collect();
            v.push(format!("{t:.2}"));
            v.join(", ")
        };
        let tf = &r.range_rate_true_flow;
        println!(
            "| {} | {} | {} | {} | {} | {:.2}, {:.2} | {:.0} % |",
            r.row,
            f(&|e| e.range_rate_rms_moving, tf.rms_moving),
            f(&|e| e.range_rate_rms_moving_visible, tf.rms_moving_visible),
            f(&|e| e.range_rate_rms_static, tf.rms_static),
            f(&|e| e.range_rate_mae_moving, tf.mae_moving),
            r.truth.range_rate_rms_moving,
            r.truth.range_rate_p99_moving,
            100.0 * r.truth.hidden_moving,
        );
    }
    if let Some(f) = &a.json {
        let text = serde_json::to_string_pretty(&rows).map_err(|e| e.to_string())?;
        std::fs::write(f, text + "\n").map_err(|e| format!("{}: {e}", f.display()))?;
    }
    Ok(())
}
