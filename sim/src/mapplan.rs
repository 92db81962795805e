//! A planner on the student's own input: the expert's fan and rollouts
//! ([`crate::expert::rollout`]) against obstacles read from the policy's input alone, the
//! LiDAR tensor (distance map, point flow: the paper layout's three channels, and the
//! range change where `MapExpert::range_channel` reads it) and the 9 state values.
//!
//! Its command is a function of exactly what the policy network sees on the same tick,
//! with no memory and no privileged state, so as a teacher its labels are ones a network
//! can fit (the privileged expert's depend on obstacles hidden from the LiDAR, exact
//! velocities, its last choice and where it has been); as a benchmark row it measures how
//! far that input alone can take a planner.
//!
//! What it reads, per azimuth sector of the map (10 degrees): the nearest return's
//! horizontal range over the sector's six elevation rows (the height filter has already
//! kept only returns near the fly height), taken as a disc across the sector's chord; and
//! the azimuth flow at that cell, which with the drone's own velocity gives the obstacle's
//! velocity across the line of sight (a static point's flow is the drone's motion alone;
//! motion along the line of sight is taken as none). Discs moving faster than
//! [`MapPlannerParams::moving_min_m_s`] get the expert's moving-obstacle margin.
//!
//! The fan is the expert's (32 headings x 3 speeds, "keep going" and "stop") plus a creep
//! at 0.1 of the cruise speed, and a fan member whose 2 s rollout collides is scored again
//! as flying 0.5 s and stopping: among dense columns every straight 2 s rollout of the
//! expert's speeds hits something and, with no memory to back out with, the planner would
//! hover until the timeout ([`MapPlannerParams::stop_after_s`] has the measurements).
//!
//! Motion along the line of sight could in principle be read from the elevation flow of
//! the rows well above the horizon (a point on a column's side nears the drone climbing);
//! tried, it made the planner worse (20 % against 57 % on t1-7d7s, 30 trials). It is not
//! the flow network: read from the simulator's exact flow of the same cells, that speed is
//! off by 1.1-2.1 m/s rms on static columns and 2.5-3.0 m/s on movers, whose true speed
//! along the line of sight is 1.5 m/s rms, and the planner flies 5 and 1 of 30 trials on
//! t1-7d7s and t1-44s with it (1 of 10 on t1-25d), against 19 and 15 without
//! (`examples/planner_probe`, `map-radial-exact`; `map-radial` reads the input's flow and
//! does no better). A 36 x 6 cell's flow is that of the one point the map shows, at a
//! height known only to within its 10-degree row, and the climb is the range rate times
//! `z / (rho^2 + z^2)`: small where the column is far, uncertain where it is near.
//!
//! Where it fails, every time, is a mover nearing along the line of sight: of the 29
//! collisions in 100 trials of t1-7d7s and the 88 of t1-25d (`planner_probe map ROW 100`
//! with `TRACE=1`, seed 0) every one was with a mover nearing the drone, at a median 2.7 and
//! 2.5 m/s (up to 4.7), its speed across the line of sight at a median 0.5 and 0.9 m/s (16
//! and 26 of them under the 0.6 m/s that makes a disc a mover), the drone at a median 1.5
//! and 1.1 m/s. Planning against a ghost of each disc nearing at 1 m/s more (each moving
//! disc, or every disc) flew worse: 50 of the 100 t1-7d7s trials either way, 3 of t1-25d
//! (moving discs), against 71 and 12. Nor did its other settings help on t1-7d7s (100
//! trials): a cruise speed of 4.5 or 2.5 m/s (64, 61 %), a continuity cost of 0.3 or 0 per
//! m/s (70, 70) or a mover threshold of 0.3 m/s (66). On the held-out motions it flies 18 /
//! 41 / 25 % (random walk, sudden stop, thrown objects), its collisions again with what
//! nears it (68 of 82, 58 of 59 and 73 of 74); the walkers near at a median 0.9 m/s and
//! the drone closes on them at 1.8.
//!
//! That motion is what the planner lacks, not the map's geometry: [`plan_knowing_motion`]
//! gives each disc the true velocity of the obstacle it saw ([`know_motion`]) and flies
//! 7 + 7 as the privileged expert does, 25 dynamic far better than without it (the
//! measurements are there); it is a teacher for a student whose flow is to learn what the
//! labels know.
//!
//! Among dense static columns (44 static) the cost is the sectors instead: on the true
//! nearest obstacle of each sector, filling only the sector of its centre, the planner
//! flies 26 of 30 trials; filling every sector its surface reaches, as the map does, 20
//! (10 timeouts); on the map itself, knowing the motion, 18 (`examples/planner_probe`).
//! Tried, not kept: a sector joining one neighbour at a similar range (within 0.5 m) has
//! its disc at their shared edge rather than at its centre (14 against 15 of 30 on 44
//! static, 20 against 19 on t1-7d7s).
//!
//! The timeouts on 44 static were the planner hovering where it stopped, every way forward
//! ruled out or dearer than staying: two columns' faces 0.4 m either side of the way on, inside the
//! fan's static margin. Two changes let it out, each measured on the map itself
//! (`planner_probe map`, seed 0):
//! - it aims at the most goal-ward open direction rather than at the goal
//!   ([`MapPlannerParams::gap_cap_m`]), so a pocket's side is worth flying towards;
//! - the rollouts at the creep's speed or slower (hovering included) keep a fifth of the
//!   static margin ([`MapPlannerParams::creep_margin_fraction`]), unless a moving disc is
//!   within 2 m.
//!
//! Of 30 trials of 44 static, 15 before, 18 with the first, 22 with the second, 24 with
//! both, 23 with the second kept from movers. Among movers the second alone was costly:
//! 39 of 100 t2-medium trials against 67 before and 75 with the first, 56 with both, 71
//! with both and the mover condition. Over 100 trials a row (seed 0) the planner with both
//! flies 71 / 40 / 5 / 12 / 75 / 93 / 71 / 30 % on the eight Table I and II rows against
//! 63 / 25 / 0 / 6 / 49 / 96 / 67 / 19 % before.
//!
//! Which part of the motion it lacks, measured on the real map ([`know_motion_part`],
//! `planner_probe map-motion-along | map-motion-across | map-motion | map`, 30 trials, seed
//! 0, t1-7d7s / t1-25d): knowing the true motion 30 / 21; only its part across the line of
//! sight (none along it) 29 / 14; only its part along the line of sight (the network's flow
//! across it) 26 / 3; neither 20 / 5. So the motion along the line of sight matters on 7 +
//! 7 but the one across it matters more, and the network's azimuth flow gives it badly: read
//! as a speed across the line of sight at each disc it was 2.2 m/s rms off on static
//! columns and 2.4 on movers, whose true speed across it is 1.6 m/s rms (10 trials of
//! t1-7d7s, a probe not kept in the tree). Motion
//! by association in space ([`p2m_core::assoc`], `--flow association`: the fine grids placed
//! in the world from the drone's positions, each cell's point matched with the nearest older
//! hit) gives both parts from the map itself, and the planner reading its channels
//! ([`MapExpert::range_channel`]) flies 87 / 45 / 7 / 26 / 75 / 100 / 92 / 66 % on the eight Table
//! I and II rows (100 trials, seed 0; 87 / 43 / 11 / 29 / 73 / 100 / 92 / 66 % remeasured on
//! 2026-12-24), against 71 / 40 / 5 / 12 / 75 / 93 / 71 / 30 % on the paper-form network's flow
//! (above). Its aperture (a column sliding across the line of sight matches its own nearest point)
//! is what [`p2m_core::assoc::Motion::Rigid`] answers, each compact surface moved as one body
//! (`--flow association-rigid`): 89 / 58 / 16 / 34 / 76 / 99 / 97 / 64 % in the same
//! session. The interval matters for rigid bodies: over 7 ticks in place of 10 (`--flow
//! association-rigid-7`, [`p2m_core::assoc::AssocConfig::named`]) the planner flies 93 / 72 /
//! 14 / 48 / 73 / 99 / 94 / 80 % (100 trials, seed 0, 2026-12-25), and `planner_probe map`
//! gives 68 and 67 % on t1-13d13s and 45 and 43 % on t1-25d over 6 and 8 ticks, 58 and 34 %
//! over 10 (its default, chosen with the nearest matches and a median per disc).
//!
//! On the two dense dynamic rows it is the movers' motion the planner lacks (`planner_probe
//! map-error`, `FLOW=association-rigid-7`, 30 trials, seed 0, t1-25d19s / t1-25d; on the same
//! trials `p2m bench --controller map-expert-range` flies the same 1 / 14, where 100 trials give
//! 14 / 48 %): reading association it flies 1 / 14; with the true velocity of every moving disc
//! 17 / 22 (of every disc, `map-motion`, 17 / 21; on the true obstacles, `exact`, 26 of the
//! t1-25d19s trials, on the map's sectors filled from them with the true motion,
//! `sector-disc-fill`, 21); with that of the moving discs whose cell
//! association moved as a body (two thirds of them) 15 / 24, of the other moving discs 11 / 16,
//! of the static discs 4 / 8 (on t1-25d fewer than reading association; why was not
//! measured). Within 6 m the moving discs' velocity across the line of sight is 0.97 / 0.86
//! m/s rms off where a body moved them (their true velocity across it: 1.57 / 1.53 m/s rms),
//! 1.67 / 1.59 where their cell's own match did (1.72 / 1.66: little better than reading
//! nothing); along it 0.96 / 0.80 and 1.21 / 1.19. Most of the bodies' error is a tail: 18 /
//! 16 % of those discs are more than 1 m/s off across and hold 79 / 73 % of its square.
//!
//! Neither a shorter nor a longer interval narrows the bodies' error (0.95 / 0.83 / 0.88 /
//! 1.04 m/s over 4 / 7 / 10 / 14 ticks, 10 trials of t1-25d, where the static discs' error
//! falls from 1.06 over 4 ticks to 0.59-0.64), so it is not the grid's quantisation alone;
//! nor is it where the bodies are found: on 5 trials of t1-25d the 82 % of those discs
//! moved by their centroids are 0.68 m/s rms off, 0.64 where both surfaces span as many
//! columns (those moved by an end, 1.01-1.14). Tried, in probe builds not kept (10 trials,
//! against the same build's 1.22 m/s rms across on t1-25d19s's moving discs, 0.98 on its
//! bodies, 0.83 on t1-25d's bodies): segmenting within 0.2 or 0.3 m instead of 0.5 (moving
//! discs 1.18, 1.17; t1-25d19s); cutting a surface at a ridge of range along a row, two
//! columns side by side (the share of moving discs moved as bodies stayed at 70-71 %;
//! t1-25d19s); the mean of the bodies' motion over 7 and 10, 5, 7 and 10, or 7 and 14 ticks
//! (bodies 0.92 / 0.90 / 0.92; t1-25d19s); the mean of the two ends' shifts in place of the
//! centroid's, ends that must agree within 0.3 m, or surfaces whose widths must agree within
//! a cell (bodies 0.89 / 0.80 / 0.76; t1-25d, the last two by leaving a third and more of
//! the bodies to their matches); and, not a change to the bodies, the drone's mean velocity
//! over the interval in place of its last (the static discs stayed 0.64 m/s off; t1-25d).
//! None lowered the bodies' error by more than 8 % but by handing bodies to their matches,
//! and none was kept.
//!
//! The bodies' error across the line of sight is flat in range (0.88 / 0.81 / 0.80 / 0.89 /
//! 0.90 m/s rms at 1-2 / 2-3 / 3-4 / 4-5 / 5-6 m; 1.06 within 1 m; 30 trials of t1-25d), and
//! grows where another obstacle lies within 1 m of the disc's point: 0.73 m/s rms with none
//! (78 % of the body discs), 1.15 with one, 1.57 with two. Tried on 2026-12-25 in probe
//! builds not kept (t1-25d, seed 0; the bodies' 0.86 m/s rms, 0.73 uncrowded, and 14 of 30
//! trials, 48 of 100, with none): each fine cell's point where it was measured in its cell
//! instead of at the cell's centre (the nearest hit's direction carried from the geometry
//! stage, 1/254 of a cell): 0.84, uncrowded 0.74, 9 of 30; the geometry's point window cut
//! from 100 to 40 or 20 ms (less smear of a mover): 0.91 and 1.67 (sparser grids), 13 and 3
//! of 30; each sector's velocity smoothed over ticks while it shows the same obstacle (the
//! obstacle known from the world, a bound on what smoothing could give; 0.3 and 0.1 of the
//! new value a tick): 0.82 and 0.92, 14 and 13 of 30; the motion along the line of sight
//! taken from the matches' median or from the surfaces' nearest points in place of the
//! centroids' (0.80 m/s rms along): 1.01 and 0.89. So the error is neither the cells'
//! quantisation nor the window nor independent from tick to tick. One change narrowed it:
//! each centroid pushed away from the drone by 0.64 / 0.8 / 1.0 of the two surfaces' mean
//! half-width (a column's visible face has its centroid in front of its axis, and turns
//! with the line of sight): uncrowded bodies 0.66 / 0.65 / 0.66 m/s rms across, 9 % of them
//! more than 1 m/s off in place of 14 %, along the line of sight 0.82-0.84 (100 trials of
//! t1-25d, against 0.74 and 0.79 without). Over 100 trials the planner flew 46 / 43 / 48 of
//! t1-25d (48 without) and 19 / 21 / 23 of t1-25d19s (14 without): not kept, as it moves
//! t1-25d nowhere and the shipped policy trained on the channels without it. What is left is
//! the crowded bodies (one other obstacle within 1 m: 1.11-1.16 m/s rms with the push, 1.15
//! without) and the movers no body moved (a quarter of the moving discs: 1.56 m/s rms off
//! across, against their own 1.62).

