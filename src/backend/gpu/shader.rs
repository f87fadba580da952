//! The WGSL sources, the prelude they share, and the typed description of every kernel's
//! interface: its `Params` uniform (a `#[repr(C)]` struct, field for field) and the storage
//! bindings its entry point uses, in the order its launcher passes buffers.
//!
//! Design rule: a number that both Rust and WGSL depend on (workgroup sizes, GEMM tiles, GEMM
//! flag bits) is a Rust constant here, and the prelude emits it as a WGSL `const` at shader
//! load, so the two cannot drift. `tests/gpu/gpu_shaders.rs` reflects every module with naga and
//! checks the `Params` structs and binding specs below against the WGSL.

use std::sync::OnceLock;

/// The shader files, one per op family.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
pub enum Shader {
    Matmul,
    Conv1d,
    Norm,
    Elementwise,
    Laneconv,
    Loss,
    Adam,
}

/// Invocations per workgroup of the element-wise kernels (and the flat grid of `gidx`).
pub const WG: u32 = 256;
/// Invocations per workgroup of the per-row / per-column kernels (GroupNorm rows, column sums).
pub const WG_ROW: u32 = 64;
/// The tiled GEMM's output tile (rows × columns) and K step. The kernel's 8×8 threads with an
/// 8×8 register block each are written for exactly these sizes.
pub const GEMM_TM: u32 = 64;
pub const GEMM_TN: u32 = 64;
pub const GEMM_TK: u32 = 16;
/// `flags` bits of the GEMM kernels (matmul.wgsl `Params.flags`).
pub const GEMM_BIAS: u32 = 1;
pub const GEMM_ACCUMULATE: u32 = 2;
/// Write split-K partials [split, M, N] instead of C.
pub const GEMM_PARTIALS: u32 = 4;
/// Grouped modes of the tiled kernel: row tiles from the table, A's rows through `ridx`, K
/// ranges from the table with B's rows through `ridx`.
pub const GEMM_ROW_TILES: u32 = 8;
pub const GEMM_A_ROWS: u32 = 16;
pub const GEMM_K_RANGES: u32 = 32;
/// Epilogue of the GEMM kernels: a fused ReLU, or the mask of a fused ReLU's backward (the
/// output zeroed where the [M, N] mask bound at `bias` is ≤ 0).
pub const GEMM_RELU: u32 = 64;
pub const GEMM_RELU_MASK: u32 = 128;

/// The constants the prelude declares, under the same names in WGSL.
pub const SHARED_CONSTS: &[(&str, u32)] = &[
    ("WG", WG),
    ("WG_ROW", WG_ROW),
    ("GEMM_TM", GEMM_TM),
    ("GEMM_TN", GEMM_TN),
    ("GEMM_TK", GEMM_TK),
    ("GEMM_BIAS", GEMM_BIAS),
    ("GEMM_ACCUMULATE", GEMM_ACCUMULATE),
    ("GEMM_PARTIALS", GEMM_PARTIALS),
    ("GEMM_ROW_TILES", GEMM_ROW_TILES),
    ("GEMM_A_ROWS", GEMM_A_ROWS),
    ("GEMM_K_RANGES", GEMM_K_RANGES),
    ("GEMM_RELU", GEMM_RELU),
    ("GEMM_RELU_MASK", GEMM_RELU_MASK),
];

/// The WGSL put before every shader: the shared constants and the flat-index helper.
pub fn prelude() -> String {
    let mut s = String::from("// Prelude (generated from src/backend/gpu/shader.rs).\n");
    for (name, v) in SHARED_CONSTS {
        s.push_str(&format!("const {name}: u32 = {v}u;\n"));
    }
    // Launches past the per-dimension workgroup limit use a 2-D grid (see `GpuBackend::grid1`).
    s.push_str(
        "fn gidx(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {\n    \
         return (wid.y * nwg.x + wid.x) * WG + lid;\n}\n\n",
    );
    s
}

