//! The vehicle: an acceleration-tracking point-mass quadrotor.
//!
//! State: position `p`, velocity `v` and the acceleration the thrust actually produces net of
//! gravity, `a`. Each step:
//!
//! 1. the command is saturated to what the rotors can do: `f = a_cmd + g z` (thrust per unit
//!    mass) keeps `|f| <= max_thrust_m_s2`, `f_z >= min_thrust_m_s2` and a tilt of at most
//!    `tilt_max_deg`;
//! 2. `a` follows it with a first-order lag per axis, discretised exactly
//!    (`alpha = 1 - exp(-dt / tau)`); the feasible set is convex, so `a` stays feasible;
//! 3. `v' = a - drag v + w`, with `w` an Ornstein-Uhlenbeck disturbance, integrated
//!    semi-implicitly (velocity first, then position).
//!
//! The attitude is derived from the thrust direction and the fixed yaw, so the body-mounted
//! LiDAR sees the vehicle tilt ([`Vehicle::attitude`]).
//!
//! Defaults and why ([`VehicleParams::default`]):
//! - `tau_xy = 0.12 s`: the horizontal response of P2M's Lee attitude loop (natural frequency
//!   10 rad/s, damping 0.71: an equivalent lag of about 2 zeta / w_n = 0.14 s) and of PX4's
//!   acceleration setpoints;
//! - `tau_z = 0.04 s`: collective thrust follows the rotor lag alone (P2M's rotor blend 0.43
//!   per 0.02 s step, tau about 0.036 s);
//! - `drag = 0.2 /s`: the Hummingbird model's drag coefficient (P2M's release builds it as
//!   zero; a real airframe has some);
//! - `max_thrust_m_s2 = 33.5`: 24 N of thrust on 0.716 kg;
//! - `min_thrust_m_s2 = 1.0`: rotors keep spinning; `tilt_max_deg = 45`: PX4's default
//!   `MPC_TILTMAX_AIR`;
//! - no disturbance and no estimate noise unless the scenario asks for them.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// Gravity, m/s^2.
pub const G_M_S2: f64 = 9.81;

/// Vehicle parameters (the scenario's `[vehicle]` table).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleParams {
    /// Horizontal acceleration lag, s.
    pub tau_xy: f64,
    /// Vertical acceleration lag, s.
    pub tau_z: f64,
    /// Linear drag, 1/s.
    pub drag: f64,
    /// Largest thrust per unit mass, m/s^2.
    pub max_thrust_m_s2: f64,
    /// Smallest thrust per unit mass, m/s^2.
    pub min_thrust_m_s2: f64,
    /// Largest tilt, degrees.
    pub tilt_max_deg: f64,
    /// Fixed yaw, degrees (0: body x along world x).
    pub yaw_deg: f64,
    /// Standard deviation of the Ornstein-Uhlenbeck acceleration disturbance, m/s^2.
    pub disturbance_m_s2: f64,
    /// Its correlation time, s.
    pub disturbance_tau: f64,
    /// Standard deviation of the position estimate's noise, m.
    pub noise_position_m: f64,
    /// Standard deviation of the velocity estimate's noise, m/s.
    pub noise_velocity_m_s: f64,
}

impl Default for VehicleParams {
    fn default() -> Self {
        VehicleParams {
            tau_xy: 0.12,
            tau_z: 0.04,
            drag: 0.2,
            max_thrust_m_s2: 33.5,
            min_thrust_m_s2: 1.0,
            tilt_max_deg: 45.0,
            yaw_deg: 0.0,
            disturbance_m_s2: 0.0,
            disturbance_tau: 1.0,
            noise_position_m: 0.0,
            noise_velocity_m_s: 0.0,
        }
    }
}

impl VehicleParams {
    /// Names the first parameter out of range.
    pub fn check(&self) -> Result<(), String> {
        let pos = [
            ("tau_xy", self.tau_xy),
            ("tau_z", self.tau_z),
            ("max_thrust_m_s2", self.max_thrust_m_s2),
            ("disturbance_tau", self.disturbance_tau),
        ];
        for (k, v) in pos {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("vehicle.{k}: must be positive, got {v}"));
            }
        }
        let nonneg = [
            ("drag", self.drag),
            ("min_thrust_m_s2", self.min_thrust_m_s2),
            ("disturbance_m_s2", self.disturbance_m_s2),
            ("noise_position_m", self.noise_position_m),
            ("noise_velocity_m_s", self.noise_velocity_m_s),
        ];
        for (k, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("vehicle.{k}: must be zero or positive, got {v}"));
            }
        }
        if !(self.tilt_max_deg > 0.0 && self.tilt_max_deg < 90.0) {
            return Err(format!(
                "vehicle.tilt_max_deg: must be in (0, 90), got {}",
                self.tilt_max_deg
            ));
        }
        if self.min_thrust_m_s2 >= G_M_S2 || self.max_thrust_m_s2 <= G_M_S2 {
            return Err("vehicle: thrust limits must bracket gravity".into());
        }
        if !self.yaw_deg.is_finite() {
            return Err("vehicle.yaw_deg: must be finite".into());
        }
        Ok(())
    }

    /// `a_cmd` (net of gravity) projected onto what the rotors can produce.
    pub fn saturate(&self, a_cmd: [f64; 3]) -> [f64; 3] {
        if !a_cmd.iter().all(|x| x.is_finite()) {
            return [0.0; 3];
        }
        let mut f = Vector3::new(a_cmd[0], a_cmd[1], a_cmd[2] + G_M_S2);
        f.z = f.z.max(self.min_thrust_m_s2);
        let h = f.x.hypot(f.y);
        let h_max = f.z * self.tilt_max_deg.to_radians().tan();
        if h > h_max {
            f.x *= h_max / h;
            f.y *= h_max / h;
        }
        let n = f.norm();
        if n > self.max_thrust_m_s2 {
            f *= self.max_thrust_m_s2 / n;
        }
        [f.x, f.y, f.z - G_M_S2]
    }
}

