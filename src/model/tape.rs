//! A tape of backend ops: the model's forward pass records each op with the values its
//! backward needs; `backward` walks the tape in reverse and applies each op's hand-derived
//! `*_backward` from the backend. Gradients of a value used several times are summed.

use crate::backend::{Backend, DxInto, TensorOps};

/// Handle of a value on the tape.
pub type Var = usize;

/// A CSR as backend index tensors: (offsets, idx, rows).
pub type DevCsr<B> = (<B as TensorOps>::I, <B as TensorOps>::I, usize);

pub enum Op<B: Backend> {
    /// An input without gradient.
    Input,
    /// Parameter number `usize` of the parameter set.
    Param(usize),
    /// y = x·wᵀ (+ b), then ReLU if `relu` (in the product's epilogue).
    Linear {
        x: Var,
        w: Var,
        b: Option<Var>,
        relu: bool,
    },
    /// Output `part` of `linear_blocks_forward(xs, w)`: x_part times the column block
    /// `part` of w (the blocks' ops are consecutive on the tape, part 0 first).
    LinearBlock {
        xs: Vec<Var>,
        w: Var,
        part: usize,
    },
    /// Heads x_j·w_jᵀ + b_j side by side in one output.
    LinearHeads {
        xs: Vec<Var>,
        ws: Vec<Var>,
        bs: Vec<Var>,
    },
    Conv1d {
        x: Var,
        w: Var,
        stride: usize,
    },
    /// y = act(GN(x)·γ + β [+ res]): the residual block's epilogue fused.
    GroupNorm {
        x: Var,
        g: Var,
        b: Var,
        res: Option<Var>,
        relu: bool,
        stats: B::T,
    },
    Relu {
        x: Var,
    },
    Add {
        a: Var,
        b: Var,
        relu: bool,
    },
    Upsample2 {
        x: Var,
    },
    LastStep {
        x: Var,
        t: usize,
    },
    /// y = gather-sum over `fwd`; the backward gathers over `bwd` (the transpose).
    Gather {
        x: Var,
        bwd: DevCsr<B>,
    },
    /// y[p] = a[p] + b[ib[p]] + c[ic[p]]; `bsum`/`csum` sum pair rows back per b/c row.
    PairAdd {
        a: Var,
        b: Var,
        c: Var,
        bsum: DevCsr<B>,
        csum: DevCsr<B>,
    },
    Concat {
        xs: Vec<Var>,
    },
    /// Column block `part` of `x` split by `widths`.
    SplitPart {
        x: Var,
        part: usize,
        widths: Vec<usize>,
    },
    RepeatRows {
        x: Var,
        k: usize,
    },
    Reshape {
        x: Var,
    },
    LaneConv {
        x: Var,
        ws: Vec<Var>,
        rels: B::R,
    },
}

pub struct Tape<B: Backend> {
    pub ops: Vec<Op<B>>,
    pub vals: Vec<B::T>,
    pub needs_grad: Vec<bool>,
}

impl<B: Backend> Default for Tape<B> {
    fn default() -> Self {
        Tape {
            ops: Vec::new(),
            vals: Vec::new(),
            needs_grad: Vec::new(),
        }
    }
}

impl<B: Backend> Tape<B> {
    pub fn new() -> Self {
        Self::default()
    }

    fn push(&mut self, op: Op<B>, val: B::T, needs_grad: bool) -> Var {
        self.ops.push(op);
        self.vals.push(val);
        self.needs_grad.push(needs_grad);
        self.vals.len() - 1
    }
    fn ng(&self, vs: &[Var]) -> bool {
        vs.iter().any(|&v| self.needs_grad[v])
    }
    pub fn val(&self, v: Var) -> &B::T {
        &self.vals[v]
    }

