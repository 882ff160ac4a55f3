//! `lmoe bridge --side openpi` driven by the real `openpi-client` wheel (PyPI), as robot code
//! written for openpi talks to it: chunks equal `lmoe infer`, a Runtime with
//! ActionChunkBroker runs end to end, eight clients at once, every bad input class by its
//! message, killed clients and a killed server.
//!
//! Skips when Python with openpi_client is missing, unless LMOE_REQUIRE_PYTHON is set (as
//! `.ci/run` does), where it fails instead.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use lmoe_tests::{
    actions_diff, infer_tiny, python_with, repo_root, tiny_server, unique_namespace, Proc, PythonNeed, TempDir,
};

const NEED: PythonNeed<'static> = PythonNeed::of(&["openpi_client", "websockets", "tree", "PIL"]);

/// Start the gateway for `ns` with `extra` flags on a port the kernel chooses (`--listen
/// 127.0.0.1:0`, so no other test's gateway can hold it); wait until it says it is ready,
/// then (without TLS) until `/healthz` on the port it announced says OK (its server
/// answers). Returns it and that port.
fn gateway(ns: &str, extra: &[&str], logs: &Path, name: &str) -> (Proc, u16) {
    let mut args = vec!["bridge", "--side", "openpi", "--namespace", ns, "--listen", "127.0.0.1:0"];
    args.extend_from_slice(extra);
    let p = Proc::lmoe(name, &args, logs);
    let tls = extra.contains(&"--tls-cert");
    let scheme = if tls { "wss://127.0.0.1:" } else { "ws://127.0.0.1:" };
    let end = Instant::now() + Duration::from_secs(60);
    let mut port = None;
    while Instant::now() < end {
        let out = std::fs::read_to_string(logs.join(format!("{name}.out"))).unwrap_or_default();
        if port.is_none() && out.contains("lmoe bridge: ready") {
            let announced = out.split_once(scheme).and_then(|(_, rest)| rest.split(' ').next());
            let n = announced.and_then(|p| p.parse::<u16>().ok());
            let n = n.unwrap_or_else(|| panic!("the gateway announced no {scheme}PORT:\n{out}"));
            assert_ne!(n, 0, "the gateway announced port 0, not the one it bound");
            port = Some(n);
        }
        if let Some(n) = port {
            if tls || healthz(n).is_some_and(|r| r.starts_with("HTTP/1.1 200")) {
                return (p, n);
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let err = std::fs::read_to_string(logs.join(format!("{name}.err"))).unwrap_or_default();
    panic!("the gateway did not become healthy in 60 s (port {port:?}):\n{err}");
}

fn healthz(port: u16) -> Option<String> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").ok()?;
    let mut out = String::new();
    s.read_to_string(&mut out).ok()?;
    Some(out)
}

fn check(py: &str, args: &[&str]) -> serde_json::Value {
    check_with(py, args, &[])
}

fn check_with(py: &str, args: &[&str], env: &[(&str, &str)]) -> serde_json::Value {
    let out = Command::new(py)
        .arg(repo_root().join("tests/python/openpi_check.py"))
        .args(args)
        .envs(env.iter().copied())
        .output()
        .expect("run openpi_check.py");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "openpi_check.py {args:?} failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {stdout}"))
}

fn error_of(v: &serde_json::Value) -> &str {
    v["error"].as_str().unwrap_or_else(|| panic!("no error in {v}"))
}

/// The three chunks of openpi_check.py's `cases` (in `r`, their images in `work`) each equal
/// `lmoe infer` on the same image, instruction, state and seed; returns them.
fn assert_cases_equal_infer<'a>(r: &'a serde_json::Value, work: &Path, what: &str) -> &'a Vec<serde_json::Value> {
    let cases = r["cases"].as_array().expect("cases");
    assert_eq!(cases.len(), 3, "{what}");
    for c in cases {
        let proprio = c["state"].as_array().unwrap().iter().map(|x| format!("{}", x.as_f64().unwrap() as f32));
        let proprio = proprio.collect::<Vec<_>>().join(",");
        let png = work.join(c["png"].as_str().unwrap());
        let want = infer_tiny(None, &png, c["prompt"].as_str().unwrap(), &proprio, c["seed"].as_u64().unwrap());
        let diff = actions_diff(&c["actions"], &want["actions"]);
        assert!(diff < 1e-5, "{what}, case {}: the openpi chunk differs from infer by {diff}", c["png"]);
    }
    cases
}

