//! Forward passes on the fixture batch in a loop (for perf).
use lanegcn::backend::cpu::CpuBackend;
use lanegcn::config::Config;
use lanegcn::data::batch::Batch;
use lanegcn::model::{DevBatch, LaneGcn, ParamSet};
fn main() {
    let cfg = Config::default();
    let sc = lanegcn::data::fixture::load_fixture_scenarios(std::path::Path::new(
        "../shared/fixtures/official_lanegcn",
    ))
    .unwrap();
    let refs: Vec<_> = sc.iter().collect();
    let b = Batch::new(&refs, &cfg.model);
    let mut be = CpuBackend::<f32>::new();
    let ps = ParamSet::init(&cfg.model, 0);
    let model = LaneGcn::new(&mut be, &cfg.model, &ps);
    let bt = DevBatch::upload(&mut be, &b, &cfg.model);
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(10);
    let mut ts = vec![];
    for _ in 0..n {
        let t = std::time::Instant::now();
        let fw = model.forward(&mut be, &bt);
        std::hint::black_box(&fw.cls);
        ts.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ts.sort_by(|a, b| a.total_cmp(b));
    println!("forward ms: min {:.1} median {:.1}", ts[0], ts[n / 2]);
}
