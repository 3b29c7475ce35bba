//! The native path's worker threads: a small pool of its own whose idle workers spin briefly
//! before they sleep, and whose threads flush subnormal floats to zero.
//!
//! **Why not rayon's pool.** A step is a chain of some hundreds of parallel loops, most of
//! them short, with serial gaps of microseconds between them. Rayon's idle workers go to sleep
//! after a few rounds of looking for work, and waking one costs tens of microseconds on the
//! virtual machines this runs on, hundreds of times a step (decision 0009). Here a worker
//! that has finished a loop spins on a sequence number for a while ([`SPIN`], then
//! [`YIELD`] of yielding its core) and only then parks, so the next loop starts on every core
//! at once. Work is claimed one task at a time from a shared counter, which balances the cores
//! when one of them is slowed by a neighbour.
//!
//! **Subnormals.** The network makes subnormal values in ordinary use: GELU of a very negative
//! input, and the softmax of the shifted-window mask (−100) give values below 1.2·10⁻³⁸. On
//! Intel CPUs every arithmetic instruction that meets one takes a microcode assist of a
//! hundred-odd cycles, which on a Sapphire Rapids class Xeon made a whole step markedly slower
//! (decision 0006). With FTZ and DAZ set in MXCSR they are read and written as
//! zero, which moves no result by more than 10⁻³⁸, far inside the golden tolerances. MXCSR is
//! per thread: the workers set it once, and [`install`] sets it on the calling thread for the
//! duration of the call and then restores it, so a program that embeds the crate keeps IEEE
//! subnormals on its own threads.
//!
//! The pool has `EREFORMER_THREADS` threads (else `RAYON_NUM_THREADS`, else one per logical
//! CPU), the calling thread included. Loops started from inside a loop's task run serially
//! on that thread; loops started by two threads at once take turns.

use std::any::Any;
use std::cell::Cell;
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicPtr, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

/// How long an idle worker spins on the sequence number before it starts yielding.
const SPIN: Duration = Duration::from_micros(100);
/// How long it then yields its core (so that an oversubscribed machine still makes progress)
/// before it parks.
const YIELD: Duration = Duration::from_millis(2);

thread_local! {
    /// Set on the pool's workers, and on a caller while it runs a loop: loops started here
    /// run serially.
    static IN_LOOP: Cell<bool> = const { Cell::new(false) };
}

/// Who runs a kernel's tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Workers {
    /// Spread over the pool (when the caller is not already one of its tasks).
    Pool,
    /// The calling thread alone: the kernel is itself one task of a parallel loop.
    Caller,
}

/// Runs `f` with subnormals flushed to zero on this thread; its parallel loops run on the
/// native path's pool.
pub fn install<R>(f: impl FnOnce() -> R) -> R {
    let _flush = FlushSubnormals::set();
    f()
}

/// The number of threads a loop runs on (the caller included).
pub fn current_num_threads() -> usize {
    pool().map_or(1, |p| p.workers + 1)
}

/// `run(i)` for every `i` in `0..tasks`, spread over the pool; returns when all have run.
/// A panic in a task is raised again here: on the pool once every task has finished (they
/// may borrow the caller's stack), without a pool at once.
pub fn for_each(tasks: usize, run: impl Fn(usize) + Sync) {
    match pool() {
        Some(pool) if tasks > 1 && !IN_LOOP.get() => pool.run(tasks, &run),
        _ => (0..tasks).for_each(run),
    }
}

