//! Raycast: points relative to the drone (world-aligned axes) into the fixed 108 x 18 grid.
//!
//! # Binning without approximate trigonometry
//!
//! A point's partition is decided by comparing it with the partition *boundaries*, never by
//! rounding an approximate angle. Per axis:
//!
//! 1. a cheap key that is monotone in the angle (the tangent `small / large` inside a
//!    quadrant for azimuth; the signed squared tangent `z |z| / r^2` for elevation), computed
//!    with correctly rounded f32 division, indexes a lookup table that names the boundary
//!    nearest to the point;
//! 2. one exact-sign test against that boundary, evaluated in f64 from the f32 coordinates
//!    (products of f32 values are exact in f64), picks the side.
//!
//! The tables are built at compile time, and the builder *proves* for every table cell,
//! widened by one cell on each side to absorb the f32 rounding of the key, that the true
//! angle lies between the named boundary's two neighbours; otherwise the build fails. The
//! only error left is the f64 rounding of the side test: relative `< 2^-50`, so a point is
//! placed as the real-number rule places it unless it lies within about `1e-14` rad of a
//! boundary. The fixture tests check this against an independent f64 reference on points
//! one f32 step either side of every boundary.
//!
//! Boundary directions are evaluated by const-evaluated Taylor series in f64 (error below
//! `1e-15`), so the tables are the same bits on every target and no libm is involved.
//!
//! # Rules (p2m-reference.md section 2)
//!
//! A point `(x, y, z)` is dropped, with the first matching reason, when it is
//! non-finite ([`DropReason::NonFinite`]); has a coordinate beyond [`ABSURD_COORD_M`]
//! ([`DropReason::Absurd`]); lies within 1 mm of the origin ([`DropReason::Origin`]); lies on
//! the vertical axis, `x == y == 0` ([`DropReason::VerticalAxis`]); has `d >= d_max`
//! ([`DropReason::OutOfRange`]); or has an elevation outside the open interval (-7, 52)
//! degrees ([`DropReason::OutOfFov`]). Kept points land in `h = floor(az / (360/108 deg))`,
//! `v = floor((el + 7 deg) / (59/18 deg))` with `az = atan2(y, x)` wrapped to `[0, 360)`.
//! Per partition the nearest point wins (the first one on an exact tie); the height filter
//! is then applied to that winner only: it counts if `z` is in `[-1 m, +2 m]`, else the
//! partition reads `d_max`, as does an empty one.

use crate::dims::*;
use crate::image::FineGrid;

/// Why a point was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum DropReason {
    /// A coordinate is NaN or infinite.
    NonFinite,
    /// A coordinate's magnitude exceeds [`ABSURD_COORD_M`].
    Absurd,
    /// Within 1 mm of the origin (Livox reports "no return" as the origin).
    Origin,
    /// On the vertical axis (`x == 0` and `y == 0`): azimuth undefined.
    VerticalAxis,
    /// Distance `>= d_max`.
    OutOfRange,
    /// Elevation outside the open interval (-7, 52) degrees.
    OutOfFov,
}

impl DropReason {
    /// Every reason, in the order they are tested (and in [`DropCounts::as_array`]).
    pub const ALL: [DropReason; 6] = [
        DropReason::NonFinite,
        DropReason::Absurd,
        DropReason::Origin,
        DropReason::VerticalAxis,
        DropReason::OutOfRange,
        DropReason::OutOfFov,
    ];

    /// A stable small code (1..=6), used by fixtures.
    pub const fn code(self) -> u8 {
        match self {
            DropReason::NonFinite => 1,
            DropReason::Absurd => 2,
            DropReason::Origin => 3,
            DropReason::VerticalAxis => 4,
            DropReason::OutOfRange => 5,
            DropReason::OutOfFov => 6,
        }
    }

    /// A short snake_case name, for logs.
    pub const fn name(self) -> &'static str {
        match self {
            DropReason::NonFinite => "non_finite",
            DropReason::Absurd => "absurd",
            DropReason::Origin => "origin",
            DropReason::VerticalAxis => "vertical_axis",
            DropReason::OutOfRange => "out_of_range",
            DropReason::OutOfFov => "out_of_fov",
        }
    }
}

impl core::fmt::Display for DropReason {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// Points dropped, per reason (saturating counters).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DropCounts {
    /// See [`DropReason::NonFinite`].
    pub non_finite: u32,
    /// See [`DropReason::Absurd`].
    pub absurd: u32,
    /// See [`DropReason::Origin`].
    pub origin: u32,
    /// See [`DropReason::VerticalAxis`].
    pub vertical_axis: u32,
    /// See [`DropReason::OutOfRange`].
    pub out_of_range: u32,
    /// See [`DropReason::OutOfFov`].
    pub out_of_fov: u32,
}

impl DropCounts {
    /// Counts one drop.
    #[inline]
    pub fn add(&mut self, reason: DropReason) {
        let c = self.get_mut(reason);
        *c = c.saturating_add(1);
    }

    /// Adds another set of counts.
    pub fn merge(&mut self, other: &DropCounts) {
        for (a, b) in DropReason::ALL.iter().zip(other.as_array()) {
            let c = self.get_mut(*a);
            *c = c.saturating_add(b);
        }
    }

    fn get_mut(&mut self, reason: DropReason) -> &mut u32 {
        match reason {
            DropReason::NonFinite => &mut self.non_finite,
            DropReason::Absurd => &mut self.absurd,
            DropReason::Origin => &mut self.origin,
            DropReason::VerticalAxis => &mut self.vertical_axis,
            DropReason::OutOfRange => &mut self.out_of_range,
            DropReason::OutOfFov => &mut self.out_of_fov,
        }
    }

    /// The counts in [`DropReason::ALL`] order.
    pub const fn as_array(&self) -> [u32; 6] {
        [
            self.non_finite,
            self.absurd,
            self.origin,
            self.vertical_axis,
            self.out_of_range,
            self.out_of_fov,
        ]
    }

    /// From per-code counts (index = [`DropReason::code`], index 0 = kept, ignored).
    pub fn from_tally(t: &[u32; 7]) -> Self {
        DropCounts {
            non_finite: t[1],
            absurd: t[2],
            origin: t[3],
            vertical_axis: t[4],
            out_of_range: t[5],
            out_of_fov: t[6],
        }
    }

    /// All drops.
    pub fn total(&self) -> u32 {
        self.as_array().iter().fold(0u32, |a, b| a.saturating_add(*b))
    }
}

/// Where a kept point landed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Flat cell id `h * FINE_H + v`.
    pub cell: u16,
    /// Squared distance, m^2, computed in f64 from the f32 coordinates.
    pub d2: f64,
}

