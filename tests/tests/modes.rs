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

/// Real-time chunking's prefix (docs/model.md's DDIM loop with the gradient-free inpainting):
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
    let held = step(Some(Prefix { actions: old.clone(), delay: 3, offset: 0, ..Default::default() }))
        .expect("held step")
        .actions;
    assert_close("held rows", &held[..3 * da], &old[..3 * da], 1e-4);
    assert_ne!(&held[3 * da..4 * da], &old[3 * da..4 * da], "row d is blended, not held");
    assert_ne!(held, free);
    // Shifted by two rows (ticks between the observation and the prefix's first tick): the
    // held rows move with it, the rows before it are free.
    let shifted = Prefix { actions: old[..4 * da].to_vec(), delay: 2, offset: 2, ..Default::default() };
    let moved = step(Some(shifted)).expect("shifted step").actions;
    assert_close("held rows from the offset", &moved[2 * da..4 * da], &old[..2 * da], 1e-4);
    assert_ne!(&moved[..2 * da], &old[..2 * da], "rows before the offset are free");
    // The soft mask: 1 for the delay, then decaying to near 0 at the prefix's end.
    let wts = Prefix { actions: old.clone(), delay: 3, offset: 0, ..Default::default() }.weights(rows);
    assert_eq!(&wts[..3], &[1.0, 1.0, 1.0]);
    assert!(wts.windows(2).all(|p| p[1] <= p[0]) && wts[rows - 1] > 0.0 && wts[rows - 1] < 0.2, "{wts:?}");
    for (bad, why) in [
        (Prefix { actions: vec![0.0; da + 1], delay: 0, offset: 0, ..Default::default() }, "whole rows"),
        (
            Prefix { actions: vec![0.0; (hz + 1) * da], delay: 0, offset: 0, ..Default::default() },
            "rows from row 0, the chunk has",
        ),
        (Prefix { actions: vec![0.0; 2 * da], delay: 3, offset: 0, ..Default::default() }, "delay 3"),
        (Prefix { actions: vec![0.0; 2 * da], delay: 1, offset: hz - 1, ..Default::default() }, "from row"),
        (Prefix { actions: vec![f32::NAN; 2 * da], delay: 1, offset: 0, ..Default::default() }, "non-finite"),
    ] {
        match step(Some(bad)) {
            Err(ModelError::Prefix(m)) => assert!(m.contains(why), "{m}"),
            other => panic!("a bad prefix ({why}) was not refused: {:?}", other.map(|o| o.actions.len())),
        }
    }
}

