//! BMIL's backward model (Park & Wong, 2022; jypark0/bmil `src/dynamics/backward.py`, used as is
//! by CDG's `bmil/`; research/anchors.md §4): two probabilistic nets, `act_net`: s′ → N(a) and
//! `obs_net`: [s′, a] → N(s − s′), each an MLP of three ReLU layers of 256 and a fourth linear
//! 256 layer (tianshou's `MLP` puts no activation on its output) with linear μ and log-variance
//! heads. The log-variance is bounded by learnable vectors as BMIL writes it, the lower bound
//! with its sign quirk (`min − softplus(lv − min)`, so it always lies below `min`). Fitted "to
//! convergence" (20 % holdout, stop after more than 3 epochs without a 0.1 % holdout gain) with
//! Adam lr 1e-3 and PyTorch's coupled L2 weight decay 1e-5.
//!
//! Traces ([`BackwardModel::traces`]) sample as BMIL does: `Normal(μ, x)` is handed the
//! *variance* expression as its scale, so the action noise std is
//! `scale_coef · (−lv) · e^{lv}` ("entropy" noise; CDG: 40) and the state noise std `e^{lv}`.
//! Actions are not clipped after sampling (only μ is, to the action bounds), rewards are 0.

use super::gather_rows;
use crate::error::{Error, Result};
use crate::nn::dense::{Activation, Dense, DenseGrad};
use crate::nn::mlp::Mlp;
use crate::nn::safetensors::{self, F32Tensor};
use crate::nn::{Adam, sigmoid, softplus};
use crate::rng::Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Format tag of a saved model.
#[doc(hidden)]
pub const FORMAT: &str = "cari-bmil-backward";

/// Fit hyperparameters (jypark0/bmil `conf/dynamics/backward.yaml`, `src/trainer/bc.py`; the
/// batch is the policy's, CDG's 256).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BmilModelConfig {
    /// Width of the four trunk layers (256).
    pub hidden: usize,
    /// Adam learning rate (1e-3).
    pub lr: f32,
    /// Coupled L2 weight decay on every parameter (torch Adam `weight_decay` 1e-5).
    pub weight_decay: f32,
    /// Batch size (CDG: the policy batch, 256).
    pub batch: usize,
    /// Holdout share (0.2).
    pub holdout_ratio: f64,
    /// Stop after more than this many epochs without improvement (`max_epochs_since_update` 3).
    pub patience: usize,
    /// Relative holdout gain that counts as improvement (`improvement_threshold` 1e-3).
    pub min_improvement: f64,
    /// Epoch cap (the profile's `budget.model_epochs`; BMIL has none).
    pub max_epochs: usize,
    /// Score each epoch as BMIL does: the holdout MSE of the last batch of a reshuffled holdout
    /// (`backward.py:394-450` compares `test_loss` after its loop over
    /// `test_batch.split(batch_size, merge_last=True)`, i.e. the last batch's), not the whole
    /// holdout's. Absent from the stage config when off, so fits keyed before it keep their key.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub holdout_last_batch: bool,
}

impl Default for BmilModelConfig {
    fn default() -> Self {
        BmilModelConfig {
            hidden: 256,
            lr: 1e-3,
            weight_decay: 1e-5,
            batch: 256,
            holdout_ratio: 0.2,
            patience: 3,
            min_improvement: 1e-3,
            max_epochs: 1000,
            holdout_last_batch: false,
        }
    }
}

/// BMIL's initial log-variance bounds (`SIGMA_MIN`, `SIGMA_MAX`).
const LV_MIN0: f32 = -10.0;
const LV_MAX0: f32 = 0.5;

/// One probabilistic net: trunk + one head layer of width 2·out (μ | raw log-variance; two
/// linear heads on the same features are one layer of twice the width) and the learnable bounds.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbNet {
    /// Trunk and head.
    pub net: Mlp,
    /// Learnable lower log-variance bound, `[out]`.
    pub min_lv: Vec<f32>,
    /// Learnable upper log-variance bound, `[out]`.
    pub max_lv: Vec<f32>,
    /// Clamp of μ (the action bounds for `act_net`; none for `obs_net`, as MuJoCo's observation
    /// space is unbounded).
    pub mu_bound: Option<(f32, f32)>,
}

