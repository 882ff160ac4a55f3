//! Fuzzing the decoding and validation of every wire message: arbitrary bytes (biased to
//! the current protocol and small lengths, so checks past the first are reached) never
//! panic or hang. Cases per property: LMOE_FUZZ_CASES (default 100,000).

use lmoe_schema::*;
use proptest::prelude::*;

fn cases() -> u32 {
    std::env::var("LMOE_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(100_000)
}

/// A value of `T` from raw bytes (every bit pattern is a valid Pod value).
fn from_bytes<T: Pod>(bytes: &[u8]) -> T {
    let mut v = T::zeroed();
    let n = bytes.len().min(std::mem::size_of::<T>());
    // SAFETY: T is Pod: any bytes are a valid value; n is within both buffers.
    unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), &mut v as *mut T as *mut u8, n) };
    v
}

/// (bytes, force the current protocol, a small length, another small value)
fn raw(max: usize) -> impl Strategy<Value = (Vec<u8>, bool, u32, u32)> {
    (proptest::collection::vec(any::<u8>(), 0..max), any::<bool>(), 0u32..2000, 0u32..40)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn frame_header_never_panics((b, p, len, small) in raw(64), payload in 0usize..10_000_000) {
        let mut h: FrameHeader = from_bytes(&b);
        if p { h.protocol = PROTOCOL_VERSION; h.format = small % 3; h.width = len; h.height = small; }
        if let Ok(info) = h.validate(payload) {
            prop_assert!(info.stride >= info.width * 3);
            prop_assert!(info.stride * (info.height - 1) + info.width * 3 <= payload);
        }
    }

    #[test]
    fn act_request_never_panics((b, p, len, small) in raw(900)) {
        let mut r: ActRequest = from_bytes(&b);
        if p { r.protocol = PROTOCOL_VERSION; r.instruction_len = len % 600; r.proprio_len = small; r.frame_selector = small % 3; r.has_noise_seed = small % 3; r.heads_len = small; }
        if let Ok(c) = r.validate() {
            prop_assert!(c.heads.is_empty() || validate_heads(c.heads).is_ok());
            prop_assert!(c.proprio.len() <= MAX_PROPRIO);
            prop_assert!(c.instruction.len() <= MAX_INSTRUCTION);
            prop_assert_eq!(c.request_id, r.request_id);
        }
    }

    #[test]
    fn action_chunk_never_panics((b, p, len, small) in raw(7100)) {
        let mut c: ActionChunk = from_bytes(&b);
        if p { c.protocol = PROTOCOL_VERSION; c.status = small; c.horizon = small * 2; c.action_dim = small % 20; c.n_steps = small; c.n_experts = small % 20; c.error_len = len % 300; c.n_action_steps = small; c.heads_len = small; c.deadline_missed = small % 3; }
        let _ = (c.error_text(), c.heads_text());
        let _ = c.status();
        if c.validate().is_ok() {
            let rows = c.action_rows().expect("validated");
            prop_assert_eq!(rows.len(), c.horizon as usize);
        }
    }

    #[test]
    fn rtc_messages_never_panic((b, p, len, small) in raw(7000)) {
        let mut r: ActRequestRtc = from_bytes(&b);
        let mut c: ActionChunkRtc = from_bytes(&b);
        if p {
            r.request.protocol = PROTOCOL_VERSION; r.request.instruction_len = len % 600; r.request.proprio_len = small;
            r.request.frame_selector = small % 2; r.request.has_noise_seed = small % 2;
            r.prefix_rows = small * 2; r.prefix_dim = small % 20; r.delay = len % 80; r.execution_horizon = small * 2;
            c.chunk.protocol = PROTOCOL_VERSION; c.chunk.status = 0; c.chunk.horizon = small; c.chunk.action_dim = small % 20;
            c.chunk.n_steps = 0; c.chunk.n_experts = 0; c.chunk.error_len = 0; c.chunk.n_action_steps = 0;
            c.rtc.delay = len % 40; c.rtc.prefix_rows = small; c.rtc.offset = small % 8;
        }
        if let Ok(k) = r.validate() {
            prop_assert!(k.prefix.len() <= MAX_ACTIONS);
            prop_assert!(k.delay <= k.prefix_rows());
            prop_assert_eq!(k.prefix_rows(), r.prefix_rows as usize);
            prop_assert!(k.prefix.iter().all(|v| v.is_finite()));
        }
        if c.validate() == Ok(Status::Ok) {
            prop_assert!(c.rtc.delay <= c.rtc.prefix_rows);
            prop_assert!(c.rtc.offset + c.rtc.prefix_rows <= c.chunk.horizon);
        }
    }

    #[test]
    fn good_rtc_requests_round_trip(rows in proptest::collection::vec(proptest::collection::vec(-1e3f32..1e3, 3), 0..=MAX_HORIZON), delay in 0usize..8) {
        let mut r = ActRequestRtc::zeroed();
        r.request.set_instruction("sort").unwrap();
        r.set_prefix(&rows.concat(), 3).unwrap();
        r.delay = delay as u32;
        match r.validate() {
            Ok(c) => {
                prop_assert!(delay <= rows.len());
                prop_assert_eq!(c.prefix, &rows.concat()[..]);
                prop_assert_eq!(c.delay, delay);
            }
            Err(e) => {
                prop_assert!(delay > rows.len());
                prop_assert_eq!(e.status(), Status::BadRequest);
            }
        }
    }

    #[test]
    fn control_messages_never_panic((b, p, len, small) in raw(11000)) {
        let mut q: ControlRequest = from_bytes(&b);
        let mut r: ControlResponse = from_bytes(&b);
        if p { q.protocol = PROTOCOL_VERSION; q.op = small % 4; q.path_len = len; r.protocol = PROTOCOL_VERSION; r.n_history = small; r.message_len = len % 300; r.live_source_len = len % 200; r.status = small; q.heads_len = len % 40; r.n_head_sets = small % 10; }
        if let Ok(CheckedControl::Swap { path, heads }) = q.validate() {
            prop_assert!(!path.is_empty() && path.len() <= MAX_PATH);
            prop_assert!(heads.is_empty() || lmoe_schema::validate_heads(heads).is_ok());
        }
        let _ = r.validate();
        prop_assert!(r.history().len() <= MAX_HISTORY);
        for h in r.history() { let _ = (h.source_text(), h.reason_text(), h.heads_text()); }
        prop_assert!(r.head_sets().len() <= MAX_HEAD_SETS);
        for h in r.head_sets() { let _ = (h.name_text(), h.source_text()); }
        let _ = (r.message_text(), r.live_source_text());
    }

    #[test]
    fn good_requests_round_trip(text in "\\PC{1,100}", proprio in proptest::collection::vec(-1e6f32..1e6, 0..=MAX_PROPRIO), seed in any::<Option<u64>>(), min in any::<u64>()) {
        let mut r = ActRequest::zeroed();
        r.set_instruction(&text).unwrap();
        r.set_proprio(&proprio).unwrap();
        r.set_noise_seed(seed);
        r.set_frame(FrameSelector::AtLeast(min));
        let c = r.validate().unwrap();
        prop_assert_eq!(c.instruction, text.as_str());
        prop_assert_eq!(c.proprio, &proprio[..]);
        prop_assert_eq!(c.noise_seed, seed);
        prop_assert_eq!(c.frame, FrameSelector::AtLeast(min));
    }

    #[test]
    fn truncated_error_text_stays_utf8(text in "\\PC{0,400}") {
        let mut c = ActionChunk::zeroed();
        c.protocol = PROTOCOL_VERSION;
        c.set_error(Status::BadFrame, &text);
        prop_assert!(c.validate().is_ok());
        prop_assert!(text.starts_with(c.error_text()));
    }
}
