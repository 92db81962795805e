//! Which family of int8 flow kernels a command runs, in one place: `P2M_FLOW_KERNELS` where
//! set, else the flight configuration's `models.flow_kernels`, else the fastest this CPU
//! has. Every family computes the same integers (core's tests); forcing one (`portable`
//! for the fallback path, say) changes only the speed.

use p2m_core::qflow::{Kernels, QFlow};

/// The environment variable that overrides every other choice.
pub const ENV: &str = "P2M_FLOW_KERNELS";

/// A choice by name: `auto` (`None`: the fastest available) or a family's name.
///
/// # Errors
/// An unknown name, with the names there are.
pub fn parse(name: &str) -> Result<Option<Kernels>, String> {
    if name == "auto" {
        return Ok(None);
    }
    Kernels::from_name(name).map(Some).ok_or_else(|| {
        let names: Vec<&str> = Kernels::ALL.iter().map(|k| k.name()).collect();
        format!("unknown flow kernels {name:?} (auto, {})", names.join(", "))
    })
}

/// The choice: `P2M_FLOW_KERNELS` where set, else `configured` (a name or `auto`).
///
/// # Errors
/// A bad name, saying where it came from.
pub fn choice(configured: &str) -> Result<Option<Kernels>, String> {
    match std::env::var(ENV) {
        Ok(v) => parse(&v).map_err(|e| format!("{ENV}: {e}")),
        Err(_) => parse(configured).map_err(|e| format!("models.flow_kernels: {e}")),
    }
}

/// Tells the core what this CPU has that a `no_std` core cannot ask the operating system
/// for itself (on aarch64 the dot-product instructions, for the `neon-dotprod` family):
/// called once at start, before any flow stage is built.
pub fn declare_cpu() {
    #[cfg(target_arch = "aarch64")]
    if std::arch::is_aarch64_feature_detected!("dotprod") {
        // SAFETY: std asked the operating system (HWCAP_ASIMDDP on Linux).
        #[allow(unsafe_code)]
        unsafe {
            p2m_core::qflow::declare_dotprod()
        }
    }
}

/// The flow network of `bytes` on the kernels `kernels` asks for (`None`: the fastest).
///
/// # Errors
/// The model's first problem, or a family this CPU or build does not have.
pub fn load(bytes: &[u8], kernels: Option<Kernels>) -> Result<Box<QFlow>, String> {
    let mut net = Box::new(QFlow::ZERO);
    if let Some(k) = kernels {
        net.select(k).map_err(|e| e.to_string())?;
    }
    net.load(bytes).map_err(|e| e.to_string())?;
    Ok(net)
}

/// What runs here: the family `k` and every family this CPU and build have, for
/// `--dry-run`.
pub fn describe(k: Kernels) -> String {
    let avail: Vec<&str> =
        Kernels::ALL.iter().filter(|k| k.available()).map(|k| k.name()).collect();
    format!("flow kernels {k} (available here: {})", avail.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_a_typo_names_the_choices() {
        assert_eq!(parse("auto"), Ok(None));
        assert_eq!(parse("portable"), Ok(Some(Kernels::Portable)));
        assert_eq!(parse("avx512-vnni"), Ok(Some(Kernels::Avx512Vnni)));
        assert_eq!(parse("avx-vnni"), Ok(Some(Kernels::AvxVnni)));
        let e = parse("avx3").unwrap_err();
        assert!(
            e.contains("\"avx3\"") && e.contains("portable, avx2, avx-vnni, avx512-vnni"),
            "{e}"
        );
    }

    #[test]
    fn an_unavailable_family_is_refused_by_name() {
        let model = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/flow.p2mm"))
            .expect("models/flow.p2mm");
        for k in Kernels::ALL {
            match load(&model, Some(k)) {
                Ok(net) => assert_eq!(net.kernels(), k),
                Err(e) => assert!(!k.available() && e.contains(k.name()), "{k}: {e}"),
            }
        }
        assert_eq!(load(&model, None).unwrap().kernels(), Kernels::best());
        assert!(load(&model[..100], None).is_err(), "a truncated model is refused");
    }
}
