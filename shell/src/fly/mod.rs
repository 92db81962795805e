//! `p2m fly`: the flight runtime. A 50 Hz loop on the main thread runs the core tick on the
//! Mid-360's batches and PX4's state and streams acceleration setpoints; the sensor and
//! the autopilot are read on their own threads, through a bounded queue and a shared state.
//!
//! Every tick: drain the point queue (at most [`MAX_BATCHES_PER_TICK`]), run the [`step`]
//! (the same one `p2m replay` runs: poses, the core tick, the [`supervisor`], recording)
//! on the batches and a snapshot of PX4's state, send its setpoint. Deadlines
//! are absolute (`epoch + k * 20 ms`): a tick that ends after the next deadline is a miss,
//! and skipped slots are counted as misses too.

pub mod config;
pub mod poses;
pub mod realtime;
pub mod reckoning;
pub mod stats;
pub mod step;
pub mod supervisor;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::common::MavSeverity;
use p2m_core::flow::{BlockMatcher, FlowEstimator};
use p2m_core::frame::{Mount, Quat};
use p2m_core::geometry::GeometryConfig;
use p2m_core::nn::ObsLayout;
use p2m_core::pipeline::Pipeline;
use p2m_core::qflow::QFlow;
use p2m_proto::livox::client::{self, LidarBatch, Receivers};
use p2m_proto::px4::{Link, Px4Event, Px4State};

use crate::record::Record;
use config::FlyConfig;
use stats::{rss_kb, status_kb, Every, Histogram, MemorySampler, Summary};
use step::{AutopilotState, Step};
use supervisor::{Change, Reason};

/// Tick period.
pub const TICK: Duration = Duration::from_micros(p2m_core::dims::TICK_US as u64);
/// Point batches taken per tick at most (about 42 arrive); the rest wait in the queue.
pub const MAX_BATCHES_PER_TICK: usize = Step::<p2m_core::NoFlow>::MAX_BATCHES;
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
    /// Motion by association in space (`p2m_core::assoc`): the fine grids and the drone's
    /// positions, no frames; `association` the nearest matches
    /// ([`AssocConfig::DEFAULT`](p2m_core::assoc::AssocConfig::DEFAULT)),
    /// `association-rigid` each compact surface moved as one body
    /// ([`AssocConfig::RIGID`](p2m_core::assoc::AssocConfig::RIGID)).
    Association(p2m_core::assoc::AssocConfig),
    /// No flow.
    None,
}

impl FlowChoice {
    /// What the flow stage fills in (a range-flow policy needs the change of range).
    pub fn kind(&self) -> p2m_core::FlowKind {
        match self {
            FlowChoice::Int8(net) => net.kind(),
            FlowChoice::Block => p2m_core::FlowKind::Image,
            FlowChoice::Association(_) => p2m_core::FlowKind::ImageAndRange,
            FlowChoice::None => p2m_core::FlowKind::None,
        }
    }
}

/// Reads the policy model file and loads the flow stage (the policy is checked when a
/// pipeline is configured with it: [`configured_pipeline`]).
///
/// # Errors
/// The file and what is wrong with it.
pub fn load_models(cfg: &FlyConfig) -> Result<Models, String> {
    let p = &cfg.models.policy;
    let policy = std::fs::read(p).map_err(|e| format!("models.policy {}: {e}", p.display()))?;
    // Checked whatever the flow stage, so a typo is an error even where it would not matter.
    let kernels = crate::flow_kernels::choice(&cfg.models.flow_kernels)?;
    // The policy's own checks behind no flow (which any layout accepts), for the layout
    // that picks the flow stage where `models.flow` is unset.
    let layout = configured_pipeline(cfg, &policy, p2m_core::NoFlow)?.obs_layout();
    let (declared, flow_name) =
        crate::shipped::flow_stage(&policy, cfg.models.flow.as_deref(), layout, "models.flow")
            .map_err(|e| format!("models.policy {}: {e}", p.display()))?;
    let (declared, flow_name) = (declared.map(str::to_string), flow_name.to_string());
    let flow = match (flow_name.as_str(), p2m_core::assoc::AssocConfig::named(&flow_name)) {
        (_, Some(c)) => FlowChoice::Association(c),
        ("block", _) => FlowChoice::Block,
        ("none", _) => FlowChoice::None,
        (f, None) => {
            let hint = p2m_core::assoc::AssocConfig::name_hint(f);
            let bytes = std::fs::read(f).map_err(|e| format!("models.flow {f}: {e}{hint}"))?;
            let net = crate::flow_kernels::load(&bytes, kernels)
                .map_err(|e| format!("models.flow {f}: {e}"))?;
            FlowChoice::Int8(net)
        }
    };
    Ok(Models { policy, flow, flow_name, declared, layout })
}

