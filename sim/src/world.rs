//! The world: vertical extrusions (cylinders and boxes with a z extent) that stand still or
//! move in the horizontal plane, and the ground.
//!
//! Every obstacle of P2M's training and benchmark scenes is a vertical extrusion, so the
//! geometry is 2-D footprints plus a height interval; that keeps ray casting cheap
//! ([`crate::lidar`]) and clearances exact ([`World::clearance`]).

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Object id of the ground plane in LiDAR hits.
pub const GROUND_ID: u32 = u32::MAX - 1;
/// Object id of "no hit".
pub const NO_OBJECT: u32 = u32::MAX;

/// An axis-aligned rectangle in the horizontal plane, metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Rect {
    /// `[min, max]` along x.
    pub x: [f64; 2],
    /// `[min, max]` along y.
    pub y: [f64; 2],
}

impl Rect {
    /// Whether `p` lies inside (bounds included).
    pub fn contains(&self, p: [f64; 2]) -> bool {
        p[0] >= self.x[0] && p[0] <= self.x[1] && p[1] >= self.y[0] && p[1] <= self.y[1]
    }

    /// A uniformly random point inside.
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> [f64; 2] {
        [uniform(rng, self.x), uniform(rng, self.y)]
    }
}

/// A uniform sample of `[lo, hi]` (exactly `lo` when the interval is empty).
pub fn uniform(rng: &mut ChaCha8Rng, r: [f64; 2]) -> f64 {
    if r[1] > r[0] {
        rng.gen_range(r[0]..r[1])
    } else {
        r[0]
    }
}

/// The horizontal footprint of an obstacle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "shape", rename_all = "lowercase")]
pub enum Footprint {
    /// A circle of this radius, metres.
    Cylinder {
        /// Radius, m.
        radius: f64,
    },
    /// A rectangle with these half extents, rotated by `yaw` (radians) about its centre.
    Box {
        /// Half extents along the box's own x and y, m.
        half: [f64; 2],
        /// Rotation about z, radians.
        yaw: f64,
        /// `[sin(yaw), cos(yaw)]`, kept for the ray casts.
        #[serde(skip)]
        sin_cos: [f64; 2],
    },
}

/// `sqrt(x^2 + y^2)` without `hypot`'s overflow care (all lengths here are small), faster.
#[inline(always)]
pub fn len2(x: f64, y: f64) -> f64 {
    (x * x + y * y).sqrt()
}

impl Footprint {
    /// A rectangle of these half extents rotated by `yaw`.
    pub fn rect(half: [f64; 2], yaw: f64) -> Self {
        let (s, c) = yaw.sin_cos();
        Footprint::Box { half, yaw, sin_cos: [s, c] }
    }

    /// The radius of the smallest circle about the centre holding the footprint.
    pub fn bounding_radius(&self) -> f64 {
        match *self {
            Footprint::Cylinder { radius } => radius,
            Footprint::Box { half, .. } => len2(half[0], half[1]),
        }
    }

    /// Signed horizontal distance from `d` (relative to the centre) to the outline: negative
    /// inside.
    pub fn signed_distance(&self, d: [f64; 2]) -> f64 {
        match *self {
            Footprint::Cylinder { radius } => len2(d[0], d[1]) - radius,
            Footprint::Box { half, sin_cos: [s, c], .. } => {
                let lx = (c * d[0] + s * d[1]).abs() - half[0];
                let ly = (-s * d[0] + c * d[1]).abs() - half[1];
                let out = len2(lx.max(0.0), ly.max(0.0));
                out + lx.max(ly).min(0.0)
            }
        }
    }

    /// Where a horizontal ray from `o` (relative to the centre) along the unit `u` is inside
    /// the footprint: `(t_in, t_out)` with `t_out >= max(t_in, 0)`, or `None`. `t_in` is
    /// negative when the ray starts inside.
    #[inline]
    pub fn ray(&self, o: [f64; 2], u: [f64; 2]) -> Option<(f64, f64)> {
        match *self {
            Footprint::Cylinder { radius } => {
                let b = o[0] * u[0] + o[1] * u[1];
                let c = o[0] * o[0] + o[1] * o[1] - radius * radius;
                let disc = b * b - c;
                if disc < 0.0 {
                    return None;
                }
                let s = disc.sqrt();
                let (t0, t1) = (-b - s, -b + s);
                (t1 >= 0.0).then_some((t0, t1))
            }
            Footprint::Box { half, sin_cos: [s, c], .. } => {
                let lo = [c * o[0] + s * o[1], -s * o[0] + c * o[1]];
                let lu = [c * u[0] + s * u[1], -s * u[0] + c * u[1]];
                let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
                for k in 0..2 {
                    if lu[k].abs() < 1e-12 {
                        if lo[k].abs() > half[k] {
                            return None;
                        }
                    } else {
                        let a = (-half[k] - lo[k]) / lu[k];
                        let b = (half[k] - lo[k]) / lu[k];
                        t0 = t0.max(a.min(b));
                        t1 = t1.min(a.max(b));
                    }
                }
                (t1 >= t0 && t1 >= 0.0).then_some((t0, t1))
            }
        }
    }
}

