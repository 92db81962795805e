//! A planner on the student's own input: the expert's fan and rollouts
//! ([`crate::expert::rollout`]) against obstacles read from the policy's input alone, the
//! 3 x 36 x 6 LiDAR tensor (distance map, point flow) and the 9 state values.
//!
//! Its command is a function of exactly what the policy network sees on the same tick,
//! with no memory and no privileged state, so as a teacher its labels are ones a network
//! can fit (the privileged expert's depend on obstacles hidden from the LiDAR, exact
//! velocities, its last choice and where it has been); as a benchmark row it measures how
//! far that input alone can take a planner.
//!
//! What it reads, per azimuth sector of the map (10 degrees): the nearest return's
//! horizontal range over the sector's six elevation rows (the height filter has already
//! kept only returns near the fly height), taken as a disc across the sector's chord; and
//! the azimuth flow at that cell, which with the drone's own velocity gives the obstacle's
//! velocity across the line of sight (a static point's flow is the drone's motion alone;
//! motion along the line of sight is taken as none). Discs moving faster than
//! [`MapPlannerParams::moving_min_m_s`] get the expert's moving-obstacle margin.
//!
//! The fan is the expert's (32 headings x 3 speeds, "keep going" and "stop") plus a creep
//! at 0.1 of the cruise speed, and a fan member whose 2 s rollout collides is scored again
//! as flying 0.5 s and stopping: among dense columns every straight 2 s rollout of the
//! expert's speeds hits something and, with no memory to back out with, the planner would
//! hover until the timeout ([`MapPlannerParams::stop_after_s`] has the measurements).
//!
//! Motion along the line of sight could in principle be read from the elevation flow of
//! the rows well above the horizon (a point nearing climbs); tried, it made the planner
//! worse (20 % against 57 % on t1-7d7s, 30 trials): the flow network's elevation flow on a
//! surface's inside is near zero, so whatever is ahead seemed to recede at the drone's own
//! speed.

use p2m_core::dims::{
    D_MAX_M, FINE_H, FLOW_GAP, FLOW_SCALE_AZ, FOV_EL_MAX_DEG, FOV_EL_MIN_DEG, FRAME_W, MAP_H,
    MAP_W, POOL, TICK_HZ,
};
use p2m_core::flow::FlowEstimator;
use p2m_core::nn::{Lidar, STATE_LEN};
use p2m_core::pipeline::FLAG_POLICY_COMMAND;
use serde::Serialize;

use crate::episode::{Controller, Observation};
use crate::expert::{rollout_by, track, ExpertParams, RULED_OUT};
use crate::policy::PolicyController;
use crate::vehicle::VehicleParams;

/// Gain of the vertical command on the vertical velocity, 1/s: the policy's input holds
/// no height (the height filter keeps the ground out of the map, the state has no
/// altitude), so what can be asked of it vertically is damping.
pub const VERTICAL_DAMPING_PER_S: f64 = 3.0;
/// Largest vertical command of [`vertical_hold`], m/s^2.
pub const VERTICAL_LABEL_MAX_M_S2: f64 = 4.0;

/// The vertical command from the vertical velocity alone: `-3 v_z`, within +-4 m/s^2.
pub fn vertical_hold(v_z: f64) -> f64 {
    (-VERTICAL_DAMPING_PER_S * v_z).clamp(-VERTICAL_LABEL_MAX_M_S2, VERTICAL_LABEL_MAX_M_S2)
}

