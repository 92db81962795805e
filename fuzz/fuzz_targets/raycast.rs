//! Arbitrary points (NaN, infinities, huge values, all in one cell): the fast path agrees
//! with the exact rule on every point, and the grid stays within [0, d_max].
#![no_main]

use libfuzzer_sys::fuzz_target;
use p2m_core::raycast::{classify_chunk, classify_coded, raycast, Chunk, ChunkHits, Nearest};
use p2m_core::FineGrid;

fuzz_target!(|data: &[u8]| {
    let pts: Vec<[f32; 3]> = data
        .chunks_exact(12)
        .map(|c| {
            let f = |o: usize| f32::from_le_bytes([c[o], c[o + 1], c[o + 2], c[o + 3]]);
            [f(0), f(4), f(8)]
        })
        .collect();
    let mut chunk = Chunk::EMPTY;
    let mut out = ChunkHits::EMPTY;
    for part in pts.chunks(p2m_core::raycast::CHUNK) {
        chunk.n = 0;
        for p in part {
            chunk.push(*p);
        }
        classify_chunk(&chunk, &mut out);
        for (i, p) in part.iter().enumerate() {
            let (hit, code) = classify_coded(*p);
            assert_eq!((out.cell[i], out.code[i]), (hit.cell, code), "{p:?}");
        }
    }
    let mut n = Nearest::new();
    let mut g = FineGrid::EMPTY;
    raycast(&pts, &mut n, &mut g);
    assert!(g.0.iter().flatten().all(|d| (0.0..=10.0).contains(d)));
});
