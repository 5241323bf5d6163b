//! D4RL-protocol datasets made in our own MuJoCo envs (DESIGN.md §7): a behaviour policy runs
//! whole episodes (reset noise, 1000-step limit) until the requested number of rows, and the
//! rows are written in D4RL's HDF5 layout (`observations`, `actions`, `next_observations`,
//! `rewards`, `terminals`, `timeouts`, `infos/qpos`, `infos/qvel`, `infos/action_log_probs`,
//! `metadata/*`; gzip as D4RL's `collect_data.py`). Episodes are generated in parallel waves;
//! episode `i` uses the stream (seed, "generate", i), so the bytes do not depend on threads.

use super::{Domain, StateMatrix, Transitions};
use crate::envs::eval::Policy;
use crate::envs::{EnvModel, LocoEnv};
use crate::error::{Error, Result};
use crate::rng::Rng;
use rayon::prelude::*;
use std::path::Path;

/// The most episodes one parallel wave runs. A wave's size never changes the bytes: episode `i`
/// has its own stream, and episodes are kept in index order until `rows` is reached, so a wave
/// only decides how many episodes past the last kept one are simulated and thrown away.
const WAVE: usize = 32;

/// Episodes the next wave runs: enough for the rows still missing at the mean episode length seen
/// so far (plus a quarter, so one more wave is rarely needed), rounded up to the thread count and
/// at most [`WAVE`]. Before any episode is seen, one per thread. A medium-replay part of 1.7k rows
/// from a 300-step policy needs about 6 episodes; a fixed wave of 32 ran 5x the work.
#[doc(hidden)]
pub fn wave_size(missing: usize, rows_seen: usize, episodes_seen: usize, threads: usize) -> usize {
    let threads = threads.max(1);
    let want = if episodes_seen == 0 {
        threads
    } else {
        let mean = rows_seen as f64 / episodes_seen as f64;
        (missing as f64 / mean * 1.25).ceil() as usize
    };
    want.max(1).div_ceil(threads).saturating_mul(threads).min(WAVE.max(threads))
}

/// Rolls `policy` out until `rows` transitions exist. The last episode is cut at `rows` and its
/// last row marked as a timeout, so every episode in the file ends with a flag.
pub fn rollout_dataset(
    model: &EnvModel,
    policy: &dyn Policy,
    rows: usize,
    seed: u64,
    purpose: &str,
    domain: Domain,
) -> Result<Transitions> {
    if rows == 0 {
        return Err(Error::Invalid("generate: rows must be > 0".into()));
    }
    let name = model.name;
    let (obs_dim, act_dim, nq, nv) = (name.obs_dim(), name.act_dim(), model.nq(), model.nv());
    let mut t = Transitions { obs_dim, act_dim, ..Default::default() };
    let mut qpos = Vec::new();
    let mut qvel = Vec::new();
    let mut next_ep = 0u64;
    let (mut rows_seen, mut episodes_seen) = (0usize, 0usize);
    let pb = crate::progress::bar(rows as u64, "generate");
    while t.len() < rows {
        let wave = wave_size(rows - t.len(), rows_seen, episodes_seen, rayon::current_num_threads()) as u64;
        let eps: Vec<Transitions> = (next_ep..next_ep + wave)
            .into_par_iter()
            .map(|i| episode(model, policy, Rng::stream(seed, purpose, i)))
            .collect::<Result<_>>()?;
        next_ep += wave;
        rows_seen += eps.iter().map(Transitions::len).sum::<usize>();
        episodes_seen += eps.len();
        for e in eps {
            if t.len() >= rows {
                break;
            }
            let take = e.len().min(rows - t.len());
            let mut e = if take < e.len() { e.select(&(0..take).collect::<Vec<_>>()) } else { e };
            if !(e.terminals[take - 1] || e.timeouts[take - 1]) {
                e.timeouts[take - 1] = true;
            }
            let q = e.qpos.take().expect("episode has qpos");
            let v = e.qvel.take().expect("episode has qvel");
            qpos.extend_from_slice(&q.data);
            qvel.extend_from_slice(&v.data);
            t.append(&e)?;
        }
        pb.set_position(t.len() as u64);
    }
    pb.finish_and_clear();
    t.renumber_episodes();
    t.domain = vec![domain; t.len()];
    t.qpos = Some(StateMatrix { dim: nq, data: qpos });
    t.qvel = Some(StateMatrix { dim: nv, data: qvel });
    Ok(t)
}

/// A dataset made of parts, each rolled out by its own policy (medium-replay: one part per
/// training checkpoint; medium-expert: medium then expert). Part `k` gets `rows[k]` rows and
/// the streams (seed, "<purpose>/<k>", episode).
pub fn rollout_parts(
    model: &EnvModel,
    parts: &[(&dyn Policy, usize)],
    seed: u64,
    purpose: &str,
    domain: Domain,
) -> Result<Transitions> {
    let mut t = Transitions::default();
    for (k, (policy, rows)) in parts.iter().enumerate() {
        if *rows == 0 {
            continue;
        }
        let p = if parts.len() == 1 { purpose.to_string() } else { format!("{purpose}/{k}") };
        t.append(&rollout_dataset(model, *policy, *rows, seed, &p, domain)?)?;
    }
    Ok(t)
}

