//! The frozen CLIP backbone in the Hugging Face `openai/clip-vit-base-patch16` layout
//! (docs/model.md section 3): vision `last_hidden_state` (before `post_layernorm`) and text
//! `last_hidden_state` (after `final_layer_norm`, causal).
//!
//! Written out here instead of using candle-transformers' CLIP, which silently
//! random-initialises missing weights and returns only pooled vision output.

use candle_core::{Tensor, D};
use serde::Deserialize;

use crate::error::{CandleContext, ModelError, Result};
use crate::nn::{Act, Attention, Cols, LayerNorm, Linear};
use crate::weights::{Role, TensorSpec, Weights};

fn d_text_vocab() -> usize {
    49408
}
fn d_text_hidden() -> usize {
    512
}
fn d_text_inter() -> usize {
    2048
}
fn d_layers() -> usize {
    12
}
fn d_text_heads() -> usize {
    8
}
fn d_max_pos() -> usize {
    77
}
fn d_act() -> String {
    "quick_gelu".into()
}
fn d_eps() -> f64 {
    1e-5
}
fn d_vis_hidden() -> usize {
    768
}
fn d_vis_inter() -> usize {
    3072
}
fn d_vis_heads() -> usize {
    12
}
fn d_image() -> usize {
    224
}
fn d_patch() -> usize {
    32
}
fn d_channels() -> usize {
    3
}
fn d_proj() -> usize {
    512
}

/// `text_config` of a Hugging Face CLIP `config.json` (absent fields take HF's defaults).
#[derive(Debug, Clone, PartialEq, serde::Serialize, Deserialize)]
pub struct ClipTextConfig {
    #[serde(default = "d_text_vocab")]
    pub vocab_size: usize,
    #[serde(default = "d_text_hidden")]
    pub hidden_size: usize,
    #[serde(default = "d_text_inter")]
    pub intermediate_size: usize,
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "d_text_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "d_max_pos")]
    pub max_position_embeddings: usize,
    #[serde(default = "d_act")]
    pub hidden_act: String,
    #[serde(default = "d_eps")]
    pub layer_norm_eps: f64,
}

/// `vision_config` of a Hugging Face CLIP `config.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, Deserialize)]
pub struct ClipVisionConfig {
    #[serde(default = "d_vis_hidden")]
    pub hidden_size: usize,
    #[serde(default = "d_vis_inter")]
    pub intermediate_size: usize,
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "d_vis_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "d_image")]
    pub image_size: usize,
    #[serde(default = "d_patch")]
    pub patch_size: usize,
    #[serde(default = "d_channels")]
    pub num_channels: usize,
    #[serde(default = "d_act")]
    pub hidden_act: String,
    #[serde(default = "d_eps")]
    pub layer_norm_eps: f64,
}

/// A Hugging Face `CLIPModel` `config.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, Deserialize)]
pub struct ClipConfig {
    pub text_config: ClipTextConfig,
    pub vision_config: ClipVisionConfig,
    #[serde(default = "d_proj")]
    pub projection_dim: usize,
}

