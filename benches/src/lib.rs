//! Inputs and naive baselines for the criterion benches: every core kernel is benched next
//! to the straightforward version a first implementation would write.
//!
//! The baselines use libm's `atan2f` and float `floor` for binning (the approach the core's
//! exact binning replaces), recompute resize coordinates per pixel, and, for the whole tick, keep
//! every raw point of the window and raycast all of them again each tick. The block
//! matcher's baseline is the core's own reference kernel, `flow::block_match_reference`.

use p2m_core::dims::*;
use p2m_core::{FineGrid, Pose, Quat};

/// A small deterministic generator (xorshift64*), so benches need no `rand`.
pub struct Rng(u64);

impl Rng {
    /// Seeded; 0 is mapped to a fixed non-zero state.
    pub fn new(seed: u64) -> Self {
        Rng(seed.max(1).wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    /// Uniform in `[0, 1)`.
    pub fn unit(&mut self) -> f32 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40) as f32) / (1u64 << 24) as f32
    }
    /// Uniform in `[lo, hi)`.
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }
}

/// Mid-360-like sensor-frame points: directions uniform over 360 x (-7, 52) deg, ranges in
/// 0.5..14 m (about a third beyond `d_max`), random order (the worst case for branches).
pub fn scan_points(rng: &mut Rng, n: usize) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| {
            let az = rng.range(0.0, core::f32::consts::TAU);
            let el = rng.range(-7.0f32, 52.0).to_radians();
            let r = rng.range(0.5, 14.0);
            [r * el.cos() * az.cos(), r * el.cos() * az.sin(), r * el.sin()]
        })
        .collect()
}

/// Points already relative to the drone (level, at the origin): the raycast's input.
pub fn relative_points(seed: u64, n: usize) -> Vec<[f32; 3]> {
    scan_points(&mut Rng::new(seed), n)
}

/// A pose for tick `k` of a slow, level, turning flight.
pub fn pose_at(k: u64) -> Pose {
    let t = k as f32 * 0.02;
    let yaw = 0.3 * t;
    Pose {
        position_m: [2.0 * t.sin(), 0.5 * t, 2.0],
        attitude: Quat { w: (yaw / 2.0).cos(), x: 0.0, y: 0.0, z: (yaw / 2.0).sin() },
    }
}

/// Naive binning: `atan2f`, degrees, `floor`.
#[inline(never)]
pub fn naive_classify(p: [f32; 3]) -> Option<(usize, f32)> {
    let [x, y, z] = p;
    if !(x.is_finite() && y.is_finite() && z.is_finite()) {
        return None;
    }
    let d = libm::sqrtf(x * x + y * y + z * z);
    let r = libm::sqrtf(x * x + y * y);
    if d >= D_MAX_M || r == 0.0 {
        return None;
    }
    let el = libm::atan2f(z, r).to_degrees();
    if !(el > FOV_EL_MIN_DEG as f32 && el < FOV_EL_MAX_DEG as f32) {
        return None;
    }
    let mut az = libm::atan2f(y, x).to_degrees();
    if az < 0.0 {
        az += 360.0;
    }
    let h = (libm::floorf(az / (360.0 / FINE_W as f32)) as usize).min(FINE_W - 1);
    let bin_v = (FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) as f32 / FINE_H as f32;
    let v = (libm::floorf((el - FOV_EL_MIN_DEG as f32) / bin_v) as usize).min(FINE_H - 1);
    Some((h * FINE_H + v, d))
}

/// Naive raycast: nearest per partition with the naive binning, then the height filter.
pub fn naive_raycast(points: &[[f32; 3]], grid: &mut FineGrid) {
    let mut best = [(D_MAX_M, 0.0f32); FINE_LEN];
    for p in points {
        if let Some((c, d)) = naive_classify(*p) {
            if d < best[c].0 {
                best[c] = (d, p[2]);
            }
        }
    }
    for (i, (d, z)) in best.iter().enumerate() {
        grid.0[i / FINE_H][i % FINE_H] =
            if (HEIGHT_LO_M..=HEIGHT_HI_M).contains(z) { *d } else { D_MAX_M };
    }
}

/// Naive min-pool: scatter every fine cell into its coarse cell.
pub fn naive_min_pool(fine: &FineGrid, out: &mut [f32; MAP_W * MAP_H]) {
    out.fill(D_MAX_M);
    for i in 0..FINE_LEN {
        let (h, v) = (i / FINE_H, i % FINE_H);
        let o = &mut out[(h / POOL) * MAP_H + v / POOL];
        *o = o.min(fine.0[h][v]);
    }
    for o in out.iter_mut() {
        *o = (D_MAX_M - *o) / D_MAX_M;
    }
}

/// Naive bilinear resize (align_corners=False): source coordinates recomputed in f64 for
/// every output pixel.
pub fn naive_resize(src: &[[f32; FINE_H]; FINE_W], dst: &mut [[f32; FRAME_H]; FRAME_W]) {
    let coord = |d: usize, n_in: usize, n_out: usize| {
        let s = ((n_in as f64 / n_out as f64) * (d as f64 + 0.5) - 0.5).max(0.0);
        let i0 = (s.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        (i0, i1, s - i0 as f64)
    };
    for (ow, col) in dst.iter_mut().enumerate() {
        for (oh, o) in col.iter_mut().enumerate() {
            let (a0, a1, la) = coord(ow, FINE_W, FRAME_W);
            let (b0, b1, lb) = coord(oh, FINE_H, FRAME_H);
            let g = |a: usize, b: usize| src[a][b] as f64;
            *o = ((1.0 - la) * ((1.0 - lb) * g(a0, b0) + lb * g(a0, b1))
                + la * ((1.0 - lb) * g(a1, b0) + lb * g(a1, b1))) as f32;
        }
    }
}

/// The naive whole-tick baseline: every raw point of the window, in world coordinates, is
/// raycast again from the current position each tick.
pub struct NaiveWindow {
    points: Vec<(i64, [f32; 3])>,
    window_us: i64,
    /// The last grid.
    pub grid: FineGrid,
    rel: Vec<[f32; 3]>,
}

impl NaiveWindow {
    /// With room for `capacity` points (allocated once here).
    pub fn new(window_ms: u32, capacity: usize) -> Self {
        NaiveWindow {
            points: Vec::with_capacity(capacity),
            window_us: window_ms as i64 * 1000,
            grid: FineGrid::EMPTY,
            rel: Vec::with_capacity(capacity),
        }
    }

    /// One tick: append the new batches' world points, forget old ones, raycast them all.
    pub fn tick(&mut self, now_us: i64, pos: [f32; 3], batches: &[(i64, Pose, &[[f32; 3]])]) {
        for (t, pose, pts) in batches {
            let q = pose.attitude;
            let (w, x, y, z) = (q.w, q.x, q.y, q.z);
            let r = [
                [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
                [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
                [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
            ];
            for p in pts.iter() {
                let mut o = [0.0f32; 3];
                for (k, row) in r.iter().enumerate() {
                    o[k] = row[0] * p[0] + row[1] * p[1] + row[2] * p[2] + pose.position_m[k];
                }
                self.points.push((*t, o));
            }
        }
        let lo = now_us - self.window_us;
        self.points.retain(|(t, _)| *t > lo);
        self.rel.clear();
        self.rel
            .extend(self.points.iter().map(|(_, p)| [p[0] - pos[0], p[1] - pos[1], p[2] - pos[2]]));
        naive_raycast(&self.rel, &mut self.grid);
    }
}
