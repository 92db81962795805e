//! The Livox Mid-360 without the vendor SDK: its wire formats ([`wire`]) and the host
//! side ([`client`]): bring-up and the receiver threads.

pub mod client;
pub mod wire;
