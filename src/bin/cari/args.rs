//! The command line's arguments (clap derive): what each subcommand takes, its defaults and
//! help. `commands` turns them into library calls; nothing else reads raw flags.

use anyhow::Result;
use cari::data::Domain;
use cari::data::hdf5io::InputFormat;
use cari::envs::eval::{Policy, RandomPolicy, ZeroPolicy};
use cari::envs::{Dynamics, EnvModel, EnvName};
use cari::pipeline::config::{Algo, ConfigRequest, DEFAULT_FIDELITY};
use cari::pipeline::task::{Planned, Task};
use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

/// Reverse model-based imagination for cross-domain offline RL (CARI, ROMI and baselines) on
/// MuJoCo Hopper and Walker2d. Each stage of the pipeline is a subcommand; `pipeline` runs them
/// all, cached, and `status` says what is up to date and why the rest would rerun.
#[derive(Parser, Debug)]
#[command(name = "cari", version = concat!(env!("CARGO_PKG_VERSION"), " (", env!("CARI_GIT_COMMIT"), ")"))]
pub struct Cli {
    /// Worker threads for parallel work (default: all cores). Results do not depend on it.
    #[arg(value_parser = threads, allow_hyphen_values = true, long, global = true)]
    pub threads: Option<usize>,
    /// Log format on stderr.
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// More log output (-v debug, -vv trace).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    /// Only warnings and errors.
    #[arg(short, long, global = true)]
    pub quiet: bool,
    /// Hash every finished stage's outputs before trusting them as up to date (default: compare
    /// size and modification time with the manifest, hashing only files whose time moved).
    #[arg(long, global = true)]
    pub verify: bool,
    #[command(subcommand)]
    pub cmd: Cmd,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Subcommand, Debug)]
pub enum Cmd {
    /// Convert a D4RL / DARA / Minari HDF5 dataset to one Parquet file in the cari schema.
    ///
    /// D4RL v0 files without `next_observations` are rebuilt like `d4rl.qlearning_dataset`
    /// (next = obs[i+1], rows at timeouts dropped); a terminal wins over a timeout; episode
    /// ends that carry no flag (file end, observation discontinuity, 1000-step counter when
    /// there is no `timeouts` key) are marked as timeouts and counted in the report.
    Convert(ConvertArgs),
    /// Build the cross-domain dataset: the first ⌊N_target·fraction⌋ target rows (medium-expert:
    /// half from each end) followed by the whole source dataset (CDG's `get_data`).
    Mix(MixArgs),
    /// Rows, episodes, returns, per-column ranges and domains of a Parquet file or a directory
    /// of shards (hive `source=...` partitions are counted).
    #[command(alias = "stats")]
    Inspect(InspectArgs),
    /// Generate a D4RL-layout HDF5 dataset in our MuJoCo env with a behaviour policy.
    Generate(GenerateArgs),
    /// Simulator tools.
    #[command(subcommand)]
    Env(EnvCmd),
    /// Run a policy for N episodes in parallel and report mean/std return and the D4RL
    /// normalized score. Seeded per episode: identical for any --threads.
    Evaluate(EvaluateArgs),
    /// Run every stage of one pipeline cell (env variant × profile × seed), skipping the stages
    /// that are up to date and saying why the others run.
    #[command(alias = "run")]
    Pipeline(PipelineArgs),
    /// For every stage of a pipeline cell: up to date, or why it would rerun.
    Status(CellArgs),
    /// Fit a probabilistic dynamics ensemble (reverse for ROMI/CARI, forward for FOMI/CABI)
    /// on a Parquet table. Cached like a pipeline stage: OUT gets model.safetensors,
    /// training-log.csv, config.json and manifest.json (per-epoch holdout MSE per member,
    /// elites, wall time); a rerun with the same inputs does nothing.
    FitModel(FitModelArgs),
    /// Fit the CVAE rollout policy (BCQ's VAE shape) on (s′ → a) for reverse rollouts or
    /// (s → a) for forward ones. Cached like a pipeline stage: OUT gets policy.safetensors,
    /// training-log.csv and manifest.json.
    FitRolloutPolicy(FitPolicyArgs),
    /// Fit BMIL's backward model (act_net s′ → N(a), obs_net [s′, a] → N(s − s′)) to
    /// convergence on a Parquet table. Cached and resumable like a pipeline stage: OUT gets
    /// model.safetensors, training-log.csv and manifest.json.
    FitBmil(FitBmilArgs),
    /// Model rollouts from a fitted ensemble (reverse: ROMI/CARI, forward: FOMI, from the
    /// model's direction) written as OUT/source=imagined/part-NNNNN.parquet, with per-shard
    /// statistics in OUT/manifest.json. Start states ∝ trajectory-return weight; one random
    /// elite per sample; a rollout stops when the termination function fails on a later state.
    /// With a BMIL backward model (`cari fit-bmil`): one backward trace of `--horizon` steps
    /// from every row, with BMIL's action noise (`--noise-scale`).
    Imagine(ImagineArgs),
    /// D_total = D_env ∪ D_model as a hive directory OUT/data/source={real,imagined}/ made of
    /// hard links (no copy): `pl.scan_parquet(OUT/data, hive_partitioning=True)`.
    Merge(MergeArgs),
    /// Train an offline RL agent on D_total (a merge output dir) or D_env (a Parquet file) and
    /// evaluate it periodically in the target (original) dynamics, seeded seed+100. OUT gets
    /// curve.csv and curve.parquet (step, return mean/std, normalized score, losses, Q, mean
    /// episode length), the final agent.safetensors (`cari evaluate --agent OUT`) and a
    /// manifest with final_normalized_score and best_normalized_score (best is optimistic: it
    /// picks the maximum over evaluations, as CDG does).
    Train(TrainArgs),
    /// DARA's reward correction: train the domain classifiers q(domain|s,a) and q(domain|s,a,s′)
    /// on a mixed table and write it with source rewards r − η·clip(Δr). Cached like a stage:
    /// OUT gets data.parquet and manifest.json (classifier accuracies, Δr statistics).
    DaraReward(DaraArgs),
    /// Model diagnostics against the true simulator.
    #[command(subcommand)]
    Model(ModelCmd),
    /// Behaviour policies (SAC) that generate the D4RL-protocol datasets.
    #[command(subcommand)]
    Behavior(BehaviorCmd),
    /// Run the study grid (env variants × methods × seeds at a profile), every cell a cached
    /// pipeline: an interrupted study resumes, a finished one costs nothing. Then writes the
    /// report (like `cari report`).
    Study(StudyArgs),
    /// Aggregate finished cells into report/: table1.md/.csv (mean ± std over seeds, final and
    /// best, the paper's numbers beside), cells.csv, learning curves per variant and a bar chart
    /// (PNG + SVG), the horizon ablation when its runs exist, and wall/CPU time per cell and stage.
    Report(ReportArgs),
    /// Hash every finished stage under RUNS_DIR against its manifest (a hard-linked output
    /// counts once) and check every record under --results against the manifests it carries.
    /// Exits 1 naming each damaged stage; the next `cari pipeline` or `cari study` rebuilds
    /// exactly those.
    Verify(VerifyArgs),
    /// The GPU adapters the GPU backend sees (`--features gpu`), preferred first, as JSON: the one
    /// it opens is the first, or the one whose name contains CARI_GPU_ADAPTER.
    Devices,
    /// Time one nn workload (gemm, mlp, ensemble, ensemble400, cvae, bcq, sac; gpu-gemm, gpu-mlp,
    /// gpu-host with `--features gpu`) and print JSON; used by `make bench`.
    #[command(hide = true)]
    BenchNn {
        /// Workload.
        workload: String,
        /// Timed steps.
        #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 200)]
        steps: usize,
    },
    /// Batch inference of a fitted ensemble on a Parquet table: the input table plus the elite
    /// mean prediction (`pred_rewards`, `pred_state`), the elites' disagreement, and the
    /// true target for comparison in Polars.
    Predict(PredictArgs),
}

