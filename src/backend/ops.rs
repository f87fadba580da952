//! The backend's operations, one trait per kernel family (as burn splits its tensor ops):
//! `TensorOps` (tensors and counters), `MatmulOps`, `Conv1dOps`, `NormOps`,
//! `ElementwiseOps`, `LaneConvOps`, `LossOps` and `AdamOps`. Each backend implements every
//! family in the family's own file (`cpu/matmul.rs`, `gpu/matmul.rs`, ...) under the trait's
//! op names, so grepping an op finds its kernels. `Backend` is all of them together: the
//! bound the model code takes. Code that calls ops on a concrete backend imports
//! `crate::backend::prelude::*`.

use super::tables::{LaneTables, TableLayout};
use super::{
    AdamParams, AdamProposal, BackendCounters, Conv1dGrads, Csr, DxInto, GroupNormGrads,
    LaneConvGrads, LinearGrads, LossInputs, LossParams, UpdateCheck,
};

/// Tensors of a backend: upload, download, shapes, and what the backend counts.
pub trait TensorOps {
    type T: Clone;
    type I: Clone;
    /// The LaneConv relations of a batch in the form this backend's kernels read
    /// (see [`LaneConvOps::lane_relations`]).
    type R: Clone;
    fn name(&self) -> String;
    fn shape<'a>(&self, t: &'a Self::T) -> &'a [usize];
    fn upload(&mut self, data: &[f32], shape: &[usize]) -> Self::T;
    /// Upload values computed on the host in f64, rounded once to the backend's scalar type
    /// (an f64 backend keeps them whole).
    fn upload_f64(&mut self, data: &[f64], shape: &[usize]) -> Self::T {
        let v: Vec<f32> = data.iter().map(|&x| x as f32).collect();
        self.upload(&v, shape)
    }
    fn upload_idx(&mut self, data: &[u32]) -> Self::I;
    /// Upload a batch's tensors and index lists together: one buffer and one write where
    /// the backend can (the GPU: views at aligned offsets of one pooled buffer), each on its
    /// own otherwise (the default). Returns them in the order given.
    #[allow(clippy::type_complexity)]
    fn upload_batch(
        &mut self,
        tensors: &[(&[f32], &[usize])],
        idx: &[&[u32]],
    ) -> (Vec<Self::T>, Vec<Self::I>) {
        let ts = tensors.iter().map(|(d, s)| self.upload(d, s)).collect();
        let is = idx.iter().map(|d| self.upload_idx(d)).collect();
        (ts, is)
    }
    fn download(&mut self, t: &Self::T) -> Vec<f32>;
    fn zeros(&mut self, shape: &[usize]) -> Self::T;
    /// Same data, new shape (element count must match).
    fn reshape(&mut self, t: &Self::T, shape: &[usize]) -> Self::T;
    /// Wait until all submitted work is finished (a no-op on synchronous backends). Only
    /// profiling needs it: downloads already wait.
    fn sync(&mut self) {}
    /// Bytes of device memory the backend holds for tensors, where it knows (the GPU pool).
    fn device_bytes(&self) -> Option<u64> {
        None
    }
    /// (dispatches recorded so far, host seconds spent recording and submitting them) on
    /// backends that record command lists; None on the CPU.
    fn dispatch_stats(&self) -> Option<(u64, f64)> {
        None
    }
    /// Running counts of what the backend recorded and waited for, on backends that record
    /// command lists; None on the CPU.
    fn counters(&self) -> Option<BackendCounters> {
        None
    }
    /// Mark the backend unusable after a fault its caller caught (`guard::guarded`): a
    /// fault can leave work half recorded, so every later call fails with `why`. A no-op on
    /// backends that record nothing.
    fn poison(&mut self, why: &str) {
        let _ = why;
    }
    /// Upload several tensors as views of one buffer (the optimizer's arenas), laid out in
    /// `order` (a permutation of the tensor indices: tensors used together, such as the
    /// weights of one LaneConv, sit side by side). The default uploads each one.
    fn upload_arena(
        &mut self,
        data: &[&[f32]],
        shapes: &[Vec<usize>],
        order: &[usize],
    ) -> Vec<Self::T> {
        let _ = order;
        data.iter()
            .zip(shapes)
            .map(|(d, s)| self.upload(d, s))
            .collect()
    }
    /// Zeroed gradients with the layout of `params` (views of one buffer when `params` are
    /// an arena), for the backward to write into (`write_grads_into`); None where the
    /// backend has no arenas (the tape's own tensors are the gradients).
    fn grad_arena(&mut self, params: &[Self::T]) -> Option<Vec<Self::T>> {
        let _ = params;
        None
    }
    /// Where the next backward call writes its parameter gradients, in the order it returns
    /// them (dw then db; dγ then dβ; a LaneConv's dW in weight order; a concatenation's
    /// output): views from `grad_arena`, or None for a gradient that is not a parameter's
    /// alone. The call then returns those views. A hint the CPU ignores.
    fn write_grads_into(&mut self, dests: Vec<Option<Self::T>>) {
        let _ = dests;
    }
}

