//! The work of stages that the graph and the standalone subcommands share.

use crate::data::parquet;
use crate::error::{Error, IoContext, Result};
use crate::models::fit::ModelConfig;
pub use crate::nn::device::gpu_identity;
use crate::nn::device::open_planned_gpu;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

/// File name of a fitted dynamics model inside its stage dir.
pub const MODEL_FILE: &str = "model.safetensors";

/// Seconds between two saved states of a dynamics-model or rollout-policy fit (a local model
/// fit is 20–60 min, a paper-budget rollout policy hours).
pub const FIT_CHECKPOINT_S: f64 = 60.0;

/// Where a stage's work runs: its seed, the temp dir it writes into, where a long stage keeps
/// its resumable state, and the provenance footer of the Parquet files it writes.
#[derive(Debug, Clone, Copy)]
pub struct Ctx<'a> {
    /// The stage's seed.
    pub seed: u64,
    /// The stage's temp output dir (renamed into place when the stage finishes).
    pub dir: &'a Path,
    /// The resume dir of a long stage.
    pub resume: Option<&'a Path>,
    /// Footer pairs for Parquet outputs ([`super::task::provenance`]).
    pub footer: &'a [(String, String)],
}

/// What a learner trains on: D_total (a merge dir) or D_env (a Parquet file), the real rows'
/// own table under `train.bcq_real_data = "target-full"`, and the robot it is evaluated on.
#[derive(Debug, Clone, Copy)]
pub struct TrainData<'a> {
    /// D_total or D_env.
    pub data: &'a Path,
    /// Real rows from this table instead of `data`'s.
    pub real: Option<&'a Path>,
    /// Evaluation robot (original dynamics).
    pub env: crate::envs::EnvName,
    /// The GPU adapter the stage was planned on (`None`: the CPU).
    pub device: Option<&'a str>,
}

/// `fit-model`: fits the ensemble on `data` and writes `model.safetensors` and
/// `training-log.csv` (epoch, train loss, holdout MSE per member) into `dir`. With `resume`
/// (the stage's resume dir) it saves its state every `checkpoint_s` seconds and a rerun after a
/// kill continues from there to the same model.
pub fn fit_model(
    data: &Path,
    cfg: &ModelConfig,
    seed: u64,
    dir: &Path,
    resume: Option<&Path>,
    checkpoint_s: f64,
) -> Result<Value> {
    let t = parquet::read_table(data)?;
    let state = resume.map(|d| d.join(RESUME_FILE));
    let ckpt = state.as_deref().map(|file| crate::models::Checkpointing { file, every_s: checkpoint_s });
    let device = match &cfg.device {
        Some(planned) => Some(open_planned_gpu(planned, &format!("fit-model {}", cfg.label()))?),
        None => None,
    };
    let (model, rep) = crate::models::fit::fit_on(device, &t, cfg, seed, ckpt.as_ref(), |e| {
        tracing::info!(
            "fit-model {}: epoch {} train loss {:.4}, holdout MSE min {:.5}",
            cfg.label(),
            e.epoch,
            e.train_loss,
            e.holdout_mse.iter().cloned().fold(f64::INFINITY, f64::min)
        );
    })?;
    // Written from the whole log at the end, so a resumed fit's file has every epoch.
    let csv_path = dir.join("training-log.csv");
    let header: Vec<String> = (0..cfg.members).map(|m| format!("holdout_mse_{m}")).collect();
    let mut csv = format!("epoch,train_loss,{}\n", header.join(","));
    for e in &rep.log {
        let cols: Vec<String> = e.holdout_mse.iter().map(|x| format!("{x:.6e}")).collect();
        csv.push_str(&format!("{},{:.6e},{}\n", e.epoch, e.train_loss, cols.join(",")));
    }
    std::fs::write(&csv_path, csv).at(&csv_path)?;
    let mut extra = BTreeMap::new();
    extra.insert("direction".into(), cfg.direction.as_str().into());
    extra.insert("context".into(), format!("{:?}", cfg.context).to_lowercase());
    extra.insert("obs_dim".into(), t.obs_dim.to_string());
    extra.insert("act_dim".into(), t.act_dim.to_string());
    model.save(&dir.join(MODEL_FILE), &extra)?;
    tracing::info!(
        "fit-model {}: {} epochs ({}), elite holdout MSE {:.5} vs target variance {:.5}, {:.1} ensemble steps/s",
        cfg.label(),
        rep.epochs,
        rep.stop_reason,
        rep.elite_holdout_mse,
        rep.holdout_target_variance,
        rep.steps_per_s
    );
    Ok(json!({
        "direction": cfg.direction, "context": cfg.context, "label": cfg.label(),
        "train_rows": rep.train_rows, "holdout_rows": rep.holdout_rows, "epochs": rep.epochs,
        "stop_reason": rep.stop_reason, "elites": rep.elites, "holdout_mse": rep.holdout_mse,
        "elite_holdout_mse": rep.elite_holdout_mse, "holdout_target_variance": rep.holdout_target_variance,
        "steps_per_s": rep.steps_per_s, "epoch_log": rep.log,
    }))
}

