//! The autovectorised stages on the widest vectors this CPU has, in a portable build.
//!
//! The geometry (raycast, window, distance map, flow frame), block matching and the
//! policy's fast kernels are plain loops the compiler vectorises: [`crate::Geometry::tick`],
//! [`crate::raycast::classify_chunk`], [`crate::raycast::offer_all`],
//! [`crate::raycast::Nearest::write_grid`], [`crate::BlockMatcher::match_pixels`] and the
//! policy's kernels ([`crate::nn::conv2d_co`], [`crate::nn::dense_blocked`],
//! [`crate::nn::dense_t`], [`crate::nn::elu`]) run through here, each a function with its
//! own copies (one copy of a whole stage with every kernel inlined ran slower: a raycast
//! of 4 000 points 57 against 40 us, the policy 35 against 30 us, on a Zen 3). A portable x86_64
//! build (x86-64-v2) gives them 128-bit SSE; [`vectorised`] runs such a stage compiled a second
//! time for AVX2 where CPUID reports it (measured on a Zen 3: raycast of 4 000 points 67 us
//! on SSE against 43 us with AVX2, the geometry tick 218 against 149 us, block matching 61
//! against 34 us), and compiled a third time for AVX-512 (x86-64-v4) where CPUID reports
//! that (measured on a Zen 5, criterion, consecutive runs: the geometry tick 103 us on the
//! AVX2 copy against 61 us on the AVX-512 one, a raycast of 4 000 points 30 against 20 us,
//! block matching 22 against 16 us; level with a build for the native CPU). The bits are
//! the same on every path: only IEEE basic operations are
//! written, and Rust never contracts them into fused multiply-adds or reorders them, so a
//! wider vector computes the same lanes.

/// Runs `f` compiled for AVX-512 (x86-64-v4: F, BW, CD, DQ, VL) where this CPU has it,
/// else for AVX2 where it has that (each check a cached CPUID answer), else as the build
/// compiled it. `f` and everything it calls with `#[inline(always)]` is compiled into each
/// copy: a stage passes its body as an `#[inline(always)]` closure.
#[inline(always)]
pub(crate) fn vectorised<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(p2m_fast_x86)]
    if let Some(a) = Avx512::detect() {
        return a.run(f);
    }
    #[cfg(p2m_fast_x86)]
    if let Some(a) = crate::qpair::avx2::Avx2::detect() {
        return a.run(f);
    }
    baseline(f)
}

/// `f` as the build compiled it, in a frame of its own: inlined beside the AVX2 call, its
/// locals would add to that copy's (a geometry tick's are about 21 KB, and a tick must fit
/// in a 32 KiB stack: `core/tests/pipeline.rs`).
#[inline(never)]
fn baseline<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(p2m_fast_x86)]
cpufeatures::new!(
    cpuid_avx512,
    "avx512f",
    "avx512bw",
    "avx512cd",
    "avx512dq",
    "avx512vl",
    "avx2",
    "bmi1",
    "bmi2",
    "fma",
    "lzcnt",
    "movbe",
    "f16c"
);

/// The right to run x86-64-v4's AVX-512 instructions: this CPU has them.
#[cfg(p2m_fast_x86)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Avx512(());

#[cfg(p2m_fast_x86)]
impl Avx512 {
    /// The token, where this CPU has AVX-512 F, BW, CD, DQ and VL and the rest of
    /// x86-64-v3, with the OS saving their state (CPUID once, then a cached answer).
    pub(crate) fn detect() -> Option<Avx512> {
        cpuid_avx512::get().then_some(Avx512(()))
    }

    /// `f`, compiled for x86-64-v4.
    #[inline(always)]
    #[allow(unsafe_code)]
    fn run<R>(self, f: impl FnOnce() -> R) -> R {
        // SAFETY: `self` exists, so this CPU has the features `run_avx512` is compiled for.
        unsafe { run_avx512(f) }
    }
}

/// A copy of its own, as [`baseline`]'s.
#[cfg(p2m_fast_x86)]
#[inline(never)]
#[target_feature(
    enable = "avx512f,avx512bw,avx512cd,avx512dq,avx512vl,avx2,bmi1,bmi2,fma,lzcnt,movbe,f16c"
)]
fn run_avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(all(test, p2m_fast_x86))]
mod tests {
    use super::*;

    #[test]
    fn the_avx512_token_exists_exactly_where_std_detects_x86_64_v4() {
        use std::is_x86_feature_detected as has;
        let v4 = has!("avx512f") && has!("avx512bw") && has!("avx512cd") && has!("avx512dq");
        let v3 = has!("avx2") && has!("bmi1") && has!("bmi2") && has!("fma") && has!("lzcnt");
        let v3 = v3 && has!("movbe") && has!("f16c");
        assert_eq!(Avx512::detect().is_some(), v4 && has!("avx512vl") && v3);
    }
}
