//! Per-kernel-family GPU benchmarks, forward + backward, at LaneGCN shapes (C = 128).
//! On a hardware adapter: ~48k lane nodes / ~1000 actors (batch 32); on a software adapter
//! (lavapipe) the sizes shrink ~12× so a run takes a minute. Criterion's throughput is set to
//! the FLOP count (matrix products: read "elem/s" as FLOP/s) or to the bytes moved (memory-bound
//! ops: B/s). Each iteration ends with `sync()`, so it times submission + GPU execution.
//! With timestamp queries, a per-kernel GPU-time table follows the criterion output.
//!
//! Run: `cargo bench --bench gpu_kernels` (`WGPU_ADAPTER_NAME=llvmpipe` to pick lavapipe);
//! `cargo bench --bench gpu_kernels -- gemm/` runs only the GEMM shape families, which also
//! print a GFLOP/s table (wall time over synced repeats, so it includes submission).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use lanegcn::backend::gpu::{GemmChoice, GemmTile, GpuBackend, NormChoice};
use lanegcn::backend::prelude::*;
use lanegcn::backend::{AdamParams, Csr, DxInto, LossInputs, LossParams};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Duration;

const C: usize = 128;

struct Sizes {
    nodes: usize,
    actors: usize,
    pairs: usize,
    params: usize,
}

fn rnd(seed: u64, n: usize) -> Vec<f32> {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| r.gen_range(-1.0..1.0)).collect()
}

/// A lane-graph-like relation: each node links to the next `hop` nodes along a chain.
fn chain(m: usize, hop: usize) -> Csr {
    let u: Vec<u32> = (0..m.saturating_sub(hop) as u32).collect();
    let v: Vec<u32> = u.iter().map(|&i| i + hop as u32).collect();
    Csr::from_edges(m, &u, &v)
}

