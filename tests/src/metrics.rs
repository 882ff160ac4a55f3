//! Scraping `lmoe serve --metrics` from a test: the address the server printed, one HTTP
//! request, and the samples of a Prometheus text page.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::time::Duration;

/// One HTTP/1.0 request; the status code and the body.
pub fn http(addr: SocketAddr, method: &str, path: &str) -> (u16, String) {
    let mut s = TcpStream::connect(addr).expect("connect to the metrics endpoint");
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "{method} {path} HTTP/1.0\r\nHost: test\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    let code = out.split_whitespace().nth(1).and_then(|c| c.parse().ok()).expect("status line");
    let body = out.split_once("\r\n\r\n").map_or("", |(_, b)| b).to_string();
    (code, body)
}

/// `name{labels}` -> value for every sample line.
pub fn samples(text: &str) -> HashMap<String, f64> {
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .filter_map(|l| {
            let (k, v) = l.rsplit_once(' ')?;
            Some((k.to_string(), v.parse().ok()?))
        })
        .collect()
}

/// The metrics address a server started with `--metrics` printed into `logs/server.out`.
pub fn metrics_addr(logs: &Path) -> SocketAddr {
    let out = std::fs::read_to_string(logs.join("server.out")).unwrap();
    let line = out.lines().find(|l| l.contains("metrics on http://")).expect("the server prints its metrics address");
    let addr = line.split("http://").nth(1).unwrap().trim_end_matches("/metrics");
    addr.parse().unwrap()
}
