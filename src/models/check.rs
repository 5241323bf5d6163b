//! `cari model check`: a fitted dynamics model against the true simulator (none of the anchor
//! codebases can do this; we have the simulator). For sampled dataset rows of each domain:
//!
//! - **one-step error**: the elite-mean prediction of the other state of the transition vs the
//!   recorded one (forward: s′ from (s, a); reverse: s from (s′, a));
//! - **re-simulation error** (rows with `qpos`/`qvel`): the predicted state is put back into
//!   the simulator of that row's dynamics and stepped with the row's action; for a reverse model
//!   this asks "does the predicted previous state lead to s′?", for a forward model it checks
//!   the simulated s′ against the prediction. Reported beside the same measure for the true
//!   state, which is non-zero only where velocities were clipped in the observation;
//! - **h-step error**: the model chained over h dataset actions inside an episode vs the
//!   recorded state h steps away.
//!
//! Source rows are simulated in the source (shifted) dynamics, target rows in the original.

use super::Ensemble;
use super::fit::Direction;
use crate::data::{Domain, Transitions};
use crate::envs::{EnvModel, LocoEnv};
use crate::error::{Error, Result};
use crate::rng::Rng;
use serde::Serialize;

/// Errors of one domain.
#[derive(Debug, Clone, Serialize)]
pub struct DomainCheck {
    /// Domain.
    pub domain: Domain,
    /// Rows checked.
    pub rows: usize,
    /// Mean squared error of the predicted state (mean over rows and dims).
    pub one_step_mse: f64,
    /// Mean squared error of the predicted reward (`None` for a model without a reward head:
    /// BMIL's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_mse: Option<f64>,
    /// Mean squared error of the predicted mean action against the recorded one, for a model
    /// that proposes actions itself (BMIL's s′ → a net).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action_mse: Option<f64>,
    /// Re-simulation MSE of the predicted state (None without qpos/qvel).
    pub resim_mse: Option<f64>,
    /// The same measure for the recorded state (the floor set by velocity clipping).
    pub resim_mse_true_state: Option<f64>,
    /// MSE after chaining `h` steps, for h = 1..=horizon.
    pub multi_step_mse: Vec<f64>,
}

/// Mean elite prediction of [r, Δ] for inputs `x`.
fn elite_mean(model: &Ensemble, x: &[f32]) -> Vec<f32> {
    let preds: Vec<Vec<f32>> = model.elites.iter().map(|&m| model.predict_member(m, x).0).collect();
    let k = preds.len() as f32;
    (0..preds[0].len()).map(|i| preds.iter().map(|p| p[i]).sum::<f32>() / k).collect()
}

/// The model input for (s, a); a history-context model also reads row `i`'s window.
fn input(s: &[f32], a: &[f32], window: Option<(&Transitions, usize)>) -> Vec<f32> {
    let mut x = s.to_vec();
    x.extend_from_slice(a);
    if let Some((t, i)) = window {
        crate::models::fit::history(t, i, &mut x);
    }
    x
}

/// Puts an observation back into the simulator: qpos = [x, obs[..nq−1]], qvel = obs[nq−1..].
fn set_obs(env: &mut LocoEnv, x0: f64, obs: &[f32], nq: usize) {
    let mut qpos = vec![x0];
    qpos.extend(obs[..nq - 1].iter().map(|v| *v as f64));
    let qvel: Vec<f64> = obs[nq - 1..].iter().map(|v| *v as f64).collect();
    env.reset_to(&qpos, &qvel);
}

fn mse(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>() / a.len().max(1) as f64
}

/// Checks `model` on up to `rows` sampled rows per domain. `sims` gives the simulator of
/// each domain (source: shifted, target: original).
pub fn check(
    model: &Ensemble,
    direction: Direction,
    t: &Transitions,
    sims: &[(Domain, EnvModel)],
    rows: usize,
    horizon: usize,
    seed: u64,
) -> Result<Vec<DomainCheck>> {
    let hist = model.cfg.history_width > 0;
    if t.obs_dim + t.act_dim + model.cfg.history_width != model.inp {
        return Err(Error::Invalid(format!(
            "model check: model input width {} vs data obs+act {}",
            model.inp,
            t.obs_dim + t.act_dim
        )));
    }
    let (od, ad, w) = (t.obs_dim, t.act_dim, 1 + t.obs_dim);
    let predict = |from: &[f32], a: &[f32], rows: &[usize]| {
        let x: Vec<f32> = rows
            .iter()
            .enumerate()
            .flat_map(|(k, &i)| input(&from[k * od..(k + 1) * od], &a[k * ad..(k + 1) * ad], hist.then_some((t, i))))
            .collect();
        let p = elite_mean(model, &x);
        let next: Vec<f32> = (0..rows.len() * od).map(|e| from[e] + p[(e / od) * w + 1 + e % od]).collect();
        (next, Some((0..rows.len()).map(|k| p[k * w]).collect::<Vec<f32>>()))
    };
    check_with(predict, None::<fn(&[f32]) -> Vec<f32>>, direction, t, sims, rows, horizon, seed)
}

