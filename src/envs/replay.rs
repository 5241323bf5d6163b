//! `cari env replay`: drive explicit initial states and float64 actions through an env and
//! record every step. For re-simulating dataset actions under other dynamics and for the
//! bit-exact cross-checks against gymnasium.

use super::{EnvModel, LocoEnv};
use crate::data::npy::F64Matrix;
use crate::data::parquet::write_columns;
use crate::error::{Error, Result};
use crate::rng::Rng;
use arrow_array::{ArrayRef, BooleanArray, FixedSizeListArray, Float64Array, UInt32Array};
use arrow_schema::{DataType, Field};
use std::path::Path;
use std::sync::Arc;

/// The recorded steps.
#[derive(Debug, Clone, Default)]
pub struct Replay {
    /// Observation width.
    pub obs_dim: usize,
    /// Step within the episode (0-based: the first step after a reset is 0).
    pub step: Vec<u32>,
    /// Episode index (= the INIT row used).
    pub episode: Vec<u32>,
    /// Observation returned by the step (after the action), `[T, obs_dim]`.
    pub observations: Vec<f64>,
    /// Rewards.
    pub rewards: Vec<f64>,
    /// Unhealthy after the step.
    pub terminated: Vec<bool>,
    /// Time limit reached at the step.
    pub truncated: Vec<bool>,
}

/// Replays `actions` (`[T, act_dim]`), taking the next row of `init` (`[n, nq+nv]`, qpos then
/// qvel) at the first reset and after each termination or truncation.
pub fn replay(
    model: &EnvModel,
    init: &F64Matrix,
    actions: &F64Matrix,
    init_path: &Path,
    act_path: &Path,
) -> Result<Replay> {
    let (init_rows, init_cols, act_cols) = (init.rows, init.cols, actions.cols);
    let (init, actions) = (&init.data[..], &actions.data[..]);
    let (nq, nv) = (model.nq(), model.nv());
    let act_dim = model.name.act_dim();
    if init_cols != nq + nv {
        return Err(Error::Invalid(format!(
            "{}: INIT has {init_cols} columns, expected nq+nv = {nq}+{nv} = {} for {} (qpos then qvel)",
            init_path.display(),
            nq + nv,
            model.name.as_str()
        )));
    }
    if act_cols != act_dim {
        return Err(Error::Invalid(format!(
            "{}: ACTIONS has {act_cols} columns, expected {act_dim} for {}",
            act_path.display(),
            model.name.as_str()
        )));
    }
    if init_rows == 0 {
        return Err(Error::Empty { file: init_path.into(), detail: ": INIT has no rows".into() });
    }
    if let Some(i) = init.iter().position(|x| !x.is_finite()) {
        return Err(Error::NonFinite {
            file: init_path.into(),
            key: "INIT".into(),
            row: i / init_cols,
            value: init[i],
        });
    }
    if let Some(i) = actions.iter().position(|x| !x.is_finite()) {
        return Err(Error::NonFinite {
            file: act_path.into(),
            key: "ACTIONS".into(),
            row: i / act_dim,
            value: actions[i],
        });
    }
    let t_len = actions.len() / act_dim;
    let obs_dim = model.name.obs_dim();
    let mut env = LocoEnv::new(model, Rng::new(0));
    let mut out = Replay { obs_dim, ..Default::default() };
    let mut obs = vec![0.0; obs_dim];
    let mut ep = 0usize;
    let mut need_reset = true;
    for t in 0..t_len {
        if need_reset {
            if ep >= init_rows {
                return Err(Error::Invalid(format!(
                    "{}: INIT has {init_rows} rows, but action {t} starts episode {} and needs another",
                    init_path.display(),
                    ep + 1
                )));
            }
            let row = &init[ep * init_cols..(ep + 1) * init_cols];
            env.reset_to(&row[..nq], &row[nq..]);
            need_reset = false;
        }
        let s = env.step(&actions[t * act_dim..(t + 1) * act_dim])?;
        env.obs_into(&mut obs);
        out.step.push(env.elapsed - 1);
        out.episode.push(ep as u32);
        out.observations.extend_from_slice(&obs);
        out.rewards.push(s.reward);
        out.terminated.push(s.terminated);
        out.truncated.push(s.truncated);
        if s.terminated || s.truncated {
            ep += 1;
            need_reset = true;
        }
    }
    Ok(out)
}

/// Writes a replay atomically.
pub fn write_replay(r: &Replay, out: &Path, footer: &[(String, String)]) -> Result<()> {
    let inner = Arc::new(Field::new("item", DataType::Float64, false));
    let cols: Vec<(&str, ArrayRef)> = vec![
        ("step", Arc::new(UInt32Array::from(r.step.clone()))),
        ("episode", Arc::new(UInt32Array::from(r.episode.clone()))),
        (
            "observations",
            Arc::new(FixedSizeListArray::new(
                inner,
                r.obs_dim as i32,
                Arc::new(Float64Array::from(r.observations.clone())),
                None,
            )),
        ),
        ("rewards", Arc::new(Float64Array::from(r.rewards.clone()))),
        ("terminated", Arc::new(BooleanArray::from(r.terminated.clone()))),
        ("truncated", Arc::new(BooleanArray::from(r.truncated.clone()))),
    ];
    write_columns(out, cols, footer)
}
