//! BCQ, continuous (sfujim/BCQ `continuous_BCQ/BCQ.py`; DESIGN.md §8, research/anchors.md §6):
//! a perturbation actor ξ([s, a]) → φ·tanh(·) with φ = 0.05 added to VAE-decoded actions,
//! twin critics 400-300, the CVAE as generative model, targets over 10 decoded actions with
//! Q = λ·min + (1 − λ)·max (λ = 0.75), γ = 0.99, τ = 0.005, Adam 1e-3, batch 100; acting by
//! argmax Q1 over 100 decoded, perturbed actions.
//!
//! Hyperparameters are `[learner.bcq]` (`pipeline::config::BcqParams`; CDG's CABI: OfflineRL's).
//! Batches mix real and imagined rows (ROMI: 90 : 10). Every random draw comes from streams of
//! the seed; network arithmetic is independent of the thread count.

use super::Batch;
use crate::data::Transitions;
use crate::envs::eval::Policy;
use crate::error::{Error, Result};
use crate::models::cvae::{Cvae, CvaeConfig};
use crate::nn::Adam;
use crate::nn::concat_cols;
use crate::nn::dense::Activation;
use crate::nn::mlp::Mlp;
use crate::rng::Rng;
use serde::{Deserialize, Serialize};

#[cfg(feature = "gpu")]
#[path = "bcq_gpu.rs"]
mod gpu;

/// Fixed row blocks for the large inference passes (target over 10 actions per state, acting
/// over 100): part of the arithmetic's layout, not of the scheduling.
#[doc(hidden)]
pub const SHARDS: usize = 2;

/// Hyperparameters (sfujim defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BcqConfig {
    /// Perturbation scale φ.
    pub phi: f32,
    /// Soft clipped double-Q weight λ.
    pub lambda: f32,
    /// Discount γ.
    pub gamma: f32,
    /// Target update rate τ.
    pub tau: f32,
    /// Learning rate (actor, critics, VAE).
    pub lr: f32,
    /// Batch size.
    pub batch: usize,
    /// Imagined rows per batch (ROMI: 10 of 100).
    pub imagined_per_batch: usize,
    /// Actions decoded per next state for the target.
    pub target_samples: usize,
    /// Actions decoded per state when acting.
    pub act_samples: usize,
    /// Sample real rows ∝ ROMI's return weight (the mix's `weight` column) instead of uniformly.
    #[serde(default)]
    pub weighted_real: bool,
    /// The perturbation actor's learning rate, where it is not `lr` (OfflineRL's `jitter_lr`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actor_lr: Option<f32>,
    /// The critics' learning rate, where it is not `lr`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critic_lr: Option<f32>,
    /// The VAE's learning rate, where it is not `lr`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vae_lr: Option<f32>,
    /// The actor's hidden widths, where they are not sfujim's 400-300.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actor_hidden: Option<Vec<usize>>,
    /// The critics' hidden widths, where they are not sfujim's 400-300.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critic_hidden: Option<Vec<usize>>,
    /// The VAE's hidden width (both layers of encoder and decoder), where it is not sfujim's
    /// 750: the smoke profile shrinks it so a test's BCQ steps take milliseconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vae_hidden: Option<usize>,
    /// The KL term's weight in the VAE loss (both terms element means), where it is not
    /// sfujim's 0.5.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vae_kl_weight: Option<f32>,
}

/// sfujim's hidden widths of the actor and the critics.
pub const HIDDEN: [usize; 2] = [400, 300];

impl Default for BcqConfig {
    fn default() -> Self {
        BcqConfig {
            phi: 0.05,
            lambda: 0.75,
            gamma: 0.99,
            tau: 0.005,
            lr: 1e-3,
            batch: 100,
            imagined_per_batch: 10,
            target_samples: 10,
            act_samples: 100,
            weighted_real: false,
            actor_lr: None,
            critic_lr: None,
            vae_lr: None,
            actor_hidden: None,
            critic_hidden: None,
            vae_hidden: None,
            vae_kl_weight: None,
        }
    }
}

