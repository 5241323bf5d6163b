//! `cari convert` / `mix` / `inspect` on HDF5 files written by h5py in every input layout,
//! read back with Python polars.

use crate::common;
use common::{TestEnv, listing};

fn convert_layout(layout: &str, extra: &[&str]) -> (TestEnv, String) {
    let t = TestEnv::new();
    t.py("make_h5.py", &[layout, "in.hdf5", "--rows", "4000"]);
    let mut args = vec!["convert", "in.hdf5", "--out", "out.parquet"];
    args.extend_from_slice(extra);
    t.ok(&args);
    let out = t.py("check_parquet.py", &["out.parquet", "in.hdf5.npz", layout]);
    (t, out)
}

#[test]
fn d4rl_v2_round_trips_bit_exact_with_infos() {
    let (_t, out) = convert_layout("d4rl-v2", &[]);
    assert!(out.contains("\"domain\": [\"target\"]"), "{out}");
    assert!(out.contains("Array(Float32, shape=(11,))"), "{out}");
}

#[test]
fn d4rl_v0_rebuilds_next_observations_like_qlearning_dataset() {
    convert_layout("d4rl-v0", &["--format", "d4rl"]);
    convert_layout("d4rl-v0-timeouts", &[]);
}

#[test]
fn dara_float_terminals_and_source_domain() {
    let (_t, out) = convert_layout("dara", &["--format", "dara"]);
    assert!(out.contains("\"domain\": [\"source\"]"), "{out}");
}

#[test]
fn minari_episode_groups() {
    let (_t, out) = convert_layout("minari", &[]);
    assert!(out.contains("\"rows\": 4000"), "{out}");
}

#[test]
fn same_input_gives_identical_bytes() {
    let t = TestEnv::new();
    t.py("make_h5.py", &["d4rl-v2", "in.hdf5", "--rows", "3000"]);
    t.ok(&["convert", "in.hdf5", "--out", "a.parquet"]);
    t.ok(&["--threads", "1", "convert", "in.hdf5", "--out", "b.parquet"]);
    assert_eq!(std::fs::read(t.path("a.parquet")).unwrap(), std::fs::read(t.path("b.parquet")).unwrap());
}

#[test]
fn inspect_reads_hdf5_inputs_as_convert_does() {
    let t = TestEnv::new();
    t.py("make_h5.py", &["dara", "in.hdf5", "--rows", "3000", "--seed", "3"]);
    t.ok(&["convert", "in.hdf5", "--out", "in.parquet", "--format", "dara"]);
    let h5 = t.ok(&["inspect", "in.hdf5", "--json"]);
    let pq = t.ok(&["inspect", "in.parquet", "--json"]);
    let (h5, pq): (serde_json::Value, serde_json::Value) =
        (serde_json::from_str(&h5).unwrap(), serde_json::from_str(&pq).unwrap());
    assert_eq!(h5["rows"], 3000, "{h5}");
    assert!(h5["episodes"].as_u64().unwrap() > 1, "{h5}");
    // Same rows, returns and columns; only the domain default differs (auto-detect reads DARA's
    // flat keys as D4RL, target).
    for k in ["rows", "episodes", "returns", "terminals", "timeouts", "columns", "observation_dims"] {
        assert_eq!(h5[k], pq[k], "{k}");
    }
    let r = &pq["columns"]["rewards"];
    let f = |k: &str| r[k].as_f64().unwrap_or_else(|| panic!("no {k}: {r}"));
    assert!(
        f("min") <= f("p0_1") && f("p0_1") <= f("mean") && f("mean") <= f("p99_9") && f("p99_9") <= f("max"),
        "{r}"
    );
    std::fs::write(t.path("bad.hdf5"), b"not an hdf5 file").unwrap();
    let e = t.fails(&["inspect", "bad.hdf5"]);
    assert!(e.contains("bad.hdf5"), "{e}");
}

#[test]
fn mix_keeps_first_tenth_of_target_and_all_source() {
    let t = TestEnv::new();
    t.py("make_h5.py", &["d4rl-v2", "t.hdf5", "--rows", "5000", "--seed", "1"]);
    t.py("make_h5.py", &["dara", "s.hdf5", "--rows", "3000", "--seed", "2"]);
    t.ok(&["convert", "t.hdf5", "--out", "t.parquet"]);
    t.ok(&["convert", "s.hdf5", "--out", "s.parquet", "--format", "dara"]);
    t.ok(&["mix", "--target", "t.parquet", "--source", "s.parquet", "--out", "m.parquet"]);
    t.ok(&[
        "mix",
        "--target",
        "t.parquet",
        "--source",
        "s.parquet",
        "--out",
        "me.parquet",
        "--both-ends",
        "--target-fraction",
        "0.2",
    ]);
    let out = t.py_code(
        r#"
import numpy as np, polars as pl
t = pl.read_parquet("t.parquet"); s = pl.read_parquet("s.parquet")
m = pl.read_parquet("m.parquet"); me = pl.read_parquet("me.parquet")
assert m.height == 500 + 3000, m.height
assert (m["domain"][:500] == "target").all() and (m["domain"][500:] == "source").all()
assert np.array_equal(m["observations"].to_numpy()[:500], t["observations"].to_numpy()[:500])
assert np.array_equal(m["observations"].to_numpy()[500:], s["observations"].to_numpy())
# medium-expert rule: 500 from the start, 500 from the end
assert me.height == 1000 + 3000
to = t["observations"].to_numpy(); mo = me["observations"].to_numpy()
assert np.array_equal(mo[:500], to[:500]) and np.array_equal(mo[500:1000], to[-500:])
# every episode ends with a flag, also where the selection cut one
for df in (m, me):
    ends = (df["terminals"] | df["timeouts"]).to_numpy()
    ep = df["episode"].to_numpy().astype(np.int64)
    assert ends[-1] and ((np.diff(ep) == 1) == ends[:-1]).all()
print("ok")
"#,
    );
    assert!(out.contains("ok"));
    let s = t.ok(&["inspect", "m.parquet"]);
    assert!(s.contains("rows       3500"), "{s}");
    assert!(s.contains("source=3000") && s.contains("target=500"), "{s}");
}

