//! The shell's input-facing modules, compiled from their own sources (so the fuzz targets
//! exercise exactly that code without building the whole `p2m` binary crate and its
//! ONNX backend).

#![allow(missing_docs, dead_code)]

#[path = "../../shell/src/clock.rs"]
pub mod clock;

#[path = "../../shell/src/livox/mod.rs"]
pub mod livox;

#[path = "../../shell/src/px4.rs"]
pub mod px4;
