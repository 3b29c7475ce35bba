//! Which instruction-set level the native kernels use, detected once at run time.
//!
//! Binaries are built for baseline x86-64 and carry AVX2+FMA and AVX-512 versions of the hot
//! kernels, and AMX tile kernels for the linear layers' products; the highest level the CPU
//! has is picked on first use. `EREFORMER_CPU_ISA` (`amx`, `avx512`, `avx2` or `portable`)
//! caps it, so the slower paths can be measured, tested and used as a workaround on the same
//! machine; a level the CPU lacks is never chosen.
//!
//! One mechanism selects a kernel's version: a `match` on [`vector`] (the [`Vector`] level,
//! chosen once per process), written out by hand where the versions are hand-written and
//! expanded by `kernels::dispatch!` where one body is compiled for each level. Kernels that
//! take the level as an argument (the GEMM tiles, so tests can run every level) get it from
//! [`vector`] once per call at their entry point.

use std::sync::OnceLock;

/// Instruction-set levels of the native kernels, lowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// Plain Rust, vectorised by the compiler for baseline x86-64 (SSE2) or the target.
    Portable,
    /// AVX2 with FMA (x86-64-v3).
    Avx2,
    /// AVX-512 F/VL/DQ (x86-64-v4).
    Avx512,
    /// AVX-512 for the vector kernels, and the AMX-BF16 tile unit for the linear layers'
    /// products ([`super::amx`]; the OS must grant the tile state).
    Amx,
}

/// The level of the vector kernels: [`Isa`] with [`Isa::Amx`] counted as AVX-512 (the tile
/// unit multiplies the linear layers' operands; every other kernel runs on the vector units).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Vector {
    Portable,
    Avx2,
    Avx512,
}

impl Isa {
    pub fn vector(self) -> Vector {
        match self {
            Isa::Portable => Vector::Portable,
            Isa::Avx2 => Vector::Avx2,
            Isa::Avx512 | Isa::Amx => Vector::Avx512,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
            Isa::Amx => "amx",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "portable" | "none" | "baseline" => Some(Isa::Portable),
            "avx2" | "x86-64-v3" => Some(Isa::Avx2),
            "avx512" | "avx-512" | "x86-64-v4" => Some(Isa::Avx512),
            "amx" => Some(Isa::Amx),
            _ => None,
        }
    }
}

/// The highest level this CPU supports.
pub fn detected() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        if has!("avx512f") && has!("avx512vl") && has!("avx512dq") && has!("avx2") && has!("fma") {
            return if tile_unit_available() {
                Isa::Amx
            } else {
                Isa::Avx512
            };
        }
        if has!("avx2") && has!("fma") {
            return Isa::Avx2;
        }
    }
    Isa::Portable
}

/// Whether this CPU has AMX-BF16 and the OS lets this process use the tile registers
/// (asked once; the permission is per process).
pub fn tile_unit_available() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(detect_tile_unit)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect_tile_unit() -> bool {
    use std::arch::x86_64::__cpuid_count;
    let leaf7 = __cpuid_count(7, 0);
    let (amx_bf16, amx_tile) = (leaf7.edx & (1 << 22) != 0, leaf7.edx & (1 << 24) != 0);
    // The activations' split uses AVX512-BF16 (every AMX CPU so far has it).
    let vector = std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bw")
        && std::arch::is_x86_feature_detected!("avx512bf16");
    if !(amx_bf16 && amx_tile && vector) {
        return false;
    }
    // Palette 1 must offer at least eight tiles of 16 rows × 64 bytes (every AMX CPU so far).
    // Leaf 0x1D exists when AMX-TILE is reported.
    let palette = __cpuid_count(0x1D, 1);
    let (bytes_per_row, names, max_rows) = (
        palette.ebx & 0xFFFF,
        palette.ebx >> 16,
        palette.ecx & 0xFFFF,
    );
    if bytes_per_row < 64 || names < 8 || max_rows < 16 {
        return false;
    }
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: asks the kernel for the tile-data state component; no memory is passed.
    let granted = unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        )
    };
    granted == 0
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect_tile_unit() -> bool {
    false
}

/// The level the kernels use: [`detected`], capped by `EREFORMER_CPU_ISA` when it is set
/// (an unknown value is ignored with a warning on stderr, once).
pub fn isa() -> Isa {
    static ISA: OnceLock<Isa> = OnceLock::new();
    *ISA.get_or_init(|| {
        let cpu = detected();
        match std::env::var("EREFORMER_CPU_ISA") {
            Ok(v) => match Isa::parse(&v) {
                Some(cap) => cpu.min(cap),
                None => {
                    eprintln!(
                        "warning: EREFORMER_CPU_ISA={v:?} is not one of amx, avx512, avx2, portable; using {}",
                        cpu.name()
                    );
                    cpu
                }
            },
            Err(_) => cpu,
        }
    })
}

/// The vector kernels' level for this process: [`isa`]'s.
pub fn vector() -> Vector {
    isa().vector()
}

/// Whether the linear layers' products run on the tile unit ([`super::amx`]).
pub fn uses_tile_unit() -> bool {
    isa() == Isa::Amx
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_parse_and_order() {
        assert_eq!(Isa::parse("AVX2"), Some(Isa::Avx2));
        assert_eq!(Isa::parse(" avx512 "), Some(Isa::Avx512));
        assert_eq!(Isa::parse("portable"), Some(Isa::Portable));
        assert_eq!(Isa::parse("AMX"), Some(Isa::Amx));
        assert_eq!(Isa::parse("sse9"), None);
        assert!(Isa::Portable < Isa::Avx2 && Isa::Avx2 < Isa::Avx512 && Isa::Avx512 < Isa::Amx);
        assert!(isa() <= detected());
        assert_eq!(Isa::Amx.vector(), Vector::Avx512);
        assert!(Vector::Portable < Vector::Avx2 && Vector::Avx2 < Vector::Avx512);
    }
}
