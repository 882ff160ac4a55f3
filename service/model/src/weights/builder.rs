//! [`Weights`]: what a model constructor asks for its tensors, in candle's `VarBuilder`
//! style (`vb.pp("lcvr").get(&[n, d], "view_embed", Role::Weight)`), over one of three
//! backends:
//!
//! - a safetensors file, read tensor by tensor as the constructor asks;
//! - host tensors already in memory (the seeded synthetic weights);
//! - a recorder, which hands out zero-cost placeholders and notes each name, shape and
//!   role: the model's tensor list, without a second copy of the names.
//!
//! Loading is strict: a missing, mis-typed, mis-shaped or non-finite tensor is refused by
//! name when it is asked for, and [`Weights::finish`] refuses every tensor nobody asked for.

use std::collections::HashSet;
use std::sync::{Arc, Mutex, MutexGuard};

use candle_core::{DType, Device, Tensor, Var};

use super::{HostTensors, TensorSpec, WeightFile};
use crate::error::{CandleContext, ModelError, Result};
use crate::target::{Mode, Target};

/// What a tensor is to an initialiser (the synthetic weights, a trainer starting from
/// scratch). Loading from a file ignores it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Role {
    /// A matrix or an embedding table.
    Weight,
    /// An additive bias (of a linear layer or a norm).
    Bias,
    /// A norm's multiplicative weight (initialised near one).
    NormWeight,
    /// A buffer that is not trained (the normaliser ranges).
    Buffer,
    /// A scalar the model defines (CLIP's `logit_scale`).
    Constant(f32),
}

enum Backend {
    File(WeightFile),
    Host(Mutex<HostTensors>),
    Record,
}

struct Shared {
    backend: Backend,
    target: Target,
    asked: Mutex<Asked>,
    /// Tensors other than buffers become trainable `Var`s ([`Weights::trainable`]).
    trainable: std::sync::atomic::AtomicBool,
}

#[derive(Default)]
struct Asked {
    order: Vec<(TensorSpec, Role)>,
    names: HashSet<String>,
    hash: xxhash_rust::xxh3::Xxh3,
    vars: Vec<(String, Var)>,
}

/// What a finished build asked for.
#[derive(Debug, Clone)]
pub struct Loaded {
    /// Every tensor in the order the constructors asked for it (the reference model's
    /// `state_dict()` order, which the constructors follow).
    pub spec: Vec<(TensorSpec, Role)>,
    /// xxh3-64 over names, shapes and values in that order.
    pub content_hash: u64,
    /// The trainable variables, in the same order, when the build was
    /// [`trainable`](Weights::trainable) (buffers excluded).
    pub vars: Vec<(String, Var)>,
}

/// A handle on the tensors of one model under a name prefix. Cheap to clone; every
/// clone and [`pp`](Self::pp) shares one record of what was asked.
#[derive(Clone)]
pub struct Weights {
    shared: Arc<Shared>,
    prefix: String,
}

impl Weights {
    fn new(backend: Backend, target: Target) -> Self {
        let trainable = std::sync::atomic::AtomicBool::new(false);
        Self { shared: Arc::new(Shared { backend, target, asked: Mutex::default(), trainable }), prefix: String::new() }
    }

    /// Tensors read from `file` as they are asked for.
    pub fn from_file(file: WeightFile, target: impl Into<Target>) -> Self {
        Self::new(Backend::File(file), target.into())
    }

    /// Tensors already in memory, moved out as they are asked for.
    pub fn from_host(tensors: HostTensors, target: impl Into<Target>) -> Self {
        Self::new(Backend::Host(Mutex::new(tensors)), target.into())
    }

    /// A recorder: every tensor asked for is a zero placeholder that owns no memory, and
    /// [`finish`](Self::finish) lists them. Layers built from it are for counting only.
    pub fn recorder() -> Self {
        // Differentiable layers fuse nothing at construction, so recording copies nothing.
        Self::new(Backend::Record, Target::new(&Device::Cpu, Mode::Differentiable))
    }

    /// Hand out every tensor but the buffers as a trainable [`Var`] (for a trainer; the
    /// model should be built in [`Mode::Differentiable`]); [`Loaded::vars`] lists them.
    pub fn trainable(self) -> Self {
        self.shared.trainable.store(true, std::sync::atomic::Ordering::Relaxed);
        self
    }

    /// The same weights under `prefix.name`.
    pub fn pp(&self, name: impl std::fmt::Display) -> Self {
        let prefix = if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
        Self { shared: self.shared.clone(), prefix }
    }

    pub fn mode(&self) -> Mode {
        self.shared.target.mode
    }

    pub fn device(&self) -> &Device {
        &self.shared.target.device
    }

    pub fn target(&self) -> &Target {
        &self.shared.target
    }

