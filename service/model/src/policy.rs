//! The trainable policy heads: LCVR (docs/model.md section 4), the LMoE-DP denoiser (section
//! 5), the gate and MDN experts (section 6) and the normaliser (section 8).
//!
//! Each constructor asks [`Weights`] for its tensors by their checkpoint names, in the
//! reference model's `state_dict()` order; that is the only place the names are written.

use candle_core::{Tensor, D};

use crate::backbone::Precision;
use crate::config::{PolicyConfig, N_VIEWS};
use crate::error::{CandleContext, ModelError, Result};
use crate::nn::{softmax_last_dim, swiglu, Act, Attention, Cols, LayerNorm, Linear, Mode, RmsNorm, Rope};
use crate::rng::SeededRng;
use crate::weights::{to_vec_f32, Role, TensorSpec, Weights};

const LN_EPS: f64 = 1e-5;

/// Every tensor of a checkpoint of `c`, in the reference model's `state_dict()` order,
/// with its role ([`Role::Buffer`]: the normaliser, not trained).
pub fn policy_spec(c: &PolicyConfig) -> Result<Vec<(TensorSpec, Role)>> {
    let vb = Weights::recorder();
    PolicyHeads::new(&vb, c, 1)?;
    Ok(vb.finish(|_| false)?.spec)
}

/// Trainable parameters of a policy of `c` (the normaliser excluded).
pub fn trainable_params(c: &PolicyConfig) -> Result<usize> {
    Ok(trainable_in(&policy_spec(c)?))
}

/// Trainable parameters in a recorded spec: every tensor but the buffers.
pub fn trainable_in(spec: &[(TensorSpec, Role)]) -> usize {
    spec.iter().filter(|(_, r)| *r != Role::Buffer).map(|(s, _)| s.numel()).sum()
}

/// `torch.nn.MultiheadAttention` with packed `in_proj` (q, k, v blocks) and `out_proj`.
#[derive(Debug, Clone)]
struct PackedMha {
    q: Linear,
    kv: Linear,
    qkv: Linear,
    out: Linear,
    attn: Attention,
    d: usize,
}

impl PackedMha {
    fn new(vb: &Weights, d: usize, heads: usize) -> Result<Self> {
        let w = vb.get(&[3 * d, d], "in_proj_weight", Role::Weight)?;
        let b = vb.get(&[3 * d], "in_proj_bias", Role::Bias)?;
        let qkv = Linear::from_tensors(w, Some(b), vb.mode());
        Ok(Self {
            q: qkv.rows(0, d)?,
            kv: qkv.rows(d, 2 * d)?,
            qkv,
            out: Linear::new(&vb.pp("out_proj"), d, d, true)?,
            attn: Attention::new(heads, heads, d / heads, vb.mode()),
            d,
        })
    }

    /// Pack the projections the block's one use reads at `p`: `qkv` for self-attention, `q`
    /// and `kv` for cross-attention (views of the same rows, so packing both would hold
    /// the attention's weights twice), and `out`.
    fn use_precision(&mut self, p: Precision, cross: bool) -> Result<()> {
        match cross {
            true => [&mut self.q, &mut self.kv].into_iter().try_for_each(|l| l.use_precision(p))?,
            false => self.qkv.use_precision(p)?,
        }
        self.out.use_precision(p)
    }

    /// Self-attention: one matmul for q, k and v; `causal` masks future tokens.
    fn self_attn(&self, x: &Tensor, causal: bool) -> candle_core::Result<Tensor> {
        let qkv = self.qkv.forward(x)?;
        let d = self.d;
        self.out.forward(&self.attn.forward(Cols::new(&qkv, 0), Cols::new(&qkv, d), Cols::new(&qkv, 2 * d), causal)?)
    }

    /// Cross-attention: queries from `x_q`, keys and values from `x_kv`.
    fn cross_attn(&self, x_q: &Tensor, x_kv: &Tensor) -> candle_core::Result<Tensor> {
        let q = self.q.forward(x_q)?;
        let kv = self.kv.forward(x_kv)?;
        self.out.forward(&self.attn.forward(Cols::new(&q, 0), Cols::new(&kv, 0), Cols::new(&kv, self.d), false)?)
    }
}

/// One LCVR block: RMSNorm, grouped-query attention with RoPE, RMSNorm, SwiGLU.
#[derive(Debug, Clone)]
struct LcvrLayer {
    attn_norm: RmsNorm,
    q: Linear,
    kv: Linear,
    o: Linear,
    attn: Attention,
    ffn_norm: RmsNorm,
    gate_up: Linear,
    down: Linear,
    q_heads: usize,
    kv_heads: usize,
    hidden: usize,
    mode: Mode,
}