use p2m_core::dims::{
    D_MAX_M, FINE_H, FLOW_GAP, FLOW_SCALE_AZ, FLOW_SCALE_RANGE_M, FOV_EL_MAX_DEG, FOV_EL_MIN_DEG,
    FRAME_W, MAP_H, MAP_W, POOL, TICK_HZ,
};
use p2m_core::flow::{FlowEstimator, FlowStage};
use p2m_core::nn::{Lidar, STATE_LEN};
use p2m_core::pipeline::FLAG_POLICY_COMMAND;
use p2m_core::rangeflow::{range_change_along, RangeChange, PAIR_S};
use serde::Serialize;

use crate::episode::{Controller, Observation};
use crate::expert::{rollout_by, track, ExpertParams, RULED_OUT};
use crate::policy::PolicyController;
use crate::reward::R_D;
use crate::vehicle::VehicleParams;
use crate::world::World;

/// Gain of the vertical command on the vertical velocity, 1/s: the policy's input holds
/// no height (the height filter keeps the ground out of the map, the state has no
/// altitude), so what can be asked of it vertically is damping.
pub const VERTICAL_DAMPING_PER_S: f64 = 3.0;
/// Largest vertical command of [`vertical_hold`], m/s^2.
pub const VERTICAL_LABEL_MAX_M_S2: f64 = 4.0;

