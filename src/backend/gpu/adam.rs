//! Adam (adam.wgsl, the arithmetic of torch.optim.Adam as the CPU's adam_step), the
//! optimizer's arenas, and the training guard's non-finite check (its per-tensor kernels are
//! in elementwise.wgsl).
//!
//! Design rule: parameters, gradients and the moments [m | v] are each one buffer (an arena)
//! with the tensors as views, laid out in the model's placement order (`upload_arena`). The
//! training step's update (`adam_propose`) is one pass over the arenas, out of place into the
//! other buffer of a ping-pong pair, that also flags every tensor with a non-finite gradient,
//! parameter or second moment; one more dispatch reduces the flags to three words, which
//! come back with the loss terms in one small read. Taking the proposal is swapping views; a
//! rejected step leaves the old buffers untouched, bit for bit, without a copy. The bias
//! corrections are folded on the host in f64 exactly as the CPU does, so each element follows
//! the same f32 operation sequence and every path is bit-identical to the per-tensor loop.

use super::elementwise::{ew_params, NON_FINITE_FLAG, NON_FINITE_FLAGS_PACKED};
use super::runtime::{GpuBackend, GpuIdx, GpuTensor};
use super::shader::{kernel, params, Kernel};
use crate::backend::prelude::*;
use crate::backend::AdamParams;
use crate::backend::AdamProposal;
use std::sync::Arc;

params!(AdamKernelParams for Adam {
    n: u32,
    step_size: f32,
    bc2_sqrt: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    tensors: u32,
});

const ADAM_STEP: Kernel = kernel!(Adam, adam_step, [grad: 1 r, param: 2 rw, m: 3 rw, v: 4 rw]);
pub(super) const ADAM_GUARDED: Kernel = kernel!(Adam, adam_guarded, [
    grad: 1 r, param_in: 5 r, mom: 6 r, param_out: 7 rw, mom_out: 8 rw, flags: 9 rw, starts: 10 r,
]);
pub(super) const ADAM_FLAGS_FIRST: Kernel =
    kernel!(Adam, adam_flags_first, [flags: 9 rw, status: 11 rw]);

pub(super) const KERNELS: &[&Kernel] = &[&ADAM_STEP, &ADAM_GUARDED, &ADAM_FLAGS_FIRST];

impl AdamKernelParams {
    /// Bias corrections in f64 then rounded, exactly as the CPU step.
    pub(super) fn new(n: usize, p: &AdamParams) -> Self {
        let (bc1, bc2) = p.bias_corrections();
        AdamKernelParams {
            n: n as u32,
            step_size: (p.lr as f64 / bc1) as f32,
            bc2_sqrt: bc2.sqrt() as f32,
            beta1: p.beta1,
            beta2: p.beta2,
            eps: p.eps,
            tensors: 0,
        }
    }
}

impl GpuBackend {
    /// The packed layout of tensors of these lengths: each starts on the storage-offset
    /// alignment (so a view binds on its own); returns (element starts, total elements).
    fn arena_layout(&self, lens: &[usize]) -> (Vec<usize>, usize) {
        let align = (self.limits.min_storage_buffer_offset_alignment as usize / 4).max(1);
        let mut starts = Vec::with_capacity(lens.len() + 1);
        let mut at = 0usize;
        for &n in lens {
            starts.push(at);
            at += n.div_ceil(align) * align;
        }
        starts.push(at);
        (starts, at)
    }

    /// Whether `ts` are exactly the views of one arena in this layout, held by nothing else.
    fn is_packed(ts: &[GpuTensor], starts: &[usize]) -> bool {
        let Some(first) = ts.first() else {
            return true;
        };
        Arc::strong_count(&first.buf) == ts.len()
            && ts
                .iter()
                .zip(starts)
                .all(|(t, &st)| Arc::ptr_eq(&t.buf, &first.buf) && t.off == st as u64 * 4)
    }

    /// A fresh arena (zeroed, so padding stays 0) holding copies of `ts` in this layout.
    fn pack_copy(&mut self, ts: &[&GpuTensor], starts: &[usize], total: usize) -> GpuTensor {
        let arena = self.zeroed(&[total]);
        for (t, &st) in ts.iter().zip(starts) {
            let bytes = t.len() as u64 * 4;
            self.copy_range(&t.buf, t.off, &arena.buf, st as u64 * 4, bytes);
        }
        arena
    }

    /// Makes `ts` views of one arena of their own (copying them there unless they already
    /// are), so that one dispatch can update them all in place.
    fn pack_in_place(&mut self, ts: &mut [GpuTensor], starts: &[usize], total: usize) -> GpuTensor {
        if !Self::is_packed(ts, starts) {
            let refs: Vec<&GpuTensor> = ts.iter().collect();
            let arena = self.pack_copy(&refs, starts, total);
            for (t, &st) in ts.iter_mut().zip(starts) {
                *t = GpuTensor {
                    buf: arena.buf.clone(),
                    off: st as u64 * 4,
                    shape: t.shape.clone(),
                };
            }
        }
        GpuTensor {
            buf: ts[0].buf.clone(),
            off: 0,
            shape: vec![total],
        }
    }

