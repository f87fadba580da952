//! The products on column blocks and the fused ReLU (`linear_blocks_*`, `linear_heads_*`,
//! `linear_relu_forward`, `linear_backward_relu_input`): GPU against the CPU element by
//! element, and against the unfused GPU ops they replace, bit for bit (the same products in
//! the same k order, only placed in other buffers or masked in the epilogue).

use super::{bit_identical, compare, out, Outs, Tol};
use crate::common::{gpu, rnd};
use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::gpu::{GemmChoice, GpuBackend};
use lanegcn::backend::prelude::*;
use lanegcn::backend::{DxInto, LinearGrads};

/// max(v, 0) of host values: a ReLU output both backends hold bit for bit.
fn relu_host(v: Vec<f32>) -> Vec<f32> {
    v.into_iter().map(|x| x.max(0.0)).collect()
}

fn relu_case<B: Backend>(be: &mut B, n: usize, i: usize, o: usize) -> Outs {
    let s = (n * 5 + i * 3 + o) as u64;
    let x = be.upload(&rnd(s, n * i, -1.0, 1.0), &[n, i]);
    let w = be.upload(&rnd(s + 1, o * i, -0.5, 0.5), &[o, i]);
    let b = be.upload(&rnd(s + 2, o, -1.0, 1.0), &[o]);
    let dy = be.upload(&rnd(s + 3, n * o, -1.0, 1.0), &[n, o]);
    let y = be.linear_relu_forward(&x, &w, Some(&b));
    // The consumer's backward on an x that is a ReLU's output (zeros included).
    let xr = be.upload(&relu_host(rnd(s + 4, n * i, -1.0, 1.0)), &[n, i]);
    let LinearGrads { dx, dw, db } = be.linear_backward_relu_input(&xr, &w, &dy, true);
    let mut v = Vec::new();
    out(be, &mut v, "y", &y, Tol::Rel(1e-5));
    out(be, &mut v, "dx", &dx.unwrap(), Tol::Rel(1e-5));
    out(be, &mut v, "dw", &dw, Tol::Rel(1e-5));
    out(be, &mut v, "db", &db.unwrap(), Tol::Rel(1e-5));
    v
}

fn same_bits(
    case: &str,
    be: &mut GpuBackend,
    a: &<GpuBackend as TensorOps>::T,
    b: &<GpuBackend as TensorOps>::T,
) {
    let (x, y) = (be.download(a), be.download(b));
    assert_eq!(be.shape(a), be.shape(b), "{case}: shapes");
    let same = x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits());
    assert!(
        same,
        "{case}: the fused GPU op differs from the unfused one"
    );
}

#[test]
fn linear_relu_fused() {
    let g = &mut gpu();
    for &(n, i, o) in &[
        (1, 2, 128),
        (37, 13, 29),
        (0, 5, 7),
        (300, 128, 128),
        (4100, 20, 36),
    ] {
        check!(
            g,
            format!("linear_relu n={n} i={i} o={o}"),
            relu_case,
            n,
            i,
            o
        );
        // Bit for bit the separate ops: linear then relu; linear_backward then relu_backward.
        let x = g.upload(&rnd(9, n * i, -1.0, 1.0), &[n, i]);
        let w = g.upload(&rnd(10, o * i, -0.5, 0.5), &[o, i]);
        let b = g.upload(&rnd(11, o, -1.0, 1.0), &[o]);
        let y = g.linear_relu_forward(&x, &w, Some(&b));
        let y0 = g.linear_forward(&x, &w, Some(&b));
        let y0 = g.relu_forward(&y0);
        same_bits("linear_relu_forward", g, &y, &y0);
        let wt = g.upload(&rnd(12, i * o, -0.5, 0.5), &[i, o]);
        let dy = g.upload(&rnd(13, n * i, -1.0, 1.0), &[n, i]);
        let dx = g
            .linear_backward_relu_input(&y, &wt, &dy, false)
            .dx
            .unwrap();
        let dx0 = g
            .linear_backward(&y, &wt, &dy, DxInto::New, false)
            .dx
            .unwrap();
        let dx0 = g.relu_backward(&y, &dx0);
        same_bits("linear_backward_relu_input", g, &dx, &dx0);
    }
}

