//! Soft actor-critic, for making behaviour policies only (DESIGN.md §7: D4RL's datasets come
//! from SAC policies trained with rlkit). Hyperparameters are those of Haarnoja et al. 2018,
//! "Soft Actor-Critic Algorithms and Applications" (arXiv:1812.05905, Table 1), which rlkit's
//! MuJoCo defaults follow: Adam 3e-4 for every net and for α, batch 256, γ = 0.99, τ = 0.005,
//! two hidden layers of 256 (ReLU), 1M replay, one gradient step per env step, target entropy
//! −|A| with α tuned automatically. Start-up: 10k uniform-random steps before the policy acts
//! and 1k before the first update (OpenAI Spinning Up `sac.py` defaults).
//!
//! The actor is a tanh-squashed Gaussian with log σ clamped to [−20, 2] (Spinning Up / rlkit);
//! the log-density uses the stable form log(1 − tanh²u) = 2(ln 2 − u − softplus(−2u)).
//! Twin critics with target copies; the target is min(Q₁′, Q₂′)(s′, a′) − α·log π(a′|s′) with a′
//! freshly sampled. Every random draw comes from a stream of the seed; arithmetic does not
//! depend on the thread count.

use super::Batch;
use crate::envs::eval::Policy;
use crate::error::{Error, Result};
use crate::nn::concat_cols;
use crate::nn::dense::Activation;
use crate::nn::mlp::Mlp;
use crate::nn::safetensors::F32Tensor;
use crate::nn::{Adam, softplus};
use crate::rng::Rng;
use serde::{Deserialize, Serialize};
use std::cell::Cell;
use std::collections::BTreeMap;

#[cfg(feature = "gpu")]
#[path = "sac_gpu.rs"]
mod gpu;

const LOG_STD_MIN: f32 = -20.0;
const LOG_STD_MAX: f32 = 2.0;
#[doc(hidden)]
pub const HALF_LN_2PI: f32 = 0.918_938_5;

/// Hyperparameters (defaults: Haarnoja et al. 2018 Table 1; start-up from Spinning Up).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Hidden width of both hidden layers (actor and critics).
    pub hidden: usize,
    /// Adam learning rate of actor, critics and α.
    pub lr: f32,
    /// Discount.
    pub gamma: f32,
    /// Target-network update rate.
    pub tau: f32,
    /// Minibatch size.
    pub batch: usize,
    /// Replay capacity (rows).
    pub buffer: usize,
    /// Env steps with uniform-random actions before the policy acts.
    pub start_steps: u64,
    /// Env steps before the first gradient step.
    pub update_after: u64,
    /// Gradient steps per env step.
    pub updates_per_step: usize,
    /// Initial entropy temperature α.
    pub init_alpha: f32,
    /// Target entropy; `None` = −|A|.
    pub target_entropy: Option<f32>,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            hidden: 256,
            lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            batch: 256,
            buffer: 1_000_000,
            start_steps: 10_000,
            update_after: 1_000,
            updates_per_step: 1,
            init_alpha: 1.0,
            target_entropy: None,
        }
    }
}

/// The tanh-Gaussian actor: `[s] → [μ, log σ]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Actor {
    /// The network (output width 2·|A|).
    pub net: Mlp,
    /// Action width.
    pub act_dim: usize,
}

/// Sampled actions with what the gradient needs.
#[doc(hidden)]
pub struct Sample {
    pub a: Vec<f32>,
    pub logp: Vec<f32>,
}

impl Actor {
    /// A fresh actor.
    pub fn new(obs_dim: usize, act_dim: usize, hidden: usize, rng: &mut Rng) -> Self {
        Actor {
            net: Mlp::new(&[obs_dim, hidden, hidden, 2 * act_dim], Activation::Relu, Activation::Linear, rng),
            act_dim,
        }
    }

    /// Actions tanh(μ + σ·ε) and their log-densities for given noise `eps` (rows × |A|).
    #[doc(hidden)]
    pub fn sample_with(&self, out: &[f32], eps: &[f32]) -> Sample {
        let act_dim = self.act_dim;
        let rows = eps.len() / act_dim;
        let mut a = Vec::with_capacity(rows * act_dim);
        let mut logp = Vec::with_capacity(rows);
        for r in 0..rows {
            let o = &out[r * 2 * act_dim..(r + 1) * 2 * act_dim];
            let mut lp = 0.0f32;
            for j in 0..act_dim {
                let ls = o[act_dim + j].clamp(LOG_STD_MIN, LOG_STD_MAX);
                let e = eps[r * act_dim + j];
                let u = o[j] + ls.exp() * e;
                lp += -0.5 * e * e - ls - HALF_LN_2PI - 2.0 * (std::f32::consts::LN_2 - u - softplus(-2.0 * u));
                a.push(u.tanh());
            }
            logp.push(lp);
        }
        Sample { a, logp }
    }