impl Hit {
    /// Azimuth index `h` in `0..FINE_W`.
    pub const fn h(&self) -> usize {
        self.cell as usize / FINE_H
    }
    /// Elevation index `v` in `0..FINE_H`.
    pub const fn v(&self) -> usize {
        self.cell as usize % FINE_H
    }
}

// ---------------------------------------------------------------------------------------
// Compile-time tables.

const PI: f64 = core::f64::consts::PI;
const DEG: f64 = PI / 180.0;

/// sin(x) for |x| <= pi/2 by its Taylor series (terms shrink below 1e-30 well before the
/// last one), evaluated at compile time.
const fn sin_c(x: f64) -> f64 {
    let x2 = x * x;
    let mut term = x;
    let mut sum = x;
    let mut n = 1.0;
    while n < 40.0 {
        term = -term * x2 / ((2.0 * n) * (2.0 * n + 1.0));
        sum += term;
        n += 1.0;
    }
    sum
}

/// cos(x) for |x| <= pi/2, as [`sin_c`].
const fn cos_c(x: f64) -> f64 {
    let x2 = x * x;
    let mut term = 1.0;
    let mut sum = 1.0;
    let mut n = 1.0;
    while n < 40.0 {
        term = -term * x2 / ((2.0 * n - 1.0) * (2.0 * n));
        sum += term;
        n += 1.0;
    }
    sum
}

const fn tan_c(x: f64) -> f64 {
    sin_c(x) / cos_c(x)
}

/// Azimuth bin width, radians.
const AZ_BIN: f64 = 2.0 * PI / FINE_W as f64;
/// Boundaries inside a half quadrant (0..=45 deg) plus one beyond.
const AZ_BOUNDS: usize = QUAD_BINS / 2 + 2;

const fn az_cos_table() -> [f64; AZ_BOUNDS] {
    let mut t = [0.0; AZ_BOUNDS];
    let mut m = 0;
    while m < AZ_BOUNDS {
        t[m] = cos_c(m as f64 * AZ_BIN);
        m += 1;
    }
    t
}
const fn az_sin_table() -> [f64; AZ_BOUNDS] {
    let mut t = [0.0; AZ_BOUNDS];
    let mut m = 0;
    while m < AZ_BOUNDS {
        t[m] = sin_c(m as f64 * AZ_BIN);
        m += 1;
    }
    t
}
static AZ_COS: [f64; AZ_BOUNDS] = az_cos_table();
static AZ_SIN: [f64; AZ_BOUNDS] = az_sin_table();

/// Cells of the azimuth lookup over `t = small / large` in `[0, 1]`.
const AZ_LUT_N: usize = 256;

const fn az_lut() -> [u8; AZ_LUT_N] {
    // Tangents of the boundaries and of the mid-angles between them, once.
    let mut bound = [0.0f64; AZ_BOUNDS + 1];
    let mut mid_t = [0.0f64; AZ_BOUNDS];
    let mut m = 0;
    while m < AZ_BOUNDS {
        bound[m] = tan_c(m as f64 * AZ_BIN);
        mid_t[m] = tan_c((m as f64 + 0.5) * AZ_BIN);
        m += 1;
    }
    bound[AZ_BOUNDS] = tan_c(AZ_BOUNDS as f64 * AZ_BIN);
    let mut lut = [0u8; AZ_LUT_N];
    let n = AZ_LUT_N as f64;
    let mut c = 0;
    while c < AZ_LUT_N {
        let mid = (c as f64 + 0.5) / n;
        // Nearest boundary: count the mid-angles between boundaries below the cell middle.
        let mut m = 0;
        while m + 1 < AZ_BOUNDS && mid_t[m] <= mid {
            m += 1;
        }
        // Proof obligation, widened by one cell each side for the f32 rounding of `t`.
        let lo = if c == 0 { 0.0 } else { (c as f64 - 1.0) / n };
        let hi = (c as f64 + 2.0) / n;
        assert!(m == 0 || bound[m - 1] <= lo, "azimuth LUT too coarse");
        assert!(hi < bound[m + 1], "azimuth LUT too coarse");
        lut[c] = m as u8;
        c += 1;
    }
    lut
}
static AZ_LUT: [u8; AZ_LUT_N] = az_lut();

/// Elevation bin width, radians.
const EL_BIN: f64 = (FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) * DEG / FINE_H as f64;
/// Elevation of boundary `k` (may be outside 0..=FINE_H for the virtual neighbours).
const fn el_bound(k: i32) -> f64 {
    FOV_EL_MIN_DEG * DEG + k as f64 * EL_BIN
}
/// Signed squared tangent, the elevation key: monotone in the angle on (-90, 90) deg.
const fn ssq_tan(a: f64) -> f64 {
    let t = tan_c(a);
    if t < 0.0 {
        -t * t
    } else {
        t * t
    }
}
const EL_BOUNDS: usize = FINE_H + 1;
const fn el_t2_table() -> [f64; EL_BOUNDS] {
    let mut t = [0.0; EL_BOUNDS];
    let mut k = 0;
    while k < EL_BOUNDS {
        let tk = tan_c(el_bound(k as i32));
        t[k] = tk * tk;
        k += 1;
    }
    t
}
const fn el_pos_table() -> [bool; EL_BOUNDS] {
    let mut t = [false; EL_BOUNDS];
    let mut k = 0;
    while k < EL_BOUNDS {
        t[k] = el_bound(k as i32) >= 0.0;
        k += 1;
    }
    t
}
static EL_T2: [f64; EL_BOUNDS] = el_t2_table();
static EL_POS: [bool; EL_BOUNDS] = el_pos_table();

/// Elevation key range covered by the table: half a degree beyond the field of view, so a
/// key outside it is out of view whatever its rounding.
const EL_KEY_LO: f64 = -(7.5 * DEG);
const EL_KEY_HI: f64 = 52.5 * DEG;
const EL_LUT_N: usize = 8192;
const EL_S_LO: f64 = ssq_tan(EL_KEY_LO);
const EL_S_HI: f64 = ssq_tan(EL_KEY_HI);
const EL_S_LO_F32: f32 = EL_S_LO as f32;
const EL_S_HI_F32: f32 = EL_S_HI as f32;
const EL_LUT_SCALE_F32: f32 = (EL_LUT_N as f64 / (EL_S_HI - EL_S_LO)) as f32;

