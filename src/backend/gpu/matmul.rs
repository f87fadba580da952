//! Matrix products (matmul.wgsl) and the linear layer built from them.
//!
//! C[M, N] (+)= A·B (+ bias) (then ReLU or a ReLU mask) with arbitrary strides and element
//! offsets (`Place`), so one kernel serves y = x·wᵀ, dx = dy·w and dw = dyᵀ·x, on whole
//! tensors or on column blocks of them in place (the Att's [d; q; z] weight, the header's
//! heads). Every output element is summed over k in ascending order by one
//! invocation (no atomics), so a repeated launch is bit-identical; split-K partials are added
//! in split order.
//!
//! Design rule (tuning.rs decides, matmul.wgsl has the kernels' own rule): thin products
//! (min(M, N) ≤ 32 except 16 < N ≤ 32 < M, or K ≤ 8) take the barrier-free `gemm_small`; the
//! rest the tiled kernel with a tile shape per shape family (64 × 32, 64 × 64, 128 × 64, and
//! 64 × 128 for the grouped products, each where the device grants its workgroup memory),
//! double-buffered with one barrier per k step, `gemm_vec4…` (16-byte loads and stores) when
//! both operands have a unit stride and N % 4 = 0, else its scalar twin `gemm…`; a long
//! reduction into few output tiles (K ≥ 2048, < 256 tiles) is split along K into partials
//! that `gemm_reduce` adds in split order. The grouped modes (row tiles / K ranges from a
//! table, rows through an index) serve the compacted LaneConv (see laneconv.rs). Column sums
//! (the bias gradient) are chunk partials, then a fixed workgroup tree over the chunks.

use super::cmd::Arg;
use super::gemm_tiles::{tiled_kernel, TILED};
use super::runtime::{GpuBackend, GpuIdx, GpuTensor};
use super::shader::{
    kernel, params, Kernel, GEMM_ACCUMULATE, GEMM_BIAS, GEMM_PARTIALS, GEMM_RELU, GEMM_RELU_MASK,
    GEMM_ROW_TILES, WG_ROW,
};
use super::tuning::{plan_gemm, plan_grouped, tile_fits, vec4_ok, GemmChoice, GemmKernel};
use crate::backend::prelude::*;
use crate::backend::{DxInto, LinearGrads};

params!(MatmulParams for Matmul {
    m: u32,
    n: u32,
    k: u32,
    rsa: u32,
    csa: u32,
    rsb: u32,
    csb: u32,
    flags: u32,
    kchunk: u32,
    splits: u32,
    aoff: u32,
    boff: u32,
    coff: u32,
    ldc: u32,
});

const GEMM_SMALL: Kernel = kernel!(Matmul, gemm_small, [A: 1 r, B: 2 r, C: 3 rw, bias: 4 r]);
const GEMM_REDUCE: Kernel = kernel!(Matmul, gemm_reduce, [C: 3 rw, bias: 4 r, part: 5 r]);
pub(super) const GEMM_REDUCE_GROUPED: Kernel =
    kernel!(Matmul, gemm_reduce_grouped, [C: 3 rw, part: 5 r, table: 7 r]);
const COL_SUMS_PARTIAL: Kernel = kernel!(Matmul, col_sums_partial, [A: 1 r, C: 3 rw]);
const COL_SUMS_REDUCE: Kernel = kernel!(Matmul, col_sums_reduce, [C: 3 rw, part: 5 r]);

pub(super) const KERNELS: &[&Kernel] = &[
    TILED[0].2,
    TILED[1].2,
    TILED[2].2,
    TILED[3].2,
    TILED[4].2,
    TILED[5].2,
    TILED[6].2,
    TILED[7].2,
    &GEMM_SMALL,
    &GEMM_REDUCE,
    &GEMM_REDUCE_GROUPED,
    &COL_SUMS_PARTIAL,
    &COL_SUMS_REDUCE,
];

/// Columns per workgroup of `col_sums_reduce` (matmul.wgsl `RED_COLS`).
const RED_COLS: usize = 8;

impl MatmulParams {
    /// The problem (m, n, k) with A's and B's strides.
    pub(super) fn product(
        (m, n, k): (usize, usize, usize),
        sa: (usize, usize),
        sb: (usize, usize),
    ) -> Self {
        MatmulParams {
            m: m as u32,
            n: n as u32,
            k: k as u32,
            rsa: sa.0 as u32,
            csa: sa.1 as u32,
            rsb: sb.0 as u32,
            csb: sb.1 as u32,
            ldc: n as u32,
            ..Default::default()
        }
    }
}

