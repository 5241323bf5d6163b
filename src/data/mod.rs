//! Datasets: the one transition table every stage reads and writes (DESIGN.md §4), the HDF5
//! readers for D4RL / DARA / Minari, the cross-domain mix and summary statistics.

pub mod generate;
pub mod hdf5io;
pub mod inspect;
pub mod mix;
pub mod npy;
pub mod parquet;

use crate::error::{Error, Result};
use std::path::Path;

/// Which dynamics produced a row: the shifted *source* domain or the original *target* domain.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Domain {
    /// Shifted dynamics (DARA body-mass files or our shifted MuJoCo model).
    Source,
    /// Original dynamics, where policies are evaluated.
    Target,
}

impl Domain {
    /// The string stored in the `domain` column.
    pub fn as_str(self) -> &'static str {
        match self {
            Domain::Source => "source",
            Domain::Target => "target",
        }
    }
    /// Parses the column value.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "source" => Some(Domain::Source),
            "target" => Some(Domain::Target),
            _ => None,
        }
    }
}

/// A row-major `[rows, dim]` matrix of simulator state (qpos or qvel) in float64, so a row
/// can be re-simulated exactly with `reset_to`.
#[derive(Debug, Clone, PartialEq)]
pub struct StateMatrix {
    /// Width of one row.
    pub dim: usize,
    /// `rows * dim` values.
    pub data: Vec<f64>,
}

/// A table of transitions in the cari schema. Vector columns are flat row-major buffers so
/// they move into Arrow without copies.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Transitions {
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// `[n, obs_dim]`.
    pub observations: Vec<f32>,
    /// `[n, obs_dim]`.
    pub next_observations: Vec<f32>,
    /// `[n, act_dim]`.
    pub actions: Vec<f32>,
    /// `[n]`.
    pub rewards: Vec<f32>,
    /// The episode ended in a failure state (bootstrapping stops).
    pub terminals: Vec<bool>,
    /// The episode was cut by the time limit (bootstrapping continues). Never set with `terminals`.
    pub timeouts: Vec<bool>,
    /// Episode id within the file.
    pub episode: Vec<u32>,
    /// Step within the episode.
    pub step: Vec<u32>,
    /// Which dynamics produced each row.
    pub domain: Vec<Domain>,
    /// Optional return-based sampling weight (ROMI prioritisation).
    pub weight: Option<Vec<f32>>,
    /// Optional simulator positions before the step.
    pub qpos: Option<StateMatrix>,
    /// Optional simulator velocities before the step.
    pub qvel: Option<StateMatrix>,
    /// Imagined rows only: the rollout step that produced the row.
    pub horizon: Option<Vec<u8>>,
    /// Multi-source mixes only (issue 27): which of the mix's dynamics produced the row, as an
    /// index into the list its footer records (`cari.dynamics`: 0 = the target's, then each
    /// source shift in config order). Imagined rows carry their start row's.
    pub dynamics: Option<Vec<u16>>,
    /// Generated rows only: log π(a|s) of the behaviour policy (D4RL's `infos/action_log_probs`;
    /// NaN where the policy has no density). Not part of the Parquet schema.
    pub log_prob: Option<Vec<f32>>,
}

impl Transitions {
    /// Number of rows.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }
    /// True when there are no rows.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
    /// Sets `episode` and `step` from `terminals` and `timeouts`, for loaders and generators
    /// that build the end flags first.
    pub fn renumber_episodes(&mut self) {
        let ends: Vec<bool> = self.terminals.iter().zip(&self.timeouts).map(|(a, b)| *a || *b).collect();
        (self.episode, self.step) = number_episodes(&ends);
    }
    /// Observation row `i`.
    pub fn obs(&self, i: usize) -> &[f32] {
        &self.observations[i * self.obs_dim..(i + 1) * self.obs_dim]
    }
    /// Next-observation row `i`.
    pub fn next_obs(&self, i: usize) -> &[f32] {
        &self.next_observations[i * self.obs_dim..(i + 1) * self.obs_dim]
    }
    /// Action row `i`.
    pub fn action(&self, i: usize) -> &[f32] {
        &self.actions[i * self.act_dim..(i + 1) * self.act_dim]
    }

