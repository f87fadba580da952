//! The training loop: seeded shuffling, Adam with the step schedule, validation, metrics log,
//! atomic checkpoints, exact resume, and a guard against non-finite losses and gradients.

use crate::backend::{AdamParams, Backend};
use crate::config::Config;
use crate::data::batch::Batch;
use crate::data::pipeline::{prepare, run_ordered, PipelineOptions, Rotation, ScenarioSet};
use crate::data::Scenario;
use crate::dist::{self, Collective, Single};
use crate::eval::forward::validate;
use crate::eval::metrics::Metrics;
use crate::model::checkpoint::{Checkpoint, Progress};
use crate::model::{DevBatch, LaneGcn, ParamSet};
use crate::run::guard::guarded;
use anyhow::{bail, Context, Result};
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
    /// A new run may replace the run files already in `out` (otherwise it is refused).
    pub overwrite: bool,
    /// Draw each epoch's scenarios in this order instead of the seeded shuffle (`--order`).
    pub order: Option<std::sync::Arc<crate::run::order::DataOrder>>,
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
            overwrite: false,
            order: None,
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
    /// The stop signal (SIGINT, SIGTERM) that ended the run early, all ranks agreeing; its
    /// position is in `last.safetensors` (see `stop`).
    pub stopped: Option<i32>,
}

/// The metrics log; `None` on ranks other than 0, which write nothing.
struct Log {
    f: Option<std::fs::File>,
}
impl Log {
    fn write(&mut self, v: serde_json::Value) -> Result<()> {
        if let Some(f) = &mut self.f {
            writeln!(f, "{v}").context("writing metrics.jsonl")?;
            f.flush()?;
        }
        Ok(())
    }
}

/// What a run trains on: the training set and the validation set (validated on after each
/// epoch), the batch pipeline that prepares their batches, and the collective of the
/// data-parallel job this process is a rank of (one process by default; see `dist`).
pub struct TrainData<'a> {
    sets: Sets<'a>,
    pipe: PipelineOptions,
    coll: &'a dyn Collective,
}

enum Sets<'a> {
    /// Scenarios held in memory, checked against the model's limits when the run starts (the
    /// CLI checks what it loads, and a streamed cache holds what `preprocess` accepted).
    Held(&'a [Scenario], Option<&'a [Scenario]>),
    Streamed(&'a dyn ScenarioSet, Option<&'a dyn ScenarioSet>),
}

impl<'a> TrainData<'a> {
    /// Scenarios held in memory.
    pub fn scenarios(train: &'a [Scenario], val: Option<&'a [Scenario]>) -> Self {
        Self::with_sets(Sets::Held(train, val))
    }

    /// Scenario sets (in memory or streamed from a cache).
    pub fn sets(train: &'a dyn ScenarioSet, val: Option<&'a dyn ScenarioSet>) -> Self {
        Self::with_sets(Sets::Streamed(train, val))
    }

    fn with_sets(sets: Sets<'a>) -> Self {
        TrainData {
            sets,
            pipe: PipelineOptions::default(),
            coll: &Single,
        }
    }

    /// Batches prepared by the pipeline `pipe` (default: `PipelineOptions::default()`).
    pub fn pipeline(mut self, pipe: PipelineOptions) -> Self {
        self.pipe = pipe;
        self
    }

    /// As one rank of a data-parallel job: `opts.batch_size` is the global batch; each rank
    /// steps on its share, the gradients are summed over the ranks, and only rank 0 writes the
    /// run directory and the progress bar.
    pub fn collective(mut self, coll: &'a dyn Collective) -> Self {
        self.coll = coll;
        self
    }
}

/// Train with backend `be` on `data` (the one entry point of training: see [`TrainData`]).
pub fn train<B: Backend>(
    be: &mut B,
    cfg: &Config,
    opts: &TrainOptions,
    data: TrainData<'_>,
) -> Result<TrainSummary> {
    let (train, val): (&dyn ScenarioSet, Option<&dyn ScenarioSet>) = match &data.sets {
        Sets::Held(train, val) => {
            for s in train.iter().chain(val.unwrap_or_default()) {
                crate::model::lanegcn::check_scene_size(s, &cfg.model)?;
            }
            (train, val.as_ref().map(|v| v as &dyn ScenarioSet))
        }
        Sets::Streamed(train, val) => (*train, *val),
    };
    train_loop(be, cfg, opts, &data.pipe, train, val, data.coll)
}

