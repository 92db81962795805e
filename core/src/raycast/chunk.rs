//! The fast path: many points at once.
//!
//! The exact rule above costs two divisions, two table look-ups and f64 side tests per
//! point, in a dependency chain the compiler cannot spread over SIMD lanes. Most points are
//! far from every boundary, so `classify_chunk` first runs a lane-parallel approximation in
//! plain f32 arithmetic (no tables, no branches, no calls: it vectorises), which places a
//! point by `floor` of its angle in bins. Its error is bounded (`atan` polynomial <= 2e-6
//! rad, the inverse square root and f32 rounding below 3.5e-6 rad more, under 1e-4 bins;
//! the test `fast_path_error_bound` measures it against f64 over a dense sweep); a point whose
//! angle lies within `UNSURE_BINS` (= 2e-3 bins, over 10 times the bound) of a boundary, or
//! whose squared distance lies within a relative 1e-5 of the origin or range limits, is
//! flagged and re-decided by the exact `classify_coded`. So the result is exactly the exact
//! rule's, at a fraction of the cost.

use super::tables::*;
use super::*;

/// Points classified per chunk by [`classify_chunk`].
pub const CHUNK: usize = 32;

/// Half-width, in bins, of the band around a boundary inside which the fast path defers to
/// the exact rule.
pub const UNSURE_BINS: f32 = 2e-3;

/// `atan(t)` for `t` in `[0, 1]`: odd minimax polynomial, |error| <= 2e-6 rad evaluated in f32.
#[inline(always)]
pub(super) fn atan01(t: f32) -> f32 {
    let t2 = t * t;
    t * (0.999_977_26
        + t2 * (-0.332_623_47
            + t2 * (0.193_543_46 + t2 * (-0.116_432_87 + t2 * (0.052_653_32 + t2 * -0.011_721_2)))))
}

/// `1/sqrt(x)` for normal positive `x`: bit-level first guess, two Newton steps
/// (relative error below 5e-6); garbage (but no panic) for zero, subnormal or NaN input.
#[inline(always)]
pub(super) fn rsqrt(x: f32) -> f32 {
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
pub fn tally_codes(codes: &[u8; CHUNK], n: usize, tally: &mut CodeTally) {
    let mut t = [0u32; CODES];
    for (i, c) in codes.iter().enumerate() {
        let live = i < n;
        for (k, tk) in t.iter_mut().enumerate() {
            *tk += (live & (*c as usize == k)) as u32;
        }
    }
    for (a, b) in tally.0.iter_mut().zip(t) {
        *a += b;
    }
}

/// Feeds points through [`classify_chunk`] in chunks, offering each hit to `nearest`, and
/// returns the per-code tally (index 0 = kept).
pub fn offer_all(points: &[[f32; 3]], nearest: &mut Nearest) -> CodeTally {
    crate::isa::vectorised(
        #[inline(always)]
        || offer_all_on(points, nearest),
    )
}

/// [`offer_all`]'s body, inlined into each instruction set's copy.
#[inline(always)]
fn offer_all_on(points: &[[f32; 3]], nearest: &mut Nearest) -> CodeTally {
    let mut tally = CodeTally::default();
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
