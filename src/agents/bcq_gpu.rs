//! BCQ's training step on a GPU (`--features gpu`, `device = "gpu"`; issue 26): the VAE, critic
//! and actor updates and the three target updates of [`Bcq::step`] recorded as one
//! submission, with no read back. The host samples the batch and draws the step's noise from
//! the same stream in the same order as the CPU step (so a device run follows the CPU run up to
//! rounding, which the tests bound), uploads them, and replays the step recorded the first time.
//! Losses are summed on the device and read at [`Bcq::sync`], with every network and Adam moment,
//! into the host copy that acts and checkpoints.
//! The generative model is [`GpuCvae`], the rollout-policy fit's device CVAE.

use super::Bcq;
use crate::agents::Batch;
use crate::agents::device::{CriticSlots, Session, read_back, record_twin_critics, write_all};
use crate::error::{Error, Result};
use crate::models::cvae::gpu::{GpuCvae, LossSlots};
use crate::nn::Adam;
use crate::nn::gpu::{Acts, Cols, Gpu, GpuError, GpuNet, LossTerm, NO_SLOT, Plan, Tensor};
use crate::rng::Rng;

/// Loss slots on the device: critic, actor, VAE, mean Q1, steps.
const SLOTS: usize = 5;
const STEPS: usize = 4;

/// BCQ's training state on a GPU.
pub(super) struct OnDevice {
    /// The networks, the recorded step and the (Σ loss per [`SLOTS`]) since the last sync.
    s: Session<Nets>,
    /// Acting on the device (an evaluation's batched action selection), made at its first use
    /// for as many states as it was asked for; it reads the session's nets, so it goes with them.
    eval: std::sync::Mutex<Option<Eval>>,
}

/// The host's per-step inputs.
struct Io {
    s: Tensor,
    a: Tensor,
    r: Tensor,
    nd: Tensor,
    /// Next states, each repeated `target_samples` times.
    s2r: Tensor,
    /// The VAE step's noise, the target's latents, the actor's latents.
    eps: Tensor,
    z2: Tensor,
    za: Tensor,
}

struct Nets {
    actor: GpuNet,
    actor_t: GpuNet,
    q1: GpuNet,
    q2: GpuNet,
    q1_t: GpuNet,
    q2_t: GpuNet,
    vae: GpuCvae,
    io: Io,
    // Activations at batch rows (b) and at target rows (b·k).
    dec_b: Acts,
    dec_bk: Acts,
    actor_b: Acts,
    actor_bk: Acts,
    q_b: Acts,
    q1_bk: Acts,
    q2_bk: Acts,
    // Inputs built on the device and gradients between nets.
    x_sa: Tensor,
    xd2: Tensor,
    x2: Tensor,
    xd_a: Tensor,
    xa: Tensor,
    xq: Tensor,
    y: Tensor,
    dq: Tensor,
    dq_actor: Tensor,
    dout: Tensor,
}

/// Buffers and the recorded pass of acting for `cap` states at once, `n` decoded actions each.
struct Eval {
    cap: usize,
    /// `[s | z]` of every candidate, written by the host.
    xd: Tensor,
    x: Tensor,
    xq: Tensor,
    dec: Acts,
    actor: Acts,
    q: Acts,
    /// The chosen action per state, `[cap, act]`.
    best: Tensor,
    plan: Plan,
}

impl OnDevice {
    pub(super) fn new(gpu: Gpu) -> Result<Self> {
        Ok(OnDevice { s: Session::new(gpu, "bcq", SLOTS)?, eval: std::sync::Mutex::new(None) })
    }

    /// The host copy is newer: upload it before the next step.
    pub(super) fn invalidate(&mut self) {
        self.s.invalidate();
        *self.eval.get_mut().unwrap_or_else(|p| p.into_inner()) = None;
    }

    /// Whether the device holds the networks (it acts with them only when it does).
    pub(super) fn holds_nets(&self) -> bool {
        self.s.nets().is_some()
    }

