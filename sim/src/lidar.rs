//! The two LiDAR models and the ray casting behind them.
//!
//! Every obstacle is a vertical extrusion, so a ray is cast in two steps: intersect its
//! horizontal direction with the footprints of the obstacles whose azimuth span covers the ray
//! (a [`Scene`] lists them per 3.33-degree column), then take the first footprint whose height
//! interval the ray is inside of, entering through a side, the bottom or the top. The ground
//! is the plane z = 0.
//!
//! - [`GridCaster`]: one ray through the centre of each fine cell (108 x 18) from the drone,
//!   world-aligned axes, as the reference trains; it yields the [`FineGrid`] directly.
//! - [`Mid360`]: an emulation of the Livox Mid-360: 200 000 shots/s, 96-point packets every
//!   0.48 ms with the first shot's timestamp, shots 5 us apart, a body-mounted sensor (so the
//!   vehicle tilt moves its field of view), range noise, dropouts, the 0.1 m blind zone and
//!   points the sensor could not range sent as (0, 0, 0), as the real one does. Its scan
//!   pattern is ours (the real pattern is unpublished): four heads 90 degrees apart turning
//!   at 10 rev/s, each shot's elevation taken from a golden-ratio sequence over the FOV, so
//!   the pattern never repeats and 100 ms covers every cell several times.
//!
//! Both report, for every return, the object it hit ([`crate::world::GROUND_ID`] for the
//! ground) and where, for exact ground-truth flow.

use p2m_core::dims::{
    D_MAX_M, FINE_H, FINE_W, FOV_EL_MAX_DEG, FOV_EL_MIN_DEG, HEIGHT_HI_M, HEIGHT_LO_M,
};
use p2m_core::image::FineGrid;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

use crate::world::{len2, Footprint, World, GROUND_ID, NO_OBJECT};

const COL_RAD: f64 = TAU / FINE_W as f64;

#[derive(Debug, Clone, Copy)]
struct Cand {
    id: u32,
    fp: Footprint,
    pos: [f64; 2],
    vel: [f64; 2],
    z: [f64; 2],
}

/// The obstacles near the drone at one instant, listed per azimuth column for casting.
/// Reused from tick to tick without allocating once warm.
#[derive(Debug, Clone)]
pub struct Scene {
    cands: Vec<Cand>,
    columns: Vec<Vec<u16>>,
    time_s: f64,
}

impl Default for Scene {
    fn default() -> Self {
        Self::new()
    }
}

/// Azimuth column of `az` (radians, any value).
#[inline]
fn column_of(az: f64) -> usize {
    let c = (az.rem_euclid(TAU) / COL_RAD) as usize;
    c.min(FINE_W - 1)
}

impl Scene {
    /// An empty scene.
    pub fn new() -> Self {
        Scene { cands: Vec::new(), columns: vec![Vec::new(); FINE_W], time_s: 0.0 }
    }

    /// Lists the obstacles that rays from around `origin` (within `slack` metres of it,
    /// horizontally) could hit within `radius`, over the next `horizon_s` seconds of
    /// constant-velocity motion.
    pub fn gather(
        &mut self,
        world: &World,
        origin: [f64; 2],
        radius: f64,
        slack: f64,
        horizon_s: f64,
    ) {
        self.cands.clear();
        for c in &mut self.columns {
            c.clear();
        }
        self.time_s = world.time_s;
        for o in &world.obstacles {
            let reach = o.footprint.bounding_radius() + len2(o.vel[0], o.vel[1]) * horizon_s;
            let d = [o.pos[0] - origin[0], o.pos[1] - origin[1]];
            let rho = len2(d[0], d[1]);
            if rho - reach > radius + slack {
                continue;
            }
            let Ok(idx) = u16::try_from(self.cands.len()) else { break };
            self.cands.push(Cand { id: o.id, fp: o.footprint, pos: o.pos, vel: o.vel, z: o.z });
            let r = reach + slack;
            if rho <= r * 1.0001 + 1e-6 {
                for c in &mut self.columns {
                    c.push(idx);
                }
                continue;
            }
            // The span of azimuths the footprint covers from anywhere within `slack`,
            // widened by half a column so any ray inside a column is covered.
            let half = (r / rho).asin() + 0.5 * COL_RAD + 1e-9;
            let centre = d[1].atan2(d[0]);
            let n = ((2.0 * half / COL_RAD).ceil() as usize + 1).min(FINE_W);
            let first = column_of(centre - half);
            for k in 0..n {
                self.columns[(first + k) % FINE_W].push(idx);
            }
        }
    }

