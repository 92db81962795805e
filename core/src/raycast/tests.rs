//! The exact rule against an f64 reference, the fast path against the exact rule.

use super::chunk::{atan01, rsqrt};
use super::nearest::sqrt_to_f32;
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
    let drops = raycast(&[[5.0, 0.1, 0.0], [0.5, 0.01, -0.0], [2.0, 0.04, -0.01]], &mut n, &mut g);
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
