//! `p2m bench`: the paper's benchmark rows, flown in parallel, as a table, JSON and plots.

use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressStyle};
use p2m_core::nn::ObsLayout;
use p2m_core::qflow::Kernels;
use p2m_core::FlowEstimator;
use p2m_sim::bench::{markdown, report, run_row, ControllerFactory, RowReport, RunOptions};
use p2m_sim::episode::Controller;
use p2m_sim::expert::{Expert, ExpertParams};
use p2m_sim::lidar::Mid360Params;
use p2m_sim::mapplan::{MapExpert, MapPlannerParams};
use p2m_sim::plot::row_svg;
use p2m_sim::policy::PolicyController;
use p2m_sim::scenario::{self, Scenario, ROWS};

use crate::shipped::{undeclared_or, PAPER_POLICY, SHIPPED_ASSOCIATION, SHIPPED_POLICY};
use p2m_core::flow::flow_stage_matches;

/// Run benchmark rows: N seeded trials each, in parallel on all cores, and report per row
/// the success rate, average speed, tick latency, path ratio, safety distance and minimum
/// clearance (definitions: the p2m-sim crate's `bench` module).
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// A shipped row (t1-7d7s, t1-13d13s, t1-25d19s, t1-25d, t1-44s, t2-slow, t2-medium,
    /// t2-fast, or training, held-walk, held-walk-tall, held-stop, held-thrown); repeatable.
    #[arg(long, value_name = "NAME")]
    pub row: Vec<String>,
    /// Every Table I and Table II row (with any `--row` added).
    #[arg(long)]
    pub all: bool,
    /// A scenario file of your own (TOML, as in sim/scenarios/); repeatable.
    #[arg(long, value_name = "FILE")]
    pub scenario: Vec<PathBuf>,
    /// Trials per row.
    #[arg(long, default_value_t = 100)]
    pub trials: usize,
    /// Row seed: trial i flies with a seed derived from it and i.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// `policy` (the shipped models/policy.p2mm: the range-flow observation on motion by
    /// association with rigid bodies over 7 ticks), `expert` (the privileged planner),
    /// `expert-visible` (the planner against only the obstacles the drone's LiDAR has seen
    /// in the last 0.5 s), `map-expert` (the planner on the policy's own input: distance map,
    /// flow and state, through the core pipeline), `map-expert-range` (it, with each
    /// obstacle's motion along the line of sight from the flow stage's change of range: the
    /// channel of a range-flow network or of motion by association where `--flow` is one, else
    /// the core's range-flow baseline along the pipeline's flow, `p2m_core::rangeflow`) or a
    /// policy model file
    /// (P2MMODEL);
    /// policies fly through the core pipeline on the emulated Mid-360.
    #[arg(
        long,
        default_value = "policy",
        value_name = "policy|expert|expert-visible|map-expert|map-expert-range|MODEL"
    )]
    pub controller: String,
    /// Write every row and trial as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Write a top-down SVG plot per row into this directory.
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
    /// Trials drawn in each plot (the first ones).
    #[arg(long, default_value_t = 10)]
    pub plot_trials: usize,
    /// Worker threads (default: every core).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Leave the latency t_p out (null), so the JSON is byte-identical run to run.
    #[arg(long)]
    pub no_timing: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// The flow stage a policy flies with: an int8 flow network file (P2MMODEL), a float
    /// ONNX flow model (`*.onnx`: two [1, 3, 96, 16] stacks in, [1, 2, 96, 16] as NeuFlow or
    /// [1, 2, 36, 6] out; run by tract), `block` for the core's block matching,
    /// `association` for motion by association in space (`p2m_core::assoc`: the fine grids
    /// and the drone's positions, no frames, no network; it gives the change of range too),
    /// `association-rigid` for it with each compact surface moved as one body
    /// (`p2m_core::assoc::Motion::Rigid`: the motion across the line of sight that the
    /// nearest matches miss), either with `-TICKS` for another interval than 10 ticks
    /// (`association-rigid-7`), or `none` (flow channels zero: for a policy trained without
    /// flow). Default: the one the policy file declares it was trained behind (`p2m model
    /// flow-stage FILE`; every shipped policy does), else by its layout,
    /// `association-rigid-7` for a range-flow policy and the int8 network models/flow.p2mm
    /// for a paper-layout one (a file declaring an int8 network flies models/flow.p2mm
    /// where it is of the paper layout, and needs the network named where it is not); for
    /// the map planners, `association-rigid-7`. Naming another than the file declares flies
    /// that one, with a note.
    #[arg(long, value_name = "MODEL|ONNX|block|association[-rigid][-TICKS]|none")]
    pub flow: Option<String>,
    /// Fly nothing: print earlier runs' JSON (`--json`) side by side, one column per file
    /// (success and the mean speed of the successes, with the paper's P2M on its rows);
    /// `LABEL=FILE` names the column, else the file's stem does; repeatable (a label given
    /// again adds the file's rows to its column).
    #[arg(long, value_name = "[LABEL=]FILE")]
    pub beside: Vec<String>,
}

