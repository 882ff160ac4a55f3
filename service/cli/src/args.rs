//! Flags that several subcommands share, declared once and flattened into each.

use std::sync::Arc;

use anyhow::{Context, Result};
use clap::Args;
use lmoe_model::{Backbone, Policy};

use crate::models;

/// `--namespace`: which services a process serves or uses.
#[derive(Args, Debug, Clone)]
pub struct NamespaceArgs {
    /// Namespace of the services (several robots can share a machine with different ones).
    #[arg(long, default_value = lmoe_schema::DEFAULT_NAMESPACE)]
    pub namespace: String,
}

/// `--wait` and `--pin-cpu`: how a process waits for its next message, and on which core.
#[derive(Args, Debug, Clone)]
pub struct WaitArgs {
    /// How to wait for messages: `sleep` (until woken by an event; no CPU while idle, pays the
    /// OS wake-up), `spin` (poll without sleeping; one core busy), or `hybrid[:BUDGETus]`
    /// (sleep until a message is due, spin BUDGET either side of that moment; 500us
    /// by default).
    #[arg(long, default_value = "sleep")]
    pub wait: lmoe_client::WaitMode,
    /// Pin the waiting thread to this CPU (a spinning waiter should own its core).
    #[arg(long, value_name = "CPU")]
    pub pin_cpu: Option<usize>,
}

impl WaitArgs {
    /// Pin the calling thread when asked; say the mode in the log.
    pub fn apply(&self, who: &str) -> Result<()> {
        if let Some(cpu) = self.pin_cpu {
            lmoe_client::wait::pin_current_thread(cpu)
                .with_context(|| format!("--pin-cpu {cpu}: pinning the {who} thread"))?;
        }
        tracing::info!(wait = %self.wait, pin_cpu = ?self.pin_cpu, "{who} waiting");
        Ok(())
    }
}

/// `serve`'s placement: where and at which priority the inference and control threads run,
/// so that a robot driver on the same machine keeps its timing (docs/operations.md, "Running
/// beside a driver").
#[derive(Args, Debug, Clone)]
pub struct PlacementArgs {
    /// CPUs of the inference thread and its compute workers (the model's matrix products),
    /// e.g. `1` or `2-7`; default: any CPU of the process.
    #[arg(long, value_name = "LIST")]
    pub compute_cpus: Option<crate::placement::CpuList>,
    /// Scheduling of the inference thread and its workers: `normal`, `nice:N` (-20..19;
    /// below 0 needs CAP_SYS_NICE), `batch` (SCHED_BATCH) or `idle` (SCHED_IDLE: only CPU
    /// time nothing else wants).
    #[arg(long, default_value = "normal", value_name = "POLICY")]
    pub compute_priority: crate::placement::Priority,
    /// CPUs of the control thread (the WaitSet loop: admission, responses, swaps).
    #[arg(long, value_name = "LIST")]
    pub control_cpus: Option<crate::placement::CpuList>,
    /// Run the control thread SCHED_FIFO at this priority (1-99; needs CAP_SYS_NICE or
    /// RLIMIT_RTPRIO), so answers and frames are taken on time while the model computes.
    #[arg(long, value_name = "N")]
    pub control_rt_priority: Option<i32>,
}

impl PlacementArgs {
    /// Refuse CPUs outside the process's cpuset, and placements this process may not take
    /// (a missing capability or rlimit), before anything is loaded.
    pub fn check(&self, allowed: &crate::placement::CpuList) -> Result<()> {
        // Each placement tried on a thread of its own, which then ends: the cpuset, the
        // priority range and the permissions are refused there, with the flag named.
        let (me, allowed) = (self.clone(), allowed.clone());
        let tried = std::thread::spawn(move || me.enter_compute(&allowed).and_then(|()| me.enter_control(&allowed)));
        tried.join().map_err(|_| anyhow::anyhow!("the placement check panicked"))?
    }

    /// Give the calling thread the compute placement (`--compute-cpus`, `--compute-priority`).
    pub fn enter_compute(&self, allowed: &crate::placement::CpuList) -> Result<()> {
        self.place_compute(0, allowed)
    }

    /// Give thread `tid` of this process (0: the calling one) the compute placement.
    pub fn place_compute(&self, tid: libc::pid_t, allowed: &crate::placement::CpuList) -> Result<()> {
        if let Some(c) = &self.compute_cpus {
            crate::placement::set_affinity_of(tid, c, allowed, "--compute-cpus")?;
        }
        crate::placement::set_priority_of(tid, self.compute_priority, "--compute-priority")
    }