/// Blocks of rows `rows[j]` × widths `ws[j]` on one w[o, Σws]; part 0's dx new, part 1's
/// added to an accumulator, the rest skipped.
fn blocks_case<B: Backend>(be: &mut B, rows: &[usize], ws: &[usize], o: usize) -> Outs {
    let wc: usize = ws.iter().sum();
    let s = (wc * 7 + o) as u64;
    let xs: Vec<B::T> = (0..ws.len())
        .map(|j| {
            be.upload(
                &rnd(s + j as u64, rows[j] * ws[j], -1.0, 1.0),
                &[rows[j], ws[j]],
            )
        })
        .collect();
    let dys: Vec<B::T> = (0..ws.len())
        .map(|j| {
            be.upload(
                &rnd(s + 10 + j as u64, rows[j] * o, -1.0, 1.0),
                &[rows[j], o],
            )
        })
        .collect();
    let w = be.upload(&rnd(s + 20, o * wc, -0.5, 0.5), &[o, wc]);
    let acc = be.upload(&rnd(s + 21, rows[1] * ws[1], -1.0, 1.0), &[rows[1], ws[1]]);
    let xr: Vec<&B::T> = xs.iter().collect();
    let dr: Vec<&B::T> = dys.iter().collect();
    let ys = be.linear_blocks_forward(&xr, &w);
    let intos = (0..ws.len())
        .map(|j| match j {
            0 => DxInto::New,
            1 => DxInto::Add(acc.clone()),
            _ => DxInto::Skip,
        })
        .collect();
    let (dxs, dw) = be.linear_blocks_backward(&xr, &w, &dr, intos);
    let mut v = Vec::new();
    for (j, y) in ys.iter().enumerate() {
        out(be, &mut v, &format!("y{j}"), y, Tol::Rel(1e-5));
    }
    for (j, dx) in dxs.iter().enumerate() {
        assert_eq!(dx.is_some(), j < 2, "dx {j} as asked");
        if let Some(dx) = dx {
            out(be, &mut v, &format!("dx{j}"), dx, Tol::Rel(1e-5));
        }
    }
    out(be, &mut v, "dw", &dw, Tol::Rel(1e-5));
    v
}

/// The GPU's blocks against split_cols + one linear per block + concat_cols, bit for bit.
fn blocks_vs_split(g: &mut GpuBackend, rows: &[usize], ws: &[usize], o: usize) {
    let wc: usize = ws.iter().sum();
    let xs: Vec<_> = (0..ws.len())
        .map(|j| {
            g.upload(
                &rnd(40 + j as u64, rows[j] * ws[j], -1.0, 1.0),
                &[rows[j], ws[j]],
            )
        })
        .collect();
    let dys: Vec<_> = (0..ws.len())
        .map(|j| g.upload(&rnd(50 + j as u64, rows[j] * o, -1.0, 1.0), &[rows[j], o]))
        .collect();
    let w = g.upload(&rnd(60, o * wc, -0.5, 0.5), &[o, wc]);
    let xr: Vec<_> = xs.iter().collect();
    let dr: Vec<_> = dys.iter().collect();
    let ys = g.linear_blocks_forward(&xr, &w);
    let intos = (0..ws.len()).map(|_| DxInto::New).collect();
    let (dxs, dw) = g.linear_blocks_backward(&xr, &w, &dr, intos);
    let parts = g.split_cols(&w, ws);
    let mut dws = Vec::new();
    for j in 0..ws.len() {
        let y0 = g.linear_forward(&xs[j], &parts[j], None);
        same_bits(&format!("block {j} y"), g, &ys[j], &y0);
        let gr = g.linear_backward(&xs[j], &parts[j], &dys[j], DxInto::New, false);
        same_bits(
            &format!("block {j} dx"),
            g,
            dxs[j].as_ref().unwrap(),
            &gr.dx.unwrap(),
        );
        dws.push(gr.dw);
    }
    let refs: Vec<_> = dws.iter().collect();
    let dw0 = g.concat_cols(&refs);
    same_bits("blocks dw", g, &dw, &dw0);
}

#[test]
fn linear_blocks_in_place() {
    let g = &mut gpu();
    let cases: &[(&[usize], &[usize], usize)] = &[
        (&[70, 33, 50], &[128, 128, 128], 128), // the Att's [d; q; z] at C = 128
        (&[9, 4, 0], &[5, 7, 3], 6),            // offsets and strides off 4, an empty block
        (&[4100, 10, 3000], &[16, 16, 16], 20), // thin kernel, split-K dw into columns
        (&[3000, 5, 2100], &[128, 64, 128], 128), // tiled split-K dw into columns
    ];
    for choice in [
        GemmChoice::Auto,
        GemmChoice::Tiled,
        GemmChoice::TiledScalar,
        GemmChoice::Small,
    ] {
        g.set_gemm_kernel(choice);
        for &(rows, ws, o) in cases {
            let case = format!("blocks {choice:?} rows={rows:?} widths={ws:?} o={o}");
            check!(g, case, blocks_case, rows, ws, o);
            blocks_vs_split(g, rows, ws, o);
        }
    }
    g.set_gemm_kernel(GemmChoice::Auto);
}

