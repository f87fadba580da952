//! Helpers shared by several test binaries (`mod common;`).

use std::path::Path;

/// Asserts two parameter sets are bit-identical, naming the first tensor that differs.
#[allow(dead_code)] // not every test binary that includes this module uses every helper
pub fn assert_same_params(a: &lanegcn::model::ParamSet, b: &lanegcn::model::ParamSet, what: &str) {
    for (i, (x, y)) in a.values.iter().zip(&b.values).enumerate() {
        assert!(x == y, "parameter {} differs {what}", a.names[i]);
    }
}

/// Mean training loss of the first and of the last `k` logged steps of a run directory's
/// `metrics.jsonl`.
#[allow(dead_code)]
pub fn first_last_mean_loss(run: &Path, k: usize) -> (f64, f64) {
    let log = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let losses: Vec<f64> = log
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "train")
        .map(|v| v["loss"].as_f64().unwrap())
        .collect();
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
    (mean(&losses[..k]), mean(&losses[losses.len() - k..]))
}
