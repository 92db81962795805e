//! `p2m fly`: the flight runtime. A 50 Hz loop on the main thread runs the core tick on the
//! Mid-360's batches and PX4's state and streams acceleration setpoints; the sensor and
//! the autopilot are read on their own threads, through a bounded queue and a shared state.
//!
//! Every tick: drain the point queue (at most [`MAX_BATCHES_PER_TICK`]), take each batch's
//! pose from the state history at its capture time, run the core tick, let the
//! [`supervisor`] brake on any failsafe, tell the core what was sent, send it. Deadlines
//! are absolute (`epoch + k * 20 ms`): a tick that ends after the next deadline is a miss,
//! and skipped slots are counted as misses too.

pub mod config;
pub mod realtime;
pub mod supervisor;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::common::MavSeverity;
use p2m_core::flow::{BlockMatcher, FlowEstimator};
use p2m_core::frame::{Mount, PointBatch, Pose, Quat};
use p2m_core::geometry::GeometryConfig;
use p2m_core::pipeline::{Pipeline, VehicleState};
use p2m_core::qflow::QFlow;
use serde::Serialize;

use crate::livox::client::{self, LidarBatch, Receivers};
use crate::px4::{self, Link, Px4Event, Px4State};
use config::FlyConfig;
use supervisor::{
    attitude_at, position_at, Change, DeadReckoning, History, Reason, Supervisor, VehicleSide,
};

/// Tick period.
pub const TICK: Duration = Duration::from_micros(p2m_core::dims::TICK_US as u64);
/// Point batches taken per tick at most (about 42 arrive); the rest wait in the queue.
pub const MAX_BATCHES_PER_TICK: usize = 256;
/// The distance map goes to PX4 every this many ticks (10 Hz).
pub const OBSTACLE_EVERY: u64 = 5;

/// What the command line adds to the configuration.
#[derive(Debug, Clone, Default)]
pub struct FlyOptions {
    /// Overrides `flight.goal_m`.
    pub goal_m: Option<[f32; 3]>,
    /// Ask PX4 for OFFBOARD after a second of setpoints.
    pub engage: bool,
    /// Ask PX4 to arm.
    pub arm: bool,
    /// Stop after this long, s.
    pub duration_s: Option<f64>,
    /// Stop this long after the goal was reached, s.
    pub exit_after_goal_s: Option<f64>,
    /// Write the summary here (JSON).
    pub summary: Option<PathBuf>,
    /// Record every tick here (MCAP).
    pub record: Option<PathBuf>,
}

/// The flow stage chosen by `models.flow`.
pub enum FlowChoice {
    /// The int8 flow network.
    Int8(Box<QFlow>),
    /// The core's block matcher.
    Block,
    /// No flow.
    None,
}

/// Reads the policy model file and loads the flow stage (the policy is checked when a
/// pipeline is configured with it: [`configured_pipeline`]).
///
/// # Errors
/// The file and what is wrong with it.
pub fn load_models(cfg: &FlyConfig) -> Result<(Vec<u8>, FlowChoice), String> {
    let p = &cfg.models.policy;
    let policy = std::fs::read(p).map_err(|e| format!("models.policy {}: {e}", p.display()))?;
    // Checked whatever the flow stage, so a typo is an error even where it would not matter.
    let kernels = crate::flow_kernels::choice(&cfg.models.flow_kernels)?;
    let flow = match cfg.models.flow.as_str() {
        "block" => FlowChoice::Block,
        "none" => FlowChoice::None,
        f => {
            let bytes = std::fs::read(f).map_err(|e| format!("models.flow {f}: {e}"))?;
            let net = crate::flow_kernels::load(&bytes, kernels)
                .map_err(|e| format!("models.flow {f}: {e}"))?;
            FlowChoice::Int8(net)
        }
    };
    Ok((policy, flow))
}