/// Where a product's operands and output lie past their views' starts: element offsets of
/// A, B and C, and C's row stride (`None`: N, a whole C). A product on a column block of a
/// matrix reads or writes it in place with these; binding offsets stay the views' own
/// (storage-offset aligned), the element offsets travel in the parameters.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Place {
    pub a: usize,
    pub b: usize,
    pub c: usize,
    pub ldc: Option<usize>,
}

/// A product's epilogue, in this order: accumulate into C, add the bias, then the fused
/// ReLU or the ReLU mask (C zeroed where `mask` [M, N] is ≤ 0; never with a bias).
#[derive(Clone, Copy, Default)]
pub(super) struct Epilogue<'a> {
    pub accumulate: bool,
    pub bias: Option<&'a GpuTensor>,
    pub relu: bool,
    pub mask: Option<&'a GpuTensor>,
}

/// The last element a strided (m, k) operand at `off` reads, plus one.
fn extent(off: usize, (r, c): (usize, usize), (rs, cs): (usize, usize)) -> usize {
    off + (r - 1) * rs + (c - 1) * cs + 1
}

impl GpuBackend {
    /// Which GEMM kernel products use (`Auto`: the shape and device decide, see tuning.rs);
    /// the others force one kernel, for benchmarks and tests.
    pub fn set_gemm_kernel(&mut self, k: GemmChoice) {
        self.tuning.gemm = k;
    }

    /// The limits the device was created with (which GEMM tile shapes it can run).
    pub fn limits(&self) -> &wgpu::Limits {
        &self.limits
    }

    /// Fold the grouped GEMM's row tiles into grid z past `dim` tiles instead of past the
    /// device's max_compute_workgroups_per_dimension: to test that path on small problems.
    /// `None` restores it.
    pub fn set_grid_y_limit(&mut self, dim: Option<usize>) {
        self.tuning.grid_y_limit = dim;
    }

