//! CPU reference ops. Each `*_forward` has its `*_backward` beside it; the names match the
//! WGSL entry points in `shaders/`. Shapes are in the doc comments (row-major).

use super::{Real, Tensor};
use crate::backend::AdamParams;
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// A CSR as the CPU backend's index tensors: (offsets, idx).
pub type CsrIdx = (std::sync::Arc<Vec<u32>>, std::sync::Arc<Vec<u32>>);

/// Rows per rayon task: enough work per task to beat the scheduling cost.
fn row_chunk(cols: usize) -> usize {
    (16384 / cols.max(1)).max(1)
}

/// A vector of `n` values that `fill` writes, every one of them, without a zeroing pass first
/// (the outputs of the big element-wise ops; zeroing them cost ~5% of a forward).
fn vec_filled<R: Copy>(n: usize, fill: impl FnOnce(&mut [MaybeUninit<R>])) -> Vec<R> {
    let mut v: Vec<R> = Vec::with_capacity(n);
    fill(&mut v.spare_capacity_mut()[..n]);
    // SAFETY: every caller writes all `n` elements inside `fill` (each op's loop covers its
    // whole output), and `R` is a plain float type.
    unsafe { v.set_len(n) };
    v
}

/// A vector of `n` values that `f` writes, every one, before it reads any: the output C of a
/// GEMM with beta = 0 (`gemm_with` then passes read_dst = false), or scratch rows filled
/// before use. No zeroing pass first: zero-filled fresh buffers cost up to a third of a
/// forward pass in page clearing and memset.
fn vec_written<R: Real>(n: usize, f: impl FnOnce(&mut [R])) -> Vec<R> {
    vec_filled(n, |c| {
        // SAFETY: MaybeUninit<R> has R's layout and `f` only writes through the slice.
        f(unsafe { &mut *(c as *mut [MaybeUninit<R>] as *mut [R]) })
    })
}

/// Scratch rows, not initialised, for buffers of which only rows written first are read (the
/// LaneConv forward's gathered rows and their products).
fn scratch<R: Real>(n: usize) -> Vec<R> {
    vec_written(n, |_| ())
}

/// Σ f(x) in 8 interleaved partial sums (vectorisable, and a fixed order: deterministic).
fn lane_sum<R: Real>(xs: &[R], f: impl Fn(usize, R) -> R) -> R {
    let mut acc = [R::zero(); 8];
    let mut it = xs.chunks_exact(8);
    let mut base = 0;
    for ch in &mut it {
        for k in 0..8 {
            acc[k] = acc[k] + f(base + k, ch[k]);
        }
        base += 8;
    }
    for (k, &v) in it.remainder().iter().enumerate() {
        acc[k] = acc[k] + f(base + k, v);
    }
    ((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7]))
}

