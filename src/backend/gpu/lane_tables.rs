//! The GPU's LaneConv tables of a batch, built on the host by a pure function of the batch's
//! relations, the model's width and the adapter's layout inputs (binding limit, memory
//! budget): the data workers build them with the rest of the batch, and the training thread
//! only uploads them (`TensorOps::upload_batch`, one write) and takes views
//! (`LaneConvOps::lane_relations_from`). The layouts are described in laneconv.rs (`RelChunk`)
//! and shaders/laneconv.wgsl.

use super::lane_plan::{k_ranges, lane_plan};
use super::shader::GEMM_TM;
use crate::backend::Csr;
use crate::data::recycle::fit;

/// The stacked relations of a batch (the centre and every relation), in chunks of relations
/// so that the products Z and the weight-gradient partials fit one binding.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct StackedTables {
    pub rows: usize,
    pub channels: usize,
    /// Weights of the LaneConv: the centre plus one per relation.
    pub weights: usize,
    pub chunks: Vec<ChunkTables>,
}

/// One chunk of relations: sender-compacted (`compact` given) or dense.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ChunkTables {
    /// The weight index of each stacked relation j of the chunk (0 = the centre).
    pub ws: Vec<usize>,
    /// Rows of Z.
    pub rows: usize,
    /// Receiver rows u → rows of Z (offsets, indices), relation by relation in order.
    pub fwd: (Vec<u32>, Vec<u32>),
    /// Rows of Z → receivers u.
    pub bwd: (Vec<u32>, Vec<u32>),
    pub compact: Option<CompactTables>,
}

/// The tables of the sender-compacted layout.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct CompactTables {
    /// Source node of each row of Z (the senders of block 0, then of block 1, …).
    pub ridx: Vec<u32>,
    /// Per row tile of Z: (first row, end row of its block, weight offset j·C·C).
    pub tiles: Vec<u32>,
    /// K ranges of the weight gradient (each within one block): (begin, end) per range.
    pub kranges: Vec<u32>,
    /// The first K range of each block (g + 1 entries).
    pub kstart: Vec<u32>,
    /// Nodes v → the rows of v in Z (offsets, indices; dx gathers them).
    pub smap: (Vec<u32>, Vec<u32>),
}

impl StackedTables {
    /// The index lists, in the order `lane_relations_from` takes their views: per chunk the
    /// forward and backward CSRs, then (compacted) ridx, tiles, kranges, kstart and the
    /// sender map.
    pub fn lists(&self) -> Vec<&[u32]> {
        let mut out: Vec<&[u32]> = Vec::new();
        for ch in &self.chunks {
            out.extend([&ch.fwd.0, &ch.fwd.1, &ch.bwd.0, &ch.bwd.1].map(|v| v.as_slice()));
            if let Some(k) = &ch.compact {
                out.extend(
                    [
                        &k.ridx, &k.tiles, &k.kranges, &k.kstart, &k.smap.0, &k.smap.1,
                    ]
                    .map(|v| v.as_slice()),
                );
            }
        }
        out
    }

    /// Shrinks buffers far larger than these tables need (`data::recycle::trim`).
    pub fn trim(&mut self) {
        use crate::data::recycle::trim;
        for ch in &mut self.chunks {
            for v in [&mut ch.fwd.0, &mut ch.fwd.1, &mut ch.bwd.0, &mut ch.bwd.1] {
                trim(v);
            }
            if let Some(k) = &mut ch.compact {
                for v in [
                    &mut k.ridx,
                    &mut k.tiles,
                    &mut k.kranges,
                    &mut k.kstart,
                    &mut k.smap.0,
                    &mut k.smap.1,
                ] {
                    trim(v);
                }
            }
        }
    }
}

/// Row u of relation r ≥ 1 of `cs` (the relations' CSRs, or their transposes).
#[cfg(test)]
fn rel_row(r: usize, cs: &[Csr], u: usize) -> &[u32] {
    let c = &cs[r - 1];
    &c.idx[c.offsets[u] as usize..c.offsets[u + 1] as usize]
}

