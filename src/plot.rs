//! `lanegcn plot` and `lanegcn plot-run`: a scenario with the model's K modes, and the training
//! curves of a run directory, as SVG or PNG (by the output file's extension).
//!
//! Drawing goes through `plotters` (SVG and bitmap backends, no font features). SVG text is
//! written as `<text>` elements and needs no font; PNG text uses a small built-in 3×5 pixel font
//! (upper-case letters, digits and a few signs), so PNG files need no font either.

use crate::data::source::{DataSource, Item, LoadOptions};
use crate::data::Scenario;
use crate::infer::agent_truth;
use crate::predict::ScenarioPred;
use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::Path;

type P = [f64; 2];

/// What a scene plot shows, all in the agent frame (m).
#[derive(Clone, Debug, Default)]
pub struct Scene {
    pub id: String,
    pub city: String,
    /// Lane-node centerline segments (ctr − feat/2, ctr + feat/2).
    pub lanes: Vec<[P; 2]>,
    /// Observed past of every actor (valid steps only, oldest first); actor 0 is the agent.
    pub tracks: Vec<Vec<P>>,
    /// The agent's ground-truth future (valid steps only).
    pub truth: Vec<P>,
    /// Predicted modes (probability, T points), best first.
    pub modes: Vec<(f64, Vec<P>)>,
}

/// World → agent frame: agent = R (world − orig).
pub fn to_agent(s: &Scenario, w: P) -> P {
    let r = s.rot.map(|v| v as f64);
    let (dx, dy) = (w[0] - s.orig[0] as f64, w[1] - s.orig[1] as f64);
    [r[0] * dx + r[1] * dy, r[2] * dx + r[3] * dy]
}

/// Past positions of actor `a` (valid steps only): position at t = ctrs − Σ_{u>t} displacement(u).
pub fn past_track(s: &Scenario, a: usize) -> Vec<P> {
    let t_obs = s.obs_steps;
    let f = &s.feats[a * t_obs * 3..(a + 1) * t_obs * 3];
    let mut p = [s.ctrs[2 * a] as f64, s.ctrs[2 * a + 1] as f64];
    let mut out = Vec::new();
    for t in (0..t_obs).rev() {
        if f[3 * t + 2] > 0.0 {
            out.push(p);
        }
        p = [p[0] - f[3 * t] as f64, p[1] - f[3 * t + 1] as f64];
    }
    out.reverse();
    out
}

/// The scene of a scenario, with the agent's predicted modes when given.
pub fn scene(s: &Scenario, pred: Option<&ScenarioPred>) -> Scene {
    let g = &s.graph;
    let lanes = (0..g.num_nodes)
        .map(|i| {
            let (c, f) = (
                [g.ctrs[2 * i] as f64, g.ctrs[2 * i + 1] as f64],
                [g.feats[2 * i] as f64, g.feats[2 * i + 1] as f64],
            );
            [
                [c[0] - f[0] / 2.0, c[1] - f[1] / 2.0],
                [c[0] + f[0] / 2.0, c[1] + f[1] / 2.0],
            ]
        })
        .collect();
    let tracks = (0..s.num_actors).map(|a| past_track(s, a)).collect();
    let (gt, has) = agent_truth(s);
    let truth = gt
        .iter()
        .zip(&has)
        .filter(|(_, &h)| h)
        .map(|(&w, _)| to_agent(s, w))
        .collect();
    let modes = pred
        .map(|p| {
            p.modes
                .iter()
                .map(|m| {
                    (
                        m.probability,
                        m.xy.iter().map(|&w| to_agent(s, w)).collect(),
                    )
                })
                .collect()
        })
        .unwrap_or_default();
    Scene {
        id: s.id.clone(),
        city: s.city.clone(),
        lanes,
        tracks,
        truth,
        modes,
    }
}

/// Pick a scenario by id: exact `Scenario::id`, else a file stem equal to the key (`1017` for
/// `.../1017.csv`), else an index into `set`.
pub fn select_scenario<'a>(set: &'a [Scenario], key: &str) -> Result<&'a Scenario> {
    if let Some(s) = set.iter().find(|s| s.id == key) {
        return Ok(s);
    }
    if let Some(s) = set.iter().find(|s| {
        Path::new(&s.id)
            .file_stem()
            .is_some_and(|n| n.to_string_lossy() == key)
    }) {
        return Ok(s);
    }
    if let Ok(i) = key.parse::<usize>() {
        return set.get(i).ok_or_else(|| {
            anyhow!(
                "scenario index {i} is out of range: {} scenarios loaded",
                set.len()
            )
        });
    }
    let some: Vec<&str> = set.iter().take(5).map(|s| s.id.as_str()).collect();
    bail!(
        "no scenario {key:?} among {} loaded (ids look like {})",
        set.len(),
        some.join(", ")
    )
}

