//! Model imagination (DESIGN.md §8; research/anchors.md §1.4): rollouts from a fitted dynamics
//! ensemble, written as Parquet shards in the transition schema plus `horizon`.
//!
//! Reverse (ROMI/CARI): start from dataset states s′ drawn in proportion to their trajectory's
//! return weight, pick an action (uniform or the reverse CVAE), predict the previous state and
//! reward with one random elite per sample (a Gaussian sample, as ROMI), store (s, a, s′, r̂)
//! and continue backwards from s. A sample stops when the termination function fails on the
//! later state of a step (`done`, stored as the row's terminal). Forward (FOMI) is the same with
//! time running forwards. Start states come in chunks; chunk `k` uses the stream
//! (seed, "imagine", k) and chunks run in parallel in fixed waves, so the shards do not depend
//! on the thread count.
//!
//! The module holds the data methods, what a method does to D_env before a learner reads it:
//! model rollouts here and in [`cabi`] and [`bmil`], and DARA's reward relabelling in [`dara`].

use crate::data::Transitions;
use crate::envs::EnvName;
use crate::error::{Error, Result};
use crate::models::Ensemble;
use crate::models::cvae::Cvae;
use crate::models::fit::Direction;
use crate::rng::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub mod bmil;
pub mod cabi;
pub mod dara;

/// Rollout settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImagineConfig {
    /// Steps per rollout (paper: 5; CDG's CARI: Hopper 1, Walker2d 7).
    pub horizon: usize,
    /// Start states per chunk (ROMI: 1000).
    pub chunk: usize,
    /// Stop once D_model has this many rows (ROMI: 4e6).
    pub target_rows: usize,
    /// Draw start states ∝ trajectory-return weight (ROMI) instead of uniformly.
    pub weighted_starts: bool,
    /// Clip imagined velocities to the observation space (±10) as the env does; the health
    /// check still sees the unclipped prediction. Off by default: ROMI's and CDG's code do not
    /// clip. Absent from the stage config when off, so existing cells keep their cache key.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub clip_obs: bool,
    /// Drop a predicted step whose new state or reward lies outside the start rows' range
    /// (per state dimension over s and s′, and the reward's), widened on each side by this
    /// fraction of that range, and end its rollout there. A deviation for asking whether the
    /// rows that drift far from the data cost a method its score: ROMI's and CDG's code keep
    /// every finite row (`cari/utils/model_utils.py` `model_rollout`). Absent when unset, so
    /// existing cells keep their key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_range_margin: Option<f64>,
    /// Reverse rollouts continue one step past an unhealthy predicted earlier state and store
    /// it as a terminal row, as CDG does (`pipeline::config::MethodImagine::terminal_step`).
    /// Absent from the stage config when off (existing cells keep their key).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub terminal_step: bool,
    /// Reverse rollouts start from a sampled row's s instead of its s′ (CDG,
    /// `cari/utils/model_utils.py:15-17`). Absent from the stage config when off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub reverse_from_state: bool,
}

/// Clips the velocity part of each `obs_dim`-wide state in `x` from column `from` on (see
/// [`ImagineConfig::clip_obs`]).
pub(crate) fn clip_velocities(x: &mut [f32], obs_dim: usize, from: usize) {
    let c = crate::envs::VELOCITY_CLIP as f32;
    for s in x.chunks_mut(obs_dim) {
        s[from..].iter_mut().for_each(|v| *v = v.clamp(-c, c));
    }
}

/// What a set of rollouts did.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RolloutStats {
    /// Rows produced.
    pub rows: usize,
    /// Rollouts started.
    pub rollouts: usize,
    /// Rollouts stopped before the horizon by the termination function (or by
    /// [`ImagineConfig::data_range_margin`]).
    pub cut_short: usize,
    /// Predicted steps dropped for leaving the data's range ([`ImagineConfig::data_range_margin`]).
    #[serde(default)]
    pub out_of_range: usize,
    /// Reward range.
    pub reward_min: f32,
    /// Reward range.
    pub reward_max: f32,
    /// Smallest imagined state value.
    pub state_min: f32,
    /// Largest imagined state value.
    pub state_max: f32,
}

