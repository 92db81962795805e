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
//! objects) is not followed. [`Motion::Rigid`] ([`AssocConfig::RIGID`]) answers the first:
//! each compact surface (a column, a walker) moves as one body, by the shift of its
//! centroid or, where something nearer hides one side, of its other end. Like every estimator it
//! returns zero where it knows nothing: an empty cell, a cell whose point has no match within
//! [`AssocConfig::gate_m`], and every cell until `gap_ticks + 1` grids have been observed. A
//! non-finite position empties the history ([`Associator::resets`] counts it).
//!
//! The history is `gap_ticks + 1` fine grids as millimetres in `u16` (about 4 KiB each,
//! 101 KiB for [`MAX_GAP`]); a tick costs 216 matches over at most
//! `(2 az_cells + 1)(2 el_cells + 1)` hits each, and the medians (`cargo bench --bench
//! flow`, `association`). The fine cells' directions are computed once, the search grid's
//! hits are placed in space once per tick (the window reads each up to 45 times), and a
//! match's displacement is its cell offset (point and match both lie on their cells'
//! centres), so a match costs one `atan2` pair, not three: 25 % fewer instructions a tick
//! than the first version (callgrind, 400 ticks of the bench's scene), the same outputs
//! within 6e-5.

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
    /// How each cell's motion is formed from its match.
    pub motion: Motion,
}

/// How one cell's motion was found ([`Associator::cell_motion`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CellMotion {
    /// None: no point in the cell, or no match for it within the window and gate (it reads 0).
    None,
    /// From its match (with a positive [`AssocConfig::median_tol_m`], the median of its
    /// surface's): [`Motion::Nearest`], and [`Motion::Rigid`] where no body moved it (its
    /// surface or its match's is not compact, no side of either is whole, or the body's
    /// shift lies beyond the gate).
    Match,
    /// As part of a body ([`Motion::Rigid`]).
    Body,
}

/// How [`motion`] turns each cell's match into its motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Motion {
    /// From the match to the point: their fine cells' offset and the difference of their
    /// ranges, then the median over the cell's surface. The aperture limits it: a column
    /// sliding across the line of sight matches its own nearest point, so its motion
    /// across reads near zero ([`AssocConfig::DEFAULT`]; models/policy-nearest.p2mm's).
    Nearest,
    /// Each compact surface (one no wider than 1.5 m: a column, a walker) moved as one
    /// body, its horizontal motion the shift of its points' centroid from the older surface
    /// it matched; where one side of either is hidden behind something nearer, the shift
    /// of its other end gives the motion across the line of sight and the median of the
    /// matches the motion along it. Every other cell takes its surface's median motion
    /// (point less match), undone from the point, so its displacement is not whole cells,
    /// then the channels' median as [`Motion::Nearest`] has. The surfaces are joined within
    /// [`AssocConfig::median_tol_m`]: with 0 (no median) nearly every cell is a surface of
    /// its own, and a one-cell body moves with its own match.
    /// ([`AssocConfig::RIGID`].)
    Rigid,
}

impl AssocConfig {
    /// 10 ticks (0.2 s), +-4 fine cells along azimuth and +-2 along elevation, a 1.5 m gate
    /// and the median within 0.5 m. Chosen with the map planner on t1-7d7s, t1-13d13s,
    /// t1-25d19s and t1-25d (50 trials, seed 0, a probe not kept in the tree): with the
    /// median taken per disc in the planner, 10 ticks flew 94 / 68 / 18 / 30 %, 15 ticks
    /// 88 / 66 / 24 / 42 %, 25 ticks 82 / 44 / 12 / 24 %; as channels with this median
    /// 92 / 62 / 10 / 22 % and without it 80 / 52 / 16 / 22 %. The window and gate
    /// mattered little in `p2m flow-eval` (+-6 cells or a 2.5-3 m gate within 0.1 m/s).
    pub const DEFAULT: AssocConfig = AssocConfig {
        gap_ticks: 10,
        az_cells: 4,
        el_cells: 2,
        gate_m: 1.5,
        median_tol_m: 0.5,
        motion: Motion::Nearest,
    };

    /// [`AssocConfig::DEFAULT`] with [`Motion::Rigid`] (`p2m bench --flow association-rigid`;
    /// models/policy-rigid10.p2mm's, the shipped policy's until 2026-12-25). The map planner
    /// reading its channels (`p2m bench --all --trials 100 --controller map-expert-range
    /// --flow association-rigid`, seed 0) flew 89 / 58 / 16 / 34 / 76 % on Table I and 99 / 97 / 64
    /// % on Table II against 87 / 43 / 11 / 29 / 73 % and 100 / 92 / 66 % on the nearest
    /// matches'; on 10 trials of t1-25d the speed across the line of sight it gave the discs
    /// of movers within 6 m was 0.9 m/s rms off where a surface moved as one body (64 % of
    /// those discs; 1.6 m/s where none did, about what reading none would be), against 1.44
    /// for the nearest matches' on every such disc (the movers' own: 1.5-1.6 m/s rms; a probe
    /// not kept in the tree). In `p2m flow-eval` its displacement error on movers is 15-31 %
    /// lower on every held-out row but the thrown objects, its change of range within 0.04
    /// m/s. It costs about 1.6 times the nearest matches' tick: 94-109 against 60-64 us
    /// (`cargo bench --bench flow -- association`, a 2-vCPU AMD EPYC, Zen 5), both grids
    /// segmented every tick. Over 7 ticks instead of 10 (`association-rigid-7`,
    /// [`AssocConfig::named`]) the same planner flies 93 / 72 / 14 / 48 / 73 % and 99 / 94 / 80
    /// %: better on 7 + 7, 13 + 13, 25 dynamic and fast, 2-3 points lower on the other rows
    /// (`p2m_sim::mapplan` has the intervals around it); that is the shipped policy's flow
    /// stage (models/policy.p2mm), whose change of range is 0.85-1.19 m/s rms off on the
    /// held-out rows' movers (the thrown objects, 4.09, aside) against 0.74-1.08 over 10 ticks
    /// (`p2m flow-eval --trials 10`).
    pub const RIGID: AssocConfig = AssocConfig { motion: Motion::Rigid, ..Self::DEFAULT };

