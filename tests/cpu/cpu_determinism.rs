//! The CPU backend is deterministic: a training step gives bit-identical gradients when
//! repeated and when run with a different number of threads (every reduction has a fixed
//! order; the GEMM splits only the output between threads).

use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::{LaneConvOps, TensorOps};
use lanegcn::config::Config;
use lanegcn::data::batch::Batch;
use lanegcn::data::toy::toy_scenario;
use lanegcn::model::{BatchTables, DevBatch, LaneGcn, ParamSet};

/// Gradients of one step on two toy scenarios of `actors` actors and a `lanes`-lane map.
fn grads_with_threads(threads: usize, actors: usize, lanes: usize) -> Vec<Vec<f32>> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let cfg = Config::default();
        let sc: Vec<_> = (0..2)
            .map(|i| toy_scenario(40 + i, actors, lanes, 15, &cfg.model))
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
    let a = grads_with_threads(2, 12, 20);
    let b = grads_with_threads(2, 12, 20);
    let c = grads_with_threads(1, 12, 20);
    assert!(a == b, "repeated step differs");
    assert!(a == c, "1-thread and 2-thread steps differ");
}

/// At AV1 sizes (over 2,048 lane nodes in the batch) the GEMMs take their row-band and
/// k-band splits; those must not depend on the thread count either.
#[test]
fn large_step_is_bit_identical_across_thread_counts() {
    let a = grads_with_threads(2, 30, 120);
    let c = grads_with_threads(1, 30, 120);
    let b = grads_with_threads(3, 30, 120);
    assert!(a == c, "1-thread and 2-thread steps differ");
    assert!(a == b, "3-thread and 2-thread steps differ");
}

/// The batch's tables built on another thread, as the data workers build them, give the
/// step of the inline upload (`DevBatch::upload`) bit for bit, on the f32 and f64 CPU.
#[test]
fn step_with_worker_built_tables_is_bit_identical() {
    fn both<R: lanegcn::backend::cpu::Real>(b: &Batch, cfg: &lanegcn::config::ModelConfig) {
        let mut be = CpuBackend::<R>::new();
        let inline =
            crate::common::step_digest(&mut be, cfg, b, |be, b| DevBatch::upload(be, b, cfg));
        let layout = be.table_layout();
        let tables = std::thread::scope(|s| {
            s.spawn(|| BatchTables::new(b, cfg, &layout))
                .join()
                .unwrap()
        });
        let worker = crate::common::step_digest(&mut be, cfg, b, |be, b| {
            DevBatch::upload_tables(be, b, &tables, cfg)
        });
        eprintln!("{}: step digest {inline:016x}", be.name());
        assert_eq!(
            inline,
            worker,
            "{}: the worker-built tables change the step",
            be.name()
        );
    }
    let cfg = Config::default().model;
    let sc: Vec<_> = (0..2)
        .map(|i| toy_scenario(60 + i, 6, 6, 10, &cfg))
        .collect();
    let refs: Vec<_> = sc.iter().collect();
    let b = Batch::new(&refs, &cfg);
    both::<f32>(&b, &cfg);
    both::<f64>(&b, &cfg);
}
