//! Finite-difference gradient checks (f64) of every CPU reference op and of the whole model.
//!
//! Each op check draws random inputs, forms the scalar L = Σ r ⊙ y with a random r, and
//! compares the op's hand-derived backward with central differences (h = 1e-6). The bound is
//! stated per check: max |analytic − numeric| / max(1e-3, max |numeric|) over the tensor.

use lanegcn::backend::cpu::{self, CpuBackend, Tensor};
use lanegcn::backend::prelude::*;
use lanegcn::backend::{
    Conv1dGrads, Csr, DxInto, GroupNormGrads, LaneConvGrads, LinearGrads, LossInputs, LossParams,
};
use lanegcn::config::{LossConfig, ModelConfig};
use lanegcn::data::batch::Batch;
use lanegcn::data::toy::toy_scenario;
use lanegcn::model::{DevBatch, LaneGcn, ParamSet};
use rand::{Rng, SeedableRng};
use std::sync::Arc;

type T = Tensor<f64>;

fn rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

fn rand_t(r: &mut impl Rng, shape: &[usize]) -> T {
    let n = shape.iter().product();
    Tensor::new((0..n).map(|_| r.gen_range(-1.0..1.0)).collect(), shape)
}

fn dot(a: &T, b: &T) -> f64 {
    a.data.iter().zip(b.data.iter()).map(|(x, y)| x * y).sum()
}

/// Compare `analytic` with the central difference of `f` around `x`.
fn check(name: &str, x: &T, analytic: &T, f: &dyn Fn(&T) -> f64, tol: f64) {
    let h = 1e-6;
    let num: Vec<f64> = (0..x.len())
        .map(|i| {
            let mut xp = x.clone();
            xp.data_mut()[i] += h;
            let mut xm = x.clone();
            xm.data_mut()[i] -= h;
            (f(&xp) - f(&xm)) / (2.0 * h)
        })
        .collect();
    let scale = num.iter().fold(1e-3f64, |m, v| m.max(v.abs()));
    let err = analytic
        .data
        .iter()
        .zip(&num)
        .fold(0.0f64, |m, (a, n)| m.max((a - n).abs()));
    assert!(
        err / scale <= tol,
        "{name}: max |analytic − numeric| = {err:e}, relative {:e} > {tol:e}",
        err / scale
    );
}

#[test]
fn linear_with_and_without_bias() {
    let mut g = rng(1);
    let x = rand_t(&mut g, &[7, 5]);
    let w = rand_t(&mut g, &[4, 5]);
    let b = rand_t(&mut g, &[4]);
    let r = rand_t(&mut g, &[7, 4]);
    for bias in [true, false] {
        let bo = bias.then_some(&b);
        let LinearGrads { dx, dw, db } = cpu::linear_backward(&x, &w, &r, DxInto::New, bias);
        check(
            "linear dx",
            &x,
            &dx.unwrap(),
            &|x| dot(&cpu::linear_forward(x, &w, bo), &r),
            1e-7,
        );
        check(
            "linear dw",
            &w,
            &dw,
            &|w| dot(&cpu::linear_forward(&x, w, bo), &r),
            1e-7,
        );
        if bias {
            let f = |b: &T| dot(&cpu::linear_forward(&x, &w, Some(b)), &r);
            check("linear db", &b, &db.unwrap(), &f, 1e-7);
        }
    }
}

#[test]
fn conv1d_all_kernel_and_stride_forms() {
    let mut g = rng(2);
    for (k, stride, t) in [(3, 1, 20), (3, 2, 20), (1, 2, 20), (3, 2, 5), (1, 1, 4)] {
        let x = rand_t(&mut g, &[3, t, 4]);
        let w = rand_t(&mut g, &[5, 4, k]);
        let y = cpu::conv1d_forward(&x, &w, stride);
        let r = rand_t(&mut g, &y.shape);
        let Conv1dGrads { dx, dw } = cpu::conv1d_backward(&x, &w, &r, stride, DxInto::New);
        let name = format!("conv1d k{k} s{stride} T{t}");
        check(
            &name,
            &x,
            &dx.unwrap(),
            &|x| dot(&cpu::conv1d_forward(x, &w, stride), &r),
            1e-7,
        );
        check(
            &name,
            &w,
            &dw,
            &|w| dot(&cpu::conv1d_forward(&x, w, stride), &r),
            1e-7,
        );
    }
}

