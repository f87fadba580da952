//! GPU memory is bounded and explained: fine size classes for large buffers, a budget that
//! evicts free buffers, and an out-of-memory error that says what was asked and what fits.

use lanegcn::backend::gpu::{parse_bytes, size_class, GpuBackend};
use lanegcn::backend::prelude::*;

const MIB: u64 = 1 << 20;

fn gpu() -> GpuBackend {
    GpuBackend::new().expect("a GPU adapter (lavapipe on CI)")
}

#[test]
fn size_classes_waste_at_most_an_eighth_above_a_mebibyte() {
    let max = 1 << 40;
    for bytes in [1, 255, 257, 4096, 1000, MIB - 1, MIB] {
        assert_eq!(size_class(bytes, max), bytes.max(256).next_power_of_two());
    }
    let mut prev = 0;
    for bytes in (1..4000).map(|i| MIB + i * 123_457) {
        let c = size_class(bytes, max);
        assert!(c >= bytes && c >= prev, "class {c} of {bytes}");
        assert!(
            (c - bytes) * 8 <= bytes,
            "class {c} wastes more than 1/8 of {bytes}"
        );
        prev = c;
    }
    // A 300 MB LaneConv product: 288 MiB, not 512 MiB.
    assert_eq!(size_class(300_000_000, max), 288 * MIB);
    // Past the adapter's largest buffer: the exact size rounded to 256 B.
    assert_eq!(size_class(290_000_000, 295_000_000), 290_000_128);
}

#[test]
fn sizes_parse_with_binary_suffixes() {
    assert_eq!(parse_bytes("6G"), Some(6 << 30));
    assert_eq!(parse_bytes("6000m"), Some(6000 << 20));
    assert_eq!(parse_bytes("512KiB"), Some(512 << 10));
    assert_eq!(parse_bytes("1.5g"), Some(3 << 29));
    assert_eq!(parse_bytes("1234"), Some(1234));
    for bad in ["", "G", "lots", "-1G", "0"] {
        assert_eq!(parse_bytes(bad), None, "{bad}");
    }
}

#[test]
fn the_budget_evicts_free_buffers_instead_of_growing() {
    let mut be = gpu();
    be.set_memory_budget(Some(16 * MIB));
    // Batches of different sizes: each size class's free buffers would otherwise stay.
    for n in [1usize, 2, 3, 2, 1, 3] {
        let t = be.zeros(&[n * 1024 * 1024]); // n × 4 MiB
        let t2 = be.upload(&vec![1.0; 1024], &[1024]);
        be.sync();
        drop((t, t2));
    }
    let st = be.pool_stats();
    assert!(st.peak_held_bytes <= 16 * MIB, "{st:?}");
    assert!(st.evicted_bytes > 0, "nothing evicted: {st:?}");
    assert!(st.peak_live_bytes >= 12 * MIB + 4096, "{st:?}");
    // Data stays right across evictions.
    let t = be.upload(&[1.0, 2.0, 3.0], &[3]);
    assert_eq!(be.download(&t), vec![1.0, 2.0, 3.0]);
}

#[test]
fn running_out_of_memory_says_what_was_asked_and_what_fits() {
    let mut be = gpu();
    be.set_memory_budget(Some(8 * MIB));
    let keep = be.zeros(&[1024 * 1024]); // 4 MiB live
    let err = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        drop(be.zeros(&[2 * 1024 * 1024])) // 8 MiB more: over the budget
    }))
    .expect_err("over the budget must fail");
    let msg = err
        .downcast_ref::<String>()
        .cloned()
        .unwrap_or_else(|| err.downcast_ref::<&str>().unwrap_or(&"").to_string());
    eprintln!("{msg}");
    for part in [
        "out of GPU memory",
        "8388608 bytes",
        "4.0 MiB in use",
        "budget 8.0 MiB",
        "--batch-size",
        "LANEGCN_GPU_MEMORY",
        be.context().info.name.as_str(),
    ] {
        assert!(msg.contains(part), "message lacks `{part}`: {msg}");
    }
    // The 8 MiB budget holds two thirds of the 12 MiB this step needs.
    assert!(msg.contains("about 66%"), "{msg}");
    drop(keep);
    // The pending clear of `keep` holds its buffer until submitted.
    be.sync();
    // Under the budget it works again.
    let t = be.zeros(&[1024 * 1024]);
    assert_eq!(be.download(&t).len(), 1024 * 1024);
}

