//! Dead reckoning of the velocity the brake uses while the state is stale.

/// How the vehicle answers an acceleration setpoint, for dead reckoning while the state is
/// stale: the achieved acceleration follows the setpoint with a first-order lag per axis
/// (exact discretisation, `alpha = 1 - exp(-dt / tau)`), and the velocity integrates it
/// less linear drag. The defaults are the simulator's vehicle (`p2m_sim::vehicle`); fit them
/// to an airframe from a flight log (`[flight] response_tau_xy_s`, ...).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Response {
    /// Horizontal lag, s.
    pub tau_xy_s: f32,
    /// Vertical lag, s.
    pub tau_z_s: f32,
    /// Linear drag, 1/s.
    pub drag_per_s: f32,
}

impl Default for Response {
    fn default() -> Self {
        Response { tau_xy_s: 0.12, tau_z_s: 0.04, drag_per_s: 0.2 }
    }
}

/// The velocity the brake uses: the state's velocity while it is fresh, and while it is
/// stale the last fresh one advanced through [`Response`] by the setpoints sent since. The
/// achieved acceleration is tracked on every tick, fresh or not, so a fault in the middle
/// of a hard acceleration carries that acceleration's lag into the estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeadReckoning {
    response: Response,
    v: [f32; 3],
    a: [f32; 3],
}

impl DeadReckoning {
    /// Nothing known yet: the velocity is NaN (the brake on it is hover) until the first
    /// fresh state.
    pub fn new(response: Response) -> Self {
        DeadReckoning { response, v: [f32::NAN; 3], a: [0.0; 3] }
    }

    /// One tick of `dt_s`: the setpoint `sent` on the previous tick has acted for `dt_s`;
    /// `fresh` is the state's velocity when it is fresh and finite. Returns the velocity
    /// to brake on.
    pub fn tick(&mut self, sent: [f32; 3], dt_s: f32, fresh: Option<[f32; 3]>) -> [f32; 3] {
        let r = &self.response;
        for k in 0..3 {
            let tau = if k == 2 { r.tau_z_s } else { r.tau_xy_s };
            let alpha = 1.0 - (-dt_s / tau).exp();
            let s = if sent[k].is_finite() { sent[k] } else { 0.0 };
            self.a[k] += alpha * (s - self.a[k]);
        }
        match fresh {
            Some(v) => self.v = v,
            None => {
                for k in 0..3 {
                    self.v[k] += dt_s * (self.a[k] - r.drag_per_s * self.v[k]);
                }
            }
        }
        self.v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use p2m_core::pipeline::brake;

    #[test]
    fn dead_reckoning_follows_the_simulators_vehicle_through_a_hard_acceleration() {
        use p2m_sim::vehicle::{Vehicle, VehicleParams};
        use rand::SeedableRng;
        let prm = VehicleParams::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut veh = Vehicle::at([0.0, 0.0, 2.0]);
        let mut dr = DeadReckoning::new(Response::default());
        let dt = 0.02;
        // Accelerate hard for 1 s with the state fresh, then lose it for 0.5 s while the
        // brake of the reckoned velocity is sent.
        let mut sent = [0.0f32; 3];
        let mut worst = 0.0f32;
        let mut naive = veh.v.map(|x| x as f32);
        for k in 0..75 {
            veh.step(&prm, sent.map(f64::from), dt, &mut rng);
            let truth = veh.v.map(|x| x as f32);
            let fresh = (k < 50).then_some(truth);
            let v = dr.tick(sent, dt as f32, fresh);
            if k < 50 {
                naive = truth;
            } else {
                naive = core::array::from_fn(|i| naive[i] + sent[i] * dt as f32);
                worst = worst.max((0..3).map(|i| (v[i] - truth[i]).abs()).fold(0.0, f32::max));
            }
            sent = if k < 49 { [4.0, -3.0, 1.0] } else { brake(&v) };
        }
        assert!(worst < 1e-3, "reckoned velocity within 1e-3 m/s of the vehicle's: {worst}");
        let truth = veh.v.map(|x| x as f32);
        let off = (0..3).map(|i| (naive[i] - truth[i]).abs()).fold(0.0, f32::max);
        assert!(off > 0.3, "ignoring the lag would be off by {off} m/s");
    }

    #[test]
    fn dead_reckoning_is_nan_until_a_fresh_state_and_ignores_a_nan_setpoint() {
        let mut dr = DeadReckoning::new(Response::default());
        assert!(dr.tick([1.0; 3], 0.02, None).iter().all(|v| v.is_nan()));
        assert_eq!(brake(&[f32::NAN; 3]), [0.0; 3], "the brake on it is hover");
        assert_eq!(dr.tick([1.0; 3], 0.02, Some([2.0, 0.0, 0.0])), [2.0, 0.0, 0.0]);
        let v = dr.tick([f32::NAN, 0.0, 0.0], 0.02, None);
        assert!(v.iter().all(|x| x.is_finite()), "{v:?}");
    }
}
