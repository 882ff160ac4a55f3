//! `lmoe bridge`: two bridges on this machine (two namespaces, Zenoh over loopback TCP)
//! stand between an unchanged camera and robot and a server. The robot's chunks equal
//! `lmoe infer` on the camera's image; status and swap cross too; killing and restarting
//! each bridge, and the server, gives `unreachable` answers or transport errors within the
//! deadline, never a hang, and OK chunks again once the process is back.

use std::path::Path;
use std::time::{Duration, Instant};

use lmoe_client::{ActQuery, ClientError, ControlClient, Peer, PolicyClient};
use lmoe_schema::Status;
use lmoe_tests::{
    actions_diff, camera_on, fixture, free_port, infer_tiny, proprio_text, read_jsonl, run_lmoe, tiny_server,
    two_tiny_checkpoints, unique_namespace, wait_for_server, Proc, TempDir,
};

const INSTR: &str = "pick up the red block and place it in the bowl";

struct Link {
    server_ns: String,
    robot_ns: String,
    endpoint: String,
    key: String,
}

impl Link {
    fn new(tag: &str) -> Self {
        let port = free_port();
        Self {
            server_ns: unique_namespace(&format!("{tag}-srv")),
            robot_ns: unique_namespace(&format!("{tag}-rob")),
            endpoint: format!("tcp/127.0.0.1:{port}"),
            key: format!("lmoe/test/{port}"),
        }
    }

    fn server_bridge(&self, logs: &Path, name: &str) -> Proc {
        let args = [
            "bridge",
            "--side",
            "server",
            "--namespace",
            &self.server_ns,
            "--listen",
            &self.endpoint,
            "--key",
            &self.key,
        ];
        Proc::lmoe(name, &[&args[..], &["--timeout", "3s"]].concat(), logs)
    }

    fn robot_bridge(&self, logs: &Path, name: &str) -> Proc {
        self.robot_bridge_with(logs, name, &[])
    }

    fn robot_bridge_with(&self, logs: &Path, name: &str, extra: &[&str]) -> Proc {
        let args = [
            "bridge",
            "--side",
            "robot",
            "--namespace",
            &self.robot_ns,
            "--connect",
            &self.endpoint,
            "--key",
            &self.key,
        ];
        let p = Proc::lmoe(name, &[&args[..], &["--timeout", "3s"], extra].concat(), logs);
        // Status crosses both bridges once the link is up.
        wait_for_server(&self.robot_ns, Duration::from_secs(60));
        p
    }
}

/// One request through the link: its status, or the client error's kind.
fn ask(policy: &mut PolicyClient<'_>) -> Result<(Status, String), String> {
    let proprio = [0.1f32, -0.2, 0.3, 0.0, 0.0, 0.5, -1.0];
    let mut q = ActQuery::new(INSTR, &proprio);
    q.noise_seed = Some(9);
    match policy.request(&q, Duration::from_secs(6)) {
        Ok(r) => Ok((r.status, r.chunk.error_text().to_string())),
        Err(ClientError::Timeout { .. }) => Err("timeout".into()),
        Err(ClientError::ServerGone { .. }) => Err("server_gone".into()),
        Err(ClientError::NoServer { .. }) => Err("no_server".into()),
        Err(e) => Err(e.to_string()),
    }
}

