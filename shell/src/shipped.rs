//! The shipped models, where the commands find them from the repository root, and the flow
//! stage a policy flies with where none is named: the one its file declares, else its
//! observation layout's default.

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

/// The flow stage a policy flies with where none is named: the one its file declares it was
/// trained behind (`declared`, [`p2m_core::model::ModelView::flow_stage`]), else its layout's
/// ([`default_flow`]). A policy declaring `network` (an int8 flow network, which it does not
/// name) takes its layout's default where that is a network (the paper layout's
/// models/flow.p2mm).
///
/// # Errors
/// A declared name this build does not know, or `network` for a range-flow policy (whose
/// network file must be named).
pub fn undeclared_or(declared: Option<&str>, layout: ObsLayout) -> Result<&str, String> {
    let fallback = default_flow(layout);
    match declared {
        None => Ok(fallback),
        Some(d) if p2m_core::flow::flow_stage_matches(d, fallback) => Ok(fallback),
        Some("network") => Err(format!(
            "the policy was trained behind an int8 flow network, which it does not name: name \
             the network file with --flow or models.flow (for a {layout} policy, such as \
             models/flow-range.p2mm)"
        )),
        Some(d) if p2m_core::flow::flow_stage_known(d) => Ok(d),
        Some(d) => Err(unknown(d)),
    }
}

fn unknown(declared: &str) -> String {
    format!("the policy declares flow stage {declared:?}, which this build does not know")
}

/// The flow stage the policy model file `policy` declares
/// ([`p2m_core::model::ModelView::flow_stage`]).
///
/// # Errors
/// The file or its declaration is refused.
pub fn declared(policy: &[u8]) -> Result<Option<&str>, String> {
    p2m_core::model::ModelView::parse(policy)
        .and_then(|v| v.flow_stage())
        .map_err(|e| format!("the policy's flow stage: {e}"))
}

/// The flow stage to fly `policy` (a model file's bytes, already checked) behind:
/// `named` where it is given and is the one the file declares (or the file declares none),
/// else [`undeclared_or`]. The declaration and the flow stage's name, for the log.
///
/// # Errors
/// `named` is not the flow stage the file declares (with `what` naming the setting), or
/// [`undeclared_or`]'s.
pub fn flow_stage<'a>(
    policy: &'a [u8],
    named: Option<&'a str>,
    layout: ObsLayout,
    what: &str,
) -> Result<(Option<&'a str>, &'a str), String> {
    let declared = declared(policy)?;
    match (named, declared) {
        (_, Some(d)) if !p2m_core::flow::flow_stage_known(d) => Err(unknown(d)),
        (Some(f), Some(d)) if !p2m_core::flow::flow_stage_matches(d, f) => Err(format!(
            "{what} {f}, but the policy was trained behind {d}: unset {what} to fly it behind {d}"
        )),
        (Some(f), _) => Ok((declared, f)),
        (None, _) => Ok((declared, undeclared_or(declared, layout)?)),
    }
}
