//! The trainable policy heads: LCVR (MODEL.md section 4), the LMoE-DP denoiser (section
//! 5), the gate and MDN experts (section 6) and the normaliser (section 8), built from a
//! validated checkpoint through a `VarBuilder`.

use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::config::{PolicyConfig, N_VIEWS};
use crate::cpu::{self, with_cpu_f32, Act, HeadLayout};
use crate::error::{CandleContext, Result};
use crate::layers::{attend, causal_mask, LayerNorm, Linear};
use crate::weights::TensorSpec;

const LN_EPS: f64 = 1e-5;

/// Every tensor of a checkpoint, in the reference model's `state_dict()` order.
pub fn policy_spec(c: &PolicyConfig) -> Vec<TensorSpec> {
    let (lc, dn) = (&c.lcvr, &c.denoiser);
    let d = lc.d_model;
    let mut s = Vec::new();
    let mut push = |n: String, shape: &[usize]| s.push(TensorSpec::new(n, shape));
    let ln = |push: &mut dyn FnMut(String, &[usize]), n: &str, w: usize| {
        push(format!("{n}.weight"), &[w]);
        push(format!("{n}.bias"), &[w]);
    };
    let lin = |push: &mut dyn FnMut(String, &[usize]), n: &str, o: usize, i: usize, bias: bool| {
        push(format!("{n}.weight"), &[o, i]);
        if bias {
            push(format!("{n}.bias"), &[o]);
        }
    };
    let mha = |push: &mut dyn FnMut(String, &[usize]), n: &str, w: usize| {
        push(format!("{n}.in_proj_weight"), &[3 * w, w]);
        push(format!("{n}.in_proj_bias"), &[3 * w]);
        push(format!("{n}.out_proj.weight"), &[w, w]);
        push(format!("{n}.out_proj.bias"), &[w]);
    };
    // LCVR: own parameters first, then children in registration order.
    push("lcvr.view_embed".into(), &[N_VIEWS, d]);
    push("lcvr.type_embed".into(), &[2, d]);
    push("lcvr.summary_token".into(), &[d]);
    ln(&mut push, "lcvr.vis_norm", c.backbone.vision_hidden);
    lin(&mut push, "lcvr.vis_proj", d, c.backbone.vision_hidden, true);
    ln(&mut push, "lcvr.fusion.norm_q", d);
    ln(&mut push, "lcvr.fusion.norm_kv", d);
    mha(&mut push, "lcvr.fusion.attn", d);
    ln(&mut push, "lcvr.fusion.norm_ff", d);
    lin(&mut push, "lcvr.fusion.ff.fc1", lc.fusion_ffn, d, true);
    lin(&mut push, "lcvr.fusion.ff.fc2", d, lc.fusion_ffn, true);
    lin(&mut push, "lcvr.lang_proj", d, c.backbone.text_hidden, true);
    let hd = d / lc.q_heads;
    for i in 0..lc.layers {
        let p = format!("lcvr.layers.{i}");
        push(format!("{p}.attn_norm.weight"), &[d]);
        lin(&mut push, &format!("{p}.attn.q_proj"), lc.q_heads * hd, d, false);
        lin(&mut push, &format!("{p}.attn.k_proj"), lc.kv_heads * hd, d, false);
        lin(&mut push, &format!("{p}.attn.v_proj"), lc.kv_heads * hd, d, false);
        lin(&mut push, &format!("{p}.attn.o_proj"), d, lc.q_heads * hd, false);
        push(format!("{p}.ffn_norm.weight"), &[d]);
        lin(&mut push, &format!("{p}.ffn.gate_proj"), lc.ffn_hidden, d, false);
        lin(&mut push, &format!("{p}.ffn.up_proj"), lc.ffn_hidden, d, false);
        lin(&mut push, &format!("{p}.ffn.down_proj"), d, lc.ffn_hidden, false);
    }
    push("lcvr.final_norm.weight".into(), &[d]);
    // Denoiser.
    let dd = dn.d_model;
    push("denoiser.pos_emb".into(), &[c.horizon, dd]);
    push("denoiser.cond_pos_emb".into(), &[1 + dn.obs_steps, dd]);
    lin(&mut push, "denoiser.input_emb", dd, c.action_dim, true);
    lin(&mut push, "denoiser.cond_obs_emb", dd, d + c.proprio_dim, true);
    for i in 0..dn.encoder_layers {
        let p = format!("denoiser.encoder.layers.{i}");
        mha(&mut push, &format!("{p}.self_attn"), dd);
        lin(&mut push, &format!("{p}.linear1"), 4 * dd, dd, true);
        lin(&mut push, &format!("{p}.linear2"), dd, 4 * dd, true);
        ln(&mut push, &format!("{p}.norm1"), dd);
        ln(&mut push, &format!("{p}.norm2"), dd);
    }
    for i in 0..dn.decoder_layers {
        let p = format!("denoiser.decoder.layers.{i}");
        mha(&mut push, &format!("{p}.self_attn"), dd);
        mha(&mut push, &format!("{p}.multihead_attn"), dd);
        lin(&mut push, &format!("{p}.linear1"), 4 * dd, dd, true);
        lin(&mut push, &format!("{p}.linear2"), dd, 4 * dd, true);
        ln(&mut push, &format!("{p}.norm1"), dd);
        ln(&mut push, &format!("{p}.norm2"), dd);
        ln(&mut push, &format!("{p}.norm3"), dd);
    }
    ln(&mut push, "denoiser.ln_f", dd);
    // Mixture of experts.
    lin(&mut push, "moe.gate", c.moe.experts, dd, false);
    for i in 0..c.moe.experts {
        lin(&mut push, &format!("moe.experts.{i}.fc1"), c.moe.expert_hidden, dd, true);
        lin(&mut push, &format!("moe.experts.{i}.fc2"), c.expert_out(), c.moe.expert_hidden, true);
    }
    for (n, w) in [
        ("proprio_min", c.proprio_dim),
        ("proprio_max", c.proprio_dim),
        ("action_min", c.action_dim),
        ("action_max", c.action_dim),
    ] {
        push(format!("normalizer.{n}"), &[w]);
    }
    s
}

