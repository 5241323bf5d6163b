//! What each stage does, as one typed spec per task. The plan of a cell (`graph::plan`) and the
//! standalone stage commands (`cari fit-model`, `cari train`, …) build a [`Planned`] through
//! the same constructor, [`Planned::new`]: the stage's keyed config is the spec serialised, and
//! the stage runs from the spec alone, reading its inputs by label. So a standalone command run
//! into a cell's stage dir with the cell's settings has the cell's key (the cell then skips it),
//! and nothing is derived twice.

use super::config::{BehaviorFallback, BmilConfig, CabiConfig, DaraConfig, DatasetConfig, Level, RealData};
use super::stages::TrainData;
use super::{Outcome, Stage};
use crate::agents::train::TrainBudget;
use crate::behavior::{LevelPlan, level_plan, run_dir};
use crate::data::hdf5io::{InputFormat, read_hdf5};
use crate::data::{Domain, generate, mix, parquet};
use crate::envs::{Dynamics, EnvModel, EnvName};
use crate::error::{Error, Result};
use crate::imagine::ImagineConfig;
use crate::models::fit::{Direction, ModelConfig};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

/// Which side of the cross-domain setup a stage works on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// Original dynamics.
    Target,
    /// Shifted dynamics.
    Source,
}

impl Side {
    /// `target` / `source`, as in the stage names.
    pub fn as_str(self) -> &'static str {
        match self {
            Side::Target => "target",
            Side::Source => "source",
        }
    }
    /// The `domain` column value of this side's rows.
    pub fn domain(self) -> Domain {
        match self {
            Side::Target => Domain::Target,
            Side::Source => Domain::Source,
        }
    }
}

/// The robustness stage's table.
pub const ROBUSTNESS_FILE: &str = "robustness.parquet";

/// How often the long fits save their resumable state.
pub const FIT_CHECKPOINT_S: f64 = super::stages::FIT_CHECKPOINT_S;

/// Generate a D4RL-layout HDF5 in our env from a behaviour level.
#[derive(Debug, Clone)]
pub struct GenerateSpec {
    /// Robot.
    pub env: EnvName,
    /// The cell's dataset level (keyed; the side's `behavior` names the policy).
    pub level: Level,
    /// Which side.
    pub side: Side,
    /// Rows to generate.
    pub rows: usize,
    /// The side's dataset settings (behaviour level, dynamics).
    pub dataset: DatasetConfig,
    /// Root of the behaviour runs.
    pub behavior_dir: PathBuf,
    /// What stands in when the behaviour run is missing.
    pub fallback: BehaviorFallback,
    /// What the plan found would be used (keyed: a retrained or substituted policy regenerates).
    pub used: String,
    /// One of several source parts (`source.shifts`): its dynamics label, which also names its
    /// random streams (`generate-source-<label>`), so the parts' episodes start apart. `None`
    /// for a side's one dataset (streams `generate-<side>`, as always).
    pub part: Option<String>,
}

/// HDF5 → Parquet.
#[derive(Debug, Clone)]
pub struct ConvertSpec {
    /// Input layout (as configured or given: `auto` detects).
    pub format: InputFormat,
    /// The `domain` column of the rows.
    pub domain: Domain,
}

/// The cross-domain mix.
#[derive(Debug, Clone)]
pub struct MixSpec {
    /// Fraction of the target rows kept.
    pub target_fraction: f64,
    /// Medium-expert: half the kept target rows from each end.
    pub both_ends: bool,
    /// Several source dynamics (issue 27): the target's dynamics, then each source shift, in
    /// input order (`source`, `source2`, …); the mix numbers its rows by this list in a
    /// `dynamics` column and records the list in its footer. Empty: the one-source mix (no
    /// `dynamics` column; keyed as before).
    pub dynamics: Vec<crate::envs::Dynamics>,
}

/// Input label of the `k`-th source part of a mix (0-based): `source`, `source2`, …
pub fn source_label(k: usize) -> String {
    if k == 0 { "source".into() } else { format!("source{}", k + 1) }
}

/// A long fit: its config and how often it checkpoints (not keyed).
#[derive(Debug, Clone)]
pub struct Fit<C> {
    /// What is fitted.
    pub config: C,
    /// Seconds between resumable checkpoints.
    pub checkpoint_s: f64,
}

