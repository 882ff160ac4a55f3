//! `lmoe`: the policy server and its tools. Every subcommand reports a failure in one line
//! on stderr and exits with status 1.

mod args;
mod bridge;
mod camera;
mod chaos;
mod commands;
mod control;
mod demo;
mod models;
mod placement;
mod reference;
mod replay;
mod report;
mod robot;
mod server;
mod settings;
mod sim;
mod train;
mod train_check;

use lmoe_tools::heap;

#[global_allocator]
static GLOBAL: heap::Counting = heap::Counting;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

#[derive(Parser)]
#[command(name = "lmoe", version, about = "LCVR + LMoE-DP robot policy: inference tools and server")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a seeded SYNTHETIC CLIP backbone in the Hugging Face layout.
    MakeBackbone(commands::MakeBackbone),
    /// Write a seeded SYNTHETIC policy checkpoint.
    MakeCheckpoint(commands::MakeCheckpoint),
    /// Run one policy step on an image and print the action chunk.
    Infer(commands::Infer),
    /// Print parameter counts of a checkpoint (or the default model).
    Info(commands::Info),
    /// Run the policy server on iceoryx2 shared memory.
    Serve(server::Serve),
    /// Publish camera frames (image, directory or synthetic scene) to a server.
    Camera(camera::Camera),
    /// Run a simulated arm that asks the server for action chunks and reports latency.
    Robot(robot::Robot),
    /// Swap the server's checkpoint without stopping it.
    Swap(control::Swap),
    /// Print the server's live checkpoint, load history and counters.
    Status(control::StatusArgs),
    /// Run server, camera and robot as three processes for a bounded time and report.
    Demo(demo::Demo),
    /// A hostile peer: random actions against a running server, for fuzzing it.
    Chaos(chaos::Chaos),
    /// Train policy heads on demonstrations (LeRobotDataset v3) into servable checkpoints.
    Train(train::Train),
    /// Recompute a `train-golden` file's training step and compare every loss, gradient
    /// and MGDA term with the reference.
    TrainCheck(train_check::TrainCheck),
    /// Join a robot's host and a server's host over Zenoh: run one on each side.
    Bridge(bridge::Bridge),
    /// Re-run the requests of a `serve --record` recording: bit for bit on the checkpoints
    /// that served them, or against another checkpoint (an offline A/B).
    Replay(replay::Replay),
    /// The simulated benchmark: record demonstrations, probe the backbone, evaluate a
    /// policy in closed loop (in process, or through a running server).
    Sim(sim::Sim),
    /// Print a shell completion script, or this command line's Markdown reference.
    Completions(reference::Completions),
}

impl Command {
    /// Commands that print a result and exit (not the long-running services).
    fn prints_and_exits(&self) -> bool {
        matches!(
            self,
            Command::MakeBackbone(_)
                | Command::MakeCheckpoint(_)
                | Command::Infer(_)
                | Command::Info(_)
                | Command::Swap(_)
                | Command::Status(_)
                | Command::Replay(_)
                | Command::TrainCheck(_)
                | Command::Completions(_)
        )
    }
}

/// A flag set by Ctrl-C or SIGTERM; the long-running subcommands stop cleanly on it.
fn stop_flag() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    if let Err(e) = ctrlc::set_handler(move || s.store(true, Ordering::SeqCst)) {
        tracing::warn!(error = %e, "no Ctrl-C handler; stop with SIGKILL");
    }
    stop
}

