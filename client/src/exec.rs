//! The robot side of a chunk: which of its rows run on which control tick, how it joins the
//! rows of the chunk before it, and the limits every executed action passes.
//!
//! A chunk's row 0 is meant for the first tick after its observation. While the policy
//! computes, the arm keeps running the old chunk, so when the new one arrives `d` ticks
//! have been consumed and its rows `0..d` are in the past. An aligned [`Executor`] starts the
//! new chunk at row `d` (`d` counted from the ticks that actually ran, never estimated from
//! latency) and drops a chunk that arrives after its last row. Started on arrival, the new
//! chunk replaces the queue from its row 0, however late it is.
//!
//! Pure bookkeeping on `f32` rows and tick numbers: no transport, no clock, no model, so the
//! robot process and the simulator's in-process evaluator run the same code.
//!
//! ```
//! use lmoe_client::exec::{Aggregate, Executor, Offer, Start};
//! let mut ex = Executor::new(Start::Aligned, Aggregate::Latest);
//! let chunk: Vec<Vec<f32>> = (0..8).map(|i| vec![i as f32]).collect();
//! let rows: Vec<&[f32]> = chunk.iter().map(|r| r.as_slice()).collect();
//! // Observed before tick 10, arrived when tick 13 is next: 3 ticks consumed.
//! assert_eq!(ex.offer(&rows, 8, 10, 13), Offer::Taken { delay: 3 });
//! assert_eq!(ex.next(13).unwrap().action, vec![3.0]);
//! ```

use std::collections::VecDeque;
use std::fmt;
use std::str::FromStr;

/// How a new chunk's rows join the old chunk's rows meant for the same ticks (LeRobot's
/// async inference offers the same four).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Aggregate {
    /// The new chunk replaces the old one.
    Latest,
    /// `w * new + (1 - w) * old` on the overlap (`average` is 0.5, `conservative` 0.3).
    Weighted(f32),
}

/// An `--aggregate` value that is not `latest`, `average`, `conservative` or `weighted:W`
/// with `0 < W <= 1`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BadAggregate(pub String);

impl fmt::Display for BadAggregate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "'{}': expected latest, average, conservative or weighted:W with 0 < W <= 1", self.0)
    }
}

impl std::error::Error for BadAggregate {}

impl FromStr for Aggregate {
    type Err = BadAggregate;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "latest" => Ok(Self::Latest),
            "average" => Ok(Self::Weighted(0.5)),
            "conservative" => Ok(Self::Weighted(0.3)),
            _ => {
                let w: f32 = s
                    .strip_prefix("weighted:")
                    .and_then(|w| w.parse().ok())
                    .ok_or_else(|| BadAggregate(s.to_string()))?;
                if !(w > 0.0 && w <= 1.0) {
                    return Err(BadAggregate(s.to_string()));
                }
                Ok(Self::Weighted(w))
            }
        }
    }
}

impl fmt::Display for Aggregate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Latest => f.write_str("latest"),
            Self::Weighted(w) => write!(f, "weighted:{w}"),
        }
    }
}

/// Per-dimension bounds and a largest change per tick; every executed action passes them.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    pub lo: Vec<f32>,
    pub hi: Vec<f32>,
    /// Largest `|a - previous executed a|` per dimension (LeRobot's `max_relative_target`);
    /// infinite where unbounded.
    pub max_step: Vec<f32>,
}

impl Limits {
    /// Whether `lo` and `hi` are bounds: the same length and `lo <= hi` everywhere (no NaN).
    pub fn is_range(lo: &[f32], hi: &[f32]) -> bool {
        lo.len() == hi.len() && lo.iter().zip(hi).all(|(l, h)| l <= h)
    }

    /// Bounds `[lo - m (hi - lo), hi + m (hi - lo)]` around a range (a checkpoint's action
    /// normaliser), and no step limit.
    pub fn around(lo: &[f32], hi: &[f32], margin: f32) -> Self {
        let (lo, hi) = lo
            .iter()
            .zip(hi)
            .map(|(&l, &h)| (l - margin * (h - l), h + margin * (h - l)))
            .unzip::<_, _, Vec<_>, Vec<_>>();
        let max_step = vec![f32::INFINITY; lo.len()];
        Self { lo, hi, max_step }
    }

