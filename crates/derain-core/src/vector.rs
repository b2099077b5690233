//! The f32 vectors the direct ops' loops are written over, so that one loop serves 256-bit AVX2 +
//! FMA and 512-bit AVX-512 registers.
//!
//! On Intel's Xeons a core runs two 512-bit multiply-adds a cycle, twice the work of two 256-bit
//! ones, and onnxruntime's kernels use them; AMD's Zen 4 splits 512-bit work in two, so there the
//! width changes little. Each loop (`lane_conv.rs`, `strided_conv_transpose.rs` and its `wide.rs`,
//! `pointwise_conv.rs`) is generic over [`F32Vector`] and `#[inline(always)]`; its entry points,
//! one per vector type, carry the `#[target_feature]` the type needs, so the intrinsics are
//! inlined into them. (One `#[target_feature]` function taking the loop as a closure would save
//! the three small entry points per loop, but LLVM left the lane loop's 50-70 KB closures out of
//! line, compiled without the features, so their intrinsics became calls: tried and dropped.)
//! The lane count travels in the op's shape, since the weights are laid out for it when the plan
//! is made.
//!
//! [`Avx2Pair`] is sixteen lanes as two 256-bit registers: what a sixteen-lane layout runs on a
//! CPU with AVX2 but no AVX-512, so the sixteen-lane loops (their blocking, layouts and
//! remainders, everything but the one-line wrappers of [`Avx512`]) are tested on every x86-64 host.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;
use std::sync::OnceLock;

use crate::direct_conv::host_has_avx2_fma;

/// One vector of f32 lanes. Every method is a single instruction (two for [`Avx2Pair`]).
///
/// # Safety
/// The methods may only run on a CPU with the type's features ([`VectorWidth::host`] decides),
/// and the pointers must be valid for `LANES` floats (one for [`F32Vector::broadcast`]).
pub(crate) trait F32Vector: Copy {
    const LANES: usize;
    unsafe fn zero() -> Self;
    unsafe fn splat(x: f32) -> Self;
    /// The float at `p` in every lane.
    unsafe fn broadcast(p: *const f32) -> Self;
    unsafe fn load(p: *const f32) -> Self;
    unsafe fn store(self, p: *mut f32);
    /// `a · b + self`, rounded once.
    unsafe fn mul_add(self, a: Self, b: Self) -> Self;
    /// `max(floor, self)` lane by lane, `self` where either is NaN (x86's `maxps` with `self`
    /// second), as [`crate::direct_conv::Activation::apply`] does.
    unsafe fn at_least(self, floor: Self) -> Self;
    /// `self` and `odd` lane by lane in turn, `[s0, o0, s1, o1, ...]`, as two vectors: the first
    /// half's lanes, then the second half's (a transposed convolution's even and odd output
    /// columns into consecutive floats).
    unsafe fn interleave(self, odd: Self) -> [Self; 2];
    /// The inverse of [`F32Vector::interleave`]: `self` then `next` as consecutive floats
    /// `[x0, x1, x2, ...]`, split into the even ones `[x0, x2, ...]` and the odd ones (a stride-2
    /// convolution's input columns by phase).
    unsafe fn deinterleave(self, next: Self) -> [Self; 2];
}

/// Eight lanes in a 256-bit AVX register (AVX2 + FMA).
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Avx2(__m256);

