//! The geometry tick: point batches and the current position in; the fine grid, the
//! distance map and the flow frame out.
//!
//! # The point window
//!
//! Each tick must reflect the points of the last `W` ms, with distances measured from the
//! drone's *current* position. The state keeps, per tick inside the window, a **slot** of
//! world-frame hit points: the nearest point of each of the 1944 partitions as seen from the
//! drone at that tick (before the height filter), stored as millimetre offsets from the
//! drone's position at that tick (the Mid-360's own Cartesian-high resolution; every hit is
//! within `d_max` of its anchor, so an `i16` always holds it). A tick then:
//!
//! 1. drops the slots older than `W` (a slot's time is its tick's time);
//! 2. deskews every new batch by its own pose, classifies its points from the current
//!    position and keeps each partition's nearest in a new slot;
//! 3. re-measures the hits of every older live slot from the current position (the
//!    reference's "stores world-frame hit points and re-measures them each tick"), keeps
//!    each partition's nearest among them and the new points (the newer one on an exact
//!    tie), applies the height filter, and derives the distance map and the flow frame.
//!
//! A slot holds at most 1944 hits whatever the sensor's point rate, so the state is fixed
//! (about 123 KiB, asserted `<= 128 KiB` in a test) and a tick costs the new points plus at
//! most `slots x 1944` re-measured hits, independent of how many raw points the window saw.

use core::hint::select_unpredictable;

use nalgebra::{Matrix3, Vector3};

use crate::dims::*;
use crate::frame::{check_position, BatchTransform, Mount, PointBatch, PoseError};
use crate::image::{DistanceMap, FineGrid, FlowFrame};
use crate::raycast::{
    classify_chunk, tally_codes, verdict, Chunk, ChunkHits, CodeTally, DropCounts, Nearest, CHUNK,
    NO_CELL, ORIGIN_D2_M2,
};

/// Geometry configuration, validated by [`Geometry::new`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeometryConfig {
    /// Point window `W`, milliseconds, `1..=MAX_WINDOW_MS`.
    pub window_ms: u32,
    /// The fixed sensor mount.
    pub mount: Mount,
}

impl GeometryConfig {
    /// 100 ms window, sensor at the body origin.
    pub const DEFAULT: GeometryConfig =
        GeometryConfig { window_ms: DEFAULT_WINDOW_MS, mount: Mount::IDENTITY };
}

impl Default for GeometryConfig {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// Why a [`GeometryConfig`] was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ConfigError {
    /// `window_ms` is 0 or above [`MAX_WINDOW_MS`].
    WindowMs {
        /// The value given.
        got: u32,
        /// The largest accepted.
        max: u32,
    },
    /// The mount rotation is not a rotation quaternion.
    MountRotation(PoseError),
    /// The mount offset is not finite or absurd.
    MountOffset,
}

impl core::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            ConfigError::WindowMs { got, max } => {
                write!(f, "window_ms = {got} is outside 1..={max}")
            }
            ConfigError::MountRotation(e) => write!(f, "mount rotation: {e}"),
            ConfigError::MountOffset => f.write_str("mount offset is not finite or absurd"),
        }
    }
}

impl core::error::Error for ConfigError {}

/// What happened in one tick; cumulative totals are in [`Geometry::totals`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TickReport {
    /// New points offered this tick.
    pub points_in: u32,
    /// New points that landed in a partition.
    pub points_kept: u32,
    /// New points dropped, per reason.
    pub drops: DropCounts,
    /// Batches refused for a bad pose (their points are not counted above).
    pub bad_pose_batches: u32,
    /// Batches older than the window.
    pub stale_batches: u32,
    /// Batches stamped after the tick's time.
    pub future_batches: u32,
    /// The current position was not finite: nothing was updated this tick.
    pub bad_position: bool,
    /// The tick's time was before the previous tick's: the window was cleared.
    pub time_regressed: bool,
    /// More ticks fell inside the window than there are slots: the oldest was dropped early.
    pub window_truncated: bool,
    /// Live slots after the tick, the new one included.
    pub slots_live: u8,
    /// Hits re-measured this tick.
    pub hits_live: u32,
}

