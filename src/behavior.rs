//! Behaviour-policy training (DESIGN.md §7, issue 5): SAC in one env and dynamics, in pieces.
//!
//! A run lives in `data/behavior/<env>-<dynamics>/`:
//! - `behavior.json`: the run's config, the exact command, and one entry per checkpoint
//!   (step, evaluated return) — the committed index the dataset generator reads;
//! - `curve.csv`: the learning curve (evaluation and training statistics per checkpoint);
//! - `checkpoints/step-NNNNNNN.safetensors`: the actor at every checkpoint (small; medium-replay
//!   is regenerated from the ones up to the medium point);
//! - `state/resume.safetensors` (not committed): networks, optimiser moments, the replay
//!   buffer in its ring order, every random stream and the simulators' full integration
//!   state, so `train` resumes bit-for-bit where it stopped.
//!
//! Levels (D4RL's rule, Fu et al. 2020 §5): *expert* = the final checkpoint; *medium* = the
//! checkpoint whose evaluated return is closest to ⅓ of the expert's.

use crate::agents::sac::{Actor, Replay, Sac, SacConfig, SacLog, SacPolicy};
use crate::data::{Domain, Transitions};
use crate::envs::eval::{Policy, evaluate};
use crate::envs::{Dynamics, EnvModel, EnvName, LocoEnv};
use crate::error::{Error, IoContext, Result};
use crate::nn::safetensors;
use crate::rng::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Index format version (bump when the layout changes).
pub const FORMAT_VERSION: u32 = 1;

/// What a run is: fixed at its start (a resumed run must match, except `steps`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Robot.
    pub env: EnvName,
    /// Dynamics the policy trains in.
    pub dynamics: Dynamics,
    /// Seed of every stream.
    pub seed: u64,
    /// Envs stepped together (each env step is followed by `updates_per_step` updates).
    pub envs: usize,
    /// Env steps between checkpoints (a multiple of `envs`).
    pub checkpoint_every: u64,
    /// Deterministic-policy episodes evaluated at each checkpoint.
    pub eval_episodes: usize,
    /// SAC hyperparameters.
    pub sac: SacConfig,
    /// Run dir whose final networks this run starts from (fine-tuning), if any.
    pub init_from: Option<PathBuf>,
    /// The GPU adapter SAC updates and acts on (`--device gpu`; `nn::device::gpu_identity`),
    /// none on the CPU. Part of what a run is: a resumed run opens the same adapter.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<String>,
}

/// One checkpoint in the index.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    /// Env steps when it was taken.
    pub step: u64,
    /// Actor file, relative to the run dir.
    pub file: String,
    /// Mean evaluated return (deterministic policy, `eval_episodes` episodes).
    pub eval_return_mean: f64,
    /// Its standard deviation.
    pub eval_return_std: f64,
    /// D4RL normalized score of the mean.
    pub normalized_score: f64,
    /// Mean return of the last 10 training episodes (stochastic policy).
    pub train_return_recent: f64,
    /// Statistics of the last update.
    pub last_update: SacLog,
    /// Gradient steps per second over the interval.
    pub updates_per_s: f64,
    /// Wall seconds since the run started (summed over pieces).
    pub wall_s: f64,
    /// Mean episode length of the same evaluation: tells a policy that balances in place until
    /// the time limit from one that moves (see [`Index::medium`]). Absent in runs recorded before
    /// it; `cari behavior eval --checkpoint-lengths` fills it in.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval_length_mean: Option<f64>,
}

impl Checkpoint {
    /// Up for most of the episode with under a quarter of the return from moving (the rest is
    /// the alive bonus of 1 per step): a policy that mostly balances in place. `false` where the
    /// length was not recorded.
    pub fn stands_still(&self) -> bool {
        self.eval_length_mean.is_some_and(|l| stands_still(self.eval_return_mean, l))
    }
}

/// Share of the return a locomotion policy must earn by moving. Measured (100 episodes): the
/// moving level policies earn 66–70 % (hopper ×2 medium, walker media, every expert 67–76 %), a
/// hop-and-fall checkpoint 44 % (hopper 60k), while the balancing ones earn 0.6 % (hopper 40k,
/// 1000 steps) to 13 % (48k, 1000 steps, shuffling forward).
pub const MIN_MOVING_SHARE: f64 = 0.25;

/// See [`Checkpoint::stands_still`]. Only policies that stay up for most of the episode count:
/// early ones that fall within a few dozen steps earn little by moving too, but do not balance.
pub fn stands_still(return_mean: f64, length_mean: f64) -> bool {
    length_mean >= 0.5 * crate::envs::MAX_STEPS as f64
        && return_mean > 0.0
        && (return_mean - length_mean) / return_mean < MIN_MOVING_SHARE
}

/// The evaluation every checkpoint gets (the same seed at every checkpoint: common random
/// numbers along the curve).
fn checkpoint_eval(model: &EnvModel, pol: &SacPolicy, cfg: &RunConfig) -> Result<crate::envs::eval::EvalResult> {
    evaluate(model, pol, cfg.eval_episodes, cfg.seed ^ 0x5AC_E7A1)
}

/// Evaluates the checkpoints of a run that have no recorded episode length (runs trained
/// before it was recorded) with the training-time evaluation, checks that it reproduces the
/// recorded return, and records the length in `behavior.json`. Returns how many were filled.
pub fn backfill_lengths(dir: &Path) -> Result<usize> {
    let mut ix = Index::load(dir)?;
    let model = EnvModel::new(ix.config.env, &ix.config.dynamics)?;
    let mut n = 0;
    let pb = crate::progress::bar(ix.checkpoints.len() as u64, "checkpoint lengths");
    for i in 0..ix.checkpoints.len() {
        pb.inc(1);
        if ix.checkpoints[i].eval_length_mean.is_some() {
            continue;
        }
        let pol = load_policy(dir, &ix.checkpoints[i], false)?;
        let ev = checkpoint_eval(&model, &pol, &ix.config)?;
        let ck = &mut ix.checkpoints[i];
        if (ev.return_mean - ck.eval_return_mean).abs() > 1e-6 * ck.eval_return_mean.abs().max(1.0) {
            return Err(Error::Invalid(format!(
                "{}: checkpoint {} evaluates to {:.6}, but behavior.json records {:.6}: not the policy that was evaluated",
                dir.display(),
                ck.step,
                ev.return_mean,
                ck.eval_return_mean
            )));
        }
        ck.eval_length_mean = Some(ev.length_mean());
        n += 1;
    }
    pb.finish_and_clear();
    write_index(dir, &ix)?;
    Ok(n)
}

/// `behavior.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Index {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// The run's config.
    pub config: RunConfig,
    /// Dynamics label (the dir name's suffix).
    pub dynamics_label: String,
    /// Target length of the run (env steps); may grow between pieces.
    pub steps: u64,
    /// The commands that ran the pieces, in order.
    pub commands: Vec<String>,
    /// Checkpoints in step order.
    pub checkpoints: Vec<Checkpoint>,
    /// The actor the run started with (step 0; a fine-tuned run's starting policy).
    #[serde(default)]
    pub initial_actor: Option<String>,
}

