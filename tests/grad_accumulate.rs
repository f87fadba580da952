//! The `*_backward_add` / `csr_gather_sum_add` ops: a backward that adds its input gradient
//! into the gradient collected so far (the tape's accumulation for inputs with several uses).
//! On every backend each must give exactly what the unfused form gives, `add_n(&[acc, dx])`,
//! bit for bit, so folding the add into the GPU's GEMM, col2im, GroupNorm and gather
//! epilogues changes no number. An accumulator that another tensor still references must be
//! left untouched (copy on write). The GPU's results are also compared with the CPU's, element
//! by element. With no adapter the tests fail (CI installs Mesa lavapipe): they never skip.

mod common;

use common::{gpu, rand_csr, rnd};
use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::Backend;

/// One case's outputs: (name, fused result, unfused result, the shared accumulator's values
/// read after the fused op, the accumulator's values before it).
type Row = (String, Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>);
type Case = Vec<Row>;

/// Run `fused(acc)` twice: once with a sole-owner accumulator, once with one whose clone is
/// kept (it must survive unchanged); compare with `add_n(acc, unfused())`.
fn run<B: Backend>(
    be: &mut B,
    name: &str,
    shape: &[usize],
    seed: u64,
    fused: &dyn Fn(&mut B, B::T) -> B::T,
    unfused: &dyn Fn(&mut B) -> B::T,
) -> Case {
    let n: usize = shape.iter().product();
    let acc0 = rnd(seed, n, -2.0, 2.0);
    let want = {
        let a = be.upload(&acc0, shape);
        let d = unfused(be);
        let s = be.add_n(&[&a, &d]);
        be.download(&s)
    };
    let sole = {
        let a = be.upload(&acc0, shape);
        let r = fused(be, a);
        assert_eq!(be.shape(&r), shape, "{name}: result shape");
        be.download(&r)
    };
    let a = be.upload(&acc0, shape);
    let keep = a.clone();
    let r = fused(be, a);
    let shared = be.download(&r);
    let kept = be.download(&keep);
    assert_eq!(
        sole.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        shared.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        "{name}: a shared accumulator gives another result"
    );
    vec![(name.to_string(), sole, want, kept, acc0)]
}

fn cases<B: Backend>(be: &mut B) -> Case {
    let mut out = Case::new();
    // linear: 70 rows (off the 64-row tile) × 128 → 96; and a thin one (the gemm_small path).
    for &(n, i, o) in &[(70usize, 128usize, 96usize), (9, 2, 16), (300, 64, 64)] {
        let s = (n + i + o) as u64;
        let x = be.upload(&rnd(s, n * i, -1.0, 1.0), &[n, i]);
        let w = be.upload(&rnd(s + 1, o * i, -0.5, 0.5), &[o, i]);
        let dy = be.upload(&rnd(s + 2, n * o, -1.0, 1.0), &[n, o]);
        out.extend(run(
            be,
            &format!("linear {n}x{i}->{o}"),
            &[n, i],
            s + 3,
            &|be, acc| {
                let (dx, dw, db) = be.linear_backward_add(&x, &w, &dy, acc, true);
                // dw and db are those of the unfused form.
                let (_, dw2, db2) = be.linear_backward(&x, &w, &dy, false, true);
                assert_eq!(be.download(&dw), be.download(&dw2), "linear dw");
                assert_eq!(be.download(&db.unwrap()), be.download(&db2.unwrap()), "db");
                dx
            },
            &|be| be.linear_backward(&x, &w, &dy, true, false).0.unwrap(),
        ));
    }
    // A long reduction (k = 4096 rows into dx of 8 columns: split-K on the GPU).
    {
        let (n, i, o) = (40usize, 8usize, 4096usize);
        let x = be.upload(&rnd(7, n * i, -1.0, 1.0), &[n, i]);
        let w = be.upload(&rnd(8, o * i, -0.5, 0.5), &[o, i]);
        let dy = be.upload(&rnd(9, n * o, -1.0, 1.0), &[n, o]);
        out.extend(run(
            be,
            "linear split-K",
            &[n, i],
            10,
            &|be, acc| be.linear_backward_add(&x, &w, &dy, acc, false).0,
            &|be| be.linear_backward(&x, &w, &dy, true, false).0.unwrap(),
        ));
    }
    // conv1d, stride 1 and 2.
    for &(n, t, ci, co, stride) in &[
        (5usize, 20usize, 32usize, 32usize, 1usize),
        (3, 10, 8, 16, 2),
    ] {
        let s = (n * t + ci + co + stride) as u64;
        let x = be.upload(&rnd(s, n * t * ci, -1.0, 1.0), &[n, t, ci]);
        let w = be.upload(&rnd(s + 1, co * ci * 3, -0.5, 0.5), &[co, ci, 3]);
        let to = t.div_ceil(stride);
        let dy = be.upload(&rnd(s + 2, n * to * co, -1.0, 1.0), &[n, to, co]);
        out.extend(run(
            be,
            &format!("conv1d stride {stride}"),
            &[n, t, ci],
            s + 3,
            &|be, acc| be.conv1d_backward_add(&x, &w, &dy, stride, acc).0,
            &|be| be.conv1d_backward(&x, &w, &dy, stride, true).0.unwrap(),
        ));
    }
    // GroupNorm on 128-wide rows (one thread per row) and on conv maps (a workgroup per row),
    // with and without the ReLU mask.
    for &(n, l, c, relu) in &[(50usize, 1usize, 128usize, true), (6, 20, 32, false)] {
        let s = (n + l + c) as u64;
        let x = be.upload(&rnd(s, n * l * c, -2.0, 3.0), &[n, l * c]);
        let gm = be.upload(&rnd(s + 1, c, 0.5, 1.5), &[c]);
        let bt = be.upload(&rnd(s + 2, c, -0.5, 0.5), &[c]);
        let dy = be.upload(&rnd(s + 3, n * l * c, -1.0, 1.0), &[n, l * c]);
        let (y, st) = be.group_norm_forward(&x, &gm, &bt, None, relu);
        out.extend(run(
            be,
            &format!("group_norm {n}x{l}x{c} relu={relu}"),
            &[n, l * c],
            s + 4,
            &|be, acc| {
                let (dx, dg, db) = be.group_norm_backward_add(&x, &gm, &st, &y, &dy, relu, acc);
                let (_, dg2, db2) = be.group_norm_backward(&x, &gm, &st, &y, &dy, relu);
                assert_eq!(be.download(&dg), be.download(&dg2), "group_norm dγ");
                assert_eq!(be.download(&db), be.download(&db2), "group_norm dβ");
                dx
            },
            &|be| be.group_norm_backward(&x, &gm, &st, &y, &dy, relu).0,
        ));
    }
    // The gather-sum's backward (transposed CSR).
    {
        let (rows, src, c) = (200usize, 150usize, 128usize);
        let csr = rand_csr(20, rows, src, 700);
        let (o, i) = (be.upload_idx(&csr.offsets), be.upload_idx(&csr.idx));
        let dy = be.upload(&rnd(21, src * c, -1.0, 1.0), &[src, c]);
        out.extend(run(
            be,
            "csr_gather_sum",
            &[rows, c],
            22,
            &|be, acc| be.csr_gather_sum_add(&o, &i, rows, &dy, acc),
            &|be| be.csr_gather_sum(&o, &i, rows, &dy),
        ));
    }
    out.extend(lane_conv_case(be));
    out
}

