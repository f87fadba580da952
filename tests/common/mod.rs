//! Helpers shared by several test crates (`mod common;`).

use lanegcn::backend::gpu::GpuBackend;
use lanegcn::backend::Csr;
use lanegcn::config::{Config, ModelConfig};
use lanegcn::model::checkpoint::{Checkpoint, Progress};
use lanegcn::model::ParamSet;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};

/// The GPU backend on the best adapter; with none, the test fails (it never skips).
#[allow(dead_code)]
pub fn gpu() -> GpuBackend {
    GpuBackend::new().unwrap_or_else(|e| {
        panic!("the GPU tests need a wgpu adapter (CI installs Mesa lavapipe): {e:#}")
    })
}

/// `n` uniform values in [lo, hi) from a seeded ChaCha8.
#[allow(dead_code)]
pub fn rnd(seed: u64, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| r.gen_range(lo..hi)).collect()
}

/// A random CSR of `nnz` (receiver, sender) edges over `rows` × `cols` (duplicates kept).
#[allow(dead_code)]
pub fn rand_csr(seed: u64, rows: usize, cols: usize, nnz: usize) -> Csr {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let (mut u, mut v) = (Vec::new(), Vec::new());
    if rows > 0 && cols > 0 {
        for _ in 0..nnz {
            u.push(r.gen_range(0..rows as u32));
            v.push(r.gen_range(0..cols as u32));
        }
    }
    Csr::from_edges(rows, &u, &v)
}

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

/// An empty scratch folder `lanegcn-test-{prefix}-{name}-{pid}` under the system temp folder.
#[allow(dead_code)]
pub fn scratch(prefix: &str, name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "lanegcn-test-{prefix}-{name}-{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The tiny model of `ModelConfig::tiny` with `obs` observed and `pred` predicted steps.
#[allow(dead_code)]
pub fn tiny(obs: usize, pred: usize) -> Config {
    let mut c = Config {
        model: ModelConfig::tiny(),
        ..Default::default()
    };
    c.model.obs_steps = obs;
    c.model.pred_steps = pred;
    c
}

/// An untrained checkpoint of `cfg` (weights drawn with seed 3) written to `path`.
#[allow(dead_code)]
pub fn save_checkpoint(cfg: &Config, path: &Path) {
    Checkpoint {
        params: ParamSet::init(&cfg.model, 3),
        m: Vec::new(),
        v: Vec::new(),
        progress: Progress::default(),
        config: cfg.clone(),
    }
    .save(path)
    .unwrap();
}

/// An adapter as `list_adapters` reports it (only the fields the device policy reads matter).
#[allow(dead_code)]
pub fn adapter(name: &str, pci: &str, software: bool) -> lanegcn::backend::gpu::AdapterSummary {
    lanegcn::backend::gpu::AdapterSummary {
        name: name.into(),
        backend: "Vulkan".into(),
        device_type: if software { "Cpu" } else { "DiscreteGpu" }.into(),
        driver: String::new(),
        pci_bus_id: pci.into(),
        is_software: software,
        max_storage_buffer_binding_size: 1 << 30,
        max_buffer_size: 1 << 30,
        max_compute_workgroup_storage_size: 16384,
        max_compute_invocations_per_workgroup: 256,
        max_compute_workgroups_per_dimension: 65535,
        max_storage_buffers_per_shader_stage: 8,
        timestamp_query: true,
    }
}

/// An FNV-1a digest of the state after one `train_step` (upload, loss, gradients, the
/// non-finite guard and Adam) of `cfg` from `ParamSet::init(cfg, 7)` on `batch`, the batch
/// put on the backend by `upload`: the parameters, both moments and the loss terms, bit for
/// bit. Two ways of uploading the same batch give the same digest only if the step is
/// bit-identical.
#[allow(dead_code)]
pub fn step_digest<B: lanegcn::backend::Backend>(
    be: &mut B,
    cfg: &ModelConfig,
    batch: &lanegcn::data::batch::Batch,
    upload: impl FnOnce(&mut B, &lanegcn::data::batch::Batch) -> lanegcn::model::DevBatch<B>,
) -> u64 {
    use lanegcn::model::{adam_moments, train_step, LaneGcn};
    let ps = ParamSet::init(cfg, 7);
    let mut model = LaneGcn::new(be, cfg, &ps);
    let (mut m, mut v) = adam_moments(be, &model, &ps.shapes, None);
    let bt = upload(be, batch);
    let ap = lanegcn::backend::AdamParams {
        lr: 1e-3,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        step: 1,
    };
    let lc = lanegcn::config::LossConfig::default();
    let out = train_step(
        be,
        &mut model,
        &mut m,
        &mut v,
        &bt,
        &lc,
        &ap,
        &lanegcn::dist::Single,
    );
    assert!(out.rejected.is_none(), "step rejected: {:?}", out.rejected);
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut eat = |w: u64| {
        for b in w.to_le_bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    };
    for t in out.terms {
        eat(t.to_bits());
    }
    for t in model.params.iter().chain(&m).chain(&v) {
        for x in be.download(t) {
            eat(x.to_bits() as u64);
        }
    }
    h
}
