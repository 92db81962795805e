//! Where the map planner loses what the privileged expert has: the map planner's fan and
//! rollouts ([`p2m_sim::mapplan::plan_among`], memoryless, replanning every tick) on discs
//! built from the true world instead of from the policy input, with one piece of the
//! policy input's view put back at a time.
//!
//! `cargo run --release -p p2m-sim --example planner_probe -- VARIANT ROW [TRIALS] [SEED]`
//! (threads from `THREADS`, default 1)
//!
//! Variants (every obstacle whose height spans the fly height and whose surface is within
//! the map's range, `D_MAX`):
//! - `exact`: true centres, radii and velocities;
//! - `tangential`: the velocity across the line of sight only (what the azimuth flow can
//!   show), moving when that is above the planner's threshold;
//! - `static`: no velocities;
//! - `sector`: only the nearest obstacle of each of the map's 36 azimuth sectors (what the
//!   distance map keeps), true geometry and velocity;
//! - `sector-disc`: those, placed as the map planner reads the map (a disc at the sector's
//!   centre, at the surface's range, its radius a fraction of the sector's chord), true
//!   velocity;
//! - `sector-disc-fill`: `sector-disc` with every sector an obstacle's surface reaches
//!   filled, as in the map, not only the sector of its centre;
//! - `sector-disc-tangential`: as the map planner sees a perfect flow;
//! - `map`: the map planner itself (`p2m bench --controller map-expert --flow
//!   models/flow.p2mm`), through the core pipeline with the paper-layout models (run from
//!   the repository root);
//! - `map-motion`: it, with the discs' true motion ([`p2m_sim::mapplan::know_motion`]);
//! - `map-motion-along`, `map-motion-across`: it, knowing only the part of the discs' true
//!   motion along (across) the line of sight, the other part what the map's flow gives
//!   ([`p2m_sim::mapplan::know_motion_part`]);
//! - `map-check`: `map-motion`, and each tick compares the map's sectors with the truth
//!   (the nearest surface 9 horizontal rays across each sector meet at the fly height):
//!   sectors the map misses, sectors it fills with nothing there, and its range error;
//!   and the elevation flow of each disc's top row against the climb its true range rate
//!   would give a top edge 1.75 m up, in the policy input and in the exact flow of that
//!   cell ([`FlowRecorder`]);
//! - `map-radial-exact`: the map planner with each disc's speed along the line of sight
//!   read from the exact elevation flow of its top row (a point `z` above the drone climbs
//!   by `-z range_rate / (rho^2 + z^2)`), and that speed's error against the truth;
//! - `map-radial`: the same read from the policy input's flow;
//! - `map-error` (with `FLOW`): the map planner reading association's channels, and each
//!   tick the velocity it gives every disc within 6 m against the true velocity of what the
//!   disc shows ([`p2m_sim::mapplan::shown_obstacle`]; a disc no obstacle explains is left
//!   out), across and along the line of sight, rms
//!   over static discs and over moving ones by how association found their cell's motion
//!   ([`p2m_core::assoc::CellMotion`]: none, from its match, as a body); `FIX=static`,
//!   `moving`, `body` or `no-body` plans with the true velocity of that class of disc
//!   instead (`body`, `no-body`: moving discs whose cell moved as a body or did not), which
//!   tells what an estimate better on that class would be worth.
//!
//! `FLOW=association|association-rigid` (either with `-TICKS`) makes `map`, `map-motion`,
//! `map-motion-along` and `map-motion-across` see through motion by association
//! (`p2m_core::assoc`, [`AssocConfig::named`]) behind the shipped range-flow policy's pipeline
//! (`models/policy.p2mm`) instead of the paper-layout models, reading each disc's motion
//! along the line of sight from its change of range, as `p2m bench
//! --controller map-expert-range --flow NAME` does; `map-motion-along` then keeps the
//! association's motion across the line of sight and `map-motion-across` its motion along
//! it, which tells which of the two the planner lacks. `ASSOC_GATE_M` and
//! `ASSOC_MEDIAN_TOL_M` override the named config's gate and median tolerance.
//!
//! The planner's settings are [`MapPlannerParams::default`]'s; the environment variables
//! `GAP_CAP_M`, `CREEP_MARGIN_FRACTION`, `CREEP_MARGIN_MOVER_M`, `CONTINUITY` and
//! `MOVING_MIN_M_S` override those fields, `CRUISE_M_S` and `MOVING_MARGIN_M` the fan's
//! (`GAP_CAP_M=0 CREEP_MARGIN_FRACTION=1` is the planner before the pocket changes), and
//! `TRACE=1` prints where each failed flight ended and, for a collision, the velocities of
//! the obstacle hit (over its last two traced positions) and of the drone, and the
//! obstacle's own and relative velocity split along the line of sight (negative: nearing)
//! and across it.

