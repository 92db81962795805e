//! The benchmark: rows of seeded trials flown in parallel, and their metrics.
//!
//! Metrics per row (spec section 10, definitions ours where the paper gives none):
//! - `success_rate`: the fraction of trials that reached the goal radius without collision;
//! - over the successful trials (as the paper reports them): `avg_speed` = path length /
//!   flight time, `path_ratio` = path length / start-goal distance, `safety_distance` = the
//!   mean over the flight of the distance from the drone's centre to the nearest obstacle
//!   surface (capped at d_max = 10 m), `min_clearance` = the smallest such distance;
//! - `t_p_ms`: the controller's mean wall-clock time per tick (for a policy: points in to
//!   command out through the whole core pipeline), over every trial; the one number that is
//!   not deterministic, left out (null) with `timing = false`.
//!
//! Each trial's seed is derived from the row seed and the trial's index, so a row's trials
//! do not depend on how many threads fly them.

use serde::Serialize;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use crate::episode::{fly, Controller, Flight, Outcome};
use crate::scenario::Scenario;

/// The seed of trial `index` of a row run with `seed` (SplitMix64 of both).
pub fn trial_seed(seed: u64, index: u64) -> u64 {
    let mut z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(index.wrapping_add(1).wrapping_mul(0xBF58_476D_1CE4_E5B9));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Makes one controller per worker.
pub type ControllerFactory = dyn Fn() -> Box<dyn Controller> + Sync;

/// How to run a row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunOptions {
    /// Trials.
    pub trials: usize,
    /// The row seed.
    pub seed: u64,
    /// Worker threads.
    pub threads: usize,
    /// Trace the first this many trials (for plots).
    pub traced: usize,
}

/// Runs `job(state, i)` for every `i` in `0..n` on `threads` workers, each with its own
/// `state` from `init` and a stack with room for the core pipeline; the results come back in
/// index order, so they do not depend on the thread count when each job depends only on
/// its index. Jobs no worker could run (none started) run here.
pub fn par_indexed<S, T: Send>(
    n: usize,
    threads: usize,
    init: &(dyn Fn() -> S + Sync),
    job: &(dyn Fn(&mut S, usize) -> T + Sync),
) -> Vec<T> {
    let next = AtomicUsize::new(0);
    let out: Mutex<Vec<Option<T>>> = Mutex::new((0..n).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..threads.max(1) {
            // The core pipeline is large: give workers room for it on their stacks.
            let worker = std::thread::Builder::new().stack_size(64 << 20);
            let work = || {
                let mut state = init();
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= n {
                        break;
                    }
                    let r = job(&mut state, i);
                    if let Ok(mut o) = out.lock() {
                        o[i] = Some(r);
                    }
                }
            };
            if let Err(e) = worker.spawn_scoped(s, work) {
                // Fewer threads; the others pick up the work.
                eprintln!("p2m-sim: could not start a worker: {e}");
            }
        }
    });
    let done = out.into_inner().unwrap_or_else(|p| p.into_inner());
    let mut here: Option<S> = None;
    done.into_iter()
        .enumerate()
        .map(|(i, r)| r.unwrap_or_else(|| job(here.get_or_insert_with(init), i)))
        .collect()
}

/// Flies `opts.trials` trials of `scn`, each with a controller from `make`; `progress` is
/// called after each. Flights come back in trial order.
pub fn run_row(
    scn: &Scenario,
    opts: &RunOptions,
    make: &ControllerFactory,
    progress: &(dyn Fn() + Sync),
) -> Vec<Flight> {
    par_indexed(opts.trials, opts.threads, &|| make(), &|ctrl: &mut Box<dyn Controller>, i| {
        let f = fly(scn, trial_seed(opts.seed, i as u64), ctrl.as_mut(), i < opts.traced);
        progress();
        f
    })
}

/// One trial in the JSON report.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct TrialDetail {
    /// Its seed (`p2m bench --trial-seed` replays it).
    pub seed: u64,
    /// How it ended.
    pub outcome: Outcome,
    /// The obstacle hit, for a collision.
    pub collided_with: Option<u32>,
    /// Flight time, s.
    pub duration: f64,
    /// Path length, m.
    pub path_length: f64,
    /// Mean distance to the nearest obstacle surface, m.
    pub safety_distance: f64,
    /// Smallest distance to an obstacle surface, m.
    pub min_clearance: f64,
}

