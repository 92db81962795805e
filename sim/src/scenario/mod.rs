//! Scenario files (TOML): the field, the flight, the vehicle, the sensor and the obstacle
//! generators. [`Scenario::parse`] refuses a typo, an unknown motion model or a value out of
//! range with a message naming the file and the key; [`Scenario::instantiate`] draws one
//! trial's world from a seed.
//!
//! ```toml
//! name = "t1-7d7s"
//! about = "Table I: 7 dynamic + 7 static columns"
//!
//! [field]                      # the area obstacles live in, m
//! x = [-5.0, 5.0]
//! y = [-12.5, 12.5]
//! side_walls = true            # walls along both long sides
//!
//! [flight]
//! start = [0.0, -15.0, 2.0]
//! goal = [0.0, 15.0, 2.0]
//!
//! [[columns]]                  # static columns: diameter = w * s
//! count = 7
//! diameter_m = [0.5, 0.7]
//! scale = [0.5, 1.5]
//! height_m = [3.5, 4.0]
//!
//! [[movers]]                   # moving cylinders
//! count = 7
//! radius_m = [0.4, 0.5]
//! motion = { model = "benchmark", amplitude_m_s = [0.34, 1.68], omega_rad_s = [0.0, 2.0] }
//! ```

use serde::Deserialize;
use std::fmt;
use std::path::Path;

use crate::lidar::Mid360Params;
use crate::vehicle::VehicleParams;
use crate::world::Rect;

mod check;
mod instantiate;

pub use instantiate::Instance;

use check::err;

/// Why a scenario was refused: the file and what is wrong with which key.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioError {
    /// The file (or the name given to [`Scenario::parse`]).
    pub file: String,
    /// The key, dotted (`movers[0].motion.model`), empty when the file itself is unreadable.
    pub key: String,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for ScenarioError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.key.is_empty() {
            write!(f, "{}: {}", self.file, self.message)
        } else {
            write!(f, "{}: key `{}`: {}", self.file, self.key, self.message)
        }
    }
}

impl std::error::Error for ScenarioError {}

fn default_max_steps() -> u32 {
    3000
}
fn default_wall_height() -> f64 {
    4.0
}
fn default_thickness() -> f64 {
    0.2
}
fn default_one() -> f64 {
    1.0
}
fn default_sides() -> u8 {
    1
}
fn default_scale() -> [f64; 2] {
    [1.0, 1.0]
}
fn default_height() -> [f64; 2] {
    [3.5, 4.0]
}
fn default_mover_z() -> [f64; 2] {
    [0.0, 4.0]
}
fn default_spacing() -> f64 {
    0.8
}
fn default_clear() -> f64 {
    2.0
}

/// A scenario file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Its name (the benchmark row).
    pub name: String,
    /// One line about it.
    #[serde(default)]
    pub about: String,
    /// Episode length limit, ticks of 0.02 s.
    #[serde(default = "default_max_steps")]
    pub max_steps: u32,
    /// The field.
    pub field: FieldSpec,
    /// Start and goal.
    pub flight: FlightSpec,
    /// The vehicle.
    #[serde(default)]
    pub vehicle: VehicleParams,
    /// The Mid-360 emulation and the pipeline's point window.
    #[serde(default)]
    pub lidar: Mid360Params,
    /// Static column generators.
    #[serde(default)]
    pub columns: Vec<ColumnsSpec>,
    /// Moving cylinder generators.
    #[serde(default)]
    pub movers: Vec<MoversSpec>,
    /// Walls.
    #[serde(default)]
    pub walls: Vec<WallSpec>,
}

/// `[field]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldSpec {
    /// `[min, max]` x, m.
    pub x: [f64; 2],
    /// `[min, max]` y, m.
    pub y: [f64; 2],
    /// Walls along both sides parallel to y, spanning the flight.
    #[serde(default)]
    pub side_walls: bool,
    /// Their height, m.
    #[serde(default = "default_wall_height")]
    pub wall_height_m: f64,
}

