//! Dense networks on the device. [`GpuNet`] holds a stack of layers' weights (and, when it
//! trains, their gradients and Adam moments) in device memory; [`Acts`] holds one forward pass's
//! activations for a fixed number of rows, so one net can run at several batch sizes (BCQ's
//! critics at 100 rows for their update and at 1000 for the target). Forward, backward (weight
//! gradients, input gradient or both), Adam and Polyak averaging are recorded into the caller's
//! [`Recorder`], so a learner's whole step is one submission with no host round trip.
//!
//! [`GpuMlp`] is the simplest user: an [`Mlp`] regressed with MSE, one step per call. Each
//! operation is the CPU's arithmetic ([`crate::nn::dense::Dense::backward`],
//! [`crate::nn::Adam::step`], [`Mlp::soft_update`]) with the device's rounding.

use super::{AdamStep, Gemm, Gpu, GpuError, Plan, Recorder, Tensor};
use crate::nn::Adam;
use crate::nn::dense::{Activation, Dense};
use crate::nn::mlp::Mlp;

/// Adam's moments in [`Adam::new`]'s order (each layer's weight, then its bias) and its update
/// count: what moves between a host optimiser and a [`GpuNet`].
#[derive(Debug, Clone, PartialEq)]
pub struct Moments {
    /// First moments.
    pub m: Vec<Vec<f32>>,
    /// Second moments.
    pub v: Vec<Vec<f32>>,
    /// Updates so far.
    pub t: i32,
}

impl Moments {
    /// A copy of `adam`'s state.
    pub fn of(adam: &Adam) -> Self {
        let (m, v, t) = adam.state();
        Moments { m: m.to_vec(), v: v.to_vec(), t }
    }
}

/// Gradient and Adam moments of one trainable layer.
struct Train {
    gw: Tensor,
    gb: Tensor,
    mw: Tensor,
    mb: Tensor,
    vw: Tensor,
    vb: Tensor,
}

struct Layer {
    inp: usize,
    out: usize,
    act: Activation,
    w: Tensor,
    b: Tensor,
    train: Option<Train>,
}

/// A stack of dense layers in device memory. Made by [`GpuNet::frozen`] (weights only: a
/// target network, moved by [`GpuNet::record_soft_update`]) or [`GpuNet::trainable`]
/// (gradients and Adam moments as well); [`GpuNet::members`] holds several nets of one shape
/// side by side (an ensemble), each layer's weights `[members, in, out]`, so one batched GEMM
/// runs every member's layer and one dispatch its activation and Adam update.
pub struct GpuNet {
    layers: Vec<Layer>,
    /// Nets stacked (1 but for an ensemble).
    members: usize,
    lr: f32,
    /// Adam updates so far (its bias corrections need the count; kept on the host).
    t: i32,
    /// Adam's step constants of the update being recorded (`[step, eps]`).
    consts: Tensor,
}

/// One forward pass's activations of a [`GpuNet`] at `rows` rows, and the input gradients of
/// its backward pass.
pub struct Acts {
    rows: usize,
    /// Each layer's output (after its activation), `[rows, out]`.
    z: Vec<Tensor>,
    /// act′ at each layer's pre-activation, `[rows, out]`.
    deriv: Vec<Tensor>,
    /// The gradient at each layer's input, `[rows, inp]` (the first one only when asked for).
    dx: Vec<Tensor>,
}

impl Acts {
    /// Rows of the pass.
    pub fn rows(&self) -> usize {
        self.rows
    }
    /// The last recorded forward pass's output, `[rows, out]`.
    pub fn output(&self) -> &Tensor {
        self.z.last().expect("a net has layers")
    }
    /// The gradient at the input of the last backward pass recorded with `need_dx`,
    /// `[rows, in]`.
    pub fn input_grad(&self) -> &Tensor {
        &self.dx[0]
    }
}

fn shape_err(op: &'static str, msg: String) -> GpuError {
    GpuError::Shape { op, msg }
}

