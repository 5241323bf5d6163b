use cari::models::bmil::*;
use cari::rng::Rng;
use std::collections::BTreeMap;

/// The loss gradient with respect to the raw head outputs and both bounds matches finite
/// differences, μ clamp included (one μ is pushed outside the bound).
#[test]
fn loss_gradient_matches_finite_differences() {
    let mut r = Rng::new(4);
    let mut p = ProbNet::new(3, 2, 8, Some((-1.0, 1.0)), &mut r);
    // Bounds away from their initial values, so both softplus branches matter.
    p.min_lv = vec![-1.5, -0.5];
    p.max_lv = vec![0.8, 1.2];
    let rows = 5;
    let x: Vec<f32> = (0..rows * 3).map(|_| r.normal() as f32).collect();
    let y: Vec<f32> = (0..rows * 2).map(|_| r.normal() as f32 * 0.5).collect();
    let (g, _) = p.grad(&x, &y, rows);
    let loss = |q: &ProbNet| q.grad(&x, &y, rows).1;
    let check = |num: f64, ana: f32, what: &str| {
        assert!((num - ana as f64).abs() < 2e-3 * num.abs().max(0.05), "{what}: {ana} vs {num}");
    };
    for j in 0..2 {
        for (sign, what) in [(0, "min"), (1, "max")] {
            let (mut a, mut b) = (p.clone(), p.clone());
            let (va, vb) = if sign == 0 { (&mut a.min_lv, &mut b.min_lv) } else { (&mut a.max_lv, &mut b.max_lv) };
            va[j] += 1e-2;
            vb[j] -= 1e-2;
            let num = (loss(&a) - loss(&b)) / 2e-2;
            check(num, if sign == 0 { g.min_lv[j] } else { g.max_lv[j] }, what);
        }
    }
    // The head layer's bias is d(loss)/d(raw output) summed over rows.
    let head = p.net.layers.len() - 1;
    for k in 0..4 {
        let (mut a, mut b) = (p.clone(), p.clone());
        a.net.layers[head].b[k] += 1e-2;
        b.net.layers[head].b[k] -= 1e-2;
        check((loss(&a) - loss(&b)) / 2e-2, g.net[head].b[k], "head bias");
    }
}

/// `n` rows of s′ = (s0 + 0.1·s1, s1 + 0.2·a), s ~ N(0, I), a ~ U(−1, 1).
fn linear_system(n: usize, seed: u64) -> cari::data::Transitions {
    let mut r = Rng::new(seed);
    let mut t = cari::data::Transitions { obs_dim: 2, act_dim: 1, ..Default::default() };
    for _ in 0..n {
        let s = [r.normal() as f32, r.normal() as f32];
        let a = r.range(-1.0, 1.0) as f32;
        t.observations.extend(s);
        t.next_observations.extend([s[0] + 0.1 * s[1], s[1] + 0.2 * a]);
        t.actions.push(a);
        t.rewards.push(0.0);
        t.terminals.push(false);
        t.timeouts.push(false);
        t.episode.push(0);
        t.step.push(0);
        t.domain.push(cari::data::Domain::Target);
    }
    t
}

/// On a linear system with a known inverse the fit converges and stops by itself, the
/// means are right and the traces step backwards through it.
#[test]
fn fits_a_linear_backward_system_and_traces_through_it() {
    let t = linear_system(3000, 7);
    let cfg = BmilModelConfig { hidden: 32, max_epochs: 200, ..Default::default() };
    let (m, fit) = BackwardModel::fit(&t, &cfg, 3, None, |_| {}).unwrap();
    assert!(fit.stop_reason.starts_with("no "), "{}", fit.stop_reason);
    let last = fit.log.last().unwrap();
    assert!(last.holdout_obs_mse < 1e-3, "{last:?}");
    // s − s′ = (−0.1·s1, −0.2·a): given s′ and a, the previous state is exact.
    let x = [0.5f32, -0.3, 0.4];
    let (mu, _) = m.obs_net.predict(&x, 1);
    let s1 = -0.3 - 0.2 * 0.4;
    let want = [-0.1 * s1, -0.2 * 0.4];
    assert!((mu[0] - want[0]).abs() < 0.05 && (mu[1] - want[1]).abs() < 0.05, "{mu:?} vs {want:?}");
    let tr = m.traces(&t.observations[..20], 10, 3, 40.0, &mut Rng::new(1));
    assert_eq!(tr.len(), 3);
    assert_eq!(&tr[0].2[..], &t.observations[..20]);
    assert_eq!(tr[1].2, tr[0].0, "each step continues from the previous state");
    assert!(tr.iter().all(|(s, a, s2)| s.len() == 20 && a.len() == 10 && s2.len() == 20));
}

