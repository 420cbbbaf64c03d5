//! The `Range` request header of a file download (RFC 9110 §14): one byte range, in any of
//! its three forms (`a-b`, `a-`, `-n`), so a browser's `<video>` can seek. A header this does
//! not read (another unit, several ranges, bad syntax) is ignored and the whole file is sent,
//! as the RFC allows; a range that starts past the end is unsatisfiable (416).

/// What to send of a file of known length.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Answer {
    /// 200 with every byte.
    Whole,
    /// 206 with bytes `start..=end`.
    Part {
        /// First byte sent.
        start: u64,
        /// Last byte sent (inclusive).
        end: u64,
    },
    /// 416: no byte of the file is in the range.
    Unsatisfiable,
}

/// What to send of a file of `len` bytes for this `Range` header value.
pub fn resolve(header: Option<&str>, len: u64) -> Answer {
    let Some(spec) = header.and_then(|h| h.trim().strip_prefix("bytes=")) else {
        return Answer::Whole;
    };
    if spec.contains(',') {
        return Answer::Whole;
    }
    let Some((first, last)) = spec.trim().split_once('-') else {
        return Answer::Whole;
    };
    match (digits(first), digits(last)) {
        // `-n`: the last n bytes.
        (None, Some(n)) if first.is_empty() => suffix(n, len),
        // `a-`: from a to the end.
        (Some(a), None) if last.is_empty() => from(a, len - len.min(1), len),
        (Some(a), Some(b)) if a <= b => from(a, b.min(len.saturating_sub(1)), len),
        _ => Answer::Whole,
    }
}

/// Digits only (no sign, no space), fitting a u64.
fn digits(s: &str) -> Option<u64> {
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse().ok()
}

fn suffix(n: u64, len: u64) -> Answer {
    if n == 0 || len == 0 {
        return Answer::Unsatisfiable;
    }
    Answer::Part {
        start: len - n.min(len),
        end: len - 1,
    }
}

fn from(start: u64, end: u64, len: u64) -> Answer {
    if start >= len {
        return Answer::Unsatisfiable;
    }
    Answer::Part { start, end }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_form_gives_its_bytes() {
        let part = |start, end| Answer::Part { start, end };
        let cases: &[(Option<&str>, Answer)] = &[
            (None, Answer::Whole),
            (Some("bytes=0-99"), part(0, 99)),
            (Some("bytes=100-"), part(100, 999)),
            (Some("bytes=-100"), part(900, 999)),
            (Some("bytes=-5000"), part(0, 999)),
            (Some("bytes=990-5000"), part(990, 999)),
            (Some("bytes=999-999"), part(999, 999)),
            (Some("bytes=1000-"), Answer::Unsatisfiable),
            (Some("bytes=1000-1005"), Answer::Unsatisfiable),
            (Some("bytes=-0"), Answer::Unsatisfiable),
            (Some("bytes=5-2"), Answer::Whole),
            (Some("bytes=0-1,5-6"), Answer::Whole),
            (Some("items=0-1"), Answer::Whole),
            (Some("bytes=a-b"), Answer::Whole),
            (Some("bytes=-"), Answer::Whole),
            (Some("bytes=+1-2"), Answer::Whole),
            (Some("bytes=99999999999999999999-"), Answer::Whole),
        ];
        for (header, want) in cases {
            assert_eq!(resolve(*header, 1000), *want, "{header:?}");
        }
    }

    #[test]
    fn an_empty_file_satisfies_no_range() {
        assert_eq!(resolve(Some("bytes=0-"), 0), Answer::Unsatisfiable);
        assert_eq!(resolve(Some("bytes=-1"), 0), Answer::Unsatisfiable);
        assert_eq!(resolve(None, 0), Answer::Whole);
    }
}