#[test]
fn conv1d_matches_a_direct_convolution() {
    // Independent of im2col: y[n, t, o] = Σ_{c,k} w[o, c, k] · x[n, t·s + k − pad, c].
    let mut g = rng(3);
    for (k, s) in [(3, 1), (3, 2), (1, 2)] {
        let x = rand_t(&mut g, &[2, 9, 3]);
        let w = rand_t(&mut g, &[4, 3, k]);
        let y = cpu::conv1d_forward(&x, &w, s);
        let to = y.shape[1];
        let pad = (k - 1) / 2;
        for n in 0..2 {
            for t in 0..to {
                for o in 0..4 {
                    let mut acc = 0.0;
                    for c in 0..3 {
                        for kk in 0..k {
                            let src = (t * s + kk) as isize - pad as isize;
                            if (0..9).contains(&src) {
                                acc += w.data[(o * 3 + c) * k + kk]
                                    * x.data[(n * 9 + src as usize) * 3 + c];
                            }
                        }
                    }
                    assert!((acc - y.data[(n * to + t) * 4 + o]).abs() < 1e-12);
                }
            }
        }
    }
}

#[test]
fn group_norm_on_rows_and_on_conv_maps_with_and_without_relu() {
    let mut g = rng(4);
    for (shape, c) in [(vec![6, 8], 8), (vec![3, 5, 4], 4)] {
        for relu in [false, true] {
            let x = rand_t(&mut g, &shape);
            let gam = rand_t(&mut g, &[c]);
            let bet = rand_t(&mut g, &[c]);
            let r = rand_t(&mut g, &shape);
            let (y, st) = cpu::group_norm_forward(&x, &gam, &bet, None, relu);
            let GroupNormGrads {
                dx,
                dgamma: dg,
                dbeta: db,
                dres,
            } = cpu::group_norm_backward(&x, &gam, &st, &y, &r, relu, None, false);
            assert!(dres.is_none(), "dres only when asked for");
            let f =
                |x: &T, gm: &T, bt: &T| dot(&cpu::group_norm_forward(x, gm, bt, None, relu).0, &r);
            check("gn dx", &x, &dx, &|x| f(x, &gam, &bet), 1e-6);
            check("gn dgamma", &gam, &dg, &|gm| f(&x, gm, &bet), 1e-6);
            check("gn dbeta", &bet, &db, &|bt| f(&x, &gam, bt), 1e-6);
        }
    }
    // Normalisation is joint over C×T per sample (not per step): mean 0, variance 1.
    let x = rand_t(&mut g, &[2, 5, 4]);
    let one = Tensor::new(vec![1.0; 4], &[4]);
    let zero = Tensor::new(vec![0.0; 4], &[4]);
    let (y, _) = cpu::group_norm_forward(&x, &one, &zero, None, false);
    for row in y.data.chunks(20) {
        let m: f64 = row.iter().sum::<f64>() / 20.0;
        let v: f64 = row.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / 20.0;
        assert!(m.abs() < 1e-12 && (v - 1.0 / (1.0 + 1e-5 / v.max(1e-9))).abs() < 1e-4);
    }
}

