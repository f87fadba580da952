//! Batching: scenarios concatenated with index offsets, every graph relation as CSR (and its
//! transpose, so every backward is a gather too), Att pairs found by radius per scenario.

use super::recycle::{fit, Recycle};
use super::Scenario;
use crate::backend::Csr;
use crate::config::ModelConfig;

/// (target, context) pairs of one Att stage, sorted by target, with the CSRs the kernels need.
#[derive(Clone, Debug, Default)]
pub struct Pairs {
    pub tgt: Vec<u32>,
    pub ctx: Vec<u32>,
    /// [P, 2] target centre − context centre (m), subtracted in f64 so that each backend
    /// rounds the exact difference of the f32 centres once, to its own width (for f32 this is
    /// the f32 subtraction: f64 has more than 2·24 + 2 bits, so the double rounding is exact).
    pub dist: Vec<f64>,
    /// Row t lists the pair ids of target t (for the per-target sum).
    pub by_tgt: Csr,
    /// Row c lists the pair ids of context c (for the context gradient).
    pub by_ctx: Csr,
}

impl Pairs {
    pub fn len(&self) -> usize {
        self.tgt.len()
    }
    pub fn is_empty(&self) -> bool {
        self.tgt.is_empty()
    }
}

/// Find the Att pairs of a batch: per scenario, every (t, c) with ‖p_t − p_c‖ ≤ r.
/// `tgt_ctrs[i]`/`ctx_ctrs[i]` are the [n, 2] centres of scenario i.
/// With `quirk`, the index offsets advance only past scenarios that have a pair, as in the
/// reference implementation (see `ModelConfig::att_offset_quirk`).
pub fn find_pairs(tgt_ctrs: &[&[f32]], ctx_ctrs: &[&[f32]], radius: f32, quirk: bool) -> Pairs {
    let mut p = Pairs::default();
    fill_pairs(
        &mut p,
        tgt_ctrs,
        ctx_ctrs,
        radius,
        quirk,
        &mut Scratch::default(),
    );
    p
}

