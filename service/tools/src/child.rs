//! Child processes that cannot outlive their owner, and the `lmoe` binary of this build.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// A child process, killed (SIGKILL) and reaped on drop, so a failing test or an
/// interrupted benchmark leaves nothing running.
pub struct Kid {
    pub child: Child,
    pub name: String,
}

impl Kid {
    pub fn new(name: &str, child: Child) -> Self {
        Self { child, name: name.to_string() }
    }

    /// Start `lmoe` of this build with `args`; stdout and stderr go to `logs/NAME.out` and
    /// `logs/NAME.err`. Panics if it cannot start (for tests).
    pub fn lmoe(name: &str, args: &[&str], logs: &Path) -> Self {
        let file = |ext: &str| {
            let p = logs.join(format!("{name}.{ext}"));
            std::fs::File::create(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        };
        let exe = lmoe_exe().unwrap_or_else(|e| panic!("{e}"));
        let child = Command::new(exe)
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(file("out"))
            .stderr(file("err"))
            .spawn()
            .unwrap_or_else(|e| panic!("starting lmoe {name}: {e}"));
        Self::new(name, child)
    }

    /// Send a signal (SIGTERM, SIGKILL, ...) to the child.
    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child's pid; no memory is passed.
        unsafe { libc::kill(self.child.id() as i32, sig) };
    }

