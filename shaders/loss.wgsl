// The LaneGCN loss (pred_loss in src/backend/cpu/loss.rs) in three steps without atomics:
// pred_loss_actor (one thread per actor: its partial terms and its positive mode / violators),
// pred_loss_reduce (one workgroup: fixed-order sum of the partials, then the loss scales) and
// the gradients pred_loss_grad_off / pred_loss_grad_cls, which read the scales.

struct Params {
    n: u32,
    k: u32,
    t: u32,
    pad: u32,
    cls_coef: f32,
    reg_coef: f32,
    mgn: f32,
    cls_th: f32,
    cls_ignore: f32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> off: array<f32>;
@group(0) @binding(2) var<storage, read> cls: array<f32>;
@group(0) @binding(3) var<storage, read> ctrs: array<f32>;
@group(0) @binding(4) var<storage, read> frames: array<f32>;
@group(0) @binding(5) var<storage, read> gt: array<f32>;
@group(0) @binding(6) var<storage, read> has: array<f32>;
// [N, 4] per actor: (cls_sum, num_cls, reg_sum, num_reg).
@group(0) @binding(7) var<storage, read_write> part_out: array<f32>;
// Per actor: positive mode in bits 0..8, violator mask in bits 8..32; NONE when not kept.
@group(0) @binding(8) var<storage, read_write> info_out: array<u32>;
@group(0) @binding(9) var<storage, read> part: array<f32>;
// [8]: terms[4] then (cls_scale, reg_scale).
@group(0) @binding(10) var<storage, read_write> terms_out: array<f32>;
@group(0) @binding(11) var<storage, read> info: array<u32>;
@group(0) @binding(12) var<storage, read> terms: array<f32>;
@group(0) @binding(13) var<storage, read_write> d_off: array<f32>;
@group(0) @binding(14) var<storage, read_write> d_cls: array<f32>;

const NONE: u32 = 0xffffffffu;

// World position of offset o of actor a: (o + ctr)·R + orig.
fn to_world(a: u32, o: vec2<f32>) -> vec2<f32> {
    let lx = o.x + ctrs[2u * a];
    let ly = o.y + ctrs[2u * a + 1u];
    let fb = 6u * a;
    return vec2<f32>(
        lx * frames[fb] + ly * frames[fb + 2u] + frames[fb + 4u],
        lx * frames[fb + 1u] + ly * frames[fb + 3u] + frames[fb + 5u],
    );
}

fn off_at(a: u32, m: u32, ti: u32) -> vec2<f32> {
    let b = ((a * P.k + m) * P.t + ti) * 2u;
    return vec2<f32>(off[b], off[b + 1u]);
}

@compute @workgroup_size(WG, 1, 1)
fn pred_loss_actor(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let a = gidx(wid, nwg, lid);
    if a >= P.n {
        return;
    }
    let t = P.t;
    let k = P.k;
    // last = argmax_t(has_t + 0.1·t/T), in the reference's f32 arithmetic.
    var best = -3.0e38;
    var last = 0u;
    for (var ti = 0u; ti < t; ti++) {
        let val = has[a * t + ti] + 0.1 * f32(ti) / f32(t);
        if val > best {
            best = val;
            last = ti;
        }
    }
    if best <= 1.0 {
        part_out[4u * a] = 0.0;
        part_out[4u * a + 1u] = 0.0;
        part_out[4u * a + 2u] = 0.0;
        part_out[4u * a + 3u] = 0.0;
        info_out[a] = NONE;
        return;
    }
    let g = vec2<f32>(gt[(a * t + last) * 2u], gt[(a * t + last) * 2u + 1u]);
    var dist: array<f32, 24>;
    for (var m = 0u; m < k; m++) {
        let w = to_world(a, off_at(a, m, last));
        dist[m] = sqrt((w.x - g.x) * (w.x - g.x) + (w.y - g.y) * (w.y - g.y));
    }
    var kh = 0u;
    for (var m = 1u; m < k; m++) {
        if dist[m] < dist[kh] {
            kh = m;
        }
    }
    var cls_sum = 0.0;
    var num_cls = 0u;
    var mask = 0u;
    if dist[kh] < P.cls_th {
        for (var m = 0u; m < k; m++) {
            if dist[m] - dist[kh] > P.cls_ignore {
                let margin = cls[a * k + kh] - cls[a * k + m];
                if margin < P.mgn {
                    cls_sum = cls_sum + (P.mgn - margin);
                    num_cls += 1u;
                    mask |= 1u << m;
                }
            }
        }
    }
    var reg_sum = 0.0;
    var num_reg = 0u;
    for (var ti = 0u; ti < t; ti++) {
        if has[a * t + ti] > 0.0 {
            num_reg += 1u;
            let w = to_world(a, off_at(a, kh, ti));
            for (var j = 0u; j < 2u; j++) {
                let d = abs(w[j] - gt[(a * t + ti) * 2u + j]);
                var l = d - 0.5;
                if d < 1.0 {
                    l = 0.5 * d * d;
                }
                reg_sum = reg_sum + l;
            }
        }
    }
    part_out[4u * a] = cls_sum;
    part_out[4u * a + 1u] = f32(num_cls);
    part_out[4u * a + 2u] = reg_sum;
    part_out[4u * a + 3u] = f32(num_reg);
    info_out[a] = kh | (mask << 8u);
}

var<workgroup> red: array<vec4<f32>, WG>;

// One workgroup: thread j sums actors j, j + 256, … in order; then a fixed tree.
@compute @workgroup_size(WG, 1, 1)
fn pred_loss_reduce(@builtin(local_invocation_index) lid: u32) {
    var s = vec4<f32>(0.0);
    for (var a = lid; a < P.n; a += WG) {
        s = s + vec4<f32>(part[4u * a], part[4u * a + 1u], part[4u * a + 2u], part[4u * a + 3u]);
    }
    red[lid] = s;
    workgroupBarrier();
    for (var st = WG / 2u; st > 0u; st = st / 2u) {
        if lid < st {
            red[lid] = red[lid] + red[lid + st];
        }
        workgroupBarrier();
    }
    if lid == 0u {
        let r = red[0];
        terms_out[0] = P.cls_coef * r.x;
        terms_out[1] = r.y;
        terms_out[2] = P.reg_coef * r.z;
        terms_out[3] = r.w;
        terms_out[4] = P.cls_coef / (r.y + 1e-10);
        terms_out[5] = P.reg_coef / (r.w + 1e-10);
        terms_out[6] = 0.0;
        terms_out[7] = 0.0;
    }
}

// d_cls[N, K]: −scale on the positive mode and +scale on each violator, in mode order.
@compute @workgroup_size(WG, 1, 1)
fn pred_loss_grad_cls(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let a = gidx(wid, nwg, lid);
    if a >= P.n {
        return;
    }
    let k = P.k;
    var d: array<f32, 24>;
    for (var m = 0u; m < k; m++) {
        d[m] = 0.0;
    }
    let inf = info[a];
    if inf != NONE {
        let kh = inf & 255u;
        let mask = inf >> 8u;
        let s = terms[4];
        for (var m = 0u; m < k; m++) {
            if (mask & (1u << m)) != 0u {
                d[kh] = d[kh] - s;
                d[m] = d[m] + s;
            }
        }
    }
    for (var m = 0u; m < k; m++) {
        d_cls[a * k + m] = d[m];
    }
}

// d_off[N, K·T·2], one thread per (actor, mode, step): SmoothL1 gradient of the positive mode
// in world coordinates, rotated back (d local = d world · Rᵀ).
@compute @workgroup_size(WG, 1, 1)
fn pred_loss_grad_off(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = gidx(wid, nwg, lid);
    let t = P.t;
    let k = P.k;
    if i >= P.n * k * t {
        return;
    }
    let a = i / (k * t);
    let m = (i / t) % k;
    let ti = i % t;
    let inf = info[a];
    var r = vec2<f32>(0.0, 0.0);
    if inf != NONE && (inf & 255u) == m && has[a * t + ti] > 0.0 {
        let w = to_world(a, off_at(a, m, ti));
        let s = terms[5];
        var dw: vec2<f32>;
        for (var j = 0u; j < 2u; j++) {
            let d = w[j] - gt[(a * t + ti) * 2u + j];
            var g = sign(d);
            if abs(d) < 1.0 {
                g = d;
            }
            dw[j] = g * s;
        }
        let fb = 6u * a;
        r = vec2<f32>(dw.x * frames[fb] + dw.y * frames[fb + 1u], dw.x * frames[fb + 2u] + dw.y * frames[fb + 3u]);
    }
    d_off[2u * i] = r.x;
    d_off[2u * i + 1u] = r.y;
}