impl<C> Fit<C> {
    /// A fit checkpointing at the cell's default interval.
    pub fn new(config: C) -> Self {
        Fit { config, checkpoint_s: FIT_CHECKPOINT_S }
    }
}

/// A CVAE rollout policy of one direction.
#[derive(Debug, Clone)]
pub struct RolloutPolicySpec {
    /// Which direction it proposes actions for.
    pub direction: Direction,
    /// The CVAE and its budget.
    pub cvae: crate::models::cvae::CvaeConfig,
    /// The GPU adapter it fits on, `None` on the CPU (and then not in the key).
    pub device: Option<String>,
}

/// DARA's classifiers and corrected rewards.
#[derive(Debug, Clone)]
pub struct DaraSpec {
    /// η, clip, noise, width.
    pub dara: DaraConfig,
    /// Classifier training steps.
    pub steps: usize,
}

/// A fitted model against the simulators of both domains.
#[derive(Debug, Clone)]
pub struct CheckSpec {
    /// Robot (the cell's; not keyed, as the cell dir names it).
    pub env: EnvName,
    /// Rows checked per domain.
    pub rows: usize,
    /// Multi-step horizon.
    pub horizon: usize,
    /// The source simulator.
    pub source_dynamics: Dynamics,
    /// The target simulator.
    pub target_dynamics: Dynamics,
}

/// Model rollouts → imagined shards.
#[derive(Debug, Clone)]
///
/// `start_dynamics`: the `dynamics` id given to start rows read without one: a multi-source
/// cell starting from the full target set (id 0), so its imagined shards have the mix's
/// schema. Keyed when set.
pub enum ImagineSpec {
    /// One ensemble (ROMI, CARI, FOMI), with a CVAE rollout policy where the method has one.
    Model { env: EnvName, imagine: ImagineConfig, starts: RealData, start_dynamics: Option<u16> },
    /// CABI: both directions, double-checked.
    Cabi { env: EnvName, imagine: ImagineConfig, cabi: CabiConfig, starts: RealData, start_dynamics: Option<u16> },
    /// BMIL: traces of its backward model from every row.
    Bmil { env: EnvName, horizon: usize, chunk: usize, bmil: BmilConfig, starts: RealData, start_dynamics: Option<u16> },
}

impl ImagineSpec {
    fn start_dynamics(&self) -> Option<u16> {
        match self {
            ImagineSpec::Model { start_dynamics, .. }
            | ImagineSpec::Cabi { start_dynamics, .. }
            | ImagineSpec::Bmil { start_dynamics, .. } => *start_dynamics,
        }
    }
}

/// A trained agent over a grid of dynamics (issue 27).
#[derive(Debug, Clone)]
pub struct RobustnessSpec {
    /// Robot.
    pub env: EnvName,
    /// The grid's points, in order.
    pub points: Vec<Dynamics>,
    /// Episodes per point.
    pub episodes: usize,
}

/// A learner on D_total (or D_env), evaluated in the target dynamics.
#[derive(Debug, Clone)]
pub enum TrainSpec {
    /// BCQ, keyed as it always was (its batch split inside `bcq`).
    Bcq {
        env: EnvName,
        bcq: crate::agents::bcq::BcqConfig,
        budget: TrainBudget,
        real_data: RealData,
        /// The GPU adapter it trains on (`<name> via <backend>, <driver>`), `None` on the CPU
        /// (and then not in the key, so CPU keys stay as they were).
        device: Option<String>,
    },
    /// Behaviour cloning (BMIL's learner), optionally on its trace-length schedule.
    Bc {
        env: EnvName,
        bc: crate::agents::bc::BcConfig,
        budget: TrainBudget,
        trace_schedule: bool,
        max_trace: usize,
        /// The GPU adapter it trains on (`<name> via <backend>, <driver>`), `None` on the CPU.
        device: Option<String>,
        /// BMIL's refit every epoch (`[bmil] refit_every_epoch`): the stage reads the mix and
        /// fits, traces and clones itself. `None`: it reads D_total (and is keyed as before).
        refit: Option<crate::agents::refit::RefitConfig>,
    },
    /// Any other registered learner, with its hyperparameters as the registry reads them.
    Learner {
        algo: super::config::Algo,
        env: EnvName,
        learner: Value,
        budget: TrainBudget,
        real_data: RealData,
        imagined_per_100: usize,
        weighted_real: bool,
        /// The GPU adapter it trains on, `None` on the CPU (and then not in the key).
        device: Option<String>,
    },
}

