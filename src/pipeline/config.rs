//! Pipeline configs: TOML under `pipelines/`, merged in order `base.toml` < `envs/<ENV>.toml` <
//! `profiles/<PROFILE>.toml` < `--set key=value` overrides, then checked against
//! [`PipelineConfig`] (unknown fields are errors). The merged table is the *resolved* config,
//! saved beside every output; a profile is data, never an `if` in code (DESIGN.md §10).

use crate::data::hdf5io::InputFormat;
use crate::envs::{Dynamics, EnvName};
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Dataset quality levels of D4RL.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Level {
    /// Uniform-random behaviour.
    Random,
    /// SAC stopped at about 1/3 of the expert return.
    Medium,
    /// The replay buffer of the training run up to the medium point.
    MediumReplay,
    /// Medium ++ expert.
    MediumExpert,
    /// Fully trained SAC.
    Expert,
}

impl Level {
    /// Kebab-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Level::Random => "random",
            Level::Medium => "medium",
            Level::MediumReplay => "medium-replay",
            Level::MediumExpert => "medium-expert",
            Level::Expert => "expert",
        }
    }
}

/// What to do when a behaviour policy has no committed checkpoint yet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BehaviorFallback {
    /// Stop with an error naming the missing checkpoint.
    Error,
    /// Use the uniform-random policy, with a warning and a record in the manifest.
    Random,
    /// Run the original dynamics' SAC checkpoints in the shifted dynamics: the cheap way to a
    /// new source shift (issue 27; a behaviour run per shift costs hours). The manifest's
    /// `behavior_used` says so. A missing original-dynamics run is still an error.
    Target,
}

/// One side of the cross-domain setup.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetConfig {
    /// An existing HDF5 file (D4RL/DARA/Minari) to use instead of generating one.
    #[serde(default)]
    pub file: Option<PathBuf>,
    /// Layout of `file` (or of the generated file: always D4RL's).
    pub format: InputFormat,
    /// Dataset level when generating (`random`, `medium`, `medium-replay`, `expert`,
    /// `medium-expert`), made from the SAC run `<data.behavior_dir>/<env>-<dynamics>/`.
    pub behavior: String,
    /// Dynamics shift of this side (source only, normally).
    #[serde(default)]
    pub dynamics: Dynamics,
    /// Several source dynamics in one mix (source only, generated data only; issue 27), e.g.
    /// `[[source.shifts]]` tables `body_mass = { torso = 1.5 }` and `{ torso = 3.0 }`: each is
    /// generated with `data.source_rows / n` rows by the level's rules and mixed in equal
    /// shares, and the mix numbers each row's dynamics in a `dynamics` column. When set, the
    /// list replaces `dynamics` (its first entry stands in wherever one source dynamics is
    /// asked for: the model check).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub shifts: Vec<Dynamics>,
}

impl DatasetConfig {
    /// The dynamics of this side's parts: `shifts`, or the one `dynamics`.
    pub fn parts(&self) -> Vec<Dynamics> {
        if self.shifts.is_empty() { vec![self.dynamics.clone()] } else { self.shifts.clone() }
    }
}

/// Dataset sizes of a profile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Rows of a generated target dataset (D4RL: 1M; medium-replay: the buffer size).
    pub target_rows: usize,
    /// Rows of a generated source dataset.
    pub source_rows: usize,
    /// Missing behaviour checkpoint: error, or stand in the random policy.
    pub behavior_fallback: BehaviorFallback,
    /// Root of the committed SAC behaviour runs (relative to the working dir).
    #[serde(default = "default_behavior_dir")]
    pub behavior_dir: PathBuf,
}

fn default_behavior_dir() -> PathBuf {
    PathBuf::from("data/behavior")
}

/// The cross-domain mix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MixConfig {
    /// Fraction of the target dataset kept (CDG: 10%).
    pub target_fraction: f64,
    /// Which part of a medium-expert target dataset the mix keeps (other levels: the first
    /// rows, always). A fidelity switch: CDG's CABI and BMIL take both ends, its ROMI, CARI and
    /// FOMI the first rows (their `--isMediumExpert` is never passed).
    #[serde(default, skip_serializing_if = "MediumExpertMix::is_default")]
    pub medium_expert: MediumExpertMix,
}

/// The medium-expert rule of the mix (CDG `get_data`, `cari/utils/dataset_utils.py:19-47`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum MediumExpertMix {
    /// Half the kept rows from the start (medium), half from the end (expert):
    /// `isMediumExpert = True`.
    #[default]
    BothEnds,
    /// The first rows only (the medium half): `isMediumExpert = False`, CDG's default.
    First,
}

impl MediumExpertMix {
    fn is_default(&self) -> bool {
        *self == MediumExpertMix::BothEnds
    }
}

/// Evaluation budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    /// Episodes per evaluation (paper: 100).
    pub episodes: usize,
}

/// The robustness stage (`[robustness]`; `cari pipeline --robustness`): the cell's trained agent
/// evaluated over a grid of dynamics (issue 27). Absent `grid`: no such stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RobustnessConfig {
    /// `default` (`envs::DynamicsGrid::default_grid`) or a grid TOML of `[[point]]` tables.
    #[serde(default)]
    pub grid: Option<String>,
    /// Episodes per grid point (default: `evaluate.episodes`).
    #[serde(default)]
    pub episodes: Option<usize>,
}

/// The model a method fits (its `[model]` table).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodModel {
    /// Prediction direction.
    pub direction: crate::models::fit::Direction,
    /// Context head (CARI: `linear`).
    pub context: crate::models::ensemble::Context,
    /// Leave terminal rows out of the training pairs (CDG: yes).
    #[serde(default = "yes")]
    pub exclude_terminals: bool,
    /// Hidden width of every layer (default 200, ROMI/MOPO; CABI: 400).
    #[serde(default)]
    pub hidden: Option<usize>,
    /// Ensemble members (default 7: MOPO's, ROMI's and CABI's `transition_init_num`).
    #[serde(default)]
    pub members: Option<usize>,
    /// Members kept for prediction, those of lowest holdout MSE (default 5; at most `members`).
    #[serde(default)]
    pub elites: Option<usize>,
    /// Whose training recipe: `mopo` (default; ROMI, CARI, FOMI) or `offlinerl` (CDG's CABI:
    /// OfflineRL's ensemble, [`crate::models::ensemble::Recipe::Offlinerl`]).
    #[serde(default, skip_serializing_if = "crate::models::ensemble::Recipe::is_mopo")]
    pub recipe: crate::models::ensemble::Recipe,
    /// Train exactly this many epochs, no early stopping (OfflineRL's `with_cnt = False` with
    /// `forward_train_epoch`); capped by the profile's `budget.model_epochs`. Unset: early
    /// stopping under that cap.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epochs: Option<usize>,
}

/// CABI's bidirectional imagination (its `[cabi]` table; dmksjfl/CABI `cabi_config.py`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CabiConfig {
    /// Fraction of each step's samples kept by the double check (CABI: 0.2).
    pub top_k: f64,
    /// Reward penalty per unit of ensemble disagreement (CABI: 3.0).
    pub reward_penalty: f32,
}

/// BMIL's backward model and traces (its `[bmil]` table; jypark0/bmil, CDG `bmil/`;
/// research/anchors.md §4). The model's fit settings are BMIL's fixed ones
/// ([`crate::models::bmil::BmilModelConfig`]), capped at the profile's `budget.model_epochs`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BmilConfig {
    /// `scale_coef` of the "entropy" action noise, std = scale·(−lv)·e^{lv} (CDG Hopper and
    /// Walker2d: 40; BMIL's own maze runs: 1, Adroit: 3).
    pub noise_scale: f32,
    /// Refit the backward model and draw new traces before every epoch of `epoch_steps` BC
    /// steps, as BMIL's trainer does (`bmil/src/trainer/bc.py:33-131`, CDG ca2fe0b): each refit
    /// continues the last one's weights and optimiser moments on a new 80/20 split. The cell
    /// then has no `fit-bmil-backward`, `imagine` or `merge` stage: its train stage does all of
    /// it. Off: one fit, traces drawn once (the paper's text).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub refit_every_epoch: bool,
    /// BC steps per epoch (`policy.train.step_per_epoch: 250`, bmil/conf/experiment/bmil/*_v0.yaml).
    #[serde(default = "bmil_epoch_steps", skip_serializing_if = "is_bmil_epoch_steps")]
    pub epoch_steps: usize,
    /// BC epochs (`policy.train.n_epoch: 400`), capped by the profile's `budget.train_steps`:
    /// the run is min(epochs · epoch_steps, train_steps) steps. Unset: the profile's steps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epochs: Option<usize>,
    /// Score a fit's epochs on the last batch of a reshuffled holdout, as BMIL does
    /// ([`crate::models::bmil::BmilModelConfig::holdout_last_batch`]); off: the whole holdout.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub holdout_last_batch: bool,
}

