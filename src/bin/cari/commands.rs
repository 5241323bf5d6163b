//! One function per subcommand: each turns its parsed arguments into library calls and prints
//! what the user asked for. Logs go to stderr (`tracing`), results to stdout.

use crate::args::*;
use anyhow::{Context, Result};
use cari::data::hdf5io::InputFormat;
use cari::data::{Domain, npy, parquet};
use cari::envs::eval::Policy;
use cari::envs::{Dynamics, EnvModel, replay};
use cari::pipeline::config::RealData;
use cari::pipeline::config::{Algo, resolve};
use cari::pipeline::task::{
    ConvertSpec, DaraSpec, Fit, ImagineSpec, MixSpec, Planned, RolloutPolicySpec, Task, TrainSpec,
};
use cari::pipeline::{Outcome, Status, graph};
use serde_json::json;
use std::path::PathBuf;

/// Runs one parsed subcommand; `threads` is the global `--threads` (a study divides it among
/// its cells).
pub fn run(cmd: Cmd, threads: Option<usize>) -> Result<()> {
    match cmd {
        Cmd::Convert(a) => convert(a),
        Cmd::Mix(a) => mix(a),
        Cmd::Inspect(a) => inspect(a),
        Cmd::Generate(a) => generate(a),
        Cmd::Env(EnvCmd::Replay(a)) => env_replay(a),
        Cmd::Env(EnvCmd::Info(a)) => env_info(a),
        Cmd::Evaluate(a) => evaluate(a),
        Cmd::Pipeline(a) => pipeline(a),
        Cmd::FitModel(a) => fit_model(a),
        Cmd::FitBmil(a) => fit_bmil(a),
        Cmd::FitRolloutPolicy(a) => fit_rollout_policy(a),
        Cmd::Imagine(a) if a.noise_scale.is_some() => imagine_bmil(a),
        Cmd::Imagine(a) => imagine(a),
        Cmd::Merge(a) => merge(a),
        Cmd::Train(a) => train(a),
        Cmd::Study(a) => study(a, threads),
        Cmd::Report(a) => report(a),
        Cmd::Verify(a) => verify(a),
        Cmd::DaraReward(a) => dara_reward(a),
        Cmd::Behavior(BehaviorCmd::Train(a)) => behavior_train(a),
        Cmd::Behavior(BehaviorCmd::Eval(a)) => behavior_eval(a),
        Cmd::Behavior(BehaviorCmd::Calibrate(a)) => behavior_calibrate(a),
        Cmd::Model(ModelCmd::Check(a)) => model_check(a),
        Cmd::BenchNn { workload, steps } => bench_nn(&workload, steps),
        Cmd::Devices => devices(),
        Cmd::Predict(a) => predict(a),
        Cmd::Status(a) => status(a),
    }
}

