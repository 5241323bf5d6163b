//! SAC's update on a GPU (`--features gpu`; behaviour runs with `--device gpu`, issue 26): the
//! target with a fresh a′ ~ π(·|s′), both critics, the actor through the lower critic's input
//! gradient, the temperature and the target updates, as one submission recorded once and
//! replayed. The host draws both noises from the update stream in the CPU's order. Acting (an
//! env step's actions) runs the actor on the device and samples on the host from the act
//! stream, as the CPU does, so the host networks are read back only at checkpoints.

use super::{LOG_STD_MAX, LOG_STD_MIN, Sac, SacLog};
use crate::agents::Batch;
use crate::agents::device::{CriticSlots, Session, read_back, record_twin_critics, write_all};
use crate::error::{Error, Result};
use crate::nn::gpu::{Acts, AdamStep, Cols, Gpu, GpuError, GpuNet, NO_SLOT, Recorder, Tensor};
use crate::rng::Rng;

/// The last update's statistics: critic loss, actor loss, entropy, mean Q1 (zeroed before each
/// update, so a read gives [`SacLog`] of the last one, as the CPU reports).
const SLOTS: usize = 4;
const BOUNDS: (f32, f32) = (LOG_STD_MIN, LOG_STD_MAX);

#[derive(Debug)]
pub(super) struct OnDevice {
    s: Session<Nets>,
}

struct Nets {
    actor: GpuNet,
    q1: GpuNet,
    q2: GpuNet,
    q1_t: GpuNet,
    q2_t: GpuNet,
    actor_b: Acts,
    actor_b2: Acts,
    q_b: Acts,
    q2_b: Acts,
    q1t_b: Acts,
    q2t_b: Acts,
    /// log α, its gradient, Adam moments and step constants, and update count.
    log_alpha: Tensor,
    g_alpha: Tensor,
    m_alpha: Tensor,
    v_alpha: Tensor,
    alpha_consts: Tensor,
    alpha_t: i32,
    // Host inputs: s, a, r, s′, not-done, the target's noise and the actor's.
    s: Tensor,
    a: Tensor,
    r: Tensor,
    s2: Tensor,
    nd: Tensor,
    eps2: Tensor,
    eps: Tensor,
    x: Tensor,
    x2: Tensor,
    xq: Tensor,
    lp2: Tensor,
    soft: Tensor,
    y: Tensor,
    dq: Tensor,
    ones: Tensor,
    logp: Tensor,
    dqda: Tensor,
    qmin: Tensor,
    dout: Tensor,
    /// Acting: the input and activations at each row count asked for.
    acting: Vec<(usize, Tensor, Acts)>,
}

impl OnDevice {
    pub(super) fn new(gpu: Gpu) -> Result<Self> {
        Ok(OnDevice { s: Session::new(gpu, "sac", SLOTS)? })
    }

    pub(super) fn invalidate(&mut self) {
        self.s.invalidate();
    }

    fn upload(g: &Gpu, l: &Sac) -> std::result::Result<Nets, GpuError> {
        let (b, obs, act) = (l.cfg.batch, l.obs_dim, l.act_dim);
        let actor = GpuNet::from_mlp(g, &l.actor.net, &l.opt_actor)?;
        let q1 = GpuNet::from_mlp(g, &l.q1, &l.opt_q1)?;
        let (m, v, t) = l.opt_alpha.state();
        let sa = obs + act;
        Ok(Nets {
            actor_b: actor.acts(g, b)?,
            actor_b2: actor.acts(g, b)?,
            q_b: q1.acts(g, b)?,
            q2_b: q1.acts(g, b)?,
            q1t_b: q1.acts(g, b)?,
            q2t_b: q1.acts(g, b)?,
            q2: GpuNet::from_mlp(g, &l.q2, &l.opt_q2)?,
            q1_t: GpuNet::frozen(g, &l.q1_t.layers)?,
            q2_t: GpuNet::frozen(g, &l.q2_t.layers)?,
            actor,
            q1,
            log_alpha: g.upload(&[l.log_alpha])?,
            g_alpha: g.zeros(1)?,
            m_alpha: g.upload(&m[0])?,
            v_alpha: g.upload(&v[0])?,
            alpha_consts: g.zeros(2)?,
            alpha_t: t,
            s: g.zeros(b * obs)?,
            a: g.zeros(b * act)?,
            r: g.zeros(b)?,
            s2: g.zeros(b * obs)?,
            nd: g.zeros(b)?,
            eps2: g.zeros(b * act)?,
            eps: g.zeros(b * act)?,
            x: g.zeros(b * sa)?,
            x2: g.zeros(b * sa)?,
            xq: g.zeros(b * sa)?,
            lp2: g.zeros(b)?,
            soft: g.zeros(b)?,
            y: g.zeros(b)?,
            dq: g.zeros(b)?,
            ones: g.zeros(b)?,
            logp: g.zeros(b)?,
            dqda: g.zeros(b * act)?,
            qmin: g.zeros(b)?,
            dout: g.zeros(2 * b * act)?,
            acting: Vec::new(),
        })
    }