impl BmilConfig {
    /// The paper text's BMIL (one fit, traces drawn once) with this action-noise scale: what
    /// `cari imagine` with a BMIL model runs.
    pub fn drawn_once(noise_scale: f32) -> Self {
        BmilConfig {
            noise_scale,
            refit_every_epoch: false,
            epoch_steps: bmil_epoch_steps(),
            epochs: None,
            holdout_last_batch: false,
        }
    }
}

fn bmil_epoch_steps() -> usize {
    250
}

fn is_bmil_epoch_steps(v: &usize) -> bool {
    *v == bmil_epoch_steps()
}

/// DARA's reward correction (its `[dara]` table; research/anchors.md §5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaraConfig {
    /// Penalty weight η (0.1).
    pub eta: f32,
    /// |Δr| clip (10).
    pub clip: f32,
    /// Std of the Gaussian input noise while training the classifiers (1.0).
    pub noise_std: f32,
    /// Hidden width of the classifiers (256).
    pub hidden: usize,
}

fn yes() -> bool {
    true
}

/// How a method picks rollout actions, per robot (ROMI: uniform for Hopper, the CVAE for
/// Walker2d; `wenzhe-li/romi: scripts/train_bcq.py`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutPolicyConfig {
    /// Hopper's rollout policy.
    pub hopper: RolloutPolicyKind,
    /// Walker2d's rollout policy.
    pub walker2d: RolloutPolicyKind,
    /// The method's own CVAE gradient steps, in place of the profile's
    /// `budget.rollout_policy_steps` (CABI trains its VAEs `vae_train_epoch` = 200 steps at any
    /// budget; dmksjfl/CABI `offlinerl/config/algo/cabi_config.py`, the same in CDG `cabi/`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub steps: Option<usize>,
    /// The method's own CVAE batch size (default 100, BCQ's; CABI: 256, `transition_batch_size`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub batch: Option<usize>,
}

impl RolloutPolicyConfig {
    /// Whether the method sets its own CVAE budget: its fit then gets a stage of its own
    /// (`fit-rollout-policy-<direction>-s<steps>b<batch>`) instead of sharing the profile's.
    pub fn own_budget(&self) -> bool {
        self.steps.is_some() || self.batch.is_some()
    }
}

/// A rollout policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RolloutPolicyKind {
    /// Uniform actions in [−1, 1].
    Uniform,
    /// The CVAE fitted on the data (`fit-rollout-policy`).
    Cvae,
}

/// A method's imagination settings (its `[imagine]` table).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodImagine {
    /// Rollout horizon per robot (paper: 5; CDG's CARI code: Hopper 1, Walker2d 7).
    pub horizon: PerEnv<usize>,
    /// Start states drawn ∝ trajectory-return weight (ROMI's prioritisation).
    #[serde(default = "yes")]
    pub weighted_starts: bool,
    /// Start states per rollout chunk (ROMI: 1000).
    #[serde(default = "thousand")]
    pub chunk: usize,
    /// Clip imagined velocities to the observation space (fidelity switch; ROMI/CDG: off).
    #[serde(default)]
    pub clip_obs: bool,
    /// A deviation in no preset (ROMI's and CDG's code keep every finite row): drop an imagined
    /// step whose state or reward leaves the start rows' range, per dimension, by more than this
    /// fraction of that range, and end its rollout there (`ImagineConfig::data_range_margin`).
    /// Model-rollout methods only (ROMI, CARI, FOMI). Unset: off.
    #[serde(default)]
    pub data_range_margin: Option<f64>,
    /// Where rollouts start: the mix the model was fitted on (ours) or the full target dataset
    /// with its own return weights (CDG's ROMI/CARI/FOMI, `train_bcq_cari.py:117-128,162-164`).
    #[serde(default)]
    pub starts: RealData,
    /// Reverse rollouts: continue one step past a predicted earlier state that is unhealthy and
    /// store that step as a terminal row (CDG `cari/utils/fake_env.py:53` flags a reverse step by
    /// its *later* state, `model_utils.py:26-38` stores it before dropping done rows). Off: stop
    /// at the unhealthy state, so no imagined row is terminal.
    #[serde(default)]
    pub terminal_step: bool,
    /// Where a reverse rollout starts in its sampled row: `next-state` (s′, ours: the row's
    /// own transition is the first one predicted) or `state` (s, CDG:
    /// `cari/utils/model_utils.py:15-17` sets `next_observations = state`).
    #[serde(default)]
    pub reverse_start: ReverseStart,
}

/// The state of a sampled row a reverse rollout starts from ([`MethodImagine::reverse_start`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ReverseStart {
    /// s′.
    #[default]
    NextState,
    /// s.
    State,
}

fn thousand() -> usize {
    1000
}

/// A value per robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerEnv<T> {
    /// Hopper's value.
    pub hopper: T,
    /// Walker2d's value.
    pub walker2d: T,
}

impl<T: Copy> PerEnv<T> {
    /// The value for `env`.
    pub fn get(&self, env: crate::envs::EnvName) -> T {
        match env {
            crate::envs::EnvName::Hopper => self.hopper,
            crate::envs::EnvName::Walker2d => self.walker2d,
        }
    }
}

/// Which real rows BCQ trains on (DESIGN.md §11).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RealData {
    /// The cross-domain mix (10% target + source): the setting as the paper describes it.
    #[default]
    Mix,
    /// The full target dataset: what CDG's ROMI/CARI/FOMI code does (`bcq=True` skips `get_data`).
    TargetFull,
}

/// The offline learner (a name in `agents::learner::REGISTRY`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    /// BCQ (sfujim).
    #[default]
    Bcq,
    /// Behaviour cloning (BMIL's learner).
    Bc,
    /// TD3+BC (Fujimoto & Gu 2021).
    Td3bc,
    /// IQL (Kostrikov et al. 2021).
    Iql,
}

impl Algo {
    /// The registry name.
    pub fn as_str(self) -> &'static str {
        match self {
            Algo::Bcq => "bcq",
            Algo::Bc => "bc",
            Algo::Td3bc => "td3bc",
            Algo::Iql => "iql",
        }
    }
}

/// BCQ's hyperparameters (the `[learner.bcq]` table): sfujim's by default; CDG's CABI runs
/// OfflineRL's BCQ, which differs in φ, batch, widths, learning rates and the VAE's KL weight
/// (`pipelines/fidelity/cdg.toml`). The optional fields are absent from sfujim's setting, so
/// its train stages keep their keys.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BcqParams {
    /// Perturbation scale φ (0.05).
    pub phi: f32,
    /// Soft clipped double-Q weight λ (0.75).
    pub lambda: f32,
    /// Discount γ (0.99).
    pub gamma: f32,
    /// Target update rate τ (0.005).
    pub tau: f32,
    /// Adam learning rate of every network unless set apart below (1e-3).
    pub lr: f32,
    /// Rows per batch, real and imagined (100); `train.imagined_per_batch` is per 100 of them.
    pub batch: usize,
    /// Decoded actions per next state in the critic target (10).
    pub target_samples: usize,
    /// Decoded actions per state when acting (100).
    pub act_samples: usize,
    /// The perturbation actor's learning rate (default: `lr`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actor_lr: Option<f32>,
    /// The critics' learning rate (default: `lr`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critic_lr: Option<f32>,
    /// The VAE's learning rate (default: `lr`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vae_lr: Option<f32>,
    /// The actor's hidden widths (default 400-300).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actor_hidden: Option<Vec<usize>>,
    /// The critics' hidden widths (default 400-300).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critic_hidden: Option<Vec<usize>>,
    /// The VAE's hidden width, both layers of encoder and decoder (default 750).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vae_hidden: Option<usize>,
    /// Weight of the KL term against the reconstruction, both element means (default 0.5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vae_kl_weight: Option<f32>,
}

impl BcqParams {
    /// The learner's config: these hyperparameters with the batch split of a train stage
    /// (`imagined_per_100` of every 100 rows imagined; real rows ∝ return weight or uniform).
    pub fn to_config(&self, imagined_per_100: usize, weighted_real: bool) -> crate::agents::bcq::BcqConfig {
        let p = self.clone();
        crate::agents::bcq::BcqConfig {
            phi: p.phi,
            lambda: p.lambda,
            gamma: p.gamma,
            tau: p.tau,
            lr: p.lr,
            batch: p.batch,
            imagined_per_batch: crate::pipeline::stages::imagined_rows_of(p.batch, imagined_per_100),
            target_samples: p.target_samples,
            act_samples: p.act_samples,
            weighted_real,
            actor_lr: p.actor_lr,
            critic_lr: p.critic_lr,
            vae_lr: p.vae_lr,
            actor_hidden: p.actor_hidden,
            critic_hidden: p.critic_hidden,
            vae_hidden: p.vae_hidden,
            vae_kl_weight: p.vae_kl_weight,
        }
    }
}

impl Default for BcqParams {
    fn default() -> Self {
        let d = crate::agents::bcq::BcqConfig::default();
        BcqParams {
            phi: d.phi,
            lambda: d.lambda,
            gamma: d.gamma,
            tau: d.tau,
            lr: d.lr,
            batch: d.batch,
            target_samples: d.target_samples,
            act_samples: d.act_samples,
            actor_lr: d.actor_lr,
            critic_lr: d.critic_lr,
            vae_lr: d.vae_lr,
            actor_hidden: d.actor_hidden,
            critic_hidden: d.critic_hidden,
            vae_hidden: d.vae_hidden,
            vae_kl_weight: d.vae_kl_weight,
        }
    }
}

