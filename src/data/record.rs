//! One scenario as bytes, in two forms:
//!
//! * the plain form ([`encode`] / [`decode`]): every field in order, little endian, each array
//!   with a u64 length prefix, every relation scale included;
//! * the stored form of cache shards ([`pack`] / [`unpack`]): the plain form made smaller by
//!   steps that are exact to invert, each marked in a flag byte so a record says how to read it:
//!   - the dilated relation scales (pre/suc k ≥ 1) are left out when they are the boolean powers
//!     of scale 0 (as in every graph `lane_graph` builds): [`dilate_scales`] rebuilds them
//!     when the record is read, faster than a disk delivers their bytes;
//!   - u32 arrays (edge lists, lane indices) are stored as wrapping differences of consecutive
//!     values (mostly 0 and 1: a lane graph is numbered lane by lane);
//!   - f32 arrays are stored as four byte planes (exponents and high mantissa bytes repeat);
//!   - the result is compressed with LZ4 (`lz4_flex`, a block with the plain size in front).
//!
//! The unpacked scenario is the packed one, field for field and bit for bit (tests/inputs/data_cache.rs
//! checks it on every source kind).

use super::{EdgeList, LaneGraph, Scenario};
use anyhow::{anyhow, bail, Result};

/// How arrays are laid out in a record body.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
struct Layout {
    /// u32 arrays as wrapping differences.
    delta: bool,
    /// f32 arrays as byte planes.
    planes: bool,
}

struct Enc {
    b: Vec<u8>,
    l: Layout,
}

impl Enc {
    fn u64(&mut self, v: u64) {
        self.b.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.b.extend_from_slice(&v.to_le_bytes());
    }
    fn str(&mut self, s: &str) {
        self.u64(s.len() as u64);
        self.b.extend_from_slice(s.as_bytes());
    }
    fn f32s(&mut self, v: &[f32]) {
        self.u64(v.len() as u64);
        if self.l.planes {
            for k in 0..4 {
                self.b.extend(v.iter().map(|x| x.to_le_bytes()[k]));
            }
        } else {
            for x in v {
                self.b.extend_from_slice(&x.to_le_bytes());
            }
        }
    }
    fn u32s(&mut self, v: &[u32]) {
        self.u64(v.len() as u64);
        let mut prev = 0u32;
        for &x in v {
            let w = if self.l.delta {
                x.wrapping_sub(prev)
            } else {
                x
            };
            prev = x;
            self.b.extend_from_slice(&w.to_le_bytes());
        }
    }
    fn i64s(&mut self, v: &[i64]) {
        self.u64(v.len() as u64);
        for x in v {
            self.b.extend_from_slice(&x.to_le_bytes());
        }
    }
    fn bytes(&mut self, v: &[u8]) {
        self.u64(v.len() as u64);
        self.b.extend_from_slice(v);
    }
    fn edges(&mut self, e: &EdgeList) {
        self.u32s(&e.u);
        self.u32s(&e.v);
    }
}

struct Dec<'a> {
    b: &'a [u8],
    pos: usize,
    l: Layout,
}