    /// Clamp `a` in place to the bounds, then to `previous +- max_step`; true when a value
    /// changed. Dimensions beyond the limits' length pass unchanged.
    pub fn apply(&self, a: &mut [f32], previous: Option<&[f32]>) -> bool {
        let mut clamped = false;
        for (i, v) in a.iter_mut().enumerate() {
            let mut x = *v;
            if let (Some(&lo), Some(&hi)) = (self.lo.get(i), self.hi.get(i)) {
                x = x.clamp(lo, hi);
            }
            if let (Some(p), Some(&m)) = (previous.and_then(|p| p.get(i)), self.max_step.get(i)) {
                x = x.clamp(p - m, p + m);
            }
            if x != *v {
                clamped = true;
                *v = x;
            }
        }
        clamped
    }
}

/// What became of an offered chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Offer {
    /// Queued; `delay` ticks had been consumed since its observation (aligned: it starts at
    /// row `delay`).
    Taken { delay: u64 },
    /// Arrived after its last row (aligned only): dropped.
    Late { delay: u64 },
    /// Held a non-finite value: never executed.
    NonFinite,
}

/// One action to execute now.
#[derive(Debug, Clone, PartialEq)]
pub struct Due {
    pub action: Vec<f32>,
    /// The tick this action was meant for (its chunk's observation tick plus its row).
    pub meant_tick: u64,
    /// Its row in its chunk.
    pub row: usize,
    /// The limits changed it.
    pub clamped: bool,
}

/// Counts over a run, for the ledger and the report.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ExecStats {
    pub taken: u64,
    pub late: u64,
    pub non_finite: u64,
    pub clamped: u64,
    pub executed: u64,
    /// Ticks on which nothing was left to execute.
    pub starved: u64,
}

#[derive(Debug, Clone)]
struct Slot {
    /// `None`: a tick before an early chunk's row 0 that the old queue does not reach (the
    /// arm holds, as when nothing is queued).
    action: Option<Vec<f32>>,
    meant_tick: u64,
    row: usize,
}

/// Where a new chunk starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// At row `d`, `d` the ticks consumed since its observation; a chunk that arrives after
    /// its last row is dropped.
    Aligned,
    /// At row 0 when it arrives, however late (kept for comparison).
    OnArrival,
}

/// The queue of planned actions, one per future tick.
#[derive(Debug, Clone)]
pub struct Executor {
    start: Start,
    aggregate: Aggregate,
    limits: Option<Limits>,
    /// `queue[i]` is for tick `base + i`.
    base: u64,
    queue: VecDeque<Slot>,
    last: Option<Vec<f32>>,
    stats: ExecStats,
}

impl Executor {
    pub fn new(start: Start, aggregate: Aggregate) -> Self {
        Self {
            start,
            aggregate,
            limits: None,
            base: 0,
            queue: VecDeque::new(),
            last: None,
            stats: ExecStats::default(),
        }
    }

    pub fn with_limits(mut self, limits: Option<Limits>) -> Self {
        self.limits = limits;
        self
    }

    pub fn aligned(&self) -> bool {
        self.start == Start::Aligned
    }

    pub fn stats(&self) -> &ExecStats {
        &self.stats
    }

