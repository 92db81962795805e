//! Range flow: the change of range of the point each 36 x 6 cell shows, over the flow
//! stage's pair (`image0`'s middle frame to `image1`'s, [`FLOW_GAP`] ticks = 0.5 s), the
//! motion along the line of sight that the 2-D displacement does not carry. Positive when
//! the point recedes, negative when it nears.
//!
//! The frames already hold it: grey is range, `(d_max - d) / d_max * 255`, so a point's
//! range in both frames is in the data the flow stage sees. [`range_change_along`] is the
//! no-learning baseline of the range-flow constraint: the range in `image1` at the cell
//! displaced by an estimated 2-D flow, minus the range in `image0` at the cell. It is only
//! as good as the flow, and wrong where the cell's point changes between the frames
//! (silhouettes, occlusions); a network trained on the exact change can do better.
//!
//! Integer arithmetic up to one division by 255 per cell: the same bits on every target.

use crate::dims::{D_MAX_M, FLOW_GAP, FRAME_H, FRAME_W, MAP_H, MAP_W, TICK_US};
use crate::flow::{FrameStack, RawFlow};
use crate::image::GreyFrame;

/// The pair's spacing, s (queue frames 1 and 26).
pub const PAIR_S: f32 = (FLOW_GAP as i64 * TICK_US) as f32 * 1e-6;

/// Change of range per cell over the pair, m, `[azimuth 36][elevation 6]`; positive:
/// receding.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeChange(pub [[f32; MAP_H]; MAP_W]);

impl RangeChange {
    /// No change.
    pub const ZERO: RangeChange = RangeChange([[0.0; MAP_H]; MAP_W]);
}

/// The range a grey level encodes, m (grey 0: nothing within `d_max`).
pub fn range_of_grey(g: u8) -> f32 {
    D_MAX_M * (255 - u16::from(g)) as f32 / 255.0
}

/// Largest displacement followed, pixels (the flow network's correlation reaches 16 along
/// azimuth; anything larger is not a displacement this stage can see).
pub const MAX_SHIFT_PX: f32 = 48.0;

// A 36 x 6 cell covers 8/3 frame pixels along both axes.
const _: () = assert!(FRAME_W * MAP_H == FRAME_H * MAP_W && FRAME_W * 3 == MAP_W * 8);

/// The frame pixels cell `i` (of `cells`) covers along an axis of `pixels`: `[lo, hi)`.
const fn window(i: usize, cells: usize, pixels: usize) -> (usize, usize) {
    (i * pixels / cells, ((i + 1) * pixels).div_ceil(cells))
}

/// The nearest point (largest grey) of `f` in the window of cell `(i, j)`; 0 when the
/// window holds no return.
fn nearest_grey(f: &GreyFrame, i: usize, j: usize) -> u8 {
    let (x0, x1) = window(i, MAP_W, FRAME_W);
    let (y0, y1) = window(j, MAP_H, FRAME_H);
    let mut g = 0u8;
    for col in &f.0[x0..x1] {
        for v in &col[y0..y1] {
            g = g.max(*v);
        }
    }
    g
}

/// The return of `f` nearest in grey (range) to `g0` in the window of cell `(i, j)` shifted
/// by `dx`, `dy` and widened by a pixel each way (the first on a tie); 0 when it holds no
/// return.
fn matched_grey(f: &GreyFrame, i: usize, j: usize, dx: i32, dy: i32, g0: u8) -> u8 {
    let (x0, x1) = window(i, MAP_W, FRAME_W);
    let (y0, y1) = window(j, MAP_H, FRAME_H);
    let mut best = (u16::MAX, 0u8);
    for x in x0 as i32 - 1..x1 as i32 + 1 {
        let xs = (x + dx).rem_euclid(FRAME_W as i32) as usize;
        for y in y0 as i32 - 1..y1 as i32 + 1 {
            let ys = y + dy;
            if (0..FRAME_H as i32).contains(&ys) {
                let g = f.0[xs % FRAME_W][ys as usize % FRAME_H];
                let d = (i16::from(g) - i16::from(g0)).unsigned_abs();
                if g > 0 && d < best.0 {
                    best = (d, g);
                }
            }
        }
    }
    best.1
}

/// A flow component as a whole-pixel shift: rounded, non-finite as 0, at most
/// [`MAX_SHIFT_PX`].
fn shift(v: f32) -> i32 {
    if v.is_finite() {
        libm::roundf(v.clamp(-MAX_SHIFT_PX, MAX_SHIFT_PX)) as i32
    } else {
        0
    }
}

