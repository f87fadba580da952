//! LaneConv over the lane graph's relations, and the CSR gather-sum it is built from (the
//! backward of a gather is the gather over the transposed CSR). Mirrors shaders/laneconv.wgsl.
//!
//! Design rule: work in row blocks that are a function of the node count only (each block's
//! output cache-resident), partial weight gradients added in block order, and only the rows
//! with senders multiplied: deterministic, and no FLOPs on empty rows.

use super::elementwise::{add_to_acc, dx_as_asked};
use super::matmul::strided_gemm_seq;
use super::tensor::{row_chunk, scratch, vec_written};
use super::{CpuBackend, CpuCsr, CpuRels};
use super::{Real, Tensor};
use crate::backend::tables::{LaneLayout, LaneTables, TableLayout};
use crate::backend::LaneConvOps;
use crate::backend::{DxInto, LaneConvGrads};
use rayon::prelude::*;

/// A CSR as the CPU backend's index tensors: (offsets, idx).
pub type CsrIdx = (std::sync::Arc<Vec<u32>>, std::sync::Arc<Vec<u32>>);

/// y[R, C]: y[r] = Σ_{j ∈ offsets[r]..offsets[r+1]} x[idx[j]], summed in CSR order; added into
/// `acc` if given.
pub fn csr_gather_sum<R: Real>(
    offsets: &[u32],
    idx: &[u32],
    rows: usize,
    x: &Tensor<R>,
    acc: Option<Tensor<R>>,
) -> Tensor<R> {
    let c = x.cols();
    assert_eq!(offsets.len(), rows + 1, "csr offsets");
    let mut y = vec![R::zero(); rows * c];
    y.par_chunks_mut(c * row_chunk(c).min(64))
        .enumerate()
        .for_each(|(blk, out)| {
            let r0 = blk * row_chunk(c).min(64);
            for (i, yr) in out.chunks_mut(c).enumerate() {
                let r = r0 + i;
                for &s in &idx[offsets[r] as usize..offsets[r + 1] as usize] {
                    let xr = &x.data[s as usize * c..(s as usize + 1) * c];
                    for (o, &v) in yr.iter_mut().zip(xr) {
                        *o = *o + v;
                    }
                }
            }
        });
    let mut shape = x.shape.clone();
    shape[0] = rows;
    add_to_acc(acc, Tensor::new(y, &shape))
}

/// out = Σ of the rows `senders` (non-empty, summed in list order as the reference's
/// index_add_ does) of the row-major x with rows of out.len() values.
fn sum_senders<R: Real>(out: &mut [R], x: &[R], senders: &[u32]) {
    let c = out.len();
    let row = |s: u32| &x[s as usize * c..(s as usize + 1) * c];
    out.copy_from_slice(row(senders[0]));
    for &s in &senders[1..] {
        for (o, &v) in out.iter_mut().zip(row(s)) {
            *o = *o + v;
        }
    }
}

/// Rows per LaneConv block: about an eighth of the nodes (one block per task, enough tasks to
/// balance the threads), at most 1,024 (a block's gathered rows and products are a task's
/// cache-resident scratch). A function of M only, so the results do not depend on the thread
/// count.
fn lc_rows(m: usize) -> usize {
    m.div_ceil(8).clamp(128, 1024)
}