/// How an obstacle moves. Parameters are drawn when the world is built; the state (`v`,
/// timers) evolves in [`World::step`].
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "model", rename_all = "kebab-case")]
pub enum Motion {
    /// Does not move.
    Static,
    /// P2M's training motion: uniform linear; on leaving `bounds` it reverses, or with
    /// probability `retarget_p` (when the drone is inside `target`) is re-aimed at the drone
    /// at the same speed.
    Training {
        /// The square it lives in.
        bounds: Rect,
        /// Re-aim probability on leaving.
        retarget_p: f64,
        /// The drone must be inside this to be aimed at.
        target: Rect,
    },
    /// The benchmark's motion: per axis `v(t) = A sin(w t) + 1.1 A`, the sign of `A` flipping
    /// when the column leaves `bounds` moving outwards.
    Benchmark {
        /// `A` per axis, m/s (signed).
        amplitude: [f64; 2],
        /// `w` per axis, rad/s.
        omega: [f64; 2],
        /// The field.
        bounds: Rect,
    },
    /// A pedestrian-like random walk with stops (held out of training): heading diffuses,
    /// the walker stops now and then, reflects at the bounds.
    Walk {
        /// Walking speed, m/s.
        speed: f64,
        /// Heading, radians.
        heading: f64,
        /// Heading diffusion, rad/sqrt(s).
        turn_sigma: f64,
        /// Stops per second while walking.
        stop_rate: f64,
        /// Seconds left of the current stop (0 while walking).
        stopped_for: f64,
        /// The area it walks in.
        bounds: Rect,
    },
    /// Linear motion that stops dead at random moments and starts again at full speed
    /// (held out of training: abrupt changes of relative motion).
    SuddenStop {
        /// Velocity while moving, m/s.
        velocity: [f64; 2],
        /// Stops per second while moving.
        stop_rate: f64,
        /// Seconds left of the current stop.
        stopped_for: f64,
        /// The area it moves in (it reverses at the bounds).
        bounds: Rect,
    },
    /// A fast object thrown across the flight: it waits outside `bounds` beside the drone's
    /// corridor, crosses along x at `speed` aimed at a point ahead of the drone, waits
    /// again (held out of training).
    Thrown {
        /// Crossing speed, m/s.
        speed: f64,
        /// How far ahead of the drone (along y) it aims, m.
        lead: f64,
        /// Seconds left of the current wait (0 while flying).
        waiting: f64,
        /// The area it crosses.
        bounds: Rect,
    },
}

/// One obstacle.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Obstacle {
    /// Its id in LiDAR hits (its index in [`World::obstacles`]).
    pub id: u32,
    /// The horizontal footprint.
    pub footprint: Footprint,
    /// Height interval `[z_min, z_max]`, m.
    pub z: [f64; 2],
    /// Centre, m.
    pub pos: [f64; 2],
    /// Velocity, m/s.
    pub vel: [f64; 2],
    /// Speed cap, m/s (infinite for none).
    pub max_speed: f64,
    /// Its motion.
    pub motion: Motion,
}

impl Obstacle {
    /// An obstacle at rest at `pos` (its id is set by [`World::new`]), no speed cap.
    pub fn new(footprint: Footprint, z: [f64; 2], pos: [f64; 2], motion: Motion) -> Self {
        Obstacle { id: 0, footprint, z, pos, vel: [0.0; 2], max_speed: f64::INFINITY, motion }
    }

    /// Whether it moves.
    pub fn is_dynamic(&self) -> bool {
        !matches!(self.motion, Motion::Static)
    }

    /// Distance from the point `p` to the obstacle's surface (negative inside), m.
    pub fn clearance(&self, p: [f64; 3]) -> f64 {
        extrusion_clearance(&self.footprint, self.z, [p[0] - self.pos[0], p[1] - self.pos[1]], p[2])
    }
}

/// Distance from a point to the surface of the extrusion of `fp` over the height interval
/// `z` (negative inside), m: `d` is the point's horizontal offset from the footprint's
/// centre, `pz` its height.
pub fn extrusion_clearance(fp: &Footprint, z: [f64; 2], d: [f64; 2], pz: f64) -> f64 {
    let h = fp.signed_distance(d);
    let v = (z[0] - pz).max(pz - z[1]);
    if v <= 0.0 {
        h
    } else if h <= 0.0 {
        v
    } else {
        len2(h, v)
    }
}

