// Matrix products for linear_forward / linear_backward, the conv1d im2col products and the
// LaneConv products: C[M, N] (+)= A·B (+ bias[N]) (then ReLU, or a ReLU mask) with arbitrary
// strides, A(m, k) = A[aoff + m·rsa + k·csa], B(k, n) = B[boff + k·rsb + n·csb], C(m, n) at
// C[coff + m·ldc + n]. One kernel serves y = x·wᵀ, dx = dy·w and dw = dyᵀ·x by strides, and
// the offsets let it read or write a column block of a matrix in place.
//
// Design rule, per shape family (the launcher in matmul.rs / tuning.rs picks):
// - M and N both > 32 (linear layers, LaneConv's products, im2col, the header), and N in
//   17 ..= 32 below many rows (ActorNet's 32-channel convs): the workgroup-tiled kernel, a
//   GEMM_TM × GEMM_TN output tile over k steps of GEMM_TK = 16, 8 × 8 outputs per
//   invocation, so (GEMM_TM / 8)·(GEMM_TN / 8) invocations. The tile shape is a compile-time
//   constant of the section between the TILED markers below: the file as written is the
//   64 × 64 tile (64 invocations, entry points `gemm`, `gemm_vec4`), and shader.rs adds a
//   copy of that section per other tile shape, its names suffixed (`gemm_vec4_128x64`,
//   `mma_64x32`, …) and its GEMM_TM / GEMM_TN its own. Per k step an invocation reads 4 vec4
//   of workgroup memory for 64 FMAs, whatever the tile.
//   Operand tiles are stored k-major (As[k][m], Bs[k][n], GEMM_TM / 4 or GEMM_TN / 4 vec4 per
//   k row) whatever the operand's layout: an operand whose k is the unit stride is loaded as
//   blocks of 4 rows × 4 k per invocation and transposed in registers, one whose m (or n) is
//   the unit stride as vec4 along it; both store whole vec4 to consecutive addresses across
//   invocations (no bank conflicts). An invocation reads rows ty·4 .. +4 and GEMM_TM/2 +
//   ty·4 .. +4 (columns likewise), so a 128-bit load phase reads consecutive vec4 (or one
//   broadcast). Two tile buffers: the next k step's tile is loaded into registers before this
//   step's FMAs and stored to the other buffer after them, one barrier per k step.
//   `gemm_vec4` loads and stores through vec4 bindings (16-byte global accesses, vec4
//   epilogue) where the shape allows (unit-stride dimension and the other stride multiples of
//   4, N % 4 = 0); `gemm` is the same kernel with scalar accesses for the rest.
// - min(M, N) ≤ 32 otherwise (thin outputs) or K ≤ 8 (2-wide inputs): `gemm_small`, a 4 × 4
//   register block per invocation straight from global memory, no workgroup memory and no
//   barriers.
// - Long K into few tiles (dw = dyᵀ·x, K = rows): split K into fixed chunks, partials
//   [split, M, N], then `gemm_reduce` adds them in split order.
//
// Summation order (deterministic, bit-identical repeats, the same for every tile shape):
// every output element (or split partial) is accumulated by one invocation over k in
// ascending order, acc = acc + a·b, from zero; split-K partials are then added in split
// order, and accumulate (C + Σ) and bias ((C + Σ) + b) come last. No atomics anywhere.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    rsa: u32,
    csa: u32,
    rsb: u32,
    csb: u32,
    // GEMM_BIAS: add bias, GEMM_ACCUMULATE: accumulate into C, GEMM_PARTIALS: write split
    // partial [split, M, N]. The tiled kernels only, the grouped products of the
    // sender-compacted LaneConv (see laneconv.wgsl):
    // GEMM_ROW_TILES: row tiles from `table` (per tile: first row, end row of its block, and
    //        the element offset of the block's B; `splits` = the number of tiles), instead of
    //        GEMM_TM·y and M;
    // GEMM_A_ROWS: A's rows through `ridx` (A(m, k) = A[ridx[m]·rsa + k·csa]);
    // GEMM_K_RANGES: K ranges from `table` (per z: begin, end) instead of split z of
    //        `kchunk`, and B's rows through `ridx` (B(k, n) = B[ridx[k]·rsb + n·csb]).
    // Epilogue (last, after accumulate and bias): GEMM_RELU: out = max(out, 0), a fused ReLU;
    // GEMM_RELU_MASK: out = 0 where mask(m, n) ≤ 0, with the mask [M, N] bound at `bias`
    //        (the fused ReLU's backward: the dx of a product whose input is a ReLU's output).
    flags: u32,
    kchunk: u32,
    splits: u32,
    // Element offsets of A, B and C in their bindings and C's row stride (n for a whole C):
    // a product on a column block of a matrix (the Att's 384-wide weight, the header's
    // offsets) reads or writes it in place. Split-K partials are always whole [split, M, N].
    aoff: u32,
    boff: u32,
    coff: u32,
    ldc: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> A: array<f32>;
