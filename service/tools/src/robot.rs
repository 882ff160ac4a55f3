//! The robot's one-line JSON report (`lmoe robot --json`), typed, so the robot that writes
//! it and the benchmarks and tests that read it agree on every field (a renamed field is
//! a parse error, not a silent NaN).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::pct::{Pcts, TickPcts};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotReport {
    pub elapsed_s: f64,
    /// The control rate the loop ran at (chosen by `--rate-hz auto`, or as given).
    #[serde(default)]
    pub rate_hz: f64,
    pub requests_sent: u64,
    pub ok: u64,
    /// Refusals by status name.
    pub errors: BTreeMap<String, u64>,
    pub timeouts: u64,
    /// Requests whose server went away before answering.
    pub server_gone: u64,
    /// Ticks without a server to ask.
    pub no_server: u64,
    pub ticks: u64,
    pub executed_actions: u64,
    /// Ticks with no action left to execute.
    pub starved_ticks: u64,
    /// Chunks whose checkpoint version was older than one already seen.
    pub versions_backwards: u64,
    /// Per-stage latency percentiles (ms) over the OK requests, by stage name.
    pub stages_ms: BTreeMap<String, Pcts>,
    /// How old the frame behind an action was when the action executed (ms).
    pub observation_age_at_execution_ms: Pcts,
    /// How the chunks ran on the control ticks.
    pub execution: Execution,
}

/// The robot's execution of its chunks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Execution {
    /// `aligned, latest`, `unaligned`, ...
    pub mode: String,
    /// `d` of every OK chunk (taken or late): control ticks consumed between its frame's
    /// capture and its arrival.
    pub delay_ticks: TickPcts,
    /// The tick an action ran minus the tick it was meant for (from its frame's capture
    /// time, its row and the control period).
    pub timing_error_ticks: TickPcts,
    /// Chunks that arrived after their last row (aligned only): dropped.
    pub chunks_late: u64,
    /// Chunks with a non-finite value: never executed.
    pub chunks_non_finite: u64,
    /// Actions the limits changed.
    pub clamped_rows: u64,
    /// With `--rtc`: OK chunks the server inpainted with the robot's queued rows.
    #[serde(default)]
    pub rtc_inpainted_chunks: u64,
    /// With `--rtc`: rows of those chunks held to the queued rows (the delay the robot
    /// expected), in all.
    #[serde(default)]
    pub rtc_held_rows: u64,
    /// Median `|a_first_new - a_last_old|` (all action dimensions, Euclidean) where the arm
    /// switched from one chunk to the next on consecutive ticks.
    #[serde(default)]
    pub boundary_jump_p50: f32,
    /// Median step between consecutive actions of the same chunk.
    #[serde(default)]
    pub within_step_p50: f32,
}

impl RobotReport {
    /// The report on the last line of a robot's standard output.
    pub fn from_output(stdout: &str) -> Result<Self, String> {
        let line = stdout.lines().rev().find(|l| l.trim_start().starts_with('{')).ok_or("no JSON report line")?;
        serde_json::from_str(line).map_err(|e| format!("robot report: {e}"))
    }

    /// Percentiles of stage `name` (`"end to end"`, ...).
    pub fn stage(&self, name: &str) -> Result<&Pcts, String> {
        self.stages_ms.get(name).ok_or_else(|| format!("robot report has no stage '{name}'"))
    }

    pub fn error_count(&self) -> u64 {
        self.errors.values().sum()
    }
}
