use std::fs::{File, OpenOptions};
use std::io::Write;

use super::*;

fn replayed(dir: &Path, floor: u64) -> Result<(Wal, Vec<Record>)> {
    let mut got = Vec::new();
    let wal = Wal::open(dir, floor, |r| {
        got.push(r);
        Ok(())
    })?;
    Ok((wal, got))
}

/// A new log at floor 1 in a fresh temporary directory.
fn new_log() -> (tempfile::TempDir, Wal) {
    let dir = tempfile::tempdir().unwrap();
    let (wal, _) = replayed(dir.path(), 1).unwrap();
    (dir, wal)
}

/// `new_log` with `records` appended, unflushed.
fn log_with(records: &[&[u8]]) -> (tempfile::TempDir, Wal) {
    let (dir, wal) = new_log();
    for r in records {
        wal.append(r).unwrap();
    }
    (dir, wal)
}

/// Appends raw `bytes` to the file at `path`, as damage or a torn write leaves them.
fn append_bytes(path: &Path, bytes: &[u8]) {
    let mut f = OpenOptions::new().append(true).open(path).unwrap();
    f.write_all(bytes).unwrap();
}

/// The path of the segment `wal` writes to.
fn current_segment(wal: &Wal) -> PathBuf {
    relock(&wal.writer).path.clone()
}

/// Appends half a record to the segment at `path`, as a kill -9 mid-write leaves it.
fn tear_tail(path: &Path) {
    append_bytes(path, &[9, 0, 0, 0, 1, 2]);
}

fn payloads(rs: &[Record]) -> Vec<(u64, Vec<u8>)> {
    rs.iter().map(|r| (r.lsn, r.payload.clone())).collect()
}

#[test]
fn appended_records_come_back_in_order_after_reopening() {
    let dir = tempfile::tempdir().unwrap();
    let (wal, got) = replayed(dir.path(), 1).unwrap();
    assert!(got.is_empty());
    for i in 0..5u8 {
        let lsn = wal.append(&[i; 3]).unwrap();
        wal.sync_through(lsn).unwrap();
    }
    drop(wal);
    let (wal, got) = replayed(dir.path(), 1).unwrap();
    let want: Vec<(u64, Vec<u8>)> = (0..5u8).map(|i| (u64::from(i) + 1, vec![i; 3])).collect();
    assert_eq!(payloads(&got), want);
    assert_eq!(wal.next_lsn(), 6, "numbering continues");
}

#[test]
fn a_torn_tail_is_cut_and_the_log_goes_on() {
    let (dir, wal) = log_with(&[b"whole"]);
    let path = current_segment(&wal);
    drop(wal);
    tear_tail(&path);
    let (wal, got) = replayed(dir.path(), 1).unwrap();
    assert_eq!(payloads(&got), vec![(1, b"whole".to_vec())]);
    wal.append(b"next").unwrap();
    drop(wal);
    let (_, got) = replayed(dir.path(), 1).unwrap();
    assert_eq!(got.len(), 2, "the record after the cut is readable");
}

#[test]
fn damage_before_the_end_refuses_to_open() {
    let (dir, wal) = log_with(&[b"first segment"]);
    let old = current_segment(&wal);
    wal.roll().unwrap();
    wal.append(b"second segment").unwrap();
    drop(wal);
    let last = std::fs::metadata(&old).unwrap().len() as usize - 1;
    flip_bit(&old, last, 6);
    assert_eq!(expect_corrupt(replayed(dir.path(), 1)), SEGMENT_MAGIC.len());
}

#[test]
fn a_checkpoint_floor_skips_older_records_and_removal_frees_their_segments() {
    let (dir, wal) = log_with(&[b"a", b"b"]);
    let floor = wal.roll().unwrap();
    assert_eq!(floor, 3);
    wal.append(b"c").unwrap();
    assert!(wal.remove_before(floor).unwrap() > 0);
    assert_eq!(segments(dir.path()).unwrap().len(), 1);
    drop(wal);
    let (_, got) = replayed(dir.path(), floor).unwrap();
    assert_eq!(payloads(&got), vec![(3, b"c".to_vec())]);
}

