//! The stage graph of one pipeline cell (env variant × profile × seed): which stages exist,
//! what each reads, the config subset it keys on, and the code that runs it. `make pipeline`
//! runs it; `cari status` explains it.

use super::config::{Algo, DatasetConfig, PipelineConfig, RealData};
use super::task::{
    CheckSpec, ConvertSpec, DaraSpec, Fit, GenerateSpec, ImagineSpec, MixSpec, RobustnessSpec, RolloutPolicySpec,
    TrainSpec,
};
pub use super::task::{Planned, Side, Task, provenance};
use super::{Outcome, Status};
use crate::behavior::LevelPlan;
use crate::data::hdf5io::InputFormat;
use crate::error::{Error, Result};
use serde_json::{Value, json};
use std::path::PathBuf;

/// What a `check-*` stage keys on: the rows and horizon it checks and the two simulators.
fn check_spec(cfg: &PipelineConfig) -> CheckSpec {
    CheckSpec {
        env: cfg.env,
        rows: 500,
        horizon: 5,
        source_dynamics: cfg.source.dynamics.clone(),
        target_dynamics: cfg.target.dynamics.clone(),
    }
}

/// Output dir of a cell: `<runs_dir>/<env>-<level>/<profile>/seed<k>`.
pub fn cell_dir(cfg: &PipelineConfig) -> PathBuf {
    cfg.runs_dir
        .join(format!("{}-{}", cfg.env.as_str(), cfg.level.as_str()))
        .join(&cfg.profile)
        .join(format!("seed{}", cfg.seed))
}

/// Resolves the behaviour of a generated dataset: random, or a level made from the SAC run
/// committed under `data/behavior/<env>-<dynamics>/` (`behavior::level_plan`). With no
/// run there, `data.behavior_fallback` decides between an error and the random policy (the
/// manifest's `behavior_used` says which). Pure: callers that generate data log the substitution.
pub fn behavior(cfg: &PipelineConfig, side: &DatasetConfig, rows: usize) -> Result<LevelPlan> {
    super::task::behavior_plan(cfg.env, &cfg.data.behavior_dir, cfg.data.behavior_fallback, side, rows)
}

/// Name of BMIL's model stage (in a cell, and for `cari fit-bmil`).
pub const BMIL_FIT_STAGE: &str = "fit-bmil-backward";

/// Name of a dynamics-ensemble fit (cell and `cari fit-model`): a standalone fit into a cell's
/// stage dir is that cell's stage (its pipeline then skips it), which lets a second core fit
/// CABI's other direction beside the cell.
pub fn model_fit_name(mc: &crate::models::fit::ModelConfig) -> String {
    format!("fit-model-{}", mc.label())
}

/// The stage name of a CVAE rollout-policy fit (cell and `cari fit-rollout-policy`). A method
/// with its own CVAE budget (CABI's 200 steps at batch 256) gets a stage of its own,
/// `fit-rollout-policy-<direction>-s<steps>b<batch>`, so it never overwrites the policy that
/// ROMI and CARI share at the profile's budget.
pub fn rollout_policy_stage_name(
    direction: crate::models::fit::Direction,
    cvae: &crate::models::cvae::CvaeConfig,
    own_budget: bool,
) -> String {
    let suffix = if own_budget { format!("-s{}b{}", cvae.steps, cvae.batch) } else { String::new() };
    format!("fit-rollout-policy-{}{suffix}", direction.as_str())
}

