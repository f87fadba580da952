//! Batch preparation off the critical path: scenarios are decoded (from a cache, only those of
//! the batches being prepared), rotated by the augmentation and concatenated into [`Batch`]es
//! (CSRs, transposes, index offsets, Att pairs) by worker threads a few batches ahead of the
//! step that consumes them.
//!
//! Determinism: batch `bi` is a pure function of (set, order, bi) and of the augmentation's
//! (seed, epoch, bi, slot) — never of the thread that built it — and batches are handed over in
//! index order, so any number of workers (0 = build inline) gives the same batches in the same
//! order, and a resumed run the same batches as an uninterrupted one.

use super::augment::{rotate_in_place, rotation_angle};
use super::batch::Batch;
use super::cache::CacheSet;
use super::recycle::{Held, Pool, Recycle};
use super::Scenario;
use crate::backend::tables::TableLayout;
use crate::config::ModelConfig;
use crate::model::BatchTables;
use anyhow::Result;
use std::borrow::Cow;
use std::ops::Range;
use std::sync::mpsc;

/// Scenarios addressed by index: in memory, or decoded on demand from a cache.
pub trait ScenarioSet: Sync {
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Lane node count of scenario `i` (without decoding it, where the set can).
    fn num_nodes(&self, i: usize) -> usize;
    /// actors² of scenario `i` (its A2A pairs at most) where the set knows it without
    /// decoding; 0 otherwise. Ranks the pre-flight batch beside the node count.
    fn pair_weight(&self, _i: usize) -> usize {
        0
    }
    /// Scenario `i`: borrowed when held, decoded when streamed.
    fn get(&self, i: usize) -> Result<Cow<'_, Scenario>>;
    /// The id of scenario `i` (a set that streams reads it without decoding the scenario).
    fn id(&self, i: usize) -> Result<String> {
        Ok(self.get(i)?.id.clone())
    }
}

/// Scenarios held in memory: on the slice reference (so that `&&[Scenario]` coerces to
/// `&dyn ScenarioSet`) and on an owned `Vec` (a `Box<dyn ScenarioSet>` of loaded data), one body.
macro_rules! held_scenario_set {
    ($t:ty) => {
        impl ScenarioSet for $t {
            fn len(&self) -> usize {
                <[Scenario]>::len(self)
            }
            fn num_nodes(&self, i: usize) -> usize {
                self[i].graph.num_nodes
            }
            fn pair_weight(&self, i: usize) -> usize {
                self[i].num_actors * self[i].num_actors
            }
            fn get(&self, i: usize) -> Result<Cow<'_, Scenario>> {
                Ok(Cow::Borrowed(&self[i]))
            }
        }
    };
}
held_scenario_set!(&[Scenario]);
held_scenario_set!(Vec<Scenario>);

impl ScenarioSet for CacheSet {
    fn len(&self) -> usize {
        CacheSet::len(self)
    }
    fn num_nodes(&self, i: usize) -> usize {
        CacheSet::num_nodes(self, i)
    }
    fn get(&self, i: usize) -> Result<Cow<'_, Scenario>> {
        CacheSet::get(self, i).map(Cow::Owned)
    }
    fn id(&self, i: usize) -> Result<String> {
        CacheSet::id(self, i)
    }
}

/// How many batches are prepared ahead, by how many threads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PipelineOptions {
    /// Worker threads (0: prepare each batch inline, when it is needed).
    pub workers: usize,
    /// Batches prepared ahead of the one being consumed, all workers together (at least 1):
    /// at most `depth + 1` prepared batches are alive at once, however long the run.
    pub depth: usize,
}

impl PipelineOptions {
    /// The most prepared batches alive at once in [`run_ordered`] (the one being consumed
    /// and those being built or waiting included): one inline, `depth + 1` with workers
    /// (a worker starts batch `bi` only once `bi - depth - 1` is consumed, and the consumer
    /// drops a batch before it lets the next one in).
    pub fn alive(&self) -> usize {
        if self.workers == 0 {
            1
        } else {
            self.depth.max(1) + 1
        }
    }
}

impl Default for PipelineOptions {
    /// Two workers, two batches ahead in all (one each): enough to hide preparation behind a
    /// step, few enough that the prepared batches stay a small part of memory.
    fn default() -> Self {
        PipelineOptions {
            workers: 2,
            depth: 2,
        }
    }
}

