//! `act(x W^T + b)` over the last dimension of a tensor of any rank.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Shape, Tensor};

use super::{f32_rows, on_cpu_f32, with_cpu_f32, Mode};
use crate::error::{CandleContext, Result};
use crate::kernels::{self, bf16::PackedBf16, int8::PackedInt8};
use crate::weights::{Role, Weights};

pub use crate::kernels::Act;

/// A weight or bias: one tensor, or parts stacked along the first dimension. Parts are
/// stacked at construction except in [`Mode::Differentiable`], which stacks them in every
/// forward pass so it reads the parts' current values.
#[derive(Debug, Clone)]
enum Param {
    One(Tensor),
    Stack(Vec<Tensor>),
}

impl Param {
    fn get(&self) -> candle_core::Result<Tensor> {
        match self {
            Self::One(t) => Ok(t.clone()),
            Self::Stack(parts) => Tensor::cat(parts, 0),
        }
    }

    fn stack(parts: Vec<Tensor>, mode: Mode) -> Result<Self> {
        match mode {
            Mode::Differentiable => Ok(Self::Stack(parts)),
            Mode::Kernel | Mode::Portable => Ok(Self::One(Tensor::cat(&parts, 0).ctx("stacking weights")?)),
        }
    }

    fn parts(&self) -> Vec<Tensor> {
        match self {
            Self::One(t) => vec![t.clone()],
            Self::Stack(p) => p.clone(),
        }
    }
}

/// A weight packed for a reduced-precision kernel.
#[derive(Debug, Clone)]
enum Reduced {
    Bf16(Arc<PackedBf16>),
    Int8(Arc<PackedInt8>),
}

/// `y = act(x W^T + b)`, `W` (out, in).
#[derive(Debug, Clone)]
pub struct Linear {
    w: Param,
    b: Option<Param>,
    /// The weight packed for a reduced-precision kernel ([`Self::use_precision`]).
    reduced: Option<Reduced>,
    mode: Mode,
}

impl Linear {
    /// `weight` (out, in) and, with `bias`, `bias` (out) under `vb`.
    pub fn new(vb: &Weights, out: usize, inp: usize, bias: bool) -> Result<Self> {
        let w = vb.get(&[out, inp], "weight", Role::Weight)?;
        let b = if bias { Some(vb.get(&[out], "bias", Role::Bias)?) } else { None };
        Ok(Self::from_tensors(w, b, vb.mode()))
    }

    /// A layer over tensors the caller already has (reshaped or packed weights).
    pub fn from_tensors(w: Tensor, b: Option<Tensor>, mode: Mode) -> Self {
        Self { w: Param::One(w), b: b.map(Param::One), reduced: None, mode }
    }

    /// One layer computing `parts` side by side (their outputs concatenated), for inputs
    /// that several projections read (q, k and v; gate and up).
    pub fn stack(parts: &[Linear]) -> Result<Self> {
        let mode = parts.first().map_or(Mode::Kernel, |p| p.mode);
        let w = Param::stack(parts.iter().flat_map(|p| p.w.parts()).collect(), mode)?;
        let b = match parts.iter().map(|p| p.b.as_ref().map(Param::parts)).collect::<Option<Vec<_>>>() {
            Some(bs) => Some(Param::stack(bs.concat(), mode)?),
            None => None,
        };
        Ok(Self { w, b, reduced: None, mode })
    }

    /// Output features `start .. start + len` only: a view of the same weights (the q or
    /// k|v block of a packed `in_proj`).
    pub fn rows(&self, start: usize, len: usize) -> Result<Self> {
        let w = self.w.get().and_then(|w| w.narrow(0, start, len)).ctx("a block of a packed weight")?;
        let b = match &self.b {
            Some(b) => Some(b.get().and_then(|b| b.narrow(0, start, len)).ctx("a block of a packed bias")?),
            None => None,
        };
        Ok(Self::from_tensors(w, b, self.mode))
    }

    /// Run this layer's product at `p` from now on: bf16 or int8 on the CPU's best kernel
    /// for it ([`crate::kernels::bf16`], [`crate::kernels::int8`]; CPU only), f32 as
    /// built. The f32 weight stays for other devices.
    pub fn use_precision(&mut self, p: crate::Precision) -> Result<()> {
        let w = self.w.get().ctx("linear weight")?;
        let (n, k) = w.dims2().ctx("linear weight shape")?;
        let w = crate::weights::to_vec_f32(&w)?;
        self.reduced = match p {
            crate::Precision::F32 => None,
            crate::Precision::Bf16 => Some(Reduced::Bf16(Arc::new(PackedBf16::pack(&w, n, k)))),
            crate::Precision::Int8 => Some(Reduced::Int8(Arc::new(PackedInt8::pack(&w, n, k)))),
        };
        Ok(())
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_act(x, Act::None)
    }

