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
mod tests;