/// The world: obstacles over a ground plane at z = 0, simulated time and its random source.
#[derive(Debug, Clone)]
pub struct World {
    /// Every obstacle; `obstacles[i].id == i`.
    pub obstacles: Vec<Obstacle>,
    /// Simulated time, s.
    pub time_s: f64,
    rng: ChaCha8Rng,
}

impl World {
    /// A world of these obstacles (their ids are set to their indices) at time 0, its
    /// motions drawing from `rng`.
    pub fn new(mut obstacles: Vec<Obstacle>, rng: ChaCha8Rng) -> Self {
        for (i, o) in obstacles.iter_mut().enumerate() {
            o.id = i as u32;
        }
        World { obstacles, time_s: 0.0, rng }
    }

    /// Distance from `p` to the nearest obstacle surface (the ground not counted) and the
    /// obstacle; `(INFINITY, NO_OBJECT)` in an empty world.
    pub fn clearance(&self, p: [f64; 3]) -> (f64, u32) {
        let mut best = (f64::INFINITY, NO_OBJECT);
        for o in &self.obstacles {
            let c = o.clearance(p);
            if c < best.0 {
                best = (c, o.id);
            }
        }
        best
    }

    /// Advances every obstacle by `dt` seconds; `drone` is the drone's horizontal position
    /// (the training and thrown motions aim at it).
    pub fn step(&mut self, dt: f64, drone: [f64; 2]) {
        let t = self.time_s;
        for o in &mut self.obstacles {
            step_motion(o, t, dt, drone, &mut self.rng);
        }
        self.time_s = t + dt;
    }
}

fn outward(p: f64, v: f64, lo: f64, hi: f64) -> bool {
    (p < lo && v < 0.0) || (p > hi && v > 0.0)
}

fn aim(from: [f64; 2], to: [f64; 2], speed: f64) -> Option<[f64; 2]> {
    let d = [to[0] - from[0], to[1] - from[1]];
    let n = len2(d[0], d[1]);
    (n > 1e-9).then(|| [d[0] / n * speed, d[1] / n * speed])
}

