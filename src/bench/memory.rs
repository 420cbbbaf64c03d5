//! Where a process's resident memory is, for the soak: the kernel's RSS split into anonymous
//! memory (the heaps: mimalloc for Rust, glibc malloc for SQLite's C code; thread stacks),
//! file-backed pages (code, mapped files) and shared memory (SQLite's WAL index), the thread
//! count, glibc's arenas and SQLite's own count of its allocations.

use serde::Serialize;

/// One reading, MiB (threads aside).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct MemorySample {
    /// Seconds since the soak's clock started.
    pub t: f64,
    /// Resident set size.
    pub rss: f64,
    /// Of it, anonymous memory: heaps and stacks.
    pub rss_anon: f64,
    /// Of it, pages of mapped files (the binary's code among them).
    pub rss_file: f64,
    /// Of it, shared memory.
    pub rss_shmem: f64,
    /// Threads of the process.
    pub threads: u64,
    /// Obtained by glibc malloc from the OS, all arenas (in use plus free).
    pub libc_heap: f64,
    /// Of that, free inside glibc's arenas.
    pub libc_free: f64,
    /// Live SQLite allocations (page caches, statements), part of `libc_heap`.
    pub sqlite: f64,
}

const MIB: f64 = 1024.0 * 1024.0;

impl MemorySample {
    /// Reads everything now.
    pub fn now(t: f64) -> Self {
        let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
        let kib = |name: &str| status_field(&status, name);
        let (libc_heap, libc_free) = libc_heap();
        Self {
            t,
            rss: kib("VmRSS:") / 1024.0,
            rss_anon: kib("RssAnon:") / 1024.0,
            rss_file: kib("RssFile:") / 1024.0,
            rss_shmem: kib("RssShmem:") / 1024.0,
            threads: kib("Threads:") as u64,
            libc_heap,
            libc_free,
            // SAFETY: sqlite3_memory_used only reads SQLite's global counter; any thread.
            sqlite: unsafe { libsqlite3_sys::sqlite3_memory_used() } as f64 / MIB,
        }
    }
}

/// A number from /proc/self/status (kB for sizes; 0 where absent, as off Linux).
fn status_field(status: &str, name: &str) -> f64 {
    status
        .lines()
        .find_map(|l| l.strip_prefix(name))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .unwrap_or(0.0)
}

/// glibc's arenas: (bytes obtained from the OS, bytes free inside them), MiB.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn libc_heap() -> (f64, f64) {
    // SAFETY: mallinfo2 only reads glibc's arena statistics.
    let m = unsafe { libc::mallinfo2() };
    ((m.arena + m.hblkhd) as f64 / MIB, m.fordblks as f64 / MIB)
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn libc_heap() -> (f64, f64) {
    (0.0, 0.0)
}