impl GpuNet {
    /// `layers` uploaded without training state.
    pub fn frozen(gpu: &Gpu, layers: &[Dense]) -> Result<Self, GpuError> {
        Self::build(gpu, &[layers], None)
    }

    /// `layers` uploaded with Adam's state `adam` and learning rate `lr`.
    pub fn trainable(gpu: &Gpu, layers: &[Dense], adam: &Moments, lr: f32) -> Result<Self, GpuError> {
        let sizes: Vec<usize> = layers.iter().flat_map(|l| [l.w.len(), l.b.len()]).collect();
        let fits = |x: &[Vec<f32>]| x.len() == sizes.len() && x.iter().zip(&sizes).all(|(b, n)| b.len() == *n);
        if !fits(&adam.m) || !fits(&adam.v) {
            return Err(shape_err(
                "GpuNet::trainable",
                format!("Adam's moments do not match the parameter sizes {sizes:?} of a {}-layer net", layers.len()),
            ));
        }
        Self::members(gpu, &[layers], std::slice::from_ref(adam), lr)
    }

    /// Nets of one shape (`nets[i]`: member i's layers, `adams[i]` its Adam state; one update
    /// count for all) stacked side by side, trained together.
    pub fn members(gpu: &Gpu, nets: &[&[Dense]], adams: &[Moments], lr: f32) -> Result<Self, GpuError> {
        let Some(first) = adams.first() else {
            return Err(shape_err("GpuNet::members", "no member".into()));
        };
        if adams.len() != nets.len() || adams.iter().any(|a| a.t != first.t) {
            return Err(shape_err(
                "GpuNet::members",
                format!("{} nets, {} optimisers (they must agree, with one update count)", nets.len(), adams.len()),
            ));
        }
        let mut net = Self::build(gpu, nets, Some(adams))?;
        net.lr = lr;
        net.t = first.t;
        Ok(net)
    }

    /// [`GpuNet::trainable`] from an [`Mlp`] and its optimiser.
    pub fn from_mlp(gpu: &Gpu, net: &Mlp, adam: &Adam) -> Result<Self, GpuError> {
        Self::trainable(gpu, &net.layers, &Moments::of(adam), adam.lr)
    }

