//! LaneGCN forward pass, written once against `Backend` and read as the spec reads:
//! ActorNet → MapNet → A2M → M2M → M2A → A2A → PredNet. The backward is the tape's.

use super::batch_tables::{BatchTables, PairIdx};
use super::params::{arena_order, relation_keys, ParamSet};
use super::tape::{DevCsr, Tape, Var};
use crate::backend::{Backend, LossInputs, LossParams};
use crate::config::{LossConfig, ModelConfig};
use crate::data::batch::{Batch, Pairs};

/// Att pairs on the device, over the *active* targets and contexts only (those in at least
/// one pair): the per-target query, the q- and z-parts of the 384-wide linear and W₂ are
/// computed for active rows alone, which for A2M (most lane nodes have no actor within the
/// radius) and M2A (most nodes are no actor's context) removes most of the block's GEMM work.
pub struct DevPairs<B: Backend> {
    pub num: usize,
    /// [P, 2] target − context centres.
    pub dist: B::T,
    /// Pair p's target and context as positions among the active targets / contexts.
    pub tgt: B::I,
    pub ctx: B::I,
    /// Active targets: row k gathers target `active_tgt[k]`; and its transpose (row t of all
    /// targets holds k where t is active, nothing otherwise).
    pub sel_tgt: DevCsr<B>,
    pub sel_tgt_t: DevCsr<B>,
    /// Active contexts, the same way.
    pub sel_ctx: DevCsr<B>,
    pub sel_ctx_t: DevCsr<B>,
    /// Per-active-target sum of pair rows (rows = active targets, pair ids in list order).
    pub sum_by_tgt: DevCsr<B>,
    /// Per-active-context sum of pair rows.
    pub sum_by_ctx: DevCsr<B>,
    /// Pair p gathers active target row tgt[p] (the transpose of `sum_by_tgt`).
    pub gather_tgt: DevCsr<B>,
}

/// A batch uploaded to a backend.
pub struct DevBatch<B: Backend> {
    pub num_actors: usize,
    pub num_nodes: usize,
    pub actor_feats: B::T,
    pub actor_ctrs: B::T,
    pub node_ctrs: B::T,
    pub node_feats: B::T,
    pub node_meta: B::T,
    /// LaneConv relations (pre/suc per scale, left, right) in the backend's form.
    pub rels: B::R,
    pub a2m: DevPairs<B>,
    pub m2a: DevPairs<B>,
    pub a2a: DevPairs<B>,
    pub loss: LossInputs<B::T>,
}

fn dev_csr<B: Backend>(up: &[B::I], (o, i, rows): (usize, usize, usize)) -> DevCsr<B> {
    (up[o].clone(), up[i].clone(), rows)
}

fn dev_pairs<B: Backend>(
    p: &Pairs,
    dist: B::T,
    up: &[B::I],
    (tgt, ctx, c): PairIdx,
) -> DevPairs<B> {
    DevPairs {
        num: p.len(),
        dist,
        tgt: up[tgt].clone(),
        ctx: up[ctx].clone(),
        sel_tgt: dev_csr::<B>(up, c[0]),
        sel_tgt_t: dev_csr::<B>(up, c[1]),
        sel_ctx: dev_csr::<B>(up, c[2]),
        sel_ctx_t: dev_csr::<B>(up, c[3]),
        sum_by_tgt: dev_csr::<B>(up, c[4]),
        sum_by_ctx: dev_csr::<B>(up, c[5]),
        gather_tgt: dev_csr::<B>(up, c[6]),
    }
}

impl<B: Backend> DevBatch<B> {
    /// The batch on the backend, its tables built here (`BatchTables::new`) and uploaded
    /// with it: a convenience for tests and tools. Training, evaluation and the bench build
    /// the tables on the data workers and call `upload_tables`.
    pub fn upload(be: &mut B, b: &Batch, cfg: &ModelConfig) -> Self {
        let tables = BatchTables::new(b, cfg, &be.table_layout());
        Self::upload_tables(be, b, &tables, cfg)
    }