    /// Give the calling thread the control placement (`--control-cpus`,
    /// `--control-rt-priority`).
    pub fn enter_control(&self, allowed: &crate::placement::CpuList) -> Result<()> {
        if let Some(c) = &self.control_cpus {
            crate::placement::set_affinity(c, allowed, "--control-cpus")?;
        }
        if let Some(p) = self.control_rt_priority {
            crate::placement::set_fifo(p, "--control-rt-priority")?;
        }
        Ok(())
    }
}

/// `--rt-priority` of `robot` and `camera`: the loop at SCHED_FIFO, its memory locked.
#[derive(Args, Debug, Clone)]
pub struct RtArgs {
    /// Run this process SCHED_FIFO at this priority (1-99) with its memory locked
    /// (mlockall); needs CAP_SYS_NICE or RLIMIT_RTPRIO, and CAP_IPC_LOCK or RLIMIT_MEMLOCK.
    #[arg(long, value_name = "N")]
    pub rt_priority: Option<i32>,
}

impl RtArgs {
    /// Apply to the calling thread (and so to threads it starts later).
    pub fn apply(&self, who: &str) -> Result<()> {
        if let Some(p) = self.rt_priority {
            crate::placement::set_fifo(p, "--rt-priority")?;
            crate::placement::lock_memory("--rt-priority")?;
            tracing::info!(priority = p, "{who}: SCHED_FIFO, memory locked");
        }
        Ok(())
    }
}

/// `--no-align` and `--aggregate`: how a robot runs the chunks it receives.
#[derive(Args, Debug, Clone)]
pub struct ExecArgs {
    /// Start every chunk at its row 0 when it arrives, however many ticks inference took
    /// (kept for comparison). By default a chunk starts at
    /// row d, d the ticks consumed since its observation, and one that arrives after its last
    /// row is dropped.
    #[arg(long)]
    pub no_align: bool,
    /// How a new chunk joins the old chunk's rows meant for the same ticks: `latest`
    /// (replace), `average`, `conservative` (0.3 new, 0.7 old) or `weighted:W` (W new).
    #[arg(long, default_value = "latest")]
    pub aggregate: lmoe_client::exec::Aggregate,
}

impl ExecArgs {
    /// The same flags, for a `lmoe robot` child process.
    pub fn pass_to(&self, cmd: &mut std::process::Command) {
        if self.no_align {
            cmd.arg("--no-align");
        }
        cmd.arg("--aggregate").arg(self.aggregate.to_string());
    }

    pub fn executor(&self) -> lmoe_client::exec::Executor {
        let start = if self.no_align { lmoe_client::exec::Start::OnArrival } else { lmoe_client::exec::Start::Aligned };
        lmoe_client::exec::Executor::new(start, self.aggregate)
    }

    /// A short name for reports: `unaligned`, or `aligned, latest` and so on.
    pub fn label(&self) -> String {
        if self.no_align {
            "unaligned (row 0 on arrival)".into()
        } else {
            format!("aligned, {}", self.aggregate)
        }
    }
}

/// The model a process loads: backbone, checkpoint, device and backbone precision.
#[derive(Args, Debug, Clone)]
pub struct ModelArgs {
    /// Backbone directory, Hugging Face repo id (offline cache), `default`, `tiny` or `sim`
    /// (seeded SYNTHETIC backbones).
    #[arg(long, default_value = "default")]
    pub backbone: models::BackboneArg,
    /// Checkpoint file, `default` (seeded SYNTHETIC heads) or `sim` (the trained simulator
    /// policy shipped with lmoe; needs `--backbone sim`). `lmoe serve` takes several as
    /// `NAME=CHECKPOINT` (repeated): head sets side by side on the one frozen backbone, the
    /// first the default; a request names the heads it wants.
    #[arg(long = "checkpoint", default_value = "default", value_name = "[NAME=]CHECKPOINT", action = clap::ArgAction::Append)]
    pub checkpoints: Vec<models::NamedCheckpoint>,
    /// `cpu`, `cuda` or `cuda:N`.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Backbone linear layers: `f32` (exact), `bf16` (opt-in: bf16 products on AMX,
    /// AVX512-BF16 or widened f32, the best this CPU runs; features within cosine 0.9999 of
    /// f32) or `int8` (opt-in: per-channel int8 weights, per-token int8 activations, exact
    /// integer sums on AVX512-VNNI, AVX2 or scalar code; features within cosine 0.999).
    #[arg(long, default_value = "f32")]
    pub backbone_precision: lmoe_model::Precision,
    /// The policy heads' linear layers (LCVR, the denoiser's blocks, gate, experts; every
    /// head set, and every checkpoint swapped in later): `f32` (exact), `bf16` or `int8`
    /// (opt-in, on the same kernels as `--backbone-precision`; the denoiser's two embeddings
    /// of raw actions and proprio, norms, attention and the DDIM arithmetic stay f32). Not
    /// with `--rtc-guidance`, whose guidance form differentiates f32 heads.
    #[arg(long, default_value = "f32")]
    pub heads_precision: lmoe_model::Precision,
}

