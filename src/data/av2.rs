//! Argoverse 2 motion-forecasting scenarios (`scenario_<id>.parquet` + the local map
//! `log_map_archive_<id>.json`), turned into the shared [`Sequence`] + [`LaneMap`] form and
//! preprocessed like AV1 with 50 observed / 60 predicted steps.
//!
//! Centerlines are derived as the official av2 API does (the stored `centerline` is ignored):
//! both 3-D lane boundaries are resampled to 10 points equally spaced in arc length and
//! averaged. AV2 has no turn direction or traffic-control attribute: the turn is inferred from
//! the heading change (> 45° left / right, the rule of the rebuilt AV1 maps) and control is
//! false. References to lanes outside the local map are dropped.

use super::fsutil;
use super::map_av1::{coord_error, Lane, LaneMap, TurnDirection};
use super::preprocess::{preprocess, PreprocessConfig, Sequence, Track};
use super::Scenario;
use anyhow::{anyhow, bail, Context, Result};
use parquet::file::reader::{ChunkReader, FileReader, SerializedFileReader};
use parquet::record::Field;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

/// Number of centerline points the av2 API interpolates.
pub const CENTERLINE_POINTS: usize = 10;

/// `t` points equally spaced in arc length along a polyline (the av2 `interp_arc`).
pub fn interp_arc(t: usize, pts: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let n = pts.len();
    if n == 0 {
        return Vec::new();
    }
    if n == 1 || t < 2 {
        return vec![pts[0]; t];
    }
    let chord: Vec<f64> = pts
        .windows(2)
        .map(|w| {
            ((w[1][0] - w[0][0]).powi(2)
                + (w[1][1] - w[0][1]).powi(2)
                + (w[1][2] - w[0][2]).powi(2))
            .sqrt()
        })
        .collect();
    let total: f64 = chord.iter().sum();
    if total <= 0.0 {
        return vec![pts[0]; t];
    }
    let chord: Vec<f64> = chord.iter().map(|c| c / total).collect();
    let mut cum = vec![0.0; n];
    for i in 0..n - 1 {
        cum[i + 1] = cum[i] + chord[i];
    }
    (0..t)
        .map(|k| {
            let e = k as f64 / (t - 1) as f64;
            // numpy.digitize(e, cum): index i with cum[i-1] <= e < cum[i].
            let mut bin = cum.partition_point(|&c| c <= e);
            if bin == 0 || e <= 0.0 {
                bin = 1;
            }
            if bin >= n || e >= 1.0 {
                bin = n - 1;
            }
            let c = chord[bin - 1];
            let s = if c > 0.0 { (e - cum[bin - 1]) / c } else { 0.0 };
            let (a, b) = (pts[bin - 1], pts[bin]);
            [
                a[0] + (b[0] - a[0]) * s,
                a[1] + (b[1] - a[1]) * s,
                a[2] + (b[2] - a[2]) * s,
            ]
        })
        .collect()
}

/// The av2 centerline of a lane segment: mean of the two resampled boundaries (x, y kept).
pub fn centerline_from_boundaries(left: &[[f64; 3]], right: &[[f64; 3]]) -> Vec<[f64; 2]> {
    let l = interp_arc(CENTERLINE_POINTS, left);
    let r = interp_arc(CENTERLINE_POINTS, right);
    l.iter()
        .zip(&r)
        .map(|(a, b)| [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0])
        .collect()
}

/// Turn from the accumulated signed heading change (> +45° left, < −45° right).
fn infer_turn(c: &[[f64; 2]]) -> TurnDirection {
    let mut total = 0.0;
    let mut prev: Option<f64> = None;
    for w in c.windows(2) {
        let (dx, dy) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
        if dx == 0.0 && dy == 0.0 {
            continue;
        }
        let h = dy.atan2(dx);
        if let Some(p) = prev {
            let mut d = h - p;
            while d > std::f64::consts::PI {
                d -= 2.0 * std::f64::consts::PI;
            }
            while d < -std::f64::consts::PI {
                d += 2.0 * std::f64::consts::PI;
            }
            total += d;
        }
        prev = Some(h);
    }
    if total.to_degrees() > 45.0 {
        TurnDirection::Left
    } else if total.to_degrees() < -45.0 {
        TurnDirection::Right
    } else {
        TurnDirection::None
    }
}