#[cfg(target_arch = "x86_64")]
impl F32Vector for Avx2 {
    const LANES: usize = 8;
    #[inline(always)]
    unsafe fn zero() -> Self {
        Avx2(_mm256_setzero_ps())
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        Avx2(_mm256_set1_ps(x))
    }
    #[inline(always)]
    unsafe fn broadcast(p: *const f32) -> Self {
        Avx2(_mm256_broadcast_ss(&*p))
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Avx2(_mm256_loadu_ps(p))
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        _mm256_storeu_ps(p, self.0)
    }
    #[inline(always)]
    unsafe fn mul_add(self, a: Self, b: Self) -> Self {
        Avx2(_mm256_fmadd_ps(a.0, b.0, self.0))
    }
    #[inline(always)]
    unsafe fn at_least(self, floor: Self) -> Self {
        Avx2(_mm256_max_ps(floor.0, self.0))
    }
    #[inline(always)]
    unsafe fn interleave(self, odd: Self) -> [Self; 2] {
        // within each 128-bit half: [s0 o0 s1 o1 | s4 o4 s5 o5] and [s2 o2 s3 o3 | s6 o6 s7 o7]
        let low = _mm256_unpacklo_ps(self.0, odd.0);
        let high = _mm256_unpackhi_ps(self.0, odd.0);
        [
            Avx2(_mm256_permute2f128_ps(low, high, 0x20)),
            Avx2(_mm256_permute2f128_ps(low, high, 0x31)),
        ]
    }
    #[inline(always)]
    unsafe fn deinterleave(self, next: Self) -> [Self; 2] {
        // within each 128-bit half: [x0 x2 x8 x10 | x4 x6 x12 x14], then the 64-bit quarters
        // put in order 0, 2, 1, 3
        let even = _mm256_shuffle_ps::<0b10_00_10_00>(self.0, next.0);
        let odd = _mm256_shuffle_ps::<0b11_01_11_01>(self.0, next.0);
        let order = |v: __m256| {
            _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(v)))
        };
        [Avx2(order(even)), Avx2(order(odd))]
    }
}

/// Sixteen lanes in a 512-bit AVX-512 register (AVX-512F).
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Avx512(__m512);

#[cfg(target_arch = "x86_64")]
impl F32Vector for Avx512 {
    const LANES: usize = 16;
    #[inline(always)]
    unsafe fn zero() -> Self {
        Avx512(_mm512_setzero_ps())
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        Avx512(_mm512_set1_ps(x))
    }
    #[inline(always)]
    unsafe fn broadcast(p: *const f32) -> Self {
        Avx512(_mm512_set1_ps(*p))
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Avx512(_mm512_loadu_ps(p))
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        _mm512_storeu_ps(p, self.0)
    }
    #[inline(always)]
    unsafe fn mul_add(self, a: Self, b: Self) -> Self {
        Avx512(_mm512_fmadd_ps(a.0, b.0, self.0))
    }
    #[inline(always)]
    unsafe fn at_least(self, floor: Self) -> Self {
        Avx512(_mm512_max_ps(floor.0, self.0))
    }
    #[inline(always)]
    unsafe fn interleave(self, odd: Self) -> [Self; 2] {
        // output lane j takes lane `index & 15` of `self` (bit 4 clear) or of `odd` (bit 4 set)
        static LOW: [i32; 16] = [0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23];
        static HIGH: [i32; 16] = [8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31];
        let (low, high) = (
            _mm512_loadu_epi32(LOW.as_ptr()),
            _mm512_loadu_epi32(HIGH.as_ptr()),
        );
        [
            Avx512(_mm512_permutex2var_ps(self.0, low, odd.0)),
            Avx512(_mm512_permutex2var_ps(self.0, high, odd.0)),
        ]
    }
    #[inline(always)]
    unsafe fn deinterleave(self, next: Self) -> [Self; 2] {
        static EVEN: [i32; 16] = [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30];
        static ODD: [i32; 16] = [1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31];
        let (even, odd) = (
            _mm512_loadu_epi32(EVEN.as_ptr()),
            _mm512_loadu_epi32(ODD.as_ptr()),
        );
        [
            Avx512(_mm512_permutex2var_ps(self.0, even, next.0)),
            Avx512(_mm512_permutex2var_ps(self.0, odd, next.0)),
        ]
    }
}

/// Sixteen lanes as two 256-bit registers (AVX2 + FMA): a sixteen-lane layout on a CPU without
/// AVX-512, and the tests' stand-in for [`Avx512`] there.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Avx2Pair([Avx2; 2]);

