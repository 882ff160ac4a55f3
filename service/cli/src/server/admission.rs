//! Admission: whether a request may be computed on the newest frame, decided from the
//! request, the frame's header and the clock alone (no model, no transport), so that every
//! rule has a unit test.

use lmoe_schema::{CheckedAct, FrameHeader, FrameInfo, FrameSelector, Status};

use super::Refusal;

/// The newest frame as admission sees it: its header and how many payload bytes came.
#[derive(Debug, Clone, Copy)]
pub struct FrameView {
    pub header: FrameHeader,
    pub payload_len: usize,
}

/// A request that may be computed, with what admission learnt on the way.
#[derive(Debug)]
pub struct Admitted<'a> {
    pub act: CheckedAct<'a>,
    pub frame: FrameInfo,
    /// The noise seed: the request's, or `drawn` when it asked the server to draw.
    pub noise_seed: u64,
}

/// Decide one request whose wire checks have passed (the server validates once, to learn
/// which camera's frame to look at): `frame` is that camera's newest frame (if any), `now_ns`
/// the server's CLOCK_MONOTONIC receipt time, `max_age_ns` the server's staleness bound (a
/// request may ask for less, never more), `drawn` the seed used when the request lets the
/// server draw.
pub fn admit_checked<'a>(
    act: CheckedAct<'a>,
    frame: Option<&FrameView>,
    now_ns: u64,
    max_age_ns: u64,
    drawn: u64,
) -> Result<Admitted<'a>, Refusal> {
    let f = frame.ok_or_else(|| {
        let from = if act.camera.is_empty() { "a camera".to_string() } else { format!("camera '{}'", act.camera) };
        Refusal::new(Status::NoFrame, format!("no frame has arrived from {from} since the server started"))
    })?;
    let h = &f.header;
    let bad = |e: lmoe_schema::WireError| Refusal::new(Status::BadFrame, format!("frame {}: {e}", h.sequence));
    let info = h.validate(f.payload_len).map_err(bad)?;
    // A frame stamped in the future would read as zero ms old for as long as the lie lasts,
    // so a camera that then stopped would leave the server serving it.
    h.check_stamps(now_ns).map_err(bad)?;
    let age = now_ns - h.capture_ns.min(now_ns);
    let bound = act.max_frame_age_ns.unwrap_or(max_age_ns).min(max_age_ns);
    if age > bound {
        return Err(Refusal::new(
            Status::StaleFrame,
            format!(
                "newest frame {} is {:.1} ms old, the bound is {:.1} ms (camera stopped?)",
                h.sequence,
                age as f64 / 1e6,
                bound as f64 / 1e6
            ),
        ));
    }
    if let FrameSelector::AtLeast(min) = act.frame {
        if h.sequence < min {
            return Err(Refusal::new(
                Status::StaleFrame,
                format!("newest frame is {}, the request wants at least {min}", h.sequence),
            ));
        }
    }
    let noise_seed = act.noise_seed.unwrap_or(drawn);
    Ok(Admitted { act, frame: info, noise_seed })
}

#[cfg(test)]
mod tests {
    use super::*;
    use lmoe_schema::{ActRequest, PixelFormat, Pod, FUTURE_TOLERANCE_NS, PROTOCOL_VERSION};

