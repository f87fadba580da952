//! LaneConv (laneconv.wgsl + the grouped GEMM modes of matmul.wgsl) and the CSR gather-sum.
//!
//! y_u = x_u·W_0ᵀ + Σ_r Σ_{v ∈ r(u)} x_v·W_rᵀ, composed on the host from two kernels: Z, the
//! products of every sender with its relation's weight (one GEMM), then y as a CSR gather-sum
//! of Z; the backward is the same gather over the transposed CSR (no scatter, no atomics).
//!
//! Design rule: the relation tables are built once per batch on the host, by the data workers
//! (lane_tables.rs), and arrive as views of the batch's one upload (`lane_relations_from`),
//! in chunks of relations so Z and the weight-gradient partials fit one binding. Models of
//! C ≥ GEMM_TN channels use the sender-compacted layout (one Z row per sender of each
//! relation, grouped GEMMs over row tiles and K ranges); narrower models the dense layout (an
//! N × g·C product), since a grouped product would fill only C of the GEMM's tile columns.

use super::matmul::MatmulParams;
use super::matmul::GEMM_REDUCE_GROUPED;
use super::runtime::{GpuBackend, GpuIdx, GpuTensor};
use super::shader::{
    kernel, params, Kernel, GEMM_A_ROWS, GEMM_K_RANGES, GEMM_PARTIALS, GEMM_ROW_TILES, GEMM_TM,
};
use super::tensor::span_of;
use crate::backend::prelude::*;
use crate::backend::tables::{LaneLayout, LaneTables, TableLayout};
use crate::backend::{DxInto, LaneConvGrads};

params!(LaneconvParams for Laneconv {
    n: u32,
    c: u32,
    acc: u32,
});

const CSR_GATHER_SUM: Kernel = kernel!(Laneconv, csr_gather_sum, [
    x: 1 r, out: 3 rw, offsets: 4 r, idx: 5 r,
]);

pub(super) const KERNELS: &[&Kernel] = &[&CSR_GATHER_SUM];

/// The LaneConv relations of a batch in sender-compacted stacked form (see laneconv.wgsl): the
/// centre (the identity relation) and every relation, in chunks of relations so that
/// the products Z (at most N × chunk·C) and the weight-gradient partials fit one binding.
#[derive(Clone)]
pub struct GpuRels {
    rows: usize,
    channels: usize,
    /// Weights of the LaneConv: the centre plus one per relation.
    weights: usize,
    chunks: Vec<RelChunk>,
}

/// One chunk of relations, in one of two layouts of the products Z (rows of C):
/// - sender-compacted (C ≥ 64): block j (relation ws[j]) holds one row per sender of that
///   relation (the centre: every node), Σ_j |senders_j| rows in all;
/// - dense (C < 64): row v·g + j for every node v and relation j, as one N × g·C product. A
///   narrow model's grouped products would fill only C of the GEMM's 64 tile columns, which
///   costs more than the compaction saves.
#[derive(Clone)]
struct RelChunk {
    /// The weight index of each stacked relation j of the chunk (0 = the centre).
    ws: Vec<usize>,
    /// Rows of Z.
    rows: usize,
    /// Receiver rows u → rows of Z, relation by relation in order.
    fwd: (GpuIdx, GpuIdx),
    /// Rows of Z → receivers u.
    bwd: (GpuIdx, GpuIdx),
    /// The tables of the compacted layout (None: dense).
    compact: Option<Compact>,
}

#[derive(Clone)]
struct Compact {
    /// Source node of each row of Z (the senders of block 0, then of block 1, …).
    ridx: GpuIdx,
    /// Per row tile of Z: (first row, end row of its block, weight offset j·C·C).
    tiles: GpuIdx,
    n_tiles: usize,
    /// K ranges of the weight gradient (each within one block): (begin, end) per range, and the
    /// first range of each block (g + 1 entries).
    kranges: GpuIdx,
    n_kranges: usize,
    kstart: GpuIdx,
    /// Nodes v → the rows of v in Z (dx gathers them).
    smap: (GpuIdx, GpuIdx),
}

impl GpuRels {
    fn check(&self, rows: usize, channels: usize, weights: usize) {
        assert!(
            rows == self.rows
                && (channels == self.channels || rows == 0)
                && weights == self.weights,
            "lane_conv: relations prepared for {} nodes, {} channels, {} weights; called with \
             {rows}, {channels}, {weights}",
            self.rows,
            self.channels,
            self.weights
        );
    }
}

