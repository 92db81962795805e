//! Real-time scheduling for the 50 Hz loop (`[realtime]`): the loop's thread under
//! `SCHED_FIFO`, the process's memory locked, the thread pinned to one core.
//!
//! Each is asked for only when configured, after the sensor's and the autopilot's threads
//! have started (threads inherit their creator's policy, so those stay under the default
//! scheduler). A refusal (no `CAP_SYS_NICE` and `RLIMIT_RTPRIO` too low, a finite
//! `RLIMIT_MEMLOCK` without `CAP_IPC_LOCK`, a core that is offline or outside the process's
//! cpuset) is a warning naming the key and a line in the flight summary, and the loop flies
//! without it, unless `required = true` makes it an error before the first setpoint. The
//! summary's report is what the operating system says afterwards, read back, not what was
//! asked for.

use serde::{Deserialize, Serialize};

/// `[realtime]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeConfig {
    /// `SCHED_FIFO` priority of the loop's thread, 1..=99; 0 (the default) leaves the
    /// scheduler as the process started with it.
    pub priority: u8,
    /// Lock the process's memory, present and future (`mlockall`): no page is paged out or
    /// faulted in again mid-flight.
    pub lock_memory: bool,
    /// Pin the loop's thread to this core (default: not pinned).
    pub cpu: Option<u16>,
    /// Refuse to fly when any of the above is refused.
    pub required: bool,
}

impl RealtimeConfig {
    /// The largest core index a CPU set holds.
    pub const MAX_CPU: u16 = 1023;

    /// Whether anything is asked for.
    pub fn asks(&self) -> bool {
        self.priority > 0 || self.lock_memory || self.cpu.is_some()
    }

    /// What is asked for, in words (for `--dry-run` and the first log line).
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        if self.priority > 0 {
            parts.push(format!("SCHED_FIFO {}", self.priority));
        }
        if self.lock_memory {
            parts.push("memory locked".to_string());
        }
        if let Some(c) = self.cpu {
            parts.push(format!("core {c}"));
        }
        if parts.is_empty() {
            return "the default scheduler".into();
        }
        let all = parts.join(", ");
        if self.required {
            all + " (required)"
        } else {
            all
        }
    }

    /// Checks the values (the configuration's loader calls it).
    ///
    /// # Errors
    /// The key and what is wrong with it.
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        if self.priority > 99 {
            return Err(("realtime.priority", format!("must be in 0..=99, got {}", self.priority)));
        }
        if let Some(c) = self.cpu {
            if c > Self::MAX_CPU {
                return Err(("realtime.cpu", format!("must be in 0..={}, got {c}", Self::MAX_CPU)));
            }
        }
        Ok(())
    }
}

/// What the loop's thread runs under, read back from the operating system.
#[derive(Debug, Clone, Default, Serialize, PartialEq, Eq)]
pub struct RealtimeReport {
    /// The thread's scheduling policy: `fifo`, `rr`, `other`, `batch`, `idle`, `deadline`
    /// (`unknown` where it cannot be read).
    pub scheduler: String,
    /// Its static priority (0 under the normal policies).
    pub priority: i32,
    /// Locked memory (`VmLck`), kB: when applied, and in the flight summary at the last
    /// tick, beside the resident memory then.
    pub memory_locked_kb: u64,
    /// The cores the thread may run on.
    pub cpus: Vec<u16>,
    /// What was asked for and refused, each naming its key and the operating system's
    /// reason.
    pub refused: Vec<String>,
}

/// Applies `cfg` to the calling thread (and, for the memory lock, the process) and reports
/// what it runs under.
///
/// # Errors
/// With `required`, the refusals, each naming its key.
pub fn apply(cfg: &RealtimeConfig) -> Result<RealtimeReport, String> {
    let refused = unless_required(cfg, ask(cfg, true))?;
    for r in &refused {
        tracing::warn!(target: "p2m::fly", "{r}; flying without it");
    }
    let (scheduler, priority) = sys::scheduler();
    let report = RealtimeReport {
        scheduler: scheduler.to_string(),
        priority,
        memory_locked_kb: crate::fly::status_kb("VmLck:"),
        cpus: sys::cpus(),
        refused,
    };
    if cfg.asks() {
        tracing::info!(
            target: "p2m::fly",
            "realtime: the loop runs under {} priority {} on cores {:?}, {} kB locked",
            report.scheduler,
            report.priority,
            report.cpus,
            report.memory_locked_kb
        );
    }
    Ok(report)
}

