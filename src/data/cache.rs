//! Preprocessed-scenario cache (`lanegcn preprocess`): compact binary shards, read back record
//! by record so that training starts without re-parsing CSVs and XML maps.
//!
//! Shard layout (little endian), version 3:
//! ```text
//! magic "LGCNSHRD" | version u32 | count u32 | index: count × (offset u64, len u64, sum64 u64)
//! | header sum64 u64 (of everything before it) | records
//! ```
//! Each record is one [`Scenario`] in the stored form of `record::pack`: without the dilated
//! relation scales (rebuilt when read), arrays transposed for compression, LZ4-compressed.
//! Version 2 had the same layout with plain records (`encode`), 2 to 3 times the bytes;
//! version 1 had byte-wise FNV-1a checksums. Shards of other versions are refused with a request
//! to re-run `preprocess --replace`.
//! Shards are written to a temporary file and renamed, so a crashed run never leaves a
//! half-written shard under the final name; checksums catch later corruption. Building a cache
//! from a data source is `source::build_cache`: this module knows the shard format only, so
//! the source can read shards without a cycle.
//!
//! A cache folder also holds `manifest.json`, written last and atomically: the preprocessing
//! configuration the shards were built with and the list of shards (with each scenario's lane
//! node count, so the largest batch is known without decoding). Only the shards it lists are
//! read; a folder without a manifest (written by older builds) is read in full, in memory.
//! [`CacheSet`] reads a cache without holding it: it keeps each shard's record table and reads
//! a record (positioned reads into a reused buffer, no memory map) only when it is asked for,
//! so the process's resident memory does not grow with the part of the cache read so far.

pub use super::record::{decode, encode};
use super::record::{pack, unpack, unpack_id, PackOptions};
use super::{Scenario, SkipReport};
use crate::config::ModelConfig;
use anyhow::{anyhow, bail, Context, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 8] = b"LGCNSHRD";
const VERSION: u32 = 3;
/// Shard file extension.
pub const SHARD_EXT: &str = "lgshard";

/// Checksum of shard records and headers (from version 2): FNV-1a's multiply over 64-bit
/// little-endian words in four independent lanes (so the multiplies overlap), folded with the
/// length and the tail bytes. About 15× the speed of byte-wise FNV; like it, it catches
/// corruption and is not cryptographic.
pub fn sum64(b: &[u8]) -> u64 {
    const P: u64 = 0x0000_0100_0000_01b3;
    let mut h: [u64; 4] = [
        0xcbf2_9ce4_8422_2325,
        0x9e37_79b9_7f4a_7c15,
        0xc2b2_ae3d_27d4_eb4f,
        0x1656_67b1_9e37_79f9,
    ];
    let mut blocks = b.chunks_exact(32);
    for c in &mut blocks {
        for (k, hk) in h.iter_mut().enumerate() {
            let w = u64::from_le_bytes(c[8 * k..8 * k + 8].try_into().expect("8"));
            *hk = (*hk ^ w).wrapping_mul(P).rotate_left(29);
        }
    }
    let mut x = 0xcbf2_9ce4_8422_2325 ^ b.len() as u64;
    for hk in h {
        x = (x ^ hk).wrapping_mul(P).rotate_left(29);
    }
    for &t in blocks.remainder() {
        x = (x ^ t as u64).wrapping_mul(P);
    }
    // Final mix (MurmurHash3's), so that every input bit reaches every output bit.
    x ^= x >> 33;
    x = x.wrapping_mul(0xff51_afd7_ed55_8ccd);
    x ^ (x >> 33)
}

/// Writes one shard atomically (temporary file + rename).
pub fn write_shard(path: &Path, scenarios: &[Scenario]) -> Result<()> {
    write_shard_with(path, scenarios, PackOptions::default())
}