#[test]
fn openpi_clients_get_the_chunks_infer_computes_and_every_bad_input_its_reason() {
    let Some(py) = python_with(&NEED) else { return };
    let tmp = TempDir::new("openpi");
    let ns = unique_namespace("openpi");
    let _server = tiny_server(&ns, &["--cameras", "a,b,c"], tmp.path());
    let extra =
        ["--cameras", "a,b,c", "--max-message-bytes", "1000000", "--handshake-timeout", "1s", "--idle-timeout", "2s"];
    let (_gw, port) = gateway(&ns, &extra, tmp.path(), "gateway");
    let work = tmp.path().to_str().expect("UTF-8");
    let r = check(&py, &["main", "127.0.0.1", &port.to_string(), work]);

    let md = &r["metadata"];
    assert_eq!(md["server"], "lmoe", "{md}");
    assert_eq!(md["reachable"], true, "{md}");
    assert_eq!(md["checkpoint_version"], 1, "{md}");
    assert_eq!(md["state_dim"], 7, "{md}");
    let (horizon, dim) = (md["action_horizon"].as_u64().unwrap(), md["action_dim"].as_u64().unwrap());

    // Each chunk equals `lmoe infer` on the same image, instruction, state and seed.
    let cases = assert_cases_equal_infer(&r, tmp.path(), "--wait sleep");
    for c in cases {
        assert_eq!(c["dtype"], "float32");
        let rows = c["actions"].as_array().unwrap();
        assert_eq!((rows.len() as u64, rows[0].as_array().unwrap().len() as u64), (horizon, dim));
        assert!(c["server_timing"]["infer_ms"].as_f64().unwrap() > 0.0, "{c}");
        assert_eq!(c["lmoe"]["checkpoint_version"], 1, "{c}");
        assert!(!c["lmoe"]["experts"].as_array().unwrap().is_empty(), "{c}");
        assert!(c["lmoe"]["stamps_ns"]["denoise_done"].as_u64().unwrap() > 0, "{c}");
    }
    assert!(
        cases[1]["server_timing"]["prev_total_ms"].as_f64().is_some(),
        "the second request reports the first's total"
    );

    let conc = &r["concurrent"];
    assert_eq!(conc["answered"], 8, "{conc}");
    assert_eq!(conc["distinct"], 8, "{conc}");
    assert!(
        conc["equal_to_sequential"].as_array().unwrap().iter().all(|b| b == true),
        "a concurrent chunk was another's: {conc}"
    );

    let rt = &r["runtime"];
    assert_eq!(rt["applied"], 12, "{rt}");
    let steps = rt["steps"].as_u64().unwrap();
    assert_eq!(rt["chunks"].as_u64().unwrap(), 12u64.div_ceil(steps), "{rt}");
    assert_eq!(rt["rows_match"], true, "{rt}");

    let bad = &r["bad"];
    for (class, want) in [
        ("missing_key", "no 'observation/image' in the observation"),
        ("float_image", "float32: want uint8"),
        ("wrong_shape", "want (H, W, 3) or (3, H, W)"),
        ("nan_state", "'observation/state'[1] is NaN"),
        ("wrong_state_dim", "proprio"),
        ("missing_prompt", "no 'prompt' in the observation"),
        ("overlong_prompt", "600 bytes: at most 512"),
        ("oversized", "message too large"),
        ("tiny_image", "bad_frame"),
        ("not_msgpack", "not msgpack"),
        ("text_frame", "binary frames"),
    ] {
        let v = &bad[class];
        let e = error_of(v);
        assert!(e.contains(want), "{class}: '{e}' does not say '{want}'");
        if v.get("closed").is_some() {
            assert_eq!(v["closed"], true, "{class}: the connection closes after the error, as openpi's server does");
        }
    }
    assert_eq!(r["after_killed_client"], serde_json::json!([horizon, dim]));
    let slow = &r["slow_head"];
    assert!(slow["closed_after_s"].as_f64().unwrap() < 10.0, "a request head that never ends is closed: {slow}");
    let quiet = r["quiet_closed_after_s"].as_f64().expect("a quiet WebSocket is closed");
    assert!((1.5..15.0).contains(&quiet), "closed after {quiet} s (--idle-timeout 2s)");
    assert_eq!(r["healthz"], serde_json::json!([200, "OK\n"]));
    assert_eq!(r["still_serving"], serde_json::json!([horizon, dim]));
}

/// `--wait spin` and `--wait hybrid`: the gateway waits otherwise, and computes the same:
/// chunks equal to `lmoe infer`, through a gateway in each mode.
#[test]
fn every_wait_mode_serves_the_chunks_infer_computes() {
    let Some(py) = python_with(&NEED) else { return };
    let tmp = TempDir::new("openpi-wait");
    let ns = unique_namespace("openpi-wait");
    let _server = tiny_server(&ns, &[], tmp.path());
    for mode in ["spin", "hybrid:200us"] {
        let (mut gw, port) = gateway(&ns, &["--wait", mode], tmp.path(), "gateway-wait");
        let work = tmp.path().to_str().expect("UTF-8");
        let r = check(&py, &["cases", "127.0.0.1", &port.to_string(), work]);
        assert_cases_equal_infer(&r, tmp.path(), &format!("--wait {mode}"));
        gw.stop(Duration::from_secs(5));
    }
    let (ok, _, err) = lmoe_tests::run_lmoe(
        &["bridge", "--side", "openpi", "--namespace", &ns, "--listen", "127.0.0.1:0", "--wait", "busy"],
        &[],
    );
    assert!(!ok && err.contains("expected sleep, spin, hybrid"), "{err}");
}

