//! The HTTP request that opens a connection: read before the WebSocket handshake, so that
//! `/healthz` (openpi's health check) is answered, an API key is checked and a full gateway
//! says so in HTTP, and replayed to the handshake afterwards.

use std::io::{self, Read, Write};
use std::time::Instant;

/// What the opening request asked for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Opening {
    pub path: String,
    /// `Authorization` header, as sent.
    pub authorization: Option<String>,
    /// Whether it asks for a WebSocket (`Upgrade: websocket`).
    pub upgrade: bool,
}

/// Read until the end of the request head (`\r\n\r\n`), at most `max` bytes, giving up at
/// `deadline` (the socket's read timeout bounds each read). Returns everything read, which
/// the handshake reads again.
pub fn read_head(stream: &mut impl Read, max: usize, deadline: Instant) -> io::Result<Vec<u8>> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        if buf.windows(4).any(|w| w == b"\r\n\r\n") {
            return Ok(buf);
        }
        if buf.len() >= max {
            return Err(io::Error::new(io::ErrorKind::InvalidData, format!("request head over {max} bytes")));
        }
        if Instant::now() >= deadline {
            return Err(io::Error::new(io::ErrorKind::TimedOut, "request head not complete in time"));
        }
        let n = stream.read(&mut chunk[..(max - buf.len()).min(1024)])?;
        if n == 0 {
            return Err(io::Error::new(io::ErrorKind::UnexpectedEof, "connection closed before its request"));
        }
        buf.extend_from_slice(&chunk[..n]);
    }
}

/// Parse a request head.
pub fn parse(head: &[u8]) -> Result<Opening, String> {
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut req = httparse::Request::new(&mut headers);
    match req.parse(head) {
        Ok(httparse::Status::Complete(_)) => {}
        Ok(httparse::Status::Partial) => return Err("incomplete HTTP request".into()),
        Err(e) => return Err(format!("not an HTTP request ({e})")),
    }
    let path = req.path.unwrap_or("/").to_string();
    let header = |name: &str| {
        req.headers
            .iter()
            .find(|h| h.name.eq_ignore_ascii_case(name))
            .and_then(|h| std::str::from_utf8(h.value).ok())
            .map(str::to_string)
    };
    let upgrade = header("upgrade").is_some_and(|u| u.eq_ignore_ascii_case("websocket"));
    Ok(Opening { path, authorization: header("authorization"), upgrade })
}

/// Whether `authorization` carries `key` as openpi-client sends it (`Api-Key KEY`), compared
/// in time that does not depend on where the first difference is.
pub fn authorized(authorization: Option<&str>, key: &str) -> bool {
    let Some(sent) = authorization.and_then(|a| a.strip_prefix("Api-Key ")) else { return false };
    let (a, b) = (sent.trim().as_bytes(), key.as_bytes());
    let mut diff = a.len() ^ b.len();
    for i in 0..a.len().max(b.len()) {
        diff |= (*a.get(i).unwrap_or(&0) ^ *b.get(i).unwrap_or(&0)) as usize;
    }
    diff == 0
}

/// Answer with a plain-text HTTP response and no keep-alive.
pub fn respond(stream: &mut impl Write, code: u16, reason: &str, body: &str) -> io::Result<()> {
    write!(
        stream,
        "HTTP/1.1 {code} {reason}\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )?;
    stream.flush()
}

/// A stream whose first bytes come from `prefix` (what [`read_head`] took).
pub struct Replay<S> {
    prefix: Vec<u8>,
    at: usize,
    inner: S,
}

impl<S> Replay<S> {
    pub fn new(prefix: Vec<u8>, inner: S) -> Self {
        Self { prefix, at: 0, inner }
    }
}

impl<S: Read> Read for Replay<S> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if self.at < self.prefix.len() {
            let n = buf.len().min(self.prefix.len() - self.at);
            buf[..n].copy_from_slice(&self.prefix[self.at..self.at + n]);
            self.at += n;
            if self.at == self.prefix.len() {
                self.prefix = Vec::new();
                self.at = 0;
            }
            return Ok(n);
        }
        self.inner.read(buf)
    }
}

impl<S: Write> Write for Replay<S> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.inner.write(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn the_head_is_read_whole_and_replayed_to_the_handshake() {
        let req = b"GET /ws HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nAuthorization: Api-Key s3cret\r\n\r\nrest";
        let mut src = &req[..];
        let head = read_head(&mut src, 4096, Instant::now() + Duration::from_secs(1)).expect("head");
        let o = parse(&head).expect("parsed");
        assert_eq!(o.path, "/ws");
        assert!(o.upgrade);
        assert!(authorized(o.authorization.as_deref(), "s3cret"));
        let mut all = Vec::new();
        Replay::new(head, src).read_to_end(&mut all).expect("replay");
        assert_eq!(all, req.to_vec(), "the handshake sees every byte once");
    }

    #[test]
    fn overlong_unfinished_and_malformed_heads_are_refused() {
        let long = vec![b'a'; 10_000];
        let e = read_head(&mut &long[..], 4096, Instant::now() + Duration::from_secs(1)).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::InvalidData);
        let e = read_head(&mut &b"GET / HTTP/1.1\r\n"[..], 4096, Instant::now() + Duration::from_secs(1)).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::UnexpectedEof);
        assert!(parse(b"\x16\x03\x01 binary\r\n\r\n").is_err());
    }

    #[test]
    fn only_the_exact_api_key_passes() {
        assert!(authorized(Some("Api-Key k"), "k"));
        for wrong in [None, Some("k"), Some("Bearer k"), Some("Api-Key"), Some("Api-Key kk"), Some("Api-Key j")] {
            assert!(!authorized(wrong, "k"), "{wrong:?}");
        }
    }
}