const fn el_lut() -> [u8; EL_LUT_N] {
    // Keys of boundaries -1..=FINE_H+1 (index k + 1) and of the mid-angles, once.
    let mut bound = [0.0f64; FINE_H + 3];
    let mut mid_s = [0.0f64; FINE_H];
    let mut k = 0;
    while k < FINE_H + 3 {
        bound[k] = ssq_tan(el_bound(k as i32 - 1));
        if k < FINE_H {
            mid_s[k] = ssq_tan(el_bound(k as i32) + 0.5 * EL_BIN);
        }
        k += 1;
    }
    let mut lut = [0u8; EL_LUT_N];
    // The cell geometry as the runtime computes it (f32 scale), widened by one cell.
    let width = 1.0 / EL_LUT_SCALE_F32 as f64;
    let lo0 = EL_S_LO_F32 as f64;
    let mut c = 0;
    while c < EL_LUT_N {
        let mid = lo0 + (c as f64 + 0.5) * width;
        let mut m = 0;
        while m < FINE_H && mid_s[m] <= mid {
            m += 1;
        }
        let lo = lo0 + (c as f64 - 1.0) * width;
        let hi = lo0 + (c as f64 + 2.0) * width;
        assert!(bound[m] <= lo, "elevation LUT too coarse");
        assert!(hi < bound[m + 2], "elevation LUT too coarse");
        lut[c] = m as u8;
        c += 1;
    }
    lut
}
static EL_LUT: [u8; EL_LUT_N] = el_lut();

// ---------------------------------------------------------------------------------------
// Classification.

/// Squared distance below which a point counts as at the origin (1 mm).
pub(crate) const ORIGIN_D2_M2: f64 = 1e-6;

/// Classifies one point given relative to the drone in world-aligned axes.
///
/// Pure and total: every input, NaN included, gives a [`Hit`] or a [`DropReason`]. The bin
/// arithmetic itself is branch-free (selects and bit operations), since LiDAR points arrive
/// in an order the branch predictor cannot learn; only the drop decisions branch.
#[inline(always)]
pub fn classify(p: [f32; 3]) -> Result<Hit, DropReason> {
    let (hit, code) = classify_coded(p);
    match code {
        0 => Ok(hit),
        1 => Err(DropReason::NonFinite),
        2 => Err(DropReason::Absurd),
        3 => Err(DropReason::Origin),
        4 => Err(DropReason::VerticalAxis),
        5 => Err(DropReason::OutOfRange),
        _ => Err(DropReason::OutOfFov),
    }
}

/// Cell id of a dropped point in [`classify_coded`]'s result: outside the grid, so
/// [`Nearest::offer`] ignores it.
pub const NO_CELL: u16 = FINE_LEN as u16;

/// [`classify`] without a branch: the hit (cell [`NO_CELL`] when dropped) and the drop
/// code (0 = kept, else [`DropReason::code`]). NaN and infinities flow through the
/// arithmetic harmlessly (comparisons are false, casts saturate, table indices are clamped)
/// and are sorted out by the final decision, which is arithmetic too.
#[inline(always)]
pub fn classify_coded(p: [f32; 3]) -> (Hit, u8) {
    let [x, y, z] = p;
    let finite = x.is_finite() & y.is_finite() & z.is_finite();
    let sane =
        (x.abs() <= ABSURD_COORD_M) & (y.abs() <= ABSURD_COORD_M) & (z.abs() <= ABSURD_COORD_M);
    let (x64, y64, z64) = (x as f64, y as f64, z as f64);
    let r2 = x64 * x64 + y64 * y64;
    let d2 = r2 + z64 * z64;
    let not_origin = d2 >= ORIGIN_D2_M2;
    let off_axis = (x != 0.0) | (y != 0.0);
    let in_range = d2 < D_MAX2_M2;
    let (v, in_fov) = elevation_bin(x, y, z, z64, r2);
    let h = azimuth_bin(x, y);
    let code = verdict([finite, sane, not_origin, off_axis, in_range, in_fov]);
    let cell = if code == 0 { (h * FINE_H + v) as u16 } else { NO_CELL };
    (Hit { cell, d2 }, code)
}

/// The drop code of a point from its six tests, in [`DropReason::ALL`] order: 0 when all
/// pass, else the code of the first that fails (1 + the number passed before it). No
/// branches.
#[inline(always)]
pub(crate) fn verdict<const N: usize>(tests: [bool; N]) -> u8 {
    let mut all = true;
    let mut passed = 0u8;
    for t in tests {
        all &= t;
        passed += all as u8;
    }
    if all {
        0
    } else {
        passed + 1
    }
}

/// `el >= boundary k`, decided from squares in f64 (exact products; two roundings).
#[inline(always)]
fn el_at_least(k: usize, z64: f64, r2: f64) -> bool {
    let k = if k < EL_BOUNDS { k } else { EL_BOUNDS - 1 };
    let zz = z64 * z64;
    let rhs = EL_T2[k] * r2;
    let up = z64 >= 0.0;
    let pos = EL_POS[k];
    (pos & up & (zz >= rhs)) | (!pos & (up | (zz <= rhs)))
}

/// The elevation bin and whether the point is inside the field of view.
#[inline(always)]
fn elevation_bin(x: f32, y: f32, z: f32, z64: f64, r2: f64) -> (usize, bool) {
    let r2f = x * x + y * y;
    let s = (z * z.abs()) / r2f;
    // Keys outside the table (and NaN) are out of view whatever their rounding.
    let in_table = (s > EL_S_LO_F32) & (s < EL_S_HI_F32);
    let c = ((s - EL_S_LO_F32) * EL_LUT_SCALE_F32) as usize;
    let m = EL_LUT[if c < EL_LUT_N { c } else { EL_LUT_N - 1 }] as usize;
    let bin = m as isize - !el_at_least(m, z64, r2) as isize;
    let ok = in_table & (bin >= 0) & (bin < FINE_H as isize);
    (if ok { bin as usize } else { 0 }, ok)
}

/// `if c { a } else { b }` on the bits: no branch, whatever the compiler's mood.
#[inline(always)]
fn select_bits(c: bool, a: f32, b: f32) -> f32 {
    let m = 0u32.wrapping_sub(c as u32);
    f32::from_bits((a.to_bits() & m) | (b.to_bits() & !m))
}