fn bench(c: &mut Criterion) {
    let mut g = lanegcn::device::open_for_examples().expect("a wgpu adapter (lavapipe works)");
    let sw = g.context().is_software;
    let s = if sw {
        Sizes {
            nodes: 4000,
            actors: 96,
            pairs: 16_000,
            params: 3_701_161,
        }
    } else {
        Sizes {
            nodes: 48_000,
            actors: 1000,
            pairs: 200_000,
            params: 3_701_161,
        }
    };
    eprintln!("adapter: {} (software: {sw})", g.name());
    let mut grp = c.benchmark_group("gpu");
    grp.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(if sw { 4 } else { 3 }));

    // Matmul: linear forward alone, then forward + backward (dx, dw, db).
    let n = s.nodes;
    let x = g.upload(&rnd(1, n * C), &[n, C]);
    let w = g.upload(&rnd(2, C * C), &[C, C]);
    let b = g.upload(&rnd(3, C), &[C]);
    let dy = g.upload(&rnd(4, n * C), &[n, C]);
    let mm = 2 * n * C * C;
    grp.throughput(Throughput::Elements(mm as u64));
    grp.bench_function(
        BenchmarkId::new("linear_forward", format!("{n}x{C}x{C}")),
        |bn| {
            bn.iter(|| {
                let _y = g.linear_forward(&x, &w, Some(&b));
                g.sync();
            })
        },
    );
    grp.throughput(Throughput::Elements(3 * mm as u64));
    grp.bench_function(
        BenchmarkId::new("linear_fwd_bwd", format!("{n}x{C}x{C}")),
        |bn| {
            bn.iter(|| {
                let _y = g.linear_forward(&x, &w, Some(&b));
                let _d = g.linear_backward(&x, &w, &dy, DxInto::New, true);
                g.sync();
            })
        },
    );

    // conv1d (ActorNet output block): [actors, 20, 128] → 128, K = 3.
    let (na, t) = (s.actors, 20);
    let xa = g.upload(&rnd(5, na * t * C), &[na, t, C]);
    let wc = g.upload(&rnd(6, C * C * 3), &[C, C, 3]);
    let dya = g.upload(&rnd(7, na * t * C), &[na, t, C]);
    grp.throughput(Throughput::Elements((3 * 2 * na * t * C * C * 3) as u64));
    grp.bench_function(
        BenchmarkId::new("conv1d_fwd_bwd", format!("{na}x{t}x{C}k3")),
        |bn| {
            bn.iter(|| {
                let _y = g.conv1d_forward(&xa, &wc, 1);
                let _d = g.conv1d_backward(&xa, &wc, &dya, 1, DxInto::New);
                g.sync();
            })
        },
    );

    // GroupNorm(+ReLU) forward + backward on [nodes, 128]: ~7 tensor passes of N·C floats.
    let gm = g.upload(&vec![1.0; C], &[C]);
    grp.throughput(Throughput::Bytes((7 * n * C * 4) as u64));
    // Both kernel forms (Auto takes thread-per-row on software adapters, workgroup-per-row on
    // hardware): the device run says whether that is the right call there.
    for (form, choice) in [
        ("", NormChoice::Auto),
        (" thread-per-row", NormChoice::ThreadPerRow),
        (" workgroup-per-row", NormChoice::WorkgroupPerRow),
    ] {
        g.set_norm_kernel(choice);
        grp.bench_function(
            BenchmarkId::new(format!("group_norm_fwd_bwd{form}"), format!("{n}x{C}")),
            |bn| {
                bn.iter(|| {
                    let (y, st) = g.group_norm_forward(&x, &gm, &b, None, true);
                    let _d = g.group_norm_backward(&x, &gm, &st, &y, &dy, true, None, false);
                    g.sync();
                })
            },
        );
    }
    g.set_norm_kernel(NormChoice::Auto);

    // Element-wise: residual add + ReLU and its backward mask (3 + 3 passes).
    grp.throughput(Throughput::Bytes((6 * n * C * 4) as u64));
    grp.bench_function(
        BenchmarkId::new("add_relu_fwd_bwd", format!("{n}x{C}")),
        |bn| {
            bn.iter(|| {
                let y = g.add_forward(&x, &dy, true);
                let _d = g.relu_backward(&y, &dy);
                g.sync();
            })
        },
    );

    // Gather-sum over a chain relation and its transpose (the LaneConv graph half).
    let rel = chain(n, 1);
    let relt = rel.transpose(n);
    let (ro, ri) = (g.upload_idx(&rel.offsets), g.upload_idx(&rel.idx));
    let (to, ti) = (g.upload_idx(&relt.offsets), g.upload_idx(&relt.idx));
    grp.throughput(Throughput::Bytes((2 * (rel.nnz() + n) * C * 4) as u64));
    grp.bench_function(
        BenchmarkId::new("csr_gather_sum_fwd_bwd", format!("{n}x{C}")),
        |bn| {
            bn.iter(|| {
                let _y = g.csr_gather_sum(&ro, &ri, n, &x, None);
                let _d = g.csr_gather_sum(&to, &ti, n, &dy, None);
                g.sync();
            })
        },
    );

    // LaneConv with the default 14 relations (6 scales pre/suc + left/right).
    let mut ws = vec![w.clone()];
    let mut csrs = Vec::new();
    let mut trs = Vec::new();
    for r in 0..14 {
        let csr = chain(n, 1 << (r % 6));
        trs.push(csr.transpose(n));
        csrs.push(csr);
        ws.push(g.upload(&rnd(10 + r, C * C), &[C, C]));
    }
    let rels = g.lane_relations(&csrs, &trs, n, C);
    let wr: Vec<_> = ws.iter().collect();
    grp.throughput(Throughput::Elements((15 * 3 * 2 * n * C * C) as u64));
    grp.bench_function(
        BenchmarkId::new("lane_conv_fwd_bwd", format!("{n}x{C}x15")),
        |bn| {
            bn.iter(|| {
                let _y = g.lane_conv_forward(&x, &wr, &rels);
                let _d = g.lane_conv_backward(&x, &wr, &rels, &dy, DxInto::New);
                g.sync();
            })
        },
    );

    // Att pair sum: y[P, C] = a[P] + b[tgt] + c[ctx].
    let p = s.pairs;
    let pa = g.upload(&rnd(30, p * C), &[p, C]);
    let tgt: Vec<u32> = (0..p as u32).map(|i| i % n as u32).collect();
    let ctx: Vec<u32> = (0..p as u32).map(|i| (i * 7) % na as u32).collect();
    let (it, ic) = (g.upload_idx(&tgt), g.upload_idx(&ctx));
    grp.throughput(Throughput::Bytes((4 * p * C * 4) as u64));
    grp.bench_function(BenchmarkId::new("pair_add", format!("{p}x{C}")), |bn| {
        bn.iter(|| {
            let _y = g.pair_add(&pa, &x, &it, &xa, &ic);
            g.sync();
        })
    });

    // Loss over the batch's actors (K = 6, T = 30).
    let (k, tp) = (6, 30);
    let off = g.upload(&rnd(40, na * k * tp * 2), &[na, k * tp * 2]);
    let cls = g.upload(&rnd(41, na * k), &[na, k]);
    let frames: Vec<f32> = (0..na)
        .flat_map(|_| [1.0, 0.0, 0.0, 1.0, 0.0, 0.0])
        .collect();
    let inp = LossInputs {
        ctrs: g.upload(&rnd(42, na * 2), &[na, 2]),
        frames: g.upload(&frames, &[na, 6]),
        gt: g.upload(&rnd(43, na * tp * 2), &[na, tp, 2]),
        has: g.upload(&vec![1.0; na * tp], &[na, tp]),
    };
    let lp = LossParams {
        num_modes: k,
        pred_steps: tp,
        cls_coef: 1.0,
        reg_coef: 1.0,
        mgn: 0.2,
        cls_th: 2.0,
        cls_ignore: 0.2,
    };
    grp.throughput(Throughput::Elements(na as u64));
    grp.bench_function(BenchmarkId::new("pred_loss", format!("{na}actors")), |bn| {
        bn.iter(|| {
            let _l = g.pred_loss(&off, &cls, &inp, &lp);
            g.sync();
        })
    });

    // Adam over all 3.7 M parameters of the default model (7 f32 streams).
    let np = s.params;
    let mut pp = g.upload(&rnd(50, np), &[np]);
    let gg = g.upload(&rnd(51, np), &[np]);
    let mut m = g.zeros(&[np]);
    let mut v = g.zeros(&[np]);
    let mut step = 0;
    grp.throughput(Throughput::Bytes((7 * np * 4) as u64));
    grp.bench_function(BenchmarkId::new("adam_step", format!("{np}")), |bn| {
        bn.iter(|| {
            step += 1;
            let ap = AdamParams {
                lr: 1e-3,
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8,
                step,
            };
            g.adam_step(&mut pp, &gg, &mut m, &mut v, &ap);
            g.sync();
        })
    });

    // The training loop's form: the same parameters as the default model's 405 tensors,
    // updated by one packed dispatch (`adam_step_all`, which also copies the gradients into one
    // buffer), and the packed non-finite guard over those gradients.
    let ps = lanegcn::model::ParamSet::init(&lanegcn::config::ModelConfig::default(), 0);
    let mut tp: Vec<_> = ps
        .values
        .iter()
        .zip(&ps.shapes)
        .map(|(x, sh)| g.upload(x, sh))
        .collect();
    let tg: Vec<_> = ps
        .shapes
        .iter()
        .enumerate()
        .map(|(i, sh)| {
            let n: usize = sh.iter().product();
            g.upload(&rnd(60 + i as u64, n), sh)
        })
        .collect();
    let mut tm: Vec<_> = ps.shapes.iter().map(|sh| g.zeros(sh)).collect();
    let mut tv: Vec<_> = ps.shapes.iter().map(|sh| g.zeros(sh)).collect();
    let mut step2 = 0;
    grp.throughput(Throughput::Bytes((7 * np * 4) as u64));
    grp.bench_function(
        BenchmarkId::new("adam_step_all", format!("{} tensors", tp.len())),
        |bn| {
            bn.iter(|| {
                step2 += 1;
                let ap = AdamParams {
                    lr: 1e-3,
                    beta1: 0.9,
                    beta2: 0.999,
                    eps: 1e-8,
                    step: step2,
                };
                g.adam_step_all(&mut tp, &tg, &mut tm, &mut tv, &ap);
                g.sync();
            })
        },
    );
    grp.throughput(Throughput::Bytes((np * 4) as u64));
    grp.bench_function(
        BenchmarkId::new("first_non_finite_packed", format!("{} tensors", tg.len())),
        |bn| {
            bn.iter(|| {
                let r: Vec<_> = tg.iter().collect();
                assert_eq!(g.first_non_finite(&r), None);
            })
        },
    );
    grp.finish();

    // GPU-side time per kernel for one pass of everything above (timestamp queries).
    if g.set_timing(true) {
        g.reset_timings();
        let _ = g.linear_forward(&x, &w, Some(&b));
        let _ = g.linear_backward(&x, &w, &dy, DxInto::New, true);
        let _ = g.conv1d_forward(&xa, &wc, 1);
        let _ = g.conv1d_backward(&xa, &wc, &dya, 1, DxInto::New);
        let (y, st) = g.group_norm_forward(&x, &gm, &b, None, true);
        let _ = g.group_norm_backward(&x, &gm, &st, &y, &dy, true, None, false);
        let _ = g.lane_conv_forward(&x, &wr, &rels);
        let _ = g.lane_conv_backward(&x, &wr, &rels, &dy, DxInto::New);
        let _ = g.pair_add(&pa, &x, &it, &xa, &ic);
        let _ = g.pred_loss(&off, &cls, &inp, &lp);
        g.adam_step(
            &mut pp,
            &gg,
            &mut m,
            &mut v,
            &AdamParams {
                lr: 1e-3,
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8,
                step: 1,
            },
        );
        eprintln!("\nGPU time per kernel (timestamp queries, one pass of every family):");
        for kt in g.kernel_timings() {
            eprintln!(
                "  {:<28} {:>5} calls {:>10.3} ms",
                kt.kernel, kt.calls, kt.total_ms
            );
        }
        g.set_timing(false);
    } else {
        eprintln!("(adapter has no timestamp queries: no per-kernel table)");
    }
}

