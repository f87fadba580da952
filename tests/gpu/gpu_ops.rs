//! Every Backend op, forward and backward, on the GPU backend against `CpuBackend<f32>` with the
//! same random inputs at several shapes (odd sizes off the 64-wide tiles, zero rows, the C = 128
//! LaneGCN widths). Every element is compared:
//! - `Elem(t)`: |gpu − cpu| ≤ t·max(1, |cpu|) (element-wise ops, copies, gathers);
//! - `Rel(t)`: |gpu − cpu| ≤ t·max|cpu| + 1e-7 (matrix products and other reductions, whose
//!   summation order differs from the CPU's);
//! - `Exact`: bit-equal (index copies and counts).
//!
//! Each case also runs twice on the GPU and must repeat bit for bit.
//! With no adapter the tests fail (CI installs Mesa lavapipe): they never skip.

use crate::common;

use common::{gpu, rand_csr, rnd};
use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::gpu::{GemmChoice, NormChoice};
use lanegcn::backend::prelude::*;
use lanegcn::backend::{Conv1dGrads, DxInto, GroupNormGrads, LaneConvGrads, LinearGrads};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Clone, Copy, Debug)]
enum Tol {
    Exact,
    Elem(f32),
    Rel(f32),
    /// An absolute bound (see `reassociated`).
    Abs(f32),
}

/// A sum of `terms` values of at most `max_abs` each, exact in its order, which a fast-math
/// compiler (Metal's default, docs/gpu.md) may evaluate in another: each of the terms − 1
/// additions rounds by at most half an ulp of Σ|x|, in either order, so the two differ by at
/// most (terms − 1) ulps of it.
fn reassociated(terms: usize, max_abs: f32) -> Tol {
    let ulp = (terms as f32 * max_abs).log2().floor().exp2() * f32::EPSILON;
    Tol::Abs((terms - 1) as f32 * ulp)
}

struct Out {
    name: String,
    shape: Vec<usize>,
    data: Vec<f32>,
    tol: Tol,
}

type Outs = Vec<Out>;

fn out<B: Backend>(be: &mut B, o: &mut Outs, name: &str, t: &B::T, tol: Tol) {
    let shape = be.shape(t).to_vec();
    let data = be.download(t);
    o.push(Out {
        name: name.to_string(),
        shape,
        data,
        tol,
    });
}

fn compare(case: &str, cpu: &Outs, gpu: &Outs) {
    assert_eq!(cpu.len(), gpu.len(), "{case}: output count");
    for (c, g) in cpu.iter().zip(gpu) {
        assert_eq!(c.shape, g.shape, "{case}/{}: shape", c.name);
        assert_eq!(c.data.len(), g.data.len(), "{case}/{}: length", c.name);
        let maxc = c.data.iter().fold(0f32, |a, &b| a.max(b.abs()));
        let mut worst = (0f32, 0usize);
        for (i, (&a, &b)) in c.data.iter().zip(&g.data).enumerate() {
            let err = (a - b).abs();
            let ok = match c.tol {
                Tol::Exact => a.to_bits() == b.to_bits() || (a == 0.0 && b == 0.0),
                Tol::Elem(t) => err <= t * a.abs().max(1.0),
                Tol::Rel(t) => err <= t * maxc + 1e-7,
                Tol::Abs(t) => err <= t,
            };
            assert!(
                ok && b.is_finite() == a.is_finite(),
                "{case}/{} [{i}] of {:?}: gpu {b} vs cpu {a} (|d| = {err:e}, max|cpu| = {maxc}, tol {:?})",
                c.name,
                c.shape,
                c.tol
            );
            if err > worst.0 {
                worst = (err, i);
            }
        }
        eprintln!(
            "{case}/{}: {:?} max|d| = {:.2e} (max|cpu| {:.2e})",
            c.name, c.shape, worst.0, maxc
        );
    }
}

fn bit_identical(case: &str, a: &Outs, b: &Outs) {
    for (x, y) in a.iter().zip(b) {
        let same = x
            .data
            .iter()
            .zip(&y.data)
            .all(|(p, q)| p.to_bits() == q.to_bits());
        assert!(same, "{case}/{}: two GPU runs differ", x.name);
    }
}

