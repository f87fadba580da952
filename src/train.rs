//! The training loop: seeded shuffling, Adam with the step schedule, validation, metrics log,
//! atomic checkpoints, exact resume, and a guard against non-finite losses and gradients.

use crate::backend::{AdamParams, Backend};
use crate::checkpoint::{Checkpoint, Progress};
use crate::config::Config;
use crate::data::augment::{rotate_scenario, rotation_angle};
use crate::data::batch::Batch;
use crate::data::Scenario;
use crate::guard::guarded;
use crate::infer::{evaluate_preds, predict};
use crate::loss::loss_from_terms;
use crate::metrics::Metrics;
use crate::model::{DevBatch, LaneGcn, ParamSet};
use anyhow::{bail, Context, Result};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

/// What to do when a batch gives a non-finite loss or gradient.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
pub enum NanPolicy {
    /// Skip the batch (parameters untouched), up to `max_skipped` batches in the run.
    Skip,
    /// Stop the run; the last checkpoint on disk is kept as it is.
    Stop,
}

#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub epochs: usize,
    pub batch_size: usize,
    pub seed: u64,
    pub out: PathBuf,
    pub resume: Option<PathBuf>,
    /// Start from these weights instead of the seeded initialisation: a checkpoint of this
    /// project or a plain safetensors file with the official parameter names (e.g. a converted
    /// PyTorch `state_dict`). Only the weights are taken: Adam starts at zero and the run at
    /// step 0, shuffled with `seed`. Excludes `resume`.
    pub init: Option<PathBuf>,
    /// Log a train line every this many steps.
    pub log_every: usize,
    /// Also checkpoint every this many steps (0 = at epoch ends only).
    pub checkpoint_every: usize,
    pub nan_policy: NanPolicy,
    pub max_skipped: usize,
    /// Show a progress bar.
    pub progress: bool,
    /// Stop after this many steps in this invocation (tests of interruption).
    pub max_steps: Option<u64>,
}

/// For library callers and tests: one epoch, batch 32, seed 0, `runs/latest`, a log line
/// and no progress bar per step, checkpoints at epoch ends only, stop at the first non-finite
/// batch. The command line sets every field itself.
impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            epochs: 1,
            batch_size: 32,
            seed: 0,
            out: PathBuf::from("runs/latest"),
            resume: None,
            init: None,
            log_every: 1,
            checkpoint_every: 0,
            nan_policy: NanPolicy::Stop,
            max_skipped: 0,
            progress: false,
            max_steps: None,
        }
    }
}

#[derive(Clone, Debug)]
pub struct TrainSummary {
    pub steps: u64,
    pub first_loss: Option<f64>,
    pub last_loss: Option<f64>,
    pub val: Vec<(usize, Metrics)>,
    pub skipped_batches: usize,
    pub params: ParamSet,
}

/// The shuffled scenario order of an epoch: a function of (seed, epoch) only, which is what
/// makes a resumed run identical to an uninterrupted one.
pub fn epoch_order(n: usize, seed: u64, epoch: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..n).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
        seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
    );
    idx.shuffle(&mut rng);
    idx
}

struct Log {
    f: std::fs::File,
}
impl Log {
    fn write(&mut self, v: serde_json::Value) -> Result<()> {
        writeln!(self.f, "{v}").context("writing metrics.jsonl")?;
        self.f.flush()?;
        Ok(())
    }
}