/// One GEMM shape family: a linear layer x[rows, i] · w[o, i]ᵀ, whose forward is the NT
/// product (rows × o × i) and whose backward is dx = dy·w (NN, rows × i × o) plus
/// dw = dyᵀ·x (TN, o × i × rows: the long-K weight gradient, split along K). `vs`: the
/// kernels forced side by side with Auto's choice, where two compete for the family.
struct Family {
    name: &'static str,
    rows: usize,
    i: usize,
    o: usize,
    vs: Vec<GemmChoice>,
}

/// A forced tile shape with vec4 accesses where the shape allows.
fn tile(t: GemmTile) -> GemmChoice {
    GemmChoice::Tile {
        tile: t,
        scalar: false,
    }
}

/// `auto`, `64x64`, `128x64 scalar`, `small`: a choice as the table names it.
fn choice_name(c: GemmChoice) -> String {
    match c {
        GemmChoice::Auto => "auto".into(),
        GemmChoice::Small => "small".into(),
        GemmChoice::Tiled => "64x64".into(),
        GemmChoice::TiledScalar => "64x64 scalar".into(),
        GemmChoice::Tile { tile, scalar } => {
            format!("{}{}", tile.label(), if scalar { " scalar" } else { "" })
        }
    }
}

/// The tiled kernels (`gemm_vec4 64x32`, …) a run of `f` dispatched, from the backend's
/// per-kernel counters; `gemm_small` if none (a forward is one product).
fn kernels_ran(g: &mut GpuBackend, f: &mut dyn FnMut(&mut GpuBackend)) -> String {
    let before = g.counters();
    f(g);
    let d = g.counters().delta(&before);
    let ran: Vec<&str> = d
        .families
        .iter()
        .filter(|c| c.family.starts_with("matmul/") && c.dispatches > 0)
        .map(|c| c.family.trim_start_matches("matmul/"))
        .collect();
    if ran.is_empty() {
        return "gemm_small".into();
    }
    ran.join(" + ")
}

