//! How a process waits for its next message: asleep until the OS wakes it (the default),
//! spinning on the ports, or a hybrid that sleeps until a message is due and spins a bounded
//! budget around that moment.
//!
//! The OS wake-up is what the transport's latency is made of (tens to hundreds of
//! microseconds on a loaded machine, against a few microseconds for iceoryx2 itself); a
//! spinning waiter never pays it, at the price of a core. The hybrid pays the core only in a
//! window around a predicted arrival.
//!
//! ```
//! use std::time::{Duration, Instant};
//! use lmoe_client::wait::{Step, WaitMode};
//!
//! let mode: WaitMode = "hybrid:300us".parse().unwrap();
//! assert_eq!(mode, WaitMode::Hybrid { budget: Duration::from_micros(300) });
//! let now = Instant::now();
//! let due = now + Duration::from_millis(5);
//! // Far from the due time: sleep until the window opens.
//! assert_eq!(mode.step(now, Some(due)), Step::Sleep(Some(Duration::from_micros(4700))));
//! // Inside the window: spin.
//! assert_eq!(mode.step(due, Some(due)), Step::Spin);
//! ```

use std::fmt;

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::{ipc, FileDescriptorBased};
use std::str::FromStr;
use std::time::{Duration, Instant};

/// The hybrid's spin budget when `hybrid` is given without one.
pub const DEFAULT_HYBRID_BUDGET: Duration = Duration::from_micros(500);

/// How to wait. `Sleep` is the default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WaitMode {
    /// Sleep until woken by an event (no CPU while waiting; pays the OS wake-up).
    #[default]
    Sleep,
    /// Poll the ports without sleeping (no wake-up; one core busy while waiting).
    Spin,
    /// Sleep until `budget` before a message is due, spin until `budget` after it, then
    /// sleep again.
    Hybrid { budget: Duration },
}

/// What a waiter does next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// Sleep until woken, at most this long (`None`: no bound from the wait mode).
    Sleep(Option<Duration>),
    /// Poll again without sleeping.
    Spin,
}

impl WaitMode {
    /// The next step at `now` for a message expected at `due` (`None`: nothing predicted).
    pub fn step(self, now: Instant, due: Option<Instant>) -> Step {
        match self {
            WaitMode::Sleep => Step::Sleep(None),
            WaitMode::Spin => Step::Spin,
            WaitMode::Hybrid { budget } => match due {
                Some(due) if now + budget < due => Step::Sleep(Some(due - budget - now)),
                Some(due) if now <= due + budget => Step::Spin,
                _ => Step::Sleep(None),
            },
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            WaitMode::Sleep => "sleep",
            WaitMode::Spin => "spin",
            WaitMode::Hybrid { .. } => "hybrid",
        }
    }
}

impl fmt::Display for WaitMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            WaitMode::Hybrid { budget } => write!(f, "hybrid:{}us", budget.as_micros()),
            m => f.write_str(m.name()),
        }
    }
}

/// A wait mode that could not be parsed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("wait mode '{0}': expected sleep, spin, hybrid or hybrid:<budget>us (1 to 100000)")]
pub struct BadWaitMode(pub String);

impl FromStr for WaitMode {
    type Err = BadWaitMode;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || BadWaitMode(s.to_string());
        match s {
            "sleep" => Ok(WaitMode::Sleep),
            "spin" => Ok(WaitMode::Spin),
            "hybrid" => Ok(WaitMode::Hybrid { budget: DEFAULT_HYBRID_BUDGET }),
            _ => {
                let us = s.strip_prefix("hybrid:").and_then(|b| b.strip_suffix("us")).ok_or_else(bad)?;
                let us: u64 = us.parse().map_err(|_| bad())?;
                if !(1..=100_000).contains(&us) {
                    return Err(bad());
                }
                Ok(WaitMode::Hybrid { budget: Duration::from_micros(us) })
            }
        }
    }
}

/// The recent durations of a recurring wait (a request's round trip, a step, the gap between
/// a client's requests), for predicting the next arrival.
#[derive(Debug, Clone, Default)]
pub struct Recent {
    last: [Duration; 8],
    n: usize,
}

impl Recent {
    pub fn record(&mut self, d: Duration) {
        self.last[self.n % self.last.len()] = d;
        self.n += 1;
    }

    /// The shortest of the recent durations: the earliest the next one is likely to end, so
    /// a hybrid window opened from it opens in time. `None` before the first.
    pub fn low(&self) -> Option<Duration> {
        self.filled().iter().min().copied()
    }

    fn filled(&self) -> &[Duration] {
        &self.last[..self.n.min(self.last.len())]
    }
}

