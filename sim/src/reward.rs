//! The reward terms and terminations of P2M (spec sections 7 and 8), as plain functions.
//!
//! Distances here are metres; `pooled` is the 36 x 6 min-pooled LiDAR distance map in metres
//! (not the policy's normalised channel).

use crate::world::len2;
use p2m_core::dims::{D_MAX_M, MAP_H, MAP_W};
use serde::Serialize;
use std::f64::consts::FRAC_PI_2;

/// Reference speed, m/s.
pub const V_REF: f64 = 5.0;
/// Reference acceleration, m/s^2.
pub const A_REF: f64 = 10.0;
/// Within this distance of the goal the progress and lower-speed terms are cut, m.
pub const NEAR_GOAL_M: f64 = 3.0;
/// The drone's radius in the safety terms, m.
pub const R_D: f64 = 0.3;
/// Threshold below which rays count as close in `r_safety`, m.
pub const D_TH: f64 = 1.0;
/// Dynamic obstacles within this surface distance count in `r_dobs`, m.
pub const DOBS_RADIUS: f64 = 0.75 * D_MAX_M as f64;
/// The floor of the log terms.
pub const LOG_FLOOR: f64 = -5.0;

/// The limiting function
/// `f(s, beta, lo, hi) = ln(exp(-beta (max(lo - s, 0) + max(s - hi, 0))) + 1)`: `ln 2` inside the
/// band, falling off outside.
pub fn limit(s: f64, beta: f64, lo: f64, hi: f64) -> f64 {
    let excess = (lo - s).max(0.0) + (s - hi).max(0.0);
    ((-beta * excess).exp() + 1.0).ln()
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// `r_v`: speed in [3.5, 5] m/s; near the goal only the upper bound.
pub fn r_v(speed: f64, near_goal: bool) -> f64 {
    let lo = if near_goal { f64::NEG_INFINITY } else { 0.7 * V_REF };
    limit(speed, 2.0, lo, V_REF)
}

/// `r_a`: commanded acceleration magnitude within [0, 10] m/s^2.
pub fn r_a(a_cmd: [f64; 3]) -> f64 {
    limit(norm(a_cmd), 5.0, 0.0, A_REF)
}

/// `r_j`: `1 / (1 + |a_t - a_{t-1}|)`.
pub fn r_j(a: [f64; 3], a_prev: [f64; 3]) -> f64 {
    1.0 / (1.0 + norm([a[0] - a_prev[0], a[1] - a_prev[1], a[2] - a_prev[2]]))
}

/// `r_h`: height within 2 +- 0.25 m.
pub fn r_h(z: f64) -> f64 {
    limit(z, 2.0, 1.75, 2.25)
}

/// `r_goal`: `min(v . g_hat, 2) + 10 (exp(d_prev - d) - 1)`, the progress part 0 near the goal.
pub fn r_goal(p: [f64; 3], v: [f64; 3], goal: [f64; 3], d_prev: f64) -> f64 {
    let g = [goal[0] - p[0], goal[1] - p[1], goal[2] - p[2]];
    let d = norm(g);
    let dir = if d > 1e-9 { (v[0] * g[0] + v[1] * g[1] + v[2] * g[2]) / d } else { 0.0 };
    let progress = if d < NEAR_GOAL_M { 0.0 } else { 10.0 * ((d_prev - d).exp() - 1.0) };
    dir.min(0.4 * V_REF) + progress
}

/// `r_safety` on the pooled map: clearances `(d - 0.3)+`; the mean of those within 1 m if
/// any, else the minimum; `max(ln, -5)`.
pub fn r_safety(pooled: &[[f32; MAP_H]; MAP_W]) -> f64 {
    let (mut sum, mut n, mut min) = (0.0, 0u32, f64::INFINITY);
    for col in pooled {
        for &d in col {
            let c = (f64::from(d) - R_D).max(0.0);
            if c <= D_TH {
                sum += c;
                n += 1;
            }
            min = min.min(c);
        }
    }
    let ds = if n > 0 { sum / f64::from(n) } else { min };
    ds.ln().max(LOG_FLOOR)
}

/// Which way `theta` of `r_dobs` is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub enum DobsConvention {
    /// The paper: the angle between (p - p_obs) and (v_obs - v); small for approaching
    /// obstacles.
    #[default]
    Paper,
    /// The authors' release: (p_obs - p) instead, small for receding obstacles (kept for an
    /// ablation only).
    Release,
}

/// A dynamic obstacle as `r_dobs` sees it (horizontal plane).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MovingDisc {
    /// Centre, m.
    pub pos: [f64; 2],
    /// Velocity, m/s.
    pub vel: [f64; 2],
    /// Radius, m.
    pub radius: f64,
}

