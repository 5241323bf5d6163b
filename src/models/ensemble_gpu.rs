//! The dynamics ensemble's training step on a GPU (`--features gpu`; issue 26): for every
//! member, [`Ensemble::member_grad`]'s arithmetic (trunk, context branch, the two heads fused
//! into one `feature → 2·out` layer, Gaussian NLL with the soft log-variance bounds, backward,
//! MOPO's weight decay) and its Adam update, then the bounds' Adam update, recorded as one
//! submission and replayed. The members are stacked (`GpuNet::members`), so each layer of all
//! of them is one batched GEMM and each elementwise op one dispatch: a step's dispatch count
//! does not grow with the member count. The host draws every member's batch as the CPU loop does; at the
//! end of an epoch it reads the members and bounds back (holdout MSE, early stopping and elites
//! stay on the host), and Adam's state at a checkpoint.

use super::{Context, Ensemble, Member};
use crate::nn::Adam;
use crate::nn::dense::{Activation, Dense};
use crate::nn::gpu::{
    Acts, Cols, Gpu, GpuError, GpuNet, LossTerm, Moments, NO_SLOT, Plan, Recorder, Tensor, fuse_cols, split_cols,
};

/// Every member's networks on the device, stacked (`GpuNet::members`): one batched GEMM per
/// layer runs all of them.
struct Nets {
    trunk: GpuNet,
    ctx: Option<GpuNet>,
    heads: GpuNet,
}

/// Every member's buffers for batches of one row count, member after member.
struct Bufs {
    /// The members' batch inputs `[members, rows, inp]` and targets `[members, rows, out]`,
    /// written by the host.
    x: Tensor,
    y: Tensor,
    /// History context: the trunk's columns and the window, split from `x`.
    split: Option<(Tensor, Tensor)>,
    trunk: Acts,
    ctx: Option<Acts>,
    heads: Acts,
    /// `[h | context]`, the heads' input, when there is a context branch.
    feat: Option<Tensor>,
    dheads: Tensor,
    dbounds: Tensor,
    terms: Tensor,
    /// The trunk's and the context branch's output gradients, when there is a context branch.
    dh: Option<(Tensor, Tensor)>,
}

/// The step for batches of `rows` rows (an epoch's last batch is shorter).
struct Shape {
    rows: usize,
    bufs: Bufs,
    plan: Option<Plan>,
}

/// The ensemble's training state on a device.
pub(super) struct Trainer {
    gpu: Gpu,
    nets: Nets,
    members: usize,
    /// Log-variance bounds `[max | min]`, their gradient and Adam state.
    bounds: Tensor,
    gbounds: Tensor,
    bm: Tensor,
    bv: Tensor,
    bconsts: Tensor,
    bt: i32,
    lr: f32,
    /// Σ loss since the last read.
    acc: Tensor,
    shapes: Vec<Shape>,
    inp: usize,
    out: usize,
    context: Context,
    hidden_decay: Vec<f32>,
    head_decay: f32,
}

fn heads_layer(m: &Member) -> Dense {
    let d = m.mean.out;
    Dense {
        inp: m.mean.inp,
        out: 2 * d,
        w: fuse_cols(&m.mean.w, &m.logvar.w, d),
        b: m.mean.b.iter().chain(&m.logvar.b).copied().collect(),
        act: Activation::Linear,
    }
}

/// A member's Adam buffers (hidden…, context, mean, logvar; weight then bias each) split as the
/// device nets hold them: trunk, context, fused heads.
fn split_moments(x: &[Vec<f32>], hidden: usize, ctx: bool, d: usize) -> [Vec<Vec<f32>>; 3] {
    let trunk = x[..2 * hidden].to_vec();
    let c = if ctx { x[2 * hidden..2 * hidden + 2].to_vec() } else { Vec::new() };
    let h = 2 * hidden + if ctx { 2 } else { 0 };
    let heads = vec![fuse_cols(&x[h], &x[h + 2], d), x[h + 1].iter().chain(&x[h + 3]).copied().collect()];
    [trunk, c, heads]
}

/// The inverse of [`split_moments`].
fn join_moments(trunk: Vec<Vec<f32>>, ctx: Vec<Vec<f32>>, heads: Vec<Vec<f32>>, d: usize) -> Vec<Vec<f32>> {
    let mut out = trunk;
    out.extend(ctx);
    let (wm, wl) = split_cols(&heads[0], d);
    out.extend([wm, heads[1][..d].to_vec(), wl, heads[1][d..].to_vec()]);
    out
}

