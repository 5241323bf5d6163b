//! The stage contract end to end: `cari pipeline` twice (second run does nothing), a config
//! change reruns exactly the dependent stages and `cari status` says why, `--force`, and bad
//! configs.

use crate::common;
use common::{TestEnv, root};

fn cell(extra: &[&str]) -> Vec<String> {
    let cfg = root().join("pipelines");
    let mut a = vec![
        "pipeline".to_string(),
        "--env".into(),
        "walker2d-medium-expert".into(),
        "--profile".into(),
        "smoke".into(),
        "--config-dir".into(),
        cfg.to_string_lossy().into_owned(),
        // The stage contract on the paper-text graph (11 stages for cari); the cdg preset's
        // switches have tests of their own (tests/config.rs, tests/imagine.rs, tests/study.rs).
        "--fidelity".into(),
        "paper-text".into(),
        "--set".into(),
        "data.target_rows=4000".into(),
        "--set".into(),
        "data.source_rows=3000".into(),
    ];
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

#[test]
fn second_run_skips_everything_and_changes_rerun_what_depends_on_them() {
    let t = TestEnv::new();
    let args = cell(&[]);
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    let first = t.ok(&a);
    assert!(first.contains("ran 11 of 11 stages"), "{first}");
    assert!(first.contains("using the uniform-random policy instead"), "stand-in must be announced: {first}");
    let second = t.ok(&a);
    assert!(second.contains("all 11 stages up to date, nothing to do"), "{second}");
    for s in [
        "generate-target",
        "convert-target",
        "generate-source",
        "convert-source",
        "mix",
        "fit-model-reverse-context-w64",
        "fit-rollout-policy-reverse",
    ] {
        assert!(second.contains(&format!("{s}: up to date, skipped")), "{second}");
    }
    let dir = t.path("data/runs/walker2d-medium-expert/smoke/seed0");
    assert!(dir.join("resolved-config.toml").exists());
    // The cell's own copy sits beside its method's stages (the seed dir's is the last cell's).
    let own = std::fs::read_to_string(dir.join("cari/resolved-config.toml")).unwrap();
    assert!(own.contains("method = \"cari\"") && own.contains("[learner.bcq]"), "{own}");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("generate-target/manifest.json")).unwrap()).unwrap();
    assert_eq!(m["config"]["behavior_used"], "random (stand-in for medium-expert)");
    assert_eq!(m["metrics"]["rows"], 4000);
    let mix: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("mix/manifest.json")).unwrap()).unwrap();
    assert_eq!(mix["metrics"]["target_rows"], 400);
    assert_eq!(mix["metrics"]["both_ends"], true);
    let mix_bytes = std::fs::read(dir.join("mix/data.parquet")).unwrap();

    // Status explains a change before running it.
    let mut st: Vec<String> = args.clone();
    st[0] = "status".into();
    st.extend(["--set".into(), "source.dynamics.body_mass.torso=3.0".into()]);
    let s = t.ok(&st.iter().map(String::as_str).collect::<Vec<_>>());
    let line =
        |name: &str| s.lines().find(|l| l.trim_start().starts_with(&format!("{name} "))).unwrap_or("").to_string();
    assert!(
        line("generate-source").contains("will rerun: config `dynamics.body_mass.torso` changed: 2.0 -> 3.0"),
        "{s}"
    );
    assert!(line("generate-target").ends_with("up to date"), "{s}");
    assert!(line("mix").contains("up to date; reruns if the output of convert-source changes"), "{s}");
    assert!(line("fit-model-reverse-context-w64").contains("reruns if the output of mix changes"), "{s}");

    let args2 = cell(&["--set", "source.dynamics.body_mass.torso=3.0"]);
    let third = t.ok(&args2.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(third.contains("ran 9 of 11 stages"), "{third}");
    assert!(third.contains("generate-target: up to date, skipped"), "{third}");
    assert!(third.contains("convert-source: rerunning because input `hdf5` changed"), "{third}");

    // Back to the original config: same bytes as the first time (determinism).
    t.ok(&a);
    assert_eq!(std::fs::read(dir.join("mix/data.parquet")).unwrap(), mix_bytes);

    // --force reruns one stage; identical output bytes keep downstream stages cached.
    let forced = t.ok(&cell(&["--force", "convert-target"]).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(forced.contains("convert-target: forced rerun") && forced.contains("ran 1 of 11"), "{forced}");
    assert!(forced.contains("mix: up to date, skipped"), "{forced}");

    // The mixed table reads in polars with both domains.
    let out = t.py_code(&format!(
        "import polars as pl; d = pl.read_parquet('{}'); print(sorted(d.group_by('domain').len().rows()))",
        dir.join("mix/data.parquet").display()
    ));
    assert!(out.contains("('source', 3000)") && out.contains("('target', 400)"), "{out}");
    let leftovers: Vec<String> =
        common::listing(&dir).into_iter().filter(|n| n.contains(".tmp-") || n.contains(".old-")).collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    // A damaged output is never taken as up to date: truncated, deleted or edited, the stage
    // that wrote it is rebuilt, and what reads it only if the new bytes differ (they do not).
    let verify = t.ok(&["verify", "data/runs"]);
    assert!(verify.contains("11 stages") && verify.contains("all intact"), "{verify}");
    assert!(!verify.contains(" 0 hard links"), "merge's links to the mix and the shards count once: {verify}");
    let mix_file = dir.join("mix/data.parquet");
    let f = std::fs::OpenOptions::new().write(true).open(&mix_file).unwrap();
    f.set_len(mix_bytes.len() as u64 / 2).unwrap();
    drop(f);
    // A standalone stage command refuses the damaged file, naming the stage that wrote it.
    let mix_arg = mix_file.to_str().unwrap();
    let e = t.fails(&["fit-model", "--data", mix_arg, "--direction", "reverse", "--out", "fm"]);
    assert!(e.contains("written by stage `mix`") && e.contains("was truncated"), "{e}");
    assert!(!t.path("fm").exists());
    let healed = t.ok(&a);
    // merge's D_total links the same file, so it was truncated too.
    assert!(healed.contains("mix: rebuilding because output `data.parquet` was truncated"), "{healed}");
    assert!(healed.contains("merge: rebuilding because output `data/source=real/"), "{healed}");
    assert!(healed.contains("ran 2 of 11") && healed.contains("fit-model-reverse-context-w64: up to date"), "{healed}");
    assert_eq!(std::fs::read(&mix_file).unwrap(), mix_bytes);

    let conv = dir.join("convert-source/data.parquet");
    let conv_bytes = std::fs::read(&conv).unwrap();
    std::fs::remove_file(&conv).unwrap();
    let healed = t.ok(&a);
    assert!(healed.contains("output `data.parquet` is missing") && healed.contains("ran 1 of 11"), "{healed}");
    assert!(healed.contains("mix: up to date"), "the rebuilt bytes are the same: {healed}");
    assert_eq!(std::fs::read(&conv).unwrap(), conv_bytes);

    let check = dir.join("check-model-reverse-context-w64/check.json");
    let mut c = std::fs::read(&check).unwrap();
    let k = c.iter().position(|b| b.is_ascii_digit()).unwrap();
    c[k] = if c[k] == b'7' { b'8' } else { b'7' };
    std::fs::write(&check, &c).unwrap();
    let mut st = args.clone();
    st[0] = "status".into();
    let s = t.ok(&st.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(s.contains("will rebuild: output `check.json` changed since it was written"), "{s}");
    let v = t.cari(&["verify", "data/runs"]);
    let vout = String::from_utf8_lossy(&v.stdout);
    assert!(
        !v.status.success() && vout.contains("check-model-reverse-context-w64: output `check.json` changed"),
        "{vout}"
    );
    let healed = t.ok(&a);
    assert!(
        healed.contains("ran 1 of 11") && healed.contains("check-model-reverse-context-w64: rebuilding"),
        "{healed}"
    );
    assert!(t.ok(&["verify", "data/runs"]).contains("all intact"));
    // A touched file with the same bytes is no damage: one hash, no rebuild.
    let now = std::time::SystemTime::now();
    std::fs::File::options().write(true).open(&mix_file).unwrap().set_modified(now).unwrap();
    assert!(t.ok(&a).contains("all 11 stages up to date"));
}

#[test]
fn methods_plan_their_own_stages() {
    let t = TestEnv::new();
    let mut a = cell(&["--set", "data.target_rows=2000", "--set", "data.source_rows=2000"]);
    let run = |a: &Vec<String>| t.ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    a.extend(["--method".into(), "bcq".into()]);
    assert!(run(&a).contains("ran 6 of 6 stages"), "bcq fits no model");
    let n = a.len();
    a[n - 1] = "fomi".into();
    let out = run(&a);
    assert!(out.contains("ran 6 of 11 stages") && out.contains("fit-model-forward-plain-w64: running"), "{out}");
    // `cari fit-model` with the cell's settings into the cell's stage dir is the cell's stage: a
    // second core can fit one of CABI's directions beside the cell, and the cell skips it.
    let dir = t.path("data/runs/walker2d-medium-expert/smoke/seed0");
    let fit = dir.join("fit-model-forward-plain-w64");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fit.join("manifest.json")).unwrap()).unwrap();
    let c = &m["config"];
    let num = |k: &str| c[k].as_u64().unwrap_or_else(|| panic!("config {k}: {c}")).to_string();
    let mix = dir.join("mix/data.parquet");
    let mut standalone: Vec<String> =
        ["fit-model", "--direction", "forward", "--context", "none", "--seed", "0"].map(String::from).into();
    for (flag, key) in [("--members", "members"), ("--elites", "elites")] {
        standalone.extend([flag.into(), num(key)]);
    }
    // The width is keyed only where it is not the default (older keys stay valid).
    if c.get("hidden").is_some() {
        standalone.extend(["--hidden".into(), num("hidden")]);
    }
    standalone.extend(["--max-epochs".into(), num("max_epochs"), "--max-rows".into(), num("max_rows")]);
    if c["exclude_terminals"] == false {
        standalone.push("--keep-terminals".into());
    }
    standalone.extend(["--data".into(), mix.to_string_lossy().into_owned()]);
    standalone.extend(["--out".into(), fit.to_string_lossy().into_owned()]);
    let same = run(&standalone);
    assert!(same.contains("up to date (same inputs, config and seed), nothing to do"), "{same}");
    a[n - 1] = "romi".into();
    // `--only STAGE` runs one stage with the cell's config, once what it reads is up to date.
    let mut only = a.clone();
    only.extend(["--only".into(), "train".into()]);
    let e = t.fails(&only.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        e.contains("--only train: it reads the output of merge, not up to date yet: run it first (`--until merge`)"),
        "{e}"
    );
    assert!(!dir.join("fit-model-reverse-plain-w64").exists(), "a refused --only runs nothing");
    let n_only = only.len();
    only[n_only - 1] = "fit-model-reverse-plain-w64".into();
    let out = run(&only);
    assert!(out.contains("ran 1 of 1 stages") && out.contains("fit-model-reverse-plain-w64: running"), "{out}");
    let out = run(&a);
    assert!(
        out.contains("fit-model-reverse-plain-w64: up to date") && out.contains("fit-rollout-policy-reverse: running"),
        "{out}"
    );
    // Every stage command, run with the cell's settings into the cell's stage dir, is the
    // cell's stage: same key, so it does nothing (the typed specs of pipeline::task).
    let cfg_of = |stage: &str| -> serde_json::Value {
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(stage).join("manifest.json")).unwrap()).unwrap();
        m["config"].clone()
    };
    let p = |rel: &str| dir.join(rel).to_string_lossy().into_owned();
    let ic = cfg_of("romi/imagine");
    let im = &ic["imagine"];
    let bcq = cfg_of("romi/train");
    assert_eq!(bcq["bcq_real_data"], "mix", "{bcq}");
    let budget = &bcq["budget"];
    let s = |v: &serde_json::Value| v.to_string();
    let cvae = &cfg_of("fit-rollout-policy-reverse")["cvae"];
    let mut commands: Vec<Vec<String>> = vec![
        vec!["convert".into(), p("generate-target/dataset.hdf5"), "--format".into(), "d4rl".into()],
        vec!["convert".into(), p("generate-source/dataset.hdf5"), "--format".into(), "d4rl".into()],
        vec!["mix".into(), "--target".into(), p("convert-target/data.parquet")],
        vec!["fit-rollout-policy".into(), "--direction".into(), "reverse".into()],
        vec!["imagine".into(), "--env".into(), "walker2d".into(), "--data".into(), p("mix/data.parquet")],
        vec!["merge".into(), "--real".into(), p("mix/data.parquet"), "--imagined".into(), p("romi/imagine")],
        vec!["train".into(), "--env".into(), "walker2d".into(), "--data".into(), p("romi/merge")],
    ];
    commands[0].extend(["--domain".into(), "target".into(), "--out".into(), p("convert-target")]);
    commands[1].extend(["--domain".into(), "source".into(), "--out".into(), p("convert-source")]);
    commands[2].extend(["--source".into(), p("convert-source/data.parquet"), "--out".into(), p("mix")]);
    commands[2].extend(["--target-fraction".into(), s(&cfg_of("mix")["target_fraction"])]);
    if cfg_of("mix")["both_ends"] == true {
        commands[2].push("--both-ends".into());
    }
    commands[3].extend(["--data".into(), p("mix/data.parquet"), "--out".into(), p("fit-rollout-policy-reverse")]);
    commands[3].extend(["--steps".into(), s(&cvae["steps"]), "--batch".into(), s(&cvae["batch"])]);
    commands[3].extend(["--hidden".into(), s(&cvae["hidden"])]);
    commands[4].extend(["--model".into(), p("fit-model-reverse-plain-w64"), "--policy".into()]);
    commands[4].extend([p("fit-rollout-policy-reverse"), "--out".into(), p("romi/imagine")]);
    commands[4].extend(["--horizon".into(), s(&im["horizon"]), "--rows".into(), s(&im["target_rows"])]);
    commands[4].extend(["--chunk".into(), s(&im["chunk"])]);
    assert_eq!(im["weighted_starts"], true, "{ic}");
    commands[5].extend(["--out".into(), p("romi/merge")]);
    commands[6].extend(["--out".into(), p("romi/train"), "--steps".into(), s(&budget["steps"])]);
    commands[6].extend(["--eval-every".into(), s(&budget["eval_every"])]);
    commands[6].extend(["--eval-episodes".into(), s(&budget["eval_episodes"])]);
    commands[6].extend(["--imagined-per-batch".into(), s(&bcq["bcq"]["imagined_per_batch"]), "--weighted-real".into()]);
    // The profile's learner widths (smoke narrows them), as a `--learner-config` file gives them.
    let own: String = ["target_samples", "act_samples", "actor_hidden", "critic_hidden", "vae_hidden"]
        .iter()
        .filter_map(|k| bcq["bcq"].get(*k).map(|v| format!("{k} = {v}\n")))
        .collect();
    std::fs::write(t.path("bcq-own.toml"), format!("[learner.bcq]\n{own}")).unwrap();
    let mut own_train = commands[6].clone();
    own_train.extend(["--learner-config".into(), t.path("bcq-own.toml").to_string_lossy().into_owned()]);
    for c in commands[..6].iter().chain([&own_train]) {
        let out = run(c);
        assert!(out.contains("up to date (same inputs, config and seed), nothing to do"), "{c:?}: {out}");
    }
    // `train --learner-config`: the cell's own values, as [learner.bcq] tables or bare fields,
    // are the cell's train; a misspelt field is refused naming the file, and nothing runs.
    let tables = format!("[learner.bcq]\nphi = 0.05\n{own}\n[learner.iql]\nexpectile = 0.9\n");
    std::fs::write(t.path("bcq-tables.toml"), tables).unwrap();
    std::fs::write(t.path("bcq-bare.toml"), format!("lambda = 0.75\n{own}")).unwrap();
    std::fs::write(t.path("bcq-bad.toml"), "[learner.bcq]\nphii = 0.1\n").unwrap();
    for f in ["bcq-tables.toml", "bcq-bare.toml"] {
        let mut c = commands[6].clone();
        c.extend(["--learner-config".into(), t.path(f).to_string_lossy().into_owned()]);
        let out = run(&c);
        assert!(out.contains("up to date (same inputs, config and seed), nothing to do"), "{f}: {out}");
    }
    let mut c = commands[6].clone();
    c.extend(["--learner-config".into(), t.path("bcq-bad.toml").to_string_lossy().into_owned(), "--force".into()]);
    let e = t.fails(&c.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("bcq-bad.toml") && e.contains("unknown field `phii`"), "{e}");
    std::fs::write(t.path("bcq-range.toml"), "[learner.bcq]\nlambda = 1.5\n").unwrap();
    let n_c = c.len();
    c[n_c - 2] = t.path("bcq-range.toml").to_string_lossy().into_owned();
    let e = t.fails(&c.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("bcq-range.toml") && e.contains("`learner.bcq.lambda`") && e.contains("1.5"), "{e}");
    assert!(dir.join("romi/train/manifest.json").is_file(), "a refused --learner-config leaves the stage as it was");
    // A one-table command given a `.parquet` path writes the file alone, its provenance the stage's.
    let file = t.path("alone.parquet");
    let mut c = commands[2].clone();
    let k = c.iter().position(|x| x == "--out").unwrap();
    c[k + 1] = file.to_string_lossy().into_owned();
    run(&c);
    let said = t.py_code(&format!(
        "import polars as pl; a = pl.read_parquet({:?}); b = pl.read_parquet({:?}); print(a.equals(b), a.height)",
        file.to_string_lossy(),
        dir.join("mix/data.parquet").to_string_lossy()
    ));
    assert!(said.starts_with("True 2200"), "{said}");
    // CARI shares the data stages and ROMI's reverse rollout policy; only its model and what follows it run.
    a[n - 1] = "cari".into();
    let out = run(&a);
    assert!(out.contains("ran 5 of 11 stages") && out.contains("fit-rollout-policy-reverse: up to date"), "{out}");
    // CDG's fidelity switch: BCQ on the full target dataset, said by status and recorded.
    let mut tf = a.clone();
    tf.extend(["--set".into(), "train.bcq_real_data=\"target-full\"".into()]);
    let out = run(&tf);
    assert!(
        out.contains(
            "train: rerunning because config `bcq_real_data` changed: \"mix\" -> \"target-full\"; input `real` added"
        ),
        "{out}"
    );
    // ... and its real rows are the target set's 2000, not the mix's 200 target + 2000 source.
    let manifest = |p: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join(p).join("manifest.json")).unwrap()).unwrap()
    };
    let target_rows = manifest("convert-target")["metrics"]["rows_out"].as_u64();
    assert_eq!(target_rows, Some(2000), "{}", manifest("convert-target"));
    assert_eq!(manifest("cari/train")["metrics"]["real_rows"].as_u64(), target_rows);
    assert_eq!(
        manifest("cari/merge")["metrics"]["real_rows"].as_u64(),
        Some(2200),
        "the mix: 200 target + 2000 source"
    );
    // On the GPU (lavapipe where there is none): the dynamics ensemble, the CVAE rollout policy
    // and BCQ train there (the model's simulator check, imagination and merge rerun on what they
    // made); each fit's key and manifest name the adapter.
    if cfg!(feature = "gpu") && !std::env::var("CARI_NO_GPU_TEST").is_ok_and(|v| v == "1") {
        let mut g = a.clone();
        // Fewer epochs and steps: lavapipe runs the kernels hundreds of times slower than a GPU.
        let few = ["budget.model_epochs=2", "budget.train_steps=20", "budget.eval_every=10"];
        g.extend(["--device".to_string(), "gpu".to_string()]);
        g.extend(few.iter().flat_map(|s| ["--set".to_string(), s.to_string()]));
        let out = run(&g);
        assert!(out.contains("fit-rollout-policy-reverse: rerunning because config `device` added"), "{out}");
        assert!(out.contains("ran 6 of 11 stages"), "model, check, rollout policy, imagine, merge, train: {out}");
        let fit = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok()?.file_name().into_string().ok())
            .find(|n| n.starts_with("fit-model-reverse-context"))
            .expect("CARI's model fit");
        assert!(out.contains(&format!("{fit}: rerunning because config `device` added")), "{out}");
        let model = manifest(&fit);
        let (policy, train) = (manifest("fit-rollout-policy-reverse"), manifest("cari/train"));
        let device = policy["metrics"]["device"].as_str().unwrap_or_default().to_string();
        assert!(device.contains(" via ") && policy["config"]["device"] == device.as_str(), "{policy}");
        assert_eq!(train["config"]["device"], device.as_str(), "{train}");
        assert_eq!(model["config"]["device"], device.as_str(), "{model}");
        // (How closely a device fit follows the CPU's is tests/unit/nn_gpu.rs's; here, the stage.)
        assert!(model["metrics"]["elite_holdout_mse"].as_f64().is_some_and(f64::is_finite), "{model}");
        assert!(policy["metrics"]["final_recon"].as_f64().is_some_and(|r| r.is_finite() && r > 0.0), "{policy}");
        assert!(train["metrics"]["final_normalized_score"].as_f64().is_some_and(f64::is_finite), "{train}");
    }
    let mut h = a.clone();
    h[2] = "hopper-medium".into();
    let out = run(&h);
    assert!(!out.contains("fit-rollout-policy"), "hopper uses uniform rollout actions: {out}");
}

