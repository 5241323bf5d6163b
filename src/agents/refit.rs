//! BMIL's batches as its trainer makes them (`bmil/src/trainer/bc.py:33-131`, CDG ca2fe0b): before
//! every epoch of `epoch_steps` BC steps the backward model is refitted to convergence on the
//! demonstrations (one [`Converging::update_converge`], continuing the last one's weights and
//! Adam moments on a new 80/20 split) and one new trace from every demonstration state replaces
//! the last epoch's, at that epoch's length (`threshold_linear_fn`). Each batch is then
//! `demo_ratio` demonstrations and the rest trace rows, both uniform.
//!
//! Refit `k` draws its split from (seed, "bmil-fit", k) (refit 0 on fresh nets is the
//! `fit-bmil-backward` stage's fit, bit for bit), and epoch `e`'s traces chunk `c` from (seed,
//! "bmil-refit-traces-<e>", c), so a resumed run only needs the model and its optimisers: it
//! draws the current epoch's traces again from them.

use super::Batch;
use super::learner::Tensors;
use crate::data::Transitions;
use crate::error::{Error, Result};
use crate::models::bmil::{BmilModelConfig, Converging};
use crate::rng::Rng;
use serde::{Deserialize, Serialize};

/// The refit's settings (part of the train stage's config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RefitConfig {
    /// Each refit's fit settings (its epoch cap is the profile's `budget.model_epochs`).
    pub model: BmilModelConfig,
    /// BC steps per epoch (BMIL: 250).
    pub epoch_steps: usize,
    /// The traces' action-noise scale (`scale_coef`, CDG: 40).
    pub noise_scale: f32,
    /// The longest trace (BMIL: 10).
    pub max_trace: usize,
    /// Grow the trace length over the epochs as BMIL's schedule does; off: `max_trace` always.
    pub schedule: bool,
    /// Start states per trace chunk (one random stream each).
    pub chunk: usize,
}

/// BMIL's trace length at `epoch` of `epochs`: `threshold_linear_fn(epoch, [E/4, E], [1, max])`
/// (`bmil/src/utils.py:15-26`; CDG's yaml: epochs [100, 400] → sizes [1, 10], so 1 until epoch
/// 100, then a linear rise truncated to an integer, 9 at the last epoch). The start epoch is
/// scaled with the run: a quarter of it, as 100 is of 400.
pub fn epoch_trace_len(epoch: usize, epochs: usize, max_len: usize) -> usize {
    let max_len = max_len.max(1);
    let e0 = epochs as f64 / 4.0;
    let span = epochs as f64 - e0;
    if span <= 0.0 {
        return max_len;
    }
    let v = 1.0 + (epoch as f64 - e0) / span * (max_len - 1) as f64;
    v.clamp(1.0, max_len as f64) as usize
}

/// One epoch's refit, as the metrics and a resumed run keep it.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RefitLog {
    /// The fit's epochs.
    fit_epochs: usize,
    /// Its last epoch's holdout MSE, action + state change (bits: JSON floats do not all
    /// round-trip, and a resumed run writes the same metrics).
    holdout_mse: u64,
    /// The epoch's trace length.
    trace_len: usize,
}

/// The batch source of a BMIL run that refits every epoch.
pub struct Refit<'a> {
    real: &'a Transitions,
    cfg: RefitConfig,
    seed: u64,
    batch: usize,
    n_demo: usize,
    conv: Converging,
    /// The epoch whose traces `trace_s` / `trace_a` hold.
    epoch: Option<usize>,
    trace_s: Vec<f32>,
    trace_a: Vec<f32>,
    /// One entry per refit done (the model is that of the last).
    log: Vec<RefitLog>,
    /// Refits this instance ran (a resumed run's later ones only).
    fitted_here: usize,
}

impl<'a> Refit<'a> {
    /// A source over the demonstrations `real` (they are also what every refit fits and every
    /// trace starts from), `batch` rows with `demo_ratio` of them demonstrations; the model
    /// starts from fresh nets seeded by `seed`.
    pub fn new(real: &'a Transitions, cfg: RefitConfig, batch: usize, demo_ratio: f64, seed: u64) -> Result<Self> {
        if real.len() < 2 {
            return Err(Error::Invalid(format!("bmil refit: {} demonstration rows, need at least 2", real.len())));
        }
        if cfg.epoch_steps == 0 || cfg.chunk == 0 || cfg.max_trace == 0 || cfg.max_trace > 255 {
            return Err(Error::Invalid(format!(
                "bmil refit: epoch_steps ({}) and chunk ({}) must be positive and the trace length ({}) in 1..=255",
                cfg.epoch_steps, cfg.chunk, cfg.max_trace
            )));
        }
        let conv = Converging::new(cfg.model.clone(), real.obs_dim, real.act_dim, seed);
        let n_demo = ((batch as f64 * demo_ratio).round() as usize).min(batch);
        Ok(Refit {
            real,
            cfg,
            seed,
            batch,
            n_demo,
            conv,
            epoch: None,
            trace_s: vec![],
            trace_a: vec![],
            log: vec![],
            fitted_here: 0,
        })
    }

    /// Refits run by this instance, not restored from a checkpoint.
    pub fn fitted_here(&self) -> usize {
        self.fitted_here
    }

