//! The Backend trait: every operation LaneGCN needs, as `*_forward` / `*_backward` pairs.
//!
//! One model definition (`crate::model`) runs on every backend. The CPU backend
//! (`cpu::CpuBackend<R>`, generic over f32/f64) executes each op at once and is the oracle;
//! the GPU backend records the same ops as compute dispatches.
//!
//! Layout conventions (row-major everywhere):
//! - matrices `[N, C]`: N rows (actors, nodes, pairs), C channels;
//! - 1-D conv feature maps are channel-last `[N, T, C]` (time-major), so the ActorNet input
//!   `[n, 20, 3]` is used as it is stored and a conv is an im2col GEMM;
//! - weights keep the reference layout: linear `[O, I]`, conv `[Co, Ci, K]`.

pub mod cpu;
pub mod gpu;
mod ops;
pub mod tables;

use crate::data::recycle::fit;

pub use ops::{
    AdamOps, Backend, Conv1dOps, ElementwiseOps, LaneConvOps, LossOps, MatmulOps, NormOps,
    TensorOps,
};

/// The op traits, for code that calls ops on a concrete backend (`CpuBackend`, `GpuBackend`).
pub mod prelude {
    pub use super::ops::{
        AdamOps, Backend, Conv1dOps, ElementwiseOps, LaneConvOps, LossOps, MatmulOps, NormOps,
        TensorOps,
    };
}

/// CSR adjacency: row `r` gathers source rows `idx[offsets[r]..offsets[r+1]]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Csr {
    pub rows: usize,
    pub offsets: Vec<u32>,
    pub idx: Vec<u32>,
}

impl Csr {
    /// Build from (receiver, sender) lists, keeping the list order inside each row
    /// (the reference's index_add_ sums in list order).
    pub fn from_edges(rows: usize, u: &[u32], v: &[u32]) -> Csr {
        let mut c = Csr::default();
        c.fill_from_edges(rows, u, v, &mut Vec::new());
        c
    }

    /// `from_edges` into this CSR's buffers (their capacity kept), with `fill` as scratch.
    pub fn fill_from_edges(&mut self, rows: usize, u: &[u32], v: &[u32], fill: &mut Vec<u32>) {
        self.rows = rows;
        let counts = &mut self.offsets;
        fit(counts, rows + 1);
        counts.resize(rows + 1, 0);
        for &r in u {
            counts[r as usize + 1] += 1;
        }
        for i in 0..rows {
            counts[i + 1] += counts[i];
        }
        fit(&mut self.idx, u.len());
        // Receivers already in order (the dilated lane relations, the Att targets): the
        // senders are the index list as they stand, no scatter needed.
        if u.is_sorted() {
            self.idx.extend_from_slice(v);
            return;
        }
        fill.clear();
        fill.extend_from_slice(counts);
        self.idx.resize(u.len(), 0);
        for (&r, &s) in u.iter().zip(v) {
            self.idx[fill[r as usize] as usize] = s;
            fill[r as usize] += 1;
        }
    }

    /// Appends `rows` rows to this CSR: receiver `u[i]` (local, below `rows`) gathers sender
    /// `v[i] + off`, in list order inside each row. Appending each scenario's edges in turn
    /// gives `from_edges` of the concatenated, offset lists, without building them.
    pub fn append_edges(
        &mut self,
        rows: usize,
        u: &[u32],
        v: &[u32],
        off: u32,
        fill: &mut Vec<u32>,
    ) {
        if self.offsets.is_empty() {
            self.offsets.push(0);
        }
        let base = self.idx.len() as u32;
        let o0 = self.offsets.len();
        self.offsets.resize(o0 + rows, 0);
        let counts = &mut self.offsets[o0 - 1..];
        for &r in u {
            counts[r as usize + 1] += 1;
        }
        counts[0] = base;
        for i in 0..rows {
            counts[i + 1] += counts[i];
        }
        self.rows += rows;
        if u.is_sorted() {
            self.idx.extend(v.iter().map(|&s| s + off));
            return;
        }
        fill.clear();
        fill.extend_from_slice(&counts[..rows]);
        self.idx.resize(base as usize + u.len(), 0);
        for (&r, &s) in u.iter().zip(v) {
            self.idx[fill[r as usize] as usize] = s + off;
            fill[r as usize] += 1;
        }
    }

    /// Empties this CSR, its buffers kept.
    pub fn clear(&mut self) {
        self.rows = 0;
        self.offsets.clear();
        self.idx.clear();
    }

    /// The transpose: row `s` gathers every receiver `r` with an edge (r, s), in ascending
    /// `r` (a counting sort straight from the rows, without an edge list in between).
    pub fn transpose(&self, cols: usize) -> Csr {
        let mut t = Csr::default();
        self.transpose_into(cols, &mut t, &mut Vec::new());
        t
    }