impl TrainSpec {
    /// The training budget.
    pub fn budget(&self) -> &TrainBudget {
        match self {
            TrainSpec::Bcq { budget, .. } | TrainSpec::Bc { budget, .. } | TrainSpec::Learner { budget, .. } => budget,
        }
    }
}

/// What a stage does.
#[derive(Debug, Clone)]
pub enum Task {
    /// Generate a D4RL-layout HDF5 in our env.
    Generate(GenerateSpec),
    /// HDF5 → Parquet.
    Convert(ConvertSpec),
    /// The cross-domain mix.
    Mix(MixSpec),
    /// Fit a dynamics ensemble on the mix.
    FitModel(Fit<ModelConfig>),
    /// Fit the CVAE rollout policy of a direction on the mix.
    FitRolloutPolicy(Fit<RolloutPolicySpec>),
    /// BMIL: its backward model (s′ → a, [s′, a] → s − s′) on the mix.
    FitBmil(Fit<crate::models::bmil::BmilModelConfig>),
    /// DARA: domain classifiers and corrected source rewards.
    DaraReward(DaraSpec),
    /// The fitted model (an ensemble, or BMIL's backward model) against the simulator, per domain.
    CheckModel(CheckSpec),
    /// Model rollouts → imagined shards.
    Imagine(ImagineSpec),
    /// D_total = D_env ∪ D_model (hive directory of links).
    Merge,
    /// A learner on D_total (or D_env), evaluated in the target dynamics.
    Train(TrainSpec),
    /// The trained agent over a grid of dynamics.
    Robustness(RobustnessSpec),
}

fn to_json(v: &impl serde::Serialize) -> Value {
    // Plain structs of numbers, strings and enums: serialisation cannot fail.
    serde_json::to_value(v).expect("plain config serialises")
}

impl Task {
    /// Whether the stage saves its state as it goes and resumes there ([`Stage::run_resumable`]):
    /// the long ones.
    pub fn is_resumable(&self) -> bool {
        matches!(self, Task::Train(_) | Task::FitModel(_) | Task::FitRolloutPolicy(_) | Task::FitBmil(_))
    }

    /// The config the stage keys on: the spec's keyed fields, in the layout every existing
    /// manifest has (so no finished stage changed its key when specs became types).
    pub fn key_config(&self) -> Value {
        match self {
            Task::Generate(g) => json!({
                "env": g.env, "level": g.level, "rows": g.rows, "dynamics": g.dataset.dynamics,
                "behavior": g.dataset.behavior, "behavior_used": g.used,
            }),
            Task::Convert(c) => json!({ "format": c.format, "domain": c.domain }),
            Task::Mix(m) => {
                let mut v = json!({ "target_fraction": m.target_fraction, "both_ends": m.both_ends });
                if !m.dynamics.is_empty() {
                    v["dynamics"] = json!(m.dynamics);
                }
                v
            }
            Task::FitModel(f) => to_json(&f.config),
            Task::FitRolloutPolicy(f) => {
                let mut v = json!({ "direction": f.config.direction, "cvae": f.config.cvae });
                if let Some(d) = &f.config.device {
                    v["device"] = json!(d);
                }
                v
            }
            Task::FitBmil(f) => json!({ "model": f.config }),
            Task::DaraReward(d) => json!({ "dara": d.dara, "steps": d.steps }),
            Task::CheckModel(c) => json!({
                "rows": c.rows, "horizon": c.horizon,
                "source_dynamics": c.source_dynamics, "target_dynamics": c.target_dynamics,
            }),
            Task::Imagine(spec) => {
                let (mut v, starts) = match spec {
                    ImagineSpec::Model { env, imagine, starts, .. } => {
                        (json!({ "env": env, "imagine": imagine }), starts)
                    }
                    ImagineSpec::Cabi { env, imagine, cabi, starts, .. } => {
                        (json!({ "env": env, "imagine": imagine, "cabi": cabi }), starts)
                    }
                    ImagineSpec::Bmil { env, horizon, chunk, bmil, starts, .. } => {
                        (json!({ "env": env, "horizon": horizon, "chunk": chunk, "bmil": bmil }), starts)
                    }
                };
                if *starts == RealData::TargetFull {
                    v["starts"] = json!(starts);
                }
                if let Some(id) = spec.start_dynamics() {
                    v["start_dynamics"] = json!(id);
                }
                v
            }
            Task::Merge => json!({}),
            Task::Robustness(r) => json!({ "env": r.env, "points": r.points, "episodes": r.episodes }),
            Task::Train(TrainSpec::Bcq { env, bcq, budget, real_data, device }) => {
                let mut v = json!({
                    "algo": "bcq", "env": env, "bcq": bcq, "budget": budget, "bcq_real_data": real_data,
                });
                if let Some(d) = device {
                    v["device"] = json!(d);
                }
                v
            }
            Task::Train(TrainSpec::Bc { env, bc, budget, trace_schedule, max_trace, device, refit }) => {
                let mut v = json!({
                    "algo": "bc", "env": env, "bc": bc, "budget": budget, "trace_schedule": trace_schedule,
                    "max_trace": max_trace,
                });
                if let Some(d) = device {
                    v["device"] = json!(d);
                }
                if let Some(r) = refit {
                    v["refit"] = json!(r);
                }
                v
            }
            Task::Train(TrainSpec::Learner {
                algo,
                env,
                learner,
                budget,
                real_data,
                imagined_per_100,
                weighted_real,
                device,
            }) => {
                let mut v = json!({
                    "algo": algo.as_str(), "env": env, "learner": learner, "budget": budget, "real_data": real_data,
                    "imagined_per_batch": imagined_per_100, "weighted_real": weighted_real,
                });
                if let Some(d) = device {
                    v["device"] = json!(d);
                }
                v
            }
        }
    }