/// A fit that stops after a saved state and is run again continues from it to the same
/// model and log as one that never stopped (the epoch cap stands in for the kill).
#[test]
fn a_resumed_fit_ends_where_an_uninterrupted_one_does() {
    let t = linear_system(600, 8);
    let cfg = |e| BmilModelConfig { hidden: 16, max_epochs: e, patience: 100, ..Default::default() };
    let (whole, wf) = BackwardModel::fit(&t, &cfg(6), 2, None, |_| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("state.safetensors");
    let ck = cari::models::Checkpointing { file: &file, every_s: 0.0 };
    BackwardModel::fit(&t, &cfg(3), 2, Some(&ck), |_| {}).unwrap();
    assert!(file.exists());
    let mut seen = Vec::new();
    let (resumed, rf) = BackwardModel::fit(&t, &cfg(6), 2, Some(&ck), |e| seen.push(e.epoch)).unwrap();
    assert_eq!(seen, [2, 3, 4, 5], "the last save was after epoch 1 (none at the cap)");
    assert_eq!(resumed, whole);
    assert_eq!(rf.log, wf.log);
}

#[test]
fn saves_and_loads_and_rejects_other_files() {
    let dir = tempfile::tempdir().unwrap();
    let m = BackwardModel::new(BmilModelConfig { hidden: 8, ..Default::default() }, 3, 2, 5);
    let p = dir.path().join("m.safetensors");
    m.save(&p, &BTreeMap::new()).unwrap();
    assert_eq!(BackwardModel::load(&p).unwrap().0, m);
    let c = cari::models::cvae::Cvae::new(Default::default(), 3, 2, 0);
    c.save(&p, &BTreeMap::new()).unwrap();
    let e = BackwardModel::load(&p).unwrap_err().to_string();
    assert!(e.contains("m.safetensors") && e.contains(FORMAT), "{e}");
}

/// tianshou's `Batch.split(size, merge_last=True)`: a remainder joins the batch before it, so
/// the last batch holds between `size + 1` and `2·size − 1` rows, or exactly `size`.
#[test]
fn the_last_batch_is_tianshous_merged_one() {
    for (len, size, start) in
        [(1000, 256, 512), (600, 256, 256), (300, 256, 0), (512, 256, 256), (256, 256, 0), (10, 256, 0)]
    {
        assert_eq!(last_batch(len, size), start, "len {len}, size {size}");
    }
}

/// BMIL's `update_converge` called again continues from the last call's weights and optimiser
/// (so it is not a fresh fit of the same call), restarts its early stopping (at least
/// `patience + 2` epochs: the first always "improves" on 1e4), and call 0 is the stage's fit.
#[test]
fn a_second_update_converge_continues_the_first_and_restarts_early_stopping() {
    let t = linear_system(1500, 9);
    let cfg = BmilModelConfig { hidden: 16, max_epochs: 60, ..Default::default() };
    let (fitted, _) = BackwardModel::fit(&t, &cfg, 4, None, |_| {}).unwrap();
    let mut c = Converging::new(cfg.clone(), 2, 1, 4);
    c.update_converge(&t, 4, 0, None, |_| {}).unwrap();
    assert_eq!(c.model, fitted, "call 0 is BackwardModel::fit");
    let second = c.update_converge(&t, 4, 1, None, |_| {}).unwrap();
    assert!(second.epochs >= cfg.patience + 2, "{} epochs: {}", second.epochs, second.stop_reason);
    assert_ne!(c.model, fitted);
    let mut fresh = Converging::new(cfg.clone(), 2, 1, 4);
    fresh.update_converge(&t, 4, 1, None, |_| {}).unwrap();
    assert_ne!(fresh.model, c.model, "call 1 started from call 0's weights, not fresh ones");
    // Its state round-trips through tensors (what a resumed BMIL run restores).
    let mut tensors = BTreeMap::new();
    c.put("x/", &mut tensors);
    let mut back = Converging::new(cfg, 2, 1, 99);
    back.take("x/", &tensors).unwrap();
    assert_eq!(back.model, c.model);
    assert!(back.take("y/", &tensors).is_err());
}

/// Scored on the last batch of a reshuffled holdout (BMIL's `test_loss`), an epoch trains the
/// same way but scores other rows than the whole holdout.
#[test]
fn last_batch_scoring_trains_alike_and_scores_a_subset() {
    let t = linear_system(3000, 10);
    let cfg = |last| BmilModelConfig { hidden: 16, max_epochs: 2, holdout_last_batch: last, ..Default::default() };
    let (_, whole) = BackwardModel::fit(&t, &cfg(false), 1, None, |_| {}).unwrap();
    let (_, last) = BackwardModel::fit(&t, &cfg(true), 1, None, |_| {}).unwrap();
    assert_eq!(whole.log[0].train_loss, last.log[0].train_loss);
    assert_ne!(whole.log[0].holdout_obs_mse, last.log[0].holdout_obs_mse);
    assert_eq!(whole.holdout_rows, last.holdout_rows);
}

/// Chunk `c` of `traces_by_chunk` is `traces` on its start rows with the stream (seed, stream,
/// c), the chunks come back in order, a short last chunk included, and the thread count
/// changes nothing.
#[test]
fn chunked_traces_are_per_chunk_streams_in_order() {
    let t = linear_system(50, 4);
    let m = BackwardModel::new(BmilModelConfig { hidden: 8, ..Default::default() }, t.obs_dim, t.act_dim, 1);
    let starts = &t.observations[..23 * t.obs_dim];
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| m.traces_by_chunk(starts, 10, 3, 40.0, 5, "s", |lo, hi, steps| (lo, hi, steps)))
    };
    let got = run(1);
    assert_eq!(got.iter().map(|(lo, hi, _)| (*lo, *hi)).collect::<Vec<_>>(), [(0, 10), (10, 20), (20, 23)]);
    for (c, (lo, hi, steps)) in got.iter().enumerate() {
        let want =
            m.traces(&starts[lo * t.obs_dim..hi * t.obs_dim], hi - lo, 3, 40.0, &mut Rng::stream(5, "s", c as u64));
        assert_eq!(steps, &want, "chunk {c}");
    }
    assert_eq!(got, run(3));
}
