//! `p2m fly`: the flight runtime on the vehicle (see the `fly` module).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use crate::fly::{self, config::FlyConfig, FlyOptions};

/// Fly the shipped models on a Mid-360 and PX4: a 50 Hz loop from LiDAR points to
/// acceleration setpoints, with failsafes (stale LiDAR or state, a bad tick, leaving
/// OFFBOARD, the geofence: brake to hover and tell the pilot; the goal: hold).
///
/// The pilot arms and switches to OFFBOARD unless --engage / --arm say otherwise. Exit
/// codes: 0 after a clean stop (signal, --duration, --exit-after-goal), 2 for a bad
/// configuration, model or start-up failure, with the key or file named.
#[derive(clap::Args, Debug, Clone)]
#[command(
    about = "Fly on the vehicle: Mid-360 in, PX4 acceleration setpoints out, 50 Hz, failsafes"
)]
pub struct Args {
    /// The flight configuration (TOML: `[lidar]`, `[px4]`, `[models]`, `[mount]`, `[flight]`,
    /// `[realtime]`; see docs/deployment.md). Unknown keys are errors.
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// The goal, ENU in PX4's local frame (x east, y north, z up), m; overrides
    /// flight.goal_m.
    #[arg(long, value_name = "X,Y,Z", value_parser = crate::args::vec3)]
    pub goal: Option<[f32; 3]>,
    /// Check the configuration and the models, say what would be connected and which
    /// `[realtime]` settings this machine would refuse, and exit (0 when valid, 2 naming
    /// the offending key or file, or a refused setting under `realtime.required`).
    #[arg(long)]
    pub dry_run: bool,
    /// Ask PX4 to switch to OFFBOARD after a second of setpoints, until it first gets
    /// there, never after the pilot switched away (by default the pilot switches).
    #[arg(long)]
    pub engage: bool,
    /// Ask PX4 to arm (by default the pilot arms).
    #[arg(long)]
    pub arm: bool,
    /// Stop after this many seconds.
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Stop this many seconds after the goal was reached (the runtime holds until then).
    #[arg(long, value_name = "S")]
    pub exit_after_goal: Option<f64>,
    /// Record every tick (inputs, stage outputs, command and reason) as MCAP, for Foxglove.
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
    /// Write the flight summary (deadlines, jitter, failsafes, counters) as JSON.
    #[arg(long, value_name = "FILE")]
    pub summary: Option<PathBuf>,
}

/// Runs `p2m fly`.
///
/// # Errors
/// A configuration, model or start-up failure.
pub fn run(a: &Args) -> Result<(), String> {
    let cfg = FlyConfig::load(&a.config)?;
    let opt = FlyOptions {
        goal_m: a.goal,
        engage: a.engage,
        arm: a.arm,
        duration_s: a.duration,
        exit_after_goal_s: a.exit_after_goal,
        summary: a.summary.clone(),
        record: a.record.clone(),
    };
    let goal = fly::goal(&cfg, &opt)?;
    if a.dry_run {
        // The policy's own checks (behind no flow, which any layout accepts) and the flow
        // stage, then the layout against the flow stage, as the flight's pipeline checks it.
        let fly::Models { flow, flow_name, declared, layout, .. } = fly::load_models(&cfg)?;
        if !layout.accepts(flow.kind()) {
            return Err(format!(
                "models.policy {}: {} (models.flow {flow_name})",
                cfg.models.policy.display(),
                p2m_core::PipelineError::NoRangeChange,
            ));
        }
        let refused = fly::realtime::probe(&cfg.realtime)?;
        println!(
            "{}: valid; would connect: {}",
            a.config.display(),
            fly::describe(&cfg, goal, &flow_name)
        );
        println!("the policy reads the {layout} observation");
        match (declared, &cfg.models.flow) {
            (Some(d), _) => println!("the policy was trained behind flow stage {d}"),
            (None, Some(_)) => {
                println!("the policy does not name its flow stage: models.flow does")
            }
            (None, None) => {
                println!("the policy does not name its flow stage: {flow_name} by its layout")
            }
        }
        if let fly::FlowChoice::Int8(net) = &flow {
            println!("{}", crate::flow_kernels::describe(net.kernels()));
        }
        for r in &refused {
            println!("would fly without it: {r}");
        }
        return Ok(());
    }
    crate::logging::init();
    let stop = Arc::new(AtomicBool::new(false));
    let s2 = stop.clone();
    ctrlc::set_handler(move || s2.store(true, Ordering::Relaxed))
        .map_err(|e| format!("signal handler: {e}"))?;
    let sum = fly::run(&cfg, &opt, stop)?;
    let json = serde_json::to_string_pretty(&sum).map_err(|e| e.to_string())?;
    tracing::info!(target: "p2m::fly", "stopped after {} ticks: {} deadline misses, goal reached {}", sum.ticks, sum.deadline_misses, sum.goal_reached);
    if let Some(p) = &opt.summary {
        std::fs::write(p, json).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(())
}
