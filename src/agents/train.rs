//! The one training loop every learner runs: batches from a [`BatchSource`], a gradient step,
//! evaluations in the target dynamics at a fixed cadence, a checkpoint at each (so a killed run
//! resumes and ends with the same bytes), and the learning curve with final / best metrics.
//! Batch composition (real : imagined, return-weighted real rows, BMIL's growing traces) is the
//! source's business, never a learner's.

use super::Batch;
use super::learner::{Learner, Tensors};
use crate::data::Transitions;
use crate::envs::EnvModel;
use crate::envs::eval::{Policy, evaluate};
use crate::error::Result;
use crate::rng::Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Training budget of a train stage.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrainBudget {
    /// Gradient steps.
    pub steps: usize,
    /// Evaluate every this many steps (and after the last).
    pub eval_every: usize,
    /// Episodes per evaluation.
    pub eval_episodes: usize,
    /// Keep the checkpoint of the best evaluation and, after the last step, evaluate it again
    /// with this many fresh episodes: the score CDG reports for ROMI, CARI and FOMI
    /// (`cari/scripts/train_bcq_cari.py:185-212`). Absent from the stage config when off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reevaluate_best: Option<usize>,
}

/// The best checkpoint of a run, evaluated again after training ([`TrainBudget::reevaluate_best`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Reevaluated {
    /// Step of the evaluation that scored best (the later one on a tie, as CDG's `>=`).
    pub step: u64,
    /// Fresh episodes run (seeded `seed + 200`, apart from the curve's `seed + 100`).
    pub episodes: usize,
    /// Their mean return.
    pub return_mean: f64,
    /// Their D4RL normalized score.
    pub normalized_score: f64,
}

/// Where a learner's batches come from.
pub trait BatchSource {
    /// The batch of step `step` (1-based) of `steps`, drawn from `rng`.
    fn sample(&mut self, step: usize, steps: usize, rng: &mut Rng) -> Result<Batch>;
    /// Curve columns the source adds after the learner's losses, with their values now.
    fn curve(&self) -> Vec<(&'static str, f64)> {
        vec![]
    }
    /// Numbers for the stage's metrics (BMIL's demonstration share).
    fn metrics(&self) -> serde_json::Map<String, serde_json::Value> {
        serde_json::Map::new()
    }
    /// What a resumed run needs of the source besides the training stream (BMIL's refitted
    /// model): tensors into `t`, the rest as the returned JSON. Sources that hold nothing
    /// learnt write nothing.
    fn save(&self, _t: &mut Tensors) -> serde_json::Value {
        serde_json::Value::Null
    }
    /// Restores what [`BatchSource::save`] wrote.
    fn load(&mut self, _t: &Tensors, _v: &serde_json::Value) -> std::result::Result<(), String> {
        Ok(())
    }
}

/// Real rows (uniform or ∝ ROMI's return weight) with a fixed number of imagined rows per batch:
/// every offline-RL learner's source (sfujim/BCQ's buffer; ROMI's 90 : 10; CABI's 70 : 30).
pub struct Mixed<'a> {
    /// Real rows.
    pub real: &'a Transitions,
    /// Their cumulative sampling weights, or `None` for uniform.
    pub cdf: Option<Vec<f64>>,
    /// Imagined rows, if any.
    pub imagined: Option<&'a Transitions>,
    /// Rows per batch.
    pub batch: usize,
    /// Imagined rows per batch (ignored without imagined rows).
    pub imagined_per_batch: usize,
}

impl BatchSource for Mixed<'_> {
    fn sample(&mut self, _step: usize, _steps: usize, rng: &mut Rng) -> Result<Batch> {
        Ok(super::bcq::sample_batch(
            self.real,
            self.cdf.as_deref(),
            self.imagined,
            self.batch,
            self.imagined_per_batch,
            rng,
        ))
    }
}

/// BMIL's batches: `demo_ratio` of each batch from the real rows, the rest from backward traces
/// no longer than its schedule's current length (`bc::trace_len`; all of them without one).
/// States and actions only: BC reads nothing else.
pub struct Traces<'a> {
    real: &'a Transitions,
    imagined: Option<&'a Transitions>,
    /// Trace rows ordered by rollout step, so "length ≤ L" is a prefix of them.
    order: Vec<usize>,
    /// Trace rows of length ≤ L, for each L.
    by_len: Vec<usize>,
    batch: usize,
    n_demo: usize,
    max_trace: Option<usize>,
    len_now: usize,
}