impl ClipConfig {
    /// The `openai/clip-vit-base-patch16` configuration: Hugging Face's defaults with
    /// 16-pixel patches.
    pub fn vit_b16() -> Self {
        Self::from_json_str(r#"{"text_config": {}, "vision_config": {"patch_size": 16}}"#)
            .expect("the built-in ViT-B/16 config is valid")
    }

    /// The reference's `tiny` backbone (2 layers, width 32).
    pub fn tiny() -> Self {
        let mut c = Self::vit_b16();
        c.text_config.hidden_size = 32;
        c.text_config.intermediate_size = 64;
        c.text_config.num_hidden_layers = 2;
        c.text_config.num_attention_heads = 2;
        c.vision_config.hidden_size = 32;
        c.vision_config.intermediate_size = 64;
        c.vision_config.num_hidden_layers = 2;
        c.vision_config.num_attention_heads = 2;
        c.projection_dim = 16;
        c
    }

    /// The simulated benchmark's backbone: the tiny widths on 112-pixel views (7 x 7
    /// patches, 50 tokens a view), so its heads train in minutes on a CPU.
    pub fn sim() -> Self {
        let mut c = Self::tiny();
        c.vision_config.image_size = 112;
        c
    }

    pub fn from_json_str(text: &str) -> Result<Self> {
        let c: Self = serde_json::from_str(text)
            .map_err(|e| ModelError::config("backbone config.json", format!("not a CLIP config: {e}")))?;
        c.validate()?;
        Ok(c)
    }

    fn validate(&self) -> Result<()> {
        let (t, v) = (&self.text_config, &self.vision_config);
        let checks = [
            ("text_config.hidden_act", t.hidden_act == "quick_gelu", "only quick_gelu is implemented"),
            ("vision_config.hidden_act", v.hidden_act == "quick_gelu", "only quick_gelu is implemented"),
            ("vision_config.num_channels", v.num_channels == 3, "must be 3 (RGB)"),
            (
                "text_config.num_attention_heads",
                t.num_attention_heads > 0 && t.hidden_size % t.num_attention_heads == 0,
                "must divide hidden_size",
            ),
            (
                "vision_config.num_attention_heads",
                v.num_attention_heads > 0 && v.hidden_size % v.num_attention_heads == 0,
                "must divide hidden_size",
            ),
            (
                "vision_config.patch_size",
                v.patch_size > 0 && v.image_size % v.patch_size == 0,
                "must divide image_size",
            ),
            ("text_config.max_position_embeddings", t.max_position_embeddings >= 2, "must hold start and end tokens"),
            ("text_config.vocab_size", t.vocab_size >= 49408, "must hold CLIP's 49408 tokens"),
        ];
        match checks.iter().find(|(_, ok, _)| !ok) {
            Some((f, _, why)) => Err(ModelError::config(format!("backbone {f}"), *why)),
            None => Ok(()),
        }
    }

    /// The policy config's `backbone` block this backbone satisfies.
    pub fn block(&self) -> crate::config::BackboneBlock {
        crate::config::BackboneBlock {
            vision_hidden: self.vision_config.hidden_size,
            text_hidden: self.text_config.hidden_size,
            image_size: self.vision_config.image_size,
            patch_size: self.vision_config.patch_size,
        }
    }

    pub fn tokens_per_view(&self) -> usize {
        let g = self.vision_config.image_size / self.vision_config.patch_size;
        g * g + 1
    }

    /// Every F32 tensor of the Hugging Face file (the two int64 `position_ids` excluded),
    /// in `CLIPModel.state_dict()` order, as [`ClipModel::new`] asks for them.
    pub fn spec(&self) -> Result<Vec<TensorSpec>> {
        Ok(ClipModel::spec(self)?.into_iter().map(|(s, _)| s).collect())
    }
}

// ------------------------------------------------------------------------------------
// CLIP encoder
// ------------------------------------------------------------------------------------

/// One pre-LN encoder block of either tower.
#[derive(Debug, Clone)]
struct ClipLayer {
    ln1: LayerNorm,
    qkv: Linear,
    attn: Attention,
    out: Linear,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl ClipLayer {
    fn new(vb: &Weights, h: usize, inter: usize, heads: usize, eps: f64) -> Result<Self> {
        let sa = vb.pp("self_attn");
        let k = Linear::new(&sa.pp("k_proj"), h, h, true)?;
        let v = Linear::new(&sa.pp("v_proj"), h, h, true)?;
        let q = Linear::new(&sa.pp("q_proj"), h, h, true)?;
        let out = Linear::new(&sa.pp("out_proj"), h, h, true)?;
        Ok(Self {
            ln1: LayerNorm::new(&vb.pp("layer_norm1"), h, eps)?,
            // q, k and v read the same input: one product with the three weights stacked.
            qkv: Linear::stack(&[q, k, v])?,
            attn: Attention::new(heads, heads, h / heads, vb.mode()),
            out,
            fc1: Linear::new(&vb.pp("mlp.fc1"), inter, h, true)?,
            fc2: Linear::new(&vb.pp("mlp.fc2"), h, inter, true)?,
            ln2: LayerNorm::new(&vb.pp("layer_norm2"), h, eps)?,
        })
    }

    fn use_precision(&mut self, p: crate::Precision) -> Result<()> {
        for l in [&mut self.qkv, &mut self.out, &mut self.fc1, &mut self.fc2] {
            l.use_precision(p)?;
        }
        Ok(())
    }

    /// `causal` masks future tokens (the text tower).
    fn forward(&self, x: &Tensor, causal: bool) -> candle_core::Result<Tensor> {
        let d = x.dim(D::Minus1)?;
        let qkv = self.qkv.forward(&self.ln1.forward(x)?)?;
        let a = self.attn.forward(Cols::new(&qkv, 0), Cols::new(&qkv, d), Cols::new(&qkv, 2 * d), causal)?;
        let x = (x + self.out.forward(&a)?)?;
        let h = self.fc1.forward_act(&self.ln2.forward(&x)?, Act::QuickGelu)?;
        x + self.fc2.forward(&h)?
    }
}

fn encoder(vb: &Weights, layers: usize, h: usize, inter: usize, heads: usize, eps: f64) -> Result<Vec<ClipLayer>> {
    (0..layers).map(|i| ClipLayer::new(&vb.pp(format!("encoder.layers.{i}")), h, inter, heads, eps)).collect()
}

/// The vision tower: `(B, 3, S, S)` pixel values to `last_hidden_state` `(B, N, Hv)`.
#[derive(Debug, Clone)]
pub struct ClipVision {
    class: Tensor, // (1, 1, Hv)
    patch: Linear, // (Hv, 3 P P), no bias
    pos: Tensor,   // (N, Hv)
    pre_ln: LayerNorm,
    layers: Vec<ClipLayer>,
    patch_size: usize,
    hidden: usize,
}

impl ClipVision {
    /// `vision_model.*`; `post_layernorm` is checked and dropped (docs/model.md takes the
    /// hidden state before it).
    pub fn new(vb: &Weights, c: &ClipVisionConfig) -> Result<Self> {
        let (h, p, ch) = (c.hidden_size, c.patch_size, c.num_channels);
        let e = vb.pp("embeddings");
        let class = e.get(&[h], "class_embedding", Role::Weight)?.reshape((1, 1, h)).ctx("class embedding")?;
        // The patch convolution (stride = kernel, no bias) as one product over unfolded patches.
        let patch = e.get(&[h, ch, p, p], "patch_embedding.weight", Role::Weight)?;
        let patch = Linear::from_tensors(patch.reshape((h, ch * p * p)).ctx("patch weight")?, None, vb.mode());
        let g = c.image_size / p;
        let pos = e.get(&[g * g + 1, h], "position_embedding.weight", Role::Weight)?;
        let pre_ln = LayerNorm::new(&vb.pp("pre_layrnorm"), h, c.layer_norm_eps)?;
        let layers = encoder(vb, c.num_hidden_layers, h, c.intermediate_size, c.num_attention_heads, c.layer_norm_eps)?;
        LayerNorm::new(&vb.pp("post_layernorm"), h, c.layer_norm_eps)?;
        Ok(Self { class, patch, pos, pre_ln, layers, patch_size: p, hidden: h })
    }