impl Shader {
    pub const ALL: [Shader; 7] = [
        Shader::Matmul,
        Shader::Conv1d,
        Shader::Norm,
        Shader::Elementwise,
        Shader::Laneconv,
        Shader::Loss,
        Shader::Adam,
    ];
    pub fn file(self) -> &'static str {
        match self {
            Shader::Matmul => "matmul.wgsl",
            Shader::Conv1d => "conv1d.wgsl",
            Shader::Norm => "norm.wgsl",
            Shader::Elementwise => "elementwise.wgsl",
            Shader::Laneconv => "laneconv.wgsl",
            Shader::Loss => "loss.wgsl",
            Shader::Adam => "adam.wgsl",
        }
    }

    /// The file as written in shaders/, without the prelude.
    pub fn body(self) -> &'static str {
        macro_rules! src {
            ($f:literal) => {
                include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/", $f))
            };
        }
        match self {
            Shader::Matmul => src!("matmul.wgsl"),
            Shader::Conv1d => src!("conv1d.wgsl"),
            Shader::Norm => src!("norm.wgsl"),
            Shader::Elementwise => src!("elementwise.wgsl"),
            Shader::Laneconv => src!("laneconv.wgsl"),
            Shader::Loss => src!("loss.wgsl"),
            Shader::Adam => src!("adam.wgsl"),
        }
    }

    /// The source the device compiles (and the tests validate): the prelude, then the file.
    pub fn source(self) -> &'static str {
        static SRC: OnceLock<Vec<String>> = OnceLock::new();
        let all = SRC.get_or_init(|| {
            let pre = prelude();
            Shader::ALL
                .iter()
                .map(|s| format!("{pre}{}", s.body()))
                .collect()
        });
        &all[self as usize]
    }
}

/// One storage binding of an entry point: the WGSL variable, its `@binding` and its access.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Slot {
    pub name: &'static str,
    pub binding: u32,
    pub read_only: bool,
}

/// An entry point and every storage binding it uses (binding 0 is always the `Params`
/// uniform), in the order its launcher passes the buffers.
#[derive(Debug)]
pub struct Kernel {
    pub shader: Shader,
    pub entry: &'static str,
    pub slots: &'static [Slot],
}

/// The Rust side of a shader's `Params` struct: its size and (name, byte offset, type) per
/// field.
#[derive(Debug)]
pub struct ParamsLayout {
    pub shader: Shader,
    pub size: usize,
    pub fields: &'static [(&'static str, usize, &'static str)],
}

/// A `Params` uniform: uploaded as its bytes, for the kernels of `LAYOUT.shader`.
pub trait Params: bytemuck::Pod {
    const LAYOUT: ParamsLayout;
}

/// `kernel!(Matmul, gemm, [A: 1 r, C: 3 rw])`: the `Kernel` of an entry point with its storage
/// bindings (`r`: read-only, `rw`: read-write), in launch order.
macro_rules! kernel {
    ($shader:ident, $entry:ident, [$($name:ident : $b:literal $acc:ident),* $(,)?]) => {
        $crate::backend::gpu::shader::Kernel {
            shader: $crate::backend::gpu::shader::Shader::$shader,
            entry: stringify!($entry),
            slots: &[$($crate::backend::gpu::shader::Slot {
                name: stringify!($name),
                binding: $b,
                read_only: kernel!(@ro $acc),
            }),*],
        }
    };
    (@ro r) => { true };
    (@ro rw) => { false };
}

/// `params!(MatmulParams for Matmul { m: u32, … })`: a shader's `Params` as a Pod struct with
/// its layout (all fields are 4-byte scalars, so there is no implicit padding).
macro_rules! params {
    ($(#[$m:meta])* $name:ident for $shader:ident { $($(#[$fm:meta])* $f:ident : $t:ident),* $(,)? }) => {
        $(#[$m])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
        pub(crate) struct $name {
            $($(#[$fm])* pub $f: $t),*
        }
        impl $crate::backend::gpu::shader::Params for $name {
            const LAYOUT: $crate::backend::gpu::shader::ParamsLayout =
                $crate::backend::gpu::shader::ParamsLayout {
                    shader: $crate::backend::gpu::shader::Shader::$shader,
                    size: std::mem::size_of::<$name>(),
                    fields: &[$((stringify!($f), std::mem::offset_of!($name, $f), stringify!($t))),*],
                };
        }
    };
}

pub(crate) use {kernel, params};