@group(0) @binding(2) var<storage, read> B: array<f32>;
@group(0) @binding(3) var<storage, read_write> C: array<f32>;
// The bias [N], or with GEMM_RELU_MASK the mask [M, N] (never both).
@group(0) @binding(4) var<storage, read> bias: array<f32>;
@group(0) @binding(5) var<storage, read> part: array<f32>;
@group(0) @binding(6) var<storage, read> ridx: array<u32>;
@group(0) @binding(7) var<storage, read> table: array<u32>;
// The same operands as vec4 (`gemm_vec4`; each buffer a multiple of 4 floats).
@group(0) @binding(8) var<storage, read> A4: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read> B4: array<vec4<f32>>;
@group(0) @binding(10) var<storage, read_write> C4: array<vec4<f32>>;

// One workgroup's output tile and K range.
struct Tile {
    m0: u32,
    mend: u32,
    n0: u32,
    kbeg: u32,
    kend: u32,
    boff: u32,
    split: u32,
    live: bool,
}

// Operand rows after the optional indirection.
fn a_row(m: u32) -> u32 {
    if (P.flags & GEMM_A_ROWS) != 0u {
        return ridx[m];
    }
    return m;
}

fn b_row(k: u32) -> u32 {
    if (P.flags & GEMM_K_RANGES) != 0u {
        return ridx[k];
    }
    return k;
}


// Scalar element loads (zero outside the tile's rows/columns and K range).
fn a_at(t: Tile, m: u32, k: u32) -> f32 {
    if m >= t.mend || k >= t.kend {
        return 0.0;
    }
    return A[P.aoff + a_row(m) * P.rsa + k * P.csa];
}

fn b_at(t: Tile, k: u32, n: u32) -> f32 {
    if n >= P.n || k >= t.kend {
        return 0.0;
    }
    return B[t.boff + b_row(k) * P.rsb + n * P.csb];
}

// vec4 loads (`gemm_vec4`): 4 consecutive elements i .. + 4 of a vec4-bound operand, the
// components where `ok` is false zeroed. `ok.x` holds (callers return zero otherwise), so when
// i is 4-aligned the vec4 holding element i lies inside the buffer: one 16-byte load. An
// unaligned i (a table-driven offset) reads the components one by one.
fn a4_read(i: u32, ok: vec4<bool>) -> vec4<f32> {
    if i % 4u == 0u {
        return select(vec4<f32>(0.0), A4[i / 4u], ok);
    }
    var v = vec4<f32>(0.0);
    for (var j = 0u; j < 4u; j++) {
        if ok[j] {
            v[j] = A4[(i + j) / 4u][(i + j) % 4u];
        }
    }
    return v;
}

fn b4_read(i: u32, ok: vec4<bool>) -> vec4<f32> {
    if i % 4u == 0u {
        return select(vec4<f32>(0.0), B4[i / 4u], ok);
    }
    var v = vec4<f32>(0.0);
    for (var j = 0u; j < 4u; j++) {
        if ok[j] {
            v[j] = B4[(i + j) / 4u][(i + j) % 4u];
        }
    }
    return v;
}