    /// Casts one ray from `o` along the unit `d`, `dt` seconds after the scene's instant:
    /// the range to the first surface (at most `max_range`) and the object, or
    /// `(max_range, NO_OBJECT)`.
    #[inline]
    pub fn cast(&self, o: [f64; 3], d: [f64; 3], max_range: f64, dt: f64) -> (f64, u32) {
        let h = len2(d[0], d[1]);
        let mut best_s = f64::INFINITY;
        let mut best_id = NO_OBJECT;
        if d[2] < 0.0 && o[2] >= 0.0 {
            // Ground, in range units (distance along the ray).
            best_s = o[2] / -d[2];
            best_id = GROUND_ID;
        }
        if h > 1e-9 {
            let u = [d[0] / h, d[1] / h];
            let slope = d[2] / h;
            let mut best_t = best_s * h;
            let col = &self.columns[column_of(d[1].atan2(d[0]))];
            for &i in col {
                let c = &self.cands[i as usize];
                let rel = [o[0] - (c.pos[0] + c.vel[0] * dt), o[1] - (c.pos[1] + c.vel[1] * dt)];
                if let Some(t) = entry(&c.fp, c.z, rel, u, o[2], slope, best_t) {
                    best_t = t;
                    best_id = c.id;
                }
            }
            best_s = best_t / h;
        }
        if best_s <= max_range {
            (best_s, best_id)
        } else {
            (max_range, NO_OBJECT)
        }
    }
}

/// Horizontal distance at which the ray enters the extrusion, if below `best`.
#[inline]
fn entry(
    fp: &Footprint,
    z: [f64; 2],
    rel: [f64; 2],
    u: [f64; 2],
    oz: f64,
    slope: f64,
    best: f64,
) -> Option<f64> {
    let (t0, t1) = fp.ray(rel, u)?;
    face_hit(t0.max(0.0), t1, z, oz, slope, best)
}

/// Where a ray from height `oz` rising `slope` per horizontal metre, inside a footprint for
/// horizontal distances `t0..=t1`, first meets the extrusion's height interval `z`: through
/// a side at `t0`, the bottom or the top; `None` when it misses or not before `best`.
#[inline(always)]
fn face_hit(t0: f64, t1: f64, z: [f64; 2], oz: f64, slope: f64, best: f64) -> Option<f64> {
    if t0 >= best {
        return None;
    }
    let z_in = oz + slope * t0;
    let t = if z_in >= z[0] && z_in <= z[1] {
        t0
    } else if z_in < z[0] && slope > 0.0 {
        (z[0] - oz) / slope
    } else if z_in > z[1] && slope < 0.0 {
        (z[1] - oz) / slope
    } else {
        return None;
    };
    (t <= t1 && t < best).then_some(t)
}

/// The fine cell centre's elevation, radians.
pub fn cell_elevation(v: usize) -> f64 {
    let bin = (FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) / FINE_H as f64;
    (FOV_EL_MIN_DEG + (v as f64 + 0.5) * bin).to_radians()
}

/// The fine cell centre's azimuth, radians.
pub fn cell_azimuth(h: usize) -> f64 {
    (h as f64 + 0.5) * COL_RAD
}

/// Trigonometry of the cell centres, computed once.
struct CellTrig {
    az_sin_cos: [[f64; 2]; FINE_W],
    el_sin: [f64; FINE_H],
    el_tan: [f64; FINE_H],
    el_sec: [f64; FINE_H],
}

