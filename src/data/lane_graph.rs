//! The LaneGCN lane graph of one scenario: nodes, multi-scale predecessor/successor edges and
//! left/right node edges, computed exactly as the reference preprocessing does
//! (`../shared/fixtures/official_lanegcn/README.md`, quirks section).

use super::map_av1::{Lane, LaneMap, TurnDirection};
use super::{EdgeList, LaneGraph};
use sprs::CsMat;
use std::collections::HashMap;

/// Parameters of the lane graph.
#[derive(Clone, Debug)]
pub struct GraphConfig {
    /// Number of pre/suc scales (hops 1, 2, 4, … 2^(num_scales−1)); reference 6.
    pub num_scales: usize,
    /// Left/right node edges are kept iff the nearest candidate is closer than this (m).
    pub cross_dist: f32,
    /// … and the node vectors differ by less than this angle (rad). The reference applies
    /// π/4 here (its configured 90° value is never passed on).
    pub cross_angle: f32,
}

impl Default for GraphConfig {
    fn default() -> Self {
        GraphConfig {
            num_scales: 6,
            cross_dist: 6.0,
            cross_angle: std::f32::consts::FRAC_PI_4,
        }
    }
}

/// Lane-level relations between the selected lanes (indices into the selection).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LanePairs {
    /// `[i, j]`: lane j is a predecessor of lane i.
    pub pre: Vec<[u32; 2]>,
    /// `[i, j]`: lane j is a successor of lane i.
    pub suc: Vec<[u32; 2]>,
    /// `[i, j]`: lane j is the left neighbour of lane i.
    pub left: Vec<[u32; 2]>,
    /// `[i, j]`: lane j is the right neighbour of lane i.
    pub right: Vec<[u32; 2]>,
}

/// Builds the graph of the selected lanes. `selected[i]` indexes `map.lanes`; `local[i]` is
/// that lane's centerline in the agent frame (float64, as the reference keeps it).
pub fn build_lane_graph(
    map: &LaneMap,
    selected: &[usize],
    local: &[Vec<[f64; 2]>],
    cfg: &GraphConfig,
) -> (LaneGraph, LanePairs) {
    let lanes: Vec<&Lane> = selected.iter().map(|&i| &map.lanes[i]).collect();
    build_from_lanes(&lanes, local, cfg)
}

/// [`build_lane_graph`] on explicit lanes (their ids resolve the relations).
pub fn build_from_lanes(
    lanes: &[&Lane],
    local: &[Vec<[f64; 2]>],
    cfg: &GraphConfig,
) -> (LaneGraph, LanePairs) {
    assert_eq!(lanes.len(), local.len(), "one local centerline per lane");
    // Position of each selected lane id (first occurrence, as list.index would give).
    let mut pos: HashMap<i64, u32> = HashMap::with_capacity(lanes.len());
    for (i, l) in lanes.iter().enumerate() {
        pos.entry(l.id).or_insert(i as u32);
    }
    let mut g = LaneGraph::default();
    let mut first = Vec::with_capacity(lanes.len());
    let mut count = 0u32;
    for (i, (lane, c)) in lanes.iter().zip(local).enumerate() {
        first.push(count);
        let segs = c.len().saturating_sub(1);
        for k in 0..segs {
            let (a, b) = (c[k], c[k + 1]);
            g.ctrs.push(((a[0] + b[0]) / 2.0) as f32);
            g.ctrs.push(((a[1] + b[1]) / 2.0) as f32);
            g.feats.push((b[0] - a[0]) as f32);
            g.feats.push((b[1] - a[1]) as f32);
            let (tl, tr) = match lane.turn_direction {
                TurnDirection::Left => (1.0, 0.0),
                TurnDirection::Right => (0.0, 1.0),
                TurnDirection::None => (0.0, 0.0),
            };
            g.turn.push(tl);
            g.turn.push(tr);
            g.control
                .push(if lane.has_traffic_control { 1.0 } else { 0.0 });
            g.intersect
                .push(if lane.is_intersection { 1.0 } else { 0.0 });
            g.lane_idcs.push(i as u32);
        }
        count += segs as u32;
        g.lane_ids.push(lane.id);
    }
    g.num_nodes = count as usize;
    let range = |i: usize| -> (u32, u32) {
        let n = local[i].len().saturating_sub(1) as u32;
        (first[i], first[i] + n)
    };

    // Scale-0 edges and lane pairs, lane by lane: within-lane edges first, then cross-lane
    // ones in the tag order of the lane.
    let mut pre = EdgeList::default();
    let mut suc = EdgeList::default();
    let mut pairs = LanePairs::default();
    for (i, lane) in lanes.iter().enumerate() {
        let (s, e) = range(i);
        for k in s + 1..e {
            pre.push(k, k - 1);
        }
        for &p in &lane.predecessors {
            if let Some(&j) = pos.get(&p) {
                let (js, je) = range(j as usize);
                if e > s && je > js {
                    pre.push(s, je - 1);
                }
                pairs.pre.push([i as u32, j]);
            }
        }
        for k in s..e.saturating_sub(1) {
            suc.push(k, k + 1);
        }
        for &q in &lane.successors {
            if let Some(&j) = pos.get(&q) {
                let (js, je) = range(j as usize);
                if e > s && je > js {
                    suc.push(e - 1, js);
                }
                pairs.suc.push([i as u32, j]);
            }
        }
        if let Some(&j) = lane.l_neighbor_id.and_then(|n| pos.get(&n)) {
            pairs.left.push([i as u32, j]);
        }
        if let Some(&j) = lane.r_neighbor_id.and_then(|n| pos.get(&n)) {
            pairs.right.push([i as u32, j]);
        }
    }
    g.pre = dilate(&pre, g.num_nodes, cfg.num_scales);
    g.suc = dilate(&suc, g.num_nodes, cfg.num_scales);
    g.pre[0] = pre;
    g.suc[0] = suc;
    g.left = cross_edges(&g, &pairs.left, &pairs, cfg);
    g.right = cross_edges(&g, &pairs.right, &pairs, cfg);
    (g, pairs)
}