/// The train spec of a cell: its learner on its real rows, with the method's batch split.
/// `device = "gpu"` opens the adapter here, so a machine without one fails before any stage
/// runs, and the adapter it names becomes part of the stage's key.
pub fn train_spec(cfg: &PipelineConfig) -> Result<TrainSpec> {
    let (env, budget, real_data) = (cfg.env, cfg.train_budget(), cfg.train.bcq_real_data);
    let learner = cfg.learner();
    let refit = cfg.bmil_refit();
    if refit.is_some() && learner != Algo::Bc {
        return Err(Error::Invalid(format!(
            "`bmil.refit_every_epoch` draws BMIL's traces inside BC's training, so learner `{}` has none to \
             train on: leave --learner out, or set bmil.refit_every_epoch=false (--fidelity paper-text)",
            learner.as_str()
        )));
    }
    if !cfg.device.is_cpu() {
        super::config::gpu_learner(learner.as_str()).map_err(|m| Error::Invalid(format!("device = \"gpu\": {m}")))?;
    }
    Ok(match learner {
        Algo::Bcq => TrainSpec::Bcq {
            env,
            bcq: cfg.bcq_config(),
            budget,
            real_data,
            device: super::stages::gpu_identity(cfg.device)?,
        },
        Algo::Bc => TrainSpec::Bc {
            env,
            bc: cfg.learner.bc.clone(),
            budget,
            trace_schedule: cfg.train.trace_schedule,
            max_trace: cfg.imagine_config().map_or(0, |i| i.horizon),
            device: super::stages::gpu_identity(cfg.device)?,
            refit,
        },
        algo => TrainSpec::Learner {
            algo,
            env,
            learner: learner_config(cfg, algo),
            budget,
            real_data,
            imagined_per_100: cfg.imagined_per_100(),
            weighted_real: cfg.bcq_config().weighted_real,
            device: super::stages::gpu_identity(cfg.device)?,
        },
    })
}