/// The model's GEMM shape families (docs/gpu.md, "GEMM design"), rows scaled to the adapter.
fn families(sw: bool) -> Vec<Family> {
    let (nodes, actors) = if sw { (4000, 96) } else { (48_000, 1000) };
    let f = |name, rows, i, o, vs| Family {
        name,
        rows,
        i,
        o,
        vs,
    };
    use GemmTile::{T128x64, T64x128, T64x32, T64x64};
    let big = vec![tile(T64x64), tile(T128x64), tile(T64x128)];
    vec![
        // Linear layers and the compact LaneConv products: C = 128 square.
        f("square_128", nodes, 128, 128, big.clone()),
        // The dense stacked LaneConv Z = x·[W…]ᵀ (15 weights of 128 × 128), and its backward.
        f("wide_1920", nodes / 4, 128, 1920, big.clone()),
        // ActorNet's conv1d as GEMM: im2col rows (actors × 20 steps) × 3·C.
        f("conv_im2col_384", actors * 20, 384, 128, big),
        // ActorNet's first group: 32-channel conv im2col, rows = actors × 20, K = 96, N = 32.
        f(
            "conv_im2col_n32",
            actors * 20,
            96,
            32,
            vec![GemmChoice::Small, tile(T64x32)],
        ),
        // The prediction header's output layer (30 steps × 2 per mode): N = 60.
        f("header_60", actors * 6, 128, 60, vec![tile(T64x64)]),
        // The 2-wide inputs (lane node centres/feats, Att distances): K = 2, thin.
        f("input_k2", nodes, 2, 128, vec![]),
        // A shape off every tile and off 4 (the scalar fallback): 130 → 61.
        f(
            "odd_130x61",
            nodes / 2 + 3,
            130,
            61,
            vec![GemmChoice::TiledScalar, tile(T128x64)],
        ),
    ]
}

