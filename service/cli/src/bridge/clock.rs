//! The two hosts' clocks: the robot side pings the server side and keeps the offset of
//! the exchange with the smallest round trip.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use lmoe_client::monotonic_ns;
use zenoh::Wait;

/// The server's clock minus this host's, as the best recent ping measured it.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Offset {
    pub offset_ns: i64,
    /// Half the round trip of the ping it came from.
    pub uncertainty_ns: u64,
    pub samples: u64,
}

impl Offset {
    pub(super) fn to_server(self, t: u64) -> u64 {
        if t == 0 {
            return 0;
        }
        (t as i128 + self.offset_ns as i128).clamp(0, u64::MAX as i128) as u64
    }
    pub(super) fn to_local(self, t: u64) -> u64 {
        if t == 0 {
            return 0;
        }
        (t as i128 - self.offset_ns as i128).clamp(0, u64::MAX as i128) as u64
    }
}

/// One NTP-style exchange: sent `t0`, the server received at `t1` and answered at `t2`, the
/// answer came at `t3` (t0, t3 here; t1, t2 there). Returns (offset, round trip).
pub fn exchange(t0: u64, t1: u64, t2: u64, t3: u64) -> (i64, u64) {
    let offset = ((t1 as i128 - t0 as i128) + (t2 as i128 - t3 as i128)) / 2;
    let rtt = (t3 as i128 - t0 as i128) - (t2 as i128 - t1 as i128);
    (offset as i64, rtt.max(0) as u64)
}

pub(super) fn start_clock(session: zenoh::Session, key: String, stop: Arc<AtomicBool>) -> Arc<Mutex<Offset>> {
    let shared = Arc::new(Mutex::new(Offset::default()));
    let out = shared.clone();
    std::thread::Builder::new()
        .name("bridge-clock".into())
        .spawn(move || {
            let mut recent: VecDeque<(i64, u64)> = VecDeque::new();
            let mut n = 0u64;
            while !stop.load(Ordering::SeqCst) {
                let t0 = monotonic_ns();
                let replies =
                    session.get(&key).payload(t0.to_le_bytes().to_vec()).timeout(Duration::from_secs(1)).wait();
                if let Ok(rx) = replies {
                    if let Ok(reply) = rx.recv() {
                        let t3 = monotonic_ns();
                        if let Ok(s) = reply.result() {
                            let b = s.payload().to_bytes();
                            if b.len() == 16 {
                                let t1 = u64::from_le_bytes(b[..8].try_into().expect("8 bytes"));
                                let t2 = u64::from_le_bytes(b[8..].try_into().expect("8 bytes"));
                                recent.push_back(exchange(t0, t1, t2, t3));
                                if recent.len() > 16 {
                                    recent.pop_front();
                                }
                                n += 1;
                                let best = recent.iter().min_by_key(|s| s.1).copied().expect("one sample");
                                let mut o = shared.lock().unwrap_or_else(|p| p.into_inner());
                                *o = Offset { offset_ns: best.0, uncertainty_ns: best.1 / 2, samples: n };
                            }
                        }
                    }
                }
                // Eight quick pings at start, then one a second.
                std::thread::sleep(if n < 8 { Duration::from_millis(50) } else { Duration::from_secs(1) });
            }
        })
        .expect("spawning the clock thread");
    out
}