/// A pipeline around `estimator` configured with this configuration's mount and window and
/// the policy model file; a bad policy is an error naming `models.policy` and the file.
///
/// # Errors
/// What the pipeline refused.
pub fn configured_pipeline<E: FlowEstimator>(
    cfg: &FlyConfig,
    policy: &[u8],
    estimator: E,
) -> Result<Box<Pipeline<E>>, String> {
    let mut p = Box::new(Pipeline::blank(estimator));
    p.configure(&geometry_config(cfg), policy)
        .map_err(|e| format!("models.policy {}: {e}", cfg.models.policy.display()))?;
    Ok(p)
}

/// The core geometry configuration of a flight configuration.
pub fn geometry_config(cfg: &FlyConfig) -> GeometryConfig {
    GeometryConfig {
        window_ms: cfg.mount.window_ms,
        mount: Mount {
            rotation: Quat::from_wxyz(cfg.mount.rotation_wxyz),
            offset_m: cfg.mount.offset_m,
        },
    }
}

/// The goal: the command line's, else the configuration's.
///
/// # Errors
/// Neither gives one.
pub fn goal(cfg: &FlyConfig, opt: &FlyOptions) -> Result<[f32; 3], String> {
    opt.goal_m
        .or(cfg.flight.goal_m)
        .ok_or_else(|| "no goal: set key `flight.goal_m` or pass --goal X,Y,Z".to_string())
}

/// What it would connect to (for `--dry-run` and the first log line).
pub fn describe(cfg: &FlyConfig, goal: [f32; 3]) -> String {
    let l = &cfg.lidar;
    format!(
        "Mid-360 at {}:{} (discovery {}), streams to {}:{{points {}, IMU {}, push {}}}; PX4 at {} (we are {}/{}, it is {}/{}, state from {:?}); policy {}, flow {}; goal ENU {:?} m within {} m; geofence {:?}..{:?} m; loop under {}",
        l.sensor_ip,
        l.sensor_cmd_port,
        if l.discovery { format!("via {}", l.discovery_addr) } else { "off".into() },
        l.host_ip,
        l.host_point_port,
        l.host_imu_port,
        l.host_push_port,
        cfg.px4.connection,
        cfg.px4.system_id,
        cfg.px4.component_id,
        cfg.px4.target_system,
        cfg.px4.target_component,
        cfg.px4.state,
        cfg.models.policy.display(),
        cfg.models.flow,
        goal,
        cfg.flight.goal_radius_m,
        cfg.flight.geofence_min_m,
        cfg.flight.geofence_max_m,
        cfg.realtime.describe(),
    )
}

/// Percentiles of a sample, us.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Spread {
    /// Median.
    pub p50_us: u64,
    /// 99th percentile.
    pub p99_us: u64,
    /// Largest.
    pub max_us: u64,
}

/// A fixed-size histogram of durations (10 us buckets up to 200 ms, the rest in the last):
/// percentiles without memory that grows with the flight.
pub struct Histogram {
    counts: Vec<u32>,
    max_us: u64,
}

impl Histogram {
    /// Bucket width, us.
    pub const BUCKET_US: u64 = 10;
    /// Buckets.
    pub const BUCKETS: usize = 20_000;

    /// Empty.
    pub fn new() -> Self {
        Histogram { counts: vec![0; Self::BUCKETS], max_us: 0 }
    }

    /// Adds a sample.
    pub fn add(&mut self, us: u64) {
        let b = ((us / Self::BUCKET_US) as usize).min(Self::BUCKETS - 1);
        self.counts[b] = self.counts[b].saturating_add(1);
        self.max_us = self.max_us.max(us);
    }

