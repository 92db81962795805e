//! One flight: the 50 Hz loop of sensor, controller, vehicle and world, and what it measured.
//!
//! Each tick at time `t`: the controller sees the state estimate, the goal, the Mid-360
//! packets of the last tick (when it asks for them) and, privileged, the world; its command
//! drives the vehicle over `[t, t + dt]` while the sensor scans the world as it is at `t`
//! (obstacles extrapolated at their velocity within the tick) from the vehicle's interpolated
//! pose. The flight ends on reaching the goal, on a termination or at the step limit.
//!
//! Collision is judged on the true geometry: the drone is a sphere of radius
//! [`crate::reward::R_D`] (0.3 m) and collides when an obstacle surface comes nearer.

use p2m_core::frame::{Pose, Quat};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::time::Instant;

use crate::lidar::{quat_matrix, Mid360, Packet, Scene, SensorPose};
use crate::reward::{termination, Termination};
use crate::scenario::{Instance, Scenario};
use crate::vehicle::{Vehicle, VehicleParams};
use crate::world::{World, NO_OBJECT};

/// Control period, s.
pub const DT_S: f64 = 0.02;
/// Control period, ns.
pub const DT_NS: u64 = 20_000_000;

/// What a controller sees at a tick.
#[derive(Debug)]
pub struct Observation<'a> {
    /// Simulated time, s.
    pub time_s: f64,
    /// Estimated position, m.
    pub position: [f64; 3],
    /// Estimated velocity, m/s.
    pub velocity: [f64; 3],
    /// Body-to-world attitude (w, x, y, z).
    pub attitude: [f64; 4],
    /// The goal, m.
    pub goal: [f64; 3],
    /// Privileged: the true world (the expert plans on it; policies must not look).
    pub world: &'a World,
    /// The vehicle's parameters.
    pub vehicle: &'a VehicleParams,
    /// The Mid-360 packets of the last tick, with the vehicle pose at each packet's time
    /// (empty unless [`Controller::needs_lidar`]).
    pub packets: &'a [(Packet, Pose)],
}

/// A controller: expert or policy.
pub trait Controller {
    /// Its name in reports.
    fn name(&self) -> String;
    /// Whether it needs the emulated Mid-360 (the expert does not).
    fn needs_lidar(&self) -> bool;
    /// A new flight begins.
    fn reset(&mut self);
    /// The acceleration command, m/s^2, world frame, net of gravity.
    fn act(&mut self, obs: &Observation<'_>) -> [f64; 3];
}

/// How a flight ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Outcome {
    /// Within the goal radius without collision.
    Success,
    /// An obstacle came nearer than 0.3 m.
    Collision,
    /// The step limit.
    Timeout,
    /// Below 0.5 m.
    TooLow,
    /// Above 3.5 m.
    TooHigh,
    /// More than 8 m off the start-goal line.
    Lateral,
    /// A NaN in the state or the command.
    NotANumber,
}

/// Obstacle positions every few ticks (for plots).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Trace {
    /// Drone positions, every tick, m.
    pub drone: Vec<[f64; 3]>,
    /// Obstacle centres every [`TRACE_EVERY`] ticks: `obstacles[k][id]`.
    pub obstacles: Vec<Vec<[f64; 2]>>,
}

/// Obstacle positions are traced every this many ticks.
pub const TRACE_EVERY: usize = 10;

/// One flight's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Flight {
    /// The trial's seed.
    pub seed: u64,
    /// How it ended.
    pub outcome: Outcome,
    /// The obstacle hit, for a collision.
    pub collided_with: Option<u32>,
    /// Flight time, s.
    pub duration_s: f64,
    /// Path length, m.
    pub path_length_m: f64,
    /// Start-goal distance, m.
    pub direct_m: f64,
    /// Mean over ticks of the distance to the nearest obstacle surface, capped at 10 m.
    pub safety_distance_m: f64,
    /// Smallest distance to an obstacle surface, m.
    pub min_clearance_m: f64,
    /// Mean controller latency per tick, ms (wall clock; not deterministic).
    #[serde(skip)]
    pub latency_ms: f64,
    /// Where it went (when traced).
    #[serde(skip)]
    pub trace: Option<Trace>,
    /// Where the collision happened.
    pub collision_at: Option<[f64; 3]>,
}

/// Nlerp between two unit quaternions.
fn nlerp(a: [f64; 4], b: [f64; 4], s: f64) -> [f64; 4] {
    let dot: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
    let sign = if dot < 0.0 { -1.0 } else { 1.0 };
    let q: [f64; 4] = core::array::from_fn(|i| a[i] * (1.0 - s) + sign * b[i] * s);
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    q.map(|x| x / n)
}

/// Flies one trial of `scn` with `seed`; `trace` records the paths.
pub fn fly(scn: &Scenario, seed: u64, ctrl: &mut dyn Controller, trace: bool) -> Flight {
    fly_observed(scn, seed, ctrl, trace, &mut |_, _| {})
}