/// A point's quadrant and its half of it, for both azimuth paths: `(q, upper, small,
/// large)` with the local angle `beta = atan(small / large)` in [0, 45] deg, the azimuth
/// being `q * 90 + beta` (lower half) or `q * 90 + 90 - beta` (`upper`). The point is
/// rotated by 180 deg out of the lower half-plane, then by -90 deg out of the left
/// quadrant; quadrant q starts at q * 90 deg, a boundary, so local bins add to 27 q. The
/// half-open conventions put the axes where atan2 wrapped to [0, 360) puts them (y = -0
/// counts as y = 0). Selects on bits, no branches.
#[inline(always)]
fn octant(x: f32, y: f32) -> (u32, bool, f32, f32) {
    let lower = (y < 0.0) | ((y == 0.0) & (x < 0.0));
    let flip = (lower as u32) << 31;
    let x1 = f32::from_bits(x.to_bits() ^ flip);
    let y1 = f32::from_bits(y.to_bits() ^ flip);
    let left = x1 <= 0.0;
    let u = select_bits(left, y1, x1);
    let w = select_bits(left, -x1, y1);
    let upper = w > u;
    (2 * lower as u32 + left as u32, upper, select_bits(upper, u, w), select_bits(upper, w, u))
}

#[inline(always)]
fn azimuth_bin(x: f32, y: f32) -> usize {
    let (q, upper, small, large) = octant(x, y);
    let t = small / large;
    let c = (t * AZ_LUT_N as f32) as usize;
    let m = AZ_LUT[if c < AZ_LUT_N { c } else { AZ_LUT_N - 1 }] as usize;
    let m = if m < AZ_BOUNDS { m } else { AZ_BOUNDS - 1 };
    // beta >= boundary m  <=>  small cos - large sin >= 0 (exact products in f64).
    let ge = small as f64 * AZ_COS[m] - large as f64 * AZ_SIN[m] >= 0.0;
    let b = m.saturating_sub(!ge as usize);
    let local = if upper { (QUAD_BINS - 1).saturating_sub(b) } else { b };
    q as usize * QUAD_BINS + local
}

// ---------------------------------------------------------------------------------------
// The fast path: many points at once.
//
// The exact rule above costs two divisions, two table look-ups and f64 side tests per
// point, in a dependency chain the compiler cannot spread over SIMD lanes. Most points are
// far from every boundary, so `classify_chunk` first runs a lane-parallel approximation in
// plain f32 arithmetic (no tables, no branches, no calls: it vectorises), which places a
// point by `floor` of its angle in bins. Its error is bounded (`atan` polynomial <= 2e-6
// rad, the inverse square root and f32 rounding below 3.5e-6 rad more, under 1e-4 bins;
// the test `fast_path_error_bound` measures it against f64 over a dense sweep); a point whose
// angle lies within `UNSURE_BINS` (= 2e-3 bins, over 10 times the bound) of a boundary, or
// whose squared distance lies within a relative 1e-5 of the origin or range limits, is
// flagged and re-decided by the exact `classify_coded`. So the result is exactly the exact
// rule's, at a fraction of the cost.

/// Points classified per chunk by [`classify_chunk`].
pub const CHUNK: usize = 32;

/// Half-width, in bins, of the band around a boundary inside which the fast path defers to
/// the exact rule.
pub const UNSURE_BINS: f32 = 2e-3;

/// `atan(t)` for `t` in `[0, 1]`: odd minimax polynomial, |error| <= 2e-6 rad evaluated in f32.
#[inline(always)]
fn atan01(t: f32) -> f32 {
    let t2 = t * t;
    t * (0.999_977_26
        + t2 * (-0.332_623_47
            + t2 * (0.193_543_46 + t2 * (-0.116_432_87 + t2 * (0.052_653_32 + t2 * -0.011_721_2)))))
}

/// `1/sqrt(x)` for normal positive `x`: bit-level first guess, two Newton steps
/// (relative error below 5e-6); garbage (but no panic) for zero, subnormal or NaN input.
#[inline(always)]
fn rsqrt(x: f32) -> f32 {
    let y = f32::from_bits(0x5f37_59df_u32.wrapping_sub(x.to_bits() >> 1));
    let h = 0.5 * x;
    let y = y * (1.5 - h * y * y);
    y * (1.5 - h * y * y)
}

/// `floor(idx)` clamped to `-1..=31`, and whether `idx` is within [`UNSURE_BINS`] of an
/// integer. `floor` by the round-to-nearest magic constant (exact for |idx| < 2^22; ties,
/// which sit on integers, are flagged unsure anyway): a saturating `as` cast costs several
/// vector instructions more.
#[inline(always)]
fn bin_of(idx: f32) -> (i32, bool) {
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23
    let idx = idx.clamp(-4.0, 40.0); // NaN stays NaN: masked later
    let r = (idx - 0.5) + MAGIC;
    let fl = r - MAGIC;
    let i = (r.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32).clamp(-1, 31);
    let frac = idx - fl;
    (i, (frac < UNSURE_BINS) | (frac > 1.0 - UNSURE_BINS))
}

/// Structure-of-arrays input of [`classify_chunk`]; lanes `n..CHUNK` are ignored.
#[derive(Clone)]
pub struct Chunk {
    /// x, metres, relative to the drone (world axes).
    pub x: [f32; CHUNK],
    /// y.
    pub y: [f32; CHUNK],
    /// z.
    pub z: [f32; CHUNK],
    /// Lanes in use.
    pub n: usize,
}

impl Chunk {
    /// An empty chunk.
    pub const EMPTY: Chunk = Chunk { x: [0.0; CHUNK], y: [0.0; CHUNK], z: [0.0; CHUNK], n: 0 };

    /// Fills the chunk with up to [`CHUNK`] points (the rest of `part` is ignored); a full
    /// chunk is de-interleaved in one fixed-length loop, which vectorises.
    #[inline(always)]
    pub fn fill(&mut self, part: &[[f32; 3]]) {
        if let Some(full) = part.first_chunk::<CHUNK>() {
            for i in 0..CHUNK {
                self.x[i] = full[i][0];
                self.y[i] = full[i][1];
                self.z[i] = full[i][2];
            }
            self.n = CHUNK;
        } else {
            self.n = 0;
            for p in part {
                self.push(*p);
            }
        }
    }

    /// Appends a point; returns `false` (and drops nothing) when full.
    #[inline(always)]
    pub fn push(&mut self, p: [f32; 3]) -> bool {
        if self.n < CHUNK {
            self.x[self.n] = p[0];
            self.y[self.n] = p[1];
            self.z[self.n] = p[2];
            self.n += 1;
            true
        } else {
            false
        }
    }
}

/// Per-lane results of [`classify_chunk`], structure of arrays.
#[derive(Clone)]
pub struct ChunkHits {
    /// The lane's cell ([`NO_CELL`] when dropped).
    pub cell: [u16; CHUNK],
    /// The lane's squared distance, m^2, in f64 from the f32 coordinates.
    pub d2: [f64; CHUNK],
    /// 0 = kept, else the [`DropReason::code`].
    pub code: [u8; CHUNK],
}