/// The box [`ImagineConfig::data_range_margin`] keeps imagined steps in: per state dimension
/// (over every s and s′ of the start rows) and for the reward, [min − m·w, max + m·w] with w
/// the range's width.
#[derive(Debug, Clone, PartialEq)]
pub struct DataBounds {
    /// Per state dimension: (lowest, highest) allowed.
    pub state: Vec<(f32, f32)>,
    /// The reward's (lowest, highest) allowed.
    pub reward: (f32, f32),
}

impl DataBounds {
    /// The bounds of `data`'s states and rewards widened by `margin` of each range.
    pub fn of(data: &Transitions, margin: f64) -> Self {
        let widen = |lo: f32, hi: f32| {
            let w = (f64::from(hi) - f64::from(lo)) * margin;
            ((f64::from(lo) - w) as f32, (f64::from(hi) + w) as f32)
        };
        let mut state = vec![(f32::INFINITY, f32::NEG_INFINITY); data.obs_dim];
        for i in 0..data.len() {
            for s in [data.obs(i), data.next_obs(i)] {
                for (b, &v) in state.iter_mut().zip(s) {
                    *b = (b.0.min(v), b.1.max(v));
                }
            }
        }
        let (rlo, rhi) =
            data.rewards.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &r| (a.min(r), b.max(r)));
        DataBounds { state: state.into_iter().map(|(lo, hi)| widen(lo, hi)).collect(), reward: widen(rlo, rhi) }
    }

    /// Whether a predicted reward and state lie inside.
    pub fn holds(&self, reward: f32, state: &[f32]) -> bool {
        let inside = |(lo, hi): (f32, f32), v: f32| lo <= v && v <= hi;
        inside(self.reward, reward) && self.state.iter().zip(state).all(|(&b, &v)| inside(b, v))
    }
}

/// Draws `n` indices ∝ `cdf` increments.
fn draw(cdf: &[f64], n: usize, rng: &mut Rng) -> Vec<usize> {
    (0..n).map(|_| rng.weighted(cdf)).collect()
}

/// The rollout policy.
pub enum ActionSource<'a> {
    /// Uniform in [−1, 1].
    Uniform,
    /// Samples from a fitted CVAE (z clipped to ±0.5).
    Cvae(&'a Cvae),
}

