//! The conditional VAE of BCQ (sfujim/BCQ `continuous_BCQ/BCQ.py`), used as ROMI's/CARI's
//! reverse rollout policy (s′ → a), FOMI's forward one (s → a) and later as BCQ's generative
//! model: encoder 750-750 ReLU on [s, a] → (μ, log σ clamped to [−4, 15]), latent 2·act_dim,
//! decoder 750-750 ReLU on [s, z] → tanh; loss MSE(recon) + 0.5·KL (KL averaged over
//! elements); sampling z ~ N(0, I) clipped to ±0.5.
//!
//! A batch is split into a fixed number of shards whose gradients are computed in parallel and
//! summed in shard order, so results do not depend on the thread count.

use crate::error::{Error, Result};
use crate::nn::dense::{Dense, DenseGrad};
use crate::nn::safetensors::{self, F32Tensor};
use crate::nn::{Activation, Adam};
use crate::rng::Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

#[cfg(feature = "gpu")]
#[path = "cvae_gpu.rs"]
pub mod gpu;

pub use super::FitDevice;

/// Checkpoint format version.
pub const FORMAT_VERSION: u32 = 1;
/// Gradient shards per batch (fixed: part of the arithmetic, not of the scheduling).
const SHARDS: usize = 2;

/// Hyperparameters (BCQ / ROMI's ReverseBC).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CvaeConfig {
    /// Hidden width of encoder and decoder.
    pub hidden: usize,
    /// Latent width (0 = 2·act_dim).
    pub latent: usize,
    /// KL weight.
    pub kl_weight: f32,
    /// Adam learning rate.
    pub lr: f32,
    /// Batch size.
    pub batch: usize,
    /// Gradient steps.
    pub steps: usize,
}

impl Default for CvaeConfig {
    fn default() -> Self {
        CvaeConfig { hidden: 750, latent: 0, kl_weight: 0.5, lr: 1e-3, batch: 100, steps: 500_000 }
    }
}

/// The network.
#[derive(Debug, Clone, PartialEq)]
pub struct Cvae {
    /// Hyperparameters.
    pub cfg: CvaeConfig,
    /// State width.
    pub state_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Latent width.
    pub latent: usize,
    #[doc(hidden)]
    pub layers: Vec<Dense>,
}

// Layer indices.
const E1: usize = 0;
const E2: usize = 1;
const MU: usize = 2;
#[doc(hidden)]
pub const LS: usize = 3;
const D1: usize = 4;
const D2: usize = 5;
const D3: usize = 6;
#[doc(hidden)]
pub const NAMES: [&str; 7] = ["enc1", "enc2", "mean", "log_std", "dec1", "dec2", "dec3"];

/// Loss parts of one batch.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct CvaeLoss {
    /// Reconstruction MSE.
    pub recon: f64,
    /// KL to N(0, I).
    pub kl: f64,
}

/// What [`Cvae::train`] returns.
#[derive(Debug, Clone)]
pub struct CvaeFit {
    /// (step, mean loss since the previous entry), every `log_every` steps and at the end.
    pub log: Vec<(usize, CvaeLoss)>,
    /// The last entry of `log`.
    pub last: CvaeLoss,
    /// The step a saved state was resumed at, if one was.
    pub resumed_at: Option<usize>,
}

/// The non-tensor part of a saved training state; floats as bits so they come back exact.
/// `step` is the next step to run (what `cari study --plan` reads).
#[derive(Debug, Serialize, Deserialize)]
struct TrainState {
    step: usize,
    rng: [u64; 4],
    acc: [u64; 2],
    k: usize,
    log: Vec<(usize, u64, u64)>,
}

fn concat(a: &[f32], da: usize, b: &[f32], db: usize, rows: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(rows * (da + db));
    for r in 0..rows {
        v.extend_from_slice(&a[r * da..(r + 1) * da]);
        v.extend_from_slice(&b[r * db..(r + 1) * db]);
    }
    v
}