impl LcvrLayer {
    fn new(vb: &Weights, c: &PolicyConfig) -> Result<Self> {
        let lc = &c.lcvr;
        let (d, hd) = (lc.d_model, lc.d_model / lc.q_heads);
        let attn_norm = RmsNorm::new(&vb.pp("attn_norm"), d, lc.rms_eps)?;
        let a = vb.pp("attn");
        let q = Linear::new(&a.pp("q_proj"), lc.q_heads * hd, d, false)?;
        let k = Linear::new(&a.pp("k_proj"), lc.kv_heads * hd, d, false)?;
        let v = Linear::new(&a.pp("v_proj"), lc.kv_heads * hd, d, false)?;
        let o = Linear::new(&a.pp("o_proj"), d, lc.q_heads * hd, false)?;
        let ffn_norm = RmsNorm::new(&vb.pp("ffn_norm"), d, lc.rms_eps)?;
        let f = vb.pp("ffn");
        let gate = Linear::new(&f.pp("gate_proj"), lc.ffn_hidden, d, false)?;
        let up = Linear::new(&f.pp("up_proj"), lc.ffn_hidden, d, false)?;
        let down = Linear::new(&f.pp("down_proj"), d, lc.ffn_hidden, false)?;
        Ok(Self {
            attn_norm,
            q,
            kv: Linear::stack(&[k, v])?,
            o,
            attn: Attention::new(lc.q_heads, lc.kv_heads, hd, vb.mode()),
            ffn_norm,
            gate_up: Linear::stack(&[gate, up])?,
            down,
            q_heads: lc.q_heads,
            kv_heads: lc.kv_heads,
            hidden: lc.ffn_hidden,
            mode: vb.mode(),
        })
    }

    fn use_precision(&mut self, p: Precision) -> Result<()> {
        for l in [&mut self.q, &mut self.kv, &mut self.o, &mut self.gate_up, &mut self.down] {
            l.use_precision(p)?;
        }
        Ok(())
    }

    /// `x` (B, S, d) or (S, d).
    fn forward(&self, x: &Tensor, rope: &Rope) -> candle_core::Result<Tensor> {
        let d = x.dim(D::Minus1)?;
        let kvd = self.kv_heads * (d / self.q_heads);
        let h = self.attn_norm.forward(x)?;
        let q = rope.forward(&self.q.forward(&h)?, self.q_heads)?;
        let kv = self.kv.forward(&h)?;
        let k = rope.forward(&kv.narrow(D::Minus1, 0, kvd)?, self.kv_heads)?;
        let merged = self.attn.forward(Cols::new(&q, 0), Cols::new(&k, 0), Cols::new(&kv, kvd), false)?;
        let x = (x + self.o.forward(&merged)?)?;
        let gu = self.gate_up.forward(&self.ffn_norm.forward(&x)?)?;
        x + self.down.forward(&swiglu(&gu, self.hidden, self.mode)?)?
    }
}

/// LCVR: vision hidden states of 10 views and text hidden states to `z_LCVR`.
#[derive(Debug, Clone)]
pub struct Lcvr {
    view_embed: Tensor,
    type_embed: Tensor,
    summary: Tensor,
    vis_norm: LayerNorm,
    vis_proj: Linear,
    norm_q: LayerNorm,
    norm_kv: LayerNorm,
    fusion: PackedMha,
    norm_ff: LayerNorm,
    ff1: Linear,
    ff2: Linear,
    lang_proj: Linear,
    layers: Vec<LcvrLayer>,
    final_norm: RmsNorm,
    rope: Rope,
}

/// Intermediate LCVR outputs, for golden tests.
#[derive(Debug, Clone)]
pub struct LcvrTrace {
    pub f_vision: Tensor,
    pub tokens_out: Tensor,
}