fn in4(first: u32, end: u32) -> vec4<bool> {
    return vec4<u32>(first, first + 1u, first + 2u, first + 3u) < vec4<u32>(end);
}

// A(m, k .. + 4), k the unit stride (csa = 1).
fn a4_k(t: Tile, m: u32, k: u32) -> vec4<f32> {
    if m >= t.mend || k >= t.kend {
        return vec4<f32>(0.0);
    }
    return a4_read(P.aoff + a_row(m) * P.rsa + k, in4(k, t.kend));
}

// A(m .. + 4, k), m the unit stride (rsa = 1); rows through `ridx` are not consecutive.
fn a4_m(t: Tile, m: u32, k: u32) -> vec4<f32> {
    if m >= t.mend || k >= t.kend {
        return vec4<f32>(0.0);
    }
    if (P.flags & GEMM_A_ROWS) != 0u {
        return vec4<f32>(a_at4(t, m, k), a_at4(t, m + 1u, k), a_at4(t, m + 2u, k), a_at4(t, m + 3u, k));
    }
    return a4_read(P.aoff + m + k * P.csa, in4(m, t.mend));
}

fn a_at4(t: Tile, m: u32, k: u32) -> f32 {
    if m >= t.mend {
        return 0.0;
    }
    let i = P.aoff + a_row(m) * P.rsa + k * P.csa;
    return A4[i / 4u][i % 4u];
}

// B(k, n .. + 4), n the unit stride (csb = 1).
fn b4_n(t: Tile, k: u32, n: u32) -> vec4<f32> {
    if n >= P.n || k >= t.kend {
        return vec4<f32>(0.0);
    }
    return b4_read(t.boff + b_row(k) * P.rsb + n, in4(n, P.n));
}

// B(k .. + 4, n), k the unit stride (rsb = 1); rows through `ridx` are not consecutive.
fn b4_k(t: Tile, k: u32, n: u32) -> vec4<f32> {
    if n >= P.n || k >= t.kend {
        return vec4<f32>(0.0);
    }
    if (P.flags & GEMM_K_RANGES) != 0u {
        return vec4<f32>(b_at4(t, k, n), b_at4(t, k + 1u, n), b_at4(t, k + 2u, n), b_at4(t, k + 3u, n));
    }
    return b4_read(t.boff + k + n * P.csb, in4(k, t.kend));
}

fn b_at4(t: Tile, k: u32, n: u32) -> f32 {
    if k >= t.kend {
        return 0.0;
    }
    let i = t.boff + b_row(k) * P.rsb + n * P.csb;
    return B4[i / 4u][i % 4u];
}

// The epilogue's last steps on output (gm, gn): the fused ReLU or the ReLU mask.
fn act(gm: u32, gn: u32, o: f32) -> f32 {
    if (P.flags & GEMM_RELU) != 0u {
        return max(o, 0.0);
    }
    if (P.flags & GEMM_RELU_MASK) != 0u {
        return select(0.0, o, bias[gm * P.n + gn] > 0.0);
    }
    return o;
}

// Epilogue for output (gm, gn) of split `split`: a split-K partial (GEMM_PARTIALS), or
// C (+)= v (+ bias), then the ReLU or its mask.
fn store(gm: u32, gn: u32, split: u32, v: f32) {
    if (P.flags & GEMM_PARTIALS) != 0u {
        C[(split * P.m + gm) * P.n + gn] = v;
        return;
    }
    let i = P.coff + gm * P.ldc + gn;
    var o = v;
    if (P.flags & GEMM_ACCUMULATE) != 0u {
        o = C[i] + o;
    }
    if (P.flags & GEMM_BIAS) != 0u {
        o = o + bias[gn];
    }
    C[i] = act(gm, gn, o);
}