/// The models a flight configuration names, loaded ([`load_models`]).
pub struct Models {
    /// The policy model file's bytes.
    pub policy: Vec<u8>,
    /// The flow stage.
    pub flow: FlowChoice,
    /// The flow stage's name: `models.flow`, or the one the policy declares (else its
    /// layout's default) where that is unset ([`crate::shipped::flow_stage`]).
    pub flow_name: String,
    /// The flow stage the policy file declares it was trained behind, if it does.
    pub declared: Option<String>,
    /// The policy's observation layout.
    pub layout: ObsLayout,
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
    p.configure(&geometry_config(cfg), policy).map_err(|e| {
        let flow = match e {
            p2m_core::PipelineError::NoRangeChange => {
                format!(" (models.flow {})", cfg.models.flow.as_deref().unwrap_or("unset"))
            }
            _ => String::new(),
        };
        format!("models.policy {}: {e}{flow}", cfg.models.policy.display())
    })?;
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
pub fn describe(cfg: &FlyConfig, goal: [f32; 3], flow: &str) -> String {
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
        flow,
        goal,
        cfg.flight.goal_radius_m,
        cfg.flight.geofence_min_m,
        cfg.flight.geofence_max_m,
        cfg.realtime.describe(),
    )
}

/// Flies: brings the sensor up, opens the autopilot link and runs the loop until a stop
/// condition or a signal.
///
/// # Errors
/// What failed before the loop started (models, sensor bring-up, the link).
pub fn run(cfg: &FlyConfig, opt: &FlyOptions, stop: Arc<AtomicBool>) -> Result<Summary, String> {
    let goal = goal(cfg, opt)?;
    let Models { policy, flow, flow_name, .. } = load_models(cfg)?;
    tracing::info!(target: "p2m::fly", "the flow stage is {flow_name}");
    let mut sum = match flow {
        FlowChoice::Int8(net) => {
            let k = net.kernels();
            tracing::info!(target: "p2m::fly", "the int8 flow network runs the {k} kernels");
            let mut sum = fly_with(cfg, opt, goal, &policy, &flow_name, *net, stop)?;
            sum.flow_kernels = Some(k.name().to_string());
            sum
        }
        FlowChoice::Block => {
            fly_with(cfg, opt, goal, &policy, &flow_name, BlockMatcher::new(), stop)?
        }
        FlowChoice::Association(c) => {
            fly_with(cfg, opt, goal, &policy, &flow_name, associator(c)?, stop)?
        }
        FlowChoice::None => fly_with(cfg, opt, goal, &policy, &flow_name, p2m_core::NoFlow, stop)?,
    };
    sum.flow = flow_name;
    Ok(sum)
}

/// The associator of `cfg` (the shipped configs are valid; a config out of its bounds is
/// an error, not a panic).
///
/// # Errors
/// `cfg` is out of its bounds.
pub fn associator(cfg: p2m_core::assoc::AssocConfig) -> Result<p2m_core::Associator, String> {
    p2m_core::Associator::new(cfg).ok_or_else(|| format!("the association's config {cfg:?}"))
}

