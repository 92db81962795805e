//! Fixed-shape images: the fine distance grid, the distance map, flow frames, and the
//! bilinear resize with PyTorch `align_corners=False` semantics.
//!
//! Every image is stored azimuth-major, `[w][h]`, as the reference's `(C, W, H)` tensors:
//! the first index runs over azimuth, the second over elevation.

use crate::dims::*;

/// Fine-grid distances, metres: `[azimuth 108][elevation 18]`, `d_max` where empty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FineGrid(pub [[f32; FINE_H]; FINE_W]);

impl FineGrid {
    /// A grid with nothing in range.
    pub const EMPTY: FineGrid = FineGrid([[D_MAX_M; FINE_H]; FINE_W]);
}

/// Distance map, channel 0 of the policy input: `(d_max - d_min) / d_max` over each 3 x 3
/// block, `[azimuth 36][elevation 6]`, in `[0, 1]` (1 = touching).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DistanceMap(pub [[f32; MAP_H]; MAP_W]);

impl DistanceMap {
    /// Nothing in range.
    pub const EMPTY: DistanceMap = DistanceMap([[0.0; MAP_H]; MAP_W]);

    /// Min-pools a fine grid (3 x 3 blocks) and maps distances to `(d_max - d) / d_max`.
    #[inline(always)]
    pub fn from_fine(fine: &FineGrid) -> Self {
        let mut out = [[0.0f32; MAP_H]; MAP_W];
        for (i, col) in out.iter_mut().enumerate() {
            for (j, o) in col.iter_mut().enumerate() {
                let mut m = D_MAX_M;
                for fh in &fine.0[i * POOL..i * POOL + POOL] {
                    for &d in &fh[j * POOL..j * POOL + POOL] {
                        m = if d < m { d } else { m };
                    }
                }
                *o = (D_MAX_M - m) / D_MAX_M;
            }
        }
        DistanceMap(out)
    }
}

/// A grey flow frame before quantisation: `(d_max - d) / d_max * 255` on the fine grid,
/// resized to `[azimuth 96][elevation 16]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlowFrame(pub [[f32; FRAME_H]; FRAME_W]);

impl FlowFrame {
    /// An all-empty frame.
    pub const EMPTY: FlowFrame = FlowFrame([[0.0; FRAME_H]; FRAME_W]);

    /// Grey values of a fine grid, resized bilinearly (`align_corners=False`).
    #[inline(always)]
    pub fn from_fine(fine: &FineGrid) -> Self {
        let mut grey = [[0.0f32; FINE_H]; FINE_W];
        for (g, d) in grey.iter_mut().zip(fine.0.iter()) {
            for (gv, dv) in g.iter_mut().zip(d.iter()) {
                *gv = (D_MAX_M - *dv) / D_MAX_M * GREY_SCALE;
            }
        }
        let mut out = FlowFrame::EMPTY;
        FINE_TO_FRAME.apply(&grey, &mut out.0);
        out
    }

    /// Rounds to the nearest integer grey level (ties away from zero), clamped to `0..=255`.
    pub fn quantise(&self) -> GreyFrame {
        let mut out = GreyFrame::EMPTY;
        for (o, s) in out.0.iter_mut().zip(self.0.iter()) {
            for (ov, sv) in o.iter_mut().zip(s.iter()) {
                // `as u8` saturates and maps NaN to 0.
                *ov = (*sv + 0.5) as u8;
            }
        }
        out
    }
}

/// A quantised grey frame, as queued for the flow estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GreyFrame(pub [[u8; FRAME_H]; FRAME_W]);

impl GreyFrame {
    /// All zeros (nothing in range).
    pub const EMPTY: GreyFrame = GreyFrame([[0; FRAME_H]; FRAME_W]);
}

/// One axis of a bilinear resize: for each output index the two source indices and weights.
#[derive(Debug, Clone, Copy)]
pub struct Axis<const OUT: usize> {
    i0: [u16; OUT],
    i1: [u16; OUT],
    l0: [f32; OUT],
    l1: [f32; OUT],
}

impl<const OUT: usize> Axis<OUT> {
    /// PyTorch's `align_corners=False` source coordinates, in f32 as PyTorch computes them:
    /// `src = scale * (dst + 0.5) - 0.5` with `scale = in / out`, clamped at 0; the upper
    /// neighbour is clamped to the last input index.
    pub const fn new(input: usize) -> Self {
        assert!(input > 0 && OUT > 0 && input <= u16::MAX as usize);
        let scale = input as f32 / OUT as f32;
        let mut a = Axis { i0: [0; OUT], i1: [0; OUT], l0: [0.0; OUT], l1: [0.0; OUT] };
        let mut d = 0;
        while d < OUT {
            let mut src = scale * (d as f32 + 0.5) - 0.5;
            if src < 0.0 {
                src = 0.0;
            }
            let mut i0 = src as usize;
            if i0 > input - 1 {
                i0 = input - 1;
            }
            let mut l1 = src - i0 as f32;
            if l1 < 0.0 {
                l1 = 0.0;
            }
            if l1 > 1.0 {
                l1 = 1.0;
            }
            let i1 = if i0 < input - 1 { i0 + 1 } else { i0 };
            a.i0[d] = i0 as u16;
            a.i1[d] = i1 as u16;
            a.l0[d] = 1.0 - l1;
            a.l1[d] = l1;
            d += 1;
        }
        a
    }
}

