//! The runtime's last word on every command: the core's tick already brakes on stale or bad
//! inputs; the supervisor adds what only the vehicle side knows (the flight mode, the
//! autopilot's heartbeat, the geofence, the goal) and reports every change of reason once,
//! so the pilot hears of it.
//!
//! Pure (no I/O, no clock): the loop feeds it, the tests drive it.

use p2m_core::pipeline::{brake, Command};

/// Why a tick's command is the brake, in the order they are checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Reason {
    /// No heartbeat from the autopilot within the timeout.
    HeartbeatLost,
    /// PX4 was in OFFBOARD and left it (the pilot took over, or a PX4 failsafe).
    LeftOffboard,
    /// Not yet in OFFBOARD: the setpoints stream, PX4 ignores them.
    NotOffboard,
    /// The state estimate is stale.
    StateStale,
    /// The state estimate has bad values.
    StateBad,
    /// No LiDAR points recently.
    LidarStale,
    /// The policy's output was rejected.
    OutputBad,
    /// The pipeline is not configured.
    NotConfigured,
    /// The goal is not finite.
    GoalBad,
    /// Outside the geofence.
    Geofence,
    /// Within the goal radius: hold (latched).
    GoalReached,
}

impl Reason {
    /// Every reason, for counters.
    pub const ALL: [Reason; 11] = [
        Reason::HeartbeatLost,
        Reason::LeftOffboard,
        Reason::NotOffboard,
        Reason::StateStale,
        Reason::StateBad,
        Reason::LidarStale,
        Reason::OutputBad,
        Reason::NotConfigured,
        Reason::GoalBad,
        Reason::Geofence,
        Reason::GoalReached,
    ];

    /// A short name (logs, summary, STATUSTEXT).
    pub fn name(self) -> &'static str {
        match self {
            Reason::HeartbeatLost => "autopilot heartbeat lost",
            Reason::LeftOffboard => "left OFFBOARD",
            Reason::NotOffboard => "not in OFFBOARD",
            Reason::StateStale => "state stale",
            Reason::StateBad => "state invalid",
            Reason::LidarStale => "LiDAR stale",
            Reason::OutputBad => "policy output rejected",
            Reason::NotConfigured => "not configured",
            Reason::GoalBad => "goal invalid",
            Reason::Geofence => "geofence",
            Reason::GoalReached => "goal reached",
        }
    }

    /// Whether the pilot is told (STATUSTEXT): every failsafe; not the normal wait for
    /// OFFBOARD.
    pub fn tells_pilot(self) -> bool {
        self != Reason::NotOffboard
    }
}

/// What the autopilot side says this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleSide {
    /// PX4 is in OFFBOARD.
    pub offboard: bool,
    /// A heartbeat arrived within the timeout.
    pub heartbeat_fresh: bool,
    /// Position, ENU, m (may be stale: the core's status says).
    pub position_m: [f32; 3],
    /// Velocity, ENU, m/s.
    pub velocity_m_s: [f32; 3],
    /// The state's age, us (`i64::MAX` when none yet).
    pub state_age_us: i64,
    /// The LiDAR's age (newest accepted packet), us.
    pub lidar_age_us: i64,
}

/// The supervisor's limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Hold within this distance of the goal, m.
    pub goal_radius_m: f32,
    /// Geofence corners, ENU, m.
    pub fence_min_m: [f32; 3],
    /// Geofence corners, ENU, m.
    pub fence_max_m: [f32; 3],
    /// Stale limits, us.
    pub lidar_stale_us: i64,
    /// Stale limits, us.
    pub state_stale_us: i64,
}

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

/// A change of the braking reason, to log and tell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Change {
    /// The command became the brake for this reason (or the reason changed).
    Braking(Reason),
    /// The policy flies again.
    Resumed,
}

/// The supervisor's state: the latches and the counters.
#[derive(Debug, Clone, Default)]
pub struct Supervisor {
    was_offboard: bool,
    goal_latched: bool,
    /// The last tick's reason (`None` before the first tick).
    current: Option<Option<Reason>>,
    /// Ticks braked, by reason (indexed like [`Reason::ALL`]).
    pub ticks: [u64; 11],
    /// Times each reason began.
    pub events: [u64; 11],
}

fn idx(r: Reason) -> usize {
    Reason::ALL.iter().position(|&x| x == r).unwrap_or(0)
}

