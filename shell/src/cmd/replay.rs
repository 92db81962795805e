//! `p2m replay`: the flight's tick step on a flight's recording or a capture of Livox
//! traffic (see the `replay` module).

use std::path::PathBuf;

use crate::fly::config::FlyConfig;
use crate::replay::{self, ReplayOptions};

/// Run the flight's tick step (the one `p2m fly` runs) on recorded inputs, deterministically:
/// the same input gives the same files.
///
/// * A flight's own recording (`p2m fly --record flight.mcap`): every tick's inputs as the
///   flight had them; the replay gives every command the flight sent, bit for bit, and
///   says whether it did (a changed model or configuration shows where it would differ).
/// * A tcpdump capture of Mid-360 traffic (pcap or pcapng, e.g.
///   `tcpdump -i eth0 -w flight.pcap udp port 56301`), with a telemetry log for the state.
///
/// Writes per-stage arrays (distance_map.npy [N,36,6], flow.npy [N,3,36,6]
/// (elevation, azimuth, range change / 2.5 m), command.npy [N,3], flags.npy [N], time_us.npy [N]),
/// replay.mcap (open it in Foxglove) and summary.json.
#[derive(clap::Args, Debug, Clone)]
#[command(
    about = "Run the flight's tick step on a flight's recording (MCAP) or a capture of Livox traffic: per-stage .npy and MCAP"
)]
pub struct Args {
    /// A flight's recording (MCAP, from `p2m fly --record`) or a capture (pcap, pcapng).
    pub capture: PathBuf,
    /// The flight configuration of the capture (sensor address, point port, mount, models);
    /// default: the defaults of `p2m fly`.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// A MAVLink telemetry log (.tlog) of the same flight for the vehicle state of a
    /// capture; without one the vehicle is stationary at the origin, level, heading east.
    /// (A recording carries its state.)
    #[arg(long, value_name = "FILE")]
    pub mavlink: Option<PathBuf>,
    /// The goal, ENU m (the policy's input); default: a recording's own, 0,10,0 for a
    /// capture.
    #[arg(long, value_name = "X,Y,Z", value_parser = crate::args::vec3, allow_hyphen_values = true)]
    pub goal: Option<[f32; 3]>,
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
    let what = match &s.recording {
        Some(c) if c.differing == 0 && c.missing_ticks == 0 => format!(
            "every command identical to the flight's ({} of {} recorded ticks compared)",
            c.compared, c.ticks
        ),
        Some(c) => format!(
            "{} of {} compared commands differ from the flight's (first at tick {}); {} ticks missing from the recording",
            c.differing,
            c.compared,
            c.first_differing_tick.map_or("-".into(), |t| t.to_string()),
            c.missing_ticks
        ),
        None => format!("{} UDP datagrams of {} frames", s.capture.udp, s.capture.frames),
    };
    println!(
        "{}: {} ticks, {} point batches ({what}); {} policy ticks; outputs in {}",
        a.capture.display(),
        s.ticks,
        s.batches,
        s.policy_ticks,
        a.out.display()
    );
    Ok(())
}
