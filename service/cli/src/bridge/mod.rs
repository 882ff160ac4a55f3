//! `lmoe bridge`: camera and robot on one host, the policy server on another, joined over
//! Zenoh. One bridge runs on each host; camera, robot, `swap` and `status` are unchanged.
//!
//! - `--side robot` stands in for the server on the robot's host: it creates the namespace's
//!   services (the named camera streams of `--cameras` too), forwards each stream's new
//!   frames as Zenoh publications (dropped, never queued, when the link is congested: only
//!   the newest frame matters) and each act (`NS/act` and `NS/act_rtc`) and control request
//!   as a Zenoh query, and answers with what comes back, or `unreachable` at the deadline.
//! - `--side server` stands in for the cameras and robot on the server's host: it publishes
//!   each stream's frames into its namespace (a named camera once the local server follows
//!   it) and sends the requests to the local server.
//!
//! - `--side openpi` is no Zenoh link: it serves openpi's WebSocket protocol to robot code
//!   written for `openpi-client`, beside the local server ([`openpi`]).
//!
//! Clocks: CLOCK_MONOTONIC differs between hosts. The robot side pings the server side
//! (NTP-style: the offset of the exchange with the smallest round trip of the last 16, its
//! uncertainty half that round trip), writes frame and request stamps (and an RTC request's
//! prefix start) in the server's clock and the chunk's stamps back in its own; the network
//! legs of each request go into its own report (`--ledger`). Messages cross as their wire
//! bytes (`lmoe_schema::Pod`), checked for length and validated like any message; nothing
//! received is run or loaded.

pub mod codec;
pub mod openpi;

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Args;
use zenoh::Wait;

mod clock;
mod robot;
mod server;

use robot::robot_side;
use server::server_side;

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// On the robot's host: stands in for the policy server.
    Robot,
    /// On the server's host: stands in for the camera and robot.
    Server,
    /// Beside the server: openpi's WebSocket policy protocol for `openpi-client` robots.
    Openpi,
}

#[derive(Args, Debug, Clone)]
pub struct Bridge {
    /// Which host this bridge runs on.
    #[arg(long, value_enum)]
    pub side: Side,
    #[command(flatten)]
    pub ns: crate::args::NamespaceArgs,
    /// Zenoh endpoints to listen on, e.g. `tcp/127.0.0.1:7447` (repeatable); the openpi side:
    /// one `HOST:PORT`, e.g. `127.0.0.1:8000` (port 0: one the kernel picks, announced on stdout).
    #[arg(long)]
    pub listen: Vec<String>,
    /// Zenoh endpoints of the other bridge, e.g. `tcp/127.0.0.1:7447` (repeatable); the link
    /// is retried until it comes up, and again whenever it drops.
    #[arg(long)]
    pub connect: Vec<String>,
    /// A Zenoh JSON5 configuration (TLS certificates, for one); `--listen` and `--connect`
    /// are added to it.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Key prefix the two bridges share (several links can share one Zenoh network).
    #[arg(long, default_value = "lmoe/bridge")]
    pub key: String,
    /// Allow plain `tcp/` endpoints beyond loopback. Without TLS anyone who reaches the port
    /// can read frames and send requests.
    #[arg(long)]
    pub allow_insecure_remote: bool,
    /// Robot side: deadline of a forwarded act request (a swap gets 60 s more).
    #[arg(long, default_value = "10s", value_parser = crate::args::duration)]
    pub timeout: Duration,
    /// Server side: the largest frame it republishes (shared memory is reserved for it).
    #[arg(long, default_value_t = 1920 * 1080 * 3)]
    pub max_frame_bytes: usize,
    /// Robot side: named cameras to carry besides the default stream, as `lmoe serve
    /// --cameras` (the robot host's cameras publish on `NS/frames/<camera>`). The server side
    /// carries whichever arrive into the streams its server follows. The openpi side: named
    /// streams it publishes observations on besides the default one, one request at a time
    /// each (the server must follow them; several let several robots' requests reach the
    /// server at once).
    #[arg(long, value_delimiter = ',', value_name = "NAME,...")]
    pub cameras: Vec<String>,
    /// Robot side: write each request's legs (JSON lines) here when stopping.
    #[arg(long)]
    pub ledger: Option<PathBuf>,
    /// Robot side: how frames cross, `raw`, `png`, `jpeg:Q` (Q 1-100, lossy) or `lz4`. The
    /// server side reads whichever comes. Coding runs on its own thread; a frame that arrives
    /// while the last is still being coded or sent replaces it.
    #[arg(long, default_value = "raw", value_parser = str::parse::<codec::Compress>)]
    pub compress: codec::Compress,
    #[command(flatten)]
    pub openpi: openpi::OpenpiArgs,
}

