//! The CPU reference backend: every op of `Backend`, generic over f32 and f64.
//!
//! f32 is the training path (the `gemm` crate's SIMD GEMM with threads, rayon over rows); f64 serves
//! the finite-difference gradient checks. The loss and Adam live in their own files.

mod loss;
mod ops;

pub use loss::{loss_from_terms, pred_loss_cpu};
pub use ops::*;

use super::{AdamParams, Backend, LossInputs, LossParams};
use crate::backend::Csr;
use rayon::prelude::*;
use std::sync::Arc;

/// Floating-point element of the CPU backend.
pub trait Real:
    num_traits::Float
    + std::ops::MulAssign
    + Default
    + Send
    + Sync
    + std::fmt::Debug
    + std::iter::Sum
    + 'static
{
    /// C = alpha·A·B + beta·C with arbitrary row/column strides (rs = row stride, cs = column stride).
    #[allow(clippy::too_many_arguments)]
    fn gemm(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: &[Self],
        rsa: isize,
        csa: isize,
        b: &[Self],
        rsb: isize,
        csb: isize,
        beta: Self,
        c: &mut [Self],
        rsc: isize,
        csc: isize,
    ) {
        gemm_with(
            m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc, true,
        )
    }
    /// `gemm` on the calling thread only (for callers that already split work across threads).
    #[allow(clippy::too_many_arguments)]
    fn gemm_seq(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: &[Self],
        rsa: isize,
        csa: isize,
        b: &[Self],
        rsb: isize,
        csb: isize,
        beta: Self,
        c: &mut [Self],
        rsc: isize,
        csc: isize,
    ) {
        gemm_with(
            m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc, false,
        )
    }
    /// Convert from f64 (a constant).
    fn c(x: f64) -> Self;
    /// Convert to f64.
    fn f64(self) -> f64;
}

/// The body of `Real::gemm`/`gemm_seq`; `threads` allows splitting across threads.
#[allow(clippy::too_many_arguments)]
fn gemm_with<T: Real>(
    m: usize,
    k: usize,
    n: usize,
    alpha: T,
    a: &[T],
    rsa: isize,
    csa: isize,
    b: &[T],
    rsb: isize,
    csb: isize,
    beta: T,
    c: &mut [T],
    rsc: isize,
    csc: isize,
    threads: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        // With beta = 0, C is write-only (callers may pass a buffer not yet initialised).
        if beta == T::zero() {
            c.iter_mut().for_each(|v| *v = T::zero());
        } else {
            c.iter_mut().for_each(|v| *v *= beta);
        }
        return;
    }
    // Bounds are checked here once so the unsafe call below only touches the slices.
    let last =
        |r: usize, c: usize, rs: isize, cs: isize| (r - 1) as isize * rs + (c - 1) as isize * cs;
    assert!(
        (last(m, k, rsa, csa) as usize) < a.len(),
        "gemm: A too short"
    );
    assert!(
        (last(k, n, rsb, csb) as usize) < b.len(),
        "gemm: B too short"
    );
    assert!(
        (last(m, n, rsc, csc) as usize) < c.len(),
        "gemm: C too short"
    );
    if threads && m * n * k >= 1 << 20 {
        // Split across threads ourselves: the gemm crate's own split scales poorly for the
        // thin shapes that dominate here (N×128 by 128×128; 128×N by N×128). The split is a
        // function of the shape only, never of the thread count (with one thread the bands
        // run one after another), so results are the same on any machine.
        if m >= 512 && csc == 1 && rsc >= n as isize {
            // Rows of C (and A) in up to 8 contiguous bands.
            let rows = m.div_ceil(8).max(64);
            c.par_chunks_mut(rows * rsc as usize)
                .enumerate()
                .for_each(|(i, cb)| {
                    let r0 = i * rows;
                    if r0 >= m {
                        return;
                    }
                    let mr = rows.min(m - r0);
                    let a = &a[r0 * rsa as usize..];
                    gemm_with(
                        mr, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, cb, rsc, csc, false,
                    );
                });
            return;
        }
        if k >= 2048 {
            // Long inner dimension (weight gradients): up to 8 partial products over bands of
            // k, added in band order.
            let groups = (k / 1024).min(8);
            let parts: Vec<Vec<T>> = (0..groups)
                .into_par_iter()
                .map(|g| {
                    let (k0, k1) = (g * k / groups, (g + 1) * k / groups);
                    let mut p = Vec::with_capacity(m * n);
                    // SAFETY: written by the beta = 0 GEMM below before any read.
                    #[allow(clippy::uninit_vec)]
                    unsafe {
                        p.set_len(m * n)
                    };
                    let a = &a[k0 * csa as usize..];
                    let b = &b[k0 * rsb as usize..];
                    gemm_with(
                        m,
                        k1 - k0,
                        n,
                        T::one(),
                        a,
                        rsa,
                        csa,
                        b,
                        rsb,
                        csb,
                        T::zero(),
                        &mut p,
                        n as isize,
                        1,
                        false,
                    );
                    p
                })
                .collect();
            for i in 0..m {
                for j in 0..n {
                    let mut acc = parts[0][i * n + j];
                    for p in &parts[1..] {
                        acc = acc + p[i * n + j];
                    }
                    let d = &mut c[i * rsc as usize + j * csc as usize];
                    *d = if beta == T::zero() {
                        alpha * acc
                    } else {
                        beta * *d + alpha * acc
                    };
                }
            }
            return;
        }
    }
    // The gemm crate splits the output, not k, between threads (each element the same sum).
    let par = if threads && m * n * k >= 1 << 18 {
        gemm::Parallelism::Rayon(rayon::current_num_threads())
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: strides are non-negative and the largest offsets were checked above.
    // gemm computes dst = alpha_g·dst + beta_g·lhs·rhs.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            csc,
            rsc,
            beta != T::zero(),
            a.as_ptr(),
            csa,
            rsa,
            b.as_ptr(),
            csb,
            rsb,
            beta,
            alpha,
            false,
            false,
            false,
            par,
        )
    }
}