fn cell_trig() -> &'static CellTrig {
    static T: std::sync::OnceLock<CellTrig> = std::sync::OnceLock::new();
    T.get_or_init(|| CellTrig {
        az_sin_cos: core::array::from_fn(|h| {
            let (s, c) = cell_azimuth(h).sin_cos();
            [s, c]
        }),
        el_sin: core::array::from_fn(|v| cell_elevation(v).sin()),
        el_tan: core::array::from_fn(|v| cell_elevation(v).tan()),
        el_sec: core::array::from_fn(|v| 1.0 / cell_elevation(v).cos()),
    })
}

/// One grid-caster scan: range and object per fine cell, before the height filter.
#[derive(Debug, Clone, PartialEq)]
pub struct GridScan {
    /// Where the rays start (the drone), m.
    pub origin: [f64; 3],
    /// Range per cell, m, `D_MAX_M` when nothing is within it.
    pub range_m: [[f32; FINE_H]; FINE_W],
    /// The object each ray hit.
    pub object: [[u32; FINE_H]; FINE_W],
}

impl GridScan {
    /// The world point a cell's ray hit (meaningful where `object` is not `NO_OBJECT`).
    pub fn point(&self, h: usize, v: usize) -> [f64; 3] {
        let d = GridCaster::direction(h, v);
        let r = f64::from(self.range_m[h][v]);
        [self.origin[0] + d[0] * r, self.origin[1] + d[1] * r, self.origin[2] + d[2] * r]
    }

    /// The fine grid the core's raycast would make of these hits: ranges below `D_MAX_M`
    /// whose hit lies in the height band, the rest at `D_MAX_M`.
    pub fn fine_grid(&self) -> FineGrid {
        let mut g = FineGrid::EMPTY;
        let sin_el = &cell_trig().el_sin;
        for h in 0..FINE_W {
            for v in 0..FINE_H {
                let r = self.range_m[h][v];
                if r < D_MAX_M && self.object[h][v] != NO_OBJECT {
                    let dz = (sin_el[v] * f64::from(r)) as f32;
                    if dz >= HEIGHT_LO_M && dz <= HEIGHT_HI_M {
                        g.0[h][v] = r;
                    }
                }
            }
        }
        g
    }
}

/// Most obstacles one column's ray can meet within d_max (more are ignored; a world would
/// need over 64 footprints within a 3.3-degree wedge of 10 m).
const MAX_SPANS: usize = 64;

#[derive(Debug, Clone, Copy)]
struct Span {
    t0: f64,
    t1: f64,
    z: [f64; 2],
    id: u32,
}

/// One ray per fine cell through its centre, from the drone, world-aligned axes.
#[derive(Debug, Clone, Copy, Default)]
pub struct GridCaster;

impl GridCaster {
    /// The unit direction of cell `(h, v)`'s ray.
    pub fn direction(h: usize, v: usize) -> [f64; 3] {
        let (sa, ca) = cell_azimuth(h).sin_cos();
        let (se, ce) = cell_elevation(v).sin_cos();
        [ce * ca, ce * sa, se]
    }