fn points3(v: &serde_json::Value, what: &str) -> Result<Vec<[f64; 3]>> {
    let a = v
        .as_array()
        .ok_or_else(|| anyhow!("{what}: expected a list of points"))?;
    a.iter()
        .enumerate()
        .map(|(i, p)| {
            let g = |k: &str| -> Result<f64> {
                let v = p[k]
                    .as_f64()
                    .ok_or_else(|| anyhow!("{what}: point without numeric {k}"))?;
                // 1e308 is finite in f64 but inf once stored as f32; z enters the arc lengths.
                if let Some(why) = coord_error(v) {
                    bail!("{what}: point {i}: {k} = {v}: {why}");
                }
                Ok(v)
            };
            // A missing or non-numeric z counts as 0 (AV1-style 2-D points).
            let z = match p["z"].as_f64() {
                Some(_) => g("z")?,
                None => 0.0,
            };
            Ok([g("x")?, g("y")?, z])
        })
        .collect()
}

fn ids(v: &serde_json::Value) -> Vec<i64> {
    v.as_array()
        .map(|a| a.iter().filter_map(|x| x.as_i64()).collect())
        .unwrap_or_default()
}

/// Reads a `log_map_archive_*.json` into a lane map (lanes in ascending id order).
pub fn read_map_json(path: &Path, city: &str) -> Result<LaneMap> {
    let what = path.display().to_string();
    let text = fsutil::read_regular_to_string(path).context("AV2 map")?;
    parse_map_json(&text, &what, city)
}

/// Parses the text of a `log_map_archive_*.json` (`what` names it in errors).
pub fn parse_map_json(text: &str, what: &str, city: &str) -> Result<LaneMap> {
    let what = what.to_string();
    let js: serde_json::Value =
        serde_json::from_str(text).with_context(|| format!("parsing AV2 map {what}"))?;
    let segs = js["lane_segments"]
        .as_object()
        .ok_or_else(|| anyhow!("{what}: no lane_segments object"))?;
    let mut lanes: BTreeMap<i64, Lane> = BTreeMap::new();
    for (key, s) in segs {
        let id = s["id"]
            .as_i64()
            .or_else(|| key.parse().ok())
            .ok_or_else(|| anyhow!("{what}: lane segment {key:?} without an integer id"))?;
        let lw = format!("{what}: lane {id}");
        let left = points3(
            &s["left_lane_boundary"],
            &format!("{lw} left_lane_boundary"),
        )?;
        let right = points3(
            &s["right_lane_boundary"],
            &format!("{lw} right_lane_boundary"),
        )?;
        if left.len() < 2 || right.len() < 2 {
            bail!("{lw}: lane boundaries need at least 2 points");
        }
        let centerline = centerline_from_boundaries(&left, &right);
        lanes.insert(
            id,
            Lane {
                id,
                turn_direction: infer_turn(&centerline),
                centerline,
                has_traffic_control: false,
                is_intersection: s["is_intersection"].as_bool().unwrap_or(false),
                l_neighbor_id: s["left_neighbor_id"].as_i64(),
                r_neighbor_id: s["right_neighbor_id"].as_i64(),
                predecessors: ids(&s["predecessors"]),
                successors: ids(&s["successors"]),
            },
        );
    }
    if lanes.is_empty() {
        bail!("{what}: no lane segment");
    }
    let known: HashSet<i64> = lanes.keys().copied().collect();
    let lanes: Vec<Lane> = lanes
        .into_values()
        .map(|mut l| {
            l.predecessors.retain(|x| known.contains(x));
            l.successors.retain(|x| known.contains(x));
            l.l_neighbor_id = l.l_neighbor_id.filter(|x| known.contains(x));
            l.r_neighbor_id = l.r_neighbor_id.filter(|x| known.contains(x));
            l
        })
        .collect();
    LaneMap::from_lanes(city, lanes, &what)
}

fn field_str(f: &Field) -> Option<String> {
    match f {
        Field::Str(s) => Some(s.clone()),
        Field::Bytes(b) => std::str::from_utf8(b.data()).ok().map(String::from),
        Field::Long(v) => Some(v.to_string()),
        Field::Int(v) => Some(v.to_string()),
        _ => None,
    }
}

