//! Loading the frozen backbone: a Hugging Face CLIP directory (`config.json`,
//! `model.safetensors`, `tokenizer.json`), a repo id found in the offline Hugging Face
//! cache, or the seeded synthetic backbone embedded in the binary.

use std::path::{Path, PathBuf};

use std::collections::HashMap;

use candle_core::{Device, Tensor};

use crate::clip::{ClipConfig, ClipModel, ClipText, ClipVision};
use crate::error::{CandleContext, ModelError, Result};
use crate::nn::{Mode, Target};
use crate::size::ModelSize;
use crate::weights::synthetic::{self, Scheme};
use crate::weights::{write_safetensors, WeightFile, Weights};

/// CLIP's start and end tokens.
pub const SOT: u32 = 49406;
pub const EOT: u32 = 49407;

/// The real CLIP BPE tokenizer (`tokenizer.json` of openai/clip-vit-base-patch16, built
/// from open_clip's vocabulary; MIT licence notice in assets/clip/LICENSE-open_clip).
pub const CLIP_TOKENIZER_JSON: &[u8] = include_bytes!("../../../assets/clip/tokenizer.json");

/// Where a backbone came from, shown wherever the model is reported.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BackboneSource {
    /// A directory in the Hugging Face layout.
    Dir(PathBuf),
    /// Random weights from a seed: not a trained model.
    Synthetic { size: ModelSize, seed: u64 },
}

impl std::fmt::Display for BackboneSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Dir(p) => write!(f, "{}", p.display()),
            Self::Synthetic { size, seed } => {
                let shapes = size.shapes();
                write!(f, "SYNTHETIC {size} backbone ({shapes}, seeded random CLIP weights, seed {seed}; not a trained model)")
            }
        }
    }
}

/// CLIP tokenizer with docs/model.md's rules: start and end tokens, at most the context length,
/// no empty text and no truncation.
pub struct ClipTokenizer {
    inner: tokenizers::Tokenizer,
    max_tokens: usize,
}

impl ClipTokenizer {
    pub fn from_bytes(bytes: &[u8], max_tokens: usize) -> Result<Self> {
        let inner = tokenizers::Tokenizer::from_bytes(bytes)
            .map_err(|e| ModelError::config("tokenizer.json", format!("not a tokenizer: {e}")))?;
        let t = Self { inner, max_tokens };
        // A tokenizer.json without CLIP's post-processor would silently drop the start and
        // end tokens; refuse it at load time rather than at the first request.
        let probe = t.encode("a").map_err(|e| ModelError::config("tokenizer.json", e.to_string()))?;
        if probe.len() != 3 {
            return Err(ModelError::config(
                "tokenizer.json",
                format!("'a' gives {probe:?}, expected [49406, id, 49407]"),
            ));
        }
        Ok(t)
    }

    pub fn max_tokens(&self) -> usize {
        self.max_tokens
    }

    /// Token ids, start and end tokens included.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        if text.trim().is_empty() {
            return Err(ModelError::Instruction("empty or whitespace-only".into()));
        }
        let enc = self.inner.encode(text, true).map_err(|e| ModelError::Instruction(format!("tokenizer: {e}")))?;
        let ids = enc.get_ids().to_vec();
        if ids.len() > self.max_tokens {
            return Err(ModelError::Instruction(format!(
                "{} tokens with <|startoftext|> and <|endoftext|>; the limit is {}",
                ids.len(),
                self.max_tokens
            )));
        }
        if ids.first() != Some(&SOT) || ids.last() != Some(&EOT) || ids.len() < 3 {
            return Err(ModelError::Instruction(format!(
                "tokenizer gave {ids:?}, not <|startoftext|> text <|endoftext|>"
            )));
        }
        Ok(ids)
    }
}

/// Arithmetic of linear layers: the frozen backbone's (`--backbone-precision`) or the
/// policy heads' (`--heads-precision`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// f32 throughout: exact to docs/model.md within the golden tolerance. The default.
    #[default]
    F32,
    /// Opt-in: linear layers (the backbone's patch embedding, qkv, out, fc1, fc2 of both
    /// towers; the heads' every projection) with bf16 inputs and f32 sums, on the CPU's best bf16 kernel (AMX, AVX512-BF16, or the f32
    /// kernels on the widened values: [`crate::kernels::bf16`]); attention and norms stay f32. Backbone
    /// features stay within cosine 0.9999 of f32 (tested on the golden inputs).
    Bf16,
    /// Opt-in: the same linear layers with int8 products: weights quantized per output
    /// channel, activations per token on every call, exact i32 sums, on the CPU's best int8
    /// kernel (AVX512-VNNI, AVX2 or scalar: [`crate::kernels::int8`], bit-identical to each
    /// other); attention and norms stay f32. Backbone features stay within cosine 0.999 of
    /// f32 (tested on the golden inputs).
    Int8,
}

