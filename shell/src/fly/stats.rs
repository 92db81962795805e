//! What a flight measures about itself: deadline and cost histograms, resident-memory
//! samples, and the summary written at exit.

use serde::Serialize;

use super::realtime;

/// Percentiles of a sample, us.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Spread {
    /// Median.
    pub p50_us: u64,
    /// 99th percentile.
    pub p99_us: u64,
    /// Largest.
    pub max_us: u64,
}

/// A fixed-size histogram of durations (10 us buckets up to 200 ms, the rest in the last):
/// percentiles without memory that grows with the flight.
pub struct Histogram {
    counts: Vec<u32>,
    max_us: u64,
}

impl Histogram {
    /// Bucket width, us.
    pub const BUCKET_US: u64 = 10;
    /// Buckets.
    pub const BUCKETS: usize = 20_000;

    /// Empty.
    pub fn new() -> Self {
        Histogram { counts: vec![0; Self::BUCKETS], max_us: 0 }
    }

    /// Adds a sample.
    pub fn add(&mut self, us: u64) {
        let b = ((us / Self::BUCKET_US) as usize).min(Self::BUCKETS - 1);
        self.counts[b] = self.counts[b].saturating_add(1);
        self.max_us = self.max_us.max(us);
    }

    /// Median, 99th percentile (bucket upper edges) and the largest sample.
    pub fn spread(&self) -> Spread {
        let n: u64 = self.counts.iter().map(|&c| u64::from(c)).sum();
        if n == 0 {
            return Spread::default();
        }
        let at = |q: f64| {
            let want = ((n as f64) * q).ceil().max(1.0) as u64;
            let mut acc = 0u64;
            for (i, &c) in self.counts.iter().enumerate() {
                acc += u64::from(c);
                if acc >= want {
                    return ((i as u64 + 1) * Self::BUCKET_US).min(self.max_us);
                }
            }
            self.max_us
        };
        Spread { p50_us: at(0.5), p99_us: at(0.99), max_us: self.max_us }
    }
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

/// What a flight did, written at exit.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Summary {
    /// Ticks run.
    pub ticks: u64,
    /// Deadlines missed (overruns and skipped slots).
    pub deadline_misses: u64,
    /// Wake-up lateness.
    pub jitter: Spread,
    /// Work per tick.
    pub tick_cost: Spread,
    /// Ticks whose command was the policy's.
    pub policy_ticks: u64,
    /// Setpoints sent.
    pub setpoints: u64,
    /// Brake episodes and ticks by reason.
    pub failsafes: Vec<(String, u64, u64)>,
    /// LiDAR receiver counters.
    pub lidar: Vec<(String, u64)>,
    /// Point batches the loop took but could not pose (no state yet).
    pub unposed_batches: u64,
    /// MAVLink messages used and ignored.
    pub mavlink_used: u64,
    /// MAVLink messages ignored.
    pub mavlink_ignored: u64,
    /// MAVLink messages dropped because the link's output queue was full.
    pub mavlink_tx_dropped: u64,
    /// MAVLink writes that failed.
    pub mavlink_send_errors: u64,
    /// Ticks the MCAP recording dropped (the disk fell behind).
    pub record_dropped: u64,
    /// Whether the goal was reached.
    pub goal_reached: bool,
    /// Last known position, ENU.
    pub final_position_m: Option<[f32; 3]>,
    /// Resident memory after 1 s, after 10 s and at the last tick, kB.
    pub rss_kb: (u64, u64, u64),
    /// Resident memory every 10 s (the first 4096 samples), kB.
    pub rss_trace_kb: Vec<u64>,
    /// What the loop's thread ran under (`[realtime]`), read back from the operating system.
    pub realtime: realtime::RealtimeReport,
    /// The flow stage: `models.flow`, or the policy's own where it is unset.
    pub flow: String,
    /// The int8 flow network's kernel family (`None`: another flow stage).
    pub flow_kernels: Option<String>,
    /// Wall time, s.
    pub wall_s: f64,
}

