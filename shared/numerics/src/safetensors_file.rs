//! The one safetensors writer of the workspace: model weights, optimiser
//! state, SAC checkpoints and datasets all go through
//! [`write_safetensors`], so every such file is written whole or not at
//! all ([`crate::atomic`]).

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::Path;

use safetensors::{Dtype, View};

/// Why a safetensors file could not be written.
#[derive(Debug, thiserror::Error)]
pub enum SafetensorsWriteError {
    /// The tensors do not make a valid file (a name twice, a shape that
    /// does not fit its bytes).
    #[error("{0}")]
    Encode(String),
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

/// A tensor as little-endian bytes, for data that is not a candle tensor.
pub struct RawTensor {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl RawTensor {
    pub fn f32(shape: Vec<usize>, values: &[f32]) -> RawTensor {
        RawTensor::from_values(Dtype::F32, shape, values, f32::to_le_bytes)
    }

    pub fn i64(shape: Vec<usize>, values: &[i64]) -> RawTensor {
        RawTensor::from_values(Dtype::I64, shape, values, i64::to_le_bytes)
    }

    pub fn u8(shape: Vec<usize>, values: Vec<u8>) -> RawTensor {
        RawTensor {
            dtype: Dtype::U8,
            shape,
            bytes: values,
        }
    }

    fn from_values<T: Copy, const W: usize>(
        dtype: Dtype,
        shape: Vec<usize>,
        values: &[T],
        to_bytes: fn(T) -> [u8; W],
    ) -> RawTensor {
        RawTensor {
            dtype,
            shape,
            bytes: values.iter().flat_map(|&v| to_bytes(v)).collect(),
        }
    }
}

impl View for &RawTensor {
    fn dtype(&self) -> Dtype {
        self.dtype
    }

    fn shape(&self) -> &[usize] {
        &self.shape
    }

    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }

    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

/// Writes `tensors` (with `metadata`, the header's strings) to `path` as
/// safetensors, atomically, creating the parent folders. A tensor whose
/// bytes do not fill its shape is refused before anything is written.
pub fn write_safetensors<'a, V: View + 'a>(
    path: &Path,
    tensors: impl IntoIterator<Item = (&'a str, V)>,
    metadata: Option<HashMap<String, String>>,
) -> Result<(), SafetensorsWriteError> {
    let tensors: Vec<(&str, V)> = tensors.into_iter().collect();
    for (name, tensor) in &tensors {
        let expected =
            (tensor.shape().iter().product::<usize>() * tensor.dtype().bitsize()).div_ceil(8);
        if tensor.data_len() != expected {
            return Err(SafetensorsWriteError::Encode(format!(
                "tensor {name}: {} bytes for shape {:?} of {:?} (expected {expected})",
                tensor.data_len(),
                tensor.shape(),
                tensor.dtype()
            )));
        }
    }
    let bytes = safetensors::serialize(tensors, metadata)
        .map_err(|e| SafetensorsWriteError::Encode(e.to_string()))?;
    crate::atomic::write_atomically(path, &bytes)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_tensors_read_back_as_written_with_their_metadata() {
        let path = std::env::temp_dir().join(format!("pd-st-{}.safetensors", std::process::id()));
        let (weights, ends) = (
            RawTensor::f32(vec![2, 2], &[1.0, -2.5, 3.0, 0.0]),
            RawTensor::i64(vec![2], &[7, 9]),
        );
        let metadata = HashMap::from([("pd".to_string(), "{}".to_string())]);
        write_safetensors(&path, [("w", &weights), ("ends", &ends)], Some(metadata)).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let w = file.tensor("w").unwrap();
        assert_eq!((w.dtype(), w.shape()), (Dtype::F32, &[2usize, 2][..]));
        assert_eq!(w.data(), weights.bytes.as_slice());
        assert_eq!(file.tensor("ends").unwrap().data(), ends.bytes.as_slice());
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(header.metadata().as_ref().unwrap()["pd"], "{}");
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn a_shape_its_bytes_do_not_fill_is_refused_and_nothing_is_written() {
        let path =
            std::env::temp_dir().join(format!("pd-st-bad-{}.safetensors", std::process::id()));
        let short = RawTensor::f32(vec![3], &[1.0, 2.0]);
        let err = write_safetensors(&path, [("x", &short)], None).unwrap_err();
        assert!(
            matches!(&err, SafetensorsWriteError::Encode(m) if m.contains("tensor x") && m.contains("expected 12")),
            "{err}"
        );
        assert!(!path.exists());
    }
}