/// What produced one interval of a medium-replay dataset.
#[derive(Debug, Clone, Copy)]
pub enum ReplayPart<'a> {
    /// Uniform actions (SAC's start-up steps).
    Random,
    /// The run's starting actor (fine-tuned runs with no random start-up).
    Initial(&'a str),
    /// A checkpoint's policy.
    Checkpoint(&'a Checkpoint),
}

impl Index {
    /// Reads `<dir>/behavior.json`.
    pub fn load(dir: &Path) -> Result<Index> {
        let p = dir.join("behavior.json");
        let s = std::fs::read_to_string(&p).at(&p)?;
        let ix: Index = serde_json::from_str(&s).map_err(|e| Error::Invalid(format!("{}: {e}", p.display())))?;
        if ix.format_version != FORMAT_VERSION {
            return Err(Error::Invalid(format!(
                "{}: format_version {} (this cari reads {FORMAT_VERSION})",
                p.display(),
                ix.format_version
            )));
        }
        Ok(ix)
    }

    /// The expert: the final checkpoint.
    pub fn expert(&self) -> Option<&Checkpoint> {
        self.checkpoints.last()
    }

    /// The medium policy: the checkpoint whose evaluated return is closest to ⅓ of the
    /// expert's (the earliest on ties), among those that do not stand still.
    pub fn medium(&self) -> Option<&Checkpoint> {
        let goal = self.expert()?.eval_return_mean / 3.0;
        // A policy that balances in place for 1000 steps scores ≈ 1000, ⅓ of a Hopper expert,
        // without being a locomotion policy: D4RL's medium policies move, so skip those.
        let closest = |moving: bool| {
            self.checkpoints
                .iter()
                .filter(|c| !moving || !c.stands_still())
                .min_by(|a, b| (a.eval_return_mean - goal).abs().total_cmp(&(b.eval_return_mean - goal).abs()))
        };
        // A run where every checkpoint balances (too short to hop) still has a medium point;
        // `behavior eval` flags it.
        closest(true).or_else(|| closest(false))
    }

    /// What a medium-replay dataset is regenerated from, one part per checkpoint interval up to
    /// the medium point: the first interval's policy (uniform start-up actions, or the starting
    /// actor of a run without them), then every checkpoint before medium.
    pub fn replay_policies(&self) -> Vec<ReplayPart<'_>> {
        let Some(m) = self.medium() else { return vec![] };
        self.replay_policies_until(m.step)
    }

    /// [`Index::replay_policies`] for a replay that ends at `end` (a calibrated end point)
    /// rather than at the medium point: the first interval's policy, then every checkpoint
    /// before `end`.
    pub fn replay_policies_until(&self, end: u64) -> Vec<ReplayPart<'_>> {
        let first = match (&self.initial_actor, self.config.sac.start_steps) {
            (Some(f), 0) => ReplayPart::Initial(f),
            _ => ReplayPart::Random,
        };
        let mut v = vec![first];
        v.extend(self.checkpoints.iter().filter(|c| c.step < end).map(ReplayPart::Checkpoint));
        v
    }

    /// The checkpoint at `step` (a calibrated choice names one).
    pub fn checkpoint_at(&self, step: u64, dir: &Path) -> Result<&Checkpoint> {
        self.checkpoints.iter().find(|c| c.step == step).ok_or_else(|| {
            Error::Invalid(format!(
                "{}: a calibrated level names step {step}, which the run has no checkpoint at (rerun `cari behavior calibrate`)",
                dir.display()
            ))
        })
    }
}

/// The run dir for an env and dynamics under `root` (`data/behavior`).
pub fn run_dir(root: &Path, env: EnvName, dynamics: &Dynamics) -> PathBuf {
    root.join(format!("{}-{}", env.as_str(), dynamics.label()))
}

/// Loads a checkpoint's actor as a policy.
pub fn load_policy(dir: &Path, ck: &Checkpoint, stochastic: bool) -> Result<SacPolicy> {
    load_actor(dir, &ck.file, &format!("sac@{}", ck.step), stochastic)
}

/// Loads an actor file (relative to the run dir) as a policy.
pub fn load_actor(dir: &Path, file: &str, label: &str, stochastic: bool) -> Result<SacPolicy> {
    let p = dir.join(file);
    let (t, meta) = safetensors::load(&p)?;
    let bad = |m: String| Error::Invalid(format!("{}: {m}", p.display()));
    if meta.get("format").map(String::as_str) != Some("cari-sac-actor") {
        return Err(bad("not a cari SAC actor checkpoint".into()));
    }
    let num = |k: &str| meta.get(k).and_then(|v| v.parse::<usize>().ok()).ok_or_else(|| bad(format!("metadata `{k}`")));
    let (obs_dim, act_dim, h) = (num("state_dim")?, num("act_dim")?, num("hidden")?);
    let mut actor = Actor::new(obs_dim, act_dim, h, &mut Rng::new(0));
    actor.net.take("actor", &t).map_err(bad)?;
    Ok(SacPolicy { actor, stochastic, label: label.to_string() })
}

