//! Source-independent preprocessing: a raw sequence (tracks indexed by step) plus a lane map
//! becomes a [`Scenario`], with the exact arithmetic of the reference implementation:
//!
//! * `orig` is the float32 rounding of the agent at the current step; θ = π − atan2 of
//!   (agent at the step before − orig), in float64; `rot` is its float32 rotation matrix;
//! * agent-frame points are `rot @ (p − orig)` in float64 (float32 rot/orig promoted), then
//!   stored as float32; displacements are float32 differences of those stored values;
//! * lanes: Manhattan ±200 m query with float32 bounds, kept iff the agent-frame centerline box
//!   overlaps the crop, in table order.
//!
//! AV1, AV2 and the synthetic world all produce a [`Sequence`] and a [`LaneMap`], so this is
//! the one place where the model inputs are made.

use super::lane_graph::{build_lane_graph, GraphConfig};
use super::map_av1::LaneMap;
use super::Scenario;
use anyhow::{bail, Result};

/// One track of a raw sequence: positions (world frame) at step indices.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Track {
    pub track_id: String,
    pub object_type: String,
    /// Step index of each row, in row order (unique).
    pub steps: Vec<u32>,
    /// World position of each row.
    pub xy: Vec<[f64; 2]>,
}

impl Track {
    /// Position at a step, if observed.
    pub fn at(&self, step: u32) -> Option<[f64; 2]> {
        self.steps
            .iter()
            .position(|&s| s == step)
            .map(|i| self.xy[i])
    }
}

/// A raw forecasting sequence: the common intermediate form of every source.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Sequence {
    /// Source name (file name or synthetic id), used in messages.
    pub id: String,
    pub city: String,
    /// Number of distinct steps in the source (AV1: unique timestamps).
    pub num_steps: usize,
    /// Index of the agent in `tracks`.
    pub agent: usize,
    /// Tracks in actor order (the agent is moved first by preprocessing; the others keep
    /// this order: AV1 sorts by (TRACK_ID, OBJECT_TYPE)).
    pub tracks: Vec<Track>,
}

/// Preprocessing parameters.
#[derive(Clone, Debug)]
pub struct PreprocessConfig {
    pub obs_steps: usize,
    pub pred_steps: usize,
    /// Crop in the agent frame: [x_min, x_max, y_min, y_max].
    pub pred_range: [f64; 4],
    pub graph: GraphConfig,
}

impl PreprocessConfig {
    /// Argoverse 1: 20 observed, 30 predicted steps.
    pub fn av1() -> Self {
        PreprocessConfig {
            obs_steps: 20,
            pred_steps: 30,
            pred_range: [-100.0, 100.0, -100.0, 100.0],
            graph: GraphConfig::default(),
        }
    }
    /// Argoverse 2: 50 observed, 60 predicted steps.
    pub fn av2() -> Self {
        PreprocessConfig {
            obs_steps: 50,
            pred_steps: 60,
            ..Self::av1()
        }
    }
    /// The same with another number of dilation scales.
    pub fn with_scales(mut self, num_scales: usize) -> Self {
        self.graph.num_scales = num_scales;
        self
    }
}

impl Default for PreprocessConfig {
    fn default() -> Self {
        Self::av1()
    }
}

/// The agent frame: origin, angle and rotation, with the reference's float types.
#[derive(Clone, Copy, Debug)]
pub struct Frame {
    pub orig: [f32; 2],
    pub theta: f64,
    pub rot: [f32; 4],
}

impl Frame {
    /// Frame of an agent at `cur` (world, float64) that was at `prev` one step before.
    pub fn new(cur: [f64; 2], prev: [f64; 2]) -> Frame {
        let orig = [cur[0] as f32, cur[1] as f32];
        let pre = [prev[0] - orig[0] as f64, prev[1] - orig[1] as f64];
        let theta = std::f64::consts::PI - pre[1].atan2(pre[0]);
        let (c, s) = (theta.cos(), theta.sin());
        let rot = [c as f32, (-s) as f32, s as f32, c as f32];
        Frame { orig, theta, rot }
    }

    /// `rot @ (p − orig)` in float64 with float32 rot and orig promoted.
    #[inline]
    pub fn to_local(&self, p: [f64; 2]) -> [f64; 2] {
        let dx = p[0] - self.orig[0] as f64;
        let dy = p[1] - self.orig[1] as f64;
        let r = self.rot.map(|v| v as f64);
        [r[0] * dx + r[1] * dy, r[2] * dx + r[3] * dy]
    }
}

