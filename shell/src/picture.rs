//! Pictures of the stages for people: the fine grid, the distance map and the flow frame as
//! one PNG, azimuth left to right (0 to 360 degrees), elevation bottom to top.

use std::path::Path;

/// A colour map from 0 (far, dark blue) to 1 (touching, yellow), after viridis' end points.
fn colour(t: f32) -> [u8; 3] {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let stops = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let x = t * (stops.len() - 1) as f32;
    let i = (x as usize).min(stops.len() - 2);
    let f = x - i as f32;
    let mut out = [0u8; 3];
    for c in 0..3 {
        out[c] = (stops[i][c] * (1.0 - f) + stops[i + 1][c] * f).round() as u8;
    }
    out
}

/// One panel: `values[w][h]` in [0, 1], each cell `sw` x `sh` pixels.
struct Panel<'a> {
    w: usize,
    h: usize,
    sw: usize,
    sh: usize,
    value: &'a dyn Fn(usize, usize) -> f32,
}

/// Writes the panels stacked vertically with a 4-pixel gap, all `width` pixels wide.
fn write_panels(path: &Path, width: usize, panels: &[Panel<'_>]) -> Result<(), String> {
    let gap = 4;
    let height: usize = panels.iter().map(|p| p.h * p.sh + gap).sum::<usize>() - gap;
    let mut img = vec![255u8; width * height * 3];
    let mut y0 = 0;
    for p in panels {
        for y in 0..p.h * p.sh {
            let v = p.h - 1 - y / p.sh; // elevation up
            for x in 0..(p.w * p.sw).min(width) {
                let c = colour((p.value)(x / p.sw, v));
                let o = ((y0 + y) * width + x) * 3;
                img[o..o + 3].copy_from_slice(&c);
            }
        }
        y0 += p.h * p.sh + gap;
    }
    let f = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), width as u32, height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(|e| format!("{}: {e}", path.display()))?;
    w.write_image_data(&img).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(())
}

/// The three geometry outputs: fine distances (as (d_max - d)/d_max), the distance map and
/// the flow frame (grey / 255).
pub fn geometry(
    path: &Path,
    fine: &p2m_core::FineGrid,
    map: &p2m_core::DistanceMap,
    frame: &p2m_core::FlowFrame,
) -> Result<(), String> {
    use p2m_core::dims::*;
    let f = |w: usize, h: usize| (D_MAX_M - fine.0[w][h]) / D_MAX_M;
    let m = |w: usize, h: usize| map.0[w][h];
    let g = |w: usize, h: usize| frame.0[w][h] / GREY_SCALE;
    write_panels(
        path,
        864,
        &[
            Panel { w: FINE_W, h: FINE_H, sw: 8, sh: 8, value: &f },
            Panel { w: MAP_W, h: MAP_H, sw: 24, sh: 24, value: &m },
            Panel { w: FRAME_W, h: FRAME_H, sw: 9, sh: 9, value: &g },
        ],
    )
}
