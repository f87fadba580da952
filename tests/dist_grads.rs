//! Data-parallel training without MPI: ranks as threads (`dist::threads`), each with its own
//! CPU backend and its share of the global batch. The summed gradients must equal those of one
//! process on the whole batch to within f32 summation-order rounding, the parameters after
//! several Adam steps likewise, and two runs with the same number of ranks must agree bit for
//! bit.

use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::{AdamParams, Backend};
use lanegcn::config::{Config, ModelConfig};
use lanegcn::data::batch::Batch;
use lanegcn::data::preprocess::PreprocessConfig;
use lanegcn::data::synthetic::{SyntheticConfig, SyntheticWorld};
use lanegcn::data::Scenario;
use lanegcn::dist::{self, Collective};
use lanegcn::model::{DevBatch, LaneGcn, ParamSet};

/// The bound, from f32 summation order only (the ranks' partial sums of the weight
/// gradients are added in another order than one process's running sum):
/// - gradients at the same parameters (the first step), per tensor:
///   max |g_N − g_1| ≤ GRAD_REL · max |g_1| + GRAD_ABS, GRAD_ABS being the rounding noise of a
///   gradient that is zero in exact arithmetic (measured 1.5e-8: the classification head's
///   bias, which shifts every mode's score alike and which the max-margin loss ignores);
/// - parameters after STEPS Adam steps: |p_N − p_1| ≤ PARAM_TOL · lr per coordinate (measured
///   0.023·lr), except where the first gradient is below NOISE: Adam divides by √v̂, so a
///   gradient made of rounding noise still steps by up to lr, and there only
///   |p_N − p_1| ≤ 2 · lr · STEPS holds (measured 0.33·lr).
const GRAD_REL: f64 = 1e-5;
const GRAD_ABS: f64 = 1e-7;
const PARAM_TOL: f64 = 0.1;
const NOISE: f64 = 1e-6;
const STEPS: usize = 3;

fn scenarios(n: u64) -> Vec<Scenario> {
    let world = SyntheticWorld::new(
        &SyntheticConfig {
            actors: (4, 8),
            ..Default::default()
        },
        5,
    );
    let pc = PreprocessConfig {
        pred_range: [-40.0, 40.0, -40.0, 40.0],
        ..PreprocessConfig::av1()
    };
    (0..n).map(|i| world.scenario(i, &pc).unwrap()).collect()
}

fn config() -> Config {
    // Smaller than the paper's model so the test is quick, with every kind of block.
    Config {
        model: ModelConfig {
            channels: 32,
            ..ModelConfig::default()
        },
        ..Default::default()
    }
}

struct Run {
    /// Per step: the global loss terms and the gradients.
    terms: Vec<Vec<f64>>,
    grads: Vec<Vec<Vec<f32>>>,
    params: Vec<Vec<f32>>,
}

/// `STEPS` Adam steps on consecutive global batches of `bs`, as rank `coll.rank()`.
fn run(cfg: &Config, init: &ParamSet, data: &[Scenario], bs: usize, coll: &dyn Collective) -> Run {
    let mc = &cfg.model;
    let mut be = CpuBackend::<f32>::new();
    let mut model = LaneGcn::new(&mut be, mc, init);
    let mut m: Vec<_> = init.shapes.iter().map(|s| be.zeros(s)).collect();
    let mut v: Vec<_> = init.shapes.iter().map(|s| be.zeros(s)).collect();
    let share = dist::batch_share(bs, coll.rank(), coll.size()).unwrap();
    let mut out = Run {
        terms: vec![],
        grads: vec![],
        params: vec![],
    };
    for step in 0..STEPS {
        let global = &data[step * bs..(step + 1) * bs];
        let refs: Vec<&Scenario> = global[share.clone()].iter().collect();
        let batch = Batch::new(&refs, mc);
        let bt = DevBatch::upload(&mut be, &batch, mc);
        let (terms, grads) = if coll.size() == 1 {
            // The single-process path of the training loop, untouched.
            let (t, g, _) = model.loss_and_grads(&mut be, &bt, &cfg.loss);
            (be.download(&t).iter().map(|&x| x as f64).collect(), g)
        } else {
            dist::step::loss_and_grads(&model, &mut be, &bt, &cfg.loss, coll)
        };
        out.terms.push(terms);
        out.grads
            .push(grads.iter().map(|g| be.download(g)).collect());
        let ap = AdamParams {
            lr: cfg.optim.lr[0],
            beta1: cfg.optim.beta1,
            beta2: cfg.optim.beta2,
            eps: cfg.optim.eps,
            step: step as u32 + 1,
        };
        be.adam_step_all(&mut model.params, &grads, &mut m, &mut v, &ap);
    }
    out.params = model.params.iter().map(|p| be.download(p)).collect();
    out
}

