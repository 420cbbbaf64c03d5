//! TFRecord framing, the container of TensorBoard's event files: each record is its length
//! (u64, little-endian), the masked CRC-32C of those 8 bytes, the data, and the masked CRC-32C
//! of the data.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use prost::Message;

use crate::proto::{event, Event};
use crate::ExportError;

const CASTAGNOLI: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);

/// TFRecord's masked CRC-32C: the CRC rotated right by 15 bits plus a constant, so a CRC of
/// data that holds CRCs is not itself a CRC of a CRC.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let crc = CASTAGNOLI.checksum(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One framed record.
fn frame(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

/// The records of a TFRecord byte string, checking both CRCs of each; `None` at the first
/// torn or damaged record (a reader's check, used by the tests and by nothing that writes).
pub fn read_records(mut bytes: &[u8]) -> Option<Vec<Vec<u8>>> {
    let mut out = Vec::new();
    while !bytes.is_empty() {
        let (head, rest) = bytes.split_at_checked(12)?;
        let (len, crc) = head.split_at(8);
        if masked_crc32c(len).to_le_bytes() != crc {
            return None;
        }
        let n = usize::try_from(u64::from_le_bytes(len.try_into().ok()?)).ok()?;
        let (data, rest) = rest.split_at_checked(n)?;
        let (crc, rest) = rest.split_at_checked(4)?;
        if masked_crc32c(data).to_le_bytes() != crc {
            return None;
        }
        out.push(data.to_vec());
        bytes = rest;
    }
    Some(out)
}

/// An event file being written: created with its `file_version` event, then appended to.
#[derive(Debug)]
pub struct EventFile {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventFile {
    /// Creates (or truncates) `path` and writes the file-version event TensorBoard expects
    /// first, stamped `wall_time`.
    pub fn create(path: &Path, wall_time: f64) -> Result<Self, ExportError> {
        let file = File::create(path).map_err(|e| write_error(path, e))?;
        let mut f = Self {
            path: path.to_path_buf(),
            out: BufWriter::new(file),
        };
        f.append(&Event {
            wall_time,
            step: 0,
            what: Some(event::What::FileVersion("brain.Event:2".into())),
        })?;
        Ok(f)
    }

    /// Appends one event.
    pub fn append(&mut self, e: &Event) -> Result<(), ExportError> {
        let bytes = frame(&e.encode_to_vec());
        self.out
            .write_all(&bytes)
            .map_err(|err| write_error(&self.path, err))
    }

    /// Writes what is buffered through to the file, so a reader sees every event so far.
    pub fn flush(&mut self) -> Result<(), ExportError> {
        self.out.flush().map_err(|e| write_error(&self.path, e))
    }
}

fn write_error(path: &Path, source: std::io::Error) -> ExportError {
    ExportError::Write {
        path: path.to_path_buf(),
        source,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_is_castagnoli_and_masked_as_tfrecord_does() {
        // The CRC-32C check value (RFC 3720 B.4).
        assert_eq!(CASTAGNOLI.checksum(b"123456789"), 0xe306_9283);
        // TensorFlow's mask, ((crc >> 15) | (crc << 17)) + 0xa282ead8, worked by hand.
        assert_eq!(masked_crc32c(b"123456789"), 0xc78a_b0e5);
    }

    #[test]
    fn records_round_trip_and_damage_is_detected() {
        let mut bytes = frame(b"first");
        bytes.extend(frame(b""));
        bytes.extend(frame(&[7u8; 300]));
        let back = read_records(&bytes).expect("intact records");
        assert_eq!(back, vec![b"first".to_vec(), Vec::new(), vec![7u8; 300]]);
        for (name, at) in [
            ("length", 0),
            ("length crc", 9),
            ("data", 13),
            ("data crc", 18),
        ] {
            let mut bad = bytes.clone();
            bad[at] ^= 1;
            assert!(read_records(&bad).is_none(), "a flipped bit in the {name}");
        }
        assert!(
            read_records(&bytes[..bytes.len() - 1]).is_none(),
            "a torn tail"
        );
    }
}