/// Wait until `fd` is readable or `timeout` has passed, to the microsecond (`ppoll`); `Ok(true)`
/// when readable. An iceoryx2 listener's own `timed_wait` sets the timeout on its socket,
/// and Linux counts socket timeouts in kernel ticks (1 to 4 ms), so a 19.5 ms wait measured
/// 20.0 ms here: too coarse to wake for a hybrid window of hundreds of microseconds. A signal
/// ends the wait with `ErrorKind::Interrupted`.
pub fn wait_readable(fd: i32, timeout: Duration) -> std::io::Result<bool> {
    let mut p = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    let ts = libc::timespec {
        tv_sec: timeout.as_secs().min(i32::MAX as u64) as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: one valid pollfd and a valid timespec for the call's duration; no signal mask.
    let rc = unsafe { libc::ppoll(&mut p, 1, &ts, std::ptr::null()) };
    match rc {
        0 => Ok(false),
        n if n > 0 => Ok(true),
        _ => Err(std::io::Error::last_os_error()),
    }
}

/// One turn of a spinning waiter: yield the core (`sched_yield`), so a thread it waits for (the
/// inference thread, on a machine with fewer cores than busy threads) runs first; with nothing
/// else runnable it returns at once, about a microsecond.
pub fn spin_pause() {
    std::thread::yield_now();
}

/// [`wait_readable`] on an iceoryx2 listener's descriptor: woken by an event or after
/// `timeout`, to the microsecond. The events stay queued for the caller to drain.
pub fn wait_listener(listener: &Listener<ipc::Service>, timeout: Duration) -> std::io::Result<bool> {
    // SAFETY: the descriptor is polled for this call only, while the listener that owns it is
    // borrowed; it is neither kept nor closed.
    wait_readable(unsafe { listener.file_descriptor().native_handle() }, timeout)
}

/// Pin the calling thread to one CPU (`--pin-cpu`), so a spinning waiter does not migrate and
/// a co-located driver keeps its own core.
pub fn pin_current_thread(cpu: usize) -> std::io::Result<()> {
    if cpu >= libc::CPU_SETSIZE as usize {
        return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("cpu {cpu} out of range")));
    }
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET writes inside it (checked above).
    let rc = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_mode_and_refuses_the_rest() {
        assert_eq!("sleep".parse(), Ok(WaitMode::Sleep));
        assert_eq!("spin".parse(), Ok(WaitMode::Spin));
        assert_eq!("hybrid".parse(), Ok(WaitMode::Hybrid { budget: DEFAULT_HYBRID_BUDGET }));
        assert_eq!("hybrid:50us".parse(), Ok(WaitMode::Hybrid { budget: Duration::from_micros(50) }));
        for bad in ["", "busy", "hybrid:", "hybrid:0us", "hybrid:5ms", "hybrid:-3us", "hybrid:200000us"] {
            assert!(bad.parse::<WaitMode>().is_err(), "{bad}");
        }
        for m in ["sleep", "spin", "hybrid:500us"] {
            assert_eq!(m.parse::<WaitMode>().map(|w| w.to_string()).as_deref(), Ok(m));
        }
    }

    #[test]
    fn the_hybrid_spins_only_in_its_window() {
        let b = Duration::from_micros(200);
        let h = WaitMode::Hybrid { budget: b };
        let t0 = Instant::now();
        let due = t0 + Duration::from_millis(10);
        assert_eq!(h.step(t0, None), Step::Sleep(None), "nothing due: sleep");
        assert_eq!(h.step(t0, Some(due)), Step::Sleep(Some(Duration::from_millis(10) - b)));
        assert_eq!(h.step(due - b, Some(due)), Step::Spin, "the window opens budget before");
        assert_eq!(h.step(due + b, Some(due)), Step::Spin, "and closes budget after");
        assert_eq!(h.step(due + b + Duration::from_micros(1), Some(due)), Step::Sleep(None));
        assert_eq!(WaitMode::Spin.step(t0, None), Step::Spin);
        assert_eq!(WaitMode::Sleep.step(due, Some(due)), Step::Sleep(None));
    }

    #[test]
    fn recent_keeps_the_last_eight_and_their_minimum() {
        let mut r = Recent::default();
        assert_eq!(r.low(), None);
        for ms in [9, 3, 7] {
            r.record(Duration::from_millis(ms));
        }
        assert_eq!(r.low(), Some(Duration::from_millis(3)));
        for _ in 0..8 {
            r.record(Duration::from_millis(5));
        }
        assert_eq!(r.low(), Some(Duration::from_millis(5)), "the 3 ms fell out of the window");
    }

    #[test]
    fn waiting_for_a_descriptor_times_out_to_the_microsecond_and_sees_data() {
        let mut fds = [0; 2];
        // SAFETY: a two-element array for pipe(2) to fill.
        assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
        for us in [300u64, 1500] {
            // The best of five: a loaded machine may run the thread late once or twice, but a
            // timeout rounded up to a kernel tick (1 to 4 ms) would be late every time.
            let over = (0..5)
                .map(|_| {
                    let t = Instant::now();
                    assert!(!wait_readable(fds[0], Duration::from_micros(us)).expect("waits"));
                    let slept = t.elapsed();
                    assert!(slept >= Duration::from_micros(us), "{slept:?}");
                    slept - Duration::from_micros(us)
                })
                .min()
                .expect("five");
            assert!(over < Duration::from_micros(700), "{us} us overslept by at least {over:?}");
        }
        // SAFETY: writing one byte from a valid buffer into our own pipe.
        assert_eq!(unsafe { libc::write(fds[1], [1u8].as_ptr().cast(), 1) }, 1);
        assert!(wait_readable(fds[0], Duration::from_secs(5)).expect("waits"));
        // SAFETY: closing our own descriptors.
        unsafe {
            libc::close(fds[0]);
            libc::close(fds[1]);
        }
    }

    #[test]
    fn pinning_to_a_cpu_this_process_may_use_works_and_a_huge_one_is_refused() {
        // SAFETY: no arguments; returns the CPU this thread runs on (allowed by definition).
        let here = unsafe { libc::sched_getcpu() };
        assert!(here >= 0);
        assert!(pin_current_thread(here as usize).is_ok());
        assert!(pin_current_thread(1 << 20).is_err());
    }
}
