//! Batched steps: every request of a mixed batch (instructions of different lengths,
//! scenes, proprio, noise seeds, a real-time-chunking prefix, two head sets, several top-1
//! experts) gets the chunk its step alone gives, bit for bit, at any position; a request
//! with bad input, or whose compute fails, fails alone.

use std::sync::Arc;

use candle_core::Device;
use lmoe_model::engine::{ImageInput, Noise, StepRequest};
use lmoe_model::{Backbone, Engine, FrameRef, ModelError, ModelSize, Policy, Prefix, StepOutput, Target};
use lmoe_sim::{expert_episode, Scene, Side, Task};

/// One request's owned inputs.
struct Case {
    rgb: Vec<u8>,
    size: (usize, usize),
    instruction: String,
    proprio: Vec<f32>,
    seed: u64,
    prefix: Option<Prefix>,
    heads: usize,
}

impl Case {
    fn request(&self) -> StepRequest<'_> {
        StepRequest {
            image: ImageInput::Frame(FrameRef::rgb(&self.rgb, self.size.0, self.size.1)),
            instruction: &self.instruction,
            proprio: &self.proprio,
            noise: Noise::Seed(self.seed),
            prefix: self.prefix.clone(),
        }
    }
}

fn bits(o: &StepOutput) -> (Vec<u32>, Vec<usize>) {
    (o.actions.iter().map(|v| v.to_bits()).collect(), o.steps.iter().map(|s| s.expert).collect())
}

