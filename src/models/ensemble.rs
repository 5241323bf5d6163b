//! The probabilistic ensemble dynamics model of MOPO/ROMI (DESIGN.md §8; research/anchors.md
//! §1.3): 7 members, 5 elites, swish hidden layers, separate mean and log-variance heads,
//! learnable log-variance bounds shared by the members (max init +0.5, min init −10, soft
//! clamp by softplus, loss + 0.01·Σmax − 0.01·Σmin), per-layer L2 weight decay, bootstrap
//! resampling per member, standardised inputs, holdout early stopping and elites by holdout MSE.
//!
//! CARI (CDG `cari/mopo/mopo/models/constructor.py`): 3 hidden layers give `h`, a linear
//! 200→200 context branch `c = W·h + b` (weight decay 1e-4, no activation), and both heads read
//! `concat(h, c)`.
//!
//! CABI under CDG (`Recipe::Offlinerl`): OfflineRL's `EnsembleTransition` and CABI's
//! `train_transition`, whose recipe differs from MOPO's in most places (see [`Recipe`]).
//!
//! Members are trained in parallel (rayon), each with single-threaded GEMMs, so results do not
//! depend on the thread count.

use super::{Checkpointing, gather_rows};
use crate::error::{Error, Result};
use crate::nn::dense::{Dense, DenseGrad};
use crate::nn::safetensors::{self, F32Tensor};
use crate::nn::{Activation, Adam, sigmoid, softplus};
use crate::rng::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

#[cfg(feature = "gpu")]
#[path = "ensemble_gpu.rs"]
mod gpu;

/// Checkpoint format version.
pub const FORMAT_VERSION: u32 = 1;

/// The context head of the reverse model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Context {
    /// No context head (ROMI / forward models).
    None,
    /// CARI's per-sample linear context branch on the last hidden layer.
    Linear,
    /// A CaDM-style context encoder (Lee et al. 2020): a linear map of the sample's preceding
    /// transitions in its episode (`fit::history`, appended to the input), read by the heads
    /// beside the trunk's features; the trunk itself sees only [s′, a].
    History,
}

/// Whose training recipe the ensemble follows. The network (swish trunk, mean and bounded
/// log-spread heads, elites by holdout MSE) is the same; what is learnt and how differs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Recipe {
    /// MOPO's TensorFlow model (ROMI, CARI): see the module doc.
    #[default]
    Mopo,
    /// OfflineRL's `EnsembleTransition` as CDG's CABI trains it (YanasGH/CDG at ca2fe0b,
    /// `cabi/offlinerl/utils/net/model/ensemble.py` and `cabi/offlinerl/algo/modelbase/cabi.py`):
    /// - raw inputs, no standardisation (`cabi.py:372-408` feed `obs`/`act` as they are);
    /// - weights N(0, 1/(2√in)) cut at ±2 absolute (`ensemble.py:15`, `trunc_normal_`'s default
    ///   bounds are values, not standard deviations), zero biases;
    /// - the heads model a log-*std* soft-clamped to learnt bounds initialised at [−5, 1]
    ///   (`ensemble.py:65-66, :73`, `soft_clamp` in `offlinerl/utils/function.py`);
    /// - loss: the Gaussian NLL averaged over members, rows and outputs, + 0.01·mean(max) −
    ///   0.01·mean(min) (`cabi.py:372-382`);
    /// - Adam with coupled weight decay 7.5e-5 on every parameter, the bounds and biases too
    ///   (`cabi.py:88, :91`), its rate × 0.99 after every epoch but the last (`:116, :119`,
    ///   `:195`, `:227`);
    /// - a fresh bootstrap per member every epoch, batches in its order (`:168-172`);
    /// - holdout min(⌊0.2·n⌋ + 1, 1000) rows (`:150`), scored by the MSE of the mean;
    /// - a member's weights kept whenever its holdout MSE falls at all (`:176-183`, best starting
    ///   at +∞); without `fixed_epochs`, stop after 5 epochs in which none fell (`with_cnt`,
    ///   `:188-190`).
    Offlinerl,
}

impl Recipe {
    /// The default: left out of keys and saved configs.
    pub fn is_mopo(&self) -> bool {
        *self == Recipe::Mopo
    }
}

/// OfflineRL's coupled Adam weight decay (CDG `cabi/offlinerl/algo/modelbase/cabi.py:88, :91`).
pub const OFFLINERL_WEIGHT_DECAY: f32 = 7.5e-5;
/// OfflineRL's per-epoch learning-rate factor (`ExponentialLR(gamma=0.99)`, `cabi.py:116, :119`).
pub const OFFLINERL_LR_DECAY: f64 = 0.99;

/// Hyperparameters (defaults: ROMI/MOPO, research/anchors.md §1.3 and §2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnsembleConfig {
    /// Ensemble size.
    pub members: usize,
    /// Members used for prediction (lowest holdout MSE).
    pub elites: usize,
    /// Hidden widths (ROMI: 4×200; CARI: 3×200 before the context branch).
    pub hidden: Vec<usize>,
    /// L2 weight decay per hidden layer (MOPO: 2.5e-5, 5e-5, 7.5e-5, 7.5e-5).
    pub hidden_decay: Vec<f32>,
    /// L2 weight decay of the heads and the context branch.
    pub head_decay: f32,
    /// Context head.
    pub context: Context,
    /// Context width (CARI: 200).
    pub context_dim: usize,
    /// Trailing input columns that are the history window (history context only; 0 otherwise).
    #[serde(default)]
    pub history_width: usize,
    /// Adam learning rate.
    pub lr: f32,
    /// Batch size.
    pub batch: usize,
    /// Holdout fraction.
    pub holdout_ratio: f64,
    /// Holdout cap.
    pub max_holdout: usize,
    /// Stop after this many epochs without a >1% holdout gain in any member.
    pub patience: usize,
    /// Relative gain that counts as improvement.
    pub min_improvement: f64,
    /// Hard cap on epochs (profiles set it).
    pub max_epochs: usize,
    /// The training recipe (MOPO's unless set; absent from saved configs then, so the keys and
    /// files of every MOPO fit stay as they were).
    #[serde(default, skip_serializing_if = "Recipe::is_mopo")]
    pub recipe: Recipe,
    /// Train exactly `max_epochs` epochs, no early stopping (OfflineRL's `with_cnt = False`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub fixed_epochs: bool,
}