/// What every standalone stage command takes: where its stage dir goes, the seed of its random
/// streams, and whether to rerun it although its cache key matches.
#[derive(Args, Debug)]
pub struct StageArgs {
    /// Output directory (a stage dir).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed.
    #[arg(allow_hyphen_values = true, long, default_value_t = 0)]
    pub seed: u64,
    /// Rerun even if up to date.
    #[arg(long)]
    pub force: bool,
}

impl StageArgs {
    /// The stage a standalone command runs in `--out`, built by the constructor a cell's plan
    /// uses, so the same inputs and settings give the cell's key.
    pub fn planned(&self, base: &str, inputs: Vec<(String, PathBuf)>, task: Task) -> Planned {
        Planned::new(stage_name(&self.out, base), self.out.clone(), inputs, self.seed, task)
    }
}

/// A stage is named as its dir in a cell (`train-td3bc`, `mix-first`, …): a standalone command
/// into such a dir takes the dir's name when it starts with the command's own (`base`), and
/// `base` anywhere else.
pub fn stage_name(out: &std::path::Path, base: &str) -> String {
    match out.file_name().and_then(|n| n.to_str()) {
        Some(n) if n.starts_with(base) => n.to_string(),
        _ => base.to_string(),
    }
}

#[derive(Args, Debug)]
pub struct VerifyArgs {
    /// Runs dir to sweep (every stage dir below it).
    #[arg(default_value = "data/runs")]
    pub runs_dir: PathBuf,
    /// Results dir whose records to check (`none` to skip).
    #[arg(long, default_value = "results")]
    pub results: PathBuf,
}

#[derive(Args, Debug)]
pub struct FitModelArgs {
    /// Training table (cari schema).
    #[arg(long)]
    pub data: PathBuf,
    /// Prediction direction.
    #[arg(long, value_enum)]
    pub direction: cari::models::fit::Direction,
    /// Context head: `linear` is CARI's (reverse models only).
    #[arg(long, value_enum, default_value = "none")]
    pub context: cari::models::ensemble::Context,
    #[command(flatten)]
    pub stage: StageArgs,
    /// Epoch cap (early stopping: 5 epochs without a >1% holdout gain).
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 1000)]
    pub max_epochs: usize,
    /// Use at most this many training rows (0 = all).
    #[arg(value_parser = count_or_zero, allow_hyphen_values = true, long, default_value_t = 0)]
    pub max_rows: usize,
    /// Ensemble size.
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 7)]
    pub members: usize,
    /// Elites.
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 5)]
    pub elites: usize,
    /// Keep terminal rows in the training pairs.
    #[arg(long)]
    pub keep_terminals: bool,
    /// Hidden width of every layer (default 200; CABI: 400).
    #[arg(value_parser = width, allow_hyphen_values = true, long)]
    pub hidden: Option<usize>,
    /// Training recipe: `mopo` (ROMI, CARI, FOMI) or `offlinerl` (CDG's CABI: raw inputs,
    /// log-std bounds, coupled weight decay, a decaying rate, a bootstrap per epoch).
    #[arg(long, value_enum, default_value = "mopo")]
    pub recipe: cari::models::ensemble::Recipe,
    /// Train exactly `--max-epochs` epochs, no early stopping (OfflineRL's `with_cnt = False`).
    #[arg(long)]
    pub fixed_epochs: bool,
    /// Save the training state at most this often (seconds; 0 = every epoch): a killed fit
    /// resumes from the last save and ends with the same model.
    #[arg(value_parser = seconds, allow_hyphen_values = true, long, default_value_t = cari::pipeline::stages::FIT_CHECKPOINT_S)]
    pub checkpoint_every_s: f64,
    /// Fit on the GPU (`cari devices` lists adapters, `CARI_GPU_ADAPTER` picks one by name):
    /// the adapter is part of the stage's key, as a cell with `device = "gpu"` has it.
    #[arg(long, value_enum, default_value_t = cari::nn::Device::Cpu)]
    pub device: cari::nn::Device,
}