impl std::str::FromStr for Precision {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "f32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            "int8" => Ok(Self::Int8),
            o => Err(ModelError::config("precision", format!("'{o}': expected f32, bf16 or int8"))),
        }
    }
}

impl Precision {
    /// The name `--backbone-precision` and `--heads-precision` take.
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
            Self::Int8 => "int8",
        }
    }

    /// Whether layers of `what` (`backbone`, `heads`) now at `now`, on `device` in `mode`,
    /// can switch to `self`: reduced modes need a CPU device and the serving mode (their
    /// kernels are CPU kernels of the serving mode), and there is no way back to f32 (the
    /// packed weights replace the f32 path; reload instead). Each reduced mode runs on
    /// every CPU, bf16 fastest with AMX or AVX512-BF16, int8 with AVX512-VNNI, unless
    /// `LMOE_BF16_KERNEL` or `LMOE_INT8_KERNEL` forces a kernel this CPU lacks.
    pub(crate) fn check_switch(self, what: &str, now: Precision, device: &Device, mode: Mode) -> Result<()> {
        let (field, name) = (format!("{what} precision"), self.name());
        if self == Precision::F32 {
            return Err(ModelError::config(field, format!("a {} {what} cannot go back to f32: reload it", now.name())));
        }
        if !device.is_cpu() {
            return Err(ModelError::config(
                field,
                format!("{name} runs on the CPU's {name} kernels only; use f32 on this device"),
            ));
        }
        if mode != Mode::Kernel {
            return Err(ModelError::config(
                field,
                format!("{name} is a kernel of the serving mode; the {what} run in {mode} mode"),
            ));
        }
        match self {
            Precision::Bf16 => crate::kernels::bf16::Bf16Kernel::forced().map(|_| ()),
            Precision::Int8 => crate::kernels::int8::Int8Kernel::forced().map(|_| ()),
            Precision::F32 => Ok(()),
        }
        .map_err(|e| ModelError::config(field, e))
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::F32 => f.write_str("f32"),
            Self::Bf16 => write!(f, "bf16 ({}, opt-in)", crate::kernels::bf16::Bf16Kernel::best().name()),
            Self::Int8 => write!(f, "int8 ({}, opt-in)", crate::kernels::int8::Int8Kernel::best().name()),
        }
    }
}

/// The frozen CLIP backbone, resident once and shared by every checkpoint.
pub struct Backbone {
    pub config: ClipConfig,
    pub vision: ClipVision,
    pub text: ClipText,
    pub tokenizer: ClipTokenizer,
    pub source: BackboneSource,
    pub device: Device,
    /// How the towers compute ([`Mode::Kernel`] unless asked otherwise).
    pub mode: Mode,
    /// xxh3-64 over the tensors' names, shapes and values (what a trainer's feature cache
    /// and a trained checkpoint's `lmoe.backbone` name).
    pub content_hash: u64,
    precision: Precision,
}

impl std::fmt::Debug for Backbone {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Backbone").field("source", &self.source).field("block", &self.config.block()).finish()
    }
}