impl<'a> Dec<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.b.len())
            .ok_or_else(|| anyhow!("truncated record at byte {}", self.pos))?;
        let s = &self.b[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into()?))
    }
    fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into()?))
    }
    fn len(&mut self, elem: usize) -> Result<usize> {
        let n = self.u64()? as usize;
        if n.saturating_mul(elem) > self.b.len() - self.pos {
            bail!("bad length {n} at byte {}", self.pos);
        }
        Ok(n)
    }
    fn str(&mut self) -> Result<String> {
        let n = self.len(1)?;
        Ok(std::str::from_utf8(self.take(n)?)?.to_string())
    }
    fn f32s(&mut self) -> Result<Vec<f32>> {
        let n = self.len(4)?;
        let b = self.take(n * 4)?;
        Ok(if self.l.planes {
            (0..n)
                .map(|i| f32::from_le_bytes([b[i], b[n + i], b[2 * n + i], b[3 * n + i]]))
                .collect()
        } else {
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4")))
                .collect()
        })
    }
    fn u32s(&mut self) -> Result<Vec<u32>> {
        let n = self.len(4)?;
        let mut prev = 0u32;
        let delta = self.l.delta;
        Ok(self
            .take(n * 4)?
            .chunks_exact(4)
            .map(|c| {
                let w = u32::from_le_bytes(c.try_into().expect("4"));
                if delta {
                    prev = prev.wrapping_add(w);
                    prev
                } else {
                    w
                }
            })
            .collect())
    }
    fn i64s(&mut self) -> Result<Vec<i64>> {
        let n = self.len(8)?;
        Ok(self
            .take(n * 8)?
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().expect("8")))
            .collect())
    }
    fn bytes(&mut self) -> Result<Vec<u8>> {
        let n = self.len(1)?;
        Ok(self.take(n)?.to_vec())
    }
    fn edges(&mut self) -> Result<EdgeList> {
        let u = self.u32s()?;
        let v = self.u32s()?;
        if u.len() != v.len() {
            bail!("edge list with {} u and {} v", u.len(), v.len());
        }
        Ok(EdgeList { u, v })
    }
}

fn encode_with(s: &Scenario, l: Layout) -> Vec<u8> {
    let mut e = Enc { b: Vec::new(), l };
    e.str(&s.id);
    e.str(&s.city);
    e.u64(s.num_actors as u64);
    e.u64(s.obs_steps as u64);
    e.u64(s.pred_steps as u64);
    e.f32s(&s.feats);
    e.f32s(&s.ctrs);
    e.f32s(&s.orig);
    e.f64(s.theta);
    e.f32s(&s.rot);
    e.f32s(&s.gt_preds);
    e.bytes(&s.has_preds);
    e.u64(s.track_ids.len() as u64);
    for t in &s.track_ids {
        e.str(t);
    }
    let g = &s.graph;
    e.u64(g.num_nodes as u64);
    e.f32s(&g.ctrs);
    e.f32s(&g.feats);
    e.f32s(&g.turn);
    e.f32s(&g.control);
    e.f32s(&g.intersect);
    e.u32s(&g.lane_idcs);
    e.i64s(&g.lane_ids);
    e.u64(g.pre.len() as u64);
    for x in &g.pre {
        e.edges(x);
    }
    e.u64(g.suc.len() as u64);
    for x in &g.suc {
        e.edges(x);
    }
    e.edges(&g.left);
    e.edges(&g.right);
    e.b
}

/// Serialises one scenario in the plain form (every field, edge lists in their order).
pub fn encode(s: &Scenario) -> Vec<u8> {
    encode_with(s, Layout::default())
}

/// Inverse of [`encode`], with size checks.
pub fn decode(b: &[u8]) -> Result<Scenario> {
    decode_with(b, Layout::default())
}

