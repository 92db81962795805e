//! Motion by association in space: a [`FlowEstimator`] that reads no frames.
//!
//! The fine grids are world-aligned (the geometry stage deskews every point by its pose and
//! partitions the offsets from the drone in world axes), and the tick knows where the drone
//! was. So each cell's point can be placed in the world now and [`AssocConfig::gap_ticks`]
//! ago, and followed: per 36 x 6 cell of the newest grid, the point the distance map shows
//! there (the nearest hit of its 3 x 3 fine block) is matched with the hit of the older
//! grid nearest to it in space, searched in a window around the direction the point would
//! have been seen in from where the drone was ([`motion`]). A static point matches
//! itself whatever the drone did, so the drone's own motion needs no estimate and no
//! network; a mover's point matches the mover's older surface where nothing else lies
//! nearer. Each cell's motion is then the median over the cells of the same surface around
//! it (range within [`AssocConfig::median_tol_m`], in its own and the two neighbouring
//! azimuth sectors), which removes the matches that landed on another surface.
//!
//! The output has the flow stage's three channels and units ([`RawFlow`]): the displacement
//! in 96 x 16-frame pixels (elevation, azimuth) and the change of range (m), scaled to the
//! stage's pair spacing ([`FLOW_GAP`] ticks, 0.5 s). Three things differ from the paper's
//! image flow, on purpose: the cells are the *newest* grid's (the map the policy sees now,
//! not the one of 0.5 s ago); the interval is `gap_ticks` (10 by default, 0.2 s); and the
//! stage reports the last estimate, not the 5-tick mean ([`FlowEstimator::averaged`]; the
//! median smooths it, and the mean of cells a mover crosses dilutes it). Each was measured
//! with the map planner reading these channels (`p2m bench --controller map-expert-range
//! --flow association`; `p2m_sim::mapplan` has the rows).
//!
//! The paper's flow stage reads grey frames, which are resized bilinearly from the fine
//! grid and so blend a silhouette with its background; this reads the fine grid itself.
//! Its limit is the aperture: a surface sliding across the line of sight matches its own
//! nearest point, not the same material point, so the motion across the line of sight of a
//! smooth mover is underestimated, and a mover faster than the gate allows (held-thrown's
//! objects) is not followed. Like every estimator it returns zero where it knows nothing:
//! an empty cell, a cell whose point has no match within [`AssocConfig::gate_m`], and every
//! cell until `gap_ticks + 1` grids have been observed. A non-finite position empties the
//! history ([`Associator::resets`] counts it).
//!
//! The history is `gap_ticks + 1` fine grids as millimetres in `u16` (about 4 KiB each,
//! 101 KiB for [`MAX_GAP`]); a tick costs 216 matches over at most
//! `(2 az_cells + 1)(2 el_cells + 1)` hits each, and the medians (`cargo bench --bench
//! flow`, `association`). The fine cells' directions are computed once, the search grid is
//! read into metres once per tick, and a match's displacement is its cell offset (point
//! and match both lie on their cells' centres), so a match costs one `atan2` pair, not
//! three: 25 % fewer instructions a tick than the first version (callgrind, 400 ticks of
//! the bench's scene), the same outputs within 6e-5.

use crate::dims::{
    D_MAX_M, FINE_H, FINE_W, FLOW_CHANNELS, FLOW_GAP, FOV_EL_MAX_DEG, FOV_EL_MIN_DEG, FRAME_H,
    FRAME_W, MAP_H, MAP_W, POOL,
};
use crate::flow::{FlowEstimator, FlowKind, FrameStack, RawFlow};
use crate::image::FineGrid;
use core::f32::consts::TAU;

/// The longest interval the history holds, ticks (the paper's pair spacing).
pub const MAX_GAP: usize = FLOW_GAP;

/// How [`Associator`] follows the points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AssocConfig {
    /// Ticks between the two grids, `1..=MAX_GAP`.
    pub gap_ticks: u8,
    /// Fine cells searched each way along azimuth (3.3 degrees each), `0..=16`.
    pub az_cells: u8,
    /// Fine cells searched each way along elevation (3.3 degrees each), `0..=8`.
    pub el_cells: u8,
    /// Farthest a match may lie from the point, m, in `(0, D_MAX_M]`.
    pub gate_m: f32,
    /// Range difference within which neighbouring cells count as the same surface for the
    /// median, m, in `[0, D_MAX_M]` (0: no median).
    pub median_tol_m: f32,
}

