//! The user commands.

pub mod bench;
pub mod demo;
pub mod inspect;
pub mod model;
