//! Measuring float32 error against a float64 oracle: the CPU backend in f64 evaluates the same
//! model on the same batch, and every value of a float32 run (forward stages, every tape value,
//! every gradient) is compared with it. Used by `reference_check` (fixture verdicts) and by the
//! GPU precision study (`examples/precision_study.rs`, `tests/gpu/gpu_precision.rs`).

use crate::backend::cpu::{CpuBackend, Real, Tensor};
use crate::backend::gpu::GpuBackend;
use crate::backend::prelude::*;
use crate::config::Config;
use crate::data::batch::Batch;
use crate::data::Scenario;
use crate::model::tape::Op;
use crate::model::{DevBatch, Forward, LaneGcn, ParamSet};
use std::collections::BTreeMap;

/// A backend whose tensors can be read and written at full f64 width. `Backend::download`
/// rounds to f32, which would hide everything an f64 run gains.
pub trait Exact: Backend {
    /// Whether the backend computes in f64.
    const F64: bool;
    fn values(&mut self, t: &Self::T) -> Vec<f64>;
}

impl<R: Real> Exact for CpuBackend<R> {
    const F64: bool = std::mem::size_of::<R>() == 8;
    fn values(&mut self, t: &Tensor<R>) -> Vec<f64> {
        t.data.iter().map(|v| v.f64()).collect()
    }
}

impl Exact for GpuBackend {
    const F64: bool = false;
    fn values(&mut self, t: &Self::T) -> Vec<f64> {
        self.download(t).into_iter().map(f64::from).collect()
    }
}

/// max |got − want| / max |want|: the deviation relative to the tensor's largest value.
pub fn rel_tensor_max(got: &[f64], want: &[f64]) -> f64 {
    let m = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let d = got
        .iter()
        .zip(want)
        .fold(0.0f64, |m, (g, w)| m.max((g - w).abs()));
    if got.len() != want.len() || d.is_nan() {
        return f64::INFINITY;
    }
    if m == 0.0 {
        return if d == 0.0 { 0.0 } else { f64::INFINITY };
    }
    d / m
}

/// The module of a parameter or stage name (its first path component).
pub fn module_of(name: &str) -> &str {
    name.split('.').next().unwrap_or(name)
}

/// Median, 99th percentile and maximum of a sample (nearest-rank percentiles).
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct Dist {
    pub n: usize,
    pub median: f64,
    pub p99: f64,
    pub max: f64,
}

