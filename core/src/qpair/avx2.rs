//! The pair kernels on 256-bit AVX2 vectors, for x86_64 CPUs without AVX-512 VNNI (Zen 2
//! and 3, Haswell to Alder Lake), chosen at run time.
//!
//! [`Avx2`] is a zero-sized token that exists only where CPUID (with the OS's saved vector
//! state) reports AVX2: [`Avx2::detect`] is its one constructor, so holding one is the proof
//! every `unsafe` block of this family relies on. `vpmaddwd` multiplies sixteen `i16` pairs
//! and adds each pair's two products into one of eight `i32` lanes, exactly.

use core::arch::x86_64::{
    __m256i, _mm256_add_epi32, _mm256_add_epi64, _mm256_and_si256, _mm256_blend_epi16,
    _mm256_blend_epi32, _mm256_cmpgt_epi32, _mm256_madd_epi16, _mm256_max_epi32, _mm256_min_epi32,
    _mm256_mul_epi32, _mm256_set1_epi32, _mm256_set1_epi64x, _mm256_slli_epi32, _mm256_slli_epi64,
    _mm256_sra_epi32, _mm256_srai_epi32, _mm256_srli_epi64, _mm256_sub_epi32, _mm_cvtsi32_si128,
};

use super::{PairOps, Scale, V};
use wide::i32x8;

cpufeatures::new!(cpuid_avx2, "avx2", "bmi1", "bmi2", "fma", "lzcnt", "movbe", "f16c");

/// The right to run AVX2 instructions: this CPU has them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Avx2(());

impl Avx2 {
    /// The token, where this CPU has AVX2 (CPUID once, then a cached answer; a build whose
    /// target has AVX2 answers at compile time).
    pub fn detect() -> Option<Avx2> {
        cpuid_avx2::get().then_some(Avx2(()))
    }
}

impl Avx2 {
    /// `f`, compiled for AVX2 ([`crate::isa`]'s stages).
    #[inline(always)]
    #[allow(unsafe_code)]
    pub(crate) fn run<R>(self, f: impl FnOnce() -> R) -> R {
        // SAFETY: `self` exists, so this CPU has AVX2 (see the module's documentation).
        unsafe { run_avx2(f) }
    }
}

#[inline(never)]
#[target_feature(enable = "avx2,bmi1,bmi2,fma,lzcnt,movbe,f16c")]
fn run_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

impl PairOps for Avx2 {
    type X = __m256i;
    type S = __m256i;
    #[inline(always)]
    fn load(self, a: &[i16; 2 * V]) -> __m256i {
        bytemuck::cast(*a)
    }
    #[inline(always)]
    fn zero(self) -> __m256i {
        bytemuck::cast([0i16; 2 * V])
    }
    #[inline(always)]
    fn splat_pair(self, w: [i16; 2]) -> __m256i {
        bytemuck::cast([w; V])
    }
    #[inline(always)]
    fn splat_sum(self, v: i32) -> __m256i {
        bytemuck::cast([v; V])
    }
    #[inline(always)]
    #[allow(unsafe_code)]
    fn dot_add(self, acc: __m256i, x: __m256i, w: __m256i) -> __m256i {
        // SAFETY: `self` exists, so this CPU has AVX2 (see the module's documentation).
        unsafe { dot_add(acc, x, w) }
    }
    #[inline(always)]
    fn sums(self, s: __m256i) -> i32x8 {
        bytemuck::cast(s)
    }
    #[inline(always)]
    #[allow(unsafe_code)]
    fn requant_pair(self, x: i32x8, y: i32x8, sx: Scale, sy: Scale, relu: bool) -> [i16; 2 * V] {
        // SAFETY: as in `dot_add`.
        unsafe { requant_pair(bytemuck::cast(x), bytemuck::cast(y), sx, sy, relu) }
    }
}

#[inline]
#[target_feature(enable = "avx2,bmi1,bmi2,fma,lzcnt,movbe,f16c")]
fn dot_add(acc: __m256i, x: __m256i, w: __m256i) -> __m256i {
    _mm256_add_epi32(acc, _mm256_madd_epi16(x, w))
}

/// [`Scale::apply_narrow`] on eight lanes: the products of the even and the odd lanes
/// (`vpmuldq` reads a quadword's low half), bits 31..62 of each plus `2^30` gathered into
/// one vector, then `rdbpot` and the clamp in 32-bit lanes.
#[inline]
#[target_feature(enable = "avx2,bmi1,bmi2,fma,lzcnt,movbe,f16c")]
fn requant(acc: __m256i, s: Scale, relu: bool) -> __m256i {
    let m0 = _mm256_set1_epi32(s.m0);
    let half = _mm256_set1_epi64x(1 << 30);
    let even = _mm256_srli_epi64::<31>(_mm256_add_epi64(_mm256_mul_epi32(acc, m0), half));
    let odd = _mm256_mul_epi32(_mm256_srli_epi64::<32>(acc), m0);
    let odd = _mm256_slli_epi64::<1>(_mm256_add_epi64(odd, half));
    let x = _mm256_blend_epi32::<0b1010_1010>(even, odd);
    let dropped = _mm256_and_si256(x, _mm256_set1_epi32(s.mask));
    let threshold = _mm256_sub_epi32(_mm256_set1_epi32(s.half_mask), _mm256_srai_epi32::<31>(x));
    let shift = _mm_cvtsi32_si128((s.shift - 31) as i32);
    // The comparison's true lanes are -1: subtracting it adds one.
    let q = _mm256_sub_epi32(_mm256_sra_epi32(x, shift), _mm256_cmpgt_epi32(dropped, threshold));
    let lo = _mm256_set1_epi32(if relu { 0 } else { -128 });
    _mm256_min_epi32(_mm256_max_epi32(q, lo), _mm256_set1_epi32(127))
}

/// Two channels requantised and interleaved: `x`'s values in the low `i16` of each lane,
/// `y`'s in the high one (both already within int8, so the low halves are the values).
#[inline]
#[target_feature(enable = "avx2,bmi1,bmi2,fma,lzcnt,movbe,f16c")]
fn requant_pair(x: __m256i, y: __m256i, sx: Scale, sy: Scale, relu: bool) -> [i16; 2 * V] {
    let (qx, qy) = (requant(x, sx, relu), requant(y, sy, relu));
    bytemuck::cast(_mm256_blend_epi16::<0b1010_1010>(qx, _mm256_slli_epi32::<16>(qy)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_token_exists_exactly_where_std_detects_avx2() {
        assert_eq!(Avx2::detect().is_some(), std::is_x86_feature_detected!("avx2"));
    }

    #[test]
    fn a_dot_product_is_exact_at_the_extremes() {
        let Some(o) = Avx2::detect() else {
            std::eprintln!("no AVX2 on this CPU: nothing to run");
            return;
        };
        let x = o.load(&[i16::MIN; 16]);
        let w = o.splat_pair([i16::MIN, i16::MIN]);
        // 2 x 2^30 = 2^31 wraps to i32::MIN in vpmaddwd: the one case the pair kernels never
        // meet (their operands are int8 or u8, products below 2^15 x 2^8).
        let s = o.sums(o.dot_add(o.splat_sum(0), x, w)).to_array();
        assert_eq!(s, [i32::MIN; 8]);
        let x = o.load(&core::array::from_fn(|i| [255, -128][i % 2]));
        let w = o.splat_pair([-128, 127]);
        let s = o.sums(o.dot_add(o.splat_sum(7), x, w)).to_array();
        assert_eq!(s, [7 + 255 * -128 + -128 * 127; 8]);
    }
}