    /// The batch on the backend with its prepared tables: features, ground truth, pair
    /// distances, the pairs' index lists and the LaneConv tables in one upload
    /// (`TensorOps::upload_batch`: one write on the GPU), the relations as views of it.
    pub fn upload_tables(be: &mut B, b: &Batch, tables: &BatchTables, cfg: &ModelConfig) -> Self {
        assert_eq!(
            tables.layout,
            be.table_layout(),
            "batch tables built for another table layout than {}'s",
            be.name()
        );
        let (n, m) = (b.num_actors(), b.num_nodes());
        let t = cfg.obs_steps;
        let tp = cfg.pred_steps;
        let sizes = [&b.a2m, &b.m2a, &b.a2a].map(|p| [p.len(), 2]);
        let shapes: [&[usize]; 9] = [
            &[n, t, 3],
            &[n, 2],
            &[m, 2],
            &[m, 2],
            &[m, 4],
            &[n, 2],
            &[n, 6],
            &[n, tp, 2],
            &[n, tp],
        ];
        let data: [&[f32]; 9] = [
            &b.actor_feats,
            &b.actor_ctrs,
            &b.node_ctrs,
            &b.node_feats,
            &b.node_meta,
            &b.actor_ctrs,
            &b.frames,
            &b.gt,
            &b.has,
        ];
        let mut tensors: Vec<(&[f32], &[usize])> = data.into_iter().zip(shapes).collect();
        if let Some(d) = &tables.dist {
            tensors.extend(
                d.iter()
                    .map(|v| v.as_slice())
                    .zip(sizes.iter().map(|s| &s[..])),
            );
        }
        let (idx, lanes_at) = tables.lists(b);
        let (mut ts, up) = be.upload_batch(&tensors, &idx);
        let rels = be.lane_relations_from(&tables.lanes, &up[lanes_at..]);
        // An f64 backend keeps the distances whole (the CPU: there is no device write to save).
        let dists: Vec<B::T> = match tables.dist {
            Some(_) => ts.split_off(9),
            None => [&b.a2m, &b.m2a, &b.a2a]
                .iter()
                .zip(&sizes)
                .map(|(p, s)| be.upload_f64(&p.dist, s))
                .collect(),
        };
        let [d_a2m, d_m2a, d_a2a]: [B::T; 3] = dists
            .try_into()
            .unwrap_or_else(|_| unreachable!("three pair distances"));
        let [actor_feats, actor_ctrs, node_ctrs, node_feats, node_meta, ctrs, frames, gt, has]: [B::T; 9] =
            ts.try_into().unwrap_or_else(|_| unreachable!("nine tensors uploaded"));
        let pi = tables.pairs;
        DevBatch {
            num_actors: n,
            num_nodes: m,
            actor_feats,
            actor_ctrs,
            node_ctrs,
            node_feats,
            node_meta,
            rels,
            a2m: dev_pairs(&b.a2m, d_a2m, &up, pi[0]),
            m2a: dev_pairs(&b.m2a, d_m2a, &up, pi[1]),
            a2a: dev_pairs(&b.a2a, d_a2a, &up, pi[2]),
            loss: LossInputs {
                ctrs,
                frames,
                gt,
                has,
            },
        }
    }
}

/// Parameters resident on a backend, by index of the `ParamSet`.
pub struct LaneGcn<B: Backend> {
    pub cfg: ModelConfig,
    pub names: Vec<String>,
    pub params: Vec<B::T>,
    index: std::collections::HashMap<String, usize>,
    /// The placement of the parameters in the optimizer's arenas (`arena_order`).
    order: Vec<usize>,
}

/// The tape of one forward pass and the handles of its outputs.
pub struct Forward<B: Backend> {
    pub tape: Tape<B>,
    /// [N, K·T·2] regressed offsets (agent frame, before the actor centre is added), modes unsorted.
    pub off: Var,
    /// [N, K] raw scores, modes unsorted.
    pub cls: Var,
    /// Intermediates: actor_net.out, map_net.out, a2m.out, m2m.out, m2a.out, a2a.out.
    pub stages: Vec<(&'static str, Var)>,
}

impl<B: Backend> LaneGcn<B> {
    /// The parameters of `ps` on the backend, as views of one arena in `arena_order`.
    pub fn new(be: &mut B, cfg: &ModelConfig, ps: &ParamSet) -> Self {
        let data: Vec<&[f32]> = ps.values.iter().map(|v| v.as_slice()).collect();
        let order = arena_order(&ps.names, cfg);
        let params = be.upload_arena(&data, &ps.shapes, &order);
        LaneGcn {
            order,
            cfg: cfg.clone(),
            names: ps.names.clone(),
            params,
            index: ps
                .names
                .iter()
                .enumerate()
                .map(|(i, n)| (n.clone(), i))
                .collect(),
        }
    }

