//! A safetensors file read without a memory map.

use std::collections::HashMap;
use std::path::Path;

use safetensors::Dtype;

use crate::error::{ModelError, Result};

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
    pub(crate) fn check_unchanged(&self) -> Result<()> {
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

    /// Names of every tensor in the file.
    pub(crate) fn names(&self) -> Vec<String> {
        self.header.tensors().into_keys().collect()
    }

    /// Tensor `name`, which must exist, be F32 and have `shape`.
    pub(crate) fn read_checked(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let info = self.header.info(name).ok_or_else(|| ModelError::tensor(name, "missing"))?;
        if info.dtype != Dtype::F32 {
            return Err(ModelError::tensor(name, format!("dtype {:?}, expected F32", info.dtype)));
        }
        if info.shape != shape {
            return Err(ModelError::tensor(name, format!("shape {:?}, expected {shape:?}", info.shape)));
        }
        self.read_f32(name, info.data_offsets)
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