    pub fn input(&mut self, t: B::T) -> Var {
        self.push(Op::Input, t, false)
    }
    pub fn param(&mut self, idx: usize, t: B::T) -> Var {
        self.push(Op::Param(idx), t, true)
    }
    pub fn linear(&mut self, be: &mut B, x: Var, w: Var, b: Option<Var>) -> Var {
        let y = be.linear_forward(&self.vals[x], &self.vals[w], b.map(|b| &self.vals[b]));
        let ng = self.ng(&[x, w]) || b.is_some_and(|b| self.needs_grad[b]);
        let relu = false;
        self.push(Op::Linear { x, w, b, relu }, y, ng)
    }
    /// max(linear, 0) in one op: the ReLU in the product's epilogue. Its backward mask goes
    /// into the dx product of its consumer when that is a linear and y's only use.
    pub fn linear_relu(&mut self, be: &mut B, x: Var, w: Var, b: Option<Var>) -> Var {
        let y = be.linear_relu_forward(&self.vals[x], &self.vals[w], b.map(|b| &self.vals[b]));
        let ng = self.ng(&[x, w]) || b.is_some_and(|b| self.needs_grad[b]);
        let relu = true;
        self.push(Op::Linear { x, w, b, relu }, y, ng)
    }
    /// x_j times the column block j of w (w's columns = Σ the x_j's), w never split.
    pub fn linear_blocks(&mut self, be: &mut B, xs: &[Var], w: Var) -> Vec<Var> {
        let xt: Vec<&B::T> = xs.iter().map(|&v| &self.vals[v]).collect();
        let ys = be.linear_blocks_forward(&xt, &self.vals[w]);
        ys.into_iter()
            .enumerate()
            .map(|(part, y)| {
                let ng = self.ng(&[xs[part], w]);
                let op = Op::LinearBlock {
                    xs: xs.to_vec(),
                    w,
                    part,
                };
                self.push(op, y, ng)
            })
            .collect()
    }
    /// [x_0·w_0ᵀ + b_0, x_1·w_1ᵀ + b_1, …] side by side, no concatenation.
    pub fn linear_heads(&mut self, be: &mut B, xs: &[Var], ws: &[Var], bs: &[Var]) -> Var {
        let t = |v: &[Var]| -> Vec<&B::T> { v.iter().map(|&v| &self.vals[v]).collect() };
        let y = be.linear_heads_forward(&t(xs), &t(ws), &t(bs));
        let ng = self.ng(xs) || self.ng(ws) || self.ng(bs);
        let op = Op::LinearHeads {
            xs: xs.to_vec(),
            ws: ws.to_vec(),
            bs: bs.to_vec(),
        };
        self.push(op, y, ng)
    }
    pub fn conv1d(&mut self, be: &mut B, x: Var, w: Var, stride: usize) -> Var {
        let y = be.conv1d_forward(&self.vals[x], &self.vals[w], stride);
        let ng = self.ng(&[x, w]);
        self.push(Op::Conv1d { x, w, stride }, y, ng)
    }
    /// GroupNorm, then `+ res` if given, then ReLU if `relu`, in one kernel: the end of every
    /// residual block (`add(gn(x), res, relu)` in one pass instead of two).
    pub fn group_norm_add(
        &mut self,
        be: &mut B,
        x: Var,
        g: Var,
        b: Var,
        res: Option<Var>,
        relu: bool,
    ) -> Var {
        let (y, stats) = be.group_norm_forward(
            &self.vals[x],
            &self.vals[g],
            &self.vals[b],
            res.map(|r| &self.vals[r]),
            relu,
        );
        let ng = match res {
            Some(r) => self.ng(&[x, g, b, r]),
            None => self.ng(&[x, g, b]),
        };
        self.push(
            Op::GroupNorm {
                x,
                g,
                b,
                res,
                relu,
                stats,
            },
            y,
            ng,
        )
    }
    pub fn relu(&mut self, be: &mut B, x: Var) -> Var {
        let y = be.relu_forward(&self.vals[x]);
        let ng = self.ng(&[x]);
        self.push(Op::Relu { x }, y, ng)
    }
    pub fn add(&mut self, be: &mut B, a: Var, b: Var, relu: bool) -> Var {
        let y = be.add_forward(&self.vals[a], &self.vals[b], relu);
        let ng = self.ng(&[a, b]);
        self.push(Op::Add { a, b, relu }, y, ng)
    }
    pub fn upsample2(&mut self, be: &mut B, x: Var) -> Var {
        let y = be.upsample2_forward(&self.vals[x]);
        let ng = self.ng(&[x]);
        self.push(Op::Upsample2 { x }, y, ng)
    }
    pub fn last_step(&mut self, be: &mut B, x: Var) -> Var {
        let t = be.shape(&self.vals[x])[1];
        let y = be.last_step_forward(&self.vals[x]);
        let ng = self.ng(&[x]);
        self.push(Op::LastStep { x, t }, y, ng)
    }
    pub fn gather(&mut self, be: &mut B, x: Var, fwd: &DevCsr<B>, bwd: &DevCsr<B>) -> Var {
        let y = be.csr_gather_sum(&fwd.0, &fwd.1, fwd.2, &self.vals[x], None);
        let ng = self.ng(&[x]);
        self.push(
            Op::Gather {
                x,
                bwd: bwd.clone(),
            },
            y,
            ng,
        )
    }
    #[allow(clippy::too_many_arguments)]
    pub fn pair_add(
        &mut self,
        be: &mut B,
        a: Var,
        b: Var,
        ib: &B::I,
        c: Var,
        ic: &B::I,
        bsum: &DevCsr<B>,
        csum: &DevCsr<B>,
    ) -> Var {
        let y = be.pair_add(&self.vals[a], &self.vals[b], ib, &self.vals[c], ic);
        let ng = self.ng(&[a, b, c]);
        let op = Op::PairAdd {
            a,
            b,
            c,
            bsum: bsum.clone(),
            csum: csum.clone(),
        };
        self.push(op, y, ng)
    }
    pub fn concat(&mut self, be: &mut B, xs: &[Var]) -> Var {
        let ts: Vec<&B::T> = xs.iter().map(|&v| &self.vals[v]).collect();
        let y = be.concat_cols(&ts);
        let ng = self.ng(xs);
        self.push(Op::Concat { xs: xs.to_vec() }, y, ng)
    }
    pub fn split(&mut self, be: &mut B, x: Var, widths: &[usize]) -> Vec<Var> {
        let parts = be.split_cols(&self.vals[x], widths);
        let ng = self.ng(&[x]);
        parts
            .into_iter()
            .enumerate()
            .map(|(part, t)| {
                let op = Op::SplitPart {
                    x,
                    part,
                    widths: widths.to_vec(),
                };
                self.push(op, t, ng)
            })
            .collect()
    }
    pub fn repeat_rows(&mut self, be: &mut B, x: Var, k: usize) -> Var {
        let y = be.repeat_rows(&self.vals[x], k);
        let ng = self.ng(&[x]);
        self.push(Op::RepeatRows { x, k }, y, ng)
    }
    pub fn reshape(&mut self, be: &mut B, x: Var, shape: &[usize]) -> Var {
        let y = be.reshape(&self.vals[x], shape);
        let ng = self.ng(&[x]);
        self.push(Op::Reshape { x }, y, ng)
    }
    pub fn lane_conv(&mut self, be: &mut B, x: Var, ws: &[Var], rels: &B::R) -> Var {
        let wt: Vec<&B::T> = ws.iter().map(|&w| &self.vals[w]).collect();
        let y = be.lane_conv_forward(&self.vals[x], &wt, rels);
        let ng = self.ng(&[x]) || self.ng(ws);
        let op = Op::LaneConv {
            x,
            ws: ws.to_vec(),
            rels: rels.clone(),
        };
        self.push(op, y, ng)
    }

