// Tiled GEMM for linear_forward / linear_backward (and the conv1d im2col products).
// C[M, N] (+)= A·B (+ bias[N]) with arbitrary strides: A(m, k) = A[m·rsa + k·csa],
// B(k, n) = B[k·rsb + n·csb]. One kernel serves y = x·wᵀ, dx = dy·w and dw = dyᵀ·x by strides.
// Every output element is summed over k in ascending order by one thread (no atomics), so a
// repeated launch is bit-identical; split-K writes per-split partials that `gemm_reduce` adds
// in split order.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    rsa: u32,
    csa: u32,
    rsb: u32,
    csb: u32,
    // GEMM_BIAS: add bias, GEMM_ACCUMULATE: accumulate into C, GEMM_PARTIALS: write split
    // partial [split, M, N]. `gemm` only, the grouped products of the sender-compacted
    // LaneConv (see laneconv.wgsl):
    // GEMM_ROW_TILES: row tiles from `table` (per tile: first row, end row of its block, and
    //        the element offset of the block's B; `splits` = the number of tiles), instead of
    //        GEMM_TM·y and M;
    // GEMM_A_ROWS: A's rows through `ridx` (A(m, k) = A[ridx[m]·rsa + k·csa]);
    // GEMM_K_RANGES: K ranges from `table` (per z: begin, end) instead of split z of
    //        `kchunk`, and B's rows through `ridx` (B(k, n) = B[ridx[k]·rsb + n·csb]).
    flags: u32,
    kchunk: u32,
    splits: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> A: array<f32>;
@group(0) @binding(2) var<storage, read> B: array<f32>;
@group(0) @binding(3) var<storage, read_write> C: array<f32>;
@group(0) @binding(4) var<storage, read> bias: array<f32>;
@group(0) @binding(5) var<storage, read> part: array<f32>;
@group(0) @binding(6) var<storage, read> ridx: array<u32>;
@group(0) @binding(7) var<storage, read> table: array<u32>;

// The tile sizes GEMM_TM × GEMM_TN × GEMM_TK come from the prelude (the Rust launcher's
// constants); the 8×8 invocations with an 8×8 register block each are written for 64 × 64.
// vec4s per k row of a tile, and tile elements each invocation loads per k step:
const TILE_V4: u32 = GEMM_TM / 4u;
const LOADS: u32 = GEMM_TM * GEMM_TK / 64u;

// Tiles stored k-major as vec4 so each thread reads its 8 rows / 8 columns with 2 + 2 vector
// loads per k: 64 FMAs per 4 shared loads (the 8×8 register tile is what makes it fast).
var<workgroup> As: array<vec4<f32>, GEMM_TK * GEMM_TM / 4u>;
var<workgroup> Bs: array<vec4<f32>, GEMM_TK * GEMM_TN / 4u>;

// Epilogue of both GEMM kernels for output (gm, gn) of split `split`: a split-K partial
// (GEMM_PARTIALS), or C (+)= v (+ bias).
fn store(gm: u32, gn: u32, split: u32, v: f32) {
    if (P.flags & GEMM_PARTIALS) != 0u {
        C[(split * P.m + gm) * P.n + gn] = v;
        return;
    }
    var o = v;
    if (P.flags & GEMM_ACCUMULATE) != 0u {
        o = C[gm * P.n + gn] + o;
    }
    if (P.flags & GEMM_BIAS) != 0u {
        o = o + bias[gn];
    }
    C[gm * P.n + gn] = o;
}

