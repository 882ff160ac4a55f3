//! Dead-node clean-up off the caller's thread.
//!
//! iceoryx2 0.10 cleans up the resources of dead processes' nodes when asked to, and (by
//! default) also inside node creation, node drop and every service open. Two ways in which
//! a peer killed at the wrong moment hurts every later clean-up were met by `lmoe-bench
//! chaos`:
//!
//! - a process killed while iceoryx2 creates its node leaves a node that no clean-up can
//!   remove (its details file never came to exist), and every scan lists it again;
//! - a process killed between creating a shared-memory segment and sizing it leaves a
//!   zero-length segment, and iceoryx2's open of it (inside the clean-up) waits for it to be
//!   initialised forever.
//!
//! So lmoe turns the implicit clean-ups off ([`node_config`]) and runs them here: on one
//! background thread per process, at most 5% of the time, never blocking a caller, after
//! removing abandoned zero-length segments. A scan that hangs all the same stalls only this
//! thread; [`running_for`] says so.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

use iceoryx2::config::Config;
use iceoryx2::prelude::*;

use crate::clock::monotonic_ns;

/// A scan runs at most 1/`SWEEP_DUTY` of the time (the next may start 19 durations after
/// the last one ended).
const SWEEP_DUTY: u32 = 20;
/// A zero-length, never-initialised iceoryx2 segment this old has lost its creator.
const ABANDONED_AFTER: Duration = Duration::from_secs(10);

/// iceoryx2's global configuration with the implicit dead-node clean-ups off: lmoe runs
/// them on the janitor thread instead.
pub fn node_config() -> &'static Config {
    static CFG: OnceLock<Config> = OnceLock::new();
    CFG.get_or_init(|| {
        let mut c = Config::global_config().clone();
        c.global.node.cleanup_dead_nodes_on_creation = false;
        c.global.node.cleanup_dead_nodes_on_destruction = false;
        c.global.service.cleanup_dead_nodes_on_open = false;
        c
    })
}

#[derive(Default)]
struct State {
    /// Scans asked for and not yet started.
    asked: Mutex<u64>,
    wake: Condvar,
    /// Scans finished (for waiting on one).
    finished: Mutex<u64>,
    done: Condvar,
    cleaned: AtomicU64,
    unremovable: AtomicU64,
    abandoned_segments: AtomicU64,
    /// CLOCK_MONOTONIC ns at the start of the scan under way; 0 when none is.
    running_since: AtomicU64,
}

fn state() -> &'static Arc<State> {
    static STATE: OnceLock<Arc<State>> = OnceLock::new();
    STATE.get_or_init(|| {
        let s = Arc::new(State::default());
        let t = s.clone();
        let spawned = std::thread::Builder::new().name("iox2-janitor".into()).spawn(move || run(&t));
        if let Err(e) = spawned {
            tracing::warn!(error = %e, "no dead-node janitor thread: dead peers are not cleaned up");
        }
        s
    })
}

fn run(s: &State) {
    let node = match NodeBuilder::new()
        .config(node_config())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
    {
        Ok(n) => n,
        Err(e) => {
            tracing::warn!(error = ?e, "the dead-node janitor has no node: dead peers are not cleaned up");
            return;
        }
    };
    let mut next = Instant::now();
    loop {
        {
            let mut asked = s.asked.lock().unwrap_or_else(|p| p.into_inner());
            while *asked == 0 {
                asked = s.wake.wait(asked).unwrap_or_else(|p| p.into_inner());
            }
            *asked = 0;
        }
        if let Some(wait) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let start = Instant::now();
        s.running_since.store(monotonic_ns(), Ordering::SeqCst);
        s.abandoned_segments.fetch_add(remove_abandoned_segments(), Ordering::SeqCst);
        let r = node.try_cleanup_dead_nodes();
        s.running_since.store(0, Ordering::SeqCst);
        s.cleaned.fetch_add(r.cleanups, Ordering::SeqCst);
        s.unremovable.store(r.failed_cleanups, Ordering::SeqCst);
        next = Instant::now() + start.elapsed() * (SWEEP_DUTY - 1);
        *s.finished.lock().unwrap_or_else(|p| p.into_inner()) += 1;
        s.done.notify_all();
    }
}

