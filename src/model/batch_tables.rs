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
use crate::data::recycle::{fit, trim, Recycle};

/// The host-side tables of one batch, for the layout they were built for.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchTables {
    pub layout: TableLayout,
    /// The Att pairs' index lists, by position (`PairIdx` addresses them).
    pub(crate) pair_lists: Vec<Vec<u32>>,
    /// A2M, M2A and A2A: where their lists are in `pair_lists`.
    pub(super) pairs: [PairIdx; 3],
    /// The pair distances [P, 2] of A2M, M2A and A2A rounded to f32; None where the backend
    /// keeps f64 values (`TableLayout::f64_values`): the batch's own are uploaded.
    pub(crate) dist: Option<[Vec<f32>; 3]>,
    /// The LaneConv relations in the backend's form.
    pub(crate) lanes: LaneTables,
    /// Where the buffers go when the tables are dropped (set by `pipeline::prepare`).
    pub(crate) recycle: Recycle<BatchTables>,
}

impl Drop for BatchTables {
    /// Hands pooled tables' buffers back to their pool, trimmed like a batch's.
    fn drop(&mut self) {
        if let Some(pool) = self.recycle.take() {
            let mut shell = std::mem::replace(self, BatchTables::empty(self.layout));
            shell.pair_lists.iter_mut().for_each(trim);
            shell.dist.iter_mut().flatten().for_each(trim);
            shell.lanes.trim();
            pool.give(shell);
        }
    }
}

impl BatchTables {
    /// The tables of batch `b` for a model `cfg` on a backend of table layout `layout`.
    pub fn new(b: &Batch, cfg: &ModelConfig, layout: &TableLayout) -> Self {
        let mut t = BatchTables::empty(*layout);
        t.fill(b, cfg, layout);
        t
    }

    /// Tables holding nothing (no buffers), for `fill`.
    pub fn empty(layout: TableLayout) -> Self {
        BatchTables {
            layout,
            pair_lists: Vec::new(),
            pairs: Default::default(),
            dist: None,
            lanes: LaneTables::Csr,
            recycle: Recycle::default(),
        }
    }

    /// `BatchTables::new` into these tables' buffers: the same values, a buffer already large
    /// enough not reallocated.
    pub fn fill(&mut self, b: &Batch, cfg: &ModelConfig, layout: &TableLayout) {
        self.layout = *layout;
        self.lanes.fill(
            &b.relations,
            &b.relations_t,
            b.num_nodes(),
            cfg.channels,
            &layout.lanes,
        );
        let mut q = IdxQueue {
            lists: &mut self.pair_lists,
            n: 0,
        };
        let mut pos = Vec::new();
        self.pairs = [&b.a2m, &b.m2a, &b.a2a].map(|p| queue_pairs(&mut q, p, &mut pos));
        let n = q.n;
        self.pair_lists.truncate(n);
        // The f32 rounding of the f64 differences, as `TensorOps::upload_f64` rounds them.
        if layout.f64_values {
            self.dist = None;
        } else {
            let d = self.dist.get_or_insert_with(Default::default);
            for (v, p) in d.iter_mut().zip([&b.a2m, &b.m2a, &b.a2a]) {
                fit(v, p.dist.len());
                v.extend(p.dist.iter().map(|&x| x as f32));
            }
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

/// Index lists queued for the batch's one upload, by position, into the lists of earlier
/// batches where there are some.
struct IdxQueue<'a> {
    lists: &'a mut Vec<Vec<u32>>,
    n: usize,
}

impl IdxQueue<'_> {
    /// The next position, its list emptied.
    fn slot(&mut self) -> usize {
        if self.n == self.lists.len() {
            self.lists.push(Vec::new());
        }
        self.lists[self.n].clear();
        self.n += 1;
        self.n - 1
    }
    fn at(&mut self, k: usize) -> &mut Vec<u32> {
        &mut self.lists[k]
    }
}

/// Queues the rows of `by` (a CSR over all targets or contexts) that hold at least one pair:
/// the selection CSR (row k → [id k]) at `sel`, its transpose over all `by.rows` at `sel_t`,
/// the CSR restricted to those rows at `restricted` (each an (offsets, idx) pair of
/// positions), and leaves each original row's position among them in `pos`. Returns the
/// number of those rows.
fn compact(
    q: &mut IdxQueue,
    by: &Csr,
    [sel, sel_t, restricted]: [(usize, usize); 3],
    pos: &mut Vec<u32>,
) -> usize {
    pos.clear();
    pos.resize(by.rows, u32::MAX);
    let active = q.at(sel.1);
    for (r, (p, w)) in pos.iter_mut().zip(by.offsets.windows(2)).enumerate() {
        if w[1] > w[0] {
            *p = active.len() as u32;
            active.push(r as u32);
        }
    }
    let na = active.len();
    q.at(sel.0).extend(0..=na as u32);
    // The transpose of the selection: row r holds k where r is the k-th active row.
    let offs = q.at(sel_t.0);
    offs.push(0);
    let mut k = 0u32;
    for &p in pos.iter() {
        k += (p != u32::MAX) as u32;
        offs.push(k);
    }
    q.at(sel_t.1).extend(0..na as u32);
    let (mut o, mut idx) = (
        std::mem::take(q.at(restricted.0)),
        std::mem::take(q.at(restricted.1)),
    );
    fit(&mut o, na + 1);
    o.push(0);
    fit(&mut idx, by.idx.len());
    for (p, w) in pos.iter().zip(by.offsets.windows(2)) {
        if *p != u32::MAX {
            idx.extend_from_slice(&by.idx[w[0] as usize..w[1] as usize]);
            o.push(idx.len() as u32);
        }
    }
    *q.at(restricted.0) = o;
    *q.at(restricted.1) = idx;
    na
}

/// The index lists of a pair set, by position in the queue: (tgt, ctx, the seven CSRs in
/// `DevPairs`'s order as (offsets, idx, rows)).
pub(super) type PairIdx = (usize, usize, [(usize, usize, usize); 7]);

fn queue_pairs(q: &mut IdxQueue, p: &Pairs, pos: &mut Vec<u32>) -> PairIdx {
    let n = p.len();
    let (kt, kc) = (q.slot(), q.slot());
    // sel_tgt, sel_tgt_t, sel_ctx, sel_ctx_t, by_tgt, by_ctx, gather: (offsets, idx).
    let c: [(usize, usize); 7] = std::array::from_fn(|_| (q.slot(), q.slot()));
    let nt = compact(q, &p.by_tgt, [c[0], c[1], c[4]], pos);
    let mut tgt = std::mem::take(q.at(kt));
    fit(&mut tgt, n);
    tgt.extend(p.tgt.iter().map(|&t| pos[t as usize]));
    let nc = compact(q, &p.by_ctx, [c[2], c[3], c[5]], pos);
    fit(q.at(kc), n);
    q.at(kc).extend(p.ctx.iter().map(|&x| pos[x as usize]));
    fit(q.at(c[6].0), n + 1);
    q.at(c[6].0).extend(0..=n as u32);
    fit(q.at(c[6].1), n);
    q.at(c[6].1).extend_from_slice(&tgt);
    *q.at(kt) = tgt;
    let rows = [nt, p.by_tgt.rows, nc, p.by_ctx.rows, nt, nc, n];
    (kt, kc, std::array::from_fn(|i| (c[i].0, c[i].1, rows[i])))
}