/// The stages of a cell, in run order.
pub fn plan(cfg: &PipelineConfig) -> Result<Vec<Planned>> {
    let root = cell_dir(cfg);
    let seed = cfg.seed;
    let mut out = Vec::new();
    let mut converted = Vec::new();
    // One part per dataset: the target, then the source, or one per source shift (issue 27:
    // each generated with an equal share of the source rows, its stages named by its label).
    let mut parts: Vec<(Side, DatasetConfig, usize, String)> =
        vec![(Side::Target, cfg.target.clone(), cfg.data.target_rows, String::new())];
    if cfg.source.shifts.is_empty() {
        parts.push((Side::Source, cfg.source.clone(), cfg.data.source_rows, String::new()));
    } else {
        let share = cfg.data.source_rows / cfg.source.shifts.len();
        for d in &cfg.source.shifts {
            let part = DatasetConfig { dynamics: d.clone(), shifts: vec![], ..cfg.source.clone() };
            parts.push((Side::Source, part, share, format!("-{}", d.label())));
        }
    }
    for (side, sc, rows, suffix) in &parts {
        let (side, sc, rows) = (*side, sc, *rows);
        let (raw, format) = match &sc.file {
            Some(f) => (f.clone(), sc.format),
            None => {
                let plan = behavior(cfg, sc, rows)?;
                let inputs = plan
                    .files
                    .into_iter()
                    .map(|f| (format!("behavior:{}", f.file_name().map_or("".into(), |n| n.to_string_lossy())), f))
                    .collect();
                let name = format!("generate-{}{suffix}", side.as_str());
                let dir = root.join(&name);
                let spec = GenerateSpec {
                    env: cfg.env,
                    level: cfg.level,
                    side,
                    rows,
                    dataset: sc.clone(),
                    behavior_dir: cfg.data.behavior_dir.clone(),
                    fallback: cfg.data.behavior_fallback,
                    used: plan.used,
                    part: (!suffix.is_empty()).then(|| sc.dynamics.label()),
                };
                out.push(Planned::new(name, dir.clone(), inputs, seed, Task::Generate(spec)));
                (dir.join("dataset.hdf5"), InputFormat::D4rl)
            }
        };
        let name = format!("convert-{}{suffix}", side.as_str());
        let dir = root.join(&name);
        let task = Task::Convert(ConvertSpec { format, domain: side.domain() });
        out.push(Planned::new(name, dir.clone(), vec![("hdf5".into(), raw)], seed, task));
        converted.push(dir.join("data.parquet"));
    }
    // `mix` (or `mix-first`: a medium-expert mix of the first rows only, `mix.medium_expert`);
    // every stage fitted on it carries the same suffix, so both mixes can live in one cell.
    let tag = cfg.mix_tag();
    let mix_name = format!("mix{tag}");
    let dynamics = if cfg.source.shifts.is_empty() {
        vec![]
    } else {
        std::iter::once(cfg.target.dynamics.clone()).chain(cfg.source.shifts.iter().cloned()).collect()
    };
    let task =
        Task::Mix(MixSpec { target_fraction: cfg.mix.target_fraction, both_ends: cfg.mix_both_ends(), dynamics });
    let mut inputs = vec![("target".to_string(), converted[0].clone())];
    for (k, f) in converted[1..].iter().enumerate() {
        inputs.push((super::task::source_label(k), f.clone()));
    }
    out.push(Planned::new(mix_name.clone(), root.join(&mix_name), inputs, seed, task));
    let mix_file = root.join(&mix_name).join("data.parquet");
    let on_mix = || vec![("data".to_string(), mix_file.clone())];
    // Models (CABI: both directions), each with its simulator check and, where the method uses
    // one, its CVAE rollout policy. Stage names carry the model's label, so methods that fit
    // the same model in a cell share the stage.
    let mut models: Vec<PathBuf> = Vec::new();
    let mut policies: Vec<PathBuf> = Vec::new();
    let device = super::stages::gpu_identity(cfg.device)?;
    for mut mc in cfg.model_configs() {
        mc.device.clone_from(&device);
        let fit_name = format!("{}{tag}", model_fit_name(&mc));
        let model_file = root.join(&fit_name).join(super::stages::MODEL_FILE);
        let (label, direction) = (mc.label(), mc.direction);
        out.push(Planned::new(fit_name.clone(), root.join(&fit_name), on_mix(), seed, Task::FitModel(Fit::new(mc))));
        let check = format!("check-model-{label}{tag}");
        let inputs = vec![("data".into(), mix_file.clone()), ("model".into(), model_file.clone())];
        out.push(Planned::new(check.clone(), root.join(&check), inputs, seed, Task::CheckModel(check_spec(cfg))));
        models.push(model_file);
        if let Some(cvae) = cfg.cvae_config() {
            let own = cfg.rollout_policy.as_ref().is_some_and(|r| r.own_budget());
            let name = format!("{}{tag}", rollout_policy_stage_name(direction, &cvae, own));
            policies.push(root.join(&name).join(super::stages::POLICY_FILE));
            let spec = RolloutPolicySpec { direction, cvae, device: device.clone() };
            let task = Task::FitRolloutPolicy(Fit::new(spec));
            out.push(Planned::new(name.clone(), root.join(&name), on_mix(), seed, task));
        }
    }
    // BMIL refitting every epoch fits and draws its traces inside its train stage.
    let refits = cfg.bmil_refit().is_some();
    if let Some(bmil_model) = cfg.bmil_model_config().filter(|_| !refits) {
        // A fit scored as BMIL scores it is another fit: its own dir beside the whole-holdout one.
        let scored = if bmil_model.holdout_last_batch { "-lastbatch" } else { "" };
        let name = format!("{BMIL_FIT_STAGE}{scored}{tag}");
        let model_file = root.join(&name).join(super::stages::MODEL_FILE);
        models.push(model_file.clone());
        out.push(Planned::new(name.clone(), root.join(&name), on_mix(), seed, Task::FitBmil(Fit::new(bmil_model))));
        let check = format!("check-bmil-backward{scored}{tag}");
        let inputs = vec![("data".into(), mix_file.clone()), ("model".into(), model_file)];
        out.push(Planned::new(check.clone(), root.join(&check), inputs, seed, Task::CheckModel(check_spec(cfg))));
    }
    let mdir = root.join(cfg.method_dir());
    if let Some(imagine) = cfg.imagine_config().filter(|_| !refits) {
        // Rollout starts: the mix, or the full target set (`imagine.starts = "target-full"`).
        let starts = cfg.imagine.as_ref().map_or(RealData::Mix, |i| i.starts);
        let start_file = match starts {
            RealData::Mix => mix_file.clone(),
            RealData::TargetFull => root.join("convert-target").join("data.parquet"),
        };
        let mut inputs = vec![("data".to_string(), start_file)];
        for (k, m) in models.iter().enumerate() {
            inputs.push((if k == 0 { "model".into() } else { format!("model{}", k + 1) }, m.clone()));
        }
        for (k, p) in policies.iter().enumerate() {
            inputs.push((if k == 0 { "policy".into() } else { format!("policy{}", k + 1) }, p.clone()));
        }
        let env = cfg.env;
        // Target-full starts in a multi-source cell: id 0, so imagined rows match the mix.
        let start_dynamics = (starts == RealData::TargetFull && !cfg.source.shifts.is_empty()).then_some(0);
        let spec = match (&cfg.bmil, &cfg.cabi) {
            (Some(b), _) => ImagineSpec::Bmil {
                env,
                horizon: imagine.horizon,
                chunk: imagine.chunk,
                bmil: b.clone(),
                starts,
                start_dynamics,
            },
            (None, Some(c)) => ImagineSpec::Cabi { env, imagine, cabi: c.clone(), starts, start_dynamics },
            (None, None) => ImagineSpec::Model { env, imagine, starts, start_dynamics },
        };
        out.push(Planned::new("imagine", mdir.join("imagine"), inputs, seed, Task::Imagine(spec)));
        let inputs = vec![("real".into(), mix_file.clone()), ("imagined".into(), mdir.join("imagine"))];
        out.push(Planned::new("merge", mdir.join("merge"), inputs, seed, Task::Merge));
    }
    if let Some(d) = &cfg.dara {
        let task = Task::DaraReward(DaraSpec { dara: d.clone(), steps: cfg.budget.classifier_steps });
        out.push(Planned::new("dara-reward", mdir.join("dara-reward"), on_mix(), seed, task));
    }
    let train_input = match out.iter().rev().find(|p| matches!(p.task, Task::Merge | Task::DaraReward(_))) {
        Some(p) if matches!(p.task, Task::Merge) => p.stage.dir.clone(),
        Some(p) => p.stage.dir.join("data.parquet"),
        None => mix_file.clone(),
    };
    let mut inputs = vec![("data".to_string(), train_input)];
    if cfg.train.bcq_real_data == RealData::TargetFull {
        inputs.push(("real".into(), root.join("convert-target").join("data.parquet")));
    }
    let train_dir = mdir.join(cfg.train_dir_name());
    out.push(Planned::new(cfg.train_dir_name(), train_dir.clone(), inputs, seed, Task::Train(train_spec(cfg)?)));
    if let Some(grid) = &cfg.robustness.grid {
        let points = crate::envs::DynamicsGrid::named(grid)?.point;
        let episodes = cfg.robustness.episodes.unwrap_or(cfg.evaluate.episodes);
        let task = Task::Robustness(RobustnessSpec { env: cfg.env, points, episodes });
        let name = cfg.robustness_dir_name();
        let inputs = vec![("agent".to_string(), train_dir.join(crate::agents::AGENT_FILE))];
        out.push(Planned::new(name.clone(), mdir.join(&name), inputs, seed, task));
    }
    Ok(out)
}

