//! Inference: the one batched forward over scenarios and what its outputs become (agent
//! predictions in the world frame, the metrics against the ground truth). Training's validation,
//! `eval`, `predict` and `plot` all forward through here, so they batch and decode alike.

use crate::backend::Backend;
use crate::config::Config;
use crate::data::batch::Batch;
use crate::data::pipeline::{prepare, run_ordered, PipelineOptions, ScenarioSet};
use crate::data::Scenario;
use crate::eval::metrics::{softmax, AgentPred, MetricSums, Metrics};
use crate::loss::loss_from_terms;
use crate::model::{loss_params, DevBatch, LaneGcn};

/// The host outputs of one forwarded batch.
pub struct BatchOutput<'a> {
    pub scenarios: Vec<&'a Scenario>,
    /// Regression offsets `[actors, K·T·2]` (agent frame, relative to each actor's centre).
    pub off: Vec<f32>,
    /// Mode scores (logits) `[actors, K]`.
    pub cls: Vec<f32>,
    /// The batch's loss, when asked for.
    pub loss: Option<f64>,
}

/// Forward `model` over `scenarios` in batches of `batch_size` (in order) and hand each batch's
/// outputs to `each`. `with_loss` also evaluates the loss (it needs the ground truth and costs a
/// loss kernel per batch).
pub fn forward_batches<'a, B: Backend>(
    be: &mut B,
    model: &LaneGcn<B>,
    cfg: &Config,
    scenarios: &'a [Scenario],
    batch_size: usize,
    with_loss: bool,
    mut each: impl FnMut(BatchOutput<'a>),
) {
    for chunk in scenarios.chunks(batch_size.max(1)) {
        let refs: Vec<&Scenario> = chunk.iter().collect();
        let batch = Batch::new(&refs, &cfg.model);
        let (off, cls, loss) = forward_one(be, model, cfg, &batch, with_loss);
        each(BatchOutput {
            scenarios: refs,
            off,
            cls,
            loss,
        });
    }
}

/// The forward of one batch: (regression offsets, mode scores, loss when asked for).
fn forward_one<B: Backend>(
    be: &mut B,
    model: &LaneGcn<B>,
    cfg: &Config,
    batch: &Batch,
    with_loss: bool,
) -> (Vec<f32>, Vec<f32>, Option<f64>) {
    let mc = &cfg.model;
    let lp = loss_params(mc, &cfg.loss);
    let bt = DevBatch::upload(be, batch, mc);
    let fw = model.forward(be, &bt);
    let loss = with_loss.then(|| {
        let (terms, _, _) = be.pred_loss(fw.tape.val(fw.off), fw.tape.val(fw.cls), &bt.loss, &lp);
        let terms: Vec<f64> = be.download(&terms).iter().map(|&v| v as f64).collect();
        // A batch without any actor's future has no loss (NaN, not a perfect 0).
        if terms[1] == 0.0 && terms[3] == 0.0 {
            f64::NAN
        } else {
            loss_from_terms(&terms)
        }
    });
    let off = be.download(fw.tape.val(fw.off));
    let cls = be.download(fw.tape.val(fw.cls));
    (off, cls, loss)
}