    /// The config a flow stage's name gives (`p2m bench --flow`, `models.flow`, the
    /// trainer's `flow`): `association` is [`AssocConfig::DEFAULT`], `association-rigid`
    /// [`AssocConfig::RIGID`], and either with `-TICKS` appended the same over `TICKS`
    /// ticks (`association-rigid-7`: [`AssocConfig::RIGID`] with `gap_ticks` 7); `None` for
    /// any other name, an interval out of `1..=MAX_GAP` or one written with a leading zero
    /// ([`AssocConfig::name_hint`] says so).
    pub fn named(name: &str) -> Option<AssocConfig> {
        let (base, gap) = match name.rsplit_once('-') {
            Some((base, n)) if !n.is_empty() && n.bytes().all(|c| c.is_ascii_digit()) => {
                if n.starts_with('0') {
                    return None;
                }
                (base, Some(n.parse::<u8>().ok()?))
            }
            _ => (name, None),
        };
        let mut cfg = match base {
            "association" => Self::DEFAULT,
            "association-rigid" => Self::RIGID,
            _ => return None,
        };
        if let Some(gap) = gap {
            cfg.gap_ticks = gap;
        }
        cfg.is_valid().then_some(cfg)
    }

    /// What to add to the error for a flow stage `name` that is neither a name
    /// [`AssocConfig::named`] takes nor a file that could be read: where it looks like such
    /// a name (it starts with `association`), the names; else nothing. A file whose name
    /// starts so is still read as a file first.
    pub fn name_hint(name: &str) -> &'static str {
        if name.starts_with("association") {
            "; an association flow stage is named association or association-rigid, either \
             optionally with -TICKS (1 to 25 ticks, default 10)"
        } else {
            ""
        }
    }

    /// The interval between the grids, ticks, held to `1..=MAX_GAP`.
    pub fn gap(&self) -> usize {
        usize::from(self.gap_ticks).clamp(1, MAX_GAP)
    }

    /// What a motion over [`AssocConfig::gap`] is multiplied by to be over the flow stage's
    /// pair ([`FLOW_GAP`] ticks), the units of every estimator's flow.
    pub fn to_pair(&self) -> f32 {
        FLOW_GAP as f32 / self.gap() as f32
    }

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

/// One channel of `raw`'s median over each found cell's same-surface neighbours (found
/// cells of its own and the neighbouring azimuth sectors, range within `tol` of its own):
/// the value at index `len / 2` of the neighbours' values sorted, 0 for none.
///
/// Every cell of a sector reads the same three sectors, so each channel's values there are
/// ranked once (branch-free counts over fixed-length arrays) and each cell's median is its
/// neighbours' `len / 2`-th in that order, found as a set bit of the cell's neighbours
/// permuted into it: 18 x 18 comparisons a sector and channel in place of 6 x 18 x 18, and
/// no sort's dependent swaps (an insertion sort per sector ran slower than that). With the
/// search grid's points placed once per tick ([`motion`]), the `association_rigid` tick went
/// from 232 and 201 us to 94 and 109 us, and `association`'s from 89 and 88 to 64 and 60 us,
/// in old and new benches run in turn twice (`cargo bench -p p2m-benches --bench flow --
/// association`, a 2-vCPU AMD EPYC, Zen 5), where ranking each cell's neighbours had been
/// half the rigid tick (perf); in flight (`p2m bench --row t1-13d13s --trials 10`, `t_p_ms`)
/// the whole tick went from 200 and 216 to 193 and 207 us (the window search with each
/// cell's motion, the surfaces' segmentation and the medians there about 4 : 4 : 3, perf).
/// Among equal values this may take another one than ranking took (the first in reading
/// order): equal values differ in their bits only as +0 and -0, and the values `motion`
/// takes medians of are finite and never -0, so the result is the rank's bit for bit (a test
/// compares the two on random maps; the recorded pipeline ticks,
/// `fixtures/capi/expected_assoc*.bin`, and 1 600 benchmark trials of `models/policy.p2mm`,
/// now `models/policy-rigid10.p2mm`, and `models/policy-nearest.p2mm` flew the same).
fn median_filter(
    raw: &RawFlow,
    found: &[[bool; MAP_H]; MAP_W],
    range: &[[f32; MAP_H]; MAP_W],
    tol: f32,
    out: &mut RawFlow,
) {
    const { assert!(MEDIAN_MAX <= 32, "a cell's neighbours are bits of a u32") };
    *out = RawFlow::ZERO;
    for i in 0..MAP_W {
        // The found cells of the three sectors, in reading order.
        let mut at = [(0usize, 0usize); MEDIAN_MAX];
        let mut n = 0;
        for i2 in [i + MAP_W - 1, i, i + 1] {
            let i2 = i2 % MAP_W;
            for j2 in 0..MAP_H {
                if found[i2][j2] {
                    if let Some(s) = at.get_mut(n) {
                        *s = (i2, j2);
                        n += 1;
                    }
                }
            }
        }
        let at = &at[..n];
        // Each found cell's same-surface neighbours, as bits of `at`, and their count.
        let mut near = [0u32; MAP_H];
        for (j, near) in near.iter_mut().enumerate() {
            if found[i][j] {
                for (k, &(i2, j2)) in at.iter().enumerate() {
                    if (range[i2][j2] - range[i][j]).abs() <= tol {
                        *near |= 1 << k;
                    }
                }
            }
        }
        for c in 0..FLOW_CHANNELS {
            let mut v = [f32::INFINITY; MEDIAN_MAX];
            for (v, &(i2, j2)) in v.iter_mut().zip(at) {
                *v = raw.0[c][i2][j2];
            }
            // Each value's place in ascending order, equal values in reading order: counted
            // branch-free over all MEDIAN_MAX slots (the unused ones hold +inf, below no
            // finite value), so the loops have fixed lengths.
            let mut rank = [0u32; MEDIAN_MAX];
            for (k, r) in rank.iter_mut().enumerate() {
                let x = v[k];
                *r = (v.iter().enumerate())
                    .map(|(l, &y)| u32::from(y < x) + u32::from((y == x) & (l < k)))
                    .sum();
            }
            let mut sorted = [0.0f32; MEDIAN_MAX];
            for (&x, &r) in v.iter().zip(&rank).take(n) {
                if let Some(s) = sorted.get_mut(r as usize) {
                    *s = x;
                }
            }
            for (j, &near) in near.iter().enumerate() {
                if near == 0 {
                    continue;
                }
                // The neighbours as bits of the sorted order; the median is the
                // `len / 2`-th set bit's value.
                let mut bits = 0u32;
                for (k, &r) in rank.iter().enumerate() {
                    bits |= ((near >> k) & 1) << r;
                }
                for _ in 0..near.count_ones() / 2 {
                    bits &= bits.wrapping_sub(1);
                }
                out.0[c][i][j] = sorted.get(bits.trailing_zeros() as usize).copied().unwrap_or(0.0);
            }
        }
    }
}