/// `predict`: the elite-mean prediction of a fitted model for every row of `data`, written
/// beside the input columns. Forward models predict the next state from `observations`;
/// reverse models the previous state from `next_observations`. Returns the row count.
pub fn predict(model_path: &Path, data: &Path, out: &Path) -> Result<usize> {
    use crate::models::Ensemble;
    use crate::models::fit::{Direction, pairs};
    use arrow_array::{ArrayRef, FixedSizeListArray, Float32Array, UInt32Array};
    use arrow_schema::{DataType, Field};
    use std::sync::Arc;
    let inputs = [("model".to_string(), model_path.to_path_buf()), ("data".to_string(), data.to_path_buf())];
    super::refuse_output_over_inputs("predict", out, &inputs)?;
    let (model, meta) = Ensemble::load(model_path)?;
    let t = parquet::read_table(data)?;
    if t.obs_dim + t.act_dim + model.cfg.history_width != model.inp {
        return Err(Error::Mismatch {
            what: "input width (obs_dim + act_dim)".into(),
            a: model_path.into(),
            a_val: model.inp.to_string(),
            b: data.into(),
            b_val: (t.obs_dim + t.act_dim).to_string(),
        });
    }
    let dir = Direction::of_saved(&meta, model_path)?;
    let rows: Vec<usize> = (0..t.len()).collect();
    let hist = model.cfg.context == crate::models::ensemble::Context::History;
    let (x, y) = pairs(&t, dir, &rows, hist);
    let (d, n, obs_dim) = (model.out, t.len(), t.obs_dim);
    let preds: Vec<Vec<f32>> = model.elites.iter().map(|&m| model.predict_member(m, &x).0).collect();
    let k = preds.len() as f32;
    let mean: Vec<f32> = (0..n * d).map(|i| preds.iter().map(|p| p[i]).sum::<f32>() / k).collect();
    let mut disagreement = vec![0f32; n];
    for (i, dis) in disagreement.iter_mut().enumerate() {
        for p in &preds {
            let s: f32 = (0..d).map(|j| (p[i * d + j] - mean[i * d + j]).powi(2)).sum();
            *dis = dis.max(s.sqrt());
        }
    }
    let base = |i: usize| match dir {
        Direction::Forward => t.obs(i),
        Direction::Reverse => t.next_obs(i),
    };
    let mut pred_state = Vec::with_capacity(n * obs_dim);
    let mut true_state = Vec::with_capacity(n * obs_dim);
    let mut pred_r = Vec::with_capacity(n);
    for i in 0..n {
        pred_r.push(mean[i * d]);
        let b = base(i);
        pred_state.extend((0..obs_dim).map(|j| b[j] + mean[i * d + 1 + j]));
        true_state.extend((0..obs_dim).map(|j| b[j] + y[i * d + 1 + j]));
    }
    let fsl = |v: Vec<f32>| -> ArrayRef {
        Arc::new(FixedSizeListArray::new(
            Arc::new(Field::new("item", DataType::Float32, false)),
            obs_dim as i32,
            Arc::new(Float32Array::from(v)),
            None,
        ))
    };
    let cols: Vec<(&str, ArrayRef)> = vec![
        ("episode", Arc::new(UInt32Array::from(t.episode.clone()))),
        ("step", Arc::new(UInt32Array::from(t.step.clone()))),
        ("rewards", Arc::new(Float32Array::from(t.rewards.clone()))),
        ("pred_rewards", Arc::new(Float32Array::from(pred_r))),
        ("true_state", fsl(true_state)),
        ("pred_state", fsl(pred_state)),
        ("disagreement", Arc::new(Float32Array::from(disagreement))),
    ];
    let prov = json!({"stage": "predict", "direction": dir, "model": model_path, "elites": model.elites});
    parquet::write_columns(out, cols, &[(parquet::KEY_PROVENANCE.to_string(), prov.to_string())])?;
    Ok(n)
}

/// File name of a fitted rollout policy inside its stage dir.
pub const POLICY_FILE: &str = "policy.safetensors";