#[cfg(target_arch = "x86_64")]
impl F32Vector for Avx2Pair {
    const LANES: usize = 16;
    #[inline(always)]
    unsafe fn zero() -> Self {
        Avx2Pair([Avx2::zero(); 2])
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        Avx2Pair([Avx2::splat(x); 2])
    }
    #[inline(always)]
    unsafe fn broadcast(p: *const f32) -> Self {
        Avx2Pair([Avx2::broadcast(p); 2])
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Avx2Pair([Avx2::load(p), Avx2::load(p.add(8))])
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        self.0[0].store(p);
        self.0[1].store(p.add(8));
    }
    #[inline(always)]
    unsafe fn mul_add(self, a: Self, b: Self) -> Self {
        Avx2Pair([
            self.0[0].mul_add(a.0[0], b.0[0]),
            self.0[1].mul_add(a.0[1], b.0[1]),
        ])
    }
    #[inline(always)]
    unsafe fn at_least(self, floor: Self) -> Self {
        Avx2Pair([
            self.0[0].at_least(floor.0[0]),
            self.0[1].at_least(floor.0[1]),
        ])
    }
    #[inline(always)]
    unsafe fn interleave(self, odd: Self) -> [Self; 2] {
        // lanes 0-7 of both make the first sixteen floats, lanes 8-15 the next
        [
            Avx2Pair(self.0[0].interleave(odd.0[0])),
            Avx2Pair(self.0[1].interleave(odd.0[1])),
        ]
    }
    #[inline(always)]
    unsafe fn deinterleave(self, next: Self) -> [Self; 2] {
        // the first sixteen floats make lanes 0-7 of both, the next sixteen lanes 8-15
        let [even_low, odd_low] = self.0[0].deinterleave(self.0[1]);
        let [even_high, odd_high] = next.0[0].deinterleave(next.0[1]);
        [
            Avx2Pair([even_low, even_high]),
            Avx2Pair([odd_low, odd_high]),
        ]
    }
}

/// Which vectors the direct ops' loops use on this host: decided once per process, when the
/// first plan is made, and reported beside tract's kernels (`op_profile`, the server's log).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VectorWidth {
    /// 512-bit AVX-512 registers, sixteen lanes.
    Avx512,
    /// 256-bit AVX2 + FMA registers, eight lanes.
    Avx2,
    /// No AVX2 + FMA: the ops are not used, tract's own lowering runs.
    None,
}

impl VectorWidth {
    /// The choice, apart from the machine it is made on (so it can be tested anywhere): AVX-512
    /// where the CPU has it, unless the deployer says `DERAIN_DIRECT_AVX512=0`.
    fn choose(avx2_fma: bool, avx512f: bool, deployer_off: bool) -> Self {
        match (avx2_fma, avx512f && !deployer_off) {
            (false, _) => VectorWidth::None,
            (true, true) => VectorWidth::Avx512,
            (true, false) => VectorWidth::Avx2,
        }
    }

    /// This host's choice (read once).
    pub fn host() -> Self {
        static CHOSEN: OnceLock<VectorWidth> = OnceLock::new();
        *CHOSEN.get_or_init(|| {
            let off = std::env::var("DERAIN_DIRECT_AVX512").is_ok_and(|v| v == "0");
            Self::choose(host_has_avx2_fma(), host_runs_avx512(), off)
        })
    }

    /// The f32 lanes per vector a plan lays the direct ops' weights out for with this width
    /// (`LoadOptions::direct_lanes`' default): 16 for AVX-512, else 8 (without AVX2 + FMA no
    /// op that reads them is put in).
    pub fn lanes(self) -> usize {
        match self {
            VectorWidth::Avx512 => 16,
            VectorWidth::Avx2 | VectorWidth::None => 8,
        }
    }
}

