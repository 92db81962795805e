//! The autovectorised stages on the widest vectors this CPU has, in a portable build.
//!
//! The geometry (raycast, window, distance map, flow frame), block matching and the
//! policy's fast kernels are plain loops the compiler vectorises: [`crate::Geometry::tick`],
//! [`crate::raycast::classify_chunk`], [`crate::raycast::offer_all`],
//! [`crate::raycast::Nearest::write_grid`], [`crate::BlockMatcher::match_pixels`] and the
//! policy's kernels ([`crate::nn::conv2d_co`], [`crate::nn::dense_blocked`],
//! [`crate::nn::dense_t`], [`crate::nn::elu`]) run through here, each a function with its
//! own copies (one copy of a whole stage with every kernel inlined ran slower: a raycast
//! of 4 000 points 57 against 40 us, the policy 35 against 30 us, on a Zen 3). A portable x86_64 build
//! (x86-64-v2) gives them 128-bit SSE; [`vectorised`] runs such a stage compiled a second
//! time for AVX2 where CPUID reports it (measured on a Zen 3: raycast of 4 000 points 67 us
//! on SSE against 43 us with AVX2, the geometry tick 218 against 149 us, block matching 61
//! against 34 us). The bits are the same on either path: only IEEE basic operations are
//! written, and Rust never contracts them into fused multiply-adds or reorders them, so a
//! wider vector computes the same lanes.

/// Runs `f` compiled for AVX2 where this CPU has it (the check is a cached CPUID answer),
/// else as the build compiled it. `f` and everything it calls with `#[inline(always)]`
/// is compiled into the AVX2 copy: a stage passes its body as an `#[inline(always)]`
/// closure.
#[inline(always)]
pub(crate) fn vectorised<R>(f: impl FnOnce() -> R) -> R {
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
