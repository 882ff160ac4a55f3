//! `lmoe demo`: server, camera and robot as three processes of this binary over shared
//! memory, for a bounded time; prints the robot's latency report and stops all three.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use lmoe_model::ModelSize;
use lmoe_tools::child::Kid;

/// What the demo's robot runs.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum DemoPolicy {
    /// Seeded SYNTHETIC heads (`--size`) on the synthetic camera scene and the simulated
    /// arm: the real model's cost, meaningless actions.
    Synthetic,
    /// The trained simulator policy shipped with lmoe: `lmoe sim run` is camera and robot
    /// of the simulated table, and the report adds the success rate.
    Sim,
}

#[derive(Args, Debug, Clone)]
pub struct Demo {
    /// `synthetic` (the default model's cost) or `sim` (a trained policy in the simulator).
    #[arg(long, value_enum, default_value_t = DemoPolicy::Synthetic)]
    pub policy: DemoPolicy,
    /// With `--policy sim`: episodes per task (six tasks), on evaluation scenes of --seed.
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// With `--policy sim`: the evaluation scenes' and noise seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// default: the SYNTHETIC ViT-B/16 backbone with default heads (seconds per step on a
    /// small CPU); tiny: the SYNTHETIC tiny model (milliseconds per step).
    #[arg(long, default_value_t = ModelSize::Default,
        value_parser = lmoe_tools::flags::one_of(&[ModelSize::Default, ModelSize::Tiny], ModelSize::name))]
    pub size: ModelSize,
    /// How long the robot runs.
    #[arg(long, default_value = "30s", value_parser = crate::args::duration)]
    pub duration: Duration,
    /// The robot's control rate in Hz, or `auto`: the highest rate (at most 50 Hz) whose
    /// chunks outlast a warm-up step timed through the server, so the arm keeps moving on a
    /// slow CPU.
    #[arg(long, default_value = "auto")]
    pub rate_hz: crate::args::Rate,
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Camera source: `synthetic`, an image or a directory of images.
    #[arg(long, default_value = "synthetic")]
    pub source: String,
    /// Namespace of the three processes (default: one of this demo's own).
    #[arg(long)]
    pub namespace: Option<String>,
    /// Checkpoint for the server (default: the embedded SYNTHETIC heads).
    #[arg(long, default_value = "default")]
    pub checkpoint: String,
    /// The server's backbone precision: `f32`, `bf16` or `int8` (opt-in; see `infer
    /// --backbone-precision`).
    #[arg(long, default_value = "f32")]
    pub backbone_precision: lmoe_model::Precision,
    /// The server's heads precision: `f32`, `bf16` or `int8` (opt-in; see `infer
    /// --heads-precision`).
    #[arg(long, default_value = "f32")]
    pub heads_precision: lmoe_model::Precision,
    /// The server's device: `cpu`, `cuda` or `cuda:N` (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// How the robot runs its chunks (`lmoe robot`'s flags).
    #[command(flatten)]
    pub exec: crate::args::ExecArgs,
    /// The robot's report.
    #[command(flatten)]
    pub report: crate::report::ReportArgs,
    /// The server records every OK chunk and its observation into this directory
    /// (`lmoe serve --record`; replay it with `lmoe replay DIR`).
    #[arg(long, value_name = "DIR")]
    pub record: Option<std::path::PathBuf>,
    /// How long to wait for the server to load its models.
    #[arg(long, default_value = "300s", value_parser = crate::args::duration)]
    pub startup_timeout: Duration,
}