impl Lcvr {
    /// `max_text_tokens` sizes the RoPE table.
    fn new(vb: &Weights, c: &PolicyConfig, max_text_tokens: usize) -> Result<Self> {
        let lc = &c.lcvr;
        let (d, vh) = (lc.d_model, c.backbone.vision_hidden);
        let n_pos = 1 + c.tokens_per_view() + max_text_tokens;
        let f = vb.pp("fusion");
        Ok(Self {
            view_embed: vb.get(&[N_VIEWS, d], "view_embed", Role::Weight)?,
            type_embed: vb.get(&[2, d], "type_embed", Role::Weight)?,
            summary: vb.get(&[d], "summary_token", Role::Weight)?.unsqueeze(0).ctx("summary token")?,
            vis_norm: LayerNorm::new(&vb.pp("vis_norm"), vh, LN_EPS)?,
            vis_proj: Linear::new(&vb.pp("vis_proj"), d, vh, true)?,
            norm_q: LayerNorm::new(&f.pp("norm_q"), d, LN_EPS)?,
            norm_kv: LayerNorm::new(&f.pp("norm_kv"), d, LN_EPS)?,
            fusion: PackedMha::new(&f.pp("attn"), d, lc.fusion_heads)?,
            norm_ff: LayerNorm::new(&f.pp("norm_ff"), d, LN_EPS)?,
            ff1: Linear::new(&f.pp("ff.fc1"), lc.fusion_ffn, d, true)?,
            ff2: Linear::new(&f.pp("ff.fc2"), d, lc.fusion_ffn, true)?,
            lang_proj: Linear::new(&vb.pp("lang_proj"), d, c.backbone.text_hidden, true)?,
            layers: (0..lc.layers).map(|i| LcvrLayer::new(&vb.pp(format!("layers.{i}")), c)).collect::<Result<_>>()?,
            final_norm: RmsNorm::new(&vb.pp("final_norm"), d, lc.rms_eps)?,
            rope: Rope::new(d / lc.q_heads, n_pos, lc.rope_theta, vb.target())?,
        })
    }

    fn use_precision(&mut self, p: Precision) -> Result<()> {
        for l in [&mut self.vis_proj, &mut self.ff1, &mut self.ff2, &mut self.lang_proj] {
            l.use_precision(p)?;
        }
        self.fusion.use_precision(p, true)?;
        self.layers.iter_mut().try_for_each(|l| l.use_precision(p))
    }

    /// `vision_hidden` (10, N, Hv), view 0 the whole frame; `text_hidden` (T, Ht) -> (D,).
    pub fn forward(&self, vision_hidden: &Tensor, text_hidden: &Tensor) -> candle_core::Result<(Tensor, LcvrTrace)> {
        let (z, t) = self.forward_batch(&vision_hidden.unsqueeze(0)?, &text_hidden.unsqueeze(0)?)?;
        Ok((z.squeeze(0)?, LcvrTrace { f_vision: t.f_vision.squeeze(0)?, tokens_out: t.tokens_out.squeeze(0)? }))
    }

    /// [`Self::forward`] of `B` samples at once (one product per layer for the whole batch,
    /// which is what makes a training step's products large): `vision_hidden` (B, 10, N,
    /// Hv), `text_hidden` (B, T, Ht), every sample with the same `T` -> (B, D); the trace
    /// keeps the batch dimension.
    pub fn forward_batch(
        &self,
        vision_hidden: &Tensor,
        text_hidden: &Tensor,
    ) -> candle_core::Result<(Tensor, LcvrTrace)> {
        let (b, nv, n, hv) = vision_hidden.dims4()?;
        // The global view and the locals are split while still frozen features (outside
        // the graph), and each view's embedding rides in the projection's bias: no slice,
        // reshape or broadcast of a trained activation, each of which would cost a
        // zero-padded gradient and an accumulator in the backward pass.
        let project = |x: Tensor, first: usize, views: usize| {
            self.vis_proj.forward_grouped_bias(
                &self.vis_norm.forward(&x)?,
                &self.view_embed.narrow(0, first, views)?,
                n,
            )
        };
        let g = project(vision_hidden.narrow(1, 0, 1)?.reshape((b, n, hv))?, 0, 1)?;
        let l = project(vision_hidden.narrow(1, 1, nv - 1)?.reshape((b, (nv - 1) * n, hv))?, 1, nv - 1)?;
        let d = g.dim(2)?;
        let f = (&g + self.fusion.cross_attn(&self.norm_q.forward(&g)?, &self.norm_kv.forward(&l)?)?)?;
        let f_vision = (&f + self.ff2.forward(&self.ff1.forward_act(&self.norm_ff.forward(&f)?, Act::GeluErf)?)?)?;
        let f_lang = self.lang_proj.forward(text_hidden)?;
        let mut x = Tensor::cat(
            &[
                self.summary.unsqueeze(0)?.broadcast_as((b, 1, d))?,
                f_vision.broadcast_add(&self.type_embed.get(0)?)?,
                f_lang.broadcast_add(&self.type_embed.get(1)?)?,
            ],
            1,
        )?;
        for layer in &self.layers {
            x = layer.forward(&x, &self.rope)?;
        }
        let tokens_out = self.final_norm.forward(&x)?;
        Ok((tokens_out.narrow(1, 0, 1)?.squeeze(1)?, LcvrTrace { f_vision, tokens_out }))
    }
}