/// The rotation augmentation of one batch: the angles are a function of these only.
#[derive(Clone, Copy, Debug)]
pub struct Rotation {
    pub seed: u64,
    pub epoch: usize,
    pub batch: usize,
    /// Slot of the first scenario in the global batch (a rank's share starts past 0).
    pub slot0: usize,
    pub max_deg: f32,
}

/// A batch ready for the step, with its device tables in host form (built here, on the
/// worker, for the backend's `TableLayout`: the training thread only uploads them) and the
/// scenarios it was built from (inference needs them to map predictions to the world frame
/// and for the ground truth).
pub struct Prepared<'a> {
    pub scenarios: Vec<Cow<'a, Scenario>>,
    pub batch: Batch,
    pub tables: BatchTables,
}

/// The process's pools of prepared-batch buffers (`prepare` takes from them; dropping a
/// prepared batch or its tables gives back). Each keeps `base` shells plus, while a
/// [`run_ordered`] runs, as many as that pipeline can have batches alive
/// ([`PipelineOptions::alive`]): a shell beyond those would only keep the largest batch it
/// once held.
pub struct BatchPool {
    pub batches: Pool<Batch>,
    pub tables: Pool<BatchTables>,
}

impl BatchPool {
    pub const fn new(base: usize) -> Self {
        BatchPool {
            batches: Pool::new(base),
            tables: Pool::new(base),
        }
    }

    /// Raises both pools' caps by what a pipeline of `opts` can have alive, until dropped.
    pub fn hold(&self, opts: &PipelineOptions) -> PoolHold<'_> {
        let n = opts.alive();
        PoolHold {
            _batches: self.batches.hold(n),
            _tables: self.tables.hold(n),
        }
    }
}

/// A pipeline's raise of both pools' caps ([`BatchPool::hold`]).
pub struct PoolHold<'a> {
    _batches: Held<'a, Batch>,
    _tables: Held<'a, BatchTables>,
}

static POOL: BatchPool = BatchPool::new(0);

/// The batch of scenarios `idx` of `set`, rotated by `rot` when given, with its tables for a
/// backend of table layout `layout` (`LaneConvOps::table_layout`). The batch and the tables
/// are built into recycled buffers (the process's pool) and hand them back when dropped.
pub fn prepare<'a, S: ScenarioSet + ?Sized>(
    set: &'a S,
    idx: &[usize],
    mc: &ModelConfig,
    rot: Option<Rotation>,
    layout: &TableLayout,
) -> Result<Prepared<'a>> {
    prepare_in(&POOL, set, idx, mc, rot, layout)
}

/// `prepare` with the buffers of `pool`.
pub fn prepare_in<'a, S: ScenarioSet + ?Sized>(
    pool: &'static BatchPool,
    set: &'a S,
    idx: &[usize],
    mc: &ModelConfig,
    rot: Option<Rotation>,
    layout: &TableLayout,
) -> Result<Prepared<'a>> {
    let mut scenarios = idx
        .iter()
        .map(|&i| set.get(i))
        .collect::<Result<Vec<_>>>()?;
    if let Some(r) = rot.filter(|r| r.max_deg > 0.0) {
        for (slot, s) in scenarios.iter_mut().enumerate() {
            let phi = rotation_angle(r.seed, r.epoch, r.batch, r.slot0 + slot, r.max_deg);
            // A decoded scenario is rotated where it is; a held one is copied first.
            rotate_in_place(s.to_mut(), phi);
        }
    }
    let refs: Vec<&Scenario> = scenarios.iter().map(|s| s.as_ref()).collect();
    let mut batch = pool.batches.take().unwrap_or_default();
    batch.fill(&refs, mc);
    batch.recycle = Recycle::to(&pool.batches);
    let mut tables = pool
        .tables
        .take()
        .unwrap_or_else(|| BatchTables::empty(*layout));
    tables.fill(&batch, mc, layout);
    tables.recycle = Recycle::to(&pool.tables);
    Ok(Prepared {
        scenarios,
        batch,
        tables,
    })
}