/// Hyperparameters of the learners (the `[learner.<name>]` tables).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct LearnerParams {
    /// BCQ, the learner of every method but BMIL.
    #[serde(default)]
    pub bcq: BcqParams,
    /// TD3+BC (sfujim/TD3_BC `main.py`).
    #[serde(default)]
    pub td3bc: crate::agents::td3bc::Td3BcConfig,
    /// IQL (ikostrikov/implicit_q_learning `configs/mujoco_config.py`).
    #[serde(default)]
    pub iql: crate::agents::iql::IqlConfig,
    /// Behaviour cloning, BMIL's learner (jypark0/bmil as CDG runs it).
    #[serde(default)]
    pub bc: crate::agents::bc::BcConfig,
}

impl LearnerParams {
    /// `algo`'s hyperparameters as its registry entry reads them (BCQ's without a batch split:
    /// [`PipelineConfig::bcq_config`] adds a cell's).
    pub fn json(&self, algo: Algo) -> serde_json::Value {
        let v = match algo {
            Algo::Td3bc => serde_json::to_value(&self.td3bc),
            Algo::Iql => serde_json::to_value(&self.iql),
            Algo::Bcq => serde_json::to_value(self.bcq.to_config(0, false)),
            Algo::Bc => serde_json::to_value(&self.bc),
        };
        // Plain structs of numbers: serialisation cannot fail.
        v.unwrap_or_else(|e| serde_json::json!({ "error": e.to_string() }))
    }

    /// The hyperparameters `cari train --learner-config FILE` reads: `[learner.<name>]` tables
    /// as in `pipelines/base.toml` (and nothing else), or the bare fields of `algo`'s table.
    /// What the file leaves out keeps its default; an unknown learner or field is refused,
    /// naming the file.
    pub fn from_file(path: &Path, algo: Algo) -> Result<LearnerParams> {
        let bad = |msg: String| Error::Config { file: path.into(), msg };
        let t = read_toml(path)?;
        let tables = match t.get("learner") {
            None => toml::Table::from_iter([(algo.as_str().to_string(), toml::Value::Table(t))]),
            Some(toml::Value::Table(l)) if t.len() == 1 => l.clone(),
            Some(toml::Value::Table(_)) => {
                let other: Vec<&str> = t.keys().map(String::as_str).filter(|k| *k != "learner").collect();
                return Err(bad(format!(
                    "a learner config holds [learner.<name>] tables only (or one learner's bare fields); \
                     it also has {}",
                    other.join(", ")
                )));
            }
            Some(v) => {
                return Err(bad(format!(
                    "`learner` must be a table of [learner.<name>] tables, not a {}",
                    v.type_str()
                )));
            }
        };
        let mut merged = toml::Table::try_from(LearnerParams::default()).map_err(|e| bad(e.to_string()))?;
        let known: Vec<String> = merged.keys().cloned().collect();
        if let Some(name) = tables.keys().find(|k| !known.contains(k)) {
            return Err(bad(format!("[learner.{name}]: no such learner (known: {})", known.join(", "))));
        }
        // One learner at a time over the defaults, so an error names the table it is in.
        let mut origins = Origins::new();
        let mut params = LearnerParams::default();
        for (name, v) in &tables {
            let over = toml::Table::from_iter([(name.clone(), v.clone())]);
            merge_from(&mut merged, over, &path.display().to_string(), "learner", &mut origins);
            params = toml::Value::Table(merged.clone())
                .try_into()
                .map_err(|e: toml::de::Error| bad(format!("[learner.{name}]: {}", e.message())))?;
        }
        // The ranges a cell's `[learner.*]` is held to (FIELD_RANGES), for what the file set.
        validate(&toml::Table::from_iter([("learner".to_string(), toml::Value::Table(tables))]), &origins)?;
        Ok(params)
    }
}

/// Settings of the `train` stage (the `[train]` table).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Real rows for BCQ.
    #[serde(default)]
    pub bcq_real_data: RealData,
    /// Learner.
    #[serde(default)]
    pub algo: Algo,
    /// Imagined rows per 100 of the learner's batch (ROMI: 10; CABI in CDG: real ratio 0.7 = 30).
    #[serde(default)]
    pub imagined_per_batch: Option<usize>,
    /// BC only: grow the trace length from 1 to the horizon over training (BMIL).
    #[serde(default)]
    pub trace_schedule: bool,
    /// Train another learner than the method's `algo` on the same D_total (`--learner`): its
    /// stage is `<method>/train-<learner>`, beside the method's own `<method>/train`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learner: Option<Algo>,
    /// Which score the cell reports besides final / last-3 / best: `final` (nothing more), or
    /// `best-reevaluated`: the best evaluation's checkpoint run again with `evaluate.episodes`
    /// fresh episodes after training (CDG's rule for ROMI, CARI and FOMI) →
    /// `reported_normalized_score` in the train manifest. Training itself is the same.
    #[serde(default, skip_serializing_if = "ReportRule::is_final")]
    pub report: ReportRule,
}

/// The score a cell reports ([`TrainConfig::report`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ReportRule {
    /// The final policy's evaluation (CDG's CABI: OfflineRL's `eval()` of the last policy).
    #[default]
    Final,
    /// The best checkpoint, evaluated again with fresh episodes.
    BestReevaluated,
}

impl ReportRule {
    fn is_final(&self) -> bool {
        *self == ReportRule::Final
    }
}

/// Compute budget of a profile (DESIGN.md §10).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BudgetConfig {
    /// Epoch cap of the dynamics ensemble (early stopping usually stops it first).
    pub model_epochs: usize,
    /// Cap on the dynamics model's training rows (0 = all).
    pub model_max_rows: usize,
    /// Gradient steps of the CVAE rollout policy (ROMI: 5e5).
    pub rollout_policy_steps: usize,
    /// The CVAE rollout policy's hidden width, where it is not ROMI's 750: the smoke profile
    /// narrows it, since a test checks that the stage runs, not what it learns.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rollout_policy_hidden: Option<usize>,
    /// Gradient steps of each DARA domain classifier.
    #[serde(default = "classifier_steps")]
    pub classifier_steps: usize,
    /// Rows of imagined data D_model (ROMI: 4e6).
    pub imagine_rows: usize,
    /// BCQ gradient steps (paper: 1e6).
    pub train_steps: usize,
    /// Evaluate every this many steps (CDG: 5e3).
    pub eval_every: usize,
}

fn classifier_steps() -> usize {
    10_000
}

/// The resolved config of one pipeline cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// Robot.
    pub env: EnvName,
    /// Dataset level.
    pub level: Level,
    /// Profile name (smoke/local/paper).
    pub profile: String,
    /// What the profile is for and what its scores compare with: `cari pipeline` prints it
    /// under the score, so a smoke run's number is not read as a result.
    #[serde(default)]
    pub profile_about: Option<String>,
    /// Seed of every random stream of the cell.
    pub seed: u64,
    /// Where run outputs go.
    pub runs_dir: PathBuf,
    /// Target (original dynamics) dataset.
    pub target: DatasetConfig,
    /// Source (shifted dynamics) dataset.
    pub source: DatasetConfig,
    /// Dataset sizes.
    pub data: DataConfig,
    /// Cross-domain mix.
    pub mix: MixConfig,
    /// Evaluation.
    pub evaluate: EvalConfig,
    /// Method name (a file under `pipelines/methods/`).
    pub method: String,
    /// Optional tag for variants of a method in one cell (the horizon ablation: `h3`); the
    /// method's stages then live in `<method>@<tag>/`.
    #[serde(default)]
    pub run_tag: Option<String>,
    /// The fidelity preset the config was resolved with (`pipelines/fidelity/<name>.toml`;
    /// `--fidelity`). Part of the cell's identity: a preset other than `paper-text` puts the
    /// method's stages in `<method>+<preset>/`, so presets live side by side.
    #[serde(default = "paper_text")]
    pub fidelity: String,
    /// The dynamics model the method fits, if any (plain BCQ fits none).
    #[serde(default)]
    pub model: Option<MethodModel>,
    /// Rollout policy per robot (methods with a model).
    #[serde(default)]
    pub rollout_policy: Option<RolloutPolicyConfig>,
    /// Imagination (methods with a model).
    #[serde(default)]
    pub imagine: Option<MethodImagine>,
    /// CABI's double check (CABI only).
    #[serde(default)]
    pub cabi: Option<CabiConfig>,
    /// DARA's reward correction (DARA only).
    #[serde(default)]
    pub dara: Option<DaraConfig>,
    /// BMIL's backward model and traces (BMIL only; it has no `[model]`).
    #[serde(default)]
    pub bmil: Option<BmilConfig>,
    /// Training settings.
    #[serde(default)]
    pub train: TrainConfig,
    /// Hyperparameters of TD3+BC and IQL.
    #[serde(default)]
    pub learner: LearnerParams,
    /// Where the train stage's learner, the dynamics-model fits and the CVAE rollout-policy fits
    /// run (`--device`): `cpu`, or `gpu` (issue 26: learners `bcq`, `td3bc` and `bc`; `iql` is
    /// refused when the config is read). The adapter becomes part of those stages' keys, so CPU
    /// and GPU results never stand in for each other; imagination and evaluation's episodes
    /// stay on the CPU.
    #[serde(default, skip_serializing_if = "crate::nn::Device::is_cpu")]
    pub device: crate::nn::Device,
    /// The robustness stage over unseen dynamics, when `robustness.grid` is set.
    #[serde(default)]
    pub robustness: RobustnessConfig,
    /// Compute budget.
    pub budget: BudgetConfig,
}