    /// `transpose` into `out`'s buffers, with `fill` as scratch.
    pub fn transpose_into(&self, cols: usize, out: &mut Csr, fill: &mut Vec<u32>) {
        out.rows = cols;
        let counts = &mut out.offsets;
        fit(counts, cols + 1);
        counts.resize(cols + 1, 0);
        for &s in &self.idx {
            counts[s as usize + 1] += 1;
        }
        for i in 0..cols {
            counts[i + 1] += counts[i];
        }
        fill.clear();
        fill.extend_from_slice(&counts[..cols]);
        fit(&mut out.idx, self.idx.len());
        out.idx.resize(self.idx.len(), 0);
        for r in 0..self.rows {
            let row = &self.idx[self.offsets[r] as usize..self.offsets[r + 1] as usize];
            for &s in row {
                out.idx[fill[s as usize] as usize] = r as u32;
                fill[s as usize] += 1;
            }
        }
    }

    pub fn nnz(&self) -> usize {
        self.idx.len()
    }
}

/// Per-actor ground truth and frame used by the loss, all `[N, ...]` over the batch's actors.
pub struct LossInputs<T> {
    /// [N, 2] actor centres (agent frame of its scenario): added to the regressed offsets.
    pub ctrs: T,
    /// [N, 6] per actor: rot (row-major 2×2) then orig of its scenario.
    pub frames: T,
    /// [N, T_pred, 2] world-frame ground truth.
    pub gt: T,
    /// [N, T_pred] 1.0 where valid.
    pub has: T,
}

/// Work of one kernel family (one shader file) over an interval: dispatches, FLOPs and the
/// bytes of the bound ranges (each read or written once: the compulsory traffic).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct FamilyCount {
    pub family: String,
    pub dispatches: u64,
    pub flops: f64,
    pub bytes: f64,
}

/// What a recording backend did, counted where it happened (running totals; `delta` gives an
/// interval's). Times are host seconds on the calling thread.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct BackendCounters {
    pub dispatches: u64,
    pub copies: u64,
    pub copy_bytes: u64,
    pub clears: u64,
    pub clear_bytes: u64,
    pub submissions: u64,
    /// Times the host waited for the device (read-backs and syncs).
    pub blocking_waits: u64,
    pub upload_writes: u64,
    pub upload_bytes: u64,
    /// Dispatches of the queued parameter-gradient sums (one per step when nothing reads a
    /// pending sum before the optimizer).
    pub deferred_flushes: u64,
    /// Bind groups created (a cached one is reused across steps).
    pub bind_groups_created: u64,
    /// Recording dispatches and commands (bind groups, parameters, encoding).
    pub record_s: f64,
    /// Inside the queue's submit call.
    pub submit_s: f64,
    /// Waiting for the device.
    pub wait_s: f64,
    pub families: Vec<FamilyCount>,
}

impl BackendCounters {
    /// `self − earlier`.
    pub fn delta(&self, earlier: &BackendCounters) -> BackendCounters {
        BackendCounters {
            dispatches: self.dispatches - earlier.dispatches,
            copies: self.copies - earlier.copies,
            copy_bytes: self.copy_bytes - earlier.copy_bytes,
            clears: self.clears - earlier.clears,
            clear_bytes: self.clear_bytes - earlier.clear_bytes,
            submissions: self.submissions - earlier.submissions,
            blocking_waits: self.blocking_waits - earlier.blocking_waits,
            upload_writes: self.upload_writes - earlier.upload_writes,
            upload_bytes: self.upload_bytes - earlier.upload_bytes,
            deferred_flushes: self.deferred_flushes - earlier.deferred_flushes,
            bind_groups_created: self.bind_groups_created - earlier.bind_groups_created,
            record_s: self.record_s - earlier.record_s,
            submit_s: self.submit_s - earlier.submit_s,
            wait_s: self.wait_s - earlier.wait_s,
            families: self
                .families
                .iter()
                .zip(&earlier.families)
                .map(|(a, b)| FamilyCount {
                    family: a.family.clone(),
                    dispatches: a.dispatches - b.dispatches,
                    flops: a.flops - b.flops,
                    bytes: a.bytes - b.bytes,
                })
                .collect(),
        }
    }
}

/// What a guarded Adam step found, as indices into the parameter list: the first tensor
/// whose gradient, updated parameter or updated second moment holds a NaN or ±Inf.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct UpdateCheck {
    pub grad: Option<usize>,
    pub param: Option<usize>,
    pub moment: Option<usize>,
}

