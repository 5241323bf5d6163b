//! Dynamics ensembles on data made by env rollouts: they learn (holdout MSE well below the
//! target variance), are bit-identical for 1 and 2 threads, cache like stages, load from
//! Python, and `predict` writes a table Polars reads.

use crate::common;
use common::TestEnv;

/// 8000 rows: the 200-wide fits below still learn with room (elite holdout MSE / target
/// variance 0.16 reverse at 6 epochs, 0.12 context and 0.15 forward at 5, against the 0.2 bar)
/// at under half of 12000 rows' time (6.7 vs 16 s a fit on 2 threads).
fn data(t: &TestEnv) {
    t.ok(&["generate", "--env", "hopper", "--rows", "8000", "--seed", "5", "--out", "d.hdf5"]);
    t.ok(&["convert", "d.hdf5", "--out", "d.parquet"]);
}

fn manifest(t: &TestEnv, dir: &str) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(t.path(dir).join("manifest.json")).unwrap()).unwrap()
}

#[test]
fn reverse_ensemble_learns_and_is_thread_count_independent() {
    let t = TestEnv::new();
    data(&t);
    let args = |threads: &'static str, out: &'static str| {
        vec![
            "--threads",
            threads,
            "fit-model",
            "--data",
            "d.parquet",
            "--direction",
            "reverse",
            "--out",
            out,
            "--max-epochs",
            "6",
            "--seed",
            "3",
        ]
    };
    t.ok(&args("1", "m1"));
    t.ok(&args("2", "m2"));
    let a = std::fs::read(t.path("m1/model.safetensors")).unwrap();
    let b = std::fs::read(t.path("m2/model.safetensors")).unwrap();
    assert!(a == b, "weights differ between 1 and 2 threads");
    let m = manifest(&t, "m1");
    let mse = m["metrics"]["elite_holdout_mse"].as_f64().unwrap();
    let var = m["metrics"]["holdout_target_variance"].as_f64().unwrap();
    assert!(mse < 0.2 * var, "holdout MSE {mse} not well below target variance {var}");
    assert_eq!(m["metrics"]["epoch_log"].as_array().unwrap().len(), 6);
    assert_eq!(m["metrics"]["epoch_log"][0]["holdout_mse"].as_array().unwrap().len(), 7);
    assert_eq!(m["metrics"]["elites"].as_array().unwrap().len(), 5);
    // Cached: the same command does nothing.
    let again = t.ok(&args("1", "m1"));
    assert!(again.contains("up to date"), "{again}");
    // Another seed gives other weights.
    t.ok(&[
        "fit-model",
        "--data",
        "d.parquet",
        "--direction",
        "reverse",
        "--out",
        "m3",
        "--max-epochs",
        "1",
        "--seed",
        "4",
    ]);
    assert_ne!(std::fs::read(t.path("m3/model.safetensors")).unwrap(), a);
    // Loadable from Python (safetensors + numpy), with the scaler and elites in the header.
    let out = t.py_code(
        r#"
import json
from safetensors import safe_open
with safe_open("m1/model.safetensors", "numpy") as f:
    meta = f.metadata()
    w = f.get_tensor("member0.hidden0.weight")
    print(w.shape, meta["direction"], len(json.loads(meta["elites"])), f.get_tensor("scaler.std").shape)
"#,
    );
    assert!(out.contains("(14, 200) reverse 5 (14,)"), "{out}");
}

/// A fit killed with SIGKILL resumes from its last saved epoch and ends with the same model
/// and log, byte for byte, as an uninterrupted one; the saved state is removed on success.
#[test]
fn killed_fit_resumes_to_the_same_model() {
    let t = TestEnv::new();
    data(&t);
    let args = |out: &'static str| {
        vec![
            "fit-model",
            "--data",
            "d.parquet",
            "--direction",
            "reverse",
            "--context",
            "linear",
            "--out",
            out,
            "--max-epochs",
            "12",
            "--checkpoint-every-s",
            "0",
            // Resuming does not depend on the width; 200-wide members made this 45 s.
            "--hidden",
            "64",
        ]
    };
    t.ok(&args("a"));
    t.kill_after_first_save(&args("b"), "b");
    // An unreadable state stops the rerun with the way out, and leaves no output.
    let state = t.resume_state("b").unwrap();
    let saved = std::fs::read(&state).unwrap();
    std::fs::write(&state, &saved[..saved.len() / 2]).unwrap();
    let e = t.fails(&args("b"));
    assert!(e.contains("cannot be read; remove") && e.contains(".b.resume-"), "{e}");
    assert!(!t.path("b/manifest.json").exists());
    std::fs::write(&state, &saved).unwrap();
    let log = t.ok(&args("b"));
    assert!(log.contains("resuming at epoch"), "{log}");
    for f in ["model.safetensors", "training-log.csv"] {
        assert!(
            std::fs::read(t.path("a").join(f)).unwrap() == std::fs::read(t.path("b").join(f)).unwrap(),
            "{f} differs"
        );
    }
    let (ma, mb) = (manifest(&t, "a"), manifest(&t, "b"));
    assert_eq!(ma["metrics"]["epoch_log"], mb["metrics"]["epoch_log"]);
    assert!(t.resume_state("b").is_none(), "saved state left behind after success");
}

