//! The user commands.

pub mod bench;
pub mod demo;
pub mod flow_eval;
pub mod inspect;
pub mod model;
