//! TD3+BC (Fujimoto & Gu, 2021, "A Minimalist Approach to Offline Reinforcement Learning";
//! sfujim/TD3_BC `TD3_BC.py`, `main.py`): TD3 with a behaviour-cloning term in the actor loss,
//! π = argmax λ·Q(s, π(s)) − (π(s) − a)², λ = α / mean|Q| (α = 2.5), states normalised by
//! the dataset's mean and std (+1e-3), target policy smoothing (noise 0.2 clipped at 0.5), the
//! actor and the targets updated every 2nd step, 256-256 ReLU networks, Adam 3e-4, batch 256,
//! γ = 0.99, τ = 0.005 (all `main.py` defaults). Deterministic acting: tanh(actor(ŝ)).
//!
//! Initialisation is this crate's PyTorch-style uniform fan-in init (`Dense::uniform`), as
//! PyTorch's `nn.Linear` default that sfujim's code keeps.

use super::Batch;
use super::learner::{Learner, Registered, Tensors, parse_config};
use crate::data::Transitions;
use crate::envs::eval::Policy;
use crate::error::{Error, Result};
use crate::nn::Adam;
use crate::nn::concat_cols;
use crate::nn::dense::Activation;
use crate::nn::mlp::Mlp;
use crate::nn::safetensors::F32Tensor;
use crate::rng::Rng;
use serde::{Deserialize, Serialize};

#[cfg(feature = "gpu")]
#[path = "td3bc_gpu.rs"]
mod gpu;

/// Hyperparameters (sfujim/TD3_BC `main.py` defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Td3BcConfig {
    /// BC trade-off α: λ = α / mean|Q(s, π(s))| (2.5).
    pub alpha: f32,
    /// Discount γ (0.99).
    pub gamma: f32,
    /// Target update rate τ (0.005).
    pub tau: f32,
    /// Std of the target policy's smoothing noise (0.2).
    pub policy_noise: f32,
    /// The noise is clipped to ±this (0.5).
    pub noise_clip: f32,
    /// The actor and the targets are updated every this many critic steps (2).
    pub policy_freq: usize,
    /// Adam learning rate of the actor (3e-4).
    pub actor_lr: f32,
    /// Adam learning rate of the critics (3e-4).
    pub critic_lr: f32,
    /// Hidden widths of actor and critics (256, 256).
    pub hidden: Vec<usize>,
    /// Batch size (256).
    pub batch: usize,
    /// Normalise states by the real rows' mean and std (`--normalize`, on by default).
    pub normalize: bool,
}

impl Default for Td3BcConfig {
    fn default() -> Self {
        Td3BcConfig {
            alpha: 2.5,
            gamma: 0.99,
            tau: 0.005,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_freq: 2,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            hidden: vec![256, 256],
            batch: 256,
            normalize: true,
        }
    }
}

/// TD3+BC in the learner registry.
pub const REGISTERED: Registered = Registered {
    algo: "td3bc",
    build: |cfg, obs_dim, act_dim, seed| {
        Ok(Box::new(Td3Bc::new(parse_config(cfg)?, obs_dim, act_dim, seed)) as Box<dyn Learner>)
    },
    default_config: || serde_json::to_value(Td3BcConfig::default()).expect("json"),
};

/// The agent.
pub struct Td3Bc {
    /// Hyperparameters.
    pub cfg: Td3BcConfig,
    obs_dim: usize,
    act_dim: usize,
    actor: Mlp,
    actor_t: Mlp,
    #[doc(hidden)]
    pub q1: Mlp,
    q2: Mlp,
    q1_t: Mlp,
    q2_t: Mlp,
    opt_actor: Adam,
    opt_q1: Adam,
    opt_q2: Adam,
    /// State normaliser (mean, std): identity until [`Learner::prepare`].
    mean: Vec<f32>,
    std: Vec<f32>,
    /// Training on a GPU ([`Learner::use_gpu`]): the host copy above acts and checkpoints, brought
    /// up to date by [`Learner::sync`].
    #[cfg(feature = "gpu")]
    dev: Option<gpu::OnDevice>,
}

