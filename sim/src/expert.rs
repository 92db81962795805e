//! The privileged expert: a sampling planner that sees the true obstacle states.
//!
//! Every [`ExpertParams::replan_ticks`] ticks it scores a fan of desired velocities (headings
//! all round, a few speeds, plus "keep going" and "stop") by rolling the vehicle model out
//! over a short horizon against constant-velocity predictions of every obstacle near enough
//! to matter. A rollout that comes within the drone radius of a predicted surface is ruled
//! out (the earlier the worse); one that comes within the safety margin pays for it (the
//! margin from moving obstacles grows with the prediction time, because the prediction's
//! error does; static ones are known exactly); otherwise progress towards the goal,
//! continuity with the last choice and a small cost for ending where it was more than 2 s
//! ago (so it backs out of pockets between columns) decide. Between replans it tracks the
//! chosen velocity with a proportional law, holding the fly height.
//!
//! It is a benchmark row and the teacher of the student policy, so it uses no knowledge of
//! how obstacles will turn: positions and velocities now. By default it sees every obstacle
//! within reach, also those the drone's LiDAR cannot see behind nearer ones;
//! [`ExpertParams::visible_only`] restricts it to the obstacles a scan from the drone has hit
//! lately (measured: the same success, and a student taught by it no better; see
//! models/paper/policy.md).

use serde::Serialize;

use crate::episode::{Controller, Observation};
use crate::lidar::{GridCaster, Scene};
use crate::reward::R_D;
use crate::vehicle::{Vehicle, VehicleParams};
use crate::world::{Footprint, World, GROUND_ID, NO_OBJECT};

/// Tuning of the expert.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ExpertParams {
    /// Preferred speed, m/s.
    pub cruise_m_s: f64,
    /// Headings in the fan.
    pub headings: usize,
    /// Speeds, as fractions of the cruise speed.
    pub speed_fractions: [f64; 3],
    /// Rollout horizon, s.
    pub horizon_s: f64,
    /// Rollout step, s.
    pub step_s: f64,
    /// Velocity tracking gain, 1/s.
    pub gain_per_s: f64,
    /// Largest horizontal command, m/s^2.
    pub accel_max_m_s2: f64,
    /// Clearance wanted from static obstacles beyond the drone radius, m.
    pub margin_m: f64,
    /// Clearance wanted from moving obstacles beyond the drone radius, m.
    pub moving_margin_m: f64,
    /// How fast the clearance wanted from moving obstacles grows with prediction time
    /// (their prediction is what grows uncertain), m/s.
    pub margin_growth_m_s: f64,
    /// Fly height, m.
    pub height_m: f64,
    /// Replan every this many ticks.
    pub replan_ticks: u32,
    /// Plan only against obstacles the drone's LiDAR has seen in the last
    /// [`ExpertParams::seen_ticks`] ticks (one ray per fine cell from the drone, any hit
    /// within `D_MAX`), not against those hidden behind others: an expert whose choice
    /// depends only on what a student can see.
    pub visible_only: bool,
    /// How long an obstacle seen stays known, ticks.
    pub seen_ticks: u32,
}

