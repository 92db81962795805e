//! p2m's training side, in tch: data from the simulator, the flow network's training
//! ([`flow_train`]) and export to the core's int8 model, and the policy's imitation and PPO
//! training ([`policy_train`], [`ppo`]).

pub mod data;
pub mod flow_train;
pub mod flownet;
pub mod imitation;
pub mod policy_train;
pub mod policynet;
pub mod ppo;
mod progress;
