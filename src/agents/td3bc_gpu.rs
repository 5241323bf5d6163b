//! TD3+BC's step on a GPU (`--features gpu`, `device = "gpu"`; issue 26): the target with
//! policy smoothing, both critics and, every `policy_freq` steps, the actor (λ computed on the
//! device from the batch's |Q|) and the three target updates, as one submission. The host
//! normalises the states and draws the smoothing noise as the CPU step does; the two kinds of
//! step (with and without the actor) are each recorded once and replayed.

use super::Td3Bc;
use crate::agents::Batch;
use crate::agents::device::{CriticSlots, Session, read_back, record_twin_critics, write_all};
use crate::error::Result;
use crate::nn::gpu::{Acts, Cols, Gpu, GpuError, GpuNet, LossTerm, Tensor};
use crate::rng::Rng;

/// Loss slots: critic, actor, mean Q1, steps, actor steps.
const SLOTS: usize = 5;

pub(super) struct OnDevice {
    s: Session<Nets>,
}

struct Nets {
    actor: GpuNet,
    actor_t: GpuNet,
    q1: GpuNet,
    q2: GpuNet,
    q1_t: GpuNet,
    q2_t: GpuNet,
    actor_b: Acts,
    q_b: Acts,
    q1_b2: Acts,
    q2_b2: Acts,
    // Host inputs: normalised s and s′, a, r, not-done, the smoothing noise.
    s: Tensor,
    s2: Tensor,
    a: Tensor,
    r: Tensor,
    nd: Tensor,
    noise: Tensor,
    x: Tensor,
    x2: Tensor,
    xq: Tensor,
    y: Tensor,
    dq: Tensor,
    dq_actor: Tensor,
    lambda: Tensor,
    dpi: Tensor,
}

impl OnDevice {
    pub(super) fn new(gpu: Gpu) -> Result<Self> {
        Ok(OnDevice { s: Session::new(gpu, "td3bc", SLOTS)? })
    }

    pub(super) fn invalidate(&mut self) {
        self.s.invalidate();
    }

    fn upload(g: &Gpu, l: &Td3Bc) -> std::result::Result<Nets, GpuError> {
        let (b, obs, act) = (l.cfg.batch, l.obs_dim, l.act_dim);
        let actor = GpuNet::from_mlp(g, &l.actor, &l.opt_actor)?;
        let q1 = GpuNet::from_mlp(g, &l.q1, &l.opt_q1)?;
        Ok(Nets {
            actor_b: actor.acts(g, b)?,
            q_b: q1.acts(g, b)?,
            q1_b2: q1.acts(g, b)?,
            q2_b2: q1.acts(g, b)?,
            actor_t: GpuNet::frozen(g, &l.actor_t.layers)?,
            q2: GpuNet::from_mlp(g, &l.q2, &l.opt_q2)?,
            q1_t: GpuNet::frozen(g, &l.q1_t.layers)?,
            q2_t: GpuNet::frozen(g, &l.q2_t.layers)?,
            actor,
            q1,
            s: g.zeros(b * obs)?,
            s2: g.zeros(b * obs)?,
            a: g.zeros(b * act)?,
            r: g.zeros(b)?,
            nd: g.zeros(b)?,
            noise: g.zeros(b * act)?,
            x: g.zeros(b * (obs + act))?,
            x2: g.zeros(b * (obs + act))?,
            xq: g.zeros(b * (obs + act))?,
            y: g.zeros(b)?,
            dq: g.zeros(b)?,
            dq_actor: g.zeros(b)?,
            lambda: g.zeros(1)?,
            dpi: g.zeros(b * act)?,
        })
    }

    /// One step of the CPU's `Td3Bc::step` on the device: the kind with the actor every
    /// `policy_freq` steps, the one without between.
    pub(super) fn step(&mut self, l: &Td3Bc, batch: &Batch, rng: &mut Rng) -> Result<()> {
        let (b, act) = (l.cfg.batch, l.act_dim);
        self.s.check_rows(batch.rows(), b)?;
        let (s, s2) = (l.norm(&batch.s), l.norm(&batch.s2));
        let (pn, nc) = (l.cfg.policy_noise, l.cfg.noise_clip);
        let noise: Vec<f32> = (0..b * act).map(|_| (rng.normal() as f32 * pn).clamp(-nc, nc)).collect();
        let err = self.s.err();
        let (g, n) = self.s.nets_mut(|g| Self::upload(g, l))?;
        write_all(
            g,
            &[
                (&n.s, &s),
                (&n.s2, &s2),
                (&n.a, &batch.a),
                (&n.r, &batch.r),
                (&n.nd, &batch.not_done),
                (&n.noise, &noise),
            ],
        )
        .map_err(err)?;
        // The critics' Adam count after this step is sfujim's `total_it`.
        let with_actor = ((n.q1.updates() + 1) as usize).is_multiple_of(l.cfg.policy_freq.max(1));
        self.s.run(
            usize::from(with_actor),
            |rec, n| {
                n.q1.record_adam_consts(rec)?;
                n.q2.record_adam_consts(rec)?;
                if with_actor {
                    n.actor.record_adam_consts(rec)?;
                }
                Ok(())
            },
            |rec, n, acc| record_step(rec, n, l, acc, with_actor),
        )
    }