/// [`forward_batches`] over a scenario set (in memory or streamed from a cache), its batches
/// prepared by the pipeline `pipe`, with the loss; `each` gets the batch's scenarios and
/// outputs.
pub fn forward_set<B: Backend>(
    be: &mut B,
    model: &LaneGcn<B>,
    cfg: &Config,
    set: &dyn ScenarioSet,
    batch_size: usize,
    pipe: &PipelineOptions,
    each: impl FnMut(&[&Scenario], BatchOutput<'_>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    forward_set_with(be, model, cfg, set, batch_size, pipe, true, each)
}

/// [`forward_set`], with the loss only when `with_loss`.
#[allow(clippy::too_many_arguments)]
pub fn forward_set_with<B: Backend>(
    be: &mut B,
    model: &LaneGcn<B>,
    cfg: &Config,
    set: &dyn ScenarioSet,
    batch_size: usize,
    pipe: &PipelineOptions,
    with_loss: bool,
    each: impl FnMut(&[&Scenario], BatchOutput<'_>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    forward_set_until(
        be,
        model,
        cfg,
        set,
        batch_size,
        pipe,
        with_loss,
        &mut || false,
        each,
    )
    .map(|_| ())
}

/// [`forward_set_with`], asking `stop` before each batch: false when it said stop (the batches
/// before it were handed to `each`), true when the whole set was forwarded.
#[allow(clippy::too_many_arguments)]
fn forward_set_until<B: Backend>(
    be: &mut B,
    model: &LaneGcn<B>,
    cfg: &Config,
    set: &dyn ScenarioSet,
    batch_size: usize,
    pipe: &PipelineOptions,
    with_loss: bool,
    stop: &mut dyn FnMut() -> bool,
    mut each: impl FnMut(&[&Scenario], BatchOutput<'_>) -> anyhow::Result<()>,
) -> anyhow::Result<bool> {
    let bs = batch_size.max(1);
    let n = set.len();
    let produce = |bi: usize| {
        let idx: Vec<usize> = (bi * bs..((bi + 1) * bs).min(n)).collect();
        prepare(set, &idx, &cfg.model, None)
    };
    let mut done = true;
    run_ordered(0..n.div_ceil(bs), pipe, produce, |_, p| {
        if stop() {
            done = false;
            return Ok(false);
        }
        let p = p?;
        let (off, cls, loss) = forward_one(be, model, cfg, &p.batch, with_loss);
        let refs: Vec<&Scenario> = p.scenarios.iter().map(|s| s.as_ref()).collect();
        each(
            &refs,
            BatchOutput {
                scenarios: Vec::new(),
                off,
                cls,
                loss,
            },
        )?;
        Ok(true)
    })?;
    Ok(done)
}

/// Metrics of the model's agent predictions on `set` and the mean batch loss, streaming: only
/// the batches being prepared are held. The same figures as [`predict_agents`] + [`evaluate_preds`].
/// `stop` is asked before each batch (training's validation stops at a signal): None when it
/// said stop.
pub fn validate<B: Backend>(
    be: &mut B,
    model: &LaneGcn<B>,
    cfg: &Config,
    set: &dyn ScenarioSet,
    batch_size: usize,
    pipe: &PipelineOptions,
    stop: &mut dyn FnMut() -> bool,
) -> anyhow::Result<Option<(Metrics, f64)>> {
    let mc = &cfg.model;
    let mut m = MetricSums::default();
    let (mut loss_sum, mut nb) = (0.0, 0usize);
    let done = forward_set_until(
        be,
        model,
        cfg,
        set,
        batch_size,
        pipe,
        true,
        stop,
        |sc, o| {
            if let Some(l) = o.loss.filter(|l| !l.is_nan()) {
                loss_sum += l;
                nb += 1;
            }
            let preds = agent_predictions(&o.off, &o.cls, sc, mc.num_modes, mc.pred_steps);
            for (p, s) in preds.iter().zip(sc) {
                let (gt, has) = agent_truth(s);
                m.add(p, &gt, &has);
            }
            Ok(())
        },
    )?;
    Ok(done.then(|| (m.finish(mc.obs_steps == 50), mean_loss(loss_sum, nb))))
}

/// Agent predictions of `scenarios` and the mean batch loss.
pub fn predict_agents<B: Backend>(
    be: &mut B,
    model: &LaneGcn<B>,
    cfg: &Config,
    scenarios: &[Scenario],
    batch_size: usize,
) -> (Vec<AgentPred>, f64) {
    let mc = &cfg.model;
    let mut preds = Vec::with_capacity(scenarios.len());
    let (mut loss_sum, mut nb) = (0.0, 0usize);
    forward_batches(be, model, cfg, scenarios, batch_size, true, |o| {
        if let Some(l) = o.loss.filter(|l| !l.is_nan()) {
            loss_sum += l;
            nb += 1;
        }
        preds.extend(agent_predictions(
            &o.off,
            &o.cls,
            &o.scenarios,
            mc.num_modes,
            mc.pred_steps,
        ));
    });
    (preds, mean_loss(loss_sum, nb))
}

/// The mean loss of the batches that had a future; NaN when none had (never a perfect 0).
fn mean_loss(sum: f64, batches: usize) -> f64 {
    if batches == 0 {
        f64::NAN
    } else {
        sum / batches as f64
    }
}

/// Agent predictions (modes sorted by score, world frame) of a forward pass.
pub fn agent_predictions(
    off: &[f32],
    cls: &[f32],
    scenarios: &[&Scenario],
    k: usize,
    t: usize,
) -> Vec<AgentPred> {
    let per = 2 * t;
    let mut out = Vec::new();
    let mut a = 0;
    for s in scenarios {
        let sc = &cls[a * k..(a + 1) * k];
        let mut order: Vec<usize> = (0..k).collect();
        order.sort_by(|&x, &y| sc[y].total_cmp(&sc[x]));
        let r = s.rot.map(|v| v as f64);
        let (cx, cy) = (s.ctrs[0], s.ctrs[1]);
        let modes = order
            .iter()
            .map(|&m| {
                (0..t)
                    .map(|st| {
                        let b = a * k * per + m * per + 2 * st;
                        let lx = (off[b] + cx) as f64;
                        let ly = (off[b + 1] + cy) as f64;
                        [
                            lx * r[0] + ly * r[2] + s.orig[0] as f64,
                            lx * r[1] + ly * r[3] + s.orig[1] as f64,
                        ]
                    })
                    .collect()
            })
            .collect();
        let scores: Vec<f64> = order.iter().map(|&m| sc[m] as f64).collect();
        out.push(AgentPred {
            modes,
            probs: Some(softmax(&scores)),
        });
        a += s.num_actors;
    }
    out
}

/// Agent ground truth of a scenario: (positions, validity).
pub fn agent_truth(s: &Scenario) -> (Vec<[f64; 2]>, Vec<bool>) {
    let t = s.pred_steps;
    let gt = (0..t)
        .map(|i| [s.gt_preds[2 * i] as f64, s.gt_preds[2 * i + 1] as f64])
        .collect();
    let has = s.has_preds[..t].iter().map(|&h| h > 0).collect();
    (gt, has)
}

/// Metrics of agent predictions against the scenarios' ground truth.
pub fn evaluate_preds(preds: &[AgentPred], scenarios: &[Scenario], brier: bool) -> Metrics {
    let mut m = MetricSums::default();
    for (p, s) in preds.iter().zip(scenarios) {
        let (gt, has) = agent_truth(s);
        m.add(p, &gt, &has);
    }
    m.finish(brier)
}

/// A trained model as every inference command (eval, predict, plot, report) loads it: the
/// checkpoint with the config of its own metadata, so no command needs a `--config` for it;
/// a plain weights file without one is read with the default (paper) config.
pub fn load_model(path: &std::path::Path) -> anyhow::Result<crate::model::checkpoint::Checkpoint> {
    crate::model::checkpoint::Checkpoint::load(path, &Config::default())
}

/// The (observed, predicted) steps of a source's scenarios, known without reading them:
/// Argoverse 2 50/60, Argoverse 1 and the synthetic world 20/30, a cache those its manifest
/// records (None for a cache without a manifest, from an older build).
pub fn source_horizons(
    src: &crate::data::source::DataSource,
) -> anyhow::Result<Option<(usize, usize)>> {
    use crate::data::source::DataSource;
    Ok(match src {
        DataSource::Cache { dir } => crate::data::cache::Manifest::read(dir)?
            .map(|m| (m.config.obs_steps, m.config.pred_steps)),
        other => Some(other.horizons()),
    })
}

/// "Argoverse 1" for 20/30 steps, "Argoverse 2" for 50/60, else the step counts.
fn horizons_kind((obs, pred): (usize, usize)) -> String {
    match (obs, pred) {
        (20, 30) => "Argoverse 1".to_string(),
        (50, 60) => "Argoverse 2".to_string(),
        _ => format!("{obs}/{pred}-step"),
    }
}

/// Refuse data whose scenarios have other horizons than the model `model` (named by
/// `model_name`, e.g. "the checkpoint C"), before any scenario is read, in one sentence:
/// an Argoverse 1 model given Argoverse 2 data says exactly that.
pub fn check_horizons(
    model: &crate::config::ModelConfig,
    model_name: &str,
    src: &crate::data::source::DataSource,
) -> anyhow::Result<()> {
    let Some(data) = source_horizons(src)? else {
        return Ok(());
    };
    let have = (model.obs_steps, model.pred_steps);
    if data == have {
        return Ok(());
    }
    anyhow::bail!(
        "{model_name} is an {} model ({} observed, {} predicted steps) and {src} holds {} data \
         ({} observed, {} predicted steps): use data of the model's kind, or a model trained on \
         {} data.",
        horizons_kind(have),
        have.0,
        have.1,
        horizons_kind(data),
        data.0,
        data.1,
        horizons_kind(data)
    )
}
