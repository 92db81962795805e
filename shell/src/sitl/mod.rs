//! `p2m sitl`: the simulator behind the real protocols, so the unchanged `p2m fly` binary
//! flies it. The world, the vehicle and the Mid-360's scan are the sim crate's
//! [`Episode`]; the sensor is an emulated Mid-360 on UDP ([`mid360`]) and the autopilot an
//! emulated PX4 on a MAVLink connection, a pty pair in the tests ([`autopilot`]). It runs
//! in real time at 50 Hz; each tick's packets are sent at the start of the next tick, when
//! their capture times have passed.
//!
//! Faults for the failsafe tests are injected here, at the time given: the LiDAR or the
//! state stream stops, a fraction of point packets is corrupted, every packet is sent N
//! times (a flood), forged packets arrive from a wrong address, the pilot leaves OFFBOARD.

pub mod autopilot;
pub mod mid360;

use std::net::{Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use p2m_sim::episode::{Episode, DT_S};
use p2m_sim::scenario::Scenario;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use mid360::{Delivery, OutPacket};
use p2m_proto::livox::wire::{ImuSample, G_M_S2, POINTS_PER_PACKET};
use p2m_proto::px4::{PX4_MAIN_OFFBOARD, PX4_MAIN_POSCTL};

/// Faults, each from a time (s of simulation).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Faults {
    /// The sensor stops sending.
    pub lidar_stop_s: Option<f64>,
    /// The autopilot stops sending state.
    pub state_stop_s: Option<f64>,
    /// This fraction of point packets gets a flipped byte.
    pub corrupt: f64,
    /// Every point packet is sent this many times.
    pub flood: u32,
    /// Forged point packets (a wall 1 m ahead) from the wrong address, from this time.
    pub wrong_source_s: Option<f64>,
    /// The pilot switches to POSCTL.
    pub leave_offboard_s: Option<f64>,
}

/// The SITL's options.
#[derive(Debug, Clone)]
pub struct SitlOptions {
    /// The world.
    pub scenario: Scenario,
    /// Its trial seed.
    pub seed: u64,
    /// The emulated PX4's MAVLink connection (`serial:PTY:921600`); `None`: no autopilot
    /// (a separate one, pymavlink in a test, plays it; the vehicle then hovers).
    pub px4: Option<String>,
    /// The emulated sensor's address.
    pub sensor_ip: Ipv4Addr,
    /// Its command port.
    pub cmd_port: u16,
    /// Its discovery port.
    pub discovery_port: u16,
    /// Where forged packets come from.
    pub stray_ip: Ipv4Addr,
    /// The pilot switches to OFFBOARD this long after setpoints start arriving (when the
    /// world starts), s.
    pub pilot_offboard_after_s: Option<f64>,
    /// Stop after this long, s.
    pub duration_s: f64,
    /// After the flight ends, keep the world going this long, s.
    pub linger_s: f64,
    /// Faults.
    pub faults: Faults,
    /// Write the result here (JSON).
    pub result: Option<PathBuf>,
}

/// How the SITL run ended and what the autopilot saw.
#[derive(Debug, Serialize)]
pub struct SitlResult {
    /// The flight's outcome (`success`, `collision`, ...), or `stopped` at the time limit.
    pub outcome: String,
    /// Simulation time at the end, s.
    pub t_end_s: f64,
    /// Smallest clearance to an obstacle, m.
    pub min_clearance_m: f64,
    /// Time in OFFBOARD, s.
    pub offboard_s: f64,
    /// The last true position, m.
    pub final_position_m: [f64; 3],
    /// The goal, m.
    pub goal_m: [f64; 3],
    /// Point packets sent (copies included).
    pub packets_sent: u64,
    /// Point packets sent with a flipped byte (copies included).
    pub corrupted: u64,
    /// Forged packets sent from the wrong address.
    pub forged: u64,
    /// Ticks that overran real time.
    pub late_ticks: u64,
    /// The faults applied.
    pub faults: Faults,
    /// The autopilot's record (empty without one).
    pub autopilot: Option<autopilot::AutopilotLog>,
}

