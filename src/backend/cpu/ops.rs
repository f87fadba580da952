//! CPU reference ops. Each `*_forward` has its `*_backward` beside it; the names match the
//! WGSL entry points in `shaders/`. Shapes are in the doc comments (row-major).

use super::{Real, Tensor};
use crate::backend::AdamParams;
use rayon::prelude::*;

/// A CSR as the CPU backend's index tensors: (offsets, idx).
pub type CsrIdx = (std::sync::Arc<Vec<u32>>, std::sync::Arc<Vec<u32>>);

/// Rows per rayon task: enough work per task to beat the scheduling cost.
fn row_chunk(cols: usize) -> usize {
    (16384 / cols.max(1)).max(1)
}

/// y[N, O] = x[N, I] · w[O, I]ᵀ (+ b[O]).
pub fn linear_forward<R: Real>(x: &Tensor<R>, w: &Tensor<R>, b: Option<&Tensor<R>>) -> Tensor<R> {
    let (n, i) = (x.rows(), x.cols());
    let o = w.shape[0];
    assert_eq!(w.cols(), i, "linear: x has {i} columns, w is {:?}", w.shape);
    let mut y = vec![R::zero(); n * o];
    if let Some(b) = b {
        for row in y.chunks_mut(o) {
            row.copy_from_slice(&b.data);
        }
    }
    let beta = if b.is_some() { R::one() } else { R::zero() };
    R::gemm(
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
        &mut y,
        o as isize,
        1,
    );
    Tensor::new(y, &[n, o])
}