impl AssocConfig {
    /// 10 ticks (0.2 s), +-4 fine cells along azimuth and +-2 along elevation, a 1.5 m gate
    /// and the median within 0.5 m. Chosen with the map planner on t1-7d7s, t1-13d13s,
    /// t1-25d19s and t1-25d (50 trials, seed 0, a probe not kept in the tree): with the
    /// median taken per disc in the planner, 10 ticks flew 94 / 68 / 18 / 30 %, 15 ticks
    /// 88 / 66 / 24 / 42 %, 25 ticks 82 / 44 / 12 / 24 %; as channels with this median
    /// 92 / 62 / 10 / 22 % and without it 80 / 52 / 16 / 22 %. The window and gate
    /// mattered little in `p2m flow-eval` (+-6 cells or a 2.5-3 m gate within 0.1 m/s).
    pub const DEFAULT: AssocConfig =
        AssocConfig { gap_ticks: 10, az_cells: 4, el_cells: 2, gate_m: 1.5, median_tol_m: 0.5 };

    /// Whether every field is in its range.
    pub fn is_valid(&self) -> bool {
        (1..=MAX_GAP).contains(&usize::from(self.gap_ticks))
            && self.az_cells <= 16
            && self.el_cells <= 8
            && self.gate_m > 0.0
            && self.gate_m <= D_MAX_M
            && (0.0..=D_MAX_M).contains(&self.median_tol_m)
    }
}

impl Default for AssocConfig {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// Unit vectors of the fine cells' centres: `(cos, sin)` of each azimuth cell's and each
/// elevation cell's centre angle.
#[derive(Clone)]
struct Directions {
    az: [[f32; 2]; FINE_W],
    el: [[f32; 2]; FINE_H],
}

impl Directions {
    const ZERO: Directions = Directions { az: [[0.0; 2]; FINE_W], el: [[0.0; 2]; FINE_H] };

    fn new() -> Self {
        let az = core::array::from_fn(|h| {
            let a = (h as f32 + 0.5) * TAU / FINE_W as f32;
            [libm::cosf(a), libm::sinf(a)]
        });
        let el = core::array::from_fn(|v| {
            let e = (FOV_EL_MIN_DEG
                + (v as f64 + 0.5) * (FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) / FINE_H as f64)
                .to_radians() as f32;
            [libm::cosf(e), libm::sinf(e)]
        });
        Directions { az, el }
    }