// The same for 4 consecutive outputs gn .. + 4 (N % 4 = 0, gn % 4 = 0, and coff and ldc
// multiples of 4), one vec4 store.
fn store4(gm: u32, gn: u32, split: u32, v: vec4<f32>) {
    if (P.flags & GEMM_PARTIALS) != 0u {
        C4[((split * P.m + gm) * P.n + gn) / 4u] = v;
        return;
    }
    let i = (P.coff + gm * P.ldc + gn) / 4u;
    var o = v;
    if (P.flags & GEMM_ACCUMULATE) != 0u {
        o = C4[i] + o;
    }
    if (P.flags & GEMM_BIAS) != 0u {
        o = o + vec4<f32>(bias[gn], bias[gn + 1u], bias[gn + 2u], bias[gn + 3u]);
    }
    C4[i] = vec4<f32>(act(gm, gn, o.x), act(gm, gn + 1u, o.y), act(gm, gn + 2u, o.z), act(gm, gn + 3u, o.w));
}

// TILED BEGIN: the tile-shaped part, written for GEMM_TM × GEMM_TN (the prelude's 64 × 64);
// shader.rs copies it per tile shape, renaming what it declares (see the file's header).

// Invocations (one per 8 × 8 outputs), along n, and vec4s per k row of each operand tile.
const NT: u32 = (GEMM_TM / 8u) * (GEMM_TN / 8u);
const TX: u32 = GEMM_TN / 8u;
const KVA: u32 = GEMM_TM / 4u;
const KVB: u32 = GEMM_TN / 4u;
// Two k-major tile buffers per operand: 2 × 16 × (GEMM_TM + GEMM_TN) floats (16 KiB at
// 64 × 64, 12 KiB at 64 × 32, 24 KiB at 128 × 64).
var<workgroup> As: array<vec4<f32>, 2u * GEMM_TK * KVA>;
var<workgroup> Bs: array<vec4<f32>, 2u * GEMM_TK * KVB>;
// Register vec4 per operand and k step: R rows × 16 k are R blocks of 4 rows × 4 k, so
// ceil(R / NT) blocks per invocation (4 vec4 each) with k the unit stride, 4·R / NT vec4
// otherwise (never more).
const RA: u32 = 4u * ((GEMM_TM + NT - 1u) / NT);
const RB: u32 = 4u * ((GEMM_TN + NT - 1u) / NT);

// The register tile an invocation loads per k step. With k the unit stride, block
// b = t + NT·i (b < R) holds rows 4·(b % (R / 4)) + j (j < 4) at k = 4·(b / (R / 4)) .. + 4
// in vec4 4·i + j; otherwise vec4 j holds rows 4·(e % (R / 4)) .. + 4 at k = e / (R / 4),
// e = t + NT·j (e < 4·R).
struct Regs {
    a: array<vec4<f32>, RA>,
    b: array<vec4<f32>, RB>,
}

fn tile_of(wid: vec3<u32>, nwg: vec3<u32>) -> Tile {
    var t = Tile(wid.y * GEMM_TM, P.m, wid.x * GEMM_TN, wid.z * P.kchunk, 0u, P.boff, wid.z, true);
    t.kend = min(P.k, t.kbeg + P.kchunk);
    if (P.flags & GEMM_ROW_TILES) != 0u {
        // Row tile number wid.z·(grid y) + wid.y (more tiles than the grid limit use grid z),
        // all of K. The table's tiles are at most GEMM_TM rows (the launcher's check).
        let i = wid.z * nwg.y + wid.y;
        if i >= P.splits {
            t.live = false;
            return t;
        }
        t.m0 = table[3u * i];
        t.mend = table[3u * i + 1u];
        t.boff = P.boff + table[3u * i + 2u];
        t.kbeg = 0u;
        t.kend = P.k;
        t.split = 0u;
    }
    if (P.flags & GEMM_K_RANGES) != 0u {
        t.kbeg = table[2u * wid.z];
        t.kend = table[2u * wid.z + 1u];
    }
    return t;
}

