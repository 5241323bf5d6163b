//! Agents. The offline learners (BCQ, BC, TD3+BC, IQL) share one interface
//! ([`learner::Learner`]) and one training loop ([`train::run`]) and train on D_total = D_env ∪
//! D_model; SAC (Haarnoja et al., 2018) only makes the behaviour policies that generate datasets.

pub mod bc;
pub mod bcq;
#[cfg(feature = "gpu")]
mod device;
pub mod iql;
pub mod learner;
pub mod refit;
pub mod sac;
pub mod td3bc;
pub mod train;

pub use learner::{AGENT_FILE, Learner, load_agent, save_agent};

/// One MSE step of a critic (or value net) towards `y` on `x`: Adam on the gradient of
/// mean (q − y)²; returns (loss, mean q). Shared by BCQ's, TD3+BC's and IQL's critics.
pub fn critic_step(net: &mut crate::nn::mlp::Mlp, opt: &mut crate::nn::Adam, x: &[f32], y: &[f32]) -> (f64, f64) {
    let b = y.len();
    let loss = std::cell::Cell::new(0.0f64);
    let qm = std::cell::Cell::new(0.0f64);
    let (g, _) = net.grad(
        x,
        b,
        |q| {
            let mut l = 0.0;
            let d = q
                .iter()
                .zip(y)
                .map(|(q, t)| {
                    l += ((q - t) * (q - t)) as f64 / b as f64;
                    2.0 * (q - t) / b as f32
                })
                .collect();
            loss.set(l);
            qm.set(q.iter().map(|v| *v as f64).sum::<f64>() / b as f64);
            d
        },
        false,
    );
    net.apply(opt, &g);
    (loss.get(), qm.get())
}

/// [`crate::envs::eval::Policy::act`] for a deterministic policy given as a batched forward
/// pass over f32 states (BC's, TD3+BC's and IQL's actors).
pub fn act_with(forward: impl Fn(&[f32], usize) -> Vec<f32>, obs: &[f64], action: &mut [f64]) {
    let o: Vec<f32> = obs.iter().map(|v| *v as f32).collect();
    for (x, v) in action.iter_mut().zip(forward(&o, 1)) {
        *x = v as f64;
    }
}

/// [`crate::envs::eval::Policy::act_many`] for the same: one pass for every state (rows of a
/// GEMM do not interact, so each action equals a lone [`act_with`]).
pub fn act_many_with(forward: impl Fn(&[f32], usize) -> Vec<f32>, obs: &[Vec<f64>], actions: &mut [Vec<f64>]) {
    let o: Vec<f32> = obs.iter().flatten().map(|v| *v as f32).collect();
    let out = forward(&o, obs.len());
    let act_dim = out.len() / obs.len().max(1);
    for (a, v) in actions.iter_mut().zip(out.chunks(act_dim.max(1))) {
        a.iter_mut().zip(v).for_each(|(x, y)| *x = *y as f64);
    }
}

/// One minibatch of transitions, row-major, as BCQ and SAC consume it: one type so the samplers
/// (dataset, replay ring) and the learners cannot disagree on the order of five slices.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    /// States, `rows × obs_dim`.
    pub s: Vec<f32>,
    /// Actions, `rows × act_dim`.
    pub a: Vec<f32>,
    /// Rewards.
    pub r: Vec<f32>,
    /// Next states, `rows × obs_dim`.
    pub s2: Vec<f32>,
    /// 0 where the transition ends in a terminal state (no bootstrap), else 1.
    pub not_done: Vec<f32>,
}

impl Batch {
    /// An empty batch with room for `rows` rows.
    pub fn with_capacity(rows: usize, obs_dim: usize, act_dim: usize) -> Self {
        Self {
            s: Vec::with_capacity(rows * obs_dim),
            a: Vec::with_capacity(rows * act_dim),
            r: Vec::with_capacity(rows),
            s2: Vec::with_capacity(rows * obs_dim),
            not_done: Vec::with_capacity(rows),
        }
    }

    /// Appends one row.
    pub fn push(&mut self, s: &[f32], a: &[f32], r: f32, s2: &[f32], not_done: f32) {
        self.s.extend_from_slice(s);
        self.a.extend_from_slice(a);
        self.r.push(r);
        self.s2.extend_from_slice(s2);
        self.not_done.push(not_done);
    }

    /// Rows in the batch.
    pub fn rows(&self) -> usize {
        self.r.len()
    }
}