/// The training loop on scenario sets, with batches from the pipeline `pipe`, as one rank of
/// `coll`.
fn train_loop<B: Backend>(
    be: &mut B,
    cfg: &Config,
    opts: &TrainOptions,
    pipe: &PipelineOptions,
    train: &dyn ScenarioSet,
    val: Option<&dyn ScenarioSet>,
    coll: &dyn Collective,
) -> Result<TrainSummary> {
    let bs = opts.batch_size.max(1);
    let share = dist::batch_share(bs, coll.rank(), coll.size())?;
    if train.len() < bs {
        bail!(
            "{} training scenarios are fewer than one batch of {bs}",
            train.len()
        );
    }
    // Data without a future would train and validate to a "perfect" loss of 0.
    crate::eval::evaluate::require_targets(train, "training data")?;
    if let Some(v) = val {
        crate::eval::evaluate::require_targets(v, "validation data")?;
    }
    crate::run::order::check_run(opts.order.as_deref(), train.len(), opts.epochs, bs, coll)?;
    if opts.init.is_some() && opts.resume.is_some() {
        bail!("--init and --resume exclude each other: --resume continues a run, --init starts one from given weights");
    }
    // The resume is checked before anything in the run directory is touched.
    let mut state = initial_state(cfg, opts, bs)?;
    if opts.resume.is_some() {
        dist::check_resume_ranks(&mut state.progress.ranks, coll);
    }
    state.progress.ranks = coll.size();
    // One run writes a directory at a time (rank 0 writes it).
    let _lock = (coll.rank() == 0)
        .then(|| crate::run::run_lock::RunLock::acquire(&opts.out))
        .transpose()?;
    let log = if coll.rank() == 0 {
        Log {
            f: Some(crate::run::run_dir::open(
                cfg,
                &opts.out,
                opts.resume.is_some(),
                opts.overwrite,
                &state.progress,
            )?),
        }
    } else {
        Log { f: None }
    };
    // The parameters and Adam moments go to the device first: a device (or a memory budget)
    // that cannot hold them is an error, as a failed step is.
    let params = state.params.num_elements();
    let mut run =
        guarded(|| Run::new(be, cfg, opts, state, log, coll, share.clone())).map_err(|e| {
            anyhow::anyhow!(
                "uploading the model ({params} parameters, with their Adam moments) failed on \
                 {}: {e}\nNothing was trained. Use another device, or a larger --gpu-memory.",
                be.name()
            )
        })?;
    preflight(be, &run.model, cfg, opts, train, bs, share)?;
    let armed = crate::run::stop::Armed::new(&opts.out);
    while run.prog.epoch < opts.epochs {
        if !run.epoch(be, train, bs, pipe)? {
            break;
        }
        if !run.end_epoch(be, val, bs, pipe)? {
            break;
        }
    }
    let stopped_early = opts.max_steps.is_some() || run.summary.stopped.is_some();
    if stopped_early && run.prog.epoch < opts.epochs {
        run.save(be, "last.safetensors")?;
    }
    drop(armed);
    if run.summary.steps == 0 && run.skipped_here > 0 {
        bail!(
            "every batch of this run was skipped for non-finite values ({} batch{}; the last: {}){}: \
             nothing was trained. Check the data of those scenarios, or lower --lr.",
            run.skipped_here,
            if run.skipped_here == 1 { "" } else { "es" },
            run.last_skipped,
            run.checkpoint_note()
        );
    }
    run.summary.params = run.model.to_param_set(be, &run.params);
    Ok(run.summary)
}

/// Where a run starts: parameters, Adam moments (empty: zeros) and progress.
struct InitialState {
    params: ParamSet,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    progress: Progress,
}