fn fetch_scalar(t: Tile, k0: u32, lid: u32) -> Regs {
    var r: Regs;
    for (var i = 0u; i < RA / 4u; i++) {
        let b = lid + NT * i;
        if P.csa == 1u && b < GEMM_TM {
            let m = t.m0 + 4u * (b % KVA);
            let k = k0 + 4u * (b / KVA);
            for (var j = 0u; j < 4u; j++) {
                r.a[4u * i + j] = vec4<f32>(a_at(t, m + j, k), a_at(t, m + j, k + 1u), a_at(t, m + j, k + 2u), a_at(t, m + j, k + 3u));
            }
        }
    }
    for (var j = 0u; j < RA; j++) {
        let e = lid + NT * j;
        if P.csa != 1u && e < 4u * GEMM_TM {
            let m = t.m0 + 4u * (e % KVA);
            let k = k0 + e / KVA;
            r.a[j] = vec4<f32>(a_at(t, m, k), a_at(t, m + 1u, k), a_at(t, m + 2u, k), a_at(t, m + 3u, k));
        }
    }
    let bk = P.rsb == 1u && P.csb != 1u;
    for (var i = 0u; i < RB / 4u; i++) {
        let b = lid + NT * i;
        if bk && b < GEMM_TN {
            let n = t.n0 + 4u * (b % KVB);
            let k = k0 + 4u * (b / KVB);
            for (var j = 0u; j < 4u; j++) {
                r.b[4u * i + j] = vec4<f32>(b_at(t, k, n + j), b_at(t, k + 1u, n + j), b_at(t, k + 2u, n + j), b_at(t, k + 3u, n + j));
            }
        }
    }
    for (var j = 0u; j < RB; j++) {
        let e = lid + NT * j;
        if !bk && e < 4u * GEMM_TN {
            let n = t.n0 + 4u * (e % KVB);
            let k = k0 + e / KVB;
            r.b[j] = vec4<f32>(b_at(t, k, n), b_at(t, k, n + 1u), b_at(t, k, n + 2u), b_at(t, k, n + 3u));
        }
    }
    return r;
}

fn fetch_vec4(t: Tile, k0: u32, lid: u32) -> Regs {
    var r: Regs;
    for (var i = 0u; i < RA / 4u; i++) {
        let b = lid + NT * i;
        if P.csa == 1u && b < GEMM_TM {
            for (var j = 0u; j < 4u; j++) {
                r.a[4u * i + j] = a4_k(t, t.m0 + 4u * (b % KVA) + j, k0 + 4u * (b / KVA));
            }
        }
    }
    for (var j = 0u; j < RA; j++) {
        let e = lid + NT * j;
        if P.csa != 1u && e < 4u * GEMM_TM {
            r.a[j] = a4_m(t, t.m0 + 4u * (e % KVA), k0 + e / KVA);
        }
    }
    for (var i = 0u; i < RB / 4u; i++) {
        let b = lid + NT * i;
        if P.csb != 1u && b < GEMM_TN {
            for (var j = 0u; j < 4u; j++) {
                r.b[4u * i + j] = b4_k(t, k0 + 4u * (b / KVB), t.n0 + 4u * (b % KVB) + j);
            }
        }
    }
    for (var j = 0u; j < RB; j++) {
        let e = lid + NT * j;
        if P.csb == 1u && e < 4u * GEMM_TN {
            r.b[j] = b4_n(t, k0 + e / KVB, t.n0 + 4u * (e % KVB));
        }
    }
    return r;
}

