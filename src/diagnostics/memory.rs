//! The GPU memory of one training step, estimated without a device (`lanegcn info
//! --batch-size`).
//!
//! The step runs, as `train` runs it (parameters, Adam state and the batch uploaded; loss and
//! gradients; the non-finite guard; Adam on everything), on a backend that computes nothing
//! and only keeps shapes: each tensor holds a simulated buffer of the GPU pool, with its size
//! classes and free lists (`backend::gpu::size_class`), so the estimate has the same two
//! figures as `PoolStats`: the peak of what live tensors asked for, and the peak the pool
//! held (class rounding and buffers kept free for reuse included). The GPU backend's own
//! transient buffers are modelled where they are large (LaneConv's stacked products and
//! gradients and its index tables, conv1d's im2col columns, the packed Adam and guard
//! arenas); smaller scratch (split-K GEMM, column-sum and GroupNorm partials, the arena
//! start table) is left out, which is why the estimate falls a few percent short of the peaks
//! (1–5% on lavapipe, `tests/gpu/gpu_memory.rs`).

use crate::backend::gpu::size_class;
use crate::backend::prelude::*;
use crate::backend::tables::{LaneLayout, LaneTables, TableLayout};
use crate::backend::{
    AdamParams, Conv1dGrads, DxInto, GroupNormGrads, LaneConvGrads, LinearGrads, LossInputs,
    LossParams,
};
use crate::config::{LossConfig, ModelConfig};
use crate::data::batch::Batch;
use crate::model::{DevBatch, LaneGcn, ParamSet};
use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;

/// What the estimate assumes of the adapter.
#[derive(Clone, Copy, Debug)]
pub struct DeviceLimits {
    /// `max_storage_buffer_binding_size`: LaneConv splits its stacked products to fit.
    pub max_binding: u64,
    /// `max_buffer_size`: size classes stop there.
    pub max_buffer: u64,
    /// `min_storage_buffer_offset_alignment` in bytes (the packed arenas' alignment).
    pub align: u64,
    /// The pool's memory budget, if any (`LANEGCN_GPU_MEMORY`): LaneConv's chunks shrink
    /// under it.
    pub budget: Option<u64>,
}

impl Default for DeviceLimits {
    /// A typical desktop GPU under Vulkan: 2 GiB bindings and buffers, 256 B alignment.
    fn default() -> Self {
        DeviceLimits {
            max_binding: (1 << 31) - 1,
            max_buffer: (1 << 31) - 1,
            align: 256,
            budget: None,
        }
    }
}

/// The sizes of a batch that memory depends on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BatchShape {
    pub scenarios: usize,
    pub actors: usize,
    pub nodes: usize,
    pub a2m: usize,
    pub m2a: usize,
    pub a2a: usize,
}

impl BatchShape {
    pub fn of(b: &Batch) -> BatchShape {
        BatchShape {
            scenarios: b.num_scenarios,
            actors: b.num_actors(),
            nodes: b.num_nodes(),
            a2m: b.a2m.len(),
            m2a: b.m2a.len(),
            a2a: b.a2a.len(),
        }
    }
}

/// The estimated GPU memory of one training step, in bytes.
#[derive(Clone, Copy, Debug)]
pub struct Estimate {
    pub shape: BatchShape,
    /// Parameters, their gradients and Adam's two moments (4 × 4 bytes per parameter; the
    /// guarded update's second parameter and moment arenas add 3 × 4 more, in the peaks).
    pub params_grads_adam: u64,
    /// The most bytes live tensors ask for at once (`PoolStats::peak_live_bytes`).
    pub live_peak: u64,
    /// The most bytes the pool holds (`PoolStats::peak_held_bytes`): what the device must have.
    pub pool_peak: u64,
}

/// The batch tables' layout of a GPU of limits `lim` (as `GpuBackend::table_layout`).
pub fn gpu_table_layout(lim: DeviceLimits) -> TableLayout {
    TableLayout {
        lanes: LaneLayout::Stacked {
            max_binding: lim.max_binding,
            budget: lim.budget,
        },
        f64_values: false,
    }
}

