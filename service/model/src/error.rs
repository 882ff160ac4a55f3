//! The one error type of `lmoe-model`. Every variant carries enough context to be
//! reported in one line by a binary.

use std::path::PathBuf;

/// Errors of the policy model: loading, validation and inference.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A policy or backbone configuration is invalid; `field` is the dotted path.
    #[error("config field '{field}': {reason}")]
    Config { field: String, reason: String },
    /// A checkpoint's safetensors metadata is missing or wrong.
    #[error("metadata '{key}': {reason}")]
    Metadata { key: String, reason: String },
    /// A tensor is missing, extra, mis-shaped, of the wrong dtype or non-finite.
    #[error("tensor '{name}': {reason}")]
    Tensor { name: String, reason: String },
    /// A file could not be read or parsed.
    #[error("{}: {reason}", path.display())]
    File { path: PathBuf, reason: String },
    /// The instruction cannot be tokenized into CLIP's context.
    #[error("instruction: {0}")]
    Instruction(String),
    /// The camera frame is not a usable input.
    #[error("frame: {0}")]
    Frame(String),
    /// The proprioception vector is not usable.
    #[error("proprio: {0}")]
    Proprio(String),
    /// The initial noise sample is not usable.
    #[error("noise: {0}")]
    Noise(String),
    /// A real-time-chunking prefix is not usable (its width, length, delay or values).
    #[error("prefix: {0}")]
    Prefix(String),
    /// Training data or a training step is not usable (a sample's shape, a timestep, a
    /// data file's row or column).
    #[error("training: {0}")]
    Training(String),
    /// A model output was not finite (a poisoned checkpoint or input).
    #[error("non-finite output in {0}")]
    NonFinite(&'static str),
    /// An error inside candle, with the operation that raised it (without the backtrace
    /// candle attaches when `RUST_BACKTRACE` is set, so it still reads as one line).
    #[error("{context}: {}", candle_message(source))]
    Candle {
        context: &'static str,
        #[source]
        source: candle_core::Error,
    },
}

pub type Result<T, E = ModelError> = std::result::Result<T, E>;

/// A candle error's message without its captured backtrace.
pub fn candle_message(e: &candle_core::Error) -> String {
    match e {
        candle_core::Error::WithBacktrace { inner, .. } => candle_message(inner),
        candle_core::Error::Context { inner, context } => format!("{context}: {}", candle_message(inner)),
        e => e.to_string(),
    }
}

impl ModelError {
    pub(crate) fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Config { field: field.into(), reason: reason.into() }
    }
    pub(crate) fn tensor(name: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Tensor { name: name.into(), reason: reason.into() }
    }
    pub(crate) fn file(path: impl Into<PathBuf>, reason: impl std::fmt::Display) -> Self {
        Self::File { path: path.into(), reason: reason.to_string() }
    }
}

/// Attach an operation name to a candle result.
pub(crate) trait CandleContext<T> {
    fn ctx(self, context: &'static str) -> Result<T>;
}

impl<T> CandleContext<T> for candle_core::Result<T> {
    fn ctx(self, context: &'static str) -> Result<T> {
        self.map_err(|source| ModelError::Candle { context, source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candle_errors_read_as_one_line_even_with_a_backtrace() {
        let inner = candle_core::Error::Msg("no CUDA device".into());
        let bt = candle_core::Error::WithBacktrace {
            inner: Box::new(inner),
            backtrace: Box::new(std::backtrace::Backtrace::force_capture()),
        };
        assert!(bt.to_string().contains('\n'), "candle prints the backtrace");
        let e = ModelError::Candle { context: "opening the device", source: bt };
        assert_eq!(e.to_string(), "opening the device: no CUDA device");
    }
}