// 64 threads (8×8), each computing an 8×8 block of the 64×64 output tile.
@compute @workgroup_size(8, 8, 1)
fn gemm(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    var m0 = wid.y * GEMM_TM;
    var mend = P.m;
    var boff = 0u;
    var kbeg = wid.z * P.kchunk;
    var kend = min(P.k, kbeg + P.kchunk);
    if (P.flags & GEMM_ROW_TILES) != 0u {
        // Row tile number wid.z·(grid y) + wid.y (more tiles than the grid limit use grid z), all of K.
        let t = wid.z * nwg.y + wid.y;
        if t >= P.splits {
            return;
        }
        m0 = table[3u * t];
        mend = table[3u * t + 1u];
        boff = table[3u * t + 2u];
        kbeg = 0u;
        kend = P.k;
    }
    let n0 = wid.x * GEMM_TN;
    if (P.flags & GEMM_K_RANGES) != 0u {
        kbeg = table[2u * wid.z];
        kend = table[2u * wid.z + 1u];
    }
    let tx = lid3.x;
    let ty = lid3.y;
    // acc[2i + h] holds row ty·8 + i, columns tx·8 + 4h .. + 4.
    var acc: array<vec4<f32>, 16>;
    for (var i = 0u; i < 16u; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    var k0 = kbeg;
    loop {
        if k0 >= kend {
            break;
        }
        // Load mapping follows the unit-stride dimension so global reads coalesce.
        for (var r = 0u; r < LOADS; r++) {
            let e = lid + r * 64u;
            var mm: u32;
            var kk: u32;
            if P.csa == 1u {
                kk = e % GEMM_TK;
                mm = e / GEMM_TK;
            } else {
                mm = e % GEMM_TM;
                kk = e / GEMM_TM;
            }
            let gm = m0 + mm;
            let gk = k0 + kk;
            var v = 0.0;
            if gm < mend && gk < kend {
                var ar = gm;
                if (P.flags & GEMM_A_ROWS) != 0u {
                    ar = ridx[gm];
                }
                v = A[ar * P.rsa + gk * P.csa];
            }
            As[kk * TILE_V4 + mm / 4u][mm % 4u] = v;
        }
        for (var r = 0u; r < LOADS; r++) {
            let e = lid + r * 64u;
            var nn: u32;
            var kk: u32;
            if P.csb == 1u {
                nn = e % GEMM_TN;
                kk = e / GEMM_TN;
            } else {
                kk = e % GEMM_TK;
                nn = e / GEMM_TK;
            }
            let gn = n0 + nn;
            let gk = k0 + kk;
            var v = 0.0;
            if gn < P.n && gk < kend {
                var br = gk;
                if (P.flags & GEMM_K_RANGES) != 0u {
                    br = ridx[gk];
                }
                v = B[boff + br * P.rsb + gn * P.csb];
            }
            Bs[kk * TILE_V4 + nn / 4u][nn % 4u] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < GEMM_TK; kk++) {
            let a0 = As[kk * TILE_V4 + ty * 2u];
            let a1 = As[kk * TILE_V4 + ty * 2u + 1u];
            let b0 = Bs[kk * TILE_V4 + tx * 2u];
            let b1 = Bs[kk * TILE_V4 + tx * 2u + 1u];
            var av = array<f32, 8>(a0.x, a0.y, a0.z, a0.w, a1.x, a1.y, a1.z, a1.w);
            for (var i = 0u; i < 8u; i++) {
                acc[2u * i] = acc[2u * i] + av[i] * b0;
                acc[2u * i + 1u] = acc[2u * i + 1u] + av[i] * b1;
            }
        }
        workgroupBarrier();
        k0 += GEMM_TK;
    }
    for (var i = 0u; i < 8u; i++) {
        let gm = m0 + ty * 8u + i;
        if gm >= mend {
            continue;
        }
        for (var j = 0u; j < 8u; j++) {
            let gn = n0 + tx * 8u + j;
            if gn >= P.n {
                continue;
            }
            store(gm, gn, wid.z, acc[2u * i + j / 4u][j % 4u]);
        }
    }
}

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
    let ra = vec4<u32>(gm0, min(gm0 + 1u, P.m - 1u), min(gm0 + 2u, P.m - 1u), min(gm0 + 3u, P.m - 1u)) * P.rsa;
    let cb = vec4<u32>(gn0, min(gn0 + 1u, P.n - 1u), min(gn0 + 2u, P.n - 1u), min(gn0 + 3u, P.n - 1u)) * P.csb;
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

// Second stage of split-K: C = (C +) Σ_split part[split] (+ bias), splits in order.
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
    if (P.flags & GEMM_ACCUMULATE) != 0u {
        v = C[i] + v;
    }
    if (P.flags & GEMM_BIAS) != 0u {
        v = v + bias[i % P.n];
    }
    C[i] = v;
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

// db stage 2: C[c] = Σ_chunk part[chunk, c], chunks in order.
@compute @workgroup_size(WG_ROW, 1, 1)
fn col_sums_reduce(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let c = wid.x * WG_ROW + lid;
    if c >= P.n {
        return;
    }
    var s = 0.0;
    for (var j = 0u; j < P.splits; j++) {
        s = s + part[j * P.n + c];
    }
    C[c] = s;
}