/// Does a file item match a key: file name or stem equal to it (AV1 `1017.csv`, AV2 `<id>/`
/// scenario folders)?
fn file_matches(p: &Path, key: &str) -> bool {
    let eq = |o: Option<&std::ffi::OsStr>| o.is_some_and(|n| n.to_string_lossy() == key);
    eq(p.file_name()) || eq(p.file_stem())
}

/// Load one scenario of a source by id or index, loading only that item where the source
/// allows it: a file whose name, stem or folder is the key; a synthetic `CITY#N`; an index.
/// Otherwise every item is loaded and the key matched against the scenario ids.
pub fn find_scenario(src: &DataSource, opts: &LoadOptions, key: &str) -> Result<Scenario> {
    if let DataSource::Cache { .. } = src {
        let (set, _) = src.load_scenarios(opts)?;
        return select_scenario(&set, key).cloned();
    }
    let loader = src.loader(&LoadOptions {
        limit: None,
        ..opts.clone()
    })?;
    let items = loader.items();
    let by_name = items.iter().find(|it| match it {
        Item::File(p) => file_matches(p, key),
        Item::Synthetic(i) => key
            .rsplit_once('#')
            .is_some_and(|(_, n)| n.parse::<u64>().ok() == Some(*i)),
    });
    if let Some(it) = by_name {
        let s = loader.load(it).with_context(|| format!("loading {it}"))?;
        if s.id == key || !matches!(it, Item::Synthetic(_)) {
            return Ok(s);
        }
    } else if let Ok(i) = key.parse::<usize>() {
        let it = items.get(i).ok_or_else(|| {
            anyhow!(
                "scenario index {i} is out of range: the source {src} has {} scenarios",
                items.len()
            )
        })?;
        return loader.load(it).with_context(|| format!("loading {it}"));
    }
    // Fall back to loading everything and matching the scenario ids.
    let (set, _) = loader.run(items);
    select_scenario(&set, key).cloned()
}

// ---------------------------------------------------------------------------------------------
// Drawing primitives.

fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing failed: {e:?}")
}

/// Pixel frame of a panel: data (x, y) → pixel.
#[derive(Clone, Copy, Debug)]
struct Frame {
    px: (i32, i32, i32, i32), // left, top, width, height
    x: (f64, f64),
    y: (f64, f64),
}

impl Frame {
    fn px_of(&self, p: P) -> (i32, i32) {
        let (l, t, w, h) = self.px;
        let fx = (p[0] - self.x.0) / (self.x.1 - self.x.0);
        let fy = (p[1] - self.y.0) / (self.y.1 - self.y.0);
        (
            l + (fx * w as f64).round() as i32,
            t + h - (fy * h as f64).round() as i32,
        )
    }
    fn contains(&self, p: P) -> bool {
        p[0] >= self.x.0 && p[0] <= self.x.1 && p[1] >= self.y.0 && p[1] <= self.y.1
    }
    /// Liang–Barsky clip of a segment to the data window.
    fn clip(&self, a: P, b: P) -> Option<(P, P)> {
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for (p, q) in [
            (-dx, a[0] - self.x.0),
            (dx, self.x.1 - a[0]),
            (-dy, a[1] - self.y.0),
            (dy, self.y.1 - a[1]),
        ] {
            if p == 0.0 {
                if q < 0.0 {
                    return None;
                }
            } else {
                let r = q / p;
                if p < 0.0 {
                    t0 = t0.max(r);
                } else {
                    t1 = t1.min(r);
                }
                if t0 > t1 {
                    return None;
                }
            }
        }
        Some((
            [a[0] + t0 * dx, a[1] + t0 * dy],
            [a[0] + t1 * dx, a[1] + t1 * dy],
        ))
    }
    /// Clip a polyline into pixel runs.
    fn polyline(&self, pts: &[P]) -> Vec<Vec<(i32, i32)>> {
        let mut runs: Vec<Vec<(i32, i32)>> = Vec::new();
        let mut cur: Vec<(i32, i32)> = Vec::new();
        if pts.len() == 1 && self.contains(pts[0]) {
            return vec![vec![self.px_of(pts[0])]];
        }
        for w in pts.windows(2) {
            match self.clip(w[0], w[1]) {
                Some((a, b)) => {
                    let (pa, pb) = (self.px_of(a), self.px_of(b));
                    if cur.last() != Some(&pa) {
                        if cur.len() > 1 {
                            runs.push(std::mem::take(&mut cur));
                        }
                        cur.clear();
                        cur.push(pa);
                    }
                    cur.push(pb);
                }
                None => {
                    if cur.len() > 1 {
                        runs.push(std::mem::take(&mut cur));
                    }
                    cur.clear();
                }
            }
        }
        if cur.len() > 1 {
            runs.push(cur);
        }
        runs
    }
}

