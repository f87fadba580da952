//! The official LaneGCN preprocessing fixture (`shared/fixtures/official_lanegcn/`) as
//! [`Scenario`]s, with every edge list in its stored order: the model check feeds them as they
//! are, because sum aggregation rounds in list order.

use super::{EdgeList, LaneGraph, Scenario};
use anyhow::{anyhow, bail, Context, Result};
use safetensors::{Dtype, SafeTensors};
use std::path::Path;

/// A tensor of the fixture file, decoded to f64 values (exact for every stored dtype used).
fn values(st: &SafeTensors<'_>, name: &str, what: &str) -> Result<(Vec<f64>, Vec<usize>)> {
    let t = st
        .tensor(name)
        .map_err(|e| anyhow!("{what}: tensor {name}: {e}"))?;
    let d = t.data();
    let v: Vec<f64> = match t.dtype() {
        Dtype::F32 => d
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4")) as f64)
            .collect(),
        Dtype::F64 => d
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8")))
            .collect(),
        Dtype::I64 => d
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().expect("8")) as f64)
            .collect(),
        Dtype::U8 => d.iter().map(|&b| b as f64).collect(),
        other => bail!("{what}: tensor {name} has unsupported dtype {other:?}"),
    };
    Ok((v, t.shape().to_vec()))
}

fn f32s(st: &SafeTensors<'_>, name: &str, what: &str) -> Result<Vec<f32>> {
    Ok(values(st, name, what)?
        .0
        .into_iter()
        .map(|v| v as f32)
        .collect())
}

fn u32s(st: &SafeTensors<'_>, name: &str, what: &str) -> Result<Vec<u32>> {
    values(st, name, what)?
        .0
        .into_iter()
        .map(|v| {
            if v < 0.0 || v > u32::MAX as f64 {
                bail!("{what}: tensor {name}: index {v} out of range");
            }
            Ok(v as u32)
        })
        .collect()
}

fn edges(st: &SafeTensors<'_>, prefix: &str, what: &str) -> Result<EdgeList> {
    let u = u32s(st, &format!("{prefix}.u"), what)?;
    let v = u32s(st, &format!("{prefix}.v"), what)?;
    if u.len() != v.len() {
        bail!("{what}: {prefix}.u and {prefix}.v differ in length");
    }
    Ok(EdgeList { u, v })
}

/// Loads the fixture's preprocessed samples (`preprocessed.safetensors` + `preprocessed.json`
/// in `dir`). Scenario ids are the CSV names; `track_ids` and `lane_ids` come from the json.
pub fn load_fixture_scenarios(dir: &Path) -> Result<Vec<Scenario>> {
    let st_path = dir.join("preprocessed.safetensors");
    let js_path = dir.join("preprocessed.json");
    let bytes = super::fsutil::read_regular(&st_path)?;
    let what = st_path.display().to_string();
    let st = SafeTensors::deserialize(&bytes).map_err(|e| anyhow!("{what}: {e}"))?;
    let js: serde_json::Value =
        serde_json::from_str(&super::fsutil::read_regular_to_string(&js_path)?)
            .with_context(|| format!("parsing {}", js_path.display()))?;
    let samples = js["samples"]
        .as_array()
        .ok_or_else(|| anyhow!("{}: no samples array", js_path.display()))?;
    let mut out = Vec::with_capacity(samples.len());
    for (i, s) in samples.iter().enumerate() {
        let p = format!("s{i}");
        let (feats, fshape) = values(&st, &format!("{p}.feats"), &what)?;
        if fshape.len() != 3 || fshape[2] != 3 {
            bail!("{what}: {p}.feats has shape {fshape:?}, expected (n, T, 3)");
        }
        let (n, t_obs) = (fshape[0], fshape[1]);
        let (_, gshape) = values(&st, &format!("{p}.gt_preds"), &what)?;
        let t_pred = *gshape
            .get(1)
            .ok_or_else(|| anyhow!("{what}: {p}.gt_preds has shape {gshape:?}"))?;
        let orig = f32s(&st, &format!("{p}.orig"), &what)?;
        let rot = f32s(&st, &format!("{p}.rot"), &what)?;
        let (theta, _) = values(&st, &format!("{p}.theta"), &what)?;
        if orig.len() != 2 || rot.len() != 4 || theta.len() != 1 {
            bail!("{what}: {p}: orig/rot/theta have unexpected sizes");
        }
        let g = format!("{p}.graph");
        let gctrs = f32s(&st, &format!("{g}.ctrs"), &what)?;
        let mut graph = LaneGraph {
            num_nodes: gctrs.len() / 2,
            ctrs: gctrs,
            feats: f32s(&st, &format!("{g}.feats"), &what)?,
            turn: f32s(&st, &format!("{g}.turn"), &what)?,
            control: f32s(&st, &format!("{g}.control"), &what)?,
            intersect: f32s(&st, &format!("{g}.intersect"), &what)?,
            lane_idcs: u32s(&st, &format!("{g}.lane_idcs"), &what)?,
            lane_ids: s["lane_ids"]
                .as_array()
                .map(|a| a.iter().filter_map(|v| v.as_i64()).collect())
                .unwrap_or_default(),
            left: edges(&st, &format!("{g}.left"), &what)?,
            right: edges(&st, &format!("{g}.right"), &what)?,
            ..Default::default()
        };
        let mut k = 0;
        while st.tensor(&format!("{g}.pre.{k}.u")).is_ok() {
            graph.pre.push(edges(&st, &format!("{g}.pre.{k}"), &what)?);
            graph.suc.push(edges(&st, &format!("{g}.suc.{k}"), &what)?);
            k += 1;
        }
        let track_ids = s["actor_tracks"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|t| t["track_id"].as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default();
        out.push(Scenario {
            id: s["csv"].as_str().unwrap_or(&p).to_string(),
            city: s["city"].as_str().unwrap_or("").to_string(),
            num_actors: n,
            obs_steps: t_obs,
            pred_steps: t_pred,
            feats: feats.into_iter().map(|v| v as f32).collect(),
            ctrs: f32s(&st, &format!("{p}.ctrs"), &what)?,
            orig: [orig[0], orig[1]],
            theta: theta[0],
            rot: [rot[0], rot[1], rot[2], rot[3]],
            gt_preds: f32s(&st, &format!("{p}.gt_preds"), &what)?,
            has_preds: values(&st, &format!("{p}.has_preds"), &what)?
                .0
                .into_iter()
                .map(|v| v as u8)
                .collect(),
            track_ids,
            graph,
        });
    }
    Ok(out)
}
