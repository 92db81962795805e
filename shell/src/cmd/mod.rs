//! The user commands.

pub mod inspect;