/// Real-time chunking's guidance form (the paper's), on the shipped sim policy (trained:
/// a random policy's `x0` estimate follows its input one to one at high noise, and any
/// guidance overshoots there): a backward pass through the differentiable copy's denoiser and
/// expert at every step moves the held rows towards the prefix, more with a larger clip; with
/// beta 0 it is the free chunk; without the differentiable copy, or with a NaN beta, it is
/// refused.
#[test]
fn guidance_pulls_the_chunk_to_the_prefix_and_needs_the_differentiable_heads() {
    use lmoe_model::{Backbone, ModelError, Policy, Prefix, RtcForm, Target};
    use lmoe_sim::{expert_episode, Scene, Side, Task};
    // `--backbone sim` (seed 0) and `--checkpoint sim`.
    let bb =
        std::sync::Arc::new(Backbone::synthetic(lmoe_model::ModelSize::Sim, 0, &Device::Cpu).expect("sim backbone"));
    let file = lmoe_tests::repo_root().join("assets/sim/policy.safetensors");
    let load = |mode| {
        Policy::load(&file, &bb.config.block(), bb.tokenizer.max_tokens(), Target::new(&Device::Cpu, mode))
            .expect("the shipped sim policy")
    };
    let (policy, guide) = (load(Mode::Kernel), load(Mode::Differentiable));
    let engine = Engine::new(bb.clone(), 8);
    let (hz, da) = (policy.config.horizon, policy.config.action_dim);
    let task = Task::all()[2];
    let (demo, _) = expert_episode(&Scene::from_seed(7), task, Side::Left);
    let at = &demo[10];
    let frame = at.frame();
    let instruction = task.instruction();
    let req = |seed: u64, prefix: Option<Prefix>| StepRequest {
        image: ImageInput::Frame(FrameRef::rgb(frame.as_raw(), frame.width() as usize, frame.height() as usize)),
        instruction: &instruction,
        proprio: &at.proprio,
        noise: Noise::Seed(seed),
        prefix,
    };
    let free = engine.step(&policy, &req(3, None)).expect("free step").actions;
    // The leftover of an earlier chunk: another seed's plan, moved 3 cm along x.
    let rows = hz - 2;
    let other = engine.step(&policy, &req(11, None)).expect("other step").actions;
    let old: Vec<f32> = (0..rows * da).map(|i| other[i] + if i % da == 0 { 0.03 } else { 0.0 }).collect();
    let prefix = |beta: f32| Prefix { actions: old.clone(), delay: 3, offset: 0, form: RtcForm::Guidance { beta } };
    let dist = |a: &[f32]| lmoe_tests::max_abs_diff(&a[..3 * da], &old[..3 * da]);

    let guided = engine.step_guided(&policy, &guide, &req(3, Some(prefix(5.0)))).expect("guided step").actions;
    assert!(guided.iter().all(|v| v.is_finite()));
    let (d_free, d_guided) = (dist(&free), dist(&guided));
    // A soft pull at the paper's beta, stronger where the clip allows more (at 100 the
    // schedule's own weight, (1 - tau) / (tau r^2), is below the clip at every step).
    let strong = engine.step_guided(&policy, &guide, &req(3, Some(prefix(100.0)))).expect("beta 100").actions;
    let d_strong = dist(&strong);
    assert!(
        d_guided < 0.9 * d_free && d_strong < 0.5 * d_guided,
        "guidance moves the held rows to the prefix: free {d_free}, beta 5 {d_guided}, beta 100 {d_strong}"
    );
    // Rows past the prefix are free, but the chunk is one plan: they move a little with it.
    assert!(lmoe_tests::max_abs_diff(&strong[rows * da..], &free[rows * da..]) < 0.01);

    let zero = engine.step_guided(&policy, &guide, &req(3, Some(prefix(0.0)))).expect("beta 0").actions;
    assert_close("beta 0 is the free chunk", &zero, &free, 1e-4);

    match engine.step(&policy, &req(3, Some(prefix(5.0)))) {
        Err(ModelError::Prefix(m)) => assert!(m.contains("differentiable"), "{m}"),
        other => panic!("guidance without the differentiable heads: {:?}", other.map(|o| o.actions.len())),
    }
    match engine.step_guided(&policy, &guide, &req(3, Some(prefix(f32::NAN)))) {
        Err(ModelError::Prefix(m)) => assert!(m.contains("beta"), "{m}"),
        other => panic!("a NaN beta: {:?}", other.map(|o| o.actions.len())),
    }

    // In a batch (Engine::step_batch_guided, what the server runs): the guided request is
    // computed alone through its differentiable heads, the others together, each the chunk
    // its step alone gives; without the differentiable heads the guided request fails alone.
    let items = [
        (&policy, Some(&guide), req(3, None)),
        (&policy, Some(&guide), req(3, Some(prefix(5.0)))),
        (&policy, None, req(11, None)),
    ];
    let out = engine.step_batch_guided(&items);
    assert_eq!(out[0].as_ref().expect("a free request beside a guided one").actions, free);
    assert_eq!(out[1].as_ref().expect("the guided request").actions, guided);
    assert_eq!(out[2].as_ref().expect("a request without guide heads").actions, other);
    let out = engine.step_batch_guided(&[(&policy, None, req(3, Some(prefix(5.0)))), (&policy, None, req(3, None))]);
    assert!(matches!(&out[0], Err(ModelError::Prefix(_))), "guidance without its heads in a batch");
    assert_eq!(out[1].as_ref().expect("a free request beside it").actions, free);
}
