//! # lmoe-model
//!
//! The numerics of the LCVR + LMoE-DP policy, exactly as docs/model.md specifies them:
//! preprocessing of a camera frame into 10 CLIP views, the frozen CLIP ViT-B/16 backbone
//! in the Hugging Face layout, LCVR, the transformer denoiser, the sequence-level gate
//! with MDN experts (only the top-1 expert runs), and DDIM sampling.
//!
//! This crate knows nothing about transport: it takes borrowed pixels and plain slices and
//! returns plain vectors.
//!
//! Layout, bottom up: [`kernels`] (CPU arithmetic on slices) <- [`nn`] (layers that pick
//! kernel, portable or differentiable ops by [`Mode`]) <- [`clip`] and [`policy`] (the
//! model files: config, `new(vb, cfg)`, `forward`) <- [`backbone`] and [`checkpoint`]
//! (loading and writing, through [`weights::Weights`]) <- [`engine`] (one step end to end).
//!
//! ```no_run
//! use std::sync::Arc;
//! use lmoe_model::{Backbone, Engine, FrameRef, ImageInput, ModelSize, Noise, Policy, StepRequest};
//!
//! # fn main() -> lmoe_model::Result<()> {
//! let dev = candle_core::Device::Cpu;
//! let backbone = Arc::new(Backbone::synthetic(ModelSize::Tiny, 0, &dev)?);
//! let policy = Policy::synthetic(ModelSize::Tiny.policy(), "tiny", 1, backbone.tokenizer.max_tokens(), &dev)?;
//! let engine = Engine::new(backbone, 64);
//! let pixels = vec![128u8; 480 * 640 * 3];
//! let out = engine.step(&policy, &StepRequest {
//!     image: ImageInput::Frame(FrameRef::rgb(&pixels, 640, 480)),
//!     instruction: "pick up the red cup",
//!     proprio: &[0.0; 7],
//!     noise: Noise::Seed(7),
//!     prefix: None,
//! })?;
//! assert_eq!(out.actions.len(), out.horizon * out.action_dim);
//! # Ok(()) }
//! ```

pub mod backbone;
pub mod checkpoint;
pub mod clip;
pub mod config;
pub mod ddim;
pub mod engine;
pub mod error;
pub mod guidance;
pub mod kernels;
pub mod nn;
pub mod policy;
pub mod preprocess;
pub mod rng;
pub mod size;
pub mod target;
pub mod train;
pub mod weights;

pub use backbone::{Backbone, BackboneSource, ClipTokenizer, Precision};
pub use checkpoint::{CheckpointSource, Policy};
pub use config::{PolicyConfig, N_VIEWS};
pub use engine::{
    Engine, ImageInput, Noise, Prefix, RtcForm, StageTimings, StepOutput, StepRequest, Trace, PROPRIO_ABS_MAX,
};
pub use error::{ModelError, Result};
pub use policy::StepInfo;
pub use preprocess::{FrameRef, PixelFormat, Preprocessor};
pub use size::ModelSize;
pub use target::{Mode, Target};