    /// The device copy of a layout's table (uploaded once per layout).
    pub(super) fn starts_on_device(&mut self, starts: &[u32]) -> GpuIdx {
        if let Some((s, d)) = &self.arena_starts {
            if s == starts {
                return d.clone();
            }
        }
        let d = self.upload_u32(starts);
        self.arena_starts = Some((starts.to_vec(), d.clone()));
        d
    }

    /// Whether the packed path applies: a few tensors or more, and the arena fits a binding.
    fn packable(&self, lens: &[usize]) -> Option<(Vec<usize>, usize)> {
        let (starts, total) = self.arena_layout(lens);
        let fits = total > 0 && total as u64 * 4 <= self.max_binding() && total < u32::MAX as usize;
        (lens.len() > 1 && fits).then_some((starts, total))
    }
}

impl AdamOps for GpuBackend {
    /// One flag kernel (or one per tensor) and one small read-back, instead of downloading
    /// every gradient.
    /// One flag kernel per tensor (or one over the packed copy of all) and one small
    /// read-back (a flag per tensor), instead of downloading every gradient.
    fn first_non_finite(&mut self, xs: &[&GpuTensor]) -> Option<usize> {
        if xs.is_empty() {
            return None;
        }
        let lens: Vec<usize> = xs.iter().map(|x| x.len()).collect();
        // Zeroed, so the flags of empty tensors (no dispatch) read as finite.
        let flags = self.zeroed(&[xs.len()]);
        if let Some((starts, total)) = self.packable(&lens) {
            // All tensors in one arena (padding zero), one dispatch flags the tensor of every
            // non-finite element.
            let arena = self.pack_copy(xs, &starts, total);
            let st: Vec<u32> = starts.iter().map(|&x| x as u32).collect();
            let st = self.starts_on_device(&st);
            let p = ew_params(total, &[xs.len()]);
            let args = [(&arena).into(), (&flags).into(), (&st).into()];
            self.ew(&NON_FINITE_FLAGS_PACKED, total, &p, &args);
        } else {
            for (i, x) in xs.iter().enumerate() {
                if x.is_empty() {
                    continue;
                }
                // One workgroup strides over the whole tensor.
                let p = ew_params(x.len(), &[i]);
                self.launch(
                    &NON_FINITE_FLAG,
                    &p,
                    &[(*x).into(), (&flags).into()],
                    [1, 1, 1],
                );
            }
        }
        self.download_f32(&flags).iter().position(|&f| f != 0.0)
    }
    fn adam_propose(
        &mut self,
        params: &[GpuTensor],
        grads: &[GpuTensor],
        m: &[GpuTensor],
        v: &[GpuTensor],
        p: &AdamParams,
        terms: Option<&GpuTensor>,
    ) -> AdamProposal<GpuTensor> {
        // The queued parameter-gradient sums first (launches would also see them pending).
        self.flush_deferred();
        self.adam_propose_arenas(params, grads, m, v, p, terms)
    }
    fn adam_step(
        &mut self,
        param: &mut GpuTensor,
        grad: &GpuTensor,
        m: &mut GpuTensor,
        v: &mut GpuTensor,
        p: &AdamParams,
    ) {
        assert!(
            param.len() == grad.len() && m.len() == grad.len() && v.len() == grad.len(),
            "adam_step shapes"
        );
        self.make_unique(param);
        self.make_unique(m);
        self.make_unique(v);
        let n = grad.len();
        let args = [grad.into(), (&*param).into(), (&*m).into(), (&*v).into()];
        self.ew(&ADAM_STEP, n, &AdamKernelParams::new(n, p), &args);
    }
    /// One dispatch for every parameter (see `adam_step_all`), bit-identical to the loop.
    /// One dispatch for every parameter: params, m and v become views of one arena each (on
    /// the first call, or when something else shares their buffers), the gradients are copied
    /// into one arena, and adam.wgsl runs over all of it. Elementwise the same arithmetic as
    /// `adam_step`, so the result is bit-identical to the per-tensor loop.
    fn adam_step_all(
        &mut self,
        params: &mut [GpuTensor],
        grads: &[GpuTensor],
        m: &mut [GpuTensor],
        v: &mut [GpuTensor],
        p: &AdamParams,
    ) {
        let n = params.len();
        assert!(
            grads.len() == n && m.len() == n && v.len() == n,
            "adam_step_all: {n} params, {} grads, {} m, {} v",
            grads.len(),
            m.len(),
            v.len()
        );
        let lens: Vec<usize> = params.iter().map(|t| t.len()).collect();
        for (i, &l) in lens.iter().enumerate() {
            assert!(
                grads[i].len() == l && m[i].len() == l && v[i].len() == l,
                "adam_step_all shapes of tensor {i}"
            );
        }
        let Some((starts, total)) = self.packable(&lens) else {
            for i in 0..n {
                self.adam_step(&mut params[i], &grads[i], &mut m[i], &mut v[i], p);
            }
            return;
        };
        let pa = self.pack_in_place(params, &starts, total);
        let ma = self.pack_in_place(m, &starts, total);
        let va = self.pack_in_place(v, &starts, total);
        let grefs: Vec<&GpuTensor> = grads.iter().collect();
        let ga = self.pack_copy(&grefs, &starts, total);
        let args = [(&ga).into(), (&pa).into(), (&ma).into(), (&va).into()];
        self.ew(&ADAM_STEP, total, &AdamKernelParams::new(total, p), &args);
    }
}