impl Td3Bc {
    /// Fresh networks.
    pub fn new(cfg: Td3BcConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Self {
        let mut r = Rng::stream(seed, "td3bc-init", 0);
        let widths = |inp: usize, out: usize| [vec![inp], cfg.hidden.clone(), vec![out]].concat();
        let actor = Mlp::new(&widths(obs_dim, act_dim), Activation::Relu, Activation::Tanh, &mut r);
        let q1 = Mlp::new(&widths(obs_dim + act_dim, 1), Activation::Relu, Activation::Linear, &mut r);
        let q2 = Mlp::new(&widths(obs_dim + act_dim, 1), Activation::Relu, Activation::Linear, &mut r);
        Td3Bc {
            opt_actor: Adam::new(cfg.actor_lr, &actor.sizes()),
            opt_q1: Adam::new(cfg.critic_lr, &q1.sizes()),
            opt_q2: Adam::new(cfg.critic_lr, &q2.sizes()),
            actor_t: actor.clone(),
            q1_t: q1.clone(),
            q2_t: q2.clone(),
            actor,
            q1,
            q2,
            mean: vec![0.0; obs_dim],
            std: vec![1.0; obs_dim],
            cfg,
            obs_dim,
            act_dim,
            #[cfg(feature = "gpu")]
            dev: None,
        }
    }

    fn norm(&self, s: &[f32]) -> Vec<f32> {
        s.iter().enumerate().map(|(i, x)| (x - self.mean[i % self.obs_dim]) / self.std[i % self.obs_dim]).collect()
    }

    /// Deterministic actions for `rows` raw states.
    pub fn act_batch(&self, s: &[f32], rows: usize) -> Vec<f32> {
        self.actor.forward(&self.norm(s), rows)
    }

    fn put_norm(&self, t: &mut Tensors) {
        t.insert("norm.mean".into(), F32Tensor { shape: vec![self.obs_dim], data: self.mean.clone() });
        t.insert("norm.std".into(), F32Tensor { shape: vec![self.obs_dim], data: self.std.clone() });
    }

    fn take_norm(&mut self, t: &Tensors) -> std::result::Result<(), String> {
        for (k, dst) in [("norm.mean", &mut self.mean), ("norm.std", &mut self.std)] {
            let v = t.get(k).ok_or(format!("missing tensor {k}"))?;
            if v.data.len() != self.obs_dim {
                return Err(format!("{k} has {} values, expected {}", v.data.len(), self.obs_dim));
            }
            dst.clone_from(&v.data);
        }
        Ok(())
    }
}

/// TD3+BC's actor loss −λ·mean Q + mean (π − a)² and its gradient with respect to π, from Q
/// on the batch and dQ/d[s, π] (`mean`-scaled: `Mlp::input_grad` of 1/rows per row).
pub fn actor_objective(q: &[f32], dq: &[f32], pi: &[f32], a: &[f32], obs_dim: usize, lambda: f32) -> (f64, Vec<f32>) {
    let (b, n) = (q.len(), pi.len());
    let act_dim = n / b.max(1);
    let mut bc = 0.0f64;
    let dpi = (0..n)
        .map(|i| {
            let (row, j) = (i / act_dim, i % act_dim);
            let diff = pi[i] - a[i];
            bc += (diff * diff) as f64 / n as f64;
            -lambda * dq[row * (obs_dim + act_dim) + obs_dim + j] + 2.0 * diff / n as f32
        })
        .collect();
    (-(lambda as f64) * q.iter().map(|v| *v as f64).sum::<f64>() / b as f64 + bc, dpi)
}

/// Mean and std (population, + `eps`) of each state column: sfujim's
/// `ReplayBuffer.normalize_states(eps = 1e-3)`.
pub fn state_stats(t: &Transitions, eps: f64) -> (Vec<f32>, Vec<f32>) {
    let (obs_dim, n) = (t.obs_dim, t.len().max(1));
    let mut mean = vec![0.0f64; obs_dim];
    for i in 0..t.len() {
        for (m, x) in mean.iter_mut().zip(t.obs(i)) {
            *m += *x as f64;
        }
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    let mut var = vec![0.0f64; obs_dim];
    for i in 0..t.len() {
        for ((v, x), m) in var.iter_mut().zip(t.obs(i)).zip(&mean) {
            *v += (*x as f64 - m).powi(2);
        }
    }
    let std = var.iter().map(|v| ((v / n as f64).sqrt() + eps) as f32).collect();
    (mean.iter().map(|m| *m as f32).collect(), std)
}

impl Learner for Td3Bc {
    fn algo(&self) -> &'static str {
        "td3bc"
    }
    fn config_json(&self) -> String {
        serde_json::to_string(&self.cfg).expect("json")
    }
    fn batch_size(&self) -> usize {
        self.cfg.batch
    }
    fn loss_names(&self) -> &'static [&'static str] {
        &["critic_loss", "actor_loss", "q_mean"]
    }
    fn prepare(&mut self, real: &Transitions, _total_steps: usize) {
        if self.cfg.normalize {
            (self.mean, self.std) = state_stats(real, 1e-3);
        }
    }