    /// Median, 99th percentile (bucket upper edges) and the largest sample.
    pub fn spread(&self) -> Spread {
        let n: u64 = self.counts.iter().map(|&c| u64::from(c)).sum();
        if n == 0 {
            return Spread::default();
        }
        let at = |q: f64| {
            let want = ((n as f64) * q).ceil().max(1.0) as u64;
            let mut acc = 0u64;
            for (i, &c) in self.counts.iter().enumerate() {
                acc += u64::from(c);
                if acc >= want {
                    return ((i as u64 + 1) * Self::BUCKET_US).min(self.max_us);
                }
            }
            self.max_us
        };
        Spread { p50_us: at(0.5), p99_us: at(0.99), max_us: self.max_us }
    }
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

/// What a flight did, written at exit.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Summary {
    /// Ticks run.
    pub ticks: u64,
    /// Deadlines missed (overruns and skipped slots).
    pub deadline_misses: u64,
    /// Wake-up lateness.
    pub jitter: Spread,
    /// Work per tick.
    pub tick_cost: Spread,
    /// Ticks whose command was the policy's.
    pub policy_ticks: u64,
    /// Setpoints sent.
    pub setpoints: u64,
    /// Brake episodes and ticks by reason.
    pub failsafes: Vec<(String, u64, u64)>,
    /// LiDAR receiver counters.
    pub lidar: Vec<(String, u64)>,
    /// Point batches the loop took but could not pose (no state yet).
    pub unposed_batches: u64,
    /// MAVLink messages used and ignored.
    pub mavlink_used: u64,
    /// MAVLink messages ignored.
    pub mavlink_ignored: u64,
    /// MAVLink messages dropped because the link's output queue was full.
    pub mavlink_tx_dropped: u64,
    /// MAVLink writes that failed.
    pub mavlink_send_errors: u64,
    /// Ticks the MCAP recording dropped (the disk fell behind).
    pub record_dropped: u64,
    /// Whether the goal was reached.
    pub goal_reached: bool,
    /// Last known position, ENU.
    pub final_position_m: Option<[f32; 3]>,
    /// Resident memory after 1 s, after 10 s and at the last tick, kB.
    pub rss_kb: (u64, u64, u64),
    /// Resident memory every 10 s (the first 4096 samples), kB.
    pub rss_trace_kb: Vec<u64>,
    /// What the loop's thread ran under (`[realtime]`), read back from the operating system.
    pub realtime: realtime::RealtimeReport,
    /// The int8 flow network's kernel family (`None`: another flow stage).
    pub flow_kernels: Option<String>,
    /// Wall time, s.
    pub wall_s: f64,
}

/// Pose histories for deskewing (about a second at 50 Hz).
pub type PositionHistory = History<64, [f32; 3]>;
/// Attitude history.
pub type AttitudeHistory = History<64, [f32; 4]>;

/// The autopilot's state as the core's, its samples added to the deskew histories; with no
/// state yet, one the core finds stale and invalid (so it brakes, with zero, velocity being
/// unknown).
pub fn vehicle_state(
    s: &Px4State,
    pos: &mut PositionHistory,
    att: &mut AttitudeHistory,
) -> VehicleState {
    if let Some((t, p, _)) = s.position {
        pos.push(t, p);
    }
    if let Some((t, q)) = s.attitude {
        att.push(t, q);
    }
    match (s.position, s.attitude) {
        (Some((tp, p, v)), Some((ta, q))) => VehicleState {
            time_us: tp.min(ta),
            position_m: p,
            velocity_m_s: v,
            attitude: Quat::from_wxyz(q),
        },
        _ => VehicleState {
            time_us: i64::MIN / 2,
            position_m: [0.0; 3],
            velocity_m_s: [f32::NAN; 3],
            attitude: Quat::IDENTITY,
        },
    }
}

/// Gives each pending batch the pose at its capture time; batches that cannot be posed (no
/// state yet) are removed. Returns how many were removed.
pub fn pose_batches(
    pending: &mut Vec<LidarBatch>,
    poses: &mut Vec<Pose>,
    pos: &PositionHistory,
    att: &AttitudeHistory,
) -> u64 {
    poses.clear();
    let before = pending.len();
    pending.retain(|b| match (position_at(pos, b.time_us), attitude_at(att, b.time_us)) {
        (Some(p), Some(q)) => {
            poses.push(Pose { position_m: p, attitude: Quat::from_wxyz(q) });
            true
        }
        _ => false,
    });
    (before - pending.len()) as u64
}

/// The core's view of posed batches.
pub fn core_batches<'a>(pending: &'a [LidarBatch], poses: &[Pose]) -> Vec<PointBatch<'a>> {
    pending
        .iter()
        .zip(poses)
        .map(|(b, pose)| PointBatch { time_us: b.time_us, pose: *pose, points: &b.points[..b.len] })
        .collect()
}