    /// The placement of the parameters in the optimizer's arenas (see `params::arena_order`).
    pub fn arena_order(&self) -> Vec<usize> {
        self.order.clone()
    }

    /// Download the parameters into a host `ParamSet`.
    pub fn to_param_set(&self, be: &mut B, like: &ParamSet) -> ParamSet {
        let mut out = like.clone();
        for (i, t) in self.params.iter().enumerate() {
            out.values[i] = be.download(t);
        }
        out
    }

    fn p(&self, t: &mut Tape<B>, name: &str) -> Var {
        let i = *self
            .index
            .get(name)
            .unwrap_or_else(|| panic!("model parameter `{name}` is not defined"));
        t.param(i, self.params[i].clone())
    }

    /// Plain linear: `{p}.weight` (+ `{p}.bias`).
    fn linear(&self, be: &mut B, t: &mut Tape<B>, p: &str, x: Var, bias: bool) -> Var {
        let w = self.p(t, &format!("{p}.weight"));
        let b = bias.then(|| self.p(t, &format!("{p}.bias")));
        t.linear(be, x, w, b)
    }
    /// Linear with bias, then ReLU, in one op (the ReLU in the product's epilogue).
    fn linear_relu(&self, be: &mut B, t: &mut Tape<B>, p: &str, x: Var) -> Var {
        let w = self.p(t, &format!("{p}.weight"));
        let b = self.p(t, &format!("{p}.bias"));
        t.linear_relu(be, x, w, Some(b))
    }
    /// GroupNorm(1) with affine `{p}.weight`/`{p}.bias`, optional ReLU.
    fn gn(&self, be: &mut B, t: &mut Tape<B>, p: &str, x: Var, relu: bool) -> Var {
        self.gn_add(be, t, p, x, None, relu)
    }
    /// GN, then `+ res`, then (ReLU): the end of a residual block, in one kernel.
    fn gn_add(
        &self,
        be: &mut B,
        t: &mut Tape<B>,
        p: &str,
        x: Var,
        res: Option<Var>,
        relu: bool,
    ) -> Var {
        let g = self.p(t, &format!("{p}.weight"));
        let b = self.p(t, &format!("{p}.bias"));
        t.group_norm_add(be, x, g, b, res, relu)
    }
    /// `Lin`: linear without bias → GN → (ReLU).
    fn lin(&self, be: &mut B, t: &mut Tape<B>, p: &str, x: Var, relu: bool) -> Var {
        self.lin_add(be, t, p, x, None, relu)
    }
    /// `Lin`, then `+ res`, then (ReLU).
    fn lin_add(
        &self,
        be: &mut B,
        t: &mut Tape<B>,
        p: &str,
        x: Var,
        res: Option<Var>,
        relu: bool,
    ) -> Var {
        let h = self.linear(be, t, &format!("{p}.linear"), x, false);
        self.gn_add(be, t, &format!("{p}.norm"), h, res, relu)
    }
    /// LinearRes(C): linear → GN → ReLU → linear → GN, + x, ReLU.
    fn linear_res(&self, be: &mut B, t: &mut Tape<B>, p: &str, x: Var) -> Var {
        let h = self.linear(be, t, &format!("{p}.linear1"), x, false);
        let h = self.gn(be, t, &format!("{p}.norm1"), h, true);
        let h = self.linear(be, t, &format!("{p}.linear2"), h, false);
        self.gn_add(be, t, &format!("{p}.norm2"), h, Some(x), true)
    }
    /// Res1d on [N, T, C]: conv → GN → ReLU → conv → GN, + shortcut, ReLU.
    fn res1d(&self, be: &mut B, t: &mut Tape<B>, p: &str, x: Var, stride: usize) -> Var {
        let w1 = self.p(t, &format!("{p}.conv1.weight"));
        let h = t.conv1d(be, x, w1, stride);
        let h = self.gn(be, t, &format!("{p}.bn1"), h, true);
        let w2 = self.p(t, &format!("{p}.conv2.weight"));
        let h = t.conv1d(be, h, w2, 1);
        let sc = if self.index.contains_key(&format!("{p}.downsample.0.weight")) {
            let wd = self.p(t, &format!("{p}.downsample.0.weight"));
            let s = t.conv1d(be, x, wd, stride);
            self.gn(be, t, &format!("{p}.downsample.1"), s, false)
        } else {
            x
        };
        self.gn_add(be, t, &format!("{p}.bn2"), h, Some(sc), true)
    }

