//! Nearest-per-partition accumulation.

use super::chunk::rsqrt;
use super::*;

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
    pub(super) key: [f64; FINE_LEN + 1],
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
