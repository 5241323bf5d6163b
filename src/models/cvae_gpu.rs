//! The CVAE on a GPU (`--features gpu`; issue 26): [`Cvae::step`]'s arithmetic — encoder,
//! reparameterisation, decoder, recon MSE + weighted KL (element means), backward, Adam — recorded
//! into a submission, for the rollout-policy fit ([`Cvae::train`] with a device) and for BCQ's
//! generative model (`agents::bcq`). The two encoder heads (μ and log σ, each `hidden → latent`)
//! are one `hidden → 2·latent` layer here, their columns side by side: the same products, one GEMM.

use super::{Cvae, CvaeLoss};
use crate::nn::Adam;
use crate::nn::dense::{Activation, Dense};
use crate::nn::gpu::{
    Acts, Cols, Gpu, GpuError, GpuNet, LossTerm, Moments, NO_SLOT, Plan, Recorder, Tensor, fuse_cols as fuse,
    split_cols as split,
};

// Cvae layer order: enc1, enc2, mean, log_std, dec1, dec2, dec3.
const MU: usize = 2;
const LS: usize = 3;

/// Where [`GpuCvae::record_step`] adds its losses: `acc[recon] += recon MSE` and
/// `acc[kl] += kl_scale · Σ KL terms` (`1/(rows·latent)` for the KL itself, times the KL weight
/// for the weighted term BCQ logs).
#[derive(Debug, Clone, Copy)]
pub struct LossSlots {
    /// Slot of the reconstruction MSE.
    pub recon: usize,
    /// Slot of the KL term.
    pub kl: usize,
    /// Scale of the KL terms' sum.
    pub kl_scale: f32,
    /// Slot counting steps ([`NO_SLOT`]: none).
    pub count: usize,
}

/// A [`Cvae`] and its Adam moments in device memory, for batches of a fixed number of rows.
pub struct GpuCvae {
    enc: GpuNet,
    dec: GpuNet,
    enc_b: Acts,
    dec_b: Acts,
    /// The decoder's input `[s | z]`.
    xd: Tensor,
    drecon: Tensor,
    dheads: Tensor,
    rows: usize,
    obs: usize,
    act: usize,
    latent: usize,
    kl_weight: f32,
}

impl GpuCvae {
    /// Uploads `vae` with `adam`'s state (shaped as [`Cvae::sizes`]) for batches of `rows`.
    pub fn new(gpu: &Gpu, vae: &Cvae, adam: &Adam, rows: usize) -> Result<Self, GpuError> {
        let l = vae.latent;
        let (mu, ls) = (&vae.layers[MU], &vae.layers[LS]);
        let heads = Dense {
            inp: mu.inp,
            out: 2 * l,
            w: fuse(&mu.w, &ls.w, l),
            b: mu.b.iter().chain(&ls.b).copied().collect(),
            act: Activation::Linear,
        };
        let enc_layers = [vae.layers[0].clone(), vae.layers[1].clone(), heads];
        let (m, v, t) = adam.state();
        if m.len() != 2 * vae.layers.len() || v.len() != m.len() {
            return Err(GpuError::Shape { op: "GpuCvae::new", msg: "Adam's state is not the CVAE's".into() });
        }
        let parts = |x: &[Vec<f32>]| {
            let mut e = x[..4].to_vec();
            e.push(fuse(&x[2 * MU], &x[2 * LS], l));
            e.push(x[2 * MU + 1].iter().chain(&x[2 * LS + 1]).copied().collect());
            (e, x[8..].to_vec())
        };
        let ((em, dm), (ev, dv)) = (parts(m), parts(v));
        let enc = GpuNet::trainable(gpu, &enc_layers, &Moments { m: em, v: ev, t }, adam.lr)?;
        let dec = GpuNet::trainable(gpu, &vae.layers[4..], &Moments { m: dm, v: dv, t }, adam.lr)?;
        let (obs, act) = (vae.state_dim, vae.act_dim);
        Ok(GpuCvae {
            enc_b: enc.acts(gpu, rows)?,
            dec_b: dec.acts(gpu, rows)?,
            xd: gpu.zeros(rows * (obs + l))?,
            drecon: gpu.zeros(rows * act)?,
            dheads: gpu.zeros(rows * 2 * l)?,
            enc,
            dec,
            rows,
            obs,
            act,
            latent: l,
            kl_weight: vae.cfg.kl_weight,
        })
    }

    /// The decoder (`[s | z] → a`), for sampling with activations of the caller's row count.
    pub fn decoder(&self) -> &GpuNet {
        &self.dec
    }

    /// Writes the next update's Adam constants into the stream (before a replayed step).
    pub fn record_adam_consts(&mut self, rec: &mut Recorder) -> Result<(), GpuError> {
        self.enc.record_adam_consts(rec)?;
        self.dec.record_adam_consts(rec)
    }

