//! Multi-head softmax attention over projected rows, grouped-query and causal.

use candle_core::{CpuStorage, CustomOp3, DType, Device, Layout, Shape, Tensor, D};

use super::{softmax_last_dim, with_cpu_f32, Mode};
use crate::kernels::{self, HeadLayout};

/// Columns `start .. start + heads * head_dim` of a contiguous `(S, W)` or `(B, S, W)`
/// tensor of projected rows: how q, k and v are read out of packed projections
/// (`[q | k | v]`, `[k | v]`) without a copy.
#[derive(Debug, Clone, Copy)]
pub struct Cols<'a> {
    pub t: &'a Tensor,
    pub start: usize,
}

impl<'a> Cols<'a> {
    pub fn new(t: &'a Tensor, start: usize) -> Self {
        Self { t, start }
    }

    /// `(batch, rows, width)` of the underlying tensor.
    fn dims(&self) -> candle_core::Result<(usize, usize, usize)> {
        match self.t.rank() {
            2 => self.t.dims2().map(|(s, w)| (1, s, w)),
            _ => self.t.dims3(),
        }
    }

    fn layout(&self, rows: usize, width: usize, head_dim: usize) -> HeadLayout {
        HeadLayout { offset: self.start, batch_stride: rows * width, head_stride: head_dim, row_stride: width }
    }

    /// `(B, heads, S, hd)`, contiguous.
    fn split(&self, heads: usize, head_dim: usize) -> candle_core::Result<Tensor> {
        let (b, s, _) = self.dims()?;
        self.t
            .narrow(D::Minus1, self.start, heads * head_dim)?
            .reshape((b, s, heads, head_dim))?
            .transpose(1, 2)?
            .contiguous()
    }
}

/// `softmax(q k^T / sqrt(head_dim) [+ causal mask]) v` per head; query head `h` reads kv
/// head `h / (heads / kv_heads)`.
#[derive(Debug, Clone)]
pub struct Attention {
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    mode: Mode,
}

impl Attention {
    pub fn new(heads: usize, kv_heads: usize, head_dim: usize, mode: Mode) -> Self {
        Self { heads, kv_heads, head_dim, mode }
    }

    /// q `(.., Sq, heads * hd)`, k and v `(.., Sk, kv_heads * hd)` to `(.., Sq, heads * hd)`
    /// (the batch dimension, if any, as q's).
    pub fn forward(&self, q: Cols, k: Cols, v: Cols, causal: bool) -> candle_core::Result<Tensor> {
        let (b, sq, wq) = q.dims()?;
        let (_, sk, wk) = k.dims()?;
        let (_, _, wv) = v.dims()?;
        let (h, kvh, hd) = (self.heads, self.kv_heads, self.head_dim);
        let scale = (hd as f64).powf(-0.5);
        let mut out = q.t.dims().to_vec();
        *out.last_mut().expect("rank >= 2") = h * hd;
        if self.mode == Mode::Kernel {
            let fast = with_cpu_f32(&[q.t, k.t, v.t], |s| {
                let (ql, kl, vl) = (q.layout(sq, wq, hd), k.layout(sk, wk, hd), v.layout(sk, wv, hd));
                kernels::attention((s[0], ql), (s[1], kl), (s[2], vl), b, h, kvh, sq, sk, hd, scale as f32, causal)
            });
            if let Some(y) = fast {
                return Tensor::from_vec(y, out, q.t.device());
            }
        }
        if self.mode == Mode::Differentiable && q.t.device().is_cpu() && q.t.dtype() == DType::F32 {
            let part = |c: Cols, heads: usize, rows: usize| {
                c.t.narrow(D::Minus1, c.start, heads * hd)?.contiguous()?.reshape((b, rows, heads * hd))
            };
            let op = AttentionOp { heads: h, kv_heads: kvh, head_dim: hd, scale: scale as f32, causal };
            return part(q, h, sq)?.apply_op3(&part(k, kvh, sk)?, &part(v, kvh, sk)?, op)?.reshape(out);
        }
        // The `rep` query heads of one group are adjacent: (B, heads, Sq, hd) is
        // (B * kv_heads, rep * Sq, hd) without a copy, against (B * kv_heads, Sk, hd).
        let rep = h / kvh;
        let qh = q.split(h, hd)?.reshape((b * kvh, rep * sq, hd))?;
        let kh = k.split(kvh, hd)?.reshape((b * kvh, sk, hd))?;
        let vh = v.split(kvh, hd)?.reshape((b * kvh, sk, hd))?;
        let w = (qh.matmul(&kh.t()?)? * scale)?;
        let w = if causal { w.broadcast_add(&causal_mask(sq, sk, rep, q.t.device())?)? } else { w };
        let y = softmax_last_dim(&w, self.mode)?.matmul(&vh)?;
        y.reshape((b, h, sq, hd))?.transpose(1, 2)?.reshape(out)
    }
}