    /// The backward model as it is now (after the last refit).
    pub fn model(&self) -> &crate::models::bmil::BackwardModel {
        &self.conv.model
    }

    /// Refits up to epoch `e`'s and draws its traces.
    fn enter(&mut self, e: usize, epochs: usize) -> Result<()> {
        while self.log.len() <= e {
            let k = self.log.len();
            let fit = self.conv.update_converge(self.real, self.seed, k as u64, None, |_| {})?;
            let last = fit.log.last().map_or(f64::NAN, |l| l.holdout_act_mse + l.holdout_obs_mse);
            let trace_len =
                if self.cfg.schedule { epoch_trace_len(k, epochs, self.cfg.max_trace) } else { self.cfg.max_trace };
            tracing::info!(
                "bmil refit {k} of {epochs}: {} epochs ({}), holdout MSE {last:.5}; traces of length {trace_len}",
                fit.epochs,
                fit.stop_reason
            );
            self.log.push(RefitLog { fit_epochs: fit.epochs, holdout_mse: last.to_bits(), trace_len });
            self.fitted_here += 1;
        }
        let len = self.log[e].trace_len;
        let (obs_dim, act_dim) = (self.real.obs_dim, self.real.act_dim);
        let stream = format!("bmil-refit-traces-{e}");
        let obs = &self.real.observations[..self.real.len() * obs_dim];
        let parts = self.conv.model.traces_by_chunk(
            obs,
            self.cfg.chunk,
            len,
            self.cfg.noise_scale,
            self.seed,
            &stream,
            |lo, hi, steps| {
                let mut s = Vec::with_capacity(len * (hi - lo) * obs_dim);
                let mut a = Vec::with_capacity(len * (hi - lo) * act_dim);
                for (prev, act, _) in steps {
                    s.extend(prev);
                    a.extend(act);
                }
                (s, a)
            },
        );
        self.trace_s.clear();
        self.trace_a.clear();
        for (s, a) in parts {
            self.trace_s.extend(s);
            self.trace_a.extend(a);
        }
        let bad = self.trace_s.iter().chain(&self.trace_a).filter(|v| !v.is_finite()).count();
        if bad > 0 {
            return Err(Error::Diverged(format!("bmil refit {e}: {bad} non-finite values in the traces")));
        }
        self.epoch = Some(e);
        Ok(())
    }
}

impl super::train::BatchSource for Refit<'_> {
    fn sample(&mut self, step: usize, steps: usize, rng: &mut Rng) -> Result<Batch> {
        let e = (step.max(1) - 1) / self.cfg.epoch_steps;
        if self.epoch != Some(e) {
            self.enter(e, steps.div_ceil(self.cfg.epoch_steps))?;
        }
        let (obs_dim, act_dim) = (self.real.obs_dim, self.real.act_dim);
        let mut b = super::train::demonstrations(self.real, self.batch, self.n_demo, rng);
        let rows = self.trace_a.len() / act_dim;
        for _ in self.n_demo..self.batch {
            let i = rng.below(rows as u64) as usize;
            b.s.extend_from_slice(&self.trace_s[i * obs_dim..(i + 1) * obs_dim]);
            b.a.extend_from_slice(&self.trace_a[i * act_dim..(i + 1) * act_dim]);
        }
        Ok(b)
    }

    fn curve(&self) -> Vec<(&'static str, f64)> {
        let last = self.log.last();
        vec![
            ("trace_len", last.map_or(0.0, |l| l.trace_len as f64)),
            ("model_fit_epochs", last.map_or(0.0, |l| l.fit_epochs as f64)),
            ("model_holdout_mse", last.map_or(f64::NAN, |l| f64::from_bits(l.holdout_mse))),
        ]
    }

    fn metrics(&self) -> serde_json::Map<String, serde_json::Value> {
        use serde_json::json;
        let mut m = serde_json::Map::new();
        m.insert("demo_share".into(), json!(self.n_demo as f64 / self.batch as f64));
        m.insert("refits".into(), json!(self.log.len()));
        m.insert("refit_fit_epochs".into(), json!(self.log.iter().map(|l| l.fit_epochs).collect::<Vec<_>>()));
        m.insert(
            "refit_holdout_mse".into(),
            json!(self.log.iter().map(|l| f64::from_bits(l.holdout_mse)).collect::<Vec<_>>()),
        );
        m.insert("refit_trace_len".into(), json!(self.log.iter().map(|l| l.trace_len).collect::<Vec<_>>()));
        m
    }

    fn save(&self, t: &mut Tensors) -> serde_json::Value {
        self.conv.put("", t);
        serde_json::json!({ "calls": self.log.len(), "log": self.log })
    }

    fn load(&mut self, t: &Tensors, v: &serde_json::Value) -> std::result::Result<(), String> {
        let calls = v.get("calls").and_then(|c| c.as_u64()).ok_or("no bmil refit state (`calls`)")? as usize;
        let log: Vec<RefitLog> =
            serde_json::from_value(v.get("log").cloned().unwrap_or_default()).map_err(|e| format!("refit log: {e}"))?;
        if log.len() != calls {
            return Err(format!("refit log has {} entries for {calls} refits", log.len()));
        }
        self.conv.take("", t)?;
        (self.log, self.epoch) = (log, None);
        Ok(())
    }
}