impl Dist {
    pub fn of(v: &[f64]) -> Dist {
        if v.is_empty() {
            return Dist::default();
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let rank = |q: f64| s[((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
        Dist {
            n: s.len(),
            median: rank(0.5),
            p99: rank(0.99),
            max: s[s.len() - 1],
        }
    }
}

/// Everything one backend computed on one batch, at f64 width (the tape stays in the
/// returned `Forward`, compared value by value with [`tape_errors`]).
pub struct Run {
    /// Forward stages by name, then the outputs `off` and `cls`.
    pub stages: Vec<(String, Vec<f64>)>,
    /// Gradients in parameter order.
    pub grads: Vec<Vec<f64>>,
    pub terms: Vec<f64>,
}

/// The data inputs of an op (parameters excluded: they are the same on both sides).
fn op_inputs<B: Backend>(op: &Op<B>) -> Vec<usize> {
    match op {
        Op::Input | Op::Param(_) => vec![],
        Op::Linear { x, .. } | Op::Conv1d { x, .. } | Op::LaneConv { x, .. } => vec![*x],
        Op::GroupNorm { x, res, .. } => std::iter::once(*x).chain(*res).collect(),
        Op::Relu { x }
        | Op::Upsample2 { x }
        | Op::LastStep { x, .. }
        | Op::Gather { x, .. }
        | Op::SplitPart { x, .. }
        | Op::RepeatRows { x, .. }
        | Op::Reshape { x } => vec![*x],
        Op::Add { a, b, .. } => vec![*a, *b],
        Op::PairAdd { a, b, c, .. } => vec![*a, *b, *c],
        Op::Concat { xs } => xs.clone(),
        Op::LinearBlock { xs, part, .. } => vec![xs[*part]],
        Op::LinearHeads { xs, .. } => xs.clone(),
    }
}

fn op_kind<B: Backend>(op: &Op<B>) -> &'static str {
    match op {
        Op::Input => "input",
        Op::Param(_) => "param",
        Op::Linear { relu: true, .. } => "linear+relu",
        Op::Linear { .. } => "linear",
        Op::LinearBlock { .. } => "linear_block",
        Op::LinearHeads { .. } => "linear_heads",
        Op::Conv1d { .. } => "conv1d",
        Op::GroupNorm { relu: true, .. } => "group_norm+relu",
        Op::GroupNorm { .. } => "group_norm",
        Op::Relu { .. } => "relu",
        Op::Add { relu: true, .. } => "add+relu",
        Op::Add { .. } => "add",
        Op::Upsample2 { .. } => "upsample2",
        Op::LastStep { .. } => "last_step",
        Op::Gather { .. } => "gather",
        Op::PairAdd { .. } => "pair_add",
        Op::Concat { .. } => "concat",
        Op::SplitPart { .. } => "split",
        Op::RepeatRows { .. } => "repeat_rows",
        Op::Reshape { .. } => "reshape",
        Op::LaneConv { .. } => "lane_conv",
    }
}

/// Forward, loss and backward of `scenarios` on `be` with the weights `ps`; every output read
/// back at f64 width.
pub fn run_batch<B: Exact>(
    be: &mut B,
    ps: &ParamSet,
    scenarios: &[&Scenario],
) -> (Run, Forward<B>) {
    let cfg = Config::default();
    let batch = Batch::new(scenarios, &cfg.model);
    let bt = DevBatch::upload(be, &batch, &cfg.model);
    let model = LaneGcn::new(be, &cfg.model, ps);
    let (terms, grads, fw) = model.loss_and_grads(be, &bt, &cfg.loss);
    let mut stages: Vec<(String, Vec<f64>)> = fw
        .stages
        .iter()
        .map(|(n, v)| (n.to_string(), be.values(fw.tape.val(*v))))
        .collect();
    stages.push(("pred_net.off".into(), be.values(fw.tape.val(fw.off))));
    stages.push(("pred_net.cls".into(), be.values(fw.tape.val(fw.cls))));
    let run = Run {
        stages,
        grads: grads.iter().map(|g| be.values(g)).collect(),
        terms: be.values(&terms),
    };
    (run, fw)
}

/// Errors of one float32 run against the f64 oracle on one batch.
#[derive(Clone, Debug, Default)]
pub struct Errors {
    /// Per forward stage: deviation relative to the stage's largest value.
    pub stages: Vec<(String, f64)>,
    /// Per gradient (all but the analytically zero `pred_net.cls.1.bias`): (name, deviation).
    pub grads: Vec<(String, f64)>,
    /// Per op kind: the deviation of each of its forward tape values; GroupNorm statistics
    /// (per row) as "group_norm.mean" and "group_norm.rstd".
    pub ops: BTreeMap<&'static str, Vec<f64>>,
    /// Per op kind: what each op adds, its output's deviation less the largest deviation of
    /// its data inputs (at least 0). The tape deviations accumulate along the model; this
    /// isolates the op whose own rounding (or a flipped decision) the error comes from.
    pub added: BTreeMap<&'static str, Vec<f64>>,
    /// Elements whose ReLU decision (output > 0) differs from the oracle's, and the total.
    pub relu_flips: (usize, usize),
    /// Relative error of the loss.
    pub loss: f64,
}

/// Compare `run` with the oracle `exact` (same batch, same weights).
pub fn errors(exact: &Run, run: &Run, names: &[String]) -> Errors {
    let mut e = Errors::default();
    for ((n, w), (_, g)) in exact.stages.iter().zip(&run.stages) {
        e.stages.push((n.clone(), rel_tensor_max(g, w)));
    }
    for ((n, w), g) in names.iter().zip(&exact.grads).zip(&run.grads) {
        if n != "pred_net.cls.1.bias" {
            e.grads.push((n.clone(), rel_tensor_max(g, w)));
        }
    }
    let loss = |t: &[f64]| crate::backend::cpu::loss_from_terms(t);
    e.loss = ((loss(&run.terms) - loss(&exact.terms)) / loss(&exact.terms)).abs();
    e
}

/// Compare two tapes of the same forward value by value (op kinds, GroupNorm statistics,
/// ReLU decisions) into `e`: the per-op attribution of the forward error.
pub fn tape_errors<A: Exact, B: Exact>(
    a: &mut A,
    fa: &Forward<A>,
    b: &mut B,
    fb: &Forward<B>,
    e: &mut Errors,
) {
    assert_eq!(fa.tape.ops.len(), fb.tape.ops.len(), "tapes differ");
    // Deviation of every tape value. Parameters are the same on both sides; inputs too,
    // except those computed from the model's own outputs (the detached AttDest offsets).
    let mut dev = vec![0.0f64; fa.tape.ops.len()];
    for (i, op) in fa.tape.ops.iter().enumerate() {
        let k = op_kind(op);
        if k == "param" {
            continue;
        }
        let w = a.values(&fa.tape.vals[i]);
        let g = b.values(&fb.tape.vals[i]);
        dev[i] = rel_tensor_max(&g, &w);
        e.ops.entry(k).or_default().push(dev[i]);
        let inherited = op_inputs(op).iter().map(|&j| dev[j]).fold(0.0, f64::max);
        e.added
            .entry(k)
            .or_default()
            .push((dev[i] - inherited).max(0.0));
        if k.ends_with("relu") {
            e.relu_flips.0 += w
                .iter()
                .zip(&g)
                .filter(|(x, y)| (**x > 0.0) != (**y > 0.0))
                .count();
            e.relu_flips.1 += w.len();
        }
        if let (Op::GroupNorm { stats: sa, .. }, Op::GroupNorm { stats: sb, .. }) =
            (op, &fb.tape.ops[i])
        {
            // Means and reciprocal deviations separately: they differ in scale.
            let (wa, wb) = (a.values(sa), b.values(sb));
            for c in 0..2 {
                let pick = |v: &[f64]| v.iter().skip(c).step_by(2).copied().collect::<Vec<_>>();
                e.ops
                    .entry(if c == 0 {
                        "group_norm.mean"
                    } else {
                        "group_norm.rstd"
                    })
                    .or_default()
                    .push(rel_tensor_max(&pick(&wb), &pick(&wa)));
            }
        }
    }
}

/// The 7 modules in model order.
pub const MODULES: [&str; 7] = [
    "actor_net",
    "map_net",
    "a2m",
    "m2m",
    "m2a",
    "a2a",
    "pred_net",
];

/// Gradient deviations of many batches grouped by module.
pub fn by_module(errs: &[&Errors]) -> Vec<(&'static str, Dist)> {
    MODULES
        .iter()
        .map(|&m| {
            let v: Vec<f64> = errs
                .iter()
                .flat_map(|e| e.grads.iter())
                .filter(|(n, _)| module_of(n) == m)
                .map(|(_, d)| *d)
                .collect();
            (m, Dist::of(&v))
        })
        .collect()
}
