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
    // bit 0: add bias, bit 1: accumulate into C, bit 2: write split partial [split, M, N].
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

const TM: u32 = 64u;
const TN: u32 = 64u;
const TK: u32 = 16u;

// Tiles stored k-major so the inner loop reads 4 rows / 4 columns with unit stride.
var<workgroup> As: array<f32, 1024>;
var<workgroup> Bs: array<f32, 1024>;

@compute @workgroup_size(16, 16, 1)
fn gemm(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let m0 = wid.y * TM;
    let n0 = wid.x * TN;
    let kbeg = wid.z * P.kchunk;
    let kend = min(P.k, kbeg + P.kchunk);
    let tx = lid3.x;
    let ty = lid3.y;
    var acc: array<f32, 16>;
    for (var i = 0u; i < 16u; i++) {
        acc[i] = 0.0;
    }
    var k0 = kbeg;
    loop {
        if k0 >= kend {
            break;
        }
        // Load mapping follows the unit-stride dimension so global reads coalesce.
        for (var r = 0u; r < 4u; r++) {
            let e = lid + r * 256u;
            var mm: u32;
            var kk: u32;
            if P.csa == 1u {
                kk = e % TK;
                mm = e / TK;
            } else {
                mm = e % TM;
                kk = e / TM;
            }
            let gm = m0 + mm;
            let gk = k0 + kk;
            var v = 0.0;
            if gm < P.m && gk < kend {
                v = A[gm * P.rsa + gk * P.csa];
            }
            As[kk * TM + mm] = v;
        }
        for (var r = 0u; r < 4u; r++) {
            let e = lid + r * 256u;
            var nn: u32;
            var kk: u32;
            if P.csb == 1u {
                nn = e % TN;
                kk = e / TN;
            } else {
                kk = e % TK;
                nn = e / TK;
            }
            let gn = n0 + nn;
            let gk = k0 + kk;
            var v = 0.0;
            if gn < P.n && gk < kend {
                v = B[gk * P.rsb + gn * P.csb];
            }
            Bs[kk * TN + nn] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < TK; kk++) {
            var a: array<f32, 4>;
            var b: array<f32, 4>;
            for (var i = 0u; i < 4u; i++) {
                a[i] = As[kk * TM + ty + 16u * i];
                b[i] = Bs[kk * TN + tx + 16u * i];
            }
            for (var i = 0u; i < 4u; i++) {
                for (var j = 0u; j < 4u; j++) {
                    acc[i * 4u + j] = acc[i * 4u + j] + a[i] * b[j];
                }
            }
        }
        workgroupBarrier();
        k0 += TK;
    }
    for (var i = 0u; i < 4u; i++) {
        let gm = m0 + ty + 16u * i;
        if gm >= P.m {
            continue;
        }
        for (var j = 0u; j < 4u; j++) {
            let gn = n0 + tx + 16u * j;
            if gn >= P.n {
                continue;
            }
            var v = acc[i * 4u + j];
            if (P.flags & 4u) != 0u {
                C[(wid.z * P.m + gm) * P.n + gn] = v;
                continue;
            }
            if (P.flags & 2u) != 0u {
                v = C[gm * P.n + gn] + v;
            }
            if (P.flags & 1u) != 0u {
                v = v + bias[gn];
            }
            C[gm * P.n + gn] = v;
        }
    }
}

fn gidx(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.y * nwg.x + wid.x) * 256u + lid;
}

// Second stage of split-K: C = (C +) Σ_split part[split] (+ bias), splits in order.
@compute @workgroup_size(256, 1, 1)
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
    if (P.flags & 2u) != 0u {
        v = C[i] + v;
    }
    if (P.flags & 1u) != 0u {
        v = v + bias[i % P.n];
    }
    C[i] = v;
}

// db stage 1: partial column sums of A[M = rows, N = cols] over row chunks of `kchunk` rows,
// written to C[chunk, N]; grid (ceil(N / 64), chunks).
@compute @workgroup_size(64, 1, 1)
fn col_sums_partial(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let c = wid.x * 64u + lid;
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
@compute @workgroup_size(64, 1, 1)
fn col_sums_reduce(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let c = wid.x * 64u + lid;
    if c >= P.n {
        return;
    }
    var s = 0.0;
    for (var j = 0u; j < P.splits; j++) {
        s = s + part[j * P.n + c];
    }
    C[c] = s;
}