impl<'a> Traces<'a> {
    /// A source of `batch` rows, `demo_ratio` of them real when there are traces.
    pub fn new(
        real: &'a Transitions,
        imagined: Option<&'a Transitions>,
        batch: usize,
        demo_ratio: f64,
        max_trace: Option<usize>,
    ) -> Self {
        let (order, by_len) = match imagined {
            Some(t) if !t.is_empty() => {
                let h = t.horizon.clone().unwrap_or_else(|| vec![1; t.len()]);
                let mut idx: Vec<usize> = (0..t.len()).collect();
                idx.sort_by_key(|&i| (h[i], i));
                let max_h = h.iter().copied().max().unwrap_or(1) as usize;
                let prefix = (0..=max_h).map(|l| h.iter().filter(|x| (**x as usize) <= l).count()).collect();
                (idx, prefix)
            }
            _ => (vec![], vec![]),
        };
        let n_demo = if order.is_empty() { batch } else { (batch as f64 * demo_ratio).round() as usize };
        Traces { real, imagined, order, by_len, batch, n_demo, max_trace, len_now: 0 }
    }
}

/// A BC batch's first `n_demo` rows, uniform over `real` (states and actions only), with room
/// for `batch` rows: BMIL's demonstration share, before its trace rows.
pub(crate) fn demonstrations(real: &Transitions, batch: usize, n_demo: usize, rng: &mut Rng) -> Batch {
    let mut b = Batch {
        s: Vec::with_capacity(batch * real.obs_dim),
        a: Vec::with_capacity(batch * real.act_dim),
        ..Default::default()
    };
    for _ in 0..n_demo {
        let i = rng.below(real.len() as u64) as usize;
        b.s.extend_from_slice(real.obs(i));
        b.a.extend_from_slice(real.action(i));
    }
    b
}

impl BatchSource for Traces<'_> {
    fn sample(&mut self, step: usize, steps: usize, rng: &mut Rng) -> Result<Batch> {
        let mut b = demonstrations(self.real, self.batch, self.n_demo, rng);
        if let Some(t) = self.imagined.filter(|_| !self.order.is_empty()) {
            let max_h = self.by_len.len() - 1;
            self.len_now =
                self.max_trace.map_or(max_h, |m| super::bc::trace_len(step as f64 / steps as f64, m).min(max_h));
            let avail = self.by_len[self.len_now].max(1);
            for _ in self.n_demo..self.batch {
                let i = self.order[rng.below(avail as u64) as usize];
                b.s.extend_from_slice(t.obs(i));
                b.a.extend_from_slice(t.action(i));
            }
        }
        Ok(b)
    }
    fn curve(&self) -> Vec<(&'static str, f64)> {
        vec![("trace_len", self.len_now as f64)]
    }
    fn metrics(&self) -> serde_json::Map<String, serde_json::Value> {
        let mut m = serde_json::Map::new();
        m.insert("demo_share".into(), serde_json::json!(self.n_demo as f64 / self.batch as f64));
        m
    }
}

/// A finished run: the learning curve and what it cost.
#[derive(Debug, Clone)]
pub struct Curve {
    /// Column names after `step`: return mean/std, normalized score, the learner's losses, the
    /// source's columns, mean episode length.
    pub names: Vec<String>,
    /// One row per evaluation: (step, values in `names` order).
    pub rows: Vec<(u64, Vec<f64>)>,
    /// Seconds spent in batches and gradient steps (earlier attempts included).
    pub train_s: f64,
    /// The best checkpoint re-evaluated, when the budget asks for it.
    pub reevaluated: Option<Reevaluated>,
}

impl Curve {
    /// Column `name` of the last evaluation.
    pub fn last(&self, name: &str) -> Option<f64> {
        let k = self.names.iter().position(|n| n == name)?;
        self.rows.last().map(|r| r.1[k])
    }
    /// The highest normalized score over the evaluations (optimistic, as CDG reports).
    pub fn best_normalized(&self) -> f64 {
        self.rows.iter().map(|r| r.1[2]).fold(f64::NEG_INFINITY, f64::max)
    }
}