#[test]
fn many_threads_share_flushes_and_every_record_survives() {
    let (dir, wal) = new_log();
    let order = Mutex::new(());
    std::thread::scope(|s| {
        for t in 0..4u8 {
            let (wal, order) = (&wal, &order);
            s.spawn(move || {
                for i in 0..50u8 {
                    let lsn = {
                        let _g = order.lock().unwrap();
                        wal.append(&[t, i]).unwrap()
                    };
                    wal.sync_through(lsn).unwrap();
                }
            });
        }
    });
    drop(wal);
    let (_, got) = replayed(dir.path(), 1).unwrap();
    assert_eq!(got.len(), 200);
    assert!(got.windows(2).all(|w| w[1].lsn == w[0].lsn + 1));
}

thread_local! {
    /// Paths this thread's log code has fsynced, in order.
    static SYNCED: std::cell::RefCell<Vec<PathBuf>> = const { std::cell::RefCell::new(Vec::new()) };
}

pub(super) fn note_sync(path: &Path) {
    SYNCED.with(|s| s.borrow_mut().push(path.to_path_buf()));
}

fn take_syncs() -> Vec<PathBuf> {
    SYNCED.with(|s| std::mem::take(&mut *s.borrow_mut()))
}

/// A directory where the next segment's file must go, so creating it fails even as root.
fn block_next_segment(wal: &Wal) {
    std::fs::create_dir(segment_path(wal.dir(), wal.next_lsn())).unwrap();
}

/// Swaps the segment's handle for a read-only one, so the next write to it fails.
fn break_writes(wal: &Wal) {
    let mut w = relock(&wal.writer);
    w.file = Box::new(File::open(&w.path).unwrap());
}

fn segment_paths(dir: &Path) -> Vec<PathBuf> {
    segments(dir).unwrap().into_iter().map(|(_, p)| p).collect()
}

fn expect_missing(r: Result<(Wal, Vec<Record>)>) -> (u64, Option<u64>, String) {
    match r {
        Err(e @ WalError::Missing { first, last, .. }) => (first, last, e.to_string()),
        other => panic!("expected missing records, got {:?}", other.map(|(_, r)| r)),
    }
}

fn expect_corrupt(r: Result<(Wal, Vec<Record>)>) -> usize {
    match r {
        Err(WalError::Corrupt { offset, .. }) => offset,
        other => panic!("expected corruption, got {:?}", other.map(|(_, r)| r)),
    }
}

/// Appends `n` records (payload: the index, as text) without flushing them.
fn append_n(wal: &Wal, n: usize) {
    for i in 0..n {
        wal.append(format!("record {i}").as_bytes()).unwrap();
    }
}

/// `new_log` with one segment of `sizes[i]` unflushed records (`append_n`) after another,
/// and the floor each roll between them returned.
fn segmented(sizes: &[usize]) -> (tempfile::TempDir, Wal, Vec<u64>) {
    let (dir, wal) = new_log();
    let mut floors = Vec::new();
    for (i, &n) in sizes.iter().enumerate() {
        if i > 0 {
            floors.push(wal.roll().unwrap());
        }
        append_n(&wal, n);
    }
    (dir, wal, floors)
}

/// A temporary log directory holding one hand-written segment, named for record 1, of
/// records with payload `x` numbered `lsns`.
fn hand_written_segment(lsns: &[u64]) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let mut bytes = SEGMENT_MAGIC.to_vec();
    for &lsn in lsns {
        record::encode(lsn, b"x", &mut bytes);
    }
    std::fs::write(segment_path(dir.path(), 1), bytes).unwrap();
    dir
}

#[test]
fn a_failed_roll_fails_the_log() {
    let (_dir, wal) = new_log();
    wal.append(b"a").unwrap();
    block_next_segment(&wal);
    assert!(wal.roll().is_err());
    assert!(matches!(wal.append(b"b"), Err(WalError::Failed)));
    assert!(wal.healthy().is_err());
}

#[test]
fn a_failed_log_reports_nothing_as_synced() {
    let (_dir, wal) = new_log();
    let lsn = wal.append(b"a").unwrap();
    wal.sync_through(lsn).unwrap();
    break_writes(&wal);
    assert!(wal.append(b"b").is_err());
    assert!(wal.sync_through(0).is_err(), "a caller whose append failed");
    assert!(
        wal.sync_through(lsn).is_err(),
        "a record flushed before the failure"
    );
}