// Registers → tile buffer `buf`, k-major, whole vec4 stores. A k-unit operand's 4 × 4
// blocks (4 rows × 4 k) are transposed in registers.
fn stash(buf: u32, lid: u32, r: Regs, a_k_unit: bool, b_k_unit: bool) {
    let ba = buf * GEMM_TK * KVA;
    let bb = buf * GEMM_TK * KVB;
    for (var i = 0u; i < RA / 4u; i++) {
        let b = lid + NT * i;
        if a_k_unit && b < GEMM_TM {
            let o = ba + 4u * (b / KVA) * KVA + b % KVA;
            for (var j = 0u; j < 4u; j++) {
                let q = 4u * i;
                As[o + j * KVA] = vec4<f32>(r.a[q][j], r.a[q + 1u][j], r.a[q + 2u][j], r.a[q + 3u][j]);
            }
        }
    }
    for (var j = 0u; j < RA; j++) {
        let e = lid + NT * j;
        if !a_k_unit && e < 4u * GEMM_TM {
            As[ba + (e / KVA) * KVA + e % KVA] = r.a[j];
        }
    }
    for (var i = 0u; i < RB / 4u; i++) {
        let b = lid + NT * i;
        if b_k_unit && b < GEMM_TN {
            let o = bb + 4u * (b / KVB) * KVB + b % KVB;
            for (var j = 0u; j < 4u; j++) {
                let q = 4u * i;
                Bs[o + j * KVB] = vec4<f32>(r.b[q][j], r.b[q + 1u][j], r.b[q + 2u][j], r.b[q + 3u][j]);
            }
        }
    }
    for (var j = 0u; j < RB; j++) {
        let e = lid + NT * j;
        if !b_k_unit && e < 4u * GEMM_TN {
            Bs[bb + (e / KVB) * KVB + e % KVB] = r.b[j];
        }
    }
}

// One k step on tile buffer `buf`: acc[i] is row ty·4 + i, columns tx·4 .. + 4; acc[4 + i]
// the same rows, columns GEMM_TN/2 + tx·4 ..; acc[8 + i] and acc[12 + i] rows
// GEMM_TM/2 + ty·4 + i.
fn mma(buf: u32, tx: u32, ty: u32, acc: ptr<function, array<vec4<f32>, 16>>) {
    let ba = buf * GEMM_TK * KVA;
    let bb = buf * GEMM_TK * KVB;
    for (var kk = 0u; kk < GEMM_TK; kk++) {
        let a0 = As[ba + kk * KVA + ty];
        let a1 = As[ba + kk * KVA + KVA / 2u + ty];
        let b0 = Bs[bb + kk * KVB + tx];
        let b1 = Bs[bb + kk * KVB + KVB / 2u + tx];
        for (var i = 0u; i < 4u; i++) {
            (*acc)[i] = (*acc)[i] + a0[i] * b0;
            (*acc)[4u + i] = (*acc)[4u + i] + a0[i] * b1;
            (*acc)[8u + i] = (*acc)[8u + i] + a1[i] * b0;
            (*acc)[12u + i] = (*acc)[12u + i] + a1[i] * b1;
        }
    }
}

// Output row and column of accumulator u (see `mma`).
fn acc_row(t: Tile, ty: u32, u: u32) -> u32 {
    return t.m0 + (u / 8u) * (GEMM_TM / 2u) + ty * 4u + u % 4u;
}

fn acc_col(t: Tile, tx: u32, u: u32) -> u32 {
    return t.n0 + ((u / 4u) % 2u) * (GEMM_TN / 2u) + tx * 4u;
}

// The tiled kernel with scalar global accesses (any strides and shapes).
@compute @workgroup_size(NT, 1, 1)
fn gemm(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let t = tile_of(wid, nwg);
    if !t.live {
        return;
    }
    let tx = lid % TX;
    let ty = lid / TX;
    let ak = P.csa == 1u;
    let bk = P.rsb == 1u && P.csb != 1u;
    var acc: array<vec4<f32>, 16>;
    var steps = 0u;
    if t.kend > t.kbeg {
        steps = (t.kend - t.kbeg + GEMM_TK - 1u) / GEMM_TK;
        stash(0u, lid, fetch_scalar(t, t.kbeg, lid), ak, bk);
    }
    workgroupBarrier();
    for (var s = 0u; s < steps; s++) {
        let more = s + 1u < steps;
        var r: Regs;
        if more {
            r = fetch_scalar(t, t.kbeg + (s + 1u) * GEMM_TK, lid);
        }
        mma(s % 2u, tx, ty, &acc);
        if more {
            stash((s + 1u) % 2u, lid, r, ak, bk);
        }
        workgroupBarrier();
    }
    for (var u = 0u; u < 16u; u++) {
        let gm = acc_row(t, ty, u);
        let gn = acc_col(t, tx, u);
        if gm < t.mend {
            for (var j = 0u; j < 4u; j++) {
                if gn + j < P.n {
                    store(gm, gn + j, t.split, acc[u][j]);
                }
            }
        }
    }
}