/// Gradients of a [`ProbNet`].
#[doc(hidden)]
pub struct ProbGrad {
    pub net: Vec<DenseGrad>,
    pub min_lv: Vec<f32>,
    pub max_lv: Vec<f32>,
}

impl ProbNet {
    /// A fresh net `inp → out`.
    pub fn new(inp: usize, out: usize, hidden: usize, mu_bound: Option<(f32, f32)>, rng: &mut Rng) -> Self {
        let layers = vec![
            Dense::torch_trunc_normal(inp, hidden, Activation::Relu, rng),
            Dense::torch_trunc_normal(hidden, hidden, Activation::Relu, rng),
            Dense::torch_trunc_normal(hidden, hidden, Activation::Relu, rng),
            Dense::torch_trunc_normal(hidden, hidden, Activation::Linear, rng),
            Dense::torch_trunc_normal(hidden, 2 * out, Activation::Linear, rng),
        ];
        ProbNet { net: Mlp { layers }, min_lv: vec![LV_MIN0; out], max_lv: vec![LV_MAX0; out], mu_bound }
    }

    /// Output width.
    pub fn out(&self) -> usize {
        self.min_lv.len()
    }

    /// Bounded μ and log-variance from the raw head output of `rows` rows.
    fn heads(&self, o: &[f32], rows: usize) -> (Vec<f32>, Vec<f32>) {
        let d = self.out();
        let (mut mu, mut lv) = (Vec::with_capacity(rows * d), Vec::with_capacity(rows * d));
        for r in o.chunks(2 * d) {
            for j in 0..d {
                let m = r[j];
                mu.push(self.mu_bound.map_or(m, |(lo, hi)| m.clamp(lo, hi)));
                let lv1 = self.max_lv[j] - softplus(self.max_lv[j] - r[d + j]);
                lv.push(self.min_lv[j] - softplus(lv1 - self.min_lv[j]));
            }
        }
        (mu, lv)
    }

    /// μ (clamped) and log-variance for `rows` inputs.
    pub fn predict(&self, x: &[f32], rows: usize) -> (Vec<f32>, Vec<f32>) {
        self.heads(&self.net.forward(x, rows), rows)
    }

    /// Gradient of `mean((μ − y)²·e^{−lv}) + mean(lv) + 0.01·(Σ max − Σ min)` (BMIL's per-net
    /// loss, means over every element); returns the gradients and the loss.
    #[doc(hidden)]
    pub fn grad(&self, x: &[f32], y: &[f32], rows: usize) -> (ProbGrad, f64) {
        let d = self.out();
        let n = (rows * d) as f32;
        let bounds = std::cell::RefCell::new((vec![0.0f32; d], vec![0.0f32; d], 0.0f64));
        let (g, _) = self.net.grad(
            x,
            rows,
            |o| {
                let mut b = bounds.borrow_mut();
                let mut dout = vec![0.0f32; o.len()];
                let mut loss = 0.0f64;
                for r in 0..rows {
                    for j in 0..d {
                        let (m, raw) = (o[r * 2 * d + j], o[r * 2 * d + d + j]);
                        let (mx, mn) = (self.max_lv[j], self.min_lv[j]);
                        let s_hi = sigmoid(mx - raw);
                        let lv1 = mx - softplus(mx - raw);
                        let s_lo = sigmoid(lv1 - mn);
                        let lv = mn - softplus(lv1 - mn);
                        let (mc, inside) = match self.mu_bound {
                            Some((lo, hi)) => (m.clamp(lo, hi), (lo..=hi).contains(&m)),
                            None => (m, true),
                        };
                        let e = mc - y[r * d + j];
                        let inv = (-lv).exp();
                        loss += ((e * e * inv + lv) / n) as f64;
                        if inside {
                            dout[r * 2 * d + j] = 2.0 * e * inv / n;
                        }
                        let dlv = (1.0 - e * e * inv) / n;
                        // lv = mn − sp(lv1 − mn), lv1 = mx − sp(mx − raw).
                        dout[r * 2 * d + d + j] = dlv * (-s_lo) * s_hi;
                        b.1[j] += dlv * (-s_lo) * (1.0 - s_hi);
                        b.0[j] += dlv * (1.0 + s_lo);
                    }
                }
                b.2 = loss;
                dout
            },
            false,
        );
        let (mut dmin, mut dmax, mut loss) = bounds.into_inner();
        dmin.iter_mut().for_each(|v| *v -= 0.01);
        dmax.iter_mut().for_each(|v| *v += 0.01);
        loss += 0.01 * (self.max_lv.iter().sum::<f32>() - self.min_lv.iter().sum::<f32>()) as f64;
        (ProbGrad { net: g, min_lv: dmin, max_lv: dmax }, loss)
    }