/// Ask for a scan (it runs when the duty cycle allows); never blocks.
pub fn request() {
    let s = state();
    *s.asked.lock().unwrap_or_else(|p| p.into_inner()) += 1;
    s.wake.notify_one();
}

/// Ask for a scan and wait up to `timeout` for one to finish; false if none did.
pub fn request_and_wait(timeout: Duration) -> bool {
    let s = state();
    let before = *s.finished.lock().unwrap_or_else(|p| p.into_inner());
    request();
    let end = Instant::now() + timeout;
    let mut finished = s.finished.lock().unwrap_or_else(|p| p.into_inner());
    while *finished == before {
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return false;
        }
        finished = s.done.wait_timeout(finished, left).unwrap_or_else(|p| p.into_inner()).0;
    }
    true
}

/// Dead nodes removed by this process so far.
pub fn cleaned() -> u64 {
    state().cleaned.load(Ordering::SeqCst)
}

/// Dead nodes the last scan could not remove.
pub fn unremovable() -> u64 {
    state().unremovable.load(Ordering::SeqCst)
}

/// Abandoned zero-length segments removed so far.
pub fn abandoned_segments() -> u64 {
    state().abandoned_segments.load(Ordering::SeqCst)
}

/// How long the scan under way has been running (a scan that never ends is an iceoryx2
/// hang, confined to the janitor thread).
pub fn running_for() -> Duration {
    let since = state().running_since.load(Ordering::SeqCst);
    if since == 0 {
        Duration::ZERO
    } else {
        Duration::from_nanos(monotonic_ns().saturating_sub(since))
    }
}

/// Remove this user's `iox2_*` shared-memory segments that are zero bytes long, were never
/// made readable (iceoryx2 creates a segment write-only, sizes and initialises it, then
/// adds read permission) and are older than [`ABANDONED_AFTER`]: their creator died between
/// creating and sizing them, and iceoryx2 0.10 would wait for them forever.
fn remove_abandoned_segments() -> u64 {
    use std::os::unix::fs::MetadataExt;
    let Ok(dir) = std::fs::read_dir("/dev/shm") else { return 0 };
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    let mut removed = 0;
    for e in dir.filter_map(|e| e.ok()) {
        if !e.file_name().to_string_lossy().starts_with("iox2_") {
            continue;
        }
        let Ok(m) = e.metadata() else { continue };
        let old = m.modified().ok().and_then(|t| t.elapsed().ok()).is_some_and(|age| age >= ABANDONED_AFTER);
        let abandoned = m.is_file() && m.len() == 0 && m.mode() & 0o444 == 0 && m.uid() == me && old;
        if abandoned && std::fs::remove_file(e.path()).is_ok() {
            tracing::warn!(segment = %e.path().display(), "removed an abandoned zero-length iceoryx2 segment");
            removed += 1;
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn segment(name: &str, len: u64, mode: u32, age: Duration) -> std::path::PathBuf {
        let p = std::path::Path::new("/dev/shm").join(format!("iox2_lmoe-test-{}-{name}", std::process::id()));
        let f = std::fs::File::create(&p).unwrap();
        f.set_len(len).unwrap();
        f.set_modified(std::time::SystemTime::now() - age).unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
        p
    }

    #[test]
    fn only_old_zero_length_unreadable_segments_are_removed() {
        let old = Duration::from_secs(60);
        let abandoned = segment("abandoned", 0, 0o200, old);
        let young = segment("young", 0, 0o200, Duration::ZERO);
        let readable = segment("readable", 0, 0o600, old);
        let sized = segment("sized", 4096, 0o200, old);
        assert!(request_and_wait(Duration::from_secs(30)), "a scan finishes");
        assert!(!abandoned.exists(), "an old, empty, never-readable segment is removed");
        for p in [&young, &readable, &sized] {
            assert!(p.exists(), "{} is kept", p.display());
            std::fs::remove_file(p).unwrap();
        }
        assert!(abandoned_segments() >= 1);
        assert_eq!(running_for(), Duration::ZERO, "no scan is left running");
    }

    #[test]
    fn implicit_clean_ups_are_off() {
        let c = node_config();
        assert!(!c.global.node.cleanup_dead_nodes_on_creation);
        assert!(!c.global.node.cleanup_dead_nodes_on_destruction);
        assert!(!c.global.service.cleanup_dead_nodes_on_open);
    }
}
