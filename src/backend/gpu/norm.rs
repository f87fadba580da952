//! GroupNorm over rows of f values with c channels (norm.wgsl): y = (x − mean)·rstd·γ + β
//! (+ residual, + ReLU), with (mean, rstd) per row kept for the backward.
//!
//! Design rule: rows of at most `GN_ROW_MAX` values on a software adapter get one invocation
//! each (no barriers, which lavapipe executes slowly); longer rows, or any row on a hardware
//! adapter, one `WG_ROW`-invocation workgroup with a fixed tree sum (coalesced reads). dγ/dβ
//! are chunk partials over rows, then a fixed-order workgroup tree over the chunks (queued
//! with the step's other parameter-gradient sums when deferring, see deferred.rs). The
//! backward writes the residual's gradient (the masked dy) in its dx pass when asked.

use super::runtime::{GpuBackend, GpuTensor};
use super::shader::{kernel, params, Kernel, WG, WG_ROW};
use super::tuning::NormChoice;
use crate::backend::prelude::*;
use crate::backend::GroupNormGrads;

/// Rows of at most this many values get one invocation each in GroupNorm (no barriers);
/// longer rows (ActorNet's T×C maps) one 64-thread workgroup each (see norm.wgsl).
const GN_ROW_MAX: usize = 256;

/// Values of [2C] per workgroup of `group_norm_backward_reduce` (norm.wgsl `RED_VALS`).
const RED_VALS: usize = 8;

params!(NormParams for Norm {
    n: u32,
    f: u32,
    c: u32,
    relu: u32,
    rows_per_chunk: u32,
    chunks: u32,
    has_res: u32,
    acc_dx: u32,
    want_dres: u32,
    jobs: u32,
    groups: u32,
});

const FORWARD: Kernel = kernel!(Norm, group_norm_forward, [
    x: 1 r, gamma: 2 r, beta: 3 r, y_out: 4 rw, stats_out: 5 rw, res: 14 r,
]);
const FORWARD_ROWS: Kernel = kernel!(Norm, group_norm_forward_rows, [
    x: 1 r, gamma: 2 r, beta: 3 r, y_out: 4 rw, stats_out: 5 rw, res: 14 r,
]);
// dx and the first stage of dγ/dβ in one dispatch (see norm.wgsl).
const BACKWARD: Kernel = kernel!(Norm, group_norm_backward, [
    x: 1 r, gamma: 2 r, stats: 6 r, y: 7 r, dy: 8 r, dx: 9 rw, part_out: 10 rw, dres: 15 rw,
]);
const BACKWARD_ROWS: Kernel = kernel!(Norm, group_norm_backward_rows, [
    x: 1 r, gamma: 2 r, stats: 6 r, y: 7 r, dy: 8 r, dx: 9 rw, part_out: 10 rw, dres: 15 rw,
]);
const BACKWARD_REDUCE: Kernel = kernel!(Norm, group_norm_backward_reduce, [
    part: 11 r, dgamma: 12 rw, dbeta: 13 rw,
]);
// All queued parameter-gradient sums of a step (deferred.rs).
pub(super) const REDUCE_DEFERRED: Kernel = kernel!(Norm, reduce_deferred, [
    part: 11 r, jobs: 16 r, dst0: 17 rw, dst1: 18 rw, dst2: 19 rw, dst3: 20 rw,
]);

pub(super) const KERNELS: &[&Kernel] = &[
    &FORWARD,
    &FORWARD_ROWS,
    &BACKWARD,
    &BACKWARD_ROWS,
    &BACKWARD_REDUCE,
    &REDUCE_DEFERRED,
];

impl GpuBackend {
    /// Which GroupNorm kernels rows use (`Auto`: see `NormChoice`); the others force one form,
    /// for benchmarks and experiments.
    pub fn set_norm_kernel(&mut self, k: NormChoice) {
        self.tuning.norm = k;
    }

    /// The GroupNorm kernel and grid for n rows of f values: `rows` (one invocation per row)
    /// or `per_wg` (one workgroup per row).
    fn gn_entry(
        &self,
        n: usize,
        f: usize,
        per_wg: &'static Kernel,
        rows: &'static Kernel,
    ) -> (&'static Kernel, [u32; 3]) {
        if self.gn_per_row(f) {
            (rows, self.grid1(n))
        } else {
            (per_wg, self.grid_rows(n))
        }
    }

    /// Whether rows of f values take one invocation each (else one workgroup each).
    fn gn_per_row(&self, f: usize) -> bool {
        match self.tuning.norm {
            // One thread per row is 2.6× faster on lavapipe (16 against 42 ms, 4,000 × 128,
            // forward + backward), where barriers are costly; on hardware its reads are strided
            // across a warp (32 rows at once), so hardware adapters take the coalesced
            // workgroup-per-row form. Not yet measured on a hardware GPU: the device check's
            // gpu_kernels bench times both.
            NormChoice::Auto => self.ctx.is_software && f <= GN_ROW_MAX,
            NormChoice::ThreadPerRow => true,
            NormChoice::WorkgroupPerRow => false,
        }
    }