impl Default for EnsembleConfig {
    fn default() -> Self {
        EnsembleConfig {
            members: 7,
            elites: 5,
            hidden: vec![200; 4],
            hidden_decay: vec![2.5e-5, 5e-5, 7.5e-5, 7.5e-5],
            head_decay: 1e-4,
            context: Context::None,
            context_dim: 200,
            history_width: 0,
            lr: 1e-3,
            batch: 256,
            holdout_ratio: 0.2,
            max_holdout: 1000,
            patience: 5,
            min_improvement: 0.01,
            max_epochs: 1000,
            recipe: Recipe::Mopo,
            fixed_epochs: false,
        }
    }
}

impl EnsembleConfig {
    /// CARI's network: 3×200 hidden layers plus the linear context branch.
    pub fn cari() -> Self {
        EnsembleConfig {
            hidden: vec![200; 3],
            hidden_decay: vec![2.5e-5, 5e-5, 7.5e-5],
            context: Context::Linear,
            ..Default::default()
        }
    }
    fn check(&self) -> Result<()> {
        if self.hidden.is_empty() || self.hidden.len() != self.hidden_decay.len() {
            return Err(Error::Invalid(format!(
                "ensemble: `hidden` ({} layers) and `hidden_decay` ({} values) must be non-empty and equally long",
                self.hidden.len(),
                self.hidden_decay.len()
            )));
        }
        if self.elites == 0 || self.elites > self.members {
            return Err(Error::Invalid(format!("ensemble: elites ({}) must be in 1..={}", self.elites, self.members)));
        }
        if self.recipe == Recipe::Offlinerl && self.context != Context::None {
            return Err(Error::Invalid(
                "ensemble: the offlinerl recipe (OfflineRL's EnsembleTransition) has no context head; context must be none"
                    .into(),
            ));
        }
        Ok(())
    }
}

/// Input standardisation fitted on the training split (saved with the model).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scaler {
    /// Per-input mean.
    pub mean: Vec<f32>,
    /// Per-input std (1 where the std is ~0).
    pub std: Vec<f32>,
}

impl Scaler {
    /// Fits on `rows` rows of width `d`.
    pub fn fit(x: &[f32], d: usize) -> Self {
        let n = (x.len() / d).max(1) as f64;
        let mut mean = vec![0f64; d];
        for r in x.chunks_exact(d) {
            for (m, v) in mean.iter_mut().zip(r) {
                *m += *v as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0f64; d];
        for r in x.chunks_exact(d) {
            for ((s, v), m) in var.iter_mut().zip(r).zip(&mean) {
                *s += (*v as f64 - m).powi(2);
            }
        }
        let std = var.iter().map(|s| (s / n).sqrt()).map(|s| if s < 1e-12 { 1.0 } else { s as f32 }).collect();
        Scaler { mean: mean.into_iter().map(|m| m as f32).collect(), std }
    }
    /// No standardisation: what a fresh ensemble has, and what OfflineRL's recipe keeps.
    pub fn identity(d: usize) -> Self {
        Scaler { mean: vec![0.0; d], std: vec![1.0; d] }
    }
    /// Standardises rows.
    pub fn transform(&self, x: &[f32]) -> Vec<f32> {
        let d = self.mean.len();
        let mut out = x.to_vec();
        for r in out.chunks_exact_mut(d) {
            for ((v, m), s) in r.iter_mut().zip(&self.mean).zip(&self.std) {
                *v = (*v - m) / s;
            }
        }
        out
    }
}

/// One member's network.
#[derive(Debug, Clone, PartialEq)]
pub struct Member {
    /// Hidden layers (swish).
    pub hidden: Vec<Dense>,
    /// CARI context branch (linear).
    pub context: Option<Dense>,
    /// Mean head.
    pub mean: Dense,
    /// Raw log-variance head.
    pub logvar: Dense,
}

/// Gradients of one member.
#[derive(Debug, Clone)]
#[doc(hidden)]
pub struct MemberGrad {
    pub hidden: Vec<DenseGrad>,
    pub context: Option<DenseGrad>,
    pub mean: DenseGrad,
    pub logvar: DenseGrad,
    pub dmax: Vec<f32>,
    pub dmin: Vec<f32>,
    pub loss: f64,
}

/// Forward activations kept for the backward pass.
struct Cache {
    xs: Vec<Vec<f32>>,
    zs: Vec<Vec<f32>>,
    h: Vec<f32>,
    ctx_z: Option<Vec<f32>>,
    feat: Vec<f32>,
    mu: Vec<f32>,
    raw: Vec<f32>,
    win: Option<Vec<f32>>,
}

impl Member {
    fn new(inp: usize, out: usize, cfg: &EnsembleConfig, rng: &mut Rng) -> Self {
        let init = |i: usize, o: usize, act: Activation, rng: &mut Rng| match cfg.recipe {
            Recipe::Mopo => Dense::truncated_normal(i, o, act, rng),
            Recipe::Offlinerl => Dense::torch_trunc_normal(i, o, act, rng),
        };
        let mut hidden = Vec::new();
        let mut w = inp - cfg.history_width;
        for &h in &cfg.hidden {
            hidden.push(init(w, h, Activation::Swish, rng));
            w = h;
        }
        let context = match cfg.context {
            Context::Linear => Some(init(w, cfg.context_dim, Activation::Linear, rng)),
            Context::History => Some(init(cfg.history_width, cfg.context_dim, Activation::Linear, rng)),
            Context::None => None,
        };
        let feat = w + context.as_ref().map_or(0, |c| c.out);
        Member {
            hidden,
            context,
            mean: init(feat, out, Activation::Linear, rng),
            logvar: init(feat, out, Activation::Linear, rng),
        }
    }

    #[doc(hidden)]
    pub fn layers(&self) -> Vec<&Dense> {
        let mut v: Vec<&Dense> = self.hidden.iter().collect();
        v.extend(self.context.iter());
        v.push(&self.mean);
        v.push(&self.logvar);
        v
    }

