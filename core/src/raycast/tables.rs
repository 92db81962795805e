//! The binning tables, built and proved at compile time (see the module docs of
//! [`raycast`](super)).

use crate::dims::*;

pub(super) const PI: f64 = core::f64::consts::PI;
pub(super) const DEG: f64 = PI / 180.0;

/// sin(x) for |x| <= pi/2 by its Taylor series (terms shrink below 1e-30 well before the
/// last one), evaluated at compile time.
pub(super) const fn sin_c(x: f64) -> f64 {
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
pub(super) const fn cos_c(x: f64) -> f64 {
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

pub(super) const fn tan_c(x: f64) -> f64 {
    sin_c(x) / cos_c(x)
}

/// Azimuth bin width, radians.
pub(super) const AZ_BIN: f64 = 2.0 * PI / FINE_W as f64;
/// Boundaries inside a half quadrant (0..=45 deg) plus one beyond.
pub(super) const AZ_BOUNDS: usize = QUAD_BINS / 2 + 2;

pub(super) const fn az_cos_table() -> [f64; AZ_BOUNDS] {
    let mut t = [0.0; AZ_BOUNDS];
    let mut m = 0;
    while m < AZ_BOUNDS {
        t[m] = cos_c(m as f64 * AZ_BIN);
        m += 1;
    }
    t
}
pub(super) const fn az_sin_table() -> [f64; AZ_BOUNDS] {
    let mut t = [0.0; AZ_BOUNDS];
    let mut m = 0;
    while m < AZ_BOUNDS {
        t[m] = sin_c(m as f64 * AZ_BIN);
        m += 1;
    }
    t
}
pub(super) static AZ_COS: [f64; AZ_BOUNDS] = az_cos_table();
pub(super) static AZ_SIN: [f64; AZ_BOUNDS] = az_sin_table();

/// Cells of the azimuth lookup over `t = small / large` in `[0, 1]`.
pub(super) const AZ_LUT_N: usize = 256;

pub(super) const fn az_lut() -> [u8; AZ_LUT_N] {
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
pub(super) static AZ_LUT: [u8; AZ_LUT_N] = az_lut();

/// Elevation bin width, radians.
pub(super) const EL_BIN: f64 = (FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) * DEG / FINE_H as f64;
/// Elevation of boundary `k` (may be outside 0..=FINE_H for the virtual neighbours).
pub(super) const fn el_bound(k: i32) -> f64 {
    FOV_EL_MIN_DEG * DEG + k as f64 * EL_BIN
}
/// Signed squared tangent, the elevation key: monotone in the angle on (-90, 90) deg.
pub(super) const fn ssq_tan(a: f64) -> f64 {
    let t = tan_c(a);
    if t < 0.0 {
        -t * t
    } else {
        t * t
    }
}
pub(super) const EL_BOUNDS: usize = FINE_H + 1;
pub(super) const fn el_t2_table() -> [f64; EL_BOUNDS] {
    let mut t = [0.0; EL_BOUNDS];
    let mut k = 0;
    while k < EL_BOUNDS {
        let tk = tan_c(el_bound(k as i32));
        t[k] = tk * tk;
        k += 1;
    }
    t
}
pub(super) const fn el_pos_table() -> [bool; EL_BOUNDS] {
    let mut t = [false; EL_BOUNDS];
    let mut k = 0;
    while k < EL_BOUNDS {
        t[k] = el_bound(k as i32) >= 0.0;
        k += 1;
    }
    t
}
pub(super) static EL_T2: [f64; EL_BOUNDS] = el_t2_table();
pub(super) static EL_POS: [bool; EL_BOUNDS] = el_pos_table();

/// Elevation key range covered by the table: half a degree beyond the field of view, so a
/// key outside it is out of view whatever its rounding.
pub(super) const EL_KEY_LO: f64 = -(7.5 * DEG);
pub(super) const EL_KEY_HI: f64 = 52.5 * DEG;
pub(super) const EL_LUT_N: usize = 8192;
pub(super) const EL_S_LO: f64 = ssq_tan(EL_KEY_LO);
pub(super) const EL_S_HI: f64 = ssq_tan(EL_KEY_HI);
pub(super) const EL_S_LO_F32: f32 = EL_S_LO as f32;
pub(super) const EL_S_HI_F32: f32 = EL_S_HI as f32;
pub(super) const EL_LUT_SCALE_F32: f32 = (EL_LUT_N as f64 / (EL_S_HI - EL_S_LO)) as f32;

pub(super) const fn el_lut() -> [u8; EL_LUT_N] {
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
pub(super) static EL_LUT: [u8; EL_LUT_N] = el_lut();