/// A flow stage as `--flow` names it, loaded once per row.
enum Flow {
    Block,
    None,
    /// The file and the kernels every trial runs, and whether it is a range-flow model.
    Int8(Vec<u8>, Kernels, bool),
    /// Loaded once here; every trial's controller shares its plan.
    Onnx(p2m_tract::flow::TractFlow),
    /// Motion by association in space (`p2m_core::assoc`), with its config.
    Association(p2m_core::assoc::AssocConfig),
}

impl Flow {
    /// Whether it gives the change of range from a channel of its own.
    fn range_channel(&self) -> bool {
        match self {
            Flow::Int8(_, _, r) => *r,
            Flow::Onnx(t) => t.range_flow(),
            Flow::Association(_) => true,
            Flow::Block | Flow::None => false,
        }
    }

    /// What it gives the observation.
    fn kind(&self) -> p2m_core::FlowKind {
        match self {
            Flow::None => p2m_core::FlowKind::None,
            _ if self.range_channel() => p2m_core::FlowKind::ImageAndRange,
            _ => p2m_core::FlowKind::Image,
        }
    }
}

/// Loads the flow stage `flow` names (as `--flow`).
fn load_flow(flow: &str) -> Result<Flow, String> {
    Ok(match (flow, p2m_core::assoc::AssocConfig::named(flow)) {
        (_, Some(c)) => Flow::Association(c),
        ("block", _) => Flow::Block,
        ("none", _) => Flow::None,
        _ => {
            let hint = p2m_core::assoc::AssocConfig::name_hint(flow);
            let f = std::fs::read(flow).map_err(|e| format!("--flow {flow}: {e}{hint}"))?;
            if flow.ends_with(".onnx") {
                Flow::Onnx(
                    p2m_tract::flow::TractFlow::load(&f).map_err(|e| format!("{flow}: {e}"))?,
                )
            } else {
                let kernels = crate::flow_kernels::choice("auto")?;
                let probe =
                    crate::flow_kernels::load(&f, kernels).map_err(|e| format!("{flow}: {e}"))?;
                Flow::Int8(f, probe.kernels(), probe.weights().range_flow)
            }
        }
    })
}

/// The controllers of a row: their name, how to build one, and what they run.
pub struct Controllers {
    /// The controller's name in the report.
    pub name: String,
    /// Builds one per worker.
    pub make: Box<ControllerFactory>,
    /// The int8 flow network's kernel family, where it runs one.
    pub kernels: Option<Kernels>,
    /// The observation layout of the policy it flies or sees through (none for the
    /// privileged planners).
    pub layout: Option<ObsLayout>,
    /// The flow stage, as `--flow` names it (none for the privileged planners).
    pub flow: Option<String>,
}