impl Cvae {
    /// Fresh weights (PyTorch `nn.Linear` init, as BCQ).
    pub fn new(cfg: CvaeConfig, state_dim: usize, act_dim: usize, seed: u64) -> Self {
        let latent = if cfg.latent == 0 { 2 * act_dim } else { cfg.latent };
        let h = cfg.hidden;
        let mut r = Rng::stream(seed, "cvae-init", 0);
        let layers = vec![
            Dense::uniform(state_dim + act_dim, h, Activation::Relu, &mut r),
            Dense::uniform(h, h, Activation::Relu, &mut r),
            Dense::uniform(h, latent, Activation::Linear, &mut r),
            Dense::uniform(h, latent, Activation::Linear, &mut r),
            Dense::uniform(state_dim + latent, h, Activation::Relu, &mut r),
            Dense::uniform(h, h, Activation::Relu, &mut r),
            Dense::uniform(h, act_dim, Activation::Tanh, &mut r),
        ];
        Cvae { cfg, state_dim, act_dim, latent, layers }
    }

    /// Decodes actions for states `s` and latents `z`.
    pub fn decode(&self, s: &[f32], z: &[f32]) -> Vec<f32> {
        let rows = s.len() / self.state_dim;
        let x = concat(s, self.state_dim, z, self.latent, rows);
        let h1 = self.layers[D1].infer(&x, rows);
        let h2 = self.layers[D2].infer(&h1, rows);
        self.layers[D3].infer(&h2, rows)
    }

    /// [`Cvae::decode`] over `shards` fixed row blocks in parallel.
    pub fn decode_par(&self, s: &[f32], z: &[f32], shards: usize) -> Vec<f32> {
        let rows = s.len() / self.state_dim;
        let per = rows.div_ceil(shards.max(1)).max(1);
        let (obs_dim, l) = (self.state_dim, self.latent);
        let parts: Vec<Vec<f32>> = crate::nn::map_blocks(rows.div_ceil(per), |k| {
            let (lo, hi) = (k * per, ((k + 1) * per).min(rows));
            self.decode(&s[lo * obs_dim..hi * obs_dim], &z[lo * l..hi * l])
        });
        parts.concat()
    }

    /// Samples actions for many states, decoding in `shards` parallel blocks.
    pub fn sample_par(&self, s: &[f32], rng: &mut Rng, shards: usize) -> Vec<f32> {
        let rows = s.len() / self.state_dim;
        let z: Vec<f32> = (0..rows * self.latent).map(|_| (rng.normal() as f32).clamp(-0.5, 0.5)).collect();
        self.decode_par(s, &z, shards)
    }

    /// Samples actions: z ~ N(0, I) clipped to ±0.5 (BCQ's `decode` without z).
    pub fn sample(&self, s: &[f32], rng: &mut Rng) -> Vec<f32> {
        let rows = s.len() / self.state_dim;
        let z: Vec<f32> = (0..rows * self.latent).map(|_| (rng.normal() as f32).clamp(-0.5, 0.5)).collect();
        self.decode(s, &z)
    }