/// The training step of `batch` on the shape-only backend.
pub fn estimate(cfg: &ModelConfig, lc: &LossConfig, batch: &Batch, lim: DeviceLimits) -> Estimate {
    let mut be = Meta {
        sim: Rc::new(RefCell::new(Sim::default())),
        lim,
    };
    let ps = ParamSet::zeros(cfg);
    let mut model = LaneGcn::new(&mut be, cfg, &ps);
    let (mut m, mut v) = crate::model::adam_moments(&mut be, &model, &ps.shapes, None);
    let ap = AdamParams {
        lr: 0.0,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        step: 1,
    };
    // `train`'s step (`model::train_step`), batch upload included.
    let bt = DevBatch::upload(&mut be, batch, cfg);
    let single = crate::dist::Single;
    crate::model::train_step(&mut be, &mut model, &mut m, &mut v, &bt, lc, &ap, &single);
    let s = be.sim.borrow();
    Estimate {
        shape: BatchShape::of(batch),
        params_grads_adam: 16 * ps.num_elements() as u64,
        live_peak: s.peak_asked,
        pool_peak: s.peak_held,
    }
}

/// GEMM FLOPs of the model's forward on `batch`, counted by the shape-only backend while it
/// runs the real forward: 2·rows·in·out per linear, conv1d (2·rows·in·k·out) and LaneConv
/// relation, on the shapes the model passes. LaneConv counts every lane node in every
/// relation (how many rows a backend skips is its layout's choice), so the figure is the same
/// on every backend; the Att blocks count the rows the model runs (their query and message
/// linears only on the targets that have a pair).
pub fn forward_flops(cfg: &ModelConfig, batch: &Batch) -> f64 {
    let mut be = Meta {
        sim: Rc::new(RefCell::new(Sim::default())),
        lim: DeviceLimits::default(),
    };
    let ps = ParamSet::zeros(cfg);
    let model = LaneGcn::new(&mut be, cfg, &ps);
    let bt = DevBatch::upload(&mut be, batch, cfg);
    be.sim.borrow_mut().flops = 0.0;
    drop(model.forward(&mut be, &bt));
    let f = be.sim.borrow().flops;
    f
}

/// A representative batch of `n` AV1-sized scenes (those of `lanegcn bench`: 30 actors and
/// 55 lanes of 21 nodes, ~1,100 lane nodes each), for an estimate without data.
pub fn representative_batch(cfg: &ModelConfig, n: usize) -> Batch {
    let sc: Vec<_> = (0..n as u64)
        .map(|i| crate::data::toy::toy_scenario(1000 + i, 30, 55, 21, cfg))
        .collect();
    let refs: Vec<_> = sc.iter().collect();
    Batch::new(&refs, cfg)
}

/// The simulated pool: the same classes and free lists as `backend::gpu::pool`, no budget.
#[derive(Default)]
struct Sim {
    free: HashMap<(u64, bool), usize>,
    held: u64,
    free_bytes: u64,
    asked: u64,
    peak_held: u64,
    peak_asked: u64,
    /// GEMM FLOPs of the forward ops run so far (see [`forward_flops`]).
    flops: f64,
}

struct Buf {
    class: u64,
    asked: u64,
    readback: bool,
    sim: Rc<RefCell<Sim>>,
}

impl Drop for Buf {
    fn drop(&mut self) {
        let mut s = self.sim.borrow_mut();
        s.asked -= self.asked;
        s.free_bytes += self.class;
        *s.free.entry((self.class, self.readback)).or_default() += 1;
    }
}

/// A tensor of the shape-only backend.
#[derive(Clone)]
pub struct MT {
    shape: Vec<usize>,
    buf: Rc<Buf>,
}

