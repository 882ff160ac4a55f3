//! Recording demonstrations and reading them back as `lmoe train` does: the same frames,
//! proprio, actions and instructions, exactly.

use lmoe_data::{FrameImage, Pixels};
use lmoe_sim::{demo_route, demo_scene_seed, expert_episode, Scene, Task};

fn tmpdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("lmoe-sim-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn a_recorded_dataset_reads_back_exactly() {
    let tasks = Task::parse_list("0,5").expect("valid");
    let ds = lmoe_sim::record(&tasks, 2, 7, None, None).expect("records");
    assert_eq!(ds.episodes.len(), 4);
    let dir = tmpdir("record");
    lmoe_data::write(&dir, &ds).expect("writes");
    let back = lmoe_data::read(&dir, None).expect("reads");
    assert_eq!(back.episodes.len(), 4);
    assert_eq!((back.image_hw, back.state_dim, back.action_dim), ((480, 640), 3, 3));
    for (k, (e, task)) in back.episodes.iter().zip([tasks[0], tasks[0], tasks[1], tasks[1]]).enumerate() {
        assert_eq!(e.task, task.instruction());
        let (steps, _) = expert_episode(&Scene::from_seed(demo_scene_seed(7, k as u64)), task, demo_route(7, k as u64));
        assert_eq!(e.frames.len(), steps.len());
        let pixels = back.episode_pixels(k).expect("pixels");
        for ((f, s), p) in e.frames.iter().zip(&steps).zip(pixels) {
            assert_eq!(f.state, s.proprio.to_vec());
            assert_eq!(f.action, s.action.to_vec());
            let Pixels::Png(png) = p else { panic!("PNG frames") };
            assert_eq!(image::load_from_memory(png).expect("decodes").to_rgb8().into_raw(), s.frame().into_raw());
            assert!(matches!(f.image, FrameImage::Png(_)));
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_language_blind_recording_differs_only_in_its_text() {
    let tasks = Task::parse_list("1,2").expect("valid");
    let a = lmoe_sim::record(&tasks, 1, 3, None, None).expect("records");
    let b = lmoe_sim::record(&tasks, 1, 3, Some("do the task"), None).expect("records");
    for (x, y) in a.episodes.iter().zip(&b.episodes) {
        assert_eq!(x.frames, y.frames);
        assert_eq!(y.task, "do the task");
        assert_ne!(x.task, y.task);
    }
}

#[test]
fn extra_reaches_are_the_first_frames_of_demonstrations_on_scenes_of_their_own() {
    let tasks = Task::parse_list("0,3").expect("valid");
    let full = lmoe_sim::record(&tasks, 2, 5, None, None).expect("records");
    let extra = lmoe_sim::record_reaches(&tasks, 3, 5, None, 4, full.episodes.len()).expect("records");
    assert_eq!(extra.len(), 6);
    for (i, e) in extra.iter().enumerate() {
        let k = full.episodes.len() + i;
        assert_eq!(e.index, k, "indices go on from the full demonstrations'");
        assert_eq!(e.task, tasks[i / 3].instruction(), "task by task");
        assert_eq!(e.frames.len(), 4);
        let (steps, _) =
            expert_episode(&Scene::from_seed(demo_scene_seed(5, k as u64)), tasks[i / 3], demo_route(5, k as u64));
        assert!(e.frames.iter().zip(&steps).all(|(f, s)| f.action == s.action.to_vec()), "the expert's first actions");
    }
    let first = |e: &lmoe_data::Episode| e.frames[0].image.clone();
    assert!(extra.iter().all(|x| full.episodes.iter().all(|f| first(f) != first(x))), "no scene repeats");
}
