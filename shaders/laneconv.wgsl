// CSR gather-sum, the graph half of LaneConv and of the Att per-pair sums. Forward and
// backward are the same kernel: the backward runs it over the transposed CSR, so there is
// no scatter and no float atomic. Each output element sums its row's sources in CSR order.
//
// lane_conv_forward / lane_conv_backward (src/backend/gpu/laneconv.rs) are composed on the host
// from this gather and the grouped GEMM modes in matmul.wgsl, in a sender-compacted stacked
// form: block j of Z has one row q per sender v = ridx[q] of relation j (the centre, j = 0:
// every node), so only the products that some receiver reads are computed (81% of N·R rows on
// the fixture batch):
//   forward   Z[q] = x[ridx[q]] · W_jᵀ  (one grouped GEMM),  y_u = Σ_{q ∈ row u} Z[q]
//   backward  dZ[q] = Σ_{u ∈ row q} dy_u  (this gather on the transposed CSR),
//             T[q] = dZ[q] · W_j (grouped GEMM), dx_v = Σ_{q ∈ row v} T[q] (this gather),
//             dW_j = Σ_{q ∈ block j} dZ[q]ᵀ · x[ridx[q]]  (GEMM over K ranges, then a sum)
// where the centre weight W_0 is the identity relation.

struct Params {
    n: u32,
    c: u32,
    // 1: add to out instead of overwriting it (the chunks of a LaneConv, a gradient so far).
    acc: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(4) var<storage, read> offsets: array<u32>;
@group(0) @binding(5) var<storage, read> idx: array<u32>;

// out[R, C]: out[r] = Σ_{j ∈ offsets[r]..offsets[r+1]} x[idx[j]]; n = R·C.
@compute @workgroup_size(WG, 1, 1)
fn csr_gather_sum(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    let c = P.c;
    let r = i / c;
    let ch = i % c;
    var s = 0.0;
    for (var j = offsets[r]; j < offsets[r + 1u]; j++) {
        s = s + x[idx[j] * c + ch];
    }
    if P.acc != 0u {
        out[i] = out[i] + s;
    } else {
        out[i] = s;
    }
}
