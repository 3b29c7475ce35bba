//! The native path's worker threads: a rayon pool of its own whose threads flush subnormal
//! floats to zero.
//!
//! The network makes subnormal values in ordinary use: GELU of a very negative input, and the
//! softmax of the shifted-window mask (−100) give values below 1.2·10⁻³⁸. On Intel CPUs every
//! arithmetic instruction that meets one takes a microcode assist of a hundred-odd cycles; on
//! a Xeon (Sapphire Rapids class) that made a Swin-T step 1.5–1.9× slower (490 vs 700–825 ms).
//! With FTZ and DAZ set in MXCSR they are read and written as zero, which moves no result by
//! more than 10⁻³⁸, far inside the golden tolerances. MXCSR is per thread, so the setting lives
//! on this pool's threads only: a program that embeds the crate keeps IEEE subnormals on its
//! own threads and in rayon's global pool.
//!
//! The pool has rayon's default size (`RAYON_NUM_THREADS`, else one thread per logical CPU).

use std::sync::OnceLock;

/// Runs `f` on the native path's pool (its parallel loops stay on that pool).
pub fn install<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    match pool() {
        Some(pool) => pool.install(f),
        // The pool could not be built (no threads allowed): run here, with IEEE subnormals.
        None => f(),
    }
}

fn pool() -> Option<&'static rayon::ThreadPool> {
    static POOL: OnceLock<Option<rayon::ThreadPool>> = OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .thread_name(|i| format!("ereformer-cpu-{i}"))
            .start_handler(|_| flush_subnormals())
            .build()
            .ok()
    })
    .as_ref()
}

/// Sets FTZ (results) and DAZ (inputs) on the calling thread.
fn flush_subnormals() {
    #[cfg(target_arch = "x86_64")]
    {
        const FTZ: u32 = 1 << 15;
        const DAZ: u32 = 1 << 6;
        let mut csr: u32 = 0;
        // SAFETY: stores and reloads this thread's MXCSR (SSE is baseline on x86-64) with only
        // the two flush bits added.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags));
            csr |= FTZ | DAZ;
            std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, preserves_flags));
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        // FPCR.FZ (bit 24) flushes subnormal inputs and outputs of single-precision ops.
        let mut fpcr: u64;
        // SAFETY: reads and writes this thread's FPCR; only the FZ bit changes.
        unsafe {
            std::arch::asm!("mrs {}, fpcr", out(reg) fpcr);
            fpcr |= 1 << 24;
            std::arch::asm!("msr fpcr, {}", in(reg) fpcr);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pool_flushes_subnormals_and_the_caller_does_not() {
        let tiny = std::hint::black_box(1e-39f32);
        assert!(tiny.is_subnormal());
        // Out here IEEE rules hold: a subnormal survives arithmetic.
        assert!((std::hint::black_box(tiny) * std::hint::black_box(0.5)).is_subnormal());
        let (inside, workers) = install(|| {
            let inside = std::hint::black_box(tiny) * std::hint::black_box(0.5);
            use rayon::prelude::*;
            let workers: Vec<f32> = (0..64)
                .into_par_iter()
                .map(|_| std::hint::black_box(tiny) * std::hint::black_box(0.5))
                .collect();
            (inside, workers)
        });
        #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
        {
            assert_eq!(inside, 0.0);
            assert!(workers.iter().all(|&v| v == 0.0));
        }
        let _ = (inside, workers);
        assert!((std::hint::black_box(tiny) * std::hint::black_box(0.5)).is_subnormal());
    }
}