    /// Scans `scene` from `origin` (the scene gathered around it, `dt` = 0).
    pub fn scan(scene: &Scene, origin: [f64; 3]) -> GridScan {
        let mut s = GridScan {
            origin,
            range_m: [[D_MAX_M; FINE_H]; FINE_W],
            object: [[NO_OBJECT; FINE_H]; FINE_W],
        };
        let trig = cell_trig();
        let (tans, secs) = (&trig.el_tan, &trig.el_sec);
        let d_max = f64::from(D_MAX_M);
        // Per column: the horizontal interval of every candidate along the ray, sorted by
        // entry so each elevation stops at the first entry beyond its best hit.
        let mut spans = [Span { t0: 0.0, t1: 0.0, z: [0.0; 2], id: 0 }; MAX_SPANS];
        for h in 0..FINE_W {
            let [sa, ca] = trig.az_sin_cos[h];
            let u = [ca, sa];
            let mut n = 0;
            for &i in &scene.columns[h] {
                let c = &scene.cands[i as usize];
                let rel = [origin[0] - c.pos[0], origin[1] - c.pos[1]];
                if let Some((t0, t1)) = c.fp.ray(rel, u) {
                    if t0 < d_max && n < MAX_SPANS {
                        let sp = Span { t0: t0.max(0.0), t1, z: c.z, id: c.id };
                        // Insertion keeps the list sorted by entry.
                        let mut k = n;
                        while k > 0 && spans[k - 1].t0 > sp.t0 {
                            spans[k] = spans[k - 1];
                            k -= 1;
                        }
                        spans[k] = sp;
                        n += 1;
                    }
                }
            }
            for v in 0..FINE_H {
                let slope = tans[v];
                let mut best_t = d_max / secs[v];
                let mut id = NO_OBJECT;
                if slope < 0.0 && origin[2] >= 0.0 {
                    let t = origin[2] / -slope;
                    if t < best_t {
                        best_t = t;
                        id = GROUND_ID;
                    }
                }
                for sp in &spans[..n] {
                    if sp.t0 >= best_t {
                        break;
                    }
                    if let Some(t) = face_hit(sp.t0, sp.t1, sp.z, origin[2], slope, best_t) {
                        best_t = t;
                        id = sp.id;
                    }
                }
                if id != NO_OBJECT {
                    let r = best_t * secs[v];
                    if r < d_max {
                        s.range_m[h][v] = r as f32;
                        s.object[h][v] = id;
                    }
                }
            }
        }
        s
    }
}

/// The reference grid scan: every cell's ray against every obstacle in the world, no
/// culling, no column lists (the benches' baseline; a test holds [`GridCaster::scan`] to it).
pub fn grid_scan_reference(world: &World, origin: [f64; 3]) -> GridScan {
    let mut s = GridScan {
        origin,
        range_m: [[D_MAX_M; FINE_H]; FINE_W],
        object: [[NO_OBJECT; FINE_H]; FINE_W],
    };
    let d_max = f64::from(D_MAX_M);
    for h in 0..FINE_W {
        for v in 0..FINE_H {
            let d = GridCaster::direction(h, v);
            let hz = d[0].hypot(d[1]);
            let u = [d[0] / hz, d[1] / hz];
            let slope = d[2] / hz;
            let mut best = f64::INFINITY;
            let mut id = NO_OBJECT;
            if d[2] < 0.0 && origin[2] >= 0.0 {
                best = origin[2] / -d[2] * hz;
                id = GROUND_ID;
            }
            for o in &world.obstacles {
                let rel = [origin[0] - o.pos[0], origin[1] - o.pos[1]];
                if let Some(t) = entry(&o.footprint, o.z, rel, u, origin[2], slope, best) {
                    best = t;
                    id = o.id;
                }
            }
            let r = best / hz;
            if id != NO_OBJECT && r < d_max {
                s.range_m[h][v] = r as f32;
                s.object[h][v] = id;
            }
        }
    }
    s
}

/// Mid-360 emulation parameters (the scenario's `[lidar]` table, `model = "mid360"`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Mid360Params {
    /// Range noise standard deviation, m (datasheet: 2 cm at 10 m).
    pub range_noise_m: f64,
    /// Probability that a shot returns nothing.
    pub dropout: f64,
    /// Blind zone, m: nearer returns are not reported.
    pub blind_m: f64,
    /// Largest range, m.
    pub max_range_m: f64,
    /// Sensor-to-body rotation (w, x, y, z).
    pub mount_rotation: [f64; 4],
    /// Sensor origin in the body frame, m.
    pub mount_offset_m: [f64; 3],
    /// The pipeline's point window with this sensor, ms.
    pub window_ms: u32,
}

