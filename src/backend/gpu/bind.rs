//! Recording a dispatch: its parameters in a slot of the uniform arena, its bind group, and
//! the command. Both are cached across steps: a training step launches the same kernels on
//! the same pooled buffers with the same parameters every time, so after the first step a
//! launch is two hash look-ups and no device call.
//!
//! Design rule: a parameter slot holds one set of words for as long as the table lives (the
//! words are the key), so no later dispatch can overwrite a slot a pending one reads; when
//! the table fills, the pending work is submitted and the slots start over (queue writes
//! are ordered after the submissions before them). A bind group names no slot (the slot is
//! the uniform's dynamic offset) and binds each buffer from the view's offset to its end, so
//! its key is the pipeline and the pooled buffers: batches of other shapes that get the same
//! buffers from the pool (same size classes) reuse it. A bind group keeps its buffers alive,
//! so the group cache starts over when the pool evicts buffers, and past `MAX_GROUPS`.

use super::cmd::{Arg, Cmd, GroupKey, Pipe, Words, MAX_GROUPS, MAX_SLOTS, PARAM_WORDS};
use super::counters::flops;
use super::runtime::GpuBackend;
use super::shader::{Kernel, Params};
use std::num::NonZeroU64;
use std::sync::Arc;

impl GpuBackend {
    /// The slot holding `words`, written at the next submission if new.
    fn param_slot(&mut self, words: Words) -> u32 {
        if let Some(&s) = self.bind.slots.get(&words) {
            return s;
        }
        if self.bind.slots.len() >= MAX_SLOTS {
            // The pending dispatches read the current slots: submit them (with their
            // parameter writes) before slots are handed out again.
            // Bind groups stay: the slot is their dynamic offset, not part of them.
            self.flush();
            self.bind.slots.clear();
        }
        let s = self.bind.slots.len() as u32;
        self.bind.slots.insert(words, s);
        self.bind.pending.push((s, words));
        s
    }

    /// Record one dispatch of `k` with its `Params` and one buffer per slot, in slot order.
    /// Zero-size grids are skipped (nothing to compute).
    pub(super) fn launch<P: Params>(
        &mut self,
        k: &'static Kernel,
        params: &P,
        args: &[Arg],
        groups: [u32; 3],
    ) {
        assert!(
            P::LAYOUT.shader == k.shader && args.len() == k.slots.len(),
            "{}: launched with {:?} parameters and {} buffers for {} slots",
            k.entry,
            P::LAYOUT.shader,
            args.len(),
            k.slots.len()
        );
        if groups.contains(&0) {
            return;
        }
        self.check_poisoned();
        // A queued parameter-gradient sum writes a range this dispatch binds: record it first.
        for a in args {
            if let Arg::T(t) = a {
                self.touch(&t.buf, t.off, t.len() as u64 * 4);
            }
        }
        if self.pending_dispatches >= self.flush_at() {
            self.flush();
        }
        let t0 = std::time::Instant::now();
        let evicted = self.pool_stats().evicted_bytes;
        if evicted != self.bind.evicted_seen || self.bind.groups.len() >= MAX_GROUPS {
            self.bind.evicted_seen = evicted;
            self.bind.groups.clear();
        }
        let pipe = self.pipe(k);
        let words: &[u32] = bytemuck::cast_slice(bytemuck::bytes_of(params));
        let mut padded = [0u32; PARAM_WORDS];
        padded[..words.len()].copy_from_slice(words);
        let slot = self.param_slot(padded);
        let mut bufs = Vec::with_capacity(args.len());
        let mut bytes = 0u64;
        for a in args {
            let (buffer, offset, size) = match a {
                Arg::T(t) => (t.buf.raw(), t.off, t.len() as u64 * 4),
                Arg::I(t) => (t.buf.raw(), t.off, t.len as u64 * 4),
                Arg::Unused => (&self.dummy, 0, 16),
            };
            if !matches!(a, Arg::Unused) {
                bytes += size;
            }
            // Bound from the view's offset to the buffer's end: the kernels take their
            // extents from the parameters, so the binding (and the cached group) depends on
            // the pooled buffer and the offset only, not on this batch's sizes.
            bufs.push((buffer.clone(), offset, buffer.size() - offset));
        }
        let key = GroupKey {
            pipe: Arc::as_ptr(&pipe) as usize,
            bufs,
        };
        let bg = match self.bind.groups.get(&key) {
            Some(bg) => bg.clone(),
            None => {
                let bg = self.create_group(&pipe, k, &key);
                self.bind.groups.insert(key, bg.clone());
                bg
            }
        };
        self.cmds.push(Cmd::Dispatch {
            pipe,
            bg,
            param_off: (slot as u64 * self.param_stride) as u32,
            groups,
            label: k.entry,
        });
        self.pending_dispatches += 1;
        let f = flops(k, &P::LAYOUT, &padded);
        self.counters.add_dispatch(k, f, bytes);
        self.counters.record_ns += t0.elapsed().as_nanos() as u64;
    }

    fn create_group(&mut self, pipe: &Pipe, k: &Kernel, key: &GroupKey) -> wgpu::BindGroup {
        self.counters.bind_groups_created += 1;
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &self.param_buf,
                offset: 0,
                size: NonZeroU64::new((PARAM_WORDS * 4) as u64),
            }),
        }];
        for (s, (buffer, offset, size)) in k.slots.iter().zip(&key.bufs) {
            entries.push(wgpu::BindGroupEntry {
                binding: s.binding,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer,
                    offset: *offset,
                    size: NonZeroU64::new(*size),
                }),
            });
        }
        self.ctx
            .device
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: None,
                layout: &pipe.layout,
                entries: &entries,
            })
    }

    /// Upload the parameter slots written since the last submission (before it).
    pub(super) fn stage_params(&mut self) {
        if self.bind.pending.is_empty() {
            return;
        }
        let pending = std::mem::take(&mut self.bind.pending);
        let stride_words = (self.param_stride / 4) as usize;
        // Runs of consecutive slots go up in one write each (new slots are numbered in order).
        let mut i = 0;
        while i < pending.len() {
            let mut j = i + 1;
            while j < pending.len() && pending[j].0 == pending[j - 1].0 + 1 {
                j += 1;
            }
            let mut staged = vec![0u32; (j - i) * stride_words];
            for (s, (_, w)) in staged.chunks_mut(stride_words).zip(&pending[i..j]) {
                s[..PARAM_WORDS].copy_from_slice(w);
            }
            let off = pending[i].0 as u64 * self.param_stride;
            let bytes: &[u8] = bytemuck::cast_slice(&staged);
            self.ctx.queue.write_buffer(&self.param_buf, off, bytes);
            self.counters.upload_writes += 1;
            self.counters.upload_bytes += bytes.len() as u64;
            i = j;
        }
    }

    /// A launch over `n` outputs, one invocation each.
    pub(super) fn ew<P: Params>(&mut self, k: &'static Kernel, n: usize, p: &P, args: &[Arg]) {
        let grid = self.grid1(n);
        self.launch(k, p, args, grid);
    }
}
