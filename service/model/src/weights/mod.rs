//! Weights: the builder every model constructor asks for its tensors by name
//! ([`Weights`], candle's `VarBuilder` style), the files they come from ([`WeightFile`]),
//! the seeded synthetic initialiser, and writing safetensors files.
//!
//! Tensor names live only in the constructors (`clip.rs`, `policy.rs`); the list of a
//! model's tensors ([`TensorSpec`]s) is what a constructor asks for, recorded.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Tensor};
use safetensors::Dtype;

use crate::error::{CandleContext, ModelError, Result};

mod builder;
mod file;
pub mod synthetic;

pub use builder::{Loaded, Role, Weights};
pub use file::{read_one_f32, WeightFile};

/// One expected tensor: name and shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
}

impl TensorSpec {
    pub fn new(name: impl Into<String>, shape: &[usize]) -> Self {
        Self { name: name.into(), shape: shape.to_vec() }
    }
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Total number of values in a spec.
pub fn count_params(spec: &[TensorSpec]) -> usize {
    spec.iter().map(TensorSpec::numel).sum()
}

/// One named f32 tensor in file order: name, shape, values.
pub type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// Host-side f32 tensors by name, validated against a spec.
#[derive(Debug, Default, Clone)]
pub struct HostTensors {
    pub tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

impl HostTensors {
    /// Take the tensors out in `order` (the file order a writer keeps).
    pub fn ordered<'a>(mut self, order: impl IntoIterator<Item = &'a TensorSpec>) -> Vec<NamedTensor> {
        order
            .into_iter()
            .filter_map(|s| self.tensors.remove(&s.name).map(|(shape, data)| (s.name.clone(), shape, data)))
            .collect()
    }
}

/// Write f32 tensors (in the given order) and metadata to a safetensors file.
pub fn write_safetensors(
    path: &Path,
    tensors: &[NamedTensor],
    extra_i64: &[(String, Vec<usize>, Vec<i64>)],
    metadata: HashMap<String, String>,
) -> Result<()> {
    let mut bytes: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::with_capacity(tensors.len() + extra_i64.len());
    for (n, s, d) in tensors {
        bytes.push((n.clone(), Dtype::F32, s.clone(), d.iter().flat_map(|v| v.to_le_bytes()).collect()));
    }
    for (n, s, d) in extra_i64 {
        bytes.push((n.clone(), Dtype::I64, s.clone(), d.iter().flat_map(|v| v.to_le_bytes()).collect()));
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes
        .iter()
        .map(|(n, dt, s, b)| {
            safetensors::tensor::TensorView::new(*dt, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| ModelError::tensor(n, e.to_string()))
        })
        .collect::<Result<_>>()?;
    safetensors::serialize_to_file(views, Some(metadata), path).map_err(|e| ModelError::file(path, e))
}

/// Copy a device tensor into a host vector of f32.
pub fn to_vec_f32(t: &Tensor) -> Result<Vec<f32>> {
    t.to_dtype(DType::F32).and_then(|t| t.flatten_all()).and_then(|t| t.to_vec1::<f32>()).ctx("reading a tensor back")
}