impl GpuBackend {
    /// out[rows, c] (+)= CSR gather-sum of x read as rows of c values (see laneconv.wgsl).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn gather_into(
        &mut self,
        offsets: &GpuIdx,
        idx: &GpuIdx,
        rows: usize,
        c: usize,
        x: &GpuTensor,
        out: &GpuTensor,
        acc: bool,
    ) {
        assert_eq!(offsets.len, rows + 1, "csr offsets");
        assert_eq!(out.len(), rows * c, "gather output");
        let p = LaneconvParams {
            n: (rows * c) as u32,
            c: c as u32,
            acc: acc as u32,
        };
        let args = [x.into(), out.into(), offsets.into(), idx.into()];
        self.ew(&CSR_GATHER_SUM, rows * c, &p, &args);
    }

    /// The LaneConv backward: dx (if `need_dx`, or added into `acc` when given) and a weight
    /// gradient per weight, written into `dests` (per weight, as `write_grads_into` gives
    /// them) where a chunk's destinations are one span.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn lane_conv_bwd(
        &mut self,
        x: &GpuTensor,
        ws: &[&GpuTensor],
        rels: &GpuRels,
        dy: &GpuTensor,
        need_dx: bool,
        acc: Option<GpuTensor>,
        dests: &[Option<GpuTensor>],
    ) -> (Option<GpuTensor>, Vec<GpuTensor>) {
        let acc = match acc {
            // Chunks add in turn (acc + c₀ + c₁ would round unlike acc + (c₀ + c₁)): sum the
            // chunks first, then add them to the gradient in place.
            Some(acc) if rels.chunks.len() > 1 => {
                let acc = self.grad_acc(acc, x);
                let (dx, dws) = self.lane_conv_bwd(x, ws, rels, dy, true, None, dests);
                self.add_acc(&acc, &dx.expect("dx asked"));
                return (Some(acc), dws);
            }
            acc => acc,
        };
        let add = acc.is_some();
        let dx = self.dx_target(x, need_dx, acc, "lane_conv dx");
        let (m, c) = (x.rows(), x.cols());
        let o = ws[0].shape[0];
        rels.check(m, o, ws.len());
        if m == 0 {
            return (dx, ws.iter().map(|w| self.zeroed(&w.shape)).collect());
        }
        let mut dws: Vec<Option<GpuTensor>> = vec![None; ws.len()];
        for (ci, ch) in rels.chunks.iter().enumerate() {
            let g = ch.ws.len();
            // dZ[q] = Σ of dy over the receivers of row q of Z (the transposed gather).
            let dz = self.alloc(&[ch.rows, o], "lane_conv stacked gradients");
            self.gather_into(&ch.bwd.0, &ch.bwd.1, ch.rows, o, dy, &dz, false);
            // The chunk's weights stacked [W…] (only dx needs them).
            let stacked = |be: &mut Self| {
                let wl: Vec<&GpuTensor> = ch.ws.iter().map(|&r| ws[r]).collect();
                be.stack_rows(&wl)
            };
            // The chunk's weight gradients: their span of the gradient arena when the
            // destinations lie side by side, else a fresh stacked tensor.
            let span = ch
                .ws
                .iter()
                .map(|&r| dests.get(r).cloned().flatten())
                .collect::<Option<Vec<GpuTensor>>>()
                .and_then(|d| span_of(&d.iter().collect::<Vec<_>>()));
            let dw = match span {
                Some(s) if s.len() == g * o * c => s.reshaped(&[g * o, c]),
                _ => self.alloc(&[g * o, c], "lane_conv stacked weight gradients"),
            };
            let Some(k) = &ch.compact else {
                // Dense: dx = dZ · [W…] (N × g·C by g·C × C), d[W…] = dZᵀ · x.
                if let Some(dx) = dx.as_ref() {
                    let w = stacked(self);
                    let go = g * o;
                    self.gemm(
                        (m, c, go),
                        &dz,
                        (go, 1),
                        &w,
                        (c, 1),
                        dx,
                        add || ci > 0,
                        None,
                    );
                }
                self.gemm((g * o, c, m), &dz, (1, g * o), x, (c, 1), &dw, false, None);
                for (&r, d) in ch.ws.iter().zip(self.split_rows(&dw, g)) {
                    dws[r] = Some(d);
                }
                continue;
            };
            if let Some(dx) = dx.as_ref() {
                // T[q] = dZ[q] · W_j, then dx[v] = Σ of T over v's rows, block order.
                let w = stacked(self);
                let t = self.alloc(&[ch.rows, c], "lane_conv compact dx terms");
                self.gemm_grouped(
                    (ch.rows, c, o),
                    &dz,
                    (o, 1),
                    &w,
                    (c, 1),
                    &t,
                    GEMM_ROW_TILES,
                    (&k.ridx, &k.tiles),
                    (k.n_tiles, 1),
                );
                self.gather_into(&k.smap.0, &k.smap.1, m, c, &t, dx, add || ci > 0);
            }
            // dW_j = Σ over block j's rows q of dZ[q]ᵀ · x[ridx[q]]: K ranges within blocks
            // (grid z), then each block sums its own ranges in order.
            let part = self.alloc(&[k.n_kranges, o, c], "lane_conv dW partials");
            self.gemm_grouped(
                (o, c, ch.rows),
                &dz,
                (1, o),
                x,
                (c, 1),
                &part,
                GEMM_PARTIALS | GEMM_K_RANGES,
                (&k.ridx, &k.kranges),
                (o.div_ceil(GEMM_TM as usize), k.n_kranges),
            );
            let p = MatmulParams {
                m: o as u32,
                n: c as u32,
                splits: g as u32,
                ..Default::default()
            };
            let args = [(&dw).into(), (&part).into(), (&k.kstart).into()];
            let grid = self.grid1(g * o * c);
            self.launch(&GEMM_REDUCE_GROUPED, &p, &args, grid);
            for (&r, d) in ch.ws.iter().zip(self.split_rows(&dw, g)) {
                dws[r] = Some(d);
            }
        }
        let dws = dws
            .into_iter()
            .zip(ws)
            .map(|(d, w)| d.unwrap_or_else(|| self.zeroed(&w.shape)))
            .collect();
        (dx, dws)
    }
}