    #[doc(hidden)]
    pub fn layers_mut(&mut self) -> Vec<&mut Dense> {
        let mut v: Vec<&mut Dense> = self.hidden.iter_mut().collect();
        v.extend(self.context.iter_mut());
        v.push(&mut self.mean);
        v.push(&mut self.logvar);
        v
    }

    fn forward(&self, x: &[f32], rows: usize) -> Cache {
        let mut xs = Vec::with_capacity(self.hidden.len());
        let mut zs = Vec::with_capacity(self.hidden.len());
        // History context: the trailing columns are the window, read by the context layer only.
        let trunk_in = self.hidden[0].inp;
        let total = x.len() / rows.max(1);
        let (mut cur, win) = if total > trunk_in {
            let hw = total - trunk_in;
            let mut main = Vec::with_capacity(rows * trunk_in);
            let mut win = Vec::with_capacity(rows * hw);
            for r in 0..rows {
                main.extend_from_slice(&x[r * total..r * total + trunk_in]);
                win.extend_from_slice(&x[r * total + trunk_in..(r + 1) * total]);
            }
            (main, Some(win))
        } else {
            (x.to_vec(), None)
        };
        for l in &self.hidden {
            let (z, h) = l.forward(&cur, rows);
            xs.push(cur);
            zs.push(z);
            cur = h;
        }
        let h = cur;
        let (ctx_z, feat) = match &self.context {
            Some(c) => {
                let z = c.infer(win.as_deref().unwrap_or(&h), rows);
                let (hw, cw) = (h.len() / rows.max(1), c.out);
                let mut f = Vec::with_capacity(rows * (hw + cw));
                for r in 0..rows {
                    f.extend_from_slice(&h[r * hw..(r + 1) * hw]);
                    f.extend_from_slice(&z[r * cw..(r + 1) * cw]);
                }
                (Some(z), f)
            }
            None => (None, h.clone()),
        };
        let mu = self.mean.infer(&feat, rows);
        let raw = self.logvar.infer(&feat, rows);
        Cache { xs, zs, h, ctx_z, feat, mu, raw, win }
    }
}

/// `Σ ½·wd·w²` in f64 over eight lanes. The term only enters the logged training loss (the
/// gradient `wd·w` is added apart), and one serial f64 sum over a 400×400 layer was ~9% of a
/// fit step: a chain of dependent adds that cannot vectorise.
fn decay_term(w: &[f32], wd: f32) -> f64 {
    let mut acc = [0.0f64; 8];
    let chunks = w.chunks_exact(8);
    let tail: f64 = chunks.remainder().iter().map(|w| 0.5 * (wd * w * w) as f64).sum();
    for c in chunks {
        for (a, w) in acc.iter_mut().zip(c) {
            *a += 0.5 * (wd * w * w) as f64;
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// Soft-bounded log-variance: `max − softplus(max − raw)`, then `min + softplus(· − min)`.
#[inline]
fn bound(raw: f32, max: f32, min: f32) -> f32 {
    let t = max - softplus(max - raw);
    min + softplus(t - min)
}

/// The ensemble with its scaler, shared log-variance bounds and elites.
#[derive(Debug, Clone, PartialEq)]
pub struct Ensemble {
    /// Hyperparameters.
    pub cfg: EnsembleConfig,
    /// Input width.
    pub inp: usize,
    /// Output width (1 + obs_dim: reward first).
    pub out: usize,
    /// Members.
    pub members: Vec<Member>,
    /// Learnable upper bound of the log-variance, per output (of the log-std under
    /// [`Recipe::Offlinerl`]).
    pub max_logvar: Vec<f32>,
    /// Learnable lower bound, per output.
    pub min_logvar: Vec<f32>,
    /// Input scaler.
    pub scaler: Scaler,
    /// Indices of the elite members, best first.
    pub elites: Vec<usize>,
    /// Holdout MSE per member after training.
    pub holdout_mse: Vec<f64>,
}

/// The non-tensor part of a saved training state. Floats are kept as their bits: the early
/// stopping compares them, so they must come back exact.
#[derive(Debug, Serialize, Deserialize)]
struct ResumeState {
    next_epoch: usize,
    since: usize,
    steps: u64,
    train_s: f64,
    best: Vec<u64>,
    log: Vec<EpochBits>,
}

/// An [`EpochLog`] with exact floats.
#[derive(Debug, Serialize, Deserialize)]
struct EpochBits(usize, u64, Vec<u64>);

impl EpochBits {
    fn encode(e: &EpochLog) -> Self {
        EpochBits(e.epoch, e.train_loss.to_bits(), e.holdout_mse.iter().map(|x| x.to_bits()).collect())
    }
    fn decode(&self) -> EpochLog {
        EpochLog {
            epoch: self.0,
            train_loss: f64::from_bits(self.1),
            holdout_mse: self.2.iter().map(|x| f64::from_bits(*x)).collect(),
        }
    }
}

/// Per-epoch record for the manifest.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpochLog {
    /// Epoch (0-based).
    pub epoch: usize,
    /// Mean training loss over the epoch (summed over members, as MOPO).
    pub train_loss: f64,
    /// Holdout MSE per member.
    pub holdout_mse: Vec<f64>,
}

/// What training did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainReport {
    /// Rows used for training / holdout.
    pub train_rows: usize,
    /// Holdout rows.
    pub holdout_rows: usize,
    /// Epochs run.
    pub epochs: usize,
    /// Why training stopped.
    pub stop_reason: String,
    /// Every epoch.
    pub log: Vec<EpochLog>,
    /// Final holdout MSE per member (best weights restored).
    pub holdout_mse: Vec<f64>,
    /// Elite indices.
    pub elites: Vec<usize>,
    /// Mean holdout MSE of the elites.
    pub elite_holdout_mse: f64,
    /// Variance of the holdout targets (mean over dims): the MSE of predicting the mean.
    pub holdout_target_variance: f64,
    /// Gradient steps per second (ensemble steps).
    pub steps_per_s: f64,
}

impl Ensemble {
    /// A fresh ensemble with seeded weights.
    pub fn new(cfg: EnsembleConfig, inp: usize, out: usize, seed: u64) -> Result<Self> {
        cfg.check()?;
        let members = (0..cfg.members)
            .map(|m| Member::new(inp, out, &cfg, &mut Rng::stream(seed, "ensemble-init", m as u64)))
            .collect();
        // MOPO's log-variance bounds start at [−10, 0.5]; OfflineRL's log-std ones at [−5, 1].
        let (max0, min0) = match cfg.recipe {
            Recipe::Mopo => (0.5, -10.0),
            Recipe::Offlinerl => (1.0, -5.0),
        };
        Ok(Ensemble {
            inp,
            out,
            members,
            max_logvar: vec![max0; out],
            min_logvar: vec![min0; out],
            scaler: Scaler::identity(inp),
            elites: (0..cfg.elites).collect(),
            holdout_mse: vec![],
            cfg,
        })
    }

    /// Mean and bounded log-variance of member `m` for raw (unscaled) inputs.
    pub fn predict_member(&self, m: usize, x: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let rows = x.len() / self.inp;
        let xs = self.scaler.transform(x);
        let c = self.members[m].forward(&xs, rows);
        // A bounded log-std is half the log-variance.
        let k = match self.cfg.recipe {
            Recipe::Mopo => 1.0,
            Recipe::Offlinerl => 2.0,
        };
        let lv = c
            .raw
            .iter()
            .enumerate()
            .map(|(i, r)| k * bound(*r, self.max_logvar[i % self.out], self.min_logvar[i % self.out]))
            .collect();
        (c.mu, lv)
    }

    /// One member's loss and gradients on a standardised batch: MOPO's `mean(e²·e^{−lv} + lv)`
    /// + its per-layer L2 terms, or under [`Recipe::Offlinerl`] its share of the NLL averaged
    /// over members, `Σ(½e²·e^{−2ls} + ls + ½ln 2π) / (members·rows·outputs)`, + ½·7.5e-5·‖θ‖²
    /// over every weight and bias (Adam's coupled decay, as a loss term so its gradient is the
    /// same `wd·θ`). The bounds' penalties and decay are the trainer's.
    #[doc(hidden)]
    pub fn member_grad(&self, m: usize, x: &[f32], y: &[f32], rows: usize) -> MemberGrad {
        let mem = &self.members[m];
        let c = mem.forward(x, rows);
        let d = self.out;
        let offl = self.cfg.recipe == Recipe::Offlinerl;
        let scale = if offl { 1.0 / (rows * d * self.cfg.members) as f32 } else { 1.0 / (rows * d) as f32 };
        let half_ln_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
        let mut dmu = vec![0.0; rows * d];
        let mut draw = vec![0.0; rows * d];
        let mut dmax = vec![0.0; d];
        let mut dmin = vec![0.0; d];
        let mut loss = 0.0f64;
        for i in 0..rows * d {
            let k = i % d;
            let (mx, mn) = (self.max_logvar[k], self.min_logvar[k]);
            let raw = c.raw[i];
            let u = mx - raw;
            let t = mx - softplus(u);
            let lv = mn + softplus(t - mn);
            let e = c.mu[i] - y[i];
            let dlv = if offl {
                // lv is the log-std here.
                let inv = (-2.0 * lv).exp();
                loss += ((0.5 * e * e * inv + lv + half_ln_2pi) * scale) as f64;
                dmu[i] = e * inv * scale;
                (1.0 - e * e * inv) * scale
            } else {
                let inv = (-lv).exp();
                loss += ((e * e * inv + lv) * scale) as f64;
                dmu[i] = 2.0 * e * inv * scale;
                (1.0 - e * e * inv) * scale
            };
            let s_tm = sigmoid(t - mn);
            let s_u = sigmoid(u);
            let dt = dlv * s_tm;
            dmin[k] += dlv * (1.0 - s_tm);
            draw[i] = dt * s_u;
            dmax[k] += dt * (1.0 - s_u);
        }
        let mut g_mean = mem.mean.zero_grad();
        let mut g_lv = mem.logvar.zero_grad();
        let df1 = mem.mean.backward(&c.feat, &[], &dmu, rows, &mut g_mean, true);
        let df2 = mem.logvar.backward(&c.feat, &[], &draw, rows, &mut g_lv, true);
        let dfeat: Vec<f32> = df1.iter().zip(&df2).map(|(a, b)| a + b).collect();
        let hw = c.h.len() / rows.max(1);
        let (mut dh, g_ctx) = match (&mem.context, &c.ctx_z) {
            (Some(ctx), Some(_)) => {
                let fw = hw + ctx.out;
                let mut dh = Vec::with_capacity(rows * hw);
                let mut dc = Vec::with_capacity(rows * ctx.out);
                for r in 0..rows {
                    dh.extend_from_slice(&dfeat[r * fw..r * fw + hw]);
                    dc.extend_from_slice(&dfeat[r * fw + hw..(r + 1) * fw]);
                }
                let mut g = ctx.zero_grad();
                match &c.win {
                    // The history encoder reads the input window: nothing flows into the trunk.
                    Some(w) => {
                        ctx.backward(w, &[], &dc, rows, &mut g, false);
                    }
                    None => {
                        let dh2 = ctx.backward(&c.h, &[], &dc, rows, &mut g, true);
                        dh.iter_mut().zip(&dh2).for_each(|(a, b)| *a += b);
                    }
                }
                (dh, Some(g))
            }
            _ => (dfeat, None),
        };
        let mut g_hidden: Vec<DenseGrad> = mem.hidden.iter().map(|l| l.zero_grad()).collect();
        for l in (0..mem.hidden.len()).rev() {
            dh = mem.hidden[l].backward(&c.xs[l], &c.zs[l], &dh, rows, &mut g_hidden[l], l > 0);
        }
        // Each layer's gradient with its weights and (weight, bias) decay, in the order the loss
        // adds them: MOPO's L2 on weights (wd · ½‖W‖², per hidden layer, then the heads and the
        // context branch), OfflineRL's coupled decay on every weight and bias.
        let mut g_ctx = g_ctx;
        let ctx = g_ctx.as_mut().zip(mem.context.as_ref());
        let mut decayed: Vec<(&mut DenseGrad, &Dense, f32, f32)> = Vec::new();
        if offl {
            let wd = OFFLINERL_WEIGHT_DECAY;
            decayed.extend(g_hidden.iter_mut().zip(&mem.hidden).map(|(g, l)| (g, l, wd, wd)));
            decayed.extend(ctx.map(|(g, l)| (g, l, wd, wd)));
            decayed.push((&mut g_mean, &mem.mean, wd, wd));
            decayed.push((&mut g_lv, &mem.logvar, wd, wd));
        } else {
            let hd = self.cfg.head_decay;
            let hidden = g_hidden.iter_mut().zip(&mem.hidden).zip(&self.cfg.hidden_decay);
            decayed.extend(hidden.map(|((g, l), wd)| (g, l, *wd, 0.0)));
            decayed.push((&mut g_mean, &mem.mean, hd, 0.0));
            decayed.push((&mut g_lv, &mem.logvar, hd, 0.0));
            decayed.extend(ctx.map(|(g, l)| (g, l, hd, 0.0)));
        }
        let mut decay = 0.0f64;
        for (g, l, wd_w, wd_b) in decayed {
            g.w.iter_mut().zip(&l.w).for_each(|(gw, w)| *gw += wd_w * w);
            let mut d = decay_term(&l.w, wd_w);
            if wd_b != 0.0 {
                g.b.iter_mut().zip(&l.b).for_each(|(gb, b)| *gb += wd_b * b);
                d += decay_term(&l.b, wd_b);
            }
            decay += d;
        }
        MemberGrad { hidden: g_hidden, context: g_ctx, mean: g_mean, logvar: g_lv, dmax, dmin, loss: loss + decay }
    }

    /// Holdout MSE of member `m` (mean over rows and outputs) on standardised inputs.
    fn mse(&self, m: usize, x: &[f32], y: &[f32]) -> f64 {
        let rows = x.len() / self.inp;
        let mut s = 0.0f64;
        const CHUNK: usize = 1024;
        for a in (0..rows).step_by(CHUNK) {
            let b = (a + CHUNK).min(rows);
            let c = self.members[m].forward(&x[a * self.inp..b * self.inp], b - a);
            for (mu, t) in c.mu.iter().zip(&y[a * self.out..b * self.out]) {
                s += ((mu - t) * (mu - t)) as f64;
            }
        }
        s / (rows * self.out).max(1) as f64
    }

    /// Trains on `x` (`[n, inp]`, raw) → `y` (`[n, out]`). Deterministic for a seed. With
    /// `ckpt` the state is saved between epochs; the shuffles are drawn per epoch from their own
    /// streams, so a resumed fit needs no random state restored.
    pub fn train(
        &mut self,
        x: &[f32],
        y: &[f32],
        seed: u64,
        ckpt: Option<&Checkpointing>,
        on_epoch: impl FnMut(&EpochLog),
    ) -> Result<TrainReport> {
        self.train_on(None, x, y, seed, ckpt, on_epoch)
    }

    /// [`Ensemble::train`] with its gradient steps on `device` when given: the same split,
    /// bootstrap and batches, drawn on the host; every member's step and the bounds' update in
    /// one submission. The host reads the members back after each epoch (holdout MSE, early
    /// stopping, elites and the log stay as on the CPU) and the optimisers at a checkpoint, so a
    /// resumed fit ends with the uninterrupted one's bytes on one device.
    pub fn train_on(
        &mut self,
        device: Option<super::FitDevice>,
        x: &[f32],
        y: &[f32],
        seed: u64,
        ckpt: Option<&Checkpointing>,
        mut on_epoch: impl FnMut(&EpochLog),
    ) -> Result<TrainReport> {
        let n = x.len() / self.inp;
        if n < 2 || y.len() != n * self.out {
            return Err(Error::Invalid(format!(
                "ensemble: need ≥ 2 rows with matching targets, got {n} inputs and {} targets",
                y.len() / self.out.max(1)
            )));
        }
        let offl = self.cfg.recipe == Recipe::Offlinerl;
        if offl && device.is_some() {
            return Err(Error::Invalid(
                "ensemble: the offlinerl recipe (CDG's CABI model) fits on the CPU only; run its fit-model stage without `--device gpu`"
                    .into(),
            ));
        }
        let (inp, out) = (self.inp, self.out);
        let mut rng = Rng::stream(seed, "ensemble-split", 0);
        let mut perm: Vec<usize> = (0..n).collect();
        shuffle(&mut perm, &mut rng);
        // OfflineRL: `min(int(n * 0.2) + 1, 1000)` (CDG cabi/offlinerl/algo/modelbase/cabi.py:150).
        let n_hold =
            ((n as f64 * self.cfg.holdout_ratio) as usize + usize::from(offl)).min(self.cfg.max_holdout).min(n - 1);
        let (hold_idx, train_idx) = perm.split_at(n_hold);
        let xtr_raw = gather_rows(x, inp, train_idx);
        self.scaler = if offl { Scaler::identity(inp) } else { Scaler::fit(&xtr_raw, inp) };
        let xtr = self.scaler.transform(&xtr_raw);
        let ytr = gather_rows(y, out, train_idx);
        let xho = self.scaler.transform(&gather_rows(x, inp, hold_idx));
        let yho = gather_rows(y, out, hold_idx);
        let ntr = train_idx.len();
        let target_var = variance(&yho, out);
        // Bootstrap: each member resamples the training split with replacement, once (MOPO) or
        // every epoch (OfflineRL, drawn in the epoch loop).
        let boot: Vec<Vec<usize>> = (0..if offl { 0 } else { self.cfg.members })
            .map(|m| {
                let mut r = Rng::stream(seed, "ensemble-bootstrap", m as u64);
                (0..ntr).map(|_| r.below(ntr as u64) as usize).collect()
            })
            .collect();
        let sizes: Vec<usize> = self.members[0].layers().iter().flat_map(|l| [l.w.len(), l.b.len()]).collect();
        let mut adams: Vec<Adam> = (0..self.cfg.members).map(|_| Adam::new(self.cfg.lr, &sizes)).collect();
        let mut bound_adam = Adam::new(self.cfg.lr, &[out, out]);
        let mut best: Vec<f64> = if offl {
            vec![f64::INFINITY; self.cfg.members]
        } else {
            (0..self.cfg.members).map(|m| self.mse(m, &xho, &yho)).collect()
        };
        let mut snapshot = self.members.clone();
        let mut since = 0usize;
        let mut log = Vec::new();
        let bs = self.cfg.batch;
        let batches = ntr.div_ceil(bs);
        let t0 = std::time::Instant::now();
        let mut steps = 0u64;
        let mut first = 0;
        let mut train_s_before = 0.0;
        if let Some(c) = ckpt.filter(|c| c.file.is_file()) {
            let st = self.load_state(c.file, &mut snapshot, &mut adams, &mut bound_adam)?;
            best = st.best.iter().map(|b| f64::from_bits(*b)).collect();
            log = st.log.iter().map(|l| l.decode()).collect();
            (first, since, steps, train_s_before) = (st.next_epoch, st.since, st.steps, st.train_s);
            tracing::info!("fit-model: resuming at epoch {first} from {}", c.file.display());
        }
        #[cfg(feature = "gpu")]
        let gpu_err = |e: crate::nn::gpu::GpuError| Error::Invalid(format!("dynamics ensemble on the GPU: {e}"));
        #[cfg(feature = "gpu")]
        let mut dev = match device {
            Some(g) => Some(gpu::Trainer::new(g, self, &adams, &bound_adam).map_err(gpu_err)?),
            None => None,
        };
        #[cfg(not(feature = "gpu"))]
        if let Some(d) = device {
            match d {}
        }
        let mut saved_at = std::time::Instant::now();
        let mut stop_reason = if self.cfg.fixed_epochs {
            format!("fixed_epochs: {} epochs run", self.cfg.max_epochs)
        } else {
            format!("max_epochs ({}) reached", self.cfg.max_epochs)
        };
        let pb = crate::progress::bar(self.cfg.max_epochs as u64, "fit-model");
        pb.set_position(first as u64);
        for epoch in first..self.cfg.max_epochs {
            let orders: Vec<Vec<usize>> = if offl {
                (0..self.cfg.members)
                    .map(|m| {
                        let key = (epoch * self.cfg.members + m) as u64;
                        let mut r = Rng::stream(seed, "ensemble-bootstrap-epoch", key);
                        (0..ntr).map(|_| r.below(ntr as u64) as usize).collect()
                    })
                    .collect()
            } else {
                boot.iter()
                    .enumerate()
                    .map(|(m, b)| {
                        let mut o = b.clone();
                        let key = (epoch * self.cfg.members + m) as u64;
                        shuffle(&mut o, &mut Rng::stream(seed, "ensemble-shuffle", key));
                        o
                    })
                    .collect()
            };
            if offl {
                // ExponentialLR(0.99), stepped after every epoch that does not end the fit.
                let lr = (self.cfg.lr as f64 * OFFLINERL_LR_DECAY.powi(epoch as i32)) as f32;
                adams.iter_mut().for_each(|a| a.lr = lr);
                bound_adam.lr = lr;
            }
            let mut epoch_loss = 0.0;
            for bi in 0..batches {
                let (a, b) = (bi * bs, ((bi + 1) * bs).min(ntr));
                #[cfg(feature = "gpu")]
                if let Some(d) = &mut dev {
                    let mb: Vec<(Vec<f32>, Vec<f32>)> = (0..self.cfg.members)
                        .into_par_iter()
                        .map(|m| (gather_rows(&xtr, inp, &orders[m][a..b]), gather_rows(&ytr, out, &orders[m][a..b])))
                        .collect();
                    d.step(&mb).map_err(gpu_err)?;
                    steps += 1;
                    continue;
                }
                let grads: Vec<MemberGrad> = crate::nn::map_balanced(self.cfg.members, |m| {
                    let idx = &orders[m][a..b];
                    let xb = gather_rows(&xtr, inp, idx);
                    let yb = gather_rows(&ytr, out, idx);
                    self.member_grad(m, &xb, &yb, b - a)
                });
                let loss: f64 = grads.iter().map(|g| g.loss).sum();
                if !loss.is_finite() {
                    return Err(Error::Diverged(format!(
                        "dynamics ensemble: loss {loss} at epoch {epoch}, batch {bi}"
                    )));
                }
                epoch_loss += loss;
                // MOPO: + 0.01·Σmax − 0.01·Σmin; OfflineRL: + 0.01·mean(max) − 0.01·mean(min)
                // and the bounds' coupled decay.
                let (mut dmax, mut dmin) = if offl {
                    let (p, wd) = (0.01 / out as f32, OFFLINERL_WEIGHT_DECAY);
                    (
                        self.max_logvar.iter().map(|v| p + wd * v).collect::<Vec<f32>>(),
                        self.min_logvar.iter().map(|v| -p + wd * v).collect::<Vec<f32>>(),
                    )
                } else {
                    (vec![0.01f32; out], vec![-0.01f32; out])
                };
                for g in &grads {
                    dmax.iter_mut().zip(&g.dmax).for_each(|(a, b)| *a += b);
                    dmin.iter_mut().zip(&g.dmin).for_each(|(a, b)| *a += b);
                }
                self.members.par_iter_mut().zip(adams.par_iter_mut()).zip(grads.par_iter()).for_each(
                    |((mem, adam), g)| {
                        let mut gl: Vec<&DenseGrad> = g.hidden.iter().collect();
                        gl.extend(g.context.iter());
                        gl.push(&g.mean);
                        gl.push(&g.logvar);
                        let gs: Vec<&[f32]> = gl.iter().flat_map(|g| [&g.w[..], &g.b[..]]).collect();
                        let mut ps: Vec<&mut [f32]> =
                            mem.layers_mut().into_iter().flat_map(|l| [&mut l.w[..], &mut l.b[..]]).collect();
                        adam.step(&mut ps, &gs);
                    },
                );
                bound_adam.step(&mut [&mut self.max_logvar[..], &mut self.min_logvar[..]], &[&dmax, &dmin]);
                steps += 1;
            }
            #[cfg(feature = "gpu")]
            if let Some(d) = &mut dev {
                epoch_loss = d.take_loss().map_err(gpu_err)?;
                if !epoch_loss.is_finite() {
                    return Err(Error::Diverged(format!("dynamics ensemble: loss {epoch_loss} over epoch {epoch}")));
                }
                d.read_weights(self).map_err(gpu_err)?;
            }
            let mse: Vec<f64> = (0..self.cfg.members).into_par_iter().map(|m| self.mse(m, &xho, &yho)).collect();
            let mut improved = false;
            for m in 0..self.cfg.members {
                let better = if offl {
                    mse[m] < best[m]
                } else {
                    (best[m] - mse[m]) / best[m].max(1e-12) > self.cfg.min_improvement
                };
                if better {
                    best[m] = mse[m];
                    snapshot[m] = self.members[m].clone();
                    improved = true;
                }
            }
            since = if improved { 0 } else { since + 1 };
            let e = EpochLog { epoch, train_loss: epoch_loss / batches as f64, holdout_mse: mse };
            on_epoch(&e);
            log.push(e);
            pb.inc(1);
            // OfflineRL stops at the 5th epoch without a gain (`cnt >= 5`), MOPO after the 6th.
            let patience_out = if offl { since >= self.cfg.patience } else { since > self.cfg.patience };
            if !self.cfg.fixed_epochs && patience_out {
                stop_reason = if offl {
                    format!("no member's holdout MSE fell for {since} epochs")
                } else {
                    format!("no member improved > {}% for {} epochs", self.cfg.min_improvement * 100.0, since)
                };
                break;
            }
            if let Some(c) = ckpt.filter(|c| saved_at.elapsed().as_secs_f64() >= c.every_s) {
                let st = ResumeState {
                    next_epoch: epoch + 1,
                    since,
                    steps,
                    train_s: train_s_before + t0.elapsed().as_secs_f64(),
                    best: best.iter().map(|b| b.to_bits()).collect(),
                    log: log.iter().map(EpochBits::encode).collect(),
                };
                #[cfg(feature = "gpu")]
                if let Some(d) = &dev {
                    d.read_adams(&mut adams, &mut bound_adam).map_err(gpu_err)?;
                }
                self.save_state(c.file, &st, &snapshot, &adams, &bound_adam)?;
                saved_at = std::time::Instant::now();
            }
        }
        pb.finish_and_clear();
        let elapsed = train_s_before + t0.elapsed().as_secs_f64();
        self.members = snapshot;
        self.holdout_mse = (0..self.cfg.members).map(|m| self.mse(m, &xho, &yho)).collect();
        let mut order: Vec<usize> = (0..self.cfg.members).collect();
        order.sort_by(|a, b| self.holdout_mse[*a].total_cmp(&self.holdout_mse[*b]).then(a.cmp(b)));
        self.elites = order[..self.cfg.elites].to_vec();
        let elite_mse = self.elites.iter().map(|e| self.holdout_mse[*e]).sum::<f64>() / self.elites.len() as f64;
        Ok(TrainReport {
            train_rows: ntr,
            holdout_rows: n_hold,
            epochs: log.len(),
            stop_reason,
            log,
            holdout_mse: self.holdout_mse.clone(),
            elites: self.elites.clone(),
            elite_holdout_mse: elite_mse,
            holdout_target_variance: target_var,
            steps_per_s: steps as f64 / elapsed.max(1e-9),
        })
    }

    /// Writes the state between two epochs (current and best weights, log-variance bounds,
    /// every Adam moment, the early-stopping bookkeeping) atomically to `file`.
    fn save_state(
        &self,
        file: &Path,
        st: &ResumeState,
        snapshot: &[Member],
        adams: &[Adam],
        bound_adam: &Adam,
    ) -> Result<()> {
        let mut t = BTreeMap::new();
        for (prefix, members) in [("member", &self.members[..]), ("best", snapshot)] {
            for (m, mem) in members.iter().enumerate() {
                for (k, l) in mem.layers().into_iter().enumerate() {
                    t.insert(format!("{prefix}{m}.l{k}.w"), F32Tensor { shape: vec![l.w.len()], data: l.w.clone() });
                    t.insert(format!("{prefix}{m}.l{k}.b"), F32Tensor { shape: vec![l.b.len()], data: l.b.clone() });
                }
            }
        }
        for (m, a) in adams.iter().enumerate() {
            a.put(&format!("adam{m}"), &mut t);
        }
        bound_adam.put("adam_bounds", &mut t);
        t.insert("max_logvar".into(), F32Tensor { shape: vec![self.out], data: self.max_logvar.clone() });
        t.insert("min_logvar".into(), F32Tensor { shape: vec![self.out], data: self.min_logvar.clone() });
        super::save_state(file, &t, st)
    }

    /// Restores what [`Ensemble::save_state`] wrote into `self` and the training state.
    fn load_state(
        &mut self,
        file: &Path,
        snapshot: &mut [Member],
        adams: &mut [Adam],
        bound_adam: &mut Adam,
    ) -> Result<ResumeState> {
        super::load_state(file, |t| {
            let get = |k: String, len: usize| -> std::result::Result<Vec<f32>, String> {
                let x = t.get(&k).ok_or_else(|| format!("missing tensor {k}"))?;
                if x.data.len() != len {
                    return Err(format!("tensor {k}: {} values, expected {len}", x.data.len()));
                }
                Ok(x.data.clone())
            };
            for (prefix, members) in [("member", &mut self.members[..]), ("best", snapshot)] {
                for (m, mem) in members.iter_mut().enumerate() {
                    for (k, l) in mem.layers_mut().into_iter().enumerate() {
                        l.w = get(format!("{prefix}{m}.l{k}.w"), l.w.len())?;
                        l.b = get(format!("{prefix}{m}.l{k}.b"), l.b.len())?;
                    }
                }
            }
            for (m, a) in adams.iter_mut().enumerate() {
                a.take(&format!("adam{m}"), t)?;
            }
            bound_adam.take("adam_bounds", t)?;
            self.max_logvar = get("max_logvar".into(), self.out)?;
            self.min_logvar = get("min_logvar".into(), self.out)?;
            Ok(())
        })
    }

    /// Saves as safetensors; the JSON header carries config, scaler, elites and the format.
    pub fn save(&self, path: &Path, extra: &BTreeMap<String, String>) -> Result<()> {
        let mut t = BTreeMap::new();
        let put = |t: &mut BTreeMap<String, F32Tensor>, name: String, shape: Vec<usize>, data: &[f32]| {
            t.insert(name, F32Tensor { shape, data: data.to_vec() });
        };
        for (m, mem) in self.members.iter().enumerate() {
            for (k, l) in mem.hidden.iter().enumerate() {
                put(&mut t, format!("member{m}.hidden{k}.weight"), vec![l.inp, l.out], &l.w);
                put(&mut t, format!("member{m}.hidden{k}.bias"), vec![l.out], &l.b);
            }
            if let Some(c) = &mem.context {
                put(&mut t, format!("member{m}.context.weight"), vec![c.inp, c.out], &c.w);
                put(&mut t, format!("member{m}.context.bias"), vec![c.out], &c.b);
            }
            for (name, l) in [("mean", &mem.mean), ("logvar", &mem.logvar)] {
                put(&mut t, format!("member{m}.{name}.weight"), vec![l.inp, l.out], &l.w);
                put(&mut t, format!("member{m}.{name}.bias"), vec![l.out], &l.b);
            }
        }
        put(&mut t, "max_logvar".into(), vec![self.out], &self.max_logvar);
        put(&mut t, "min_logvar".into(), vec![self.out], &self.min_logvar);
        put(&mut t, "scaler.mean".into(), vec![self.inp], &self.scaler.mean);
        put(&mut t, "scaler.std".into(), vec![self.inp], &self.scaler.std);
        let mut meta = extra.clone();
        meta.insert("format".into(), "cari-ensemble".into());
        meta.insert("format_version".into(), FORMAT_VERSION.to_string());
        meta.insert("config".into(), serde_json::to_string(&self.cfg).expect("json"));
        meta.insert("inp".into(), self.inp.to_string());
        meta.insert("out".into(), self.out.to_string());
        meta.insert("elites".into(), serde_json::to_string(&self.elites).expect("json"));
        meta.insert("holdout_mse".into(), serde_json::to_string(&self.holdout_mse).expect("json"));
        safetensors::save(path, &t, &meta)
    }

    /// Loads a checkpoint written by [`Ensemble::save`]; rejects other formats and versions.
    pub fn load(path: &Path) -> Result<(Self, BTreeMap<String, String>)> {
        let (t, meta) = safetensors::load(path)?;
        let bad = |m: String| Error::Invalid(format!("{}: {m}", path.display()));
        match meta.get("format").map(String::as_str) {
            Some("cari-ensemble") => {}
            // BMIL's two nets are no ensemble; say where they go.
            Some("cari-bmil-backward") => {
                return Err(bad(
                    "a cari-bmil-backward model (BMIL's backward nets), not an ensemble: trace with it via `cari imagine --noise-scale`".into(),
                ));
            }
            other => return Err(bad(format!("not a cari ensemble checkpoint (metadata `format`: {other:?})"))),
        }
        if meta.get("format_version").map(String::as_str) != Some(&FORMAT_VERSION.to_string()) {
            return Err(bad(format!(
                "checkpoint format version {:?}, this cari reads {FORMAT_VERSION}",
                meta.get("format_version")
            )));
        }
        let cfg: EnsembleConfig = serde_json::from_str(&meta["config"]).map_err(|e| bad(format!("config: {e}")))?;
        let inp: usize = meta["inp"].parse().map_err(|_| bad("inp".into()))?;
        let out: usize = meta["out"].parse().map_err(|_| bad("out".into()))?;
        let mut e = Ensemble::new(cfg, inp, out, 0)?;
        let take = |name: &str, l: &mut Dense| -> Result<()> {
            let w = t.get(&format!("{name}.weight")).ok_or_else(|| bad(format!("missing tensor {name}.weight")))?;
            let b = t.get(&format!("{name}.bias")).ok_or_else(|| bad(format!("missing tensor {name}.bias")))?;
            if w.shape != [l.inp, l.out] || b.shape != [l.out] {
                return Err(bad(format!("tensor {name}: shape {:?}, expected [{}, {}]", w.shape, l.inp, l.out)));
            }
            l.w = w.data.clone();
            l.b = b.data.clone();
            Ok(())
        };
        for (m, mem) in e.members.iter_mut().enumerate() {
            for (k, l) in mem.hidden.iter_mut().enumerate() {
                take(&format!("member{m}.hidden{k}"), l)?;
            }
            if let Some(c) = mem.context.as_mut() {
                take(&format!("member{m}.context"), c)?;
            }
            take(&format!("member{m}.mean"), &mut mem.mean)?;
            take(&format!("member{m}.logvar"), &mut mem.logvar)?;
        }
        let vec = |name: &str| t.get(name).map(|x| x.data.clone()).ok_or_else(|| bad(format!("missing tensor {name}")));
        e.max_logvar = vec("max_logvar")?;
        e.min_logvar = vec("min_logvar")?;
        e.scaler = Scaler { mean: vec("scaler.mean")?, std: vec("scaler.std")? };
        e.elites = serde_json::from_str(&meta["elites"]).map_err(|_| bad("elites".into()))?;
        e.holdout_mse = meta.get("holdout_mse").and_then(|s| serde_json::from_str(s).ok()).unwrap_or_default();
        Ok((e, meta))
    }
}

fn variance(y: &[f32], d: usize) -> f64 {
    let n = (y.len() / d).max(1) as f64;
    let mut tot = 0.0;
    for k in 0..d {
        let m = y.iter().skip(k).step_by(d).map(|v| *v as f64).sum::<f64>() / n;
        tot += y.iter().skip(k).step_by(d).map(|v| (*v as f64 - m).powi(2)).sum::<f64>() / n;
    }
    tot / d as f64
}

/// Fisher–Yates with our stream.
pub fn shuffle<T>(v: &mut [T], rng: &mut Rng) {
    for i in (1..v.len()).rev() {
        let j = rng.below(i as u64 + 1) as usize;
        v.swap(i, j);
    }
}
