//! Real-time chunking's known prefix: where an `NS/act_rtc` request's rows land on the chunk.

use anyhow::Result;
use lmoe_model::engine::Prefix;
use lmoe_schema::{RtcInfo, Status};

use super::Refusal;

/// The known prefix of an `NS/act_rtc` request for the live checkpoint and the frame
/// captured at `capture_ns`: placed at the chunk's rows by the ticks between the capture and
/// the prefix's first tick, cut to the overlap, and checked against the checkpoint's shapes
/// (robot units; the engine normalises them with the same checkpoint that computes the
/// chunk). The overlap is `horizon - s` rows with an execution horizon `s`; without one it is
/// the rows the delay runs, all held and none blended (the default: on the sim benchmark a
/// soft-masked tail holds each chunk's head to the previous chunk's slowest rows; docs/execution.md,
/// "Delay benchmark").
pub(super) fn rtc_prefix(
    r: &lmoe_schema::CheckedRtc<'_>,
    c: &lmoe_model::PolicyConfig,
    capture_ns: u64,
    form: lmoe_model::RtcForm,
) -> Result<(Option<Prefix>, RtcInfo), Refusal> {
    let bad = |m: String| Err(Refusal::new(Status::BadRequest, m));
    let mut info = RtcInfo::default();
    if r.prefix_rows() == 0 {
        return Ok((None, info));
    }
    if r.prefix_dim != c.action_dim {
        return bad(format!(
            "prefix rows have {} values; the checkpoint's actions have {}",
            r.prefix_dim, c.action_dim
        ));
    }
    let explicit = match r.execution_horizon {
        Some(s) if s > c.horizon => return bad(format!("execution_horizon {s} is over the horizon {}", c.horizon)),
        Some(s) if r.delay > c.horizon - s => {
            return bad(format!("delay {} is over the overlap horizon - s = {}", r.delay, c.horizon - s));
        }
        Some(s) => Some(c.horizon - s),
        None => None,
    };
    // The chunk's row 0 is meant for the first tick after the capture: tick j0 of the
    // prefix's grid (j0 <= 0: the prefix starts -j0 rows into the chunk; j0 > 0: its first
    // j0 rows are for ticks before the chunk's row 0, and are dropped).
    let j0 = match (r.act.action_period_ns, r.prefix_start_ns) {
        (Some(p), Some(start)) => (capture_ns as i128 - start as i128).div_euclid(p as i128) + 1,
        _ => 0,
    };
    let (offset, skip) = if j0 <= 0 { ((-j0) as usize, 0) } else { (0, j0 as usize) };
    let delay = r.delay.saturating_sub(skip);
    // In chunk rows: the delay's rows end at offset + delay.
    let overlap = explicit.unwrap_or(offset.saturating_add(delay)).min(c.horizon);
    if offset >= overlap {
        // The frame is older than the whole overlap: nothing of the prefix lands on the chunk.
        info.offset = overlap as u32;
        return Ok((None, info));
    }
    let rows = r.prefix_rows().saturating_sub(skip).min(overlap - offset);
    let delay = delay.min(rows);
    if rows == 0 {
        return Ok((None, info));
    }
    let d = c.action_dim;
    let prefix = Prefix { actions: r.prefix[skip * d..(skip + rows) * d].to_vec(), delay, offset, form };
    prefix.check(c.horizon, d)?;
    (info.offset, info.delay, info.prefix_rows) = (offset as u32, delay as u32, rows as u32);
    Ok((Some(prefix), info))
}

#[cfg(test)]
mod tests {
    use super::*;
    use lmoe_schema::ActRequestRtc;

    /// A request with `rows` prefix rows (row i all i) whose row 0 is meant for the tick at
    /// `start` ns, at 10 ms a tick.
    fn request(rows: usize, dim: usize, delay: u32, start: u64) -> ActRequestRtc {
        let mut r = ActRequestRtc::zeroed();
        r.request.set_instruction("sort").unwrap();
        let v: Vec<f32> = (0..rows).flat_map(|i| vec![i as f32; dim]).collect();
        r.set_prefix(&v, dim).unwrap();
        (r.delay, r.request.action_period_ns, r.prefix_start_ns) = (delay, 10_000_000, start);
        r
    }