/// Linear layers (matmul.rs, matmul.wgsl). Every tensor an op takes or returns is whole
/// and contiguous: the ops on column blocks (`linear_blocks_*`, `linear_heads_*`) place the
/// blocks inside the kernels, so no strided view exists outside them.
pub trait MatmulOps: TensorOps {
    /// y[N, O] = x[N, I] · w[O, I]ᵀ (+ b[O]).
    fn linear_forward(&mut self, x: &Self::T, w: &Self::T, b: Option<&Self::T>) -> Self::T;
    /// dx[N, I] as `dx` asks, dw[O, I], db[O] if `bias`.
    fn linear_backward(
        &mut self,
        x: &Self::T,
        w: &Self::T,
        dy: &Self::T,
        dx: DxInto<Self::T>,
        bias: bool,
    ) -> LinearGrads<Self::T>;
    /// max(x · wᵀ (+ b), 0): a linear with its ReLU (on the GPU in the product's epilogue).
    /// The backward: the consumer of y masks its dx (`linear_backward_relu_input`), or
    /// `relu_backward(y, dy)`, then `linear_backward`.
    fn linear_relu_forward(&mut self, x: &Self::T, w: &Self::T, b: Option<&Self::T>) -> Self::T;
    /// `linear_backward` with a new dx, zeroed where x ≤ 0: for an x that is a ReLU's
    /// output used by this linear alone, dx is then the gradient of the ReLU's input
    /// (bit for bit `relu_backward(x, dx)`; on the GPU in the dx product's epilogue).
    fn linear_backward_relu_input(
        &mut self,
        x: &Self::T,
        w: &Self::T,
        dy: &Self::T,
        bias: bool,
    ) -> LinearGrads<Self::T>;
    /// y_j[N_j, O] = x_j[N_j, I_j] · w[:, c_j .. c_j + I_j]ᵀ for the column blocks of
    /// w[O, ΣI_j] side by side (c_j = Σ_{i<j} I_i; the Att's 384-wide weight on [d; q; z]
    /// with its parts applied to rows of different sets), without splitting w.
    fn linear_blocks_forward(&mut self, xs: &[&Self::T], w: &Self::T) -> Vec<Self::T>;
    /// dx_j as `dxs[j]` asks, and dw[O, ΣI_j] whose column block j is dy_jᵀ · x_j: one
    /// weight gradient, written block by block (a `write_grads_into` destination takes it).
    fn linear_blocks_backward(
        &mut self,
        xs: &[&Self::T],
        w: &Self::T,
        dys: &[&Self::T],
        dxs: Vec<DxInto<Self::T>>,
    ) -> (Vec<Option<Self::T>>, Self::T);
    /// y[N, ΣO_j] with column block j = x_j · w_jᵀ + b_j: heads written side by side into
    /// one output (the header's K regression heads), no concatenation.
    fn linear_heads_forward(
        &mut self,
        xs: &[&Self::T],
        ws: &[&Self::T],
        bs: &[&Self::T],
    ) -> Self::T;
    /// Per head (dx_j as `dxs[j]` asks, dw_j, db_j) from column block j of dy, read in
    /// place. `write_grads_into` takes (dw_0, db_0, dw_1, db_1, …).
    fn linear_heads_backward(
        &mut self,
        xs: &[&Self::T],
        ws: &[&Self::T],
        dy: &Self::T,
        dxs: Vec<DxInto<Self::T>>,
    ) -> Vec<LinearGrads<Self::T>>;
}