impl ChunkHits {
    /// Empty results.
    pub const EMPTY: ChunkHits =
        ChunkHits { cell: [NO_CELL; CHUNK], d2: [0.0; CHUNK], code: [0; CHUNK] };
}

/// Classifies the chunk's points: the same result as [`classify_coded`] per point.
///
/// A function of its own, with its own AVX2 copy (`core/src/isa.rs`), as [`offer_all`] and
/// [`Nearest::write_grid`] are: with all three inlined into one AVX2 copy of the raycast,
/// 4 000 points took 57 us against 40 (Zen 3).
pub fn classify_chunk(c: &Chunk, out: &mut ChunkHits) {
    crate::isa::vectorised(
        #[inline(always)]
        || classify_chunk_on(c, out),
    )
}

/// [`classify_chunk`]'s body, inlined into each instruction set's copy.
#[inline(always)]
fn classify_chunk_on(c: &Chunk, out: &mut ChunkHits) {
    let mut cell = [0u16; CHUNK];
    let mut code = [0u8; CHUNK];
    let mut unsure = [false; CHUNK];
    let az_scale = (1.0 / AZ_BIN) as f32;
    let el_scale = (1.0 / EL_BIN) as f32;
    let el_lo = (FOV_EL_MIN_DEG * DEG) as f32;
    let half_pi = core::f32::consts::FRAC_PI_2;
    // Phase 1: lane-parallel approximation.
    for i in 0..CHUNK {
        let (x, y, z) = (c.x[i], c.y[i], c.z[i]);
        let finite = x.is_finite() & y.is_finite() & z.is_finite();
        let sane =
            (x.abs() <= ABSURD_COORD_M) & (y.abs() <= ABSURD_COORD_M) & (z.abs() <= ABSURD_COORD_M);
        let r2 = x * x + y * y;
        let d2 = r2 + z * z;
        let not_origin = d2 >= ORIGIN_D2_M2 as f32;
        let off_axis = (x != 0.0) | (y != 0.0);
        let in_range = d2 < D_MAX2_M2 as f32;
        let unsure_d = ((d2 - D_MAX2_M2 as f32).abs() < 1e-5 * D_MAX2_M2 as f32)
            | ((d2 - ORIGIN_D2_M2 as f32).abs() < 1e-5 * ORIGIN_D2_M2 as f32);
        // Azimuth: the octant as in `azimuth_bin`, the angle approximated.
        let (q, upper, small, large) = octant(x, y);
        let q = q as i32;
        let beta = atan01(small / large);
        let alpha = if upper { half_pi - beta } else { beta };
        let (m, unsure_h) = bin_of(alpha * az_scale);
        let h = q * QUAD_BINS as i32 + m.clamp(0, QUAD_BINS as i32 - 1);
        // Elevation: atan(z / r) with r from the inverse square root.
        let te = z * rsqrt(r2);
        let a = te.abs();
        let inv = a > 1.0;
        let e = atan01(if inv { 1.0 / a } else { a });
        let e = if inv { half_pi - e } else { e };
        let el = if te < 0.0 { -e } else { e };
        let idx = (el - el_lo) * el_scale;
        let (v, unsure_v) = bin_of(idx);
        let in_fov = (idx > 0.0) & (idx < FINE_H as f32);
        code[i] = verdict([finite, sane, not_origin, off_axis, in_range, in_fov]);
        let vv = v.clamp(0, FINE_H as i32 - 1);
        cell[i] = if code[i] == 0 { (h * FINE_H as i32 + vv) as u16 } else { NO_CELL };
        unsure[i] = finite & sane & not_origin & off_axis & (unsure_d | unsure_h | unsure_v);
    }
    // Phase 2: exact distances in every lane (lane-parallel too, in f64: the same
    // expression as `classify_coded`'s), then the exact rule for the few flagged lanes.
    let mut flagged = 0u32;
    for i in 0..CHUNK {
        let (x, y, z) = (c.x[i] as f64, c.y[i] as f64, c.z[i] as f64);
        out.d2[i] = x * x + y * y + z * z;
        out.cell[i] = cell[i];
        out.code[i] = code[i];
        flagged |= ((unsure[i] & (i < c.n)) as u32) << i;
    }
    while flagged != 0 {
        let i = (flagged.trailing_zeros() as usize).min(CHUNK - 1);
        flagged &= flagged - 1;
        let (hit, k) = classify_coded([c.x[i], c.y[i], c.z[i]]);
        out.cell[i] = hit.cell;
        out.d2[i] = hit.d2;
        out.code[i] = k;
    }
}

/// Adds the codes of lanes `0..n` to a per-code tally (index 0 = kept). Counted by
/// comparison into registers: incrementing `tally[code]` in memory would chain every point
/// through a store and a load of the same counter.
#[inline(always)]
pub fn tally_codes(codes: &[u8; CHUNK], n: usize, tally: &mut [u32; 7]) {
    let mut t = [0u32; 7];
    for (i, c) in codes.iter().enumerate() {
        let live = i < n;
        for (k, tk) in t.iter_mut().enumerate() {
            *tk += (live & (*c as usize == k)) as u32;
        }
    }
    for (a, b) in tally.iter_mut().zip(t) {
        *a += b;
    }
}

/// Feeds points through [`classify_chunk`] in chunks, offering each hit to `nearest`, and
/// returns the per-code tally (index 0 = kept).
pub fn offer_all(points: &[[f32; 3]], nearest: &mut Nearest) -> [u32; 7] {
    crate::isa::vectorised(
        #[inline(always)]
        || offer_all_on(points, nearest),
    )
}

/// [`offer_all`]'s body, inlined into each instruction set's copy.
#[inline(always)]
fn offer_all_on(points: &[[f32; 3]], nearest: &mut Nearest) -> [u32; 7] {
    let mut tally = [0u32; 7];
    let mut chunk = Chunk::EMPTY;
    let mut hits = ChunkHits::EMPTY;
    let mut keys = [0.0f64; CHUNK];
    for part in points.chunks(CHUNK) {
        chunk.fill(part);
        classify_chunk(&chunk, &mut hits);
        Nearest::keys(&hits.d2, &chunk.z, &mut keys);
        for i in 0..chunk.n {
            nearest.offer_key(hits.cell[i], keys[i]);
        }
        tally_codes(&hits.code, chunk.n, &mut tally);
    }
    tally
}

// ---------------------------------------------------------------------------------------
// Nearest-per-partition accumulation.

