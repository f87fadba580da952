//! GroupNorm with one group (the residual block's epilogue: + residual, ReLU), forward and
//! backward. Mirrors shaders/norm.wgsl.
//!
//! Design rule: row sums in 8 interleaved partials (vectorised, fixed order) and dγ/dβ
//! partials per fixed block of rows reduced in block order: deterministic on any machine.

use super::elementwise::{add_to_acc, relu_backward};
use super::tensor::{row_chunk, vec_filled, vec_written};
use super::CpuBackend;
use super::{Real, Tensor};
use crate::backend::GroupNormGrads;
use crate::backend::NormOps;
use rayon::prelude::*;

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
            d[k] = if !relu || yc[i + k] > R::zero() {
                dyc[i + k]
            } else {
                R::zero()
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
        let d = if !relu || yc[i] > R::zero() {
            dyc[i]
        } else {
            R::zero()
        };
        let xh = (xc[i] - mean) * rstd;
        pg[i] = pg[i] + d * xh;
        pb[i] = pb[i] + d;
        dxc[i] = d * gamma[i];
    }
}

/// Backward of `group_norm_forward`: (dx, dγ, dβ), dx added into `acc` if given, and with
/// `want_dres` the masked dy (the residual's gradient). x̂ = (x − μ)·rstd, g = dy·γ (after the
/// ReLU mask: dy where y > 0), dx = rstd·(g − mean(g) − x̂·mean(g·x̂)).
#[allow(clippy::too_many_arguments)]
pub fn group_norm_backward<R: Real>(
    x: &Tensor<R>,
    gamma: &Tensor<R>,
    stats: &Tensor<R>,
    y: &Tensor<R>,
    dy: &Tensor<R>,
    relu: bool,
    acc: Option<Tensor<R>>,
    want_dres: bool,
) -> GroupNormGrads<Tensor<R>> {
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
    GroupNormGrads {
        dx: add_to_acc(acc, Tensor::new(dx, &x.shape)),
        dgamma: Tensor::new(dg, &gamma.shape),
        dbeta: Tensor::new(db, &gamma.shape),
        dres: want_dres.then(|| masked_dy(y, dy, relu)),
    }
}

/// dy where y > 0 (`relu`), else dy: the mask `group_norm_backward` applies, as
/// `relu_backward`.
fn masked_dy<R: Real>(y: &Tensor<R>, dy: &Tensor<R>, relu: bool) -> Tensor<R> {
    if relu {
        relu_backward(y, dy)
    } else {
        dy.clone()
    }
}

impl<R: Real> NormOps for CpuBackend<R> {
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
        want_dres: bool,
    ) -> GroupNormGrads<Tensor<R>> {
        group_norm_backward(x, gamma, stats, y, dy, relu, acc, want_dres)
    }
}
