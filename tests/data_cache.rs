//! The shard cache: exact round trip, streaming build from a source, and corruption detection.

use lanegcn::data::cache::{encode, read_cache_dir, read_shard, write_shard};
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
    let sum = build_cache(&src, &d, 8, &LoadOptions::default()).unwrap();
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
    assert!(names.iter().all(|n| n.ends_with(".lgshard")), "{names:?}");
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