    /// What the server does with a request off the wire: its wire checks, then admission.
    fn admit<'a>(
        req: &'a ActRequest,
        frame: Option<&FrameView>,
        now: u64,
        bound: u64,
        drawn: u64,
    ) -> Result<Admitted<'a>, Refusal> {
        let act = req.validate()?;
        admit_checked(act, frame, now, bound, drawn)
    }

    const NOW: u64 = 1_000_000_000_000;
    const BOUND: u64 = 500_000_000;

    fn request() -> ActRequest {
        let mut r = ActRequest::zeroed();
        r.set_instruction("pick up the red block").unwrap();
        r.set_proprio(&[0.0; 7]).unwrap();
        r
    }

    fn frame(capture_ns: u64, sequence: u64) -> FrameView {
        let mut h = FrameHeader::zeroed();
        (h.protocol, h.format, h.sequence, h.width, h.height, h.stride) =
            (PROTOCOL_VERSION, PixelFormat::Rgb8 as u32, sequence, 4, 2, 12);
        (h.capture_ns, h.publish_ns) = (capture_ns, capture_ns);
        FrameView { header: h, payload_len: 24 }
    }

    fn refused(r: Result<Admitted<'_>, Refusal>) -> Status {
        r.expect_err("refused").status
    }

    #[test]
    fn a_fresh_frame_and_a_valid_request_are_admitted() {
        let req = request();
        let a = admit(&req, Some(&frame(NOW - 1_000_000, 3)), NOW, BOUND, 77).expect("admitted");
        assert_eq!((a.frame.width, a.frame.height), (4, 2));
        assert_eq!(a.act.instruction, "pick up the red block");
    }

    #[test]
    fn another_protocol_version_is_a_protocol_mismatch() {
        let mut req = request();
        req.protocol = PROTOCOL_VERSION + 1;
        assert_eq!(refused(admit(&req, Some(&frame(NOW, 1)), NOW, BOUND, 0)), Status::ProtocolMismatch);
    }

    #[test]
    fn an_undecodable_request_is_refused_before_the_frame_is_looked_at() {
        let mut req = request();
        req.instruction_len = 100_000;
        assert_eq!(refused(admit(&req, None, NOW, BOUND, 0)), Status::BadInstruction);
        let mut req = request();
        req.proprio_len = 1000;
        assert_eq!(refused(admit(&req, None, NOW, BOUND, 0)), Status::BadProprio);
        let mut req = request();
        req.frame_selector = 9;
        assert_eq!(refused(admit(&req, None, NOW, BOUND, 0)), Status::BadRequest);
    }

    #[test]
    fn no_frame_yet_is_no_frame() {
        assert_eq!(refused(admit(&request(), None, NOW, BOUND, 0)), Status::NoFrame);
    }

    #[test]
    fn a_frame_whose_header_does_not_fit_its_payload_is_a_bad_frame() {
        let mut f = frame(NOW, 1);
        f.payload_len = 10;
        assert_eq!(refused(admit(&request(), Some(&f), NOW, BOUND, 0)), Status::BadFrame);
    }

    #[test]
    fn a_frame_from_the_future_is_a_bad_frame_beyond_the_tolerance() {
        let req = request();
        assert!(admit(&req, Some(&frame(NOW + FUTURE_TOLERANCE_NS, 1)), NOW, BOUND, 0).is_ok());
        let f = frame(NOW + FUTURE_TOLERANCE_NS + 1, 1);
        let r = admit(&req, Some(&f), NOW, BOUND, 0).expect_err("refused");
        assert_eq!(r.status, Status::BadFrame);
        assert!(r.message.contains("future"), "{}", r.message);
    }

    #[test]
    fn a_frame_older_than_the_servers_bound_is_stale() {
        let req = request();
        assert!(admit(&req, Some(&frame(NOW - BOUND, 1)), NOW, BOUND, 0).is_ok());
        assert_eq!(refused(admit(&req, Some(&frame(NOW - BOUND - 1, 1)), NOW, BOUND, 0)), Status::StaleFrame);
    }

    #[test]
    fn a_request_may_tighten_the_age_bound_but_not_loosen_it() {
        let mut req = request();
        req.max_frame_age_ns = 10_000_000;
        assert_eq!(refused(admit(&req, Some(&frame(NOW - 20_000_000, 1)), NOW, BOUND, 0)), Status::StaleFrame);
        req.max_frame_age_ns = 10 * BOUND;
        assert_eq!(refused(admit(&req, Some(&frame(NOW - 2 * BOUND, 1)), NOW, BOUND, 0)), Status::StaleFrame);
    }

    #[test]
    fn a_frame_older_than_the_requested_sequence_is_stale() {
        let mut req = request();
        req.set_frame(FrameSelector::AtLeast(5));
        assert_eq!(refused(admit(&req, Some(&frame(NOW, 4)), NOW, BOUND, 0)), Status::StaleFrame);
        assert!(admit(&req, Some(&frame(NOW, 5)), NOW, BOUND, 0).is_ok());
    }

    #[test]
    fn the_requests_seed_wins_over_the_drawn_one() {
        let mut req = request();
        assert_eq!(admit(&req, Some(&frame(NOW, 1)), NOW, BOUND, 77).unwrap().noise_seed, 77);
        req.set_noise_seed(Some(5));
        assert_eq!(admit(&req, Some(&frame(NOW, 1)), NOW, BOUND, 77).unwrap().noise_seed, 5);
    }
}