impl Trainer {
    /// Uploads the members with their optimisers and the bounds with theirs.
    pub(super) fn new(gpu: Gpu, e: &Ensemble, adams: &[Adam], bound_adam: &Adam) -> Result<Self, GpuError> {
        let (d, ctx) = (e.out, e.cfg.context != Context::None);
        let (mut tm, mut cm, mut hm) = (Vec::new(), Vec::new(), Vec::new());
        for (m, adam) in e.members.iter().zip(adams) {
            let (mm, vv, t) = adam.state();
            let [tmm, cmm, hmm] = split_moments(mm, m.hidden.len(), ctx, d);
            let [tvv, cvv, hvv] = split_moments(vv, m.hidden.len(), ctx, d);
            tm.push(Moments { m: tmm, v: tvv, t });
            cm.push(Moments { m: cmm, v: cvv, t });
            hm.push(Moments { m: hmm, v: hvv, t });
        }
        let lr = adams.first().map_or(0.0, |a| a.lr);
        let trunks: Vec<&[Dense]> = e.members.iter().map(|m| &m.hidden[..]).collect();
        let heads: Vec<[Dense; 1]> = e.members.iter().map(|m| [heads_layer(m)]).collect();
        let heads: Vec<&[Dense]> = heads.iter().map(|h| &h[..]).collect();
        let ctxs: Option<Vec<&[Dense]>> =
            e.members.iter().map(|m| m.context.as_ref().map(std::slice::from_ref)).collect();
        let nets = Nets {
            trunk: GpuNet::members(&gpu, &trunks, &tm, lr)?,
            ctx: match ctxs {
                Some(c) if ctx => Some(GpuNet::members(&gpu, &c, &cm, lr)?),
                _ => None,
            },
            heads: GpuNet::members(&gpu, &heads, &hm, lr)?,
        };
        let (bm, bv, bt) = bound_adam.state();
        let cat = |x: &[Vec<f32>]| x.concat();
        let bounds: Vec<f32> = e.max_logvar.iter().chain(&e.min_logvar).copied().collect();
        Ok(Trainer {
            bounds: gpu.upload(&bounds)?,
            gbounds: gpu.zeros(2 * d)?,
            bm: gpu.upload(&cat(bm))?,
            bv: gpu.upload(&cat(bv))?,
            bconsts: gpu.zeros(2)?,
            bt,
            lr: bound_adam.lr,
            acc: gpu.zeros(1)?,
            shapes: Vec::new(),
            nets,
            members: e.members.len(),
            inp: e.inp,
            out: d,
            context: e.cfg.context,
            hidden_decay: e.cfg.hidden_decay.clone(),
            head_decay: e.cfg.head_decay,
            gpu,
        })
    }

    fn shape(&self, rows: usize) -> Result<Shape, GpuError> {
        let g = &self.gpu;
        let (inp, d, n) = (self.inp, self.out, self.members * rows);
        let m = &self.nets;
        let trunk_in = m.trunk.inp();
        let hw = m.trunk.out();
        let split = if self.context == Context::History {
            Some((g.zeros(n * trunk_in)?, g.zeros(n * (inp - trunk_in))?))
        } else {
            None
        };
        let cw = m.ctx.as_ref().map_or(0, |c| c.out());
        let bufs = Bufs {
            x: g.zeros(n * inp)?,
            y: g.zeros(n * d)?,
            split,
            trunk: m.trunk.acts(g, rows)?,
            ctx: m.ctx.as_ref().map(|c| c.acts(g, rows)).transpose()?,
            heads: m.heads.acts(g, rows)?,
            feat: m.ctx.as_ref().map(|_| g.zeros(n * (hw + cw))).transpose()?,
            dheads: g.zeros(n * 2 * d)?,
            dbounds: g.zeros(n * 2 * d)?,
            terms: g.zeros(n * d)?,
            dh: m.ctx.as_ref().map(|_| Ok::<_, GpuError>((g.zeros(n * hw)?, g.zeros(n * cw)?))).transpose()?,
        };
        Ok(Shape { rows, bufs, plan: None })
    }

