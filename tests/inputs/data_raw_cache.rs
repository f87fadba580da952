//! Raw sources streamed through a cache built on first use: the batches are those of the
//! in-memory load, bit for bit (real AV1 data); the cache is reused while the inputs are the
//! same and rebuilt when one changes; a cache of another format version is refused whole.

use lanegcn::config::Config;
use lanegcn::data::cache::{encode, CacheSet};
use lanegcn::data::pipeline::{prepare, PipelineOptions, Rotation, ScenarioSet};
use lanegcn::data::source::{cached_raw_source, DataSource, LoadOptions};
use lanegcn::data::Scenario;
use std::path::{Path, PathBuf};

const SHARED: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data");

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lanegcn_rawcache_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn maps() -> PathBuf {
    Path::new(SHARED).join("argoverse1/map_files")
}

/// Every batch of epoch 2 (rotation on, a shuffled order, the pipeline's workers), as exact text.
fn batches(set: &dyn ScenarioSet, cfg: &Config, bs: usize) -> Vec<String> {
    let order = lanegcn::run::order::epoch_order(set.len(), 4, 2);
    let mut out = Vec::new();
    lanegcn::data::pipeline::run_ordered(
        0..set.len().div_ceil(bs),
        &PipelineOptions::default(),
        |bi| {
            let rot = Rotation {
                seed: 4,
                epoch: 2,
                batch: bi,
                slot0: 0,
                max_deg: cfg.augment.rot_deg,
            };
            let idx = &order[bi * bs..((bi + 1) * bs).min(set.len())];
            prepare(set, idx, &cfg.model, Some(rot)).map(|p| format!("{:?}", p.batch))
        },
        |_, b| {
            out.push(b?);
            Ok(true)
        },
    )
    .unwrap();
    out
}

#[test]
fn cached_raw_av1_gives_the_in_memory_batches() {
    let root = tmp("ident");
    let src = DataSource::Av1 {
        dir: Path::new(SHARED).join("argoverse1/val"),
        maps: Some(maps()),
    };
    let opts = LoadOptions::default();
    let (mem, rep) = src.load_scenarios(&opts).unwrap();
    assert_eq!(rep.total, 225);
    let (dir, reused) = cached_raw_source(&src, &opts, &root).unwrap();
    assert!(!reused);
    let set = CacheSet::open(&dir).unwrap();
    assert_eq!(set.len(), mem.len());
    assert_eq!(set.manifest.build_report().total, 225);
    for (i, s) in mem.iter().enumerate() {
        assert_eq!(encode(&set.get(i).unwrap()), encode(s), "scenario {i}");
    }
    let mut cfg = Config::default();
    cfg.augment.rot_deg = 15.0;
    let mem_set: &[Scenario] = &mem;
    let a = batches(&mem_set, &cfg, 16);
    assert_eq!(a.len(), 15);
    assert_eq!(a, batches(&set, &cfg, 16));
    // Opened again: the same folder, reused.
    assert_eq!(cached_raw_source(&src, &opts, &root).unwrap(), (dir, true));
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_changed_input_gives_a_fresh_cache() {
    let d = tmp("key");
    let raw = d.join("raw");
    std::fs::create_dir_all(&raw).unwrap();
    let sample = Path::new(SHARED).join("argoverse1/forecasting_sample/data");
    for f in ["2645.csv", "3700.csv", "3861.csv"] {
        std::fs::copy(sample.join(f), raw.join(f)).unwrap();
    }
    let src = DataSource::Av1 {
        dir: raw.clone(),
        maps: Some(maps()),
    };
    let opts = LoadOptions::default();
    let root = d.join("caches");
    let (a, reused) = cached_raw_source(&src, &opts, &root).unwrap();
    assert!(!reused);
    assert_eq!(
        cached_raw_source(&src, &opts, &root).unwrap(),
        (a.clone(), true)
    );
    // Another number of scales is another cache.
    let three = LoadOptions {
        num_scales: Some(3),
        ..Default::default()
    };
    let (b, reused) = cached_raw_source(&src, &three, &root).unwrap();
    assert!(!reused && b != a);
    assert_eq!(CacheSet::open(&b).unwrap().manifest.config.num_scales, 3);
    // A file removed: another key; the build's skip report is kept in the cache.
    std::fs::remove_file(raw.join("3700.csv")).unwrap();
    std::fs::write(raw.join("9.csv"), "not,a\nforecasting,csv\n").unwrap();
    let (c, reused) = cached_raw_source(&src, &opts, &root).unwrap();
    assert!(!reused && c != a);
    let set = CacheSet::open(&c).unwrap();
    assert_eq!(set.len(), 2);
    let rep = set.manifest.build_report();
    assert_eq!((rep.total, rep.skipped.len()), (3, 1), "{rep}");
    assert!(rep.skipped[0].0.ends_with("9.csv"), "{rep}");
    // No temporary build folder is left behind.
    let names: Vec<String> = std::fs::read_dir(&root)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| n.starts_with("av1-")), "{names:?}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_cache_of_another_version_is_refused_whole() {
    let d = tmp("version");
    let src = DataSource::Synthetic { n: 6, seed: 2 };
    lanegcn::data::source::build_cache(&src, &d, 3, &LoadOptions::default(), false).unwrap();
    let p = d.join("shard_00001.lgshard");
    let good = std::fs::read(&p).unwrap();
    // Version 1: byte-wise checksums; version 2: plain records.
    for v in [1u8, 2] {
        let mut b = good.clone();
        b[8] = v;
        std::fs::write(&p, b).unwrap();
        let e = format!("{:#}", CacheSet::open(&d).err().unwrap());
        assert!(
            e.contains("shard_00001.lgshard")
                && e.contains(&format!("cache version {v}"))
                && e.contains("re-run preprocess (with --replace)"),
            "{e}"
        );
    }
    let _ = std::fs::remove_dir_all(&d);
}