/// `fit-rollout-policy`: the CVAE rollout policy on (s′ → a) for reverse rollouts or (s → a)
/// for forward ones; writes `policy.safetensors` and `training-log.csv`.
pub fn fit_rollout_policy(
    data: &Path,
    spec: &super::task::RolloutPolicySpec,
    seed: u64,
    dir: &Path,
    resume: Option<&Path>,
    checkpoint_s: f64,
) -> Result<Value> {
    use crate::models::cvae::Cvae;
    use crate::models::fit::Direction;
    let (direction, cfg) = (spec.direction, &spec.cvae);
    let device = match &spec.device {
        Some(planned) => Some(open_planned_gpu(planned, &format!("fit-rollout-policy {}", direction.as_str()))?),
        None => None,
    };
    let t = parquet::read_table(data)?;
    let states = match direction {
        Direction::Reverse => &t.next_observations,
        Direction::Forward => &t.observations,
    };
    let mut c = Cvae::new(cfg.clone(), t.obs_dim, t.act_dim, seed);
    let every = (cfg.steps / 20).max(1);
    let state = resume.map(|d| d.join(RESUME_FILE));
    let ckpt = state.as_deref().map(|file| crate::models::Checkpointing { file, every_s: checkpoint_s });
    let fit = c.train_on(device, states, &t.actions, seed, every, ckpt.as_ref(), |step, l| {
        tracing::info!("fit-rollout-policy {}: step {step} recon {:.5} kl {:.5}", direction.as_str(), l.recon, l.kl);
    })?;
    // Written from the whole log at the end, so a resumed fit's file has every entry.
    let csv_path = dir.join("training-log.csv");
    let mut csv = std::fs::File::create(&csv_path).at(&csv_path)?;
    writeln!(csv, "step,recon,kl").at(&csv_path)?;
    for (step, l) in &fit.log {
        writeln!(csv, "{step},{:.6e},{:.6e}", l.recon, l.kl).at(&csv_path)?;
    }
    let mut extra = BTreeMap::new();
    extra.insert("direction".into(), direction.as_str().into());
    c.save(&dir.join(POLICY_FILE), &extra)?;
    let mut m = json!({
        "direction": direction, "steps": cfg.steps, "rows": t.len(),
        "first_recon": fit.log.first().map(|l| l.1.recon), "final_recon": fit.last.recon, "final_kl": fit.last.kl,
        "log": fit.log.iter().map(|(s, l)| json!({"step": s, "recon": l.recon, "kl": l.kl})).collect::<Vec<_>>(),
    });
    if let Some(d) = &spec.device {
        m["device"] = json!(d);
    }
    Ok(m)
}

/// Rows per imagined shard.
pub const SHARD_ROWS: usize = 250_000;

/// `imagine`: rollouts from a fitted model (and rollout policy, if any) written as
/// `source=imagined/part-NNNNN.parquet` in `dir`, with per-shard statistics in the metrics.
pub fn imagine(
    t: &crate::data::Transitions,
    model_path: &Path,
    policy_path: Option<&Path>,
    env: crate::envs::EnvName,
    cfg: &crate::imagine::ImagineConfig,
    cx: &Ctx<'_>,
) -> Result<Value> {
    let (seed, dir, footer) = (cx.seed, cx.dir, cx.footer);
    use crate::imagine::{ActionSource, imagine};
    use crate::models::Ensemble;
    use crate::models::cvae::Cvae;
    use crate::models::fit::Direction;
    let (model, meta) = Ensemble::load(model_path)?;
    let direction = Direction::of_saved(&meta, model_path)?;
    let cvae = match policy_path {
        Some(p) => Some(Cvae::load(p)?.0),
        None => None,
    };
    let policy = match &cvae {
        Some(c) => ActionSource::Cvae(c),
        None => ActionSource::Uniform,
    };
    let (rows, stats) = imagine(t, &model, &policy, env, direction, cfg, seed)?;
    let (shards, by_h) = write_shards(&rows, cfg.horizon, dir, footer)?;
    tracing::info!(
        "imagine {}: {} rows from {} rollouts ({} cut short), reward [{:.3}, {:.3}], {} shards",
        direction.as_str(),
        stats.rows,
        stats.rollouts,
        stats.cut_short,
        stats.reward_min,
        stats.reward_max,
        shards.len()
    );
    let mut m = json!({
        "direction": direction, "policy": if cvae.is_some() { "cvae" } else { "uniform" },
        "rows": stats.rows, "rollouts": stats.rollouts, "cut_short": stats.cut_short,
        "rows_per_horizon_step": by_h, "reward_min": stats.reward_min, "reward_max": stats.reward_max,
        "state_min": stats.state_min, "state_max": stats.state_max, "shards": shards,
    });
    if cfg.data_range_margin.is_some() {
        m["out_of_range"] = json!(stats.out_of_range);
        tracing::info!("imagine: {} predicted steps dropped outside the data's range", stats.out_of_range);
    }
    Ok(m)
}

/// Writes imagined rows as `source=imagined/part-NNNNN.parquet` shards; returns per-shard
/// statistics and the row count per rollout step.
fn write_shards(
    rows: &crate::data::Transitions,
    horizon: usize,
    dir: &Path,
    footer: &[(String, String)],
) -> Result<(Vec<Value>, Vec<usize>)> {
    let shard_dir = dir.join("source=imagined");
    let mut shards = Vec::new();
    for (k, a) in (0..rows.len()).step_by(SHARD_ROWS).enumerate() {
        let b = (a + SHARD_ROWS).min(rows.len());
        let part = rows.select(&(a..b).collect::<Vec<_>>());
        let path = shard_dir.join(format!("part-{k:05}.parquet"));
        parquet::write_table(&part, &path, footer)?;
        let cut = part.horizon.as_ref().map_or(0, |h| h.iter().filter(|x| **x == 1).count());
        let (rmin, rmax) =
            part.rewards.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), r| (l.min(*r), h.max(*r)));
        let (smin, smax) =
            part.observations.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), r| (l.min(*r), h.max(*r)));
        shards.push(json!({
            "file": format!("source=imagined/part-{k:05}.parquet"), "rows": part.len(),
            "reward_min": rmin, "reward_max": rmax, "state_min": smin, "state_max": smax,
            "rows_at_horizon_1": cut, "terminals": part.terminals.iter().filter(|x| **x).count(),
        }));
    }
    let mut by_h = vec![0usize; horizon + 1];
    for h in rows.horizon.as_ref().expect("imagined rows carry horizon") {
        by_h[*h as usize] += 1;
    }
    by_h.remove(0);
    Ok((shards, by_h))
}

