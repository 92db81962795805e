//! The flight configuration (TOML): sensor, autopilot, models, mount, flight. Unknown keys
//! and bad values are errors naming the file and the key.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::fly::realtime::RealtimeConfig;
use crate::fly::reckoning::Response;
use p2m_proto::livox::client::LivoxConfig;
use p2m_proto::px4::Px4Config;

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct FlyConfig {
    /// The Mid-360.
    pub lidar: LivoxConfig,
    /// The autopilot link.
    pub px4: Px4Config,
    /// The models.
    pub models: ModelsConfig,
    /// Where the sensor sits on the body.
    pub mount: MountConfig,
    /// Goal, fence, staleness limits.
    pub flight: FlightConfig,
    /// The loop's scheduling (SCHED_FIFO, locked memory, a pinned core).
    pub realtime: RealtimeConfig,
}

/// `[models]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelsConfig {
    /// The policy (P2MMODEL).
    pub policy: PathBuf,
    /// The flow stage: an int8 flow network file (P2MMODEL), `"block"` (the core's block
    /// matcher), `"association"` (motion by association in space, `p2m_core::assoc`: the
    /// fine grids and the drone's positions; it gives the change of range too),
    /// `"association-rigid"` (the same with each compact surface moved as one body), either
    /// with `-TICKS` for another interval than 10 ticks (`"association-rigid-7"`), or
    /// `"none"` (for a policy trained without flow). Unset: the one the policy file declares
    /// it was trained behind, else its layout's default (`crate::shipped::flow_stage`). Set
    /// to another than the file declares, it is refused.
    pub flow: Option<String>,
    /// The int8 flow network's kernels: `"auto"` (the fastest this CPU has), or
    /// `"portable"`, `"avx2"`, `"avx-vnni"`, `"avx512-vnni"`, `"neon-dotprod"`; `P2M_FLOW_KERNELS`
    /// overrides it.
    pub flow_kernels: String,
}

impl Default for ModelsConfig {
    fn default() -> Self {
        ModelsConfig {
            policy: "models/policy.p2mm".into(),
            flow: None,
            flow_kernels: "auto".into(),
        }
    }
}

/// `[mount]`: the sensor-to-body transform (body FLU: x forward, y left, z up).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MountConfig {
    /// Sensor-to-body rotation, w, x, y, z.
    pub rotation_wxyz: [f32; 4],
    /// Sensor origin in the body frame, m.
    pub offset_m: [f32; 3],
    /// The pipeline's point window, ms.
    pub window_ms: u32,
}

impl Default for MountConfig {
    fn default() -> Self {
        MountConfig {
            rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
            offset_m: [0.0; 3],
            window_ms: p2m_core::dims::DEFAULT_WINDOW_MS,
        }
    }
}

/// `[flight]`: positions are in PX4's local frame as ENU (x east, y north, z up), m.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlightConfig {
    /// The goal (`--goal` overrides).
    pub goal_m: Option<[f32; 3]>,
    /// Within this distance of the goal the runtime holds.
    pub goal_radius_m: f32,
    /// The fixed heading sent with every setpoint, NED degrees (clockwise from north);
    /// default: the heading when the runtime starts.
    pub yaw_deg: Option<f32>,
    /// Geofence corner, ENU, m.
    pub geofence_min_m: [f32; 3],
    /// Geofence corner, ENU, m.
    pub geofence_max_m: [f32; 3],
    /// LiDAR older than this brakes, ms (at most the core's 100).
    pub lidar_stale_ms: u32,
    /// State older than this brakes, ms (at most the core's 100).
    pub state_stale_ms: u32,
    /// No autopilot heartbeat for this long brakes, ms.
    pub heartbeat_timeout_ms: u32,
    /// The vehicle's horizontal response lag to an acceleration setpoint, s (dead reckoning
    /// while the state is stale; default: the simulator's vehicle).
    pub response_tau_xy_s: f32,
    /// The vertical response lag, s.
    pub response_tau_z_s: f32,
    /// Linear drag, 1/s.
    pub response_drag_per_s: f32,
}

