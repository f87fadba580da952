//! A batch's device tables in host form: everything `DevBatch` needs that depends only on the
//! batch, the model config and the backend's `TableLayout` (the Att pairs' compacted index
//! lists, the pair distances rounded to the backend's width, the LaneConv tables). The data
//! workers build them with the rest of the batch (`data::pipeline::prepare`), so the training
//! thread only uploads: the batch's features, ground truth and all of these in one write
//! (`DevBatch::upload_tables`).

use crate::backend::tables::{LaneTables, TableLayout};
use crate::backend::Csr;
use crate::config::ModelConfig;
use crate::data::batch::{Batch, Pairs};

/// The host-side tables of one batch, for the layout they were built for.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchTables {
    pub layout: TableLayout,
    /// The Att pairs' index lists, by position (`PairIdx` addresses them).
    pub(super) pair_lists: Vec<Vec<u32>>,
    /// A2M, M2A and A2A: where their lists are in `pair_lists`.
    pub(super) pairs: [PairIdx; 3],
    /// The pair distances [P, 2] of A2M, M2A and A2A rounded to f32; None where the backend
    /// keeps f64 values (`TableLayout::f64_values`): the batch's own are uploaded.
    pub(super) dist: Option<[Vec<f32>; 3]>,
    /// The LaneConv relations in the backend's form.
    pub(super) lanes: LaneTables,
}

impl BatchTables {
    /// The tables of batch `b` for a model `cfg` on a backend of table layout `layout`.
    pub fn new(b: &Batch, cfg: &ModelConfig, layout: &TableLayout) -> Self {
        let lanes = LaneTables::new(
            &b.relations,
            &b.relations_t,
            b.num_nodes(),
            cfg.channels,
            &layout.lanes,
        );
        let mut q = IdxQueue::default();
        let pairs = [&b.a2m, &b.m2a, &b.a2a].map(|p| queue_pairs(&mut q, p));
        // The f32 rounding of the f64 differences, as `TensorOps::upload_f64` rounds them.
        let dist = (!layout.f64_values)
            .then(|| [&b.a2m, &b.m2a, &b.a2a].map(|p| p.dist.iter().map(|&x| x as f32).collect()));
        BatchTables {
            layout: *layout,
            pair_lists: q.0,
            pairs,
            dist,
            lanes,
        }
    }

    /// The index lists of the batch's upload in order: the pairs' lists, then the LaneConv
    /// tables (`LaneTables::lists`). Returns them and the position of the first LaneConv one.
    pub(super) fn lists<'a>(&'a self, b: &'a Batch) -> (Vec<&'a [u32]>, usize) {
        let mut out: Vec<&[u32]> = self.pair_lists.iter().map(|v| v.as_slice()).collect();
        let first = out.len();
        out.extend(self.lanes.lists(&b.relations, &b.relations_t));
        (out, first)
    }
}

/// Index lists queued for the batch's one upload, by position.
#[derive(Default)]
struct IdxQueue(Vec<Vec<u32>>);

impl IdxQueue {
    fn push(&mut self, v: Vec<u32>) -> usize {
        self.0.push(v);
        self.0.len() - 1
    }
    fn csr(&mut self, c: Csr) -> (usize, usize, usize) {
        (self.push(c.offsets), self.push(c.idx), c.rows)
    }
}

/// The rows of `by` (a CSR over all targets or contexts) that hold at least one pair: their
/// ids, the selection CSR (row k → [id k]), its transpose over all `by.rows`, the CSR
/// restricted to those rows, and each original row's position among them.
fn compact(by: &Csr) -> (Csr, Csr, Csr, Vec<u32>) {
    let active: Vec<u32> = (0..by.rows as u32)
        .filter(|&r| by.offsets[r as usize + 1] > by.offsets[r as usize])
        .collect();
    let mut pos = vec![u32::MAX; by.rows];
    for (k, &r) in active.iter().enumerate() {
        pos[r as usize] = k as u32;
    }
    let sel = Csr {
        rows: active.len(),
        offsets: (0..=active.len() as u32).collect(),
        idx: active.clone(),
    };
    let sel_t = sel.transpose(by.rows);
    let mut offsets = vec![0u32];
    let mut idx = Vec::with_capacity(by.idx.len());
    for &r in &active {
        let r = r as usize;
        idx.extend_from_slice(&by.idx[by.offsets[r] as usize..by.offsets[r + 1] as usize]);
        offsets.push(idx.len() as u32);
    }
    let restricted = Csr {
        rows: active.len(),
        offsets,
        idx,
    };
    (sel, sel_t, restricted, pos)
}

/// The index lists of a pair set, by position in the queue: (tgt, ctx, the seven CSRs in
/// `DevPairs`'s order as (offsets, idx, rows)).
pub(super) type PairIdx = (usize, usize, [(usize, usize, usize); 7]);

fn queue_pairs(q: &mut IdxQueue, p: &Pairs) -> PairIdx {
    let n = p.len();
    let (sel_tgt, sel_tgt_t, by_tgt, tpos) = compact(&p.by_tgt);
    let (sel_ctx, sel_ctx_t, by_ctx, cpos) = compact(&p.by_ctx);
    let tgt: Vec<u32> = p.tgt.iter().map(|&t| tpos[t as usize]).collect();
    let ctx: Vec<u32> = p.ctx.iter().map(|&c| cpos[c as usize]).collect();
    let gather = Csr {
        rows: n,
        offsets: (0..=n as u32).collect(),
        idx: tgt.clone(),
    };
    (
        q.push(tgt),
        q.push(ctx),
        [
            q.csr(sel_tgt),
            q.csr(sel_tgt_t),
            q.csr(sel_ctx),
            q.csr(sel_ctx_t),
            q.csr(by_tgt),
            q.csr(by_ctx),
            q.csr(gather),
        ],
    )
}
