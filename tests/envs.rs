//! The simulator against gymnasium 1.4.0 (bit-exact), evaluation, generation determinism and
//! bad input to the env commands.

use crate::common;
use common::TestEnv;

fn xcheck(env: &str, mass: Option<&str>) {
    let t = TestEnv::new();
    let mut args = vec![env, "ref", "--steps", "1500"];
    let mut replay = vec![
        "env",
        "replay",
        "--env",
        env,
        "--init",
        "ref/init.npy",
        "--actions",
        "ref/actions.npy",
        "--out",
        "out.parquet",
    ];
    if let Some(m) = mass {
        args.extend(["--mass", m]);
        let (body, f) = m.split_once('=').unwrap();
        std::fs::write(t.path("dyn.toml"), format!("[dynamics]\nbody_mass = {{ \"{body}\" = {f} }}\n")).unwrap();
        replay.extend(["--dynamics", "dyn.toml"]);
    }
    t.py("gym_xcheck.py", &args);
    t.ok(&replay);
    let out = t.py("compare_replay.py", &["out.parquet", "ref/expected.npz"]);
    assert!(out.contains("max_dobs=0.0 max_drew=0.0 flag_mismatch=0"), "{env} {mass:?}: {out}");
}

#[test]
fn hopper_matches_gymnasium_v4_bit_for_bit() {
    xcheck("hopper", None);
}

#[test]
fn walker2d_matches_gymnasium_v4_bit_for_bit() {
    xcheck("walker2d", None);
}

#[test]
fn shifted_hopper_matches_gymnasium() {
    xcheck("hopper", Some("torso=2.0"));
    xcheck("hopper", Some("*=1.5"));
}

#[test]
fn shifted_walker2d_matches_gymnasium() {
    xcheck("walker2d", Some("torso=2.0"));
}

#[test]
fn random_policy_scores_near_zero_for_any_thread_count() {
    let t = TestEnv::new();
    let one = t.ok(&["--threads", "1", "evaluate", "--env", "hopper", "--episodes", "50", "--seed", "7", "--json"]);
    let two = t.ok(&["--threads", "2", "evaluate", "--env", "hopper", "--episodes", "50", "--seed", "7", "--json"]);
    let v1: serde_json::Value = serde_json::from_str(&one).unwrap();
    let v2: serde_json::Value = serde_json::from_str(&two).unwrap();
    assert_eq!(v1["returns"], v2["returns"]);
    let score = v1["normalized_score"].as_f64().unwrap();
    assert!(score.abs() < 5.0, "random hopper normalized score {score}");
    let other = t.ok(&["evaluate", "--env", "hopper", "--episodes", "50", "--seed", "8", "--json"]);
    let v3: serde_json::Value = serde_json::from_str(&other).unwrap();
    assert_ne!(v1["returns"], v3["returns"], "seed must matter");
}

#[test]
fn generate_is_byte_identical_across_runs_and_threads() {
    let t = TestEnv::new();
    t.ok(&["--threads", "1", "generate", "--env", "walker2d", "--rows", "3000", "--seed", "3", "--out", "a.hdf5"]);
    t.ok(&["--threads", "2", "generate", "--env", "walker2d", "--rows", "3000", "--seed", "3", "--out", "b.hdf5"]);
    assert_eq!(std::fs::read(t.path("a.hdf5")).unwrap(), std::fs::read(t.path("b.hdf5")).unwrap());
    // The file is D4RL-shaped and converts; qpos/qvel re-simulate the recorded rows exactly.
    t.ok(&["convert", "a.hdf5", "--out", "a.parquet"]);
    let out = t.py_code(
        r#"
import h5py, numpy as np, polars as pl
f = h5py.File("a.hdf5")
assert set(f.keys()) >= {"observations", "actions", "next_observations", "rewards", "terminals", "timeouts", "infos", "metadata"}
assert f["observations"].shape == (3000, 17) and f["infos/qpos"].shape == (3000, 9) and f["infos/qvel"].dtype == np.float64
d = pl.read_parquet("a.parquet")
q = d["qpos"].to_numpy(); v = d["qvel"].to_numpy(); o = d["observations"].to_numpy()
assert np.array_equal(o, np.concatenate([q[:, 1:], np.clip(v, -10, 10)], 1).astype(np.float32))
ends = (d["terminals"] | d["timeouts"]).to_numpy()
assert ends[-1] and d["terminals"].sum() > 10
print(f["metadata/algorithm"][()].decode())
"#,
    );
    assert!(out.contains("random"), "{out}");
}