/// One row of the report.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct RowReport {
    /// The row (scenario name).
    pub row: String,
    /// The controller.
    pub controller: String,
    /// Trials flown.
    pub trials: usize,
    /// The row seed.
    pub seed: u64,
    /// Fraction of successful trials.
    pub success_rate: f64,
    /// Mean speed over successful trials, m/s.
    pub avg_speed: Option<f64>,
    /// Mean controller time per tick, ms (null when timing is off).
    pub t_p_ms: Option<f64>,
    /// Mean path length / start-goal distance over successful trials.
    pub path_ratio: Option<f64>,
    /// Mean safety distance over successful trials, m.
    pub safety_distance: Option<f64>,
    /// Smallest clearance over successful trials, m.
    pub min_clearance: Option<f64>,
    /// The int8 flow network's kernel family, where the controller runs one (the runner
    /// fills it in; every family gives the same integers).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub flow_kernels: Option<String>,
    /// The observation layout of the policy the controller flies or sees through
    /// (`paper-3x36x6` or `range-flow-4x36x6`; the runner fills it in).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub obs_layout: Option<String>,
    /// The flow stage the policy flies with or the map planner sees through, as `p2m bench
    /// --flow` names it (the runner fills it in).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub flow: Option<String>,
    /// Outcome counts.
    pub outcomes: Vec<(Outcome, usize)>,
    /// Every trial.
    pub trials_detail: Vec<TrialDetail>,
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// The report of a row's flights.
pub fn report(
    row: &str,
    controller: &str,
    seed: u64,
    flights: &[Flight],
    timing: bool,
) -> RowReport {
    let ok: Vec<&Flight> = flights.iter().filter(|f| f.outcome == Outcome::Success).collect();
    let mut outcomes: Vec<(Outcome, usize)> = Vec::new();
    for f in flights {
        match outcomes.iter_mut().find(|(o, _)| *o == f.outcome) {
            Some((_, n)) => *n += 1,
            None => outcomes.push((f.outcome, 1)),
        }
    }
    RowReport {
        row: row.to_string(),
        controller: controller.to_string(),
        trials: flights.len(),
        seed,
        success_rate: if flights.is_empty() { 0.0 } else { ok.len() as f64 / flights.len() as f64 },
        avg_speed: mean(ok.iter().map(|f| f.path_length_m / f.duration_s.max(1e-9))),
        t_p_ms: if timing { mean(flights.iter().map(|f| f.latency_ms)) } else { None },
        path_ratio: mean(ok.iter().map(|f| f.path_length_m / f.direct_m.max(1e-9))),
        safety_distance: mean(ok.iter().map(|f| f.safety_distance_m)),
        min_clearance: ok.iter().map(|f| f.min_clearance_m).reduce(f64::min),
        flow_kernels: None,
        obs_layout: None,
        flow: None,
        outcomes,
        trials_detail: flights
            .iter()
            .map(|f| TrialDetail {
                seed: f.seed,
                outcome: f.outcome,
                collided_with: f.collided_with,
                duration: f.duration_s,
                path_length: f.path_length_m,
                safety_distance: f.safety_distance_m,
                min_clearance: f.min_clearance_m,
            })
            .collect(),
    }
}

fn cell(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".to_string(), |x| format!("{x:.digits$}"))
}

/// The rows as a Markdown table (the paper's columns).
pub fn markdown(rows: &[RowReport]) -> String {
    let mut s = String::new();
    s.push_str("| row | controller | trials | eta % | v_a m/s | t_p ms | R_l | d_s m | min clearance m | failures |\n");
    s.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let fails: Vec<String> = r
            .outcomes
            .iter()
            .filter(|(o, _)| *o != Outcome::Success)
            .map(|(o, n)| {
                format!(
                    "{n} {}",
                    serde_json::to_value(o)
                        .ok()
                        .and_then(|v| v.as_str().map(String::from))
                        .unwrap_or_default()
                )
            })
            .collect();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.0} | {} | {} | {} | {} | {} | {} |",
            r.row,
            r.controller,
            r.trials,
            100.0 * r.success_rate,
            cell(r.avg_speed, 2),
            cell(r.t_p_ms, 3),
            cell(r.path_ratio, 2),
            cell(r.safety_distance, 2),
            cell(r.min_clearance, 2),
            if fails.is_empty() { "-".to_string() } else { fails.join(", ") },
        );
    }
    s
}