#[derive(Debug, Clone)]
struct EncoderLayer {
    attn: PackedMha,
    l1: Linear,
    l2: Linear,
    n1: LayerNorm,
    n2: LayerNorm,
}

impl EncoderLayer {
    fn new(vb: &Weights, dd: usize, heads: usize) -> Result<Self> {
        Ok(Self {
            attn: PackedMha::new(&vb.pp("self_attn"), dd, heads)?,
            l1: Linear::new(&vb.pp("linear1"), 4 * dd, dd, true)?,
            l2: Linear::new(&vb.pp("linear2"), dd, 4 * dd, true)?,
            n1: LayerNorm::new(&vb.pp("norm1"), dd, LN_EPS)?,
            n2: LayerNorm::new(&vb.pp("norm2"), dd, LN_EPS)?,
        })
    }

    fn use_precision(&mut self, p: Precision) -> Result<()> {
        self.attn.use_precision(p, false)?;
        self.l1.use_precision(p)?;
        self.l2.use_precision(p)
    }

    fn forward(&self, m: &Tensor) -> candle_core::Result<Tensor> {
        let m = (m + self.attn.self_attn(&self.n1.forward(m)?, false)?)?;
        &m + self.l2.forward(&self.l1.forward_act(&self.n2.forward(&m)?, Act::GeluErf)?)?
    }
}

#[derive(Debug, Clone)]
struct DecoderLayer {
    sa: PackedMha,
    ca: PackedMha,
    l1: Linear,
    l2: Linear,
    n1: LayerNorm,
    n2: LayerNorm,
    n3: LayerNorm,
}

impl DecoderLayer {
    fn new(vb: &Weights, dd: usize, heads: usize) -> Result<Self> {
        Ok(Self {
            sa: PackedMha::new(&vb.pp("self_attn"), dd, heads)?,
            ca: PackedMha::new(&vb.pp("multihead_attn"), dd, heads)?,
            l1: Linear::new(&vb.pp("linear1"), 4 * dd, dd, true)?,
            l2: Linear::new(&vb.pp("linear2"), dd, 4 * dd, true)?,
            n1: LayerNorm::new(&vb.pp("norm1"), dd, LN_EPS)?,
            n2: LayerNorm::new(&vb.pp("norm2"), dd, LN_EPS)?,
            n3: LayerNorm::new(&vb.pp("norm3"), dd, LN_EPS)?,
        })
    }

    fn use_precision(&mut self, p: Precision) -> Result<()> {
        self.sa.use_precision(p, false)?;
        self.ca.use_precision(p, true)?;
        self.l1.use_precision(p)?;
        self.l2.use_precision(p)
    }

    /// Causal self-attention over the action tokens, cross-attention to `memory`, FFN.
    fn forward(&self, x: &Tensor, memory: &Tensor) -> candle_core::Result<Tensor> {
        let x = (x + self.sa.self_attn(&self.n1.forward(x)?, true)?)?;
        let x = (&x + self.ca.cross_attn(&self.n2.forward(&x)?, memory)?)?;
        &x + self.l2.forward(&self.l1.forward_act(&self.n3.forward(&x)?, Act::GeluErf)?)?
    }
}

/// The transformer denoiser: `(A^k, k, s)` to `X_feat` (L, D).
#[derive(Debug, Clone)]
pub struct Denoiser {
    pos_emb: Tensor,
    cond_pos_emb: Tensor,
    input_emb: Linear,
    cond_obs_emb: Linear,
    encoder: Vec<EncoderLayer>,
    decoder: Vec<DecoderLayer>,
    ln_f: LayerNorm,
    d_model: usize,
}

