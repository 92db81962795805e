//! `p2m`: the flight-autonomy runtime's command line.
//!
//! Every command has `--help`. Errors are one line on stderr, `p2m: error: ...`, and exit
//! code 2.

use p2m::cmd;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// p2m: fly a quadrotor through static and moving obstacles from LiDAR points to motion.
#[derive(Parser)]
#[command(name = "p2m", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Fly a few benchmark trials with the shipped models (or the expert until a policy
    /// ships), print the metrics and write a plot per row.
    Demo(cmd::demo::Args),
    /// Run the paper's benchmark rows: seeded trials in parallel, a Markdown table, JSON and
    /// top-down plots.
    Bench(cmd::bench::Args),
    /// Score the flow estimators against the simulator's exact flow on held-out worlds.
    FlowEval(cmd::flow_eval::Args),
    // Its --help is the Args' documentation (the failsafes, exit codes, set-up).
    Fly(cmd::fly::Args),
    /// Run the geometry stages on one point cloud and write each stage's output as .npy.
    Inspect(cmd::inspect::Args),
    // Its --help is the Args' documentation (the failsafes, exit codes, set-up).
    Replay(cmd::replay::Args),
    // Its --help is the Args' documentation (the failsafes, exit codes, set-up).
    Sitl(cmd::sitl::Args),
    /// Import, export and run policy models (core model files and ONNX).
    #[command(subcommand)]
    Model(cmd::model::Cmd),
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) if !e.use_stderr() => {
            // --help and --version.
            let _ = e.print();
            return ExitCode::SUCCESS;
        }
        Err(e) => {
            // One line, like every other error of ours; `--help` has the details.
            let text = e.to_string();
            let first = text.lines().next().unwrap_or("invalid arguments");
            eprintln!("p2m: {first} (see --help)");
            return ExitCode::from(2);
        }
    };
    p2m::flow_kernels::declare_cpu();
    let result = match cli.command {
        Command::Demo(a) => cmd::demo::run(&a),
        Command::Bench(a) => cmd::bench::run(&a),
        Command::FlowEval(a) => cmd::flow_eval::run(&a),
        Command::Fly(a) => cmd::fly::run(&a),
        Command::Inspect(a) => cmd::inspect::run(&a),
        Command::Model(c) => cmd::model::run(&c),
        Command::Replay(a) => cmd::replay::run(&a),
        Command::Sitl(a) => cmd::sitl::run(&a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("p2m: error: {e}");
            ExitCode::from(2)
        }
    }
}