#[test]
fn group_norm_with_fused_residual_and_relu() {
    // y = act(GN(x)·γ + β + res): the backward the tape uses (one call: the norm's gradients
    // and the residual's, the masked dy) against finite differences and bit for bit against
    // the unfused form (relu_backward, then the norm's backward unmasked), and the forward
    // against the unfused add(gn(x), res) bit for bit.
    let mut g = rng(14);
    for (shape, c) in [(vec![6, 8], 8), (vec![3, 5, 4], 4)] {
        for relu in [false, true] {
            let x = rand_t(&mut g, &shape);
            let gam = rand_t(&mut g, &[c]);
            let bet = rand_t(&mut g, &[c]);
            let res = rand_t(&mut g, &shape);
            let w = rand_t(&mut g, &shape);
            let (y, st) = cpu::group_norm_forward(&x, &gam, &bet, Some(&res), relu);
            let plain = cpu::group_norm_forward(&x, &gam, &bet, None, false).0;
            assert_eq!(y.data, cpu::add_forward(&plain, &res, relu).data);
            let d = if relu {
                cpu::relu_backward(&y, &w)
            } else {
                w.clone()
            };
            let unfused = cpu::group_norm_backward(&x, &gam, &st, &y, &d, false, None, false);
            let GroupNormGrads {
                dx,
                dgamma: dg,
                dbeta: db,
                dres,
            } = cpu::group_norm_backward(&x, &gam, &st, &y, &w, relu, None, true);
            let dres = dres.expect("dres asked for");
            assert_eq!(dres.data, d.data, "dres is the masked dy");
            assert_eq!(dx.data, unfused.dx.data);
            assert_eq!(dg.data, unfused.dgamma.data);
            assert_eq!(db.data, unfused.dbeta.data);
            let f = |x: &T, gm: &T, bt: &T, rs: &T| {
                dot(&cpu::group_norm_forward(x, gm, bt, Some(rs), relu).0, &w)
            };
            check("gn+res dx", &x, &dx, &|x| f(x, &gam, &bet, &res), 1e-6);
            check(
                "gn+res dgamma",
                &gam,
                &dg,
                &|gm| f(&x, gm, &bet, &res),
                1e-6,
            );
            check("gn+res dbeta", &bet, &db, &|bt| f(&x, &gam, bt, &res), 1e-6);
            check(
                "gn+res dres",
                &res,
                &dres,
                &|rs| f(&x, &gam, &bet, rs),
                1e-6,
            );
        }
    }
}

#[test]
fn relu_add_upsample_last_step() {
    let mut g = rng(5);
    let x = rand_t(&mut g, &[4, 6]);
    let r = rand_t(&mut g, &[4, 6]);
    let y = cpu::relu_forward(&x);
    check(
        "relu",
        &x,
        &cpu::relu_backward(&y, &r),
        &|x| dot(&cpu::relu_forward(x), &r),
        1e-7,
    );
    let b = rand_t(&mut g, &[4, 6]);
    let y = cpu::add_forward(&x, &b, true);
    let d = cpu::relu_backward(&y, &r);
    check(
        "add+relu a",
        &x,
        &d,
        &|x| dot(&cpu::add_forward(x, &b, true), &r),
        1e-7,
    );
    check(
        "add+relu b",
        &b,
        &d,
        &|b| dot(&cpu::add_forward(&x, b, true), &r),
        1e-7,
    );

    for t in [5, 10, 1] {
        let x = rand_t(&mut g, &[3, t, 4]);
        let r = rand_t(&mut g, &[3, 2 * t, 4]);
        let dx = cpu::upsample2_backward(&r);
        check(
            "upsample2",
            &x,
            &dx,
            &|x| dot(&cpu::upsample2_forward(x), &r),
            1e-7,
        );
    }
    // align_corners = false on [0, 1, 2]: PyTorch gives [0, .25, .75, 1.25, 1.75, 2].
    let x = Tensor::new(vec![0.0, 1.0, 2.0], &[1, 3, 1]);
    let y = cpu::upsample2_forward(&x);
    assert_eq!(*y.data, vec![0.0, 0.25, 0.75, 1.25, 1.75, 2.0]);

    let x = rand_t(&mut g, &[3, 5, 4]);
    let r = rand_t(&mut g, &[3, 4]);
    let dx = cpu::last_step_backward(&r, 5);
    check(
        "last_step",
        &x,
        &dx,
        &|x| dot(&cpu::last_step_forward(x), &r),
        1e-7,
    );
}

fn random_csr(g: &mut impl Rng, rows: usize, cols: usize, nnz: usize) -> Csr {
    let u: Vec<u32> = (0..nnz).map(|_| g.gen_range(0..rows as u32)).collect();
    let v: Vec<u32> = (0..nnz).map(|_| g.gen_range(0..cols as u32)).collect();
    Csr::from_edges(rows, &u, &v)
}

#[test]
fn csr_gather_sum_and_its_transpose() {
    let mut g = rng(6);
    for nnz in [0, 1, 23] {
        let a = random_csr(&mut g, 9, 7, nnz);
        let at = a.transpose(7);
        let x = rand_t(&mut g, &[7, 3]);
        let r = rand_t(&mut g, &[9, 3]);
        let dx = cpu::csr_gather_sum(&at.offsets, &at.idx, 7, &r, None);
        let f = |x: &T| dot(&cpu::csr_gather_sum(&a.offsets, &a.idx, 9, x, None), &r);
        check("csr_gather_sum", &x, &dx, &f, 1e-7);
    }
}

