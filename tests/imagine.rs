//! Imagination and merge: rollouts chain correctly backwards (reverse) and forwards, respect
//! the termination function, do not depend on the thread count, and D_total reads in Polars
//! with a `source` column. Plus the smoke pipeline for each model-based method.

use crate::common;
use common::{TestEnv, root};

fn setup(t: &TestEnv) {
    t.ok(&["generate", "--env", "hopper", "--rows", "6000", "--seed", "1", "--out", "t.hdf5"]);
    t.ok(&["convert", "t.hdf5", "--out", "t.parquet"]);
    t.ok(&["fit-model", "--data", "t.parquet", "--direction", "reverse", "--out", "rev", "--max-epochs", "3"]);
    t.ok(&["fit-model", "--data", "t.parquet", "--direction", "forward", "--out", "fwd", "--max-epochs", "3"]);
}

#[test]
fn rollouts_chain_terminate_and_are_thread_count_independent() {
    let t = TestEnv::new();
    setup(&t);
    let im = |threads: &'static str, model: &'static str, out: &'static str| {
        t.ok(&[
            "--threads",
            threads,
            "imagine",
            "--data",
            "t.parquet",
            "--model",
            model,
            "--env",
            "hopper",
            "--horizon",
            "4",
            "--rows",
            "3000",
            "--chunk",
            "200",
            "--out",
            out,
        ]);
    };
    im("1", "rev", "r1");
    im("2", "rev", "r2");
    im("2", "fwd", "f1");
    // The observation-space switch: the same rollouts with velocities clipped to ±10.
    let clip = |model: &str, out: &str| {
        let a = ["imagine", "--data", "t.parquet", "--model", model, "--env", "hopper", "--horizon", "4"];
        t.ok(&[&a[..], &["--rows", "3000", "--chunk", "200", "--clip-obs", "--out", out]].concat());
    };
    clip("rev", "rc");
    clip("fwd", "fc");
    let out = t.py_code(
        r#"
import numpy as np, polars as pl
for raw, clipped in [("r1", "rc"), ("f1", "fc")]:
    v = {}
    for name in (raw, clipped):
        d = pl.read_parquet(f"{name}/source=imagined/part-00000.parquet")
        v[name] = np.abs(np.concatenate([d["observations"].to_numpy()[:, 5:], d["next_observations"].to_numpy()[:, 5:]]))
    print(raw, int((v[raw] > 10).sum()) > 0, clipped, float(v[clipped].max()) <= 10.0)
"#,
    );
    // The reverse rollouts of this data leave ±10 unclipped (so the switch is exercised).
    assert!(out.contains("r1 True rc True") && out.contains("fc True"), "{out}");
    let cfg = |d: &str| std::fs::read_to_string(t.path(d).join("config.json")).unwrap();
    assert!(!cfg("r1").contains("clip_obs") && cfg("rc").contains("\"clip_obs\": true"), "{}", cfg("rc"));
    let a = std::fs::read(t.path("r1/source=imagined/part-00000.parquet")).unwrap();
    let b = std::fs::read(t.path("r2/source=imagined/part-00000.parquet")).unwrap();
    assert!(a == b, "imagined shards differ between 1 and 2 threads");
    let out = t.py_code(
        r#"
import numpy as np, polars as pl
real = pl.read_parquet("t.parquet")
real_next = {tuple(r) for r in real["next_observations"].to_numpy()}
for name, reverse in [("r1", True), ("f1", False)]:
    d = pl.read_parquet(f"{name}/source=imagined/part-00000.parquet")
    assert d.height == 3000 and d.schema["horizon"] == pl.UInt8, d.schema
    h = d["horizon"].to_numpy()
    assert h.min() == 1 and h.max() <= 4
    obs, nxt = d["observations"].to_numpy(), d["next_observations"].to_numpy()
    ep = d["episode"].to_numpy()
    # Consecutive rows of one rollout chain: reverse s(h) = s'(h+1); forward s'(h) = s(h+1).
    same = (ep[1:] == ep[:-1]) & (h[1:] == h[:-1] + 1)
    assert same.sum() > 100, same.sum()
    if reverse:
        assert np.array_equal(obs[:-1][same], nxt[1:][same])
        first = nxt[h == 1]
    else:
        assert np.array_equal(nxt[:-1][same], obs[1:][same])
        first = obs[h == 1]
    # Reverse rollouts start from dataset next states.
    if reverse:
        assert all(tuple(r) in real_next for r in first[:200])
    # Hopper termination on the later state: healthy => |angle| < 0.2 and z > 0.7.
    later = nxt
    if not reverse:
        term = d["terminals"].to_numpy()
        ok = (later[:, 0] > 0.7) & (np.abs(later[:, 1]) < 0.2) & (np.abs(later[:, 1:]) < 100).all(1)
        assert (term == ~ok).all()
    print(name, d.height, int(same.sum()), bool(np.isnan(d["qpos"].to_numpy()).all()))
"#,
    );
    assert!(out.contains("r1 3000") && out.contains("f1 3000") && !out.contains("False"), "{out}");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(t.path("r1/manifest.json")).unwrap()).unwrap();
    assert_eq!(m["metrics"]["shards"][0]["rows"], 3000);
    assert!(
        m["metrics"]["rows_per_horizon_step"][0].as_u64().unwrap()
            >= m["metrics"]["rows_per_horizon_step"][3].as_u64().unwrap()
    );
    // CDG's terminal step (`--terminal-step`, `imagine.terminal_step`): a reverse rollout whose
    // predicted earlier state is unhealthy goes one step further and stores that step as a
    // terminal row (its later state, the unhealthy one); without the switch no row is terminal.
    let a = ["imagine", "--data", "t.parquet", "--model", "rev", "--env", "hopper", "--horizon", "4"];
    t.ok(&[&a[..], &["--rows", "3000", "--chunk", "200", "--terminal-step", "--out", "rt"]].concat());
    let out = t.py_code(
        r#"
import numpy as np, polars as pl
def healthy(x):
    return (x[:, 0] > 0.7) & (np.abs(x[:, 1]) < 0.2) & (np.abs(x[:, 1:]) < 100).all(1)
for name in ("r1", "rt"):
    d = pl.read_parquet(f"{name}/source=imagined/part-00000.parquet")
    term, ep, h = d["terminals"].to_numpy(), d["episode"].to_numpy(), d["horizon"].to_numpy()
    obs, nxt = d["observations"].to_numpy(), d["next_observations"].to_numpy()
    # A row is terminal exactly when its later state is unhealthy.
    assert (term == ~healthy(nxt)).all(), name
    last = np.append(ep[1:] != ep[:-1], True)
    # A terminal row ends its rollout, and follows the row that reached the unhealthy state.
    assert last[term].all() and (h[term] >= 2).all(), name
    prev_unhealthy = np.append(False, ~healthy(obs[:-1]) & (ep[1:] == ep[:-1]))
    assert prev_unhealthy[term].all(), name
    print(name, int(term.sum()))
"#,
    );
    // The data-range deviation (`--data-range-margin`, `imagine.data_range_margin`): with a
    // margin of 0 every stored state and reward lies in the start rows' range (the raw reverse
    // rollouts above leave it: velocities past ±10), and the manifest counts what it dropped.
    t.ok(&[&a[..], &["--rows", "3000", "--chunk", "200", "--data-range-margin", "0", "--out", "rr"]].concat());
    let inside = t.py_code(
        r#"
import numpy as np, polars as pl
real = pl.read_parquet("t.parquet")
states = np.concatenate([real["observations"].to_numpy(), real["next_observations"].to_numpy()])
lo, hi = states.min(0), states.max(0)
rlo, rhi = real["rewards"].min(), real["rewards"].max()
for name in ("r1", "rr"):
    d = pl.read_parquet(f"{name}/source=imagined/part-00000.parquet")
    s = np.concatenate([d["observations"].to_numpy(), d["next_observations"].to_numpy()])
    r = d["rewards"].to_numpy()
    print(name, d.height, bool(((s >= lo) & (s <= hi)).all() and ((r >= rlo) & (r <= rhi)).all()))
"#,
    );
    assert!(inside.contains("r1 3000 False") && inside.contains("rr 3000 True"), "{inside}");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(t.path("rr/manifest.json")).unwrap()).unwrap();
    let dropped = m["metrics"]["out_of_range"].as_u64().unwrap_or(0);
    assert!(dropped > 0 && m["metrics"]["cut_short"].as_u64().unwrap_or(0) >= dropped, "{}", m["metrics"]);
    assert!(cfg("rr").contains("\"data_range_margin\": 0.0") && !cfg("r1").contains("data_range_margin"));
    let r1: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(t.path("r1/manifest.json")).unwrap()).unwrap();
    assert!(r1["metrics"].get("out_of_range").is_none(), "off: no such metric");
    // CDG's reverse starts (`--reverse-from-state`, `imagine.reverse_start = "state"`): a
    // rollout's first row ends in a dataset state s, not a next state s′.
    t.ok(&[&a[..], &["--rows", "3000", "--chunk", "200", "--reverse-from-state", "--out", "rs"]].concat());
    let starts = t.py_code(
        r#"
import numpy as np, polars as pl
real = pl.read_parquet("t.parquet")
obs = {tuple(r) for r in real["observations"].to_numpy()}
nxt = {tuple(r) for r in real["next_observations"].to_numpy()}
for name in ("r1", "rs"):
    d = pl.read_parquet(f"{name}/source=imagined/part-00000.parquet")
    first = d.filter(pl.col("horizon") == 1)["next_observations"].to_numpy()[:300]
    print(name, sum(tuple(r) in obs for r in first), sum(tuple(r) in nxt for r in first), len(first))
"#,
    );
    // Most states are both some row's s and another's s′; the episode starts are s only.
    let parse = |name: &str| -> Vec<usize> {
        starts
            .lines()
            .find_map(|l| l.strip_prefix(&format!("{name} ")))
            .map(|l| l.split_whitespace().map(|x| x.parse().unwrap()).collect())
            .unwrap_or_default()
    };
    let (r1, rs) = (parse("r1"), parse("rs"));
    assert!(rs.len() == 3 && rs[0] == rs[2], "every reverse start is a dataset s: {starts}");
    assert!(r1.len() == 3 && r1[1] == r1[2], "every default start is a dataset s′: {starts}");
    assert!(cfg("rs").contains("\"reverse_from_state\": true") && !cfg("r1").contains("reverse_from_state"));
    let count = |name: &str| -> usize {
        out.lines().find_map(|l| l.strip_prefix(&format!("{name} "))).and_then(|n| n.trim().parse().ok()).unwrap_or(0)
    };
    assert!(out.contains("r1 0") && count("rt") > 0, "{out}");
    assert!(cfg("rt").contains("\"terminal_step\": true") && !cfg("r1").contains("terminal_step"), "{}", cfg("rt"));
    // merge: a hive directory of links that Polars reads with a `source` column.
    t.ok(&["merge", "--real", "t.parquet", "--imagined", "r1", "--out", "total"]);
    let out = t.py_code("import polars as pl; d = pl.scan_parquet('total/data', hive_partitioning=True); print(sorted(d.group_by('source').len().collect().rows()), d.select(pl.col('horizon').max()).collect().item())");
    assert!(out.contains("('imagined', 3000)") && out.contains("('real', 6000)"), "{out}");
    let e = t.fails(&[
        "imagine",
        "--data",
        "t.parquet",
        "--model",
        "rev",
        "--env",
        "walker2d",
        "--rows",
        "10",
        "--out",
        "bad",
    ]);
    assert!(e.contains("obs/act widths 11/3") && e.contains("walker2d has 17/6"), "{e}");
    assert!(!t.path("bad").exists());
}

