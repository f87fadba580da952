//! The backwards with an accumulator (`DxInto::Add`, and `acc` of `group_norm_backward` and
//! `csr_gather_sum`): a backward that adds its input gradient into the gradient collected so
//! far (the tape's accumulation for inputs with several uses).
//! On every backend each must give exactly what the unfused form gives, `add_n(&[acc, dx])`,
//! bit for bit, so folding the add into the GPU's GEMM, col2im, GroupNorm and gather
//! epilogues changes no number. An accumulator that another tensor still references must be
//! left untouched (copy on write). The GPU's results are also compared with the CPU's, element
//! by element. With no adapter the tests fail (CI installs Mesa lavapipe): they never skip.

use crate::common;

use common::{gpu, rand_csr, rnd};
use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::{Backend, DxInto};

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
                let g = be.linear_backward(&x, &w, &dy, DxInto::Add(acc), true);
                // dw and db are those of the unfused form.
                let g2 = be.linear_backward(&x, &w, &dy, DxInto::Skip, true);
                assert!(g2.dx.is_none(), "linear: dx skipped");
                assert_eq!(be.download(&g.dw), be.download(&g2.dw), "linear dw");
                assert_eq!(
                    be.download(&g.db.unwrap()),
                    be.download(&g2.db.unwrap()),
                    "db"
                );
                g.dx.expect("linear: dx added")
            },
            &|be| {
                be.linear_backward(&x, &w, &dy, DxInto::New, false)
                    .dx
                    .unwrap()
            },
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
            &|be, acc| {
                let g = be.linear_backward(&x, &w, &dy, DxInto::Add(acc), false);
                g.dx.unwrap()
            },
            &|be| {
                be.linear_backward(&x, &w, &dy, DxInto::New, false)
                    .dx
                    .unwrap()
            },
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
            &|be, acc| {
                let g = be.conv1d_backward(&x, &w, &dy, stride, DxInto::Add(acc));
                g.dx.unwrap()
            },
            &|be| {
                let g = be.conv1d_backward(&x, &w, &dy, stride, DxInto::New);
                g.dx.unwrap()
            },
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
                let g = be.group_norm_backward(&x, &gm, &st, &y, &dy, relu, Some(acc), false);
                let g2 = be.group_norm_backward(&x, &gm, &st, &y, &dy, relu, None, false);
                assert_eq!(
                    be.download(&g.dgamma),
                    be.download(&g2.dgamma),
                    "group_norm dγ"
                );
                assert_eq!(
                    be.download(&g.dbeta),
                    be.download(&g2.dbeta),
                    "group_norm dβ"
                );
                g.dx
            },
            &|be| {
                be.group_norm_backward(&x, &gm, &st, &y, &dy, relu, None, false)
                    .dx
            },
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
            &|be, acc| be.csr_gather_sum(&o, &i, rows, &dy, Some(acc)),
            &|be| be.csr_gather_sum(&o, &i, rows, &dy, None),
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
                let g = be.lane_conv_backward(&x, &wr, &rels, &dy, DxInto::Add(acc));
                let g2 = be.lane_conv_backward(&x, &wr, &rels, &dy, DxInto::Skip);
                assert!(g2.dx.is_none(), "lane_conv: dx skipped");
                for (a, b) in g.dws.iter().zip(&g2.dws) {
                    assert_eq!(be.download(a), be.download(b), "lane_conv dW");
                }
                g.dx.expect("lane_conv: dx added")
            },
            &|be| {
                let g = be.lane_conv_backward(&x, &wr, &rels, &dy, DxInto::New);
                g.dx.unwrap()
            },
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
