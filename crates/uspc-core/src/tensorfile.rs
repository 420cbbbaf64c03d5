//! Reading the safetensors files this crate writes (learner checkpoints, replay buffers).
//!
//! One place for the checks every reader needs: the header's metadata map, a JSON document
//! stored under one metadata key, and named tensors whose dtype, shape and byte length must be
//! what the reader expects. Bad framing comes back as the safetensors error itself (each caller
//! decides how to report it); a missing or mis-shaped tensor is an [`Error::Checkpoint`] naming
//! the tensor, what it is and what was expected, prefixed by the file's label when it has one.

use std::collections::HashMap;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use safetensors::SafeTensorError;
use serde::de::DeserializeOwned;

use crate::error::{Error, Result};

/// The metadata map of safetensors `bytes`, read from the header alone (tensor data is not
/// touched); `None` when the file has none.
pub(crate) fn read_metadata(
    bytes: &[u8],
) -> std::result::Result<Option<HashMap<String, String>>, SafeTensorError> {
    let (_, header) = SafeTensors::read_metadata(bytes)?;
    Ok(header.metadata().clone())
}

/// The JSON document stored under metadata key `key` of safetensors `bytes`.
///
/// # Errors
/// [`Error::Safetensors`] for bad framing, [`Error::Checkpoint`] (`"no {key} header"`) when the
/// key is absent, [`Error::Json`] when its value does not parse as `T`.
pub(crate) fn json_metadata<T: DeserializeOwned>(bytes: &[u8], key: &str) -> Result<T> {
    let meta = read_metadata(bytes)?;
    let json = meta
        .as_ref()
        .and_then(|m| m.get(key))
        .ok_or_else(|| Error::Checkpoint(format!("no {key} header")))?;
    Ok(serde_json::from_str(json)?)
}

/// The tensors of one parsed safetensors file.
pub(crate) struct TensorFile<'a> {
    st: SafeTensors<'a>,
    /// Prefix of every error message ("replay buffer"), if any.
    label: Option<&'static str>,
}

impl<'a> TensorFile<'a> {
    /// Parses `bytes`, checking the framing and that every tensor's byte range fits its dtype
    /// and shape. `label` prefixes the messages of the errors [`Self::tensor`] returns.
    pub(crate) fn parse(
        bytes: &'a [u8],
        label: Option<&'static str>,
    ) -> std::result::Result<Self, SafeTensorError> {
        Ok(Self {
            st: SafeTensors::deserialize(bytes)?,
            label,
        })
    }

    /// An [`Error::Checkpoint`] with this file's label.
    pub(crate) fn error(&self, msg: impl std::fmt::Display) -> Error {
        match self.label {
            Some(label) => Error::Checkpoint(format!("{label}: {msg}")),
            None => Error::Checkpoint(msg.to_string()),
        }
    }

    /// The tensor `name`, which must have `dtype` and, if given, `shape`.
    ///
    /// # Errors
    /// [`Error::Checkpoint`] when the tensor is missing, has another dtype or shape, or its data
    /// is not exactly `shape`'s element count times the dtype's width.
    pub(crate) fn tensor(
        &self,
        name: &str,
        dtype: Dtype,
        shape: Option<&[usize]>,
    ) -> Result<TensorView<'a>> {
        let t = self
            .st
            .tensor(name)
            .map_err(|_| self.error(format!("missing tensor {name:?}")))?;
        let shape_ok = shape.is_none_or(|s| t.shape() == s);
        if t.dtype() != dtype || !shape_ok {
            let want = match shape {
                Some(s) => format!("{dtype:?} {s:?}"),
                None => format!("{dtype:?}"),
            };
            return Err(self.error(format!(
                "tensor {name:?} is {:?} {:?}, expected {want}",
                t.dtype(),
                t.shape()
            )));
        }
        let want_bytes = t
            .shape()
            .iter()
            .try_fold(dtype.bitsize() / 8, |n, &d| n.checked_mul(d));
        if want_bytes != Some(t.data().len()) {
            return Err(self.error(format!(
                "tensor {name:?} holds {} bytes, which is not {:?} {:?}",
                t.data().len(),
                t.dtype(),
                t.shape()
            )));
        }
        Ok(t)
    }

    /// The first dimension of tensor `name`, for tables whose length is read from the file
    /// itself; 0 when the tensor is missing or 0-dimensional ([`Self::tensor`] then reports it).
    pub(crate) fn rows(&self, name: &str) -> usize {
        self.st
            .tensor(name)
            .ok()
            .and_then(|t| t.shape().first().copied())
            .unwrap_or(0)
    }
}