/// y[N, O] = x[N, I] · w[O, I]ᵀ (+ b[O]).
pub fn linear_forward<R: Real>(x: &Tensor<R>, w: &Tensor<R>, b: Option<&Tensor<R>>) -> Tensor<R> {
    let (n, i) = (x.rows(), x.cols());
    let o = w.shape[0];
    assert_eq!(w.cols(), i, "linear: x has {i} columns, w is {:?}", w.shape);
    let gemm = |y: &mut [R], beta: R| {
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
        let dx = vec_written(n * i, |dx| {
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
                dx,
                i as isize,
                1,
            )
        });
        Tensor::new(dx, &x.shape)
    });
    let dw = vec_written(o * i, |dw| {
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
            dw,
            i as isize,
            1,
        )
    });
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
    let kk = ci * k;
    let y = vec_written(n * to * co, |y| {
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
            y,
            co as isize,
            1,
        )
    });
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
    let dw = vec_written(co * kk, |dw| {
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
            dw,
            kk as isize,
            1,
        )
    });
    let dx = need_dx.then(|| {
        let dcols = vec_written(m * kk, |dcols| {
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
                dcols,
                kk as isize,
                1,
            )
        });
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
/// then the residual `res` (same shape) added if given, then ReLU if `relu`.
/// Returns (y[N, F], stats[N, 2] = (mean, rstd)).
pub fn group_norm_forward<R: Real>(
    x: &Tensor<R>,
    gamma: &Tensor<R>,
    beta: &Tensor<R>,
    res: Option<&Tensor<R>>,
    relu: bool,
) -> (Tensor<R>, Tensor<R>) {
    let (n, f) = (x.rows(), x.cols());
    let c = gamma.len();
    assert_eq!(f % c, 0, "group_norm: row of {f} values, {c} channels");
    if let Some(r) = res {
        assert_eq!(r.len(), x.len(), "group_norm: residual of another size");
    }
    let eps = R::c(1e-5);
    let nf = R::c(f as f64);
    let mut stats = vec![R::zero(); n * 2];
    let rows = row_chunk(f);
    let y = vec_filled(n * f, |y| {
        y.par_chunks_mut(f * rows)
            .zip(stats.par_chunks_mut(2 * rows))
            .enumerate()
            .for_each(|(blk, (yb, sb))| {
                for (i, (yr, st)) in yb.chunks_mut(f).zip(sb.chunks_mut(2)).enumerate() {
                    let r = blk * rows + i;
                    let xr = &x.data[r * f..(r + 1) * f];
                    // Two passes in 8 interleaved partial sums: vectorised, and closer to
                    // the exact value than one running sum.
                    let mean = lane_sum(xr, |_, v| v) / nf;
                    let var = lane_sum(xr, |_, v| (v - mean) * (v - mean)) / nf;
                    let rstd = R::one() / (var + eps).sqrt();
                    let act = |h: R| if relu { h.max(R::zero()) } else { h };
                    match res {
                        None => {
                            for (yc, xc) in yr.chunks_mut(c).zip(xr.chunks(c)) {
                                for (((o, &v), &g), &b) in yc
                                    .iter_mut()
                                    .zip(xc)
                                    .zip(&gamma.data[..])
                                    .zip(&beta.data[..])
                                {
                                    o.write(act((v - mean) * rstd * g + b));
                                }
                            }
                        }
                        Some(res) => {
                            let rr = &res.data[r * f..(r + 1) * f];
                            for ((yc, xc), rc) in
                                yr.chunks_mut(c).zip(xr.chunks(c)).zip(rr.chunks(c))
                            {
                                for ((((o, &v), &g), &b), &q) in yc
                                    .iter_mut()
                                    .zip(xc)
                                    .zip(&gamma.data[..])
                                    .zip(&beta.data[..])
                                    .zip(rc)
                                {
                                    o.write(act((v - mean) * rstd * g + b + q));
                                }
                            }
                        }
                    }
                    st[0] = mean;
                    st[1] = rstd;
                }
            })
    });
    (Tensor::new(y, &x.shape), Tensor::new(stats, &[n, 2]))
}

/// One channel chunk of a row in `group_norm_backward`: the ReLU mask, the dγ/dβ partials
/// and g = dy·γ. A function of its own so that the slices are known not to alias and the
/// loop vectorises (inline in the caller it ran scalar, ~12% of a training step).
#[allow(clippy::too_many_arguments)]
#[inline(never)]
fn gn_backward_chunk<R: Real>(
    dxc: &mut [R],
    pg: &mut [R],
    pb: &mut [R],
    xc: &[R],
    yc: &[R],
    dyc: &[R],
    gamma: &[R],
    mean: R,
    rstd: R,
    relu: bool,
) {
    let n = dxc.len();
    let (pg, pb, xc, yc, dyc, gamma) = (
        &mut pg[..n],
        &mut pb[..n],
        &xc[..n],
        &yc[..n],
        &dyc[..n],
        &gamma[..n],
    );
    // Fixed-width groups of 8 (and a scalar tail): the shape LLVM vectorises; a plain
    // indexed loop here stayed scalar with a branch per element.
    const W: usize = 8;
    let full = n - n % W;
    let mut i = 0;
    while i < full {
        let mut d = [R::zero(); W];
        for k in 0..W {
            d[k] = if relu && yc[i + k] <= R::zero() {
                R::zero()
            } else {
                dyc[i + k]
            };
        }
        let (xs, gs) = (&xc[i..i + W], &gamma[i..i + W]);
        let (pgs, pbs, dxs) = (&mut pg[i..i + W], &mut pb[i..i + W], &mut dxc[i..i + W]);
        for k in 0..W {
            let xh = (xs[k] - mean) * rstd;
            pgs[k] = pgs[k] + d[k] * xh;
            pbs[k] = pbs[k] + d[k];
            dxs[k] = d[k] * gs[k];
        }
        i += W;
    }
    for i in full..n {
        let d = if relu && yc[i] <= R::zero() {
            R::zero()
        } else {
            dyc[i]
        };
        let xh = (xc[i] - mean) * rstd;
        pg[i] = pg[i] + d * xh;
        pb[i] = pb[i] + d;
        dxc[i] = d * gamma[i];
    }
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
    // Partial dγ/dβ per fixed block of rows, reduced afterwards in block order: the result does
    // not depend on the thread count.
    let rows = row_chunk(f);
    let nblk = n.div_ceil(rows);
    let mut part = vec![R::zero(); nblk * 2 * c];
    // dx is written (as g = dy·γ) before it is read.
    let dx = vec_written(n * f, |dx| {
        dx.par_chunks_mut(f * rows)
            .zip(part.par_chunks_mut(2 * c))
            .enumerate()
            .for_each(|(blk, (dxb, pr))| {
                let (pg, pb) = pr.split_at_mut(c);
                for (i, dxr) in dxb.chunks_mut(f).enumerate() {
                    let r = blk * rows + i;
                    let xr = &x.data[r * f..(r + 1) * f];
                    let yr = &y.data[r * f..(r + 1) * f];
                    let dyr = &dy.data[r * f..(r + 1) * f];
                    let (mean, rstd) = (stats.data[2 * r], stats.data[2 * r + 1]);
                    for (((dxc, xc), yc), dyc) in dxr
                        .chunks_mut(c)
                        .zip(xr.chunks(c))
                        .zip(yr.chunks(c))
                        .zip(dyr.chunks(c))
                    {
                        gn_backward_chunk(dxc, pg, pb, xc, yc, dyc, &gamma.data, mean, rstd, relu);
                    }
                    // dxr holds g = dy·γ here.
                    let mg = lane_sum(dxr, |_, g| g) / nf;
                    let mgx = lane_sum(dxr, |j, g| g * ((xr[j] - mean) * rstd)) / nf;
                    for (d, &xv) in dxr.iter_mut().zip(xr) {
                        let xh = (xv - mean) * rstd;
                        *d = rstd * (*d - mg - xh * mgx);
                    }
                }
            })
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

/// Elements per rayon task in element-wise ops (smaller tasks cost more to schedule than to run).
const ELEMS_PER_TASK: usize = 1 << 15;

fn map<R: Real>(x: &Tensor<R>, f: impl Fn(R) -> R + Sync) -> Tensor<R> {
    let y = vec_filled(x.len(), |y| {
        y.par_chunks_mut(ELEMS_PER_TASK)
            .zip(x.data.par_chunks(ELEMS_PER_TASK))
            .for_each(|(yc, xc)| {
                for (o, &v) in yc.iter_mut().zip(xc) {
                    o.write(f(v));
                }
            })
    });
    Tensor::new(y, &x.shape)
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
            .with_min_len(ELEMS_PER_TASK)
            .map(|(&a, &d)| if a > R::zero() { d } else { R::zero() })
            .collect(),
        &y.shape,
    )
}

/// y = a + b, then ReLU if `relu` (the residual add).
pub fn add_forward<R: Real>(a: &Tensor<R>, b: &Tensor<R>, relu: bool) -> Tensor<R> {
    assert_eq!(a.len(), b.len(), "add: {:?} vs {:?}", a.shape, b.shape);
    let y = vec_filled(a.len(), |y| {
        y.par_chunks_mut(ELEMS_PER_TASK)
            .zip(a.data.par_chunks(ELEMS_PER_TASK))
            .zip(b.data.par_chunks(ELEMS_PER_TASK))
            .for_each(|((yc, ac), bc)| {
                if relu {
                    for ((o, &x), &z) in yc.iter_mut().zip(ac).zip(bc) {
                        o.write((x + z).max(R::zero()));
                    }
                } else {
                    for ((o, &x), &z) in yc.iter_mut().zip(ac).zip(bc) {
                        o.write(x + z);
                    }
                }
            })
    });
    Tensor::new(y, &a.shape)
}

/// Element-wise sum of equally shaped tensors, summed left to right.
pub fn add_n<R: Real>(xs: &[&Tensor<R>]) -> Tensor<R> {
    // The first add copies xs[0]'s shared data (copy on write); the rest add in place.
    let mut out = xs[0].clone();
    for x in &xs[1..] {
        add_assign(&mut out, x);
    }
    out
}

/// acc += x in place (a copy first if `acc` shares its data): the same sums as
/// `add_n(&[acc, x])`, without the new tensor.
pub fn add_assign<R: Real>(acc: &mut Tensor<R>, x: &Tensor<R>) {
    assert_eq!(x.len(), acc.len(), "add_assign shapes");
    std::sync::Arc::make_mut(&mut acc.data)
        .par_iter_mut()
        .zip(x.data.par_iter())
        .with_min_len(ELEMS_PER_TASK)
        .for_each(|(o, &v)| *o = *o + v);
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
    y.par_chunks_mut(w)
        .enumerate()
        .with_min_len(row_chunk(w))
        .for_each(|(i, yr)| {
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

/// out = Σ of the rows `senders` (non-empty, summed in list order as the reference's
/// index_add_ does) of the row-major x with rows of out.len() values.
fn sum_senders<R: Real>(out: &mut [R], x: &[R], senders: &[u32]) {
    let c = out.len();
    let row = |s: u32| &x[s as usize * c..(s as usize + 1) * c];
    out.copy_from_slice(row(senders[0]));
    for &s in &senders[1..] {
        for (o, &v) in out.iter_mut().zip(row(s)) {
            *o = *o + v;
        }
    }
}

/// Rows per LaneConv block: about an eighth of the nodes (one block per task, enough tasks to
/// balance the threads), at most 1,024 (a block's gathered rows and products are a task's
/// cache-resident scratch). A function of M only, so the results do not depend on the thread
/// count.
fn lc_rows(m: usize) -> usize {
    m.div_ceil(8).clamp(128, 1024)
}

/// y[M, O] = x·W₀ᵀ + Σ_r (A_r x)·W_rᵀ, per block of rows (one block per task, the block's y
/// cache-resident): y_b = x_b·W₀ᵀ, then y_b += (A_r x)_b·W_rᵀ relation by relation. That is the
/// reference's order of accumulation (ctr first, then each relation added in turn), which keeps
/// our f32 rounding close to its own; a single stacked GEMM over all relations is no faster
/// here and rounds differently enough to flip a few ReLU masks downstream.
/// `ws` = [W_ctr, W_rel…] (each [O, C]), `rels` the CSRs (receiver rows, senders) of `ws[1..]`.
pub fn lane_conv_forward<R: Real>(x: &Tensor<R>, ws: &[&Tensor<R>], rels: &[CsrIdx]) -> Tensor<R> {
    assert_eq!(ws.len(), rels.len() + 1, "lane_conv: weights vs relations");
    let (m, c) = (x.rows(), x.cols());
    let o = ws[0].shape[0];
    let rows = lc_rows(m);
    // Every row block starts with the centre GEMM (beta = 0), which writes all of its rows.
    let y = vec_written(m * o, |y| {
        y.par_chunks_mut(rows * o).enumerate().for_each(|(b, yb)| {
            let (r0, r1) = (b * rows, (b * rows + rows).min(m));
            let n = r1 - r0;
            let xb = &x.data[r0 * c..r1 * c];
            R::gemm_seq(
                n,
                c,
                o,
                R::one(),
                xb,
                c as isize,
                1,
                &ws[0].data,
                1,
                c as isize,
                R::zero(),
                yb,
                o as isize,
                1,
            );
            // Scratch rows: the gather writes row j of g before the GEMM reads it, and the GEMM
            // (beta = 0) writes the rows of p that the add-back reads.
            let mut g = scratch(n * c);
            let mut p = scratch(n * o);
            let mut act = Vec::with_capacity(n);
            for ((off, idx), w) in rels.iter().zip(&ws[1..]) {
                // Only receivers with at least one sender get a product (at the larger dilations
                // many nodes have none): gather those rows compactly, multiply, add them back.
                act.clear();
                act.extend((r0..r1).filter(|&i| off[i + 1] > off[i]));
                if act.is_empty() {
                    continue;
                }
                let k = act.len();
                for (&i, out) in act.iter().zip(g.chunks_mut(c)) {
                    sum_senders(out, &x.data, &idx[off[i] as usize..off[i + 1] as usize]);
                }
                R::gemm_seq(
                    k,
                    c,
                    o,
                    R::one(),
                    &g,
                    c as isize,
                    1,
                    &w.data,
                    1,
                    c as isize,
                    R::zero(),
                    &mut p,
                    o as isize,
                    1,
                );
                for (&i, pr) in act.iter().zip(p.chunks(o)) {
                    for (yv, &v) in yb[(i - r0) * o..(i - r0 + 1) * o].iter_mut().zip(pr) {
                        *yv = *yv + v;
                    }
                }
            }
        })
    });
    Tensor::new(y, &[m, o])
}

/// Backward of `lane_conv_forward`, on the rows that take part only (as the forward):
/// - dx = dy·W₀ + Σ_r (A_rᵀ dy)·W_r, which is `lane_conv_forward` itself on dy with the
///   transposed relations and the transposed weights;
/// - dW_r = Σ_i dy_iᵀ (A_r x)_i over the receivers i of relation r (dW₀ over every row): per row
///   block, the active rows of dy and of A_r x are gathered and multiplied, and the block
///   partials are added in block order (the blocks are a function of M only), so the sum is
///   the same for any thread count.
///
/// About a quarter of the rows of the dilated relations have no sender; the stacked form
/// (every row, K = R·C) spent a quarter of its FLOPs on them.
pub fn lane_conv_backward<R: Real>(
    x: &Tensor<R>,
    ws: &[&Tensor<R>],
    rels: &[CsrIdx],
    rels_t: &[CsrIdx],
    dy: &Tensor<R>,
    need_dx: bool,
) -> (Option<Tensor<R>>, Vec<Tensor<R>>) {
    let (m, c) = (x.rows(), x.cols());
    let (o, nr) = (ws[0].shape[0], ws.len());
    assert_eq!(
        dy.len(),
        m * o,
        "lane_conv_backward: dy shape {:?}",
        dy.shape
    );
    let dx = need_dx.then(|| {
        let wt: Vec<Tensor<R>> = ws.iter().map(|w| transpose(w)).collect();
        let wr: Vec<&Tensor<R>> = wt.iter().collect();
        // [M, C], the shape of x.
        lane_conv_forward(dy, &wr, rels_t)
    });
    let rows = lc_rows(m);
    let nblk = m.div_ceil(rows);
    // parts[block][r] = dW_r partial [O, C] of the block.
    let parts = vec_written(nblk * nr * o * c, |parts| {
        parts
            .par_chunks_mut(nr * o * c)
            .enumerate()
            .for_each(|(b, part)| {
                let (r0, r1) = (b * rows, (b * rows + rows).min(m));
                let n = r1 - r0;
                // Relation 0 (the centre): every row of the block.
                R::gemm_seq(
                    o,
                    n,
                    c,
                    R::one(),
                    &dy.data[r0 * o..],
                    1,
                    o as isize,
                    &x.data[r0 * c..],
                    c as isize,
                    1,
                    R::zero(),
                    &mut part[..o * c],
                    c as isize,
                    1,
                );
                let mut g = scratch(n * c);
                let mut d = scratch(n * o);
                let mut act = Vec::with_capacity(n);
                for ((off, idx), pr) in rels.iter().zip(part[o * c..].chunks_mut(o * c)) {
                    act.clear();
                    act.extend((r0..r1).filter(|&i| off[i + 1] > off[i]));
                    if act.is_empty() {
                        pr.iter_mut().for_each(|v| *v = R::zero());
                        continue;
                    }
                    let k = act.len();
                    for ((&i, gr), dr) in act.iter().zip(g.chunks_mut(c)).zip(d.chunks_mut(o)) {
                        sum_senders(gr, &x.data, &idx[off[i] as usize..off[i + 1] as usize]);
                        dr.copy_from_slice(&dy.data[i * o..(i + 1) * o]);
                    }
                    // pr[O, C] = d[k, O]ᵀ · g[k, C]
                    R::gemm_seq(
                        o,
                        k,
                        c,
                        R::one(),
                        &d,
                        1,
                        o as isize,
                        &g,
                        c as isize,
                        1,
                        R::zero(),
                        pr,
                        c as isize,
                        1,
                    );
                }
            })
    });
    let dws = (0..nr)
        .map(|r| {
            // (0 + the first partial is exact; with no rows at all dW is zero.)
            let mut dw = vec![R::zero(); o * c];
            for p in parts.chunks(nr * o * c) {
                for (a, &v) in dw.iter_mut().zip(&p[r * o * c..(r + 1) * o * c]) {
                    *a = *a + v;
                }
            }
            Tensor::new(dw, &ws[r].shape)
        })
        .collect();
    (dx, dws)
}

/// wᵀ of a row-major [O, C] matrix.
fn transpose<R: Real>(w: &Tensor<R>) -> Tensor<R> {
    let (o, c) = (w.shape[0], w.shape[1]);
    let mut t = Vec::with_capacity(o * c);
    for j in 0..c {
        t.extend((0..o).map(|i| w.data[i * c + j]));
    }
    Tensor::new(t, &[c, o])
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
        .with_min_len(ELEMS_PER_TASK)
        .for_each(|(((pp, mi), vi), &gi)| {
            *mi = b1 * *mi + (one - b1) * gi;
            *vi = b2 * *vi + (one - b2) * gi * gi;
            let denom = vi.sqrt() / bc2_sqrt + eps;
            *pp = *pp - step_size * (*mi / denom);
        });
}

#[cfg(test)]
mod tests {
    //! The blocked and thread-split paths (LaneConv row blocks, GEMM row bands and k bands)
    //! only start above sizes the finite-difference checks use: here they are checked against
    //! plain loops in f64 at sizes that take every path.
    use super::*;
    use crate::backend::cpu::Real;
    use std::sync::Arc;

    fn rnd(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    }
    fn tensor(seed: &mut u64, shape: &[usize]) -> Tensor<f64> {
        let n = shape.iter().product();
        Tensor::new((0..n).map(|_| rnd(seed)).collect(), shape)
    }
    fn close(a: &[f64], b: &[f64], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        let scale = b.iter().fold(1.0f64, |m, v| m.max(v.abs()));
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= 1e-12 * scale, "{what}[{i}]: {x} vs {y}");
        }
    }
    /// Random CSR over `m` rows: some rows empty, some with several senders.
    fn csr(seed: &mut u64, m: usize) -> CsrIdx {
        let mut off = vec![0u32];
        let mut idx = Vec::new();
        for _ in 0..m {
            let k = ((rnd(seed) + 0.5) * 4.0) as usize; // 0..=3
            for _ in 0..k {
                idx.push((((rnd(seed) + 0.5) * m as f64) as usize).min(m - 1) as u32);
            }
            off.push(idx.len() as u32);
        }
        (Arc::new(off), Arc::new(idx))
    }
    fn transpose(r: &CsrIdx, m: usize) -> CsrIdx {
        let c = crate::backend::Csr {
            rows: m,
            offsets: (*r.0).clone(),
            idx: (*r.1).clone(),
        }
        .transpose(m);
        (Arc::new(c.offsets), Arc::new(c.idx))
    }

    #[test]
    fn lane_conv_blocks_match_plain_loops() {
        let mut s = 7;
        let (m, c, o) = (1100, 8, 6); // 8 row blocks of 138
        let x = tensor(&mut s, &[m, c]);
        let ws: Vec<Tensor<f64>> = (0..4).map(|_| tensor(&mut s, &[o, c])).collect();
        let wr: Vec<&Tensor<f64>> = ws.iter().collect();
        let rels: Vec<CsrIdx> = (0..3).map(|_| csr(&mut s, m)).collect();
        let rels_t: Vec<CsrIdx> = rels.iter().map(|r| transpose(r, m)).collect();
        // Plain: g_r = A_r x, y = Σ_r g_r W_rᵀ.
        let gather = |r: Option<&CsrIdx>, src: &[f64], w: usize| -> Vec<f64> {
            let mut g = vec![0.0; m * w];
            for i in 0..m {
                match r {
                    None => g[i * w..(i + 1) * w].copy_from_slice(&src[i * w..(i + 1) * w]),
                    Some((off, idx)) => {
                        for &j in &idx[off[i] as usize..off[i + 1] as usize] {
                            for k in 0..w {
                                g[i * w + k] += src[j as usize * w + k];
                            }
                        }
                    }
                }
            }
            g
        };
        let mut y = vec![0.0; m * o];
        let gs: Vec<Vec<f64>> = std::iter::once(None)
            .chain(rels.iter().map(Some))
            .map(|r| gather(r, &x.data, c))
            .collect();
        for (g, w) in gs.iter().zip(&ws) {
            for i in 0..m {
                for a in 0..o {
                    y[i * o + a] += (0..c)
                        .map(|k| g[i * c + k] * w.data[a * c + k])
                        .sum::<f64>();
                }
            }
        }
        close(&lane_conv_forward(&x, &wr, &rels).data, &y, "y");
        let dy = tensor(&mut s, &[m, o]);
        let (dx, dws) = lane_conv_backward(&x, &wr, &rels, &rels_t, &dy, true);
        for (r, (g, dw)) in gs.iter().zip(&dws).enumerate() {
            let mut want = vec![0.0; o * c];
            for a in 0..o {
                for k in 0..c {
                    want[a * c + k] = (0..m).map(|i| dy.data[i * o + a] * g[i * c + k]).sum();
                }
            }
            close(&dw.data, &want, &format!("dW{r}"));
        }
        // dx = Σ_r A_rᵀ (dy W_r).
        let mut want = vec![0.0; m * c];
        for (r, w) in ws.iter().enumerate() {
            let mut p = vec![0.0; m * c];
            for i in 0..m {
                for k in 0..c {
                    p[i * c + k] = (0..o).map(|a| dy.data[i * o + a] * w.data[a * c + k]).sum();
                }
            }
            let back = if r == 0 {
                p
            } else {
                gather(Some(&rels_t[r - 1]), &p, c)
            };
            for (a, b) in want.iter_mut().zip(back) {
                *a += b;
            }
        }
        close(&dx.unwrap().data, &want, "dx");
    }

    #[test]
    fn gemm_row_and_k_bands_match_plain_loops() {
        let mut s = 3;
        // (m, k, n): rows split into bands; k split into bands (m < 512); neither.
        for &(m, k, n) in &[(1500, 40, 24), (24, 5000, 20), (30, 30, 30)] {
            let a = tensor(&mut s, &[m, k]);
            let b = tensor(&mut s, &[k, n]);
            let c0 = tensor(&mut s, &[m, n]);
            for beta in [0.0, 0.5] {
                let mut c = (*c0.data).clone();
                f64::gemm(
                    m, k, n, 2.0, &a.data, k as isize, 1, &b.data, n as isize, 1, beta, &mut c,
                    n as isize, 1,
                );
                let mut want = vec![0.0; m * n];
                for i in 0..m {
                    for j in 0..n {
                        let p: f64 = (0..k).map(|t| a.data[i * k + t] * b.data[t * n + j]).sum();
                        want[i * n + j] = beta * c0.data[i * n + j] + 2.0 * p;
                    }
                }
                close(&c, &want, &format!("gemm {m}x{k}x{n} beta {beta}"));
            }
        }
    }
}