    /// Stochastic actions and log-densities for `rows` states, noise from `rng`.
    pub fn sample(&self, s: &[f32], rows: usize, rng: &mut Rng) -> (Vec<f32>, Vec<f32>) {
        let eps: Vec<f32> = (0..rows * self.act_dim).map(|_| rng.normal() as f32).collect();
        let out = self.net.forward(s, rows);
        let x = self.sample_with(&out, &eps);
        (x.a, x.logp)
    }

    /// The deterministic action tanh(μ) (how SAC policies are evaluated).
    pub fn mean_action(&self, s: &[f32], rows: usize) -> Vec<f32> {
        let out = self.net.forward(s, rows);
        let act_dim = self.act_dim;
        (0..rows)
            .flat_map(|r| out[r * 2 * act_dim..r * 2 * act_dim + act_dim].iter().map(|m| m.tanh()).collect::<Vec<_>>())
            .collect()
    }
}

/// An actor as a behaviour policy: stochastic (dataset generation: D4RL records the sampled
/// actions and their log-probabilities) or deterministic (evaluation).
#[derive(Debug, Clone)]
pub struct SacPolicy {
    /// The actor.
    pub actor: Actor,
    /// Sample from the Gaussian (true) or act with tanh(μ) (false).
    pub stochastic: bool,
    /// A name for logs and manifests.
    pub label: String,
}

impl Policy for SacPolicy {
    fn act(&self, obs: &[f64], rng: &mut Rng, action: &mut [f64]) {
        self.act_logp(obs, rng, action);
    }
    fn act_logp(&self, obs: &[f64], rng: &mut Rng, action: &mut [f64]) -> f64 {
        let o: Vec<f32> = obs.iter().map(|v| *v as f32).collect();
        let (a, lp) = if self.stochastic {
            let (a, lp) = self.actor.sample(&o, 1, rng);
            (a, lp[0] as f64)
        } else {
            (self.actor.mean_action(&o, 1), f64::NAN)
        };
        for (x, v) in action.iter_mut().zip(a) {
            *x = v as f64;
        }
        lp
    }
    fn name(&self) -> String {
        self.label.clone()
    }
}

/// Losses and statistics of one update.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SacLog {
    /// Critic loss (sum of both MSEs).
    pub critic_loss: f64,
    /// Actor loss E[α·log π − min Q].
    pub actor_loss: f64,
    /// Temperature after the step.
    pub alpha: f64,
    /// Policy entropy estimate −E[log π].
    pub entropy: f64,
    /// Mean Q₁ on the batch.
    pub q_mean: f64,
}

/// The learner.
#[derive(Debug)]
pub struct Sac {
    /// Hyperparameters.
    pub cfg: SacConfig,
    /// State width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// The policy.
    pub actor: Actor,
    #[doc(hidden)]
    pub q1: Mlp,
    #[doc(hidden)]
    pub q2: Mlp,
    q1_t: Mlp,
    q2_t: Mlp,
    log_alpha: f32,
    opt_actor: Adam,
    opt_q1: Adam,
    opt_q2: Adam,
    opt_alpha: Adam,
    /// Updating on a GPU ([`Sac::use_gpu`]): the host copy above checkpoints and evaluates,
    /// brought up to date by [`Sac::sync`].
    #[cfg(feature = "gpu")]
    dev: Option<gpu::OnDevice>,
}

/// One MSE step of a critic towards `y`; returns (loss, mean Q).
fn critic_step(net: &mut Mlp, opt: &mut Adam, x: &[f32], y: &[f32]) -> (f64, f64) {
    let b = y.len();
    let loss = Cell::new(0.0f64);
    let qm = Cell::new(0.0f64);
    let (g, _) = net.grad(
        x,
        b,
        |q| {
            let mut l = 0.0;
            let d = q
                .iter()
                .zip(y)
                .map(|(q, t)| {
                    l += ((q - t) * (q - t)) as f64;
                    2.0 * (q - t) / b as f32
                })
                .collect();
            loss.set(l / b as f64);
            qm.set(q.iter().map(|v| *v as f64).sum::<f64>() / b as f64);
            d
        },
        false,
    );
    net.apply(opt, &g);
    (loss.get(), qm.get())
}