/// Runs `produce(bi)` for every `bi` in `range` on `opts.workers` threads (worker k takes
/// k, k + workers, …) and hands the results to `consume` in index order on the calling thread.
/// A worker starts batch `bi` only once `bi - opts.depth` has been consumed, so at most
/// `depth + 1` results (the one being consumed included) are alive at any time, whatever the
/// scheduling. `consume` returns false to stop early; the workers then stop too. With 0
/// workers everything runs inline, in the same order.
pub fn run_ordered<T, P, C>(
    range: Range<usize>,
    opts: &PipelineOptions,
    produce: P,
    consume: C,
) -> Result<()>
where
    T: Send,
    P: Fn(usize) -> T + Sync,
    C: FnMut(usize, T) -> Result<bool>,
{
    // The process's pools keep as many shells as this pipeline has batches alive.
    let _held = POOL.hold(opts);
    run_in_order(range, opts, produce, consume)
}

/// `run_ordered` without sizing the pools.
fn run_in_order<T, P, C>(
    range: Range<usize>,
    opts: &PipelineOptions,
    produce: P,
    mut consume: C,
) -> Result<()>
where
    T: Send,
    P: Fn(usize) -> T + Sync,
    C: FnMut(usize, T) -> Result<bool>,
{
    let w = opts.workers.min(range.len());
    if w == 0 {
        for bi in range {
            if !consume(bi, produce(bi))? {
                break;
            }
        }
        return Ok(());
    }
    let start = range.start;
    let ahead = opts.depth.max(1);
    let gate = Gate::new(start);
    std::thread::scope(|scope| {
        let produce = &produce;
        let gate = &gate;
        let rxs: Vec<mpsc::Receiver<T>> = (0..w)
            .map(|k| {
                // The gate bounds what a worker holds; the channel never blocks the sender.
                let (tx, rx) = mpsc::channel();
                let r = range.clone();
                std::thread::Builder::new()
                    .name(format!("batch-prep-{k}"))
                    .spawn_scoped(scope, move || {
                        for bi in (r.start + k..r.end).step_by(w) {
                            // The consumer stopped: nothing more is wanted.
                            if !gate.wait_for(bi, ahead) || tx.send(produce(bi)).is_err() {
                                break;
                            }
                        }
                    })
                    .expect("spawning a batch preparation thread");
                rx
            })
            .collect();
        // Releases the workers however this thread leaves the loop, a panic in `consume`
        // included: a worker waiting at the gate would otherwise keep the scope from
        // joining, and the panic would hang instead of propagating.
        let release = StopOnDrop(gate);
        let mut res = Ok(());
        for bi in range {
            // A closed channel means its worker panicked; the scope re-raises the panic.
            let Ok(t) = rxs[(bi - start) % w].recv() else {
                break;
            };
            // `t` is moved into `consume` and dropped there (or kept by it) before the next
            // batch is let in.
            match consume(bi, t) {
                Ok(true) => gate.consumed(bi),
                Ok(false) => break,
                Err(e) => {
                    res = Err(e);
                    break;
                }
            }
        }
        // Unblock workers waiting at the gate (`release`, dropped here) or to hand over
        // batches nobody will take.
        drop(release);
        drop(rxs);
        res
    })
}

/// Stops the gate when dropped (the end of `run_ordered`'s consuming loop, or its unwind).
struct StopOnDrop<'a>(&'a Gate);

impl Drop for StopOnDrop<'_> {
    fn drop(&mut self) {
        self.0.stop();
    }
}

/// The next batch index the consumer will take, shared by the workers of [`run_ordered`].
struct Gate {
    next: std::sync::Mutex<(usize, bool)>,
    cv: std::sync::Condvar,
}

impl Gate {
    fn new(start: usize) -> Self {
        Gate {
            next: std::sync::Mutex::new((start, false)),
            cv: std::sync::Condvar::new(),
        }
    }

    /// Blocks until batch `bi` is at most `ahead` past the next one to be consumed; false
    /// once the consumer has stopped.
    fn wait_for(&self, bi: usize, ahead: usize) -> bool {
        let mut g = self.next.lock().unwrap_or_else(|e| e.into_inner());
        while !g.1 && bi > g.0 + ahead {
            g = self.cv.wait(g).unwrap_or_else(|e| e.into_inner());
        }
        !g.1
    }