use p2m_core::dims::{
    D_MAX_M, FINE_H, FLOW_SCALE_EL, FOV_EL_MAX_DEG, FOV_EL_MIN_DEG, MAP_H, MAP_W, POOL, TICK_HZ,
};

use p2m_core::assoc::{AssocConfig, CellMotion};
use p2m_core::nn::Lidar;
use p2m_core::pipeline::FLAG_POLICY_COMMAND;
use p2m_core::qflow::QFlow;
use p2m_core::Associator;
use p2m_sim::bench::{run_row, RunOptions};
use p2m_sim::episode::{Controller, Observation, Outcome};
use p2m_sim::flowgt::{px_per_rad, CellClass, FlowRecorder};
use p2m_sim::mapplan::{
    discs, discs_with_range, know_motion, nearest_return, plan_among, range_channel, row_elevation,
    shown_obstacle, vertical_hold, Disc, MapExpert, MapPlannerParams, MotionPart,
};
use p2m_sim::policy::PolicyController;
use p2m_sim::scenario;
use p2m_sim::world::Footprint;

#[derive(Clone, Copy, PartialEq)]
enum Variant {
    Exact,
    Tangential,
    Static,
    Sector,
    SectorDisc,
    SectorDiscFill,
    SectorDiscTangential,
}

struct Oracle {
    prm: MapPlannerParams,
    variant: Variant,
}

/// The velocity `v` of something at `rel` from the drone, less its part along the line of
/// sight.
fn across(rel: [f64; 2], v: [f64; 2]) -> [f64; 2] {
    let n = rel[0].hypot(rel[1]).max(1e-9);
    let u = [rel[0] / n, rel[1] / n];
    let along = v[0] * u[0] + v[1] * u[1];
    [v[0] - along * u[0], v[1] - along * u[1]]
}

/// A footprint as discs: a cylinder is one; a box is a row of discs as wide as it is thin,
/// at most 0.2 m apart, along its long axis.
fn pieces(fp: &Footprint, pos: [f64; 2]) -> Vec<([f64; 2], f64)> {
    match *fp {
        Footprint::Cylinder { radius } => vec![(pos, radius)],
        Footprint::Box { half, yaw, .. } => {
            let (long, thin, axis) = if half[0] >= half[1] {
                (half[0], half[1], [yaw.cos(), yaw.sin()])
            } else {
                (half[1], half[0], [-yaw.sin(), yaw.cos()])
            };
            let n = (2.0 * long / 0.2).ceil().max(1.0) as usize;
            (0..=n)
                .map(|k| {
                    let s = -long + 2.0 * long * k as f64 / n as f64;
                    ([pos[0] + s * axis[0], pos[1] + s * axis[1]], thin.max(0.05))
                })
                .collect()
        }
    }
}

impl Controller for Oracle {
    fn name(&self) -> String {
        "planner-probe".into()
    }

    fn needs_lidar(&self) -> bool {
        false
    }

    fn reset(&mut self) {}

