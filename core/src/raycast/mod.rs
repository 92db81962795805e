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

mod chunk;
mod drops;
mod nearest;
mod tables;

pub use chunk::{classify_chunk, offer_all, tally_codes, Chunk, ChunkHits, CHUNK, UNSURE_BINS};
pub use drops::{CodeTally, DropCounts, DropReason, CODES};
pub use nearest::Nearest;

use crate::dims::*;
use crate::image::FineGrid;
use tables::*;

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
mod tests;
