//! The learner contract, for every learner in `agents::learner::REGISTRY` (a new learner gets
//! it by registering): its agent file round-trips, batched action selection equals one state
//! at a time, it learns a contextual bandit, and through the real binary `cari train --algo`
//! gives the same bytes for 1 and 2 threads and after a SIGKILL and resume as uninterrupted.

use crate::common;
use cari::agents::Batch;
use cari::agents::learner::{REGISTRY, build, load_agent, save_agent};
use cari::data::Transitions;
use cari::rng::Rng;
use common::TestEnv;

/// A one-step bandit: reward −‖a − a*(s)‖², every row terminal; data actions are a* plus noise.
fn bandit(n: usize, seed: u64) -> (Transitions, impl Fn(&[f32]) -> [f32; 2]) {
    let (sd, ad) = (3, 2);
    let target = |s: &[f32]| [(0.5 * s[0]).tanh() * 0.8, (0.5 * s[1] - 0.3 * s[2]).tanh() * 0.8];
    let mut r = Rng::new(seed);
    let mut t = Transitions { obs_dim: sd, act_dim: ad, ..Default::default() };
    for i in 0..n {
        let s: Vec<f32> = (0..sd).map(|_| r.normal() as f32).collect();
        let at = target(&s);
        let a: Vec<f32> = at.iter().map(|v| (v + 0.3 * r.normal() as f32).clamp(-1.0, 1.0)).collect();
        t.observations.extend_from_slice(&s);
        t.next_observations.extend_from_slice(&s);
        t.actions.extend_from_slice(&a);
        t.rewards.push(-a.iter().zip(&at).map(|(x, y)| (x - y).powi(2)).sum::<f32>());
        t.terminals.push(true);
        t.episode.push(i as u32);
        t.step.push(0);
        t.timeouts.push(false);
    }
    (t, target)
}

fn batch(t: &Transitions, rows: usize, rng: &mut Rng) -> Batch {
    cari::agents::bcq::sample_batch(t, None, None, rows, 0, rng)
}

#[test]
fn every_learner_round_trips_acts_in_batches_and_learns_a_bandit() {
    let (data, target) = bandit(2000, 1);
    let data_mean = data.rewards.iter().sum::<f32>() as f64 / data.len() as f64;
    for reg in REGISTRY {
        let mut cfg = (reg.default_config)();
        // The contract holds at any width: narrow networks keep this test short (BCQ's 750-750
        // VAE and 400-300 networks were 40 s of it, the 256-256 learners' 600 steps 13 s each
        // on a slow machine); the next test runs the papers' widths of all but BCQ, whose
        // sfujim widths tests/train.rs runs. IQL keeps its 256: its advantage-weighted actor
        // learns this bandit slowest, and at 128 it scored −0.096 against the −0.101 bar.
        let narrowed = cfg.get("hidden").and_then(|h| h.as_array()).map(|h| h.len()).filter(|_| reg.algo != "iql");
        if let Some(h) = narrowed {
            cfg["hidden"] = serde_json::json!(vec![128; h]);
        }
        if reg.algo == "bcq" {
            for k in ["actor_hidden", "critic_hidden"] {
                cfg[k] = serde_json::json!([64, 64]);
            }
            cfg["act_samples"] = 20.into();
            cfg["vae_hidden"] = 64.into();
            cfg["target_samples"] = 4.into();
        }
        let mut l = build(reg.algo, &cfg, 3, 2, 3).unwrap();
        l.prepare(&data, 600);
        let mut rng = Rng::new(4);
        for _ in 0..600 {
            let b = batch(&data, l.batch_size(), &mut rng);
            let losses = l.step(&b, &mut rng).unwrap();
            assert_eq!(losses.len(), l.loss_names().len(), "{}", reg.algo);
        }
        // Learns: the policy's reward beats the data's.
        let mut r = Rng::new(9);
        let states: Vec<Vec<f64>> = (0..200).map(|_| (0..3).map(|_| r.normal()).collect()).collect();
        let mut tot = 0.0;
        let mut one = Vec::new();
        for (k, s) in states.iter().enumerate() {
            let mut a = vec![0.0; 2];
            l.act(s, &mut Rng::stream(5, "act", k as u64), &mut a);
            let sf: Vec<f32> = s.iter().map(|v| *v as f32).collect();
            tot += -a.iter().zip(&target(&sf)).map(|(x, y)| (x - *y as f64).powi(2)).sum::<f64>();
            one.push(a);
        }
        let policy_mean = tot / states.len() as f64;
        assert!(policy_mean > data_mean * 0.6, "{}: policy {policy_mean:.4} vs data {data_mean:.4}", reg.algo);
        // Batched acting equals one state at a time, bit for bit.
        let mut rngs: Vec<Rng> = (0..states.len()).map(|k| Rng::stream(5, "act", k as u64)).collect();
        let mut refs: Vec<&mut Rng> = rngs.iter_mut().collect();
        let mut many = vec![vec![0.0; 2]; states.len()];
        l.act_many(&states, &mut refs, &mut many);
        assert_eq!(many, one, "{}: act_many differs from act", reg.algo);
        // The agent file alone rebuilds the same policy.
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("agent.safetensors");
        save_agent(l.as_ref(), &f, 3, 2, 600).unwrap();
        let back = load_agent(&f).unwrap();
        assert_eq!(back.algo(), reg.algo);
        for (k, s) in states.iter().take(20).enumerate() {
            let mut a = vec![0.0; 2];
            back.act(s, &mut Rng::stream(5, "act", k as u64), &mut a);
            assert_eq!(a, one[k], "{}: reloaded agent acts differently", reg.algo);
        }
    }
}