// The tiled kernel with vec4 global loads and a vec4 epilogue (see the design rule).
@compute @workgroup_size(NT, 1, 1)
fn gemm_vec4(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let t = tile_of(wid, nwg);
    if !t.live {
        return;
    }
    let tx = lid % TX;
    let ty = lid / TX;
    let ak = P.csa == 1u;
    let bk = P.csb != 1u;
    var acc: array<vec4<f32>, 16>;
    var steps = 0u;
    if t.kend > t.kbeg {
        steps = (t.kend - t.kbeg + GEMM_TK - 1u) / GEMM_TK;
        stash(0u, lid, fetch_vec4(t, t.kbeg, lid), ak, bk);
    }
    workgroupBarrier();
    for (var s = 0u; s < steps; s++) {
        let more = s + 1u < steps;
        var r: Regs;
        if more {
            r = fetch_vec4(t, t.kbeg + (s + 1u) * GEMM_TK, lid);
        }
        mma(s % 2u, tx, ty, &acc);
        if more {
            stash((s + 1u) % 2u, lid, r, ak, bk);
        }
        workgroupBarrier();
    }
    for (var u = 0u; u < 16u; u++) {
        let gm = acc_row(t, ty, u);
        let gn = acc_col(t, tx, u);
        if gm < t.mend && gn < P.n {
            store4(gm, gn, t.split, acc[u]);
        }
    }
}
// TILED END


// The same product for thin shapes (min(M, N) ≤ 32: narrow models, the 2-wide inputs, their
// weight gradients), a 4×4 register block per invocation straight from global memory: no
// workgroup memory and no barriers, which a 64×64 tile would mostly waste here (and which
// software rasterisers such as lavapipe execute slowly). Same k order, same flags, same
// split-K partials (grid z = split) as `gemm`.
@compute @workgroup_size(WG, 1, 1)
fn gemm_small(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    // A 4×4 block of C per invocation: per k, 4 loads of A and 4 of B feed 16 FMAs (one
    // element per invocation needed 2 loads per FMA, which was the whole cost on lavapipe).
    let mb = (P.m + 3u) / 4u;
    let nb = (P.n + 3u) / 4u;
    let i = gidx(wid, nwg, lid);
    if i >= mb * nb {
        return;
    }
    let gm0 = (i / nb) * 4u;
    let gn0 = (i % nb) * 4u;
    // Rows/columns past the edge read row M−1 / column N−1 (valid memory) and are not stored.
    let ra = P.aoff + vec4<u32>(gm0, min(gm0 + 1u, P.m - 1u), min(gm0 + 2u, P.m - 1u), min(gm0 + 3u, P.m - 1u)) * P.rsa;
    let cb = P.boff + vec4<u32>(gn0, min(gn0 + 1u, P.n - 1u), min(gn0 + 2u, P.n - 1u), min(gn0 + 3u, P.n - 1u)) * P.csb;
    let kbeg = wid.z * P.kchunk;
    let kend = min(P.k, kbeg + P.kchunk);
    var c0 = vec4<f32>(0.0);
    var c1 = vec4<f32>(0.0);
    var c2 = vec4<f32>(0.0);
    var c3 = vec4<f32>(0.0);
    for (var k = kbeg; k < kend; k++) {
        let kb = k * P.rsb;
        let b = vec4<f32>(B[kb + cb.x], B[kb + cb.y], B[kb + cb.z], B[kb + cb.w]);
        let ka = k * P.csa;
        c0 = c0 + A[ra.x + ka] * b;
        c1 = c1 + A[ra.y + ka] * b;
        c2 = c2 + A[ra.z + ka] * b;
        c3 = c3 + A[ra.w + ka] * b;
    }
    let rows = array<vec4<f32>, 4>(c0, c1, c2, c3);
    for (var r = 0u; r < 4u; r++) {
        let gm = gm0 + r;
        if gm >= P.m {
            break;
        }
        for (var j = 0u; j < 4u; j++) {
            if gn0 + j < P.n {
                store(gm, gn0 + j, wid.z, rows[r][j]);
            }
        }
    }
}

