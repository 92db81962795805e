//! Every kernel family of the int8 flow network against the reference kernels
//! ([`QFlow::run_reference`]), bit for bit, beyond the recorded fixtures: both fixture
//! models, and the same with weights at the int8 extremes, on frames of random bytes, of
//! blocks at 0 and 255 (the families that offset a map by 128 meet both ends), all 0 and
//! all 255.
//!
//! A plain `main` (`harness = false`), for the reason `fixtures.rs` gives: `.ci/cross` runs
//! it under qemu-aarch64 on a core with the dot-product instructions and on one without.

mod common;

use common::*;
use p2m_core::image::GreyFrame;
use p2m_core::model::ModelView;
use p2m_core::qflow::{Kernels, QFlow, QFlowWeights};

/// xorshift32.
fn rng(seed: u32) -> impl FnMut() -> u32 {
    let mut s = seed.wrapping_mul(2_654_435_761).max(1);
    move || {
        s ^= s << 13;
        s ^= s >> 17;
        s ^= s << 5;
        s
    }
}

/// Six frames (two stacks) of kind `kind`: 0 random bytes, 1 blocks of 0 and 255 with
/// random bytes between, 2 all 0, 3 all 255.
fn frames(kind: u32, seed: u32) -> Vec<GreyFrame> {
    let mut r = rng(seed + 17 * kind);
    (0..6)
        .map(|_| {
            let mut g = GreyFrame::EMPTY;
            for (i, v) in g.0.as_flattened_mut().iter_mut().enumerate() {
                *v = match kind {
                    0 => r() as u8,
                    1 => [0, 255, r() as u8][(i / 5 + r() as usize % 2) % 3],
                    2 => 0,
                    _ => 255,
                };
            }
            g
        })
        .collect()
}

/// `w` with its weights replaced by -128 and 127 (and a few random values), seeded.
fn extreme(w: &QFlowWeights, seed: u32) -> Box<QFlowWeights> {
    let mut w = Box::new(w.clone());
    let mut r = rng(seed);
    let mut pick = || [-128, 127, r() as i8][(r() % 3) as usize];
    let n = w.outputs();
    for v in w.e1_w.as_flattened_mut().as_flattened_mut().as_flattened_mut() {
        *v = pick();
    }
    for v in w.e2_w.as_flattened_mut().as_flattened_mut().as_flattened_mut() {
        *v = pick();
    }
    for v in w.e3_w.as_flattened_mut().as_flattened_mut().as_flattened_mut() {
        *v = pick();
    }
    for v in w.d1_wc.as_flattened_mut().iter_mut().chain(w.d1_wf.as_flattened_mut()) {
        *v = pick();
    }
    for v in w.d2_w.as_flattened_mut().as_flattened_mut().as_flattened_mut() {
        *v = pick();
    }
    for v in w.d3_w[..n].as_flattened_mut().as_flattened_mut().as_flattened_mut() {
        *v = pick();
    }
    w
}

fn file(w: &QFlowWeights) -> Vec<u8> {
    let mut buf = vec![0u8; QFlowWeights::FILE_LEN];
    let n = w.encode(&mut buf).expect("encodes");
    buf.truncate(n);
    buf
}

fn main() {
    declare_what_std_detects();
    let families: Vec<Kernels> = Kernels::ALL.into_iter().filter(|k| k.available()).collect();
    let (mut runs, mut active) = (0, 0);
    for (name, _, _) in FLOW_FIXTURES {
        let shipped = std::fs::read(flow_dir(name).join("model.p2mm")).expect("fixture model");
        let mut w = Box::new(QFlowWeights::ZERO);
        w.load(&ModelView::parse(&shipped).expect("parses")).expect("loads");
        let models = [("as recorded", shipped.clone()), ("extreme weights", file(&extreme(&w, 5)))];
        for (what, model) in &models {
            for kind in 0..4 {
                let f = frames(kind, 3);
                let (a, b) = ([&f[0], &f[1], &f[2]], [&f[3], &f[4], &f[5]]);
                let mut q = Box::new(QFlow::ZERO);
                q.select(Kernels::Portable).expect("portable");
                q.load(model).expect("loads");
                q.run_reference(&a, &b);
                let want = q.last_accumulators().to_vec();
                let flat = want.as_flattened().as_flattened();
                if flat.iter().any(|&x| x != flat[0]) {
                    active += 1;
                }
                for &k in &families {
                    q.select(k).expect("available");
                    q.run_uncached(&a, &b);
                    assert_eq!(
                        q.last_accumulators(),
                        want.as_slice(),
                        "{name}, {what}, frames {kind}, {k}"
                    );
                    runs += 1;
                }
            }
        }
    }
    // The random and block frames vary the accumulators for both models and weight sets.
    assert!(active >= 8, "only {active} of 16 cases vary");
    println!("families: {runs} runs bit for bit against the reference on the {families:?} kernels");
}