fn save_actor(path: &Path, actor: &Actor, obs_dim: usize, hidden: usize, step: u64) -> Result<()> {
    let mut t = BTreeMap::new();
    actor.net.put("actor", &mut t);
    let meta: BTreeMap<String, String> = [
        ("format", "cari-sac-actor".to_string()),
        ("format_version", "1".into()),
        ("state_dim", obs_dim.to_string()),
        ("act_dim", actor.act_dim.to_string()),
        ("hidden", hidden.to_string()),
        ("step", step.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    safetensors::save(path, &t, &meta)
}

/// Everything that changes while training.
struct Live {
    sac: Sac,
    replay: Replay,
    envs: Vec<LocoEnv>,
    obs: Vec<Vec<f64>>,
    ep_ret: Vec<f64>,
    recent: Vec<f64>,
    act_rng: Rng,
    upd_rng: Rng,
    step: u64,
    wall_s: f64,
    last: SacLog,
}

fn rng_json(r: &Rng) -> serde_json::Value {
    serde_json::json!(r.state().iter().map(|x| x.to_string()).collect::<Vec<_>>())
}

fn rng_from(v: &serde_json::Value) -> Option<Rng> {
    let a: Vec<u64> = v.as_array()?.iter().filter_map(|x| x.as_str()?.parse().ok()).collect();
    Some(Rng::from_state(a.try_into().ok()?))
}

impl Live {
    fn fresh(cfg: &RunConfig, model: &EnvModel) -> Result<Live> {
        let (obs_dim, act_dim) = (cfg.env.obs_dim(), cfg.env.act_dim());
        let mut sac = Sac::new(cfg.sac.clone(), obs_dim, act_dim, cfg.seed);
        if let Some(planned) = &cfg.device {
            #[cfg(feature = "gpu")]
            sac.use_gpu(crate::nn::device::open_planned_gpu(planned, "sac")?)?;
            #[cfg(not(feature = "gpu"))]
            match crate::nn::device::open_planned_gpu(planned, "sac")? {}
        }
        if let Some(src) = &cfg.init_from {
            let p = src.join("state/resume.safetensors");
            let (t, _) = safetensors::load(&p)?;
            sac.take(&t, false).map_err(|m| Error::Invalid(format!("{}: {m}", p.display())))?;
        }
        let envs: Vec<LocoEnv> = (0..cfg.envs)
            .map(|k| {
                let mut e = LocoEnv::new(model, Rng::stream(cfg.seed, "sac-env", k as u64));
                e.reset();
                e
            })
            .collect();
        let obs = envs.iter().map(|e| e.obs()).collect();
        Ok(Live {
            sac,
            replay: Replay::new(obs_dim, act_dim, cfg.sac.buffer),
            envs,
            obs,
            ep_ret: vec![0.0; cfg.envs],
            recent: vec![],
            act_rng: Rng::stream(cfg.seed, "sac-act", 0),
            upd_rng: Rng::stream(cfg.seed, "sac-update", 0),
            step: 0,
            wall_s: 0.0,
            last: SacLog::default(),
        })
    }

    fn save(&self, path: &Path, index: &Index) -> Result<()> {
        let mut t = BTreeMap::new();
        let mut meta = BTreeMap::new();
        self.sac.put(&mut t);
        self.replay.put(&mut t, &mut meta);
        let envs: Vec<serde_json::Value> = self
            .envs
            .iter()
            .zip(&self.obs)
            .zip(&self.ep_ret)
            .map(|((e, o), r)| serde_json::json!({"state": e.save_state(), "rng": rng_json(&e.rng), "obs": o, "ep_ret": r}))
            .collect();
        let live = serde_json::json!({
            "step": self.step, "wall_s": self.wall_s, "recent": self.recent, "envs": envs,
            "act_rng": rng_json(&self.act_rng), "upd_rng": rng_json(&self.upd_rng), "last": self.last,
        });
        meta.insert("format".into(), "cari-sac-resume".into());
        meta.insert("live".into(), live.to_string());
        meta.insert("index".into(), serde_json::to_string(index).expect("json"));
        safetensors::save(path, &t, &meta)
    }

    fn load(path: &Path, cfg: &RunConfig, model: &EnvModel) -> Result<(Live, Index)> {
        let (t, meta) = safetensors::load(path)?;
        let bad = |m: &str| Error::Invalid(format!("{}: {m}", path.display()));
        if meta.get("format").map(String::as_str) != Some("cari-sac-resume") {
            return Err(bad("not a cari SAC resume state"));
        }
        let index: Index = serde_json::from_str(meta.get("index").ok_or_else(|| bad("no index"))?)
            .map_err(|e| bad(&format!("index: {e}")))?;
        let mut saved = index.config.clone();
        saved.sac.buffer = cfg.sac.buffer;
        if saved != *cfg {
            return Err(bad(&format!(
                "was started with a different config ({}); use another --out or delete the run dir",
                serde_json::to_string(&index.config).expect("json")
            )));
        }
        let live: serde_json::Value = serde_json::from_str(meta.get("live").ok_or_else(|| bad("no live state"))?)
            .map_err(|_| bad("live state"))?;
        let mut l = Live::fresh(&RunConfig { init_from: None, ..cfg.clone() }, model)?;
        l.sac.take(&t, true).map_err(|m| bad(&m))?;
        l.replay.take(&t, &meta).map_err(|m| bad(&m))?;
        let envs = live["envs"].as_array().ok_or_else(|| bad("envs"))?;
        if envs.len() != l.envs.len() {
            return Err(bad("env count differs"));
        }
        for (k, e) in envs.iter().enumerate() {
            let st: Vec<f64> = serde_json::from_value(e["state"].clone()).map_err(|_| bad("env state"))?;
            l.envs[k].load_state(&st)?;
            l.envs[k].rng = rng_from(&e["rng"]).ok_or_else(|| bad("env rng"))?;
            l.obs[k] = serde_json::from_value(e["obs"].clone()).map_err(|_| bad("env obs"))?;
            l.ep_ret[k] = e["ep_ret"].as_f64().ok_or_else(|| bad("ep_ret"))?;
        }
        l.recent = serde_json::from_value(live["recent"].clone()).map_err(|_| bad("recent"))?;
        l.act_rng = rng_from(&live["act_rng"]).ok_or_else(|| bad("act_rng"))?;
        l.upd_rng = rng_from(&live["upd_rng"]).ok_or_else(|| bad("upd_rng"))?;
        l.step = live["step"].as_u64().ok_or_else(|| bad("step"))?;
        l.wall_s = live["wall_s"].as_f64().unwrap_or(0.0);
        l.last = serde_json::from_value(live["last"].clone()).unwrap_or_default();
        Ok((l, index))
    }

    /// One env step in every env (in parallel), then the gradient steps; returns how many.
    fn tick(&mut self, cfg: &RunConfig) -> Result<u64> {
        let (obs_dim, act_dim) = (cfg.env.obs_dim(), cfg.env.act_dim());
        let n = self.envs.len();
        let acts: Vec<f32> = if self.step < cfg.sac.start_steps {
            (0..n * act_dim).map(|_| self.act_rng.range(-1.0, 1.0) as f32).collect()
        } else {
            let o: Vec<f32> = self.obs.iter().flatten().map(|v| *v as f32).collect();
            self.sac.sample_actions(&o, n, &mut self.act_rng)?
        };
        let outs: Vec<_> = self
            .envs
            .par_iter_mut()
            .zip(acts.par_chunks(act_dim))
            .map(|(env, a)| {
                let a64: Vec<f64> = a.iter().map(|v| *v as f64).collect();
                let s = env.step(&a64)?;
                Ok((s, env.obs()))
            })
            .collect::<Result<_>>()?;
        for (k, (s, next)) in outs.into_iter().enumerate() {
            let o: Vec<f32> = self.obs[k].iter().map(|v| *v as f32).collect();
            let nx: Vec<f32> = next.iter().map(|v| *v as f32).collect();
            debug_assert_eq!(o.len(), obs_dim);
            self.replay.push(&o, &acts[k * act_dim..(k + 1) * act_dim], s.reward as f32, &nx, s.terminated);
            self.ep_ret[k] += s.reward;
            if s.terminated || s.truncated {
                self.recent.push(self.ep_ret[k]);
                if self.recent.len() > 10 {
                    self.recent.remove(0);
                }
                self.ep_ret[k] = 0.0;
                self.envs[k].reset();
                self.obs[k] = self.envs[k].obs();
            } else {
                self.obs[k] = next;
            }
        }
        self.step += n as u64;
        if self.step < cfg.sac.update_after {
            return Ok(0);
        }
        let updates = n * cfg.sac.updates_per_step;
        for _ in 0..updates {
            let batch = self.replay.sample(cfg.sac.batch, &mut self.upd_rng);
            self.last = self.sac.update(&batch, &mut self.upd_rng)?;
        }
        Ok(updates as u64)
    }
}

/// How far to go in this piece.
#[derive(Debug, Clone, Copy)]
pub struct Piece {
    /// Total env steps of the run (the run stops there).
    pub steps: u64,
    /// Stop after the first checkpoint past this many wall seconds (to run in pieces).
    pub max_seconds: Option<f64>,
    /// Stop at the first checkpoint whose evaluated return reaches this (D4RL's expert aim:
    /// Hopper 3000, Walker2d 4000), so the final checkpoint — the expert — is one that got there.
    pub stop_at_return: Option<f64>,
}

/// Trains (or resumes) the run in `dir`. Returns the index as of the last checkpoint.
pub fn train(dir: &Path, cfg: &RunConfig, piece: Piece, command: &str) -> Result<Index> {
    if cfg.envs == 0 || cfg.checkpoint_every == 0 || !cfg.checkpoint_every.is_multiple_of(cfg.envs as u64) {
        return Err(Error::Invalid(format!(
            "behavior train: checkpoint_every ({}) must be a positive multiple of envs ({})",
            cfg.checkpoint_every, cfg.envs
        )));
    }
    let model = EnvModel::new(cfg.env, &cfg.dynamics)?;
    let resume = dir.join("state/resume.safetensors");
    std::fs::create_dir_all(dir.join("state")).at(dir)?;
    std::fs::create_dir_all(dir.join("checkpoints")).at(dir)?;
    let (mut live, mut index) = if resume.exists() {
        let (l, ix) = Live::load(&resume, cfg, &model)?;
        tracing::info!("resuming {} at step {}", dir.display(), l.step);
        (l, ix)
    } else {
        let ix = Index {
            format_version: FORMAT_VERSION,
            config: cfg.clone(),
            dynamics_label: cfg.dynamics.label(),
            steps: piece.steps,
            commands: vec![],
            checkpoints: vec![],
            initial_actor: Some("checkpoints/step-0000000.safetensors".into()),
        };
        let live = Live::fresh(cfg, &model)?;
        save_actor(
            &dir.join("checkpoints/step-0000000.safetensors"),
            &live.sac.actor,
            cfg.env.obs_dim(),
            cfg.sac.hidden,
            0,
        )?;
        (live, ix)
    };
    index.steps = piece.steps;
    index.commands.push(command.to_string());
    let t0 = Instant::now();
    let wall0 = live.wall_s;
    let pb = crate::progress::bar(piece.steps, "sac");
    pb.set_position(live.step);
    let mut interval = Instant::now();
    let mut updates_in_interval = 0u64;
    while live.step < piece.steps {
        updates_in_interval += live.tick(cfg)?;
        pb.set_position(live.step);
        if live.step.is_multiple_of(cfg.checkpoint_every) {
            // A device run's networks and last statistics come back to the host here.
            if let Some(log) = live.sac.sync()? {
                live.last = log;
            }
            live.wall_s = wall0 + t0.elapsed().as_secs_f64();
            let ups = updates_in_interval as f64 / interval.elapsed().as_secs_f64().max(1e-9);
            let ck = checkpoint(dir, cfg, &model, &live, ups)?;
            tracing::info!(
                "step {}: eval return {:.1} ± {:.1} (normalized {:.1}), train {:.1}, alpha {:.3}, {:.0} updates/s",
                ck.step,
                ck.eval_return_mean,
                ck.eval_return_std,
                ck.normalized_score,
                ck.train_return_recent,
                ck.last_update.alpha,
                ck.updates_per_s
            );
            index.checkpoints.retain(|c| c.step < ck.step);
            index.checkpoints.push(ck);
            live.save(&resume, &index)?;
            write_index(dir, &index)?;
            interval = Instant::now();
            updates_in_interval = 0;
            if let Some(r) = piece.stop_at_return
                && index.checkpoints.last().is_some_and(|c| c.eval_return_mean >= r)
            {
                tracing::info!(
                    "step {}: evaluated return reached {r}; stopping (this checkpoint is the expert)",
                    live.step
                );
                break;
            }
            if piece.max_seconds.is_some_and(|m| t0.elapsed().as_secs_f64() >= m) {
                tracing::info!("time budget reached at step {}; rerun the same command to resume", live.step);
                break;
            }
        }
    }
    pb.finish_and_clear();
    write_index(dir, &index)?;
    Ok(index)
}

fn checkpoint(dir: &Path, cfg: &RunConfig, model: &EnvModel, live: &Live, ups: f64) -> Result<Checkpoint> {
    let file = format!("checkpoints/step-{:07}.safetensors", live.step);
    save_actor(&dir.join(&file), &live.sac.actor, cfg.env.obs_dim(), cfg.sac.hidden, live.step)?;
    let pol = SacPolicy { actor: live.sac.actor.clone(), stochastic: false, label: "sac".into() };
    let ev = checkpoint_eval(model, &pol, cfg)?;
    let recent =
        if live.recent.is_empty() { f64::NAN } else { live.recent.iter().sum::<f64>() / live.recent.len() as f64 };
    Ok(Checkpoint {
        step: live.step,
        file,
        eval_return_mean: ev.return_mean,
        eval_return_std: ev.return_std,
        normalized_score: ev.normalized_score,
        train_return_recent: recent,
        last_update: live.last,
        updates_per_s: ups,
        wall_s: live.wall_s,
        eval_length_mean: Some(ev.length_mean()),
    })
}

/// Writes `behavior.json` and `curve.csv`.
pub fn write_index(dir: &Path, index: &Index) -> Result<()> {
    let p = dir.join("behavior.json");
    let s = serde_json::to_string_pretty(index).expect("json");
    crate::data::parquet::atomic_write(&p, |tmp| std::fs::write(tmp, s.as_bytes()).at(tmp))?;
    let mut csv = String::from(
        "step,eval_return_mean,eval_return_std,normalized_score,train_return_recent,critic_loss,actor_loss,alpha,entropy,q_mean,updates_per_s,wall_s\n",
    );
    for c in &index.checkpoints {
        let u = &c.last_update;
        csv.push_str(&format!(
            "{},{:.3},{:.3},{:.3},{:.3},{:.6},{:.6},{:.6},{:.4},{:.3},{:.1},{:.1}\n",
            c.step,
            c.eval_return_mean,
            c.eval_return_std,
            c.normalized_score,
            c.train_return_recent,
            u.critic_loss,
            u.actor_loss,
            u.alpha,
            u.entropy,
            u.q_mean,
            c.updates_per_s,
            c.wall_s
        ));
    }
    let p = dir.join("curve.csv");
    crate::data::parquet::atomic_write(&p, |tmp| std::fs::write(tmp, csv.as_bytes()).at(tmp))
}

/// Evaluates a policy in a run's own dynamics (the committed README's numbers).
pub fn evaluate_policy(
    cfg: &RunConfig,
    policy: &dyn Policy,
    episodes: usize,
    seed: u64,
) -> Result<crate::envs::eval::EvalResult> {
    let model = EnvModel::new(cfg.env, &cfg.dynamics)?;
    evaluate(&model, policy, episodes, seed)
}

/// A policy's evaluation in the run's README.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LevelEval {
    /// `random`, `medium` or `expert`.
    pub level: String,
    /// Checkpoint step (none for random).
    pub step: Option<u64>,
    /// Mean return.
    pub return_mean: f64,
    /// Standard deviation.
    pub return_std: f64,
    /// D4RL normalized score.
    pub normalized_score: f64,
    /// Episodes.
    pub episodes: usize,
    /// Mean episode length (absent in files written before it was recorded).
    #[serde(default)]
    pub length_mean: Option<f64>,
}

impl LevelEval {
    /// Share of the return that is not the alive bonus (1 per step for Hopper and Walker2d):
    /// near 0 for a policy that balances in place until the time limit, which scores about
    /// 1000 (⅓ of a Hopper expert) without moving, i.e. passes D4RL's "medium" return rule
    /// while being no locomotion policy at all.
    pub fn forward_share(&self) -> Option<f64> {
        let len = self.length_mean?;
        (self.return_mean.abs() > 1e-9).then(|| (self.return_mean - len) / self.return_mean)
    }

    /// True for a policy that mostly balances in place ([`MIN_MOVING_SHARE`]).
    pub fn stands_still(&self) -> bool {
        self.length_mean.is_some_and(|l| stands_still(self.return_mean, l))
    }
}

/// Evaluates random, medium and expert (deterministic, `episodes` each, in the run's own
/// dynamics) and writes `evaluation.json` and `README.md` in the run dir.
pub fn evaluate_run(dir: &Path, episodes: usize) -> Result<Vec<LevelEval>> {
    let ix = Index::load(dir)?;
    let (Some(medium), Some(expert)) = (ix.medium().cloned(), ix.expert().cloned()) else {
        return Err(Error::Invalid(format!("{}: no checkpoints yet", dir.display())));
    };
    let seed = 1_000_003;
    let mut out = Vec::new();
    let r = evaluate_policy(&ix.config, &crate::envs::eval::RandomPolicy, episodes, seed)?;
    out.push(LevelEval {
        level: "random".into(),
        step: None,
        return_mean: r.return_mean,
        return_std: r.return_std,
        normalized_score: r.normalized_score,
        episodes,
        length_mean: Some(r.length_mean()),
    });
    for (level, ck) in [("medium", &medium), ("expert", &expert)] {
        let p = load_policy(dir, ck, false)?;
        let r = evaluate_policy(&ix.config, &p, episodes, seed)?;
        out.push(LevelEval {
            level: level.into(),
            step: Some(ck.step),
            return_mean: r.return_mean,
            return_std: r.return_std,
            normalized_score: r.normalized_score,
            episodes,
            length_mean: Some(r.length_mean()),
        });
    }
    for e in out.iter().filter(|e| e.level != "random" && e.stands_still()) {
        tracing::warn!(
            "{}: the {} policy (step {}) mostly stands still: {:.0} steps per episode, {:.1} % of its return from moving",
            dir.display(),
            e.level,
            e.step.unwrap_or(0),
            e.length_mean.unwrap_or(0.0),
            100.0 * e.forward_share().unwrap_or(0.0)
        );
    }
    let p = dir.join("evaluation.json");
    let s = serde_json::to_string_pretty(&out).expect("json");
    crate::data::parquet::atomic_write(&p, |tmp| std::fs::write(tmp, s.as_bytes()).at(tmp))?;
    let readme = readme(&ix, &out);
    let p = dir.join("README.md");
    crate::data::parquet::atomic_write(&p, |tmp| std::fs::write(tmp, readme.as_bytes()).at(tmp))?;
    Ok(out)
}

fn readme(ix: &Index, ev: &[LevelEval]) -> String {
    let c = &ix.config;
    let last = ix.checkpoints.last().map_or(0, |c| c.step);
    let mut s = format!(
        "# SAC behaviour policy: {} in `{}` dynamics\n\n\
         Written by `cari behavior eval`; the numbers come from `behavior.json` and `evaluation.json`.\n\n\
         - Trained {} of {} env steps (seed {}, {} env(s), checkpoint every {} steps, SAC defaults of \
         `src/agents/sac.rs`: Haarnoja et al. 2018 Table 1){}.\n\
         - Expert = the final checkpoint (step {}); medium = the checkpoint closest to 1/3 of the \
         expert's evaluated return (D4RL's rule of thumb, Fu et al. 2020).\n\
         - Wall time {:.0} s ({:.0} gradient steps/s at the last checkpoint).\n\n\
         ## Commands (each piece of the run, in order)\n\n",
        c.env.as_str(),
        ix.dynamics_label,
        last,
        ix.steps,
        c.seed,
        c.envs,
        c.checkpoint_every,
        c.init_from.as_ref().map_or(String::new(), |p| format!(", fine-tuned from `{}`", p.display())),
        last,
        ix.checkpoints.last().map_or(0.0, |c| c.wall_s),
        ix.checkpoints.last().map_or(0.0, |c| c.updates_per_s),
    );
    for cmd in &ix.commands {
        // argv[0] is whatever path the binary ran from; show it as `cari`.
        let args = cmd.split_once(' ').map_or("", |(_, rest)| rest);
        s.push_str(&format!("    cari {args}\n"));
    }
    s.push_str("\n## Evaluated returns (deterministic policy, own dynamics)\n\n| level | step | episodes | return | normalized | episode length | return from moving |\n|---|---|---|---|---|---|---|\n");
    for e in ev {
        s.push_str(&format!(
            "| {} | {} | {} | {:.1} ± {:.1} | {:.1} | {} | {} |\n",
            e.level,
            e.step.map_or("-".into(), |x| x.to_string()),
            e.episodes,
            e.return_mean,
            e.return_std,
            e.normalized_score,
            e.length_mean.map_or("-".into(), |l| format!("{l:.0}")),
            e.forward_share().map_or("-".into(), |f| format!("{:.0} %", 100.0 * f)),
        ));
    }
    for e in ev.iter().filter(|e| e.level != "random" && e.stands_still()) {
        s.push_str(&format!(
            "\n**Note:** the {} policy mostly stands still ({:.1} % of the return from moving): it \
             meets the ⅓-of-expert return rule with the alive bonus, so its dataset is not a \
             locomotion dataset like D4RL's.\n",
            e.level,
            100.0 * e.forward_share().unwrap_or(0.0)
        ));
    }
    s.push_str("\n## Learning curve (every checkpoint's 10-episode evaluation; full curve in `curve.csv`)\n\n| step | eval return | train return | alpha |\n|---|---|---|---|\n");
    let every = (ix.checkpoints.len() / 25).max(1);
    for (i, ck) in ix.checkpoints.iter().enumerate() {
        if i % every == 0 || i + 1 == ix.checkpoints.len() {
            s.push_str(&format!(
                "| {} | {:.1} ± {:.1} | {:.1} | {:.3} |\n",
                ck.step, ck.eval_return_mean, ck.eval_return_std, ck.train_return_recent, ck.last_update.alpha
            ));
        }
    }
    s
}

/// Dataset levels made from behaviour policies (D4RL's names).
pub const LEVELS: [&str; 5] = ["random", "medium", "medium-replay", "expert", "medium-expert"];

/// What a dataset level is made of: parts (policy, rows), and the files it depends on (the
/// run's index and the checkpoints used: stage inputs, so a retrained policy regenerates).
/// Planning only lists the files; [`LevelPlan::policies`] loads the actors when the data is made.
pub struct LevelPlan {
    /// What was used, for manifests (e.g. `sac medium @ step 120000`).
    pub used: String,
    /// Which policy makes how many rows, in order.
    pub parts: Vec<(LevelPart, usize)>,
    /// Files read.
    pub files: Vec<PathBuf>,
    /// The run dir the actor files are relative to.
    pub dir: PathBuf,
}

/// One policy of a level, not loaded yet.
#[derive(Debug, Clone)]
pub enum LevelPart {
    /// Uniform actions.
    Random,
    /// An actor file of the run (its starting actor), with its label.
    Actor { file: String, label: String },
    /// A checkpoint's stochastic policy.
    Checkpoint(Checkpoint),
    /// A checkpoint of the run's continuation ([`continuation`]), in that run's dir.
    Continued { dir: PathBuf, checkpoint: Checkpoint },
}

impl LevelPlan {
    /// The plan's dataset: each part rolled out by its policy, `rows` rows each
    /// ([`crate::data::generate::rollout_parts`]).
    pub fn rollout(&self, model: &EnvModel, seed: u64, purpose: &str, domain: Domain) -> Result<Transitions> {
        let policies = self.policies()?;
        let parts: Vec<(&dyn Policy, usize)> = policies.iter().map(|(p, n)| (p.as_ref(), *n)).collect();
        crate::data::generate::rollout_parts(model, &parts, seed, purpose, domain)
    }

    /// The parts' policies, loaded from the run's files.
    pub fn policies(&self) -> Result<Vec<(Box<dyn Policy>, usize)>> {
        self.parts
            .iter()
            .map(|(part, n)| {
                let p: Box<dyn Policy> = match part {
                    LevelPart::Random => Box::new(crate::envs::eval::RandomPolicy),
                    LevelPart::Actor { file, label } => Box::new(load_actor(&self.dir, file, label, true)?),
                    LevelPart::Checkpoint(ck) => Box::new(load_policy(&self.dir, ck, true)?),
                    LevelPart::Continued { dir, checkpoint } => Box::new(load_policy(dir, checkpoint, true)?),
                };
                Ok((p, *n))
            })
            .collect()
    }
}

/// A medium-replay dataset's parts: `rows` split equally over the intervals' policies.
fn replay_parts(pols: &[ReplayPart<'_>], rows: usize) -> Vec<(LevelPart, usize)> {
    let n = pols.len();
    pols.iter()
        .enumerate()
        .map(|(k, p)| {
            let part = match p {
                ReplayPart::Random => LevelPart::Random,
                ReplayPart::Initial(f) => LevelPart::Actor { file: f.to_string(), label: "sac@0".into() },
                ReplayPart::Checkpoint(ck) => LevelPart::Checkpoint((*ck).clone()),
            };
            (part, rows / n + usize::from(k < rows % n))
        })
        .collect()
}

/// Resolves `level` for `rows` rows from the run in `dir` (D4RL protocol, DESIGN.md §7):
/// random = uniform actions; medium / expert = that checkpoint's stochastic policy;
/// medium-replay = every checkpoint interval before the medium point, equal rows each (the
/// training run's replay buffer up to medium, regenerated: the first interval's actions were
/// uniform); medium-expert = half medium, half expert. Reads the run's index only.
pub fn level_plan(dir: &Path, level: &str, rows: usize) -> Result<LevelPlan> {
    if level == "random" {
        let parts = vec![(LevelPart::Random, rows)];
        return Ok(LevelPlan { used: "random".into(), parts, files: vec![], dir: dir.to_path_buf() });
    }
    let ix = Index::load(dir)?;
    let (Some(rule), Some(last)) = (ix.medium().map(|m| m.step), ix.expert().map(|e| e.step)) else {
        return Err(no_checkpoints(dir));
    };
    let mut files = vec![dir.join("behavior.json")];
    // A calibrated choice (`cari behavior calibrate`) replaces the rule's, and is an input.
    let mut chosen = |which: &str, default: u64| -> Result<u64> {
        Ok(match load_choice(dir, which)? {
            Some(c) => {
                files.push(choice_file(dir, which));
                c.step
            }
            None => default,
        })
    };
    let steps = Steps {
        // Hopper's v0 medium-expert has no medium half, so it does not read medium's choice.
        medium: if level == "medium" || (level == "medium-expert" && !v0_hopper_layout(&ix, level)) {
            chosen("medium", rule)?
        } else {
            rule
        },
        replay_end: if level == "medium-replay" || v0_hopper_layout(&ix, level) {
            chosen("medium-replay", rule)?
        } else {
            rule
        },
        expert: last,
        expert_run: None,
    };
    // Only medium-expert reads its choice: a broken file of it must not stop the other levels.
    let me_choice = if level == "medium-expert" { load_choice(dir, level)? } else { None };
    let steps = match me_choice {
        Some(c) => {
            files.push(choice_file(dir, "medium-expert"));
            let run = c.run.as_deref().map(|r| sibling(dir, r)).transpose()?;
            Steps { expert: c.step, expert_run: run, ..steps }
        }
        None => steps,
    };
    plan_at(dir, &ix, level, &steps, rows, files)
}

/// The rows of D4RL v0's hopper-medium-expert that are hopper-expert-v0's; the 200 919 after
/// them are hopper-mixed-v0's, its medium-replay (of 1 200 919).
pub const V0_HOPPER_ME_EXPERT_ROWS: usize = 1_000_000;

/// Whether `level` of this run is laid out as D4RL v0's hopper-medium-expert: the expert's rows,
/// then a medium-replay's, not medium + expert. v0 combined hopper-expert-v0 with hopper-mixed-v0
/// by mistake (Farama-Foundation/D4RL issue #19, confirmed there row for row; v1 fixed it), and
/// CDG trains on v0. Walker2d's v0 medium-expert is medium + expert, as D4RL intended.
fn v0_hopper_layout(ix: &Index, level: &str) -> bool {
    level == "medium-expert" && ix.config.env == EnvName::Hopper
}

/// The checkpoints a level is made from: the medium one, where the replay ends and the expert
/// (medium-expert's second half; the `expert` level is always the final checkpoint).
#[derive(Debug, Clone)]
struct Steps {
    medium: u64,
    replay_end: u64,
    expert: u64,
    /// The run dir `expert` is a checkpoint of when it is not this run's: its continuation.
    expert_run: Option<PathBuf>,
}

/// Checks that `other` continues the run in `dir` and loads its index. A continuation is the
/// same run (config and seed) trained further in a run dir of its own, so that this run's index
/// (an input of every dataset made from it) and its medium rule stay put while a later
/// checkpoint serves as medium-expert's expert. A resumed run is bit-for-bit (DESIGN.md §7), so
/// its checkpoint at this run's final step must equal this run's byte for byte.
pub fn continuation(dir: &Path, ix: &Index, other: &Path) -> Result<Index> {
    let oix = Index::load(other)?;
    let not = |why: String| {
        Error::Invalid(format!("{} does not continue the run in {}: {why}", other.display(), dir.display()))
    };
    if oix.config != ix.config {
        return Err(not("its config (behavior.json `config`) differs".into()));
    }
    let last = ix.expert().ok_or_else(|| no_checkpoints(dir))?;
    let theirs = oix
        .checkpoints
        .iter()
        .find(|c| c.step == last.step)
        .ok_or_else(|| not(format!("it has no checkpoint at step {}, this run's final one", last.step)))?;
    let (a, b) = (dir.join(&last.file), other.join(&theirs.file));
    if std::fs::read(&a).at(&a)? != std::fs::read(&b).at(&b)? {
        return Err(not(format!("{} and {} differ", b.display(), a.display())));
    }
    Ok(oix)
}

/// Medium-expert's expert half (this run's checkpoint or its continuation's), with its file
/// added to `files`, and how `used` names it.
fn expert_half(dir: &Path, ix: &Index, steps: &Steps, files: &mut Vec<PathBuf>) -> Result<(LevelPart, String)> {
    Ok(match &steps.expert_run {
        None => {
            let ck = ix.checkpoint_at(steps.expert, dir)?.clone();
            files.push(dir.join(&ck.file));
            let name = format!("step {}", ck.step);
            (LevelPart::Checkpoint(ck), name)
        }
        Some(other) => {
            let oix = continuation(dir, ix, other)?;
            let ck = oix.checkpoint_at(steps.expert, other)?.clone();
            let file = other.join(&ck.file);
            if !file.is_file() {
                return Err(Error::Invalid(format!(
                    "{}: medium-expert's expert is step {} of {}, whose actor file {} is missing",
                    choice_file(dir, "medium-expert").display(),
                    ck.step,
                    other.display(),
                    file.display()
                )));
            }
            files.push(file);
            let name = format!("step {} of the continued run {}", ck.step, sibling_name(other));
            (LevelPart::Continued { dir: other.clone(), checkpoint: ck }, name)
        }
    })
}

fn no_checkpoints(dir: &Path) -> Error {
    Error::Invalid(format!("{}: the run has no checkpoints yet", dir.display()))
}

/// [`level_plan`] at the given `steps`, whatever the rule or a calibration says; `files` are
/// the inputs read so far. What a calibration measures is therefore what `cari generate` and
/// the pipeline make.
fn plan_at(
    dir: &Path,
    ix: &Index,
    level: &str,
    steps: &Steps,
    rows: usize,
    mut files: Vec<PathBuf>,
) -> Result<LevelPlan> {
    let Some(last) = ix.expert().cloned() else { return Err(no_checkpoints(dir)) };
    let medium = ix.checkpoint_at(steps.medium, dir)?.clone();
    let replay_end = steps.replay_end;
    let (used, parts) = match level {
        "medium" => {
            files.push(dir.join(&medium.file));
            (format!("sac medium @ step {}", medium.step), vec![(LevelPart::Checkpoint(medium), rows)])
        }
        "expert" => {
            files.push(dir.join(&last.file));
            (format!("sac expert @ step {}", last.step), vec![(LevelPart::Checkpoint(last), rows)])
        }
        "medium-expert" if v0_hopper_layout(ix, level) => {
            let (expert, name) = expert_half(dir, ix, steps, &mut files)?;
            let d4rl = d4rl_v0(EnvName::Hopper, level).expect("D4RL_V0 lists hopper-medium-expert").rows;
            let expert_rows = (rows as u128 * V0_HOPPER_ME_EXPERT_ROWS as u128 / d4rl as u128) as usize;
            let (replay, mut parts) = replay_plan(dir, ix, replay_end, rows - expert_rows, &mut files);
            parts.insert(0, (expert, expert_rows));
            (format!("sac expert @ {name} + {replay} (D4RL v0's hopper layout)"), parts)
        }
        "medium-expert" => {
            files.push(dir.join(&medium.file));
            let (expert, name) = expert_half(dir, ix, steps, &mut files)?;
            (
                format!("sac medium @ step {} + expert @ {name}", medium.step),
                vec![(LevelPart::Checkpoint(medium), rows / 2), (expert, rows - rows / 2)],
            )
        }
        "medium-replay" => {
            let (replay, parts) = replay_plan(dir, ix, replay_end, rows, &mut files);
            (format!("sac {replay}"), parts)
        }
        other => {
            return Err(Error::Invalid(format!("unknown behaviour level `{other}` (expected one of {LEVELS:?})")));
        }
    };
    Ok(LevelPlan { used, parts, files, dir: dir.to_path_buf() })
}

/// A medium-replay of `rows` rows ending at `replay_end`: what it is (for `used`) and its parts;
/// their files are added to `files`.
fn replay_plan(
    dir: &Path,
    ix: &Index,
    replay_end: u64,
    rows: usize,
    files: &mut Vec<PathBuf>,
) -> (String, Vec<(LevelPart, usize)>) {
    let pols = ix.replay_policies_until(replay_end);
    let n = pols.len();
    let parts = replay_parts(&pols, rows);
    for (p, _) in &parts {
        match p {
            LevelPart::Random => {}
            LevelPart::Actor { file, .. } => files.push(dir.join(file)),
            LevelPart::Checkpoint(ck) => files.push(dir.join(&ck.file)),
            LevelPart::Continued { dir, checkpoint } => files.push(dir.join(&checkpoint.file)),
        }
    }
    let first = if matches!(pols[0], ReplayPart::Random) { "random" } else { "the starting actor" };
    let rule = ix.medium().map(|m| m.step);
    let end = if Some(replay_end) == rule { "medium" } else { "the calibrated end" };
    (format!("replay: {first} + {} checkpoints before {end} @ step {replay_end}", n - 1), parts)
}

/// One D4RL v0 dataset's size and quality: what `cari behavior calibrate` matches a level to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct D4rlDataset {
    /// Robot.
    pub env: EnvName,
    /// Level name (`medium-replay` is v0's `*_mixed.hdf5`).
    pub level: &'static str,
    /// Transitions in the file.
    pub rows: usize,
    /// Episodes (split at terminals and timeouts).
    pub episodes: usize,
    /// Mean undiscounted return of its episodes.
    pub mean_return: f64,
}

/// The v0 datasets CDG trains on (its `*/bash/*.sh` name `walker2d-random-v0`), as profiled
/// from the D4RL files in `CShark-4891/rl_final_project`, `src/results/dataset_profiles/d4rl/
/// <name>.json` (commits 9f06d19, 356bbbc, 2c94bf2): "Transitions", "Episodes" and "Quality" /
/// "Mean Return". The episode counts of hopper-medium, walker2d-medium and
/// hopper-medium-expert are the TFDS catalog's (`d4rl_mujoco_hopper`, `…_walker2d`, configs
/// `v0-*`), an independent check. v0's random datasets come from a randomly initialised
/// policy (Fu et al. 2020 §5), not uniform actions: hence hopper-random's 299.
pub const D4RL_V0: &[D4rlDataset] = &[
    D4rlDataset { env: EnvName::Hopper, level: "random", rows: 999_980, episodes: 8_792, mean_return: 299.296 },
    D4rlDataset { env: EnvName::Hopper, level: "medium", rows: 1_000_000, episodes: 3_064, mean_return: 1021.749 },
    D4rlDataset { env: EnvName::Hopper, level: "medium-replay", rows: 200_919, episodes: 1_250, mean_return: 470.517 },
    D4rlDataset {
        env: EnvName::Hopper,
        level: "medium-expert",
        rows: 1_200_919,
        episodes: 2_277,
        mean_return: 1850.521,
    },
    D4rlDataset { env: EnvName::Walker2d, level: "random", rows: 999_987, episodes: 50_987, mean_return: 0.905 },
    D4rlDataset { env: EnvName::Walker2d, level: "medium", rows: 1_000_000, episodes: 5_315, mean_return: 498.369 },
    D4rlDataset { env: EnvName::Walker2d, level: "medium-replay", rows: 100_930, episodes: 501, mean_return: 358.441 },
    D4rlDataset {
        env: EnvName::Walker2d,
        level: "medium-expert",
        rows: 1_999_663,
        episodes: 6_942,
        mean_return: 1062.278,
    },
];

/// The D4RL v0 dataset of `env` at `level`, if there is one.
pub fn d4rl_v0(env: EnvName, level: &str) -> Option<&'static D4rlDataset> {
    D4RL_V0.iter().find(|d| d.env == env && d.level == level)
}

