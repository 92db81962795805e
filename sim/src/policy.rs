//! A policy flown the way it flies on the vehicle: the emulated Mid-360's packets, deskewed
//! by their poses, through the real core [`Pipeline`] (geometry, queues, flow stage, policy,
//! safe fallbacks) to an acceleration command.

use p2m_core::flow::{BlockMatcher, FlowEstimator};
use p2m_core::frame::{Mount, PointBatch, Quat};
use p2m_core::geometry::GeometryConfig;
use p2m_core::pipeline::{Pipeline, PipelineCounters, PipelineError, VehicleState};

use crate::episode::{Controller, Observation};
use crate::lidar::Mid360Params;

/// The core pipeline as a controller.
pub struct PolicyController<E: FlowEstimator = BlockMatcher> {
    name: String,
    pipeline: Box<Pipeline<E>>,
    tick_us: i64,
    last_flags: u32,
}

impl PolicyController<BlockMatcher> {
    /// A pipeline with the block-matching flow stage and the policy model file `model`,
    /// the mount and window of `lidar`.
    ///
    /// # Errors
    /// What the pipeline refused (a bad model file or window).
    pub fn new(name: &str, model: &[u8], lidar: &Mid360Params) -> Result<Self, PipelineError> {
        Self::with_estimator(name, model, lidar, BlockMatcher::new())
    }
}

impl<E: FlowEstimator> PolicyController<E> {
    /// As [`PolicyController::new`] with another flow estimator.
    ///
    /// # Errors
    /// What the pipeline refused.
    pub fn with_estimator(
        name: &str,
        model: &[u8],
        lidar: &Mid360Params,
        estimator: E,
    ) -> Result<Self, PipelineError> {
        let mut pipeline = Box::new(Pipeline::blank(estimator));
        let q = lidar.mount_rotation.map(|x| x as f32);
        let cfg = GeometryConfig {
            window_ms: lidar.window_ms,
            mount: Mount {
                rotation: Quat::from_wxyz(q),
                offset_m: lidar.mount_offset_m.map(|x| x as f32),
            },
        };
        pipeline.configure(&cfg, model)?;
        Ok(PolicyController { name: name.to_string(), pipeline, tick_us: 0, last_flags: 0 })
    }

    /// The pipeline's counters.
    pub fn counters(&self) -> &PipelineCounters {
        self.pipeline.counters()
    }

    /// The last tick's status flags (`p2m_core::pipeline::FLAG_*`).
    pub fn last_flags(&self) -> u32 {
        self.last_flags
    }

    /// Tells the pipeline the command actually flown after the last tick (a teacher flew
    /// it, a supervisor braked): see [`Pipeline::commanded`].
    pub fn commanded(&mut self, accel: [f64; 3]) {
        self.pipeline.commanded(accel.map(|x| x as f32));
    }

    /// The pipeline (its stages' last outputs).
    pub fn pipeline(&self) -> &Pipeline<E> {
        &self.pipeline
    }
}

impl<E: FlowEstimator> Controller for PolicyController<E> {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn needs_lidar(&self) -> bool {
        true
    }

    fn reset(&mut self) {
        self.pipeline.reset();
    }

    fn act(&mut self, obs: &Observation<'_>) -> [f64; 3] {
        self.tick_us = (obs.time_s * 1e6).round() as i64;
        let batches: Vec<PointBatch<'_>> = obs
            .packets
            .iter()
            .map(|(pk, pose)| PointBatch {
                time_us: (pk.time_ns / 1000) as i64,
                pose: *pose,
                points: &pk.points,
            })
            .collect();
        let state = VehicleState {
            time_us: self.tick_us,
            position_m: obs.position.map(|x| x as f32),
            velocity_m_s: obs.velocity.map(|x| x as f32),
            attitude: Quat::from_wxyz(obs.attitude.map(|x| x as f32)),
        };
        let cmd = self.pipeline.tick(self.tick_us, &batches, &state, obs.goal.map(|x| x as f32));
        self.last_flags = cmd.status.flags();
        cmd.accel_m_s2.map(f64::from)
    }
}