/// Names of the four normaliser vectors (buffers, not trainable parameters).
pub fn is_normalizer(name: &str) -> bool {
    name.starts_with("normalizer.")
}

fn get(vb: &VarBuilder, n: &str) -> Result<Tensor> {
    vb.get_unchecked(n).ctx("loading policy weights")
}

/// `torch.nn.MultiheadAttention` with packed `in_proj` (q, k, v blocks) and `out_proj`.
#[derive(Debug, Clone)]
struct PackedMha {
    q: Linear,
    kv: Linear,
    qkv: Linear,
    out: Linear,
    heads: usize,
}

impl PackedMha {
    fn load(vb: &VarBuilder, p: &str, heads: usize) -> Result<Self> {
        let w = get(vb, &format!("{p}.in_proj_weight"))?;
        let b = get(vb, &format!("{p}.in_proj_bias"))?;
        let d = w.dim(1).ctx("in_proj shape")?;
        let q = Linear::new(w.narrow(0, 0, d).ctx("in_proj q")?, Some(b.narrow(0, 0, d).ctx("in_proj q")?));
        let kv = Linear::new(w.narrow(0, d, 2 * d).ctx("in_proj kv")?, Some(b.narrow(0, d, 2 * d).ctx("in_proj kv")?));
        Ok(Self { q, kv, qkv: Linear::new(w, Some(b)), out: Linear::load(vb, &format!("{p}.out_proj"), true)?, heads })
    }

    fn heads(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (s, d) = x.dims2()?;
        x.reshape((s, self.heads, d / self.heads))?.transpose(0, 1)?.contiguous()
    }