/// Tuning of the map planner.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MapPlannerParams {
    /// The fan, rollouts, margins and tracking law (the expert's; its height and
    /// visibility settings are not used).
    pub plan: ExpertParams,
    /// A disc whose velocity across the line of sight is above this is a moving obstacle,
    /// m/s.
    pub moving_min_m_s: f64,
    /// Cost per m/s of choosing a velocity other than the one flown now.
    pub continuity: f64,
    /// A disc's radius as a fraction of half its sector's chord at its range: the return
    /// may lie anywhere across the sector, so 1 is safe, but then every dense field looks
    /// like a wall from a few metres (adjacent sectors' discs touch, and a gap opens only
    /// where a whole sector is free); the disc shrinks as the drone nears it. 0.5 measured
    /// 57 % / 40 % on t1-7d7s / t1-44s against 53 / 30 for 1.0 (30 trials).
    pub chord_fraction: f64,
    /// One more speed in the fan, as a fraction of the cruise speed (0: none): a creep
    /// (0.35 m/s) whose 2 s rollout fits between columns where the expert's slowest
    /// (1.05 m/s) does not, so the planner edges on where it would hover.
    pub creep_fraction: f64,
    /// A fan member whose rollout collides is scored again flying it for this long and then
    /// stopping, s (0: not): it is safe to start towards a gap the planner could stop short
    /// of, and the next tick replans anyway.
    ///
    /// With both (creep 0.1, stop after 0.5 s) the planner measured 49 / 63 / 25 % on
    /// t1-44s / t1-7d7s / t1-13d13s against 42 / 57 / 21 % without (100 trials, seed 0);
    /// each alone gained less (30 trials).
    pub stop_after_s: f64,
}

impl Default for MapPlannerParams {
    fn default() -> Self {
        MapPlannerParams {
            plan: ExpertParams::default(),
            moving_min_m_s: 0.6,
            continuity: 0.8,
            chord_fraction: 0.5,
            stop_after_s: 0.5,
            creep_fraction: 0.1,
        }
    }
}

/// One obstacle read from the map: a disc in the drone-centred, world-aligned plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Disc {
    /// Centre, m, from the drone.
    pub pos: [f64; 2],
    /// Velocity, m/s (across the line of sight only).
    pub vel: [f64; 2],
    /// Radius, m.
    pub radius: f64,
    /// Faster than [`MapPlannerParams::moving_min_m_s`].
    pub moving: bool,
}

/// The centre elevation of coarse map row `j`, radians.
fn row_elevation(j: usize) -> f64 {
    let fine = (FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) / FINE_H as f64;
    (FOV_EL_MIN_DEG + (POOL * j) as f64 * fine + 0.5 * POOL as f64 * fine).to_radians()
}

/// The obstacles in a policy input: one disc per azimuth sector with a return.
/// `velocity` is the drone's horizontal velocity, m/s.
pub fn discs(prm: &MapPlannerParams, lidar: &Lidar, velocity: [f64; 2]) -> Vec<Disc> {
    let d_max = f64::from(D_MAX_M);
    let sector = core::f64::consts::TAU / MAP_W as f64;
    // Azimuth flow: frame pixels over the pair spacing.
    let rad_per_px_s =
        core::f64::consts::TAU / FRAME_W as f64 * f64::from(TICK_HZ) / FLOW_GAP as f64;
    let mut out = Vec::with_capacity(MAP_W);
    for i in 0..MAP_W {
        let mut best: Option<(f64, usize)> = None;
        for j in 0..MAP_H {
            let m = f64::from(lidar[0][i][j]);
            // Nothing in range (0), or not a number.
            if m.is_nan() || m <= 0.0 {
                continue;
            }
            let rho = d_max * (1.0 - m.min(1.0)) * row_elevation(j).cos();
            if best.is_none_or(|b| rho < b.0) {
                best = Some((rho, j));
            }
        }
        let Some((rho, j)) = best else { continue };
        let theta = (i as f64 + 0.5) * sector;
        let (s, c) = theta.sin_cos();
        let omega = f64::from(lidar[2][i][j]) * f64::from(FLOW_SCALE_AZ) * rad_per_px_s;
        let omega = if omega.is_finite() { omega } else { 0.0 };
        // Across the line of sight: the flow's part plus the drone's own (a static
        // point's flow cancels the drone's velocity).
        let v_t = rho * omega + (-s * velocity[0] + c * velocity[1]);
        out.push(Disc {
            pos: [rho * c, rho * s],
            vel: [-s * v_t, c * v_t],
            radius: prm.chord_fraction * rho * (0.5 * sector).sin(),
            moving: v_t.abs() > prm.moving_min_m_s,
        });
    }
    out
}

