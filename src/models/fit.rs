//! Fitting dynamics models on a transition table: the training pairs of each direction and
//! the `fit-model` stage's work.
//!
//! - reverse (ROMI/CARI): input `[s′, a]` → target `[r, s − s′]`
//! - forward (FOMI/CABI): input `[s, a]` → target `[r, s′ − s]`
//!
//! Terminal rows are left out by default, as CDG does for the dynamics model
//! (`done_frame=False`): in D4RL v0 files their successor is the next episode's first state.

use super::ensemble::{Context, Ensemble, EnsembleConfig, Recipe, TrainReport};
use crate::data::Transitions;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// Which way the model predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    /// `[s, a] → [r, s′ − s]`.
    Forward,
    /// `[s′, a] → [r, s − s′]`.
    Reverse,
}

impl Direction {
    /// Lower-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Direction::Forward => "forward",
            Direction::Reverse => "reverse",
        }
    }

    /// The direction a saved ensemble was fitted in, from its metadata (`fit-model` writes
    /// it): what says how to read its outputs, so a file without it is refused, not guessed.
    pub fn of_saved(meta: &std::collections::BTreeMap<String, String>, path: &std::path::Path) -> Result<Direction> {
        match meta.get("direction").map(String::as_str) {
            Some("reverse") => Ok(Direction::Reverse),
            Some("forward") => Ok(Direction::Forward),
            other => Err(Error::Invalid(format!(
                "{}: metadata `direction` is {other:?}, expected \"forward\" or \"reverse\" (a `cari fit-model` output)",
                path.display()
            ))),
        }
    }
}

/// Everything `fit-model` depends on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Prediction direction.
    pub direction: Direction,
    /// Context head (CARI: linear; only for reverse models).
    pub context: Context,
    /// Leave terminal rows out of the training pairs.
    #[serde(default = "yes")]
    pub exclude_terminals: bool,
    /// Ensemble size.
    #[serde(default = "seven")]
    pub members: usize,
    /// Elites.
    #[serde(default = "five")]
    pub elites: usize,
    /// Epoch cap (early stopping usually ends training first).
    pub max_epochs: usize,
    /// Cap on training rows (a random subset is used above it; 0 = all).
    #[serde(default)]
    pub max_rows: usize,
    /// Hidden width of every layer (None = the network's default, 200).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hidden: Option<usize>,
    /// The GPU adapter it fits on (`<name> via <backend>, <driver>`), `None` on the CPU (and
    /// then not in the stage's key).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<String>,
    /// The training recipe ([`Recipe`]); MOPO's is left out of the key, so every fit keyed
    /// before the field existed keeps its key.
    #[serde(default, skip_serializing_if = "Recipe::is_mopo")]
    pub recipe: Recipe,
    /// `max_epochs` exactly, no early stopping (left out of the key when false).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub fixed_epochs: bool,
}

fn yes() -> bool {
    true
}
/// Ensemble members unless configured (MOPO, ROMI, CABI: 7).
pub const MEMBERS: usize = 7;
/// Elites unless configured (MOPO, ROMI, CABI: 5).
pub const ELITES: usize = 5;

fn seven() -> usize {
    MEMBERS
}
fn five() -> usize {
    ELITES
}

impl ModelConfig {
    /// The ensemble hyperparameters for this config (ROMI's or CARI's network).
    pub fn ensemble(&self) -> EnsembleConfig {
        let base = match self.context {
            Context::Linear => EnsembleConfig::cari(),
            // CARI's trunk, with the context read from the history window instead.
            Context::History => EnsembleConfig { context: Context::History, ..EnsembleConfig::cari() },
            Context::None => EnsembleConfig::default(),
        };
        let hidden = match self.hidden {
            Some(w) => vec![w; base.hidden.len()],
            None => base.hidden.clone(),
        };
        EnsembleConfig {
            members: self.members,
            elites: self.elites,
            max_epochs: self.max_epochs,
            hidden,
            recipe: self.recipe,
            fixed_epochs: self.fixed_epochs,
            ..base
        }
    }
    /// Short name, e.g. `reverse-linear`, used for stage directories.
    pub fn label(&self) -> String {
        let c = match self.context {
            Context::None => "plain",
            Context::Linear => "context",
            Context::History => "history",
        };
        let mut s = match self.hidden {
            Some(w) if w != 200 => format!("{}-{c}-w{w}", self.direction.as_str()),
            _ => format!("{}-{c}", self.direction.as_str()),
        };
        // Another ensemble size is another fit: its own dir, so cells that differ only there
        // do not refit each other's model in turn.
        if (self.members, self.elites) != (MEMBERS, ELITES) {
            s.push_str(&format!("-m{}e{}", self.members, self.elites));
        }
        if self.recipe == Recipe::Offlinerl {
            s.push_str("-offlinerl");
        }
        if self.fixed_epochs {
            s.push_str(&format!("-epochs{}", self.max_epochs));
        }
        s
    }
}