/// Asks for what `cfg` configures on the calling thread (`lock`: and locks the memory; else
/// only checks that it could) and returns the refusals, each naming its key.
fn ask(cfg: &RealtimeConfig, lock: bool) -> Vec<String> {
    let mut refused = Vec::new();
    if let Some(c) = cfg.cpu {
        if let Err(e) = sys::pin(c) {
            refused.push(format!("realtime.cpu: pinning the loop to core {c} refused: {e}"));
        }
    }
    if cfg.lock_memory {
        let r = if lock { sys::lock_memory() } else { sys::may_lock_memory() };
        if let Err(e) = r {
            refused.push(format!("realtime.lock_memory: mlockall refused: {e}"));
        }
    }
    if cfg.priority > 0 {
        if let Err(e) = sys::fifo(cfg.priority) {
            refused.push(format!(
                "realtime.priority: SCHED_FIFO at priority {} refused: {e}",
                cfg.priority
            ));
        }
    }
    refused
}

/// The refusals, or under `required` an error listing them.
fn unless_required(cfg: &RealtimeConfig, refused: Vec<String>) -> Result<Vec<String>, String> {
    if cfg.required && !refused.is_empty() {
        return Err(format!("{} (realtime.required = true)", refused.join("; ")));
    }
    Ok(refused)
}

/// What [`apply`] would be refused here, found on a scratch thread (pinned and put under
/// SCHED_FIFO, then ended) and, for the memory lock, by the checks `apply` makes before
/// locking: for `p2m fly --dry-run`.
///
/// # Errors
/// As [`apply`]'s: with `required`, the refusals.
pub fn probe(cfg: &RealtimeConfig) -> Result<Vec<String>, String> {
    if !cfg.asks() {
        return Ok(Vec::new());
    }
    let c = *cfg;
    let refused = std::thread::spawn(move || ask(&c, false))
        .join()
        .unwrap_or_else(|_| vec!["realtime: the probe's thread panicked".into()]);
    unless_required(cfg, refused)
}