/// Run a generic case on the CPU and twice on the GPU; compare and check repeatability.
macro_rules! check {
    ($g:expr, $case:expr, $f:ident $(, $arg:expr)*) => {{
        let case = $case;
        let c = $f(&mut CpuBackend::<f32>::new() $(, $arg)*);
        let g1 = $f($g $(, $arg)*);
        let g2 = $f($g $(, $arg)*);
        compare(&case, &c, &g1);
        bit_identical(&case, &g1, &g2);
    }};
}

// ---------------------------------------------------------------- linear

fn linear_case<B: Backend>(be: &mut B, n: usize, i: usize, o: usize, bias: bool) -> Outs {
    let s = (n * 7 + i * 13 + o) as u64;
    let x = be.upload(&rnd(s, n * i, -1.0, 1.0), &[n, i]);
    let w = be.upload(&rnd(s + 1, o * i, -0.5, 0.5), &[o, i]);
    let b = be.upload(&rnd(s + 2, o, -1.0, 1.0), &[o]);
    let dy = be.upload(&rnd(s + 3, n * o, -1.0, 1.0), &[n, o]);
    let y = be.linear_forward(&x, &w, bias.then_some(&b));
    let LinearGrads { dx, dw, db } = be.linear_backward(&x, &w, &dy, DxInto::New, bias);
    let dx2 = be.linear_backward(&x, &w, &dy, DxInto::Skip, false).dx;
    assert!(dx2.is_none());
    let mut v = Vec::new();
    out(be, &mut v, "y", &y, Tol::Rel(1e-5));
    out(be, &mut v, "dx", &dx.unwrap(), Tol::Rel(1e-5));
    out(be, &mut v, "dw", &dw, Tol::Rel(1e-5));
    if let Some(db) = db {
        out(be, &mut v, "db", &db, Tol::Rel(1e-5));
    }
    v
}

#[test]
fn linear_forward_backward() {
    let g = &mut gpu();
    for &(n, i, o, bias) in &[
        (1, 1, 1, true),
        (37, 13, 29, true),
        (65, 130, 3, false),
        (0, 5, 7, true),
        (130, 128, 128, true),
        (333, 128, 128, false),
        (70, 384, 128, true),
        (4100, 33, 17, true), // long reduction: split-K for dw
        (9000, 2, 128, true), // the map_net input linear shape (I = 2)
    ] {
        check!(
            g,
            format!("linear n={n} i={i} o={o} bias={bias}"),
            linear_case,
            n,
            i,
            o,
            bias
        );
    }
}

/// Every GEMM path on every shape family and transpose the model uses (linear_case runs
/// y = x·wᵀ: A k-unit, B k-unit; dx = dy·w: A k-unit, B n-unit; dw = dyᵀ·x: A m-unit, B
/// n-unit, split along K when long), with each kernel forced: the vec4 tiled kernel (aligned
/// 16-byte loads, or by component where a stride is not a multiple of 4), its scalar twin, and
/// the register-only thin kernel. Shapes off the 64-wide tiles and off 4, K below a k step,
/// single rows.
#[test]
fn gemm_families_every_path() {
    let g = &mut gpu();
    let shapes: &[(usize, usize, usize, bool)] = &[
        (1, 128, 128, true),     // one row
        (5, 3, 7, true),         // K, N below 4
        (64, 64, 64, false),     // exact tiles
        (65, 16, 68, true),      // one k step, a row past the tile
        (130, 130, 61, true),    // strides and N off 4
        (257, 7, 36, false),     // K below a k step, odd
        (200, 20, 128, true),    // K a multiple of 4, not of 16
        (70, 384, 128, true),    // ActorNet's im2col product
        (100, 128, 60, true),    // the header's output layer
        (2100, 36, 40, true),    // split-K dw through the vec4 kernel
        (300, 128, 1920, false), // the stacked LaneConv product and its K = 1920 dx
    ];
    use GemmChoice::{Auto, Small, Tiled, TiledScalar};
    for choice in [Auto, Tiled, TiledScalar, Small] {
        g.set_gemm_kernel(choice);
        for &(n, i, o, bias) in shapes {
            let case = format!("gemm {choice:?} n={n} i={i} o={o} bias={bias}");
            check!(g, case, linear_case, n, i, o, bias);
        }
    }
    g.set_gemm_kernel(GemmChoice::Auto);
    // Which kernels Auto ran (where the adapter has timestamps, which name each dispatch):
    // the vec4 tiled kernel at 128 channels, its scalar twin off 4, the thin one at K = 2.
    if g.set_timing(true) {
        for (i, o, want) in [
            (128, 128, "gemm_vec4"),
            (130, 61, "gemm"),
            (2, 128, "gemm_small"),
        ] {
            g.reset_timings();
            let x = g.upload(&rnd(1, 300 * i, -1.0, 1.0), &[300, i]);
            let w = g.upload(&rnd(2, o * i, -1.0, 1.0), &[o, i]);
            let _y = g.linear_forward(&x, &w, None);
            let ran: Vec<String> = g.kernel_timings().into_iter().map(|k| k.kernel).collect();
            assert_eq!(ran, [want], "300 × {i} → {o}");
        }
        g.set_timing(false);
    }
}