/// The LaneConv relations as the GPU lays them out: per chunk of stacked weights, the rows of
/// the stacked products and the number of dW partials (the tables are in the batch's buffer).
#[derive(Clone)]
pub struct MRels {
    chunks: Vec<(usize, usize, usize)>,
}

struct Meta {
    sim: Rc<RefCell<Sim>>,
    lim: DeviceLimits,
}

fn numel(s: &[usize]) -> usize {
    s.iter().product()
}

impl Meta {
    fn buf(&mut self, bytes: u64, readback: bool) -> Rc<Buf> {
        let class = size_class(bytes, self.lim.max_buffer);
        let mut s = self.sim.borrow_mut();
        match s.free.get_mut(&(class, readback)) {
            Some(n) if *n > 0 => {
                *n -= 1;
                s.free_bytes -= class;
            }
            _ => s.held += class,
        }
        s.asked += bytes;
        s.peak_held = s.peak_held.max(s.held);
        s.peak_asked = s.peak_asked.max(s.asked);
        Rc::new(Buf {
            class,
            asked: bytes,
            readback,
            sim: self.sim.clone(),
        })
    }

    fn t(&mut self, shape: &[usize]) -> MT {
        MT {
            shape: shape.to_vec(),
            buf: self.buf(numel(shape) as u64 * 4, false),
        }
    }

    fn like(&mut self, x: &MT) -> MT {
        let s = x.shape.clone();
        self.t(&s)
    }

    /// Where a backward writes dx: the accumulator (copied when shared), else a new tensor.
    fn dx(&mut self, x: &MT, dx: DxInto<MT>) -> Option<MT> {
        match dx {
            DxInto::Skip => None,
            DxInto::New => Some(self.like(x)),
            DxInto::Add(acc) => Some(self.unique(acc)),
        }
    }

    fn unique(&mut self, acc: MT) -> MT {
        if Rc::strong_count(&acc.buf) > 1 {
            self.like(&acc)
        } else {
            acc
        }
    }

    fn rows(x: &MT) -> usize {
        x.shape.first().copied().unwrap_or(1)
    }

    fn cols(x: &MT) -> usize {
        numel(&x.shape) / Self::rows(x).max(1)
    }

    /// The packed arena layout of `lens` elements: its total in elements.
    fn arena(&self, lens: &[usize]) -> Option<usize> {
        let a = (self.lim.align as usize / 4).max(1);
        let total: usize = lens.iter().map(|n| n.div_ceil(a) * a).sum();
        (lens.len() > 1 && total > 0 && total as u64 * 4 <= self.lim.max_binding).then_some(total)
    }

    /// Make `ts` views of one arena (copying them there unless they already are).
    fn pack_in_place(&mut self, ts: &mut [MT], total: usize) {
        let packed = ts.iter().all(|t| Rc::ptr_eq(&t.buf, &ts[0].buf))
            && Rc::strong_count(&ts[0].buf) == ts.len();
        if !packed {
            let arena = self.t(&[total]);
            for t in ts.iter_mut() {
                t.buf = arena.buf.clone();
            }
        }
    }
}