/// Cumulative counters since construction.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GeometryTotals {
    /// Ticks run.
    pub ticks: u32,
    /// Point drops per reason.
    pub drops: DropCounts,
    /// Batches refused for a bad pose.
    pub bad_pose_batches: u32,
    /// Stale batches.
    pub stale_batches: u32,
    /// Future batches.
    pub future_batches: u32,
    /// Ticks skipped for a bad position.
    pub bad_position_ticks: u32,
    /// Window clears after time went backwards.
    pub time_regressions: u32,
    /// Slots dropped early.
    pub window_truncations: u32,
}

/// Entries per slot coordinate: every cell, the spare entry dropped points write, rounded
/// up to whole chunks so that a chunk of lanes can always be read (lanes past a slot's
/// length hold stale, finite values, classified and never offered).
const SLOT_CAP: usize = (FINE_LEN + 1).div_ceil(CHUNK) * CHUNK;
// The last chunk of a full slot starts at a multiple of CHUNK and fits: `lanes` never clamps.
const _: () = assert!((FINE_LEN - 1) / CHUNK * CHUNK + CHUNK <= SLOT_CAP);

/// One tick's hits, structure of arrays (the re-measure reads whole chunks of lanes).
#[derive(Clone)]
struct Slot {
    time_us: i64,
    anchor: [f32; 3],
    len: u16,
    /// Millimetre offsets from `anchor`, per axis; entries `0..len` are the hits.
    q: [[i16; SLOT_CAP]; 3],
}

impl Slot {
    const EMPTY: Slot = Slot { time_us: 0, anchor: [0.0; 3], len: 0, q: [[0; SLOT_CAP]; 3] };
}

/// Lanes `o..o + CHUNK` of a slot coordinate (`o` is clamped so they exist, which for the
/// chunk starts of a slot never changes it: asserted above).
#[inline(always)]
fn lanes(a: &[i16; SLOT_CAP], o: usize) -> &[i16; CHUNK] {
    const ZERO: [i16; CHUNK] = [0; CHUNK];
    a[o.min(SLOT_CAP - CHUNK)..].first_chunk::<CHUNK>().unwrap_or(&ZERO)
}

/// Rounds metres to the nearest hit quantum (ties to even), saturating at the `i16` range.
/// By the round-to-nearest magic constant (exact below 2^22): a saturating float-to-int
/// `as` costs several vector instructions more. NaN gives an arbitrary value; only kept
/// points, which are finite and within `d_max`, are ever stored.
#[inline(always)]
fn quantise(v: f32) -> i16 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23
    let s = (v * (1.0 / HIT_QUANTUM_M)).clamp(-32767.0, 32767.0);
    (s + MAGIC).to_bits().wrapping_sub(MAGIC.to_bits()) as i16
}

/// The geometry stage's whole state. Build once with [`Geometry::new`]; every tick after
/// that is infallible and allocation-free.
#[derive(Clone)]
pub struct Geometry {
    window_us: i64,
    mount_r: Matrix3<f32>,
    mount_t: Vector3<f32>,
    slots: [Slot; WINDOW_SLOTS],
    /// Index of the newest slot; the live ones are the `live` slots ending there.
    newest: usize,
    live: usize,
    last_time_us: Option<i64>,
    nearest: Nearest,
    chunk: Chunk,
    hits: ChunkHits,
    fine: FineGrid,
    map: DistanceMap,
    frame: FlowFrame,
    totals: GeometryTotals,
}