/// Fine cells in a grid.
const CELLS: usize = FINE_W * FINE_H;

/// The surfaces [`Segments`] describes; a grid's further surfaces (rare: each needs a
/// return and a range step around it) read as not compact.
const SURFACES: usize = 255;

/// No surface: an empty fine cell, or one beyond [`SURFACES`].
const NO_SURFACE: u8 = u8::MAX;

/// The widest surface [`Motion::Rigid`] moves as one body, m (a column of the benchmark is
/// at most 1 m across, a walker less).
const COMPACT_MAX_M: f32 = 1.5;

/// One surface of a grid: its cells' count and sums, in the grid's own frame.
#[derive(Clone, Copy)]
struct Surface {
    /// Cells, and the sums of their points' x and y (m) and of their ranges.
    n: u16,
    sum: [f32; 2],
    range_sum: f32,
    /// Its first and last azimuth cell.
    h_lo: u8,
    h_hi: u8,
    /// Per side (lower, higher azimuth): some row's end cell there has a neighbour outside
    /// it as near or nearer (something in front may hide part of it, or the grid's seam
    /// cuts it); the sums of the end column's points (x, y) and their count.
    side_hidden: [bool; 2],
    side_sum: [[f32; 2]; 2],
    side_n: [u16; 2],
}

impl Surface {
    const ZERO: Surface = Surface {
        n: 0,
        sum: [0.0; 2],
        range_sum: 0.0,
        h_lo: 0,
        h_hi: 0,
        side_hidden: [false; 2],
        side_sum: [[0.0; 2]; 2],
        side_n: [0; 2],
    };
}

/// A fine grid's surfaces: fine cells joined where azimuth or elevation neighbours' ranges
/// differ by no more than a tolerance (union-find over the 1 944 cells, about 15 KiB).
#[derive(Clone)]
struct Segments {
    /// Union-find parents (cell indices `h * FINE_H + v`).
    parent: [u16; CELLS],
    /// Each cell's surface, or [`NO_SURFACE`].
    id: [u8; CELLS],
    surfaces: [Surface; SURFACES],
}

impl Segments {
    const ZERO: Segments = Segments {
        parent: [0; CELLS],
        id: [NO_SURFACE; CELLS],
        surfaces: [Surface::ZERO; SURFACES],
    };

    /// The root of cell `k`, halving the path on the way.
    fn find(&mut self, mut k: usize) -> usize {
        while let Some(&p) = self.parent.get(k) {
            let p = usize::from(p);
            if p == k {
                break;
            }
            let gp = self.parent.get(p).copied().unwrap_or(p as u16);
            self.parent[k] = gp;
            k = p;
        }
        k
    }

    fn join(&mut self, a: usize, b: usize) {
        let (ra, rb) = (self.find(a), self.find(b));
        if let Some(x) = self.parent.get_mut(ra.max(rb)) {
            *x = ra.min(rb) as u16;
        }
    }