#[derive(Args, Debug)]
pub struct FitPolicyArgs {
    /// Training table (cari schema).
    #[arg(long)]
    pub data: PathBuf,
    /// Which rollouts the policy serves.
    #[arg(long, value_enum)]
    pub direction: cari::models::fit::Direction,
    #[command(flatten)]
    pub stage: StageArgs,
    /// Gradient steps (ROMI: 500000).
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 500_000)]
    pub steps: usize,
    /// Batch size.
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 100)]
    pub batch: usize,
    /// Hidden width of encoder and decoder (ROMI: 750; a cell's `budget.rollout_policy_hidden`).
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 750)]
    pub hidden: usize,
    /// Name the stage as a method with its own CVAE budget does (CABI:
    /// `fit-rollout-policy-<direction>-s<steps>b<batch>`), so a fit into that cell's stage dir is
    /// the cell's stage; without it the name is the shared `fit-rollout-policy-<direction>`.
    #[arg(long)]
    pub own_budget: bool,
    /// Save the training state at most this often (seconds; 0 = every step): a killed fit
    /// resumes from the last save and ends with the same policy.
    #[arg(value_parser = seconds, allow_hyphen_values = true, long, default_value_t = cari::pipeline::stages::FIT_CHECKPOINT_S)]
    pub checkpoint_every_s: f64,
    /// Fit on the GPU (`cari devices` lists adapters, `CARI_GPU_ADAPTER` picks one by name):
    /// the adapter is part of the stage's key, as a cell with `device = "gpu"` has it.
    #[arg(long, value_enum, default_value_t = cari::nn::Device::Cpu)]
    pub device: cari::nn::Device,
}

#[derive(Args, Debug)]
pub struct FitBmilArgs {
    /// Training table (cari schema).
    #[arg(long)]
    pub data: PathBuf,
    #[command(flatten)]
    pub stage: StageArgs,
    /// Epoch cap (convergence: more than 3 epochs without a 0.1 % holdout gain).
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 1000)]
    pub max_epochs: usize,
    /// Save the training state at most this often (seconds; 0 = every epoch).
    #[arg(value_parser = seconds, allow_hyphen_values = true, long, default_value_t = cari::pipeline::stages::FIT_CHECKPOINT_S)]
    pub checkpoint_every_s: f64,
}

#[derive(Args, Debug)]
pub struct ImagineArgs {
    /// Real data (start states; cari schema).
    #[arg(long)]
    pub data: PathBuf,
    /// Fitted model: model.safetensors or its stage dir.
    #[arg(long)]
    pub model: PathBuf,
    /// CVAE rollout policy (policy.safetensors or its dir); uniform actions without it.
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// CABI: the other direction's model (--model is the forward or reverse one the cell lists
    /// first); with it the rollouts are CABI's double-checked bidirectional ones.
    #[arg(long)]
    pub model2: Option<PathBuf>,
    /// CABI: the other direction's rollout policy.
    #[arg(long, requires = "model2")]
    pub policy2: Option<PathBuf>,
    /// CABI: fraction of each step's samples the double check keeps.
    #[arg(value_parser = fraction, allow_hyphen_values = true, long, default_value_t = 0.2, requires = "model2")]
    pub top_k: f64,
    /// CABI: reward penalty per unit of ensemble disagreement.
    #[arg(value_parser = weight, allow_hyphen_values = true, long, default_value_t = 3.0, requires = "model2")]
    pub reward_penalty: f32,
    /// --data is the full target set (a cell's `imagine.starts = "target-full"`, keyed as it is).
    #[arg(long)]
    pub target_full_starts: bool,
    /// Robot (termination function).
    #[arg(long, value_enum)]
    pub env: EnvName,
    /// Rollout horizon.
    #[arg(value_parser = horizon, allow_hyphen_values = true, long, default_value_t = 5)]
    pub horizon: usize,
    /// Rows of imagined data to produce (ensembles; a BMIL model traces from every row).
    #[arg(value_parser = count, allow_hyphen_values = true, long, required_unless_present = "noise_scale")]
    pub rows: Option<usize>,
    /// BMIL models only: `scale_coef` of the action noise (CDG: 40).
    #[arg(value_parser = weight, allow_hyphen_values = true, long)]
    pub noise_scale: Option<f32>,
    /// Start states per chunk.
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 1000)]
    pub chunk: usize,
    /// Draw start states uniformly instead of ∝ return weight.
    #[arg(long)]
    pub uniform_starts: bool,
    /// Clip imagined velocities to the observation space (±10), as the env does.
    #[arg(long)]
    pub clip_obs: bool,
    /// Drop an imagined step whose state or reward leaves the data's range by more than this
    /// fraction of it, ending its rollout (`imagine.data_range_margin`; a deviation from
    /// ROMI's and CDG's code, which keep every finite row).
    #[arg(value_parser = weight, allow_hyphen_values = true, long)]
    pub data_range_margin: Option<f32>,
    /// Reverse rollouts: continue one step past an unhealthy predicted earlier state and store
    /// it as a terminal row (CDG's rollouts; `imagine.terminal_step` in the config).
    #[arg(long)]
    pub terminal_step: bool,
    /// Reverse rollouts start from a sampled row's s instead of its s′ (CDG's rollouts;
    /// `imagine.reverse_start = "state"` in the config).
    #[arg(long)]
    pub reverse_from_state: bool,
    #[command(flatten)]
    pub stage: StageArgs,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Algorithm.
    #[arg(long, value_enum, default_value_t = Algo::Bcq)]
    pub algo: Algo,
    /// A merge output dir, a hive dir (source=real/, source=imagined/) or a Parquet file.
    #[arg(long)]
    pub data: PathBuf,
    /// Real rows from this table instead of --data's (a cell's `train.bcq_real_data =
    /// "target-full"`: the full target set's Parquet file).
    #[arg(long)]
    pub real: Option<PathBuf>,
    /// Robot (evaluation env, original dynamics).
    #[arg(long, value_enum)]
    pub env: EnvName,
    /// Gradient steps.
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 1_000_000)]
    pub steps: usize,
    /// Evaluate every this many steps, and after the last (default 5000, or --steps when fewer;
    /// at most --steps).
    #[arg(value_parser = count, allow_hyphen_values = true, long)]
    pub eval_every: Option<usize>,
    /// Episodes per evaluation.
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 10)]
    pub eval_episodes: usize,
    /// After training, evaluate the best evaluation's checkpoint again with this many fresh
    /// episodes (`reported_normalized_score`; CDG's ROMI/CARI/FOMI score).
    #[arg(value_parser = count, allow_hyphen_values = true, long)]
    pub reevaluate_best: Option<usize>,
    /// Imagined rows per batch of 100 (0 = real only).
    #[arg(value_parser = imagined, allow_hyphen_values = true, long, default_value_t = 10)]
    pub imagined_per_batch: usize,
    /// Sample real rows ∝ ROMI's return weight (`weight` column) instead of uniformly.
    #[arg(long)]
    pub weighted_real: bool,
    /// BC only: BMIL's trace schedule up to this length (0 = all imagined rows from the start).
    #[arg(value_parser = trace, allow_hyphen_values = true, long, default_value_t = 0)]
    pub max_trace: usize,
    /// The learner's hyperparameters: a TOML file of `[learner.<name>]` tables (as in
    /// pipelines/base.toml) or of the bare fields of --algo's table; what it leaves out keeps
    /// the default, so the same values give a cell's train key.
    #[arg(long, value_name = "TOML")]
    pub learner_config: Option<PathBuf>,
    /// Train on the GPU (every learner: `bcq`, `bc`, `td3bc`, `iql`; `cari devices` lists adapters,
    /// `CARI_GPU_ADAPTER` picks one by name). The adapter is part of the stage's key.
    #[arg(long, value_enum, default_value_t = cari::nn::Device::Cpu)]
    pub device: cari::nn::Device,
    #[command(flatten)]
    pub stage: StageArgs,
}

