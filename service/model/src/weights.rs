//! Weight files: the expected tensor list of a model ("spec"), strict validation against
//! it, and loading of safetensors files tensor by tensor.
//!
//! A file is read tensor by tensor with positional reads straight into the tensor's own
//! buffer, so loading a 600 MB backbone never holds the file and the copy at once, and a
//! file changed under the reader is refused instead of crashing it (see [`WeightFile`]).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use safetensors::Dtype;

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
///
/// The file is never memory-mapped: a mapped file that another process truncates kills the
/// reader with SIGBUS. It is opened without blocking (a FIFO or a device cannot stall the
/// loader), must be a regular file, and is read with positional reads, one tensor at a
/// time, into memory. Its identity, size and change times are compared before and after:
/// a file rewritten or truncated while it was read is refused, never half-used.
pub struct WeightFile {
    path: std::path::PathBuf,
    file: std::fs::File,
    before: Identity,
    /// Byte offset of the data section (8 + header length).
    data_start: u64,
    header: safetensors::tensor::Metadata,
}

/// What `fstat` says of a file, to notice a concurrent writer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Identity {
    dev: u64,
    ino: u64,
    len: u64,
    mtime: (i64, i64),
    ctime: (i64, i64),
}

impl Identity {
    fn of(file: &std::fs::File) -> std::io::Result<Self> {
        use std::os::unix::fs::MetadataExt;
        let m = file.metadata()?;
        Ok(Self {
            dev: m.dev(),
            ino: m.ino(),
            len: m.len(),
            mtime: (m.mtime(), m.mtime_nsec()),
            ctime: (m.ctime(), m.ctime_nsec()),
        })
    }
}

/// Largest safetensors header accepted (the format's own bound).
const MAX_HEADER: u64 = 100_000_000;

