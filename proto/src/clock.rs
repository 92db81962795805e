//! Maps a remote clock (the Mid-360's device time, PX4's `time_boot_ms`) onto the runtime's
//! monotonic clock.
//!
//! Each message gives one sample `local receive time - remote send time` = offset + the
//! link's delay, and the delay is never negative: the smallest sample over a few seconds is
//! the best estimate of the offset (the packets that were not queued anywhere). Two windows
//! are kept so the estimate follows drift; a sample that disagrees with the estimate by
//! more than [`ClockMap::JUMP_US`] means the remote time base changed (a PTP or GPS sync
//! took over, a reboot) and restarts the estimate.

/// A remote-to-local clock map.
#[derive(Debug, Clone, Copy, Default)]
pub struct ClockMap {
    cur: Option<i64>,
    prev: Option<i64>,
    window_start_us: i64,
    resets: u64,
}

impl ClockMap {
    /// Length of one estimation window, microseconds.
    pub const WINDOW_US: i64 = 2_000_000;
    /// A sample this far from the estimate restarts it, microseconds.
    pub const JUMP_US: i64 = 500_000;

    /// Feeds one sample: the remote send time and the local receive time, microseconds.
    pub fn observe(&mut self, remote_us: i64, local_us: i64) {
        let s = local_us.saturating_sub(remote_us);
        if let Some(est) = self.offset_us() {
            if (s - est).abs() > Self::JUMP_US {
                self.resets += 1;
                *self = ClockMap { resets: self.resets, ..ClockMap::default() };
            }
        }
        if self.cur.is_none() && self.prev.is_none() {
            self.window_start_us = local_us;
        }
        if local_us - self.window_start_us > Self::WINDOW_US {
            self.prev = self.cur;
            self.cur = None;
            self.window_start_us = local_us;
        }
        self.cur = Some(self.cur.map_or(s, |c| c.min(s)));
    }

    /// The current offset estimate (local = remote + offset), if any sample was seen.
    pub fn offset_us(&self) -> Option<i64> {
        match (self.cur, self.prev) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// A remote time on the local clock.
    pub fn to_local(&self, remote_us: i64) -> Option<i64> {
        self.offset_us().map(|o| remote_us.saturating_add(o))
    }

    /// How many time-base changes restarted the estimate.
    pub fn resets(&self) -> u64 {
        self.resets
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn takes_the_least_delayed_sample_and_follows_a_jump() {
        let mut c = ClockMap::default();
        assert_eq!(c.to_local(5), None);
        // Remote runs 1 s behind; delays 3, 1, 7 ms.
        for (i, d) in [3_000, 1_000, 7_000].into_iter().enumerate() {
            let remote = i as i64 * 10_000;
            c.observe(remote, remote + 1_000_000 + d);
        }
        assert_eq!(c.offset_us(), Some(1_001_000));
        assert_eq!(c.to_local(50_000), Some(1_051_000));
        // Windows roll over: the old minimum ages out after two windows.
        let mut t = 30_000;
        while t < 30_000 + 3 * ClockMap::WINDOW_US {
            c.observe(t, t + 1_000_000 + 2_000);
            t += 100_000;
        }
        assert_eq!(c.offset_us(), Some(1_002_000));
        // A PTP sync takes over: remote time jumps by an hour.
        c.observe(3_600_000_000, t + 1_000_000);
        assert_eq!(c.resets(), 1);
        assert_eq!(c.offset_us(), Some(t + 1_000_000 - 3_600_000_000));
    }
}