impl FieldSpec {
    /// The field as a rectangle.
    pub fn rect(&self) -> Rect {
        Rect { x: self.x, y: self.y }
    }
}

/// `[flight]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlightSpec {
    /// Start, m.
    pub start: [f64; 3],
    /// Goal, m.
    pub goal: [f64; 3],
    /// Starts spread uniformly over this width across the flight direction, m.
    #[serde(default)]
    pub start_spread_m: f64,
    /// Goals likewise, m.
    #[serde(default)]
    pub goal_spread_m: f64,
    /// 1: as written; 4: rotated about the origin by a random multiple of 90 degrees.
    #[serde(default = "default_sides")]
    pub sides: u8,
    /// Success radius around the goal, m.
    #[serde(default = "default_one")]
    pub goal_radius_m: f64,
    /// Initial tilt, uniform up to this, degrees (an initial acceleration).
    #[serde(default)]
    pub initial_tilt_deg: f64,
}

/// The shape of static columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ColumnShape {
    /// Round.
    #[default]
    Cylinder,
    /// Square, random yaw.
    Box,
}

/// An area: `[min, max]` x and y, m.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AreaSpec {
    /// x range.
    pub x: [f64; 2],
    /// y range.
    pub y: [f64; 2],
}

/// `[[columns]]`: static columns.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColumnsSpec {
    /// How many (per tile when `tile_m` is set).
    pub count: u32,
    /// Round or square.
    #[serde(default)]
    pub shape: ColumnShape,
    /// Base diameter (or width) range `w`, m.
    pub diameter_m: [f64; 2],
    /// Scale range `s`: diameter = w * s.
    #[serde(default = "default_scale")]
    pub scale: [f64; 2],
    /// Height range, m.
    #[serde(default = "default_height")]
    pub height_m: [f64; 2],
    /// Where (default: the field).
    pub area: Option<AreaSpec>,
    /// Split the area into square tiles of this side, `count` columns in each.
    pub tile_m: Option<f64>,
    /// Smallest distance between column centres, m.
    #[serde(default = "default_spacing")]
    pub min_spacing_m: f64,
    /// Smallest distance from the start and the goal, m.
    #[serde(default = "default_clear")]
    pub keep_clear_m: f64,
}

/// A motion model and its parameter ranges.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "model", rename_all = "kebab-case", deny_unknown_fields)]
pub enum MotionSpec {
    /// P2M's training motion.
    Training {
        /// Speed range, m/s.
        speed_m_s: [f64; 2],
        /// Re-aim probability on leaving the area.
        #[serde(default = "half")]
        retarget_p: f64,
        /// Half side of the central square the drone must be in to be aimed at, m.
        #[serde(default = "ten")]
        target_half_m: f64,
    },
    /// The benchmark's sinusoidal motion.
    Benchmark {
        /// |A| range, m/s.
        amplitude_m_s: [f64; 2],
        /// w range, rad/s.
        omega_rad_s: [f64; 2],
    },
    /// Pedestrian-like random walk with stops.
    Walk {
        /// Speed range, m/s.
        speed_m_s: [f64; 2],
        /// Heading diffusion, rad/sqrt(s).
        #[serde(default = "default_turn")]
        turn_sigma: f64,
        /// Stops per second.
        #[serde(default = "default_stop")]
        stop_rate_hz: f64,
    },
    /// Linear, stopping dead at random moments.
    SuddenStop {
        /// Speed range, m/s.
        speed_m_s: [f64; 2],
        /// Stops per second.
        #[serde(default = "default_stop")]
        stop_rate_hz: f64,
    },
    /// Fast crossings aimed ahead of the drone.
    Thrown {
        /// Speed range, m/s.
        speed_m_s: [f64; 2],
        /// Lead range ahead of the drone, m.
        lead_m: [f64; 2],
    },
}

fn half() -> f64 {
    0.5
}
fn ten() -> f64 {
    10.0
}
fn default_turn() -> f64 {
    0.6
}
fn default_stop() -> f64 {
    0.3
}