/// y[M, O] = x·W₀ᵀ + Σ_r (A_r x)·W_rᵀ, per block of rows (one block per task, the block's y
/// cache-resident): y_b = x_b·W₀ᵀ, then y_b += (A_r x)_b·W_rᵀ relation by relation. That is the
/// reference's order of accumulation (ctr first, then each relation added in turn), which keeps
/// our f32 rounding close to its own; a single stacked GEMM over all relations is no faster
/// here and rounds differently enough to flip a few ReLU masks downstream.
/// `ws` = [W_ctr, W_rel…] (each [O, C]), `rels` the CSRs (receiver rows, senders) of `ws[1..]`.
pub fn lane_conv_forward<R: Real>(x: &Tensor<R>, ws: &[&Tensor<R>], rels: &[CsrIdx]) -> Tensor<R> {
    assert_eq!(ws.len(), rels.len() + 1, "lane_conv: weights vs relations");
    let (m, c) = (x.rows(), x.cols());
    let o = ws[0].shape[0];
    let rows = lc_rows(m);
    // Every row block starts with the centre GEMM (beta = 0), which writes all of its rows.
    let y = vec_written(m * o, |y| {
        y.par_chunks_mut(rows * o).enumerate().for_each(|(b, yb)| {
            let (r0, r1) = (b * rows, (b * rows + rows).min(m));
            let n = r1 - r0;
            let xb = &x.data[r0 * c..r1 * c];
            strided_gemm_seq(
                n,
                c,
                o,
                R::one(),
                xb,
                c as isize,
                1,
                &ws[0].data,
                1,
                c as isize,
                R::zero(),
                yb,
                o as isize,
                1,
            );
            // Scratch rows: the gather writes row j of g before the GEMM reads it, and the GEMM
            // (beta = 0) writes the rows of p that the add-back reads.
            let mut g = scratch(n * c);
            let mut p = scratch(n * o);
            let mut act = Vec::with_capacity(n);
            for ((off, idx), w) in rels.iter().zip(&ws[1..]) {
                // Only receivers with at least one sender get a product (at the larger dilations
                // many nodes have none): gather those rows compactly, multiply, add them back.
                act.clear();
                act.extend((r0..r1).filter(|&i| off[i + 1] > off[i]));
                if act.is_empty() {
                    continue;
                }
                let k = act.len();
                for (&i, out) in act.iter().zip(g.chunks_mut(c)) {
                    sum_senders(out, &x.data, &idx[off[i] as usize..off[i + 1] as usize]);
                }
                strided_gemm_seq(
                    k,
                    c,
                    o,
                    R::one(),
                    &g,
                    c as isize,
                    1,
                    &w.data,
                    1,
                    c as isize,
                    R::zero(),
                    &mut p,
                    o as isize,
                    1,
                );
                for (&i, pr) in act.iter().zip(p.chunks(o)) {
                    for (yv, &v) in yb[(i - r0) * o..(i - r0 + 1) * o].iter_mut().zip(pr) {
                        *yv = *yv + v;
                    }
                }
            }
        })
    });
    Tensor::new(y, &[m, o])
}

/// Backward of `lane_conv_forward`, on the rows that take part only (as the forward):
/// - dx = dy·W₀ + Σ_r (A_rᵀ dy)·W_r, which is `lane_conv_forward` itself on dy with the
///   transposed relations and the transposed weights;
/// - dW_r = Σ_i dy_iᵀ (A_r x)_i over the receivers i of relation r (dW₀ over every row): per row
///   block, the active rows of dy and of A_r x are gathered and multiplied, and the block
///   partials are added in block order (the blocks are a function of M only), so the sum is
///   the same for any thread count.
///
/// About a quarter of the rows of the dilated relations have no sender; the stacked form
/// (every row, K = R·C) spent a quarter of its FLOPs on them.
pub fn lane_conv_backward<R: Real>(
    x: &Tensor<R>,
    ws: &[&Tensor<R>],
    rels: &[CsrIdx],
    rels_t: &[CsrIdx],
    dy: &Tensor<R>,
    into: DxInto<Tensor<R>>,
) -> LaneConvGrads<Tensor<R>> {
    let (m, c) = (x.rows(), x.cols());
    let (o, nr) = (ws[0].shape[0], ws.len());
    assert_eq!(
        dy.len(),
        m * o,
        "lane_conv_backward: dy shape {:?}",
        dy.shape
    );
    let dx = dx_as_asked(into, || {
        let wt: Vec<Tensor<R>> = ws.iter().map(|w| transpose(w)).collect();
        let wr: Vec<&Tensor<R>> = wt.iter().collect();
        // [M, C], the shape of x.
        lane_conv_forward(dy, &wr, rels_t)
    });
    let rows = lc_rows(m);
    let nblk = m.div_ceil(rows);
    // parts[block][r] = dW_r partial [O, C] of the block.
    let parts = vec_written(nblk * nr * o * c, |parts| {
        parts
            .par_chunks_mut(nr * o * c)
            .enumerate()
            .for_each(|(b, part)| {
                let (r0, r1) = (b * rows, (b * rows + rows).min(m));
                let n = r1 - r0;
                // Relation 0 (the centre): every row of the block.
                strided_gemm_seq(
                    o,
                    n,
                    c,
                    R::one(),
                    &dy.data[r0 * o..],
                    1,
                    o as isize,
                    &x.data[r0 * c..],
                    c as isize,
                    1,
                    R::zero(),
                    &mut part[..o * c],
                    c as isize,
                    1,
                );
                let mut g = scratch(n * c);
                let mut d = scratch(n * o);
                let mut act = Vec::with_capacity(n);
                for ((off, idx), pr) in rels.iter().zip(part[o * c..].chunks_mut(o * c)) {
                    act.clear();
                    act.extend((r0..r1).filter(|&i| off[i + 1] > off[i]));
                    if act.is_empty() {
                        pr.iter_mut().for_each(|v| *v = R::zero());
                        continue;
                    }
                    let k = act.len();
                    for ((&i, gr), dr) in act.iter().zip(g.chunks_mut(c)).zip(d.chunks_mut(o)) {
                        sum_senders(gr, &x.data, &idx[off[i] as usize..off[i + 1] as usize]);
                        dr.copy_from_slice(&dy.data[i * o..(i + 1) * o]);
                    }
                    // pr[O, C] = d[k, O]ᵀ · g[k, C]
                    strided_gemm_seq(
                        o,
                        k,
                        c,
                        R::one(),
                        &d,
                        1,
                        o as isize,
                        &g,
                        c as isize,
                        1,
                        R::zero(),
                        pr,
                        c as isize,
                        1,
                    );
                }
            })
    });
    let dws = (0..nr)
        .map(|r| {
            // (0 + the first partial is exact; with no rows at all dW is zero.)
            let mut dw = vec![R::zero(); o * c];
            for p in parts.chunks(nr * o * c) {
                for (a, &v) in dw.iter_mut().zip(&p[r * o * c..(r + 1) * o * c]) {
                    *a = *a + v;
                }
            }
            Tensor::new(dw, &ws[r].shape)
        })
        .collect();
    LaneConvGrads { dx, dws }
}