#[test]
fn inspect_reads_directories_of_hive_shards() {
    let t = TestEnv::new();
    t.py("make_h5.py", &["d4rl-v2", "a.hdf5", "--rows", "1000"]);
    std::fs::create_dir_all(t.path("ds/source=real")).unwrap();
    std::fs::create_dir_all(t.path("ds/source=imagined")).unwrap();
    t.ok(&["convert", "a.hdf5", "--out", "ds/source=real/part-00000.parquet"]);
    t.ok(&["convert", "a.hdf5", "--out", "ds/source=imagined/part-00000.parquet"]);
    t.ok(&["convert", "a.hdf5", "--out", "ds/source=imagined/part-00001.parquet"]);
    let j = t.ok(&["stats", "ds", "--json"]);
    let v: serde_json::Value =
        serde_json::from_str(j.lines().skip_while(|l| !l.starts_with('{')).collect::<Vec<_>>().join("\n").as_str())
            .unwrap();
    assert_eq!(v["rows"], 3000);
    assert_eq!(v["partitions"]["real"], 1000);
    assert_eq!(v["partitions"]["imagined"], 2000);
    let out = t.py_code("import polars as pl; d = pl.scan_parquet('ds', hive_partitioning=True).group_by('source').len().collect(); print(sorted(d.rows()))");
    assert!(out.contains("('imagined', 2000)") && out.contains("('real', 1000)"), "{out}");
}

/// Each bad input: a clear message naming the file and key, a non-zero exit, no output.
#[test]
fn bad_inputs_fail_clearly_without_output() {
    let t = TestEnv::new();
    let cases: &[(&str, &str, &[&str])] = &[
        ("missing-actions", "d4rl-v2", &["missing key `actions`", "float [3000, dim]"]),
        ("rank-rewards", "d4rl-v2", &["key `rewards` has shape [3000, 2]", "float [3000]"]),
        ("short-actions", "d4rl-v2", &["key `actions` has shape [2999, 3]", "[3000, dim]"]),
        ("nan-obs", "d4rl-v2", &["key `observations` has a non-finite value (NaN) at row 7"]),
        ("empty", "d4rl-v2", &["empty dataset"]),
    ];
    for (bad, layout, needles) in cases {
        let input = format!("{bad}.hdf5");
        t.py("make_h5.py", &[layout, &input, "--rows", "3000", "--bad", bad]);
        let out = format!("{bad}.parquet");
        let err = t.fails(&["convert", &input, "--out", &out]);
        assert!(err.contains(&input), "{bad}: message does not name the file: {err}");
        for n in *needles {
            assert!(err.contains(n), "{bad}: expected `{n}` in: {err}");
        }
        assert!(!t.path(&out).exists(), "{bad}: partial output left");
    }
    // Not HDF5 at all, and a truncated HDF5 file.
    std::fs::write(t.path("text.hdf5"), "hello, not hdf5").unwrap();
    let err = t.fails(&["convert", "text.hdf5", "--out", "x.parquet"]);
    assert!(err.contains("text.hdf5") && err.contains("cannot read as HDF5"), "{err}");
    t.py("make_h5.py", &["d4rl-v2", "good.hdf5", "--rows", "3000"]);
    let bytes = std::fs::read(t.path("good.hdf5")).unwrap();
    std::fs::write(t.path("trunc.hdf5"), &bytes[..bytes.len() / 2]).unwrap();
    let err = t.fails(&["convert", "trunc.hdf5", "--out", "y.parquet"]);
    assert!(err.contains("trunc.hdf5"), "{err}");
    let err = t.fails(&["convert", "nope.hdf5", "--out", "z.parquet"]);
    assert!(err.contains("nope.hdf5") && err.contains("no such file"), "{err}");
    // Obs widths that differ between target and source.
    t.py("make_h5.py", &["d4rl-v2", "w11.hdf5", "--rows", "2000", "--obs", "11"]);
    t.py("make_h5.py", &["dara", "w17.hdf5", "--rows", "2000", "--obs", "17"]);
    t.ok(&["convert", "w11.hdf5", "--out", "w11.parquet"]);
    t.ok(&["convert", "w17.hdf5", "--out", "w17.parquet"]);
    let err = t.fails(&["mix", "--target", "w11.parquet", "--source", "w17.parquet", "--out", "wm.parquet"]);
    assert!(err.contains("observation width") && err.contains("w11.parquet") && err.contains("w17.parquet"), "{err}");
    assert!(!t.path("wm.parquet").exists());
    let left: Vec<String> = listing(t.dir.path()).into_iter().filter(|n| n.contains(".tmp-")).collect();
    assert!(left.is_empty(), "temp files left: {left:?}");
}