/// Runs the SITL until the flight ends or the time limit.
///
/// # Errors
/// A socket or the MAVLink connection.
pub fn run(o: &SitlOptions) -> Result<SitlResult, String> {
    let mut mid =
        mid360::Mid360Emu::start(o.sensor_ip, o.cmd_port, o.discovery_port, Some(o.stray_ip))
            .map_err(|e| format!("emulated Mid-360 on {}: {e}", o.sensor_ip))?;
    let ap = match &o.px4 {
        Some(a) => Some(autopilot::Autopilot::start(a)?),
        None => None,
    };
    // The SITL's own --duration limits the run, not the scenario's step limit.
    let mut scn = o.scenario.clone();
    scn.max_steps =
        scn.max_steps.max((o.duration_s / DT_S).ceil().min(f64::from(u32::MAX)) as u32 + 1);
    let mut ep = Episode::new(&scn, o.seed, true, false);
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed ^ 0xfa17);
    let goal = ep.goal();
    tracing::info!(target: "p2m::sitl", "emulated Mid-360 at {}:{}, PX4 on {:?}; start {:?}, goal {:?}", o.sensor_ip, o.cmd_port, o.px4, ep.start(), goal);
    let f = &o.faults;
    let (mut packets_sent, mut late, mut offboard_ticks) = (0u64, 0u64, 0u64);
    let (mut corrupted, mut forged_sent) = (0u64, 0u64);
    let (mut left, mut engaged) = (false, false);
    let mut held: Vec<OutPacket> = Vec::new();
    let mut imu_held: Vec<(u64, ImuSample)> = Vec::new();
    let mut outcome = "stopped".to_string();
    // The world starts with the first setpoint (the vehicle waits in the air before), so a
    // flight is the benchmark trial `seed` from its first tick.
    if let Some(ap) = &ap {
        let wait = Instant::now();
        let mut beat = 0u32;
        while ap.shared.lock().map(|s| s.log.setpoints.is_empty()).unwrap_or(true) {
            if wait.elapsed() > Duration::from_secs(30) {
                return Err("no setpoint from the runtime within 30 s".into());
            }
            if beat.is_multiple_of(50) {
                ap.send_heartbeat();
            }
            beat += 1;
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    let t0 = Instant::now();
    let mut step: u64 = 0;
    let (mut ended_at, mut t_end): (Option<f64>, f64) = (None, 0.0);
    loop {
        let deadline = t0 + Duration::from_secs_f64(step as f64 * DT_S);
        let now = Instant::now();
        if now < deadline {
            std::thread::sleep(deadline - now);
        } else if now - deadline > Duration::from_millis(20) {
            late += 1;
        }
        let t = ep.time_s();
        if t >= o.duration_s {
            break;
        }
        // Last tick's packets are sent during this tick, each 20 ms after its capture
        // (paced like the sensor, not in one burst), once this tick's state is out.
        let due = std::mem::take(&mut held);
        let imu_due = std::mem::take(&mut imu_held);
        if let Some(end) = ep.check() {
            // The runtime sees the end a tick later: keep the world going a little so it
            // can (the goal hold, say), then stop.
            if ended_at.is_none() {
                outcome = format!("{end:?}").to_lowercase();
                t_end = t;
                ended_at = Some(t);
            }
            if ended_at.is_some_and(|e| t - e >= o.linger_s) {
                break;
            }
        }
        let obs = ep.observation();
        let (p, v, q) = (obs.position, obs.velocity, obs.attitude);
        if let Some(ap) = &ap {
            ap.set_time(t);
        }
        let cmd = match &ap {
            Some(ap) => {
                let beat_now =
                    ap.shared.lock().map(|mut s| std::mem::take(&mut s.beat_now)).unwrap_or(false);
                if step.is_multiple_of(50) || beat_now {
                    ap.send_heartbeat();
                }
                if f.state_stop_s.is_none_or(|s| t < s) {
                    ap.send_state(t, p, v, q);
                }
                let mode = ap.shared.lock().map(|s| s.main_mode).unwrap_or(0);
                // The world started with the first setpoint, so `t` counts from it.
                if let Some(after) = o.pilot_offboard_after_s {
                    if !engaged && t >= after && mode != PX4_MAIN_OFFBOARD {
                        engaged = true;
                        tracing::info!(target: "p2m::sitl", "pilot: OFFBOARD at {t:.2} s");
                        ap.set_mode(PX4_MAIN_OFFBOARD);
                        ap.send_heartbeat();
                    }
                }
                if let Some(s) = f.leave_offboard_s {
                    if !left && t >= s {
                        left = true;
                        tracing::info!(target: "p2m::sitl", "pilot: POSCTL at {t:.2} s");
                        ap.set_mode(PX4_MAIN_POSCTL);
                        ap.send_heartbeat();
                    }
                }
                if mode == PX4_MAIN_OFFBOARD {
                    offboard_ticks += 1;
                }
                ap.command(v)
            }
            None => autopilot::hold(v),
        };
        let a_now = ep.vehicle().a;
        ep.advance(cmd);
        for (pk, _) in ep.packets() {
            held.push(OutPacket {
                time_ns: pk.time_ns,
                interval_ns: pk.interval_ns,
                points: pk.points,
                reflectivity: pk.reflectivity,
            });
        }
        // 200 Hz IMU: specific force of the commanded acceleration, sensor = body axes.
        for i in 0..4u64 {
            let time_ns = step * 20_000_000 + i * 5_000_000;
            let acc = [a_now[0] as f32, a_now[1] as f32, a_now[2] as f32 + G_M_S2];
            imu_held.push((time_ns, ImuSample { gyro_rad_s: [0.0; 3], accel_m_s2: acc }));
        }
        if let Some((to, imu_to)) = mid.destination() {
            let lidar_on = f.lidar_stop_s.is_none_or(|s| t < s);
            if let (Some(imu_to), true) = (imu_to, lidar_on) {
                for (time_ns, s) in &imu_due {
                    mid.send_imu(imu_to, *time_ns, s);
                }
            }
            let n = due.len().max(1) as u32;
            for (j, pk) in due.iter().enumerate() {
                if !lidar_on {
                    break;
                }
                let at = deadline + Duration::from_secs_f64(DT_S) * j as u32 / n;
                let now = Instant::now();
                if at > now {
                    std::thread::sleep(at - now);
                }
                let corrupt = (f.corrupt > 0.0 && rng.gen_bool(f.corrupt.min(1.0)))
                    .then(|| rng.gen_range(0..2000));
                corrupted += u64::from(corrupt.is_some()) * u64::from(f.flood.max(1));
                mid.send_points(to, pk, Delivery { copies: f.flood.max(1), corrupt, stray: false });
                packets_sent += u64::from(f.flood.max(1));
                if f.wrong_source_s.is_some_and(|s| t >= s) {
                    let forged = OutPacket {
                        points: [[1.0f32, 0.0, 0.0]; POINTS_PER_PACKET],
                        reflectivity: [99; POINTS_PER_PACKET],
                        ..*pk
                    };
                    mid.send_points(
                        to,
                        &forged,
                        Delivery { copies: 1, corrupt: None, stray: true },
                    );
                    forged_sent += 1;
                }
            }
        }
        step += 1;
    }
    let flight = ep.finish();
    let autopilot = match ap {
        Some(ap) => Some(std::mem::take(&mut ap.shared.lock().map_err(|e| e.to_string())?.log)),
        None => None,
    };
    let res = SitlResult {
        outcome,
        t_end_s: if ended_at.is_some() { t_end } else { ep.time_s() },
        min_clearance_m: flight.min_clearance_m,
        offboard_s: offboard_ticks as f64 * DT_S,
        final_position_m: ep.vehicle().p,
        goal_m: goal,
        packets_sent,
        corrupted,
        forged: forged_sent,
        late_ticks: late,
        faults: f.clone(),
        autopilot,
    };
    tracing::info!(target: "p2m::sitl", "{} at {:.2} s, {:.1} s in OFFBOARD, {} packets", res.outcome, res.t_end_s, res.offboard_s, res.packets_sent);
    if let Some(p) = &o.result {
        let j = serde_json::to_string(&res).map_err(|e| e.to_string())?;
        std::fs::write(p, j).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(res)
}

/// A `p2m fly` configuration for this SITL: the emulated sensor's address and ports, the
/// other end of the autopilot's pty, the scenario's goal, a geofence around the course.
pub fn fly_config(
    o: &SitlOptions,
    fly_px4: &str,
    host_ip: Ipv4Addr,
    host_port_base: u16,
) -> String {
    let inst = o.scenario.instantiate(o.seed);
    let (s, g) = (inst.start, inst.goal);
    let lo = [s[0].min(g[0]) - 10.0, s[1].min(g[1]) - 10.0, 0.3];
    let hi = [s[0].max(g[0]) + 10.0, s[1].max(g[1]) + 10.0, 4.0];
    let d = SocketAddr::from((o.sensor_ip, o.discovery_port));
    format!(
        "# Written by p2m sitl for {name}, seed {seed}.\n\
         [lidar]\nsensor_ip = \"{ip}\"\nhost_ip = \"{host_ip}\"\ndiscovery_addr = \"{d}\"\nsensor_cmd_port = {cmd}\n\
         host_cmd_port = {c}\nhost_point_port = {p}\nhost_imu_port = {i}\nhost_push_port = {u}\n\n\
         [px4]\nconnection = \"{fly_px4}\"\n\n\
         [mount]\nrotation_wxyz = {mr:?}\noffset_m = {mo:?}\nwindow_ms = {w}\n\n\
         [flight]\ngoal_m = [{g0}, {g1}, {g2}]\ngoal_radius_m = {r}\ngeofence_min_m = [{l0}, {l1}, {l2}]\ngeofence_max_m = [{h0}, {h1}, {h2}]\n",
        name = o.scenario.name,
        seed = o.seed,
        ip = o.sensor_ip,
        cmd = o.cmd_port,
        c = host_port_base,
        p = host_port_base + 1,
        i = host_port_base + 2,
        u = host_port_base + 3,
        w = o.scenario.lidar.window_ms,
        mr = o.scenario.lidar.mount_rotation,
        mo = o.scenario.lidar.mount_offset_m,
        g0 = g[0],
        g1 = g[1],
        g2 = g[2],
        r = o.scenario.flight.goal_radius_m,
        l0 = lo[0],
        l1 = lo[1],
        l2 = lo[2],
        h0 = hi[0],
        h1 = hi[1],
        h2 = hi[2],
    )
}