    /// [`Bcq::select_many`]'s pass on the device: `xd` holds `[s | z]` for `states` states × `n`
    /// candidates (the host drew z from each state's stream); returns the chosen actions,
    /// `[states, act]`. The device's weights must be the host copy's (the training loop syncs
    /// before it evaluates).
    pub(super) fn select(&self, bcq: &Bcq, xd: &[f32], states: usize) -> std::result::Result<Vec<f32>, GpuError> {
        let n =
            self.s.nets().ok_or_else(|| GpuError::Shape { op: "bcq select", msg: "no nets on the device".into() })?;
        let g = self.s.gpu();
        let (per, obs, act, l) = (bcq.cfg.act_samples, bcq.obs_dim, bcq.act_dim, bcq.vae.latent);
        let mut slot = self.eval.lock().unwrap_or_else(|p| p.into_inner());
        if slot.as_ref().is_none_or(|e| e.cap < states) {
            *slot = Some(record_select(g, n, bcq, states)?);
        }
        let e = slot.as_ref().expect("made above");
        // Rows past `states` keep whatever they held: rows do not interact, and their choices
        // are not read.
        let mut full = xd.to_vec();
        full.resize(e.cap * per * (obs + l), 0.0);
        g.write(&e.xd, &full)?;
        let mut rec = g.record();
        rec.replay(&e.plan);
        rec.submit();
        let mut best = g.download(&e.best)?;
        best.truncate(states * act);
        Ok(best)
    }

    fn upload(g: &Gpu, bcq: &Bcq) -> std::result::Result<Nets, GpuError> {
        let (b, k) = (bcq.cfg.batch, bcq.cfg.target_samples);
        let (obs, act, l) = (bcq.obs_dim, bcq.act_dim, bcq.vae.latent);
        let trainable = |net: &crate::nn::mlp::Mlp, adam: &Adam| GpuNet::from_mlp(g, net, adam);
        let vae = GpuCvae::new(g, &bcq.vae, &bcq.opt_vae, b)?;
        let actor = trainable(&bcq.actor, &bcq.opt_actor)?;
        let q1 = trainable(&bcq.q1, &bcq.opt_q1)?;
        Ok(Nets {
            dec_b: vae.decoder().acts(g, b)?,
            dec_bk: vae.decoder().acts(g, b * k)?,
            actor_b: actor.acts(g, b)?,
            actor_bk: actor.acts(g, b * k)?,
            q_b: q1.acts(g, b)?,
            q1_bk: q1.acts(g, b * k)?,
            q2_bk: q1.acts(g, b * k)?,
            actor_t: GpuNet::frozen(g, &bcq.actor_t.layers)?,
            q2: trainable(&bcq.q2, &bcq.opt_q2)?,
            q1_t: GpuNet::frozen(g, &bcq.q1_t.layers)?,
            q2_t: GpuNet::frozen(g, &bcq.q2_t.layers)?,
            actor,
            q1,
            vae,
            io: Io {
                s: g.zeros(b * obs)?,
                a: g.zeros(b * act)?,
                r: g.zeros(b)?,
                nd: g.zeros(b)?,
                s2r: g.zeros(b * k * obs)?,
                eps: g.zeros(b * l)?,
                z2: g.zeros(b * k * l)?,
                za: g.zeros(b * l)?,
            },
            x_sa: g.zeros(b * (obs + act))?,
            xd2: g.zeros(b * k * (obs + l))?,
            x2: g.zeros(b * k * (obs + act))?,
            xd_a: g.zeros(b * (obs + l))?,
            xa: g.zeros(b * (obs + act))?,
            xq: g.zeros(b * (obs + act))?,
            y: g.zeros(b)?,
            dq: g.zeros(b)?,
            dq_actor: g.zeros(b)?,
            dout: g.zeros(b * act)?,
        })
    }

    /// One step of [`Bcq::step`] on the device. The noise is drawn here, from `rng`, in the
    /// CPU step's order.
    pub(super) fn step(&mut self, bcq: &Bcq, batch: &Batch, rng: &mut Rng) -> Result<()> {
        let (b, k) = (bcq.cfg.batch, bcq.cfg.target_samples);
        let (obs, l) = (bcq.obs_dim, bcq.vae.latent);
        self.s.check_rows(batch.rows(), b)?;
        let eps: Vec<f32> = (0..b * l).map(|_| rng.normal() as f32).collect();
        let z2: Vec<f32> = (0..b * k * l).map(|_| (rng.normal() as f32).clamp(-0.5, 0.5)).collect();
        let za: Vec<f32> = (0..b * l).map(|_| (rng.normal() as f32).clamp(-0.5, 0.5)).collect();
        let mut s2r = Vec::with_capacity(b * k * obs);
        for row in batch.s2.chunks(obs) {
            for _ in 0..k {
                s2r.extend_from_slice(row);
            }
        }
        let err = self.s.err();
        let (g, n) = self.s.nets_mut(|g| Self::upload(g, bcq))?;
        let io = &n.io;
        write_all(
            g,
            &[
                (&io.s, &batch.s),
                (&io.a, &batch.a),
                (&io.r, &batch.r),
                (&io.nd, &batch.not_done),
                (&io.s2r, &s2r),
                (&io.eps, &eps),
                (&io.z2, &z2),
                (&io.za, &za),
            ],
        )
        .map_err(err)?;
        self.s.run(
            0,
            |rec, n| {
                n.vae.record_adam_consts(rec)?;
                [&mut n.q1, &mut n.q2, &mut n.actor].into_iter().try_for_each(|net| net.record_adam_consts(rec))
            },
            |rec, n, acc| record_step(rec, n, bcq, acc),
        )
    }