    /// Offer a chunk observed before tick `obs_tick` (its row 0 is meant for that tick),
    /// arriving when `now_tick` is the next tick to execute. Started on arrival, it replaces the queue
    /// with its first `keep` rows from `now_tick` on; aligned, its rows from `now_tick -
    /// obs_tick` to its end join the queue by the aggregation. An `obs_tick` after `now_tick`
    /// (a chunk asked for the arm's forecast state at that tick) keeps the queue until then
    /// (holding where it ends) and starts at row 0 on `obs_tick`.
    pub fn offer(&mut self, rows: &[&[f32]], keep: usize, obs_tick: u64, now_tick: u64) -> Offer {
        let delay = now_tick.saturating_sub(obs_tick);
        if rows.iter().any(|r| r.iter().any(|v| !v.is_finite())) {
            self.stats.non_finite += 1;
            return Offer::NonFinite;
        }
        // Ticks before `now_tick` have run: their queued actions are gone either way.
        self.drop_before(now_tick);
        if self.start == Start::OnArrival {
            self.queue.clear();
            self.base = now_tick;
            for (row, r) in rows.iter().take(keep.max(1)).enumerate() {
                self.queue.push_back(Slot { action: Some(r.to_vec()), meant_tick: obs_tick + row as u64, row });
            }
            self.stats.taken += 1;
            return Offer::Taken { delay };
        }
        if delay >= rows.len() as u64 {
            self.stats.late += 1;
            return Offer::Late { delay };
        }
        let start = delay as usize;
        // A chunk meant for a later tick (its observation a forecast): the queue runs on
        // until then, holding where it ends first.
        let lead = obs_tick.saturating_sub(now_tick) as usize;
        let mut queue = VecDeque::with_capacity(lead + rows.len() - start);
        for i in 0..lead {
            let kept = self.queue.get(i).filter(|s| s.action.is_some()).cloned();
            queue.push_back(kept.unwrap_or(Slot { action: None, meant_tick: now_tick + i as u64, row: 0 }));
        }
        for (row, r) in rows.iter().enumerate().skip(start) {
            let old = self.queue.get(lead + row - start).and_then(|s| s.action.as_ref());
            let action = match (self.aggregate, old) {
                (Aggregate::Weighted(w), Some(old)) if old.len() == r.len() => {
                    r.iter().zip(old).map(|(&n, &o)| w * n + (1.0 - w) * o).collect()
                }
                _ => r.to_vec(),
            };
            queue.push_back(Slot { action: Some(action), meant_tick: obs_tick + row as u64, row });
        }
        self.queue = queue;
        self.base = now_tick;
        self.stats.taken += 1;
        Offer::Taken { delay }
    }

    fn drop_before(&mut self, tick: u64) {
        while self.base < tick && !self.queue.is_empty() {
            self.queue.pop_front();
            self.base += 1;
        }
        self.base = self.base.max(tick);
    }

    /// The action for `tick`, through the limits; `None` (counted as starved) when the
    /// queue holds nothing for it. Ticks skipped since the last call drop their actions.
    pub fn next(&mut self, tick: u64) -> Option<Due> {
        self.drop_before(tick);
        let Some(slot) = self.queue.pop_front() else {
            self.stats.starved += 1;
            return None;
        };
        self.base += 1;
        let Some(mut action) = slot.action else {
            self.stats.starved += 1;
            return None;
        };
        let clamped = self.limits.as_ref().is_some_and(|l| l.apply(&mut action, self.last.as_deref()));
        self.stats.clamped += clamped as u64;
        self.stats.executed += 1;
        self.last = Some(action.clone());
        Some(Due { action, meant_tick: slot.meant_tick, row: slot.row, clamped })
    }

    /// Actions queued for `tick` and after.
    pub fn remaining(&self, tick: u64) -> usize {
        let skipped = tick.saturating_sub(self.base) as usize;
        self.queue.iter().skip(skipped).filter(|s| s.action.is_some()).count()
    }

    /// The row, in its chunk, of the action queued for `tick` (how far the current chunk
    /// has run), or `None` when nothing is queued for it.
    pub fn next_row(&self, tick: u64) -> Option<usize> {
        let skipped = tick.saturating_sub(self.base) as usize;
        self.queue.get(skipped).map(|s| s.row)
    }