impl Supervisor {
    /// The command to send for this tick, its braking reason, and a change to report.
    pub fn decide(
        &mut self,
        core: &Command,
        v: &VehicleSide,
        goal_m: [f32; 3],
        lim: &Limits,
    ) -> ([f32; 3], Option<Reason>, Option<Change>) {
        let st = &core.status;
        let p = v.position_m;
        let inside = (0..3).all(|i| p[i] >= lim.fence_min_m[i] && p[i] <= lim.fence_max_m[i]);
        let d2: f32 = (0..3).map(|i| (goal_m[i] - p[i]) * (goal_m[i] - p[i])).sum();
        let fresh_state = !st.state_stale && !st.state_bad && v.state_age_us <= lim.state_stale_us;
        if v.offboard && fresh_state && d2 <= lim.goal_radius_m * lim.goal_radius_m {
            self.goal_latched = true;
        }
        let reason = if !v.heartbeat_fresh {
            Some(Reason::HeartbeatLost)
        } else if !v.offboard {
            Some(if self.was_offboard { Reason::LeftOffboard } else { Reason::NotOffboard })
        } else if st.state_stale || v.state_age_us > lim.state_stale_us {
            Some(Reason::StateStale)
        } else if st.state_bad {
            Some(Reason::StateBad)
        } else if st.lidar_stale || v.lidar_age_us > lim.lidar_stale_us {
            Some(Reason::LidarStale)
        } else if st.output_bad {
            Some(Reason::OutputBad)
        } else if st.not_configured {
            Some(Reason::NotConfigured)
        } else if st.goal_bad {
            Some(Reason::GoalBad)
        } else if !inside {
            Some(Reason::Geofence)
        } else if self.goal_latched {
            Some(Reason::GoalReached)
        } else if !st.policy_command {
            Some(Reason::OutputBad)
        } else {
            None
        };
        if v.offboard {
            self.was_offboard = true;
        } else if reason == Some(Reason::LeftOffboard) {
            // Re-entering OFFBOARD is the pilot's choice: the policy then flies again.
            self.was_offboard = true;
        }
        let change = (Some(reason) != self.current).then_some(match reason {
            Some(r) => Change::Braking(r),
            None => Change::Resumed,
        });
        if let Some(Change::Braking(r)) = change {
            self.events[idx(r)] += 1;
        }
        self.current = Some(reason);
        match reason {
            None => (core.accel_m_s2, None, change),
            Some(r) => {
                self.ticks[idx(r)] += 1;
                (brake(&v.velocity_m_s), Some(r), change)
            }
        }
    }

    /// Counters by reason name (events, ticks), reasons that never happened left out.
    pub fn summary(&self) -> Vec<(&'static str, u64, u64)> {
        Reason::ALL
            .iter()
            .enumerate()
            .filter(|(i, _)| self.events[*i] > 0)
            .map(|(i, r)| (r.name(), self.events[i], self.ticks[i]))
            .collect()
    }
}

/// A timed sample: microseconds, value.
pub type Sample<T> = (i64, T);

/// A short history of the vehicle state for deskewing: each point batch takes the pose at
/// its capture time.
#[derive(Debug, Clone)]
pub struct History<const N: usize, T: Copy> {
    buf: [(i64, T); N],
    len: usize,
    head: usize,
}

impl<const N: usize, T: Copy + Default> Default for History<N, T> {
    fn default() -> Self {
        History { buf: [(i64::MIN, T::default()); N], len: 0, head: 0 }
    }
}

impl<const N: usize, T: Copy> History<N, T> {
    /// Adds a sample (ignored unless newer than the newest).
    pub fn push(&mut self, t: i64, v: T) {
        if self.newest().is_some_and(|(tn, _)| t <= tn) {
            return;
        }
        self.buf[self.head] = (t, v);
        self.head = (self.head + 1) % N;
        self.len = (self.len + 1).min(N);
    }

    /// The newest sample.
    pub fn newest(&self) -> Option<(i64, T)> {
        (self.len > 0).then(|| self.buf[(self.head + N - 1) % N])
    }

    /// The two samples around `t` and the weight of the second, clamped to the range held.
    pub fn around(&self, t: i64) -> Option<(Sample<T>, Sample<T>, f32)> {
        if self.len == 0 {
            return None;
        }
        let at = |k: usize| self.buf[(self.head + N - self.len + k) % N];
        let (first, last) = (at(0), at(self.len - 1));
        if t <= first.0 {
            return Some((first, first, 0.0));
        }
        if t >= last.0 {
            return Some((last, last, 0.0));
        }
        for k in 1..self.len {
            let (a, b) = (at(k - 1), at(k));
            if t <= b.0 {
                let s = (t - a.0) as f32 / (b.0 - a.0).max(1) as f32;
                return Some((a, b, s));
            }
        }
        Some((last, last, 0.0))
    }
}

/// Position at `t`, linear between samples.
pub fn position_at<const N: usize>(h: &History<N, [f32; 3]>, t: i64) -> Option<[f32; 3]> {
    let ((_, a), (_, b), s) = h.around(t)?;
    Some(core::array::from_fn(|i| a[i] + s * (b[i] - a[i])))
}

/// Attitude at `t`, normalised linear interpolation (w, x, y, z).
pub fn attitude_at<const N: usize>(h: &History<N, [f32; 4]>, t: i64) -> Option<[f32; 4]> {
    let ((_, a), (_, b), s) = h.around(t)?;
    let dot: f32 = (0..4).map(|i| a[i] * b[i]).sum();
    let sign = if dot < 0.0 { -1.0 } else { 1.0 };
    let q: [f32; 4] = core::array::from_fn(|i| a[i] * (1.0 - s) + sign * b[i] * s);
    let n = q.iter().map(|x| x * x).sum::<f32>().sqrt();
    (n > 0.0).then(|| q.map(|x| x / n))
}

