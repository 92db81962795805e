//! One tick of the flight runtime, the same for every runner: `p2m fly` drives it on its
//! 50 Hz clock (and so does the SITL, which flies the unchanged `p2m fly`), `p2m replay` on
//! a capture's clock or on a flight's own recording. The runners keep only their clocks and
//! their I/O; everything between the inputs and the setpoint is here, so a replay is what
//! the flight did.
//!
//! A tick:
//! 1. the autopilot's state into the pose histories ([`poses`](super::poses));
//! 2. each point batch posed at its capture time (batches before the first state dropped
//!    and counted);
//! 3. the core tick;
//! 4. the velocity the brake uses: the state's while it is fresh, else the last fresh one
//!    advanced through the vehicle's response to what was sent since
//!    ([`reckoning`](super::reckoning)), so braking on an old velocity does not turn into
//!    flying backwards;
//! 5. the [`Supervisor`]'s decision, and the core told what is sent;
//! 6. when recording, the tick's record: its inputs as they came (every batch, the state),
//!    then every stage's output and the command.

use p2m_core::flow::FlowEstimator;
use p2m_core::frame::Pose;
use p2m_core::pipeline::{Command, Pipeline};
use p2m_proto::livox::client::LidarBatch;
use p2m_proto::px4::{Px4State, PX4_MAIN_OFFBOARD};
use serde::{Deserialize, Serialize};

use super::config::FlyConfig;
use super::poses::{core_batches, pose_batches, vehicle_state, AttitudeHistory, PositionHistory};
use super::reckoning::DeadReckoning;
use super::supervisor::{Change, Limits, Reason, Supervisor, VehicleSide};
use crate::record::{input_record, tick_record, Record};

/// What a tick reads of the autopilot's state (a snapshot of [`Px4State`]), as recorded.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct AutopilotState {
    /// The last heartbeat, runtime clock, us.
    pub heartbeat_us: Option<i64>,
    /// PX4's main mode from it.
    pub main_mode: u8,
    /// Position (m) and velocity (m/s), ENU, and their time.
    pub position: Option<(i64, [f32; 3], [f32; 3])>,
    /// Body FLU to ENU attitude (w, x, y, z) and its time.
    pub attitude: Option<(i64, [f32; 4])>,
    /// PX4's heading, NED, rad.
    pub yaw_ned: Option<f32>,
}

impl AutopilotState {
    /// The part of the link's state a tick reads.
    pub fn of(s: &Px4State) -> Self {
        AutopilotState {
            heartbeat_us: s.heartbeat_us,
            main_mode: s.main_mode,
            position: s.position,
            attitude: s.attitude,
            yaw_ned: s.yaw_ned,
        }
    }
}

/// What a tick decided.
#[derive(Debug, Clone, Copy)]
pub struct Tick {
    /// The acceleration setpoint to send, m/s^2 ENU.
    pub accel_m_s2: [f32; 3],
    /// The heading to hold, NED, rad (`flight.yaw_deg`, else PX4's first reported heading).
    pub yaw_ned: f32,
    /// Why the setpoint is the brake, if it is.
    pub reason: Option<Reason>,
    /// A change of reason to log and tell the pilot.
    pub change: Option<Change>,
    /// The core's own command and status.
    pub core: Command,
    /// PX4 is in OFFBOARD.
    pub offboard: bool,
    /// Point batches the core used.
    pub batches: usize,
}

/// The tick step: the pipeline, the supervisor, the pose histories and the dead reckoning.
pub struct Step<E: FlowEstimator> {
    pipeline: Box<Pipeline<E>>,
    supervisor: Supervisor,
    positions: PositionHistory,
    attitudes: AttitudeHistory,
    poses: Vec<Pose>,
    reckoning: DeadReckoning,
    last_sent: [f32; 3],
    last_lidar_us: Option<i64>,
    yaw_ned: Option<f32>,
    goal_m: [f32; 3],
    limits: Limits,
    heartbeat_timeout_us: i64,
    ticks: u64,
    /// Point batches that could not be posed (no state yet), dropped.
    pub unposed_batches: u64,
    /// Ticks whose setpoint was the policy's.
    pub policy_ticks: u64,
}

impl<E: FlowEstimator> Step<E> {
    /// Point batches a tick takes at most (about 42 arrive at 50 Hz); the runner leaves the
    /// rest queued.
    pub const MAX_BATCHES: usize = 256;

