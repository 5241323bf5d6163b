//! What the learners' GPU steps share (`--features gpu`): the twin critics' update and the read
//! back of device networks into their host copies.

use crate::error::{Error, Result as CariResult};
use crate::nn::Adam;
use crate::nn::gpu::{Acts, Gpu, GpuError, GpuNet, LossTerm, NO_SLOT, Recorder, Tensor};
use crate::nn::mlp::Mlp;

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
pub(crate) fn take_sums(
    g: &Gpu,
    acc: &Tensor,
    steps: &mut usize,
    learner: &str,
    names: &[&str],
) -> CariResult<Vec<f32>> {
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
