//! The transition log on a simulated file system (`sim.rs`): random cycles of appends, group
//! commits, checkpoints and injected failures, each ended by a crash or a power loss, checking
//! after every reopen that no acknowledged record is lost, duplicated or altered.
//!
//! `USPC_WAL_FUZZ_SEED` picks the seed (a fixed one by default), `USPC_WAL_FUZZ_CYCLES` the
//! number of cycles (1000 by default). Every failure names the seed and the cycle.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::vfs::sim::{SimFs, SimOp};

const DEFAULT_SEED: u64 = 0x005e_ed0f_1a57;

fn env_u64(name: &str) -> Option<u64> {
    let v = std::env::var(name).ok()?;
    let v = v.trim();
    match v.strip_prefix("0x") {
        Some(hex) => u64::from_str_radix(hex, 16).ok(),
        None => v.parse().ok(),
    }
}

/// A bit flipped on the disk before a reopen.
#[derive(Debug, Clone)]
struct Flip {
    path: PathBuf,
    byte: usize,
    bit: u8,
    lsn: u64,
    /// In the length field of the newest segment's last whole record: the one damage the log
    /// documents it cannot tell from a torn write (it may cut that record as torn).
    ambiguous: bool,
}

/// What the test knows.
struct Model {
    /// The stored checkpoint's floor: records before it need not survive.
    floor: u64,
    /// Records at or above the floor the log has promised are durable.
    acked: BTreeMap<u64, Vec<u8>>,
    /// The payload last appended at each LSN.
    appended: BTreeMap<u64, Vec<u8>>,
    /// Appended this cycle, not yet acked.
    pending: Vec<u64>,
}

impl Model {
    fn ack_pending(&mut self) {
        for lsn in self.pending.drain(..) {
            if lsn >= self.floor {
                self.acked.insert(lsn, self.appended[&lsn].clone());
            }
        }
    }
}

fn open(sim: &Arc<SimFs>, dir: &Path, floor: u64) -> Result<(Wal, Vec<Record>)> {
    let mut got = Vec::new();
    let fs: Arc<dyn Fs> = sim.clone();
    let wal = Wal::open_with(fs, dir, floor, |r| {
        got.push(r);
        Ok(())
    })?;
    Ok((wal, got))
}

/// Checks a successful reopen against the model, then takes what it replayed as acked (open
/// flushed it). `lost` is the one acked LSN allowed to be missing.
fn check_replay(m: &mut Model, wal: &Wal, got: &[Record], lost: Option<u64>, ctx: &str) {
    for (i, r) in got.iter().enumerate() {
        assert_eq!(
            r.lsn,
            m.floor + i as u64,
            "{ctx}: replayed LSNs not consecutive from the floor {}: {:?}",
            m.floor,
            got.iter().map(|r| r.lsn).collect::<Vec<_>>()
        );
        assert_eq!(
            m.appended.get(&r.lsn),
            Some(&r.payload),
            "{ctx}: record {} replayed with a payload never appended there",
            r.lsn
        );
    }
    let end = m.floor + got.len() as u64;
    for (lsn, payload) in &m.acked {
        if *lsn < m.floor || Some(*lsn) == lost {
            continue;
        }
        assert!(
            *lsn < end,
            "{ctx}: acked record {lsn} lost: the log replayed {} to {}",
            m.floor,
            end - 1
        );
        assert_eq!(
            &got[(lsn - m.floor) as usize].payload,
            payload,
            "{ctx}: acked record {lsn} altered"
        );
    }
    assert_eq!(
        wal.next_lsn(),
        end,
        "{ctx}: numbering does not continue after the replay"
    );
    assert!(wal.healthy().is_ok(), "{ctx}: a reopened log is unhealthy");
    m.acked = got.iter().map(|r| (r.lsn, r.payload.clone())).collect();
    m.pending.clear();
}

/// Picks a whole record on the disk and flips one of its bits.
fn flip_a_record(sim: &SimFs, dir: &Path, rng: &mut ChaCha8Rng) -> Option<Flip> {
    let segs = segments_in(sim, dir).ok()?;
    let mut records = Vec::new();
    for (i, (_, path)) in segs.iter().enumerate() {
        let bytes = sim.durable(path)?;
        let mut at = SEGMENT_MAGIC.len();
        let first = records.len();
        while let record::Read::Record(r, after) = record::decode(&bytes, at) {
            records.push((path.clone(), at, after - at, r.lsn, false));
            at = after;
        }
        if i + 1 == segs.len() && records.len() > first {
            if let Some(last) = records.last_mut() {
                last.4 = true;
            }
        }
    }
    if records.is_empty() {
        return None;
    }
    let (path, at, len, lsn, last) = records.swap_remove(rng.random_range(0..records.len()));
    let offset = rng.random_range(0..len);
    let bit = rng.random_range(0..8u8);
    let flip = Flip {
        path,
        byte: at + offset,
        bit,
        lsn,
        ambiguous: last && offset < 4,
    };
    sim.flip_bit(&flip.path, flip.byte, flip.bit)
        .then_some(flip)
}

