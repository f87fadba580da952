//! The runtime of the GPU backend: tensors, the pending command list and its submission
//! (`flush`), read-back and uploads, copies, pooled allocation and the grid helpers.
//! Recording a dispatch is in `bind`, pipelines in `pipeline`, timestamps in `timing`.
//!
//! Design rule: every op records compute dispatches into a pending command list. The first
//! submission of a step goes out after `FIRST_FLUSH` dispatches, so the GPU starts while the
//! host records the rest; later ones double up to `FLUSH_EVERY`; a read-back submits the
//! rest. A launch names a `Kernel` (its storage bindings in launch order, see `shader`) and a
//! typed `Params` struct; the bind group layout is built from the kernel's spec, so no call
//! site numbers a binding.

use super::cmd::{BindCache, Cmd, Pipe, MAX_SLOTS, PARAM_WORDS};
use super::context::GpuContext;
use super::counters::Counters;
use super::pool::{Pool, PoolBuf, PoolStats};
use super::shader::{Shader, WG};
use super::tensor::span_of;
pub use super::tensor::{GpuIdx, GpuTensor};
use super::tuning::Tuning;
use std::collections::HashMap;
use std::sync::Arc;

/// Dispatches in the first submission after the host waited for the device (a step's
/// start): the GPU starts on them while the host records the rest.
const FIRST_FLUSH: usize = 24;
/// The most dispatches per submission (each later one doubles the last, up to this).
const FLUSH_EVERY: usize = 256;
/// With timing, one timestamp pair per dispatch: 4096 queries per set.
const MAX_TIMED: usize = 2048;

/// `LANEGCN_GPU_MEMORY`: the pool's memory budget in bytes, with an optional K/M/G suffix
/// (powers of 1024), e.g. `6G`; unset, empty or unreadable: none (a warning for the latter).
pub fn memory_budget_from_env() -> Option<u64> {
    let v = std::env::var("LANEGCN_GPU_MEMORY").ok()?;
    let parsed = parse_bytes(&v);
    if parsed.is_none() && !v.trim().is_empty() {
        eprintln!("warning: LANEGCN_GPU_MEMORY={v} is not a size like 6G or 6000M; ignored");
    }
    parsed
}

/// `123`, `512K`, `6000M`, `6G`, `1.5G` (case-insensitive, an optional trailing `B`/`iB`).
pub fn parse_bytes(s: &str) -> Option<u64> {
    let t = s.trim().to_ascii_uppercase();
    let t = t.trim_end_matches("IB").trim_end_matches('B');
    let (num, mul) = match t.chars().last()? {
        'K' => (&t[..t.len() - 1], 1u64 << 10),
        'M' => (&t[..t.len() - 1], 1 << 20),
        'G' => (&t[..t.len() - 1], 1 << 30),
        'T' => (&t[..t.len() - 1], 1 << 40),
        _ => (t, 1),
    };
    let x: f64 = num.trim().parse().ok()?;
    (x.is_finite() && x > 0.0).then_some((x * mul as f64) as u64)
}

