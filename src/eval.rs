//! `lanegcn eval`: the model's metrics side by side with the baselines on the same scenarios.

use crate::backend::Backend;
use crate::baselines::{constant_velocity, lane_following};
use crate::config::Config;
use crate::data::pipeline::{PipelineOptions, ScenarioSet};
use crate::data::Scenario;
use crate::infer::{agent_predictions, agent_truth, forward_set};
use crate::metrics::{AgentPred, MetricSums, Metrics};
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
    let [mut lg, mut cv, mut lf] = [(); 3].map(|_| MetricSums::default());
    let add = |m: &mut MetricSums, p: &AgentPred, s: &Scenario| {
        let (gt, has) = agent_truth(s);
        m.add(p, &gt, &has);
    };
    forward_set(be, &model, cfg, set, batch_size, pipe, |sc, o| {
        let preds = agent_predictions(&o.off, &o.cls, sc, mc.num_modes, mc.pred_steps);
        for (p, s) in preds.iter().zip(sc) {
            add(&mut lg, p, s);
            add(&mut cv, &constant_velocity(s, 1), s);
            add(&mut lf, &lane_following(s, 1, mc.num_modes), s);
        }
        Ok(())
    })?;
    let brier = mc.obs_steps == 50;
    Ok(EvalReport {
        lanegcn: lg.finish(brier),
        constant_velocity: cv.finish(brier),
        lane_following: lf.finish(brier),
        scenarios: set.len(),
    })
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