#[derive(Args, Debug)]
pub struct StudyArgs {
    /// Profile.
    #[arg(long, default_value = "smoke")]
    pub profile: String,
    /// Seeds 0..N.
    #[arg(value_parser = count_u64, allow_hyphen_values = true, long, default_value_t = 5)]
    pub seeds: u64,
    /// Env variants (comma-separated; default: all 8).
    #[arg(long, value_delimiter = ',')]
    pub variants: Vec<String>,
    /// Methods (comma-separated; default: bcq,dara,bmil,cabi,romi,fomi,cari).
    #[arg(long, value_delimiter = ',')]
    pub methods: Vec<String>,
    /// Learners to train every method's D_total with (comma-separated, e.g. `bcq,td3bc,iql`);
    /// default: each method's own (BCQ; BC for BMIL). A method's own learner is its own cell;
    /// another's trains in `<method>/train-<learner>` beside it, sharing its imagination, and
    /// the report gives each learner a Table 1 of its own.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub learners: Vec<Algo>,
    /// Rollout horizons (comma-separated, e.g. `1,3,5,7,10`: the paper's Figure 5): each
    /// method's cell at every one, tagged `h<N>` (`<method>@h<N>/`, sharing the group's data
    /// and model fits); the report draws the ablation from them. Methods that imagine only.
    #[arg(value_parser = horizon, allow_hyphen_values = true, long, value_delimiter = ',')]
    pub horizons: Vec<usize>,
    /// Add every cell's robustness stage (its agent over a grid of dynamics; `default` or a
    /// grid TOML), as `cari pipeline --robustness` does.
    #[arg(long, num_args = 0..=1, default_missing_value = "default", value_name = "GRID")]
    pub robustness: Option<String>,
    /// Cells run at once (default: cores / 2, at least 1): each job in a (variant, seed) group
    /// of its own while one is free, else beside another job in a group that has cells left.
    #[arg(value_parser = count, allow_hyphen_values = true, long)]
    pub jobs: Option<usize>,
    /// Directory of the pipeline configs.
    #[arg(long, default_value = "pipelines")]
    pub config_dir: PathBuf,
    /// Config overrides for every cell, `KEY=VALUE`.
    #[arg(long = "set")]
    pub overrides: Vec<String>,
    /// Where runs live (must match the configs' runs_dir).
    #[arg(long, default_value = "data/runs")]
    pub runs: PathBuf,
    /// Report directory.
    #[arg(long, default_value = "report")]
    pub out: PathBuf,
    /// Where each finished cell leaves its scores, curve and stage manifests (a few KB, meant
    /// to be committed); a cell recorded there and current is skipped when its run dir is gone.
    #[arg(long, default_value = "results")]
    pub results: PathBuf,
    /// Run nothing: list what each cell would still run and what it should cost (CPU time
    /// measured in the cells already run at this profile).
    #[arg(long)]
    pub plan: bool,
    /// With `--plan`: cost the stages never measured at `--profile` from the same stages
    /// measured at this profile, scaled by the work each does (rows, steps, epochs, evaluation
    /// episodes): what a `long` or `paper` grid would cost, from the `local` cells that ran.
    #[arg(long, value_name = "PROFILE", requires = "plan")]
    pub scale_from: Option<String>,
    /// Run nothing: write a Slurm array job for the grid to this file (one task per variant and
    /// seed, `--threads` CPUs each, default 1), to run a `paper`-profile study on a cluster.
    #[arg(long, conflicts_with = "plan")]
    pub slurm: Option<PathBuf>,
    /// Fidelity preset of every cell (see `cari pipeline --help`); records and the report keep
    /// each preset's cells apart.
    #[arg(long, default_value = DEFAULT_FIDELITY)]
    pub fidelity: String,
}

#[derive(Args, Debug)]
pub struct ReportArgs {
    /// Profile.
    #[arg(long, default_value = "smoke")]
    pub profile: String,
    /// Where runs live.
    #[arg(long, default_value = "data/runs")]
    pub runs: PathBuf,
    /// Records of finished cells (`cari study` writes them), read for the cells not under RUNS.
    #[arg(long, default_value = "results")]
    pub results: PathBuf,
    /// Report directory.
    #[arg(long, default_value = "report")]
    pub out: PathBuf,
    /// The `pipelines/` directory the cells are checked against: a cell whose stages are not
    /// what its config plans now (a `--set` experiment in its dirs, an edited config) is kept out
    /// of the tables. A missing directory skips the check.
    #[arg(long, default_value = "pipelines")]
    pub config_dir: PathBuf,
    /// The `KEY=VALUE` overrides the cells ran with (a `cari study --set …`'s), for that check.
    #[arg(long = "set")]
    pub overrides: Vec<String>,
}

