//! p2m's training side: data from the simulator, the flow network in tch, its export to the
//! core's int8 model.

pub mod data;
pub mod flownet;
pub mod imitation;
pub mod policy_train;
pub mod policynet;
pub mod ppo;