/// SIGKILL in the middle of a conversion leaves no output, and the next run writes the right
/// file (and sweeps the dead run's temp file).
#[test]
fn killed_convert_leaves_no_output() {
    use std::process::Command;
    let t = TestEnv::new();
    t.py("make_h5.py", &["d4rl-v2", "big.hdf5", "--rows", "600000", "--episode-len", "1000"]);
    // Kill it as soon as its temp file appears (polling, so a loaded machine that reads the
    // HDF5 file slowly still gets caught mid-write; fixed delays missed it under load).
    let mut killed_mid_write = false;
    for _ in 0..5 {
        let mut child = Command::new(common::bin())
            .args(["convert", "big.hdf5", "--out", "big.parquet"])
            .current_dir(t.dir.path())
            .spawn()
            .unwrap();
        let caught = loop {
            if child.try_wait().unwrap().is_some() {
                break false;
            }
            if listing(t.dir.path()).iter().any(|n| n.contains(".tmp-")) {
                break true;
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        };
        child.kill().ok();
        child.wait().unwrap();
        if !caught {
            std::fs::remove_file(t.path("big.parquet")).ok();
            continue;
        }
        assert!(!t.path("big.parquet").exists(), "output exists after SIGKILL while writing");
        assert!(listing(t.dir.path()).iter().any(|n| n.contains(".tmp-")), "the temp file is what it left");
        killed_mid_write = true;
        break;
    }
    assert!(killed_mid_write, "never caught the process while it was writing");
    t.ok(&["convert", "big.hdf5", "--out", "big.parquet"]);
    t.py("check_parquet.py", &["big.parquet", "big.hdf5.npz", "d4rl-v2"]);
    let left: Vec<String> = listing(t.dir.path()).into_iter().filter(|n| n.contains(".tmp-")).collect();
    assert!(left.is_empty(), "stale temp files not swept: {left:?}");
}

/// A stage command never writes over what it reads: an output that is an input, a directory
/// holding one (a stage dir is replaced whole) or a path inside an input directory is refused
/// by name, exit 2, with every input byte for byte as it was.
#[test]
fn an_output_over_an_input_is_refused_and_the_input_kept() {
    let t = TestEnv::new();
    t.ok(&["generate", "--env", "hopper", "--rows", "1500", "--seed", "2", "--out", "d.hdf5"]);
    t.ok(&["convert", "d.hdf5", "--out", "d.parquet"]);
    t.ok(&["fit-model", "--data", "d.parquet", "--direction", "reverse", "--out", "m", "--max-epochs", "1"]);
    std::fs::create_dir_all(t.path("dir")).unwrap();
    std::fs::copy(t.path("d.parquet"), t.path("dir/d.parquet")).unwrap();
    let files = ["d.hdf5", "d.parquet", "dir/d.parquet", "m/model.safetensors"];
    let before: Vec<Vec<u8>> = files.iter().map(|f| std::fs::read(t.path(f)).unwrap()).collect();
    for (args, input) in [
        (vec!["convert", "d.hdf5", "--out", "d.hdf5"], "`hdf5` (d.hdf5)"),
        (vec!["mix", "--target", "d.parquet", "--source", "dir/d.parquet", "--out", "d.parquet"], "`target`"),
        (vec!["fit-model", "--data", "dir/d.parquet", "--direction", "forward", "--out", "dir"], "`data`"),
        (vec!["fit-model", "--data", "dir/d.parquet", "--direction", "forward", "--out", "."], "`data`"),
        (vec!["train", "--data", "dir/d.parquet", "--env", "hopper", "--out", "dir", "--steps", "2"], "`data`"),
        (vec!["predict", "--model", "m", "--data", "d.parquet", "--out", "m/model.safetensors"], "`model`"),
        (vec!["predict", "--model", "m", "--data", "d.parquet", "--out", "d.parquet"], "`data`"),
    ] {
        let o = t.cari(&args);
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {e}");
        assert!(e.contains("would overwrite its input") && e.contains(input), "{args:?}: {e}");
    }
    for (f, b) in files.iter().zip(&before) {
        assert!(&std::fs::read(t.path(f)).unwrap() == b, "{f} changed");
    }
    // Beside the inputs is fine.
    t.ok(&["predict", "--model", "m", "--data", "d.parquet", "--out", "dir/p.parquet"]);
}