#[test]
fn pair_add_concat_split_repeat() {
    let mut g = rng(7);
    let (p, nb, nc) = (11, 4, 5);
    let ib: Vec<u32> = (0..p).map(|_| g.gen_range(0..nb as u32)).collect();
    let ic: Vec<u32> = (0..p).map(|_| g.gen_range(0..nc as u32)).collect();
    let ids: Vec<u32> = (0..p as u32).collect();
    let bsum = Csr::from_edges(nb, &ib, &ids);
    let csum = Csr::from_edges(nc, &ic, &ids);
    let a = rand_t(&mut g, &[p, 3]);
    let b = rand_t(&mut g, &[nb, 3]);
    let c = rand_t(&mut g, &[nc, 3]);
    let r = rand_t(&mut g, &[p, 3]);
    let db = cpu::csr_gather_sum(&bsum.offsets, &bsum.idx, nb, &r, None);
    let dc = cpu::csr_gather_sum(&csum.offsets, &csum.idx, nc, &r, None);
    check(
        "pair_add a",
        &a,
        &r,
        &|a| dot(&cpu::pair_add(a, &b, &ib, &c, &ic), &r),
        1e-7,
    );
    check(
        "pair_add b",
        &b,
        &db,
        &|b| dot(&cpu::pair_add(&a, b, &ib, &c, &ic), &r),
        1e-7,
    );
    check(
        "pair_add c",
        &c,
        &dc,
        &|c| dot(&cpu::pair_add(&a, &b, &ib, c, &ic), &r),
        1e-7,
    );

    let x1 = rand_t(&mut g, &[3, 2]);
    let x2 = rand_t(&mut g, &[3, 4]);
    let y = cpu::concat_cols(&[&x1, &x2]);
    let parts = cpu::split_cols(&y, &[2, 4]);
    assert_eq!(parts[0].data, x1.data);
    assert_eq!(parts[1].data, x2.data);

    let x = rand_t(&mut g, &[3, 4]);
    let r = rand_t(&mut g, &[9, 4]);
    let dx = cpu::sum_row_groups(&r, 3);
    check(
        "repeat_rows",
        &x,
        &dx,
        &|x| dot(&cpu::repeat_rows(x, 3), &r),
        1e-7,
    );
}

#[test]
fn lane_conv_all_relations() {
    let mut g = rng(8);
    let m = 12;
    let rels: Vec<Csr> = [0usize, 5, 17, 1]
        .iter()
        .map(|&n| random_csr(&mut g, m, m, n))
        .collect();
    let dev: Vec<cpu::CsrIdx> = rels
        .iter()
        .map(|c| (Arc::new(c.offsets.clone()), Arc::new(c.idx.clone())))
        .collect();
    let devt: Vec<cpu::CsrIdx> = rels
        .iter()
        .map(|c| c.transpose(m))
        .map(|c| (Arc::new(c.offsets), Arc::new(c.idx)))
        .collect();
    let x = rand_t(&mut g, &[m, 4]);
    let ws: Vec<T> = (0..5).map(|_| rand_t(&mut g, &[4, 4])).collect();
    let wr: Vec<&T> = ws.iter().collect();
    let r = rand_t(&mut g, &[m, 4]);
    let LaneConvGrads { dx, dws } = cpu::lane_conv_backward(&x, &wr, &dev, &devt, &r, DxInto::New);
    check(
        "lane_conv dx",
        &x,
        &dx.unwrap(),
        &|x| dot(&cpu::lane_conv_forward(x, &wr, &dev), &r),
        1e-7,
    );
    for j in 0..5 {
        let f = |w: &T| {
            let mut wr2 = wr.clone();
            wr2[j] = w;
            dot(&cpu::lane_conv_forward(&x, &wr2, &dev), &r)
        };
        check(&format!("lane_conv dW{j}"), &ws[j], &dws[j], &f, 1e-7);
    }
}

