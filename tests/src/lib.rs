//! Helpers shared by lmoe's cross-crate and multi-process tests.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

pub mod golden;
pub mod metrics;

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

/// `tests/fixtures/<name>`.
pub fn fixture(name: &str) -> PathBuf {
    repo_root().join("tests").join("fixtures").join(name)
}

/// A fresh temporary directory under the target dir, removed on drop.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        let base = std::env::temp_dir().join(format!(
            "lmoe-test-{tag}-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        let _ = std::fs::remove_dir_all(&base);
        std::fs::create_dir_all(&base).expect("create temp dir");
        Self(base)
    }
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Assemble a Hugging Face backbone directory from a fixture (model.safetensors and
/// config.json) and the repo's CLIP tokenizer.json.
pub fn backbone_dir(fixture_name: &str, into: &Path) -> PathBuf {
    let d = into.join(format!("backbone-{fixture_name}"));
    std::fs::create_dir_all(&d).expect("mkdir");
    for f in ["model.safetensors", "config.json"] {
        std::fs::copy(fixture(fixture_name).join(f), d.join(f)).expect("copy fixture");
    }
    std::fs::copy(repo_root().join("assets/clip/tokenizer.json"), d.join("tokenizer.json")).expect("copy tokenizer");
    d
}

/// A golden file: tensors by name as f32 (u8 and i64 converted), with shapes.
pub struct Golden {
    pub tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
    pub metadata: HashMap<String, String>,
}

impl Golden {
    pub fn load(path: &Path) -> Self {
        let bytes = std::fs::read(path).expect("read golden");
        let st = safetensors::SafeTensors::deserialize(&bytes).expect("golden is safetensors");
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).expect("metadata");
        let mut tensors = HashMap::new();
        for (name, view) in st.tensors() {
            let d = view.data();
            let vals: Vec<f32> = match view.dtype() {
                safetensors::Dtype::F32 => {
                    d.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
                }
                safetensors::Dtype::U8 => d.iter().map(|&b| b as f32).collect(),
                safetensors::Dtype::I64 => {
                    d.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f32).collect()
                }
                other => panic!("unexpected dtype {other:?} for {name}"),
            };
            tensors.insert(name, (view.shape().to_vec(), vals));
        }
        Self { tensors, metadata: meta.metadata().clone().unwrap_or_default() }
    }

    pub fn get(&self, name: &str) -> &[f32] {
        &self.tensors.get(name).unwrap_or_else(|| panic!("golden has no {name}")).1
    }

    pub fn shape(&self, name: &str) -> &[usize] {
        &self.tensors.get(name).unwrap_or_else(|| panic!("golden has no {name}")).0
    }

    pub fn scalar(&self, name: &str) -> f32 {
        self.get(name)[0]
    }
}

/// Largest absolute difference.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// Assert `ours` is within `rel` of the golden's scale (`max(1, max |golden|)`).
pub fn assert_close(what: &str, ours: &[f32], golden: &[f32], rel: f32) {
    let scale = golden.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    let d = max_abs_diff(ours, golden);
    assert!(d <= rel * scale, "{what}: max abs diff {d:e} exceeds {rel:e} x scale {scale}");
}

/// Path of the `lmoe` binary of this build profile, brought up to date once per test
/// process (the tests crate cannot depend on another package's binary directly).
pub fn lmoe_bin() -> PathBuf {
    lmoe_tools::child::lmoe_exe().unwrap_or_else(|e| panic!("{e}"))
}