    fn act(&mut self, obs: &Observation<'_>) -> [f64; 3] {
        let p = obs.position;
        let v = obs.velocity;
        let g = [obs.goal[0] - p[0], obs.goal[1] - p[1]];
        let gn = g[0].hypot(g[1]).max(1e-9);
        let d_max = f64::from(D_MAX_M);
        let sector = std::f64::consts::TAU / MAP_W as f64;
        let sectored = matches!(
            self.variant,
            Variant::Sector
                | Variant::SectorDisc
                | Variant::SectorDiscFill
                | Variant::SectorDiscTangential
        );
        // (surface range, disc) per obstacle, or per sector's nearest.
        let mut nearest: Vec<Option<(f64, Disc)>> = vec![None; MAP_W];
        let mut all = Vec::new();
        for o in &obs.world.obstacles {
            if o.z[0] > p[2] || o.z[1] < p[2] {
                continue;
            }
            for (centre, radius) in pieces(&o.footprint, o.pos) {
                let rel = [centre[0] - p[0], centre[1] - p[1]];
                let range = rel[0].hypot(rel[1]) - radius;
                if range > d_max {
                    continue;
                }
                let vel = match self.variant {
                    Variant::Static => [0.0; 2],
                    Variant::Tangential | Variant::SectorDiscTangential => across(rel, o.vel),
                    _ => o.vel,
                };
                let moving = match self.variant {
                    Variant::Static => false,
                    Variant::Tangential | Variant::SectorDiscTangential => {
                        vel[0].hypot(vel[1]) > self.prm.moving_min_m_s
                    }
                    _ => o.is_dynamic(),
                };
                let disc = Disc { pos: rel, vel, radius, moving };
                if sectored {
                    let theta = rel[1].atan2(rel[0]).rem_euclid(std::f64::consts::TAU);
                    // Every sector its surface reaches, or the one of its centre.
                    let w = if self.variant == Variant::SectorDiscFill {
                        (radius / rel[0].hypot(rel[1]).max(radius)).asin()
                    } else {
                        0.0
                    };
                    let lo = ((theta - w) / sector).floor() as i64;
                    let hi = ((theta + w) / sector).floor() as i64;
                    for i in lo..=hi {
                        let i = i.rem_euclid(MAP_W as i64) as usize;
                        if nearest[i].is_none_or(|(r, _)| range < r) {
                            nearest[i] = Some((range, disc));
                        }
                    }
                } else {
                    all.push(disc);
                }
            }
        }
        if sectored {
            for (i, n) in nearest.iter().enumerate() {
                let Some((range, mut disc)) = *n else { continue };
                if matches!(
                    self.variant,
                    Variant::SectorDisc | Variant::SectorDiscFill | Variant::SectorDiscTangential
                ) {
                    let rho = range.max(0.0);
                    let theta = (i as f64 + 0.5) * sector;
                    disc.pos = [rho * theta.cos(), rho * theta.sin()];
                    disc.radius = self.prm.chord_fraction * rho * (0.5 * sector).sin();
                }
                all.push(disc);
            }
        }
        let a = plan_among(&self.prm, obs.vehicle, &all, [g[0] / gn, g[1] / gn], v);
        [a[0], a[1], vertical_hold(v[2])]
    }
}

/// The map sector a disc is in.
fn sector_of(d: &Disc) -> usize {
    let sector = std::f64::consts::TAU / MAP_W as f64;
    ((d.pos[1].atan2(d.pos[0]).rem_euclid(std::f64::consts::TAU) / sector) as usize).min(MAP_W - 1)
}

/// The highest row of sector `i` whose return is within 1 m of the horizontal range `rho`.
fn top_row(l: &Lidar, i: usize, rho: f64) -> Option<usize> {
    let d_max = f64::from(D_MAX_M);
    (0..MAP_H).rev().find(|&j| {
        let m = f64::from(l[0][i][j]);
        m > 0.0 && (d_max * (1.0 - m.min(1.0)) * row_elevation(j).cos() - rho).abs() < 1.0
    })
}

/// The map planner with each disc's speed along the line of sight read from the
/// elevation flow of its top row: the flow a point on a column's side `z` above the
/// drone climbs by as it nears is `-z range_rate / (rho^2 + z^2)`.
struct Radial {
    eyes: PolicyController<QFlow>,
    prm: MapPlannerParams,
    truth: FlowRecorder,
    /// Read the exact flow of the cell instead of the policy input's.
    exact: bool,
}

impl Controller for Radial {
    fn name(&self) -> String {
        "map-radial".into()
    }

    fn needs_lidar(&self) -> bool {
        true
    }

    fn reset(&mut self) {
        self.eyes.reset();
        self.truth = FlowRecorder::new();
    }