impl Denoiser {
    fn new(vb: &Weights, c: &PolicyConfig) -> Result<Self> {
        let (dn, dd) = (&c.denoiser, c.denoiser.d_model);
        let layers = |kind: &'static str, n: usize| (0..n).map(move |i| vb.pp(format!("{kind}.layers.{i}")));
        Ok(Self {
            pos_emb: vb.get(&[c.horizon, dd], "pos_emb", Role::Weight)?,
            cond_pos_emb: vb.get(&[1 + dn.obs_steps, dd], "cond_pos_emb", Role::Weight)?,
            input_emb: Linear::new(&vb.pp("input_emb"), dd, c.action_dim, true)?,
            cond_obs_emb: Linear::new(&vb.pp("cond_obs_emb"), dd, c.lcvr.d_model + c.proprio_dim, true)?,
            encoder: layers("encoder", dn.encoder_layers)
                .map(|l| EncoderLayer::new(&l, dd, dn.heads))
                .collect::<Result<_>>()?,
            decoder: layers("decoder", dn.decoder_layers)
                .map(|l| DecoderLayer::new(&l, dd, dn.heads))
                .collect::<Result<_>>()?,
            ln_f: LayerNorm::new(&vb.pp("ln_f"), dd, LN_EPS)?,
            d_model: dd,
        })
    }

    /// Every block's linear layers at `p`. The two embeddings stay f32: they read raw
    /// signals, not normalised hidden states (`input_emb` the noisy actions; `cond_obs_emb`
    /// `[z_LCVR, proprio]`, whose few proprio values a per-token int8 scale set by `z`'s
    /// largest would crush), and they are a negligible share of the work. Measured: int8
    /// embeddings took the sim policy's closed-loop success from 227 to 205 of 300.
    fn use_precision(&mut self, p: Precision) -> Result<()> {
        self.encoder.iter_mut().try_for_each(|l| l.use_precision(p))?;
        self.decoder.iter_mut().try_for_each(|l| l.use_precision(p))
    }

    /// Sinusoidal time embedding `[sin(k f), cos(k f)]`, computed in f64.
    pub fn time_embedding(&self, k: usize) -> Vec<f32> {
        let half = self.d_model / 2;
        let f = |j: usize| (-(j as f64) * 10000f64.ln() / (half - 1) as f64).exp();
        let mut v: Vec<f32> = (0..half).map(|j| (k as f64 * f(j)).sin() as f32).collect();
        v.extend((0..half).map(|j| (k as f64 * f(j)).cos() as f32));
        v
    }

    /// The observation half of the conditioning, `cond_obs_emb(s)` (1, D): constant over a
    /// request's DDIM steps, so computed once. `s` (B, S) gives (B, 1, D).
    pub fn cond_obs(&self, s: &Tensor) -> candle_core::Result<Tensor> {
        self.cond_obs_emb.forward(&s.unsqueeze(s.rank() - 1)?)
    }

    /// Returns `(memory, X_feat)`.
    pub fn forward(&self, sample: &Tensor, k: usize, cond_obs: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let (m, x) = self.forward_batch(&sample.unsqueeze(0)?, &[k], &cond_obs.unsqueeze(0)?)?;
        Ok((m.squeeze(0)?, x.squeeze(0)?))
    }

    /// [`Self::forward`] of `B` samples, each at its own timestep: `sample` (B, L, Da),
    /// `ks` (B), `cond_obs` (B, 1, D) -> `memory` (B, 2, D), `X_feat` (B, L, D).
    pub fn forward_batch(
        &self,
        sample: &Tensor,
        ks: &[usize],
        cond_obs: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let t: Vec<f32> = ks.iter().flat_map(|&k| self.time_embedding(k)).collect();
        let t = Tensor::from_vec(t, (ks.len(), 1, self.d_model), sample.device())?;
        let mut m = Tensor::cat(&[&t, cond_obs], 1)?.broadcast_add(&self.cond_pos_emb)?;
        for l in &self.encoder {
            m = l.forward(&m)?;
        }
        let mut x = self.input_emb.forward(sample)?.broadcast_add(&self.pos_emb)?;
        for l in &self.decoder {
            x = l.forward(&x, &m)?;
        }
        Ok((m, self.ln_f.forward(&x)?))
    }
}

/// One MDN expert: `fc2(mish(fc1(x)))`.
#[derive(Debug, Clone)]
struct Expert {
    fc1: Linear,
    fc2: Linear,
}

/// The sequence-level gate and the MDN experts.
#[derive(Debug, Clone)]
pub struct Moe {
    gate: Linear,
    experts: Vec<Expert>,
    mode: Mode,
}

