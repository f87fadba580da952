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
/// The tiled GEMM's base output tile (rows × columns) and K step: the shape matmul.wgsl's tiled
/// section is written for (entry points `gemm`, `gemm_vec4`), and the row tiles of the grouped
/// LaneConv tables. The other tile shapes (`GemmTile`) are copies of that section.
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

/// The tile shapes of the tiled GEMM, each a copy of matmul.wgsl's tiled section with its own
/// GEMM_TM × GEMM_TN (8 × 8 outputs per invocation, k steps of GEMM_TK): one module holds them
/// all, one pipeline per entry point, built when first launched.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum GemmTile {
    /// 64 × 64, 64 invocations, 16 KiB of workgroup memory (the file as written).
    T64x64,
    /// 64 × 32, 32 invocations, 12 KiB: N ≤ 32 below many rows.
    T64x32,
    /// 128 × 64, 128 invocations, 24 KiB: large M × N.
    T128x64,
    /// 64 × 128, 128 invocations, 24 KiB: the grouped LaneConv products (64-row table tiles).
    T64x128,
}

impl GemmTile {
    pub const ALL: [GemmTile; 4] = [
        GemmTile::T64x64,
        GemmTile::T64x32,
        GemmTile::T128x64,
        GemmTile::T64x128,
    ];
    /// Rows × columns of the output tile.
    pub const fn dims(self) -> (u32, u32) {
        match self {
            GemmTile::T64x64 => (64, 64),
            GemmTile::T64x32 => (64, 32),
            GemmTile::T128x64 => (128, 64),
            GemmTile::T64x128 => (64, 128),
        }
    }
    /// `64x32` and so on.
    pub fn label(self) -> String {
        let (m, n) = self.dims();
        format!("{m}x{n}")
    }
    /// Invocations per workgroup: one per 8 × 8 outputs.
    pub const fn invocations(self) -> u32 {
        let (m, n) = self.dims();
        (m / 8) * (n / 8)
    }
    /// Workgroup memory: two k-major GEMM_TK-deep tile buffers per operand.
    pub const fn workgroup_bytes(self) -> u32 {
        let (m, n) = self.dims();
        2 * GEMM_TK * (m + n) * 4
    }
    /// The suffix of this tile's copy of the tiled section (`gemm_vec4_128x64`); none for
    /// the base tile.
    fn suffix(self) -> String {
        if self == GemmTile::T64x64 {
            String::new()
        } else {
            format!("_{}", self.label())
        }
    }
}

/// Names a WGSL text declares at module scope: the identifiers after `fn`, `const`, `struct`
/// and `var<workgroup>`.
fn declared(src: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut prev = String::new();
    for id in idents(src) {
        if matches!(prev.as_str(), "fn" | "const" | "struct" | "workgroup") {
            out.push(id.clone());
        }
        prev = id;
    }
    out
}

/// The identifiers of a WGSL text, in order.
fn idents(src: &str) -> Vec<String> {
    let mut v = Vec::new();
    let mut cur = String::new();
    for c in src.chars() {
        if c.is_ascii_alphanumeric() || c == '_' {
            cur.push(c);
        } else if !cur.is_empty() {
            if !cur.as_bytes()[0].is_ascii_digit() {
                v.push(cur.clone());
            }
            cur.clear();
        }
    }
    v
}

/// `src` with whole identifiers renamed by `map` (name → new name).
fn rename(src: &str, map: &[(String, String)]) -> String {
    let mut out = String::with_capacity(src.len() + 1024);
    let mut cur = String::new();
    let flush = |cur: &mut String, out: &mut String| {
        let new = map.iter().find(|(a, _)| a == cur).map(|(_, b)| b.as_str());
        out.push_str(new.unwrap_or(cur));
        cur.clear();
    };
    for c in src.chars() {
        if c.is_ascii_alphanumeric() || c == '_' {
            cur.push(c);
        } else {
            flush(&mut cur, &mut out);
            out.push(c);
        }
    }
    flush(&mut cur, &mut out);
    out
}

/// The tiled section of matmul.wgsl (between its TILED markers), copied per tile shape other
/// than the base: its declarations suffixed, GEMM_TM and GEMM_TN its own constants.
fn tile_copies(body: &str) -> String {
    let begin = body
        .find("// TILED BEGIN")
        .expect("matmul.wgsl: TILED BEGIN marker");
    let end = body
        .find("// TILED END")
        .expect("matmul.wgsl: TILED END marker");
    let section = &body[begin..end];
    let names = declared(section);
    let mut s = String::new();
    for tile in GemmTile::ALL.into_iter().skip(1) {
        let sfx = tile.suffix();
        let (m, n) = tile.dims();
        let mut map: Vec<(String, String)> = names
            .iter()
            .map(|d| (d.clone(), format!("{d}{sfx}")))
            .collect();
        map.push(("GEMM_TM".into(), format!("GEMM_TM{sfx}")));
        map.push(("GEMM_TN".into(), format!("GEMM_TN{sfx}")));
        s.push_str(&format!(
            "// The tiled section for the {m} × {n} tile (generated from matmul.wgsl).\n\
             const GEMM_TM{sfx}: u32 = {m}u;\nconst GEMM_TN{sfx}: u32 = {n}u;\n"
        ));
        s.push_str(&rename(section, &map));
        s.push('\n');
    }
    s
}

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

    /// The source the device compiles (and the tests validate): the prelude, then (for
    /// matmul.wgsl) the tiled section's copies per tile shape, then the file.
    pub fn source(self) -> &'static str {
        static SRC: OnceLock<Vec<String>> = OnceLock::new();
        let all = SRC.get_or_init(|| {
            let pre = prelude();
            Shader::ALL
                .iter()
                .map(|s| match s {
                    Shader::Matmul => format!("{pre}{}{}", tile_copies(s.body()), s.body()),
                    _ => format!("{pre}{}", s.body()),
                })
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