/// A finite final and best score in the manifest and a learning curve Polars reads.
fn check_train(t: &TestEnv, method: &str) {
    let dir = t.path(&format!("data/runs/walker2d-medium/smoke/seed0/{method}/train"));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    let (f, b) = (
        m["metrics"]["final_normalized_score"].as_f64().unwrap(),
        m["metrics"]["best_normalized_score"].as_f64().unwrap(),
    );
    assert!(f.is_finite() && b >= f, "{method}: final {f} best {b}");
    // Model-based methods sample real rows by ROMI's return weight; plain BCQ uniformly.
    assert_eq!(m["config"]["bcq"]["weighted_real"], method != "bcq", "{method}");
    assert_eq!(m["config"]["bcq"]["imagined_per_batch"], if method == "bcq" { 0 } else { 10 }, "{method}");
    let q = t.py_code(&format!(
        "import polars as pl; c = pl.read_parquet('{}'); print(c.height, c['step'].to_list(), c['normalized_score'].is_finite().all())",
        dir.join("curve.parquet").display()
    ));
    assert!(q.contains("2 [100, 200] True"), "{method}: {q}");
    assert!(
        std::fs::read_to_string(dir.join("curve.csv"))
            .unwrap()
            .starts_with("step,return_mean,return_std,normalized_score")
    );
}

