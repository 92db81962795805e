//! The channel-quad layout of the byte-quad families (AVX-512 VNNI's `quads.rs`, aarch64's
//! `sdot.rs`): a map as planes of channel quads, `[quad][row][column][4]` bytes (int8 bit
//! patterns, or the frames' bytes), rows along elevation. The families differ in their
//! vectors and in which maps they offset by 128; the shapes are these.

use super::{CORR, DEC, ENC, QH, QW, R_AZ, R_EL};
use crate::dims::{FRAME_H, FRAME_W, STACK};
use crate::qpair::phase_index;

/// One plane of channel quads: `R` rows by `C` columns.
pub type Quads<const R: usize, const C: usize> = [[[u8; 4]; C]; R];

/// Quads of the encoder's maps.
pub const EQ: usize = ENC.div_ceil(4);
/// Quads of the decoder's maps.
pub const DQ: usize = DEC.div_ceil(4);
/// Quads of the correlation.
pub const CQ: usize = CORR.div_ceil(4);
/// Quads of d1's input: the correlation's, then image0's features.
pub const D1Q: usize = CQ + EQ;
/// Rows and columns of the stride-2 layer's phase planes.
pub const PR: usize = (FRAME_H + 2) / 2;
/// See [`PR`].
pub const PC: usize = (FRAME_W + 2) / 2;
/// Rows and columns of image1's features padded by the correlation's radii.
pub const FR: usize = QH + 2 * R_EL;
/// See [`FR`].
pub const FC: usize = QW + 2 * R_AZ;

const _: () = assert!(PR == QH + 1 && PC == QW + 1);

/// A map padded by one cell each side.
pub type Padded = Quads<{ QH + 2 }, { QW + 2 }>;

/// Encoded features as the cache keeps them: channel quads, int8 bit patterns.
pub type Features = [Quads<QH, QW>; EQ];

/// The padded frame stack's four phases for the stride-2 layer: padded column pa = a + 1
/// (circular), row pe = e + 1 (the padding rows are never written: they keep what the
/// family put there); frame c is byte c of the quad, its byte xor `flip` (0x80 reads an
/// unsigned byte as the signed byte 128 less).
#[inline(always)]
pub fn fill_phases(
    stack: &[[[u8; FRAME_H]; FRAME_W]; STACK],
    phases: &mut [Quads<PR, PC>; 4],
    flip: u8,
) {
    for (c, frame) in stack.iter().enumerate() {
        for pa in 0..FRAME_W + 2 {
            let col = &frame[(pa + FRAME_W - 1) % FRAME_W];
            for (e, &x) in col.iter().enumerate() {
                let pe = e + 1;
                if let Some(cell) =
                    phases[phase_index(pa, pe)].get_mut(pe / 2).and_then(|r| r.get_mut(pa / 2))
                {
                    cell[c] = x ^ flip;
                }
            }
        }
    }
}

/// image1's features padded by the correlation's radii into `f1p`: padded column pa holds
/// azimuth (pa - R_AZ) mod QW, in three runs; rows `R_EL..R_EL + QH` (the padding rows
/// stay zero).
#[inline(always)]
pub fn pad_features(f1: &Features, f1p: &mut [Quads<FR, FC>; EQ]) {
    for (p, f) in f1p.iter_mut().zip(f1) {
        for (row, src) in p[R_EL..].iter_mut().zip(f) {
            row[..R_AZ].copy_from_slice(&src[QW - R_AZ..]);
            row[R_AZ..R_AZ + QW].copy_from_slice(src);
            row[R_AZ + QW..].copy_from_slice(&src[..R_AZ]);
        }
    }
}

/// Reference-layout features (`[channel][azimuth][elevation]`) as the cache keeps them.
#[cfg(test)]
pub fn features_from(f: &[[[i8; QH]; QW]; ENC]) -> Features {
    let mut out: Features = [[[[0; 4]; QW]; QH]; EQ];
    for (c, fc) in f.iter().enumerate() {
        for (a, col) in fc.iter().enumerate() {
            for (e, &x) in col.iter().enumerate() {
                out[c / 4][e][a][c % 4] = x as u8;
            }
        }
    }
    out
}