macro_rules! impl_real {
    ($t:ty) => {
        impl Real for $t {
            fn c(x: f64) -> Self {
                x as $t
            }
            fn f64(self) -> f64 {
                self as f64
            }
        }
    };
}
impl_real!(f32);
impl_real!(f64);

/// A CPU tensor: shape plus shared row-major data (cheap clones, copy on write).
#[derive(Clone, Debug)]
pub struct Tensor<R> {
    pub shape: Vec<usize>,
    pub data: Arc<Vec<R>>,
}

impl<R: Real> Tensor<R> {
    pub fn new(data: Vec<R>, shape: &[usize]) -> Self {
        assert_eq!(
            data.len(),
            shape.iter().product::<usize>(),
            "tensor data does not match shape {shape:?}"
        );
        Tensor {
            shape: shape.to_vec(),
            data: Arc::new(data),
        }
    }
    pub fn zeros(shape: &[usize]) -> Self {
        Self::new(vec![R::zero(); shape.iter().product()], shape)
    }
    pub fn len(&self) -> usize {
        self.data.len()
    }
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
    /// Row count for a 2-D or higher tensor (first dimension).
    pub fn rows(&self) -> usize {
        self.shape[0]
    }
    /// Elements per row.
    pub fn cols(&self) -> usize {
        self.shape[1..].iter().product()
    }
    pub fn data_mut(&mut self) -> &mut Vec<R> {
        Arc::make_mut(&mut self.data)
    }
    pub fn to_f32(&self) -> Vec<f32> {
        self.data.iter().map(|x| x.f64() as f32).collect()
    }
}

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
        need_dx: bool,
        bias: bool,
    ) -> (Option<Tensor<R>>, Tensor<R>, Option<Tensor<R>>) {
        linear_backward(x, w, dy, need_dx, bias)
    }
    fn linear_backward_add(
        &mut self,
        x: &Tensor<R>,
        w: &Tensor<R>,
        dy: &Tensor<R>,
        mut acc: Tensor<R>,
        bias: bool,
    ) -> (Tensor<R>, Tensor<R>, Option<Tensor<R>>) {
        let (dx, dw, db) = linear_backward(x, w, dy, true, bias);
        add_assign(&mut acc, &dx.expect("dx asked"));
        (acc, dw, db)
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
        need_dx: bool,
    ) -> (Option<Tensor<R>>, Tensor<R>) {
        conv1d_backward(x, w, dy, stride, need_dx)
    }
    fn conv1d_backward_add(
        &mut self,
        x: &Tensor<R>,
        w: &Tensor<R>,
        dy: &Tensor<R>,
        stride: usize,
        mut acc: Tensor<R>,
    ) -> (Tensor<R>, Tensor<R>) {
        let (dx, dw) = conv1d_backward(x, w, dy, stride, true);
        add_assign(&mut acc, &dx.expect("dx asked"));
        (acc, dw)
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
    ) -> (Tensor<R>, Tensor<R>, Tensor<R>) {
        group_norm_backward(x, gamma, stats, y, dy, relu)
    }
    fn group_norm_backward_add(
        &mut self,
        x: &Tensor<R>,
        gamma: &Tensor<R>,
        stats: &Tensor<R>,
        y: &Tensor<R>,
        dy: &Tensor<R>,
        relu: bool,
        mut acc: Tensor<R>,
    ) -> (Tensor<R>, Tensor<R>, Tensor<R>) {
        let (dx, dg, db) = group_norm_backward(x, gamma, stats, y, dy, relu);
        add_assign(&mut acc, &dx);
        (acc, dg, db)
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
    ) -> Tensor<R> {
        csr_gather_sum(offsets, idx, rows, x)
    }
    fn csr_gather_sum_add(
        &mut self,
        offsets: &Self::I,
        idx: &Self::I,
        rows: usize,
        x: &Tensor<R>,
        mut acc: Tensor<R>,
    ) -> Tensor<R> {
        add_assign(&mut acc, &csr_gather_sum(offsets, idx, rows, x));
        acc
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
        need_dx: bool,
    ) -> (Option<Tensor<R>>, Vec<Tensor<R>>) {
        lane_conv_backward(x, ws, &rels.fwd, &rels.bwd, dy, need_dx)
    }
    fn lane_conv_backward_add(
        &mut self,
        x: &Tensor<R>,
        ws: &[&Tensor<R>],
        rels: &CpuRels,
        dy: &Tensor<R>,
        mut acc: Tensor<R>,
    ) -> (Tensor<R>, Vec<Tensor<R>>) {
        let (dx, dws) = lane_conv_backward(x, ws, &rels.fwd, &rels.bwd, dy, true);
        add_assign(&mut acc, &dx.expect("dx asked"));
        (acc, dws)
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
