//! The `p2m` shell: the user commands and the std-side parts of the runtime (file formats,
//! the tract-onnx float backend). The binary is `src/main.rs`; the library is what the
//! benches and tests reuse.

pub mod args;
pub mod clock;
pub mod cmd;
pub mod flow_kernels;
pub mod fly;
pub mod livox;
pub mod logging;
pub mod npy;
pub mod onnx;
pub mod onnx_flow;
pub mod pcd;
pub mod picture;
pub mod px4;
pub mod record;
pub mod replay;
pub mod sitl;
