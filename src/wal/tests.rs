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
    let dir = tempfile::tempdir().unwrap();
    let (wal, _) = replayed(dir.path(), 1).unwrap();
    wal.append(b"whole").unwrap();
    let path = relock(&wal.writer).path.clone();
    drop(wal);
    // Half a record, as a kill -9 mid-write leaves it.
    let mut f = OpenOptions::new().append(true).open(&path).unwrap();
    f.write_all(&[9, 0, 0, 0, 1, 2]).unwrap();
    drop(f);
    let (wal, got) = replayed(dir.path(), 1).unwrap();
    assert_eq!(payloads(&got), vec![(1, b"whole".to_vec())]);
    wal.append(b"next").unwrap();
    drop(wal);
    let (_, got) = replayed(dir.path(), 1).unwrap();
    assert_eq!(got.len(), 2, "the record after the cut is readable");
}

#[test]
fn damage_before_the_end_refuses_to_open() {
    let dir = tempfile::tempdir().unwrap();
    let (wal, _) = replayed(dir.path(), 1).unwrap();
    wal.append(b"first segment").unwrap();
    let old = relock(&wal.writer).path.clone();
    wal.roll().unwrap();
    wal.append(b"second segment").unwrap();
    drop(wal);
    let mut bytes = std::fs::read(&old).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x40;
    std::fs::write(&old, bytes).unwrap();
    match replayed(dir.path(), 1) {
        Err(WalError::Corrupt { offset, .. }) => assert_eq!(offset, SEGMENT_MAGIC.len()),
        other => panic!("expected corruption, got {:?}", other.map(|(_, r)| r)),
    }
}

#[test]
fn a_checkpoint_floor_skips_older_records_and_removal_frees_their_segments() {
    let dir = tempfile::tempdir().unwrap();
    let (wal, _) = replayed(dir.path(), 1).unwrap();
    wal.append(b"a").unwrap();
    wal.append(b"b").unwrap();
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
    let dir = tempfile::tempdir().unwrap();
    let (wal, _) = replayed(dir.path(), 1).unwrap();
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
