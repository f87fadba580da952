//! The whole LaneGCN training step on the GPU against the CPU reference: forward (every stage
//! output, offsets, scores), pred_loss terms, every parameter gradient from
//! `LaneGcn::loss_and_grads`, and one Adam step; for `ModelConfig::tiny()` and for the
//! default (paper) config on a small batch. Tolerances, per tensor, relative to its largest
//! CPU magnitude m = max|cpu|:
//! - forward stage outputs / offsets / scores: |gpu − cpu| ≤ 1e-5·m + 1e-6;
//! - loss sums: ≤ 1e-4 relative; loss counts: exact;
//! - gradients: ≤ 5e-4·m + 1e-7 (long chains of GN backward amplify rounding differences);
//! - parameters after Adam (step 1, where the update is ≈ lr·sign(g)): ≤ 2·lr everywhere and
//!   ≤ 1e-6·max(1, |p|) for at least 99% of elements.
//!
//! Also: two steps from the same state are bit-identical on the GPU, and a repeated step of
//! the same batch allocates no new buffers.

use crate::common;

use common::gpu;
use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::gpu::NormChoice;
use lanegcn::backend::LaneConvOps;
use lanegcn::backend::{AdamParams, Backend};
use lanegcn::config::{LossConfig, ModelConfig};
use lanegcn::data::batch::Batch;
use lanegcn::data::toy::toy_scenario;
use lanegcn::model::{BatchTables, DevBatch, LaneGcn, ParamSet};

const LR: f32 = 1e-3;

struct StepOut {
    /// (name, values) of the forward outputs.
    fwd: Vec<(String, Vec<f32>)>,
    terms: Vec<f32>,
    grads: Vec<Vec<f32>>,
    params: Vec<Vec<f32>>,
}

fn train_step<B: Backend>(be: &mut B, cfg: &ModelConfig, ps: &ParamSet, batch: &Batch) -> StepOut {
    let bt = DevBatch::upload(be, batch, cfg);
    let mut model = LaneGcn::new(be, cfg, ps);
    let (terms, grads, fw) = model.loss_and_grads(be, &bt, &LossConfig::default());
    let mut fwd = Vec::new();
    for (name, v) in &fw.stages {
        fwd.push((name.to_string(), be.download(fw.tape.val(*v))));
    }
    fwd.push(("off".into(), be.download(fw.tape.val(fw.off))));
    fwd.push(("cls".into(), be.download(fw.tape.val(fw.cls))));
    drop(fw);
    let terms = be.download(&terms);
    let gh: Vec<Vec<f32>> = grads.iter().map(|g| be.download(g)).collect();
    let ap = AdamParams {
        lr: LR,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        step: 1,
    };
    for (i, g) in grads.iter().enumerate() {
        let shape = be.shape(g).to_vec();
        let mut m = be.zeros(&shape);
        let mut v = be.zeros(&shape);
        let mut p = model.params[i].clone();
        be.adam_step(&mut p, g, &mut m, &mut v, &ap);
        model.params[i] = p;
    }
    let params = model.params.iter().map(|p| be.download(p)).collect();
    StepOut {
        fwd,
        terms,
        grads: gh,
        params,
    }
}

fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0f32, |a, &b| a.max(b.abs()))
}

fn check_rel(what: &str, g: &[f32], c: &[f32], rel: f32, abs: f32) -> f32 {
    assert_eq!(g.len(), c.len(), "{what}: length");
    let m = max_abs(c);
    let mut worst = 0f32;
    for (i, (&a, &b)) in g.iter().zip(c).enumerate() {
        let d = (a - b).abs();
        assert!(
            d <= rel * m + abs && a.is_finite(),
            "{what}[{i}]: gpu {a} vs cpu {b} (|d| {d:e}, max|cpu| {m:e}, allowed {:e})",
            rel * m + abs
        );
        worst = worst.max(d / m.max(1e-30));
    }
    worst
}