// Second stage of split-K: C = (C +) Σ_split part[split] (+ bias), splits in order, then the
// ReLU or its mask; C at coff with row stride ldc.
@compute @workgroup_size(WG, 1, 1)
fn gemm_reduce(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = gidx(wid, nwg, lid);
    let mn = P.m * P.n;
    if i >= mn {
        return;
    }
    var v = 0.0;
    for (var s = 0u; s < P.splits; s++) {
        v = v + part[s * mn + i];
    }
    let gm = i / P.n;
    let gn = i % P.n;
    let o = P.coff + gm * P.ldc + gn;
    if (P.flags & GEMM_ACCUMULATE) != 0u {
        v = C[o] + v;
    }
    if (P.flags & GEMM_BIAS) != 0u {
        v = v + bias[gn];
    }
    C[o] = act(gm, gn, v);
}

// Second stage of the grouped weight gradient: C[g·M, N] with block j = row / M summing the
// K-range partials part[z, M, N] of its own ranges z ∈ table[j] .. table[j + 1], in order.
@compute @workgroup_size(WG, 1, 1)
fn gemm_reduce_grouped(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = gidx(wid, nwg, lid);
    let mn = P.m * P.n;
    if i >= P.splits * mn {
        return;
    }
    let j = i / mn;
    let e = i % mn;
    var v = 0.0;
    for (var z = table[j]; z < table[j + 1u]; z++) {
        v = v + part[z * mn + e];
    }
    C[i] = v;
}

// db stage 1: partial column sums of A[M = rows, N = cols] over row chunks of `kchunk` rows,
// written to C[chunk, N]; grid (ceil(N / 64), chunks).
@compute @workgroup_size(WG_ROW, 1, 1)
fn col_sums_partial(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let c = wid.x * WG_ROW + lid;
    if c >= P.n {
        return;
    }
    let r0 = wid.y * P.kchunk;
    let r1 = min(P.m, r0 + P.kchunk);
    var s = 0.0;
    for (var r = r0; r < r1; r++) {
        s = s + A[r * P.n + c];
    }
    C[wid.y * P.n + c] = s;
}

// db stage 2: C[c] = Σ_chunk part[chunk, c] as a fixed-order workgroup tree: 8 columns × 32
// lanes per workgroup (grid ceil(N / 8)); lane l sums chunks l, l + 32, … in order, then the
// lanes are added pairwise (l, l + 16), (l, l + 8), … down to lane 0.
const RED_COLS: u32 = 8u;
const RED_LANES: u32 = WG / RED_COLS;
var<workgroup> red: array<f32, WG>;

@compute @workgroup_size(WG, 1, 1)
fn col_sums_reduce(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let c = wid.x * RED_COLS + lid % RED_COLS;
    let lane = lid / RED_COLS;
    var s = 0.0;
    if c < P.n {
        for (var j = lane; j < P.splits; j += RED_LANES) {
            s = s + part[j * P.n + c];
        }
    }
    red[lid] = s;
    workgroupBarrier();
    for (var h = RED_LANES / 2u; h > 0u; h = h / 2u) {
        if lane < h {
            red[lid] = red[lid] + red[lid + h * RED_COLS];
        }
        workgroupBarrier();
    }
    if lane == 0u && c < P.n {
        C[c] = red[lid];
    }
}
