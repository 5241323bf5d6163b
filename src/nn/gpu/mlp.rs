//! [`Mlp`] on the device: its weights, Adam moments and activations live in device memory, and
//! one MSE training step (forward, loss gradient, backward, Adam on every layer) is recorded
//! into the caller's [`Recorder`], so a step is part of one submission with no host round trip.
//! The same arithmetic as [`Mlp::mse_step`] with one shard; it differs from the CPU's only by
//! the device's rounding (the tests bound how much).

use super::{AdamStep, Gemm, Gpu, GpuError, Plan, Recorder, Tensor};
use crate::nn::Adam;
use crate::nn::dense::Activation;
use crate::nn::mlp::Mlp;

struct Layer {
    inp: usize,
    out: usize,
    act: Activation,
    w: Tensor,
    b: Tensor,
    gw: Tensor,
    gb: Tensor,
    /// Adam's first and second moments of `w` and `b`.
    mw: Tensor,
    mb: Tensor,
    vw: Tensor,
    vb: Tensor,
    /// The layer's output (after its activation), `[rows, out]`.
    z: Tensor,
    /// act′ at the pre-activation, `[rows, out]`.
    deriv: Tensor,
    /// Gradient at the layer's input, `[rows, inp]` (unused for the first layer).
    dx: Tensor,
}

/// An [`Mlp`] on the device, for batches of a fixed number of rows.
pub struct GpuMlp {
    layers: Vec<Layer>,
    rows: usize,
    lr: f32,
    /// Adam updates so far (its bias corrections need the count; kept on the host).
    t: i32,
    dout: Tensor,
    /// Adam's step constants of the update being recorded, written into the stream before it.
    consts: Tensor,
    /// The MSE step as recorded the first time, with the input and target tensors it reads:
    /// replayed while they are the same.
    plan: Option<(Plan, wgpu::Buffer, wgpu::Buffer)>,
}

impl GpuMlp {
    /// Uploads `net` with fresh Adam moments at learning rate `lr`, for batches of `rows` rows.
    pub fn new(gpu: &Gpu, net: &Mlp, lr: f32, rows: usize) -> Result<Self, GpuError> {
        let layers = net
            .layers
            .iter()
            .map(|l| {
                Ok(Layer {
                    inp: l.inp,
                    out: l.out,
                    act: l.act,
                    w: gpu.upload(&l.w)?,
                    b: gpu.upload(&l.b)?,
                    gw: gpu.zeros(l.w.len())?,
                    gb: gpu.zeros(l.b.len())?,
                    mw: gpu.zeros(l.w.len())?,
                    mb: gpu.zeros(l.b.len())?,
                    vw: gpu.zeros(l.w.len())?,
                    vb: gpu.zeros(l.b.len())?,
                    z: gpu.zeros(rows * l.out)?,
                    deriv: gpu.zeros(rows * l.out)?,
                    dx: gpu.zeros(rows * l.inp)?,
                })
            })
            .collect::<Result<Vec<_>, GpuError>>()?;
        Ok(GpuMlp { layers, rows, lr, t: 0, dout: gpu.zeros(rows * net.out())?, consts: gpu.zeros(2)?, plan: None })
    }

    /// Uploads `net` with `adam`'s moments, step count and learning rate: a training state
    /// (a resumed run, or a host copy restored from a checkpoint) continued on the device.
    pub fn with_state(gpu: &Gpu, net: &Mlp, adam: &Adam, rows: usize) -> Result<Self, GpuError> {
        let (m, v, t) = adam.state();
        if m.len() != 2 * net.layers.len() {
            return Err(GpuError::Shape {
                op: "GpuMlp::with_state",
                msg: format!("Adam holds {} buffers for a {}-layer net", m.len(), net.layers.len()),
            });
        }
        let mut dev = GpuMlp::new(gpu, net, adam.lr, rows)?;
        for (k, l) in dev.layers.iter().enumerate() {
            gpu.write(&l.mw, &m[2 * k])?;
            gpu.write(&l.mb, &m[2 * k + 1])?;
            gpu.write(&l.vw, &v[2 * k])?;
            gpu.write(&l.vb, &v[2 * k + 1])?;
        }
        dev.t = t;
        Ok(dev)
    }