    /// One step: `batches[m]` is member m's (inputs, targets), standardised, `rows` rows each.
    pub(super) fn step(&mut self, batches: &[(Vec<f32>, Vec<f32>)]) -> Result<(), GpuError> {
        let rows = batches.first().map_or(0, |b| b.1.len() / self.out);
        let k = match self.shapes.iter().position(|s| s.rows == rows) {
            Some(k) => k,
            None => {
                let s = self.shape(rows)?;
                self.shapes.push(s);
                self.shapes.len() - 1
            }
        };
        let g = &self.gpu;
        if batches.len() != self.members {
            return Err(GpuError::Shape {
                op: "ensemble step",
                msg: format!("{} batches for {} members", batches.len(), self.members),
            });
        }
        let b = &self.shapes[k].bufs;
        g.write(&b.x, &batches.iter().flat_map(|(x, _)| x.iter().copied()).collect::<Vec<f32>>())?;
        g.write(&b.y, &batches.iter().flat_map(|(_, y)| y.iter().copied()).collect::<Vec<f32>>())?;
        let mut rec = g.record();
        let m = &mut self.nets;
        m.trunk.record_adam_consts(&mut rec)?;
        if let Some(c) = &mut m.ctx {
            c.record_adam_consts(&mut rec)?;
        }
        m.heads.record_adam_consts(&mut rec)?;
        self.bt += 1;
        let s = crate::nn::gpu::AdamStep::at(self.lr, self.bt);
        rec.write(&self.bconsts, &[s.step, s.eps])?;
        let mut plan = self.shapes[k].plan.take();
        let first = plan.is_none();
        let recorded = rec.replay_or_record(&mut plan, |rec| self.record(rec, &self.shapes[k]));
        if first && let Some(p) = &plan {
            tracing::debug!(
                "ensemble step on the device: {} operations for {} members, batches of {rows}",
                p.len(),
                self.members
            );
        }
        self.shapes[k].plan = plan;
        recorded?;
        rec.submit();
        Ok(())
    }

    fn record(&self, rec: &mut Recorder, shape: &Shape) -> Result<(), GpuError> {
        let (rows, d, k) = (shape.rows, self.out, self.members);
        // Every row of every member: the elementwise and column-copy ops see one matrix.
        let n = k * rows;
        let mut init = vec![0.01f32; d];
        init.extend(std::iter::repeat_n(-0.01f32, d));
        rec.write(&self.gbounds, &init)?;
        let (m, b) = (&self.nets, &shape.bufs);
        let (trunk_in, hw) = (m.trunk.inp(), m.trunk.out());
        let x = match &b.split {
            Some((main, win)) => {
                let hwin = self.inp - trunk_in;
                rec.copy_cols(&b.x, Cols::at(self.inp, 0), main, Cols::whole(trunk_in), n, trunk_in)?;
                rec.copy_cols(&b.x, Cols::at(self.inp, trunk_in), win, Cols::whole(hwin), n, hwin)?;
                main
            }
            None => &b.x,
        };
        m.trunk.record_forward(rec, &b.trunk, x)?;
        let h = b.trunk.output();
        let feat = match (&m.ctx, &b.ctx, &b.feat) {
            (Some(c), Some(ca), Some(feat)) => {
                let cin = b.split.as_ref().map_or(h, |s| &s.1);
                c.record_forward(rec, ca, cin)?;
                let (cw, fw) = (c.out(), hw + c.out());
                rec.copy_cols(h, Cols::whole(hw), feat, Cols::at(fw, 0), n, hw)?;
                rec.copy_cols(ca.output(), Cols::whole(cw), feat, Cols::at(fw, hw), n, cw)?;
                feat
            }
            _ => h,
        };
        m.heads.record_forward(rec, &b.heads, feat)?;
        rec.gauss_nll(b.heads.output(), &b.y, &self.bounds, &b.dheads, &b.dbounds, &b.terms, k, rows, d)?;
        rec.loss_sum(LossTerm::Value, &b.terms, None, &self.acc, n * d, 0, NO_SLOT, 1.0)?;
        m.heads.record_backward(rec, &b.heads, feat, &b.dheads, true, true)?;
        let dfeat = b.heads.input_grad();
        let dh = match (&m.ctx, &b.ctx, &b.dh) {
            (Some(c), Some(ca), Some((dh, dc))) => {
                let (cw, fw) = (c.out(), hw + c.out());
                rec.copy_cols(dfeat, Cols::at(fw, 0), dh, Cols::whole(hw), n, hw)?;
                rec.copy_cols(dfeat, Cols::at(fw, hw), dc, Cols::whole(cw), n, cw)?;
                match &b.split {
                    // The history encoder reads the input window: nothing flows into the trunk.
                    Some((_, win)) => c.record_backward(rec, ca, win, dc, true, false)?,
                    None => {
                        c.record_backward(rec, ca, h, dc, true, true)?;
                        rec.axpy(dh, 1.0, ca.input_grad(), n * hw)?;
                    }
                }
                c.record_weight_decay(rec, &[self.head_decay], &self.acc, 0)?;
                dh
            }
            _ => dfeat,
        };
        m.trunk.record_backward(rec, &b.trunk, x, dh, true, false)?;
        m.trunk.record_weight_decay(rec, &self.hidden_decay, &self.acc, 0)?;
        m.heads.record_weight_decay(rec, &[self.head_decay], &self.acc, 0)?;
        // Member after member, row after row: the CPU's order of the bounds' gradient sum.
        rec.col_sum(&b.dbounds, n, 2 * d, &self.gbounds, true)?;
        m.trunk.record_adam_ops(rec)?;
        if let Some(c) = &m.ctx {
            c.record_adam_ops(rec)?;
        }
        m.heads.record_adam_ops(rec)?;
        rec.adam_with(&self.bconsts, &self.bounds, &self.gbounds, &self.bm, &self.bv, 2 * d)
    }

