//! The CPU reference backend: every op of `Backend`, generic over f32 and f64.
//!
//! f32 is the training path (the `gemm` crate's SIMD GEMM with threads, rayon over rows); f64 serves
//! the finite-difference gradient checks. The kernels live in one file per family, as the
//! shaders do (matmul, conv1d, norm, elementwise, laneconv, loss, adam); this file only
//! delegates the trait's methods to them.

mod adam;
mod conv1d;
mod elementwise;
mod laneconv;
mod loss;
mod matmul;
mod norm;
mod tensor;
#[cfg(test)]
mod tests;

pub use adam::*;
pub use conv1d::*;
pub use elementwise::*;
pub use laneconv::*;
pub use loss::{loss_from_terms, pred_loss_cpu};
pub use matmul::*;
pub use norm::*;
pub use tensor::{Real, Tensor};

use super::{
    AdamParams, Backend, Conv1dGrads, DxInto, GroupNormGrads, LaneConvGrads, LinearGrads,
    LossInputs, LossParams,
};
use crate::backend::Csr;
use std::sync::Arc;

/// The CPU backend. Stateless: tensors own their data.
#[derive(Default, Clone, Copy, Debug)]
pub struct CpuBackend<R = f32> {
    _r: std::marker::PhantomData<R>,
}

impl<R: Real> CpuBackend<R> {
    pub fn new() -> Self {
        CpuBackend {
            _r: std::marker::PhantomData,
        }
    }
}

/// One CSR on the CPU: (row offsets, column indices).
pub type CpuCsr = (Arc<Vec<u32>>, Arc<Vec<u32>>);

/// The CPU's LaneConv relations: the per-relation CSRs and their transposes.
#[derive(Clone, Debug)]
pub struct CpuRels {
    pub fwd: Vec<CpuCsr>,
    pub bwd: Vec<CpuCsr>,
}

impl<R: Real> Backend for CpuBackend<R> {
    type T = Tensor<R>;
    type I = Arc<Vec<u32>>;
    type R = CpuRels;