/// The hyperparameters of a learner that is not a method's own, as its registry reads them.
pub fn learner_config(cfg: &PipelineConfig, algo: Algo) -> Value {
    match algo {
        Algo::Bcq => serde_json::to_value(cfg.bcq_config()).unwrap_or_else(|e| json!({ "error": e.to_string() })),
        algo => cfg.learner.json(algo),
    }
}

/// One line per stage: its status, and for stages that wait on others, which ones.
pub fn status(cfg: &PipelineConfig) -> Result<Vec<(String, Status, Vec<String>)>> {
    Ok(status_planned(cfg)?.into_iter().map(|(p, st, waits)| (p.stage.name, st, waits)).collect())
}

/// [`status`] with the planned stages themselves (their dirs, inputs and config), for callers
/// that look further (`cari study --plan` sums the cost of what would run).
pub fn status_planned(cfg: &PipelineConfig) -> Result<Vec<(Planned, Status, Vec<String>)>> {
    let mut pending: Vec<(String, PathBuf)> = Vec::new();
    let mut out = Vec::new();
    for p in plan(cfg)? {
        let waits: Vec<String> = pending
            .iter()
            .filter(|(_, dir)| p.stage.inputs.iter().any(|(_, i)| i.starts_with(dir)))
            .map(|(n, _)| n.clone())
            .collect();
        let st = p.stage.status();
        if st != Status::UpToDate || !waits.is_empty() {
            pending.push((p.stage.name.clone(), p.stage.dir.clone()));
        }
        out.push((p, st, waits));
    }
    Ok(out)
}