impl Moe {
    fn new(vb: &Weights, c: &PolicyConfig) -> Result<Self> {
        let (dd, m) = (c.denoiser.d_model, &c.moe);
        let expert = |i: usize| -> Result<Expert> {
            let e = vb.pp(format!("experts.{i}"));
            Ok(Expert {
                fc1: Linear::new(&e.pp("fc1"), m.expert_hidden, dd, true)?,
                fc2: Linear::new(&e.pp("fc2"), c.expert_out(), m.expert_hidden, true)?,
            })
        };
        Ok(Self {
            gate: Linear::new(&vb.pp("gate"), m.experts, dd, false)?,
            experts: (0..m.experts).map(expert).collect::<Result<_>>()?,
            mode: vb.mode(),
        })
    }

    fn use_precision(&mut self, p: Precision) -> Result<()> {
        self.gate.use_precision(p)?;
        for e in &mut self.experts {
            e.fc1.use_precision(p)?;
            e.fc2.use_precision(p)?;
        }
        Ok(())
    }

    /// Gate probabilities `softmax(gate(mean_t X_feat))`: (Ne,) of `X_feat` (L, D), (B, Ne)
    /// of (B, L, D).
    pub fn gate_probs(&self, x_feat: &Tensor) -> candle_core::Result<Tensor> {
        let t = x_feat.rank() - 2;
        softmax_last_dim(&self.gate.forward(&x_feat.mean_keepdim(t)?)?, self.mode)?.squeeze(t)
    }

    /// Expert `i` only: `fc2(mish(fc1(x)))`, (L, M(1+2Da)).
    pub fn expert(&self, i: usize, x_feat: &Tensor) -> candle_core::Result<Tensor> {
        let e = &self.experts[i];
        let h = e.fc1.forward(x_feat)?;
        // mish(x) = x tanh(softplus(x)), softplus = max(x, 0) + ln(1 + exp(-|x|)).
        let sp = (h.relu()? + ((h.abs()?.neg()?.exp()? + 1.0)?.log()?))?;
        e.fc2.forward(&(&h * sp.tanh()?)?)
    }

    /// Inference routing of one DDIM step's `X_feat` (L, D): the gate, its top-1 expert
    /// (ties to the lowest index) and that expert's output (L, M(1+2Da)); no other expert runs.
    pub fn route(&self, x_feat: &Tensor) -> Result<Routed> {
        let gate = to_vec_f32(&self.gate_probs(x_feat).ctx("gate")?)?;
        if gate.iter().any(|v| !v.is_finite()) {
            return Err(ModelError::NonFinite("gate"));
        }
        let expert = argmax(&gate);
        let out = self.expert(expert, x_feat).ctx("expert")?;
        Ok(Routed { expert, gate, out })
    }

    /// [`route`](Self::route) of a batch, `X_feat` (B, L, D): each sample's gate and top-1
    /// expert, every expert run once on the samples routed to it (rows gathered, never
    /// computed for a sample that did not choose it); outputs (L, M(1+2Da)) on the host, in
    /// the batch's order. The linear kernels pick their path by a sample's rows, so each
    /// sample's routing and output equal its [`route`](Self::route) alone.
    pub fn route_batch(&self, x_feat: &Tensor) -> Result<Vec<RoutedRows>> {
        let b = x_feat.dim(0).ctx("routing batch")?;
        let ne = self.experts.len();
        let gates = to_vec_f32(&self.gate_probs(x_feat).ctx("gate")?)?;
        if gates.iter().any(|v| !v.is_finite()) {
            return Err(ModelError::NonFinite("gate"));
        }
        let mut rows: Vec<RoutedRows> = gates
            .chunks_exact(ne)
            .map(|g| RoutedRows { expert: argmax(g), gate: g.to_vec(), out: Vec::new() })
            .collect();
        for e in 0..ne {
            let picked: Vec<u32> = (0..b as u32).filter(|&i| rows[i as usize].expert == e).collect();
            if picked.is_empty() {
                continue;
            }
            let idx = Tensor::new(picked.as_slice(), x_feat.device()).ctx("routed rows")?;
            let out = to_vec_f32(&self.expert(e, &x_feat.index_select(&idx, 0).ctx("routed rows")?).ctx("expert")?)?;
            for (&i, o) in picked.iter().zip(out.chunks_exact(out.len() / picked.len())) {
                rows[i as usize].out = o.to_vec();
            }
        }
        Ok(rows)
    }
}

/// One sample's routing in a batch ([`Moe::route_batch`]): its gate, its expert and that
/// expert's output on the host.
pub struct RoutedRows {
    pub expert: usize,
    pub gate: Vec<f32>,
    pub out: Vec<f32>,
}