    /// The unit vector of fine cell `(h, v)` (indices taken modulo the grid).
    fn of(&self, h: usize, v: usize) -> [f32; 3] {
        let ([ca, sa], [ce, se]) = (self.az[h % FINE_W], self.el[v % FINE_H]);
        [ce * ca, ce * sa, se]
    }
}

/// Azimuth (radians, `[0, 2 pi)`) and elevation (radians) of `p`.
fn angles(p: [f32; 3]) -> (f32, f32) {
    let mut az = libm::atan2f(p[1], p[0]);
    if az < 0.0 {
        az += TAU;
    }
    (az, libm::atan2f(p[2], libm::hypotf(p[0], p[1])))
}

/// A fine grid's ranges, however held.
pub trait Ranges {
    /// The range of fine cell `(h, v)` (indices modulo the grid), m; `D_MAX_M` or more
    /// where nothing is in range.
    fn at(&self, h: usize, v: usize) -> f32;
}

impl Ranges for FineGrid {
    fn at(&self, h: usize, v: usize) -> f32 {
        let d = self.0[h % FINE_W][v % FINE_H];
        // NaN and negative ranges read as nothing in range.
        if d >= 0.0 {
            d
        } else {
            D_MAX_M
        }
    }
}

impl Ranges for GridMm {
    fn at(&self, h: usize, v: usize) -> f32 {
        match self[h % FINE_W][v % FINE_H] {
            EMPTY_MM => D_MAX_M,
            mm => f32::from(mm) / 1000.0,
        }
    }
}

/// The nearest hit of cell `(i, j)`'s 3 x 3 fine block: `(range, h, v)`.
fn nearest_hit(g: &impl Ranges, i: usize, j: usize) -> Option<(f32, usize, usize)> {
    let mut best: Option<(f32, usize, usize)> = None;
    for h in POOL * i..POOL * i + POOL {
        for v in POOL * j..POOL * j + POOL {
            let d = g.at(h, v);
            if d < D_MAX_M && best.is_none_or(|b| d < b.0) {
                best = Some((d, h, v));
            }
        }
    }
    best
}

/// Frame pixels per fine cell, (elevation, azimuth): a point and its match are both at
/// fine cells' centres, so their displacement is a whole number of cells.
const PX_PER_CELL: (f32, f32) = (FRAME_H as f32 / FINE_H as f32, FRAME_W as f32 / FINE_W as f32);

/// Cells a median reads: the cell's own sector and its two neighbours, every row.
const MEDIAN_MAX: usize = 3 * MAP_H;

/// The median of `v`: the value at index `len / 2` of `v` sorted (0 for none), found by
/// rank rather than by sorting. At most [`MEDIAN_MAX`] values: counting, branch-free, the
/// values below and up to each candidate took the association tick from 136 to 104 us in
/// back-to-back runs (`cargo bench -p p2m-benches --bench flow -- association`, a 2-vCPU
/// AMD EPYC, Zen 3), where an insertion sort's dependent swaps had been 40 % of it (perf).
/// The values `motion` takes medians of are finite and never -0 (differences of equal
/// values are +0), so the value found is the sorted one bit for bit; a test compares the
/// two, and the recorded pipeline ticks (`fixtures/capi/expected_assoc*.bin`) and 1 200
/// benchmark trials flew the same before and after.
fn median(v: &[f32]) -> f32 {
    let m = v.len() / 2;
    for &x in v {
        let (mut below, mut up_to) = (0usize, 0usize);
        for &y in v {
            below += usize::from(y < x);
            up_to += usize::from(y <= x);
        }
        if below <= m && m < up_to {
            return x;
        }
    }
    0.0
}

/// One channel of `raw`'s median over each found cell's same-surface neighbours (found
/// cells of its own and the neighbouring azimuth sectors, range within `tol` of its own).
fn median_filter(
    raw: &RawFlow,
    found: &[[bool; MAP_H]; MAP_W],
    range: &[[f32; MAP_H]; MAP_W],
    tol: f32,
    out: &mut RawFlow,
) {
    *out = RawFlow::ZERO;
    for i in 0..MAP_W {
        for j in 0..MAP_H {
            if !found[i][j] {
                continue;
            }
            // The same-surface neighbours, once for the three channels.
            let mut at = [(0usize, 0usize); MEDIAN_MAX];
            let mut n = 0;
            for i2 in [i + MAP_W - 1, i, i + 1] {
                let i2 = i2 % MAP_W;
                for j2 in 0..MAP_H {
                    if found[i2][j2] && (range[i2][j2] - range[i][j]).abs() <= tol {
                        if let Some(s) = at.get_mut(n) {
                            *s = (i2, j2);
                            n += 1;
                        }
                    }
                }
            }
            let at = &at[..n];
            for c in 0..FLOW_CHANNELS {
                let mut v = [0.0f32; MEDIAN_MAX];
                for (v, &(i2, j2)) in v.iter_mut().zip(at) {
                    *v = raw.0[c][i2][j2];
                }
                out.0[c][i][j] = median(&v[..at.len()]);
            }
        }
    }
}

/// [`motion`]'s intermediate maps (kept off the stack of a tick) and the fine cells'
/// directions (computed by the first call).
#[derive(Clone)]
pub struct Scratch {
    raw: RawFlow,
    found: [[bool; MAP_H]; MAP_W],
    range: [[f32; MAP_H]; MAP_W],
    /// The search grid's ranges, read once per call (the window reads each up to 45 times).
    search: [[f32; FINE_H]; FINE_W],
    dirs: Directions,
    have_dirs: bool,
}

impl Scratch {
    /// Empty.
    pub const ZERO: Scratch = Scratch {
        raw: RawFlow::ZERO,
        found: [[false; MAP_H]; MAP_W],
        range: [[0.0; MAP_H]; MAP_W],
        search: [[D_MAX_M; FINE_H]; FINE_W],
        dirs: Directions::ZERO,
        have_dirs: false,
    };
}

/// Per cell of `cells` (a fine grid seen from `cells_pos`), the motion from its match in
/// `search` (seen from `search_pos`) to the cell's point: elevation and azimuth
/// displacement in frame pixels (azimuth wrapped to (-48, 48]) and the change of range, m,
/// over the interval between the two grids, unscaled; each cell's the median of its
/// same-surface neighbours' (with a positive [`AssocConfig::median_tol_m`]). Cells with no
/// match read 0. With `cells` the newer grid this is the motion up to now, what
/// [`Associator`] reports before scaling to the pair's spacing; with it the older, the
/// negated motion from then.
pub fn motion(
    cells: &impl Ranges,
    cells_pos: [f32; 3],
    search: &impl Ranges,
    search_pos: [f32; 3],
    cfg: &AssocConfig,
    s: &mut Scratch,
    out: &mut RawFlow,
) {
    *out = RawFlow::ZERO;
    if !s.have_dirs {
        s.dirs = Directions::new();
        s.have_dirs = true;
    }
    let Scratch { raw, found, range, search: sg, dirs, .. } = s;
    *raw = RawFlow::ZERO;
    *found = [[false; MAP_H]; MAP_W];
    for (h, col) in sg.iter_mut().enumerate() {
        for (v, d) in col.iter_mut().enumerate() {
            *d = search.at(h, v);
        }
    }
    let off =
        [cells_pos[0] - search_pos[0], cells_pos[1] - search_pos[1], cells_pos[2] - search_pos[2]];
    if !off.iter().all(|x| x.is_finite()) {
        return;
    }
    let k_az = FINE_W as f32 / TAU;
    let el_min = (FOV_EL_MIN_DEG as f32).to_radians();
    let k_el = FINE_H as f32 / ((FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) as f32).to_radians();
    let (px_el, px_az) = PX_PER_CELL;
    let gate2 = cfg.gate_m * cfg.gate_m;
    let (ra, re) = (i32::from(cfg.az_cells), i32::from(cfg.el_cells));
    for i in 0..MAP_W {
        for j in 0..MAP_H {
            let Some((d, h0, v0)) = nearest_hit(cells, i, j) else { continue };
            let u = dirs.of(h0, v0);
            let pc = [d * u[0], d * u[1], d * u[2]];
            // The cell's point seen from the search grid's position.
            let p = [off[0] + pc[0], off[1] + pc[1], off[2] + pc[2]];
            let (az, el) = angles(p);
            // Float-to-int casts saturate: any value is a valid (if far) window centre.
            let hc = (az * k_az) as i32;
            let vc = libm::floorf((el - el_min) * k_el) as i32;
            let mut best: Option<(f32, f32, usize, usize)> = None;
            // The window's rows within the grid (none where the centre is far off it).
            let lo = vc.saturating_sub(re).clamp(0, FINE_H as i32);
            let rows = lo as usize..vc.saturating_add(re + 1).clamp(lo, FINE_H as i32) as usize;
            for dh in -ra..=ra {
                let h = hc.saturating_add(dh).rem_euclid(FINE_W as i32) as usize;
                let (Some(col), Some(&[ca, sa])) = (sg.get(h), dirs.az.get(h)) else { continue };
                for v in rows.clone() {
                    let (Some(&ds), Some(&[ce, se])) = (col.get(v), dirs.el.get(v)) else {
                        continue;
                    };
                    if ds >= D_MAX_M {
                        continue;
                    }
                    // `Directions::of(h, v)`.
                    let q = [ce * ca, ce * sa, se];
                    let m = [ds * q[0], ds * q[1], ds * q[2]];
                    let e2 = (m[0] - p[0]) * (m[0] - p[0])
                        + (m[1] - p[1]) * (m[1] - p[1])
                        + (m[2] - p[2]) * (m[2] - p[2]);
                    if e2 <= gate2 && best.is_none_or(|b| e2 < b.0) {
                        best = Some((e2, ds, h, v));
                    }
                }
            }
            let Some((_, ds, h, v)) = best else { continue };
            // From the match (fine cell (h, v) seen from search_pos) to the point (cell
            // (h0, v0) seen from cells_pos): both at their cells' centres.
            let mut dh = h0 as i32 - h as i32;
            let half = FINE_W as i32 / 2;
            if dh > half {
                dh -= FINE_W as i32;
            } else if dh <= -half {
                dh += FINE_W as i32;
            }
            let d_az = dh as f32 * px_az;
            raw.0[0][i][j] = (v0 as f32 - v as f32) * px_el;
            raw.0[1][i][j] = d_az;
            raw.0[2][i][j] = d - ds;
            found[i][j] = true;
            range[i][j] = d;
        }
    }
    if cfg.median_tol_m > 0.0 {
        median_filter(raw, found, range, cfg.median_tol_m, out);
    } else {
        *out = *raw;
    }
}

/// A fine grid as the history keeps it: millimetres, [`EMPTY_MM`] where nothing is in range.
pub type GridMm = [[u16; FINE_H]; FINE_W];

/// No hit in a [`GridMm`] cell.
pub const EMPTY_MM: u16 = u16::MAX;

fn to_mm(g: &FineGrid) -> GridMm {
    let mut out = [[EMPTY_MM; FINE_H]; FINE_W];
    for (o, c) in out.iter_mut().zip(g.0.iter()) {
        for (o, &d) in o.iter_mut().zip(c.iter()) {
            // d_max is 10 m: every range in the grid fits; NaN and the rest read empty.
            if d >= 0.0 && d < D_MAX_M {
                // `roundf` for a non-negative value below 2^22 (adding 0.5 is exact there).
                *o = (d * 1000.0 + 0.5) as u16;
            }
        }
    }
    out
}

/// Motion by association, as a flow estimator: fed each tick's fine grid and position by
/// [`FlowEstimator::observe`] (the pipeline and [`crate::FlowStage::tick_observed`] do),
/// it ignores the frames. About 110 KiB: keep it where the pipeline lives.
#[derive(Clone)]
pub struct Associator {
    cfg: AssocConfig,
    grids: [GridMm; MAX_GAP + 1],
    pos: [[f32; 3]; MAX_GAP + 1],
    /// Grids held (at most `gap_ticks + 1`).
    len: usize,
    /// Where the next grid goes.
    head: usize,
    scratch: Scratch,
    /// Histories emptied by a non-finite position.
    pub resets: u32,
}

impl Associator {
    /// An associator with [`AssocConfig::DEFAULT`] and no history.
    pub const DEFAULT: Associator = Associator {
        cfg: AssocConfig::DEFAULT,
        grids: [[[EMPTY_MM; FINE_H]; FINE_W]; MAX_GAP + 1],
        pos: [[0.0; 3]; MAX_GAP + 1],
        len: 0,
        head: 0,
        scratch: Scratch::ZERO,
        resets: 0,
    };

