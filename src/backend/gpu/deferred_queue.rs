//! The queue of deferred parameter-gradient sums (`GpuBackend::deferred`): state only, so
//! that the runtime can hold it without depending on the code that records its dispatch
//! (deferred.rs).

use super::pool::PoolBuf;
use super::tensor::{GpuIdx, GpuTensor};
use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

/// The queue (`GpuBackend::deferred`).
#[derive(Default)]
pub(super) struct Deferred {
    /// The partials arena and the bytes of it in use.
    pub(super) arena: Option<Arc<PoolBuf>>,
    pub(super) used: u64,
    /// Partials bytes handed out since the last flush the full arena did not force, the
    /// arena size the next run of partials wants (the last overflowing run's total), and
    /// whether the full arena is forcing the flush now.
    pub(super) requested: u64,
    pub(super) want: u64,
    pub(super) filling: bool,
    /// The end of the partials handed out but not yet queued (kept over a flush).
    pub(super) open_end: u64,
    /// The job table: `JOB_WORDS` words per job (see norm.wgsl), and the workgroups of all.
    pub(super) words: Vec<u32>,
    pub(super) groups: u32,
    /// The destination buffers, in slot order.
    pub(super) bufs: Vec<Arc<PoolBuf>>,
    /// Pending destination byte ranges per buffer: start → end, disjoint.
    pub(super) ranges: HashMap<usize, BTreeMap<u64, u64>>,
    /// The destinations, held until their sums are recorded.
    pub(super) held: Vec<GpuTensor>,
    /// Tables on the device and the words each holds, the latest last (a step that reduces
    /// more than once uploads none of its tables again).
    pub(super) tables: Vec<(GpuIdx, Vec<u32>)>,
}

impl Deferred {
    pub(super) fn overlaps(&self, buf: &Arc<PoolBuf>, off: u64, bytes: u64) -> bool {
        let Some(m) = self.ranges.get(&(Arc::as_ptr(buf) as usize)) else {
            return false;
        };
        m.range(..off + bytes.max(1))
            .next_back()
            .is_some_and(|(_, &end)| end > off)
    }

    /// Drop the queued jobs (after a fault: nothing pending will run).
    pub(super) fn clear(&mut self) {
        self.words.clear();
        self.groups = 0;
        self.bufs.clear();
        self.ranges.clear();
        self.held.clear();
        self.used = 0;
        self.open_end = 0;
    }
}
