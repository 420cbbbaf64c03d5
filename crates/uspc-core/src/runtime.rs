//! Process-wide settings that make candle fast on CPU. Call [`init`] once at the top of `main`
//! (the binary, benchmarks and tests do), before any thread is spawned.
//!
//! - mimalloc is the global allocator (declared here, so every binary linking the core gets
//!   it): candle allocates a fresh buffer for every op's output, and glibc malloc returns large
//!   blocks to the OS and page-faults them back on the next op (measured 2-2.7x slower steps).
//! - mimalloc's purging is turned off for the same reason: with it on, freed large pages are
//!   decommitted after 10 ms and re-zeroed by the kernel on reuse, which profiled at a third
//!   of a TD3-Lag step. Setting `MIMALLOC_PURGE_DELAY` in the environment leaves mimalloc's
//!   own purging settings in force instead.
//! - candle asks for its thread count on every matmul; without `RAYON_NUM_THREADS` set that
//!   re-reads /proc/cpuinfo each time, so it is set once here.

use std::sync::Once;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

// mimalloc's option ids (mimalloc.h, v2 and v3 agree on these).
const MI_OPTION_PURGE_DECOMMITS: i32 = 5;
const MI_OPTION_PURGE_DELAY: i32 = 15;

static INIT: Once = Once::new();

/// Applies the settings above; later calls do nothing.
pub fn init() {
    INIT.call_once(|| {
        // An operator who sets mimalloc's own variable (e.g. a memory-bound server that
        // prefers returning freed pages to learner speed) gets mimalloc's reading of it.
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
            // SAFETY: mi_option_set only stores an integer option; valid ids, any time.
            unsafe {
                libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1);
                libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DECOMMITS, 0);
            }
        }
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            let n = std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1);
            std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        }
    });
}
