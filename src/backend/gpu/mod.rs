//! The GPU backend (wgpu + WGSL kernels in `shaders/`).
//!
//! Every op records compute dispatches into a pending command list; nothing is submitted
//! until a download (or the per-submission parameter arena fills), so a training step is a
//! handful of submissions. Tensors are pooled buffers (see `pool`), pipelines are compiled
//! once per (shader, entry point), and every reduction has a fixed order: no float atomics,
//! so repeating a step on the same adapter is bit-identical.

mod context;
mod pool;

pub use context::{list_adapters, AdapterSummary, GpuContext};
pub use pool::PoolStats;

use crate::backend::Csr;
use crate::backend::{
    AdamParams, Backend, Conv1dGrads, DxInto, GroupNormGrads, LaneConvGrads, LinearGrads,
    LossInputs, LossParams,
};
use pool::{Pool, PoolBuf};
use std::collections::HashMap;
use std::num::NonZeroU64;
use std::sync::Arc;

/// The shader files, one per op family.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
pub enum Shader {
    Matmul,
    Conv1d,
    Norm,
    Elementwise,
    Laneconv,
    Loss,
    Adam,
}

impl Shader {
    pub const ALL: [Shader; 7] = [
        Shader::Matmul,
        Shader::Conv1d,
        Shader::Norm,
        Shader::Elementwise,
        Shader::Laneconv,
        Shader::Loss,
        Shader::Adam,
    ];
    pub fn file(self) -> &'static str {
        match self {
            Shader::Matmul => "matmul.wgsl",
            Shader::Conv1d => "conv1d.wgsl",
            Shader::Norm => "norm.wgsl",
            Shader::Elementwise => "elementwise.wgsl",
            Shader::Laneconv => "laneconv.wgsl",
            Shader::Loss => "loss.wgsl",
            Shader::Adam => "adam.wgsl",
        }
    }
    pub fn source(self) -> &'static str {
        macro_rules! src {
            ($f:literal) => {
                include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/", $f))
            };
        }
        match self {
            Shader::Matmul => src!("matmul.wgsl"),
            Shader::Conv1d => src!("conv1d.wgsl"),
            Shader::Norm => src!("norm.wgsl"),
            Shader::Elementwise => src!("elementwise.wgsl"),
            Shader::Laneconv => src!("laneconv.wgsl"),
            Shader::Loss => src!("loss.wgsl"),
            Shader::Adam => src!("adam.wgsl"),
        }
    }
}

/// A device tensor: a shared pooled buffer, the byte offset of its data in it (0 except for
/// the views of a packed parameter arena, see `adam_step_all`) and its shape (clones share
/// the buffer).
#[derive(Clone)]
pub struct GpuTensor {
    buf: Arc<PoolBuf>,
    off: u64,
    shape: Vec<usize>,
}

impl GpuTensor {
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    fn rows(&self) -> usize {
        self.shape[0]
    }
    fn cols(&self) -> usize {
        self.shape[1..].iter().product()
    }
}

/// The GEMM kernel choice (`GpuBackend::set_gemm_kernel`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmChoice {
    Auto,
    /// The 64×64 workgroup-tiled `gemm`.
    Tiled,
    /// The barrier-free 4×4-per-invocation `gemm_small`.
    Small,
}

/// The GroupNorm kernel choice (`GpuBackend::set_norm_kernel`). `Auto`: one thread per row
/// on software adapters for rows of up to 256 values, else a workgroup per row.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormChoice {
    Auto,
    /// One invocation per row, no workgroup memory (fast on lavapipe; its reads are strided
    /// across a warp on a hardware GPU).
    ThreadPerRow,
    /// A 64-invocation workgroup per row with a fixed tree sum (coalesced reads).
    WorkgroupPerRow,
}

/// A device u32 index buffer.
#[derive(Clone)]
pub struct GpuIdx {
    buf: Arc<PoolBuf>,
    len: usize,
}

impl GpuIdx {
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// Accumulated GPU time of one kernel (timestamp queries).
#[derive(Clone, Debug)]
pub struct KernelTiming {
    pub kernel: String,
    pub calls: u64,
    pub total_ms: f64,
}

struct Pipe {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

enum Cmd {
    Dispatch {
        pipe: Arc<Pipe>,
        bg: wgpu::BindGroup,
        groups: [u32; 3],
        label: &'static str,
    },
    Clear(Arc<PoolBuf>),
    /// Byte ranges: `bytes` from `src` at `src_off` to `dst` at `dst_off`.
    Copy {
        src: Arc<PoolBuf>,
        src_off: u64,
        dst: Arc<PoolBuf>,
        dst_off: u64,
        bytes: u64,
    },
}

/// One storage binding of a dispatch: (slot, buffer, byte offset, bytes, read-only).
type Bind<'a> = (u32, &'a wgpu::Buffer, u64, u64, bool);

/// Uniform parameters per dispatch: 16 words in a 256-byte slot of the arena.
const PARAM_WORDS: usize = 16;
const PARAM_STRIDE: u64 = 256;
/// `flags` bits of the GEMM kernels (matmul.wgsl `Params.flags`).
const GEMM_BIAS: u32 = 1;
const GEMM_ACCUMULATE: u32 = 2;
/// Write split-K partials [split, M, N] instead of C.
const GEMM_PARTIALS: u32 = 4;
/// Grouped modes of the tiled kernel: row tiles from the table, A's rows through `ridx`, K
/// ranges from the table with B's rows through `ridx`.
const GEMM_ROW_TILES: u32 = 8;
const GEMM_A_ROWS: u32 = 16;
const GEMM_K_RANGES: u32 = 32;

/// Parameter slots in the uniform arena (1 MiB), used as a ring by successive submissions.
const MAX_SLOTS: usize = 4096;
/// Dispatches per submission: the host submits while it records, so the GPU starts on the
/// first 256 dispatches of a step instead of idling until the whole step is recorded (the
/// recording costs ~10 µs per dispatch, ~10 ms per default-model training step).
const FLUSH_EVERY: usize = 256;
/// With timing, one timestamp pair per dispatch: 4096 queries per set.
const MAX_TIMED: usize = 2048;

pub struct GpuBackend {
    ctx: Arc<GpuContext>,
    pool: Pool,
    modules: HashMap<Shader, wgpu::ShaderModule>,
    pipes: HashMap<(Shader, &'static str), Arc<Pipe>>,
    cmds: Vec<Cmd>,
    params: Vec<u32>,
    param_buf: wgpu::Buffer,
    dummy: wgpu::Buffer,
    timing: bool,
    timings: HashMap<&'static str, (u64, f64)>,
    /// A lower binding limit than the adapter's, if set (`set_binding_limit`).
    binding_limit: Option<u64>,
    /// Dispatches recorded and host nanoseconds spent recording them (bind groups, encoding,
    /// parameter upload; not the submit call) (`dispatch_stats`): the CPU-side cost a step
    /// pays on any adapter.
    n_dispatches: u64,
    host_ns: u64,
    /// The element start of each tensor in the packed layout last used (arena views), and
    /// the same starts on the device for the packed non-finite check.
    arena_starts: Option<(Vec<usize>, GpuIdx)>,
    gemm_choice: GemmChoice,
    norm_choice: NormChoice,
    grid_y_limit: Option<usize>,
    /// First slot of the parameter arena that the pending submission uses.
    param_base: usize,
}

fn f(x: f32) -> u32 {
    x.to_bits()
}

/// Groups for `n` threads of 256: a 2-D grid (x ≤ 65535) that `gidx` in the shaders flattens.
fn grid1(n: usize) -> [u32; 3] {
    let g = n.div_ceil(256);
    if g == 0 {
        return [0, 0, 0];
    }
    let x = g.min(65535);
    [x as u32, g.div_ceil(x) as u32, 1]
}

/// One workgroup per row, flattened the same way.
/// Rows of at most this many values get one invocation each in GroupNorm (no barriers);
/// longer rows (ActorNet's T×C maps) one 64-thread workgroup each (see norm.wgsl).
const GN_ROW_MAX: usize = 256;

/// The GroupNorm kernel and grid for `n` rows of `f` values: `rows` (one invocation per row)
/// for short rows, else `per_wg` (one workgroup per row).
fn grid_rows(n: usize) -> [u32; 3] {
    if n == 0 {
        return [0, 0, 0];
    }
    let x = n.min(65535);
    [x as u32, n.div_ceil(x) as u32, 1]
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
        let param_buf = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("lanegcn params"),
            size: PARAM_STRIDE * MAX_SLOTS as u64,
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
        GpuBackend {
            ctx,
            pool: Pool::default(),
            modules: HashMap::new(),
            pipes: HashMap::new(),
            cmds: Vec::new(),
            params: Vec::new(),
            param_buf,
            dummy,
            timing: false,
            timings: HashMap::new(),
            binding_limit: None,
            n_dispatches: 0,
            host_ns: 0,
            arena_starts: None,
            gemm_choice: GemmChoice::Auto,
            norm_choice: NormChoice::Auto,
            grid_y_limit: None,
            param_base: 0,
        }
    }