fn step_motion(o: &mut Obstacle, t: f64, dt: f64, drone: [f64; 2], rng: &mut ChaCha8Rng) {
    let p = o.pos;
    match &mut o.motion {
        Motion::Static => {
            o.vel = [0.0; 2];
            return;
        }
        Motion::Training { bounds, retarget_p, target } => {
            let out = outward(p[0], o.vel[0], bounds.x[0], bounds.x[1])
                || outward(p[1], o.vel[1], bounds.y[0], bounds.y[1]);
            if out {
                let speed = len2(o.vel[0], o.vel[1]);
                let re_aim = target.contains(drone) && rng.gen_bool(*retarget_p);
                o.vel = match re_aim.then(|| aim(p, drone, speed)).flatten() {
                    Some(v) => v,
                    None => [-o.vel[0], -o.vel[1]],
                };
            }
        }
        Motion::Benchmark { amplitude, omega, bounds } => {
            for k in 0..2 {
                let (lo, hi) =
                    if k == 0 { (bounds.x[0], bounds.x[1]) } else { (bounds.y[0], bounds.y[1]) };
                if outward(p[k], amplitude[k], lo, hi) {
                    amplitude[k] = -amplitude[k];
                }
                o.vel[k] = amplitude[k] * (omega[k] * t).sin() + 1.1 * amplitude[k];
            }
        }
        Motion::Walk { speed, heading, turn_sigma, stop_rate, stopped_for, bounds } => {
            if *stopped_for > 0.0 {
                *stopped_for = (*stopped_for - dt).max(0.0);
                o.vel = [0.0; 2];
            } else {
                if rng.gen_bool((*stop_rate * dt).clamp(0.0, 1.0)) {
                    *stopped_for = rng.gen_range(1.0..3.0);
                }
                let n: f64 = rng.sample(rand_distr::StandardNormal);
                *heading += *turn_sigma * dt.sqrt() * n;
                let mut v = [heading.cos() * *speed, heading.sin() * *speed];
                if outward(p[0], v[0], bounds.x[0], bounds.x[1]) {
                    v[0] = -v[0];
                }
                if outward(p[1], v[1], bounds.y[0], bounds.y[1]) {
                    v[1] = -v[1];
                }
                *heading = v[1].atan2(v[0]);
                o.vel = if *stopped_for > 0.0 { [0.0; 2] } else { v };
            }
        }
        Motion::SuddenStop { velocity, stop_rate, stopped_for, bounds } => {
            for k in 0..2 {
                let (lo, hi) =
                    if k == 0 { (bounds.x[0], bounds.x[1]) } else { (bounds.y[0], bounds.y[1]) };
                if outward(p[k], velocity[k], lo, hi) {
                    velocity[k] = -velocity[k];
                }
            }
            if *stopped_for > 0.0 {
                *stopped_for = (*stopped_for - dt).max(0.0);
                o.vel = [0.0; 2];
            } else if rng.gen_bool((*stop_rate * dt).clamp(0.0, 1.0)) {
                *stopped_for = rng.gen_range(0.5..2.0);
                o.vel = [0.0; 2];
            } else {
                o.vel = *velocity;
            }
        }
        Motion::Thrown { speed, lead, waiting, bounds } => {
            let flying = o.vel[0] != 0.0;
            if flying {
                if outward(p[0], o.vel[0], bounds.x[0] - 1.0, bounds.x[1] + 1.0) {
                    o.vel = [0.0; 2];
                    *waiting = rng.gen_range(0.5..2.5);
                }
            } else if *waiting > 0.0 {
                *waiting = (*waiting - dt).max(0.0);
            } else {
                // Launch from the nearer side, aimed at a point `lead` ahead of the drone.
                let side = if rng.gen_bool(0.5) { bounds.x[0] - 1.0 } else { bounds.x[1] + 1.0 };
                let y =
                    (drone[1] + *lead + rng.gen_range(-1.0..1.0)).clamp(bounds.y[0], bounds.y[1]);
                o.pos = [side, y];
                let target = [drone[0], drone[1] + *lead];
                o.vel = aim(o.pos, target, *speed).unwrap_or([-side.signum() * *speed, 0.0]);
            }
        }
    }
    let s = len2(o.vel[0], o.vel[1]);
    if s > o.max_speed {
        o.vel = o.vel.map(|c| c * o.max_speed / s);
    }
    o.pos = [o.pos[0] + o.vel[0] * dt, o.pos[1] + o.vel[1] * dt];
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn cylinder_ray_enters_at_the_surface() {
        let f = Footprint::Cylinder { radius: 1.0 };
        let (t0, t1) = f.ray([-5.0, 0.0], [1.0, 0.0]).unwrap();
        assert!((t0 - 4.0).abs() < 1e-12 && (t1 - 6.0).abs() < 1e-12);
        assert!(f.ray([-5.0, 1.01], [1.0, 0.0]).is_none());
        assert!(f.ray([5.0, 0.0], [1.0, 0.0]).is_none(), "behind the ray");
        let (t0, _) = f.ray([0.0, 0.0], [0.0, 1.0]).unwrap();
        assert!(t0 < 0.0, "starts inside");
    }

    #[test]
    fn rotated_box_ray_and_distance() {
        let f = Footprint::rect([1.0, 0.5], core::f64::consts::FRAC_PI_2);
        // Rotated by 90 degrees: 0.5 half-width along world x, 1.0 along world y.
        let (t0, t1) = f.ray([-3.0, 0.0], [1.0, 0.0]).unwrap();
        assert!((t0 - 2.5).abs() < 1e-12 && (t1 - 3.5).abs() < 1e-12);
        assert!((f.signed_distance([0.0, 3.0]) - 2.0).abs() < 1e-12);
        assert!((f.signed_distance([0.0, 0.0]) + 0.5).abs() < 1e-12);
        assert!((f.signed_distance([1.5, 2.0]) - 2f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn clearance_above_a_column_is_the_distance_to_its_top() {
        let o = Obstacle::new(
            Footprint::Cylinder { radius: 0.5 },
            [0.0, 2.0],
            [0.0, 0.0],
            Motion::Static,
        );
        assert!((o.clearance([0.0, 0.0, 3.0]) - 1.0).abs() < 1e-12);
        assert!((o.clearance([3.5, 0.0, 1.0]) - 3.0).abs() < 1e-12);
        assert!((o.clearance([3.5, 0.0, 6.0]) - 5.0).abs() < 1e-12);
    }

    #[test]
    fn benchmark_motion_flips_at_the_field_edge() {
        let bounds = Rect { x: [-5.0, 5.0], y: [-12.5, 12.5] };
        let motion = Motion::Benchmark { amplitude: [1.0, 0.0], omega: [0.0, 0.0], bounds };
        let o = Obstacle::new(Footprint::Cylinder { radius: 0.4 }, [0.0, 4.0], [4.99, 0.0], motion);
        let mut w = World::new(vec![o], ChaCha8Rng::seed_from_u64(1));
        w.step(0.02, [0.0, -15.0]);
        assert!((w.obstacles[0].vel[0] - 1.1).abs() < 1e-12, "A sin(0) + 1.1 A");
        for _ in 0..5 {
            w.step(0.02, [0.0, -15.0]);
        }
        assert!(w.obstacles[0].vel[0] < 0.0, "turned back inside");
        assert!(w.obstacles[0].pos[0] < 5.1);
    }
}
