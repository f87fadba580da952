//! The prediction loss (terms and gradients) and Adam (per tensor, over the whole arena,
//! and against the torch formula): GPU against the CPU element by element.

use super::{bit_identical, compare, out, Outs, Tol};
use crate::common::{gpu, rnd};
use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::prelude::*;
use lanegcn::backend::{AdamParams, LossInputs, LossParams};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

// ---------------------------------------------------------------- loss

fn loss_case<B: Backend>(be: &mut B, n: usize, k: usize, t: usize) -> Outs {
    let s = (n * 3 + k * 5 + t) as u64;
    let mut r = ChaCha8Rng::seed_from_u64(s);
    // Regressed offsets near the truth (so modes fall on both sides of cls_th), world frames
    // with rotation, and validity masks with gaps and some actors without any.
    let mut ctrs = Vec::new();
    let mut frames = Vec::new();
    let mut gt = Vec::new();
    let mut has = Vec::new();
    let mut off = Vec::new();
    for a in 0..n {
        let (cx, cy) = (r.gen_range(-20.0..20.0f32), r.gen_range(-20.0..20.0f32));
        let th: f32 = r.gen_range(-3.0..3.0);
        let (o1, o2) = (r.gen_range(-100.0..100.0f32), r.gen_range(-100.0..100.0f32));
        let fr = [th.cos(), th.sin(), -th.sin(), th.cos(), o1, o2];
        let mut local = Vec::new();
        for ti in 0..t {
            let lx = ti as f32 * 1.5 + r.gen_range(-0.3..0.3f32);
            let ly = ti as f32 * 0.2;
            local.push((lx, ly));
            let (wx, wy) = (
                (lx + cx) * fr[0] + (ly + cy) * fr[2] + fr[4],
                (lx + cx) * fr[1] + (ly + cy) * fr[3] + fr[5],
            );
            gt.extend([wx, wy]);
            let h = if a % 7 == 3 {
                0.0
            } else if r.gen_bool(0.8) {
                1.0
            } else {
                0.0
            };
            has.push(h);
        }
        for m in 0..k {
            let sc = 0.3 * m as f32;
            for &(lx, ly) in &local {
                off.push(lx + r.gen_range(-1.0..1.0f32) * (0.5 + sc));
                off.push(ly + r.gen_range(-1.0..1.0f32) * (0.5 + sc));
            }
        }
        ctrs.extend([cx, cy]);
        frames.extend(fr);
    }
    let cls = rnd(s + 9, n * k, -1.0, 1.0);
    let inp = LossInputs {
        ctrs: be.upload(&ctrs, &[n, 2]),
        frames: be.upload(&frames, &[n, 6]),
        gt: be.upload(&gt, &[n, t, 2]),
        has: be.upload(&has, &[n, t]),
    };
    let offd = be.upload(&off, &[n, k * t * 2]);
    let clsd = be.upload(&cls, &[n, k]);
    let p = LossParams {
        num_modes: k,
        pred_steps: t,
        cls_coef: 1.0,
        reg_coef: 1.0,
        mgn: 0.2,
        cls_th: 2.0,
        cls_ignore: 0.2,
    };
    let (terms, d_off, d_cls) = be.pred_loss(&offd, &clsd, &inp, &p);
    let mut v = Vec::new();
    let tv = be.download(&terms);
    let sums = be.upload(&[tv[0], tv[2]], &[2]);
    let counts = be.upload(&[tv[1], tv[3]], &[2]);
    out(be, &mut v, "terms.sums", &sums, Tol::Rel(1e-5));
    out(be, &mut v, "terms.counts", &counts, Tol::Exact);
    out(be, &mut v, "d_off", &d_off, Tol::Elem(1e-6));
    out(be, &mut v, "d_cls", &d_cls, Tol::Elem(1e-6));
    v
}

#[test]
fn pred_loss_terms_and_gradients() {
    let g = &mut gpu();
    for &(n, k, t) in &[(1, 1, 1), (5, 3, 6), (64, 6, 30), (1000, 6, 30), (0, 6, 30)] {
        check!(
            g,
            format!("pred_loss n={n} k={k} t={t}"),
            loss_case,
            n,
            k,
            t
        );
    }
}

// ---------------------------------------------------------------- Adam

