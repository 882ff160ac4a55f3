//! The one latency percentile type: samples in nanoseconds into an HDR histogram (three
//! significant digits), read out in the unit a report wants.

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

/// Percentiles of a set of durations, in one unit (named by the field using it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pcts {
    pub n: u64,
    pub p50: f64,
    pub p95: f64,
    pub p99: f64,
    pub max: f64,
}

/// Nanosecond samples, from 1 ns to an hour.
#[derive(Debug, Clone)]
pub struct Samples(Histogram<u64>);

impl Default for Samples {
    fn default() -> Self {
        Self(Histogram::new_with_bounds(1, 3_600_000_000_000, 3).expect("static bounds are valid"))
    }
}

impl Samples {
    pub fn of(ns: impl IntoIterator<Item = u64>) -> Self {
        let mut s = Self::default();
        for v in ns {
            s.record(v);
        }
        s
    }

    /// Record one duration in ns (0 counts as 1 ns; beyond an hour saturates).
    pub fn record(&mut self, ns: u64) {
        self.0.saturating_record(ns.max(1));
    }

    pub fn len(&self) -> u64 {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    fn at(&self, unit_ns: f64) -> Pcts {
        let v = |q: f64| self.0.value_at_quantile(q) as f64 / unit_ns;
        Pcts { n: self.0.len(), p50: v(0.5), p95: v(0.95), p99: v(0.99), max: self.0.max() as f64 / unit_ns }
    }

    pub fn us(&self) -> Pcts {
        self.at(1e3)
    }

    pub fn ms(&self) -> Pcts {
        self.at(1e6)
    }
}

/// Percentiles of a set of whole ticks (signed: an action can run early), by nearest rank.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TickPcts {
    pub n: u64,
    pub min: i64,
    pub p50: i64,
    pub p99: i64,
    pub max: i64,
}

impl TickPcts {
    pub fn of(values: &[i64]) -> Self {
        let v = sorted(values);
        if v.is_empty() {
            return Self::default();
        }
        Self {
            n: v.len() as u64,
            min: v[0],
            p50: nearest_rank(&v, 0.5),
            p99: nearest_rank(&v, 0.99),
            max: v[v.len() - 1],
        }
    }
}

/// `v` in ascending order, for [`nearest_rank`] (incomparable values, NaN, count as equal).
pub fn sorted<T: Copy + PartialOrd>(v: &[T]) -> Vec<T> {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    s
}

/// Quantile `q` of an ascending set by nearest rank: the smallest value with at least a
/// fraction `q` of the set at or below it; `T::default()` for an empty set.
pub fn nearest_rank<T: Copy + Default>(sorted: &[T], q: f64) -> T {
    if sorted.is_empty() {
        return T::default();
    }
    sorted[((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_percentiles_by_nearest_rank() {
        let v: Vec<i64> = (0..100).map(|i| if i < 98 { 0 } else { 3 }).collect();
        assert_eq!(TickPcts::of(&v), TickPcts { n: 100, min: 0, p50: 0, p99: 3, max: 3 });
        assert_eq!(TickPcts::of(&[-1, 2]), TickPcts { n: 2, min: -1, p50: -1, p99: 2, max: 2 });
        assert_eq!(TickPcts::of(&[]).n, 0);
    }

    #[test]
    fn percentiles_of_a_known_set() {
        let s = Samples::of((1..=1000).map(|i| i * 1_000_000));
        let p = s.ms();
        assert_eq!(p.n, 1000);
        assert!((p.p50 - 500.0).abs() < 1.0, "{p:?}");
        assert!((p.p99 - 990.0).abs() < 1.5, "{p:?}");
        assert!((p.max - 1000.0).abs() < 1.0, "{p:?}");
        assert!((s.us().p50 - 500_000.0).abs() < 1_000.0);
    }
}
