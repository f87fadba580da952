//! `lanegcn reference-check`: compare this implementation with the numbers the official
//! LaneGCN produced on real Argoverse sequences (`shared/fixtures/official_lanegcn/`).

use crate::backend::{AdamParams, Backend};
use crate::config::{Config, ModelConfig};
use crate::data::batch::Batch;
use crate::data::Scenario;
use crate::loss::loss_from_terms;
use crate::model::{DevBatch, LaneGcn, ParamSet};
use anyhow::{anyhow, Context, Result};
use serde::Serialize;
use std::path::Path;

/// One compared item.
#[derive(Clone, Debug, Serialize)]
pub struct Item {
    pub name: String,
    pub max_abs: f64,
    pub max_rel: f64,
    pub tol: f64,
    /// How `tol` is applied: "rel_max1" = |d| ≤ tol·max(1, |ref|) per element; "abs";
    /// "rel_tensor_max" = |d| ≤ tol·max|ref| of the tensor; "rel" = |d| ≤ tol·|ref|.
    pub mode: &'static str,
    pub pass: bool,
}

impl Item {
    fn compare(name: &str, got: &[f64], want: &[f64], tol: f64, mode: &'static str) -> Item {
        let mut max_abs = 0.0f64;
        let mut max_rel = 0.0f64;
        let mut pass = got.len() == want.len();
        let tmax = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (&g, &w) in got.iter().zip(want) {
            let d = (g - w).abs();
            max_abs = max_abs.max(d);
            let denom = match mode {
                "rel_max1" => w.abs().max(1.0),
                "rel_tensor_max" => tmax.max(1e-30),
                "rel" => w.abs().max(1e-30),
                _ => 1.0,
            };
            max_rel = max_rel.max(d / denom);
            // NaN fails too: only a finite difference within tolerance passes.
            if d.is_nan() || d > tol * denom {
                pass = false;
            }
        }
        Item {
            name: name.to_string(),
            max_abs,
            max_rel,
            tol,
            mode,
            pass,
        }
    }
}

struct Fixture {
    bytes: Vec<u8>,
}

impl Fixture {
    fn open(path: &Path) -> Result<Self> {
        Ok(Fixture {
            bytes: std::fs::read(path).with_context(|| format!("reading {}", path.display()))?,
        })
    }
    fn st(&self) -> Result<safetensors::SafeTensors<'_>> {
        safetensors::SafeTensors::deserialize(&self.bytes).map_err(|e| anyhow!("{e}"))
    }
    fn f64s(&self, name: &str) -> Result<Vec<f64>> {
        let st = self.st()?;
        let t = st
            .tensor(name)
            .map_err(|_| anyhow!("tensor `{name}` missing"))?;
        Ok(match t.dtype() {
            safetensors::Dtype::F32 => bytemuck::pod_collect_to_vec::<u8, f32>(t.data())
                .into_iter()
                .map(|v| v as f64)
                .collect(),
            safetensors::Dtype::I64 => bytemuck::pod_collect_to_vec::<u8, i64>(t.data())
                .into_iter()
                .map(|v| v as f64)
                .collect(),
            d => anyhow::bail!("tensor `{name}` has unexpected dtype {d:?}"),
        })
    }
}

/// Modes of each actor sorted by descending score (stable, as torch.sort on distinct values).
pub fn sort_modes(cls: &[f32], k: usize) -> Vec<Vec<usize>> {
    cls.chunks(k)
        .map(|s| {
            let mut idx: Vec<usize> = (0..k).collect();
            idx.sort_by(|&a, &b| s[b].total_cmp(&s[a]));
            idx
        })
        .collect()
}