/// Little-endian f32 values of raw tensor bytes.
pub(crate) fn f32s(data: &[u8]) -> impl Iterator<Item = f32> + '_ {
    data.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
}

/// Little-endian u32 values of raw tensor bytes.
pub(crate) fn u32s(data: &[u8]) -> impl Iterator<Item = u32> + '_ {
    data.chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
}

/// Little-endian u64 values of raw tensor bytes.
pub(crate) fn u64s(data: &[u8]) -> impl Iterator<Item = u64> + '_ {
    data.chunks_exact(8)
        .map(|c| u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file with an F32 `[2, 3]` tensor `w`, a U8 `[4]` tensor `flags`, a U64 `[2]` tensor `n`
    /// and metadata `{"hdr": <json>, "plain": "x"}`.
    fn sample_file() -> Vec<u8> {
        let w: Vec<u8> = (0..6)
            .flat_map(|i| (i as f32 * 0.5).to_le_bytes())
            .collect();
        let flags = vec![0u8, 1, 1, 0];
        let n: Vec<u8> = [7u64, u64::MAX]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let views = vec![
            ("w", TensorView::new(Dtype::F32, vec![2, 3], &w).unwrap()),
            (
                "flags",
                TensorView::new(Dtype::U8, vec![4], &flags).unwrap(),
            ),
            ("n", TensorView::new(Dtype::U64, vec![2], &n).unwrap()),
        ];
        let meta = HashMap::from([
            ("hdr".to_string(), r#"{"a": 1, "b": [2, 3]}"#.to_string()),
            ("plain".to_string(), "x".to_string()),
        ]);
        safetensors::serialize(views, Some(meta)).unwrap()
    }

    /// What a lookup should give.
    #[derive(Debug)]
    enum Expect {
        /// The tensor, with this many bytes.
        Found(usize),
        /// The file does not parse at all.
        Framing,
        /// An `Error::Checkpoint` whose message contains this.
        Refused(&'static str),
    }

    #[test]
    fn tensor_lookups_check_framing_name_dtype_and_shape() {
        let good = sample_file();
        let truncated = &good[..good.len() - 3];
        let cut_header = &good[..12];
        #[allow(clippy::type_complexity)]
        let cases: [(
            &str,
            &[u8],
            Option<&'static str>,
            &str,
            Dtype,
            Option<&[usize]>,
            Expect,
        ); 10] = [
            (
                "f32 with its shape",
                &good,
                None,
                "w",
                Dtype::F32,
                Some(&[2, 3]),
                Expect::Found(24),
            ),
            (
                "any shape",
                &good,
                None,
                "w",
                Dtype::F32,
                None,
                Expect::Found(24),
            ),
            (
                "u8 flags",
                &good,
                None,
                "flags",
                Dtype::U8,
                Some(&[4]),
                Expect::Found(4),
            ),
            (
                "truncated data",
                truncated,
                None,
                "w",
                Dtype::F32,
                None,
                Expect::Framing,
            ),
            (
                "truncated header",
                cut_header,
                None,
                "w",
                Dtype::F32,
                None,
                Expect::Framing,
            ),
            (
                "empty bytes",
                &[],
                None,
                "w",
                Dtype::F32,
                None,
                Expect::Framing,
            ),
            (
                "missing tensor",
                &good,
                None,
                "nope",
                Dtype::F32,
                None,
                Expect::Refused("missing tensor \"nope\""),
            ),
            (
                "wrong dtype",
                &good,
                None,
                "flags",
                Dtype::F32,
                None,
                Expect::Refused("tensor \"flags\" is U8 [4], expected F32"),
            ),
            (
                "wrong shape",
                &good,
                None,
                "w",
                Dtype::F32,
                Some(&[3, 2]),
                Expect::Refused("tensor \"w\" is F32 [2, 3], expected F32 [3, 2]"),
            ),
            (
                "label prefixes the message",
                &good,
                Some("replay buffer"),
                "nope",
                Dtype::U8,
                Some(&[1]),
                Expect::Refused("replay buffer: missing tensor \"nope\""),
            ),
        ];
        for (case, bytes, label, name, dtype, shape, expect) in cases {
            let got = TensorFile::parse(bytes, label)
                .map_err(|e| format!("framing: {e}"))
                .map(|f| f.tensor(name, dtype, shape).map(|t| t.data().len()));
            match (&expect, got) {
                (Expect::Found(n), Ok(Ok(len))) => assert_eq!(len, *n, "case {case:?}"),
                (Expect::Framing, Err(_)) => {}
                (Expect::Refused(msg), Ok(Err(Error::Checkpoint(m)))) => {
                    assert!(
                        m.contains(msg),
                        "case {case:?}: message {m:?} lacks {msg:?}"
                    );
                }
                (_, other) => panic!("case {case:?}: expected {expect:?}, got {other:?}"),
            }
        }
    }

    #[test]
    fn metadata_and_json_headers() {
        #[derive(Debug, serde::Deserialize, PartialEq)]
        struct Hdr {
            a: u32,
            b: Vec<u32>,
        }
        let good = sample_file();
        let meta = read_metadata(&good).unwrap().expect("has metadata");
        assert_eq!(meta.get("plain").map(String::as_str), Some("x"));
        let hdr: Hdr = json_metadata(&good, "hdr").unwrap();
        assert_eq!(
            hdr,
            Hdr {
                a: 1,
                b: vec![2, 3]
            }
        );
        // (case, bytes, key, what the error must be)
        let truncated = &good[..10];
        type Case<'a> = (&'a str, &'a [u8], &'a str, fn(&Error) -> bool);
        let cases: [Case; 3] = [
            (
                "missing key",
                &good,
                "uspc",
                |e| matches!(e, Error::Checkpoint(m) if m == "no uspc header"),
            ),
            ("not json of that type", &good, "plain", |e| {
                matches!(e, Error::Json(_))
            }),
            ("truncated header", truncated, "hdr", |e| {
                matches!(e, Error::Safetensors(_))
            }),
        ];
        for (case, bytes, key, is_expected) in cases {
            match json_metadata::<Hdr>(bytes, key) {
                Err(e) => assert!(is_expected(&e), "case {case:?}: unexpected error {e}"),
                Ok(h) => panic!("case {case:?}: parsed {h:?}"),
            }
        }
        let empty = safetensors::serialize(Vec::<(&str, TensorView)>::new(), None).unwrap();
        assert_eq!(read_metadata(&empty).unwrap(), None);
    }

    #[test]
    fn decoders_read_little_endian_values() {
        let good = sample_file();
        let f = TensorFile::parse(&good, None).unwrap();
        let w: Vec<f32> = f32s(f.tensor("w", Dtype::F32, None).unwrap().data()).collect();
        assert_eq!(w, vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5]);
        let n: Vec<u64> = u64s(f.tensor("n", Dtype::U64, Some(&[2])).unwrap().data()).collect();
        assert_eq!(n, vec![7, u64::MAX]);
        let words = [1u32, 0xdead_beef];
        let bytes: Vec<u8> = words.iter().flat_map(|x| x.to_le_bytes()).collect();
        assert_eq!(u32s(&bytes).collect::<Vec<_>>(), words);
        assert_eq!(f.rows("w"), 2);
        assert_eq!(f.rows("nope"), 0);
    }
}