/// The nearest point per partition, and whether it passes the height filter.
///
/// One more key than there are partitions: a dropped point's cell ([`NO_CELL`]) is that
/// spare one, written and never read, so an offer needs no test of the cell.
///
/// Fill with [`Nearest::offer`], read with [`Nearest::write_grid`]; [`Nearest::clear`] starts
/// over. No allocation; about 15 KiB. Each partition holds one key: the nearest squared
/// distance, negated when that point fails the height filter (kept points are at least
/// 1 mm away, so the sign is never ambiguous), `+inf` when empty: one load and one store
/// per offer.
#[derive(Clone)]
pub struct Nearest {
    key: [f64; FINE_LEN + 1],
}

const _: () = assert!(NO_CELL as usize == FINE_LEN);

impl Default for Nearest {
    fn default() -> Self {
        Self::new()
    }
}

impl Nearest {
    /// An empty accumulator.
    pub const fn new() -> Self {
        Nearest { key: [f64::INFINITY; FINE_LEN + 1] }
    }

    /// Forgets every point.
    pub fn clear(&mut self) {
        self.key = [f64::INFINITY; FINE_LEN + 1];
    }

    /// Offers a classified point with its height `z` relative to the drone; returns whether
    /// it is now its partition's nearest. Ties keep the earlier point. A cell id out of
    /// range (a dropped point) is ignored.
    #[inline(always)]
    pub fn offer(&mut self, hit: Hit, z: f32) -> bool {
        let valid = (hit.cell as usize) < FINE_LEN;
        let cell = if valid { hit.cell } else { NO_CELL };
        valid & self.offer_key(cell, Self::key(hit.d2, z))
    }

    /// A point's key: its squared distance, negated when its height `z` fails the filter.
    #[inline(always)]
    pub fn key(d2: f64, z: f32) -> f64 {
        let band = (HEIGHT_LO_M <= z) & (z <= HEIGHT_HI_M);
        if band {
            d2
        } else {
            -d2
        }
    }

    /// [`Nearest::key`] of every lane of a chunk (lane-parallel).
    #[inline(always)]
    pub fn keys(d2: &[f64; CHUNK], z: &[f32; CHUNK], out: &mut [f64; CHUNK]) {
        for i in 0..CHUNK {
            out[i] = Self::key(d2[i], z[i]);
        }
    }

    /// Offers a point by its cell (`<= NO_CELL`; larger ids count as `NO_CELL`) and its
    /// [`Nearest::key`]; returns whether it is now the cell's nearest (for `NO_CELL`, a
    /// meaningless answer the caller must mask). Ties keep the earlier point.
    #[inline(always)]
    pub fn offer_key(&mut self, cell: u16, key: f64) -> bool {
        // Branch-free: whether a point is nearer than its partition's best is as random as
        // the point order.
        let j = (cell as usize).min(FINE_LEN);
        let cur = self.key[j];
        let better = key.abs() < cur.abs();
        self.key[j] = core::hint::select_unpredictable(better, key, cur);
        better
    }

    /// Whether cell `i` holds a point (before the height filter).
    #[inline]
    pub fn occupied(&self, i: usize) -> bool {
        i < FINE_LEN && self.key[i] < f64::INFINITY
    }

    /// Writes distances: the nearest point's distance where it passes the height filter,
    /// `d_max` elsewhere. The distance is `libm::sqrt(key) as f32` (correctly rounded, so
    /// the bits match on every target), computed in vector lanes from an inverse square root, with
    /// libm itself for the rare lane it cannot vouch for.
    pub fn write_grid(&self, grid: &mut FineGrid) {
        crate::isa::vectorised(
            #[inline(always)]
            || self.write_grid_on(grid),
        )
    }

    /// [`Nearest::write_grid`]'s body, inlined into each instruction set's copy.
    #[inline(always)]
    fn write_grid_on(&self, grid: &mut FineGrid) {
        const L: usize = 8;
        const _: () = assert!(FINE_LEN.is_multiple_of(L));
        let (keys, _) = self.key[..FINE_LEN].as_chunks::<L>();
        let (outs, _) = grid.0.as_flattened_mut().as_chunks_mut::<L>();
        for (k, o) in keys.iter().zip(outs.iter_mut()) {
            let mut unsure = 0u32;
            for i in 0..L {
                let (r, u) = sqrt_to_f32(k[i]);
                let valid = (k[i] > 0.0) & (k[i] < D_MAX2_M2);
                o[i] = if valid { r } else { D_MAX_M };
                unsure |= ((u & valid) as u32) << i;
            }
            while unsure != 0 {
                let i = (unsure.trailing_zeros() as usize).min(L - 1);
                unsure &= unsure - 1;
                o[i] = libm::sqrt(k[i]) as f32;
            }
        }
    }
}

/// `sqrt(k)` rounded to f32 as `libm::sqrt(k) as f32` rounds it (f64 first, then f32),
/// without a square-root instruction (which libm's is, and which the compiler cannot
/// vectorise through it), and whether that is not certain: always unsure outside
/// `2^-126 <= k < 2^100`, where the f32 first guess would be subnormal or overflow.
///
/// From the f32 inverse square root, two Newton steps in f64 give `s` within about 4 f64
/// ulps of the square root. Rounding `s` to f32 gives the right answer unless the exact
/// root, or its f64 rounding, and `s` straddle a midpoint between two f32 values; that
/// can only be when `s` is within `2^-40 s` of one, which is then reported (about one
/// lane in 2^15) so that the caller computes it exactly. Tested against libm on a sweep of
/// the key range and on the midpoints themselves.
#[inline(always)]
pub(crate) fn sqrt_to_f32(k: f64) -> (f32, bool) {
    const LO: f64 = f32::MIN_POSITIVE as f64;
    const HI: f64 = (1u128 << 100) as f64;
    let in_range = (k >= LO) & (k < HI);
    let y = rsqrt(k as f32) as f64;
    let y = y * (1.5 - 0.5 * k * y * y);
    let y = y * (1.5 - 0.5 * k * y * y);
    let s = k * y;
    let r = s as f32;
    let bits = r.to_bits();
    let up = f32::from_bits(bits.wrapping_add(1)) as f64;
    let down = f32::from_bits(bits.wrapping_sub(1)) as f64;
    let rd = r as f64;
    // Exact: the sum of two neighbouring f32 values fits an f64.
    let (mid_hi, mid_lo) = ((rd + up) * 0.5, (rd + down) * 0.5);
    let tol = s * (1.0 / (1u64 << 40) as f64);
    (r, !in_range | (s + tol >= mid_hi) | (s - tol <= mid_lo))
}