    fn act(&mut self, obs: &Observation<'_>) -> [f64; 3] {
        // The exact flow only where it is read.
        if self.exact {
            self.truth.record(obs.world, obs.position);
        }
        let fallback = self.eyes.act(obs);
        if self.eyes.last_flags() & FLAG_POLICY_COMMAND == 0 {
            return fallback;
        }
        let exact = if self.exact { self.truth.truth() } else { None };
        let l = self.eyes.pipeline().lidar();
        let st = self.eyes.pipeline().state_input();
        let v = [5.0 * f64::from(st[3]), 5.0 * f64::from(st[4]), 5.0 * f64::from(st[5])];
        let mut ds = discs(&self.prm, l, [v[0], v[1]]);
        let mut known = ds.clone();
        know_motion(&mut known, obs.world, obs.position);
        let px_per_rad = px_per_rad().0;
        for (d, k) in ds.iter_mut().zip(&known) {
            let rho = d.pos[0].hypot(d.pos[1]);
            let u = [d.pos[0] / rho, d.pos[1] / rho];
            let i = sector_of(d);
            let Some(j) = top_row(l, i, rho) else { continue };
            // The nearest point of the row's block is on its lowest fine row (a column's
            // side nears the drone downwards).
            let fine = (FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) / FINE_H as f64;
            let el = FOV_EL_MIN_DEG + (POOL * j) as f64 * fine + 0.5 * fine;
            let z = rho * el.to_radians().tan();
            if z < 0.5 {
                continue;
            }
            let el_px = match (&exact, self.exact) {
                (Some(t), true) => f64::from(t.flow.0[0][i][j]),
                (None, true) => continue,
                (_, false) => f64::from(l[1][i][j]) * f64::from(FLOW_SCALE_EL),
            };
            let d_el = el_px / px_per_rad / 0.5;
            let range_rate = -d_el * (rho * rho + z * z) / z;
            let along = range_rate + v[0] * u[0] + v[1] * u[1];
            let true_along = k.vel[0] * u[0] + k.vel[1] * u[1];
            if let Ok(mut r) = RAD.lock() {
                let r = &mut r[usize::from(k.moving)];
                let e = along - true_along;
                r[0] += 1.0;
                r[1] += e;
                r[2] += e * e;
                r[3] += true_along * true_along;
            }
            d.vel = [d.vel[0] + along * u[0], d.vel[1] + along * u[1]];
            d.moving = d.vel[0].hypot(d.vel[1]) > self.prm.moving_min_m_s;
        }
        let g = [f64::from(st[0]), f64::from(st[1])];
        let gn = g[0].hypot(g[1]).max(1e-9);
        let a = plan_among(&self.prm, obs.vehicle, &ds, [g[0] / gn, g[1] / gn], v);
        let a = [a[0], a[1], vertical_hold(v[2])];
        self.eyes.commanded(a);
        a
    }
}

/// `[n, sum err, sum err^2, sum truth^2]` of the line-of-sight speed `map-radial` reads,
/// static and moving discs.
static RAD: std::sync::Mutex<[[f64; 4]; 2]> = std::sync::Mutex::new([[0.0; 4]; 2]);

/// Per-sector comparison counts of `map-check`, over every worker.
static CHECK: std::sync::Mutex<[f64; 6]> = std::sync::Mutex::new([0.0; 6]);

/// Moment sums of the elevation flow at a disc's top row, for static and moving discs:
/// `[1, x, y, z, xx, yy, zz, xy, xz, yz]` with x the top edge's expected motion, y the
/// policy input's flow and z the exact flow of that cell ([`FlowRecorder`]).
static REG: std::sync::Mutex<[[f64; 10]; 2]> = std::sync::Mutex::new([[0.0; 10]; 2]);

/// The map planner knowing the motion, comparing its discs with the truth each tick.
struct Check {
    inner: MapExpert<QFlow>,
    prm: MapPlannerParams,
    truth: FlowRecorder,
}

impl Controller for Check {
    fn name(&self) -> String {
        "map-check".into()
    }

    fn needs_lidar(&self) -> bool {
        true
    }

    fn reset(&mut self) {
        self.inner.reset();
        self.truth = FlowRecorder::new();
    }

