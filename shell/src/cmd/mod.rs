//! The user commands.

pub mod bench;
pub mod demo;
pub mod flow_eval;
pub mod fly;
pub mod inspect;
pub mod model;
pub mod replay;
pub mod sitl;
