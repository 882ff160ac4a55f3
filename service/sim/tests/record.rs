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
