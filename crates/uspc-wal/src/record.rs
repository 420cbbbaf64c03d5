//! One log record on disk: `len u32 | crc32 u32 | lsn u64 | payload`, little-endian, the CRC
//! over the LSN and the payload. Bytes after the last good record are a torn write (the
//! process died mid-append) only when [`is_torn`] says so, and corruption otherwise; the
//! rule is in the parent module's doc.

/// Bytes before the payload.
pub const HEADER: usize = 16;
/// Largest payload a record may carry (a batch is at most the gRPC message limit).
pub const MAX_PAYLOAD: usize = 1 << 30;
/// First bytes of every segment file, so a stray file is never read as a log.
pub const SEGMENT_MAGIC: &[u8; 8] = b"USPCWAL1";

/// A record read back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Record {
    /// Log sequence number: 1, 2, 3, ... over the run's life.
    pub lsn: u64,
    /// What was appended.
    pub payload: Vec<u8>,
}

/// What reading one record at an offset found.
#[derive(Debug, PartialEq, Eq)]
pub enum Read {
    /// A whole record and the offset after it.
    Record(Record, usize),
    /// Nothing more: the offset is the end of the bytes.
    End,
    /// Bytes that are not a whole valid record (torn tail or corruption).
    Bad,
}

fn checksum(lsn: u64, payload: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(&lsn.to_le_bytes());
    h.update(payload);
    h.finalize()
}

/// Appends the record for `payload` at `lsn` to `out`.
pub fn encode(lsn: u64, payload: &[u8], out: &mut Vec<u8>) {
    out.reserve(HEADER + payload.len());
    // Payloads are bounded by the message limit, far below u32::MAX.
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(&checksum(lsn, payload).to_le_bytes());
    out.extend_from_slice(&lsn.to_le_bytes());
    out.extend_from_slice(payload);
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
}

fn u64_at(b: &[u8], at: usize) -> Option<u64> {
    Some(u64::from_le_bytes(b.get(at..at + 8)?.try_into().ok()?))
}

/// Reads the record starting at `at` in `bytes`.
pub fn decode(bytes: &[u8], at: usize) -> Read {
    if at >= bytes.len() {
        return Read::End;
    }
    let (Some(len), Some(crc), Some(lsn)) = (
        u32_at(bytes, at),
        u32_at(bytes, at + 4),
        u64_at(bytes, at + 8),
    ) else {
        return Read::Bad;
    };
    let len = len as usize;
    let start = at + HEADER;
    let Some(payload) = (len <= MAX_PAYLOAD)
        .then(|| bytes.get(start..start + len))
        .flatten()
    else {
        return Read::Bad;
    };
    if checksum(lsn, payload) != crc {
        return Read::Bad;
    }
    let record = Record {
        lsn,
        payload: payload.to_vec(),
    };
    Read::Record(record, start + len)
}

/// Whether `tail`, the bytes after a segment's last good record, can be what a crash left of
/// appending record `lsn`: zeros (a size kept without its data), a short header, or a header
/// for `lsn` whose payload runs past the end, with no later record after it.
pub fn is_torn(tail: &[u8], lsn: u64) -> bool {
    if tail.iter().all(|&b| b == 0) || tail.len() < HEADER {
        return true;
    }
    let (Some(len), Some(got)) = (u32_at(tail, 0), u64_at(tail, 8)) else {
        return true;
    };
    let len = len as usize;
    let short = len <= MAX_PAYLOAD && HEADER + len > tail.len();
    short && got == lsn && !holds_record_after(tail, lsn)
}

/// Whether a valid record numbered after `lsn` starts anywhere in `tail` past its first byte:
/// then the first record's length is damaged, not torn, and acked records may follow it.
fn holds_record_after(tail: &[u8], lsn: u64) -> bool {
    // Each record takes at least a header, which bounds the LSNs that fit in the tail.
    let most = (tail.len() / HEADER) as u64;
    (1..tail.len()).any(|at| {
        // The LSN test first: the checksum only runs where one could start.
        u64_at(tail, at + 8).is_some_and(|n| n > lsn && n - lsn <= most)
            && matches!(decode(tail, at), Read::Record(..))
    })
}

