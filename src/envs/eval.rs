//! Policy evaluation: N episodes in parallel (rayon; one shared model, one `MjData` per
//! episode). Episode `i` draws its reset noise and any policy noise from the stream
//! (seed, "eval", i), so the returns do not depend on the thread count.

use super::{EnvModel, LocoEnv};
use crate::error::Result;
use crate::rng::Rng;
use rayon::prelude::*;

/// Something that acts. Later issues' agents (BCQ, BC, SAC) implement this.
pub trait Policy: Sync {
    /// Fills `action` for `obs`. `rng` is the episode's own stream (for stochastic policies).
    fn act(&self, obs: &[f64], rng: &mut Rng, action: &mut [f64]);
    /// Like `act`, and returns log π(action | obs) where the policy has a density (the uniform
    /// policy, SAC's tanh-Gaussian), NaN otherwise: D4RL's `infos/action_log_probs`.
    fn act_logp(&self, obs: &[f64], rng: &mut Rng, action: &mut [f64]) -> f64 {
        self.act(obs, rng, action);
        f64::NAN
    }
    /// Acts for several episodes at once (`obs[i]` with its episode's stream `rngs[i]`), giving
    /// the same actions as [`Policy::act`] on each: policies whose networks batch well (BCQ's
    /// 100 sampled actions per state) override it to make one pass for all of them.
    fn act_many(&self, obs: &[Vec<f64>], rngs: &mut [&mut Rng], actions: &mut [Vec<f64>]) {
        for ((o, r), a) in obs.iter().zip(rngs.iter_mut()).zip(actions.iter_mut()) {
            self.act(o, r, a);
        }
    }
    /// A short name for logs and manifests.
    fn name(&self) -> String;
}

/// Uniform actions in [−1, 1]: D4RL's *random* behaviour.
#[derive(Debug, Clone, Copy, Default)]
pub struct RandomPolicy;

impl Policy for RandomPolicy {
    fn act(&self, _obs: &[f64], rng: &mut Rng, action: &mut [f64]) {
        for a in action.iter_mut() {
            *a = rng.range(-1.0, 1.0);
        }
    }
    fn act_logp(&self, obs: &[f64], rng: &mut Rng, action: &mut [f64]) -> f64 {
        self.act(obs, rng, action);
        -(action.len() as f64) * std::f64::consts::LN_2
    }
    fn name(&self) -> String {
        "random".into()
    }
}

/// All-zero actions: a baseline that shows what standing still scores.
#[derive(Debug, Clone, Copy, Default)]
pub struct ZeroPolicy;

impl Policy for ZeroPolicy {
    fn act(&self, _obs: &[f64], _rng: &mut Rng, action: &mut [f64]) {
        action.fill(0.0);
    }
    fn name(&self) -> String {
        "zero".into()
    }
}

/// Result of an evaluation.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalResult {
    /// Policy name.
    pub policy: String,
    /// Env name.
    pub env: String,
    /// Dynamics label.
    pub dynamics: String,
    /// Seed.
    pub seed: u64,
    /// Return of each episode, in episode order.
    pub returns: Vec<f64>,
    /// Length of each episode.
    pub lengths: Vec<u32>,
    /// Mean return.
    pub return_mean: f64,
    /// Standard deviation of the return (population).
    pub return_std: f64,
    /// D4RL normalized score of the mean return.
    pub normalized_score: f64,
    /// Env steps taken.
    pub env_steps: u64,
}

impl EvalResult {
    /// Mean episode length: tells a policy that balances until the time limit from one that
    /// moves (train curves, behaviour checkpoints, `cari evaluate`).
    pub fn length_mean(&self) -> f64 {
        self.lengths.iter().map(|l| *l as f64).sum::<f64>() / self.lengths.len().max(1) as f64
    }
}

/// Runs one episode to its end; returns (return, length).
pub fn run_episode(env: &mut LocoEnv, policy: &dyn Policy) -> Result<(f64, u32)> {
    env.reset();
    let mut obs = env.obs();
    let mut act = vec![0.0; env.name.act_dim()];
    let mut ret = 0.0;
    loop {
        policy.act(&obs, &mut env.rng, &mut act);
        let s = env.step(&act)?;
        ret += s.reward;
        if s.terminated || s.truncated {
            return Ok((ret, env.elapsed));
        }
        env.obs_into(&mut obs);
    }
}