    /// Reads the weights, Adam's moments and step count back into `net` and `adam` (shaped as
    /// the ones this was made from): what a checkpoint or an evaluation on the host needs.
    pub fn read_state(&self, gpu: &Gpu, net: &mut Mlp, adam: &mut Adam) -> Result<(), GpuError> {
        let (mut m, mut v) = (Vec::new(), Vec::new());
        for (c, g) in net.layers.iter_mut().zip(&self.layers) {
            c.w = gpu.download(&g.w)?;
            c.b = gpu.download(&g.b)?;
            m.extend([gpu.download(&g.mw)?, gpu.download(&g.mb)?]);
            v.extend([gpu.download(&g.vw)?, gpu.download(&g.vb)?]);
        }
        adam.set_state(m, v, self.t).map_err(|msg| GpuError::Shape { op: "GpuMlp::read_state", msg })
    }

    /// Rows per batch.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Records the forward pass of `x` (`[rows, in]`); [`GpuMlp::output`] then holds the result.
    pub fn record_forward(&self, rec: &mut Recorder, x: &Tensor) -> Result<(), GpuError> {
        let rows = self.rows;
        for (i, l) in self.layers.iter().enumerate() {
            let input = if i == 0 { x } else { &self.layers[i - 1].z };
            rec.gemm(Gemm::new(rows, l.inp, l.out), input, &l.w, &l.z, Some(&l.b))?;
            rec.act_forward(l.act, &l.z, &l.deriv, rows * l.out)?;
        }
        Ok(())
    }

    /// The last recorded forward pass's output, `[rows, out]`.
    pub fn output(&self) -> &Tensor {
        &self.layers.last().expect("an Mlp has layers").z
    }

    /// Records one MSE regression step on (`x`, `y`): forward, `2·(p − y)/len`, backward, Adam.
    /// The first step on a pair of tensors is recorded op by op and kept as a [`Plan`]; later
    /// steps on the same pair replay it after writing this update's Adam constants, so a
    /// step's host cost is its encoding alone.
    pub fn record_mse_step(&mut self, rec: &mut Recorder, x: &Tensor, y: &Tensor) -> Result<(), GpuError> {
        let s = AdamStep::at(self.lr, self.t + 1);
        rec.write(&self.consts, &[s.step, s.eps])?;
        if let Some((plan, px, py)) = &self.plan
            && *px == x.buf
            && *py == y.buf
        {
            rec.replay(plan);
            self.t += 1;
            return Ok(());
        }
        let from = rec.len();
        let rows = self.rows;
        self.record_forward(rec, x)?;
        let out = self.layers.last().expect("layers").out;
        rec.mse_grad(self.output(), y, &self.dout, rows * out)?;
        for i in (0..self.layers.len()).rev() {
            let l = &self.layers[i];
            let dz = if i + 1 == self.layers.len() { &self.dout } else { &self.layers[i + 1].dx };
            if l.act != Activation::Linear {
                rec.act_backward(dz, &l.deriv, rows * l.out)?;
            }
            let input = if i == 0 { x } else { &self.layers[i - 1].z };
            rec.gemm(Gemm { at: true, ..Gemm::new(l.inp, rows, l.out) }, input, dz, &l.gw, None)?;
            rec.col_sum(dz, rows, l.out, &l.gb, false)?;
            if i > 0 {
                rec.gemm(Gemm { bt: true, ..Gemm::new(rows, l.out, l.inp) }, dz, &l.w, &l.dx, None)?;
            }
        }
        for l in &self.layers {
            rec.adam_with(&self.consts, &l.w, &l.gw, &l.mw, &l.vw, l.inp * l.out)?;
            rec.adam_with(&self.consts, &l.b, &l.gb, &l.mb, &l.vb, l.out)?;
        }
        self.plan = Some((rec.plan_since(from), x.buf.clone(), y.buf.clone()));
        self.t += 1;
        Ok(())
    }

    /// The weights, read back into a copy of `like` (the net this one was made from).
    pub fn download(&self, gpu: &Gpu, like: &Mlp) -> Result<Mlp, GpuError> {
        let mut net = like.clone();
        for (c, g) in net.layers.iter_mut().zip(&self.layers) {
            c.w = gpu.download(&g.w)?;
            c.b = gpu.download(&g.b)?;
        }
        Ok(net)
    }
}