    /// One update of the CPU's `Sac::update` on the device.
    pub(super) fn update(&mut self, l: &Sac, batch: &Batch, rng: &mut Rng) -> Result<()> {
        let (b, act) = (l.cfg.batch, l.act_dim);
        self.s.check_rows(batch.rows(), b)?;
        // The CPU draws the target's noise, then the actor's.
        let eps2: Vec<f32> = (0..b * act).map(|_| rng.normal() as f32).collect();
        let eps: Vec<f32> = (0..b * act).map(|_| rng.normal() as f32).collect();
        let err = self.s.err();
        let (g, n) = self.s.nets_mut(|g| Self::upload(g, l))?;
        write_all(
            g,
            &[
                (&n.s, &batch.s),
                (&n.a, &batch.a),
                (&n.r, &batch.r),
                (&n.s2, &batch.s2),
                (&n.nd, &batch.not_done),
                (&n.eps2, &eps2),
                (&n.eps, &eps),
            ],
        )
        .map_err(err)?;
        self.s.run(
            0,
            |rec, n| {
                n.q1.record_adam_consts(rec)?;
                n.q2.record_adam_consts(rec)?;
                n.actor.record_adam_consts(rec)?;
                n.alpha_t += 1;
                let s = AdamStep::at(l.opt_alpha.lr, n.alpha_t);
                rec.write(&n.alpha_consts, &[s.step, s.eps])
            },
            |rec, n, acc| record_update(rec, n, l, acc),
        )
    }

    /// The actor's raw output (`[rows, 2·|A|]`) for `rows` states, computed on the device.
    pub(super) fn actor_out(&mut self, l: &Sac, s: &[f32], rows: usize) -> Result<Vec<f32>> {
        let err = self.s.err();
        let (gpu, n) = self.s.nets_mut(|g| Self::upload(g, l))?;
        if !n.acting.iter().any(|(r, _, _)| *r == rows) {
            let acts = n.actor.acts(gpu, rows).map_err(err)?;
            n.acting.push((rows, gpu.zeros(rows * l.obs_dim).map_err(err)?, acts));
        }
        let (_, x, acts) = n.acting.iter().find(|(r, _, _)| *r == rows).expect("made above");
        gpu.write(x, s).map_err(err)?;
        let mut rec = gpu.record();
        n.actor.record_forward(&mut rec, acts, x).map_err(err)?;
        rec.submit();
        gpu.download(acts.output()).map_err(err)
    }

    /// Reads every network, Adam moment and log α back into `l`; the last update's statistics.
    pub(super) fn sync(&mut self, l: &mut Sac) -> Result<Option<SacLog>> {
        let err = self.s.err();
        let Some((g, n)) = self.s.unsynced() else {
            return Ok(None);
        };
        read_back(
            g,
            vec![
                (&n.actor, &mut l.actor.net, Some(&mut l.opt_actor)),
                (&n.q1, &mut l.q1, Some(&mut l.opt_q1)),
                (&n.q2, &mut l.q2, Some(&mut l.opt_q2)),
                (&n.q1_t, &mut l.q1_t, None),
                (&n.q2_t, &mut l.q2_t, None),
            ],
        )
        .map_err(err)?;
        let down = |t: &Tensor| g.download(t).map_err(err);
        l.log_alpha = down(&n.log_alpha)?[0];
        l.opt_alpha
            .set_state(vec![down(&n.m_alpha)?], vec![down(&n.v_alpha)?], n.alpha_t)
            .map_err(|m| Error::Invalid(format!("sac on the GPU: alpha moments: {m}")))?;
        let acc = self.s.last_sums()?;
        let log = SacLog {
            critic_loss: f64::from(acc[0]),
            actor_loss: f64::from(acc[1]),
            alpha: l.alpha() as f64,
            entropy: f64::from(acc[2]),
            q_mean: f64::from(acc[3]),
        };
        if !(log.critic_loss.is_finite() && log.actor_loss.is_finite() && log.alpha.is_finite()) {
            return Err(Error::Diverged(format!(
                "sac on the GPU: critic loss {} actor loss {} alpha {}",
                log.critic_loss, log.actor_loss, log.alpha
            )));
        }
        Ok(Some(log))
    }
}

