//! `lanegcn bench`: training and forward throughput on reproducible AV1-sized scenarios (or on
//! the official fixture batch), the FLOPs per scenario (counted by the shape-only backend of `memory`), peak memory, and a per-stage
//! breakdown of one training step.

use crate::backend::{AdamParams, Backend, BackendCounters, FamilyCount};
use crate::config::Config;
use crate::data::batch::Batch;
use crate::data::toy::toy_scenario;
use crate::model::{loss_params, BatchTables, DevBatch, LaneGcn, ParamSet};
use anyhow::Result;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub device: String,
    /// "synthetic" (reproducible AV1-sized toy scenarios) or "fixture" (the official batch).
    pub batch_source: String,
    pub batch_size: usize,
    pub actors_per_scenario: f64,
    pub nodes_per_scenario: f64,
    /// Att pairs in the batch: A2M, M2A, A2A.
    pub pairs: [usize; 3],
    /// Median seconds of a training step: forward, loss, backward and Adam on every parameter.
    pub train_step_ms: f64,
    /// Median seconds of a forward pass alone.
    pub forward_ms: f64,
    pub train_scenarios_per_s: f64,
    pub forward_scenarios_per_s: f64,
    /// GEMM FLOPs of a training step per scenario (3× the forward, `memory::forward_flops`).
    pub gflop_per_scenario: f64,
    pub train_gflop_per_s: f64,
    /// Peak memory: the GPU buffer pool's bytes, or on the CPU the process's peak resident set.
    pub peak_memory_bytes: Option<u64>,
    pub peak_memory_kind: String,
    /// One profiled training step (the backend synced at each boundary), milliseconds per stage.
    pub stages_ms: Vec<(String, f64)>,
    /// GPU: compute dispatches per training step, and the host milliseconds per step spent
    /// recording them (bind groups, encoding, parameter upload; not the submit call, inside
    /// which lavapipe runs the work): the CPU-side floor of a step on any adapter.
    pub dispatches_per_step: Option<u64>,
    pub host_record_ms_per_step: Option<f64>,
    /// GPU, per timed step (means): buffer copies, buffer clears, submissions, times the host
    /// waited for the device (the step's own read-backs: the bench adds no wait of its own),
    /// bytes written by the host (tensors and dispatch parameters) and bind groups created
    /// (0 once they are cached).
    pub copies_per_step: Option<f64>,
    pub clears_per_step: Option<f64>,
    pub submissions_per_step: Option<f64>,
    pub blocking_readbacks_per_step: Option<f64>,
    pub upload_bytes_per_step: Option<f64>,
    /// Host-to-device writes per step (the batch's one, and any dispatch parameters new
    /// to the cache).
    pub upload_writes_per_step: Option<f64>,
    /// Dispatches of the queued parameter-gradient sums per step (deferred.rs): 1 when no
    /// op reads or writes a pending sum before the optimizer.
    pub deferred_flushes_per_step: Option<f64>,
    pub bind_groups_created_per_step: Option<f64>,
    /// Host milliseconds per step inside the queue's submit calls and waiting for the device.
    pub host_submit_ms_per_step: Option<f64>,
    pub host_wait_ms_per_step: Option<f64>,
    /// The training thread's other host time per step: the step's wall time less recording,
    /// submitting and waiting (the model's bookkeeping, the batch upload's host side, the
    /// tape).
    pub host_other_ms_per_step: Option<f64>,
    /// Per kernel family (shader file), per step: dispatches, FLOPs (2·m·n·k per product,
    /// one per output elsewhere) and the bytes of the bound ranges, counted where the
    /// dispatches are recorded; on the GPU then the tiled GEMM's share of `matmul` per entry
    /// point and tile shape (`matmul/gemm_vec4 128x64`).
    pub families_per_step: Vec<FamilyCount>,
}