fn loss_fixture(g: &mut impl Rng, n: usize, k: usize, t: usize) -> (T, T, LossInputs<T>) {
    let off = Tensor::new(
        (0..n * k * t * 2).map(|_| g.gen_range(-3.0..3.0)).collect(),
        &[n, k * t * 2],
    );
    let cls = rand_t(g, &[n, k]);
    let th: f64 = g.gen_range(-3.0..3.0);
    let frames: Vec<f64> = (0..n)
        .flat_map(|_| [th.cos(), -th.sin(), th.sin(), th.cos(), 100.0, -50.0])
        .collect();
    let mut has = vec![0.0; n * t];
    for a in 0..n {
        // Actor 0: no future; actor 1: only step 0 (excluded); others: a random valid prefix.
        let valid = match a {
            0 => 0,
            1 => 1,
            _ => g.gen_range(2..=t),
        };
        for s in 0..valid {
            has[a * t + s] = 1.0;
        }
    }
    let mut gt = vec![0.0; n * t * 2];
    for (i, v) in gt.iter_mut().enumerate() {
        if has[i / 2] > 0.0 {
            *v = [100.0, -50.0][i % 2] + g.gen_range(-4.0..4.0);
        }
    }
    let inp = LossInputs {
        ctrs: rand_t(g, &[n, 2]),
        frames: Tensor::new(frames, &[n, 6]),
        gt: Tensor::new(gt, &[n, t, 2]),
        has: Tensor::new(has, &[n, t]),
    };
    (off, cls, inp)
}

#[test]
fn pred_loss_gradient_and_terms() {
    let mut g = rng(9);
    let (n, k, t) = (6, 3, 5);
    let p = LossParams {
        num_modes: k,
        pred_steps: t,
        cls_coef: 1.0,
        reg_coef: 1.0,
        mgn: 0.2,
        // A large threshold so that the max-margin term is active in this check.
        cls_th: 100.0,
        cls_ignore: 0.2,
    };
    let (off, cls, inp) = loss_fixture(&mut g, n, k, t);
    let (terms, d_off, d_cls) = cpu::pred_loss_cpu(&off, &cls, &inp, &p);
    assert!(
        terms.data[1] > 0.0,
        "the check must exercise the max-margin term"
    );
    // Actors 0 and 1 are excluded: num_reg counts only valid steps of actors 2..n.
    let expect_reg: f64 = (2..n)
        .map(|a| inp.has.data[a * t..(a + 1) * t].iter().sum::<f64>())
        .sum();
    assert_eq!(terms.data[3], expect_reg);
    let loss = |o: &T, c: &T| cpu::loss_from_terms(&cpu::pred_loss_cpu(o, c, &inp, &p).0.data);
    check("loss d_off", &off, &d_off, &|o| loss(o, &cls), 1e-6);
    check("loss d_cls", &cls, &d_cls, &|c| loss(&off, c), 1e-6);
}

#[test]
fn pred_loss_with_no_valid_actor_is_zero() {
    let mut g = rng(10);
    let (off, cls, mut inp) = loss_fixture(&mut g, 3, 2, 4);
    inp.has = Tensor::zeros(&[3, 4]);
    let p = LossParams {
        num_modes: 2,
        pred_steps: 4,
        cls_coef: 1.0,
        reg_coef: 1.0,
        mgn: 0.2,
        cls_th: 2.0,
        cls_ignore: 0.2,
    };
    let (terms, d_off, d_cls) = cpu::pred_loss_cpu(&off, &cls, &inp, &p);
    assert_eq!(*terms.data, vec![0.0; 4]);
    assert!(d_off
        .data
        .iter()
        .chain(d_cls.data.iter())
        .all(|&v| v == 0.0));
}

type Cpu64 = CpuBackend<f64>;