    fn actor_net(&self, be: &mut B, t: &mut Tape<B>, x: Var) -> Var {
        let mut outs = Vec::new();
        let mut h = x;
        for g in 0..self.cfg.actor_widths.len() {
            let stride = if g > 0 { 2 } else { 1 };
            h = self.res1d(be, t, &format!("actor_net.groups.{g}.0"), h, stride);
            h = self.res1d(be, t, &format!("actor_net.groups.{g}.1"), h, 1);
            outs.push(h);
        }
        // lateral_g(x) [+ res]: the lateral's GroupNorm takes the upsampled coarser level as
        // its fused residual.
        let lateral = |s: &Self, be: &mut B, t: &mut Tape<B>, g: usize, x: Var, res| {
            let w = s.p(t, &format!("actor_net.lateral.{g}.conv.weight"));
            let y = t.conv1d(be, x, w, 1);
            s.gn_add(be, t, &format!("actor_net.lateral.{g}.norm"), y, res, false)
        };
        let last = outs.len() - 1;
        let mut o = lateral(self, be, t, last, outs[last], None);
        for g in (0..last).rev() {
            let mut up = t.upsample2(be, o);
            // An odd length (AV2: 50 → 25 → 13 steps) upsamples to one step more than the
            // lateral has: keep the first steps, which sit on the same half-pixel grid as in
            // the even case (AV1's 20 → 10 → 5 never needs this). The lateral conv keeps the
            // length of its input.
            let (lu, ll) = (be.shape(t.val(up))[1], be.shape(t.val(outs[g]))[1]);
            if lu != ll {
                let (n, c) = (be.shape(t.val(up))[0], be.shape(t.val(up))[2]);
                let flat = t.reshape(be, up, &[n, lu * c]);
                let keep = t.split(be, flat, &[ll * c, (lu - ll) * c])[0];
                up = t.reshape(be, keep, &[n, ll, c]);
            }
            o = lateral(self, be, t, g, outs[g], Some(up));
        }
        let o = self.res1d(be, t, "actor_net.output", o, 1);
        t.last_step(be, o)
    }

    /// Four LaneConv residual blocks (`{p}` = map_net.fuse or m2m.fuse).
    fn lane_blocks(&self, be: &mut B, t: &mut Tape<B>, p: &str, x: Var, bt: &DevBatch<B>) -> Var {
        let keys = relation_keys(self.cfg.num_scales);
        let mut feat = x;
        for i in 0..self.cfg.num_lane_blocks {
            let mut ws = vec![self.p(t, &format!("{p}.ctr.{i}.weight"))];
            for k in &keys {
                ws.push(self.p(t, &format!("{p}.{k}.{i}.weight")));
            }
            let y = t.lane_conv(be, feat, &ws, &bt.rels);
            let y = self.gn(be, t, &format!("{p}.norm.{i}"), y, true);
            feat = self.lin_add(be, t, &format!("{p}.ctr2.{i}"), y, Some(feat), true);
        }
        feat
    }