/// Appends one small random record, returning its LSN.
fn append_one(wal: &Wal, m: &mut Model, rng: &mut ChaCha8Rng, ctx: &str) -> u64 {
    let len = rng.random_range(0..24);
    let payload: Vec<u8> = (0..len).map(|_| rng.random()).collect();
    let lsn = wal
        .append(&payload)
        .unwrap_or_else(|e| panic!("{ctx}: append failed: {e}"));
    m.appended.insert(lsn, payload);
    m.pending.push(lsn);
    lsn
}

/// Injects one failure and checks the log reports it and then refuses everything.
fn inject(wal: &Wal, sim: &SimFs, m: &mut Model, rng: &mut ChaCha8Rng, ctx: &str) {
    let failed = match rng.random_range(0..5) {
        0 => {
            sim.fail_next(SimOp::Write);
            wal.append(b"doomed").map(|_| ())
        }
        1 => {
            let lsn = append_one(wal, m, rng, ctx);
            sim.fail_next(SimOp::Sync);
            wal.sync_through(lsn)
        }
        2 => {
            sim.fail_next(SimOp::Sync);
            wal.roll().map(|_| ())
        }
        3 => {
            sim.fail_next(SimOp::Write);
            wal.roll().map(|_| ())
        }
        _ => {
            sim.fail_next(SimOp::SyncDir);
            wal.roll().map(|_| ())
        }
    };
    assert!(
        failed.is_err(),
        "{ctx}: an injected failure went unreported"
    );
    assert!(wal.healthy().is_err(), "{ctx}: healthy after a failure");
    assert!(
        wal.append(b"after").is_err(),
        "{ctx}: a failed log took a record"
    );
    assert!(
        wal.sync_through(0).is_err(),
        "{ctx}: a failed log reported records as synced"
    );
    assert!(wal.roll().is_err(), "{ctx}: a failed log rolled");
}

/// What a fuzz run did, to see that it exercised each path.
#[derive(Debug, Default)]
struct Stats {
    crashes: u64,
    power_losses: u64,
    failures: u64,
    checkpoints: u64,
    flips_refused: u64,
    flips_cut_as_torn: u64,
    highest_acked_lsn: u64,
    most_acked_at_once: usize,
}