/// The tables of `rels` (receiver rows, senders) and their transposes `rels_t` over
/// `num_nodes` nodes, for LaneConvs `channels` wide, chunked by `lane_plan` for this binding
/// limit and memory budget.
#[cfg(test)]
pub fn stacked_tables(
    rels: &[Csr],
    rels_t: &[Csr],
    num_nodes: usize,
    channels: usize,
    max_binding: u64,
    budget: Option<u64>,
) -> StackedTables {
    let mut t = StackedTables::default();
    stacked_tables_into(
        &mut t,
        rels,
        rels_t,
        num_nodes,
        channels,
        max_binding,
        budget,
    );
    t
}

thread_local! {
    static SCRATCH: std::cell::RefCell<ChunkScratch> = std::cell::RefCell::default();
}

/// `stacked_tables` into `out`'s buffers (the same values; a chunk's lists reuse those of the
/// chunk at the same position).
pub fn stacked_tables_into(
    out: &mut StackedTables,
    rels: &[Csr],
    rels_t: &[Csr],
    num_nodes: usize,
    channels: usize,
    max_binding: u64,
    budget: Option<u64>,
) {
    let n = num_nodes;
    let c = channels.max(1);
    let nonempty: Vec<bool> = rels.iter().map(|r| !r.idx.is_empty()).collect();
    let plan = lane_plan(&nonempty, n, channels, max_binding, budget);
    let groups: Vec<&[usize]> = plan.kept.chunks(plan.per_chunk).collect();
    out.chunks.truncate(groups.len());
    out.chunks.resize_with(groups.len(), ChunkTables::default);
    SCRATCH.with(|sc| {
        let sc = &mut sc.borrow_mut();
        for (ch, ws) in out.chunks.iter_mut().zip(groups) {
            if plan.dense {
                dense_chunk(ch, ws, rels, rels_t, n);
            } else {
                compact_chunk(ch, ws, rels, rels_t, n, (c, plan.max_parts), sc);
            }
        }
    });
    out.rows = n;
    out.channels = channels;
    out.weights = rels.len() + 1;
}

/// Relation `r` of `cs` for stacked weight r (None: the centre, r = 0).
fn rel(cs: &[Csr], r: usize) -> Option<&Csr> {
    r.checked_sub(1).map(|i| &cs[i])
}

fn row(c: &Csr, u: usize) -> &[u32] {
    &c.idx[c.offsets[u] as usize..c.offsets[u + 1] as usize]
}

/// Clears `ch`'s lists, and its compacted ones (present or not as `compact` says).
fn reset_chunk(ch: &mut ChunkTables, ws: &[usize], compact: bool) {
    ch.ws.clear();
    ch.ws.extend_from_slice(ws);
    for v in [&mut ch.fwd.0, &mut ch.fwd.1, &mut ch.bwd.0, &mut ch.bwd.1] {
        v.clear();
    }
    if !compact {
        ch.compact = None;
    } else {
        let k = ch.compact.get_or_insert_with(Default::default);
        for v in [
            &mut k.ridx,
            &mut k.tiles,
            &mut k.kranges,
            &mut k.kstart,
            &mut k.smap.0,
            &mut k.smap.1,
        ] {
            v.clear();
        }
    }
}

/// Scratch of `compact_chunk`, kept per thread between batches.
#[derive(Default)]
struct ChunkScratch {
    /// pos[j·n + v]: the compact row of node v in block j (u32::MAX: not a sender).
    pos: Vec<u32>,
    /// Per node, the next free entry of its row while a table is filled relation by relation.
    cursor: Vec<u32>,
}

/// Fills the CSR (`offs`, `idx`) of `n` rows whose row u is the concatenation over the
/// passes j = 0..g of `pass(j, u)` (each a list of u32): the row lengths are counted first,
/// then each pass writes its part of every row, so every pass reads its inputs in order.
fn fill_by_passes(
    offs: &mut Vec<u32>,
    idx: &mut Vec<u32>,
    cursor: &mut Vec<u32>,
    n: usize,
    g: usize,
    len: impl Fn(usize, usize) -> u32,
    mut write: impl FnMut(usize, &mut Put),
) {
    fit(offs, n + 1);
    offs.resize(n + 1, 0);
    for j in 0..g {
        for u in 0..n {
            offs[u + 1] += len(j, u);
        }
    }
    for u in 0..n {
        offs[u + 1] += offs[u];
    }
    cursor.clear();
    cursor.extend_from_slice(&offs[..n]);
    fit(idx, offs[n] as usize);
    idx.resize(offs[n] as usize, 0);
    let mut put = Put { idx, cursor };
    for j in 0..g {
        write(j, &mut put);
    }
}

