use cari::agents::bc::{Bc, BcConfig};
use cari::agents::refit::*;
use cari::agents::train::{BatchSource, TrainBudget, run};
use cari::envs::{Dynamics, EnvModel, EnvName};
use cari::models::bmil::BmilModelConfig;
use cari::rng::Rng;

/// CDG's schedule `threshold_linear_fn(epoch, [100, 400], [1, 10])` at 400 epochs, and the same
/// shape scaled to a shorter run.
#[test]
fn trace_length_follows_bmils_schedule() {
    for (e, want) in [(0, 1), (100, 1), (101, 1), (134, 2), (250, 5), (399, 9)] {
        assert_eq!(epoch_trace_len(e, 400, 10), want, "epoch {e} of 400");
    }
    assert_eq!(epoch_trace_len(20, 80, 10), 1);
    assert_eq!(epoch_trace_len(79, 80, 10), 9);
    assert_eq!(epoch_trace_len(0, 1, 10), 1);
    assert_eq!(epoch_trace_len(5, 8, 1), 1);
}

/// Hopper-shaped demonstrations (s, a, s′ random but fixed), so the policy acts in the real env.
fn demos(n: usize) -> cari::data::Transitions {
    let mut r = Rng::new(3);
    let mut t = cari::data::Transitions { obs_dim: 11, act_dim: 3, ..Default::default() };
    for i in 0..n {
        let s: Vec<f32> = (0..11).map(|_| r.normal() as f32 * 0.1).collect();
        let a: Vec<f32> = (0..3).map(|_| r.range(-1.0, 1.0) as f32).collect();
        t.next_observations.extend(s.iter().zip(a.iter().cycle()).map(|(x, u)| x + 0.05 * u));
        t.observations.extend(s);
        t.actions.extend(a);
        t.rewards.push(0.0);
        t.terminals.push(false);
        t.timeouts.push(false);
        t.episode.push((i / 100) as u32);
        t.step.push((i % 100) as u32);
        t.domain.push(cari::data::Domain::Target);
    }
    t
}

fn config(schedule: bool) -> RefitConfig {
    RefitConfig {
        model: BmilModelConfig { hidden: 16, max_epochs: 3, ..Default::default() },
        epoch_steps: 20,
        noise_scale: 40.0,
        max_trace: 3,
        schedule,
        chunk: 128,
    }
}

/// One refit per epoch (and only at epoch starts), new traces each time, and a run stopped
/// after a checkpoint and resumed from it ends as an uninterrupted one does: the source's
/// model and optimisers travel in the checkpoint, its traces are drawn again from them.
#[test]
fn refits_every_epoch_and_resumes_to_the_same_bytes() {
    let real = demos(600);
    let target = EnvModel::new(EnvName::Hopper, &Dynamics::default()).unwrap();
    let bc = BcConfig { hidden: vec![16, 16], batch: 40, ..Default::default() };
    let budget = |steps| TrainBudget { steps, eval_every: 20, eval_episodes: 1, reevaluate_best: None };
    let train = |steps, state: Option<&std::path::Path>| {
        let mut agent = Bc::new(bc.clone(), 11, 3, 5);
        let mut source = Refit::new(&real, config(false), bc.batch, bc.demo_ratio, 5).unwrap();
        let curve = run(&mut agent, &real, &mut source, &target, &budget(steps), 5, state).unwrap();
        let mut t = cari::agents::learner::Tensors::new();
        cari::agents::learner::Learner::put(&agent, &mut t);
        (curve.rows, source.metrics(), t, source.fitted_here())
    };
    let (rows, metrics, agent, fitted) = train(60, None);
    assert_eq!(fitted, 3);
    assert_eq!(metrics["refits"], 3, "{metrics:?}");
    assert_eq!(metrics["refit_trace_len"], serde_json::json!([3, 3, 3]));
    assert_eq!(rows.len(), 3);
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state.safetensors");
    let (first, ..) = train(40, Some(&state));
    assert_eq!(first[..], rows[..2], "the first 40 steps are the same run");
    let (_, meta) = cari::nn::safetensors::load(&state).unwrap();
    assert!(meta["resume"].contains("\"calls\":2"), "{}", meta["resume"]);
    let (resumed, rm, ra, fitted) = train(60, Some(&state));
    assert_eq!(fitted, 1, "resumed at step 41 from the step-40 checkpoint: refits 0 and 1 restored");
    assert_eq!(resumed, rows);
    assert_eq!(rm, metrics);
    assert_eq!(ra, agent);
}

/// The batch: `demo_ratio` demonstrations, the rest rows of the epoch's traces; the schedule
/// sets each epoch's length, and a checkpoint without the source's state is refused.
#[test]
fn batches_mix_demonstrations_and_this_epochs_traces() {
    let real = demos(300);
    let mut source = Refit::new(&real, config(true), 40, 0.5, 1).unwrap();
    let mut rng = Rng::new(0);
    let b = source.sample(1, 80, &mut rng).unwrap();
    assert_eq!((b.s.len(), b.a.len()), (40 * 11, 40 * 3));
    let demo_rows = b.s.chunks(11).filter(|s| real.observations.chunks(11).any(|d| d == *s)).count();
    assert!(demo_rows >= 20, "{demo_rows} of 40 rows are demonstrations");
    source.sample(80, 80, &mut rng).unwrap();
    let m = source.metrics();
    assert_eq!(m["refits"], 4);
    assert_eq!(m["refit_trace_len"], serde_json::json!([1, 1, 1, 2]), "{m:?}");
    let e = source.load(&Default::default(), &serde_json::Value::Null).unwrap_err();
    assert!(e.contains("calls"), "{e}");
    let bad = RefitConfig { epoch_steps: 0, ..config(true) };
    assert!(Refit::new(&real, bad, 40, 0.5, 1).is_err());
}