/// A train stage's dir name: `train` for the method's own learner (`None`), `train-<learner>`
/// for another one, so both live in one cell and share its imagination. Records and the
/// report name cells the same way.
pub fn train_dir_of(learner: Option<&str>) -> String {
    learner.map_or_else(|| "train".into(), |l| format!("train-{l}"))
}

/// The learner a train stage dir name names (`train-td3bc` → `td3bc`; `train`: the method's own).
pub fn learner_of_train_dir(train_dir: &str) -> Option<&str> {
    train_dir.strip_prefix("train-")
}

/// The robustness stage's dir beside a train stage's: `train` → `robustness`,
/// `train-<learner>` → `robustness-<learner>`.
pub fn robustness_dir_of(train_dir: &str) -> String {
    match learner_of_train_dir(train_dir) {
        Some(l) => format!("robustness-{l}"),
        None => "robustness".into(),
    }
}

/// The fidelity preset of today's setting (the paper's text), whose cells keep plain paths.
pub const PAPER_TEXT: &str = "paper-text";

/// The preset `cari pipeline`, `status` and `study` use when none is named: the protocol of
/// the paper's code, which produced its Table 1 (issue 28). A [`ConfigRequest`] without one
/// resolves to [`PAPER_TEXT`], the base layers alone.
pub const DEFAULT_FIDELITY: &str = "cdg";

fn paper_text() -> String {
    PAPER_TEXT.into()
}

impl PipelineConfig {
    /// The method's stage dir name inside the cell: `<method>[+<fidelity>][@<tag>]`
    /// (the fidelity part only for presets other than `paper-text`).
    pub fn method_dir(&self) -> String {
        let mut d = self.method.clone();
        if self.fidelity != PAPER_TEXT {
            d = format!("{d}+{}", self.fidelity);
        }
        let tags: Vec<String> = self.run_tag.iter().cloned().chain(self.source_tag()).collect();
        if tags.is_empty() { d } else { format!("{d}@{}", tags.join(".")) }
    }

    /// Several source dynamics (`source.shifts`): `src-<label>-<label>…`, which the mix, every
    /// stage fitted on it and the method's dir carry, so such a cell lives beside the
    /// one-source cell of its variant instead of overwriting it.
    pub fn source_tag(&self) -> Option<String> {
        if self.source.shifts.is_empty() {
            return None;
        }
        let labels: Vec<String> = self.source.shifts.iter().map(|d| d.label()).collect();
        Some(format!("src-{}", labels.join("-")))
    }

    /// Whether the mix keeps both ends of the target dataset (medium-expert under
    /// `mix.medium_expert = "both-ends"`).
    pub fn mix_both_ends(&self) -> bool {
        self.level == Level::MediumExpert && self.mix.medium_expert == MediumExpertMix::BothEnds
    }

    /// Suffix of the stage names that read the mix: `-first` for a medium-expert mix of the
    /// first rows only, so both mixes (and what is fitted on them) live side by side in a cell.
    pub fn mix_tag(&self) -> String {
        let first = if self.level == Level::MediumExpert && !self.mix_both_ends() { "-first" } else { "" };
        match self.source_tag() {
            Some(t) => format!("{first}@{t}"),
            None => first.to_string(),
        }
    }

    /// Imagined rows per 100 of a learner's batch: `train.imagined_per_batch` (ROMI's 10 by
    /// default), none for methods without a model.
    pub fn imagined_per_100(&self) -> usize {
        match self.imagine_config() {
            Some(_) => {
                self.train.imagined_per_batch.unwrap_or(crate::agents::bcq::BcqConfig::default().imagined_per_batch)
            }
            None => 0,
        }
    }

    /// BCQ's hyperparameters from `[learner.bcq]`, its batch split by `train.imagined_per_batch`.
    pub fn bcq_config(&self) -> crate::agents::bcq::BcqConfig {
        // ROMI samples real rows with the same return weights as its rollout starts.
        let weighted_real = self.imagine_config().is_some_and(|i| i.weighted_starts);
        self.learner.bcq.to_config(self.imagined_per_100(), weighted_real)
    }
    /// The learner of the train stage: `train.learner`, else the method's `train.algo`.
    pub fn learner(&self) -> Algo {
        self.train.learner.unwrap_or(self.train.algo)
    }

    /// The train stage's dir name ([`train_dir_of`]): the method's own learner, or another.
    pub fn train_dir_name(&self) -> String {
        train_dir_of(self.train.learner.filter(|l| *l != self.train.algo).map(Algo::as_str))
    }

    /// The robustness stage's dir name ([`robustness_dir_of`] its train stage's).
    pub fn robustness_dir_name(&self) -> String {
        robustness_dir_of(&self.train_dir_name())
    }

    /// Training budget.
    pub fn train_budget(&self) -> crate::agents::train::TrainBudget {
        // BMIL's own epoch count, when set, can only shorten the profile's run.
        let own =
            self.bmil.as_ref().and_then(|b| Some(b.epochs? * b.epoch_steps)).filter(|_| self.learner() == Algo::Bc);
        crate::agents::train::TrainBudget {
            steps: own.map_or(self.budget.train_steps, |s| s.min(self.budget.train_steps)),
            eval_every: self.budget.eval_every,
            eval_episodes: self.evaluate.episodes,
            reevaluate_best: (self.train.report == ReportRule::BestReevaluated).then_some(self.evaluate.episodes),
        }
    }

    /// The `imagine` stage config, if the method imagines.
    pub fn imagine_config(&self) -> Option<crate::imagine::ImagineConfig> {
        if self.model.is_none() && self.bmil.is_none() {
            return None;
        }
        let im = self.imagine.as_ref()?;
        Some(crate::imagine::ImagineConfig {
            horizon: im.horizon.get(self.env),
            chunk: im.chunk,
            target_rows: self.budget.imagine_rows,
            weighted_starts: im.weighted_starts,
            clip_obs: im.clip_obs,
            data_range_margin: im.data_range_margin,
            terminal_step: im.terminal_step,
            reverse_from_state: im.reverse_start == ReverseStart::State,
        })
    }

    /// The CVAE config when this cell's method uses a CVAE rollout policy.
    pub fn cvae_config(&self) -> Option<crate::models::cvae::CvaeConfig> {
        let rp = self.rollout_policy.as_ref()?;
        let kind = match self.env {
            crate::envs::EnvName::Hopper => rp.hopper,
            crate::envs::EnvName::Walker2d => rp.walker2d,
        };
        self.model.as_ref()?;
        let d = crate::models::cvae::CvaeConfig::default();
        (kind == RolloutPolicyKind::Cvae).then(|| crate::models::cvae::CvaeConfig {
            steps: rp.steps.unwrap_or(self.budget.rollout_policy_steps),
            batch: rp.batch.unwrap_or(d.batch),
            hidden: self.budget.rollout_policy_hidden.unwrap_or(d.hidden),
            ..d
        })
    }

    /// The models a method fits: its `[model]`, and for CABI the same in the other direction too.
    pub fn model_configs(&self) -> Vec<crate::models::fit::ModelConfig> {
        use crate::models::fit::Direction;
        let Some(mc) = self.model_config() else { return vec![] };
        if self.cabi.is_none() {
            return vec![mc];
        }
        let other = match mc.direction {
            Direction::Forward => Direction::Reverse,
            Direction::Reverse => Direction::Forward,
        };
        let mut b = mc.clone();
        b.direction = other;
        vec![mc, b]
    }

    /// The `fit-bmil-backward` stage config (BMIL only).
    pub fn bmil_model_config(&self) -> Option<crate::models::bmil::BmilModelConfig> {
        let b = self.bmil.as_ref()?;
        Some(crate::models::bmil::BmilModelConfig {
            max_epochs: self.budget.model_epochs,
            holdout_last_batch: b.holdout_last_batch,
            ..Default::default()
        })
    }

    /// BMIL's per-epoch refit, when `[bmil] refit_every_epoch` asks for it: the train stage's
    /// model, trace and epoch settings.
    pub fn bmil_refit(&self) -> Option<crate::agents::refit::RefitConfig> {
        let b = self.bmil.as_ref().filter(|b| b.refit_every_epoch)?;
        let imagine = self.imagine_config()?;
        Some(crate::agents::refit::RefitConfig {
            model: self.bmil_model_config()?,
            epoch_steps: b.epoch_steps,
            noise_scale: b.noise_scale,
            max_trace: imagine.horizon,
            schedule: self.train.trace_schedule,
            chunk: imagine.chunk,
        })
    }