    /// One Adam step with coupled L2 decay `wd` on every parameter.
    fn apply(&mut self, adam: &mut Adam, mut g: ProbGrad, wd: f32) {
        for (gl, l) in g.net.iter_mut().zip(&self.net.layers) {
            gl.w.iter_mut().zip(&l.w).for_each(|(d, p)| *d += wd * p);
            gl.b.iter_mut().zip(&l.b).for_each(|(d, p)| *d += wd * p);
        }
        g.min_lv.iter_mut().zip(&self.min_lv).for_each(|(d, p)| *d += wd * p);
        g.max_lv.iter_mut().zip(&self.max_lv).for_each(|(d, p)| *d += wd * p);
        let mut gs: Vec<&[f32]> = g.net.iter().flat_map(|g| [&g.w[..], &g.b[..]]).collect();
        gs.push(&g.min_lv);
        gs.push(&g.max_lv);
        let mut ps: Vec<&mut [f32]> = self.net.layers.iter_mut().flat_map(|l| [&mut l.w[..], &mut l.b[..]]).collect();
        ps.push(&mut self.min_lv);
        ps.push(&mut self.max_lv);
        adam.step(&mut ps, &gs);
    }

    fn sizes(&self) -> Vec<usize> {
        let mut s = self.net.sizes();
        s.extend([self.out(), self.out()]);
        s
    }

    fn put(&self, prefix: &str, t: &mut BTreeMap<String, F32Tensor>) {
        self.net.put(prefix, t);
        t.insert(format!("{prefix}.min_logvar"), F32Tensor { shape: vec![self.out()], data: self.min_lv.clone() });
        t.insert(format!("{prefix}.max_logvar"), F32Tensor { shape: vec![self.out()], data: self.max_lv.clone() });
    }

    fn take(&mut self, prefix: &str, t: &BTreeMap<String, F32Tensor>) -> std::result::Result<(), String> {
        self.net.take(prefix, t)?;
        for (k, v) in [("min_logvar", &mut self.min_lv), ("max_logvar", &mut self.max_lv)] {
            let x = t.get(&format!("{prefix}.{k}")).ok_or(format!("missing tensor {prefix}.{k}"))?;
            if x.data.len() != v.len() {
                return Err(format!("{prefix}.{k} has {} values, expected {}", x.data.len(), v.len()));
            }
            v.clone_from(&x.data);
        }
        Ok(())
    }
}

/// The two nets.
#[derive(Debug, Clone, PartialEq)]
pub struct BackwardModel {
    /// Fit settings.
    pub cfg: BmilModelConfig,
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// s′ → N(a).
    pub act_net: ProbNet,
    /// [s′, a] → N(s − s′).
    pub obs_net: ProbNet,
}

/// One epoch of a fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BmilEpoch {
    /// Epoch (0-based).
    pub epoch: usize,
    /// Mean training loss (both nets).
    pub train_loss: f64,
    /// Holdout MSE of the action means.
    pub holdout_act_mse: f64,
    /// Holdout MSE of the state-change means.
    pub holdout_obs_mse: f64,
}

/// What a fit did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BmilFit {
    /// Training rows.
    pub train_rows: usize,
    /// Holdout rows.
    pub holdout_rows: usize,
    /// Epochs run.
    pub epochs: usize,
    /// Why it stopped.
    pub stop_reason: String,
    /// Per-epoch log.
    pub log: Vec<BmilEpoch>,
    /// Gradient steps per second (both nets).
    pub steps_per_s: f64,
}

/// Resumable fit state (besides the tensors).
#[derive(Serialize, Deserialize)]
struct FitState {
    next_epoch: usize,
    best: u64,
    since: usize,
    rng: [u64; 4],
    steps: usize,
    train_s: f64,
    /// (epoch, train loss, holdout MSEs) as bits: JSON does not round-trip every f64.
    log: Vec<(usize, [u64; 3])>,
}