impl Sac {
    /// Fresh networks.
    pub fn new(cfg: SacConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Self {
        let mut r = Rng::stream(seed, "sac-init", 0);
        let h = cfg.hidden;
        let actor = Actor::new(obs_dim, act_dim, h, &mut r);
        let q1 = Mlp::new(&[obs_dim + act_dim, h, h, 1], Activation::Relu, Activation::Linear, &mut r);
        let q2 = Mlp::new(&[obs_dim + act_dim, h, h, 1], Activation::Relu, Activation::Linear, &mut r);
        let lr = cfg.lr;
        Sac {
            opt_actor: Adam::new(lr, &actor.net.sizes()),
            opt_q1: Adam::new(lr, &q1.sizes()),
            opt_q2: Adam::new(lr, &q2.sizes()),
            opt_alpha: Adam::new(lr, &[1]),
            log_alpha: cfg.init_alpha.ln(),
            q1_t: q1.clone(),
            q2_t: q2.clone(),
            q1,
            q2,
            actor,
            cfg,
            obs_dim,
            act_dim,
            #[cfg(feature = "gpu")]
            dev: None,
        }
    }

    /// Updates (and acts) on `gpu` from here on: each update is one submission with no read
    /// back and returns NaN statistics; [`Sac::sync`] reads the networks and the last update's
    /// statistics back. The same arithmetic and draws as the CPU update, not the same bits.
    #[cfg(feature = "gpu")]
    pub fn use_gpu(&mut self, gpu: crate::nn::gpu::Gpu) -> Result<()> {
        self.dev = Some(gpu::OnDevice::new(gpu)?);
        Ok(())
    }

    /// Brings the host networks, optimiser state and α up to date with a device run and returns
    /// the last update's statistics (`None` on the CPU or with nothing new).
    pub fn sync(&mut self) -> Result<Option<SacLog>> {
        #[cfg(feature = "gpu")]
        if let Some(r) = super::device::with_device(self, |l| &mut l.dev, |d, l| d.sync(l)) {
            return r;
        }
        Ok(None)
    }

    /// Stochastic actions for `rows` states with noise from `rng` ([`Actor::sample`]; on a
    /// device run, the actor's pass runs there and the host samples from its output).
    pub fn sample_actions(&mut self, s: &[f32], rows: usize, rng: &mut Rng) -> Result<Vec<f32>> {
        #[cfg(feature = "gpu")]
        if let Some(a) = super::device::with_device(
            self,
            |l| &mut l.dev,
            |d, l| {
                // The CPU's order: the noise first, then the actor's pass.
                let eps: Vec<f32> = (0..rows * l.act_dim).map(|_| rng.normal() as f32).collect();
                d.actor_out(l, s, rows).map(|out| l.actor.sample_with(&out, &eps).a)
            },
        ) {
            return a;
        }
        Ok(self.actor.sample(s, rows, rng).0)
    }

    /// Current temperature α.
    pub fn alpha(&self) -> f32 {
        self.log_alpha.exp()
    }

    fn target_entropy(&self) -> f32 {
        self.cfg.target_entropy.unwrap_or(-(self.act_dim as f32))
    }

    /// One gradient step on a batch (s, a, r, s′, not_done): critics, then actor and α
    /// (Spinning Up's order), then the targets.
    pub fn update(&mut self, batch: &Batch, rng: &mut Rng) -> Result<SacLog> {
        #[cfg(feature = "gpu")]
        if let Some(r) = super::device::with_device(self, |l| &mut l.dev, |d, l| d.update(l, batch, rng)) {
            r?;
            let nan = f64::NAN;
            return Ok(SacLog { critic_loss: nan, actor_loss: nan, alpha: nan, entropy: nan, q_mean: nan });
        }
        let Batch { s, a, r, s2, not_done } = batch;
        let (obs_dim, act_dim) = (self.obs_dim, self.act_dim);
        let b = batch.rows();
        let alpha = self.alpha();
        // 1. Critic targets with a fresh a′ ~ π(·|s′).
        let (a2, lp2) = self.actor.sample(s2, b, rng);
        let x2 = concat_cols(s2, obs_dim, &a2, act_dim);
        let (t1, t2) = crate::nn::join(|| self.q1_t.forward(&x2, b), || self.q2_t.forward(&x2, b));
        let y: Vec<f32> =
            (0..b).map(|i| r[i] + self.cfg.gamma * not_done[i] * (t1[i].min(t2[i]) - alpha * lp2[i])).collect();
        let x = concat_cols(s, obs_dim, a, act_dim);
        let Sac { q1, q2, opt_q1, opt_q2, .. } = self;
        let ((l1, qm), (l2, _)) =
            crate::nn::join(|| critic_step(q1, opt_q1, &x, &y), || critic_step(q2, opt_q2, &x, &y));
        // 2. Actor: minimise E[α·log π(ã|s) − min Q(s, ã)], ã = tanh(μ + σε) (reparameterised).
        let eps: Vec<f32> = (0..b * act_dim).map(|_| rng.normal() as f32).collect();
        let logp_out = std::cell::RefCell::new(Vec::new());
        let actor_loss = Cell::new(0.0f64);
        let (ga, _) = self.actor.net.grad(
            s,
            b,
            |out| {
                let smp = self.actor.sample_with(out, &eps);
                let xq = concat_cols(s, obs_dim, &smp.a, act_dim);
                let ones = |q: &[f32]| vec![1.0f32; q.len()];
                let ((v1, g1), (v2, g2)) =
                    crate::nn::join(|| self.q1.input_grad(&xq, b, ones), || self.q2.input_grad(&xq, b, ones));
                let inv = 1.0 / b as f32;
                let mut d = vec![0.0f32; b * 2 * act_dim];
                let mut loss = 0.0f64;
                for i in 0..b {
                    let use1 = v1[i] <= v2[i];
                    let (qmin, g) = if use1 { (v1[i], &g1) } else { (v2[i], &g2) };
                    loss += (alpha * smp.logp[i] - qmin) as f64;
                    for j in 0..act_dim {
                        let ai = smp.a[i * act_dim + j];
                        let dq_da = g[i * (obs_dim + act_dim) + obs_dim + j];
                        let du = inv * (alpha * 2.0 * ai - dq_da * (1.0 - ai * ai));
                        d[i * 2 * act_dim + j] = du;
                        let raw = out[i * 2 * act_dim + act_dim + j];
                        if (LOG_STD_MIN..=LOG_STD_MAX).contains(&raw) {
                            d[i * 2 * act_dim + act_dim + j] = -alpha * inv + du * raw.exp() * eps[i * act_dim + j];
                        }
                    }
                }
                actor_loss.set(loss / b as f64);
                *logp_out.borrow_mut() = smp.logp;
                d
            },
            false,
        );
        self.actor.net.apply(&mut self.opt_actor, &ga);
        // 3. Temperature: minimise E[−log α · (log π + H̄)].
        let logp = logp_out.into_inner();
        let mean_lp = logp.iter().map(|v| *v as f64).sum::<f64>() / b as f64;
        let g_alpha = -(mean_lp as f32 + self.target_entropy());
        let mut la = [self.log_alpha];
        self.opt_alpha.step(&mut [&mut la[..]], &[&[g_alpha][..]]);
        self.log_alpha = la[0];
        // 4. Targets.
        self.q1_t.soft_update(&self.q1, self.cfg.tau);
        self.q2_t.soft_update(&self.q2, self.cfg.tau);
        let log = SacLog {
            critic_loss: l1 + l2,
            actor_loss: actor_loss.get(),
            alpha: self.alpha() as f64,
            entropy: -mean_lp,
            q_mean: qm,
        };
        if !(log.critic_loss.is_finite() && log.actor_loss.is_finite() && log.alpha.is_finite()) {
            return Err(Error::Diverged(format!(
                "sac: critic loss {} actor loss {} alpha {}",
                log.critic_loss, log.actor_loss, log.alpha
            )));
        }
        Ok(log)
    }

    /// Every learnable tensor and optimiser moment (for resumable checkpoints).
    pub fn put(&self, t: &mut BTreeMap<String, F32Tensor>) {
        self.actor.net.put("actor", t);
        self.q1.put("q1", t);
        self.q2.put("q2", t);
        self.q1_t.put("q1_target", t);
        self.q2_t.put("q2_target", t);
        t.insert("log_alpha".into(), F32Tensor { shape: vec![1], data: vec![self.log_alpha] });
        self.opt_actor.put("adam.actor", t);
        self.opt_q1.put("adam.q1", t);
        self.opt_q2.put("adam.q2", t);
        self.opt_alpha.put("adam.alpha", t);
    }

    /// Restores what [`Sac::put`] wrote; with `optimiser = false` only the networks and α
    /// (fine-tuning from another run).
    pub fn take(&mut self, t: &BTreeMap<String, F32Tensor>, optimiser: bool) -> std::result::Result<(), String> {
        self.actor.net.take("actor", t)?;
        self.q1.take("q1", t)?;
        self.q2.take("q2", t)?;
        self.q1_t.take("q1_target", t)?;
        self.q2_t.take("q2_target", t)?;
        self.log_alpha = t.get("log_alpha").and_then(|x| x.data.first().copied()).ok_or("missing log_alpha")?;
        if optimiser {
            self.opt_actor.take("adam.actor", t)?;
            self.opt_q1.take("adam.q1", t)?;
            self.opt_q2.take("adam.q2", t)?;
            self.opt_alpha.take("adam.alpha", t)?;
        }
        #[cfg(feature = "gpu")]
        if let Some(d) = &mut self.dev {
            d.invalidate();
        }
        Ok(())
    }
}

/// The replay buffer: a ring of the last `cap` transitions, in insertion order.
#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    obs_dim: usize,
    act_dim: usize,
    cap: usize,
    /// Rows held.
    pub len: usize,
    pos: usize,
    s: Vec<f32>,
    a: Vec<f32>,
    #[doc(hidden)]
    pub r: Vec<f32>,
    s2: Vec<f32>,
    nd: Vec<f32>,
}