/// The vertical command from the vertical velocity alone: `-3 v_z`, within +-4 m/s^2.
pub fn vertical_hold(v_z: f64) -> f64 {
    (-VERTICAL_DAMPING_PER_S * v_z).clamp(-VERTICAL_LABEL_MAX_M_S2, VERTICAL_LABEL_MAX_M_S2)
}

/// Tuning of the map planner.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MapPlannerParams {
    /// The fan, rollouts, margins and tracking law (the expert's; its height and
    /// visibility settings are not used).
    pub plan: ExpertParams,
    /// A disc whose velocity across the line of sight is above this is a moving obstacle,
    /// m/s.
    pub moving_min_m_s: f64,
    /// Cost per m/s of choosing a velocity other than the one flown now.
    pub continuity: f64,
    /// A disc's radius as a fraction of half its sector's chord at its range: the return
    /// may lie anywhere across the sector, so 1 is safe, but then every dense field looks
    /// like a wall from a few metres (adjacent sectors' discs touch, and a gap opens only
    /// where a whole sector is free); the disc shrinks as the drone nears it. 0.5 measured
    /// 57 % / 40 % on t1-7d7s / t1-44s against 53 / 30 for 1.0 (30 trials).
    pub chord_fraction: f64,
    /// One more speed in the fan, as a fraction of the cruise speed (0: none): a creep
    /// (0.35 m/s) whose 2 s rollout fits between columns where the expert's slowest
    /// (1.05 m/s) does not, so the planner edges on where it would hover.
    pub creep_fraction: f64,
    /// A fan member whose rollout collides is scored again flying it for this long and then
    /// stopping, s (0: not): it is safe to start towards a gap the planner could stop short
    /// of, and the next tick replans anyway.
    ///
    /// With both (creep 0.1, stop after 0.5 s) the planner measured 49 / 63 / 25 % on
    /// t1-44s / t1-7d7s / t1-13d13s against 42 / 57 / 21 % without (100 trials, seed 0);
    /// each alone gained less (30 trials).
    pub stop_after_s: f64,
    /// Aim at the most goal-ward open direction instead of the goal (0: the goal): of the
    /// sectors' centres and the goal's direction, the one whose free length (to the first
    /// disc grown by the drone and the static margin), capped at this, times the cosine of
    /// its angle to the goal is largest, m. The fan and its progress term use it; alone, 3
    /// and 6 measured alike (17 and 18 of 30 on 44 static, 20 and 19 on t1-7d7s), 6 better
    /// on t1-13d13s (12 against 8).
    pub gap_cap_m: f64,
    /// The static margin of the rollouts at the creep's speed or slower (hovering and a
    /// slow "keep going" included), as a fraction of the fan's (1: the same), unless a
    /// moving disc is within [`MapPlannerParams::creep_margin_mover_m`]: a pocket of static
    /// columns the fan keeps clear of by its margin is left at a creep.
    pub creep_margin_fraction: f64,
    /// See [`MapPlannerParams::creep_margin_fraction`], m.
    pub creep_margin_mover_m: f64,
}

impl Default for MapPlannerParams {
    fn default() -> Self {
        MapPlannerParams {
            plan: ExpertParams::default(),
            moving_min_m_s: 0.6,
            continuity: 0.8,
            chord_fraction: 0.5,
            stop_after_s: 0.5,
            creep_fraction: 0.1,
            gap_cap_m: 6.0,
            creep_margin_fraction: 0.2,
            creep_margin_mover_m: 2.0,
        }
    }
}

/// One obstacle read from the map: a disc in the drone-centred, world-aligned plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Disc {
    /// Centre, m, from the drone.
    pub pos: [f64; 2],
    /// Velocity, m/s (across the line of sight only).
    pub vel: [f64; 2],
    /// Radius, m.
    pub radius: f64,
    /// Faster than [`MapPlannerParams::moving_min_m_s`].
    pub moving: bool,
}

/// The centre elevation of coarse map row `j`, radians.
pub fn row_elevation(j: usize) -> f64 {
    let fine = (FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) / FINE_H as f64;
    (FOV_EL_MIN_DEG + (POOL * j) as f64 * fine + 0.5 * POOL as f64 * fine).to_radians()
}

