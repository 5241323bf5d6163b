//! What the learners' GPU steps share (`--features gpu`): the [`Session`] that holds a
//! learner's device state and runs its recorded step, the twin critics' update and the read
//! back of device networks into their host copies.

use crate::error::{Error, Result as CariResult};
use crate::nn::Adam;
use crate::nn::gpu::{Acts, Gpu, GpuError, GpuNet, LossTerm, NO_SLOT, Plan, Recorder, Tensor};
use crate::nn::mlp::Mlp;

/// A device error as the learner's: "td3bc on the GPU: …".
pub(crate) fn on_gpu(learner: &'static str) -> impl Fn(GpuError) -> Error + Copy {
    move |e| Error::Invalid(format!("{learner} on the GPU: {e}"))
}

/// A learner's training state on a GPU, the skeleton BCQ, TD3+BC, IQL and SAC share: the
/// device networks `N`, uploaded from the host copy before the first step after it changed;
/// each kind of step as recorded the first time and replayed since; the loss sums on the
/// device and how many steps they hold, read at a sync.
pub(crate) struct Session<N> {
    gpu: Gpu,
    /// `None` when the host copy is newer (a fresh learner, or after `take`).
    nets: Option<N>,
    /// One recorded step per kind (TD3+BC's with and without the actor). A plan reads `nets`'
    /// buffers, so it goes with them.
    plans: Vec<Option<Plan>>,
    acc: Tensor,
    unsynced: usize,
    learner: &'static str,
}

impl<N> std::fmt::Debug for Session<N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Session({} on {:?}, {} steps unsynced)", self.learner, self.gpu.info(), self.unsynced)
    }
}

impl<N> Session<N> {
    /// A session with `slots` loss sums; `learner` names it in errors.
    pub(crate) fn new(gpu: Gpu, learner: &'static str, slots: usize) -> CariResult<Self> {
        let acc = gpu.zeros(slots).map_err(on_gpu(learner))?;
        Ok(Session { gpu, nets: None, plans: Vec::new(), acc, unsynced: 0, learner })
    }

    /// This learner's [`on_gpu`].
    pub(crate) fn err(&self) -> impl Fn(GpuError) -> Error + Copy + use<N> {
        on_gpu(self.learner)
    }

    pub(crate) fn gpu(&self) -> &Gpu {
        &self.gpu
    }

    /// The device networks, if the device holds the host copy's.
    pub(crate) fn nets(&self) -> Option<&N> {
        self.nets.as_ref()
    }

    /// The host copy is newer: it is uploaded before the next step, and the steps not yet
    /// synced, which it replaced, are dropped.
    pub(crate) fn invalidate(&mut self) {
        self.nets = None;
        self.plans.clear();
        self.unsynced = 0;
    }

    /// Refuses a batch of `rows` rows where the device buffers hold `batch`.
    pub(crate) fn check_rows(&self, rows: usize, batch: usize) -> CariResult<()> {
        if rows == batch {
            return Ok(());
        }
        Err(Error::Invalid(format!(
            "{} on the GPU: a batch of {rows} rows, the device buffers hold {batch} (batch)",
            self.learner
        )))
    }

    /// The device and its networks, uploaded by `upload` first where the host copy is newer
    /// (the loss sums restart with them).
    pub(crate) fn nets_mut(&mut self, upload: impl FnOnce(&Gpu) -> Result<N, GpuError>) -> CariResult<(&Gpu, &mut N)> {
        if self.nets.is_none() {
            let err = self.err();
            let nets = upload(&self.gpu).map_err(err)?;
            self.gpu.take(&self.acc).map_err(err)?;
            self.nets = Some(nets);
        }
        Ok((&self.gpu, self.nets.as_mut().expect("uploaded above")))
    }

    /// Runs one step of kind `kind` on the uploaded networks: `consts` writes what changes
    /// from step to step (Adam's bias corrections, a learning rate) ahead of the plan, then the
    /// plan `record` made the first time is replayed, all in one submission.
    pub(crate) fn run(
        &mut self,
        kind: usize,
        consts: impl FnOnce(&mut Recorder, &mut N) -> Result<(), GpuError>,
        record: impl FnOnce(&mut Recorder, &N, &Tensor) -> Result<(), GpuError>,
    ) -> CariResult<()> {
        let err = self.err();
        let nets =
            self.nets.as_mut().ok_or_else(|| err(GpuError::Shape { op: "step", msg: "no nets uploaded".into() }))?;
        let mut rec = self.gpu.record();
        consts(&mut rec, nets).map_err(err)?;
        if self.plans.len() <= kind {
            self.plans.resize_with(kind + 1, || None);
        }
        let (nets, acc) = (&*nets, &self.acc);
        rec.replay_or_record(&mut self.plans[kind], |rec| record(rec, nets, acc)).map_err(err)?;
        rec.submit();
        self.unsynced += 1;
        Ok(())
    }

