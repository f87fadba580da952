//! The Argoverse 1 h5 submission read back with the same crate: every value compared; the
//! predictions JSON of AV1 data carries the integer sequence id; a submission that would miss
//! scenarios is refused unless `--allow-partial`.
#![cfg(feature = "hdf5")]

use lanegcn::checkpoint::{Checkpoint, Progress};
use lanegcn::config::{Config, ModelConfig};
use lanegcn::model::ParamSet;
use lanegcn::predict::{read_json, ModePred, ScenarioPred};
use lanegcn::submission_av1::{av1_rows, read_av1_h5, write_av1_h5, DATASET};
use std::path::{Path, PathBuf};
use std::process::Command;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lanegcn-av1sub-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn shared_av1() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/argoverse1")
}

/// Held while this process has an h5 file open and while it starts a child. The HDF5 library
/// opens files without close-on-exec and locks them (flock): a CLI child started by a test
/// running in parallel would inherit the open file, and its lock, and the round trip's read
/// would find the file locked.
static H5_FILES: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn h5_files() -> std::sync::MutexGuard<'static, ()> {
    H5_FILES.lock().unwrap_or_else(|e| e.into_inner())
}

/// Run the CLI; returns (success, stdout, stderr).
fn cli(args: &[&str]) -> (bool, String, String) {
    let _files = h5_files();
    let o = Command::new(env!("CARGO_BIN_EXE_lanegcn"))
        .args(args)
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into(),
        String::from_utf8_lossy(&o.stderr).into(),
    )
}

/// A tiny untrained model with the AV1 horizons (20 observed, 30 predicted steps).
fn tiny_checkpoint(path: &Path) {
    let mut cfg = Config {
        model: ModelConfig::tiny(),
        ..Default::default()
    };
    cfg.model.obs_steps = 20;
    cfg.model.pred_steps = 30;
    cfg.model.num_modes = 6;
    Checkpoint {
        params: ParamSet::init(&cfg.model, 3),
        m: Vec::new(),
        v: Vec::new(),
        progress: Progress::default(),
        config: cfg,
    }
    .save(path)
    .unwrap();
}

/// `rows` (flattened `[n, 4]`) against the predictions, row by row: sequence id, x and y
/// rounded to float32, the mode's probability; K · 30 rows per sequence, in order.
fn assert_rows_match(rows: &[f64], preds: &[ScenarioPred]) {
    let per_seq = 6 * 30;
    assert_eq!(rows.len(), preds.len() * per_seq * 4);
    for (i, r) in rows.chunks(4).enumerate() {
        let (s, m, t) = (i / per_seq, (i / 30) % 6, i % 30);
        let p = &preds[s];
        assert_eq!(r[0], p.sequence_id.unwrap() as f64, "row {i}");
        assert_eq!(r[1], p.modes[m].xy[t][0] as f32 as f64, "row {i}");
        assert_eq!(r[2], p.modes[m].xy[t][1] as f32 as f64, "row {i}");
        assert_eq!(r[3], p.modes[m].probability, "row {i}");
    }
}