/// CDG's CABI model (`--recipe offlinerl`): raw inputs (an identity scaler), OfflineRL's holdout
/// of ⌊0.2·n⌋ + 1 rows, exactly the epochs asked for, a model that learns; killed after its
/// first saved epoch it resumes to the same bytes (its bootstrap is drawn per epoch). A MOPO
/// fit's saved config names no recipe, so no existing fit changed its key or bytes.
#[test]
fn offlinerl_recipe_fits_as_cdgs_cabi_and_resumes() {
    let t = TestEnv::new();
    data(&t);
    let args = |out: &'static str, recipe: &'static str| {
        let mut a = vec![
            "fit-model",
            "--data",
            "d.parquet",
            "--direction",
            "forward",
            "--recipe",
            recipe,
            "--max-epochs",
            "20",
            "--max-rows",
            "3000",
            "--keep-terminals",
            "--hidden",
            "64",
            "--checkpoint-every-s",
            "0",
            "--out",
            out,
        ];
        if recipe == "offlinerl" {
            a.push("--fixed-epochs");
        }
        a
    };
    t.ok(&args("a", "offlinerl"));
    let m = manifest(&t, "a");
    assert_eq!((m["metrics"]["holdout_rows"].as_u64(), m["metrics"]["train_rows"].as_u64()), (Some(601), Some(2399)));
    assert_eq!(m["metrics"]["epoch_log"].as_array().unwrap().len(), 20, "{m}");
    assert!(m["metrics"]["stop_reason"].as_str().unwrap().starts_with("fixed_epochs"), "{m}");
    // It learns, slowly: on raw inputs the NLL weights the velocities little, and 20 epochs of
    // 2400 rows leave the holdout MSE near the target variance (0.198 against 0.200; a PyTorch
    // replica of the recipe, benches/offlinerl_xcheck.py, gives 0.202 against 0.207 here, and
    // both fall to 0.47 x the variance by 60 epochs of the 8000 rows).
    let first = m["metrics"]["epoch_log"][0]["holdout_mse"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap());
    let first = first.fold(f64::INFINITY, f64::min);
    let mse = m["metrics"]["elite_holdout_mse"].as_f64().unwrap();
    assert!(mse < 0.9 * first, "elite holdout MSE {mse}, first epoch's best {first}: no learning");
    let (e, meta) = cari::models::Ensemble::load(&t.path("a/model.safetensors")).unwrap();
    assert_eq!(e.cfg.recipe, cari::models::ensemble::Recipe::Offlinerl);
    assert!(e.scaler.mean.iter().all(|v| *v == 0.0) && e.scaler.std.iter().all(|v| *v == 1.0), "{:?}", e.scaler);
    assert!(meta["config"].contains("\"recipe\":\"offlinerl\",\"fixed_epochs\":true"), "{}", meta["config"]);
    t.kill_after_first_save(&args("b", "offlinerl"), "b");
    let log = t.ok(&args("b", "offlinerl"));
    assert!(log.contains("resuming at epoch"), "{log}");
    for f in ["model.safetensors", "training-log.csv"] {
        assert!(
            std::fs::read(t.path("a").join(f)).unwrap() == std::fs::read(t.path("b").join(f)).unwrap(),
            "{f} differs"
        );
    }
    t.ok(&args("c", "mopo"));
    let (mopo, meta) = cari::models::Ensemble::load(&t.path("c/model.safetensors")).unwrap();
    assert!(!meta["config"].contains("recipe") && !meta["config"].contains("fixed_epochs"), "{}", meta["config"]);
    assert_eq!(manifest(&t, "c")["metrics"]["holdout_rows"].as_u64(), Some(600), "MOPO's ⌊0.2·n⌋");
    assert!(mopo.scaler.std.iter().any(|v| *v != 1.0), "MOPO standardises its inputs");
}