/// wᵀ of a row-major [O, C] matrix.
fn transpose<R: Real>(w: &Tensor<R>) -> Tensor<R> {
    let (o, c) = (w.shape[0], w.shape[1]);
    let mut t = Vec::with_capacity(o * c);
    for j in 0..c {
        t.extend((0..o).map(|i| w.data[i * c + j]));
    }
    Tensor::new(t, &[c, o])
}

impl<R: Real> LaneConvOps for CpuBackend<R> {
    fn csr_gather_sum(
        &mut self,
        offsets: &Self::I,
        idx: &Self::I,
        rows: usize,
        x: &Tensor<R>,
        acc: Option<Tensor<R>>,
    ) -> Tensor<R> {
        csr_gather_sum(offsets, idx, rows, x, acc)
    }
    fn table_layout(&self) -> TableLayout {
        TableLayout {
            lanes: LaneLayout::Csr,
            f64_values: std::mem::size_of::<R>() > 4,
        }
    }
    /// The per-relation CSRs and their transposes, as the batch's upload holds them.
    fn lane_relations_from(&mut self, tables: &LaneTables, views: &[Self::I]) -> CpuRels {
        assert!(
            matches!(tables, LaneTables::Csr) && views.len().is_multiple_of(4),
            "CPU LaneConv: relation tables built for another backend's layout"
        );
        let csrs: Vec<CpuCsr> = views
            .chunks(2)
            .map(|p| (p[0].clone(), p[1].clone()))
            .collect();
        let (fwd, bwd) = csrs.split_at(csrs.len() / 2);
        CpuRels {
            fwd: fwd.to_vec(),
            bwd: bwd.to_vec(),
        }
    }
    fn lane_conv_forward(&mut self, x: &Tensor<R>, ws: &[&Tensor<R>], rels: &CpuRels) -> Tensor<R> {
        lane_conv_forward(x, ws, &rels.fwd)
    }
    fn lane_conv_backward(
        &mut self,
        x: &Tensor<R>,
        ws: &[&Tensor<R>],
        rels: &CpuRels,
        dy: &Tensor<R>,
        dx: DxInto<Tensor<R>>,
    ) -> LaneConvGrads<Tensor<R>> {
        lane_conv_backward(x, ws, &rels.fwd, &rels.bwd, dy, dx)
    }
}