#[test]
fn h5_round_trip_has_every_waypoint_row() {
    let preds: Vec<ScenarioPred> = [2645i64, 3700]
        .iter()
        .map(|&id| ScenarioPred {
            id: format!("{id}.csv"),
            city: "MIA".into(),
            track_id: None,
            sequence_id: Some(id),
            modes: (0..6)
                .map(|m| ModePred {
                    score: -(m as f64),
                    probability: [0.3, 0.2, 0.2, 0.1, 0.1, 0.1][m],
                    // Not representable in float32: the file holds the float32 rounding.
                    xy: (0..30)
                        .map(|t| [id as f64 + t as f64 * 0.1, m as f64 + 0.3])
                        .collect(),
                })
                .collect(),
        })
        .collect();
    let dir = tmp("roundtrip");
    let path = dir.join("sub.h5");
    let _files = h5_files();
    write_av1_h5(&path, &preds).unwrap();
    let (rows, shape) = read_av1_h5(&path).unwrap();
    assert_eq!(shape, vec![2 * 6 * 30, 4]);
    assert_eq!(rows, av1_rows(&preds).unwrap());
    assert_rows_match(&rows, &preds);

    // One dataset, float64, chunked and gzip-compressed.
    let f = hdf5::File::open(&path).unwrap();
    assert_eq!(f.member_names().unwrap(), vec![DATASET.to_string()]);
    let ds = f.dataset(DATASET).unwrap();
    assert!(ds.dtype().unwrap().is::<f64>());
    assert!(ds.chunk().is_some());
    assert!(
        ds.filters()
            .iter()
            .any(|f| matches!(f, hdf5::filters::Filter::Deflate(_))),
        "{:?}",
        ds.filters()
    );
    // No temp file left next to it.
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_sequence_without_an_integer_id_is_an_error_naming_it() {
    let p = ScenarioPred {
        id: "somewhere/not-a-number.csv".into(),
        city: "PIT".into(),
        track_id: None,
        sequence_id: None,
        modes: Vec::new(),
    };
    let dir = tmp("noid");
    let path = dir.join("sub.h5");
    let err = format!("{:#}", write_av1_h5(&path, &[p]).unwrap_err());
    assert!(
        err.contains("not-a-number.csv") && err.contains("integer sequence id"),
        "{err}"
    );
    assert!(!path.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn predict_writes_the_h5_and_json_with_sequence_ids_from_the_file_names() {
    let dir = tmp("cli");
    let ck = dir.join("m.safetensors");
    tiny_checkpoint(&ck);
    let data = format!("av1:{}", shared_av1().join("forecasting_sample").display());
    let run = |out: &Path| {
        let (ok, stdout, err) = cli(&[
            "predict",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--data",
            &data,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        stdout
    };
    let json = dir.join("p.json");
    run(&json);
    let preds = read_json(&json).unwrap().scenarios;
    let mut ids: Vec<i64> = preds.iter().map(|p| p.sequence_id.unwrap()).collect();
    ids.sort();
    assert_eq!(ids, vec![2645, 3700, 3828, 3861, 4791]);
    for p in &preds {
        // The id stays the CSV's path; the sequence id is its name as an integer.
        assert!(
            p.id.ends_with(&format!("{}.csv", p.sequence_id.unwrap())),
            "{}",
            p.id
        );
        assert_eq!(p.modes.len(), 6);
        let total: f64 = p.modes.iter().map(|m| m.probability).sum();
        assert!((total - 1.0).abs() < 1e-9, "{total}");
    }

    let h5 = dir.join("sub.h5");
    let stdout = run(&h5);
    assert!(stdout.contains("AV1 submission h5"), "{stdout}");
    let (rows, shape) = read_av1_h5(&h5).unwrap();
    assert_eq!(shape, vec![5 * 6 * 30, 4]);
    // The same model on the same data: the h5 holds the JSON's predictions, row for row.
    assert_rows_match(&rows, &preds);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_h5_missing_sequences_is_not_written_without_allow_partial() {
    let dir = tmp("partial");
    let data_dir = dir.join("data");
    std::fs::create_dir_all(&data_dir).unwrap();
    for n in ["2645", "3700"] {
        let f = format!("{n}.csv");
        std::fs::copy(
            shared_av1().join("forecasting_sample/data").join(&f),
            data_dir.join(&f),
        )
        .unwrap();
    }
    // A sequence that cannot be loaded: the header only.
    std::fs::write(
        data_dir.join("9999.csv"),
        "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n",
    )
    .unwrap();
    let ck = dir.join("m.safetensors");
    tiny_checkpoint(&ck);
    let out = dir.join("sub.h5");
    let data = format!("av1:{}", data_dir.display());
    let maps = shared_av1().join("map_files");
    let args = [
        "predict",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--data",
        &data,
        "--maps",
        maps.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    let (ok, _, err) = cli(&args);
    assert!(!ok, "a partial submission must fail by default");
    assert!(
        err.contains("not written") && err.contains("9999.csv") && err.contains("--allow-partial"),
        "{err}"
    );
    assert!(!out.exists());

    // Asked for explicitly, the two loadable sequences are written, with a warning.
    let mut partial = args.to_vec();
    partial.push("--allow-partial");
    let (ok, _, err) = cli(&partial);
    assert!(ok, "{err}");
    assert!(err.contains("partial output"), "{err}");
    let (rows, shape) = read_av1_h5(&out).unwrap();
    assert_eq!(shape, vec![2 * 6 * 30, 4]);
    let mut ids: Vec<i64> = rows.chunks(4).map(|r| r[0] as i64).collect();
    ids.dedup();
    ids.sort();
    assert_eq!(ids, vec![2645, 3700]);
    let _ = std::fs::remove_dir_all(&dir);
}