    /// Run the patch embedding and every block's linear layers at `p`.
    pub fn use_precision(&mut self, p: crate::Precision) -> Result<()> {
        self.patch.use_precision(p)?;
        self.layers.iter_mut().try_for_each(|l| l.use_precision(p))
    }

    pub fn forward(&self, pixel_values: &Tensor) -> candle_core::Result<Tensor> {
        self.encode(&self.embed(pixel_values)?)
    }

    /// The embeddings before the first block: patches, class token, positions and the
    /// pre-norm, `(B, 3, S, S)` -> `(B, N, Hv)`. Far smaller than the pixels (a 16-pixel
    /// patch of 768 values becomes `Hv`), so a batch joins its requests' embeddings, not
    /// their pixels.
    pub fn embed(&self, pixel_values: &Tensor) -> candle_core::Result<Tensor> {
        let (b, _, s, _) = pixel_values.dims4()?;
        let (p, g) = (self.patch_size, s / self.patch_size);
        let patches = crate::nn::patchify(pixel_values, p)?;
        let emb = self.patch.forward(&patches)?.reshape((b, g * g, self.hidden))?;
        let cls = self.class.broadcast_as((b, 1, self.hidden))?;
        let x = Tensor::cat(&[&cls, &emb], 1)?.broadcast_add(&self.pos)?;
        self.pre_ln.forward(&x)
    }

    /// The encoder blocks over [`embed`](Self::embed)'s output: `last_hidden_state`.
    pub fn encode(&self, embedded: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = embedded.clone();
        for l in &self.layers {
            x = l.forward(&x, false)?;
        }
        Ok(x)
    }
}

/// The text tower: token ids `(T)` to `last_hidden_state` `(T, Ht)` after the final norm.
#[derive(Debug, Clone)]
pub struct ClipText {
    tok: Tensor,
    pos: Tensor,
    layers: Vec<ClipLayer>,
    final_ln: LayerNorm,
    max_pos: usize,
}

impl ClipText {
    /// `text_model.*`.
    pub fn new(vb: &Weights, c: &ClipTextConfig) -> Result<Self> {
        let h = c.hidden_size;
        let e = vb.pp("embeddings");
        Ok(Self {
            tok: e.get(&[c.vocab_size, h], "token_embedding.weight", Role::Weight)?,
            pos: e.get(&[c.max_position_embeddings, h], "position_embedding.weight", Role::Weight)?,
            layers: encoder(vb, c.num_hidden_layers, h, c.intermediate_size, c.num_attention_heads, c.layer_norm_eps)?,
            final_ln: LayerNorm::new(&vb.pp("final_layer_norm"), h, c.layer_norm_eps)?,
            max_pos: c.max_position_embeddings,
        })
    }

