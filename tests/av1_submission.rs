//! The Argoverse 1 h5 submission read back with the same crate: every value compared.
#![cfg(feature = "hdf5")]

use lanegcn::predict::{ModePred, ScenarioPred};
use lanegcn::submission_av1::{av1_rows, read_av1_h5, write_av1_h5};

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
                    probability: 1.0 / 6.0,
                    xy: (0..30)
                        .map(|t| [id as f64 + t as f64 * 0.1, m as f64 + 0.3])
                        .collect(),
                })
                .collect(),
        })
        .collect();
    let dir = std::env::temp_dir().join(format!("lanegcn-test-h5-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("sub.h5");
    write_av1_h5(&path, &preds).unwrap();
    let (rows, shape) = read_av1_h5(&path).unwrap();
    assert_eq!(shape, vec![2 * 6 * 30, 4]);
    assert_eq!(rows, av1_rows(&preds).unwrap());
    for (i, r) in rows.chunks(4).enumerate() {
        let (s, m, t) = (i / 180, (i / 30) % 6, i % 30);
        let p = &preds[s];
        assert_eq!(r[0], p.sequence_id.unwrap() as f64);
        assert_eq!(r[1], p.modes[m].xy[t][0] as f32 as f64);
        assert_eq!(r[2], p.modes[m].xy[t][1] as f32 as f64);
        assert_eq!(r[3], p.modes[m].probability);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