/// A drawing surface: the root area plus whether text must use the pixel font (bitmaps).
struct Canvas<'a, DB: DrawingBackend> {
    root: &'a DrawingArea<DB, Shift>,
    pixel_font: bool,
}

impl<DB: DrawingBackend> Canvas<'_, DB> {
    fn line(&self, pts: Vec<(i32, i32)>, color: RGBAColor, width: u32) -> Result<()> {
        self.root
            .draw(&PathElement::new(
                pts,
                ShapeStyle::from(color).stroke_width(width),
            ))
            .map_err(err)
    }
    fn dot(&self, c: (i32, i32), r: i32, color: RGBAColor) -> Result<()> {
        self.root
            .draw(&Circle::new(c, r, ShapeStyle::from(color).filled()))
            .map_err(err)
    }
    fn rect(&self, a: (i32, i32), b: (i32, i32), color: RGBAColor, fill: bool) -> Result<()> {
        let st = if fill {
            ShapeStyle::from(color).filled()
        } else {
            ShapeStyle::from(color).stroke_width(1)
        };
        self.root.draw(&Rectangle::new([a, b], st)).map_err(err)
    }
    /// Text anchored at `at` (h: -1 left, 0 centre, 1 right; vertically centred).
    fn text(&self, s: &str, at: (i32, i32), size: u32, h: i32, color: RGBAColor) -> Result<()> {
        if !self.pixel_font {
            let hp = match h {
                -1 => HPos::Left,
                0 => HPos::Center,
                _ => HPos::Right,
            };
            let st = TextStyle::from(("sans-serif", size as f64 * 1.24).into_font())
                .color(&color)
                .pos(Pos::new(hp, VPos::Center));
            return self
                .root
                .draw(&Text::new(s.to_string(), at, st))
                .map_err(err);
        }
        // Pixel font: cells of `k` px, glyphs 3×5 cells with 1 cell spacing.
        let k = ((size as i32) / 6).max(1);
        let n = s.chars().count() as i32;
        let w = n * 4 * k - k;
        let x0 = match h {
            -1 => at.0,
            0 => at.0 - w / 2,
            _ => at.0 - w,
        };
        let y0 = at.1 - 5 * k / 2;
        for (i, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        let x = x0 + i as i32 * 4 * k + col * k;
                        let y = y0 + row as i32 * k;
                        self.rect((x, y), (x + k, y + k), color, true)?;
                    }
                }
            }
        }
        Ok(())
    }
}

/// 3×5 glyphs, rows top to bottom, bit 2 = left column. Lower case is drawn as upper case.
fn glyph(c: char) -> [u8; 5] {
    match c.to_ascii_uppercase() {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        '.' => [0, 0, 0, 0, 2],
        ',' => [0, 0, 0, 2, 4],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        '>' => [4, 2, 1, 2, 4],
        '<' => [1, 2, 4, 2, 1],
        ':' => [0, 2, 0, 2, 0],
        '=' => [0, 7, 0, 7, 0],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        '/' => [1, 1, 2, 4, 4],
        '_' => [0, 0, 0, 0, 7],
        '#' => [5, 7, 5, 7, 5],
        '%' => [5, 1, 2, 4, 5],
        ' ' => [0; 5],
        _ => [7, 7, 7, 7, 7],
    }
}