pub fn run(a: Demo, stop: Arc<AtomicBool>) -> Result<()> {
    let sim = a.policy == DemoPolicy::Sim;
    let (backbone, checkpoint) = if sim { ("sim", "sim") } else { (a.size.name(), a.checkpoint.as_str()) };
    let exe = std::env::current_exe().context("finding this binary")?;
    let ns = a.namespace.clone().unwrap_or_else(|| format!("demo{}", std::process::id()));
    if sim {
        println!(
            "demo: namespace {ns}; model: the sim policy TRAINED on simulator demonstrations (assets/sim/policy.safetensors) on the SYNTHETIC sim backbone (seeded random CLIP weights, frozen)"
        );
    } else {
        println!(
            "demo: namespace {ns}; model: SYNTHETIC {backbone} (seeded random CLIP backbone and policy heads, not trained weights)"
        );
    }
    let mut serve = child(&exe);
    serve
        .args(["serve", "--namespace", &ns, "--backbone", backbone, "--checkpoint", checkpoint])
        .args(["--backbone-precision", a.backbone_precision.name()])
        .args(["--heads-precision", a.heads_precision.name()])
        .args(["--device", &a.device]);
    if let Some(dir) = &a.record {
        serve.arg("--record").arg(dir);
    }
    let mut server = Kid::new("server", serve.stdout(Stdio::piped()).spawn().context("starting the server")?);
    // Wait for the server's ready line.
    let out = server.child.stdout.take().context("server stdout")?;
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(|l| l.ok()) {
            let ready = line.contains("ready");
            println!("server: {line}");
            if ready {
                let _ = tx.send(());
            }
        }
    });
    let t0 = Instant::now();
    loop {
        if rx.recv_timeout(Duration::from_millis(200)).is_ok() {
            break;
        }
        if let Some(s) = server.child.try_wait()? {
            bail!("the server exited during start-up ({s})");
        }
        if stop.load(Ordering::SeqCst) || t0.elapsed() > a.startup_timeout {
            server.stop(Duration::from_secs(5));
            bail!("the server was not ready within {:?}", a.startup_timeout);
        }
    }
    println!("demo: server ready after {:.1} s", t0.elapsed().as_secs_f64());
    if sim {
        return run_sim(&a, &exe, &ns, server, &stop);
    }
    let mut camera = Kid::new(
        "camera",
        child(&exe)
            .args(["camera", "--namespace", &ns, "--source", &a.source, "--fps", &a.fps.to_string()])
            .spawn()
            .context("starting the camera")?,
    );
    std::thread::sleep(Duration::from_millis(300));
    let mut robot_cmd = child(&exe);
    robot_cmd.args([
        "robot",
        "--namespace",
        &ns,
        "--rate-hz",
        &a.rate_hz.to_string(),
        "--duration",
        &format!("{}s", a.duration.as_secs_f64()),
    ]);
    a.exec.pass_to(&mut robot_cmd);
    a.report.pass_to(&mut robot_cmd);
    let mut robot = Kid::new("robot", robot_cmd.spawn().context("starting the robot")?);
    let robot_ok = finish(&mut robot, &stop)?;
    let camera_ok = camera.stop(Duration::from_secs(5));
    let server_ok = server.stop(Duration::from_secs(15));
    println!(
        "demo: robot {}, camera {}, server {}",
        if robot_ok { "ok" } else { "FAILED" },
        if camera_ok { "stopped cleanly" } else { "FAILED" },
        if server_ok { "stopped cleanly" } else { "FAILED" }
    );
    if !(robot_ok && camera_ok && server_ok) {
        bail!("a demo process failed");
    }
    if !a.report.json {
        println!("{GPU_NOTE}");
    }
    Ok(())
}

/// What a GPU changes, printed under the report: the rate is the CPU's, not the model's.
const GPU_NOTE: &str = "demo: on a GPU (a `--features cuda` build, `--device cuda`) the vision stage, most of a \
default step here, runs many times faster (the paper reports 96 ms a chunk on an RTX 4060 Ti), so `--rate-hz auto` \
picks a higher rate, up to 50 Hz; lmoe's CUDA path has not yet been timed on a GPU.";

/// `--policy sim`: the simulator is camera and robot; then stop the server.
fn run_sim(a: &Demo, exe: &std::path::Path, ns: &str, mut server: Kid, stop: &AtomicBool) -> Result<()> {
    let mut cmd = child(exe);
    cmd.args(["sim", "run", "--namespace", ns, "--episodes", &a.episodes.to_string(), "--seed", &a.seed.to_string()]);
    a.report.pass_to(&mut cmd);
    let mut sim = Kid::new("sim", cmd.spawn().context("starting lmoe sim run")?);
    let sim_ok = finish(&mut sim, stop)?;
    let server_ok = server.stop(Duration::from_secs(15));
    println!(
        "demo: sim run {}, server {}",
        if sim_ok { "ok" } else { "FAILED" },
        if server_ok { "stopped cleanly" } else { "FAILED" }
    );
    if !(sim_ok && server_ok) {
        bail!("a demo process failed");
    }
    Ok(())
}

/// A demo process of this binary. Its log shows warnings and errors only unless `RUST_LOG`
/// says otherwise, so the first screen is the robot's progress and report.
fn child(exe: &std::path::Path) -> Command {
    let mut cmd = Command::new(exe);
    if std::env::var_os("RUST_LOG").is_none() {
        cmd.env("RUST_LOG", "warn");
    }
    cmd
}

/// Wait for the process that ends the demo (robot or simulator), stopping it on Ctrl-C;
/// whether it succeeded.
fn finish(kid: &mut Kid, stop: &AtomicBool) -> Result<bool> {
    loop {
        if let Some(s) = kid.child.try_wait()? {
            return Ok(s.success());
        }
        if stop.load(Ordering::SeqCst) {
            return Ok(kid.stop(Duration::from_secs(15)));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}
