//! BMIL's backward traces (jypark0/bmil `src/trainer/bc.py` + `BackwardModel.generate_trace`;
//! research/anchors.md §4): one trace of `horizon` steps from every dataset state (`demos.obs`,
//! `samples_per_start = 1`), sampled by [`BackwardModel::traces`]. Nothing stops a trace (BMIL
//! has no termination function), rewards are 0 and no row is terminal (BMIL marks the first
//! step with its demonstration's `done`, which behaviour cloning never reads). Each row keeps
//! its step as `horizon`, so BC's schedule can use the traces of length ≤ L: BMIL regenerates
//! them at each epoch with the length of that epoch; here they are drawn once.
//!
//! Chunk `k` (start rows `k·chunk …`) draws from the stream (seed, "imagine-bmil", k), so the
//! rows do not depend on the thread count.

use super::{ImaginedRow, RolloutStats, finish_chunk, imagined_table, push_imagined};
use crate::data::Transitions;
use crate::error::{Error, Result};
use crate::models::bmil::BackwardModel;

/// Traces from every row of `data`; returns the rows (rollout by rollout) and their statistics.
pub fn imagine_bmil(
    data: &Transitions,
    model: &BackwardModel,
    horizon: usize,
    chunk: usize,
    noise_scale: f32,
    seed: u64,
) -> Result<(Transitions, RolloutStats)> {
    let (obs_dim, act_dim) = (data.obs_dim, data.act_dim);
    if obs_dim != model.obs_dim || act_dim != model.act_dim {
        return Err(Error::Invalid(format!(
            "imagine (bmil): the model is for obs/act widths {}/{}, the data has {obs_dim}/{act_dim}",
            model.obs_dim, model.act_dim
        )));
    }
    if horizon == 0 || horizon > 255 || chunk == 0 || data.is_empty() {
        return Err(Error::Invalid("imagine (bmil): horizon (1..=255), chunk and the data must be non-empty".into()));
    }
    let chunks = data.len().div_ceil(chunk);
    let pb = crate::progress::bar(chunks as u64, "bmil traces");
    let obs = &data.observations[..data.len() * obs_dim];
    let parts = model.traces_by_chunk(obs, chunk, horizon, noise_scale, seed, "imagine-bmil", |lo, hi, steps| {
        let mut out = imagined_table(obs_dim, act_dim, data.dynamics.is_some());
        let mut st = RolloutStats::empty(hi - lo);
        for (h, (prev, act, later)) in steps.iter().enumerate() {
            for r in 0..hi - lo {
                let s = &prev[r * obs_dim..(r + 1) * obs_dim];
                let row = ImaginedRow {
                    terminal: false,
                    episode: (lo + r) as u32,
                    step: h,
                    domain: data.domain[lo + r],
                    weight: 1.0,
                    dynamics: data.dynamics.as_ref().map(|d| d[lo + r]),
                };
                push_imagined(
                    &mut out,
                    s,
                    &later[r * obs_dim..(r + 1) * obs_dim],
                    &act[r * act_dim..(r + 1) * act_dim],
                    0.0,
                    row,
                );
                st.see(0.0, s);
            }
        }
        pb.inc(1);
        (finish_chunk(out, data), st)
    });
    pb.finish_and_clear();
    let mut out = imagined_table(obs_dim, act_dim, false);
    let mut total = RolloutStats::empty(0);
    for (t, s) in parts {
        out.append_keep_ids(&t)?;
        total.absorb(&s);
    }
    let bad = out.observations.iter().chain(&out.actions).filter(|v| !v.is_finite()).count();
    if bad > 0 {
        return Err(Error::Diverged(format!("imagine (bmil): {bad} non-finite values in the traces")));
    }
    total.rows = out.len();
    Ok((out, total))
}