    /// C[M, N] (+)= A·B (+ bias) with A(m, k) = a[m·sa.0 + k·sa.1], B(k, n) = b[k·sb.0 + n·sb.1].
    /// Long reductions with few output tiles (dw = dyᵀ·x over many rows) are split along K
    /// into partials reduced in split order: deterministic, and enough workgroups to fill a GPU.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn gemm(
        &mut self,
        mnk: (usize, usize, usize),
        a: &GpuTensor,
        sa: (usize, usize),
        b: &GpuTensor,
        sb: (usize, usize),
        c: &GpuTensor,
        accumulate: bool,
        bias: Option<&GpuTensor>,
    ) {
        let ep = Epilogue {
            accumulate,
            bias,
            ..Default::default()
        };
        self.gemm_ex(mnk, (a, sa), (b, sb), c, Place::default(), ep)
    }

    /// `gemm` with the operands and C placed inside their tensors (`Place`: a column block
    /// read or written in place) and the whole epilogue. Every element the product touches
    /// is checked to lie inside its tensor.
    pub(super) fn gemm_ex(
        &mut self,
        (m, n, k): (usize, usize, usize),
        (a, sa): (&GpuTensor, (usize, usize)),
        (b, sb): (&GpuTensor, (usize, usize)),
        c: &GpuTensor,
        at: Place,
        ep: Epilogue,
    ) {
        if m == 0 || n == 0 {
            return;
        }
        let ldc = at.ldc.unwrap_or(n);
        assert!(
            ldc >= n,
            "GPU gemm: C row stride {ldc} below its {n} columns"
        );
        assert!(
            extent(at.c, (m, n), (ldc, 1)) <= c.len(),
            "GPU gemm: a {m}×{n} output at {} (row stride {ldc}) passes C of shape {:?}",
            at.c,
            c.shape
        );
        if k > 0 {
            assert!(
                extent(at.a, (m, k), sa) <= a.len() && extent(at.b, (k, n), sb) <= b.len(),
                "GPU gemm: a {m}×{n}×{k} product reads past A {:?} or B {:?}",
                a.shape,
                b.shape
            );
        }
        assert!(
            ep.bias.is_none() || ep.mask.is_none(),
            "GPU gemm: a bias and a ReLU mask share one binding"
        );
        if let Some(mk) = ep.mask {
            assert_eq!(mk.len(), m * n, "GPU gemm: the ReLU mask is not [M, N]");
        }
        let (accumulate, bias) = (ep.accumulate, ep.bias.or(ep.mask));
        let choice = self.tuning.gemm;
        // Auto wants every load to be one 16-byte access; a forced Tiled also takes the
        // component path of unaligned strides (tested, not fast).
        let aligned = choice != GemmChoice::Tiled;
        let probe = |splits: usize| (a.len(), b.len(), splits * m * n);
        // Element offsets keep the 16-byte loads when they are multiples of 4; the vec4
        // epilogue needs C's offset and row stride to be (else the scalar kernel).
        let offs_ok = !aligned || (at.a.is_multiple_of(4) && at.b.is_multiple_of(4));
        let c_ok = at.c.is_multiple_of(4) && ldc.is_multiple_of(4);
        let v4 = vec4_ok((sa, sb), probe(1), n, aligned) && offs_ok && c_ok;
        let plan = plan_gemm(choice, (m, n, k), v4, &self.limits);
        // The partials buffer must take vec4s as well.
        let kernel = match plan.kernel {
            GemmKernel::Tiled { tile, vec4: true }
                if !vec4_ok((sa, sb), probe(plan.splits), n, aligned) || !v4 =>
            {
                GemmKernel::Tiled { tile, vec4: false }
            }
            kn => kn,
        };
        let splits = plan.splits;
        let flags = if ep.bias.is_some() { GEMM_BIAS } else { 0 }
            | if accumulate { GEMM_ACCUMULATE } else { 0 }
            | if ep.relu { GEMM_RELU } else { 0 }
            | if ep.mask.is_some() { GEMM_RELU_MASK } else { 0 };
        let p = |flags: u32| MatmulParams {
            flags,
            kchunk: plan.kchunk as u32,
            splits: splits as u32,
            aoff: at.a as u32,
            boff: at.b as u32,
            coff: at.c as u32,
            ldc: ldc as u32,
            ..MatmulParams::product((m, n, k), sa, sb)
        };
        let grid = match kernel {
            GemmKernel::Small => self.grid1(m.div_ceil(4) * n.div_ceil(4)),
            GemmKernel::Tiled { tile, .. } => {
                let (rm, rn) = tile.dims();
                let (tm, tn) = (m.div_ceil(rm as usize), n.div_ceil(rn as usize));
                let lim = self.grid_limit();
                assert!(
                    tm <= lim && tn <= lim,
                    "GPU backend: a {m}×{n} matrix product has more than {lim} row or column \
                     tiles"
                );
                [tn as u32, tm as u32, 1]
            }
        };
        let launch = |be: &mut Self, out: &GpuTensor, bias: Arg, p: &MatmulParams, grid| {
            let (a, b, out) = (a.into(), b.into(), out.into());
            match kernel {
                GemmKernel::Small => be.launch(&GEMM_SMALL, p, &[a, b, out, bias], grid),
                GemmKernel::Tiled { tile, vec4 } => {
                    let args = [a, b, out, bias, Arg::Unused, Arg::Unused];
                    be.launch(tiled_kernel(tile, vec4), p, &args, grid)
                }
            }
        };
        if splits == 1 {
            launch(self, c, bias.into(), &p(flags), grid);
        } else {
            let part = self.alloc(&[splits, m, n], "split-K partials");
            let grid_z = [grid[0], grid[1], splits as u32];
            launch(self, &part, Arg::Unused, &p(GEMM_PARTIALS), grid_z);
            let grid = self.grid1(m * n);
            let args = [c.into(), bias.into(), (&part).into()];
            self.launch(&GEMM_REDUCE, &p(flags), &args, grid);
        }
    }

    /// One launch of the tiled `gemm` in a grouped mode (GEMM_ROW_TILES, GEMM_A_ROWS,
    /// GEMM_K_RANGES): `table` holds its row tiles or K ranges, `ridx` the compact rows'
    /// source nodes; C[M, N] with (grid y, grid z) given by the table (row tiles of at most
    /// GEMM_TM rows). K ranges take grid y from the chosen tile's rows instead.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn gemm_grouped(
        &mut self,
        (m, n, k): (usize, usize, usize),
        a: &GpuTensor,
        sa: (usize, usize),
        b: &GpuTensor,
        sb: (usize, usize),
        c: &GpuTensor,
        flags: u32,
        (ridx, table): (&GpuIdx, &GpuIdx),
        grid_yz: (usize, usize),
    ) {
        let lim = self.grid_limit();
        // Row tiles may pass the grid limit: they fill grid y, then z (`splits` = their count).
        let (splits, grid_yz) = if flags & GEMM_ROW_TILES != 0 {
            let y = grid_yz.0.clamp(1, self.tuning.grid_y_limit.unwrap_or(lim));
            (grid_yz.0, (y, grid_yz.0.div_ceil(y)))
        } else {
            (1, grid_yz)
        };
        let p = MatmulParams {
            flags,
            kchunk: k.max(1) as u32,
            splits: splits as u32,
            ..MatmulParams::product((m, n, k), sa, sb)
        };
        assert!(
            grid_yz.0 <= lim && grid_yz.1 <= lim,
            "GPU backend: a grouped product of {m}×{n} has more than {lim} K ranges"
        );
        // Table-driven offsets (row tiles, block offsets, K ranges) need not be 4-aligned:
        // `gemm_vec4` reads those vectors by component.
        let lens = (a.len(), b.len(), c.len());
        let row_tiles = flags & GEMM_ROW_TILES != 0;
        let v4 = vec4_ok((sa, sb), lens, n, true);
        let (tile, v4) = plan_grouped(self.tuning.gemm, n, row_tiles, v4, &self.limits);
        assert!(
            tile_fits(tile, &self.limits),
            "GPU backend: the device grants less workgroup memory or fewer invocations than \
             the tiled GEMM needs ({} bytes, {})",
            tile.workgroup_bytes(),
            tile.invocations()
        );
        let (rm, rn) = tile.dims();
        let grid_y = if row_tiles {
            grid_yz.0
        } else {
            m.div_ceil(rm as usize)
        };
        let grid = [
            n.div_ceil(rn as usize) as u32,
            grid_y as u32,
            grid_yz.1 as u32,
        ];
        let args = [
            a.into(),
            b.into(),
            c.into(),
            Arg::Unused,
            ridx.into(),
            table.into(),
        ];
        self.launch(tiled_kernel(tile, v4), &p, &args, grid);
    }

    /// db[C] = column sums of dy[N, C]: chunk partials, then a sum over chunks in order.
    pub(super) fn col_sums(&mut self, dy: &GpuTensor, n: usize, c: usize) -> GpuTensor {
        let db = self.alloc(&[c], "bias gradient");
        let (part, chunks, p) = self.col_sum_partials(dy, n, c);
        if self.tuning.defer_reductions {
            // Stage 2 only feeds a parameter gradient: queued with the step's others.
            self.defer_reduce(&part, chunks, c, &db, None);
        } else {
            let args = [(&db).into(), (&part).into()];
            let rg = c.div_ceil(RED_COLS) as u32;
            self.launch(&COL_SUMS_REDUCE, &p, &args, [rg, 1, 1]);
        }
        db
    }

    /// Stage 1 of the column sums of dy[N, C]: partials [chunks, C] over fixed row chunks
    /// (the chunking every column sum shares, so sums of column blocks are bit-identical to
    /// one sum of all columns), with the chunk count and the parameters stage 2 takes.
    fn col_sum_partials(
        &mut self,
        dy: &GpuTensor,
        n: usize,
        c: usize,
    ) -> (GpuTensor, usize, MatmulParams) {
        let rpc = n.div_ceil(1024).max(64);
        let chunks = n.div_ceil(rpc);
        let part = self.partials(chunks.max(1), c, "column-sum partials");
        let p = MatmulParams {
            m: n as u32,
            n: c as u32,
            kchunk: rpc as u32,
            splits: chunks as u32,
            ..Default::default()
        };
        let grid = [c.div_ceil(WG_ROW as usize) as u32, chunks as u32, 1];
        self.launch(&COL_SUMS_PARTIAL, &p, &[dy.into(), (&part).into()], grid);
        (part, chunks, p)
    }

    /// The linear backward: dx (if `need_dx`, or added into `acc` when given), dw and db.
    pub(super) fn linear_bwd(
        &mut self,
        x: &GpuTensor,
        w: &GpuTensor,
        dy: &GpuTensor,
        need_dx: bool,
        acc: Option<GpuTensor>,
        bias: bool,
    ) -> (Option<GpuTensor>, GpuTensor, Option<GpuTensor>) {
        let (n, i) = (x.rows(), x.cols());
        let o = w.shape[0];
        assert_eq!(dy.len(), n * o, "linear_backward: dy shape {:?}", dy.shape);
        let add = acc.is_some();
        let dx = self.dx_target(x, need_dx, acc, "linear dx");
        if let Some(dx) = dx.as_ref() {
            self.gemm((n, i, o), dy, (o, 1), w, (i, 1), dx, add, None);
        }
        let dw = self.alloc(&w.shape, "linear dw");
        self.gemm((o, i, n), dy, (1, o), x, (i, 1), &dw, false, None);
        let db = bias.then(|| self.col_sums(dy, n, o));
        (dx, dw, db)
    }
}