/// Appends to the rows of a CSR being filled by `fill_by_passes`.
struct Put<'a> {
    idx: &'a mut [u32],
    cursor: &'a mut [u32],
}

impl Put<'_> {
    /// Appends `x` to row `u`.
    #[inline]
    fn put(&mut self, u: usize, x: u32) {
        let c = &mut self.cursor[u];
        self.idx[*c as usize] = x;
        *c += 1;
    }
}

/// The sender-compacted layout of a chunk of relations for c channels, with at most
/// `max_parts` weight-gradient partials, into `ch`.
fn compact_chunk(
    ch: &mut ChunkTables,
    ws: &[usize],
    rels: &[Csr],
    rels_t: &[Csr],
    n: usize,
    (c, max_parts): (usize, usize),
    sc: &mut ChunkScratch,
) {
    reset_chunk(ch, ws, true);
    let k = ch.compact.as_mut().expect("reset for the compacted layout");
    let g = ws.len();
    let fw: Vec<Option<&Csr>> = ws.iter().map(|&r| rel(rels, r)).collect();
    let bw: Vec<Option<&Csr>> = ws.iter().map(|&r| rel(rels_t, r)).collect();
    // Compact rows and the backward table, block by block: block j = the senders of relation
    // ws[j] (nodes with a receiver) in node order, and compact row (j, v) lists the receivers
    // of v. The senders are the transpose's non-empty rows, so a block's receivers are that
    // transpose's index list as it stands (one copy).
    let pos = &mut sc.pos;
    fit(pos, n * g);
    pos.resize(n * g, u32::MAX);
    let mut starts = Vec::with_capacity(g + 1);
    let (bo, bi) = (&mut ch.bwd.0, &mut ch.bwd.1);
    // Rows: every node for the centre, the non-empty rows of each relation's transpose.
    let rows: usize = bw
        .iter()
        .map(|t| t.map_or(n, |t| t.offsets.windows(2).filter(|w| w[1] > w[0]).count()))
        .sum();
    let nnz: usize = bw.iter().map(|t| t.map_or(n, |t| t.idx.len())).sum();
    fit(&mut k.ridx, rows);
    fit(bo, rows + 1);
    fit(bi, nnz);
    bo.push(0);
    for (j, t) in bw.iter().enumerate() {
        starts.push(k.ridx.len());
        let pj = &mut pos[j * n..(j + 1) * n];
        match t {
            None => {
                for (v, p) in pj.iter_mut().enumerate() {
                    *p = k.ridx.len() as u32;
                    k.ridx.push(v as u32);
                    bi.push(v as u32);
                    bo.push(bi.len() as u32);
                }
            }
            Some(t) => {
                let (o, base) = (&t.offsets, bi.len() as u32 - t.offsets[0]);
                for (v, p) in pj.iter_mut().enumerate() {
                    if o[v + 1] > o[v] {
                        *p = k.ridx.len() as u32;
                        k.ridx.push(v as u32);
                        bo.push(base + o[v + 1]);
                    }
                }
                bi.extend_from_slice(&t.idx[o[0] as usize..o[n] as usize]);
            }
        }
    }
    let rows = k.ridx.len();
    starts.push(rows);
    // Row tiles of the GEMM's tile height within each block.
    for j in 0..g {
        for t0 in (starts[j]..starts[j + 1]).step_by(GEMM_TM as usize) {
            k.tiles
                .extend([t0, starts[j + 1], j * c * c].map(|v| v as u32));
        }
    }
    // K ranges of dW, their partials within one binding (`k_ranges`).
    let blocks: Vec<usize> = (0..g).map(|j| starts[j + 1] - starts[j]).collect();
    let (kch, _) = k_ranges(&blocks, max_parts);
    k.kstart.push(0);
    for j in 0..g {
        for k0 in (starts[j]..starts[j + 1]).step_by(kch) {
            k.kranges
                .extend([k0 as u32, (k0 + kch).min(starts[j + 1]) as u32]);
        }
        k.kstart.push((k.kranges.len() / 2) as u32);
    }
    let pos = &sc.pos;
    // Forward: row u lists its senders' compact rows, relation by relation in order.
    fill_by_passes(
        &mut ch.fwd.0,
        &mut ch.fwd.1,
        &mut sc.cursor,
        n,
        g,
        |j, u| fw[j].map_or(1, |t| t.offsets[u + 1] - t.offsets[u]),
        |j, put| {
            let pj = &pos[j * n..(j + 1) * n];
            match fw[j] {
                None => (0..n).for_each(|u| put.put(u, pj[u])),
                Some(t) => {
                    for u in 0..n {
                        for &v in row(t, u) {
                            put.put(u, pj[v as usize]);
                        }
                    }
                }
            }
        },
    );
    // dx: node v gathers its compact rows, block by block.
    fill_by_passes(
        &mut k.smap.0,
        &mut k.smap.1,
        &mut sc.cursor,
        n,
        g,
        |j, v| (pos[j * n + v] != u32::MAX) as u32,
        |j, put| {
            for (v, &q) in pos[j * n..(j + 1) * n].iter().enumerate() {
                if q != u32::MAX {
                    put.put(v, q);
                }
            }
        },
    );
    ch.rows = rows;
}