/// BMIL's backward model against the simulator: its [s′, a] → s − s′ net as a reverse model
/// (one-step, re-simulation and h-step errors, on the same sampled rows as [`check`]), and its
/// s′ → a net's mean action against the recorded one. It has no reward head.
pub fn check_bmil(
    model: &super::bmil::BackwardModel,
    t: &Transitions,
    sims: &[(Domain, EnvModel)],
    rows: usize,
    horizon: usize,
    seed: u64,
) -> Result<Vec<DomainCheck>> {
    if t.obs_dim != model.obs_dim || t.act_dim != model.act_dim {
        return Err(Error::Invalid(format!(
            "model check (bmil): the model is for obs/act widths {}/{}, the data has {}/{}",
            model.obs_dim, model.act_dim, t.obs_dim, t.act_dim
        )));
    }
    let (od, ad) = (t.obs_dim, t.act_dim);
    let predict = |from: &[f32], a: &[f32], rows: &[usize]| {
        let x: Vec<f32> =
            (0..rows.len()).flat_map(|k| [&from[k * od..(k + 1) * od], &a[k * ad..(k + 1) * ad]].concat()).collect();
        let (d, _) = model.obs_net.predict(&x, rows.len());
        ((0..rows.len() * od).map(|e| from[e] + d[e]).collect::<Vec<f32>>(), None)
    };
    let act = |from: &[f32]| model.act_net.predict(from, from.len() / od).0;
    check_with(predict, Some(act), Direction::Reverse, t, sims, rows, horizon, seed)
}

/// Checks the model saved at `path`: an ensemble, in the direction its metadata names, or
/// BMIL's backward model, as the reverse model it is. Returns the direction and the checks; what
/// `cari model check` and the `check-*` stages both run.
pub fn check_saved(
    path: &std::path::Path,
    t: &Transitions,
    sims: &[(Domain, EnvModel)],
    rows: usize,
    horizon: usize,
    seed: u64,
) -> Result<(Direction, Vec<DomainCheck>)> {
    if let Ok((m, _)) = super::bmil::BackwardModel::load(path) {
        return Ok((Direction::Reverse, check_bmil(&m, t, sims, rows, horizon, seed)?));
    }
    let (model, meta) = Ensemble::load(path)?;
    let direction = Direction::of_saved(&meta, path)?;
    Ok((direction, check(&model, direction, t, sims, rows, horizon, seed)?))
}