#[test]
fn cari_and_forward_models_fit_and_predict() {
    let t = TestEnv::new();
    data(&t);
    t.ok(&[
        "fit-model",
        "--data",
        "d.parquet",
        "--direction",
        "reverse",
        "--context",
        "linear",
        "--out",
        "cari",
        "--max-epochs",
        "5",
    ]);
    t.ok(&["fit-model", "--data", "d.parquet", "--direction", "forward", "--out", "fwd", "--max-epochs", "5"]);
    for dir in ["cari", "fwd"] {
        let m = manifest(&t, dir);
        let mse = m["metrics"]["elite_holdout_mse"].as_f64().unwrap();
        let var = m["metrics"]["holdout_target_variance"].as_f64().unwrap();
        assert!(mse < 0.2 * var, "{dir}: holdout MSE {mse} vs variance {var}");
        t.ok(&["predict", "--model", dir, "--data", "d.parquet", "--out", &format!("{dir}-pred.parquet")]);
    }
    let out = t.py_code(
        r#"
import numpy as np, polars as pl
for name in ["cari", "fwd"]:
    p = pl.read_parquet(f"{name}-pred.parquet")
    assert p.schema["pred_state"] == pl.Array(pl.Float32, 11), p.schema
    err = ((p["pred_state"].to_numpy() - p["true_state"].to_numpy()) ** 2).mean()
    var = p["true_state"].to_numpy().var(axis=0).mean()
    assert err < 0.2 * var, (name, err, var)
    print(name, p.height, round(float(err), 5), round(float(var), 5))
"#,
    );
    assert!(out.contains("cari 8000") && out.contains("fwd 8000"), "{out}");
    let e =
        t.fails(&["fit-model", "--data", "d.parquet", "--direction", "forward", "--context", "linear", "--out", "bad"]);
    assert!(e.contains("reverse models only"), "{e}");
    assert!(!t.path("bad").exists());
}

#[test]
fn rollout_policy_fits_and_loads_from_python() {
    let t = TestEnv::new();
    data(&t);
    // The same fit into `out`, with `extra` flags.
    let args = |out: &'static str, extra: &[&'static str]| {
        let mut a = vec![
            "fit-rollout-policy",
            "--data",
            "d.parquet",
            "--direction",
            "reverse",
            "--out",
            out,
            "--steps",
            "300",
            "--seed",
            "2",
            // Fitting, Python loading and resuming do not depend on the width; ROMI's 750 made
            // this test 50 s (it learns as well at 128: recon 0.29 -> 0.13 either way).
            "--hidden",
            "128",
        ];
        a.extend_from_slice(extra);
        a
    };
    let o = t.ok(&args("p", &[]));
    assert!(o.contains("300 steps"), "{o}");
    let m = manifest(&t, "p");
    let (first, last) = (m["metrics"]["first_recon"].as_f64().unwrap(), m["metrics"]["final_recon"].as_f64().unwrap());
    assert!(last < first, "recon {first} -> {last}");
    assert!(t.ok(&args("p", &[])).contains("up to date"));
    let out = t.py_code(
        r#"
from safetensors.numpy import load_file
w = load_file("p/policy.safetensors")
print(w["enc1.weight"].shape, w["dec3.weight"].shape, w["mean.weight"].shape)
"#,
    );
    assert!(out.contains("(14, 128) (128, 3) (128, 6)"), "{out}");
    // Killed after its first saved state, a rerun resumes there and ends with the same policy
    // and log, byte for byte, as the uninterrupted fit above. A state after every step: on an
    // AVX-512 EPYC the 300 steps take under 0.1 s, so a 0.1 s period saved none (2 of 3 runs).
    let args = args("q", &["--checkpoint-every-s", "0"]);
    t.kill_after_first_save(&args, "q");
    let log = t.ok(&args);
    assert!(log.contains("resuming at step"), "{log}");
    for f in ["policy.safetensors", "training-log.csv"] {
        assert!(
            std::fs::read(t.path("p").join(f)).unwrap() == std::fs::read(t.path("q").join(f)).unwrap(),
            "{f} differs"
        );
    }
    assert_eq!(m["metrics"]["log"], manifest(&t, "q")["metrics"]["log"]);
    assert!(t.resume_state("q").is_none(), "saved state left behind after success");
}