#[derive(Args, Debug)]
pub struct DaraArgs {
    /// The mixed table (source and target rows).
    #[arg(long)]
    pub data: PathBuf,
    #[command(flatten)]
    pub stage: StageArgs,
    /// Penalty weight η.
    #[arg(value_parser = weight, allow_hyphen_values = true, long, default_value_t = 0.1)]
    pub eta: f32,
    /// |Δr| clip.
    #[arg(value_parser = positive_f32, allow_hyphen_values = true, long, default_value_t = 10.0)]
    pub clip: f32,
    /// Input noise std while training the classifiers.
    #[arg(value_parser = weight, allow_hyphen_values = true, long, default_value_t = 1.0)]
    pub noise_std: f32,
    /// Classifier gradient steps.
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 10_000)]
    pub steps: usize,
}

#[derive(Subcommand, Debug)]
pub enum BehaviorCmd {
    /// Train (or resume) SAC in one env and dynamics: checkpoints of the actor every
    /// --checkpoint-every steps with an evaluation (deterministic policy), the learning curve,
    /// and a full resume state, so the same command continues a stopped run bit-for-bit.
    /// Expert = the final checkpoint; medium = the one closest to 1/3 of the expert's return.
    Train(BehaviorTrainArgs),
    /// Evaluate a run's random, medium and expert policies (deterministic, in the run's own
    /// dynamics) and write evaluation.json and README.md in the run dir.
    Eval(BehaviorEvalArgs),
    /// Match a level's dataset to D4RL v0's (issue 28): generate the dataset the rule makes
    /// (medium: the checkpoint nearest 1/3 of the expert; medium-replay: the run up to it;
    /// medium-expert: the final checkpoint as its expert) and measure its mean episode return;
    /// within --tolerance of D4RL v0's dataset the rule stands, otherwise every candidate
    /// checkpoint is tried (medium-expert with --continued: the continuation's later ones) and
    /// the closest is written to calibration/<level>.json, which `cari generate` and the
    /// pipeline then use (and key on). Every measurement goes to
    /// calibration/<level>-candidates.csv.
    Calibrate(BehaviorCalibrateArgs),
}

#[derive(Args, Debug)]
pub struct BehaviorTrainArgs {
    /// Robot.
    #[arg(long, value_enum)]
    pub env: EnvName,
    /// `original`, `shifted` (the default source shift: torso mass x2, as pipelines/envs/*) or a
    /// TOML file with a `[dynamics]` table.
    #[arg(long, default_value = "original")]
    pub dynamics: String,
    /// Total env steps of the run.
    #[arg(value_parser = count_u64, allow_hyphen_values = true, long, default_value_t = 1_000_000)]
    pub steps: u64,
    /// Envs stepped together.
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 1)]
    pub envs: usize,
    /// Env steps between checkpoints.
    #[arg(value_parser = count_u64, allow_hyphen_values = true, long, default_value_t = 10_000)]
    pub checkpoint_every: u64,
    /// Evaluation episodes per checkpoint.
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 10)]
    pub eval_episodes: usize,
    /// Stop after the first checkpoint past this many minutes (rerun to resume).
    #[arg(value_parser = minutes, allow_hyphen_values = true, long)]
    pub max_minutes: Option<f64>,
    /// Stop at the first checkpoint whose evaluated return reaches this (e.g. 3000 for Hopper).
    #[arg(value_parser = finite, allow_hyphen_values = true, long)]
    pub stop_at_return: Option<f64>,
    /// Start from the final networks of another run dir (fine-tuning in new dynamics).
    #[arg(long)]
    pub init_from: Option<PathBuf>,
    /// Random steps before the policy acts (SAC default 10000).
    #[arg(value_parser = count_or_zero_u64, allow_hyphen_values = true, long, default_value_t = 10_000)]
    pub start_steps: u64,
    /// Hidden width of actor and critics (Haarnoja et al. 2018, Table 1: 256); narrow runs are
    /// for quick experiments and tests.
    #[arg(value_parser = width, allow_hyphen_values = true, long, default_value_t = cari::agents::sac::SacConfig::default().hidden)]
    pub hidden: usize,
    /// Root of the run dirs.
    #[arg(long, default_value = "data/behavior")]
    pub root: PathBuf,
    /// Seed.
    #[arg(allow_hyphen_values = true, long, default_value_t = 0)]
    pub seed: u64,
    /// SAC's updates and the actor's passes on the GPU (`cari devices` lists adapters,
    /// `CARI_GPU_ADAPTER` picks one). The adapter is part of the run's config: a resumed run
    /// must open the same one.
    #[arg(long, value_enum, default_value_t = cari::nn::Device::Cpu)]
    pub device: cari::nn::Device,
}

#[derive(Args, Debug)]
pub struct BehaviorEvalArgs {
    /// A run dir (data/behavior/<env>-<dynamics>).
    #[arg(long)]
    pub dir: PathBuf,
    /// Episodes per policy.
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 100)]
    pub episodes: usize,
    /// First re-run the training-time evaluation of every checkpoint that has no recorded
    /// episode length (runs trained before it was recorded) and record it in behavior.json, so
    /// the medium rule can skip policies that stand still. Changes behavior.json, so the
    /// run's datasets regenerate.
    #[arg(long)]
    pub checkpoint_lengths: bool,
}

