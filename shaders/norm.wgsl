// GroupNorm with one group per row of x[N, F] (channel = f mod C), eps 1e-5, then an optional
// fused residual add and ReLU: y = act(x̂·γ + β [+ r]). The residual's backward is the ReLU mask
// alone (dr = dy·[y > 0]), so the backward kernels need no residual input. One 64-thread
// workgroup per row; each thread sums a fixed strided subset and a fixed shared-memory tree
// combines them, so results repeat bit for bit. dγ/dβ are a fixed-order
// two-stage reduction: per-chunk partials over rows, then a fixed workgroup tree over chunks.

struct Params {
    n: u32,
    f: u32,
    c: u32,
    relu: u32,
    rows_per_chunk: u32,
    chunks: u32,
    // 1: add r (binding 14) before the ReLU (forward kernels only).
    has_res: u32,
    // 1: add dx to the gradient already in binding 9 (backward kernels only): the
    // accumulation of a gradient whose input has several uses, without an add dispatch.
    acc_dx: u32,
    // 1: also write the masked dy (the residual's gradient) to binding 15 (backward kernels).
    want_dres: u32,
    // `reduce_deferred`: jobs in the table and workgroups over all of them.
    jobs: u32,
    groups: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> gamma: array<f32>;
@group(0) @binding(3) var<storage, read> beta: array<f32>;
@group(0) @binding(4) var<storage, read_write> y_out: array<f32>;
@group(0) @binding(5) var<storage, read_write> stats_out: array<f32>;
@group(0) @binding(6) var<storage, read> stats: array<f32>;
@group(0) @binding(7) var<storage, read> y: array<f32>;
@group(0) @binding(8) var<storage, read> dy: array<f32>;
@group(0) @binding(9) var<storage, read_write> dx: array<f32>;
@group(0) @binding(10) var<storage, read_write> part_out: array<f32>;
@group(0) @binding(11) var<storage, read> part: array<f32>;
@group(0) @binding(12) var<storage, read_write> dgamma: array<f32>;
@group(0) @binding(13) var<storage, read_write> dbeta: array<f32>;
@group(0) @binding(14) var<storage, read> res: array<f32>;
@group(0) @binding(15) var<storage, read_write> dres: array<f32>;
@group(0) @binding(16) var<storage, read> jobs: array<u32>;
@group(0) @binding(17) var<storage, read_write> dst0: array<f32>;
@group(0) @binding(18) var<storage, read_write> dst1: array<f32>;
@group(0) @binding(19) var<storage, read_write> dst2: array<f32>;
@group(0) @binding(20) var<storage, read_write> dst3: array<f32>;

var<workgroup> red: array<f32, WG_ROW>;

// Fixed-shape tree sum over the workgroup (identical order on every adapter).
fn wg_sum(v: f32, lid: u32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG_ROW / 2u; s > 0u; s = s / 2u) {
        if lid < s {
            red[lid] = red[lid] + red[lid + s];
        }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}

@compute @workgroup_size(WG_ROW, 1, 1)
fn group_norm_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = wid.y * nwg.x + wid.x;
    if row >= P.n {
        return;
    }
    let f = P.f;
    let base = row * f;
    let nf = f32(f);
    var s = 0.0;
    for (var j = lid; j < f; j += WG_ROW) {
        s = s + x[base + j];
    }
    let mean = wg_sum(s, lid) / nf;
    var q = 0.0;
    for (var j = lid; j < f; j += WG_ROW) {
        let d = x[base + j] - mean;
        q = q + d * d;
    }
    let variance = wg_sum(q, lid) / nf;
    let rstd = 1.0 / sqrt(variance + 1e-5);
    for (var j = lid; j < f; j += WG_ROW) {
        y_out[base + j] = gn_out(base, j, mean, rstd);
    }
    if lid == 0u {
        stats_out[2u * row] = mean;
        stats_out[2u * row + 1u] = rstd;
    }
}

// dy after the ReLU mask (the mask reads the forward output y): dy where y > 0, as
// `relu_backward` (so the residual's gradient written from it equals that kernel's output).
fn masked_dy(i: u32) -> f32 {
    if P.relu != 0u && !(y[i] > 0.0) {
        return 0.0;
    }
    return dy[i];
}

// The residual's gradient (the masked dy), when asked.
fn store_dres(i: u32) {
    if P.want_dres != 0u {
        dres[i] = masked_dy(i);
    }
}

// Output j of a row starting at `base`: x̂·γ + β, + r if asked, then ReLU if asked (both
// forward kernels).
fn gn_out(base: u32, j: u32, mean: f32, rstd: f32) -> f32 {
    let ch = j % P.c;
    var h = (x[base + j] - mean) * rstd * gamma[ch] + beta[ch];
    if P.has_res != 0u {
        h = h + res[base + j];
    }
    if P.relu != 0u {
        h = max(h, 0.0);
    }
    return h;
}

