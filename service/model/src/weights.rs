//! Weight files: the expected tensor list of a model ("spec"), strict validation against
//! it, and loading of safetensors files tensor by tensor.
//!
//! A file is memory-mapped, each tensor is copied out once and its pages are released
//! right after, so loading a 600 MB backbone never holds the file and the copy at once.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use safetensors::{Dtype, SafeTensors};

use crate::error::{CandleContext, ModelError, Result};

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

/// Host-side f32 tensors by name, validated against a spec.
#[derive(Debug, Default, Clone)]
pub struct HostTensors {
    pub tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

impl HostTensors {
    /// Move every tensor to `device` for a `VarBuilder`.
    pub fn into_device(self, device: &Device) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::with_capacity(self.tensors.len());
        for (name, (shape, data)) in self.tensors {
            let t = Tensor::from_vec(data, shape, device).ctx("moving weights to the device")?;
            out.insert(name, t);
        }
        Ok(out)
    }
}

/// A safetensors file opened for validation and loading.
pub struct WeightFile {
    path: std::path::PathBuf,
    mmap: memmap2::Mmap,
}

impl WeightFile {
    pub fn open(path: &Path) -> Result<Self> {
        let file = std::fs::File::open(path).map_err(|e| ModelError::file(path, e))?;
        // SAFETY: the mapping is read-only and private to this process; a concurrent
        // writer could change bytes under us, which the validation below tolerates (it
        // checks shapes, dtypes and finiteness of what it copies).
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| ModelError::file(path, e))?;
        let wf = Self { path: path.to_path_buf(), mmap };
        wf.parse()?;
        Ok(wf)
    }

    fn parse(&self) -> Result<SafeTensors<'_>> {
        SafeTensors::deserialize(&self.mmap)
            .map_err(|e| ModelError::file(&self.path, format!("not a valid safetensors file: {e}")))
    }

    /// The `__metadata__` map (empty when absent).
    pub fn metadata(&self) -> Result<HashMap<String, String>> {
        let (_, meta) = SafeTensors::read_metadata(&self.mmap)
            .map_err(|e| ModelError::file(&self.path, format!("not a valid safetensors file: {e}")))?;
        Ok(meta.metadata().clone().unwrap_or_default())
    }

    /// Names of all tensors in the file.
    pub fn names(&self) -> Result<Vec<String>> {
        Ok(self.parse()?.names().into_iter().map(str::to_string).collect())
    }

    /// Validate against `spec` and copy every tensor out. Tensors whose name satisfies
    /// `ignore` are skipped (HF's int64 `position_ids`). The first offending tensor, in spec
    /// order, then extras in sorted order, is named in the error.
    pub fn load(&self, spec: &[TensorSpec], ignore: impl Fn(&str) -> bool) -> Result<HostTensors> {
        let st = self.parse()?;
        let mut out = HostTensors::default();
        let base = self.mmap.as_ptr() as usize;
        for s in spec {
            let view = st.tensor(&s.name).map_err(|_| ModelError::tensor(&s.name, "missing"))?;
            if view.dtype() != Dtype::F32 {
                return Err(ModelError::tensor(&s.name, format!("dtype {:?}, expected F32", view.dtype())));
            }
            if view.shape() != s.shape.as_slice() {
                return Err(ModelError::tensor(&s.name, format!("shape {:?}, expected {:?}", view.shape(), s.shape)));
            }
            let bytes = view.data();
            let data: Vec<f32> = bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            if let Some(i) = data.iter().position(|v| !v.is_finite()) {
                return Err(ModelError::tensor(&s.name, format!("non-finite value {} at index {i}", data[i])));
            }
            release(&self.mmap, bytes.as_ptr() as usize - base, bytes.len());
            out.tensors.insert(s.name.clone(), (s.shape.clone(), data));
        }
        let known: std::collections::HashSet<&str> = spec.iter().map(|s| s.name.as_str()).collect();
        let mut extra: Vec<&str> = st.names().into_iter().filter(|n| !known.contains(n) && !ignore(n)).collect();
        extra.sort_unstable();
        if let Some(name) = extra.first() {
            return Err(ModelError::tensor(*name, "not part of the model"));
        }
        Ok(out)
    }
}

/// Drop the pages of a copied range from this process's resident set.
fn release(mmap: &memmap2::Mmap, offset: usize, len: usize) {
    let page = 4096;
    let start = offset.div_ceil(page) * page;
    let end = (offset + len) / page * page;
    if end > start {
        // SAFETY: a read-only file mapping; DONTNEED only drops cached pages, which are
        // re-read from the file if touched again.
        let _ = unsafe { mmap.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, start, end - start) };
    }
}

/// Write f32 tensors (in the given order) and metadata to a safetensors file.
pub fn write_safetensors(
    path: &Path,
    tensors: &[(String, Vec<usize>, Vec<f32>)],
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

/// Read one f32 tensor (any shape) from a small file such as `--noise` or `--pixels`.
pub fn read_one_f32(path: &Path, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
    let wf = WeightFile::open(path)?;
    let st = wf.parse()?;
    let view = st.tensor(name).map_err(|_| ModelError::file(path, format!("no tensor '{name}'")))?;
    let data: Vec<f32> = match view.dtype() {
        Dtype::F32 => view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        other => return Err(ModelError::file(path, format!("tensor '{name}' is {other:?}, expected F32"))),
    };
    Ok((view.shape().to_vec(), data))
}

/// Copy a device tensor into a host vector of f32.
pub fn to_vec_f32(t: &Tensor) -> Result<Vec<f32>> {
    t.to_dtype(DType::F32).and_then(|t| t.flatten_all()).and_then(|t| t.to_vec1::<f32>()).ctx("reading a tensor back")
}