/// Losses of one step.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct StepLog {
    /// Critic loss (both critics).
    pub critic_loss: f64,
    /// Actor loss (−mean Q1).
    pub actor_loss: f64,
    /// VAE loss (recon + ½·KL).
    pub vae_loss: f64,
    /// Mean Q1 on the batch.
    pub q_mean: f64,
}

/// The agent.
pub struct Bcq {
    /// Hyperparameters.
    pub cfg: BcqConfig,
    /// State width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    #[doc(hidden)]
    pub actor: Mlp,
    actor_t: Mlp,
    #[doc(hidden)]
    pub q1: Mlp,
    q2: Mlp,
    q1_t: Mlp,
    q2_t: Mlp,
    /// The generative model.
    pub vae: Cvae,
    opt_actor: Adam,
    opt_q1: Adam,
    opt_q2: Adam,
    opt_vae: Adam,
    /// Training on a GPU ([`Learner::use_gpu`](super::learner::Learner::use_gpu)): the host
    /// copy above is what acts and checkpoints, brought up to date by
    /// [`Learner::sync`](super::learner::Learner::sync).
    #[cfg(feature = "gpu")]
    dev: Option<gpu::OnDevice>,
}

impl Bcq {
    /// Fresh networks for states of width `obs_dim` and actions of width `act_dim`.
    pub fn new(cfg: BcqConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Self {
        let mut r = Rng::stream(seed, "bcq-init", 0);
        let sizes = |hidden: &Option<Vec<usize>>, out: usize| {
            let mut s = vec![obs_dim + act_dim];
            s.extend(hidden.as_deref().unwrap_or(&HIDDEN));
            s.push(out);
            s
        };
        let actor = Mlp::new(&sizes(&cfg.actor_hidden, act_dim), Activation::Relu, Activation::Tanh, &mut r);
        let q1 = Mlp::new(&sizes(&cfg.critic_hidden, 1), Activation::Relu, Activation::Linear, &mut r);
        let q2 = Mlp::new(&sizes(&cfg.critic_hidden, 1), Activation::Relu, Activation::Linear, &mut r);
        let d = CvaeConfig::default();
        let vae_cfg = CvaeConfig {
            lr: cfg.vae_lr.unwrap_or(cfg.lr),
            batch: cfg.batch,
            kl_weight: cfg.vae_kl_weight.unwrap_or(d.kl_weight),
            hidden: cfg.vae_hidden.unwrap_or(d.hidden),
            ..d
        };
        let vae = Cvae::new(vae_cfg, obs_dim, act_dim, seed ^ 0xB0C0);
        let (actor_lr, critic_lr) = (cfg.actor_lr.unwrap_or(cfg.lr), cfg.critic_lr.unwrap_or(cfg.lr));
        Bcq {
            opt_actor: Adam::new(actor_lr, &actor.sizes()),
            opt_q1: Adam::new(critic_lr, &q1.sizes()),
            opt_q2: Adam::new(critic_lr, &q2.sizes()),
            opt_vae: Adam::new(vae.cfg.lr, &vae.sizes()),
            actor_t: actor.clone(),
            q1_t: q1.clone(),
            q2_t: q2.clone(),
            actor,
            q1,
            q2,
            vae,
            cfg,
            obs_dim,
            act_dim,
            #[cfg(feature = "gpu")]
            dev: None,
        }
    }

    /// Reads a GPU's training state back into the host copy; returns each loss's (sum, steps)
    /// since the last call. Nothing to do on the CPU.
    pub fn sync(&mut self) -> Result<Vec<(f64, usize)>> {
        #[cfg(feature = "gpu")]
        if let Some(r) = super::device::with_device(self, |l| &mut l.dev, |d, l| d.sync(l)) {
            return r;
        }
        Ok(Vec::new())
    }

    /// Perturbed actions clamp(a + φ·ξ([s, a]), ±1).
    #[doc(hidden)]
    pub fn perturb(&self, net: &Mlp, s: &[f32], a: &[f32]) -> Vec<f32> {
        let out = net.forward_par(&concat_cols(s, self.obs_dim, a, self.act_dim), a.len() / self.act_dim, SHARDS);
        a.iter().zip(&out).map(|(x, o)| (x + self.cfg.phi * o).clamp(-1.0, 1.0)).collect()
    }

    /// One gradient step on a batch (s, a, r, s′, not_done) with its own noise stream.
    pub fn step(&mut self, batch: &Batch, rng: &mut Rng) -> Result<StepLog> {
        #[cfg(feature = "gpu")]
        if let Some(r) = super::device::with_device(self, |l| &mut l.dev, |d, l| d.step(l, batch, rng)) {
            r?;
            return Ok(StepLog { critic_loss: f64::NAN, actor_loss: f64::NAN, vae_loss: f64::NAN, q_mean: f64::NAN });
        }
        let Batch { s, a, r, s2, not_done } = batch;
        let (obs_dim, act_dim) = (self.obs_dim, self.act_dim);
        let b = batch.rows();
        // 1. VAE.
        let eps: Vec<f32> = (0..b * self.vae.latent).map(|_| rng.normal() as f32).collect();
        let vl = self.vae.step(&mut self.opt_vae, s, a, &eps);
        // 2. Critic target over `target_samples` decoded actions per next state.
        let k = self.cfg.target_samples;
        let mut s2r = Vec::with_capacity(b * k * obs_dim);
        for i in 0..b {
            for _ in 0..k {
                s2r.extend_from_slice(&s2[i * obs_dim..(i + 1) * obs_dim]);
            }
        }
        let a2 = self.vae.sample_par(&s2r, rng, SHARDS);
        let a2p = self.perturb(&self.actor_t, &s2r, &a2);
        let x2 = concat_cols(&s2r, obs_dim, &a2p, act_dim);
        let (t1, t2) =
            crate::nn::join(|| self.q1_t.forward_par(&x2, b * k, SHARDS), || self.q2_t.forward_par(&x2, b * k, SHARDS));
        let lam = self.cfg.lambda;
        let mut y = Vec::with_capacity(b);
        for i in 0..b {
            let mut best = f32::NEG_INFINITY;
            for j in 0..k {
                let (u, v) = (t1[i * k + j], t2[i * k + j]);
                best = best.max(lam * u.min(v) + (1.0 - lam) * u.max(v));
            }
            y.push(r[i] + not_done[i] * self.cfg.gamma * best);
        }
        let x = concat_cols(s, obs_dim, a, act_dim);
        // The two critics' steps share nothing but their inputs: side by side, same bits.
        let ((l1, q_mean), (l2, _)) = crate::nn::join(
            || super::critic_step(&mut self.q1, &mut self.opt_q1, &x, &y),
            || super::critic_step(&mut self.q2, &mut self.opt_q2, &x, &y),
        );
        let critic_loss = l1 + l2;
        // 3. Actor: maximise Q1(s, ξ(s, a_vae)).
        let av = self.vae.sample(s, rng);
        let xa = concat_cols(s, obs_dim, &av, act_dim);
        let out = self.actor.forward(&xa, b);
        let pert: Vec<f32> = av.iter().zip(&out).map(|(x, o)| (x + self.cfg.phi * o).clamp(-1.0, 1.0)).collect();
        let xq = concat_cols(s, obs_dim, &pert, act_dim);
        let qv = std::cell::Cell::new(0.0f64);
        let (_, dxq) = self.q1.grad(
            &xq,
            b,
            |q| {
                qv.set(q.iter().map(|v| *v as f64).sum::<f64>() / b as f64);
                vec![-1.0 / b as f32; q.len()]
            },
            true,
        );
        let phi = self.cfg.phi;
        let dout: Vec<f32> = (0..b * act_dim)
            .map(|i| {
                let (row, j) = (i / act_dim, i % act_dim);
                let raw = av[i] + phi * out[i];
                if raw.abs() >= 1.0 { 0.0 } else { dxq[row * (obs_dim + act_dim) + obs_dim + j] * phi }
            })
            .collect();
        let (ga, _) = self.actor.grad(&xa, b, |_| dout.clone(), false);
        self.actor.apply(&mut self.opt_actor, &ga);
        // 4. Targets.
        let tau = self.cfg.tau;
        self.q1_t.soft_update(&self.q1, tau);
        self.q2_t.soft_update(&self.q2, tau);
        self.actor_t.soft_update(&self.actor, tau);
        let log = StepLog {
            critic_loss,
            actor_loss: -qv.get(),
            vae_loss: vl.recon + self.vae.cfg.kl_weight as f64 * vl.kl,
            q_mean,
        };
        if !(log.critic_loss.is_finite() && log.actor_loss.is_finite() && log.vae_loss.is_finite()) {
            return Err(Error::Diverged(format!(
                "bcq: critic {} actor {} vae {}",
                log.critic_loss, log.actor_loss, log.vae_loss
            )));
        }
        Ok(log)
    }

    /// Every network and optimiser moment (a resumable training state).
    pub fn put(&self, t: &mut std::collections::BTreeMap<String, crate::nn::safetensors::F32Tensor>) {
        for (name, net) in [
            ("actor", &self.actor),
            ("actor_target", &self.actor_t),
            ("q1", &self.q1),
            ("q2", &self.q2),
            ("q1_target", &self.q1_t),
            ("q2_target", &self.q2_t),
        ] {
            net.put(name, t);
        }
        self.vae.put("vae", t);
        for (name, o) in [
            ("adam.actor", &self.opt_actor),
            ("adam.q1", &self.opt_q1),
            ("adam.q2", &self.opt_q2),
            ("adam.vae", &self.opt_vae),
        ] {
            o.put(name, t);
        }
    }

    /// Restores what [`Bcq::put`] wrote.
    pub fn take(
        &mut self,
        t: &std::collections::BTreeMap<String, crate::nn::safetensors::F32Tensor>,
    ) -> std::result::Result<(), String> {
        for (name, net) in [
            ("actor", &mut self.actor),
            ("actor_target", &mut self.actor_t),
            ("q1", &mut self.q1),
            ("q2", &mut self.q2),
            ("q1_target", &mut self.q1_t),
            ("q2_target", &mut self.q2_t),
        ] {
            net.take(name, t)?;
        }
        self.vae.take("vae", t)?;
        for (name, o) in [
            ("adam.actor", &mut self.opt_actor),
            ("adam.q1", &mut self.opt_q1),
            ("adam.q2", &mut self.opt_q2),
            ("adam.vae", &mut self.opt_vae),
        ] {
            o.take(name, t)?;
        }
        #[cfg(feature = "gpu")]
        if let Some(d) = &mut self.dev {
            d.invalidate();
        }
        Ok(())
    }

    /// What acting needs (actor, Q1, Q2, VAE; no targets, no optimiser): a trained agent's file.
    pub fn put_policy(&self, t: &mut std::collections::BTreeMap<String, crate::nn::safetensors::F32Tensor>) {
        for (name, net) in [("actor", &self.actor), ("q1", &self.q1), ("q2", &self.q2)] {
            net.put(name, t);
        }
        self.vae.put("vae", t);
    }

    /// Restores what [`Bcq::put_policy`] wrote.
    pub fn take_policy(
        &mut self,
        t: &std::collections::BTreeMap<String, crate::nn::safetensors::F32Tensor>,
    ) -> std::result::Result<(), String> {
        for (name, net) in [("actor", &mut self.actor), ("q1", &mut self.q1), ("q2", &mut self.q2)] {
            net.take(name, t)?;
        }
        #[cfg(feature = "gpu")]
        if let Some(d) = &mut self.dev {
            d.invalidate();
        }
        self.vae.take("vae", t)
    }

    /// Acts: `act_samples` decoded and perturbed actions, argmax Q1.
    pub fn select(&self, obs: &[f32], rng: &mut Rng) -> Vec<f32> {
        self.select_many(&[obs], &mut [rng]).swap_remove(0)
    }

    /// [`Bcq::select`] for several states, each with its own stream, in one pass through the
    /// networks (an evaluation step of 20 episodes is 2000 rows instead of 20 × 100). Rows of
    /// a GEMM do not interact, so each action is bit-identical to a lone `select`. Training on
    /// a GPU, the pass runs there (the same draws; the device's rounding), on the weights the
    /// last sync read back.
    pub fn select_many(&self, obs: &[&[f32]], rngs: &mut [&mut Rng]) -> Vec<Vec<f32>> {
        let (obs_dim, act_dim, n, l) = (self.obs_dim, self.act_dim, self.cfg.act_samples, self.vae.latent);
        let mut sr = Vec::with_capacity(obs.len() * n * obs_dim);
        let mut z = Vec::with_capacity(obs.len() * n * l);
        for (o, rng) in obs.iter().zip(rngs.iter_mut()) {
            for _ in 0..n {
                sr.extend_from_slice(o);
            }
            // The draws of `Cvae::sample_par` for these n rows, from this state's stream.
            z.extend((0..n * l).map(|_| (rng.normal() as f32).clamp(-0.5, 0.5)));
        }
        #[cfg(feature = "gpu")]
        if let Some(d) = self.dev.as_ref().filter(|d| d.holds_nets()) {
            match d.select(self, &concat_cols(&sr, obs_dim, &z, l), obs.len()) {
                Ok(best) => return best.chunks(act_dim).map(<[f32]>::to_vec).collect(),
                Err(e) => tracing::warn!("bcq: acting on the GPU failed ({e}); acting with the host copy"),
            }
        }
        let a = self.vae.decode_par(&sr, &z, SHARDS);
        let p = self.perturb(&self.actor, &sr, &a);
        let q = self.q1.forward_par(&concat_cols(&sr, obs_dim, &p, act_dim), obs.len() * n, SHARDS);
        (0..obs.len())
            .map(|k| {
                let q = &q[k * n..(k + 1) * n];
                let best = k * n + (0..n).max_by(|x, y| q[*x].total_cmp(&q[*y]).then(y.cmp(x))).expect("n > 0");
                p[best * act_dim..(best + 1) * act_dim].to_vec()
            })
            .collect()
    }
}

impl Policy for Bcq {
    fn act(&self, obs: &[f64], rng: &mut Rng, action: &mut [f64]) {
        let o: Vec<f32> = obs.iter().map(|v| *v as f32).collect();
        for (a, v) in action.iter_mut().zip(self.select(&o, rng)) {
            *a = v as f64;
        }
    }
    fn act_many(&self, obs: &[Vec<f64>], rngs: &mut [&mut Rng], actions: &mut [Vec<f64>]) {
        let o: Vec<Vec<f32>> = obs.iter().map(|x| x.iter().map(|v| *v as f32).collect()).collect();
        let o: Vec<&[f32]> = o.iter().map(|x| &x[..]).collect();
        for (a, v) in actions.iter_mut().zip(self.select_many(&o, rngs)) {
            a.iter_mut().zip(v).for_each(|(x, y)| *x = y as f64);
        }
    }
    fn name(&self) -> String {
        "bcq".into()
    }
}

/// BCQ in the learner registry.
pub const REGISTERED: super::learner::Registered = super::learner::Registered {
    algo: "bcq",
    build: |cfg, obs_dim, act_dim, seed| {
        Ok(Box::new(Bcq::new(super::learner::parse_config(cfg)?, obs_dim, act_dim, seed))
            as Box<dyn super::learner::Learner>)
    },
    default_config: || serde_json::to_value(BcqConfig::default()).expect("json"),
};

impl super::learner::Learner for Bcq {
    fn algo(&self) -> &'static str {
        "bcq"
    }
    fn config_json(&self) -> String {
        serde_json::to_string(&self.cfg).expect("json")
    }
    fn batch_size(&self) -> usize {
        self.cfg.batch
    }
    fn loss_names(&self) -> &'static [&'static str] {
        &["critic_loss", "actor_loss", "vae_loss", "q_mean"]
    }
    fn step(&mut self, batch: &Batch, rng: &mut Rng) -> Result<Vec<f64>> {
        let l = Bcq::step(self, batch, rng)?;
        Ok(vec![l.critic_loss, l.actor_loss, l.vae_loss, l.q_mean])
    }
    fn put(&self, t: &mut super::learner::Tensors) {
        Bcq::put(self, t)
    }
    fn take(&mut self, t: &super::learner::Tensors) -> std::result::Result<(), String> {
        Bcq::take(self, t)
    }
    fn put_policy(&self, t: &mut super::learner::Tensors) {
        Bcq::put_policy(self, t)
    }
    fn take_policy(&mut self, t: &super::learner::Tensors) -> std::result::Result<(), String> {
        Bcq::take_policy(self, t)
    }
    fn sync(&mut self) -> Result<Vec<(f64, usize)>> {
        Bcq::sync(self)
    }
    /// Each [`Bcq::step`] on the device: the VAE, critic and actor updates and the target
    /// updates, with the batch and the step's noise uploaded, one submission.
    #[cfg(feature = "gpu")]
    fn use_gpu(&mut self, gpu: crate::nn::gpu::Gpu) -> Result<()> {
        self.dev = Some(gpu::OnDevice::new(gpu)?);
        Ok(())
    }
}