impl TensorOps for Meta {
    type T = MT;
    type I = Rc<Buf>;
    type R = MRels;
    fn name(&self) -> String {
        "memory estimate".into()
    }
    fn shape<'a>(&self, t: &'a MT) -> &'a [usize] {
        &t.shape
    }
    fn upload(&mut self, _data: &[f32], shape: &[usize]) -> MT {
        self.t(shape)
    }
    /// One buffer for the whole batch, as the GPU's `upload_batch` lays it out.
    fn upload_batch(
        &mut self,
        tensors: &[(&[f32], &[usize])],
        idx: &[&[u32]],
    ) -> (Vec<MT>, Vec<Rc<Buf>>) {
        let a = (self.lim.align as usize / 4).max(1);
        let total: usize = tensors
            .iter()
            .map(|(d, _)| d.len())
            .chain(idx.iter().map(|d| d.len()))
            .map(|n| n.max(1).div_ceil(a) * a)
            .sum();
        let buf = self.buf(total as u64 * 4, false);
        let ts = tensors
            .iter()
            .map(|(_, s)| MT {
                shape: s.to_vec(),
                buf: buf.clone(),
            })
            .collect();
        (ts, idx.iter().map(|_| buf.clone()).collect())
    }
    fn upload_idx(&mut self, data: &[u32]) -> Rc<Buf> {
        self.buf(data.len() as u64 * 4, false)
    }
    fn download(&mut self, t: &MT) -> Vec<f32> {
        let n = numel(&t.shape);
        drop(self.buf(n as u64 * 4, true));
        vec![0.0; n]
    }
    fn zeros(&mut self, shape: &[usize]) -> MT {
        self.t(shape)
    }
    fn reshape(&mut self, t: &MT, shape: &[usize]) -> MT {
        MT {
            shape: shape.to_vec(),
            buf: t.buf.clone(),
        }
    }
    fn upload_arena(&mut self, _data: &[&[f32]], shapes: &[Vec<usize>], _o: &[usize]) -> Vec<MT> {
        let lens: Vec<usize> = shapes.iter().map(|s| numel(s)).collect();
        let Some(total) = self.arena(&lens) else {
            return shapes.iter().map(|s| self.t(s)).collect();
        };
        let arena = self.t(&[total]);
        shapes
            .iter()
            .map(|s| MT {
                shape: s.clone(),
                buf: arena.buf.clone(),
            })
            .collect()
    }
    fn grad_arena(&mut self, params: &[MT]) -> Option<Vec<MT>> {
        let lens: Vec<usize> = params.iter().map(|t| numel(&t.shape)).collect();
        let total = self.arena(&lens)?;
        let arena = self.t(&[total]);
        Some(
            params
                .iter()
                .map(|p| MT {
                    shape: p.shape.clone(),
                    buf: arena.buf.clone(),
                })
                .collect(),
        )
    }
}

impl MatmulOps for Meta {
    fn linear_forward(&mut self, x: &MT, w: &MT, _b: Option<&MT>) -> MT {
        let rows = numel(&x.shape) / w.shape[1];
        self.sim.borrow_mut().flops += 2.0 * (rows * w.shape[1] * w.shape[0]) as f64;
        self.t(&[rows, w.shape[0]])
    }
    fn linear_backward(
        &mut self,
        x: &MT,
        w: &MT,
        _dy: &MT,
        dx: DxInto<MT>,
        bias: bool,
    ) -> LinearGrads<MT> {
        let dx = self.dx(x, dx);
        let dw = self.like(w);
        let db = bias.then(|| self.t(&[w.shape[0]]));
        LinearGrads { dx, dw, db }
    }
    fn linear_relu_forward(&mut self, x: &MT, w: &MT, b: Option<&MT>) -> MT {
        self.linear_forward(x, w, b)
    }
    fn linear_backward_relu_input(
        &mut self,
        x: &MT,
        w: &MT,
        dy: &MT,
        bias: bool,
    ) -> LinearGrads<MT> {
        self.linear_backward(x, w, dy, DxInto::New, bias)
    }
    fn linear_blocks_forward(&mut self, xs: &[&MT], w: &MT) -> Vec<MT> {
        let o = w.shape[0];
        xs.iter()
            .map(|x| {
                let rows = x.shape[0];
                self.sim.borrow_mut().flops += 2.0 * (numel(&x.shape) * o) as f64;
                self.t(&[rows, o])
            })
            .collect()
    }
    fn linear_blocks_backward(
        &mut self,
        xs: &[&MT],
        w: &MT,
        _dys: &[&MT],
        dxs: Vec<DxInto<MT>>,
    ) -> (Vec<Option<MT>>, MT) {
        let dw = self.like(w);
        let dx = xs.iter().zip(dxs).map(|(x, d)| self.dx(x, d)).collect();
        (dx, dw)
    }
    fn linear_heads_forward(&mut self, xs: &[&MT], ws: &[&MT], _bs: &[&MT]) -> MT {
        let rows = xs[0].shape[0];
        let mut total = 0;
        for (x, w) in xs.iter().zip(ws) {
            self.sim.borrow_mut().flops += 2.0 * (numel(&x.shape) * w.shape[0]) as f64;
            total += w.shape[0];
        }
        self.t(&[rows, total])
    }
    fn linear_heads_backward(
        &mut self,
        xs: &[&MT],
        ws: &[&MT],
        dy: &MT,
        dxs: Vec<DxInto<MT>>,
    ) -> Vec<LinearGrads<MT>> {
        // The bias gradients' one column sum over all of dy, as the GPU does.
        let db_all = self.t(&[numel(&dy.shape) / dy.shape[0]]);
        let g = xs
            .iter()
            .zip(ws)
            .zip(dxs)
            .map(|((x, w), d)| {
                let dx = self.dx(x, d);
                let dw = self.like(w);
                let db = Some(self.t(&[w.shape[0]]));
                LinearGrads { dx, dw, db }
            })
            .collect();
        drop(db_all);
        g
    }
}

