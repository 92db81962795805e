//! The checks a scenario passes before it is used: every key in range, named in the error.

use super::*;

pub(super) fn err(file: &str, key: impl Into<String>, message: impl Into<String>) -> ScenarioError {
    ScenarioError { file: file.to_string(), key: key.into(), message: message.into() }
}

fn check_range(file: &str, key: String, r: [f64; 2], positive: bool) -> Result<(), ScenarioError> {
    if !(r[0].is_finite() && r[1].is_finite()) {
        return Err(err(file, key, "must be finite"));
    }
    if r[1] < r[0] {
        return Err(err(file, key, format!("must be [min, max], got [{}, {}]", r[0], r[1])));
    }
    if positive && r[0] <= 0.0 {
        return Err(err(file, key, format!("must be positive, got {}", r[0])));
    }
    if !positive && r[0] < 0.0 {
        return Err(err(file, key, format!("must not be negative, got {}", r[0])));
    }
    Ok(())
}

fn check_pos(file: &str, key: String, v: f64) -> Result<(), ScenarioError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(err(file, key, format!("must be positive, got {v}")))
    }
}

impl Scenario {
    pub(super) fn check(&self, file: &str) -> Result<(), ScenarioError> {
        if self.name.is_empty() {
            return Err(err(file, "name", "must not be empty"));
        }
        if self.max_steps == 0 {
            return Err(err(file, "max_steps", "must be positive"));
        }
        for (k, r) in [("field.x", self.field.x), ("field.y", self.field.y)] {
            check_range(file, k.into(), r, false).or_else(|e| {
                if r[0] < 0.0 && r[1] >= r[0] && r[1].is_finite() {
                    Ok(())
                } else {
                    Err(e)
                }
            })?;
        }
        check_pos(file, "field.wall_height_m".into(), self.field.wall_height_m)?;
        let f = &self.flight;
        for (k, p) in [("flight.start", f.start), ("flight.goal", f.goal)] {
            if !p.iter().all(|x| x.is_finite()) {
                return Err(err(file, k, "must be finite"));
            }
        }
        check_pos(file, "flight.goal_radius_m".into(), f.goal_radius_m)?;
        for (k, v) in [
            ("flight.start_spread_m", f.start_spread_m),
            ("flight.goal_spread_m", f.goal_spread_m),
            ("flight.initial_tilt_deg", f.initial_tilt_deg),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(err(file, k, format!("must not be negative, got {v}")));
            }
        }
        if f.initial_tilt_deg >= self.vehicle.tilt_max_deg {
            return Err(err(file, "flight.initial_tilt_deg", "must be below vehicle.tilt_max_deg"));
        }
        if f.sides != 1 && f.sides != 4 {
            return Err(err(file, "flight.sides", format!("must be 1 or 4, got {}", f.sides)));
        }
        self.vehicle.check().map_err(|m| {
            let (k, rest) = m.split_once(": ").unwrap_or(("vehicle", m.as_str()));
            err(file, k, rest)
        })?;
        let l = &self.lidar;
        for (k, v) in [
            ("lidar.range_noise_m", l.range_noise_m),
            ("lidar.blind_m", l.blind_m),
            ("lidar.dropout", l.dropout),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(err(file, k, format!("must not be negative, got {v}")));
            }
        }
        if l.dropout > 1.0 {
            return Err(err(file, "lidar.dropout", "is a probability: at most 1"));
        }
        check_pos(file, "lidar.max_range_m".into(), l.max_range_m)?;
        let qn = l.mount_rotation.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !(0.9..=1.1).contains(&qn) {
            return Err(err(
                file,
                "lidar.mount_rotation",
                "must be a unit quaternion (w, x, y, z)",
            ));
        }
        if l.window_ms == 0 || l.window_ms > p2m_core::dims::MAX_WINDOW_MS {
            return Err(err(
                file,
                "lidar.window_ms",
                format!("must be in 1..={}, got {}", p2m_core::dims::MAX_WINDOW_MS, l.window_ms),
            ));
        }
        for (i, c) in self.columns.iter().enumerate() {
            let k = |n: &str| format!("columns[{i}].{n}");
            check_range(file, k("diameter_m"), c.diameter_m, true)?;
            check_range(file, k("scale"), c.scale, true)?;
            check_range(file, k("height_m"), c.height_m, true)?;
            if let Some(t) = c.tile_m {
                check_pos(file, k("tile_m"), t)?;
            }
            if !(c.min_spacing_m.is_finite() && c.min_spacing_m >= 0.0) {
                return Err(err(file, k("min_spacing_m"), "must not be negative"));
            }
            if !(c.keep_clear_m.is_finite() && c.keep_clear_m >= 0.0) {
                return Err(err(file, k("keep_clear_m"), "must not be negative"));
            }
            if let Some(a) = &c.area {
                check_area(file, &k("area"), a)?;
            }
        }
        for (i, m) in self.movers.iter().enumerate() {
            let k = |n: &str| format!("movers[{i}].{n}");
            check_range(file, k("radius_m"), m.radius_m, true)?;
            if !(m.z_m[0].is_finite() && m.z_m[1] > m.z_m[0]) {
                return Err(err(file, k("z_m"), "must be [bottom, top] with top above bottom"));
            }
            if let Some(v) = m.max_speed_m_s {
                check_pos(file, k("max_speed_m_s"), v)?;
            }
            if let Some(a) = &m.area {
                check_area(file, &k("area"), a)?;
            }
            match &m.motion {
                MotionSpec::Training { speed_m_s, retarget_p, target_half_m } => {
                    check_range(file, k("motion.speed_m_s"), *speed_m_s, true)?;
                    if !(0.0..=1.0).contains(retarget_p) {
                        return Err(err(file, k("motion.retarget_p"), "is a probability: 0 to 1"));
                    }
                    check_pos(file, k("motion.target_half_m"), *target_half_m)?;
                }
                MotionSpec::Benchmark { amplitude_m_s, omega_rad_s } => {
                    check_range(file, k("motion.amplitude_m_s"), *amplitude_m_s, true)?;
                    check_range(file, k("motion.omega_rad_s"), *omega_rad_s, false)?;
                }
                MotionSpec::Walk { speed_m_s, turn_sigma, stop_rate_hz } => {
                    check_range(file, k("motion.speed_m_s"), *speed_m_s, true)?;
                    check_range(file, k("motion.turn_sigma"), [*turn_sigma; 2], false)?;
                    check_range(file, k("motion.stop_rate_hz"), [*stop_rate_hz; 2], false)?;
                }
                MotionSpec::SuddenStop { speed_m_s, stop_rate_hz } => {
                    check_range(file, k("motion.speed_m_s"), *speed_m_s, true)?;
                    check_range(file, k("motion.stop_rate_hz"), [*stop_rate_hz; 2], false)?;
                }
                MotionSpec::Thrown { speed_m_s, lead_m } => {
                    check_range(file, k("motion.speed_m_s"), *speed_m_s, true)?;
                    check_range(file, k("motion.lead_m"), *lead_m, false)?;
                }
            }
        }
        for (i, w) in self.walls.iter().enumerate() {
            let k = |n: &str| format!("walls[{i}].{n}");
            check_pos(file, k("thickness_m"), w.thickness_m)?;
            if !(w.z_m[0].is_finite() && w.z_m[1] > w.z_m[0]) {
                return Err(err(file, k("z_m"), "must be [bottom, top] with top above bottom"));
            }
            let len = (w.to[0] - w.from[0]).hypot(w.to[1] - w.from[1]);
            if !(len.is_finite() && len > 0.0) {
                return Err(err(file, k("to"), "the wall must have a length"));
            }
        }
        Ok(())
    }
}

fn check_area(file: &str, key: &str, a: &AreaSpec) -> Result<(), ScenarioError> {
    let ok = a.x.iter().chain(&a.y).all(|v| v.is_finite()) && a.x[1] > a.x[0] && a.y[1] > a.y[0];
    if ok {
        Ok(())
    } else {
        Err(err(file, key, "must be x = [min, max], y = [min, max] with max above min"))
    }
}