    /// The stage's implementation version (part of its key).
    pub fn version(&self) -> u32 {
        match self {
            Task::Mix(_) => 2,
            // CABI's 2: the double check pairs elites by position and the disagreement leaves
            // the reward out (imagine::cabi). The other methods' imagination is unchanged.
            Task::Imagine(ImagineSpec::Cabi { .. }) => 2,
            _ => 1,
        }
    }
}

/// A stage with its task.
#[derive(Debug, Clone)]
pub struct Planned {
    /// The contract side (key, dir, inputs).
    pub stage: Stage,
    /// The work.
    pub task: Task,
}

impl Planned {
    /// The one constructor of a stage, for a cell's plan and for the standalone commands alike.
    pub fn new(name: impl Into<String>, dir: PathBuf, inputs: Vec<(String, PathBuf)>, seed: u64, task: Task) -> Self {
        let stage = Stage { name: name.into(), dir, inputs, config: task.key_config(), seed, version: task.version() };
        Planned { stage, task }
    }

    /// Runs the stage unless it is up to date (`force`: rerun anyway); the long ones resume.
    pub fn run(&self, force: bool) -> Result<Outcome> {
        if self.task.is_resumable() {
            self.stage.run_resumable(force, |tmp, resume| self.work(tmp, Some(resume)))
        } else {
            self.stage.run(force, |tmp| self.work(tmp, None))
        }
    }

    /// The input labelled `label`.
    fn input(&self, label: &str) -> Result<&Path> {
        self.input_opt(label).ok_or_else(|| {
            Error::Invalid(format!(
                "stage {}: no input `{label}` (it has: {})",
                self.stage.name,
                self.stage.inputs.iter().map(|(l, _)| l.as_str()).collect::<Vec<_>>().join(", ")
            ))
        })
    }

    fn input_opt(&self, label: &str) -> Option<&Path> {
        self.stage.inputs.iter().find(|(l, _)| l == label).map(|(_, p)| p.as_path())
    }

