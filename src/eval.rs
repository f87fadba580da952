//! `lanegcn eval`: the model's metrics side by side with the baselines on the same scenarios.

use crate::backend::Backend;
use crate::baselines::{constant_velocity, lane_following, CV_PAPER_WINDOW};
use crate::config::Config;
use crate::data::Scenario;
use crate::infer::{agent_truth, evaluate_preds, predict};
use crate::metrics::Metrics;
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
    pub fn of(set: &[Scenario]) -> Self {
        let mut c = Coverage::default();
        for s in set {
            let (_, has) = agent_truth(s);
            if has.iter().all(|&h| h) && !has.is_empty() {
                c.scored += 1;
            } else if has.iter().any(|&h| h) {
                c.partial_future += 1;
            } else {
                c.no_future += 1;
            }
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
pub fn require_future(set: &[Scenario], what: &str) -> Result<Coverage> {
    let c = Coverage::of(set);
    if c.scored == 0 {
        bail!(
            "{what}: none of the {} scenarios has the agent's future ({} without any future step, {} with a partial one), so nothing can be scored; this looks like a test split: use `predict`",
            set.len(),
            c.no_future,
            c.partial_future
        );
    }
    Ok(c)
}

/// An error unless some actor of `set` has a future step to learn from: training on data
/// without a future (a test split) would report a loss of 0 and learn nothing.
pub fn require_targets(set: &[Scenario], what: &str) -> Result<()> {
    if !set.iter().any(|s| s.has_preds.iter().any(|&h| h > 0)) {
        bail!(
            "{what}: none of the {} scenarios has any future step (only observed steps), so there is nothing to learn or score; this looks like a test split: use `predict`",
            set.len()
        );
    }
    Ok(())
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
    let model = LaneGcn::new(be, &cfg.model, params);
    // brier-minFDE (K = 6) is reported for both datasets, as argoverse-api and av2 do.
    let brier = true;
    let (preds, _) = predict(be, &model, cfg, set, batch_size);
    let cv: Vec<_> = set.iter().map(|s| constant_velocity(s, 1)).collect();
    let cva: Vec<_> = set
        .iter()
        .map(|s| constant_velocity(s, CV_PAPER_WINDOW))
        .collect();
    let lf: Vec<_> = set
        .iter()
        .map(|s| lane_following(s, 1, cfg.model.num_modes))
        .collect();
    EvalReport {
        lanegcn: evaluate_preds(&preds, set, brier),
        constant_velocity: evaluate_preds(&cv, set, brier),
        constant_velocity_avg: evaluate_preds(&cva, set, brier),
        lane_following: evaluate_preds(&lf, set, brier),
        scenarios: set.len(),
        coverage: Coverage::of(set),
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