fn record_update(rec: &mut Recorder, n: &Nets, l: &Sac, acc: &Tensor) -> std::result::Result<(), GpuError> {
    let c = &l.cfg;
    let (b, obs, act) = (c.batch, l.obs_dim, l.act_dim);
    let sa = obs + act;
    rec.write(acc, &[0.0; SLOTS])?;
    // 1. Critic targets y = r + γ·nd·(min Q′(s′, a′) − α·log π(a′|s′)), a′ ~ π(·|s′).
    n.actor.record_forward(rec, &n.actor_b2, &n.s2)?;
    rec.copy_cols(&n.s2, Cols::whole(obs), &n.x2, Cols::at(sa, 0), b, obs)?;
    rec.sac_sample(n.actor_b2.output(), &n.eps2, &n.x2, Cols::at(sa, obs), &n.lp2, b, act, BOUNDS)?;
    n.q1_t.record_forward(rec, &n.q1t_b, &n.x2)?;
    n.q2_t.record_forward(rec, &n.q2t_b, &n.x2)?;
    rec.sac_soft_min(n.q1t_b.output(), n.q2t_b.output(), &n.lp2, &n.log_alpha, &n.soft, b)?;
    rec.double_q_target(&n.soft, &n.soft, &n.r, &n.nd, &n.y, b, 1, 1.0, c.gamma)?;
    rec.copy_cols(&n.s, Cols::whole(obs), &n.x, Cols::at(sa, 0), b, obs)?;
    rec.copy_cols(&n.a, Cols::whole(act), &n.x, Cols::at(sa, obs), b, act)?;
    let slots = CriticSlots { loss: 0, q_mean: Some(3), count: NO_SLOT };
    record_twin_critics(rec, [&n.q1, &n.q2], &n.q_b, &n.x, &n.y, &n.dq, acc, &slots, b)?;
    // 2. The actor through the lower critic at ã = tanh(μ + σε), with the critics just updated.
    n.actor.record_forward(rec, &n.actor_b, &n.s)?;
    let out = n.actor_b.output();
    rec.copy_cols(&n.s, Cols::whole(obs), &n.xq, Cols::at(sa, 0), b, obs)?;
    rec.sac_sample(out, &n.eps, &n.xq, Cols::at(sa, obs), &n.logp, b, act, BOUNDS)?;
    for (q, acts) in [(&n.q1, &n.q_b), (&n.q2, &n.q2_b)] {
        q.record_forward(rec, acts, &n.xq)?;
        rec.write(&n.ones, &vec![1.0; b])?;
        q.record_backward(rec, acts, &n.xq, &n.ones, false, true)?;
    }
    let at = Cols::at(sa, obs);
    rec.sac_pick(
        n.q_b.output(),
        n.q2_b.output(),
        n.q_b.input_grad(),
        n.q2_b.input_grad(),
        at,
        &n.dqda,
        &n.qmin,
        b,
        act,
    )?;
    rec.sac_actor_grad(out, &n.eps, &n.xq, at, &n.dqda, &n.log_alpha, &n.dout, b, act, BOUNDS)?;
    n.actor.record_backward(rec, &n.actor_b, &n.s, &n.dout, true, false)?;
    n.actor.record_adam_ops(rec)?;
    // 3. The temperature (its loss terms read α before its update), then 4. the targets.
    rec.sac_alpha(&n.logp, &n.qmin, &n.log_alpha, &n.g_alpha, acc, (1, 2), b, l.target_entropy())?;
    rec.adam_with(&n.alpha_consts, &n.log_alpha, &n.g_alpha, &n.m_alpha, &n.v_alpha, 1)?;
    n.q1_t.record_soft_update(rec, &n.q1, c.tau)?;
    n.q2_t.record_soft_update(rec, &n.q2, c.tau)
}