/// The endpoints' hosts must be loopback unless TLS is used or insecure remote links are
/// allowed; only tcp and tls are built in.
pub fn check_endpoints(endpoints: &[String], allow_insecure_remote: bool) -> Result<()> {
    for e in endpoints {
        let (proto, rest) = e.split_once('/').with_context(|| format!("endpoint '{e}': want PROTO/HOST:PORT"))?;
        let addr = rest.split('#').next().unwrap_or(rest);
        let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h).trim_start_matches('[').trim_end_matches(']');
        let loopback = host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback());
        match proto {
            "tls" => {}
            "tcp" if loopback || allow_insecure_remote => {}
            "tcp" => bail!(
                "endpoint '{e}' is not loopback: use tls/ with certificates (--zenoh-config), or --allow-insecure-remote"
            ),
            p => bail!("endpoint '{e}': protocol '{p}' is not built in (tcp or tls)"),
        }
    }
    Ok(())
}

fn zerr(what: &str) -> impl Fn(zenoh::Error) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("{what}: {e}")
}

fn open_session(a: &Bridge) -> Result<zenoh::Session> {
    check_endpoints(&a.listen, a.allow_insecure_remote)?;
    check_endpoints(&a.connect, a.allow_insecure_remote)?;
    if a.listen.is_empty() && a.connect.is_empty() {
        bail!("give --listen or --connect (the other bridge's endpoint)");
    }
    let mut c = match &a.zenoh_config {
        Some(p) => zenoh::Config::from_file(p).map_err(|e| anyhow::anyhow!("--zenoh-config {}: {e}", p.display()))?,
        None => zenoh::Config::default(),
    };
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v).map_err(|e| anyhow::anyhow!("zenoh config {k}: {e}"))
    };
    set(&mut c, "mode", "\"peer\"".into())?;
    // Only the endpoints given: no discovery on the local network.
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    if !a.listen.is_empty() {
        set(&mut c, "listen/endpoints", serde_json::to_string(&a.listen)?)?;
    }
    if !a.connect.is_empty() {
        set(&mut c, "connect/endpoints", serde_json::to_string(&a.connect)?)?;
    }
    zenoh::open(c).wait().map_err(zerr("opening the Zenoh session"))
}

fn keys(prefix: &str) -> [String; 5] {
    ["frames", "act", "act_rtc", "control", "clock"].map(|k| format!("{prefix}/{k}"))
}

/// The Zenoh key of a camera's frames: `PREFIX/frames` for the default stream,
/// `PREFIX/frames/<camera>` for a named one.
fn frame_key(frames: &str, camera: &str) -> String {
    if camera.is_empty() {
        frames.to_string()
    } else {
        format!("{frames}/{camera}")
    }
}

/// The camera a frame key names (`""`: the default stream), if it is one of `frames`' keys
/// and a valid camera name.
fn camera_of_key<'k>(frames: &str, key: &'k str) -> Option<&'k str> {
    let rest = key.strip_prefix(frames)?;
    if rest.is_empty() {
        return Some("");
    }
    let camera = rest.strip_prefix('/')?;
    lmoe_schema::services::validate_camera(camera).ok().map(|()| camera)
}

