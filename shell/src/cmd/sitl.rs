//! `p2m sitl`: the simulator behind the real protocols (see the `sitl` module).

use std::net::Ipv4Addr;
use std::path::PathBuf;

use p2m_sim::scenario::{self, Scenario};

use crate::sitl::{self, Faults, SitlOptions};

/// Run a benchmark world in real time behind an emulated Mid-360 (SDK2 packets and control
/// handshake on UDP) and an emulated PX4 (MAVLink on a serial port, e.g. one end of a
/// `socat` pty pair), for an unchanged `p2m fly` to fly. Prints the outcome; exit 0 when the
/// flight reached the goal, 1 when it ended otherwise, 2 on an error.
///
/// Set-up for a flight on one machine:
///   socat pty,raw,echo=0,link=/tmp/px4 pty,raw,echo=0,link=/tmp/fc &
///   p2m sitl --row t1-7d7s --px4 serial:/tmp/px4:921600 --write-config /tmp/fly.toml \
///            --fly-px4 serial:/tmp/fc:921600 --pilot-offboard-after 1 &
///   p2m fly --config /tmp/fly.toml --exit-after-goal 1
#[derive(clap::Args, Debug, Clone)]
#[command(
    verbatim_doc_comment,
    about = "The simulator behind the real protocols (an emulated Mid-360 on UDP, an emulated PX4 on a pty), for `p2m fly` to fly"
)]
pub struct Args {
    /// A shipped benchmark row (see `p2m bench --help`).
    #[arg(long, value_name = "NAME", conflicts_with = "scenario")]
    pub row: Option<String>,
    /// A scenario file of your own.
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// The trial seed (the world and the start).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The emulated PX4's MAVLink connection (`serial:PTY:921600`, `udpout:...`); leave
    /// it out when another program plays the autopilot (the vehicle then hovers).
    #[arg(long, value_name = "ADDRESS")]
    pub px4: Option<String>,
    /// The emulated Mid-360's address (any 127.x address works on Linux loopback).
    #[arg(long, default_value = "127.0.0.2")]
    pub sensor_ip: Ipv4Addr,
    /// Its command port.
    #[arg(long, default_value_t = 56100)]
    pub cmd_port: u16,
    /// Its discovery port.
    #[arg(long, default_value_t = 56000)]
    pub discovery_port: u16,
    /// The address forged packets come from (--fault-wrong-source).
    #[arg(long, default_value = "127.0.0.3")]
    pub stray_ip: Ipv4Addr,
    /// Play the pilot: switch to OFFBOARD this many seconds after the first setpoint.
    #[arg(long, value_name = "S")]
    pub pilot_offboard_after: Option<f64>,
    /// Stop after this many simulated (= real) seconds.
    #[arg(long, default_value_t = 60.0, value_name = "S")]
    pub duration: f64,
    /// After the flight ends (goal, collision), keep the world going this long, so the
    /// runtime sees it too.
    #[arg(long, default_value_t = 1.0, value_name = "S")]
    pub linger: f64,
    /// Write the result (outcome, and every setpoint and text the autopilot received) as
    /// JSON.
    #[arg(long, value_name = "FILE")]
    pub result: Option<PathBuf>,
    /// Write a `p2m fly` configuration for this world and these addresses, then run.
    #[arg(long, value_name = "FILE")]
    pub write_config: Option<PathBuf>,
    /// The autopilot connection written into that configuration (the pty's other end).
    #[arg(long, value_name = "ADDRESS", default_value = "serial:/tmp/fc:921600")]
    pub fly_px4: String,
    /// The host address written into it (where the sensor streams to).
    #[arg(long, default_value = "127.0.0.1")]
    pub host_ip: Ipv4Addr,
    /// Host ports written into it: commands at this port, points +1, IMU +2, push +3.
    #[arg(long, default_value_t = 56101)]
    pub host_port_base: u16,
    /// Fault: the sensor stops sending at this time, s.
    #[arg(long, value_name = "S")]
    pub fault_lidar_stop: Option<f64>,
    /// Fault: the autopilot stops sending state at this time, s.
    #[arg(long, value_name = "S")]
    pub fault_state_stop: Option<f64>,
    /// Fault: this fraction of point packets gets a flipped byte.
    #[arg(long, default_value_t = 0.0, value_name = "P")]
    pub fault_corrupt: f64,
    /// Fault: every point packet is sent this many times.
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub fault_flood: u32,
    /// Fault: forged point packets from --stray-ip from this time, s.
    #[arg(long, value_name = "S")]
    pub fault_wrong_source: Option<f64>,
    /// Fault: the pilot switches to POSCTL at this time, s.
    #[arg(long, value_name = "S")]
    pub fault_leave_offboard: Option<f64>,
}

/// Runs `p2m sitl`.
///
/// # Errors
/// A bad row or file, a socket or the connection.
pub fn run(a: &Args) -> Result<(), String> {
    let scenario: Scenario = match (&a.row, &a.scenario) {
        (Some(r), _) => scenario::builtin(r).map_err(|e| e.to_string())?,
        (None, Some(f)) => Scenario::load(f).map_err(|e| e.to_string())?,
        (None, None) => return Err("name a world: --row NAME or --scenario FILE".into()),
    };
    if !(0.0..=1.0).contains(&a.fault_corrupt) {
        return Err(format!("--fault-corrupt must be in 0..=1, got {}", a.fault_corrupt));
    }
    let o = SitlOptions {
        scenario,
        seed: a.seed,
        px4: a.px4.clone(),
        sensor_ip: a.sensor_ip,
        cmd_port: a.cmd_port,
        discovery_port: a.discovery_port,
        stray_ip: a.stray_ip,
        pilot_offboard_after_s: a.pilot_offboard_after,
        duration_s: a.duration,
        linger_s: a.linger,
        faults: Faults {
            lidar_stop_s: a.fault_lidar_stop,
            state_stop_s: a.fault_state_stop,
            corrupt: a.fault_corrupt,
            flood: a.fault_flood,
            wrong_source_s: a.fault_wrong_source,
            leave_offboard_s: a.fault_leave_offboard,
        },
        result: a.result.clone(),
    };
    if let Some(p) = &a.write_config {
        let text = sitl::fly_config(&o, &a.fly_px4, a.host_ip, a.host_port_base);
        std::fs::write(p, text).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    crate::logging::init();
    let r = sitl::run(&o)?;
    println!(
        "{}: {} after {:.2} s ({:.1} s in OFFBOARD)",
        o.scenario.name, r.outcome, r.t_end_s, r.offboard_s
    );
    if r.outcome == "success" {
        Ok(())
    } else {
        std::process::exit(1)
    }
}