#[test]
fn bad_configs_are_rejected_with_the_file_and_field() {
    let t = TestEnv::new();
    let e = t.fails(&cell(&["--set", "data.bogus=1"]).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("unknown field `bogus`") && e.contains("target_rows"), "{e}");
    assert!(e.starts_with("error: --set data.bogus=1:"), "names where the key was set: {e}");
    let e = t.fails(&cell(&["--set", "mix.target_fraction=1.5"]).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("`mix.target_fraction`: expected a finite number in (0, 1], got 1.5"), "{e}");
    let mut a = cell(&[]);
    a[2] = "hopper-expertish".into();
    let e = t.fails(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("hopper-expertish.toml") && e.contains("hopper-medium-replay"), "{e}");
    let e =
        t.fails(&cell(&["--set", "data.behavior_fallback=\"error\""]).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("behaviour policy `medium-expert` needs the SAC run at data/behavior/walker2d-original"), "{e}");
    assert!(!t.path("data/runs/walker2d-medium-expert/smoke/seed0/generate-target").exists());
}

#[test]
fn pipeline_reads_existing_hdf5_files_from_config() {
    let t = TestEnv::new();
    t.py("make_h5.py", &["d4rl-v2", "t.hdf5", "--rows", "3000", "--obs", "17", "--act", "6"]);
    t.py("make_h5.py", &["dara", "s.hdf5", "--rows", "2000", "--obs", "17", "--act", "6", "--seed", "4"]);
    let out = t.ok(&cell(&["--set", "target.file=\"t.hdf5\"", "--set", "source.file=\"s.hdf5\""])
        .iter()
        .map(String::as_str)
        .collect::<Vec<_>>());
    assert!(out.contains("ran 9 of 9 stages"), "{out}");
    assert!(out.contains("300 target + 2000 source rows"), "{out}");
}