    fn attend(&self, q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> candle_core::Result<Tensor> {
        let (s, d) = q.dims2()?;
        let scale = ((d / self.heads) as f64).powf(-0.5);
        let y = attend(&self.heads(q)?, &self.heads(k)?, &self.heads(v)?, scale, mask)?;
        self.out.forward(&y.transpose(0, 1)?.reshape((s, d))?)
    }

    /// Self-attention: one matmul for q, k and v; `causal` masks future tokens.
    fn self_attn(&self, x: &Tensor, causal: Option<&Tensor>) -> candle_core::Result<Tensor> {
        let (s, d) = x.dims2()?;
        let qkv = self.qkv.forward(x)?;
        let fused = with_cpu_f32(&qkv, |b| cpu::packed_self_attention(b, 1, s, d, self.heads, causal.is_some()));
        match fused {
            Some(y) => self.out.forward(&Tensor::from_vec(y, (s, d), x.device())?),
            None => self.attend(&qkv.narrow(1, 0, d)?, &qkv.narrow(1, d, d)?, &qkv.narrow(1, 2 * d, d)?, causal),
        }
    }

    /// Cross-attention: queries from `x_q`, keys and values from `x_kv`.
    fn cross_attn(&self, x_q: &Tensor, x_kv: &Tensor) -> candle_core::Result<Tensor> {
        let (sq, d) = x_q.dims2()?;
        let sk = x_kv.dim(0)?;
        let q = self.q.forward(x_q)?;
        let kv = self.kv.forward(x_kv)?;
        let hd = d / self.heads;
        let fused = with_cpu_f32(&q, |qb| {
            with_cpu_f32(&kv, |kb| {
                let ql = HeadLayout { offset: 0, batch_stride: 0, head_stride: hd, row_stride: d };
                let kl = |off| HeadLayout { offset: off, batch_stride: 0, head_stride: hd, row_stride: 2 * d };
                let scale = (hd as f32).powf(-0.5);
                cpu::attention((qb, ql), (kb, kl(0)), (kb, kl(d)), 1, self.heads, self.heads, sq, sk, hd, scale, false)
            })
        });
        match fused {
            Some(Some(y)) => self.out.forward(&Tensor::from_vec(y, (sq, d), x_q.device())?),
            _ => self.attend(&q, &kv.narrow(1, 0, d)?, &kv.narrow(1, d, d)?, None),
        }
    }
}

#[derive(Debug, Clone)]
struct RmsNorm {
    w: Tensor,
    eps: f32,
}

impl RmsNorm {
    fn load(vb: &VarBuilder, n: &str, eps: f64) -> Result<Self> {
        Ok(Self { w: get(vb, &format!("{n}.weight"))?, eps: eps as f32 })
    }
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = x.contiguous()?;
        let d = self.w.elem_count();
        if x.dim(candle_core::D::Minus1)? == d {
            if let Some(Some(y)) = with_cpu_f32(&x, |xs| with_cpu_f32(&self.w, |w| cpu::rms_norm(xs, d, w, self.eps))) {
                return Tensor::from_vec(y, x.shape(), x.device());
            }
        }
        candle_nn::ops::rms_norm(&x, &self.w, self.eps)
    }
}

#[derive(Debug, Clone)]
struct LcvrLayer {
    attn_norm: RmsNorm,
    q: Linear,
    kv: Linear,
    o: Linear,
    ffn_norm: RmsNorm,
    gate_up: Linear,
    down: Linear,
    q_heads: usize,
    kv_heads: usize,
    hidden: usize,
}

impl LcvrLayer {
    fn load(vb: &VarBuilder, p: &str, c: &PolicyConfig) -> Result<Self> {
        let lc = &c.lcvr;
        let cat = |a: &str, b: &str| -> Result<Tensor> {
            Tensor::cat(&[get(vb, &format!("{p}.{a}.weight"))?, get(vb, &format!("{p}.{b}.weight"))?], 0)
                .ctx("fusing projections")
        };
        Ok(Self {
            attn_norm: RmsNorm::load(vb, &format!("{p}.attn_norm"), lc.rms_eps)?,
            q: Linear::load(vb, &format!("{p}.attn.q_proj"), false)?,
            kv: Linear::new(cat("attn.k_proj", "attn.v_proj")?, None),
            o: Linear::load(vb, &format!("{p}.attn.o_proj"), false)?,
            ffn_norm: RmsNorm::load(vb, &format!("{p}.ffn_norm"), lc.rms_eps)?,
            gate_up: Linear::new(cat("ffn.gate_proj", "ffn.up_proj")?, None),
            down: Linear::load(vb, &format!("{p}.ffn.down_proj"), false)?,
            q_heads: lc.q_heads,
            kv_heads: lc.kv_heads,
            hidden: lc.ffn_hidden,
        })
    }