    #[test]
    fn the_prefix_lands_on_the_chunk_rows_of_its_ticks() {
        let c = lmoe_model::PolicyConfig::tiny();
        let (h, d) = (c.horizon, c.action_dim);
        let ms = 1_000_000u64;
        let start = 1_000 * ms;
        let place =
            |r: &ActRequestRtc, capture: u64| rtc_prefix(&r.validate().unwrap(), &c, capture, Default::default());
        // Without an execution horizon the overlap is the delay's rows, all held.
        // Captured 5 ms before the prefix's first tick: that tick is the chunk's row 0.
        let (p, info) = place(&request(4, d, 2, start), start - 5 * ms).unwrap();
        let p = p.unwrap();
        assert_eq!((p.offset, p.delay, info.offset, info.delay, info.prefix_rows), (0, 2, 0, 2, 2));
        assert_eq!(p.actions, [vec![0.0; d], vec![1.0; d]].concat());
        // Captured 25 ms before: two ticks ran between, so the prefix starts at row 2.
        let (p, info) = place(&request(4, d, 2, start), start - 25 * ms).unwrap();
        assert_eq!((p.unwrap().offset, info.offset, info.delay, info.prefix_rows), (2, 2, 2, 2));
        // Captured 15 ms after: the chunk's row 0 is the prefix's row 2; rows 0 and 1 are
        // dropped, and one row of the delay is left.
        let (p, info) = place(&request(4, d, 3, start), start + 15 * ms).unwrap();
        let p = p.unwrap();
        assert_eq!((p.offset, p.delay, info.prefix_rows), (0, 1, 1));
        assert_eq!(p.actions, vec![2.0; d]);
        // No delay and no execution horizon: nothing is held.
        let (p, info) = place(&request(4, d, 0, start), start - 5 * ms).unwrap();
        assert!(p.is_none() && info.prefix_rows == 0);
        // No period: no shift.
        let mut r = request(4, d, 2, start);
        r.request.action_period_ns = 0;
        assert_eq!(place(&r, start + 99 * ms).unwrap().0.unwrap().offset, 0);
        // An execution horizon s makes the overlap horizon - s rows: the delay's rows held,
        // the rest of the overlap blended.
        let mut r = request(h, d, 1, start);
        r.execution_horizon = (h - 3) as u32;
        let (p, info) = place(&r, start - ms).unwrap();
        assert_eq!((p.unwrap().delay, info.delay, info.prefix_rows), (1, 1, 3));
        let mut r = request(4, d, 3, start);
        r.execution_horizon = 1;
        let (p, info) = place(&r, start + 15 * ms).unwrap();
        assert_eq!((p.unwrap().offset, info.delay, info.prefix_rows), (0, 1, 2));
    }

    #[test]
    fn a_prefix_that_does_not_fit_the_checkpoint_is_a_bad_request() {
        let c = lmoe_model::PolicyConfig::tiny();
        let (h, d) = (c.horizon, c.action_dim);
        let refused = |r: ActRequestRtc| {
            let refusal = rtc_prefix(&r.validate().unwrap(), &c, 0, Default::default()).unwrap_err();
            assert_eq!(refusal.status, Status::BadRequest);
            refusal.message
        };
        assert!(refused(request(2, d + 1, 0, 0)).contains("the checkpoint's actions have"));
        let mut r = request(2, d, 0, 0);
        r.execution_horizon = h as u32 + 1;
        assert!(refused(r).contains("execution_horizon"));
        let mut r = request(4, d, 3, 0);
        r.execution_horizon = (h - 2) as u32;
        assert!(refused(r).contains("overlap"));
    }
}