fn field_f64(f: &Field) -> Option<f64> {
    match f {
        Field::Double(v) => Some(*v),
        Field::Float(v) => Some(*v as f64),
        Field::Long(v) => Some(*v as f64),
        Field::Int(v) => Some(*v as f64),
        _ => None,
    }
}

fn field_i64(f: &Field) -> Option<i64> {
    match f {
        Field::Long(v) => Some(*v),
        Field::Int(v) => Some(*v as i64),
        Field::ULong(v) => i64::try_from(*v).ok(),
        Field::UInt(v) => Some(*v as i64),
        Field::Short(v) => Some(*v as i64),
        Field::Byte(v) => Some(*v as i64),
        _ => None,
    }
}

/// Reads a `scenario_*.parquet` into a sequence: the focal track is the agent (first), the
/// other tracks follow in track-id order; steps are the `timestep` column.
pub fn read_scenario_parquet(path: &Path) -> Result<Sequence> {
    let what = path.display().to_string();
    let file = fsutil::open_regular(path)?;
    parse_scenario_parquet(file, &what)
}

/// [`read_scenario_parquet`] on any parquet source (a file, `bytes::Bytes`); `what` names it.
pub fn parse_scenario_parquet<R: ChunkReader + 'static>(source: R, what: &str) -> Result<Sequence> {
    let what = what.to_string();
    let reader =
        SerializedFileReader::new(source).with_context(|| format!("reading parquet {what}"))?;
    // The parquet crate asserts (panics) on negative column offsets or sizes: reject them here.
    for (g, rg) in reader.metadata().row_groups().iter().enumerate() {
        for c in rg.columns() {
            let start = c.dictionary_page_offset().unwrap_or(c.data_page_offset());
            if start < 0 || c.data_page_offset() < 0 || c.compressed_size() < 0 {
                bail!(
                    "{what}: row group {g}, column {}: negative offset or size in the metadata (corrupt file)",
                    c.column_path()
                );
            }
        }
    }
    let rows = reader
        .get_row_iter(None)
        .with_context(|| format!("reading rows of {what}"))?;
    struct Obs {
        ty: String,
        steps: Vec<u32>,
        xy: Vec<[f64; 2]>,
    }
    let mut tracks: HashMap<String, Obs> = HashMap::new();
    let mut focal: Option<String> = None;
    // Tracks marked focal by object_category 3, in first-row order (at most two kept).
    let mut cat_focal: Vec<String> = Vec::new();
    let mut city = String::new();
    let mut scenario_id = String::new();
    let mut all_steps: HashSet<u32> = HashSet::new();
    // (track, timestep) pairs seen: duplicate check in O(1) per row.
    let mut seen: HashSet<(String, u32)> = HashSet::new();
    for (i, row) in rows.enumerate() {
        let row = row.with_context(|| format!("{what}: row {i}"))?;
        let (mut tid, mut ty, mut ts, mut x, mut y) = (None, None, None, None, None);
        let (mut row_focal, mut category) = (None, None);
        for (name, f) in row.get_column_iter() {
            match name.as_str() {
                "track_id" => tid = field_str(f),
                "object_type" => ty = field_str(f),
                "timestep" => ts = field_i64(f),
                "position_x" => x = field_f64(f),
                "position_y" => y = field_f64(f),
                "focal_track_id" => row_focal = field_str(f),
                "object_category" => category = field_i64(f),
                "city" if city.is_empty() => city = field_str(f).unwrap_or_default(),
                "scenario_id" if scenario_id.is_empty() => {
                    scenario_id = field_str(f).unwrap_or_default()
                }
                _ => {}
            }
        }
        let miss = |c: &str| anyhow!("{what}: row {i}: missing or non-numeric column {c}");
        let tid = tid.ok_or_else(|| miss("track_id"))?;
        let ts = ts.ok_or_else(|| miss("timestep"))?;
        let (x, y) = (
            x.ok_or_else(|| miss("position_x"))?,
            y.ok_or_else(|| miss("position_y"))?,
        );
        if !x.is_finite() || !y.is_finite() {
            bail!("{what}: row {i}: track {tid} at timestep {ts}: position is not finite");
        }
        if let Some(why) = [x, y].into_iter().find_map(coord_error) {
            bail!("{what}: row {i}: track {tid} at timestep {ts}: position ({x}, {y}) is {why}");
        }
        // One scenario forecasts one focal track: a second one would be ignored silently.
        match (&focal, row_focal) {
            (None, f) => focal = f,
            (Some(a), Some(b)) if *a != b => bail!(
                "{what}: row {i}: focal_track_id {b} differs from {a} of the first row: one focal track expected"
            ),
            _ => {}
        }
        if category == Some(3) && !cat_focal.contains(&tid) {
            if let Some(a) = cat_focal.first() {
                bail!(
                    "{what}: row {i}: tracks {a} and {tid} both have object_category 3 (focal): one focal track expected"
                );
            }
            cat_focal.push(tid.clone());
        }
        let ts = u32::try_from(ts).map_err(|_| anyhow!("{what}: row {i}: bad timestep {ts}"))?;
        let t = tracks.entry(tid.clone()).or_insert_with(|| Obs {
            ty: ty.unwrap_or_default(),
            steps: Vec::new(),
            xy: Vec::new(),
        });
        if !seen.insert((tid.clone(), ts)) {
            bail!("{what}: row {i}: track {tid} has two rows at timestep {ts}");
        }
        t.steps.push(ts);
        t.xy.push([x, y]);
        all_steps.insert(ts);
    }
    let focal = focal.ok_or_else(|| anyhow!("{what}: no focal_track_id column"))?;
    if !tracks.contains_key(&focal) {
        bail!("{what}: focal track {focal} (focal_track_id) has no rows");
    }
    if let Some(c) = cat_focal.first().filter(|c| **c != focal) {
        bail!(
            "{what}: focal_track_id is {focal} but track {c} has object_category 3 (focal): one focal track expected"
        );
    }
    let mut keys: Vec<String> = tracks.keys().cloned().collect();
    keys.sort();
    let mut out = Vec::with_capacity(keys.len());
    let mut agent = 0;
    for k in keys {
        let t = tracks.remove(&k).expect("key");
        if k == focal {
            agent = out.len();
        }
        out.push(Track {
            track_id: k,
            object_type: t.ty,
            steps: t.steps,
            xy: t.xy,
        });
    }
    let num_steps = all_steps.iter().max().map_or(0, |&m| m as usize + 1);
    Ok(Sequence {
        id: if scenario_id.is_empty() {
            what
        } else {
            scenario_id
        },
        city,
        num_steps,
        agent,
        tracks: out,
    })
}