fn compare(label: &str, names: &[String], g: &StepOut, c: &StepOut) {
    for ((n, gv), (_, cv)) in g.fwd.iter().zip(&c.fwd) {
        let w = check_rel(&format!("{label} forward {n}"), gv, cv, 1e-5, 1e-6);
        eprintln!("{label} forward {n}: max rel err {w:.2e}");
    }
    eprintln!("{label} terms gpu {:?} cpu {:?}", g.terms, c.terms);
    for j in [0, 2] {
        let d = (g.terms[j] - c.terms[j]).abs();
        assert!(
            d <= 1e-4 * c.terms[j].abs().max(1e-3),
            "{label} loss term {j}: {:?} vs {:?}",
            g.terms,
            c.terms
        );
    }
    assert_eq!(g.terms[1], c.terms[1], "{label}: num_cls");
    assert_eq!(g.terms[3], c.terms[3], "{label}: num_reg");
    let mut worst = (0f32, String::new());
    for (i, n) in names.iter().enumerate() {
        let w = check_rel(
            &format!("{label} grad {n}"),
            &g.grads[i],
            &c.grads[i],
            5e-4,
            1e-7,
        );
        if w > worst.0 {
            worst = (w, n.clone());
        }
    }
    eprintln!(
        "{label}: worst gradient rel err {:.2e} ({})",
        worst.0, worst.1
    );
    let (mut total, mut close) = (0usize, 0usize);
    for (i, n) in names.iter().enumerate() {
        for (j, (&a, &b)) in g.params[i].iter().zip(&c.params[i]).enumerate() {
            let d = (a - b).abs();
            assert!(
                d <= 2.0 * LR * 1.001,
                "{label} param {n}[{j}] after Adam: {a} vs {b}"
            );
            total += 1;
            close += (d <= 1e-6 * b.abs().max(1.0)) as usize;
        }
    }
    let frac = close as f64 / total as f64;
    eprintln!("{label}: {close}/{total} params within 1e-6 after Adam ({frac:.5})");
    assert!(
        frac >= 0.99,
        "{label}: only {frac} of parameters agree after Adam"
    );
}

fn batch(cfg: &ModelConfig, seeds: &[u64], actors: usize, lanes: usize, nodes: usize) -> Batch {
    let sc: Vec<_> = seeds
        .iter()
        .map(|&s| toy_scenario(s, actors, lanes, nodes, cfg))
        .collect();
    let refs: Vec<&_> = sc.iter().collect();
    Batch::new(&refs, cfg)
}

#[test]
fn tiny_config_training_step_matches_cpu() {
    let cfg = ModelConfig::tiny();
    let ps = ParamSet::init(&cfg, 3);
    let b = batch(&cfg, &[1, 2, 3], 5, 4, 6);
    let c = train_step(&mut CpuBackend::<f32>::new(), &cfg, &ps, &b);
    let mut g = gpu();
    let gs = train_step(&mut g, &cfg, &ps, &b);
    compare("tiny", &ps.names, &gs, &c);
}

#[test]
fn default_config_training_step_matches_cpu() {
    let cfg = ModelConfig::default();
    let ps = ParamSet::init(&cfg, 7);
    let b = batch(&cfg, &[11, 12], 6, 6, 10);
    let c = train_step(&mut CpuBackend::<f32>::new(), &cfg, &ps, &b);
    let mut g = gpu();
    let gs = train_step(&mut g, &cfg, &ps, &b);
    compare("default", &ps.names, &gs, &c);
}

/// The kernel forms a hardware adapter picks (workgroup-per-row GroupNorm), forced here where
/// CI only has lavapipe (which picks thread-per-row), on the whole default-model step.
#[test]
fn default_config_training_step_matches_cpu_with_hardware_kernel_choices() {
    let cfg = ModelConfig::default();
    let ps = ParamSet::init(&cfg, 7);
    let b = batch(&cfg, &[11, 12], 6, 6, 10);
    let c = train_step(&mut CpuBackend::<f32>::new(), &cfg, &ps, &b);
    let mut g = gpu();
    g.set_norm_kernel(NormChoice::WorkgroupPerRow);
    let gs = train_step(&mut g, &cfg, &ps, &b);
    compare("default, workgroup-per-row GroupNorm", &ps.names, &gs, &c);
}

#[test]
fn training_step_is_bit_identical_and_allocation_free_when_repeated() {
    let cfg = ModelConfig::tiny();
    let ps = ParamSet::init(&cfg, 5);
    let b = batch(&cfg, &[21, 22], 7, 5, 6);
    let mut g = gpu();
    let a = train_step(&mut g, &cfg, &ps, &b);
    let before = g.pool_stats();
    let a2 = train_step(&mut g, &cfg, &ps, &b);
    let after = g.pool_stats();
    let bits = |v: &[Vec<f32>]| -> Vec<Vec<u32>> {
        v.iter()
            .map(|x| x.iter().map(|f| f.to_bits()).collect())
            .collect()
    };
    assert_eq!(
        bits(&a.grads),
        bits(&a2.grads),
        "gradients differ between two identical steps"
    );
    assert_eq!(
        bits(&a.params),
        bits(&a2.params),
        "parameters differ between two identical steps"
    );
    assert_eq!(
        a.terms.iter().map(|f| f.to_bits()).collect::<Vec<_>>(),
        a2.terms.iter().map(|f| f.to_bits()).collect::<Vec<_>>()
    );
    assert_eq!(
        before, after,
        "the second step of the same batch created buffers"
    );
}