    /// Wait for the child's exit up to `timeout`; `None` if it still runs.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let end = Instant::now() + timeout;
        loop {
            if let Ok(Some(s)) = self.child.try_wait() {
                return Some(s);
            }
            if Instant::now() >= end {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// SIGTERM, then SIGKILL after `grace`; returns whether it exited with status 0 on its
    /// own.
    pub fn stop(&mut self, grace: Duration) -> bool {
        if let Ok(Some(s)) = self.child.try_wait() {
            return s.success();
        }
        self.signal(libc::SIGTERM);
        match self.wait_timeout(grace) {
            Some(s) => s.success(),
            None => {
                let _ = self.child.kill();
                let _ = self.child.wait();
                false
            }
        }
    }
}

impl Drop for Kid {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The `lmoe` binary of the build profile this process runs from (`target/<profile>/`),
/// brought up to date once per process with `cargo build` (a test or benchmark must not
/// run a stale server).
pub fn lmoe_exe() -> Result<PathBuf, String> {
    static BUILT: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    BUILT.get_or_init(build).clone()
}

/// `target/<profile>/` of the build this process runs from, and whether it is release.
fn profile_dir() -> Result<(PathBuf, bool), String> {
    let me = std::env::current_exe().map_err(|e| format!("this executable's path: {e}"))?;
    let mut dir = me.parent().ok_or("this executable has no directory")?;
    // Tests run from target/<profile>/deps.
    if dir.file_name().is_some_and(|n| n == "deps") {
        dir = dir.parent().ok_or("deps has no parent")?;
    }
    let release = dir.file_name().is_some_and(|n| n == "release");
    Ok((dir.to_path_buf(), release))
}

/// Run a build with umask 022, whatever the calling process's umask is at that moment.
/// iceoryx2 narrows the process-wide umask while it creates a socket (iceoryx2-bb-posix,
/// `unix_datagram_socket.rs`), so a build forked from a test thread in that window inherited
/// it and wrote the C examples without execute bits ("Permission denied" starting all of
/// `tests/c_abi.rs`'s programs in one clean-clone CI run).
fn with_build_umask(c: &mut Command) -> &mut Command {
    use std::os::unix::process::CommandExt;
    // SAFETY: the hook runs in the forked child before exec; umask is async-signal-safe and
    // changes only the child's own mask.
    unsafe {
        c.pre_exec(|| {
            libc::umask(0o022);
            Ok(())
        })
    }
}

/// `cargo build -p PACKAGE [ARGS]` in this build's profile.
fn cargo_build(package: &str, args: &[&str], release: bool) -> Result<(), String> {
    let mut c = Command::new(env!("CARGO"));
    c.args(["build", "-q", "-p", package]).args(args).current_dir(env!("CARGO_MANIFEST_DIR"));
    // What cargo sets for a running test or benchmark must not reach this build: ring's build
    // script reruns when CARGO_MANIFEST_DIR changes, so an inherited one rebuilt ring, rustls
    // and zenoh (~100 s on two cores) whenever this build and the workspace's alternated.
    for (k, _) in std::env::vars_os() {
        let k = k.to_string_lossy();
        let set_by_cargo =
            ["CARGO_MANIFEST_", "CARGO_PKG_", "CARGO_BIN_", "CARGO_CRATE_", "CARGO_PRIMARY_", "CARGO_TARGET_TMPDIR"]
                .iter()
                .any(|p| k.starts_with(p))
                || k == "OUT_DIR"
                || k == "CARGO_RUSTC_CURRENT_DIR";
        if set_by_cargo {
            c.env_remove(&*k);
        }
    }
    if release {
        c.arg("--release");
    }
    let st =
        with_build_umask(&mut c).stdin(Stdio::null()).status().map_err(|e| format!("cargo build -p {package}: {e}"))?;
    if !st.success() {
        return Err(format!("building {package} failed"));
    }
    Ok(())
}

fn build() -> Result<PathBuf, String> {
    let (dir, release) = profile_dir()?;
    cargo_build("lmoe", &["--bin", "lmoe"], release)?;
    Ok(dir.join("lmoe"))
}

/// The Rust examples of `client/examples` (`camera_driver`, `robot_loop`), built once per
/// process in this profile; returns their directory.
pub fn rust_examples() -> Result<PathBuf, String> {
    static BUILT: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    BUILT
        .get_or_init(|| {
            let (dir, release) = profile_dir()?;
            // With `-p lmoe` beside it, for the same feature resolution as the test build.
            cargo_build("lmoe-client", &["-p", "lmoe", "--examples", "--bin", "lmoe"], release)?;
            Ok(dir.join("examples"))
        })
        .clone()
}

/// The C and C++ examples of `client/ffi/examples` (`camera`, `robot`, `camera_cpp`,
/// `bad_input` and `bad_input_static`, the last on `liblmoe_c.a`), built once per process
/// against this profile's library with the system compilers (`cc`, `c++`, `make`);
/// returns their directory.
pub fn c_examples() -> Result<PathBuf, String> {
    static BUILT: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    BUILT
        .get_or_init(|| {
            let (dir, release) = profile_dir()?;
            // With `-p lmoe` beside it, the library's dependencies resolve the features the
            // workspace's test build gave them (alone, serde, iceoryx2 and the rest would be
            // compiled again with fewer: cargo resolves features per selection of packages).
            cargo_build("lmoe-client-ffi", &["-p", "lmoe", "--lib"], release)?;
            let out = dir.join("c-examples");
            let examples = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../client/ffi/examples");
            let o = with_build_umask(&mut Command::new("make"))
                .arg("-s")
                .arg("-C")
                .arg(&examples)
                .arg(format!("LIB_DIR={}", dir.display()))
                .arg(format!("OUT={}", out.display()))
                .stdin(Stdio::null())
                .output()
                .map_err(|e| format!("make (needed for the C examples): {e}"))?;
            if !o.status.success() {
                return Err(format!(
                    "building the C examples failed:\n{}{}",
                    String::from_utf8_lossy(&o.stdout),
                    String::from_utf8_lossy(&o.stderr)
                ));
            }
            Ok(out)
        })
        .clone()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_build_gets_umask_022_while_the_process_has_a_narrower_one() {
        // As iceoryx2 does for a moment while it creates a socket (this test binary has no
        // other test that creates files, so the narrowed mask reaches nothing else).
        // SAFETY: umask only swaps the process's file-mode mask.
        let before = unsafe { libc::umask(0o177) };
        let out = with_build_umask(Command::new("sh").args(["-c", "umask"])).output();
        let plain = Command::new("sh").args(["-c", "umask"]).output();
        // SAFETY: as above; the mask goes back to what it was.
        unsafe { libc::umask(before) };
        let read = |o: std::io::Result<std::process::Output>| String::from_utf8(o.expect("sh runs").stdout).unwrap();
        assert_eq!(read(plain).trim(), "0177", "a plain child inherits the narrowed mask");
        assert_eq!(read(out).trim(), "0022");
    }
}
