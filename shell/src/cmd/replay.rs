//! `p2m replay`: the pipeline on a capture of Livox traffic (see the `replay` module).

use std::path::PathBuf;

use crate::fly::config::FlyConfig;
use crate::replay::{self, ReplayOptions};

/// Run the flight pipeline on a tcpdump capture of Mid-360 traffic (pcap or pcapng, e.g.
/// `tcpdump -i eth0 -w flight.pcap udp port 56301`), deterministically: the same capture
/// gives the same files.
///
/// Writes per-stage arrays (distance_map.npy [N,36,6], flow.npy
/// [N,2,36,6], command.npy [N,3], flags.npy [N], time_us.npy [N]), replay.mcap (open it
/// in Foxglove) and summary.json.
#[derive(clap::Args, Debug, Clone)]
#[command(about = "Run the flight pipeline on a capture of Livox traffic: per-stage .npy and MCAP")]
pub struct Args {
    /// The capture.
    pub capture: PathBuf,
    /// The flight configuration of the capture (sensor address, point port, mount, models);
    /// default: the defaults of `p2m fly`.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// A MAVLink telemetry log (.tlog) of the same flight for the vehicle state; without
    /// one the vehicle is stationary at the origin, level, heading east.
    #[arg(long, value_name = "FILE")]
    pub mavlink: Option<PathBuf>,
    /// The goal, ENU m (the policy's input).
    #[arg(long, value_name = "X,Y,Z", value_parser = crate::args::vec3, default_value = "0,10,0")]
    pub goal: [f32; 3],
    /// Where the .npy arrays, replay.mcap and summary.json are written (created).
    #[arg(long, value_name = "DIR", default_value = "out/replay")]
    pub out: PathBuf,
}

/// Runs `p2m replay`.
///
/// # Errors
/// Inputs, models or outputs.
pub fn run(a: &Args) -> Result<(), String> {
    let config = match &a.config {
        Some(p) => FlyConfig::load(p)?,
        None => FlyConfig::default(),
    };
    let o = ReplayOptions {
        capture: a.capture.clone(),
        config,
        tlog: a.mavlink.clone(),
        goal_m: a.goal,
        out: a.out.clone(),
    };
    let s = replay::run(&o)?;
    println!(
        "{}: {} ticks, {} point batches ({} UDP datagrams of {} frames); {} policy ticks; outputs in {}",
        a.capture.display(),
        s.ticks,
        s.batches,
        s.capture.udp,
        s.capture.frames,
        s.policy_ticks,
        a.out.display()
    );
    Ok(())
}