/// The map planner's command for a policy input (`lidar`, `state`: the goal direction,
/// velocity / 5, last action / 10), m/s^2, world frame.
pub fn plan(
    prm: &MapPlannerParams,
    vehicle: &VehicleParams,
    lidar: &Lidar,
    state: &[f32; STATE_LEN],
) -> [f64; 3] {
    let p = &prm.plan;
    let st = state.map(f64::from);
    let v = [5.0 * st[3], 5.0 * st[4], 5.0 * st[5]];
    let g = [st[0], st[1]];
    let gn = g[0].hypot(g[1]);
    if gn.is_nan() || gn <= 1e-6 || !v.iter().all(|x| x.is_finite()) {
        return [0.0, 0.0, vertical_hold(if v[2].is_finite() { v[2] } else { 0.0 })];
    }
    let g = [g[0] / gn, g[1] / gn];
    let obstacles = discs(prm, lidar, [v[0], v[1]]);
    let start = [0.0, 0.0, p.height_m];
    let stop_after = prm.stop_after_s;
    let score_by = |v_des: [f64; 2], stop: bool| {
        let f = move |t: f64| if stop && t >= stop_after { [0.0; 2] } else { v_des };
        let (cost, end) = rollout_by(p, vehicle, start, v, &f, &|q, t, each| {
            for o in &obstacles {
                let d = [q[0] - o.pos[0] - o.vel[0] * t, q[1] - o.pos[1] - o.vel[1] * t];
                each(d[0].hypot(d[1]) - o.radius, o.moving);
            }
        });
        if cost >= RULED_OUT {
            return cost;
        }
        cost - 10.0 * (end[0] * g[0] + end[1] * g[1])
            + prm.continuity * (v_des[0] - v[0]).hypot(v_des[1] - v[1])
    };
    let score = |v_des: [f64; 2]| {
        let c = score_by(v_des, false);
        if stop_after > 0.0 && c >= RULED_OUT {
            score_by(v_des, true)
        } else {
            c
        }
    };
    let mut best = ([0.0; 2], score([0.0; 2]));
    let mut consider = |v_des: [f64; 2]| {
        let c = score(v_des);
        if c < best.1 {
            best = (v_des, c);
        }
    };
    consider([v[0], v[1]]);
    let heading0 = g[1].atan2(g[0]);
    for k in 0..p.headings {
        let h = heading0 + core::f64::consts::TAU * k as f64 / p.headings as f64;
        let creep = (prm.creep_fraction > 0.0).then_some(prm.creep_fraction);
        for f in p.speed_fractions.into_iter().chain(creep) {
            consider([p.cruise_m_s * f * h.cos(), p.cruise_m_s * f * h.sin()]);
        }
    }
    let a = track(p, best.0, v, p.height_m);
    [a[0], a[1], vertical_hold(v[2])]
}

/// The map planner as a controller: the core pipeline makes the policy input from the
/// emulated Mid-360's packets (its policy's own command is not used) and the planner flies
/// on it; ticks without a complete, fresh input fly the pipeline's safe fallback.
pub struct MapExpert<E: FlowEstimator> {
    prm: MapPlannerParams,
    eyes: PolicyController<E>,
}

impl<E: FlowEstimator> MapExpert<E> {
    /// A map planner seeing through `eyes`.
    pub fn new(prm: MapPlannerParams, eyes: PolicyController<E>) -> Self {
        MapExpert { prm, eyes }
    }
}

impl<E: FlowEstimator> Controller for MapExpert<E> {
    fn name(&self) -> String {
        "map-expert".into()
    }

    fn needs_lidar(&self) -> bool {
        true
    }

    fn reset(&mut self) {
        self.eyes.reset();
    }

