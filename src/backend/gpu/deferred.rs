//! Deferred parameter-gradient reductions: the second stage of GroupNorm's dγ/dβ and of the
//! bias gradient's column sums, queued instead of dispatched and run all together in one
//! dispatch (norm.wgsl `reduce_deferred`) before anything reads or writes a destination.
//!
//! Design rule: those sums only feed parameter gradients, which nothing reads before the
//! optimizer, so a step needs one dispatch for all of them instead of one each. Their
//! partials are views of one scratch arena that the queue owns (nothing else writes it), the
//! destinations are held (their buffers cannot go back to the pool) and their byte ranges are
//! recorded. Any dispatch, copy, clear or upload touching a pending range first records the
//! queued dispatch (`touch`), so every reader and writer sees the finished sums in program
//! order; so do `sync` and drop, and a fault drops the queue. Each workgroup of the one
//! dispatch does the arithmetic of one workgroup of the kernel it replaces, so the results
//! are bit-identical with deferral on or off (`GpuBackend::set_deferred_reductions`). A job
//! table is uploaded only when none of the last few on the device holds the same words (a
//! step queues the same jobs on the same pooled buffers every time, so after the first step
//! there is no upload).

use super::cmd::Arg;
use super::norm::{NormParams, REDUCE_DEFERRED};
use super::pool::PoolBuf;
use super::runtime::{GpuBackend, GpuTensor};
use std::sync::Arc;

/// Destination buffers one reduction dispatch binds (norm.wgsl `dst0`..`dst3`).
const DEST_SLOTS: usize = 4;
/// Words per job in the table (norm.wgsl `JOB_WORDS`).
const JOB_WORDS: usize = 9;
/// Values of a job's row per workgroup (norm.wgsl `RED_VALS`).
const RED_VALS: usize = 8;
/// The first partials arena; it doubles when a step needs more, up to `ARENA_CAP`.
const ARENA_MIN: u64 = 1 << 20;
/// Past this, a full arena is reduced and reused within the step.
const ARENA_CAP: u64 = 64 << 20;
/// Job tables kept on the device for reuse.
const TABLES: usize = 8;

impl GpuBackend {
    /// Queue the parameter-gradient sums and run them in one dispatch per step (default), or
    /// dispatch each where it is made. The results are bit-identical either way.
    pub fn set_deferred_reductions(&mut self, on: bool) {
        self.flush_deferred();
        self.tuning.defer_reductions = on;
    }

    /// Record the queued sums now if `bytes` bytes of `buf` from `off` hold a pending one.
    pub(super) fn touch(&mut self, buf: &Arc<PoolBuf>, off: u64, bytes: u64) {
        if !self.deferred.ranges.is_empty() && self.deferred.overlaps(buf, off, bytes) {
            self.flush_deferred();
        }
    }

    /// A [rows, width] tensor of stage-1 partials: a view of the arena when deferring, else
    /// a fresh tensor.
    pub(super) fn partials(&mut self, rows: usize, width: usize, what: &str) -> GpuTensor {
        if !self.tuning.defer_reductions {
            return self.alloc(&[rows, width], what);
        }
        let bytes = (rows * width) as u64 * 4;
        self.check_size(bytes, what, &[rows, width]);
        let align = (self.limits.min_storage_buffer_offset_alignment as u64).max(4);
        let need = bytes.max(4).next_multiple_of(align);
        let limit = ARENA_CAP.min(self.max_binding());
        let mut cap = self.deferred.arena.as_ref().map_or(0, |a| a.raw().size());
        // A step that overflowed the arena: the next one starts in an arena that holds all of
        // its partials, so from the second step on every step runs the queue once, before
        // the optimizer, on the same buffers (and bind groups).
        let want = self.deferred.want.min(limit);
        if self.deferred.used == 0 && want > cap {
            self.deferred.arena = None;
            self.deferred.arena = Some(self.pool_get(want, false));
            cap = want;
        }
        if self.deferred.used + need > cap {
            // Reduce what the arena holds, then start over in one twice as large (up to the
            // cap).
            self.deferred.filling = true;
            self.flush_deferred();
            self.deferred.filling = false;
            self.deferred.used = 0;
            let size = need.max((2 * cap).max(ARENA_MIN).min(limit));
            if size > cap {
                self.deferred.arena = None;
                self.deferred.arena = Some(self.pool_get(size, false));
            }
        }
        self.deferred.requested += need;
        let off = self.deferred.used;
        self.deferred.used += need;
        self.deferred.open_end = self.deferred.used;
        GpuTensor {
            buf: self.deferred.arena.clone().expect("arena made above"),
            off,
            shape: vec![rows, width],
        }
    }

    /// Queue a = values [0, a.len()) and b = the rest of Σ over the `chunks` rows of `part`
    /// [chunks, width] (a view from `partials`).
    pub(super) fn defer_reduce(
        &mut self,
        part: &GpuTensor,
        chunks: usize,
        width: usize,
        a: &GpuTensor,
        b: Option<&GpuTensor>,
    ) {
        self.defer_reduce_cols(part, chunks, (0, width), a, b, true);
    }