    /// Reverse pass from seed gradients. Returns the gradient of every `Param` by parameter
    /// index (None for parameters that received none).
    pub fn backward(
        &self,
        be: &mut B,
        seeds: Vec<(Var, B::T)>,
        num_params: usize,
    ) -> Vec<Option<B::T>> {
        let none: Vec<Option<B::T>> = (0..num_params).map(|_| None).collect();
        self.backward_into(be, seeds, &none)
    }

    /// For each value: the parameter-gradient destination its gradient may be written to
    /// directly, when it is a parameter's only use (one `Param` of that index on the tape,
    /// read by exactly one op). Other parameters' gradients are summed on the tape and
    /// placed afterwards.
    fn direct_dests(&self, dests: &[Option<B::T>], uses: &[u32]) -> Vec<Option<B::T>> {
        let n = self.vals.len();
        let mut per_param = vec![0u32; dests.len()];
        for op in &self.ops {
            if let Op::Param(p) = op {
                per_param[*p] += 1;
            }
        }
        (0..n)
            .map(|v| match &self.ops[v] {
                Op::Param(p) if uses[v] == 1 && per_param[*p] == 1 => dests[*p].clone(),
                _ => None,
            })
            .collect()
    }

    /// How many ops read each value (the parts of a split, and the blocks of one
    /// `linear_blocks`, read their shared input once).
    fn uses(&self) -> Vec<u32> {
        let mut uses = vec![0u32; self.vals.len()];
        for op in &self.ops {
            let mut used = |v: Var| uses[v] += 1;
            match op {
                Op::Input | Op::Param(_) => {}
                Op::Linear { x, w, b, .. } => {
                    used(*x);
                    used(*w);
                    b.map(&mut used);
                }
                Op::LinearBlock { xs, w, part } => {
                    used(xs[*part]);
                    if *part == 0 {
                        used(*w)
                    }
                }
                Op::LinearHeads { xs, ws, bs } => {
                    xs.iter().chain(ws).chain(bs).for_each(|&v| used(v));
                }
                Op::Conv1d { x, w, .. } => {
                    used(*x);
                    used(*w);
                }
                Op::GroupNorm { x, g, b, res, .. } => {
                    used(*x);
                    used(*g);
                    used(*b);
                    res.map(&mut used);
                }
                Op::Relu { x }
                | Op::Upsample2 { x }
                | Op::LastStep { x, .. }
                | Op::Gather { x, .. }
                | Op::RepeatRows { x, .. }
                | Op::Reshape { x } => used(*x),
                Op::Add { a, b, .. } => {
                    used(*a);
                    used(*b);
                }
                Op::PairAdd { a, b, c, .. } => {
                    used(*a);
                    used(*b);
                    used(*c);
                }
                Op::Concat { xs } => xs.iter().for_each(|&v| used(v)),
                // The parts of one split are one use of its input.
                Op::SplitPart { x, part, .. } => {
                    if *part == 0 {
                        used(*x)
                    }
                }
                Op::LaneConv { x, ws, .. } => {
                    used(*x);
                    ws.iter().for_each(|&v| used(v));
                }
            }
        }
        uses
    }