fn fuzz(seed: u64, cycles: u64) -> Stats {
    let mut stats = Stats::default();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let sim = Arc::new(SimFs::new(seed ^ 0x9e37_79b9_7f4a_7c15));
    let dir = Path::new("/sim/run/wal");
    let mut m = Model {
        floor: 1,
        acked: BTreeMap::new(),
        appended: BTreeMap::new(),
        pending: Vec::new(),
    };
    let mut flip: Option<Flip> = None;
    let mut ends = String::new();
    for cycle in 0..cycles {
        let ctx = format!("seed {seed:#x} (USPC_WAL_FUZZ_SEED) cycle {cycle}, after [{ends}]");
        let wal = match (open(&sim, dir, m.floor), flip.take()) {
            (Ok((wal, got)), None) => {
                check_replay(&mut m, &wal, &got, None, &ctx);
                wal
            }
            (Ok((wal, got)), Some(f)) => {
                stats.flips_cut_as_torn += 1;
                assert!(f.ambiguous, "{ctx}: a flipped bit was accepted: {f:?}");
                assert!(
                    got.iter().all(|r| r.lsn != f.lsn),
                    "{ctx}: a record with a flipped length bit replayed: {f:?}"
                );
                check_replay(&mut m, &wal, &got, Some(f.lsn), &ctx);
                wal
            }
            (Err(e), Some(f)) => {
                stats.flips_refused += 1;
                assert!(
                    matches!(e, WalError::Corrupt { .. }),
                    "{ctx}: a flipped bit gave {e}, not corruption: {f:?}"
                );
                sim.flip_bit(&f.path, f.byte, f.bit);
                let (wal, got) = open(&sim, dir, m.floor)
                    .unwrap_or_else(|e| panic!("{ctx}: reopening after undoing {f:?}: {e}"));
                check_replay(&mut m, &wal, &got, None, &ctx);
                wal
            }
            (Err(e), None) => panic!("{ctx}: reopening failed with nothing damaged: {e}"),
        };
        let mut log = String::new();
        for _ in 0..rng.random_range(1..=5) {
            match rng.random_range(0..12) {
                0..=5 => {
                    let n = rng.random_range(1..=4);
                    let mut last = 0;
                    for _ in 0..n {
                        last = append_one(&wal, &mut m, &mut rng, &ctx);
                    }
                    wal.sync_through(last)
                        .unwrap_or_else(|e| panic!("{ctx}: sync_through({last}) failed: {e}"));
                    m.ack_pending();
                    log.push_str(&format!("commit {n} to {last}; "));
                }
                6 | 7 => {
                    let lsn = append_one(&wal, &mut m, &mut rng, &ctx);
                    log.push_str(&format!("append {lsn}; "));
                }
                8 | 9 => {
                    let floor = wal
                        .roll()
                        .unwrap_or_else(|e| panic!("{ctx}: roll failed: {e}"));
                    m.ack_pending();
                    if rng.random_bool(0.8) {
                        m.floor = floor;
                        m.acked.retain(|lsn, _| *lsn >= floor);
                        wal.remove_before(floor)
                            .unwrap_or_else(|e| panic!("{ctx}: remove_before({floor}): {e}"));
                        log.push_str(&format!("checkpoint at {floor}; "));
                        stats.checkpoints += 1;
                    } else {
                        log.push_str(&format!("roll at {floor}; "));
                    }
                }
                10 => {
                    inject(&wal, &sim, &mut m, &mut rng, &ctx);
                    stats.failures += 1;
                    log.push_str("failure; ");
                    break;
                }
                _ => {
                    let upto = wal.next_lsn() - 1;
                    wal.sync_through(upto)
                        .unwrap_or_else(|e| panic!("{ctx}: sync_through({upto}) failed: {e}"));
                    m.ack_pending();
                    log.push_str(&format!("sync to {upto}; "));
                }
            }
        }
        sim.clear_faults();
        drop(wal);
        if rng.random_bool(0.5) {
            sim.crash();
            stats.crashes += 1;
            log.push_str("crash");
        } else {
            sim.power_loss();
            stats.power_losses += 1;
            log.push_str("power loss");
            if rng.random_bool(0.15) {
                flip = flip_a_record(&sim, dir, &mut rng);
                if let Some(f) = &flip {
                    log.push_str(&format!(
                        ", bit {} of byte {} flipped (record {})",
                        f.bit, f.byte, f.lsn
                    ));
                }
            }
        }
        ends = log;
        stats.highest_acked_lsn = stats
            .highest_acked_lsn
            .max(m.acked.keys().next_back().copied().unwrap_or(0));
        stats.most_acked_at_once = stats.most_acked_at_once.max(m.acked.len());
    }
    stats
}

#[test]
fn acked_records_survive_simulated_crashes_power_losses_and_failures() {
    let seed = env_u64("USPC_WAL_FUZZ_SEED").unwrap_or(DEFAULT_SEED);
    let cycles = env_u64("USPC_WAL_FUZZ_CYCLES").unwrap_or(1000);
    let started = std::time::Instant::now();
    let stats = fuzz(seed, cycles);
    eprintln!(
        "wal fuzz: seed {seed:#x}, {cycles} cycles in {:?}: {stats:?}",
        started.elapsed()
    );
}

#[test]
fn sim_power_loss_undoes_unsynced_creations_and_keeps_synced_data() {
    let sim = SimFs::new(1);
    let dir = Path::new("/d");
    sim.create_dir_all(dir).unwrap();
    let a = dir.join("a");
    let mut f = sim.create(&a).unwrap();
    f.append(b"hello").unwrap();
    f.sync().unwrap();
    sim.crash();
    assert_eq!(
        sim.read(&a).unwrap(),
        b"hello",
        "a crash keeps the page cache"
    );
    assert!(f.append(b"x").is_err(), "handles die with the process");
    sim.power_loss();
    assert!(
        !sim.exists(&a).unwrap(),
        "the creation was never made durable"
    );
    let mut f = sim.create(&a).unwrap();
    f.append(b"hello").unwrap();
    f.sync().unwrap();
    sim.sync_dir(dir).unwrap();
    let mut f = sim.open_write(&a).unwrap();
    f.append(b" world").unwrap();
    sim.remove(&a).unwrap();
    sim.power_loss();
    let back = sim.read(&a).unwrap();
    assert!(
        back.starts_with(b"hello") && b"hello world".starts_with(&back),
        "{back:?}"
    );
}
