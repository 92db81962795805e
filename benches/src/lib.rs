//! Naive baselines for the benches.