#[test]
fn every_request_of_a_mixed_batch_gets_its_chunk_alone_bit_for_bit() {
    let bb = Arc::new(Backbone::synthetic(ModelSize::Sim, 0, &Device::Cpu).expect("sim backbone"));
    let file = lmoe_tests::repo_root().join("assets/sim/policy.safetensors");
    let target = || Target::new(&Device::Cpu, lmoe_model::Mode::Kernel);
    let trained = Policy::load(&file, &bb.config.block(), bb.tokenizer.max_tokens(), target()).expect("sim policy");
    // A second head set on the same backbone: seeded heads route to other experts.
    let other = Policy::synthetic(trained.config.clone(), "sim", 9, bb.tokenizer.max_tokens(), target())
        .expect("synthetic heads");
    let heads = [&trained, &other];
    let engine = Engine::new(bb.clone(), 16);
    let (hz, da) = (trained.config.horizon, trained.config.action_dim);
    let cases: Vec<Case> = (0..7)
        .map(|i| {
            let task = Task::all()[i % Task::all().len()];
            let (demo, _) = expert_episode(&Scene::from_seed(20 + i as u64), task, Side::Left);
            let at = &demo[5 + 3 * i];
            let frame = at.frame();
            let prefix = (i == 3).then(|| Prefix {
                actions: demo[5..5 + hz - 4].iter().flat_map(|s| s.action).collect(),
                delay: 2,
                offset: 1,
                ..Prefix::default()
            });
            Case {
                rgb: frame.as_raw().clone(),
                size: (frame.width() as usize, frame.height() as usize),
                // Instructions of different token lengths share a batch.
                instruction: if i == 5 {
                    format!("{} now, carefully and slowly", task.instruction())
                } else {
                    task.instruction()
                },
                proprio: at.proprio.to_vec(),
                seed: 100 + i as u64,
                prefix,
                heads: usize::from(i % 3 == 1),
            }
        })
        .collect();
    assert_eq!(cases[3].prefix.as_ref().map(|p| p.actions.len()), Some((hz - 4) * da));
    let alone: Vec<(Vec<u32>, Vec<usize>)> =
        cases.iter().map(|c| bits(&engine.step(heads[c.heads], &c.request()).expect("alone"))).collect();
    let experts: std::collections::BTreeSet<usize> = alone.iter().flat_map(|(_, e)| e.clone()).collect();
    assert!(experts.len() >= 2, "the batch should route to several experts: {experts:?}");

    // The whole batch, reversed, and a sub-batch at other positions.
    let orders: [Vec<usize>; 3] = [(0..7).collect(), (0..7).rev().collect(), vec![5, 1, 3]];
    for order in orders {
        let items: Vec<(&Policy, StepRequest<'_>)> =
            order.iter().map(|&i| (heads[cases[i].heads], cases[i].request())).collect();
        let out = engine.step_batch(&items);
        assert_eq!(out.len(), order.len());
        for (&i, o) in order.iter().zip(out) {
            let o = o.unwrap_or_else(|e| panic!("request {i} in batch {order:?}: {e}"));
            assert_eq!(bits(&o), alone[i], "request {i} in batch {order:?} differs from its step alone");
        }
    }

    // A request with bad input fails alone; the others are still their chunks alone.
    let nan = vec![f32::NAN; cases[0].proprio.len()];
    let mut items: Vec<(&Policy, StepRequest<'_>)> =
        (0..3).map(|i| (heads[cases[i].heads], cases[i].request())).collect();
    items[1].1.proprio = &nan;
    let out = engine.step_batch(&items);
    assert!(matches!(&out[1], Err(ModelError::Proprio(_))), "NaN proprio: {:?}", out[1].as_ref().err());
    for i in [0, 2] {
        assert_eq!(bits(out[i].as_ref().expect("a good request beside a bad one")), alone[i]);
    }

    // A request that passes every input check but whose compute fails (finite noise so large
    // that the denoiser's sums overflow) fails the batch's pass: each request is then
    // computed alone, and only that one fails.
    let mut items: Vec<(&Policy, StepRequest<'_>)> =
        (0..3).map(|i| (heads[cases[i].heads], cases[i].request())).collect();
    items[2].1.noise = Noise::Given(vec![f32::MAX; hz * da]);
    let out = engine.step_batch(&items);
    assert!(matches!(&out[2], Err(ModelError::NonFinite(_))), "overflowing noise: {:?}", out[2].as_ref().err());
    for i in [0, 1] {
        assert_eq!(bits(out[i].as_ref().expect("a good request beside a failing one")), alone[i]);
    }
}

/// `lmoe serve --max-batch 4`: four robots asking at once are computed together (the
/// batch-size histogram says so), and every chunk equals `lmoe infer` on the same inputs,
/// bit for bit.
#[test]
fn a_batching_server_answers_each_robot_with_the_chunk_infer_computes() {
    use std::time::Duration;

    use lmoe_client::{ActQuery, Peer, PolicyClient};
    use lmoe_tests::metrics::{http, metrics_addr, samples};
    use lmoe_tests::{camera_on, fixture, infer_tiny, tiny_server, unique_namespace, wait_for_server, TempDir};

    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let tmp = TempDir::new("batch-server");
    let ns = unique_namespace("batch");
    let flags = ["--max-batch", "4", "--batch-window", "500ms", "--max-frame-age", "60000ms", "--metrics", "0"];
    let _srv = tiny_server(&ns, &flags, tmp.path());
    let png = fixture("tiny").join("frame.png");
    let _cam = camera_on(&ns, &png, "30", tmp.path());
    wait_for_server(&ns, Duration::from_secs(10));
    let instructions = ["stack the green cube on the blue one", "open the drawer", "push the red block left", "wipe"];
    let proprio = |i: usize| -> Vec<f32> { (0..7).map(|j| 0.1 * (i as f32 + 1.0) - 0.05 * j as f32).collect() };
    let barrier = std::sync::Barrier::new(4);
    let served: Vec<Vec<(u64, Vec<f32>)>> = std::thread::scope(|s| {
        let robots: Vec<_> = (0..4)
            .map(|i| {
                let (ns, barrier) = (&ns, &barrier);
                s.spawn(move || {
                    let peer = Peer::new(ns, &format!("robot{i}")).unwrap();
                    let mut c = PolicyClient::new(&peer).unwrap();
                    (0..2u64)
                        .map(|round| {
                            barrier.wait();
                            let p = proprio(i);
                            let mut q = ActQuery::new(instructions[i], &p);
                            let seed = 10 * i as u64 + round;
                            q.noise_seed = Some(seed);
                            let r = c.request(&q, Duration::from_secs(60)).unwrap();
                            assert_eq!(r.status, lmoe_schema::Status::Ok, "{}", r.chunk.error_text());
                            (seed, r.chunk.action_rows().unwrap().iter().flat_map(|r| r.iter().copied()).collect())
                        })
                        .collect()
                })
            })
            .collect();
        robots.into_iter().map(|r| r.join().expect("robot thread")).collect()
    });
    for (i, chunks) in served.iter().enumerate() {
        let p = proprio(i).iter().map(|v| v.to_string()).collect::<Vec<_>>().join(",");
        for (seed, got) in chunks {
            let want = infer_tiny(None, &png, instructions[i], &p, *seed);
            let want: Vec<u32> = want["actions"]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|r| r.as_array().unwrap().iter().map(|v| (v.as_f64().unwrap() as f32).to_bits()))
                .collect();
            let got: Vec<u32> = got.iter().map(|v| v.to_bits()).collect();
            assert_eq!(got, want, "robot {i}, seed {seed}: the served chunk is not infer's, bit for bit");
        }
    }
    // The batch-size histogram: some batch held more than one request.
    let (code, text) = http(metrics_addr(tmp.path()), "GET", "/metrics");
    assert_eq!(code, 200, "{text}");
    let m = samples(&text);
    let value = |key: &str| -> f64 { *m.get(key).unwrap_or_else(|| panic!("no {key} in:\n{text}")) };
    let (ones, batches, requests) =
        (value("lmoe_batch_size_bucket{le=\"1\"}"), value("lmoe_batch_size_count"), value("lmoe_batch_size_sum"));
    assert_eq!(requests, 8.0, "eight requests in all batches");
    assert!(ones < batches && batches < 8.0, "no batch held several requests: {batches} batches, {ones} of one");
}
