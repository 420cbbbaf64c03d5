//! # uspc-runtime: process-wide settings that make candle fast on CPU
//!
//! Linked by binaries only: `uspc` (which calls [`init_with_threads`] at the top of `main`,
//! before any thread is spawned), the benchmarks (which call [`init`]) and the test binaries
//! (which link it for the allocator). A library crate never depends on it, so the allocator
//! is the binary's choice.
//!
//! - mimalloc is the global allocator (declared here, so every binary linking the core gets
//!   it): candle allocates a fresh buffer for every op's output, and glibc malloc returns large
//!   blocks to the OS and page-faults them back on the next op (measured 2-2.7x slower steps).
//! - mimalloc returns freed pages to the OS only after they sat unused for a second, not the
//!   default 10 ms: with 10 ms, the learner's freed large buffers were decommitted between
//!   steps and re-zeroed by the kernel on reuse, which profiled at a third of a TD3-Lag step.
//!   Never purging (as before) was as fast but let a server's RSS grow under load by every
//!   thread's freed pages (`uspc bench --soak`: 8.3 MiB/min, against 1.1 with the second's
//!   delay); update steps measured the same with both. Setting `MIMALLOC_PURGE_DELAY` in the
//!   environment leaves mimalloc's own reading of it in force.
//! - candle asks for its thread count on every matmul; without `RAYON_NUM_THREADS` set that
//!   re-reads /proc/cpuinfo each time, so it is set once here.

use std::sync::Once;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

// mimalloc's option id (mimalloc.h, v2 and v3 agree on it).
const MI_OPTION_PURGE_DELAY: i32 = 15;

/// Milliseconds a freed page stays committed before mimalloc may return it.
const PURGE_DELAY_MS: std::ffi::c_long = 1000;

static INIT: Once = Once::new();

/// Applies the settings above; later calls do nothing.
pub fn init() {
    init_with_threads(None);
}

/// [`init`] with the size of the thread pool every learner and inference pass shares
/// (rayon's global pool, which candle's matmuls use too): `threads` if given, else
/// `RAYON_NUM_THREADS` if set, else every core. Learners calling into one pool queue their
/// work in one FIFO, so several runs take turns on the cores instead of each spawning its own
/// threads. Only the first call in a process has an effect.
pub fn init_with_threads(threads: Option<usize>) {
    INIT.call_once(|| {
        if let Some(n) = threads {
            std::env::set_var("RAYON_NUM_THREADS", n.max(1).to_string());
        }
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
            // SAFETY: mi_option_set only stores an integer option; a valid id, any time.
            unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, PURGE_DELAY_MS) };
        }
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            let n = std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1);
            std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        }
    });
}
