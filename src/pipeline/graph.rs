//! The stage graph of one pipeline cell (env variant × profile × seed): which stages exist,
//! what each reads, the config subset it keys on, and the code that runs it. `make pipeline`
//! runs it; `cari status` explains it.

use super::config::{Algo, BehaviorFallback, DatasetConfig, PipelineConfig, RealData};
use super::{Outcome, Stage, Status};
use crate::agents::behavior::{LevelPlan, level_plan, run_dir};
use crate::data::hdf5io::{InputFormat, read_hdf5};
use crate::data::{Domain, generate, mix, parquet};
use crate::envs::EnvModel;
use crate::envs::eval::Policy;
use crate::error::{Error, Result};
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
    fn as_str(self) -> &'static str {
        match self {
            Side::Target => "target",
            Side::Source => "source",
        }
    }
    fn domain(self) -> Domain {
        match self {
            Side::Target => Domain::Target,
            Side::Source => Domain::Source,
        }
    }
}

/// What a stage does.
#[derive(Debug, Clone)]
pub enum Task {
    /// Generate a D4RL-layout HDF5 in our env.
    Generate(Side),
    /// HDF5 → Parquet.
    Convert(Side),
    /// The cross-domain mix.
    Mix,
    /// Fit the method's k-th dynamics ensemble on the mix.
    FitModel(usize),
    /// Fit the CVAE rollout policy of a direction on the mix.
    FitRolloutPolicy(crate::models::fit::Direction),
    /// BMIL: its backward model (s′ → a, [s′, a] → s − s′) on the mix.
    FitBmil,
    /// DARA: domain classifiers and corrected source rewards.
    DaraReward,
    /// The fitted model (an ensemble, or BMIL's backward model) against the simulator, per domain.
    CheckModel,
    /// Model rollouts → imagined shards.
    Imagine,
    /// D_total = D_env ∪ D_model (hive directory of links).
    Merge,
    /// BCQ on D_total (or D_env), evaluated in the target dynamics.
    Train,
}