    /// Loss and gradients for one shard with given noise `eps` (`[rows, latent]`).
    #[doc(hidden)]
    pub fn grad(
        &self,
        s: &[f32],
        a: &[f32],
        eps: &[f32],
        rows: usize,
        total_rows: usize,
    ) -> (Vec<DenseGrad>, CvaeLoss) {
        let (l, act_dim, obs_dim) = (self.latent, self.act_dim, self.state_dim);
        let x = concat(s, obs_dim, a, act_dim, rows);
        let (z1, h1) = self.layers[E1].forward(&x, rows);
        let (z2, h2) = self.layers[E2].forward(&h1, rows);
        let mu = self.layers[MU].infer(&h2, rows);
        let ls_raw = self.layers[LS].infer(&h2, rows);
        let ls: Vec<f32> = ls_raw.iter().map(|v| v.clamp(-4.0, 15.0)).collect();
        let std: Vec<f32> = ls.iter().map(|v| v.exp()).collect();
        let zl: Vec<f32> = (0..rows * l).map(|i| mu[i] + std[i] * eps[i]).collect();
        let dx = concat(s, obs_dim, &zl, l, rows);
        let (y1, g1) = self.layers[D1].forward(&dx, rows);
        let (y2, g2) = self.layers[D2].forward(&g1, rows);
        let (u, ahat) = self.layers[D3].forward(&g2, rows);
        // Means are over the whole batch (all shards), so shard gradients sum to the batch's.
        let rs = 1.0 / (total_rows * act_dim) as f32;
        let ks = self.cfg.kl_weight / (total_rows * l) as f32;
        let mut loss = CvaeLoss::default();
        let mut da = vec![0.0; rows * act_dim];
        for i in 0..rows * act_dim {
            let e = ahat[i] - a[i];
            loss.recon += (e * e * rs) as f64;
            da[i] = 2.0 * e * rs;
        }
        let mut g: Vec<DenseGrad> = self.layers.iter().map(|l| l.zero_grad()).collect();
        let dg2 = self.layers[D3].backward(&g2, &u, &da, rows, &mut g[D3], true);
        let dg1 = self.layers[D2].backward(&g1, &y2, &dg2, rows, &mut g[D2], true);
        let ddx = self.layers[D1].backward(&dx, &y1, &dg1, rows, &mut g[D1], true);
        let mut dmu = vec![0.0; rows * l];
        let mut dls = vec![0.0; rows * l];
        let w = obs_dim + l;
        for r in 0..rows {
            for k in 0..l {
                let i = r * l + k;
                let dz = ddx[r * w + obs_dim + k];
                let (m, sdv) = (mu[i], std[i]);
                // KL = −½·mean(1 + 2·ls − μ² − σ²), weighted.
                loss.kl += (-0.5 * (1.0 + 2.0 * ls[i] - m * m - sdv * sdv) / (total_rows * l) as f32) as f64;
                dmu[i] = dz + ks * m;
                let d_ls = dz * eps[i] * sdv + ks * (sdv * sdv - 1.0);
                dls[i] = if ls_raw[i] >= -4.0 && ls_raw[i] <= 15.0 { d_ls } else { 0.0 };
            }
        }
        let dh2a = self.layers[MU].backward(&h2, &[], &dmu, rows, &mut g[MU], true);
        let dh2b = self.layers[LS].backward(&h2, &[], &dls, rows, &mut g[LS], true);
        let dh2: Vec<f32> = dh2a.iter().zip(&dh2b).map(|(a, b)| a + b).collect();
        let dh1 = self.layers[E2].backward(&h1, &z2, &dh2, rows, &mut g[E2], true);
        self.layers[E1].backward(&x, &z1, &dh1, rows, &mut g[E1], false);
        (g, loss)
    }

    /// One Adam step on a batch with noise `eps` (`[rows, latent]`): returns the loss parts.
    pub fn step(&mut self, adam: &mut Adam, s: &[f32], a: &[f32], eps: &[f32]) -> CvaeLoss {
        let rows = a.len() / self.act_dim;
        let per = rows.div_ceil(SHARDS);
        let (obs_dim, act_dim, l) = (self.state_dim, self.act_dim, self.latent);
        let parts: Vec<(Vec<DenseGrad>, CvaeLoss)> = crate::nn::map_blocks(SHARDS, |k| {
            let (lo, hi) = (k * per, ((k + 1) * per).min(rows));
            (lo < hi).then(|| {
                self.grad(
                    &s[lo * obs_dim..hi * obs_dim],
                    &a[lo * act_dim..hi * act_dim],
                    &eps[lo * l..hi * l],
                    hi - lo,
                    rows,
                )
            })
        })
        .into_iter()
        .flatten()
        .collect();
        let mut it = parts.into_iter();
        let (mut g, mut loss) = it.next().expect("one shard");
        for (gk, lk) in it {
            for (a, b) in g.iter_mut().zip(&gk) {
                a.w.iter_mut().zip(&b.w).for_each(|(x, y)| *x += y);
                a.b.iter_mut().zip(&b.b).for_each(|(x, y)| *x += y);
            }
            loss.recon += lk.recon;
            loss.kl += lk.kl;
        }
        let gs: Vec<&[f32]> = g.iter().flat_map(|g| [&g.w[..], &g.b[..]]).collect();
        let mut ps: Vec<&mut [f32]> = self.layers.iter_mut().flat_map(|l| [&mut l.w[..], &mut l.b[..]]).collect();
        adam.step(&mut ps, &gs);
        loss
    }