impl Replay {
    /// An empty buffer of `cap` rows.
    pub fn new(obs_dim: usize, act_dim: usize, cap: usize) -> Self {
        Replay { obs_dim, act_dim, cap, len: 0, pos: 0, s: vec![], a: vec![], r: vec![], s2: vec![], nd: vec![] }
    }

    /// Adds one transition (`done` = terminal, not time-out: bootstrapping continues past a timeout).
    pub fn push(&mut self, s: &[f32], a: &[f32], r: f32, s2: &[f32], done: bool) {
        let (obs_dim, act_dim) = (self.obs_dim, self.act_dim);
        if self.len < self.cap {
            self.s.extend_from_slice(s);
            self.a.extend_from_slice(a);
            self.r.push(r);
            self.s2.extend_from_slice(s2);
            self.nd.push(if done { 0.0 } else { 1.0 });
            self.len += 1;
        } else {
            let p = self.pos;
            self.s[p * obs_dim..(p + 1) * obs_dim].copy_from_slice(s);
            self.a[p * act_dim..(p + 1) * act_dim].copy_from_slice(a);
            self.r[p] = r;
            self.s2[p * obs_dim..(p + 1) * obs_dim].copy_from_slice(s2);
            self.nd[p] = if done { 0.0 } else { 1.0 };
        }
        self.pos = (self.pos + 1) % self.cap;
    }