    fn act(&mut self, obs: &Observation<'_>) -> [f64; 3] {
        let fallback = self.eyes.act(obs);
        if self.eyes.last_flags() & FLAG_POLICY_COMMAND == 0 {
            return fallback;
        }
        let p = self.eyes.pipeline();
        let a = plan(&self.prm, obs.vehicle, p.lidar(), p.state_input());
        self.eyes.commanded(a);
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A policy input with one return at range `d` in sector `i`, row 0, and azimuth flow
    /// `flow_px` (frame pixels over the pair spacing) there.
    fn input(i: usize, d: f32, flow_px: f32) -> Lidar {
        let mut l: Lidar = [[[0.0; MAP_H]; MAP_W]; 3];
        l[0][i][0] = (D_MAX_M - d) / D_MAX_M;
        l[2][i][0] = flow_px / FLOW_SCALE_AZ;
        l
    }

    fn state(goal: [f32; 2], v: [f32; 2]) -> [f32; STATE_LEN] {
        [goal[0], goal[1], 0.0, v[0] / 5.0, v[1] / 5.0, 0.0, 0.0, 0.0, 0.0]
    }

    #[test]
    fn a_static_return_is_a_static_disc_where_it_was_seen() {
        let prm = MapPlannerParams::default();
        // Sector 9 is centred on 95 degrees; the drone flies along +y at 3 m/s, so a static
        // point there streams backwards at -(v x r)/rho: about -0.3 rad/s at 5 m.
        let v = [0.0, 3.0];
        let theta = 95f64.to_radians();
        let omega = -(theta.cos() * v[1]) / 5.0;
        let px = omega / (core::f64::consts::TAU / 96.0 * 2.0);
        let l = input(9, 5.0, px as f32);
        let d = discs(&prm, &l, v);
        assert_eq!(d.len(), 1);
        let rho = 5.0 * row_elevation(0).cos();
        assert!((d[0].pos[0] - rho * theta.cos()).abs() < 1e-4, "{:?}", d[0]);
        assert!((d[0].pos[1] - rho * theta.sin()).abs() < 1e-4);
        assert!(d[0].vel[0].hypot(d[0].vel[1]) < 0.05, "static: {:?}", d[0]);
        assert!(!d[0].moving);
        // The same return with no flow while the drone moves is an obstacle keeping pace.
        let d = discs(&prm, &input(9, 5.0, 0.0), [3.0, 0.0]);
        assert!(d[0].moving, "{:?}", d[0]);
    }

    #[test]
    fn it_flies_to_the_goal_in_the_open_and_around_what_is_ahead() {
        let prm = MapPlannerParams::default();
        let veh = VehicleParams::default();
        let empty: Lidar = [[[0.0; MAP_H]; MAP_W]; 3];
        // Goal along +y, hovering: it accelerates towards the goal.
        let a = plan(&prm, &veh, &empty, &state([0.0, 1.0], [0.0, 0.0]));
        assert!(a[1] > 4.0 && a[0].abs() < 0.5, "{a:?}");
        // Flying along +y at 3 m/s with a column straight ahead at 2.5 m (sectors 8 and 9
        // meet at 90 degrees): it turns off the line, and it does not accelerate into it.
        let mut l = input(8, 2.5, 0.0);
        l[0][9][0] = l[0][8][0];
        let px = |theta: f64| -(theta.cos() * 3.0) / 2.5 / (core::f64::consts::TAU / 96.0 * 2.0);
        l[2][8][0] = (px(85f64.to_radians()) / 0.6) as f32;
        l[2][9][0] = (px(95f64.to_radians()) / 0.6) as f32;
        let a = plan(&prm, &veh, &l, &state([0.0, 1.0], [0.0, 3.0]));
        assert!(a[0].abs() > 2.0, "it steers aside: {a:?}");
        assert!(a[1] < 0.5, "it does not speed up into the column: {a:?}");
        // Hovering in a half ring 1.6 m ahead (0 to 180 degrees): every fan member of the
        // expert's speeds collides within its 2 s rollout, and it holds; the creep and the
        // rollouts that stop after 0.5 s let it edge forward.
        let mut l: Lidar = [[[0.0; MAP_H]; MAP_W]; 3];
        for i in 0..18 {
            l[0][i][0] = (D_MAX_M - 1.6) / D_MAX_M;
        }
        let hover = state([0.0, 1.0], [0.0, 0.0]);
        let held = MapPlannerParams { creep_fraction: 0.0, stop_after_s: 0.0, ..prm };
        let a = plan(&held, &veh, &l, &hover);
        assert!(a[1] <= 0.0, "without them it does not go on: {a:?}");
        let a = plan(&prm, &veh, &l, &hover);
        assert!(a[1] > 0.3, "it edges on: {a:?}");
        // Bad input: a NaN velocity gets a hover command, not a NaN.
        let a = plan(&prm, &veh, &empty, &state([0.0, 1.0], [f32::NAN, 0.0]));
        assert!(a.iter().all(|x| x.is_finite()), "{a:?}");
    }
}