/// The checks of one model, given as `predict(from, a, rows) → (other states, rewards)` over a
/// batch (`from` and `a` hold one row per entry of `rows`, the dataset row each input is for)
/// and, for a model with its own action proposal, `act(from) → mean actions`. Each step is one
/// batch over the sampled rows: one row at a time, a smoke cell's two 4×400 checks took 17–20 s.
#[allow(clippy::too_many_arguments)]
fn check_with(
    predict: impl Fn(&[f32], &[f32], &[usize]) -> (Vec<f32>, Option<Vec<f32>>),
    act: Option<impl Fn(&[f32]) -> Vec<f32>>,
    direction: Direction,
    t: &Transitions,
    sims: &[(Domain, EnvModel)],
    rows: usize,
    horizon: usize,
    seed: u64,
) -> Result<Vec<DomainCheck>> {
    let mut out = Vec::new();
    for (dom, sim) in sims {
        // A multi-source mix: the source simulator is its first shift's (id 1), so only those
        // source rows are checked against it.
        let in_sim = |i: usize| t.dynamics.as_ref().is_none_or(|d| d[i] <= 1);
        let candidates: Vec<usize> =
            (0..t.len()).filter(|&i| t.domain[i] == *dom && !t.terminals[i] && in_sim(i)).collect();
        if candidates.is_empty() {
            continue;
        }
        let mut rng = Rng::stream(seed, "model-check", *dom as u64);
        let pick: Vec<usize> =
            (0..rows.min(candidates.len())).map(|_| candidates[rng.below(candidates.len() as u64) as usize]).collect();
        let nq = sim.nq();
        let mut env = LocoEnv::new(sim, Rng::new(0));
        let (mut one, mut rew, mut rs, mut rs_true, mut acts) = (0.0, 0.0, 0.0, 0.0, 0.0);
        let mut has_reward = false;
        let mut multi = vec![(0.0f64, 0usize); horizon];
        let has_state = t.qpos.is_some() && t.qvel.is_some();
        let (od, ad) = (t.obs_dim, t.act_dim);
        let from_of = |i: usize| match direction {
            Direction::Forward => t.obs(i),
            Direction::Reverse => t.next_obs(i),
        };
        let froms: Vec<f32> = pick.iter().flat_map(|&i| from_of(i).to_vec()).collect();
        let actions: Vec<f32> = pick.iter().flat_map(|&i| t.action(i).to_vec()).collect();
        let (preds, rewards) = predict(&froms, &actions, &pick);
        let proposed = act.as_ref().map(|f| f(&froms));
        for (k, &i) in pick.iter().enumerate() {
            let (s, s2, a) = (t.obs(i), t.next_obs(i), t.action(i));
            let to = match direction {
                Direction::Forward => s2,
                Direction::Reverse => s,
            };
            let pred = &preds[k * od..(k + 1) * od];
            one += mse(pred, to);
            if let Some(r) = &rewards {
                rew += ((r[k] - t.rewards[i]) as f64).powi(2);
                has_reward = true;
            }
            if let Some(p) = &proposed {
                acts += mse(&p[k * ad..(k + 1) * ad], a);
            }
            if has_state {
                let x0 = t.qpos.as_ref().expect("qpos").data[i * nq];
                let act: Vec<f64> = a.iter().map(|v| *v as f64).collect();
                let mut sim_next = |state: &[f32]| -> Result<Vec<f32>> {
                    set_obs(&mut env, x0, state, nq);
                    env.step(&act)?;
                    Ok(env.obs().iter().map(|v| *v as f32).collect())
                };
                match direction {
                    Direction::Reverse => {
                        rs += mse(&sim_next(pred)?, s2);
                        rs_true += mse(&sim_next(s)?, s2);
                    }
                    Direction::Forward => {
                        let truth = sim_next(s)?;
                        rs += mse(pred, &truth);
                        rs_true += mse(&truth, s2);
                    }
                }
            }
        }
        // Chain the model over h dataset steps inside each row's episode: the rows (dataset
        // indices) each chain visits, fixed by the data alone, then one batch per step over the
        // chains still going; each step's error sums in the rows' order, as one row at a time did.
        let chains: Vec<Vec<usize>> = pick
            .iter()
            .map(|&i| {
                let mut js = Vec::new();
                for h in 0..horizon {
                    let j = match direction {
                        Direction::Forward => i + h,
                        Direction::Reverse => match i.checked_sub(h) {
                            Some(j) => j,
                            None => break,
                        },
                    };
                    if j >= t.len()
                        || t.episode[j] != t.episode[i]
                        || (h > 0 && direction == Direction::Forward && t.terminals[j - 1])
                    {
                        break;
                    }
                    js.push(j);
                }
                js
            })
            .collect();
        let mut cur: Vec<Vec<f32>> = froms.chunks(od).map(<[f32]>::to_vec).collect();
        for (h, slot) in multi.iter_mut().enumerate() {
            let live: Vec<usize> = (0..pick.len()).filter(|&k| chains[k].len() > h).collect();
            if live.is_empty() {
                break;
            }
            let rows: Vec<usize> = live.iter().map(|&k| chains[k][h]).collect();
            // The first step of every chain is the one-step prediction above (row i from i).
            let next = if h == 0 && rows == pick {
                preds.clone()
            } else {
                let x: Vec<f32> = live.iter().flat_map(|&k| cur[k].clone()).collect();
                let a: Vec<f32> = rows.iter().flat_map(|&j| t.action(j).to_vec()).collect();
                predict(&x, &a, &rows).0
            };
            for (n, (&k, &j)) in live.iter().zip(&rows).enumerate() {
                let truth = match direction {
                    Direction::Forward => t.next_obs(j),
                    Direction::Reverse => t.obs(j),
                };
                cur[k] = next[n * od..(n + 1) * od].to_vec();
                slot.0 += mse(&cur[k], truth);
                slot.1 += 1;
            }
        }
        let n = pick.len() as f64;
        out.push(DomainCheck {
            domain: *dom,
            rows: pick.len(),
            one_step_mse: one / n,
            reward_mse: has_reward.then_some(rew / n),
            action_mse: act.is_some().then_some(acts / n),
            resim_mse: has_state.then_some(rs / n),
            resim_mse_true_state: has_state.then_some(rs_true / n),
            multi_step_mse: multi.iter().take_while(|(_, c)| *c > 0).map(|(s, c)| s / *c as f64).collect(),
        });
    }
    Ok(out)
}