/// The threat factor `k` of one obstacle: `1 + k_v k_theta k_d` when `theta` is in
/// `[0, pi/2)`, else 1 (also 1 when the relative velocity is zero).
pub fn dobs_k(p: [f64; 2], v: [f64; 2], o: &MovingDisc, conv: DobsConvention) -> f64 {
    let rel_v = [o.vel[0] - v[0], o.vel[1] - v[1]];
    let kv = len2(rel_v[0], rel_v[1]);
    let line = match conv {
        DobsConvention::Paper => [p[0] - o.pos[0], p[1] - o.pos[1]],
        DobsConvention::Release => [o.pos[0] - p[0], o.pos[1] - p[1]],
    };
    let ln = len2(line[0], line[1]);
    if kv < 1e-12 || ln < 1e-12 {
        return 1.0;
    }
    let cos = ((line[0] * rel_v[0] + line[1] * rel_v[1]) / (ln * kv)).clamp(-1.0, 1.0);
    let theta = cos.acos();
    if theta >= FRAC_PI_2 {
        return 1.0;
    }
    let k_theta = 1.0 - 2.0 * theta / std::f64::consts::PI;
    // Distance from the drone to the line through the obstacle along the relative velocity.
    let w = [p[0] - o.pos[0], p[1] - o.pos[1]];
    let d_v = (w[0] * rel_v[1] - w[1] * rel_v[0]).abs() / kv;
    let k_d = (1.0 / (1.0 + d_v)).exp();
    1.0 + kv * k_theta * k_d
}

/// `r_dobs` with its per-episode running maximum.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dobs {
    /// The convention for theta.
    pub convention: DobsConvention,
    running_max: f64,
}

impl Dobs {
    /// At episode start: the running maximum is 0 until a value is seen.
    pub fn new(convention: DobsConvention) -> Self {
        Dobs { convention, running_max: 0.0 }
    }

    /// The running maximum so far.
    pub fn running_max(&self) -> f64 {
        self.running_max
    }

    /// This tick's `r_dobs` at drone position `p` and velocity `v` (horizontal).
    pub fn reward(
        &mut self,
        p: [f64; 2],
        v: [f64; 2],
        obstacles: impl IntoIterator<Item = MovingDisc>,
    ) -> f64 {
        let (mut sum, mut m) = (0.0, 0u32);
        for o in obstacles {
            let d = len2(p[0] - o.pos[0], p[1] - o.pos[1]) - o.radius;
            if d > DOBS_RADIUS {
                continue;
            }
            let k = dobs_k(p, v, &o, self.convention);
            sum += ((d - R_D).max(0.0) / k).ln().max(LOG_FLOOR);
            m += 1;
        }
        if m == 0 {
            return self.running_max;
        }
        let r = sum / f64::from(m);
        self.running_max = self.running_max.max(r);
        r
    }
}

/// One tick's reward terms, unweighted; the same shape holds their weights ([`WEIGHTS`]).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Terms {
    /// `r_v`.
    pub v: f64,
    /// `r_a`.
    pub a: f64,
    /// `r_j`.
    pub j: f64,
    /// `r_h`.
    pub h: f64,
    /// `r_goal`.
    pub goal: f64,
    /// `r_safety`.
    pub safety: f64,
    /// `r_dobs`.
    pub dobs: f64,
}

/// The spec's weights.
pub const WEIGHTS: Terms =
    Terms { v: 1.2, a: 0.6, j: 0.2, h: 0.3, goal: 0.8, safety: 1.0, dobs: 0.6 };

impl Terms {
    /// The sum weighted by `w`.
    pub fn total(&self, w: &Terms) -> f64 {
        w.v * self.v
            + w.a * self.a
            + w.j * self.j
            + w.h * self.h
            + w.goal * self.goal
            + w.safety * self.safety
            + w.dobs * self.dobs
    }
}

/// Why an episode ended early.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Termination {
    /// z < 0.5 m.
    TooLow,
    /// z > 3.5 m.
    TooHigh,
    /// More than 8 m from the start-goal line.
    Lateral,
    /// Faster than 6 m/s.
    TooFast,
    /// Commanded more than 15 m/s^2.
    TooHard,
    /// Nearest distance below 0.3 m.
    Collision,
    /// A NaN in the state or the command.
    NotANumber,
}

/// Distance from `p` to the line through `a` and `b` (horizontal).
pub fn lateral(p: [f64; 3], a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = [b[0] - a[0], b[1] - a[1]];
    let n = d[0].hypot(d[1]);
    let w = [p[0] - a[0], p[1] - a[1]];
    if n < 1e-9 {
        return w[0].hypot(w[1]);
    }
    (w[0] * d[1] - w[1] * d[0]).abs() / n
}

