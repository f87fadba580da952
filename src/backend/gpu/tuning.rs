//! Kernel choices by shape and device: which GEMM family and memory path a product takes,
//! which GroupNorm form rows take, and the knobs that force one (benchmarks, tests).
//!
//! GEMM design rule (matmul.wgsl says how each kernel works):
//! - min(M, N) ≤ 32 (thin outputs, their weight gradients) or K ≤ 8 (the 2-wide inputs):
//!   `gemm_small`, a 4 × 4 register block per invocation, no workgroup memory or barriers; a
//!   64 × 64 × 16 tile would mostly compute padding there.
//! - Otherwise the 64 × 64 × 16 workgroup tile (`gemm_vec4` when both operands have a unit
//!   stride, all three buffers hold a multiple of 4 floats and N % 4 = 0, else `gemm`), if
//!   the device grants its 16 KiB of workgroup memory and 64 invocations (read from the
//!   device's limits, never assumed); else `gemm_small`.
//! - K ≥ 2048 into fewer than 256 output tiles (dw = dyᵀ·x with K = rows): split K into
//!   chunks of a multiple of 16 so that ~1,024 workgroups share it, partials within 64 MiB,
//!   reduced in split order.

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

/// Workgroup memory of the tiled GEMM: two k-major 16 × 64 tiles per operand.
pub(super) const TILED_WG_BYTES: u32 = 2 * 2 * 16 * 64 * 4;
/// Invocations per workgroup of the tiled GEMM.
pub(super) const TILED_INVOCATIONS: u32 = 64;

/// The kernel a product runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum GemmKernel {
    /// `gemm_vec4`.
    TiledVec4,
    /// `gemm`.
    TiledScalar,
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

/// Whether the tiled kernel fits the device (its workgroup memory and invocations).
pub(super) fn tiled_fits(limits: &wgpu::Limits) -> bool {
    limits.max_compute_workgroup_storage_size >= TILED_WG_BYTES
        && limits.max_compute_invocations_per_workgroup >= TILED_INVOCATIONS
        && limits.max_compute_workgroup_size_x >= TILED_INVOCATIONS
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
    let fits = tiled_fits(limits);
    let kernel = match choice {
        GemmChoice::Auto if m.min(n) <= 32 || k <= 8 || !fits => GemmKernel::Small,
        GemmChoice::Small => GemmKernel::Small,
        GemmChoice::TiledScalar => GemmKernel::TiledScalar,
        GemmChoice::Auto | GemmChoice::Tiled if vec4 => GemmKernel::TiledVec4,
        GemmChoice::Auto | GemmChoice::Tiled => GemmKernel::TiledScalar,
    };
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
        let p = plan_gemm(GemmChoice::Auto, (4000, 128, 128), true, &l);
        assert_eq!((p.kernel, p.splits), (GemmKernel::TiledVec4, 1));
        let p = plan_gemm(GemmChoice::Auto, (4000, 2, 128), true, &l);
        assert_eq!(p.kernel, GemmKernel::Small);
        let p = plan_gemm(GemmChoice::Auto, (4000, 128, 2), false, &l);
        assert_eq!(p.kernel, GemmKernel::Small);
        let p = plan_gemm(GemmChoice::Auto, (4000, 61, 130), false, &l);
        assert_eq!(p.kernel, GemmKernel::TiledScalar);
        let p = plan_gemm(GemmChoice::Auto, (128, 128, 48_000), true, &l);
        assert!(p.splits > 1 && p.kchunk.is_multiple_of(16) && p.kchunk * p.splits >= 48_000);
        assert!(p.kchunk * (p.splits - 1) < 48_000);
        let tiny = wgpu::Limits {
            max_compute_workgroup_storage_size: 8192,
            ..l
        };
        let p = plan_gemm(GemmChoice::Auto, (4000, 128, 128), true, &tiny);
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