    /// Parameter sizes (for [`Adam::new`]).
    pub fn sizes(&self) -> Vec<usize> {
        self.layers.iter().flat_map(|l| [l.w.len(), l.b.len()]).collect()
    }

    /// Trains on pairs (`states` `[n, state_dim]`, `actions` `[n, act_dim]`); calls `on_log`
    /// every `log_every` steps with the mean loss since the last call. With `ckpt` the state
    /// (weights, Adam moments, the batch stream, the loss accumulators and the log) is saved
    /// at most every `every_s` seconds, and a run that finds a saved state continues from it
    /// to the same network as an uninterrupted one: at the paper's 500k steps a fit is hours.
    pub fn train(
        &mut self,
        states: &[f32],
        actions: &[f32],
        seed: u64,
        log_every: usize,
        ckpt: Option<&super::Checkpointing>,
        on_log: impl FnMut(usize, CvaeLoss),
    ) -> Result<CvaeFit> {
        self.train_on(None, states, actions, seed, log_every, ckpt, on_log)
    }

    /// [`Cvae::train`] on `device` when given: the same batches and noise, drawn on the host in
    /// the same order, each step one submission ([`gpu::GpuCvae`]); the losses are summed on
    /// the device and read at each log point, and a checkpoint waits for the next log point (so
    /// a resumed fit sums its losses as an uninterrupted one: the same bytes on one device).
    #[allow(clippy::too_many_arguments)]
    pub fn train_on(
        &mut self,
        device: Option<FitDevice>,
        states: &[f32],
        actions: &[f32],
        seed: u64,
        log_every: usize,
        ckpt: Option<&super::Checkpointing>,
        mut on_log: impl FnMut(usize, CvaeLoss),
    ) -> Result<CvaeFit> {
        let n = actions.len() / self.act_dim;
        if n == 0 || states.len() != n * self.state_dim {
            return Err(Error::Invalid(format!("cvae: {n} actions but {} state values", states.len())));
        }
        let sizes: Vec<usize> = self.layers.iter().flat_map(|l| [l.w.len(), l.b.len()]).collect();
        let mut adam = Adam::new(self.cfg.lr, &sizes);
        let mut rng = Rng::stream(seed, "cvae-train", 0);
        let (bs, obs_dim, act_dim, l) = (self.cfg.batch, self.state_dim, self.act_dim, self.latent);
        let mut st = TrainState { step: 0, rng: rng.state(), acc: [0; 2], k: 0, log: Vec::new() };
        let mut resumed_at = None;
        if let Some(c) = ckpt.filter(|c| c.file.exists()) {
            st = self.load_state(c.file, &mut adam)?;
            rng = Rng::from_state(st.rng);
            resumed_at = Some(st.step);
            tracing::info!("fit-rollout-policy: resuming at step {} from {}", st.step, c.file.display());
        }
        let mut acc = CvaeLoss { recon: f64::from_bits(st.acc[0]), kl: f64::from_bits(st.acc[1]) };
        let mut k = st.k;
        let mut log: Vec<(usize, CvaeLoss)> = st
            .log
            .iter()
            .map(|(s, r, kl)| (*s, CvaeLoss { recon: f64::from_bits(*r), kl: f64::from_bits(*kl) }))
            .collect();
        #[cfg(feature = "gpu")]
        let gpu_err = |e: crate::nn::gpu::GpuError| Error::Invalid(format!("cvae on the GPU: {e}"));
        #[cfg(feature = "gpu")]
        let mut dev = match device {
            Some(g) => Some(gpu::Trainer::new(g, self, &adam).map_err(gpu_err)?),
            None => None,
        };
        #[cfg(not(feature = "gpu"))]
        if let Some(d) = device {
            match d {}
        }
        let mut saved_at = std::time::Instant::now();
        let pb = crate::progress::bar(self.cfg.steps as u64, "rollout-policy");
        pb.set_position(st.step as u64);
        for step in st.step..self.cfg.steps {
            let mut s = Vec::with_capacity(bs * obs_dim);
            let mut a = Vec::with_capacity(bs * act_dim);
            for _ in 0..bs {
                let i = rng.below(n as u64) as usize;
                s.extend_from_slice(&states[i * obs_dim..(i + 1) * obs_dim]);
                a.extend_from_slice(&actions[i * act_dim..(i + 1) * act_dim]);
            }
            let eps: Vec<f32> = (0..bs * l).map(|_| rng.normal() as f32).collect();
            let at_log = k + 1 == log_every || step + 1 == self.cfg.steps;
            #[cfg(feature = "gpu")]
            let on_device = dev.is_some();
            #[cfg(not(feature = "gpu"))]
            let on_device = false;
            #[cfg(feature = "gpu")]
            if let Some(d) = &mut dev {
                d.step(&s, &a, &eps).map_err(gpu_err)?;
                if at_log {
                    let lo = d.take_loss().map_err(gpu_err)?;
                    (acc.recon, acc.kl) = (acc.recon + lo.recon, acc.kl + lo.kl);
                }
            }
            if !on_device {
                let lo = self.step(&mut adam, &s, &a, &eps);
                acc.recon += lo.recon;
                acc.kl += lo.kl;
            }
            if !(acc.recon.is_finite() && acc.kl.is_finite()) {
                return Err(Error::Diverged(format!("cvae: loss recon {} kl {} at step {step}", acc.recon, acc.kl)));
            }
            k += 1;
            if at_log {
                let mean = CvaeLoss { recon: acc.recon / k as f64, kl: acc.kl / k as f64 };
                on_log(step + 1, mean);
                log.push((step + 1, mean));
                acc = CvaeLoss::default();
                k = 0;
            }
            pb.inc(1);
            if let Some(c) = ckpt.filter(|c| {
                step + 1 < self.cfg.steps && saved_at.elapsed().as_secs_f64() >= c.every_s && (!on_device || at_log)
            }) {
                #[cfg(feature = "gpu")]
                if let Some(d) = &dev {
                    d.read(self, &mut adam).map_err(gpu_err)?;
                }
                let st = TrainState {
                    step: step + 1,
                    rng: rng.state(),
                    acc: [acc.recon.to_bits(), acc.kl.to_bits()],
                    k,
                    log: log.iter().map(|(s, l)| (*s, l.recon.to_bits(), l.kl.to_bits())).collect(),
                };
                self.save_state(c.file, &st, &adam)?;
                saved_at = std::time::Instant::now();
            }
        }
        pb.finish_and_clear();
        #[cfg(feature = "gpu")]
        if let Some(d) = &dev {
            d.read(self, &mut adam).map_err(gpu_err)?;
        }
        let last = log.last().map_or_else(CvaeLoss::default, |l| l.1);
        Ok(CvaeFit { log, last, resumed_at })
    }

