//! IQL (Kostrikov, Nair & Levine, 2021, "Offline Reinforcement Learning with Implicit
//! Q-Learning"; ikostrikov/implicit_q_learning `learner.py`, `critic.py`, `actor.py`,
//! `policy.py`, `train_offline.py`, `configs/mujoco_config.py`): a value net fitted to an upper
//! expectile (τ = 0.7) of the target critics' min Q, twin critics regressed on r + γ·V(s′),
//! and a Gaussian actor trained by advantage-weighted regression with weights
//! exp(β·(Q − V)) clipped at 100 (β = 3.0). 256-256 ReLU networks, Adam 3e-4, the actor's
//! learning rate on a cosine decay over the run, batch 256, γ = 0.99, τ = 0.005. The actor's
//! mean is tanh of its output, its log-std a state-independent parameter clipped to [−5, 2];
//! acting takes the mean. D4RL locomotion rewards are scaled by 1000 / (max − min episode
//! return) of the dataset (`train_offline.py: normalize`).
//!
//! Differences from the reference, kept on purpose: networks use this crate's uniform fan-in
//! init instead of orthogonal init, and Adam's ε is applied as in PyTorch (ε·√(1 − β₂ᵗ)), not
//! as optax's; both change the numbers a little, not the algorithm.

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
#[path = "iql_gpu.rs"]
mod gpu;

/// Hyperparameters (IQL `configs/mujoco_config.py`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IqlConfig {
    /// Expectile of the value loss (0.7).
    pub expectile: f32,
    /// Inverse temperature β of the advantage weights (3.0).
    pub temperature: f32,
    /// Advantage weights are clipped at this (100).
    pub max_weight: f32,
    /// Discount γ (0.99).
    pub gamma: f32,
    /// Target critic update rate τ (0.005).
    pub tau: f32,
    /// Adam learning rate of the actor (3e-4), decayed on a cosine over the run.
    pub actor_lr: f32,
    /// Adam learning rate of the critics (3e-4).
    pub critic_lr: f32,
    /// Adam learning rate of the value net (3e-4).
    pub value_lr: f32,
    /// Cosine decay of the actor's learning rate to 0 over the run (`opt_decay_schedule`).
    pub cosine_actor_lr: bool,
    /// Hidden widths of every net (256, 256).
    pub hidden: Vec<usize>,
    /// Batch size (256).
    pub batch: usize,
    /// Scale rewards by 1000 / (max − min episode return) of the real rows (D4RL locomotion).
    pub scale_rewards: bool,
}

impl Default for IqlConfig {
    fn default() -> Self {
        IqlConfig {
            expectile: 0.7,
            temperature: 3.0,
            max_weight: 100.0,
            gamma: 0.99,
            tau: 0.005,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            value_lr: 3e-4,
            cosine_actor_lr: true,
            hidden: vec![256, 256],
            batch: 256,
            scale_rewards: true,
        }
    }
}

/// IQL in the learner registry.
pub const REGISTERED: Registered = Registered {
    algo: "iql",
    build: |cfg, obs_dim, act_dim, seed| {
        Ok(Box::new(Iql::new(parse_config(cfg)?, obs_dim, act_dim, seed)) as Box<dyn Learner>)
    },
    default_config: || serde_json::to_value(IqlConfig::default()).expect("json"),
};

/// Bounds of the actor's log-std (IQL `learner.py`: `log_std_min=-5.0`; `policy.py`: max 2).
const LOG_STD_MIN: f32 = -5.0;
const LOG_STD_MAX: f32 = 2.0;

/// The agent.
pub struct Iql {
    /// Hyperparameters.
    pub cfg: IqlConfig,
    obs_dim: usize,
    act_dim: usize,
    actor: Mlp,
    log_std: Vec<f32>,
    value: Mlp,
    q1: Mlp,
    q2: Mlp,
    q1_t: Mlp,
    q2_t: Mlp,
    opt_actor: Adam,
    opt_log_std: Adam,
    opt_value: Adam,
    opt_q1: Adam,
    opt_q2: Adam,
    /// Reward factor and run length: set by [`Learner::prepare`].
    reward_scale: f32,
    #[doc(hidden)]
    pub total_steps: usize,
    /// Training on a GPU ([`Learner::use_gpu`]): the host copy above acts and checkpoints, brought
    /// up to date by [`Learner::sync`].
    #[cfg(feature = "gpu")]
    dev: Option<gpu::OnDevice>,
}

