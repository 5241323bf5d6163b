//! `cari` command line: parses arguments and calls the library. Nothing below `main.rs` looks
//! at raw flags.

use anyhow::{Context, Result};
use cari::data::hdf5io::{InputFormat, read_hdf5};
use cari::data::{Domain, generate, inspect, mix, npy, parquet};
use cari::envs::eval::{Policy, RandomPolicy, ZeroPolicy, evaluate};
use cari::envs::{Dynamics, EnvModel, EnvName, replay};
use cari::pipeline::config::{ConfigRequest, resolve};
use cari::pipeline::{Outcome, Status, graph};
use clap::{Args, Parser, Subcommand, ValueEnum};
use serde_json::json;
use std::path::PathBuf;

/// Reverse model-based imagination for cross-domain offline RL (CARI, ROMI and baselines) on
/// MuJoCo Hopper and Walker2d. Each stage of the pipeline is a subcommand; `pipeline` runs them
/// all, cached, and `status` says what is up to date and why the rest would rerun.
#[derive(Parser, Debug)]
#[command(name = "cari", version = concat!(env!("CARGO_PKG_VERSION"), " (", env!("CARI_GIT_COMMIT"), ")"))]
struct Cli {
    /// Worker threads for parallel work (default: all cores). Results do not depend on it.
    #[arg(long, global = true)]
    threads: Option<usize>,
    /// Log format on stderr.
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
    /// More log output (-v debug, -vv trace).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    /// Only warnings and errors.
    #[arg(short, long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Subcommand, Debug)]
enum Cmd {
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
    /// Time one nn workload (gemm, mlp, ensemble, cvae) and print JSON; used by `make bench`.
    #[command(hide = true)]
    BenchNn {
        /// Workload.
        workload: String,
        /// Timed steps.
        #[arg(long, default_value_t = 200)]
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
struct StageArgs {
    /// Output directory (a stage dir).
    #[arg(long)]
    out: PathBuf,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Rerun even if up to date.
    #[arg(long)]
    force: bool,
}

#[derive(Args, Debug)]
struct FitModelArgs {
    /// Training table (cari schema).
    #[arg(long)]
    data: PathBuf,
    /// Prediction direction.
    #[arg(long, value_enum)]
    direction: cari::models::fit::Direction,
    /// Context head: `linear` is CARI's (reverse models only).
    #[arg(long, value_enum, default_value = "none")]
    context: cari::models::ensemble::Context,
    #[command(flatten)]
    stage: StageArgs,
    /// Epoch cap (early stopping: 5 epochs without a >1% holdout gain).
    #[arg(long, default_value_t = 1000)]
    max_epochs: usize,
    /// Use at most this many training rows (0 = all).
    #[arg(long, default_value_t = 0)]
    max_rows: usize,
    /// Ensemble size.
    #[arg(long, default_value_t = 7)]
    members: usize,
    /// Elites.
    #[arg(long, default_value_t = 5)]
    elites: usize,
    /// Keep terminal rows in the training pairs.
    #[arg(long)]
    keep_terminals: bool,
    /// Hidden width of every layer (default 200; CABI: 400).
    #[arg(long)]
    hidden: Option<usize>,
    /// Save the training state at most this often (seconds; 0 = every epoch): a killed fit
    /// resumes from the last save and ends with the same model.
    #[arg(long, default_value_t = cari::pipeline::stages::FIT_CHECKPOINT_S)]
    checkpoint_every_s: f64,
}

#[derive(Args, Debug)]
struct FitPolicyArgs {
    /// Training table (cari schema).
    #[arg(long)]
    data: PathBuf,
    /// Which rollouts the policy serves.
    #[arg(long, value_enum)]
    direction: cari::models::fit::Direction,
    #[command(flatten)]
    stage: StageArgs,
    /// Gradient steps (ROMI: 500000).
    #[arg(long, default_value_t = 500_000)]
    steps: usize,
    /// Batch size.
    #[arg(long, default_value_t = 100)]
    batch: usize,
    /// Save the training state at most this often (seconds; 0 = every step): a killed fit
    /// resumes from the last save and ends with the same policy.
    #[arg(long, default_value_t = cari::pipeline::stages::FIT_CHECKPOINT_S)]
    checkpoint_every_s: f64,
}

#[derive(Args, Debug)]
struct FitBmilArgs {
    /// Training table (cari schema).
    #[arg(long)]
    data: PathBuf,
    #[command(flatten)]
    stage: StageArgs,
    /// Epoch cap (convergence: more than 3 epochs without a 0.1 % holdout gain).
    #[arg(long, default_value_t = 1000)]
    max_epochs: usize,
    /// Save the training state at most this often (seconds; 0 = every epoch).
    #[arg(long, default_value_t = cari::pipeline::stages::FIT_CHECKPOINT_S)]
    checkpoint_every_s: f64,
}

#[derive(Args, Debug)]
struct ImagineArgs {
    /// Real data (start states; cari schema).
    #[arg(long)]
    data: PathBuf,
    /// Fitted model: model.safetensors or its stage dir.
    #[arg(long)]
    model: PathBuf,
    /// CVAE rollout policy (policy.safetensors or its dir); uniform actions without it.
    #[arg(long)]
    policy: Option<PathBuf>,
    /// Robot (termination function).
    #[arg(long, value_enum)]
    env: EnvName,
    /// Rollout horizon.
    #[arg(long, default_value_t = 5)]
    horizon: usize,
    /// Rows of imagined data to produce (ensembles; a BMIL model traces from every row).
    #[arg(long, required_unless_present = "noise_scale")]
    rows: Option<usize>,
    /// BMIL models only: `scale_coef` of the action noise (CDG: 40).
    #[arg(long)]
    noise_scale: Option<f32>,
    /// Start states per chunk.
    #[arg(long, default_value_t = 1000)]
    chunk: usize,
    /// Draw start states uniformly instead of ∝ return weight.
    #[arg(long)]
    uniform_starts: bool,
    /// Clip imagined velocities to the observation space (±10), as the env does.
    #[arg(long)]
    clip_obs: bool,
    #[command(flatten)]
    stage: StageArgs,
}

use cari::pipeline::config::Algo;

#[derive(Args, Debug)]
struct TrainArgs {
    /// Algorithm.
    #[arg(long, value_enum, default_value_t = Algo::Bcq)]
    algo: Algo,
    /// A merge output dir, a hive dir (source=real/, source=imagined/) or a Parquet file.
    #[arg(long)]
    data: PathBuf,
    /// Robot (evaluation env, original dynamics).
    #[arg(long, value_enum)]
    env: EnvName,
    /// Gradient steps.
    #[arg(long, default_value_t = 1_000_000)]
    steps: usize,
    /// Evaluate every this many steps.
    #[arg(long, default_value_t = 5000)]
    eval_every: usize,
    /// Episodes per evaluation.
    #[arg(long, default_value_t = 10)]
    eval_episodes: usize,
    /// Imagined rows per batch of 100 (0 = real only).
    #[arg(long, default_value_t = 10)]
    imagined_per_batch: usize,
    /// Sample real rows ∝ ROMI's return weight (`weight` column) instead of uniformly.
    #[arg(long)]
    weighted_real: bool,
    /// BC only: BMIL's trace schedule up to this length (0 = all imagined rows from the start).
    #[arg(long, default_value_t = 0)]
    max_trace: usize,
    #[command(flatten)]
    stage: StageArgs,
}

#[derive(Args, Debug)]
struct StudyArgs {
    /// Profile.
    #[arg(long, default_value = "smoke")]
    profile: String,
    /// Seeds 0..N.
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    /// Env variants (comma-separated; default: all 8).
    #[arg(long, value_delimiter = ',')]
    variants: Vec<String>,
    /// Methods (comma-separated; default: bcq,dara,bmil,cabi,romi,fomi,cari).
    #[arg(long, value_delimiter = ',')]
    methods: Vec<String>,
    /// Cell groups run at once (default: cores / 2, at least 1).
    #[arg(long)]
    jobs: Option<usize>,
    /// Directory of the pipeline configs.
    #[arg(long, default_value = "pipelines")]
    config_dir: PathBuf,
    /// Config overrides for every cell, `KEY=VALUE`.
    #[arg(long = "set")]
    overrides: Vec<String>,
    /// Where runs live (must match the configs' runs_dir).
    #[arg(long, default_value = "data/runs")]
    runs: PathBuf,
    /// Report directory.
    #[arg(long, default_value = "report")]
    out: PathBuf,
    /// Where each finished cell leaves its scores, curve and stage manifests (a few KB, meant
    /// to be committed); a cell recorded there and current is skipped when its run dir is gone.
    #[arg(long, default_value = "results")]
    results: PathBuf,
    /// Run nothing: list what each cell would still run and what it should cost (CPU time
    /// measured in the cells already run at this profile).
    #[arg(long)]
    plan: bool,
    /// Run nothing: write a Slurm array job for the grid to this file (one task per variant and
    /// seed, `--threads` CPUs each, default 1), to run a `paper`-profile study on a cluster.
    #[arg(long, conflicts_with = "plan")]
    slurm: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct ReportArgs {
    /// Profile.
    #[arg(long, default_value = "smoke")]
    profile: String,
    /// Where runs live.
    #[arg(long, default_value = "data/runs")]
    runs: PathBuf,
    /// Records of finished cells (`cari study` writes them), read for the cells not under RUNS.
    #[arg(long, default_value = "results")]
    results: PathBuf,
    /// Report directory.
    #[arg(long, default_value = "report")]
    out: PathBuf,
}

#[derive(Args, Debug)]
struct DaraArgs {
    /// The mixed table (source and target rows).
    #[arg(long)]
    data: PathBuf,
    #[command(flatten)]
    stage: StageArgs,
    /// Penalty weight η.
    #[arg(long, default_value_t = 0.1)]
    eta: f32,
    /// |Δr| clip.
    #[arg(long, default_value_t = 10.0)]
    clip: f32,
    /// Input noise std while training the classifiers.
    #[arg(long, default_value_t = 1.0)]
    noise_std: f32,
    /// Classifier gradient steps.
    #[arg(long, default_value_t = 10_000)]
    steps: usize,
}

#[derive(Subcommand, Debug)]
enum BehaviorCmd {
    /// Train (or resume) SAC in one env and dynamics: checkpoints of the actor every
    /// --checkpoint-every steps with an evaluation (deterministic policy), the learning curve,
    /// and a full resume state, so the same command continues a stopped run bit-for-bit.
    /// Expert = the final checkpoint; medium = the one closest to 1/3 of the expert's return.
    Train(BehaviorTrainArgs),
    /// Evaluate a run's random, medium and expert policies (deterministic, in the run's own
    /// dynamics) and write evaluation.json and README.md in the run dir.
    Eval(BehaviorEvalArgs),
}

#[derive(Args, Debug)]
struct BehaviorTrainArgs {
    /// Robot.
    #[arg(long, value_enum)]
    env: EnvName,
    /// `original`, `shifted` (the default source shift: torso mass x2, as pipelines/envs/*) or a
    /// TOML file with a `[dynamics]` table.
    #[arg(long, default_value = "original")]
    dynamics: String,
    /// Total env steps of the run.
    #[arg(long, default_value_t = 1_000_000)]
    steps: u64,
    /// Envs stepped together.
    #[arg(long, default_value_t = 1)]
    envs: usize,
    /// Env steps between checkpoints.
    #[arg(long, default_value_t = 10_000)]
    checkpoint_every: u64,
    /// Evaluation episodes per checkpoint.
    #[arg(long, default_value_t = 10)]
    eval_episodes: usize,
    /// Stop after the first checkpoint past this many minutes (rerun to resume).
    #[arg(long)]
    max_minutes: Option<f64>,
    /// Stop at the first checkpoint whose evaluated return reaches this (e.g. 3000 for Hopper).
    #[arg(long)]
    stop_at_return: Option<f64>,
    /// Start from the final networks of another run dir (fine-tuning in new dynamics).
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// Random steps before the policy acts (SAC default 10000).
    #[arg(long, default_value_t = 10_000)]
    start_steps: u64,
    /// Root of the run dirs.
    #[arg(long, default_value = "data/behavior")]
    root: PathBuf,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Args, Debug)]
struct BehaviorEvalArgs {
    /// A run dir (data/behavior/<env>-<dynamics>).
    #[arg(long)]
    dir: PathBuf,
    /// Episodes per policy.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// First re-run the training-time evaluation of every checkpoint that has no recorded
    /// episode length (runs trained before it was recorded) and record it in behavior.json, so
    /// the medium rule can skip policies that stand still. Changes behavior.json, so the
    /// run's datasets regenerate.
    #[arg(long)]
    checkpoint_lengths: bool,
}

fn parse_dynamics(s: &str) -> Result<Dynamics> {
    Ok(match s {
        "original" => Dynamics::default(),
        "shifted" => Dynamics { body_mass: [("torso".to_string(), 2.0)].into(), scale_inertia: false },
        file => Dynamics::from_file(std::path::Path::new(file))?,
    })
}

#[derive(Subcommand, Debug)]
enum ModelCmd {
    /// Compare a fitted model with the simulator, for source and target rows separately:
    /// one-step error of the predicted state and reward, re-simulation error (the predicted
    /// state put back into the right dynamics and stepped with the row's action; needs
    /// qpos/qvel in the data) beside the same measure for the recorded state, and the error
    /// after chaining h dataset actions. Source rows use --source-dynamics, target rows the
    /// original model.
    Check(CheckArgs),
}

#[derive(Args, Debug)]
struct CheckArgs {
    /// Fitted model: model.safetensors or its stage dir (an ensemble, or BMIL's backward model).
    #[arg(long)]
    model: PathBuf,
    /// Data (cari schema; qpos/qvel enable re-simulation).
    #[arg(long)]
    data: PathBuf,
    /// Robot.
    #[arg(long, value_enum)]
    env: EnvName,
    /// `[dynamics]` TOML of the source domain (required when the data has source rows).
    #[arg(long)]
    source_dynamics: Option<PathBuf>,
    /// Rows sampled per domain.
    #[arg(long, default_value_t = 500)]
    rows: usize,
    /// Steps to chain the model for the h-step error.
    #[arg(long, default_value_t = 5)]
    horizon: usize,
    /// Seed of the row sample.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Args, Debug)]
struct MergeArgs {
    /// Real data (Parquet file).
    #[arg(long)]
    real: PathBuf,
    /// An imagine output directory.
    #[arg(long)]
    imagined: PathBuf,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug)]
struct PredictArgs {
    /// A fitted model: model.safetensors or its stage dir.
    #[arg(long)]
    model: PathBuf,
    /// Input table.
    #[arg(long)]
    data: PathBuf,
    /// Output Parquet file.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug)]
struct ConvertArgs {
    /// Input HDF5 file (or a Minari dataset directory).
    input: PathBuf,
    /// Output Parquet file (written atomically).
    #[arg(long)]
    out: PathBuf,
    /// Input layout.
    #[arg(long, value_enum, default_value_t = InputFormat::Auto)]
    format: InputFormat,
    /// Domain recorded in the `domain` column (default: source for dara, else target).
    #[arg(long, value_enum)]
    domain: Option<DomainArg>,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum DomainArg {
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
struct MixArgs {
    /// Target (original-dynamics) Parquet file.
    #[arg(long)]
    target: PathBuf,
    /// Source (shifted-dynamics) Parquet file.
    #[arg(long)]
    source: PathBuf,
    /// Output Parquet file.
    #[arg(long)]
    out: PathBuf,
    /// Fraction of the target rows to keep.
    #[arg(long, default_value_t = 0.1)]
    target_fraction: f64,
    /// Medium-expert rule: keep half of the target rows from the start, half from the end.
    #[arg(long, alias = "medium-expert")]
    both_ends: bool,
}

#[derive(Args, Debug)]
struct InspectArgs {
    /// Parquet file or directory of shards, or an HDF5 file (D4RL / DARA / Minari layout).
    path: PathBuf,
    /// Print JSON instead of a table (includes per-dimension observation ranges).
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct EnvArgs {
    /// Robot.
    #[arg(long, value_enum)]
    env: EnvName,
    /// TOML file with a `[dynamics]` table (e.g. `body_mass = { torso = 2.0 }`).
    #[arg(long)]
    dynamics: Option<PathBuf>,
}

impl EnvArgs {
    fn model(&self) -> Result<EnvModel> {
        let d = match &self.dynamics {
            Some(p) => Dynamics::from_file(p)?,
            None => Dynamics::default(),
        };
        Ok(EnvModel::new(self.env, &d)?)
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum PolicyArg {
    /// Uniform actions in [-1, 1].
    Random,
    /// All-zero actions.
    Zero,
}

fn policy(p: PolicyArg) -> Box<dyn Policy> {
    match p {
        PolicyArg::Random => Box::new(RandomPolicy),
        PolicyArg::Zero => Box::new(ZeroPolicy),
    }
}

#[derive(Args, Debug)]
struct GenerateArgs {
    #[command(flatten)]
    env: EnvArgs,
    /// Behaviour policy (without --behavior).
    #[arg(long, value_enum, default_value_t = PolicyArg::Random)]
    policy: PolicyArg,
    /// A SAC run dir (data/behavior/<env>-<dynamics>) to take the --level policies from.
    #[arg(long)]
    behavior: Option<PathBuf>,
    /// Dataset level from the run: random, medium, medium-replay, expert, medium-expert.
    #[arg(long, default_value = "medium", requires = "behavior")]
    level: String,
    /// Rows to generate (the last episode is cut and marked as a timeout).
    #[arg(long)]
    rows: usize,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output HDF5 file.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Subcommand, Debug)]
enum EnvCmd {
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
struct ReplayArgs {
    #[command(flatten)]
    env: EnvArgs,
    /// Initial states, float64 [n, nq+nv].
    #[arg(long)]
    init: PathBuf,
    /// Actions, float64 [T, act_dim].
    #[arg(long)]
    actions: PathBuf,
    /// Output Parquet file.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug)]
struct EvaluateArgs {
    #[command(flatten)]
    env: EnvArgs,
    /// Policy to evaluate (without --actor).
    #[arg(long, value_enum, default_value_t = PolicyArg::Random)]
    policy: PolicyArg,
    /// A SAC actor checkpoint (data/behavior/<run>/checkpoints/step-*.safetensors), acting
    /// deterministically: how a behaviour policy does in other dynamics.
    #[arg(long, conflicts_with = "agent")]
    actor: Option<PathBuf>,
    /// A trained agent: a train stage dir (`data/runs/<cell>/<method>/train`) or its
    /// `agent.safetensors`. Add `--dynamics` to see how it does outside the target dynamics.
    #[arg(long)]
    agent: Option<PathBuf>,
    /// Episodes.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Seed (episode i uses the stream (seed, i)).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print JSON (with every episode's return).
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct CellArgs {
    /// Env variant, `<env>-<level>` (a file under pipelines/envs/).
    #[arg(long, default_value = "hopper-medium")]
    env: String,
    /// Profile (a file under pipelines/profiles/): smoke, local or paper.
    #[arg(long, default_value = "smoke")]
    profile: String,
    /// Method (a file under pipelines/methods/): bcq, dara, bmil, cabi, romi, fomi, cari.
    #[arg(long, default_value = "cari")]
    method: String,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Directory of the pipeline configs.
    #[arg(long, default_value = "pipelines")]
    config_dir: PathBuf,
    /// Config overrides, `KEY=VALUE` (TOML value), e.g. `--set data.target_rows=5000`.
    #[arg(long = "set")]
    overrides: Vec<String>,
}

#[derive(Args, Debug)]
struct PipelineArgs {
    #[command(flatten)]
    cell: CellArgs,
    /// Rerun this stage even if up to date (repeatable; `all` for every stage). Stages after it
    /// rerun only if its output changes.
    #[arg(long)]
    force: Vec<String>,
    /// Stop after this stage (e.g. `mix`: only the datasets).
    #[arg(long)]
    until: Option<String>,
}

fn init_logging(cli: &Cli) {
    use tracing_subscriber::EnvFilter;
    let level = if cli.quiet {
        "warn"
    } else {
        match cli.verbose {
            0 => "info",
            1 => "debug",
            _ => "trace",
        }
    };
    let filter = EnvFilter::try_from_env("CARI_LOG").unwrap_or_else(|_| EnvFilter::new(level));
    let b = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false);
    match cli.log_format {
        LogFormat::Text => b.init(),
        LogFormat::Json => b.json().init(),
    }
}

fn request(c: &CellArgs) -> ConfigRequest {
    ConfigRequest {
        dir: c.config_dir.clone(),
        env: c.env.clone(),
        profile: c.profile.clone(),
        method: c.method.clone(),
        seed: c.seed,
        overrides: c.overrides.clone(),
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Convert(a) => {
            let t0 = std::time::Instant::now();
            let c = read_hdf5(&a.input, a.format, a.domain.map(Into::into))?;
            let t_read = t0.elapsed().as_secs_f64();
            let input_hash = cari::pipeline::hash_file(&cari::data::hdf5io::resolve_input(&a.input))?;
            let prov = json!({
                "stage": "convert", "code_version": env!("CARGO_PKG_VERSION"), "git_commit": cari::pipeline::GIT_COMMIT,
                "config": {"format": c.report.format, "domain": c.table.domain.first()},
                "inputs": [{"label": "hdf5", "blake3": input_hash}],
            });
            let footer = vec![
                (parquet::KEY_PROVENANCE.to_string(), prov.to_string()),
                ("d4rl.metadata".to_string(), c.metadata.to_string()),
            ];
            let t1 = std::time::Instant::now();
            parquet::write_table(&c.table, &a.out, &footer)?;
            tracing::debug!("read {t_read:.2}s, write {:.2}s", t1.elapsed().as_secs_f64());
            let r = &c.report;
            tracing::info!(
                "{} -> {}: {} rows ({} in, format {}, {} episodes, rebuilt next_observations: {}, dropped {}, repaired timeouts {}, terminal+timeout {}) in {:.2}s",
                a.input.display(),
                a.out.display(),
                r.rows_out,
                r.rows_in,
                r.format,
                r.episodes,
                r.rebuilt_next_observations,
                r.dropped_rows,
                r.repaired_timeouts,
                r.terminal_and_timeout,
                t0.elapsed().as_secs_f64()
            );
        }
        Cmd::Mix(a) => {
            let t = parquet::read_table(&a.target)?;
            let s = parquet::read_table(&a.source)?;
            let (m, rep) = mix::mix(&t, &s, a.target_fraction, a.both_ends, &a.target, &a.source)?;
            let prov = json!({
                "stage": "mix", "code_version": env!("CARGO_PKG_VERSION"), "git_commit": cari::pipeline::GIT_COMMIT,
                "config": {"target_fraction": a.target_fraction, "both_ends": a.both_ends},
                "inputs": [{"label": "target", "blake3": cari::pipeline::hash_file(&a.target)?},
                           {"label": "source", "blake3": cari::pipeline::hash_file(&a.source)?}],
            });
            parquet::write_table(&m, &a.out, &[(parquet::KEY_PROVENANCE.to_string(), prov.to_string())])?;
            tracing::info!(
                "mix -> {}: {} target rows (of {}) + {} source rows",
                a.out.display(),
                rep.target_rows,
                rep.target_rows_in,
                rep.source_rows
            );
        }
        Cmd::Inspect(a) => {
            let s = inspect::inspect(&a.path)?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                print!("{s}");
            }
        }
        Cmd::Generate(a) => {
            let model = a.env.model()?;
            let (name, t) = match &a.behavior {
                None => {
                    let p = policy(a.policy);
                    (
                        p.name(),
                        generate::rollout_dataset(&model, p.as_ref(), a.rows, a.seed, "generate", Domain::Target)?,
                    )
                }
                Some(dir) => {
                    let plan = cari::agents::behavior::level_plan(dir, &a.level, a.rows)?;
                    let parts: Vec<(&dyn Policy, usize)> = plan.parts.iter().map(|(p, n)| (p.as_ref(), *n)).collect();
                    (plan.used, generate::rollout_parts(&model, &parts, a.seed, "generate", Domain::Target)?)
                }
            };
            generate::write_d4rl(
                &t,
                &a.out,
                &[
                    ("algorithm", json!(name)),
                    ("env", json!(model.name.as_str())),
                    ("dynamics", json!(model.dynamics.label())),
                    ("seed", json!(a.seed as i64)),
                ],
            )?;
            let rets = t.episode_returns();
            let mean = rets.iter().sum::<f64>() / rets.len().max(1) as f64;
            tracing::info!(
                "{}: {} rows, {} episodes, mean return {:.2} (normalized {:.2})",
                a.out.display(),
                t.len(),
                rets.len(),
                mean,
                model.name.normalized_score(mean)
            );
        }
        Cmd::Env(EnvCmd::Replay(a)) => {
            let model = a.env.model()?;
            let init = npy::read_f64_matrix(&a.init)?;
            let acts = npy::read_f64_matrix(&a.actions)?;
            let r = replay::replay(&model, &init, &acts, &a.init, &a.actions)?;
            let prov = json!({"stage": "env-replay", "env": model.name.as_str(), "dynamics": model.dynamics, "git_commit": cari::pipeline::GIT_COMMIT});
            replay::write_replay(&r, &a.out, &[(parquet::KEY_PROVENANCE.to_string(), prov.to_string())])?;
            let eps = r.episode.last().map_or(0, |e| e + 1);
            tracing::info!("{}: {} steps, {} episodes", a.out.display(), r.rewards.len(), eps);
        }
        Cmd::Env(EnvCmd::Info(a)) => {
            let m = a.model()?;
            let info = json!({
                "env": m.name.as_str(), "dynamics": m.dynamics, "label": m.dynamics.label(),
                "obs_dim": m.name.obs_dim(), "act_dim": m.name.act_dim(), "nq": m.nq(), "nv": m.nv(),
                "bodies": m.body_names(), "body_mass": m.body_masses(),
                "ref_min_score": m.name.ref_scores().0, "ref_max_score": m.name.ref_scores().1,
            });
            println!("{}", serde_json::to_string_pretty(&info)?);
        }
        Cmd::Evaluate(a) => {
            let model = a.env.model()?;
            let p: Box<dyn Policy> = match (&a.agent, &a.actor) {
                (Some(p), _) => {
                    let f = if p.is_dir() { p.join(cari::agents::AGENT_FILE) } else { p.clone() };
                    Box::new(cari::agents::Agent::load(&f)?)
                }
                (None, Some(f)) => {
                    let dir = f.parent().unwrap_or(std::path::Path::new("."));
                    let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                    Box::new(cari::agents::behavior::load_actor(dir, &name, &format!("sac {}", f.display()), false)?)
                }
                (None, None) => policy(a.policy),
            };
            let r = evaluate(&model, p.as_ref(), a.episodes, a.seed)?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{} {} ({}): {} episodes, return {:.3} ± {:.3}, normalized score {:.3}, mean length {:.1}",
                    r.env,
                    r.policy,
                    r.dynamics,
                    a.episodes,
                    r.return_mean,
                    r.return_std,
                    r.normalized_score,
                    r.length_mean()
                );
            }
        }
        Cmd::Pipeline(a) => {
            let (cfg, table) = resolve(&request(&a.cell))?;
            let dir = graph::cell_dir(&cfg);
            let out = graph::run(&cfg, &table, &a.force, a.until.as_deref())?;
            let ran = out.iter().filter(|(_, o)| *o != Outcome::Skipped).count();
            if ran == 0 {
                println!("{}: all {} stages up to date, nothing to do", dir.display(), out.len());
            } else {
                println!("{}: ran {ran} of {} stages", dir.display(), out.len());
            }
            if let Ok(m) = cari::pipeline::read_manifest(&dir.join("mix").join(cari::pipeline::MANIFEST)) {
                println!(
                    "D_env: {} ({} target + {} source rows)",
                    dir.join("mix/data.parquet").display(),
                    m.metrics["target_rows"],
                    m.metrics["source_rows"]
                );
            }
            let train = dir.join(cfg.method_dir()).join("train");
            if let Ok(m) = cari::pipeline::read_manifest(&train.join(cari::pipeline::MANIFEST)) {
                println!(
                    "{} on {}: final normalized score {:.2}, best {:.2} (curve: {})",
                    cfg.method,
                    a.cell.env,
                    m.metrics["final_normalized_score"].as_f64().unwrap_or(f64::NAN),
                    m.metrics["best_normalized_score"].as_f64().unwrap_or(f64::NAN),
                    train.join("curve.csv").display()
                );
            }
        }
        Cmd::FitModel(a) => {
            let mc = cari::models::fit::ModelConfig {
                hidden: a.hidden,
                direction: a.direction,
                context: a.context,
                exclude_terminals: !a.keep_terminals,
                members: a.members,
                elites: a.elites,
                max_epochs: a.max_epochs,
                max_rows: a.max_rows,
            };
            let stage = cari::pipeline::Stage {
                name: format!("fit-model-{}", mc.label()),
                dir: a.stage.out.clone(),
                inputs: vec![("data".into(), a.data.clone())],
                config: serde_json::to_value(&mc)?,
                seed: a.stage.seed,
                version: 1,
            };
            let outcome = stage.run_resumable(a.stage.force, |tmp, resume| {
                cari::pipeline::stages::fit_model(&a.data, &mc, a.stage.seed, tmp, Some(resume), a.checkpoint_every_s)
            })?;
            print_outcome(&a.stage.out, outcome, |m| {
                format!(
                    "{} epochs, elites {}, elite holdout MSE {:.5} (target variance {:.5}), {:.1}s",
                    m.metrics["epochs"],
                    m.metrics["elites"],
                    m.metrics["elite_holdout_mse"].as_f64().unwrap_or(f64::NAN),
                    m.metrics["holdout_target_variance"].as_f64().unwrap_or(f64::NAN),
                    m.wall_s
                )
            })?;
        }
        Cmd::FitBmil(a) => {
            let bc = cari::models::bmil::BmilModelConfig { max_epochs: a.max_epochs, ..Default::default() };
            let stage = cari::pipeline::Stage {
                name: graph::BMIL_FIT_STAGE.into(),
                dir: a.stage.out.clone(),
                inputs: vec![("data".into(), a.data.clone())],
                config: graph::bmil_fit_config(&bc),
                seed: a.stage.seed,
                version: 1,
            };
            let outcome = stage.run_resumable(a.stage.force, |tmp, resume| {
                cari::pipeline::stages::fit_bmil(&a.data, &bc, a.stage.seed, tmp, Some(resume), a.checkpoint_every_s)
            })?;
            print_outcome(&a.stage.out, outcome, |m| {
                format!(
                    "{} epochs ({}), holdout MSE action {:.5}, state change {:.6}, {:.1}s",
                    m.metrics["epochs"],
                    m.metrics["stop_reason"].as_str().unwrap_or(""),
                    m.metrics["final_holdout_act_mse"].as_f64().unwrap_or(f64::NAN),
                    m.metrics["final_holdout_obs_mse"].as_f64().unwrap_or(f64::NAN),
                    m.wall_s
                )
            })?;
        }
        Cmd::FitRolloutPolicy(a) => {
            let cc = cari::models::cvae::CvaeConfig { steps: a.steps, batch: a.batch, ..Default::default() };
            let stage = cari::pipeline::Stage {
                name: format!("fit-rollout-policy-{}", a.direction.as_str()),
                dir: a.stage.out.clone(),
                inputs: vec![("data".into(), a.data.clone())],
                config: json!({ "direction": a.direction, "cvae": cc }),
                seed: a.stage.seed,
                version: 1,
            };
            let outcome = stage.run_resumable(a.stage.force, |tmp, resume| {
                cari::pipeline::stages::fit_rollout_policy(
                    &a.data,
                    a.direction,
                    &cc,
                    a.stage.seed,
                    tmp,
                    Some(resume),
                    a.checkpoint_every_s,
                )
            })?;
            print_outcome(&a.stage.out, outcome, |m| {
                format!(
                    "{} steps, recon {} -> {}, {:.1}s",
                    a.steps, m.metrics["first_recon"], m.metrics["final_recon"], m.wall_s
                )
            })?;
        }
        Cmd::Imagine(a) if a.noise_scale.is_some() => {
            let model =
                if a.model.is_dir() { a.model.join(cari::pipeline::stages::MODEL_FILE) } else { a.model.clone() };
            let b = cari::pipeline::config::BmilConfig { noise_scale: a.noise_scale.expect("checked") };
            let stage = cari::pipeline::Stage {
                name: "imagine".into(),
                dir: a.stage.out.clone(),
                inputs: vec![("data".to_string(), a.data.clone()), ("model".to_string(), model.clone())],
                config: graph::bmil_imagine_config(a.env, a.horizon, a.chunk, &b),
                seed: a.stage.seed,
                version: 1,
            };
            let footer = graph::provenance(&stage)?;
            let outcome = stage.run(a.stage.force, |tmp| {
                cari::pipeline::stages::imagine_bmil(
                    &a.data,
                    &model,
                    a.horizon,
                    a.chunk,
                    b.noise_scale,
                    a.stage.seed,
                    tmp,
                    &footer,
                )
            })?;
            print_outcome(&a.stage.out, outcome, |m| {
                format!(
                    "{} trace rows from {} traces, {:.1} % of the actions outside [-1, 1]",
                    m.metrics["rows"],
                    m.metrics["rollouts"],
                    100.0 * m.metrics["actions_outside_bounds"].as_f64().unwrap_or(f64::NAN)
                )
            })?;
        }
        Cmd::Imagine(a) => {
            let file = |p: &PathBuf, f: &str| if p.is_dir() { p.join(f) } else { p.clone() };
            let model = file(&a.model, cari::pipeline::stages::MODEL_FILE);
            let policy = a.policy.as_ref().map(|p| file(p, cari::pipeline::stages::POLICY_FILE));
            let ic = cari::imagine::ImagineConfig {
                horizon: a.horizon,
                chunk: a.chunk,
                target_rows: a.rows.expect("clap requires --rows without --noise-scale"),
                weighted_starts: !a.uniform_starts,
                clip_obs: a.clip_obs,
            };
            let mut inputs = vec![("data".to_string(), a.data.clone()), ("model".to_string(), model.clone())];
            if let Some(p) = &policy {
                inputs.push(("policy".into(), p.clone()));
            }
            let stage = cari::pipeline::Stage {
                name: "imagine".into(),
                dir: a.stage.out.clone(),
                inputs,
                config: json!({ "env": a.env, "imagine": ic }),
                seed: a.stage.seed,
                version: 1,
            };
            let footer = graph::provenance(&stage)?;
            let outcome = stage.run(a.stage.force, |tmp| {
                cari::pipeline::stages::imagine(
                    &a.data,
                    &model,
                    policy.as_deref(),
                    a.env,
                    &ic,
                    a.stage.seed,
                    tmp,
                    &footer,
                )
            })?;
            print_outcome(&a.stage.out, outcome, |m| {
                format!(
                    "{} imagined rows, {} rollouts ({} cut short)",
                    m.metrics["rows"], m.metrics["rollouts"], m.metrics["cut_short"]
                )
            })?;
        }
        Cmd::Merge(a) => {
            let stage = cari::pipeline::Stage {
                name: "merge".into(),
                dir: a.out.clone(),
                inputs: vec![("real".into(), a.real.clone()), ("imagined".into(), a.imagined.clone())],
                config: json!({}),
                seed: 0,
                version: 1,
            };
            stage.run(false, |tmp| cari::pipeline::stages::merge(&a.real, &a.imagined, tmp))?;
            println!("{}", a.out.join("data").display());
        }
        Cmd::Train(a) => {
            let cfg = cari::agents::bcq::BcqConfig {
                imagined_per_batch: a.imagined_per_batch,
                weighted_real: a.weighted_real,
                ..Default::default()
            };
            let budget = cari::pipeline::stages::TrainBudget {
                steps: a.steps,
                eval_every: a.eval_every,
                eval_episodes: a.eval_episodes,
            };
            let stage = cari::pipeline::Stage {
                name: "train".into(),
                dir: a.stage.out.clone(),
                inputs: vec![("data".into(), a.data.clone())],
                config: match a.algo {
                    Algo::Bcq => json!({ "algo": "bcq", "env": a.env, "bcq": cfg, "budget": budget }),
                    Algo::Bc => json!({ "algo": "bc", "env": a.env, "budget": budget, "max_trace": a.max_trace }),
                },
                seed: a.stage.seed,
                version: 1,
            };
            let bc = cari::agents::bc::BcConfig::default();
            let max_trace = (a.max_trace > 0).then_some(a.max_trace);
            let outcome = stage.run_resumable(a.stage.force, |tmp, resume| {
                let r = Some(resume);
                match a.algo {
                    Algo::Bcq => {
                        cari::pipeline::stages::train_bcq(&a.data, None, a.env, &cfg, &budget, a.stage.seed, tmp, r)
                    }
                    Algo::Bc => {
                        cari::pipeline::stages::train_bc(&a.data, a.env, &bc, &budget, max_trace, a.stage.seed, tmp, r)
                    }
                }
            })?;
            print_outcome(&a.stage.out, outcome, |m| {
                format!(
                    "final normalized score {:.2}, best {:.2} ({} steps, {:.1} steps/s)",
                    m.metrics["final_normalized_score"].as_f64().unwrap_or(f64::NAN),
                    m.metrics["best_normalized_score"].as_f64().unwrap_or(f64::NAN),
                    a.steps,
                    m.metrics["train_steps_per_s"].as_f64().unwrap_or(f64::NAN)
                )
            })?;
        }
        Cmd::Study(a) => {
            // `--threads` bounds the whole study (jobs × threads per cell), as it bounds one command.
            let cores = cli.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
            let jobs = a.jobs.unwrap_or((cores / 2).max(1));
            let plan = cari::pipeline::study::StudyPlan {
                variants: if a.variants.is_empty() {
                    cari::report::VARIANTS.iter().map(|s| s.to_string()).collect()
                } else {
                    a.variants.clone()
                },
                methods: if a.methods.is_empty() {
                    cari::report::METHODS.iter().map(|s| s.to_string()).collect()
                } else {
                    a.methods.clone()
                },
                seeds: (0..a.seeds).collect(),
                profile: a.profile.clone(),
                config_dir: a.config_dir.clone(),
                overrides: {
                    // The cells must write where the report reads.
                    let mut o = vec![format!("runs_dir={:?}", a.runs.display().to_string())];
                    o.extend(a.overrides.iter().cloned());
                    o
                },
                jobs,
                threads: (cores / jobs).max(1),
                results: Some(a.results.clone()),
            };
            if a.plan {
                print_study_plan(&cari::pipeline::study::plan_cells(&plan, &a.runs)?, &plan);
                return Ok(());
            }
            if let Some(f) = &a.slurm {
                let abs = |p: &std::path::Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
                let exe = std::env::current_exe()?;
                // Per task: `--threads` CPUs (default 1; the ensemble fits use up to 7).
                let plan = cari::pipeline::study::StudyPlan {
                    config_dir: abs(&plan.config_dir),
                    threads: cli.threads.unwrap_or(1),
                    ..plan
                };
                let text =
                    cari::pipeline::study::slurm_script(&plan, &exe, &abs(std::path::Path::new(".")), &abs(&a.runs));
                let tmp = f.with_extension("sbatch.tmp");
                std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
                std::fs::rename(&tmp, f).with_context(|| format!("writing {}", f.display()))?;
                println!(
                    "{}: {} array tasks ((variant, seed) groups) x {} methods; submit with `sbatch {}`",
                    f.display(),
                    plan.variants.len() * plan.seeds.len(),
                    plan.methods.len(),
                    f.display()
                );
                return Ok(());
            }
            let t0 = std::time::Instant::now();
            let out = cari::pipeline::study::run(&plan, &a.runs)?;
            let failed: Vec<&cari::pipeline::study::CellOutcome> = out.iter().filter(|c| !c.ok).collect();
            println!(
                "study: {} cells ({} failed) in {:.0} s with {jobs} job(s) x {} thread(s)",
                out.len(),
                failed.len(),
                t0.elapsed().as_secs_f64(),
                plan.threads
            );
            let cells = cari::report::collect_all(&a.runs, &a.results, &a.profile)?;
            let rows = cari::report::write(&cells, &a.profile, &a.out)?;
            println!("report: {} rows -> {}", rows.len(), a.out.join("table1.md").display());
            if !failed.is_empty() {
                for f in &failed {
                    eprintln!("failed: {} (log: {})", f.cell, f.log.display());
                }
                anyhow::bail!("{} of {} cells failed", failed.len(), out.len());
            }
        }
        Cmd::Report(a) => {
            let cells = cari::report::collect_all(&a.runs, &a.results, &a.profile)?;
            let rows = cari::report::write(&cells, &a.profile, &a.out)?;
            let stale = cells.iter().filter(|c| c.stale.is_some()).count();
            if stale > 0 {
                tracing::warn!("{stale} superseded cells kept out of the table (listed in table1.md)");
            }
            println!(
                "report: {} cells ({stale} superseded), {} table rows -> {}",
                cells.len(),
                rows.len(),
                a.out.join("table1.md").display()
            );
        }
        Cmd::DaraReward(a) => {
            let d =
                cari::pipeline::config::DaraConfig { eta: a.eta, clip: a.clip, noise_std: a.noise_std, hidden: 256 };
            let stage = cari::pipeline::Stage {
                name: "dara-reward".into(),
                dir: a.stage.out.clone(),
                inputs: vec![("data".into(), a.data.clone())],
                config: json!({ "dara": d, "steps": a.steps }),
                seed: a.stage.seed,
                version: 1,
            };
            let footer = cari::pipeline::graph::provenance(&stage)?;
            match stage.run(a.stage.force, |tmp| {
                cari::pipeline::stages::dara_reward(&a.data, &d, a.steps, a.stage.seed, tmp, &footer)
            })? {
                Outcome::Skipped => println!("{}: {UP_TO_DATE}", a.stage.out.display()),
                Outcome::Ran(_) => println!("{}", a.stage.out.join("data.parquet").display()),
            }
        }
        Cmd::Behavior(BehaviorCmd::Train(a)) => {
            use cari::agents::{behavior, sac::SacConfig};
            let dynamics = parse_dynamics(&a.dynamics)?;
            let cfg = behavior::RunConfig {
                env: a.env,
                dynamics: dynamics.clone(),
                seed: a.seed,
                envs: a.envs,
                checkpoint_every: a.checkpoint_every,
                eval_episodes: a.eval_episodes,
                sac: SacConfig { start_steps: a.start_steps, ..Default::default() },
                init_from: a.init_from.clone(),
            };
            let dir = behavior::run_dir(&a.root, a.env, &dynamics);
            let command = std::env::args().collect::<Vec<_>>().join(" ");
            let piece = behavior::Piece {
                steps: a.steps,
                max_seconds: a.max_minutes.map(|m| m * 60.0),
                stop_at_return: a.stop_at_return,
            };
            let ix = behavior::train(&dir, &cfg, piece, &command)?;
            if let Some(c) = ix.checkpoints.last() {
                println!(
                    "{}: step {} of {}, last eval return {:.1} (normalized {:.1})",
                    dir.display(),
                    c.step,
                    ix.steps,
                    c.eval_return_mean,
                    c.normalized_score
                );
            }
        }
        Cmd::Behavior(BehaviorCmd::Eval(a)) => {
            if a.checkpoint_lengths {
                let n = cari::agents::behavior::backfill_lengths(&a.dir)?;
                tracing::info!("{}: recorded the episode length of {n} checkpoints", a.dir.display());
            }
            let ev = cari::agents::behavior::evaluate_run(&a.dir, a.episodes)?;
            println!("{}", serde_json::to_string_pretty(&ev)?);
        }
        Cmd::Model(ModelCmd::Check(a)) => {
            let path =
                if a.model.is_dir() { a.model.join(cari::pipeline::stages::MODEL_FILE) } else { a.model.clone() };
            let t = parquet::read_table(&a.data)?;
            let mut sims = vec![(Domain::Target, EnvModel::new(a.env, &Dynamics::default())?)];
            if t.domain.contains(&Domain::Source) {
                let p = a.source_dynamics.as_ref().ok_or_else(|| {
                    anyhow::anyhow!(
                        "{} has source rows: pass --source-dynamics FILE.toml (their [dynamics] table)",
                        a.data.display()
                    )
                })?;
                sims.push((Domain::Source, EnvModel::new(a.env, &Dynamics::from_file(p)?)?));
            }
            // An ensemble, or a BMIL backward model (`cari fit-bmil`).
            let (direction, r) = cari::models::check::check_saved(&path, &t, &sims, a.rows, a.horizon, a.seed)?;
            println!(
                "{}",
                serde_json::to_string_pretty(&json!({ "model": path, "direction": direction, "domains": r }))?
            );
        }
        Cmd::BenchNn { workload, steps } => {
            let threads = rayon::current_num_threads();
            println!("{}", cari::nn::bench::run(&workload, steps, threads)?);
        }
        Cmd::Predict(a) => {
            let path =
                if a.model.is_dir() { a.model.join(cari::pipeline::stages::MODEL_FILE) } else { a.model.clone() };
            let n = cari::pipeline::stages::predict(&path, &a.data, &a.out)?;
            tracing::info!("{}: {n} rows predicted with {}", a.out.display(), path.display());
        }
        Cmd::Status(a) => {
            let (cfg, _) = resolve(&request(&a))?;
            println!("{}", graph::cell_dir(&cfg).display());
            for (name, st, waits) in graph::status(&cfg)? {
                let line = match st {
                    Status::UpToDate if waits.is_empty() => "up to date".to_string(),
                    Status::UpToDate => format!("up to date; reruns if the output of {} changes", waits.join(", ")),
                    Status::Missing => "will run: no previous output".into(),
                    Status::Changed(why) => format!("will rerun: {}", why.join("; ")),
                    Status::Blocked(_) => format!("will run after {}", waits.join(", ")),
                };
                println!("  {name:<28} {line}");
            }
        }
    }
    Ok(())
}

/// What a standalone stage command prints when its stage is up to date.
const UP_TO_DATE: &str = "up to date (same inputs, config and seed), nothing to do";

/// Prints what a standalone stage command did: [`UP_TO_DATE`], or `<out>: ` and the summary
/// `line` makes of the new manifest.
fn print_outcome(
    out: &std::path::Path,
    outcome: Outcome,
    line: impl FnOnce(&cari::pipeline::Manifest) -> String,
) -> Result<()> {
    match outcome {
        Outcome::Skipped => println!("{}: {UP_TO_DATE}", out.display()),
        Outcome::Ran(_) => {
            let m = cari::pipeline::read_manifest(&out.join(cari::pipeline::MANIFEST))?;
            println!("{}: {}", out.display(), line(&m));
        }
    }
    Ok(())
}

/// `cari study --plan`: one line per cell, then the totals a user plans sessions with.
fn print_study_plan(cells: &[cari::pipeline::study::CellPlan], plan: &cari::pipeline::study::StudyPlan) {
    let hours = |s: f64| s / 3600.0;
    let cost = cari::pipeline::study::core_time;
    let (mut total, mut unmeasured, mut runs) = (0.0, 0usize, 0usize);
    let done = cells.iter().filter(|c| c.pending.is_empty()).count();
    println!(
        "study plan ({}): {} variants x {} methods x {} seeds = {} cells, {done} up to date{}",
        plan.profile,
        plan.variants.len(),
        plan.methods.len(),
        plan.seeds.len(),
        cells.len(),
        match cells.iter().filter(|c| c.recorded.is_some()).count() {
            0 => String::new(),
            n => format!(" ({n} from records)"),
        }
    );
    for c in cells {
        if let Some(r) = &c.recorded {
            println!("  {:<36} recorded in {}", c.cell, r.display());
            continue;
        }
        if c.pending.is_empty() {
            println!("  {:<36} up to date", c.cell);
            continue;
        }
        let est: f64 = c.pending.iter().filter_map(|p| p.est_cpu_s).sum();
        // "no output yet" / "after <upstream>" is the common case; name only the reasons worth reading.
        let stages: Vec<String> = c
            .pending
            .iter()
            .map(|p| {
                if p.why.starts_with("changed") || p.why.starts_with("resumes") {
                    format!("{} ({})", p.rel, p.why)
                } else {
                    p.rel.clone()
                }
            })
            .collect();
        println!("  {:<36} ~{}: {}", c.cell, cost(est), stages.join(", "));
        total += est;
        runs += c.pending.len();
        unmeasured += c.pending.iter().filter(|p| p.est_cpu_s.is_none()).count();
    }
    // A cell's threads are used by the BCQ steps (2 shards: 1.9x on 2 threads) and the
    // ensembles, less by evaluations and imagination: the wall time lies between CPU / cores
    // (every core busy) and CPU / jobs (one busy core per cell).
    let cores = (plan.jobs * plan.threads).max(1);
    let wall = |n: usize| hours(total) / n.max(1) as f64;
    let range = if cores > plan.jobs {
        format!("~{:.1}–{:.1} h", wall(cores), wall(plan.jobs))
    } else {
        format!("~{:.1} h", wall(cores))
    };
    println!(
        "left: {} cells, {runs} stage runs, ~{} (median CPU time of each stage measured at `{}`{}); \
         {range} wall at --jobs {} x {} threads (all {cores} cores busy … one busy core per cell)",
        cells.len() - done,
        cost(total),
        plan.profile,
        if unmeasured > 0 { format!("; {unmeasured} never measured, not counted") } else { String::new() },
        plan.jobs,
        plan.threads
    );
}

/// Training allocates and frees many 100 KB–3 MB buffers per step. glibc serves those with
/// mmap and trims the heap on free, so every step page-faults fresh zeroed memory (15% of a
/// CVAE step in `perf`). Raising both thresholds keeps them on the heap and reused.
fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only adjusts allocator parameters; called once before any threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 64 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
    }
}

fn main() {
    tune_allocator();
    let cli = Cli::parse();
    init_logging(&cli);
    if let Some(n) = cli.threads {
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().expect("thread pool set once");
    }
    if let Err(e) = run(cli) {
        let code = e.downcast_ref::<cari::Error>().map_or(1, |e| e.exit_code());
        eprintln!("error: {e:#}");
        std::process::exit(code);
    }
}