    /// The one-table stages (convert, mix) written to `file` rather than into a stage dir, with
    /// the stage's provenance in its footer (`cari convert … --out FILE.parquet`).
    pub fn write_file(&self, file: &Path) -> Result<Value> {
        super::refuse_output_over_inputs(&self.stage.name, file, &self.stage.inputs)?;
        match &self.task {
            Task::Convert(c) => {
                let conv = read_hdf5(self.input("hdf5")?, c.format, Some(c.domain))?;
                let mut footer = provenance(&self.stage)?;
                footer.push(("d4rl.metadata".into(), conv.metadata.to_string()));
                parquet::write_table(&conv.table, file, &footer)?;
                Ok(to_json(&conv.report))
            }
            Task::Mix(m) => {
                let tp = self.input("target")?;
                let t = parquet::read_table(tp)?;
                let parts = m.dynamics.len().saturating_sub(1).max(1);
                let mut sources = Vec::with_capacity(parts);
                for k in 0..parts {
                    let sp = self.input(&source_label(k))?;
                    sources.push((parquet::read_table(sp)?, sp.to_path_buf()));
                }
                let (table, rep) = mix::mix_sources(&t, &sources, m.target_fraction, m.both_ends, tp)?;
                let mut footer = provenance(&self.stage)?;
                let mut v = to_json(&rep);
                if !m.dynamics.is_empty() {
                    let list: Vec<Value> = m
                        .dynamics
                        .iter()
                        .enumerate()
                        .map(|(id, d)| json!({ "id": id, "label": d.label(), "dynamics": d }))
                        .collect();
                    footer.push((parquet::KEY_DYNAMICS.to_string(), Value::Array(list.clone()).to_string()));
                    v["dynamics"] = Value::Array(list);
                }
                parquet::write_table(&table, file, &footer)?;
                Ok(v)
            }
            _ => Err(Error::Invalid(format!("stage {} writes a directory, not one file", self.stage.name))),
        }
    }

    /// The work of the stage into `tmp`; `resume`: where a long stage keeps its state.
    fn work(&self, tmp: &Path, resume: Option<&Path>) -> Result<Value> {
        let seed = self.stage.seed;
        let name = &self.stage.name;
        match &self.task {
            Task::Generate(g) => generate_dataset(g, name, seed, tmp),
            Task::Convert(_) | Task::Mix(_) => self.write_file(&tmp.join("data.parquet")),
            Task::FitModel(f) => {
                super::stages::fit_model(self.input("data")?, &f.config, seed, tmp, resume, f.checkpoint_s)
            }
            Task::FitRolloutPolicy(f) => {
                super::stages::fit_rollout_policy(self.input("data")?, &f.config, seed, tmp, resume, f.checkpoint_s)
            }
            Task::FitBmil(f) => {
                super::stages::fit_bmil(self.input("data")?, &f.config, seed, tmp, resume, f.checkpoint_s)
            }
            Task::DaraReward(d) => {
                super::stages::dara_reward(self.input("data")?, &d.dara, d.steps, seed, tmp, &provenance(&self.stage)?)
            }
            Task::CheckModel(c) => check_model(c, name, self.input("data")?, self.input("model")?, seed, tmp),
            Task::Imagine(spec) => {
                let footer = provenance(&self.stage)?;
                let cx = super::stages::Ctx { seed, dir: tmp, resume, footer: &footer };
                let mut data = parquet::read_table(self.input("data")?)?;
                if let (Some(id), None) = (spec.start_dynamics(), &data.dynamics) {
                    data.dynamics = Some(vec![id; data.len()]);
                }
                let data = &data;
                match spec {
                    ImagineSpec::Bmil { horizon, chunk, bmil, .. } => {
                        super::stages::imagine_bmil(data, self.input("model")?, *horizon, *chunk, bmil.noise_scale, &cx)
                    }
                    ImagineSpec::Model { env, imagine, .. } => {
                        super::stages::imagine(data, self.input("model")?, self.input_opt("policy"), *env, imagine, &cx)
                    }
                    ImagineSpec::Cabi { env, imagine, cabi, .. } => {
                        let rollouts = crate::imagine::cabi::CabiImagine {
                            horizon: imagine.horizon,
                            chunk: imagine.chunk,
                            target_rows: imagine.target_rows,
                            top_k: cabi.top_k,
                            reward_penalty: cabi.reward_penalty,
                            clip_velocities_from: imagine.clip_obs.then(|| env.velocity_start()),
                        };
                        let models = [self.input("model")?, self.input("model2")?];
                        let policies = [self.input_opt("policy"), self.input_opt("policy2")];
                        super::stages::imagine_cabi(data, models, policies, &rollouts, seed, tmp, &footer)
                    }
                }
            }
            Task::Merge => super::stages::merge(self.input("real")?, self.input("imagined")?, tmp),
            Task::Robustness(r) => {
                let agent = crate::agents::load_agent(self.input("agent")?)?;
                let rs = crate::envs::eval::evaluate_grid(r.env, agent.as_ref(), &r.points, r.episodes, seed)?;
                let file = tmp.join(ROBUSTNESS_FILE);
                parquet::write_robustness(&file, &r.points, &rs, r.episodes, &provenance(&self.stage)?)?;
                let scores: Vec<Value> = rs
                    .iter()
                    .map(|x| json!({ "dynamics": x.dynamics, "normalized_score": x.normalized_score }))
                    .collect();
                Ok(json!({ "points": rs.len(), "episodes": r.episodes, "scores": scores }))
            }
            Task::Train(spec) => {
                let cx = super::stages::Ctx { seed, dir: tmp, resume, footer: &[] };
                let data = self.input("data")?;
                match spec {
                    TrainSpec::Bcq { env, bcq, budget, device, .. } => {
                        let td = TrainData { data, real: self.input_opt("real"), env: *env, device: device.as_deref() };
                        super::stages::train_bcq(&td, bcq, budget, &cx)
                    }
                    TrainSpec::Bc { env, bc, budget, trace_schedule, max_trace, device, refit } => {
                        let trace = trace_schedule.then_some(*max_trace);
                        let td = TrainData { data, real: None, env: *env, device: device.as_deref() };
                        match refit {
                            Some(r) => super::stages::train_bc_refit(&td, bc, budget, r, &cx),
                            None => super::stages::train_bc(&td, bc, budget, trace, &cx),
                        }
                    }
                    TrainSpec::Learner {
                        algo, env, learner, budget, imagined_per_100, weighted_real, device, ..
                    } => {
                        let td = TrainData { data, real: self.input_opt("real"), env: *env, device: device.as_deref() };
                        let a = algo.as_str();
                        super::stages::train_learner(&td, a, learner, *imagined_per_100, *weighted_real, budget, &cx)
                    }
                }
            }
        }
    }
}

