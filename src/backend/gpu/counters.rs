//! What the GPU backend records and waits for, counted where it happens: dispatches (with the
//! FLOPs and bytes of each, from the shapes in its parameters and bindings), copies, clears,
//! submissions, blocking read-backs, uploads, and the host time spent recording, submitting
//! and waiting. `lanegcn bench` reports the difference over the timed steps.

use super::gemm_tiles::{tile_of_entry, TILED};
use super::shader::{Kernel, ParamsLayout, Shader};
use crate::backend::{BackendCounters, FamilyCount};

/// Running totals since the backend was made (see `BackendCounters` for the fields).
#[derive(Clone, Debug, Default)]
pub(super) struct Counters {
    pub dispatches: u64,
    pub copies: u64,
    pub copy_bytes: u64,
    pub clears: u64,
    pub clear_bytes: u64,
    pub submissions: u64,
    pub blocking_waits: u64,
    pub upload_writes: u64,
    pub upload_bytes: u64,
    pub deferred_flushes: u64,
    pub bind_groups_created: u64,
    pub record_ns: u64,
    pub submit_ns: u64,
    pub wait_ns: u64,
    /// Per shader family, in `Shader::ALL` order: (dispatches, FLOPs, bytes).
    pub families: [(u64, f64, f64); 7],
    /// Per tiled GEMM entry point, in `gemm_tiles::TILED` order: the same (which tile ran).
    pub tiled: [(u64, f64, f64); 8],
}

/// A field of a `Params` struct by name (0 when it has none).
fn field(layout: &ParamsLayout, words: &[u32], name: &str) -> f64 {
    layout
        .fields
        .iter()
        .find(|f| f.0 == name)
        .map_or(0.0, |f| words[f.1 / 4] as f64)
}

/// FLOPs of one dispatch from its parameters: 2·m·n·k for a product, one per summand for the
/// GEMM reductions and column sums, and one per output element for every other kernel (those
/// are memory-bound: their bytes are the figure that matters).
pub(super) fn flops(k: &Kernel, layout: &ParamsLayout, words: &[u32]) -> f64 {
    let f = |n: &str| field(layout, words, n);
    match (k.shader, k.entry) {
        (Shader::Matmul, e) if e == "gemm_small" || tile_of_entry(e).is_some() => {
            2.0 * f("m") * f("n") * f("k")
        }
        (Shader::Matmul, "gemm_reduce" | "gemm_reduce_grouped") => {
            f("splits").max(1.0) * f("m") * f("n")
        }
        (Shader::Matmul, _) => f("m") * f("n"),
        _ => f("n"),
    }
}

impl Counters {
    pub fn add_dispatch(&mut self, k: &Kernel, flops: f64, bytes: u64) {
        self.dispatches += 1;
        let add = |e: &mut (u64, f64, f64)| {
            e.0 += 1;
            e.1 += flops;
            e.2 += bytes as f64;
        };
        add(&mut self.families[k.shader as usize]);
        let tiled = |t: &(_, _, &Kernel)| t.2.shader == k.shader && t.2.entry == k.entry;
        if let Some(i) = TILED.iter().position(tiled) {
            add(&mut self.tiled[i]);
        }
    }

    pub fn snapshot(&self) -> BackendCounters {
        BackendCounters {
            dispatches: self.dispatches,
            copies: self.copies,
            copy_bytes: self.copy_bytes,
            clears: self.clears,
            clear_bytes: self.clear_bytes,
            submissions: self.submissions,
            blocking_waits: self.blocking_waits,
            upload_writes: self.upload_writes,
            upload_bytes: self.upload_bytes,
            deferred_flushes: self.deferred_flushes,
            bind_groups_created: self.bind_groups_created,
            record_s: self.record_ns as f64 * 1e-9,
            submit_s: self.submit_ns as f64 * 1e-9,
            wait_s: self.wait_ns as f64 * 1e-9,
            families: Shader::ALL
                .iter()
                .map(|s| {
                    let (d, f, b) = self.families[*s as usize];
                    FamilyCount {
                        family: s.file().trim_end_matches(".wgsl").to_string(),
                        dispatches: d,
                        flops: f,
                        bytes: b,
                    }
                })
                .chain(
                    TILED
                        .iter()
                        .zip(&self.tiled)
                        .map(|((tile, vec4, _), &(d, f, b))| {
                            // `matmul/gemm_vec4 128x64`: which tile the tiled dispatches ran with.
                            let entry = if *vec4 { "gemm_vec4" } else { "gemm" };
                            FamilyCount {
                                family: format!("matmul/{entry} {}", tile.label()),
                                dispatches: d,
                                flops: f,
                                bytes: b,
                            }
                        }),
                )
                .collect(),
        }
    }
}
