//! A trial's world, start and goal, drawn from a scenario and a seed.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::world::{uniform, Footprint, Motion, Obstacle, World};

/// One trial's world and flight.
#[derive(Debug, Clone)]
pub struct Instance {
    /// The world at time 0.
    pub world: World,
    /// Start, m.
    pub start: [f64; 3],
    /// Goal, m.
    pub goal: [f64; 3],
    /// Initial acceleration (tilt), m/s^2.
    pub initial_accel: [f64; 3],
}

impl Scenario {
    /// Draws trial `seed`'s world, start and goal. The same seed gives the same instance.
    pub fn instantiate(&self, seed: u64) -> Instance {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let f = &self.flight;
        let (mut start, mut goal) = (f.start, f.goal);
        let along = [goal[0] - start[0], goal[1] - start[1]];
        let n = along[0].hypot(along[1]).max(1e-9);
        let across = [-along[1] / n, along[0] / n];
        let so = uniform(&mut rng, [-0.5 * f.start_spread_m, 0.5 * f.start_spread_m]);
        let go = uniform(&mut rng, [-0.5 * f.goal_spread_m, 0.5 * f.goal_spread_m]);
        start[0] += across[0] * so;
        start[1] += across[1] * so;
        goal[0] += across[0] * go;
        goal[1] += across[1] * go;
        let quarter = if f.sides == 4 { rng.gen_range(0..4u8) } else { 0 };
        let rot = |p: [f64; 3]| {
            let mut q = p;
            for _ in 0..quarter {
                q = [-q[1], q[0], q[2]];
            }
            q
        };
        start = rot(start);
        goal = rot(goal);
        let field = self.field.rect();
        let mut obstacles = Vec::new();
        let still =
            |fp: Footprint, z: [f64; 2], pos: [f64; 2]| Obstacle::new(fp, z, pos, Motion::Static);
        if self.field.side_walls {
            let lo = field.y[0].min(start[1]).min(goal[1]) - 2.0;
            let hi = field.y[1].max(start[1]).max(goal[1]) + 2.0;
            let t = 0.2;
            for x in [field.x[0] - 0.5 * t, field.x[1] + 0.5 * t] {
                let fp = Footprint::rect([0.5 * t, 0.5 * (hi - lo)], 0.0);
                obstacles.push(still(fp, [0.0, self.field.wall_height_m], [x, 0.5 * (lo + hi)]));
            }
        }
        for w in &self.walls {
            let d = [w.to[0] - w.from[0], w.to[1] - w.from[1]];
            let len = d[0].hypot(d[1]);
            let fp = Footprint::rect([0.5 * len, 0.5 * w.thickness_m], d[1].atan2(d[0]));
            let c = [0.5 * (w.from[0] + w.to[0]), 0.5 * (w.from[1] + w.to[1])];
            obstacles.push(still(fp, w.z_m, c));
        }
        let mut centres: Vec<[f64; 2]> = Vec::new();
        let clear = |p: [f64; 2], r: f64| {
            (p[0] - start[0]).hypot(p[1] - start[1]) >= r
                && (p[0] - goal[0]).hypot(p[1] - goal[1]) >= r
        };
        for c in &self.columns {
            let area = c.area.map_or(field, |a| Rect { x: a.x, y: a.y });
            let tiles: Vec<Rect> = match c.tile_m {
                None => vec![area],
                Some(t) => {
                    let nx = ((area.x[1] - area.x[0]) / t).round().max(1.0) as usize;
                    let ny = ((area.y[1] - area.y[0]) / t).round().max(1.0) as usize;
                    let (tx, ty) =
                        ((area.x[1] - area.x[0]) / nx as f64, (area.y[1] - area.y[0]) / ny as f64);
                    (0..nx * ny)
                        .map(|k| {
                            let (i, j) = ((k % nx) as f64, (k / nx) as f64);
                            Rect {
                                x: [area.x[0] + i * tx, area.x[0] + (i + 1.0) * tx],
                                y: [area.y[0] + j * ty, area.y[0] + (j + 1.0) * ty],
                            }
                        })
                        .collect()
                }
            };
            for tile in tiles {
                for _ in 0..c.count {
                    let dia = uniform(&mut rng, c.diameter_m) * uniform(&mut rng, c.scale);
                    let height = uniform(&mut rng, c.height_m);
                    let yaw = rng.gen_range(0.0..std::f64::consts::PI);
                    // Rejection sampling for the spacing; give up on this column after 200 tries
                    // (a crowded area gets fewer columns, never overlapping ones).
                    let pos = (0..200).map(|_| tile.sample(&mut rng)).find(|&p| {
                        clear(p, c.keep_clear_m + 0.5 * dia)
                            && centres
                                .iter()
                                .all(|q| (p[0] - q[0]).hypot(p[1] - q[1]) >= c.min_spacing_m)
                    });
                    let Some(pos) = pos else { continue };
                    centres.push(pos);
                    let fp = match c.shape {
                        ColumnShape::Cylinder => Footprint::Cylinder { radius: 0.5 * dia },
                        ColumnShape::Box => Footprint::rect([0.5 * dia; 2], yaw),
                    };
                    obstacles.push(still(fp, [0.0, height], pos));
                }
            }
        }
        for m in &self.movers {
            let area = m.area.map_or(field, |a| Rect { x: a.x, y: a.y });
            for _ in 0..m.count {
                let radius = uniform(&mut rng, m.radius_m);
                let pos = (0..200)
                    .map(|_| area.sample(&mut rng))
                    .find(|&p| clear(p, 3.0 + radius))
                    .unwrap_or_else(|| area.sample(&mut rng));
                let heading = rng.gen_range(0.0..std::f64::consts::TAU);
                let (mut vel, mut pos) = (heading.sin_cos(), pos);
                let motion = match &m.motion {
                    MotionSpec::Training { speed_m_s, retarget_p, target_half_m } => {
                        let s = uniform(&mut rng, *speed_m_s);
                        vel = (vel.1 * s, vel.0 * s);
                        Motion::Training {
                            bounds: area,
                            retarget_p: *retarget_p,
                            target: Rect {
                                x: [-target_half_m, *target_half_m],
                                y: [-target_half_m, *target_half_m],
                            },
                        }
                    }
                    MotionSpec::Benchmark { amplitude_m_s, omega_rad_s } => {
                        let mut a = [0.0; 2];
                        let mut w = [0.0; 2];
                        for k in 0..2 {
                            let sign = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
                            a[k] = sign * uniform(&mut rng, *amplitude_m_s);
                            w[k] = uniform(&mut rng, *omega_rad_s);
                        }
                        vel = (1.1 * a[0], 1.1 * a[1]);
                        Motion::Benchmark { amplitude: a, omega: w, bounds: area }
                    }
                    MotionSpec::Walk { speed_m_s, turn_sigma, stop_rate_hz } => {
                        let s = uniform(&mut rng, *speed_m_s);
                        vel = (vel.1 * s, vel.0 * s);
                        Motion::Walk {
                            speed: s,
                            heading,
                            turn_sigma: *turn_sigma,
                            stop_rate: *stop_rate_hz,
                            stopped_for: 0.0,
                            bounds: area,
                        }
                    }
                    MotionSpec::SuddenStop { speed_m_s, stop_rate_hz } => {
                        let s = uniform(&mut rng, *speed_m_s);
                        vel = (vel.1 * s, vel.0 * s);
                        Motion::SuddenStop {
                            velocity: [vel.0, vel.1],
                            stop_rate: *stop_rate_hz,
                            stopped_for: 0.0,
                            bounds: area,
                        }
                    }
                    MotionSpec::Thrown { speed_m_s, lead_m } => {
                        vel = (0.0, 0.0);
                        pos = [area.x[1] + 1.0 + radius, area.y[1] + 50.0];
                        Motion::Thrown {
                            speed: uniform(&mut rng, *speed_m_s),
                            lead: uniform(&mut rng, *lead_m),
                            waiting: rng.gen_range(0.0..3.0),
                            bounds: area,
                        }
                    }
                };
                obstacles.push(Obstacle {
                    id: 0,
                    footprint: Footprint::Cylinder { radius },
                    z: m.z_m,
                    pos,
                    vel: [vel.0, vel.1],
                    max_speed: m.max_speed_m_s.unwrap_or(f64::INFINITY),
                    motion,
                });
            }
        }
        let tilt = uniform(&mut rng, [0.0, f.initial_tilt_deg]).to_radians();
        let dir = rng.gen_range(0.0..std::f64::consts::TAU);
        let h = crate::vehicle::G_M_S2 * tilt.tan();
        let initial_accel = [h * dir.cos(), h * dir.sin(), 0.0];
        let world_rng = ChaCha8Rng::seed_from_u64(rng.gen());
        Instance { world: World::new(obstacles, world_rng), start, goal, initial_accel }
    }
}