/// As [`fly`], calling `observe(world, vehicle)` at every tick before the controller acts
/// (the flow ground truth records the world this way).
pub fn fly_observed(
    scn: &Scenario,
    seed: u64,
    ctrl: &mut dyn Controller,
    trace: bool,
    observe: &mut dyn FnMut(&World, &Vehicle),
) -> Flight {
    let mut ep = Episode::new(scn, seed, ctrl.needs_lidar(), trace);
    ctrl.reset();
    let mut latency = 0.0;
    while ep.check().is_none() {
        observe(&ep.world, &ep.veh);
        let obs = ep.observation();
        let t0 = Instant::now();
        let cmd = ctrl.act(&obs);
        latency += t0.elapsed().as_secs_f64() * 1e3;
        ep.advance(cmd);
    }
    let mut f = ep.finish();
    f.latency_ms = latency / f64::from(ep.ticks.max(1));
    f
}

/// One flight stepped from outside: [`fly`] drives it with a [`Controller`], the SITL with
/// the commands a real autopilot link delivers. Each tick: [`Episode::check`] (ends the
/// flight on the goal, a termination or the step limit), [`Episode::observation`] (the
/// state estimate and the last tick's packets), [`Episode::advance`] (the command flies
/// one tick and the sensor scans it).
pub struct Episode {
    scn: Scenario,
    world: World,
    veh: Vehicle,
    rng: ChaCha8Rng,
    mid: Mid360,
    scene: Scene,
    packets: Vec<Packet>,
    batch: Vec<(Packet, Pose)>,
    lidar: bool,
    start: [f64; 3],
    goal: [f64; 3],
    trace: Option<Trace>,
    step: u64,
    path: f64,
    safety_sum: f64,
    min_c: f64,
    last_cmd: [f64; 3],
    ticks: u32,
    outcome: Option<Outcome>,
    collided_with: Option<u32>,
    collision_at: Option<[f64; 3]>,
    seed: u64,
}

