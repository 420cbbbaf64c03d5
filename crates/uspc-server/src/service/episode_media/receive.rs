//! Reading a `PutEpisodeMedia` stream: the header first, then data messages appended to the
//! temporary file as they arrive, each checked against the declared size at once.

use tokio_stream::{Stream, StreamExt};
use tonic::Status;

use super::file::TempFile;
use super::header::{looks_like_mp4, MAX_CHUNK_BYTES};
use crate::proto;
use crate::proto::media_chunk::Part;
use crate::service::error::{ServiceError, ServiceResult};

fn invalid(msg: impl Into<String>) -> ServiceError {
    ServiceError::InvalidArgument(msg.into())
}

/// The next message's part; `None` at the end of the stream. A transport error (a cut or
/// cancelled stream) passes through as it came.
async fn next_part<S>(inbound: &mut S) -> ServiceResult<Option<Part>>
where
    S: Stream<Item = Result<proto::MediaChunk, Status>> + Unpin,
{
    match inbound.next().await {
        None => Ok(None),
        Some(Err(status)) => Err(ServiceError::Wire(status)),
        Some(Ok(proto::MediaChunk { part: None })) => Err(invalid("a message with no part")),
        Some(Ok(proto::MediaChunk { part: Some(p) })) => Ok(Some(p)),
    }
}

/// The stream's first message, which must be the header.
pub async fn header<S>(inbound: &mut S) -> ServiceResult<proto::MediaHeader>
where
    S: Stream<Item = Result<proto::MediaChunk, Status>> + Unpin,
{
    match next_part(inbound).await? {
        Some(Part::Header(h)) => Ok(h),
        Some(Part::Data(_)) => Err(invalid("the first message must be the header, not data")),
        None => Err(invalid("the stream ended before its header")),
    }
}

/// Appends the rest of the stream to `file` until it ends with exactly `size` bytes that
/// begin like an MP4.
pub async fn data<S>(inbound: &mut S, size: u64, file: &mut TempFile) -> ServiceResult<()>
where
    S: Stream<Item = Result<proto::MediaChunk, Status>> + Unpin,
{
    let mut head = Vec::with_capacity(8);
    while let Some(part) = next_part(inbound).await? {
        let bytes = match part {
            Part::Data(b) => b,
            Part::Header(_) => return Err(invalid("a second header")),
        };
        check_chunk(bytes.len(), file.written(), size)?;
        if head.len() < 8 {
            let take = (8 - head.len()).min(bytes.len());
            head.extend_from_slice(&bytes[..take]);
            if head.len() == 8 && !looks_like_mp4(&head) {
                return Err(not_mp4());
            }
        }
        file.append(bytes).await?;
    }
    if file.written() != size {
        return Err(invalid(format!(
            "the stream ended after {} of the {size} bytes declared",
            file.written()
        )));
    }
    if !looks_like_mp4(&head) {
        return Err(not_mp4());
    }
    Ok(())
}

fn not_mp4() -> ServiceError {
    invalid("the file does not begin like an MP4 (no `ftyp` box at offset 4)")
}

/// A data message of `len` bytes after `written` of `size`: at most a MiB, and not past the
/// declared size.
fn check_chunk(len: usize, written: u64, size: u64) -> ServiceResult<()> {
    if len > MAX_CHUNK_BYTES {
        return Err(invalid(format!(
            "a data message of {len} bytes, at most {MAX_CHUNK_BYTES} are accepted"
        )));
    }
    if written + len as u64 > size {
        return Err(invalid(format!(
            "more bytes than the {size} declared ({} so far)",
            written + len as u64
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_are_bounded_by_a_mib_and_the_declared_size() {
        assert!(check_chunk(MAX_CHUNK_BYTES, 0, 2 << 20).is_ok());
        assert!(check_chunk(MAX_CHUNK_BYTES + 1, 0, 2 << 20).is_err());
        assert!(check_chunk(10, 90, 100).is_ok());
        assert!(check_chunk(11, 90, 100).is_err());
    }

    #[test]
    fn mp4_files_have_ftyp_at_offset_four() {
        assert!(looks_like_mp4(b"\0\0\0\x18ftypisom"));
        assert!(!looks_like_mp4(b"\0\0\0\x18moov"));
        assert!(!looks_like_mp4(b"ftyp"));
    }
}