pub struct GpuBackend {
    pub(super) ctx: Arc<GpuContext>,
    /// The device's limits (what the grids and bindings may use).
    pub(super) limits: wgpu::Limits,
    pool: Pool,
    pub(super) modules: HashMap<Shader, wgpu::ShaderModule>,
    pub(super) pipes: HashMap<(Shader, &'static str), Arc<Pipe>>,
    pub(super) cmds: Vec<Cmd>,
    /// Dispatches in `cmds`, and the count at which the next submission goes out.
    pub(super) pending_dispatches: usize,
    next_flush: usize,
    pub(super) bind: BindCache,
    pub(super) param_buf: wgpu::Buffer,
    /// Bytes between parameter slots (the uniform offset alignment, at least one slot).
    pub(super) param_stride: u64,
    pub(super) dummy: wgpu::Buffer,
    pub(super) timing: bool,
    /// The adapter's timestamps proved unusable (see `add_timings`).
    pub(super) timestamps_broken: bool,
    pub(super) timings: HashMap<&'static str, (u64, f64)>,
    /// A lower binding limit than the adapter's, if set (`set_binding_limit`).
    binding_limit: Option<u64>,
    /// What was recorded, submitted and waited for (`TensorOps::counters`).
    pub(super) counters: Counters,
    /// The element starts of the packed layout last used (in placement order, then the
    /// total) and the same on the device, for the guard's binary search.
    pub(super) arena_starts: Option<(Vec<u32>, GpuIdx)>,
    /// Outputs the running backward call writes into instead of fresh tensors, by the label
    /// its launcher allocates them under (see `write_grads_into`).
    pub(super) redirect: Vec<(&'static str, GpuTensor)>,
    /// The parameter-gradient destinations set by `write_grads_into` for the next backward.
    pub(super) grad_dests: Vec<Option<GpuTensor>>,
    /// The gradient arena of the running step (`grad_arena`).
    pub(super) grad_home: Option<std::sync::Weak<PoolBuf>>,
    /// Set by a device fault: every later call fails with this message.
    pub(super) poisoned: Option<String>,
    /// Kernel choices (tuning.rs).
    pub(super) tuning: Tuning,
    /// Queued parameter-gradient sums (deferred.rs).
    pub(super) deferred: super::deferred_queue::Deferred,
}

impl GpuBackend {
    /// On the adapter picked by `GpuContext::new(None)` (WGPU_ADAPTER_NAME or the best one).
    pub fn new() -> anyhow::Result<Self> {
        Self::with_adapter(None)
    }

    /// On the first adapter whose name contains `filter` (the CLI's `--adapter`).
    pub fn with_adapter(filter: Option<&str>) -> anyhow::Result<Self> {
        Ok(Self::from_context(Arc::new(GpuContext::new(filter)?)))
    }

    pub fn from_context(ctx: Arc<GpuContext>) -> Self {
        let limits = ctx.device.limits();
        let param_stride = (limits.min_uniform_buffer_offset_alignment as u64)
            .max((PARAM_WORDS * 4) as u64)
            .next_power_of_two();
        let param_buf = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("lanegcn params"),
            size: param_stride * MAX_SLOTS as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        // Bound where an op has no tensor (no bias, empty relation): never a zero-size binding.
        let dummy = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("lanegcn dummy"),
            size: 256,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        let pool = Pool::default();
        pool.set_budget(memory_budget_from_env());
        GpuBackend {
            ctx,
            limits,
            pool,
            modules: HashMap::new(),
            pipes: HashMap::new(),
            cmds: Vec::new(),
            pending_dispatches: 0,
            next_flush: FIRST_FLUSH,
            bind: BindCache::default(),
            param_buf,
            param_stride,
            dummy,
            timing: false,
            timestamps_broken: false,
            timings: HashMap::new(),
            binding_limit: None,
            counters: Counters::default(),
            arena_starts: None,
            redirect: Vec::new(),
            grad_dests: Vec::new(),
            grad_home: None,
            poisoned: None,
            tuning: Tuning::default(),
            deferred: Default::default(),
        }
    }

    /// Refuse tensors above `bytes` (instead of the adapter's max_storage_buffer_binding_size,
    /// when lower): to rehearse a smaller GPU, or to keep headroom. `None` restores the limit.
    pub fn set_binding_limit(&mut self, bytes: Option<u64>) {
        self.binding_limit = bytes;
    }

    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    pub fn pool_stats(&self) -> PoolStats {
        self.pool.stats()
    }

    /// Submit everything pending and wait for the device to finish.
    pub fn sync(&mut self) {
        self.flush_deferred();
        self.flush();
        let t0 = std::time::Instant::now();
        let r = self.ctx.device.poll(wgpu::PollType::wait_indefinitely());
        self.waited(t0);
        if let Err(e) = r {
            self.fail(format!(
                "GPU device lost while waiting ({e}); the adapter {} stopped answering: \
                 try another adapter (--adapter) or --device cpu",
                self.ctx.info.name
            ));
        }
    }

    /// Count a wait for the device that began at `t0`; the next submission is a short one
    /// (a new step starts).
    fn waited(&mut self, t0: std::time::Instant) {
        self.counters.blocking_waits += 1;
        self.counters.wait_ns += t0.elapsed().as_nanos() as u64;
        self.next_flush = FIRST_FLUSH;
    }

    /// Fail with `msg` and keep failing: a fault can leave commands half recorded, so every
    /// later call on this backend returns the same error (as a panic, which `guard::guarded`
    /// turns into the error the caller sees).
    pub(super) fn fail(&mut self, msg: String) -> ! {
        self.deferred.clear();
        self.cmds.clear();
        self.pending_dispatches = 0;
        self.poisoned = Some(msg.clone());
        panic!("{msg}")
    }

    /// Mark the backend unusable after a fault caught by the caller (`TensorOps::poison`).
    pub fn poison(&mut self, why: &str) {
        if self.poisoned.is_none() {
            self.poisoned = Some(why.to_string());
        }
        self.deferred.clear();
        self.cmds.clear();
        self.pending_dispatches = 0;
    }

    /// Whether a fault poisoned the backend.
    pub fn is_poisoned(&self) -> bool {
        self.poisoned.is_some()
    }

    /// Panic with the fault's message if one poisoned the backend.
    pub(super) fn check_poisoned(&self) {
        if let Some(m) = &self.poisoned {
            panic!(
                "the GPU backend is unusable after an earlier fault: {m}\nStart again (resume \
                 from the last checkpoint) with the advice above."
            );
        }
    }

    /// Dispatches after which the pending ones are submitted.
    pub(super) fn flush_at(&self) -> usize {
        if self.timing {
            MAX_TIMED
        } else {
            self.next_flush
        }
    }

    /// What the backend recorded and waited for so far.
    pub fn counters(&self) -> crate::backend::BackendCounters {
        self.counters.snapshot()
    }

    /// The most workgroups of one grid dimension.
    pub(super) fn grid_limit(&self) -> usize {
        self.limits.max_compute_workgroups_per_dimension as usize
    }

    /// Groups for `n` threads of `WG`: a 2-D grid (x within the device limit) that `gidx` in
    /// the shaders flattens.
    pub(super) fn grid1(&self, n: usize) -> [u32; 3] {
        self.grid_rows(n.div_ceil(WG as usize))
    }

    /// One workgroup per row, flattened the same way.
    pub(super) fn grid_rows(&self, n: usize) -> [u32; 3] {
        if n == 0 {
            return [0, 0, 0];
        }
        let x = n.min(self.grid_limit());
        [x as u32, n.div_ceil(x) as u32, 1]
    }

    pub(super) fn max_binding(&self) -> u64 {
        let lim = self.limits.max_storage_buffer_binding_size;
        self.binding_limit.map_or(lim, |b| b.min(lim))
    }

    /// Clear error rather than silent truncation when a tensor passes the binding limit.
    pub(super) fn check_size(&self, bytes: u64, what: &str, shape: &[usize]) {
        let lim = self.max_binding();
        assert!(
            bytes <= lim,
            "GPU backend: {what} of shape {shape:?} needs {bytes} bytes, more than this \
             adapter's max_storage_buffer_binding_size of {lim} bytes ({}); use a smaller batch",
            self.ctx.info.name
        );
    }

    pub(super) fn alloc(&mut self, shape: &[usize], what: &str) -> GpuTensor {
        if let Some(t) = take_first(&mut self.redirect, |(w, t)| *w == what && t.shape == shape) {
            return t;
        }
        let n: usize = shape.iter().product();
        let bytes = n as u64 * 4;
        self.check_size(bytes, what, shape);
        GpuTensor {
            buf: self.pool_get(bytes, false),
            off: 0,
            shape: shape.to_vec(),
        }
    }

    pub(super) fn pool_get(&mut self, bytes: u64, readback: bool) -> Arc<PoolBuf> {
        self.check_poisoned();
        let max = self.limits.max_buffer_size;
        match self.pool.get(&self.ctx.device, bytes, readback, max) {
            Ok(b) => b,
            Err(msg) => panic!("{msg} (adapter {})", self.ctx.info.name),
        }
    }

    /// Keep the buffer pool within `bytes` of GPU memory: free buffers are released before
    /// it grows past that, and a step whose live tensors alone need more fails with the
    /// out-of-memory message. `None`: no limit but the device's. The default is the
    /// `LANEGCN_GPU_MEMORY` setting if given (`memory_budget_from_env`), else none: wgpu 30
    /// reports no adapter memory size to take a fraction of (only Vulkan and DX12 know a
    /// budget, which `context::instance` has wgpu enforce as an out-of-memory error).
    pub fn set_memory_budget(&mut self, bytes: Option<u64>) {
        self.pool.set_budget(bytes);
    }

    pub(super) fn upload_u32(&mut self, data: &[u32]) -> GpuIdx {
        let bytes = data.len() as u64 * 4;
        self.check_size(bytes, "index tensor", &[data.len()]);
        let buf = self.pool_get(bytes, false);
        self.write_bytes(&buf, 0, bytemuck::cast_slice(data));
        GpuIdx {
            buf,
            off: 0,
            len: data.len(),
        }
    }

    pub(super) fn upload_f32(&mut self, data: &[f32], shape: &[usize]) -> GpuTensor {
        assert_eq!(
            data.len(),
            shape.iter().product::<usize>(),
            "upload: data vs shape {shape:?}"
        );
        let t = self.alloc(shape, "uploaded tensor");
        self.write_bytes(&t.buf, 0, bytemuck::cast_slice(data));
        t
    }

    pub(super) fn download_f32(&mut self, t: &GpuTensor) -> Vec<f32> {
        let b = self.read_bytes(&t.buf, t.off, t.len() as u64 * 4);
        bytemuck::pod_collect_to_vec(&b)
    }

    /// A zero-filled tensor.
    pub(super) fn zeroed(&mut self, shape: &[usize]) -> GpuTensor {
        let t = self.alloc(shape, "zeros");
        self.clear(&t);
        t
    }

    /// Record zeroing `t` (its range of its buffer).
    pub(super) fn clear(&mut self, t: &GpuTensor) {
        let bytes = t.len() as u64 * 4;
        self.touch(&t.buf, t.off, bytes);
        if bytes > 0 {
            self.counters.clears += 1;
            self.counters.clear_bytes += bytes;
            self.cmds.push(Cmd::Clear(t.buf.clone(), t.off, bytes));
        }
    }

    /// for zero bytes).
    pub(super) fn copy_range(
        &mut self,
        src: &Arc<PoolBuf>,
        src_off: u64,
        dst: &Arc<PoolBuf>,
        dst_off: u64,
        bytes: u64,
    ) {
        self.touch(src, src_off, bytes);
        self.touch(dst, dst_off, bytes);
        if bytes > 0 {
            self.counters.copies += 1;
            self.counters.copy_bytes += bytes;
            self.cmds.push(Cmd::Copy {
                src: src.clone(),
                src_off,
                dst: dst.clone(),
                dst_off,
                bytes,
            });
        }
    }

    /// Submit the pending commands (no wait).
    pub(super) fn flush(&mut self) {
        if self.cmds.is_empty() {
            return;
        }
        self.check_poisoned();
        let t0 = std::time::Instant::now();
        self.stage_params();
        let dev = &self.ctx.device;
        let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        let n_disp = self
            .cmds
            .iter()
            .filter(|c| matches!(c, Cmd::Dispatch { .. }))
            .count();
        let qs = (self.timing && n_disp > 0).then(|| {
            dev.create_query_set(&wgpu::QuerySetDescriptor {
                label: None,
                ty: wgpu::QueryType::Timestamp,
                count: 2 * n_disp as u32,
            })
        });
        let labels = self.encode(&mut enc, qs.as_ref());
        let resolve = qs
            .as_ref()
            .map(|q| self.resolve_timestamps(&mut enc, q, labels.len()));
        let cb = enc.finish();
        // The submit call is not counted as recording: lavapipe executes the work inside it.
        self.counters.record_ns += t0.elapsed().as_nanos() as u64;
        let t1 = std::time::Instant::now();
        self.ctx.queue.submit([cb]);
        self.counters.submit_ns += t1.elapsed().as_nanos() as u64;
        self.counters.submissions += 1;
        self.cmds.clear();
        self.pending_dispatches = 0;
        self.next_flush = (2 * self.next_flush).min(FLUSH_EVERY);
        if let Some(read) = resolve {
            self.add_timings(&read, &labels);
        }
    }

    /// Encode the pending commands: one compute pass per run of dispatches, or with
    /// timestamps one per dispatch; returns the timed dispatches' labels.
    fn encode(
        &self,
        enc: &mut wgpu::CommandEncoder,
        qs: Option<&wgpu::QuerySet>,
    ) -> Vec<&'static str> {
        let mut labels = Vec::new();
        let mut i = 0;
        while i < self.cmds.len() {
            match &self.cmds[i] {
                Cmd::Dispatch { .. } => {
                    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: None,
                        timestamp_writes: qs.map(|q| wgpu::ComputePassTimestampWrites {
                            query_set: q,
                            beginning_of_pass_write_index: Some(2 * labels.len() as u32),
                            end_of_pass_write_index: Some(2 * labels.len() as u32 + 1),
                        }),
                    });
                    while let Some(Cmd::Dispatch {
                        pipe,
                        bg,
                        param_off,
                        groups,
                        label,
                    }) = self.cmds.get(i)
                    {
                        pass.set_pipeline(&pipe.pipeline);
                        pass.set_bind_group(0, bg, &[*param_off]);
                        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
                        i += 1;
                        if qs.is_some() {
                            labels.push(*label);
                            break;
                        }
                    }
                }
                Cmd::Clear(b, off, bytes) => {
                    enc.clear_buffer(b.raw(), *off, Some(*bytes));
                    i += 1;
                }
                Cmd::Copy {
                    src,
                    src_off,
                    dst,
                    dst_off,
                    bytes,
                } => {
                    enc.copy_buffer_to_buffer(src.raw(), *src_off, dst.raw(), *dst_off, *bytes);
                    i += 1;
                }
            }
        }
        labels
    }

    pub(super) fn map_read(&mut self, buf: &wgpu::Buffer, bytes: u64) -> Vec<u8> {
        let slice = buf.slice(0..bytes);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        let t0 = std::time::Instant::now();
        let r = self.ctx.device.poll(wgpu::PollType::wait_indefinitely());
        self.waited(t0);
        if let Err(e) = r {
            self.fail(format!(
                "GPU device lost while reading back ({e}); the adapter {} stopped answering: \
                 try another adapter (--adapter) or --device cpu",
                self.ctx.info.name
            ));
        }
        match rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => self.fail(format!(
                "GPU read-back failed ({e}) on {}: the device may be lost; try another \
                 adapter (--adapter) or --device cpu",
                self.ctx.info.name
            )),
            Err(_) => self.fail(format!(
                "GPU read-back failed on {}: the mapping never completed; the device may be \
                 lost; try another adapter (--adapter) or --device cpu",
                self.ctx.info.name
            )),
        }
        let out = slice
            .get_mapped_range()
            .expect("mapped readback range")
            .to_vec();
        buf.unmap();
        out
    }

    pub(super) fn read_bytes(&mut self, src: &Arc<PoolBuf>, src_off: u64, bytes: u64) -> Vec<u8> {
        if bytes == 0 {
            return Vec::new();
        }
        let rb = self.pool_get(bytes, true);
        self.copy_range(src, src_off, &rb, 0, bytes);
        self.flush();
        self.map_read(rb.raw(), bytes)
    }

    pub(super) fn write_bytes(&mut self, dst: &Arc<PoolBuf>, off: u64, data: &[u8]) {
        if data.is_empty() {
            return;
        }
        self.touch(dst, off, data.len() as u64);
        // Queue writes land before the pending commands, which may still read this (recycled)
        // buffer: submit those first so the order is the program order.
        self.flush();
        self.check_poisoned();
        self.ctx.queue.write_buffer(dst.raw(), off, data);
        self.counters.upload_writes += 1;
        self.counters.upload_bytes += data.len() as u64;
    }

    /// One write of `bytes` bytes at the start of `dst`, packed by `fill` straight into
    /// wgpu's staging memory (no host copy of its own); `fill` gets the view to write every
    /// byte of. Falls back to a packed host copy where the queue hands out no view.
    pub(super) fn write_with(
        &mut self,
        dst: &Arc<PoolBuf>,
        bytes: u64,
        fill: impl Fn(&mut wgpu::WriteOnly<'_, [u8]>),
    ) {
        let Some(size) = wgpu::BufferSize::new(bytes) else {
            return;
        };
        self.touch(dst, 0, bytes);
        // As in `write_bytes`: the pending commands go first.
        self.flush();
        self.check_poisoned();
        match self.ctx.queue.write_buffer_with(dst.raw(), 0, size) {
            Some(mut view) => fill(&mut view.slice(..)),
            None => {
                let mut host = vec![0u8; bytes as usize];
                fill(&mut wgpu::WriteOnly::from(&mut host[..]));
                self.ctx.queue.write_buffer(dst.raw(), 0, &host);
            }
        }
        self.counters.upload_writes += 1;
        self.counters.upload_bytes += bytes;
    }

    pub(super) fn copy_of(&mut self, t: &GpuTensor) -> GpuTensor {
        let out = self.alloc(&t.shape, "copy");
        self.copy_range(&t.buf, t.off, &out.buf, 0, t.len() as u64 * 4);
        out
    }

    /// Copy on write for in-place updates, as the CPU's `Arc::make_mut`.
    pub(super) fn make_unique(&mut self, t: &mut GpuTensor) {
        // A queued sum holds its destination: record it first, so the count is the callers'.
        self.touch(&t.buf, t.off, t.len() as u64 * 4);
        if Arc::strong_count(&t.buf) > 1 {
            *t = self.copy_of(t);
        }
    }

    /// The gradient accumulated so far for input `x`, ready to be added into in place: the
    /// backward's epilogue writes old + new there (a copy first if another tensor shares it).
    pub(super) fn grad_acc(&mut self, mut acc: GpuTensor, x: &GpuTensor) -> GpuTensor {
        assert_eq!(acc.len(), x.len(), "gradient accumulator of another size");
        self.make_unique(&mut acc);
        acc.shape = x.shape.clone();
        acc
    }

    /// Where a backward writes dx: the accumulator (made unique) when given, else a fresh
    /// tensor if dx is wanted.
    pub(super) fn dx_target(
        &mut self,
        x: &GpuTensor,
        need_dx: bool,
        acc: Option<GpuTensor>,
        what: &str,
    ) -> Option<GpuTensor> {
        match acc {
            Some(acc) => Some(self.grad_acc(acc, x)),
            None => need_dx.then(|| self.alloc(&x.shape, what)),
        }
    }

    /// The row-wise concatenation of same-width matrices (one tensor as it is).
    pub(super) fn stack_rows(&mut self, ts: &[&GpuTensor]) -> GpuTensor {
        if let [t] = ts {
            return (*t).clone();
        }
        let cols = ts[0].cols();
        let rows: usize = ts.iter().map(|t| t.rows()).sum();
        // Already side by side in one buffer (the LaneConv weights in the parameter arena):
        // the span is the stacked tensor.
        if let Some(span) = span_of(ts) {
            return span.reshaped(&[rows, cols]);
        }
        let out = self.alloc(&[rows, cols], "stacked rows");
        let mut off = 0u64;
        for t in ts {
            assert_eq!(t.cols(), cols, "stack_rows widths");
            let bytes = t.len() as u64 * 4;
            self.copy_range(&t.buf, t.off, &out.buf, off, bytes);
            off += bytes;
        }
        out
    }

    /// `parts` equal row blocks of t as views (t itself for one part): no copy; a later
    /// in-place write copies on write (`make_unique`).
    pub(super) fn split_rows(&mut self, t: &GpuTensor, parts: usize) -> Vec<GpuTensor> {
        if parts == 1 {
            return vec![t.clone()];
        }
        let (rows, cols) = (t.rows() / parts, t.cols());
        let bytes = (rows * cols) as u64 * 4;
        (0..parts)
            .map(|p| GpuTensor {
                buf: t.buf.clone(),
                off: t.off + p as u64 * bytes,
                shape: vec![rows, cols],
            })
            .collect()
    }
}

