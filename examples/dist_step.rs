//! Throughput of data-parallel training steps (forward, loss, backward, gradient exchange,
//! Adam) on the CPU backend: the default model on synthetic scenarios, the global batch split
//! among the ranks.
//!
//! cargo build --release --features mpi --example dist_step
//! RAYON_NUM_THREADS=1 mpirun -np N target/release/examples/dist_step [global batch] [steps]

use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::prelude::*;
use lanegcn::backend::AdamParams;
use lanegcn::config::Config;
use lanegcn::data::batch::Batch;
use lanegcn::data::preprocess::PreprocessConfig;
use lanegcn::data::synthetic::{SyntheticConfig, SyntheticWorld};
use lanegcn::data::Scenario;
use lanegcn::dist;
use lanegcn::model::{DevBatch, LaneGcn};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let bs: usize = args.next().map_or(Ok(8), |a| a.parse())?;
    let steps: usize = args.next().map_or(Ok(6), |a| a.parse())?;
    let c = dist::init()?;
    let share = dist::batch_share(bs, c.rank(), c.size())?;
    let cfg = Config::default();
    let mc = &cfg.model;
    let world = SyntheticWorld::new(&SyntheticConfig::default(), 0);
    let pc = PreprocessConfig::av1();
    let data: Vec<Scenario> = (0..(bs * (steps + 1)) as u64)
        .map(|i| world.scenario(i, &pc))
        .collect::<anyhow::Result<_>>()?;
    let init = lanegcn::model::torch_init::init_params(mc, cfg.init.rng, 0);
    let mut be = CpuBackend::<f32>::new();
    let mut model = LaneGcn::new(&mut be, mc, &init);
    let mut m: Vec<_> = init.shapes.iter().map(|s| be.zeros(s)).collect();
    let mut v: Vec<_> = init.shapes.iter().map(|s| be.zeros(s)).collect();
    let (mut t_step, mut t_exchange) = (0.0f64, 0.0f64);
    // Step 0 warms up (allocations, connections) and is not timed.
    for step in 0..=steps {
        let global = &data[step * bs..(step + 1) * bs];
        let refs: Vec<&Scenario> = global[share.clone()].iter().collect();
        c.barrier();
        let t0 = Instant::now();
        let batch = Batch::new(&refs, mc);
        let bt = DevBatch::upload(&mut be, &batch, mc);
        let (t, mut grads, _) = model.loss_and_grads(&mut be, &bt, &cfg.loss);
        be.download(&t);
        let t1 = Instant::now();
        dist::step::sum_grads(&mut be, c.as_ref(), &mut grads);
        let dt_x = t1.elapsed().as_secs_f64();
        let ap = AdamParams {
            lr: 1e-3,
            beta1: cfg.optim.beta1,
            beta2: cfg.optim.beta2,
            eps: cfg.optim.eps,
            step: step as u64 + 1,
        };
        be.adam_step_all(&mut model.params, &grads, &mut m, &mut v, &ap);
        c.barrier();
        if step > 0 {
            t_step += t0.elapsed().as_secs_f64();
            t_exchange += dt_x;
        }
    }
    if c.rank() == 0 {
        println!(
            "ranks {} | global batch {bs} | {:.2} scenarios/s | step {:.0} ms, of which gradient exchange {:.0} ms | {} parameters in {} tensors",
            c.size(),
            (bs * steps) as f64 / t_step,
            t_step / steps as f64 * 1e3,
            t_exchange / steps as f64 * 1e3,
            init.values.iter().map(Vec::len).sum::<usize>(),
            init.values.len()
        );
    }
    Ok(())
}
