//! Multi-head softmax attention over projected rows, grouped-query and causal.

use candle_core::{CpuStorage, CustomOp3, DType, Device, Layout, Shape, Tensor, D};

use super::{on_cpu_f32, softmax_last_dim, with_cpu_f32, Mode};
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
    pub fn forward<'a>(&self, q: Cols<'a>, k: Cols<'a>, v: Cols<'a>, causal: bool) -> candle_core::Result<Tensor> {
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
            let contiguous = |c: Cols<'a>| c.t.contiguous();
            let op = AttentionOp {
                dims: kernels::attention::AttentionDims {
                    batch: b,
                    heads: h,
                    kv_heads: kvh,
                    sq,
                    sk,
                    hd,
                    scale: scale as f32,
                    causal,
                },
                starts: [q.start, k.start, v.start],
                widths: [wq, wk, wv],
            };
            let (qt, kt, vt) = (contiguous(q)?, contiguous(k)?, contiguous(v)?);
            return qt.apply_op3(&kt, &vt, op)?.reshape(out);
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

/// The differentiable mode's attention on CPU f32: q, k and v read in place from their
/// projections (column blocks of contiguous `(B, S, W)` tensors, as [`Cols`] names them)
/// through the serving kernel forward and one fused backward
/// ([`kernels::attention::attention_backward_into`], which recomputes the probabilities and
/// writes each projection's gradient whole, packed blocks together). candle's composition
/// would add score-sized intermediates (scores, scaled, masked, softmax, and a gradient and
/// a zero-filled accumulator of each), and slicing q, k and v out of a packed projection
/// would add a zero-padded gradient and an accumulator per slice.
struct AttentionOp {
    dims: kernels::attention::AttentionDims,
    /// First column of q, k and v in their tensors.
    starts: [usize; 3],
    /// Row widths of the tensors q, k and v are read from.
    widths: [usize; 3],
}

impl AttentionOp {
    fn layouts(&self) -> [HeadLayout; 3] {
        let d = &self.dims;
        let rows = [d.sq, d.sk, d.sk];
        std::array::from_fn(|i| HeadLayout {
            offset: self.starts[i],
            batch_stride: rows[i] * self.widths[i],
            head_stride: d.hd,
            row_stride: self.widths[i],
        })
    }

    fn check(&self, i: usize, l: &Layout) -> candle_core::Result<()> {
        let d = &self.dims;
        let (rows, heads) = if i == 0 { (d.sq, d.heads) } else { (d.sk, d.kv_heads) };
        let n = d.batch * rows * self.widths[i];
        if l.shape().elem_count() != n || self.starts[i] + heads * d.hd > self.widths[i] || !l.is_contiguous() {
            candle_core::bail!(
                "lmoe-attention: {} is {:?}, not contiguous rows {} wide holding {heads} heads from column {}",
                ["q", "k", "v"][i],
                l.dims(),
                self.widths[i],
                self.starts[i]
            );
        }
        Ok(())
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
        for (i, l) in [l1, l2, l3].into_iter().enumerate() {
            self.check(i, l)?;
        }
        let (q, _) = super::f32_rows(self.name(), s1, l1)?;
        let (k, _) = super::f32_rows(self.name(), s2, l2)?;
        let (v, _) = super::f32_rows(self.name(), s3, l3)?;
        let [ql, kl, vl] = self.layouts();
        let d = &self.dims;
        let y = kernels::attention(
            (q, ql),
            (k, kl),
            (v, vl),
            d.batch,
            d.heads,
            d.kv_heads,
            d.sq,
            d.sk,
            d.hd,
            d.scale,
            d.causal,
        );
        Ok((CpuStorage::F32(y), Shape::from((d.batch, d.sq, d.heads * d.hd))))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = grad_res.contiguous()?;
        // One gradient buffer per distinct input tensor: blocks of one packed projection
        // share it, and candle gets it once.
        let inputs = [q, k, v];
        let mut owner = [0usize; 3];
        let mut distinct: Vec<usize> = Vec::new();
        for i in 0..3 {
            owner[i] = match distinct.iter().position(|&j| inputs[j].id() == inputs[i].id()) {
                Some(p) => p,
                None => {
                    distinct.push(i);
                    distinct.len() - 1
                }
            };
        }
        let mut outs: Vec<Vec<f32>> = distinct.iter().map(|&i| vec![0f32; inputs[i].elem_count()]).collect();
        let layouts = self.layouts();
        let targets = std::array::from_fn(|i| kernels::attention::GradOut { buf: owner[i], layout: layouts[i] });
        on_cpu_f32(self.name(), &[q, k, v, &g], |s| {
            kernels::attention::attention_backward_into(
                (s[0], layouts[0]),
                (s[1], layouts[1]),
                (s[2], layouts[2]),
                s[3],
                &mut outs,
                targets,
                self.dims,
            )
        })?;
        let mut grads: [Option<Tensor>; 3] = [None, None, None];
        for (buf, (&i, data)) in distinct.iter().zip(outs).enumerate() {
            debug_assert_eq!(owner[i], buf);
            grads[i] = Some(Tensor::from_vec(data, inputs[i].shape(), inputs[i].device())?);
        }
        let [a, b, c] = grads;
        Ok((a, b, c))
    }
}