/// The spec's terminations, first match in the order of [`Termination`]; `nearest_m` is
/// the collision distance (the pooled LiDAR minimum in training, the true clearance in the
/// benchmark). `limits` = false skips the speed and command limits (the benchmark judges
/// flights, not training shaping).
pub fn termination(
    p: [f64; 3],
    v: [f64; 3],
    a_cmd: [f64; 3],
    start: [f64; 3],
    goal: [f64; 3],
    nearest_m: f64,
    limits: bool,
) -> Option<Termination> {
    if p.iter().chain(&v).chain(&a_cmd).any(|x| !x.is_finite()) || nearest_m.is_nan() {
        return Some(Termination::NotANumber);
    }
    if p[2] < 0.5 {
        return Some(Termination::TooLow);
    }
    if p[2] > 3.5 {
        return Some(Termination::TooHigh);
    }
    if lateral(p, start, goal) > 8.0 {
        return Some(Termination::Lateral);
    }
    if limits && norm(v) > 1.2 * V_REF {
        return Some(Termination::TooFast);
    }
    if limits && norm(a_cmd) > 1.5 * A_REF {
        return Some(Termination::TooHard);
    }
    if nearest_m < R_D {
        return Some(Termination::Collision);
    }
    None
}

/// The 36 x 6 min-pooled distances (m) of a fine grid.
pub fn pooled(fine: &p2m_core::image::FineGrid) -> [[f32; MAP_H]; MAP_W] {
    let mut out = [[D_MAX_M; MAP_H]; MAP_W];
    for i in 0..MAP_W {
        for j in 0..MAP_H {
            let mut m = D_MAX_M;
            for h in 3 * i..3 * i + 3 {
                for v in 3 * j..3 * j + 3 {
                    m = m.min(fine.0[h][v]);
                }
            }
            out[i][j] = m;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const LN2: f64 = std::f64::consts::LN_2;

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-12, "{a} != {b}");
    }

    #[test]
    fn limit_is_ln2_inside_and_falls_outside() {
        close(limit(4.0, 2.0, 3.5, 5.0), LN2);
        // 1 m/s below the band: ln(exp(-2) + 1).
        close(limit(2.5, 2.0, 3.5, 5.0), (1.0 + (-2.0f64).exp()).ln());
        close(limit(6.0, 2.0, 3.5, 5.0), (1.0 + (-2.0f64).exp()).ln());
    }

    #[test]
    fn speed_term_drops_its_lower_bound_near_the_goal() {
        close(r_v(0.0, false), (1.0 + (-7.0f64).exp()).ln());
        close(r_v(0.0, true), LN2);
        close(r_v(6.0, true), (1.0 + (-2.0f64).exp()).ln());
    }

    #[test]
    fn acceleration_jerk_and_height() {
        close(r_a([6.0, 8.0, 0.0]), LN2);
        close(r_a([0.0, 12.0, 0.0]), (1.0 + (-10.0f64).exp()).ln());
        close(r_j([1.0, 2.0, 2.0], [0.0; 3]), 0.25);
        close(r_h(2.0), LN2);
        close(r_h(1.25), (1.0 + (-1.0f64).exp()).ln());
    }

    #[test]
    fn goal_term_direction_capped_and_progress() {
        // 3 m/s straight at a goal 10 m away, 0.06 m closer than last tick.
        let r = r_goal([0.0, 0.0, 2.0], [0.0, 3.0, 0.0], [0.0, 10.0, 2.0], 10.06);
        close(r, 2.0 + 10.0 * (0.06f64.exp() - 1.0));
        // Sideways: no direction credit; receding 0.1 m: a negative progress part.
        let r = r_goal([0.0, 0.0, 2.0], [3.0, 0.0, 0.0], [0.0, 10.0, 2.0], 9.9);
        close(r, 10.0 * ((-0.1f64).exp() - 1.0));
        // Within 3 m: direction only.
        close(r_goal([0.0, 8.0, 2.0], [0.0, 1.0, 0.0], [0.0, 10.0, 2.0], 5.0), 1.0);
    }

    #[test]
    fn safety_mean_of_close_rays_else_minimum() {
        let mut m = [[10.0f32; MAP_H]; MAP_W];
        close(r_safety(&m), (10.0f64 - 0.3).ln());
        m[3][2] = 2.0;
        close(r_safety(&m), (2.0f64 - 0.3).ln());
        m[4][2] = 0.8;
        m[5][2] = 1.2;
        // Close rays: 0.5 and 0.9 -> mean 0.7.
        let e = ((0.8f32 as f64 - 0.3) + (1.2f32 as f64 - 0.3)) / 2.0;
        close(r_safety(&m), e.ln());
        m[6][2] = 0.1;
        let e = ((0.8f32 as f64 - 0.3) + (1.2f32 as f64 - 0.3) + 0.0) / 3.0;
        close(r_safety(&m), e.ln());
        m[4][2] = 0.2;
        m[5][2] = 0.2;
        close(r_safety(&m), LOG_FLOOR);
    }

    #[test]
    fn dobs_geometry_by_hand() {
        // Obstacle 3 m ahead on +y coming at the drone (hovering) at 2 m/s, radius 0.5.
        let o = MovingDisc { pos: [0.0, 3.0], vel: [0.0, -2.0], radius: 0.5 };
        // Head-on: theta = 0, k_theta = 1, d_v = 0, k_d = e: k = 1 + 2 e.
        let k = dobs_k([0.0, 0.0], [0.0, 0.0], &o, DobsConvention::Paper);
        close(k, 1.0 + 2.0 * 1f64.exp());
        // The release's convention sees it as receding: k = 1.
        close(dobs_k([0.0, 0.0], [0.0, 0.0], &o, DobsConvention::Release), 1.0);
        // Passing at 45 degrees: obstacle at (3, 3) moving -x at 2 m/s.
        let o = MovingDisc { pos: [3.0, 3.0], vel: [-2.0, 0.0], radius: 0.5 };
        // p - p_obs = (-3, -3), rel v = (-2, 0): theta = pi/4, k_theta = 1/2;
        // d_v = distance from the origin to the line y = 3: 3; k_d = exp(1/4).
        let k = dobs_k([0.0, 0.0], [0.0, 0.0], &o, DobsConvention::Paper);
        close(k, 1.0 + 2.0 * 0.5 * (0.25f64).exp());
        // The drone's own velocity counts: flying with it at the same velocity, k = 1.
        close(dobs_k([0.0, 0.0], [-2.0, 0.0], &o, DobsConvention::Paper), 1.0);
    }

    #[test]
    fn dobs_mean_running_max_and_reset() {
        let mut d = Dobs::new(DobsConvention::Paper);
        assert_eq!(d.reward([0.0, 0.0], [0.0, 0.0], []), 0.0, "no value seen yet");
        let a = MovingDisc { pos: [0.0, 3.0], vel: [0.0, 0.0], radius: 0.5 };
        let b = MovingDisc { pos: [0.0, -2.0], vel: [0.0, 0.0], radius: 0.5 };
        let far = MovingDisc { pos: [0.0, 9.0], vel: [0.0, 0.0], radius: 0.5 };
        let r = d.reward([0.0, 0.0], [0.0, 0.0], [a, b, far]);
        close(r, ((2.5f64 - 0.3).ln() + (1.5f64 - 0.3).ln()) / 2.0);
        // Nothing in range: the running maximum.
        close(d.reward([0.0, 0.0], [0.0, 0.0], [far]), r);
        let touching = MovingDisc { pos: [0.0, 0.6], vel: [0.0, 0.0], radius: 0.5 };
        close(d.reward([0.0, 0.0], [0.0, 0.0], [touching]), LOG_FLOOR);
        close(d.running_max(), r);
        let d = Dobs::new(DobsConvention::Paper);
        assert_eq!(d.running_max(), 0.0, "a new episode resets it");
    }

    #[test]
    fn terminations_in_order() {
        let s = [0.0, -15.0, 2.0];
        let g = [0.0, 15.0, 2.0];
        let ok = |p, v, a, n| termination(p, v, a, s, g, n, true);
        assert_eq!(ok([0.0, 0.0, 2.0], [0.0; 3], [0.0; 3], 5.0), None);
        assert_eq!(ok([0.0, 0.0, 0.4], [0.0; 3], [0.0; 3], 5.0), Some(Termination::TooLow));
        assert_eq!(ok([0.0, 0.0, 3.6], [0.0; 3], [0.0; 3], 5.0), Some(Termination::TooHigh));
        assert_eq!(ok([8.1, 0.0, 2.0], [0.0; 3], [0.0; 3], 5.0), Some(Termination::Lateral));
        assert_eq!(ok([0.0, 0.0, 2.0], [6.1, 0.0, 0.0], [0.0; 3], 5.0), Some(Termination::TooFast));
        assert_eq!(
            ok([0.0, 0.0, 2.0], [0.0; 3], [15.1, 0.0, 0.0], 5.0),
            Some(Termination::TooHard)
        );
        assert_eq!(ok([0.0, 0.0, 2.0], [0.0; 3], [0.0; 3], 0.29), Some(Termination::Collision));
        assert_eq!(
            ok([f64::NAN, 0.0, 2.0], [0.0; 3], [0.0; 3], 5.0),
            Some(Termination::NotANumber)
        );
        assert_eq!(termination([0.0, 0.0, 2.0], [7.0, 0.0, 0.0], [0.0; 3], s, g, 5.0, false), None);
    }
}