/// The non-finite guard on the GPU: the flag kernel finds the first tensor with a NaN or an
/// Inf (and only reads back one flag per tensor).
#[test]
fn gpu_first_non_finite_finds_nan_and_inf() {
    use lanegcn::backend::prelude::*;
    let mut g = lanegcn::backend::gpu::GpuBackend::new()
        .expect("a wgpu adapter (lavapipe: apt-get install mesa-vulkan-drivers)");
    let ok: Vec<f32> = (0..1000).map(|i| i as f32 * 0.5 - 3.0).collect();
    let a = g.upload(&ok, &[1000]);
    let e = g.upload(&[], &[0]);
    let mut bad = ok.clone();
    bad[777] = f32::NAN;
    let b = g.upload(&bad, &[1000]);
    let mut inf = ok.clone();
    inf[3] = f32::NEG_INFINITY;
    let c = g.upload(&inf, &[1000]);
    assert_eq!(g.first_non_finite(&[&a, &e, &a]), None);
    assert_eq!(g.first_non_finite(&[&a, &e, &b, &c]), Some(2));
    assert_eq!(g.first_non_finite(&[&a, &c]), Some(1));
    // At the edges of a tensor in the packed check: its last element, and the first.
    let mut last = ok.clone();
    last[999] = f32::INFINITY;
    let d = g.upload(&last, &[1000]);
    let one = g.upload(&[f32::NAN], &[1]);
    assert_eq!(g.first_non_finite(&[&a, &e, &a, &d]), Some(3));
    assert_eq!(g.first_non_finite(&[&e, &one, &a]), Some(1));
    assert_eq!(g.first_non_finite(&[&a, &e]), None);
}