    fn build(gpu: &Gpu, nets: &[&[Dense]], adams: Option<&[Moments]>) -> Result<Self, GpuError> {
        let first = nets.first().copied().unwrap_or(&[]);
        let same = |a: &Dense, b: &Dense| a.inp == b.inp && a.out == b.out && a.act == b.act;
        if nets.iter().any(|n| n.len() != first.len() || n.iter().zip(first).any(|(a, b)| !same(a, b))) {
            return Err(shape_err("GpuNet", "stacked members differ in shape".into()));
        }
        // Member after member: layer k's `[members, ·]` buffers.
        fn cat<'a>(n: usize, f: impl Fn(usize) -> &'a [f32]) -> Vec<f32> {
            (0..n).flat_map(f).copied().collect()
        }
        let n = nets.len();
        let layers = first
            .iter()
            .enumerate()
            .map(|(k, l)| {
                let train = match adams {
                    None => None,
                    Some(a) => Some(Train {
                        gw: gpu.zeros(nets.len() * l.w.len())?,
                        gb: gpu.zeros(nets.len() * l.b.len())?,
                        mw: gpu.upload(&cat(n, |i| &a[i].m[2 * k]))?,
                        mb: gpu.upload(&cat(n, |i| &a[i].m[2 * k + 1]))?,
                        vw: gpu.upload(&cat(n, |i| &a[i].v[2 * k]))?,
                        vb: gpu.upload(&cat(n, |i| &a[i].v[2 * k + 1]))?,
                    }),
                };
                let (w, b) = (cat(n, |i| &nets[i][k].w), cat(n, |i| &nets[i][k].b));
                Ok(Layer { inp: l.inp, out: l.out, act: l.act, w: gpu.upload(&w)?, b: gpu.upload(&b)?, train })
            })
            .collect::<Result<Vec<_>, GpuError>>()?;
        if layers.is_empty() {
            return Err(shape_err("GpuNet", "a net needs at least one layer".into()));
        }
        Ok(GpuNet { layers, members: nets.len(), lr: 0.0, t: 0, consts: gpu.zeros(2)? })
    }

    /// Input width.
    pub fn inp(&self) -> usize {
        self.layers[0].inp
    }
    /// Output width.
    pub fn out(&self) -> usize {
        self.layers.last().expect("layers").out
    }
    /// Adam updates recorded so far.
    pub fn updates(&self) -> i32 {
        self.t
    }
    /// Adam's learning rate from the next [`GpuNet::record_adam_consts`] on (a schedule, such as
    /// IQL's cosine decay of its actor's).
    pub fn set_lr(&mut self, lr: f32) {
        self.lr = lr;
    }

    /// Activation buffers for passes of `rows` rows (per member: a stacked net's passes take
    /// `[members, rows, in]` and give `[members, rows, out]`).
    pub fn acts(&self, gpu: &Gpu, rows: usize) -> Result<Acts, GpuError> {
        let mut a = Acts { rows, z: Vec::new(), deriv: Vec::new(), dx: Vec::new() };
        let k = self.members;
        for l in &self.layers {
            a.z.push(gpu.zeros(k * rows * l.out)?);
            a.deriv.push(gpu.zeros(k * rows * l.out)?);
            a.dx.push(gpu.zeros(k * rows * l.inp)?);
        }
        Ok(a)
    }

    fn check_acts(&self, op: &'static str, acts: &Acts) -> Result<(), GpuError> {
        let ok = acts.z.len() == self.layers.len()
            && self.layers.iter().zip(&acts.z).all(|(l, z)| z.len() == self.members * acts.rows * l.out);
        if !ok {
            return Err(shape_err(op, "activation buffers made for another net".into()));
        }
        Ok(())
    }

    /// Records the forward pass of `x` (`[rows, in]`, per member) into `acts`.
    pub fn record_forward(&self, rec: &mut Recorder, acts: &Acts, x: &Tensor) -> Result<(), GpuError> {
        self.check_acts("GpuNet::forward", acts)?;
        let (rows, k) = (acts.rows, self.members);
        for (i, l) in self.layers.iter().enumerate() {
            let input = if i == 0 { x } else { &acts.z[i - 1] };
            rec.gemm(Gemm { batch: k, ..Gemm::new(rows, l.inp, l.out) }, input, &l.w, &acts.z[i], Some(&l.b))?;
            rec.act_forward(l.act, &acts.z[i], &acts.deriv[i], k * rows * l.out)?;
        }
        Ok(())
    }

    /// Records the backward pass of the forward pass last recorded into `acts` on input `x`,
    /// for the output gradient `dout` (`[rows, out]`, **overwritten**: it becomes the
    /// pre-activation gradient). With `grads` the weight gradients are written (overwritten,
    /// not added: one backward pass per update); with `need_dx` the input gradient lands in
    /// [`Acts::input_grad`].
    pub fn record_backward(
        &self,
        rec: &mut Recorder,
        acts: &Acts,
        x: &Tensor,
        dout: &Tensor,
        grads: bool,
        need_dx: bool,
    ) -> Result<(), GpuError> {
        const OP: &str = "GpuNet::backward";
        self.check_acts(OP, acts)?;
        let (rows, k) = (acts.rows, self.members);
        for i in (0..self.layers.len()).rev() {
            let l = &self.layers[i];
            let dz = if i + 1 == self.layers.len() { dout } else { &acts.dx[i + 1] };
            if l.act != Activation::Linear {
                rec.act_backward(dz, &acts.deriv[i], k * rows * l.out)?;
            }
            if grads {
                let t = l.train.as_ref().ok_or_else(|| shape_err(OP, "weight gradients of a frozen net".into()))?;
                let input = if i == 0 { x } else { &acts.z[i - 1] };
                rec.gemm(Gemm { at: true, batch: k, ..Gemm::new(l.inp, rows, l.out) }, input, dz, &t.gw, None)?;
                rec.col_sums(dz, k, rows, l.out, &t.gb, false)?;
            }
            if i > 0 || need_dx {
                let g = Gemm { bt: true, batch: k, ..Gemm::new(rows, l.out, l.inp) };
                rec.gemm(g, dz, &l.w, &acts.dx[i], None)?;
            }
        }
        Ok(())
    }

    /// Records one Adam update of every parameter from the gradients last recorded. The step
    /// constants are written into the stream just before it, so a [`Plan`] that holds this
    /// update replays correctly only through [`GpuNet::record_adam_consts`] (see there).
    pub fn record_adam(&mut self, rec: &mut Recorder) -> Result<(), GpuError> {
        self.record_adam_consts(rec)?;
        self.record_adam_ops(rec)
    }

    /// Writes the constants of the next update into the stream and counts it: what a replayed
    /// [`Plan`] holding [`GpuNet::record_adam_ops`] needs before it.
    pub fn record_adam_consts(&mut self, rec: &mut Recorder) -> Result<(), GpuError> {
        let s = AdamStep::at(self.lr, self.t + 1);
        rec.write(&self.consts, &[s.step, s.eps])?;
        self.t += 1;
        Ok(())
    }

    /// The Adam update's dispatches alone, reading the constants [`GpuNet::record_adam_consts`]
    /// wrote.
    pub fn record_adam_ops(&self, rec: &mut Recorder) -> Result<(), GpuError> {
        let k = self.members;
        for l in &self.layers {
            let t = l.train.as_ref().ok_or_else(|| shape_err("GpuNet::adam", "Adam on a frozen net".into()))?;
            rec.adam_with(&self.consts, &l.w, &t.gw, &t.mw, &t.vw, k * l.inp * l.out)?;
            rec.adam_with(&self.consts, &l.b, &t.gb, &t.mb, &t.vb, k * l.out)?;
        }
        Ok(())
    }

    /// L2 weight decay on every layer's weights (not biases), MOPO's `wd·½‖W‖²`: adds `wd·W` to
    /// the weight gradients the last backward pass wrote, and `Σ ½·wd·W²` to `acc[slot]`. One
    /// rate per layer.
    pub fn record_weight_decay(
        &self,
        rec: &mut Recorder,
        rates: &[f32],
        acc: &Tensor,
        slot: usize,
    ) -> Result<(), GpuError> {
        const OP: &str = "GpuNet::weight_decay";
        if rates.len() != self.layers.len() {
            return Err(shape_err(OP, format!("{} rates for {} layers", rates.len(), self.layers.len())));
        }
        for (l, wd) in self.layers.iter().zip(rates) {
            let t = l.train.as_ref().ok_or_else(|| shape_err(OP, "decay on a frozen net".into()))?;
            let n = self.members * l.inp * l.out;
            rec.loss_sum(super::LossTerm::Square, &l.w, None, acc, n, slot, super::NO_SLOT, 0.5 * wd)?;
            rec.axpy(&t.gw, *wd, &l.w, n)?;
        }
        Ok(())
    }

    /// Polyak averaging towards `src` (same shape): θ ← τ·θ_src + (1 − τ)·θ, as
    /// [`Mlp::soft_update`].
    pub fn record_soft_update(&self, rec: &mut Recorder, src: &GpuNet, tau: f32) -> Result<(), GpuError> {
        if src.layers.len() != self.layers.len()
            || src.members != self.members
            || src.layers.iter().zip(&self.layers).any(|(a, b)| a.inp != b.inp || a.out != b.out)
        {
            return Err(shape_err("GpuNet::soft_update", "source and target nets differ in shape".into()));
        }
        let k = self.members;
        for (t, s) in self.layers.iter().zip(&src.layers) {
            rec.lerp(&t.w, &s.w, tau, k * t.inp * t.out)?;
            rec.lerp(&t.b, &s.b, tau, k * t.out)?;
        }
        Ok(())
    }

    /// Reads the weights back into `layers` (shaped as the ones this was made from).
    pub fn read_weights(&self, gpu: &Gpu, layers: &mut [Dense]) -> Result<(), GpuError> {
        self.read_members(gpu, &mut [layers])
    }

    /// Reads every stacked member's weights back into `nets` (member i's layers in `nets[i]`).
    pub fn read_members(&self, gpu: &Gpu, nets: &mut [&mut [Dense]]) -> Result<(), GpuError> {
        if nets.len() != self.members || nets.iter().any(|n| n.len() != self.layers.len()) {
            return Err(shape_err(
                "GpuNet::read_weights",
                format!("{} members of {} layers into {} nets", self.members, self.layers.len(), nets.len()),
            ));
        }
        for (k, g) in self.layers.iter().enumerate() {
            let (w, b) = (gpu.download(&g.w)?, gpu.download(&g.b)?);
            for (net, (w, b)) in nets.iter_mut().zip(w.chunks(g.inp * g.out).zip(b.chunks(g.out))) {
                (net[k].w, net[k].b) = (w.to_vec(), b.to_vec());
            }
        }
        Ok(())
    }

    /// Reads Adam's moments back, in [`Adam::new`]'s order, with the update count.
    pub fn read_moments(&self, gpu: &Gpu) -> Result<Moments, GpuError> {
        if self.members != 1 {
            return Err(shape_err("GpuNet::read_moments", format!("{} stacked members", self.members)));
        }
        Ok(self.read_member_moments(gpu)?.remove(0))
    }

    /// Each stacked member's Adam moments, in [`Adam::new`]'s order, with the update count.
    pub fn read_member_moments(&self, gpu: &Gpu) -> Result<Vec<Moments>, GpuError> {
        let mut out: Vec<Moments> =
            (0..self.members).map(|_| Moments { m: Vec::new(), v: Vec::new(), t: self.t }).collect();
        for l in &self.layers {
            let t = l.train.as_ref().ok_or_else(|| shape_err("GpuNet::read_moments", "a frozen net".into()))?;
            let (nw, nb) = (l.inp * l.out, l.out);
            let (mw, mb, vw, vb) =
                (gpu.download(&t.mw)?, gpu.download(&t.mb)?, gpu.download(&t.vw)?, gpu.download(&t.vb)?);
            for (i, o) in out.iter_mut().enumerate() {
                o.m.extend([mw[i * nw..(i + 1) * nw].to_vec(), mb[i * nb..(i + 1) * nb].to_vec()]);
                o.v.extend([vw[i * nw..(i + 1) * nw].to_vec(), vb[i * nb..(i + 1) * nb].to_vec()]);
            }
        }
        Ok(out)
    }

    /// Reads weights and optimiser state back into `net` and `adam`.
    pub fn read_mlp(&self, gpu: &Gpu, net: &mut Mlp, adam: &mut Adam) -> Result<(), GpuError> {
        self.read_weights(gpu, &mut net.layers)?;
        let Moments { m, v, t } = self.read_moments(gpu)?;
        adam.set_state(m, v, t).map_err(|msg| shape_err("GpuNet::read_mlp", msg))
    }
}

