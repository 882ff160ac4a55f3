//! The host as speed figures and `lmoe info` name it.

/// The host as speed figures name it: CPU model, cores and the widest vector flags
/// (`avx512_bf16`, `avx512_vnni`, `avx512f`, `avx2`) that /proc/cpuinfo lists.
pub fn label() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = info
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split(':').nth(1))
        .unwrap_or("unknown CPU")
        .trim()
        .to_string();
    let flags: Vec<&str> =
        info.lines().find(|l| l.starts_with("flags")).map_or(vec![], |l| l.split_whitespace().collect());
    let wide: Vec<&str> =
        ["avx512_bf16", "avx512_vnni", "avx512f", "avx2"].into_iter().filter(|f| flags.contains(f)).collect();
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{model}, {cores} cores, {}", if wide.is_empty() { "no AVX2".to_string() } else { wide.join(" ") })
}