    fn forward(&self, x: &Tensor, cos: &Tensor, sin: &Tensor) -> candle_core::Result<Tensor> {
        let (s, d) = x.dims2()?;
        let hd = d / self.q_heads;
        let h = self.attn_norm.forward(x)?;
        let split = |t: Tensor, n: usize| -> candle_core::Result<Tensor> {
            t.reshape((s, n, hd))?.transpose(0, 1)?.contiguous()?.unsqueeze(0)
        };
        let q = split(self.q.forward(&h)?, self.q_heads)?;
        let kv = self.kv.forward(&h)?;
        let kvd = self.kv_heads * hd;
        let k = split(kv.narrow(1, 0, kvd)?, self.kv_heads)?;
        let v = split(kv.narrow(1, kvd, kvd)?, self.kv_heads)?.squeeze(0)?;
        let q = candle_nn::rotary_emb::rope(&q, cos, sin)?.squeeze(0)?;
        let k = candle_nn::rotary_emb::rope(&k, cos, sin)?.squeeze(0)?;
        // Query head h uses kv head h / rep: the rep query heads of one group are adjacent,
        // so (q_heads, S, hd) is (kv_heads, rep * S, hd) without a copy.
        let fused = with_cpu_f32(&q, |qb| {
            with_cpu_f32(&k, |kb| {
                with_cpu_f32(&v, |vb| {
                    let lay = HeadLayout { offset: 0, batch_stride: 0, head_stride: s * hd, row_stride: hd };
                    let scale = (hd as f32).powf(-0.5);
                    let (qh, kvh) = (self.q_heads, self.kv_heads);
                    cpu::attention((qb, lay), (kb, lay), (vb, lay), 1, qh, kvh, s, s, hd, scale, false)
                })
            })
        });
        let merged = match fused {
            Some(Some(Some(y))) => Tensor::from_vec(y, (s, d), x.device())?,
            _ => {
                let rep = self.q_heads / self.kv_heads;
                let q = q.reshape((self.kv_heads, rep * s, hd))?;
                let y = attend(&q, &k, &v, (hd as f64).powf(-0.5), None)?.reshape((self.q_heads, s, hd))?;
                y.transpose(0, 1)?.reshape((s, d))?
            }
        };
        let x = (x + self.o.forward(&merged)?)?;
        let gu = self.gate_up.forward(&self.ffn_norm.forward(&x)?)?;
        let g = gu.narrow(1, 0, self.hidden)?.silu()?;
        let u = gu.narrow(1, self.hidden, self.hidden)?;
        x + self.down.forward(&(g * u)?)?
    }
}

/// LCVR: vision hidden states of 10 views and text hidden states to `z_LCVR`.
#[derive(Debug, Clone)]
pub struct Lcvr {
    vis_norm: LayerNorm,
    vis_proj: Linear,
    view_embed: Tensor,
    norm_q: LayerNorm,
    norm_kv: LayerNorm,
    fusion: PackedMha,
    norm_ff: LayerNorm,
    ff1: Linear,
    ff2: Linear,
    lang_proj: Linear,
    type_embed: Tensor,
    summary: Tensor,
    layers: Vec<LcvrLayer>,
    final_norm: RmsNorm,
    rope_cos: Tensor,
    rope_sin: Tensor,
}

/// Intermediate LCVR outputs, for golden tests.
#[derive(Debug, Clone)]
pub struct LcvrTrace {
    pub f_vision: Tensor,
    pub tokens_out: Tensor,
}

impl Lcvr {
    fn load(vb: &VarBuilder, c: &PolicyConfig, max_text_tokens: usize) -> Result<Self> {
        let lc = &c.lcvr;
        let hd = lc.d_model / lc.q_heads;
        let n_pos = 1 + c.tokens_per_view() + max_text_tokens;
        // RoPE tables in f64, rounded to f32 once (the reference's choice).
        let half = hd / 2;
        let mut cos = Vec::with_capacity(n_pos * half);
        let mut sin = Vec::with_capacity(n_pos * half);
        for p in 0..n_pos {
            for i in 0..half {
                let a = p as f64 * lc.rope_theta.powf(-((2 * i) as f64) / hd as f64);
                cos.push(a.cos() as f32);
                sin.push(a.sin() as f32);
            }
        }
        let dev = vb.device();
        Ok(Self {
            vis_norm: LayerNorm::load(vb, "lcvr.vis_norm", LN_EPS)?,
            vis_proj: Linear::load(vb, "lcvr.vis_proj", true)?,
            view_embed: get(vb, "lcvr.view_embed")?,
            norm_q: LayerNorm::load(vb, "lcvr.fusion.norm_q", LN_EPS)?,
            norm_kv: LayerNorm::load(vb, "lcvr.fusion.norm_kv", LN_EPS)?,
            fusion: PackedMha::load(vb, "lcvr.fusion.attn", lc.fusion_heads)?,
            norm_ff: LayerNorm::load(vb, "lcvr.fusion.norm_ff", LN_EPS)?,
            ff1: Linear::load(vb, "lcvr.fusion.ff.fc1", true)?,
            ff2: Linear::load(vb, "lcvr.fusion.ff.fc2", true)?,
            lang_proj: Linear::load(vb, "lcvr.lang_proj", true)?,
            type_embed: get(vb, "lcvr.type_embed")?,
            summary: get(vb, "lcvr.summary_token")?.unsqueeze(0).ctx("summary token")?,
            layers: (0..lc.layers)
                .map(|i| LcvrLayer::load(vb, &format!("lcvr.layers.{i}"), c))
                .collect::<Result<_>>()?,
            final_norm: RmsNorm::load(vb, "lcvr.final_norm", lc.rms_eps)?,
            rope_cos: Tensor::from_vec(cos, (n_pos, half), dev).ctx("rope table")?,
            rope_sin: Tensor::from_vec(sin, (n_pos, half), dev).ctx("rope table")?,
        })
    }