/// `[h, l]` + `[h, l]` → `[h, 2l]`, row by row: two heads on the same input as one layer
/// (their weights, or their moments).
pub fn fuse_cols(a: &[f32], b: &[f32], l: usize) -> Vec<f32> {
    a.chunks(l).zip(b.chunks(l)).flat_map(|(x, y)| x.iter().chain(y).copied()).collect()
}

/// The inverse of [`fuse_cols`].
pub fn split_cols(f: &[f32], l: usize) -> (Vec<f32>, Vec<f32>) {
    let (mut a, mut b) = (Vec::with_capacity(f.len() / 2), Vec::with_capacity(f.len() / 2));
    for row in f.chunks(2 * l) {
        a.extend_from_slice(&row[..l]);
        b.extend_from_slice(&row[l..]);
    }
    (a, b)
}

/// An [`Mlp`] on the device regressed with MSE, for batches of a fixed number of rows.
pub struct GpuMlp {
    net: GpuNet,
    acts: Acts,
    dout: Tensor,
    /// The MSE step as recorded the first time, with the input, target and loss tensors it
    /// reads: replayed while they are the same.
    plan: Option<(Plan, [Option<wgpu::Buffer>; 3])>,
}

impl GpuMlp {
    /// Uploads `net` with fresh Adam moments at learning rate `lr`, for batches of `rows` rows.
    pub fn new(gpu: &Gpu, net: &Mlp, lr: f32, rows: usize) -> Result<Self, GpuError> {
        Self::with_state(gpu, net, &Adam::new(lr, &net.sizes()), rows)
    }