impl Task {
    /// Whether the stage saves its state as it goes and resumes there ([`Stage::run_resumable`]):
    /// the long ones.
    pub fn is_resumable(&self) -> bool {
        matches!(self, Task::Train | Task::FitModel(_) | Task::FitRolloutPolicy(_) | Task::FitBmil)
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

/// What a `check-*` stage keys on: the rows and horizon it checks and the two simulators.
fn check_config(cfg: &PipelineConfig) -> Value {
    json!({ "rows": 500, "horizon": 5, "source_dynamics": cfg.source.dynamics, "target_dynamics": cfg.target.dynamics })
}

/// Output dir of a cell: `<runs_dir>/<env>-<level>/<profile>/seed<k>`.
pub fn cell_dir(cfg: &PipelineConfig) -> PathBuf {
    cfg.runs_dir
        .join(format!("{}-{}", cfg.env.as_str(), cfg.level.as_str()))
        .join(&cfg.profile)
        .join(format!("seed{}", cfg.seed))
}

/// Resolves the behaviour of a generated dataset: random, or a level made from the SAC run
/// committed under `data/behavior/<env>-<dynamics>/` (`agents::behavior::level_plan`). With no
/// run there, `data.behavior_fallback` decides between an error and the random policy (the
/// manifest's `behavior_used` says which). Pure: callers that generate data log the substitution.
pub fn behavior(cfg: &PipelineConfig, side: &DatasetConfig, rows: usize) -> Result<LevelPlan> {
    let dir = behavior_checkpoint(cfg, side);
    if side.behavior == "random" || dir.join("behavior.json").exists() {
        return level_plan(&dir, &side.behavior, rows);
    }
    match cfg.data.behavior_fallback {
        BehaviorFallback::Random => {
            let mut p = level_plan(&dir, "random", rows)?;
            p.used = format!("random (stand-in for {})", side.behavior);
            Ok(p)
        }
        BehaviorFallback::Error => Err(Error::Invalid(format!(
            "behaviour policy `{}` needs the SAC run at {} (train it with `cari behavior train --env {} ...`, \
             set data.behavior_fallback = \"random\" to stand in the random policy, \
             or point target.file / source.file at an existing HDF5 dataset)",
            side.behavior,
            dir.display(),
            cfg.env.as_str(),
        ))),
    }
}

/// The behaviour run dir of a dataset side.
pub fn behavior_checkpoint(cfg: &PipelineConfig, side: &DatasetConfig) -> PathBuf {
    run_dir(&cfg.data.behavior_dir, cfg.env, &side.dynamics)
}

fn side_cfg(cfg: &PipelineConfig, side: Side) -> &DatasetConfig {
    match side {
        Side::Target => &cfg.target,
        Side::Source => &cfg.source,
    }
}

/// Name of BMIL's model stage (in a cell, and for `cari fit-bmil`).
pub const BMIL_FIT_STAGE: &str = "fit-bmil-backward";

/// The keyed config of BMIL's model stage; `cari fit-bmil` uses it too, so a standalone fit
/// and a cell's are the same stage.
pub fn bmil_fit_config(bc: &crate::models::bmil::BmilModelConfig) -> Value {
    json!({ "model": bc })
}

/// Name and keyed config of a dynamics-ensemble fit; `cari fit-model` uses them too, so a
/// standalone fit into a cell's stage dir is that cell's stage (its pipeline then skips it), which
/// lets a second core fit CABI's other direction beside the cell.
pub fn model_fit_stage(mc: &crate::models::fit::ModelConfig) -> (String, Value) {
    (format!("fit-model-{}", mc.label()), serde_json::to_value(mc).expect("json"))
}

/// The stage name of a CVAE rollout-policy fit (cell and `cari fit-rollout-policy`). A method
/// with its own CVAE budget (CABI's 200 steps at batch 256) gets a stage of its own,
/// `fit-rollout-policy-<direction>-s<steps>b<batch>`, so it never overwrites the policy that
/// ROMI and CARI share at the profile's budget.
pub fn rollout_policy_stage_name(
    direction: crate::models::fit::Direction,
    cc: &crate::models::cvae::CvaeConfig,
    own_budget: bool,
) -> String {
    let suffix = if own_budget { format!("-s{}b{}", cc.steps, cc.batch) } else { String::new() };
    format!("fit-rollout-policy-{}{suffix}", direction.as_str())
}

/// The keyed config of a CVAE rollout-policy fit (cell and `cari fit-rollout-policy`).
pub fn rollout_policy_config(direction: crate::models::fit::Direction, cc: &crate::models::cvae::CvaeConfig) -> Value {
    json!({ "direction": direction, "cvae": cc })
}

/// The keyed config of a model-rollout imagine stage (cell and `cari imagine`); CABI's cells add
/// their double-check settings under `cabi`.
pub fn imagine_config(env: crate::envs::EnvName, ic: &crate::imagine::ImagineConfig) -> Value {
    json!({ "env": env, "imagine": ic })
}

/// The keyed config of DARA's reward-correction stage (cell and `cari dara-reward`).
pub fn dara_config(d: &super::config::DaraConfig, steps: usize) -> Value {
    json!({ "dara": d, "steps": steps })
}

/// The keyed config of BMIL's imagine stage (also `cari imagine --noise-scale`). Traces start
/// from every row, so the row budget and the start weights of other imaginations are not in it.
pub fn bmil_imagine_config(
    env: crate::envs::EnvName,
    horizon: usize,
    chunk: usize,
    b: &super::config::BmilConfig,
) -> Value {
    json!({ "env": env, "horizon": horizon, "chunk": chunk, "bmil": b })
}

/// The stages of a cell, in run order.
pub fn plan(cfg: &PipelineConfig) -> Result<Vec<Planned>> {
    let root = cell_dir(cfg);
    let mut out = Vec::new();
    let mut converted = Vec::new();
    for side in [Side::Target, Side::Source] {
        let sc = side_cfg(cfg, side);
        let (raw, format) = match &sc.file {
            Some(f) => (f.clone(), sc.format),
            None => {
                let rows = match side {
                    Side::Target => cfg.data.target_rows,
                    Side::Source => cfg.data.source_rows,
                };
                let plan = behavior(cfg, sc, rows)?;
                let used = plan.used;
                let inputs = plan
                    .files
                    .into_iter()
                    .map(|f| (format!("behavior:{}", f.file_name().map_or("".into(), |n| n.to_string_lossy())), f))
                    .collect();
                let name = format!("generate-{}", side.as_str());
                let dir = root.join(&name);
                out.push(Planned {
                    stage: Stage {
                        name,
                        dir: dir.clone(),
                        inputs,
                        config: json!({
                            "env": cfg.env, "level": cfg.level, "rows": rows, "dynamics": sc.dynamics,
                            "behavior": sc.behavior, "behavior_used": used,
                        }),
                        seed: cfg.seed,
                        version: 1,
                    },
                    task: Task::Generate(side),
                });
                (dir.join("dataset.hdf5"), InputFormat::D4rl)
            }
        };
        let name = format!("convert-{}", side.as_str());
        let dir = root.join(&name);
        out.push(Planned {
            stage: Stage {
                name,
                dir: dir.clone(),
                inputs: vec![("hdf5".into(), raw)],
                config: json!({ "format": format, "domain": side.domain() }),
                seed: cfg.seed,
                version: 1,
            },
            task: Task::Convert(side),
        });
        converted.push(dir.join("data.parquet"));
    }
    // `mix` (or `mix-first`: a medium-expert mix of the first rows only, `mix.medium_expert`);
    // every stage fitted on it carries the same suffix, so both mixes can live in one cell.
    let tag = cfg.mix_tag();
    let mix_name = format!("mix{tag}");
    out.push(Planned {
        stage: Stage {
            name: mix_name.clone(),
            dir: root.join(&mix_name),
            inputs: vec![("target".into(), converted[0].clone()), ("source".into(), converted[1].clone())],
            config: json!({ "target_fraction": cfg.mix.target_fraction, "both_ends": cfg.mix_both_ends() }),
            seed: cfg.seed,
            version: 2,
        },
        task: Task::Mix,
    });
    let mix_file = root.join(&mix_name).join("data.parquet");
    // Models (CABI: both directions), each with its simulator check and, where the method uses
    // one, its CVAE rollout policy. Stage names carry the model's label, so methods that fit
    // the same model in a cell share the stage.
    let mut models: Vec<PathBuf> = Vec::new();
    let mut policies: Vec<PathBuf> = Vec::new();
    for (k, mc) in cfg.model_configs().into_iter().enumerate() {
        let (fit_name, fit_config) = model_fit_stage(&mc);
        let fit_name = format!("{fit_name}{tag}");
        let model_file = root.join(&fit_name).join(super::stages::MODEL_FILE);
        out.push(Planned {
            stage: Stage {
                name: fit_name.clone(),
                dir: root.join(&fit_name),
                inputs: vec![("data".into(), mix_file.clone())],
                config: fit_config,
                seed: cfg.seed,
                version: 1,
            },
            task: Task::FitModel(k),
        });
        out.push(Planned {
            stage: Stage {
                name: format!("check-model-{}{tag}", mc.label()),
                dir: root.join(format!("check-model-{}{tag}", mc.label())),
                inputs: vec![("data".into(), mix_file.clone()), ("model".into(), model_file.clone())],
                config: check_config(cfg),
                seed: cfg.seed,
                version: 1,
            },
            task: Task::CheckModel,
        });
        models.push(model_file);
        if let Some(cc) = cfg.cvae_config() {
            let own = cfg.rollout_policy.as_ref().is_some_and(|r| r.own_budget());
            let name = format!("{}{tag}", rollout_policy_stage_name(mc.direction, &cc, own));
            policies.push(root.join(&name).join(super::stages::POLICY_FILE));
            out.push(Planned {
                stage: Stage {
                    dir: root.join(&name),
                    name,
                    inputs: vec![("data".into(), mix_file.clone())],
                    config: rollout_policy_config(mc.direction, &cc),
                    seed: cfg.seed,
                    version: 1,
                },
                task: Task::FitRolloutPolicy(mc.direction),
            });
        }
    }
    if let Some(bc) = cfg.bmil_model_config() {
        let name = format!("{BMIL_FIT_STAGE}{tag}");
        let bmil_model = root.join(&name).join(super::stages::MODEL_FILE);
        models.push(bmil_model.clone());
        out.push(Planned {
            stage: Stage {
                dir: root.join(&name),
                name,
                inputs: vec![("data".into(), mix_file.clone())],
                config: bmil_fit_config(&bc),
                seed: cfg.seed,
                version: 1,
            },
            task: Task::FitBmil,
        });
        out.push(Planned {
            stage: Stage {
                name: format!("check-bmil-backward{tag}"),
                dir: root.join(format!("check-bmil-backward{tag}")),
                inputs: vec![("data".into(), mix_file.clone()), ("model".into(), bmil_model)],
                config: check_config(cfg),
                seed: cfg.seed,
                version: 1,
            },
            task: Task::CheckModel,
        });
    }
    let mdir = root.join(cfg.method_dir());
    if let Some(ic) = cfg.imagine_config() {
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
        let mut config = match &cfg.bmil {
            Some(b) => bmil_imagine_config(cfg.env, ic.horizon, ic.chunk, b),
            None => imagine_config(cfg.env, &ic),
        };
        if let Some(c) = &cfg.cabi {
            config["cabi"] = serde_json::to_value(c).expect("json");
        }
        if starts == RealData::TargetFull {
            config["starts"] = json!(starts);
        }
        out.push(Planned {
            stage: Stage {
                name: "imagine".into(),
                dir: mdir.join("imagine"),
                inputs,
                config,
                seed: cfg.seed,
                // CABI's 2: the double check pairs elites by position and the disagreement leaves
                // the reward out (imagine::cabi). The other methods' imagination is unchanged.
                version: if cfg.cabi.is_some() { 2 } else { 1 },
            },
            task: Task::Imagine,
        });
        out.push(Planned {
            stage: Stage {
                name: "merge".into(),
                dir: mdir.join("merge"),
                inputs: vec![("real".into(), mix_file.clone()), ("imagined".into(), mdir.join("imagine"))],
                config: json!({}),
                seed: cfg.seed,
                version: 1,
            },
            task: Task::Merge,
        });
    }
    if let Some(d) = &cfg.dara {
        out.push(Planned {
            stage: Stage {
                name: "dara-reward".into(),
                dir: mdir.join("dara-reward"),
                inputs: vec![("data".into(), mix_file.clone())],
                config: dara_config(d, cfg.budget.classifier_steps),
                seed: cfg.seed,
                version: 1,
            },
            task: Task::DaraReward,
        });
    }
    let train_input = match out.iter().rev().find(|p| matches!(p.task, Task::Merge | Task::DaraReward)) {
        Some(p) if matches!(p.task, Task::Merge) => p.stage.dir.clone(),
        Some(p) => p.stage.dir.join("data.parquet"),
        None => mix_file.clone(),
    };
    let mut inputs = vec![("data".to_string(), train_input)];
    if cfg.train.bcq_real_data == RealData::TargetFull {
        inputs.push(("real".into(), root.join("convert-target").join("data.parquet")));
    }
    out.push(Planned {
        stage: Stage {
            name: cfg.train_dir_name(),
            dir: root.join(cfg.method_dir()).join(cfg.train_dir_name()),
            inputs,
            config: match cfg.learner() {
                Algo::Bcq => json!({
                    "algo": "bcq", "env": cfg.env, "bcq": cfg.bcq_config(), "budget": cfg.train_budget(),
                    "bcq_real_data": cfg.train.bcq_real_data,
                }),
                Algo::Bc => json!({
                    "algo": "bc", "env": cfg.env, "bc": crate::agents::bc::BcConfig::default(),
                    "budget": cfg.train_budget(), "trace_schedule": cfg.train.trace_schedule,
                    "max_trace": cfg.imagine_config().map_or(0, |i| i.horizon),
                }),
                other => {
                    let bcq = cfg.bcq_config();
                    json!({
                        "algo": other.as_str(), "env": cfg.env, "learner": learner_config(cfg, other),
                        "budget": cfg.train_budget(), "real_data": cfg.train.bcq_real_data,
                        "imagined_per_batch": cfg.imagined_per_100(), "weighted_real": bcq.weighted_real,
                    })
                }
            },
            seed: cfg.seed,
            version: 1,
        },
        task: Task::Train,
    });
    Ok(out)
}

/// The hyperparameters of a learner that is not a method's own, as its registry reads them.
pub fn learner_config(cfg: &PipelineConfig, algo: Algo) -> Value {
    match algo {
        Algo::Td3bc => serde_json::to_value(&cfg.learner.td3bc).expect("json"),
        Algo::Iql => serde_json::to_value(&cfg.learner.iql).expect("json"),
        Algo::Bcq => serde_json::to_value(cfg.bcq_config()).expect("json"),
        Algo::Bc => serde_json::to_value(crate::agents::bc::BcConfig::default()).expect("json"),
    }
}

/// Footer pairs recording a stage's provenance inside its Parquet outputs.
pub fn provenance(stage: &Stage) -> Result<Vec<(String, String)>> {
    let inputs = stage.input_records()?;
    let p = json!({
        "stage": stage.name,
        "key": stage.key(&inputs),
        "code_version": stage.code_version(),
        "git_commit": super::GIT_COMMIT,
        "config": stage.config,
        "inputs": inputs.iter().map(|i| json!({"label": i.label, "blake3": i.hash})).collect::<Vec<_>>(),
    });
    Ok(vec![(parquet::KEY_PROVENANCE.to_string(), p.to_string())])
}

/// `resume`: where a train stage keeps its resumable state (computed once by the caller).
fn run_task(cfg: &PipelineConfig, p: &Planned, tmp: &Path, resume: Option<&Path>) -> Result<Value> {
    match &p.task {
        Task::Generate(side) => {
            let sc = side_cfg(cfg, *side);
            let rows = p.stage.config["rows"].as_u64().expect("rows") as usize;
            let plan = behavior(cfg, sc, rows)?;
            let used = plan.used.clone();
            if used.starts_with("random (stand-in") {
                tracing::warn!(
                    "{}: behaviour `{}` has no checkpoint at {} yet; using the uniform-random policy instead \
                     (data.behavior_fallback = \"random\"; recorded as behavior_used in the manifest)",
                    p.stage.name,
                    sc.behavior,
                    behavior_checkpoint(cfg, sc).display()
                );
            }
            let model = EnvModel::new(cfg.env, &sc.dynamics)?;
            let purpose = format!("generate-{}", side.as_str());
            let parts: Vec<(&dyn Policy, usize)> = plan.parts.iter().map(|(p, n)| (p.as_ref(), *n)).collect();
            let t = generate::rollout_parts(&model, &parts, cfg.seed, &purpose, side.domain())?;
            let rets = t.episode_returns();
            generate::write_d4rl(
                &t,
                &tmp.join("dataset.hdf5"),
                &[
                    ("algorithm", json!(used)),
                    ("env", json!(cfg.env.as_str())),
                    ("level", json!(cfg.level.as_str())),
                    ("dynamics", json!(sc.dynamics.label())),
                    ("seed", json!(cfg.seed as i64)),
                    ("generator", json!(format!("cari {}", env!("CARGO_PKG_VERSION")))),
                ],
            )?;
            let mean = rets.iter().sum::<f64>() / rets.len().max(1) as f64;
            // A "medium" policy can reach ⅓ of the expert's return by balancing in place until
            // the time limit (1 alive bonus per step): say so, as it is no locomotion data.
            let (total, rows) = (rets.iter().sum::<f64>(), t.len() as f64);
            let mean_len = rows / rets.len().max(1) as f64;
            // (One policy's data only: a medium-replay mixes in SAC's first, falling policies.)
            if matches!(sc.behavior.as_str(), "medium" | "expert") && crate::agents::behavior::stands_still(total, rows)
            {
                tracing::warn!(
                    "{}: the `{}` policy mostly stands still: {mean_len:.0} steps per episode, {:.1} % of the return \
                     from moving (the rest is the alive bonus); see the behaviour run's README",
                    p.stage.name,
                    sc.behavior,
                    100.0 * (total - rows) / total
                );
            }
            Ok(json!({
                "rows": t.len(), "episodes": rets.len(), "behavior_used": used,
                "return_mean": mean, "normalized_score_mean": cfg.env.normalized_score(mean),
            }))
        }
        Task::Convert(side) => {
            let input = &p.stage.inputs[0].1;
            let fmt = side_cfg(cfg, *side).file.as_ref().map_or(InputFormat::D4rl, |_| side_cfg(cfg, *side).format);
            let c = read_hdf5(input, fmt, Some(side.domain()))?;
            let mut footer = provenance(&p.stage)?;
            footer.push(("d4rl.metadata".into(), c.metadata.to_string()));
            parquet::write_table(&c.table, &tmp.join("data.parquet"), &footer)?;
            Ok(serde_json::to_value(&c.report).expect("json"))
        }
        Task::Mix => {
            let (tp, sp) = (&p.stage.inputs[0].1, &p.stage.inputs[1].1);
            let t = parquet::read_table(tp)?;
            let s = parquet::read_table(sp)?;
            let both = p.stage.config["both_ends"].as_bool().unwrap_or(false);
            let (m, rep) = mix::mix(&t, &s, cfg.mix.target_fraction, both, tp, sp)?;
            parquet::write_table(&m, &tmp.join("data.parquet"), &provenance(&p.stage)?)?;
            Ok(serde_json::to_value(&rep).expect("json"))
        }
        Task::FitModel(k) => {
            let mc = cfg.model_configs().swap_remove(*k);
            super::stages::fit_model(&p.stage.inputs[0].1, &mc, cfg.seed, tmp, resume, super::stages::FIT_CHECKPOINT_S)
        }
        Task::FitRolloutPolicy(dir) => {
            let cc = cfg.cvae_config().expect("planned only with a CVAE");
            super::stages::fit_rollout_policy(
                &p.stage.inputs[0].1,
                *dir,
                &cc,
                cfg.seed,
                tmp,
                resume,
                super::stages::FIT_CHECKPOINT_S,
            )
        }
        Task::FitBmil => {
            let bc = cfg.bmil_model_config().expect("planned only for BMIL");
            super::stages::fit_bmil(&p.stage.inputs[0].1, &bc, cfg.seed, tmp, resume, super::stages::FIT_CHECKPOINT_S)
        }
        Task::DaraReward => {
            let d = cfg.dara.as_ref().expect("planned only for DARA");
            super::stages::dara_reward(
                &p.stage.inputs[0].1,
                d,
                cfg.budget.classifier_steps,
                cfg.seed,
                tmp,
                &provenance(&p.stage)?,
            )
        }
        Task::Imagine => {
            let ic = cfg.imagine_config().expect("planned only with imagine");
            let input = |l: &str| p.stage.inputs.iter().find(|(x, _)| x == l).map(|(_, p)| p.as_path());
            let footer = provenance(&p.stage)?;
            if let Some(b) = &cfg.bmil {
                let model = input("model").expect("model");
                return super::stages::imagine_bmil(
                    &p.stage.inputs[0].1,
                    model,
                    ic.horizon,
                    ic.chunk,
                    b.noise_scale,
                    cfg.seed,
                    tmp,
                    &footer,
                );
            }
            match &cfg.cabi {
                None => super::stages::imagine(
                    &p.stage.inputs[0].1,
                    &p.stage.inputs[1].1,
                    input("policy"),
                    cfg.env,
                    &ic,
                    cfg.seed,
                    tmp,
                    &footer,
                ),
                Some(c) => {
                    let cc = crate::imagine::cabi::CabiImagine {
                        horizon: ic.horizon,
                        chunk: ic.chunk,
                        target_rows: ic.target_rows,
                        top_k: c.top_k,
                        reward_penalty: c.reward_penalty,
                        clip_velocities_from: ic.clip_obs.then(|| cfg.env.velocity_start()),
                    };
                    let models = [input("model").expect("model"), input("model2").expect("model2")];
                    let policies = [input("policy"), input("policy2")];
                    super::stages::imagine_cabi(&p.stage.inputs[0].1, models, policies, &cc, cfg.seed, tmp, &footer)
                }
            }
        }
        Task::Merge => super::stages::merge(&p.stage.inputs[0].1, &p.stage.inputs[1].1, tmp),
        Task::Train if matches!(cfg.learner(), Algo::Td3bc | Algo::Iql) => {
            let real = p.stage.inputs.iter().find(|(l, _)| l == "real").map(|(_, p)| p.as_path());
            let bcq = cfg.bcq_config();
            super::stages::train_learner(
                &p.stage.inputs[0].1,
                real,
                cfg.env,
                cfg.learner().as_str(),
                &learner_config(cfg, cfg.learner()),
                cfg.imagined_per_100(),
                bcq.weighted_real,
                &cfg.train_budget(),
                cfg.seed,
                tmp,
                resume,
            )
        }
        Task::Train if cfg.learner() == Algo::Bc => {
            let max_trace = p.stage.config["max_trace"].as_u64().unwrap_or(0) as usize;
            super::stages::train_bc(
                &p.stage.inputs[0].1,
                cfg.env,
                &crate::agents::bc::BcConfig::default(),
                &cfg.train_budget(),
                cfg.train.trace_schedule.then_some(max_trace),
                cfg.seed,
                tmp,
                resume,
            )
        }
        Task::Train => {
            let real = p.stage.inputs.iter().find(|(l, _)| l == "real").map(|(_, p)| p.as_path());
            super::stages::train_bcq(
                &p.stage.inputs[0].1,
                real,
                cfg.env,
                &cfg.bcq_config(),
                &cfg.train_budget(),
                cfg.seed,
                tmp,
                resume,
            )
        }
        Task::CheckModel => {
            let t = parquet::read_table(&p.stage.inputs[0].1)?;
            let sims = vec![
                (Domain::Target, EnvModel::new(cfg.env, &cfg.target.dynamics)?),
                (Domain::Source, EnvModel::new(cfg.env, &cfg.source.dynamics)?),
            ];
            let (dir, r) = crate::models::check::check_saved(&p.stage.inputs[1].1, &t, &sims, 500, 5, cfg.seed)?;
            let v = json!({ "direction": dir, "domains": r });
            let path = tmp.join("check.json");
            std::fs::write(&path, serde_json::to_string_pretty(&v).expect("json")).map_err(|e| Error::io(&path, e))?;
            for d in &r {
                let action = d.action_mse.map_or(String::new(), |m| format!(", action MSE {m:.5}"));
                tracing::info!(
                    "{}: {} rows: one-step MSE {:.5}, re-simulated {:?}, {}-step {:?}{action}",
                    p.stage.name,
                    d.domain.as_str(),
                    d.one_step_mse,
                    d.resim_mse,
                    d.multi_step_mse.len(),
                    d.multi_step_mse.last()
                );
            }
            Ok(v)
        }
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
    for rc in [root.join("resolved-config.toml"), own.join("resolved-config.toml")] {
        std::fs::write(&rc, &text).map_err(|e| Error::io(&rc, e))?;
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
        let o = if p.task.is_resumable() {
            p.stage.run_resumable(f, |tmp, resume| run_task(cfg, &p, tmp, Some(resume)))?
        } else {
            p.stage.run(f, |tmp| run_task(cfg, &p, tmp, None))?
        };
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