impl Default for FlightConfig {
    fn default() -> Self {
        FlightConfig {
            goal_m: None,
            goal_radius_m: 1.0,
            yaw_deg: None,
            geofence_min_m: [-50.0, -50.0, 0.3],
            geofence_max_m: [50.0, 50.0, 5.0],
            lidar_stale_ms: 100,
            state_stale_ms: 100,
            heartbeat_timeout_ms: 3000,
            response_tau_xy_s: Response::default().tau_xy_s,
            response_tau_z_s: Response::default().tau_z_s,
            response_drag_per_s: Response::default().drag_per_s,
        }
    }
}

impl FlightConfig {
    /// The vehicle's response model for dead reckoning.
    pub fn response(&self) -> Response {
        Response {
            tau_xy_s: self.response_tau_xy_s,
            tau_z_s: self.response_tau_z_s,
            drag_per_s: self.response_drag_per_s,
        }
    }

    /// The supervisor's limits.
    pub fn limits(&self) -> crate::fly::supervisor::Limits {
        crate::fly::supervisor::Limits {
            goal_radius_m: self.goal_radius_m,
            fence_min_m: self.geofence_min_m,
            fence_max_m: self.geofence_max_m,
            lidar_stale_us: i64::from(self.lidar_stale_ms) * 1000,
            state_stale_us: i64::from(self.state_stale_ms) * 1000,
        }
    }
}