/// Train on `train` (validating on `val` after each epoch) with backend `be`.
pub fn train<B: Backend>(
    be: &mut B,
    cfg: &Config,
    opts: &TrainOptions,
    train: &[Scenario],
    val: Option<&[Scenario]>,
) -> Result<TrainSummary> {
    let mc = &cfg.model;
    let bs = opts.batch_size.max(1);
    if train.len() < bs {
        bail!(
            "{} training scenarios are fewer than one batch of {bs}",
            train.len()
        );
    }
    if opts.init.is_some() && opts.resume.is_some() {
        bail!("--init and --resume exclude each other: --resume continues a run, --init starts one from given weights");
    }
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("creating {}", opts.out.display()))?;
    crate::files::write_atomic(
        &opts.out.join("config.json"),
        serde_json::to_string_pretty(cfg)?.as_bytes(),
    )?;
    let mut log = Log {
        f: std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(opts.out.join("metrics.jsonl"))
            .context("opening metrics.jsonl")?,
    };

    // Initial state: fresh, or from a checkpoint.
    let (params, mut m_host, mut v_host, mut prog) = match &opts.resume {
        Some(p) => {
            let ck = Checkpoint::load(p, cfg)?;
            if ck.m.is_empty() {
                // No Adam state and no progress: there is no run to continue, and silently
                // restarting it at step 0 under seed 0 would not be what was asked.
                bail!(
                    "{}: a plain weights file (no optimizer state, no progress), not a \
                     checkpoint of a run: use --init {} to start a new run from these weights",
                    p.display(),
                    p.display()
                );
            }
            if ck.config.model != cfg.model {
                bail!(
                    "{}: the checkpoint's model config differs from this run's",
                    p.display()
                );
            }
            (ck.params, ck.m, ck.v, ck.progress)
        }
        None => (
            match &opts.init {
                Some(p) => {
                    // Only the tensors are taken; the shapes are checked against this
                    // run's model config, so a file of another model is a clear error.
                    let mut ps = ParamSet::zeros(mc);
                    ps.load_safetensors(p)
                        .with_context(|| format!("--init {}", p.display()))?;
                    ps
                }
                None => crate::model::torch_init::init_params(mc, cfg.init.rng, opts.seed),
            },
            Vec::new(),
            Vec::new(),
            Progress {
                seed: opts.seed,
                ..Default::default()
            },
        ),
    };
    let seed = prog.seed;
    let mut model = LaneGcn::new(be, mc, &params);
    if m_host.is_empty() {
        m_host = params.values.iter().map(|v| vec![0.0; v.len()]).collect();
        v_host = m_host.clone();
    }
    let mut m: Vec<B::T> = m_host
        .iter()
        .zip(&params.shapes)
        .map(|(d, s)| be.upload(d, s))
        .collect();
    let mut v: Vec<B::T> = v_host
        .iter()
        .zip(&params.shapes)
        .map(|(d, s)| be.upload(d, s))
        .collect();
    drop((m_host, v_host));

    let nb = train.len() / bs;
    // Pre-flight: one forward + backward on the batch of the `bs` scenarios with the most lane
    // nodes (the largest tensors scale with the nodes), so a device too small for this batch
    // size fails now, with advice, and not hours into the run.
    {
        let mut by_size: Vec<usize> = (0..train.len()).collect();
        by_size.sort_by_key(|&i| std::cmp::Reverse(train[i].graph.num_nodes));
        let refs: Vec<&Scenario> = by_size[..bs].iter().map(|&i| &train[i]).collect();
        guarded(|| {
            let batch = Batch::new(&refs, mc);
            let bt = DevBatch::upload(be, &batch, mc);
            let (terms, _, _) = model.loss_and_grads(be, &bt, &cfg.loss);
            be.download(&terms);
        })
        .map_err(|e| {
            anyhow::anyhow!(
                "pre-flight step on the {bs} largest training scenarios failed on {}: {e}\n\
                 Nothing was trained{}. Use a smaller --batch-size or another device.",
                be.name(),
                match &opts.resume {
                    Some(p) => format!("; {} is untouched", p.display()),
                    None => String::new(),
                }
            )
        })?;
    }
    let mut summary = TrainSummary {
        steps: 0,
        first_loss: None,
        last_loss: None,
        val: Vec::new(),
        skipped_batches: prog.skipped_batches,
        params: params.clone(),
    };
    let save = |be: &mut B,
                model: &LaneGcn<B>,
                m: &[B::T],
                v: &[B::T],
                prog: &Progress,
                name: &str|
     -> Result<()> {
        let ck = Checkpoint {
            params: model.to_param_set(be, &params),
            m: m.iter().map(|t| be.download(t)).collect(),
            v: v.iter().map(|t| be.download(t)).collect(),
            progress: prog.clone(),
            config: cfg.clone(),
        };
        ck.save(&opts.out.join(name))
    };
    let mut steps_here = 0u64;
    'epochs: while prog.epoch < opts.epochs {
        let epoch = prog.epoch;
        let order = epoch_order(train.len(), seed, epoch);
        let bar = if opts.progress {
            let b = indicatif::ProgressBar::new(nb as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "epoch {prefix} [{bar:30}] {pos}/{len} {msg} ({elapsed}<{eta})",
                )
                .unwrap()
                .progress_chars("=> "),
            );
            b.set_prefix(format!("{}/{}", epoch + 1, opts.epochs));
            b.set_position(prog.batch as u64);
            Some(b)
        } else {
            None
        };
        let t_epoch = Instant::now();
        let mut seen = 0usize;
        while prog.batch < nb {
            if opts.max_steps.is_some_and(|ms| steps_here >= ms) {
                break 'epochs;
            }
            let bi = prog.batch;
            let mut refs: Vec<&Scenario> = order[bi * bs..(bi + 1) * bs]
                .iter()
                .map(|&i| &train[i])
                .collect();
            // Rotation augmentation (off in the recipe): the angles depend on (seed, epoch,
            // batch, slot) only, so resuming draws the same ones.
            let rotated: Vec<Scenario>;
            if cfg.augment.rot_deg > 0.0 {
                rotated = refs
                    .iter()
                    .enumerate()
                    .map(|(slot, s)| {
                        let phi = rotation_angle(seed, epoch, bi, slot, cfg.augment.rot_deg);
                        rotate_scenario(s, phi)
                    })
                    .collect();
                refs = rotated.iter().collect();
            }
            // A device fault inside the step becomes an error; the parameters are untouched
            // (Adam has not run) and the checkpoints on disk are complete files.
            let (terms, grads, loss, bad) = guarded(|| {
                let batch = Batch::new(&refs, mc);
                let bt = DevBatch::upload(be, &batch, mc);
                let (terms, grads, fw) = model.loss_and_grads(be, &bt, &cfg.loss);
                drop(fw);
                let terms: Vec<f64> = be.download(&terms).iter().map(|&x| x as f64).collect();
                let loss = loss_from_terms(&terms);
                // Guard: nothing non-finite reaches the parameters.
                let bad = if !loss.is_finite() {
                    Some("loss".to_string())
                } else {
                    let refs: Vec<&B::T> = grads.iter().collect();
                    be.first_non_finite(&refs)
                        .map(|i| format!("gradient of `{}`", model.names[i]))
                };
                (terms, grads, loss, bad)
            })
            .map_err(|e| {
                anyhow::anyhow!(
                    "training step failed at epoch {} batch {bi} on {}: {e}\n\
                     The checkpoints in {} are intact: resume with --resume {} (with a smaller \
                     --batch-size, another --adapter or --device cpu, as the message suggests).",
                    epoch + 1,
                    be.name(),
                    opts.out.display(),
                    opts.out.join("last.safetensors").display()
                )
            })?;
            prog.batch += 1;
            if let Some(what) = bad {
                log.write(serde_json::json!({"kind": "non_finite", "epoch": epoch, "batch": bi, "tensor": what}))?;
                match opts.nan_policy {
                    NanPolicy::Stop => bail!("non-finite {what} at epoch {epoch} batch {bi}: stopped; the last checkpoint in {} is intact", opts.out.display()),
                    NanPolicy::Skip => {
                        prog.skipped_batches += 1;
                        summary.skipped_batches = prog.skipped_batches;
                        if prog.skipped_batches > opts.max_skipped {
                            bail!("non-finite {what} at epoch {epoch} batch {bi}: {} batches skipped, more than --max-skipped {}; the last checkpoint in {} is intact", prog.skipped_batches, opts.max_skipped, opts.out.display());
                        }
                        continue;
                    }
                }
            }
            // The reference advances the epoch counter before the step and sets lr from it.
            let epoch_f = epoch as f32 + prog.batch as f32 / nb as f32;
            let lr = cfg.optim.lr_at(epoch_f);
            prog.step += 1;
            let ap = AdamParams {
                lr,
                beta1: cfg.optim.beta1,
                beta2: cfg.optim.beta2,
                eps: cfg.optim.eps,
                step: prog.step as u32,
            };
            guarded(|| be.adam_step_all(&mut model.params, &grads, &mut m, &mut v, &ap)).map_err(
                |e| {
                    anyhow::anyhow!(
                    "Adam step failed at epoch {} batch {bi} on {}: {e}\nThe checkpoints in {} \
                     are intact: resume with --resume {}.",
                    epoch + 1,
                    be.name(),
                    opts.out.display(),
                    opts.out.join("last.safetensors").display()
                )
                },
            )?;
            drop(grads);
            steps_here += 1;
            summary.steps += 1;
            summary.first_loss.get_or_insert(loss);
            summary.last_loss = Some(loss);
            seen += bs;
            let sps = seen as f64 / t_epoch.elapsed().as_secs_f64().max(1e-9);
            if let Some(b) = &bar {
                b.set_message(format!("loss {loss:.4} lr {lr:.0e} {sps:.1} scen/s"));
                b.set_position(prog.batch as u64);
            }
            if prog.step % opts.log_every.max(1) as u64 == 0 || prog.batch == nb {
                log.write(serde_json::json!({
                    "kind": "train", "step": prog.step, "epoch": epoch_f, "loss": loss,
                    "cls_loss": terms[0], "num_cls": terms[1], "reg_loss": terms[2], "num_reg": terms[3],
                    "lr": lr, "scenarios_per_s": sps,
                }))?;
            }
            if opts.checkpoint_every > 0 && prog.step % opts.checkpoint_every as u64 == 0 {
                save(be, &model, &m, &v, &prog, "last.safetensors")?;
            }
        }
        if let Some(b) = bar {
            b.finish();
        }
        if prog.batch < nb {
            break;
        }
        prog.epoch += 1;
        prog.batch = 0;
        if let Some(val) = val {
            let (preds, vloss) = predict(be, &model, cfg, val, bs);
            let met = evaluate_preds(&preds, val, mc.obs_steps == 50);
            let mut line = serde_json::to_value(&met)?;
            line["kind"] = "val".into();
            line["epoch"] = (prog.epoch).into();
            line["loss"] = vloss.into();
            line["scenarios"] = val.len().into();
            log.write(line)?;
            if opts.progress {
                eprintln!(
                    "val epoch {}: loss {vloss:.4} minADE1 {:.3} minFDE1 {:.3} MR1 {:.3} | minADE6 {:.3} minFDE6 {:.3} MR6 {:.3}",
                    prog.epoch, met.minADE1, met.minFDE1, met.MR1, met.minADE6, met.minFDE6, met.MR6
                );
            }
            let improved = prog.best_fde6.is_none_or(|b| met.minFDE6 < b);
            if improved {
                prog.best_fde6 = Some(met.minFDE6);
            }
            summary.val.push((prog.epoch, met));
            save(be, &model, &m, &v, &prog, "last.safetensors")?;
            if improved {
                save(be, &model, &m, &v, &prog, "best.safetensors")?;
            }
        } else {
            save(be, &model, &m, &v, &prog, "last.safetensors")?;
        }
    }
    if opts.max_steps.is_some() && prog.epoch < opts.epochs {
        save(be, &model, &m, &v, &prog, "last.safetensors")?;
    }
    summary.params = model.to_param_set(be, &params);
    Ok(summary)
}
