//! `lanegcn eval`: the model's metrics side by side with the baselines on the same scenarios.

use crate::backend::Backend;
use crate::baselines::{constant_velocity, lane_following, CV_PAPER_WINDOW};
use crate::config::Config;
use crate::data::pipeline::{PipelineOptions, ScenarioSet};
use crate::data::Scenario;
use crate::infer::{agent_predictions, agent_truth, forward_set};
use crate::metrics::{AgentPred, MetricSums, Metrics};
use crate::model::{LaneGcn, ParamSet};
use anyhow::{bail, Result};
use serde::Serialize;

/// Which scenarios can be scored: only those whose agent has its whole future.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq, Eq)]
pub struct Coverage {
    /// Scenarios whose agent has its full future: the metrics average over these.
    pub scored: usize,
    /// Not scored: the agent has no future step at all (a test split).
    pub no_future: usize,
    /// Not scored: the agent's future is only partly present.
    pub partial_future: usize,
}

impl Coverage {
    /// Whether the agent of `s` can be scored: its whole future is present.
    pub fn scorable(s: &Scenario) -> bool {
        let (_, has) = agent_truth(s);
        !has.is_empty() && has.iter().all(|&h| h)
    }

    /// Count one scenario.
    pub fn count(&mut self, s: &Scenario) {
        let (_, has) = agent_truth(s);
        if !has.is_empty() && has.iter().all(|&h| h) {
            self.scored += 1;
        } else if has.iter().any(|&h| h) {
            self.partial_future += 1;
        } else {
            self.no_future += 1;
        }
    }

    pub fn of(set: &[Scenario]) -> Self {
        let mut c = Coverage::default();
        for s in set {
            c.count(s);
        }
        c
    }

    pub fn not_scored(&self) -> usize {
        self.no_future + self.partial_future
    }

    /// One line for the table: "N scored, M not scored (a without future, b partial)".
    pub fn describe(&self) -> String {
        let mut s = format!("{} scored", self.scored);
        if self.not_scored() > 0 {
            s += &format!(
                ", {} not scored ({} without a future, {} with a partial future)",
                self.not_scored(),
                self.no_future,
                self.partial_future
            );
        }
        s
    }
}

/// An error unless at least one scenario of `set` can be scored: data without a future (a test
/// split) would otherwise score as perfect. `what` names the data ("eval data", "--val data").
/// Stops at the first scorable scenario, so a large streamed set costs one decode or a few.
pub fn require_future(set: &dyn ScenarioSet, what: &str) -> Result<()> {
    for i in 0..set.len() {
        if Coverage::scorable(&*set.get(i)?) {
            return Ok(());
        }
    }
    let mut c = Coverage::default();
    for i in 0..set.len() {
        c.count(&*set.get(i)?);
    }
    bail!(
            "{what}: none of the {} scenarios has the agent's future ({} without any future step, {} with a partial one), so nothing can be scored; this looks like a test split: use `predict`",
            set.len(),
            c.no_future,
            c.partial_future
    );
}

/// An error unless some actor of `set` has a future step to learn from: training on data
/// without a future (a test split) would report a loss of 0 and learn nothing.
/// Stops at the first scenario with a target.
pub fn require_targets(set: &dyn ScenarioSet, what: &str) -> Result<()> {
    for i in 0..set.len() {
        if set.get(i)?.has_preds.iter().any(|&h| h > 0) {
            return Ok(());
        }
    }
    bail!(
        "{what}: none of the {} scenarios has any future step (only observed steps), so there is nothing to learn or score; this looks like a test split: use `predict`",
        set.len()
    );
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub lanegcn: Metrics,
    /// Constant velocity from the last two positions.
    pub constant_velocity: Metrics,
    /// Constant velocity averaged over the last observed steps (the Argoverse papers' baseline).
    pub constant_velocity_avg: Metrics,
    pub lane_following: Metrics,
    /// Scenarios given.
    pub scenarios: usize,
    /// How many of them were scored, and why the others were not.
    pub coverage: Coverage,
}

/// The model and the baselines on `set`. Scenarios without the agent's full future are not
/// scored (see `coverage`); when none can be scored the metrics are NaN (the CLI refuses such
/// data first with [`require_future`]).
pub fn evaluate<B: Backend>(
    be: &mut B,
    cfg: &Config,
    params: &ParamSet,
    set: &[Scenario],
    batch_size: usize,
) -> EvalReport {
    evaluate_set(
        be,
        cfg,
        params,
        &set,
        batch_size,
        &PipelineOptions::default(),
    )
    .expect("scenarios in memory cannot fail to load")
}