/// The dense layout of a chunk of relations: Z row v·g + j, into `ch`.
fn dense_chunk(ch: &mut ChunkTables, ws: &[usize], rels: &[Csr], rels_t: &[Csr], n: usize) {
    reset_chunk(ch, ws, false);
    let gc = ws.len() as u32;
    let fw: Vec<Option<&Csr>> = ws.iter().map(|&r| rel(rels, r)).collect();
    let bw: Vec<Option<&Csr>> = ws.iter().map(|&r| rel(rels_t, r)).collect();
    // Forward: row u lists (v·gc + j) over the chunk's relations j, in order.
    let (fo, fi) = (&mut ch.fwd.0, &mut ch.fwd.1);
    fo.push(0);
    for u in 0..n {
        for (j, t) in fw.iter().enumerate() {
            match t {
                None => fi.push(u as u32 * gc + j as u32),
                Some(t) => fi.extend(row(t, u).iter().map(|&v| v * gc + j as u32)),
            }
        }
        fo.push(fi.len() as u32);
    }
    // Backward: row (v·gc + j) lists the receivers u of v in relation ws[j].
    let (bo, bi) = (&mut ch.bwd.0, &mut ch.bwd.1);
    bo.push(0);
    for v in 0..n {
        for t in &bw {
            match t {
                None => bi.push(v as u32),
                Some(t) => bi.extend_from_slice(row(t, v)),
            }
            bo.push(bi.len() as u32);
        }
    }
    ch.rows = n * ws.len();
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `nrel` relations over `n` nodes (a few random edges each, the last one empty), and
    /// their transposes.
    fn graph(n: usize, nrel: usize) -> (Vec<Csr>, Vec<Csr>) {
        let mut s = 12345u64;
        let mut next = |m: usize| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 33) % m as u64) as u32
        };
        let rels: Vec<Csr> = (0..nrel)
            .map(|r| {
                let e = if r + 1 == nrel { 0 } else { 2 * n };
                let (u, v): (Vec<u32>, Vec<u32>) = (0..e).map(|_| (next(n), next(n))).unzip();
                Csr::from_edges(n, &u, &v)
            })
            .collect();
        let rels_t = rels.iter().map(|c| c.transpose(n)).collect();
        (rels, rels_t)
    }

    fn row(c: &(Vec<u32>, Vec<u32>), u: usize) -> &[u32] {
        &c.1[c.0[u] as usize..c.0[u + 1] as usize]
    }

    /// Every chunk's forward rows list, relation by relation in order, the Z rows of exactly
    /// the senders the relations name; the backward, dx and tile tables agree with them.
    #[test]
    fn compacted_tables_reproduce_every_relation() {
        let (n, c) = (90, 64);
        let (rels, rels_t) = graph(n, 5);
        // One chunk, and chunks of two weights (a binding of 2.5 relations' products).
        for max_binding in [1 << 30, (n * c * 4 * 5 / 2) as u64] {
            let t = stacked_tables(&rels, &rels_t, n, c, max_binding, None);
            let ws: Vec<usize> = t.chunks.iter().flat_map(|ch| ch.ws.clone()).collect();
            assert_eq!(
                ws,
                (0..=rels.len()).collect::<Vec<_>>(),
                "every weight once"
            );
            assert_eq!(t.chunks.len() > 1, max_binding < 1 << 30);
            for ch in &t.chunks {
                let k = ch
                    .compact
                    .as_ref()
                    .expect("64 channels: the compacted layout");
                assert_eq!(k.ridx.len(), ch.rows);
                for u in 0..n {
                    let mut want = Vec::new();
                    for &r in &ch.ws {
                        if r == 0 {
                            want.push(u as u32);
                        } else {
                            want.extend_from_slice(rel_row(r, &rels, u));
                        }
                    }
                    let got: Vec<u32> = row(&ch.fwd, u)
                        .iter()
                        .map(|&q| k.ridx[q as usize])
                        .collect();
                    assert_eq!(got, want, "forward row {u} of chunk {:?}", ch.ws);
                    // dx: node u gathers only its own rows of Z.
                    assert!(row(&k.smap, u)
                        .iter()
                        .all(|&q| k.ridx[q as usize] == u as u32));
                }
                // Backward: each Z row lists the receivers whose forward rows name it.
                let mut recv = vec![Vec::new(); ch.rows];
                for u in 0..n {
                    for &q in row(&ch.fwd, u) {
                        recv[q as usize].push(u as u32);
                    }
                }
                for (q, r) in recv.iter_mut().enumerate() {
                    let mut b = row(&ch.bwd, q).to_vec();
                    b.sort_unstable();
                    r.sort_unstable();
                    assert_eq!(&b, r, "backward row {q}");
                }
                // Row tiles and K ranges cover the rows once, each inside one block.
                let tiles: usize = k
                    .tiles
                    .chunks(3)
                    .map(|w| (w[1] - w[0]).min(GEMM_TM) as usize)
                    .sum();
                assert_eq!(tiles, ch.rows);
                let kr: u32 = k.kranges.chunks(2).map(|w| w[1] - w[0]).sum();
                assert_eq!(kr as usize, ch.rows);
                assert_eq!(k.kstart.len(), ch.ws.len() + 1);
            }
        }
    }

    /// A narrow model's dense layout: row u lists v·g + j for the senders v of relation j,
    /// and drops the empty relation.
    #[test]
    fn dense_tables_reproduce_every_relation() {
        let (n, c) = (40, 8);
        let (rels, rels_t) = graph(n, 4);
        let t = stacked_tables(&rels, &rels_t, n, c, 1 << 30, None);
        let ch = &t.chunks[0];
        assert_eq!(ch.ws, vec![0, 1, 2, 3], "the empty relation 4 is dropped");
        assert!(ch.compact.is_none());
        let g = ch.ws.len() as u32;
        for u in 0..n {
            let mut want = Vec::new();
            for (j, &r) in ch.ws.iter().enumerate() {
                if r == 0 {
                    want.push(u as u32 * g);
                } else {
                    want.extend(rel_row(r, &rels, u).iter().map(|&v| v * g + j as u32));
                }
            }
            assert_eq!(row(&ch.fwd, u), &want[..], "forward row {u}");
        }
    }

    /// The compacted layout as first written (row by row, one node's blocks at a time): the
    /// oracle of the relation-by-relation build.
    fn reference_compact_chunk(
        ws: &[usize],
        rels: &[Csr],
        rels_t: &[Csr],
        n: usize,
        (c, max_parts): (usize, usize),
    ) -> ChunkTables {
        // Compact rows: block j = the senders of relation ws[j] (nodes with a receiver).
        let mut ridx: Vec<u32> = Vec::new();
        let mut starts = Vec::new();
        // pos[j][v]: compact row of node v in block j (u32::MAX: not a sender).
        let mut pos = vec![vec![u32::MAX; n]; ws.len()];
        for (j, &r) in ws.iter().enumerate() {
            starts.push(ridx.len());
            for (v, p) in pos[j].iter_mut().enumerate() {
                if r == 0 || !rel_row(r, rels_t, v).is_empty() {
                    *p = ridx.len() as u32;
                    ridx.push(v as u32);
                }
            }
        }
        let rows = ridx.len();
        starts.push(rows);
        // Row tiles of the GEMM's tile height within each block.
        let mut tiles = Vec::new();
        for j in 0..ws.len() {
            for t0 in (starts[j]..starts[j + 1]).step_by(GEMM_TM as usize) {
                tiles.extend([t0, starts[j + 1], j * c * c].map(|v| v as u32));
            }
        }
        // K ranges of dW, their partials within one binding (`k_ranges`).
        let blocks: Vec<usize> = (0..ws.len()).map(|j| starts[j + 1] - starts[j]).collect();
        let (kch, _) = k_ranges(&blocks, max_parts);
        let (mut kr, mut ks) = (Vec::new(), vec![0u32]);
        for j in 0..ws.len() {
            for k0 in (starts[j]..starts[j + 1]).step_by(kch) {
                kr.extend([k0 as u32, (k0 + kch).min(starts[j + 1]) as u32]);
            }
            ks.push((kr.len() / 2) as u32);
        }
        // Forward: row u lists its senders' compact rows, relation by relation in order.
        let (mut fo, mut fi) = (vec![0u32], Vec::new());
        for u in 0..n {
            for (j, &r) in ws.iter().enumerate() {
                if r == 0 {
                    fi.push(pos[j][u]);
                } else {
                    fi.extend(rel_row(r, rels, u).iter().map(|&v| pos[j][v as usize]));
                }
            }
            fo.push(fi.len() as u32);
        }
        // Backward: compact row (j, v) lists the receivers of v in relation ws[j].
        let (mut bo, mut bi) = (vec![0u32], Vec::new());
        for (j, &r) in ws.iter().enumerate() {
            for &v in &ridx[starts[j]..starts[j + 1]] {
                if r == 0 {
                    bi.push(v);
                } else {
                    bi.extend_from_slice(rel_row(r, rels_t, v as usize));
                }
                bo.push(bi.len() as u32);
            }
        }
        // dx: node v gathers its compact rows, block by block.
        let (mut so, mut si) = (vec![0u32], Vec::new());
        for v in 0..n {
            si.extend(pos.iter().map(|p| p[v]).filter(|&q| q != u32::MAX));
            so.push(si.len() as u32);
        }
        ChunkTables {
            ws: ws.to_vec(),
            rows,
            fwd: (fo, fi),
            bwd: (bo, bi),
            compact: Some(CompactTables {
                ridx,
                tiles,
                kranges: kr,
                kstart: ks,
                smap: (so, si),
            }),
        }
    }

    /// The tables equal the row-by-row build's, list for list, for graphs of several sizes
    /// and chunkings (the relations with empty rows and an empty relation included).
    #[test]
    fn compacted_tables_equal_the_row_by_row_build() {
        for (n, nrel, c) in [(90, 5, 64), (1, 3, 128), (300, 12, 128), (0, 2, 64)] {
            let (rels, rels_t) = graph(n, nrel);
            for max_binding in [1 << 30, (n.max(1) * c * 4 * 5 / 2) as u64] {
                let t = stacked_tables(&rels, &rels_t, n, c, max_binding, None);
                let plan = lane_plan(
                    &rels.iter().map(|r| !r.idx.is_empty()).collect::<Vec<_>>(),
                    n,
                    c,
                    max_binding,
                    None,
                );
                for ch in &t.chunks {
                    let want =
                        reference_compact_chunk(&ch.ws, &rels, &rels_t, n, (c, plan.max_parts));
                    assert_eq!(*ch, want, "chunk {:?} of {n} nodes", ch.ws);
                }
            }
        }
    }
}