/// 1-D convolutions as im2col GEMMs (conv1d.rs, conv1d.wgsl).
pub trait Conv1dOps: TensorOps {
    /// y[N, T', Co] = conv1d(x[N, T, Ci], w[Co, Ci, K]), zero padding (K−1)/2, stride s, no bias.
    fn conv1d_forward(&mut self, x: &Self::T, w: &Self::T, stride: usize) -> Self::T;
    /// dx[N, T, Ci] as `dx` asks, dw[Co, Ci, K].
    fn conv1d_backward(
        &mut self,
        x: &Self::T,
        w: &Self::T,
        dy: &Self::T,
        stride: usize,
        dx: DxInto<Self::T>,
    ) -> Conv1dGrads<Self::T>;
}

/// GroupNorm with the residual block's epilogue (norm.rs, norm.wgsl).
pub trait NormOps: TensorOps {
    /// GroupNorm with one group: each row of x[N, F] (F = L·C, channel = f mod C) is
    /// normalised over all F values, then y = x̂·γ[c] + β[c], plus the residual `res` (same
    /// shape as x) if given, then ReLU if `relu`: the residual block's epilogue in one pass.
    /// Returns (y, stats[N, 2] = (mean, rstd)). The residual's gradient is the masked dy
    /// (`relu_backward(y, dy)`, or dy itself), which `group_norm_backward` returns as `dres`
    /// when asked.
    fn group_norm_forward(
        &mut self,
        x: &Self::T,
        gamma: &Self::T,
        beta: &Self::T,
        res: Option<&Self::T>,
        relu: bool,
    ) -> (Self::T, Self::T);
    /// (dx, dγ, dβ). `y` is the forward output (for the ReLU mask when `relu`). With `acc`
    /// (the gradient of x collected so far) dx is added into it, as `DxInto::Add`. With
    /// `want_dres` also dres = dy masked as dx's computation masks it (dy where y > 0 when
    /// `relu`, else dy): the gradient of the forward's residual, bit for bit
    /// `relu_backward(y, dy)`, written in the same pass.
    #[allow(clippy::too_many_arguments)]
    fn group_norm_backward(
        &mut self,
        x: &Self::T,
        gamma: &Self::T,
        stats: &Self::T,
        y: &Self::T,
        dy: &Self::T,
        relu: bool,
        acc: Option<Self::T>,
        want_dres: bool,
    ) -> GroupNormGrads<Self::T>;
}

/// Element-wise and layout ops (elementwise.rs, elementwise.wgsl).
pub trait ElementwiseOps: TensorOps {
    /// y = max(x, 0).
    fn relu_forward(&mut self, x: &Self::T) -> Self::T;
    /// dx = dy where y > 0.
    fn relu_backward(&mut self, y: &Self::T, dy: &Self::T) -> Self::T;
    /// y = a + b (same shape), then ReLU if `relu`. Backward: `relu_backward(y, dy)` or dy itself.
    fn add_forward(&mut self, a: &Self::T, b: &Self::T, relu: bool) -> Self::T;
    /// ×2 linear upsampling along T of x[N, T, C] (align_corners = false) → [N, 2T, C].
    fn upsample2_forward(&mut self, x: &Self::T) -> Self::T;
    fn upsample2_backward(&mut self, dy: &Self::T) -> Self::T;
    /// y[N, C] = x[N, T, C] at t = T−1.
    fn last_step_forward(&mut self, x: &Self::T) -> Self::T;
    /// dx[N, T, C]: dy at t = T−1, zero elsewhere.
    fn last_step_backward(&mut self, dy: &Self::T, t: usize) -> Self::T;
    /// y[P, C] = a[P, C] + b[ib[p]] + c[ic[p]]: the per-pair sum of the Att's 384-wide linear.
    fn pair_add(
        &mut self,
        a: &Self::T,
        b: &Self::T,
        ib: &Self::I,
        c: &Self::T,
        ic: &Self::I,
    ) -> Self::T;
    /// Concatenate along columns: [N, C1] ++ [N, C2] ++ … → [N, ΣC].
    fn concat_cols(&mut self, xs: &[&Self::T]) -> Self::T;
    /// Split columns (inverse of concat_cols).
    fn split_cols(&mut self, x: &Self::T, widths: &[usize]) -> Vec<Self::T>;
    /// y[N·K, C] repeating each row K times (row n·K + k = x[n]).
    fn repeat_rows(&mut self, x: &Self::T, k: usize) -> Self::T;
    /// dx[N, C] = Σ_k dy[n·K + k] (backward of repeat_rows).
    fn sum_row_groups(&mut self, dy: &Self::T, k: usize) -> Self::T;
    /// Element-wise sum of tensors of the same shape (gradient accumulation).
    fn add_n(&mut self, xs: &[&Self::T]) -> Self::T;
    /// AttDest input: e[N·K, 2] = ctr − (ctr + off[n, k, T−1]) for off[N, K·T·2] and
    /// ctrs[N, 2], evaluated in that order as the reference does. Detached: no backward.
    fn dest_offsets(&mut self, off: &Self::T, ctrs: &Self::T, k: usize) -> Self::T;
}