fn until_ok(policy: &mut PolicyClient<'_>, what: &str) {
    let end = Instant::now() + Duration::from_secs(60);
    loop {
        if let Ok((Status::Ok, _)) = ask(policy) {
            return;
        }
        assert!(Instant::now() < end, "{what}: no OK chunk within 60 s");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Two `NS/act_rtc` requests through the bridges: one holding its first 3 rows, one whose
/// prefix starts 2.5 periods (of 1 s) after the frame's capture, held from row 2. The
/// robot-side bridge puts the start in the server's clock; a 1 s period keeps the ping's
/// microseconds of error from moving a row.
fn rtc_crosses(policy: &mut PolicyClient<'_>) {
    let proprio = [0.1f32, -0.2, 0.3, 0.0, 0.0, 0.5, -1.0];
    let t = Duration::from_secs(6);
    let mut q = ActQuery::new(INSTR, &proprio);
    q.noise_seed = Some(5);
    let plain = policy.request(&q, t).expect("a plain reply through the bridges");
    assert_eq!(plain.status, Status::Ok, "{}", plain.chunk.error_text());
    let rows: Vec<Vec<f32>> = plain.chunk.action_rows().unwrap().iter().map(|r| r.to_vec()).collect();
    let (h, d) = (rows.len(), rows[0].len());
    let prefix: Vec<f32> = rows[2..].concat().iter().enumerate().map(|(i, v)| v + 0.3 + 0.01 * i as f32).collect();
    let rtc = |delay, start: Option<u64>| lmoe_client::RtcQuery {
        prefix: &prefix,
        prefix_dim: d,
        delay,
        execution_horizon: None,
        action_period: start.map(|_| Duration::from_secs(1)),
        prefix_start_ns: start,
    };
    q.rtc = Some(rtc(3, None));
    let r = policy.request(&q, t).expect("an act_rtc reply through the bridges");
    assert_eq!(r.status, Status::Ok, "{}", r.chunk.error_text());
    let info = r.rtc.expect("the bridge passes on what was inpainted");
    // Without an execution horizon the overlap is the delay's rows, all held.
    assert_eq!((info.offset, info.delay, info.prefix_rows), (0, 3, 3));
    lmoe_tests::assert_close("held rows", &r.chunk.actions[..3 * d], &prefix[..3 * d], 1e-4);
    let moved = lmoe_tests::max_abs_diff(&r.chunk.actions[..h * d], &rows.concat());
    assert!(moved > 1e-3, "the prefix changed the chunk");

    // The chunk's stamps are back in this host's clock, as the start is.
    let capture = r.chunk.stamps.capture_ns;
    q.frame = lmoe_schema::FrameSelector::AtLeast(r.chunk.frame_sequence);
    q.rtc = Some(rtc(2, Some(capture + 2_500_000_000)));
    let s = policy.request(&q, t).expect("a shifted act_rtc reply");
    assert_eq!(s.status, Status::Ok, "{}", s.chunk.error_text());
    let info = s.rtc.unwrap();
    let lag = (s.chunk.stamps.capture_ns as i128 - capture as i128 - 2_500_000_000).div_euclid(1_000_000_000) + 1;
    assert_eq!(lag, -2, "the frame is well under a second newer");
    assert_eq!((info.offset, info.delay), (2, 2), "{info:?}");
    lmoe_tests::assert_close("held rows at the offset", &s.chunk.actions[2 * d..4 * d], &prefix[..2 * d], 1e-4);
}

/// `lmoe robot` in `ns` for `n` requests (noise seeds from 100): every chunk OK and equal
/// to `lmoe infer` on `frame` within 1e-5; the ledger's rows.
fn robot_gets_what_infer_computes(ns: &str, n: usize, frame: &Path, logs: &Path) -> Vec<serde_json::Value> {
    let ledger = logs.join(format!("ledger-{ns}.jsonl"));
    let count = n.to_string();
    let args = ["robot", "--namespace", ns, "--requests", &count, "--noise-seed", "100", "--instruction", INSTR];
    let mut robot = Proc::lmoe("robot", &[&args[..], &["--ledger", ledger.to_str().unwrap()]].concat(), logs);
    assert!(robot.wait_timeout(Duration::from_secs(120)).expect("robot finished").success());
    let rows = read_jsonl(&ledger);
    assert_eq!(rows.len(), n);
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r["status"], "ok", "{r}");
        let want = infer_tiny(None, frame, INSTR, &proprio_text(&r["proprio"]), 100 + i as u64);
        let d = actions_diff(&r["actions"], &want["actions"]);
        assert!(d < 1e-5, "chunk {i} differs from infer by {d}");
    }
    rows
}

