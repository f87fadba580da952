//! The tiled GEMM's tile shapes (64 × 64, 64 × 32, 128 × 64, 64 × 128), each forced with vec4
//! and with scalar accesses, on every product the model launches: GPU against the CPU element
//! by element, and against the 64 × 64 kernel (and `gemm_small`, which Auto ran before the
//! 64 × 32 tile) bit for bit: every tile sums each output over k ascending in one invocation,
//! so the tile shape must not change a bit. Shapes off the tiles (partial edge tiles, M, N
//! and K off the tile sizes and off 4), offsets and row strides (column blocks read and written
//! in place), the fused epilogues (accumulate, bias, ReLU, ReLU mask), split-K, and the grouped
//! LaneConv products (row tiles, rows through an index, K ranges).

use super::{bit_identical, compare, conv_case, lane_conv_case, linear_case, out, Outs, Tol};
use crate::common::{gpu, rnd};
use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::gpu::{GemmChoice, GemmTile, GpuBackend};
use lanegcn::backend::prelude::*;
use lanegcn::backend::{DxInto, LinearGrads};

/// Every tile shape, vec4 (where the shape allows) and scalar.
fn forced() -> Vec<GemmChoice> {
    GemmTile::ALL
        .into_iter()
        .flat_map(|tile| {
            [false, true]
                .into_iter()
                .map(move |scalar| GemmChoice::Tile { tile, scalar })
        })
        .collect()
}

/// `f` on the CPU, then on the GPU under the 64 × 64 kernel and under every forced tile (and
/// `gemm_small` and Auto where `small`): each against the CPU, each bit for bit against the
/// 64 × 64 kernel's outputs, and each repeated bit for bit.
fn every_tile(g: &mut GpuBackend, case: &str, small: bool, f: &dyn Fn(&mut dyn Runner) -> Outs) {
    let cpu = f(&mut CpuBackend::<f32>::new());
    g.set_gemm_kernel(GemmChoice::Tiled);
    let base = f(g);
    compare(&format!("{case} 64x64"), &cpu, &base);
    let mut choices = forced();
    if small {
        choices.extend([GemmChoice::Small, GemmChoice::Auto]);
    }
    for choice in choices {
        g.set_gemm_kernel(choice);
        let name = format!("{case} {choice:?}");
        let a = f(g);
        let b = f(g);
        compare(&name, &cpu, &a);
        bit_identical(&name, &a, &b);
        bit_identical(&format!("{name} against 64x64"), &base, &a);
    }
    g.set_gemm_kernel(GemmChoice::Auto);
}

/// A backend the cases run on (the CPU twin or the GPU), as a trait object.
trait Runner {
    fn run(&mut self, case: &Case) -> Outs;
}

impl<B: Backend> Runner for B {
    fn run(&mut self, case: &Case) -> Outs {
        match *case {
            Case::Linear(n, i, o, bias) => linear_case(self, n, i, o, bias),
            Case::Placed(n, i, o) => placed_case(self, n, i, o),
            Case::Conv(d) => conv_case(self, d),
            Case::Lane(m, c, r) => lane_conv_case(self, m, c, r),
        }
    }
}

enum Case {
    Linear(usize, usize, usize, bool),
    Placed(usize, usize, usize),
    Conv((usize, usize, usize, usize, usize, usize)),
    Lane(usize, usize, usize),
}