fn main() {
    heap::tune();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    // iceoryx2 warns on every start that it uses its built-in defaults; only errors matter.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let cli = match parse() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("lmoe: error: {}", one_line(&e));
            std::process::exit(1);
        }
    };
    // A one-shot command whose output goes into a pipe (`lmoe info | head -1`) ends quietly
    // when the reader closes it, as Unix tools do; without this, Rust ignores SIGPIPE and
    // `println!` panics with a backtrace. The services keep ignoring it: a closed log pipe
    // must not kill a server.
    if cli.command.prints_and_exits() {
        // SAFETY: restoring the default disposition of one signal; no handler runs in Rust.
        unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    }
    let r = match cli.command {
        Command::MakeBackbone(a) => commands::make_backbone(a),
        Command::MakeCheckpoint(a) => commands::make_checkpoint(a),
        Command::Infer(a) => commands::infer(a),
        Command::Info(a) => commands::info(a),
        Command::Serve(a) => server::run(a, stop_flag()),
        Command::Camera(a) => camera::run(a, stop_flag()),
        Command::Robot(a) => robot::run(a, stop_flag()),
        Command::Demo(a) => demo::run(a, stop_flag()),
        Command::Swap(a) => control::swap(a),
        Command::Status(a) => control::status(a),
        Command::Chaos(a) => chaos::run(a, stop_flag()),
        Command::Sim(a) => sim::run(a, stop_flag()),
        Command::Replay(a) => replay::run(a),
        Command::Bridge(a) => bridge::run(a, stop_flag()),
        Command::Train(a) => train::train(a, stop_flag()),
        Command::TrainCheck(a) => train_check::train_check(a),
        Command::Completions(a) => {
            reference::run(a, Cli::command());
            Ok(())
        }
    };
    if let Err(e) = r {
        eprintln!("lmoe: error: {}", one_line(&e));
        std::process::exit(1);
    }
}

/// The command line, with a configurable subcommand's `--config` file expanded in front of
/// its flags; there a flag may repeat, and its last value (the command line's) wins.
fn parse() -> anyhow::Result<Cli> {
    let mut cmd = Cli::command();
    let (args, sub) = settings::expand(&cmd, std::env::args_os().collect())?;
    if let Some(sub) = sub {
        cmd = cmd.mut_subcommand(sub, |c| c.args_override_self(true));
    }
    let matches = cmd.try_get_matches_from(args).unwrap_or_else(|e| e.exit());
    Ok(Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit()))
}

/// An error and its causes in one line: `a: b: c`, each cause cut at its first line break
/// (candle appends a backtrace to its errors when `RUST_BACKTRACE` is set).
fn one_line(e: &anyhow::Error) -> String {
    e.chain().map(|c| c.to_string().lines().next().unwrap_or("").trim().to_string()).collect::<Vec<_>>().join(": ")
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// `docs/cli.md` is what the code generates; `LMOE_BLESS=1` rewrites it.
    #[test]
    fn the_committed_cli_reference_is_the_generated_one() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/cli.md");
        let want = super::reference::markdown(&super::Cli::command());
        if std::env::var_os("LMOE_BLESS").is_some() {
            std::fs::write(&path, &want).unwrap();
        }
        let got = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            got == want,
            "docs/cli.md is not the reference the code generates: run `LMOE_BLESS=1 cargo test -p lmoe --bin lmoe cli_reference` \
             (or `lmoe completions markdown > docs/cli.md`)"
        );
    }

    #[test]
    fn every_shell_gets_a_completion_script_naming_the_commands() {
        use clap_complete::Shell;
        for shell in [Shell::Bash, Shell::Zsh, Shell::Fish, Shell::Elvish, Shell::PowerShell] {
            let mut out = Vec::new();
            clap_complete::generate(shell, &mut super::Cli::command(), "lmoe", &mut out);
            let text = String::from_utf8(out).unwrap();
            for name in ["serve", "demo", "robot", "rate-hz"] {
                assert!(text.contains(name), "{shell}: no '{name}'");
            }
        }
    }

    #[test]
    fn errors_print_in_one_line() {
        let e = anyhow::anyhow!("backend failed\n   0: frame\n   1: frame").context("opening CUDA device 0");
        assert_eq!(super::one_line(&e), "opening CUDA device 0: backend failed");
    }
}
