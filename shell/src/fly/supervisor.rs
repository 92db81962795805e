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
}