    /// Rows `idx` in that order (used by the mix and by tests).
    pub fn select(&self, idx: &[usize]) -> Transitions {
        fn rows<T: Copy>(v: &[T], d: usize, idx: &[usize]) -> Vec<T> {
            let mut out = Vec::with_capacity(idx.len() * d);
            for &i in idx {
                out.extend_from_slice(&v[i * d..(i + 1) * d]);
            }
            out
        }
        let sm =
            |m: &Option<StateMatrix>| m.as_ref().map(|m| StateMatrix { dim: m.dim, data: rows(&m.data, m.dim, idx) });
        Transitions {
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            observations: rows(&self.observations, self.obs_dim, idx),
            next_observations: rows(&self.next_observations, self.obs_dim, idx),
            actions: rows(&self.actions, self.act_dim, idx),
            rewards: rows(&self.rewards, 1, idx),
            terminals: rows(&self.terminals, 1, idx),
            timeouts: rows(&self.timeouts, 1, idx),
            episode: rows(&self.episode, 1, idx),
            step: rows(&self.step, 1, idx),
            domain: rows(&self.domain, 1, idx),
            weight: self.weight.as_ref().map(|w| rows(w, 1, idx)),
            qpos: sm(&self.qpos),
            qvel: sm(&self.qvel),
            horizon: self.horizon.as_ref().map(|h| rows(h, 1, idx)),
            dynamics: self.dynamics.as_ref().map(|h| rows(h, 1, idx)),
            log_prob: self.log_prob.as_ref().map(|h| rows(h, 1, idx)),
        }
    }

    /// Appends `other` below `self`; episode ids of `other` are shifted so they stay unique.
    /// Optional columns survive when both sides have them (or `self` has no rows yet).
    pub fn append(&mut self, other: &Transitions) -> Result<()> {
        self.append_with(other, true)
    }

    /// Appends `other` keeping its episode ids (imagined rollouts carry unique ids already).
    pub fn append_keep_ids(&mut self, other: &Transitions) -> Result<()> {
        self.append_with(other, false)
    }

    fn append_with(&mut self, other: &Transitions, renumber: bool) -> Result<()> {
        if self.is_empty() && self.obs_dim == 0 {
            *self = other.clone();
            return Ok(());
        }
        if self.obs_dim != other.obs_dim || self.act_dim != other.act_dim {
            return Err(Error::Invalid(format!(
                "cannot append tables of widths obs {}/act {} and obs {}/act {}",
                self.obs_dim, self.act_dim, other.obs_dim, other.act_dim
            )));
        }
        let empty = self.is_empty();
        let shift = if renumber { self.episode.iter().max().map_or(0, |m| m + 1) } else { 0 };
        self.observations.extend_from_slice(&other.observations);
        self.next_observations.extend_from_slice(&other.next_observations);
        self.actions.extend_from_slice(&other.actions);
        self.rewards.extend_from_slice(&other.rewards);
        self.terminals.extend_from_slice(&other.terminals);
        self.timeouts.extend_from_slice(&other.timeouts);
        self.episode.extend(other.episode.iter().map(|e| e + shift));
        self.step.extend_from_slice(&other.step);
        self.domain.extend_from_slice(&other.domain);
        fn join<T: Clone>(a: Option<Vec<T>>, b: &Option<Vec<T>>, empty: bool) -> Option<Vec<T>> {
            match (a, b) {
                (Some(mut a), Some(b)) => {
                    a.extend_from_slice(b);
                    Some(a)
                }
                (None, Some(b)) if empty => Some(b.clone()),
                _ => None,
            }
        }
        self.weight = join(self.weight.take(), &other.weight, empty);
        self.horizon = join(self.horizon.take(), &other.horizon, empty);
        self.dynamics = join(self.dynamics.take(), &other.dynamics, empty);
        self.log_prob = join(self.log_prob.take(), &other.log_prob, empty);
        let join_m = |a: Option<StateMatrix>, b: &Option<StateMatrix>| match (a, b) {
            (Some(mut a), Some(b)) if a.dim == b.dim => {
                a.data.extend_from_slice(&b.data);
                Some(a)
            }
            (None, Some(b)) if empty => Some(b.clone()),
            _ => None,
        };
        self.qpos = join_m(self.qpos.take(), &other.qpos);
        self.qvel = join_m(self.qvel.take(), &other.qvel);
        Ok(())
    }