/// [`write_shard`] with records packed by `o` (the reader follows each record's flags).
pub fn write_shard_with(path: &Path, scenarios: &[Scenario], o: PackOptions) -> Result<()> {
    let payloads: Vec<Vec<u8>> = scenarios.iter().map(|s| pack(s, o)).collect();
    let header_len = 8 + 4 + 4 + payloads.len() * 24 + 8;
    let mut out = Vec::with_capacity(header_len + payloads.iter().map(Vec::len).sum::<usize>());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&(payloads.len() as u32).to_le_bytes());
    let mut off = header_len as u64;
    for p in &payloads {
        out.extend_from_slice(&off.to_le_bytes());
        out.extend_from_slice(&(p.len() as u64).to_le_bytes());
        out.extend_from_slice(&sum64(p).to_le_bytes());
        off += p.len() as u64;
    }
    let h = sum64(&out);
    out.extend_from_slice(&h.to_le_bytes());
    for p in &payloads {
        out.extend_from_slice(p);
    }
    crate::files::write_atomic(path, &out)
        .with_context(|| format!("writing shard {}", path.display()))
}

/// Reads one shard, verifying magic, version and checksums.
pub fn read_shard(path: &Path) -> Result<Vec<Scenario>> {
    let b = super::fsutil::read_regular(path).context("cache shard")?;
    parse_shard(&b, &path.display().to_string())
}

/// Decodes the bytes of one shard (`what` names it in errors), verifying magic, version and
/// checksums.
pub fn parse_shard(b: &[u8], what: &str) -> Result<Vec<Scenario>> {
    let head = b.get(..16).unwrap_or(b);
    let header = b.get(..header_len(head, what)?).unwrap_or(b);
    let mut scratch = Vec::new();
    shard_index(header, b.len() as u64, what)?
        .into_iter()
        .enumerate()
        .map(|(i, r)| {
            let p = &b[r.off as usize..r.off as usize + r.len as usize];
            read_record(p, &r, &mut scratch).with_context(|| format!("{what}: record {i}"))
        })
        .collect()
}

/// One record: checksum, then [`unpack`].
fn read_record(p: &[u8], r: &Record, scratch: &mut Vec<u8>) -> Result<Scenario> {
    if sum64(p) != r.sum {
        bail!("checksum mismatch (corrupt shard)");
    }
    unpack(p, scratch)
}

/// A shard written by a build with another cache format: the whole cache is refused (it is
/// rebuilt, not read in part).
#[derive(Debug)]
pub struct OtherVersion {
    pub what: String,
    pub version: u32,
}

impl std::fmt::Display for OtherVersion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: cache version {}, this build reads version {VERSION}: re-run preprocess \
             (with --replace) to rebuild the cache",
            self.what, self.version
        )
    }
}

impl std::error::Error for OtherVersion {}

/// Where one record lies in its shard, and its checksum.
#[derive(Clone, Copy, Debug)]
struct Record {
    off: u64,
    len: u32,
    sum: u64,
}

/// The header length of a shard whose first 16 bytes (or fewer, for a short file) are `head`,
/// after checking its magic and version.
fn header_len(head: &[u8], what: &str) -> Result<usize> {
    if head.len() < 16 || &head[..8] != MAGIC {
        bail!("{what}: not a lanegcn cache shard (bad magic)");
    }
    let version = u32::from_le_bytes(head[8..12].try_into()?);
    if version != VERSION {
        return Err(OtherVersion {
            what: what.to_string(),
            version,
        }
        .into());
    }
    let count = u32::from_le_bytes(head[12..16].try_into()?) as usize;
    Ok(16 + count * 24 + 8)
}

/// The record table of a shard of `file_len` bytes whose header is `b` (at least; a short `b`
/// is a truncated header) — every record inside the file — after checking its magic, version
/// and header checksum.
fn shard_index(b: &[u8], file_len: u64, what: &str) -> Result<Vec<Record>> {
    let header_len = header_len(b.get(..16).unwrap_or(b), what)?;
    let count = (header_len - 24) / 24;
    if b.len() < header_len {
        bail!("{what}: truncated header");
    }
    let stored = u64::from_le_bytes(b[header_len - 8..header_len].try_into()?);
    if sum64(&b[..header_len - 8]) != stored {
        bail!("{what}: header checksum mismatch (corrupt shard)");
    }
    (0..count)
        .map(|i| {
            let e = &b[16 + i * 24..16 + (i + 1) * 24];
            let off = u64::from_le_bytes(e[..8].try_into()?);
            let len = u64::from_le_bytes(e[8..16].try_into()?);
            let sum = u64::from_le_bytes(e[16..24].try_into()?);
            if off.checked_add(len).is_none_or(|end| end > file_len) {
                bail!("{what}: record {i} out of bounds (truncated shard)");
            }
            let len = u32::try_from(len)
                .map_err(|_| anyhow!("{what}: record {i} of {len} bytes (damaged index)"))?;
            Ok(Record { off, len, sum })
        })
        .collect()
}