#[test]
fn an_unchanged_camera_and_robot_across_two_bridges_get_what_infer_computes() {
    let tmp = TempDir::new("bridge");
    let logs = tmp.path();
    let link = Link::new("br");
    let ck = tmp.path().join("ck");
    two_tiny_checkpoints(&ck, (41, 42));
    let _server = tiny_server(&link.server_ns, &["--checkpoint-dir", ck.to_str().unwrap()], logs);
    let _sb = link.server_bridge(logs, "bridge-server");
    let mut rb = link.robot_bridge(logs, "bridge-robot");
    let frame = fixture("tiny").join("frame.png");
    // camera_on waits until the server, across the link, has counted a frame.
    let _camera = camera_on(&link.robot_ns, &frame, "30", logs);
    for r in robot_gets_what_infer_computes(&link.robot_ns, 5, &frame, logs) {
        // The stamps are in the robot host's clock: the request went out before the chunk
        // came back, and the frame was captured before the request was answered.
        let s: Vec<u64> = r["stamps_ns"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        assert!(s[2] < s[9] && s[0] < s[8], "{s:?}");
    }
    // Control crosses too: a swap on the server's host, by the name it has there.
    let peer = Peer::new(&link.robot_ns, "bridge-test").unwrap();
    let ctl = ControlClient::new(&peer).unwrap();
    let out = ctl.swap("a.safetensors", true, Duration::from_secs(60)).unwrap();
    let last = out.last.as_ref().unwrap_or_else(|| panic!("only one answer: {}", out.first.message_text()));
    assert_eq!(last.status(), Some(Status::Ok), "{}", last.message_text());
    assert_eq!(ctl.status(Duration::from_secs(10)).unwrap().live_version, 2);
    let (ok, out, err) = run_lmoe(&["status", "--check", "--namespace", &link.robot_ns], &[]);
    assert!(ok && out.contains("checkpoint version 2"), "{out}{err}");
    // The robot side's stop report: frames, the clock offset with its uncertainty, and the
    // five requests' network legs.
    assert!(rb.stop(Duration::from_secs(10)), "the robot's bridge did not stop cleanly");
    let report = std::fs::read_to_string(logs.join("bridge-robot.out")).unwrap();
    assert!(report.contains("sent as raw"), "{report}");
    assert!(report.contains("5 requests forwarded; clock offset") && report.contains(" ns +- "), "{report}");
    assert!(report.contains("network legs of 5 OK requests"), "{report}");
    for leg in ["robot -> bridge", "bridge -> server +-", "server -> bridge +-"] {
        let row = report.lines().find(|l| l.starts_with(leg)).unwrap_or_else(|| panic!("no {leg} row: {report}"));
        assert_eq!(row.split_whitespace().rev().nth(4), Some("5"), "{row}");
    }
}

/// A named camera on the robot's host reaches a server that follows it on the other host:
/// a request naming it gets the chunk `lmoe infer` computes on that camera's pixels, and
/// every stream's sequence comes back as the server saw it.
#[test]
fn a_named_camera_crosses_the_bridges_to_the_stream_the_server_follows() {
    use lmoe_client::ActQuery;
    let tmp = TempDir::new("bridge-cameras");
    let logs = tmp.path();
    let link = Link::new("brcam");
    let _server = tiny_server(&link.server_ns, &["--cameras", "wrist"], logs);
    let _sb = link.server_bridge(logs, "bridge-server");
    let mut rb = link.robot_bridge_with(logs, "bridge-robot", &["--cameras", "wrist"]);
    let front = fixture("tiny").join("frame.png");
    let _front = camera_on(&link.robot_ns, &front, "30", logs);
    let wrist = tmp.path().join("wrist.png");
    image::imageops::flip_horizontal(&image::open(&front).unwrap().to_rgb8()).save(&wrist).unwrap();
    let camera_args = ["camera", "--namespace", &link.robot_ns, "--source", wrist.to_str().unwrap()];
    let _wrist = Proc::lmoe("camera-wrist", &[&camera_args[..], &["--fps", "30", "--camera", "wrist"]].concat(), logs);

    let peer = Peer::new(&link.robot_ns, "bridge-cameras-test").unwrap();
    let mut policy = PolicyClient::new(&peer).unwrap();
    let proprio = [0.0f32; 7];
    let zeros = proprio_text(&serde_json::json!(proprio));
    let end = Instant::now() + Duration::from_secs(60);
    let r = loop {
        let mut q = ActQuery::new(INSTR, &proprio);
        q.noise_seed = Some(7);
        q.camera = "wrist";
        let r = policy.request(&q, Duration::from_secs(6)).expect("a reply through the bridges");
        if r.status == Status::Ok {
            break r;
        }
        assert_eq!(r.status, Status::NoFrame, "{}", r.chunk.error_text());
        assert!(Instant::now() < end, "no wrist frame crossed in 60 s: {}", r.chunk.error_text());
        std::thread::sleep(Duration::from_millis(100));
    };
    let cams = r.chunk.cameras().unwrap();
    assert_eq!(cams[0], ("wrist", r.chunk.frame_sequence), "{cams:?}");
    assert!(cams.iter().any(|c| c.0.is_empty() && c.1 > 0), "the default stream crossed too: {cams:?}");
    let want = infer_tiny(None, &wrist, INSTR, &zeros, 7);
    let got = serde_json::json!(r.chunk.action_rows().unwrap());
    assert!(actions_diff(&got, &want["actions"]) < 1e-5, "the chunk used the wrist's pixels");
    let s = r.chunk.stamps;
    assert!(s.capture_ns > 0 && s.capture_ns < s.response_sent_ns, "the wrist frame's stamp, in this host's clock");

    assert!(rb.stop(Duration::from_secs(10)), "the robot's bridge did not stop cleanly");
    let report = std::fs::read_to_string(logs.join("bridge-robot.out")).unwrap();
    assert!(report.contains("frames of camera 'wrist': "), "{report}");
    // A camera name that cannot be a stream is refused before the link opens.
    let (ok, _, err) = run_lmoe(&["bridge", "--side", "robot", "--connect", &link.endpoint, "--cameras", "a.b"], &[]);
    assert!(!ok && err.contains("--cameras"), "{err}");
}

#[test]
fn killed_bridges_and_server_give_unreachable_or_errors_in_time_then_ok_again() {
    let tmp = TempDir::new("bridge-faults");
    let logs = tmp.path();
    let link = Link::new("brf");
    let mut server = tiny_server(&link.server_ns, &["--max-frame-age", "60000ms"], logs);
    let mut sb = link.server_bridge(logs, "bridge-server-1");
    let mut rb = link.robot_bridge(logs, "bridge-robot-1");
    let _camera = camera_on(&link.robot_ns, &fixture("tiny").join("frame.png"), "30", logs);
    let peer = Peer::new(&link.robot_ns, "bridge-faults").unwrap();
    let mut policy = PolicyClient::new(&peer).unwrap();
    until_ok(&mut policy, "at start");

    // 0. A real-time chunking request (NS/act_rtc) crosses too: its held rows come back
    // equal to its prefix, at the row its start tick names, and plain requests go on.
    rtc_crosses(&mut policy);
    until_ok(&mut policy, "after act_rtc requests");

    // 1. The server host's bridge dies: the robot side answers `unreachable` at its deadline.
    sb.signal(libc::SIGKILL);
    let _ = sb.wait_timeout(Duration::from_secs(10));
    let t = Instant::now();
    let got = ask(&mut policy);
    assert!(t.elapsed() < Duration::from_secs(6), "answered in {:?}", t.elapsed());
    match got {
        Ok((Status::Unreachable, msg)) => assert!(msg.contains("no answer from the server's host"), "{msg}"),
        other => panic!("with the server's bridge dead: {other:?}"),
    }
    let _sb2 = link.server_bridge(logs, "bridge-server-2");
    until_ok(&mut policy, "after the server's bridge restarted");

    // 2. The robot host's bridge dies: the robot's own client notices (server gone or a
    // timeout), and finds the restarted bridge by itself.
    rb.signal(libc::SIGKILL);
    let _ = rb.wait_timeout(Duration::from_secs(10));
    let t = Instant::now();
    let got = ask(&mut policy);
    assert!(t.elapsed() < Duration::from_secs(8), "answered in {:?}", t.elapsed());
    assert!(matches!(got.as_ref().map_err(|e| e.as_str()), Err("server_gone" | "timeout" | "no_server")), "{got:?}");
    let _rb2 = link.robot_bridge(logs, "bridge-robot-2");
    until_ok(&mut policy, "after the robot's bridge restarted");

    // 3. The server dies: the server host's bridge answers for it.
    server.signal(libc::SIGKILL);
    let _ = server.wait_timeout(Duration::from_secs(10));
    let t = Instant::now();
    let got = ask(&mut policy);
    assert!(t.elapsed() < Duration::from_secs(8), "answered in {:?}", t.elapsed());
    match got {
        Ok((Status::Unreachable, msg)) => assert!(msg.contains("bridge (server host"), "{msg}"),
        other => panic!("with the server dead: {other:?}"),
    }
    let _server2 = tiny_server(&link.server_ns, &["--max-frame-age", "60000ms"], logs);
    until_ok(&mut policy, "after the server restarted");
}

#[test]
fn a_plain_tcp_endpoint_beyond_loopback_is_refused() {
    let (ok, _, err) = run_lmoe(&["bridge", "--side", "server", "--listen", "tcp/0.0.0.0:7447"], &[]);
    assert!(!ok && err.contains("not loopback") && err.contains("tls/"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    let (ok, _, err) = run_lmoe(&["bridge", "--side", "robot"], &[]);
    assert!(!ok && err.contains("give --listen or --connect"), "{err}");
}

/// A CA, and a server and a client certificate it signed (for `localhost` and 127.0.0.1),
/// made with the `openssl` command; `None` (the test skips, saying so) without it.
fn certificates(dir: &Path) -> Option<()> {
    let run = |args: &[&str]| {
        std::process::Command::new("openssl").args(args).current_dir(dir).output().is_ok_and(|o| o.status.success())
    };
    if !run(&["version"]) {
        eprintln!("SKIPPED: no openssl command to make test certificates");
        return None;
    }
    let subj = |cn: &str| format!("/CN={cn}");
    assert!(run(&[
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        &subj("lmoe-test-ca")
    ]));
    std::fs::write(dir.join("san.ext"), "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n")
        .unwrap();
    for n in ["server", "client"] {
        let (key, csr, pem) = (format!("{n}.key"), format!("{n}.csr"), format!("{n}.pem"));
        assert!(run(&[
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            &key,
            "-out",
            &csr,
            "-subj",
            &subj("localhost")
        ]));
        assert!(run(&[
            "x509",
            "-req",
            "-in",
            &csr,
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-out",
            &pem,
            "-days",
            "2",
            "-extfile",
            "san.ext",
        ]));
    }
    Some(())
}

#[test]
fn a_mutual_tls_link_serves_and_a_bridge_without_a_certificate_gets_nothing() {
    let tmp = TempDir::new("bridge-tls");
    let logs = tmp.path();
    if certificates(logs).is_none() {
        return;
    }
    let p = |f: &str| logs.join(f).to_str().unwrap().to_string();
    let tls = |extra: &str| {
        format!("{{ transport: {{ link: {{ tls: {{ root_ca_certificate: \"{}\", {extra} }} }} }} }}", p("ca.pem"))
    };
    let server_cfg = logs.join("server.json5");
    std::fs::write(
        &server_cfg,
        tls(&format!(
            "listen_private_key: \"{}\", listen_certificate: \"{}\", enable_mtls: true",
            p("server.key"),
            p("server.pem")
        )),
    )
    .unwrap();
    let robot_cfg = logs.join("robot.json5");
    std::fs::write(
        &robot_cfg,
        tls(&format!(
            "connect_private_key: \"{}\", connect_certificate: \"{}\", enable_mtls: true",
            p("client.key"),
            p("client.pem")
        )),
    )
    .unwrap();
    let stranger_cfg = logs.join("stranger.json5");
    std::fs::write(&stranger_cfg, tls("enable_mtls: true")).unwrap();

    let port = free_port();
    let ep = format!("tls/localhost:{port}");
    let key = format!("lmoe/test/tls/{port}");
    let (server_ns, robot_ns, stranger_ns) =
        (unique_namespace("tls-srv"), unique_namespace("tls-rob"), unique_namespace("tls-str"));
    let _server = tiny_server(&server_ns, &[], logs);
    let bridge = |name: &str, side: &str, ns: &str, flag: &str, cfg: &Path| {
        let args = ["bridge", "--side", side, "--namespace", ns, flag, &ep, "--key", &key, "--zenoh-config"];
        Proc::lmoe(name, &[&args[..], &[cfg.to_str().unwrap()]].concat(), logs)
    };
    let _sb = bridge("bridge-server", "server", &server_ns, "--listen", &server_cfg);
    let _rb = bridge("bridge-robot", "robot", &robot_ns, "--connect", &robot_cfg);
    // The robot's bridge holds a certificate the server's trusts: status crosses (once the
    // link is up; Zenoh retries the connection every few seconds).
    let end = Instant::now() + Duration::from_secs(60);
    loop {
        let (ok, out, err) = run_lmoe(&["status", "--check", "--namespace", &robot_ns, "--timeout", "3s"], &[]);
        if ok {
            assert!(out.contains("checkpoint version 1"), "{out}");
            break;
        }
        assert!(Instant::now() < end, "no status across the TLS link in 60 s: {err}");
        std::thread::sleep(Duration::from_millis(500));
    }
    // A bridge without a client certificate is not let in: nothing crosses.
    let _stranger = bridge("bridge-stranger", "robot", &stranger_ns, "--connect", &stranger_cfg);
    std::thread::sleep(Duration::from_secs(3));
    let (ok, _, err) = run_lmoe(&["status", "--check", "--namespace", &stranger_ns, "--timeout", "5s"], &[]);
    assert!(!ok && err.contains("not serving"), "{err}");
}

/// The script run as the root of a new user, network, PID and mount namespace (its own
/// /proc, so that nsenter finds its children by pid): it joins this
/// namespace to a second network namespace by a veth pair (10.213.0.1 here, 10.213.0.2
/// there), starts the server and the server's bridge there and the robot's bridge here, and
/// waits. Killing `unshare` kills everything it started (the PID namespace goes with it).
const NETNS_SCRIPT: &str = r#"
set -e
ip link set lo up
unshare -n sleep 600 & HOLD=$!
sleep 0.3
ip link add lmoe0 type veth peer name lmoe1
ip link set lmoe1 netns "$HOLD"
ip addr add 10.213.0.1/24 dev lmoe0
ip link set lmoe0 up
nsenter -t "$HOLD" -n sh -c 'ip link set lo up; ip addr add 10.213.0.2/24 dev lmoe1; ip link set lmoe1 up'
THERE="nsenter -t $HOLD -n"
EP="tcp/10.213.0.2:7447"
$THERE "$LMOE" serve --namespace "$SNS" --backbone tiny >"$LOGS/ns-server.out" 2>"$LOGS/ns-server.err" &
$THERE "$LMOE" bridge --side server --namespace "$SNS" --listen "$EP" --allow-insecure-remote --key lmoe/netns \
    >"$LOGS/ns-bridge-server.out" 2>"$LOGS/ns-bridge-server.err" &
# Without --allow-insecure-remote a plain tcp endpoint off loopback is refused.
if "$LMOE" bridge --side robot --namespace "$RNS" --connect "$EP" 2>"$LOGS/ns-refused.err"; then exit 7; fi
"$LMOE" bridge --side robot --namespace "$RNS" --connect "$EP" --allow-insecure-remote --key lmoe/netns \
    --compress png --timeout 3s >"$LOGS/ns-bridge-robot.out" 2>"$LOGS/ns-bridge-robot.err" &
# The test drops and restores the link by writing `down` or `up` into this pipe.
mkfifo "$LOGS/link"
echo "namespaces ready"
while true; do
    while read -r state; do ip link set lmoe0 "$state"; echo "link $state"; done <"$LOGS/link"
done
"#;

/// Whether this machine lets an unprivileged test make user, network and PID namespaces
/// and a veth pair (containers often do not).
fn netns_allowed() -> Result<(), String> {
    let out = std::process::Command::new("unshare")
        .args([
            "-r",
            "-n",
            "-p",
            "-f",
            "--mount-proc",
            "sh",
            "-c",
            "ip link add t0 type veth peer name t1 && nsenter --help",
        ])
        .output()
        .map_err(|e| format!("no unshare command: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(String::from_utf8_lossy(&out.stderr).trim().to_string())
    }
}

#[test]
fn a_link_between_two_network_namespaces_over_a_veth_pair_serves_the_unchanged_robot() {
    if let Err(why) = netns_allowed() {
        eprintln!("SKIPPED: this machine does not allow network namespaces for this user: {why}");
        return;
    }
    let tmp = TempDir::new("bridge-netns");
    let logs = tmp.path();
    let (sns, rns) = (unique_namespace("netns-srv"), unique_namespace("netns-rob"));
    let exe = lmoe_tools::child::lmoe_exe().unwrap();
    let err = std::fs::File::create(logs.join("netns.err")).unwrap();
    let out = std::fs::File::create(logs.join("netns.out")).unwrap();
    let child = std::process::Command::new("unshare")
        .args(["-r", "-n", "-p", "-f", "--mount-proc", "--kill-child", "sh", "-c", NETNS_SCRIPT])
        .env("LMOE", &exe)
        .env("SNS", &sns)
        .env("RNS", &rns)
        .env("LOGS", logs)
        .env("RUST_LOG", "info")
        .stdout(out)
        .stderr(err)
        .spawn()
        .unwrap();
    let mut ns = Proc::new("netns", child);
    // Status crosses from this network namespace (the camera's and robot's) once the
    // robot's bridge, in the first new namespace, reaches the server's, in the second.
    let end = Instant::now() + Duration::from_secs(90);
    loop {
        let (ok, out, _) = run_lmoe(&["status", "--check", "--namespace", &rns, "--timeout", "2s"], &[]);
        if ok {
            assert!(out.contains("checkpoint version 1"), "{out}");
            break;
        }
        let gone = ns.child.try_wait().unwrap();
        let log = |f: &str| std::fs::read_to_string(logs.join(f)).unwrap_or_default();
        assert!(
            gone.is_none() && Instant::now() < end,
            "no status across the namespaces ({gone:?}): {}{}{}",
            log("netns.err"),
            log("ns-bridge-robot.err"),
            log("ns-bridge-server.err")
        );
        std::thread::sleep(Duration::from_millis(500));
    }
    let refused = std::fs::read_to_string(logs.join("ns-refused.err")).unwrap();
    assert!(refused.contains("not loopback"), "{refused}");
    let frame = fixture("tiny").join("frame.png");
    let _camera = camera_on(&rns, &frame, "30", logs);
    // PNG is lossless: the chunks are what infer computes on the camera's image.
    robot_gets_what_infer_computes(&rns, 3, &frame, logs);

    // The link drops (the veth goes down; no process dies): requests get `unreachable` at
    // the robot side's deadline, then OK again once it is back.
    let link = |state: &str| std::fs::write(logs.join("link"), format!("{state}\n")).unwrap();
    let peer = Peer::new(&rns, "netns-test").unwrap();
    let mut policy = PolicyClient::new(&peer).unwrap();
    until_ok(&mut policy, "before the link dropped");
    link("down");
    let t = Instant::now();
    match ask(&mut policy) {
        Ok((Status::Unreachable, msg)) => assert!(msg.contains("no answer from the server's host"), "{msg}"),
        other => panic!("with the link down: {other:?}"),
    }
    assert!(t.elapsed() < Duration::from_secs(6), "answered in {:?}", t.elapsed());
    link("up");
    until_ok(&mut policy, "after the link came back");

    ns.signal(libc::SIGKILL);
    assert!(ns.wait_timeout(Duration::from_secs(10)).is_some(), "unshare did not exit");
    // Everything in the namespaces went with it: the status no longer crosses.
    std::thread::sleep(Duration::from_secs(1));
    let (ok, _, _) = run_lmoe(&["status", "--check", "--namespace", &rns, "--timeout", "2s"], &[]);
    assert!(!ok, "a bridge outlived its namespace");
}
