//! The trainer against the reference (`lmoe_reference.py train-golden`, float64): every loss
//! part, every gradient, the active set, the MGDA Gram matrix, weights, minimum and update,
//! on the tiny config (three experts, batch 4) and on a five-expert alt config (batch 8,
//! where the top-2 sets vary across the batch); and the trainer's own behaviour: training
//! forward equals inference forward, a tiny overfit, resume equals an uninterrupted run,
//! and an exported checkpoint that `lmoe infer` serves.

use std::sync::Arc;

use candle_core::{Device, Tensor};
use lmoe_model::rng::SeededRng;
use lmoe_model::train::check::{check, Golden};
use lmoe_model::train::model::sample_terms;
use lmoe_model::train::{init_model, Item, ModulationKind, OptimConfig, Sample, TrainModel, TrainOptions, Trainer};
use lmoe_model::{Backbone, Engine, FrameRef, ImageInput, Noise, Policy, PolicyConfig, StepRequest};
use lmoe_tests::golden::decode_png;
use lmoe_tests::{backbone_dir, fixture, run_lmoe, TempDir};

/// f32 arithmetic against a float64 reference: the losses sum about 10^2 terms of order
/// one and the gradients flow back through ~10 layers, so f32's 6e-8 unit roundoff grows to
/// about 1e-6..1e-5 of a tensor's scale; 1e-4 leaves a margin while still catching any
/// wrong term (a missing factor or sign moves a tensor by order one).
const TOLERANCE: f64 = 1e-4;

fn check_fixture(dir: &str, policy: &str, golden: &str) {
    let dev = Device::Cpu;
    let model = TrainModel::from_file(&fixture(dir).join(policy), &dev, 77).expect("load the checkpoint trainable");
    let golden = Golden::read(&fixture(dir).join(golden)).expect("read the golden");
    let report = check(&model, &golden, &dev).expect("recompute the golden step");
    for g in &report.groups {
        eprintln!("{dir}: {:<24} {:>4} tensors, worst {:.3e} ({})", g.group, g.tensors, g.rel_err, g.worst);
    }
    assert!(
        report.active_equal,
        "active sets differ: ours {:?}, reference {:?}",
        report.active, report.reference_active
    );
    let groups: Vec<&str> = report.groups.iter().map(|g| g.group.as_str()).collect();
    for want in
        ["loss", "loss.per_expert", "grad", "mgda.gram", "mgda.alpha", "mgda.min_norm_sq", "mgda.update", "metric"]
    {
        assert!(groups.contains(&want), "group {want} was not compared");
    }
    let n_grads = report.groups.iter().find(|g| g.group == "grad").map(|g| g.tensors).unwrap_or(0);
    assert_eq!(n_grads, model.params.len(), "every trainable tensor's gradient is compared");
    for g in &report.groups {
        assert!(g.rel_err <= TOLERANCE, "{dir}: {} off by {:.3e} of its scale in {}", g.group, g.rel_err, g.worst);
    }
}

#[test]
fn tiny_training_step_matches_the_reference() {
    check_fixture("tiny", "policy.safetensors", "train-golden.safetensors");
}

#[test]
fn five_expert_training_step_matches_the_reference() {
    let golden = Golden::read(&fixture("alt").join("train-golden-5.safetensors")).unwrap();
    // The fixture is worth its bytes only if the top-2 sets differ across its batch.
    let active = &golden.tensors["mgda.active"].1;
    assert!(active.len() > 2, "the five-expert fixture's batch routes to {active:?} only");
    check_fixture("alt", "policy-5.safetensors", "train-golden-5.safetensors");
}

/// `n` items for config `c`: random frozen features, and per item a distinct straight-line
/// action chunk from its proprio (so the chunks are learnable from the conditioning).
fn items(c: &PolicyConfig, n: usize, seed: u64) -> Vec<Item> {
    let dev = Device::Cpu;
    let mut rng = SeededRng::new(seed);
    let (l, da, dp) = (c.horizon, c.action_dim, c.proprio_dim);
    (0..n)
        .map(|_| {
            let vh = Tensor::from_vec(
                rng.normals(10 * c.tokens_per_view() * c.backbone.vision_hidden),
                (10, c.tokens_per_view(), c.backbone.vision_hidden),
                &dev,
            )
            .unwrap();
            let th =
                Tensor::from_vec(rng.normals(5 * c.backbone.text_hidden), (5, c.backbone.text_hidden), &dev).unwrap();
            let proprio: Vec<f32> = (0..dp).map(|_| rng.uniform() as f32 * 2.0 - 1.0).collect();
            let slope: Vec<f32> = (0..da).map(|_| rng.normal() * 0.1).collect();
            let actions = (0..l)
                .flat_map(|t| (0..da).map(|d| proprio[d % dp] + slope[d] * t as f32).collect::<Vec<_>>())
                .collect();
            Item { vision_hidden: vh, text_hidden: th, proprio, actions }
        })
        .collect()
}