/// `imagine` for CABI: both models and rollout policies, the double check, written as shards.
pub fn imagine_cabi(
    t: &crate::data::Transitions,
    models: [&Path; 2],
    policies: [Option<&Path>; 2],
    cfg: &crate::imagine::cabi::CabiImagine,
    seed: u64,
    dir: &Path,
    footer: &[(String, String)],
) -> Result<Value> {
    use crate::imagine::ActionSource;
    use crate::imagine::cabi::{Bidirectional, imagine_cabi};
    use crate::models::Ensemble;
    use crate::models::cvae::Cvae;
    let mut fwd = None;
    let mut bwd = None;
    let mut first_is_forward = false;
    for (k, path) in models.iter().enumerate() {
        let (m, meta) = Ensemble::load(path)?;
        match crate::models::fit::Direction::of_saved(&meta, path)? {
            crate::models::fit::Direction::Forward => {
                first_is_forward |= k == 0;
                fwd = Some(m)
            }
            crate::models::fit::Direction::Reverse => bwd = Some(m),
        }
    }
    let need = |m: Option<Ensemble>, what: &str| {
        m.ok_or_else(|| Error::Invalid(format!("imagine (cabi): needs a {what} model among {models:?}")))
    };
    let (fwd, bwd) = (need(fwd, "forward")?, need(bwd, "reverse")?);
    // Policies follow the models' order (the method's direction first).
    let mut pol: [Option<Cvae>; 2] = [None, None];
    for (k, p) in policies.iter().enumerate() {
        if let Some(p) = p {
            pol[k] = Some(Cvae::load(p)?.0);
        }
    }
    fn src(c: &Option<Cvae>) -> ActionSource<'_> {
        match c {
            Some(c) => ActionSource::Cvae(c),
            None => ActionSource::Uniform,
        }
    }
    let (pf, pb) = if first_is_forward { (src(&pol[0]), src(&pol[1])) } else { (src(&pol[1]), src(&pol[0])) };
    let m = Bidirectional { forward: &fwd, backward: &bwd, forward_policy: &pf, backward_policy: &pb };
    let (rows, stats) = imagine_cabi(t, &m, cfg, seed)?;
    let (shards, by_h) = write_shards(&rows, cfg.horizon, dir, footer)?;
    tracing::info!(
        "imagine cabi: {} rows kept by the double check from {} rollouts, reward [{:.3}, {:.3}], {} shards",
        stats.rows,
        stats.rollouts,
        stats.reward_min,
        stats.reward_max,
        shards.len()
    );
    Ok(json!({
        "direction": "bidirectional", "top_k": cfg.top_k, "reward_penalty": cfg.reward_penalty,
        "rows": stats.rows, "rollouts": stats.rollouts, "rejected_by_double_check": stats.cut_short,
        "rows_per_horizon_step": by_h, "reward_min": stats.reward_min, "reward_max": stats.reward_max,
        "state_min": stats.state_min, "state_max": stats.state_max, "shards": shards,
    }))
}

/// `fit-bmil-backward`: BMIL's backward model on `data`, written as `model.safetensors` with
/// `training-log.csv` (epoch, train loss, holdout MSE of both means). Resumable like
/// [`fit_model`].
pub fn fit_bmil(
    data: &Path,
    cfg: &crate::models::bmil::BmilModelConfig,
    seed: u64,
    dir: &Path,
    resume: Option<&Path>,
    checkpoint_s: f64,
) -> Result<Value> {
    use crate::models::bmil::BackwardModel;
    let t = parquet::read_table(data)?;
    let state = resume.map(|d| d.join(RESUME_FILE));
    let ckpt = state.as_deref().map(|file| crate::models::Checkpointing { file, every_s: checkpoint_s });
    let (model, rep) = BackwardModel::fit(&t, cfg, seed, ckpt.as_ref(), |e| {
        tracing::info!(
            "fit-bmil-backward: epoch {} train loss {:.4}, holdout MSE action {:.5}, state change {:.6}",
            e.epoch,
            e.train_loss,
            e.holdout_act_mse,
            e.holdout_obs_mse
        );
    })?;
    let csv_path = dir.join("training-log.csv");
    let mut csv = String::from("epoch,train_loss,holdout_act_mse,holdout_obs_mse\n");
    for e in &rep.log {
        csv.push_str(&format!(
            "{},{:.6e},{:.6e},{:.6e}\n",
            e.epoch, e.train_loss, e.holdout_act_mse, e.holdout_obs_mse
        ));
    }
    std::fs::write(&csv_path, csv).at(&csv_path)?;
    model.save(&dir.join(MODEL_FILE), &BTreeMap::new())?;
    // What the traces will sample with: the mean log-variances over the data's first rows.
    let n = t.len().min(4096);
    let (_, lv_a) = model.act_net.predict(&t.next_observations[..n * t.obs_dim], n);
    let x = crate::nn::concat_cols(
        &t.next_observations[..n * t.obs_dim],
        t.obs_dim,
        &t.actions[..n * t.act_dim],
        t.act_dim,
    );
    let (_, lv_o) = model.obs_net.predict(&x, n);
    let mean = |v: &[f32]| v.iter().map(|x| *x as f64).sum::<f64>() / v.len().max(1) as f64;
    tracing::info!(
        "fit-bmil-backward: {} epochs ({}), mean log-variance action {:.2}, state change {:.2}, {:.1} steps/s",
        rep.epochs,
        rep.stop_reason,
        mean(&lv_a),
        mean(&lv_o),
        rep.steps_per_s
    );
    Ok(json!({
        "train_rows": rep.train_rows, "holdout_rows": rep.holdout_rows, "epochs": rep.epochs,
        "stop_reason": rep.stop_reason, "steps_per_s": rep.steps_per_s,
        "final_holdout_act_mse": rep.log.last().map(|e| e.holdout_act_mse),
        "final_holdout_obs_mse": rep.log.last().map(|e| e.holdout_obs_mse),
        "mean_logvar_act": mean(&lv_a), "mean_logvar_obs": mean(&lv_o), "epoch_log": rep.log,
    }))
}