/// A proposed Adam step (`AdamOps::adam_propose`): the state after the update and what the
/// checks found. Nothing is replaced until the caller takes it: dropping it leaves the
/// state before the step, bit for bit.
pub struct AdamProposal<T> {
    pub params: Vec<T>,
    pub m: Vec<T>,
    pub v: Vec<T>,
    /// The loss terms when the caller passed them, read back with the checks.
    pub terms: Option<Vec<f32>>,
    pub check: UpdateCheck,
}

/// Hyper-parameters of the LaneGCN loss. The constants are held in f64 so that an f64 backend
/// uses the exact decimal values; each backend rounds them to its own scalar type.
#[derive(Clone, Copy, Debug)]
pub struct LossParams {
    pub num_modes: usize,
    pub pred_steps: usize,
    pub cls_coef: f64,
    pub reg_coef: f64,
    pub mgn: f64,
    pub cls_th: f64,
    pub cls_ignore: f64,
}

/// Adam hyper-parameters for one step.
#[derive(Clone, Copy, Debug)]
pub struct AdamParams {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// 1-based step count (for bias correction), 64-bit like the checkpoint's.
    pub step: u64,
}

impl AdamParams {
    /// (1 − β1ᵗ, 1 − β2ᵗ) in f64: every backend rounds the step size and √(1 − β2ᵗ) from
    /// these same values, so their Adam steps agree bit for bit.
    ///
    /// `powi` takes an i32: beyond that the power is taken with `powf`, where βᵗ has long
    /// underflowed to 0 (a step cut to 32 bits would wrap to 0 and give 1 − β⁰ = 0, a
    /// division by zero). Step 0 is treated as step 1 for the same reason.
    pub fn bias_corrections(&self) -> (f64, f64) {
        let t = self.step.max(1);
        let pow = |b: f32| match i32::try_from(t) {
            Ok(t) => (b as f64).powi(t),
            Err(_) => (b as f64).powf(t as f64),
        };
        (1.0 - pow(self.beta1), 1.0 - pow(self.beta2))
    }
}

/// Where a backward puts the gradient of its input x.
///
/// An enum rather than `need_dx: bool` plus `acc: Option<T>`: the pair has a fourth state
/// (no dx wanted, yet an accumulator given) that means nothing; these are the three cases the
/// tape has. The rule: a backward whose input may need no gradient takes `DxInto`; one whose
/// input always needs it (GroupNorm's, a gather-sum's) takes `acc: Option<T>`, the `New`/`Add`
/// pair without the meaningless `Skip`.
#[derive(Clone, Debug)]
pub enum DxInto<T> {
    /// x needs no gradient: dx is not computed.
    Skip,
    /// dx in a new tensor.
    New,
    /// dx added to `acc`, the gradient of x collected so far (x has several uses): the result
    /// is bit for bit `add_n(&[acc, dx])`. A backend may add in the product's epilogue, in
    /// place, when it holds the only reference to `acc` (the GPU does, saving the add dispatch
    /// and a tensor).
    Add(T),
}

impl<T> DxInto<T> {
    /// Whether a dx is asked for (`New` or `Add`).
    pub fn wanted(&self) -> bool {
        !matches!(self, DxInto::Skip)
    }

    /// (dx wanted, accumulator): the form a launcher with an optional accumulator takes.
    pub fn split(self) -> (bool, Option<T>) {
        match self {
            DxInto::Skip => (false, None),
            DxInto::New => (true, None),
            DxInto::Add(acc) => (true, Some(acc)),
        }
    }
}

/// Gradients of `linear_backward`.
#[derive(Clone, Debug)]
pub struct LinearGrads<T> {
    /// dx[N, I], unless `DxInto::Skip`.
    pub dx: Option<T>,
    /// dw[O, I].
    pub dw: T,
    /// db[O] when the layer has a bias.
    pub db: Option<T>,
}

/// Gradients of `conv1d_backward`.
#[derive(Clone, Debug)]
pub struct Conv1dGrads<T> {
    /// dx[N, T, Ci], unless `DxInto::Skip`.
    pub dx: Option<T>,
    /// dw[Co, Ci, K].
    pub dw: T,
}

/// Gradients of `group_norm_backward`.
#[derive(Clone, Debug)]
pub struct GroupNormGrads<T> {
    /// dx (added to the accumulator when one was given).
    pub dx: T,
    pub dgamma: T,
    pub dbeta: T,
    /// The residual's gradient (the masked dy), when asked for.
    pub dres: Option<T>,
}

/// Gradients of `lane_conv_backward`.
#[derive(Clone, Debug)]
pub struct LaneConvGrads<T> {
    /// dx[M, C], unless `DxInto::Skip`.
    pub dx: Option<T>,
    /// dW for each of the weights, in their order.
    pub dws: Vec<T>,
}
