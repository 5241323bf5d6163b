//! IQL's step on a GPU (`--features gpu`, `device = "gpu"`; issue 26): the value net's expectile
//! step, the actor's advantage-weighted step (its state-independent log-stds and their Adam on
//! the device too) and both critics on r·scale + γ·V(s′), then the target updates, as one
//! submission recorded once and replayed. The host scales the rewards as the CPU step does and
//! writes the actor's learning rate of the cosine schedule before each replay.

use super::{Iql, LOG_STD_MAX, LOG_STD_MIN};
use crate::agents::Batch;
use crate::agents::device::{CriticSlots, Session, read_back, record_twin_critics, write_all};
use crate::error::{Error, Result};
use crate::nn::gpu::{Acts, AdamStep, Cols, Gpu, GpuError, GpuNet, LossTerm, NO_SLOT, Recorder, Tensor};

/// Loss slots, in [`crate::agents::Learner::loss_names`]' order, then the step count.
const SLOTS: usize = 5;
const COUNT: usize = 4;

pub(super) struct OnDevice {
    s: Session<Nets>,
}

struct Nets {
    actor: GpuNet,
    value: GpuNet,
    q1: GpuNet,
    q2: GpuNet,
    q1_t: GpuNet,
    q2_t: GpuNet,
    actor_b: Acts,
    value_b: Acts,
    q_b: Acts,
    q1t_b: Acts,
    q2t_b: Acts,
    /// The actor's log-stds, their gradient, Adam moments and step constants, and update count.
    log_std: Tensor,
    dls: Tensor,
    m_ls: Tensor,
    v_ls: Tensor,
    ls_consts: Tensor,
    ls_t: i32,
    lr: f32,
    // Host inputs: s, s′, a, scaled rewards, not-done.
    s: Tensor,
    s2: Tensor,
    a: Tensor,
    r: Tensor,
    nd: Tensor,
    x: Tensor,
    q: Tensor,
    dv: Tensor,
    terms: Tensor,
    weights: Tensor,
    dmu: Tensor,
    awr_terms: Tensor,
    awr_sums: Tensor,
    y: Tensor,
    dq: Tensor,
}

impl OnDevice {
    pub(super) fn new(gpu: Gpu) -> Result<Self> {
        Ok(OnDevice { s: Session::new(gpu, "iql", SLOTS)? })
    }

    pub(super) fn invalidate(&mut self) {
        self.s.invalidate();
    }

    fn upload(g: &Gpu, l: &Iql) -> std::result::Result<Nets, GpuError> {
        let (b, obs, act) = (l.cfg.batch, l.obs_dim, l.act_dim);
        let actor = GpuNet::from_mlp(g, &l.actor, &l.opt_actor)?;
        let value = GpuNet::from_mlp(g, &l.value, &l.opt_value)?;
        let q1 = GpuNet::from_mlp(g, &l.q1, &l.opt_q1)?;
        let (m, v, t) = l.opt_log_std.state();
        Ok(Nets {
            actor_b: actor.acts(g, b)?,
            value_b: value.acts(g, b)?,
            q_b: q1.acts(g, b)?,
            q1t_b: q1.acts(g, b)?,
            q2t_b: q1.acts(g, b)?,
            q2: GpuNet::from_mlp(g, &l.q2, &l.opt_q2)?,
            q1_t: GpuNet::frozen(g, &l.q1_t.layers)?,
            q2_t: GpuNet::frozen(g, &l.q2_t.layers)?,
            actor,
            value,
            q1,
            log_std: g.upload(&l.log_std)?,
            dls: g.zeros(act)?,
            m_ls: g.upload(&m[0])?,
            v_ls: g.upload(&v[0])?,
            ls_consts: g.zeros(2)?,
            ls_t: t,
            lr: l.opt_actor.lr,
            s: g.zeros(b * obs)?,
            s2: g.zeros(b * obs)?,
            a: g.zeros(b * act)?,
            r: g.zeros(b)?,
            nd: g.zeros(b)?,
            x: g.zeros(b * (obs + act))?,
            q: g.zeros(b)?,
            dv: g.zeros(b)?,
            terms: g.zeros(b)?,
            weights: g.zeros(b)?,
            dmu: g.zeros(b * act)?,
            awr_terms: g.zeros(2 * b * act)?,
            awr_sums: g.zeros(2 * act)?,
            y: g.zeros(b)?,
            dq: g.zeros(b)?,
        })
    }

    /// One step of the CPU's `Iql::step` on the device.
    pub(super) fn step(&mut self, l: &Iql, batch: &Batch) -> Result<()> {
        self.s.check_rows(batch.rows(), l.cfg.batch)?;
        let r: Vec<f32> = batch.r.iter().map(|r| r * l.reward_scale).collect();
        let err = self.s.err();
        let (g, n) = self.s.nets_mut(|g| Self::upload(g, l))?;
        write_all(g, &[(&n.s, &batch.s), (&n.s2, &batch.s2), (&n.a, &batch.a), (&n.r, &r), (&n.nd, &batch.not_done)])
            .map_err(err)?;
        self.s.run(
            0,
            |rec, n| {
                // The actor's rate for this update, from its count before it (as the CPU step).
                n.lr = l.actor_lr(n.actor.updates() as usize);
                n.actor.set_lr(n.lr);
                n.ls_t += 1;
                let ls = AdamStep::at(n.lr, n.ls_t);
                n.value.record_adam_consts(rec)?;
                n.actor.record_adam_consts(rec)?;
                rec.write(&n.ls_consts, &[ls.step, ls.eps])?;
                n.q1.record_adam_consts(rec)?;
                n.q2.record_adam_consts(rec)
            },
            |rec, n, acc| record_step(rec, n, l, acc),
        )
    }