// ---------------------------------------------------------------- conv1d

fn conv_case<B: Backend>(be: &mut B, d: (usize, usize, usize, usize, usize, usize)) -> Outs {
    let (n, t, ci, co, k, stride) = d;
    let s = (n * 3 + t * 5 + ci * 7 + co + k + stride) as u64;
    let x = be.upload(&rnd(s, n * t * ci, -1.0, 1.0), &[n, t, ci]);
    let w = be.upload(&rnd(s + 1, co * ci * k, -0.5, 0.5), &[co, ci, k]);
    let y = be.conv1d_forward(&x, &w, stride);
    let to = be.shape(&y)[1];
    let dy = be.upload(&rnd(s + 2, n * to * co, -1.0, 1.0), &[n, to, co]);
    let Conv1dGrads { dx, dw } = be.conv1d_backward(&x, &w, &dy, stride, DxInto::New);
    let mut v = Vec::new();
    out(be, &mut v, "y", &y, Tol::Rel(1e-5));
    out(be, &mut v, "dx", &dx.unwrap(), Tol::Rel(1e-5));
    out(be, &mut v, "dw", &dw, Tol::Rel(1e-5));
    v
}

#[test]
fn conv1d_forward_backward() {
    let g = &mut gpu();
    for &d in &[
        (3, 20, 3, 4, 3, 1),
        (5, 20, 4, 6, 3, 2),
        (2, 10, 6, 6, 1, 2),
        (7, 5, 8, 8, 3, 2),
        (4, 9, 5, 3, 3, 2),
        (0, 20, 3, 4, 3, 1),
        (48, 20, 32, 32, 3, 1),
        (40, 10, 64, 128, 3, 1),
        (32, 5, 128, 128, 3, 1),
    ] {
        check!(g, format!("conv1d {d:?}"), conv_case, d);
    }
}

// ---------------------------------------------------------------- group norm