impl GpuBackend {
    /// y = x·wᵀ (+ b), ReLU'd in the epilogue if `relu`.
    fn linear_fwd(
        &mut self,
        x: &GpuTensor,
        w: &GpuTensor,
        b: Option<&GpuTensor>,
        relu: bool,
    ) -> GpuTensor {
        let (n, i) = (x.rows(), x.cols());
        let o = w.shape[0];
        assert_eq!(w.cols(), i, "linear: x has {i} columns, w is {:?}", w.shape);
        let y = self.alloc(&[n, o], "linear output");
        let ep = Epilogue {
            bias: b,
            relu,
            ..Default::default()
        };
        self.gemm_ex(
            (n, o, i),
            (x, (i, 1)),
            (w, (1, i)),
            &y,
            Place::default(),
            ep,
        );
        y
    }

    /// The linear backward with dx new and masked where x ≤ 0 (in the dx product's
    /// epilogue), dw and db.
    fn linear_bwd_relu_input(
        &mut self,
        x: &GpuTensor,
        w: &GpuTensor,
        dy: &GpuTensor,
        bias: bool,
    ) -> (Option<GpuTensor>, GpuTensor, Option<GpuTensor>) {
        let (n, i) = (x.rows(), x.cols());
        let o = w.shape[0];
        assert_eq!(dy.len(), n * o, "linear_backward: dy shape {:?}", dy.shape);
        let dx = self.alloc(&x.shape, "linear dx");
        let ep = Epilogue {
            mask: Some(x),
            ..Default::default()
        };
        self.gemm_ex(
            (n, i, o),
            (dy, (o, 1)),
            (w, (i, 1)),
            &dx,
            Place::default(),
            ep,
        );
        let dw = self.alloc(&w.shape, "linear dw");
        self.gemm((o, i, n), dy, (1, o), x, (i, 1), &dw, false, None);
        let db = bias.then(|| self.col_sums(dy, n, o));
        (Some(dx), dw, db)
    }