impl Default for Mid360Params {
    fn default() -> Self {
        Mid360Params {
            range_noise_m: 0.02,
            dropout: 0.005,
            blind_m: 0.1,
            max_range_m: 40.0,
            mount_rotation: [1.0, 0.0, 0.0, 0.0],
            mount_offset_m: [0.0; 3],
            window_ms: p2m_core::dims::DEFAULT_WINDOW_MS,
        }
    }
}

/// Shots per second.
pub const MID360_POINT_RATE: u64 = 200_000;
/// Points per packet.
pub const MID360_PACKET_POINTS: usize = 96;
/// Time between shots, ns.
pub const MID360_SHOT_NS: u64 = 1_000_000_000 / MID360_POINT_RATE;
/// Time between packets, ns (0.48 ms).
pub const MID360_PACKET_NS: u64 = MID360_SHOT_NS * MID360_PACKET_POINTS as u64;
/// Head rotation rate, rev/s.
pub const MID360_ROT_HZ: f64 = 10.0;
/// Independent heads, evenly spaced in azimuth.
pub const MID360_HEADS: u64 = 4;

/// One emulated point packet.
#[derive(Debug, Clone, PartialEq)]
pub struct Packet {
    /// Time of the first shot, ns since the simulation began.
    pub time_ns: u64,
    /// Time of the last shot minus the first, ns.
    pub interval_ns: u64,
    /// Points in the sensor frame, m; (0, 0, 0) where the shot returned nothing.
    pub points: [[f32; 3]; MID360_PACKET_POINTS],
    /// Reflectivity 0..=255 (0 for no return).
    pub reflectivity: [u8; MID360_PACKET_POINTS],
    /// Object each point hit (`NO_OBJECT` for no return).
    pub object: [u32; MID360_PACKET_POINTS],
    /// World point each return came from (true, before noise).
    pub world_m: [[f64; 3]; MID360_PACKET_POINTS],
}

/// A pose for a packet: the vehicle position and body-to-world rotation (row-major).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorPose {
    /// Vehicle position, m.
    pub position_m: [f64; 3],
    /// Body-to-world rotation matrix, row-major.
    pub rotation: [[f64; 3]; 3],
}

