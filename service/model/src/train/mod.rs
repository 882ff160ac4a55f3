//! Training (docs/model.md section 10), built on the layers' differentiable mode.
//!
//! - [`objective`]: the soft top-2 mixture NLL, load and importance losses, the per-expert
//!   losses MGDA balances, and the min-norm weights;
//! - [`model`]: the heads as trainable variables, one step's gradients and MGDA update,
//!   checkpoint export;
//! - [`optim`]: AdamW, warm-up + cosine, clipping, EMA;
//! - [`trainer`]: the loop's state, saved and resumed exactly;
//! - [`famo`]: the real FAMO (Liu et al. 2023), beside MGDA;
//! - [`check`]: comparison with the reference's `train-golden` files.

pub mod check;
pub mod famo;
pub mod model;
pub mod objective;
pub mod optim;
pub mod trainer;

pub use model::{Modulation, Sample, TrainModel};
pub use optim::OptimConfig;
pub use trainer::{data_ranges, init_model, Item, ModulationKind, StartPoint, StepLog, TrainOptions, Trainer};

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::objective::{losses, mdn_log_prob, top_k, SampleTerms};
    use crate::checkpoint::synthetic_tensors;
    use crate::nn::{Mode, Target};
    use crate::policy::PolicyHeads;
    use crate::rng::SeededRng;
    use crate::weights::Weights;
    use crate::PolicyConfig;

    /// One section-10 training step's forward and backward on the tiny heads, built from
    /// trainable variables in differentiable mode: every variable of the shared parameters
    /// and of the experts the batch routes to gets a finite, non-zero gradient.
    #[test]
    fn every_trainable_tensor_on_the_routed_path_gets_a_gradient() {
        let c = PolicyConfig::tiny();
        let dev = Device::Cpu;
        let (tensors, _) = synthetic_tensors(&c, 3).unwrap();
        let vb = Weights::from_host(tensors, Target::new(&dev, Mode::Differentiable)).trainable();
        let heads = PolicyHeads::new(&vb, &c, 8).unwrap();
        let vars: Vec<(String, Var)> = vb.finish(|_| false).unwrap().vars;
        assert!(!vars.iter().any(|(n, _)| n.starts_with("normalizer.")), "the normaliser is not trained");

        let mut rng = SeededRng::new(5);
        let (m, da, l) = (c.moe.components, c.action_dim, c.horizon);
        let mut rand = |shape: &[usize], scale: f32| {
            let v: Vec<f32> = rng.normals(shape.iter().product()).iter().map(|x| x * scale).collect();
            Tensor::from_vec(v, shape, &dev).unwrap()
        };
        let mut batch = Vec::new();
        for _ in 0..4 {
            let vh = rand(&[10, c.tokens_per_view(), c.backbone.vision_hidden], 1.0);
            let th = rand(&[6, c.backbone.text_hidden], 1.0);
            let (z, _) = heads.lcvr.forward(&vh, &th).unwrap();
            let s = Tensor::cat(&[z, rand(&[c.proprio_dim], 0.5)], 0).unwrap();
            let cond = heads.denoiser.cond_obs(&s).unwrap();
            let (eps, a) = (rand(&[l, da], 1.0), rand(&[l, da], 0.5));
            let x = ((a * 0.8).unwrap() + (&eps * 0.6).unwrap()).unwrap();
            let (_, x_feat) = heads.denoiser.forward(&x, 17, &cond).unwrap();
            let gate = heads.moe.gate_probs(&x_feat).unwrap();
            let top = top_k(&gate.to_vec1::<f32>().unwrap(), 2);
            let log_p = top
                .iter()
                .map(|&i| {
                    let out = heads.moe.expert(i, &x_feat).unwrap();
                    (i, mdn_log_prob(&out, &eps, m, da, c.moe.sigma_min).unwrap())
                })
                .collect();
            batch.push(SampleTerms { gate, top, log_p });
        }
        let loss = losses(&batch, 0.01, 0.01).unwrap();
        assert!(loss.total.to_scalar::<f32>().unwrap().is_finite());
        let grads = loss.total.backward().unwrap();
        let routed = |n: &str| match n.strip_prefix("moe.experts.") {
            Some(rest) => {
                rest.split('.').next().and_then(|i| i.parse().ok()).is_some_and(|i: usize| loss.active.contains(&i))
            }
            None => true,
        };
        let mut checked = 0;
        for (name, v) in &vars {
            if !routed(name) {
                continue;
            }
            let g = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient (the graph is cut)"));
            let n = g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(n.is_finite() && n > 0.0, "{name}: gradient magnitude {n}");
            checked += 1;
        }
        assert!(checked > 50, "only {checked} tensors checked");
    }
}