    /// Reads every network, Adam moment and the summed losses back into `l`.
    pub(super) fn sync(&mut self, l: &mut Td3Bc) -> Result<Vec<(f64, usize)>> {
        let Some((g, n)) = self.s.unsynced() else {
            return Ok(Vec::new());
        };
        read_back(
            g,
            vec![
                (&n.actor, &mut l.actor, Some(&mut l.opt_actor)),
                (&n.q1, &mut l.q1, Some(&mut l.opt_q1)),
                (&n.q2, &mut l.q2, Some(&mut l.opt_q2)),
                (&n.actor_t, &mut l.actor_t, None),
                (&n.q1_t, &mut l.q1_t, None),
                (&n.q2_t, &mut l.q2_t, None),
            ],
        )
        .map_err(self.s.err())?;
        let acc = self.s.take_sums(&["critic", "actor"])?;
        let (all, actor) = (acc[3] as usize, acc[4] as usize);
        Ok(vec![(f64::from(acc[0]), all), (f64::from(acc[1]), actor), (f64::from(acc[2]), all)])
    }
}

fn record_step(
    rec: &mut crate::nn::gpu::Recorder,
    n: &Nets,
    l: &Td3Bc,
    acc: &Tensor,
    with_actor: bool,
) -> std::result::Result<(), GpuError> {
    let c = &l.cfg;
    let (b, obs, act) = (c.batch, l.obs_dim, l.act_dim);
    let sa = obs + act;
    // Target: y = r + γ·nd·min Q_target(s′, clip(π_target(s′) + ε, ±1)).
    n.actor_t.record_forward(rec, &n.actor_b, &n.s2)?;
    rec.copy_cols(&n.s2, Cols::whole(obs), &n.x2, Cols::at(sa, 0), b, obs)?;
    rec.perturb(n.actor_b.output(), &n.noise, &n.x2, Cols::at(sa, obs), b, act, 1.0)?;
    n.q1_t.record_forward(rec, &n.q1_b2, &n.x2)?;
    n.q2_t.record_forward(rec, &n.q2_b2, &n.x2)?;
    rec.double_q_target(n.q1_b2.output(), n.q2_b2.output(), &n.r, &n.nd, &n.y, b, 1, 1.0, c.gamma)?;
    // The critics (`agents::critic_step`).
    rec.copy_cols(&n.s, Cols::whole(obs), &n.x, Cols::at(sa, 0), b, obs)?;
    rec.copy_cols(&n.a, Cols::whole(act), &n.x, Cols::at(sa, obs), b, act)?;
    let slots = CriticSlots { loss: 0, q_mean: Some(2), count: 3 };
    record_twin_critics(rec, [&n.q1, &n.q2], &n.q_b, &n.x, &n.y, &n.dq, acc, &slots, b)?;
    if !with_actor {
        return Ok(());
    }
    // The actor: −λ·mean Q1(s, π(s)) + mean (π(s) − a)², λ = α / mean|Q1|.
    n.actor.record_forward(rec, &n.actor_b, &n.s)?;
    let pi = n.actor_b.output();
    rec.copy_cols(&n.s, Cols::whole(obs), &n.xq, Cols::at(sa, 0), b, obs)?;
    rec.copy_cols(pi, Cols::whole(act), &n.xq, Cols::at(sa, obs), b, act)?;
    n.q1.record_forward(rec, &n.q_b, &n.xq)?;
    rec.td3bc_lambda(n.q_b.output(), &n.lambda, acc, 1, b, c.alpha)?;
    rec.loss_sum(LossTerm::SquaredError, pi, Some(&n.a), acc, b * act, 1, 4, 1.0 / (b * act) as f32)?;
    rec.write(&n.dq_actor, &vec![1.0 / b as f32; b])?;
    n.q1.record_backward(rec, &n.q_b, &n.xq, &n.dq_actor, false, true)?;
    rec.td3bc_dpi(n.q_b.input_grad(), Cols::at(sa, obs), pi, &n.a, &n.lambda, &n.dpi, b, act)?;
    n.actor.record_backward(rec, &n.actor_b, &n.s, &n.dpi, true, false)?;
    n.actor.record_adam_ops(rec)?;
    n.q1_t.record_soft_update(rec, &n.q1, c.tau)?;
    n.q2_t.record_soft_update(rec, &n.q2, c.tau)?;
    n.actor_t.record_soft_update(rec, &n.actor, c.tau)
}