    fn act(&mut self, obs: &Observation<'_>) -> [f64; 3] {
        let a = self.inner.act(obs);
        let p = obs.position;
        self.truth.record(obs.world, p);
        let exact = self.truth.truth();
        let l = self.inner.eyes().pipeline().lidar();
        let st = self.inner.eyes().pipeline().state_input();
        let ds = discs(&self.prm, l, [5.0 * f64::from(st[3]), 5.0 * f64::from(st[4])]);
        let sector = std::f64::consts::TAU / MAP_W as f64;
        let d_max = f64::from(D_MAX_M);
        // [sectors with truth, missed, phantom, both, sum |err|, sum err]
        let mut c = [0.0; 6];
        for i in 0..MAP_W {
            let mut truth = f64::INFINITY;
            for k in 0..9 {
                let a = (i as f64 + (k as f64 + 0.5) / 9.0) * sector;
                let u = [a.cos(), a.sin()];
                for o in &obs.world.obstacles {
                    if o.z[0] > p[2] || o.z[1] < p[2] {
                        continue;
                    }
                    if let Some((t0, _)) = o.footprint.ray([p[0] - o.pos[0], p[1] - o.pos[1]], u) {
                        truth = truth.min(t0.max(0.0));
                    }
                }
            }
            let theta = (i as f64 + 0.5) * sector;
            let map = ds
                .iter()
                .find(|d| {
                    (d.pos[1].atan2(d.pos[0]).rem_euclid(std::f64::consts::TAU) - theta).abs()
                        < 1e-6
                })
                .map(|d| d.pos[0].hypot(d.pos[1]));
            let seen = truth < d_max;
            c[0] += f64::from(u8::from(seen));
            match (seen, map) {
                (true, None) => c[1] += 1.0,
                (false, Some(_)) => c[2] += 1.0,
                (true, Some(m)) => {
                    c[3] += 1.0;
                    c[4] += (m - truth).abs();
                    c[5] += m - truth;
                }
                (false, None) => {}
            }
        }
        if let Ok(mut g) = CHECK.lock() {
            for (g, c) in g.iter_mut().zip(c) {
                *g += c;
            }
        }
        // The elevation flow at each disc's top row against the elevation motion its range
        // rate would give a top edge 1.75 m above the drone (over the 0.5 s pair spacing).
        let mut known = ds.clone();
        know_motion(&mut known, obs.world, p);
        let v = obs.velocity;
        let px_per_rad = px_per_rad().0;
        for (d, k) in ds.iter().zip(&known) {
            let rho = d.pos[0].hypot(d.pos[1]);
            let u = [d.pos[0] / rho, d.pos[1] / rho];
            // Negative while it nears.
            let range_rate = (k.vel[0] - v[0]) * u[0] + (k.vel[1] - v[1]) * u[1];
            let i = sector_of(d);
            let Some(j) = top_row(l, i, rho) else { continue };
            let Some(t) = &exact else { continue };
            if t.class[i][j] == CellClass::Empty {
                continue;
            }
            let el_px = f64::from(l[1][i][j]) * f64::from(FLOW_SCALE_EL);
            let gt = f64::from(t.flow.0[0][i][j]);
            let h = 1.75;
            let expect = -h * range_rate / (rho * rho + h * h) * 0.5 * px_per_rad;
            if let Ok(mut r) = REG.lock() {
                let r = &mut r[usize::from(k.moving)];
                let (x, y, z) = (expect, el_px, gt);
                for (a, b) in
                    r.iter_mut().zip([1.0, x, y, z, x * x, y * y, z * z, x * y, x * z, y * z])
                {
                    *a += b;
                }
            }
        }
        a
    }
}

/// The discs `map-error` scores: those within this range of the drone, m.
const ERROR_NEAR_M: f64 = 6.0;

/// `map-error`'s classes of disc: static; moving, by how association found its cell's
/// motion ([`CellMotion`]).
const ERROR_CLASSES: [&str; 4] =
    ["static", "moving, no match", "moving, from its match", "moving, as a body"];

/// Per class of [`ERROR_CLASSES`]: `[n, sum err^2 across, sum err^2 along, sum truth^2
/// across, sum truth^2 along, n and sum err^2 across where that error is over 1 m/s]` of
/// the velocities `map-error` reads, over every worker.
static ERR: std::sync::Mutex<[[f64; 7]; 4]> = std::sync::Mutex::new([[0.0; 7]; 4]);

/// Which of `map-error`'s discs fly with their true motion (`FIX`).
#[derive(Clone, Copy, PartialEq)]
enum Fix {
    None,
    Static,
    Moving,
    /// Moving discs whose cell association moved as a body.
    Body,
    /// Moving discs whose cell it did not.
    NoBody,
}

/// The map planner reading association's channels, scoring each tick the velocity it
/// gives each disc within [`ERROR_NEAR_M`] against the true velocity of what the disc
/// shows ([`shown_obstacle`]; a disc no obstacle explains is left out), across and along
/// the line of sight; with `fix` it plans with the true velocity of one class of disc
/// instead.
struct MotionError {
    inner: MapExpert<Associator>,
    prm: MapPlannerParams,
    fix: Fix,
}

impl Controller for MotionError {
    fn name(&self) -> String {
        "map-error".into()
    }

    fn needs_lidar(&self) -> bool {
        true
    }

    fn reset(&mut self) {
        self.inner.reset();
    }