    fn step(&mut self, batch: &Batch, rng: &mut Rng) -> Result<Vec<f64>> {
        #[cfg(feature = "gpu")]
        if let Some(r) = super::device::with_device(self, |l| &mut l.dev, |d, l| d.step(l, batch, rng)) {
            r?;
            return Ok(vec![f64::NAN; 3]);
        }
        let (obs_dim, act_dim, b) = (self.obs_dim, self.act_dim, batch.rows());
        let (s, s2) = (self.norm(&batch.s), self.norm(&batch.s2));
        // Critics: y = r + γ·(1 − done)·min Q_target(s′, clip(π_target(s′) + clip(ε), ±1)).
        let (pn, nc) = (self.cfg.policy_noise, self.cfg.noise_clip);
        let noise: Vec<f32> = (0..b * act_dim).map(|_| (rng.normal() as f32 * pn).clamp(-nc, nc)).collect();
        let a2: Vec<f32> =
            self.actor_t.forward(&s2, b).iter().zip(&noise).map(|(a, e)| (a + e).clamp(-1.0, 1.0)).collect();
        let x2 = concat_cols(&s2, obs_dim, &a2, act_dim);
        let (t1, t2) = crate::nn::join(|| self.q1_t.forward(&x2, b), || self.q2_t.forward(&x2, b));
        let y: Vec<f32> = (0..b).map(|i| batch.r[i] + batch.not_done[i] * self.cfg.gamma * t1[i].min(t2[i])).collect();
        let x = concat_cols(&s, obs_dim, &batch.a, act_dim);
        // The two critics' steps share nothing but their inputs: side by side, same bits.
        let ((l1, q_mean), (l2, _)) = crate::nn::join(
            || super::critic_step(&mut self.q1, &mut self.opt_q1, &x, &y),
            || super::critic_step(&mut self.q2, &mut self.opt_q2, &x, &y),
        );
        let critic_loss = l1 + l2;
        // The critics' Adam step count is sfujim's `total_it`.
        let it = self.opt_q1.state().2 as usize;
        let mut actor_loss = f64::NAN;
        if it.is_multiple_of(self.cfg.policy_freq.max(1)) {
            // Actor: −λ·mean Q1(s, π(s)) + mean (π(s) − a)², λ = α / mean|Q1| (not differentiated).
            let pi = self.actor.forward(&s, b);
            let xq = concat_cols(&s, obs_dim, &pi, act_dim);
            let (q, dq) = self.q1.input_grad(&xq, b, |q| vec![1.0 / b as f32; q.len()]);
            let lambda = self.cfg.alpha / (q.iter().map(|v| v.abs() as f64).sum::<f64>() / b as f64).max(1e-12) as f32;
            let (l, dpi) = actor_objective(&q, &dq, &pi, &batch.a, obs_dim, lambda);
            actor_loss = l;
            let (ga, _) = self.actor.grad(&s, b, |_| dpi.clone(), false);
            self.actor.apply(&mut self.opt_actor, &ga);
            let tau = self.cfg.tau;
            self.q1_t.soft_update(&self.q1, tau);
            self.q2_t.soft_update(&self.q2, tau);
            self.actor_t.soft_update(&self.actor, tau);
        }
        if !critic_loss.is_finite() || actor_loss.is_infinite() {
            return Err(Error::Diverged(format!("td3bc: critic {critic_loss} actor {actor_loss}")));
        }
        // NaN on the steps without an actor update: the curve averages the others.
        Ok(vec![critic_loss, actor_loss, q_mean])
    }

    fn put(&self, t: &mut Tensors) {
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
        for (name, o) in [("adam.actor", &self.opt_actor), ("adam.q1", &self.opt_q1), ("adam.q2", &self.opt_q2)] {
            o.put(name, t);
        }
        self.put_norm(t);
    }
    fn take(&mut self, t: &Tensors) -> std::result::Result<(), String> {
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
        for (name, o) in
            [("adam.actor", &mut self.opt_actor), ("adam.q1", &mut self.opt_q1), ("adam.q2", &mut self.opt_q2)]
        {
            o.take(name, t)?;
        }
        #[cfg(feature = "gpu")]
        if let Some(d) = &mut self.dev {
            d.invalidate();
        }
        self.take_norm(t)
    }
    fn put_policy(&self, t: &mut Tensors) {
        self.actor.put("actor", t);
        self.put_norm(t);
    }
    fn take_policy(&mut self, t: &Tensors) -> std::result::Result<(), String> {
        self.actor.take("actor", t)?;
        #[cfg(feature = "gpu")]
        if let Some(d) = &mut self.dev {
            d.invalidate();
        }
        self.take_norm(t)
    }
    /// Each step on the device: target, critics and, every `policy_freq` steps, the actor and
    /// the targets, one submission.
    #[cfg(feature = "gpu")]
    fn use_gpu(&mut self, gpu: crate::nn::gpu::Gpu) -> Result<()> {
        self.dev = Some(gpu::OnDevice::new(gpu)?);
        Ok(())
    }
    fn sync(&mut self) -> Result<Vec<(f64, usize)>> {
        #[cfg(feature = "gpu")]
        if let Some(r) = super::device::with_device(self, |l| &mut l.dev, |d, l| d.sync(l)) {
            return r;
        }
        Ok(Vec::new())
    }
}

impl Policy for Td3Bc {
    fn act(&self, obs: &[f64], _rng: &mut Rng, action: &mut [f64]) {
        super::act_with(|s, rows| self.act_batch(s, rows), obs, action)
    }
    fn act_many(&self, obs: &[Vec<f64>], _rngs: &mut [&mut Rng], actions: &mut [Vec<f64>]) {
        super::act_many_with(|s, rows| self.act_batch(s, rows), obs, actions)
    }
    fn name(&self) -> String {
        "td3bc".into()
    }
}