/// Raycasts a point set in one call: classify, keep the nearest per partition, filter.
///
/// `points` are relative to the drone in world-aligned axes. Returns the drop counts.
pub fn raycast(points: &[[f32; 3]], nearest: &mut Nearest, grid: &mut FineGrid) -> DropCounts {
    nearest.clear();
    let tally = offer_all(points, nearest);
    nearest.write_grid(grid);
    DropCounts::from_tally(&tally)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn az_deg_f64(x: f32, y: f32) -> f64 {
        let a = libm::atan2(y as f64, x as f64).to_degrees();
        if a < 0.0 {
            a + 360.0
        } else {
            a
        }
    }

    #[test]
    fn axes_land_on_quadrant_starts() {
        let c = |x, y| classify([x, y, 0.0]).map(|h| h.h());
        assert_eq!(c(1.0, 0.0), Ok(0));
        assert_eq!(c(0.0, 1.0), Ok(27));
        assert_eq!(c(-1.0, 0.0), Ok(54));
        assert_eq!(c(0.0, -1.0), Ok(81));
        assert_eq!(c(-1.0, -0.0), Ok(54));
        assert_eq!(c(1.0, -0.0), Ok(0));
        assert_eq!(c(1.0, -1e-30), Ok(107));
    }

    #[test]
    fn drop_reasons_in_priority_order() {
        assert_eq!(classify([f32::NAN, 0.0, 0.0]), Err(DropReason::NonFinite));
        assert_eq!(classify([f32::INFINITY, 1e9, 0.0]), Err(DropReason::NonFinite));
        assert_eq!(classify([1e9, 0.0, 0.0]), Err(DropReason::Absurd));
        assert_eq!(classify([0.0, 0.0, 0.0]), Err(DropReason::Origin));
        assert_eq!(classify([0.0, 0.0, 1.0]), Err(DropReason::VerticalAxis));
        assert_eq!(classify([10.0, 0.0, 0.0]), Err(DropReason::OutOfRange));
        assert_eq!(classify([6.0, 8.0, 0.0]), Err(DropReason::OutOfRange));
        assert!(classify([9.999999, 0.0, 0.0]).is_ok());
        assert_eq!(classify([1.0, 0.0, -0.5]), Err(DropReason::OutOfFov));
        assert_eq!(classify([1.0, 0.0, 2.0]), Err(DropReason::OutOfFov));
    }

    /// Dense sweep of directions: every bin decision agrees with an f64 atan2 reference
    /// wherever the reference is farther than 1e-9 rad from a boundary.
    #[test]
    fn agrees_with_f64_atan2_on_a_dense_sweep() {
        let bin_deg = 360.0 / FINE_W as f64;
        let mut checked = 0;
        for i in 0..200_000u32 {
            let a = (i as f64 + 0.37) * (2.0 * PI / 200_000.0);
            let (x, y) = ((5.0 * libm::cos(a)) as f32, (5.0 * libm::sin(a)) as f32);
            let az = az_deg_f64(x, y) / bin_deg;
            if (az - libm::round(az)).abs() < 1e-9 {
                continue;
            }
            let want = (libm::floor(az) as usize).min(FINE_W - 1);
            assert_eq!(azimuth_bin(x, y), want, "x={x} y={y}");
            checked += 1;
        }
        assert!(checked > 199_000);
        let el_bin = (FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) / FINE_H as f64;
        for i in 0..100_000u32 {
            let el = -10.0 + 65.0 * (i as f64 + 0.5) / 100_000.0;
            let e = el * DEG;
            let (r, z) = ((5.0 * libm::cos(e)) as f32, (5.0 * libm::sin(e)) as f32);
            let el_ref = libm::atan2(z as f64, r as f64).to_degrees();
            let k = (el_ref - FOV_EL_MIN_DEG) / el_bin;
            if (k - libm::round(k)).abs() < 1e-9 {
                continue;
            }
            let got = classify([r, 0.0, z]).map(|h| h.v());
            if el_ref > FOV_EL_MIN_DEG && el_ref < FOV_EL_MAX_DEG {
                assert_eq!(got, Ok((libm::floor(k) as usize).min(FINE_H - 1)), "el={el_ref}");
            } else {
                assert_eq!(got, Err(DropReason::OutOfFov), "el={el_ref}");
            }
        }
    }

    /// One f32 step either side of each azimuth boundary lands on its side.
    #[test]
    fn boundary_neighbours_land_on_their_side() {
        for k in 0..FINE_W {
            let a = k as f64 * AZ_BIN;
            let x0 = (4.0 * libm::cos(a)) as f32;
            let y0 = (4.0 * libm::sin(a)) as f32;
            for (x, y) in [(x0, y0), (f32_next(x0), y0), (x0, f32_next(y0)), (f32_prev(x0), y0)] {
                if x == 0.0 && y == 0.0 {
                    continue;
                }
                let az = az_deg_f64(x, y) / (360.0 / FINE_W as f64);
                let exact_axis = x == 0.0 || y == 0.0;
                if !exact_axis && (az - libm::round(az)).abs() < 1e-9 {
                    continue; // closer to the boundary than f64 atan2 can tell
                }
                let want = if exact_axis {
                    libm::round(az) as usize % FINE_W
                } else {
                    (libm::floor(az) as usize).min(FINE_W - 1)
                };
                assert_eq!(azimuth_bin(x, y), want, "k={k} x={x} y={y}");
            }
        }
    }

    fn f32_next(v: f32) -> f32 {
        if v >= 0.0 {
            f32::from_bits(v.to_bits() + 1)
        } else {
            f32::from_bits(v.to_bits() - 1)
        }
    }
    fn f32_prev(v: f32) -> f32 {
        if v > 0.0 {
            f32::from_bits(v.to_bits() - 1)
        } else {
            f32::from_bits(v.to_bits() + 1)
        }
    }

    /// The fast path agrees with the exact rule on every point, near boundaries included.
    #[test]
    fn fast_path_matches_exact_rule() {
        let mut seed = 0x1234_5678_9abc_def0u64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let mut chunk = Chunk::EMPTY;
        let mut out = ChunkHits::EMPTY;
        for round in 0..20_000 {
            chunk.n = 0;
            for _ in 0..CHUNK {
                let r = next();
                let mut p = [
                    ((r & 0xffff) as f32 / 65536.0 - 0.5) * 24.0,
                    (((r >> 16) & 0xffff) as f32 / 65536.0 - 0.5) * 24.0,
                    (((r >> 32) & 0xffff) as f32 / 65536.0 - 0.5) * 12.0,
                ];
                // Snap some points onto boundaries (one f32 step away at most).
                match (r >> 48) % 8 {
                    0 => {
                        let k = ((r >> 52) % FINE_W as u64) as f64 * AZ_BIN;
                        let d = 5.0 * (r >> 60) as f64 / 16.0 + 0.5;
                        p = [(d * libm::cos(k)) as f32, (d * libm::sin(k)) as f32, 0.3];
                    }
                    1 => {
                        let k = el_bound(((r >> 52) % (FINE_H as u64 + 1)) as i32);
                        p = [(6.0 * libm::cos(k)) as f32, 0.5, (6.0 * libm::sin(k)) as f32];
                    }
                    2 => p[2] = 0.0,
                    3 if round % 7 == 0 => p = [f32::NAN, p[1], 1e30],
                    _ => {}
                }
                chunk.push(p);
            }
            classify_chunk(&chunk, &mut out);
            for i in 0..CHUNK {
                let p = [chunk.x[i], chunk.y[i], chunk.z[i]];
                let (hit, code) = classify_coded(p);
                assert_eq!((out.cell[i], out.code[i]), (hit.cell, code), "{p:?}");
                if code == 0 {
                    assert_eq!(out.d2[i], hit.d2);
                }
            }
        }
    }

    /// The fast path's angle error is far inside its unsure band (measured, both axes).
    #[test]
    fn fast_path_error_bound() {
        let mut worst = 0.0f64;
        for i in 0..1_000_000u32 {
            let t = i as f32 / 1_000_000.0;
            worst = worst.max((atan01(t) as f64 - libm::atan(t as f64)).abs());
        }
        assert!(worst < 2e-6, "atan01 error {worst}");
        let mut worst_r = 0.0f64;
        for i in 1..100_000u32 {
            let x = i as f32 * 1e-3;
            worst_r = worst_r.max((rsqrt(x) as f64 * libm::sqrt(x as f64) - 1.0).abs());
        }
        assert!(worst_r < 5e-6, "rsqrt relative error {worst_r}");
        // Bound in bins, both axes: polynomial + rsqrt (a relative error r in z/r moves the
        // angle by at most r/2) + f32 rounding, against the band.
        let bound_bins = (2e-6 + 2.5e-6 + 1e-6) / EL_BIN.min(AZ_BIN);
        assert!(bound_bins * 10.0 < UNSURE_BINS as f64, "{bound_bins}");
    }

    /// f64 keys whose square roots sit on (or next to) a midpoint between two f32 values,
    /// the cases where rounding through f64 and an approximation could disagree.
    fn midpoint_keys(n: usize) -> impl Iterator<Item = f64> {
        let mut x = 0x2545_f491_4f6c_dd1du64;
        (0..n).flat_map(move |_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let r = 1e-3 + (x >> 11) as f32 / (1u64 << 53) as f32 * (D_MAX_M - 1e-3);
            let m = (r as f64 + f32::from_bits(r.to_bits() + 1) as f64) * 0.5;
            let k = m * m;
            [k, f64::from_bits(k.to_bits() - 1), f64::from_bits(k.to_bits() + 1)]
        })
    }

    #[test]
    fn sqrt_to_f32_is_libm_rounded_to_f32_or_says_unsure() {
        // (keys checked, keys flagged unsure)
        let check = |k: f64, tally: &mut (u32, u32)| {
            let (r, u) = sqrt_to_f32(k);
            if !u {
                assert_eq!(r.to_bits(), (libm::sqrt(k) as f32).to_bits(), "key {k:e}");
            }
            tally.0 += 1;
            tally.1 += u as u32;
        };
        let mut swept = (0, 0);
        let mut k = ORIGIN_D2_M2;
        while k < D_MAX2_M2 {
            check(k, &mut swept);
            k *= 1.0 + 1e-5;
        }
        assert!(swept.1 * 1000 < swept.0, "unsure on {} of {} swept keys", swept.1, swept.0);
        // On the midpoints themselves, and a step either side, it must notice every time.
        let mut hard = (0, 0);
        midpoint_keys(100_000).for_each(|k| check(k, &mut hard));
        assert_eq!(hard.1, hard.0, "midpoint keys not flagged");
        // Outside its range it defers to libm.
        for k in [0.0, 1e-39, f64::MIN_POSITIVE, 2e30, f64::INFINITY, f64::NAN] {
            assert!(sqrt_to_f32(k).1, "{k:e} not flagged");
        }
    }

    #[test]
    fn write_grid_is_libm_sqrt_bit_for_bit() {
        let mut n = Nearest::new();
        // Mostly ordinary keys (the vector lanes), every seventh on a midpoint (the fallback).
        let mut hard = midpoint_keys(FINE_LEN).map(|k| k.min(D_MAX2_M2 * 0.999));
        for c in 0..FINE_LEN {
            // Every third cell fails the height filter, every fifth stays empty.
            let ordinary = 1e-3 + (c as f64 * 0.618_034).fract() * (D_MAX2_M2 - 1e-3);
            let k = if c % 7 == 0 { hard.next().unwrap_or(1.0) } else { ordinary };
            if c % 5 != 0 {
                n.offer_key(c as u16, if c % 3 == 0 { -k } else { k });
            }
        }
        let mut g = FineGrid::EMPTY;
        n.write_grid(&mut g);
        for c in 0..FINE_LEN {
            let k = n.key[c];
            let want = if k > 0.0 && k < D_MAX2_M2 { libm::sqrt(k) as f32 } else { D_MAX_M };
            assert_eq!(g.0[c / FINE_H][c % FINE_H].to_bits(), want.to_bits(), "cell {c}");
        }
    }

    #[test]
    fn nearest_wins_then_height_filter() {
        let mut n = Nearest::new();
        let mut g = FineGrid::EMPTY;
        // Far point in band, near point below band in the same cell: the cell reads d_max.
        let drops =
            raycast(&[[5.0, 0.1, 0.0], [0.5, 0.01, -0.0], [2.0, 0.04, -0.01]], &mut n, &mut g);
        assert_eq!(drops.total(), 0);
        let h = classify([0.5, 0.01, 0.0]).unwrap();
        assert!((g.0[h.h()][h.v()] - 0.5001).abs() < 1e-3);
        let below = [[9.0, 0.1, -1.05f32], [9.8, 0.1, -0.9]];
        raycast(&below, &mut n, &mut g);
        let h = classify(below[0]).unwrap();
        let h2 = classify(below[1]).unwrap();
        assert_eq!(h.cell, h2.cell);
        assert_eq!(g.0[h.h()][h.v()], D_MAX_M);
    }
}
