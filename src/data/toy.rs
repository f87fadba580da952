//! Small random scenarios for tests and benchmarks: structurally valid (chains of lane nodes
//! with pre/suc edges, dilations, some left/right links) but not a realistic world; the
//! synthetic road world lives in `synthetic`.

use super::{EdgeList, Scenario};
use crate::config::ModelConfig;
use rand::{Rng, SeedableRng};

/// A random scenario with `n_actors` actors and `n_lanes` straight-ish lanes of
/// `nodes_per_lane` nodes each, within a 60 m square so that every Att stage has pairs.
pub fn toy_scenario(
    seed: u64,
    n_actors: usize,
    n_lanes: usize,
    nodes_per_lane: usize,
    cfg: &ModelConfig,
) -> Scenario {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (to, tp) = (cfg.obs_steps, cfg.pred_steps);
    let mut s = Scenario {
        id: format!("toy-{seed}"),
        city: "TOY".into(),
        num_actors: n_actors,
        obs_steps: to,
        pred_steps: tp,
        theta: rng.gen_range(-3.0..3.0),
        orig: [rng.gen_range(-500.0..500.0), rng.gen_range(-500.0..500.0)],
        ..Default::default()
    };
    let (c, sn) = (s.theta.cos() as f32, s.theta.sin() as f32);
    s.rot = [c, -sn, sn, c];
    for a in 0..n_actors {
        // Actor 0 fully observed; others have a random valid suffix of their past.
        let start = if a == 0 { 0 } else { rng.gen_range(0..to) };
        let (vx, vy) = (rng.gen_range(-2.0f32..2.0), rng.gen_range(-2.0f32..2.0));
        for t in 0..to {
            if t < start {
                s.feats.extend_from_slice(&[0.0, 0.0, 0.0]);
            } else if t == start {
                s.feats.extend_from_slice(&[0.0, 0.0, 1.0]);
            } else {
                s.feats.extend_from_slice(&[
                    vx + rng.gen_range(-0.2..0.2),
                    vy + rng.gen_range(-0.2..0.2),
                    1.0,
                ]);
            }
        }
        let ctr = if a == 0 {
            [0.0, 0.0]
        } else {
            [rng.gen_range(-30.0..30.0), rng.gen_range(-30.0..30.0)]
        };
        s.ctrs.extend_from_slice(&ctr);
        // Futures: actor 1 has none, actor 2 only its first step, others a random valid prefix.
        let valid = match a {
            1 => 0,
            2 => 1,
            _ => rng.gen_range(tp / 2..=tp),
        };
        for t in 0..tp {
            if t < valid {
                let lx = ctr[0] + vx * 0.5 * (t + 1) as f32;
                let ly = ctr[1] + vy * 0.5 * (t + 1) as f32;
                // world = local · R + orig
                s.gt_preds.push(lx * s.rot[0] + ly * s.rot[2] + s.orig[0]);
                s.gt_preds.push(lx * s.rot[1] + ly * s.rot[3] + s.orig[1]);
                s.has_preds.push(1);
            } else {
                s.gt_preds.extend_from_slice(&[0.0, 0.0]);
                s.has_preds.push(0);
            }
        }
    }
    let g = &mut s.graph;
    let m = n_lanes * nodes_per_lane;
    g.num_nodes = m;
    let mut scale0_pre = EdgeList::default();
    for l in 0..n_lanes {
        let (x0, y0) = (rng.gen_range(-35.0f32..35.0), rng.gen_range(-35.0f32..35.0));
        let (dx, dy) = (rng.gen_range(-2.0f32..2.0), rng.gen_range(-2.0f32..2.0));
        let turn = rng.gen_range(0..3);
        let ctl = rng.gen_bool(0.3) as u8 as f32;
        let inter = rng.gen_bool(0.3) as u8 as f32;
        for k in 0..nodes_per_lane {
            g.ctrs
                .extend_from_slice(&[x0 + dx * k as f32, y0 + dy * k as f32]);
            g.feats.extend_from_slice(&[dx, dy]);
            g.turn
                .extend_from_slice(&[(turn == 1) as u8 as f32, (turn == 2) as u8 as f32]);
            g.control.push(ctl);
            g.intersect.push(inter);
            g.lane_idcs.push(l as u32);
            let id = (l * nodes_per_lane + k) as u32;
            if k > 0 {
                scale0_pre.push(id, id - 1);
            }
        }
        g.lane_ids.push(l as i64 + 1000);
        // Chain lane l after lane l−1 now and then.
        if l > 0 && rng.gen_bool(0.5) {
            let first = (l * nodes_per_lane) as u32;
            scale0_pre.push(first, first - 1);
        }
    }
    // Dilations by repeated composition (exactly 2^k hops).
    let mut pre = vec![scale0_pre];
    for k in 1..cfg.num_scales {
        let prev = &pre[k - 1];
        let mut next = EdgeList::default();
        let mut seen = std::collections::BTreeSet::new();
        for (&u, &v) in prev.u.iter().zip(&prev.v) {
            for (&u2, &v2) in prev.u.iter().zip(&prev.v) {
                if u2 == v && seen.insert((u, v2)) {
                    next.push(u, v2);
                }
            }
        }
        pre.push(next);
    }
    g.suc = pre
        .iter()
        .map(|e| EdgeList {
            u: e.v.clone(),
            v: e.u.clone(),
        })
        .collect();
    g.pre = pre;
    // Some left/right links; node 0 keeps none (an unlinked node).
    for u in 1..m as u32 {
        if rng.gen_bool(0.2) {
            g.left.push(u, rng.gen_range(0..m as u32));
        }
        if rng.gen_bool(0.2) {
            g.right.push(u, rng.gen_range(0..m as u32));
        }
    }
    s
}