/// Something the loop does every `period` ticks: due at the first tick index at or past each
/// multiple of `period`. A late tick skips indices (the loop keeps to the 50 Hz clock), so
/// `k % period == 0` could miss one: it once left the 10 s memory sample at 0 under a packet
/// flood, and would delay a heartbeat by a second.
#[derive(Debug)]
struct Every {
    period: u64,
    next: u64,
}

impl Every {
    const fn new(period: u64) -> Self {
        Self { period, next: 0 }
    }

    /// Whether it is due at tick index `k` (indices only grow); once per period.
    fn due(&mut self, k: u64) -> bool {
        if k < self.next {
            return false;
        }
        self.next = (k / self.period + 1) * self.period;
        true
    }
}

/// When the loop samples its resident memory: after 1 s, then every 10 s from the first tick
/// (the trace; its second sample is the 10 s one), each at the first tick index at or past
/// its mark (see [`Every`]).
#[derive(Debug)]
struct MemorySampler {
    /// The 1 s sample is taken.
    first: bool,
    trace: Every,
}

impl Default for MemorySampler {
    fn default() -> Self {
        Self { first: false, trace: Every::new(Self::EVERY) }
    }
}

impl MemorySampler {
    /// Ticks between trace samples (10 s).
    const EVERY: u64 = 500;
    /// Trace samples kept.
    const KEEP: usize = 4096;

    /// At tick index `k`, records `read()` where a mark has been reached.
    fn tick(&mut self, k: u64, sum: &mut Summary, read: impl Fn() -> u64) {
        if !self.first && k >= 50 {
            self.first = true;
            sum.rss_kb.0 = read();
        }
        if self.trace.due(k) {
            let kb = read();
            if sum.rss_trace_kb.len() == 1 {
                sum.rss_kb.1 = kb;
            }
            if sum.rss_trace_kb.len() < Self::KEEP {
                sum.rss_trace_kb.push(kb);
            }
        }
    }
}

/// Resident memory, kB (Linux; 0 elsewhere).
pub fn rss_kb() -> u64 {
    status_kb("VmRSS:")
}

/// A field of `/proc/self/status` in kB, such as `VmRSS:` (Linux; 0 elsewhere).
pub fn status_kb(field: &str) -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(field))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        })
        .unwrap_or(0)
}

/// Flies: brings the sensor up, opens the autopilot link and runs the loop until a stop
/// condition or a signal.
///
/// # Errors
/// What failed before the loop started (models, sensor bring-up, the link).
pub fn run(cfg: &FlyConfig, opt: &FlyOptions, stop: Arc<AtomicBool>) -> Result<Summary, String> {
    let goal = goal(cfg, opt)?;
    let (policy, flow) = load_models(cfg)?;
    match flow {
        FlowChoice::Int8(net) => {
            let k = net.kernels();
            tracing::info!(target: "p2m::fly", "the int8 flow network runs the {k} kernels");
            let mut sum = fly_with(cfg, opt, goal, &policy, *net, stop)?;
            sum.flow_kernels = Some(k.name().to_string());
            Ok(sum)
        }
        FlowChoice::Block => fly_with(cfg, opt, goal, &policy, BlockMatcher::new(), stop),
        FlowChoice::None => fly_with(cfg, opt, goal, &policy, p2m_core::NoFlow, stop),
    }
}