fn gn_case<B: Backend>(be: &mut B, n: usize, l: usize, c: usize, relu: bool) -> Outs {
    let s = (n * 11 + l * 3 + c) as u64;
    let x = be.upload(&rnd(s, n * l * c, -2.0, 3.0), &[n, l * c]);
    let gm = be.upload(&rnd(s + 1, c, 0.5, 1.5), &[c]);
    let bt = be.upload(&rnd(s + 2, c, -0.5, 0.5), &[c]);
    let dy = be.upload(&rnd(s + 3, n * l * c, -1.0, 1.0), &[n, l * c]);
    let (y, st) = be.group_norm_forward(&x, &gm, &bt, None, relu);
    let GroupNormGrads {
        dx,
        dgamma: dg,
        dbeta: db,
        ..
    } = be.group_norm_backward(&x, &gm, &st, &y, &dy, relu, None, false);
    let mut v = Vec::new();
    // The fused residual epilogue, and its backward as the tape runs it: the norm's backward
    // also writes the residual's gradient (the masked dy).
    let r = be.upload(&rnd(s + 4, n * l * c, -1.5, 1.5), &[n, l * c]);
    let (yr, str_) = be.group_norm_forward(&x, &gm, &bt, Some(&r), relu);
    let GroupNormGrads {
        dx: dxr,
        dgamma: dgr,
        dbeta: dbr,
        dres,
    } = be.group_norm_backward(&x, &gm, &str_, &yr, &dy, relu, None, true);
    let dr = dres.expect("dres asked for");
    // Bit for bit the unfused form: relu_backward, then the norm's backward unmasked.
    let masked = if relu {
        be.relu_backward(&yr, &dy)
    } else {
        dy.clone()
    };
    let unfused = be.group_norm_backward(&x, &gm, &str_, &yr, &masked, false, None, false);
    assert!(unfused.dres.is_none(), "dres only when asked for");
    let bits =
        |be: &mut B, t: &B::T| -> Vec<u32> { be.download(t).iter().map(|f| f.to_bits()).collect() };
    for (what, a, b) in [
        ("dres", &dr, &masked),
        ("dx", &dxr, &unfused.dx),
        ("dgamma", &dgr, &unfused.dgamma),
        ("dbeta", &dbr, &unfused.dbeta),
    ] {
        assert_eq!(
            bits(be, a),
            bits(be, b),
            "fused {what} differs from the unfused"
        );
    }
    out(be, &mut v, "y+res", &yr, Tol::Elem(2e-5));
    out(be, &mut v, "dres", &dr, Tol::Elem(2e-5));
    out(be, &mut v, "dx (res)", &dxr, Tol::Rel(5e-5));
    out(be, &mut v, "dgamma (res)", &dgr, Tol::Rel(5e-5));
    out(be, &mut v, "dbeta (res)", &dbr, Tol::Rel(5e-5));
    out(be, &mut v, "y", &y, Tol::Elem(2e-5));
    out(be, &mut v, "stats", &st, Tol::Elem(2e-5));
    out(be, &mut v, "dx", &dx, Tol::Rel(5e-5));
    out(be, &mut v, "dgamma", &dg, Tol::Rel(5e-5));
    out(be, &mut v, "dbeta", &db, Tol::Rel(5e-5));
    v
}

#[test]
fn group_norm_forward_backward() {
    let g = &mut gpu();
    for &(n, l, c, relu) in &[
        (1, 1, 5, false),
        (33, 1, 128, true),
        (7, 20, 32, false),
        (200, 10, 64, true),
        (0, 1, 8, true),
        (3000, 1, 128, true),
        (5, 3, 3, true),
    ] {
        check!(
            g,
            format!("group_norm n={n} l={l} c={c} relu={relu}"),
            gn_case,
            n,
            l,
            c,
            relu
        );
    }
    // Both kernel forms on every shape (Auto picks by row length): one thread per row, and a
    // workgroup per row.
    for choice in [NormChoice::ThreadPerRow, NormChoice::WorkgroupPerRow] {
        g.set_norm_kernel(choice);
        // 70,000 rows: past 65,535 workgroups, the grid's second dimension (the hardware
        // default form at batch 64).
        let big = if choice == NormChoice::WorkgroupPerRow {
            70_000
        } else {
            1
        };
        for &(n, l, c, relu) in &[
            (33, 1, 128, true),
            (7, 20, 32, false),
            (5, 3, 3, true),
            (big, 1, 128, true),
        ] {
            check!(
                g,
                format!("group_norm {choice:?} n={n} l={l} c={c} relu={relu}"),
                gn_case,
                n,
                l,
                c,
                relu
            );
        }
    }
    g.set_norm_kernel(NormChoice::Auto);
}

// ---------------------------------------------------------------- element-wise family

