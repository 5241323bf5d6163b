//! One interface for every offline learner. A learner is its networks and one gradient step;
//! batches, evaluation, checkpoints and the learning curve belong to the training loop
//! ([`super::train`]) that every learner shares. Adding one is a file implementing [`Learner`]
//! plus a line in [`REGISTRY`]; the contract test (`tests/learners.rs`) then covers it.

use super::Batch;
use crate::envs::eval::Policy;
use crate::error::{Error, Result};
use crate::nn::safetensors::F32Tensor;
use crate::rng::Rng;
use std::collections::BTreeMap;
use std::path::Path;

/// Named tensors: a checkpoint or an agent file.
pub type Tensors = BTreeMap<String, F32Tensor>;

/// An offline RL learner: built from dimensions + config + seed, one `step` per batch, acting
/// through [`Policy`], and its whole state in tensors for bit-exact resume.
pub trait Learner: Policy + Send + Sync {
    /// Its registry name (`bcq`, `bc`, `td3bc`, `iql`), recorded as `algo` in agent files.
    fn algo(&self) -> &'static str;
    /// Its hyperparameters as JSON (what [`Registered::build`] reads back).
    fn config_json(&self) -> String;
    /// Rows per gradient step.
    fn batch_size(&self) -> usize;
    /// Names of what [`Learner::step`] returns, in order: curve columns, averaged over the
    /// steps between two evaluations.
    fn loss_names(&self) -> &'static [&'static str];
    /// One gradient step on `batch`; `rng` is the training stream (noise, sampled actions).
    fn step(&mut self, batch: &Batch, rng: &mut Rng) -> Result<Vec<f64>>;
    /// Every network and optimiser moment (a resumable training state).
    fn put(&self, t: &mut Tensors);
    /// Restores what [`Learner::put`] wrote.
    fn take(&mut self, t: &Tensors) -> std::result::Result<(), String>;
    /// What acting needs (a trained agent's file).
    fn put_policy(&self, t: &mut Tensors);
    /// Restores what [`Learner::put_policy`] wrote.
    fn take_policy(&mut self, t: &Tensors) -> std::result::Result<(), String>;
    /// Brings the host copy of a learner that trains on a device up to date (what acts,
    /// `put` and `put_policy` read) and returns each loss column's (sum, steps) since the last
    /// call, for the steps whose [`Learner::step`] returned NaN for it. The training loop
    /// calls it before every evaluation and checkpoint; CPU learners have nothing to do.
    fn sync(&mut self) -> Result<Vec<(f64, usize)>> {
        Ok(Vec::new())
    }
    /// Called once before training (and again before a resumed run continues) with the real
    /// rows and the run's length: what a learner derives from the dataset (TD3+BC's state
    /// normaliser, IQL's reward scale) and from the budget (IQL's cosine schedule). Must be a
    /// pure function of its arguments, so a resumed run equals an uninterrupted one.
    fn prepare(&mut self, _real: &crate::data::Transitions, _total_steps: usize) {}
    /// Trains on `gpu` from here on (a learner with a device step; the others refuse, naming
    /// themselves): each step is one submission with no read back and returns NaN losses, and
    /// [`Learner::sync`] reads the networks and the summed losses back. The same arithmetic and
    /// draws as the CPU step, not the same bits (tests/unit/nn_gpu.rs bounds the difference).
    #[cfg(feature = "gpu")]
    fn use_gpu(&mut self, _gpu: crate::nn::gpu::Gpu) -> Result<()> {
        Err(Error::Invalid(format!("learner `{}` has no GPU step", self.algo())))
    }
    /// [`Learner::use_gpu`] as a builder.
    #[cfg(feature = "gpu")]
    fn on_gpu(mut self, gpu: crate::nn::gpu::Gpu) -> Result<Self>
    where
        Self: Sized,
    {
        self.use_gpu(gpu)?;
        Ok(self)
    }
}

/// Builds a learner from (config JSON, state width, action width, seed).
pub type Build = fn(&serde_json::Value, usize, usize, u64) -> std::result::Result<Box<dyn Learner>, String>;