/// Run `lmoe` with arguments; returns (status success, stdout, stderr).
pub fn run_lmoe(args: &[&str], env: &[(&str, &str)]) -> (bool, String, String) {
    let mut cmd = std::process::Command::new(lmoe_bin());
    cmd.args(args).env("RUST_LOG", "warn");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("run lmoe");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Write f32 tensors to a safetensors file (through the model crate's writer).
pub fn write_f32(path: &Path, tensors: &[(&str, Vec<usize>, Vec<f32>)], meta: HashMap<String, String>) {
    let owned: Vec<(String, Vec<usize>, Vec<f32>)> =
        tensors.iter().map(|(n, s, d)| (n.to_string(), s.clone(), d.clone())).collect();
    lmoe_model::weights::write_safetensors(path, &owned, &[], meta).expect("write safetensors");
}

/// A child process killed (SIGKILL) and reaped on drop, so a failing test leaves nothing
/// running; `Proc::lmoe(name, args, logs)` starts `lmoe` with its output in `logs`.
pub use lmoe_tools::child::Kid as Proc;

/// A namespace no other test or run uses.
pub fn unique_namespace(tag: &str) -> String {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    format!("t{}-{tag}-{}", std::process::id(), N.fetch_add(1, std::sync::atomic::Ordering::SeqCst))
}

/// Wait until a server answers a status request in `ns`; panics after `timeout`.
pub fn wait_for_server(ns: &str, timeout: std::time::Duration) -> Box<lmoe_schema::ControlResponse> {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let peer = lmoe_client::Peer::new(ns, "test-wait").expect("peer");
    let ctl = lmoe_client::ControlClient::new(&peer).expect("control client");
    let end = std::time::Instant::now() + timeout;
    loop {
        match ctl.status(std::time::Duration::from_millis(500)) {
            Ok(r) => return r,
            Err(e) => {
                assert!(std::time::Instant::now() < end, "no server in {ns} within {timeout:?}: {e}");
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
        }
    }
}

/// Read a JSON-lines file.
pub fn read_jsonl(path: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines().filter(|l| !l.trim().is_empty()).map(|l| serde_json::from_str(l).expect("JSON line")).collect()
}

/// Wait until the server in `ns` has received at least one frame; panics after `timeout`.
pub fn wait_for_frames(ns: &str, timeout: std::time::Duration) {
    let end = std::time::Instant::now() + timeout;
    loop {
        let s = wait_for_server(ns, timeout);
        if s.counters.frames_received > 0 {
            return;
        }
        assert!(std::time::Instant::now() < end, "no frame reached the server in {ns} within {timeout:?}");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

/// Write the tiny fixture checkpoint's tensors with `edit` applied (name, shape, data),
/// and the fixture's metadata with `meta_edit` applied.
pub fn edited_tiny_checkpoint(
    path: &Path,
    edit: impl Fn(&str, &mut Vec<usize>, &mut Vec<f32>),
    meta_edit: impl Fn(&mut HashMap<String, String>),
) {
    let g = Golden::load(&fixture("tiny").join("policy.safetensors"));
    let spec = lmoe_model::policy::policy_spec(&lmoe_model::PolicyConfig::tiny()).expect("the tiny spec");
    let mut t: Vec<(String, Vec<usize>, Vec<f32>)> =
        spec.iter().map(|(s, _)| (s.name.clone(), g.shape(&s.name).to_vec(), g.get(&s.name).to_vec())).collect();
    for (n, s, d) in t.iter_mut() {
        edit(n, s, d);
    }
    let mut meta = g.metadata.clone();
    meta_edit(&mut meta);
    let refs: Vec<(&str, Vec<usize>, Vec<f32>)> =
        t.iter().map(|(n, s, d)| (n.as_str(), s.clone(), d.clone())).collect();
    write_f32(path, &refs, meta);
}

/// Checkpoints a server must refuse, for the tiny backbone, written into `dir`:
/// (what is wrong, path). `outside` is a valid checkpoint placed outside `dir`.
pub fn broken_checkpoints(dir: &Path, outside: &Path) -> Vec<(&'static str, PathBuf)> {
    let good = fixture("tiny").join("policy.safetensors");
    let bytes = std::fs::read(&good).expect("fixture");
    let p = |n: &str| dir.join(n);
    std::fs::write(p("truncated.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
    std::fs::write(p("garbage.safetensors"), b"this is not a checkpoint at all, just text").unwrap();
    edited_tiny_checkpoint(
        &p("misshaped.safetensors"),
        |n, s, d| {
            if n == "lcvr.view_embed" {
                *s = vec![9, s[1]];
                d.truncate(9 * s[1]);
            }
        },
        |_| {},
    );
    edited_tiny_checkpoint(
        &p("nan.safetensors"),
        |n, _, d| {
            if n == "denoiser.ln_f.bias" {
                d.fill(f32::NAN)
            }
        },
        |_| {},
    );
    edited_tiny_checkpoint(
        &p("format.safetensors"),
        |_, _, _| {},
        |m| {
            m.insert("lmoe.format".into(), "lmoe-policy-v999".into());
        },
    );
    std::fs::copy(fixture("alt").join("policy.safetensors"), p("mismatch.safetensors")).unwrap();
    std::fs::copy(&good, outside).unwrap();
    vec![
        ("truncated", p("truncated.safetensors")),
        ("garbage", p("garbage.safetensors")),
        ("mis-shaped", p("misshaped.safetensors")),
        ("non-finite", p("nan.safetensors")),
        ("wrong format version", p("format.safetensors")),
        ("backbone mismatch", p("mismatch.safetensors")),
        ("missing", p("missing.safetensors")),
        ("outside the allowed directory", outside.to_path_buf()),
    ]
}

/// Resident set size of a process in KiB (from /proc).
pub fn rss_kib(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("/proc status");
    s.lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .expect("VmRSS")
}

/// `lmoe infer --json` on the tiny backbone: `checkpoint` (default: the embedded heads),
/// an image, an instruction, proprio as `--proprio` text and a noise seed. Panics on failure.
pub fn infer_tiny(
    checkpoint: Option<&Path>,
    image: &Path,
    instruction: &str,
    proprio: &str,
    seed: u64,
) -> serde_json::Value {
    let ck = checkpoint.map_or("default".to_string(), |p| p.to_string_lossy().to_string());
    let seed = seed.to_string();
    let args = [
        "infer",
        "--backbone",
        "tiny",
        "--checkpoint",
        &ck,
        "--image",
        image.to_str().expect("UTF-8 path"),
        "--instruction",
        instruction,
        &format!("--proprio={proprio}"),
        "--noise-seed",
        &seed,
        "--json",
    ];
    let (ok, out, err) = run_lmoe(&args, &[]);
    assert!(ok, "lmoe infer failed: {err}");
    serde_json::from_str(out.trim()).expect("infer --json prints one object")
}

/// A ledger row's (or reply's) `proprio` array as `--proprio` text.
pub fn proprio_text(v: &serde_json::Value) -> String {
    let vals = v.as_array().expect("proprio array");
    vals.iter().map(|x| format!("{}", x.as_f64().expect("number") as f32)).collect::<Vec<_>>().join(",")
}

/// The largest difference between two `actions` arrays of rows (same shape required).
pub fn actions_diff(a: &serde_json::Value, b: &serde_json::Value) -> f64 {
    let flat = |v: &serde_json::Value| -> Vec<f64> {
        let rows = v.as_array().expect("rows");
        rows.iter().flat_map(|r| r.as_array().expect("row").iter().map(|x| x.as_f64().expect("number"))).collect()
    };
    let (x, y) = (flat(a), flat(b));
    assert_eq!(x.len(), y.len(), "action chunks of different shapes");
    x.iter().zip(&y).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max)
}

/// Write two seeded tiny checkpoints, `a.safetensors` and `b.safetensors`, into `dir`.
pub fn two_tiny_checkpoints(dir: &Path, seeds: (u64, u64)) {
    std::fs::create_dir_all(dir).expect("mkdir");
    for (name, seed) in [("a", seeds.0), ("b", seeds.1)] {
        let out = dir.join(format!("{name}.safetensors"));
        let seed = seed.to_string();
        let (ok, _, e) = run_lmoe(
            &["make-checkpoint", "--config", "tiny", "--seed", &seed, "--out", out.to_str().expect("UTF-8")],
            &[],
        );
        assert!(ok, "make-checkpoint: {e}");
    }
}

/// Start `lmoe serve --backbone tiny` in `ns` with `extra` arguments (logs in `logs`) and
/// wait until it answers.
pub fn tiny_server(ns: &str, extra: &[&str], logs: &Path) -> Proc {
    server_on(ns, "tiny", extra, logs)
}

/// Start `lmoe serve --backbone BACKBONE` in `ns` with `extra` arguments (logs in `logs`)
/// and wait until it answers.
pub fn server_on(ns: &str, backbone: &str, extra: &[&str], logs: &Path) -> Proc {
    let mut args = vec!["serve", "--namespace", ns, "--backbone", backbone];
    args.extend_from_slice(extra);
    let p = Proc::lmoe("server", &args, logs);
    wait_for_server(ns, std::time::Duration::from_secs(60));
    p
}

/// Start `lmoe camera` publishing `source` (an image or a directory) at `fps` in `ns`, and
/// wait until the server has received a frame.
/// `lmoe robot` in `ns` with `instruction`, noise seeds from `seed` (request `i` gets
/// `seed + i`) and a JSONL ledger at `ledger` (logs in `logs`).
pub fn robot_with_ledger(ns: &str, instruction: &str, seed: u64, ledger: &Path, logs: &Path) -> Proc {
    let seed = seed.to_string();
    let args = [
        "robot",
        "--namespace",
        ns,
        "--instruction",
        instruction,
        "--noise-seed",
        &seed,
        "--ledger",
        ledger.to_str().expect("UTF-8 path"),
    ];
    Proc::lmoe("robot", &args, logs)
}

pub fn camera_on(ns: &str, source: &Path, fps: &str, logs: &Path) -> Proc {
    let src = source.to_str().expect("UTF-8 path");
    let p = Proc::lmoe("camera", &["camera", "--namespace", ns, "--source", src, "--fps", fps], logs);
    wait_for_frames(ns, std::time::Duration::from_secs(60));
    p
}

/// Which optional interpreter a test wants, and whether this run must have it.
pub struct PythonNeed<'a> {
    /// The variable naming the interpreter; LMOE_PYTHON, then `python3`, when it is unset.
    pub var: &'a str,
    /// The variable that, when set, turns a missing interpreter or module into a failure
    /// (`.ci/run` sets LMOE_REQUIRE_PYTHON=1).
    pub require_var: &'a str,
    /// Modules it must import (none: it must only run).
    pub modules: &'a [&'a str],
}

impl PythonNeed<'_> {
    /// The usual need: LMOE_PYTHON, required by LMOE_REQUIRE_PYTHON.
    pub const fn of(modules: &'static [&'static str]) -> PythonNeed<'static> {
        PythonNeed { var: "LMOE_PYTHON", require_var: "LMOE_REQUIRE_PYTHON", modules }
    }
}

/// A Python that imports `need.modules`; `None`, saying SKIPPED, when there is none and the
/// run does not require it; a panic when it does.
pub fn python_with(need: &PythonNeed<'_>) -> Option<String> {
    let py = std::env::var(need.var).or_else(|_| std::env::var("LMOE_PYTHON")).unwrap_or_else(|_| "python3".into());
    let code = if need.modules.is_empty() { "pass".to_string() } else { format!("import {}", need.modules.join(", ")) };
    let ok = std::process::Command::new(&py).args(["-c", &code]).output().is_ok_and(|o| o.status.success());
    if ok {
        return Some(py);
    }
    let what = if need.modules.is_empty() { "run".to_string() } else { format!("import {}", need.modules.join(", ")) };
    assert!(std::env::var(need.require_var).is_err(), "{} is set but '{py}' cannot {what}", need.require_var);
    eprintln!("SKIPPED: '{py}' cannot {what}");
    None
}

/// A TCP port on loopback that was free a moment ago and that no other test of this process
/// was given. The probe socket is closed before the test's own process binds the port, so
/// the kernel may hand the same port to a second test running in parallel in that moment (a
/// gateway of one test then answered another's client): the ports given out are remembered
/// and never given twice.
pub fn free_port() -> u16 {
    static GIVEN: Mutex<Vec<u16>> = Mutex::new(Vec::new());
    let mut given = GIVEN.lock().unwrap_or_else(|e| e.into_inner());
    loop {
        let l = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
        let port = l.local_addr().expect("its address").port();
        if !given.contains(&port) {
            given.push(port);
            return port;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::free_port;

    #[test]
    fn free_port_never_gives_one_port_twice() {
        // A thousand probes of the kernel's ~28,000 ephemeral ports repeat one with a
        // probability near 1 (the birthday bound); the ports given out must not.
        let mut ports: Vec<u16> = (0..1000).map(|_| free_port()).collect();
        ports.sort_unstable();
        let before = ports.len();
        ports.dedup();
        assert_eq!(ports.len(), before, "a port was given twice");
    }
}