impl Iql {
    /// Fresh networks.
    pub fn new(cfg: IqlConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Self {
        let mut r = Rng::stream(seed, "iql-init", 0);
        let widths = |inp: usize, out: usize| [vec![inp], cfg.hidden.clone(), vec![out]].concat();
        let actor = Mlp::new(&widths(obs_dim, act_dim), Activation::Relu, Activation::Tanh, &mut r);
        let value = Mlp::new(&widths(obs_dim, 1), Activation::Relu, Activation::Linear, &mut r);
        let q1 = Mlp::new(&widths(obs_dim + act_dim, 1), Activation::Relu, Activation::Linear, &mut r);
        let q2 = Mlp::new(&widths(obs_dim + act_dim, 1), Activation::Relu, Activation::Linear, &mut r);
        Iql {
            opt_actor: Adam::new(cfg.actor_lr, &actor.sizes()),
            opt_log_std: Adam::new(cfg.actor_lr, &[act_dim]),
            opt_value: Adam::new(cfg.value_lr, &value.sizes()),
            opt_q1: Adam::new(cfg.critic_lr, &q1.sizes()),
            opt_q2: Adam::new(cfg.critic_lr, &q2.sizes()),
            q1_t: q1.clone(),
            q2_t: q2.clone(),
            actor,
            log_std: vec![0.0; act_dim],
            value,
            q1,
            q2,
            reward_scale: 1.0,
            total_steps: 1,
            cfg,
            obs_dim,
            act_dim,
            #[cfg(feature = "gpu")]
            dev: None,
        }
    }

    /// Deterministic actions (the Gaussian's mean) for `rows` states.
    pub fn act_batch(&self, s: &[f32], rows: usize) -> Vec<f32> {
        self.actor.forward(s, rows)
    }

    /// The actor's learning rate after `t` updates: optax's `cosine_decay_schedule(lr, steps)`.
    #[doc(hidden)]
    pub fn actor_lr(&self, t: usize) -> f32 {
        if !self.cfg.cosine_actor_lr {
            return self.cfg.actor_lr;
        }
        let p = (t as f64 / self.total_steps.max(1) as f64).min(1.0);
        (self.cfg.actor_lr as f64 * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())) as f32
    }
}

/// IQL's value loss mean |τ − 1(q − v < 0)|·(q − v)² and its gradient with respect to `v`.
pub fn expectile_loss(v: &[f32], q: &[f32], tau: f32) -> (f64, Vec<f32>) {
    let b = v.len();
    let mut l = 0.0f64;
    let d = v
        .iter()
        .zip(q)
        .map(|(v, q)| {
            let diff = q - v;
            let w = if diff < 0.0 { 1.0 - tau } else { tau };
            l += (w * diff * diff) as f64 / b as f64;
            -2.0 * w * diff / b as f32
        })
        .collect();
    (l, d)
}

/// Advantage-weighted regression loss −mean_i w_i·log N(a_i; μ_i, diag(e^{2·ls})) and its
/// gradients with respect to μ (`rows × act_dim`) and the log-stds `ls` (`act_dim`).
pub fn awr_loss(mu: &[f32], a: &[f32], w: &[f32], ls: &[f32]) -> (f64, Vec<f32>, Vec<f32>) {
    let (b, act_dim) = (w.len(), ls.len());
    let var: Vec<f32> = ls.iter().map(|l| (2.0 * l).exp()).collect();
    let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    let mut loss = 0.0f64;
    let mut dls = vec![0.0f32; act_dim];
    for i in 0..b {
        let mut logp = 0.0f64;
        for j in 0..act_dim {
            let z2 = (a[i * act_dim + j] - mu[i * act_dim + j]).powi(2) / var[j];
            logp += -0.5 * z2 as f64 - ls[j] as f64 - half_ln_2pi;
            dls[j] -= w[i] * (z2 - 1.0) / b as f32;
        }
        loss -= w[i] as f64 * logp / b as f64;
    }
    let dmu = (0..b * act_dim).map(|k| -w[k / act_dim] * (a[k] - mu[k]) / var[k % act_dim] / b as f32).collect();
    (loss, dmu, dls)
}

