//! Behaviour cloning: BMIL's learner (CDG `bmil/src/policy/bc.py`, a tianshou ImitationPolicy;
//! research/anchors.md §4): a deterministic actor s → 256 → 256 → 256 → tanh, MSE to the data
//! action, Adam 3e-4, batch 256. Batches mix demonstrations (95%) and backward traces (5%),
//! the traces limited to the current trace length of BMIL's schedule.

use crate::envs::eval::Policy;
use crate::error::{Error, Result};
use crate::nn::Adam;
use crate::nn::dense::Activation;
use crate::nn::mlp::Mlp;
use crate::rng::Rng;
use serde::{Deserialize, Serialize};

/// Hyperparameters (BMIL in CDG).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BcConfig {
    /// Hidden widths.
    pub hidden: Vec<usize>,
    /// Adam learning rate.
    pub lr: f32,
    /// Batch size.
    pub batch: usize,
    /// Share of each batch from demonstrations (BMIL `demo_ratio`: 0.95).
    pub demo_ratio: f64,
}

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig { hidden: vec![256; 3], lr: 3e-4, batch: 256, demo_ratio: 0.95 }
    }
}

/// The cloned policy.
pub struct Bc {
    /// Hyperparameters.
    pub cfg: BcConfig,
    /// The host copy: what acts, and what checkpoints hold. On a GPU it is brought up to date
    /// by [`Learner::sync`](super::learner::Learner::sync).
    net: Mlp,
    opt: Adam,
    #[cfg(feature = "gpu")]
    dev: Option<OnDevice>,
}

/// BC's training state on a GPU: the network and its Adam moments in device memory, the
/// batch's upload buffers and the loss summed since the host last read it.
#[cfg(feature = "gpu")]
struct OnDevice {
    gpu: crate::nn::gpu::Gpu,
    /// `None` when the host copy is newer (after `take`): uploaded again before the next step.
    net: Option<crate::nn::gpu::GpuMlp>,
    x: crate::nn::gpu::Tensor,
    y: crate::nn::gpu::Tensor,
    /// (Σ loss, steps) since the last sync.
    loss: crate::nn::gpu::Tensor,
    /// Steps ran on the device since the host copy was last read back.
    unsynced: usize,
}

#[cfg(feature = "gpu")]
fn gpu_err(e: crate::nn::gpu::GpuError) -> Error {
    Error::Invalid(format!("bc on the GPU: {e}"))
}

