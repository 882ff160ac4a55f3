//! Bad input, one case per class, each answered with its status code and a readable
//! message, while the next good request is served normally.

use std::time::Duration;

use lmoe_client::{monotonic_ns, ActQuery, CameraPublisher, ControlClient, FrameGeometry, Peer, PolicyClient};
use lmoe_schema::{
    ActRequest, ControlOp, ControlRequest, FrameHeader, FrameSelector, PixelFormat, Pod, Status, PROTOCOL_VERSION,
};
use lmoe_tests::{broken_checkpoints, fixture, tiny_server, unique_namespace, TempDir};

const GOOD: &str = "put the block in the bowl";
const P7: [f32; 7] = [0.0, 0.1, -0.1, 0.2, 0.0, 0.3, -0.2];

/// A change to a frame header.
type HeaderEdit = Box<dyn FnOnce(&mut FrameHeader)>;

struct Rig<'p> {
    policy: PolicyClient<'p>,
    camera: CameraPublisher,
    pixels: Vec<u8>,
    geom: FrameGeometry,
}

impl Rig<'_> {
    fn good_frame(&mut self) {
        let px = &self.pixels;
        self.camera
            .publish(self.geom, None, |buf| {
                for (d, s) in buf.iter_mut().zip(px) {
                    d.write(*s);
                }
            })
            .unwrap();
        std::thread::sleep(Duration::from_millis(30));
    }

    fn raw_frame(&mut self, edit: impl FnOnce(&mut FrameHeader), len: usize) {
        let mut h = FrameHeader::zeroed();
        h.protocol = PROTOCOL_VERSION;
        h.format = PixelFormat::Rgb8 as u32;
        h.sequence = self.camera.next_sequence() + 1000;
        h.capture_ns = monotonic_ns();
        h.publish_ns = h.capture_ns;
        h.width = self.geom.width;
        h.height = self.geom.height;
        h.stride = self.geom.stride;
        edit(&mut h);
        self.camera.publish_with_header(h, &self.pixels[..len]).unwrap();
        std::thread::sleep(Duration::from_millis(30));
    }

    fn ask(&mut self, q: &ActQuery<'_>) -> (Status, String) {
        let r = self.policy.request(q, Duration::from_secs(30)).unwrap();
        (r.status, r.chunk.error_text().to_string())
    }

    fn ask_raw(&mut self, req: ActRequest) -> (Status, String) {
        let id = self.policy.send_raw(req).unwrap();
        let r = self.policy.wait_for(id, Duration::from_secs(30)).unwrap();
        (r.status, r.chunk.error_text().to_string())
    }

    fn expect_ok(&mut self, after: &str) {
        self.expect_ok_with(&P7, after);
    }

    fn expect_ok_with(&mut self, proprio: &[f32], after: &str) {
        self.good_frame();
        let (s, m) = self.ask(&ActQuery::new(GOOD, proprio));
        assert_eq!(s, Status::Ok, "the good request after '{after}' failed: {m}");
    }
}

fn good_req() -> ActRequest {
    let mut r = ActRequest::zeroed();
    r.set_instruction(GOOD).unwrap();
    r.set_proprio(&P7).unwrap();
    r
}