/// One chunk of rollouts.
#[allow(clippy::too_many_arguments)]
fn chunk(
    data: &Transitions,
    weights: &[f32],
    cdf: &[f64],
    model: &Ensemble,
    policy: &ActionSource,
    env: EnvName,
    dir: Direction,
    cfg: &ImagineConfig,
    bounds: Option<&DataBounds>,
    seed: u64,
    k: u64,
) -> (Transitions, RolloutStats) {
    let (obs_dim, act_dim) = (data.obs_dim, data.act_dim);
    let mut rng = Rng::stream(seed, "imagine", k);
    let starts = draw(cdf, cfg.chunk, &mut rng);
    let mut cur: Vec<f32> = Vec::with_capacity(starts.len() * obs_dim);
    for &i in &starts {
        cur.extend_from_slice(match dir {
            Direction::Reverse if !cfg.reverse_from_state => data.next_obs(i),
            _ => data.obs(i),
        });
    }
    let mut alive: Vec<usize> = (0..starts.len()).collect();
    let mut out = imagined_table(obs_dim, act_dim, data.dynamics.is_some());
    let mut st = RolloutStats::empty(starts.len());
    for h in 0..cfg.horizon {
        if alive.is_empty() {
            break;
        }
        let n = alive.len();
        let mut s = Vec::with_capacity(n * obs_dim);
        for &j in &alive {
            s.extend_from_slice(&cur[j * obs_dim..(j + 1) * obs_dim]);
        }
        let acts: Vec<f32> = match policy {
            ActionSource::Uniform => (0..n * act_dim).map(|_| rng.range(-1.0, 1.0) as f32).collect(),
            ActionSource::Cvae(c) => c.sample(&s, &mut rng),
        };
        let mut x = Vec::with_capacity(n * model.inp);
        for (r, &j) in alive.iter().enumerate() {
            x.extend_from_slice(&s[r * obs_dim..(r + 1) * obs_dim]);
            x.extend_from_slice(&acts[r * act_dim..(r + 1) * act_dim]);
            // A history-context model reads the real transitions before the rollout's start row.
            if model.cfg.history_width > 0 {
                crate::models::fit::history(data, starts[j], &mut x);
            }
        }
        // One random elite per sample: predict with every elite, pick per row.
        let pick: Vec<usize> = (0..n).map(|_| rng.below(model.elites.len() as u64) as usize).collect();
        let preds: Vec<(Vec<f32>, Vec<f32>)> = model.elites.iter().map(|&m| model.predict_member(m, &x)).collect();
        let d = model.out;
        let mut next_alive = Vec::with_capacity(n);
        for (r, &j) in alive.iter().enumerate() {
            let (mu, lv) = (&preds[pick[r]].0, &preds[pick[r]].1);
            let sample: Vec<f32> =
                (0..d).map(|q| mu[r * d + q] + (0.5 * lv[r * d + q]).exp() * rng.normal() as f32).collect();
            let here = &s[r * obs_dim..(r + 1) * obs_dim];
            let other: Vec<f32> = (0..obs_dim).map(|q| here[q] + sample[1 + q]).collect();
            let later = match dir {
                Direction::Reverse => here,
                Direction::Forward => other.as_slice(),
            };
            let done = !env.obs_is_healthy(later);
            let rew = sample[0];
            if !(rew.is_finite() && other.iter().all(|v| v.is_finite())) {
                st.cut_short += 1;
                continue;
            }
            if bounds.is_some_and(|b| !b.holds(rew, &other)) {
                st.out_of_range += 1;
                st.cut_short += 1;
                continue;
            }
            // The health checks above and below read the raw prediction (the env checks the
            // unclipped state); what is stored and continued from is the observation.
            let healthy_other = env.obs_is_healthy(&other);
            let mut other = other;
            if cfg.clip_obs {
                clip_velocities(&mut other, obs_dim, env.velocity_start());
            }
            let (o, nx) = match dir {
                Direction::Reverse => (other.as_slice(), here),
                Direction::Forward => (here, other.as_slice()),
            };
            let row = ImaginedRow {
                terminal: done,
                episode: (k as usize * cfg.chunk + j) as u32,
                step: h,
                domain: data.domain[starts[j]],
                weight: weights[starts[j]],
                dynamics: data.dynamics.as_ref().map(|d| d[starts[j]]),
            };
            push_imagined(&mut out, o, nx, &acts[r * act_dim..(r + 1) * act_dim], rew, row);
            st.see(rew, &other);
            // Continue from the new state unless the step ended the rollout. A reverse step's
            // own row is terminal only when its later state is unhealthy, so under
            // `terminal_step` the step after an unhealthy earlier state stores that terminal
            // row (done = true above) and then stops.
            let continues = match dir {
                Direction::Reverse => healthy_other || cfg.terminal_step,
                Direction::Forward => !done,
            };
            if continues && !done {
                cur[j * obs_dim..(j + 1) * obs_dim].copy_from_slice(&other);
                next_alive.push(j);
            } else if h + 1 < cfg.horizon {
                st.cut_short += 1;
            }
        }
        alive = next_alive;
    }
    let out = finish_chunk(out, data);
    st.rows = out.len();
    (out, st)
}

/// Rows of one rollout together, in horizon order (easier to read; same content). Imagined
/// rows carry NaN `qpos`/`qvel` when the real data has those columns: the simulator state of
/// an imagined row is unknown, and one schema across shards keeps hive scans simple.
pub(crate) fn finish_chunk(out: Transitions, data: &Transitions) -> Transitions {
    let mut order: Vec<usize> = (0..out.len()).collect();
    order.sort_by_key(|&i| (out.episode[i], out.step[i]));
    let mut out = out.select(&order);
    if let Some(q) = &data.qpos {
        out.qpos = Some(crate::data::StateMatrix { dim: q.dim, data: vec![f64::NAN; out.len() * q.dim] });
    }
    if let Some(q) = &data.qvel {
        out.qvel = Some(crate::data::StateMatrix { dim: q.dim, data: vec![f64::NAN; out.len() * q.dim] });
    }
    out
}