/// Round tick values covering [lo, hi] with about `target` intervals.
fn ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, usize) {
    let span = (hi - lo).abs().max(1e-12);
    let raw = span / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let n = raw / mag;
    let step = mag
        * if n < 1.5 {
            1.0
        } else if n < 3.5 {
            2.0
        } else if n < 7.5 {
            5.0
        } else {
            10.0
        };
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    let mut v = Vec::new();
    let mut x = (lo / step).ceil() * step;
    while x <= hi + step * 1e-9 {
        v.push(if x.abs() < step * 1e-9 { 0.0 } else { x });
        x += step;
    }
    (v, decimals)
}

const GRID: RGBAColor = RGBAColor(225, 225, 225, 1.0);
const INK: RGBAColor = RGBAColor(40, 40, 40, 1.0);

/// Axes box, grid, tick labels and axis titles of a panel.
fn draw_axes<DB: DrawingBackend>(
    cv: &Canvas<'_, DB>,
    f: &Frame,
    xlabel: &str,
    ylabel: &str,
    title: &str,
) -> Result<()> {
    let (l, t, w, h) = f.px;
    let (xt, xd) = ticks(f.x.0, f.x.1, (w / 90).max(2) as usize);
    let (yt, yd) = ticks(f.y.0, f.y.1, (h / 70).max(2) as usize);
    for &x in &xt {
        let (px, _) = f.px_of([x, f.y.0]);
        cv.line(vec![(px, t), (px, t + h)], GRID, 1)?;
        cv.line(vec![(px, t + h), (px, t + h + 5)], INK, 1)?;
        cv.text(&format!("{x:.xd$}"), (px, t + h + 16), 13, 0, INK)?;
    }
    for &y in &yt {
        let (_, py) = f.px_of([f.x.0, y]);
        cv.line(vec![(l, py), (l + w, py)], GRID, 1)?;
        cv.line(vec![(l - 5, py), (l, py)], INK, 1)?;
        cv.text(&format!("{y:.yd$}"), (l - 8, py), 13, 1, INK)?;
    }
    cv.rect((l, t), (l + w, t + h), INK, false)?;
    cv.text(xlabel, (l + w / 2, t + h + 36), 14, 0, INK)?;
    cv.text(ylabel, (l, t - 12), 14, -1, INK)?;
    cv.text(title, (l + w / 2, t - 30), 16, 0, INK)?;
    Ok(())
}

/// A legend box at the top right of a panel: (label, colour, width).
fn draw_legend<DB: DrawingBackend>(
    cv: &Canvas<'_, DB>,
    f: &Frame,
    items: &[(String, RGBAColor, u32)],
) -> Result<()> {
    let (l, t, w, _) = f.px;
    let row = 20;
    let tw = items
        .iter()
        .map(|(s, _, _)| s.chars().count())
        .max()
        .unwrap_or(0) as i32
        * 8;
    let (x1, y0) = (l + w - 10, t + 10);
    let x0 = x1 - tw - 50;
    cv.rect(
        (x0, y0),
        (x1, y0 + row * items.len() as i32 + 8),
        RGBAColor(255, 255, 255, 0.85),
        true,
    )?;
    cv.rect(
        (x0, y0),
        (x1, y0 + row * items.len() as i32 + 8),
        RGBAColor(150, 150, 150, 1.0),
        false,
    )?;
    for (i, (s, c, wd)) in items.iter().enumerate() {
        let y = y0 + 14 + row * i as i32;
        cv.line(vec![(x0 + 8, y), (x0 + 36, y)], *c, *wd)?;
        cv.text(s, (x0 + 42, y), 13, -1, INK)?;
    }
    Ok(())
}

fn output_kind(out: &Path) -> Result<bool> {
    match out
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .as_deref()
    {
        Some("svg") => Ok(false),
        Some("png") => Ok(true),
        _ => bail!("{}: the output must end in .svg or .png", out.display()),
    }
}

