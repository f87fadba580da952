//! Forward passes only, on the fixture batch with its weights, for `perf record` (uses the
//! binary's allocator, mimalloc): `cargo run --release --example fwd_profile -- 40`.
use lanegcn::backend::cpu::CpuBackend;
use lanegcn::config::Config;
use lanegcn::data::batch::Batch;
use lanegcn::data::fixture::load_fixture_scenarios;
use lanegcn::model::{DevBatch, LaneGcn, ParamSet};
use std::path::Path;
use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(20);
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/official_lanegcn");
    let sc = load_fixture_scenarios(&dir).unwrap();
    let cfg = Config::default();
    let refs: Vec<_> = sc.iter().collect();
    let b = Batch::new(&refs, &cfg.model);
    let mut ps = ParamSet::init(&cfg.model, 1);
    ps.load_safetensors(&dir.join("weights.safetensors"))
        .unwrap();
    let mut be = CpuBackend::<f32>::new();
    let model = LaneGcn::new(&mut be, &cfg.model, &ps);
    let bt = DevBatch::upload(&mut be, &b, &cfg.model);
    let mut times = vec![];
    for _ in 0..n {
        let t = Instant::now();
        let fw = model.forward(&mut be, &bt);
        times.push(t.elapsed().as_secs_f64() * 1e3);
        drop(fw);
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!(
        "forward median {:.1} ms (min {:.1}) over {n}",
        times[n / 2],
        times[0]
    );
}