pub fn run(a: Bridge, stop: Arc<AtomicBool>) -> Result<()> {
    lmoe_schema::services::validate_namespace(&a.key.replace('/', "_"))
        .map_err(|_| anyhow::anyhow!("--key '{}': letters, digits, '_', '-' and '/' only", a.key))?;
    lmoe_client::server::check_cameras(&a.cameras).context("--cameras")?;
    type Zenoh = fn(&Bridge, &zenoh::Session, &Arc<AtomicBool>) -> Result<()>;
    let side: Zenoh = match a.side {
        Side::Robot => robot_side,
        Side::Server => server_side,
        Side::Openpi => return openpi::run(&a, &stop),
    };
    let session = open_session(&a)?;
    println!("lmoe bridge: {:?} side of namespace {} on Zenoh key {}", a.side, a.ns.namespace, a.key);
    let r = side(&a, &session, &stop);
    let _ = session.close().wait();
    r
}

#[cfg(test)]
mod tests {
    use super::clock::{exchange, Offset};
    use super::*;

    #[test]
    fn only_loopback_or_tls_endpoints_unless_allowed() {
        for ok in ["tcp/127.0.0.1:7447", "tcp/localhost:1", "tcp/[::1]:7447", "tls/10.0.0.2:7447", "tls/robot.lan:1"] {
            check_endpoints(&[ok.into()], false).unwrap_or_else(|e| panic!("{ok}: {e}"));
        }
        let e = check_endpoints(&["tcp/10.0.0.2:7447".into()], false).unwrap_err().to_string();
        assert!(e.contains("not loopback") && e.contains("tls/"), "{e}");
        check_endpoints(&["tcp/10.0.0.2:7447".into()], true).unwrap();
        let e = check_endpoints(&["udp/127.0.0.1:1".into()], true).unwrap_err().to_string();
        assert!(e.contains("not built in"), "{e}");
        assert!(check_endpoints(&["127.0.0.1:7447".into()], false).is_err());
    }

    #[test]
    fn each_camera_has_its_own_frame_key_and_only_valid_names_are_taken() {
        let f = "lmoe/bridge/frames";
        assert_eq!(frame_key(f, ""), f);
        assert_eq!(frame_key(f, "wrist"), "lmoe/bridge/frames/wrist");
        for camera in ["", "wrist", "top-2"] {
            assert_eq!(camera_of_key(f, &frame_key(f, camera)), Some(camera));
        }
        for other in ["lmoe/bridge/framesx", "lmoe/bridge/act", "lmoe/bridge/frames/", "lmoe/bridge/frames/a.b"] {
            assert_eq!(camera_of_key(f, other), None, "{other}");
        }
        assert_eq!(camera_of_key(f, &format!("{f}/{}", "x".repeat(33))), None, "over 32 characters");
    }

    #[test]
    fn the_exchange_recovers_a_known_offset_and_round_trip() {
        // The server's clock is 5 s ahead; 300 us out, 100 us inside, 500 us back.
        let (t0, off) = (1_000_000_000u64, 5_000_000_000i64);
        let t1 = (t0 as i64 + 300_000 + off) as u64;
        let t2 = t1 + 100_000;
        let t3 = t0 + 300_000 + 100_000 + 500_000;
        let (o, rtt) = exchange(t0, t1, t2, t3);
        assert_eq!(rtt, 800_000);
        // Asymmetric legs bias the estimate by half their difference, within rtt / 2.
        assert_eq!(o, off - 100_000);
        assert!((o - off).unsigned_abs() <= rtt / 2);
        let x = Offset { offset_ns: o, uncertainty_ns: rtt / 2, samples: 1 };
        assert_eq!(x.to_local(x.to_server(t0)), t0);
        assert_eq!(x.to_server(0), 0, "an unset stamp stays unset");
    }
}