/// The initial state: from `--resume`'s checkpoint, or fresh (`--init`'s weights or the
/// seeded initialisation).
fn initial_state(cfg: &Config, opts: &TrainOptions, bs: usize) -> Result<InitialState> {
    let mc = &cfg.model;
    if let Some(p) = &opts.resume {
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
        crate::run::run_dir::check_resume(p, &ck.config, &ck.progress, cfg, opts.seed, bs)?;
        let recorded = ck.progress.order_sha256.as_deref();
        crate::run::order::check_resume(p, recorded, opts.order.as_deref())?;
        crate::run::run_dir::check_epochs_left(p, &ck.progress, opts.epochs)?;
        return Ok(InitialState {
            params: ck.params,
            m: ck.m,
            v: ck.v,
            progress: Progress {
                batch_size: Some(bs),
                ..ck.progress
            },
        });
    }
    let params = match &opts.init {
        Some(p) => {
            // Only the tensors are taken; the shapes are checked against this
            // run's model config, so a file of another model is a clear error.
            let mut ps = ParamSet::zeros(mc);
            ps.load_safetensors(p)
                .with_context(|| format!("--init {}", p.display()))?;
            ps
        }
        None => crate::model::torch_init::init_params(mc, cfg.init.rng, opts.seed),
    };
    Ok(InitialState {
        params,
        m: Vec::new(),
        v: Vec::new(),
        progress: Progress {
            seed: opts.seed,
            batch_size: Some(bs),
            ranks: 1,
            order_sha256: opts.order.as_ref().map(|o| o.sha256().to_string()),
            ..Default::default()
        },
    })
}

/// One forward + backward on the batch of the `bs` largest scenarios (by lane nodes and
/// actor pairs, which the largest tensors scale with), so a device too small for this batch
/// size fails now, with advice, and not hours into the run. A rank tries its `share` of that
/// batch.
fn preflight<B: Backend>(
    be: &mut B,
    model: &LaneGcn<B>,
    cfg: &Config,
    opts: &TrainOptions,
    train: &dyn ScenarioSet,
    bs: usize,
    share: std::ops::Range<usize>,
) -> Result<()> {
    let mc = &cfg.model;
    let mut by_size: Vec<usize> = (0..train.len()).collect();
    // The largest tensors scale with the lane nodes and the A2A pairs (up to actors²); a
    // streamed set knows its node counts without decoding, so only those rank it there.
    by_size.sort_by_key(|&i| std::cmp::Reverse(train.num_nodes(i) + train.pair_weight(i)));
    let held = by_size[share]
        .iter()
        .map(|&i| train.get(i))
        .collect::<Result<Vec<_>>>()?;
    let refs: Vec<&Scenario> = held.iter().map(|s| s.as_ref()).collect();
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
    })
}

/// What a taken step reports.
struct Step {
    terms: Vec<f64>,
    loss: f64,
    lr: f32,
    epoch_f: f32,
}

/// A run in progress: the model and Adam state on the device, progress, log and summary.
struct Run<'a, B: Backend> {
    cfg: &'a Config,
    opts: &'a TrainOptions,
    /// The initial parameters: the names and shapes checkpoints are written with.
    params: ParamSet,
    model: LaneGcn<B>,
    m: Vec<B::T>,
    v: Vec<B::T>,
    prog: Progress,
    log: Log,
    summary: TrainSummary,
    /// Steps taken by this invocation (for `max_steps`).
    steps_here: u64,
    /// Batches skipped by this invocation, and the last one (position and scenarios).
    skipped_here: usize,
    last_skipped: String,
    coll: &'a dyn Collective,
    /// This rank's slots of every global batch.
    share: std::ops::Range<usize>,
}

impl<'a, B: Backend> Run<'a, B> {
    fn new(
        be: &mut B,
        cfg: &'a Config,
        opts: &'a TrainOptions,
        s: InitialState,
        log: Log,
        coll: &'a dyn Collective,
        share: std::ops::Range<usize>,
    ) -> Self {
        let model = LaneGcn::new(be, &cfg.model, &s.params);
        let host = (!s.m.is_empty()).then_some((s.m.as_slice(), s.v.as_slice()));
        let (m, v) = crate::model::adam_moments(be, &model, &s.params.shapes, host);
        let summary = TrainSummary {
            steps: 0,
            first_loss: None,
            last_loss: None,
            val: Vec::new(),
            skipped_batches: s.progress.skipped_batches,
            params: s.params.clone(),
            stopped: None,
        };
        Run {
            cfg,
            opts,
            params: s.params,
            model,
            m,
            v,
            prog: s.progress,
            log,
            summary,
            steps_here: 0,
            skipped_here: 0,
            last_skipped: String::new(),
            coll,
            share,
        }
    }

