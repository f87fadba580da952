// Element-wise, copy and index ops; one thread per output element, each a fixed-order sum.
// Names match the CPU functions in src/backend/cpu/ops.rs. A 2-D grid of WG-thread groups
// (gidx, in the prelude) lets one launch pass the per-dimension workgroup limit.

struct Params {
    n: u32,
    p0: u32,
    p1: u32,
    p2: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> y: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(4) var<storage, read> ia: array<u32>;
@group(0) @binding(5) var<storage, read> ib: array<u32>;
@group(0) @binding(6) var<storage, read> z: array<f32>;

// out = max(x, 0).
@compute @workgroup_size(WG, 1, 1)
fn relu_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    out[i] = max(x[i], 0.0);
}

// out = y where x > 0 (x = forward output, y = dy).
@compute @workgroup_size(WG, 1, 1)
fn relu_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    out[i] = select(0.0, y[i], x[i] > 0.0);
}

// out = x + y, then ReLU if p0 != 0.
@compute @workgroup_size(WG, 1, 1)
fn add_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    var s = x[i] + y[i];
    if P.p0 != 0u {
        s = max(s, 0.0);
    }
    out[i] = s;
}

// out += x (add_n beyond two terms and the LaneConv dx accumulation, left to right).
@compute @workgroup_size(WG, 1, 1)
fn add_acc(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    out[i] = out[i] + x[i];
}

// Taps of output step o for ×2 linear upsampling of length t (align_corners = false).
struct Taps {
    i0: u32,
    i1: u32,
    l: f32,
}

fn taps(o: u32, t: u32) -> Taps {
    let src = max((f32(o) + 0.5) * 0.5 - 0.5, 0.0);
    let i0 = u32(floor(src));
    let i1 = select(i0, i0 + 1u, i0 + 1u < t);
    return Taps(i0, i1, src - f32(i0));
}

// out[N, 2T, C] from x[N, T, C]; p0 = T, p1 = C.
@compute @workgroup_size(WG, 1, 1)
fn upsample2_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    let t = P.p0;
    let c = P.p1;
    let ch = i % c;
    let o = (i / c) % (2u * t);
    let s = i / (c * 2u * t);
    let tp = taps(o, t);
    out[i] = (1.0 - tp.l) * x[(s * t + tp.i0) * c + ch] + tp.l * x[(s * t + tp.i1) * c + ch];
}

// out[N, T, C] from dy = x[N, 2T, C]; p0 = T, p1 = C. Gathers the outputs that read step t,
// in ascending output order like the CPU scatter.
@compute @workgroup_size(WG, 1, 1)
fn upsample2_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    let t = P.p0;
    let c = P.p1;
    let ch = i % c;
    let ti = (i / c) % t;
    let s = i / (c * t);
    var lo = 0u;
    if ti >= 1u {
        lo = 2u * ti - 2u;
    }
    let hi = min(2u * t, 2u * ti + 3u);
    var acc = 0.0;
    for (var o = lo; o < hi; o++) {
        let tp = taps(o, t);
        let d = x[(s * 2u * t + o) * c + ch];
        if tp.i0 == ti {
            acc = acc + (1.0 - tp.l) * d;
        }
        if tp.i1 == ti {
            acc = acc + tp.l * d;
        }
    }
    out[i] = acc;
}

// out[N, C] = x[N, T, C] at t = T − 1; p0 = T, p1 = C.
@compute @workgroup_size(WG, 1, 1)
fn last_step_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    let t = P.p0;
    let c = P.p1;
    out[i] = x[((i / c) * t + t - 1u) * c + i % c];
}

// out[N, T, C] = x (= dy[N, C]) at t = T − 1, zero elsewhere; p0 = T, p1 = C.
@compute @workgroup_size(WG, 1, 1)
fn last_step_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    let t = P.p0;
    let c = P.p1;
    let ti = (i / c) % t;
    var v = 0.0;
    if ti == t - 1u {
        v = x[(i / (c * t)) * c + i % c];
    }
    out[i] = v;
}