#[test]
fn zero_or_backward_timestamps_are_detected() {
    use lanegcn::backend::gpu::timestamps_plausible;
    assert!(timestamps_plausible(&[10, 20, 20, 35]));
    assert!(!timestamps_plausible(&[0, 0, 0, 0]));
    assert!(!timestamps_plausible(&[30, 20]));
}

/// `lanegcn info --batch-size` against the pool: one training step of the default (paper)
/// model on four small synthetic scenes (4–8 actors, an 80 m crop, as `gpu_step_profile`),
/// whose peaks the shape-only estimate must give within 10% (it leaves out the GPU's small
/// scratch buffers, so it may fall short, never far).
#[test]
fn the_estimate_of_a_step_matches_the_pool_within_10_percent() {
    use lanegcn::config::Config;
    use lanegcn::data::batch::Batch;
    use lanegcn::data::preprocess::PreprocessConfig;
    use lanegcn::data::synthetic::{SyntheticConfig, SyntheticWorld};
    use lanegcn::diagnostics::memory::{estimate, DeviceLimits};
    use lanegcn::model::{DevBatch, LaneGcn, ParamSet};
    let cfg = Config::default();
    let world = SyntheticWorld::new(
        &SyntheticConfig {
            actors: (4, 8),
            ..Default::default()
        },
        0,
    );
    let pc = PreprocessConfig {
        pred_range: [-40.0, 40.0, -40.0, 40.0],
        ..PreprocessConfig::av1()
    };
    let sc: Vec<_> = (0..4).map(|i| world.scenario(i, &pc).unwrap()).collect();
    let b = Batch::new(&sc.iter().collect::<Vec<_>>(), &cfg.model);

    let mut be = gpu();
    let l = &be.context().limits;
    let lim = DeviceLimits {
        max_binding: l.max_storage_buffer_binding_size,
        max_buffer: l.max_buffer_size,
        align: l.min_storage_buffer_offset_alignment as u64,
        budget: None,
    };
    let est = estimate(&cfg.model, &cfg.loss, &b, lim);
    let ps = ParamSet::init(&cfg.model, 0);
    let mut model = LaneGcn::new(&mut be, &cfg.model, &ps);
    let zeros = |be: &mut GpuBackend, model: &LaneGcn<GpuBackend>| -> Vec<_> {
        model.params.iter().map(|p| be.zeros(be.shape(p))).collect()
    };
    let (mut m, mut v) = (zeros(&mut be, &model), zeros(&mut be, &model));
    let bt = DevBatch::upload(&mut be, &b, &cfg.model);
    let (terms, g, fw) = model.loss_and_grads(&mut be, &bt, &cfg.loss);
    drop(fw);
    be.download(&terms);
    assert_eq!(be.first_non_finite(&g.iter().collect::<Vec<_>>()), None);
    let ap = lanegcn::backend::AdamParams {
        lr: 1e-9,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        step: 1,
    };
    be.adam_step_all(&mut model.params, &g, &mut m, &mut v, &ap);
    be.sync();
    let st = be.pool_stats();
    eprintln!("{est:?}\n{st:?}");
    let near = |e: u64, got: u64, what: &str| {
        let r = e as f64 / got as f64;
        assert!(
            (0.9..=1.1).contains(&r),
            "{what}: estimated {e} B, measured {got} B ({r:.3})"
        );
    };
    near(est.live_peak, st.peak_live_bytes, "live peak");
    near(est.pool_peak, st.peak_held_bytes, "pool peak");
    assert_eq!(est.params_grads_adam, 16 * ps.num_elements() as u64);
    assert!(est.pool_peak >= est.live_peak);
}