    /// Which GroupNorm kernels rows use (`Auto`: see `NormChoice`); the others force one form,
    /// for benchmarks and experiments.
    pub fn set_norm_kernel(&mut self, k: NormChoice) {
        self.norm_choice = k;
    }

    /// The GroupNorm entry point and grid for n rows of f values.
    fn gn_entry(
        &self,
        n: usize,
        f: usize,
        per_wg: &'static str,
        rows: &'static str,
    ) -> (&'static str, [u32; 3]) {
        let per_row = match self.norm_choice {
            // One thread per row is 2.6× faster on lavapipe (16 against 42 ms, 4,000 × 128,
            // forward + backward), where barriers are costly; on hardware its reads are strided
            // across a warp (32 rows at once), so hardware adapters take the coalesced
            // workgroup-per-row form. Not yet measured on a hardware GPU: the device check's
            // gpu_kernels bench times both.
            NormChoice::Auto => self.ctx.is_software && f <= GN_ROW_MAX,
            NormChoice::ThreadPerRow => true,
            NormChoice::WorkgroupPerRow => false,
        };
        if per_row {
            (rows, grid1(n))
        } else {
            (per_wg, grid_rows(n))
        }
    }

    /// Fold the grouped GEMM's row tiles into grid z past `dim` tiles instead of past 65,535
    /// (the WebGPU grid limit): to test that path on small problems. `None` restores it.
    pub fn set_grid_y_limit(&mut self, dim: Option<usize>) {
        self.grid_y_limit = dim;
    }

    /// Which GEMM kernel products use (`Auto`: the shape and adapter decide, see `gemm`);
    /// the others force one kernel, for benchmarks and experiments.
    pub fn set_gemm_kernel(&mut self, k: GemmChoice) {
        self.gemm_choice = k;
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

    /// Turn per-kernel timing on (one compute pass per dispatch with timestamp writes).
    /// Returns false, and stays off, when the adapter has no timestamp queries.
    pub fn set_timing(&mut self, on: bool) -> bool {
        self.flush();
        self.timing = on && self.ctx.timestamps;
        self.timing
    }

    /// GPU time per kernel since the last `reset_timings`, longest first.
    pub fn kernel_timings(&mut self) -> Vec<KernelTiming> {
        self.sync();
        let mut v: Vec<KernelTiming> = self
            .timings
            .iter()
            .map(|(k, &(c, ns))| KernelTiming {
                kernel: k.to_string(),
                calls: c,
                total_ms: ns * 1e-6,
            })
            .collect();
        v.sort_by(|a, b| b.total_ms.total_cmp(&a.total_ms));
        v
    }

    pub fn reset_timings(&mut self) {
        self.sync();
        self.timings.clear();
    }

    /// Submit everything pending and wait for the device to finish.
    pub fn sync(&mut self) {
        self.flush();
        self.ctx
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .unwrap_or_else(|e| {
                panic!(
                    "GPU device lost while waiting ({e}); the adapter {} stopped answering: \
                     try another adapter (--adapter) or --device cpu",
                    self.ctx.info.name
                )
            });
    }

    fn max_binding(&self) -> u64 {
        let lim = self.ctx.limits.max_storage_buffer_binding_size;
        self.binding_limit.map_or(lim, |b| b.min(lim))
    }

    /// Clear error rather than silent truncation when a tensor passes the binding limit.
    fn check_size(&self, bytes: u64, what: &str, shape: &[usize]) {
        let lim = self.max_binding();
        assert!(
            bytes <= lim,
            "GPU backend: {what} of shape {shape:?} needs {bytes} bytes, more than this \
             adapter's max_storage_buffer_binding_size of {lim} bytes ({}); use a smaller batch",
            self.ctx.info.name
        );
    }

    fn alloc(&mut self, shape: &[usize], what: &str) -> GpuTensor {
        let n: usize = shape.iter().product();
        let bytes = n as u64 * 4;
        self.check_size(bytes, what, shape);
        let max = self.ctx.limits.max_buffer_size;
        GpuTensor {
            buf: self.pool.get(&self.ctx.device, bytes, false, max),
            off: 0,
            shape: shape.to_vec(),
        }
    }

    fn module(&mut self, sh: Shader) -> wgpu::ShaderModule {
        if let Some(m) = self.modules.get(&sh) {
            return m.clone();
        }
        let m = self
            .compile_wgsl(sh.file(), sh.source())
            .unwrap_or_else(|e| panic!("{e:#}"));
        self.modules.insert(sh, m.clone());
        m
    }

    /// Compile WGSL on this device, with the driver's complaint turned into an error that names
    /// the shader and the adapter and says what to try (the default would be a panic deep in
    /// wgpu's error handler). Every shipped shader also passes naga validation in the tests, so
    /// a failure here means this adapter's driver rejects valid WGSL.
    pub fn compile_wgsl(&self, label: &str, src: &str) -> anyhow::Result<wgpu::ShaderModule> {
        let dev = &self.ctx.device;
        let scope = dev.push_error_scope(wgpu::ErrorFilter::Validation);
        let m = dev.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(label),
            source: wgpu::ShaderSource::Wgsl(src.into()),
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            let e = match &e {
                wgpu::Error::Validation { description, .. } => description.clone(),
                other => other.to_string(),
            };
            anyhow::bail!(
                "GPU backend: shader {label} failed to compile on {}: {e}\n\
                 This adapter's driver rejects it: try another adapter (--adapter, see `lanegcn \
                 info`) or --device cpu, and please report the adapter and driver version.",
                self.ctx.info.name
            );
        }
        Ok(m)
    }