/// Compare the model parts (forward, loss, gradients, one Adam step) on the fixture's own
/// preprocessed inputs. `scenarios` are the fixture samples with edges in stored order.
pub fn check_model<B: Backend>(
    be: &mut B,
    dir: &Path,
    scenarios: &[Scenario],
) -> Result<Vec<Item>> {
    let cfg = Config::default();
    let mc: &ModelConfig = &cfg.model;
    let mut items = Vec::new();
    let mut ps = ParamSet::zeros(mc);
    ps.load_safetensors(&dir.join("weights.safetensors"))?;
    let refs: Vec<&Scenario> = scenarios.iter().collect();
    let batch = Batch::new(&refs, mc);
    let bt = DevBatch::upload(be, &batch, mc);
    let mut model = LaneGcn::new(be, mc, &ps);
    let (terms, grads, fw) = model.loss_and_grads(be, &bt, &cfg.loss);

    // Forward intermediates.
    let out = Fixture::open(&dir.join("outputs.safetensors"))?;
    let rows: Vec<usize> = out.f64s("map_rows")?.iter().map(|&v| v as usize).collect();
    for (name, var) in &fw.stages {
        let got = be.download(fw.tape.val(*var));
        let c = mc.channels;
        let got: Vec<f64> =
            if name.starts_with("map_net") || name.starts_with("a2m") || name.starts_with("m2m") {
                rows.iter()
                    .flat_map(|&r| got[r * c..(r + 1) * c].iter().map(|&v| v as f64))
                    .collect()
            } else {
                got.iter().map(|&v| v as f64).collect()
            };
        items.push(Item::compare(
            name,
            &got,
            &out.f64s(name)?,
            1e-4,
            "rel_max1",
        ));
    }
    // Outputs: sorted scores, sorted local trajectories (+ centre) and world trajectories.
    let k = mc.num_modes;
    let per = mc.pred_steps * 2;
    let off = be.download(fw.tape.val(fw.off));
    let cls = be.download(fw.tape.val(fw.cls));
    let order = sort_modes(&cls, k);
    let mut a0 = 0;
    for (si, s) in scenarios.iter().enumerate() {
        let (mut c_got, mut l_got, mut w_got) = (Vec::new(), Vec::new(), Vec::new());
        for a in a0..a0 + s.num_actors {
            for &m in &order[a] {
                c_got.push(cls[a * k + m] as f64);
                for t in 0..mc.pred_steps {
                    let b = a * k * per + m * per + 2 * t;
                    let lx = off[b] + batch.actor_ctrs[2 * a];
                    let ly = off[b + 1] + batch.actor_ctrs[2 * a + 1];
                    l_got.extend([lx as f64, ly as f64]);
                    let r = &s.rot;
                    w_got.push((lx * r[0] + ly * r[2] + s.orig[0]) as f64);
                    w_got.push((lx * r[1] + ly * r[3] + s.orig[1]) as f64);
                }
            }
        }
        a0 += s.num_actors;
        items.push(Item::compare(
            &format!("s{si}.cls"),
            &c_got,
            &out.f64s(&format!("s{si}.cls"))?,
            1e-4,
            "rel_max1",
        ));
        let want = out.f64s(&format!("s{si}.pred_net.reg_local"))?;
        items.push(Item::compare(
            &format!("s{si}.reg_local"),
            &l_got,
            &want,
            1e-4,
            "rel_max1",
        ));
        let want = out.f64s(&format!("s{si}.reg"))?;
        items.push(Item::compare(
            &format!("s{si}.reg"),
            &w_got,
            &want,
            1e-3,
            "abs",
        ));
    }
    // Loss terms.
    let lj: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("loss.json")).context("reading loss.json")?,
    )?;
    let t: Vec<f64> = be.download(&terms).iter().map(|&v| v as f64).collect();
    let num = |k: &str| {
        lj[k]
            .as_f64()
            .ok_or_else(|| anyhow!("loss.json: `{k}` missing"))
    };
    items.push(Item::compare(
        "loss.cls_loss",
        &[t[0]],
        &[num("cls_loss")?],
        1e-4,
        "rel",
    ));
    items.push(Item::compare(
        "loss.num_cls",
        &[t[1]],
        &[num("num_cls")?],
        0.0,
        "abs",
    ));
    items.push(Item::compare(
        "loss.reg_loss",
        &[t[2]],
        &[num("reg_loss")?],
        1e-5,
        "rel",
    ));
    items.push(Item::compare(
        "loss.num_reg",
        &[t[3]],
        &[num("num_reg")?],
        0.0,
        "abs",
    ));
    items.push(Item::compare(
        "loss",
        &[loss_from_terms(&t)],
        &[num("loss")?],
        1e-5,
        "rel",
    ));

    // Gradients.
    let gf = Fixture::open(&dir.join("grads.safetensors"))?;
    for (i, name) in model.names.iter().enumerate() {
        let want = gf.f64s(name)?;
        let got: Vec<f64> = be.download(&grads[i]).iter().map(|&v| v as f64).collect();
        let item = if name == "pred_net.cls.1.bias" {
            // Analytically zero (the loss sees score differences only): absolute floor.
            Item::compare(&format!("grad.{name}"), &got, &want, 1e-6, "abs")
        } else {
            Item::compare(&format!("grad.{name}"), &got, &want, 1e-3, "rel_tensor_max")
        };
        items.push(item);
    }

    // One Adam step (the fixture's first step: lr 1e-3 at epoch 1.0).
    let adam_path = dir.join("adam.json");
    if adam_path.exists() {
        let aj: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&adam_path)?)?;
        let lr = aj["lr"].as_f64().unwrap_or(1e-3) as f32;
        let ap = AdamParams {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 1,
        };
        let params = aj["params"]
            .as_object()
            .ok_or_else(|| anyhow!("adam.json: no params"))?;
        for (name, v) in params {
            let i = model
                .names
                .iter()
                .position(|n| n == name)
                .ok_or_else(|| anyhow!("adam.json names unknown `{name}`"))?;
            let shape = be.shape(&model.params[i]).to_vec();
            let mut m = be.zeros(&shape);
            let mut vv = be.zeros(&shape);
            let mut p = model.params[i].clone();
            be.adam_step(&mut p, &grads[i], &mut m, &mut vv, &ap);
            model.params[i] = p;
            let got: Vec<f64> = be.download(&model.params[i])[..8]
                .iter()
                .map(|&x| x as f64)
                .collect();
            let want: Vec<f64> = v["after_first8"]
                .as_array()
                .ok_or_else(|| anyhow!("adam.json: {name}.after_first8"))?
                .iter()
                .filter_map(|x| x.as_f64())
                .collect();
            // Adam's first step moves each value by ≈ lr·sign(g): compare to 1e-6 absolute
            // (1e-3 of the step), which an error in the update formula would exceed.
            items.push(Item::compare(
                &format!("adam.{name}"),
                &got,
                &want,
                1e-6,
                "abs",
            ));
        }
    }
    Ok(items)
}

