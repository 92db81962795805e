//! Arbitrary bytes as a policy model file: parsing and loading never panic, and a file that
//! loads gives finite weights.
#![no_main]

use libfuzzer_sys::fuzz_target;
use p2m_core::model::ModelView;
use p2m_core::nn::PolicyWeights;

fuzz_target!(|data: &[u8]| {
    if let Ok(view) = ModelView::parse(data) {
        for i in 0..view.len() {
            let _ = view.entry(i);
        }
        let mut w = Box::new(PolicyWeights::ZERO);
        if w.load(&view).is_ok() {
            assert!(w.tensors().iter().all(|(_, t)| t.iter().all(|v| v.is_finite())));
        }
    }
});