    /// The `fit-model` stage config, if the method fits a model.
    pub fn model_config(&self) -> Option<crate::models::fit::ModelConfig> {
        self.model.as_ref().map(|m| crate::models::fit::ModelConfig {
            hidden: m.hidden,
            direction: m.direction,
            context: m.context,
            exclude_terminals: m.exclude_terminals,
            members: m.members.unwrap_or(crate::models::fit::MEMBERS),
            elites: m.elites.unwrap_or(crate::models::fit::ELITES),
            max_epochs: m.epochs.map_or(self.budget.model_epochs, |e| e.min(self.budget.model_epochs)),
            recipe: m.recipe,
            fixed_epochs: m.epochs.is_some(),
            max_rows: self.budget.model_max_rows,
            // Set by the plan (graph::plan), which looks the adapter up.
            device: None,
        })
    }
}

fn read_toml(path: &Path) -> Result<toml::Table> {
    let s = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    toml::from_str(&s).map_err(|e| Error::Config { file: path.into(), msg: e.to_string() })
}

/// Where each leaf of a resolved config was set last: dotted key → a file path or `--set K=V`.
pub type Origins = std::collections::BTreeMap<String, String>;

/// The fields that take a value per robot ([`PerEnv`]): one value there is both robots'
/// (`--set imagine.horizon=3`), expanded as it is merged, so that ranges, origins and the
/// saved config see `hopper` and `walker2d` as if the table had been written.
const PER_ENV: &[&str] = &["imagine.horizon"];

/// Deep-merges `over` into `base` (tables merge, everything else replaces), remembering in
/// `origins` that every leaf of `over` came from `origin`.
fn merge_from(base: &mut toml::Table, over: toml::Table, origin: &str, prefix: &str, origins: &mut Origins) {
    for (k, v) in over {
        let path = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        let v = match v {
            v if PER_ENV.contains(&path.as_str()) && !v.is_table() => {
                toml::Value::Table(["hopper", "walker2d"].iter().map(|r| (r.to_string(), v.clone())).collect())
            }
            v => v,
        };
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_from(b, o, origin, &path, origins),
            (_, v) => {
                // A replaced subtree forgets where its old leaves came from.
                origins.retain(|p, _| !(p == &path || p.starts_with(&format!("{path}."))));
                note_leaves(&path, &v, origin, origins);
                base.insert(k, v);
            }
        }
    }
}

fn note_leaves(path: &str, v: &toml::Value, origin: &str, origins: &mut Origins) {
    match v {
        toml::Value::Table(t) => {
            for (k, x) in t {
                note_leaves(&format!("{path}.{k}"), x, origin, origins);
            }
        }
        _ => {
            origins.insert(path.to_string(), origin.to_string());
        }
    }
}

/// The largest count any config field takes: far past the paper's budget (1e6 BCQ steps, 2e6
/// D4RL rows, 4e6 imagined rows), and small enough that no size computed from it overflows.
pub const MAX_COUNT: i64 = 1_000_000_000;

/// The largest batch any stage draws (the ensemble's and CABI's CVAE batch, 256): a dataset
/// smaller than that cannot fill one.
pub const MIN_ROWS: i64 = 256;

/// The allowed values of one numeric config field.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Range {
    /// An integer in `min..=max`.
    Int {
        /// Smallest allowed.
        min: i64,
        /// Largest allowed.
        max: i64,
    },
    /// 0 (the field's "none" / "all") or an integer in `min..=max`.
    ZeroOrInt {
        /// Smallest allowed other than 0.
        min: i64,
        /// Largest allowed.
        max: i64,
    },
    /// A non-empty list of integers, each in `min..=max` (hidden widths).
    IntList {
        /// Smallest allowed element.
        min: i64,
        /// Largest allowed element.
        max: i64,
    },
    /// A finite number (an integer is taken as one) between `min` and `max`; `open_min`
    /// excludes `min` itself.
    Float {
        /// Lower bound.
        min: f64,
        /// Whether the lower bound itself is excluded.
        open_min: bool,
        /// Upper bound (included).
        max: f64,
    },
}

impl Range {
    /// Whether `v` is allowed; `Err` says what was expected.
    pub fn check(&self, v: &toml::Value) -> std::result::Result<(), String> {
        let shown = |v: &toml::Value| match v {
            toml::Value::String(s) => format!("the string {s:?}"),
            toml::Value::Table(_) => "a table".into(),
            toml::Value::Array(_) => "an array".into(),
            other => other.to_string(),
        };
        match *self {
            Range::Int { min, max } | Range::ZeroOrInt { min, max } => {
                let zero_ok = matches!(self, Range::ZeroOrInt { .. });
                let want = if zero_ok {
                    format!("0 or an integer from {min} to {max}")
                } else {
                    format!("an integer from {min} to {max}")
                };
                match v {
                    toml::Value::Integer(i) if (*i == 0 && zero_ok) || (min..=max).contains(i) => Ok(()),
                    other => Err(format!("expected {want}, got {}", shown(other))),
                }
            }
            Range::IntList { min, max } => match v {
                toml::Value::Array(a) if !a.is_empty() => {
                    for x in a {
                        Range::Int { min, max }.check(x).map_err(|e| format!("in the list: {e}"))?;
                    }
                    Ok(())
                }
                other => {
                    Err(format!("expected a non-empty list of integers from {min} to {max}, got {}", shown(other)))
                }
            },
            Range::Float { min, open_min, max } => {
                let x = match v {
                    toml::Value::Float(f) => *f,
                    toml::Value::Integer(i) => *i as f64,
                    other => return Err(format!("expected a number, got {}", shown(other))),
                };
                let lo = if open_min { x > min } else { x >= min };
                if x.is_finite() && lo && x <= max {
                    Ok(())
                } else {
                    let b = if open_min { "(" } else { "[" };
                    Err(format!("expected a finite number in {b}{min}, {max}], got {}", shown(v)))
                }
            }
        }
    }
}

const fn count() -> Range {
    Range::Int { min: 1, max: MAX_COUNT }
}
const fn rows() -> Range {
    Range::Int { min: MIN_ROWS, max: MAX_COUNT }
}
const fn width() -> Range {
    Range::Int { min: 1, max: 65_536 }
}
const fn weight() -> Range {
    Range::Float { min: 0.0, open_min: false, max: 1e6 }
}
const fn fraction() -> Range {
    Range::Float { min: 0.0, open_min: true, max: 1.0 }
}
/// A learning rate: positive, and below 1 (above it Adam only diverges).
const fn rate() -> Range {
    Range::Float { min: 0.0, open_min: true, max: 1.0 }
}