fn ensure_parent(out: &Path) -> Result<()> {
    if let Some(d) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Scene plot.

/// Data window of a scene: the agent's past, truth and modes plus nearby actors, padded, with
/// the aspect ratio of the `w`×`h` pixel panel (equal scale on both axes).
fn scene_window(sc: &Scene, w: i32, h: i32) -> ((f64, f64), (f64, f64)) {
    let mut pts: Vec<P> = Vec::new();
    pts.extend(sc.tracks.first().into_iter().flatten());
    pts.extend(&sc.truth);
    for (_, m) in &sc.modes {
        pts.extend(m);
    }
    pts.push([0.0, 0.0]);
    for tr in sc.tracks.iter().skip(1) {
        if let Some(&p) = tr.last() {
            if p[0].hypot(p[1]) < 30.0 {
                pts.push(p);
            }
        }
    }
    let pts: Vec<P> = pts
        .into_iter()
        .filter(|p| p[0].is_finite() && p[1].is_finite())
        .collect();
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in &pts {
        x0 = x0.min(p[0]);
        x1 = x1.max(p[0]);
        y0 = y0.min(p[1]);
        y1 = y1.max(p[1]);
    }
    let pad = 10f64.max(0.1 * (x1 - x0).max(y1 - y0));
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let scale = ((x1 - x0 + 2.0 * pad) / w as f64).max((y1 - y0 + 2.0 * pad) / h as f64);
    let (hw, hh) = (scale * w as f64 / 2.0, scale * h as f64 / 2.0);
    ((cx - hw, cx + hw), (cy - hh, cy + hh))
}

/// Colour of a mode by its probability relative to the best: pale orange to deep red, more
/// opaque when more probable.
fn mode_color(p: f64, pmax: f64) -> (RGBAColor, u32) {
    let r = if pmax > 0.0 {
        (p / pmax).clamp(0.0, 1.0)
    } else {
        1.0
    };
    let lerp = |a: f64, b: f64| (a + (b - a) * r).round() as u8;
    (
        RGBAColor(
            lerp(253.0, 200.0),
            lerp(174.0, 0.0),
            lerp(97.0, 30.0),
            0.3 + 0.7 * r,
        ),
        1 + (2.0 * r).round() as u32,
    )
}

const LANE: RGBAColor = RGBAColor(175, 175, 175, 1.0);
const ACTOR: RGBAColor = RGBAColor(70, 110, 180, 0.8);
const AGENT: RGBAColor = RGBAColor(20, 40, 120, 1.0);
const TRUTH: RGBAColor = RGBAColor(20, 150, 60, 1.0);

fn draw_scene<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    sc: &Scene,
    pixel_font: bool,
) -> Result<()> {
    root.fill(&WHITE).map_err(err)?;
    let cv = Canvas { root, pixel_font };
    let (w, h) = root.dim_in_pixel();
    let (l, t) = (70, 60);
    let (pw, ph) = (w as i32 - l - 20, h as i32 - t - 55);
    let (x, y) = scene_window(sc, pw, ph);
    let f = Frame {
        px: (l, t, pw, ph),
        x,
        y,
    };
    let name = Path::new(&sc.id)
        .file_name()
        .map_or(sc.id.clone(), |n| n.to_string_lossy().into_owned());
    let title = if sc.city.is_empty() {
        format!("scenario {}", name)
    } else {
        format!("scenario {} ({})", name, sc.city)
    };
    draw_axes(&cv, &f, "x (m, agent frame)", "y (m)", &title)?;
    for seg in &sc.lanes {
        for run in f.polyline(seg) {
            cv.line(run, LANE, 1)?;
        }
    }
    for (a, tr) in sc.tracks.iter().enumerate().rev() {
        let (c, wd) = if a == 0 { (AGENT, 3) } else { (ACTOR, 2) };
        for run in f.polyline(tr) {
            cv.line(run, c, wd)?;
        }
        if let Some(&p) = tr.last() {
            if f.contains(p) {
                cv.dot(f.px_of(p), if a == 0 { 5 } else { 3 }, c)?;
            }
        }
    }
    let start: Vec<P> = sc
        .tracks
        .first()
        .and_then(|t| t.last().copied())
        .into_iter()
        .collect();
    let pmax = sc.modes.iter().map(|m| m.0).fold(0.0, f64::max);
    // Least probable first, so the best mode is drawn on top.
    for (p, m) in sc.modes.iter().rev() {
        let (c, wd) = mode_color(*p, pmax);
        let pts: Vec<P> = start.iter().chain(m).copied().collect();
        for run in f.polyline(&pts) {
            cv.line(run, c, wd)?;
        }
        if let Some(&e) = m.last() {
            if f.contains(e) {
                let px = f.px_of(e);
                cv.dot(px, 4, c)?;
                cv.text(
                    &format!("{p:.2}"),
                    (px.0 + 7, px.1 - 9),
                    12,
                    -1,
                    RGBAColor(c.0, c.1, c.2, 1.0),
                )?;
            }
        }
    }
    if !sc.truth.is_empty() {
        let pts: Vec<P> = start.iter().chain(&sc.truth).copied().collect();
        for run in f.polyline(&pts) {
            cv.line(run, TRUTH, 3)?;
        }
        if let Some(&e) = sc.truth.last() {
            if f.contains(e) {
                cv.dot(f.px_of(e), 5, TRUTH)?;
            }
        }
    }
    let mut legend = vec![
        ("lane centerlines".to_string(), LANE, 1),
        ("agent past".to_string(), AGENT, 3),
        ("other actors".to_string(), ACTOR, 2),
    ];
    if !sc.truth.is_empty() {
        legend.push(("ground truth".to_string(), TRUTH, 3));
    }
    if !sc.modes.is_empty() {
        let (c, wd) = mode_color(pmax, pmax);
        legend.push((
            format!("{} modes (label: probability)", sc.modes.len()),
            c,
            wd,
        ));
    }
    draw_legend(&cv, &f, &legend)?;
    root.present().map_err(err)
}