/// Returns (dx[N, I] = dy·w if `need_dx`, dw[O, I] = dyᵀ·x, db[O] = Σ_n dy if `bias`).
pub fn linear_backward<R: Real>(
    x: &Tensor<R>,
    w: &Tensor<R>,
    dy: &Tensor<R>,
    need_dx: bool,
    bias: bool,
) -> (Option<Tensor<R>>, Tensor<R>, Option<Tensor<R>>) {
    let (n, i) = (x.rows(), x.cols());
    let o = w.shape[0];
    assert_eq!(dy.len(), n * o, "linear_backward: dy shape {:?}", dy.shape);
    let dx = need_dx.then(|| {
        let mut dx = vec![R::zero(); n * i];
        R::gemm(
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
            &mut dx,
            i as isize,
            1,
        );
        Tensor::new(dx, &x.shape)
    });
    let mut dw = vec![R::zero(); o * i];
    R::gemm(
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
        &mut dw,
        i as isize,
        1,
    );
    let db = bias.then(|| Tensor::new(col_sums(&dy.data, o), &[o]));
    (dx, Tensor::new(dw, &w.shape), db)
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

fn conv_out_len(t: usize, k: usize, stride: usize) -> usize {
    let pad = (k - 1) / 2;
    (t + 2 * pad - k) / stride + 1
}

/// im2col of x[N, T, Ci] for kernel K, stride s, zero padding (K−1)/2:
/// cols[N·T', Ci·K] with cols[(n, t'), ci·K + k] = x[n, t'·s + k − pad, ci].
fn im2col<R: Real>(x: &Tensor<R>, k: usize, stride: usize) -> (Vec<R>, usize) {
    let (n, t, ci) = (x.shape[0], x.shape[1], x.shape[2]);
    let to = conv_out_len(t, k, stride);
    let pad = (k - 1) / 2;
    let w = ci * k;
    let mut cols = vec![R::zero(); n * to * w];
    cols.par_chunks_mut(to * w)
        .enumerate()
        .for_each(|(s, out)| {
            let xs = &x.data[s * t * ci..(s + 1) * t * ci];
            for tt in 0..to {
                for kk in 0..k {
                    let src = (tt * stride + kk) as isize - pad as isize;
                    if src < 0 || src >= t as isize {
                        continue;
                    }
                    let src = src as usize;
                    for c in 0..ci {
                        out[tt * w + c * k + kk] = xs[src * ci + c];
                    }
                }
            }
        });
    (cols, to)
}

/// y[N, T', Co] = conv1d(x[N, T, Ci], w[Co, Ci, K]) with stride s and zero padding (K−1)/2.
pub fn conv1d_forward<R: Real>(x: &Tensor<R>, w: &Tensor<R>, stride: usize) -> Tensor<R> {
    let (co, ci, k) = (w.shape[0], w.shape[1], w.shape[2]);
    assert_eq!(x.shape[2], ci, "conv1d: x {:?} vs w {:?}", x.shape, w.shape);
    let n = x.shape[0];
    let (cols, to) = im2col(x, k, stride);
    let mut y = vec![R::zero(); n * to * co];
    let kk = ci * k;
    R::gemm(
        n * to,
        kk,
        co,
        R::one(),
        &cols,
        kk as isize,
        1,
        &w.data,
        1,
        kk as isize,
        R::zero(),
        &mut y,
        co as isize,
        1,
    );
    Tensor::new(y, &[n, to, co])
}

/// Returns (dx[N, T, Ci] if `need_dx`, dw[Co, Ci, K]).
pub fn conv1d_backward<R: Real>(
    x: &Tensor<R>,
    w: &Tensor<R>,
    dy: &Tensor<R>,
    stride: usize,
    need_dx: bool,
) -> (Option<Tensor<R>>, Tensor<R>) {
    let (co, ci, k) = (w.shape[0], w.shape[1], w.shape[2]);
    let (n, t) = (x.shape[0], x.shape[1]);
    let (cols, to) = im2col(x, k, stride);
    let kk = ci * k;
    let m = n * to;
    let mut dw = vec![R::zero(); co * kk];
    R::gemm(
        co,
        m,
        kk,
        R::one(),
        &dy.data,
        1,
        co as isize,
        &cols,
        kk as isize,
        1,
        R::zero(),
        &mut dw,
        kk as isize,
        1,
    );
    let dx = need_dx.then(|| {
        let mut dcols = vec![R::zero(); m * kk];
        R::gemm(
            m,
            co,
            kk,
            R::one(),
            &dy.data,
            co as isize,
            1,
            &w.data,
            kk as isize,
            1,
            R::zero(),
            &mut dcols,
            kk as isize,
            1,
        );
        // col2im: scatter each column back to its input step (per sample, no races).
        let pad = (k - 1) / 2;
        let mut dx = vec![R::zero(); n * t * ci];
        dx.par_chunks_mut(t * ci).enumerate().for_each(|(s, out)| {
            let dc = &dcols[s * to * kk..(s + 1) * to * kk];
            for tt in 0..to {
                for kx in 0..k {
                    let src = (tt * stride + kx) as isize - pad as isize;
                    if src < 0 || src >= t as isize {
                        continue;
                    }
                    let src = src as usize;
                    for c in 0..ci {
                        out[src * ci + c] = out[src * ci + c] + dc[tt * kk + c * k + kx];
                    }
                }
            }
        });
        Tensor::new(dx, &x.shape)
    });
    (dx, Tensor::new(dw, &w.shape))
}

/// GroupNorm(1 group) over each row of x[N, F], channel = f mod C (C = γ.len()), eps 1e-5,
/// optional fused ReLU. Returns (y[N, F], stats[N, 2] = (mean, rstd)).
pub fn group_norm_forward<R: Real>(
    x: &Tensor<R>,
    gamma: &Tensor<R>,
    beta: &Tensor<R>,
    relu: bool,
) -> (Tensor<R>, Tensor<R>) {
    let (n, f) = (x.rows(), x.cols());
    let c = gamma.len();
    assert_eq!(f % c, 0, "group_norm: row of {f} values, {c} channels");
    let eps = R::c(1e-5);
    let nf = R::c(f as f64);
    let mut y = vec![R::zero(); n * f];
    let mut stats = vec![R::zero(); n * 2];
    y.par_chunks_mut(f)
        .zip(stats.par_chunks_mut(2))
        .enumerate()
        .for_each(|(r, (yr, st))| {
            let xr = &x.data[r * f..(r + 1) * f];
            let mean = xr.iter().copied().sum::<R>() / nf;
            let var = xr.iter().map(|&v| (v - mean) * (v - mean)).sum::<R>() / nf;
            let rstd = R::one() / (var + eps).sqrt();
            for (j, (o, &v)) in yr.iter_mut().zip(xr).enumerate() {
                let ch = j % c;
                let h = (v - mean) * rstd * gamma.data[ch] + beta.data[ch];
                *o = if relu { h.max(R::zero()) } else { h };
            }
            st[0] = mean;
            st[1] = rstd;
        });
    (Tensor::new(y, &x.shape), Tensor::new(stats, &[n, 2]))
}

/// Backward of `group_norm_forward`: (dx, dγ, dβ). x̂ = (x − μ)·rstd, g = dy·γ (after the ReLU
/// mask), dx = rstd·(g − mean(g) − x̂·mean(g·x̂)).
pub fn group_norm_backward<R: Real>(
    x: &Tensor<R>,
    gamma: &Tensor<R>,
    stats: &Tensor<R>,
    y: &Tensor<R>,
    dy: &Tensor<R>,
    relu: bool,
) -> (Tensor<R>, Tensor<R>, Tensor<R>) {
    let (n, f) = (x.rows(), x.cols());
    let c = gamma.len();
    let nf = R::c(f as f64);
    let mut dx = vec![R::zero(); n * f];
    // Per-row partial dγ/dβ, reduced afterwards in row order (deterministic).
    let mut part = vec![R::zero(); n * 2 * c];
    dx.par_chunks_mut(f)
        .zip(part.par_chunks_mut(2 * c))
        .enumerate()
        .for_each(|(r, (dxr, pr))| {
            let xr = &x.data[r * f..(r + 1) * f];
            let yr = &y.data[r * f..(r + 1) * f];
            let dyr = &dy.data[r * f..(r + 1) * f];
            let (mean, rstd) = (stats.data[2 * r], stats.data[2 * r + 1]);
            let mut sg = R::zero();
            let mut sgx = R::zero();
            for j in 0..f {
                let d = if relu && yr[j] <= R::zero() {
                    R::zero()
                } else {
                    dyr[j]
                };
                let xh = (xr[j] - mean) * rstd;
                let ch = j % c;
                pr[ch] = pr[ch] + d * xh;
                pr[c + ch] = pr[c + ch] + d;
                let g = d * gamma.data[ch];
                sg = sg + g;
                sgx = sgx + g * xh;
                dxr[j] = g;
            }
            let (mg, mgx) = (sg / nf, sgx / nf);
            for j in 0..f {
                let xh = (xr[j] - mean) * rstd;
                dxr[j] = rstd * (dxr[j] - mg - xh * mgx);
            }
        });
    let mut dg = vec![R::zero(); c];
    let mut db = vec![R::zero(); c];
    for pr in part.chunks(2 * c) {
        for ch in 0..c {
            dg[ch] = dg[ch] + pr[ch];
            db[ch] = db[ch] + pr[c + ch];
        }
    }
    (
        Tensor::new(dx, &x.shape),
        Tensor::new(dg, &gamma.shape),
        Tensor::new(db, &gamma.shape),
    )
}

fn map<R: Real>(x: &Tensor<R>, f: impl Fn(R) -> R + Sync) -> Tensor<R> {
    Tensor::new(x.data.par_iter().map(|&v| f(v)).collect(), &x.shape)
}

/// y = max(x, 0).
pub fn relu_forward<R: Real>(x: &Tensor<R>) -> Tensor<R> {
    map(x, |v| v.max(R::zero()))
}

/// dx = dy where y > 0, else 0.
pub fn relu_backward<R: Real>(y: &Tensor<R>, dy: &Tensor<R>) -> Tensor<R> {
    assert_eq!(y.len(), dy.len(), "relu_backward shapes");
    Tensor::new(
        y.data
            .par_iter()
            .zip(dy.data.par_iter())
            .map(|(&a, &d)| if a > R::zero() { d } else { R::zero() })
            .collect(),
        &y.shape,
    )
}

/// y = a + b, then ReLU if `relu` (the residual add).
pub fn add_forward<R: Real>(a: &Tensor<R>, b: &Tensor<R>, relu: bool) -> Tensor<R> {
    assert_eq!(a.len(), b.len(), "add: {:?} vs {:?}", a.shape, b.shape);
    Tensor::new(
        a.data
            .par_iter()
            .zip(b.data.par_iter())
            .map(|(&x, &y)| {
                let s = x + y;
                if relu {
                    s.max(R::zero())
                } else {
                    s
                }
            })
            .collect(),
        &a.shape,
    )
}

/// Element-wise sum of equally shaped tensors, summed left to right.
pub fn add_n<R: Real>(xs: &[&Tensor<R>]) -> Tensor<R> {
    let mut out = (*xs[0].data).clone();
    for x in &xs[1..] {
        assert_eq!(x.len(), out.len(), "add_n shapes");
        out.par_iter_mut()
            .zip(x.data.par_iter())
            .for_each(|(o, &v)| *o = *o + v);
    }
    Tensor::new(out, &xs[0].shape)
}

/// Source index and weight pair of output step `o` in ×2 linear upsampling of length `t`
/// (align_corners = false: src = (o + ½)/2 − ½, clamped at 0; right index clamped at t − 1).
fn upsample_taps(o: usize, t: usize) -> (usize, usize, f64) {
    let src = ((o as f64 + 0.5) * 0.5 - 0.5).max(0.0);
    let i0 = src.floor() as usize;
    let i1 = if i0 + 1 < t { i0 + 1 } else { i0 };
    (i0, i1, src - i0 as f64)
}

/// y[N, 2T, C] = ×2 linear upsampling of x[N, T, C] along T.
pub fn upsample2_forward<R: Real>(x: &Tensor<R>) -> Tensor<R> {
    let (n, t, c) = (x.shape[0], x.shape[1], x.shape[2]);
    let mut y = vec![R::zero(); n * 2 * t * c];
    y.par_chunks_mut(2 * t * c)
        .enumerate()
        .for_each(|(s, out)| {
            let xs = &x.data[s * t * c..(s + 1) * t * c];
            for o in 0..2 * t {
                let (i0, i1, l) = upsample_taps(o, t);
                let (l1, l0) = (R::c(l), R::c(1.0 - l));
                for ch in 0..c {
                    out[o * c + ch] = l0 * xs[i0 * c + ch] + l1 * xs[i1 * c + ch];
                }
            }
        });
    Tensor::new(y, &[n, 2 * t, c])
}

/// dx[N, T, C] from dy[N, 2T, C].
pub fn upsample2_backward<R: Real>(dy: &Tensor<R>) -> Tensor<R> {
    let (n, t2, c) = (dy.shape[0], dy.shape[1], dy.shape[2]);
    let t = t2 / 2;
    let mut dx = vec![R::zero(); n * t * c];
    dx.par_chunks_mut(t * c).enumerate().for_each(|(s, out)| {
        let ds = &dy.data[s * t2 * c..(s + 1) * t2 * c];
        for o in 0..t2 {
            let (i0, i1, l) = upsample_taps(o, t);
            let (l1, l0) = (R::c(l), R::c(1.0 - l));
            for ch in 0..c {
                out[i0 * c + ch] = out[i0 * c + ch] + l0 * ds[o * c + ch];
                out[i1 * c + ch] = out[i1 * c + ch] + l1 * ds[o * c + ch];
            }
        }
    });
    Tensor::new(dx, &[n, t, c])
}

/// y[N, C] = x[N, T, C] at the last step.
pub fn last_step_forward<R: Real>(x: &Tensor<R>) -> Tensor<R> {
    let (n, t, c) = (x.shape[0], x.shape[1], x.shape[2]);
    let mut y = Vec::with_capacity(n * c);
    for s in 0..n {
        y.extend_from_slice(&x.data[(s * t + t - 1) * c..(s * t + t) * c]);
    }
    Tensor::new(y, &[n, c])
}

/// dx[N, T, C] = dy at t = T − 1, zeros elsewhere.
pub fn last_step_backward<R: Real>(dy: &Tensor<R>, t: usize) -> Tensor<R> {
    let (n, c) = (dy.rows(), dy.cols());
    let mut dx = vec![R::zero(); n * t * c];
    for s in 0..n {
        dx[(s * t + t - 1) * c..(s * t + t) * c].copy_from_slice(&dy.data[s * c..(s + 1) * c]);
    }
    Tensor::new(dx, &[n, t, c])
}

/// y[R, C]: y[r] = Σ_{j ∈ offsets[r]..offsets[r+1]} x[idx[j]], summed in CSR order.
pub fn csr_gather_sum<R: Real>(
    offsets: &[u32],
    idx: &[u32],
    rows: usize,
    x: &Tensor<R>,
) -> Tensor<R> {
    let c = x.cols();
    assert_eq!(offsets.len(), rows + 1, "csr offsets");
    let mut y = vec![R::zero(); rows * c];
    y.par_chunks_mut(c * row_chunk(c).min(64))
        .enumerate()
        .for_each(|(blk, out)| {
            let r0 = blk * row_chunk(c).min(64);
            for (i, yr) in out.chunks_mut(c).enumerate() {
                let r = r0 + i;
                for &s in &idx[offsets[r] as usize..offsets[r + 1] as usize] {
                    let xr = &x.data[s as usize * c..(s as usize + 1) * c];
                    for (o, &v) in yr.iter_mut().zip(xr) {
                        *o = *o + v;
                    }
                }
            }
        });
    let mut shape = x.shape.clone();
    shape[0] = rows;
    Tensor::new(y, &shape)
}

/// y[P, C] = a[P, C] + b[ib[p]] + c[ic[p]].
pub fn pair_add<R: Real>(
    a: &Tensor<R>,
    b: &Tensor<R>,
    ib: &[u32],
    c: &Tensor<R>,
    ic: &[u32],
) -> Tensor<R> {
    let (p, w) = (a.rows(), a.cols());
    let mut y = vec![R::zero(); p * w];
    y.par_chunks_mut(w).enumerate().for_each(|(i, yr)| {
        let ar = &a.data[i * w..(i + 1) * w];
        let br = &b.data[ib[i] as usize * w..(ib[i] as usize + 1) * w];
        let cr = &c.data[ic[i] as usize * w..(ic[i] as usize + 1) * w];
        for j in 0..w {
            yr[j] = ar[j] + br[j] + cr[j];
        }
    });
    Tensor::new(y, &a.shape)
}

/// [N, C1] ++ [N, C2] ++ … → [N, ΣC].
pub fn concat_cols<R: Real>(xs: &[&Tensor<R>]) -> Tensor<R> {
    let n = xs[0].rows();
    let total: usize = xs.iter().map(|x| x.cols()).sum();
    let mut y = Vec::with_capacity(n * total);
    for r in 0..n {
        for x in xs {
            let c = x.cols();
            y.extend_from_slice(&x.data[r * c..(r + 1) * c]);
        }
    }
    Tensor::new(y, &[n, total])
}

/// Inverse of `concat_cols`.
pub fn split_cols<R: Real>(x: &Tensor<R>, widths: &[usize]) -> Vec<Tensor<R>> {
    let (n, c) = (x.rows(), x.cols());
    assert_eq!(widths.iter().sum::<usize>(), c, "split_cols widths");
    let mut outs: Vec<Vec<R>> = widths.iter().map(|&w| Vec::with_capacity(n * w)).collect();
    for r in 0..n {
        let mut o = r * c;
        for (out, &w) in outs.iter_mut().zip(widths) {
            out.extend_from_slice(&x.data[o..o + w]);
            o += w;
        }
    }
    outs.into_iter()
        .zip(widths)
        .map(|(d, &w)| Tensor::new(d, &[n, w]))
        .collect()
}

/// y[N·K, C]: row n·K + k = x[n].
pub fn repeat_rows<R: Real>(x: &Tensor<R>, k: usize) -> Tensor<R> {
    let (n, c) = (x.rows(), x.cols());
    let mut y = Vec::with_capacity(n * k * c);
    for r in 0..n {
        for _ in 0..k {
            y.extend_from_slice(&x.data[r * c..(r + 1) * c]);
        }
    }
    Tensor::new(y, &[n * k, c])
}

/// dx[N, C] = Σ_k dy[n·K + k].
pub fn sum_row_groups<R: Real>(dy: &Tensor<R>, k: usize) -> Tensor<R> {
    let c = dy.cols();
    let n = dy.rows() / k;
    let mut y = vec![R::zero(); n * c];
    for r in 0..n {
        for j in 0..k {
            let src = &dy.data[(r * k + j) * c..(r * k + j + 1) * c];
            for (o, &v) in y[r * c..(r + 1) * c].iter_mut().zip(src) {
                *o = *o + v;
            }
        }
    }
    Tensor::new(y, &[n, c])
}

/// e[N·K, 2] = ctr − (ctr + off[n, k, T−1, :]) for off[N, K·T·2] (the AttDest input; detached).
pub fn dest_offsets<R: Real>(off: &Tensor<R>, ctrs: &Tensor<R>, k: usize) -> Tensor<R> {
    let n = off.rows();
    let per = off.cols() / k;
    let mut e = Vec::with_capacity(n * k * 2);
    for r in 0..n {
        for m in 0..k {
            let base = r * off.cols() + m * per + per - 2;
            for j in 0..2 {
                let c = ctrs.data[2 * r + j];
                e.push(c - (off.data[base + j] + c));
            }
        }
    }
    Tensor::new(e, &[n * k, 2])
}

/// y[M, C] = x·ws[0]ᵀ + Σ_r gather(rels[r], x)·ws[r+1]ᵀ.
pub fn lane_conv_forward<R: Real>(x: &Tensor<R>, ws: &[&Tensor<R>], rels: &[CsrIdx]) -> Tensor<R> {
    let (m, c) = (x.rows(), x.cols());
    let o = ws[0].shape[0];
    let mut y = vec![R::zero(); m * o];
    R::gemm(
        m,
        c,
        o,
        R::one(),
        &x.data,
        c as isize,
        1,
        &ws[0].data,
        1,
        c as isize,
        R::zero(),
        &mut y,
        o as isize,
        1,
    );
    for ((off, idx), w) in rels.iter().zip(&ws[1..]) {
        if idx.is_empty() {
            continue;
        }
        let g = csr_gather_sum(off, idx, m, x);
        R::gemm(
            m,
            c,
            o,
            R::one(),
            &g.data,
            c as isize,
            1,
            &w.data,
            1,
            c as isize,
            R::one(),
            &mut y,
            o as isize,
            1,
        );
    }
    Tensor::new(y, &[m, o])
}

/// Backward of `lane_conv_forward`: dx = dy·W₀ + Σ_r A_rᵀ (dy·W_r), dW₀ = dyᵀx, dW_r = dyᵀ(A_r x).
pub fn lane_conv_backward<R: Real>(
    x: &Tensor<R>,
    ws: &[&Tensor<R>],
    rels: &[CsrIdx],
    rels_t: &[CsrIdx],
    dy: &Tensor<R>,
    need_dx: bool,
) -> (Option<Tensor<R>>, Vec<Tensor<R>>) {
    let m = x.rows();
    let (dx0, dw0, _) = linear_backward(x, ws[0], dy, need_dx, false);
    let mut dws = vec![dw0];
    let mut dx = dx0.map(|t| (*t.data).clone());
    for (r, w) in ws[1..].iter().enumerate() {
        let (off, idx) = &rels[r];
        if idx.is_empty() {
            dws.push(Tensor::zeros(&w.shape));
            continue;
        }
        let g = csr_gather_sum(off, idx, m, x);
        let (dg, dw, _) = linear_backward(&g, w, dy, need_dx, false);
        dws.push(dw);
        if let (Some(dx), Some(dg)) = (dx.as_mut(), dg) {
            let (toff, tidx) = &rels_t[r];
            let back = csr_gather_sum(toff, tidx, m, &dg);
            dx.par_iter_mut()
                .zip(back.data.par_iter())
                .for_each(|(a, &b)| *a = *a + b);
        }
    }
    (dx.map(|d| Tensor::new(d, &x.shape)), dws)
}

/// One Adam step, in the exact arithmetic of torch.optim.Adam (no weight decay, no amsgrad):
/// m ← β1 m + (1−β1) g; v ← β2 v + (1−β2) g²; p ← p − (lr / (1−β1ᵗ)) · m / (√v / √(1−β2ᵗ) + ε).
pub fn adam_step<R: Real>(
    param: &mut Tensor<R>,
    grad: &Tensor<R>,
    m: &mut Tensor<R>,
    v: &mut Tensor<R>,
    p: &AdamParams,
) {
    let b1 = R::c(p.beta1 as f64);
    let b2 = R::c(p.beta2 as f64);
    let one = R::one();
    let bc1 = 1.0 - (p.beta1 as f64).powi(p.step as i32);
    let bc2 = 1.0 - (p.beta2 as f64).powi(p.step as i32);
    let step_size = R::c(p.lr as f64 / bc1);
    let bc2_sqrt = R::c(bc2.sqrt());
    let eps = R::c(p.eps as f64);
    let g = &grad.data;
    let pm = param.data_mut();
    let mm = m.data_mut();
    let vm = v.data_mut();
    pm.par_iter_mut()
        .zip(mm.par_iter_mut())
        .zip(vm.par_iter_mut())
        .zip(g.par_iter())
        .for_each(|(((pp, mi), vi), &gi)| {
            *mi = b1 * *mi + (one - b1) * gi;
            *vi = b2 * *vi + (one - b2) * gi * gi;
            let denom = vi.sqrt() / bc2_sqrt + eps;
            *pp = *pp - step_size * (*mi / denom);
        });
}