/// LaneConv and the CSR gather-sums of the graph (laneconv.rs, laneconv.wgsl).
pub trait LaneConvOps: TensorOps {
    /// y[R, C] with y[r] = Σ_{j ∈ row r} x[idx[j]] (CSR gather-sum; `csr_*` describe a `Csr`).
    /// The backward of a gather-sum is the same op over the transposed CSR; with `acc` (the
    /// gradient collected so far, when the gather's input has one) the result is added into
    /// it, as `DxInto::Add`.
    fn csr_gather_sum(
        &mut self,
        offsets: &Self::I,
        idx: &Self::I,
        rows: usize,
        x: &Self::T,
        acc: Option<Self::T>,
    ) -> Self::T;
    /// What this backend's batch tables depend on besides the batch and the model config
    /// (plain data, asked once and handed to the data workers, which build the tables with
    /// the rest of each batch: `model::BatchTables`).
    fn table_layout(&self) -> TableLayout;
    /// The relations of a batch for LaneConv from their host form `tables` (built for this
    /// backend's `table_layout`) and `views`, the uploaded views of `tables.lists(..)` in
    /// that order (the batch's one upload holds them). The CPU keeps the per-relation CSRs;
    /// the GPU's are the sender-compacted stacked form (centre plus all relations in one CSR
    /// over the rows each relation's senders need, see shaders/laneconv.wgsl).
    fn lane_relations_from(&mut self, tables: &LaneTables, views: &[Self::I]) -> Self::R;
    /// The relations of a batch for LaneConv, built here and uploaded in one write:
    /// `rels[r]` is the CSR of relation r (receiver rows, sender indices), `rels_t[r]` its
    /// transpose, over `num_nodes` nodes, for LaneConvs `channels` wide. A convenience for
    /// tests and tools; training builds the tables on the data workers.
    fn lane_relations(
        &mut self,
        rels: &[Csr],
        rels_t: &[Csr],
        num_nodes: usize,
        channels: usize,
    ) -> Self::R {
        let layout = self.table_layout();
        let tables = LaneTables::new(rels, rels_t, num_nodes, channels, &layout.lanes);
        let (_, views) = self.upload_batch(&[], &tables.lists(rels, rels_t));
        self.lane_relations_from(&tables, &views)
    }
    /// LaneConv: y[M, C] = x·W₀ᵀ + Σ_r (A_r x)·W_rᵀ, with W₀ = ws[0] the centre weight and
    /// ws[r+1] the weight of relation r. Plain sums.
    fn lane_conv_forward(&mut self, x: &Self::T, ws: &[&Self::T], rels: &Self::R) -> Self::T;
    /// dx as `dx` asks, and dW for each of ws. Nothing of the forward is stored: the
    /// relation aggregates are recomputed (CPU) or the transposed gather is applied (GPU).
    fn lane_conv_backward(
        &mut self,
        x: &Self::T,
        ws: &[&Self::T],
        rels: &Self::R,
        dy: &Self::T,
        dx: DxInto<Self::T>,
    ) -> LaneConvGrads<Self::T>;
}