/// Something the loop does every `period` ticks: due at the first tick index at or past each
/// multiple of `period`. A late tick skips indices (the loop keeps to the 50 Hz clock), so
/// `k % period == 0` could miss one: it once left the 10 s memory sample at 0 under a packet
/// flood, and would delay a heartbeat by a second.
#[derive(Debug)]
pub(crate) struct Every {
    period: u64,
    next: u64,
}

impl Every {
    pub(crate) const fn new(period: u64) -> Self {
        Self { period, next: 0 }
    }

    /// Whether it is due at tick index `k` (indices only grow); once per period.
    pub(crate) fn due(&mut self, k: u64) -> bool {
        if k < self.next {
            return false;
        }
        self.next = (k / self.period + 1) * self.period;
        true
    }
}

/// When the loop samples its resident memory: after 1 s, then every 10 s from the first tick
/// (the trace; its second sample is the 10 s one), each at the first tick index at or past
/// its mark (see [`Every`]).
#[derive(Debug)]
pub(crate) struct MemorySampler {
    /// The 1 s sample is taken.
    first: bool,
    trace: Every,
}

impl Default for MemorySampler {
    fn default() -> Self {
        Self { first: false, trace: Every::new(Self::EVERY) }
    }
}

impl MemorySampler {
    /// Ticks between trace samples (10 s).
    const EVERY: u64 = 500;
    /// Trace samples kept.
    const KEEP: usize = 4096;

    /// At tick index `k`, records `read()` where a mark has been reached.
    pub(crate) fn tick(&mut self, k: u64, sum: &mut Summary, read: impl Fn() -> u64) {
        if !self.first && k >= 50 {
            self.first = true;
            sum.rss_kb.0 = read();
        }
        if self.trace.due(k) {
            let kb = read();
            if sum.rss_trace_kb.len() == 1 {
                sum.rss_kb.1 = kb;
            }
            if sum.rss_trace_kb.len() < Self::KEEP {
                sum.rss_trace_kb.push(kb);
            }
        }
    }
}

/// Resident memory, kB (Linux; 0 elsewhere).
pub fn rss_kb() -> u64 {
    status_kb("VmRSS:")
}

/// A field of `/proc/self/status` in kB, such as `VmRSS:` (Linux; 0 elsewhere).
pub fn status_kb(field: &str) -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(field))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        })
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::{Every, MemorySampler, Summary};

    #[test]
    fn a_periodic_action_is_due_once_a_period_also_past_skipped_indices() {
        let mut e = Every::new(5);
        let due: Vec<u64> = (0..12).filter(|&k| e.due(k)).collect();
        assert_eq!(due, [0, 5, 10]);
        let mut e = Every::new(5);
        let due: Vec<u64> = [0, 1, 4, 6, 7, 9, 16, 17].into_iter().filter(|&k| e.due(k)).collect();
        assert_eq!(due, [0, 6, 16]);
    }

    /// Runs the sampler over tick indices `ks`, reading the index itself as the "memory".
    fn sample(ks: impl IntoIterator<Item = u64>) -> Summary {
        let (mut m, mut sum) = (MemorySampler::default(), Summary::default());
        for k in ks {
            m.tick(k, &mut sum, || k + 1);
        }
        sum
    }

    #[test]
    fn memory_marks_are_sampled_when_a_late_tick_skips_them() {
        // On time: every index, the marks where they fall.
        let s = sample(0..1600);
        assert_eq!(s.rss_kb, (51, 501, 0));
        assert_eq!(s.rss_trace_kb, [1, 501, 1001, 1501]);
        // Late ticks skip 50, 500, 1000 and 1500: each mark is taken at the first index past
        // it, once.
        let ks = (0..49).chain([52]).chain(53..499).chain([503, 504]).chain([1400, 1700]);
        let s = sample(ks);
        assert_eq!(s.rss_kb, (53, 504, 0));
        assert_eq!(s.rss_trace_kb, [1, 504, 1401, 1701]);
    }
}