fn finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl FlyConfig {
    /// Reads and checks a configuration file.
    ///
    /// # Errors
    /// `FILE: key `a.b`: what is wrong`.
    pub fn load(path: &Path) -> Result<FlyConfig, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses and checks `text` (named `file` in errors).
    ///
    /// # Errors
    /// The key and what is wrong with it.
    pub fn parse(text: &str, file: &str) -> Result<FlyConfig, String> {
        let c: FlyConfig = p2m_sim::config::parse_toml(text, file)?;
        let bad = |k: &str, m: String| Err(p2m_sim::config::bad_key(file, k, m));
        let f = &c.flight;
        if let Some(g) = f.goal_m {
            if !finite(&g) {
                return bad("flight.goal_m", "must be finite".into());
            }
        }
        if !(f.goal_radius_m.is_finite() && f.goal_radius_m > 0.0) {
            return bad(
                "flight.goal_radius_m",
                format!("must be positive, got {}", f.goal_radius_m),
            );
        }
        if f.yaw_deg.is_some_and(|y| !y.is_finite()) {
            return bad("flight.yaw_deg", "must be finite".into());
        }
        if !(finite(&f.geofence_min_m) && finite(&f.geofence_max_m))
            || (0..3).any(|i| f.geofence_min_m[i] >= f.geofence_max_m[i])
        {
            return bad(
                "flight.geofence_min_m",
                "must be finite and below geofence_max_m on every axis".into(),
            );
        }
        let core_ms = (p2m_core::pipeline::STALE_US / 1000) as u32;
        for (k, v) in [
            ("flight.lidar_stale_ms", f.lidar_stale_ms),
            ("flight.state_stale_ms", f.state_stale_ms),
        ] {
            if v == 0 || v > core_ms {
                return bad(k, format!("must be in 1..={core_ms}, got {v}"));
            }
        }
        if f.heartbeat_timeout_ms < 1000 {
            return bad(
                "flight.heartbeat_timeout_ms",
                format!("must be at least 1000 (PX4 sends 1 Hz), got {}", f.heartbeat_timeout_ms),
            );
        }
        for (k, v) in [
            ("flight.response_tau_xy_s", f.response_tau_xy_s),
            ("flight.response_tau_z_s", f.response_tau_z_s),
        ] {
            if !(v.is_finite() && (0.005..=2.0).contains(&v)) {
                return bad(k, format!("must be in 0.005..=2 s, got {v}"));
            }
        }
        if !(f.response_drag_per_s.is_finite() && (0.0..=5.0).contains(&f.response_drag_per_s)) {
            return bad(
                "flight.response_drag_per_s",
                format!("must be in 0..=5 per s, got {}", f.response_drag_per_s),
            );
        }
        let m = &c.mount;
        let n2: f32 = m.rotation_wxyz.iter().map(|x| x * x).sum();
        if !finite(&m.rotation_wxyz) || !(0.81..=1.21).contains(&n2) {
            return bad("mount.rotation_wxyz", "must be a unit quaternion (w, x, y, z)".into());
        }
        if !finite(&m.offset_m) {
            return bad("mount.offset_m", "must be finite".into());
        }
        if m.window_ms == 0 || m.window_ms > p2m_core::dims::MAX_WINDOW_MS {
            return bad(
                "mount.window_ms",
                format!("must be in 1..={}, got {}", p2m_core::dims::MAX_WINDOW_MS, m.window_ms),
            );
        }
        if c.lidar.queue_packets == 0 {
            return bad("lidar.queue_packets", "must be at least 1".into());
        }
        if c.px4.component_id == 1 {
            return bad(
                "px4.component_id",
                "1 is the autopilot's; PX4 ignores commands from it (use 191)".into(),
            );
        }
        if !(c.px4.state_hz.is_finite() && c.px4.state_hz >= 0.0) {
            return bad("px4.state_hz", "must be finite and not negative".into());
        }
        if let Err((k, m)) = c.realtime.check() {
            return bad(k, m);
        }
        if c.px4.connection.is_empty() {
            return bad("px4.connection", "must name a serial port or address".into());
        }
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_parse_and_errors_name_the_key() {
        let c = FlyConfig::parse("", "f.toml").unwrap();
        assert_eq!(c, FlyConfig::default());
        let full = r#"
            [lidar]
            sensor_ip = "192.168.1.193"
            host_ip = "192.168.1.5"
            crc = "count"
            [px4]
            connection = "udpin:0.0.0.0:14540"
            state = "odometry"
            [flight]
            goal_m = [10.0, 0.0, 2.0]
        "#;
        let c = FlyConfig::parse(full, "f.toml").unwrap();
        assert_eq!(c.lidar.sensor_ip, std::net::Ipv4Addr::new(192, 168, 1, 193));
        assert_eq!(c.flight.goal_m, Some([10.0, 0.0, 2.0]));
        for (text, key) in [
            ("[lidar]\nsensor_ipp = \"1.2.3.4\"", "lidar"),
            ("[lidar]\nsensor_ip = \"1.2.3\"", "lidar.sensor_ip"),
            ("[lidar]\ncrc = \"maybe\"", "lidar.crc"),
            ("[flight]\ngoal_radius_m = -1.0", "flight.goal_radius_m"),
            ("[flight]\nlidar_stale_ms = 500", "flight.lidar_stale_ms"),
            ("[flight]\nresponse_tau_xy_s = 0.0", "flight.response_tau_xy_s"),
            ("[flight]\nresponse_tau_z_s = nan", "flight.response_tau_z_s"),
            ("[flight]\nresponse_drag_per_s = -0.1", "flight.response_drag_per_s"),
            ("[flight]\ngeofence_min_m = [0.0, 0.0, 9.0]", "flight.geofence_min_m"),
            ("[mount]\nrotation_wxyz = [0.0, 0.0, 0.0, 0.0]", "mount.rotation_wxyz"),
            ("[px4]\ncomponent_id = 1", "px4.component_id"),
            ("[realtime]\npriority = 100", "realtime.priority"),
            ("[realtime]\ncpu = 4096", "realtime.cpu"),
            ("[realtime]\npriorty = 50", "realtime"),
            ("[px4]\nstate = \"gps\"", "px4.state"),
            ("[flihgt]\n", "flihgt"),
        ] {
            let e = FlyConfig::parse(text, "f.toml").unwrap_err();
            assert!(e.starts_with(&format!("f.toml: key `{key}")), "{text:?} -> {e}");
        }
        let e = FlyConfig::parse("[lidar]\nsensor_ipp = \"1.2.3.4\"", "f.toml").unwrap_err();
        assert!(e.contains("sensor_ipp"), "the unknown key is named: {e}");
    }
}
