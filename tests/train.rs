//! `cari train --algo bcq`: the learning curve and scores are identical for 1 and 2 threads,
//! and a rerun is cached.

mod common;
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
    let e = t.fails(&["train", "--data", "d.parquet", "--env", "walker2d", "--steps", "10", "--out", "c"]);
    assert!(e.contains("obs width 11") && e.contains("walker2d has 17"), "{e}");
    assert!(!t.path("c").exists());
}