/// Causal mask `(rep * sq, sk)`: row `r` is query `r % sq`, 0 where key `j <= r % sq`, -inf
/// above.
pub fn causal_mask(sq: usize, sk: usize, rep: usize, device: &Device) -> candle_core::Result<Tensor> {
    let m: Vec<f32> =
        (0..rep * sq * sk).map(|i| if i % sk > (i / sk) % sq { f32::NEG_INFINITY } else { 0.0 }).collect();
    Tensor::from_vec(m, (rep * sq, sk), device)
}

/// The differentiable mode's attention on CPU f32: contiguous `q (B, Sq, heads * hd)`,
/// `k`, `v (B, Sk, kv_heads * hd)` through the serving kernel forward and one fused
/// backward ([`kernels::attention::attention_backward`], which recomputes the
/// probabilities), instead of candle's composition, whose score-sized intermediates
/// (scores, scaled, masked, softmax, and a gradient and a zero-filled accumulator of each)
/// dominate a training step's memory traffic at the default size.
struct AttentionOp {
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    scale: f32,
    causal: bool,
}

impl AttentionOp {
    /// `(batch, rows)` of a contiguous `(B, S, heads * hd)` argument.
    fn dims(&self, l: &Layout, heads: usize, what: &str) -> candle_core::Result<(usize, usize)> {
        match l.dims() {
            [b, s, w] if *w == heads * self.head_dim && l.is_contiguous() => Ok((*b, *s)),
            d => {
                candle_core::bail!("lmoe-attention: {what} is {d:?}, not contiguous (B, S, {})", heads * self.head_dim)
            }
        }
    }
}

impl CustomOp3 for AttentionOp {
    fn name(&self) -> &'static str {
        "lmoe-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, sq) = self.dims(l1, self.heads, "q")?;
        let (bk, sk) = self.dims(l2, self.kv_heads, "k")?;
        let (bv, skv) = self.dims(l3, self.kv_heads, "v")?;
        if bk != b || bv != b || skv != sk {
            candle_core::bail!(
                "lmoe-attention: q {:?}, k {:?} and v {:?} do not match",
                l1.dims(),
                l2.dims(),
                l3.dims()
            );
        }
        let (q, _) = super::f32_rows(self.name(), s1, l1)?;
        let (k, _) = super::f32_rows(self.name(), s2, l2)?;
        let (v, _) = super::f32_rows(self.name(), s3, l3)?;
        let hd = self.head_dim;
        let lay = |heads: usize, rows: usize| HeadLayout {
            offset: 0,
            batch_stride: rows * heads * hd,
            head_stride: hd,
            row_stride: heads * hd,
        };
        let (kl, ql) = (lay(self.kv_heads, sk), lay(self.heads, sq));
        let y = kernels::attention(
            (q, ql),
            (k, kl),
            (v, kl),
            b,
            self.heads,
            self.kv_heads,
            sq,
            sk,
            hd,
            self.scale,
            self.causal,
        );
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, sq, _) = q.dims3()?;
        let (_, sk, _) = k.dims3()?;
        let g = grad_res.contiguous()?;
        let (dq, dk, dv) = with_cpu_f32(&[q, k, v, &g], |s| {
            kernels::attention::attention_backward(
                s[0],
                s[1],
                s[2],
                s[3],
                b,
                self.heads,
                self.kv_heads,
                sq,
                sk,
                self.head_dim,
                self.scale,
                self.causal,
            )
        })
        .ok_or_else(|| candle_core::Error::Msg("lmoe-attention: CPU f32 contiguous tensors only".into()))?;
        let dev = q.device();
        Ok((
            Some(Tensor::from_vec(dq, q.shape(), dev)?),
            Some(Tensor::from_vec(dk, k.shape(), dev)?),
            Some(Tensor::from_vec(dv, v.shape(), dev)?),
        ))
    }
}