    /// Writes weights, Adam and `st` to `file` ([`super::save_state`]).
    fn save_state(&self, file: &Path, st: &TrainState, adam: &Adam) -> Result<()> {
        let mut t = BTreeMap::new();
        self.put("cvae", &mut t);
        adam.put("adam", &mut t);
        super::save_state(file, &t, st)
    }

    /// Restores what [`Cvae::save_state`] wrote.
    fn load_state(&mut self, file: &Path, adam: &mut Adam) -> Result<TrainState> {
        super::load_state(file, |t| {
            self.take("cvae", t)?;
            adam.take("adam", t)
        })
    }

    /// Adds the weights to a safetensors map under `prefix` (resumable training state).
    pub fn put(&self, prefix: &str, t: &mut BTreeMap<String, F32Tensor>) {
        for (name, l) in NAMES.iter().zip(&self.layers) {
            t.insert(format!("{prefix}.{name}.weight"), F32Tensor { shape: vec![l.inp, l.out], data: l.w.clone() });
            t.insert(format!("{prefix}.{name}.bias"), F32Tensor { shape: vec![l.out], data: l.b.clone() });
        }
    }

    /// Restores what [`Cvae::put`] wrote into a network of the same shape.
    pub fn take(&mut self, prefix: &str, t: &BTreeMap<String, F32Tensor>) -> std::result::Result<(), String> {
        for (name, l) in NAMES.iter().zip(self.layers.iter_mut()) {
            let get = |k: &str| t.get(&format!("{prefix}.{name}.{k}")).ok_or(format!("missing {prefix}.{name}.{k}"));
            let (w, b) = (get("weight")?, get("bias")?);
            if w.data.len() != l.w.len() || b.data.len() != l.b.len() {
                return Err(format!("{prefix}.{name}: shape differs"));
            }
            l.w.clone_from(&w.data);
            l.b.clone_from(&b.data);
        }
        Ok(())
    }