/// Shard files of a cache folder, sorted.
pub fn shard_paths(dir: &Path) -> Result<Vec<PathBuf>> {
    let v = super::av1::list_files(dir, SHARD_EXT)?;
    if v.is_empty() {
        bail!("no *.{SHARD_EXT} shard in {}", dir.display());
    }
    Ok(v)
}

/// Reads every shard of a folder in parallel (only those of its manifest when it has one);
/// unreadable shards are skipped and reported (`total` and `skipped` count shards).
pub fn read_cache_dir(dir: &Path) -> Result<(Vec<Scenario>, SkipReport)> {
    let paths = match Manifest::read(dir)? {
        Some(m) => m.shards.iter().map(|s| dir.join(&s.file)).collect(),
        None => shard_paths(dir)?,
    };
    let res: Vec<Result<Vec<Scenario>>> = paths.par_iter().map(|p| read_shard(p)).collect();
    let mut rep = SkipReport {
        total: paths.len(),
        skipped: Vec::new(),
    };
    let mut out = Vec::new();
    for (p, r) in paths.iter().zip(res) {
        match r {
            Ok(v) => out.extend(v),
            Err(e) => rep
                .skipped
                .push((p.display().to_string(), format!("{e:#}"))),
        }
    }
    Ok((out, rep))
}

/// File name of a cache's manifest.
pub const MANIFEST: &str = "manifest.json";
const MANIFEST_FORMAT: u32 = 1;

/// The preprocessing configuration a cache was built with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CacheConfig {
    /// Kind of the source: `synthetic`, `av1` or `av2`.
    pub source: String,
    pub num_scales: usize,
    pub obs_steps: usize,
    pub pred_steps: usize,
    /// Crop in the agent frame: [x_min, x_max, y_min, y_max] (m).
    pub crop: [f64; 4],
    pub cross_dist: f32,
    pub cross_angle: f32,
}

impl CacheConfig {
    /// The configuration of a build with `cfg` from a source of kind `source`.
    pub fn new(source: &str, cfg: &super::preprocess::PreprocessConfig) -> Self {
        CacheConfig {
            source: source.to_string(),
            num_scales: cfg.graph.num_scales,
            obs_steps: cfg.obs_steps,
            pred_steps: cfg.pred_steps,
            crop: cfg.pred_range,
            cross_dist: cfg.graph.cross_dist,
            cross_angle: cfg.graph.cross_angle,
        }
    }

    /// An error naming every setting in which this cache differs from what `model` needs.
    pub fn check_model(&self, model: &ModelConfig, what: &str) -> Result<()> {
        let mut diff = Vec::new();
        for (name, have, need) in [
            ("number of scales", self.num_scales, model.num_scales),
            ("observed steps", self.obs_steps, model.obs_steps),
            ("predicted steps", self.pred_steps, model.pred_steps),
        ] {
            if have != need {
                diff.push(format!("{name}: cache {have}, model {need}"));
            }
        }
        if !diff.is_empty() {
            bail!(
                "{what} was preprocessed for another model ({}); re-run preprocess with \
                 this model's config, or train with one that matches the cache",
                diff.join("; ")
            );
        }
        Ok(())
    }
}

/// One shard of a manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    /// File name inside the cache folder.
    pub file: String,
    /// Lane node count of each of its scenarios, in order.
    pub nodes: Vec<u32>,
}

