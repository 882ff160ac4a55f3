//! Helpers shared by lmoe's cross-crate and multi-process tests.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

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

/// Path of the `lmoe` binary of this build profile, built once on first use (the tests
/// crate cannot depend on another package's binary directly).
pub fn lmoe_bin() -> PathBuf {
    static BUILT: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    BUILT
        .get_or_init(|| {
            let exe = std::env::current_exe().expect("test exe path");
            // target/<profile>/deps/<test> -> target/<profile>
            let profile_dir = exe.parent().and_then(Path::parent).expect("target dir").to_path_buf();
            let release = profile_dir.file_name().is_some_and(|n| n == "release");
            let mut cmd = std::process::Command::new(env!("CARGO"));
            cmd.args(["build", "-q", "-p", "lmoe", "--bin", "lmoe"]).current_dir(repo_root());
            if release {
                cmd.arg("--release");
            }
            let st = cmd.status().expect("cargo build -p lmoe");
            assert!(st.success(), "building lmoe failed");
            profile_dir.join("lmoe")
        })
        .clone()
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