    /// Checks that all columns have consistent lengths and that float columns are finite.
    pub fn validate(&self, file: &Path) -> Result<()> {
        let n = self.len();
        let check_len = |key: &str, got: usize, want: usize| {
            if got != want {
                Err(Error::Schema {
                    file: file.to_path_buf(),
                    column: key.into(),
                    msg: format!("has {got} values, expected {want}"),
                })
            } else {
                Ok(())
            }
        };
        check_len("observations", self.observations.len(), n * self.obs_dim)?;
        check_len("next_observations", self.next_observations.len(), n * self.obs_dim)?;
        check_len("actions", self.actions.len(), n * self.act_dim)?;
        check_len("terminals", self.terminals.len(), n)?;
        check_len("timeouts", self.timeouts.len(), n)?;
        check_len("episode", self.episode.len(), n)?;
        check_len("step", self.step.len(), n)?;
        check_len("domain", self.domain.len(), n)?;
        for (key, v, d) in [
            ("observations", &self.observations, self.obs_dim),
            ("next_observations", &self.next_observations, self.obs_dim),
            ("actions", &self.actions, self.act_dim),
            ("rewards", &self.rewards, 1),
        ] {
            check_finite(file, key, v, d)?;
        }
        Ok(())
    }

    /// ROMI's return weight per row: the row's trajectory return, min-max normalised over
    /// trajectories to [0, 1] as `(R − R_min) / max(1, R_max − R_min)` (wenzhe-li/romi
    /// `scripts/train_bcq.py`, weight_k = 0). Used for rollout starts and real-row sampling.
    pub fn return_weights(&self) -> Vec<f32> {
        let rets = self.episode_returns();
        let (lo, hi) = rets.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), r| (a.min(*r), b.max(*r)));
        let span = (hi - lo).max(1.0);
        let mut w = Vec::with_capacity(self.len());
        let mut k = 0usize;
        for i in 0..self.len() {
            if i > 0 && self.episode[i] != self.episode[i - 1] {
                k += 1;
            }
            w.push(((rets[k] - lo) / span) as f32);
        }
        w
    }

    /// Undiscounted return of every episode, in order of first appearance.
    pub fn episode_returns(&self) -> Vec<f64> {
        let mut out: Vec<f64> = Vec::new();
        let mut last: Option<u32> = None;
        for (i, &e) in self.episode.iter().enumerate() {
            if last != Some(e) {
                out.push(0.0);
                last = Some(e);
            }
            *out.last_mut().expect("pushed above") += self.rewards[i] as f64;
        }
        out
    }
}

/// Fails on the first NaN/inf, naming the row (`dim` values per row).
pub fn check_finite(file: &Path, key: &str, v: &[f32], dim: usize) -> Result<()> {
    if let Some(pos) = v.iter().position(|x| !x.is_finite()) {
        return Err(Error::NonFinite {
            file: file.to_path_buf(),
            key: key.into(),
            row: pos / dim.max(1),
            value: v[pos] as f64,
        });
    }
    Ok(())
}

/// Assigns `episode` and `step` from episode ends (`ends[i]` = row `i` is an episode's last).
pub fn number_episodes(ends: &[bool]) -> (Vec<u32>, Vec<u32>) {
    let mut ep = Vec::with_capacity(ends.len());
    let mut st = Vec::with_capacity(ends.len());
    let (mut e, mut s) = (0u32, 0u32);
    for &end in ends {
        ep.push(e);
        st.push(s);
        if end {
            e += 1;
            s = 0;
        } else {
            s += 1;
        }
    }
    (ep, st)
}