    /// Queue the sums over the `chunks` rows of `part` [chunks, stride] of the columns
    /// `col..col + a.len() + b.len()` only, into a then b. `last`: no later job reads `part`
    /// (until then a flush keeps its rows from being handed out again).
    pub(super) fn defer_reduce_cols(
        &mut self,
        part: &GpuTensor,
        chunks: usize,
        (col, stride): (usize, usize),
        a: &GpuTensor,
        b: Option<&GpuTensor>,
        last: bool,
    ) {
        let dests: Vec<&GpuTensor> = std::iter::once(a).chain(b).collect();
        let width: usize = dests.iter().map(|d| d.len()).sum();
        assert!(
            col + width <= stride && chunks * stride <= part.len(),
            "deferred reduction: columns {col}..{} of partials [{chunks}, {stride}]",
            col + width
        );
        let d = &self.deferred;
        let mut new_bufs: Vec<&Arc<PoolBuf>> = Vec::new();
        for t in &dests {
            if !d
                .bufs
                .iter()
                .chain(new_bufs.iter().copied())
                .any(|x| Arc::ptr_eq(x, &t.buf))
            {
                new_bufs.push(&t.buf);
            }
        }
        let clash = dests
            .iter()
            .any(|t| d.overlaps(&t.buf, t.off, t.len() as u64 * 4));
        if clash || d.bufs.len() + new_bufs.len() > DEST_SLOTS {
            self.flush_deferred();
        }
        let mut slot = |t: &GpuTensor| -> u32 {
            let bufs = &mut self.deferred.bufs;
            match bufs.iter().position(|x| Arc::ptr_eq(x, &t.buf)) {
                Some(i) => i as u32,
                None => {
                    bufs.push(t.buf.clone());
                    bufs.len() as u32 - 1
                }
            }
        };
        let sa = slot(a);
        let sb = b.map_or(sa, &mut slot);
        let elem = |t: &GpuTensor| (t.off / 4) as u32;
        let d = &mut self.deferred;
        d.words.extend_from_slice(&[
            d.groups,
            elem(part) + col as u32,
            chunks as u32,
            width as u32,
            a.len() as u32,
            sa | (sb << 8),
            elem(a),
            b.map_or(0, elem),
            stride as u32,
        ]);
        d.groups += width.div_ceil(RED_VALS) as u32;
        for t in dests {
            let r = d.ranges.entry(Arc::as_ptr(&t.buf) as usize).or_default();
            r.insert(t.off, t.off + t.len() as u64 * 4);
            d.held.push(t.clone());
        }
        d.open_end = if last {
            0
        } else {
            d.open_end.max(part.off + part.len() as u64 * 4)
        };
    }

    /// Record the queued sums as one dispatch (nothing if none are queued).
    pub(super) fn flush_deferred(&mut self) {
        if self.deferred.words.is_empty() {
            return;
        }
        self.counters.deferred_flushes += 1;
        if !self.deferred.filling {
            // A flush the arena did not force ends a run of partials: size the next one's.
            let d = &mut self.deferred;
            let cap = d.arena.as_ref().map_or(0, |a| a.raw().size());
            if d.requested > cap {
                d.want = d.requested.next_power_of_two();
            }
            d.requested = 0;
        }
        // What forced this dispatch, for finding a flush cause (docs/gpu.md).
        if std::env::var_os("LANEGCN_TRACE_FLUSH").is_some() {
            let bt = std::backtrace::Backtrace::force_capture();
            eprintln!("deferred parameter-gradient sums recorded at:\n{bt}");
        }
        let d = &mut self.deferred;
        let words = std::mem::take(&mut d.words);
        let groups = std::mem::take(&mut d.groups);
        let bufs = std::mem::take(&mut d.bufs);
        // Each buffer bound up to its last pending byte (the counters' bytes bound).
        let ends: Vec<u64> = bufs
            .iter()
            .map(|b| d.ranges[&(Arc::as_ptr(b) as usize)].values().max().copied())
            .map(|e| e.unwrap_or(4))
            .collect();
        d.ranges.clear();
        let held = std::mem::take(&mut d.held);
        let part_end = d.used;
        // Later partials go after those still to be queued; the rest of the arena is free.
        d.used = d.open_end;
        let arena = d.arena.clone().expect("queued partials live in the arena");
        let table = match d.tables.iter().position(|(_, w)| *w == words) {
            Some(i) => d.tables.remove(i).0,
            None => {
                if d.tables.len() >= TABLES {
                    d.tables.remove(0);
                }
                self.upload_u32(&words)
            }
        };
        let upto = |b: &Arc<PoolBuf>, end: u64| GpuTensor {
            buf: b.clone(),
            off: 0,
            shape: vec![(end / 4) as usize],
        };
        let part = upto(&arena, part_end);
        let dst: Vec<GpuTensor> = bufs.iter().zip(ends).map(|(b, e)| upto(b, e)).collect();
        let mut args = vec![(&part).into(), (&table).into()];
        args.extend((0..DEST_SLOTS).map(|i| Arg::from(dst.get(i))));
        let p = NormParams {
            jobs: (words.len() / JOB_WORDS) as u32,
            groups,
            ..Default::default()
        };
        let grid = self.grid_rows(groups as usize);
        self.launch(&REDUCE_DEFERRED, &p, &args, grid);
        self.deferred.tables.push((table, words));
        drop(held);
    }
}
