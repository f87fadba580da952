//! Single-op times of the CPU backend on the official fixture's batch (median of 30): one
//! LaneConv forward with the FLOPs it really does (centre rows + active receiver rows of each
//! relation), and beside it a 128×128 linear, GroupNorm forward/backward and the residual add.
//! Also counts the rows of the dense stacked LaneConv against the sender rows that the GPU's
//! compacted form multiplies.
//!
//! `cargo run --release --example lane_conv_time` (reads `../shared/fixtures/official_lanegcn`).
use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::prelude::*;
use lanegcn::config::Config;
use lanegcn::data::batch::Batch;
use lanegcn::data::fixture::load_fixture_scenarios;
use std::path::Path;
use std::time::Instant;

fn main() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/official_lanegcn");
    let sc = load_fixture_scenarios(&dir).unwrap();
    let cfg = Config::default();
    let refs: Vec<_> = sc.iter().collect();
    let b = Batch::new(&refs, &cfg.model);
    let m = b.num_nodes();
    let c = 128;
    let mut be = CpuBackend::<f32>::new();
    let x: Vec<f32> = (0..m * c)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let x = be.upload(&x, &[m, c]);
    let ws: Vec<_> = (0..=b.relations.len())
        .map(|r| {
            let w: Vec<f32> = (0..c * c)
                .map(|i| (((i + r) * 104729) % 997) as f32 / 9970.0 - 0.05)
                .collect();
            be.upload(&w, &[c, c])
        })
        .collect();
    let wr: Vec<_> = ws.iter().collect();
    let rels = be.lane_relations(&b.relations, &b.relations_t, m, c);
    let active: usize = b
        .relations
        .iter()
        .map(|r| r.offsets.windows(2).filter(|w| w[1] > w[0]).count())
        .sum();
    let flop = 2.0 * (m + active) as f64 * (c * c) as f64;
    // The dense stacked form multiplies every node by every non-empty relation's weight; only
    // the senders of a relation need it (the rows the GPU's compacted form multiplies).
    let nonempty = b.relations.iter().filter(|r| r.nnz() > 0).count();
    let senders: usize = b
        .relations_t
        .iter()
        .map(|r| r.offsets.windows(2).filter(|w| w[1] > w[0]).count())
        .sum();
    println!(
        "dense stacked rows {} (centre + {nonempty} relations × {m} nodes), sender rows {} ({:.0}%)",
        m * (1 + nonempty),
        m + senders,
        100.0 * (m + senders) as f64 / (m * (1 + nonempty)) as f64
    );
    let mut times = vec![];
    for _ in 0..30 {
        let t = Instant::now();
        let y = be.lane_conv_forward(&x, &wr, &rels);
        times.push(t.elapsed().as_secs_f64());
        drop(y);
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let med = times[times.len() / 2];
    println!(
        "lane_conv_forward: M {m}, active rows {active}, {:.2} GFLOP, median {:.2} ms, {:.1} GFLOP/s",
        flop / 1e9,
        med * 1e3,
        flop / med / 1e9
    );
    let mut times = vec![];
    for _ in 0..30 {
        let t = Instant::now();
        let y = be.linear_forward(&x, &ws[0], None);
        times.push(t.elapsed().as_secs_f64());
        drop(y);
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let med = times[times.len() / 2];
    let f = 2.0 * (m * c * c) as f64;
    println!(
        "linear_forward {m}x128x128: median {:.3} ms, {:.1} GFLOP/s",
        med * 1e3,
        f / med / 1e9
    );
    let g = be.upload(&vec![1.0; c], &[c]);
    let bb = be.upload(&vec![0.0; c], &[c]);
    let time = |name: &str, be: &mut CpuBackend<f32>, f: &dyn Fn(&mut CpuBackend<f32>)| {
        let mut times = vec![];
        for _ in 0..30 {
            let t = Instant::now();
            f(be);
            times.push(t.elapsed().as_secs_f64());
        }
        times.sort_by(|a, b| a.partial_cmp(b).unwrap());
        println!("{name}: median {:.3} ms", times[15] * 1e3);
    };
    time("group_norm_forward+relu", &mut be, &|be| {
        drop(be.group_norm_forward(&x, &g, &bb, None, true))
    });
    let (yg, st) = be.group_norm_forward(&x, &g, &bb, None, true);
    time("group_norm_backward+relu", &mut be, &|be| {
        drop(be.group_norm_backward(&x, &g, &st, &yg, &x, true, None, false))
    });
    time("add_forward+relu", &mut be, &|be| {
        drop(be.add_forward(&x, &x, true))
    });
    time("relu_forward", &mut be, &|be| drop(be.relu_forward(&x)));
}