    /// The GroupNorm backward: dx (or dx added into `acc` when given), dγ and dβ, and the
    /// masked dy if `want_dres`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn group_norm_bwd(
        &mut self,
        x: &GpuTensor,
        gamma: &GpuTensor,
        stats: &GpuTensor,
        y: &GpuTensor,
        dy: &GpuTensor,
        relu: bool,
        acc: Option<GpuTensor>,
        want_dres: bool,
    ) -> GroupNormGrads<GpuTensor> {
        let add = acc.is_some();
        let dx = self
            .dx_target(x, true, acc, "group_norm dx")
            .expect("dx wanted");
        let (n, fw) = (x.rows(), x.cols());
        let c = gamma.len();
        // Chunks of ~32 values per channel (rows × values per row), at most 1,024 of them.
        let rpc = n
            .div_ceil(1024)
            .max(32usize.div_ceil((fw / c.max(1)).max(1)));
        let chunks = n.div_ceil(rpc);
        let p = NormParams {
            n: n as u32,
            f: fw as u32,
            c: c as u32,
            relu: relu as u32,
            rows_per_chunk: rpc as u32,
            chunks: chunks as u32,
            has_res: 0,
            acc_dx: add as u32,
            want_dres: want_dres as u32,
            ..Default::default()
        };
        let dres = want_dres.then(|| self.alloc(&x.shape, "group_norm residual gradient"));
        let part = self.partials(chunks.max(1), 2 * c, "group_norm dγ/dβ partials");
        let args = [
            x.into(),
            gamma.into(),
            stats.into(),
            y.into(),
            dy.into(),
            (&dx).into(),
            (&part).into(),
            dres.as_ref().into(),
        ];
        // One dispatch: the dx workgroups first, then the partials' (channel groups × chunks).
        let per_row = self.gn_per_row(fw);
        let (k, dx_groups, width) = if per_row {
            (&BACKWARD_ROWS, n.div_ceil(WG as usize), WG as usize)
        } else {
            (&BACKWARD, n, WG_ROW as usize)
        };
        let groups = dx_groups + c.div_ceil(width) * chunks;
        let grid = self.grid_rows(groups);
        self.launch(k, &p, &args, grid);
        let dgamma = self.alloc(&gamma.shape, "group_norm dγ");
        let dbeta = self.alloc(&gamma.shape, "group_norm dβ");
        if self.tuning.defer_reductions {
            self.defer_reduce(&part, chunks, 2 * c, &dgamma, Some(&dbeta));
        } else {
            let args = [(&part).into(), (&dgamma).into(), (&dbeta).into()];
            let g2 = (2 * c).div_ceil(RED_VALS) as u32;
            self.launch(&BACKWARD_REDUCE, &p, &args, [g2, 1, 1]);
        }
        GroupNormGrads {
            dx,
            dgamma,
            dbeta,
            dres,
        }
    }
}

impl NormOps for GpuBackend {
    fn group_norm_forward(
        &mut self,
        x: &GpuTensor,
        gamma: &GpuTensor,
        beta: &GpuTensor,
        res: Option<&GpuTensor>,
        relu: bool,
    ) -> (GpuTensor, GpuTensor) {
        let (n, fw) = (x.rows(), x.cols());
        let c = gamma.len();
        assert_eq!(fw % c, 0, "group_norm: row of {fw} values, {c} channels");
        if let Some(r) = res {
            assert_eq!(r.len(), x.len(), "group_norm: residual of another size");
        }
        let y = self.alloc(&x.shape, "group_norm output");
        let stats = self.alloc(&[n, 2], "group_norm stats");
        let p = NormParams {
            n: n as u32,
            f: fw as u32,
            c: c as u32,
            relu: relu as u32,
            has_res: res.is_some() as u32,
            ..Default::default()
        };
        let args = [
            x.into(),
            gamma.into(),
            beta.into(),
            (&y).into(),
            (&stats).into(),
            // Without a residual the kernel never reads it; x stands in for the binding.
            res.unwrap_or(x).into(),
        ];
        let (k, grid) = self.gn_entry(n, fw, &FORWARD, &FORWARD_ROWS);
        self.launch(k, &p, &args, grid);
        (y, stats)
    }
    fn group_norm_backward(
        &mut self,
        x: &GpuTensor,
        gamma: &GpuTensor,
        stats: &GpuTensor,
        y: &GpuTensor,
        dy: &GpuTensor,
        relu: bool,
        acc: Option<GpuTensor>,
        want_dres: bool,
    ) -> GroupNormGrads<GpuTensor> {
        self.with_dests(
            &["group_norm dγ", "group_norm dβ"],
            |be| be.group_norm_bwd(x, gamma, stats, y, dy, relu, acc, want_dres),
            |r| vec![&mut r.dgamma, &mut r.dbeta],
        )
    }
}