/// Every numeric field of the resolved config with its allowed values (`*` matches any key of
/// a table: the bodies of a dynamics shift). Checked on the merged table before it is read
/// into [`PipelineConfig`], so a bad value is named with the file or `--set` that gave it and
/// nothing runs. A new numeric field needs a line here: `tests/config.rs` fails on one without.
pub const FIELD_RANGES: &[(&str, Range)] = &[
    ("seed", Range::Int { min: 0, max: i64::MAX }),
    ("data.target_rows", rows()),
    ("data.source_rows", rows()),
    ("mix.target_fraction", fraction()),
    ("evaluate.episodes", Range::Int { min: 1, max: 1_000_000 }),
    ("robustness.episodes", Range::Int { min: 1, max: 1_000_000 }),
    ("model.hidden", width()),
    ("model.members", Range::Int { min: 1, max: 64 }),
    ("model.elites", Range::Int { min: 1, max: 64 }),
    ("model.epochs", count()),
    ("rollout_policy.steps", count()),
    ("rollout_policy.batch", Range::Int { min: 1, max: 65_536 }),
    // A horizon past the 1000-step time limit cannot be reached by any episode.
    ("imagine.horizon.hopper", Range::Int { min: 1, max: 1000 }),
    ("imagine.horizon.walker2d", Range::Int { min: 1, max: 1000 }),
    ("imagine.chunk", count()),
    ("imagine.data_range_margin", Range::Float { min: 0.0, open_min: false, max: 1e6 }),
    ("cabi.top_k", fraction()),
    ("cabi.reward_penalty", weight()),
    ("bmil.noise_scale", weight()),
    ("bmil.epoch_steps", count()),
    ("bmil.epochs", count()),
    ("dara.eta", weight()),
    ("dara.clip", Range::Float { min: 0.0, open_min: true, max: 1e6 }),
    ("dara.noise_std", weight()),
    ("dara.hidden", width()),
    // Per 100 rows of the learner's batch; 0 trains on real rows only.
    ("train.imagined_per_batch", Range::Int { min: 0, max: 100 }),
    ("budget.model_epochs", count()),
    ("budget.model_max_rows", Range::ZeroOrInt { min: MIN_ROWS, max: MAX_COUNT }),
    ("budget.rollout_policy_steps", count()),
    ("budget.rollout_policy_hidden", width()),
    ("budget.classifier_steps", count()),
    ("budget.imagine_rows", count()),
    ("budget.train_steps", count()),
    ("budget.eval_every", count()),
    ("learner.bcq.phi", weight()),
    ("learner.bcq.lambda", Range::Float { min: 0.0, open_min: false, max: 1.0 }),
    ("learner.bcq.gamma", fraction()),
    ("learner.bcq.tau", fraction()),
    ("learner.bcq.lr", rate()),
    ("learner.bcq.batch", Range::Int { min: 1, max: 65_536 }),
    ("learner.bcq.target_samples", Range::Int { min: 1, max: 10_000 }),
    ("learner.bcq.act_samples", Range::Int { min: 1, max: 10_000 }),
    ("learner.bcq.actor_lr", rate()),
    ("learner.bcq.critic_lr", rate()),
    ("learner.bcq.vae_lr", rate()),
    ("learner.bcq.actor_hidden", Range::IntList { min: 1, max: 65_536 }),
    ("learner.bcq.critic_hidden", Range::IntList { min: 1, max: 65_536 }),
    ("learner.bcq.vae_hidden", width()),
    ("learner.bcq.vae_kl_weight", weight()),
    ("learner.td3bc.alpha", weight()),
    ("learner.td3bc.gamma", fraction()),
    ("learner.td3bc.tau", fraction()),
    ("learner.td3bc.policy_noise", weight()),
    ("learner.td3bc.noise_clip", weight()),
    ("learner.td3bc.policy_freq", Range::Int { min: 1, max: 1000 }),
    ("learner.td3bc.actor_lr", rate()),
    ("learner.td3bc.critic_lr", rate()),
    ("learner.td3bc.hidden", Range::IntList { min: 1, max: 65_536 }),
    ("learner.td3bc.batch", Range::Int { min: 1, max: 65_536 }),
    ("learner.iql.expectile", Range::Float { min: 0.0, open_min: true, max: 1.0 }),
    ("learner.iql.temperature", weight()),
    ("learner.iql.max_weight", Range::Float { min: 0.0, open_min: true, max: 1e6 }),
    ("learner.iql.gamma", fraction()),
    ("learner.iql.tau", fraction()),
    ("learner.iql.actor_lr", rate()),
    ("learner.iql.critic_lr", rate()),
    ("learner.iql.value_lr", rate()),
    ("learner.iql.hidden", Range::IntList { min: 1, max: 65_536 }),
    ("learner.iql.batch", Range::Int { min: 1, max: 65_536 }),
    ("learner.bc.hidden", Range::IntList { min: 1, max: 65_536 }),
    ("learner.bc.lr", rate()),
    ("learner.bc.batch", Range::Int { min: 1, max: 65_536 }),
    ("learner.bc.demo_ratio", Range::Float { min: 0.0, open_min: true, max: 1.0 }),
    ("target.dynamics.body_mass.*", Range::Float { min: 0.0, open_min: true, max: 1000.0 }),
    ("source.dynamics.body_mass.*", Range::Float { min: 0.0, open_min: true, max: 1000.0 }),
];

/// The rule of a dotted key, if it has one.
pub fn field_range(path: &str) -> Option<Range> {
    FIELD_RANGES.iter().find(|(p, _)| pattern_matches(p, path)).map(|(_, r)| *r)
}

fn pattern_matches(pattern: &str, path: &str) -> bool {
    let (a, b): (Vec<&str>, Vec<&str>) = (pattern.split('.').collect(), path.split('.').collect());
    a.len() == b.len() && a.iter().zip(&b).all(|(x, y)| *x == "*" || x == y)
}

/// Every leaf of a table as (dotted key, value).
pub fn leaves(t: &toml::Table) -> Vec<(String, toml::Value)> {
    fn walk(prefix: &str, t: &toml::Table, out: &mut Vec<(String, toml::Value)>) {
        for (k, v) in t {
            let p = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
            match v {
                toml::Value::Table(s) => walk(&p, s, out),
                other => out.push((p, other.clone())),
            }
        }
    }
    let mut out = Vec::new();
    walk("", t, &mut out);
    out
}

fn value_at<'a>(t: &'a toml::Table, path: &str) -> Option<&'a toml::Value> {
    let (parents, leaf) = path.rsplit_once('.').map_or(("", path), |(p, l)| (p, l));
    let mut cur = t;
    for p in parents.split('.').filter(|p| !p.is_empty()) {
        cur = cur.get(p)?.as_table()?;
    }
    cur.get(leaf)
}

fn int_at(t: &toml::Table, path: &str) -> Option<i64> {
    value_at(t, path)?.as_integer()
}

fn float_at(t: &toml::Table, path: &str) -> Option<f64> {
    match value_at(t, path)? {
        toml::Value::Float(f) => Some(*f),
        toml::Value::Integer(i) => Some(*i as f64),
        _ => None,
    }
}

/// Checks every numeric field of a merged config against [`FIELD_RANGES`], then the rules
/// that tie fields together. The error names the field, the value, what was expected and the
/// file or `--set` that set it.
pub fn validate(t: &toml::Table, origins: &Origins) -> Result<()> {
    let from = |p: &str| origins.get(p).cloned().unwrap_or_else(|| "the resolved config".into());
    let bad = |p: &str, msg: String| Error::Config { file: PathBuf::from(from(p)), msg: format!("`{p}`: {msg}") };
    for (path, v) in leaves(t) {
        if let Some(r) = field_range(&path) {
            r.check(&v).map_err(|m| bad(&path, m))?;
        }
    }
    // Fields checked one by one above; now the ones that only make sense together.
    let both = |a: &str, b: &str, msg: String| Error::Config {
        file: PathBuf::from(from(a)),
        msg: format!("`{a}` and `{b}` (from {}): {msg}", from(b)),
    };
    if let (Some(every), Some(steps)) = (int_at(t, "budget.eval_every"), int_at(t, "budget.train_steps"))
        && every > steps
    {
        return Err(both(
            "budget.eval_every",
            "budget.train_steps",
            format!(
                "every {every} steps of a {steps}-step run is only the final evaluation; \
                 need eval_every <= train_steps (= train_steps to evaluate once, at the end)"
            ),
        ));
    }
    if let Some(d) = value_at(t, "device") {
        check_device(d, t).map_err(|m| bad("device", m))?;
    }
    let members = int_at(t, "model.members").unwrap_or(crate::models::fit::MEMBERS as i64);
    if let Some(elites) = int_at(t, "model.elites")
        && elites > members
    {
        return Err(both(
            "model.elites",
            "model.members",
            format!("{elites} elites of a {members}-member ensemble: need elites <= members"),
        ));
    }
    if value_at(t, "model.recipe").and_then(|v| v.as_str()) == Some("offlinerl") {
        if let Some(c) = value_at(t, "model.context").and_then(|v| v.as_str())
            && c != "none"
        {
            return Err(both(
                "model.recipe",
                "model.context",
                format!("\"offlinerl\" (OfflineRL's ensemble) has no context head; got context \"{c}\", need \"none\""),
            ));
        }
        if value_at(t, "device").and_then(|v| v.as_str()) == Some("gpu") {
            return Err(both(
                "model.recipe",
                "device",
                "the \"offlinerl\" ensemble fits on the CPU only; drop `device = \"gpu\"` for this method".into(),
            ));
        }
    }
    if let (Some(rows), Some(f)) = (int_at(t, "data.target_rows"), float_at(t, "mix.target_fraction"))
        && ((rows as f64) * f).floor() < 1.0
    {
        return Err(both(
            "mix.target_fraction",
            "data.target_rows",
            format!("{f} of {rows} target rows keeps no target row in the mix"),
        ));
    }
    Ok(())
}

/// Learners with a GPU implementation (issue 26's backend): all four registered ones; a new
/// learner joins when it implements `Learner::use_gpu`.
const GPU_LEARNERS: [Algo; 4] = [Algo::Bcq, Algo::Bc, Algo::Td3bc, Algo::Iql];

/// Whether `learner` (a registry name) has a GPU step: the one rule behind `device = "gpu"`
/// in a config, a planned cell and `cari train --device gpu`; the refusal names the learner
/// and those that have one.
pub fn gpu_learner(learner: &str) -> std::result::Result<(), String> {
    if GPU_LEARNERS.iter().any(|a| a.as_str() == learner) {
        return Ok(());
    }
    Err(format!(
        "the train stage's learner is `{learner}`, which runs on the CPU only so far; on the GPU: {}",
        GPU_LEARNERS.map(|a| a.as_str()).join(", ")
    ))
}

/// `device = "gpu"` needs a binary with the GPU backend and a learner that has a GPU step.
fn check_device(d: &toml::Value, t: &toml::Table) -> std::result::Result<(), String> {
    if d.as_str() != Some("gpu") {
        return Ok(()); // `cpu`, or a value the typed parse refuses with serde's message.
    }
    if !cfg!(feature = "gpu") {
        return Err(
            "\"gpu\": this binary was built without the GPU backend (`--features gpu`; `make build` has it)".into()
        );
    }
    let learner = value_at(t, "train.learner").or_else(|| value_at(t, "train.algo")).and_then(|v| v.as_str());
    let learner = learner.unwrap_or(Algo::default().as_str());
    gpu_learner(learner).map_err(|m| format!("\"gpu\": {m} (`--learner bcq`, `bc` or `td3bc`)"))
}

