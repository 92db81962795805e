//! The `p2m` shell: the user commands and the std-side parts of the runtime (the flight
//! loop and its supervisor, the SITL, recording and replay, file formats). The protocols are
//! `p2m-proto`'s, the tract-onnx float backends `p2m-tract`'s. The binary is `src/main.rs`;
//! the library is what its tests reuse.

pub mod args;
pub mod cmd;
pub mod flow_kernels;
pub mod fly;
pub mod logging;
pub mod npy;
pub mod pcd;
pub mod picture;
pub mod record;
pub mod replay;
pub mod shipped;
pub mod sitl;