    /// The queued actions for `tick` and after, in order (real-time chunking sends them as
    /// the new chunk's known prefix).
    pub fn leftover(&self, tick: u64) -> Vec<&[f32]> {
        let skipped = tick.saturating_sub(self.base) as usize;
        self.queue.iter().skip(skipped).map_while(|s| s.action.as_deref()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(h: usize, base: f32) -> Vec<Vec<f32>> {
        (0..h).map(|i| vec![base + i as f32]).collect()
    }

    fn rows(c: &[Vec<f32>]) -> Vec<&[f32]> {
        c.iter().map(|r| r.as_slice()).collect()
    }

    #[test]
    fn aligned_chunks_start_at_the_ticks_consumed_and_late_ones_are_dropped() {
        let mut ex = Executor::new(Start::Aligned, Aggregate::Latest);
        let c = chunk(8, 0.0);
        assert_eq!(ex.offer(&rows(&c), 4, 0, 0), Offer::Taken { delay: 0 });
        for t in 0..3 {
            let d = ex.next(t).unwrap();
            assert_eq!((d.row, d.meant_tick), (t as usize, t));
        }
        // Observed before tick 2, arrived when tick 3 is next: row 1 runs on tick 3.
        let c2 = chunk(8, 100.0);
        assert_eq!(ex.offer(&rows(&c2), 4, 2, 3), Offer::Taken { delay: 1 });
        let d = ex.next(3).unwrap();
        assert_eq!((d.action[0], d.row, d.meant_tick), (101.0, 1, 3));
        assert_eq!(ex.remaining(4), 6);
        // A chunk of two rows observed before tick 2 arrives at tick 4: past its last row.
        assert_eq!(ex.offer(&rows(&chunk(2, 200.0)), 2, 2, 4), Offer::Late { delay: 2 });
        assert_eq!(ex.stats().late, 1);
        // The dropped chunk left the queue as it was: tick 4 runs c2's row 2.
        assert_eq!(ex.next(4).unwrap().action, vec![102.0]);
    }

    #[test]
    fn a_chunk_meant_for_a_later_tick_waits_for_it() {
        let mut ex = Executor::new(Start::Aligned, Aggregate::Latest);
        ex.offer(&rows(&chunk(6, 0.0)), 4, 0, 0);
        ex.next(0).unwrap();
        // Arrived when tick 1 is next, meant for tick 3: rows 1 and 2 of the old chunk run
        // first, then the new one from its row 0.
        assert_eq!(ex.offer(&rows(&chunk(4, 100.0)), 4, 3, 1), Offer::Taken { delay: 0 });
        let ran: Vec<(f32, u64)> = (1..7).map(|t| ex.next(t).map(|d| (d.action[0], d.meant_tick)).unwrap()).collect();
        assert_eq!(ran, [(1.0, 1), (2.0, 2), (100.0, 3), (101.0, 4), (102.0, 5), (103.0, 6)]);
        // Meant for tick 11 when the old queue's last row is for tick 8: ticks 9 and 10 hold.
        ex.offer(&rows(&chunk(4, 0.0)), 4, 5, 5);
        assert_eq!(ex.offer(&rows(&chunk(2, 50.0)), 2, 11, 5), Offer::Taken { delay: 0 });
        assert_eq!(ex.remaining(5), 6, "four old rows and two new ones are queued");
        assert_eq!(ex.leftover(5).len(), 4, "the rows that run without a break");
        assert_eq!(ex.next_row(9), Some(0), "a held tick is not a row past the chunk's end");
        let ran: Vec<Option<f32>> = (5..13).map(|t| ex.next(t).map(|d| d.action[0])).collect();
        assert_eq!(ran, [Some(0.0), Some(1.0), Some(2.0), Some(3.0), None, None, Some(50.0), Some(51.0)]);
        assert_eq!(ex.stats().starved, 2);
    }

    #[test]
    fn unaligned_chunks_replay_from_row_zero_as_before() {
        let mut ex = Executor::new(Start::OnArrival, Aggregate::Latest);
        ex.offer(&rows(&chunk(8, 0.0)), 4, 0, 5);
        let d = ex.next(5).unwrap();
        assert_eq!((d.row, d.meant_tick), (0, 0));
        assert_eq!(ex.remaining(6), 3, "only n_action_steps rows are kept");
        for t in 6..9 {
            assert!(ex.next(t).is_some());
        }
        assert!(ex.next(9).is_none());
        assert_eq!(ex.stats().starved, 1);
    }

    #[test]
    fn weighted_aggregation_blends_the_overlap_only() {
        let mut ex = Executor::new(Start::Aligned, Aggregate::Weighted(0.25));
        ex.offer(&rows(&chunk(4, 0.0)), 4, 0, 0);
        ex.next(0);
        // Observed before tick 1, arrived at tick 1: its rows 0..3 meet the old rows 1..4.
        ex.offer(&rows(&chunk(4, 10.0)), 4, 1, 1);
        let got: Vec<f32> = (1..5).map(|t| ex.next(t).unwrap().action[0]).collect();
        // Old 1, 2, 3 under new 10, 11, 12; the new 13 has no old row.
        assert_eq!(got, vec![0.25 * 10.0 + 0.75 * 1.0, 0.25 * 11.0 + 0.75 * 2.0, 0.25 * 12.0 + 0.75 * 3.0, 13.0]);
    }

    #[test]
    fn limits_clamp_bounds_and_steps_and_count_them() {
        let lim = Limits { lo: vec![-1.0, -1.0], hi: vec![1.0, 1.0], max_step: vec![0.1, f32::INFINITY] };
        let mut ex = Executor::new(Start::Aligned, Aggregate::Latest).with_limits(Some(lim));
        let c = vec![vec![0.0, 0.0], vec![5.0, 0.5], vec![0.15, -3.0]];
        ex.offer(&rows(&c), 3, 0, 0);
        let a: Vec<Due> = (0..3).map(|t| ex.next(t).unwrap()).collect();
        assert!(!a[0].clamped);
        assert_eq!(a[1].action, vec![0.1, 0.5], "bound then step: 5 -> 1 -> 0 + 0.1");
        assert!(a[1].clamped);
        assert_eq!(a[2].action, vec![0.15, -1.0]);
        assert_eq!(ex.stats().clamped, 2);
    }

    #[test]
    fn a_chunk_with_a_non_finite_value_is_never_executed() {
        let mut ex = Executor::new(Start::Aligned, Aggregate::Latest);
        ex.offer(&rows(&chunk(4, 0.0)), 4, 0, 0);
        let bad = vec![vec![1.0], vec![f32::NAN], vec![2.0], vec![3.0]];
        assert_eq!(ex.offer(&rows(&bad), 4, 0, 1), Offer::NonFinite);
        assert_eq!(ex.next(1).unwrap().action, vec![1.0], "the old chunk goes on");
    }

    #[test]
    fn aggregate_parses_and_refuses() {
        assert_eq!("latest".parse(), Ok(Aggregate::Latest));
        assert_eq!("average".parse(), Ok(Aggregate::Weighted(0.5)));
        assert_eq!("conservative".parse(), Ok(Aggregate::Weighted(0.3)));
        assert_eq!("weighted:0.7".parse(), Ok(Aggregate::Weighted(0.7)));
        for bad in ["", "weighted:0", "weighted:1.5", "weighted:x", "newest"] {
            assert!(bad.parse::<Aggregate>().is_err(), "{bad}");
        }
        assert_eq!("weighted:0.7".parse::<Aggregate>().unwrap().to_string(), "weighted:0.7");
    }

    #[test]
    fn leftover_and_next_row_follow_the_queue() {
        let mut ex = Executor::new(Start::Aligned, Aggregate::Latest);
        ex.offer(&rows(&chunk(6, 0.0)), 3, 0, 0);
        ex.next(0);
        ex.next(1);
        assert_eq!(ex.next_row(2), Some(2));
        assert_eq!(ex.leftover(2), vec![&[2.0][..], &[3.0], &[4.0], &[5.0]]);
        assert_eq!(ex.leftover(4).len(), 2);
        assert_eq!(ex.next_row(9), None);
    }
}
