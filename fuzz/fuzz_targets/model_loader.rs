//! Model files through parsing and loading (policy and int8 flow network): never a panic, a
//! policy that loads has finite weights, and a flow network that loads has valid
//! multipliers and runs.
//!
//! Arbitrary bytes rarely get past the header (a valid file is 9 KB or 655 KB, and the
//! checksum covers every byte after the header), so most inputs are edits of a shipped
//! model file instead. The first byte chooses:
//!
//! * `% 4 == 0`: the rest of the input is the file;
//! * `% 4 == 1` or `2`: `models/paper/policy.p2mm` or `models/flow.p2mm`, edited. Then come
//!   5-byte edits `(position u32 LE, value u8)`: a position with the top bit clear lands in
//!   the header and tensor table (most checks are there), one with it set anywhere in the
//!   file. Bit 2 of the first byte truncates the file to `len * byte1 / 256`. (The core
//!   does not check the checksum under the fuzzer, `cfg(fuzzing)`, so the edits reach the
//!   checks after it.)
//! * `% 4 == 3`: like 2, on the flow file's copy with its tensor table entries shuffled by
//!   the edits' values (a table in another order must load the same or be refused).
//!
//! For 2 and 3, bit 3 of the first byte takes the range-flow network
//! (`models/flow-range.p2mm`, three outputs) instead of the paper-form one; a network that
//! loads writes zero change of range exactly when it has two outputs. For 1 it takes a
//! range-flow policy (`fixtures/policy-range/policy.p2mm`, 4 input channels); a policy
//! that loads has as many conv1 weights as its layout's channels need.
#![no_main]

use libfuzzer_sys::fuzz_target;
use p2m_core::flow::{FlowEstimator, RawFlow};
use p2m_core::image::GreyFrame;
use p2m_core::model::{ModelView, ENTRY_LEN, HEADER_LEN};
use p2m_core::nn::{PolicyWeights, C1, KH, KW};
use p2m_core::qflow::{QFlow, QFlowWeights};
use p2m_core::qnn::valid_multiplier;

static POLICY: &[u8] = include_bytes!("../../models/paper/policy.p2mm");
static POLICY_RANGE: &[u8] = include_bytes!("../../fixtures/policy-range/policy.p2mm");
static FLOW: &[u8] = include_bytes!("../../models/flow.p2mm");
static FLOW_RANGE: &[u8] = include_bytes!("../../models/flow-range.p2mm");

/// The shipped file `base`, edited as the input says.
fn edited(base: &[u8], mode: u8, data: &[u8], shuffle: bool) -> Vec<u8> {
    let mut f = base.to_vec();
    let n = usize::from(u16::from_le_bytes([f[12], f[13]])).min(64);
    let table_end = HEADER_LEN + n * ENTRY_LEN;
    let (trunc, edits) = match data.split_first() {
        Some((t, e)) => (*t, e),
        None => (0, data),
    };
    for e in edits.chunks_exact(5) {
        let pos = u32::from_le_bytes([e[0], e[1], e[2], e[3]]);
        if shuffle {
            // Swap two table entries.
            let (a, b) = ((pos as usize) % n.max(1), usize::from(e[4]) % n.max(1));
            if a != b {
                let (lo, hi) = (a.min(b), a.max(b));
                let (x, y) = f.split_at_mut(HEADER_LEN + hi * ENTRY_LEN);
                x[HEADER_LEN + lo * ENTRY_LEN..][..ENTRY_LEN].swap_with_slice(&mut y[..ENTRY_LEN]);
            }
            continue;
        }
        let at = if pos & 0x8000_0000 == 0 {
            (pos as usize) % table_end
        } else {
            (pos as usize & 0x7fff_ffff) % f.len()
        };
        f[at] = e[4];
    }
    if mode & 4 != 0 {
        f.truncate(f.len() * usize::from(trunc) / 256);
    }
    f
}

fn check(data: &[u8]) {
    if let Ok(view) = ModelView::parse(data) {
        for i in 0..view.len() {
            let _ = view.entry(i);
        }
        let mut w = Box::new(PolicyWeights::ZERO);
        if w.load(&view).is_ok() {
            assert!(w.tensors().iter().all(|(_, t)| t.iter().all(|v| v.is_finite())));
            assert_eq!(w.tensors()[0].1.len(), C1 * w.layout().channels() * KW * KH);
        }
        let mut q = Box::new(QFlowWeights::ZERO);
        if q.load(&view).is_ok() {
            assert!(q
                .e1
                .m0
                .iter()
                .zip(q.e1.shift)
                .all(|(m, s)| valid_multiplier(*m, i32::from(s))));
            let mut net = Box::new(QFlow::ZERO);
            if net.load(data).is_ok() {
                let g = GreyFrame([[128; 16]; 96]);
                let mut out = RawFlow::ZERO;
                out.0[2] = [[1.0; 6]; 36];
                net.estimate(&[&g, &g, &g], &[&g, &g, &g], &mut out);
                assert!(out.0.iter().flatten().flatten().all(|v| v.is_finite()));
                if !net.weights().range_flow {
                    assert!(out.0[2].iter().flatten().all(|&v| v == 0.0));
                }
            }
        }
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let flow = if mode & 8 != 0 { FLOW_RANGE } else { FLOW };
    let policy = if mode & 8 != 0 { POLICY_RANGE } else { POLICY };
    match mode % 4 {
        0 => check(rest),
        1 => check(&edited(policy, mode, rest, false)),
        2 => check(&edited(flow, mode, rest, false)),
        _ => check(&edited(flow, mode, rest, true)),
    }
});