/// The obstacles in a policy input: one disc per azimuth sector with a return.
/// `velocity` is the drone's horizontal velocity, m/s.
pub fn discs(prm: &MapPlannerParams, lidar: &Lidar, velocity: [f64; 2]) -> Vec<Disc> {
    discs_with_range(prm, lidar, velocity, None)
}

/// Sector `i`'s nearest return in a policy input, the one its disc is read from: its
/// horizontal range, m, and its row; `None` where the sector has none (0 or not a number in
/// every row).
pub fn nearest_return(lidar: &Lidar, i: usize) -> Option<(f64, usize)> {
    let d_max = f64::from(D_MAX_M);
    let mut best: Option<(f64, usize)> = None;
    for j in 0..MAP_H {
        let m = f64::from(*lidar[0].get(i)?.get(j)?);
        // Nothing in range (0), or not a number.
        if m.is_nan() || m <= 0.0 {
            continue;
        }
        let rho = d_max * (1.0 - m.min(1.0)) * row_elevation(j).cos();
        if best.is_none_or(|b| rho < b.0) {
            best = Some((rho, j));
        }
    }
    best
}

/// [`discs`], and with `range` (each cell's change of range over the flow stage's pair, m)
/// each disc's velocity along the line of sight too: the range rate of its cell, made
/// horizontal (`/ cos` of the row's elevation), plus the drone's own velocity along the
/// line of sight (a static point's range rate is minus that). A cell whose change is
/// exactly 0 (the baseline's "unknown": no return in one of the frames) adds none.
pub fn discs_with_range(
    prm: &MapPlannerParams,
    lidar: &Lidar,
    velocity: [f64; 2],
    range: Option<&RangeChange>,
) -> Vec<Disc> {
    let sector = core::f64::consts::TAU / MAP_W as f64;
    // Azimuth flow: frame pixels over the pair spacing.
    let rad_per_px_s =
        core::f64::consts::TAU / FRAME_W as f64 * f64::from(TICK_HZ) / FLOW_GAP as f64;
    let mut out = Vec::with_capacity(MAP_W);
    for i in 0..MAP_W {
        let Some((rho, j)) = nearest_return(lidar, i) else { continue };
        let theta = (i as f64 + 0.5) * sector;
        let (s, c) = theta.sin_cos();
        let omega = f64::from(lidar[2][i][j]) * f64::from(FLOW_SCALE_AZ) * rad_per_px_s;
        let omega = if omega.is_finite() { omega } else { 0.0 };
        // Across the line of sight: the flow's part plus the drone's own (a static
        // point's flow cancels the drone's velocity).
        let v_t = rho * omega + (-s * velocity[0] + c * velocity[1]);
        let w = range.map_or(0.0, |r| f64::from(r.0[i][j]));
        let v_r = if w != 0.0 && w.is_finite() {
            w / f64::from(PAIR_S) / row_elevation(j).cos() + (c * velocity[0] + s * velocity[1])
        } else {
            0.0
        };
        out.push(Disc {
            pos: [rho * c, rho * s],
            vel: [-s * v_t + c * v_r, c * v_t + s * v_r],
            radius: prm.chord_fraction * rho * (0.5 * sector).sin(),
            moving: v_t.hypot(v_r) > prm.moving_min_m_s,
        });
    }
    out
}

/// The discs with their true motion: each takes the velocity of the obstacle of `world`
/// whose surface passes within [`MOTION_MATCH_M`] of the disc's arc (its range across its
/// sector, from the drone at `position`; the nearest such surface), moving if that
/// obstacle moves; a disc no obstacle explains keeps the velocity the flow gave it.
///
/// A teacher's privilege on one thing only, the motion the flow is meant to show: the
/// geometry is still the map's. Measured (`examples/planner_probe`, 30 trials, seed 0),
/// the planner on the map flies 30 / 28 / 19 of the t1-7d7s / t1-13d13s / t1-25d trials
/// knowing the motion, 19 / 7 / 0 with the flow's; on the true nearest obstacle of each
/// sector with only the motion across the line of sight (a perfect azimuth flow) it flies
/// 18 of the t1-7d7s trials and 4 of the t1-25d ones: what it lacks is the motion along the
/// line of sight.
pub fn know_motion(discs: &mut [Disc], world: &World, position: [f64; 3]) {
    for d in discs {
        if let Some(o) = shown_obstacle(d, world, position) {
            d.vel = o.vel;
            d.moving = o.is_dynamic();
        }
    }
}

/// The obstacle of `world` disc `d` shows, as [`know_motion`] finds it: the one whose
/// surface passes nearest to the disc's arc, within [`MOTION_MATCH_M`]; `None` where none
/// does.
pub fn shown_obstacle<'w>(
    d: &Disc,
    world: &'w World,
    position: [f64; 3],
) -> Option<&'w crate::world::Obstacle> {
    let sector = core::f64::consts::TAU / MAP_W as f64;
    let rho = d.pos[0].hypot(d.pos[1]);
    let theta = d.pos[1].atan2(d.pos[0]);
    let mut best: Option<(f64, &crate::world::Obstacle)> = None;
    for o in &world.obstacles {
        let mut near = f64::INFINITY;
        for k in 0..5 {
            let a = theta + sector * (k as f64 / 4.0 - 0.5);
            let q = [position[0] + rho * a.cos(), position[1] + rho * a.sin(), position[2]];
            near = near.min(o.clearance(q).abs());
        }
        if near < MOTION_MATCH_M && best.is_none_or(|b| near < b.0) {
            best = Some((near, o));
        }
    }
    best.map(|(_, o)| o)
}

/// Which part of the true motion [`know_motion_part`] gives a disc.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MotionPart {
    /// All of it ([`know_motion`]).
    #[default]
    All,
    /// Along the line of sight only; across it, what the map's flow gives.
    Along,
    /// Across the line of sight only; along it, what the map gives (nothing, without a
    /// range channel).
    Across,
}

