//! The CPU backend is deterministic: a training step gives bit-identical gradients when
//! repeated and when run with a different number of threads (every reduction has a fixed
//! order; the GEMM splits only the output between threads).

use lanegcn::backend::cpu::CpuBackend;
use lanegcn::config::Config;
use lanegcn::data::batch::Batch;
use lanegcn::data::toy::toy_scenario;
use lanegcn::model::{DevBatch, LaneGcn, ParamSet};

fn grads_with_threads(threads: usize) -> Vec<Vec<f32>> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let cfg = Config::default();
        let sc: Vec<_> = (0..2)
            .map(|i| toy_scenario(40 + i, 12, 20, 15, &cfg.model))
            .collect();
        let refs: Vec<_> = sc.iter().collect();
        let b = Batch::new(&refs, &cfg.model);
        let mut be = CpuBackend::<f32>::new();
        let model = LaneGcn::new(&mut be, &cfg.model, &ParamSet::init(&cfg.model, 5));
        let bt = DevBatch::upload(&mut be, &b, &cfg.model);
        let (_, g, _) = model.loss_and_grads(&mut be, &bt, &cfg.loss);
        g.into_iter().map(|t| t.data.to_vec()).collect()
    })
}

#[test]
fn step_is_bit_identical_across_repeats_and_thread_counts() {
    let a = grads_with_threads(2);
    let b = grads_with_threads(2);
    let c = grads_with_threads(1);
    assert!(a == b, "repeated step differs");
    assert!(a == c, "1-thread and 2-thread steps differ");
}
