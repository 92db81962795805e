//! The whole point-to-motion tick: one [`Pipeline`] owns every buffer (geometry, queues,
//! flow stage, policy, last action).
//!
//! Build it once ([`Pipeline::blank`], a `const fn`, then [`Pipeline::configure`], which
//! validates the configuration and the model file); every [`Pipeline::tick`] after that is
//! infallible and allocation-free. Time is an input: the core reads no clock.
//!
//! # Safety of the command
//!
//! The command is the policy's mean only when every input is fresh and valid and the
//! output is finite with a magnitude at most [`ACTION_LIMIT_M_S2`]. Otherwise the status
//! says why and the command is the defined safe value: decelerate to hover,
//! `a = -BRAKE_GAIN * v` clamped to [`BRAKE_LIMIT_M_S2`] (zero when the velocity is unknown).

use crate::dims::{MAP_H, MAP_W};
use crate::flow::{FlowEstimator, FlowStage, PointFlow};
use crate::frame::{PointBatch, Quat};
use crate::geometry::{ConfigError, Geometry, GeometryConfig, TickReport};
use crate::model::{ModelError, ModelView};
use crate::nn::{Lidar, ObsLayout, Policy, ACTION_LEN, OBS_C_MAX, STATE_LEN};

/// Velocity normaliser of the state vector, m/s (`vel_max`).
pub const V_REF_M_S: f32 = 5.0;
/// Action normaliser of the state vector, m/s^2 (`acc_max`).
pub const A_REF_M_S2: f32 = 10.0;
/// Largest policy command passed on (the reference terminates above 1.5 a_ref).
pub const ACTION_LIMIT_M_S2: f32 = 15.0;
/// Gain of the safe brake, 1/s.
pub const BRAKE_GAIN_PER_S: f32 = 2.0;
/// Largest safe-brake command.
pub const BRAKE_LIMIT_M_S2: f32 = 5.0;
/// Inputs older than this are stale, microseconds.
pub const STALE_US: i64 = 100_000;

/// The vehicle state for a tick (world frame, z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleState {
    /// When the estimate is valid, microseconds, on the tick clock.
    pub time_us: i64,
    /// Position, m.
    pub position_m: [f32; 3],
    /// Velocity, m/s.
    pub velocity_m_s: [f32; 3],
    /// Body-to-world attitude.
    pub attitude: Quat,
}

/// Why [`Pipeline::configure`] refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum PipelineError {
    /// The geometry configuration.
    Geometry(ConfigError),
    /// The policy model file.
    Model(ModelError),
    /// The policy reads the range-flow observation but the flow estimator gives no change
    /// of range ([`FlowKind::Image`](crate::flow::FlowKind::Image)): it would read zero, as if
    /// nothing moved along the line of sight. Use a range-flow estimator, or none for the ablation
    /// without flow.
    NoRangeChange,
}

impl core::fmt::Display for PipelineError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            PipelineError::Geometry(e) => write!(f, "geometry: {e}"),
            PipelineError::Model(e) => write!(f, "policy model: {e}"),
            PipelineError::NoRangeChange => write!(
                f,
                "the policy reads the {} observation, but the flow estimator gives no change \
                 of range (use a range-flow network, or no flow for the ablation)",
                ObsLayout::RangeFlow
            ),
        }
    }
}

impl core::error::Error for PipelineError {}

/// What a tick did and why its command is what it is.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TickStatus {
    /// The command is the policy's (else it is the safe brake).
    pub policy_command: bool,
    /// [`Pipeline::configure`] has not succeeded yet.
    pub not_configured: bool,
    /// The state estimate is older than [`STALE_US`] or from the future.
    pub state_stale: bool,
    /// The state has a non-finite value.
    pub state_bad: bool,
    /// The goal is not finite.
    pub goal_bad: bool,
    /// No point batch was accepted for [`STALE_US`].
    pub lidar_stale: bool,
    /// The policy output was non-finite or above [`ACTION_LIMIT_M_S2`].
    pub output_bad: bool,
    /// The geometry's report for this tick.
    pub geometry: TickReport,
}

/// Bit of [`TickStatus::flags`]: the command is the policy's.
pub const FLAG_POLICY_COMMAND: u32 = 1 << 0;
/// Bit of [`TickStatus::flags`]: not configured.
pub const FLAG_NOT_CONFIGURED: u32 = 1 << 1;
/// Bit of [`TickStatus::flags`]: stale state.
pub const FLAG_STATE_STALE: u32 = 1 << 2;
/// Bit of [`TickStatus::flags`]: bad state.
pub const FLAG_STATE_BAD: u32 = 1 << 3;
/// Bit of [`TickStatus::flags`]: bad goal.
pub const FLAG_GOAL_BAD: u32 = 1 << 4;
/// Bit of [`TickStatus::flags`]: stale LiDAR.
pub const FLAG_LIDAR_STALE: u32 = 1 << 5;
/// Bit of [`TickStatus::flags`]: bad policy output.
pub const FLAG_OUTPUT_BAD: u32 = 1 << 6;