/// What a cache folder holds: its build configuration and its shards, in order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    pub config: CacheConfig,
    pub shards: Vec<ShardEntry>,
    /// Inputs the build tried (files, synthetic scenarios); 0 in caches of older builds.
    #[serde(default)]
    pub inputs: usize,
    /// (input, reason) of every input the build skipped, so that a reader of the cache still
    /// reports them.
    #[serde(default)]
    pub skipped: Vec<(String, String)>,
}

impl Manifest {
    pub fn new(config: CacheConfig) -> Self {
        Manifest {
            format: MANIFEST_FORMAT,
            config,
            shards: Vec::new(),
            inputs: 0,
            skipped: Vec::new(),
        }
    }

    /// What the build skipped, as a report over its inputs.
    pub fn build_report(&self) -> SkipReport {
        SkipReport {
            total: self.inputs.max(self.scenarios() + self.skipped.len()),
            skipped: self.skipped.clone(),
        }
    }

    /// Number of scenarios over all shards.
    pub fn scenarios(&self) -> usize {
        self.shards.iter().map(|s| s.nodes.len()).sum()
    }

    /// Writes `dir/manifest.json` atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        crate::files::write_atomic(&dir.join(MANIFEST), &serde_json::to_vec(self)?)
    }

    /// The manifest of `dir`, `None` when it has none.
    pub fn read(dir: &Path) -> Result<Option<Manifest>> {
        let p = dir.join(MANIFEST);
        let text = match std::fs::read(&p) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("reading {}", p.display())),
        };
        let m: Manifest = serde_json::from_slice(&text)
            .with_context(|| format!("{}: not a cache manifest", p.display()))?;
        if m.format != MANIFEST_FORMAT {
            bail!(
                "{}: manifest format {}, this build reads {MANIFEST_FORMAT}: re-run preprocess",
                p.display(),
                m.format
            );
        }
        for s in &m.shards {
            // Shards are plain names inside the folder: a manifest cannot point elsewhere.
            if s.file.contains(['/', '\\']) || s.file.starts_with('.') {
                bail!("{}: bad shard name {:?}", p.display(), s.file);
            }
        }
        Ok(Some(m))
    }
}

/// One open shard: its file and its record table, verified when opened.
struct OpenShard {
    path: PathBuf,
    file: std::fs::File,
    records: Vec<Record>,
}

/// Reads `buf.len()` bytes at `off` of `f` (a positioned read: no shared file offset, so the
/// workers read one file at once without a lock).
fn read_at(f: &std::fs::File, buf: &mut [u8], off: u64) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        std::os::unix::fs::FileExt::read_exact_at(f, buf, off)
    }
    #[cfg(windows)]
    {
        let mut done = 0;
        while done < buf.len() {
            match std::os::windows::fs::FileExt::seek_read(f, &mut buf[done..], off + done as u64)?
            {
                0 => return Err(std::io::ErrorKind::UnexpectedEof.into()),
                n => done += n,
            }
        }
        Ok(())
    }
}

fn open_shard(path: &Path) -> Result<OpenShard> {
    let file = super::fsutil::open_regular(path).context("cache shard")?;
    let what = path.display().to_string();
    let file_len = file
        .metadata()
        .with_context(|| format!("reading {what}"))?
        .len();
    let mut head = vec![0u8; file_len.min(16) as usize];
    read_at(&file, &mut head, 0).with_context(|| format!("reading {what}"))?;
    let hl = header_len(&head, &what)?;
    if (hl as u64) > file_len {
        bail!("{what}: truncated header");
    }
    let mut header = vec![0u8; hl];
    read_at(&file, &mut header, 0).with_context(|| format!("reading {what}"))?;
    let records = shard_index(&header, file_len, &what)?;
    Ok(OpenShard {
        path: path.to_path_buf(),
        file,
        records,
    })
}

thread_local! {
    /// Each reading thread's record buffer and decompression scratch, grown to the largest
    /// record it has read and reused: reading allocates nothing per record.
    static BUFFERS: std::cell::RefCell<(Vec<u8>, Vec<u8>)> = const {
        std::cell::RefCell::new((Vec::new(), Vec::new()))
    };
}