/// The top-level tables that make a method what it is (its imagination or relabelling).
pub const METHOD_SECTIONS: [&str; 6] = ["model", "rollout_policy", "imagine", "cabi", "bmil", "dara"];

/// Who a method section belongs to, for the error that refuses adding it.
fn section_owner(k: &str) -> &'static str {
    match k {
        "cabi" => "`[cabi]` is CABI's: use --method cabi",
        "bmil" => "`[bmil]` is BMIL's: use --method bmil",
        "dara" => "`[dara]` is DARA's: use --method dara",
        _ => "copy the method file under pipelines/methods/ with the section added, and run that method",
    }
}

/// The combinations of sections a method file may have: a dynamics model with its imagination
/// (ROMI, CARI, FOMI; CABI adds `[cabi]`), BMIL's own backward model with its traces, DARA's
/// relabelling alone, or none (plain BCQ). Anything else would plan stages that nothing reads.
fn check_method_shape(sections: &[&str], file: &Path) -> Result<()> {
    let has = |k: &str| sections.contains(&k);
    let bad = |msg: &str| Err(Error::Config { file: file.to_path_buf(), msg: msg.to_string() });
    if has("bmil") && (has("model") || has("cabi")) {
        return bad("`[bmil]` with `[model]`/`[cabi]`: BMIL fits its own backward model; a method is one of them");
    }
    if has("dara") && (has("model") || has("imagine") || has("bmil") || has("cabi") || has("rollout_policy")) {
        return bad(
            "`[dara]` relabels the mix and imagines nothing: it takes no `[model]`, `[imagine]`, `[bmil]`, `[cabi]` or `[rollout_policy]`",
        );
    }
    if (has("cabi") || has("rollout_policy")) && !has("model") {
        return bad("`[cabi]`/`[rollout_policy]` need the `[model]` they roll out");
    }
    if has("model") != has("imagine") && !has("bmil") {
        return bad("`[model]` and `[imagine]` go together: a model is fitted to imagine with it");
    }
    if has("bmil") && !has("imagine") {
        return bad("`[bmil]` needs `[imagine]` (its trace horizon and chunk)");
    }
    Ok(())
}

/// `data.target_rows` / `data.source_rows = "d4rl"` (the `paper` profile): D4RL v0's row count
/// for the variant's robot and level (`behavior::D4RL_V0`), so medium-replay has 200 919 /
/// 100 930 rows and medium-expert 1.2 M / 2 M, as the datasets CDG trains on. The source side
/// takes the target's count: DARA's source datasets follow D4RL's protocol, and their sizes
/// are not published (`../shared/research/anchors.md` §1.2).
fn d4rl_rows(t: &mut toml::Table, origins: &mut Origins) -> Result<()> {
    // Deserialising the config names a missing or unknown robot.
    let Some(Ok(env)) = t.get("env").and_then(|v| v.as_str()).map(crate::envs::EnvName::parse) else {
        return Ok(());
    };
    let level = t.get("level").and_then(|v| v.as_str()).unwrap_or_default().to_string();
    let Some(toml::Value::Table(data)) = t.get_mut("data") else { return Ok(()) };
    for key in ["target_rows", "source_rows"] {
        let path = format!("data.{key}");
        let from = origins.get(&path).cloned().unwrap_or_else(|| "the resolved config".into());
        match data.get(key).and_then(|v| v.as_str()) {
            None => continue,
            Some("d4rl") => {}
            Some(other) => {
                return Err(Error::Config {
                    file: from.into(),
                    msg: format!(
                        "`{path}`: expected an integer from 1 to {MAX_COUNT}, or \"d4rl\" (D4RL v0's size for the \
                         variant), got the string {other:?}"
                    ),
                });
            }
        }
        let d = crate::behavior::d4rl_v0(env, &level).ok_or_else(|| Error::Config {
            file: from.clone().into(),
            msg: format!("`{path}` = \"d4rl\": D4RL v0 has no {}-{level} dataset to take its size from", env.as_str()),
        })?;
        data.insert(key.into(), toml::Value::Integer(d.rows as i64));
        origins.insert(path, format!("{from} (D4RL v0 {}-{level}: {} rows)", env.as_str(), d.rows));
    }
    Ok(())
}

/// Parses `a.b.c=value` (value as TOML, else a string) into a nested table.
pub fn parse_override(s: &str) -> Result<toml::Table> {
    let (key, val) = s.split_once('=').ok_or_else(|| Error::Invalid(format!("--set `{s}`: expected KEY=VALUE")))?;
    if key.trim().split('.').any(|p| p.trim().is_empty()) {
        return Err(Error::Invalid(format!(
            "--set `{s}`: expected KEY=VALUE with a dotted key of non-empty parts (`budget.train_steps=1000`)"
        )));
    }
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {val}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(val.to_string()));
    let mut t = toml::Table::new();
    let parts: Vec<&str> = key.trim().split('.').collect();
    let mut cur = &mut t;
    for (i, p) in parts.iter().enumerate() {
        if i + 1 == parts.len() {
            cur.insert(p.to_string(), value.clone());
        } else {
            cur = cur
                .entry(p.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .expect("fresh table");
        }
    }
    Ok(t)
}

/// Where the config files are, and which to merge.
#[derive(Debug, Clone)]
pub struct ConfigRequest {
    /// The `pipelines/` directory.
    pub dir: PathBuf,
    /// `<env>-<level>`, e.g. `hopper-medium`.
    pub env: String,
    /// `smoke`, `local` or `paper`.
    pub profile: String,
    /// Method, e.g. `cari` (a file under `pipelines/methods/`).
    pub method: String,
    /// Seed.
    pub seed: u64,
    /// `KEY=VALUE` overrides.
    pub overrides: Vec<String>,
    /// Fidelity preset (a file under `pipelines/fidelity/`); `None`: `paper-text`.
    pub fidelity: Option<String>,
}

/// What a fidelity preset changes in a cell's merged config against `paper-text`: one
/// `key = value (paper-text: value)` line per changed leaf (`cari status` prints them).
pub fn fidelity_changes(req: &ConfigRequest) -> Result<Vec<String>> {
    use std::collections::BTreeMap;
    fn leaves(prefix: &str, v: &toml::Value, out: &mut BTreeMap<String, String>) {
        match v {
            toml::Value::Table(t) => {
                for (k, v) in t {
                    leaves(&if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, v, out);
                }
            }
            other => {
                out.insert(prefix.to_string(), other.to_string());
            }
        }
    }
    let (_, with) = resolve(req)?;
    let (_, without) = resolve(&ConfigRequest { fidelity: None, ..req.clone() })?;
    let (mut a, mut b) = (BTreeMap::new(), BTreeMap::new());
    leaves("", &toml::Value::Table(with), &mut a);
    leaves("", &toml::Value::Table(without), &mut b);
    Ok(a.iter()
        .filter(|(k, v)| k.as_str() != "fidelity" && b.get(*k) != Some(*v))
        .map(|(k, v)| format!("{k} = {v} ({PAPER_TEXT}: {})", b.get(k).map_or("unset", |s| s.as_str())))
        .collect())
}

/// "no such `what`" for a missing config `file`, listing the `.toml` names beside it.
fn no_such(file: &Path, what: &str) -> Error {
    let dir = file.parent().expect("has parent");
    let mut avail: Vec<String> = std::fs::read_dir(dir)
        .map(|r| r.filter_map(|e| e.ok()?.file_name().to_str()?.strip_suffix(".toml").map(String::from)).collect())
        .unwrap_or_default();
    avail.sort();
    Error::Config { file: file.to_path_buf(), msg: format!("no such {what}; available: {}", avail.join(", ")) }
}