    /// The device and its networks when steps ran since the last sync; `None` when none did.
    pub(crate) fn unsynced(&self) -> Option<(&Gpu, &N)> {
        if self.unsynced == 0 {
            return None;
        }
        self.nets.as_ref().map(|n| (&self.gpu, n))
    }

    /// Reads and zeroes the loss sums of the steps since the last sync: a non-finite sum is
    /// divergence, reported with the first sums by `names`.
    pub(crate) fn take_sums(&mut self, names: &[&str]) -> CariResult<Vec<f32>> {
        take_sums(&self.gpu, &self.acc, &mut self.unsynced, self.learner, names)
    }

    /// Reads the sums as they stand (SAC's step overwrites them: its last step's statistics)
    /// and counts the steps as synced.
    pub(crate) fn last_sums(&mut self) -> CariResult<Vec<f32>> {
        self.unsynced = 0;
        self.gpu.download(&self.acc).map_err(self.err())
    }
}

/// Writes the host's per-step inputs into their device tensors.
pub(crate) fn write_all(g: &Gpu, inputs: &[(&Tensor, &[f32])]) -> Result<(), GpuError> {
    inputs.iter().try_for_each(|(t, v)| g.write(t, v))
}

/// Where [`record_twin_critics`] adds its losses: both critics' MSE into `loss`, Q1's mean into
/// `q_mean` (if any), and a step into `count` ([`NO_SLOT`]: none).
pub(crate) struct CriticSlots {
    pub loss: usize,
    pub q_mean: Option<usize>,
    pub count: usize,
}

/// Both critics' MSE steps towards `y` on `x` (`rows` rows), one after the other, as
/// [`super::critic_step`] twice: forward into `acts`, loss sums, `2·(q − y)/rows` into `dq`,
/// backward, Adam (its constants written before the plan).
#[allow(clippy::too_many_arguments)]
pub(crate) fn record_twin_critics(
    rec: &mut Recorder,
    critics: [&GpuNet; 2],
    acts: &Acts,
    x: &Tensor,
    y: &Tensor,
    dq: &Tensor,
    acc: &Tensor,
    slots: &CriticSlots,
    rows: usize,
) -> Result<(), GpuError> {
    let scale = 1.0 / rows as f32;
    for (k, q) in critics.into_iter().enumerate() {
        q.record_forward(rec, acts, x)?;
        let out = acts.output();
        // The step count goes with the first sum of the first critic.
        let count = if k == 0 { slots.count } else { NO_SLOT };
        match slots.q_mean {
            Some(slot) if k == 0 => {
                rec.loss_sum(LossTerm::Value, out, None, acc, rows, slot, count, scale)?;
                rec.loss_sum(LossTerm::SquaredError, out, Some(y), acc, rows, slots.loss, NO_SLOT, scale)?;
            }
            _ => rec.loss_sum(LossTerm::SquaredError, out, Some(y), acc, rows, slots.loss, count, scale)?,
        }
        rec.mse_grad(out, y, dq, rows)?;
        q.record_backward(rec, acts, x, dq, true, false)?;
        q.record_adam_ops(rec)?;
    }
    Ok(())
}

/// Reads device nets back into their host copies, with the optimiser's state where one trains.
pub(crate) fn read_back(
    g: &crate::nn::gpu::Gpu,
    nets: Vec<(&GpuNet, &mut Mlp, Option<&mut Adam>)>,
) -> Result<(), GpuError> {
    for (dev, host, adam) in nets {
        match adam {
            Some(a) => dev.read_mlp(g, host, a)?,
            None => dev.read_weights(g, &mut host.layers)?,
        }
    }
    Ok(())
}

/// Reads and zeroes a learner's loss sums `acc` after `*steps` device steps (and resets the
/// count): a non-finite sum is divergence, reported with the first sums by `names`.
fn take_sums(g: &Gpu, acc: &Tensor, steps: &mut usize, learner: &str, names: &[&str]) -> CariResult<Vec<f32>> {
    let sums = g.take(acc).map_err(|e| Error::Invalid(format!("{learner} on the GPU: {e}")))?;
    let n = std::mem::take(steps);
    if sums.iter().any(|v| !v.is_finite()) {
        let named: Vec<String> = names.iter().zip(&sums).map(|(k, v)| format!("{k} {v}")).collect();
        return Err(Error::Diverged(format!("{learner} on the GPU: loss sums {} over {n} steps", named.join(" "))));
    }
    Ok(sums)
}

/// Runs `f` on a learner's device state together with the learner: the state is taken out of
/// its slot for the call (so `f` may borrow the learner whole) and put back whatever `f`
/// returns; `None` when the learner trains on the CPU (an empty slot).
pub(crate) fn with_device<L, D, R>(
    l: &mut L,
    slot: fn(&mut L) -> &mut Option<D>,
    f: impl FnOnce(&mut D, &mut L) -> R,
) -> Option<R> {
    let mut d = slot(l).take()?;
    let r = f(&mut d, l);
    *slot(l) = Some(d);
    Some(r)
}