impl BmilEpoch {
    fn encode(&self) -> (usize, [u64; 3]) {
        (self.epoch, [self.train_loss.to_bits(), self.holdout_act_mse.to_bits(), self.holdout_obs_mse.to_bits()])
    }
    fn decode((epoch, b): &(usize, [u64; 3])) -> Self {
        let f = f64::from_bits;
        BmilEpoch { epoch: *epoch, train_loss: f(b[0]), holdout_act_mse: f(b[1]), holdout_obs_mse: f(b[2]) }
    }
}

impl BackwardModel {
    /// Fresh nets for `obs_dim`/`act_dim` (actions in [−1, 1]).
    pub fn new(cfg: BmilModelConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Self {
        let mut rng = Rng::stream(seed, "bmil-init", 0);
        let act_net = ProbNet::new(obs_dim, act_dim, cfg.hidden, Some((-1.0, 1.0)), &mut rng);
        let obs_net = ProbNet::new(obs_dim + act_dim, obs_dim, cfg.hidden, None, &mut rng);
        BackwardModel { cfg, obs_dim, act_dim, act_net, obs_net }
    }

    /// Holdout (MSE of clamped action means, MSE of state-change means) over rows `idx`.
    fn holdout(&self, ai: &[f32], al: &[f32], oi: &[f32], ol: &[f32], idx: &[usize]) -> (f64, f64) {
        let (obs_dim, act_dim) = (self.obs_dim, self.act_dim);
        let (mut ea, mut eo) = (0.0f64, 0.0f64);
        for blk in idx.chunks(4096) {
            let x = gather_rows(ai, obs_dim, blk);
            let (mu, _) = self.act_net.predict(&x, blk.len());
            let y = gather_rows(al, act_dim, blk);
            ea += mu.iter().zip(&y).map(|(m, t)| ((m - t) * (m - t)) as f64).sum::<f64>();
            let x = gather_rows(oi, obs_dim + act_dim, blk);
            let (mu, _) = self.obs_net.predict(&x, blk.len());
            let y = gather_rows(ol, obs_dim, blk);
            eo += mu.iter().zip(&y).map(|(m, t)| ((m - t) * (m - t)) as f64).sum::<f64>();
        }
        let n = idx.len().max(1) as f64;
        (ea / (n * act_dim as f64), eo / (n * obs_dim as f64))
    }

    /// Fits both nets on every row of `data` (s′ → a, [s′, a] → s − s′) to convergence from fresh
    /// weights: BMIL's first `update_converge` ([`Converging::update_converge`] call 0). With
    /// `ckpt` the state is saved at most every `every_s` seconds after an epoch and a rerun
    /// continues from it to the same model.
    pub fn fit(
        data: &crate::data::Transitions,
        cfg: &BmilModelConfig,
        seed: u64,
        ckpt: Option<&super::Checkpointing>,
        on_epoch: impl FnMut(&BmilEpoch),
    ) -> Result<(BackwardModel, BmilFit)> {
        let mut c = Converging::new(cfg.clone(), data.obs_dim, data.act_dim, seed);
        let fit = c.update_converge(data, seed, 0, ckpt, on_epoch)?;
        Ok((c.model, fit))
    }

    /// Backward traces of length `len` from each of the `rows` states `starts` (`[rows, obs]`),
    /// as BMIL's `generate_trace` with `mode = "entropy"` and `samples_per_start = 1`. Returns
    /// per step `t` (0 = the step into the start state) the rows (s, a, s′) as flat
    /// `[len][rows × width]` blocks: previous states, actions, later states.
    pub fn traces(
        &self,
        starts: &[f32],
        rows: usize,
        len: usize,
        scale_coef: f32,
        rng: &mut Rng,
    ) -> Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let (obs_dim, act_dim) = (self.obs_dim, self.act_dim);
        let mut later = starts.to_vec();
        let mut out = Vec::with_capacity(len);
        for _ in 0..len {
            let (mu_a, lv_a) = self.act_net.predict(&later, rows);
            let a: Vec<f32> = mu_a
                .iter()
                .zip(&lv_a)
                .map(|(m, lv)| {
                    let scale = (scale_coef * (-lv) * lv.exp()).max(1e-12);
                    m + scale * rng.normal() as f32
                })
                .collect();
            let x = crate::nn::concat_cols(&later, obs_dim, &a, act_dim);
            let (mu_o, lv_o) = self.obs_net.predict(&x, rows);
            let prev: Vec<f32> = later
                .iter()
                .zip(mu_o.iter().zip(&lv_o))
                .map(|(s2, (m, lv))| s2 + m + lv.exp() * rng.normal() as f32)
                .collect();
            out.push((prev.clone(), a, std::mem::replace(&mut later, prev)));
        }
        out
    }