fn gemm_families(c: &mut Criterion) {
    let mut g = lanegcn::device::open_for_examples().expect("a wgpu adapter (lavapipe works)");
    let sw = g.context().is_software;
    eprintln!("adapter: {} (software: {sw})", g.name());
    let mut grp = c.benchmark_group("gemm");
    grp.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(if sw { 3 } else { 2 }));
    let mut table = Vec::new();
    for (fi, fam) in families(sw).iter().enumerate() {
        let (n, i, o) = (fam.rows, fam.i, fam.o);
        let s = 100 + 10 * fi as u64;
        let x = g.upload(&rnd(s, n * i), &[n, i]);
        let w = g.upload(&rnd(s + 1, o * i), &[o, i]);
        let dy = g.upload(&rnd(s + 2, n * o), &[n, o]);
        let flop = (2 * n * i * o) as u64;
        let shape = format!("{n}x{i}x{o}");
        for &choice in std::iter::once(&GemmChoice::Auto).chain(&fam.vs) {
            g.set_gemm_kernel(choice);
            let cname = choice_name(choice);
            let id = |dir: &str| {
                BenchmarkId::new(
                    format!("{}_{dir}/{}", fam.name, cname.replace(' ', "_")),
                    &shape,
                )
            };
            grp.throughput(Throughput::Elements(flop));
            grp.bench_function(id("fwd"), |bn| {
                bn.iter(|| {
                    let _y = g.linear_forward(&x, &w, None);
                    g.sync();
                })
            });
            grp.throughput(Throughput::Elements(2 * flop));
            grp.bench_function(id("bwd"), |bn| {
                bn.iter(|| {
                    let _d = g.linear_backward(&x, &w, &dy, DxInto::New, false);
                    g.sync();
                })
            });
            // The table: the median of 7 synced repeats of each direction.
            let mut time = |f: &mut dyn FnMut(&mut GpuBackend)| {
                f(&mut g);
                g.sync();
                let mut t: Vec<f64> = (0..7)
                    .map(|_| {
                        let t0 = std::time::Instant::now();
                        f(&mut g);
                        g.sync();
                        t0.elapsed().as_secs_f64()
                    })
                    .collect();
                t.sort_by(f64::total_cmp);
                t[3]
            };
            let tf = time(&mut |g| {
                let _ = g.linear_forward(&x, &w, None);
            });
            let tb = time(&mut |g| {
                let _ = g.linear_backward(&x, &w, &dy, DxInto::New, false);
            });
            let ran = kernels_ran(&mut g, &mut |g| {
                let _ = g.linear_forward(&x, &w, None);
            });
            table.push((
                fam.name,
                shape.clone(),
                cname,
                ran,
                flop as f64 / tf * 1e-9,
                2.0 * flop as f64 / tb * 1e-9,
            ));
        }
    }
    g.set_gemm_kernel(GemmChoice::Auto);
    grp.finish();
    eprintln!(
        "\nGEMM families (GFLOP/s, median of 7 synced runs, forward | dx + dw; the kernel the \
         forward ran):"
    );
    for (name, shape, choice, ran, f, b) in table {
        eprintln!("  {name:<16} {shape:>16}  {choice:<14} {f:9.2} | {b:9.2}  {ran}");
    }
}

criterion_group!(benches, bench, gemm_families);
criterion_main!(benches);
