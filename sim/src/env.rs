//! The training environment step: world, vehicle, grid caster, rewards and terminations, as
//! the reference trains (one ray per fine cell, no Mid-360 emulation).
//!
//! [`GridEnv::step`] advances one 0.02 s tick under an acceleration command and returns the
//! reward terms (spec section 7) and whether the episode ended (section 8: terminations on
//! the pooled LiDAR distance, truncation at the step limit). The grid it leaves in
//! [`GridEnv::fine`] is what the core's geometry would make of the same hits, so the
//! distance map and flow frames come from the core's own code.

use p2m_core::dims::{MAP_H, MAP_W};
use p2m_core::image::FineGrid;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::episode::DT_S;
use crate::lidar::{GridCaster, GridScan, Scene};
use crate::reward::{self, Dobs, DobsConvention, MovingDisc, Termination, Terms, NEAR_GOAL_M};
use crate::scenario::Scenario;
use crate::vehicle::Vehicle;
use crate::world::{Footprint, World};

/// The outcome of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// The reward terms, unweighted.
    pub terms: Terms,
    /// Why the episode terminated, if it did.
    pub termination: Option<Termination>,
    /// The step limit was reached.
    pub truncated: bool,
}

/// One training environment.
pub struct GridEnv {
    scn: Scenario,
    /// The world.
    pub world: World,
    /// The vehicle.
    pub vehicle: Vehicle,
    /// Start, m.
    pub start: [f64; 3],
    /// Goal, m.
    pub goal: [f64; 3],
    rng: ChaCha8Rng,
    scene: Scene,
    scan: GridScan,
    fine: FineGrid,
    pooled: [[f32; MAP_H]; MAP_W],
    dobs: Dobs,
    d_prev: f64,
    last_cmd: [f64; 3],
    steps: u32,
}

impl GridEnv {
    /// An environment of `scn` at the start of the episode drawn from `seed`.
    pub fn new(scn: &Scenario, seed: u64, convention: DobsConvention) -> Self {
        let inst = scn.instantiate(seed);
        let mut e = GridEnv {
            scn: scn.clone(),
            world: inst.world,
            vehicle: Vehicle::at(inst.start),
            start: inst.start,
            goal: inst.goal,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x0e4e_5eed),
            scene: Scene::new(),
            scan: GridCaster::scan(&Scene::new(), inst.start),
            fine: FineGrid::EMPTY,
            pooled: [[0.0; MAP_H]; MAP_W],
            dobs: Dobs::new(convention),
            d_prev: 0.0,
            last_cmd: [0.0; 3],
            steps: 0,
        };
        e.vehicle.a = inst.initial_accel;
        e.d_prev = e.goal_distance();
        e.observe();
        e
    }

    fn goal_distance(&self) -> f64 {
        let p = self.vehicle.p;
        ((self.goal[0] - p[0]).powi(2)
            + (self.goal[1] - p[1]).powi(2)
            + (self.goal[2] - p[2]).powi(2))
        .sqrt()
    }

    fn observe(&mut self) {
        let p = self.vehicle.p;
        self.scene.gather(&self.world, [p[0], p[1]], f64::from(p2m_core::dims::D_MAX_M), 0.0, 0.0);
        self.scan = GridCaster::scan(&self.scene, p);
        self.fine = self.scan.fine_grid();
        self.pooled = reward::pooled(&self.fine);
    }

    /// The fine grid of the current position (height-filtered distances, m).
    pub fn fine(&self) -> &FineGrid {
        &self.fine
    }

    /// The last scan with the object of every hit.
    pub fn scan(&self) -> &GridScan {
        &self.scan
    }

    /// Steps taken.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// One tick under `cmd` (m/s^2, world, net of gravity).
    pub fn step(&mut self, cmd: [f64; 3]) -> Step {
        let prm = self.scn.vehicle;
        self.vehicle.step(&prm, cmd, DT_S, &mut self.rng);
        let p = self.vehicle.p;
        self.world.step(DT_S, [p[0], p[1]]);
        self.steps += 1;
        self.observe();
        let v = self.vehicle.v;
        let d = self.goal_distance();
        let near = d < NEAR_GOAL_M;
        let speed = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let movers = self.world.obstacles.iter().filter(|o| o.is_dynamic()).filter_map(|o| match o
            .footprint
        {
            Footprint::Cylinder { radius } => Some(MovingDisc { pos: o.pos, vel: o.vel, radius }),
            Footprint::Box { .. } => None,
        });
        let terms = Terms {
            v: reward::r_v(speed, near),
            a: reward::r_a(cmd),
            j: reward::r_j(cmd, self.last_cmd),
            h: reward::r_h(p[2]),
            goal: reward::r_goal(p, v, self.goal, self.d_prev),
            safety: reward::r_safety(&self.pooled),
            dobs: self.dobs.reward([p[0], p[1]], [v[0], v[1]], movers),
        };
        self.d_prev = d;
        self.last_cmd = cmd;
        let nearest = self.pooled.iter().flatten().fold(f64::INFINITY, |m, &x| m.min(f64::from(x)));
        let termination = reward::termination(p, v, cmd, self.start, self.goal, nearest, true);
        Step {
            terms,
            termination,
            truncated: termination.is_none() && self.steps >= self.scn.max_steps,
        }
    }
}