    /// A uniform minibatch (with replacement): (s, a, r, s′, not_done).
    pub fn sample(&self, batch: usize, rng: &mut Rng) -> Batch {
        let (obs_dim, act_dim) = (self.obs_dim, self.act_dim);
        let mut out = Batch::with_capacity(batch, obs_dim, act_dim);
        for _ in 0..batch {
            let i = rng.below(self.len as u64) as usize;
            out.push(
                &self.s[i * obs_dim..(i + 1) * obs_dim],
                &self.a[i * act_dim..(i + 1) * act_dim],
                self.r[i],
                &self.s2[i * obs_dim..(i + 1) * obs_dim],
                self.nd[i],
            );
        }
        out
    }

    /// Adds the buffer to a safetensors map (`replay.*`); the write position goes in metadata.
    pub fn put(&self, t: &mut BTreeMap<String, F32Tensor>, meta: &mut BTreeMap<String, String>) {
        let n = self.len;
        for (k, v, d) in [("s", &self.s, self.obs_dim), ("a", &self.a, self.act_dim), ("s2", &self.s2, self.obs_dim)] {
            t.insert(format!("replay.{k}"), F32Tensor { shape: vec![n, d], data: v.clone() });
        }
        t.insert("replay.r".into(), F32Tensor { shape: vec![n], data: self.r.clone() });
        t.insert("replay.not_done".into(), F32Tensor { shape: vec![n], data: self.nd.clone() });
        meta.insert("replay.pos".into(), self.pos.to_string());
    }

    /// Restores what [`Replay::put`] wrote.
    pub fn take(
        &mut self,
        t: &BTreeMap<String, F32Tensor>,
        meta: &BTreeMap<String, String>,
    ) -> std::result::Result<(), String> {
        let get = |k: &str| t.get(k).map(|x| x.data.clone()).ok_or(format!("missing tensor {k}"));
        self.s = get("replay.s")?;
        self.a = get("replay.a")?;
        self.s2 = get("replay.s2")?;
        self.r = get("replay.r")?;
        self.nd = get("replay.not_done")?;
        self.len = self.r.len();
        self.pos = meta.get("replay.pos").and_then(|p| p.parse().ok()).ok_or("missing replay.pos")?;
        if self.s.len() != self.len * self.obs_dim || self.a.len() != self.len * self.act_dim || self.len > self.cap {
            return Err("replay tensors have inconsistent shapes".into());
        }
        Ok(())
    }
}