fn decode_with(b: &[u8], l: Layout) -> Result<Scenario> {
    let mut d = Dec { b, pos: 0, l };
    let id = d.str()?;
    let city = d.str()?;
    let num_actors = d.u64()? as usize;
    let obs_steps = d.u64()? as usize;
    let pred_steps = d.u64()? as usize;
    let feats = d.f32s()?;
    let ctrs = d.f32s()?;
    let orig = d.f32s()?;
    let theta = d.f64()?;
    let rot = d.f32s()?;
    let gt_preds = d.f32s()?;
    let has_preds = d.bytes()?;
    let nt = d.len(8)?;
    let track_ids = (0..nt).map(|_| d.str()).collect::<Result<Vec<_>>>()?;
    let num_nodes = d.u64()? as usize;
    let mut g = LaneGraph {
        num_nodes,
        ctrs: d.f32s()?,
        feats: d.f32s()?,
        turn: d.f32s()?,
        control: d.f32s()?,
        intersect: d.f32s()?,
        lane_idcs: d.u32s()?,
        lane_ids: d.i64s()?,
        ..Default::default()
    };
    let np = d.len(16)?;
    g.pre = (0..np).map(|_| d.edges()).collect::<Result<_>>()?;
    let ns = d.len(16)?;
    g.suc = (0..ns).map(|_| d.edges()).collect::<Result<_>>()?;
    g.left = d.edges()?;
    g.right = d.edges()?;
    if orig.len() != 2 || rot.len() != 4 {
        bail!("bad orig/rot sizes");
    }
    // Checked products: hostile counts must not overflow (a panic in debug builds).
    let is = |len: usize, dims: &[usize]| {
        dims.iter().try_fold(1usize, |p, &d| p.checked_mul(d)) == Some(len)
    };
    if !is(feats.len(), &[num_actors, obs_steps, 3])
        || !is(ctrs.len(), &[num_actors, 2])
        || !is(gt_preds.len(), &[num_actors, pred_steps, 2])
        || !is(has_preds.len(), &[num_actors, pred_steps])
        || !is(g.ctrs.len(), &[num_nodes, 2])
        || !is(g.feats.len(), &[num_nodes, 2])
        || !is(g.turn.len(), &[num_nodes, 2])
        || g.control.len() != num_nodes
        || g.intersect.len() != num_nodes
        || g.lane_idcs.len() != num_nodes
        || !(track_ids.is_empty() || track_ids.len() == num_actors)
    {
        bail!("inconsistent array sizes in scenario {id}");
    }
    let nl = g.lane_ids.len();
    if let Some(&l) = g.lane_idcs.iter().find(|&&l| nl > 0 && l as usize >= nl) {
        bail!(
            "scenario {id}: node lane index {l}, but the graph has {} lanes",
            g.lane_ids.len()
        );
    }
    for (kind, e) in g
        .pre
        .iter()
        .chain(&g.suc)
        .map(|e| ("pre/suc", e))
        .chain([("left", &g.left), ("right", &g.right)])
    {
        if let Some(&n) = e.u.iter().chain(&e.v).find(|&&n| n as usize >= num_nodes) {
            bail!("scenario {id}: {kind} edge names node {n}, but the lane graph has {num_nodes}");
        }
    }
    if d.pos != b.len() {
        bail!("{} trailing bytes after scenario {id}", b.len() - d.pos);
    }
    Ok(Scenario {
        id,
        city,
        num_actors,
        obs_steps,
        pred_steps,
        feats,
        ctrs,
        orig: [orig[0], orig[1]],
        theta,
        rot: [rot[0], rot[1], rot[2], rot[3]],
        gt_preds,
        has_preds,
        track_ids,
        graph: g,
    })
}