/// [`know_motion`], keeping of the true velocity only `part` (its component along or
/// across the line of sight to the disc's centre) and of the discs' own the other: which of
/// the two the planner lacks.
pub fn know_motion_part(
    discs: &mut [Disc],
    world: &World,
    position: [f64; 3],
    part: MotionPart,
    moving_min_m_s: f64,
) {
    if part == MotionPart::All {
        know_motion(discs, world, position);
        return;
    }
    let est: Vec<Disc> = discs.to_vec();
    know_motion(discs, world, position);
    for (o, e) in discs.iter_mut().zip(&est) {
        let r = o.pos[0].hypot(o.pos[1]);
        if r <= 1e-6 {
            continue;
        }
        let u = [o.pos[0] / r, o.pos[1] / r];
        let along = |x: &Disc| x.vel[0] * u[0] + x.vel[1] * u[1];
        let across = |x: &Disc| -x.vel[0] * u[1] + x.vel[1] * u[0];
        let (a, t) = match part {
            MotionPart::Along => (along(o), across(e)),
            _ => (along(e), across(o)),
        };
        o.vel = [a * u[0] - t * u[1], a * u[1] + t * u[0]];
        o.moving = o.vel[0].hypot(o.vel[1]) > moving_min_m_s;
    }
}

/// How near an obstacle's surface must pass to a disc's arc for [`know_motion`] to take it
/// as what the disc saw, m.
pub const MOTION_MATCH_M: f64 = 0.4;

/// [`plan`] with the discs' motion known ([`know_motion`]): a teacher's command, for a
/// student whose flow is to learn the motion.
pub fn plan_knowing_motion(
    prm: &MapPlannerParams,
    vehicle: &VehicleParams,
    lidar: &Lidar,
    state: &[f32; STATE_LEN],
    world: &World,
    position: [f64; 3],
) -> [f64; 3] {
    plan_with(prm, vehicle, lidar, state, Some((world, position, MotionPart::All)))
}

/// The map planner's command for a policy input (`lidar`, `state`: the goal direction,
/// velocity / 5, last action / 10), m/s^2, world frame.
pub fn plan(
    prm: &MapPlannerParams,
    vehicle: &VehicleParams,
    lidar: &Lidar,
    state: &[f32; STATE_LEN],
) -> [f64; 3] {
    plan_with(prm, vehicle, lidar, state, None)
}

/// [`plan`] with each disc's motion along the line of sight read from `range` (see
/// [`discs_with_range`]).
pub fn plan_with_range(
    prm: &MapPlannerParams,
    vehicle: &VehicleParams,
    lidar: &Lidar,
    state: &[f32; STATE_LEN],
    range: &RangeChange,
) -> [f64; 3] {
    plan_inner(prm, vehicle, lidar, state, None, Some(range))
}

fn plan_with(
    prm: &MapPlannerParams,
    vehicle: &VehicleParams,
    lidar: &Lidar,
    state: &[f32; STATE_LEN],
    motion: Option<(&World, [f64; 3], MotionPart)>,
) -> [f64; 3] {
    plan_inner(prm, vehicle, lidar, state, motion, None)
}

fn plan_inner(
    prm: &MapPlannerParams,
    vehicle: &VehicleParams,
    lidar: &Lidar,
    state: &[f32; STATE_LEN],
    motion: Option<(&World, [f64; 3], MotionPart)>,
    range: Option<&RangeChange>,
) -> [f64; 3] {
    let st = state.map(f64::from);
    let v = [5.0 * st[3], 5.0 * st[4], 5.0 * st[5]];
    let g = [st[0], st[1]];
    let gn = g[0].hypot(g[1]);
    if gn.is_nan() || gn <= 1e-6 || !v.iter().all(|x| x.is_finite()) {
        return [0.0, 0.0, vertical_hold(if v[2].is_finite() { v[2] } else { 0.0 })];
    }
    let mut obstacles = discs_with_range(prm, lidar, [v[0], v[1]], range);
    if let Some((world, position, part)) = motion {
        know_motion_part(&mut obstacles, world, position, part, prm.moving_min_m_s);
    }
    plan_among(prm, vehicle, &obstacles, [g[0] / gn, g[1] / gn], v)
}

/// The planner's command among `obstacles` (drone-centred), towards the unit goal
/// direction `g` from velocity `v`, m/s^2: what [`plan`] does once it has read the discs.
pub fn plan_among(
    prm: &MapPlannerParams,
    vehicle: &VehicleParams,
    obstacles: &[Disc],
    g: [f64; 2],
    v: [f64; 3],
) -> [f64; 3] {
    let p = &prm.plan;
    let start = [0.0, 0.0, p.height_m];
    let stop_after = prm.stop_after_s;
    let g = if prm.gap_cap_m > 0.0 { open_direction(prm, obstacles, g) } else { g };
    // The creep's margin: smaller among static columns, the fan's beside a mover.
    let mover_near =
        obstacles.iter().any(|o| o.moving && o.pos[0].hypot(o.pos[1]) < prm.creep_margin_mover_m);
    let creep_p = if mover_near {
        *p
    } else {
        ExpertParams { margin_m: p.margin_m * prm.creep_margin_fraction, ..*p }
    };
    let score_by = |v_des: [f64; 2], stop: bool| {
        let f = move |t: f64| if stop && t >= stop_after { [0.0; 2] } else { v_des };
        let slow = v_des[0].hypot(v_des[1]) <= 1.01 * p.cruise_m_s * prm.creep_fraction;
        let pp = if slow { &creep_p } else { p };
        let (cost, end) = rollout_by(pp, vehicle, start, v, &f, &|q, t, each| {
            for o in obstacles {
                let d = [q[0] - o.pos[0] - o.vel[0] * t, q[1] - o.pos[1] - o.vel[1] * t];
                each(d[0].hypot(d[1]) - o.radius, o.moving);
            }
        });
        if cost >= RULED_OUT {
            return cost;
        }
        cost - 10.0 * (end[0] * g[0] + end[1] * g[1])
            + prm.continuity * (v_des[0] - v[0]).hypot(v_des[1] - v[1])
    };
    let score = |v_des: [f64; 2]| {
        let c = score_by(v_des, false);
        if stop_after > 0.0 && c >= RULED_OUT {
            score_by(v_des, true)
        } else {
            c
        }
    };
    let mut best = ([0.0; 2], score([0.0; 2]));
    let mut consider = |v_des: [f64; 2]| {
        let c = score(v_des);
        if c < best.1 {
            best = (v_des, c);
        }
    };
    consider([v[0], v[1]]);
    let heading0 = g[1].atan2(g[0]);
    for k in 0..p.headings {
        let h = heading0 + core::f64::consts::TAU * k as f64 / p.headings as f64;
        let creep = (prm.creep_fraction > 0.0).then_some(prm.creep_fraction);
        for f in p.speed_fractions.into_iter().chain(creep) {
            consider([p.cruise_m_s * f * h.cos(), p.cruise_m_s * f * h.sin()]);
        }
    }
    let a = track(p, best.0, v, p.height_m);
    [a[0], a[1], vertical_hold(v[2])]
}