/// A cache read in place: the record tables of its manifest's shards in memory (24 bytes a
/// scenario), a scenario read and decoded only when asked for. Records are read with
/// positioned reads into a per-thread buffer, not through a memory map: a mapping keeps every
/// page it has touched in the process's resident set (over an epoch, the whole cache), while
/// a read leaves the pages to the kernel's page cache, which is shared and reclaimable. So the
/// resident set stays the same over any number of epochs, whatever the size of the cache.
pub struct CacheSet {
    dir: PathBuf,
    pub manifest: Manifest,
    shards: Vec<OpenShard>,
    /// Global index of each open shard's first scenario (plus the total at the end).
    starts: Vec<usize>,
    nodes: Vec<u32>,
    /// Shards that could not be opened, with why (they are left out).
    pub report: SkipReport,
}

impl CacheSet {
    /// Opens the cache in `dir` (which must have a manifest); shards that fail their checks
    /// are skipped and reported, as with [`read_cache_dir`].
    pub fn open(dir: &Path) -> Result<CacheSet> {
        let manifest = Manifest::read(dir)?.ok_or_else(|| {
            anyhow!(
                "{}: no {MANIFEST} (a cache from an older build): re-run preprocess",
                dir.display()
            )
        })?;
        let mut report = SkipReport {
            total: manifest.shards.len(),
            skipped: Vec::new(),
        };
        let mut shards = Vec::new();
        let mut starts = vec![0];
        let mut nodes = Vec::new();
        for e in &manifest.shards {
            let p = dir.join(&e.file);
            match open_shard(&p).and_then(|s| {
                if s.records.len() == e.nodes.len() {
                    Ok(s)
                } else {
                    bail!(
                        "{}: {} records, the manifest lists {}",
                        p.display(),
                        s.records.len(),
                        e.nodes.len()
                    )
                }
            }) {
                Ok(s) => {
                    starts.push(starts.last().copied().unwrap_or(0) + s.records.len());
                    nodes.extend_from_slice(&e.nodes);
                    shards.push(s);
                }
                Err(err) if err.downcast_ref::<OtherVersion>().is_some() => return Err(err),
                Err(err) => report
                    .skipped
                    .push((p.display().to_string(), format!("{err:#}"))),
            }
        }
        Ok(CacheSet {
            dir: dir.to_path_buf(),
            manifest,
            shards,
            starts,
            nodes,
            report,
        })
    }

    /// The cache folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Number of scenarios in the readable shards.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// Lane node count of scenario `i` (from the manifest, nothing decoded).
    pub fn num_nodes(&self, i: usize) -> usize {
        self.nodes[i] as usize
    }

    /// The id of scenario `i` (used when a run resolves an order file, `train --order`): the
    /// record is read and its checksum verified, its body decompressed, but only the id is
    /// parsed (no arrays, no derived relation scales).
    pub fn id(&self, i: usize) -> Result<String> {
        self.with_record(i, unpack_id)
    }

    /// Reads and decodes scenario `i`, verifying its checksum.
    pub fn get(&self, i: usize) -> Result<Scenario> {
        self.with_record(i, unpack)
    }

    /// Reads record `i` into this thread's buffer, verifies its checksum and hands it to `f`
    /// (with the scratch buffer of decompression); errors name the shard and record.
    fn with_record<T>(
        &self,
        i: usize,
        f: impl FnOnce(&[u8], &mut Vec<u8>) -> Result<T>,
    ) -> Result<T> {
        let k = self.starts.partition_point(|&s| s <= i) - 1;
        let sh = &self.shards[k];
        let r = i - self.starts[k];
        let rec = sh.records[r];
        let what = sh.path.display();
        BUFFERS.with(|b| {
            let (buf, scratch) = &mut *b.borrow_mut();
            buf.clear();
            buf.resize(rec.len as usize, 0);
            read_at(&sh.file, buf, rec.off)
                .with_context(|| format!("{what}: reading record {r} (truncated shard?)"))?;
            let checked = if sum64(buf) == rec.sum {
                f(buf, scratch)
            } else {
                Err(anyhow!("checksum mismatch (corrupt shard)"))
            };
            checked.with_context(|| format!("{what}: record {r}"))
        })
    }
}