    fn name(&self) -> String {
        format!(
            "cpu ({}, {} threads)",
            std::any::type_name::<R>(),
            rayon::current_num_threads()
        )
    }
    fn shape<'a>(&self, t: &'a Tensor<R>) -> &'a [usize] {
        &t.shape
    }
    fn upload(&mut self, data: &[f32], shape: &[usize]) -> Tensor<R> {
        Tensor::new(data.iter().map(|&x| R::c(x as f64)).collect(), shape)
    }
    fn upload_f64(&mut self, data: &[f64], shape: &[usize]) -> Tensor<R> {
        Tensor::new(data.iter().map(|&x| R::c(x)).collect(), shape)
    }
    fn upload_idx(&mut self, data: &[u32]) -> Self::I {
        Arc::new(data.to_vec())
    }
    fn download(&mut self, t: &Tensor<R>) -> Vec<f32> {
        t.to_f32()
    }
    fn zeros(&mut self, shape: &[usize]) -> Tensor<R> {
        Tensor::zeros(shape)
    }
    fn reshape(&mut self, t: &Tensor<R>, shape: &[usize]) -> Tensor<R> {
        assert_eq!(t.len(), shape.iter().product::<usize>(), "reshape size");
        Tensor {
            shape: shape.to_vec(),
            data: t.data.clone(),
        }
    }

    fn linear_forward(&mut self, x: &Tensor<R>, w: &Tensor<R>, b: Option<&Tensor<R>>) -> Tensor<R> {
        linear_forward(x, w, b)
    }
    fn linear_backward(
        &mut self,
        x: &Tensor<R>,
        w: &Tensor<R>,
        dy: &Tensor<R>,
        dx: DxInto<Tensor<R>>,
        bias: bool,
    ) -> LinearGrads<Tensor<R>> {
        linear_backward(x, w, dy, dx, bias)
    }
    fn conv1d_forward(&mut self, x: &Tensor<R>, w: &Tensor<R>, stride: usize) -> Tensor<R> {
        conv1d_forward(x, w, stride)
    }
    fn conv1d_backward(
        &mut self,
        x: &Tensor<R>,
        w: &Tensor<R>,
        dy: &Tensor<R>,
        stride: usize,
        dx: DxInto<Tensor<R>>,
    ) -> Conv1dGrads<Tensor<R>> {
        conv1d_backward(x, w, dy, stride, dx)
    }
    fn group_norm_forward(
        &mut self,
        x: &Tensor<R>,
        gamma: &Tensor<R>,
        beta: &Tensor<R>,
        res: Option<&Tensor<R>>,
        relu: bool,
    ) -> (Tensor<R>, Tensor<R>) {
        group_norm_forward(x, gamma, beta, res, relu)
    }
    fn group_norm_backward(
        &mut self,
        x: &Tensor<R>,
        gamma: &Tensor<R>,
        stats: &Tensor<R>,
        y: &Tensor<R>,
        dy: &Tensor<R>,
        relu: bool,
        acc: Option<Tensor<R>>,
    ) -> GroupNormGrads<Tensor<R>> {
        group_norm_backward(x, gamma, stats, y, dy, relu, acc)
    }
    fn relu_forward(&mut self, x: &Tensor<R>) -> Tensor<R> {
        relu_forward(x)
    }
    fn relu_backward(&mut self, y: &Tensor<R>, dy: &Tensor<R>) -> Tensor<R> {
        relu_backward(y, dy)
    }
    fn add_forward(&mut self, a: &Tensor<R>, b: &Tensor<R>, relu: bool) -> Tensor<R> {
        add_forward(a, b, relu)
    }
    fn upsample2_forward(&mut self, x: &Tensor<R>) -> Tensor<R> {
        upsample2_forward(x)
    }
    fn upsample2_backward(&mut self, dy: &Tensor<R>) -> Tensor<R> {
        upsample2_backward(dy)
    }
    fn last_step_forward(&mut self, x: &Tensor<R>) -> Tensor<R> {
        last_step_forward(x)
    }
    fn last_step_backward(&mut self, dy: &Tensor<R>, t: usize) -> Tensor<R> {
        last_step_backward(dy, t)
    }
    fn csr_gather_sum(
        &mut self,
        offsets: &Self::I,
        idx: &Self::I,
        rows: usize,
        x: &Tensor<R>,
        acc: Option<Tensor<R>>,
    ) -> Tensor<R> {
        csr_gather_sum(offsets, idx, rows, x, acc)
    }
    fn pair_add(
        &mut self,
        a: &Tensor<R>,
        b: &Tensor<R>,
        ib: &Self::I,
        c: &Tensor<R>,
        ic: &Self::I,
    ) -> Tensor<R> {
        pair_add(a, b, ib, c, ic)
    }
    fn concat_cols(&mut self, xs: &[&Tensor<R>]) -> Tensor<R> {
        concat_cols(xs)
    }
    fn split_cols(&mut self, x: &Tensor<R>, widths: &[usize]) -> Vec<Tensor<R>> {
        split_cols(x, widths)
    }
    fn repeat_rows(&mut self, x: &Tensor<R>, k: usize) -> Tensor<R> {
        repeat_rows(x, k)
    }
    fn sum_row_groups(&mut self, dy: &Tensor<R>, k: usize) -> Tensor<R> {
        sum_row_groups(dy, k)
    }
    fn add_n(&mut self, xs: &[&Tensor<R>]) -> Tensor<R> {
        add_n(xs)
    }
    fn dest_offsets(&mut self, off: &Tensor<R>, ctrs: &Tensor<R>, k: usize) -> Tensor<R> {
        dest_offsets(off, ctrs, k)
    }
    fn lane_relations(
        &mut self,
        rels: &[Csr],
        rels_t: &[Csr],
        _num_nodes: usize,
        _channels: usize,
    ) -> CpuRels {
        let up = |be: &mut Self, c: &Csr| (be.upload_idx(&c.offsets), be.upload_idx(&c.idx));
        CpuRels {
            fwd: rels.iter().map(|c| up(self, c)).collect(),
            bwd: rels_t.iter().map(|c| up(self, c)).collect(),
        }
    }
    fn lane_conv_forward(&mut self, x: &Tensor<R>, ws: &[&Tensor<R>], rels: &CpuRels) -> Tensor<R> {
        lane_conv_forward(x, ws, &rels.fwd)
    }
    fn lane_conv_backward(
        &mut self,
        x: &Tensor<R>,
        ws: &[&Tensor<R>],
        rels: &CpuRels,
        dy: &Tensor<R>,
        dx: DxInto<Tensor<R>>,
    ) -> LaneConvGrads<Tensor<R>> {
        lane_conv_backward(x, ws, &rels.fwd, &rels.bwd, dy, dx)
    }
    fn pred_loss(
        &mut self,
        off: &Tensor<R>,
        cls: &Tensor<R>,
        inp: &LossInputs<Tensor<R>, Self::I>,
        p: &LossParams,
    ) -> (Tensor<R>, Tensor<R>, Tensor<R>) {
        pred_loss_cpu(off, cls, inp, p)
    }
    fn adam_step(
        &mut self,
        param: &mut Tensor<R>,
        grad: &Tensor<R>,
        m: &mut Tensor<R>,
        v: &mut Tensor<R>,
        p: &AdamParams,
    ) {
        adam_step(param, grad, m, v, p)
    }
}
