//! `p2m-train`: trains p2m's networks on the simulator.
//!
//! `p2m-train flow` trains the point-flow network (float, then quantisation-aware), exports
//! the core's int8 model file and writes its model card. Run it through `train/flow.sh`,
//! which installs libtorch (PyPI torch) for tch first.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use p2m_train::flow_train::{train_flow, FlowArgs};

/// p2m-train: train p2m's networks in its simulator.
#[derive(Parser)]
#[command(name = "p2m-train", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Train the int8 point-flow network and export it with its model card.
    Flow(FlowArgs),
    /// Train the policy (behaviour cloning from the privileged expert, DAgger, optionally
    /// PPO with the paper's reward) and export it (core model file and ONNX) with its model
    /// card; resumes a stopped run.
    Policy(PolicyArgs),
}

#[derive(clap::Args)]
struct PolicyArgs {
    /// The training configuration (TOML), e.g. the shipped policy's `train/policy.toml`.
    #[arg(long, default_value = "train/policy.toml")]
    config: PathBuf,
    /// Start again: delete the run directory's checkpoints first (otherwise a stopped run
    /// resumes after its last finished stage).
    #[arg(long)]
    fresh: bool,
    /// Check the configuration and its worlds and models, then exit.
    #[arg(long)]
    check: bool,
}

fn train_policy(a: &PolicyArgs) -> Result<(), String> {
    use p2m_train::policy_train::{train, Config};
    let cfg = Config::load(&a.config)?;
    cfg.worlds()?;
    p2m_train::imitation::StudentFlow::load(&cfg.flow_spec()?)?;
    if a.check {
        eprintln!(
            "{}: valid ({} worlds, {} stages)",
            a.config.display(),
            cfg.worlds.len(),
            cfg.stage.len()
        );
        return Ok(());
    }
    if a.fresh && cfg.run_dir.exists() {
        std::fs::remove_dir_all(&cfg.run_dir)
            .map_err(|e| format!("{}: {e}", cfg.run_dir.display()))?;
    }
    let reports = train(&cfg, &a.config)?;
    let card = p2m_train::policy_train::card(&cfg, &a.config, &reports);
    std::fs::write(&cfg.card, card).map_err(|e| format!("{}: {e}", cfg.card.display()))?;
    eprintln!("wrote {}", cfg.card.display());
    Ok(())
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let r = match cli.command {
        Cmd::Flow(a) => train_flow(&a),
        Cmd::Policy(a) => train_policy(&a),
    };
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("p2m-train: error: {e}");
            std::process::ExitCode::from(2)
        }
    }
}