impl Conv1dOps for Meta {
    fn conv1d_forward(&mut self, x: &MT, w: &MT, stride: usize) -> MT {
        let (n, t, ci) = (x.shape[0], x.shape[1], x.shape[2]);
        let (co, k) = (w.shape[0], w.shape[2]);
        let to = (t + 2 * ((k - 1) / 2) - k) / stride + 1;
        self.sim.borrow_mut().flops += 2.0 * (n * to * ci * k * co) as f64;
        let cols = self.t(&[n * to, ci * k]);
        let y = self.t(&[n, to, co]);
        drop(cols);
        y
    }
    fn conv1d_backward(
        &mut self,
        x: &MT,
        w: &MT,
        dy: &MT,
        _stride: usize,
        dx: DxInto<MT>,
    ) -> Conv1dGrads<MT> {
        let (ci, k) = (w.shape[1], w.shape[2]);
        let m = dy.shape[0] * dy.shape[1];
        let cols = self.t(&[m, ci * k]);
        let dw = self.like(w);
        let wanted = dx.wanted();
        let dx = self.dx(x, dx);
        let dcols = wanted.then(|| self.t(&[m, ci * k]));
        drop((dcols, cols));
        Conv1dGrads { dx, dw }
    }
}

impl NormOps for Meta {
    fn group_norm_forward(
        &mut self,
        x: &MT,
        _gamma: &MT,
        _beta: &MT,
        _res: Option<&MT>,
        _relu: bool,
    ) -> (MT, MT) {
        let y = self.like(x);
        let stats = self.t(&[Self::rows(x), 2]);
        (y, stats)
    }
    fn group_norm_backward(
        &mut self,
        x: &MT,
        gamma: &MT,
        _stats: &MT,
        _y: &MT,
        _dy: &MT,
        _relu: bool,
        acc: Option<MT>,
        want_dres: bool,
    ) -> GroupNormGrads<MT> {
        let dx = match acc {
            Some(a) => self.unique(a),
            None => self.like(x),
        };
        let dres = want_dres.then(|| self.like(x));
        GroupNormGrads {
            dx,
            dgamma: self.like(gamma),
            dbeta: self.like(gamma),
            dres,
        }
    }
}