    /// `x W^T + b + e[(r / group_rows) % G]` for row `r` of `x` (flattened over its leading
    /// dimensions) and `e` (G, n): per-view embeddings added to a projection shared by the
    /// views, with `group_rows` tokens per view. In differentiable mode on CPU f32 one op
    /// (the embedding folded into the bias, its gradient the rows' sums per view), where a
    /// broadcast add would add a node, a gradient and an accumulator the size of the output.
    pub fn forward_grouped_bias(&self, x: &Tensor, e: &Tensor, group_rows: usize) -> candle_core::Result<Tensor> {
        let (groups, n) = e.dims2()?;
        if self.mode == Mode::Differentiable && x.device().is_cpu() && x.dtype() == DType::F32 && group_rows > 0 {
            let w = self.w.get()?;
            let bias = match self.b.as_ref().map(Param::get).transpose()? {
                Some(b) => e.broadcast_add(&b)?,
                None => e.clone(),
            };
            return x.contiguous()?.apply_op3(&w, &bias, LinearOp { group_rows });
        }
        let y = self.forward(x)?;
        let dims = y.dims().to_vec();
        let rows = y.elem_count() / n.max(1);
        let per = groups * group_rows;
        if group_rows == 0 || rows % per != 0 {
            candle_core::bail!("linear: {rows} rows are not groups of {groups} x {group_rows}");
        }
        y.reshape((rows / per, groups, group_rows, n))?.broadcast_add(&e.unsqueeze(1)?)?.reshape(dims)
    }

    /// `act(x W^T + b)`.
    pub fn forward_act(&self, x: &Tensor, act: Act) -> candle_core::Result<Tensor> {
        let w = self.w.get()?;
        let b = self.b.as_ref().map(Param::get).transpose()?;
        let dims = x.dims();
        let k = dims[dims.len() - 1];
        let rows = x.elem_count() / k;
        // A batch of samples (B, L, k): the kernel is chosen by one sample's L rows, so a
        // sample's outputs do not depend on its batch (kernels::linear_in_samples).
        let per_sample = if dims.len() >= 3 { dims[dims.len() - 2] } else { rows };
        let n = w.dim(0)?;
        let mut out = dims.to_vec();
        *out.last_mut().expect("rank >= 1") = n;
        if self.mode == Mode::Kernel {
            let x = x.contiguous()?;
            let mut ts = vec![&x, &w];
            ts.extend(b.as_ref());
            let fast = with_cpu_f32(&ts, |s| {
                let bias = b.as_ref().map(|_| s[2]);
                match &self.reduced {
                    Some(Reduced::Bf16(p)) => kernels::linear_bf16(s[0], (rows, per_sample), k, p, bias, act),
                    Some(Reduced::Int8(p)) => kernels::linear_int8(s[0], k, p, bias, act),
                    None => kernels::linear_in_samples(s[0], (rows, per_sample), k, s[1], n, bias, act),
                }
            });
            if let Some(y) = fast {
                return Tensor::from_vec(y, out, x.device());
            }
        }
        if self.mode == Mode::Differentiable && x.device().is_cpu() && x.dtype() == DType::F32 {
            // Any rank straight into the op: reshapes would each add a node, a gradient
            // and a zero-filled accumulator the size of the activations.
            let x = x.contiguous()?;
            let z = match &b {
                Some(b) => x.apply_op3(&w, b, LinearOp { group_rows: 0 })?,
                None => x.apply_op2(&w, LinearOp { group_rows: 0 })?,
            };
            return if act == Act::None { Ok(z) } else { z.apply_op1(ActOp(act)) };
        }
        let y = x.reshape((rows, k))?.matmul(&w.t()?)?;
        let y = match &b {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let y = match act {
            Act::None => y,
            Act::QuickGelu => (&y * candle_nn::ops::sigmoid(&(&y * 1.702)?)?)?,
            Act::GeluErf => y.gelu_erf()?,
        };
        y.reshape(out)
    }
}

/// `x W^T (+ b)` for `x` (.., k) of any rank in the differentiable mode on CPU f32: the serving
/// kernel forward and one backward ([`kernels::linear::linear_backward`]: two `gemm`s and
/// a column sum), where candle's composition (transpose, matmul, broadcast add) adds a
/// node, a gradient and a zero-filled accumulator per step.
/// With `group_rows > 0` the bias is `(G, n)`: row `r` takes bias row `(r / group_rows) % G`
/// (a per-view embedding folded into the projection's bias).
struct LinearOp {
    group_rows: usize,
}

impl LinearOp {
    /// Bias rows a bias of `len` values holds for `n` outputs, or an error.
    fn groups(&self, len: usize, n: usize) -> candle_core::Result<usize> {
        let g = len / n.max(1);
        if g == 0 || g * n != len || (g > 1 && self.group_rows == 0) {
            candle_core::bail!("lmoe-linear: a bias of {len} values for {n} outputs");
        }
        Ok(g)
    }