/// Scratch vectors of a batch build (kept per thread, so a warm build allocates none).
#[derive(Default)]
pub(crate) struct Scratch {
    fill: Vec<u32>,
    all_t: Vec<f32>,
    all_c: Vec<f32>,
    ids: Vec<u32>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// `find_pairs` into `p`'s buffers.
fn fill_pairs(
    p: &mut Pairs,
    tgt_ctrs: &[&[f32]],
    ctx_ctrs: &[&[f32]],
    radius: f32,
    quirk: bool,
    sc: &mut Scratch,
) {
    let (tgt, ctx, dist) = (&mut p.tgt, &mut p.ctx, &mut p.dist);
    let (mut ht, mut hc) = (0u32, 0u32);
    let (mut total_t, mut total_c) = (0usize, 0usize);
    let r2 = sqrt_le_bound(radius);
    // Grown by doubling: a count pass first (to size them by `recycle::fit`) was measured
    // and not kept: it cost ~9% of the pipeline's CPU time, and the whole-epoch peak did
    // not fall (docs/results.md, "Recycled batch pools sized by the pipeline").
    tgt.clear();
    ctx.clear();
    dist.clear();
    for (tc, cc) in tgt_ctrs.iter().zip(ctx_ctrs) {
        let (nt, nc) = (tc.len() / 2, cc.len() / 2);
        let before = tgt.len();
        for t in 0..nt {
            for c in 0..nc {
                let dx = tc[2 * t] - cc[2 * c];
                let dy = tc[2 * t + 1] - cc[2 * c + 1];
                // The reference compares sqrt(dx² + dy²) <= r in f32; `r2` decides the same.
                if dx * dx + dy * dy <= r2 {
                    tgt.push(ht + t as u32);
                    ctx.push(hc + c as u32);
                }
            }
        }
        if !quirk || tgt.len() > before {
            ht += nt as u32;
            hc += nc as u32;
        }
        total_t += nt;
        total_c += nc;
    }
    // Offsets are computed from the global centres so the quirk's shifted indices get the
    // offsets the reference computes for them.
    sc.all_t.clear();
    sc.all_t
        .extend(tgt_ctrs.iter().flat_map(|s| s.iter().copied()));
    sc.all_c.clear();
    sc.all_c
        .extend(ctx_ctrs.iter().flat_map(|s| s.iter().copied()));
    // Stable sort by target (only needed when the quirk reorders indices).
    if !tgt.is_sorted() {
        let mut order: Vec<usize> = (0..tgt.len()).collect();
        order.sort_by_key(|&i| tgt[i]);
        let (t0, c0) = (tgt.clone(), ctx.clone());
        tgt.clear();
        tgt.extend(order.iter().map(|&i| t0[i]));
        ctx.clear();
        ctx.extend(order.iter().map(|&i| c0[i]));
    }
    let (all_t, all_c) = (&sc.all_t, &sc.all_c);
    fit(dist, 2 * tgt.len());
    for (&t, &c) in tgt.iter().zip(ctx.iter()) {
        let (t, c) = (2 * t as usize, 2 * c as usize);
        dist.push(all_t[t] as f64 - all_c[c] as f64);
        dist.push(all_t[t + 1] as f64 - all_c[c + 1] as f64);
    }
    sc.ids.clear();
    sc.ids.extend(0..tgt.len() as u32);
    p.by_tgt
        .fill_from_edges(total_t, &p.tgt, &sc.ids, &mut sc.fill);
    p.by_ctx
        .fill_from_edges(total_c, &p.ctx, &sc.ids, &mut sc.fill);
}

/// The largest f32 `x` with `sqrt(x) <= r`: correctly rounded sqrt is monotone, so for every
/// squared distance `d2` (non-negative or NaN), `d2 <= bound` exactly when `sqrt(d2) <= r`,
/// without a square root per candidate pair.
pub fn sqrt_le_bound(r: f32) -> f32 {
    if r.is_nan() || r < 0.0 {
        return f32::NAN; // nothing passes (sqrt(0) = 0 > r, or NaN compares false)
    }
    if r == f32::INFINITY {
        return f32::INFINITY;
    }
    let mut x = (r as f64 * r as f64).min(f32::MAX as f64) as f32;
    while x > 0.0 && x.sqrt() > r {
        x = x.next_down();
    }
    while x < f32::MAX && x.next_up().sqrt() <= r {
        x = x.next_up();
    }
    x
}

/// Edge list of LaneConv relation `r` (pre0..pre{S−1}, suc0..suc{S−1}, left, right) of one
/// lane graph; None for a scale the graph lacks.
fn relation(g: &super::LaneGraph, r: usize, scales: usize) -> Option<&super::EdgeList> {
    match r {
        _ if r < scales => g.pre.get(r),
        _ if r < 2 * scales => g.suc.get(r - scales),
        _ if r == 2 * scales => Some(&g.left),
        _ => Some(&g.right),
    }
}

/// A batch of scenarios, host side.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    pub num_scenarios: usize,
    /// The scenarios' ids, in batch order (for messages about the batch).
    pub ids: Vec<String>,
    pub actor_counts: Vec<usize>,
    pub node_counts: Vec<usize>,
    /// [N, T_obs, 3]
    pub actor_feats: Vec<f32>,
    /// [N, 2]
    pub actor_ctrs: Vec<f32>,
    /// [M, 2]
    pub node_ctrs: Vec<f32>,
    /// [M, 2]
    pub node_feats: Vec<f32>,
    /// [M, 4] = (turn left, turn right, control, intersection): the A2M meta features.
    pub node_meta: Vec<f32>,
    /// LaneConv relations in parameter order: pre0..pre{S−1}, suc0..suc{S−1}, left, right.
    pub relations: Vec<Csr>,
    /// Their transposes (for the backward).
    pub relations_t: Vec<Csr>,
    pub a2m: Pairs,
    pub m2a: Pairs,
    pub a2a: Pairs,
    /// [N, T_pred, 2] world frame.
    pub gt: Vec<f32>,
    /// [N, T_pred]
    pub has: Vec<f32>,
    /// [N, 6] = rot (row-major) ++ orig of each actor's scenario.
    pub frames: Vec<f32>,
    /// Where the buffers go when the batch is dropped (set for batches built by
    /// `pipeline::prepare`; a clone or a `Batch::new` batch frees them).
    pub(crate) recycle: Recycle<Batch>,
}

impl Drop for Batch {
    /// Hands a pooled batch's buffers back to its pool (trimmed where a large batch grew
    /// them far beyond this one's needs); the pool frees them when it is full.
    fn drop(&mut self) {
        if let Some(pool) = self.recycle.take() {
            let mut shell = std::mem::take(self);
            shell.trim();
            pool.give(shell);
        }
    }
}

impl Batch {
    pub fn num_actors(&self) -> usize {
        self.actor_counts.iter().sum()
    }
    pub fn num_nodes(&self) -> usize {
        self.node_counts.iter().sum()
    }

    /// Concatenate scenarios (actors, nodes, edges with offsets) and find the Att pairs.
    pub fn new(scenarios: &[&Scenario], cfg: &ModelConfig) -> Batch {
        let mut b = Batch::default();
        b.fill(scenarios, cfg);
        b
    }

    /// `Batch::new` into this batch's buffers: every field is rebuilt (the result is the same
    /// bits as a new batch's), and a buffer already large enough is not reallocated.
    pub fn fill(&mut self, scenarios: &[&Scenario], cfg: &ModelConfig) {
        SCRATCH.with(|sc| self.fill_with(scenarios, cfg, &mut sc.borrow_mut()));
    }