/// Runs the episodes `ids` side by side, one env each, asking the policy for all the live
/// episodes' actions at once; returns (return, length) per episode in `ids` order.
fn run_group(
    model: &EnvModel,
    policy: &dyn Policy,
    ids: std::ops::Range<usize>,
    seed: u64,
    pb: &indicatif::ProgressBar,
) -> Result<Vec<(f64, u32)>> {
    let mut envs: Vec<LocoEnv> =
        ids.clone().map(|i| LocoEnv::new(model, Rng::stream(seed, "eval", i as u64))).collect();
    let mut obs: Vec<Vec<f64>> = envs
        .iter_mut()
        .map(|e| {
            e.reset();
            e.obs()
        })
        .collect();
    let act_dim = model.name.act_dim();
    let mut out = vec![(0.0, 0u32); envs.len()];
    let mut live: Vec<usize> = (0..envs.len()).collect();
    while !live.is_empty() {
        let o: Vec<Vec<f64>> = live.iter().map(|&k| std::mem::take(&mut obs[k])).collect();
        let mut acts = vec![vec![0.0; act_dim]; live.len()];
        {
            let mut rngs: Vec<&mut Rng> = envs
                .iter_mut()
                .enumerate()
                .filter(|(k, _)| live.binary_search(k).is_ok())
                .map(|(_, e)| &mut e.rng)
                .collect();
            policy.act_many(&o, &mut rngs, &mut acts);
        }
        let mut still = Vec::with_capacity(live.len());
        for ((&k, a), o) in live.iter().zip(&acts).zip(o) {
            let s = envs[k].step(a)?;
            out[k].0 += s.reward;
            if s.terminated || s.truncated {
                out[k].1 = envs[k].elapsed;
                pb.inc(1);
            } else {
                obs[k] = o;
                envs[k].obs_into(&mut obs[k]);
                still.push(k);
            }
        }
        live = still;
    }
    Ok(out)
}

/// The evaluation seed of one grid point: derived from the study seed and the point's dynamics
/// label, so a point scores the same wherever it sits in a grid (and a grid can grow).
pub fn grid_point_seed(seed: u64, dynamics: &super::Dynamics) -> u64 {
    Rng::stream(seed, &format!("robustness {}", dynamics.label()), 0).next_u64()
}

/// `policy` evaluated in `env` under every dynamics of `grid`, `episodes` episodes each (in
/// parallel inside a point), each point seeded by [`grid_point_seed`].
pub fn evaluate_grid(
    env: super::EnvName,
    policy: &dyn Policy,
    grid: &[super::Dynamics],
    episodes: usize,
    seed: u64,
) -> Result<Vec<EvalResult>> {
    let pb = crate::progress::bar(grid.len() as u64, "dynamics grid");
    let mut out = Vec::with_capacity(grid.len());
    for d in grid {
        let model = EnvModel::new(env, d)?;
        let r = evaluate(&model, policy, episodes, grid_point_seed(seed, d))?;
        tracing::info!(
            "{}: return {:.1} ± {:.1}, normalized {:.1}",
            r.dynamics,
            r.return_mean,
            r.return_std,
            r.normalized_score
        );
        out.push(r);
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(out)
}

/// Evaluates `policy` for `episodes` episodes with `seed`.
pub fn evaluate(model: &EnvModel, policy: &dyn Policy, episodes: usize, seed: u64) -> Result<EvalResult> {
    // Episodes run in fixed groups, one per worker, in lockstep inside a group so a batching
    // policy makes one network pass per step for the whole group. Each episode has its own env
    // and stream and the networks' rows do not interact, so the results do not depend on how
    // episodes are grouped (or on the thread count).
    let pb = crate::progress::bar(episodes as u64, "evaluate");
    let per = episodes.div_ceil(rayon::current_num_threads().max(1)).max(1);
    let out: Vec<(f64, u32)> = (0..episodes.div_ceil(per))
        .into_par_iter()
        .map(|g| run_group(model, policy, g * per..((g + 1) * per).min(episodes), seed, &pb))
        .collect::<Result<Vec<_>>>()?
        .concat();
    pb.finish_and_clear();
    let returns: Vec<f64> = out.iter().map(|r| r.0).collect();
    let lengths: Vec<u32> = out.iter().map(|r| r.1).collect();
    let n = returns.len().max(1) as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean) * (r - mean)).sum::<f64>() / n).sqrt();
    Ok(EvalResult {
        policy: policy.name(),
        env: model.name.as_str().into(),
        dynamics: model.dynamics.label(),
        seed,
        env_steps: lengths.iter().map(|l| *l as u64).sum(),
        returns,
        lengths,
        return_mean: mean,
        return_std: std,
        normalized_score: model.name.normalized_score(mean),
    })
}