/// The tiny heads on 64-pixel views (17 tokens each) keep the loop quick.
fn small_config() -> PolicyConfig {
    let mut c = PolicyConfig::tiny();
    c.backbone.image_size = 64;
    c
}

fn options(steps: usize, modulation: ModulationKind) -> TrainOptions {
    let optim = OptimConfig {
        lr: 3e-3,
        warmup: 5,
        total_steps: steps,
        weight_decay: 1e-4,
        ema_decay: 0.99,
        ..Default::default()
    };
    TrainOptions { batch: 8, alpha: 0.01, beta: 0.01, modulation, seed: 11, optim }
}

/// The training forward (differentiable mode, trainable variables) routes and scores a
/// sample as the inference build of the same checkpoint (kernel mode) does.
#[test]
fn training_forward_equals_inference_forward() {
    let dev = Device::Cpu;
    let path = fixture("tiny").join("policy.safetensors");
    let model = TrainModel::from_file(&path, &dev, 77).unwrap();
    let c = model.config.clone();
    let policy = Policy::load(&path, &c.backbone, 77, &dev).unwrap();
    let mut rng = SeededRng::new(2);
    for (n, it) in items(&c, 3, 4).into_iter().enumerate() {
        let s = Sample {
            vision_hidden: it.vision_hidden,
            text_hidden: it.text_hidden,
            proprio: it.proprio,
            actions: it.actions,
            k: 10 + 30 * n,
            eps: rng.normals(c.horizon * c.action_dim),
        };
        let train = model.sample_terms(&s).unwrap();
        let infer = sample_terms(&policy.heads, &c, policy.ddim.alphas_cumprod(), &s).unwrap();
        let (a, b) = (train.gate.to_vec1::<f32>().unwrap(), infer.gate.to_vec1::<f32>().unwrap());
        let gate_diff = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
        assert!(gate_diff < 1e-6, "sample {n}: gates differ by {gate_diff}");
        assert_eq!(train.top, infer.top, "sample {n}: top-2 sets");
        for i in &train.top {
            let (x, y) = (train.log_p[i].to_scalar::<f32>().unwrap(), infer.log_p[i].to_scalar::<f32>().unwrap());
            assert!((x - y).abs() <= 1e-5 * y.abs().max(1.0), "sample {n} expert {i}: log p {x} vs {y}");
        }
    }
}

/// Eight samples, seeded: the held-out-style NLL on fixed noise falls by at least half,
/// with and without MGDA, and every step's losses are finite.
#[test]
fn tiny_policy_overfits_eight_samples() {
    let dev = Device::Cpu;
    let c = small_config();
    let data = items(&c, 8, 1);
    for m in [ModulationKind::None, ModulationKind::Mgda, ModulationKind::Famo] {
        let steps = 200;
        let model = init_model(&c, 3, &data, &dev, 77).unwrap();
        let mut t = Trainer::new(model, options(steps, m)).unwrap();
        let before = t.mix_nll(&data, 99).unwrap();
        for _ in 0..steps {
            let log = t.step(&data).unwrap();
            assert!(log.loss_total.is_finite() && log.optim.grad_norm.is_finite());
            assert_eq!(log.min_norm_sq.is_some(), m == ModulationKind::Mgda);
            assert_eq!(log.famo_weights.is_some(), m == ModulationKind::Famo);
        }
        let after = t.mix_nll(&data, 99).unwrap();
        eprintln!("{m:?}: L_mix {before:.3} -> {after:.3}");
        assert!(before > 0.0 && after <= before / 2.0, "{m:?}: L_mix {before} -> {after}");
        if let Some(f) = &t.famo {
            assert!(f.logits.iter().any(|x| x.abs() > 1e-6), "FAMO's task logits moved: {:?}", f.logits);
        }
    }
}

fn flat(ts: &[Tensor]) -> Vec<f32> {
    ts.iter().flat_map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect()
}

