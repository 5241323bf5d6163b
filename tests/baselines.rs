//! The baselines end to end on smoke data with the real binary: CABI (bidirectional double-check
//! imagination + BCQ), BMIL (backward traces + BC with the trace schedule) and DARA (corrected
//! source rewards + BCQ); outputs read back with Python polars.

use crate::common;
use common::{TestEnv, root};

fn run(t: &TestEnv, method: &str) -> String {
    let a = args(method);
    t.ok(&a.iter().map(String::as_str).collect::<Vec<_>>())
}

fn args(method: &str) -> Vec<String> {
    let cfg = root().join("pipelines");
    [
        "pipeline",
        "--env",
        "hopper-medium",
        "--method",
        method,
        "--config-dir",
        cfg.to_str().unwrap(),
        // The paper's text: one BMIL fit and its traces as stages (cdg refits inside BC's
        // training: `bmil_under_cdg_refits_every_epoch_inside_its_train_stage`).
        "--fidelity",
        "paper-text",
        "--set",
        "data.target_rows=3000",
        "--set",
        "data.source_rows=3000",
        "--set",
        "budget.imagine_rows=2000",
    ]
    .map(String::from)
    .to_vec()
}

fn manifest(t: &TestEnv, rel: &str) -> serde_json::Value {
    serde_json::from_str(
        &std::fs::read_to_string(t.path(&format!("data/runs/hopper-medium/smoke/seed0/{rel}"))).unwrap(),
    )
    .unwrap()
}

fn check_score(t: &TestEnv, method: &str, algo: &str) {
    check_score_of(t, method, algo, 2)
}

/// [`check_score`] of a run with `evaluations` curve rows.
fn check_score_of(t: &TestEnv, method: &str, algo: &str, evaluations: usize) {
    let m = manifest(t, &format!("{method}/train/manifest.json"));
    assert_eq!(m["metrics"]["algo"], algo, "{method}");
    assert!(m["metrics"]["final_normalized_score"].as_f64().is_some_and(f64::is_finite), "{method}: {m}");
    let curve = t.path(&format!("data/runs/hopper-medium/smoke/seed0/{method}/train/curve.parquet"));
    let q = t.py_code(&format!(
        "import polars as pl; c = pl.read_parquet('{}'); print(c.height, c['normalized_score'].is_finite().all())",
        curve.display()
    ));
    assert!(q.contains(&format!("{evaluations} True")), "{method}: {q}");
    // The final agent is saved and acts on its own (`cari evaluate --agent <train dir>`).
    let dir = format!("data/runs/hopper-medium/smoke/seed0/{method}/train");
    let e = t.ok(&["evaluate", "--env", "hopper", "--agent", &dir, "--episodes", "1"]);
    assert!(e.contains(&format!("hopper {algo} (original): 1 episodes")), "{method}: {e}");
}

