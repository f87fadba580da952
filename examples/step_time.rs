//! Quick CPU training-step timing at AV1-like sizes (see `lanegcn bench` for the full figures).
use lanegcn::backend::cpu::CpuBackend;
use lanegcn::config::Config;
use lanegcn::data::batch::Batch;
use lanegcn::data::toy::toy_scenario;
use lanegcn::model::{DevBatch, LaneGcn, ParamSet};
fn main() {
    let bs: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(4);
    let cfg = Config::default();
    let sc: Vec<_> = (0..bs)
        .map(|i| toy_scenario(i as u64, 30, 55, 21, &cfg.model))
        .collect();
    let refs: Vec<_> = sc.iter().collect();
    let b = Batch::new(&refs, &cfg.model);
    let mut be = CpuBackend::<f32>::new();
    let ps = ParamSet::init(&cfg.model, 0);
    let model = LaneGcn::new(&mut be, &cfg.model, &ps);
    let bt = DevBatch::upload(&mut be, &b, &cfg.model);
    for i in 0..4 {
        let t = std::time::Instant::now();
        let _ = model.loss_and_grads(&mut be, &bt, &cfg.loss);
        println!(
            "step {i}: {:.3} s ({} nodes, {} actors)",
            t.elapsed().as_secs_f64(),
            b.num_nodes(),
            b.num_actors()
        );
    }
}
