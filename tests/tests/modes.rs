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
                                prefix: None,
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

/// Real-time chunking's prefix (MODEL.md's DDIM loop with the gradient-free inpainting):
/// the rows that run before the chunk arrives come out as the prefix gave them, and a
/// malformed prefix is refused before any compute.
#[test]
fn a_prefix_holds_its_delayed_rows_and_a_bad_prefix_is_refused() {
    use lmoe_model::{ModelError, Prefix};
    let (rgb, w, h) = decode_png("tiny");
    let (bb, policy, g) = load("tiny", &TempDir::new("modes-prefix"), Mode::Kernel);
    let engine = Engine::new(bb, 8);
    let (hz, da) = (policy.config.horizon, policy.config.action_dim);
    let step = |prefix: Option<Prefix>| {
        let req = StepRequest {
            image: ImageInput::Frame(FrameRef::rgb(&rgb, w, h)),
            instruction: &g.metadata["instruction"],
            proprio: g.get("proprio"),
            noise: Noise::Seed(3),
            prefix,
        };
        engine.step(&policy, &req)
    };
    let free = step(None).expect("free step").actions;
    // The previous chunk's leftover: another seed's chunk, its last 6 rows.
    let rows = hz - 2;
    let old: Vec<f32> = (0..rows * da).map(|i| free[i] + 0.05 * ((i % 7) as f32 - 3.0)).collect();
    let held = step(Some(Prefix { actions: old.clone(), delay: 3, offset: 0 })).expect("held step").actions;
    assert_close("held rows", &held[..3 * da], &old[..3 * da], 1e-4);
    assert_ne!(&held[3 * da..4 * da], &old[3 * da..4 * da], "row d is blended, not held");
    assert_ne!(held, free);
    // Shifted by two rows (ticks between the observation and the prefix's first tick): the
    // held rows move with it, the rows before it are free.
    let shifted = Prefix { actions: old[..4 * da].to_vec(), delay: 2, offset: 2 };
    let moved = step(Some(shifted)).expect("shifted step").actions;
    assert_close("held rows from the offset", &moved[2 * da..4 * da], &old[..2 * da], 1e-4);
    assert_ne!(&moved[..2 * da], &old[..2 * da], "rows before the offset are free");
    // The soft mask: 1 for the delay, then decaying to near 0 at the prefix's end.
    let wts = Prefix { actions: old.clone(), delay: 3, offset: 0 }.weights(rows);
    assert_eq!(&wts[..3], &[1.0, 1.0, 1.0]);
    assert!(wts.windows(2).all(|p| p[1] <= p[0]) && wts[rows - 1] > 0.0 && wts[rows - 1] < 0.2, "{wts:?}");
    for (bad, why) in [
        (Prefix { actions: vec![0.0; da + 1], delay: 0, offset: 0 }, "whole rows"),
        (Prefix { actions: vec![0.0; (hz + 1) * da], delay: 0, offset: 0 }, "rows from row 0, the chunk has"),
        (Prefix { actions: vec![0.0; 2 * da], delay: 3, offset: 0 }, "delay 3"),
        (Prefix { actions: vec![0.0; 2 * da], delay: 1, offset: hz - 1 }, "from row"),
        (Prefix { actions: vec![f32::NAN; 2 * da], delay: 1, offset: 0 }, "non-finite"),
    ] {
        match step(Some(bad)) {
            Err(ModelError::Prefix(m)) => assert!(m.contains(why), "{m}"),
            other => panic!("a bad prefix ({why}) was not refused: {:?}", other.map(|o| o.actions.len())),
        }
    }
}