/// The dilated scales 1..`scales` of a scale-0 relation: entry k − 1 holds the nonzeros of the
/// boolean power A^(2^k) of its adjacency A (rows in order, receivers sorted), the same edge
/// lists as `lane_graph::dilate` gives for k ≥ 1. Each squaring takes, for every row u, the
/// union of the rows of u's senders: lane graphs have one or two senders a row, so this is a
/// few short merges where a general sparse product would allocate and sum. Every index must be
/// below `num_nodes`. None when the scales together would exceed [`max_dilated`] edges (memory
/// stays bounded on a hostile record; [`pack`] stores such a relation in full).
pub fn dilate_scales(e: &EdgeList, num_nodes: usize, scales: usize) -> Option<Vec<EdgeList>> {
    let k = scales.saturating_sub(1);
    if num_nodes == 0 || e.is_empty() {
        return Some(vec![EdgeList::default(); k]);
    }
    let cap = max_dilated(e.len(), num_nodes);
    // CSR of A, rows sorted and de-duplicated.
    let mut ptr = vec![0usize; num_nodes + 1];
    for &u in &e.u {
        ptr[u as usize + 1] += 1;
    }
    for i in 0..num_nodes {
        ptr[i + 1] += ptr[i];
    }
    let mut idx = vec![0u32; e.len()];
    let mut fill = ptr.clone();
    for (&u, &v) in e.u.iter().zip(&e.v) {
        idx[fill[u as usize]] = v;
        fill[u as usize] += 1;
    }
    let (mut ptr, mut idx) = compact_rows(&ptr, &mut idx);
    let mut total = 0usize;
    let mut out = Vec::with_capacity(k);
    let mut row: Vec<u32> = Vec::new();
    for _ in 0..k {
        let mut nptr = Vec::with_capacity(num_nodes + 1);
        nptr.push(0usize);
        let mut nidx = Vec::with_capacity(idx.len());
        for u in 0..num_nodes {
            row.clear();
            for &v in &idx[ptr[u]..ptr[u + 1]] {
                row.extend_from_slice(&idx[ptr[v as usize]..ptr[v as usize + 1]]);
            }
            if row.len() > 1 {
                row.sort_unstable();
                row.dedup();
            }
            nidx.extend_from_slice(&row);
            nptr.push(nidx.len());
            if total + nidx.len() > cap {
                return None;
            }
        }
        ptr = nptr;
        idx = nidx;
        total += idx.len();
        let mut el = EdgeList {
            u: Vec::with_capacity(idx.len()),
            v: idx.clone(),
        };
        for u in 0..num_nodes {
            el.u.extend(std::iter::repeat_n(u as u32, ptr[u + 1] - ptr[u]));
        }
        out.push(el);
    }
    Some(out)
}

/// The most edges the derived scales of one relation may have together: 16 per node and base
/// edge. Lane graphs have at most about one per node at each of their (usually 5) scales.
pub fn max_dilated(base_edges: usize, num_nodes: usize) -> usize {
    16 * (base_edges + num_nodes)
}

/// Rows of a CSR sorted and de-duplicated, as a new (ptr, idx).
fn compact_rows(ptr: &[usize], idx: &mut [u32]) -> (Vec<usize>, Vec<u32>) {
    let n = ptr.len() - 1;
    let mut nptr = Vec::with_capacity(n + 1);
    nptr.push(0);
    let mut nidx = Vec::with_capacity(idx.len());
    for u in 0..n {
        let r = &mut idx[ptr[u]..ptr[u + 1]];
        r.sort_unstable();
        let start = nidx.len();
        for &v in r.iter() {
            if nidx.len() == start || nidx.last() != Some(&v) {
                nidx.push(v);
            }
        }
        nptr.push(nidx.len());
    }
    (nptr, nidx)
}

/// What [`pack`] may do; each step is recorded in the record's flag byte.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PackOptions {
    /// Leave out the dilated relation scales where [`dilate_scales`] rebuilds them.
    pub derive_scales: bool,
    /// u32 arrays as differences, f32 arrays as byte planes.
    pub transpose: bool,
    /// LZ4 block compression of the body.
    pub lz4: bool,
}

impl Default for PackOptions {
    /// What cache shards are written with (see docs/design.md, "Cache records").
    fn default() -> Self {
        PackOptions {
            derive_scales: true,
            transpose: true,
            lz4: true,
        }
    }
}

impl PackOptions {
    /// The plain form with a flag byte: nothing left out, nothing compressed.
    pub fn plain() -> Self {
        PackOptions {
            derive_scales: false,
            transpose: false,
            lz4: false,
        }
    }
}

const F_PRE: u8 = 1;
const F_SUC: u8 = 2;
const F_TRANSPOSE: u8 = 4;
const F_LZ4: u8 = 8;
/// The largest body a record may unpack to: far above any real scenario (a few MB), low
/// enough that a hostile size field cannot make the reader allocate without bound.
const MAX_BODY: usize = 1 << 30;