fn find_with(dir: &Path, prefix: &str, ext: &str) -> Result<PathBuf> {
    let rd = std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))?;
    let mut v: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(prefix) && n.ends_with(ext))
        })
        .collect();
    v.sort();
    v.into_iter()
        .next()
        .ok_or_else(|| anyhow!("no {prefix}*{ext} in {}", dir.display()))
}

/// Loads and preprocesses one AV2 scenario folder.
pub fn load_scenario_dir(dir: &Path, cfg: &PreprocessConfig) -> Result<Scenario> {
    let pq = find_with(dir, "scenario_", ".parquet")?;
    let mj = find_with(dir, "log_map_archive_", ".json")?;
    let seq = read_scenario_parquet(&pq)?;
    let map = read_map_json(&mj, &seq.city)?;
    preprocess(&seq, &map, cfg).with_context(|| format!("preprocessing {}", dir.display()))
}

/// Scenario folders under `dir` (itself, or sub-folders up to 3 levels deep), sorted.
pub fn scenario_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
    fn walk(d: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<()> {
        let rd = std::fs::read_dir(d).with_context(|| format!("listing {}", d.display()))?;
        let mut subs = Vec::new();
        let mut has = false;
        for e in rd {
            let p = e
                .with_context(|| format!("listing {}", d.display()))?
                .path();
            if p.is_dir() {
                subs.push(p);
            } else if p
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("scenario_") && n.ends_with(".parquet"))
            {
                has = true;
            }
        }
        if has {
            out.push(d.to_path_buf());
        } else if depth > 0 {
            subs.sort();
            for s in subs {
                walk(&s, depth - 1, out)?;
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, 3, &mut out)?;
    if out.is_empty() {
        bail!(
            "no Argoverse 2 scenario (scenario_*.parquet) under {}",
            dir.display()
        );
    }
    Ok(out)
}
