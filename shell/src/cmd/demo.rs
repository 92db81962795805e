//! `p2m demo`: the README's main command: a few benchmark trials flown with the shipped
//! models (without them, as when run outside the repository root, with the privileged expert,
//! and it says so), the table and
//! a plot per row.

use std::path::{Path, PathBuf};

use crate::cmd::bench;
use crate::shipped::SHIPPED_POLICY;

/// Fly a few benchmark trials with the shipped models (or, where they are missing, the expert),
/// print the metrics table and write a top-down plot per row.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Trials per row.
    #[arg(long, default_value_t = 10)]
    pub trials: usize,
    /// Row seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Where the plots and the JSON go.
    #[arg(long, default_value = "out/demo", value_name = "DIR")]
    pub out: PathBuf,
    /// Worker threads (default: every core).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// The rows the demo flies.
pub const DEMO_ROWS: [&str; 3] = ["t1-7d7s", "t1-25d19s", "t2-fast"];

/// Runs the command.
pub fn run(a: &Args) -> Result<(), String> {
    let shipped = Path::new(SHIPPED_POLICY).is_file();
    let controller = if shipped {
        println!("p2m demo: flying the shipped policy ({SHIPPED_POLICY}, on motion by association with rigid bodies over 7 ticks) through the core pipeline on the emulated Mid-360");
        "policy".to_string()
    } else {
        println!(
            "p2m demo: {SHIPPED_POLICY} is missing (run from the repository root), so this flies the privileged expert (true obstacle states)"
        );
        "expert".to_string()
    };
    let args = bench::Args {
        row: DEMO_ROWS.iter().map(|s| s.to_string()).collect(),
        all: false,
        scenario: Vec::new(),
        trials: a.trials,
        seed: a.seed,
        controller,
        json: Some(a.out.join("demo.json")),
        plot: Some(a.out.clone()),
        plot_trials: a.trials,
        threads: a.threads,
        no_timing: false,
        quiet: false,
        flow: None,
        beside: Vec::new(),
    };
    let scns = bench::scenarios(&args)?;
    let reports = bench::fly_rows(&args, &scns)?;
    print!("{}", p2m_sim::bench::markdown(&reports));
    for r in &reports {
        println!("plot: {}", a.out.join(format!("{}.svg", r.row)).display());
    }
    println!("every trial: {}", a.out.join("demo.json").display());
    Ok(())
}