#[test]
fn every_learner_trains_to_the_same_bytes_for_any_thread_count_and_after_a_kill() {
    let t = TestEnv::new();
    t.ok(&["generate", "--env", "hopper", "--rows", "3000", "--out", "d.hdf5"]);
    t.ok(&["convert", "d.hdf5", "--out", "d.parquet"]);
    // BCQ narrow: its evaluation decodes 100 actions per state through the 750-750 VAE, ≈ 30 s
    // of this test at sfujim's widths, whose thread independence tests/train.rs checks.
    std::fs::write(t.path("bcq-narrow.toml"), common::NARROW_BCQ).unwrap();
    for reg in REGISTRY {
        let narrow: &[&str] = if reg.algo == "bcq" { &["--learner-config", "bcq-narrow.toml"] } else { &[] };
        let args = |threads: &'static str, out: String| -> Vec<String> {
            [
                "--threads",
                threads,
                "train",
                "--algo",
                reg.algo,
                "--data",
                "d.parquet",
                "--env",
                "hopper",
                "--steps",
                "100",
                "--eval-every",
                "50",
                "--eval-episodes",
                "3",
                "--out",
                &out,
            ]
            .iter()
            .chain(narrow)
            .map(|s| s.to_string())
            .collect()
        };
        let run = |a: &[String]| t.ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
        let (one, two, cut) = (format!("{}-1", reg.algo), format!("{}-2", reg.algo), format!("{}-k", reg.algo));
        let o = run(&args("1", one.clone()));
        assert!(o.contains("final normalized score"), "{o}");
        run(&args("2", two.clone()));
        let a = args("2", cut.clone());
        t.kill_after_first_save(&a.iter().map(String::as_str).collect::<Vec<_>>(), &cut);
        let resumed = run(&a);
        assert!(resumed.contains("resuming at step"), "{}: {resumed}", reg.algo);
        for f in ["curve.csv", "curve.parquet", "agent.safetensors"] {
            let want = std::fs::read(t.path(&format!("{one}/{f}"))).unwrap();
            assert_eq!(
                want,
                std::fs::read(t.path(&format!("{two}/{f}"))).unwrap(),
                "{}: {f}, 1 vs 2 threads",
                reg.algo
            );
            assert_eq!(
                want,
                std::fs::read(t.path(&format!("{cut}/{f}"))).unwrap(),
                "{}: {f}, killed + resumed",
                reg.algo
            );
        }
        let csv = std::fs::read_to_string(t.path(&format!("{one}/curve.csv"))).unwrap();
        let head = csv.lines().next().unwrap();
        for n in (reg.build)(&(reg.default_config)(), 11, 3, 0).unwrap().loss_names() {
            assert!(head.contains(n), "{}: curve lacks {n}: {head}", reg.algo);
        }
    }
}