impl Geometry {
    /// The default configuration ([`GeometryConfig::DEFAULT`]), valid by construction and
    /// const, so a geometry can live in a `static`.
    pub const BLANK: Geometry = Geometry {
        window_us: DEFAULT_WINDOW_MS as i64 * 1000,
        mount_r: Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
        mount_t: Vector3::new(0.0, 0.0, 0.0),
        slots: [Slot::EMPTY; WINDOW_SLOTS],
        newest: 0,
        live: 0,
        last_time_us: None,
        nearest: Nearest::new(),
        chunk: Chunk::EMPTY,
        hits: ChunkHits::EMPTY,
        fine: FineGrid::EMPTY,
        map: DistanceMap::EMPTY,
        frame: FlowFrame::EMPTY,
        totals: GeometryTotals {
            ticks: 0,
            drops: DropCounts {
                non_finite: 0,
                absurd: 0,
                origin: 0,
                vertical_axis: 0,
                out_of_range: 0,
                out_of_fov: 0,
            },
            bad_pose_batches: 0,
            stale_batches: 0,
            future_batches: 0,
            bad_position_ticks: 0,
            time_regressions: 0,
            window_truncations: 0,
        },
    };

    /// Re-configures in place (the window is cleared).
    ///
    /// # Errors
    /// A [`ConfigError`] naming the bad field; `self` is unchanged then.
    pub fn configure(&mut self, cfg: &GeometryConfig) -> Result<(), ConfigError> {
        let (window_us, mount_r, mount_t) = Self::validate(cfg)?;
        self.window_us = window_us;
        self.mount_r = mount_r;
        self.mount_t = mount_t;
        self.reset();
        Ok(())
    }

    fn validate(cfg: &GeometryConfig) -> Result<(i64, Matrix3<f32>, Vector3<f32>), ConfigError> {
        if cfg.window_ms == 0 || cfg.window_ms > MAX_WINDOW_MS {
            return Err(ConfigError::WindowMs { got: cfg.window_ms, max: MAX_WINDOW_MS });
        }
        let mount_r = cfg.mount.rotation.to_matrix().map_err(ConfigError::MountRotation)?;
        let mount_t = check_position(cfg.mount.offset_m).map_err(|_| ConfigError::MountOffset)?;
        if mount_t.iter().any(|v| v.abs() > ABSURD_COORD_M) {
            return Err(ConfigError::MountOffset);
        }
        Ok((cfg.window_ms as i64 * 1000, mount_r, mount_t))
    }

    /// Validates the configuration and builds the state (about 123 KiB; on small stacks,
    /// build it in a `static` or a `Box` on the caller's side).
    ///
    /// # Errors
    /// A [`ConfigError`] naming the bad field.
    pub fn new(cfg: &GeometryConfig) -> Result<Self, ConfigError> {
        let mut g = Self::BLANK;
        g.configure(cfg)?;
        Ok(g)
    }

    /// Forgets every stored hit (a new flight, a teleport). Outputs keep their last values
    /// until the next tick.
    pub fn reset(&mut self) {
        self.live = 0;
        self.last_time_us = None;
    }

    /// The fine-grid distances of the last tick.
    pub fn fine(&self) -> &FineGrid {
        &self.fine
    }

    /// The distance map of the last tick.
    pub fn distance_map(&self) -> &DistanceMap {
        &self.map
    }

    /// The flow frame (grey, before quantisation) of the last tick.
    pub fn flow_frame(&self) -> &FlowFrame {
        &self.frame
    }

    /// Cumulative counters.
    pub fn totals(&self) -> &GeometryTotals {
        &self.totals
    }

    /// The configured window, microseconds.
    pub fn window_us(&self) -> i64 {
        self.window_us
    }

    fn slot_index(&self, age: usize) -> usize {
        (self.newest + WINDOW_SLOTS - age % WINDOW_SLOTS) % WINDOW_SLOTS
    }