    pub fn max_tokens(&self) -> usize {
        self.max_pos
    }

    /// Run every block's linear layers at `p`.
    pub fn use_precision(&mut self, p: crate::Precision) -> Result<()> {
        self.layers.iter_mut().try_for_each(|l| l.use_precision(p))
    }

    pub fn forward(&self, ids: &[u32]) -> candle_core::Result<Tensor> {
        let t = ids.len();
        let idx = Tensor::new(ids, self.tok.device())?;
        let mut x = (self.tok.index_select(&idx, 0)? + self.pos.narrow(0, 0, t)?)?.unsqueeze(0)?;
        for l in &self.layers {
            x = l.forward(&x, true)?;
        }
        self.final_ln.forward(&x)?.squeeze(0)
    }
}

/// A Hugging Face `CLIPModel` file: both towers; the projections and `logit_scale`, which
/// docs/model.md does not use, are checked and dropped.
#[derive(Debug, Clone)]
pub struct ClipModel {
    pub text: ClipText,
    pub vision: ClipVision,
}

impl ClipModel {
    pub fn new(vb: &Weights, c: &ClipConfig) -> Result<Self> {
        let text = ClipText::new(&vb.pp("text_model"), &c.text_config)?;
        let vision = ClipVision::new(&vb.pp("vision_model"), &c.vision_config)?;
        let p = c.projection_dim;
        vb.claim(&[p, c.vision_config.hidden_size], "visual_projection.weight", Role::Weight)?;
        vb.claim(&[p, c.text_config.hidden_size], "text_projection.weight", Role::Weight)?;
        vb.claim(&[], "logit_scale", Role::Constant(LOGIT_SCALE_INIT))?;
        Ok(Self { text, vision })
    }

    /// The tensors [`Self::new`] asks for, with their roles.
    pub fn spec(c: &ClipConfig) -> Result<Vec<(TensorSpec, Role)>> {
        let vb = Weights::recorder();
        Self::new(&vb, c)?;
        Ok(vb.finish(|_| false)?.spec)
    }
}

/// CLIP's initial `logit_scale`, ln(1 / 0.07).
pub const LOGIT_SCALE_INIT: f32 = 2.6592;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vit_b16_has_the_frozen_parameter_count_of_model_md() {
        let spec = ClipConfig::vit_b16().spec().unwrap();
        assert_eq!(crate::weights::count_params(&spec), 149_620_737);
        assert_eq!(spec.len(), 398, "400 tensors in the hub file, less the two position_ids");
    }

    #[test]
    fn hf_config_json_defaults_and_checks() {
        // An empty block takes Hugging Face's defaults: ViT-B/32's, 32-pixel patches.
        let c = ClipConfig::from_json_str(r#"{"text_config": {}, "vision_config": {}}"#).unwrap();
        let (t, v) = (&c.text_config, &c.vision_config);
        assert_eq!((t.vocab_size, t.hidden_size, t.intermediate_size, t.num_attention_heads), (49408, 512, 2048, 8));
        assert_eq!((t.num_hidden_layers, t.max_position_embeddings, t.layer_norm_eps), (12, 77, 1e-5));
        assert_eq!(
            (v.hidden_size, v.intermediate_size, v.num_attention_heads, v.num_hidden_layers),
            (768, 3072, 12, 12)
        );
        assert_eq!((v.image_size, v.patch_size, c.projection_dim, v.hidden_act.as_str()), (224, 32, 512, "quick_gelu"));
        assert_eq!(ClipConfig::vit_b16().vision_config.patch_size, 16);
        let e = ClipConfig::from_json_str(r#"{"text_config": {"hidden_act": "gelu"}, "vision_config": {}}"#);
        assert!(matches!(e, Err(ModelError::Config { field, .. }) if field == "backbone text_config.hidden_act"));
    }
}