/// Without a device: the estimate grows with the batch, and the pool's classes cost at most
/// an eighth above 1 MiB, plus the free buffers kept for reuse.
#[test]
fn the_estimate_grows_with_the_batch() {
    use lanegcn::config::Config;
    use lanegcn::diagnostics::memory::{estimate, representative_batch, DeviceLimits};
    let cfg = Config::default();
    let e = |n| {
        estimate(
            &cfg.model,
            &cfg.loss,
            &representative_batch(&cfg.model, n),
            DeviceLimits::default(),
        )
    };
    let (e1, e4) = (e(1), e(4));
    assert_eq!(e4.shape.scenarios, 4);
    assert!(e4.shape.nodes > 3 * e1.shape.nodes, "{e1:?} {e4:?}");
    assert!(e4.live_peak > e1.live_peak + 2 * (e1.live_peak - e1.params_grads_adam));
    for x in [e1, e4] {
        assert!(x.live_peak > x.params_grads_adam, "{x:?}");
        assert!(
            x.pool_peak >= x.live_peak && x.pool_peak < 2 * x.live_peak,
            "{x:?}"
        );
    }
}

/// `train` on lavapipe with a memory budget from `--gpu-memory` and/or `LANEGCN_GPU_MEMORY`:
/// (exit code, stderr).
fn train_with_budget(
    dir: &std::path::Path,
    flag: Option<&str>,
    var: Option<&str>,
) -> (Option<i32>, String) {
    let cfg = dir.join("tiny.toml");
    std::fs::write(
        &cfg,
        "[model]\nchannels = 8\nactor_widths = [4, 6, 8]\nnum_scales = 2\nnum_lane_blocks = 1\nnum_att_blocks = 1\n",
    )
    .unwrap();
    // A fresh run directory each time: a refused run may leave its config.json.
    static RUN: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let out = dir.join(format!(
        "run{}",
        RUN.fetch_add(1, std::sync::atomic::Ordering::SeqCst)
    ));
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_lanegcn"));
    c.args(["train", "--device", "gpu", "--adapter", "llvmpipe"])
        .args([
            "--data",
            "synthetic:4",
            "--val",
            "synthetic:2:5",
            "--batch-size",
            "2",
        ])
        .args(["--max-steps", "1", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .env_remove("LANEGCN_GPU_MEMORY");
    if let Some(f) = flag {
        c.args(["--gpu-memory", f]);
    }
    if let Some(v) = var {
        c.env("LANEGCN_GPU_MEMORY", v);
    }
    let o = c.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    if o.status.code() != Some(0) {
        assert!(!out.join("last.safetensors").exists(), "{err}");
    }
    (o.status.code(), err)
}

/// The budget of `--gpu-memory` or `LANEGCN_GPU_MEMORY` reaches the GPU backend's pool: a
/// step that needs more than it is refused before training, with the budget in the message;
/// the flag wins over the variable; unreadable or zero values are usage errors; an empty
/// variable counts as unset.
#[test]
fn gpu_memory_and_its_env_var_bound_the_pool_and_the_flag_wins() {
    let dir = std::env::temp_dir().join(format!("lanegcn-gpumem-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    // The tiny model's parameters fit in 1 MiB, its pre-flight step does not.
    let refused = |code: Option<i32>, err: &str, budget: &str| {
        assert_eq!(code, Some(1), "{err}");
        assert!(
            err.contains("pre-flight step")
                && err.contains("out of GPU memory (over the memory budget)")
                && err.contains(&format!("budget {budget}")),
            "{err}"
        );
    };
    let (code, err) = train_with_budget(&dir, None, Some("1M"));
    refused(code, &err, "1.0 MiB");
    // Below even the parameters and their Adam moments: an error too, not a panic.
    let (code, err) = train_with_budget(&dir, Some("64K"), None);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("uploading the model")
            && err.contains("out of GPU memory")
            && !err.contains("panicked"),
        "{err}"
    );
    let (code, err) = train_with_budget(&dir, Some("2M"), None);
    refused(code, &err, "2.0 MiB");
    let (code, err) = train_with_budget(&dir, Some("2M"), Some("1M"));
    refused(code, &err, "2.0 MiB");
    // Usage errors (status 2), from the flag or the variable.
    for (flag, var) in [
        (Some("0"), None),
        (Some("lots"), None),
        (None, Some("lots")),
    ] {
        let (code, err) = train_with_budget(&dir, flag, var);
        assert_eq!(code, Some(2), "{flag:?} {var:?}: {err}");
        assert!(err.contains("--gpu-memory"), "{err}");
    }
    // A budget the step fits in trains, the flag's over the variable's; an empty variable
    // is no budget.
    let (code, err) = train_with_budget(&dir, Some("256M"), Some("1M"));
    assert_eq!(code, Some(0), "{err}");
    let (code, err) = train_with_budget(&dir, None, Some(""));
    assert_eq!(code, Some(0), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Real training has another batch shape every step. Bind groups are keyed by the pooled
/// buffers (whole-buffer bindings, the parameters in a dynamic uniform offset), so once the
/// pool holds buffers of the classes the shapes need, a step of a new shape creates few.
#[test]
fn bind_groups_are_reused_across_batch_shapes() {
    use lanegcn::config::Config;
    use lanegcn::data::batch::Batch;
    use lanegcn::data::preprocess::PreprocessConfig;
    use lanegcn::data::synthetic::{SyntheticConfig, SyntheticWorld};
    use lanegcn::model::{adam_moments, train_step, DevBatch, LaneGcn, ParamSet};
    // The paper's blocks and scales (so the dispatches of the default model), at a width that
    // keeps the 24 steps short on a software adapter: bind groups do not depend on widths.
    let mut cfg = Config::default();
    cfg.model.channels = 32;
    cfg.model.actor_widths = vec![16, 32, 32];
    let world = SyntheticWorld::new(
        &SyntheticConfig {
            actors: (3, 9),
            ..Default::default()
        },
        0,
    );
    let pc = PreprocessConfig {
        pred_range: [-40.0, 40.0, -40.0, 40.0],
        ..PreprocessConfig::av1()
    };
    // Eight batches of two scenarios, each of its own shape.
    let scenes: Vec<_> = (0..16).map(|i| world.scenario(i, &pc).unwrap()).collect();
    let batches: Vec<Batch> = scenes
        .chunks(2)
        .map(|c| Batch::new(&c.iter().collect::<Vec<_>>(), &cfg.model))
        .collect();
    let shapes: std::collections::BTreeSet<_> = batches
        .iter()
        .map(|b| (b.num_actors(), b.num_nodes()))
        .collect();
    assert!(shapes.len() >= 6, "batch shapes {shapes:?}");

    let mut be = gpu();
    let ps = ParamSet::init(&cfg.model, 0);
    let mut model = LaneGcn::new(&mut be, &cfg.model, &ps);
    let pshapes: Vec<Vec<usize>> = model.params.iter().map(|p| be.shape(p).to_vec()).collect();
    let (mut m, mut v) = adam_moments(&mut be, &model, &pshapes, None);
    let mut step = 0;
    let mut created = Vec::new();
    for b in batches.iter().chain(&batches).chain(&batches) {
        step += 1;
        let before = be.counters().bind_groups_created;
        let bt = DevBatch::upload(&mut be, b, &cfg.model);
        let ap = lanegcn::backend::AdamParams {
            lr: 1e-9,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step,
        };
        let out = train_step(
            &mut be,
            &mut model,
            &mut m,
            &mut v,
            &bt,
            &cfg.loss,
            &ap,
            &lanegcn::dist::Single,
        );
        assert!(out.rejected.is_none(), "step {step} rejected");
        created.push(be.counters().bind_groups_created - before);
    }
    let st = be.pool_stats();
    let dispatches = be.counters().dispatches / step;
    eprintln!(
        "bind groups created per step over 3 passes of {} shapes: {created:?} (~{dispatches} \
         dispatches per step); pool peak {} B held, {} B asked by live tensors",
        batches.len(),
        st.peak_held_bytes,
        st.peak_live_bytes
    );
    // The third pass over the same eight shapes: the pool hands back the same buffers.
    let steady = &created[2 * batches.len()..];
    let most = *steady.iter().max().unwrap();
    assert!(
        most * 20 <= dispatches,
        "steady state creates {steady:?} bind groups per step of ~{dispatches} dispatches"
    );
}

/// GroupNorm's dγ/dβ and a bias gradient are queued sums (deferred.rs): whatever touches a
/// pending one first records the queued dispatch. Each case runs with deferral on and off on
/// the same adapter, and must give the same bits.
fn pending_cases(be: &mut GpuBackend) -> Vec<Vec<u32>> {
    use lanegcn::backend::DxInto;
    let pending::Inputs {
        x,
        gm,
        bt,
        dy,
        w,
        wt,
    } = pending::inputs(be);
    let bits = |be: &mut GpuBackend, t: &lanegcn::backend::gpu::GpuTensor| -> Vec<u32> {
        be.download(t).iter().map(|f| f.to_bits()).collect()
    };
    let mut out = Vec::new();
    let (y, st) = be.group_norm_forward(&x, &gm, &bt, None, true);
    // A download of a pending dγ right after the backward.
    let g1 = be.group_norm_backward(&x, &gm, &st, &y, &dy, true, None, false);
    out.push(bits(be, &g1.dgamma));
    // A parameter used twice: add_n reads two pending gradients (and one twice).
    let g2 = be.group_norm_backward(&x, &gm, &st, &y, &w, true, None, false);
    let sum = be.add_n(&[&g1.dbeta, &g2.dbeta, &g2.dgamma]);
    out.push(bits(be, &sum));
    // A pending bias gradient read by a dispatch (add_n), and one written in place (Adam).
    let lg = be.linear_backward(&x, &wt, &dy, DxInto::Skip, true);
    let lg2 = be.linear_backward(&x, &wt, &w, DxInto::Skip, true);
    let db = lg.db.expect("bias");
    let db2 = be.add_n(&[&db, &lg2.db.expect("bias")]);
    let ap = lanegcn::backend::AdamParams {
        lr: 1e-3,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        step: 1,
    };
    let g3 = be.group_norm_backward(&x, &gm, &st, &y, &dy, true, None, false);
    let (mut p, mut m, mut v) = (gm.clone(), be.zeros(&[C]), be.zeros(&[C]));
    be.adam_step(&mut p, &g3.dgamma, &mut m, &mut v, &ap);
    out.extend([bits(be, &db2), bits(be, &p), bits(be, &m)]);
    // Pending destinations dropped unread: their buffers stay held until the sums are
    // recorded, so a tensor uploaded meanwhile keeps its values.
    let g4 = be.group_norm_backward(&x, &gm, &st, &y, &dy, true, None, false);
    drop(g4);
    let vals: Vec<f32> = (0..C).map(|i| i as f32 + 0.5).collect();
    let fresh: Vec<_> = (0..8).map(|_| be.upload(&vals, &[C])).collect();
    be.sync();
    for t in &fresh {
        assert_eq!(
            be.download(t),
            vals,
            "a queued sum wrote into a recycled buffer"
        );
    }
    out
}

const C: usize = 128;

mod pending {
    use super::C;
    use lanegcn::backend::gpu::{GpuBackend, GpuTensor};
    use lanegcn::backend::prelude::*;

    pub struct Inputs {
        pub x: GpuTensor,
        pub gm: GpuTensor,
        pub bt: GpuTensor,
        pub dy: GpuTensor,
        pub w: GpuTensor,
        pub wt: GpuTensor,
    }

    fn vals(seed: u32, n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) >> 8) as f32)
            .map(|u| u / (1 << 24) as f32 * 2.0 - 1.0)
            .collect()
    }

    /// 300 rows of C values (several chunks of partials), γ, β, two gradients and a [C, C]
    /// weight.
    pub fn inputs(be: &mut GpuBackend) -> Inputs {
        let n = 300;
        Inputs {
            x: be.upload(&vals(1, n * C), &[n, C]),
            gm: be.upload(&vals(2, C), &[C]),
            bt: be.upload(&vals(3, C), &[C]),
            dy: be.upload(&vals(4, n * C), &[n, C]),
            w: be.upload(&vals(5, n * C), &[n, C]),
            wt: be.upload(&vals(6, C * C), &[C, C]),
        }
    }
}

#[test]
fn pending_parameter_gradient_sums_are_finished_before_use() {
    let mut on = gpu();
    let a = pending_cases(&mut on);
    let mut off = gpu();
    off.set_deferred_reductions(false);
    let b = pending_cases(&mut off);
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!(x, y, "case {i}: deferred and immediate sums differ");
    }
    // The deferred backend queued them: fewer dispatches for the same work.
    let (d_on, d_off) = (on.counters().dispatches, off.counters().dispatches);
    assert!(
        d_on < d_off,
        "{d_on} dispatches deferred, {d_off} immediate"
    );
}