#[test]
fn smoke_pipeline_for_each_method() {
    // The paper-text graph (the mix feeds BCQ and the rollouts): its row counts are asserted.
    let t = TestEnv::new();
    let cfg = root().join("pipelines");
    for m in ["romi", "cari", "fomi"] {
        let out = t.ok(&[
            "pipeline",
            "--env",
            "walker2d-medium",
            "--method",
            m,
            "--config-dir",
            cfg.to_str().unwrap(),
            "--fidelity",
            "paper-text",
            "--set",
            "data.target_rows=3000",
            "--set",
            "data.source_rows=3000",
            "--set",
            "budget.imagine_rows=2000",
        ]);
        assert!(out.contains("ran"), "{out}");
        let dir = t.path(&format!("data/runs/walker2d-medium/smoke/seed0/{m}/merge/data"));
        let q = t.py_code(&format!(
            "import polars as pl; d = pl.scan_parquet('{}', hive_partitioning=True).group_by('source').len().collect(); print(sorted(d.rows()))",
            dir.display()
        ));
        assert!(q.contains("('imagined', 2000)") && q.contains("('real', 3300)"), "{m}: {q}");
        check_train(&t, m);
    }
    let out = t.ok(&[
        "pipeline",
        "--env",
        "walker2d-medium",
        "--method",
        "bcq",
        "--config-dir",
        cfg.to_str().unwrap(),
        "--fidelity",
        "paper-text",
        "--set",
        "data.target_rows=3000",
        "--set",
        "data.source_rows=3000",
    ]);
    assert!(out.contains("bcq on walker2d-medium (profile `smoke`, seed 0): final normalized score"), "{out}");
    check_train(&t, "bcq");
    let again = t.ok(&[
        "pipeline",
        "--env",
        "walker2d-medium",
        "--method",
        "cari",
        "--config-dir",
        cfg.to_str().unwrap(),
        "--fidelity",
        "paper-text",
        "--set",
        "data.target_rows=3000",
        "--set",
        "data.source_rows=3000",
        "--set",
        "budget.imagine_rows=2000",
    ]);
    assert!(again.contains("all 11 stages up to date"), "{again}");
    let st = t.ok(&[
        "status",
        "--env",
        "walker2d-medium",
        "--method",
        "cari",
        "--config-dir",
        cfg.to_str().unwrap(),
        "--fidelity",
        "paper-text",
        "--set",
        "data.target_rows=3000",
        "--set",
        "data.source_rows=3000",
        "--set",
        "budget.imagine_rows=2000",
        "--set",
        "imagine.horizon.walker2d=3",
    ]);
    let line = st.lines().find(|l| l.trim_start().starts_with("imagine ")).unwrap_or("");
    assert!(line.contains("config `imagine.horizon` changed: 5 -> 3"), "{st}");
}