    /// `backward`, with each parameter's gradient written straight into `dests[p]` where
    /// the backend can (`Backend::write_grads_into`; the GPU's gradient arena).
    pub fn backward_into(
        &self,
        be: &mut B,
        seeds: Vec<(Var, B::T)>,
        dests: &[Option<B::T>],
    ) -> Vec<Option<B::T>> {
        let num_params = dests.len();
        let uses = self.uses();
        let direct = if dests.iter().any(Option::is_some) {
            self.direct_dests(dests, &uses)
        } else {
            (0..self.vals.len()).map(|_| None).collect()
        };
        let dest = |v: Var| direct[v].clone();
        let n = self.vals.len();
        let mut grads: Vec<Option<B::T>> = (0..n).map(|_| None).collect();
        fn acc<B: Backend>(be: &mut B, g: &mut [Option<B::T>], v: Var, d: B::T) {
            g[v] = Some(match g[v].take() {
                None => d,
                Some(old) => be.add_n(&[&old, &d]),
            });
        }
        /// Where a backward puts `v`'s gradient: nowhere if it needs none, else added into the
        /// gradient collected so far (on the GPU in the kernel's epilogue, no add dispatch),
        /// else a new tensor.
        fn dx_into<T>(g: &mut [Option<T>], v: Var, need: bool) -> DxInto<T> {
            match (need, g[v].take()) {
                (false, _) => DxInto::Skip,
                (true, None) => DxInto::New,
                (true, Some(acc)) => DxInto::Add(acc),
            }
        }
        /// The transposed gather of a gather-sum's backward, added to `v`'s gradient so far.
        fn gather_acc<B: Backend>(
            be: &mut B,
            g: &mut [Option<B::T>],
            v: Var,
            csr: &DevCsr<B>,
            dy: &B::T,
        ) -> B::T {
            let old = g[v].take();
            be.csr_gather_sum(&csr.0, &csr.1, csr.2, dy, old)
        }
        /// The gradient of a split's input from its parts' gradients (zero for parts without).
        fn join_split<B: Backend>(
            be: &mut B,
            parts: &[Option<B::T>],
            widths: &[usize],
            rows: usize,
            dest: Option<B::T>,
        ) -> B::T {
            let zs: Vec<Option<B::T>> = parts
                .iter()
                .zip(widths)
                .map(|(p, &w)| p.is_none().then(|| be.zeros(&[rows, w])))
                .collect();
            let refs: Vec<&B::T> = parts
                .iter()
                .zip(&zs)
                .map(|(p, z)| p.as_ref().or(z.as_ref()).expect("a part or its zeros"))
                .collect();
            be.write_grads_into(vec![dest]);
            be.concat_cols(&refs)
        }
        for (v, d) in seeds {
            acc(be, &mut grads, v, d);
        }
        let ng_of = |v: Var| self.needs_grad[v];
        let mut pgrads: Vec<Option<B::T>> = (0..num_params).map(|_| None).collect();
        // Gradients of the parts of a split, collected until its first part is reached (the
        // parts are consecutive on the tape), then joined into one concatenation.
        let mut split_grads: std::collections::HashMap<Var, Vec<Option<B::T>>> = Default::default();
        // The same for the blocks of one `linear_blocks`, by the tape index of part 0.
        let mut block_grads: std::collections::HashMap<Var, Vec<Option<B::T>>> = Default::default();
        // Gradients that a consumer's dx product already masked by the ReLU of their value
        // (`linear_backward_relu_input`): the gradient of the fused ReLU's input.
        let mut premasked = vec![false; n];
        for i in (0..n).rev() {
            if let Op::LinearBlock { xs, w, part } = &self.ops[i] {
                let parts = block_grads
                    .entry(i - part)
                    .or_insert_with(|| (0..xs.len()).map(|_| None).collect());
                parts[*part] = grads[i].take();
                if *part == 0 {
                    let parts = block_grads.remove(&i).expect("collected above");
                    if parts.iter().any(Option::is_some) {
                        let o = be.shape(&self.vals[*w])[0];
                        // A block without a gradient contributes zeros to dw.
                        let zs: Vec<Option<B::T>> = parts
                            .iter()
                            .zip(xs)
                            .map(|(p, &x)| {
                                p.is_none()
                                    .then(|| be.zeros(&[be.shape(&self.vals[x])[0], o]))
                            })
                            .collect();
                        let dys: Vec<&B::T> = parts
                            .iter()
                            .zip(&zs)
                            .map(|(p, z)| p.as_ref().or(z.as_ref()).expect("a part or zeros"))
                            .collect();
                        // A block without a gradient sends none to its input either.
                        let intos: Vec<DxInto<B::T>> = xs
                            .iter()
                            .zip(&parts)
                            .map(|(&x, p)| match p {
                                Some(_) => dx_into(&mut grads, x, ng_of(x)),
                                None => DxInto::Skip,
                            })
                            .collect();
                        let xt: Vec<&B::T> = xs.iter().map(|&x| &self.vals[x]).collect();
                        be.write_grads_into(vec![dest(*w)]);
                        let (dxs, dw) = be.linear_blocks_backward(&xt, &self.vals[*w], &dys, intos);
                        for (&x, dx) in xs.iter().zip(dxs) {
                            if let Some(dx) = dx {
                                acc(be, &mut grads, x, dx);
                            }
                        }
                        acc(be, &mut grads, *w, dw);
                    }
                }
                continue;
            }
            if let Op::SplitPart { x, part, widths } = &self.ops[i] {
                if self.needs_grad[i] {
                    let parts = split_grads
                        .entry(*x)
                        .or_insert_with(|| (0..widths.len()).map(|_| None).collect());
                    parts[*part] = grads[i].take();
                    if *part == 0 {
                        let parts = split_grads.remove(x).expect("collected above");
                        if parts.iter().any(Option::is_some) {
                            let rows = be.shape(&self.vals[*x])[0];
                            let dx = join_split(be, &parts, widths, rows, dest(*x));
                            acc(be, &mut grads, *x, dx);
                        }
                    }
                }
                continue;
            }
            let Some(dy) = grads[i].take() else { continue };
            if !self.needs_grad[i] {
                continue;
            }
            let ng = |v: Var| self.needs_grad[v];
            match &self.ops[i] {
                Op::Input => {}
                Op::Param(p) => {
                    pgrads[*p] = Some(match pgrads[*p].take() {
                        None => dy,
                        Some(old) => be.add_n(&[&old, &dy]),
                    })
                }
                Op::Linear { x, w, b, relu } => {
                    let dy = if *relu && !premasked[i] {
                        be.relu_backward(&self.vals[i], &dy)
                    } else {
                        dy
                    };
                    // x the output of a fused ReLU and read here alone: its mask goes into
                    // this dx product.
                    let fuse = ng(*x)
                        && uses[*x] == 1
                        && grads[*x].is_none()
                        && matches!(self.ops[*x], Op::Linear { relu: true, .. });
                    let (xv, wv) = (&self.vals[*x], &self.vals[*w]);
                    let g = if fuse {
                        premasked[*x] = true;
                        be.write_grads_into(vec![dest(*w), b.and_then(dest)]);
                        be.linear_backward_relu_input(xv, wv, &dy, b.is_some())
                    } else {
                        let into = dx_into(&mut grads, *x, ng(*x));
                        be.write_grads_into(vec![dest(*w), b.and_then(dest)]);
                        be.linear_backward(xv, wv, &dy, into, b.is_some())
                    };
                    grads[*x] = g.dx;
                    acc(be, &mut grads, *w, g.dw);
                    if let (Some(b), Some(db)) = (b, g.db) {
                        acc(be, &mut grads, *b, db);
                    }
                }
                Op::Conv1d { x, w, stride } => {
                    let into = dx_into(&mut grads, *x, ng(*x));
                    let (xv, wv) = (&self.vals[*x], &self.vals[*w]);
                    be.write_grads_into(vec![dest(*w)]);
                    let g = be.conv1d_backward(xv, wv, &dy, *stride, into);
                    grads[*x] = g.dx;
                    acc(be, &mut grads, *w, g.dw);
                }
                Op::GroupNorm {
                    x,
                    g,
                    b,
                    res,
                    relu,
                    stats,
                } => {
                    // The residual's gradient is the masked dy: with a ReLU the norm's
                    // backward writes it in its own pass (no relu_backward dispatch), without
                    // one it is dy itself.
                    let want_dres = res.is_some() && *relu;
                    let (xv, gv, yv) = (&self.vals[*x], &self.vals[*g], &self.vals[i]);
                    let old = grads[*x].take();
                    be.write_grads_into(vec![dest(*g), dest(*b)]);
                    let gr = be.group_norm_backward(xv, gv, stats, yv, &dy, *relu, old, want_dres);
                    grads[*x] = Some(gr.dx);
                    if let Some(r) = res {
                        let d = if want_dres {
                            gr.dres.expect("asked for")
                        } else {
                            dy
                        };
                        acc(be, &mut grads, *r, d);
                    }
                    acc(be, &mut grads, *g, gr.dgamma);
                    acc(be, &mut grads, *b, gr.dbeta);
                }
                Op::Relu { x } => {
                    let dx = be.relu_backward(&self.vals[i], &dy);
                    acc(be, &mut grads, *x, dx);
                }
                Op::Add { a, b, relu } => {
                    let d = if *relu {
                        be.relu_backward(&self.vals[i], &dy)
                    } else {
                        dy
                    };
                    acc(be, &mut grads, *a, d.clone());
                    acc(be, &mut grads, *b, d);
                }
                Op::Upsample2 { x } => {
                    let dx = be.upsample2_backward(&dy);
                    acc(be, &mut grads, *x, dx);
                }
                Op::LastStep { x, t } => {
                    let dx = be.last_step_backward(&dy, *t);
                    acc(be, &mut grads, *x, dx);
                }
                Op::Gather { x, bwd } => {
                    let dx = gather_acc(be, &mut grads, *x, bwd, &dy);
                    grads[*x] = Some(dx);
                }
                Op::PairAdd {
                    a,
                    b,
                    c,
                    bsum,
                    csum,
                } => {
                    if ng(*b) {
                        let db = gather_acc(be, &mut grads, *b, bsum, &dy);
                        grads[*b] = Some(db);
                    }
                    if ng(*c) {
                        let dc = gather_acc(be, &mut grads, *c, csum, &dy);
                        grads[*c] = Some(dc);
                    }
                    acc(be, &mut grads, *a, dy);
                }
                Op::Concat { xs } => {
                    let widths: Vec<usize> = xs
                        .iter()
                        .map(|&v| {
                            let s = be.shape(&self.vals[v]);
                            s[1..].iter().product()
                        })
                        .collect();
                    let parts = be.split_cols(&dy, &widths);
                    for (&v, d) in xs.iter().zip(parts) {
                        if ng(v) {
                            acc(be, &mut grads, v, d);
                        }
                    }
                }
                Op::SplitPart { .. } => unreachable!("split parts are handled above"),
                Op::LinearBlock { .. } => unreachable!("linear blocks are handled above"),
                Op::LinearHeads { xs, ws, bs } => {
                    let intos: Vec<DxInto<B::T>> =
                        xs.iter().map(|&x| dx_into(&mut grads, x, ng(x))).collect();
                    let t =
                        |v: &[Var]| -> Vec<&B::T> { v.iter().map(|&v| &self.vals[v]).collect() };
                    let dests = ws.iter().zip(bs).flat_map(|(&w, &b)| [dest(w), dest(b)]);
                    be.write_grads_into(dests.collect());
                    let g = be.linear_heads_backward(&t(xs), &t(ws), &dy, intos);
                    for (j, gj) in g.into_iter().enumerate() {
                        if let Some(dx) = gj.dx {
                            acc(be, &mut grads, xs[j], dx);
                        }
                        acc(be, &mut grads, ws[j], gj.dw);
                        if let Some(db) = gj.db {
                            acc(be, &mut grads, bs[j], db);
                        }
                    }
                }
                Op::RepeatRows { x, k } => {
                    let dx = be.sum_row_groups(&dy, *k);
                    acc(be, &mut grads, *x, dx);
                }
                Op::Reshape { x } => {
                    let shape = be.shape(&self.vals[*x]).to_vec();
                    let dx = be.reshape(&dy, &shape);
                    acc(be, &mut grads, *x, dx);
                }
                Op::LaneConv { x, ws, rels } => {
                    let into = dx_into(&mut grads, *x, ng(*x));
                    let wt: Vec<&B::T> = ws.iter().map(|&w| &self.vals[w]).collect();
                    be.write_grads_into(ws.iter().map(|&w| dest(w)).collect());
                    let g = be.lane_conv_backward(&self.vals[*x], &wt, rels, &dy, into);
                    grads[*x] = g.dx;
                    for (&w, dw) in ws.iter().zip(g.dws) {
                        acc(be, &mut grads, w, dw);
                    }
                }
            }
        }
        pgrads
    }
}

#[cfg(test)]
mod tests;