    /// Uploads `net` with `adam`'s moments, step count and learning rate: a training state
    /// (a resumed run, or a host copy restored from a checkpoint) continued on the device.
    pub fn with_state(gpu: &Gpu, net: &Mlp, adam: &Adam, rows: usize) -> Result<Self, GpuError> {
        let dev = GpuNet::from_mlp(gpu, net, adam)?;
        let acts = dev.acts(gpu, rows)?;
        Ok(GpuMlp { dout: gpu.zeros(rows * dev.out())?, net: dev, acts, plan: None })
    }

    /// Reads the weights, Adam's moments and step count back into `net` and `adam` (shaped as
    /// the ones this was made from): what a checkpoint or an evaluation on the host needs.
    pub fn read_state(&self, gpu: &Gpu, net: &mut Mlp, adam: &mut Adam) -> Result<(), GpuError> {
        self.net.read_mlp(gpu, net, adam)
    }

    /// Rows per batch.
    pub fn rows(&self) -> usize {
        self.acts.rows
    }

    /// Records the forward pass of `x` (`[rows, in]`); [`GpuMlp::output`] then holds the result.
    pub fn record_forward(&self, rec: &mut Recorder, x: &Tensor) -> Result<(), GpuError> {
        self.net.record_forward(rec, &self.acts, x)
    }