    /// Segments `g` (ranges, `D_MAX_M` where empty), joining neighbours within `tol`.
    fn build(&mut self, g: &[[f32; FINE_H]; FINE_W], dirs: &Directions, tol: f32) {
        for (k, p) in self.parent.iter_mut().enumerate() {
            *p = k as u16;
        }
        for h in 0..FINE_W {
            for v in 0..FINE_H {
                let d = g[h][v];
                if d >= D_MAX_M {
                    continue;
                }
                // Only with a neighbour in range (an empty one reads D_MAX_M, within `tol`
                // of a far hit), and not across the seam (h = 0 against FINE_W - 1): a
                // surface there is cut in two, and each half reads as hidden on that side.
                let near = |e: f32| e < D_MAX_M && (e - d).abs() <= tol;
                if h > 0 && near(g[h - 1][v]) {
                    self.join(h * FINE_H + v, (h - 1) * FINE_H + v);
                }
                if v > 0 && near(g[h][v - 1]) {
                    self.join(h * FINE_H + v, h * FINE_H + v - 1);
                }
            }
        }
        // Surfaces numbered in the order of their first cells.
        let mut next = 0usize;
        for h in 0..FINE_W {
            for v in 0..FINE_H {
                let (k, d) = (h * FINE_H + v, g[h][v]);
                self.id[k] = NO_SURFACE;
                if d >= D_MAX_M {
                    continue;
                }
                let r = self.find(k);
                if r == k {
                    if next < SURFACES {
                        self.id[k] = next as u8;
                        self.surfaces[next] =
                            Surface { h_lo: h as u8, h_hi: h as u8, ..Surface::ZERO };
                        next += 1;
                    }
                } else {
                    // The root comes first in this order, so it is numbered already.
                    self.id[k] = self.id[r];
                }
                let Some(s) = self.surfaces.get_mut(usize::from(self.id[k])) else { continue };
                let u = dirs.of(h, v);
                s.n = s.n.saturating_add(1);
                s.sum[0] += d * u[0];
                s.sum[1] += d * u[1];
                s.range_sum += d;
                s.h_hi = s.h_hi.max(h as u8);
            }
        }
        for h in 0..FINE_W {
            for v in 0..FINE_H {
                let d = g[h][v];
                let id = self.id[h * FINE_H + v];
                let Some(s) = self.surfaces.get_mut(usize::from(id)) else { continue };
                for (side, h2) in
                    [(h + FINE_W - 1) % FINE_W, (h + 1) % FINE_W].into_iter().enumerate()
                {
                    // An empty neighbour hides nothing, but at the range's end (within
                    // `tol` of D_MAX_M), where the surface may go on beyond it.
                    if g[h2][v] < d + tol && self.id[h2 * FINE_H + v] != id {
                        s.side_hidden[side] = true;
                    }
                }
                let u = dirs.of(h, v);
                for (side, end) in [s.h_lo, s.h_hi].into_iter().enumerate() {
                    if usize::from(end) == h {
                        s.side_sum[side][0] += d * u[0];
                        s.side_sum[side][1] += d * u[1];
                        s.side_n[side] = s.side_n[side].saturating_add(1);
                    }
                }
            }
        }
    }

    /// Cell `(h, v)`'s surface where it is compact (no wider than [`COMPACT_MAX_M`] across
    /// its columns at its mean range).
    fn compact(&self, h: usize, v: usize) -> Option<&Surface> {
        let id = *self.id.get(h.checked_mul(FINE_H)?.checked_add(v)?)?;
        let s = self.surfaces.get(usize::from(id))?;
        let n = f32::from(s.n);
        let cols = f32::from(s.h_hi) - f32::from(s.h_lo) + 1.0;
        (n >= 1.0 && cols * TAU / FINE_W as f32 * s.range_sum / n <= COMPACT_MAX_M).then_some(s)
    }
}

impl Surface {
    /// Its horizontal centroid, m, where neither side is hidden.
    fn centroid(&self) -> Option<[f32; 2]> {
        let n = f32::from(self.n);
        (n >= 1.0 && self.side_hidden == [false; 2]).then(|| [self.sum[0] / n, self.sum[1] / n])
    }

    /// The mean point of its end column on `side` (0: lower azimuth), m, where no row's
    /// end on that side is hidden.
    fn end(&self, side: usize) -> Option<[f32; 2]> {
        let n = f32::from(*self.side_n.get(side)?);
        (n >= 1.0 && !self.side_hidden[side])
            .then(|| [self.side_sum[side][0] / n, self.side_sum[side][1] / n])
    }
}

/// A cell's point (fine cell `(h0, v0)`; its range is the cell's in `range`) and its
/// match's fine cell `(h, v)`.
#[derive(Clone, Copy)]
struct Pair {
    h0: u8,
    v0: u8,
    h: u8,
    v: u8,
}

impl Pair {
    const ZERO: Pair = Pair { h0: 0, v0: 0, h: 0, v: 0 };
}

/// [`motion`]'s intermediate maps (kept off the stack of a tick) and the fine cells'
/// directions (computed by the first call).
#[derive(Clone)]
pub struct Scratch {
    raw: RawFlow,
    /// Each found cell's motion in the world (point less match), m, x, y and z.
    world: RawFlow,
    /// Its surface's: the median of `world` over the same cells as the channels' median.
    shift: RawFlow,
    /// Each found cell's point and match.
    pts: [[Pair; MAP_H]; MAP_W],
    found: [[bool; MAP_H]; MAP_W],
    /// The found cells [`Motion::Rigid`] moved as part of a body.
    rigid: [[bool; MAP_H]; MAP_W],
    range: [[f32; MAP_H]; MAP_W],
    /// The search grid's ranges, read once per call (the window reads each up to 45 times),
    /// and its hits' points, m (+inf where empty, so no distance to them is within a gate).
    search: [[f32; FINE_H]; FINE_W],
    search_pts: [[[f32; 3]; FINE_H]; FINE_W],
    /// The cells grid's, for [`Motion::Rigid`].
    cells: [[f32; FINE_H]; FINE_W],
    seg_cells: Segments,
    seg_search: Segments,
    dirs: Directions,
    have_dirs: bool,
}

impl Scratch {
    /// Empty.
    pub const ZERO: Scratch = Scratch {
        raw: RawFlow::ZERO,
        world: RawFlow::ZERO,
        shift: RawFlow::ZERO,
        pts: [[Pair::ZERO; MAP_H]; MAP_W],
        found: [[false; MAP_H]; MAP_W],
        rigid: [[false; MAP_H]; MAP_W],
        range: [[0.0; MAP_H]; MAP_W],
        search: [[D_MAX_M; FINE_H]; FINE_W],
        search_pts: [[[f32::INFINITY; 3]; FINE_H]; FINE_W],
        cells: [[D_MAX_M; FINE_H]; FINE_W],
        seg_cells: Segments::ZERO,
        seg_search: Segments::ZERO,
        dirs: Directions::ZERO,
        have_dirs: false,
    };
}

