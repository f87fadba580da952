//! The shard cache: exact round trip, streaming build from a source, corruption detection, and
//! its integrity: manifest, refusal of a mismatched model, --replace, stale shards, failed builds.

use lanegcn::data::cache::{encode, read_cache_dir, read_shard, write_shard, CacheSet, Manifest};
use lanegcn::data::source::{build_cache, DataSource, LoadOptions};
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lanegcn_cache_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn synthetic(n: usize) -> Vec<lanegcn::data::Scenario> {
    let (sc, rep) = DataSource::Synthetic { n, seed: 5 }
        .load_scenarios(&LoadOptions::default())
        .unwrap();
    assert!(rep.skipped.is_empty(), "{rep}");
    sc
}

#[test]
fn shard_round_trip_is_exact() {
    let sc = synthetic(20);
    let d = tmp("rt");
    let p = d.join("a.lgshard");
    write_shard(&p, &sc).unwrap();
    let back = read_shard(&p).unwrap();
    assert_eq!(back.len(), sc.len());
    for (a, b) in sc.iter().zip(&back) {
        assert_eq!(encode(a), encode(b));
        assert_eq!(a.theta.to_bits(), b.theta.to_bits());
        assert_eq!(a.graph.pre, b.graph.pre);
        assert_eq!(a.graph.left, b.graph.left);
        assert_eq!(a.track_ids, b.track_ids);
    }
    // Empty shard.
    write_shard(&d.join("empty.lgshard"), &[]).unwrap();
    assert!(read_shard(&d.join("empty.lgshard")).unwrap().is_empty());
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn build_cache_streams_into_shards() {
    let d = tmp("build");
    let src = DataSource::Synthetic { n: 30, seed: 5 };
    let sum = build_cache(&src, &d, 8, &LoadOptions::default(), false).unwrap();
    assert_eq!(sum.shards.len(), 4);
    assert_eq!(sum.scenarios, 30);
    let (sc, rep) = DataSource::Cache { dir: d.clone() }
        .load_scenarios(&LoadOptions::default())
        .unwrap();
    assert_eq!((rep.total, rep.skipped.len()), (4, 0));
    let direct = synthetic(30);
    assert_eq!(sc.len(), 30);
    for (a, b) in sc.iter().zip(&direct) {
        assert_eq!(encode(a), encode(b));
    }
    // No temporary files left behind.
    let names: Vec<String> = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        names
            .iter()
            .all(|n| n.ends_with(".lgshard") || n == "manifest.json"),
        "{names:?}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn corrupt_shards_are_detected_and_skipped() {
    let sc = synthetic(6);
    let d = tmp("corrupt");
    for k in 0..4 {
        write_shard(&d.join(format!("s{k}.lgshard")), &sc[..3]).unwrap();
    }
    let flip = |name: &str, at: usize| {
        let p = d.join(name);
        let mut b = std::fs::read(&p).unwrap();
        let i = if at == usize::MAX { b.len() - 10 } else { at };
        b[i] ^= 0x40;
        std::fs::write(&p, b).unwrap();
    };
    flip("s1.lgshard", usize::MAX); // payload byte
    flip("s2.lgshard", 0); // magic
    let p3 = d.join("s3.lgshard");
    let b = std::fs::read(&p3).unwrap();
    std::fs::write(&p3, &b[..b.len() / 2]).unwrap(); // truncated
    let e = format!("{:#}", read_shard(&d.join("s1.lgshard")).unwrap_err());
    assert!(e.contains("s1.lgshard") && e.contains("checksum"), "{e}");
    let e = format!("{:#}", read_shard(&d.join("s2.lgshard")).unwrap_err());
    assert!(e.contains("magic"), "{e}");
    let e = format!("{:#}", read_shard(&p3).unwrap_err());
    assert!(e.contains("s3.lgshard"), "{e}");
    let (ok, rep) = read_cache_dir(&d).unwrap();
    assert_eq!(ok.len(), 3);
    assert_eq!((rep.total, rep.skipped.len()), (4, 3), "{rep}");
    // Another version is refused with a clear message.
    let p0 = d.join("s0.lgshard");
    let mut b = std::fs::read(&p0).unwrap();
    b[8] = 9;
    std::fs::write(&p0, b).unwrap();
    let e = format!("{:#}", read_shard(&p0).unwrap_err());
    assert!(e.contains("version 9"), "{e}");
    let e = format!("{:#}", read_cache_dir(&tmp("none")).unwrap_err());
    assert!(e.contains("no *.lgshard"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn manifest_records_the_build_and_a_mismatched_model_is_refused() {
    let d = tmp("manifest");
    let src = DataSource::Synthetic { n: 10, seed: 5 };
    let opts = LoadOptions {
        limit: None,
        num_scales: Some(3),
    };
    build_cache(&src, &d, 4, &opts, false).unwrap();
    let m = Manifest::read(&d).unwrap().unwrap();
    assert_eq!(m.scenarios(), 10);
    assert_eq!(m.shards.len(), 3);
    let c = &m.config;
    assert_eq!(
        (c.source.as_str(), c.num_scales, c.obs_steps, c.pred_steps),
        ("synthetic", 3, 20, 30)
    );
    assert_eq!(c.crop, [-100.0, 100.0, -100.0, 100.0]);
    let mut model = lanegcn::config::ModelConfig {
        num_scales: 3,
        ..Default::default()
    };
    c.check_model(&model, "cache").unwrap();
    model.num_scales = 6;
    model.pred_steps = 60;
    let e = format!("{:#}", c.check_model(&model, "cache").unwrap_err());
    assert!(
        e.contains("number of scales: cache 3, model 6")
            && e.contains("predicted steps: cache 30, model 60")
            && !e.contains("observed"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn existing_cache_is_kept_unless_replaced() {
    let d = tmp("replace");
    build_cache(
        &DataSource::Synthetic { n: 12, seed: 5 },
        &d,
        4,
        &LoadOptions::default(),
        false,
    )
    .unwrap();
    let before = std::fs::read(d.join("shard_00000.lgshard")).unwrap();
    let small = DataSource::Synthetic { n: 5, seed: 6 };
    let e = format!(
        "{:#}",
        build_cache(&small, &d, 4, &LoadOptions::default(), false).unwrap_err()
    );
    assert!(
        e.contains("already holds a cache") && e.contains("--replace"),
        "{e}"
    );
    assert_eq!(
        std::fs::read(d.join("shard_00000.lgshard")).unwrap(),
        before
    );
    // --replace removes the old shards first: none of the 3 old ones survives.
    build_cache(&small, &d, 4, &LoadOptions::default(), true).unwrap();
    assert!(!d.join("shard_00002.lgshard").exists());
    let (sc, _) = read_cache_dir(&d).unwrap();
    assert_eq!(sc.len(), 5);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn stale_shards_are_never_read() {
    let d = tmp("stale");
    build_cache(
        &DataSource::Synthetic { n: 9, seed: 5 },
        &d,
        4,
        &LoadOptions::default(),
        false,
    )
    .unwrap();
    // A shard the manifest does not list (left by an older build, copied in by hand).
    write_shard(&d.join("shard_00007.lgshard"), &synthetic(6)).unwrap();
    std::fs::write(d.join("shard_00008.lgshard"), b"garbage").unwrap();
    let (sc, rep) = read_cache_dir(&d).unwrap();
    assert_eq!((sc.len(), rep.total, rep.skipped.len()), (9, 3, 0), "{rep}");
    let set = CacheSet::open(&d).unwrap();
    assert_eq!(set.len(), 9);
    for (i, s) in sc.iter().enumerate() {
        assert_eq!(encode(&set.get(i).unwrap()), encode(s));
        assert_eq!(set.num_nodes(i), s.graph.num_nodes);
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_build_in_which_every_input_fails_is_an_error() {
    let d = tmp("allfail");
    let raw = d.join("raw");
    std::fs::create_dir_all(raw.join("map_files")).unwrap();
    for k in 0..3 {
        std::fs::write(raw.join(format!("{k}.csv")), "not,a\nforecasting,csv\n").unwrap();
    }
    let out = d.join("cache");
    let src = DataSource::Av1 {
        dir: raw.clone(),
        maps: Some(raw.join("map_files")),
    };
    let e = format!(
        "{:#}",
        build_cache(&src, &out, 4, &LoadOptions::default(), false).unwrap_err()
    );
    assert!(e.contains("no input") && e.contains("0 of 3 loaded"), "{e}");
    assert!(Manifest::read(&out).unwrap().is_none());
    // The command exits non-zero.
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_lanegcn"))
        .args(["preprocess", "--data"])
        .arg(format!("av1:{}", raw.display()))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!st.status.success());
    let _ = std::fs::remove_dir_all(&d);
}
