//! The Rust examples of `client/examples` against a real server: the camera driver's frames
//! reach it and the robot loop gets and executes its chunks.

use std::process::Command;
use std::time::Duration;

use lmoe_tests::{tiny_server, unique_namespace, wait_for_frames, Proc, TempDir};

#[test]
fn the_camera_driver_and_robot_loop_examples_work_against_a_server() {
    let examples = lmoe_tools::child::rust_examples().unwrap_or_else(|e| panic!("{e}"));
    let tmp = TempDir::new("examples");
    let ns = unique_namespace("examples");
    let _server = tiny_server(&ns, &[], tmp.path());
    let camera = Command::new(examples.join("camera_driver")).args([&ns, "1500"]).spawn().expect("camera_driver");
    let mut camera = Proc::new("camera_driver", camera);
    wait_for_frames(&ns, Duration::from_secs(30));
    let robot = Command::new(examples.join("robot_loop"))
        .args([&ns, "3"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("robot_loop");
    let out = robot.wait_with_output().expect("robot_loop ran");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "robot_loop failed: {text}");
    let chunks: Vec<&str> = text.lines().filter(|l| l.starts_with("robot_loop: chunk ")).collect();
    assert_eq!(chunks.len(), 3, "{text}");
    assert!(chunks.iter().all(|l| l.contains("arm at [")), "{text}");
    camera.stop(Duration::from_secs(2));
}