#[test]
fn each_bad_input_class_gets_its_status_and_the_next_request_is_served() {
    let tmp = TempDir::new("bad-input");
    let ckdir = tmp.path().join("ck");
    std::fs::create_dir_all(&ckdir).unwrap();
    let broken = broken_checkpoints(&ckdir, &tmp.path().join("outside.safetensors"));
    let ns = unique_namespace("bad");
    let _server =
        tiny_server(&ns, &["--max-frame-age", "3000ms", "--checkpoint-dir", ckdir.to_str().unwrap()], tmp.path());
    let peer = Peer::new(&ns, "test-bad").unwrap();
    let img = image::open(fixture("tiny").join("frame.png")).unwrap().to_rgb8();
    let geom = FrameGeometry::packed(img.width(), img.height(), PixelFormat::Rgb8);
    let mut rig = Rig {
        policy: PolicyClient::new(&peer).unwrap(),
        camera: CameraPublisher::new(&peer, geom.bytes()).unwrap(),
        pixels: img.into_raw(),
        geom,
    };

    // No frame yet.
    let (s, m) = rig.ask(&ActQuery::new(GOOD, &P7));
    assert_eq!(s, Status::NoFrame, "{m}");
    assert!(m.contains("no frame"), "{m}");
    rig.good_frame();
    rig.expect_ok("no frame");

    // Frames: wrong size, stride, format; empty.
    let full = rig.pixels.len();
    let cases: Vec<(&str, HeaderEdit, usize, &str)> = vec![
        ("wrong frame size", Box::new(|h: &mut FrameHeader| h.height += 10), full, "needs"),
        ("short payload", Box::new(|_: &mut FrameHeader| {}), full / 2, "needs"),
        ("wrong stride", Box::new(|h: &mut FrameHeader| h.stride = h.width * 2), full, "stride"),
        ("wrong format", Box::new(|h: &mut FrameHeader| h.format = 7), full, "format"),
        ("empty frame", Box::new(|h: &mut FrameHeader| h.width = 0), 0, "empty"),
        ("frame protocol", Box::new(|h: &mut FrameHeader| h.protocol = 99), full, "protocol"),
    ];
    for (what, edit, len, word) in cases {
        rig.raw_frame(edit, len);
        let (s, m) = rig.ask(&ActQuery::new(GOOD, &P7));
        assert_eq!(s, Status::BadFrame, "{what}: {m}");
        assert!(m.contains(word), "{what}: '{m}' should mention '{word}'");
        rig.good_frame();
        rig.expect_ok(what);
    }
    // A stale frame: captured long ago (the camera stopped), and a too-old sequence.
    rig.raw_frame(|h| h.capture_ns = monotonic_ns() - 10_000_000_000, full);
    let (s, m) = rig.ask(&ActQuery::new(GOOD, &P7));
    assert_eq!(s, Status::StaleFrame, "{m}");
    assert!(m.contains("old"), "{m}");
    rig.good_frame();
    let mut q = ActQuery::new(GOOD, &P7);
    q.frame = FrameSelector::AtLeast(1_000_000);
    let (s, m) = rig.ask(&q);
    assert_eq!(s, Status::StaleFrame, "{m}");
    let mut q = ActQuery::new(GOOD, &P7);
    q.max_frame_age = Some(Duration::from_nanos(1));
    assert_eq!(rig.ask(&q).0, Status::StaleFrame, "a request's own tighter bound applies");
    rig.expect_ok("stale frame");

    // Proprio.
    for (what, p) in [
        ("NaN proprio", vec![0.0, f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0]),
        ("infinite proprio", vec![0.0, 0.0, f32::INFINITY, 0.0, 0.0, 0.0, 0.0]),
        // Finite but beyond the accepted magnitude: normalisation would overflow inside
        // the model, so it is refused up front rather than answered as a model failure.
        ("huge proprio", vec![0.0, 3e38, 0.0, 0.0, 0.0, 0.0, 0.0]),
        ("proprio just over the bound", vec![0.0, 0.0, 0.0, -1.5 * lmoe_schema::PROPRIO_ABS_MAX, 0.0, 0.0, 0.0]),
        ("wrong proprio length", vec![0.0; 6]),
    ] {
        let (s, m) = rig.ask(&ActQuery::new(GOOD, &p));
        assert_eq!(s, Status::BadProprio, "{what}: {m}");
        assert!(m.contains("proprio"), "{what}: {m}");
        rig.expect_ok(what);
    }
    rig.expect_ok_with(&[0.0, 0.0, lmoe_schema::PROPRIO_ABS_MAX, 0.0, 0.0, 0.0, 0.0], "proprio at the bound");
    let mut r = good_req();
    r.proprio_len = 40;
    let (s, m) = rig.ask_raw(r);
    assert_eq!(s, Status::BadProprio, "proprio_len over the bound: {m}");
    rig.expect_ok("proprio_len");

    // Instructions.
    let long = "pick ".repeat(100);
    for (what, text) in
        [("empty instruction", ""), ("whitespace instruction", "   "), ("overlong instruction", long.as_str())]
    {
        let (s, m) = rig.ask(&ActQuery::new(text, &P7));
        assert_eq!(s, Status::BadInstruction, "{what}: {m}");
        assert!(m.contains("instruction"), "{what}: {m}");
        rig.expect_ok(what);
    }
    let mut r = good_req();
    r.instruction[..4].copy_from_slice(&[0xff, 0xfe, 0x80, 0x41]);
    r.instruction_len = 4;
    let (s, m) = rig.ask_raw(r);
    assert_eq!(s, Status::BadInstruction, "invalid UTF-8: {m}");
    assert!(m.contains("UTF-8"), "{m}");
    let mut r = good_req();
    r.instruction_len = 4000;
    assert_eq!(rig.ask_raw(r).0, Status::BadInstruction, "instruction_len over the bound");
    rig.expect_ok("invalid UTF-8");

    // Protocol and codes.
    let mut r = good_req();
    r.protocol = 7;
    let (s, m) = rig.ask_raw(r);
    assert_eq!(s, Status::ProtocolMismatch, "{m}");
    assert!(m.contains("protocol version 7"), "{m}");
    let mut r = good_req();
    r.frame_selector = 9;
    assert_eq!(rig.ask_raw(r).0, Status::BadRequest, "unknown frame selector");
    rig.expect_ok("protocol mismatch");

    // Control: unknown operation, protocol mismatch, broken checkpoints.
    let ctl = ControlClient::new(&peer).unwrap();
    let mut req = ControlRequest::new(ControlOp::Status, 1, "").unwrap();
    req.op = 77;
    let r = ctl.call_raw(req, 1, Duration::from_secs(10)).unwrap();
    assert_eq!(r[0].status(), Some(Status::UnknownOperation), "{}", r[0].message_text());
    let mut req = ControlRequest::new(ControlOp::Status, 2, "").unwrap();
    req.protocol = 0;
    let r = ctl.call_raw(req, 1, Duration::from_secs(10)).unwrap();
    assert_eq!(r[0].status(), Some(Status::ProtocolMismatch), "{}", r[0].message_text());
    for (what, path) in &broken {
        let out = ctl.swap(path.to_str().unwrap(), true, Duration::from_secs(60)).unwrap();
        let r = out.last.as_ref().unwrap_or(&out.first);
        let want =
            if *what == "outside the allowed directory" { Status::PathNotAllowed } else { Status::BadCheckpoint };
        assert_eq!(r.status(), Some(want), "{what}: {}", r.message_text());
        assert!(!r.message_text().is_empty(), "{what}: a readable reason");
        assert_eq!(r.live_version, 1, "{what}: the start-up checkpoint keeps serving");
        rig.expect_ok(what);
    }
}

#[test]
fn the_wire_bound_on_proprio_is_the_models() {
    assert_eq!(lmoe_schema::PROPRIO_ABS_MAX, lmoe_model::PROPRIO_ABS_MAX);
}