#[cfg(test)]
mod tests {
    use super::*;
    use p2m_core::pipeline::TickStatus;

    fn policy(a: [f32; 3]) -> Command {
        Command { accel_m_s2: a, status: TickStatus { policy_command: true, ..Default::default() } }
    }

    fn side() -> VehicleSide {
        VehicleSide {
            offboard: true,
            heartbeat_fresh: true,
            position_m: [0.0, 0.0, 2.0],
            velocity_m_s: [2.0, 0.0, 0.0],
            state_age_us: 10_000,
            lidar_age_us: 10_000,
        }
    }

    const LIM: Limits = Limits {
        goal_radius_m: 1.0,
        fence_min_m: [-10.0, -10.0, 0.5],
        fence_max_m: [10.0, 10.0, 4.0],
        lidar_stale_us: 100_000,
        state_stale_us: 100_000,
    };
    const GOAL: [f32; 3] = [8.0, 0.0, 2.0];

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

    #[test]
    fn passes_the_policy_and_brakes_at_once_on_every_failsafe() {
        let mut s = Supervisor::default();
        let (a, r, ch) = s.decide(&policy([1.0, 0.5, 0.0]), &side(), GOAL, &LIM);
        assert_eq!((a, r, ch), ([1.0, 0.5, 0.0], None, Some(Change::Resumed)));
        let brake = [-4.0, 0.0, 0.0]; // -2 v
        let cases: [(VehicleSide, Reason); 5] = [
            (VehicleSide { heartbeat_fresh: false, ..side() }, Reason::HeartbeatLost),
            (VehicleSide { offboard: false, ..side() }, Reason::LeftOffboard),
            (VehicleSide { state_age_us: 150_000, ..side() }, Reason::StateStale),
            (VehicleSide { lidar_age_us: 150_000, ..side() }, Reason::LidarStale),
            (VehicleSide { position_m: [0.0, 11.0, 2.0], ..side() }, Reason::Geofence),
        ];
        for (v, want) in cases {
            let (a, r, ch) = s.decide(&policy([1.0, 0.5, 0.0]), &v, GOAL, &LIM);
            assert_eq!((a, r, ch), (brake, Some(want), Some(Change::Braking(want))), "{want:?}");
            let (a, _, ch) = s.decide(&policy([1.0, 0.5, 0.0]), &side(), GOAL, &LIM);
            assert_eq!((a, ch), ([1.0, 0.5, 0.0], Some(Change::Resumed)), "after {want:?}");
        }
        // The core's own brake is kept, with its reason.
        let mut core = policy([0.0; 3]);
        core.status = TickStatus { lidar_stale: true, ..Default::default() };
        assert_eq!(s.decide(&core, &side(), GOAL, &LIM).1, Some(Reason::LidarStale));
        assert_eq!(s.summary().iter().map(|x| x.1).sum::<u64>(), 6);
    }

    #[test]
    fn waits_for_offboard_quietly_and_latches_the_goal() {
        let mut s = Supervisor::default();
        let v = VehicleSide { offboard: false, ..side() };
        let (_, r, _) = s.decide(&policy([1.0; 3]), &v, GOAL, &LIM);
        assert_eq!(r, Some(Reason::NotOffboard));
        assert!(!Reason::NotOffboard.tells_pilot() && Reason::LeftOffboard.tells_pilot());
        let near = VehicleSide { position_m: [7.5, 0.0, 2.0], ..side() };
        assert_eq!(s.decide(&policy([1.0; 3]), &near, GOAL, &LIM).1, Some(Reason::GoalReached));
        // Latched: drifting out of the radius keeps holding.
        assert_eq!(s.decide(&policy([1.0; 3]), &side(), GOAL, &LIM).1, Some(Reason::GoalReached));
    }

    #[test]
    fn history_interpolates_and_clamps() {
        let mut h: History<4, [f32; 3]> = History::default();
        assert!(position_at(&h, 0).is_none());
        for (t, x) in [(0, 0.0), (10, 1.0), (20, 2.0), (30, 3.0), (40, 4.0)] {
            h.push(t, [x, 0.0, 0.0]);
        }
        h.push(35, [9.0; 3]); // older than the newest: ignored
        assert_eq!(position_at(&h, 15).unwrap()[0], 1.5);
        assert_eq!(position_at(&h, 0).unwrap()[0], 1.0, "the oldest kept (4 slots)");
        assert_eq!(position_at(&h, 99).unwrap()[0], 4.0);
        let mut q: History<4, [f32; 4]> = History::default();
        q.push(0, [1.0, 0.0, 0.0, 0.0]);
        q.push(10, [0.0, 0.0, 0.0, -1.0]); // 180 deg, sign-flipped: the short way
        let m = attitude_at(&q, 5).unwrap();
        assert!(((m[0] * m[0] + m[3] * m[3]) - 1.0).abs() < 1e-6 && m[0] > 0.0, "{m:?}");
    }
}