fn fly_with<E: FlowEstimator>(
    cfg: &FlyConfig,
    opt: &FlyOptions,
    goal: [f32; 3],
    policy: &[u8],
    estimator: E,
    stop: Arc<AtomicBool>,
) -> Result<Summary, String> {
    let mut pipeline = configured_pipeline(cfg, policy, estimator)?;
    tracing::info!(target: "p2m::fly", "{}", describe(cfg, goal));

    let epoch = Instant::now();
    let now_us = || epoch.elapsed().as_micros() as i64;
    let link = Link::open(&cfg.px4).map_err(|e| format!("px4.connection {e}"))?;
    let state = Arc::new(Mutex::new(Px4State::default()));
    link.start_reader(state.clone(), epoch, |e| match e {
        Px4Event::Mode { main_mode, armed } => {
            tracing::info!(target: "p2m::px4", "PX4 main mode {main_mode}, armed {armed}")
        }
        Px4Event::Ack(c, r) => tracing::info!(target: "p2m::px4", "PX4 acknowledged {c:?}: {r:?}"),
        Px4Event::Text(t) => tracing::info!(target: "p2m::px4", "PX4 says: {t}"),
    })
    .map_err(|e| format!("px4 reader: {e}"))?;
    link.send_heartbeat();
    link.request_state_rates();

    let info = client::bring_up(&cfg.lidar).map_err(|e| format!("lidar: {e}"))?;
    if info.needs_reboot {
        tracing::warn!(target: "p2m::livox", "the sensor says a setting takes effect after a reboot");
    }
    let (tx, rx) = mpsc::sync_channel::<LidarBatch>(cfg.lidar.queue_packets);
    let receivers = Receivers::start(&cfg.lidar, epoch, tx).map_err(|e| format!("lidar: {e}"))?;

    let lim = cfg.flight.limits();
    let hb_timeout_us = i64::from(cfg.flight.heartbeat_timeout_ms) * 1000;
    let rec = match &opt.record {
        Some(p) => Some(crate::record::Recorder::create(p)?),
        None => None,
    };
    // Last, so that the reader, receiver and recorder threads keep the default scheduler.
    let realtime = match realtime::apply(&cfg.realtime) {
        Ok(r) => r,
        Err(e) => {
            // `required`: stop cleanly, the recording closed, before the first setpoint.
            if let Some(r) = rec {
                let _ = r.finish();
            }
            receivers.stop();
            return Err(e);
        }
    };
    let mut sup = Supervisor::default();
    let mut pos_hist = PositionHistory::default();
    let mut att_hist = AttitudeHistory::default();
    let mut pending: Vec<LidarBatch> = Vec::with_capacity(MAX_BATCHES_PER_TICK);
    let mut poses: Vec<Pose> = Vec::with_capacity(MAX_BATCHES_PER_TICK);
    let mut jitter = Histogram::new();
    let mut cost = Histogram::new();
    let mut sum = Summary { realtime, ..Summary::default() };
    let mut last_lidar_us: Option<i64> = None;
    let mut yaw_ned = cfg.flight.yaw_deg.map(f32::to_radians);
    let mut goal_at: Option<i64> = None;
    let mut engage_tries = 0u32;
    let mut engaged_once = false;
    let mut armed_asked = false;
    let mut rate_tries = 1u32;
    let start = Instant::now();
    let mut k: u64 = 0;
    let mut memory = MemorySampler::default();
    let (mut seconds, mut obstacles) = (Every::new(50), Every::new(OBSTACLE_EVERY));
    let mut reckon = DeadReckoning::new(cfg.flight.response());
    let mut last_sent = [0.0f32; 3];
    tracing::info!(target: "p2m::fly", "streaming setpoints at 50 Hz; {}", if opt.engage { "will ask for OFFBOARD" } else { "the pilot switches to OFFBOARD" });
    while !stop.load(Ordering::Relaxed) {
        let deadline = start + TICK * k as u32;
        let now = Instant::now();
        if now < deadline {
            std::thread::sleep(deadline - now);
        }
        let woke = Instant::now();
        jitter.add(woke.saturating_duration_since(deadline).as_micros() as u64);
        let t_us = now_us();

        // Inputs.
        pending.clear();
        while pending.len() < MAX_BATCHES_PER_TICK {
            match rx.try_recv() {
                Ok(b) => pending.push(b),
                Err(_) => break,
            }
        }
        if !pending.is_empty() {
            last_lidar_us = Some(t_us);
        }
        let s = state.lock().map(|s| s.clone()).unwrap_or_default();
        if yaw_ned.is_none() {
            yaw_ned = s.yaw_ned;
        }
        let vs = vehicle_state(&s, &mut pos_hist, &mut att_hist);
        sum.unposed_batches += pose_batches(&mut pending, &mut poses, &pos_hist, &att_hist);
        let batches = core_batches(&pending, &poses);

        // The tick and the supervisor. While the state is stale, the brake uses the last
        // fresh velocity advanced through the vehicle's response to what was commanded
        // since (dead reckoning), so braking on an old velocity does not turn into flying
        // backwards.
        let cmd = pipeline.tick(t_us, &batches, &vs, goal);
        let state_age_us = t_us.saturating_sub(vs.time_us);
        let fresh = (state_age_us <= lim.state_stale_us
            && vs.velocity_m_s.iter().all(|v| v.is_finite()))
        .then_some(vs.velocity_m_s);
        let v_pred = reckon.tick(last_sent, TICK.as_secs_f32(), fresh);
        let side = VehicleSide {
            offboard: s.main_mode == px4::PX4_MAIN_OFFBOARD,
            heartbeat_fresh: s.heartbeat_us.is_some_and(|h| t_us - h <= hb_timeout_us),
            position_m: vs.position_m,
            velocity_m_s: v_pred,
            state_age_us,
            lidar_age_us: last_lidar_us.map_or(i64::MAX, |l| t_us - l),
        };
        let (accel, reason, change) = sup.decide(&cmd, &side, goal, &lim);
        pipeline.commanded(accel);
        last_sent = accel;
        if let Some(r) = &rec {
            let name = reason.map(Reason::name);
            r.record(crate::record::tick_record(
                t_us,
                &pipeline,
                &vs,
                state_age_us,
                goal,
                &batches,
                &cmd,
                accel,
                name,
            ));
        }
        let yaw = yaw_ned.unwrap_or(0.0);
        link.send_setpoint((t_us / 1000) as u32, accel, yaw);
        sum.setpoints += 1;
        if reason.is_none() {
            sum.policy_ticks += 1;
        }
        match change {
            Some(Change::Braking(r)) => {
                if r.tells_pilot() {
                    tracing::warn!(target: "p2m::fly", "failsafe: {}; braking to hover", r.name());
                    let sev = if r == Reason::GoalReached {
                        MavSeverity::MAV_SEVERITY_NOTICE
                    } else {
                        MavSeverity::MAV_SEVERITY_WARNING
                    };
                    link.send_text(sev, &format!("p2m: {}, braking", r.name()));
                } else {
                    tracing::info!(target: "p2m::fly", "holding: {}", r.name());
                }
                if r == Reason::GoalReached && goal_at.is_none() {
                    goal_at = Some(t_us);
                    sum.goal_reached = true;
                }
            }
            Some(Change::Resumed) => {
                tracing::info!(target: "p2m::fly", "policy flying");
                link.send_text(MavSeverity::MAV_SEVERITY_INFO, "p2m: policy flying");
            }
            None => {}
        }

        // Housekeeping.
        let second = seconds.due(k);
        if second {
            link.send_heartbeat();
        }
        if cfg.px4.obstacle_distance && obstacles.due(k) && !cmd.status.state_bad {
            link.send_obstacles(t_us as u64, pipeline.geometry().distance_map());
        }
        // --engage asks until PX4 first reaches OFFBOARD, never again: once the pilot has
        // switched away, getting back is the pilot's decision.
        engaged_once |= side.offboard;
        if opt.engage && !engaged_once && k >= 50 && second && engage_tries < 10 {
            engage_tries += 1;
            tracing::info!(target: "p2m::fly", "asking PX4 for OFFBOARD (attempt {engage_tries})");
            link.request_offboard();
        }
        // The state rates are asked for again each second until PX4 accepts one (a link
        // that came up after p2m, bytes lost while the port opened), at most ten times.
        if cfg.px4.state_hz > 0.0
            && s.intervals_accepted == 0
            && k >= 50
            && second
            && rate_tries < 10
        {
            rate_tries += 1;
            tracing::info!(target: "p2m::fly", "no acknowledgement of the state rates yet, asking again (attempt {rate_tries})");
            link.request_state_rates();
        }
        if opt.arm && !armed_asked && k >= 50 && !s.armed {
            armed_asked = true;
            tracing::info!(target: "p2m::fly", "asking PX4 to arm");
            link.request_arm();
        }
        memory.tick(k, &mut sum, rss_kb);
        sum.final_position_m = s.position.map(|p| p.1);

        let done = Instant::now();
        cost.add(done.saturating_duration_since(woke).as_micros() as u64);
        k += 1;
        let next = start + TICK * k as u32;
        if done > next {
            let late = done.duration_since(next).as_micros() as u64 / TICK.as_micros() as u64 + 1;
            sum.deadline_misses += late;
            k += late - 1;
        }
        sum.ticks += 1;
        let elapsed = start.elapsed().as_secs_f64();
        let done = opt.duration_s.is_some_and(|d| elapsed >= d)
            || goal_at
                .zip(opt.exit_after_goal_s)
                .is_some_and(|(g, after)| (t_us - g) as f64 * 1e-6 >= after)
            || stop.load(Ordering::Relaxed);
        if done {
            // Measured in the loop: once it stops draining, the receiver fills its queue.
            sum.rss_kb.2 = rss_kb();
            sum.realtime.memory_locked_kb = status_kb("VmLck:");
            break;
        }
    }
    if let Some(r) = rec {
        sum.record_dropped = r.dropped.load(Ordering::Relaxed);
        match r.finish() {
            Ok(n) => tracing::info!(target: "p2m::fly", "recorded {n} ticks"),
            Err(e) => tracing::error!(target: "p2m::fly", "recording: {e}"),
        }
    }
    sum.lidar =
        receivers.counters.snapshot().into_iter().map(|(k, v)| (k.to_string(), v)).collect();
    receivers.stop();
    let s = state.lock().map(|s| s.clone()).unwrap_or_default();
    sum.mavlink_used = s.used;
    sum.mavlink_ignored = s.ignored;
    sum.mavlink_tx_dropped = link.dropped.load(Ordering::Relaxed);
    sum.mavlink_send_errors = link.send_errors.load(Ordering::Relaxed);
    sum.failsafes = sup.summary().into_iter().map(|(n, e, t)| (n.to_string(), e, t)).collect();
    sum.jitter = jitter.spread();
    sum.tick_cost = cost.spread();
    sum.wall_s = start.elapsed().as_secs_f64();
    Ok(sum)
}