/// The levels a calibration can move: medium (which checkpoint), medium-replay (where the
/// replay ends) and medium-expert (which checkpoint is its expert half; its medium half follows
/// medium). Expert is the final checkpoint; random is uniform actions.
pub const CALIBRATED_LEVELS: &[&str] = &["medium", "medium-replay", "medium-expert"];

/// A level's calibrated choice, `<run>/calibration/<level>.json`: the checkpoint step (medium),
/// the replay's end step (medium-replay) or the expert half's checkpoint (medium-expert) whose
/// generated dataset's mean return came closest to the target, where the rule's own choice
/// missed it by more than the tolerance. Present only then, so a level the rule already
/// matches keeps its stage keys.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LevelChoice {
    /// `medium`, `medium-replay` or `medium-expert`.
    pub level: String,
    /// The chosen step.
    pub step: u64,
    /// The mean return of its dataset as measured (`rows` rows, `seed`).
    pub dataset_mean_return: f64,
    /// What it was matched to.
    pub target_return: f64,
    /// Where the target comes from (D4RL v0's dataset, or `--target-return`).
    pub target_source: String,
    /// The rule's step and its dataset's mean return, which missed.
    pub rule_step: u64,
    /// See `rule_step`.
    pub rule_mean_return: f64,
    /// Rows and seed of every dataset measured.
    pub rows: usize,
    /// See `rows`.
    pub seed: u64,
    /// The run dir (relative to this one, `../<name>`) whose checkpoint `step` is, when it is
    /// not this run's: a [`continuation`] of it (medium-expert's expert only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run: Option<String>,
}