    fn pipe(&mut self, sh: Shader, entry: &'static str, binds: &[Bind]) -> Arc<Pipe> {
        if let Some(p) = self.pipes.get(&(sh, entry)) {
            return p.clone();
        }
        let module = self.module(sh);
        let dev = &self.ctx.device;
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }];
        for &(slot, _, _, _, ro) in binds {
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: slot,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: ro },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            });
        }
        let layout = dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(entry),
            entries: &entries,
        });
        let pl = dev.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(entry),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(entry),
            layout: Some(&pl),
            module: &module,
            entry_point: Some(entry),
            compilation_options: Default::default(),
            cache: None,
        });
        let p = Arc::new(Pipe { pipeline, layout });
        self.pipes.insert((sh, entry), p.clone());
        p
    }

    /// Record one dispatch. Zero-size grids are skipped (nothing to compute).
    fn launch(
        &mut self,
        sh: Shader,
        entry: &'static str,
        params: &[u32],
        binds: &[Bind],
        groups: [u32; 3],
    ) {
        if groups.contains(&0) {
            return;
        }
        let cap = if self.timing { MAX_TIMED } else { FLUSH_EVERY };
        let used = self.params.len() / PARAM_WORDS;
        if used >= cap || self.param_base + used >= MAX_SLOTS {
            self.flush();
        }
        let t0 = std::time::Instant::now();
        let pipe = self.pipe(sh, entry, binds);
        let slot = self.param_base + self.params.len() / PARAM_WORDS;
        let mut words = [0u32; PARAM_WORDS];
        words[..params.len()].copy_from_slice(params);
        self.params.extend_from_slice(&words);
        // The arena keeps 256-byte slots (the largest uniform offset alignment).
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &self.param_buf,
                offset: slot as u64 * PARAM_STRIDE,
                size: NonZeroU64::new((PARAM_WORDS * 4) as u64),
            }),
        }];
        for &(b, buf, off, bytes, _) in binds {
            entries.push(wgpu::BindGroupEntry {
                binding: b,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: buf,
                    offset: off,
                    size: NonZeroU64::new(bytes.max(4)),
                }),
            });
        }
        let bg = self
            .ctx
            .device
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: None,
                layout: &pipe.layout,
                entries: &entries,
            });
        self.cmds.push(Cmd::Dispatch {
            pipe,
            bg,
            groups,
            label: entry,
        });
        self.n_dispatches += 1;
        self.host_ns += t0.elapsed().as_nanos() as u64;
    }

    /// Submit the pending commands (no wait).
    fn flush(&mut self) {
        if self.cmds.is_empty() {
            return;
        }
        let t0 = std::time::Instant::now();
        let staged: Vec<u32> = self
            .params
            .chunks(PARAM_WORDS)
            .flat_map(|w| {
                let mut s = [0u32; (PARAM_STRIDE / 4) as usize];
                s[..PARAM_WORDS].copy_from_slice(w);
                s
            })
            .collect();
        let q = &self.ctx.queue;
        if !staged.is_empty() {
            // Applied before this submission's commands, after the previous submissions.
            let off = self.param_base as u64 * PARAM_STRIDE;
            q.write_buffer(&self.param_buf, off, bytemuck::cast_slice(&staged));
        }
        let dev = &self.ctx.device;
        let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        let n_disp = self
            .cmds
            .iter()
            .filter(|c| matches!(c, Cmd::Dispatch { .. }))
            .count();
        let timed = self.timing && n_disp > 0;
        let qs = timed.then(|| {
            dev.create_query_set(&wgpu::QuerySetDescriptor {
                label: None,
                ty: wgpu::QueryType::Timestamp,
                count: 2 * n_disp as u32,
            })
        });
        let mut labels = Vec::new();
        let mut i = 0;
        while i < self.cmds.len() {
            match &self.cmds[i] {
                Cmd::Dispatch { .. } => {
                    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: None,
                        timestamp_writes: qs.as_ref().map(|q| wgpu::ComputePassTimestampWrites {
                            query_set: q,
                            beginning_of_pass_write_index: Some(2 * labels.len() as u32),
                            end_of_pass_write_index: Some(2 * labels.len() as u32 + 1),
                        }),
                    });
                    // One pass for a run of dispatches; with timing, one pass per dispatch.
                    while let Some(Cmd::Dispatch {
                        pipe,
                        bg,
                        groups,
                        label,
                    }) = self.cmds.get(i)
                    {
                        pass.set_pipeline(&pipe.pipeline);
                        pass.set_bind_group(0, bg, &[]);
                        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
                        i += 1;
                        if timed {
                            labels.push(*label);
                            break;
                        }
                    }
                }
                Cmd::Clear(b) => {
                    enc.clear_buffer(b.raw(), 0, None);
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
        let resolve = qs.as_ref().map(|q| {
            let bytes = 16 * labels.len() as u64;
            let rb = dev.create_buffer(&wgpu::BufferDescriptor {
                label: None,
                size: bytes,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let read = dev.create_buffer(&wgpu::BufferDescriptor {
                label: None,
                size: bytes,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            enc.resolve_query_set(q, 0..2 * labels.len() as u32, &rb, 0);
            enc.copy_buffer_to_buffer(&rb, 0, &read, 0, bytes);
            read
        });
        let cb = enc.finish();
        // The submit call is not counted as recording: lavapipe executes the work inside it.
        self.host_ns += t0.elapsed().as_nanos() as u64;
        q.submit([cb]);
        self.cmds.clear();
        // The next submission takes the next region of the ring, so its parameters never
        // overwrite those of a submission the GPU may still be running.
        self.param_base += self.params.len() / PARAM_WORDS;
        if self.param_base + MAX_TIMED > MAX_SLOTS {
            self.param_base = 0;
        }
        self.params.clear();
        if let Some(read) = resolve {
            let ticks: Vec<u64> =
                bytemuck::cast_slice(&self.map_read(&read, 16 * labels.len() as u64)).to_vec();
            let period = self.ctx.queue.get_timestamp_period() as f64;
            for (j, l) in labels.iter().enumerate() {
                let ns = ticks[2 * j + 1].saturating_sub(ticks[2 * j]) as f64 * period;
                let e = self.timings.entry(l).or_insert((0, 0.0));
                e.0 += 1;
                e.1 += ns;
            }
        }
    }

    fn map_read(&self, buf: &wgpu::Buffer, bytes: u64) -> Vec<u8> {
        let slice = buf.slice(0..bytes);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.ctx
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .unwrap_or_else(|e| {
                panic!(
                    "GPU device lost while reading back ({e}); the adapter {} stopped answering: \
                     try another adapter (--adapter) or --device cpu",
                    self.ctx.info.name
                )
            });
        rx.recv().expect("map callback").unwrap_or_else(|e| {
            panic!(
                "GPU read-back failed ({e}) on {}: the device may be lost; try another \
                     adapter (--adapter) or --device cpu",
                self.ctx.info.name
            )
        });
        let out = slice
            .get_mapped_range()
            .expect("mapped readback range")
            .to_vec();
        buf.unmap();
        out
    }

    fn read_bytes(&mut self, src: &Arc<PoolBuf>, src_off: u64, bytes: u64) -> Vec<u8> {
        if bytes == 0 {
            return Vec::new();
        }
        let max = self.ctx.limits.max_buffer_size;
        let rb = self.pool.get(&self.ctx.device, bytes, true, max);
        self.cmds.push(Cmd::Copy {
            src: src.clone(),
            src_off,
            dst: rb.clone(),
            dst_off: 0,
            bytes,
        });
        self.flush();
        self.map_read(rb.raw(), bytes)
    }

    fn write_bytes(&mut self, dst: &Arc<PoolBuf>, off: u64, data: &[u8]) {
        if data.is_empty() {
            return;
        }
        // Queue writes land before the pending commands, which may still read this (recycled)
        // buffer: submit those first so the order is the program order.
        self.flush();
        self.ctx.queue.write_buffer(dst.raw(), off, data);
    }

    fn copy_of(&mut self, t: &GpuTensor) -> GpuTensor {
        let out = self.alloc(&t.shape, "copy");
        if !t.is_empty() {
            self.cmds.push(Cmd::Copy {
                src: t.buf.clone(),
                src_off: t.off,
                dst: out.buf.clone(),
                dst_off: 0,
                bytes: t.len() as u64 * 4,
            });
        }
        out
    }

    /// Copy on write for the in-place Adam step, as the CPU's `Arc::make_mut`.
    fn make_unique(&mut self, t: &mut GpuTensor) {
        if Arc::strong_count(&t.buf) > 1 {
            *t = self.copy_of(t);
        }
    }

    fn ro<'a>(&self, slot: u32, t: &'a GpuTensor) -> Bind<'a> {
        (slot, t.buf.raw(), t.off, t.len() as u64 * 4, true)
    }
    fn rw<'a>(&self, slot: u32, t: &'a GpuTensor) -> Bind<'a> {
        (slot, t.buf.raw(), t.off, t.len() as u64 * 4, false)
    }
    fn roi<'a>(&self, slot: u32, t: &'a GpuIdx) -> Bind<'a> {
        (slot, t.buf.raw(), 0, t.len as u64 * 4, true)
    }

    /// C[M, N] (+)= A·B (+ bias) with A(m, k) = a[m·sa.0 + k·sa.1], B(k, n) = b[k·sb.0 + n·sb.1].
    /// Long reductions with few output tiles (dw = dyᵀ·x over many rows) are split along K
    /// into partials reduced in split order: deterministic, and enough workgroups to fill a GPU.
    #[allow(clippy::too_many_arguments)]
    fn gemm(
        &mut self,
        (m, n, k): (usize, usize, usize),
        a: &GpuTensor,
        sa: (usize, usize),
        b: &GpuTensor,
        sb: (usize, usize),
        c: &GpuTensor,
        accumulate: bool,
        bias: Option<&GpuTensor>,
    ) {
        if m == 0 || n == 0 {
            return;
        }
        let (tm, tn) = (m.div_ceil(64), n.div_ceil(64));
        assert!(
            tm <= 65535 && tn <= 65535,
            "GPU backend: a {m}×{n} matrix product has more than 65535 row or column tiles"
        );
        let mut splits = 1;
        if k >= 2048 && tm * tn < 256 {
            // A long reduction into few tiles (dw = dyᵀ·x over all rows of a batch): split K so
            // that ~1,024 workgroups share it (a 128 × 128 dw of a 48k-row batch had 4 tiles,
            // and 4 × 47 splits of ~1k rows left most of a large GPU idle), each summing at
            // least 256 rows, with the partials within 64 MiB.
            let cap = (64 << 20) / (m * n * 4).max(1);
            splits = 1024usize.div_ceil(tm * tn).min(k / 256).min(cap).max(1);
        }
        let kchunk = k.div_ceil(splits).div_ceil(16).max(1) * 16;
        let splits = k.div_ceil(kchunk).max(1);
        let flags = if bias.is_some() { GEMM_BIAS } else { 0 }
            | if accumulate { GEMM_ACCUMULATE } else { 0 };
        let dummy = self.dummy.clone();
        let bias_bind: Bind = match bias {
            Some(t) => self.ro(4, t),
            None => (4, &dummy, 0, 16, true),
        };
        let p = |flags: u32| {
            [
                m as u32,
                n as u32,
                k as u32,
                sa.0 as u32,
                sa.1 as u32,
                sb.0 as u32,
                sb.1 as u32,
                flags,
                kchunk as u32,
                splits as u32,
            ]
        };
        // Thin products go to the barrier-free kernel (see matmul.wgsl).
        let small = match self.gemm_choice {
            GemmChoice::Auto => m.min(n) <= 32,
            GemmChoice::Tiled => false,
            GemmChoice::Small => true,
        };
        let (entry, grid) = if small {
            ("gemm_small", grid1(m.div_ceil(4) * n.div_ceil(4)))
        } else {
            ("gemm", [tn as u32, tm as u32, 1])
        };
        if splits == 1 {
            let binds = [
                self.ro(1, a),
                self.ro(2, b),
                self.rw(3, c),
                bias_bind,
                (6, &dummy, 0, 16, true),
                (7, &dummy, 0, 16, true),
            ];
            self.launch(Shader::Matmul, entry, &p(flags), &binds, grid);
        } else {
            let part = self.alloc(&[splits, m, n], "split-K partials");
            let binds = [
                self.ro(1, a),
                self.ro(2, b),
                self.rw(3, &part),
                (4, &dummy, 0, 16, true),
                (6, &dummy, 0, 16, true),
                (7, &dummy, 0, 16, true),
            ];
            self.launch(
                Shader::Matmul,
                entry,
                &p(GEMM_PARTIALS),
                &binds,
                [grid[0], grid[1], splits as u32],
            );
            let binds = [self.rw(3, c), bias_bind, self.ro(5, &part)];
            self.launch(
                Shader::Matmul,
                "gemm_reduce",
                &p(flags),
                &binds,
                grid1(m * n),
            );
        }
    }

    /// One launch of the tiled `gemm` in a grouped mode (GEMM_ROW_TILES, GEMM_A_ROWS,
    /// GEMM_K_RANGES): `table`
    /// holds its row tiles or K ranges, `ridx` the compact rows' source nodes; C[M, N] with
    /// (grid y, grid z) given by the table.
    #[allow(clippy::too_many_arguments)]
    fn gemm_grouped(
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
        // Row tiles (flag 8) may pass 65,535: they fill grid y, then z (`splits` = their count).
        let (splits, grid_yz) = if flags & GEMM_ROW_TILES != 0 {
            let y = grid_yz.0.clamp(1, self.grid_y_limit.unwrap_or(65535));
            (grid_yz.0, (y, grid_yz.0.div_ceil(y)))
        } else {
            (1, grid_yz)
        };
        let p = [
            m,
            n,
            k,
            sa.0,
            sa.1,
            sb.0,
            sb.1,
            flags as usize,
            k.max(1),
            splits,
        ]
        .map(|v| v as u32);
        let dummy = self.dummy.clone();
        let binds = [
            self.ro(1, a),
            self.ro(2, b),
            self.rw(3, c),
            (4, &dummy, 0, 16, true),
            self.roi(6, ridx),
            self.roi(7, table),
        ];
        assert!(
            grid_yz.0 <= 65535 && grid_yz.1 <= 65535,
            "GPU backend: a grouped product of {m}×{n} has more than 65535 K ranges"
        );
        let grid = [n.div_ceil(64) as u32, grid_yz.0 as u32, grid_yz.1 as u32];
        self.launch(Shader::Matmul, "gemm", &p, &binds, grid);
    }

    /// The dense layout of a chunk of relations (see `RelChunk`): Z row v·g + j.
    fn dense_chunk(&mut self, ws: &[usize], rels: &[Csr], rels_t: &[Csr], n: usize) -> RelChunk {
        let gc = ws.len() as u32;
        // Forward: row u lists (v·gc + j) over the chunk's relations j, in order.
        let (mut fo, mut fi) = (vec![0u32], Vec::new());
        for u in 0..n {
            for (j, &r) in ws.iter().enumerate() {
                if r == 0 {
                    fi.push(u as u32 * gc + j as u32);
                } else {
                    fi.extend(rel_row(r, rels, u).iter().map(|&v| v * gc + j as u32));
                }
            }
            fo.push(fi.len() as u32);
        }
        // Backward: row (v·gc + j) lists the receivers u of v in relation ws[j].
        let (mut bo, mut bi) = (vec![0u32], Vec::new());
        for v in 0..n {
            for &r in ws {
                if r == 0 {
                    bi.push(v as u32);
                } else {
                    bi.extend_from_slice(rel_row(r, rels_t, v));
                }
                bo.push(bi.len() as u32);
            }
        }
        RelChunk {
            ws: ws.to_vec(),
            rows: n * ws.len(),
            fwd: (self.upload_idx(&fo), self.upload_idx(&fi)),
            bwd: (self.upload_idx(&bo), self.upload_idx(&bi)),
            compact: None,
        }
    }

    /// db[C] = column sums of dy[N, C]: chunk partials, then a sum over chunks in order.
    fn col_sums(&mut self, dy: &GpuTensor, n: usize, c: usize) -> GpuTensor {
        let db = self.alloc(&[c], "bias gradient");
        let rpc = n.div_ceil(1024).max(64);
        let chunks = n.div_ceil(rpc);
        let part = self.alloc(&[chunks.max(1), c], "column-sum partials");
        let p = [
            n as u32,
            c as u32,
            0,
            0,
            0,
            0,
            0,
            0,
            rpc as u32,
            chunks as u32,
        ];
        let cg = c.div_ceil(64) as u32;
        let binds = [self.ro(1, dy), self.rw(3, &part)];
        self.launch(
            Shader::Matmul,
            "col_sums_partial",
            &p,
            &binds,
            [cg, chunks as u32, 1],
        );
        let binds = [self.rw(3, &db), self.ro(5, &part)];
        self.launch(Shader::Matmul, "col_sums_reduce", &p, &binds, [cg, 1, 1]);
        db
    }

    /// An element-wise launch over `n` outputs.
    fn ew(&mut self, sh: Shader, entry: &'static str, n: usize, p: &[u32], binds: &[Bind]) {
        let mut params = vec![n as u32];
        params.extend_from_slice(p);
        self.launch(sh, entry, &params, binds, grid1(n));
    }

    fn im2col(&mut self, x: &GpuTensor, k: usize, stride: usize) -> (GpuTensor, usize) {
        let (n, t, ci) = (x.shape[0], x.shape[1], x.shape[2]);
        let pad = (k - 1) / 2;
        let to = (t + 2 * pad - k) / stride + 1;
        let cols = self.alloc(&[n * to, ci * k], "conv1d im2col columns");
        let p = [t, ci, k, stride, pad, to].map(|v| v as u32);
        let binds = [self.ro(1, x), self.rw(3, &cols)];
        self.ew(Shader::Conv1d, "im2col", cols.len(), &p, &binds);
        (cols, to)
    }

    /// out[rows, c] (+)= CSR gather-sum of x read as rows of c values (see laneconv.wgsl).
    #[allow(clippy::too_many_arguments)]
    fn gather_into(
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
        let binds = [
            self.ro(1, x),
            self.rw(3, out),
            self.roi(4, offsets),
            self.roi(5, idx),
        ];
        self.ew(
            Shader::Laneconv,
            "csr_gather_sum",
            rows * c,
            &[c as u32, acc as u32],
            &binds,
        );
    }

    /// The row-wise concatenation of same-width matrices (one tensor as it is).
    fn stack_rows(&mut self, ts: &[&GpuTensor]) -> GpuTensor {
        if let [t] = ts {
            return (*t).clone();
        }
        let cols = ts[0].cols();
        let rows: usize = ts.iter().map(|t| t.rows()).sum();
        let out = self.alloc(&[rows, cols], "stacked rows");
        let mut off = 0u64;
        for t in ts {
            assert_eq!(t.cols(), cols, "stack_rows widths");
            let bytes = t.len() as u64 * 4;
            if bytes > 0 {
                self.cmds.push(Cmd::Copy {
                    src: t.buf.clone(),
                    src_off: t.off,
                    dst: out.buf.clone(),
                    dst_off: off,
                    bytes,
                });
            }
            off += bytes;
        }
        out
    }

    /// `parts` equal row blocks of t as separate tensors (t itself for one part).
    fn split_rows(&mut self, t: &GpuTensor, parts: usize) -> Vec<GpuTensor> {
        if parts == 1 {
            return vec![t.clone()];
        }
        let (rows, cols) = (t.rows() / parts, t.cols());
        let bytes = (rows * cols) as u64 * 4;
        (0..parts)
            .map(|p| {
                let out = self.alloc(&[rows, cols], "split rows");
                if bytes > 0 {
                    self.cmds.push(Cmd::Copy {
                        src: t.buf.clone(),
                        src_off: t.off + p as u64 * bytes,
                        dst: out.buf.clone(),
                        dst_off: 0,
                        bytes,
                    });
                }
                out
            })
            .collect()
    }

    /// The packed layout of tensors of these lengths: each starts on the storage-offset
    /// alignment (so a view binds on its own); returns (element starts, total elements).
    fn arena_layout(&self, lens: &[usize]) -> (Vec<usize>, usize) {
        let align = (self.ctx.limits.min_storage_buffer_offset_alignment as usize / 4).max(1);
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
        let arena = self.zeros(&[total]);
        for (t, &st) in ts.iter().zip(starts) {
            let bytes = t.len() as u64 * 4;
            if bytes > 0 {
                self.cmds.push(Cmd::Copy {
                    src: t.buf.clone(),
                    src_off: t.off,
                    dst: arena.buf.clone(),
                    dst_off: st as u64 * 4,
                    bytes,
                });
            }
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

    /// The device copy of the layout's starts (uploaded once per layout).
    fn starts_on_device(&mut self, starts: &[usize]) -> GpuIdx {
        if let Some((s, d)) = &self.arena_starts {
            if s == starts {
                return d.clone();
            }
        }
        let v: Vec<u32> = starts.iter().map(|&x| x as u32).collect();
        let d = self.upload_idx(&v);
        self.arena_starts = Some((starts.to_vec(), d.clone()));
        d
    }

    /// Whether the packed path applies: a few tensors or more, and the arena fits a binding.
    fn packable(&self, lens: &[usize]) -> Option<(Vec<usize>, usize)> {
        let (starts, total) = self.arena_layout(lens);
        let fits = total > 0 && total as u64 * 4 <= self.max_binding() && total < u32::MAX as usize;
        (lens.len() > 1 && fits).then_some((starts, total))
    }

    fn add_acc(&mut self, acc: &GpuTensor, x: &GpuTensor) {
        let binds = [self.ro(1, x), self.rw(3, acc)];
        self.ew(Shader::Elementwise, "add_acc", acc.len(), &[], &binds);
    }

    /// The gradient accumulated so far for input `x`, ready to be added into in place: the
    /// backward's epilogue writes old + new there (a copy first if another tensor shares it).
    fn grad_acc(&mut self, mut acc: GpuTensor, x: &GpuTensor) -> GpuTensor {
        assert_eq!(acc.len(), x.len(), "gradient accumulator of another size");
        self.make_unique(&mut acc);
        acc.shape = x.shape.clone();
        acc
    }

    /// linear_backward with dx written to (or, with `add`, added into) the given tensor.
    fn linear_bwd(
        &mut self,
        x: &GpuTensor,
        w: &GpuTensor,
        dy: &GpuTensor,
        dx: Option<GpuTensor>,
        add: bool,
        bias: bool,
    ) -> (Option<GpuTensor>, GpuTensor, Option<GpuTensor>) {
        let (n, i) = (x.rows(), x.cols());
        let o = w.shape[0];
        assert_eq!(dy.len(), n * o, "linear_backward: dy shape {:?}", dy.shape);
        if let Some(dx) = dx.as_ref() {
            self.gemm((n, i, o), dy, (o, 1), w, (i, 1), dx, add, None);
        }
        let dw = self.alloc(&w.shape, "linear dw");
        self.gemm((o, i, n), dy, (1, o), x, (i, 1), &dw, false, None);
        let db = bias.then(|| self.col_sums(dy, n, o));
        (dx, dw, db)
    }

    /// conv1d_backward with dx written to (or, with `add`, added into) the given tensor.
    fn conv1d_bwd(
        &mut self,
        x: &GpuTensor,
        w: &GpuTensor,
        dy: &GpuTensor,
        stride: usize,
        dx: Option<GpuTensor>,
        add: bool,
    ) -> (Option<GpuTensor>, GpuTensor) {
        let (co, ci, k) = (w.shape[0], w.shape[1], w.shape[2]);
        let (n, t) = (x.shape[0], x.shape[1]);
        let (cols, to) = self.im2col(x, k, stride);
        let kk = ci * k;
        let m = n * to;
        let dw = self.alloc(&w.shape, "conv1d dw");
        self.gemm((co, kk, m), dy, (1, co), &cols, (kk, 1), &dw, false, None);
        drop(cols);
        if let Some(dx) = dx.as_ref() {
            let dcols = self.alloc(&[m, kk], "conv1d column gradient");
            self.gemm((m, kk, co), dy, (co, 1), w, (kk, 1), &dcols, false, None);
            let p = [t, ci, k, stride, (k - 1) / 2, to, add as usize].map(|v| v as u32);
            let binds = [self.ro(1, &dcols), self.rw(3, dx)];
            self.ew(Shader::Conv1d, "col2im", n * t * ci, &p, &binds);
        }
        (dx, dw)
    }

    /// group_norm_backward with dx written to (or, with `add`, added into) the given tensor.
    #[allow(clippy::too_many_arguments)]
    fn group_norm_bwd(
        &mut self,
        x: &GpuTensor,
        gamma: &GpuTensor,
        stats: &GpuTensor,
        y: &GpuTensor,
        dy: &GpuTensor,
        relu: bool,
        dx: GpuTensor,
        add: bool,
    ) -> (GpuTensor, GpuTensor, GpuTensor) {
        let (n, fw) = (x.rows(), x.cols());
        let c = gamma.len();
        let rpc = n.div_ceil(1024).max(32);
        let chunks = n.div_ceil(rpc);
        let p = [n, fw, c, relu as usize, rpc, chunks, 0, add as usize].map(|v| v as u32);
        let binds = [
            self.ro(1, x),
            self.ro(2, gamma),
            self.ro(6, stats),
            self.ro(7, y),
            self.ro(8, dy),
            self.rw(9, &dx),
        ];
        let (entry, grid) = self.gn_entry(n, fw, "group_norm_backward", "group_norm_backward_rows");
        self.launch(Shader::Norm, entry, &p, &binds, grid);
        let part = self.alloc(&[chunks.max(1), 2 * c], "group_norm dγ/dβ partials");
        let binds = [
            self.ro(1, x),
            self.ro(6, stats),
            self.ro(7, y),
            self.ro(8, dy),
            self.rw(10, &part),
        ];
        let cg = c.div_ceil(64) as u32;
        self.launch(
            Shader::Norm,
            "group_norm_backward_params",
            &p,
            &binds,
            [cg, chunks as u32, 1],
        );
        let dg = self.alloc(&gamma.shape, "group_norm dγ");
        let db = self.alloc(&gamma.shape, "group_norm dβ");
        let binds = [self.ro(11, &part), self.rw(12, &dg), self.rw(13, &db)];
        let g2 = (2 * c).div_ceil(64) as u32;
        self.launch(
            Shader::Norm,
            "group_norm_backward_reduce",
            &p,
            &binds,
            [g2, 1, 1],
        );
        (dx, dg, db)
    }

    /// lane_conv_backward with dx written to (or, with `add`, added into) the given tensor.
    fn lane_conv_bwd(
        &mut self,
        x: &GpuTensor,
        ws: &[&GpuTensor],
        rels: &GpuRels,
        dy: &GpuTensor,
        dx: Option<GpuTensor>,
        add: bool,
    ) -> (Option<GpuTensor>, Vec<GpuTensor>) {
        let (m, c) = (x.rows(), x.cols());
        let o = ws[0].shape[0];
        rels.check(m, o, ws.len());
        if m == 0 {
            return (dx, ws.iter().map(|w| self.zeros(&w.shape)).collect());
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
            let dw = self.alloc(&[g * o, c], "lane_conv stacked weight gradients");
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
                (o.div_ceil(64), k.n_kranges),
            );
            let p = [o, c, 0, 0, 0, 0, 0, 0, 0, g].map(|v| v as u32);
            let binds = [self.rw(3, &dw), self.ro(5, &part), self.roi(7, &k.kstart)];
            self.launch(
                Shader::Matmul,
                "gemm_reduce_grouped",
                &p,
                &binds,
                grid1(g * o * c),
            );
            for (&r, d) in ch.ws.iter().zip(self.split_rows(&dw, g)) {
                dws[r] = Some(d);
            }
        }
        let dws = dws
            .into_iter()
            .zip(ws)
            .map(|(d, w)| d.unwrap_or_else(|| self.zeros(&w.shape)))
            .collect();
        (dx, dws)
    }
}