/// Row-major rotation matrix of a unit quaternion (w, x, y, z).
pub fn quat_matrix(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let [w, x, y, z] = q.map(|c| c / n);
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

fn mat_vec(m: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    core::array::from_fn(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}

/// The Mid-360 emulation: its shot counter and parameters.
#[derive(Debug, Clone)]
pub struct Mid360 {
    prm: Mid360Params,
    mount: [[f64; 3]; 3],
    next_packet: u64,
}

const GOLDEN: f64 = 0.618_033_988_749_894_9;

impl Mid360 {
    /// A sensor whose first packet is at time 0.
    pub fn new(prm: Mid360Params) -> Self {
        Mid360 { prm, mount: quat_matrix(prm.mount_rotation), next_packet: 0 }
    }

    /// The parameters.
    pub fn params(&self) -> &Mid360Params {
        &self.prm
    }

    /// Shot `n`'s direction in the sensor frame.
    pub fn shot_direction(n: u64) -> [f64; 3] {
        let t = (n * MID360_SHOT_NS) as f64 * 1e-9;
        let head = (n % MID360_HEADS) as f64 / MID360_HEADS as f64;
        let az = TAU * ((MID360_ROT_HZ * t + head).fract());
        let u = (n as f64 * GOLDEN).fract();
        let el = (FOV_EL_MIN_DEG + (FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) * u).to_radians();
        let (sa, ca) = az.sin_cos();
        let (se, ce) = el.sin_cos();
        [ce * ca, ce * sa, se]
    }

    /// Emits every packet whose first shot falls before `until_ns`, casting into `scene`
    /// (gathered at `scene_time_s`, obstacles extrapolated at constant velocity) from the
    /// poses `pose_at(t_ns)` gives.
    pub fn scan_until(
        &mut self,
        until_ns: u64,
        scene: &Scene,
        pose_at: impl Fn(u64) -> SensorPose,
        rng: &mut ChaCha8Rng,
        out: &mut Vec<Packet>,
    ) {
        while self.next_packet * MID360_PACKET_NS < until_ns {
            let k = self.next_packet;
            self.next_packet += 1;
            let t0 = k * MID360_PACKET_NS;
            let pose = pose_at(t0);
            let dt = t0 as f64 * 1e-9 - scene.time_s;
            let r = &pose.rotation;
            let origin = {
                let off = mat_vec(r, self.prm.mount_offset_m);
                [
                    pose.position_m[0] + off[0],
                    pose.position_m[1] + off[1],
                    pose.position_m[2] + off[2],
                ]
            };
            let mut pkt = Packet {
                time_ns: t0,
                interval_ns: MID360_SHOT_NS * (MID360_PACKET_POINTS as u64 - 1),
                points: [[0.0; 3]; MID360_PACKET_POINTS],
                reflectivity: [0; MID360_PACKET_POINTS],
                object: [NO_OBJECT; MID360_PACKET_POINTS],
                world_m: [[0.0; 3]; MID360_PACKET_POINTS],
            };
            for i in 0..MID360_PACKET_POINTS {
                let n = k * MID360_PACKET_POINTS as u64 + i as u64;
                let ds = Self::shot_direction(n);
                let db = mat_vec(&self.mount, ds);
                let dw = mat_vec(r, db);
                let (range, id) = scene.cast(origin, dw, self.prm.max_range_m, dt);
                let lost = self.prm.dropout > 0.0 && rng.gen_bool(self.prm.dropout);
                let noise: f64 = rng.sample(StandardNormal);
                if id == NO_OBJECT || lost || range < self.prm.blind_m {
                    continue;
                }
                let measured = (range + self.prm.range_noise_m * noise).max(0.0);
                if measured < self.prm.blind_m {
                    continue;
                }
                pkt.points[i] = ds.map(|c| (c * measured) as f32);
                pkt.reflectivity[i] = if id == GROUND_ID { 20 } else { 60 + (id % 90) as u8 };
                pkt.object[i] = id;
                pkt.world_m[i] = core::array::from_fn(|j| origin[j] + dw[j] * range);
            }
            out.push(pkt);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{Motion, Obstacle};
    use rand::SeedableRng;

    fn column(x: f64, y: f64, r: f64, z: [f64; 2]) -> Obstacle {
        Obstacle::new(Footprint::Cylinder { radius: r }, z, [x, y], Motion::Static)
    }

    #[test]
    fn grid_caster_sees_a_column_at_its_surface() {
        let world =
            World::new(vec![column(5.0, 0.0, 0.5, [0.0, 4.0])], ChaCha8Rng::seed_from_u64(0));
        let mut scene = Scene::new();
        scene.gather(&world, [0.0, 0.0], 10.0, 0.0, 0.0);
        let s = GridCaster::scan(&scene, [0.0, 0.0, 2.0]);
        // Column 0 looks along az = 1.67 deg: nearly straight at the column.
        let v = 2; // el = -7 + 2.5 * 3.28 = 1.19 deg
        let az = cell_azimuth(0);
        let el = cell_elevation(v);
        // Exact 2-D ray-circle entry.
        let b = -5.0 * az.cos();
        let t = -b - (b * b - 25.0 + 0.25).sqrt();
        let expect = t / el.cos();
        assert_eq!(s.object[0][v], 0);
        assert!((f64::from(s.range_m[0][v]) - expect).abs() < 1e-5, "{} {expect}", s.range_m[0][v]);
        // The column's azimuth span: about +-5.7 degrees, so column 54 (180 deg) is empty or ground.
        assert_ne!(s.object[54][v], 0);
        // Looking down steeply nothing is near; below the horizon at -5.4 deg the ground is
        // at 2 / tan(5.4 deg) = 21 m, beyond d_max.
        assert_eq!(s.object[54][0], NO_OBJECT);
        let g = s.fine_grid();
        assert!(g.0[0][v] < 5.0 && g.0[54][v] == D_MAX_M);
    }

    #[test]
    fn rays_hit_the_top_of_a_low_wall_and_the_height_filter_drops_the_ground() {
        // A 0.5 m tall box 3 m away; the drone at 2 m looks down onto it.
        let wall =
            Obstacle::new(Footprint::rect([0.2, 5.0], 0.0), [0.0, 0.5], [3.2, 0.0], Motion::Static);
        let world = World::new(vec![wall], ChaCha8Rng::seed_from_u64(0));
        let mut scene = Scene::new();
        scene.gather(&world, [0.0, 0.0], 10.0, 0.0, 0.0);
        let o = [0.0, 0.0, 2.0];
        // A ray that passes over the near face and comes down onto the top.
        let el = (-1.5f64 / 3.2).atan(); // aims at the far top edge
        let d = [el.cos(), 0.0, el.sin()];
        let (r, id) = scene.cast(o, d, 40.0, 0.0);
        assert_eq!(id, 0);
        let t_top = 1.5 / (-d[2] / d[0]);
        assert!((r - t_top / d[0]).abs() < 1e-9, "{r}");
        // Straight down: the ground at 2 m.
        let (r, id) = scene.cast(o, [0.0, 0.0, -1.0], 40.0, 0.0);
        assert_eq!((r, id), (2.0, GROUND_ID));
    }

    #[test]
    fn a_moving_obstacle_is_cast_where_it_will_be() {
        let mut c = column(5.0, 0.0, 0.5, [0.0, 4.0]);
        c.vel = [-10.0, 0.0];
        let world = World::new(vec![c], ChaCha8Rng::seed_from_u64(0));
        let mut scene = Scene::new();
        scene.gather(&world, [0.0, 0.0], 10.0, 0.0, 0.1);
        let (r, _) = scene.cast([0.0, 0.0, 2.0], [1.0, 0.0, 0.0], 40.0, 0.1);
        assert!((r - 3.5).abs() < 1e-9, "moved 1 m closer: {r}");
    }

    #[test]
    fn grid_caster_matches_the_reference_in_the_training_world() {
        let scn = crate::scenario::builtin("training").unwrap();
        for seed in 0..6 {
            let mut inst = scn.instantiate(seed);
            let mut scene = Scene::new();
            for step in 0..40 {
                // Walk the drone through the arena so it meets columns, movers and walls.
                let k = step as f64 / 40.0;
                let o = [
                    inst.start[0] + k * (inst.goal[0] - inst.start[0]),
                    inst.start[1] + k * (inst.goal[1] - inst.start[1]),
                    1.5 + k,
                ];
                scene.gather(&inst.world, [o[0], o[1]], f64::from(D_MAX_M), 0.0, 0.0);
                let fast = GridCaster::scan(&scene, o);
                let slow = grid_scan_reference(&inst.world, o);
                for h in 0..FINE_W {
                    for v in 0..FINE_H {
                        assert_eq!(
                            fast.object[h][v], slow.object[h][v],
                            "seed {seed} step {step} cell {h},{v}"
                        );
                        let (a, b) = (fast.range_m[h][v], slow.range_m[h][v]);
                        assert!((a - b).abs() <= 1e-5 * b.max(1.0), "{a} {b}");
                    }
                }
                inst.world.step(0.1, [o[0], o[1]]);
            }
        }
    }

    #[test]
    fn mid360_shot_directions_stay_in_the_fov() {
        for n in (0..200_000u64).step_by(7) {
            let d = Mid360::shot_direction(n);
            let el = d[2].asin().to_degrees();
            assert!(el >= FOV_EL_MIN_DEG - 1e-9 && el <= FOV_EL_MAX_DEG + 1e-9);
            assert!(((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) - 1.0).abs() < 1e-12);
        }
    }
}
