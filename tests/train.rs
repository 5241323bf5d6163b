//! `cari train --algo bcq`: the learning curve and scores are identical for 1 and 2 threads,
//! a rerun is cached, and the saved agent evaluates to the curve's last point.

use crate::common;
use common::TestEnv;

#[test]
fn bcq_training_is_thread_count_independent_and_cached() {
    let t = TestEnv::new();
    t.ok(&["generate", "--env", "hopper", "--rows", "3000", "--out", "d.hdf5"]);
    t.ok(&["convert", "d.hdf5", "--out", "d.parquet"]);
    let args = |threads: &'static str, out: &'static str| {
        vec![
            "--threads",
            threads,
            "train",
            "--data",
            "d.parquet",
            "--env",
            "hopper",
            "--steps",
            "60",
            "--eval-every",
            "30",
            "--eval-episodes",
            "3",
            "--out",
            out,
        ]
    };
    let o = t.ok(&args("1", "a"));
    assert!(o.contains("final normalized score"), "{o}");
    t.ok(&args("2", "b"));
    assert_eq!(std::fs::read(t.path("a/curve.parquet")).unwrap(), std::fs::read(t.path("b/curve.parquet")).unwrap());
    assert!(t.ok(&args("1", "a")).contains("up to date"));
    // The saved agent replays the last evaluation (same episodes: seed + 100) exactly, and the
    // curve says how long the episodes lasted.
    let csv = std::fs::read_to_string(t.path("a/curve.csv")).unwrap();
    let head: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let last: Vec<f64> = csv.lines().last().unwrap().split(',').map(|v| v.parse().unwrap()).collect();
    let col = |name: &str| last[head.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no {name}: {head:?}"))];
    let j = t.ok(&["evaluate", "--env", "hopper", "--agent", "a", "--episodes", "3", "--seed", "100", "--json"]);
    let r: serde_json::Value = serde_json::from_str(&j).unwrap();
    assert!((r["return_mean"].as_f64().unwrap() - col("return_mean")).abs() < 1e-5, "{j}\n{csv}");
    let lens: Vec<f64> = r["lengths"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert!((lens.iter().sum::<f64>() / 3.0 - col("length_mean")).abs() < 1e-5, "{j}\n{csv}");
    assert!(col("length_mean") >= 1.0 && col("length_mean") <= 1000.0);
    let e = t.fails(&["evaluate", "--env", "hopper", "--agent", "d.parquet"]);
    assert!(e.contains("d.parquet"), "names the file: {e}");
    let e = t.fails(&["train", "--data", "d.parquet", "--env", "walker2d", "--steps", "10", "--out", "c"]);
    assert!(e.contains("obs width 11") && e.contains("walker2d has 17"), "{e}");
    assert!(!t.path("c").exists());
}

/// A training run killed with SIGKILL resumes from its last evaluation checkpoint and ends with
/// the same curve and scores as an uninterrupted run; the resumable state is removed on success.
#[test]
fn killed_training_resumes_to_the_same_result() {
    let t = TestEnv::new();
    t.ok(&["generate", "--env", "hopper", "--rows", "3000", "--out", "d.hdf5"]);
    t.ok(&["convert", "d.hdf5", "--out", "d.parquet"]);
    // Narrow networks: resuming does not depend on the widths, and sfujim's made 400 steps
    // three times over most of this file's time (the test above keeps them).
    std::fs::write(t.path("narrow.toml"), common::NARROW_BCQ).unwrap();
    let args = |out: &'static str| {
        vec![
            "train",
            "--learner-config",
            "narrow.toml",
            "--data",
            "d.parquet",
            "--env",
            "hopper",
            "--steps",
            "400",
            "--eval-every",
            "50",
            "--eval-episodes",
            "2",
            "--out",
            out,
        ]
    };
    // CDG's reported score (`--reevaluate-best`, `train.report = "best-reevaluated"`) rides along:
    // the best checkpoint is kept through the kill and re-evaluated the same way.
    let best = |out: &'static str| [args(out), vec!["--reevaluate-best", "3"]].concat();
    t.ok(&best("a"));
    t.kill_after_first_save(&best("b"), "b");
    // Stand in a long first attempt: the stage's manifest and its `wall_s_with_eval` (which
    // `study --plan` splits into steps and evaluations) both count it.
    let resume = t.resume_state("b").unwrap().parent().unwrap().to_path_buf();
    std::fs::write(resume.join(cari::progress::ELAPSED_FILE), r#"{"wall_s": 1000.0, "cpu_s": 900.0}"#).unwrap();
    let log = t.ok(&best("b"));
    assert!(log.contains("resuming at step"), "{log}");
    let read = |f: &str| std::fs::read(t.path(f)).unwrap();
    assert_eq!(read("a/curve.csv"), read("b/curve.csv"), "resumed curve differs");
    assert!(t.resume_state("b").is_none(), "resumable state left behind after success");
    let metrics = |d: &str| -> serde_json::Value {
        serde_json::from_slice::<serde_json::Value>(&read(&format!("{d}/manifest.json"))).unwrap()["metrics"].clone()
    };
    let (ma, mb) = (metrics("a"), metrics("b"));
    for k in ["reported_normalized_score", "reported_step", "reported_return_mean"] {
        assert!(ma[k].is_number() && ma[k] == mb[k], "{k}: {} vs {}", ma[k], mb[k]);
    }
    let manifest: serde_json::Value = serde_json::from_slice(&read("b/manifest.json")).unwrap();
    let (wall, with_eval) = (manifest["wall_s"].as_f64().unwrap(), mb["wall_s_with_eval"].as_f64().unwrap());
    assert!((1000.0..1100.0).contains(&with_eval) && with_eval <= wall && wall < 1100.0, "{with_eval} {wall}");
    assert_eq!(ma["reported_rule"], "best-reevaluated");
    assert_eq!(ma["reported_episodes"], 3);
    // The kept step is the last evaluation scoring the curve's best (CDG's `>=`).
    let curve = String::from_utf8(read("a/curve.csv")).unwrap();
    let rows: Vec<(u64, f64)> = curve
        .lines()
        .skip(1)
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            (c[0].parse().unwrap(), c[3].parse().unwrap())
        })
        .collect();
    let top = rows.iter().map(|r| r.1).fold(f64::NEG_INFINITY, f64::max);
    let want = rows.iter().filter(|r| r.1 == top).map(|r| r.0).max().unwrap();
    assert_eq!(ma["reported_step"], want, "{curve}");
    // Re-evaluating changes nothing else: a plain run has the same curve and final agent.
    t.ok(&args("c"));
    assert_eq!(read("a/curve.csv"), read("c/curve.csv"));
    assert_eq!(read("a/agent.safetensors"), read("c/agent.safetensors"), "the final agent is the last one");
    assert!(metrics("c").get("reported_normalized_score").is_none());
}