    /// The Att's blocks: y_j = x_j · (column block j of w)ᵀ, B read in place.
    fn linear_blocks_fwd(&mut self, xs: &[&GpuTensor], w: &GpuTensor) -> Vec<GpuTensor> {
        let (o, wc) = (w.rows(), w.cols());
        let mut col = 0;
        let ys = xs
            .iter()
            .map(|x| {
                let (n, i) = (x.rows(), x.cols());
                let y = self.alloc(&[n, o], "linear output");
                let at = Place {
                    b: col,
                    ..Default::default()
                };
                let ep = Epilogue::default();
                self.gemm_ex((n, o, i), (x, (i, 1)), (w, (1, wc)), &y, at, ep);
                col += i;
                y
            })
            .collect();
        assert_eq!(
            col, wc,
            "linear_blocks: inputs of {col} columns for w {:?}",
            w.shape
        );
        ys
    }

    /// Each block's dx from w's column block in place, and its dW into the same columns of
    /// one dw.
    fn linear_blocks_bwd(
        &mut self,
        xs: &[&GpuTensor],
        w: &GpuTensor,
        dys: &[&GpuTensor],
        dxs: Vec<DxInto<GpuTensor>>,
    ) -> (Vec<Option<GpuTensor>>, GpuTensor) {
        let (o, wc) = (w.rows(), w.cols());
        assert!(
            xs.len() == dys.len() && xs.len() == dxs.len(),
            "linear_blocks_backward arity"
        );
        let dw = self.alloc(&w.shape, "linear dw");
        let mut col = 0;
        let mut out = Vec::with_capacity(xs.len());
        for ((x, dy), into) in xs.iter().zip(dys).zip(dxs) {
            let (n, i) = (x.rows(), x.cols());
            assert_eq!(
                dy.len(),
                n * o,
                "linear_blocks_backward: dy shape {:?}",
                dy.shape
            );
            let (need, acc) = into.split();
            let add = acc.is_some();
            let dx = self.dx_target(x, need, acc, "linear dx");
            if let Some(dx) = dx.as_ref() {
                let at = Place {
                    b: col,
                    ..Default::default()
                };
                let ep = Epilogue {
                    accumulate: add,
                    ..Default::default()
                };
                self.gemm_ex((n, i, o), (dy, (o, 1)), (w, (wc, 1)), dx, at, ep);
            }
            let at = Place {
                c: col,
                ldc: Some(wc),
                ..Default::default()
            };
            self.gemm_ex(
                (o, i, n),
                (dy, (1, o)),
                (x, (i, 1)),
                &dw,
                at,
                Epilogue::default(),
            );
            out.push(dx);
            col += i;
        }
        assert_eq!(
            col, wc,
            "linear_blocks: inputs of {col} columns for w {:?}",
            w.shape
        );
        (out, dw)
    }