/// The direction [`MapPlannerParams::gap_cap_m`] aims at, a unit vector.
fn open_direction(prm: &MapPlannerParams, obstacles: &[Disc], g: [f64; 2]) -> [f64; 2] {
    let grow = R_D + prm.plan.margin_m;
    let free = |u: [f64; 2]| {
        let mut t_min = prm.gap_cap_m;
        for o in obstacles {
            let r = o.radius + grow;
            let along = o.pos[0] * u[0] + o.pos[1] * u[1];
            if along <= 0.0 {
                continue;
            }
            let off2 = o.pos[0] * o.pos[0] + o.pos[1] * o.pos[1] - along * along;
            if off2 >= r * r {
                continue;
            }
            t_min = t_min.min((along - (r * r - off2).sqrt()).max(0.0));
        }
        t_min
    };
    let sector = core::f64::consts::TAU / MAP_W as f64;
    let mut best = (g, free(g));
    for i in 0..MAP_W {
        let a = (i as f64 + 0.5) * sector;
        let u = [a.cos(), a.sin()];
        let s = free(u) * (u[0] * g[0] + u[1] * g[1]);
        if s > best.1 {
            best = (u, s);
        }
    }
    best.0
}

/// The map planner as a controller: the core pipeline makes the policy input from the
/// emulated Mid-360's packets (its policy's own command is not used) and the planner flies
/// on it; ticks without a complete, fresh input fly the pipeline's safe fallback.
pub struct MapExpert<E: FlowEstimator> {
    prm: MapPlannerParams,
    eyes: PolicyController<E>,
    /// Plans with the discs' true motion ([`plan_knowing_motion`]).
    pub knows_motion: bool,
    /// With `knows_motion`: which part of the true motion it knows ([`MotionPart`]); with
    /// `reads_range` too, the part it does not know along the line of sight is the range
    /// reading's.
    pub known_part: MotionPart,
    /// Plans with each disc's motion along the line of sight from the core's range-flow
    /// baseline along the pipeline's own flow ([`range_change_along`], the mean of the
    /// last [`RANGE_MEAN_LEN`] ticks as the flow is), [`plan_with_range`].
    ///
    /// Measured, it flies worse than without (`p2m bench --controller map-expert-range --flow
    /// models/flow.p2mm`, 30 trials, seed 0): 11 against 20 of t1-7d7s, 1 against 5 of t1-25d.
    /// Along the int8 network's flow the baseline is off by 2.0-3.4 m/s rms on moving cells where
    /// zero change is off by 1.5-2.1 (`p2m flow-eval`, held-thrown aside): it makes movers
    /// of static columns and misses the movers. The learned range channel
    /// ([`MapExpert::range_channel`], `models/flow-range.p2mm`, 0.95-1.8 m/s rms on moving
    /// cells) does not make it better either: 12 and 1 of 30 against 18 and 4 for the
    /// planner on that network's flow without it; ignoring line-of-sight speeds under 1 or
    /// 2 m/s gave 15 and 1, 16 and 4.
    pub reads_range: bool,
    /// With `reads_range`: take the change of range from the flow stage's own third channel
    /// (a range-flow network's estimate, or motion by association's,
    /// [`p2m_core::assoc::Associator`], as the stage reports it) instead of the baseline.
    /// Behind the associator the azimuth flow the discs' motion across the line of sight
    /// comes from is the associator's too: the planner then reads motion by association
    /// alone (the module's docs have the rows).
    pub range_channel: bool,
    ranges: [RangeChange; RANGE_MEAN_LEN],
    ranges_seen: usize,
}

/// The change of range a flow stage reports in its third channel (a range-flow network's
/// estimate, or motion by association's), m over the stage's 0.5 s: what the policy's
/// fourth input channel carries, and what [`plan_with_range`] reads.
pub fn range_channel<E: FlowEstimator>(stage: &FlowStage<E>) -> RangeChange {
    let mut w = RangeChange(stage.point_flow().0[2]);
    w.0.iter_mut().flatten().for_each(|x| *x *= FLOW_SCALE_RANGE_M);
    w
}

/// Ticks of range change averaged, as the point flow is (the flow stage's mean).
pub const RANGE_MEAN_LEN: usize = p2m_core::dims::FLOW_AVG_LEN;

impl<E: FlowEstimator> MapExpert<E> {
    /// A map planner seeing through `eyes`.
    pub fn new(prm: MapPlannerParams, eyes: PolicyController<E>) -> Self {
        MapExpert {
            prm,
            eyes,
            knows_motion: false,
            known_part: MotionPart::All,
            reads_range: false,
            range_channel: false,
            ranges: [RangeChange::ZERO; RANGE_MEAN_LEN],
            ranges_seen: 0,
        }
    }

    /// The mean change of range over the last ticks, from the eyes' flow stage.
    fn range_mean(&mut self) -> RangeChange {
        let stage = self.eyes.pipeline().flow();
        if self.range_channel {
            return range_channel(stage);
        }
        let (image0, image1) = stage.pair();
        let mut w = RangeChange::ZERO;
        range_change_along(&image0, &image1, stage.raw(), &mut w);
        self.ranges[self.ranges_seen % RANGE_MEAN_LEN] = w;
        self.ranges_seen += 1;
        let n = self.ranges_seen.min(RANGE_MEAN_LEN);
        let mut mean = RangeChange::ZERO;
        for r in &self.ranges[..n] {
            for (m, x) in mean.0.iter_mut().flatten().zip(r.0.iter().flatten()) {
                *m += x / n as f32;
            }
        }
        mean
    }

    /// What it sees through.
    pub fn eyes(&self) -> &PolicyController<E> {
        &self.eyes
    }
}

impl<E: FlowEstimator> Controller for MapExpert<E> {
    fn name(&self) -> String {
        if self.reads_range { "map-expert-range" } else { "map-expert" }.into()
    }

    fn needs_lidar(&self) -> bool {
        true
    }

    fn reset(&mut self) {
        self.eyes.reset();
        self.ranges_seen = 0;
    }