#[test]
fn env_bad_input_is_rejected_clearly() {
    let t = TestEnv::new();
    t.py_code(
        r#"
import numpy as np
np.save("init_bad.npy", np.zeros((3, 11)))
np.save("init.npy", np.concatenate([np.array([[0, 1.25, 0, 0, 0, 0]]), np.zeros((1, 6))], 1).repeat(5, 0))
np.save("act_bad.npy", np.zeros((10, 4)))
a = np.zeros((10, 3)); a[4, 1] = np.nan; np.save("act_nan.npy", a)
np.save("act.npy", np.zeros((10, 3)))
np.save("act_f32.npy", np.zeros((10, 3), np.float32))
"#,
    );
    let base = ["env", "replay", "--env", "hopper", "--out", "o.parquet"];
    let run = |init: &str, act: &str| {
        let mut a: Vec<&str> = base.to_vec();
        a.extend(["--init", init, "--actions", act]);
        t.fails(&a)
    };
    let e = run("init_bad.npy", "act.npy");
    assert!(e.contains("init_bad.npy") && e.contains("11 columns") && e.contains("nq+nv = 6+6"), "{e}");
    let e = run("init.npy", "act_bad.npy");
    assert!(e.contains("act_bad.npy") && e.contains("4 columns, expected 3"), "{e}");
    let e = run("init.npy", "act_nan.npy");
    assert!(e.contains("act_nan.npy") && e.contains("non-finite") && e.contains("row 4"), "{e}");
    let e = run("init.npy", "act_f32.npy");
    assert!(e.contains("act_f32.npy") && e.contains("'<f4'") && e.contains("float64"), "{e}");
    assert!(!t.path("o.parquet").exists());
    let e = t.fails(&["evaluate", "--env", "cheetah"]);
    assert!(e.contains("cheetah") && e.contains("hopper") && e.contains("walker2d"), "{e}");
    std::fs::write(t.path("dyn.toml"), "[dynamics]\nbody_mass = { foot_left = 2.0 }\n").unwrap();
    let e = t.fails(&["evaluate", "--env", "hopper", "--dynamics", "dyn.toml"]);
    assert!(e.contains("no body `foot_left`") && e.contains("torso, thigh, leg, foot"), "{e}");
    std::fs::write(t.path("dyn2.toml"), "[dynamics]\nbody_mas = { torso = 2.0 }\n").unwrap();
    let e = t.fails(&["evaluate", "--env", "hopper", "--dynamics", "dyn2.toml"]);
    assert!(e.contains("dyn2.toml") && e.contains("unknown field `body_mas`"), "{e}");
    // Dynamics MuJoCo cannot simulate: it resets the state and goes on, so the env refuses
    // them at the first diverged step; its warnings go to the log, not to stdout or to a
    // MUJOCO_LOG.TXT in the working directory.
    std::fs::write(t.path("dyn3.toml"), "[dynamics]\nbody_mass = { torso = 1e6 }\n").unwrap();
    let o = t.cari(&["generate", "--env", "hopper", "--dynamics", "dyn3.toml", "--rows", "500", "--out", "d.hdf5"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("torso_mass_x1000000") && e.contains("diverged at step 1"), "{e}");
    assert_eq!(e.matches("MuJoCo:").count(), 1, "one MuJoCo warning shown, the rest at -v: {e}");
    assert!(o.stdout.is_empty(), "{}", String::from_utf8_lossy(&o.stdout));
    assert!(!t.path("d.hdf5").exists() && !t.path("MUJOCO_LOG.TXT").exists());
    let info = t.ok(&["env", "info", "--env", "walker2d"]);
    assert!(info.contains("thigh_left") && info.contains("\"nq\": 9"), "{info}");
}

/// Regression: `cari study --plan | head -1` panicked on the broken pipe (exit 101).
#[test]
fn a_closed_stdout_ends_quietly_not_with_a_panic() {
    use std::os::unix::process::ExitStatusExt;
    let mut child = std::process::Command::new(common::bin())
        .args(["env", "info", "--env", "walker2d"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take()); // the reader goes away before cari writes
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        out.status.success() || out.status.signal() == Some(libc::SIGPIPE),
        "ends like a Unix tool (SIGPIPE), not with an error: {:?}",
        out.status
    );
}

#[test]
fn an_agent_is_evaluated_over_a_grid_of_dynamics() {
    let t = TestEnv::new();
    let grid = |g: &str, out: &str| {
        t.ok(&[
            "evaluate",
            "--env",
            "hopper",
            "--policy",
            "random",
            "--episodes",
            "3",
            "--seed",
            "7",
            "--dynamics-grid",
            g,
            "--out",
            out,
        ])
    };
    let printed = grid("default", "g.parquet");
    assert!(printed.contains("over 22 dynamics, 3 episodes each") && printed.contains("all_mass_x2.5"), "{printed}");
    let q = t.py_code(
        "import polars as pl; d = pl.read_parquet('g.parquet'); print(d.height, sorted(set(d['body'])), d.filter(pl.col('body') == 'torso')['factor'].to_list(), (d['episodes'] == 3).all(), d['normalized_score'].is_finite().all())",
    );
    assert!(
        q.contains("22 ['all', 'original', 'thigh', 'torso'] [0.5, 0.75, 1.25, 1.5, 2.0, 2.5, 3.0] True True"),
        "{q}"
    );
    // A point is seeded by its dynamics, not its place: a grid of two of them scores them alike.
    std::fs::write(
        t.path("two.toml"),
        "[[point]]\nbody_mass = { thigh = 0.5 }\n\n[[point]]\nbody_mass = { torso = 1.5 }\n",
    )
    .unwrap();
    grid("two.toml", "two.parquet");
    let same = t.py_code(
        "import polars as pl; a = pl.read_parquet('g.parquet'); b = pl.read_parquet('two.parquet'); k = lambda r: (r['seed'], r['return_mean'], r['length_mean']); ra = {r['dynamics']: k(r) for r in a.iter_rows(named=True)}; print(b.height, all(ra[r['dynamics']] == k(r) for r in b.iter_rows(named=True)))",
    );
    assert!(same.contains("2 True"), "{same}");
    grid("default", "g2.parquet");
    assert_eq!(
        std::fs::read(t.path("g.parquet")).unwrap(),
        std::fs::read(t.path("g2.parquet")).unwrap(),
        "same seed, same bytes"
    );
    // Bad grids name the file and what is wrong; nothing is written.
    for (text, want) in [
        ("", "no `[[point]]` tables"),
        (
            "[[point]]\nbody_mass = { torso = 2.0 }\n[[point]]\nbody_mass = { torso = 2.0 }\n",
            "`point[1]` repeats `point[0]`",
        ),
        (
            "[[point]]\nbody_mass = { torso = 0.0 }\n",
            "`point[0].body_mass.torso`: expected a factor in (0, 1000], got 0",
        ),
        ("[[point]]\nbody_mas = { torso = 2.0 }\n", "unknown field `body_mas`"),
        (
            "[[point]]\nbody_mass = { tail = 2.0 }\n",
            "hopper has no body `tail`; its bodies are: torso, thigh, leg, foot",
        ),
    ] {
        std::fs::write(t.path("bad.toml"), text).unwrap();
        let e = t.fails(&["evaluate", "--env", "hopper", "--dynamics-grid", "bad.toml", "--out", "bad.parquet"]);
        assert!(e.contains(want), "{text:?}: {e}");
        assert!(!t.path("bad.parquet").exists());
    }
    let e = t.fails(&["evaluate", "--env", "hopper", "--out", "x.parquet"]);
    assert!(e.contains("--dynamics-grid"), "{e}");
}
