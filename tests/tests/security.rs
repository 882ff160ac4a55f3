//! Who can reach the services and what a request can make the server read: iceoryx2's
//! shared memory and service files are owner-only (but for iceoryx2's own node-id counter), and swaps cannot leave the checkpoint
//! directory by absolute paths, `..` or symlinks.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::time::Duration;

use lmoe_client::{ControlClient, Peer};
use lmoe_schema::Status;
use lmoe_tests::{fixture, tiny_server, unique_namespace, TempDir};

#[test]
fn shared_memory_and_service_files_are_owner_only() {
    let tmp = TempDir::new("perm");
    let ns = unique_namespace("perm");
    let _server = tiny_server(&ns, &[], tmp.path());
    // SAFETY: getuid has no preconditions.
    let me = unsafe { libc::getuid() };
    let mut checked = 0;
    for dir in ["/dev/shm", "/tmp/iceoryx2"] {
        let mut stack = vec![std::path::PathBuf::from(dir)];
        while let Some(d) = stack.pop() {
            let Ok(rd) = std::fs::read_dir(&d) else { continue };
            for e in rd.flatten() {
                let p = e.path();
                let Ok(md) = std::fs::symlink_metadata(&p) else { continue };
                let name = e.file_name().to_string_lossy().to_string();
                if md.is_dir() {
                    if dir == "/tmp/iceoryx2" {
                        stack.push(p);
                    }
                    continue;
                }
                if md.uid() != me || (dir == "/dev/shm" && !name.starts_with("iox2_")) {
                    continue;
                }
                let mode = md.permissions().mode() & 0o777;
                if name.ends_with(".global_mgmt") {
                    // iceoryx2's node-id counter (one AtomicU32), world-writable by its
                    // design (enable_global_access): it carries no data of ours.
                    assert!(md.len() <= 64, "{} is {} bytes, not a bare counter", p.display(), md.len());
                    continue;
                }
                assert_eq!(mode & 0o077, 0, "{} is mode {mode:o}: readable or writable by other users", p.display());
                checked += 1;
            }
        }
    }
    assert!(checked > 5, "found only {checked} iceoryx2 files to check");
}

#[test]
fn swaps_cannot_leave_the_checkpoint_directory() {
    let tmp = TempDir::new("allow");
    let ck = tmp.path().join("allowed");
    std::fs::create_dir_all(&ck).unwrap();
    let good = fixture("tiny").join("policy.safetensors");
    std::fs::copy(&good, ck.join("inside.safetensors")).unwrap();
    let outside = tmp.path().join("outside.safetensors");
    std::fs::copy(&good, &outside).unwrap();
    std::os::unix::fs::symlink(&outside, ck.join("link.safetensors")).unwrap();
    std::os::unix::fs::symlink(tmp.path(), ck.join("up")).unwrap();
    let ns = unique_namespace("allow");
    let _server = tiny_server(&ns, &["--checkpoint-dir", ck.to_str().unwrap()], tmp.path());
    let peer = Peer::new(&ns, "test-allow").unwrap();
    let ctl = ControlClient::new(&peer).unwrap();
    let outcome = |path: &str| {
        let o = ctl.swap(path, true, Duration::from_secs(30)).unwrap();
        let r = o.last.unwrap_or(o.first);
        (r.status(), r.message_text().to_string())
    };
    let out_abs = outside.to_str().unwrap().to_string();
    let dotdot = format!("{}/../outside.safetensors", ck.display());
    for (what, path) in [
        ("absolute path outside", out_abs.as_str()),
        ("relative .. escape", "../outside.safetensors"),
        ("absolute .. escape", dotdot.as_str()),
        ("symlinked file", "link.safetensors"),
        ("symlinked directory", "up/outside.safetensors"),
        ("system file", "/etc/passwd"),
    ] {
        let (s, m) = outcome(path);
        assert_eq!(s, Some(Status::PathNotAllowed), "{what} ({path}): {m}");
        assert!(m.contains("outside the checkpoint directory"), "{what}: {m}");
    }
    let (s, m) = outcome("inside.safetensors");
    assert_eq!(s, Some(Status::Ok), "a relative path inside the directory loads: {m}");
}