impl Episode {
    /// Trial `seed` of `scn`; `lidar` runs the emulated Mid-360, `trace` records the paths.
    pub fn new(scn: &Scenario, seed: u64, lidar: bool, trace: bool) -> Self {
        let Instance { world, start, goal, initial_accel } = scn.instantiate(seed);
        let mut veh = Vehicle::at(start);
        veh.a = initial_accel;
        Episode {
            scn: scn.clone(),
            world,
            veh,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_0ff1_1947),
            mid: Mid360::new(scn.lidar),
            scene: Scene::new(),
            packets: Vec::new(),
            batch: Vec::new(),
            lidar,
            start,
            goal,
            trace: trace.then(Trace::default),
            step: 0,
            path: 0.0,
            safety_sum: 0.0,
            min_c: f64::INFINITY,
            last_cmd: [0.0; 3],
            ticks: 0,
            outcome: None,
            collided_with: None,
            collision_at: None,
            seed,
        }
    }

    /// Simulated time of the current tick, s.
    pub fn time_s(&self) -> f64 {
        self.step as f64 * DT_S
    }

    /// The goal, m.
    pub fn goal(&self) -> [f64; 3] {
        self.goal
    }

    /// The start, m.
    pub fn start(&self) -> [f64; 3] {
        self.start
    }

    /// The world as it is now.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The true vehicle.
    pub fn vehicle(&self) -> &Vehicle {
        &self.veh
    }

    /// The vehicle's parameters.
    pub fn vehicle_params(&self) -> &VehicleParams {
        &self.scn.vehicle
    }

    /// Records this tick's metrics and says whether the flight has ended (then it stays
    /// ended).
    pub fn check(&mut self) -> Option<Outcome> {
        if self.outcome.is_some() {
            return self.outcome;
        }
        if self.step >= self.scn.max_steps as u64 {
            self.outcome = Some(Outcome::Timeout);
            return self.outcome;
        }
        let veh = &self.veh;
        let (c, id) = self.world.clearance(veh.p);
        self.min_c = f64::min(self.min_c, c);
        self.safety_sum += c.min(10.0);
        self.ticks += 1;
        if let Some(tr) = self.trace.as_mut() {
            tr.drone.push(veh.p);
            if (self.step as usize).is_multiple_of(TRACE_EVERY) {
                tr.obstacles.push(self.world.obstacles.iter().map(|o| o.pos).collect());
            }
        }
        let (start, goal) = (self.start, self.goal);
        if let Some(term) = termination(veh.p, veh.v, self.last_cmd, start, goal, c, false) {
            self.outcome = Some(match term {
                Termination::Collision => {
                    self.collided_with = (id != NO_OBJECT).then_some(id);
                    self.collision_at = Some(veh.p);
                    Outcome::Collision
                }
                Termination::TooLow => Outcome::TooLow,
                Termination::TooHigh => Outcome::TooHigh,
                Termination::Lateral => Outcome::Lateral,
                Termination::NotANumber | Termination::TooFast | Termination::TooHard => {
                    Outcome::NotANumber
                }
            });
            return self.outcome;
        }
        let dg = ((goal[0] - veh.p[0]).powi(2)
            + (goal[1] - veh.p[1]).powi(2)
            + (goal[2] - veh.p[2]).powi(2))
        .sqrt();
        if dg < self.scn.flight.goal_radius_m {
            self.outcome = Some(Outcome::Success);
        }
        self.outcome
    }

    /// What a controller sees now (draws the estimate's noise: call once per tick).
    pub fn observation(&mut self) -> Observation<'_> {
        let (p_est, v_est) = self.veh.estimate(&self.scn.vehicle, &mut self.rng);
        Observation {
            time_s: self.time_s(),
            position: p_est,
            velocity: v_est,
            attitude: self.veh.attitude(&self.scn.vehicle),
            goal: self.goal,
            world: &self.world,
            vehicle: &self.scn.vehicle,
            packets: &self.batch,
        }
    }

    /// Flies `cmd` (m/s^2, world, net of gravity) for one tick; the sensor scans it.
    pub fn advance(&mut self, cmd: [f64; 3]) {
        let prm = self.scn.vehicle;
        let (step, att) = (self.step, self.veh.attitude(&prm));
        self.last_cmd = cmd;
        let before = self.veh;
        self.veh.step(&prm, cmd, DT_S, &mut self.rng);
        let veh = self.veh;
        self.path += ((veh.p[0] - before.p[0]).powi(2)
            + (veh.p[1] - before.p[1]).powi(2)
            + (veh.p[2] - before.p[2]).powi(2))
        .sqrt();
        self.batch.clear();
        if self.lidar {
            let (q0, q1) = (att, veh.attitude(&prm));
            let t_ns = step * DT_NS;
            let slack = 0.2 + DT_S * before.v.iter().map(|x| x * x).sum::<f64>().sqrt();
            let max_range = self.scn.lidar.max_range_m;
            self.scene.gather(&self.world, [before.p[0], before.p[1]], max_range, slack, DT_S);
            let pose_at = |ns: u64| {
                let s = ((ns.saturating_sub(t_ns)) as f64 / DT_NS as f64).clamp(0.0, 1.0);
                let p: [f64; 3] =
                    core::array::from_fn(|i| before.p[i] + s * (veh.p[i] - before.p[i]));
                SensorPose { position_m: p, rotation: quat_matrix(nlerp(q0, q1, s)) }
            };
            self.packets.clear();
            self.mid.scan_until(
                t_ns + DT_NS,
                &self.scene,
                pose_at,
                &mut self.rng,
                &mut self.packets,
            );
            for pk in self.packets.drain(..) {
                let s = ((pk.time_ns.saturating_sub(t_ns)) as f64 / DT_NS as f64).clamp(0.0, 1.0);
                let p: [f32; 3] =
                    core::array::from_fn(|i| (before.p[i] + s * (veh.p[i] - before.p[i])) as f32);
                let q = nlerp(q0, q1, s).map(|x| x as f32);
                self.batch.push((pk, Pose { position_m: p, attitude: Quat::from_wxyz(q) }));
            }
        }
        self.world.step(DT_S, [veh.p[0], veh.p[1]]);
        self.step += 1;
    }

    /// The packets the last [`Episode::advance`] produced, with the true pose at each.
    pub fn packets(&self) -> &[(Packet, Pose)] {
        &self.batch
    }

    /// The flight's result (`Timeout` if it has not ended).
    pub fn finish(&self) -> Flight {
        let duration = f64::from(self.ticks.saturating_sub(1)) * DT_S;
        let (start, goal) = (self.start, self.goal);
        let direct = ((goal[0] - start[0]).powi(2)
            + (goal[1] - start[1]).powi(2)
            + (goal[2] - start[2]).powi(2))
        .sqrt();
        Flight {
            seed: self.seed,
            outcome: self.outcome.unwrap_or(Outcome::Timeout),
            collided_with: self.collided_with,
            duration_s: duration,
            path_length_m: self.path,
            direct_m: direct,
            safety_distance_m: self.safety_sum / f64::from(self.ticks.max(1)),
            min_clearance_m: self.min_c,
            latency_ms: 0.0,
            trace: self.trace.clone(),
            collision_at: self.collision_at,
        }
    }
}

/// A controller that only hovers (commands zero acceleration): a baseline row, and the
/// stand-in where a controller could not be built.
#[derive(Debug, Clone, Copy, Default)]
pub struct Hover;

impl Controller for Hover {
    fn name(&self) -> String {
        "hover".into()
    }

    fn needs_lidar(&self) -> bool {
        false
    }

    fn reset(&mut self) {}

    fn act(&mut self, _obs: &Observation<'_>) -> [f64; 3] {
        [0.0; 3]
    }
}
