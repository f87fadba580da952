//! Kernel choices by shape and device: which GEMM family and memory path a product takes,
//! which GroupNorm form rows take, and the knobs that force one (benchmarks, tests).
//!
//! GEMM design rule (matmul.wgsl says how each kernel works). The figure that separates the
//! families is the workgroup tile's arithmetic intensity: a TM × TN tile loads TM + TN floats
//! per k for TM·TN FMAs, 2·TM·TN / (4·(TM + TN)) FLOP per byte it reads from global memory
//! (64 × 32: 10.7, 64 × 64: 16, 128 × 64 and 64 × 128: 21.3), while the barrier-free
//! `gemm_small` reuses nothing on chip (1 FLOP per byte loaded, its reuse left to the caches).
//! A bigger tile also needs enough tiles to occupy a GPU, and more workgroup memory.
//! - K ≤ 8 (the 2-wide inputs): `gemm_small`; a 16-deep k step would be mostly padding.
//! - N ≤ 32 < M (ActorNet's 32-channel convs, rows = actors × 20): the 64 × 32 tile when
//!   N > 16 (at most half its columns padding), else `gemm_small`. M ≤ 32 < N (their weight
//!   gradients, K = rows, split along K): `gemm_small`.
//! - M, N > 32: the 128 × 64 tile when it makes at least 256 workgroups (two per compute
//!   unit of a large GPU: LaneConv-sized products over ~37k lane nodes, the header), else the
//!   64 × 64 tile.
//! - The grouped LaneConv products (row tiles from the tables, K ranges): the 64 × 128 tile
//!   when N > 64 (the tables cut rows into 64-row tiles, so the tile grows along N), else
//!   64 × 64.
//! - Each tile shape runs only if the device grants its workgroup memory (16 KiB at 64 × 64,
//!   12 KiB at 64 × 32, 24 KiB at 128 × 64 and 64 × 128) and invocations (64, 32, 128), read
//!   from the device's limits, never assumed; else the next smaller (64 × 64, then
//!   `gemm_small`). A forced tile the device does not grant runs as 64 × 64.
//! - `gemm_vec4` when both operands have a unit stride, all three buffers hold a multiple of 4
//!   floats and N % 4 = 0, else `gemm`, for every tile shape.
//! - K ≥ 2048 into fewer than 256 output tiles of 64 × 64 (dw = dyᵀ·x with K = rows): split
//!   K into chunks of a multiple of 16 so that ~1,024 workgroups share it, partials within
//!   64 MiB, reduced in split order. The split is the product's, the same for every kernel.
//!
//! Every tile shape sums each output over k ascending in one invocation, so they all give
//! bit-identical results (tests/gpu/gpu_ops/tiles.rs).

use super::shader::GemmTile;

/// The GEMM kernel choice (`GpuBackend::set_gemm_kernel`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmChoice {
    /// The shape and device decide (see the module's design rule).
    Auto,
    /// The 64×64 workgroup-tiled kernel, vec4 accesses where the shape allows.
    Tiled,
    /// The 64×64 workgroup-tiled kernel with scalar accesses only (the fallback path).
    TiledScalar,
    /// The barrier-free 4×4-per-invocation `gemm_small`.
    Small,
    /// The workgroup-tiled kernel with this tile shape (64 × 64 where the device does not
    /// grant it, or where a grouped product's 64-row table tiles rule it out), vec4 accesses
    /// where the shape allows unless `scalar`.
    Tile { tile: GemmTile, scalar: bool },
}

impl GemmChoice {
    /// The tile shape and scalar-only flag a choice forces (`None`: Auto or Small).
    pub fn forced_tile(self) -> Option<(GemmTile, bool)> {
        match self {
            GemmChoice::Tiled => Some((GemmTile::T64x64, false)),
            GemmChoice::TiledScalar => Some((GemmTile::T64x64, true)),
            GemmChoice::Tile { tile, scalar } => Some((tile, scalar)),
            GemmChoice::Auto | GemmChoice::Small => None,
        }
    }
}