impl ElementwiseOps for Meta {
    fn relu_forward(&mut self, x: &MT) -> MT {
        self.like(x)
    }
    fn relu_backward(&mut self, y: &MT, _dy: &MT) -> MT {
        self.like(y)
    }
    fn add_forward(&mut self, a: &MT, _b: &MT, _relu: bool) -> MT {
        self.like(a)
    }
    fn upsample2_forward(&mut self, x: &MT) -> MT {
        self.t(&[x.shape[0], 2 * x.shape[1], x.shape[2]])
    }
    fn upsample2_backward(&mut self, dy: &MT) -> MT {
        self.t(&[dy.shape[0], dy.shape[1] / 2, dy.shape[2]])
    }
    fn last_step_forward(&mut self, x: &MT) -> MT {
        self.t(&[x.shape[0], x.shape[2]])
    }
    fn last_step_backward(&mut self, dy: &MT, t: usize) -> MT {
        self.t(&[dy.shape[0], t, dy.shape[1]])
    }
    fn pair_add(&mut self, a: &MT, _b: &MT, _ib: &Rc<Buf>, _c: &MT, _ic: &Rc<Buf>) -> MT {
        self.like(a)
    }
    fn concat_cols(&mut self, xs: &[&MT]) -> MT {
        let n = Self::rows(xs[0]);
        let c: usize = xs.iter().map(|x| Self::cols(x)).sum();
        self.t(&[n, c])
    }
    fn split_cols(&mut self, x: &MT, widths: &[usize]) -> Vec<MT> {
        let n = Self::rows(x);
        widths.iter().map(|&w| self.t(&[n, w])).collect()
    }
    fn repeat_rows(&mut self, x: &MT, k: usize) -> MT {
        self.t(&[Self::rows(x) * k, Self::cols(x)])
    }
    fn sum_row_groups(&mut self, dy: &MT, k: usize) -> MT {
        self.t(&[Self::rows(dy) / k.max(1), Self::cols(dy)])
    }
    fn add_n(&mut self, xs: &[&MT]) -> MT {
        self.like(xs[0])
    }
    fn dest_offsets(&mut self, off: &MT, _ctrs: &MT, k: usize) -> MT {
        self.t(&[Self::rows(off) * k, 2])
    }
}

impl LaneConvOps for Meta {
    fn csr_gather_sum(
        &mut self,
        _offsets: &Rc<Buf>,
        _idx: &Rc<Buf>,
        rows: usize,
        x: &MT,
        acc: Option<MT>,
    ) -> MT {
        match acc {
            Some(a) => self.unique(a),
            None => {
                let mut s = x.shape.clone();
                s[0] = rows;
                self.t(&s)
            }
        }
    }
    fn table_layout(&self) -> TableLayout {
        gpu_table_layout(self.lim)
    }
    /// The GPU's stacked tables (`gpu::lane_tables`, the launcher's chunks and K ranges),
    /// held in the batch's one buffer (`upload_batch` counted them): per chunk its weights,
    /// rows of Z and weight-gradient partials.
    fn lane_relations_from(&mut self, tables: &LaneTables, _views: &[Rc<Buf>]) -> MRels {
        let LaneTables::Stacked(t) = tables else {
            panic!("memory estimate: relation tables built for another backend's layout")
        };
        let chunks = t
            .chunks
            .iter()
            .map(|ch| {
                let parts = ch.compact.as_ref().map_or(0, |k| k.kranges.len() / 2);
                (ch.ws.len(), ch.rows, parts)
            })
            .collect();
        MRels { chunks }
    }
    fn lane_conv_forward(&mut self, x: &MT, ws: &[&MT], rels: &MRels) -> MT {
        let (m, c) = (Self::rows(x), Self::cols(x));
        let o = ws[0].shape[0];
        // Dense-equivalent: every node in every relation (the backends skip rows without a
        // sender), so that the figure does not depend on a backend's layout.
        self.sim.borrow_mut().flops += 2.0 * (m * c * o * ws.len()) as f64;
        let y = self.t(&[m, o]);
        for &(g, rows, _) in &rels.chunks {
            let w = (g > 1).then(|| self.t(&[g * o, c]));
            let z = self.t(&[rows, o]);
            drop((z, w));
        }
        y
    }
    fn lane_conv_backward(
        &mut self,
        x: &MT,
        ws: &[&MT],
        rels: &MRels,
        _dy: &MT,
        dx: DxInto<MT>,
    ) -> LaneConvGrads<MT> {
        let (c, o) = (Self::cols(x), ws[0].shape[0]);
        let wanted = dx.wanted();
        let dx = self.dx(x, dx);
        let mut dws = Vec::new();
        for &(g, rows, parts) in &rels.chunks {
            let dz = self.t(&[rows, o]);
            let dw = self.t(&[g * o, c]);
            if wanted {
                let w = (g > 1).then(|| self.t(&[g * o, c]));
                let t = self.t(&[rows, c]);
                drop((t, w));
            }
            let part = self.t(&[parts, o, c]);
            drop((part, dz));
            dws.extend((0..g).map(|_| self.t(&[o, c])));
            drop(dw);
        }
        // Empty relations get zero gradients of their own.
        while dws.len() < ws.len() {
            dws.push(self.t(&[o, c]));
        }
        LaneConvGrads { dx, dws }
    }
}