/// Builds controllers of the chosen kind.
pub fn controller_factory(
    kind: &str,
    flow: Option<&str>,
    scn: &Scenario,
) -> Result<Controllers, String> {
    let expert = match kind {
        "expert" => Some(ExpertParams::default()),
        "expert-visible" => Some(ExpertParams { visible_only: true, ..ExpertParams::default() }),
        _ => None,
    };
    if let Some(prm) = expert {
        return Ok(Controllers {
            name: kind.into(),
            make: Box::new(move || Box::new(Expert::new(prm)) as Box<dyn Controller>),
            kernels: None,
            layout: None,
            flow: None,
        });
    }
    // The map planner sees through a pipeline configured with a shipped policy (whose own
    // command it does not use): the range-flow one, or the paper-layout one where the flow
    // stage gives no change of range.
    let map = kind == "map-expert" || kind == "map-expert-range";
    let range = kind == "map-expert-range";
    let map_flow = match flow.unwrap_or(SHIPPED_ASSOCIATION) {
        f if map => Some((f, load_flow(f)?)),
        _ => None,
    };
    let path = match &map_flow {
        Some((_, f)) if f.kind() == p2m_core::FlowKind::Image => Path::new(PAPER_POLICY),
        Some(_) => Path::new(SHIPPED_POLICY),
        None if kind == "policy" => Path::new(SHIPPED_POLICY),
        None => Path::new(kind),
    };
    let bytes = std::fs::read(path).map_err(|e| {
        if kind == "policy" || map {
            format!("{}: {e} (run from the repository root, or name a model file or --controller expert)", path.display())
        } else {
            format!("{}: {e}", path.display())
        }
    })?;
    let name = if map {
        kind.to_string()
    } else {
        path.file_stem().map_or_else(|| kind.to_string(), |s| s.to_string_lossy().into_owned())
    };
    // Check the models once here, so a bad file is one clear error.
    // (behind no flow, which any layout accepts: the flow stage is checked against the
    // layout below).
    let layout = PolicyController::with_estimator(&name, &bytes, &scn.lidar, p2m_core::NoFlow)
        .map_err(|e| format!("{}: {e}", path.display()))?
        .pipeline()
        .obs_layout();
    let (flow, flow_model) = match map_flow {
        Some((f, model)) => (f.to_string(), model),
        None => {
            // The flow stage the file declares (else its layout's); another one named by
            // --flow flies, with a note (the ablations fly the shipped policy behind none).
            let declared =
                crate::shipped::declared(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
            let f = match flow {
                Some(f) => {
                    if let Some(d) = declared.filter(|d| !flow_stage_matches(d, f)) {
                        let note = format!(
                            "p2m: note: {} was trained behind flow stage {d}; it flies behind \
                             --flow {f}",
                            path.display()
                        );
                        // Once a run, not once a row.
                        static NOTED: std::sync::Mutex<Vec<String>> =
                            std::sync::Mutex::new(Vec::new());
                        let mut noted = NOTED.lock().unwrap_or_else(|e| e.into_inner());
                        if !noted.contains(&note) {
                            eprintln!("{note}");
                            noted.push(note);
                        }
                    }
                    f
                }
                None => undeclared_or(declared, layout)
                    .map_err(|e| format!("{}: {e}", path.display()))?,
            };
            (f.to_string(), load_flow(f)?)
        }
    };
    let kernels = match &flow_model {
        Flow::Int8(_, k, _) => Some(*k),
        _ => None,
    };
    let channel = flow_model.range_channel();
    let kind = flow_model.kind();
    if !layout.accepts(kind) {
        return Err(format!(
            "{}: the policy reads the {layout} observation, but --flow {flow} gives no change \
             of range (name a range-flow network, such as models/flow-range.p2mm, or `none` \
             for the ablation)",
            path.display()
        ));
    }
    let lidar = scn.lidar;
    let n = name.clone();
    let build = move || -> Result<Box<dyn Controller>, String> {
        fn with<E: FlowEstimator + 'static>(
            n: &str,
            bytes: &[u8],
            lidar: &Mid360Params,
            e: E,
            (map, range, channel): (bool, bool, bool),
        ) -> Result<Box<dyn Controller>, String> {
            let pc =
                PolicyController::with_estimator(n, bytes, lidar, e).map_err(|e| e.to_string())?;
            Ok(if map {
                let mut m = MapExpert::new(MapPlannerParams::default(), pc);
                m.reads_range = range;
                m.range_channel = channel;
                Box::new(m)
            } else {
                Box::new(pc)
            })
        }
        let how = (map, range, channel);
        match &flow_model {
            Flow::Block => with(&n, &bytes, &lidar, p2m_core::BlockMatcher::new(), how),
            Flow::None => with(&n, &bytes, &lidar, p2m_core::NoFlow, how),
            Flow::Int8(f, k, _) => {
                let net = crate::flow_kernels::load(f, Some(*k))?;
                with(&n, &bytes, &lidar, *net, how)
            }
            Flow::Onnx(t) => with(&n, &bytes, &lidar, t.share(), how),
            Flow::Association(c) => with(&n, &bytes, &lidar, crate::fly::associator(*c)?, how),
        }
    };
    Ok(Controllers {
        name,
        make: Box::new(move || match build() {
            Ok(c) => c,
            // Checked above, so this does not happen; if it did, the row would show it as
            // a hover controller, not as the policy.
            Err(e) => {
                eprintln!(
                    "p2m: error: the policy failed to load in a worker ({e}); that worker hovers"
                );
                Box::new(p2m_sim::episode::Hover) as Box<dyn Controller>
            }
        }),
        kernels,
        layout: Some(layout),
        flow: Some(flow),
    })
}