/// Central difference (h = 1e-5, which balances O(h²) truncation against f64 round-off) of the
/// loss in element `i` of parameter `pi`, with the AttDest input `dest` held fixed (the
/// endpoints are detached in the model).
#[allow(clippy::too_many_arguments)]
fn numeric_param_grad(
    model: &LaneGcn<Cpu64>,
    cfg: &ModelConfig,
    lc: &LossConfig,
    ps: &ParamSet,
    bt: &DevBatch<Cpu64>,
    dest: &T,
    pi: usize,
    i: usize,
) -> f64 {
    let h = 1e-5;
    let mut be = Cpu64::new();
    let lp = lanegcn::model::lanegcn::loss_params(cfg, lc);
    let mut lv = [0.0; 2];
    for (j, sign) in [1.0, -1.0].iter().enumerate() {
        let mut mp = LaneGcn::new(&mut be, cfg, ps);
        mp.params = model.params.clone();
        mp.params[pi].data_mut()[i] += sign * h;
        let fw = mp.forward_with_dest(&mut be, bt, Some(dest));
        let (t, _, _) = be.pred_loss(fw.tape.val(fw.off), fw.tape.val(fw.cls), &bt.loss, &lp);
        lv[j] = cpu::loss_from_terms(&t.data);
    }
    (lv[0] - lv[1]) / (2.0 * h)
}

/// Whole-model check on the tiny config: every parameter tensor's gradient (6 sampled
/// elements each, always including the largest analytic entry) against central differences,
/// error relative to max(1e-3, max |gradient of that tensor|) below 1e-6.
#[test]
fn whole_model_gradients_tiny_config() {
    check_whole_model(&ParamSet::init(&ModelConfig::tiny(), 3));
}

/// The same away from the initialisation, where the official fixture and the check above
/// cannot look: GroupNorm γ ≠ 1 and β ≠ 0 (exactly 1 and 0 at init), every other weight
/// rescaled and shifted, as after some training.
#[test]
fn whole_model_gradients_away_from_init() {
    let cfg = ModelConfig::tiny();
    let mut ps = ParamSet::init(&cfg, 8);
    let mut g = rng(99);
    for (name, v) in ps.names.iter().zip(ps.values.iter_mut()) {
        let norm = name.contains(".norm") || name.contains(".bn") || name.contains("downsample.1");
        for x in v.iter_mut() {
            *x = if norm && name.ends_with(".weight") {
                1.0 + g.gen_range(-0.6f32..0.6)
            } else if norm {
                g.gen_range(-0.4f32..0.4)
            } else {
                *x * g.gen_range(0.5f32..2.0) + g.gen_range(-0.05f32..0.05)
            };
        }
    }
    check_whole_model(&ps);
}

fn check_whole_model(ps: &ParamSet) {
    let cfg = ModelConfig::tiny();
    let lc = LossConfig {
        cls_th: 1e3,
        ..Default::default()
    };
    let ps = ps.clone();
    // Two scenarios: one with a single actor (edge case), one with several.
    let s0 = toy_scenario(11, 1, 2, 3, &cfg);
    let s1 = toy_scenario(12, 5, 4, 5, &cfg);
    let batch = Batch::new(&[&s0, &s1], &cfg);
    let mut be = CpuBackend::<f64>::new();
    let bt = DevBatch::upload(&mut be, &batch, &cfg);
    let model = LaneGcn::new(&mut be, &cfg, &ps);
    let (terms, grads, fw) = model.loss_and_grads(&mut be, &bt, &lc);
    // The endpoints feeding AttDest are detached: hold them fixed in the numeric loss.
    let dest = be.dest_offsets(fw.tape.val(fw.off), &bt.actor_ctrs, cfg.num_modes);
    assert!(
        terms.data[3] > 0.0 && terms.data[1] > 0.0,
        "both loss terms active"
    );

    let mut worst = (0.0f64, String::new());
    for (pi, name) in model.names.iter().enumerate() {
        let ga = &grads[pi];
        let n = ga.len();
        let imax = (0..n)
            .max_by(|&a, &b| ga.data[a].abs().total_cmp(&ga.data[b].abs()))
            .unwrap();
        let mut picks = vec![imax];
        let mut g = rng(pi as u64);
        picks.extend((0..5).map(|_| g.gen_range(0..n)));
        let gscale = ga.data.iter().fold(1e-3f64, |m, v| m.max(v.abs()));
        for &i in &picks {
            let num = numeric_param_grad(&model, &cfg, &lc, &ps, &bt, &dest, pi, i);
            let rel = (num - ga.data[i]).abs() / gscale;
            if rel > worst.0 {
                worst = (
                    rel,
                    format!("{name}[{i}]: analytic {} numeric {num}", ga.data[i]),
                );
            }
        }
    }
    assert!(
        worst.0 < 1e-6,
        "worst relative gradient error {:e} at {}",
        worst.0,
        worst.1
    );
    // The score bias gets no gradient: the loss depends on score differences only.
    let bi = model
        .names
        .iter()
        .position(|n| n == "pred_net.cls.1.bias")
        .unwrap();
    assert!(grads[bi].data[0].abs() < 1e-12);
}