impl Default for ExpertParams {
    fn default() -> Self {
        ExpertParams {
            cruise_m_s: 3.5,
            headings: 32,
            speed_fractions: [0.3, 0.65, 1.0],
            horizon_s: 2.0,
            step_s: 0.1,
            gain_per_s: 2.5,
            accel_max_m_s2: 8.0,
            margin_m: 0.25,
            moving_margin_m: 0.45,
            margin_growth_m_s: 0.3,
            height_m: 2.0,
            replan_ticks: 2,
            visible_only: false,
            seen_ticks: 25,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Near {
    fp: Footprint,
    pos: [f64; 2],
    vel: [f64; 2],
    z: [f64; 2],
    moving: bool,
}

impl Near {
    fn clearance(&self, p: [f64; 3], t: f64) -> f64 {
        let d = [p[0] - self.pos[0] - self.vel[0] * t, p[1] - self.pos[1] - self.vel[1] * t];
        crate::world::extrusion_clearance(&self.fp, self.z, d, p[2])
    }
}

/// Ticks between remembered positions.
pub const VISIT_EVERY: u32 = 25;

/// The expert controller.
#[derive(Debug, Clone)]
pub struct Expert {
    prm: ExpertParams,
    choice: Option<[f64; 2]>,
    replan_now: bool,
    tick: u32,
    near: Vec<Near>,
    /// Where it has been, every [`VISIT_EVERY`] ticks: rollouts ending there again pay, so
    /// it backs out of pockets a short-horizon planner would otherwise sit in.
    visited: Vec<[f64; 2]>,
    /// With [`ExpertParams::visible_only`]: the scene it scans, and each obstacle seen with
    /// the tick it was last seen.
    scene: Scene,
    seen: Vec<(u32, u32)>,
}

impl Expert {
    /// An expert with these parameters.
    pub fn new(prm: ExpertParams) -> Self {
        Expert {
            prm,
            choice: None,
            replan_now: false,
            tick: 0,
            near: Vec::new(),
            visited: Vec::new(),
            scene: Scene::new(),
            seen: Vec::new(),
        }
    }

    /// Scans from `pos` and remembers every obstacle hit, for [`ExpertParams::seen_ticks`].
    fn look(&mut self, world: &World, pos: [f64; 3]) {
        let d_max = f64::from(p2m_core::dims::D_MAX_M);
        self.scene.gather(world, [pos[0], pos[1]], d_max, 0.0, 0.0);
        let scan = GridCaster::scan(&self.scene, pos);
        for &id in scan.object.as_flattened() {
            if id == NO_OBJECT || id == GROUND_ID {
                continue;
            }
            match self.seen.iter_mut().find(|s| s.0 == id) {
                Some(s) => s.1 = self.tick,
                None => self.seen.push((id, self.tick)),
            }
        }
        let (now, keep) = (self.tick, self.prm.seen_ticks);
        self.seen.retain(|s| now.wrapping_sub(s.1) <= keep);
    }

    /// Another controller flew the last tick (a student being taught): the next tick
    /// replans in continuity with the velocity actually flown rather than with the
    /// expert's own last choice, so its command is a function of the state the student is
    /// in.
    pub fn continue_from(&mut self, velocity: [f64; 2]) {
        self.choice = Some(velocity);
        self.replan_now = true;
    }

    /// The command that tracks `v_des` (horizontal) from `v` at height `z`.
    fn track(&self, v_des: [f64; 2], v: [f64; 3], z: f64) -> [f64; 3] {
        track(&self.prm, v_des, v, z)
    }

    /// The cost of flying towards `v_des` from the present state.
    fn score(&self, obs: &Observation<'_>, prm: &VehicleParams, v_des: [f64; 2], d0: f64) -> f64 {
        let (mut cost, end) =
            rollout(&self.prm, prm, obs.position, obs.velocity, v_des, &|p, t, each| {
                for o in &self.near {
                    each(o.clearance(p, t), o.moving);
                }
            });
        if cost >= RULED_OUT {
            return cost;
        }
        let g = obs.goal;
        let d1 = ((g[0] - end[0]).powi(2) + (g[1] - end[1]).powi(2)).sqrt();
        cost -= 10.0 * (d0 - d1);
        // Places visited more than 2 s ago (the recent ones are where it is now).
        let recent = (2.0 / (VISIT_EVERY as f64 * crate::episode::DT_S)) as usize;
        let old = self.visited.len().saturating_sub(recent);
        for h in &self.visited[..old] {
            let d2 = (end[0] - h[0]).powi(2) + (end[1] - h[1]).powi(2);
            cost += 8.0 * (-d2).exp();
        }
        if let Some(c) = self.choice {
            cost += 0.8 * (c[0] - v_des[0]).hypot(c[1] - v_des[1]);
        }
        cost
    }
}

/// The cost of a rollout that collides: at least this (more the earlier it collides).
pub const RULED_OUT: f64 = 1e6;

/// The command that tracks `v_des` (horizontal) from `v` at height `z` with `prm`'s gain and
/// limit, holding `prm.height_m`.
pub fn track(prm: &ExpertParams, v_des: [f64; 2], v: [f64; 3], z: f64) -> [f64; 3] {
    let mut a = [prm.gain_per_s * (v_des[0] - v[0]), prm.gain_per_s * (v_des[1] - v[1])];
    let n = a[0].hypot(a[1]);
    if n > prm.accel_max_m_s2 {
        a = a.map(|x| x * prm.accel_max_m_s2 / n);
    }
    let az = (4.0 * (prm.height_m - z) - 3.0 * v[2]).clamp(-4.0, 4.0);
    [a[0], a[1], az]
}

/// Obstacle clearances at a rollout point: `clearances(p, t, each)` calls `each(clearance,
/// moving)` for every obstacle predicted at time `t` from now, `p` on the rollout.
pub type Clearances<'a> = dyn Fn([f64; 3], f64, &mut dyn FnMut(f64, bool)) + 'a;

/// Rolls the vehicle model from position `p0` and velocity `v0` tracking `v_des` over
/// `prm`'s horizon against the obstacles `clearances` reports; returns the safety cost and
/// where the rollout ends. A rollout that comes within the drone radius (+5 cm) of an
/// obstacle costs [`RULED_OUT`] or more (the earlier the worse); one inside the wanted
/// margin pays quadratically, less the later it is.
pub fn rollout(
    prm: &ExpertParams,
    vehicle: &VehicleParams,
    p0: [f64; 3],
    v0: [f64; 3],
    v_des: [f64; 2],
    clearances: &Clearances<'_>,
) -> (f64, [f64; 3]) {
    rollout_by(prm, vehicle, p0, v0, &|_| v_des, clearances)
}

/// [`rollout`] tracking a desired velocity that changes along the rollout: `v_des(t)` at
/// time `t` from now.
pub fn rollout_by(
    prm: &ExpertParams,
    vehicle: &VehicleParams,
    p0: [f64; 3],
    v0: [f64; 3],
    v_des: &dyn Fn(f64) -> [f64; 2],
    clearances: &Clearances<'_>,
) -> (f64, [f64; 3]) {
    let mut veh = Vehicle { p: p0, v: v0, a: [0.0; 3], w: [0.0; 3] };
    let steps = (prm.horizon_s / prm.step_s).round() as usize;
    let a_tau =
        [1.0 - (-prm.step_s / vehicle.tau_xy).exp(), 1.0 - (-prm.step_s / vehicle.tau_z).exp()];
    let mut cost = 0.0;
    for k in 1..=steps {
        let t = k as f64 * prm.step_s;
        let cmd = vehicle.saturate(track(prm, v_des(t - prm.step_s), veh.v, veh.p[2]));
        for i in 0..3 {
            let alpha = if i == 2 { a_tau[1] } else { a_tau[0] };
            veh.a[i] += alpha * (cmd[i] - veh.a[i]);
            veh.v[i] += prm.step_s * (veh.a[i] - vehicle.drag * veh.v[i]);
            veh.p[i] += prm.step_s * veh.v[i];
        }
        let want_moving = R_D + prm.moving_margin_m + prm.margin_growth_m_s * t;
        let want_static = R_D + prm.margin_m;
        let mut hit = false;
        clearances(veh.p, t, &mut |c, moving| {
            if c < R_D + 0.05 {
                hit = true;
            }
            let want = if moving { want_moving } else { want_static };
            if c < want {
                let x = (want - c) / want;
                cost += 400.0 * x * x / (1.0 + t);
            }
        });
        if hit {
            // Ruled out; among ruled-out rollouts the later collision is better.
            return (RULED_OUT + 1e4 * (prm.horizon_s - t), veh.p);
        }
    }
    (cost, veh.p)
}

impl Default for Expert {
    fn default() -> Self {
        Self::new(ExpertParams::default())
    }
}

impl Controller for Expert {
    fn name(&self) -> String {
        "expert".into()
    }

    fn needs_lidar(&self) -> bool {
        false
    }

    fn reset(&mut self) {
        self.choice = None;
        self.replan_now = false;
        self.tick = 0;
        self.visited.clear();
        self.seen.clear();
    }

    fn act(&mut self, obs: &Observation<'_>) -> [f64; 3] {
        let p = self.prm;
        let pos = obs.position;
        let g = obs.goal;
        let to_goal = [g[0] - pos[0], g[1] - pos[1]];
        let d0 = to_goal[0].hypot(to_goal[1]);
        if self.tick.is_multiple_of(p.replan_ticks.max(1))
            || self.choice.is_none()
            || self.replan_now
        {
            self.replan_now = false;
            if p.visible_only {
                self.look(obs.world, pos);
            }
            // Obstacles that could matter within the horizon.
            let reach = p.horizon_s * (p.cruise_m_s + 1.0);
            self.near.clear();
            for o in &obs.world.obstacles {
                if p.visible_only && !self.seen.iter().any(|s| s.0 == o.id) {
                    continue;
                }
                let s = o.vel[0].hypot(o.vel[1]);
                if o.clearance(pos) < reach + s * p.horizon_s {
                    self.near.push(Near {
                        fp: o.footprint,
                        pos: o.pos,
                        vel: o.vel,
                        z: o.z,
                        moving: o.is_dynamic(),
                    });
                }
            }
            let heading0 = to_goal[1].atan2(to_goal[0]);
            // Near the goal, slow down enough to stop on it.
            let speed = p.cruise_m_s.min((2.0 * 3.0 * d0).sqrt());
            let mut best = ([0.0; 2], f64::INFINITY);
            let mut consider = |v: [f64; 2], this: &Self| {
                let c = this.score(obs, obs.vehicle, v, d0);
                if c < best.1 {
                    best = (v, c);
                }
            };
            consider([0.0, 0.0], self);
            if let Some(c) = self.choice {
                consider(c, self);
            }
            for k in 0..p.headings {
                let h = heading0 + std::f64::consts::TAU * k as f64 / p.headings as f64;
                for f in p.speed_fractions {
                    consider([speed * f * h.cos(), speed * f * h.sin()], self);
                }
            }
            self.choice = Some(best.0);
        }
        if self.tick.is_multiple_of(VISIT_EVERY) {
            self.visited.push([pos[0], pos[1]]);
        }
        self.tick = self.tick.wrapping_add(1);
        let v_des = self.choice.unwrap_or([0.0; 2]);
        self.track(v_des, obs.velocity, pos[2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vehicle::VehicleParams;
    use crate::world::{Motion, Obstacle};
    use rand::SeedableRng;

    /// One plan from (0, 0, 2) towards (0, 30): the obstacles it planned against.
    fn planned(visible_only: bool, world: &World) -> Vec<[f64; 2]> {
        let mut e = Expert::new(ExpertParams { visible_only, ..ExpertParams::default() });
        let vehicle = VehicleParams::default();
        let obs = Observation {
            time_s: 0.0,
            position: [0.0, 0.0, 2.0],
            velocity: [0.0; 3],
            attitude: [1.0, 0.0, 0.0, 0.0],
            goal: [0.0, 30.0, 2.0],
            world,
            vehicle: &vehicle,
            packets: &[],
        };
        e.act(&obs);
        e.near.iter().map(|n| n.pos).collect()
    }

    #[test]
    fn the_visible_expert_ignores_what_is_hidden() {
        let col = |r, pos| {
            Obstacle::new(Footprint::Cylinder { radius: r }, [0.0, 6.0], pos, Motion::Static)
        };
        // A wide column 3 m ahead hides a thin one 6 m ahead; a third stands in the open.
        let world = World::new(
            vec![col(1.0, [0.0, 3.0]), col(0.2, [0.0, 6.0]), col(0.3, [4.0, 4.0])],
            rand_chacha::ChaCha8Rng::seed_from_u64(1),
        );
        assert_eq!(planned(false, &world).len(), 3, "the privileged expert plans on all");
        let seen = planned(true, &world);
        assert_eq!(seen, vec![[0.0, 3.0], [4.0, 4.0]], "the hidden column is left out");
    }
}
