//! lmoe benchmarks. Every figure is a ratio against a baseline measured in the same run,
//! or a percentile with its count; see `lmoe-bench --help`.

// The server's own allocator and its tuning, so in-process model figures are the server's.
use lmoe_tools::heap;
#[global_allocator]
static GLOBAL: heap::Counting = heap::Counting;

mod ab;
mod ablation;
mod all;
mod bridge;
mod chaos;
mod colocate;
mod ffi;
mod fleet;
mod flops;
mod kernels;
mod metaworld;
mod model;
mod openpi;
mod results;
mod rtc;
mod scaling;
mod sim;
mod status;
mod swap;
mod train;
mod transport;
mod util;
mod wait;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "lmoe-bench")]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Every benchmark, written to bench/results/ as Markdown, JSON and SVG plots.
    All(all::AllArgs),
    /// Per-stage latency of one policy step and peak RSS, next to the PyTorch reference.
    Model(model::ModelArgs),
    /// The model benchmark of two builds, alternated, and the ratio of their whole steps.
    Ab(ab::AbArgs),
    /// Each CPU kernel through its layer, against the same layer on candle's ops.
    Kernels(kernels::KernelArgs),
    /// Samples per second of a training step, next to the PyTorch reference's `train-bench`.
    Train(train::TrainArgs),
    /// Frame latency from the C ABI's example camera next to the Rust camera.
    CCamera(ffi::CCameraArgs),
    /// Frame transport: iceoryx2 against a Unix-socket copy and a memcpy.
    Transport(transport::TransportArgs),
    /// Request-response overhead without model compute (robot ledger, tiny model).
    Rr(transport::RrArgs),
    /// CPU use of an idle server.
    Idle(transport::IdleArgs),
    /// Step latency and RSS around live checkpoint swaps.
    Swap(swap::SwapArgs),
    /// `lmoe status` latency while the server computes steps back to back, against idle.
    Status(status::StatusArgs),
    /// The simulated benchmark: train every method, evaluate in closed loop, decide the
    /// paper's four claims.
    Sim(sim::SimArgs),
    /// A tiny server under random hostile peers (`lmoe chaos`) for minutes: it must survive.
    Chaos(chaos::ChaosArgs),
    /// Two `lmoe bridge`s over loopback: frame delivery and request overhead next to the
    /// local iceoryx2 path and a plain TCP copy.
    Bridge(bridge::BridgeArgs),
    /// The transport under each `--wait` mode: frame delivery, request-response overhead and
    /// the CPU of server and robot at 50 Hz.
    Wait(wait::WaitArgs),
    /// The simulated benchmark under an injected inference delay: success and boundary
    /// jumps of unaligned, aligned (each aggregation) and real-time-chunked execution.
    Rtc(rtc::RtcArgs),
    /// Meta-World MT10 through the served processes: record expert demonstrations, train,
    /// serve and evaluate with the Python harness as camera and robot.
    Metaworld(metaworld::MetaworldArgs),
    /// openpi's WebSocket protocol through `lmoe bridge --side openpi`: overhead against
    /// the shared-memory path and a Python websockets server, same run.
    Openpi(openpi::OpenpiArgs),
    /// A robot driver's 1 kHz loop (cyclictest) alone and beside a computing server, under
    /// each placement setting, with what each costs lmoe's step, same run.
    Colocate(colocate::ColocateArgs),
    /// Many robots on one server, computed one request at a time and in batches, same run.
    Fleet(fleet::FleetArgs),
    /// (internal) The receiving side of `transport`.
    #[command(hide = true)]
    Sink(transport::SinkArgs),
}

fn main() {
    heap::tune();
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let cli = Cli::parse();
    let r = match cli.command {
        Cmd::All(a) => all::all(a),
        Cmd::Model(a) => model::model(a).map(|_| ()),
        Cmd::Ab(a) => ab::ab(&a),
        Cmd::Kernels(a) => kernels::kernels(&a).map(|_| ()),
        Cmd::Train(a) => train::train(&a).map(|_| ()),
        Cmd::Transport(a) => transport::frames(&a).map(|_| ()),
        Cmd::CCamera(a) => ffi::c_camera(&a).map(|_| ()),
        Cmd::Rr(a) => transport::rr(&a).map(|_| ()),
        Cmd::Idle(a) => transport::idle(&a).map(|_| ()),
        Cmd::Swap(a) => swap::swap(&a).map(|_| ()),
        Cmd::Fleet(a) => fleet::fleet(&a),
        Cmd::Chaos(a) => chaos::chaos(&a),
        Cmd::Sim(a) => sim::sim(&a),
        Cmd::Status(a) => status::status(&a),
        Cmd::Sink(a) => transport::sink(a),
        Cmd::Wait(a) => wait::wait(&a).map(|_| ()),
        Cmd::Bridge(a) => bridge::bridge(&a).map(|_| ()),
        Cmd::Rtc(a) => rtc::rtc(&a),
        Cmd::Metaworld(a) => metaworld::metaworld(&a),
        Cmd::Openpi(a) => openpi::openpi(&a).map(|_| ()),
        Cmd::Colocate(a) => colocate::colocate(&a).map(|_| ()),
    };
    if let Err(e) = r {
        eprintln!("lmoe-bench: error: {e}");
        std::process::exit(1);
    }
}