#[test]
fn the_api_key_and_the_rate_limit_are_enforced() {
    let Some(py) = python_with(&NEED) else { return };
    let tmp = TempDir::new("openpi-guarded");
    let ns = unique_namespace("openpi-key");
    let _server = tiny_server(&ns, &[], tmp.path());
    let (_gw, port) = gateway(&ns, &["--api-key", "s3cret-key", "--max-rate", "2"], tmp.path(), "gateway");
    let r = check(&py, &["guarded", "127.0.0.1", &port.to_string()]);
    assert_eq!(r["no_key"], 401, "{r}");
    assert_eq!(r["wrong_key"], 401, "{r}");
    assert!(r["with_key"].is_array(), "{r}");
    let rate = r["rate"].as_str().unwrap();
    assert!(rate.contains("over 2 observations per second"), "{rate}");
    // Beyond loopback without TLS the gateway does not start.
    let (ok, _, err) =
        lmoe_tests::run_lmoe(&["bridge", "--side", "openpi", "--namespace", &ns, "--listen", "0.0.0.0:1"], &[]);
    assert!(!ok && err.contains("not loopback") && err.contains("--tls-cert"), "{err}");
}

#[test]
fn tls_serves_wss_with_the_given_certificate() {
    let Some(py) = python_with(&NEED) else { return };
    if Command::new("openssl").arg("version").output().is_err() {
        assert!(std::env::var("LMOE_REQUIRE_PYTHON").is_err(), "LMOE_REQUIRE_PYTHON is set and openssl is missing");
        eprintln!("SKIPPED: no openssl to make the test certificate");
        return;
    }
    let tmp = TempDir::new("openpi-tls");
    let (cert, key) = (tmp.path().join("cert.pem"), tmp.path().join("key.pem"));
    let made = Command::new("openssl")
        .args(["req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-days", "1"])
        .args(["-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost"])
        .args(["-keyout", key.to_str().unwrap(), "-out", cert.to_str().unwrap()])
        .output()
        .expect("openssl");
    assert!(made.status.success(), "openssl: {}", String::from_utf8_lossy(&made.stderr));
    let ns = unique_namespace("openpi-tls");
    let _server = tiny_server(&ns, &[], tmp.path());
    let (c, k) = (cert.to_str().unwrap(), key.to_str().unwrap());
    let (_gw, port) = gateway(&ns, &["--tls-cert", c, "--tls-key", k], tmp.path(), "gateway");
    let r = check_with(&py, &["tls", "127.0.0.1", &port.to_string()], &[("SSL_CERT_FILE", c)]);
    assert!(r["shape"].is_array(), "{r}");
    assert_ne!(r["plain"], "connected", "a plain WebSocket on the TLS port: {r}");
    // A key that is not the certificate's is refused at start, in one line.
    let other = tmp.path().join("other.pem");
    let made = Command::new("openssl")
        .args(["genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", other.to_str().unwrap()])
        .output()
        .expect("openssl");
    assert!(made.status.success());
    let listen = "127.0.0.1:0".to_string();
    let (ok, _, err) = lmoe_tests::run_lmoe(
        &[
            "bridge",
            "--side",
            "openpi",
            "--namespace",
            &ns,
            "--listen",
            &listen,
            "--tls-cert",
            c,
            "--tls-key",
            other.to_str().unwrap(),
        ],
        &[],
    );
    assert!(!ok && err.contains("do not make a certificate and its key"), "{err}");
}

#[test]
fn a_killed_server_is_an_error_within_the_timeout_and_the_gateway_recovers() {
    let Some(py) = python_with(&NEED) else { return };
    let tmp = TempDir::new("openpi-kill");
    let ns = unique_namespace("openpi-kill");
    let mut server = tiny_server(&ns, &[], tmp.path());
    let (_gw, port) = gateway(&ns, &["--timeout", "3s"], tmp.path(), "gateway");
    let p = port.to_string();
    assert!(check(&py, &["until-ok", "127.0.0.1", &p])["shape"].is_array());
    server.signal(libc::SIGKILL);
    server.wait_timeout(Duration::from_secs(10));
    let r = check(&py, &["fails", "127.0.0.1", &p]);
    let e = error_of(&r);
    assert!(e.contains("not reachable") || e.contains("no answer"), "{e}");
    assert!(r["after_s"].as_f64().unwrap() < 10.0, "the error came after {} s", r["after_s"]);
    let _back = tiny_server(&ns, &[], tmp.path());
    let r = check(&py, &["until-ok", "127.0.0.1", &p]);
    assert!(r["shape"].is_array(), "the gateway did not recover: {r}");
    assert_eq!(r["metadata"]["reachable"], true, "{r}");
}