impl Bc {
    /// A fresh actor.
    pub fn new(cfg: BcConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Self {
        let mut widths = vec![obs_dim];
        widths.extend(&cfg.hidden);
        widths.push(act_dim);
        let net = Mlp::new(&widths, Activation::Relu, Activation::Tanh, &mut Rng::stream(seed, "bc-init", 0));
        let opt = Adam::new(cfg.lr, &net.sizes());
        Bc {
            cfg,
            net,
            opt,
            #[cfg(feature = "gpu")]
            dev: None,
        }
    }

    /// One MSE step on (s, a); returns the loss (NaN on a GPU, where it stays on the device
    /// until [`Learner::sync`](super::learner::Learner::sync)).
    pub fn step(&mut self, s: &[f32], a: &[f32]) -> Result<f64> {
        #[cfg(feature = "gpu")]
        if let Some(d) = &mut self.dev {
            if s.len() != d.x.len() || a.len() != d.y.len() {
                return Err(Error::Invalid(format!(
                    "bc on the GPU: a batch of {} state and {} action values, the device buffers hold {} and {} \
                     (batch {} rows)",
                    s.len(),
                    a.len(),
                    d.x.len(),
                    d.y.len(),
                    self.cfg.batch
                )));
            }
            if d.net.is_none() {
                let rows = self.cfg.batch;
                d.net = Some(crate::nn::gpu::GpuMlp::with_state(&d.gpu, &self.net, &self.opt, rows).map_err(gpu_err)?);
            }
            let net = d.net.as_mut().expect("uploaded above");
            d.gpu.write(&d.x, s).map_err(gpu_err)?;
            d.gpu.write(&d.y, a).map_err(gpu_err)?;
            let mut rec = d.gpu.record();
            net.record_mse_step(&mut rec, &d.x, &d.y, Some(&d.loss)).map_err(gpu_err)?;
            rec.submit();
            d.unsynced += 1;
            return Ok(f64::NAN);
        }
        let loss = self.net.mse_step(&mut self.opt, s, a, 2);
        if !loss.is_finite() {
            return Err(Error::Diverged(format!("bc: loss {loss}")));
        }
        Ok(loss)
    }

    /// Network and optimiser state (resumable training).
    pub fn put(&self, t: &mut std::collections::BTreeMap<String, crate::nn::safetensors::F32Tensor>) {
        self.net.put("actor", t);
        self.opt.put("adam.actor", t);
    }

    /// Restores what [`Bc::put`] wrote.
    pub fn take(
        &mut self,
        t: &std::collections::BTreeMap<String, crate::nn::safetensors::F32Tensor>,
    ) -> std::result::Result<(), String> {
        self.net.take("actor", t)?;
        self.opt.take("adam.actor", t)?;
        #[cfg(feature = "gpu")]
        if let Some(d) = &mut self.dev {
            d.net = None;
        }
        Ok(())
    }

    /// What acting needs (the network; no optimiser): a trained agent's file.
    pub fn put_policy(&self, t: &mut std::collections::BTreeMap<String, crate::nn::safetensors::F32Tensor>) {
        self.net.put("actor", t);
    }

    /// Restores what [`Bc::put_policy`] wrote.
    pub fn take_policy(
        &mut self,
        t: &std::collections::BTreeMap<String, crate::nn::safetensors::F32Tensor>,
    ) -> std::result::Result<(), String> {
        self.net.take("actor", t)?;
        #[cfg(feature = "gpu")]
        if let Some(d) = &mut self.dev {
            d.net = None;
        }
        Ok(())
    }

    /// Reads a GPU's training state back into the host copy; returns the loss summed there
    /// since the last call (sum, steps). Nothing to do on the CPU.
    pub fn sync(&mut self) -> Result<Vec<(f64, usize)>> {
        #[cfg(feature = "gpu")]
        if let Some(d) = &mut self.dev {
            if d.unsynced == 0 {
                return Ok(Vec::new());
            }
            let net = d.net.as_ref().expect("a step ran since the last upload");
            net.read_state(&d.gpu, &mut self.net, &mut self.opt).map_err(gpu_err)?;
            let l = d.gpu.take(&d.loss).map_err(gpu_err)?;
            let steps = d.unsynced;
            d.unsynced = 0;
            if !l[0].is_finite() || self.net.layers.iter().any(|x| x.w.iter().any(|w| !w.is_finite())) {
                return Err(Error::Diverged(format!("bc on the GPU: loss sum {} over {steps} steps", l[0])));
            }
            return Ok(vec![(f64::from(l[0]), l[1] as usize)]);
        }
        Ok(Vec::new())
    }

    /// Actions for `rows` states.
    pub fn act_batch(&self, s: &[f32], rows: usize) -> Vec<f32> {
        self.net.forward(s, rows)
    }
}

impl Policy for Bc {
    fn act(&self, obs: &[f64], _rng: &mut Rng, action: &mut [f64]) {
        super::act_with(|s, rows| self.act_batch(s, rows), obs, action)
    }
    fn act_many(&self, obs: &[Vec<f64>], _rngs: &mut [&mut Rng], actions: &mut [Vec<f64>]) {
        super::act_many_with(|s, rows| self.act_batch(s, rows), obs, actions)
    }
    fn name(&self) -> String {
        "bc".into()
    }
}

/// Behaviour cloning in the learner registry.
pub const REGISTERED: super::learner::Registered = super::learner::Registered {
    algo: "bc",
    build: |cfg, obs_dim, act_dim, seed| {
        Ok(Box::new(Bc::new(super::learner::parse_config(cfg)?, obs_dim, act_dim, seed))
            as Box<dyn super::learner::Learner>)
    },
    default_config: || serde_json::to_value(BcConfig::default()).expect("json"),
};

impl super::learner::Learner for Bc {
    fn algo(&self) -> &'static str {
        "bc"
    }
    fn config_json(&self) -> String {
        serde_json::to_string(&self.cfg).expect("json")
    }
    fn batch_size(&self) -> usize {
        self.cfg.batch
    }
    fn loss_names(&self) -> &'static [&'static str] {
        &["bc_loss"]
    }
    fn step(&mut self, batch: &super::Batch, _rng: &mut Rng) -> Result<Vec<f64>> {
        Ok(vec![Bc::step(self, &batch.s, &batch.a)?])
    }
    fn put(&self, t: &mut super::learner::Tensors) {
        Bc::put(self, t)
    }
    fn take(&mut self, t: &super::learner::Tensors) -> std::result::Result<(), String> {
        Bc::take(self, t)
    }
    fn put_policy(&self, t: &mut super::learner::Tensors) {
        Bc::put_policy(self, t)
    }
    fn take_policy(&mut self, t: &super::learner::Tensors) -> std::result::Result<(), String> {
        Bc::take_policy(self, t)
    }
    fn sync(&mut self) -> Result<Vec<(f64, usize)>> {
        Bc::sync(self)
    }
    /// Each [`Bc::step`] on the device: batch upload, forward, backward, Adam and the loss
    /// summed there, one submission.
    #[cfg(feature = "gpu")]
    fn use_gpu(&mut self, gpu: crate::nn::gpu::Gpu) -> Result<()> {
        let (rows, obs_dim, act_dim) = (self.cfg.batch, self.net.inp(), self.net.out());
        let x = gpu.zeros(rows * obs_dim).map_err(gpu_err)?;
        let y = gpu.zeros(rows * act_dim).map_err(gpu_err)?;
        let loss = gpu.zeros(2).map_err(gpu_err)?;
        self.dev = Some(OnDevice { gpu, net: None, x, y, loss, unsynced: 0 });
        Ok(())
    }
}

/// BMIL's trace-length schedule (`threshold_linear_fn`: 1 until 25% of training, then linear
/// to `max_len` at the end; CDG: epochs 100 → 400).
pub fn trace_len(progress: f64, max_len: usize) -> usize {
    let p = ((progress - 0.25) / 0.75).clamp(0.0, 1.0);
    1 + ((max_len.saturating_sub(1)) as f64 * p).round() as usize
}