/// A learner the pipeline can name.
pub struct Registered {
    /// The name (`train.algo`, `--learner`, agent files).
    pub algo: &'static str,
    /// Builds a fresh learner for `obs_dim`-wide states and `act_dim`-wide actions from its config (JSON of
    /// its config type; unknown fields refused).
    pub build: Build,
    /// Its default config as JSON.
    pub default_config: fn() -> serde_json::Value,
}

/// Every learner. Adding one: its module, and a line here.
pub const REGISTRY: &[Registered] =
    &[super::bcq::REGISTERED, super::bc::REGISTERED, super::td3bc::REGISTERED, super::iql::REGISTERED];

/// The registry entry of `algo`.
pub fn registered(algo: &str) -> Result<&'static Registered> {
    REGISTRY.iter().find(|r| r.algo == algo).ok_or_else(|| {
        Error::Invalid(format!(
            "unknown learner `{algo}` (registered: {})",
            REGISTRY.iter().map(|r| r.algo).collect::<Vec<_>>().join(", ")
        ))
    })
}

/// A fresh learner by name.
pub fn build(
    algo: &str,
    config: &serde_json::Value,
    obs_dim: usize,
    act_dim: usize,
    seed: u64,
) -> Result<Box<dyn Learner>> {
    (registered(algo)?.build)(config, obs_dim, act_dim, seed)
        .map_err(|e| Error::Invalid(format!("learner `{algo}`: {e}")))
}

/// Deserialises a learner's config, for [`Registered::build`].
pub fn parse_config<T: serde::de::DeserializeOwned>(v: &serde_json::Value) -> std::result::Result<T, String> {
    serde_json::from_value(v.clone()).map_err(|e| format!("config: {e}"))
}

/// The file a train stage leaves its final agent in (beside `curve.csv`).
pub const AGENT_FILE: &str = "agent.safetensors";

/// Writes the acting part of a learner with what rebuilds it (algorithm, config, dims) in the
/// safetensors metadata, so the file alone is enough to evaluate or roll out the policy.
pub fn save_agent(l: &dyn Learner, path: &Path, obs_dim: usize, act_dim: usize, step: usize) -> Result<()> {
    let mut t = Tensors::new();
    l.put_policy(&mut t);
    let meta: BTreeMap<String, String> = [
        ("algo", l.algo().to_string()),
        ("config", l.config_json()),
        ("obs_dim", obs_dim.to_string()),
        ("act_dim", act_dim.to_string()),
        ("step", step.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    crate::nn::safetensors::save(path, &t, &meta)
}

/// Loads a file written by [`save_agent`]; errors name the file and what is wrong with it.
pub fn load_agent(path: &Path) -> Result<Box<dyn Learner>> {
    let (t, meta) = crate::nn::safetensors::load(path)?;
    let bad = |m: String| Error::Invalid(format!("{}: not a cari agent file: {m}", path.display()));
    let get = |k: &str| meta.get(k).ok_or_else(|| bad(format!("metadata has no `{k}`")));
    let dim = |k: &str| get(k)?.parse::<usize>().map_err(|e| bad(format!("metadata `{k}`: {e}")));
    let (obs_dim, act_dim) = (dim("obs_dim")?, dim("act_dim")?);
    let config: serde_json::Value =
        serde_json::from_str(get("config")?).map_err(|e| bad(format!("metadata `config`: {e}")))?;
    let algo = get("algo")?;
    let reg = REGISTRY.iter().find(|r| r.algo == algo.as_str()).ok_or_else(|| {
        bad(format!(
            "unknown algo `{algo}` (expected one of {})",
            REGISTRY.iter().map(|r| r.algo).collect::<Vec<_>>().join(", ")
        ))
    })?;
    let mut l = (reg.build)(&config, obs_dim, act_dim, 0).map_err(|e| bad(format!("{algo} {e}")))?;
    l.take_policy(&t).map_err(bad)?;
    Ok(l)
}