/// Per cell of `cells` (a fine grid seen from `cells_pos`), the motion from its match in
/// `search` (seen from `search_pos`) to the cell's point: elevation and azimuth
/// displacement in frame pixels (azimuth wrapped to (-48, 48]) and the change of range, m,
/// over the interval between the two grids, unscaled; each cell's the median of its
/// same-surface neighbours' (with a positive [`AssocConfig::median_tol_m`]), or with
/// [`Motion::Rigid`] its body's. Cells with no match read 0. With `cells` the newer grid
/// this is the motion up to now, what [`Associator`] reports before scaling to the pair's
/// spacing; with it the older, the negated motion from then.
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
    s.raw = RawFlow::ZERO;
    s.found = [[false; MAP_H]; MAP_W];
    s.rigid = [[false; MAP_H]; MAP_W];
    for (h, (col, pts)) in s.search.iter_mut().zip(s.search_pts.iter_mut()).enumerate() {
        for (v, (d, p)) in col.iter_mut().zip(pts.iter_mut()).enumerate() {
            *d = search.at(h, v);
            *p = [f32::INFINITY; 3];
            if *d < D_MAX_M {
                let q = s.dirs.of(h, v);
                *p = [*d * q[0], *d * q[1], *d * q[2]];
            }
        }
    }
    let off =
        [cells_pos[0] - search_pos[0], cells_pos[1] - search_pos[1], cells_pos[2] - search_pos[2]];
    if !off.iter().all(|x| x.is_finite()) {
        return;
    }
    nearest_matches(cells, off, cfg, s);
    if cfg.motion == Motion::Rigid {
        rigid_motion(cells, off, cfg, s);
    }
    let Scratch { raw, found, range, rigid, .. } = s;
    if cfg.median_tol_m > 0.0 {
        median_filter(raw, found, range, cfg.median_tol_m, out);
    } else {
        *out = *raw;
    }
    if cfg.motion == Motion::Nearest {
        return;
    }
    // A body's motion is its own: no median across it.
    for i in 0..MAP_W {
        for j in 0..MAP_H {
            if rigid[i][j] {
                for c in 0..FLOW_CHANNELS {
                    out.0[c][i][j] = raw.0[c][i][j];
                }
            }
        }
    }
}

/// Radians per fine cell along azimuth and elevation, inverted, and the lowest elevation.
fn cell_scale() -> (f32, f32, f32) {
    let k_az = FINE_W as f32 / TAU;
    let el_min = (FOV_EL_MIN_DEG as f32).to_radians();
    let k_el = FINE_H as f32 / ((FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) as f32).to_radians();
    (k_az, k_el, el_min)
}

/// Each cell's point (the nearest hit of its block in `cells`, `off` from the search grid's
/// position) matched with the nearest hit of `s.search` in the window and gate: `s.raw` the
/// [`Motion::Nearest`] channels, `s.world` the point less the match, `s.pts` both.
fn nearest_matches(cells: &impl Ranges, off: [f32; 3], cfg: &AssocConfig, s: &mut Scratch) {
    let Scratch { raw, world, pts, found, range, search: sg, search_pts, dirs, .. } = s;
    let (k_az, k_el, el_min) = cell_scale();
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
            let mut best: Option<(f32, usize, usize)> = None;
            // The window's rows within the grid (none where the centre is far off it).
            let lo = vc.saturating_sub(re).clamp(0, FINE_H as i32);
            let rows = lo as usize..vc.saturating_add(re + 1).clamp(lo, FINE_H as i32) as usize;
            for dh in -ra..=ra {
                let h = hc.saturating_add(dh).rem_euclid(FINE_W as i32) as usize;
                let Some(col) = search_pts.get(h) else { continue };
                for (v, m) in col.iter().enumerate().take(rows.end).skip(rows.start) {
                    // An empty cell's +inf is beyond any gate (a NaN too).
                    let e2 = (m[0] - p[0]) * (m[0] - p[0])
                        + (m[1] - p[1]) * (m[1] - p[1])
                        + (m[2] - p[2]) * (m[2] - p[2]);
                    if e2 <= gate2 && best.is_none_or(|b| e2 < b.0) {
                        best = Some((e2, h, v));
                    }
                }
            }
            let Some((_, h, v)) = best else { continue };
            let (ds, m) = (sg[h][v], search_pts[h][v]);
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
            for c in 0..3 {
                world.0[c][i][j] = p[c] - m[c];
            }
            pts[i][j] = Pair { h0: h0 as u8, v0: v0 as u8, h: h as u8, v: v as u8 };
            found[i][j] = true;
            range[i][j] = d;
        }
    }
}

