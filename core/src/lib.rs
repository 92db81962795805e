//! # p2m-core: from LiDAR points to motion, with no heap
//!
//! `#![no_std]`, no `alloc`, no platform libm, no `unsafe` but the calls into the x86_64
//! flow kernels chosen at run time (`qflow::Kernels`: each behind a token that exists only
//! where CPUID reports the instructions). Every buffer
//! is a fixed-size field of a value built once by a validating constructor; after that no
//! call can fail, panic or allocate, whatever the input (NaN points, garbage poses, time
//! going backwards).
//!
//! ## Dataflow of one 50 Hz tick
//!
//! ```text
//!  point batches (sensor frame, one pose each)            frame::PointBatch
//!    -- deskew per batch: R(q_b)(R_m p + t_m) + P_b - P    frame::BatchTransform
//!    -- classify: drop reasons, partition, distance        raycast::classify
//!    -- nearest per partition, kept as a window slot        geometry::Geometry
//!    -- re-measure the live slots from the current position, height filter
//!  fine grid 108 x 18 (m)                                   image::FineGrid
//!    -- 3 x 3 min-pool, (d_max - d) / d_max                 image::DistanceMap  (channel 0)
//!    -- grey * 255, bilinear 96 x 16 (align_corners=False)  image::FlowFrame
//!  frame queue (28), stacks 0.5 s apart                     flow::FlowStage
//!    -- flow estimator (the int8 net, or block matching)   qflow::QFlow, flow::FlowEstimator
//!    -- mean of 5, scaled 1/3.6, 1/0.6, 1/2.5 m             flow::PointFlow     (channels 1-3)
//!  lidar 4 x 36 x 6 + state 9 (goal direction, v/5, a/10)  nn::Lidar
//!    -- policy: 3 convs + ELU, 432 -> 128 + LN, MLP        nn::Policy          (weights: model)
//!       reading 3 channels (the paper's layout) or 4 (range flow), as its file declares
//!  acceleration command, or the safe brake on bad input   pipeline::Pipeline
//! ```
//!
//! All sizes are named in [`dims`]; the numbers come from `p2m-reference.md`. Policy
//! weights come from a core model file ([`model`]), read in place and checked once.
//!
//! Beside the paper's form, [`rangeflow`] has the change of range of each cell's point over
//! the flow stage's pair (the motion along the line of sight the 2-D flow does not carry)
//! by the range-flow constraint along an estimated flow: a baseline, measured in
//! `p2m flow-eval`. The range-flow network (`qflow`, three outputs) estimates it as the
//! flow stage's channel 2, and a policy of the range-flow layout ([`nn::ObsLayout`]) reads
//! it as its fourth input channel.
//!
//! ## Determinism
//!
//! Only IEEE-754 basic operations (no fused multiply-add is written, and Rust never
//! contracts), correctly rounded `sqrt` from `libm`, a polynomial `expm1` of basic operations, and
//! integer arithmetic are used, so a given input produces the same bits on x86_64, aarch64 and
//! thumbv7em; the fixture tests check this under qemu.

#![no_std]
#![deny(unsafe_code)]
#![deny(missing_docs)]

#[cfg(test)]
extern crate std;

pub mod assoc;
pub mod dims;
pub mod flow;
pub mod frame;
pub mod geometry;
pub mod image;
mod isa;
pub mod model;
pub mod nn;
pub mod pipeline;
pub mod qflow;
pub mod qnn;
pub mod qpair;
pub mod queue;
pub mod rangeflow;
pub mod raycast;

pub use assoc::{AssocConfig, Associator};
pub use flow::{BlockMatcher, FlowEstimator, FlowKind, FlowStage, NoFlow, PointFlow, RawFlow};
pub use frame::{Mount, PointBatch, Pose, Quat};
pub use geometry::{ConfigError, Geometry, GeometryConfig, TickReport};
pub use image::{DistanceMap, FineGrid, FlowFrame, GreyFrame};
pub use pipeline::{Command, Pipeline, PipelineError, TickStatus, VehicleState};
pub use raycast::{classify, raycast, DropCounts, DropReason, Hit, Nearest};