#[cfg(test)]
mod tests {
    use super::{Every, MemorySampler, Summary};

    #[test]
    fn a_periodic_action_is_due_once_a_period_also_past_skipped_indices() {
        let mut e = Every::new(5);
        let due: Vec<u64> = (0..12).filter(|&k| e.due(k)).collect();
        assert_eq!(due, [0, 5, 10]);
        let mut e = Every::new(5);
        let due: Vec<u64> = [0, 1, 4, 6, 7, 9, 16, 17].into_iter().filter(|&k| e.due(k)).collect();
        assert_eq!(due, [0, 6, 16]);
    }

    /// Runs the sampler over tick indices `ks`, reading the index itself as the "memory".
    fn sample(ks: impl IntoIterator<Item = u64>) -> Summary {
        let (mut m, mut sum) = (MemorySampler::default(), Summary::default());
        for k in ks {
            m.tick(k, &mut sum, || k + 1);
        }
        sum
    }

    #[test]
    fn memory_marks_are_sampled_when_a_late_tick_skips_them() {
        // On time: every index, the marks where they fall.
        let s = sample(0..1600);
        assert_eq!(s.rss_kb, (51, 501, 0));
        assert_eq!(s.rss_trace_kb, [1, 501, 1001, 1501]);
        // Late ticks skip 50, 500, 1000 and 1500: each mark is taken at the first index past
        // it, once.
        let ks = (0..49).chain([52]).chain(53..499).chain([503, 504]).chain([1400, 1700]);
        let s = sample(ks);
        assert_eq!(s.rss_kb, (53, 504, 0));
        assert_eq!(s.rss_trace_kb, [1, 504, 1401, 1701]);
    }
}