fn elementwise_case<B: Backend>(be: &mut B, n: usize, t: usize, c: usize) -> Outs {
    let s = (n * 5 + t * 3 + c) as u64;
    let mut v = Vec::new();
    let x = be.upload(&rnd(s, n * t * c, -1.0, 1.0), &[n, t, c]);
    let x2 = be.upload(&rnd(s + 1, n * t * c, -1.0, 1.0), &[n, t, c]);
    let x3 = be.upload(&rnd(s + 2, n * t * c, -1.0, 1.0), &[n, t, c]);
    let r = be.relu_forward(&x);
    out(be, &mut v, "relu_forward", &r, Tol::Exact);
    let rb = be.relu_backward(&r, &x2);
    out(be, &mut v, "relu_backward", &rb, Tol::Exact);
    let a = be.add_forward(&x, &x2, false);
    out(be, &mut v, "add", &a, Tol::Exact);
    let ar = be.add_forward(&x, &x2, true);
    out(be, &mut v, "add_relu", &ar, Tol::Exact);
    let same = be.add_forward(&x, &x, true);
    out(be, &mut v, "add_same_input", &same, Tol::Exact);
    let an = be.add_n(&[&x, &x2, &x3]);
    out(be, &mut v, "add_n3", &an, reassociated(3, 1.0));
    let a1 = be.add_n(&[&x3]);
    out(be, &mut v, "add_n1", &a1, Tol::Exact);
    let up = be.upsample2_forward(&x);
    out(be, &mut v, "upsample2_forward", &up, Tol::Elem(1e-6));
    let dyu = be.upload(&rnd(s + 3, n * 2 * t * c, -1.0, 1.0), &[n, 2 * t, c]);
    let ub = be.upsample2_backward(&dyu);
    out(be, &mut v, "upsample2_backward", &ub, Tol::Elem(1e-6));
    let ls = be.last_step_forward(&x);
    out(be, &mut v, "last_step_forward", &ls, Tol::Exact);
    let lb = be.last_step_backward(&ls, t);
    out(be, &mut v, "last_step_backward", &lb, Tol::Exact);
    // Column ops on [n, t·c] views.
    let m1 = be.reshape(&x, &[n, t * c]);
    let m2 = be.upload(&rnd(s + 4, n * 3, -1.0, 1.0), &[n, 3]);
    let cc = be.concat_cols(&[&m1, &m2, &m1]);
    out(be, &mut v, "concat_cols", &cc, Tol::Exact);
    for (j, p) in be.split_cols(&cc, &[t * c, 3, t * c]).iter().enumerate() {
        out(be, &mut v, &format!("split_cols.{j}"), p, Tol::Exact);
    }
    let rr = be.repeat_rows(&m2, 6);
    out(be, &mut v, "repeat_rows", &rr, Tol::Exact);
    let dyr = be.upload(&rnd(s + 5, n * 6 * t * c, -1.0, 1.0), &[n * 6, t * c]);
    let sg = be.sum_row_groups(&dyr, 6);
    out(be, &mut v, "sum_row_groups", &sg, reassociated(6, 1.0));
    // dest_offsets on off[n, K·T·2], K = 3.
    let kk = 3;
    let off = be.upload(&rnd(s + 6, n * kk * t * 2, -30.0, 30.0), &[n, kk * t * 2]);
    let ctrs = be.upload(&rnd(s + 7, n * 2, -50.0, 50.0), &[n, 2]);
    let e = be.dest_offsets(&off, &ctrs, kk);
    // ctr − (ctr + off): fast math may fold it to −off, skipping the rounding of ctr + off.
    out(be, &mut v, "dest_offsets", &e, reassociated(2, 80.0));
    let z = be.zeros(&[n, 7]);
    out(be, &mut v, "zeros", &z, Tol::Exact);
    v
}

#[test]
fn elementwise_ops() {
    let g = &mut gpu();
    for &(n, t, c) in &[
        (1, 1, 1),
        (3, 5, 7),
        (0, 4, 8),
        (17, 20, 32),
        (40, 10, 128),
        (9, 2, 3),
    ] {
        check!(
            g,
            format!("elementwise n={n} t={t} c={c}"),
            elementwise_case,
            n,
            t,
            c
        );
    }
}

// ---------------------------------------------------------------- gathers and LaneConv