/// Six steps straight, and three steps, a save, a resume from the file and three more,
/// give the same parameters, moments and EMA, bit for bit.
#[test]
fn resume_continues_the_run_exactly() {
    let dev = Device::Cpu;
    let c = small_config();
    let data = items(&c, 6, 2);
    let tmp = TempDir::new("train-resume");
    let state = tmp.path().join("state.safetensors");
    let run = |t: &mut Trainer, n: usize| -> Vec<f64> { (0..n).map(|_| t.step(&data).unwrap().loss_total).collect() };
    for m in [ModulationKind::Mgda, ModulationKind::Famo] {
        let mut straight = Trainer::new(init_model(&c, 5, &data, &dev, 77).unwrap(), options(6, m)).unwrap();
        let losses_a = run(&mut straight, 6);
        let mut first = Trainer::new(init_model(&c, 5, &data, &dev, 77).unwrap(), options(6, m)).unwrap();
        let mut losses_b = run(&mut first, 3);
        first.save_state(&state).unwrap();
        drop(first);
        let mut resumed = Trainer::resume(&state, &dev, 77, None).unwrap();
        assert_eq!(resumed.steps_done(), 3);
        losses_b.extend(run(&mut resumed, 3));
        assert_eq!(losses_a, losses_b, "{m:?}: per-step losses");
        assert_eq!(
            flat(&straight.model.values().unwrap()),
            flat(&resumed.model.values().unwrap()),
            "{m:?}: parameters"
        );
        assert_eq!(flat(&straight.opt.m), flat(&resumed.opt.m), "{m:?}: first moments");
        assert_eq!(flat(&straight.opt.v), flat(&resumed.opt.v), "{m:?}: second moments");
        assert_eq!(flat(&straight.ema.values), flat(&resumed.ema.values), "{m:?}: EMA");
        assert_eq!(straight.famo, resumed.famo, "{m:?}: FAMO's logits and moments");
    }
    // A state file is not a checkpoint, and a checkpoint is not a state file.
    let e = Trainer::resume(&fixture("tiny").join("policy.safetensors"), &dev, 77, None).err().unwrap().to_string();
    assert!(e.contains("lmoe.train_state"), "{e}");
}

