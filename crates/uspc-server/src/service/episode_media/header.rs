//! Checking a `MediaHeader` before any byte of its file is taken: the media type, the
//! declared size, the worker id and the episode's returns.

use crate::proto;
use crate::service::error::{ServiceError, ServiceResult};
use crate::service::ingest::MAX_WORKER_CHARS;

/// The one media type accepted (MP4, H.264 inside).
pub const CONTENT_TYPE: &str = "video/mp4";
/// Largest file accepted.
pub const MAX_MEDIA_BYTES: u64 = 64 << 20;
/// Largest data message accepted.
pub const MAX_CHUNK_BYTES: usize = 1 << 20;

fn invalid(msg: String) -> ServiceError {
    ServiceError::InvalidArgument(msg)
}

/// Checks `h`; nothing is written before it passes.
pub fn check(h: &proto::MediaHeader) -> ServiceResult<()> {
    if h.content_type != CONTENT_TYPE {
        return Err(invalid(format!(
            "content type {:?} is not accepted, only {CONTENT_TYPE:?}",
            h.content_type
        )));
    }
    if h.size == 0 || h.size > MAX_MEDIA_BYTES {
        return Err(invalid(format!(
            "declared size {} is outside 1..={MAX_MEDIA_BYTES} bytes",
            h.size
        )));
    }
    let w = h.worker_id.chars().count();
    if w == 0 || w > MAX_WORKER_CHARS {
        return Err(invalid(format!(
            "worker_id must be 1 to {MAX_WORKER_CHARS} characters"
        )));
    }
    if !h.reward.is_finite() || !h.cost.is_finite() {
        return Err(invalid(format!(
            "episode returns (reward {}, cost {}) are not finite",
            h.reward, h.cost
        )));
    }
    Ok(())
}

/// Whether a file's first bytes are an MP4's: a box whose type, at offset 4, is `ftyp`.
pub fn looks_like_mp4(head: &[u8]) -> bool {
    head.get(4..8) == Some(b"ftyp".as_slice())
}