// One block of concat_cols: x[N, w] into columns [p2, p2 + w) of out[N, p1]; p0 = w.
@compute @workgroup_size(WG, 1, 1)
fn concat_cols(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    let w = P.p0;
    out[(i / w) * P.p1 + P.p2 + i % w] = x[i];
}

// One part of split_cols: out[N, w] = columns [p2, p2 + w) of x[N, p1]; p0 = w.
@compute @workgroup_size(WG, 1, 1)
fn split_cols(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    let w = P.p0;
    out[i] = x[(i / w) * P.p1 + P.p2 + i % w];
}

// out[N·K, C]: row n·K + k = x[n]; p0 = K, p1 = C.
@compute @workgroup_size(WG, 1, 1)
fn repeat_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    let c = P.p1;
    out[i] = x[(i / c / P.p0) * c + i % c];
}

// out[N, C] = Σ_k x[n·K + k] in k order; p0 = K, p1 = C.
@compute @workgroup_size(WG, 1, 1)
fn sum_row_groups(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    let k = P.p0;
    let c = P.p1;
    let r = i / c;
    var s = 0.0;
    for (var j = 0u; j < k; j++) {
        s = s + x[(r * k + j) * c + i % c];
    }
    out[i] = s;
}

// out[N·K, 2] = ctr − (ctr + off[n, k, T−1]) for off = x[N, p2], ctrs = y[N, 2];
// p0 = K, p1 = per-mode width (T·2), p2 = row width.
@compute @workgroup_size(WG, 1, 1)
fn dest_offsets(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    let k = P.p0;
    let per = P.p1;
    let r = i / (2u * k);
    let m = (i / 2u) % k;
    let j = i % 2u;
    let c = y[2u * r + j];
    out[i] = c - (x[r * P.p2 + m * per + per - 2u + j] + c);
}

// out[P, W] = x[p] + y[ia[p]] + z[ib[p]]; p0 = W.
@compute @workgroup_size(WG, 1, 1)
fn pair_add(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    let w = P.p0;
    let p = i / w;
    let j = i % w;
    out[i] = x[i] + y[ia[p] * w + j] + z[ib[p] * w + j];
}

// The non-finite guard: out[p0] = 1 if x[0..n] holds a NaN or ±Inf, else 0. One workgroup per
// tensor strides over it; the exponent bits are tested directly because WGSL may assume finite
// math in float comparisons. Fixed-order tree reduction, no atomics.
var<workgroup> nf_flags: array<u32, WG>;

@compute @workgroup_size(WG, 1, 1)
fn non_finite_flag(@builtin(local_invocation_index) lid: u32) {
    var f = 0u;
    for (var i = lid; i < P.n; i += WG) {
        if (bitcast<u32>(x[i]) & 0x7f800000u) == 0x7f800000u {
            f = 1u;
        }
    }
    nf_flags[lid] = f;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if lid < s {
            nf_flags[lid] = max(nf_flags[lid], nf_flags[lid + s]);
        }
        workgroupBarrier();
    }
    if lid == 0u {
        out[P.p0] = f32(nf_flags[0]);
    }
}

// Packed form of the same check: x holds every tensor at the element starts in ia
// (ia[t] .. ia[t+1], zero padding after each), so one dispatch covers them all.
// out[t] = 1 when tensor t has a non-finite element (several invocations may write the
// same 1.0: no race on the value). P.n = elements, P.p0 = tensors.

@compute @workgroup_size(WG, 1, 1)
fn non_finite_flags_packed(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    if i >= P.n {
        return;
    }
    if (bitcast<u32>(x[i]) & 0x7f800000u) != 0x7f800000u {
        return;
    }
    // The last tensor whose start is <= i.
    var lo = 0u;
    var hi = P.p0;
    while hi - lo > 1u {
        let mid = (lo + hi) / 2u;
        if ia[mid] <= i {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    out[lo] = 1.0;
}
