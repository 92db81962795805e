//! The user commands.

pub mod inspect;
pub mod model;