/// Print items as aligned lines and a verdict; returns whether everything passed.
pub fn print_items(items: &[Item]) -> bool {
    let mut ok = true;
    for it in items {
        println!(
            "{:<6} {:<52} max_abs {:>10.3e}  max_rel {:>10.3e}  tol {:>8.1e} ({})",
            if it.pass { "ok" } else { "FAIL" },
            it.name,
            it.max_abs,
            it.max_rel,
            it.tol,
            it.mode
        );
        ok &= it.pass;
    }
    let fails = items.iter().filter(|i| !i.pass).count();
    println!(
        "verdict: {} ({} items, {} out of tolerance)",
        if ok { "PASS" } else { "FAIL" },
        items.len(),
        fails
    );
    ok
}

/// Step 1 of the check: preprocess the fixture's CSVs from `csv_dir` with the maps and compare
/// with `preprocessed.safetensors` (actors/lanes in order, floats within 1e-5, edge sets equal).
pub fn check_preprocessing(dir: &Path, csv_dir: &Path, maps: Option<&Path>) -> Result<Vec<Item>> {
    let fixture = crate::data::fixture::load_fixture_scenarios(dir)?;
    let pj: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("preprocessed.json"))
            .context("reading preprocessed.json")?,
    )?;
    let maps_dir = match maps {
        Some(m) => m.to_path_buf(),
        None => crate::data::source::av1_maps_dir(csv_dir)?,
    };
    let store = crate::data::map_av1::MapStore::new(maps_dir);
    let pc = crate::data::preprocess::PreprocessConfig::av1();
    let samples = pj["samples"]
        .as_array()
        .ok_or_else(|| anyhow!("preprocessed.json: no samples"))?;
    let mut items = Vec::new();
    for (i, (sj, want)) in samples.iter().zip(&fixture).enumerate() {
        let csv = sj["csv"]
            .as_str()
            .ok_or_else(|| anyhow!("preprocessed.json: samples[{i}].csv"))?;
        let name = Path::new(csv)
            .file_name()
            .ok_or_else(|| anyhow!("bad csv name {csv}"))?;
        let path = [csv_dir.join(name), csv_dir.join("data").join(name)]
            .into_iter()
            .find(|p| p.exists())
            .ok_or_else(|| {
                anyhow!(
                    "{}: {csv} not found (nor in its data/ folder)",
                    csv_dir.display()
                )
            })?;
        let got = crate::data::av1::load_scenario(&path, &store, &pc)?;
        let f = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
        let p = format!("s{i}.pre");
        items.push(Item::compare(
            &format!("{p}.num_actors"),
            &[got.num_actors as f64],
            &[want.num_actors as f64],
            0.0,
            "abs",
        ));
        items.push(Item::compare(
            &format!("{p}.lane_ids"),
            &got.graph
                .lane_ids
                .iter()
                .map(|&x| x as f64)
                .collect::<Vec<_>>(),
            &want
                .graph
                .lane_ids
                .iter()
                .map(|&x| x as f64)
                .collect::<Vec<_>>(),
            0.0,
            "abs",
        ));
        for (k, a, b) in [
            ("feats", &got.feats, &want.feats),
            ("ctrs", &got.ctrs, &want.ctrs),
            ("gt_preds", &got.gt_preds, &want.gt_preds),
            ("graph.ctrs", &got.graph.ctrs, &want.graph.ctrs),
            ("graph.feats", &got.graph.feats, &want.graph.feats),
            ("graph.turn", &got.graph.turn, &want.graph.turn),
            ("graph.control", &got.graph.control, &want.graph.control),
            (
                "graph.intersect",
                &got.graph.intersect,
                &want.graph.intersect,
            ),
        ] {
            items.push(Item::compare(
                &format!("{p}.{k}"),
                &f(a),
                &f(b),
                1e-5,
                "abs",
            ));
        }
        items.push(Item::compare(
            &format!("{p}.orig"),
            &f(&got.orig),
            &f(&want.orig),
            1e-5,
            "abs",
        ));
        items.push(Item::compare(
            &format!("{p}.rot"),
            &f(&got.rot),
            &f(&want.rot),
            1e-5,
            "abs",
        ));
        items.push(Item::compare(
            &format!("{p}.has_preds"),
            &got.has_preds.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            &want.has_preds.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            0.0,
            "abs",
        ));
        for ((k, a), (_, b)) in relations(&got).into_iter().zip(relations(want)) {
            let set = |e: &crate::data::EdgeList| {
                let mut s: Vec<(u32, u32)> = e.u.iter().copied().zip(e.v.iter().copied()).collect();
                s.sort_unstable();
                s
            };
            let (sa, sb) = (set(a), set(b));
            let missing = sb.iter().filter(|x| sa.binary_search(x).is_err()).count();
            let extra = sa.iter().filter(|x| sb.binary_search(x).is_err()).count();
            items.push(Item {
                name: format!("{p}.graph.{k} (edge set)"),
                max_abs: (missing + extra) as f64,
                max_rel: 0.0,
                tol: 0.0,
                mode: "abs",
                pass: missing + extra == 0 && sa.len() == sb.len(),
            });
        }
    }
    Ok(items)
}

/// Every edge relation of a scenario with its fixture name.
fn relations(s: &Scenario) -> Vec<(String, &crate::data::EdgeList)> {
    let mut v: Vec<(String, &crate::data::EdgeList)> = Vec::new();
    for (k, e) in s.graph.pre.iter().enumerate() {
        v.push((format!("pre.{k}"), e));
    }
    for (k, e) in s.graph.suc.iter().enumerate() {
        v.push((format!("suc.{k}"), e));
    }
    v.push(("left".into(), &s.graph.left));
    v.push(("right".into(), &s.graph.right));
    v
}