/// [`Motion::Rigid`]: each found cell's world motion from its body (or its surface's
/// median), undone from its point, written to `s.raw`; `s.rigid` marks the cells a body
/// moved.
fn rigid_motion(cells: &impl Ranges, off: [f32; 3], cfg: &AssocConfig, s: &mut Scratch) {
    let Scratch {
        raw,
        world,
        shift,
        pts,
        found,
        range,
        rigid,
        search: sg,
        cells: cg,
        seg_cells,
        seg_search,
        dirs,
        ..
    } = s;
    if cfg.median_tol_m > 0.0 {
        median_filter(world, found, range, cfg.median_tol_m, shift);
    } else {
        *shift = *world;
    }
    for (h, col) in cg.iter_mut().enumerate() {
        for (v, d) in col.iter_mut().enumerate() {
            *d = cells.at(h, v);
        }
    }
    seg_cells.build(cg, dirs, cfg.median_tol_m);
    seg_search.build(sg, dirs, cfg.median_tol_m);
    let (k_az, k_el, el_min) = cell_scale();
    let (px_el, px_az) = PX_PER_CELL;
    let gate2 = cfg.gate_m * cfg.gate_m;
    for i in 0..MAP_W {
        for j in 0..MAP_H {
            if !found[i][j] {
                continue;
            }
            let (Pair { h0, v0, h, v }, d) = (pts[i][j], range[i][j]);
            let (h0, v0, h, v) = (usize::from(h0), usize::from(v0), usize::from(h), usize::from(v));
            let mut w = [shift.0[0][i][j], shift.0[1][i][j], shift.0[2][i][j]];
            let u = dirs.of(h0, v0);
            if let Some(b) = body_motion(seg_cells, (h0, v0), seg_search, (h, v), off, u, w) {
                if b[0] * b[0] + b[1] * b[1] + w[2] * w[2] <= gate2 {
                    (w[0], w[1]) = (b[0], b[1]);
                    rigid[i][j] = true;
                }
            }
            // Where the point was, seen from the search grid's position.
            let q = [off[0] + d * u[0] - w[0], off[1] + d * u[1] - w[1], off[2] + d * u[2] - w[2]];
            let (az, el) = angles(q);
            let mut d_az = (h0 as f32 + 0.5) / k_az - az;
            if d_az > TAU / 2.0 {
                d_az -= TAU;
            } else if d_az <= -TAU / 2.0 {
                d_az += TAU;
            }
            let d_el = el_min + (v0 as f32 + 0.5) / k_el - el;
            raw.0[0][i][j] = d_el * k_el * px_el;
            raw.0[1][i][j] = d_az * k_az * px_az;
            raw.0[2][i][j] = d - libm::sqrtf(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]);
        }
    }
}