impl RolloutStats {
    /// Empty statistics (ranges at ±∞) for `rollouts` starts.
    pub fn empty(rollouts: usize) -> Self {
        RolloutStats {
            rollouts,
            reward_min: f32::INFINITY,
            reward_max: f32::NEG_INFINITY,
            state_min: f32::INFINITY,
            state_max: f32::NEG_INFINITY,
            ..Default::default()
        }
    }

    /// Widens the ranges by one row.
    pub fn see(&mut self, reward: f32, state: &[f32]) {
        self.reward_min = self.reward_min.min(reward);
        self.reward_max = self.reward_max.max(reward);
        for v in state {
            self.state_min = self.state_min.min(*v);
            self.state_max = self.state_max.max(*v);
        }
    }

    fn absorb(&mut self, s: &RolloutStats) {
        self.rollouts += s.rollouts;
        self.cut_short += s.cut_short;
        self.out_of_range += s.out_of_range;
        self.reward_min = self.reward_min.min(s.reward_min);
        self.reward_max = self.reward_max.max(s.reward_max);
        self.state_min = self.state_min.min(s.state_min);
        self.state_max = self.state_max.max(s.state_max);
    }
}

/// Runs chunks `0, 1, …` in parallel waves of fixed size until `target_rows` rows exist (the
/// last chunk is trimmed): the output depends on the seed only, never on the thread count.
pub(crate) fn run_waves(
    obs_dim: usize,
    act_dim: usize,
    target_rows: usize,
    chunk: impl Fn(u64) -> (Transitions, RolloutStats) + Sync,
) -> Result<(Transitions, RolloutStats)> {
    const WAVE: u64 = 8;
    let mut out = imagined_table(obs_dim, act_dim, false);
    let mut total = RolloutStats::empty(0);
    let mut next = 0u64;
    let pb = crate::progress::bar(target_rows as u64, "imagine");
    while out.len() < target_rows {
        let parts: Vec<(Transitions, RolloutStats)> = (next..next + WAVE).into_par_iter().map(&chunk).collect();
        next += WAVE;
        let mut produced = 0;
        for (t, s) in parts {
            if out.len() >= target_rows {
                break;
            }
            produced += t.len();
            let t = if out.len() + t.len() > target_rows {
                t.select(&(0..target_rows - out.len()).collect::<Vec<_>>())
            } else {
                t
            };
            out.append_keep_ids(&t)?;
            total.absorb(&s);
        }
        if produced == 0 {
            return Err(Error::Invalid("imagine: a whole wave of rollouts produced no rows (model diverged?)".into()));
        }
        pb.set_position(out.len() as u64);
    }
    pb.finish_and_clear();
    total.rows = out.len();
    Ok((out, total))
}

/// What an imagined row carries besides its (s, a, r, s′): whether the model step ended in a
/// terminal state, its rollout (`episode`), model step `step` (0-based; stored as `horizon` =
/// step + 1, real rows being 0), its start state's domain and its sampling weight.
pub(crate) struct ImaginedRow {
    pub terminal: bool,
    pub episode: u32,
    pub step: usize,
    pub domain: crate::data::Domain,
    pub weight: f32,
    /// The start row's dynamics id (multi-source mixes only).
    pub dynamics: Option<u16>,
}

/// An empty table of imagined rows (`horizon` and `weight` columns present, and `dynamics`
/// when the start rows have one), the one shape every imagination writes through
/// [`push_imagined`].
/// An aggregate of parts passes `false`: appending the first part onto an empty table brings
/// its optional columns.
pub(crate) fn imagined_table(obs_dim: usize, act_dim: usize, with_dynamics: bool) -> Transitions {
    let dynamics = with_dynamics.then(Vec::new);
    Transitions { obs_dim, act_dim, horizon: Some(vec![]), weight: Some(vec![]), dynamics, ..Default::default() }
}