/// Footer pairs recording a stage's provenance inside its Parquet outputs: its key, code
/// version, config and input hashes. Not the git commit (the manifest has it): a footer that
/// named the commit made one key give different bytes on every commit, so a fresh clone's data
/// stages hashed differently from a record's and every stage downstream of them keyed anew.
pub fn provenance(stage: &Stage) -> Result<Vec<(String, String)>> {
    let inputs = stage.input_records()?;
    let p = json!({
        "stage": stage.name,
        "key": stage.key(&inputs),
        "code_version": stage.code_version(),
        "config": stage.config,
        "inputs": inputs.iter().map(|i| json!({"label": i.label, "blake3": i.hash})).collect::<Vec<_>>(),
    });
    Ok(vec![(parquet::KEY_PROVENANCE.to_string(), p.to_string())])
}

/// Resolves the behaviour of a generated dataset: random, or a level made from the SAC run
/// under `<behavior_dir>/<env>-<dynamics>/` (`behavior::level_plan`). With no run there,
/// `fallback` decides between an error and the random policy (`used` says which). Reads the
/// run's index, not its weights.
pub fn behavior_plan(
    env: EnvName,
    behavior_dir: &Path,
    fallback: BehaviorFallback,
    side: &DatasetConfig,
    rows: usize,
) -> Result<LevelPlan> {
    let dir = run_dir(behavior_dir, env, &side.dynamics);
    if side.behavior == "random" || dir.join("behavior.json").exists() {
        return level_plan(&dir, &side.behavior, rows);
    }
    match fallback {
        BehaviorFallback::Random => {
            let mut p = level_plan(&dir, "random", rows)?;
            p.used = format!("random (stand-in for {})", side.behavior);
            Ok(p)
        }
        BehaviorFallback::Target if !side.dynamics.is_original() => {
            let original = run_dir(behavior_dir, env, &Dynamics::default());
            let mut p = level_plan(&original, &side.behavior, rows)?;
            p.used = format!("{} (the original dynamics' SAC run, in {})", side.behavior, side.dynamics.label());
            Ok(p)
        }
        BehaviorFallback::Error | BehaviorFallback::Target => Err(Error::Invalid(format!(
            "behaviour policy `{}` needs the SAC run at {} (train it with `cari behavior train --env {} ...`, \
             set data.behavior_fallback = \"random\" to stand in the random policy \
             (or \"target\" to run the original dynamics' run in a shifted side), \
             or point target.file / source.file at an existing HDF5 dataset)",
            side.behavior,
            dir.display(),
            env.as_str(),
        ))),
    }
}