/// Episode returns' spread → IQL's reward factor 1000 / (max − min); 1 when it is degenerate.
pub fn reward_scale(real: &Transitions) -> f32 {
    let r = real.episode_returns();
    let (lo, hi) = r.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), x| (l.min(*x), h.max(*x)));
    if hi - lo > 1e-9 { (1000.0 / (hi - lo)) as f32 } else { 1.0 }
}

impl Learner for Iql {
    fn algo(&self) -> &'static str {
        "iql"
    }
    fn config_json(&self) -> String {
        serde_json::to_string(&self.cfg).expect("json")
    }
    fn batch_size(&self) -> usize {
        self.cfg.batch
    }
    fn loss_names(&self) -> &'static [&'static str] {
        &["value_loss", "critic_loss", "actor_loss", "q_mean"]
    }
    fn prepare(&mut self, real: &Transitions, total_steps: usize) {
        self.total_steps = total_steps.max(1);
        self.reward_scale = if self.cfg.scale_rewards { reward_scale(real) } else { 1.0 };
    }

    fn step(&mut self, batch: &Batch, _rng: &mut Rng) -> Result<Vec<f64>> {
        #[cfg(feature = "gpu")]
        if let Some(r) = super::device::with_device(self, |l| &mut l.dev, |d, l| d.step(l, batch)) {
            r?;
            return Ok(vec![f64::NAN; 4]);
        }
        let (obs_dim, act_dim, b) = (self.obs_dim, self.act_dim, batch.rows());
        let x = concat_cols(&batch.s, obs_dim, &batch.a, act_dim);
        // Q of the data's actions by the target critics: min of the two.
        let (t1, t2) = crate::nn::join(|| self.q1_t.forward(&x, b), || self.q2_t.forward(&x, b));
        let q: Vec<f32> = t1.iter().zip(&t2).map(|(u, v)| u.min(*v)).collect();
        // 1. Value: expectile regression, L = mean |τ − 1(q − v < 0)|·(q − v)².
        let vloss = std::cell::Cell::new(0.0f64);
        let (gv, _) = self.value.grad(
            &batch.s,
            b,
            |v| {
                let (l, d) = expectile_loss(v, &q, self.cfg.expectile);
                vloss.set(l);
                d
            },
            false,
        );
        self.value.apply(&mut self.opt_value, &gv);
        // 2. Actor: −mean w·log π(a|s), w = min(exp(β·(q − V(s))), max_weight), with the new V.
        let v = self.value.forward(&batch.s, b);
        let (beta, wmax) = (self.cfg.temperature, self.cfg.max_weight);
        let w: Vec<f32> = q.iter().zip(&v).map(|(q, v)| ((q - v) * beta).exp().min(wmax)).collect();
        let ls: Vec<f32> = self.log_std.iter().map(|l| l.clamp(LOG_STD_MIN, LOG_STD_MAX)).collect();
        let mu = self.actor.forward(&batch.s, b);
        let (actor_loss, dmu, mut dls) = awr_loss(&mu, &batch.a, &w, &ls);
        let (ga, _) = self.actor.grad(&batch.s, b, |_| dmu.clone(), false);
        let lr = self.actor_lr(self.opt_actor.state().2 as usize);
        self.opt_actor.lr = lr;
        self.opt_log_std.lr = lr;
        self.actor.apply(&mut self.opt_actor, &ga);
        // The clip passes no gradient outside its range.
        for (d, l) in dls.iter_mut().zip(&self.log_std) {
            if !(LOG_STD_MIN..=LOG_STD_MAX).contains(l) {
                *d = 0.0;
            }
        }
        self.opt_log_std.step(&mut [&mut self.log_std[..]], &[&dls[..]]);
        // 3. Critics on r·scale + γ·(1 − done)·V(s′), with the new V.
        let v2 = self.value.forward(&batch.s2, b);
        let y: Vec<f32> =
            (0..b).map(|i| batch.r[i] * self.reward_scale + batch.not_done[i] * self.cfg.gamma * v2[i]).collect();
        // The two critics' steps share nothing but their inputs: side by side, same bits.
        let (c1, c2) = crate::nn::join(
            || super::critic_step(&mut self.q1, &mut self.opt_q1, &x, &y),
            || super::critic_step(&mut self.q2, &mut self.opt_q2, &x, &y),
        );
        let critic_loss = c1.0 + c2.0;
        self.q1_t.soft_update(&self.q1, self.cfg.tau);
        self.q2_t.soft_update(&self.q2, self.cfg.tau);
        let q_mean = q.iter().map(|v| *v as f64).sum::<f64>() / b as f64;
        let out = vec![vloss.get(), critic_loss, actor_loss, q_mean];
        if out.iter().any(|v| !v.is_finite()) {
            return Err(Error::Diverged(format!("iql: value {} critic {critic_loss} actor {actor_loss}", out[0])));
        }
        Ok(out)
    }

    fn put(&self, t: &mut Tensors) {
        for (name, net) in [
            ("actor", &self.actor),
            ("value", &self.value),
            ("q1", &self.q1),
            ("q2", &self.q2),
            ("q1_target", &self.q1_t),
            ("q2_target", &self.q2_t),
        ] {
            net.put(name, t);
        }
        t.insert("actor.log_std".into(), F32Tensor { shape: vec![self.act_dim], data: self.log_std.clone() });
        for (name, o) in [
            ("adam.actor", &self.opt_actor),
            ("adam.log_std", &self.opt_log_std),
            ("adam.value", &self.opt_value),
            ("adam.q1", &self.opt_q1),
            ("adam.q2", &self.opt_q2),
        ] {
            o.put(name, t);
        }
    }
    fn take(&mut self, t: &Tensors) -> std::result::Result<(), String> {
        for (name, net) in [
            ("actor", &mut self.actor),
            ("value", &mut self.value),
            ("q1", &mut self.q1),
            ("q2", &mut self.q2),
            ("q1_target", &mut self.q1_t),
            ("q2_target", &mut self.q2_t),
        ] {
            net.take(name, t)?;
        }
        self.take_log_std(t)?;
        for (name, o) in [
            ("adam.actor", &mut self.opt_actor),
            ("adam.log_std", &mut self.opt_log_std),
            ("adam.value", &mut self.opt_value),
            ("adam.q1", &mut self.opt_q1),
            ("adam.q2", &mut self.opt_q2),
        ] {
            o.take(name, t)?;
        }
        self.invalidate_device();
        Ok(())
    }
    fn put_policy(&self, t: &mut Tensors) {
        self.actor.put("actor", t);
        t.insert("actor.log_std".into(), F32Tensor { shape: vec![self.act_dim], data: self.log_std.clone() });
    }
    fn take_policy(&mut self, t: &Tensors) -> std::result::Result<(), String> {
        self.actor.take("actor", t)?;
        self.invalidate_device();
        self.take_log_std(t)
    }
    /// Each step on the device: value, actor (with its log-stds) and critics, then the targets,
    /// one submission.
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

impl Iql {
    /// Host state changed under a device run: the device copy is uploaded again at the next step.
    fn invalidate_device(&mut self) {
        #[cfg(feature = "gpu")]
        if let Some(d) = &mut self.dev {
            d.invalidate();
        }
    }

    fn take_log_std(&mut self, t: &Tensors) -> std::result::Result<(), String> {
        let v = t.get("actor.log_std").ok_or("missing tensor actor.log_std")?;
        if v.data.len() != self.act_dim {
            return Err(format!("actor.log_std has {} values, expected {}", v.data.len(), self.act_dim));
        }
        self.log_std.clone_from(&v.data);
        Ok(())
    }
}

impl Policy for Iql {
    fn act(&self, obs: &[f64], _rng: &mut Rng, action: &mut [f64]) {
        super::act_with(|s, rows| self.act_batch(s, rows), obs, action)
    }
    fn act_many(&self, obs: &[Vec<f64>], _rngs: &mut [&mut Rng], actions: &mut [Vec<f64>]) {
        super::act_many_with(|s, rows| self.act_batch(s, rows), obs, actions)
    }
    fn name(&self) -> String {
        "iql".into()
    }
}
