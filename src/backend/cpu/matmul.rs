//! Matrix products: the GEMM every kernel family builds on (the `gemm` crate's SIMD kernels,
//! with our own thread split for the thin shapes LaneGCN has) and the linear layer, forward
//! and backward. Mirrors shaders/matmul.wgsl.
//!
//! Design rule: a product's thread split depends on its shape only, so results do not depend
//! on the thread count.

use super::elementwise::{concat_cols, dx_as_asked, relu_backward, relu_forward, split_cols};
use super::tensor::vec_written;
use super::CpuBackend;
use super::{Real, Tensor};
use crate::backend::MatmulOps;
use crate::backend::{DxInto, LinearGrads};
use rayon::prelude::*;

/// C = alpha·A·B + beta·C with arbitrary row/column strides (rs = row stride, cs = column
/// stride), split across threads by shape.
#[allow(clippy::too_many_arguments)]
pub fn strided_gemm<T: Real>(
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
) {
    gemm_with(
        m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc, true,
    )
}

/// `strided_gemm` on the calling thread only (for callers that already split work across
/// threads).
#[allow(clippy::too_many_arguments)]
pub fn strided_gemm_seq<T: Real>(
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
) {
    gemm_with(
        m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc, false,
    )
}

/// The body of `strided_gemm`/`strided_gemm_seq`; `threads` allows splitting across threads.
#[allow(clippy::too_many_arguments)]
pub(super) fn gemm_with<T: Real>(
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

/// y[N, O] = x[N, I] · w[O, I]ᵀ (+ b[O]).
pub fn linear_forward<R: Real>(x: &Tensor<R>, w: &Tensor<R>, b: Option<&Tensor<R>>) -> Tensor<R> {
    let (n, i) = (x.rows(), x.cols());
    let o = w.shape[0];
    assert_eq!(w.cols(), i, "linear: x has {i} columns, w is {:?}", w.shape);
    let gemm = |y: &mut [R], beta: R| {
        strided_gemm(
            n,
            i,
            o,
            R::one(),
            &x.data,
            i as isize,
            1,
            &w.data,
            1,
            i as isize,
            beta,
            y,
            o as isize,
            1,
        )
    };
    let y = match b {
        Some(b) => {
            let mut y = b.data.repeat(n);
            gemm(&mut y, R::one());
            y
        }
        None => vec_written(n * o, |y| gemm(y, R::zero())),
    };
    Tensor::new(y, &[n, o])
}

/// dx[N, I] = dy·w as `into` asks, dw[O, I] = dyᵀ·x, db[O] = Σ_n dy if `bias`.
pub fn linear_backward<R: Real>(
    x: &Tensor<R>,
    w: &Tensor<R>,
    dy: &Tensor<R>,
    into: DxInto<Tensor<R>>,
    bias: bool,
) -> LinearGrads<Tensor<R>> {
    let (n, i) = (x.rows(), x.cols());
    let o = w.shape[0];
    assert_eq!(dy.len(), n * o, "linear_backward: dy shape {:?}", dy.shape);
    let dx = dx_as_asked(into, || {
        let dx = vec_written(n * i, |dx| {
            strided_gemm(
                n,
                o,
                i,
                R::one(),
                &dy.data,
                o as isize,
                1,
                &w.data,
                i as isize,
                1,
                R::zero(),
                dx,
                i as isize,
                1,
            )
        });
        Tensor::new(dx, &x.shape)
    });
    let dw = vec_written(o * i, |dw| {
        strided_gemm(
            o,
            n,
            i,
            R::one(),
            &dy.data,
            1,
            o as isize,
            &x.data,
            i as isize,
            1,
            R::zero(),
            dw,
            i as isize,
            1,
        )
    });
    let db = bias.then(|| Tensor::new(col_sums(&dy.data, o), &[o]));
    LinearGrads {
        dx,
        dw: Tensor::new(dw, &w.shape),
        db,
    }
}

/// Column sums of a row-major [N, C] buffer, in row order (fixed order: deterministic).
fn col_sums<R: Real>(d: &[R], c: usize) -> Vec<R> {
    let mut s = vec![R::zero(); c];
    for row in d.chunks(c) {
        for (a, &b) in s.iter_mut().zip(row) {
            *a = *a + b;
        }
    }
    s
}

/// max(x·wᵀ (+ b), 0).
pub fn linear_relu_forward<R: Real>(
    x: &Tensor<R>,
    w: &Tensor<R>,
    b: Option<&Tensor<R>>,
) -> Tensor<R> {
    relu_forward(&linear_forward(x, w, b))
}

/// `linear_backward` with a new dx masked where x ≤ 0 (x a ReLU's output).
pub fn linear_backward_relu_input<R: Real>(
    x: &Tensor<R>,
    w: &Tensor<R>,
    dy: &Tensor<R>,
    bias: bool,
) -> LinearGrads<Tensor<R>> {
    let g = linear_backward(x, w, dy, DxInto::New, bias);
    LinearGrads {
        dx: g.dx.map(|dx| relu_backward(x, &dx)),
        ..g
    }
}

/// The column blocks of w[O, ΣI_j], block j as wide as x_j.
fn blocks_of<R: Real>(xs: &[&Tensor<R>], w: &Tensor<R>) -> Vec<Tensor<R>> {
    let widths: Vec<usize> = xs.iter().map(|x| x.cols()).collect();
    assert_eq!(
        widths.iter().sum::<usize>(),
        w.cols(),
        "linear_blocks: inputs of {widths:?} columns for w {:?}",
        w.shape
    );
    split_cols(w, &widths)
}

/// y_j = x_j · (column block j of w)ᵀ (the blocks taken out of w on the host: the same
/// products as one linear per block).
pub fn linear_blocks_forward<R: Real>(xs: &[&Tensor<R>], w: &Tensor<R>) -> Vec<Tensor<R>> {
    let ws = blocks_of(xs, w);
    xs.iter()
        .zip(&ws)
        .map(|(x, wj)| linear_forward(x, wj, None))
        .collect()
}

/// dx_j as asked, and dw with column block j = dy_jᵀ · x_j.
pub fn linear_blocks_backward<R: Real>(
    xs: &[&Tensor<R>],
    w: &Tensor<R>,
    dys: &[&Tensor<R>],
    dxs: Vec<DxInto<Tensor<R>>>,
) -> (Vec<Option<Tensor<R>>>, Tensor<R>) {
    assert!(
        xs.len() == dys.len() && xs.len() == dxs.len(),
        "linear_blocks_backward arity"
    );
    let ws = blocks_of(xs, w);
    let mut dx = Vec::with_capacity(xs.len());
    let mut dw = Vec::with_capacity(xs.len());
    for (((x, wj), dy), into) in xs.iter().zip(&ws).zip(dys).zip(dxs) {
        let g = linear_backward(x, wj, dy, into, false);
        dx.push(g.dx);
        dw.push(g.dw);
    }
    let refs: Vec<&Tensor<R>> = dw.iter().collect();
    (dx, concat_cols(&refs))
}

/// y = [x_0·w_0ᵀ + b_0, x_1·w_1ᵀ + b_1, …] side by side.
pub fn linear_heads_forward<R: Real>(
    xs: &[&Tensor<R>],
    ws: &[&Tensor<R>],
    bs: &[&Tensor<R>],
) -> Tensor<R> {
    assert!(
        xs.len() == ws.len() && xs.len() == bs.len(),
        "linear_heads arity"
    );
    let ys: Vec<Tensor<R>> = (0..xs.len())
        .map(|j| linear_forward(xs[j], ws[j], Some(bs[j])))
        .collect();
    let refs: Vec<&Tensor<R>> = ys.iter().collect();
    concat_cols(&refs)
}

/// Per head the linear backward on its column block of dy.
pub fn linear_heads_backward<R: Real>(
    xs: &[&Tensor<R>],
    ws: &[&Tensor<R>],
    dy: &Tensor<R>,
    dxs: Vec<DxInto<Tensor<R>>>,
) -> Vec<LinearGrads<Tensor<R>>> {
    assert!(
        xs.len() == ws.len() && xs.len() == dxs.len(),
        "linear_heads_backward arity"
    );
    let widths: Vec<usize> = ws.iter().map(|w| w.shape[0]).collect();
    let dys = split_cols(dy, &widths);
    xs.iter()
        .zip(ws)
        .zip(&dys)
        .zip(dxs)
        .map(|(((x, w), dyj), into)| linear_backward(x, w, dyj, into, true))
        .collect()
}

impl<R: Real> MatmulOps for CpuBackend<R> {
    fn linear_forward(&mut self, x: &Tensor<R>, w: &Tensor<R>, b: Option<&Tensor<R>>) -> Tensor<R> {
        linear_forward(x, w, b)
    }
    fn linear_relu_forward(
        &mut self,
        x: &Tensor<R>,
        w: &Tensor<R>,
        b: Option<&Tensor<R>>,
    ) -> Tensor<R> {
        linear_relu_forward(x, w, b)
    }
    fn linear_backward_relu_input(
        &mut self,
        x: &Tensor<R>,
        w: &Tensor<R>,
        dy: &Tensor<R>,
        bias: bool,
    ) -> LinearGrads<Tensor<R>> {
        linear_backward_relu_input(x, w, dy, bias)
    }
    fn linear_blocks_forward(&mut self, xs: &[&Tensor<R>], w: &Tensor<R>) -> Vec<Tensor<R>> {
        linear_blocks_forward(xs, w)
    }
    fn linear_blocks_backward(
        &mut self,
        xs: &[&Tensor<R>],
        w: &Tensor<R>,
        dys: &[&Tensor<R>],
        dxs: Vec<DxInto<Tensor<R>>>,
    ) -> (Vec<Option<Tensor<R>>>, Tensor<R>) {
        linear_blocks_backward(xs, w, dys, dxs)
    }
    fn linear_heads_forward(
        &mut self,
        xs: &[&Tensor<R>],
        ws: &[&Tensor<R>],
        bs: &[&Tensor<R>],
    ) -> Tensor<R> {
        linear_heads_forward(xs, ws, bs)
    }
    fn linear_heads_backward(
        &mut self,
        xs: &[&Tensor<R>],
        ws: &[&Tensor<R>],
        dy: &Tensor<R>,
        dxs: Vec<DxInto<Tensor<R>>>,
    ) -> Vec<LinearGrads<Tensor<R>>> {
        linear_heads_backward(xs, ws, dy, dxs)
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
}