fn gather_case<B: Backend>(be: &mut B, rows: usize, src: usize, c: usize, nnz: usize) -> Outs {
    let s = (rows * 3 + src + c + nnz) as u64;
    let csr = rand_csr(s, rows, src, nnz);
    let tr = csr.transpose(src);
    let x = be.upload(&rnd(s + 1, src * c, -1.0, 1.0), &[src, c]);
    let (o, i) = (be.upload_idx(&csr.offsets), be.upload_idx(&csr.idx));
    let y = be.csr_gather_sum(&o, &i, rows, &x, None);
    let dy = be.upload(&rnd(s + 2, rows * c, -1.0, 1.0), &[rows, c]);
    let (to, ti) = (be.upload_idx(&tr.offsets), be.upload_idx(&tr.idx));
    let dx = be.csr_gather_sum(&to, &ti, src, &dy, None);
    let mut v = Vec::new();
    // Same summation order as the CPU (CSR order from zero): equal up to FMA-free rounding.
    out(be, &mut v, "gather", &y, Tol::Elem(1e-6));
    out(be, &mut v, "gather_transposed", &dx, Tol::Elem(1e-6));
    // pair_add: P pairs over b[rows], c[src].
    let p = nnz;
    let ib: Vec<u32> = csr.idx.iter().map(|&j| j % rows.max(1) as u32).collect();
    let a = be.upload(&rnd(s + 3, p * c, -1.0, 1.0), &[p, c]);
    let bb = be.upload(&rnd(s + 4, rows * c, -1.0, 1.0), &[rows, c]);
    let (ibd, icd) = (be.upload_idx(&ib), be.upload_idx(&csr.idx));
    let pa = be.pair_add(&a, &bb, &ibd, &x, &icd);
    out(be, &mut v, "pair_add", &pa, reassociated(3, 1.0));
    v
}

#[test]
fn csr_gather_sum_and_pair_add() {
    let g = &mut gpu();
    for &(rows, src, c, nnz) in &[
        (1, 1, 1, 1),
        (13, 9, 5, 40),
        (50, 60, 128, 300),
        (0, 5, 8, 0),
        (20, 20, 16, 0),
        (7, 3, 3, 2),
        (2000, 2000, 128, 6000),
    ] {
        check!(
            g,
            format!("gather rows={rows} src={src} c={c} nnz={nnz}"),
            gather_case,
            rows,
            src,
            c,
            nnz
        );
    }
}

fn lane_conv_case<B: Backend>(be: &mut B, m: usize, c: usize, nrel: usize) -> Outs {
    let s = (m * 3 + c + nrel) as u64;
    let x = be.upload(&rnd(s, m * c, -1.0, 1.0), &[m, c]);
    let mut ws = Vec::new();
    for r in 0..=nrel {
        ws.push(be.upload(&rnd(s + 10 + r as u64, c * c, -0.3, 0.3), &[c, c]));
    }
    let mut csrs = Vec::new();
    let mut trs = Vec::new();
    for r in 0..nrel {
        // Relation 1 is empty, as a far dilation often is.
        let nnz = if r == 1 { 0 } else { m + r * 3 };
        let csr = rand_csr(s + 100 + r as u64, m, m, nnz);
        trs.push(csr.transpose(m));
        csrs.push(csr);
    }
    let rels = be.lane_relations(&csrs, &trs, m, c);
    let wr: Vec<&B::T> = ws.iter().collect();
    let y = be.lane_conv_forward(&x, &wr, &rels);
    let dy = be.upload(&rnd(s + 1, m * c, -1.0, 1.0), &[m, c]);
    let LaneConvGrads { dx, dws } = be.lane_conv_backward(&x, &wr, &rels, &dy, DxInto::New);
    let mut v = Vec::new();
    out(be, &mut v, "y", &y, Tol::Rel(1e-5));
    out(be, &mut v, "dx", &dx.unwrap(), Tol::Rel(1e-5));
    for (r, dw) in dws.iter().enumerate() {
        out(be, &mut v, &format!("dw{r}"), dw, Tol::Rel(1e-5));
    }
    v
}