/// Where a level's calibrated choice lives.
pub fn choice_file(dir: &Path, level: &str) -> PathBuf {
    dir.join("calibration").join(format!("{level}.json"))
}

/// A level's calibrated choice, if the run has one.
pub fn load_choice(dir: &Path, level: &str) -> Result<Option<LevelChoice>> {
    let f = choice_file(dir, level);
    if !f.is_file() {
        return Ok(None);
    }
    let s = std::fs::read_to_string(&f).at(&f)?;
    let c: LevelChoice = serde_json::from_str(&s).map_err(|e| Error::Config { file: f.clone(), msg: e.to_string() })?;
    if c.level != level {
        return Err(Error::Config { file: f, msg: format!("`level` is `{}`, expected `{level}`", c.level) });
    }
    Ok(Some(c))
}

/// How a calibration measures (`cari behavior calibrate`'s flags).
#[derive(Debug, Clone, Copy)]
pub struct CalibrateOptions<'a> {
    /// Rows of every dataset measured.
    pub rows: usize,
    /// Their seed.
    pub seed: u64,
    /// The mean return to match instead of D4RL v0's (required for shifted dynamics).
    pub target: Option<f64>,
    /// How far (a fraction of the target) the rule may miss before it is replaced.
    pub tolerance: f64,
    /// Replace a choice measured at other `rows` or `seed`.
    pub replace: bool,
    /// A [`continuation`] of the run, beside it: medium-expert's candidates are then its
    /// checkpoints past the run's end.
    pub continued: Option<&'a Path>,
}

