//! Scenarios: the preprocessed model inputs of one forecasting sequence, independent of the
//! source format (Argoverse 1, Argoverse 2, the synthetic world, a cache, a fixture).
//!
//! Everything here is in the layout of the reference implementation's preprocessed sample
//! (see `../shared/fixtures/official_lanegcn/README.md`): geometry in the agent frame, ground
//! truth in the world frame, actor 0 is the agent.

use std::fmt;

pub mod augment;
pub mod av1;
pub mod av2;
pub mod batch;
pub mod cache;
pub mod fixture;
pub mod fsutil;
pub mod lane_graph;
pub mod map_av1;
pub mod map_store;
pub mod npy;
pub mod pipeline;
pub mod preprocess;
pub mod record;
pub mod recycle;
pub mod source;
pub mod synthetic;
pub mod toy;

/// Directed edges of one relation: `u[i]` receives from `v[i]` (both local node indices).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EdgeList {
    pub u: Vec<u32>,
    pub v: Vec<u32>,
}

impl EdgeList {
    pub fn len(&self) -> usize {
        self.u.len()
    }
    pub fn is_empty(&self) -> bool {
        self.u.is_empty()
    }
    pub fn push(&mut self, u: u32, v: u32) {
        self.u.push(u);
        self.v.push(v);
    }
}

/// The lane graph of one scenario: `m` lane nodes (one per pair of consecutive centerline points).
#[derive(Clone, Debug, Default)]
pub struct LaneGraph {
    pub num_nodes: usize,
    /// [m, 2] node centres, agent frame (m).
    pub ctrs: Vec<f32>,
    /// [m, 2] node vectors (next waypoint − waypoint), agent frame.
    pub feats: Vec<f32>,
    /// [m, 2] one-hot [turn left, turn right].
    pub turn: Vec<f32>,
    /// [m] has_traffic_control of the node's lane.
    pub control: Vec<f32>,
    /// [m] is_intersection of the node's lane.
    pub intersect: Vec<f32>,
    /// [m] index of each node's lane (position in `lane_ids`).
    pub lane_idcs: Vec<u32>,
    /// Map lane ids in lane order.
    pub lane_ids: Vec<i64>,
    /// pre[k]: v is the 2^k-hop predecessor of u. `num_scales` entries.
    pub pre: Vec<EdgeList>,
    /// suc[k]: v is the 2^k-hop successor of u.
    pub suc: Vec<EdgeList>,
    pub left: EdgeList,
    pub right: EdgeList,
}

/// One preprocessed sequence, ready for batching.
#[derive(Clone, Debug, Default)]
pub struct Scenario {
    /// Human-readable source (file name or synthetic id), used in messages.
    pub id: String,
    pub city: String,
    pub num_actors: usize,
    /// Observed steps T_obs (20 for AV1, 50 for AV2).
    pub obs_steps: usize,
    /// Predicted steps T_pred (30 for AV1, 60 for AV2).
    pub pred_steps: usize,
    /// [n, T_obs, 3] per step (dx, dy, valid), agent frame.
    pub feats: Vec<f32>,
    /// [n, 2] actor position at the current step, agent frame.
    pub ctrs: Vec<f32>,
    /// Agent position at the current step, world frame: the agent frame's origin.
    pub orig: [f32; 2],
    /// Rotation angle (rad) of the agent frame.
    pub theta: f64,
    /// Row-major R = [[cos, −sin], [sin, cos]]: agent = R (world − orig).
    pub rot: [f32; 4],
    /// [n, T_pred, 2] future positions, world frame, zero where unobserved.
    pub gt_preds: Vec<f32>,
    /// [n, T_pred] 1 where gt_preds is observed.
    pub has_preds: Vec<u8>,
    /// Track ids of the actor rows (for predictions output); may be empty.
    pub track_ids: Vec<String>,
    pub graph: LaneGraph,
}

/// What was skipped while loading, and why.
#[derive(Clone, Debug, Default)]
pub struct SkipReport {
    /// Items tried.
    pub total: usize,
    /// (item, reason) of every skipped item.
    pub skipped: Vec<(String, String)>,
}

impl SkipReport {
    pub fn loaded(&self) -> usize {
        self.total - self.skipped.len()
    }
}

impl fmt::Display for SkipReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} of {} loaded, {} skipped",
            self.loaded(),
            self.total,
            self.skipped.len()
        )?;
        for (item, why) in self.skipped.iter().take(20) {
            write!(f, "\n  skipped {item}: {why}")?;
        }
        if self.skipped.len() > 20 {
            write!(f, "\n  … and {} more", self.skipped.len() - 20)?;
        }
        Ok(())
    }
}