#[test]
fn lane_conv_forward_backward() {
    let g = &mut gpu();
    for &(m, c, nrel) in &[
        (1, 4, 2),
        (37, 16, 3),
        (300, 128, 4),
        (0, 8, 2),
        (500, 32, 14),
    ] {
        check!(
            g,
            format!("lane_conv m={m} c={c} rels={nrel}"),
            lane_conv_case,
            m,
            c,
            nrel
        );
    }
    // The stacked products Z = N × (relations·C) split into chunks of relations when they
    // would pass the binding limit: 300 nodes × 128 channels × 4 B = 150 KiB per relation,
    // so a 400 KiB limit gives chunks of 2 (the 5 stacked relations: 2 + 2 + 1), and a
    // 160 KiB limit one relation per chunk.
    for limit in [400 << 10, 160 << 10] {
        g.set_binding_limit(Some(limit));
        check!(
            g,
            format!("lane_conv m=300 c=128 rels=4, binding limit {limit} B"),
            lane_conv_case,
            300,
            128,
            4
        );
    }
    // The grouped products through the scalar tiled kernel (the vec4 one is Auto's at C = 128),
    // and a compact width that is not a multiple of 4 (scalar under Auto).
    for (choice, m, c, nrel) in [
        (GemmChoice::TiledScalar, 300, 128, 4),
        (GemmChoice::Auto, 200, 66, 3),
    ] {
        g.set_gemm_kernel(choice);
        let case = format!("lane_conv {choice:?} m={m} c={c} rels={nrel}");
        check!(g, case, lane_conv_case, m, c, nrel);
    }
    g.set_gemm_kernel(GemmChoice::Auto);
    // More row tiles than grid y holds (65,535 on a real batch of ~4M compact rows), here
    // rehearsed with a limit of 3: the tiles continue in grid z.
    g.set_grid_y_limit(Some(3));
    check!(
        g,
        "lane_conv m=300 c=128 rels=4, row tiles in grid z".to_string(),
        lane_conv_case,
        300,
        128,
        4
    );
    g.set_grid_y_limit(None);
    // A narrow model (C < 64) keeps the dense stacked layout; its chunks too: 500 nodes × 32
    // channels × 4 B = 62.5 KiB per relation, so 200 KiB gives chunks of 3 of the 15.
    g.set_binding_limit(Some(200 << 10));
    check!(
        g,
        "lane_conv m=500 c=32 rels=14, binding limit 200 KiB (dense layout)".to_string(),
        lane_conv_case,
        500,
        32,
        14
    );
    g.set_binding_limit(None);
}

// ---------------------------------------------------------------- limits

#[test]
fn too_large_a_tensor_is_a_clear_error() {
    let mut g = gpu();
    let lim = g.context().limits.max_storage_buffer_binding_size;
    let n = (lim / 4 + 1) as usize;
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| g.zeros(&[n, 1])));
    let msg = match r {
        Ok(_) => panic!("a tensor over the binding limit was accepted"),
        Err(e) => e.downcast_ref::<String>().cloned().unwrap_or_default(),
    };
    assert!(
        msg.contains("max_storage_buffer_binding_size") && msg.contains("zeros"),
        "{msg}"
    );
}

/// A batch's one upload: every tensor and index list comes back as given (empty lists too),
/// and a view at its offset feeds a kernel as a tensor of its own would (a gather over the
/// uploaded indices against the CPU).
#[test]
fn upload_batch_views_hold_each_part() {
    let g = &mut gpu();
    let mut r = ChaCha8Rng::seed_from_u64(7);
    let a: Vec<f32> = (0..37 * 3).map(|_| r.gen_range(-1.0..1.0)).collect();
    let b: Vec<f32> = (0..5).map(|_| r.gen_range(-1.0..1.0)).collect();
    let offsets: Vec<u32> = vec![0, 2, 2, 5];
    let idx: Vec<u32> = vec![4, 0, 36, 1, 1];
    let empty: Vec<u32> = Vec::new();
    let (ts, is) = g.upload_batch(&[(&a, &[37, 3]), (&b, &[5])], &[&offsets, &empty, &idx]);
    assert_eq!(g.download(&ts[0]), a);
    assert_eq!(g.download(&ts[1]), b);
    assert_eq!(g.shape(&ts[0]), &[37, 3]);
    assert_eq!(is[1].len(), 0);
    let y = g.csr_gather_sum(&is[0], &is[2], 3, &ts[0], None);
    let c = &mut CpuBackend::<f32>::new();
    let (ca, co, ci) = (
        c.upload(&a, &[37, 3]),
        c.upload_idx(&offsets),
        c.upload_idx(&idx),
    );
    let want = c.csr_gather_sum(&co, &ci, 3, &ca, None);
    assert_eq!(g.download(&y), c.download(&want));
}

// Groups of tests in submodules (this file stays under the size limit), one line each:
// the column-block products and the fused ReLU; the loss and Adam; the GEMM's tile shapes.
mod fused;
mod loss_adam;
mod tiles;