/// The paper's P2M on its Table I and II rows (spec section 10): the row's name here,
/// success %, average speed m/s.
#[allow(clippy::approx_constant)] // 3.14 m/s is the paper's speed on 7 + 7, not pi.
pub const PAPER_P2M: [(&str, f64, f64); 8] = [
    ("t1-7d7s", 95.0, 3.14),
    ("t1-13d13s", 65.0, 2.55),
    ("t1-25d19s", 40.0, 2.29),
    ("t1-25d", 50.0, 2.92),
    ("t1-44s", 60.0, 2.15),
    ("t2-slow", 90.0, 3.09),
    ("t2-medium", 80.0, 3.08),
    ("t2-fast", 60.0, 2.92),
];

/// A `beside_markdown` cell: success % and the successes' mean speed, `-` for no row.
fn success_cell(c: Option<(f64, Option<f64>)>) -> String {
    match c {
        Some((eta, Some(v))) => format!(" {eta:.0} % ({v:.2} m/s) |"),
        Some((eta, None)) => format!(" {eta:.0} % |"),
        None => " - |".to_string(),
    }
}

/// Runs side by side: one column per run (its label and its reports, as `p2m bench --json`
/// writes them), one line per row in the order the rows first appear, each cell the success
/// rate and, in brackets, the mean speed of the successes; then the paper's P2M where the row
/// is one of its (20 trials a row in the paper). A row a run did not fly reads `-`.
pub fn beside_markdown(runs: &[(String, Vec<RowReport>)]) -> String {
    let mut rows: Vec<&str> = Vec::new();
    for r in runs.iter().flat_map(|(_, reps)| reps) {
        if !rows.contains(&r.row.as_str()) {
            rows.push(&r.row);
        }
    }
    let paper = |row: &str| PAPER_P2M.iter().find(|p| p.0 == row);
    let with_paper = rows.iter().any(|r| paper(r).is_some());
    let mut s = String::from("| row |");
    for (label, reps) in runs {
        // The trials a row where every row of the run has as many.
        let n = reps.first().map(|r| r.trials).filter(|&n| reps.iter().all(|r| r.trials == n));
        let t = n.map_or_else(String::new, |n| format!(" ({n} trials)"));
        let _ = write!(s, " {label}{t} |");
    }
    if with_paper {
        s.push_str(" paper's P2M |");
    }
    s.push_str("\n|---|");
    s.push_str(&"---|".repeat(runs.len() + usize::from(with_paper)));
    s.push('\n');
    for row in rows {
        let _ = write!(s, "| {row} |");
        for (_, reps) in runs {
            let r = reps.iter().find(|r| r.row == row);
            s.push_str(&success_cell(r.map(|r| (100.0 * r.success_rate, r.avg_speed))));
        }
        if with_paper {
            s.push_str(&success_cell(paper(row).map(|&(_, eta, v)| (eta, Some(v)))));
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(row: &str, controller: &str, success_rate: f64, avg_speed: Option<f64>) -> RowReport {
        RowReport {
            row: row.into(),
            controller: controller.into(),
            trials: 100,
            seed: 0,
            success_rate,
            avg_speed,
            t_p_ms: None,
            path_ratio: None,
            safety_distance: None,
            min_clearance: None,
            flow_kernels: None,
            obs_layout: None,
            flow: None,
            outcomes: vec![(Outcome::Success, (100.0 * success_rate) as usize)],
            trials_detail: Vec::new(),
        }
    }

    #[test]
    fn runs_side_by_side_from_their_json() {
        let a = vec![
            row("t1-7d7s", "policy-assoc", 0.65, Some(2.52)),
            row("held-walk", "x", 0.09, Some(2.7)),
        ];
        // Through the JSON `p2m bench --json` writes, as `--beside` reads it.
        let b: Vec<RowReport> = serde_json::from_str(
            &serde_json::to_string(&[
                row("t1-7d7s", "policy", 0.63, Some(2.02)),
                row("t2-fast", "policy", 0.0, None),
            ])
            .unwrap(),
        )
        .unwrap();
        let t = beside_markdown(&[("assoc".into(), a), ("paper".into(), b)]);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines[0], "| row | assoc (100 trials) | paper (100 trials) | paper's P2M |");
        assert_eq!(lines[1], "|---|---|---|---|");
        assert_eq!(lines[2], "| t1-7d7s | 65 % (2.52 m/s) | 63 % (2.02 m/s) | 95 % (3.14 m/s) |");
        assert_eq!(lines[3], "| held-walk | 9 % (2.70 m/s) | - | - |");
        assert_eq!(lines[4], "| t2-fast | - | 0 % | 60 % (2.92 m/s) |");
        assert_eq!(lines.len(), 5);
    }
}