    fn consumed(&self, bi: usize) {
        self.next.lock().unwrap_or_else(|e| e.into_inner()).0 = bi + 1;
        self.cv.notify_all();
    }

    fn stop(&self) {
        self.next.lock().unwrap_or_else(|e| e.into_inner()).1 = true;
        self.cv.notify_all();
    }
}

/// Peak resident set of this process (VmHWM of /proc/self/status) in bytes, where the system
/// reports it.
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::tables::{LaneLayout, LaneTables};
    use crate::data::toy::toy_scenario;

    /// Scenarios of varied sizes (so that a recycled buffer is met by a larger and a smaller
    /// batch than the one that sized it).
    fn scenarios(mc: &ModelConfig) -> Vec<Scenario> {
        (0..12)
            .map(|i| toy_scenario(i as u64, 2 + i % 5, 2 + i % 4, 3 + (i * 7) % 9, mc))
            .collect()
    }

    fn pool() -> &'static BatchPool {
        Box::leak(Box::new(BatchPool::new(8)))
    }

    /// Every f32 of a batch as bits, every other field as `Debug` text (exact for integers).
    fn fields(b: &Batch) -> (Vec<Vec<u32>>, String) {
        let f = [
            &b.actor_feats,
            &b.actor_ctrs,
            &b.node_ctrs,
            &b.node_feats,
            &b.node_meta,
            &b.gt,
            &b.has,
            &b.frames,
        ]
        .map(|v| v.iter().map(|x| x.to_bits()).collect())
        .to_vec();
        (f, format!("{b:?}"))
    }

    /// Batches and tables built into recycled buffers equal fresh ones field by field, for
    /// the CPU's layout, a GPU's compacted and dense layouts and a binding small enough to
    /// chunk the relations, through batches larger and smaller than the buffers' last use.
    #[test]
    fn a_recycled_build_equals_a_fresh_one() {
        let wide = ModelConfig::default();
        let narrow = ModelConfig {
            channels: 32,
            ..ModelConfig::default()
        };
        let quirk = ModelConfig {
            att_offset_quirk: true,
            ..ModelConfig::default()
        };
        let layouts = [
            TableLayout {
                lanes: LaneLayout::Csr,
                f64_values: true,
            },
            crate::diagnostics::memory::gpu_table_layout(Default::default()),
            TableLayout {
                lanes: LaneLayout::Stacked {
                    max_binding: 1 << 17,
                    budget: None,
                },
                f64_values: false,
            },
        ];
        for mc in [&wide, &narrow, &quirk] {
            let set = scenarios(mc);
            let pool = pool();
            for layout in &layouts {
                for idx in [&[0, 1, 2, 3, 4, 5][..], &[6], &[7, 8, 9], &[], &[10, 11, 1]] {
                    let p = prepare_in(pool, &set, idx, mc, None, layout).unwrap();
                    let refs: Vec<&Scenario> = idx.iter().map(|&i| &set[i]).collect();
                    let fresh = Batch::new(&refs, mc);
                    assert_eq!(fields(&p.batch), fields(&fresh), "batch {idx:?}");
                    assert_eq!(p.tables, BatchTables::new(&fresh, mc, layout), "{idx:?}");
                    // Relations as `from_edges` of the concatenated, offset edge lists.
                    let m = fresh.num_nodes();
                    let sc = mc.num_scales;
                    for (r, (c, ct)) in p
                        .batch
                        .relations
                        .iter()
                        .zip(&p.batch.relations_t)
                        .enumerate()
                    {
                        let (mut u, mut v, mut off) = (Vec::new(), Vec::new(), 0u32);
                        for s in &refs {
                            let g = &s.graph;
                            let e = match r {
                                _ if r < sc => g.pre.get(r),
                                _ if r < 2 * sc => g.suc.get(r - sc),
                                _ if r == 2 * sc => Some(&g.left),
                                _ => Some(&g.right),
                            };
                            if let Some(e) = e {
                                u.extend(e.u.iter().map(|&x| x + off));
                                v.extend(e.v.iter().map(|&x| x + off));
                            }
                            off += g.num_nodes as u32;
                        }
                        assert_eq!(
                            *c,
                            crate::backend::Csr::from_edges(m, &u, &v),
                            "relation {r}"
                        );
                        assert_eq!(*ct, c.transpose(m));
                    }
                }
                assert!(!pool.batches.is_empty() && !pool.tables.is_empty());
            }
        }
    }

    /// A pipeline's pools keep as many shells as it can have batches alive: past the first
    /// `alive` builds every build reuses a shell, the pools never keep more, and the shells
    /// are freed once the pipeline is over.
    #[test]
    fn the_pools_follow_the_pipelines_depth_and_workers() {
        let mc = ModelConfig::default();
        let set = scenarios(&mc);
        let layout = crate::diagnostics::memory::gpu_table_layout(Default::default());
        for (workers, depth) in [(0, 2), (1, 1), (2, 2), (2, 4), (3, 1)] {
            let opts = PipelineOptions { workers, depth };
            let alive = opts.alive();
            assert_eq!(alive, if workers == 0 { 1 } else { depth + 1 });
            let pool: &'static BatchPool = Box::leak(Box::new(BatchPool::new(0)));
            let held = pool.hold(&opts);
            assert_eq!((pool.batches.cap(), pool.tables.cap()), (alive, alive));
            let set = &set;
            let (mc, layout) = (&mc, &layout);
            let produce = |bi: usize| {
                let idx = [bi % 12, (5 * bi + 1) % 12];
                prepare_in(pool, set, &idx, mc, None, layout).unwrap()
            };
            let mut n = 0;
            run_in_order(0..40, &opts, produce, |_, p| {
                n += p.batch.num_scenarios;
                Ok(true)
            })
            .unwrap();
            assert_eq!(n, 80);
            let (bm, tm) = (pool.batches.misses(), pool.tables.misses());
            assert!(
                bm <= alive && tm <= alive,
                "{opts:?}: {bm} and {tm} fresh shells"
            );
            assert!(!pool.batches.is_empty() && pool.batches.len() <= alive);
            drop(held);
            assert_eq!((pool.batches.len(), pool.tables.len()), (0, 0), "{opts:?}");
        }
    }

    /// A warm build reuses the buffers of the batch dropped before it (the same allocations:
    /// nothing is allocated for them), and the pool keeps no more than it was given.
    #[test]
    fn a_warm_build_reuses_the_buffers() {
        let mc = ModelConfig::default();
        let set = scenarios(&mc);
        let layout = crate::diagnostics::memory::gpu_table_layout(Default::default());
        let pool = pool();
        let idx = [3, 1, 4, 5];
        let ptrs = |p: &Prepared| {
            let LaneTables::Stacked(t) = &p.tables.lanes else {
                panic!("stacked tables")
            };
            let k = t.chunks[0].compact.as_ref().unwrap();
            [
                p.batch.actor_feats.as_ptr() as usize,
                p.batch.node_meta.as_ptr() as usize,
                p.batch.relations[0].idx.as_ptr() as usize,
                p.batch.relations_t[0].offsets.as_ptr() as usize,
                p.batch.a2m.tgt.as_ptr() as usize,
                p.batch.a2a.by_ctx.idx.as_ptr() as usize,
                p.tables.pair_lists[0].as_ptr() as usize,
                p.tables.dist.as_ref().unwrap()[1].as_ptr() as usize,
                t.chunks[0].fwd.1.as_ptr() as usize,
                k.smap.1.as_ptr() as usize,
            ]
        };
        let first = prepare_in(pool, &set, &idx, &mc, None, &layout).unwrap();
        let cold = ptrs(&first);
        let cold_tables = first.tables.clone();
        drop(first);
        assert_eq!((pool.batches.len(), pool.tables.len()), (1, 1));
        for _ in 0..3 {
            let warm = prepare_in(pool, &set, &idx, &mc, None, &layout).unwrap();
            assert_eq!((pool.batches.len(), pool.tables.len()), (0, 0));
            assert_eq!(ptrs(&warm), cold, "every buffer reused");
            assert_eq!(warm.tables, cold_tables);
        }
        // A clone owns fresh buffers and does not join the pool.
        let p = prepare_in(pool, &set, &idx, &mc, None, &layout).unwrap();
        let copy = (p.batch.clone(), p.tables.clone());
        drop(p);
        drop(copy);
        assert_eq!((pool.batches.len(), pool.tables.len()), (1, 1));
    }
}