    /// Reads every network, Adam moment, the log-stds and the summed losses back into `l`.
    pub(super) fn sync(&mut self, l: &mut Iql) -> Result<Vec<(f64, usize)>> {
        let err = self.s.err();
        let Some((g, n)) = self.s.unsynced() else {
            return Ok(Vec::new());
        };
        read_back(
            g,
            vec![
                (&n.actor, &mut l.actor, Some(&mut l.opt_actor)),
                (&n.value, &mut l.value, Some(&mut l.opt_value)),
                (&n.q1, &mut l.q1, Some(&mut l.opt_q1)),
                (&n.q2, &mut l.q2, Some(&mut l.opt_q2)),
                (&n.q1_t, &mut l.q1_t, None),
                (&n.q2_t, &mut l.q2_t, None),
            ],
        )
        .map_err(err)?;
        let down = |t: &Tensor| g.download(t).map_err(err);
        l.log_std = down(&n.log_std)?;
        l.opt_log_std
            .set_state(vec![down(&n.m_ls)?], vec![down(&n.v_ls)?], n.ls_t)
            .map_err(|m| Error::Invalid(format!("iql on the GPU: log-std moments: {m}")))?;
        (l.opt_actor.lr, l.opt_log_std.lr) = (n.lr, n.lr);
        let acc = self.s.take_sums(&["value", "critic", "actor"])?;
        let all = acc[COUNT] as usize;
        Ok(acc[..COUNT].iter().map(|s| (f64::from(*s), all)).collect())
    }
}

fn record_step(rec: &mut Recorder, n: &Nets, l: &Iql, acc: &Tensor) -> std::result::Result<(), GpuError> {
    let c = &l.cfg;
    let (b, obs, act) = (c.batch, l.obs_dim, l.act_dim);
    let sa = obs + act;
    let mean = 1.0 / b as f32;
    // q = min of the target critics on the data's [s, a].
    rec.copy_cols(&n.s, Cols::whole(obs), &n.x, Cols::at(sa, 0), b, obs)?;
    rec.copy_cols(&n.a, Cols::whole(act), &n.x, Cols::at(sa, obs), b, act)?;
    n.q1_t.record_forward(rec, &n.q1t_b, &n.x)?;
    n.q2_t.record_forward(rec, &n.q2t_b, &n.x)?;
    // 1. The value net's expectile step.
    n.value.record_forward(rec, &n.value_b, &n.s)?;
    rec.iql_expectile(n.q1t_b.output(), n.q2t_b.output(), n.value_b.output(), &n.q, &n.dv, &n.terms, b, c.expectile)?;
    rec.loss_sum(LossTerm::Value, &n.terms, None, acc, b, 0, COUNT, mean)?;
    rec.loss_sum(LossTerm::Value, &n.q, None, acc, b, 3, NO_SLOT, mean)?;
    n.value.record_backward(rec, &n.value_b, &n.s, &n.dv, true, false)?;
    n.value.record_adam_ops(rec)?;
    // 2. The actor, weighted by the new V.
    n.value.record_forward(rec, &n.value_b, &n.s)?;
    rec.iql_weights(&n.q, n.value_b.output(), &n.weights, b, c.temperature, c.max_weight)?;
    n.actor.record_forward(rec, &n.actor_b, &n.s)?;
    let mu = n.actor_b.output();
    rec.iql_awr(&n.weights, mu, &n.a, &n.log_std, &n.dmu, &n.awr_terms, b, act, (LOG_STD_MIN, LOG_STD_MAX))?;
    rec.col_sum(&n.awr_terms, b, 2 * act, &n.awr_sums, false)?;
    rec.loss_sum(LossTerm::Value, &n.awr_sums, None, acc, act, 2, NO_SLOT, -mean)?;
    rec.copy_cols(&n.awr_sums, Cols::at(2 * act, act), &n.dls, Cols::whole(act), 1, act)?;
    n.actor.record_backward(rec, &n.actor_b, &n.s, &n.dmu, true, false)?;
    n.actor.record_adam_ops(rec)?;
    rec.adam_with(&n.ls_consts, &n.log_std, &n.dls, &n.m_ls, &n.v_ls, act)?;
    // 3. The critics on r·scale + γ·(1 − done)·V(s′), with the new V.
    n.value.record_forward(rec, &n.value_b, &n.s2)?;
    let v2 = n.value_b.output();
    rec.double_q_target(v2, v2, &n.r, &n.nd, &n.y, b, 1, 1.0, c.gamma)?;
    let slots = CriticSlots { loss: 1, q_mean: None, count: NO_SLOT };
    record_twin_critics(rec, [&n.q1, &n.q2], &n.q_b, &n.x, &n.y, &n.dq, acc, &slots, b)?;
    n.q1_t.record_soft_update(rec, &n.q1, c.tau)?;
    n.q2_t.record_soft_update(rec, &n.q2, c.tau)
}