    /// The Att block: targets x[T, C], context z[Cn, C], pairs within the radius.
    fn att(&self, be: &mut B, t: &mut Tape<B>, p: &str, x: Var, z: Var, pr: &DevPairs<B>) -> Var {
        let dist = t.input(pr.dist.clone());
        let d = self.linear_relu(be, t, &format!("{p}.dist.0"), dist);
        let d = self.lin(be, t, &format!("{p}.dist.2"), d, true);
        // Query and the q/z parts for the active targets / contexts only (see DevPairs).
        let xa = t.gather(be, x, &pr.sel_tgt, &pr.sel_tgt_t);
        let za = t.gather(be, z, &pr.sel_ctx, &pr.sel_ctx_t);
        let q = self.lin(be, t, &format!("{p}.query"), xa, true);
        // The 384-wide linear on [d; q; z], with its q and z parts applied per node: each
        // part's product reads its column block of the weight in place.
        let w = self.p(t, &format!("{p}.ctx.0.linear.weight"));
        let [dd, qq, zz]: [Var; 3] = t
            .linear_blocks(be, &[d, q, za], w)
            .try_into()
            .unwrap_or_else(|_| unreachable!("three blocks"));
        let h = t.pair_add(
            be,
            dd,
            qq,
            &pr.tgt,
            zz,
            &pr.ctx,
            &pr.sum_by_tgt,
            &pr.sum_by_ctx,
        );
        let h = self.gn(be, t, &format!("{p}.ctx.0.norm"), h, true);
        // W₂ is linear, so it is applied once per target after the per-target sum.
        let s = t.gather(be, h, &pr.sum_by_tgt, &pr.gather_tgt);
        let msg = self.linear(be, t, &format!("{p}.ctx.1"), s, false);
        let msg = t.gather(be, msg, &pr.sel_tgt_t, &pr.sel_tgt);
        let a = self.linear(be, t, &format!("{p}.agt"), x, false);
        let a = t.add(be, a, msg, false);
        let y = self.gn(be, t, &format!("{p}.norm"), a, true);
        self.lin_add(be, t, &format!("{p}.linear"), y, Some(x), true)
    }

    /// Forward pass over a batch; records everything the backward needs.
    pub fn forward(&self, be: &mut B, bt: &DevBatch<B>) -> Forward<B> {
        self.forward_with_dest(be, bt, None)
    }

    /// Forward pass with the AttDest input `e` [N·K, 2] given instead of computed from this
    /// pass's endpoints. The endpoints are detached, so this is how a finite-difference check
    /// holds them fixed.
    pub fn forward_with_dest(
        &self,
        be: &mut B,
        bt: &DevBatch<B>,
        dest: Option<&B::T>,
    ) -> Forward<B> {
        self.forward_impl(be, bt, dest, None)
    }