/// True when scales 1.. of `rel` are what [`dilate_scales`] rebuilds from scale 0.
fn derivable(rel: &[EdgeList], num_nodes: usize) -> bool {
    match rel.split_first() {
        None => false,
        Some((base, rest)) => {
            !rest.is_empty()
                && base
                    .u
                    .iter()
                    .chain(&base.v)
                    .all(|&n| (n as usize) < num_nodes)
                && dilate_scales(base, num_nodes, rel.len()).is_some_and(|d| d == rest)
        }
    }
}

/// The stored form of a scenario (see the module doc):
/// `flags u8 | pre scales u8 | suc scales u8 | [plain size u32 if LZ4] | body`.
pub fn pack(s: &Scenario, o: PackOptions) -> Vec<u8> {
    let g = &s.graph;
    let pre = o.derive_scales && g.pre.len() < 256 && derivable(&g.pre, g.num_nodes);
    let suc = o.derive_scales && g.suc.len() < 256 && derivable(&g.suc, g.num_nodes);
    let mut flags = 0;
    let body = {
        let l = Layout {
            delta: o.transpose,
            planes: o.transpose,
        };
        if pre || suc {
            // Encode a view with only scale 0 of the derived relations.
            let mut t = Scenario {
                graph: LaneGraph {
                    pre: Vec::new(),
                    suc: Vec::new(),
                    ..g.clone()
                },
                ..s.clone()
            };
            t.graph.pre = if pre {
                g.pre[..1].to_vec()
            } else {
                g.pre.clone()
            };
            t.graph.suc = if suc {
                g.suc[..1].to_vec()
            } else {
                g.suc.clone()
            };
            encode_with(&t, l)
        } else {
            encode_with(s, l)
        }
    };
    if pre {
        flags |= F_PRE;
    }
    if suc {
        flags |= F_SUC;
    }
    if o.transpose {
        flags |= F_TRANSPOSE;
    }
    let mut out = Vec::with_capacity(body.len() / 2 + 16);
    let scales = |rel: &[EdgeList], derived: bool| if derived { rel.len() as u8 } else { 0 };
    out.push(0);
    out.push(scales(&g.pre, pre));
    out.push(scales(&g.suc, suc));
    if o.lz4 && body.len() <= MAX_BODY {
        flags |= F_LZ4;
        out.extend_from_slice(&(body.len() as u32).to_le_bytes());
        out.extend_from_slice(&lz4_flex::block::compress(&body));
    } else {
        out.extend_from_slice(&body);
    }
    out[0] = flags;
    out
}

/// Inverse of [`pack`], with the checks of [`decode`]; `scratch` holds the decompressed body
/// (reused across calls so that a reader allocates it once).
pub fn unpack(b: &[u8], scratch: &mut Vec<u8>) -> Result<Scenario> {
    let (flags, body, l) = stored_body(b, scratch)?;
    let (np, ns) = (b[1] as usize, b[2] as usize);
    let mut s = decode_with(body, l)?;
    let g = &mut s.graph;
    for (derived, want, rel, name) in [
        (flags & F_PRE != 0, np, &mut g.pre, "pre"),
        (flags & F_SUC != 0, ns, &mut g.suc, "suc"),
    ] {
        if !derived {
            continue;
        }
        if rel.len() != 1 || want < 2 {
            bail!(
                "scenario {}: {name} relation stored with {} scales, {want} to derive",
                s.id,
                rel.len()
            );
        }
        let more = dilate_scales(&rel[0], g.num_nodes, want).ok_or_else(|| {
            anyhow!(
                "scenario {}: the {name} relation's dilated scales exceed {} edges (damaged record)",
                s.id,
                max_dilated(rel[0].len(), g.num_nodes)
            )
        })?;
        rel.extend(more);
    }
    Ok(s)
}

