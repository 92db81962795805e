//! p2m's training side: data from the simulator, the flow network in tch, its export to the
//! core's int8 model.

pub mod data;
pub mod flownet;