    fn act(&mut self, obs: &Observation<'_>) -> [f64; 3] {
        let a = self.inner.act(obs);
        let eyes = self.inner.eyes();
        if eyes.last_flags() & FLAG_POLICY_COMMAND == 0 {
            return a;
        }
        let pipe = eyes.pipeline();
        let (l, st) = (pipe.lidar(), pipe.state_input());
        let v = [5.0 * f64::from(st[3]), 5.0 * f64::from(st[4]), 5.0 * f64::from(st[5])];
        let ds = discs_with_range(&self.prm, l, [v[0], v[1]], Some(&range_channel(pipe.flow())));
        let assoc = pipe.flow().estimator();
        let mut e = [[0.0; 7]; 4];
        let mut planned = ds.clone();
        for (d, p) in ds.iter().zip(&mut planned) {
            let rho = d.pos[0].hypot(d.pos[1]);
            // What no obstacle explains has no truth to score against or plan with (nor
            // has a disc on the drone, whose sector is not known).
            let Some(o) = shown_obstacle(d, obs.world, obs.position) else { continue };
            if rho < 1e-6 {
                continue;
            }
            let i = sector_of(d);
            // The cell the disc was read from.
            let j = nearest_return(l, i);
            let how = j.map_or(CellMotion::None, |(_, j)| assoc.cell_motion(i, j));
            let class = match (o.is_dynamic(), how) {
                (false, _) => 0,
                (true, CellMotion::None) => 1,
                (true, CellMotion::Match) => 2,
                (true, CellMotion::Body) => 3,
            };
            let take = match self.fix {
                Fix::None => false,
                Fix::Static => class == 0,
                Fix::Moving => class > 0,
                Fix::Body => class == 3,
                Fix::NoBody => class == 1 || class == 2,
            };
            if take {
                (p.vel, p.moving) = (o.vel, o.is_dynamic());
            }
            if rho > ERROR_NEAR_M {
                continue;
            }
            let (u, t) = ([d.pos[0] / rho, d.pos[1] / rho], [-d.pos[1] / rho, d.pos[0] / rho]);
            let dot = |x: [f64; 2], y: [f64; 2]| x[0] * y[0] + x[1] * y[1];
            let (ta, tr) = (dot(o.vel, t), dot(o.vel, u));
            let (ea, er) = (dot(d.vel, t) - ta, dot(d.vel, u) - tr);
            let big = f64::from(u8::from(ea.abs() > 1.0));
            let x = [1.0, ea * ea, er * er, ta * ta, tr * tr, big, big * ea * ea];
            e[class].iter_mut().zip(x).for_each(|(s, x)| *s += x);
        }
        if let Ok(mut g) = ERR.lock() {
            g.iter_mut().flatten().zip(e.iter().flatten()).for_each(|(g, e)| *g += e);
        }
        if self.fix == Fix::None {
            return a;
        }
        let g = [f64::from(st[0]), f64::from(st[1])];
        let gn = g[0].hypot(g[1]);
        // As the planner does: hover where the goal direction or the velocity is unknown.
        if gn.is_nan() || gn <= 1e-6 || !v.iter().all(|x| x.is_finite()) {
            return a;
        }
        // The pipeline keeps the planner's own command as its last action: the planner
        // reads no last action.
        plan_among(&self.prm, obs.vehicle, &planned, [g[0] / gn, g[1] / gn], v)
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: planner_probe VARIANT ROW [TRIALS] [SEED]";
    let check = args.first().map(String::as_str) == Some("map-check");
    let error = args.first().map(String::as_str) == Some("map-error");
    let fix = match std::env::var("FIX").as_deref() {
        Err(std::env::VarError::NotPresent) | Ok("") => Fix::None,
        Ok(_) | Err(_) if !error => {
            eprintln!("FIX is map-error's");
            std::process::exit(2);
        }
        Ok("static") => Fix::Static,
        Ok("moving") => Fix::Moving,
        Ok("body") => Fix::Body,
        Ok("no-body") => Fix::NoBody,
        Ok(f) => {
            eprintln!("FIX={f}: one of static, moving, body, no-body");
            std::process::exit(2);
        }
        Err(e) => {
            eprintln!("FIX: {e}");
            std::process::exit(2);
        }
    };
    if error && std::env::var_os("FLOW").is_none() {
        eprintln!("map-error reads association's channels: set FLOW");
        std::process::exit(2);
    }
    let radial = match args.first().map(String::as_str) {
        Some("map-radial-exact") => Some(true),
        Some("map-radial") => Some(false),
        _ => None,
    };
    let (map, motion) = match args.first().map(String::as_str) {
        Some("map" | "map-radial" | "map-radial-exact" | "map-error") => (true, false),
        Some("map-motion" | "map-check" | "map-motion-along" | "map-motion-across") => (true, true),
        _ => (false, false),
    };
    let part = match args.first().map(String::as_str) {
        Some("map-motion-along") => MotionPart::Along,
        Some("map-motion-across") => MotionPart::Across,
        _ => MotionPart::All,
    };
    let variant = match args.first().map(String::as_str) {
        _ if map => Variant::Exact,
        Some("exact") => Variant::Exact,
        Some("tangential") => Variant::Tangential,
        Some("static") => Variant::Static,
        Some("sector") => Variant::Sector,
        Some("sector-disc") => Variant::SectorDisc,
        Some("sector-disc-fill") => Variant::SectorDiscFill,
        Some("sector-disc-tangential") => Variant::SectorDiscTangential,
        _ => {
            eprintln!("{usage}");
            std::process::exit(2);
        }
    };
    let Some(row) = args.get(1) else {
        eprintln!("{usage}");
        std::process::exit(2);
    };
    let scn = match scenario::builtin(row) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("{row}: {e}");
            std::process::exit(2);
        }
    };
    let trials = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(30);
    let seed = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(0);
    let threads = std::env::var("THREADS").ok().and_then(|s| s.parse().ok()).unwrap_or(1);
    let traced = if std::env::var_os("TRACE").is_some() { trials } else { 0 };
    let opts = RunOptions { trials, seed, threads, traced };
    let mut prm = MapPlannerParams::default();
    let env = |name: &str, to: &mut f64| {
        if let Ok(s) = std::env::var(name) {
            *to = s.parse().unwrap_or_else(|e| panic!("{name}={s}: {e}"));
        }
    };
    env("GAP_CAP_M", &mut prm.gap_cap_m);
    env("CREEP_MARGIN_FRACTION", &mut prm.creep_margin_fraction);
    env("CREEP_MARGIN_MOVER_M", &mut prm.creep_margin_mover_m);
    env("CRUISE_M_S", &mut prm.plan.cruise_m_s);
    env("CONTINUITY", &mut prm.continuity);
    env("MOVING_MIN_M_S", &mut prm.moving_min_m_s);
    env("MOVING_MARGIN_M", &mut prm.plan.moving_margin_m);
    let read = |f: &str| std::fs::read(f).unwrap_or_else(|e| panic!("{f}: {e}"));
    let assoc = std::env::var("FLOW").ok().map(|f| {
        let mut cfg = AssocConfig::named(&f)
            .unwrap_or_else(|| panic!("FLOW={f}{}", AssocConfig::name_hint(&f)));
        let (mut gate, mut tol) = (f64::from(cfg.gate_m), f64::from(cfg.median_tol_m));
        env("ASSOC_GATE_M", &mut gate);
        env("ASSOC_MEDIAN_TOL_M", &mut tol);
        (cfg.gate_m, cfg.median_tol_m) = (gate as f32, tol as f32);
        assert!(cfg.is_valid(), "ASSOC_*: {cfg:?} is out of range");
        cfg
    });
    let models = map.then(|| match assoc {
        Some(_) => (read("models/policy.p2mm"), Vec::new()),
        None => (read("models/paper/policy.p2mm"), read("models/flow.p2mm")),
    });
    let lidar = scn.lidar;
    let make = move || -> Box<dyn Controller> {
        match (&models, assoc) {
            (Some((policy, _)), Some(cfg)) => {
                let est = Associator::new(cfg).expect("a named config is valid");
                let eyes = PolicyController::with_estimator("map", policy, &lidar, est)
                    .expect("the policy loads");
                let mut m = MapExpert::new(prm, eyes);
                m.reads_range = true;
                m.range_channel = true;
                m.knows_motion = motion;
                m.known_part = part;
                if error {
                    return Box::new(MotionError { inner: m, prm, fix });
                }
                Box::new(m)
            }
            (Some((policy, flow)), None) => {
                let mut net = Box::new(QFlow::ZERO);
                net.load(flow).expect("the flow model loads");
                let eyes = PolicyController::with_estimator("map", policy, &lidar, *net)
                    .expect("the policy loads");
                if let Some(exact) = radial {
                    return Box::new(Radial { eyes, prm, truth: FlowRecorder::new(), exact });
                }
                let mut m = MapExpert::new(prm, eyes);
                m.knows_motion = motion;
                m.known_part = part;
                if check {
                    Box::new(Check { inner: m, prm, truth: FlowRecorder::new() })
                } else {
                    Box::new(m)
                }
            }
            (None, _) => Box::new(Oracle { prm, variant }),
        }
    };
    let flights = run_row(&scn, &opts, &make, &|| {});
    let ok = flights.iter().filter(|f| f.outcome == Outcome::Success).count();
    let mut fails = std::collections::BTreeMap::new();
    for f in &flights {
        if f.outcome != Outcome::Success {
            *fails.entry(format!("{:?}", f.outcome)).or_insert(0) += 1;
        }
    }
    println!("{} {row}: {ok}/{trials} success, failures {fails:?}", args[0]);
    for f in &flights {
        let Some(t) = f.trace.as_ref().filter(|_| f.outcome != Outcome::Success) else {
            continue;
        };
        let end = t.drone.last().copied().unwrap_or_default();
        let back = t.drone.len().saturating_sub(500);
        let then = t.drone.get(back).copied().unwrap_or_default();
        println!(
            "  {:?} after {:.1} s at ({:.1}, {:.1}); 10 s before at ({:.1}, {:.1})",
            f.outcome, f.duration_s, end[0], end[1], then[0], then[1]
        );
        if let (Some(id), [.., o1, o2]) = (f.collided_with, t.obstacles.as_slice()) {
            let id = id as usize;
            let dt = p2m_sim::episode::TRACE_EVERY as f64 / f64::from(TICK_HZ);
            let ov = [(o2[id][0] - o1[id][0]) / dt, (o2[id][1] - o1[id][1]) / dt];
            let n = t.drone.len();
            let back = p2m_sim::episode::TRACE_EVERY;
            let dv = if n > back {
                let a = t.drone[n - 1 - back];
                [(end[0] - a[0]) / dt, (end[1] - a[1]) / dt]
            } else {
                [0.0; 2]
            };
            let los = [o2[id][0] - end[0], o2[id][1] - end[1]];
            let l = los[0].hypot(los[1]).max(1e-9);
            let u = [los[0] / l, los[1] / l];
            let rel = [ov[0] - dv[0], ov[1] - dv[1]];
            println!(
                "    hit #{id}: obstacle v ({:.2}, {:.2}) |{:.2}|, drone v ({:.2}, {:.2}) |{:.2}|, rel radial {:.2} lateral {:.2}, obstacle radial {:.2} lateral {:.2}",
                ov[0], ov[1], ov[0].hypot(ov[1]), dv[0], dv[1], dv[0].hypot(dv[1]),
                rel[0] * u[0] + rel[1] * u[1], -rel[0] * u[1] + rel[1] * u[0],
                ov[0] * u[0] + ov[1] * u[1], -ov[0] * u[1] + ov[1] * u[0]
            );
        }
    }
    if radial.is_some() {
        let r = RAD.lock().map(|g| *g).unwrap_or_default();
        for (name, [n, e, ee, tt]) in ["static", "moving"].iter().zip(r) {
            println!(
                "{name} discs: {n:.0}; speed along the line of sight read: mean error {:.3} m/s, \
                 rms error {:.3} m/s, rms truth {:.3} m/s",
                e / n,
                (ee / n).sqrt(),
                (tt / n).sqrt()
            );
        }
    }
    if error {
        let r = ERR.lock().map(|g| *g).unwrap_or_default();
        for (name, [n, ea, er, ta, tr, nb, eb]) in ERROR_CLASSES.iter().zip(r) {
            let rms = |x: f64| (x / n.max(1.0)).sqrt();
            println!(
                "{name} discs within {ERROR_NEAR_M} m: {n:.0}; velocity read, rms error across \
                 the line of sight {:.3} m/s ({:.0} % of them over 1 m/s off, {:.0} % of its \
                 square), along it {:.3} m/s; truth rms {:.3}, {:.3} m/s",
                rms(ea),
                100.0 * nb / n.max(1.0),
                100.0 * eb / ea.max(1e-12),
                rms(er),
                rms(ta),
                rms(tr)
            );
        }
    }
    if check {
        let c = CHECK.lock().map(|g| *g).unwrap_or_default();
        println!(
            "sectors with a surface within range: {:.0}; the map misses {:.1} %, fills {:.0} more with \
             nothing there; range error where both: mean {:.3} m, mean |err| {:.3} m",
            c[0],
            100.0 * c[1] / c[0].max(1.0),
            c[2],
            c[5] / c[3].max(1.0),
            c[4] / c[3].max(1.0)
        );
        let r = REG.lock().map(|g| *g).unwrap_or_default();
        for (name, [n, x, y, z, xx, yy, zz, xy, xz, yz]) in ["static", "moving"].iter().zip(r) {
            let (mx, my, mz) = (x / n, y / n, z / n);
            let (vx, vy, vz) = (xx / n - mx * mx, yy / n - my * my, zz / n - mz * mz);
            let (cxy, cxz, cyz) = (xy / n - mx * my, xz / n - mx * mz, yz / n - my * mz);
            println!(
                "{name} discs: {n:.0}; top-row elevation flow: sd {:.3} px expected for the top \
                 edge, {:.3} exact, {:.3} input; correlation expected-exact {:.3}, \
                 expected-input {:.3}, exact-input {:.3}; input on exact: slope {:.3}, \
                 rms difference {:.3} px",
                vx.sqrt(),
                vz.sqrt(),
                vy.sqrt(),
                cxz / (vx * vz).sqrt(),
                cxy / (vx * vy).sqrt(),
                cyz / (vy * vz).sqrt(),
                cyz / vz,
                ((yy - 2.0 * yz + zz) / n).sqrt()
            );
        }
    }
}