/// What a checkpoint holds besides the tensors. The curve's values are kept as their bits:
/// JSON's decimal floats do not always parse back to the same f64, and a resumed run must
/// write the curve an uninterrupted one writes, byte for byte.
#[derive(Serialize, Deserialize)]
struct ResumeMeta {
    step: usize,
    rng: [u64; 4],
    /// Rows of checkpoints written before `row_bits` (decimal; read, never written).
    #[serde(default, skip_serializing)]
    rows: Vec<(u64, Vec<f64>)>,
    #[serde(default)]
    row_bits: Vec<(u64, Vec<u64>)>,
    train_s: f64,
    /// Step and score bits of the best evaluation so far, whose tensors the checkpoint holds
    /// under [`BEST`] (only under [`TrainBudget::reevaluate_best`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    best: Option<(u64, u64)>,
    /// The batch source's own state ([`BatchSource::save`]); its tensors are under [`SOURCE`].
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    source: serde_json::Value,
}

/// Prefix of the best checkpoint's tensors inside a training checkpoint.
const BEST: &str = "best/";
/// Prefix of the batch source's tensors inside a training checkpoint.
const SOURCE: &str = "source/";

impl ResumeMeta {
    fn new(
        step: usize,
        rng: [u64; 4],
        rows: &[(u64, Vec<f64>)],
        train_s: f64,
        best: Option<(u64, f64)>,
        source: serde_json::Value,
    ) -> Self {
        let row_bits = rows.iter().map(|(s, v)| (*s, v.iter().map(|x| x.to_bits()).collect())).collect();
        ResumeMeta { step, rng, rows: vec![], row_bits, train_s, best: best.map(|(s, b)| (s, b.to_bits())), source }
    }
    fn curve_rows(self) -> Vec<(u64, Vec<f64>)> {
        if self.row_bits.is_empty() {
            return self.rows;
        }
        self.row_bits.into_iter().map(|(s, v)| (s, v.into_iter().map(f64::from_bits).collect())).collect()
    }
}