fn fly_with<E: FlowEstimator>(
    cfg: &FlyConfig,
    opt: &FlyOptions,
    goal: [f32; 3],
    policy: &[u8],
    flow_name: &str,
    estimator: E,
    stop: Arc<AtomicBool>,
) -> Result<Summary, String> {
    let mut step = Step::new(cfg, policy, estimator, goal)?;
    tracing::info!(target: "p2m::fly", "{}", describe(cfg, goal, flow_name));

    let epoch = Instant::now();
    let now_us = || epoch.elapsed().as_micros() as i64;
    let link = Link::open(&cfg.px4).map_err(|e| format!("px4.connection {e}"))?;
    let state = Arc::new(Mutex::new(Px4State::default()));
    link.start_reader(state.clone(), epoch, |e| match e {
        Px4Event::Mode { main_mode, armed } => {
            tracing::info!(target: "p2m::px4", "PX4 main mode {main_mode}, armed {armed}")
        }
        Px4Event::Ack(c, r) => {
            tracing::info!(target: "p2m::px4", "PX4 acknowledged {c:?}: {r:?}")
        }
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
    let mut pending: Vec<LidarBatch> = Vec::with_capacity(MAX_BATCHES_PER_TICK);
    let mut jitter = Histogram::new();
    let mut cost = Histogram::new();
    let mut sum = Summary { realtime, ..Summary::default() };
    let mut goal_at: Option<i64> = None;
    let mut engage_tries = 0u32;
    let mut engaged_once = false;
    let mut armed_asked = false;
    let mut rate_tries = 1u32;
    let start = Instant::now();
    let mut k: u64 = 0;
    let mut memory = MemorySampler::default();
    let (mut seconds, mut obstacles) = (Every::new(50), Every::new(OBSTACLE_EVERY));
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

        // Inputs, the step, the setpoint.
        pending.clear();
        while pending.len() < MAX_BATCHES_PER_TICK {
            match rx.try_recv() {
                Ok(b) => pending.push(b),
                Err(_) => break,
            }
        }
        let s = state.lock().map(|s| s.clone()).unwrap_or_default();
        let mut record = |r| {
            if let Some(rec) = &rec {
                rec.record(r);
            }
        };
        let hook: Option<&mut dyn FnMut(Record)> = rec.is_some().then_some(&mut record);
        let tick = step.tick(t_us, &mut pending, &AutopilotState::of(&s), hook);
        link.send_setpoint((t_us / 1000) as u32, tick.accel_m_s2, tick.yaw_ned);
        sum.setpoints += 1;
        match tick.change {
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
        if cfg.px4.obstacle_distance && obstacles.due(k) && !tick.core.status.state_bad {
            link.send_obstacles(t_us as u64, step.pipeline().geometry().distance_map());
        }
        // --engage asks until PX4 first reaches OFFBOARD, never again: once the pilot has
        // switched away, getting back is the pilot's decision.
        engaged_once |= tick.offboard;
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
    sum.policy_ticks = step.policy_ticks;
    sum.unposed_batches = step.unposed_batches;
    sum.lidar =
        receivers.counters.snapshot().into_iter().map(|(k, v)| (k.to_string(), v)).collect();
    receivers.stop();
    let s = state.lock().map(|s| s.clone()).unwrap_or_default();
    sum.mavlink_used = s.used;
    sum.mavlink_ignored = s.ignored;
    sum.mavlink_tx_dropped = link.dropped.load(Ordering::Relaxed);
    sum.mavlink_send_errors = link.send_errors.load(Ordering::Relaxed);
    sum.failsafes =
        step.supervisor().summary().into_iter().map(|(n, e, t)| (n.to_string(), e, t)).collect();
    sum.jitter = jitter.spread();
    sum.tick_cost = cost.spread();
    sum.wall_s = start.elapsed().as_secs_f64();
    Ok(sum)
}