    fn fill_with(&mut self, scenarios: &[&Scenario], cfg: &ModelConfig, sc: &mut Scratch) {
        let b = self;
        b.num_scenarios = scenarios.len();
        b.ids.truncate(scenarios.len());
        b.ids.resize(scenarios.len(), String::new());
        for (id, s) in b.ids.iter_mut().zip(scenarios) {
            id.clear();
            id.push_str(&s.id);
        }
        let s_count = cfg.num_scales;
        let nrel = 2 * s_count + 2;
        b.actor_counts.clear();
        b.node_counts.clear();
        // Sized up front: growing these by doubling would copy each several times.
        let (na, nm): (usize, usize) = scenarios.iter().fold((0, 0), |(a, m), s| {
            (a + s.num_actors, m + s.graph.num_nodes)
        });
        fit(&mut b.actor_feats, na * cfg.obs_steps * 3);
        fit(&mut b.actor_ctrs, 2 * na);
        fit(&mut b.node_ctrs, 2 * nm);
        fit(&mut b.node_feats, 2 * nm);
        fit(&mut b.node_meta, 4 * nm);
        fit(&mut b.gt, na * cfg.pred_steps * 2);
        fit(&mut b.has, na * cfg.pred_steps);
        fit(&mut b.frames, 6 * na);
        b.relations.truncate(nrel);
        b.relations.resize_with(nrel, Csr::default);
        for (r, csr) in b.relations.iter_mut().enumerate() {
            csr.rows = 0;
            let ne: usize = scenarios
                .iter()
                .map(|s| relation(&s.graph, r, s_count).map_or(0, |e| e.u.len()))
                .sum();
            fit(&mut csr.offsets, nm + 1);
            fit(&mut csr.idx, ne);
        }
        let mut node_off = 0u32;
        for s in scenarios {
            let n = s.num_actors;
            let g = &s.graph;
            b.actor_counts.push(n);
            b.node_counts.push(g.num_nodes);
            b.actor_feats.extend_from_slice(&s.feats);
            b.actor_ctrs.extend_from_slice(&s.ctrs);
            b.node_ctrs.extend_from_slice(&g.ctrs);
            b.node_feats.extend_from_slice(&g.feats);
            for i in 0..g.num_nodes {
                b.node_meta.extend_from_slice(&[
                    g.turn[2 * i],
                    g.turn[2 * i + 1],
                    g.control[i],
                    g.intersect[i],
                ]);
            }
            // Each scenario's rows in turn: the CSR of the concatenated, offset edge lists.
            for (r, csr) in b.relations.iter_mut().enumerate() {
                let (u, v) = relation(g, r, s_count).map_or((&[][..], &[][..]), |e| (&e.u, &e.v));
                csr.append_edges(g.num_nodes, u, v, node_off, &mut sc.fill);
            }
            node_off += g.num_nodes as u32;
            b.gt.extend_from_slice(&s.gt_preds);
            b.has.extend(s.has_preds.iter().map(|&h| h as f32));
            for _ in 0..n {
                b.frames.extend_from_slice(&s.rot);
                b.frames.extend_from_slice(&s.orig);
            }
        }
        let m = node_off as usize;
        b.relations_t.truncate(nrel);
        b.relations_t.resize_with(nrel, Csr::default);
        for (csr, t) in b.relations.iter_mut().zip(&mut b.relations_t) {
            // A batch of no scenarios: empty relations over no rows, as `from_edges` gives.
            if csr.offsets.is_empty() {
                csr.offsets.push(0);
            }
            csr.transpose_into(m, t, &mut sc.fill);
        }
        let actor_ctrs: Vec<&[f32]> = scenarios.iter().map(|s| s.ctrs.as_slice()).collect();
        let node_ctrs: Vec<&[f32]> = scenarios.iter().map(|s| s.graph.ctrs.as_slice()).collect();
        let q = cfg.att_offset_quirk;
        fill_pairs(&mut b.a2m, &node_ctrs, &actor_ctrs, cfg.a2m_radius, q, sc);
        fill_pairs(&mut b.m2a, &actor_ctrs, &node_ctrs, cfg.m2a_radius, q, sc);
        fill_pairs(&mut b.a2a, &actor_ctrs, &actor_ctrs, cfg.a2a_radius, q, sc);
    }

    /// Shrinks the buffers a batch far larger than this one grew (before it goes back to a
    /// pool), so that a pool's memory follows the typical batch, not the largest one met.
    fn trim(&mut self) {
        use super::recycle::trim;
        for v in [
            &mut self.actor_feats,
            &mut self.actor_ctrs,
            &mut self.node_ctrs,
            &mut self.node_feats,
            &mut self.node_meta,
            &mut self.gt,
            &mut self.has,
            &mut self.frames,
        ] {
            trim(v);
        }
        for p in [&mut self.a2m, &mut self.m2a, &mut self.a2a] {
            trim(&mut p.tgt);
            trim(&mut p.ctx);
            trim(&mut p.dist);
            for c in [&mut p.by_tgt, &mut p.by_ctx] {
                trim(&mut c.offsets);
                trim(&mut c.idx);
            }
        }
        for c in self.relations.iter_mut().chain(&mut self.relations_t) {
            trim(&mut c.offsets);
            trim(&mut c.idx);
        }
    }
}