pub struct BenchOptions {
    pub batch_size: usize,
    /// Timed steps after warm-up; the figures are medians.
    pub steps: usize,
    /// Use the 4-scenario batch of the official fixture (and its weights) instead of toy scenes.
    pub fixture: Option<PathBuf>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Peak resident set of this process (Linux `VmHWM`), in bytes.
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

pub fn bench<B: Backend>(be: &mut B, opt: &BenchOptions) -> Result<BenchReport> {
    let cfg = Config::default();
    let (scenarios, ps, source) = match &opt.fixture {
        Some(dir) => {
            let sc = crate::data::fixture::load_fixture_scenarios(dir)?;
            let mut ps = ParamSet::zeros(&cfg.model);
            ps.load_safetensors(&dir.join("weights.safetensors"))?;
            (sc, ps, "fixture")
        }
        None => {
            // AV1-like sizes: ~30 actors and ~1,100 lane nodes per scenario.
            let sc = (0..opt.batch_size)
                .map(|i| toy_scenario(1000 + i as u64, 30, 55, 21, &cfg.model))
                .collect();
            (sc, ParamSet::init(&cfg.model, 0), "synthetic")
        }
    };
    let batch_size = scenarios.len();
    let refs: Vec<_> = scenarios.iter().collect();
    let b = Batch::new(&refs, &cfg.model);
    // The batch's device tables, built as `train`'s data workers build them (off the step).
    let tables = BatchTables::new(&b, &cfg.model, &be.table_layout());
    let mut model = LaneGcn::new(be, &cfg.model, &ps);
    let shapes: Vec<Vec<usize>> = model.params.iter().map(|p| be.shape(p).to_vec()).collect();
    let (mut m, mut v) = crate::model::adam_moments(be, &model, &shapes, None);
    let mut step = 0u64;
    let lp = loss_params(&cfg.model, &cfg.loss);
    let n_params = model.params.len();
    // Tiny learning rate: the weights stay those of the start (the fixture's) while timing.
    let adam = |step: u64| AdamParams {
        lr: 1e-9,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        step,
    };
    // Warm-up: pipelines, pools, caches (bind groups for both buffers of the optimizer's
    // ping-pong pair), each step uploading its batch and dropping it as `train` does, so
    // the timed steps find the pool and the caches as a long run does. At least 3 steps,
    // and on until two steps in a row (both buffers of the ping-pong pair) create no bind
    // group, at most 8: the deferred sums' arena settles at its size in the first steps.
    let created = |be: &B| be.counters().map_or(0, |c| c.bind_groups_created);
    let mut groups = vec![created(be)];
    for i in 0..8 {
        if i >= 3 && groups[i] == groups[i - 2] {
            break;
        }
        step += 1;
        let bt = DevBatch::upload_tables(be, &b, &tables, &cfg.model);
        crate::model::train_step(
            be,
            &mut model,
            &mut m,
            &mut v,
            &bt,
            &cfg.loss,
            &adam(step),
            &crate::dist::Single,
        );
        groups.push(created(be));
    }
    // `train`'s step exactly: the batch's upload, loss, gradients, the guard of `--on-nan
    // skip` and Adam, one transaction (`model::train_step`); it ends with the step's own
    // read-back, so the wall time needs no extra wait.
    let mut train = Vec::new();
    let before = be.counters();
    let mut wall = 0.0;
    for _ in 0..opt.steps.max(1) {
        step += 1;
        let t = Instant::now();
        // As `train`: the batch's upload is part of the step, its tables are not (the data
        // workers built them).
        let bt = DevBatch::upload_tables(be, &b, &tables, &cfg.model);
        let out = crate::model::train_step(
            be,
            &mut model,
            &mut m,
            &mut v,
            &bt,
            &cfg.loss,
            &adam(step),
            &crate::dist::Single,
        );
        let s = t.elapsed().as_secs_f64();
        anyhow::ensure!(
            out.rejected.is_none(),
            "bench step rejected: {:?}",
            out.rejected
        );
        train.push(s);
        wall += s;
    }
    let n_steps = opt.steps.max(1) as f64;
    let per: Option<BackendCounters> = before.zip(be.counters()).map(|(a, b)| b.delta(&a));
    let per_step = |f: &dyn Fn(&BackendCounters) -> f64| per.as_ref().map(|c| f(c) / n_steps);
    let bt = DevBatch::upload_tables(be, &b, &tables, &cfg.model);
    // One profiled step: the same work, the backend synced at each stage boundary.
    let mut profiled = |be: &mut B, model: &mut LaneGcn<B>, out: &mut Vec<(String, f64)>| {
        step += 1;
        let ap = adam(step);
        let (fw, st) = model.forward_profiled(be, &bt);
        out.extend(st.into_iter().map(|(n, s)| (n.to_string(), s * 1e3)));
        let t = Instant::now();
        let (terms, d_off, d_cls) =
            be.pred_loss(fw.tape.val(fw.off), fw.tape.val(fw.cls), &bt.loss, &lp);
        be.sync();
        out.push(("loss".into(), t.elapsed().as_secs_f64() * 1e3));
        let t = Instant::now();
        let g = fw
            .tape
            .backward(be, vec![(fw.off, d_off), (fw.cls, d_cls)], n_params);
        be.sync();
        out.push(("backward".into(), t.elapsed().as_secs_f64() * 1e3));
        drop(fw);
        let t = Instant::now();
        let grads = model.complete_grads(be, g);
        let prop = be.adam_propose(&model.params, &grads, &m, &v, &ap, Some(&terms));
        model.params = prop.params;
        m = prop.m;
        v = prop.v;
        out.push(("adam".into(), t.elapsed().as_secs_f64() * 1e3));
    };
    let mut stages = Vec::new();
    profiled(be, &mut model, &mut stages);
    let mut fwd = Vec::new();
    for _ in 0..opt.steps.max(1) {
        let t = Instant::now();
        let fw = model.forward(be, &bt);
        be.download(fw.tape.val(fw.cls));
        fwd.push(t.elapsed().as_secs_f64());
    }
    let train_s = median(train);
    let fwd_s = median(fwd);
    // The training step is counted as 3× the forward (backward = 2 GEMMs each).
    let flops = crate::diagnostics::memory::forward_flops(&cfg.model, &b) / batch_size as f64;
    let (peak, kind) = match be.device_bytes() {
        Some(x) => (Some(x), "device buffer pool"),
        None => (peak_rss_bytes(), "process peak resident set"),
    };
    Ok(BenchReport {
        device: be.name(),
        batch_source: source.into(),
        batch_size,
        actors_per_scenario: b.num_actors() as f64 / batch_size as f64,
        nodes_per_scenario: b.num_nodes() as f64 / batch_size as f64,
        pairs: [b.a2m.len(), b.m2a.len(), b.a2a.len()],
        train_step_ms: train_s * 1e3,
        forward_ms: fwd_s * 1e3,
        train_scenarios_per_s: batch_size as f64 / train_s,
        forward_scenarios_per_s: batch_size as f64 / fwd_s,
        gflop_per_scenario: 3.0 * flops / 1e9,
        train_gflop_per_s: 3.0 * flops * batch_size as f64 / train_s / 1e9,
        peak_memory_bytes: peak,
        peak_memory_kind: kind.into(),
        stages_ms: stages,
        dispatches_per_step: per_step(&|c| c.dispatches as f64).map(|d| d.round() as u64),
        host_record_ms_per_step: per_step(&|c| c.record_s * 1e3),
        copies_per_step: per_step(&|c| c.copies as f64),
        clears_per_step: per_step(&|c| c.clears as f64),
        submissions_per_step: per_step(&|c| c.submissions as f64),
        blocking_readbacks_per_step: per_step(&|c| c.blocking_waits as f64),
        upload_bytes_per_step: per_step(&|c| c.upload_bytes as f64),
        upload_writes_per_step: per_step(&|c| c.upload_writes as f64),
        deferred_flushes_per_step: per_step(&|c| c.deferred_flushes as f64),
        bind_groups_created_per_step: per_step(&|c| c.bind_groups_created as f64),
        host_submit_ms_per_step: per_step(&|c| c.submit_s * 1e3),
        host_wait_ms_per_step: per_step(&|c| c.wait_s * 1e3),
        host_other_ms_per_step: per_step(&|c| (wall - c.record_s - c.submit_s - c.wait_s) * 1e3),
        families_per_step: per
            .map(|c| {
                c.families
                    .iter()
                    .map(|f| FamilyCount {
                        family: f.family.clone(),
                        dispatches: (f.dispatches as f64 / n_steps).round() as u64,
                        flops: f.flops / n_steps,
                        bytes: f.bytes / n_steps,
                    })
                    .collect()
            })
            .unwrap_or_default(),
    })
}

impl BenchReport {
    pub fn table(&self) -> String {
        let mut s = format!(
            "device: {}\nbatch: {} {} scenarios ({:.0} actors, {:.0} lane nodes each; pairs A2M {}, M2A {}, A2A {})\n\
             train:   {:.1} ms/step, {:.2} scenarios/s ({:.1} GFLOP/s, {:.2} GFLOP per scenario; forward+loss+backward+Adam, median)\n\
             forward: {:.1} ms, {:.2} scenarios/s (median)\n",
            self.device,
            self.batch_size,
            self.batch_source,
            self.actors_per_scenario,
            self.nodes_per_scenario,
            self.pairs[0],
            self.pairs[1],
            self.pairs[2],
            self.train_step_ms,
            self.train_scenarios_per_s,
            self.train_gflop_per_s,
            self.gflop_per_scenario,
            self.forward_ms,
            self.forward_scenarios_per_s
        );
        if let Some(b) = self.peak_memory_bytes {
            s += &format!(
                "peak memory: {:.1} MiB ({})\n",
                b as f64 / 1048576.0,
                self.peak_memory_kind
            );
        }
        if let (Some(d), Some(h)) = (self.dispatches_per_step, self.host_record_ms_per_step) {
            s += &format!(
                "host: {d} dispatches per training step, {h:.1} ms recording them \
                 ({:.1} µs per dispatch)\n",
                1e3 * h / d.max(1) as f64
            );
        }
        let f = |x: Option<f64>| x.map_or("-".to_string(), |x| format!("{x:.1}"));
        if self.copies_per_step.is_some() {
            s += &format!(
                "per step: {} copies, {} clears, {} submissions, {} blocking read-backs, {} bytes \
                 uploaded in {} writes, {} deferred-sum flushes, {} bind groups created; host ms: submit {}, wait {}, \
                 other {}\n",
                f(self.copies_per_step),
                f(self.clears_per_step),
                f(self.submissions_per_step),
                f(self.blocking_readbacks_per_step),
                f(self.upload_bytes_per_step),
                f(self.upload_writes_per_step),
                f(self.deferred_flushes_per_step),
                f(self.bind_groups_created_per_step),
                f(self.host_submit_ms_per_step),
                f(self.host_wait_ms_per_step),
                f(self.host_other_ms_per_step),
            );
            s += "per step by kernel family: dispatches, GFLOP, MB bound\n";
            for k in &self.families_per_step {
                s += &format!(
                    "  {:<24} {:6} {:10.3} {:10.1}\n",
                    k.family,
                    k.dispatches,
                    k.flops * 1e-9,
                    k.bytes * 1e-6
                );
            }
        }
        let total: f64 = self.stages_ms.iter().map(|x| x.1).sum();
        s += &format!("one profiled step ({total:.1} ms, synced at each stage):\n");
        for (n, ms) in &self.stages_ms {
            s += &format!(
                "  {n:<10} {ms:8.1} ms {:5.1}%\n",
                100.0 * ms / total.max(1e-12)
            );
        }
        s
    }
}

/// What the data pipeline supplies (`lanegcn bench --data SOURCE`).
#[derive(Clone, Debug, Serialize)]
pub struct DataBench {
    pub scenarios: usize,
    pub batches: usize,
    pub batch_size: usize,
    pub workers: usize,
    pub seconds: f64,
    pub scenarios_per_s: f64,
    /// Scenarios/s per preparing thread (the calling thread when `workers` is 0).
    pub scenarios_per_s_per_core: f64,
    /// CPU time of the process (user + system) while the batches were prepared, where the
    /// system reports it: on a shared machine this, not the wall time, is the cost.
    pub cpu_seconds: Option<f64>,
    /// Scenarios per CPU second: what one core supplies when it is not shared.
    pub scenarios_per_cpu_s: Option<f64>,
    /// VmHWM at the end, bytes.
    pub peak_rss_bytes: Option<u64>,
}

/// User + system CPU seconds of this process so far (`/proc/self/stat`, in clock ticks of
/// 1/100 s, Linux's USER_HZ).
pub fn process_cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: u64 = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    Some(ticks as f64 / 100.0)
}

