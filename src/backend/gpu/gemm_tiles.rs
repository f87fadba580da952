//! The tiled GEMM's entry points per tile shape (`GemmTile`): `gemm` / `gemm_vec4` for the
//! base 64 × 64 tile as matmul.wgsl is written, `gemm_64x32`, `gemm_vec4_128x64`, … for the
//! copies of its tiled section that shader.rs generates. Same bindings, same `Params`.

use super::shader::{kernel, GemmTile, Kernel};

const GEMM: Kernel = kernel!(Matmul, gemm, [
    A: 1 r, B: 2 r, C: 3 rw, bias: 4 r, ridx: 6 r, table: 7 r,
]);
const GEMM_VEC4: Kernel = kernel!(Matmul, gemm_vec4, [
    A4: 8 r, B4: 9 r, C4: 10 rw, bias: 4 r, ridx: 6 r, table: 7 r,
]);
const GEMM_64X32: Kernel = kernel!(Matmul, gemm_64x32, [
    A: 1 r, B: 2 r, C: 3 rw, bias: 4 r, ridx: 6 r, table: 7 r,
]);
const GEMM_VEC4_64X32: Kernel = kernel!(Matmul, gemm_vec4_64x32, [
    A4: 8 r, B4: 9 r, C4: 10 rw, bias: 4 r, ridx: 6 r, table: 7 r,
]);
const GEMM_128X64: Kernel = kernel!(Matmul, gemm_128x64, [
    A: 1 r, B: 2 r, C: 3 rw, bias: 4 r, ridx: 6 r, table: 7 r,
]);
const GEMM_VEC4_128X64: Kernel = kernel!(Matmul, gemm_vec4_128x64, [
    A4: 8 r, B4: 9 r, C4: 10 rw, bias: 4 r, ridx: 6 r, table: 7 r,
]);
const GEMM_64X128: Kernel = kernel!(Matmul, gemm_64x128, [
    A: 1 r, B: 2 r, C: 3 rw, bias: 4 r, ridx: 6 r, table: 7 r,
]);
const GEMM_VEC4_64X128: Kernel = kernel!(Matmul, gemm_vec4_64x128, [
    A4: 8 r, B4: 9 r, C4: 10 rw, bias: 4 r, ridx: 6 r, table: 7 r,
]);

/// Every tiled entry point: (tile, vec4, kernel).
pub(super) const TILED: [(GemmTile, bool, &Kernel); 8] = [
    (GemmTile::T64x64, false, &GEMM),
    (GemmTile::T64x64, true, &GEMM_VEC4),
    (GemmTile::T64x32, false, &GEMM_64X32),
    (GemmTile::T64x32, true, &GEMM_VEC4_64X32),
    (GemmTile::T128x64, false, &GEMM_128X64),
    (GemmTile::T128x64, true, &GEMM_VEC4_128X64),
    (GemmTile::T64x128, false, &GEMM_64X128),
    (GemmTile::T64x128, true, &GEMM_VEC4_64X128),
];

/// The tiled kernel of a tile shape, `gemm_vec4…` if `vec4`, else `gemm…`.
pub(super) fn tiled_kernel(tile: GemmTile, vec4: bool) -> &'static Kernel {
    TILED
        .iter()
        .find(|(t, v, _)| *t == tile && *v == vec4)
        .map(|e| e.2)
        .expect("every tile shape has both entry points")
}

/// The tile of a tiled GEMM entry point (`None`: not one), for the per-kernel counters.
pub(super) fn tile_of_entry(entry: &str) -> Option<GemmTile> {
    TILED.iter().find(|e| e.2.entry == entry).map(|e| e.0)
}