/// One candidate a calibration measured.
#[derive(Debug, Clone, Serialize)]
pub struct Candidate {
    /// Checkpoint step (medium) or replay end step (medium-replay).
    pub step: u64,
    /// The continuation (`../<name>`) the checkpoint is of, if not of the calibrated run.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub run: Option<String>,
    /// Episodes in its dataset.
    pub episodes: usize,
    /// Their mean return.
    pub mean_return: f64,
}

/// What `cari behavior calibrate` found.
#[derive(Debug, Clone, Serialize)]
pub struct Calibration {
    /// The level.
    pub level: String,
    /// The target mean return and where it comes from.
    pub target_return: f64,
    /// See `target_return`.
    pub target_source: String,
    /// The rule's choice, measured.
    pub rule: Candidate,
    /// Every other candidate measured (none when the rule's was within the tolerance).
    pub candidates: Vec<Candidate>,
    /// The choice written, or `None`: the rule's stands.
    pub choice: Option<LevelChoice>,
}

/// Mean episode return and episode count of `level` generated as `cari generate` makes it
/// (`rows` rows, `seed`, the run's own dynamics), with its calibrated step (medium checkpoint,
/// replay end or medium-expert's expert, that one of `run`, a continuation, where given) at
/// `step` and the others as `base` has them.
fn measure(
    dir: &Path,
    ix: &Index,
    level: &str,
    base: &Steps,
    at: (u64, Option<&Path>),
    rows: usize,
    seed: u64,
) -> Result<Candidate> {
    let (step, run) = at;
    let model = EnvModel::new(ix.config.env, &ix.config.dynamics)?;
    let base = base.clone();
    let steps = match level {
        "medium" => Steps { medium: step, ..base },
        "medium-replay" => Steps { replay_end: step, ..base },
        _ => Steps { expert: step, expert_run: run.map(Path::to_path_buf), ..base },
    };
    let t = plan_at(dir, ix, level, &steps, rows, vec![])?.rollout(&model, seed, "generate", Domain::Target)?;
    let r = t.episode_returns();
    Ok(Candidate {
        step,
        run: run.map(sibling_name),
        episodes: r.len(),
        mean_return: r.iter().sum::<f64>() / r.len().max(1) as f64,
    })
}