/// One whole episode (terminal wins over the time limit).
fn episode(model: &EnvModel, policy: &dyn Policy, rng: Rng) -> Result<Transitions> {
    let name = model.name;
    let (obs_dim, act_dim) = (name.obs_dim(), name.act_dim());
    let mut env = LocoEnv::new(model, rng);
    env.reset();
    let mut t = Transitions { obs_dim, act_dim, ..Default::default() };
    let (mut qp, mut qv) = (Vec::new(), Vec::new());
    let mut obs = env.obs();
    let mut act = vec![0.0; act_dim];
    let mut next = vec![0.0; obs_dim];
    let mut lp = Vec::new();
    loop {
        qp.extend_from_slice(env.qpos());
        qv.extend_from_slice(env.qvel());
        lp.push(policy.act_logp(&obs, &mut env.rng, &mut act) as f32);
        let s = env.step(&act)?;
        env.obs_into(&mut next);
        t.observations.extend(obs.iter().map(|x| *x as f32));
        t.actions.extend(act.iter().map(|x| *x as f32));
        t.next_observations.extend(next.iter().map(|x| *x as f32));
        t.rewards.push(s.reward as f32);
        t.terminals.push(s.terminated);
        t.timeouts.push(s.truncated && !s.terminated);
        t.episode.push(0);
        t.step.push(env.elapsed - 1);
        t.domain.push(Domain::Target);
        if s.terminated || s.truncated {
            break;
        }
        std::mem::swap(&mut obs, &mut next);
    }
    t.qpos = Some(StateMatrix { dim: model.nq(), data: qp });
    t.qvel = Some(StateMatrix { dim: model.nv(), data: qv });
    t.log_prob = Some(lp);
    Ok(t)
}

fn h5(file: &Path, e: impl std::fmt::Display) -> Error {
    Error::Hdf5 { file: file.into(), msg: e.to_string() }
}

/// Writes `t` in D4RL's layout, atomically (temp file + rename). `metadata` holds string or
/// integer values stored under `metadata/`.
pub fn write_d4rl(t: &Transitions, out: &Path, metadata: &[(&str, serde_json::Value)]) -> Result<()> {
    t.validate(out)?;
    super::parquet::atomic_write(out, |tmp| {
        let f = hdf5::File::create(tmp).map_err(|e| h5(tmp, e))?;
        let n = t.len();
        let m2 = |v: &[f32], d: usize| ndarray::Array2::from_shape_vec((n, d), v.to_vec()).expect("shape");
        gz(&f, out, "observations", &m2(&t.observations, t.obs_dim))?;
        gz(&f, out, "actions", &m2(&t.actions, t.act_dim))?;
        gz(&f, out, "next_observations", &m2(&t.next_observations, t.obs_dim))?;
        gz(&f, out, "rewards", &ndarray::Array1::from_vec(t.rewards.clone()))?;
        gz(&f, out, "terminals", &ndarray::Array1::from_vec(t.terminals.clone()))?;
        gz(&f, out, "timeouts", &ndarray::Array1::from_vec(t.timeouts.clone()))?;
        let infos = f.create_group_builder().obj_track_times(false).create("infos").map_err(|e| h5(out, e))?;
        for (key, m) in [("qpos", &t.qpos), ("qvel", &t.qvel)] {
            if let Some(m) = m {
                let a = ndarray::Array2::from_shape_vec((n, m.dim), m.data.clone()).expect("shape");
                gz(&infos, out, key, &a)?;
            }
        }
        // The behaviour policy's log π(a|s) (uniform: −d·ln 2; SAC: its tanh-Gaussian density);
        // NaN for rows whose policy has none.
        let lp = ndarray::Array1::from_vec(t.log_prob.clone().unwrap_or_else(|| vec![f32::NAN; n]));
        gz(&infos, out, "action_log_probs", &lp)?;
        let meta = f.create_group_builder().obj_track_times(false).create("metadata").map_err(|e| h5(out, e))?;
        for (k, v) in metadata {
            match v {
                serde_json::Value::Number(x) if x.is_i64() => {
                    let a = ndarray::arr0(x.as_i64().expect("i64"));
                    meta.new_dataset_builder().with_data(&a).create(*k).map_err(|e| h5(out, e))?;
                }
                other => {
                    let s = match other {
                        serde_json::Value::String(s) => s.clone(),
                        o => o.to_string(),
                    };
                    let vs: hdf5::types::VarLenUnicode =
                        s.parse().map_err(|e| h5(out, format!("metadata/{k}: {e:?}")))?;
                    meta.new_dataset_builder().with_data(&ndarray::arr0(vs)).create(*k).map_err(|e| h5(out, e))?;
                }
            }
        }
        f.close().map_err(|e| h5(tmp, e))
    })
}

/// One gzip-compressed dataset (level 4, as D4RL's `create_dataset(..., compression='gzip')`).
fn gz<T: hdf5::H5Type, D: ndarray::Dimension>(
    g: &hdf5::Group,
    out: &Path,
    key: &str,
    a: &ndarray::Array<T, D>,
) -> Result<()> {
    g.new_dataset_builder().deflate(4).with_data(a).create(key).map(|_| ()).map_err(|e| h5(out, format!("{key}: {e}")))
}
