//! The families of fast int8 kernels, and which one this CPU runs.

use core::fmt;

/// A family of the flow network's fast int8 kernels. Every family computes the integers of
/// the reference kernels ([`crate::qnn`]) bit for bit; they differ only in speed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kernels {
    /// Channel pairs on the build's baseline vectors (`wide`: SSE in the default x86_64
    /// build, NEON on aarch64, scalar elsewhere). Runs everywhere.
    Portable,
    /// Channel pairs on 256-bit AVX2 vectors (`vpmaddwd`): x86_64 CPUs with AVX2 and the
    /// rest of x86-64-v3 (Haswell, Zen and later).
    Avx2,
    /// Channel quads of bytes on 256-bit vectors (`vpdpbusd` in its VEX form): x86_64 CPUs
    /// with AVX-VNNI and AVX2 (Alder Lake and later, which have no AVX-512).
    AvxVnni,
    /// Channel quads of bytes on 512-bit vectors (`vpdpbusd`): x86_64 CPUs with AVX-512 F,
    /// BW and VNNI.
    Avx512Vnni,
    /// Channel quads of bytes on 128-bit NEON vectors (`sdot`): aarch64 cores with the
    /// dot-product extension (FEAT_DotProd; Cortex-A55, A75 and later, the Jetson Orin's
    /// A78AE), where [`declare_dotprod`] said so or the build targets such a core.
    NeonDotprod,
}

/// Tells the core that the CPU running the flow stage has the aarch64 dot-product
/// instructions (FEAT_DotProd), which a `no_std` core cannot ask the operating system:
/// the shell calls it with what std detects, firmware with what it knows of its core.
/// From then on [`Kernels::NeonDotprod`] is available (and [`Kernels::best`]). Does nothing
/// on other targets or with `P2M_PORTABLE_KERNELS=1`.
///
/// ```
/// #[cfg(target_arch = "aarch64")]
/// if std::arch::is_aarch64_feature_detected!("dotprod") {
///     // SAFETY: std asked the operating system.
///     unsafe { p2m_core::qflow::declare_dotprod() }
/// }
/// ```
///
/// # Safety
/// The CPU has FEAT_DotProd: a flow stage built after the call runs `sdot`, which is an
/// undefined instruction on a core without it.
#[allow(unsafe_code)]
pub unsafe fn declare_dotprod() {
    #[cfg(p2m_fast_arm)]
    super::sdot::Dotprod::declare();
}

/// A family this build or CPU cannot run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Unavailable(pub Kernels);

impl fmt::Display for Unavailable {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "the {} flow kernels are not available on this CPU or build", self.0.name())
    }
}

impl Kernels {
    /// Every family, slowest first among those of one architecture.
    pub const ALL: [Kernels; 5] = [
        Kernels::Portable,
        Kernels::Avx2,
        Kernels::AvxVnni,
        Kernels::Avx512Vnni,
        Kernels::NeonDotprod,
    ];

    /// The family's name: `portable`, `avx2`, `avx-vnni`, `avx512-vnni`, `neon-dotprod`.
    pub const fn name(self) -> &'static str {
        match self {
            Kernels::Portable => "portable",
            Kernels::Avx2 => "avx2",
            Kernels::AvxVnni => "avx-vnni",
            Kernels::Avx512Vnni => "avx512-vnni",
            Kernels::NeonDotprod => "neon-dotprod",
        }
    }

    /// The family of a [`Kernels::name`].
    pub fn from_name(name: &str) -> Option<Kernels> {
        Kernels::ALL.into_iter().find(|k| k.name() == name)
    }

    /// Whether this build has the family and this CPU runs it (on x86_64 CPUID once per
    /// family, then a cached answer; on aarch64 what [`declare_dotprod`] or the build said).
    pub fn available(self) -> bool {
        match self {
            Kernels::Portable => true,
            #[cfg(p2m_fast_x86)]
            Kernels::Avx2 => crate::qpair::avx2::Avx2::detect().is_some(),
            #[cfg(p2m_fast_x86)]
            Kernels::AvxVnni => super::quads::AvxVnni::detect().is_some(),
            #[cfg(p2m_fast_x86)]
            Kernels::Avx512Vnni => super::quads::Vnni::detect().is_some(),
            #[cfg(p2m_fast_arm)]
            Kernels::NeonDotprod => super::sdot::Dotprod::detect().is_some(),
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// The fastest available family.
    pub fn best() -> Kernels {
        Kernels::ALL.into_iter().rev().find(|k| k.available()).unwrap_or(Kernels::Portable)
    }
}

impl fmt::Display for Kernels {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_the_best_is_available() {
        for k in Kernels::ALL {
            assert_eq!(Kernels::from_name(k.name()), Some(k));
        }
        assert_eq!(Kernels::from_name("avx512"), None);
        assert!(Kernels::Portable.available());
        assert!(Kernels::best().available());
    }

    #[cfg(p2m_fast_x86)]
    #[test]
    fn availability_is_what_std_detects() {
        use std::is_x86_feature_detected as has;
        assert_eq!(Kernels::Avx2.available(), has!("avx2"));
        let vnni = has!("avx512f") && has!("avx512bw") && has!("avx512vnni");
        assert_eq!(Kernels::Avx512Vnni.available(), vnni);
        assert_eq!(Kernels::AvxVnni.available(), has!("avxvnni") && Kernels::Avx2.available());
    }

    #[cfg(p2m_fast_arm)]
    #[test]
    fn availability_is_what_the_build_or_the_declaration_says() {
        let built = cfg!(target_feature = "dotprod");
        let has = std::arch::is_aarch64_feature_detected!("dotprod");
        assert!(!built || has, "a dotprod build runs on a dotprod CPU");
        assert_eq!(Kernels::NeonDotprod.available(), built || super::super::sdot::declared());
        super::super::tests::declare_what_std_detects();
        assert_eq!(Kernels::NeonDotprod.available(), has);
        assert_eq!(Kernels::best(), if has { Kernels::NeonDotprod } else { Kernels::Portable });
        assert!(!Kernels::Avx2.available() && !Kernels::Avx512Vnni.available());
        assert!(!Kernels::AvxVnni.available());
    }
}