#[derive(Args, Debug)]
pub struct BehaviorCalibrateArgs {
    /// A run dir (data/behavior/<env>-<dynamics>).
    #[arg(long)]
    pub dir: PathBuf,
    /// `medium`, `medium-replay` or `medium-expert` (its expert half; calibrate medium first).
    #[arg(long)]
    pub level: String,
    /// Rows of every dataset measured (`local`'s 200k by default).
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 200_000)]
    pub rows: usize,
    /// Seed of the measured datasets.
    #[arg(allow_hyphen_values = true, long, default_value_t = 0)]
    pub seed: u64,
    /// The mean return to match instead of D4RL v0's (required for a shifted-dynamics run).
    #[arg(value_parser = finite, allow_hyphen_values = true, long)]
    pub target_return: Option<f64>,
    /// How far (a fraction of the target) the rule's dataset may miss before it is replaced.
    #[arg(value_parser = fraction, allow_hyphen_values = true, long, default_value_t = 0.1)]
    pub tolerance: f64,
    /// Replace a choice that was measured at other --rows or --seed (refused without it: a
    /// committed calibration is hours of measurement, and cells key on it).
    #[arg(long)]
    pub replace: bool,
    /// medium-expert only: a run dir beside --dir that continues its run (the same run trained
    /// further: config equal, its checkpoint at the run's final step byte-equal). Its later
    /// checkpoints are then the candidates for the expert half, and the run's own index, which
    /// every dataset of the run keys on, stays as it is.
    #[arg(long)]
    pub continued: Option<PathBuf>,
}

pub fn parse_dynamics(s: &str) -> Result<Dynamics> {
    Ok(match s {
        "original" => Dynamics::default(),
        "shifted" => Dynamics { body_mass: [("torso".to_string(), 2.0)].into(), scale_inertia: false },
        file => Dynamics::from_file(std::path::Path::new(file))?,
    })
}

#[derive(Subcommand, Debug)]
pub enum ModelCmd {
    /// Compare a fitted model with the simulator, for source and target rows separately:
    /// one-step error of the predicted state and reward, re-simulation error (the predicted
    /// state put back into the right dynamics and stepped with the row's action; needs
    /// qpos/qvel in the data) beside the same measure for the recorded state, and the error
    /// after chaining h dataset actions. Source rows use --source-dynamics, target rows the
    /// original model.
    Check(CheckArgs),
}

#[derive(Args, Debug)]
pub struct CheckArgs {
    /// Fitted model: model.safetensors or its stage dir (an ensemble, or BMIL's backward model).
    #[arg(long)]
    pub model: PathBuf,
    /// Data (cari schema; qpos/qvel enable re-simulation).
    #[arg(long)]
    pub data: PathBuf,
    /// Robot.
    #[arg(long, value_enum)]
    pub env: EnvName,
    /// `[dynamics]` TOML of the source domain (required when the data has source rows).
    #[arg(long)]
    pub source_dynamics: Option<PathBuf>,
    /// Rows sampled per domain.
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 500)]
    pub rows: usize,
    /// Steps to chain the model for the h-step error.
    #[arg(value_parser = horizon, allow_hyphen_values = true, long, default_value_t = 5)]
    pub horizon: usize,
    /// Seed of the row sample.
    #[arg(allow_hyphen_values = true, long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Args, Debug)]
pub struct MergeArgs {
    /// Real data (Parquet file).
    #[arg(long)]
    pub real: PathBuf,
    /// An imagine output directory.
    #[arg(long)]
    pub imagined: PathBuf,
    #[command(flatten)]
    pub stage: StageArgs,
}

