//! Seeded synthetic weights (the embedded default model and `make-backbone` /
//! `make-checkpoint`), drawn from each tensor's [`Role`]. Deterministic for a seed: one
//! generator per tensor, seeded from the model seed and the tensor's index in the
//! constructors' order, so tensors are made in parallel.

use rayon::prelude::*;

use super::{HostTensors, Role, TensorSpec};
use crate::rng::SeededRng;

/// Which initialisation a synthetic model follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scheme {
    /// CLIP: matrices, embeddings and biases N(0, 0.02^2), norm weights 1 + N(0, 0.02^2).
    Backbone,
    /// The reference's policy heads: weights N(0, 0.02^2) plus a N(0, 0.02^2)
    /// perturbation, biases N(0, 0.02^2), norm weights 1 + N(0, 0.02^2). Buffers are left
    /// to their owner (the normaliser draws its ranges as pairs).
    Policy,
}

/// The generator of tensor `index` of a model seeded `seed`.
pub fn tensor_rng(seed: u64, index: usize) -> SeededRng {
    SeededRng::new(seed.wrapping_mul(0x1000_0000_01B3).wrapping_add(index as u64))
}

/// Values for every tensor of `spec` but the buffers.
pub fn generate(spec: &[(TensorSpec, Role)], seed: u64, scheme: Scheme) -> HostTensors {
    let tensors = spec
        .par_iter()
        .enumerate()
        .filter(|(_, (_, role))| *role != Role::Buffer)
        .map(|(i, (s, role))| {
            let mut rng = tensor_rng(seed, i);
            let n = s.numel();
            let data: Vec<f32> = match (role, scheme) {
                (Role::Constant(c), _) => vec![*c; n],
                (Role::NormWeight, _) => (0..n).map(|_| 1.0 + 0.02 * rng.normal()).collect(),
                (Role::Weight, Scheme::Policy) => (0..n).map(|_| 0.02 * rng.normal() + 0.02 * rng.normal()).collect(),
                _ => (0..n).map(|_| 0.02 * rng.normal()).collect(),
            };
            (s.name.clone(), (s.shape.clone(), data))
        })
        .collect();
    HostTensors { tensors }
}
