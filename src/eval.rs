//! `lanegcn eval`: the model's metrics side by side with the baselines on the same scenarios.

use crate::backend::Backend;
use crate::baselines::{constant_velocity, lane_following};
use crate::config::Config;
use crate::data::Scenario;
use crate::infer::{evaluate_preds, predict};
use crate::metrics::Metrics;
use crate::model::{LaneGcn, ParamSet};
use serde::Serialize;

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub lanegcn: Metrics,
    pub constant_velocity: Metrics,
    pub lane_following: Metrics,
    pub scenarios: usize,
}

pub fn evaluate<B: Backend>(
    be: &mut B,
    cfg: &Config,
    params: &ParamSet,
    set: &[Scenario],
    batch_size: usize,
) -> EvalReport {
    let model = LaneGcn::new(be, &cfg.model, params);
    let brier = cfg.model.obs_steps == 50;
    let (preds, _) = predict(be, &model, cfg, set, batch_size);
    let cv: Vec<_> = set.iter().map(|s| constant_velocity(s, 1)).collect();
    let lf: Vec<_> = set
        .iter()
        .map(|s| lane_following(s, 1, cfg.model.num_modes))
        .collect();
    EvalReport {
        lanegcn: evaluate_preds(&preds, set, brier),
        constant_velocity: evaluate_preds(&cv, set, brier),
        lane_following: evaluate_preds(&lf, set, brier),
        scenarios: set.len(),
    }
}

impl EvalReport {
    pub fn table(&self) -> String {
        let mut s = format!("{} scenarios (agent)\n{:<20}", self.scenarios, "");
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
        for (name, m) in [
            ("lanegcn", &self.lanegcn),
            ("constant_velocity", &self.constant_velocity),
            ("lane_following", &self.lane_following),
        ] {
            s += &format!("{name:<20}");
            for v in [m.minADE1, m.minFDE1, m.MR1, m.minADE6, m.minFDE6, m.MR6] {
                s += &format!("{v:>10.3}");
            }
            match m.brierFDE6 {
                Some(b) => s += &format!("{b:>10.3}"),
                None => s += &format!("{:>10}", "-"),
            }
            s += "\n";
        }
        s
    }
}