/// The true vehicle state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Vehicle {
    /// Position, m (world, z up).
    pub p: [f64; 3],
    /// Velocity, m/s.
    pub v: [f64; 3],
    /// Acceleration produced by the thrust net of gravity, m/s^2.
    pub a: [f64; 3],
    /// The disturbance's current value, m/s^2.
    pub w: [f64; 3],
}

impl Vehicle {
    /// At rest at `p`, hovering.
    pub fn at(p: [f64; 3]) -> Self {
        Vehicle { p, v: [0.0; 3], a: [0.0; 3], w: [0.0; 3] }
    }

    /// One step of `dt` seconds under the command `a_cmd` (m/s^2, world, net of gravity).
    pub fn step(&mut self, prm: &VehicleParams, a_cmd: [f64; 3], dt: f64, rng: &mut ChaCha8Rng) {
        let target = prm.saturate(a_cmd);
        let ax = 1.0 - (-dt / prm.tau_xy).exp();
        let az = 1.0 - (-dt / prm.tau_z).exp();
        for k in 0..3 {
            let alpha = if k == 2 { az } else { ax };
            self.a[k] += alpha * (target[k] - self.a[k]);
        }
        if prm.disturbance_m_s2 > 0.0 {
            let decay = (-dt / prm.disturbance_tau).exp();
            let kick = prm.disturbance_m_s2 * (1.0 - decay * decay).sqrt();
            for k in 0..3 {
                let n: f64 = rng.sample(StandardNormal);
                self.w[k] = decay * self.w[k] + kick * n;
            }
        }
        for k in 0..3 {
            self.v[k] += dt * (self.a[k] - prm.drag * self.v[k] + self.w[k]);
            self.p[k] += dt * self.v[k];
        }
    }

    /// Body-to-world attitude (w, x, y, z) from the thrust direction and the fixed yaw.
    pub fn attitude(&self, prm: &VehicleParams) -> [f64; 4] {
        let b3 = Vector3::new(self.a[0], self.a[1], self.a[2] + G_M_S2).normalize();
        let yaw = prm.yaw_deg.to_radians();
        let xc = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
        let b2 = b3.cross(&xc).normalize();
        let b1 = b2.cross(&b3);
        let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[b1, b2, b3]));
        let q = UnitQuaternion::from_rotation_matrix(&r);
        [q.w, q.i, q.j, q.k]
    }

    /// The state estimate a controller sees: position and velocity with the parameters'
    /// noise.
    pub fn estimate(&self, prm: &VehicleParams, rng: &mut ChaCha8Rng) -> ([f64; 3], [f64; 3]) {
        let mut p = self.p;
        let mut v = self.v;
        if prm.noise_position_m > 0.0 || prm.noise_velocity_m_s > 0.0 {
            for k in 0..3 {
                let n: f64 = rng.sample(StandardNormal);
                let m: f64 = rng.sample(StandardNormal);
                p[k] += prm.noise_position_m * n;
                v[k] += prm.noise_velocity_m_s * m;
            }
        }
        (p, v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn lag_reaches_63_percent_after_one_time_constant() {
        let prm = VehicleParams { drag: 0.0, ..VehicleParams::default() };
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut v = Vehicle::at([0.0, 0.0, 2.0]);
        for _ in 0..6 {
            v.step(&prm, [1.0, 0.0, 0.0], 0.02, &mut rng);
        }
        // 6 steps = 0.12 s = tau_xy.
        assert!((v.a[0] - (1.0 - (-1.0f64).exp())).abs() < 1e-12, "{}", v.a[0]);
    }

    #[test]
    fn saturation_keeps_tilt_and_thrust() {
        let prm = VehicleParams::default();
        let a = prm.saturate([30.0, 0.0, 0.0]);
        assert!((a[0] - G_M_S2).abs() < 1e-9, "45 degrees at hover thrust: {a:?}");
        let a = prm.saturate([0.0, 0.0, -30.0]);
        assert!((a[2] - (1.0 - G_M_S2)).abs() < 1e-12);
        let a = prm.saturate([0.0, 0.0, 40.0]);
        assert!((a[2] + G_M_S2 - 33.5).abs() < 1e-9);
        assert_eq!(prm.saturate([f64::NAN, 0.0, 0.0]), [0.0; 3]);
    }

    #[test]
    fn attitude_tilts_towards_the_acceleration() {
        let prm = VehicleParams::default();
        let mut v = Vehicle::at([0.0; 3]);
        assert!((v.attitude(&prm)[0] - 1.0).abs() < 1e-12, "level at hover");
        v.a = [G_M_S2, 0.0, 0.0];
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            v.attitude(&prm)[0],
            v.attitude(&prm)[1],
            v.attitude(&prm)[2],
            v.attitude(&prm)[3],
        ));
        let up = q * Vector3::z();
        assert!((up.x - 0.5f64.sqrt()).abs() < 1e-12 && (up.z - 0.5f64.sqrt()).abs() < 1e-12);
        let fwd = q * Vector3::x();
        assert!(fwd.y.abs() < 1e-12, "yaw stays 0");
    }
}