/// `imagine` for BMIL: a backward trace from every row of `data`, written as shards.
pub fn imagine_bmil(
    t: &crate::data::Transitions,
    model: &Path,
    horizon: usize,
    chunk: usize,
    noise_scale: f32,
    cx: &Ctx<'_>,
) -> Result<Value> {
    let (seed, dir, footer) = (cx.seed, cx.dir, cx.footer);
    let (m, _) = crate::models::bmil::BackwardModel::load(model)?;
    let (rows, stats) = crate::imagine::bmil::imagine_bmil(t, &m, horizon, chunk, noise_scale, seed)?;
    let (shards, by_h) = write_shards(&rows, horizon, dir, footer)?;
    let (amin, amax) = rows.actions.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), a| (l.min(*a), h.max(*a)));
    let outside = rows.actions.iter().filter(|a| a.abs() > 1.0).count() as f64 / rows.actions.len().max(1) as f64;
    tracing::info!(
        "imagine bmil: {} rows from {} traces, actions [{amin:.2}, {amax:.2}] ({:.1} % outside [-1, 1]), {} shards",
        stats.rows,
        stats.rollouts,
        100.0 * outside,
        shards.len()
    );
    Ok(json!({
        "direction": "reverse", "policy": "bmil-act-net", "noise_scale": noise_scale,
        "rows": stats.rows, "rollouts": stats.rollouts, "cut_short": 0, "rows_per_horizon_step": by_h,
        "action_min": amin, "action_max": amax, "actions_outside_bounds": outside,
        "state_min": stats.state_min, "state_max": stats.state_max, "shards": shards,
    }))
}

/// `dara-reward`: the two domain classifiers on the mix, source rewards corrected, written as
/// `data.parquet` (the augmented real dataset BCQ then trains on).
pub fn dara_reward(
    data: &Path,
    cfg: &super::config::DaraConfig,
    steps: usize,
    seed: u64,
    dir: &Path,
    footer: &[(String, String)],
) -> Result<Value> {
    let t = parquet::read_table(data)?;
    let (out, rep) = crate::imagine::dara::correct(&t, cfg.eta, cfg.clip, cfg.noise_std, cfg.hidden, steps, seed)?;
    parquet::write_table(&out, &dir.join("data.parquet"), footer)?;
    tracing::info!(
        "dara-reward: {} source rows, mean Δr {:.3} ± {:.3}, classifier accuracy sa {:.3} / sas {:.3}",
        rep.source_rows,
        rep.delta_r_mean,
        rep.delta_r_std,
        rep.sa_accuracy,
        rep.sas_accuracy
    );
    Ok(serde_json::to_value(&rep).expect("json"))
}

