//! The GPU backend's float32 error, measured against the CPU backend in float64 on real
//! batches, stays within a stated factor of the CPU backend's own float32 error on the same
//! batches: a kernel change that loses precision (a sum order that grows error, an f16
//! intermediate, a less accurate rsqrt) fails here even while the 1e-3 fixture check passes.

use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::gpu::GpuBackend;
use lanegcn::config::Config;
use lanegcn::data::source::{DataSource, LoadOptions};
use lanegcn::model::ParamSet;
use lanegcn::precision::{errors, run_batch, Dist};

/// GPU deviation allowed over the CPU f32 deviation (median and max over tensors), and a
/// floor below which any deviation passes (a few f32 ulps of accumulated rounding).
const FACTOR: f64 = 4.0;
const FLOOR: f64 = 1e-5;

#[test]
fn gpu_float32_error_is_within_a_factor_of_the_cpu_float32_error() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared");
    let cfg = Config::default();
    let mut ps = ParamSet::zeros(&cfg.model);
    ps.load_safetensors(format!("{root}/fixtures/official_lanegcn/weights.safetensors").as_ref())
        .expect("fixture weights");
    let src: DataSource = format!("av1:{root}/data/argoverse1/val/data")
        .parse()
        .unwrap();
    let (sc, _) = src
        .load_scenarios(&LoadOptions {
            limit: Some(8),
            ..Default::default()
        })
        .expect("val sequences");
    let mut gpu = GpuBackend::new().unwrap_or_else(|e| {
        panic!("the GPU tests need a wgpu adapter (CI installs Mesa lavapipe): {e:#}")
    });
    for b in sc.chunks(4).take(2) {
        let b: Vec<_> = b.iter().collect();
        let (r64, _) = run_batch(&mut CpuBackend::<f64>::new(), &ps, &b);
        let (r32, _) = run_batch(&mut CpuBackend::<f32>::new(), &ps, &b);
        let (rg, _) = run_batch(&mut gpu, &ps, &b);
        let (ec, eg) = (errors(&r64, &r32, &ps.names), errors(&r64, &rg, &ps.names));
        let d = |e: &lanegcn::precision::Errors| {
            Dist::of(&e.grads.iter().map(|g| g.1).collect::<Vec<_>>())
        };
        let (dc, dg) = (d(&ec), d(&eg));
        println!("cpu f32 {dc:?}\ngpu     {dg:?}");
        for (what, c, g) in [("median", dc.median, dg.median), ("max", dc.max, dg.max)] {
            assert!(
                g <= (FACTOR * c).max(FLOOR),
                "GPU gradient deviation from f64 ({what} over tensors) {g:.3e} exceeds \
                 {FACTOR} × the CPU f32 deviation {c:.3e}"
            );
        }
        for ((n, c), (_, g)) in ec.stages.iter().zip(&eg.stages) {
            assert!(
                *g <= (FACTOR * c).max(FLOOR),
                "forward stage {n}: GPU deviation {g:.3e} vs CPU f32 {c:.3e}"
            );
        }
    }
}