/// Transitions a history-context model reads before each sample.
pub const HISTORY: usize = 3;

/// Width of the history window for obs/act widths.
pub fn history_width(obs_dim: usize, act_dim: usize) -> usize {
    HISTORY * (obs_dim + act_dim)
}

/// Appends the window before row `i`: for j = 1..=HISTORY, row i − j of the same episode as
/// [s′ − s, a] (what the dynamics did there), zeros where the episode has no such row.
pub fn history(t: &Transitions, i: usize, out: &mut Vec<f32>) {
    let (obs_dim, act_dim) = (t.obs_dim, t.act_dim);
    for j in 1..=HISTORY {
        match i.checked_sub(j).filter(|&k| t.episode[k] == t.episode[i]) {
            Some(k) => {
                out.extend(t.next_obs(k).iter().zip(t.obs(k)).map(|(b, a)| b - a));
                out.extend_from_slice(t.action(k));
            }
            None => out.extend(std::iter::repeat_n(0.0, obs_dim + act_dim)),
        }
    }
}

/// Training pairs `(x, y)` for a direction, from the rows kept (`keep`); with `with_history`,
/// each input row ends with its history window.
pub fn pairs(t: &Transitions, dir: Direction, rows: &[usize], with_history: bool) -> (Vec<f32>, Vec<f32>) {
    let (obs_dim, act_dim) = (t.obs_dim, t.act_dim);
    let mut x = Vec::with_capacity(rows.len() * (obs_dim + act_dim));
    let mut y = Vec::with_capacity(rows.len() * (obs_dim + 1));
    for &i in rows {
        let (s, s2, a) = (t.obs(i), t.next_obs(i), t.action(i));
        let (from, to) = match dir {
            Direction::Forward => (s, s2),
            Direction::Reverse => (s2, s),
        };
        x.extend_from_slice(from);
        x.extend_from_slice(a);
        if with_history {
            history(t, i, &mut x);
        }
        y.push(t.rewards[i]);
        y.extend(to.iter().zip(from).map(|(b, a)| b - a));
    }
    (x, y)
}

/// Rows used for training.
pub fn training_rows(t: &Transitions, cfg: &ModelConfig, seed: u64) -> Vec<usize> {
    let mut rows: Vec<usize> = (0..t.len()).filter(|&i| !(cfg.exclude_terminals && t.terminals[i])).collect();
    if cfg.max_rows > 0 && rows.len() > cfg.max_rows {
        super::ensemble::shuffle(&mut rows, &mut crate::rng::Rng::stream(seed, "fit-subset", 0));
        rows.truncate(cfg.max_rows);
        rows.sort_unstable();
    }
    rows
}

/// Fits a model on `t`.
pub fn fit(
    t: &Transitions,
    cfg: &ModelConfig,
    seed: u64,
    ckpt: Option<&super::Checkpointing>,
    on_epoch: impl FnMut(&super::ensemble::EpochLog),
) -> Result<(Ensemble, TrainReport)> {
    fit_on(None, t, cfg, seed, ckpt, on_epoch)
}

/// [`fit`] with the ensemble's steps on `device` ([`Ensemble::train_on`]).
pub fn fit_on(
    device: Option<super::FitDevice>,
    t: &Transitions,
    cfg: &ModelConfig,
    seed: u64,
    ckpt: Option<&super::Checkpointing>,
    mut on_epoch: impl FnMut(&super::ensemble::EpochLog),
) -> Result<(Ensemble, TrainReport)> {
    if cfg.context != Context::None && cfg.direction == Direction::Forward {
        return Err(Error::Invalid("model: a context head is defined for reverse models only (CARI)".into()));
    }
    let rows = training_rows(t, cfg, seed);
    if rows.len() < 10 {
        return Err(Error::Invalid(format!("model: only {} usable rows (need ≥ 10)", rows.len())));
    }
    let hist = cfg.context == Context::History;
    let (x, y) = pairs(t, cfg.direction, &rows, hist);
    let mut ec = cfg.ensemble();
    ec.history_width = if hist { history_width(t.obs_dim, t.act_dim) } else { 0 };
    let inp = t.obs_dim + t.act_dim + ec.history_width;
    let mut e = Ensemble::new(ec, inp, t.obs_dim + 1, seed)?;
    let rep = e.train_on(device, &x, &y, seed, ckpt, &mut on_epoch)?;
    Ok((e, rep))
}