/// Rank 0's run of `n` thread ranks (every rank ends with the same parameters: checked).
fn run_ranks(cfg: &Config, init: &ParamSet, data: &[Scenario], bs: usize, n: usize) -> Run {
    let mut runs: Vec<Run> = std::thread::scope(|s| {
        let hs: Vec<_> = dist::threads::group(n)
            .into_iter()
            .map(|c| s.spawn(move || run(cfg, init, data, bs, &c)))
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for r in &runs[1..] {
        assert_eq!(r.params, runs[0].params, "ranks disagree");
    }
    runs.swap_remove(0)
}

fn max_abs(x: &[f32]) -> f64 {
    x.iter().fold(0.0f64, |a, &v| a.max((v as f64).abs()))
}

fn max_diff(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .fold(0.0f64, |m, (&x, &y)| m.max((x as f64 - y as f64).abs()))
}

#[test]
fn two_ranks_match_one_process_and_repeat_exactly() {
    let cfg = config();
    let init = lanegcn::model::torch_init::init_params(&cfg.model, cfg.init.rng, 3);
    let bs = 8;
    let data = scenarios((bs * STEPS) as u64);
    let one = run(&cfg, &init, &data, bs, &dist::Single);
    let two = run_ranks(&cfg, &init, &data, bs, 2);
    let (a, b) = (&one.terms[0], &two.terms[0]);
    // Counts are exact; the loss sums round differently.
    assert_eq!((a[1], a[3]), (b[1], b[3]), "counts");
    for i in [0, 2] {
        assert!(
            (a[i] - b[i]).abs() <= 1e-5 * a[i].abs(),
            "loss terms {a:?} vs {b:?}"
        );
    }
    let mut worst_grad = 0.0f64;
    for (i, (g1, g2)) in one.grads[0].iter().zip(&two.grads[0]).enumerate() {
        let d = max_diff(g1, g2);
        let bound = GRAD_REL * max_abs(g1) + GRAD_ABS;
        worst_grad = worst_grad.max(d / bound);
        assert!(
            d <= bound,
            "gradient of {}: differs by {d:e}, bound {bound:e}",
            init.names[i]
        );
    }
    let lr = cfg.optim.lr[0] as f64;
    let (mut worst, mut worst_null, mut nulls) = (0.0f64, 0.0f64, 0usize);
    for (i, (p1, p2)) in one.params.iter().zip(&two.params).enumerate() {
        for (j, (&x, &y)) in p1.iter().zip(p2).enumerate() {
            let d = (x as f64 - y as f64).abs();
            // A coordinate whose gradient is at the rounding-noise level.
            if (one.grads[0][i][j] as f64).abs() < NOISE {
                nulls += 1;
                worst_null = worst_null.max(d);
                assert!(
                    d <= 2.0 * lr * STEPS as f64,
                    "{}[{j}]: {d:e}",
                    init.names[i]
                );
            } else {
                worst = worst.max(d);
                assert!(
                    d <= PARAM_TOL * lr,
                    "parameter {}[{j}]: differs by {d:e} = {:.3}·lr",
                    init.names[i],
                    d / lr
                );
            }
        }
    }
    eprintln!(
        "2 ranks vs 1 process: first-step gradients within {worst_grad:.2} of the bound; \
         parameters after {STEPS} steps within {:.3}·lr ({:.3}·lr in the {nulls} coordinates of \
         gradient below {NOISE:e})",
        worst / lr,
        worst_null / lr
    );
    // Same number of ranks: bit-identical.
    let again = run_ranks(&cfg, &init, &data, bs, 2);
    assert!(
        again
            .params
            .iter()
            .zip(&two.params)
            .all(|(a, b)| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())),
        "two 2-rank runs differ"
    );
}

/// Validation split over 3 thread ranks (the last, short batch leaves a rank without
/// scenarios): every rank gets all predictions in scenario order, equal to one process's up to
/// rounding, and the same loss.
#[test]
fn split_validation_matches_one_process() {
    let cfg = config();
    let init = lanegcn::model::torch_init::init_params(&cfg.model, cfg.init.rng, 4);
    let val = scenarios(10);
    let bs = 4;
    let mut be = CpuBackend::<f32>::new();
    let model = LaneGcn::new(&mut be, &cfg.model, &init);
    let (p1, l1) = lanegcn::infer::predict(&mut be, &model, &cfg, &val, bs);
    let outs: Vec<_> = std::thread::scope(|s| {
        let hs: Vec<_> = dist::threads::group(3)
            .into_iter()
            .map(|c| {
                let (cfg, init, val) = (&cfg, &init, &val);
                s.spawn(move || {
                    let mut be = CpuBackend::<f32>::new();
                    let model = LaneGcn::new(&mut be, &cfg.model, init);
                    dist::step::predict(&mut be, &model, cfg, val, bs, &c)
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (p3, l3) in &outs {
        assert!((l1 - l3).abs() <= 1e-5 * l1.abs(), "loss {l1} vs {l3}");
        assert_eq!(p3.len(), p1.len());
        for (a, b) in p1.iter().zip(p3) {
            assert_eq!(a.modes.len(), b.modes.len());
            for (ma, mb) in a.modes.iter().zip(&b.modes) {
                for (x, y) in ma.iter().zip(mb) {
                    assert!((x[0] - y[0]).abs() < 1e-3 && (x[1] - y[1]).abs() < 1e-3);
                }
            }
        }
    }
}