/// Resume on the GPU backend: a run interrupted mid-epoch and resumed from its checkpoint ends
/// with the parameters of the uninterrupted run, bit for bit. This goes through the packed
/// optimizer state (parameters and moments as views of one buffer each, `adam_step_all`),
/// its download into the checkpoint and its re-packing after the upload.
#[test]
fn gpu_resume_is_bit_identical() {
    use lanegcn::config::Config;
    use lanegcn::run::training::{train, TrainData, TrainOptions};
    let cfg = Config {
        model: ModelConfig::tiny(),
        ..Default::default()
    };
    let set: Vec<_> = (0..10)
        .map(|i| toy_scenario(300 + i as u64, 3 + i as usize % 4, 3, 4, &cfg.model))
        .collect();
    let tmp = |n: &str| {
        let d = std::env::temp_dir().join(format!("lanegcn-gpu-resume-{n}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    };
    let opts = |out: std::path::PathBuf| TrainOptions {
        epochs: 3,
        batch_size: 3,
        seed: 11,
        out,
        ..Default::default()
    };
    let mut g = lanegcn::backend::gpu::GpuBackend::new()
        .expect("a wgpu adapter (lavapipe: apt-get install mesa-vulkan-drivers)");
    let full_dir = tmp("full");
    let full = train(
        &mut g,
        &cfg,
        &opts(full_dir.clone()),
        TrainData::scenarios(&set, None),
    )
    .unwrap();
    assert_eq!(full.steps, 9);
    let dir = tmp("resumed");
    let mut o = opts(dir.clone());
    o.max_steps = Some(4);
    train(&mut g, &cfg, &o, TrainData::scenarios(&set, None)).unwrap();
    o.resume = Some(dir.join("last.safetensors"));
    o.max_steps = None;
    let resumed = train(&mut g, &cfg, &o, TrainData::scenarios(&set, None)).unwrap();
    for (i, (a, b)) in full
        .params
        .values
        .iter()
        .zip(&resumed.params.values)
        .enumerate()
    {
        assert!(
            a == b,
            "parameter {} differs after resume",
            full.params.names[i]
        );
    }
    let _ = std::fs::remove_dir_all(full_dir);
    let _ = std::fs::remove_dir_all(dir);
}

/// The batch's tables built on another thread, as the data workers build them, and uploaded
/// in one write give the step of the inline upload (`DevBatch::upload`) bit for bit, in the
/// dense (tiny, 8 channels) and the sender-compacted (default, 128 channels) LaneConv layouts.
#[test]
fn training_step_with_worker_built_tables_is_bit_identical() {
    for (name, cfg) in [
        ("tiny", ModelConfig::tiny()),
        ("default", ModelConfig::default()),
    ] {
        let b = batch(&cfg, &[11, 12], 6, 6, 10);
        let mut g = gpu();
        let inline = common::step_digest(&mut g, &cfg, &b, |be, b| DevBatch::upload(be, b, &cfg));
        let layout = g.table_layout();
        let tables = std::thread::scope(|s| {
            s.spawn(|| BatchTables::new(&b, &cfg, &layout))
                .join()
                .unwrap()
        });
        let worker = common::step_digest(&mut g, &cfg, &b, |be, b| {
            DevBatch::upload_tables(be, b, &tables, &cfg)
        });
        eprintln!("{name}: step digest {inline:016x}");
        assert_eq!(
            inline, worker,
            "{name}: the worker-built tables change the step"
        );
    }
}

/// A batch, its LaneConv tables and pair distances included, goes to the GPU in one write;
/// a repeated step of the same batch and Adam scalars writes nothing else (the dispatch
/// parameters are cached; in training Adam's step size changes each step, one more write).
#[test]
fn a_batch_is_one_write_and_a_repeated_step_writes_only_it() {
    let cfg = ModelConfig::default();
    let b = batch(&cfg, &[11, 12], 6, 6, 10);
    let mut g = gpu();
    let tables = BatchTables::new(&b, &cfg, &g.table_layout());
    let ps = ParamSet::init(&cfg, 7);
    let mut model = LaneGcn::new(&mut g, &cfg, &ps);
    let (mut m, mut v) = lanegcn::model::adam_moments(&mut g, &model, &ps.shapes, None);
    let ap = AdamParams {
        lr: 1e-9,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        step: 1,
    };
    let writes = |g: &lanegcn::backend::gpu::GpuBackend| g.counters().upload_writes;
    for step in 0..2 {
        let w0 = writes(&g);
        let bt = DevBatch::upload_tables(&mut g, &b, &tables, &cfg);
        assert_eq!(writes(&g) - w0, 1, "the batch's upload took several writes");
        let out = lanegcn::model::train_step(
            &mut g,
            &mut model,
            &mut m,
            &mut v,
            &bt,
            &LossConfig::default(),
            &ap,
            &lanegcn::dist::Single,
        );
        assert!(out.rejected.is_none());
        let w = writes(&g) - w0;
        eprintln!("step {step}: {w} upload writes");
        if step == 1 {
            assert_eq!(w, 1, "a repeated step wrote more than its batch");
        }
    }
}

/// The step as `train` runs it (gradients written into the gradient arena, the guard and
/// Adam proposed over the arenas): loss terms, gradients, parameters and moments as bits.
fn arena_step(
    g: &mut lanegcn::backend::gpu::GpuBackend,
    cfg: &ModelConfig,
    ps: &ParamSet,
    b: &Batch,
) -> Vec<Vec<u32>> {
    use lanegcn::backend::prelude::*;
    use lanegcn::model::adam_moments;
    let bt = DevBatch::upload(g, b, cfg);
    let model = LaneGcn::new(g, cfg, ps);
    let shapes: Vec<Vec<usize>> = model.params.iter().map(|p| g.shape(p).to_vec()).collect();
    let (m, v) = adam_moments(g, &model, &shapes, None);
    let dests = g.grad_arena(&model.params);
    assert!(dests.is_some(), "the GPU writes gradients into an arena");
    let (t, grads, fw) =
        model.loss_and_grads_into(g, &bt, &LossConfig::default(), dests.as_deref());
    drop(fw);
    let ap = AdamParams {
        lr: LR,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        step: 1,
    };
    let prop = g.adam_propose(&model.params, &grads, &m, &v, &ap, Some(&t));
    let bits = |x: &[f32]| x.iter().map(|f| f.to_bits()).collect::<Vec<u32>>();
    let mut out = vec![bits(prop.terms.as_ref().expect("terms"))];
    for ts in [&grads, &prop.params, &prop.m, &prop.v] {
        for x in ts.iter() {
            out.push(bits(&g.download(x)));
        }
    }
    out
}

/// Deferring the parameter-gradient sums (one dispatch for all of a step's dγ/dβ and bias
/// gradients) changes no bit of the step, and removes dispatches.
#[test]
fn deferred_gradient_sums_leave_the_training_step_bit_identical() {
    let cfg = ModelConfig::default();
    let ps = ParamSet::init(&cfg, 9);
    let b = batch(&cfg, &[31, 32], 6, 6, 10);
    let mut on = gpu();
    let a = arena_step(&mut on, &cfg, &ps, &b);
    let mut off = gpu();
    off.set_deferred_reductions(false);
    let c = arena_step(&mut off, &cfg, &ps, &b);
    assert_eq!(a.len(), c.len());
    for (i, (x, y)) in a.iter().zip(&c).enumerate() {
        assert!(
            x == y,
            "tensor {i} of the step differs with deferral on and off"
        );
    }
    let (d_on, d_off) = (on.counters().dispatches, off.counters().dispatches);
    eprintln!("dispatches: {d_on} deferred, {d_off} immediate");
    assert!(
        d_on + 50 < d_off,
        "{d_on} dispatches deferred, {d_off} immediate"
    );
}