    /// [`Self::traces`] from every row of `starts` (`[n, obs]`), `chunk` start rows at a time in
    /// parallel, chunk `c` drawing from the stream (seed, `stream`, c) so that the traces do not
    /// depend on the thread count. `f(lo, hi, steps)` turns chunk `lo..hi`'s steps into what the
    /// caller keeps; the results come back in chunk order. `chunk` must be positive (both
    /// callers refuse 0 with a config error before they get here).
    #[allow(clippy::too_many_arguments)]
    pub fn traces_by_chunk<T: Send>(
        &self,
        starts: &[f32],
        chunk: usize,
        len: usize,
        scale_coef: f32,
        seed: u64,
        stream: &str,
        f: impl Fn(usize, usize, Vec<(Vec<f32>, Vec<f32>, Vec<f32>)>) -> T + Sync,
    ) -> Vec<T> {
        use rayon::prelude::*;
        let n = starts.len() / self.obs_dim;
        (0..n.div_ceil(chunk))
            .into_par_iter()
            .map(|c| {
                let (lo, hi) = (c * chunk, ((c + 1) * chunk).min(n));
                let mut rng = Rng::stream(seed, stream, c as u64);
                let steps =
                    self.traces(&starts[lo * self.obs_dim..hi * self.obs_dim], hi - lo, len, scale_coef, &mut rng);
                f(lo, hi, steps)
            })
            .collect()
    }

    /// Writes the model with `extra` metadata.
    pub fn save(&self, path: &Path, extra: &BTreeMap<String, String>) -> Result<()> {
        let mut t = BTreeMap::new();
        self.act_net.put("act_net", &mut t);
        self.obs_net.put("obs_net", &mut t);
        let mut meta = extra.clone();
        meta.insert("format".into(), FORMAT.into());
        meta.insert("format_version".into(), "1".into());
        meta.insert("config".into(), serde_json::to_string(&self.cfg).expect("json"));
        meta.insert("obs_dim".into(), self.obs_dim.to_string());
        meta.insert("act_dim".into(), self.act_dim.to_string());
        safetensors::save(path, &t, &meta)
    }

    /// Reads a model written by [`BackwardModel::save`].
    pub fn load(path: &Path) -> Result<(Self, BTreeMap<String, String>)> {
        let (t, meta) = safetensors::load(path)?;
        let bad = |m: String| Error::Invalid(format!("{}: {m}", path.display()));
        if meta.get("format").map(String::as_str) != Some(FORMAT)
            || meta.get("format_version").map(String::as_str) != Some("1")
        {
            return Err(bad(format!("not a {FORMAT} checkpoint of format version 1")));
        }
        let cfg: BmilModelConfig = serde_json::from_str(&meta["config"]).map_err(|e| bad(format!("config: {e}")))?;
        let dim =
            |k: &str| meta.get(k).and_then(|v| v.parse::<usize>().ok()).ok_or_else(|| bad(format!("metadata {k}")));
        let mut m = BackwardModel::new(cfg, dim("obs_dim")?, dim("act_dim")?, 0);
        m.act_net.take("act_net", &t).map_err(bad)?;
        m.obs_net.take("obs_net", &t).map_err(bad)?;
        Ok((m, meta))
    }
}

/// A backward model with its two Adam optimisers: what BMIL's trainer carries from one
/// `update_converge` to the next (`bmil/src/trainer/bc.py:45-52` refits the same model, with
/// the same `optim`, before every epoch; CDG ca2fe0b).
pub struct Converging {
    /// The nets.
    pub model: BackwardModel,
    adam_a: Adam,
    adam_o: Adam,
}

