//! Streaming from a cache and the worker pipeline give exactly the batches of in-memory,
//! serial preparation: same scenarios, same order, same augmentation, bit for bit.

use lanegcn::config::Config;
use lanegcn::data::cache::{read_cache_dir, CacheSet};
use lanegcn::data::pipeline::{prepare, run_ordered, PipelineOptions, Rotation, ScenarioSet};
use lanegcn::data::source::{build_cache, DataSource, LoadOptions};
use lanegcn::data::Scenario;
use lanegcn::run::order::epoch_order;
use lanegcn::run::training::{train, TrainData, TrainOptions};
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lanegcn_stream_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A cache of `n` synthetic scenarios in shards of 7 (so batches cross shards).
fn cache(name: &str, n: usize) -> PathBuf {
    let d = tmp(name);
    let src = DataSource::Synthetic { n, seed: 11 };
    build_cache(&src, &d, 7, &LoadOptions::default(), false).unwrap();
    d
}

/// Every batch of an epoch, as text: `Debug` prints each f32 exactly, so equal text is equal
/// bits (signed zeros included).
fn epoch_batches(
    set: &dyn ScenarioSet,
    cfg: &Config,
    bs: usize,
    seed: u64,
    epoch: usize,
    pipe: &PipelineOptions,
) -> Vec<String> {
    let order = epoch_order(set.len(), seed, epoch);
    let mut out = Vec::new();
    run_ordered(
        0..set.len() / bs,
        pipe,
        |bi| {
            let rot = Rotation {
                seed,
                epoch,
                batch: bi,
                slot0: 0,
                max_deg: cfg.augment.rot_deg,
            };
            // With a GPU's device tables: they too are a function of the batch alone.
            let layout = lanegcn::diagnostics::memory::gpu_table_layout(Default::default());
            let idx = &order[bi * bs..(bi + 1) * bs];
            prepare(set, idx, &cfg.model, Some(rot), &layout).map(|p| (p.batch, p.tables))
        },
        |bi, b| {
            assert_eq!(bi, out.len());
            out.push(format!("{:?}", b?));
            Ok(true)
        },
    )
    .unwrap();
    out
}

fn serial() -> PipelineOptions {
    PipelineOptions {
        workers: 0,
        depth: 1,
    }
}

#[test]
fn streamed_and_in_memory_batches_are_identical() {
    let d = cache("ident", 26);
    let (mem, rep) = read_cache_dir(&d).unwrap();
    assert!(rep.skipped.is_empty());
    let streamed = CacheSet::open(&d).unwrap();
    assert_eq!(streamed.len(), mem.len());
    let mut cfg = Config::default();
    cfg.augment.rot_deg = 20.0;
    let mem_set: &[Scenario] = &mem;
    for epoch in [0, 3] {
        let a = epoch_batches(&mem_set, &cfg, 4, 9, epoch, &serial());
        let b = epoch_batches(&streamed, &cfg, 4, 9, epoch, &serial());
        assert_eq!(a.len(), 6);
        assert_eq!(a, b, "epoch {epoch}");
    }
    // Another epoch is another order (the comparison above is not vacuous).
    assert_ne!(
        epoch_batches(&mem_set, &cfg, 4, 9, 0, &serial()),
        epoch_batches(&mem_set, &cfg, 4, 9, 1, &serial())
    );
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn workers_give_the_serial_batches_in_order() {
    let d = cache("workers", 30);
    let set = CacheSet::open(&d).unwrap();
    let mut cfg = Config::default();
    cfg.augment.rot_deg = 30.0;
    let want = epoch_batches(&set, &cfg, 3, 2, 1, &serial());
    for (workers, depth) in [(1, 1), (2, 2), (3, 1), (5, 3)] {
        let pipe = PipelineOptions { workers, depth };
        assert_eq!(
            epoch_batches(&set, &cfg, 3, 2, 1, &pipe),
            want,
            "{workers} workers, depth {depth}"
        );
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn stopping_early_stops_the_workers() {
    let pipe = PipelineOptions {
        workers: 3,
        depth: 1,
    };
    let mut seen = Vec::new();
    run_ordered(
        0..1000,
        &pipe,
        |bi| bi * 2,
        |bi, v| {
            assert_eq!(v, bi * 2);
            seen.push(bi);
            Ok(bi < 4)
        },
    )
    .unwrap();
    assert_eq!(seen, vec![0, 1, 2, 3, 4]);
    let e = run_ordered(
        0..50,
        &pipe,
        |bi| bi,
        |bi, _| {
            anyhow::ensure!(bi != 7, "stop at 7");
            Ok(true)
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("stop at 7"));
}

/// A panic in the consumer reaches the caller, and the workers, waiting at the gate for a
/// batch that will never be consumed, are released rather than keeping the call from
/// returning.
#[test]
fn a_panicking_consumer_propagates_and_releases_the_workers() {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let r = std::panic::catch_unwind(|| {
            let pipe = PipelineOptions {
                workers: 2,
                depth: 1,
            };
            let _ = run_ordered(
                0..100,
                &pipe,
                |bi| bi,
                |bi, _| {
                    assert!(bi != 3, "consumer fails at batch 3");
                    Ok(true)
                },
            );
        });
        let _ = tx.send(r.is_err());
    });
    let panicked = rx
        .recv_timeout(std::time::Duration::from_secs(60))
        .expect("run_ordered hung after its consumer panicked");
    assert!(panicked, "the consumer's panic did not reach the caller");
}

/// Counts the values alive at once: made by the workers, dropped by the consumer.
struct Counted<'a> {
    bi: usize,
    alive: &'a std::sync::atomic::AtomicUsize,
}

impl Drop for Counted<'_> {
    fn drop(&mut self) {
        self.alive.fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
    }
}