/// `[[movers]]`: moving cylinders.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MoversSpec {
    /// How many.
    pub count: u32,
    /// Radius range, m.
    pub radius_m: [f64; 2],
    /// Height interval, m.
    #[serde(default = "default_mover_z")]
    pub z_m: [f64; 2],
    /// Where they start and move (default: the field).
    pub area: Option<AreaSpec>,
    /// Speed cap, m/s (Table II's rows).
    pub max_speed_m_s: Option<f64>,
    /// How they move.
    pub motion: MotionSpec,
}

/// `[[walls]]`: a straight wall.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WallSpec {
    /// One end, m.
    pub from: [f64; 2],
    /// The other end, m.
    pub to: [f64; 2],
    /// Thickness, m.
    #[serde(default = "default_thickness")]
    pub thickness_m: f64,
    /// Height interval, m.
    pub z_m: [f64; 2],
}

impl Scenario {
    /// Reads and checks a scenario file.
    ///
    /// # Errors
    /// A [`ScenarioError`] naming the file and the key.
    pub fn load(path: &Path) -> Result<Scenario, ScenarioError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| err(&name, "", format!("cannot read: {e}")))?;
        Scenario::parse(&text, &name)
    }

    /// Parses and checks scenario text; `file` names it in errors.
    ///
    /// # Errors
    /// A [`ScenarioError`] naming `file` and the key.
    pub fn parse(text: &str, file: &str) -> Result<Scenario, ScenarioError> {
        let de = toml::Deserializer::new(text);
        let s: Scenario = serde_path_to_error::deserialize(de).map_err(|e| {
            let key = e.path().to_string();
            let inner = e.into_inner();
            // toml's message carries the line and a snippet; keep its first line and the
            // explanation.
            let msg = inner.message().to_string();
            let line = inner.span().map(|s| text[..s.start.min(text.len())].lines().count().max(1));
            let msg = match line {
                Some(l) => format!("{msg} (line {l})"),
                None => msg,
            };
            err(file, if key == "." { String::new() } else { key }, msg)
        })?;
        s.check(file)?;
        Ok(s)
    }
}

/// The scenario files shipped in `sim/scenarios/`, compiled in: `(name, text)`.
pub const BUILTIN: &[(&str, &str)] = &[
    ("training", include_str!("../../scenarios/training.toml")),
    ("t1-7d7s", include_str!("../../scenarios/t1-7d7s.toml")),
    ("t1-13d13s", include_str!("../../scenarios/t1-13d13s.toml")),
    ("t1-25d19s", include_str!("../../scenarios/t1-25d19s.toml")),
    ("t1-25d", include_str!("../../scenarios/t1-25d.toml")),
    ("t1-44s", include_str!("../../scenarios/t1-44s.toml")),
    ("t2-slow", include_str!("../../scenarios/t2-slow.toml")),
    ("t2-medium", include_str!("../../scenarios/t2-medium.toml")),
    ("t2-fast", include_str!("../../scenarios/t2-fast.toml")),
    ("held-walk", include_str!("../../scenarios/held-walk.toml")),
    ("held-walk-tall", include_str!("../../scenarios/held-walk-tall.toml")),
    ("held-stop", include_str!("../../scenarios/held-stop.toml")),
    ("held-thrown", include_str!("../../scenarios/held-thrown.toml")),
];

/// The benchmark rows of Tables I and II, in order.
pub const ROWS: &[&str] =
    &["t1-7d7s", "t1-13d13s", "t1-25d19s", "t1-25d", "t1-44s", "t2-slow", "t2-medium", "t2-fast"];

/// A shipped scenario by name.
///
/// # Errors
/// When there is none of that name (the message lists them).
pub fn builtin(name: &str) -> Result<Scenario, ScenarioError> {
    let (_, text) = BUILTIN.iter().find(|(n, _)| *n == name).ok_or_else(|| {
        let names: Vec<&str> = BUILTIN.iter().map(|(n, _)| *n).collect();
        err(name, "", format!("no such scenario; the shipped ones are {}", names.join(", ")))
    })?;
    Scenario::parse(text, &format!("sim/scenarios/{name}.toml"))
}