/// Sparse boolean adjacency (u, v) → CSR with value 1, duplicates merged.
fn adjacency(edges: &EdgeList, n: usize) -> CsMat<u32> {
    let mut e: Vec<(u32, u32)> = edges
        .u
        .iter()
        .copied()
        .zip(edges.v.iter().copied())
        .collect();
    e.sort_unstable();
    e.dedup();
    let mut indptr = vec![0usize; n + 1];
    for &(u, _) in &e {
        indptr[u as usize + 1] += 1;
    }
    for i in 0..n {
        indptr[i + 1] += indptr[i];
    }
    let indices: Vec<usize> = e.iter().map(|&(_, v)| v as usize).collect();
    let data = vec![1u32; e.len()];
    CsMat::new((n, n), indptr, indices, data)
}

fn to_edges(m: &CsMat<u32>) -> EdgeList {
    let mut out = EdgeList::default();
    let mut vs: Vec<u32> = Vec::new();
    for (u, row) in m.outer_iterator().enumerate() {
        vs.clear();
        vs.extend(row.iter().filter(|(_, &x)| x != 0).map(|(v, _)| v as u32));
        vs.sort_unstable();
        for &v in &vs {
            out.push(u as u32, v);
        }
    }
    out
}

/// Multi-scale edges: entry k holds the nonzeros of the boolean power A^(2^k) of the scale-0
/// adjacency A (repeated squaring: paths of exactly 2^k hops). Entry 0 is A itself (sorted,
/// de-duplicated); callers may replace it by the original list order.
pub fn dilate(edges: &EdgeList, num_nodes: usize, num_scales: usize) -> Vec<EdgeList> {
    let mut out = Vec::with_capacity(num_scales);
    if num_scales == 0 {
        return out;
    }
    if num_nodes == 0 || edges.is_empty() {
        out.resize(num_scales, EdgeList::default());
        return out;
    }
    let mut m = adjacency(edges, num_nodes);
    out.push(to_edges(&m));
    for _ in 1..num_scales {
        let mut sq: CsMat<u32> = &m * &m;
        // Boolean semiring: any path counts once (also keeps the counts from overflowing).
        sq.map_inplace(|&x| u32::from(x != 0));
        m = sq;
        out.push(to_edges(&m));
    }
    out
}

/// Left (or right) node edges: for node u of lane i, the candidates are the nodes of every
/// lane in C(i) = L ∪ pred(L) ∪ succ(L) for the neighbour pairs (i, L); the nearest candidate
/// (float32 distance of centres, first index on ties) is kept iff closer than `cross_dist` and
/// the node vectors differ by less than `cross_angle`.
fn cross_edges(g: &LaneGraph, side: &[[u32; 2]], pairs: &LanePairs, cfg: &GraphConfig) -> EdgeList {
    let num_lanes = g.lane_ids.len();
    let mut out = EdgeList::default();
    if side.is_empty() || g.num_nodes == 0 {
        return out;
    }
    let mut pre_of: Vec<Vec<u32>> = vec![Vec::new(); num_lanes];
    let mut suc_of: Vec<Vec<u32>> = vec![Vec::new(); num_lanes];
    for &[i, j] in &pairs.pre {
        pre_of[i as usize].push(j);
    }
    for &[i, j] in &pairs.suc {
        suc_of[i as usize].push(j);
    }
    let mut cand: Vec<Vec<u32>> = vec![Vec::new(); num_lanes];
    for &[i, l] in side {
        let c = &mut cand[i as usize];
        c.push(l);
        c.extend_from_slice(&pre_of[l as usize]);
        c.extend_from_slice(&suc_of[l as usize]);
    }
    // Node range of each lane (nodes are numbered lane by lane).
    let mut start = vec![0u32; num_lanes + 1];
    for &li in &g.lane_idcs {
        start[li as usize + 1] += 1;
    }
    for i in 0..num_lanes {
        start[i + 1] += start[i];
    }
    for c in cand.iter_mut() {
        c.sort_unstable();
        c.dedup();
    }
    let pi = std::f32::consts::PI;
    for u in 0..g.num_nodes {
        let c = &cand[g.lane_idcs[u] as usize];
        if c.is_empty() {
            continue;
        }
        let (ux, uy) = (g.ctrs[2 * u], g.ctrs[2 * u + 1]);
        let mut best: Option<(f32, usize)> = None;
        for &l in c {
            for v in start[l as usize] as usize..start[l as usize + 1] as usize {
                let dx = ux - g.ctrs[2 * v];
                let dy = uy - g.ctrs[2 * v + 1];
                let d = (dx * dx + dy * dy).sqrt();
                if best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, v));
                }
            }
        }
        let Some((d, v)) = best else { continue };
        if d >= cfg.cross_dist {
            continue;
        }
        let t1 = g.feats[2 * u + 1].atan2(g.feats[2 * u]);
        let t2 = g.feats[2 * v + 1].atan2(g.feats[2 * v]);
        let mut dt = (t1 - t2).abs();
        if dt > pi {
            dt = (dt - 2.0 * pi).abs();
        }
        if dt < cfg.cross_angle {
            out.push(u as u32, v as u32);
        }
    }
    out
}