    fn act(&mut self, obs: &Observation<'_>) -> [f64; 3] {
        let fallback = self.eyes.act(obs);
        let range = self.reads_range.then(|| self.range_mean());
        if self.eyes.last_flags() & FLAG_POLICY_COMMAND == 0 {
            return fallback;
        }
        let p = self.eyes.pipeline();
        let known = self.knows_motion.then_some((obs.world, obs.position, self.known_part));
        let (l, s) = (p.lidar(), p.state_input());
        let a = plan_inner(&self.prm, obs.vehicle, l, s, known, range.as_ref());
        self.eyes.commanded(a);
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use p2m_core::nn::OBS_C_MAX;

    /// A policy input with one return at range `d` in sector `i`, row 0, and azimuth flow
    /// `flow_px` (frame pixels over the pair spacing) there.
    fn input(i: usize, d: f32, flow_px: f32) -> Lidar {
        let mut l: Lidar = [[[0.0; MAP_H]; MAP_W]; OBS_C_MAX];
        l[0][i][0] = (D_MAX_M - d) / D_MAX_M;
        l[2][i][0] = flow_px / FLOW_SCALE_AZ;
        l
    }

    fn state(goal: [f32; 2], v: [f32; 2]) -> [f32; STATE_LEN] {
        [goal[0], goal[1], 0.0, v[0] / 5.0, v[1] / 5.0, 0.0, 0.0, 0.0, 0.0]
    }

    #[test]
    fn the_range_rate_gives_a_disc_its_motion_along_the_line_of_sight() {
        let prm = MapPlannerParams::default();
        let lidar = input(0, 5.0, 0.0);
        let theta = (5.0f64).to_radians();
        let (c, s) = (theta.cos(), theta.sin());
        let radial = |d: &Disc| d.vel[0] * c + d.vel[1] * s;
        // Nearing at 2 m/s horizontally: the 3-D range shrinks by 2 cos(el) m/s.
        let mut w = RangeChange::ZERO;
        w.0[0][0] = (-2.0 * f64::from(PAIR_S) * row_elevation(0).cos()) as f32;
        let d = discs_with_range(&prm, &lidar, [0.0, 0.0], Some(&w));
        assert!((radial(&d[0]) + 2.0).abs() < 1e-3 && d[0].moving, "{:?}", d[0]);
        // The same change seen while the drone flies at a static point at 2 m/s: no motion.
        let d = discs_with_range(&prm, &lidar, [2.0 * c, 2.0 * s], Some(&w));
        assert!(d[0].vel[0].hypot(d[0].vel[1]) < 1e-3 && !d[0].moving, "{:?}", d[0]);
        // No change known (0): none added, as without a range channel.
        let d = discs_with_range(&prm, &lidar, [0.0, 0.0], Some(&RangeChange::ZERO));
        assert_eq!(d, discs(&prm, &lidar, [0.0, 0.0]));
    }

    #[test]
    fn a_static_return_is_a_static_disc_where_it_was_seen() {
        let prm = MapPlannerParams::default();
        // Sector 9 is centred on 95 degrees; the drone flies along +y at 3 m/s, so a static
        // point there streams backwards at -(v x r)/rho: about -0.3 rad/s at 5 m.
        let v = [0.0, 3.0];
        let theta = 95f64.to_radians();
        let omega = -(theta.cos() * v[1]) / 5.0;
        let px = omega / (core::f64::consts::TAU / 96.0 * 2.0);
        let l = input(9, 5.0, px as f32);
        let d = discs(&prm, &l, v);
        assert_eq!(d.len(), 1);
        let rho = 5.0 * row_elevation(0).cos();
        assert!((d[0].pos[0] - rho * theta.cos()).abs() < 1e-4, "{:?}", d[0]);
        assert!((d[0].pos[1] - rho * theta.sin()).abs() < 1e-4);
        assert!(d[0].vel[0].hypot(d[0].vel[1]) < 0.05, "static: {:?}", d[0]);
        assert!(!d[0].moving);
        // The same return with no flow while the drone moves is an obstacle keeping pace.
        let d = discs(&prm, &input(9, 5.0, 0.0), [3.0, 0.0]);
        assert!(d[0].moving, "{:?}", d[0]);
    }

    #[test]
    fn it_flies_to_the_goal_in_the_open_and_around_what_is_ahead() {
        let prm = MapPlannerParams::default();
        let veh = VehicleParams::default();
        let empty: Lidar = [[[0.0; MAP_H]; MAP_W]; OBS_C_MAX];
        // Goal along +y, hovering: it accelerates towards the goal.
        let a = plan(&prm, &veh, &empty, &state([0.0, 1.0], [0.0, 0.0]));
        assert!(a[1] > 4.0 && a[0].abs() < 0.5, "{a:?}");
        // Flying along +y at 3 m/s with a column straight ahead at 2.5 m (sectors 8 and 9
        // meet at 90 degrees): it turns off the line, and it does not accelerate into it.
        let mut l = input(8, 2.5, 0.0);
        l[0][9][0] = l[0][8][0];
        let px = |theta: f64| -(theta.cos() * 3.0) / 2.5 / (core::f64::consts::TAU / 96.0 * 2.0);
        l[2][8][0] = (px(85f64.to_radians()) / 0.6) as f32;
        l[2][9][0] = (px(95f64.to_radians()) / 0.6) as f32;
        let a = plan(&prm, &veh, &l, &state([0.0, 1.0], [0.0, 3.0]));
        assert!(a[0].abs() > 2.0, "it steers aside: {a:?}");
        assert!(a[1] < 0.5, "it does not speed up into the column: {a:?}");
        // Hovering in a half ring 1.6 m ahead (0 to 180 degrees): every fan member of the
        // expert's speeds collides within its 2 s rollout, and it holds; the creep and the
        // rollouts that stop after 0.5 s let it edge forward.
        let mut l: Lidar = [[[0.0; MAP_H]; MAP_W]; OBS_C_MAX];
        for i in 0..18 {
            l[0][i][0] = (D_MAX_M - 1.6) / D_MAX_M;
        }
        let hover = state([0.0, 1.0], [0.0, 0.0]);
        let held = MapPlannerParams { creep_fraction: 0.0, stop_after_s: 0.0, ..prm };
        let a = plan(&held, &veh, &l, &hover);
        assert!(a[1] <= 0.0, "without them it does not go on: {a:?}");
        let a = plan(&prm, &veh, &l, &hover);
        assert!(a[1] > 0.3, "it edges on: {a:?}");
        // Bad input: a NaN velocity gets a hover command, not a NaN.
        let a = plan(&prm, &veh, &empty, &state([0.0, 1.0], [f32::NAN, 0.0]));
        assert!(a.iter().all(|x| x.is_finite()), "{a:?}");
    }

    #[test]
    fn it_aims_at_the_open_direction_nearest_the_goal() {
        let prm = MapPlannerParams::default();
        let at = |deg: f64, rho: f64| {
            let t = deg.to_radians();
            Disc { pos: [rho * t.cos(), rho * t.sin()], vel: [0.0; 2], radius: 0.1, moving: false }
        };
        let deg = |u: [f64; 2]| u[1].atan2(u[0]).to_degrees();
        // In the open, and with only a far return ahead (beyond the cap), the goal.
        assert_eq!(open_direction(&prm, &[], [0.0, 1.0]), [0.0, 1.0]);
        assert_eq!(open_direction(&prm, &[at(90.0, 9.0)], [0.0, 1.0]), [0.0, 1.0]);
        // A wall of returns 1.5 m away from 55 to 125 degrees, the goal at 90: the aim turns
        // past its end on either side (past the end's disc grown by the drone and margin,
        // about 26 degrees at that range), not further than it must.
        let wall: Vec<Disc> = (0..15).map(|k| at(55.0 + 5.0 * k as f64, 1.5)).collect();
        let a = deg(open_direction(&prm, &wall, [0.0, 1.0]));
        assert!((15.0..=30.0).contains(&a) || (150.0..=165.0).contains(&a), "{a}");
        // Goal at 100 degrees: the side nearer the goal.
        let g = [100f64.to_radians().cos(), 100f64.to_radians().sin()];
        let a = deg(open_direction(&prm, &wall, g));
        assert!((150.0..=165.0).contains(&a), "{a}");
        // Off: the goal.
        let off = MapPlannerParams { gap_cap_m: 0.0, ..prm };
        let v = [0.0; 3];
        let veh = VehicleParams::default();
        let a_on = plan_among(&prm, &veh, &wall, g, v);
        let a_off = plan_among(&off, &veh, &wall, g, v);
        assert!(a_on != a_off, "{a_on:?}");
    }

    #[test]
    fn it_creeps_out_of_a_pocket_of_static_columns_but_not_beside_a_mover() {
        let prm = MapPlannerParams::default();
        let veh = VehicleParams::default();
        // Hovering between two columns' near faces 0.4 m either side of the way ahead
        // (returns as the map shows them, one per sector), the goal ahead: the fan's margin
        // rules every way forward out, the creep's smaller one lets it through.
        let d = |x: f64, y: f64| Disc { pos: [x, y], vel: [0.0; 2], radius: 0.03, moving: false };
        let mut pocket = vec![d(0.57, 0.27), d(0.48, 0.33), d(0.43, 0.43), d(0.40, 0.58)];
        pocket.extend([d(-0.40, 0.57), d(-0.44, 0.44), d(-0.50, 0.35), d(-0.60, 0.28)]);
        let v = [0.0; 3];
        let full = MapPlannerParams { creep_margin_fraction: 1.0, ..prm };
        let a = plan_among(&full, &veh, &pocket, [0.0, 1.0], v);
        assert!(a[1] < 0.1, "with the fan's margin it holds: {a:?}");
        let a = plan_among(&prm, &veh, &pocket, [0.0, 1.0], v);
        assert!(a[1] > 0.3 && a[0].abs() < 0.5, "it creeps on between them: {a:?}");
        // The same with a mover 1.5 m to the side: it keeps the fan's margin.
        pocket.push(Disc { pos: [1.5, 0.0], vel: [0.0, 1.0], radius: 0.1, moving: true });
        let a = plan_among(&prm, &veh, &pocket, [0.0, 1.0], v);
        assert!(a[1] < 0.1, "beside a mover it holds: {a:?}");
    }

    #[test]
    fn knowing_the_motion_gives_each_disc_the_velocity_of_what_it_saw() {
        use crate::world::{Footprint, Motion, Obstacle, Rect};
        use rand::SeedableRng;
        let prm = MapPlannerParams::default();
        let bounds = Rect { x: [-50.0, 50.0], y: [-50.0, 50.0] };
        let col = |pos, motion| {
            Obstacle::new(Footprint::Cylinder { radius: 0.4 }, [0.0, 4.0], pos, motion)
        };
        let mover = Motion::Benchmark { amplitude: [0.0, 1.0], omega: [0.0, 0.0], bounds };
        // A column 5 m ahead (+y) coming straight at the drone, which the azimuth flow shows
        // as still; a static one 4 m to the right (+x).
        let mut world = World::new(
            vec![col([0.0, 5.4], mover), col([4.4, 0.0], Motion::Static)],
            rand_chacha::ChaCha8Rng::seed_from_u64(1),
        );
        world.obstacles[0].vel = [0.0, -3.0];
        let d = |theta_deg: f64, rho: f64, vel: [f64; 2]| {
            let t = theta_deg.to_radians();
            Disc { pos: [rho * t.cos(), rho * t.sin()], vel, radius: 0.2, moving: false }
        };
        // The sectors' centres nearest the two: 85 and 5 degrees; a third disc in the open.
        let mut ds = [d(85.0, 5.0, [0.0; 2]), d(5.0, 4.0, [0.5, 0.0]), d(225.0, 6.0, [0.1, 0.2])];
        know_motion(&mut ds, &world, [0.0, 0.0, 2.0]);
        assert_eq!(ds[0].vel, [0.0, -3.0], "{:?}", ds[0]);
        assert!(ds[0].moving);
        assert_eq!(ds[1].vel, [0.0, 0.0], "a static obstacle's flow velocity goes: {:?}", ds[1]);
        assert!(!ds[1].moving);
        assert_eq!(ds[2].vel, [0.1, 0.2], "what no obstacle explains keeps its own: {:?}", ds[2]);
        // Planned on, the approaching column turns the planner off the line where the map
        // alone (it looks static) lets it fly on towards the goal.
        let mut l: Lidar = [[[0.0; MAP_H]; MAP_W]; OBS_C_MAX];
        l[0][8][0] = (D_MAX_M - 5.0) / D_MAX_M;
        let st = state([0.0, 1.0], [0.0, 2.0]);
        let veh = VehicleParams::default();
        let blind = plan(&prm, &veh, &l, &st);
        let knowing = plan_knowing_motion(&prm, &veh, &l, &st, &world, [0.0, 0.0, 2.0]);
        assert!(knowing[0].abs() > blind[0].abs() + 1.0, "{blind:?} {knowing:?}");
    }
}
