//! p2m's simulator: deterministic worlds, an acceleration-tracking quadrotor, two LiDAR
//! models, P2M's rewards and terminations, a privileged expert and the paper's benchmark.
//!
//! - [`scenario`]: TOML scenario files (`sim/scenarios/`), checked with errors naming the key.
//! - [`world`]: cylinders, boxes and walls, static or moving ([`world::Motion`]).
//! - [`vehicle`]: the point-mass quadrotor and its attitude.
//! - [`lidar`]: the grid caster (one ray per fine cell) and the Mid-360 emulation (packets).
//! - [`reward`]: the reward terms and terminations of the spec, as plain functions.
//! - [`expert`]: the sampling planner on true obstacle states; [`mapplan`]: the same planner
//!   on the policy's own input.
//! - [`flowgt`]: exact ground-truth point flow and the flow evaluation.
//! - [`policy`]: a policy flown through the real core `Pipeline` on the emulated Mid-360.
//! - [`env`](mod@env): the training step (grid caster, rewards, terminations).
//! - [`episode`]: one flight; [`bench`](mod@bench): rows of seeded trials and their metrics;
//!   [`plot`]: top-down SVG plots.
//!
//! Determinism: every random draw comes from a ChaCha8 stream seeded from the trial's seed,
//! and time is simulated, so the same seed gives the same flight bit for bit (the wall clock
//! is read only to measure controller latency, which is reported apart).

pub mod bench;
pub mod config;
pub mod env;
pub mod episode;
pub mod expert;
pub mod flowgt;
pub mod lidar;
pub mod mapplan;
pub mod plot;
pub mod policy;
pub mod reward;
pub mod scenario;
pub mod vehicle;
pub mod world;
