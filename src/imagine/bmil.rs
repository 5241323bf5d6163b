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
use crate::rng::Rng;
use rayon::prelude::*;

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
    let parts: Vec<(Transitions, RolloutStats)> = (0..chunks)
        .into_par_iter()
        .map(|k| {
            let (lo, hi) = (k * chunk, ((k + 1) * chunk).min(data.len()));
            let mut rng = Rng::stream(seed, "imagine-bmil", k as u64);
            let steps =
                model.traces(&data.observations[lo * obs_dim..hi * obs_dim], hi - lo, horizon, noise_scale, &mut rng);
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
        })
        .collect();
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::bmil::BmilModelConfig;

    fn data(n: usize) -> Transitions {
        let mut r = Rng::new(2);
        let mut t = Transitions { obs_dim: 3, act_dim: 2, ..Default::default() };
        for i in 0..n {
            t.observations.extend((0..3).map(|_| r.normal() as f32));
            t.next_observations.extend((0..3).map(|_| r.normal() as f32));
            t.actions.extend((0..2).map(|_| r.range(-1.0, 1.0) as f32));
            t.rewards.push(1.0);
            t.terminals.push(false);
            t.timeouts.push(false);
            t.episode.push(0);
            t.step.push(i as u32);
            t.domain.push(if i % 2 == 0 { crate::data::Domain::Target } else { crate::data::Domain::Source });
        }
        t
    }

    #[test]
    fn a_model_for_other_widths_or_no_horizon_is_refused() {
        let d = data(10);
        let m = BackwardModel::new(BmilModelConfig { hidden: 8, ..Default::default() }, 4, 2, 1);
        let e = imagine_bmil(&d, &m, 3, 5, 40.0, 0).unwrap_err().to_string();
        assert!(e.contains("4/2") && e.contains("3/2"), "{e}");
        let m = BackwardModel::new(BmilModelConfig { hidden: 8, ..Default::default() }, 3, 2, 1);
        assert!(imagine_bmil(&d, &m, 0, 5, 40.0, 0).unwrap_err().to_string().contains("horizon"));
    }

    /// Every row starts a trace of the full length; the chunking and the thread count do not
    /// change a value; the action noise follows the scale (0 ⇒ the clamped mean).
    #[test]
    fn one_full_trace_per_row_independent_of_threads() {
        let d = data(250);
        let mut m = BackwardModel::new(BmilModelConfig { hidden: 16, ..Default::default() }, 3, 2, 1);
        // A fresh net's log-variance is ≈ −20 (no noise to see); a trained one sits near log(MSE).
        m.act_net.min_lv = vec![-1.0; 2];
        let run = |threads: usize, scale: f32| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| imagine_bmil(&d, &m, 4, 100, scale, 9).unwrap())
        };
        let (a, st) = run(1, 40.0);
        assert_eq!(a.len(), 250 * 4);
        assert_eq!(st.rollouts, 250);
        assert_eq!(a, run(3, 40.0).0);
        let h = a.horizon.as_ref().unwrap();
        for l in 1..=4u8 {
            assert_eq!(h.iter().filter(|x| **x == l).count(), 250);
        }
        // The first step of every trace ends in its start row's state.
        for (i, _) in h.iter().enumerate().filter(|(_, l)| **l == 1) {
            let e = a.episode[i] as usize;
            assert_eq!(a.next_obs(i), d.obs(e));
            assert_eq!(a.domain[i], d.domain[e]);
        }
        assert!(a.rewards.iter().all(|r| *r == 0.0) && !a.terminals.iter().any(|t| *t));
        let (quiet, _) = run(1, 0.0);
        let (mu, _) = m.act_net.predict(&d.observations[..3], 1);
        let first = (0..quiet.len()).find(|&i| quiet.episode[i] == 0 && h[i] == 1).unwrap();
        let gap = |x: &[f32]| x.iter().zip(&mu).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
        assert!(gap(quiet.action(first)) < 1e-6, "{:?} vs {mu:?}", quiet.action(first));
        assert!(gap(a.action(first)) > 1e-4, "scale 40 adds noise");
    }
}