    /// Forward pass that also times each stage (ActorNet, MapNet, A2M, M2M, M2A, A2A, header),
    /// syncing the backend at every stage boundary: seconds per stage, in order.
    pub fn forward_profiled(
        &self,
        be: &mut B,
        bt: &DevBatch<B>,
    ) -> (Forward<B>, Vec<(&'static str, f64)>) {
        let mut marks = vec![("start", std::time::Instant::now())];
        be.sync();
        marks[0].1 = std::time::Instant::now();
        let fw = self.forward_impl(be, bt, None, Some(&mut marks));
        let times = marks
            .windows(2)
            .map(|w| (w[1].0, (w[1].1 - w[0].1).as_secs_f64()))
            .collect();
        (fw, times)
    }

    fn forward_impl(
        &self,
        be: &mut B,
        bt: &DevBatch<B>,
        dest: Option<&B::T>,
        mut marks: Option<&mut Vec<(&'static str, std::time::Instant)>>,
    ) -> Forward<B> {
        let mut mark = |be: &mut B, name: &'static str| {
            if let Some(m) = marks.as_mut() {
                be.sync();
                m.push((name, std::time::Instant::now()));
            }
        };
        let mut t = Tape::new();
        let tt = &mut t;
        let cfg = &self.cfg;
        let mut stages = Vec::new();

        // ActorNet.
        let feats = tt.input(bt.actor_feats.clone());
        let actors = self.actor_net(be, tt, feats);
        stages.push(("actor_net.out", actors));
        mark(be, "actor_net");

        // MapNet.
        let ctrs = tt.input(bt.node_ctrs.clone());
        let segs = tt.input(bt.node_feats.clone());
        let a = self.linear_relu(be, tt, "map_net.input.0", ctrs);
        let a = self.lin(be, tt, "map_net.input.2", a, false);
        let s = self.linear_relu(be, tt, "map_net.seg.0", segs);
        let x = self.lin_add(be, tt, "map_net.seg.2", s, Some(a), true);
        let nodes = self.lane_blocks(be, tt, "map_net.fuse", x, bt);
        stages.push(("map_net.out", nodes));
        mark(be, "map_net");

        // A2M.
        let meta = tt.input(bt.node_meta.clone());
        let nm = tt.concat(be, &[nodes, meta]);
        let mut nodes = self.lin(be, tt, "a2m.meta", nm, true);
        for j in 0..cfg.num_att_blocks {
            nodes = self.att(be, tt, &format!("a2m.att.{j}"), nodes, actors, &bt.a2m);
        }
        stages.push(("a2m.out", nodes));
        mark(be, "a2m");
        // M2M.
        let nodes = self.lane_blocks(be, tt, "m2m.fuse", nodes, bt);
        stages.push(("m2m.out", nodes));
        mark(be, "m2m");
        // M2A.
        let mut actors = actors;
        for j in 0..cfg.num_att_blocks {
            actors = self.att(be, tt, &format!("m2a.att.{j}"), actors, nodes, &bt.m2a);
        }
        stages.push(("m2a.out", actors));
        mark(be, "m2a");
        // A2A.
        for j in 0..cfg.num_att_blocks {
            actors = self.att(be, tt, &format!("a2a.att.{j}"), actors, actors, &bt.a2a);
        }
        stages.push(("a2a.out", actors));
        mark(be, "a2a");

        // PredNet: K regression heads, then AttDest scores on the detached endpoints.
        let k = cfg.num_modes;
        let (mut hs, mut ws, mut bs) = (Vec::new(), Vec::new(), Vec::new());
        for m in 0..k {
            hs.push(self.linear_res(be, tt, &format!("pred_net.pred.{m}.0"), actors));
            ws.push(self.p(tt, &format!("pred_net.pred.{m}.1.weight")));
            bs.push(self.p(tt, &format!("pred_net.pred.{m}.1.bias")));
        }
        // Each head's product writes its column block of `off`.
        let off = tt.linear_heads(be, &hs, &ws, &bs);
        let e = match dest {
            Some(e) => e.clone(),
            None => be.dest_offsets(tt.val(off), &bt.actor_ctrs, k),
        };
        let e = tt.input(e);
        let d = self.linear_relu(be, tt, "pred_net.att_dest.dist.0", e);
        let d = self.lin(be, tt, "pred_net.att_dest.dist.2", d, true);
        let rep = tt.repeat_rows(be, actors, k);
        let f = tt.concat(be, &[d, rep]);
        let f = self.lin(be, tt, "pred_net.att_dest.agt", f, true);
        let c = self.linear_res(be, tt, "pred_net.cls.0", f);
        let c = self.linear(be, tt, "pred_net.cls.1", c, true);
        let cls = tt.reshape(be, c, &[bt.num_actors, k]);
        mark(be, "header");
        Forward {
            tape: t,
            off,
            cls,
            stages,
        }
    }

    /// Loss terms and parameter gradients of one batch: (terms[4], grads by parameter index).
    pub fn loss_and_grads(
        &self,
        be: &mut B,
        bt: &DevBatch<B>,
        lc: &LossConfig,
    ) -> (B::T, Vec<B::T>, Forward<B>) {
        self.loss_and_grads_into(be, bt, lc, None)
    }

    /// `loss_and_grads` with the gradients written into `dests` (the backend's gradient
    /// arena, `Backend::grad_arena`) where the backend can.
    pub fn loss_and_grads_into(
        &self,
        be: &mut B,
        bt: &DevBatch<B>,
        lc: &LossConfig,
        dests: Option<&[B::T]>,
    ) -> (B::T, Vec<B::T>, Forward<B>) {
        self.loss_and_grads_seeded(be, bt, lc, dests, |_, _, d_off, d_cls| (d_off, d_cls))
    }

    /// `loss_and_grads_into` with `seed(be, terms, d_off, d_cls)` choosing the loss gradients
    /// the backward starts from: the data-parallel step rescales them to the global batch
    /// (`dist::step::loss_and_grads_ranks`).
    pub fn loss_and_grads_seeded(
        &self,
        be: &mut B,
        bt: &DevBatch<B>,
        lc: &LossConfig,
        dests: Option<&[B::T]>,
        seed: impl FnOnce(&mut B, &B::T, B::T, B::T) -> (B::T, B::T),
    ) -> (B::T, Vec<B::T>, Forward<B>) {
        let fw = self.forward(be, bt);
        let lp = loss_params(&self.cfg, lc);
        let (terms, d_off, d_cls) =
            be.pred_loss(fw.tape.val(fw.off), fw.tape.val(fw.cls), &bt.loss, &lp);
        let (d_off, d_cls) = seed(be, &terms, d_off, d_cls);
        let seeds = vec![(fw.off, d_off), (fw.cls, d_cls)];
        let dests: Vec<Option<B::T>> = match dests {
            Some(d) => d.iter().cloned().map(Some).collect(),
            None => (0..self.params.len()).map(|_| None).collect(),
        };
        let g = fw.tape.backward_into(be, seeds, &dests);
        let grads = self.complete_grads_into(be, g, &dests);
        (terms, grads, fw)
    }

    /// One gradient per parameter from the tape's backward: zeros where none arrived.
    pub fn complete_grads(&self, be: &mut B, g: Vec<Option<B::T>>) -> Vec<B::T> {
        let none: Vec<Option<B::T>> = (0..self.params.len()).map(|_| None).collect();
        self.complete_grads_into(be, g, &none)
    }

    /// `complete_grads`, where a parameter without a gradient takes its (zeroed)
    /// destination when it has one.
    fn complete_grads_into(
        &self,
        be: &mut B,
        g: Vec<Option<B::T>>,
        dests: &[Option<B::T>],
    ) -> Vec<B::T> {
        g.into_iter()
            .zip(&self.params)
            .zip(dests)
            .map(|((g, p), d)| {
                g.or_else(|| d.clone()).unwrap_or_else(|| {
                    let s = be.shape(p).to_vec();
                    be.zeros(&s)
                })
            })
            .collect()
    }
}

pub fn loss_params(cfg: &ModelConfig, lc: &LossConfig) -> LossParams {
    LossParams {
        num_modes: cfg.num_modes,
        pred_steps: cfg.pred_steps,
        cls_coef: lc.cls_coef,
        reg_coef: lc.reg_coef,
        mgn: lc.mgn,
        cls_th: lc.cls_th,
        cls_ignore: lc.cls_ignore,
    }
}

/// Most A2A pairs one scene may bring. A2A pairs grow with the square of the actor count
/// (every actor pair within `a2a_radius`), and each holds several channel-wide rows on the
/// tape: a scene of 1,000 crowded actors needs gigabytes and aborts the process. Real scenes
/// stay far below (a few hundred actors at most, most of them far apart).
pub const MAX_SCENE_A2A_PAIRS: usize = 200_000;

/// The A2A pairs of one scene: ordered actor pairs (self included) within `radius`.
pub fn scene_a2a_pairs(s: &crate::data::Scenario, radius: f32) -> usize {
    let c = &s.ctrs;
    let r2 = radius * radius;
    let mut n = 0;
    for i in 0..s.num_actors {
        for j in 0..s.num_actors {
            let (dx, dy) = (c[2 * i] - c[2 * j], c[2 * i + 1] - c[2 * j + 1]);
            n += usize::from(dx * dx + dy * dy <= r2);
        }
    }
    n
}

/// Refuse a scene whose A2A pairs exceed [`MAX_SCENE_A2A_PAIRS`], naming it and its actor
/// count, before any memory is sized by it.
pub fn check_scene_size(s: &crate::data::Scenario, cfg: &ModelConfig) -> anyhow::Result<()> {
    // Below this many actors the pairs cannot exceed the bound: no need to count them.
    if s.num_actors * s.num_actors <= MAX_SCENE_A2A_PAIRS {
        return Ok(());
    }
    let pairs = scene_a2a_pairs(s, cfg.a2a_radius);
    if pairs > MAX_SCENE_A2A_PAIRS {
        anyhow::bail!(
            "scenario {} has {} actors with {pairs} actor pairs within model.a2a_radius {} m, \
             more than the {MAX_SCENE_A2A_PAIRS} one scene may bring (the memory of the \
             actor-to-actor block grows with their square): remove this scenario from the \
             data, or drop the actors far from the agent",
            s.id,
            s.num_actors,
            cfg.a2a_radius
        );
    }
    Ok(())
}