/// The shipped rows `names`, then the scenario files `files`, in order.
pub fn load_scenarios(names: &[String], files: &[PathBuf]) -> Result<Vec<Scenario>, String> {
    let rows = names.iter().map(|n| scenario::builtin(n).map_err(|e| e.to_string()));
    let files = files.iter().map(|f| Scenario::load(f).map_err(|e| e.to_string()));
    rows.chain(files).collect()
}

/// The scenarios the arguments name, in order.
pub fn scenarios(a: &Args) -> Result<Vec<Scenario>, String> {
    // `--all` is the Table I and II rows; `--row` adds to them.
    let mut names: Vec<String> =
        if a.all { ROWS.iter().map(|s| s.to_string()).collect() } else { Vec::new() };
    for r in &a.row {
        if !names.contains(r) {
            names.push(r.clone());
        }
    }
    let out = load_scenarios(&names, &a.scenario)?;
    if out.is_empty() {
        return Err("name a row (--row NAME), --all or --scenario FILE".into());
    }
    Ok(out)
}

/// Flies the rows and writes the outputs; returns the reports.
pub fn fly_rows(a: &Args, scns: &[Scenario]) -> Result<Vec<RowReport>, String> {
    if a.trials == 0 {
        return Err("--trials must be at least 1".into());
    }
    let threads =
        a.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let bar = if a.quiet {
        ProgressBar::hidden()
    } else {
        let b = ProgressBar::new((a.trials * scns.len()) as u64);
        b.set_style(
            ProgressStyle::with_template(
                "{prefix:>10} [{bar:40}] {pos}/{len} trials {elapsed} (eta {eta})",
            )
            .map_err(|e| e.to_string())?
            .progress_chars("=> "),
        );
        b
    };
    if let Some(d) = &a.plot {
        std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
    }
    let mut reports = Vec::new();
    for scn in scns {
        let Controllers { name, make, kernels, layout, flow } =
            controller_factory(&a.controller, a.flow.as_deref(), scn)?;
        bar.set_prefix(scn.name.clone());
        let opts = RunOptions {
            trials: a.trials,
            seed: a.seed,
            threads,
            traced: if a.plot.is_some() { a.plot_trials } else { 0 },
        };
        let flights = run_row(scn, &opts, make.as_ref(), &|| bar.inc(1));
        let mut rep = report(&scn.name, &name, a.seed, &flights, !a.no_timing);
        rep.flow_kernels = kernels.map(|k| k.name().to_string());
        rep.obs_layout = layout.map(|l| l.name().to_string());
        rep.flow = flow;
        if let Some(d) = &a.plot {
            let f = d.join(format!("{}.svg", scn.name));
            std::fs::write(&f, row_svg(scn, &rep, &flights))
                .map_err(|e| format!("{}: {e}", f.display()))?;
        }
        reports.push(rep);
    }
    bar.finish_and_clear();
    if let Some(f) = &a.json {
        if let Some(dir) = f.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
        let text = serde_json::to_string_pretty(&reports).map_err(|e| e.to_string())?;
        std::fs::write(f, text + "\n").map_err(|e| format!("{}: {e}", f.display()))?;
    }
    Ok(reports)
}