    /// The loss summed since the last call (every member's NLL and decay terms, per step).
    pub(super) fn take_loss(&mut self) -> Result<f64, GpuError> {
        let v = self.gpu.take(&self.acc)?;
        Ok(f64::from(v[0]))
    }

    /// Reads the members' weights and the bounds back into `e`.
    pub(super) fn read_weights(&self, e: &mut Ensemble) -> Result<(), GpuError> {
        let (g, d, dev) = (&self.gpu, self.out, &self.nets);
        let mut trunks: Vec<&mut [Dense]> = e.members.iter_mut().map(|m| &mut m.hidden[..]).collect();
        dev.trunk.read_members(g, &mut trunks)?;
        if let Some(dc) = &dev.ctx {
            let mut ctxs: Vec<&mut [Dense]> =
                e.members.iter_mut().filter_map(|m| m.context.as_mut().map(std::slice::from_mut)).collect();
            dc.read_members(g, &mut ctxs)?;
        }
        let mut heads: Vec<[Dense; 1]> = e.members.iter().map(|m| [heads_layer(m)]).collect();
        let mut hs: Vec<&mut [Dense]> = heads.iter_mut().map(|h| &mut h[..]).collect();
        dev.heads.read_members(g, &mut hs)?;
        for (m, [h]) in e.members.iter_mut().zip(heads) {
            (m.mean.w, m.logvar.w) = split_cols(&h.w, d);
            (m.mean.b, m.logvar.b) = (h.b[..d].to_vec(), h.b[d..].to_vec());
        }
        let b = g.download(&self.bounds)?;
        (e.max_logvar, e.min_logvar) = (b[..d].to_vec(), b[d..].to_vec());
        Ok(())
    }

    /// Reads every optimiser's state back (a checkpoint).
    pub(super) fn read_adams(&self, adams: &mut [Adam], bound_adam: &mut Adam) -> Result<(), GpuError> {
        let (g, d, dev) = (&self.gpu, self.out, &self.nets);
        let bad = |msg| GpuError::Shape { op: "ensemble read_adams", msg };
        let trunk = dev.trunk.read_member_moments(g)?;
        let ctx = dev.ctx.as_ref().map(|c| c.read_member_moments(g)).transpose()?;
        let heads = dev.heads.read_member_moments(g)?;
        for (i, (adam, (t, h))) in adams.iter_mut().zip(trunk.into_iter().zip(heads)).enumerate() {
            let (cm, cv) = ctx.as_ref().map_or((Vec::new(), Vec::new()), |c| (c[i].m.clone(), c[i].v.clone()));
            let m = join_moments(t.m, cm, h.m, d);
            let v = join_moments(t.v, cv, h.v, d);
            adam.set_state(m, v, t.t).map_err(bad)?;
        }
        let (m, v) = (g.download(&self.bm)?, g.download(&self.bv)?);
        let halves = |x: Vec<f32>| vec![x[..d].to_vec(), x[d..].to_vec()];
        bound_adam.set_state(halves(m), halves(v), self.bt).map_err(bad)
    }
}