/// The baseline: per cell, the range the cell shows in `image0`'s middle frame (its
/// window's nearest return, as the distance map's min-pool shows it), followed into
/// `image1`'s middle frame along `flow` (96 x 16-frame pixels, channel 0 elevation, 1
/// azimuth, as the estimators return it): of the returns in the displaced window, widened
/// by a pixel each way, the one nearest in range to it; the change is that one's range
/// minus the cell's. Matching by range keeps a flow that is a pixel off from landing on the
/// background (the window's nearest return instead measured 3.5 against 2.6 m/s rms on
/// t1-13d13s's movers). A cell whose window is empty in either frame (no return, or
/// displaced out of view) reads 0: an empty cell must not look like a point that receded
/// to `d_max`.
pub fn range_change_along(
    image0: &FrameStack<'_>,
    image1: &FrameStack<'_>,
    flow: &RawFlow,
    out: &mut RangeChange,
) {
    let (f0, f1) = (image0[1], image1[1]);
    for i in 0..MAP_W {
        for j in 0..MAP_H {
            let g0 = nearest_grey(f0, i, j);
            let g1 = matched_grey(f1, i, j, shift(flow.0[1][i][j]), shift(flow.0[0][i][j]), g0);
            out.0[i][j] = if g0 == 0 || g1 == 0 {
                0.0
            } else {
                D_MAX_M * (i32::from(g0) - i32::from(g1)) as f32 / 255.0
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame of one grey level in azimuth pixels `x0..x1`, every row.
    fn band(x0: usize, x1: usize, g: u8) -> GreyFrame {
        let mut f = GreyFrame([[0; FRAME_H]; FRAME_W]);
        for x in x0..x1 {
            f.0[x % FRAME_W] = [g; FRAME_H];
        }
        f
    }

    #[test]
    fn windows_tile_the_frame() {
        let mut covered = [0u32; FRAME_W];
        for i in 0..MAP_W {
            let (lo, hi) = window(i, MAP_W, FRAME_W);
            assert!(hi - lo == 3 || hi - lo == 4, "cell {i}: {lo}..{hi}");
            for c in &mut covered[lo..hi] {
                *c += 1;
            }
        }
        // Every pixel is in one or two cells' windows (neighbours share edge pixels).
        assert!(covered.iter().all(|&c| c == 1 || c == 2));
        assert_eq!(PAIR_S, 0.5);
    }

    #[test]
    fn a_receding_object_followed_by_its_flow_gives_its_change_of_range() {
        // At 4 m in pixels 20..30, then at 5 m and 3 pixels further along azimuth.
        let g = |d: f32| (255.0 * (D_MAX_M - d) / D_MAX_M).round() as u8;
        let (a, b) = (band(20, 30, g(4.0)), band(23, 33, g(5.0)));
        let (s0, s1) = ([&a, &a, &a], [&b, &b, &b]);
        let mut flow = RawFlow::ZERO;
        for i in 0..MAP_W {
            flow.0[1][i] = [3.0; MAP_H];
        }
        let mut out = RangeChange::ZERO;
        range_change_along(&s0, &s1, &flow, &mut out);
        // Cell 9 covers pixels 24..27: inside the object at both instants.
        let w = out.0[9][2];
        assert!((w - 1.0).abs() < 0.05, "{w}");
        // A cell that sees nothing at either instant reads 0, not d_max.
        assert_eq!(out.0[0][0], 0.0);
        // With no flow the window at the newer instant sees the object's edge: still the
        // object here, so the same change (the baseline is exact on a uniform surface).
        range_change_along(&s0, &s1, &RawFlow::ZERO, &mut out);
        assert!((out.0[9][2] - 1.0).abs() < 0.05);
    }

    #[test]
    fn the_followed_return_is_the_one_nearest_in_range_not_a_nearer_neighbour() {
        let g = |d: f32| (255.0 * (D_MAX_M - d) / D_MAX_M).round() as u8;
        // A surface at 6 m in pixels 20..30 recedes to 6.5 m; at the newer instant a nearer
        // column (3 m) stands just beside the window.
        let a = band(20, 30, g(6.0));
        let mut b = band(20, 30, g(6.5));
        b.0[27] = [g(3.0); FRAME_H];
        let mut out = RangeChange::ZERO;
        range_change_along(&[&a, &a, &a], &[&b, &b, &b], &RawFlow::ZERO, &mut out);
        // Cell 9 (pixels 24..27, widened to 23..28) holds both: the receding surface is
        // followed (+0.5 m), not the column (-3 m).
        let w = out.0[9][2];
        assert!((w - 0.5).abs() < 0.05, "{w}");
    }

    #[test]
    fn wraps_at_the_seam_and_survives_any_flow() {
        let g = 100u8;
        let (a, b) = (band(94, 96, g), band(0, 2, g + 20));
        let mut flow = RawFlow::ZERO;
        flow.0[1] = [[3.0; MAP_H]; MAP_W];
        let mut out = RangeChange::ZERO;
        range_change_along(&[&a, &a, &a], &[&b, &b, &b], &flow, &mut out);
        // Cell 35 (pixels 93..96) followed 3 pixels on lands on pixels 0..3: nearer by 20
        // grey levels.
        let want = -D_MAX_M * 20.0 / 255.0;
        assert!((out.0[35][0] - want).abs() < 1e-6, "{}", out.0[35][0]);
        for v in [f32::NAN, f32::INFINITY, -1e30, 1e30] {
            flow.0 = [[[v; MAP_H]; MAP_W]; crate::dims::FLOW_CHANNELS];
            range_change_along(&[&a, &a, &a], &[&b, &b, &b], &flow, &mut out);
            assert!(out.0.iter().flatten().all(|w| w.is_finite() && w.abs() <= D_MAX_M));
        }
    }
}