impl TickStatus {
    /// The status as `FLAG_*` bits (the C ABI's `P2M_FLAG_*`).
    pub fn flags(&self) -> u32 {
        let bit = |on: bool, f: u32| if on { f } else { 0 };
        bit(self.policy_command, FLAG_POLICY_COMMAND)
            | bit(self.not_configured, FLAG_NOT_CONFIGURED)
            | bit(self.state_stale, FLAG_STATE_STALE)
            | bit(self.state_bad, FLAG_STATE_BAD)
            | bit(self.goal_bad, FLAG_GOAL_BAD)
            | bit(self.lidar_stale, FLAG_LIDAR_STALE)
            | bit(self.output_bad, FLAG_OUTPUT_BAD)
    }
}

/// Cumulative counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PipelineCounters {
    /// Ticks run.
    pub ticks: u32,
    /// Ticks whose command was the safe brake.
    pub safe_commands: u32,
    /// Ticks with a stale state.
    pub state_stale: u32,
    /// Ticks with a bad state.
    pub state_bad: u32,
    /// Ticks with stale LiDAR.
    pub lidar_stale: u32,
    /// Ticks with a bad policy output.
    pub output_bad: u32,
}

/// The command of a tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// World-frame acceleration, gravity excluded, m/s^2.
    pub accel_m_s2: [f32; 3],
    /// Why.
    pub status: TickStatus,
}

/// The whole tick's state. Large (about 1.5 MB, the policy's weights and their transposed
/// copies included):
/// keep it in a `static` or a `Box`.
pub struct Pipeline<E> {
    geometry: Geometry,
    flow: FlowStage<E>,
    policy: Policy,
    lidar: Lidar,
    last_action: [f32; ACTION_LEN],
    state_input: [f32; STATE_LEN],
    last_batch_us: Option<i64>,
    configured: bool,
    counters: PipelineCounters,
}