    fn forward(
        &self,
        x: (&CpuStorage, &Layout),
        w: (&CpuStorage, &Layout),
        b: Option<&[f32]>,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (xs, k) = f32_rows("lmoe-linear", x.0, x.1)?;
        let (ws, wk) = f32_rows("lmoe-linear", w.0, w.1)?;
        let n = w.1.dims().first().copied().unwrap_or(0);
        if wk != k || x.1.dims().is_empty() || w.1.dims().len() != 2 {
            candle_core::bail!("lmoe-linear: x {:?}, w {:?} and bias do not fit", x.1.dims(), w.1.dims());
        }
        let groups = b.map(|b| self.groups(b.len(), n)).transpose()?.unwrap_or(1);
        let rows = xs.len() / k.max(1);
        let mut out = x.1.dims().to_vec();
        *out.last_mut().expect("rank >= 1") = n;
        let mut y = kernels::linear(xs, rows, k, ws, n, b.filter(|_| groups == 1), Act::None);
        if let Some(b) = b.filter(|_| groups > 1) {
            for (r, yr) in y.chunks_exact_mut(n).enumerate() {
                let g = (r / self.group_rows) % groups;
                yr.iter_mut().zip(&b[g * n..(g + 1) * n]).for_each(|(y, b)| *y += b);
            }
        }
        Ok((CpuStorage::F32(y), Shape::from(out)))
    }

    /// `bias`: the bias tensor, whose shape the bias gradient takes.
    fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        g: &Tensor,
        bias: Option<&Tensor>,
    ) -> candle_core::Result<(Option<Tensor>, Tensor, Option<Tensor>)> {
        let (n, k) = w.dims2()?;
        let rows = x.elem_count() / k.max(1);
        let g = g.contiguous()?;
        let groups = bias.map(|b| self.groups(b.elem_count(), n)).transpose()?.unwrap_or(1);
        // An input outside the graph (frozen features) takes no gradient: no product, and
        // no zero-filled accumulator for candle to add it into.
        let with_dx = x.track_op();
        let (dx, dw, db) = on_cpu_f32("lmoe-linear", &[x, w, &g], |s| {
            let (dx, dw, db) = kernels::linear::linear_backward(
                s[0],
                (rows, k, n),
                s[1],
                s[2],
                bias.is_some() && groups == 1,
                with_dx,
            );
            let db = match bias {
                Some(_) if groups > 1 => Some(kernels::linear::grouped_column_sums(s[2], n, self.group_rows, groups)),
                _ => db,
            };
            (dx, dw, db)
        })?;
        let dev = x.device();
        let db = match (db, bias) {
            (Some(d), Some(b)) => Some(Tensor::from_vec(d, b.shape(), dev)?),
            _ => None,
        };
        let dx = dx.map(|d| Tensor::from_vec(d, x.shape(), dev)).transpose()?;
        Ok((dx, Tensor::from_vec(dw, (n, k), dev)?, db))
    }
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "lmoe-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        self.forward((s1, l1), (s2, l2), None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = self.grads(x, w, g, None)?;
        Ok((dx, Some(dw)))
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "lmoe-linear"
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
        let (b, _) = f32_rows("lmoe-linear", s3, l3)?;
        self.forward((s1, l1), (s2, l2), Some(b))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = self.grads(x, w, g, Some(b))?;
        Ok((dx, Some(dw), db))
    }
}

/// An activation as one op with a one-pass backward (`dz = g * act'(z)`).
struct ActOp(Act);

impl CustomOp1 for ActOp {
    fn name(&self) -> &'static str {
        "lmoe-activation"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (z, _) = f32_rows(self.name(), s, l)?;
        Ok((CpuStorage::F32(kernels::linear::act_forward(z, self.0)), l.shape().clone()))
    }

    fn bwd(&self, z: &Tensor, _res: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let g = g.contiguous()?;
        let dz = on_cpu_f32(self.name(), &[z, &g], |s| kernels::linear::act_backward(s[0], s[1], self.0))?;
        Ok(Some(Tensor::from_vec(dz, z.shape(), z.device())?))
    }
}