/// Appends one imagined transition to `out` (which has `horizon` and `weight` columns), the
/// one place ROMI/CARI/FOMI and CABI write a row so their tables cannot drift apart.
pub(crate) fn push_imagined(
    out: &mut Transitions,
    obs: &[f32],
    next: &[f32],
    act: &[f32],
    reward: f32,
    row: ImaginedRow,
) {
    out.observations.extend_from_slice(obs);
    out.next_observations.extend_from_slice(next);
    out.actions.extend_from_slice(act);
    out.rewards.push(reward);
    out.terminals.push(row.terminal);
    out.timeouts.push(false);
    out.episode.push(row.episode);
    out.step.push(row.step as u32);
    out.domain.push(row.domain);
    if let Some(d) = out.dynamics.as_mut() {
        d.push(row.dynamics.expect("a start row of a multi-source mix has a dynamics id"));
    }
    out.horizon.as_mut().expect("imagined tables have a horizon column").push((row.step + 1) as u8);
    out.weight.as_mut().expect("imagined tables have a weight column").push(row.weight);
}

/// Runs rollouts until `cfg.target_rows` rows exist (the last chunk is trimmed to fit).
pub fn imagine(
    data: &Transitions,
    model: &Ensemble,
    policy: &ActionSource,
    env: EnvName,
    dir: Direction,
    cfg: &ImagineConfig,
    seed: u64,
) -> Result<(Transitions, RolloutStats)> {
    if data.obs_dim + data.act_dim + model.cfg.history_width != model.inp {
        return Err(Error::Invalid(format!(
            "imagine: model input width {} does not match the data's obs+act width {} (+ history {})",
            model.inp,
            data.obs_dim + data.act_dim,
            model.cfg.history_width
        )));
    }
    if data.obs_dim != env.obs_dim() || data.act_dim != env.act_dim() {
        return Err(Error::Invalid(format!(
            "imagine: the data has obs/act widths {}/{}, but {} has {}/{}",
            data.obs_dim,
            data.act_dim,
            env.as_str(),
            env.obs_dim(),
            env.act_dim()
        )));
    }
    if cfg.reverse_from_state && model.cfg.history_width > 0 {
        // The history window is read before the start row, which is one transition later when
        // rollouts start from s: not defined for it yet.
        return Err(Error::Invalid(
            "imagine: reverse rollouts from s (imagine.reverse_start = \"state\") are not supported with a history-context model".into(),
        ));
    }
    if cfg.horizon == 0 || cfg.chunk == 0 || cfg.target_rows == 0 || cfg.horizon > 255 {
        return Err(Error::Invalid("imagine: horizon (1..=255), chunk and target_rows must be > 0".into()));
    }
    let weights = data.return_weights();
    let mut cdf = Vec::with_capacity(data.len());
    let mut acc = 0.0f64;
    for (i, w) in weights.iter().enumerate() {
        // Terminal rows' s′ is not a valid reverse start (it may be another episode's state).
        let ok = !(dir == Direction::Reverse && !cfg.reverse_from_state && data.terminals[i]);
        acc += if !ok {
            0.0
        } else if cfg.weighted_starts {
            *w as f64
        } else {
            1.0
        };
        cdf.push(acc);
    }
    if acc <= 0.0 {
        return Err(Error::Invalid("imagine: no start state has positive weight".into()));
    }
    let bounds = match cfg.data_range_margin {
        Some(m) if !(m.is_finite() && m >= 0.0) => {
            return Err(Error::Invalid(format!(
                "imagine: data_range_margin must be a finite number ≥ 0 (a fraction of each range), got {m}"
            )));
        }
        Some(m) => Some(DataBounds::of(data, m)),
        None => None,
    };
    run_waves(data.obs_dim, data.act_dim, cfg.target_rows, |k| {
        chunk(data, &weights, &cdf, model, policy, env, dir, cfg, bounds.as_ref(), seed, k)
    })
}