fn finite3(v: &[f32; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// The safe command: brake towards hover, clamped; zero if the velocity is unknown.
pub fn brake(velocity_m_s: &[f32; 3]) -> [f32; 3] {
    if !finite3(velocity_m_s) {
        return [0.0; 3];
    }
    let a = velocity_m_s.map(|v| -BRAKE_GAIN_PER_S * v);
    let n = libm::sqrtf(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
    if n > BRAKE_LIMIT_M_S2 {
        a.map(|x| x * (BRAKE_LIMIT_M_S2 / n))
    } else {
        a
    }
}

impl<E: FlowEstimator> Pipeline<E> {
    /// An unconfigured pipeline around `estimator`: its ticks command the safe brake until
    /// [`Pipeline::configure`] succeeds.
    pub const fn blank(estimator: E) -> Self {
        Pipeline {
            geometry: Geometry::BLANK,
            flow: FlowStage::new(estimator),
            policy: Policy::ZERO,
            lidar: [[[0.0; MAP_H]; MAP_W]; OBS_C_MAX],
            last_action: [0.0; ACTION_LEN],
            state_input: [0.0; STATE_LEN],
            last_batch_us: None,
            configured: false,
            counters: PipelineCounters {
                ticks: 0,
                safe_commands: 0,
                state_stale: 0,
                state_bad: 0,
                lidar_stale: 0,
                output_bad: 0,
            },
        }
    }

    /// Validates the geometry configuration and the policy model file and prepares
    /// everything; resets the queues and the window.
    ///
    /// # Errors
    /// A [`PipelineError`] naming the first problem; the pipeline is then unconfigured.
    pub fn configure(
        &mut self,
        cfg: &GeometryConfig,
        policy_model: &[u8],
    ) -> Result<(), PipelineError> {
        self.configured = false;
        self.geometry.configure(cfg).map_err(PipelineError::Geometry)?;
        let view = ModelView::parse(policy_model).map_err(PipelineError::Model)?;
        self.policy.load(&view).map_err(PipelineError::Model)?;
        if !self.policy.layout().accepts(self.flow.estimator().kind()) {
            return Err(PipelineError::NoRangeChange);
        }
        self.reset();
        self.configured = true;
        Ok(())
    }

    /// A new flight (or a teleport): clears the window, the queues and the last action.
    pub fn reset(&mut self) {
        self.geometry.reset();
        self.flow.reset();
        self.last_action = [0.0; ACTION_LEN];
        self.last_batch_us = None;
    }

    /// The geometry stage (grids of the last tick).
    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    /// The flow stage.
    pub fn flow(&self) -> &FlowStage<E> {
        &self.flow
    }

    /// The flow estimator, to change in place (to load a flow network's weights into a
    /// pipeline built where it lives). The pipeline is unconfigured afterwards: its ticks
    /// brake until [`Pipeline::configure`] checks the policy against the estimator again.
    pub fn estimator_mut(&mut self) -> &mut E {
        self.configured = false;
        self.flow.estimator_mut()
    }

    /// The observation layout of the configured policy (declared by its model file).
    pub fn obs_layout(&self) -> ObsLayout {
        self.policy.layout()
    }

    /// The policy input of the last tick, in the range-flow layout's channels (a
    /// paper-layout policy reads the first three).
    pub fn lidar(&self) -> &Lidar {
        &self.lidar
    }

    /// The 9 state values of the last tick's policy input (unit vector to the goal,
    /// velocity / 5, last action / 10), computed even when the tick braked.
    pub fn state_input(&self) -> &[f32; STATE_LEN] {
        &self.state_input
    }

    /// Tells the pipeline that the command actually sent after the last tick was `accel`,
    /// not the tick's own (a supervisor braked, a geofence held, a teacher flew): the next
    /// tick's "last action" input is then the truth. Non-finite values are ignored.
    pub fn commanded(&mut self, accel: [f32; ACTION_LEN]) {
        if finite3(&accel) {
            self.last_action = accel;
        }
    }

    /// Cumulative counters.
    pub fn counters(&self) -> &PipelineCounters {
        &self.counters
    }

    /// One tick at `now_us`: new point batches, the vehicle state and the goal (world, m).
    pub fn tick(
        &mut self,
        now_us: i64,
        batches: &[PointBatch<'_>],
        state: &VehicleState,
        goal_m: [f32; 3],
    ) -> Command {
        let mut st = TickStatus::default();
        let c = &mut self.counters;
        c.ticks = c.ticks.saturating_add(1);
        st.not_configured = !self.configured;
        st.state_bad = !(finite3(&state.position_m)
            && finite3(&state.velocity_m_s)
            && state.attitude.to_matrix().is_ok());
        let age = now_us.saturating_sub(state.time_us);
        st.state_stale = !(0..=STALE_US).contains(&age);
        st.goal_bad = !finite3(&goal_m);

        // Geometry and flow run whenever the position is usable, so the window and the
        // queues stay current through a short outage.
        if !st.state_bad {
            st.geometry = self.geometry.tick(now_us, state.position_m, batches);
            if st.geometry.points_in > 0 && !st.geometry.bad_position {
                self.last_batch_us = Some(now_us);
            }
            let g = &self.geometry;
            let pf: PointFlow =
                *self.flow.tick_observed(g.flow_frame(), g.fine(), state.position_m);
            self.lidar[0] = self.geometry.distance_map().0;
            self.lidar[1] = pf.0[0];
            self.lidar[2] = pf.0[1];
            self.lidar[3] = pf.0[2];
        }
        st.lidar_stale = self.last_batch_us.is_none_or(|t| now_us.saturating_sub(t) > STALE_US);

        let usable =
            !(st.not_configured || st.state_bad || st.state_stale || st.goal_bad || st.lidar_stale);
        let mut accel = brake(&state.velocity_m_s);
        self.state_input =
            state_input(&state.position_m, &state.velocity_m_s, &self.last_action, &goal_m);
        if usable {
            let a = self.policy.forward(&self.lidar, &self.state_input);
            let n2 = a[0] * a[0] + a[1] * a[1] + a[2] * a[2];
            if finite3(&a) && n2 <= ACTION_LIMIT_M_S2 * ACTION_LIMIT_M_S2 {
                accel = a;
                st.policy_command = true;
            } else {
                st.output_bad = true;
            }
        }
        self.last_action = accel;
        let c = &mut self.counters;
        let bump = |v: &mut u32, on: bool| *v = v.saturating_add(on as u32);
        bump(&mut c.safe_commands, !st.policy_command);
        bump(&mut c.state_stale, st.state_stale);
        bump(&mut c.state_bad, st.state_bad);
        bump(&mut c.lidar_stale, st.lidar_stale);
        bump(&mut c.output_bad, st.output_bad);
        Command { accel_m_s2: accel, status: st }
    }
}

/// The policy's 9 state values: the unit vector to the goal (zero on it), velocity / 5,
/// last action / 10 (world frame, m, m/s, m/s^2). The tick computes them this way, and so
/// must anything that trains a policy for it.
pub fn state_input(
    position_m: &[f32; 3],
    velocity_m_s: &[f32; 3],
    last_action_m_s2: &[f32; ACTION_LEN],
    goal_m: &[f32; 3],
) -> [f32; STATE_LEN] {
    let d = [goal_m[0] - position_m[0], goal_m[1] - position_m[1], goal_m[2] - position_m[2]];
    let n = libm::sqrtf(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
    let u = if n > 1e-6 { d.map(|x| x / n) } else { [0.0; 3] };
    let v = velocity_m_s.map(|x| x / V_REF_M_S);
    let a = last_action_m_s2.map(|x| x / A_REF_M_S2);
    [u[0], u[1], u[2], v[0], v[1], v[2], a[0], a[1], a[2]]
}