/// SwiGLU `silu(gate) * up` of rows `[gate | up]` (`.., 2 hidden`) to (`.., hidden`). In
/// differentiable mode on CPU f32 one op with a one-pass backward that writes `[d gate |
/// d up]` whole (slicing the two halves out would add two zero-padded gradients and
/// their accumulators, and candle's silu and product four more passes); elsewhere candle's
/// ops.
pub fn swiglu(gu: &Tensor, hidden: usize, mode: Mode) -> candle_core::Result<Tensor> {
    if mode == Mode::Differentiable && gu.device().is_cpu() && gu.dtype() == DType::F32 {
        return gu.contiguous()?.apply_op1(SwigluOp(hidden));
    }
    let g = gu.narrow(candle_core::D::Minus1, 0, hidden)?.silu()?;
    g * gu.narrow(candle_core::D::Minus1, hidden, hidden)?
}

struct SwigluOp(usize);

impl CustomOp1 for SwigluOp {
    fn name(&self) -> &'static str {
        "lmoe-swiglu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (gu, w) = f32_rows(self.name(), s, l)?;
        if w != 2 * self.0 {
            candle_core::bail!("lmoe-swiglu: rows of {w}, not 2 x {}", self.0);
        }
        let mut out = l.dims().to_vec();
        *out.last_mut().expect("rank >= 1") = self.0;
        Ok((CpuStorage::F32(kernels::linear::swiglu(gu, self.0)), Shape::from(out)))
    }

    fn bwd(&self, gu: &Tensor, _res: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let g = g.contiguous()?;
        let d = on_cpu_f32(self.name(), &[gu, &g], |s| kernels::linear::swiglu_backward(s[0], s[1], self.0))?;
        Ok(Some(Tensor::from_vec(d, gu.shape(), gu.device())?))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::*;

    /// The fused SwiGLU's value and gradient against candle's composition.
    #[test]
    fn fused_swiglu_equals_candles_composition_with_gradient() {
        let dev = Device::Cpu;
        let mut rng = crate::rng::SeededRng::new(9);
        let (rows, hidden) = (70, 12);
        let gu =
            Var::from_vec(rng.normals(rows * 2 * hidden).iter().map(|v| v * 3.0).collect(), (2, 35, 2 * hidden), &dev)
                .unwrap();
        let w = Tensor::from_vec(rng.normals(rows * hidden), (2, 35, hidden), &dev).unwrap();
        let fused = swiglu(&gu, hidden, Mode::Differentiable).unwrap();
        let slow = swiglu(&gu, hidden, Mode::Portable).unwrap();
        let diff = crate::nn::max_abs_diff;
        assert!(diff(&fused, &slow) < 1e-5, "forward {}", diff(&fused, &slow));
        let gf = (&fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gs = (&slow * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let (a, e) = (gf.get(gu.as_tensor()).unwrap(), gs.get(gu.as_tensor()).unwrap());
        assert!(diff(a, e) < 1e-4, "gradient {}", diff(a, e));
    }

    /// A projection with per-view embeddings in its bias, fused (differentiable mode)
    /// against the plain projection plus a broadcast add (portable mode): values and the
    /// gradients of the input, the weight, the bias and the embeddings.
    #[test]
    fn grouped_bias_equals_a_broadcast_add_with_gradients() {
        let dev = Device::Cpu;
        let mut rng = crate::rng::SeededRng::new(21);
        let (b, views, tokens, k, n) = (2, 3, 5, 7, 6);
        let rows = b * views * tokens;
        let x = Var::from_vec(rng.normals(rows * k), (b, views * tokens, k), &dev).unwrap();
        let w = Var::from_vec(rng.normals(n * k), (n, k), &dev).unwrap();
        let bias = Var::from_vec(rng.normals(n), n, &dev).unwrap();
        let e = Var::from_vec(rng.normals(views * n), (views, n), &dev).unwrap();
        let up = Tensor::from_vec(rng.normals(rows * n), (b, views * tokens, n), &dev).unwrap();
        let lin = |mode| Linear::from_tensors(w.as_tensor().clone(), Some(bias.as_tensor().clone()), mode);
        let fused = lin(Mode::Differentiable).forward_grouped_bias(&x, &e, tokens).unwrap();
        let plain = lin(Mode::Portable).forward_grouped_bias(&x, &e, tokens).unwrap();
        let diff = crate::nn::max_abs_diff;
        assert!(diff(&fused, &plain) < 1e-5, "forward {}", diff(&fused, &plain));
        let gf = (&fused * &up).unwrap().sum_all().unwrap().backward().unwrap();
        let gp = (&plain * &up).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, v) in [("x", &x), ("w", &w), ("bias", &bias), ("e", &e)] {
            let (a, p) = (gf.get(v.as_tensor()).unwrap(), gp.get(v.as_tensor()).unwrap());
            assert!(diff(a, p) < 1e-4, "gradient of {name}: {}", diff(a, p));
        }
    }
}