/// The GroupNorm kernel choice (`GpuBackend::set_norm_kernel`). `Auto`: one thread per row
/// on software adapters for rows of up to 256 values, else a workgroup per row.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormChoice {
    Auto,
    /// One invocation per row, no workgroup memory (fast on lavapipe; its reads are strided
    /// across a warp on a hardware GPU).
    ThreadPerRow,
    /// A 64-invocation workgroup per row with a fixed tree sum (coalesced reads).
    WorkgroupPerRow,
}

/// The knobs `GpuBackend` carries for kernel choice.
#[derive(Clone, Copy, Debug)]
pub(super) struct Tuning {
    pub gemm: GemmChoice,
    pub norm: NormChoice,
    /// Grid y of the grouped GEMM's row tiles, if lower than the device's limit.
    pub grid_y_limit: Option<usize>,
    /// Queue the parameter-gradient sums and run them in one dispatch (deferred.rs).
    pub defer_reductions: bool,
}

impl Default for Tuning {
    fn default() -> Self {
        Tuning {
            gemm: GemmChoice::Auto,
            norm: NormChoice::Auto,
            grid_y_limit: None,
            defer_reductions: true,
        }
    }
}

/// The kernel a product runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum GemmKernel {
    /// The tiled kernel with this tile: `gemm_vec4…` if `vec4`, else `gemm…`.
    Tiled { tile: GemmTile, vec4: bool },
    /// `gemm_small`.
    Small,
}

/// A product's kernel and K split.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct GemmPlan {
    pub kernel: GemmKernel,
    /// K per split (a multiple of the tile's 16).
    pub kchunk: usize,
    pub splits: usize,
}

/// Whether a tile shape fits the device (its workgroup memory and invocations).
pub(super) fn tile_fits(tile: GemmTile, limits: &wgpu::Limits) -> bool {
    let inv = tile.invocations();
    limits.max_compute_workgroup_storage_size >= tile.workgroup_bytes()
        && limits.max_compute_invocations_per_workgroup >= inv
        && limits.max_compute_workgroup_size_x >= inv
}

/// The tile shape of an ordinary product under Auto (`None`: `gemm_small`).
fn auto_tile((m, n, k): (usize, usize, usize), limits: &wgpu::Limits) -> Option<GemmTile> {
    let fits = |t| tile_fits(t, limits);
    if k <= 8 {
        return None;
    }
    if n <= 32 {
        // Past the grid's rows (over 4M rows) `gemm_small`'s 2-D grid takes it.
        let rows_ok = m.div_ceil(64) <= limits.max_compute_workgroups_per_dimension as usize;
        let thin = n > 16 && m > 32 && rows_ok && fits(GemmTile::T64x32);
        return thin.then_some(GemmTile::T64x32);
    }
    if m <= 32 || !fits(GemmTile::T64x64) {
        return None;
    }
    if fits(GemmTile::T128x64) && m.div_ceil(128) * n.div_ceil(64) >= 256 {
        return Some(GemmTile::T128x64);
    }
    Some(GemmTile::T64x64)
}

/// A forced tile, or 64 × 64 where the device does not grant it.
fn granted(tile: GemmTile, limits: &wgpu::Limits) -> GemmTile {
    if tile_fits(tile, limits) {
        tile
    } else {
        GemmTile::T64x64
    }
}

/// The tile and vec4 flag of a grouped product (row tiles from the table, whose tiles are
/// 64 rows, or K ranges) of N columns under `choice`; `vec4`: the shape allows `gemm_vec4`.
pub(super) fn plan_grouped(
    choice: GemmChoice,
    n: usize,
    row_tiles: bool,
    vec4: bool,
    limits: &wgpu::Limits,
) -> (GemmTile, bool) {
    let (tile, scalar) = match choice.forced_tile() {
        Some((t, s)) => (granted(t, limits), s),
        None if n > 64 => (granted(GemmTile::T64x128, limits), false),
        None => (GemmTile::T64x64, false),
    };
    let tile = if row_tiles && tile.dims().0 != super::shader::GEMM_TM {
        GemmTile::T64x64
    } else {
        tile
    };
    (tile, vec4 && !scalar)
}