#[test]
fn cabi_bmil_and_dara_run_from_data_to_score() {
    let t = TestEnv::new();
    let cell = t.path("data/runs/hopper-medium/smoke/seed0");

    // CABI: both directions' models (4x400; smoke pins 4x64) and CVAEs; the double check keeps 20% per step; done = 0.
    let out = run(&t, "cabi");
    for s in [
        "fit-model-forward-plain-w64",
        "fit-model-reverse-plain-w64",
        "fit-rollout-policy-forward-s200b256",
        "fit-rollout-policy-reverse-s200b256",
    ] {
        assert!(out.contains(&format!("{s}: running")), "{s}: {out}");
    }
    // `cari fit-rollout-policy --own-budget` with the cell's budget is the cell's CVAE stage.
    let c = manifest(&t, "fit-rollout-policy-forward-s200b256/manifest.json")["config"]["cvae"].clone();
    let mix = format!("{}/mix/data.parquet", cell.display());
    let out_dir = format!("{}/fit-rollout-policy-forward-s200b256", cell.display());
    let (steps, batch, hidden) = (c["steps"].to_string(), c["batch"].to_string(), c["hidden"].to_string());
    let same = t.ok(&[
        "fit-rollout-policy",
        "--direction",
        "forward",
        "--own-budget",
        "--steps",
        &steps,
        "--batch",
        &batch,
        "--hidden",
        &hidden,
        "--data",
        &mix,
        "--out",
        &out_dir,
    ]);
    assert!(same.contains("up to date (same inputs, config and seed), nothing to do"), "{c}: {same}");
    let im = manifest(&t, "cabi/imagine/manifest.json");
    assert_eq!(im["metrics"]["rows"], 2000);
    assert!(im["metrics"]["rejected_by_double_check"].as_u64().unwrap() >= 4 * 2000 - 2000, "{im}");
    let q = t.py_code(&format!(
        "import polars as pl; d = pl.scan_parquet('{}/cabi/merge/data', hive_partitioning=True).filter(pl.col('source') == 'imagined').collect(); print(d.height, d['terminals'].any())",
        cell.display()
    ));
    assert!(q.contains("2000 False"), "{q}");
    let m = manifest(&t, "cabi/train/manifest.json");
    assert_eq!(m["config"]["bcq"]["imagined_per_batch"], 30, "CDG's real ratio 0.7");
    check_score(&t, "cabi", "bcq");

    // BMIL: its own backward model, a 10-step trace from every row of the mix, BC with the
    // trace schedule.
    let out = run(&t, "bmil");
    assert!(out.contains("fit-bmil-backward: running"), "{out}");
    // Its backward model against the simulator, as check-model does for the ensembles: no
    // reward head, an action MSE for its s′ → a net, and the predicted previous state re-simulated
    // (the recorded one sets the floor).
    let ck: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cell.join("check-bmil-backward/check.json")).unwrap()).unwrap();
    let doms = ck["domains"].as_array().unwrap();
    assert_eq!((ck["direction"].as_str(), doms.len()), (Some("reverse"), 2), "{ck}");
    for d in doms {
        let f = |k: &str| d[k].as_f64().unwrap_or(f64::NAN);
        assert!(f("one_step_mse") > 0.0 && f("action_mse") > 0.0 && d.get("reward_mse").is_none(), "{d}");
        assert!(f("resim_mse") >= f("resim_mse_true_state") && f("resim_mse_true_state") >= 0.0, "{d}");
        assert!(!d["multi_step_mse"].as_array().unwrap().is_empty(), "{d}");
    }
    let im = manifest(&t, "bmil/imagine/manifest.json");
    assert_eq!(
        im["metrics"]["rows_per_horizon_step"],
        serde_json::json!(vec![3300; 10]),
        "one trace per row, length 10"
    );
    let q = t.py_code(&format!(
        "import polars as pl\n\
         m = pl.read_parquet('{c}/mix/data.parquet').select('observations').with_row_index('episode')\n\
         i = pl.read_parquet('{c}/bmil/imagine/source=imagined/*.parquet')\n\
         f = i.filter(pl.col('horizon') == 1).with_columns(pl.col('episode').cast(pl.UInt32)).join(m, on='episode', suffix='_m')\n\
         print(f.height, f['next_observations'].to_list() == f['observations_m'].to_list(), float(i['rewards'].abs().max()))",
        c = cell.display()
    ));
    assert_eq!(
        q.split_whitespace().collect::<Vec<_>>(),
        ["3300", "True", "0.0"],
        "traces end in the dataset's states: {q}"
    );
    check_score(&t, "bmil", "bc");
    let q = t.py_code(&format!(
        "import polars as pl; c = pl.read_csv('{}/bmil/train/curve.csv'); print(c['trace_len'].to_list())",
        cell.display()
    ));
    assert!(q.contains("[4.0, 10.0]"), "trace length grows 1 -> 10: {q}");
    // The standalone commands are the same stages: same model and traces, byte for byte.
    let epochs = manifest(&t, "fit-bmil-backward/manifest.json")["config"]["model"]["max_epochs"].to_string();
    t.ok(&["fit-bmil", "--data", &mix, "--out", "alone/fit", "--max-epochs", &epochs]);
    let same = |a: &str, b: &str| std::fs::read(t.path(a)).unwrap() == std::fs::read(cell.join(b)).unwrap();
    assert!(same("alone/fit/model.safetensors", "fit-bmil-backward/model.safetensors"));
    // `cari model check` takes the BMIL model too and gives the stage's numbers.
    std::fs::write(t.path("shift.toml"), "[dynamics]\nbody_mass = { torso = 2.0 }\n").unwrap();
    let out = t.ok(&[
        "model",
        "check",
        "--model",
        "alone/fit",
        "--data",
        &mix,
        "--env",
        "hopper",
        "--source-dynamics",
        "shift.toml",
    ]);
    let alone: serde_json::Value = serde_json::from_str(&out[out.find('{').unwrap()..]).unwrap();
    assert_eq!(alone["domains"], ck["domains"], "{alone}");
    let out = t.ok(&[
        "imagine",
        "--data",
        &mix,
        "--model",
        "alone/fit",
        "--env",
        "hopper",
        "--horizon",
        "10",
        "--noise-scale",
        "40",
        "--out",
        "alone/imagine",
    ]);
    assert!(out.contains("33000 trace rows from 3300 traces"), "{out}");
    let part = "source=imagined/part-00000.parquet";
    assert!(same(&format!("alone/imagine/{part}"), &format!("bmil/imagine/{part}")));
    let e =
        t.cari(&["imagine", "--data", &mix, "--model", "alone/fit", "--env", "hopper", "--rows", "10", "--out", "x"]);
    let msg = String::from_utf8_lossy(&e.stderr);
    assert!(!e.status.success() && msg.contains("cari-bmil-backward") && msg.contains("--noise-scale"), "{msg}");

    // DARA: source rewards change, target rows do not; BCQ on the corrected table.
    run(&t, "dara");
    let q = t.py_code(&format!(
        "import polars as pl\n\
         a = pl.read_parquet('{c}/mix/data.parquet'); b = pl.read_parquet('{c}/dara/dara-reward/data.parquet')\n\
         d = (b['rewards'] - a['rewards']).abs()\n\
         src = a['domain'] == 'source'\n\
         print(int((d.filter(src) > 0).sum()), float(d.filter(~src).max()))",
        c = cell.display()
    ));
    let v: Vec<&str> = q.split_whitespace().collect();
    assert!(v[0].parse::<usize>().unwrap() > 2500 && v[1] == "0.0", "{q}");
    let m = manifest(&t, "dara/dara-reward/manifest.json");
    assert!(m["metrics"]["sas_accuracy"].as_f64().unwrap() > 0.5, "{m}");
    check_score(&t, "dara", "bcq");

    // BMIL's learner on the GPU (lavapipe where there is none): only its train stage reruns,
    // the adapter is in its key and manifest, and the losses summed on the device reach the curve.
    let gpu_args = |method: &str| {
        let mut a = args(method);
        a.extend(["--device".to_string(), "gpu".to_string()]);
        a
    };
    let gpu_args_bmil = gpu_args("bmil");
    let refs: Vec<&str> = gpu_args_bmil.iter().map(String::as_str).collect();
    if !cfg!(feature = "gpu") {
        let e = t.fails(&refs);
        assert!(e.contains("without the GPU backend"), "{e}");
        return;
    }
    if std::env::var("CARI_NO_GPU_TEST").is_ok_and(|v| v == "1") {
        eprintln!("bmil on --device gpu: skipped (CARI_NO_GPU_TEST=1)");
        return;
    }
    let before = std::fs::read(cell.join("fit-bmil-backward/model.safetensors")).unwrap();
    let out = t.ok(&refs);
    assert!(out.contains("ran 1 of 10 stages") && out.contains("fit-bmil-backward: up to date"), "{out}");
    assert!(out.contains("train: rerunning because config `device` added") && out.contains(" via "), "{out}");
    assert_eq!(std::fs::read(cell.join("fit-bmil-backward/model.safetensors")).unwrap(), before);
    let m = manifest(&t, "bmil/train/manifest.json");
    let device = m["metrics"]["device"].as_str().unwrap_or_default().to_string();
    assert!(!device.is_empty() && m["config"]["device"] == device.as_str(), "{m}");
    check_score(&t, "bmil", "bc");
    let q = t.py_code(&format!(
        "import polars as pl; c = pl.read_csv('{}/bmil/train/curve.csv'); print(c['bc_loss'].is_finite().all(), (c['bc_loss'] > 0).all())",
        cell.display()
    ));
    assert!(q.contains("True True"), "bc_loss read back from the device: {q}");
    // BCQ on the GPU: DARA's cell again, only its train stage reruns (20 steps: lavapipe runs a
    // smoke BCQ step in ~0.2 s), with the four losses summed on the device in its curve.
    let mut dara = gpu_args("dara");
    dara.extend(["--set", "budget.train_steps=20", "--set", "budget.eval_every=10"].map(String::from));
    let out = t.ok(&dara.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(out.contains("ran 1 of ") && out.contains("dara-reward: up to date"), "{out}");
    assert!(out.contains("config `device` added") && out.contains(" via "), "{out}");
    let m = manifest(&t, "dara/train/manifest.json");
    assert!(m["config"]["device"].as_str().is_some_and(|d| d == m["metrics"]["device"]), "{m}");
    check_score(&t, "dara", "bcq");
    let q = t.py_code(&format!(
        "import polars as pl; c = pl.read_csv('{}/dara/train/curve.csv')\n\
         print(all(c[k].is_finite().all() for k in ['critic_loss', 'actor_loss', 'vae_loss', 'q_mean']), (c['vae_loss'] > 0).all())",
        cell.display()
    ));
    assert!(q.contains("True True"), "BCQ's losses read back from the device: {q}");
    // TD3+BC on the GPU, on the same D_total (its own stage dir, `dara/train-td3bc`).
    let mut td3bc = dara.clone();
    td3bc.extend(["--learner", "td3bc"].map(String::from));
    let out = t.ok(&td3bc.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(out.contains("train-td3bc: running"), "{out}");
    let m = manifest(&t, "dara/train-td3bc/manifest.json");
    assert!(m["config"]["device"].as_str().is_some_and(|d| d == m["metrics"]["device"]), "{m}");
    assert!(m["metrics"]["final_normalized_score"].as_f64().is_some_and(f64::is_finite), "{m}");
    let q = t.py_code(&format!(
        "import polars as pl; c = pl.read_csv('{}/dara/train-td3bc/curve.csv')\n\
         print(all(c[k].is_finite().all() for k in ['critic_loss', 'actor_loss', 'q_mean']))",
        cell.display()
    ));
    assert!(q.contains("True"), "TD3+BC's losses read back from the device: {q}");
    // IQL on the GPU, on the same D_total (`dara/train-iql`): its four losses in the curve.
    let mut iql = dara.clone();
    iql.extend(["--learner", "iql"].map(String::from));
    let out = t.ok(&iql.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(out.contains("train-iql: running"), "{out}");
    let m = manifest(&t, "dara/train-iql/manifest.json");
    assert!(m["config"]["device"].as_str().is_some_and(|d| d == m["metrics"]["device"]), "{m}");
    assert!(m["metrics"]["final_normalized_score"].as_f64().is_some_and(f64::is_finite), "{m}");
    let q = t.py_code(&format!(
        "import polars as pl; c = pl.read_csv('{}/dara/train-iql/curve.csv')\n\
         print(all(c[k].is_finite().all() for k in ['value_loss', 'critic_loss', 'actor_loss', 'q_mean']))",
        cell.display()
    ));
    assert!(q.contains("True"), "IQL's losses read back from the device: {q}");
}

/// BMIL under `cdg` runs as CDG's trainer does: the train stage reads the mix and refits the
/// backward model before every 250-step epoch, with new traces at the schedule's length; no
/// fit, imagine or merge stage. Another learner has no traces to train on and is refused.
#[test]
fn bmil_under_cdg_refits_every_epoch_inside_its_train_stage() {
    let t = TestEnv::new();
    let mut a = args("bmil");
    a[8] = "cdg".into();
    a.extend(["--set", "budget.train_steps=750", "--set", "budget.eval_every=250"].map(String::from));
    let refs: Vec<&str> = a.iter().map(String::as_str).collect();
    let out = t.ok(&refs);
    assert!(out.contains("ran 6 of 6 stages") && !out.contains("fit-bmil-backward"), "{out}");
    for k in 0..3 {
        assert!(out.contains(&format!("bmil refit {k} of 3: ")), "refit {k}: {out}");
    }
    let m = manifest(&t, "bmil+cdg/train/manifest.json");
    assert_eq!(m["config"]["refit"]["epoch_steps"], 250, "{m}");
    assert_eq!(m["config"]["refit"]["model"]["holdout_last_batch"], true, "{m}");
    assert_eq!(m["metrics"]["refits"], 3, "{m}");
    // threshold_linear_fn scaled to 3 epochs: 1 until 0.75, then up to 10 at 3.
    assert_eq!(m["metrics"]["refit_trace_len"], serde_json::json!([1, 2, 6]), "{m}");
    assert!(m["metrics"]["refit_fit_epochs"].as_array().unwrap().iter().all(|e| e == 4), "smoke's epoch cap: {m}");
    check_score_of(&t, "bmil+cdg", "bc", 3);
    let cell = t.path("data/runs/hopper-medium/smoke/seed0");
    let q = t.py_code(&format!(
        "import polars as pl; c = pl.read_csv('{}/bmil+cdg/train/curve.csv'); print(c['trace_len'].to_list(), c['model_holdout_mse'].is_finite().all())",
        cell.display()
    ));
    assert!(q.contains("[1.0, 2.0, 6.0] True"), "{q}");
    // The last refit's model is kept beside the agent, in BMIL's format.
    let model = cell.join("bmil+cdg/train/model.safetensors");
    let (_, meta) = cari::nn::safetensors::load(&model).unwrap();
    assert_eq!(meta["format"], cari::models::bmil::FORMAT);
    assert!(t.ok(&refs).contains("train: up to date"));
    let mut td3bc = a.clone();
    td3bc.extend(["--learner".to_string(), "td3bc".to_string()]);
    let e = t.fails(&td3bc.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("bmil.refit_every_epoch") && e.contains("td3bc"), "{e}");
    let e = t.fails(&[refs.clone(), vec!["--set", "bmil.epochs=0"]].concat());
    assert!(e.contains("bmil.epochs"), "{e}");
}
