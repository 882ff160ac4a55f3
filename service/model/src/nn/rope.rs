//! Rotary position embedding of rows of heads (the "half" layout of docs/model.md's LCVR).

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};

use super::{f32_rows, on_cpu_f32, with_cpu_f32, Mode, Target};
use crate::error::{CandleContext, Result};
use crate::kernels;

/// RoPE tables for `positions` positions of heads `head_dim` wide.
#[derive(Debug, Clone)]
pub struct Rope {
    cos: Tensor,
    sin: Tensor,
    /// `-sin`: the inverse rotation, the differentiable mode's backward.
    neg_sin: Tensor,
    head_dim: usize,
    mode: Mode,
}

impl Rope {
    /// Angles `p * theta^(-2i / head_dim)` in f64, rounded to f32 once (the reference's
    /// choice).
    pub fn new(head_dim: usize, positions: usize, theta: f64, target: &Target) -> Result<Self> {
        let half = head_dim / 2;
        let mut cos = Vec::with_capacity(positions * half);
        let mut sin = Vec::with_capacity(positions * half);
        for p in 0..positions {
            for i in 0..half {
                let a = p as f64 * theta.powf(-((2 * i) as f64) / head_dim as f64);
                cos.push(a.cos() as f32);
                sin.push(a.sin() as f32);
            }
        }
        let neg_sin: Vec<f32> = sin.iter().map(|v| -v).collect();
        let table = |v: Vec<f32>| Tensor::from_vec(v, (positions, half), &target.device).ctx("rope table");
        Ok(Self { cos: table(cos)?, sin: table(sin)?, neg_sin: table(neg_sin)?, head_dim, mode: target.mode })
    }

    /// Rotate rows `(S, heads * head_dim)` or `(B, S, heads * head_dim)`, row `r` of each
    /// sample at position `r`.
    pub fn forward(&self, x: &Tensor, heads: usize) -> candle_core::Result<Tensor> {
        let (b, s) = match x.rank() {
            2 => (1, x.dims2()?.0),
            _ => x.dims3().map(|(b, s, _)| (b, s))?,
        };
        let hd = self.head_dim;
        let cpu_f32 = x.device().is_cpu() && x.dtype() == DType::F32;
        if self.mode == Mode::Kernel {
            let x = x.contiguous()?;
            if let Some(y) =
                with_cpu_f32(&[&x, &self.cos, &self.sin], |t| kernels::rope_rows(t[0], s, heads, hd, t[1], t[2]))
            {
                return Tensor::from_vec(y, x.shape(), x.device());
            }
        }
        if self.mode == Mode::Differentiable && cpu_f32 {
            let op = RopeOp { rope: self.clone(), heads, rows: s };
            return x.contiguous()?.apply_op1(op);
        }
        let (cos, sin) = (self.cos.narrow(0, 0, s)?, self.sin.narrow(0, 0, s)?);
        let xh = x.reshape((b, s, heads, hd))?.transpose(1, 2)?.contiguous()?;
        let y = match self.mode {
            Mode::Differentiable => candle_nn::rotary_emb::rope_slow(&xh, &cos, &sin)?,
            Mode::Kernel | Mode::Portable => candle_nn::rotary_emb::rope(&xh, &cos, &sin)?,
        };
        y.transpose(1, 2)?.reshape(x.shape())
    }
}

/// The differentiable mode's RoPE on CPU f32: the serving kernel forward, and as backward
/// the rotation by the opposite angles (a rotation's transpose), where candle's
/// composition (halves, negation, concatenation, two products and a sum) adds a node, a
/// gradient and an accumulator each.
struct RopeOp {
    rope: Rope,
    heads: usize,
    /// Positions per sample.
    rows: usize,
}

impl RopeOp {
    /// Rotate by the table's angles, or with `inverse` by their opposites.
    fn apply(&self, x: &[f32], inverse: bool) -> candle_core::Result<Vec<f32>> {
        let (rope, hd) = (&self.rope, self.rope.head_dim);
        let per = self.rows * self.heads * hd;
        if per == 0 || !x.len().is_multiple_of(per) {
            candle_core::bail!(
                "lmoe-rope: {} values are not samples of {} rows of {} heads",
                x.len(),
                self.rows,
                self.heads
            );
        }
        let sin = if inverse { &rope.neg_sin } else { &rope.sin };
        on_cpu_f32("lmoe-rope", &[&rope.cos, sin], |t| kernels::rope_rows(x, self.rows, self.heads, hd, t[0], t[1]))
    }
}

impl CustomOp1 for RopeOp {
    fn name(&self) -> &'static str {
        "lmoe-rope"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, _) = f32_rows(self.name(), s, l)?;
        Ok((CpuStorage::F32(self.apply(x, false)?), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let g = g.contiguous()?;
        let d = on_cpu_f32(self.name(), &[&g], |t| self.apply(t[0], true))??;
        Ok(Some(Tensor::from_vec(d, x.shape(), x.device())?))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;

    /// The fused RoPE's value and gradient against candle's differentiable composition, on
    /// a batch of two.
    #[test]
    fn fused_rope_equals_candles_composition_with_gradient() {
        let dev = Device::Cpu;
        let mut rng = crate::rng::SeededRng::new(4);
        let (b, s, heads, hd) = (2, 7, 3, 8);
        let x = Var::from_vec(rng.normals(b * s * heads * hd), (b, s, heads * hd), &dev).unwrap();
        let w = Tensor::from_vec(rng.normals(b * s * heads * hd), (b, s, heads * hd), &dev).unwrap();
        let rope = |mode| Rope::new(hd, 16, 10000.0, &Target::new(&dev, mode)).unwrap();
        let fused = rope(Mode::Differentiable).forward(&x, heads).unwrap();
        let slow = rope(Mode::Portable).forward(&x, heads).unwrap();
        let diff = crate::nn::max_abs_diff;
        assert!(diff(&fused, &slow) < 1e-5, "forward {}", diff(&fused, &slow));
        let kernel = rope(Mode::Kernel).forward(&x, heads).unwrap();
        assert!(diff(&kernel, &slow) < 1e-5, "kernel forward");
        let gf = (&fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let slow_d = {
            let xh = x.reshape((b, s, heads, hd)).unwrap().transpose(1, 2).unwrap().contiguous().unwrap();
            let r = rope(Mode::Portable);
            let y =
                candle_nn::rotary_emb::rope_slow(&xh, &r.cos.narrow(0, 0, s).unwrap(), &r.sin.narrow(0, 0, s).unwrap())
                    .unwrap();
            y.transpose(1, 2).unwrap().reshape((b, s, heads * hd)).unwrap()
        };
        let gs = (&slow_d * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let (a, e) = (gf.get(x.as_tensor()).unwrap(), gs.get(x.as_tensor()).unwrap());
        assert!(diff(a, e) < 1e-5, "gradient {}", diff(a, e));
    }
}