/// Merges and checks the config; returns it with the merged table (for saving). Order:
/// base < env < profile < method < fidelity preset (its common keys, then its
/// `[method.<method>]` table) < the profile's `[pin]` table < `--seed` < `--set`.
pub fn resolve(req: &ConfigRequest) -> Result<(PipelineConfig, toml::Table)> {
    let mut t = toml::Table::new();
    let env_file = req.dir.join("envs").join(format!("{}.toml", req.env));
    let prof_file = req.dir.join("profiles").join(format!("{}.toml", req.profile));
    let method_file = req.dir.join("methods").join(format!("{}.toml", req.method));
    if !req.dir.is_dir() {
        return Err(Error::Config {
            file: req.dir.clone(),
            msg: "config directory not found (run from the repository root, or pass --config-dir)".into(),
        });
    }
    for (f, what) in [(&env_file, "env variant"), (&prof_file, "profile"), (&method_file, "method")] {
        if !f.is_file() {
            return Err(no_such(f, what));
        }
    }
    let base = req.dir.join("base.toml");
    let mut last = base.clone();
    let mut origins = Origins::new();
    if base.is_file() {
        merge_from(&mut t, read_toml(&base)?, &base.display().to_string(), "", &mut origins);
    }
    let mut pin = toml::Table::new();
    for f in [&env_file, &prof_file, &method_file] {
        let mut layer = read_toml(f)?;
        if f == &prof_file {
            match layer.remove("pin") {
                None => {}
                Some(toml::Value::Table(p)) => pin = p,
                Some(_) => {
                    return Err(Error::Config {
                        file: f.clone(),
                        msg: "`pin`: expected a table `[pin.<section>]` of keys the profile sets over the \
                              method and fidelity layers"
                            .into(),
                    });
                }
            }
        }
        merge_from(&mut t, layer, &f.display().to_string(), "", &mut origins);
        last = f.clone();
    }
    // A method is what its file's sections make it; later layers tune them, never add one.
    let method_sections: Vec<&str> = METHOD_SECTIONS.iter().copied().filter(|k| t.contains_key(*k)).collect();
    check_method_shape(&method_sections, &method_file)?;
    let fidelity = req.fidelity.as_deref().unwrap_or(PAPER_TEXT);
    if fidelity.is_empty() || !fidelity.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
        return Err(Error::Config {
            file: "--fidelity".into(),
            msg: format!(
                "`{fidelity}`: expected a preset name (letters, digits, `-`, `_`), a file under {}",
                req.dir.join("fidelity").display()
            ),
        });
    }
    let fid_file = req.dir.join("fidelity").join(format!("{fidelity}.toml"));
    if fid_file.is_file() {
        let mut preset = read_toml(&fid_file)?;
        let per_method = match preset.remove("method") {
            None => toml::Table::new(),
            Some(toml::Value::Table(m)) => m,
            Some(_) => {
                return Err(Error::Config {
                    file: fid_file,
                    msg: "`method`: expected tables `[method.<name>]` of per-method settings".into(),
                });
            }
        };
        for name in per_method.keys() {
            if !req.dir.join("methods").join(format!("{name}.toml")).is_file() {
                return Err(Error::Config {
                    file: fid_file.clone(),
                    msg: format!("`[method.{name}]`: no such method under {}", req.dir.join("methods").display()),
                });
            }
        }
        let src = fid_file.display().to_string();
        if !preset.is_empty() {
            last = fid_file.clone();
        }
        merge_from(&mut t, preset, &src, "", &mut origins);
        if let Some(v) = per_method.get(&req.method) {
            let toml::Value::Table(m) = v.clone() else {
                return Err(Error::Config {
                    file: fid_file,
                    msg: format!("`method.{}`: expected a table", req.method),
                });
            };
            merge_from(&mut t, m, &format!("{src} [method.{}]", req.method), "", &mut origins);
            last = fid_file;
        }
    } else if req.fidelity.is_some() {
        return Err(no_such(&fid_file, "fidelity preset"));
    }
    // A profile's `[pin]` keys win over the method and the preset (the smoke profile's narrow
    // learners, which CDG's CABI settings would otherwise widen again); `--set` still wins.
    // A pinned method section applies to the methods that have it: smoke narrows the dynamics
    // model of every method that fits one, and a plain BCQ cell gains no `[model]` from it.
    pin.retain(|k, _| !METHOD_SECTIONS.contains(&k) || method_sections.contains(&k));
    if !pin.is_empty() {
        merge_from(&mut t, pin, &format!("{} [pin]", prof_file.display()), "", &mut origins);
        last = prof_file.clone();
    }
    let seed_value = i64::try_from(req.seed).map_err(|_| Error::Config {
        file: "--seed".into(),
        msg: format!("`seed`: expected an integer from 0 to {}, got {}", i64::MAX, req.seed),
    })?;
    let mut seed = toml::Table::new();
    seed.insert("seed".into(), toml::Value::Integer(seed_value));
    merge_from(&mut t, seed, "--seed", "", &mut origins);
    for o in &req.overrides {
        merge_from(&mut t, parse_override(o)?, &format!("--set {o}"), "", &mut origins);
    }
    // The preset is part of the cell's identity (`method_dir`): only `--fidelity` names it, so a
    // cell's dirs always say which preset's settings they hold.
    if let Some(o) = origins.get("fidelity") {
        return Err(Error::Config {
            file: o.into(),
            msg: "`fidelity`: set it with --fidelity (FIDELITY=), not in a config layer".into(),
        });
    }
    let mut fid = toml::Table::new();
    fid.insert("fidelity".into(), toml::Value::String(fidelity.to_string()));
    merge_from(&mut t, fid, "--fidelity", "", &mut origins);
    if let Some(k) = METHOD_SECTIONS.iter().find(|k| t.contains_key(**k) && !method_sections.contains(k)) {
        let from = origins.iter().find(|(p, _)| p.starts_with(&format!("{k}."))).map(|(_, o)| o.clone());
        return Err(Error::Config {
            file: from.unwrap_or_else(|| "the resolved config".into()).into(),
            msg: format!(
                "`{k}`: method `{}` ({}) has no `[{k}]` section, and a later layer may tune a method's sections \
                 but not add one (that would make it another method under this one's name; {})",
                req.method,
                method_file.display(),
                section_owner(k)
            ),
        });
    }
    d4rl_rows(&mut t, &mut origins)?;
    validate(&t, &origins)?;
    let mut cfg: PipelineConfig = t.clone().try_into().map_err(|e: toml::de::Error| {
        // Name where the offending key was set (a file or `--set …`) when the error says which.
        let msg = e.to_string();
        let key = msg.rsplit_once("in `").and_then(|(_, k)| k.split_once('`')).map(|(k, _)| k.to_string());
        // An unknown field is reported in its table: look the field itself up.
        let field = msg.split_once("unknown field `").and_then(|(_, f)| f.split_once('`')).map(|(f, _)| f);
        let origin = key
            .as_ref()
            .and_then(|k| field.and_then(|f| origins.get(&format!("{k}.{f}"))).or_else(|| origins.get(k)))
            .or_else(|| field.and_then(|f| origins.get(f)));
        let mut layers =
            vec![env_file.display().to_string(), prof_file.display().to_string(), method_file.display().to_string()];
        if fidelity != PAPER_TEXT {
            layers.push(format!("fidelity {fidelity}"));
        }
        Error::Config {
            file: origin.map_or_else(|| last.clone(), PathBuf::from),
            msg: format!("resolved config ({} + overrides) is invalid: {}", layers.join(" + "), msg.trim_end()),
        }
    })?;
    check_shifts(&mut cfg, &mut t, &origins, &last)?;
    // CABI's and BMIL's rollouts have their own loops, which do not read it: refused rather
    // than a setting that changes the stage key and nothing else.
    if cfg.imagine.as_ref().is_some_and(|i| i.data_range_margin.is_some()) && (cfg.cabi.is_some() || cfg.bmil.is_some())
    {
        let from = origins.get("imagine.data_range_margin").cloned().unwrap_or_else(|| last.display().to_string());
        return Err(Error::Config {
            file: from.into(),
            msg: format!(
                "`imagine.data_range_margin`: method `{}` imagines with its own rollouts, which do not read it; \
                 it applies to the model-rollout methods (romi, cari, fomi)",
                req.method
            ),
        });
    }
    Ok((cfg, t))
}

/// `source.shifts` (several source dynamics): only on a generated source, at least two, all
/// distinct and none the original dynamics (that is the target's). Its first entry becomes
/// `source.dynamics`, in the config and in the saved table alike.
fn check_shifts(cfg: &mut PipelineConfig, t: &mut toml::Table, origins: &Origins, last: &Path) -> Result<()> {
    let at = |key: &str| PathBuf::from(origins.get(key).cloned().unwrap_or_else(|| last.display().to_string()));
    let bad = |key: &str, msg: String| Err(Error::Config { file: at(key), msg });
    if !cfg.target.shifts.is_empty() {
        return bad(
            "target.shifts",
            "`target.shifts`: only the source side lists several dynamics (the target is the original one)".into(),
        );
    }
    let shifts = &cfg.source.shifts;
    if shifts.is_empty() {
        return Ok(());
    }
    if let Some(f) = &cfg.source.file {
        return bad(
            "source.shifts",
            format!(
                "`source.shifts`: several source dynamics are generated, but `source.file` = {} names one                  dataset (drop one of the two)",
                f.display()
            ),
        );
    }
    if shifts.len() < 2 {
        return bad(
            "source.shifts",
            "`source.shifts`: expected at least two dynamics (for one, set `source.dynamics`)".into(),
        );
    }
    for (i, d) in shifts.iter().enumerate() {
        if d.is_original() {
            return bad(
                "source.shifts",
                format!("`source.shifts[{i}]`: the original dynamics is the target's; list shifted ones only"),
            );
        }
        if let Some(j) = shifts[..i].iter().position(|e| e.label() == d.label()) {
            return bad(
                "source.shifts",
                format!("`source.shifts[{i}]`: the same dynamics as shifts[{j}] ({})", d.label()),
            );
        }
    }
    cfg.source.dynamics = shifts[0].clone();
    let first = toml::Value::try_from(&shifts[0]).map_err(|e| Error::Invalid(format!("source.shifts[0]: {e}")))?;
    if let Some(toml::Value::Table(src)) = t.get_mut("source") {
        src.insert("dynamics".into(), first);
    }
    Ok(())
}
