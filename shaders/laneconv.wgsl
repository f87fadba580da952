// CSR gather-sum, the graph half of LaneConv and of the Att per-pair sums. Forward and
// backward are the same kernel: the backward runs it over the transposed CSR, so there is
// no scatter and no float atomic. Each output element sums its row's sources in CSR order.
//
// lane_conv_forward / lane_conv_backward (src/backend/gpu/mod.rs) are composed on the host
// from this gather and the GEMM in matmul.wgsl, in the stacked-relation form:
//   forward   Z = x · [W_0; W_1; …]ᵀ  (one GEMM, N × R·C),  y_u = Σ_{(r,v) ∈ row u} Z[v, r]
//   backward  dZ[v, r] = Σ_{u ∈ row (v,r)} dy_u  (this gather on the transposed CSR),
//             dx = dZ · [W_0; W_1; …],  d[W_0; W_1; …] = dZᵀ · x  (two GEMMs)
// where the centre weight W_0 is the identity relation and Z is read as (N·R) rows of C.

struct Params {
    n: u32,
    c: u32,
    // 1: add to out instead of overwriting it (the chunks of a stacked LaneConv).
    acc: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(4) var<storage, read> offsets: array<u32>;
@group(0) @binding(5) var<storage, read> idx: array<u32>;

fn gidx(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.y * nwg.x + wid.x) * 256u + lid;
}

// out[R, C]: out[r] = Σ_{j ∈ offsets[r]..offsets[r+1]} x[idx[j]]; n = R·C.
@compute @workgroup_size(256, 1, 1)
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