#[test]
fn opening_flushes_every_replayed_segment() {
    let (dir, wal, _) = segmented(&[2, 2]);
    // Dropped unflushed, as a kill -9 leaves records in the page cache.
    drop(wal);
    let segs = segment_paths(dir.path());
    take_syncs();
    let (wal, got) = replayed(dir.path(), 1).unwrap();
    assert_eq!(got.len(), 4);
    let synced = take_syncs();
    for seg in &segs {
        assert!(
            synced.contains(seg),
            "{} not flushed: {synced:?}",
            seg.display()
        );
    }
    assert!(
        synced.contains(&dir.path().to_path_buf()),
        "directory not flushed"
    );
    assert_eq!(wal.sync_through(4).ok(), Some(()));
}

#[test]
fn a_missing_log_directory_past_a_checkpoint_refuses_to_open() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("wal");
    let (wal, _) = replayed(&log, 1).unwrap();
    append_n(&wal, 3);
    let floor = wal.roll().unwrap();
    wal.append(b"after the checkpoint").unwrap();
    drop(wal);
    std::fs::remove_dir_all(&log).unwrap();
    let (first, last, _) = expect_missing(replayed(&log, floor));
    assert_eq!((first, last), (floor, None));
    assert!(!log.exists(), "not recreated empty");
}

#[test]
fn a_missing_middle_segment_refuses_to_open_naming_the_gap() {
    let (dir, wal, _) = segmented(&[2, 3, 1]);
    drop(wal);
    std::fs::remove_file(segment_path(dir.path(), 3)).unwrap();
    let (first, last, msg) = expect_missing(replayed(dir.path(), 1));
    assert_eq!((first, last), (3, Some(5)));
    assert!(msg.contains("3 to 5"), "{msg}");
}

#[test]
fn a_missing_oldest_segment_at_the_floor_refuses_to_open() {
    let (dir, wal, floors) = segmented(&[2, 2, 1]);
    let floor = floors[0];
    wal.remove_before(floor).unwrap();
    drop(wal);
    // Records 3 and 4, which the checkpoint lacks, are gone.
    std::fs::remove_file(segment_path(dir.path(), floor)).unwrap();
    let (first, last, _) = expect_missing(replayed(dir.path(), floor));
    assert_eq!((first, last), (3, Some(4)));
}

#[test]
fn a_log_ending_before_the_floor_refuses_to_open() {
    let (dir, wal) = new_log();
    append_n(&wal, 2);
    drop(wal);
    let (first, last, _) = expect_missing(replayed(dir.path(), 5));
    assert_eq!((first, last), (3, Some(4)));
}

#[test]
fn skipped_sequence_numbers_inside_a_segment_are_corruption() {
    let dir = hand_written_segment(&[1, 2, 4]);
    let offset = expect_corrupt(replayed(dir.path(), 1));
    assert_eq!(offset, SEGMENT_MAGIC.len() + 2 * (record::HEADER + 1));
}

#[test]
fn a_segment_named_apart_from_its_first_record_is_corruption() {
    let dir = hand_written_segment(&[2]);
    assert_eq!(expect_corrupt(replayed(dir.path(), 1)), SEGMENT_MAGIC.len());
}

#[test]
fn a_log_checkpointed_through_its_end_opens() {
    let (dir, wal) = new_log();
    append_n(&wal, 2);
    let floor = wal.roll().unwrap();
    wal.remove_before(floor).unwrap();
    assert_eq!(
        segment_paths(dir.path()).len(),
        1,
        "only the empty new segment"
    );
    drop(wal);
    let (wal, got) = replayed(dir.path(), floor).unwrap();
    assert!(got.is_empty());
    assert_eq!(wal.next_lsn(), floor);
}

#[test]
fn a_log_whose_records_all_precede_the_floor_opens() {
    let (dir, wal) = new_log();
    append_n(&wal, 2);
    drop(wal);
    let (wal, got) = replayed(dir.path(), 3).unwrap();
    assert!(got.is_empty());
    assert_eq!(wal.next_lsn(), 3);
}

#[test]
fn a_fresh_log_directory_is_created_at_floor_one() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("new");
    let (wal, got) = replayed(&log, 1).unwrap();
    assert!(got.is_empty());
    assert_eq!(wal.next_lsn(), 1);
}