    /// The heads side by side: column block j of y = x_j · w_jᵀ + b_j, C written in place.
    fn linear_heads_fwd(
        &mut self,
        xs: &[&GpuTensor],
        ws: &[&GpuTensor],
        bs: &[&GpuTensor],
    ) -> GpuTensor {
        assert!(
            xs.len() == ws.len() && xs.len() == bs.len(),
            "linear_heads arity"
        );
        let n = xs[0].rows();
        let total: usize = ws.iter().map(|w| w.rows()).sum();
        let y = self.alloc(&[n, total], "linear output");
        let mut col = 0;
        for ((x, w), b) in xs.iter().zip(ws).zip(bs) {
            let (i, o) = (x.cols(), w.rows());
            assert!(
                x.rows() == n && w.cols() == i,
                "linear_heads: x {:?}, w {:?}",
                x.shape,
                w.shape
            );
            let at = Place {
                c: col,
                ldc: Some(total),
                ..Default::default()
            };
            let ep = Epilogue {
                bias: Some(b),
                ..Default::default()
            };
            self.gemm_ex((n, o, i), (x, (i, 1)), (w, (1, i)), &y, at, ep);
            col += o;
        }
        y
    }

    /// Head j's gradients from column block j of dy in place; the bias gradients are one
    /// column sum over all of dy (each column's sum does not depend on the others), each
    /// head's columns then copied to its own tensor.
    fn linear_heads_bwd(
        &mut self,
        xs: &[&GpuTensor],
        ws: &[&GpuTensor],
        dy: &GpuTensor,
        dxs: Vec<DxInto<GpuTensor>>,
    ) -> Vec<LinearGrads<GpuTensor>> {
        assert!(
            xs.len() == ws.len() && xs.len() == dxs.len(),
            "linear_heads_backward arity"
        );
        let (n, total) = (dy.rows(), dy.cols());
        assert_eq!(
            ws.iter().map(|w| w.rows()).sum::<usize>(),
            total,
            "linear_heads: dy width"
        );
        // dy's column sums for all heads at once. Deferring, the partials are taken once and
        // each head's bias gradient is a job over its block of columns, written in place (a
        // copy out of one summed row would read a pending sum and force the queue out early);
        // the same partials in the same order, so bit-identical to one sum of all columns.
        let sums = if self.tuning.defer_reductions {
            let (part, chunks, _) = self.col_sum_partials(dy, n, total);
            Err((part, chunks))
        } else {
            Ok(self.col_sums(dy, n, total))
        };
        let heads = xs.len();
        let mut dests = std::mem::take(&mut self.grad_dests).into_iter();
        let mut col = 0;
        let mut out = Vec::with_capacity(xs.len());
        for ((x, w), into) in xs.iter().zip(ws).zip(dxs) {
            let (i, o) = (x.cols(), w.rows());
            self.grad_dests = vec![dests.next().flatten(), dests.next().flatten()];
            let out_len = out.len();
            let (dx, dw, db) = self.with_dests(
                &["linear dw", "bias gradient"],
                |be| {
                    let (need, acc) = into.split();
                    let add = acc.is_some();
                    let dx = be.dx_target(x, need, acc, "linear dx");
                    if let Some(dx) = dx.as_ref() {
                        let at = Place {
                            a: col,
                            ..Default::default()
                        };
                        let ep = Epilogue {
                            accumulate: add,
                            ..Default::default()
                        };
                        be.gemm_ex((n, i, o), (dy, (total, 1)), (w, (i, 1)), dx, at, ep);
                    }
                    let dw = be.alloc(&w.shape, "linear dw");
                    let at = Place {
                        a: col,
                        ..Default::default()
                    };
                    let ep = Epilogue::default();
                    be.gemm_ex((o, i, n), (dy, (1, total)), (x, (i, 1)), &dw, at, ep);
                    let db = be.alloc(&[o], "bias gradient");
                    match &sums {
                        Err((part, chunks)) => {
                            let last = out_len + 1 == heads;
                            be.defer_reduce_cols(part, *chunks, (col, total), &db, None, last);
                        }
                        Ok(db_all) => {
                            let src = db_all.off + col as u64 * 4;
                            be.copy_range(&db_all.buf, src, &db.buf, db.off, o as u64 * 4);
                        }
                    }
                    (dx, dw, db)
                },
                |r| vec![&mut r.1, &mut r.2],
            );
            out.push(LinearGrads {
                dx,
                dw,
                db: Some(db),
            });
            col += o;
        }
        out
    }
}