/// The `--beside` table of the runs `specs` names (`[LABEL=]FILE`).
pub fn beside(specs: &[String]) -> Result<String, String> {
    let mut runs: Vec<(String, Vec<RowReport>)> = Vec::new();
    for spec in specs {
        let (label, file) = match spec.split_once('=') {
            Some((l, f)) => (l.to_string(), PathBuf::from(f)),
            None => {
                let f = PathBuf::from(spec);
                let stem = f.file_stem().map(|s| s.to_string_lossy().into_owned());
                (stem.unwrap_or_else(|| spec.clone()), f)
            }
        };
        let text =
            std::fs::read_to_string(&file).map_err(|e| format!("{}: {e}", file.display()))?;
        let reps: Vec<RowReport> = serde_json::from_str(&text)
            .map_err(|e| format!("{}: not a `p2m bench --json` report: {e}", file.display()))?;
        // A label given again adds its rows to its column (a run's held-out rows, say).
        match runs.iter_mut().find(|(l, _)| *l == label) {
            Some((_, r)) => r.extend(reps),
            None => runs.push((label, reps)),
        }
    }
    Ok(p2m_sim::bench::beside_markdown(&runs))
}

/// Runs the command.
pub fn run(a: &Args) -> Result<(), String> {
    if !a.beside.is_empty() {
        print!("{}", beside(&a.beside)?);
        return Ok(());
    }
    let scns = scenarios(a)?;
    let reports = fly_rows(a, &scns)?;
    print!("{}", markdown(&reports));
    // Which observation the policy reads and which flow stage fills it (the JSON has them
    // per row as `obs_layout` and `flow`).
    if let Some(r) = reports.iter().find(|r| r.obs_layout.is_some()) {
        let layout = r.obs_layout.as_deref().unwrap_or_default();
        let flow = r.flow.as_deref().unwrap_or_default();
        println!("\n{}: the {layout} observation, flow stage {flow}", r.controller);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        bench: Args,
    }

    fn rows(argv: &[&str]) -> Vec<String> {
        let cli = Cli::parse_from(std::iter::once("bench").chain(argv.iter().copied()));
        scenarios(&cli.bench).unwrap().into_iter().map(|s| s.name).collect()
    }

    #[test]
    fn all_takes_added_rows_once() {
        let all = rows(&["--all"]);
        assert_eq!(all, ROWS);
        let more = rows(&["--all", "--row", "held-walk", "--row", "t1-7d7s"]);
        assert_eq!(more.len(), ROWS.len() + 1);
        assert_eq!(more.last().map(String::as_str), Some("held-walk"));
        assert_eq!(rows(&["--row", "t2-fast"]), ["t2-fast"]);
    }

    #[test]
    fn beside_reads_runs_and_joins_a_label_given_twice() {
        let dir = std::env::temp_dir().join(format!("p2m-beside-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let write = |file: &str, row: &str, controller: &str| {
            let rep = vec![report(row, controller, 0, &[], false)];
            let f = dir.join(file);
            std::fs::write(&f, serde_json::to_string(&rep).unwrap()).unwrap();
            f.display().to_string()
        };
        let (a, held, b) = (
            write("a.json", "t1-7d7s", "x"),
            write("a-held.json", "held-walk", "x"),
            write("b.json", "t1-7d7s", "y"),
        );
        let t = beside(&[format!("A={a}"), format!("A={held}"), b]).unwrap();
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines[0], "| row | A (0 trials) | b (0 trials) | paper's P2M |");
        assert_eq!(lines[2], "| t1-7d7s | 0 % | 0 % | 95 % (3.14 m/s) |");
        assert_eq!(lines[3], "| held-walk | 0 % | - | - |");
        let bad = dir.join("bad.json");
        std::fs::write(&bad, "| row |").unwrap();
        let e = beside(&[bad.display().to_string()]).unwrap_err();
        assert!(e.contains("not a `p2m bench --json` report"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
