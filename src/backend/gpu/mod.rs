//! The GPU backend (wgpu + WGSL kernels in `shaders/`).
//!
//! Every op records compute dispatches into a pending command list (`runtime`); nothing is
//! submitted until a download (or the per-submission parameter arena fills), so a training
//! step is a handful of submissions. Tensors are pooled buffers (see `pool`), pipelines are
//! compiled once per (shader, entry point), and every reduction has a fixed order: no float
//! atomics, so repeating a step on the same adapter is bit-identical.
//!
//! One file per kernel family, beside its WGSL file: `matmul`, `conv1d`, `norm`,
//! `elementwise`, `laneconv`, `loss`, `adam`, each with its op family's trait impl
//! (`MatmulOps` in matmul.rs, ...); `shader` holds the sources, their prelude and the typed
//! kernel interfaces, `tensor` and `cmd` the tensors and the recorded commands (leaf modules
//! the runtime and the recording share). This file holds the tensor ops (`TensorOps`), the
//! gradient-destination helper of the backwards and the kernel lists.

mod adam;
mod arena;
mod bind;
mod cmd;
mod context;
mod conv1d;
mod counters;
mod deferred;
mod deferred_queue;
mod elementwise;
mod gemm_tiles;
mod lane_plan;
pub(crate) mod lane_tables;
mod laneconv;
mod loss;
mod matmul;
mod norm;
mod pipeline;
mod pool;
mod runtime;
mod shader;
mod tensor;
mod timing;
mod tuning;

pub use context::{list_adapters, select_adapter, AdapterSummary, GpuContext};
pub use lane_plan::{k_ranges, lane_plan, LanePlan};
pub use laneconv::GpuRels;
pub use pool::{size_class, PoolStats};
pub use runtime::{memory_budget_from_env, parse_bytes, GpuBackend, GpuIdx, GpuTensor};
pub use shader::{
    prelude, GemmTile, Kernel, Params, ParamsLayout, Shader, Slot, SHARED_CONSTS, WG,
};
pub use timing::{timestamps_plausible, KernelTiming};
pub use tuning::{GemmChoice, NormChoice};

use crate::backend::{BackendCounters, TensorOps};
use std::sync::Arc;

impl GpuBackend {
    /// Run a backward launcher with its parameter-gradient outputs (allocated under
    /// `labels`, in order) redirected into the destinations `write_grads_into` set, then make
    /// sure each returned gradient is its destination (a copy where the launcher allocated
    /// under another label): the result is the same either way.
    fn with_dests<R>(
        &mut self,
        labels: &[&'static str],
        f: impl FnOnce(&mut Self) -> R,
        outs: impl FnOnce(&mut R) -> Vec<&mut GpuTensor>,
    ) -> R {
        let dests = std::mem::take(&mut self.grad_dests);
        self.redirect = labels
            .iter()
            .zip(&dests)
            .filter_map(|(l, d)| d.clone().map(|d| (*l, d)))
            .collect();
        let mut r = f(self);
        self.redirect.clear();
        for (o, d) in outs(&mut r).into_iter().zip(dests) {
            if let Some(d) = d {
                self.place(o, d);
            }
        }
        r
    }

    /// Make `out` the tensor `dest` (copying it there unless it already is).
    fn place(&mut self, out: &mut GpuTensor, dest: GpuTensor) {
        if !(Arc::ptr_eq(&out.buf, &dest.buf) && out.off == dest.off) {
            assert_eq!(out.len(), dest.len(), "gradient destination size");
            self.copy_range(&out.buf, out.off, &dest.buf, dest.off, out.len() as u64 * 4);
        }
        *out = GpuTensor {
            shape: out.shape.clone(),
            ..dest
        };
    }
}

/// Every kernel the backend launches, with its storage bindings (checked against the WGSL by
/// `tests/gpu/gpu_shaders.rs`).
pub fn kernels() -> Vec<&'static Kernel> {
    [
        matmul::KERNELS,
        conv1d::KERNELS,
        norm::KERNELS,
        elementwise::KERNELS,
        laneconv::KERNELS,
        loss::KERNELS,
        adam::KERNELS,
    ]
    .concat()
}

/// The Rust layout of every shader's `Params` struct, one per shader.
pub fn params_layouts() -> Vec<&'static ParamsLayout> {
    vec![
        &<matmul::MatmulParams as Params>::LAYOUT,
        &<conv1d::Conv1dParams as Params>::LAYOUT,
        &<norm::NormParams as Params>::LAYOUT,
        &<elementwise::EwParams as Params>::LAYOUT,
        &<laneconv::LaneconvParams as Params>::LAYOUT,
        &<loss::LossKernelParams as Params>::LAYOUT,
        &<adam::AdamKernelParams as Params>::LAYOUT,
    ]
}

