//! The GPU backend's float32 error measured against the CPU backend in float64 on real
//! batches, next to the CPU backend's own float32 error on the same batches: per-module
//! gradient deviations (median, 99th percentile, max over tensors and batches), forward
//! stages, per-op-kind deviations of every forward tape value, ReLU decisions that flip.
//!
//! cargo run --release --example precision_study -- [CSV_DIR] [BATCHES] [BATCH] [BIG]
//! (defaults: ../shared/data/argoverse1/val/data 20 4 32; weights of the official fixture).

use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::gpu::GpuBackend;
use lanegcn::backend::Backend;
use lanegcn::config::Config;
use lanegcn::data::source::{DataSource, LoadOptions};
use lanegcn::model::ParamSet;
use lanegcn::precision::{by_module, errors, run_batch, tape_errors, Dist, Errors};
use std::collections::BTreeMap;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared");
    let csv = a
        .first()
        .cloned()
        .unwrap_or(format!("{root}/data/argoverse1/val/data"));
    let arg = |i: usize, d: usize| a.get(i).and_then(|v| v.parse().ok()).unwrap_or(d);
    let (nb, bs, big) = (arg(1, 20), arg(2, 4), arg(3, 32));
    let cfg = Config::default();
    let mut ps = ParamSet::zeros(&cfg.model);
    ps.load_safetensors(format!("{root}/fixtures/official_lanegcn/weights.safetensors").as_ref())?;
    let src: DataSource = format!("av1:{csv}").parse()?;
    let (sc, skipped) = src.load_scenarios(&LoadOptions {
        limit: Some(nb * bs + big),
        ..Default::default()
    })?;
    eprintln!(
        "{} scenarios loaded ({} skipped)",
        sc.len(),
        skipped.skipped.len()
    );
    let mut gpu = GpuBackend::new()?;
    println!("adapter: {}", gpu.name());
    let mut batches: Vec<Vec<&lanegcn::data::Scenario>> = sc[..nb * bs]
        .chunks(bs)
        .map(|c| c.iter().collect())
        .collect();
    if big > 0 && sc.len() >= nb * bs + big {
        batches.push(sc[nb * bs..nb * bs + big].iter().collect());
    }
    let (mut e32, mut egpu) = (Vec::new(), Vec::new());
    for (i, b) in batches.iter().enumerate() {
        let t0 = Instant::now();
        let mut c64 = CpuBackend::<f64>::new();
        let (r64, f64w) = run_batch(&mut c64, &ps, b);
        let tape = b.len() <= bs;
        {
            let mut c32 = CpuBackend::<f32>::new();
            let (r, fw) = run_batch(&mut c32, &ps, b);
            let mut x = errors(&r64, &r, &ps.names);
            if tape {
                tape_errors(&mut c64, &f64w, &mut c32, &fw, &mut x);
            }
            e32.push(x);
        }
        {
            let (r, fw) = run_batch(&mut gpu, &ps, b);
            let mut x = errors(&r64, &r, &ps.names);
            if tape {
                tape_errors(&mut c64, &f64w, &mut gpu, &fw, &mut x);
            }
            egpu.push(x);
        }
        let g = |e: &Errors| e.grads.iter().map(|g| g.1).fold(0.0, f64::max);
        eprintln!(
            "batch {i} ({} sequences): grad max dev cpu32 {:.3e} gpu {:.3e} ({:.1} s)",
            b.len(),
            g(&e32[i]),
            g(&egpu[i]),
            t0.elapsed().as_secs_f64()
        );
    }
    let (s32, sgpu): (Vec<&Errors>, Vec<&Errors>) =
        (e32[..nb].iter().collect(), egpu[..nb].iter().collect());
    report(&format!("{nb} batches of {bs}"), &s32, &sgpu);
    if batches.len() > nb {
        report(&format!("1 batch of {big}"), &[&e32[nb]], &[&egpu[nb]]);
    }
    Ok(())
}

fn row(name: &str, c: Dist, g: Dist) {
    println!(
        "| {name} | {:.2e} | {:.2e} | {:.2e} | {:.2e} | {:.2e} | {:.2e} | {:.1} |",
        c.median,
        c.p99,
        c.max,
        g.median,
        g.p99,
        g.max,
        g.max / c.max
    );
}

fn report(title: &str, c: &[&Errors], g: &[&Errors]) {
    println!("\n### Gradients, {title}: deviation from f64 per tensor (max|Δ| / max|g64|)\n");
    println!("| module | CPU f32 median | p99 | max | GPU median | p99 | max | GPU/CPU max |");
    println!("|---|---|---|---|---|---|---|---|");
    for ((m, dc), (_, dg)) in by_module(c).into_iter().zip(by_module(g)) {
        row(m, dc, dg);
    }
    let all = |e: &[&Errors]| {
        Dist::of(
            &e.iter()
                .flat_map(|x| x.grads.iter().map(|g| g.1))
                .collect::<Vec<_>>(),
        )
    };
    row("all", all(c), all(g));
    println!("\n### Forward stages, {title}: deviation from f64 (max|Δ| / max|v64|)\n");
    println!("| stage | CPU f32 median | p99 | max | GPU median | p99 | max | GPU/CPU max |");
    println!("|---|---|---|---|---|---|---|---|");
    let names: Vec<String> = c[0].stages.iter().map(|s| s.0.clone()).collect();
    for (k, n) in names.iter().enumerate() {
        let d = |e: &[&Errors]| Dist::of(&e.iter().map(|x| x.stages[k].1).collect::<Vec<_>>());
        row(n, d(c), d(g));
    }
    let l = |e: &[&Errors]| Dist::of(&e.iter().map(|x| x.loss).collect::<Vec<_>>());
    row("loss (relative)", l(c), l(g));
    if c[0].ops.is_empty() {
        return;
    }
    println!("\n### Forward tape by op kind, {title}: deviation of each value from f64\n");
    println!("| op | CPU f32 median | p99 | max | GPU median | p99 | max | GPU/CPU max |");
    println!("|---|---|---|---|---|---|---|---|");
    let ops = |e: &[&Errors]| {
        let mut m: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        for x in e {
            for (k, v) in &x.ops {
                m.entry(k).or_default().extend(v);
            }
        }
        m
    };
    let (oc, og) = (ops(c), ops(g));
    for (k, v) in &oc {
        row(k, Dist::of(v), Dist::of(&og[k]));
    }
    let flips = |e: &[&Errors]| {
        e.iter()
            .fold((0, 0), |a, x| (a.0 + x.relu_flips.0, a.1 + x.relu_flips.1))
    };
    let (fc, fg) = (flips(c), flips(g));
    println!(
        "\nReLU decisions differing from f64: CPU f32 {} of {} ({:.2e}), GPU {} of {} ({:.2e})",
        fc.0,
        fc.1,
        fc.0 as f64 / fc.1.max(1) as f64,
        fg.0,
        fg.1,
        fg.0 as f64 / fg.1.max(1) as f64
    );
}
