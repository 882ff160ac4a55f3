//! Batched steps: every request of a mixed batch (instructions of different lengths,
//! scenes, proprio, noise seeds, a real-time-chunking prefix, two head sets, several top-1
//! experts) gets the chunk its step alone gives, bit for bit, at any position; a request
//! with bad input fails alone.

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
}