/// Att with no pair at all in A2M and M2A (every lane 500 m away from every actor): the blocks
/// still apply W_agt, GN, Lin and the residual; gradients stay exact.
#[test]
fn whole_model_gradients_with_empty_att_stages() {
    let cfg = ModelConfig::tiny();
    let lc = LossConfig {
        cls_th: 1e3,
        ..Default::default()
    };
    let ps = ParamSet::init(&cfg, 4);
    let mut s = toy_scenario(21, 3, 2, 3, &cfg);
    for (i, c) in s.graph.ctrs.iter_mut().enumerate() {
        if i % 2 == 0 {
            *c += 500.0;
        }
    }
    let batch = Batch::new(&[&s], &cfg);
    assert!(batch.a2m.is_empty() && batch.m2a.is_empty() && !batch.a2a.is_empty());
    let mut be = CpuBackend::<f64>::new();
    let bt = DevBatch::upload(&mut be, &batch, &cfg);
    let model = LaneGcn::new(&mut be, &cfg, &ps);
    let (_, grads, fw) = model.loss_and_grads(&mut be, &bt, &lc);
    let dest = be.dest_offsets(fw.tape.val(fw.off), &bt.actor_ctrs, cfg.num_modes);
    let mut worst = 0.0f64;
    for (pi, name) in model.names.iter().enumerate() {
        if !(name.starts_with("a2m")
            || name.starts_with("m2a")
            || name.starts_with("map_net.input"))
        {
            continue;
        }
        let ga = &grads[pi];
        let gscale = ga.data.iter().fold(1e-3f64, |m, v| m.max(v.abs()));
        for i in [0, ga.len() / 2, ga.len() - 1] {
            let num = numeric_param_grad(&model, &cfg, &lc, &ps, &bt, &dest, pi, i);
            worst = worst.max((num - ga.data[i]).abs() / gscale);
        }
    }
    assert!(worst < 1e-6, "worst relative gradient error {worst:e}");
    // The context parts of the empty Att blocks get exactly zero gradient.
    let i = model
        .names
        .iter()
        .position(|n| n == "m2a.att.0.ctx.1.weight")
        .unwrap();
    assert!(grads[i].data.iter().all(|&g| g == 0.0));
}

/// Argoverse 2 horizons (50 observed, 60 predicted steps): the ActorNet pyramid has an odd
/// level (50 → 25 → 13); the model runs and its gradients stay exact.
#[test]
fn av2_horizons_run_and_differentiate() {
    let cfg = ModelConfig {
        obs_steps: 50,
        pred_steps: 12,
        ..ModelConfig::tiny()
    };
    let lc = LossConfig {
        cls_th: 1e3,
        ..Default::default()
    };
    let ps = ParamSet::init(&cfg, 6);
    let s = toy_scenario(31, 4, 3, 4, &cfg);
    let batch = Batch::new(&[&s], &cfg);
    let mut be = CpuBackend::<f64>::new();
    let bt = DevBatch::upload(&mut be, &batch, &cfg);
    let model = LaneGcn::new(&mut be, &cfg, &ps);
    let (_, grads, fw) = model.loss_and_grads(&mut be, &bt, &lc);
    let dest = be.dest_offsets(fw.tape.val(fw.off), &bt.actor_ctrs, cfg.num_modes);
    let mut worst = 0.0f64;
    for (pi, name) in model
        .names
        .iter()
        .enumerate()
        .filter(|(_, n)| n.starts_with("actor_net"))
    {
        let ga = &grads[pi];
        let gscale = ga.data.iter().fold(1e-3f64, |m, v| m.max(v.abs()));
        for i in [0, ga.len() - 1] {
            let num = numeric_param_grad(&model, &cfg, &lc, &ps, &bt, &dest, pi, i);
            let e = (num - ga.data[i]).abs() / gscale;
            assert!(e < 1e-6, "{name}[{i}]: relative error {e:e}");
            worst = worst.max(e);
        }
    }
    assert!(worst < 1e-6);
}