/// [`evaluate`] over a scenario set, streaming: only the batches being prepared are held.
pub fn evaluate_set<B: Backend>(
    be: &mut B,
    cfg: &Config,
    params: &ParamSet,
    set: &dyn ScenarioSet,
    batch_size: usize,
    pipe: &PipelineOptions,
) -> anyhow::Result<EvalReport> {
    let model = LaneGcn::new(be, &cfg.model, params);
    let mc = &cfg.model;
    let [mut lg, mut cv, mut cva, mut lf] = [(); 4].map(|_| MetricSums::default());
    let mut coverage = Coverage::default();
    let add = |m: &mut MetricSums, p: &AgentPred, s: &Scenario| {
        let (gt, has) = agent_truth(s);
        m.add(p, &gt, &has);
    };
    forward_set(be, &model, cfg, set, batch_size, pipe, |sc, o| {
        let preds = agent_predictions(&o.off, &o.cls, sc, mc.num_modes, mc.pred_steps);
        for (p, s) in preds.iter().zip(sc) {
            coverage.count(s);
            add(&mut lg, p, s);
            add(&mut cv, &constant_velocity(s, 1), s);
            add(&mut cva, &constant_velocity(s, CV_PAPER_WINDOW), s);
            add(&mut lf, &lane_following(s, 1, mc.num_modes), s);
        }
        Ok(())
    })?;
    // brier-minFDE (K = 6) is reported for both datasets, as argoverse-api and av2 do.
    let brier = true;
    Ok(EvalReport {
        lanegcn: lg.finish(brier),
        constant_velocity: cv.finish(brier),
        constant_velocity_avg: cva.finish(brier),
        lane_following: lf.finish(brier),
        scenarios: set.len(),
        coverage,
    })
}

/// Which parameters a finished run was judged by (see [`evaluate_run`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RunParams {
    /// `best.safetensors` of the run directory (best validation minFDE6).
    Best,
    /// The parameters the run ended with: it recorded no best.
    Final,
}

/// The end of a training run: its best checkpoint (`run_dir/best.safetensors`), or its final
/// parameters when it recorded none, against the baselines on the validation set: the
/// comparison `lanegcn eval` prints, without a second command.
pub fn evaluate_run<B: Backend>(
    be: &mut B,
    cfg: &Config,
    run_dir: &std::path::Path,
    final_params: &ParamSet,
    val: &dyn ScenarioSet,
    batch_size: usize,
    pipe: &PipelineOptions,
) -> Result<(EvalReport, RunParams)> {
    let best = run_dir.join("best.safetensors");
    if best.exists() {
        let ck = crate::checkpoint::Checkpoint::load(&best, cfg)?;
        let r = evaluate_set(be, &ck.config, &ck.params, val, batch_size, pipe)?;
        Ok((r, RunParams::Best))
    } else {
        let r = evaluate_set(be, cfg, final_params, val, batch_size, pipe)?;
        Ok((r, RunParams::Final))
    }
}

/// A metric as the tables print it: NaN stays NaN (never a perfect 0.000).
fn cell(v: f64) -> String {
    if v.is_nan() {
        format!("{:>10}", "NaN")
    } else {
        format!("{v:>10.3}")
    }
}

impl EvalReport {
    pub fn table(&self) -> String {
        let mut s = format!(
            "{} scenarios (agent): {}\n{:<24}",
            self.scenarios,
            self.coverage.describe(),
            ""
        );
        let cols = [
            "minADE1",
            "minFDE1",
            "MR1",
            "minADE6",
            "minFDE6",
            "MR6",
            "brierFDE6",
        ];
        for c in cols {
            s += &format!("{c:>10}");
        }
        s += "\n";
        let cva = format!("constant_velocity_{CV_PAPER_WINDOW}");
        for (name, m) in [
            ("lanegcn", &self.lanegcn),
            ("constant_velocity", &self.constant_velocity),
            (cva.as_str(), &self.constant_velocity_avg),
            ("lane_following", &self.lane_following),
        ] {
            s += &format!("{name:<24}");
            for v in [m.minADE1, m.minFDE1, m.MR1, m.minADE6, m.minFDE6, m.MR6] {
                s += &cell(v);
            }
            match m.brierFDE6 {
                Some(b) => s += &cell(b),
                None => s += &format!("{:>10}", "-"),
            }
            s += "\n";
        }
        s
    }
}
