//! Issue #9 check: the per-tensor spread of our PyTorch-style initialisation against the
//! reference's initial weights in the fixture (`weights.safetensors`, torch.manual_seed(1)).
//! Prints every tensor whose std or max |w| differs by more than 10%.
//!
//! `cargo run --release --example init_compare`
use lanegcn::config::ModelConfig;
use lanegcn::model::ParamSet;
use std::path::Path;

fn stats(x: &[f32]) -> (f64, f64, f64) {
    let n = x.len() as f64;
    let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    let mx = x.iter().fold(0f64, |m, &v| m.max((v as f64).abs()));
    (mean, var.sqrt(), mx)
}

fn main() {
    let fx = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/fixtures/official_lanegcn/weights.safetensors");
    let mc = ModelConfig::default();
    let ours = ParamSet::init(&mc, 1);
    let mut theirs = ParamSet::init(&mc, 2);
    theirs.load_safetensors(&fx).expect("fixture weights");
    let (mut flagged, mut total) = (0, 0);
    for (i, name) in ours.names.iter().enumerate() {
        let a = stats(&ours.values[i]);
        let b = stats(&theirs.values[i]);
        total += 1;
        let rs = if b.1 > 0.0 { a.1 / b.1 } else { 1.0 + a.1 };
        let rm = if b.2 > 0.0 { a.2 / b.2 } else { 1.0 + a.2 };
        let n = ours.values[i].len();
        if (n > 16 && ((rs - 1.0).abs() > 0.1 || (rm - 1.0).abs() > 0.1))
            || (a.0 - b.0).abs() > 0.05
        {
            flagged += 1;
            println!(
                "{name} n={n}: ours mean {:.4} std {:.4} max {:.4} | ref mean {:.4} std {:.4} max {:.4}",
                a.0, a.1, a.2, b.0, b.1, b.2
            );
        }
    }
    println!("{flagged} of {total} tensors differ by more than 10% in std or max");

    // Pooled shape of the distributions: every non-constant tensor scaled by its own max |w|
    // (≈ its bound 1/√fan_in), in 10 bins over [−1, 1]; and the size-weighted log std ratio of
    // ours to the reference per top-level module. A uniform draw puts 10% in each bin.
    let hist = |ps: &ParamSet| {
        let mut h = [0u64; 10];
        for v in &ps.values {
            let mx = v.iter().fold(0f32, |m, &x| m.max(x.abs()));
            if mx == 0.0 || v.iter().all(|&x| x == v[0]) {
                continue;
            }
            for &x in v {
                let b = (((x / mx + 1.0) * 5.0) as usize).min(9);
                h[b] += 1;
            }
        }
        let n: u64 = h.iter().sum();
        h.map(|c| 100.0 * c as f64 / n as f64)
    };
    let fmt = |h: [f64; 10]| h.map(|p| format!("{p:5.2}")).join(" ");
    println!("pooled |w|/max histogram (% per bin, −1 … 1):");
    println!("  ours {}", fmt(hist(&ours)));
    println!("  ref  {}", fmt(hist(&theirs)));
    let mut by_mod: std::collections::BTreeMap<String, (f64, f64, f64)> = Default::default();
    for (i, name) in ours.names.iter().enumerate() {
        let a = stats(&ours.values[i]);
        let b = stats(&theirs.values[i]);
        if b.1 == 0.0 {
            continue;
        }
        // log(std ours / std ref) weighted by size: for uniform draws its sampling error is
        // about 0.63/√n per tensor, so the module mean has error ≈ 0.63/√(elements).
        let n = ours.values[i].len() as f64;
        let e = by_mod
            .entry(name.split('.').next().unwrap_or("").to_string())
            .or_default();
        e.0 += n * (a.1 / b.1).ln();
        e.2 += n;
    }
    for (m, (l, _, n)) in by_mod {
        println!(
            "  {m:10} size-weighted mean log(std ours / std ref) = {:+.5} (sampling error ±{:.5}) over {n} elements",
            l / n,
            0.63 / n.sqrt()
        );
    }
}