impl Converging {
    /// Fresh nets (seeded as [`BackwardModel::new`]) and fresh optimisers.
    pub fn new(cfg: BmilModelConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Self {
        let model = BackwardModel::new(cfg, obs_dim, act_dim, seed);
        let adam_a = Adam::new(model.cfg.lr, &model.act_net.sizes());
        let adam_o = Adam::new(model.cfg.lr, &model.obs_net.sizes());
        Converging { model, adam_a, adam_o }
    }

    /// One `update_converge` (`bmil/src/dynamics/backward.py:255-466`): a fresh shuffled split
    /// of every row of `data` (holdout `holdout_ratio`, the stream (seed, "bmil-fit", `call`)),
    /// the best holdout score reset to 1e4, then epochs from the current weights and optimiser
    /// moments until more than `patience` epochs bring no `min_improvement` relative gain (or
    /// `max_epochs`). Call 0 on fresh nets is the `fit-bmil-backward` stage. With `ckpt` (the
    /// stage's) the state is saved at most every `every_s` seconds after an epoch and a rerun
    /// continues from it to the same model.
    pub fn update_converge(
        &mut self,
        data: &crate::data::Transitions,
        seed: u64,
        call: u64,
        ckpt: Option<&super::Checkpointing>,
        mut on_epoch: impl FnMut(&BmilEpoch),
    ) -> Result<BmilFit> {
        let (obs_dim, act_dim, n) = (data.obs_dim, data.act_dim, data.len());
        if n < 2 {
            return Err(Error::Invalid(format!("bmil backward model: {n} rows, need at least 2")));
        }
        if (obs_dim, act_dim) != (self.model.obs_dim, self.model.act_dim) {
            return Err(Error::Invalid(format!(
                "bmil backward model: fitted for obs/act widths {}/{}, the data has {obs_dim}/{act_dim}",
                self.model.obs_dim, self.model.act_dim
            )));
        }
        let cfg = self.model.cfg.clone();
        let ai = &data.next_observations;
        let al = &data.actions;
        let oi = crate::nn::concat_cols(&data.next_observations, obs_dim, &data.actions, act_dim);
        let ol: Vec<f32> = data.observations.iter().zip(&data.next_observations).map(|(s, s2)| s - s2).collect();
        let mut rng = Rng::stream(seed, "bmil-fit", call);
        let mut idx: Vec<usize> = (0..n).collect();
        super::ensemble::shuffle(&mut idx, &mut rng);
        let n_train = ((n as f64 * (1.0 - cfg.holdout_ratio)) as usize).clamp(1, n - 1);
        let (train, hold) = idx.split_at(n_train);
        let (train, hold) = (train.to_vec(), hold.to_vec());
        let mut st = FitState {
            next_epoch: 0,
            best: 1e4f64.to_bits(),
            since: 0,
            rng: rng.state(),
            steps: 0,
            train_s: 0.0,
            log: Vec::new(),
        };
        let mut log: Vec<BmilEpoch> = Vec::new();
        if let Some(c) = ckpt.filter(|c| c.file.exists()) {
            st = super::load_state(c.file, |t| self.take("", t))?;
            tracing::info!("fit-bmil-backward: resuming at epoch {} from {}", st.next_epoch, c.file.display());
            log = st.log.iter().map(BmilEpoch::decode).collect();
        }
        rng = Rng::from_state(st.rng);
        let t0 = std::time::Instant::now();
        let mut saved_at = std::time::Instant::now();
        let mut stop_reason = format!("epoch cap {}", cfg.max_epochs);
        let batches = (train.len() / cfg.batch).max(1);
        let pb = crate::progress::bar(cfg.max_epochs as u64, "bmil backward model");
        pb.set_position(st.next_epoch as u64);
        let mut epoch = st.next_epoch;
        while epoch < cfg.max_epochs {
            // A fresh permutation of the split each epoch, so an epoch depends on the stream only.
            let mut order = train.clone();
            super::ensemble::shuffle(&mut order, &mut rng);
            let mut loss = 0.0;
            for b in 0..batches {
                // The last batch takes the remainder (tianshou's `merge_last`).
                let hi = if b + 1 == batches { order.len() } else { (b + 1) * cfg.batch };
                let blk = &order[b * cfg.batch..hi];
                let rows = blk.len();
                let (xa, ya) = (gather_rows(ai, obs_dim, blk), gather_rows(al, act_dim, blk));
                let (xo, yo) = (gather_rows(&oi, obs_dim + act_dim, blk), gather_rows(&ol, obs_dim, blk));
                let m = &self.model;
                let ((ga, la), (go, lo)) =
                    crate::nn::join(|| m.act_net.grad(&xa, &ya, rows), || m.obs_net.grad(&xo, &yo, rows));
                if !(la + lo).is_finite() {
                    return Err(Error::Diverged(format!(
                        "bmil backward model: loss {} at epoch {epoch} of update {call}",
                        la + lo
                    )));
                }
                self.model.act_net.apply(&mut self.adam_a, ga, cfg.weight_decay);
                self.model.obs_net.apply(&mut self.adam_o, go, cfg.weight_decay);
                loss += la + lo;
                st.steps += 1;
            }
            let (ha, ho) = if cfg.holdout_last_batch {
                // BMIL's score: the last batch of the holdout, reshuffled every epoch.
                let mut h = hold.clone();
                super::ensemble::shuffle(&mut h, &mut rng);
                self.model.holdout(ai, al, &oi, &ol, &h[last_batch(h.len(), cfg.batch)..])
            } else {
                self.model.holdout(ai, al, &oi, &ol, &hold)
            };
            let e = BmilEpoch { epoch, train_loss: loss / batches as f64, holdout_act_mse: ha, holdout_obs_mse: ho };
            on_epoch(&e);
            log.push(e);
            pb.inc(1);
            let best = f64::from_bits(st.best);
            if (best - (ha + ho)) / best > cfg.min_improvement {
                st.best = (ha + ho).to_bits();
                st.since = 0;
            } else {
                st.since += 1;
            }
            epoch += 1;
            if st.since > cfg.patience {
                stop_reason = format!("no {}% holdout gain for {} epochs", cfg.min_improvement * 100.0, st.since);
                break;
            }
            if let Some(c) = ckpt.filter(|c| saved_at.elapsed().as_secs_f64() >= c.every_s && epoch < cfg.max_epochs) {
                let mut t = BTreeMap::new();
                self.put("", &mut t);
                let s = FitState {
                    next_epoch: epoch,
                    rng: rng.state(),
                    train_s: st.train_s + t0.elapsed().as_secs_f64(),
                    log: log.iter().map(BmilEpoch::encode).collect(),
                    ..st
                };
                super::save_state(c.file, &t, &s)?;
                saved_at = std::time::Instant::now();
            }
        }
        pb.finish_and_clear();
        let train_s = st.train_s + t0.elapsed().as_secs_f64();
        Ok(BmilFit {
            train_rows: train.len(),
            holdout_rows: hold.len(),
            epochs: log.len(),
            stop_reason,
            steps_per_s: st.steps as f64 / train_s.max(1e-9),
            log,
        })
    }

    /// Nets and optimiser moments under `prefix` (a resumable state).
    pub fn put(&self, prefix: &str, t: &mut BTreeMap<String, F32Tensor>) {
        self.model.act_net.put(&format!("{prefix}act_net"), t);
        self.model.obs_net.put(&format!("{prefix}obs_net"), t);
        self.adam_a.put(&format!("{prefix}adam_act"), t);
        self.adam_o.put(&format!("{prefix}adam_obs"), t);
    }

    /// Restores what [`Converging::put`] wrote.
    pub fn take(&mut self, prefix: &str, t: &BTreeMap<String, F32Tensor>) -> std::result::Result<(), String> {
        self.model.act_net.take(&format!("{prefix}act_net"), t)?;
        self.model.obs_net.take(&format!("{prefix}obs_net"), t)?;
        self.adam_a.take(&format!("{prefix}adam_act"), t)?;
        self.adam_o.take(&format!("{prefix}adam_obs"), t)
    }
}

/// Start of the last batch when `len` rows are split into batches of `size` with tianshou's
/// `Batch.split(size, merge_last=True)`: a remainder joins the batch before it.
#[doc(hidden)]
pub fn last_batch(len: usize, size: usize) -> usize {
    let size = size.max(1);
    if len <= size {
        return 0;
    }
    if len.is_multiple_of(size) { len - size } else { (len / size - 1) * size }
}