/// Resolve `arg` to a backbone directory: an existing directory, or a Hugging Face repo id
/// (`owner/name`) looked up offline in `$HF_HUB_CACHE`, `$HF_HOME/hub` or
/// `~/.cache/huggingface/hub`.
pub fn resolve_backbone_dir(arg: &str) -> Result<PathBuf> {
    let p = Path::new(arg);
    if p.is_dir() {
        return Ok(p.to_path_buf());
    }
    let looks_like_repo = arg.split('/').count() == 2 && !arg.starts_with('.') && !arg.starts_with('/');
    if !looks_like_repo {
        return Err(ModelError::file(p, "no such backbone directory"));
    }
    let cache = hf_cache_dir()
        .ok_or_else(|| ModelError::file(p, "not a directory, and no Hugging Face cache found (HOME unset)"))?;
    let repo = cache.join(format!("models--{}", arg.replace('/', "--")));
    let snapshots = repo.join("snapshots");
    let rev = std::fs::read_to_string(repo.join("refs").join("main")).ok().map(|s| s.trim().to_string());
    let dir = match rev {
        Some(r) if snapshots.join(&r).is_dir() => snapshots.join(r),
        _ => {
            let mut dirs: Vec<PathBuf> = std::fs::read_dir(&snapshots)
                .map_err(|e| ModelError::file(&snapshots, format!("repo '{arg}' not in the Hugging Face cache: {e}")))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_dir())
                .collect();
            dirs.sort();
            match dirs.as_slice() {
                [one] => one.clone(),
                [] => return Err(ModelError::file(&snapshots, "no snapshot")),
                _ => return Err(ModelError::file(&snapshots, "several snapshots and no refs/main to choose one")),
            }
        }
    };
    Ok(dir)
}

fn hf_cache_dir() -> Option<PathBuf> {
    if let Some(c) = std::env::var_os("HF_HUB_CACHE") {
        return Some(PathBuf::from(c));
    }
    if let Some(h) = std::env::var_os("HF_HOME") {
        return Some(PathBuf::from(h).join("hub"));
    }
    std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache").join("huggingface").join("hub"))
}

/// Hugging Face files carry the int64 `position_ids` buffers, which the towers do not read.
fn is_position_ids(name: &str) -> bool {
    name.ends_with(".position_ids")
}

impl Backbone {
    /// Load from a Hugging Face directory or cached repo id. `target`: a device (kernel
    /// mode) or a [`Target`] naming the mode.
    pub fn load(arg: &str, target: impl Into<Target>) -> Result<Self> {
        let target = target.into();
        let dir = resolve_backbone_dir(arg)?;
        let cfg_path = dir.join("config.json");
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| ModelError::file(&cfg_path, e))?;
        let config = ClipConfig::from_json_str(&text)?;
        let vb = Weights::from_file(WeightFile::open(&dir.join("model.safetensors"))?, &target);
        let model = ClipModel::new(&vb, &config)?;
        let hash = vb.finish(is_position_ids)?.content_hash;
        let tok_path = dir.join("tokenizer.json");
        let tok = std::fs::read(&tok_path).map_err(|e| ModelError::file(&tok_path, e))?;
        Self::build(config, model, &tok, BackboneSource::Dir(dir), target, hash)
    }

    /// The seeded synthetic backbone of a built-in size, generated in memory.
    pub fn synthetic(size: ModelSize, seed: u64, target: impl Into<Target>) -> Result<Self> {
        let target = target.into();
        let config = size.clip();
        let vb = Weights::from_host(synthetic_tensors(size, &config, seed)?, &target);
        let model = ClipModel::new(&vb, &config)?;
        let hash = vb.finish(|_| false)?.content_hash;
        let source = BackboneSource::Synthetic { size, seed };
        Self::build(config, model, CLIP_TOKENIZER_JSON, source, target, hash)
    }

    fn build(
        config: ClipConfig,
        model: ClipModel,
        tok: &[u8],
        source: BackboneSource,
        target: Target,
        content_hash: u64,
    ) -> Result<Self> {
        let tokenizer = ClipTokenizer::from_bytes(tok, config.text_config.max_position_embeddings)?;
        Ok(Self {
            vision: model.vision,
            text: model.text,
            config,
            tokenizer,
            source,
            device: target.device,
            mode: target.mode,
            content_hash,
            precision: Precision::F32,
        })
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Switch the backbone's linear layers to `p`. bf16 and int8 need a CPU device and the
    /// serving mode; each runs on every CPU, bf16 fastest with AMX or AVX512-BF16, int8 with
    /// AVX512-VNNI.
    pub fn set_precision(&mut self, p: Precision) -> Result<()> {
        if p == self.precision {
            return Ok(());
        }
        p.check_switch("backbone", self.precision, &self.device, self.mode)?;
        self.vision.use_precision(p)?;
        self.text.use_precision(p)?;
        self.precision = p;
        Ok(())
    }

    /// Vision `last_hidden_state` of `(10, 3, S, S)` pixel values.
    pub fn vision_hidden(&self, pixel_values: &Tensor) -> Result<Tensor> {
        self.vision.forward(pixel_values).ctx("CLIP vision forward")
    }

    /// [`vision_hidden`](Self::vision_hidden) of several requests' pixel values, each
    /// `(10, 3, S, S)`: each embedded on its own, the blocks over all of them at once
    /// (`(10 per request, N, Hv)`, in their order).
    pub fn vision_hidden_of(&self, pixel_values: &[Tensor]) -> Result<Tensor> {
        let embedded: Vec<Tensor> = pixel_values
            .iter()
            .map(|p| self.vision.embed(p))
            .collect::<candle_core::Result<_>>()
            .ctx("CLIP patches")?;
        let x = match embedded.len() {
            1 => embedded[0].clone(),
            _ => Tensor::cat(&embedded, 0).ctx("CLIP patches")?,
        };
        self.vision.encode(&x).ctx("CLIP vision forward")
    }

    /// Text `last_hidden_state` of token ids.
    pub fn text_hidden(&self, ids: &[u32]) -> Result<Tensor> {
        self.text.forward(ids).ctx("CLIP text forward")
    }
}