/// One DDIM step's routing: the gate's probabilities, the expert it chose, and (in
/// [`Routed`]) that expert's output.
pub struct Routed {
    pub expert: usize,
    pub gate: Vec<f32>,
    pub out: Tensor,
}

impl Routed {
    /// The step's routing decision at `timestep` (the gate moves into it).
    pub fn into_info(self, timestep: usize) -> StepInfo {
        StepInfo { timestep, expert: self.expert, gate: self.gate }
    }

    /// The noise estimate: each row's most likely component's mean, from `out` (this
    /// routing's expert output on the host), with those components; `m` components of
    /// `da` values each.
    pub fn most_likely_eps(out: &[f32], m: usize, da: usize) -> Result<(Vec<f32>, Vec<usize>)> {
        let width = m * (1 + 2 * da);
        let comps = most_likely_components(out, m, width);
        let mut eps = Vec::with_capacity(comps.len() * da);
        for (row, &comp) in out.chunks_exact(width).zip(&comps) {
            eps.extend_from_slice(&row[m + comp * da..m + (comp + 1) * da]);
        }
        if eps.iter().any(|v| !v.is_finite()) {
            return Err(ModelError::NonFinite("MDN expert"));
        }
        Ok((eps, comps))
    }
}

/// One DDIM step's routing decision.
#[derive(Debug, Clone, PartialEq)]
pub struct StepInfo {
    pub timestep: usize,
    pub expert: usize,
    pub gate: Vec<f32>,
}

/// Each row's most likely component of an expert output: `out` is (L, M(1+2Da)) row-major,
/// each row's first `m` values the mixture logits.
pub fn most_likely_components(out: &[f32], m: usize, width: usize) -> Vec<usize> {
    out.chunks_exact(width).map(|row| argmax(&row[..m])).collect()
}

/// Index of the largest value; ties go to the lowest index.
pub fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

/// Per-dimension min-max normaliser (docs/model.md section 8).
#[derive(Debug, Clone)]
pub struct Normalizer {
    pub proprio_min: Vec<f32>,
    pub proprio_max: Vec<f32>,
    pub action_min: Vec<f32>,
    pub action_max: Vec<f32>,
}

impl Normalizer {
    pub fn normalize_proprio(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(self.proprio_min.iter().zip(&self.proprio_max))
            .map(|(&v, (&lo, &hi))| 2.0 * (v - lo) / (hi - lo).max(1e-4) - 1.0)
            .collect()
    }

    /// Actions in robot units to [-1, 1], row-major rows of `action_dim` (the inverse of
    /// [`unnormalize_action`](Self::unnormalize_action)).
    pub fn normalize_action(&self, a: &[f32]) -> Vec<f32> {
        let da = self.action_min.len();
        a.iter()
            .enumerate()
            .map(|(i, &v)| {
                let (lo, hi) = (self.action_min[i % da], self.action_max[i % da]);
                2.0 * (v - lo) / (hi - lo).max(1e-4) - 1.0
            })
            .collect()
    }

    /// `n` is (L, Da) row-major.
    pub fn unnormalize_action(&self, n: &[f32]) -> Vec<f32> {
        let da = self.action_min.len();
        n.iter()
            .enumerate()
            .map(|(i, &v)| {
                let (lo, hi) = (self.action_min[i % da], self.action_max[i % da]);
                (v + 1.0) / 2.0 * (hi - lo).max(1e-4) + lo
            })
            .collect()
    }
}

/// The normaliser's buffers, in the order the checkpoint lists them.
const NORMALIZER: [&str; 4] = ["proprio_min", "proprio_max", "action_min", "action_max"];

impl Normalizer {
    fn new(vb: &Weights, c: &PolicyConfig) -> Result<Self> {
        let widths = [c.proprio_dim, c.proprio_dim, c.action_dim, c.action_dim];
        let mut v = Vec::with_capacity(4);
        for (name, w) in NORMALIZER.iter().zip(widths) {
            let t = vb.get(&[w], name, Role::Buffer)?;
            v.push(t.to_vec1::<f32>().ctx("normaliser values")?);
        }
        let [proprio_min, proprio_max, action_min, action_max]: [Vec<f32>; 4] =
            v.try_into().expect("four normaliser buffers");
        for (kind, lo, hi) in [("proprio", &proprio_min, &proprio_max), ("action", &action_min, &action_max)] {
            if let Some(i) = lo.iter().zip(hi.iter()).position(|(a, b)| a > b) {
                return Err(ModelError::tensor(
                    vb.name(&format!("{kind}_min")),
                    format!("min {} > max {} in dimension {i}", lo[i], hi[i]),
                ));
            }
        }
        Ok(Self { proprio_min, proprio_max, action_min, action_max })
    }