    /// An associator with `cfg`, or `None` where a field is out of range.
    pub fn new(cfg: AssocConfig) -> Option<Associator> {
        cfg.is_valid().then_some(Associator { cfg, ..Self::DEFAULT })
    }

    /// How it follows the points.
    pub fn config(&self) -> &AssocConfig {
        &self.cfg
    }

    /// Forgets the history.
    pub fn clear(&mut self) {
        self.len = 0;
        self.head = 0;
    }

    /// The slot of the grid `k` ticks ago (0: the newest), if held.
    fn back(&self, k: usize) -> Option<usize> {
        let n = MAX_GAP + 1;
        (k < self.len).then(|| (self.head + n - 1 - k) % n)
    }
}

impl FlowEstimator for Associator {
    fn estimate(&mut self, _image0: &FrameStack<'_>, _image1: &FrameStack<'_>, out: &mut RawFlow) {
        *out = RawFlow::ZERO;
        let gap = usize::from(self.cfg.gap_ticks).clamp(1, MAX_GAP);
        let (Some(now), Some(past)) = (self.back(0), self.back(gap)) else { return };
        let (Some(g_now), Some(g_past)) = (self.grids.get(now), self.grids.get(past)) else {
            return;
        };
        let s = &mut self.scratch;
        motion(g_now, self.pos[now], g_past, self.pos[past], &self.cfg, s, out);
        // To the stage's pair spacing, the units of every estimator's flow.
        let k = FLOW_GAP as f32 / gap as f32;
        out.0.iter_mut().flatten().flatten().for_each(|x| *x *= k);
    }

