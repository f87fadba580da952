//! The GPU GEMM kernels side by side on LaneGCN's product shapes, timed with timestamp
//! queries: `cargo run --release --example gemm_kernels [-- ROWS]` (default 4000 rows, the
//! lavapipe size of `benches/gpu_kernels.rs`). For each shape: the GFLOP/s of the tiled kernel
//! per tile shape (64×64 with vec4 accesses and with scalar ones, 128×64, 64×128, 64×32, vec4
//! where the shape allows), of the barrier-free `gemm_small`, and of what `Auto` picks, with
//! the kernels each ran (timestamp labels). The adapter:
//! `WGPU_ADAPTER_NAME`, else the best one, software ones allowed (`lanegcn::device`).
use lanegcn::backend::gpu::{GemmChoice, GemmTile};
use lanegcn::backend::prelude::*;
use lanegcn::backend::DxInto;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn rnd(seed: u64, n: usize) -> Vec<f32> {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| r.gen_range(-1.0..1.0)).collect()
}

fn main() {
    let rows: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(4000);
    let mut g = lanegcn::device::open_for_examples().expect("a wgpu adapter");
    println!("adapter: {}", g.name());
    let c = 128;
    // (label, M, N, K, lhs, rhs): y = x·wᵀ, the stacked LaneConv Z, dx = dy·w, dw = dyᵀ·x.
    let shapes: Vec<(&str, usize, usize)> = vec![
        ("linear N×128·128×128", rows, c),
        ("stacked LaneConv N×128·128×1920", rows, 15 * c),
    ];
    let max_bytes = g.context().limits.max_storage_buffer_binding_size as usize;
    for (label, n, o) in shapes {
        // The N × 1920 product must fit one storage binding.
        let n = n.min(max_bytes / (4 * o));
        let label = format!("{label} (N = {n})");
        let x = g.upload(&rnd(1, n * c), &[n, c]);
        let w = g.upload(&rnd(2, o * c), &[o, c]);
        let dy = g.upload(&rnd(3, n * o), &[n, o]);
        let tile = |tile, scalar| GemmChoice::Tile { tile, scalar };
        for (kind, choice) in [
            ("auto", GemmChoice::Auto),
            ("64x64", GemmChoice::Tiled),
            ("64x64 scalar", GemmChoice::TiledScalar),
            ("128x64", tile(GemmTile::T128x64, false)),
            ("64x128", tile(GemmTile::T64x128, false)),
            ("64x32", tile(GemmTile::T64x32, false)),
            ("small", GemmChoice::Small),
        ] {
            g.set_gemm_kernel(choice);
            // Warm-up (pipelines, pool), then timed.
            let _ = g.linear_forward(&x, &w, None);
            let _ = g.linear_backward(&x, &w, &dy, DxInto::New, false);
            g.sync();
            if !g.set_timing(true) {
                println!("no timestamp queries on this adapter");
                return;
            }
            g.reset_timings();
            let reps = 3;
            for _ in 0..reps {
                let _ = g.linear_forward(&x, &w, None);
                let _ = g.linear_backward(&x, &w, &dy, DxInto::New, false);
            }
            let timings = g.kernel_timings();
            let mut ran: Vec<String> = timings
                .iter()
                .filter(|k| k.kernel.starts_with("gemm"))
                .map(|k| k.kernel.to_string())
                .collect();
            ran.dedup();
            let ms: f64 = timings
                .iter()
                .filter(|k| k.kernel.starts_with("gemm"))
                .map(|k| k.total_ms)
                .sum::<f64>()
                / reps as f64;
            g.set_timing(false);
            let flop = 3.0 * 2.0 * (n * o * c) as f64;
            println!(
                "{label:46} {kind:12}: forward + dx + dw {ms:9.2} ms  {:7.2} GFLOP/s  ({})",
                flop / ms * 1e-6,
                ran.join(", ")
            );
        }
    }
}