/// How a choice file names a sibling run dir: `../<name>`, so that it holds in any checkout.
fn sibling_name(other: &Path) -> String {
    format!("../{}", other.file_name().map(|n| n.to_string_lossy()).unwrap_or_default())
}

/// The run dir a medium-expert choice's `run` (`../<name>`) names, beside `dir`.
fn sibling(dir: &Path, run: &str) -> Result<PathBuf> {
    match run.strip_prefix("../") {
        Some(name) if !name.is_empty() && !name.contains('/') && name != ".." && name != "." => {
            Ok(dir.parent().unwrap_or(Path::new("")).join(name))
        }
        _ => Err(Error::Config {
            file: choice_file(dir, "medium-expert"),
            msg: format!("`run` is `{run}`, expected `../<name>`: a run dir beside this one"),
        }),
    }
}

/// Calibrates `level` of the run in `dir` (`cari behavior calibrate`): measures the dataset the
/// rule makes (`rows` rows, `seed`, generated as `cari generate` does); if its mean return is
/// within `tolerance` (a fraction) of the target (D4RL v0's dataset for the run's robot, or
/// `target`), the rule stands and any earlier choice is removed. Otherwise every candidate is
/// measured (medium: each checkpoint but the final one; medium-replay: each checkpoint step as
/// the replay's end, on the target's side of the rule's end; medium-expert: each checkpoint
/// after the medium one as the expert half) and the closest is written to
/// `calibration/<level>.json`, with every measurement in `calibration/<level>-candidates.csv`.
/// A choice already there that was measured at another `rows` or `seed` is replaced only with
/// `replace`: it may be hours of measurement, and the cells of that level key on it.
pub fn calibrate(dir: &Path, level: &str, o: &CalibrateOptions<'_>) -> Result<Calibration> {
    let CalibrateOptions { rows, seed, target, tolerance, replace, continued } = *o;
    if !CALIBRATED_LEVELS.contains(&level) {
        return Err(Error::Invalid(format!(
            "behavior calibrate: level `{level}` has no choice to calibrate (expected one of {CALIBRATED_LEVELS:?}; \
             expert is the final checkpoint, random is uniform actions)"
        )));
    }
    // Fewer rows than one whole episode measure only episodes the dataset's end cuts short.
    if rows < crate::envs::MAX_STEPS as usize {
        return Err(Error::Invalid(format!(
            "behavior calibrate: --rows {rows} is less than one episode ({} steps): every measured episode would \
             be cut short by the dataset's end",
            crate::envs::MAX_STEPS
        )));
    }
    let ix = Index::load(dir)?;
    let continued = match continued {
        None => None,
        Some(_) if level != "medium-expert" => {
            return Err(Error::Invalid(format!(
                "behavior calibrate: --continued gives medium-expert's expert half a later checkpoint; level `{level}` \
                 reads none"
            )));
        }
        Some(other) => {
            // The choice will name it `../<name>`, resolved by `sibling` from `dir`: that must
            // lead back to this very dir, and not to the run itself.
            let canon = |p: &Path| p.canonicalize().ok();
            let named = sibling(dir, &sibling_name(other)).ok().and_then(|p| canon(&p));
            if canon(other).is_none() || named != canon(other) || canon(dir) == canon(other) {
                return Err(Error::Invalid(format!(
                    "behavior calibrate: --continued {}: expected another run dir beside {} (the choice names it \
                     `../<name>`, so it must hold in every checkout)",
                    other.display(),
                    dir.display()
                )));
            }
            Some((other, continuation(dir, &ix, other)?))
        }
    };
    if let Some(old) = load_choice(dir, level)?
        && (old.rows, old.seed) != (rows, seed)
        && !replace
    {
        let (file, step, r, s) = (choice_file(dir, level), old.step, old.rows, old.seed);
        return Err(Error::Invalid(format!(
            "{}: this choice (step {step}) was measured at {r} rows, seed {s}; this calibration measures {rows} \
             rows, seed {seed} and would replace or remove it: pass --rows {r} --seed {s}, or --replace",
            file.display()
        )));
    }
    let (target_return, target_source) = match target {
        Some(t) => (t, "--target-return".to_string()),
        None if ix.config.dynamics.is_original() => {
            let d = d4rl_v0(ix.config.env, level).ok_or_else(|| {
                Error::Invalid(format!("behavior calibrate: no D4RL v0 dataset for {} {level}", ix.config.env.as_str()))
            })?;
            (d.mean_return, format!("D4RL v0 {}-{level} (behavior::D4RL_V0)", ix.config.env.as_str()))
        }
        None => {
            return Err(Error::Invalid(format!(
                "behavior calibrate: {} trains in shifted dynamics ({}), and D4RL's datasets are of the original ones: \
                 pass --target-return",
                dir.display(),
                ix.config.dynamics.label()
            )));
        }
    };
    let (Some(medium_rule), Some(last)) = (ix.medium().map(|m| m.step), ix.expert().map(|e| e.step)) else {
        return Err(no_checkpoints(dir));
    };
    // Medium-expert's medium half is medium's own (calibrated or not); its rule is the final
    // checkpoint as the expert.
    let chosen = |which: &str| -> Result<u64> {
        Ok(match load_choice(dir, which)? {
            Some(c) if level == "medium-expert" => c.step,
            _ => medium_rule,
        })
    };
    let base =
        Steps { medium: chosen("medium")?, replay_end: chosen("medium-replay")?, expert: last, expert_run: None };
    let rule = if level == "medium-expert" { last } else { medium_rule };
    let rule = measure(dir, &ix, level, &base, (rule, None), rows, seed)?;
    tracing::info!(
        "calibrate {level}: the rule's step {}: mean return {:.1} (target {target_return:.1} ± {:.0} %)",
        rule.step,
        rule.mean_return,
        tolerance * 100.0
    );
    let miss = |c: &Candidate| (c.mean_return - target_return).abs();
    let cal_dir = dir.join("calibration");
    let mut candidates = Vec::new();
    if miss(&rule) > tolerance * target_return.abs() {
        // Candidates need their actor files: medium the checkpoint's own, medium-replay every
        // one before its end (only those up to the medium point and the final one are
        // committed; a later end needs the run's checkpoints in between regenerated,
        // DESIGN.md §7).
        let has = |c: &Checkpoint| dir.join(&c.file).is_file();
        let own = ix
            .checkpoints
            .iter()
            .filter(|c| c.step != rule.step)
            .filter(|c| match level {
                "medium" => c.step != last && has(c),
                // An expert stronger than the final checkpoint needs the run continued; one
                // between the medium point and the end is what a calibration can pick.
                "medium-expert" => c.step > base.medium && has(c),
                // A replay's mean return grows, by and large, with its end (each later
                // interval is a better-trained policy's): only ends on the target's side.
                _ => {
                    (c.step > rule.step) == (rule.mean_return < target_return)
                        && ix.checkpoints.iter().filter(|p| p.step < c.step).all(has)
                }
            })
            .map(|c| (c.step, None));
        // A continuation is named because the run's own checkpoints fall short: its checkpoints
        // past the run's end are the candidates (those with their actor files).
        let steps: Vec<(u64, Option<&Path>)> = match &continued {
            None => own.collect(),
            Some((other, oix)) => {
                let later: Vec<_> = oix
                    .checkpoints
                    .iter()
                    .filter(|c| c.step > last && other.join(&c.file).is_file())
                    .map(|c| (c.step, Some(*other)))
                    .collect();
                if later.is_empty() {
                    return Err(Error::Invalid(format!(
                        "behavior calibrate: --continued {}: no checkpoint past step {last} has its actor file",
                        other.display()
                    )));
                }
                later
            }
        };
        let pb = crate::progress::bar(steps.len() as u64, "calibrate");
        let n = steps.len();
        for (i, (s, run)) in steps.into_iter().enumerate() {
            let c = measure(dir, &ix, level, &base, (s, run), rows, seed)?;
            // The bar is hidden off a terminal; a log line per candidate shows a long search move.
            tracing::info!(
                "calibrate {level}: candidate {}/{n}, step {s}: mean return {:.1} (target {target_return:.1})",
                i + 1,
                c.mean_return
            );
            candidates.push(c);
            pb.inc(1);
        }
        pb.finish_and_clear();
        let mut all: Vec<&Candidate> = candidates.iter().chain([&rule]).collect();
        all.sort_by_key(|c| c.step);
        let mut csv = String::from("step,episodes,mean_return,run\n");
        for c in all {
            let run = c.run.as_deref().unwrap_or_default();
            csv.push_str(&format!("{},{},{:.3},{run}\n", c.step, c.episodes, c.mean_return));
        }
        let csv_file = cal_dir.join(format!("{level}-candidates.csv"));
        crate::data::parquet::atomic_write(&csv_file, |tmp| std::fs::write(tmp, &csv).at(tmp))?;
    }
    // Within the tolerance there are no candidates, and the rule's is the best.
    let best = candidates.iter().chain([&rule]).min_by(|a, b| miss(a).total_cmp(&miss(b))).expect("the rule's");
    let choice = (best.step != rule.step).then(|| LevelChoice {
        level: level.into(),
        step: best.step,
        dataset_mean_return: best.mean_return,
        target_return,
        target_source: target_source.clone(),
        rule_step: rule.step,
        rule_mean_return: rule.mean_return,
        rows,
        seed,
        run: best.run.clone(),
    });
    let file = choice_file(dir, level);
    match &choice {
        Some(c) => {
            let json = serde_json::to_string_pretty(c).expect("json") + "\n";
            crate::data::parquet::atomic_write(&file, |tmp| std::fs::write(tmp, &json).at(tmp))?;
        }
        None if file.is_file() => std::fs::remove_file(&file).at(&file)?,
        None => {}
    }
    Ok(Calibration { level: level.into(), target_return, target_source, rule, candidates, choice })
}