/// `run(index, chunk)` for every `len`-long chunk of `data` (the last one may be shorter), in
/// parallel. Neighbouring chunks are grouped into tasks, about eight per thread.
pub fn for_each_chunk_mut<T: Send>(
    data: &mut [T],
    len: usize,
    run: impl Fn(usize, &mut [T]) + Sync,
) {
    assert!(len > 0, "chunks of length 0");
    let chunks = data.len().div_ceil(len);
    let per_task = chunks.div_ceil(8 * current_num_threads()).max(1);
    let total = data.len();
    let base = SharedMut::new(data);
    for_each(chunks.div_ceil(per_task), |task| {
        for index in task * per_task..(chunks.min((task + 1) * per_task)) {
            let start = index * len;
            let end = total.min(start + len);
            // SAFETY: every index is visited by exactly one task, and chunks of distinct
            // indices are disjoint ranges inside `data`, which is borrowed mutably for the
            // whole loop.
            let chunk = unsafe { std::slice::from_raw_parts_mut(base.at(start), end - start) };
            run(index, chunk);
        }
    });
}

/// A pointer into a mutably borrowed buffer, shared by the tasks of one loop that each make
/// references only to their own, disjoint part of it (rows, chunks or tiles), joined before
/// the buffer is used again.
pub(super) struct SharedMut<T>(*mut T);

// SAFETY: the tasks only access disjoint parts of the buffer through it (each user states
// which), and `T` is `Send`, so handing those parts to other threads is sound.
unsafe impl<T: Send> Sync for SharedMut<T> {}

impl<T> SharedMut<T> {
    /// The tasks' shared view of `data`; its pointers are valid while `data`'s borrow lasts.
    pub(super) fn new(data: &mut [T]) -> Self {
        Self(data.as_mut_ptr())
    }

    /// The element pointer `offset` elements in (a method, so that closures capture `self`
    /// whole and not its raw pointer field). Dereferencing it is the caller's to justify.
    pub(super) fn at(&self, offset: usize) -> *mut T {
        self.0.wrapping_add(offset)
    }
}

/// One parallel loop: `run(i)` for `i` in `0..tasks`, claimed one at a time.
struct Job<'a> {
    run: &'a (dyn Fn(usize) + Sync),
    tasks: usize,
    next: AtomicUsize,
    panic: Mutex<Option<Box<dyn Any + Send>>>,
}

impl Job<'_> {
    /// Claims and runs tasks until none are left; the first panic is kept for the caller.
    fn work(&self) {
        loop {
            let i = self.next.fetch_add(1, Ordering::Relaxed);
            if i >= self.tasks {
                return;
            }
            if let Err(payload) = catch_unwind(AssertUnwindSafe(|| (self.run)(i))) {
                lock(&self.panic).get_or_insert(payload);
            }
        }
    }
}

/// Keeps a field on a cache line of its own (the caller and the workers write different ones).
#[repr(align(128))]
struct Line<T>(T);

struct Pool {
    /// Helper threads; the calling thread is one more.
    workers: usize,
    /// The loop being run, or null. Its lifetime is the caller's: see [`Pool::run`].
    job: Line<AtomicPtr<Job<'static>>>,
    /// Bumped each time a loop is published; idle workers watch it.
    seq: Line<AtomicU64>,
    /// Workers that may hold a pointer to the current job.
    in_job: Line<AtomicUsize>,
    /// Parked workers, changed under `park`.
    sleepers: AtomicUsize,
    park: Mutex<()>,
    wake: Condvar,
    /// One loop at a time (two threads running the network at once take turns).
    region: Mutex<()>,
}

impl Pool {
    fn run(&'static self, tasks: usize, run: &(dyn Fn(usize) + Sync)) {
        let _region = lock(&self.region);
        let job = Job {
            run,
            tasks,
            next: AtomicUsize::new(0),
            panic: Mutex::new(None),
        };
        // The job lives on this stack frame: it is retracted below, and this frame is not
        // left before no worker can still see it (`in_job` back to 0 after the retraction).
        // `Job::work` catches panics, so nothing in between unwinds.
        let ptr = &job as *const Job<'_> as *mut Job<'static>;
        self.job.0.store(ptr, Ordering::SeqCst);
        self.seq.0.fetch_add(1, Ordering::SeqCst);
        if self.sleepers.load(Ordering::SeqCst) > 0 {
            let _park = lock(&self.park);
            self.wake.notify_all();
        }
        IN_LOOP.set(true);
        job.work();
        IN_LOOP.set(false);
        self.job.0.store(std::ptr::null_mut(), Ordering::SeqCst);
        let mut backoff = Backoff::new();
        while self.in_job.0.load(Ordering::SeqCst) != 0 {
            // The workers are inside a task: wait for them, never park.
            if !backoff.wait() {
                std::thread::yield_now();
            }
        }
        let panic = job.panic.into_inner().unwrap_or_else(|e| e.into_inner());
        if let Some(payload) = panic {
            resume_unwind(payload);
        }
    }