    fn kind(&self) -> FlowKind {
        FlowKind::ImageAndRange
    }

    fn observe(&mut self, fine: &FineGrid, position_m: [f32; 3]) {
        if !position_m.iter().all(|x| x.is_finite()) {
            self.clear();
            self.resets = self.resets.saturating_add(1);
            return;
        }
        let n = MAX_GAP + 1;
        self.grids[self.head % n] = to_mm(fine);
        self.pos[self.head % n] = position_m;
        self.head = (self.head + 1) % n;
        let keep = usize::from(self.cfg.gap_ticks).clamp(1, MAX_GAP) + 1;
        self.len = (self.len + 1).min(keep);
    }

    fn reset(&mut self) {
        self.clear();
    }

    /// Its own median smooths it: the stage's 5-tick mean would blend the cells a mover
    /// crosses (measured with the map planner, 50 trials: 92 / 46 / 30 / 70 / 62 % on
    /// t1-7d7s / t1-13d13s / t1-25d / t1-44s / t2-fast without the mean, against 83 / 40 /
    /// 21 / 55 / 60 % over 100 trials with it).
    fn averaged(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flow::FrameStack;
    use crate::image::GreyFrame;

    /// A world-aligned fine grid of one vertical plane `x = x0` (every cell whose ray
    /// meets it within d_max), seen from `pos`, plus an optional disc of radius `r` at
    /// `c` (a column, every elevation).
    fn grid(pos: [f32; 3], x0: f32, column: Option<([f32; 2], f32)>) -> FineGrid {
        let dirs = Directions::new();
        let mut g = FineGrid::EMPTY;
        for h in 0..FINE_W {
            for v in 0..FINE_H {
                let u = dirs.of(h, v);
                let mut d = D_MAX_M;
                if u[0] > 1e-3 {
                    let t = (x0 - pos[0]) / u[0];
                    if t > 0.0 && t < d {
                        d = t;
                    }
                }
                if let Some((c, r)) = column {
                    // Ray-circle intersection in the horizontal plane.
                    let (ox, oy) = (pos[0] - c[0], pos[1] - c[1]);
                    let hn = libm::hypotf(u[0], u[1]);
                    let (ux, uy) = (u[0] / hn, u[1] / hn);
                    let b = ox * ux + oy * uy;
                    let disc = b * b - (ox * ox + oy * oy - r * r);
                    if disc >= 0.0 {
                        let t = (-b - libm::sqrtf(disc)) / hn;
                        if t > 0.0 && t < d {
                            d = t;
                        }
                    }
                }
                g.0[h][v] = d;
            }
        }
        g
    }

    fn run(a: &mut Associator, g: &FineGrid, pos: [f32; 3]) -> RawFlow {
        a.observe(g, pos);
        let f = GreyFrame::EMPTY;
        let s: FrameStack<'_> = [&f, &f, &f];
        let mut out = RawFlow::ZERO;
        a.estimate(&s, &s, &mut out);
        out
    }

    #[test]
    fn a_static_scene_reads_still_whatever_the_drone_does() {
        // A wall 6 m ahead; the drone flies at it at 3 m/s for 10 ticks (0.6 m).
        let mut a = Associator::DEFAULT;
        let mut out = RawFlow::ZERO;
        for t in 0..=10 {
            let pos = [0.06 * t as f32, 0.0, 0.0];
            out = run(&mut a, &grid(pos, 6.0, None), pos);
        }
        // Straight ahead (sector 0 and 35, the wall's nearest): the range shrank by the
        // drone's own motion, 0.6 m over 0.2 s, 1.5 m over the pair's 0.5 s.
        let w = out.0[2][0][0];
        assert!((w + 1.5).abs() < 0.1, "{w}");
    }

    #[test]
    fn a_column_nearing_along_the_line_of_sight_gives_its_range_rate() {
        // A column 5 m ahead nearing at 2 m/s while the drone hovers.
        let mut a = Associator::DEFAULT;
        let mut out = RawFlow::ZERO;
        for t in 0..=10 {
            let c = [5.0 - 0.04 * t as f32, 0.1];
            out = run(&mut a, &grid([0.0; 3], 9.5, Some((c, 0.4))), [0.0; 3]);
        }
        // Sector 0 (0-10 degrees) sees it: -2 m/s is -1 m over the pair's 0.5 s.
        let (w, az) = (out.0[2][0][0], out.0[1][0][0]);
        assert!((w + 1.0).abs() < 0.1, "{w}");
        assert!(az.abs() < 1.0, "{az}");
    }

    #[test]
    fn nothing_is_known_until_the_history_spans_the_gap_nor_after_a_bad_position() {
        let mut a = Associator::DEFAULT;
        let g = grid([0.0; 3], 4.0, None);
        for _ in 0..10 {
            let out = run(&mut a, &g, [0.0; 3]);
            assert!(out.0.iter().flatten().flatten().all(|x| *x == 0.0));
        }
        let out = run(&mut a, &g, [0.0; 3]);
        // Now a static wall: known and still.
        assert!(out.0[2][0][0].abs() < 1e-3);
        for bad in [f32::NAN, f32::INFINITY] {
            let out = run(&mut a, &g, [bad, 0.0, 0.0]);
            assert!(out.0.iter().flatten().flatten().all(|x| *x == 0.0));
        }
        assert_eq!(a.resets, 2);
        a.reset();
        assert_eq!(a.len, 0);
    }

    #[test]
    fn any_grid_or_position_gives_finite_motion() {
        let mut a = Associator::new(AssocConfig { gap_ticks: 1, ..AssocConfig::DEFAULT })
            .unwrap_or(Associator::DEFAULT);
        let mut g = FineGrid::EMPTY;
        for (k, v) in [f32::NAN, -1.0, 0.0, 1e-6, 9.999, f32::INFINITY, -0.0].iter().enumerate() {
            for h in 0..FINE_W {
                g.0[h][k % FINE_H] = *v;
            }
        }
        for pos in [[0.0; 3], [1e30, -1e30, 0.0], [0.5, 0.5, 0.5]] {
            let out = run(&mut a, &g, pos);
            assert!(out.0.iter().flatten().flatten().all(|x| x.is_finite()));
        }
    }

    #[test]
    fn configs_out_of_range_are_refused() {
        assert!(AssocConfig::DEFAULT.is_valid());
        for c in [
            AssocConfig { gap_ticks: 0, ..AssocConfig::DEFAULT },
            AssocConfig { gap_ticks: 26, ..AssocConfig::DEFAULT },
            AssocConfig { gate_m: 0.0, ..AssocConfig::DEFAULT },
            AssocConfig { gate_m: f32::NAN, ..AssocConfig::DEFAULT },
            AssocConfig { median_tol_m: -1.0, ..AssocConfig::DEFAULT },
            AssocConfig { az_cells: 17, ..AssocConfig::DEFAULT },
        ] {
            assert!(!c.is_valid(), "{c:?}");
            assert!(Associator::new(c).is_none());
        }
    }

    #[test]
    fn the_median_of_few_values() {
        assert_eq!(median(&[]), 0.0);
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0]), 4.0);
        assert_eq!(median(&[2.0, 2.0, 1.0, 2.0]), 2.0);
    }

    /// By rank is the sorted value at `len / 2`, bit for bit, on every length up to
    /// [`MEDIAN_MAX`], with ties (values on a coarse lattice, as the displacement channels
    /// are) and without.
    #[test]
    fn the_median_by_rank_is_the_sorted_one() {
        for n in 0..=MEDIAN_MAX {
            for lattice in [true, false] {
                for trial in 0..50usize {
                    let mut v = [0.0f32; MEDIAN_MAX];
                    for (k, x) in v[..n].iter_mut().enumerate() {
                        // Scrambled by multiplying by large primes, modulo the range.
                        let r = (k * 7_919 + trial * 104_729 + n * 15_485_863) as u64;
                        *x = if lattice {
                            ((r % 9) as f32 - 4.0) * PX_PER_CELL.1
                        } else {
                            (r * 2_654_435_761 % 20_001) as f32 / 1000.0 - 10.0
                        };
                    }
                    let mut sorted = v;
                    sorted[..n].sort_by(f32::total_cmp);
                    let want = sorted.get(n / 2).filter(|_| n > 0).copied().unwrap_or(0.0);
                    assert_eq!(median(&v[..n]).to_bits(), want.to_bits(), "{:?}", &v[..n]);
                }
            }
        }
    }
}