    /// Write the current state as `name` in the run directory (atomically). Every rank holds
    /// the same state; rank 0 writes it (ranks that are threads of one process would share its
    /// temporary file). A failure is the caller's to report.
    fn write_state(&self, be: &mut B, name: &str) -> Result<()> {
        if self.coll.rank() != 0 {
            return Ok(());
        }
        let ck = Checkpoint {
            params: self.model.to_param_set(be, &self.params),
            m: self.m.iter().map(|t| be.download(t)).collect(),
            v: self.v.iter().map(|t| be.download(t)).collect(),
            progress: self.prog.clone(),
            config: self.cfg.clone(),
        };
        ck.save(&self.opts.out.join(name))
    }

    /// [`Self::write_state`] for a checkpoint the run cannot go on without: a failure stops
    /// the run, saying where and how to resume.
    fn save(&self, be: &mut B, name: &str) -> Result<()> {
        self.write_state(be, name).map_err(|e| {
            anyhow::anyhow!(
                "{e:#}\nThe run stopped at step {}{}. Free disk space (or fix the run directory) \
                 and resume.",
                self.prog.step,
                self.checkpoint_note()
            )
        })
    }

    /// What a stopped run leaves to resume from: said only when there is a checkpoint.
    fn checkpoint_note(&self) -> String {
        let last = self.opts.out.join("last.safetensors");
        if last.is_file() {
            format!(
                "; the last checkpoint {} is intact: resume with --resume {}",
                last.display(),
                last.display()
            )
        } else {
            format!(
                "; no checkpoint was written in {} yet",
                self.opts.out.display()
            )
        }
    }