    fn worker(&'static self) {
        let _flush = FlushSubnormals::set();
        IN_LOOP.set(true);
        let mut seen = 0;
        loop {
            seen = self.next_seq(seen);
            // Announce before looking: a caller that retracts the job after this load waits
            // for `in_job` to fall back to 0 (all SeqCst, so the two orders agree).
            self.in_job.0.fetch_add(1, Ordering::SeqCst);
            let job = self.job.0.load(Ordering::SeqCst);
            if !job.is_null() {
                // SAFETY: non-null after the announcement, so the caller is still inside
                // `run` and keeps the job alive until this worker leaves.
                unsafe { (*job).work() };
            }
            self.in_job.0.fetch_sub(1, Ordering::SeqCst);
        }
    }

    /// Waits for a sequence number other than `seen`: spinning, then yielding, then parked.
    fn next_seq(&self, seen: u64) -> u64 {
        let mut backoff = Backoff::new();
        loop {
            let now = self.seq.0.load(Ordering::SeqCst);
            if now != seen {
                return now;
            }
            if !backoff.wait() {
                let mut park = lock(&self.park);
                self.sleepers.fetch_add(1, Ordering::SeqCst);
                // A caller that bumped `seq` before this load saw `sleepers` > 0 and takes
                // `park` to notify, which it can only do once this thread waits.
                while self.seq.0.load(Ordering::SeqCst) == seen {
                    park = self.wake.wait(park).unwrap_or_else(|e| e.into_inner());
                }
                self.sleepers.fetch_sub(1, Ordering::SeqCst);
                drop(park);
                backoff = Backoff::new();
            }
        }
    }
}

/// Spins for [`SPIN`], then yields until [`YIELD`]; `wait` says `false` once that is over.
struct Backoff {
    start: Instant,
    rounds: u32,
}

impl Backoff {
    fn new() -> Self {
        Self {
            start: Instant::now(),
            rounds: 0,
        }
    }

    fn wait(&mut self) -> bool {
        self.rounds = self.rounds.wrapping_add(1);
        // Reading the clock costs tens of nanoseconds: look at it every 64 rounds.
        if self.rounds % 64 != 0 {
            std::hint::spin_loop();
            return true;
        }
        let elapsed = self.start.elapsed();
        if elapsed < SPIN {
            std::hint::spin_loop();
        } else if elapsed < SPIN + YIELD {
            std::thread::yield_now();
        } else {
            return false;
        }
        true
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // The mutexes guard no invariant a panic could break.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn threads_wanted() -> usize {
    ["EREFORMER_THREADS", "RAYON_NUM_THREADS"]
        .iter()
        .find_map(|key| std::env::var(key).ok()?.trim().parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// The pool, started on first use; `None` when no thread could be started (or one is
/// wanted), and loops then run on the caller.
fn pool() -> Option<&'static Pool> {
    static POOL: OnceLock<Option<&'static Pool>> = OnceLock::new();
    *POOL.get_or_init(|| {
        let workers = threads_wanted() - 1;
        if workers == 0 {
            return None;
        }
        let pool: &'static Pool = Box::leak(Box::new(Pool {
            workers,
            job: Line(AtomicPtr::new(std::ptr::null_mut())),
            seq: Line(AtomicU64::new(0)),
            in_job: Line(AtomicUsize::new(0)),
            sleepers: AtomicUsize::new(0),
            park: Mutex::new(()),
            wake: Condvar::new(),
            region: Mutex::new(()),
        }));
        for i in 0..workers {
            let spawned = std::thread::Builder::new()
                .name(format!("ereformer-cpu-{i}"))
                .spawn(move || pool.worker());
            if spawned.is_err() {
                // Tasks are claimed, not assigned: fewer workers only means less help. None
                // at all means running serially.
                return (i > 0).then_some(pool);
            }
        }
        Some(pool)
    })
}

