//! The world's contract: tasks indistinguishable by pixels, an expert that always
//! succeeds along both routes, determinism, and the failure modes a policy can hit.

use lmoe_sim::world::{BlockState, Colour, GAPS, MAX_STEP, WALL_Y};
use lmoe_sim::Bin;
use lmoe_sim::{
    demo_route, demo_scene_seed, eval_scene_seed, expert_episode, render, run_episode, BadAction, Outcome, Scene, Side,
    Task, World,
};

#[test]
fn initial_frames_are_pixel_identical_across_tasks() {
    for k in 0..20 {
        let scene = Scene::from_seed(demo_scene_seed(3, k));
        let frames: Vec<_> = Task::all().into_iter().map(|t| render(&World::new(&scene, t)).into_raw()).collect();
        assert!(frames.windows(2).all(|w| w[0] == w[1]), "scene {k}: a task changes the first frame");
        let proprio: Vec<_> = Task::all().into_iter().map(|t| World::new(&scene, t).proprio()).collect();
        assert!(proprio.windows(2).all(|w| w[0] == w[1]));
    }
    assert_eq!(Task::all().len(), 6);
    assert!(Task::all().iter().enumerate().all(|(i, t)| t.index() == i), "a task's index is its place in all()");
    assert!(Colour::ALL.iter().enumerate().all(|(i, c)| c.index() == i));
}

#[test]
fn each_bin_shows_its_name_on_a_tag_and_every_rim_is_brown() {
    use lmoe_sim::render::{tag_rect, tag_rgb, BIN_RIM};
    let img = render(&World::new(&Scene::from_seed(demo_scene_seed(0, 0)), Task::all()[0]));
    let px = |x: f64, y: f64| img.get_pixel((x * 640.0) as u32, (y * 640.0) as u32).0;
    for bin in Bin::ALL {
        let (x0, y0, x1, y1) = tag_rect(bin);
        assert_eq!(px(0.5 * (x0 + x1), 0.5 * (y0 + y1)), tag_rgb(bin), "{bin:?}: its tag");
        let (x0, y0, _, y1) = bin.rect();
        assert_eq!(px(x0 + 0.006, 0.5 * (y0 + y1)), BIN_RIM, "{bin:?}: its rim");
    }
    let mut tags: Vec<_> = Bin::ALL.iter().map(|&b| tag_rgb(b)).collect();
    tags.sort();
    tags.dedup();
    assert_eq!(tags.len(), 6, "six tags, six colours");
}

#[test]
fn the_expert_succeeds_on_100_seeds_for_every_task_and_both_routes() {
    for k in 0..100 {
        let scene = Scene::from_seed(eval_scene_seed(11, k));
        for task in Task::all() {
            for route in [Side::Left, Side::Right] {
                let (steps, o) = expert_episode(&scene, task, route);
                assert_eq!(o, Outcome::Success, "scene {k}, {task:?}, route {route:?}");
                assert!(steps.len() < lmoe_sim::world::MAX_TICKS);
                for w in steps.windows(2) {
                    let (a, b) = (w[0].proprio, w[1].proprio);
                    assert!(((a[0] - b[0]).hypot(a[1] - b[1]) as f64) <= MAX_STEP + 1e-6, "speed limit");
                }
            }
        }
    }
}

#[test]
fn demonstrations_take_both_routes_and_the_routes_differ() {
    let left = (0..200).filter(|&k| demo_route(5, k) == Side::Left).count();
    assert!((70..=130).contains(&left), "left in {left} of 200");
    let scene = Scene::from_seed(demo_scene_seed(5, 0));
    let task = Task::all()[0];
    let (l, _) = expert_episode(&scene, task, Side::Left);
    let (r, _) = expert_episode(&scene, task, Side::Right);
    let crossing_x = |s: &[lmoe_sim::DemoStep]| {
        s.iter().find(|d| (d.proprio[1] as f64) < WALL_Y.0).map(|d| d.proprio[0] as f64).expect("crosses the wall")
    };
    assert!(crossing_x(&l) > GAPS[0].0 && crossing_x(&l) < GAPS[0].1);
    assert!(crossing_x(&r) > GAPS[1].0 && crossing_x(&r) < GAPS[1].1);
}

#[test]
fn same_seed_same_episode_and_scene_streams_are_disjoint() {
    let run = |k| {
        let scene = Scene::from_seed(demo_scene_seed(9, k));
        let (steps, o) = expert_episode(&scene, Task::all()[3], demo_route(9, k));
        (o, steps.iter().map(|s| (s.frame().into_raw(), s.action)).collect::<Vec<_>>())
    };
    assert_eq!(run(4), run(4));
    assert_ne!(run(4).1[0].0, run(5).1[0].0, "different seeds give different scenes");
    let demo: std::collections::HashSet<u64> = (0..5000).map(|k| demo_scene_seed(1, k)).collect();
    assert!((0..5000).all(|k| !demo.contains(&eval_scene_seed(1, k))));
}