    /// A step around `estimator` for this configuration (mount, window, limits, response,
    /// heading) and policy model file, flying to `goal_m`.
    ///
    /// # Errors
    /// The policy, naming `models.policy` and the file.
    pub fn new(
        cfg: &FlyConfig,
        policy: &[u8],
        estimator: E,
        goal_m: [f32; 3],
    ) -> Result<Self, String> {
        Ok(Step {
            pipeline: super::configured_pipeline(cfg, policy, estimator)?,
            supervisor: Supervisor::default(),
            positions: PositionHistory::default(),
            attitudes: AttitudeHistory::default(),
            poses: Vec::with_capacity(Self::MAX_BATCHES),
            reckoning: DeadReckoning::new(cfg.flight.response()),
            last_sent: [0.0; 3],
            last_lidar_us: None,
            yaw_ned: cfg.flight.yaw_deg.map(f32::to_radians),
            goal_m,
            limits: cfg.flight.limits(),
            heartbeat_timeout_us: i64::from(cfg.flight.heartbeat_timeout_ms) * 1000,
            ticks: 0,
            unposed_batches: 0,
            policy_ticks: 0,
        })
    }

    /// The core pipeline (its stage outputs as of the last tick).
    pub fn pipeline(&self) -> &Pipeline<E> {
        &self.pipeline
    }

    /// The supervisor (its counters).
    pub fn supervisor(&self) -> &Supervisor {
        &self.supervisor
    }

    /// Ticks run.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// The goal, ENU m.
    pub fn goal_m(&self) -> [f32; 3] {
        self.goal_m
    }

    /// One tick at `t_us` (runtime clock) on the batches taken since the last one (those
    /// that cannot be posed are removed from `pending`) and the autopilot's state; `record`
    /// receives the tick's [`Record`].
    pub fn tick(
        &mut self,
        t_us: i64,
        pending: &mut Vec<LidarBatch>,
        state: &AutopilotState,
        record: Option<&mut dyn FnMut(Record)>,
    ) -> Tick {
        let input =
            record.is_some().then(|| input_record(self.ticks, t_us, self.goal_m, pending, state));
        if !pending.is_empty() {
            self.last_lidar_us = Some(t_us);
        }
        if self.yaw_ned.is_none() {
            self.yaw_ned = state.yaw_ned;
        }
        let vs = vehicle_state(state, &mut self.positions, &mut self.attitudes);
        self.unposed_batches +=
            pose_batches(pending, &mut self.poses, &self.positions, &self.attitudes);
        let batches = core_batches(pending, &self.poses);

        let core = self.pipeline.tick(t_us, &batches, &vs, self.goal_m);
        let state_age_us = t_us.saturating_sub(vs.time_us);
        let fresh = (state_age_us <= self.limits.state_stale_us
            && vs.velocity_m_s.iter().all(|v| v.is_finite()))
        .then_some(vs.velocity_m_s);
        let dt_s = p2m_core::dims::TICK_US as f32 * 1e-6;
        let v_brake = self.reckoning.tick(self.last_sent, dt_s, fresh);
        let side = VehicleSide {
            offboard: state.main_mode == PX4_MAIN_OFFBOARD,
            heartbeat_fresh: state
                .heartbeat_us
                .is_some_and(|h| t_us - h <= self.heartbeat_timeout_us),
            position_m: vs.position_m,
            velocity_m_s: v_brake,
            state_age_us,
            lidar_age_us: self.last_lidar_us.map_or(i64::MAX, |l| t_us - l),
        };
        let (accel, reason, change) =
            self.supervisor.decide(&core, &side, self.goal_m, &self.limits);
        self.pipeline.commanded(accel);
        self.last_sent = accel;
        self.policy_ticks += u64::from(reason.is_none());
        let tick = Tick {
            accel_m_s2: accel,
            yaw_ned: self.yaw_ned.unwrap_or(0.0),
            reason,
            change,
            core,
            offboard: side.offboard,
            batches: batches.len(),
        };
        if let (Some(record), Some(input)) = (record, input) {
            let t = tick_record(
                self.ticks,
                t_us,
                &self.pipeline,
                &vs,
                state_age_us,
                self.goal_m,
                &batches,
                &tick,
            );
            record(Record { input, tick: t });
        }
        self.ticks += 1;
        tick
    }
}