impl std::fmt::Display for VectorWidth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            VectorWidth::Avx512 => "AVX-512 (16 lanes)",
            VectorWidth::Avx2 => "AVX2 + FMA (8 lanes)",
            VectorWidth::None => "none (tract's lowering)",
        })
    }
}

/// Whether the sixteen-lane loops run as [`Avx512`] on this CPU (AVX-512F, AVX2 and FMA), rather
/// than as [`Avx2Pair`]; asked at run time, so an op laid out for sixteen lanes runs anywhere.
pub(crate) fn host_runs_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx512f") && host_has_avx2_fma()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn avx512_is_chosen_where_the_cpu_has_it_and_the_deployer_does_not_say_no() {
        assert_eq!(VectorWidth::choose(true, true, false), VectorWidth::Avx512);
        assert_eq!(VectorWidth::choose(true, true, true), VectorWidth::Avx2);
        assert_eq!(VectorWidth::choose(true, false, false), VectorWidth::Avx2);
        assert_eq!(VectorWidth::choose(false, false, false), VectorWidth::None);
        assert_eq!(VectorWidth::Avx512.lanes(), 16);
        assert_eq!(VectorWidth::Avx2.lanes(), 8);
        assert_eq!(VectorWidth::None.lanes(), 8);
    }

    /// Every method of every vector type this CPU runs, against the same arithmetic on scalars.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn each_vector_type_computes_what_its_scalars_would() {
        unsafe fn check<V: F32Vector>() {
            let n = V::LANES;
            let a: Vec<f32> = (0..n).map(|i| i as f32 * 0.5 - 3.0).collect();
            let b: Vec<f32> = (0..n).map(|i| 1.5 - i as f32 * 0.25).collect();
            let c: Vec<f32> = (0..n).map(|i| (i % 3) as f32 - 1.0).collect();
            let mut got = vec![f32::NAN; n];
            let (va, vb, vc) = (
                V::load(a.as_ptr()),
                V::load(b.as_ptr()),
                V::load(c.as_ptr()),
            );
            vc.mul_add(va, vb).store(got.as_mut_ptr());
            let want: Vec<f32> = (0..n).map(|i| a[i].mul_add(b[i], c[i])).collect();
            assert_eq!(got, want, "mul_add, {n} lanes");
            vb.at_least(V::zero()).store(got.as_mut_ptr());
            assert_eq!(got, b.iter().map(|&x| x.max(0.0)).collect::<Vec<_>>());
            let mut nan = b.clone();
            nan[n - 1] = f32::NAN;
            V::load(nan.as_ptr())
                .at_least(V::splat(f32::NEG_INFINITY))
                .store(got.as_mut_ptr());
            assert!(got[n - 1].is_nan() && got[..n - 1] == b[..n - 1]);
            V::broadcast(&a[3]).store(got.as_mut_ptr());
            assert!(got.iter().all(|&x| x == a[3]));
            let mut pairs = vec![f32::NAN; 2 * n];
            let [low, high] = va.interleave(vb);
            low.store(pairs.as_mut_ptr());
            high.store(pairs.as_mut_ptr().add(n));
            let want: Vec<f32> = (0..n).flat_map(|i| [a[i], b[i]]).collect();
            assert_eq!(pairs, want, "interleave, {n} lanes");
            let [even, odd] = V::load(pairs.as_ptr()).deinterleave(V::load(pairs.as_ptr().add(n)));
            let mut split = vec![0.0f32; 2 * n];
            even.store(split.as_mut_ptr());
            odd.store(split.as_mut_ptr().add(n));
            assert_eq!(
                split,
                [a.clone(), b.clone()].concat(),
                "deinterleave, {n} lanes"
            );
        }
        unsafe {
            if host_has_avx2_fma() {
                check::<Avx2>();
                check::<Avx2Pair>();
            }
            if host_runs_avx512() {
                check::<Avx512>();
            }
        }
    }
}