/// Plot a scene to `out` (.svg or .png), 900×900 px.
pub fn plot_scene(sc: &Scene, out: &Path) -> Result<()> {
    let png = output_kind(out)?;
    ensure_parent(out)?;
    let size = (900, 900);
    if png {
        draw_scene(&BitMapBackend::new(out, size).into_drawing_area(), sc, true)
    } else {
        draw_scene(&SVGBackend::new(out, size).into_drawing_area(), sc, false)
    }
    .with_context(|| format!("writing {}", out.display()))
}

// ---------------------------------------------------------------------------------------------
// Training curves.

/// The curves of a metrics.jsonl: train (step, loss) and val (epoch, metrics).
#[derive(Clone, Debug, Default)]
pub struct RunCurves {
    pub train: Vec<(f64, f64)>,
    /// (epoch, minADE6, minFDE6, MR6).
    pub val: Vec<(f64, f64, f64, f64)>,
    /// Lines that could not be parsed (e.g. a line being written).
    pub bad_lines: usize,
}

/// Read RUN_DIR/metrics.jsonl (or a metrics.jsonl path).
pub fn read_run(path: &Path) -> Result<RunCurves> {
    let file = if path.is_dir() {
        path.join("metrics.jsonl")
    } else {
        path.to_path_buf()
    };
    let text =
        std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let mut rc = RunCurves::default();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            rc.bad_lines += 1;
            continue;
        };
        let num = |k: &str| v.get(k).and_then(|x| x.as_f64());
        match v.get("kind").and_then(|k| k.as_str()) {
            Some("train") => {
                if let (Some(s), Some(l)) = (num("step"), num("loss")) {
                    rc.train.push((s, l));
                }
            }
            Some("val") => {
                if let (Some(e), Some(a), Some(f), Some(m)) =
                    (num("epoch"), num("minADE6"), num("minFDE6"), num("MR6"))
                {
                    rc.val.push((e, a, f, m));
                }
            }
            _ => {}
        }
    }
    // A killed run resumed from an earlier checkpoint writes some steps again: each step
    // (and each validated epoch) counts once, its last line winning.
    rc.train = last_per_key(std::mem::take(&mut rc.train), |t| t.0);
    rc.val = last_per_key(std::mem::take(&mut rc.val), |v| v.0);
    if rc.train.is_empty() && rc.val.is_empty() {
        bail!(
            "{}: no training (\"kind\":\"train\" with step, loss) or validation (\"kind\":\"val\" with epoch, minADE6, minFDE6, MR6) lines{}",
            file.display(),
            if rc.bad_lines > 0 { format!(" ({} unparsable lines)", rc.bad_lines) } else { String::new() }
        );
    }
    Ok(rc)
}

/// The rows in order of `key`, keeping the last row of each key.
fn last_per_key<T>(rows: Vec<T>, key: impl Fn(&T) -> f64) -> Vec<T> {
    let mut by: std::collections::BTreeMap<u64, T> = std::collections::BTreeMap::new();
    for r in rows {
        // Keys are steps or epochs (non-negative); total order through the bits of the f64.
        by.insert(key(&r).max(0.0).to_bits(), r);
    }
    by.into_values().collect()
}