/// Sets FTZ (results) and DAZ (inputs) on this thread until dropped, then puts back what was
/// there.
struct FlushSubnormals {
    #[cfg_attr(
        any(miri, not(any(target_arch = "x86_64", target_arch = "aarch64"))),
        allow(dead_code)
    )]
    saved: u64,
}

impl FlushSubnormals {
    fn set() -> Self {
        // Miri has no floating-point control register to set (nor inline assembly).
        #[cfg(all(target_arch = "x86_64", not(miri)))]
        {
            const FTZ: u32 = 1 << 15;
            const DAZ: u32 = 1 << 6;
            let mut csr: u32 = 0;
            // SAFETY: stores and reloads this thread's MXCSR (SSE is baseline on x86-64) with
            // only the two flush bits added.
            unsafe {
                std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags));
                let flushed = csr | FTZ | DAZ;
                std::arch::asm!("ldmxcsr [{}]", in(reg) &flushed, options(nostack, preserves_flags));
            }
            Self { saved: csr as u64 }
        }
        #[cfg(all(target_arch = "aarch64", not(miri)))]
        {
            // FPCR.FZ (bit 24) flushes subnormal inputs and outputs of single-precision ops.
            let fpcr: u64;
            // SAFETY: reads and writes this thread's FPCR; only the FZ bit changes.
            unsafe {
                std::arch::asm!("mrs {}, fpcr", out(reg) fpcr);
                std::arch::asm!("msr fpcr, {}", in(reg) fpcr | (1 << 24));
            }
            Self { saved: fpcr }
        }
        #[cfg(any(miri, not(any(target_arch = "x86_64", target_arch = "aarch64"))))]
        Self { saved: 0 }
    }
}

impl Drop for FlushSubnormals {
    fn drop(&mut self) {
        #[cfg(all(target_arch = "x86_64", not(miri)))]
        {
            let csr = self.saved as u32;
            // SAFETY: puts back the MXCSR value read in `set`.
            unsafe {
                std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, preserves_flags));
            }
        }
        #[cfg(all(target_arch = "aarch64", not(miri)))]
        {
            // SAFETY: puts back the FPCR value read in `set`.
            unsafe {
                std::arch::asm!("msr fpcr, {}", in(reg) self.saved);
            }
        }
    }
}