fn generate_dataset(g: &GenerateSpec, name: &str, seed: u64, tmp: &Path) -> Result<Value> {
    let plan = behavior_plan(g.env, &g.behavior_dir, g.fallback, &g.dataset, g.rows)?;
    let used = plan.used.clone();
    if used.contains("(the original dynamics' SAC run") {
        tracing::info!("{name}: {used} (data.behavior_fallback = \"target\": no SAC run of its own)");
    }
    if used.starts_with("random (stand-in") {
        tracing::warn!(
            "{name}: behaviour `{}` has no checkpoint at {} yet; using the uniform-random policy instead \
             (data.behavior_fallback = \"random\"; recorded as behavior_used in the manifest)",
            g.dataset.behavior,
            run_dir(&g.behavior_dir, g.env, &g.dataset.dynamics).display()
        );
    }
    let model = EnvModel::new(g.env, &g.dataset.dynamics)?;
    let purpose = match &g.part {
        Some(label) => format!("generate-{}-{label}", g.side.as_str()),
        None => format!("generate-{}", g.side.as_str()),
    };
    let t = plan.rollout(&model, seed, &purpose, g.side.domain())?;
    let rets = t.episode_returns();
    generate::write_d4rl(
        &t,
        &tmp.join("dataset.hdf5"),
        &[
            ("algorithm", json!(used)),
            ("env", json!(g.env.as_str())),
            ("level", json!(g.level.as_str())),
            ("dynamics", json!(g.dataset.dynamics.label())),
            ("seed", json!(seed as i64)),
            ("generator", json!(format!("cari {}", env!("CARGO_PKG_VERSION")))),
        ],
    )?;
    let mean = rets.iter().sum::<f64>() / rets.len().max(1) as f64;
    // A "medium" policy can reach ⅓ of the expert's return by balancing in place until the
    // time limit (1 alive bonus per step): say so, as it is no locomotion data. (One policy's
    // data only: a medium-replay mixes in SAC's first, falling policies.)
    let (total, rows) = (rets.iter().sum::<f64>(), t.len() as f64);
    let mean_len = rows / rets.len().max(1) as f64;
    if matches!(g.dataset.behavior.as_str(), "medium" | "expert") && crate::behavior::stands_still(total, rows) {
        tracing::warn!(
            "{name}: the `{}` policy mostly stands still: {mean_len:.0} steps per episode, {:.1} % of the return \
             from moving (the rest is the alive bonus); see the behaviour run's README",
            g.dataset.behavior,
            100.0 * (total - rows) / total
        );
    }
    Ok(json!({
        "rows": t.len(), "episodes": rets.len(), "behavior_used": used,
        "return_mean": mean, "normalized_score_mean": g.env.normalized_score(mean),
    }))
}

fn check_model(c: &CheckSpec, name: &str, data: &Path, model: &Path, seed: u64, tmp: &Path) -> Result<Value> {
    let t = parquet::read_table(data)?;
    let sims = vec![
        (Domain::Target, EnvModel::new(c.env, &c.target_dynamics)?),
        (Domain::Source, EnvModel::new(c.env, &c.source_dynamics)?),
    ];
    let (dir, r) = crate::models::check::check_saved(model, &t, &sims, c.rows, c.horizon, seed)?;
    let v = json!({ "direction": dir, "domains": r });
    let path = tmp.join("check.json");
    let text = serde_json::to_string_pretty(&v).expect("plain json");
    std::fs::write(&path, text).map_err(|e| Error::io(&path, e))?;
    for d in &r {
        let action = d.action_mse.map_or(String::new(), |m| format!(", action MSE {m:.5}"));
        tracing::info!(
            "{name}: {} rows: one-step MSE {:.5}, re-simulated {:?}, {}-step {:?}{action}",
            d.domain.as_str(),
            d.one_step_mse,
            d.resim_mse,
            d.multi_step_mse.len(),
            d.multi_step_mse.last()
        );
    }
    Ok(v)
}