impl MatmulOps for GpuBackend {
    fn linear_forward(&mut self, x: &GpuTensor, w: &GpuTensor, b: Option<&GpuTensor>) -> GpuTensor {
        self.linear_fwd(x, w, b, false)
    }
    fn linear_relu_forward(
        &mut self,
        x: &GpuTensor,
        w: &GpuTensor,
        b: Option<&GpuTensor>,
    ) -> GpuTensor {
        self.linear_fwd(x, w, b, true)
    }
    fn linear_backward_relu_input(
        &mut self,
        x: &GpuTensor,
        w: &GpuTensor,
        dy: &GpuTensor,
        bias: bool,
    ) -> LinearGrads<GpuTensor> {
        let (dx, dw, db) = self.with_dests(
            &["linear dw", "bias gradient"],
            |be| be.linear_bwd_relu_input(x, w, dy, bias),
            |r| std::iter::once(&mut r.1).chain(r.2.as_mut()).collect(),
        );
        LinearGrads { dx, dw, db }
    }
    fn linear_blocks_forward(&mut self, xs: &[&GpuTensor], w: &GpuTensor) -> Vec<GpuTensor> {
        self.linear_blocks_fwd(xs, w)
    }
    fn linear_blocks_backward(
        &mut self,
        xs: &[&GpuTensor],
        w: &GpuTensor,
        dys: &[&GpuTensor],
        dxs: Vec<DxInto<GpuTensor>>,
    ) -> (Vec<Option<GpuTensor>>, GpuTensor) {
        self.with_dests(
            &["linear dw"],
            |be| be.linear_blocks_bwd(xs, w, dys, dxs),
            |r| vec![&mut r.1],
        )
    }
    fn linear_heads_forward(
        &mut self,
        xs: &[&GpuTensor],
        ws: &[&GpuTensor],
        bs: &[&GpuTensor],
    ) -> GpuTensor {
        self.linear_heads_fwd(xs, ws, bs)
    }
    fn linear_heads_backward(
        &mut self,
        xs: &[&GpuTensor],
        ws: &[&GpuTensor],
        dy: &GpuTensor,
        dxs: Vec<DxInto<GpuTensor>>,
    ) -> Vec<LinearGrads<GpuTensor>> {
        self.linear_heads_bwd(xs, ws, dy, dxs)
    }
    fn linear_backward(
        &mut self,
        x: &GpuTensor,
        w: &GpuTensor,
        dy: &GpuTensor,
        dx: DxInto<GpuTensor>,
        bias: bool,
    ) -> LinearGrads<GpuTensor> {
        let (need_dx, acc) = dx.split();
        let (dx, dw, db) = self.with_dests(
            &["linear dw", "bias gradient"],
            |be| be.linear_bwd(x, w, dy, need_dx, acc, bias),
            |r| std::iter::once(&mut r.1).chain(r.2.as_mut()).collect(),
        );
        LinearGrads { dx, dw, db }
    }
}