/// `merge`: D_total = D_env ∪ D_model as a hive directory `data/source=real/…` and
/// `data/source=imagined/…`, made of hard links to the inputs (no copy; a symlink or, last, a
/// copy where hard links are impossible).
pub fn merge(real: &Path, imagined_dir: &Path, dir: &Path) -> Result<Value> {
    let link = |from: &Path, to: &Path| -> Result<&'static str> {
        if let Some(p) = to.parent() {
            std::fs::create_dir_all(p).at(p)?;
        }
        if std::fs::hard_link(from, to).is_ok() {
            return Ok("hardlink");
        }
        let abs = std::fs::canonicalize(from).at(from)?;
        if std::os::unix::fs::symlink(&abs, to).is_ok() {
            return Ok("symlink");
        }
        std::fs::copy(from, to).at(to)?;
        Ok("copy")
    };
    let src = imagined_dir.join("source=imagined");
    let files = parquet::dataset_files(&src)?;
    // One schema across partitions, or hive scans fail on missing columns: link the real table
    // when it already has the imagined shards' columns, else write it once in their schema.
    let mut rt = parquet::read_table(real)?;
    let it = parquet::read_table(&files[0])?;
    let real_out = dir.join("data/source=real/part-00000.parquet");
    let same = parquet::schema_for(&rt) == parquet::schema_for(&it);
    let real_how = if same {
        link(real, &real_out)?
    } else {
        tracing::warn!(
            "merge: {} lacks columns of the imagined shards; writing it in their schema (a copy)",
            real.display()
        );
        if it.weight.is_some() && rt.weight.is_none() {
            rt.weight = Some(rt.return_weights());
        }
        if it.horizon.is_some() && rt.horizon.is_none() {
            rt.horizon = Some(vec![0; rt.len()]);
        }
        for (r, i) in [(&mut rt.qpos, &it.qpos), (&mut rt.qvel, &it.qvel)] {
            match (r.is_some(), i) {
                (false, Some(q)) => {
                    *r = Some(crate::data::StateMatrix { dim: q.dim, data: vec![f64::NAN; q.dim * rt.rewards.len()] })
                }
                (true, None) => *r = None,
                _ => {}
            }
        }
        if parquet::schema_for(&rt) != parquet::schema_for(&it) {
            return Err(Error::Mismatch {
                what: "table schema".into(),
                a: real.into(),
                a_val: format!("{:?}", parquet::schema_for(&rt).fields().iter().map(|f| f.name()).collect::<Vec<_>>()),
                b: files[0].clone(),
                b_val: format!("{:?}", parquet::schema_for(&it).fields().iter().map(|f| f.name()).collect::<Vec<_>>()),
            });
        }
        parquet::write_table(&rt, &real_out, &[])?;
        "rewritten"
    };
    let mut how = real_how;
    for f in &files {
        let name = f.file_name().expect("file");
        how = link(f, &dir.join("data/source=imagined").join(name))?;
    }
    let imagined_rows: usize = files.iter().map(|f| parquet::read_table(f).map(|t| t.len())).sum::<Result<usize>>()?;
    Ok(json!({
        "real_rows": rt.len(), "imagined_rows": imagined_rows, "imagined_files": files.len(),
        "real_part": real_how, "imagined_parts": how,
    }))
}

pub use crate::agents::train::TrainBudget;

/// Refuses a dataset whose observation width is not the evaluation robot's (a walker2d table
/// trained against hopper would otherwise fail deep inside the first evaluation).
fn check_obs_width(real: &crate::data::Transitions, env: crate::envs::EnvName) -> Result<()> {
    if real.obs_dim != env.obs_dim() {
        return Err(Error::Invalid(format!(
            "train: data obs width {} but {} has {}",
            real.obs_dim,
            env.as_str(),
            env.obs_dim()
        )));
    }
    Ok(())
}

/// Loads D_total: a merge dir (`data/source=real|imagined`), a hive dir, or one Parquet file
/// (real rows only).
pub fn load_total(path: &Path) -> Result<(crate::data::Transitions, Option<crate::data::Transitions>)> {
    let root = if path.join("data").is_dir() { path.join("data") } else { path.to_path_buf() };
    if root.is_file() {
        return Ok((parquet::read_table(&root)?, None));
    }
    let read_all = |dir: &Path| -> Result<Option<crate::data::Transitions>> {
        if !dir.is_dir() {
            return Ok(None);
        }
        let mut t = crate::data::Transitions::default();
        for f in parquet::dataset_files(dir)? {
            t.append(&parquet::read_table(&f)?)?;
        }
        Ok(Some(t))
    };
    let real = read_all(&root.join("source=real"))?.ok_or_else(|| {
        Error::Invalid(format!(
            "{}: no source=real/ partition (expected a merge output or a Parquet file)",
            path.display()
        ))
    })?;
    Ok((real, read_all(&root.join("source=imagined"))?))
}