/// Train a few steps on the tiny config, export the EMA weights, and `lmoe infer` on that
/// file gives the chunk the trainer's own weights sample (same image, instruction, proprio
/// and noise seed) through the engine.
#[test]
fn exported_checkpoint_serves_the_trainers_actions() {
    let dev = Device::Cpu;
    let tmp = TempDir::new("train-export");
    let bb_dir = backbone_dir("tiny", tmp.path());
    let bb = Arc::new(Backbone::load(bb_dir.to_str().unwrap(), &dev).unwrap());
    let c = PolicyConfig::tiny();
    let data = items(&c, 4, 3);
    let mut t = Trainer::new(init_model(&c, 7, &data, &dev, 77).unwrap(), options(4, ModulationKind::Mgda)).unwrap();
    for _ in 0..4 {
        t.step(&data).unwrap();
    }
    let out = tmp.path().join("trained.safetensors");
    t.export(&out, "test export", "tiny fixture CLIP").unwrap();
    let own = t
        .model
        .policy(
            Some(&t.ema.values),
            t.steps_done(),
            77,
            lmoe_model::Target::new(&dev, lmoe_model::Mode::Differentiable),
        )
        .unwrap();
    let (rgb, w, h) = decode_png("tiny");
    let proprio = [0.1f32, -0.2, 0.3, -0.4, 0.0, -0.5, 0.05];
    let engine = Engine::new(bb, 2);
    let req = StepRequest {
        image: ImageInput::Frame(FrameRef::rgb(&rgb, w, h)),
        instruction: "stack the cups",
        proprio: &proprio,
        noise: Noise::Seed(9),
        prefix: None,
    };
    let ours = engine.step(&own, &req).unwrap();
    let ptxt = proprio.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(",");
    let image = fixture("tiny").join("frame.png");
    let args = [
        "infer",
        "--backbone",
        bb_dir.to_str().unwrap(),
        "--checkpoint",
        out.to_str().unwrap(),
        "--image",
        image.to_str().unwrap(),
        "--instruction",
        "stack the cups",
        &format!("--proprio={ptxt}"),
        "--noise-seed",
        "9",
        "--json",
    ];
    let (ok, stdout, err) = run_lmoe(&args, &[]);
    assert!(ok, "lmoe infer on the export: {err}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    let served: Vec<f64> = v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
        .collect();
    assert_eq!(served.len(), ours.actions.len());
    let nz = &own.heads.normalizer;
    let range = nz.action_max.iter().zip(&nz.action_min).map(|(a, b)| a - b).fold(0.0, f32::max) as f64;
    let diff = served.iter().zip(&ours.actions).map(|(a, b)| (a - *b as f64).abs()).fold(0.0, f64::max);
    assert!(diff <= 1e-4 * range, "served and trainer actions differ by {diff} (action range {range})");
}

/// `lmoe train-check` passes on the committed golden, fails (status 1, one line) under an
/// impossible tolerance, and refuses a checkpoint that is not the golden's.
#[test]
fn train_check_cli_reports_and_gates() {
    let tmp = TempDir::new("train-check");
    let bb = backbone_dir("tiny", tmp.path());
    let golden = fixture("tiny").join("train-golden.safetensors");
    let ck = fixture("tiny").join("policy.safetensors");
    let base = ["train-check", "--backbone", bb.to_str().unwrap(), "--golden", golden.to_str().unwrap()];
    let with = |extra: &[&str]| {
        let mut a = base.to_vec();
        a.extend_from_slice(extra);
        run_lmoe(&a, &[])
    };
    let (ok, out, err) = with(&["--checkpoint", ck.to_str().unwrap()]);
    assert!(ok, "train-check failed: {err}");
    assert!(out.contains("mgda.update") && out.contains("grad") && err.contains("train-check passed"), "{out}\n{err}");
    let (ok, out, _) = with(&["--checkpoint", ck.to_str().unwrap(), "--json"]);
    assert!(ok);
    let v: serde_json::Value = serde_json::from_str(&out).expect("--json prints one object");
    assert_eq!(v["active_equal"], true);
    let (ok, _, err) = with(&["--checkpoint", ck.to_str().unwrap(), "--tolerance", "1e-12"]);
    assert!(!ok && err.trim().lines().count() == 1 && err.contains("train-check failed"), "{err}");
    // Another checkpoint of the same config computes a different step: the check says so.
    let other = tmp.path().join("other.safetensors");
    let (ok, _, e) =
        run_lmoe(&["make-checkpoint", "--config", "tiny", "--seed", "9", "--out", other.to_str().unwrap()], &[]);
    assert!(ok, "{e}");
    let (ok, _, err) = with(&["--checkpoint", other.to_str().unwrap()]);
    assert!(!ok && err.contains("train-check failed"), "{err}");
    // A checkpoint for another backbone is refused by name.
    let alt = fixture("alt").join("policy.safetensors");
    let (ok, _, err) = with(&["--checkpoint", alt.to_str().unwrap()]);
    assert!(!ok && err.contains("vision_hidden"), "{err}");
}

/// Under FAMO the shared parameters step along `sum_i c_i grad L_i` with FAMO's
/// coefficients, and the experts along the plain gradient of `L`.
#[test]
fn famo_update_is_the_coefficient_weighted_expert_gradients() {
    use lmoe_model::train::famo::{likelihood_floor, Famo};
    use lmoe_model::train::Modulation;
    let dev = Device::Cpu;
    let c = small_config();
    let data = items(&c, 6, 8);
    let model = init_model(&c, 2, &data, &dev, 77).unwrap();
    let mut rng = SeededRng::new(4);
    let batch: Vec<Sample> = data.iter().map(|it| it.noised(&c, &mut rng)).collect();
    let mut famo = Famo::new(c.moe.experts, likelihood_floor(&c));
    famo.logits = vec![0.4, -0.3, 0.1];
    let g = model.step_grads(&batch, 0.01, 0.01, Modulation::Famo(&famo)).unwrap();
    let terms = g.famo.as_ref().expect("FAMO terms");
    let l = model.losses(&batch, 0.01, 0.01).unwrap();
    assert_eq!(l.active, terms.active);
    let per: Vec<_> = l.active.iter().map(|i| l.per_expert[i].backward().unwrap()).collect();
    let mut checked = 0;
    for (k, p) in model.params.iter().enumerate() {
        let got = g.update[k].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let want: Vec<f32> = if p.shared {
            let mut w = vec![0f32; got.len()];
            for (store, coef) in per.iter().zip(&terms.coefficients) {
                if let Some(gi) = store.get(p.var.as_tensor()) {
                    for (a, b) in w.iter_mut().zip(gi.flatten_all().unwrap().to_vec1::<f32>().unwrap()) {
                        *a += *coef as f32 * b;
                    }
                }
            }
            w
        } else {
            g.plain[k].flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        let scale = want.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-12);
        let diff = got.iter().zip(&want).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(diff <= 1e-4 * scale, "{}: FAMO update off by {diff} (scale {scale})", p.name);
        checked += 1;
    }
    assert_eq!(checked, model.params.len());
    let s: f64 = terms.coefficients.iter().sum();
    assert!((s - 1.0).abs() < 1e-9 && terms.coefficients.iter().all(|&x| x > 0.0));
}