/// Heads of widths `os` on inputs [n, i], dx new for head 0, added for head 1, else skipped.
fn heads_case<B: Backend>(be: &mut B, n: usize, i: usize, os: &[usize]) -> Outs {
    let k = os.len();
    let total: usize = os.iter().sum();
    let s = (n * 3 + i + total) as u64;
    let xs: Vec<B::T> = (0..k)
        .map(|j| be.upload(&rnd(s + j as u64, n * i, -1.0, 1.0), &[n, i]))
        .collect();
    let ws: Vec<B::T> = (0..k)
        .map(|j| be.upload(&rnd(s + 10 + j as u64, os[j] * i, -0.5, 0.5), &[os[j], i]))
        .collect();
    let bs: Vec<B::T> = (0..k)
        .map(|j| be.upload(&rnd(s + 20 + j as u64, os[j], -1.0, 1.0), &[os[j]]))
        .collect();
    let dy = be.upload(&rnd(s + 30, n * total, -1.0, 1.0), &[n, total]);
    let acc = be.upload(&rnd(s + 31, n * i, -1.0, 1.0), &[n, i]);
    let xr: Vec<&B::T> = xs.iter().collect();
    let wr: Vec<&B::T> = ws.iter().collect();
    let br: Vec<&B::T> = bs.iter().collect();
    let y = be.linear_heads_forward(&xr, &wr, &br);
    let intos = (0..k)
        .map(|j| match j {
            0 => DxInto::New,
            1 => DxInto::Add(acc.clone()),
            _ => DxInto::Skip,
        })
        .collect();
    let g = be.linear_heads_backward(&xr, &wr, &dy, intos);
    let mut v = Vec::new();
    out(be, &mut v, "y", &y, Tol::Rel(1e-5));
    for (j, gj) in g.iter().enumerate() {
        assert_eq!(gj.dx.is_some(), j < 2, "dx {j} as asked");
        if let Some(dx) = &gj.dx {
            out(be, &mut v, &format!("dx{j}"), dx, Tol::Rel(1e-5));
        }
        out(be, &mut v, &format!("dw{j}"), &gj.dw, Tol::Rel(1e-5));
        out(
            be,
            &mut v,
            &format!("db{j}"),
            gj.db.as_ref().unwrap(),
            Tol::Rel(1e-5),
        );
    }
    v
}

/// The GPU's heads against one linear per head + concat_cols (forward) and split_cols + one
/// linear backward per head, bit for bit.
fn heads_vs_concat(g: &mut GpuBackend, n: usize, i: usize, os: &[usize]) {
    let k = os.len();
    let xs: Vec<_> = (0..k)
        .map(|j| g.upload(&rnd(70 + j as u64, n * i, -1.0, 1.0), &[n, i]))
        .collect();
    let ws: Vec<_> = (0..k)
        .map(|j| g.upload(&rnd(80 + j as u64, os[j] * i, -0.5, 0.5), &[os[j], i]))
        .collect();
    let bs: Vec<_> = (0..k)
        .map(|j| g.upload(&rnd(90 + j as u64, os[j], -1.0, 1.0), &[os[j]]))
        .collect();
    let total: usize = os.iter().sum();
    let dy = g.upload(&rnd(99, n * total, -1.0, 1.0), &[n, total]);
    let (xr, wr, br): (Vec<_>, Vec<_>, Vec<_>) = (
        xs.iter().collect(),
        ws.iter().collect(),
        bs.iter().collect(),
    );
    let y = g.linear_heads_forward(&xr, &wr, &br);
    let ys: Vec<_> = (0..k)
        .map(|j| g.linear_forward(&xs[j], &ws[j], Some(&bs[j])))
        .collect();
    let refs: Vec<_> = ys.iter().collect();
    let y0 = g.concat_cols(&refs);
    same_bits("heads y", g, &y, &y0);
    let intos = (0..k).map(|_| DxInto::New).collect();
    let gr = g.linear_heads_backward(&xr, &wr, &dy, intos);
    let dys = g.split_cols(&dy, os);
    for j in 0..k {
        let g0 = g.linear_backward(&xs[j], &ws[j], &dys[j], DxInto::New, true);
        same_bits(
            &format!("head {j} dx"),
            g,
            gr[j].dx.as_ref().unwrap(),
            &g0.dx.unwrap(),
        );
        same_bits(&format!("head {j} dw"), g, &gr[j].dw, &g0.dw);
        same_bits(
            &format!("head {j} db"),
            g,
            gr[j].db.as_ref().unwrap(),
            &g0.db.unwrap(),
        );
    }
}