/// The LaneGCN loss (loss.rs, loss.wgsl).
pub trait LossOps: TensorOps {
    /// The LaneGCN loss on off[N, K·T·2] (offsets, agent frame) and cls[N, K] (raw scores).
    /// Returns (terms[4] = (cls_sum, num_cls, reg_sum, num_reg), d_off, d_cls) where the
    /// gradients are of loss = cls_coef·cls_sum/(num_cls+1e-10) + reg_coef·reg_sum/(num_reg+1e-10).
    fn pred_loss(
        &mut self,
        off: &Self::T,
        cls: &Self::T,
        inp: &LossInputs<Self::T>,
        p: &LossParams,
    ) -> (Self::T, Self::T, Self::T);
}

/// The optimizer and its non-finite guard (adam.rs, adam.wgsl).
pub trait AdamOps: TensorOps {
    /// One Adam step on every parameter, proposed rather than applied, with the non-finite
    /// guard: the first tensor with a non-finite gradient, and after the update the first
    /// with a non-finite parameter or second moment (v can overflow to +inf while its
    /// parameter stays finite). `terms` (the loss terms) are read back with the flags. The
    /// default checks the gradients, and unless one is non-finite (or a term) runs
    /// `adam_step_all` on copies; the GPU runs one pass over the arenas into the other
    /// buffer of a ping-pong pair and reads the flags and terms back in one small read.
    fn adam_propose(
        &mut self,
        params: &[Self::T],
        grads: &[Self::T],
        m: &[Self::T],
        v: &[Self::T],
        p: &AdamParams,
        terms: Option<&Self::T>,
    ) -> AdamProposal<Self::T> {
        let terms = terms.map(|t| self.download(t));
        let grefs: Vec<&Self::T> = grads.iter().collect();
        let grad = self.first_non_finite(&grefs);
        let (mut np, mut nm, mut nv) = (params.to_vec(), m.to_vec(), v.to_vec());
        let mut check = UpdateCheck {
            grad,
            ..Default::default()
        };
        let terms_ok = terms
            .as_ref()
            .is_none_or(|t| t.iter().all(|x| x.is_finite()));
        if grad.is_none() && terms_ok {
            self.adam_step_all(&mut np, grads, &mut nm, &mut nv, p);
            let prefs: Vec<&Self::T> = np.iter().collect();
            check.param = self.first_non_finite(&prefs);
            if check.param.is_none() {
                let vrefs: Vec<&Self::T> = nv.iter().collect();
                check.moment = self.first_non_finite(&vrefs);
            }
        }
        AdamProposal {
            params: np,
            m: nm,
            v: nv,
            terms,
            check,
        }
    }
    /// Index of the first tensor holding a NaN or ±Inf, if any (the non-finite guard).
    /// The default downloads; a backend may override it with a reduction kernel.
    fn first_non_finite(&mut self, xs: &[&Self::T]) -> Option<usize> {
        xs.iter()
            .position(|x| self.download(x).iter().any(|v| !v.is_finite()))
    }
    /// One Adam step in place on (param, m, v) with gradient g.
    fn adam_step(
        &mut self,
        param: &mut Self::T,
        grad: &Self::T,
        m: &mut Self::T,
        v: &mut Self::T,
        p: &AdamParams,
    );
    /// One Adam step on every parameter (the training loop's call). The default runs
    /// `adam_step` per tensor; the GPU updates all of them in one dispatch over packed
    /// buffers, with the same arithmetic per element.
    fn adam_step_all(
        &mut self,
        params: &mut [Self::T],
        grads: &[Self::T],
        m: &mut [Self::T],
        v: &mut [Self::T],
        p: &AdamParams,
    ) {
        for i in 0..params.len() {
            self.adam_step(&mut params[i], &grads[i], &mut m[i], &mut v[i], p);
        }
    }
}

/// A compute backend: every op family. Tensors carry their shape; index tensors are u32.
pub trait Backend:
    TensorOps + MatmulOps + Conv1dOps + NormOps + ElementwiseOps + LaneConvOps + LossOps + AdamOps
{
}

impl<B> Backend for B where
    B: TensorOps
        + MatmulOps
        + Conv1dOps
        + NormOps
        + ElementwiseOps
        + LaneConvOps
        + LossOps
        + AdamOps
{
}