#[test]
fn prepared_batches_alive_never_exceed_depth_plus_one() {
    use std::sync::atomic::{AtomicUsize, Ordering::SeqCst};
    for (workers, depth) in [(2, 2), (3, 1), (5, 3), (1, 2)] {
        let pipe = PipelineOptions { workers, depth };
        let alive = AtomicUsize::new(0);
        let most = AtomicUsize::new(0);
        let mut seen = 0;
        run_ordered(
            0..60,
            &pipe,
            |bi| {
                let now = alive.fetch_add(1, SeqCst) + 1;
                most.fetch_max(now, SeqCst);
                Counted { bi, alive: &alive }
            },
            |bi, c| {
                assert_eq!(c.bi, bi);
                seen += 1;
                // A slow step: the workers run ahead as far as they may.
                std::thread::sleep(std::time::Duration::from_millis(2));
                Ok(true)
            },
        )
        .unwrap();
        assert_eq!(seen, 60);
        assert_eq!(alive.load(SeqCst), 0);
        let most = most.load(SeqCst);
        assert!(
            (2..=depth + 1).contains(&most),
            "{workers} workers, depth {depth}: {most} alive at once"
        );
    }
}

#[test]
fn training_streamed_from_a_cache_matches_training_in_memory() {
    let d = cache("train", 24);
    let (mem, _) = read_cache_dir(&d).unwrap();
    let set = CacheSet::open(&d).unwrap();
    let mut cfg = Config::default();
    cfg.model.channels = 16;
    cfg.model.actor_widths = vec![8, 16, 16];
    cfg.model.num_lane_blocks = 1;
    cfg.model.num_att_blocks = 1;
    cfg.augment.rot_deg = 10.0;
    let run = |name: &str| TrainOptions {
        epochs: 2,
        batch_size: 4,
        seed: 3,
        out: tmp(name),
        log_every: 100,
        max_steps: Some(9),
        ..Default::default()
    };
    let mut be = lanegcn::backend::cpu::CpuBackend::<f32>::new();
    let a = train(&mut be, &cfg, &run("mem"), TrainData::scenarios(&mem, None)).unwrap();
    let pipe = PipelineOptions {
        workers: 2,
        depth: 2,
    };
    let mut be = lanegcn::backend::cpu::CpuBackend::<f32>::new();
    let b = train(
        &mut be,
        &cfg,
        &run("stream"),
        TrainData::sets(&set, None).pipeline(pipe),
    )
    .unwrap();
    assert_eq!(a.steps, 9);
    assert_eq!(b.steps, 9);
    assert_eq!(
        a.last_loss.unwrap().to_bits(),
        b.last_loss.unwrap().to_bits()
    );
    for (x, y) in a.params.values.iter().zip(&b.params.values) {
        assert!(x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()));
    }
    for n in ["mem", "stream", "train"] {
        let _ = std::fs::remove_dir_all(tmp(n));
    }
}