fn range_of(vals: impl Iterator<Item = f64>, zero: bool) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::MAX, f64::MIN);
    for v in vals.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if lo > hi {
        return (0.0, 1.0);
    }
    if zero {
        lo = lo.min(0.0);
    }
    if hi - lo < 1e-9 {
        let d = hi.abs().max(1.0) * 0.1;
        return (lo - d, hi + d);
    }
    let pad = 0.05 * (hi - lo);
    (if zero && lo == 0.0 { 0.0 } else { lo - pad }, hi + pad)
}

fn draw_curves<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    rc: &RunCurves,
    pixel_font: bool,
) -> Result<()> {
    root.fill(&WHITE).map_err(err)?;
    let cv = Canvas { root, pixel_font };
    let (w, h) = root.dim_in_pixel();
    let (l, r) = (80, 20);
    let panel_h = (h as i32) / 3;
    let pw = w as i32 - l - r;
    let ph = panel_h - 110;
    let series = |f: &Frame, pts: &[(f64, f64)], c: RGBAColor, markers: bool| -> Result<()> {
        let pts: Vec<P> = pts
            .iter()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .map(|p| [p.0, p.1])
            .collect();
        for run in f.polyline(&pts) {
            cv.line(run, c, 2)?;
        }
        if markers {
            for p in pts.iter().filter(|p| f.contains(**p)) {
                cv.dot(f.px_of(*p), 3, c)?;
            }
        }
        Ok(())
    };
    let blue = RGBAColor(31, 119, 180, 1.0);
    let orange = RGBAColor(255, 127, 14, 1.0);
    let green = RGBAColor(44, 160, 44, 1.0);

    // Panel 1: training loss vs step.
    let f1 = Frame {
        px: (l, 60, pw, ph),
        x: range_of(rc.train.iter().map(|p| p.0), false),
        y: range_of(rc.train.iter().map(|p| p.1), false),
    };
    let title = if rc.train.is_empty() {
        "training loss (no train lines)"
    } else {
        "training loss"
    };
    draw_axes(&cv, &f1, "step", "loss", title)?;
    series(&f1, &rc.train, blue, rc.train.len() < 40)?;

    // Panel 2: minADE6 / minFDE6 vs epoch.
    let ex = range_of(rc.val.iter().map(|v| v.0), false);
    let f2 = Frame {
        px: (l, panel_h + 60, pw, ph),
        x: ex,
        y: range_of(rc.val.iter().flat_map(|v| [v.1, v.2]), true),
    };
    let vt = if rc.val.is_empty() {
        "validation (no val lines)"
    } else {
        "validation"
    };
    draw_axes(&cv, &f2, "epoch", "m", &format!("{vt}: minADE6, minFDE6"))?;
    let ade: Vec<(f64, f64)> = rc.val.iter().map(|v| (v.0, v.1)).collect();
    let fde: Vec<(f64, f64)> = rc.val.iter().map(|v| (v.0, v.2)).collect();
    series(&f2, &ade, blue, true)?;
    series(&f2, &fde, orange, true)?;
    draw_legend(
        &cv,
        &f2,
        &[("minADE6".into(), blue, 2), ("minFDE6".into(), orange, 2)],
    )?;

    // Panel 3: MR6 vs epoch.
    let (_, mr_hi) = range_of(rc.val.iter().map(|v| v.3), true);
    let f3 = Frame {
        px: (l, 2 * panel_h + 60, pw, ph),
        x: ex,
        y: (0.0, mr_hi.clamp(0.05, 1.0)),
    };
    draw_axes(
        &cv,
        &f3,
        "epoch",
        "MR6",
        &format!("{vt}: miss rate MR6 (FDE > 2 m)"),
    )?;
    let mr: Vec<(f64, f64)> = rc.val.iter().map(|v| (v.0, v.3)).collect();
    series(&f3, &mr, green, true)?;
    root.present().map_err(err)
}

/// Plot the curves of RUN_DIR/metrics.jsonl to `out` (.svg or .png), 1000×1050 px.
pub fn plot_run(run: &Path, out: &Path) -> Result<RunCurves> {
    let png = output_kind(out)?;
    let rc = read_run(run)?;
    ensure_parent(out)?;
    let size = (1000, 1050);
    if png {
        draw_curves(
            &BitMapBackend::new(out, size).into_drawing_area(),
            &rc,
            true,
        )
    } else {
        draw_curves(&SVGBackend::new(out, size).into_drawing_area(), &rc, false)
    }
    .with_context(|| format!("writing {}", out.display()))?;
    Ok(rc)
}