impl ModelArgs {
    /// The one checkpoint of a command that computes with one head set.
    pub fn checkpoint(&self) -> Result<&models::CheckpointArg> {
        match self.checkpoints.as_slice() {
            [one] => Ok(&one.checkpoint),
            _ => anyhow::bail!("--checkpoint: this command takes one (only `lmoe serve` serves several head sets)"),
        }
    }

    /// Load the backbone on the device, then the checkpoint for it at `--heads-precision`.
    pub fn load(&self) -> Result<(Arc<Backbone>, Policy)> {
        let checkpoint = self.checkpoint()?;
        let backbone = self.load_backbone()?;
        let mut policy = models::load_policy(checkpoint, &backbone)?;
        models::set_heads_precision(&mut policy, self.heads_precision)?;
        Ok((backbone, policy))
    }

    /// Load the backbone on the device.
    pub fn load_backbone(&self) -> Result<Arc<Backbone>> {
        let dev = models::device(&self.device)?;
        models::load_backbone(&self.backbone, &dev, self.backbone_precision)
    }
}

/// `--rate-hz`: a fixed control rate in Hz, or `auto`: the robot times warm-up steps through
/// the server and runs at the highest rate whose chunks outlast the step (`lmoe robot`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rate {
    Auto,
    Hz(f64),
}

impl std::str::FromStr for Rate {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        if s.trim() == "auto" {
            return Ok(Rate::Auto);
        }
        let hz: f64 = s.trim().parse().map_err(|_| format!("'{s}': a rate in Hz or `auto`"))?;
        if !(hz > 0.0 && hz <= 2000.0) {
            return Err(format!("'{s}': expected 0 < rate <= 2000 Hz"));
        }
        Ok(Rate::Hz(hz))
    }
}

impl std::fmt::Display for Rate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Rate::Auto => f.write_str("auto"),
            Rate::Hz(hz) => write!(f, "{hz}"),
        }
    }
}

/// The one parser of every duration flag: a number and a unit, `ns`, `us`, `ms`, `s`, `m`
/// or `h` (`500ms`, `2.5s`, `10m`). A bare number is refused, so no flag's unit is a guess.
pub fn duration(s: &str) -> std::result::Result<std::time::Duration, String> {
    let t = s.trim();
    let split =
        t.find(|c: char| c.is_ascii_alphabetic()).ok_or_else(|| format!("'{s}': add a unit (ms, s, m, ...)"))?;
    let (num, unit) = t.split_at(split);
    let v: f64 = num.trim().parse().map_err(|_| format!("'{s}': '{num}' is not a number"))?;
    let scale = match unit {
        "ns" => 1e-9,
        "us" => 1e-6,
        "ms" => 1e-3,
        "s" => 1.0,
        "m" => 60.0,
        "h" => 3600.0,
        u => return Err(format!("'{s}': unknown unit '{u}' (ns, us, ms, s, m or h)")),
    };
    std::time::Duration::try_from_secs_f64(v * scale).map_err(|_| format!("'{s}': not a duration >= 0"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn durations_need_a_unit_and_take_fractions() {
        assert_eq!(duration("500ms"), Ok(Duration::from_millis(500)));
        assert_eq!(duration("2.5s"), Ok(Duration::from_millis(2500)));
        assert_eq!(duration("10m"), Ok(Duration::from_secs(600)));
        assert_eq!(duration("0s"), Ok(Duration::ZERO));
        assert_eq!(duration(" 3 us"), Ok(Duration::from_micros(3)));
        for bad in ["500", "5x", "-1s", "s", "nans", "1e400s"] {
            assert!(duration(bad).is_err(), "{bad} was accepted");
        }
    }

    #[test]
    fn a_rate_is_auto_or_a_positive_number_of_hz() {
        assert_eq!("auto".parse::<Rate>(), Ok(Rate::Auto));
        assert_eq!("50".parse::<Rate>(), Ok(Rate::Hz(50.0)));
        assert_eq!("2.5".parse::<Rate>(), Ok(Rate::Hz(2.5)));
        for bad in ["0", "-3", "nan", "inf", "3000", "fast", ""] {
            assert!(bad.parse::<Rate>().is_err(), "{bad} was accepted");
        }
        assert_eq!(Rate::Hz(20.0).to_string().parse::<Rate>(), Ok(Rate::Hz(20.0)));
    }
}