    /// `vision_hidden` (10, N, Hv), view 0 the whole frame; `text_hidden` (T, Ht) -> (D,).
    pub fn forward(&self, vision_hidden: &Tensor, text_hidden: &Tensor) -> candle_core::Result<(Tensor, LcvrTrace)> {
        let (nv, n, _) = vision_hidden.dims3()?;
        let v = self
            .vis_proj
            .forward(&self.vis_norm.forward(vision_hidden)?)?
            .broadcast_add(&self.view_embed.unsqueeze(1)?)?;
        let d = v.dim(2)?;
        let g = v.get(0)?;
        let l = v.narrow(0, 1, nv - 1)?.reshape(((nv - 1) * n, d))?;
        let f = (&g + self.fusion.cross_attn(&self.norm_q.forward(&g)?, &self.norm_kv.forward(&l)?)?)?;
        let f_vision = (&f + self.ff2.forward(&self.ff1.forward_act(&self.norm_ff.forward(&f)?, Act::GeluErf)?)?)?;
        let f_lang = self.lang_proj.forward(text_hidden)?;
        let x = Tensor::cat(
            &[
                self.summary.clone(),
                f_vision.broadcast_add(&self.type_embed.get(0)?)?,
                f_lang.broadcast_add(&self.type_embed.get(1)?)?,
            ],
            0,
        )?;
        let s = x.dim(0)?;
        let (cos, sin) = (self.rope_cos.narrow(0, 0, s)?, self.rope_sin.narrow(0, 0, s)?);
        let mut x = x;
        for layer in &self.layers {
            x = layer.forward(&x, &cos, &sin)?;
        }
        let tokens_out = self.final_norm.forward(&x)?;
        Ok((tokens_out.get(0)?, LcvrTrace { f_vision, tokens_out }))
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

/// The transformer denoiser: `(A^k, k, s)` to `X_feat` (L, D).
#[derive(Debug, Clone)]
pub struct Denoiser {
    input_emb: Linear,
    pos_emb: Tensor,
    cond_obs_emb: Linear,
    cond_pos_emb: Tensor,
    encoder: Vec<EncoderLayer>,
    decoder: Vec<DecoderLayer>,
    ln_f: LayerNorm,
    causal: Tensor,
    d_model: usize,
}

impl Denoiser {
    fn load(vb: &VarBuilder, c: &PolicyConfig) -> Result<Self> {
        let h = c.denoiser.heads;
        let ln = |n: String| LayerNorm::load(vb, &n, LN_EPS);
        let encoder = (0..c.denoiser.encoder_layers)
            .map(|i| {
                let p = format!("denoiser.encoder.layers.{i}");
                Ok(EncoderLayer {
                    attn: PackedMha::load(vb, &format!("{p}.self_attn"), h)?,
                    l1: Linear::load(vb, &format!("{p}.linear1"), true)?,
                    l2: Linear::load(vb, &format!("{p}.linear2"), true)?,
                    n1: ln(format!("{p}.norm1"))?,
                    n2: ln(format!("{p}.norm2"))?,
                })
            })
            .collect::<Result<_>>()?;
        let decoder = (0..c.denoiser.decoder_layers)
            .map(|i| {
                let p = format!("denoiser.decoder.layers.{i}");
                Ok(DecoderLayer {
                    sa: PackedMha::load(vb, &format!("{p}.self_attn"), h)?,
                    ca: PackedMha::load(vb, &format!("{p}.multihead_attn"), h)?,
                    l1: Linear::load(vb, &format!("{p}.linear1"), true)?,
                    l2: Linear::load(vb, &format!("{p}.linear2"), true)?,
                    n1: ln(format!("{p}.norm1"))?,
                    n2: ln(format!("{p}.norm2"))?,
                    n3: ln(format!("{p}.norm3"))?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            input_emb: Linear::load(vb, "denoiser.input_emb", true)?,
            pos_emb: get(vb, "denoiser.pos_emb")?,
            cond_obs_emb: Linear::load(vb, "denoiser.cond_obs_emb", true)?,
            cond_pos_emb: get(vb, "denoiser.cond_pos_emb")?,
            encoder,
            decoder,
            ln_f: ln("denoiser.ln_f".into())?,
            causal: causal_mask(c.horizon, vb.device()).ctx("causal mask")?,
            d_model: c.denoiser.d_model,
        })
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
    /// request's DDIM steps, so computed once.
    pub fn cond_obs(&self, s: &Tensor) -> candle_core::Result<Tensor> {
        self.cond_obs_emb.forward(&s.unsqueeze(0)?)
    }

    /// Returns `(memory, X_feat)`.
    pub fn forward(&self, sample: &Tensor, k: usize, cond_obs: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let dev = sample.device();
        let t = Tensor::from_vec(self.time_embedding(k), (1, self.d_model), dev)?;
        let mut m = (Tensor::cat(&[&t, cond_obs], 0)? + &self.cond_pos_emb)?;
        for l in &self.encoder {
            let h = l.n1.forward(&m)?;
            m = (&m + l.attn.self_attn(&h, None)?)?;
            m = (&m + l.l2.forward(&l.l1.forward_act(&l.n2.forward(&m)?, Act::GeluErf)?)?)?;
        }
        let mut x = self.input_emb.forward(sample)?.add(&self.pos_emb)?;
        for l in &self.decoder {
            x = (&x + l.sa.self_attn(&l.n1.forward(&x)?, Some(&self.causal))?)?;
            x = (&x + l.ca.cross_attn(&l.n2.forward(&x)?, &m)?)?;
            x = (&x + l.l2.forward(&l.l1.forward_act(&l.n3.forward(&x)?, Act::GeluErf)?)?)?;
        }
        Ok((m, self.ln_f.forward(&x)?))
    }
}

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
}

impl Moe {
    fn load(vb: &VarBuilder, c: &PolicyConfig) -> Result<Self> {
        Ok(Self {
            gate: Linear::load(vb, "moe.gate", false)?,
            experts: (0..c.moe.experts)
                .map(|i| {
                    Ok(Expert {
                        fc1: Linear::load(vb, &format!("moe.experts.{i}.fc1"), true)?,
                        fc2: Linear::load(vb, &format!("moe.experts.{i}.fc2"), true)?,
                    })
                })
                .collect::<Result<_>>()?,
        })
    }

    /// Gate probabilities `softmax(gate(mean_t X_feat))` (Ne,).
    pub fn gate_probs(&self, x_feat: &Tensor) -> candle_core::Result<Tensor> {
        candle_nn::ops::softmax_last_dim(&self.gate.forward(&x_feat.mean_keepdim(0)?)?)?.squeeze(0)
    }

    /// Expert `i` only: `fc2(mish(fc1(x)))`, (L, M(1+2Da)).
    pub fn expert(&self, i: usize, x_feat: &Tensor) -> candle_core::Result<Tensor> {
        let e = &self.experts[i];
        let h = e.fc1.forward(x_feat)?;
        // mish(x) = x tanh(softplus(x)), softplus = max(x, 0) + ln(1 + exp(-|x|)).
        let sp = (h.relu()? + ((h.abs()?.neg()?.exp()? + 1.0)?.log()?))?;
        e.fc2.forward(&(&h * sp.tanh()?)?)
    }
}

/// Per-dimension min-max normaliser (MODEL.md section 8).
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

/// All policy heads of one checkpoint.
#[derive(Debug, Clone)]
pub struct PolicyHeads {
    pub lcvr: Lcvr,
    pub denoiser: Denoiser,
    pub moe: Moe,
    pub normalizer: Normalizer,
}

impl PolicyHeads {
    /// Build from validated tensors; `max_text_tokens` sizes the RoPE table.
    pub fn load(vb: &VarBuilder, c: &PolicyConfig, max_text_tokens: usize, normalizer: Normalizer) -> Result<Self> {
        Ok(Self {
            lcvr: Lcvr::load(vb, c, max_text_tokens)?,
            denoiser: Denoiser::load(vb, c)?,
            moe: Moe::load(vb, c)?,
            normalizer,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_has_model_md_parameter_counts() {
        let spec = policy_spec(&PolicyConfig::default_config());
        let trainable: usize = spec.iter().filter(|s| !is_normalizer(&s.name)).map(TensorSpec::numel).sum();
        assert_eq!(trainable, 58_471_980);
        assert_eq!(trainable + 149_620_737, 208_092_717);
    }
}