/// A thread's scheduling policy and real-time priority from its `/proc/.../stat` line:
/// fields 41 and 40 (proc(5)), counted after the command name's closing parenthesis.
#[cfg_attr(not(target_os = "linux"), allow(dead_code))]
fn policy_from_stat(stat: &str) -> Option<(&'static str, i32)> {
    let rest = &stat[stat.rfind(')')? + 1..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // The first field after the name is field 3 (state).
    let priority: i32 = fields.get(40 - 3)?.parse().ok()?;
    let name = match fields.get(41 - 3)?.parse::<u32>().ok()? {
        0 => "other",
        1 => "fifo",
        2 => "rr",
        3 => "batch",
        5 => "idle",
        6 => "deadline",
        _ => "unknown",
    };
    Some((name, priority))
}

/// Why memory must not be locked under `RLIMIT_MEMLOCK` `limit` bytes (`None`: unlimited)
/// without `CAP_IPC_LOCK`, if it must not.
#[cfg_attr(not(target_os = "linux"), allow(dead_code))]
fn memlock_refusal(limit: Option<u64>, capable: bool) -> Option<String> {
    match (limit, capable) {
        (Some(bytes), false) => Some(format!(
            "RLIMIT_MEMLOCK is {} kB and the process lacks CAP_IPC_LOCK: with future memory \
             locked, an allocation past the limit would abort the flight (systemd: \
             LimitMEMLOCK=infinity)",
            bytes / 1024
        )),
        _ => None,
    }
}

#[cfg(target_os = "linux")]
mod sys {
    use std::io::Error;

    use rustix::mm::{mlockall, MlockAllFlags};
    use rustix::process::{getrlimit, Resource};
    use rustix::thread::{
        capabilities, sched_getaffinity, sched_setaffinity, CapabilitySet, CpuSet,
    };
    use thread_priority::unix::{
        set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy,
        ThreadSchedulePolicy,
    };
    use thread_priority::{ThreadPriority, ThreadPriorityValue};

    /// A thread-priority error as the operating system's message where it is one.
    fn os(e: thread_priority::Error) -> String {
        match e {
            thread_priority::Error::OS(code) => Error::from_raw_os_error(code).to_string(),
            e => e.to_string(),
        }
    }

    pub fn fifo(priority: u8) -> Result<(), String> {
        let value = ThreadPriorityValue::try_from(priority).map_err(|e| e.to_string())?;
        set_thread_priority_and_policy(
            thread_native_id(),
            ThreadPriority::Crossplatform(value),
            ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
        )
        .map_err(os)
    }

    /// Locks present and future memory, where no later allocation can fail for it: with
    /// future mappings locked, one past `RLIMIT_MEMLOCK` would fail, and Rust aborts on a
    /// failed allocation, so the limit must be unlimited or the process hold
    /// `CAP_IPC_LOCK` (which lifts it) in the initial user namespace.
    pub fn lock_memory() -> Result<(), String> {
        may_lock_memory()?;
        mlockall(MlockAllFlags::CURRENT | MlockAllFlags::FUTURE).map_err(|e| e.to_string())
    }

    /// [`lock_memory`]'s checks alone.
    pub fn may_lock_memory() -> Result<(), String> {
        let limit = getrlimit(Resource::Memlock).current;
        // Inside a user namespace the kernel's mlock accounting ignores the namespace's
        // capabilities, so CAP_IPC_LOCK counts only in the initial one.
        let initial = std::fs::read_to_string("/proc/self/uid_map")
            .is_ok_and(|m| m.split_whitespace().collect::<Vec<_>>() == ["0", "0", "4294967295"]);
        let capable = initial
            && capabilities(None).is_ok_and(|c| c.effective.contains(CapabilitySet::IPC_LOCK));
        match super::memlock_refusal(limit, capable) {
            Some(why) => Err(why),
            None => Ok(()),
        }
    }

    pub fn pin(cpu: u16) -> Result<(), String> {
        let cpu = usize::from(cpu);
        if cpu >= CpuSet::MAX_CPU {
            return Err(format!("a CPU set holds cores 0..{}", CpuSet::MAX_CPU));
        }
        let mut set = CpuSet::new();
        set.set(cpu);
        sched_setaffinity(None, &set).map_err(|e| e.to_string())
    }

    /// The calling thread's policy and priority as the kernel has them
    /// (`/proc/thread-self/stat`; `pthread_getschedparam` would answer from glibc's own
    /// copy of what was last set).
    pub fn scheduler() -> (&'static str, i32) {
        std::fs::read_to_string("/proc/thread-self/stat")
            .ok()
            .and_then(|s| super::policy_from_stat(&s))
            .unwrap_or(("unknown", 0))
    }

    pub fn cpus() -> Vec<u16> {
        match sched_getaffinity(None) {
            Ok(set) => (0..CpuSet::MAX_CPU)
                .filter(|&c| set.is_set(c))
                .filter_map(|c| u16::try_from(c).ok())
                .collect(),
            Err(_) => Vec::new(),
        }
    }
}

#[cfg(not(target_os = "linux"))]
mod sys {
    const NO: &str = "not supported on this operating system (Linux only)";

    pub fn fifo(_: u8) -> Result<(), String> {
        Err(NO.into())
    }

    pub fn lock_memory() -> Result<(), String> {
        Err(NO.into())
    }

    pub fn may_lock_memory() -> Result<(), String> {
        Err(NO.into())
    }

    pub fn pin(_: u16) -> Result<(), String> {
        Err(NO.into())
    }

    pub fn scheduler() -> (&'static str, i32) {
        ("unknown", 0)
    }

    pub fn cpus() -> Vec<u16> {
        Vec::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs `apply` on a thread of its own (the policy and the core stay with it).
    fn on_a_thread(cfg: RealtimeConfig) -> Result<RealtimeReport, String> {
        std::thread::spawn(move || apply(&cfg)).join().expect("the thread")
    }

    #[test]
    fn nothing_asked_leaves_the_thread_as_it_was() {
        let r = on_a_thread(RealtimeConfig::default()).unwrap();
        assert!(r.refused.is_empty());
        assert_ne!(r.scheduler, "fifo");
        assert_eq!(r.priority, 0);
        #[cfg(target_os = "linux")]
        assert_eq!(r.cpus, sys::cpus(), "the test thread's cores are inherited");
    }

    #[test]
    fn fifo_is_applied_or_its_refusal_is_reported() {
        let r = on_a_thread(RealtimeConfig { priority: 7, ..RealtimeConfig::default() }).unwrap();
        if r.refused.is_empty() {
            assert_eq!((r.scheduler.as_str(), r.priority), ("fifo", 7), "{r:?}");
        } else {
            // Unprivileged: the thread kept its policy and the refusal names the key.
            assert_ne!(r.scheduler, "fifo");
            assert_eq!(r.refused.len(), 1);
            assert!(r.refused[0].starts_with("realtime.priority: SCHED_FIFO"), "{r:?}");
        }
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_pinned_thread_runs_on_its_core_alone() {
        let first = *sys::cpus().first().expect("some core");
        let r =
            on_a_thread(RealtimeConfig { cpu: Some(first), ..RealtimeConfig::default() }).unwrap();
        assert!(r.refused.is_empty(), "{r:?}");
        assert_eq!(r.cpus, [first]);
    }

    #[test]
    fn a_core_that_is_not_there_is_refused_and_required_makes_it_an_error() {
        let absent = RealtimeConfig { cpu: Some(RealtimeConfig::MAX_CPU), ..Default::default() };
        let r = on_a_thread(absent).unwrap();
        assert_eq!(r.refused.len(), 1, "{r:?}");
        assert!(r.refused[0].starts_with("realtime.cpu: pinning the loop to core 1023"), "{r:?}");
        assert_ne!(r.cpus, [RealtimeConfig::MAX_CPU]);
        let e = on_a_thread(RealtimeConfig { required: true, ..absent }).unwrap_err();
        assert!(e.contains("realtime.cpu") && e.contains("realtime.required"), "{e}");
    }

    #[test]
    fn the_policy_is_read_from_the_stat_line() {
        // A thread named with a space and a parenthesis, under SCHED_FIFO 20.
        let mut line = String::from("4242 (p2m (loop) x) S");
        for field in 4..=52 {
            let v = match field {
                40 => "20",
                41 => "1",
                _ => "7",
            };
            line.push(' ');
            line.push_str(v);
        }
        assert_eq!(policy_from_stat(&line), Some(("fifo", 20)));
        assert_eq!(policy_from_stat("4242 (p2m) S 1 2"), None, "truncated");
        #[cfg(target_os = "linux")]
        {
            let own = std::fs::read_to_string("/proc/thread-self/stat").unwrap();
            assert_eq!(policy_from_stat(&own), Some(("other", 0)), "{own}");
        }
    }

    #[test]
    fn memory_is_locked_only_where_no_later_allocation_can_fail_for_it() {
        let why = memlock_refusal(Some(8 << 20), false).expect("a limit and no capability");
        assert!(why.starts_with("RLIMIT_MEMLOCK is 8192 kB"), "{why}");
        assert_eq!(memlock_refusal(None, false), None, "unlimited");
        assert_eq!(memlock_refusal(Some(8 << 20), true), None, "CAP_IPC_LOCK ignores it");
    }

    #[test]
    fn bad_values_name_their_key() {
        let c = RealtimeConfig { priority: 100, ..Default::default() };
        assert_eq!(c.check().unwrap_err().0, "realtime.priority");
        let c = RealtimeConfig { cpu: Some(1024), ..Default::default() };
        assert_eq!(c.check().unwrap_err().0, "realtime.cpu");
        assert!(RealtimeConfig { priority: 99, cpu: Some(1023), ..Default::default() }
            .check()
            .is_ok());
    }
}
