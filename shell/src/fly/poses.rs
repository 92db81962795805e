//! The vehicle state's short history, and the pose of every point batch at its capture
//! time from it (the deskew's input).

use p2m_core::frame::{PointBatch, Pose, Quat};
use p2m_core::pipeline::VehicleState;
use p2m_proto::livox::client::LidarBatch;

use super::step::AutopilotState;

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

/// Pose histories for deskewing (about a second at 50 Hz).
pub type PositionHistory = History<64, [f32; 3]>;
/// Attitude history.
pub type AttitudeHistory = History<64, [f32; 4]>;

/// The autopilot's state as the core's, its samples added to the deskew histories; with no
/// state yet, one the core finds stale and invalid (so it brakes, with zero, velocity being
/// unknown).
pub fn vehicle_state(
    s: &AutopilotState,
    pos: &mut PositionHistory,
    att: &mut AttitudeHistory,
) -> VehicleState {
    if let Some((t, p, _)) = s.position {
        pos.push(t, p);
    }
    if let Some((t, q)) = s.attitude {
        att.push(t, q);
    }
    match (s.position, s.attitude) {
        (Some((tp, p, v)), Some((ta, q))) => VehicleState {
            time_us: tp.min(ta),
            position_m: p,
            velocity_m_s: v,
            attitude: Quat::from_wxyz(q),
        },
        _ => VehicleState {
            time_us: i64::MIN / 2,
            position_m: [0.0; 3],
            velocity_m_s: [f32::NAN; 3],
            attitude: Quat::IDENTITY,
        },
    }
}

/// Gives each pending batch the pose at its capture time; batches that cannot be posed (no
/// state yet) are removed. Returns how many were removed.
pub fn pose_batches(
    pending: &mut Vec<LidarBatch>,
    poses: &mut Vec<Pose>,
    pos: &PositionHistory,
    att: &AttitudeHistory,
) -> u64 {
    poses.clear();
    let before = pending.len();
    pending.retain(|b| match (position_at(pos, b.time_us), attitude_at(att, b.time_us)) {
        (Some(p), Some(q)) => {
            poses.push(Pose { position_m: p, attitude: Quat::from_wxyz(q) });
            true
        }
        _ => false,
    });
    (before - pending.len()) as u64
}

/// The core's view of posed batches.
pub fn core_batches<'a>(pending: &'a [LidarBatch], poses: &[Pose]) -> Vec<PointBatch<'a>> {
    pending
        .iter()
        .zip(poses)
        .map(|(b, pose)| PointBatch { time_us: b.time_us, pose: *pose, points: &b.points[..b.len] })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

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