impl TensorOps for GpuBackend {
    type T = GpuTensor;
    type I = GpuIdx;
    type R = GpuRels;
    fn sync(&mut self) {
        GpuBackend::sync(self)
    }
    fn device_bytes(&self) -> Option<u64> {
        Some(self.pool_stats().peak_held_bytes)
    }
    fn dispatch_stats(&self) -> Option<(u64, f64)> {
        let c = &self.counters;
        Some((c.dispatches, c.record_ns as f64 * 1e-9))
    }
    fn counters(&self) -> Option<BackendCounters> {
        Some(GpuBackend::counters(self))
    }
    fn poison(&mut self, why: &str) {
        GpuBackend::poison(self, why)
    }
    fn upload_arena(
        &mut self,
        data: &[&[f32]],
        shapes: &[Vec<usize>],
        order: &[usize],
    ) -> Vec<GpuTensor> {
        self.upload_arena_views(data, shapes, order)
    }
    fn grad_arena(&mut self, params: &[GpuTensor]) -> Option<Vec<GpuTensor>> {
        self.grad_arena_views(params)
    }
    fn write_grads_into(&mut self, dests: Vec<Option<GpuTensor>>) {
        self.grad_dests = dests;
    }
    fn name(&self) -> String {
        let sw = if self.ctx.is_software {
            ", software"
        } else {
            ""
        };
        format!(
            "gpu ({}, {:?}{sw})",
            self.ctx.info.name, self.ctx.info.backend
        )
    }
    fn shape<'a>(&self, t: &'a GpuTensor) -> &'a [usize] {
        t.shape()
    }
    fn upload(&mut self, data: &[f32], shape: &[usize]) -> GpuTensor {
        self.upload_f32(data, shape)
    }
    fn upload_idx(&mut self, data: &[u32]) -> GpuIdx {
        self.upload_u32(data)
    }
    /// One pooled buffer and one write for the whole batch, each tensor and index list a
    /// view at a storage-offset-aligned start (at least one element each, so an empty list
    /// still binds inside the buffer). A batch of the same sizes gets the same buffer back
    /// from the pool, so the dispatches that read it hit the bind-group cache.
    fn upload_batch(
        &mut self,
        tensors: &[(&[f32], &[usize])],
        idx: &[&[u32]],
    ) -> (Vec<GpuTensor>, Vec<GpuIdx>) {
        let align = self.align_elems();
        let lens: Vec<usize> = tensors
            .iter()
            .map(|(d, s)| {
                assert_eq!(
                    d.len(),
                    s.iter().product::<usize>(),
                    "upload: data vs shape {s:?}"
                );
                d.len()
            })
            .chain(idx.iter().map(|d| d.len()))
            .collect();
        let mut starts = Vec::with_capacity(lens.len());
        let mut total = 0usize;
        for &n in &lens {
            self.check_size(n as u64 * 4, "batch tensor", &[n]);
            starts.push(total);
            total += n.max(1).div_ceil(align) * align;
        }
        if total as u64 * 4 > self.limits.max_buffer_size {
            let ts = tensors.iter().map(|(d, s)| self.upload_f32(d, s)).collect();
            let is = idx.iter().map(|d| self.upload_u32(d)).collect();
            return (ts, is);
        }
        let buf = self.pool_get(total as u64 * 4, false);
        // Each part and the zeros after it, packed straight into the staging memory.
        let parts: Vec<&[u8]> = tensors
            .iter()
            .map(|(d, _)| bytemuck::cast_slice::<f32, u8>(d))
            .chain(idx.iter().map(|d| bytemuck::cast_slice::<u32, u8>(d)))
            .collect();
        let ends: Vec<usize> = starts[1..].iter().copied().chain([total]).collect();
        self.write_with(&buf, total as u64 * 4, |view| {
            for ((part, &s), &e) in parts.iter().zip(&starts).zip(&ends) {
                let (s, e) = (s * 4, e * 4);
                view.slice(s..s + part.len()).copy_from_slice(part);
                view.slice(s + part.len()..e).fill(0);
            }
        });
        let ts = tensors
            .iter()
            .zip(&starts)
            .map(|((_, s), &st)| GpuTensor {
                buf: buf.clone(),
                off: st as u64 * 4,
                shape: s.to_vec(),
            })
            .collect();
        let is = idx
            .iter()
            .zip(&starts[tensors.len()..])
            .map(|(d, &st)| GpuIdx {
                buf: buf.clone(),
                off: st as u64 * 4,
                len: d.len(),
            })
            .collect();
        (ts, is)
    }
    fn download(&mut self, t: &GpuTensor) -> Vec<f32> {
        self.download_f32(t)
    }
    fn zeros(&mut self, shape: &[usize]) -> GpuTensor {
        self.zeroed(shape)
    }
    fn reshape(&mut self, t: &GpuTensor, shape: &[usize]) -> GpuTensor {
        t.reshaped(shape)
    }
}