/// LaneConv: 5 relations, one of them empty.
fn lane_conv_case<B: Backend>(be: &mut B) -> Case {
    let mut out = Case::new();
    {
        let (m, c, nrel) = (300usize, 128usize, 5usize);
        let x = be.upload(&rnd(30, m * c, -1.0, 1.0), &[m, c]);
        let ws: Vec<B::T> = (0..=nrel)
            .map(|r| be.upload(&rnd(31 + r as u64, c * c, -0.3, 0.3), &[c, c]))
            .collect();
        let (mut fwd, mut bwd) = (Vec::new(), Vec::new());
        for r in 0..nrel {
            let csr = rand_csr(40 + r as u64, m, m, if r == 1 { 0 } else { m + 5 * r });
            bwd.push(csr.transpose(m));
            fwd.push(csr);
        }
        let rels = be.lane_relations(&fwd, &bwd, m, c);
        let wr: Vec<&B::T> = ws.iter().collect();
        let dy = be.upload(&rnd(50, m * c, -1.0, 1.0), &[m, c]);
        out.extend(run(
            be,
            "lane_conv",
            &[m, c],
            51,
            &|be, acc| {
                let (dx, dws) = be.lane_conv_backward_add(&x, &wr, &rels, &dy, acc);
                let (_, dws2) = be.lane_conv_backward(&x, &wr, &rels, &dy, false);
                for (a, b) in dws.iter().zip(&dws2) {
                    assert_eq!(be.download(a), be.download(b), "lane_conv dW");
                }
                dx
            },
            &|be| be.lane_conv_backward(&x, &wr, &rels, &dy, true).0.unwrap(),
        ));
    }
    out
}

fn check_exact(backend: &str, cs: &[Row]) {
    for (name, fused, unfused, kept, acc0) in cs {
        for (j, (a, b)) in fused.iter().zip(unfused).enumerate() {
            assert_eq!(
                a.to_bits(),
                b.to_bits(),
                "{backend} {name} [{j}]: fused {a} vs acc + dx {b}"
            );
        }
        assert_eq!(
            kept, acc0,
            "{backend} {name}: a shared accumulator was written"
        );
        eprintln!("{backend} {name}: {} values bit-identical", fused.len());
    }
}

#[test]
fn cpu_fused_accumulation_equals_add_n() {
    check_exact("cpu", &cases(&mut CpuBackend::<f32>::new()));
}

#[test]
fn gpu_fused_accumulation_equals_add_n_and_the_cpu() {
    let g = &mut gpu();
    let gc = cases(g);
    check_exact("gpu", &gc);
    // Against the CPU: |gpu − cpu| ≤ 1e-5·max|cpu| + 1e-6 (products summed in another order).
    let cc = cases(&mut CpuBackend::<f32>::new());
    for ((name, g, ..), (_, c, ..)) in gc.iter().zip(&cc) {
        let maxc = c.iter().fold(0f32, |a, &b| a.max(b.abs()));
        for (j, (a, b)) in g.iter().zip(c).enumerate() {
            let err = (a - b).abs();
            assert!(
                err <= 1e-5 * maxc + 1e-6,
                "{name} [{j}]: gpu {a} vs cpu {b} (|d| {err:e}, max|cpu| {maxc})"
            );
        }
    }
    // LaneConv with its relations in chunks (a lowered binding limit): the chunks are summed
    // first, then added, so the result is still acc + dx bit for bit.
    g.set_binding_limit(Some(400 << 10));
    let chunked = lane_conv_case(g);
    g.set_binding_limit(None);
    check_exact("gpu, chunked relations", &chunked);
}