#[test]
fn the_wall_stops_a_gripper_that_drives_into_it() {
    let scene = Scene::from_seed(1);
    let mut w = World::new(&scene, Task::all()[0]);
    w.gripper = (0.5, 0.5);
    let mut out = None;
    for _ in 0..20 {
        out = w.step(&[0.5, 0.0, 0.0]).expect("finite");
        if out.is_some() {
            break;
        }
    }
    assert_eq!(out, Some(Outcome::Collision));
    assert!(w.gripper.1 > WALL_Y.0, "stopped at the wall, not through it");
    // An ended world ignores further actions.
    assert_eq!(w.step(&[0.1, 0.1, 1.0]), Ok(Some(Outcome::Collision)));
}

#[test]
fn a_wrong_block_or_bin_fails_and_a_timeout_ends_the_episode() {
    let scene = Scene::from_seed(demo_scene_seed(2, 0));
    let task = Task { bin: Bin::Yellow };
    // The expert of another task, judged by this one.
    let (steps, _) = expert_episode(&scene, Task { bin: Bin::Pink }, Side::Left);
    let mut w = World::new(&scene, task);
    let last = steps.iter().map(|s| w.step(&s.action).expect("finite")).last().flatten();
    assert_eq!(last, Some(Outcome::WrongPlacement));
    assert!(matches!(w.blocks[0], BlockState::InBin(Bin::Pink, ..)));
    let mut w = World::new(&scene, task);
    let p = w.proprio();
    let o = (0..200).find_map(|_| w.step(&p).expect("finite"));
    assert_eq!(o, Some(Outcome::Timeout));
}

#[test]
fn bad_actions_are_refused_not_executed() {
    let scene = Scene::from_seed(0);
    let mut w = World::new(&scene, Task::all()[0]);
    assert!(w.step(&[f32::NAN, 0.0, 0.0]).is_err());
    assert!(w.step(&[0.1, 0.2]).is_err());
    assert_eq!(w.tick, 0, "a refused action is not a tick");
    // A chunk of the wrong width is refused by the episode loop.
    #[derive(Debug)]
    struct E;
    impl From<BadAction> for E {
        fn from(_: BadAction) -> Self {
            E
        }
    }
    let r = run_episode(&scene, Task::all()[0], 8, false, |_, _, _| Ok::<_, E>(vec![0.5; 4]));
    assert!(r.is_err());
}

#[test]
fn the_expert_replayed_as_chunks_through_the_episode_loop_succeeds() {
    let scene = Scene::from_seed(eval_scene_seed(4, 2));
    let task = Task::all()[4];
    let (steps, _) = expert_episode(&scene, task, Side::Right);
    #[derive(Debug)]
    struct E;
    impl From<BadAction> for E {
        fn from(_: BadAction) -> Self {
            E
        }
    }
    let r = run_episode(&scene, task, 8, true, |_, _, i| {
        Ok::<_, E>(steps.iter().skip(i * 8).take(16).flat_map(|s| s.action).collect())
    })
    .expect("runs");
    assert!(r.success, "{r:?}");
    assert_eq!(r.ticks + 1, steps.len());
    assert_eq!(r.chunks, steps.len().div_ceil(8));
    assert_eq!(r.path.len(), steps.len() + 1);
    assert!(r.path.iter().zip(&steps).all(|(p, s)| *p == s.proprio), "the kept path is the expert's");
}

#[test]
fn the_arms_own_forecast_is_where_the_world_takes_the_gripper() {
    use lmoe_sim::world::forecast_proprio;
    let scene = Scene::from_seed(demo_scene_seed(1, 4));
    let (steps, outcome) = expert_episode(&scene, Task::all()[3], Side::Left);
    assert_eq!(outcome, Outcome::Success);
    for (i, s) in steps.iter().enumerate().step_by(5) {
        for k in [1usize, 4, 8] {
            let ahead: Vec<&[f32]> = steps[i..].iter().take(k).map(|s| &s.action[..]).collect();
            let Some(after) = steps.get(i + ahead.len()) else { continue };
            assert_eq!(forecast_proprio(s.proprio, &ahead), after.proprio, "step {i}, {k} ahead");
        }
    }
    // Targets beyond the table and a long way off: clamped, and at most MAX_STEP a tick.
    let f = forecast_proprio([0.5, 0.5, 0.0], &[&[9.0, 0.5, 1.0][..], &[9.0, 0.5, 0.0][..]]);
    assert!((f[0] - (0.5 + 2.0 * MAX_STEP) as f32).abs() < 1e-6 && f[1] == 0.5 && f[2] == 0.0, "{f:?}");
}
