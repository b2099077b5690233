//! Which of tract's matrix kernels the engine runs on this CPU.
//!
//! tract-linalg 0.23 picks its AVX-512 f32 kernels wherever the CPU has AVX-512. On every CPU with
//! AVX-512 this project has run on, Intel and AMD alike, its 256-bit FMA kernels run our networks
//! faster: one thread, `TRACT_CPU_ISA=-avx512f` against tract's default, interleaved with
//! onnxruntime (`scripts/bench_core.py`, minimum of each engine's runs):
//!
//! | 2-core machine | derain.onnx | pilotnet.onnx |
//! |---|---:|---:|
//! | Intel Xeon, AVX-512 + AVX512-BF16 + AMX (2026-12-15) | 25.6 → 21.4 ms | 2.09 → 1.81 ms |
//! | Intel Xeon, AVX-512, no BF16 (2026-12-17) | 31.1 → 25.7 ms | 2.74 → 2.13 ms |
//! | AMD EPYC, AVX-512 + AVX512-BF16 (Zen 4, 2026-12-20) | 29.2 → 17.6 ms | 2.61 → 1.55 ms |
//!
//! The per-node profile (`examples/op_profile`, `DERAIN_PROFILE_NODES=1`) says where: for the
//! 1×1 convolutions and the output layer, whose matrix products have the pixels as rows, the
//! AVX-512 cost model picks tall tiles (`40x2`, `80x2`) whose run-time packing of the activations
//! takes 2-4× as long as that of the FMA model's picks (`24x4`, `16x6`), and the strided encoder
//! convolutions reach 11 GFLOP/s with `avx512 16x12` against 16 with `fma 16x6`. So on a CPU with
//! AVX-512 the engine takes AVX-512 out of tract's kernel pool, once per process, before the first
//! plan (tract reads its instruction set once); without AVX-512 tract's choice stands. The
//! deployer's word wins: with `TRACT_CPU_ISA` in the environment, or `DERAIN_TRACT_AVX512=1`,
//! nothing is changed. Both kernel families are exact fp32, so outputs agree within the parity
//! tests' 1e-4.

use std::sync::OnceLock;

/// What the engine did to tract's kernel pool in this process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelPolicy {
    /// tract's own choice: a CPU without AVX-512, or the deployer chose.
    TractDefault,
    /// AVX-512 taken out of tract's pool: its 256-bit FMA kernels run (`TRACT_CPU_ISA=-avx512f`).
    FmaOnAvx512,
}

impl std::fmt::Display for KernelPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            KernelPolicy::TractDefault => "tract's default kernels",
            KernelPolicy::FmaOnAvx512 => "tract's 256-bit FMA kernels (its AVX-512 ones off)",
        })
    }
}

/// The decision, apart from the machine it is made on (so it can be tested anywhere).
fn choose(host_avx512f: bool, deployer_isa: bool, keep_avx512: bool) -> KernelPolicy {
    if host_avx512f && !deployer_isa && !keep_avx512 {
        KernelPolicy::FmaOnAvx512
    } else {
        KernelPolicy::TractDefault
    }
}

#[cfg(target_arch = "x86_64")]
fn host_avx512f() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

#[cfg(not(target_arch = "x86_64"))]
fn host_avx512f() -> bool {
    false
}

/// Applies the policy once per process (before tract probes the CPU) and says which it is.
/// Every model load calls it; calling it again returns the first answer.
pub fn apply_kernel_policy() -> KernelPolicy {
    static APPLIED: OnceLock<KernelPolicy> = OnceLock::new();
    *APPLIED.get_or_init(|| {
        let keep = std::env::var("DERAIN_TRACT_AVX512").is_ok_and(|v| v == "1");
        let policy = choose(
            host_avx512f(),
            std::env::var_os("TRACT_CPU_ISA").is_some(),
            keep,
        );
        if policy == KernelPolicy::FmaOnAvx512 {
            tract_onnx::tract_core::knobs::set_str("TRACT_CPU_ISA", "-avx512f");
        }
        policy
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cpu_with_avx512_and_no_deployer_choice_drops_avx512() {
        assert_eq!(choose(true, false, false), KernelPolicy::FmaOnAvx512);
        assert_eq!(choose(true, true, false), KernelPolicy::TractDefault);
        assert_eq!(choose(true, false, true), KernelPolicy::TractDefault);
        assert_eq!(choose(false, false, false), KernelPolicy::TractDefault);
    }

    #[test]
    fn the_policy_is_decided_once() {
        assert_eq!(apply_kernel_policy(), apply_kernel_policy());
    }
}