impl Drop for GpuBackend {
    fn drop(&mut self) {
        // Pending work still runs; nothing else to release (buffers return to the pool).
        if self.poisoned.is_none() {
            self.flush_deferred();
        }
        self.flush();
    }
}

/// Take the first entry of `list` that `pred` accepts, keeping the others in order: the
/// backward's allocations under one label and shape get their destinations in the order
/// they were given.
fn take_first<T>(
    list: &mut Vec<(&'static str, T)>,
    pred: impl Fn(&(&str, T)) -> bool,
) -> Option<T> {
    let i = list.iter().position(pred)?;
    Some(list.remove(i).1)
}

#[cfg(test)]
mod tests {
    use super::take_first;

    /// Several destinations under one label and shape go out in order, whatever comes between.
    #[test]
    fn gradient_destinations_sharing_a_label_and_shape_go_out_in_order() {
        let mut dests = vec![
            ("dw", (1, 4)),
            ("db", (2, 4)),
            ("dw", (3, 4)),
            ("dw", (4, 4)),
        ];
        let mut next = |label: &str| take_first(&mut dests, |(w, t)| *w == label && t.1 == 4);
        assert_eq!(next("dw"), Some((1, 4)));
        assert_eq!(next("dw"), Some((3, 4)));
        assert_eq!(next("db"), Some((2, 4)));
        assert_eq!(next("dw"), Some((4, 4)));
        assert_eq!(next("dw"), None);
    }
}
