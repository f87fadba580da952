//! The Argoverse 1 forecasting leaderboard file, as argoverse-api's
//! `argoverse/evaluation/competition_util.py::generate_forecasting_h5` writes it: one dataset
//! `argoverse_forecasting` of shape `[sequences · K · 30, 4]`, float64, gzip level 9 (chunked, as
//! HDF5 compression requires), with a row `[sequence id, x, y, probability]` per predicted
//! waypoint, sequences one after the other, each sequence's K trajectories in order. Like that
//! function, x and y are rounded to float32 before they are stored as float64.
//!
//! Writing needs the system HDF5 library: the `hdf5` cargo feature (`hdf5-metno`). Without it the
//! rows are still built (and tested), and writing fails saying how to build with it.

use crate::predict::{av1_sequence_id, ScenarioPred};
use anyhow::{bail, Result};
use std::path::Path;

/// Name of the one dataset of the file.
pub const DATASET: &str = "argoverse_forecasting";
/// Waypoints per trajectory the leaderboard takes.
pub const FUTURE_FRAMES: usize = 30;

/// The rows of the submission, `[sequence id, x, y, probability]`, flattened row-major.
pub fn av1_rows(preds: &[ScenarioPred]) -> Result<Vec<f64>> {
    let mut out = Vec::with_capacity(preds.len() * 6 * FUTURE_FRAMES * 4);
    for p in preds {
        let Some(id) = p.sequence_id.or_else(|| av1_sequence_id(&p.id)) else {
            bail!(
                "scenario {}: the Argoverse 1 submission needs an integer sequence id (the CSV's name, e.g. 1234.csv)",
                p.id
            );
        };
        for m in &p.modes {
            if m.xy.len() != FUTURE_FRAMES {
                bail!(
                    "scenario {}: {} waypoints per trajectory, the Argoverse 1 submission takes {FUTURE_FRAMES}",
                    p.id,
                    m.xy.len()
                );
            }
            for xy in &m.xy {
                out.extend([
                    id as f64,
                    xy[0] as f32 as f64,
                    xy[1] as f32 as f64,
                    m.probability,
                ]);
            }
        }
    }
    Ok(out)
}

/// Write the submission atomically (a temp file in the same folder, renamed; removed on error).
#[cfg(feature = "hdf5")]
pub fn write_av1_h5(path: &Path, preds: &[ScenarioPred]) -> Result<()> {
    use anyhow::Context;
    let rows = av1_rows(preds)?;
    let n = rows.len() / 4;
    crate::files::write_atomic_with(path, |tmp| {
        let f = hdf5::File::create(tmp).with_context(|| format!("creating {}", tmp.display()))?;
        {
            // The dataset's handle is closed before the file, or the file stays open (and
            // locked) behind `close`.
            let ds = f
                .new_dataset::<f64>()
                .chunk((n.clamp(1, 1 << 16), 4))
                .deflate(9)
                .shape((n, 4))
                .create(DATASET)
                .with_context(|| format!("{}: creating dataset {DATASET}", tmp.display()))?;
            if n > 0 {
                ds.write_raw(&rows)
                    .with_context(|| format!("writing {}", tmp.display()))?;
            }
        }
        f.close()
            .with_context(|| format!("closing {}", tmp.display()))
    })
}

#[cfg(not(feature = "hdf5"))]
pub fn write_av1_h5(path: &Path, preds: &[ScenarioPred]) -> Result<()> {
    av1_rows(preds)?;
    bail!(
        "{}: writing the Argoverse 1 h5 submission needs the `hdf5` feature and the system HDF5 library: install libhdf5-dev and build with `cargo build --release --features hdf5`",
        path.display()
    )
}

/// Read a submission back: its rows (flattened `[n, 4]`) and the dataset's shape.
#[cfg(feature = "hdf5")]
pub fn read_av1_h5(path: &Path) -> Result<(Vec<f64>, Vec<usize>)> {
    use anyhow::Context;
    let f = hdf5::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let ds = f
        .dataset(DATASET)
        .with_context(|| format!("{}: no dataset {DATASET}", path.display()))?;
    let shape = ds.shape();
    Ok((ds.read_raw::<f64>()?, shape))
}