impl WeightFile {
    pub fn open(path: &Path) -> Result<Self> {
        use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
        let file = std::fs::OpenOptions::new()
            .read(true)
            // Opening a FIFO for reading would block until a writer appears.
            .custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY)
            .open(path)
            .map_err(|e| ModelError::file(path, e))?;
        let kind = file.metadata().map_err(|e| ModelError::file(path, e))?.file_type();
        if !kind.is_file() {
            let what = if kind.is_dir() {
                "a directory"
            } else if kind.is_fifo() {
                "a FIFO"
            } else if kind.is_char_device() || kind.is_block_device() {
                "a device"
            } else if kind.is_socket() {
                "a socket"
            } else {
                "a special file"
            };
            return Err(ModelError::file(path, format!("is {what}, not a regular file")));
        }
        let before = Identity::of(&file).map_err(|e| ModelError::file(path, e))?;
        let bad = |why: String| ModelError::file(path, format!("not a valid safetensors file: {why}"));
        let mut len8 = [0u8; 8];
        read_at(&file, &mut len8, 0).map_err(|e| bad(format!("reading the header length: {e}")))?;
        let n = u64::from_le_bytes(len8);
        if n > MAX_HEADER || 8 + n > before.len {
            return Err(bad(format!("header length {n} for a file of {} bytes", before.len)));
        }
        let mut text = vec![0u8; n as usize];
        read_at(&file, &mut text, 8).map_err(|e| bad(format!("reading the header: {e}")))?;
        let header: safetensors::tensor::Metadata =
            serde_json::from_slice(&text).map_err(|e| bad(format!("header: {e}")))?;
        let data_len = header.data_len() as u64;
        if 8 + n + data_len != before.len {
            return Err(bad(format!(
                "the header describes {} bytes, the file has {} (truncated or padded?)",
                8 + n + data_len,
                before.len
            )));
        }
        Ok(Self { path: path.to_path_buf(), file, before, data_start: 8 + n, header })
    }

    /// The `__metadata__` map (empty when absent).
    pub fn metadata(&self) -> Result<HashMap<String, String>> {
        Ok(self.header.metadata().clone().unwrap_or_default())
    }

    /// Refuse the file if it changed since it was opened, or if its path now names another
    /// file (replaced, by a rename or by a FIFO, directory or device, while it was read).
    fn check_unchanged(&self) -> Result<()> {
        use std::os::unix::fs::MetadataExt;
        let named = std::fs::metadata(&self.path).map(|m| (m.dev(), m.ino()));
        if named.ok() != Some((self.before.dev, self.before.ino)) {
            return Err(ModelError::file(&self.path, "was replaced by another file while it was being read"));
        }
        let now = Identity::of(&self.file).map_err(|e| ModelError::file(&self.path, e))?;
        if now != self.before {
            return Err(ModelError::file(
                &self.path,
                "changed while it was being read (another process wrote or truncated it in place); \
                 write checkpoints elsewhere and rename them in",
            ));
        }
        Ok(())
    }

    /// Validate against `spec` and copy every tensor out. Tensors whose name satisfies
    /// `ignore` are skipped (HF's int64 `position_ids`). The first offending tensor, in spec
    /// order, then extras in sorted order, is named in the error.
    pub fn load(&self, spec: &[TensorSpec], ignore: impl Fn(&str) -> bool) -> Result<HostTensors> {
        let mut out = HostTensors::default();
        let infos = self.header.tensors();
        for s in spec {
            let info = infos.get(&s.name).ok_or_else(|| ModelError::tensor(&s.name, "missing"))?;
            if info.dtype != Dtype::F32 {
                return Err(ModelError::tensor(&s.name, format!("dtype {:?}, expected F32", info.dtype)));
            }
            if info.shape != s.shape {
                return Err(ModelError::tensor(&s.name, format!("shape {:?}, expected {:?}", info.shape, s.shape)));
            }
            let data = self.read_f32(&s.name, info.data_offsets)?;
            if let Some(i) = data.iter().position(|v| !v.is_finite()) {
                return Err(ModelError::tensor(&s.name, format!("non-finite value {} at index {i}", data[i])));
            }
            out.tensors.insert(s.name.clone(), (s.shape.clone(), data));
        }
        let known: std::collections::HashSet<&str> = spec.iter().map(|s| s.name.as_str()).collect();
        let mut extra: Vec<&str> =
            infos.keys().map(String::as_str).filter(|n| !known.contains(n) && !ignore(n)).collect();
        extra.sort_unstable();
        if let Some(name) = extra.first() {
            return Err(ModelError::tensor(*name, "not part of the model"));
        }
        self.check_unchanged()?;
        Ok(out)
    }

    /// Read one f32 tensor's bytes (offsets relative to the data section).
    fn read_f32(&self, name: &str, (start, end): (usize, usize)) -> Result<Vec<f32>> {
        let n = (end - start) / 4;
        let mut data = vec![0f32; n];
        // SAFETY: the byte view covers exactly the vector's initialised storage, and every
        // bit pattern is a valid f32, so filling it byte-wise is sound.
        let bytes = unsafe { std::slice::from_raw_parts_mut(data.as_mut_ptr().cast::<u8>(), n * 4) };
        read_at(&self.file, bytes, self.data_start + start as u64)
            .map_err(|e| ModelError::file(&self.path, format!("reading tensor '{name}': {e}")))?;
        if cfg!(target_endian = "big") {
            for v in &mut data {
                *v = f32::from_bits(u32::from_le(v.to_bits()));
            }
        }
        Ok(data)
    }
}

/// Fill `buf` from `offset`; a file that ends early (truncated meanwhile) is an error.
fn read_at(file: &std::fs::File, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    use std::os::unix::fs::FileExt;
    file.read_exact_at(buf, offset)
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
    let info = wf.header.info(name).ok_or_else(|| ModelError::file(path, format!("no tensor '{name}'")))?;
    if info.dtype != Dtype::F32 {
        return Err(ModelError::file(path, format!("tensor '{name}' is {:?}, expected F32", info.dtype)));
    }
    let data = wf.read_f32(name, info.data_offsets)?;
    wf.check_unchanged()?;
    Ok((info.shape.clone(), data))
}

/// Copy a device tensor into a host vector of f32.
pub fn to_vec_f32(t: &Tensor) -> Result<Vec<f32>> {
    t.to_dtype(DType::F32).and_then(|t| t.flatten_all()).and_then(|t| t.to_vec1::<f32>()).ctx("reading a tensor back")
}
