//! `lmoe`: the policy server and its tools. Every subcommand reports a failure in one line
//! on stderr and exits with status 1.

mod commands;
mod models;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use clap::{Parser, Subcommand};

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
}

fn main() {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    let cli = Cli::parse();
    let r = match cli.command {
        Command::MakeBackbone(a) => commands::make_backbone(a),
        Command::MakeCheckpoint(a) => commands::make_checkpoint(a),
        Command::Infer(a) => commands::infer(a),
        Command::Info(a) => commands::info(a),
    };
    if let Err(e) = r {
        eprintln!("lmoe: error: {e:#}");
        std::process::exit(1);
    }
}