/// The products on column blocks and the fused epilogues: the Att's blocks (B read at a column
/// offset, dw written at a column offset with a row stride, dx accumulated), the heads (C
/// written at a column offset with bias, dy read at a column offset), the fused ReLU and the
/// ReLU mask of its backward.
fn placed_case<B: Backend>(be: &mut B, n: usize, i: usize, o: usize) -> Outs {
    let s = (n * 11 + i * 5 + o) as u64;
    let (i0, i1) = (i, i / 2 + 3);
    let x0 = be.upload(&rnd(s, n * i0, -1.0, 1.0), &[n, i0]);
    let x1 = be.upload(&rnd(s + 1, n * i1, -1.0, 1.0), &[n, i1]);
    let w = be.upload(&rnd(s + 2, o * (i0 + i1), -0.5, 0.5), &[o, i0 + i1]);
    let dy0 = be.upload(&rnd(s + 3, n * o, -1.0, 1.0), &[n, o]);
    let dy1 = be.upload(&rnd(s + 4, n * o, -1.0, 1.0), &[n, o]);
    let acc = be.upload(&rnd(s + 5, n * i1, -1.0, 1.0), &[n, i1]);
    let mut v = Vec::new();
    let ys = be.linear_blocks_forward(&[&x0, &x1], &w);
    for (j, y) in ys.iter().enumerate() {
        out(be, &mut v, &format!("blocks y{j}"), y, Tol::Rel(1e-5));
    }
    let (dxs, dw) = be.linear_blocks_backward(
        &[&x0, &x1],
        &w,
        &[&dy0, &dy1],
        vec![DxInto::New, DxInto::Add(acc)],
    );
    for (j, dx) in dxs.iter().enumerate() {
        out(
            be,
            &mut v,
            &format!("blocks dx{j}"),
            dx.as_ref().unwrap(),
            Tol::Rel(1e-5),
        );
    }
    out(be, &mut v, "blocks dw", &dw, Tol::Rel(1e-5));
    // Two heads of o and o / 2 + 1 columns on x0.
    let o1 = o / 2 + 1;
    let w0 = be.upload(&rnd(s + 6, o * i0, -0.5, 0.5), &[o, i0]);
    let w1 = be.upload(&rnd(s + 7, o1 * i0, -0.5, 0.5), &[o1, i0]);
    let b0 = be.upload(&rnd(s + 8, o, -1.0, 1.0), &[o]);
    let b1 = be.upload(&rnd(s + 9, o1, -1.0, 1.0), &[o1]);
    let y = be.linear_heads_forward(&[&x0, &x0], &[&w0, &w1], &[&b0, &b1]);
    out(be, &mut v, "heads y", &y, Tol::Rel(1e-5));
    let dyh = be.upload(&rnd(s + 10, n * (o + o1), -1.0, 1.0), &[n, o + o1]);
    let gh = be.linear_heads_backward(
        &[&x0, &x0],
        &[&w0, &w1],
        &dyh,
        vec![DxInto::New, DxInto::New],
    );
    for (j, gj) in gh.iter().enumerate() {
        out(
            be,
            &mut v,
            &format!("heads dx{j}"),
            gj.dx.as_ref().unwrap(),
            Tol::Rel(1e-5),
        );
        out(be, &mut v, &format!("heads dw{j}"), &gj.dw, Tol::Rel(1e-5));
    }
    // The fused ReLU, and the mask of a ReLU'd input in the dx product's epilogue.
    let yr = be.linear_relu_forward(&x0, &w0, Some(&b0));
    out(be, &mut v, "relu y", &yr, Tol::Rel(1e-5));
    let xr: Vec<f32> = rnd(s + 11, n * i0, -1.0, 1.0)
        .into_iter()
        .map(|x| x.max(0.0))
        .collect();
    let xr = be.upload(&xr, &[n, i0]);
    let LinearGrads { dx, dw, .. } = be.linear_backward_relu_input(&xr, &w0, &dy0, true);
    out(be, &mut v, "relu-input dx", &dx.unwrap(), Tol::Rel(1e-5));
    out(be, &mut v, "relu-input dw", &dw, Tol::Rel(1e-5));
    v
}

#[test]
fn tiles_linear_products() {
    let g = &mut gpu();
    for &(n, i, o, bias) in &[
        (5, 3, 7, true),        // everything below one tile and below 4
        (77, 20, 20, true),     // K off 16, N off 8
        (300, 96, 32, true),    // ActorNet's 32-channel conv product (N = 32)
        (130, 61, 30, false),   // strides and N off 4, partial tiles
        (257, 7, 36, false),    // K below a k step
        (1000, 128, 128, true), // rows off 128, the LaneConv-width product
        (70, 384, 128, true),   // ActorNet's im2col product
        (2100, 36, 40, true),   // split-K dw
    ] {
        let case = Case::Linear(n, i, o, bias);
        let name = format!("tiles linear n={n} i={i} o={o} bias={bias}");
        every_tile(g, &name, true, &|r| r.run(&case));
    }
}