/// Standard deviation of the `sim` backbone's vision position embeddings (CLIP's synthetic
/// 0.02 elsewhere). A random ViT's tokens are then told apart by where they are, as a
/// trained CLIP's are: at 0.02 the position is about 3% of a token's norm and attention
/// pooling over the blocks' tokens keeps their colour but hardly their place.
pub const SIM_POSITION_STD: f32 = 0.5;

/// The seeded tensors of a synthetic backbone: CLIP's synthetic scheme, and for `sim` its
/// vision position embeddings scaled to [`SIM_POSITION_STD`].
fn synthetic_tensors(size: ModelSize, config: &ClipConfig, seed: u64) -> Result<crate::weights::HostTensors> {
    let mut t = synthetic::generate(&ClipModel::spec(config)?, seed, Scheme::Backbone);
    if size == ModelSize::Sim {
        let name = "vision_model.embeddings.position_embedding.weight";
        let (_, data) = t.tensors.get_mut(name).ok_or_else(|| ModelError::config("backbone", format!("no {name}")))?;
        data.iter_mut().for_each(|v| *v *= SIM_POSITION_STD / 0.02);
    }
    Ok(t)
}

/// Write a synthetic backbone directory in the Hugging Face layout: `model.safetensors`
/// (with the two int64 `position_ids`), `config.json` and the real CLIP `tokenizer.json`.
/// Returns the number of f32 parameters.
pub fn write_synthetic_dir(size: ModelSize, seed: u64, out: &Path) -> Result<usize> {
    let config = size.clip();
    std::fs::create_dir_all(out).map_err(|e| ModelError::file(out, e))?;
    let spec = ClipModel::spec(&config)?;
    let tensors = synthetic_tensors(size, &config, seed)?.ordered(spec.iter().map(|(s, _)| s));
    let n_params: usize = tensors.iter().map(|(_, _, d)| d.len()).sum();
    let n_vis = config.tokens_per_view();
    let n_txt = config.text_config.max_position_embeddings;
    let ids = vec![
        ("text_model.embeddings.position_ids".to_string(), vec![1, n_txt], (0..n_txt as i64).collect()),
        ("vision_model.embeddings.position_ids".to_string(), vec![1, n_vis], (0..n_vis as i64).collect()),
    ];
    let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
    write_safetensors(&out.join("model.safetensors"), &tensors, &ids, meta)?;
    let label = format!("SYNTHETIC: seeded random CLIP weights ({size}, seed {seed}) written by lmoe make-backbone; not a trained model");
    let json = serde_json::json!({
        "architectures": ["CLIPModel"],
        "model_type": "clip",
        "lmoe_synthetic": label,
        "projection_dim": config.projection_dim,
        "logit_scale_init_value": crate::clip::LOGIT_SCALE_INIT,
        "text_config": config.text_config,
        "vision_config": config.vision_config,
    });
    let cfg_path = out.join("config.json");
    let text = serde_json::to_string_pretty(&json).map_err(|e| ModelError::file(&cfg_path, e))?;
    std::fs::write(&cfg_path, text).map_err(|e| ModelError::file(&cfg_path, e))?;
    let tok = out.join("tokenizer.json");
    std::fs::write(&tok, CLIP_TOKENIZER_JSON).map_err(|e| ModelError::file(&tok, e))?;
    Ok(n_params)
}