/// The LaneConv relations of a batch in sender-compacted stacked form (see laneconv.wgsl): the
/// centre (the identity relation) and every non-empty relation, in chunks of relations so that
/// the products Z (at most N × chunk·C) and the weight-gradient partials fit one binding.
#[derive(Clone)]
pub struct GpuRels {
    rows: usize,
    channels: usize,
    /// Weights of the LaneConv: the centre plus one per relation.
    weights: usize,
    chunks: Vec<RelChunk>,
}

/// Row u of relation r ≥ 1 of `cs` (the relations' CSRs, or their transposes).
fn rel_row(r: usize, cs: &[Csr], u: usize) -> &[u32] {
    let c = &cs[r - 1];
    &c.idx[c.offsets[u] as usize..c.offsets[u + 1] as usize]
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

impl Backend for GpuBackend {
    type T = GpuTensor;
    type I = GpuIdx;
    type R = GpuRels;

    /// One single-workgroup flag kernel per tensor and one small read-back (a flag per
    /// tensor), instead of downloading every gradient.
    fn first_non_finite(&mut self, xs: &[&GpuTensor]) -> Option<usize> {
        if xs.is_empty() {
            return None;
        }
        let lens: Vec<usize> = xs.iter().map(|x| x.len()).collect();
        // Zeroed, so the flags of empty tensors (no dispatch) read as finite.
        let flags = self.zeros(&[xs.len()]);
        if let Some((starts, total)) = self.packable(&lens) {
            // All tensors in one arena (padding zero), one dispatch flags the tensor of every
            // non-finite element.
            let arena = self.pack_copy(xs, &starts, total);
            let st = self.starts_on_device(&starts);
            let binds = [self.ro(1, &arena), self.rw(3, &flags), self.roi(4, &st)];
            self.ew(
                Shader::Elementwise,
                "non_finite_flags_packed",
                total,
                &[xs.len() as u32],
                &binds,
            );
        } else {
            for (i, x) in xs.iter().enumerate() {
                if x.is_empty() {
                    continue;
                }
                let binds = [self.ro(1, x), self.rw(3, &flags)];
                self.launch(
                    Shader::Elementwise,
                    "non_finite_flag",
                    &[x.len() as u32, i as u32],
                    &binds,
                    grid1(256),
                );
            }
        }
        self.download(&flags).iter().position(|&f| f != 0.0)
    }

    fn sync(&mut self) {
        GpuBackend::sync(self)
    }

    fn device_bytes(&self) -> Option<u64> {
        Some(self.pool_stats().bytes_created)
    }

    fn dispatch_stats(&self) -> Option<(u64, f64)> {
        Some((self.n_dispatches, self.host_ns as f64 * 1e-9))
    }

    fn name(&self) -> String {
        format!(
            "gpu ({}, {:?}{})",
            self.ctx.info.name,
            self.ctx.info.backend,
            if self.ctx.is_software {
                ", software"
            } else {
                ""
            }
        )
    }
    fn shape<'a>(&self, t: &'a GpuTensor) -> &'a [usize] {
        &t.shape
    }
    fn upload(&mut self, data: &[f32], shape: &[usize]) -> GpuTensor {
        assert_eq!(
            data.len(),
            shape.iter().product::<usize>(),
            "upload: data vs shape {shape:?}"
        );
        let t = self.alloc(shape, "uploaded tensor");
        self.write_bytes(&t.buf, 0, bytemuck::cast_slice(data));
        t
    }
    fn upload_idx(&mut self, data: &[u32]) -> GpuIdx {
        let bytes = data.len() as u64 * 4;
        self.check_size(bytes, "index tensor", &[data.len()]);
        let max = self.ctx.limits.max_buffer_size;
        let buf = self.pool.get(&self.ctx.device, bytes, false, max);
        self.write_bytes(&buf, 0, bytemuck::cast_slice(data));
        GpuIdx {
            buf,
            len: data.len(),
        }
    }
    fn download(&mut self, t: &GpuTensor) -> Vec<f32> {
        let b = self.read_bytes(&t.buf, t.off, t.len() as u64 * 4);
        bytemuck::pod_collect_to_vec(&b)
    }
    fn zeros(&mut self, shape: &[usize]) -> GpuTensor {
        let t = self.alloc(shape, "zeros");
        self.cmds.push(Cmd::Clear(t.buf.clone()));
        t
    }
    fn reshape(&mut self, t: &GpuTensor, shape: &[usize]) -> GpuTensor {
        assert_eq!(t.len(), shape.iter().product::<usize>(), "reshape size");
        GpuTensor {
            buf: t.buf.clone(),
            off: t.off,
            shape: shape.to_vec(),
        }
    }

    fn linear_forward(&mut self, x: &GpuTensor, w: &GpuTensor, b: Option<&GpuTensor>) -> GpuTensor {
        let (n, i) = (x.rows(), x.cols());
        let o = w.shape[0];
        assert_eq!(w.cols(), i, "linear: x has {i} columns, w is {:?}", w.shape);
        let y = self.alloc(&[n, o], "linear output");
        self.gemm((n, o, i), x, (i, 1), w, (1, i), &y, false, b);
        y
    }
    fn linear_backward(
        &mut self,
        x: &GpuTensor,
        w: &GpuTensor,
        dy: &GpuTensor,
        dx: DxInto<GpuTensor>,
        bias: bool,
    ) -> LinearGrads<GpuTensor> {
        let (dx, add) = match dx {
            DxInto::Skip => (None, false),
            DxInto::New => (Some(self.alloc(&x.shape, "linear dx")), false),
            DxInto::Add(acc) => (Some(self.grad_acc(acc, x)), true),
        };
        let (dx, dw, db) = self.linear_bwd(x, w, dy, dx, add, bias);
        LinearGrads { dx, dw, db }
    }

    fn conv1d_forward(&mut self, x: &GpuTensor, w: &GpuTensor, stride: usize) -> GpuTensor {
        let (co, ci, k) = (w.shape[0], w.shape[1], w.shape[2]);
        assert_eq!(x.shape[2], ci, "conv1d: x {:?} vs w {:?}", x.shape, w.shape);
        let n = x.shape[0];
        let (cols, to) = self.im2col(x, k, stride);
        let kk = ci * k;
        let y = self.alloc(&[n, to, co], "conv1d output");
        self.gemm(
            (n * to, co, kk),
            &cols,
            (kk, 1),
            w,
            (1, kk),
            &y,
            false,
            None,
        );
        y
    }
    fn conv1d_backward(
        &mut self,
        x: &GpuTensor,
        w: &GpuTensor,
        dy: &GpuTensor,
        stride: usize,
        dx: DxInto<GpuTensor>,
    ) -> Conv1dGrads<GpuTensor> {
        let (dx, add) = match dx {
            DxInto::Skip => (None, false),
            DxInto::New => (Some(self.alloc(&x.shape, "conv1d dx")), false),
            DxInto::Add(acc) => (Some(self.grad_acc(acc, x)), true),
        };
        let (dx, dw) = self.conv1d_bwd(x, w, dy, stride, dx, add);
        Conv1dGrads { dx, dw }
    }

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
        let p = [n, fw, c, relu as usize, 0, 0, res.is_some() as usize].map(|v| v as u32);
        let binds = [
            self.ro(1, x),
            self.ro(2, gamma),
            self.ro(3, beta),
            self.rw(4, &y),
            self.rw(5, &stats),
            // Without a residual the kernel never reads it; x stands in for the binding.
            self.ro(14, res.unwrap_or(x)),
        ];
        let (entry, grid) = self.gn_entry(n, fw, "group_norm_forward", "group_norm_forward_rows");
        self.launch(Shader::Norm, entry, &p, &binds, grid);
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
    ) -> GroupNormGrads<GpuTensor> {
        let (dx, add) = match acc {
            Some(acc) => (self.grad_acc(acc, x), true),
            None => (self.alloc(&x.shape, "group_norm dx"), false),
        };
        let (dx, dgamma, dbeta) = self.group_norm_bwd(x, gamma, stats, y, dy, relu, dx, add);
        GroupNormGrads { dx, dgamma, dbeta }
    }

    fn relu_forward(&mut self, x: &GpuTensor) -> GpuTensor {
        let y = self.alloc(&x.shape, "relu output");
        let binds = [self.ro(1, x), self.rw(3, &y)];
        self.ew(Shader::Elementwise, "relu_forward", x.len(), &[], &binds);
        y
    }
    fn relu_backward(&mut self, y: &GpuTensor, dy: &GpuTensor) -> GpuTensor {
        assert_eq!(y.len(), dy.len(), "relu_backward shapes");
        let dx = self.alloc(&y.shape, "relu dx");
        let binds = [self.ro(1, y), self.ro(2, dy), self.rw(3, &dx)];
        self.ew(Shader::Elementwise, "relu_backward", y.len(), &[], &binds);
        dx
    }
    fn add_forward(&mut self, a: &GpuTensor, b: &GpuTensor, relu: bool) -> GpuTensor {
        assert_eq!(a.len(), b.len(), "add: {:?} vs {:?}", a.shape, b.shape);
        let y = self.alloc(&a.shape, "add output");
        let binds = [self.ro(1, a), self.ro(2, b), self.rw(3, &y)];
        self.ew(
            Shader::Elementwise,
            "add_forward",
            a.len(),
            &[relu as u32],
            &binds,
        );
        y
    }
    fn upsample2_forward(&mut self, x: &GpuTensor) -> GpuTensor {
        let (n, t, c) = (x.shape[0], x.shape[1], x.shape[2]);
        let y = self.alloc(&[n, 2 * t, c], "upsample2 output");
        let binds = [self.ro(1, x), self.rw(3, &y)];
        self.ew(
            Shader::Elementwise,
            "upsample2_forward",
            y.len(),
            &[t as u32, c as u32],
            &binds,
        );
        y
    }
    fn upsample2_backward(&mut self, dy: &GpuTensor) -> GpuTensor {
        let (n, t2, c) = (dy.shape[0], dy.shape[1], dy.shape[2]);
        let t = t2 / 2;
        let dx = self.alloc(&[n, t, c], "upsample2 dx");
        let binds = [self.ro(1, dy), self.rw(3, &dx)];
        self.ew(
            Shader::Elementwise,
            "upsample2_backward",
            dx.len(),
            &[t as u32, c as u32],
            &binds,
        );
        dx
    }
    fn last_step_forward(&mut self, x: &GpuTensor) -> GpuTensor {
        let (n, t, c) = (x.shape[0], x.shape[1], x.shape[2]);
        let y = self.alloc(&[n, c], "last_step output");
        let binds = [self.ro(1, x), self.rw(3, &y)];
        self.ew(
            Shader::Elementwise,
            "last_step_forward",
            n * c,
            &[t as u32, c as u32],
            &binds,
        );
        y
    }
    fn last_step_backward(&mut self, dy: &GpuTensor, t: usize) -> GpuTensor {
        let (n, c) = (dy.rows(), dy.cols());
        let dx = self.alloc(&[n, t, c], "last_step dx");
        let binds = [self.ro(1, dy), self.rw(3, &dx)];
        self.ew(
            Shader::Elementwise,
            "last_step_backward",
            n * t * c,
            &[t as u32, c as u32],
            &binds,
        );
        dx
    }
    fn csr_gather_sum(
        &mut self,
        offsets: &GpuIdx,
        idx: &GpuIdx,
        rows: usize,
        x: &GpuTensor,
        acc: Option<GpuTensor>,
    ) -> GpuTensor {
        let Some(mut acc) = acc else {
            let mut shape = x.shape.clone();
            shape[0] = rows;
            let y = self.alloc(&shape, "csr_gather_sum output");
            self.gather_into(offsets, idx, rows, x.cols(), x, &y, false);
            return y;
        };
        self.make_unique(&mut acc);
        assert_eq!(
            acc.len(),
            rows * x.cols(),
            "csr_gather_sum: accumulator size"
        );
        self.gather_into(offsets, idx, rows, x.cols(), x, &acc, true);
        acc
    }
    fn pair_add(
        &mut self,
        a: &GpuTensor,
        b: &GpuTensor,
        ib: &GpuIdx,
        c: &GpuTensor,
        ic: &GpuIdx,
    ) -> GpuTensor {
        let (p, w) = (a.rows(), a.cols());
        assert!(
            ib.len >= p && ic.len >= p,
            "pair_add: {p} pairs, index lengths {} / {}",
            ib.len,
            ic.len
        );
        let y = self.alloc(&a.shape, "pair_add output");
        let binds = [
            self.ro(1, a),
            self.ro(2, b),
            self.rw(3, &y),
            self.roi(4, ib),
            self.roi(5, ic),
            self.ro(6, c),
        ];
        self.ew(Shader::Elementwise, "pair_add", p * w, &[w as u32], &binds);
        y
    }
    fn concat_cols(&mut self, xs: &[&GpuTensor]) -> GpuTensor {
        let n = xs[0].rows();
        let total: usize = xs.iter().map(|x| x.cols()).sum();
        let y = self.alloc(&[n, total], "concat_cols output");
        let mut off = 0;
        for x in xs {
            let w = x.cols();
            assert_eq!(x.rows(), n, "concat_cols rows");
            let binds = [self.ro(1, x), self.rw(3, &y)];
            self.ew(
                Shader::Elementwise,
                "concat_cols",
                n * w,
                &[w as u32, total as u32, off as u32],
                &binds,
            );
            off += w;
        }
        y
    }
    fn split_cols(&mut self, x: &GpuTensor, widths: &[usize]) -> Vec<GpuTensor> {
        let (n, c) = (x.rows(), x.cols());
        assert_eq!(widths.iter().sum::<usize>(), c, "split_cols widths");
        let mut off = 0;
        let mut outs = Vec::new();
        for &w in widths {
            let y = self.alloc(&[n, w], "split_cols part");
            let binds = [self.ro(1, x), self.rw(3, &y)];
            self.ew(
                Shader::Elementwise,
                "split_cols",
                n * w,
                &[w as u32, c as u32, off as u32],
                &binds,
            );
            off += w;
            outs.push(y);
        }
        outs
    }
    fn repeat_rows(&mut self, x: &GpuTensor, k: usize) -> GpuTensor {
        let (n, c) = (x.rows(), x.cols());
        let y = self.alloc(&[n * k, c], "repeat_rows output");
        let binds = [self.ro(1, x), self.rw(3, &y)];
        self.ew(
            Shader::Elementwise,
            "repeat_rows",
            n * k * c,
            &[k as u32, c as u32],
            &binds,
        );
        y
    }
    fn sum_row_groups(&mut self, dy: &GpuTensor, k: usize) -> GpuTensor {
        let c = dy.cols();
        let n = dy.rows() / k;
        let y = self.alloc(&[n, c], "sum_row_groups output");
        let binds = [self.ro(1, dy), self.rw(3, &y)];
        self.ew(
            Shader::Elementwise,
            "sum_row_groups",
            n * c,
            &[k as u32, c as u32],
            &binds,
        );
        y
    }
    fn add_n(&mut self, xs: &[&GpuTensor]) -> GpuTensor {
        if xs.len() == 1 {
            return self.copy_of(xs[0]);
        }
        // Left to right, as the CPU: ((x0 + x1) + x2) + …
        let out = self.add_forward(xs[0], xs[1], false);
        for x in &xs[2..] {
            assert_eq!(x.len(), out.len(), "add_n shapes");
            self.add_acc(&out, x);
        }
        out
    }
    fn dest_offsets(&mut self, off: &GpuTensor, ctrs: &GpuTensor, k: usize) -> GpuTensor {
        let n = off.rows();
        let per = off.cols() / k;
        let e = self.alloc(&[n * k, 2], "dest_offsets output");
        let binds = [self.ro(1, off), self.ro(2, ctrs), self.rw(3, &e)];
        let p = [k as u32, per as u32, off.cols() as u32];
        self.ew(Shader::Elementwise, "dest_offsets", n * k * 2, &p, &binds);
        e
    }

    fn lane_relations(
        &mut self,
        rels: &[Csr],
        rels_t: &[Csr],
        num_nodes: usize,
        channels: usize,
    ) -> GpuRels {
        // Stacked relations: the centre (weight 0, the identity), then the non-empty rels in
        // order (an empty relation contributes nothing; its weight gradient is zero). As many
        // per chunk as keep Z within one binding (and the weight-gradient partials too).
        let n = num_nodes;
        let c = channels.max(1);
        let kept: Vec<usize> = std::iter::once(0)
            .chain((1..=rels.len()).filter(|&r| !rels[r - 1].idx.is_empty()))
            .collect();
        let per_rel = (n.max(1) * c * 4) as u64;
        let max_parts = (self.max_binding() / (c * c * 4) as u64) as usize;
        let g = ((self.max_binding() / per_rel) as usize)
            .min(max_parts)
            .clamp(1, kept.len());
        let mut chunks = Vec::new();
        for ws in kept.chunks(g) {
            if channels < 64 {
                chunks.push(self.dense_chunk(ws, rels, rels_t, n));
                continue;
            }
            // Compact rows: block j = the senders of relation ws[j] (nodes with a receiver).
            let mut ridx: Vec<u32> = Vec::new();
            let mut starts = Vec::new();
            // pos[j][v]: compact row of node v in block j (u32::MAX: not a sender).
            let mut pos = vec![vec![u32::MAX; n]; ws.len()];
            for (j, &r) in ws.iter().enumerate() {
                starts.push(ridx.len());
                for (v, p) in pos[j].iter_mut().enumerate() {
                    if r == 0 || !rel_row(r, rels_t, v).is_empty() {
                        *p = ridx.len() as u32;
                        ridx.push(v as u32);
                    }
                }
            }
            let rows = ridx.len();
            starts.push(rows);
            // Row tiles of 64 within each block (the GEMM's tile height).
            let mut tiles = Vec::new();
            for j in 0..ws.len() {
                for t0 in (starts[j]..starts[j + 1]).step_by(64) {
                    tiles.extend([t0, starts[j + 1], j * c * c].map(|v| v as u32));
                }
            }
            // K ranges of dW: ~256 in all (enough workgroups on a large GPU), each ≥ 256 rows,
            // their partials within one binding.
            let mut kch = (rows.div_ceil(256)).max(256);
            let ranges = |kch: usize| -> usize {
                (0..ws.len())
                    .map(|j| (starts[j + 1] - starts[j]).div_ceil(kch))
                    .sum()
            };
            while ranges(kch) > max_parts.max(1) && kch < rows {
                kch *= 2;
            }
            let (mut kr, mut ks) = (Vec::new(), vec![0u32]);
            for j in 0..ws.len() {
                for k0 in (starts[j]..starts[j + 1]).step_by(kch) {
                    kr.extend([k0 as u32, (k0 + kch).min(starts[j + 1]) as u32]);
                }
                ks.push((kr.len() / 2) as u32);
            }
            // Forward: row u lists its senders' compact rows, relation by relation in order.
            let (mut fo, mut fi) = (vec![0u32], Vec::new());
            for u in 0..n {
                for (j, &r) in ws.iter().enumerate() {
                    if r == 0 {
                        fi.push(pos[j][u]);
                    } else {
                        fi.extend(rel_row(r, rels, u).iter().map(|&v| pos[j][v as usize]));
                    }
                }
                fo.push(fi.len() as u32);
            }
            // Backward: compact row (j, v) lists the receivers of v in relation ws[j].
            let (mut bo, mut bi) = (vec![0u32], Vec::new());
            for (j, &r) in ws.iter().enumerate() {
                for &v in &ridx[starts[j]..starts[j + 1]] {
                    if r == 0 {
                        bi.push(v);
                    } else {
                        bi.extend_from_slice(rel_row(r, rels_t, v as usize));
                    }
                    bo.push(bi.len() as u32);
                }
            }
            // dx: node v gathers its compact rows, block by block.
            let (mut so, mut si) = (vec![0u32], Vec::new());
            for v in 0..n {
                si.extend(pos.iter().map(|p| p[v]).filter(|&q| q != u32::MAX));
                so.push(si.len() as u32);
            }
            let compact = Compact {
                ridx: self.upload_idx(&ridx),
                n_tiles: tiles.len() / 3,
                tiles: self.upload_idx(&tiles),
                n_kranges: kr.len() / 2,
                kranges: self.upload_idx(&kr),
                kstart: self.upload_idx(&ks),
                smap: (self.upload_idx(&so), self.upload_idx(&si)),
            };
            chunks.push(RelChunk {
                ws: ws.to_vec(),
                rows,
                fwd: (self.upload_idx(&fo), self.upload_idx(&fi)),
                bwd: (self.upload_idx(&bo), self.upload_idx(&bi)),
                compact: Some(compact),
            });
        }
        GpuRels {
            rows: n,
            channels,
            weights: rels.len() + 1,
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
        let (dx, dws) = match dx {
            DxInto::Skip => self.lane_conv_bwd(x, ws, rels, dy, None, false),
            DxInto::New => {
                let dx = self.alloc(&x.shape, "lane_conv dx");
                self.lane_conv_bwd(x, ws, rels, dy, Some(dx), false)
            }
            DxInto::Add(acc) => {
                let acc = self.grad_acc(acc, x);
                if rels.chunks.len() > 1 {
                    // Chunks add in turn (acc + c₀ + c₁ would round unlike acc + (c₀ + c₁)):
                    // sum the chunks first, then add them to the gradient in place.
                    let g = self.lane_conv_backward(x, ws, rels, dy, DxInto::New);
                    self.add_acc(&acc, &g.dx.expect("dx asked"));
                    (Some(acc), g.dws)
                } else {
                    self.lane_conv_bwd(x, ws, rels, dy, Some(acc), true)
                }
            }
        };
        LaneConvGrads { dx, dws }
    }

    fn pred_loss(
        &mut self,
        off: &GpuTensor,
        cls: &GpuTensor,
        inp: &LossInputs<GpuTensor, GpuIdx>,
        p: &LossParams,
    ) -> (GpuTensor, GpuTensor, GpuTensor) {
        let n = off.rows();
        let (k, t) = (p.num_modes, p.pred_steps);
        assert_eq!(off.cols(), k * t * 2, "pred_loss: offsets {:?}", off.shape);
        assert!(
            k <= 24,
            "pred_loss on the GPU supports at most 24 modes (violator bit mask)"
        );
        let params = [
            n as u32,
            k as u32,
            t as u32,
            0,
            f(p.cls_coef),
            f(p.reg_coef),
            f(p.mgn),
            f(p.cls_th),
            f(p.cls_ignore),
        ];
        let part = self.alloc(&[n, 4], "pred_loss per-actor terms");
        let info = self.alloc(&[n], "pred_loss per-actor modes");
        // terms[4] then the two loss scales the gradients read.
        let terms8 = self.alloc(&[8], "pred_loss terms");
        let binds = [
            self.ro(1, off),
            self.ro(2, cls),
            self.ro(3, &inp.ctrs),
            self.ro(4, &inp.frames),
            self.ro(5, &inp.gt),
            self.ro(6, &inp.has),
            self.rw(7, &part),
            self.rw(8, &info),
        ];
        self.launch(Shader::Loss, "pred_loss_actor", &params, &binds, grid1(n));
        let binds = [self.ro(9, &part), self.rw(10, &terms8)];
        self.launch(Shader::Loss, "pred_loss_reduce", &params, &binds, [1, 1, 1]);
        let d_cls = self.alloc(&cls.shape, "pred_loss d_cls");
        let binds = [
            self.ro(11, &info),
            self.ro(12, &terms8),
            self.rw(14, &d_cls),
        ];
        self.launch(
            Shader::Loss,
            "pred_loss_grad_cls",
            &params,
            &binds,
            grid1(n),
        );
        let d_off = self.alloc(&off.shape, "pred_loss d_off");
        let binds = [
            self.ro(1, off),
            self.ro(3, &inp.ctrs),
            self.ro(4, &inp.frames),
            self.ro(5, &inp.gt),
            self.ro(6, &inp.has),
            self.ro(11, &info),
            self.ro(12, &terms8),
            self.rw(13, &d_off),
        ];
        self.launch(
            Shader::Loss,
            "pred_loss_grad_off",
            &params,
            &binds,
            grid1(n * k * t),
        );
        let terms = GpuTensor {
            buf: terms8.buf.clone(),
            off: terms8.off,
            shape: vec![4],
        };
        (terms, d_off, d_cls)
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
        // Bias corrections in f64 then rounded, exactly as the CPU step.
        let (bc1, bc2) = p.bias_corrections();
        let params = [
            f((p.lr as f64 / bc1) as f32),
            f(bc2.sqrt() as f32),
            f(p.beta1),
            f(p.beta2),
            f(p.eps),
        ];
        let binds = [
            self.ro(1, grad),
            self.rw(2, param),
            self.rw(3, m),
            self.rw(4, v),
        ];
        self.ew(Shader::Adam, "adam_step", grad.len(), &params, &binds);
    }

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
        let (bc1, bc2) = p.bias_corrections();
        let params_u = [
            f((p.lr as f64 / bc1) as f32),
            f(bc2.sqrt() as f32),
            f(p.beta1),
            f(p.beta2),
            f(p.eps),
        ];
        let binds = [
            self.ro(1, &ga),
            self.rw(2, &pa),
            self.rw(3, &ma),
            self.rw(4, &va),
        ];
        self.ew(Shader::Adam, "adam_step", total, &params_u, &binds);
    }
}

impl Drop for GpuBackend {
    fn drop(&mut self) {
        // Pending work still runs; nothing else to release (buffers return to the pool).
        self.flush();
    }
}