/// Preprocesses one sequence with its map (see the module doc).
pub fn preprocess(seq: &Sequence, map: &LaneMap, cfg: &PreprocessConfig) -> Result<Scenario> {
    let (t_obs, t_pred) = (cfg.obs_steps, cfg.pred_steps);
    if t_obs < 2 {
        bail!("{}: obs_steps must be at least 2", seq.id);
    }
    if seq.num_steps < t_obs {
        bail!(
            "{}: {} steps, at least {t_obs} (the observed steps) expected",
            seq.id,
            seq.num_steps
        );
    }
    let Some(agent) = seq.tracks.get(seq.agent) else {
        bail!("{}: no agent track", seq.id);
    };
    let cur = (t_obs - 1) as u32;
    let (Some(p_cur), Some(p_prev)) = (agent.at(cur), agent.at(cur - 1)) else {
        bail!(
            "{}: agent track {} is not observed at steps {} and {} (needed for the frame)",
            seq.id,
            agent.track_id,
            cur - 1,
            cur
        );
    };
    let frame = Frame::new(p_cur, p_prev);
    let [x_min, x_max, y_min, y_max] = cfg.pred_range;

    let order = std::iter::once(seq.agent).chain((0..seq.tracks.len()).filter(|&i| i != seq.agent));
    let mut sc = Scenario {
        id: seq.id.clone(),
        city: seq.city.clone(),
        obs_steps: t_obs,
        pred_steps: t_pred,
        orig: frame.orig,
        theta: frame.theta,
        rot: frame.rot,
        ..Default::default()
    };
    let mut obs: Vec<(u32, [f64; 2])> = Vec::with_capacity(t_obs);
    for ti in order {
        let tr = &seq.tracks[ti];
        if !tr.steps.contains(&cur) {
            continue;
        }
        let mut gt = vec![0f32; t_pred * 2];
        let mut has = vec![0u8; t_pred];
        obs.clear();
        for (&s, &p) in tr.steps.iter().zip(&tr.xy) {
            let s_us = s as usize;
            if s_us >= t_obs && s_us < t_obs + t_pred {
                let k = s_us - t_obs;
                gt[2 * k] = p[0] as f32;
                gt[2 * k + 1] = p[1] as f32;
                has[k] = 1;
            } else if s_us < t_obs {
                obs.push((s, p));
            }
        }
        obs.sort_by_key(|&(s, _)| s);
        // Most recent unbroken run ending at the current step.
        let n = obs.len();
        let start = (0..n)
            .find(|&i| obs[i].0 as i64 == cur as i64 - (n as i64 - 1) + i as i64)
            .unwrap_or(n - 1);
        let run = &obs[start..];
        let mut feat = vec![0f32; t_obs * 3];
        for &(s, p) in run {
            let l = frame.to_local(p);
            let s = s as usize;
            feat[3 * s] = l[0] as f32;
            feat[3 * s + 1] = l[1] as f32;
            feat[3 * s + 2] = 1.0;
        }
        let last = (t_obs - 1) * 3;
        let (cx, cy) = (feat[last], feat[last + 1]);
        if (cx as f64) < x_min || (cx as f64) > x_max || (cy as f64) < y_min || (cy as f64) > y_max
        {
            continue;
        }
        // Displacements from the stored float32 positions; zero at the run's first step.
        for t in (1..t_obs).rev() {
            feat[3 * t] -= feat[3 * (t - 1)];
            feat[3 * t + 1] -= feat[3 * (t - 1) + 1];
        }
        let s0 = run[0].0 as usize;
        feat[3 * s0] = 0.0;
        feat[3 * s0 + 1] = 0.0;
        sc.feats.extend_from_slice(&feat);
        sc.ctrs.push(cx);
        sc.ctrs.push(cy);
        sc.gt_preds.extend_from_slice(&gt);
        sc.has_preds.extend_from_slice(&has);
        sc.track_ids.push(tr.track_id.clone());
        sc.num_actors += 1;
    }
    if sc.num_actors == 0 {
        bail!("{}: the agent is outside the crop", seq.id);
    }

    // Lanes: float32 query bounds (orig is float32), then the agent-frame crop test.
    let radius = x_min.abs().max(x_max.abs()) + y_min.abs().max(y_max.abs());
    let r32 = radius as f32;
    let (ox, oy) = (frame.orig[0], frame.orig[1]);
    let cands = map.lanes_in_box(
        (ox - r32) as f64,
        (oy - r32) as f64,
        (ox + r32) as f64,
        (oy + r32) as f64,
    );
    let mut selected = Vec::new();
    let mut local = Vec::new();
    for li in cands {
        let c: Vec<[f64; 2]> = map.lanes[li]
            .centerline
            .iter()
            .map(|&p| frame.to_local(p))
            .collect();
        let (mut lx0, mut lx1, mut ly0, mut ly1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for p in &c {
            lx0 = lx0.min(p[0]);
            lx1 = lx1.max(p[0]);
            ly0 = ly0.min(p[1]);
            ly1 = ly1.max(p[1]);
        }
        if lx1 < x_min || lx0 > x_max || ly1 < y_min || ly0 > y_max {
            continue;
        }
        selected.push(li);
        local.push(c);
    }
    let (graph, _pairs) = build_lane_graph(map, &selected, &local, &cfg.graph);
    sc.graph = graph;
    if let Some(w) = no_lane_warning(&sc) {
        eprintln!("warning: {w}");
    }
    Ok(sc)
}

/// The warning for a scenario without a lane node in its crop, or None. Real sequences always
/// drive on mapped lanes, so an empty graph usually means the map of another city (or of
/// another frame) was loaded under this city's name; the model would still train on it.
pub fn no_lane_warning(sc: &Scenario) -> Option<String> {
    (sc.graph.num_nodes == 0).then(|| {
        format!(
            "{}: no lane node of the map of city {} within the crop around the agent \
             (is that city's map file the right one?)",
            sc.id, sc.city
        )
    })
}