// dx of element j of a row, given the row's mean(g) and mean(g·x̂) (both backward kernels).
fn gn_dx(base: u32, j: u32, mean: f32, rstd: f32, mg: f32, mgx: f32) -> f32 {
    let g = masked_dy(base + j) * gamma[j % P.c];
    let xh = (x[base + j] - mean) * rstd;
    return rstd * (g - mg - xh * mgx);
}

// Store dx (or add it to the gradient already there: old + dx, as a separate add would).
fn store_dx(i: u32, v: f32) {
    if P.acc_dx != 0u {
        dx[i] = dx[i] + v;
    } else {
        dx[i] = v;
    }
}

// dx = rstd·(g − mean(g) − x̂·mean(g·x̂)), g = dy·γ, for one row by one workgroup.
fn gn_dx_row(row: u32, lid: u32) {
    let f = P.f;
    let base = row * f;
    let nf = f32(f);
    let mean = stats[2u * row];
    let rstd = stats[2u * row + 1u];
    var sg = 0.0;
    var sgx = 0.0;
    for (var j = lid; j < f; j += WG_ROW) {
        let g = masked_dy(base + j) * gamma[j % P.c];
        let xh = (x[base + j] - mean) * rstd;
        sg = sg + g;
        sgx = sgx + g * xh;
    }
    let mg = wg_sum(sg, lid) / nf;
    let mgx = wg_sum(sgx, lid) / nf;
    for (var j = lid; j < f; j += WG_ROW) {
        store_dx(base + j, gn_dx(base, j, mean, rstd, mg, mgx));
        store_dres(base + j);
    }
}

// The backward's dx and the first stage of dγ/dβ in one dispatch: they read the same inputs
// and write different outputs, so workgroups 0..n take the dx of row g (one workgroup per row)
// and the rest one (channel group, chunk) of the partials each (`gn_partials`). Each
// invocation does the arithmetic of a separate kernel, in the same order.
@compute @workgroup_size(WG_ROW, 1, 1)
fn group_norm_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let g = wid.y * nwg.x + wid.x;
    if g < P.n {
        gn_dx_row(g, lid);
        return;
    }
    let q = g - P.n;
    let cg = (P.c + WG_ROW - 1u) / WG_ROW;
    if q < cg * P.chunks {
        gn_partials((q % cg) * WG_ROW + lid, q / cg);
    }
}

// The same two kernels with one invocation per row, for rows of at most GN_ROW_MAX values (the
// 128-channel node and actor features): no workgroup memory and no barriers, which cost more
// than the arithmetic on short rows (on lavapipe the 14 barriers per row were ~40% of a step).
// Each row is summed in ascending order by its thread: a fixed order, so results repeat.
@compute @workgroup_size(WG, 1, 1)
fn group_norm_forward_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = gidx(wid, nwg, lid);
    if row >= P.n {
        return;
    }
    let f = P.f;
    let base = row * f;
    let nf = f32(f);
    var s = 0.0;
    for (var j = 0u; j < f; j++) {
        s = s + x[base + j];
    }
    let mean = s / nf;
    var q = 0.0;
    for (var j = 0u; j < f; j++) {
        let d = x[base + j] - mean;
        q = q + d * d;
    }
    let rstd = 1.0 / sqrt(q / nf + 1e-5);
    for (var j = 0u; j < f; j++) {
        y_out[base + j] = gn_out(base, j, mean, rstd);
    }
    stats_out[2u * row] = mean;
    stats_out[2u * row + 1u] = rstd;
}

// dx of one row by one invocation (ascending order).
fn gn_dx_row_seq(row: u32) {
    let f = P.f;
    let base = row * f;
    let nf = f32(f);
    let mean = stats[2u * row];
    let rstd = stats[2u * row + 1u];
    var sg = 0.0;
    var sgx = 0.0;
    for (var j = 0u; j < f; j++) {
        let g = masked_dy(base + j) * gamma[j % P.c];
        sg = sg + g;
        sgx = sgx + g * ((x[base + j] - mean) * rstd);
    }
    let mg = sg / nf;
    let mgx = sgx / nf;
    for (var j = 0u; j < f; j++) {
        store_dx(base + j, gn_dx(base, j, mean, rstd, mg, mgx));
        store_dres(base + j);
    }
}

// As `group_norm_backward`, one invocation per row: workgroups 0..ceil(n / WG) take WG rows'
// dx each, the rest WG channels of one chunk's partials each.
@compute @workgroup_size(WG, 1, 1)
fn group_norm_backward_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let g = wid.y * nwg.x + wid.x;
    let dx_groups = (P.n + WG - 1u) / WG;
    if g < dx_groups {
        let row = g * WG + lid;
        if row < P.n {
            gn_dx_row_seq(row);
        }
        return;
    }
    let q = g - dx_groups;
    let cg = (P.c + WG - 1u) / WG;
    if q < cg * P.chunks {
        gn_partials((q % cg) * WG + lid, q / cg);
    }
}