    /// The last recorded forward pass's output, `[rows, out]`.
    pub fn output(&self) -> &Tensor {
        self.acts.output()
    }

    /// Records one MSE regression step on (`x`, `y`): forward, `2·(p − y)/len`, backward, Adam;
    /// with `loss`, the step's MSE is added to `loss[0]` and counted in `loss[1]`
    /// ([`Recorder::mse_loss`]). The first step on a set of tensors is recorded op by op and
    /// kept as a [`Plan`]; later steps on the same ones replay it after writing this update's
    /// Adam constants, so a step's host cost is its encoding alone.
    pub fn record_mse_step(
        &mut self,
        rec: &mut Recorder,
        x: &Tensor,
        y: &Tensor,
        loss: Option<&Tensor>,
    ) -> Result<(), GpuError> {
        self.net.record_adam_consts(rec)?;
        let key = [Some(x.buf.clone()), Some(y.buf.clone()), loss.map(|t| t.buf.clone())];
        if let Some((plan, k)) = &self.plan
            && *k == key
        {
            rec.replay(plan);
            return Ok(());
        }
        let from = rec.len();
        let len = self.acts.rows * self.net.out();
        self.net.record_forward(rec, &self.acts, x)?;
        if let Some(acc) = loss {
            rec.mse_loss(self.acts.output(), y, acc, len)?;
        }
        rec.mse_grad(self.acts.output(), y, &self.dout, len)?;
        self.net.record_backward(rec, &self.acts, x, &self.dout, true, false)?;
        self.net.record_adam_ops(rec)?;
        self.plan = Some((rec.plan_since(from), key));
        Ok(())
    }

    /// The weights, read back into a copy of `like` (the net this one was made from).
    pub fn download(&self, gpu: &Gpu, like: &Mlp) -> Result<Mlp, GpuError> {
        let mut net = like.clone();
        self.net.read_weights(gpu, &mut net.layers)?;
        Ok(net)
    }
}