/// The scenario id of a stored record ([`pack`]) without decoding the record: its body is
/// decompressed (LZ4 runs at GB/s), but only the id, its first field, is parsed; no array is
/// read and no relation scale derived.
pub fn unpack_id(b: &[u8], scratch: &mut Vec<u8>) -> Result<String> {
    let (_, body, l) = stored_body(b, scratch)?;
    Dec { b: body, pos: 0, l }.str()
}

/// The flags, the plain body (decompressed into `scratch` when stored with LZ4) and the array
/// layout of a stored record, after checking its header.
fn stored_body<'a>(b: &'a [u8], scratch: &'a mut Vec<u8>) -> Result<(u8, &'a [u8], Layout)> {
    if b.len() < 3 {
        bail!("truncated record ({} bytes)", b.len());
    }
    let flags = b[0];
    if flags & !(F_PRE | F_SUC | F_TRANSPOSE | F_LZ4) != 0 {
        bail!("unknown record flags {flags:#04x}");
    }
    let l = Layout {
        delta: flags & F_TRANSPOSE != 0,
        planes: flags & F_TRANSPOSE != 0,
    };
    if flags & F_LZ4 == 0 {
        return Ok((flags, &b[3..], l));
    }
    let Some(size) = b.get(3..7) else {
        bail!("truncated record ({} bytes)", b.len());
    };
    let size = u32::from_le_bytes(size.try_into()?) as usize;
    // LZ4 expands at most 255 times: a larger size is a damaged record, not a big one.
    if size > MAX_BODY || size > (b.len() - 7).saturating_mul(255) + 16 {
        bail!("bad record size {size} for {} stored bytes", b.len());
    }
    scratch.clear();
    scratch.resize(size, 0);
    let n = lz4_flex::block::decompress_into(&b[7..], scratch)
        .map_err(|e| anyhow!("damaged compressed record: {e}"))?;
    if n != size {
        bail!("damaged compressed record: {n} bytes, {size} expected");
    }
    Ok((flags, scratch.as_slice(), l))
}

/// Plain-form bytes of one scenario by part, for measuring what a cache stores:
/// (part, bytes) in a fixed order; the parts sum to `encode(s).len()`.
pub fn breakdown(s: &Scenario) -> Vec<(&'static str, usize)> {
    let arr = |n: usize, w: usize| 8 + n * w;
    let edges = |e: &EdgeList| 2 * arr(e.len(), 4);
    let g = &s.graph;
    let tracks = arr(s.id.len(), 1)
        + arr(s.city.len(), 1)
        + 3 * 8
        + arr(s.feats.len(), 4)
        + arr(s.ctrs.len(), 4)
        + arr(2, 4)
        + 8
        + arr(4, 4)
        + arr(s.gt_preds.len(), 4)
        + arr(s.has_preds.len(), 1)
        + 8
        + s.track_ids.iter().map(|t| arr(t.len(), 1)).sum::<usize>();
    let nodes = 8
        + arr(g.ctrs.len(), 4)
        + arr(g.feats.len(), 4)
        + arr(g.turn.len(), 4)
        + arr(g.control.len(), 4)
        + arr(g.intersect.len(), 4)
        + arr(g.lane_idcs.len(), 4)
        + arr(g.lane_ids.len(), 8);
    let base = 16 + g.pre.first().map_or(0, edges) + g.suc.first().map_or(0, edges);
    let dilated = g.pre.iter().chain(&g.suc).map(edges).sum::<usize>()
        - g.pre.first().map_or(0, edges)
        - g.suc.first().map_or(0, edges);
    vec![
        ("tracks (actors, ground truth, ids)", tracks),
        ("lane nodes (centres, vectors, flags, lanes)", nodes),
        ("pre/suc scale 0", base),
        ("pre/suc dilated scales", dilated),
        ("left/right", edges(&g.left) + edges(&g.right)),
    ]
}