    /// Saves as safetensors.
    pub fn save(&self, path: &Path, extra: &BTreeMap<String, String>) -> Result<()> {
        let mut t = BTreeMap::new();
        for (name, l) in NAMES.iter().zip(&self.layers) {
            t.insert(format!("{name}.weight"), F32Tensor { shape: vec![l.inp, l.out], data: l.w.clone() });
            t.insert(format!("{name}.bias"), F32Tensor { shape: vec![l.out], data: l.b.clone() });
        }
        let mut meta = extra.clone();
        meta.insert("format".into(), "cari-cvae".into());
        meta.insert("format_version".into(), FORMAT_VERSION.to_string());
        meta.insert("config".into(), serde_json::to_string(&self.cfg).expect("json"));
        meta.insert("state_dim".into(), self.state_dim.to_string());
        meta.insert("act_dim".into(), self.act_dim.to_string());
        safetensors::save(path, &t, &meta)
    }

    /// Loads a checkpoint written by [`Cvae::save`].
    pub fn load(path: &Path) -> Result<(Self, BTreeMap<String, String>)> {
        let (t, meta) = safetensors::load(path)?;
        let bad = |m: String| Error::Invalid(format!("{}: {m}", path.display()));
        if meta.get("format").map(String::as_str) != Some("cari-cvae")
            || meta.get("format_version").map(String::as_str) != Some("1")
        {
            return Err(bad("not a cari CVAE checkpoint of format version 1".into()));
        }
        let cfg: CvaeConfig = serde_json::from_str(&meta["config"]).map_err(|e| bad(e.to_string()))?;
        let obs_dim: usize = meta["state_dim"].parse().map_err(|_| bad("state_dim".into()))?;
        let act_dim: usize = meta["act_dim"].parse().map_err(|_| bad("act_dim".into()))?;
        let mut c = Cvae::new(cfg, obs_dim, act_dim, 0);
        for (name, l) in NAMES.iter().zip(c.layers.iter_mut()) {
            let w = t.get(&format!("{name}.weight")).ok_or_else(|| bad(format!("missing {name}.weight")))?;
            let b = t.get(&format!("{name}.bias")).ok_or_else(|| bad(format!("missing {name}.bias")))?;
            if w.shape != [l.inp, l.out] {
                return Err(bad(format!("{name}.weight has shape {:?}, expected [{}, {}]", w.shape, l.inp, l.out)));
            }
            l.w = w.data.clone();
            l.b = b.data.clone();
        }
        Ok((c, meta))
    }
}