    /// Runs one tick at time `now_us` with the drone at `position_m` (world, metres) and the
    /// batches that arrived since the last tick.
    pub fn tick(
        &mut self,
        now_us: i64,
        position_m: [f32; 3],
        batches: &[PointBatch<'_>],
    ) -> TickReport {
        crate::isa::vectorised(
            #[inline(always)]
            || self.tick_on(now_us, position_m, batches),
        )
    }

    /// [`Geometry::tick`]'s body, inlined into each instruction set's copy.
    #[inline(always)]
    fn tick_on(
        &mut self,
        now_us: i64,
        position_m: [f32; 3],
        batches: &[PointBatch<'_>],
    ) -> TickReport {
        let mut rep = TickReport::default();
        self.totals.ticks = self.totals.ticks.saturating_add(1);
        let now = match check_position(position_m) {
            Ok(p) => p,
            Err(_) => {
                rep.bad_position = true;
                self.totals.bad_position_ticks = self.totals.bad_position_ticks.saturating_add(1);
                return rep;
            }
        };
        if self.last_time_us.is_some_and(|t| now_us < t) {
            rep.time_regressed = true;
            self.totals.time_regressions = self.totals.time_regressions.saturating_add(1);
            self.live = 0;
        }
        self.last_time_us = Some(now_us);
        let oldest_ok = now_us.saturating_sub(self.window_us);
        self.evict(oldest_ok, &mut rep);
        let fresh = self.take_new_points(now_us, position_m, &now, batches, oldest_ok, &mut rep);
        rep.hits_live = self.remeasure(position_m, fresh);
        self.nearest.write_grid(&mut self.fine);
        self.map = DistanceMap::from_fine(&self.fine);
        self.frame = FlowFrame::from_fine(&self.fine);
        rep.slots_live = self.live as u8;
        let t = &mut self.totals;
        t.drops.merge(&rep.drops);
        t.bad_pose_batches = t.bad_pose_batches.saturating_add(rep.bad_pose_batches);
        t.stale_batches = t.stale_batches.saturating_add(rep.stale_batches);
        t.future_batches = t.future_batches.saturating_add(rep.future_batches);
        rep
    }

    /// Step 1 of a tick: evicts the slots that left the window and makes room for the new
    /// one.
    #[inline(always)]
    fn evict(&mut self, oldest_ok: i64, rep: &mut TickReport) {
        while self.live > 0 && self.slots[self.slot_index(self.live - 1)].time_us <= oldest_ok {
            self.live -= 1;
        }
        if self.live == WINDOW_SLOTS {
            self.live -= 1;
            rep.window_truncated = true;
            self.totals.window_truncations = self.totals.window_truncations.saturating_add(1);
        }
        self.newest = (self.newest + 1) % WINDOW_SLOTS;
        self.live += 1;
    }

    /// Step 2: the new points, deskewed per batch; each partition's nearest is kept in the
    /// new slot. Returns the slot's hits.
    #[inline(always)]
    fn take_new_points(
        &mut self,
        now_us: i64,
        position_m: [f32; 3],
        now: &Vector3<f32>,
        batches: &[PointBatch<'_>],
        oldest_ok: i64,
        rep: &mut TickReport,
    ) -> usize {
        self.nearest.clear();
        let slot = &mut self.slots[self.newest];
        let mut tally = CodeTally::default();
        slot.time_us = now_us;
        slot.anchor = position_m;
        for b in batches {
            if b.time_us > now_us {
                rep.future_batches += 1;
                continue;
            }
            if b.time_us <= oldest_ok {
                rep.stale_batches += 1;
                continue;
            }
            let tf = match BatchTransform::new(&self.mount_r, &self.mount_t, &b.pose, now) {
                Ok(t) => t,
                Err(_) => {
                    rep.bad_pose_batches += 1;
                    continue;
                }
            };
            for part in b.points.chunks(CHUNK) {
                let c = &mut self.chunk;
                c.fill(part);
                // Lane-parallel: the sensor-frame verdict, then the transform in place.
                let mut pre = [0u8; CHUNK];
                for i in 0..CHUNK {
                    pre[i] = sensor_code(c.x[i], c.y[i], c.z[i]);
                }
                tf.apply_lanes(&mut c.x, &mut c.y, &mut c.z);
                classify_chunk(c, &mut self.hits);
                let h = &mut self.hits;
                let mut q = [[0i16; CHUNK]; 3];
                let mut keys = [0.0f64; CHUNK];
                for i in 0..CHUNK {
                    q[0][i] = quantise(c.x[i]);
                    q[1][i] = quantise(c.y[i]);
                    q[2][i] = quantise(c.z[i]);
                    // The sensor-frame verdict comes first; a point it drops lands nowhere.
                    let dropped = pre[i] != 0;
                    h.code[i] = if dropped { pre[i] } else { h.code[i] };
                    h.cell[i] = if dropped { NO_CELL } else { h.cell[i] };
                    keys[i] = Nearest::key(h.d2[i], c.z[i]);
                }
                for k in 0..c.n.min(CHUNK) {
                    // No branch and no load: a point that is not (or no longer) its cell's
                    // nearest, and a dropped one, writes the spare entry, never read.
                    let better = self.nearest.offer_key(h.cell[k], keys[k]);
                    let cell = select_unpredictable(better, h.cell[k] as usize, FINE_LEN);
                    let cell = cell.min(FINE_LEN);
                    for (axis, qa) in slot.q.iter_mut().zip(&q) {
                        axis[cell] = qa[k];
                    }
                }
                tally_codes(&h.code, c.n, &mut tally);
            }
            rep.points_in = rep.points_in.saturating_add(b.points.len() as u32);
        }
        rep.points_kept = tally.kept();
        rep.drops = DropCounts::from_tally(&tally);
        // Compact the occupied cells to the front, branch-free (`n <= c`: in place).
        let mut n = 0usize;
        for c in 0..FINE_LEN {
            for axis in slot.q.iter_mut() {
                axis[n] = axis[c];
            }
            n += self.nearest.occupied(c) as usize;
        }
        slot.len = n as u16;
        n
    }

    /// Step 3: re-measures the older slots' hits from the current position. The new slot's
    /// `fresh` hits were just measured from here: they are already in `nearest`
    /// (unquantised), so on an exact tie the newer hit wins. Returns the live hits.
    #[inline(always)]
    fn remeasure(&mut self, position_m: [f32; 3], fresh: usize) -> u32 {
        let mut hits_live = fresh as u32;
        for age in (1..self.live).rev() {
            let s = &self.slots[self.slot_index(age)];
            let shift = [
                s.anchor[0] - position_m[0],
                s.anchor[1] - position_m[1],
                s.anchor[2] - position_m[2],
            ];
            let mut keys = [0.0f64; CHUNK];
            let len = (s.len as usize).min(FINE_LEN);
            for o in (0..len).step_by(CHUNK) {
                let c = &mut self.chunk;
                let (qx, qy, qz) = (lanes(&s.q[0], o), lanes(&s.q[1], o), lanes(&s.q[2], o));
                for i in 0..CHUNK {
                    c.x[i] = qx[i] as f32 * HIT_QUANTUM_M + shift[0];
                    c.y[i] = qy[i] as f32 * HIT_QUANTUM_M + shift[1];
                    c.z[i] = qz[i] as f32 * HIT_QUANTUM_M + shift[2];
                }
                c.n = (len - o).min(CHUNK);
                classify_chunk(c, &mut self.hits);
                Nearest::keys(&self.hits.d2, &c.z, &mut keys);
                for k in 0..c.n {
                    self.nearest.offer_key(self.hits.cell[k], keys[k]);
                }
            }
            hits_live += s.len as u32;
        }
        hits_live
    }
}

/// Sensor-frame checks that must happen before the transform (a Livox "no return" is the
/// sensor origin, which the transform would move off the origin): 0 = fine, else the
/// [`DropReason::code`](crate::raycast::DropReason::code) (non-finite, absurd, origin).
/// Branch-free.
#[inline(always)]
fn sensor_code(x: f32, y: f32, z: f32) -> u8 {
    let finite = x.is_finite() & y.is_finite() & z.is_finite();
    let sane =
        (x.abs() <= ABSURD_COORD_M) & (y.abs() <= ABSURD_COORD_M) & (z.abs() <= ABSURD_COORD_M);
    let (a, b, c) = (x as f64, y as f64, z as f64);
    let away = a * a + b * b + c * c >= ORIGIN_D2_M2;
    // Codes 1, 2, 3: the first three of `DropReason::ALL`.
    verdict([finite, sane, away])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{Pose, Quat};
    use crate::raycast::classify;

    fn batch(t: i64, pos: [f32; 3], pts: &[[f32; 3]]) -> PointBatch<'_> {
        PointBatch {
            time_us: t,
            pose: Pose { position_m: pos, attitude: Quat::IDENTITY },
            points: pts,
        }
    }

    #[test]
    fn state_fits_budget() {
        assert!(
            core::mem::size_of::<Geometry>() <= 128 * 1024,
            "{}",
            core::mem::size_of::<Geometry>()
        );
    }

    #[test]
    fn config_is_validated() {
        let mut c = GeometryConfig::DEFAULT;
        c.window_ms = 0;
        assert!(matches!(Geometry::new(&c), Err(ConfigError::WindowMs { .. })));
        c.window_ms = MAX_WINDOW_MS + 1;
        assert!(matches!(Geometry::new(&c), Err(ConfigError::WindowMs { .. })));
        c.window_ms = 100;
        c.mount.rotation = Quat::from_wxyz([0.0, 0.0, 0.0, 0.0]);
        assert!(matches!(Geometry::new(&c), Err(ConfigError::MountRotation(_))));
        c.mount = Mount::IDENTITY;
        c.mount.offset_m[1] = f32::NAN;
        assert_eq!(Geometry::new(&c).err(), Some(ConfigError::MountOffset));
    }

    #[test]
    fn window_remeasures_from_current_position_and_expires() {
        let mut g = Geometry::new(&GeometryConfig::DEFAULT).unwrap();
        let pt = [[5.0f32, 0.1, 0.0]];
        let r = g.tick(0, [0.0; 3], &[batch(0, [0.0; 3], &pt)]);
        assert_eq!(r.points_kept, 1);
        let cell = classify(pt[0]).unwrap();
        assert!((g.fine().0[cell.h()][cell.v()] - 5.001).abs() < 2e-3);
        // Drone moved 1 m towards it; no new points: the stored hit is re-measured.
        for k in 1..5 {
            g.tick(k * 20_000, [0.25 * k as f32, 0.0, 0.0], &[]);
        }
        let near = classify([4.0, 0.1, 0.0]).unwrap();
        assert!((g.fine().0[near.h()][near.v()] - 4.001).abs() < 2e-3);
        // 100 ms after its tick, the slot leaves the window.
        let r = g.tick(100_000, [1.0, 0.0, 0.0], &[]);
        assert_eq!(r.hits_live, 0);
        assert!(g.fine().0.iter().flatten().all(|d| *d == D_MAX_M));
    }

    #[test]
    fn bad_batches_and_positions_are_counted_not_used() {
        let mut g = Geometry::new(&GeometryConfig::DEFAULT).unwrap();
        let pt = [[5.0f32, 0.1, 0.0], [0.0, 0.0, 0.0], [f32::NAN, 1.0, 1.0]];
        let mut bad = batch(999_500, [0.0; 3], &pt);
        bad.pose.attitude = Quat::from_wxyz([f32::NAN, 0.0, 0.0, 0.0]);
        let r = g.tick(
            1_000_000,
            [0.0; 3],
            &[
                bad,
                batch(2_000_000, [0.0; 3], &pt),
                batch(0, [0.0; 3], &pt),
                batch(999_000, [0.0; 3], &pt),
            ],
        );
        assert_eq!((r.bad_pose_batches, r.future_batches, r.stale_batches), (1, 1, 1));
        assert_eq!((r.points_kept, r.drops.origin, r.drops.non_finite), (1, 1, 1));
        let r = g.tick(1_020_000, [f32::NAN, 0.0, 0.0], &[]);
        assert!(r.bad_position);
        let r = g.tick(990_000, [0.0; 3], &[]);
        assert!(r.time_regressed);
        assert_eq!(g.totals().time_regressions, 1);
    }
}