/// A 2-D bilinear resize `[IW][IH] -> [OW][OH]`, coefficients computed once (at compile time
/// for the pipeline's shapes).
#[derive(Debug, Clone, Copy)]
pub struct Resize<const IW: usize, const IH: usize, const OW: usize, const OH: usize> {
    w: Axis<OW>,
    h: Axis<OH>,
}

impl<const IW: usize, const IH: usize, const OW: usize, const OH: usize> Resize<IW, IH, OW, OH> {
    /// Coefficients for this shape.
    pub const fn new() -> Self {
        Resize { w: Axis::new(IW), h: Axis::new(IH) }
    }

    /// Resizes `src` into `dst`: `l0w (l0h a + l1h b) + l1w (l0h c + l1h d)`.
    #[inline(always)]
    pub fn apply(&self, src: &[[f32; IH]; IW], dst: &mut [[f32; OH]; OW]) {
        for (ow, out_col) in dst.iter_mut().enumerate() {
            let c0 = &src[self.w.i0[ow] as usize];
            let c1 = &src[self.w.i1[ow] as usize];
            let (lw0, lw1) = (self.w.l0[ow], self.w.l1[ow]);
            for (oh, o) in out_col.iter_mut().enumerate() {
                let (a, b) = (self.h.i0[oh] as usize, self.h.i1[oh] as usize);
                let (lh0, lh1) = (self.h.l0[oh], self.h.l1[oh]);
                *o = lw0 * (lh0 * c0[a] + lh1 * c0[b]) + lw1 * (lh0 * c1[a] + lh1 * c1[b]);
            }
        }
    }
}

impl<const IW: usize, const IH: usize, const OW: usize, const OH: usize> Default
    for Resize<IW, IH, OW, OH>
{
    fn default() -> Self {
        Self::new()
    }
}

/// Fine grid (108 x 18) to flow frame (96 x 16).
pub static FINE_TO_FRAME: Resize<FINE_W, FINE_H, FRAME_W, FRAME_H> = Resize::new();
/// Flow frame (96 x 16) to distance-map shape (36 x 6), for flows.
pub static FRAME_TO_MAP: Resize<FRAME_W, FRAME_H, MAP_W, MAP_H> = Resize::new();

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pool_takes_block_minimum() {
        let mut g = FineGrid::EMPTY;
        g.0[4][7] = 2.5; // block (1, 2)
        g.0[5][8] = 5.0;
        let m = DistanceMap::from_fine(&g);
        assert_eq!(m.0[1][2], (10.0 - 2.5) / 10.0);
        assert_eq!(m.0[0][0], 0.0);
    }

    #[test]
    fn resize_of_constant_is_constant_and_axis_matches_torch() {
        let src = [[3.0f32; FINE_H]; FINE_W];
        let mut dst = [[0.0f32; FRAME_H]; FRAME_W];
        FINE_TO_FRAME.apply(&src, &mut dst);
        assert!(dst.iter().flatten().all(|v| (*v - 3.0).abs() < 1e-6));
        // torch: scale 1.125, dst 0 -> src 0.0625; dst 95 -> 106.9375 (i0 106, l1 0.9375)
        let a: Axis<96> = Axis::new(108);
        assert_eq!((a.i0[0], a.i1[0], a.l1[0]), (0, 1, 0.0625));
        assert_eq!((a.i0[95], a.i1[95], a.l1[95]), (106, 107, 0.9375));
        let b: Axis<36> = Axis::new(96);
        // scale 8/3: dst 0 -> 0.8333; dst 35 -> 94.1667
        assert_eq!(b.i0[0], 0);
        assert!((b.l1[0] - 0.833_333_3).abs() < 1e-6);
        assert_eq!((b.i0[35], b.i1[35]), (94, 95));
    }

    #[test]
    fn quantise_rounds_and_saturates() {
        let mut f = FlowFrame::EMPTY;
        f.0[0][0] = 254.5;
        f.0[0][1] = 1.49;
        f.0[0][2] = f32::NAN;
        f.0[0][3] = 300.0;
        let q = f.quantise();
        assert_eq!(&q.0[0][..4], &[255, 1, 0, 255]);
    }
}