#[test]
fn tiles_placed_products_and_epilogues() {
    let g = &mut gpu();
    for &(n, i, o) in &[(9, 5, 6), (150, 128, 128), (70, 33, 30), (2500, 36, 60)] {
        let case = Case::Placed(n, i, o);
        let name = format!("tiles placed n={n} i={i} o={o}");
        every_tile(g, &name, true, &|r| r.run(&case));
    }
}

#[test]
fn tiles_conv_and_lane_conv() {
    let g = &mut gpu();
    // ActorNet's convs at 32 channels (rows = actors × 20), a stride-2 one off the tiles.
    for d in [(60, 20, 32, 32, 3, 1), (7, 20, 3, 32, 3, 2)] {
        let case = Case::Conv(d);
        every_tile(g, &format!("tiles conv {d:?}"), true, &|r| r.run(&case));
    }
    // The grouped products (C = 128: row tiles with rows through the index, K ranges), a
    // compact width off 4, and the dense layout (C = 32: N × g·C).
    for (m, c, r) in [(300, 128, 4), (200, 66, 3), (500, 32, 6)] {
        let case = Case::Lane(m, c, r);
        every_tile(
            g,
            &format!("tiles lane_conv m={m} c={c} rels={r}"),
            false,
            &|x| x.run(&case),
        );
    }
    // Row tiles past grid y continue in grid z, for every tile that takes row tiles.
    g.set_grid_y_limit(Some(3));
    let case = Case::Lane(300, 128, 4);
    every_tile(g, "tiles lane_conv row tiles in grid z", false, &|x| {
        x.run(&case)
    });
    g.set_grid_y_limit(None);
}

/// Which tile each family runs under Auto, read from the per-kernel counters
/// (`matmul/gemm_vec4 64x32`, …): 64 × 32 at N = 32, 64 × 64 at 128 columns over few rows,
/// 128 × 64 over many rows where the device grants its 24 KiB (and 64 × 64 where not), and
/// `gemm_small` at K = 2.
#[test]
fn tiles_auto_picks_per_family() {
    let g = &mut gpu();
    g.set_gemm_kernel(GemmChoice::Auto);
    let big = {
        let l = g.limits().clone();
        l.max_compute_workgroup_storage_size >= 24 << 10
            && l.max_compute_invocations_per_workgroup >= 128
            && l.max_compute_workgroup_size_x >= 128
    };
    let wide = if big {
        "gemm_vec4 128x64"
    } else {
        "gemm_vec4 64x64"
    };
    for (n, i, o, want) in [
        (300, 96, 32, "gemm_vec4 64x32"),
        (300, 128, 128, "gemm_vec4 64x64"),
        (33_000, 128, 128, wide),
    ] {
        let x = g.upload(&rnd(1, n * i, -1.0, 1.0), &[n, i]);
        let w = g.upload(&rnd(2, o * i, -1.0, 1.0), &[o, i]);
        let before = g.counters();
        let _y = g.linear_forward(&x, &w, None);
        let d = g.counters().delta(&before);
        let ran: Vec<&str> = d
            .families
            .iter()
            .filter(|f| f.family.starts_with("matmul/") && f.dispatches > 0)
            .map(|f| f.family.trim_start_matches("matmul/"))
            .collect();
        assert_eq!(ran, [want], "{n} × {i} → {o}");
        let fl: f64 = d
            .families
            .iter()
            .filter(|f| f.family.starts_with("matmul/"))
            .map(|f| f.flops)
            .sum();
        assert_eq!(
            fl,
            2.0 * (n * i * o) as f64,
            "the tile's row counts the product's FLOPs"
        );
    }
}