/// The horizontal motion, m, of the body that fine cell `now` of `a` shows, from the body
/// of `b` that its match `then` lies on (`off` from `b`'s position to `a`'s, `u` the
/// point's direction, `w` the median motion of its surface): the shift of their centroids
/// where both are whole, else across the line of sight the shift of an end seen whole in
/// both and along it `w`'s; `None` where neither is compact or no end is.
fn body_motion(
    a: &Segments,
    now: (usize, usize),
    b: &Segments,
    then: (usize, usize),
    off: [f32; 3],
    u: [f32; 3],
    w: [f32; 3],
) -> Option<[f32; 2]> {
    let (sa, sb) = (a.compact(now.0, now.1)?, b.compact(then.0, then.1)?);
    let shift = |p: [f32; 2], q: [f32; 2]| [off[0] + p[0] - q[0], off[1] + p[1] - q[1]];
    if let (Some(p), Some(q)) = (sa.centroid(), sb.centroid()) {
        return Some(shift(p, q));
    }
    let (p, q) = (0..2).find_map(|k| Some((sa.end(k)?, sb.end(k)?)))?;
    let c = shift(p, q);
    let hn = libm::hypotf(u[0], u[1]);
    if hn.is_nan() || hn <= 1e-6 {
        return None;
    }
    // Along and across the line of sight, horizontally.
    let (l, t) = ([u[0] / hn, u[1] / hn], [-u[1] / hn, u[0] / hn]);
    let across = c[0] * t[0] + c[1] * t[1];
    let along = w[0] * l[0] + w[1] * l[1];
    Some([along * l[0] + across * t[0], along * l[1] + across * t[1]])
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
/// it ignores the frames. About 179 KiB (99 KiB of it the history, 31 KiB the two grids'
/// surfaces that [`Motion::Rigid`] reads, 23 KiB the search grid's points): keep it where
/// the pipeline lives.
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

    /// Takes `cfg` and forgets the history, in place (an associator is about 179 KiB: no
    /// copy of it on the stack); `false`, and nothing changed, where a field of `cfg` is out
    /// of range.
    pub fn set_config(&mut self, cfg: AssocConfig) -> bool {
        if !cfg.is_valid() {
            return false;
        }
        self.cfg = cfg;
        self.clear();
        true
    }

    /// An associator with `cfg`, or `None` where a field is out of range.
    pub fn new(cfg: AssocConfig) -> Option<Associator> {
        cfg.is_valid().then_some(Associator { cfg, ..Self::DEFAULT })
    }

    /// How it follows the points.
    pub fn config(&self) -> &AssocConfig {
        &self.cfg
    }

    /// Per 36 x 6 cell of the last estimate, how its motion was found: [`CellMotion::None`]
    /// where the cell had no point or its point no match, out of the map, and from
    /// [`Associator::clear`] (and so a reset, a new config or a non-finite position) until
    /// the history spans the interval again. The flow stage may still zero a cell's output
    /// that is not finite.
    pub fn cell_motion(&self, i: usize, j: usize) -> CellMotion {
        let s = &self.scratch;
        match (s.found.get(i).and_then(|c| c.get(j)), s.rigid.get(i).and_then(|c| c.get(j))) {
            (Some(true), Some(true)) => CellMotion::Body,
            (Some(true), _) => CellMotion::Match,
            _ => CellMotion::None,
        }
    }

    /// Forgets the history.
    pub fn clear(&mut self) {
        self.len = 0;
        self.head = 0;
        // Every cell reads CellMotion::None until the history spans the interval again.
        self.scratch.found = [[false; MAP_H]; MAP_W];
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
        let (Some(now), Some(past)) = (self.back(0), self.back(self.cfg.gap())) else { return };
        let (Some(g_now), Some(g_past)) = (self.grids.get(now), self.grids.get(past)) else {
            return;
        };
        let s = &mut self.scratch;
        motion(g_now, self.pos[now], g_past, self.pos[past], &self.cfg, s, out);
        let k = self.cfg.to_pair();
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
        let keep = self.cfg.gap() + 1;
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

    /// A column of radius 0.45 m at `range` m, bearing 45 degrees (clear of the grid's
    /// seam), sliding across the line of sight at `across` m/s for 0.2 s while the drone
    /// hovers, with a wall `wall` m away behind (none within range when far); its
    /// sector's azimuth flow, frame pixels over the pair's 0.5 s, and the expected one.
    fn sliding_column(cfg: AssocConfig, range: f32, across: f32, wall: f32) -> ([f32; 6], f32) {
        let mut a = Associator::new(cfg).unwrap_or(Associator::DEFAULT);
        let r = core::f32::consts::FRAC_1_SQRT_2;
        let at = |t: f32| [range * r - across * t * r, range * r + across * t * r];
        let mut out = RawFlow::ZERO;
        for t in 0..=10 {
            out = run(&mut a, &grid([0.0; 3], wall, Some((at(0.02 * t as f32), 0.45))), [0.0; 3]);
        }
        let c = at(0.2);
        let i = (libm::atan2f(c[1], c[0]) / TAU * MAP_W as f32) as usize % MAP_W;
        let want = across / range * 0.5 * FRAME_W as f32 / TAU;
        (core::array::from_fn(|j| out.0[1][i][j]), want)
    }

    #[test]
    fn a_column_sliding_across_the_line_of_sight_moves_as_one_body() {
        // At 5 m, 1.5 m/s happens to be a whole fine cell's shift, which the nearest matches
        // find; the others are not.
        for (range, across, aperture) in
            [(3.0, 1.5, true), (5.0, 1.5, false), (3.0, -1.0, true), (4.0, 2.5, true)]
        {
            let (rigid, want) = sliding_column(AssocConfig::RIGID, range, across, 30.0);
            let (nearest, _) = sliding_column(AssocConfig::DEFAULT, range, across, 30.0);
            // Within a fine cell's worth at the pair's scale (2.2 px), every row; the
            // nearest matches (the aperture) read less than half of it on most rows.
            for x in rigid {
                assert!(
                    (x - want).abs() < 1.2,
                    "{range} m, {across} m/s: {rigid:?} against {want}"
                );
            }
            let short = nearest.iter().filter(|x| x.abs() < 0.5 * want.abs()).count();
            assert_eq!(short >= 3, aperture, "{range} m, {across} m/s: {nearest:?} against {want}");
        }
    }

    #[test]
    fn each_cell_says_how_its_motion_was_found() {
        // A column 3 m out sliding across from 45 degrees to about 51 (sector 4, 40-50
        // degrees, sees its nearer half), a wall 6 m ahead (x = 6).
        let r = core::f32::consts::FRAC_1_SQRT_2;
        let g = |t: usize| {
            let c = [3.0 * r - 0.03 * t as f32 * r, 3.0 * r + 0.03 * t as f32 * r];
            grid([0.0; 3], 6.0, Some((c, 0.45)))
        };
        let column = 4;
        for (cfg, on_column) in
            [(AssocConfig::RIGID, CellMotion::Body), (AssocConfig::DEFAULT, CellMotion::Match)]
        {
            let mut a = Associator::new(cfg).unwrap_or(Associator::DEFAULT);
            for t in 0..10 {
                run(&mut a, &g(t), [0.0; 3]);
                // Until the history spans the interval, nothing is found.
                assert_eq!(a.cell_motion(column, 0), CellMotion::None);
            }
            let out = run(&mut a, &g(10), [0.0; 3]);
            assert_eq!(a.cell_motion(column, 0), on_column);
            // The wall straight ahead is wider than a body: matched, not moved as one.
            assert_eq!(a.cell_motion(0, 0), CellMotion::Match);
            // Behind the drone nothing is in range, and such a cell reads 0; out of the map,
            // nothing either.
            assert_eq!(a.cell_motion(MAP_W / 2, 0), CellMotion::None);
            assert!((0..FLOW_CHANNELS).all(|c| out.0[c][MAP_W / 2][0] == 0.0));
            assert_eq!(a.cell_motion(MAP_W, 0), CellMotion::None);
            assert_eq!(a.cell_motion(0, MAP_H), CellMotion::None);
            // A history emptied by a bad position forgets them.
            run(&mut a, &g(10), [f32::NAN, 0.0, 0.0]);
            assert_eq!(a.cell_motion(column, 0), CellMotion::None);
        }
    }

    #[test]
    fn rigid_bodies_leave_a_static_scene_still() {
        // The wall and a column both static, the drone flying past at 2 m/s: each cell's
        // motion against what its point's does, seen from the two positions (over the
        // pair's 0.5 s), for both kinds of motion.
        let (k_az, k_el, _) = cell_scale();
        let (px_el, px_az) = PX_PER_CELL;
        let pos = |t: usize| [0.0, 0.04 * t as f32, 0.0];
        let g = |t: usize| grid(pos(t), 6.0, Some(([3.0, 2.0], 0.45)));
        let mut rms = [[0.0f32; FLOW_CHANNELS]; 2];
        let mut n = [0.0f32; 2];
        for (k, cfg) in [AssocConfig::DEFAULT, AssocConfig::RIGID].into_iter().enumerate() {
            let mut a = Associator::new(cfg).unwrap_or(Associator::DEFAULT);
            let mut out = RawFlow::ZERO;
            for t in 0..=10 {
                out = run(&mut a, &g(t), pos(t));
            }
            let dirs = Directions::new();
            let now = g(10);
            for i in 0..MAP_W {
                for j in 0..MAP_H {
                    let Some((d, h0, v0)) = nearest_hit(&now, i, j) else { continue };
                    let u = dirs.of(h0, v0);
                    let q = [d * u[0], d * u[1] + 0.4, d * u[2]];
                    let (az, el) = angles(q);
                    let (az0, el0) = angles(u);
                    let mut d_az = az0 - az;
                    if d_az > TAU / 2.0 {
                        d_az -= TAU;
                    }
                    let truth = [
                        (el0 - el) * k_el * px_el,
                        d_az * k_az * px_az,
                        d - libm::sqrtf(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]),
                    ];
                    for c in 0..FLOW_CHANNELS {
                        let e = out.0[c][i][j] - 2.5 * truth[c];
                        rms[k][c] += e * e;
                    }
                    n[k] += 1.0;
                }
            }
        }
        // Measured: 0.39 / 0.54 px and 0.34 m rms for the nearest matches, 0.30 / 0.67 px
        // and 0.33 m for the bodies (the errors are the silhouettes', where the block's
        // nearest hit changes surface between the grids).
        assert_eq!(n[0], n[1]);
        assert!(n[0] > 30.0, "{n:?}");
        for c in 0..FLOW_CHANNELS {
            let [near, body] = [0, 1].map(|k| libm::sqrtf(rms[k][c] / n[k]));
            assert!(body <= 1.3 * near + 0.05, "channel {c}: {body} against {near}");
            assert!(body < [0.5, 1.0, 0.4][c], "channel {c}: {body}");
        }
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
        for cfg in [AssocConfig::DEFAULT, AssocConfig::RIGID] {
            any_grid_or_position_gives_finite_motion_with(cfg);
        }
    }

    fn any_grid_or_position_gives_finite_motion_with(cfg: AssocConfig) {
        let mut a =
            Associator::new(AssocConfig { gap_ticks: 1, ..cfg }).unwrap_or(Associator::DEFAULT);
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
        assert_eq!(AssocConfig::named("association"), Some(AssocConfig::DEFAULT));
        assert_eq!(AssocConfig::named("association-rigid"), Some(AssocConfig::RIGID));
        assert_eq!(AssocConfig::named("block"), None);
        let rigid7 = AssocConfig { gap_ticks: 7, ..AssocConfig::RIGID };
        assert_eq!(AssocConfig::named("association-rigid-7"), Some(rigid7));
        assert_eq!(AssocConfig::named("association-rigid-10"), Some(AssocConfig::RIGID));
        let nearest25 = AssocConfig { gap_ticks: 25, ..AssocConfig::DEFAULT };
        assert_eq!(AssocConfig::named("association-25"), Some(nearest25));
        for bad in [
            "association-0",
            "association-rigid-26",
            "association-rigid-300",
            "association-rigid-",
            "association--7",
            "association-rigid-7-7",
            "association-rigid-x",
            "rigid-7",
            "association-7a",
            "association-07",
            "association-rigid-٧",
            "association-rigid-000000000000000000000000000007",
            "",
        ] {
            assert_eq!(AssocConfig::named(bad), None, "{bad}");
        }
        // The hint names the intervals there are.
        let hint =
            std::format!("(1 to {MAX_GAP} ticks, default {})", AssocConfig::DEFAULT.gap_ticks);
        assert!(AssocConfig::name_hint("association-rigid-0").contains(&hint));
        assert_eq!(AssocConfig::name_hint("models/flow.p2mm"), "");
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
            // In place: refused and nothing changed.
            let mut a = Associator::DEFAULT;
            assert!(!a.set_config(c));
            assert_eq!(*a.config(), AssocConfig::DEFAULT);
        }
        // A valid one is taken and the history forgotten.
        let mut a = Associator::DEFAULT;
        let g = grid([0.0; 3], 4.0, None);
        for _ in 0..3 {
            run(&mut a, &g, [0.0; 3]);
        }
        assert_eq!(a.len, 3);
        assert!(a.set_config(AssocConfig::RIGID));
        assert_eq!((*a.config(), a.len), (AssocConfig::RIGID, 0));
    }

    /// The median of `v`: the value at index `len / 2` of `v` sorted (0 for none), found by
    /// each candidate's rank (the values below and up to it), the first in `v`'s order
    /// among equal values. [`median_filter`]'s reference: the filter ranked every cell's
    /// neighbours this way until a rank per sector replaced it.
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

    /// [`median_filter`] as it was first written: per found cell, its neighbours listed in
    /// reading order and their [`median`] by rank.
    fn median_filter_by_rank(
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

    /// The filter's rank per sector is the reference's rank per cell, bit for bit: random
    /// maps of found cells, ranges and channels, with ties (values and ranges on coarse
    /// lattices, as the displacement channels and the millimetre grids are) and without,
    /// at tolerances from none to every cell.
    #[test]
    fn the_median_filter_is_the_median_by_rank() {
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            // xorshift64*
            x ^= x >> 12;
            x ^= x << 25;
            x ^= x >> 27;
            x.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 32
        };
        for trial in 0..200 {
            let lattice = trial % 2 == 0;
            let mut found = [[false; MAP_H]; MAP_W];
            let mut range = [[0.0f32; MAP_H]; MAP_W];
            let mut raw = RawFlow::ZERO;
            let fill = next() % 101;
            for i in 0..MAP_W {
                for j in 0..MAP_H {
                    found[i][j] = next() % 100 < fill;
                    range[i][j] = if lattice {
                        (next() % 20) as f32 * 0.25
                    } else {
                        (next() % 10_000) as f32 / 1000.0
                    };
                    for c in 0..FLOW_CHANNELS {
                        raw.0[c][i][j] = if lattice {
                            ((next() % 9) as f32 - 4.0) * PX_PER_CELL.1
                        } else {
                            (next() % 20_001) as f32 / 1000.0 - 10.0
                        };
                    }
                }
            }
            for tol in [0.0, 0.25, 0.5, 2.0, D_MAX_M] {
                let (mut got, mut want) = (RawFlow::ZERO, RawFlow::ZERO);
                median_filter(&raw, &found, &range, tol, &mut got);
                median_filter_by_rank(&raw, &found, &range, tol, &mut want);
                for c in 0..FLOW_CHANNELS {
                    for i in 0..MAP_W {
                        for j in 0..MAP_H {
                            assert_eq!(
                                got.0[c][i][j].to_bits(),
                                want.0[c][i][j].to_bits(),
                                "trial {trial}, tol {tol}, channel {c}, cell ({i}, {j})"
                            );
                        }
                    }
                }
            }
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