    /// Records one training step on `sa` (`[s | a]`, the encoder's input), `s`, `a` and the
    /// noise `eps` (`[rows, latent]`), adding its losses to `acc` at `slots`; the Adam constants
    /// are [`GpuCvae::record_adam_consts`]'.
    #[allow(clippy::too_many_arguments)]
    pub fn record_step(
        &self,
        rec: &mut Recorder,
        sa: &Tensor,
        s: &Tensor,
        a: &Tensor,
        eps: &Tensor,
        acc: &Tensor,
        slots: LossSlots,
    ) -> Result<(), GpuError> {
        let (b, obs, act, l) = (self.rows, self.obs, self.act, self.latent);
        let sl = obs + l;
        self.enc.record_forward(rec, &self.enc_b, sa)?;
        let heads = self.enc_b.output();
        rec.copy_cols(s, Cols::whole(obs), &self.xd, Cols::at(sl, 0), b, obs)?;
        rec.latent(heads, eps, &self.xd, Cols::at(sl, obs), b, l)?;
        self.dec.record_forward(rec, &self.dec_b, &self.xd)?;
        let ahat = self.dec_b.output();
        let rs = 1.0 / (b * act) as f32;
        rec.loss_sum(LossTerm::SquaredError, ahat, Some(a), acc, b * act, slots.recon, NO_SLOT, rs)?;
        rec.loss_sum(LossTerm::CvaeKl { latent: l }, heads, None, acc, b * l, slots.kl, slots.count, slots.kl_scale)?;
        rec.mse_grad(ahat, a, &self.drecon, b * act)?;
        self.dec.record_backward(rec, &self.dec_b, &self.xd, &self.drecon, true, true)?;
        let ks = self.kl_weight / (b * l) as f32;
        rec.heads_grad(heads, eps, self.dec_b.input_grad(), Cols::at(sl, obs), &self.dheads, b, l, ks)?;
        self.enc.record_backward(rec, &self.enc_b, sa, &self.dheads, true, false)?;
        self.enc.record_adam_ops(rec)?;
        self.dec.record_adam_ops(rec)
    }

    /// Reads the weights and Adam's state back into `vae` and `adam`.
    pub fn read(&self, gpu: &Gpu, vae: &mut Cvae, adam: &mut Adam) -> Result<(), GpuError> {
        let l = self.latent;
        let mut e = vec![vae.layers[0].clone(), vae.layers[1].clone(), Dense { out: 2 * l, ..vae.layers[MU].clone() }];
        self.enc.read_weights(gpu, &mut e)?;
        self.dec.read_weights(gpu, &mut vae.layers[4..])?;
        (vae.layers[MU].w, vae.layers[LS].w) = split(&e[2].w, l);
        (vae.layers[MU].b, vae.layers[LS].b) = (e[2].b[..l].to_vec(), e[2].b[l..].to_vec());
        vae.layers[0] = e[0].clone();
        vae.layers[1] = e[1].clone();
        let Moments { m: em, v: ev, t } = self.enc.read_moments(gpu)?;
        let Moments { m: dm, v: dv, .. } = self.dec.read_moments(gpu)?;
        let unfuse = |e: Vec<Vec<f32>>, d: Vec<Vec<f32>>| {
            let mut out = e[..4].to_vec();
            let (wm, wl) = split(&e[4], l);
            out.extend([wm, e[5][..l].to_vec(), wl, e[5][l..].to_vec()]);
            out.extend(d);
            out
        };
        adam.set_state(unfuse(em, dm), unfuse(ev, dv), t).map_err(|msg| GpuError::Shape { op: "GpuCvae::read", msg })
    }
}

/// [`Cvae::train`]'s steps on a device: the host draws each batch and its noise as the CPU loop
/// does and uploads them; the step is recorded once and replayed; the losses are summed there
/// and read at the loop's log points.
pub(super) struct Trainer {
    gpu: Gpu,
    net: GpuCvae,
    s: Tensor,
    a: Tensor,
    sa: Tensor,
    eps: Tensor,
    /// Σ recon, Σ KL since the last read.
    acc: Tensor,
    plan: Option<Plan>,
}

impl Trainer {
    pub(super) fn new(gpu: Gpu, vae: &Cvae, adam: &Adam) -> Result<Self, GpuError> {
        let b = vae.cfg.batch;
        let net = GpuCvae::new(&gpu, vae, adam, b)?;
        let (obs, act, l) = (vae.state_dim, vae.act_dim, vae.latent);
        Ok(Trainer {
            s: gpu.zeros(b * obs)?,
            a: gpu.zeros(b * act)?,
            sa: gpu.zeros(b * (obs + act))?,
            eps: gpu.zeros(b * l)?,
            acc: gpu.zeros(2)?,
            plan: None,
            net,
            gpu,
        })
    }

    /// One step on a batch (`s`, `a`) with noise `eps`.
    pub(super) fn step(&mut self, s: &[f32], a: &[f32], eps: &[f32]) -> Result<(), GpuError> {
        let g = &self.gpu;
        g.write(&self.s, s)?;
        g.write(&self.a, a)?;
        g.write(&self.eps, eps)?;
        let mut rec = g.record();
        self.net.record_adam_consts(&mut rec)?;
        let mut plan = self.plan.take();
        let recorded = rec.replay_or_record(&mut plan, |rec| {
            let (obs, act) = (self.net.obs, self.net.act);
            let (b, sa) = (self.net.rows, obs + act);
            rec.copy_cols(&self.s, Cols::whole(obs), &self.sa, Cols::at(sa, 0), b, obs)?;
            rec.copy_cols(&self.a, Cols::whole(act), &self.sa, Cols::at(sa, obs), b, act)?;
            let kl_scale = 1.0 / (b * self.net.latent) as f32;
            let slots = LossSlots { recon: 0, kl: 1, kl_scale, count: NO_SLOT };
            self.net.record_step(rec, &self.sa, &self.s, &self.a, &self.eps, &self.acc, slots)
        });
        self.plan = plan;
        recorded?;
        rec.submit();
        Ok(())
    }

    /// The losses summed since the last call.
    pub(super) fn take_loss(&mut self) -> Result<CvaeLoss, GpuError> {
        let v = self.gpu.take(&self.acc)?;
        Ok(CvaeLoss { recon: f64::from(v[0]), kl: f64::from(v[1]) })
    }

    /// Reads the network and Adam's state back into `vae` and `adam`.
    pub(super) fn read(&self, vae: &mut Cvae, adam: &mut Adam) -> Result<(), GpuError> {
        self.net.read(&self.gpu, vae, adam)
    }
}
