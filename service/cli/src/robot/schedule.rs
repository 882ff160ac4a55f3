//! When the robot asks for its next chunk.

use std::time::Duration;

use super::book::Book;
use super::Robot;

/// Whether to ask for the next chunk before tick `next`. With --request-threshold: when the
/// queue holds at most that fraction of a horizon. Aligned: when the row due plus the delay
/// the recent chunks met reaches the chunk's n_action_steps, so the answer lands as that
/// part has run. Started on arrival: when the queue lasts no longer than the
/// slowest recent round trip, with a fifth and a tick to spare.
pub(super) fn wants_chunk(a: &Robot, book: &Book, period: Duration, next: u64) -> bool {
    let queued = book.exec.remaining(next);
    if let Some(f) = a.request_threshold {
        return queued as f64 <= f * book.horizon.max(1) as f64;
    }
    if book.exec.aligned() {
        // With a forecast the chunk lands on its own row 0: ask the expected round trip early.
        let d = match a.forecast {
            true => book.lead_ticks(period) as u64,
            false => book.recent_delays.iter().max().copied().unwrap_or(0),
        };
        return book.exec.next_row(next).is_none_or(|r| r as u64 + d >= book.steps as u64);
    }
    let lat = book.recent.iter().max().copied().unwrap_or(Duration::ZERO);
    period.mul_f64(queued as f64) <= lat.mul_f64(1.2) + period
}
