//! Per-kernel-family CPU benchmarks, forward + backward, at LaneGCN shapes (C = 128, a batch of
//! 4 AV1-sized scenarios: ~4,400 lane nodes, ~120 actors). Criterion's throughput is the FLOP
//! count for matrix products (read "elem/s" as FLOP/s) and the bytes moved otherwise.
//!
//! Run: `cargo bench --bench cpu_kernels`.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use lanegcn::backend::cpu::{self, Tensor};
use lanegcn::backend::{AdamParams, Csr, DxInto};
use rand::{Rng, SeedableRng};
use std::sync::Arc;
use std::time::Duration;

const C: usize = 128;

fn rnd(seed: u64, shape: &[usize]) -> Tensor<f32> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n = shape.iter().product();
    Tensor::new((0..n).map(|_| r.gen_range(-1.0..1.0)).collect(), shape)
}

fn chain(m: usize, hop: usize) -> (Arc<Vec<u32>>, Arc<Vec<u32>>) {
    let u: Vec<u32> = (0..m.saturating_sub(hop) as u32).collect();
    let v: Vec<u32> = u.iter().map(|&i| i + hop as u32).collect();
    let c = Csr::from_edges(m, &u, &v);
    (Arc::new(c.offsets), Arc::new(c.idx))
}

fn bench(c: &mut Criterion) {
    let (m, n) = (4400usize, 120usize);
    let mut g = c.benchmark_group("cpu");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));

    let x = rnd(1, &[m, C]);
    let w = rnd(2, &[C, C]);
    let dy = rnd(3, &[m, C]);
    let mm = 2.0 * (m * C * C) as f64;
    g.throughput(Throughput::Elements(mm as u64));
    g.bench_function("linear_forward N4400x128x128 (FLOP)", |b| {
        b.iter(|| cpu::linear_forward(&x, &w, None))
    });
    g.throughput(Throughput::Elements((2.0 * mm) as u64));
    g.bench_function("linear_backward N4400x128x128 (FLOP)", |b| {
        b.iter(|| cpu::linear_backward(&x, &w, &dy, DxInto::New, false))
    });

    // LaneConv: centre + 14 relations (dilated chains, left/right on a fifth of the nodes).
    let mut rels: Vec<_> = (0..6)
        .flat_map(|k| [chain(m, 1 << k), chain(m, 1 << k)])
        .collect();
    rels.push(chain(m / 5, 1));
    rels.push(chain(m / 5, 2));
    // Backward transposes: chains of the same sizes stand in for them (same cost).
    let rels_t: Vec<_> = rels.clone();
    let rels: Vec<_> = rels
        .into_iter()
        .map(|(o, i)| {
            let mut off = (*o).clone();
            off.resize(m + 1, *off.last().unwrap());
            (Arc::new(off), i)
        })
        .collect();
    let rels_t: Vec<_> = rels_t
        .into_iter()
        .map(|(o, i)| {
            let mut off = (*o).clone();
            off.resize(m + 1, *off.last().unwrap());
            (Arc::new(off), i)
        })
        .collect();
    let ws: Vec<_> = (0..15).map(|i| rnd(10 + i, &[C, C])).collect();
    let wr: Vec<&Tensor<f32>> = ws.iter().collect();
    g.throughput(Throughput::Elements((15.0 * mm) as u64));
    g.bench_function("lane_conv_forward 15 relations (FLOP)", |b| {
        b.iter(|| cpu::lane_conv_forward(&x, &wr, &rels))
    });
    g.throughput(Throughput::Elements((30.0 * mm) as u64));
    g.bench_function("lane_conv_backward 15 relations (FLOP)", |b| {
        b.iter(|| cpu::lane_conv_backward(&x, &wr, &rels, &rels_t, &dy, DxInto::New))
    });

    let gam = rnd(4, &[C]);
    let bet = rnd(5, &[C]);
    let bytes = (m * C * 4 * 2) as u64;
    g.throughput(Throughput::Bytes(bytes));
    g.bench_function("group_norm_forward+relu (bytes)", |b| {
        b.iter(|| cpu::group_norm_forward(&x, &gam, &bet, None, true))
    });
    let (y, st) = cpu::group_norm_forward(&x, &gam, &bet, None, true);
    g.throughput(Throughput::Bytes(bytes * 2));
    g.bench_function("group_norm_backward+relu (bytes)", |b| {
        b.iter(|| cpu::group_norm_backward(&x, &gam, &st, &y, &dy, true, None, false))
    });

    let (off, idx) = chain(m, 1);
    g.throughput(Throughput::Bytes(bytes));
    g.bench_function("csr_gather_sum (bytes)", |b| {
        b.iter(|| cpu::csr_gather_sum(&off, &idx, m, &x, None))
    });

    let xa = rnd(6, &[n, 20, 3]);
    let wc = rnd(7, &[32, 3, 3]);
    let xb = rnd(8, &[n, 20, 128]);
    let wb = rnd(9, &[128, 128, 3]);
    let f = 2.0 * (n * 20 * 128 * 128 * 3) as f64;
    g.throughput(Throughput::Elements(f as u64));
    g.bench_function("conv1d_forward 128->128 k3 T20 (FLOP)", |b| {
        b.iter(|| cpu::conv1d_forward(&xb, &wb, 1))
    });
    let dyc = rnd(11, &[n, 20, 128]);
    g.throughput(Throughput::Elements((2.0 * f) as u64));
    g.bench_function("conv1d_backward 128->128 k3 T20 (FLOP)", |b| {
        b.iter(|| cpu::conv1d_backward(&xb, &wb, &dyc, 1, DxInto::New))
    });
    g.throughput(Throughput::Elements(1));
    g.bench_function("conv1d_forward 3->32 k3 T20", |b| {
        b.iter(|| cpu::conv1d_forward(&xa, &wc, 1))
    });

    let np = 3_701_161usize;
    let mut p = rnd(20, &[np]);
    let gr = rnd(21, &[np]);
    let mut mo = Tensor::<f32>::zeros(&[np]);
    let mut vo = Tensor::<f32>::zeros(&[np]);
    let ap = AdamParams {
        lr: 1e-3,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        step: 1,
    };
    g.throughput(Throughput::Bytes((np * 4 * 7) as u64));
    g.bench_function("adam_step 3.7M params (bytes)", |b| {
        b.iter(|| cpu::adam_step(&mut p, &gr, &mut mo, &mut vo, &ap))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
