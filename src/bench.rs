//! `lanegcn bench`: training and forward throughput on reproducible AV1-sized scenarios, the
//! analytic FLOPs per scenario, and a per-stage breakdown of the forward pass.

use crate::backend::Backend;
use crate::config::Config;
use crate::data::batch::Batch;
use crate::data::toy::toy_scenario;
use crate::model::{DevBatch, LaneGcn, ParamSet};
use serde::Serialize;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub device: String,
    pub batch_size: usize,
    pub actors_per_scenario: f64,
    pub nodes_per_scenario: f64,
    pub train_scenarios_per_s: f64,
    pub forward_scenarios_per_s: f64,
    pub gflop_per_scenario: f64,
    pub train_gflop_per_s: f64,
}

/// Forward GEMM FLOPs of a batch, counted from the shapes: 2·rows·in·out per linear, conv and
/// LaneConv relation. The training step is counted as 3× the forward (backward = 2 GEMMs each).
pub fn forward_flops(cfg: &Config, b: &Batch) -> f64 {
    let c = cfg.model.channels as f64;
    let n = b.num_actors() as f64;
    let m = b.num_nodes() as f64;
    let t = cfg.model.obs_steps as f64;
    let mut f = 0.0;
    // ActorNet: per group two Res1d (two k3 convs + a k1 shortcut in the first), laterals, output.
    let mut cin = 3.0;
    let mut tt = t;
    for (g, &w) in cfg.model.actor_widths.iter().enumerate() {
        let w = w as f64;
        if g > 0 {
            tt /= 2.0;
        }
        f += 2.0 * n * tt * (cin * 3.0 * w + w * 3.0 * w + cin * w); // block 0
        f += 2.0 * n * tt * (2.0 * w * 3.0 * w); // block 1
        f += 2.0 * n * tt * w * 3.0 * c; // lateral
        cin = w;
    }
    f += 2.0 * n * t * 2.0 * c * 3.0 * c; // output Res1d
                                          // MapNet inputs, LaneConv blocks (MapNet and M2M), A2M meta.
    let rel = (2 * cfg.model.num_scales + 3) as f64;
    f += 2.0 * m * 2.0 * (2.0 * c + c * c);
    f += 2.0 * cfg.model.num_lane_blocks as f64 * 2.0 * m * (rel + 1.0) * c * c;
    f += 2.0 * m * (c + 4.0) * c;
    // Att blocks: per pair dist MLP + the d-part of the 384-wide linear; per target query, q-part,
    // W2, agt, linear; per context the z-part.
    let att = |tg: f64, cx: f64, p: f64| {
        2.0 * (p * (2.0 * c + 2.0 * c * c) + tg * 5.0 * c * c + cx * c * c)
    };
    let k = cfg.model.num_att_blocks as f64;
    f += k * att(m, n, b.a2m.len() as f64);
    f += k * att(n, m, b.m2a.len() as f64);
    f += k * att(n, n, b.a2a.len() as f64);
    // Header: K regression heads (LinearRes + output) and AttDest + score head on N·K rows.
    let km = cfg.model.num_modes as f64;
    f += km * 2.0 * n * (2.0 * c * c + c * 2.0 * cfg.model.pred_steps as f64);
    f += 2.0 * n * km * (2.0 * c + c * c + 2.0 * c * c + 2.0 * c * c + c);
    f
}

pub fn bench<B: Backend>(be: &mut B, batch_size: usize, steps: usize) -> BenchReport {
    let cfg = Config::default();
    // AV1-like sizes: ~30 actors and ~1,100 lane nodes per scenario.
    let sc: Vec<_> = (0..batch_size)
        .map(|i| toy_scenario(1000 + i as u64, 30, 55, 21, &cfg.model))
        .collect();
    let refs: Vec<_> = sc.iter().collect();
    let b = Batch::new(&refs, &cfg.model);
    let ps = ParamSet::init(&cfg.model, 0);
    let model = LaneGcn::new(be, &cfg.model, &ps);
    let bt = DevBatch::upload(be, &b, &cfg.model);
    let run_train = |be: &mut B| {
        let (terms, _g, _) = model.loss_and_grads(be, &bt, &cfg.loss);
        be.download(&terms);
    };
    run_train(be);
    let t = Instant::now();
    for _ in 0..steps {
        run_train(be);
    }
    let train_s = t.elapsed().as_secs_f64() / steps.max(1) as f64;
    let t = Instant::now();
    for _ in 0..steps {
        let fw = model.forward(be, &bt);
        be.download(fw.tape.val(fw.cls));
    }
    let fwd_s = t.elapsed().as_secs_f64() / steps.max(1) as f64;
    let flops = forward_flops(&cfg, &b) / batch_size as f64;
    BenchReport {
        device: be.name(),
        batch_size,
        actors_per_scenario: b.num_actors() as f64 / batch_size as f64,
        nodes_per_scenario: b.num_nodes() as f64 / batch_size as f64,
        train_scenarios_per_s: batch_size as f64 / train_s,
        forward_scenarios_per_s: batch_size as f64 / fwd_s,
        gflop_per_scenario: 3.0 * flops / 1e9,
        train_gflop_per_s: 3.0 * flops * batch_size as f64 / train_s / 1e9,
    }
}

impl BenchReport {
    pub fn table(&self) -> String {
        format!(
            "device: {}\nbatch: {} scenarios ({:.0} actors, {:.0} lane nodes each)\ntrain:   {:.2} scenarios/s ({:.1} GFLOP/s, {:.2} GFLOP per scenario, forward+backward)\nforward: {:.2} scenarios/s\n",
            self.device,
            self.batch_size,
            self.actors_per_scenario,
            self.nodes_per_scenario,
            self.train_scenarios_per_s,
            self.train_gflop_per_s,
            self.gflop_per_scenario,
            self.forward_scenarios_per_s
        )
    }
}