/// Cumulative sampling weights of the real rows: ROMI's return weight (`weight` column) when
/// `weighted`, else `None` (uniform).
pub fn real_cdf(real: &Transitions, weighted: bool) -> Option<Vec<f64>> {
    let w = real.weight.as_ref().filter(|_| weighted)?;
    let mut acc = 0.0;
    let cdf: Vec<f64> = w
        .iter()
        .map(|x| {
            acc += *x as f64;
            acc
        })
        .collect();
    (acc > 0.0).then_some(cdf)
}

/// Draws a training batch: `n_img` rows from `imagined` (if any) and the rest from `real`,
/// uniformly or ∝ `real_cdf` (ROMI's prioritised real buffer; with replacement).
pub fn sample_batch(
    real: &Transitions,
    real_cdf: Option<&[f64]>,
    imagined: Option<&Transitions>,
    batch: usize,
    n_img: usize,
    rng: &mut Rng,
) -> Batch {
    let (obs_dim, act_dim) = (real.obs_dim, real.act_dim);
    let mut out = Batch::with_capacity(batch, obs_dim, act_dim);
    let n_img = if imagined.is_some_and(|t| !t.is_empty()) { n_img.min(batch) } else { 0 };
    for k in 0..batch {
        let is_real = k < batch - n_img;
        let t = if is_real { real } else { imagined.expect("checked") };
        let i = match real_cdf {
            Some(cdf) if is_real => rng.weighted(cdf),
            _ => rng.below(t.len() as u64) as usize,
        };
        out.push(
            &t.observations[i * obs_dim..(i + 1) * obs_dim],
            &t.actions[i * act_dim..(i + 1) * act_dim],
            t.rewards[i],
            &t.next_observations[i * obs_dim..(i + 1) * obs_dim],
            if t.terminals[i] { 0.0 } else { 1.0 },
        );
    }
    out
}