/// Whether `gemm_vec4` can serve a product: each operand has a unit stride (the vec4 runs
/// along it), each buffer holds a multiple of 4 floats (so a vec4 binding reaches every
/// element), and N % 4 = 0 (whole-vec4 epilogue stores). `aligned` asks in addition that the
/// other strides be multiples of 4, so that every load is one 16-byte access.
pub(super) fn vec4_ok(
    (sa, sb): ((usize, usize), (usize, usize)),
    (a_len, b_len, c_len): (usize, usize, usize),
    n: usize,
    aligned: bool,
) -> bool {
    // The kernel's order of tests: k-unit first (csa = 1), else m-unit; for B n-unit first.
    let a = if sa.1 == 1 {
        !aligned || sa.0.is_multiple_of(4)
    } else {
        sa.0 == 1 && (!aligned || sa.1.is_multiple_of(4))
    };
    let b = if sb.1 == 1 {
        !aligned || sb.0.is_multiple_of(4)
    } else {
        sb.0 == 1 && (!aligned || sb.1.is_multiple_of(4))
    };
    a && b
        && a_len.is_multiple_of(4)
        && b_len.is_multiple_of(4)
        && c_len.is_multiple_of(4)
        && n.is_multiple_of(4)
}

/// The plan for an ordinary (not grouped) product of (m, n, k) under `choice`.
pub(super) fn plan_gemm(
    choice: GemmChoice,
    (m, n, k): (usize, usize, usize),
    vec4: bool,
    limits: &wgpu::Limits,
) -> GemmPlan {
    let tiled = |tile, scalar: bool| GemmKernel::Tiled {
        tile,
        vec4: vec4 && !scalar,
    };
    let kernel = match choice {
        GemmChoice::Auto => {
            auto_tile((m, n, k), limits).map_or(GemmKernel::Small, |t| tiled(t, false))
        }
        GemmChoice::Small => GemmKernel::Small,
        forced => {
            let (t, scalar) = forced.forced_tile().expect("a tiled choice");
            tiled(granted(t, limits), scalar)
        }
    };
    // The split depends on the product only, counted in 64 × 64 tiles whatever the kernel:
    // every kernel then sums the same K chunks, so all give the same bits.
    let (tm, tn) = (m.div_ceil(64), n.div_ceil(64));
    let mut splits = 1;
    if k >= 2048 && tm * tn < 256 {
        // A long reduction into few tiles (dw = dyᵀ·x over all rows of a batch): split K so
        // that ~1,024 workgroups share it (a 128 × 128 dw of a 48k-row batch has 4 tiles),
        // each summing at least 256 rows, with the partials within 64 MiB.
        let cap = (64 << 20) / (m * n * 4).max(1);
        splits = 1024usize.div_ceil(tm * tn).min(k / 256).min(cap).max(1);
    }
    let kchunk = k.div_ceil(splits).div_ceil(16).max(1) * 16;
    GemmPlan {
        kernel,
        kchunk,
        splits: k.div_ceil(kchunk).max(1),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn families_and_splits() {
        let l = wgpu::Limits::default();
        let t = |tile, vec4| GemmKernel::Tiled { tile, vec4 };
        let p = plan_gemm(GemmChoice::Auto, (4000, 128, 128), true, &l);
        assert_eq!((p.kernel, p.splits), (t(GemmTile::T64x64, true), 1));
        let p = plan_gemm(GemmChoice::Auto, (4000, 2, 128), true, &l);
        assert_eq!(p.kernel, GemmKernel::Small);
        let p = plan_gemm(GemmChoice::Auto, (4000, 128, 2), false, &l);
        assert_eq!(p.kernel, GemmKernel::Small);
        let p = plan_gemm(GemmChoice::Auto, (4000, 61, 130), false, &l);
        assert_eq!(p.kernel, t(GemmTile::T64x64, false));
        // N ≤ 32 below many rows: 64 × 32 (12 KiB fits the WebGPU defaults).
        let p = plan_gemm(GemmChoice::Auto, (11_000, 32, 96), true, &l);
        assert_eq!(p.kernel, t(GemmTile::T64x32, true));
        let p = plan_gemm(GemmChoice::Auto, (11_000, 16, 96), true, &l);
        assert_eq!(p.kernel, GemmKernel::Small);
        // Large M × N: 128 × 64 only where the device grants 24 KiB and 128 invocations.
        let big = wgpu::Limits {
            max_compute_workgroup_storage_size: 32 << 10,
            max_compute_invocations_per_workgroup: 256,
            max_compute_workgroup_size_x: 256,
            ..l.clone()
        };
        let p = plan_gemm(GemmChoice::Auto, (37_000, 128, 128), true, &big);
        assert_eq!(p.kernel, t(GemmTile::T128x64, true));
        let p = plan_gemm(GemmChoice::Auto, (37_000, 128, 128), true, &l);
        assert_eq!(p.kernel, t(GemmTile::T64x64, true));
        let p = plan_gemm(GemmChoice::Auto, (4000, 128, 128), true, &big);
        assert_eq!(p.kernel, t(GemmTile::T64x64, true));
        let forced = GemmChoice::Tile {
            tile: GemmTile::T128x64,
            scalar: true,
        };
        let p = plan_gemm(forced, (100, 100, 100), true, &big);
        assert_eq!(p.kernel, t(GemmTile::T128x64, false));
        let p = plan_gemm(forced, (100, 100, 100), true, &l);
        assert_eq!(p.kernel, t(GemmTile::T64x64, false));
        // Grouped products: 64 × 128 along N; row tiles keep 64 rows.
        assert_eq!(
            plan_grouped(GemmChoice::Auto, 128, true, true, &big),
            (GemmTile::T64x128, true)
        );
        assert_eq!(
            plan_grouped(GemmChoice::Auto, 128, true, true, &l),
            (GemmTile::T64x64, true)
        );
        let forced = GemmChoice::Tile {
            tile: GemmTile::T128x64,
            scalar: false,
        };
        assert_eq!(
            plan_grouped(forced, 128, true, true, &big),
            (GemmTile::T64x64, true)
        );
        assert_eq!(
            plan_grouped(forced, 128, false, true, &big),
            (GemmTile::T128x64, true)
        );
        let p = plan_gemm(GemmChoice::Auto, (128, 128, 48_000), true, &l);
        assert!(p.splits > 1 && p.kchunk.is_multiple_of(16) && p.kchunk * p.splits >= 48_000);
        assert!(p.kchunk * (p.splits - 1) < 48_000);
        let tiny = wgpu::Limits {
            max_compute_workgroup_storage_size: 8192,
            ..l
        };
        let p = plan_gemm(GemmChoice::Auto, (4000, 128, 128), true, &tiny);
        assert_eq!(p.kernel, GemmKernel::Small);
        let p = plan_gemm(GemmChoice::Auto, (4000, 32, 128), true, &tiny);
        assert_eq!(p.kernel, GemmKernel::Small);
    }

    #[test]
    fn vec4_needs_unit_strides_and_whole_vec4s() {
        let lens = (64, 64, 64);
        // y = x·wᵀ, dx = dy·w, dw = dyᵀ·x with 128 channels.
        assert!(vec4_ok(((128, 1), (1, 128)), lens, 128, true));
        assert!(vec4_ok(((128, 1), (128, 1)), lens, 128, true));
        assert!(vec4_ok(((1, 128), (128, 1)), lens, 128, true));
        // 130 inputs: not aligned, still correct through the component path.
        assert!(!vec4_ok(((130, 1), (1, 130)), lens, 128, true));
        assert!(vec4_ok(((130, 1), (1, 130)), lens, 128, false));
        // No unit stride, N % 4, a buffer of 4k + 2 floats.
        assert!(!vec4_ok(((8, 4), (1, 8)), lens, 128, false));
        assert!(!vec4_ok(((128, 1), (1, 128)), lens, 61, false));
        assert!(!vec4_ok(((128, 1), (1, 128)), (66, 64, 64), 128, false));
    }
}
