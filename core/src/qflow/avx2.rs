//! The network on the pair kernels with 256-bit AVX2 vectors ([`Avx2`]), for x86_64 CPUs
//! without AVX-512 VNNI: the layouts, packing and glue of `pairs.rs`, compiled for AVX2 by
//! the two entry points below, with tiles for AVX2's sixteen vector registers.

use super::pairs::{self, Features, Maps, Packed};
use super::{QFlowWeights, Stack, OUT_SLOTS, QH, QW};
use crate::qpair::avx2::Avx2;
use crate::qpair::V;

// Tiles: every sum of a tile in a register, with its input vectors and a weight, within
// AVX2's sixteen vector registers. Measured on a Zen 3 EPYC (2 vCPUs, cached tick of the
// shipped model, a timing loop, before the AVX2 requantisation), as (encoder channels,
// decoder channels, vectors; correlation displacements, vectors): (4, 4, 3; 4, 3) 106.8 us,
// (6, 4, 2; 4, 3) 105.6, (2, 4, 3; 4, 3) 107.4, (4, 4, 3; 2, 3) 107.0, (4, 4, 3; 4, 2) 107.7,
// (4, 4, 3; 2, 6) 109.6 (18 sums: spills), (4, 8, 2; 4, 3) 128.6, (4, 4, 3; 10, 1) 183.3.
// Within noise of each other but the last two: the tile is not what bounds this family.
// Later, with the AVX2 requantisation, `perf` showed (4, 4, 3; 4, 3)'s decoder loop
// spilling sums to the stack (12 sums, 3 inputs and a weight fill all sixteen registers),
// and on a Zen 5 EPYC (2 vCPUs, the family forced; a timing loop, the binaries in turn
// twice): (4, 4, 3; 4, 3) 76.0 and 75.4 us, (6, 4, 2; 4, 2) 64.3 and 63.5, (6, 4, 2; 4, 3)
// 68.2 and 68.6, (6, 2, 3; 4, 3) 67.1 and 65.5, (4, 2, 3; 4, 3) 67.9 and 67.9,
// (4, 4, 2; 4, 3) 68.2 and 67.5, (4, 4, 3; 2, 3) 71.4 and 70.7. So (6, 4, 2; 4, 2), which
// leaves registers to spare: as fast as the others on the Zen 3 by the figures above (not
// measured there itself), faster on the Zen 5.
/// Output channels per tile of the encoder's layers.
const ENC_CB: usize = 6;
/// Output channels per tile of d1 and d2.
const DEC_CB: usize = 4;
/// Vectors per tile of the convolutions.
const NV: usize = 2;
/// Columns per tile of the convolutions.
const TW: usize = NV * V;
/// Displacements per tile of the correlation.
const CORR_CB: usize = 4;
/// Vectors per tile of the correlation.
const CORR_NV: usize = 2;
/// Columns per tile of the correlation.
const CORR_TW: usize = CORR_NV * V;

#[target_feature(enable = "avx2,bmi1,bmi2,fma,lzcnt,movbe,f16c")]
fn encode_avx2(o: Avx2, w: &Packed, q: &QFlowWeights, p: &mut Maps, s: &Stack, f: &mut Features) {
    pairs::encode::<Avx2, ENC_CB, NV, TW>(o, w, q, p, s, f);
}

#[target_feature(enable = "avx2,bmi1,bmi2,fma,lzcnt,movbe,f16c")]
fn decode_avx2(
    o: Avx2,
    w: &Packed,
    q: &QFlowWeights,
    p: &mut Maps,
    f0: &Features,
    f1: &Features,
    acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
) {
    pairs::decode::<Avx2, DEC_CB, NV, TW, CORR_CB, CORR_NV, CORR_TW>(o, w, q, p, f0, f1, acc);
}

/// The encoder (the same integers as the reference kernels).
#[allow(unsafe_code)]
pub(super) fn encode(
    o: Avx2,
    w: &Packed,
    q: &QFlowWeights,
    p: &mut Maps,
    s: &Stack,
    f: &mut Features,
) {
    // SAFETY: a `#[target_feature]` function requires only that the CPU has the features;
    // `o` exists, so it has AVX2 (`Avx2::detect`).
    unsafe { encode_avx2(o, w, q, p, s, f) }
}

/// The decoder on two encodings: d3's accumulators into `acc`.
#[allow(unsafe_code)]
pub(super) fn decode(
    o: Avx2,
    w: &Packed,
    q: &QFlowWeights,
    p: &mut Maps,
    f0: &Features,
    f1: &Features,
    acc: &mut [[[i32; QH]; QW]; OUT_SLOTS],
) {
    // SAFETY: as in `encode`.
    unsafe { decode_avx2(o, w, q, p, f0, f1, acc) }
}