fn convert(a: ConvertArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    // The domain is keyed: resolve the default (source for DARA files) before the key is made.
    let domain = match a.domain {
        Some(d) => d.into(),
        None => {
            let fmt = match a.format {
                InputFormat::Auto => cari::data::hdf5io::detect_format(&a.input)?,
                f => f,
            };
            cari::data::hdf5io::default_domain(fmt)
        }
    };
    let base = format!("convert-{}", domain.as_str());
    let task = Task::Convert(ConvertSpec { format: a.format, domain });
    let p =
        Planned::new(stage_name(&a.out, &base), a.out.clone(), vec![("hdf5".into(), a.input.clone())], a.seed, task);
    let (out_file, report) = match one_file_or_stage(&p, &a.out, a.force)? {
        Some((file, report)) => (file, report),
        None => return Ok(()),
    };
    let r = &report;
    tracing::info!(
        "{} -> {}: {} rows ({} in, format {}, {} episodes, rebuilt next_observations: {}, dropped {}, repaired timeouts {}, terminal+timeout {}) in {:.2}s",
        a.input.display(),
        out_file.display(),
        r["rows_out"],
        r["rows_in"],
        r["format"].as_str().unwrap_or("?"),
        r["episodes"],
        r["rebuilt_next_observations"],
        r["dropped_rows"],
        r["repaired_timeouts"],
        r["terminal_and_timeout"],
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Runs a one-table stage (convert, mix) into `out`: a `*.parquet` path gets the file alone,
/// anything else is the stage's dir (with its manifest; skipped when up to date, said on
/// stdout). Returns the file written and the stage's report, or `None` when nothing ran.
fn one_file_or_stage(p: &Planned, out: &std::path::Path, force: bool) -> Result<Option<(PathBuf, serde_json::Value)>> {
    if out.extension().is_some_and(|e| e == "parquet") {
        return Ok(Some((out.to_path_buf(), p.write_file(out)?)));
    }
    match p.run(force)? {
        Outcome::Skipped => {
            println!("{}: {UP_TO_DATE}", out.display());
            Ok(None)
        }
        Outcome::Ran(_) => {
            let m = cari::pipeline::read_manifest(&out.join(cari::pipeline::MANIFEST))?;
            Ok(Some((out.join("data.parquet"), m.metrics)))
        }
    }
}

fn mix(a: MixArgs) -> Result<()> {
    let task = Task::Mix(MixSpec { target_fraction: a.target_fraction, both_ends: a.both_ends, dynamics: vec![] });
    let inputs = vec![("target".into(), a.target.clone()), ("source".into(), a.source.clone())];
    let p = Planned::new(stage_name(&a.out, "mix"), a.out.clone(), inputs, a.seed, task);
    if let Some((file, rep)) = one_file_or_stage(&p, &a.out, a.force)? {
        tracing::info!(
            "mix -> {}: {} target rows (of {}) + {} source rows",
            file.display(),
            rep["target_rows"],
            rep["target_rows_in"],
            rep["source_rows"]
        );
    }
    Ok(())
}

fn inspect(a: InspectArgs) -> Result<()> {
    let s = cari::data::inspect::inspect(&a.path)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        print!("{s}");
    }
    Ok(())
}

fn generate(a: GenerateArgs) -> Result<()> {
    let model = a.env.model()?;
    let (name, t) = match &a.behavior {
        None => {
            let p = policy(a.policy);
            (
                p.name(),
                cari::data::generate::rollout_dataset(&model, p.as_ref(), a.rows, a.seed, "generate", Domain::Target)?,
            )
        }
        Some(dir) => {
            let plan = cari::behavior::level_plan(dir, &a.level, a.rows)?;
            let t = plan.rollout(&model, a.seed, "generate", Domain::Target)?;
            (plan.used, t)
        }
    };
    cari::data::generate::write_d4rl(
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
    Ok(())
}

fn env_replay(a: ReplayArgs) -> Result<()> {
    let model = a.env.model()?;
    let init = npy::read_f64_matrix(&a.init)?;
    let acts = npy::read_f64_matrix(&a.actions)?;
    let r = replay::replay(&model, &init, &acts, &a.init, &a.actions)?;
    let prov = json!({"stage": "env-replay", "env": model.name.as_str(), "dynamics": model.dynamics, "git_commit": cari::pipeline::GIT_COMMIT});
    replay::write_replay(&r, &a.out, &[(parquet::KEY_PROVENANCE.to_string(), prov.to_string())])?;
    let eps = r.episode.last().map_or(0, |e| e + 1);
    tracing::info!("{}: {} steps, {} episodes", a.out.display(), r.rewards.len(), eps);
    Ok(())
}

fn env_info(a: EnvArgs) -> Result<()> {
    let m = a.model()?;
    let info = json!({
        "env": m.name.as_str(), "dynamics": m.dynamics, "label": m.dynamics.label(),
        "obs_dim": m.name.obs_dim(), "act_dim": m.name.act_dim(), "nq": m.nq(), "nv": m.nv(),
        "bodies": m.body_names(), "body_mass": m.body_masses(),
        "ref_min_score": m.name.ref_scores().0, "ref_max_score": m.name.ref_scores().1,
    });
    println!("{}", serde_json::to_string_pretty(&info)?);
    Ok(())
}

fn evaluate(a: EvaluateArgs) -> Result<()> {
    let model = a.env.model()?;
    let p: Box<dyn Policy> = match (&a.agent, &a.actor) {
        (Some(p), _) => {
            let f = in_stage_dir(p, cari::agents::AGENT_FILE);
            cari::agents::load_agent(&f)?
        }
        (None, Some(f)) => {
            let dir = f.parent().unwrap_or(std::path::Path::new("."));
            let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            Box::new(cari::behavior::load_actor(dir, &name, &format!("sac {}", f.display()), false)?)
        }
        (None, None) => policy(a.policy),
    };
    if let Some(g) = &a.dynamics_grid {
        return evaluate_grid(&a, g, p.as_ref());
    }
    let r = cari::envs::eval::evaluate(&model, p.as_ref(), a.episodes, a.seed)?;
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
    Ok(())
}

/// `cari evaluate --dynamics-grid`: one row per grid point, printed and written as Parquet.
fn evaluate_grid(a: &EvaluateArgs, grid: &str, policy: &dyn Policy) -> Result<()> {
    let g = cari::envs::DynamicsGrid::named(grid)?;
    let rs = cari::envs::eval::evaluate_grid(a.env.env, policy, &g.point, a.episodes, a.seed)?;
    let single: Vec<(String, f64)> = g.point.iter().map(|d| d.body_factor()).collect();
    if a.json {
        let rows: Vec<serde_json::Value> =
            rs.iter().zip(&g.point).map(|(r, d)| json!({ "dynamics": d, "label": r.dynamics, "result": r })).collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!("{} {} over {} dynamics, {} episodes each:", a.env.env.as_str(), policy.name(), rs.len(), a.episodes);
        println!("{:<28} {:>8} {:>10} {:>10} {:>8}", "dynamics", "factor", "return", "normalized", "length");
        for (r, (_, f)) in rs.iter().zip(&single) {
            println!(
                "{:<28} {:>8} {:>10.1} {:>10.1} {:>8.1}",
                r.dynamics,
                if f.is_finite() { format!("x{f}") } else { "-".into() },
                r.return_mean,
                r.normalized_score,
                r.length_mean()
            );
        }
    }
    if let Some(out) = &a.out {
        let agent = match (&a.agent, &a.actor) {
            (Some(p), _) => Some(in_stage_dir(p, cari::agents::AGENT_FILE)),
            (None, f) => f.clone(),
        };
        let hash = agent.as_deref().map(cari::pipeline::hash_file).transpose()?;
        let prov = json!({
            "command": "evaluate --dynamics-grid", "env": a.env.env.as_str(), "policy": policy.name(),
            "agent": agent, "agent_blake3": hash, "episodes": a.episodes, "seed": a.seed, "grid": grid,
        });
        let footer = [(parquet::KEY_PROVENANCE.to_string(), prov.to_string())];
        parquet::write_robustness(out, &g.point, &rs, a.episodes, &footer)?;
        tracing::info!("{} points -> {}", rs.len(), out.display());
    }
    Ok(())
}

fn pipeline(a: PipelineArgs) -> Result<()> {
    let (cfg, table) = resolve(&request(&a.cell))?;
    let dir = graph::cell_dir(&cfg);
    let select = match (&a.until, a.only.is_empty()) {
        (Some(u), _) => graph::Select::Until(u),
        (None, false) => graph::Select::Only(&a.only),
        (None, true) => graph::Select::All,
    };
    let out = graph::run(&cfg, &table, &a.force, select)?;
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
    let train = dir.join(cfg.method_dir()).join(cfg.train_dir_name());
    if let Ok(m) = cari::pipeline::read_manifest(&train.join(cari::pipeline::MANIFEST)) {
        println!(
            "{}{} on {} (profile `{}`, seed {}): final normalized score {:.2}, best {:.2} (curve: {})",
            cfg.method,
            if cfg.train_dir_name() == "train" { String::new() } else { format!(" with {}", cfg.learner().as_str()) },
            a.cell.env,
            cfg.profile,
            cfg.seed,
            m.metrics["final_normalized_score"].as_f64().unwrap_or(f64::NAN),
            m.metrics["best_normalized_score"].as_f64().unwrap_or(f64::NAN),
            train.join("curve.csv").display()
        );
        if let Some(r) = m.metrics["reported_normalized_score"].as_f64() {
            println!(
                "  as the paper reports it: {r:.2} (the best evaluation's checkpoint, step {}, re-evaluated over {} episodes)",
                m.metrics["reported_step"], m.metrics["reported_episodes"]
            );
        }
        if let Some(about) = &cfg.profile_about {
            println!("profile `{}`: {about}", cfg.profile);
        }
        if let Some(results) = &a.results {
            let r = cari::pipeline::record::write(
                results,
                &a.cell.profile,
                &a.cell.env,
                cfg.seed,
                &dir,
                &cfg.method_dir(),
                &cfg.train_dir_name(),
            )?;
            println!("recorded in {}", r.display());
        }
    } else if a.results.is_some() {
        tracing::warn!("no train stage output yet (--until?): nothing to record");
    }
    Ok(())
}

fn verify(a: VerifyArgs) -> Result<()> {
    use cari::pipeline::verify;
    let records = a.results.as_os_str() != "none" && a.results.is_dir();
    if !a.runs_dir.is_dir() && !records {
        return Err(cari::Error::Invalid(format!(
            "{}: no such runs dir, and no results dir at {} (pass the dirs your pipelines write to)",
            a.runs_dir.display(),
            a.results.display()
        ))
        .into());
    }
    let t0 = std::time::Instant::now();
    let runs = verify::verify_runs(&a.runs_dir);
    let mut bad = 0;
    for (dir, why) in &runs.unreadable {
        println!("damaged: {}: {why}", dir.display());
        bad += 1;
    }
    for (dir, damage) in &runs.damaged {
        for d in damage {
            println!("damaged: {}: {d}", dir.display());
        }
        bad += 1;
    }
    if !a.runs_dir.is_dir() {
        println!("{}: no runs dir here, nothing to hash", a.runs_dir.display());
    } else {
        println!(
            "{}: {} stages, {} files ({:.1} MB; {} hard links to them counted once) hashed in {:.1} s: {}",
            a.runs_dir.display(),
            runs.stages,
            runs.files,
            runs.bytes as f64 / 1e6,
            runs.shared,
            t0.elapsed().as_secs_f64(),
            if bad == 0 {
                "all intact".to_string()
            } else {
                format!("{bad} damaged (the next pipeline run rebuilds them)")
            }
        );
    }
    if records {
        let recs = verify::verify_records(&a.results);
        for p in &recs.problems {
            println!("record: {p}");
        }
        println!(
            "{}: {} records ({} compared with their run dir here): {}",
            a.results.display(),
            recs.records,
            recs.compared,
            if recs.problems.is_empty() {
                "all consistent".to_string()
            } else {
                format!("{} problems", recs.problems.len())
            }
        );
        bad += recs.problems.len();
    }
    if bad > 0 {
        anyhow::bail!("verification found {bad} problem(s), listed above");
    }
    Ok(())
}

fn fit_model(a: FitModelArgs) -> Result<()> {
    if a.elites > a.members {
        return Err(cari::Error::Invalid(format!(
            "--elites {} > --members {}: the elites are chosen among the members",
            a.elites, a.members
        ))
        .into());
    }
    let mc = cari::models::fit::ModelConfig {
        hidden: a.hidden,
        direction: a.direction,
        context: a.context,
        exclude_terminals: !a.keep_terminals,
        members: a.members,
        elites: a.elites,
        max_epochs: a.max_epochs,
        max_rows: a.max_rows,
        device: cari::pipeline::stages::gpu_identity(a.device)?,
        recipe: a.recipe,
        fixed_epochs: a.fixed_epochs,
    };
    let name = graph::model_fit_name(&mc);
    let task = Task::FitModel(Fit { config: mc, checkpoint_s: a.checkpoint_every_s });
    let outcome = a.stage.planned(&name, vec![("data".into(), a.data.clone())], task).run(a.stage.force)?;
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
    Ok(())
}

fn fit_bmil(a: FitBmilArgs) -> Result<()> {
    let model = cari::models::bmil::BmilModelConfig { max_epochs: a.max_epochs, ..Default::default() };
    let task = Task::FitBmil(Fit { config: model, checkpoint_s: a.checkpoint_every_s });
    let outcome =
        a.stage.planned(graph::BMIL_FIT_STAGE, vec![("data".into(), a.data.clone())], task).run(a.stage.force)?;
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
    Ok(())
}

fn fit_rollout_policy(a: FitPolicyArgs) -> Result<()> {
    let cvae =
        cari::models::cvae::CvaeConfig { steps: a.steps, batch: a.batch, hidden: a.hidden, ..Default::default() };
    let name = graph::rollout_policy_stage_name(a.direction, &cvae, a.own_budget);
    let device = cari::pipeline::stages::gpu_identity(a.device)?;
    let spec = RolloutPolicySpec { direction: a.direction, cvae, device };
    let task = Task::FitRolloutPolicy(Fit { config: spec, checkpoint_s: a.checkpoint_every_s });
    let outcome = a.stage.planned(&name, vec![("data".into(), a.data.clone())], task).run(a.stage.force)?;
    print_outcome(&a.stage.out, outcome, |m| {
        format!(
            "{} steps, recon {} -> {}, {:.1}s",
            a.steps, m.metrics["first_recon"], m.metrics["final_recon"], m.wall_s
        )
    })?;
    Ok(())
}

fn imagine_starts(a: &ImagineArgs) -> RealData {
    if a.target_full_starts { RealData::TargetFull } else { RealData::Mix }
}

fn imagine_bmil(a: ImagineArgs) -> Result<()> {
    let model = in_stage_dir(&a.model, cari::pipeline::stages::MODEL_FILE);
    let bmil = cari::pipeline::config::BmilConfig::drawn_once(a.noise_scale.expect("checked"));
    let spec = ImagineSpec::Bmil {
        env: a.env,
        horizon: a.horizon,
        chunk: a.chunk,
        bmil,
        starts: imagine_starts(&a),
        start_dynamics: None,
    };
    let inputs = vec![("data".to_string(), a.data.clone()), ("model".to_string(), model)];
    let outcome = a.stage.planned("imagine", inputs, Task::Imagine(spec)).run(a.stage.force)?;
    print_outcome(&a.stage.out, outcome, |m| {
        format!(
            "{} trace rows from {} traces, {:.1} % of the actions outside [-1, 1]",
            m.metrics["rows"],
            m.metrics["rollouts"],
            100.0 * m.metrics["actions_outside_bounds"].as_f64().unwrap_or(f64::NAN)
        )
    })?;
    Ok(())
}

fn imagine(a: ImagineArgs) -> Result<()> {
    let imagine = cari::imagine::ImagineConfig {
        horizon: a.horizon,
        chunk: a.chunk,
        target_rows: a.rows.expect("clap requires --rows without --noise-scale"),
        weighted_starts: !a.uniform_starts,
        clip_obs: a.clip_obs,
        data_range_margin: a.data_range_margin.map(f64::from),
        terminal_step: a.terminal_step,
        reverse_from_state: a.reverse_from_state,
    };
    // Inputs labelled as a cell labels them: model, model2, policy, policy2.
    let mut inputs = vec![("data".to_string(), a.data.clone())];
    for (label, m) in [("model", Some(&a.model)), ("model2", a.model2.as_ref())] {
        if let Some(m) = m {
            inputs.push((label.into(), in_stage_dir(m, cari::pipeline::stages::MODEL_FILE)));
        }
    }
    for (label, p) in [("policy", a.policy.as_ref()), ("policy2", a.policy2.as_ref())] {
        if let Some(p) = p {
            inputs.push((label.into(), in_stage_dir(p, cari::pipeline::stages::POLICY_FILE)));
        }
    }
    let (env, starts) = (a.env, imagine_starts(&a));
    let spec = match a.model2 {
        Some(_) => {
            let cabi = cari::pipeline::config::CabiConfig { top_k: a.top_k, reward_penalty: a.reward_penalty };
            ImagineSpec::Cabi { env, imagine, cabi, starts, start_dynamics: None }
        }
        None => ImagineSpec::Model { env, imagine, starts, start_dynamics: None },
    };
    let outcome = a.stage.planned("imagine", inputs, Task::Imagine(spec)).run(a.stage.force)?;
    print_outcome(&a.stage.out, outcome, |m| {
        let cut = m.metrics.get("cut_short").map_or(String::new(), |c| format!(" ({c} cut short)"));
        format!("{} imagined rows, {} rollouts{cut}", m.metrics["rows"], m.metrics["rollouts"])
    })?;
    Ok(())
}

fn merge(a: MergeArgs) -> Result<()> {
    let inputs = vec![("real".into(), a.real.clone()), ("imagined".into(), a.imagined.clone())];
    let outcome = a.stage.planned("merge", inputs, Task::Merge).run(a.stage.force)?;
    print_outcome(&a.stage.out, outcome, |m| {
        format!("{} real + {} imagined rows", m.metrics["real_rows"], m.metrics["imagined_rows"])
    })?;
    Ok(())
}

fn train(a: TrainArgs) -> Result<()> {
    let eval_every = a.eval_every.unwrap_or(5000.min(a.steps));
    if eval_every > a.steps {
        return Err(cari::Error::Invalid(format!(
            "--eval-every {eval_every} > --steps {}: the run evaluates only after its last step \
             (give --eval-every {} for that, or fewer)",
            a.steps, a.steps
        ))
        .into());
    }
    let budget = cari::agents::train::TrainBudget {
        steps: a.steps,
        eval_every,
        eval_episodes: a.eval_episodes,
        reevaluate_best: a.reevaluate_best,
    };
    let (env, real_data) = (a.env, if a.real.is_some() { RealData::TargetFull } else { RealData::Mix });
    // As a cell specifies it (graph::train_spec): the learners' defaults, or --learner-config.
    let params = match &a.learner_config {
        Some(f) => cari::pipeline::config::LearnerParams::from_file(f, a.algo)?,
        None => cari::pipeline::config::LearnerParams::default(),
    };
    if !a.device.is_cpu() {
        cari::pipeline::config::gpu_learner(a.algo.as_str())
            .map_err(|m| cari::Error::Invalid(format!("--device gpu: {m}")))?;
    }
    let spec = match a.algo {
        Algo::Bcq => TrainSpec::Bcq {
            env,
            bcq: params.bcq.to_config(a.imagined_per_batch, a.weighted_real),
            budget,
            real_data,
            device: cari::pipeline::stages::gpu_identity(a.device)?,
        },
        Algo::Bc => {
            let device = cari::pipeline::stages::gpu_identity(a.device)?;
            TrainSpec::Bc {
                env,
                bc: params.bc,
                budget,
                trace_schedule: a.max_trace > 0,
                max_trace: a.max_trace,
                device,
                // BMIL's per-epoch refit reads the mix and fits its own model: a cell's stage
                // (`[bmil] refit_every_epoch`), not a standalone train on D_total.
                refit: None,
            }
        }
        algo => TrainSpec::Learner {
            algo,
            env,
            learner: params.json(algo),
            budget,
            real_data,
            imagined_per_100: a.imagined_per_batch,
            weighted_real: a.weighted_real,
            device: cari::pipeline::stages::gpu_identity(a.device)?,
        },
    };
    let mut inputs = vec![("data".to_string(), a.data.clone())];
    if let Some(r) = &a.real {
        inputs.push(("real".into(), r.clone()));
    }
    let outcome = a.stage.planned("train", inputs, Task::Train(spec)).run(a.stage.force)?;
    print_outcome(&a.stage.out, outcome, |m| {
        let reported = m.metrics["reported_normalized_score"]
            .as_f64()
            .map_or(String::new(), |r| format!(", best checkpoint re-evaluated {r:.2}"));
        format!(
            "final normalized score {:.2}, best {:.2}{reported} ({} steps, {:.1} steps/s)",
            m.metrics["final_normalized_score"].as_f64().unwrap_or(f64::NAN),
            m.metrics["best_normalized_score"].as_f64().unwrap_or(f64::NAN),
            a.steps,
            m.metrics["train_steps_per_s"].as_f64().unwrap_or(f64::NAN)
        )
    })?;
    Ok(())
}

/// Each item once, in the order first given (`--learners bcq,td3bc,bcq` is two cells).
fn first_of_each<T: PartialEq>(items: impl IntoIterator<Item = T>) -> Vec<T> {
    let mut out = Vec::new();
    for x in items {
        if !out.contains(&x) {
            out.push(x);
        }
    }
    out
}

fn study(a: StudyArgs, threads: Option<usize>) -> Result<()> {
    // `--threads` bounds the whole study (jobs × threads per cell), as it bounds one command.
    let cores = threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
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
            o.extend(a.robustness.as_ref().map(|g| format!("robustness.grid={g:?}")));
            o.extend(a.overrides.iter().cloned());
            o
        },
        jobs,
        threads: (cores / jobs).max(1),
        results: Some(a.results.clone()),
        fidelity: Some(a.fidelity.clone()),
        learners: first_of_each(a.learners.iter().map(|x| x.as_str().to_string())),
        horizons: first_of_each(a.horizons.iter().copied()),
        scale_from: a.scale_from.clone(),
    };
    plan.check()?;
    if a.plan {
        print!("{}", cari::pipeline::study::plan_text(&cari::pipeline::study::plan_cells(&plan, &a.runs)?, &plan));
        return Ok(());
    }
    if let Some(f) = &a.slurm {
        let abs = |p: &std::path::Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
        let exe = std::env::current_exe()?;
        // Per task: `--threads` CPUs (default 1; the ensemble fits use up to 7).
        let plan = cari::pipeline::study::StudyPlan {
            config_dir: abs(&plan.config_dir),
            threads: threads.unwrap_or(1),
            results: plan.results.as_deref().map(abs),
            ..plan
        };
        let text = cari::pipeline::study::slurm_script(&plan, &exe, &abs(std::path::Path::new(".")), &abs(&a.runs));
        // Slurm opens each task's output file (in the runs dir) before the task runs.
        std::fs::create_dir_all(&a.runs).with_context(|| format!("creating {}", a.runs.display()))?;
        let tmp = f.with_extension("sbatch.tmp");
        std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, f).with_context(|| format!("writing {}", f.display()))?;
        println!(
            "{}: {} array tasks ((variant, seed) groups) x {} cells ({}); submit with `sbatch {}`",
            f.display(),
            plan.variants.len() * plan.seeds.len(),
            plan.group_cells().len(),
            plan.cells_shape(),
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
    let check = cari::report::PlanCheck { config_dir: &plan.config_dir, overrides: &plan.overrides };
    let cells = cari::report::collect_all(&a.runs, &a.results, &a.profile, Some(check))?;
    let rows = cari::report::write(&cells, &a.profile, &a.out)?;
    println!("report: {} rows -> {}", rows.len(), a.out.join("table1.md").display());
    if !failed.is_empty() {
        for f in &failed {
            eprintln!("failed: {} (log: {})", f.cell, f.log.display());
        }
        anyhow::bail!("{} of {} cells failed", failed.len(), out.len());
    }
    Ok(())
}

fn report(a: ReportArgs) -> Result<()> {
    // As `cari study` passes them: the cells write where the report reads.
    let mut overrides = vec![format!("runs_dir={:?}", a.runs.display().to_string())];
    overrides.extend(a.overrides.iter().cloned());
    let check =
        a.config_dir.is_dir().then_some(cari::report::PlanCheck { config_dir: &a.config_dir, overrides: &overrides });
    let cells = cari::report::collect_all(&a.runs, &a.results, &a.profile, check)?;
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
    Ok(())
}

fn dara_reward(a: DaraArgs) -> Result<()> {
    let dara = cari::pipeline::config::DaraConfig { eta: a.eta, clip: a.clip, noise_std: a.noise_std, hidden: 256 };
    let task = Task::DaraReward(DaraSpec { dara, steps: a.steps });
    match a.stage.planned("dara-reward", vec![("data".into(), a.data.clone())], task).run(a.stage.force)? {
        Outcome::Skipped => println!("{}: {UP_TO_DATE}", a.stage.out.display()),
        Outcome::Ran(_) => println!("{}", a.stage.out.join("data.parquet").display()),
    }
    Ok(())
}

fn behavior_train(a: BehaviorTrainArgs) -> Result<()> {
    use cari::{agents::sac::SacConfig, behavior};
    let dynamics = parse_dynamics(&a.dynamics)?;
    let cfg = behavior::RunConfig {
        env: a.env,
        dynamics: dynamics.clone(),
        seed: a.seed,
        envs: a.envs,
        checkpoint_every: a.checkpoint_every,
        eval_episodes: a.eval_episodes,
        sac: SacConfig { start_steps: a.start_steps, hidden: a.hidden, ..Default::default() },
        init_from: a.init_from.clone(),
        device: cari::nn::device::gpu_identity(a.device)?,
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
    Ok(())
}

fn behavior_eval(a: BehaviorEvalArgs) -> Result<()> {
    if a.checkpoint_lengths {
        let n = cari::behavior::backfill_lengths(&a.dir)?;
        tracing::info!("{}: recorded the episode length of {n} checkpoints", a.dir.display());
    }
    let ev = cari::behavior::evaluate_run(&a.dir, a.episodes)?;
    println!("{}", serde_json::to_string_pretty(&ev)?);
    Ok(())
}

fn behavior_calibrate(a: BehaviorCalibrateArgs) -> Result<()> {
    let opts = cari::behavior::CalibrateOptions {
        rows: a.rows,
        seed: a.seed,
        target: a.target_return,
        tolerance: a.tolerance,
        replace: a.replace,
        continued: a.continued.as_deref(),
    };
    let c = cari::behavior::calibrate(&a.dir, &a.level, &opts)?;
    let off = |r: f64| 100.0 * (r - c.target_return) / c.target_return.abs().max(1e-9);
    let verdict = match &c.choice {
        None if c.candidates.is_empty() => format!("within {:.0} %: the rule stands", 100.0 * a.tolerance),
        None => "no other checkpoint comes closer: the rule stands".to_string(),
        Some(ch) => format!(
            "step {}{} instead: {:.1} ({:+.1} %), written to {}",
            ch.step,
            ch.run.as_deref().map(|r| format!(" of {r}")).unwrap_or_default(),
            ch.dataset_mean_return,
            off(ch.dataset_mean_return),
            cari::behavior::choice_file(&a.dir, &a.level).display()
        ),
    };
    tracing::info!(
        "{} {}: the rule's step {} gives a mean return of {:.1} ({:+.1} % of {:.1}, {}); {verdict}",
        a.dir.display(),
        c.level,
        c.rule.step,
        c.rule.mean_return,
        off(c.rule.mean_return),
        c.target_return,
        c.target_source
    );
    println!("{}", serde_json::to_string_pretty(&c)?);
    Ok(())
}

fn model_check(a: CheckArgs) -> Result<()> {
    let path = in_stage_dir(&a.model, cari::pipeline::stages::MODEL_FILE);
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
    println!("{}", serde_json::to_string_pretty(&json!({ "model": path, "direction": direction, "domains": r }))?);
    Ok(())
}

#[cfg(feature = "gpu")]
fn devices() -> Result<()> {
    let list = cari::nn::gpu::adapters();
    let chosen = cari::nn::gpu::Gpu::open().map(|g| g.info().clone());
    let out = json!({
        "adapters": list,
        "opens": chosen.as_ref().ok(),
        "error": chosen.as_ref().err().map(|e| e.to_string()),
        "adapter_env": std::env::var(cari::nn::gpu::ADAPTER_ENV).ok(),
    });
    println!("{}", serde_json::to_string_pretty(&out)?);
    // A CARI_GPU_ADAPTER that matches nothing is a bad input: say so in the exit status too.
    chosen.map(|_| ()).map_err(Into::into)
}

#[cfg(not(feature = "gpu"))]
fn devices() -> Result<()> {
    anyhow::bail!("this binary was built without the GPU backend (cargo build --release --features gpu)")
}

fn bench_nn(workload: &str, steps: usize) -> Result<()> {
    let threads = rayon::current_num_threads();
    println!("{}", cari::bench::run(workload, steps, threads)?);
    Ok(())
}

fn predict(a: PredictArgs) -> Result<()> {
    let path = in_stage_dir(&a.model, cari::pipeline::stages::MODEL_FILE);
    let n = cari::pipeline::stages::predict(&path, &a.data, &a.out)?;
    tracing::info!("{}: {n} rows predicted with {}", a.out.display(), path.display());
    Ok(())
}

fn status(a: CellArgs) -> Result<()> {
    let (cfg, _) = resolve(&request(&a))?;
    println!("{}", graph::cell_dir(&cfg).display());
    if cfg.fidelity != cari::pipeline::config::PAPER_TEXT {
        println!(
            "  fidelity {}: the method's stages in {}/; against paper-text it sets",
            cfg.fidelity,
            cfg.method_dir()
        );
        let changes = cari::pipeline::config::fidelity_changes(&request(&a))?;
        if changes.is_empty() {
            println!("    nothing for {} yet (its settings are paper-text's)", cfg.method);
        }
        for line in changes {
            println!("    {line}");
        }
    }
    for (name, st, waits) in graph::status(&cfg)? {
        let line = match st {
            Status::UpToDate if waits.is_empty() => "up to date".to_string(),
            Status::UpToDate => format!("up to date; reruns if the output of {} changes", waits.join(", ")),
            Status::Missing => "will run: no previous output".into(),
            Status::Changed(why) => format!("will rerun: {}", why.join("; ")),
            Status::Blocked(_) => format!("will run after {}", waits.join(", ")),
            Status::Damaged(why) => format!("will rebuild: {}", why.join("; ")),
        };
        println!("  {name:<28} {line}");
    }
    Ok(())
}

/// `path` itself, or the file `name` in it when it is a stage dir: every command that reads a
/// fitted model, policy or agent takes either.
fn in_stage_dir(path: &std::path::Path, name: &str) -> PathBuf {
    if path.is_dir() { path.join(name) } else { path.to_path_buf() }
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