/// Whether a segment too short for its magic is one whose magic was never (wholly) written.
pub fn is_unwritten_magic(bytes: &[u8]) -> bool {
    bytes.len() < SEGMENT_MAGIC.len()
        && (SEGMENT_MAGIC.starts_with(bytes) || bytes.iter().all(|&b| b == 0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn log(records: &[(u64, Vec<u8>)]) -> Vec<u8> {
        let mut out = Vec::new();
        for (lsn, p) in records {
            encode(*lsn, p, &mut out);
        }
        out
    }

    fn read_all(bytes: &[u8]) -> (Vec<Record>, bool) {
        let (mut at, mut got) = (0, Vec::new());
        loop {
            match decode(bytes, at) {
                Read::Record(r, next) => {
                    got.push(r);
                    at = next;
                }
                Read::End => return (got, true),
                Read::Bad => return (got, false),
            }
        }
    }

    proptest! {
        #[test]
        fn records_round_trip(records in prop::collection::vec(
            (any::<u64>(), prop::collection::vec(any::<u8>(), 0..300)), 0..8)) {
            let bytes = log(&records);
            let (got, clean) = read_all(&bytes);
            prop_assert!(clean);
            prop_assert_eq!(got.len(), records.len());
            for (r, (lsn, p)) in got.iter().zip(&records) {
                prop_assert_eq!(r.lsn, *lsn);
                prop_assert_eq!(&r.payload, p);
            }
        }

        /// A log cut anywhere reads back as the whole records before the cut, then stops.
        #[test]
        fn a_torn_tail_keeps_every_whole_record(
            records in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..100), 1..6),
            cut in any::<prop::sample::Index>(),
        ) {
            let records: Vec<(u64, Vec<u8>)> =
                records.into_iter().enumerate().map(|(i, p)| (i as u64 + 1, p)).collect();
            let bytes = log(&records);
            let cut = cut.index(bytes.len());
            let (got, _) = read_all(&bytes[..cut]);
            let whole = records
                .iter()
                .scan(0, |end, (_, p)| { *end += HEADER + p.len(); Some(*end) })
                .filter(|&end| end <= cut)
                .count();
            prop_assert_eq!(got.len(), whole);
        }

        /// A crash mid-append leaves a prefix of the last record: always a torn tail.
        #[test]
        fn every_cut_through_the_last_record_is_torn(
            payload in prop::collection::vec(any::<u8>(), 0..200),
            cut in any::<prop::sample::Index>(),
        ) {
            let bytes = log(&[(5, payload)]);
            let cut = 1 + cut.index(bytes.len() - 1);
            prop_assert!(is_torn(&bytes[..cut], 5));
        }

        /// A flipped bit in a record that others follow is never taken for a torn tail, even
        /// one in its length field that makes it run past the end.
        #[test]
        fn a_flipped_bit_with_records_after_is_not_torn(
            first in prop::collection::vec(any::<u8>(), 0..200),
            after in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..50), 1..4),
            bit in any::<prop::sample::Index>(),
        ) {
            let mut records = vec![(1, first)];
            records.extend(after.into_iter().enumerate().map(|(i, p)| (i as u64 + 2, p)));
            let mut bytes = log(&records);
            let i = bit.index((HEADER + records[0].1.len()) * 8);
            bytes[i / 8] ^= 1 << (i % 8);
            prop_assert_eq!(decode(&bytes, 0), Read::Bad);
            prop_assert!(!is_torn(&bytes, 1));
        }

        /// Any flipped bit in a record is detected (CRC32 catches every single-bit error).
        #[test]
        fn a_flipped_bit_is_detected(
            payload in prop::collection::vec(any::<u8>(), 1..200),
            bit in any::<prop::sample::Index>(),
        ) {
            let mut bytes = log(&[(7, payload)]);
            let i = bit.index(bytes.len() * 8);
            bytes[i / 8] ^= 1 << (i % 8);
            let (got, clean) = read_all(&bytes);
            prop_assert!(got.is_empty() || !clean || got[0].lsn != 7 || bytes.len() < HEADER);
            prop_assert!(!matches!(decode(&bytes, 0), Read::Record(ref r, _) if r.lsn == 7));
        }
    }
}