/// `train`: any registered learner on D_total (a merge dir) or D_env (a Parquet file), through
/// the one training loop ([`crate::agents::train::run`]), evaluated in the target dynamics;
/// writes `curve.csv` / `curve.parquet` (step, return mean/std, normalized score, the learner's
/// losses, mean episode length) and the final `agent.safetensors`, and returns the metrics
/// (`final_normalized_score`, `best_normalized_score`, …). With `td.device` the learner trains
/// on the GPU the stage was planned on, and the metrics name it.
fn train_with(
    learner: &mut dyn crate::agents::Learner,
    td: &TrainData<'_>,
    real: &crate::data::Transitions,
    imagined: Option<&crate::data::Transitions>,
    source: &mut dyn crate::agents::train::BatchSource,
    budget: &TrainBudget,
    cx: &Ctx<'_>,
) -> Result<Value> {
    let (seed, dir, resume, env) = (cx.seed, cx.dir, cx.resume, td.env);
    if let Some(planned) = td.device {
        let gpu = open_planned_gpu(planned, &format!("train {}", learner.algo()))?;
        #[cfg(feature = "gpu")]
        learner.use_gpu(gpu)?;
        #[cfg(not(feature = "gpu"))]
        match gpu {}
    }
    use crate::envs::{Dynamics, EnvModel};
    let target = EnvModel::new(env, &Dynamics::default())?;
    // Earlier attempts' wall time up to their last save, so `wall_s_with_eval` covers the
    // whole stage as `train_steps_per_s` does (read before this attempt saves over it).
    let before_s = resume.map_or(0.0, |d| crate::progress::spent_before(d).wall_s);
    let t0 = std::time::Instant::now();
    let state = resume.map(|d| d.join(RESUME_FILE));
    let curve = crate::agents::train::run(learner, real, source, &target, budget, seed, state.as_deref())?;
    let names: Vec<&str> = curve.names.iter().map(String::as_str).collect();
    write_curve(dir, &names, &curve.rows)?;
    crate::agents::save_agent(
        &*learner,
        &dir.join(crate::agents::AGENT_FILE),
        real.obs_dim,
        real.act_dim,
        budget.steps,
    )?;
    let (Some(last_norm), Some(last_ret)) = (curve.last("normalized_score"), curve.last("return_mean")) else {
        return Err(Error::Invalid(format!("train: no evaluation ran in {} steps", budget.steps)));
    };
    let mut m = json!({
        "algo": learner.algo(), "env": env, "steps": budget.steps, "real_rows": real.len(),
        "imagined_rows": imagined.map_or(0, |t| t.len()),
        "final_normalized_score": last_norm, "best_normalized_score": curve.best_normalized(),
        "final_return_mean": last_ret, "train_steps_per_s": budget.steps as f64 / curve.train_s.max(1e-9),
        "wall_s_with_eval": before_s + t0.elapsed().as_secs_f64(), "evaluations": curve.rows.len(),
    });
    if let Value::Object(o) = &mut m {
        o.extend(source.metrics());
        if let Some(d) = td.device {
            o.insert("device".into(), json!(d));
        }
        if let Some(r) = &curve.reevaluated {
            o.insert("reported_rule".into(), json!("best-reevaluated"));
            o.insert("reported_normalized_score".into(), json!(r.normalized_score));
            o.insert("reported_return_mean".into(), json!(r.return_mean));
            o.insert("reported_step".into(), json!(r.step));
            o.insert("reported_episodes".into(), json!(r.episodes));
        }
    }
    Ok(m)
}

/// D_total's rows for an offline-RL learner: `real_override` (CDG's full target set) in place of
/// the real rows, their return weights when sampling ∝ return, and the robot's width checked.
fn offline_rows(
    data: &Path,
    real_override: Option<&Path>,
    weighted: bool,
    env: crate::envs::EnvName,
) -> Result<(crate::data::Transitions, Option<crate::data::Transitions>, Option<Vec<f64>>)> {
    let (mut real, imagined) = load_total(data)?;
    if let Some(p) = real_override {
        // CDG's fidelity switch: the full target dataset as BCQ's real rows.
        real = parquet::read_table(p)?;
    }
    if weighted && real.weight.is_none() {
        real.weight = Some(real.return_weights());
    }
    check_obs_width(&real, env)?;
    let cdf = crate::agents::bcq::real_cdf(&real, weighted);
    if weighted && cdf.is_none() {
        tracing::warn!(
            "train: weighted_real is set but {} has no positive `weight` column; sampling uniformly",
            data.display()
        );
    }
    Ok((real, imagined, cdf))
}

/// `train --algo bcq`: BCQ on D_total with periodic evaluation in the target dynamics.
pub fn train_bcq(
    td: &TrainData<'_>,
    cfg: &crate::agents::bcq::BcqConfig,
    budget: &TrainBudget,
    cx: &Ctx<'_>,
) -> Result<Value> {
    let (real, imagined, cdf) = offline_rows(td.data, td.real, cfg.weighted_real, td.env)?;
    let mut agent = crate::agents::bcq::Bcq::new(cfg.clone(), real.obs_dim, real.act_dim, cx.seed);
    let mut source = crate::agents::train::Mixed {
        real: &real,
        cdf,
        imagined: imagined.as_ref(),
        batch: cfg.batch,
        imagined_per_batch: cfg.imagined_per_batch,
    };
    train_with(&mut agent, td, &real, imagined.as_ref(), &mut source, budget, cx)
}

/// `train --algo td3bc|iql|…`: a registered offline-RL learner (config: its hyperparameters as
/// JSON) on D_total. Imagined rows take `imagined_per_batch` of every 100 rows of its batch
/// (BCQ's ROMI ratio, scaled to the learner's batch size); real rows are drawn ∝ ROMI's return
/// weight when `weighted_real`.
pub fn train_learner(
    td: &TrainData<'_>,
    algo: &str,
    config: &Value,
    imagined_per_batch: usize,
    weighted_real: bool,
    budget: &TrainBudget,
    cx: &Ctx<'_>,
) -> Result<Value> {
    let (real, imagined, cdf) = offline_rows(td.data, td.real, weighted_real, td.env)?;
    let mut agent = crate::agents::learner::build(algo, config, real.obs_dim, real.act_dim, cx.seed)?;
    let batch = agent.batch_size();
    let mut source = crate::agents::train::Mixed {
        real: &real,
        cdf,
        imagined: imagined.as_ref(),
        batch,
        imagined_per_batch: imagined_rows_of(batch, imagined_per_batch),
    };
    train_with(agent.as_mut(), td, &real, imagined.as_ref(), &mut source, budget, cx)
}