/// Where record `i` (0-based) of `append_n`'s records starts in the first segment.
fn record_offset(i: usize) -> usize {
    SEGMENT_MAGIC.len()
        + (0..i)
            .map(|k| record::HEADER + format!("record {k}").len())
            .sum::<usize>()
}

/// A one-segment log of `n` unflushed records in a fresh temporary directory, and that
/// segment's path.
fn one_segment(n: usize) -> (tempfile::TempDir, PathBuf) {
    let (dir, wal) = new_log();
    append_n(&wal, n);
    let path = current_segment(&wal);
    drop(wal);
    (dir, path)
}

fn flip_bit(path: &Path, byte: usize, bit: u8) {
    let mut bytes = std::fs::read(path).unwrap();
    bytes[byte] ^= 1 << bit;
    std::fs::write(path, bytes).unwrap();
}

/// In a one-segment log of `n` records, flips `bit` of byte `byte` of record `i` and checks
/// that opening reports corruption at that record.
fn assert_flip_is_corruption_of_record(n: usize, i: usize, byte: usize, bit: u8) {
    let (dir, path) = one_segment(n);
    let at = record_offset(i);
    flip_bit(&path, at + byte, bit);
    assert_eq!(expect_corrupt(replayed(dir.path(), 1)), at);
}

#[test]
fn a_flipped_bit_mid_segment_is_corruption_not_a_torn_tail() {
    assert_flip_is_corruption_of_record(1000, 1, record::HEADER + 2, 3);
}

#[test]
fn a_flipped_length_bit_mid_segment_is_corruption_not_a_torn_tail() {
    // The length now runs past the end of the file, as a torn record's would.
    assert_flip_is_corruption_of_record(1000, 1, 2, 7);
}

#[test]
fn a_flipped_bit_in_the_last_whole_record_is_corruption() {
    assert_flip_is_corruption_of_record(10, 9, record::HEADER + 1, 0);
}

#[test]
fn a_last_record_cut_short_in_its_payload_is_a_torn_tail() {
    let (dir, path) = one_segment(10);
    let end = std::fs::metadata(&path).unwrap().len();
    let f = OpenOptions::new().write(true).open(&path).unwrap();
    f.set_len(end - 2).unwrap();
    drop(f);
    let (wal, got) = replayed(dir.path(), 1).unwrap();
    assert_eq!(got.len(), 9);
    assert_eq!(wal.next_lsn(), 10);
}

#[test]
fn a_zero_filled_tail_is_torn() {
    let (dir, path) = one_segment(10);
    // What a file system that kept the new size but not the unflushed data leaves.
    append_bytes(&path, &[0; 100]);
    let (_, got) = replayed(dir.path(), 1).unwrap();
    assert_eq!(got.len(), 10);
}

#[test]
fn garbage_after_the_last_record_is_corruption() {
    let (dir, path) = one_segment(3);
    append_bytes(&path, &[0xAB; 40]);
    assert_eq!(expect_corrupt(replayed(dir.path(), 1)), record_offset(3));
}

#[test]
fn verify_reports_what_opening_would_find_and_changes_nothing() {
    let (dir, wal) = log_with(&[b"a", b"b", b"c"]);
    let path = current_segment(&wal);
    drop(wal);
    tear_tail(&path);
    let before = std::fs::read(&path).unwrap();
    let check = verify(dir.path(), 2).unwrap();
    assert_eq!((check.next, check.replayed), (4, 2), "{check:?}");
    assert_eq!(check.torn.as_ref().map(|t| &t.0), Some(&path));
    assert_eq!(std::fs::read(&path).unwrap(), before, "nothing cut");
    assert_eq!(segments(dir.path()).unwrap().len(), 1, "no segment made");
    assert!(matches!(
        verify(dir.path(), 9),
        Err(WalError::Missing { .. })
    ));
    assert!(matches!(
        verify(&dir.path().join("gone"), 2),
        Err(WalError::Missing { .. })
    ));
}

#[test]
fn a_new_log_flushes_the_directories_it_made() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("run-1").join("wal");
    take_syncs();
    replayed(&dir, 1).unwrap();
    let synced = take_syncs();
    for made in [root.path().join("run-1"), root.path().to_path_buf()] {
        assert!(
            synced.contains(&made),
            "{} not flushed: {synced:?}",
            made.display()
        );
    }
}