    fn progress_bar(&self, nb: usize) -> Option<indicatif::ProgressBar> {
        if !self.opts.progress {
            return None;
        }
        let b = indicatif::ProgressBar::new(nb as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "epoch {prefix} [{bar:30}] {pos}/{len} {msg} ({elapsed}<{eta})",
            )
            .unwrap()
            .progress_chars("=> "),
        );
        b.set_prefix(format!("{}/{}", self.prog.epoch + 1, self.opts.epochs));
        b.set_position(self.prog.batch as u64);
        Some(b)
    }

    /// The rest of the current epoch, from `prog.batch` on; false when `max_steps` stopped
    /// the run inside it.
    fn epoch(
        &mut self,
        be: &mut B,
        train: &dyn ScenarioSet,
        bs: usize,
        pipe: &PipelineOptions,
    ) -> Result<bool> {
        let (epoch, seed) = (self.prog.epoch, self.prog.seed);
        // The partial last batch of the epoch's order is dropped, with or without --order.
        let order = match &self.opts.order {
            Some(o) => o.epoch(epoch),
            None => crate::run::order::epoch_order(train.len(), seed, epoch),
        };
        let nb = order.len() / bs;
        let bar = self.progress_bar(nb);
        let t_epoch = Instant::now();
        let mut seen = 0usize;
        let (mc, max_deg) = (&self.cfg.model, self.cfg.augment.rot_deg);
        let sh = self.share.clone();
        // This rank's share of batch bi of the epoch, built by the pipeline's workers ahead of
        // its step; the rotation angles depend on (seed, epoch, bi, global slot) only, so
        // resuming draws the same ones, whatever the number of ranks.
        let produce = |bi: usize| {
            let rot = Rotation {
                seed,
                epoch,
                batch: bi,
                slot0: sh.start,
                max_deg,
            };
            let idx = &order[bi * bs + sh.start..bi * bs + sh.end];
            prepare(train, idx, mc, Some(rot)).map(|p| p.batch)
        };
        let mut finished = true;
        run_ordered(self.prog.batch..nb, pipe, produce, |bi, batch| {
            debug_assert_eq!(bi, self.prog.batch);
            if self.opts.max_steps.is_some_and(|ms| self.steps_here >= ms) {
                finished = false;
                return Ok(false);
            }
            // Every rank asks at the same step, so all stop there.
            if let Some(sig) = crate::run::stop::agreed(self.coll) {
                self.summary.stopped = Some(sig);
                finished = false;
                return Ok(false);
            }
            let batch =
                batch.with_context(|| format!("preparing batch {bi} of epoch {}", epoch + 1))?;
            let Some(st) = self.step(be, &batch, nb)? else {
                return Ok(true);
            };
            seen += bs;
            let sps = seen as f64 / t_epoch.elapsed().as_secs_f64().max(1e-9);
            if let Some(b) = &bar {
                b.set_message(format!(
                    "loss {:.4} lr {:.0e} {sps:.1} scen/s",
                    st.loss, st.lr
                ));
                b.set_position(self.prog.batch as u64);
            }
            let (prog, t) = (&self.prog, &st.terms);
            if prog.step % self.opts.log_every.max(1) as u64 == 0 || prog.batch == nb {
                self.log.write(serde_json::json!({
                    "kind": "train", "step": prog.step, "pos": [prog.epoch, prog.batch], "epoch": st.epoch_f, "loss": st.loss,
                    "cls_loss": t[0], "num_cls": t[1], "reg_loss": t[2], "num_reg": t[3],
                    "lr": st.lr, "scenarios_per_s": sps,
                }))?;
            }
            let every = self.opts.checkpoint_every as u64;
            if every > 0 && self.prog.step.is_multiple_of(every) {
                self.save(be, "last.safetensors")?;
            }
            Ok(true)
        })?;
        if !finished {
            return Ok(false);
        }
        if let Some(b) = bar {
            b.finish();
        }
        Ok(true)
    }

    /// Forward, backward and Adam on the batch `prog.batch` of the epoch (one transaction,
    /// `model::step`); `None` when a non-finite loss, gradient or update skipped it.
    fn step(&mut self, be: &mut B, batch: &Batch, nb: usize) -> Result<Option<Step>> {
        let (cfg, epoch, bi) = (self.cfg, self.prog.epoch, self.prog.batch);
        // The reference advances the epoch counter before the step and sets lr from it.
        let epoch_f = epoch as f32 + (bi + 1) as f32 / nb as f32;
        let lr = cfg.optim.lr_at(epoch_f);
        let ap = AdamParams {
            lr,
            beta1: cfg.optim.beta1,
            beta2: cfg.optim.beta2,
            eps: cfg.optim.eps,
            step: self.prog.step + 1,
        };
        let (model, m, v, coll) = (&mut self.model, &mut self.m, &mut self.v, self.coll);
        // A device fault inside the step becomes an error; the parameters are untouched (the
        // update is taken only at the end) and the checkpoints on disk are complete files.
        let out = guarded(|| {
            let bt = DevBatch::upload(be, batch, &cfg.model);
            crate::model::train_step(be, model, m, v, &bt, &cfg.loss, &ap, coll)
        })
        .map_err(|e| {
            be.poison(&e);
            self.step_error("training step", bi, be.name(), e, true)
        })?;
        self.prog.batch += 1;
        if let Some(r) = out.rejected {
            let tensor = r.tensor(&self.model.names);
            if !r.after_update() {
                self.non_finite(&tensor, epoch, bi, &batch.ids)?;
                return Ok(None);
            }
            if self.opts.nan_policy == NanPolicy::Stop {
                bail!(
                    "the Adam step {} (lr {lr:e}) made the {tensor} non-finite at epoch {} batch {bi}: \
                     stopped before writing anything{}. Lower --lr.",
                    self.prog.step + 1,
                    epoch + 1,
                    self.checkpoint_note()
                );
            }
            // The state is the one before the update; the batch counts as skipped.
            let what = format!("{tensor} after the Adam step (lr {lr:e})");
            self.non_finite(&what, epoch, bi, &batch.ids)?;
            return Ok(None);
        }
        self.prog.step += 1;
        self.steps_here += 1;
        self.summary.steps += 1;
        self.summary.first_loss.get_or_insert(out.loss);
        self.summary.last_loss = Some(out.loss);
        Ok(Some(Step {
            terms: out.terms,
            loss: out.loss,
            lr,
            epoch_f,
        }))
    }

    /// The error of a device fault in the step on batch `bi`, with how to resume.
    fn step_error(
        &self,
        what: &str,
        bi: usize,
        backend: String,
        e: String,
        advice: bool,
    ) -> anyhow::Error {
        anyhow::anyhow!(
            "{what} failed at epoch {} batch {bi} on {backend}: {e}\n\
             Stopped{}{}",
            self.prog.epoch + 1,
            self.checkpoint_note(),
            if advice {
                " (with a smaller --batch-size, another --adapter or --device cpu, as the message suggests)."
            } else {
                "."
            }
        )
    }

    /// Log a non-finite batch and apply the NaN policy: an error to stop, or count it skipped.
    fn non_finite(&mut self, what: &str, epoch: usize, bi: usize, ids: &[String]) -> Result<()> {
        let (p, step) = (&self.prog, self.prog.step);
        self.log.write(serde_json::json!({
            "kind": "non_finite", "step": step, "pos": [p.epoch, p.batch], "epoch": epoch,
            "batch": bi, "tensor": what, "scenarios": ids,
        }))?;
        let shown = if ids.len() > 8 {
            format!("{} and {} more", ids[..8].join(", "), ids.len() - 8)
        } else {
            ids.join(", ")
        };
        let at = format!("epoch {epoch} batch {bi} (scenarios {shown})");
        match self.opts.nan_policy {
            NanPolicy::Stop => bail!(
                "non-finite {what} at {at}: stopped{}",
                self.checkpoint_note()
            ),
            NanPolicy::Skip => {
                self.prog.skipped_batches += 1;
                self.skipped_here += 1;
                self.last_skipped = at.clone();
                self.summary.skipped_batches = self.prog.skipped_batches;
                if self.prog.skipped_batches > self.opts.max_skipped {
                    bail!(
                        "non-finite {what} at {at}: {} batch{} skipped, more than --max-skipped {}{}",
                        self.prog.skipped_batches,
                        if self.prog.skipped_batches == 1 { "" } else { "es" },
                        self.opts.max_skipped,
                        self.checkpoint_note()
                    );
                }
                Ok(())
            }
        }
    }

    /// Close a completed epoch: validate (keeping the best checkpoint) and checkpoint. False
    /// when a signal stopped the validation: it stops at the next batch, every rank at the
    /// same one, and the position stays at the end of the epoch's training, so that the
    /// caller's checkpoint resumes into this validation.
    fn end_epoch(
        &mut self,
        be: &mut B,
        val: Option<&dyn ScenarioSet>,
        bs: usize,
        pipe: &PipelineOptions,
    ) -> Result<bool> {
        let Some(val) = val else {
            self.prog.epoch += 1;
            self.prog.batch = 0;
            self.save(be, "last.safetensors")?;
            return Ok(true);
        };
        let coll = self.coll;
        let mut sig = None;
        let mut stop = || {
            sig = crate::run::stop::agreed(coll);
            sig.is_some()
        };
        let done = if coll.size() > 1 {
            dist::step::validate_ranks(be, &self.model, self.cfg, val, bs, coll, &mut stop)?
        } else {
            validate(be, &self.model, self.cfg, val, bs, pipe, &mut stop)?
        };
        let Some((met, vloss)) = done else {
            self.summary.stopped = sig;
            return Ok(false);
        };
        self.prog.epoch += 1;
        self.prog.batch = 0;
        let mut line = serde_json::to_value(&met)?;
        line["kind"] = "val".into();
        line["step"] = self.prog.step.into();
        line["pos"] = serde_json::json!([self.prog.epoch, self.prog.batch]);
        line["epoch"] = (self.prog.epoch).into();
        line["loss"] = vloss.into();
        line["scenarios"] = val.len().into();
        self.log.write(line)?;
        if self.opts.progress {
            eprintln!(
                "val epoch {}: loss {vloss:.4} minADE1 {:.3} minFDE1 {:.3} MR1 {:.3} | minADE6 {:.3} minFDE6 {:.3} MR6 {:.3}",
                self.prog.epoch, met.minADE1, met.minFDE1, met.MR1, met.minADE6, met.minFDE6, met.MR6
            );
        }
        let improved = self.prog.best_fde6.is_none_or(|b| met.minFDE6 < b);
        let fde6 = met.minFDE6;
        self.summary.val.push((self.prog.epoch, met));
        // The best is recorded (in last.safetensors) only once best.safetensors is on disk:
        // otherwise a failed write would stop every later epoch from writing it.
        if improved {
            let old = self.prog.best_fde6.replace(fde6);
            if let Err(e) = self.write_state(be, "best.safetensors") {
                self.prog.best_fde6 = old;
                eprintln!(
                    "warning: {e:#}\nminFDE6 {fde6:.4} of epoch {} is not recorded as the best; \
                     the next epoch that beats {} writes best.safetensors.",
                    self.prog.epoch,
                    old.map_or("it".to_string(), |b| format!("{b:.4}"))
                );
            }
        }
        self.save(be, "last.safetensors")?;
        Ok(true)
    }
}
