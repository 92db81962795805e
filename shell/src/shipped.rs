//! The shipped models, where the commands find them from the repository root, and the flow
//! stage each observation layout flies with by default.

use p2m_core::nn::ObsLayout;

/// The shipped policy, the default of `p2m demo`, `p2m bench` and `p2m fly`: the
/// range-flow observation (4 x 36 x 6), flown on motion by association with rigid bodies
/// over 7 ticks (models/policy.md).
pub const SHIPPED_POLICY: &str = "models/policy.p2mm";

/// The paper-layout policy: the paper's 3 x 36 x 6 observation, flown on the int8 flow
/// network (models/paper/policy.md).
pub const PAPER_POLICY: &str = "models/paper/policy.p2mm";

/// The int8 flow network of the paper's form, the paper-layout policy's flow stage.
pub const SHIPPED_FLOW: &str = "models/flow.p2mm";

/// The shipped policy's flow stage, by its name (`--flow`, `models.flow`): motion by
/// association in space (`p2m_core::assoc`), which reads the fine grids and the drone's
/// positions instead of the frames, each compact surface moved as one body, over 7 ticks
/// between the grids (`p2m_core::assoc::AssocConfig::named` gives the config of this name,
/// of `association-rigid`, the same over 10 ticks that models/policy-rigid10.p2mm flies on,
/// and of `association`, the nearest matches that models/policy-nearest.p2mm flies on).
pub const SHIPPED_ASSOCIATION: &str = "association-rigid-7";

/// The flow stage a policy of `layout` flies with where none is named: motion by
/// association with rigid bodies over 7 ticks for a range-flow policy (the shipped one's),
/// the paper's int8 flow network for a paper-layout one.
pub fn default_flow(layout: ObsLayout) -> &'static str {
    match layout {
        ObsLayout::Paper => SHIPPED_FLOW,
        ObsLayout::RangeFlow => SHIPPED_ASSOCIATION,
    }
}
