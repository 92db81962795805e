//! Arbitrary bytes as a model file: parsing and loading (policy and int8 flow network) never
//! panic, a policy that loads has finite weights, and a flow network that loads has valid
//! multipliers and runs.
#![no_main]

use libfuzzer_sys::fuzz_target;
use p2m_core::flow::{FlowEstimator, RawFlow};
use p2m_core::image::GreyFrame;
use p2m_core::model::ModelView;
use p2m_core::nn::PolicyWeights;
use p2m_core::qflow::{QFlow, QFlowWeights};
use p2m_core::qnn::valid_multiplier;

fuzz_target!(|data: &[u8]| {
    if let Ok(view) = ModelView::parse(data) {
        for i in 0..view.len() {
            let _ = view.entry(i);
        }
        let mut w = Box::new(PolicyWeights::ZERO);
        if w.load(&view).is_ok() {
            assert!(w.tensors().iter().all(|(_, t)| t.iter().all(|v| v.is_finite())));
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
                net.estimate(&[&g, &g, &g], &[&g, &g, &g], &mut out);
                assert!(out.0.iter().flatten().flatten().all(|v| v.is_finite()));
            }
        }
    }
});
