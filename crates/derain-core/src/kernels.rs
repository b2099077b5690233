//! Which of tract's matrix kernels the engine runs on this CPU.
//!
//! tract-linalg 0.23 picks its AVX-512 f32 kernels wherever the CPU has AVX-512. On the CPUs with
//! AVX-512 this project ran on before Zen 5, Intel and AMD alike, its 256-bit FMA kernels ran our
//! networks faster: one thread, `TRACT_CPU_ISA=-avx512f` against tract's default, interleaved with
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
//!
//! AMD's Zen 5 (family 26) is the exception measured so far: its cores execute 512-bit
//! multiply-adds at full width (Zen 4 splits each in two halves), and there tract's AVX-512
//! kernels ran every remaining product of the shipped deraining model faster: the seven
//! `OptMatMul` nodes together 20-25% less in each of four alternating pairs of runs (0.74 → 0.59,
//! 0.73 → 0.58, 0.68 → 0.51, 0.45 → 0.36 ms, the host's speed moving between pairs; node profile,
//! 2026-12-25; the direct ops do the rest of the network). So AMD family 26 and later keep tract's
//! choice.

use std::sync::OnceLock;

/// What the engine did to tract's kernel pool in this process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelPolicy {
    /// tract's own choice: a CPU without AVX-512, or the deployer chose.
    TractDefault,
    /// tract's own choice on a CPU whose full-width AVX-512 ran its AVX-512 kernels faster (Zen 5).
    TractAvx512FullWidth,
    /// AVX-512 taken out of tract's pool: its 256-bit FMA kernels run (`TRACT_CPU_ISA=-avx512f`).
    FmaOnAvx512,
}

impl std::fmt::Display for KernelPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            KernelPolicy::TractDefault => "tract's default kernels",
            KernelPolicy::TractAvx512FullWidth => {
                "tract's default kernels (AVX-512, kept on this full-width AVX-512 CPU)"
            }
            KernelPolicy::FmaOnAvx512 => "tract's 256-bit FMA kernels (its AVX-512 ones off)",
        })
    }
}

/// What the policy reads of the CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct HostCpu {
    avx512f: bool,
    /// AMD family 26 (Zen 5) or later: 512-bit multiply-adds at full width, as on the EPYC measured
    /// (Zen 5's mobile parts are said to split them in halves as Zen 4 does; none has run here).
    full_width_avx512: bool,
}

/// The decision, apart from the machine it is made on (so it can be tested anywhere).
fn choose(host: HostCpu, deployer_isa: bool, keep_avx512: bool) -> KernelPolicy {
    if !host.avx512f || deployer_isa || keep_avx512 {
        KernelPolicy::TractDefault
    } else if host.full_width_avx512 {
        KernelPolicy::TractAvx512FullWidth
    } else {
        KernelPolicy::FmaOnAvx512
    }
}

/// AMD's family as CPUID leaf 1 gives it (base family plus extended family), where the vendor is
/// AMD; `None` on other vendors.
#[cfg(target_arch = "x86_64")]
fn amd_family() -> Option<u32> {
    use std::arch::x86_64::__cpuid;
    // SAFETY: CPUID leaves 0 and 1 exist on every x86_64 CPU. (`__cpuid` is a safe function on
    // newer compilers, an unsafe one on the MSRV: hence the allow.)
    #[allow(unused_unsafe)]
    let (vendor, signature) = unsafe { (__cpuid(0), __cpuid(1).eax) };
    let amd = [vendor.ebx, vendor.edx, vendor.ecx]
        .iter()
        .flat_map(|r| r.to_le_bytes())
        .eq(*b"AuthenticAMD");
    let base = (signature >> 8) & 0xf;
    let extended = if base == 0xf {
        (signature >> 20) & 0xff
    } else {
        0
    };
    amd.then_some(base + extended)
}

#[cfg(target_arch = "x86_64")]
fn host_cpu() -> HostCpu {
    HostCpu {
        avx512f: std::arch::is_x86_feature_detected!("avx512f"),
        full_width_avx512: amd_family().is_some_and(|family| family >= 26),
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn host_cpu() -> HostCpu {
    HostCpu {
        avx512f: false,
        full_width_avx512: false,
    }
}

/// Applies the policy once per process (before tract probes the CPU) and says which it is.
/// Every model load calls it; calling it again returns the first answer.
pub fn apply_kernel_policy() -> KernelPolicy {
    static APPLIED: OnceLock<KernelPolicy> = OnceLock::new();
    *APPLIED.get_or_init(|| {
        let keep = std::env::var("DERAIN_TRACT_AVX512").is_ok_and(|v| v == "1");
        let policy = choose(
            host_cpu(),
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
        use KernelPolicy::*;
        // (avx512f, full width, TRACT_CPU_ISA set, DERAIN_TRACT_AVX512=1) → policy
        let cases = [
            ((true, false, false, false), FmaOnAvx512),
            ((true, false, true, false), TractDefault),
            ((true, false, false, true), TractDefault),
            ((false, false, false, false), TractDefault),
            ((true, true, false, false), TractAvx512FullWidth),
            ((true, true, true, false), TractDefault),
        ];
        for ((avx512f, full_width_avx512, isa, keep), want) in cases {
            let host = HostCpu {
                avx512f,
                full_width_avx512,
            };
            assert_eq!(
                choose(host, isa, keep),
                want,
                "{host:?} isa {isa} keep {keep}"
            );
        }
    }

    /// The family read from CPUID matches the one the kernel reports in /proc/cpuinfo.
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    #[test]
    fn amd_family_agrees_with_proc_cpuinfo() {
        let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") else {
            return;
        };
        let field = |name: &str| {
            info.lines()
                .find(|l| l.split(':').next().is_some_and(|k| k.trim() == name))
                .and_then(|l| l.split(':').nth(1))
                .map(|v| v.trim().to_owned())
        };
        let family = field("cpu family").and_then(|f| f.parse::<u32>().ok());
        match field("vendor_id").as_deref() {
            Some("AuthenticAMD") => assert_eq!(amd_family(), family),
            Some(_) => assert_eq!(amd_family(), None),
            None => {}
        }
    }

    #[test]
    fn the_policy_is_decided_once() {
        assert_eq!(apply_kernel_policy(), apply_kernel_policy());
    }
}