/// Which of a cell's stages [`run`] runs.
#[derive(Debug, Clone, Copy)]
pub enum Select<'a> {
    /// Every stage, in order.
    All,
    /// Every stage up to and including this one (`--until mix`: only the datasets).
    Until(&'a str),
    /// Only these stages, in plan order; what they read must be up to date already. A second
    /// core can so run one of a cell's stages beside it (CABI's reverse fit while the cell
    /// fits the forward one) with the cell's own config; the cell then skips it or waits on
    /// its lock.
    Only(&'a [String]),
}

/// Runs the selected stages in order; `force` names stages to rerun even if up to date ("all" =
/// every stage). Returns each run stage's outcome.
pub fn run(
    cfg: &PipelineConfig,
    resolved: &toml::Table,
    force: &[String],
    select: Select<'_>,
) -> Result<Vec<(String, Outcome)>> {
    let root = cell_dir(cfg);
    let stages = plan(cfg)?;
    let names: Vec<&str> = stages.iter().map(|p| p.stage.name.as_str()).collect();
    let named: Vec<(&str, &str)> = match select {
        Select::All => vec![],
        Select::Until(u) => vec![("--until", u)],
        Select::Only(o) => o.iter().map(|s| ("--only", s.as_str())).collect(),
    };
    for (flag, n) in named {
        if !names.contains(&n) {
            return Err(Error::Invalid(format!(
                "{flag} {n}: no such stage in this cell (stages: {})",
                names.join(", ")
            )));
        }
    }
    if let Select::Only(only) = select {
        // Stages run alone only on inputs that are final: an upstream stage left to run (and
        // not selected too) would change them under the result.
        for (p, _, waits) in status_planned(cfg)? {
            let list: Vec<&str> = waits.iter().filter(|w| !only.contains(w)).map(String::as_str).collect();
            if only.contains(&p.stage.name) && !list.is_empty() {
                let it = if list.len() == 1 { "it" } else { "them" };
                return Err(Error::Invalid(format!(
                    "--only {}: it reads the output of {}, not up to date yet: run {it} first \
                     (`--until {}`) or add {it} to --only",
                    p.stage.name,
                    list.join(", "),
                    list.last().expect("non-empty")
                )));
            }
        }
    }
    std::fs::create_dir_all(&root).map_err(|e| Error::io(&root, e))?;
    let text = toml::to_string_pretty(resolved).map_err(|e| Error::Invalid(e.to_string()))?;
    // The seed dir's copy is the last cell run there (methods and presets share the dir); the
    // method dir's is this cell's, beside the stages only it runs.
    let own = root.join(cfg.method_dir());
    std::fs::create_dir_all(&own).map_err(|e| Error::io(&own, e))?;
    // Written whole and renamed: cells of one group may run at once (a study's jobs share a
    // group when there are fewer groups than jobs), and a reader never sees half a file.
    for rc in [root.join("resolved-config.toml"), own.join("resolved-config.toml")] {
        let tmp = rc.with_extension(format!("toml.tmp-{}", std::process::id()));
        std::fs::write(&tmp, &text).map_err(|e| Error::io(&tmp, e))?;
        std::fs::rename(&tmp, &rc).map_err(|e| Error::io(&rc, e))?;
    }
    let mut out = Vec::new();
    for p in stages {
        if let Select::Only(only) = select
            && !only.contains(&p.stage.name)
        {
            continue;
        }
        let f = force.iter().any(|s| s == "all" || *s == p.stage.name);
        let st = p.stage.status();
        match &st {
            Status::UpToDate if !f => {}
            Status::UpToDate => tracing::info!("{}: forced rerun", p.stage.name),
            Status::Missing => tracing::info!("{}: running (no previous output)", p.stage.name),
            Status::Changed(why) => tracing::info!("{}: rerunning because {}", p.stage.name, why.join("; ")),
            Status::Blocked(_) => tracing::info!("{}: running (its inputs were just made)", p.stage.name),
            Status::Damaged(why) => tracing::warn!("{}: rebuilding because {}", p.stage.name, why.join("; ")),
        }
        let o = p.run(f)?;
        if o == Outcome::Skipped {
            tracing::info!("{}: up to date, skipped", p.stage.name);
        }
        out.push((p.stage.name.clone(), o));
        if matches!(select, Select::Until(u) if u == p.stage.name) {
            break;
        }
    }
    Ok(out)
}