    /// The four buffers' values in the order [`Self::new`] asks for them (the checkpoint's
    /// `normalizer.*` tensors).
    pub fn buffers(&self) -> [Vec<f32>; 4] {
        [self.proprio_min.clone(), self.proprio_max.clone(), self.action_min.clone(), self.action_max.clone()]
    }

    /// Synthetic ranges (the reference's scheme), in the order [`Self::new`] asks for the
    /// buffers: `min = 0.5 n - 0.5`, `max = min + 0.25 + 1.5 u`, proprio then action.
    pub fn synthetic_buffers(c: &PolicyConfig, rng: &mut SeededRng) -> [Vec<f32>; 4] {
        let mut range = |n: usize| {
            let lo: Vec<f32> = (0..n).map(|_| 0.5 * rng.normal() - 0.5).collect();
            let hi: Vec<f32> = lo.iter().map(|&l| l + 0.25 + 1.5 * rng.uniform() as f32).collect();
            (lo, hi)
        };
        let (pl, ph) = range(c.proprio_dim);
        let (al, ah) = range(c.action_dim);
        [pl, ph, al, ah]
    }
}

/// All policy heads of one checkpoint.
#[derive(Debug, Clone)]
pub struct PolicyHeads {
    pub lcvr: Lcvr,
    pub denoiser: Denoiser,
    pub moe: Moe,
    pub normalizer: Normalizer,
}

impl PolicyHeads {
    /// Build from `vb`; `max_text_tokens` sizes the RoPE table.
    pub fn new(vb: &Weights, c: &PolicyConfig, max_text_tokens: usize) -> Result<Self> {
        Ok(Self {
            lcvr: Lcvr::new(&vb.pp("lcvr"), c, max_text_tokens)?,
            denoiser: Denoiser::new(&vb.pp("denoiser"), c)?,
            moe: Moe::new(&vb.pp("moe"), c)?,
            normalizer: Normalizer::new(&vb.pp("normalizer"), c)?,
        })
    }

    /// Run the heads' linear layers (LCVR, the denoiser's blocks, gate, experts) at `p` from
    /// now on; the denoiser's two embeddings, norms, attention, the time embedding and the
    /// MDN selection stay f32. The checks (CPU, serving mode) are
    /// [`Policy::set_heads_precision`]'s.
    pub(crate) fn use_precision(&mut self, p: Precision) -> Result<()> {
        self.lcvr.use_precision(p)?;
        self.denoiser.use_precision(p)?;
        self.moe.use_precision(p)
    }

    /// The mode the heads were built in.
    pub fn mode(&self) -> Mode {
        self.moe.mode
    }

    /// The device the heads' tensors are on.
    pub fn device(&self) -> candle_core::Device {
        self.lcvr.summary.device().clone()
    }

    /// The denoiser's conditioning input `s = [z_LCVR, normalised proprio]` and its
    /// observation embedding (constant over a request's DDIM steps): the prologue of every
    /// sampling loop.
    pub fn conditioning(&self, z: &[f32], proprio: &[f32], dev: &candle_core::Device) -> Result<(Vec<f32>, Tensor)> {
        let mut s = z.to_vec();
        s.extend(self.normalizer.normalize_proprio(proprio));
        let cond_obs =
            Tensor::from_slice(&s, s.len(), dev).and_then(|t| self.denoiser.cond_obs(&t)).ctx("conditioning")?;
        Ok((s, cond_obs))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_has_model_md_parameter_counts() {
        let trainable = trainable_params(&PolicyConfig::default_config()).unwrap();
        assert_eq!(trainable, 58_471_980);
        assert_eq!(trainable + 149_620_737, 208_092_717);
    }

    #[test]
    fn argmax_ties_go_to_the_lowest_index() {
        assert_eq!(argmax(&[0.2, 0.5, 0.5, 0.1]), 1);
        assert_eq!(argmax(&[1.0]), 0);
    }

    #[test]
    fn each_row_takes_its_largest_mixture_logit() {
        // Two rows of width 5, the m = 2 mixture logits first.
        let out = [0.1, 0.9, 7.0, 7.0, 7.0, 0.8, 0.2, -7.0, -7.0, -7.0];
        assert_eq!(most_likely_components(&out, 2, 5), vec![1, 0]);
    }
}
