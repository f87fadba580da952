//! The host form of a batch's backend tables: what the tables depend on besides the batch
//! (`TableLayout`, asked of the backend once, before the data pipeline starts) and the
//! LaneConv relations in the form that backend reads (`LaneTables`), built by a pure function
//! of the batch's relations, the model's width and the layout. The data workers build them;
//! the training thread uploads them in the batch's one write and takes views.

use super::gpu::lane_tables::stacked_tables_into;
pub use super::gpu::lane_tables::{ChunkTables, CompactTables, StackedTables};
use super::Csr;

/// What a backend's batch tables depend on besides the batch and the model config
/// (`LaneConvOps::table_layout`): plain data, handed to the data workers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TableLayout {
    pub lanes: LaneLayout,
    /// The backend keeps values computed in f64 whole (the f64 CPU): the pair distances are
    /// uploaded as f64 rather than rounded to f32 on the host.
    pub f64_values: bool,
}

/// The form of the LaneConv relations a backend reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LaneLayout {
    /// The per-relation CSRs and their transposes, as the batch holds them (the CPU).
    Csr,
    /// The GPU's stacked, chunked tables (`StackedTables`), planned for this binding limit
    /// and memory budget (`gpu::lane_plan`).
    Stacked {
        max_binding: u64,
        budget: Option<u64>,
    },
}

/// A batch's LaneConv relations in host form, for the layout they were built for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum LaneTables {
    /// The batch's own CSRs (nothing to build).
    Csr,
    Stacked(StackedTables),
}

impl LaneTables {
    /// The tables of `rels` (receiver rows, senders) and their transposes `rels_t` over
    /// `num_nodes` nodes, for LaneConvs `channels` wide.
    pub fn new(
        rels: &[Csr],
        rels_t: &[Csr],
        num_nodes: usize,
        channels: usize,
        layout: &LaneLayout,
    ) -> Self {
        let mut t = LaneTables::Csr;
        t.fill(rels, rels_t, num_nodes, channels, layout);
        t
    }

    /// `LaneTables::new` into these tables' buffers (the same values).
    pub fn fill(
        &mut self,
        rels: &[Csr],
        rels_t: &[Csr],
        num_nodes: usize,
        channels: usize,
        layout: &LaneLayout,
    ) {
        match *layout {
            LaneLayout::Csr => *self = LaneTables::Csr,
            LaneLayout::Stacked {
                max_binding,
                budget,
            } => {
                if !matches!(self, LaneTables::Stacked(_)) {
                    *self = LaneTables::Stacked(StackedTables::default());
                }
                let LaneTables::Stacked(t) = self else {
                    unreachable!()
                };
                stacked_tables_into(t, rels, rels_t, num_nodes, channels, max_binding, budget);
            }
        }
    }

    /// Shrinks buffers far larger than these tables need (`data::recycle::trim`).
    pub fn trim(&mut self) {
        if let LaneTables::Stacked(t) = self {
            t.trim();
        }
    }

    /// The index lists to upload, in the order `LaneConvOps::lane_relations_from` takes
    /// their views: for `Csr`, each relation's (offsets, indices), then each transpose's.
    pub fn lists<'a>(&'a self, rels: &'a [Csr], rels_t: &'a [Csr]) -> Vec<&'a [u32]> {
        match self {
            LaneTables::Csr => rels
                .iter()
                .chain(rels_t)
                .flat_map(|c| [c.offsets.as_slice(), c.idx.as_slice()])
                .collect(),
            LaneTables::Stacked(t) => t.lists(),
        }
    }
}