impl LossOps for Meta {
    fn pred_loss(
        &mut self,
        off: &MT,
        cls: &MT,
        _inp: &LossInputs<MT>,
        _p: &LossParams,
    ) -> (MT, MT, MT) {
        let n = Self::rows(off);
        let part = self.t(&[n, 4]);
        let info = self.t(&[n]);
        let terms = self.t(&[8]);
        let d_cls = self.like(cls);
        let d_off = self.like(off);
        drop((part, info));
        (terms, d_off, d_cls)
    }
}

impl AdamOps for Meta {
    fn first_non_finite(&mut self, xs: &[&MT]) -> Option<usize> {
        let flags = self.t(&[xs.len()]);
        let lens: Vec<usize> = xs.iter().map(|x| numel(&x.shape)).collect();
        if let Some(total) = self.arena(&lens) {
            drop(self.t(&[total]));
        }
        self.download(&flags);
        None
    }
    fn adam_step(&mut self, _p: &mut MT, _g: &MT, _m: &mut MT, _v: &mut MT, _a: &AdamParams) {}
    /// The guarded update's buffers (gpu/arena.rs): the new parameter and moment arenas, the
    /// flags and the status word read back. The backward wrote the gradients into their own
    /// tensors here (the shape-only ops ignore `write_grads_into`), so the gradient arena
    /// counted by `grad_arena` stands for them.
    fn adam_propose(
        &mut self,
        params: &[MT],
        _grads: &[MT],
        m: &[MT],
        v: &[MT],
        _p: &AdamParams,
        _terms: Option<&MT>,
    ) -> crate::backend::AdamProposal<MT> {
        let lens: Vec<usize> = params.iter().map(|t| numel(&t.shape)).collect();
        let (np, nm, nv) = match self.arena(&lens) {
            Some(total) => {
                let pa = self.t(&[total]);
                let ma = self.t(&[2 * total]);
                let view = |t: &MT, a: &MT| MT {
                    shape: t.shape.clone(),
                    buf: a.buf.clone(),
                };
                (
                    params.iter().map(|t| view(t, &pa)).collect(),
                    m.iter().map(|t| view(t, &ma)).collect(),
                    v.iter().map(|t| view(t, &ma)).collect(),
                )
            }
            None => (params.to_vec(), m.to_vec(), v.to_vec()),
        };
        let flags = self.t(&[3 * params.len()]);
        let status = self.t(&[8]);
        self.download(&status);
        drop(flags);
        crate::backend::AdamProposal {
            params: np,
            m: nm,
            v: nv,
            terms: Some(vec![0.0; 4]),
            check: Default::default(),
        }
    }
    fn adam_step_all(
        &mut self,
        params: &mut [MT],
        _grads: &[MT],
        m: &mut [MT],
        v: &mut [MT],
        _p: &AdamParams,
    ) {
        let lens: Vec<usize> = params.iter().map(|t| numel(&t.shape)).collect();
        let Some(total) = self.arena(&lens) else {
            return;
        };
        self.pack_in_place(params, total);
        self.pack_in_place(m, total);
        self.pack_in_place(v, total);
        // The gradients' packed copy, for the one update dispatch.
        drop(self.t(&[total]));
    }
}