/// Runs the tasks of a product cut into `row_blocks` blocks of rows × groups of `units` column
/// units (a group holds a multiple of `multiple` units): `run(row_block, units of the group)`.
/// On the [`Workers::Pool`] and with at least 2²¹ flops (`flop`), as many tasks as keep
/// every worker busy twice over, splitting the columns only when the row blocks are too few;
/// else serially.
pub(super) fn for_each_task(
    workers: Workers,
    flop: usize,
    row_blocks: usize,
    units: usize,
    multiple: usize,
    run: impl Fn(usize, std::ops::Range<usize>) + Sync,
) {
    let workers = if workers == Workers::Pool && flop >= 1 << 21 {
        current_num_threads()
    } else {
        1
    };
    let groups = (2 * workers).div_ceil(row_blocks).clamp(1, units);
    let per_group = units.div_ceil(groups).next_multiple_of(multiple);
    let groups = units.div_ceil(per_group);
    let task = |t: usize| {
        let (rb, g) = (t / groups, t % groups);
        run(rb, g * per_group..((g + 1) * per_group).min(units));
    };
    let tasks = row_blocks * groups;
    if workers > 1 && tasks > 1 {
        for_each(tasks, task);
    } else {
        (0..tasks).for_each(task);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicU32;

    #[test]
    #[cfg_attr(
        miri,
        ignore = "Miri has no floating-point control register to flush with"
    )]
    fn the_pool_flushes_subnormals_and_the_caller_only_inside_install() {
        let tiny = std::hint::black_box(1e-39f32);
        assert!(tiny.is_subnormal());
        // Out here IEEE rules hold: a subnormal survives arithmetic.
        assert!((std::hint::black_box(tiny) * std::hint::black_box(0.5)).is_subnormal());
        let (inside, workers) = install(|| {
            let inside = std::hint::black_box(tiny) * std::hint::black_box(0.5);
            let mut workers = vec![1.0f32; 4096];
            for_each_chunk_mut(&mut workers, 1, |_, v| {
                v[0] = std::hint::black_box(tiny) * std::hint::black_box(0.5);
            });
            (inside, workers)
        });
        #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
        {
            assert_eq!(inside, 0.0);
            assert!(workers.iter().all(|&v| v == 0.0));
        }
        let _ = (inside, workers);
        // And the caller's own setting is back.
        assert!((std::hint::black_box(tiny) * std::hint::black_box(0.5)).is_subnormal());
    }

    #[test]
    fn every_chunk_is_visited_once_the_last_one_short() {
        for (len, size) in [(1, 1), (7, 3), (64, 1000), (1000, 64), (5, 100_003)] {
            let mut data = vec![0u32; size];
            let calls = AtomicU32::new(0);
            for_each_chunk_mut(&mut data, len, |index, chunk| {
                calls.fetch_add(1, Ordering::Relaxed);
                assert_eq!(chunk.len(), len.min(size - index * len), "chunk {index}");
                for (j, v) in chunk.iter_mut().enumerate() {
                    *v += (index * len + j) as u32 + 1;
                }
            });
            assert_eq!(calls.into_inner() as usize, size.div_ceil(len));
            assert!(data.iter().enumerate().all(|(i, &v)| v == i as u32 + 1));
        }
        let mut empty: [u8; 0] = [];
        for_each_chunk_mut(&mut empty, 4, |_, _| panic!("no chunk in an empty slice"));
    }

    #[test]
    fn nested_and_concurrent_loops_finish() {
        // Loops inside a task run serially on its thread; loops from several threads take
        // turns on the pool. Either way every task runs once.
        let total = AtomicU32::new(0);
        std::thread::scope(|scope| {
            for _ in 0..3 {
                scope.spawn(|| {
                    for _ in 0..50 {
                        for_each(16, |_| {
                            for_each(8, |_| {
                                total.fetch_add(1, Ordering::Relaxed);
                            })
                        });
                    }
                });
            }
        });
        assert_eq!(total.into_inner(), 3 * 50 * 16 * 8);
    }

    #[test]
    fn a_panicking_task_panics_the_caller_after_the_others_ran() {
        let ran = AtomicU32::new(0);
        let caught = catch_unwind(AssertUnwindSafe(|| {
            for_each(64, |i| {
                ran.fetch_add(1, Ordering::Relaxed);
                if i == 17 {
                    panic!("task 17 fails");
                }
            })
        }));
        let payload = caught.expect_err("the panic reaches the caller");
        assert_eq!(payload.downcast_ref::<&str>(), Some(&"task 17 fails"));
        // Without a pool (one thread) the loop stops at the failing task.
        let want = if current_num_threads() > 1 { 64 } else { 18 };
        assert_eq!(ran.into_inner(), want);
        // The pool still works afterwards.
        let after = AtomicU32::new(0);
        for_each(10, |_| {
            after.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(after.into_inner(), 10);
    }
}