#[test]
fn model_check_compares_with_the_simulator_per_domain() {
    let t = TestEnv::new();
    std::fs::write(t.path("shift.toml"), "[dynamics]\nbody_mass = { torso = 2.0 }\n").unwrap();
    t.ok(&["generate", "--env", "hopper", "--rows", "6000", "--seed", "1", "--out", "tg.hdf5"]);
    t.ok(&[
        "generate",
        "--env",
        "hopper",
        "--dynamics",
        "shift.toml",
        "--rows",
        "6000",
        "--seed",
        "2",
        "--out",
        "sr.hdf5",
    ]);
    t.ok(&["convert", "tg.hdf5", "--out", "tg.parquet"]);
    t.ok(&["convert", "sr.hdf5", "--out", "sr.parquet", "--domain", "source"]);
    t.ok(&[
        "mix",
        "--target",
        "tg.parquet",
        "--source",
        "sr.parquet",
        "--out",
        "mix.parquet",
        "--target-fraction",
        "0.5",
    ]);
    t.ok(&[
        "fit-model",
        "--data",
        "mix.parquet",
        "--direction",
        "reverse",
        "--context",
        "linear",
        "--out",
        "m",
        "--max-epochs",
        "4",
    ]);
    let e = t.fails(&["model", "check", "--model", "m", "--data", "mix.parquet", "--env", "hopper"]);
    assert!(e.contains("--source-dynamics"), "{e}");
    let out = t.ok(&[
        "model",
        "check",
        "--model",
        "m",
        "--data",
        "mix.parquet",
        "--env",
        "hopper",
        "--source-dynamics",
        "shift.toml",
        "--rows",
        "200",
        "--horizon",
        "3",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out[out.find('{').unwrap()..]).unwrap();
    let doms = v["domains"].as_array().unwrap();
    assert_eq!(doms.len(), 2);
    for d in doms {
        // The recorded state replays exactly in its own dynamics (float32 rounding only)...
        assert!(d["resim_mse_true_state"].as_f64().unwrap() < 1e-9, "{d}");
        // ...and the model's prediction is close but not exact.
        let (one, resim) = (d["one_step_mse"].as_f64().unwrap(), d["resim_mse"].as_f64().unwrap());
        assert!(one > 0.0 && one < 0.5 && resim > 0.0, "{d}");
        let m = d["multi_step_mse"].as_array().unwrap();
        assert_eq!(m.len(), 3);
        assert!(m[2].as_f64().unwrap() > m[0].as_f64().unwrap(), "errors compound: {d}");
    }
    // Simulating source rows in the wrong (original) dynamics breaks the exact replay: the check
    // really uses each domain's simulator.
    std::fs::write(t.path("none.toml"), "[dynamics]\n").unwrap();
    let out = t.ok(&[
        "model",
        "check",
        "--model",
        "m",
        "--data",
        "mix.parquet",
        "--env",
        "hopper",
        "--source-dynamics",
        "none.toml",
        "--rows",
        "200",
        "--horizon",
        "1",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out[out.find('{').unwrap()..]).unwrap();
    let src = v["domains"].as_array().unwrap().iter().find(|d| d["domain"] == "source").unwrap().clone();
    assert!(src["resim_mse_true_state"].as_f64().unwrap() > 1e-6, "{src}");
}

/// The CaDM-style history context: a reverse model reading the 3 preceding transitions fits,
/// and predict, model check and imagine feed it the same windows (its manifest says which
/// context it used).
#[test]
fn history_context_model_fits_and_serves_every_consumer() {
    let t = TestEnv::new();
    t.ok(&["generate", "--env", "hopper", "--rows", "4000", "--out", "d.hdf5"]);
    t.ok(&["convert", "d.hdf5", "--out", "d.parquet"]);
    t.ok(&[
        "fit-model",
        "--data",
        "d.parquet",
        "--direction",
        "reverse",
        "--context",
        "history",
        "--out",
        "m",
        "--max-epochs",
        "15",
    ]);
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(t.path("m/manifest.json")).unwrap()).unwrap();
    assert_eq!(m["metrics"]["label"], "reverse-history");
    let (mse, var) = (
        m["metrics"]["elite_holdout_mse"].as_f64().unwrap(),
        m["metrics"]["holdout_target_variance"].as_f64().unwrap(),
    );
    assert!(mse < 0.2 * var, "holdout MSE {mse} vs target variance {var}");
    t.ok(&["predict", "--model", "m", "--data", "d.parquet", "--out", "p.parquet"]);
    t.ok(&["model", "check", "--model", "m", "--data", "d.parquet", "--env", "hopper"]);
    let out =
        t.ok(&["imagine", "--data", "d.parquet", "--model", "m", "--env", "hopper", "--rows", "1000", "--out", "im"]);
    assert!(out.contains("1000 imagined rows"), "{out}");
    let e =
        t.fails(&["fit-model", "--data", "d.parquet", "--direction", "forward", "--context", "history", "--out", "f"]);
    assert!(e.contains("reverse models only"), "{e}");
}
