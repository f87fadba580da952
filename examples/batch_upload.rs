//! Host time of a batch's device tables and of its upload, per batch size, on the GPU:
//! `BatchTables::new` (what the data workers build with each batch), `DevBatch::upload_tables`
//! (what the training thread still does: one write) and `DevBatch::upload` (both, inline),
//! median of REPS (default 5) after a warm-up, with the writes and bytes of one upload.
//! `cargo run --release --example batch_upload -- [batch ...]` (default 2 8), on the bench's
//! synthetic AV1-sized scenes (30 actors, ~1,150 lane nodes each) and the default model.
//! The adapter: `WGPU_ADAPTER_NAME`, else the best one (software adapters allowed).
use lanegcn::backend::gpu::GpuBackend;
use lanegcn::backend::prelude::*;
use lanegcn::config::Config;
use lanegcn::data::batch::Batch;
use lanegcn::data::toy::toy_scenario;
use lanegcn::model::{BatchTables, DevBatch};
use std::time::Instant;

fn median_ms(mut f: impl FnMut(), reps: usize) -> f64 {
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn main() -> anyhow::Result<()> {
    lanegcn::device::quiet_headless_probe();
    let sizes: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse())
        .collect::<Result<_, _>>()?;
    let sizes = if sizes.is_empty() { vec![2, 8] } else { sizes };
    let reps: usize = std::env::var("REPS")
        .ok()
        .and_then(|r| r.parse().ok())
        .unwrap_or(5);
    let cfg = Config::default().model;
    let mut g = GpuBackend::new()?;
    println!("adapter: {}", g.name());
    for bs in sizes {
        let sc: Vec<_> = (0..bs)
            .map(|i| toy_scenario(1000 + i as u64, 30, 55, 21, &cfg))
            .collect();
        let refs: Vec<_> = sc.iter().collect();
        let b = Batch::new(&refs, &cfg);
        let layout = g.table_layout();
        let tables = BatchTables::new(&b, &cfg, &layout);
        drop(DevBatch::upload(&mut g, &b, &cfg));
        let build = median_ms(|| drop(BatchTables::new(&b, &cfg, &layout)), reps);
        let c0 = g.counters();
        drop(DevBatch::upload_tables(&mut g, &b, &tables, &cfg));
        let c1 = g.counters();
        let upload = median_ms(
            || drop(DevBatch::upload_tables(&mut g, &b, &tables, &cfg)),
            reps,
        );
        let inline = median_ms(|| drop(DevBatch::upload(&mut g, &b, &cfg)), reps);
        g.sync();
        println!(
            "batch {bs} ({} lane nodes): tables {build:.2} ms (data workers), upload {upload:.2} ms \
             in {} write(s) of {} bytes (training thread); both inline {inline:.2} ms",
            b.num_nodes(),
            c1.upload_writes - c0.upload_writes,
            c1.upload_bytes - c0.upload_bytes,
        );
    }
    Ok(())
}