/// Trains `learner` (prepared on the `real` rows) for `budget.steps` steps on batches from
/// `source`, evaluating in `target`
/// (episodes seeded `seed + 100`). With `state_file` it checkpoints at every evaluation and
/// resumes from an existing one; the training stream is `<algo>-train` of `seed`.
pub fn run(
    learner: &mut dyn Learner,
    real: &Transitions,
    source: &mut dyn BatchSource,
    target: &EnvModel,
    budget: &TrainBudget,
    seed: u64,
    state_file: Option<&Path>,
) -> Result<Curve> {
    let algo = learner.algo();
    learner.prepare(real, budget.steps);
    let mut rng = Rng::stream(seed, &format!("{algo}-train"), 0);
    let n_loss = learner.loss_names().len();
    let mut names: Vec<String> = ["return_mean", "return_std", "normalized_score"].map(String::from).to_vec();
    names.extend(learner.loss_names().iter().map(|s| s.to_string()));
    names.extend(source.curve().iter().map(|(n, _)| n.to_string()));
    names.push("length_mean".into());
    let mut rows: Vec<(u64, Vec<f64>)> = Vec::new();
    // Per column: sum and count of the finite values since the last evaluation (a learner
    // returns NaN for what it did not compute on a step: TD3+BC's actor loss between updates).
    let mut acc = vec![(0.0f64, 0usize); n_loss];
    let mut train_s = 0.0;
    let mut first = 1;
    // The best evaluation so far (step, normalized score) and its tensors.
    let mut best: Option<(u64, f64)> = None;
    let mut best_t: Option<Tensors> = None;
    if let Some(f) = state_file.filter(|f| f.is_file()) {
        let prefixed = |t: &Tensors, p: &str| -> Tensors {
            t.iter().filter_map(|(k, v)| Some((k.strip_prefix(p)?.to_string(), v.clone()))).collect()
        };
        let mut source_t = Tensors::new();
        let st: ResumeMeta = crate::models::load_state(f, |t| {
            let kept = prefixed(t, BEST);
            best_t = (!kept.is_empty()).then_some(kept);
            source_t = prefixed(t, SOURCE);
            learner.take(t)
        })?;
        source
            .load(&source_t, &st.source)
            .map_err(|e| crate::error::Error::Invalid(format!("{}: batch source state: {e}", f.display())))?;
        rng = Rng::from_state(st.rng);
        (train_s, first) = (st.train_s, st.step + 1);
        best = st.best.map(|(s, b)| (s, f64::from_bits(b)));
        rows = st.curve_rows();
        tracing::info!("train {algo}: resuming at step {first} from {}", f.display());
    }
    let pb = crate::progress::bar(budget.steps as u64, &format!("train {algo}"));
    pb.set_position(first as u64 - 1);
    for step in first..=budget.steps {
        let ts = std::time::Instant::now();
        let batch = source.sample(step, budget.steps, &mut rng)?;
        let l = learner.step(&batch, &mut rng)?;
        train_s += ts.elapsed().as_secs_f64();
        for (a, x) in acc.iter_mut().zip(&l) {
            if !x.is_nan() {
                *a = (a.0 + *x, a.1 + 1);
            }
        }
        pb.inc(1);
        if step % budget.eval_every.max(1) == 0 || step == budget.steps {
            // A device learner's steps only queue work: waiting for it is training time.
            let ts = std::time::Instant::now();
            for (a, (sum, n)) in acc.iter_mut().zip(learner.sync()?) {
                *a = (a.0 + sum, a.1 + n);
            }
            train_s += ts.elapsed().as_secs_f64();
            let e = evaluate(target, &*learner as &dyn Policy, budget.eval_episodes, seed + 100)?;
            let avg: Vec<f64> = acc.iter().map(|(sum, n)| if *n == 0 { f64::NAN } else { sum / *n as f64 }).collect();
            let extra = source.curve();
            let shown: Vec<String> = learner
                .loss_names()
                .iter()
                .zip(&avg)
                .map(|(n, v)| format!("{n} {v:.4}"))
                .chain(extra.iter().map(|(n, v)| format!("{n} {v}")))
                .collect();
            tracing::info!(
                "train {algo}: step {step}: return {:.1} ± {:.1}, normalized {:.2}, {}",
                e.return_mean,
                e.return_std,
                e.normalized_score,
                shown.join(", ")
            );
            let mut v = vec![e.return_mean, e.return_std, e.normalized_score];
            v.extend(avg);
            v.extend(extra.iter().map(|(_, x)| *x));
            v.push(e.length_mean());
            rows.push((step as u64, v));
            acc.iter_mut().for_each(|a| *a = (0.0, 0));
            // CDG keeps the policy whose evaluation is >= every earlier one.
            if budget.reevaluate_best.is_some() && best.is_none_or(|(_, b)| e.normalized_score >= b) {
                let mut t = Tensors::new();
                learner.put(&mut t);
                best = Some((step as u64, e.normalized_score));
                best_t = Some(t);
            }
            if let Some(f) = state_file {
                let mut t = Tensors::new();
                learner.put(&mut t);
                for (k, v) in best_t.iter().flatten() {
                    t.insert(format!("{BEST}{k}"), v.clone());
                }
                let mut st = Tensors::new();
                let source_state = source.save(&mut st);
                for (k, v) in st {
                    t.insert(format!("{SOURCE}{k}"), v);
                }
                let meta = ResumeMeta::new(step, rng.state(), &rows, train_s, best, source_state);
                crate::models::save_state(f, &t, &meta)?;
            }
        }
    }
    pb.finish_and_clear();
    let reevaluated = match (budget.reevaluate_best, best, &best_t) {
        (Some(episodes), Some((step, _)), Some(bt)) => {
            // Evaluate the best checkpoint, then put the final state back (the stage saves it).
            let mut last = Tensors::new();
            learner.put(&mut last);
            learner.take(bt).map_err(crate::error::Error::Invalid)?;
            let e = evaluate(target, &*learner as &dyn Policy, episodes, seed + 200)?;
            learner.take(&last).map_err(crate::error::Error::Invalid)?;
            tracing::info!(
                "train {algo}: best checkpoint (step {step}) re-evaluated over {episodes} episodes: normalized {:.2}",
                e.normalized_score
            );
            Some(Reevaluated { step, episodes, return_mean: e.return_mean, normalized_score: e.normalized_score })
        }
        _ => None,
    };
    Ok(Curve { names, rows, train_s, reevaluated })
}