    /// Reads every network, Adam moment and the summed losses back into `bcq`; returns each
    /// loss column's (sum, steps) since the last call.
    pub(super) fn sync(&mut self, bcq: &mut Bcq) -> Result<Vec<(f64, usize)>> {
        let err = self.s.err();
        let Some((g, n)) = self.s.unsynced() else {
            return Ok(Vec::new());
        };
        let b = &mut *bcq;
        read_back(
            g,
            vec![
                (&n.actor, &mut b.actor, Some(&mut b.opt_actor)),
                (&n.q1, &mut b.q1, Some(&mut b.opt_q1)),
                (&n.q2, &mut b.q2, Some(&mut b.opt_q2)),
                (&n.actor_t, &mut b.actor_t, None),
                (&n.q1_t, &mut b.q1_t, None),
                (&n.q2_t, &mut b.q2_t, None),
            ],
        )
        .and_then(|()| n.vae.read(g, &mut b.vae, &mut b.opt_vae))
        .map_err(err)?;
        let acc = self.s.take_sums(&["critic", "actor", "vae"])?;
        if bcq.q1.layers.iter().any(|x| x.w.iter().any(|w| !w.is_finite())) {
            return Err(Error::Diverged("bcq on the GPU: a non-finite critic weight".into()));
        }
        let counted = acc[STEPS] as usize;
        Ok(acc[..STEPS].iter().map(|v| (f64::from(*v), counted)).collect())
    }
}

/// Records acting for `cap` states: decode every candidate, perturb it with the actor, score it
/// with Q1 and keep each state's best (`Bcq::select_many`).
fn record_select(g: &Gpu, n: &Nets, bcq: &Bcq, cap: usize) -> std::result::Result<Eval, GpuError> {
    let (per, obs, act, l) = (bcq.cfg.act_samples, bcq.obs_dim, bcq.act_dim, bcq.vae.latent);
    let rows = cap * per;
    let (sa, sl) = (obs + act, obs + l);
    let e = Eval {
        cap,
        xd: g.zeros(rows * sl)?,
        x: g.zeros(rows * sa)?,
        xq: g.zeros(rows * sa)?,
        dec: n.vae.decoder().acts(g, rows)?,
        actor: n.actor.acts(g, rows)?,
        q: n.q1.acts(g, rows)?,
        best: g.zeros(cap * act)?,
        plan: Plan::default(),
    };
    let mut rec = g.record();
    n.vae.decoder().record_forward(&mut rec, &e.dec, &e.xd)?;
    let a = e.dec.output();
    for dst in [&e.x, &e.xq] {
        rec.copy_cols(&e.xd, Cols::at(sl, 0), dst, Cols::at(sa, 0), rows, obs)?;
    }
    rec.copy_cols(a, Cols::whole(act), &e.x, Cols::at(sa, obs), rows, act)?;
    n.actor.record_forward(&mut rec, &e.actor, &e.x)?;
    rec.perturb(a, e.actor.output(), &e.xq, Cols::at(sa, obs), rows, act, bcq.cfg.phi)?;
    n.q1.record_forward(&mut rec, &e.q, &e.xq)?;
    rec.argmax_rows(e.q.output(), &e.xq, Cols::at(sa, obs), &e.best, cap, per, act)?;
    let plan = rec.plan_since(0);
    Ok(Eval { plan, ..e })
}