// Stage 1 of dγ/dβ: part_out[chunk, 2C] = (Σ d·x̂, Σ d) over the chunk's rows for channel ch
// (one thread per channel), in ascending row order.
fn gn_partials(ch: u32, chunk: u32) {
    let c = P.c;
    if ch >= c {
        return;
    }
    let f = P.f;
    let l = f / c;
    let r0 = chunk * P.rows_per_chunk;
    let r1 = min(P.n, r0 + P.rows_per_chunk);
    var ag = 0.0;
    var ab = 0.0;
    for (var r = r0; r < r1; r++) {
        let mean = stats[2u * r];
        let rstd = stats[2u * r + 1u];
        for (var li = 0u; li < l; li++) {
            let i = r * f + li * c + ch;
            let d = masked_dy(i);
            ag = ag + d * ((x[i] - mean) * rstd);
            ab = ab + d;
        }
    }
    part_out[chunk * 2u * c + ch] = ag;
    part_out[chunk * 2u * c + c + ch] = ab;
}

// Stage 2: dγ, dβ = Σ over chunks as a fixed-order workgroup tree: 8 values of [2C] × 32
// lanes per workgroup (grid ceil(2C / 8)); lane l sums chunks l, l + 32, … in order, then the
// lanes are added pairwise (l, l + 16), (l, l + 8), … down to lane 0.
const RED_VALS: u32 = 8u;
const RED_LANES: u32 = WG / RED_VALS;
var<workgroup> tree: array<f32, WG>;

@compute @workgroup_size(WG, 1, 1)
fn group_norm_backward_reduce(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = wid.x * RED_VALS + lid % RED_VALS;
    let lane = lid / RED_VALS;
    let c = P.c;
    var s = 0.0;
    if i < 2u * c {
        for (var k = lane; k < P.chunks; k += RED_LANES) {
            s = s + part[k * 2u * c + i];
        }
    }
    tree[lid] = s;
    workgroupBarrier();
    for (var h = RED_LANES / 2u; h > 0u; h = h / 2u) {
        if lane < h {
            tree[lid] = tree[lid] + tree[lid + h * RED_VALS];
        }
        workgroupBarrier();
    }
    if lane == 0u && i < 2u * c {
        if i < c {
            dgamma[i] = tree[lid];
        } else {
            dbeta[i - c] = tree[lid];
        }
    }
}

// Every queued stage 2 of a step in one dispatch (deferred.rs): the parameter-gradient sums
// (dγ/dβ above, the bias gradient's column sums in matmul.wgsl) that nothing reads before the
// optimizer. Job j is JOB_WORDS words of `jobs`: its first workgroup, the offset of its
// partials in `part`, chunks, width, `split`, the destination slots (a | b << 8), the
// destination offsets of a and b, and the partials' row stride: value i < width of chunk k is
// part[offset + k · stride + i], so a job may sum a block of `width` columns out of wider
// partials (the six heads' bias gradients out of one column sum, each written in place).
// Value i < split goes to a[i], the rest to b[i − split]. Each workgroup does exactly what one
// workgroup of those kernels does (the same lanes, the same tree), so the sums are
// bit-identical to theirs.
const JOB_WORDS: u32 = 9u;

fn put_dst(slot: u32, i: u32, v: f32) {
    switch slot {
        case 0u: {
            dst0[i] = v;
        }
        case 1u: {
            dst1[i] = v;
        }
        case 2u: {
            dst2[i] = v;
        }
        default: {
            dst3[i] = v;
        }
    }
}

@compute @workgroup_size(WG, 1, 1)
fn reduce_deferred(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let g = wid.y * nwg.x + wid.x;
    if g >= P.groups {
        return;
    }
    // The last job starting at or before workgroup g (jobs are in workgroup order).
    var lo = 0u;
    var hi = P.jobs;
    while hi - lo > 1u {
        let mid = (lo + hi) / 2u;
        if jobs[mid * JOB_WORDS] <= g {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let jb = lo * JOB_WORDS;
    let base = jobs[jb + 1u];
    let chunks = jobs[jb + 2u];
    let width = jobs[jb + 3u];
    let split = jobs[jb + 4u];
    let stride = jobs[jb + 8u];
    let i = (g - jobs[jb]) * RED_VALS + lid % RED_VALS;
    let lane = lid / RED_VALS;
    var s = 0.0;
    if i < width {
        for (var k = lane; k < chunks; k += RED_LANES) {
            s = s + part[base + k * stride + i];
        }
    }
    tree[lid] = s;
    workgroupBarrier();
    for (var h = RED_LANES / 2u; h > 0u; h = h / 2u) {
        if lane < h {
            tree[lid] = tree[lid] + tree[lid + h * RED_VALS];
        }
        workgroupBarrier();
    }
    if lane == 0u && i < width {
        let slots = jobs[jb + 5u];
        if i < split {
            put_dst(slots & 255u, jobs[jb + 6u] + i, tree[lid]);
        } else {
            put_dst(slots >> 8u, jobs[jb + 7u] + i - split, tree[lid]);
        }
    }
}
