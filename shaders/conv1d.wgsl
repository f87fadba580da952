// conv1d as im2col + GEMM (matmul.wgsl) on channel-last maps x[N, T, Ci], w[Co, Ci, K].
// cols[(n, t'), ci·K + k] = x[n, t'·s + k − pad, ci]; col2im gathers (no scatter) each input
// step from the columns that read it, in ascending t' like the CPU loop.

struct Params {
    n: u32,
    t: u32,
    ci: u32,
    k: u32,
    stride: u32,
    pad: u32,
    to: u32,
    // col2im: 1 adds dx to the gradient already in `out` (old + dx, as a separate add would).
    acc: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

// out = cols[N·T', Ci·K] of x; n = N·T'·Ci·K.
@compute @workgroup_size(WG, 1, 1)
fn im2col(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    let w = P.ci * P.k;
    let col = i % w;
    let row = i / w;
    let s = row / P.to;
    let tt = row % P.to;
    let c = col / P.k;
    let kk = col % P.k;
    let src = i32(tt * P.stride + kk) - i32(P.pad);
    var v = 0.0;
    if src >= 0 && src < i32(P.t) {
        v = x[(s * P.t + u32(src)) * P.ci + c];
    }
    out[i] = v;
}

// out = dx[N, T, Ci] from dcols = x[N·T', Ci·K]; n = N·T·Ci.
@compute @workgroup_size(WG, 1, 1)
fn col2im(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    let w = P.ci * P.k;
    let c = i % P.ci;
    let t = (i / P.ci) % P.t;
    let s = i / (P.ci * P.t);
    var sum = 0.0;
    // Descending k is ascending t' for a fixed input step.
    for (var kk = i32(P.k) - 1; kk >= 0; kk--) {
        let num = i32(t + P.pad) - kk;
        if num < 0 || (u32(num) % P.stride) != 0u {
            continue;
        }
        let tt = u32(num) / P.stride;
        if tt >= P.to {
            continue;
        }
        sum = sum + x[(s * P.to + tt) * w + c * P.k + u32(kk)];
    }
    if P.acc != 0u {
        out[i] = out[i] + sum;
    } else {
        out[i] = sum;
    }
}