    /// The full name of tensor `name` under this prefix.
    pub fn name(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    fn asked(&self) -> MutexGuard<'_, Asked> {
        self.shared.asked.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Tensor `name` (under this prefix) of `shape`, on the target device.
    pub fn get(&self, shape: &[usize], name: &str, role: Role) -> Result<Tensor> {
        let full = self.name(name);
        if !self.asked().names.insert(full.clone()) {
            return Err(ModelError::tensor(&full, "asked for twice by the model (a bug in a constructor)"));
        }
        let data = match &self.shared.backend {
            Backend::Record => {
                let mut a = self.asked();
                a.order.push((TensorSpec::new(&full, shape), role));
                return Tensor::zeros((), DType::F32, self.device())
                    .and_then(|z| z.broadcast_as(shape))
                    .ctx("a recorded placeholder");
            }
            Backend::File(f) => f.read_checked(&full, shape)?,
            Backend::Host(m) => {
                let (s, d) = m
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .tensors
                    .remove(&full)
                    .ok_or_else(|| ModelError::tensor(&full, "missing"))?;
                if s != shape {
                    return Err(ModelError::tensor(&full, format!("shape {s:?}, expected {shape:?}")));
                }
                d
            }
        };
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::tensor(&full, format!("non-finite value {} at index {i}", data[i])));
        }
        {
            let mut a = self.asked();
            a.hash.update(full.as_bytes());
            for d in shape {
                a.hash.update(&(*d as u64).to_le_bytes());
            }
            for v in &data {
                a.hash.update(&v.to_le_bytes());
            }
            a.order.push((TensorSpec::new(&full, shape), role));
        }
        if role != Role::Buffer && self.shared.trainable.load(std::sync::atomic::Ordering::Relaxed) {
            let v = Var::from_vec(data, shape, self.device()).ctx("a trainable variable")?;
            let t = v.as_tensor().clone();
            self.asked().vars.push((full, v));
            return Ok(t);
        }
        Tensor::from_vec(data, shape, self.device()).ctx("moving weights to the device")
    }

    /// Check tensor `name` like [`get`](Self::get) and drop it: a tensor of the file's
    /// layout that this model does not use (CLIP's projections and `logit_scale`).
    pub fn claim(&self, shape: &[usize], name: &str, role: Role) -> Result<()> {
        self.get(shape, name, role).map(drop)
    }

    /// End the build: refuse any tensor of the source nobody asked for (except names
    /// `ignore` accepts, such as Hugging Face's int64 `position_ids`), and a file that
    /// changed while it was read. Returns what was asked.
    pub fn finish(self, ignore: impl Fn(&str) -> bool) -> Result<Loaded> {
        let asked = std::mem::take(&mut *self.asked());
        let mut extra: Vec<String> = match &self.shared.backend {
            Backend::Record => Vec::new(),
            Backend::File(f) => f.names().into_iter().filter(|n| !asked.names.contains(n)).collect(),
            Backend::Host(m) => m.lock().unwrap_or_else(|p| p.into_inner()).tensors.keys().cloned().collect(),
        };
        extra.retain(|n| !ignore(n));
        extra.sort_unstable();
        if let Some(name) = extra.first() {
            return Err(ModelError::tensor(name, "not part of the model"));
        }
        if let Backend::File(f) = &self.shared.backend {
            f.check_unchanged()?;
        }
        Ok(Loaded { spec: asked.order, content_hash: asked.hash.digest(), vars: asked.vars })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn host(entries: &[(&str, &[usize], f32)]) -> HostTensors {
        let tensors =
            entries.iter().map(|(n, s, v)| (n.to_string(), (s.to_vec(), vec![*v; s.iter().product()]))).collect();
        HostTensors { tensors }
    }

    #[test]
    fn strict_builds_name_the_first_defect_and_every_leftover() {
        let vb = Weights::from_host(host(&[("a.w", &[2], 1.0), ("a.b", &[3], 1.0), ("z", &[1], 0.0)]), &Device::Cpu);
        let a = vb.pp("a");
        assert!(a.get(&[2], "w", Role::Weight).is_ok());
        let e = a.get(&[2], "b", Role::Bias).unwrap_err().to_string();
        assert!(e.contains("'a.b'") && e.contains("shape [3]"), "{e}");
        let e = a.get(&[2], "w", Role::Weight).unwrap_err().to_string();
        assert!(e.contains("twice"), "{e}");
        let e = vb.clone().finish(|_| false).unwrap_err().to_string();
        assert!(e.contains("'z'") && e.contains("not part of the model"), "{e}");
        assert!(vb.finish(|n| n == "z").is_ok());

        let vb = Weights::from_host(host(&[("n", &[2], f32::NAN)]), &Device::Cpu);
        let e = vb.get(&[2], "n", Role::Weight).unwrap_err().to_string();
        assert!(e.contains("'n'") && e.contains("non-finite"), "{e}");
        let vb = Weights::from_host(host(&[]), &Device::Cpu);
        let e = vb.pp("x").get(&[2], "y", Role::Weight).unwrap_err().to_string();
        assert!(e.contains("'x.y'") && e.contains("missing"), "{e}");
    }

    #[test]
    fn the_recorder_lists_names_shapes_and_roles_in_order() {
        let vb = Weights::recorder();
        let t = vb.pp("m").get(&[1000, 1000], "w", Role::Weight).unwrap();
        assert_eq!(t.dims(), &[1000, 1000]);
        vb.get(&[3], "b", Role::Bias).unwrap();
        let l = vb.finish(|_| false).unwrap();
        let names: Vec<_> = l.spec.iter().map(|(s, r)| (s.name.as_str(), s.shape.clone(), *r)).collect();
        assert_eq!(names, [("m.w", vec![1000, 1000], Role::Weight), ("b", vec![3], Role::Bias)]);
    }
}