/// Records the step's operations (after the Adam constants): what [`OnDevice::step`] keeps as
/// its [`Plan`].
fn record_step(
    rec: &mut crate::nn::gpu::Recorder,
    n: &Nets,
    bcq: &Bcq,
    acc: &Tensor,
) -> std::result::Result<(), GpuError> {
    let c = &bcq.cfg;
    let (b, k) = (c.batch, c.target_samples);
    let (obs, act, l) = (bcq.obs_dim, bcq.act_dim, bcq.vae.latent);
    let sa = obs + act;
    let io = &n.io;
    // [s | block] of `rows` rows in `dst` (`width` = the block's width).
    let build = |rec: &mut crate::nn::gpu::Recorder,
                 s: &Tensor,
                 block: &Tensor,
                 dst: &Tensor,
                 rows: usize,
                 width: usize|
     -> std::result::Result<(), GpuError> {
        rec.copy_cols(s, Cols::whole(obs), dst, Cols::at(obs + width, 0), rows, obs)?;
        rec.copy_cols(block, Cols::whole(width), dst, Cols::at(obs + width, obs), rows, width)
    };
    // 1. The VAE (`Cvae::step`): its loss recon + w·KL into the VAE slot.
    build(rec, &io.s, &io.a, &n.x_sa, b, act)?;
    let kl_scale = bcq.vae.cfg.kl_weight / (b * l) as f32;
    let slots = LossSlots { recon: 2, kl: 2, kl_scale, count: NO_SLOT };
    n.vae.record_step(rec, &n.x_sa, &io.s, &io.a, &io.eps, acc, slots)?;
    let dec = n.vae.decoder();
    // 2. The critics' target over k decoded, perturbed actions per next state.
    build(rec, &io.s2r, &io.z2, &n.xd2, b * k, l)?;
    dec.record_forward(rec, &n.dec_bk, &n.xd2)?;
    let a2 = n.dec_bk.output();
    build(rec, &io.s2r, a2, &n.x2, b * k, act)?;
    n.actor_t.record_forward(rec, &n.actor_bk, &n.x2)?;
    rec.perturb(a2, n.actor_bk.output(), &n.x2, Cols::at(sa, obs), b * k, act, c.phi)?;
    n.q1_t.record_forward(rec, &n.q1_bk, &n.x2)?;
    n.q2_t.record_forward(rec, &n.q2_bk, &n.x2)?;
    rec.double_q_target(n.q1_bk.output(), n.q2_bk.output(), &io.r, &io.nd, &n.y, b, k, c.lambda, c.gamma)?;
    // The critics, one after the other towards y (`agents::critic_step`).
    let slots = CriticSlots { loss: 0, q_mean: Some(3), count: NO_SLOT };
    record_twin_critics(rec, [&n.q1, &n.q2], &n.q_b, &n.x_sa, &n.y, &n.dq, acc, &slots, b)?;
    // 3. The actor: maximise Q1(s, clamp(a_vae + φ·ξ(s, a_vae))).
    build(rec, &io.s, &io.za, &n.xd_a, b, l)?;
    dec.record_forward(rec, &n.dec_b, &n.xd_a)?;
    let av = n.dec_b.output();
    build(rec, &io.s, av, &n.xa, b, act)?;
    n.actor.record_forward(rec, &n.actor_b, &n.xa)?;
    let out = n.actor_b.output();
    rec.copy_cols(&io.s, Cols::whole(obs), &n.xq, Cols::at(sa, 0), b, obs)?;
    rec.perturb(av, out, &n.xq, Cols::at(sa, obs), b, act, c.phi)?;
    n.q1.record_forward(rec, &n.q_b, &n.xq)?;
    rec.loss_sum(LossTerm::Value, n.q_b.output(), None, acc, b, 1, STEPS, -1.0 / b as f32)?;
    rec.write(&n.dq_actor, &vec![-1.0 / b as f32; b])?;
    n.q1.record_backward(rec, &n.q_b, &n.xq, &n.dq_actor, false, true)?;
    rec.perturb_grad(av, out, n.q_b.input_grad(), Cols::at(sa, obs), &n.dout, b, act, c.phi)?;
    n.actor.record_backward(rec, &n.actor_b, &n.xa, &n.dout, true, false)?;
    n.actor.record_adam_ops(rec)?;
    // 4. The targets.
    n.q1_t.record_soft_update(rec, &n.q1, c.tau)?;
    n.q2_t.record_soft_update(rec, &n.q2, c.tau)?;
    n.actor_t.record_soft_update(rec, &n.actor, c.tau)
}
