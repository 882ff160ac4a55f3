//! One model in two modes in one process: a kernel-mode copy (what the server runs) and a
//! differentiable-mode copy (what a trainer runs) of the tiny fixture, stepping at the same
//! time on two threads, give the same actions; only the differentiable copy carries
//! gradients back to its inputs.

use candle_core::{Device, Tensor, Var};
use lmoe_model::engine::{ImageInput, Noise, StepRequest};
use lmoe_model::{Engine, FrameRef, Mode};
use lmoe_tests::golden::{decode_png, load};
use lmoe_tests::{assert_close, TempDir};

#[test]
fn kernel_and_differentiable_copies_agree_while_running_in_parallel_threads() {
    let (rgb, w, h) = decode_png("tiny");
    let runs: Vec<Vec<Vec<f32>>> = std::thread::scope(|s| {
        let threads: Vec<_> = [Mode::Kernel, Mode::Differentiable]
            .into_iter()
            .map(|mode| {
                let rgb = &rgb;
                s.spawn(move || {
                    let (bb, policy, g) = load("tiny", &TempDir::new(&format!("modes-{mode}")), mode);
                    let engine = Engine::new(bb, 8);
                    // Several steps each, with different noise, so the two threads overlap.
                    (0..4)
                        .map(|seed| {
                            let req = StepRequest {
                                image: ImageInput::Frame(FrameRef::rgb(rgb, w, h)),
                                instruction: &g.metadata["instruction"],
                                proprio: g.get("proprio"),
                                noise: Noise::Seed(seed),
                            };
                            engine.step(&policy, &req).expect("step").actions
                        })
                        .collect()
                })
            })
            .collect();
        threads.into_iter().map(|t| t.join().expect("thread")).collect()
    });
    let (kernel, diff) = (&runs[0], &runs[1]);
    for (seed, (k, d)) in kernel.iter().zip(diff).enumerate() {
        assert_close(&format!("actions, noise seed {seed}"), d, k, 1e-5);
    }
    assert_ne!(kernel[0], kernel[1], "different noise gives different chunks");
}

#[test]
fn only_the_differentiable_mode_carries_gradients_to_the_inputs() {
    let tmp = TempDir::new("modes-grad");
    let mut grads = Vec::new();
    for mode in [Mode::Kernel, Mode::Differentiable] {
        let (bb, policy, g) = load("tiny", &tmp, mode);
        let dev = Device::Cpu;
        let vh = Var::from_tensor(&Tensor::from_slice(g.get("vision_hidden"), g.shape("vision_hidden"), &dev).unwrap())
            .unwrap();
        let th = Tensor::from_slice(g.get("text_hidden"), g.shape("text_hidden"), &dev).unwrap();
        let (z, _) = policy.heads.lcvr.forward(vh.as_tensor(), &th).unwrap();
        let grad = z.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let n = grad.get(vh.as_tensor()).map(|t| t.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap());
        grads.push(n);
        drop(bb);
    }
    assert_eq!(grads[0], None, "kernel mode cuts the graph (kernels return fresh tensors)");
    assert!(grads[1].is_some_and(|n| n > 0.0 && n.is_finite()), "differentiable mode: {:?}", grads[1]);
}