#[test]
fn linear_heads_in_place() {
    let g = &mut gpu();
    let cases: &[(usize, usize, &[usize])] = &[
        (60, 128, &[60; 6]),   // the header's six heads at batch 2
        (7, 5, &[3, 5, 2]),    // column offsets and widths off 4
        (0, 4, &[4, 4]),       // no rows
        (2500, 36, &[60, 60]), // split-K dw from a column block of dy
    ];
    for choice in [GemmChoice::Auto, GemmChoice::TiledScalar, GemmChoice::Small] {
        g.set_gemm_kernel(choice);
        for &(n, i, os) in cases {
            check!(
                g,
                format!("heads {choice:?} n={n} i={i} os={os:?}"),
                heads_case,
                n,
                i,
                os
            );
            heads_vs_concat(g, n, i, os);
        }
    }
    g.set_gemm_kernel(GemmChoice::Auto);
}

/// The heads' bias gradients as column-block jobs of the deferred queue (each head's block of
/// one column sum over dy): written straight into their destinations, views of one gradient
/// arena, with no copy and nothing recorded early, and bit for bit what the immediate column
/// sums and copies give.
#[test]
fn heads_bias_gradients_summed_in_place() {
    let cases: &[(usize, usize, &[usize])] = &[
        (60, 128, &[60; 6]),
        (7, 5, &[3, 5, 2]),
        (2500, 36, &[60, 60]),
    ];
    for &(n, i, os) in cases {
        let run = |defer: bool| {
            let g = &mut gpu();
            g.set_deferred_reductions(defer);
            let k = os.len();
            let total: usize = os.iter().sum();
            let xs: Vec<_> = (0..k)
                .map(|j| g.upload(&rnd(40 + j as u64, n * i, -1.0, 1.0), &[n, i]))
                .collect();
            // The parameters as one arena (w0, b0, w1, b1, ...), as the model lays them out.
            let host: Vec<Vec<f32>> = (0..k)
                .flat_map(|j| [rnd(50 + j as u64, os[j] * i, -0.5, 0.5), vec![0.0; os[j]]])
                .collect();
            let shapes: Vec<Vec<usize>> =
                (0..k).flat_map(|j| [vec![os[j], i], vec![os[j]]]).collect();
            let data: Vec<&[f32]> = host.iter().map(|h| h.as_slice()).collect();
            let order: Vec<usize> = (0..2 * k).collect();
            let params = g.upload_arena(&data, &shapes, &order);
            let ws: Vec<_> = params.iter().step_by(2).cloned().collect();
            let dy = g.upload(&rnd(60, n * total, -1.0, 1.0), &[n, total]);
            let dests = g.grad_arena(&params).expect("a gradient arena");
            g.write_grads_into(dests.iter().cloned().map(Some).collect());
            let (xr, wr): (Vec<_>, Vec<_>) = (xs.iter().collect(), ws.iter().collect());
            let c0 = g.counters();
            let gr = g.linear_heads_backward(&xr, &wr, &dy, (0..k).map(|_| DxInto::New).collect());
            let c1 = g.counters();
            let (copies, flushes) = (
                c1.copies - c0.copies,
                c1.deferred_flushes - c0.deferred_flushes,
            );
            let mut bits = Vec::new();
            for j in 0..k {
                let db = g.download(gr[j].db.as_ref().unwrap());
                assert_eq!(
                    db,
                    g.download(&dests[2 * j + 1]),
                    "head {j}: db is its destination"
                );
                bits.push(db.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
            }
            (bits, copies, flushes)
        };
        let (on, copies_on, flushes_on) = run(true);
        let (off, copies_off, _) = run(false);
        let case = format!("n={n} i={i} os={os:?}");
        assert_eq!(on, off, "{case}: bias gradients with deferral on and off");
        assert_eq!(copies_on, 0, "{case}: copies with the sums in place");
        assert_eq!(
            flushes_on, 0,
            "{case}: the sums stay queued through the backward"
        );
        assert_eq!(
            copies_off as usize,
            os.len(),
            "{case}: one copy per head when not deferring"
        );
    }
}