fn adam_case<B: Backend>(be: &mut B, n: usize, step: u64) -> Outs {
    let s = n as u64 + step;
    let mut p = be.upload(&rnd(s, n, -1.0, 1.0), &[n]);
    let g = be.upload(&rnd(s + 1, n, -1e-2, 1e-2), &[n]);
    let mut m = be.upload(&rnd(s + 2, n, -1e-3, 1e-3), &[n]);
    let mut v = be.upload(&rnd(s + 3, n, 0.0, 1e-5), &[n]);
    let keep = p.clone();
    let ap = AdamParams {
        lr: 1e-3,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        step,
    };
    be.adam_step(&mut p, &g, &mut m, &mut v, &ap);
    be.adam_step(
        &mut p,
        &g,
        &mut m,
        &mut v,
        &AdamParams {
            step: step + 1,
            ..ap
        },
    );
    let mut o = Vec::new();
    out(be, &mut o, "param", &p, Tol::Elem(1e-6));
    out(be, &mut o, "m", &m, Tol::Elem(1e-6));
    out(be, &mut o, "v", &v, Tol::Elem(1e-6));
    // Copy on write: the clone taken before the step keeps the old values.
    out(be, &mut o, "param_clone_untouched", &keep, Tol::Exact);
    o
}

/// The training loop's Adam over all parameters at once (one dispatch over packed buffers
/// on the GPU): several odd-sized tensors, v sharing m's buffers at the start, and a clone
/// of one parameter held across a step (which must keep its old values and force a repack).
fn adam_all_case<B: Backend>(be: &mut B, steps: u64) -> Outs {
    let sizes = [1usize, 1000, 0, 12345, 64, 65];
    let mut ps: Vec<B::T> = Vec::new();
    let mut gs: Vec<B::T> = Vec::new();
    let mut ms: Vec<B::T> = Vec::new();
    for (i, &n) in sizes.iter().enumerate() {
        let s = 100 + i as u64;
        ps.push(be.upload(&rnd(s, n, -1.0, 1.0), &[n]));
        gs.push(be.upload(&rnd(s + 10, n, -1e-2, 1e-2), &[n]));
        ms.push(be.upload(&rnd(s + 20, n, -1e-3, 1e-3), &[n]));
    }
    let mut vs: Vec<B::T> = Vec::new();
    for m in &ms {
        let a = be_abs(be, m);
        let n = a.len();
        vs.push(be.upload(&a, &[n]));
    }
    let mut ms2 = ms.clone(); // shares buffers with ms
    let mut keep = None;
    for step in 1..=steps {
        let ap = AdamParams {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step,
        };
        be.adam_step_all(&mut ps, &gs, &mut ms2, &mut vs, &ap);
        if step == 1 {
            keep = Some((ps[1].clone(), be.download(&ps[1])));
        }
    }
    let mut o = Vec::new();
    for i in 0..sizes.len() {
        out(be, &mut o, &format!("param{i}"), &ps[i], Tol::Elem(1e-6));
        out(be, &mut o, &format!("m{i}"), &ms2[i], Tol::Elem(1e-6));
        out(be, &mut o, &format!("v{i}"), &vs[i], Tol::Elem(1e-6));
        // The first moments the loop started from are untouched (ms2 was a clone).
        out(be, &mut o, &format!("m_start{i}"), &ms[i], Tol::Exact);
    }
    let (kt, kv) = keep.unwrap();
    assert_eq!(be.download(&kt), kv, "a clone held across a step changed");
    o
}

fn be_abs<B: Backend>(be: &mut B, t: &B::T) -> Vec<f32> {
    be.download(t).iter().map(|x| x.abs() * 1e-2).collect()
}

#[test]
fn adam_step_all_matches_per_tensor_adam() {
    let g = &mut gpu();
    for steps in [1, 3] {
        check!(
            g,
            format!("adam_step_all steps={steps}"),
            adam_all_case,
            steps
        );
    }
}

#[test]
fn adam_step_matches_torch_formula() {
    let g = &mut gpu();
    for &(n, step) in &[(1, 1), (1000, 1), (12345, 7), (0, 1)] {
        check!(g, format!("adam n={n} step={step}"), adam_case, n, step);
    }
}