#[derive(Args, Debug)]
pub struct PredictArgs {
    /// A fitted model: model.safetensors or its stage dir.
    #[arg(long)]
    pub model: PathBuf,
    /// Input table.
    #[arg(long)]
    pub data: PathBuf,
    /// Output Parquet file.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Debug)]
pub struct ConvertArgs {
    /// Input HDF5 file (or a Minari dataset directory).
    pub input: PathBuf,
    /// Output: a Parquet file (`*.parquet`, written atomically), or a stage dir (`data.parquet`
    /// and its manifest; a cell's `convert-<side>` dir with the cell's --format, --domain and
    /// --seed is the cell's stage, which its pipeline then skips).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed (keyed only, as in a cell's convert stage).
    #[arg(allow_hyphen_values = true, long, default_value_t = 0)]
    pub seed: u64,
    /// Rerun even if up to date (stage dirs).
    #[arg(long)]
    pub force: bool,
    /// Input layout.
    #[arg(long, value_enum, default_value_t = InputFormat::Auto)]
    pub format: InputFormat,
    /// Domain recorded in the `domain` column (default: source for dara, else target).
    #[arg(long, value_enum)]
    pub domain: Option<DomainArg>,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum DomainArg {
    Source,
    Target,
}

impl From<DomainArg> for Domain {
    fn from(d: DomainArg) -> Self {
        match d {
            DomainArg::Source => Domain::Source,
            DomainArg::Target => Domain::Target,
        }
    }
}

#[derive(Args, Debug)]
pub struct MixArgs {
    /// Target (original-dynamics) Parquet file.
    #[arg(long)]
    pub target: PathBuf,
    /// Source (shifted-dynamics) Parquet file.
    #[arg(long)]
    pub source: PathBuf,
    /// Output: a Parquet file (`*.parquet`), or a stage dir (`data.parquet` and its manifest;
    /// a cell's `mix` dir with the cell's settings and --seed is the cell's stage).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed (keyed only, as in a cell's mix stage).
    #[arg(allow_hyphen_values = true, long, default_value_t = 0)]
    pub seed: u64,
    /// Rerun even if up to date (stage dirs).
    #[arg(long)]
    pub force: bool,
    /// Fraction of the target rows to keep.
    #[arg(value_parser = fraction, allow_hyphen_values = true, long, default_value_t = 0.1)]
    pub target_fraction: f64,
    /// Medium-expert rule: keep half of the target rows from the start, half from the end.
    #[arg(long, alias = "medium-expert")]
    pub both_ends: bool,
}

#[derive(Args, Debug)]
pub struct InspectArgs {
    /// Parquet file or directory of shards, or an HDF5 file (D4RL / DARA / Minari layout).
    pub path: PathBuf,
    /// Print JSON instead of a table (includes per-dimension observation ranges).
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct EnvArgs {
    /// Robot.
    #[arg(long, value_enum)]
    pub env: EnvName,
    /// TOML file with a `[dynamics]` table (e.g. `body_mass = { torso = 2.0 }`).
    #[arg(long)]
    pub dynamics: Option<PathBuf>,
}

impl EnvArgs {
    pub fn model(&self) -> Result<EnvModel> {
        let d = match &self.dynamics {
            Some(p) => Dynamics::from_file(p)?,
            None => Dynamics::default(),
        };
        Ok(EnvModel::new(self.env, &d)?)
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum PolicyArg {
    /// Uniform actions in [-1, 1].
    Random,
    /// All-zero actions.
    Zero,
}

pub fn policy(p: PolicyArg) -> Box<dyn Policy> {
    match p {
        PolicyArg::Random => Box::new(RandomPolicy),
        PolicyArg::Zero => Box::new(ZeroPolicy),
    }
}

#[derive(Args, Debug)]
pub struct GenerateArgs {
    #[command(flatten)]
    pub env: EnvArgs,
    /// Behaviour policy (without --behavior).
    #[arg(long, value_enum, default_value_t = PolicyArg::Random)]
    pub policy: PolicyArg,
    /// A SAC run dir (data/behavior/<env>-<dynamics>) to take the --level policies from.
    #[arg(long)]
    pub behavior: Option<PathBuf>,
    /// Dataset level from the run: random, medium, medium-replay, expert, medium-expert.
    #[arg(long, default_value = "medium", requires = "behavior")]
    pub level: String,
    /// Rows to generate (the last episode is cut and marked as a timeout).
    #[arg(value_parser = count, allow_hyphen_values = true, long)]
    pub rows: usize,
    /// Seed.
    #[arg(allow_hyphen_values = true, long, default_value_t = 0)]
    pub seed: u64,
    /// Output HDF5 file.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Subcommand, Debug)]
pub enum EnvCmd {
    /// Replay explicit initial states and float64 actions and record every step.
    ///
    /// INIT is a float64 .npy of shape [n, nq+nv] (qpos then qvel; Hopper 6+6, Walker2d 9+9);
    /// its rows are used in order, at the first reset and at each reset after a termination or
    /// truncation. ACTIONS is a float64 .npy of shape [T, act_dim]. OUT gets one row per step:
    /// `step` (u32, within the episode), `episode` (u32), `observations` (the observation
    /// returned by the step, FixedSizeList<Float64>), `rewards` (Float64), `terminated`,
    /// `truncated` (Boolean). Actions are clipped to [-1, 1] (D4RL's wrapper) and must be finite.
    Replay(ReplayArgs),
    /// Bodies, masses and sizes of an env model (with an optional shift).
    Info(EnvArgs),
}

#[derive(Args, Debug)]
pub struct ReplayArgs {
    #[command(flatten)]
    pub env: EnvArgs,
    /// Initial states, float64 [n, nq+nv].
    #[arg(long)]
    pub init: PathBuf,
    /// Actions, float64 [T, act_dim].
    #[arg(long)]
    pub actions: PathBuf,
    /// Output Parquet file.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Debug)]
pub struct EvaluateArgs {
    #[command(flatten)]
    pub env: EnvArgs,
    /// Policy to evaluate (without --actor).
    #[arg(long, value_enum, default_value_t = PolicyArg::Random)]
    pub policy: PolicyArg,
    /// A SAC actor checkpoint (data/behavior/<run>/checkpoints/step-*.safetensors), acting
    /// deterministically: how a behaviour policy does in other dynamics.
    #[arg(long, conflicts_with = "agent")]
    pub actor: Option<PathBuf>,
    /// A trained agent: a train stage dir (`data/runs/<cell>/<method>/train`) or its
    /// `agent.safetensors`. Add `--dynamics` to see how it does outside the target dynamics.
    #[arg(long)]
    pub agent: Option<PathBuf>,
    /// Episodes.
    #[arg(value_parser = count, allow_hyphen_values = true, long, default_value_t = 100)]
    pub episodes: usize,
    /// Seed (episode i uses the stream (seed, i)).
    #[arg(allow_hyphen_values = true, long, default_value_t = 0)]
    pub seed: u64,
    /// Print JSON (with every episode's return).
    #[arg(long)]
    pub json: bool,
    /// Evaluate over a grid of dynamics instead of one: a TOML file of `[[point]]` tables, each
    /// with the fields of a `[dynamics]` table (`body_mass = { thigh = 0.7 }`), or `default`:
    /// the torso's mass, the thigh's and every body's at once ×{0.5, 0.75, 1.25, 1.5, 2, 2.5, 3},
    /// and the original dynamics. Each point is seeded from --seed and its dynamics, so it
    /// scores the same in any grid.
    #[arg(long, conflicts_with = "dynamics")]
    pub dynamics_grid: Option<String>,
    /// With --dynamics-grid: write the table (one row per point) to this Parquet file.
    #[arg(long, requires = "dynamics_grid")]
    pub out: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct CellArgs {
    /// Env variant, `<env>-<level>` (a file under pipelines/envs/).
    #[arg(long, default_value = "hopper-medium")]
    pub env: String,
    /// Profile (a file under pipelines/profiles/): smoke, local, long or paper.
    #[arg(long, default_value = "smoke")]
    pub profile: String,
    /// Method (a file under pipelines/methods/): bcq, dara, bmil, cabi, romi, fomi, cari.
    #[arg(long, default_value = "cari")]
    pub method: String,
    /// Seed.
    #[arg(allow_hyphen_values = true, long, default_value_t = 0)]
    pub seed: u64,
    /// Directory of the pipeline configs.
    #[arg(long, default_value = "pipelines")]
    pub config_dir: PathBuf,
    /// Config overrides, `KEY=VALUE` (TOML value), e.g. `--set data.target_rows=5000`.
    #[arg(long = "set")]
    pub overrides: Vec<String>,
    /// Train this learner on the method's D_total instead of the method's own (BCQ; BMIL: BC),
    /// in `<method>/train-<learner>`; its hyperparameters are `[learner.<name>]` in the config
    /// (`--set learner.iql.expectile=0.8`). Same as `--set train.learner="NAME"`.
    #[arg(long, value_enum)]
    pub learner: Option<Algo>,
    /// Add the robustness stage: the trained agent over a grid of dynamics (`default`, or a
    /// grid TOML of `[[point]]` tables; see `cari evaluate --dynamics-grid`), written to
    /// `<method>/robustness/robustness.parquet`. Same as `--set robustness.grid="GRID"`.
    #[arg(long, num_args = 0..=1, default_missing_value = "default", value_name = "GRID")]
    pub robustness: Option<String>,
    /// Fidelity preset (a file under pipelines/fidelity/): `cdg` (what the paper's code,
    /// YanasGH/CDG, does: the protocol behind its Table 1) or `paper-text` (the setting as the
    /// paper's text describes it). A preset other than paper-text keeps the method's stages in
    /// `<method>+<preset>/`.
    #[arg(long, default_value = DEFAULT_FIDELITY)]
    pub fidelity: String,
    /// Where the cell's learner, dynamics models and CVAE rollout policies train: `gpu` runs
    /// them on the GPU (every learner: `bcq`, `bc`, `td3bc`, `iql`). Same as
    /// `--set device="gpu"`.
    #[arg(long, value_enum)]
    pub device: Option<cari::nn::Device>,
}

#[derive(Args, Debug)]
pub struct PipelineArgs {
    #[command(flatten)]
    pub cell: CellArgs,
    /// Rerun this stage even if up to date (repeatable; `all` for every stage). Stages after it
    /// rerun only if its output changes.
    #[arg(long)]
    pub force: Vec<String>,
    /// Stop after this stage (e.g. `mix`: only the datasets).
    #[arg(long, conflicts_with = "only")]
    pub until: Option<String>,
    /// Run only this stage (repeatable), with the cell's config, once what it reads is up to
    /// date: e.g. a CABI cell's `fit-model-reverse-plain-w400` on a second core while the cell
    /// fits the forward model; the cell then takes it as done.
    #[arg(long)]
    pub only: Vec<String>,
    /// Also leave the finished cell's record (scores, curve, stage manifests) in this results
    /// dir, as `cari study` does, so a run made outside a study (a Slurm task) outlives its run
    /// dir and counts in `cari report`.
    #[arg(long)]
    pub results: Option<PathBuf>,
}

/// The config request a cell's flags name (resolved by `pipeline::config::resolve`).
pub fn request(c: &CellArgs) -> ConfigRequest {
    ConfigRequest {
        dir: c.config_dir.clone(),
        env: c.env.clone(),
        profile: c.profile.clone(),
        method: c.method.clone(),
        seed: c.seed,
        fidelity: Some(c.fidelity.clone()),
        overrides: c
            .learner
            .map(|l| format!("train.learner={:?}", l.as_str()))
            .into_iter()
            .chain(c.robustness.as_ref().map(|g| format!("robustness.grid={g:?}")))
            .chain(c.device.map(|d| format!("device={:?}", if d.is_cpu() { "cpu" } else { "gpu" })))
            .chain(c.overrides.iter().cloned())
            .collect(),
    }
}

// Value parsers for numeric flags: a value that means nothing (0 steps, a NaN fraction, 10^18
// episodes) is refused by clap with the flag's name, exit 2, before anything runs. The ranges
// are the config's (`pipeline::config::Range`), so a flag and its config field agree.
use cari::pipeline::config::{MAX_COUNT, Range};

fn int_flag(s: &str, r: Range) -> Result<i64, String> {
    let v: i64 = s.trim().parse().map_err(|_| format!("expected an integer, got {s:?}"))?;
    r.check(&toml::Value::Integer(v))?;
    Ok(v)
}

fn float_flag(s: &str, r: Range) -> Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("expected a number, got {s:?}"))?;
    r.check(&toml::Value::Float(v))?;
    Ok(v)
}

fn usize_in(s: &str, min: i64, max: i64) -> Result<usize, String> {
    int_flag(s, Range::Int { min, max }).map(|v| v as usize)
}

/// 1 ..= MAX_COUNT: steps, epochs, episodes, rows, batch sizes.
fn count(s: &str) -> Result<usize, String> {
    usize_in(s, 1, MAX_COUNT)
}
/// 0 (none / all) ..= MAX_COUNT.
fn count_or_zero(s: &str) -> Result<usize, String> {
    usize_in(s, 0, MAX_COUNT)
}
fn count_u64(s: &str) -> Result<u64, String> {
    int_flag(s, Range::Int { min: 1, max: MAX_COUNT }).map(|v| v as u64)
}
fn count_or_zero_u64(s: &str) -> Result<u64, String> {
    int_flag(s, Range::Int { min: 0, max: MAX_COUNT }).map(|v| v as u64)
}
fn threads(s: &str) -> Result<usize, String> {
    usize_in(s, 1, 4096)
}
fn width(s: &str) -> Result<usize, String> {
    usize_in(s, 1, 65_536)
}
/// A rollout horizon: no episode outlasts the 1000-step time limit.
fn horizon(s: &str) -> Result<usize, String> {
    usize_in(s, 1, 1000)
}
fn trace(s: &str) -> Result<usize, String> {
    usize_in(s, 0, 1000)
}
/// Imagined rows of BCQ's batch of 100.
fn imagined(s: &str) -> Result<usize, String> {
    usize_in(s, 0, 100)
}
fn seconds(s: &str) -> Result<f64, String> {
    float_flag(s, Range::Float { min: 0.0, open_min: false, max: 1e9 })
}
fn minutes(s: &str) -> Result<f64, String> {
    float_flag(s, Range::Float { min: 0.0, open_min: true, max: 1e9 })
}
fn finite(s: &str) -> Result<f64, String> {
    float_flag(s, Range::Float { min: -1e12, open_min: false, max: 1e12 })
}
fn fraction(s: &str) -> Result<f64, String> {
    float_flag(s, Range::Float { min: 0.0, open_min: true, max: 1.0 })
}
fn weight(s: &str) -> Result<f32, String> {
    float_flag(s, Range::Float { min: 0.0, open_min: false, max: 1e6 }).map(|v| v as f32)
}
fn positive_f32(s: &str) -> Result<f32, String> {
    float_flag(s, Range::Float { min: 0.0, open_min: true, max: 1e6 }).map(|v| v as f32)
}