/// Several source dynamics in one mix (issue 27): one generate/convert pair per shift with an
/// equal share of the source rows, the target's checkpoints run in the shifted dynamics
/// (`behavior_fallback = "target"`, labelled in the manifest), a `dynamics` column Polars
/// groups by, its list in the footer, imagined rows carrying their start row's id, and the
/// cell's stages beside (not over) the one-source cell's.
#[test]
fn several_source_dynamics_mix_in_equal_shares_with_a_dynamics_column() {
    let t = TestEnv::new();
    let shifts = "source.shifts=[{body_mass={torso=1.5}},{body_mass={torso=3.0}}]";
    let behavior = format!("data.behavior_dir={:?}", root().join("data/behavior").display().to_string());
    let args =
        cell(&["--method", "romi", "--set", shifts, "--set", "data.behavior_fallback=\"target\"", "--set", &behavior]);
    let out = t.ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let dir = t.path("data/runs/walker2d-medium-expert/smoke/seed0");
    let mix = dir.join("mix@src-torso_mass_x1.5-torso_mass_x3/data.parquet");
    assert!(mix.is_file(), "{out}");
    assert!(dir.join("romi@src-torso_mass_x1.5-torso_mass_x3/train/agent.safetensors").is_file(), "{out}");
    for label in ["torso_mass_x1.5", "torso_mass_x3"] {
        let m = std::fs::read_to_string(dir.join(format!("generate-source-{label}/manifest.json"))).unwrap();
        assert!(
            m.contains(&format!("medium-expert (the original dynamics' SAC run, in {label})")) && m.contains("1500"),
            "{m}"
        );
    }
    let code = format!(
        "import polars as pl, pyarrow.parquet as pq, json\n\
         d = pl.read_parquet('{mix}')\n\
         print(sorted(d.group_by('dynamics', 'domain').len().rows()))\n\
         print([p['label'] for p in json.loads(pq.read_metadata('{mix}').metadata[b'cari.dynamics'])])\n\
         i = pl.scan_parquet('{total}/**/*.parquet', hive_partitioning=True)\n\
         print(sorted(i.filter(pl.col('source') == 'imagined').select('dynamics').unique().collect()['dynamics']))",
        mix = mix.display(),
        total = dir.join("romi@src-torso_mass_x1.5-torso_mass_x3/merge/data").display()
    );
    let py = t.py_code(&code);
    assert!(py.contains("[(0, 'target', 400), (1, 'source', 1500), (2, 'source', 1500)]"), "{py}");
    assert!(py.contains("['original', 'torso_mass_x1.5', 'torso_mass_x3']"), "{py}");
    assert!(py.contains("[0, 1, 2]"), "imagined rows keep their start's dynamics: {py}");
    // The one-source cell of the same variant lives beside it.
    let one = cell(&["--method", "romi", "--until", "mix"]);
    t.ok(&one.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(dir.join("mix/data.parquet").is_file() && mix.is_file());
}
