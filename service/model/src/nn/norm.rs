//! LayerNorm and RMSNorm over the last dimension.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Shape, Tensor, D};

use super::{f32_rows, on_cpu_f32, with_cpu_f32, Mode};
use crate::error::Result;
use crate::kernels;
use crate::weights::{Role, Weights};

/// LayerNorm with `weight` and `bias` of width `d`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    w: Tensor,
    b: Tensor,
    eps: f32,
    mode: Mode,
}

impl LayerNorm {
    pub fn new(vb: &Weights, d: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            w: vb.get(&[d], "weight", Role::NormWeight)?,
            b: vb.get(&[d], "bias", Role::Bias)?,
            eps: eps as f32,
            mode: vb.mode(),
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = x.contiguous()?;
        let d = self.w.elem_count();
        match self.mode {
            Mode::Kernel if x.dim(D::Minus1)? == d => {
                match with_cpu_f32(&[&x, &self.w, &self.b], |s| kernels::layer_norm(s[0], d, s[1], s[2], self.eps)) {
                    Some(y) => Tensor::from_vec(y, x.shape(), x.device()),
                    None => candle_nn::ops::layer_norm(&x, &self.w, &self.b, self.eps),
                }
            }
            Mode::Kernel | Mode::Portable => candle_nn::ops::layer_norm(&x, &self.w, &self.b, self.eps),
            Mode::Differentiable if fused(&x, d) => {
                x.apply_op3(&self.w, &self.b, NormOp { eps: self.eps, centred: true })
            }
            Mode::Differentiable => candle_nn::ops::layer_norm_slow(&x, &self.w, &self.b, self.eps),
        }
    }
}

/// RMSNorm with `weight` of width `d`.
#[derive(Debug, Clone)]
pub struct RmsNorm {
    w: Tensor,
    eps: f32,
    mode: Mode,
}

impl RmsNorm {
    pub fn new(vb: &Weights, d: usize, eps: f64) -> Result<Self> {
        Ok(Self { w: vb.get(&[d], "weight", Role::NormWeight)?, eps: eps as f32, mode: vb.mode() })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = x.contiguous()?;
        let d = self.w.elem_count();
        match self.mode {
            Mode::Kernel if x.dim(D::Minus1)? == d => {
                match with_cpu_f32(&[&x, &self.w], |s| kernels::rms_norm(s[0], d, s[1], self.eps)) {
                    Some(y) => Tensor::from_vec(y, x.shape(), x.device()),
                    None => candle_nn::ops::rms_norm(&x, &self.w, self.eps),
                }
            }
            Mode::Kernel | Mode::Portable => candle_nn::ops::rms_norm(&x, &self.w, self.eps),
            Mode::Differentiable if fused(&x, d) => x.apply_op2(&self.w, NormOp { eps: self.eps, centred: false }),
            Mode::Differentiable => candle_nn::ops::rms_norm_slow(&x, &self.w, self.eps),
        }
    }
}

/// Whether the differentiable mode can use [`NormOp`]: CPU f32 rows of `d`.
fn fused(x: &Tensor, d: usize) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32 && x.dim(D::Minus1).is_ok_and(|n| n == d)
}

/// LayerNorm (`centred`, args x, w, b) or RMSNorm (args x, w) as one op with one backward
/// pass ([`kernels::norm::norm_backward`]), where candle's composition takes about ten
/// passes over the rows each way. Forward: the serving kernels.
struct NormOp {
    eps: f32,
    centred: bool,
}

impl NormOp {
    fn name_of(&self) -> &'static str {
        if self.centred {
            "lmoe-layer-norm"
        } else {
            "lmoe-rms-norm"
        }
    }

    /// `(dx, dw, db)` from the input, the weight and the output's gradient.
    /// No `dx` for an input outside the graph (frozen features).
    fn grads(&self, x: &Tensor, w: &Tensor, g: &Tensor) -> candle_core::Result<(Option<Tensor>, Tensor, Tensor)> {
        let g = g.contiguous()?;
        let (dx, dw, db) = on_cpu_f32(self.name_of(), &[x, w, &g], |s| {
            kernels::norm::norm_backward(s[0], s[2], s[1], self.eps, self.centred)
        })?;
        let dev = x.device();
        Ok((
            x.track_op().then(|| Tensor::from_vec(dx, x.shape(), dev)).transpose()?,
            Tensor::from_vec(dw, w.shape(), dev)?,
            Tensor::from_vec(db, w.shape(), dev)?,
        ))
    }
}

impl CustomOp3 for NormOp {
    fn name(&self) -> &'static str {
        self.name_of()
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
        let (x, d) = f32_rows(self.name_of(), s1, l1)?;
        let (w, _) = f32_rows(self.name_of(), s2, l2)?;
        let (b, _) = f32_rows(self.name_of(), s3, l3)?;
        if w.len() != d || b.len() != d {
            candle_core::bail!("{}: weight and bias must have {d} values", self.name_of());
        }
        Ok((CpuStorage::F32(kernels::layer_norm(x, d, w, b, self.eps)), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = self.grads(x, w, grad_res)?;
        Ok((dx, Some(dw), Some(db)))
    }
}

impl CustomOp2 for NormOp {
    fn name(&self) -> &'static str {
        self.name_of()
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, d) = f32_rows(self.name_of(), s1, l1)?;
        let (w, _) = f32_rows(self.name_of(), s2, l2)?;
        if w.len() != d {
            candle_core::bail!("{}: weight must have {d} values", self.name_of());
        }
        Ok((CpuStorage::F32(kernels::rms_norm(x, d, w, self.eps)), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = self.grads(x, w, grad_res)?;
        Ok((dx, Some(dw)))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;

    /// The fused ops' values and gradients against candle's differentiable compositions.
    #[test]
    fn fused_norms_equal_candles_compositions_with_gradients() {
        let dev = Device::Cpu;
        let mut rng = crate::rng::SeededRng::new(3);
        let d = 24;
        let x = Var::from_vec(rng.normals(5 * d).iter().map(|v| v * 2.0 + 1.0).collect(), (5, d), &dev).unwrap();
        let w = Var::from_vec(rng.normals(d), d, &dev).unwrap();
        let b = Var::from_vec(rng.normals(d), d, &dev).unwrap();
        let g = Tensor::from_vec(rng.normals(5 * d), (5, d), &dev).unwrap();
        for centred in [true, false] {
            let (fused, slow) = if centred {
                (
                    x.apply_op3(&w, &b, NormOp { eps: 1e-5, centred }).unwrap(),
                    candle_nn::ops::layer_norm_slow(&x, &w, &b, 1e-5).unwrap(),
                )
            } else {
                (
                    x.apply_op2(&w, NormOp { eps: 1e-6, centred }).unwrap(),
                    candle_nn::ops::rms_norm_slow(&x, &w, 1e-6).unwrap(),
                )
            };
            let diff = crate::nn::max_abs_diff;
            assert!(diff(&fused, &slow) < 1e-5, "forward, centred {centred}");
            let gf = (&fused * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let gs = (&slow * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let mut vars = vec![&x, &w];
            if centred {
                vars.push(&b);
            }
            for v in vars {
                let (a, e) = (gf.get(v.as_tensor()).unwrap(), gs.get(v.as_tensor()).unwrap());
                assert!(diff(a, e) < 1e-4, "gradient, centred {centred}: {}", diff(a, e));
            }
        }
    }
}