/// Imagined rows of a `batch`-row batch at `per_100` of every 100 (rounded).
pub fn imagined_rows_of(batch: usize, per_100: usize) -> usize {
    ((batch * per_100) as f64 / 100.0).round() as usize
}

/// A training stage's checkpoint inside its [`super::Stage::resume_dir`].
pub const RESUME_FILE: &str = "state.safetensors";

/// The step a training checkpoint in `resume_dir` has reached, if there is one: what
/// `cari study --plan` counts as already done of an interrupted train stage.
pub fn resumed_step(resume_dir: &Path) -> Option<usize> {
    resume_field(resume_dir, "step")
}

/// The epoch an interrupted dynamics-model fit in `resume_dir` resumes at, if any.
pub fn resumed_epoch(resume_dir: &Path) -> Option<usize> {
    resume_field(resume_dir, "next_epoch")
}

fn resume_field(resume_dir: &Path, key: &str) -> Option<usize> {
    let (_, meta) = crate::nn::safetensors::load(&resume_dir.join(RESUME_FILE)).ok()?;
    let v: Value = serde_json::from_str(meta.get("resume")?).ok()?;
    v.get(key)?.as_u64().map(|s| s as usize)
}

/// Writes a learning curve as `curve.csv` and `curve.parquet`: a `step` column, then `names`.
fn write_curve(dir: &Path, names: &[&str], rows: &[(u64, Vec<f64>)]) -> Result<()> {
    use arrow_array::{ArrayRef, Float64Array, UInt64Array};
    use std::sync::Arc;
    let csv = dir.join("curve.csv");
    let mut text = format!("step,{}\n", names.join(","));
    for (step, v) in rows {
        let vals: Vec<String> = v.iter().map(|x| format!("{x:.6}")).collect();
        text.push_str(&format!("{step},{}\n", vals.join(",")));
    }
    std::fs::write(&csv, text).at(&csv)?;
    let mut cols: Vec<(&str, ArrayRef)> =
        vec![("step", Arc::new(UInt64Array::from(rows.iter().map(|r| r.0).collect::<Vec<_>>())))];
    for (k, n) in names.iter().enumerate() {
        cols.push((n, Arc::new(Float64Array::from(rows.iter().map(|r| r.1[k]).collect::<Vec<_>>()))));
    }
    parquet::write_columns(&dir.join("curve.parquet"), cols, &[])
}

/// `train --algo bc`: behaviour cloning on D_env plus, when present, imagined traces (BMIL:
/// `demo_ratio` of each batch from the real rows, the rest from traces no longer than the
/// schedule's current length when `max_trace` is set), evaluated like BCQ (`td.real` is not
/// read: BMIL's real rows are D_env's).
pub fn train_bc(
    td: &TrainData<'_>,
    cfg: &crate::agents::bc::BcConfig,
    budget: &TrainBudget,
    max_trace: Option<usize>,
    cx: &Ctx<'_>,
) -> Result<Value> {
    let (real, imagined) = load_total(td.data)?;
    check_obs_width(&real, td.env)?;
    let mut agent = crate::agents::bc::Bc::new(cfg.clone(), real.obs_dim, real.act_dim, cx.seed);
    let mut source = crate::agents::train::Traces::new(&real, imagined.as_ref(), cfg.batch, cfg.demo_ratio, max_trace);
    train_with(&mut agent, td, &real, imagined.as_ref(), &mut source, budget, cx)
}

/// `train --algo bc` as BMIL's trainer runs it ([`crate::agents::refit`]): on the mix alone,
/// refitting the backward model and drawing new traces before every epoch. The last refit's
/// model is kept beside the agent as `model.safetensors`.
pub fn train_bc_refit(
    td: &TrainData<'_>,
    cfg: &crate::agents::bc::BcConfig,
    budget: &TrainBudget,
    refit: &crate::agents::refit::RefitConfig,
    cx: &Ctx<'_>,
) -> Result<Value> {
    let (real, imagined) = load_total(td.data)?;
    if imagined.is_some() {
        return Err(Error::Invalid(format!(
            "train (bmil refit): {} holds imagined rows; a refitting BMIL draws its own traces from the mix",
            td.data.display()
        )));
    }
    check_obs_width(&real, td.env)?;
    let mut agent = crate::agents::bc::Bc::new(cfg.clone(), real.obs_dim, real.act_dim, cx.seed);
    let mut source = crate::agents::refit::Refit::new(&real, refit.clone(), cfg.batch, cfg.demo_ratio, cx.seed)?;
    let m = train_with(&mut agent, td, &real, None, &mut source, budget, cx)?;
    source.model().save(&cx.dir.join(MODEL_FILE), &BTreeMap::new())?;
    Ok(m)
}