impl DataBench {
    pub fn table(&self) -> String {
        format!(
            "data pipeline: {} scenarios in {} batches of {} with {} workers: {:.2} s, {:.0} scenarios/s ({:.0} per core), {}, peak resident set {}\n",
            self.scenarios,
            self.batches,
            self.batch_size,
            self.workers,
            self.seconds,
            self.scenarios_per_s,
            self.scenarios_per_s_per_core,
            match (self.cpu_seconds, self.scenarios_per_cpu_s) {
                (Some(c), Some(r)) => format!("{c:.2} s of CPU time ({r:.0} scenarios per CPU second)"),
                _ => "CPU time unknown".to_string(),
            },
            self.peak_rss_bytes
                .map_or("unknown".to_string(), |b| format!("{:.0} MiB", b as f64 / 1048576.0)),
        )
    }
}

/// Prepares up to `max_batches` training batches of `set` (epoch 0's order, rotation
/// augmentation as configured), with the device tables a GPU run builds with each batch,
/// through the pipeline and times them; nothing is trained.
pub fn bench_data(
    set: &dyn crate::data::pipeline::ScenarioSet,
    cfg: &crate::config::Config,
    batch_size: usize,
    pipe: &crate::data::pipeline::PipelineOptions,
    max_batches: Option<usize>,
) -> anyhow::Result<DataBench> {
    use crate::data::pipeline::{prepare, run_ordered, Rotation};
    // The tables a GPU run's workers build with each batch (a typical desktop GPU's limits).
    let layout = crate::diagnostics::memory::gpu_table_layout(Default::default());
    let bs = batch_size.max(1);
    let nb = max_batches.map_or(set.len() / bs, |m| m.min(set.len() / bs));
    let order = crate::run::order::epoch_order(set.len(), 0, 0);
    let cpu0 = process_cpu_seconds();
    let t = std::time::Instant::now();
    run_ordered(
        0..nb,
        pipe,
        |bi| {
            let rot = Rotation {
                seed: 0,
                epoch: 0,
                batch: bi,
                slot0: 0,
                max_deg: cfg.augment.rot_deg,
            };
            let idx = &order[bi * bs..(bi + 1) * bs];
            prepare(set, idx, &cfg.model, Some(rot), &layout).map(|p| p.batch)
        },
        |_, b| b.map(|_| true),
    )?;
    let secs = t.elapsed().as_secs_f64().max(1e-9);
    let sps = (nb * bs) as f64 / secs;
    let cpu = cpu0.zip(process_cpu_seconds()).map(|(a, b)| b - a);
    Ok(DataBench {
        scenarios: nb * bs,
        batches: nb,
        batch_size: bs,
        workers: pipe.workers,
        seconds: secs,
        scenarios_per_s: sps,
        scenarios_per_s_per_core: sps / pipe.workers.max(1) as f64,
        cpu_seconds: cpu,
        scenarios_per_cpu_s: cpu.filter(|&c| c > 0.0).map(|c| (nb * bs) as f64 / c),
        peak_rss_bytes: crate::data::pipeline::peak_rss_bytes(),
    })
}
