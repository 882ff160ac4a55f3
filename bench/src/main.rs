//! lmoe benchmarks. Every figure is a ratio against a baseline measured in the same run,
//! or a percentile with its count; see `lmoe-bench --help`.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod model;
mod transport;
mod util;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "lmoe-bench")]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Per-stage latency of one policy step and peak RSS, next to the PyTorch reference.
    Model(model::ModelArgs),
    /// Frame transport: iceoryx2 against a Unix-socket copy and a memcpy.
    Transport(transport::TransportArgs),
    /// Request-response overhead without model compute (robot ledger, tiny model).
    Rr(transport::RrArgs),
    /// CPU use of an idle server.
    Idle(transport::IdleArgs),
    /// (internal) The receiving side of `transport`.
    #[command(hide = true)]
    Sink(transport::SinkArgs),
}

fn main() {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let cli = Cli::parse();
    let r = match cli.command {
        Cmd::Model(a) => model::model(a),
        Cmd::Transport(a) => transport::frames(&a).map(|_| ()),
        Cmd::Rr(a) => transport::rr(&a).map(|_| ()),
        Cmd::Idle(a) => transport::idle(&a).map(|_| ()),
        Cmd::Sink(a) => transport::sink(a),
    };
    if let Err(e) = r {
        eprintln!("lmoe-bench: error: {e}");
        std::process::exit(1);
    }
}
