//! p2m's float backends through tract-onnx, the peers the core's own kernels are measured
//! and checked against:
//!
//! * [`policy`]: the policy as ONNX both ways (export at opset 17, import of the released
//!   architecture matched by graph structure) and [`policy::TractPolicy`], the
//!   `--backend onnx` path;
//! * [`flow`]: the flow network's float twin as ONNX ([`flow::export_flow`]) and
//!   [`flow::TractFlow`], any model with NeuFlow's contract as a flow-stage estimator.
//!
//! The shell's commands, the trainer (which exports what it trains), the benches and the
//! tests use these same functions.

mod graph;

pub mod flow;
pub mod policy;