impl LaneConvOps for GpuBackend {
    /// The CSR gather-sum of x's rows into `rows` rows, or added into `acc` when given.
    fn csr_gather_sum(
        &mut self,
        offsets: &GpuIdx,
        idx: &GpuIdx,
        rows: usize,
        x: &GpuTensor,
        acc: Option<GpuTensor>,
    ) -> GpuTensor {
        let add = acc.is_some();
        let out = match acc {
            Some(mut acc) => {
                self.make_unique(&mut acc);
                let n = rows * x.cols();
                assert_eq!(acc.len(), n, "csr_gather_sum_add: accumulator size");
                acc
            }
            None => {
                let mut shape = x.shape.clone();
                shape[0] = rows;
                self.alloc(&shape, "csr_gather_sum output")
            }
        };
        self.gather_into(offsets, idx, rows, x.cols(), x, &out, add);
        out
    }
    fn table_layout(&self) -> TableLayout {
        TableLayout {
            lanes: LaneLayout::Stacked {
                max_binding: self.max_binding(),
                budget: self.pool_stats().budget,
            },
            f64_values: false,
        }
    }
    /// Views of the batch's upload: the stacked chunks `lane_tables::stacked_tables` built.
    fn lane_relations_from(&mut self, tables: &LaneTables, views: &[GpuIdx]) -> GpuRels {
        let LaneTables::Stacked(t) = tables else {
            panic!("GPU LaneConv: relation tables built for another backend's layout")
        };
        let mut views = views.iter().cloned();
        let mut next = || views.next().expect("a view for every LaneConv table");
        let chunks = t
            .chunks
            .iter()
            .map(|ch| RelChunk {
                ws: ch.ws.clone(),
                rows: ch.rows,
                fwd: (next(), next()),
                bwd: (next(), next()),
                compact: ch.compact.as_ref().map(|k| Compact {
                    ridx: next(),
                    n_tiles: k.tiles.len() / 3,
                    tiles: next(),
                    n_kranges: k.kranges.len() / 2,
                    kranges: next(),
                    kstart: next(),
                    smap: (next(), next()),
                }),
            })
            .collect();
        GpuRels {
            rows: t.rows,
            channels: t.channels,
            weights: t.weights,
            chunks,
        }
    }
    fn lane_conv_forward(&mut self, x: &GpuTensor, ws: &[&GpuTensor], rels: &GpuRels) -> GpuTensor {
        let (m, c) = (x.rows(), x.cols());
        let o = ws[0].shape[0];
        rels.check(m, o, ws.len());
        assert!(
            o == c || m == 0,
            "lane_conv: {c} → {o} channels (square weights expected)"
        );
        let y = self.alloc(&[m, o], "lane_conv output");
        for (ci, ch) in rels.chunks.iter().enumerate() {
            let wl: Vec<&GpuTensor> = ch.ws.iter().map(|&r| ws[r]).collect();
            let w = self.stack_rows(&wl);
            let z = self.alloc(&[ch.rows, o], "lane_conv stacked products");
            match &ch.compact {
                // Z[q] = x[ridx[q]] · W_jᵀ for the rows q of block j: one grouped GEMM.
                Some(k) => self.gemm_grouped(
                    (ch.rows, o, c),
                    x,
                    (c, 1),
                    &w,
                    (1, c),
                    &z,
                    GEMM_ROW_TILES | GEMM_A_ROWS,
                    (&k.ridx, &k.tiles),
                    (k.n_tiles, 1),
                ),
                // Z = x · [W…]ᵀ, N × g·C.
                None => {
                    let g = ch.ws.len();
                    self.gemm((m, g * o, c), x, (c, 1), &w, (1, c), &z, false, None)
                }
            }
            self.gather_into(&ch.fwd.0, &ch.fwd.1, m, o, &z, &y, ci > 0);
        }
        y
    }
    fn lane_conv_backward(
        &mut self,
        x: &GpuTensor,
        ws: &[&GpuTensor],
        rels: &GpuRels,
        dy: &GpuTensor,
        dx: DxInto<GpuTensor>,
    ) -> LaneConvGrads<GpuTensor> {
        let (need_dx, acc) = dx.split();
        let dests = std::mem::take(&mut self.grad_dests);
        let (dx, mut dws) = self.lane_conv_bwd(x, ws, rels, dy, need_dx, acc, &dests);
        for (o, d) in dws.iter_mut().zip(dests) {
            if let Some(d) = d {
                self.place(o, d);
            }
        }
        LaneConvGrads { dx, dws }
    }
}
