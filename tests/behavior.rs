//! Behaviour policies end to end with the real binary and simulator: SAC trained in pieces is
//! bit-identical to one go; datasets made from its checkpoints are byte-identical across runs
//! and thread counts and carry the policy's log-probabilities; a pipeline cell generates its
//! level from the run found under `data.behavior_dir`.

use crate::common;
use common::{TestEnv, root};

fn train_args<'a>(threads: &'a str, steps: &'a str, dir: &'a str) -> Vec<&'a str> {
    vec![
        "--threads",
        threads,
        "-q",
        "behavior",
        "train",
        "--env",
        "hopper",
        "--steps",
        steps,
        "--checkpoint-every",
        "500",
        "--start-steps",
        "500",
        "--eval-episodes",
        "3",
        // 64 wide: the contracts here do not depend on the width, and 256 made this file's
        // two tests a minute of the suite.
        "--hidden",
        "64",
        "--root",
        dir,
    ]
}

/// SAC with its updates and actor passes on the GPU (lavapipe where there is none): the run
/// records the adapter, in pieces it equals one go bit for bit (the device's sums are in a fixed
/// order), its checkpoints evaluate to finite returns, and resuming it on the CPU is refused.
#[test]
fn sac_on_the_gpu_resumes_bit_for_bit_and_keeps_its_device() {
    let t = TestEnv::new();
    // Short and narrow: lavapipe runs about 7 such updates a second. Updates start at step
    // 1000 (SAC's `update_after`), so one go makes 40 and the pieces 20 + 20.
    let gpu = |steps: &'static str, dir: &'static str| {
        let mut a = train_args("2", steps, dir);
        let at = |a: &[&str], k: &str| a.iter().position(|x| *x == k).unwrap() + 1;
        for (k, v) in
            [("--checkpoint-every", "20"), ("--start-steps", "1000"), ("--eval-episodes", "1"), ("--hidden", "16")]
        {
            let i = at(&a, k);
            a[i] = v;
        }
        a.extend(["--device", "gpu"]);
        a
    };
    if !cfg!(feature = "gpu") {
        let e = t.fails(&gpu("1040", "one"));
        assert!(e.contains("without the GPU backend"), "{e}");
        return;
    }
    if std::env::var("CARI_NO_GPU_TEST").is_ok_and(|v| v == "1") {
        eprintln!("sac on --device gpu: skipped (CARI_NO_GPU_TEST=1)");
        return;
    }
    t.ok(&gpu("1040", "one"));
    t.ok(&gpu("1020", "pieces"));
    t.ok(&gpu("1040", "pieces"));
    let ck = "hopper-original/checkpoints/step-0001040.safetensors";
    let a = std::fs::read(t.path(&format!("one/{ck}"))).unwrap();
    let b = std::fs::read(t.path(&format!("pieces/{ck}"))).unwrap();
    assert!(a == b, "resumed device run differs from the uninterrupted one");
    assert_eq!(curve(&t, "one"), curve(&t, "pieces"));
    let ix: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(t.path("one/hopper-original/behavior.json")).unwrap()).unwrap();
    assert!(ix["config"]["device"].as_str().is_some_and(|d| d.contains(" via ")), "{}", ix["config"]);
    let last = ix["checkpoints"].as_array().unwrap().last().unwrap();
    assert_eq!(last["step"], 1040);
    for k in ["eval_return_mean", "normalized_score"] {
        assert!(last[k].as_f64().is_some_and(f64::is_finite), "{k}: {last}");
    }
    for k in ["critic_loss", "actor_loss", "alpha", "entropy", "q_mean"] {
        assert!(last["last_update"][k].as_f64().is_some_and(f64::is_finite), "{k}: {last}");
    }
    let mut cpu = gpu("1060", "one");
    cpu.truncate(cpu.len() - 2);
    let e = t.fails(&cpu);
    assert!(e.contains("different config") && e.contains("device"), "{e}");
}

/// The deterministic columns of curve.csv (timing columns dropped).
fn curve(t: &TestEnv, dir: &str) -> Vec<String> {
    std::fs::read_to_string(t.path(&format!("{dir}/hopper-original/curve.csv")))
        .unwrap()
        .lines()
        .map(|l| l.split(',').take(10).collect::<Vec<_>>().join(","))
        .collect()
}

#[test]
fn sac_in_pieces_equals_one_go_and_its_datasets_are_reproducible() {
    let t = TestEnv::new();
    t.ok(&train_args("2", "1500", "one"));
    t.ok(&train_args("1", "1000", "pieces"));
    t.ok(&train_args("2", "1500", "pieces"));
    let ck = "hopper-original/checkpoints/step-0001500.safetensors";
    let a = std::fs::read(t.path(&format!("one/{ck}"))).unwrap();
    let b = std::fs::read(t.path(&format!("pieces/{ck}"))).unwrap();
    assert!(a == b, "resumed run differs from the uninterrupted one");
    assert_eq!(curve(&t, "one"), curve(&t, "pieces"));
    assert_eq!(curve(&t, "one").len(), 4, "header + 3 checkpoints");
    let ix: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(t.path("pieces/hopper-original/behavior.json")).unwrap())
            .unwrap();
    assert_eq!(ix["commands"].as_array().unwrap().len(), 2, "both pieces recorded");

    // Every checkpoint records its evaluation's episode length; a run recorded without them
    // gets them back from `behavior eval --checkpoint-lengths` (which re-runs the training-time
    // evaluation and checks it reproduces the recorded return).
    let lengths = |ix: &serde_json::Value| -> Vec<f64> {
        ix["checkpoints"].as_array().unwrap().iter().filter_map(|c| c["eval_length_mean"].as_f64()).collect()
    };
    let recorded = lengths(&ix);
    assert_eq!(recorded.len(), 3, "{ix}");
    assert!(recorded.iter().all(|l| *l >= 1.0 && *l <= 1000.0), "{recorded:?}");
    let mut old = ix.clone();
    for c in old["checkpoints"].as_array_mut().unwrap() {
        c.as_object_mut().unwrap().remove("eval_length_mean");
    }
    let f = t.path("pieces/hopper-original/behavior.json");
    std::fs::write(&f, serde_json::to_string_pretty(&old).unwrap()).unwrap();
    t.ok(&["behavior", "eval", "--dir", "pieces/hopper-original", "--episodes", "2", "--checkpoint-lengths"]);
    let back: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&f).unwrap()).unwrap();
    assert_eq!(lengths(&back), recorded);
    let ev = std::fs::read_to_string(t.path("pieces/hopper-original/evaluation.json")).unwrap();
    assert!(ev.contains("length_mean"), "{ev}");

    // A resumed run with another config is refused, naming the run.
    let mut other = train_args("1", "2000", "pieces");
    other.extend(["--seed", "5"]);
    let err = t.fails(&other);
    assert!(err.contains("different config"), "{err}");

    // A checkpoint evaluated in other dynamics (deterministic actor).
    std::fs::write(t.path("torso3.toml"), "[dynamics]\nbody_mass = { torso = 3.0 }\n").unwrap();
    let ck = t.path("one/hopper-original/checkpoints/step-0001500.safetensors");
    let out = t.ok(&[
        "evaluate",
        "--env",
        "hopper",
        "--dynamics",
        "torso3.toml",
        "--actor",
        ck.to_str().unwrap(),
        "--episodes",
        "3",
    ]);
    assert!(out.contains("(torso_mass_x3): 3 episodes"), "{out}");

    // Datasets from the checkpoints: identical bytes for any thread count.
    let run = t.path("one/hopper-original");
    let run = run.to_str().unwrap();
    for level in ["medium-replay", "medium-expert"] {
        for th in ["1", "2"] {
            let out = format!("{level}-{th}.hdf5");
            t.ok(&[
                "--threads",
                th,
                "-q",
                "generate",
                "--env",
                "hopper",
                "--behavior",
                run,
                "--level",
                level,
                "--rows",
                "2500",
                "--out",
                &out,
            ]);
        }
        let a = std::fs::read(t.path(&format!("{level}-1.hdf5"))).unwrap();
        let b = std::fs::read(t.path(&format!("{level}-2.hdf5"))).unwrap();
        assert!(a == b, "{level}: thread count changed the file");
    }
    // medium-replay = random interval + the checkpoints before medium; the SAC rows carry
    // finite tanh-Gaussian log-probabilities, the uniform rows −3·ln 2.
    let out = t.py_code(
        "import h5py, numpy as np\n\
         f = h5py.File('medium-replay-1.hdf5')\n\
         lp = f['infos/action_log_probs'][:]\n\
         assert f['observations'].shape == (2500, 11), f['observations'].shape\n\
         assert np.isfinite(lp).all()\n\
         u = np.isclose(lp, -3 * np.log(2))\n\
         print(f['metadata/algorithm'][()].decode(), int(u.sum()), int((~u).sum()))\n",
    );
    let parts: Vec<&str> = out.split_whitespace().collect();
    assert!(out.contains("sac replay"), "{out}");
    let (uniform, sac): (usize, usize) =
        (parts[parts.len() - 2].parse().unwrap(), parts[parts.len() - 1].parse().unwrap());
    assert!(uniform > 0 && sac > 0, "expected both uniform and SAC rows: {out}");
}

#[test]
fn a_pipeline_cell_generates_its_level_from_the_behavior_run() {
    let t = TestEnv::new();
    t.ok(&train_args("2", "1000", "data/behavior"));
    // 'static, so that the argument lists below can be built by closures.
    let cfg: &'static str = Box::leak(root().join("pipelines").to_string_lossy().into_owned().into_boxed_str());
    let args_of = |variant: &'static str| {
        vec![
            "pipeline",
            "--env",
            variant,
            "--profile",
            "smoke",
            "--method",
            "bcq",
            "--config-dir",
            cfg,
            "--set",
            "data.target_rows=3000",
            "--set",
            "data.source_rows=2000",
            "--until",
            "mix",
        ]
    };
    let status_of = |args: &[&'static str]| {
        let mut st = vec!["status"];
        st.extend(&args[1..args.len() - 2]);
        st
    };
    let generate_target_line = |st: &[&str]| {
        let status = t.ok(st);
        status.lines().find(|l| l.contains("generate-target")).unwrap_or_default().to_string()
    };
    let used_of = |cell: &str| {
        let m: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(t.path(&format!("{cell}/generate-target/manifest.json"))).unwrap(),
        )
        .unwrap();
        m["metrics"]["behavior_used"].as_str().unwrap().to_string()
    };
    // Hopper's medium-expert is laid out as D4RL v0's: the expert's rows, then a medium-replay's.
    let args = args_of("hopper-medium-expert");
    let st = status_of(&args);
    let log = t.ok(&args);
    assert!(log.contains("no checkpoint") || log.contains("stand"), "the shifted side has no run: {log}");
    let cell = "data/runs/hopper-medium-expert/smoke/seed0";
    let used = used_of(cell);
    assert!(
        used.starts_with("sac expert @ step 1000 + replay: random + ") && used.ends_with("(D4RL v0's hopper layout)"),
        "{used}"
    );
    let ms: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(t.path(&format!("{cell}/generate-source/manifest.json"))).unwrap(),
    )
    .unwrap();
    assert!(ms["metrics"]["behavior_used"].as_str().unwrap().starts_with("random (stand-in"), "{ms}");
    assert!(!t.path(&format!("{cell}/bcq")).exists(), "--until mix must stop before training");
    // Retraining the behaviour run changes the generate stage's inputs: it reruns and says why.
    t.ok(&train_args("2", "1500", "data/behavior"));
    let line = generate_target_line(&st);
    assert!(line.contains("will rerun") && line.contains("behavior:"), "{line}");

    // Calibration (issue 28): the rule's medium is measured; a target it misses makes the
    // closest other checkpoint the medium, in calibration/medium.json, which the medium cell's
    // generate stage then reads and keys on; a target the rule meets removes the choice.
    let args_m = args_of("hopper-medium");
    let st_m = status_of(&args_m);
    let cell_m = "data/runs/hopper-medium/smoke/seed0";
    t.ok(&args);
    t.ok(&args_m);
    let run = "data/behavior/hopper-original";
    let calibrate_with = |level: &str, target: f64, extra: &[&str]| {
        let target = target.to_string();
        let mut a = vec!["-q", "behavior", "calibrate", "--dir", run, "--level", level, "--rows", "1200"];
        a.extend(["--target-return", &target, "--tolerance", "0.001"]);
        a.extend(extra);
        t.cari(&a)
    };
    let calibrate_level = |level: &str, target: f64| -> serde_json::Value {
        let out = calibrate_with(level, target, &[]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let calibrate = |target: f64| calibrate_level("medium", target);
    let far = calibrate(1e9);
    let rule = far["rule"]["step"].as_u64().unwrap();
    let cands = far["candidates"].as_array().unwrap();
    // Checkpoints 500, 1000 and 1500: every one but the rule's and (unless it is the rule's,
    // as in this tiny run) the final one.
    let steps: Vec<u64> = cands.iter().map(|c| c["step"].as_u64().unwrap()).collect();
    assert!(!steps.is_empty() && !steps.contains(&rule), "{far}");
    let (other, other_mean) = (steps[0], cands[0]["mean_return"].as_f64().unwrap());
    let c = calibrate(other_mean);
    assert_eq!(c["choice"]["step"].as_u64(), Some(other), "{c}");
    // A choice measured at 1200 rows is not replaced by a measurement at others without
    // --replace, nor measured on fewer rows than one episode; both leave the files as they were.
    let choice_file = t.path(&format!("{run}/calibration/medium.json"));
    let before = std::fs::read(&choice_file).unwrap();
    for (rows, says) in [("1300", "was measured at 1200 rows, seed 0"), ("999", "less than one episode (1000 steps)")] {
        let target = other_mean.to_string();
        let o = t.cari(&[
            "behavior",
            "calibrate",
            "--dir",
            run,
            "--level",
            "medium",
            "--rows",
            rows,
            "--target-return",
            &target,
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(says), "--rows {rows}: {err}");
    }
    assert_eq!(std::fs::read(&choice_file).unwrap(), before, "refused calibrations leave the choice alone");
    assert!(t.path(&format!("{run}/calibration/medium-candidates.csv")).is_file());
    let line = generate_target_line(&st_m);
    assert!(line.contains("will rerun") && line.contains("`behavior:medium.json` added"), "{line}");
    assert!(generate_target_line(&st).contains("up to date"), "hopper's medium-expert has no medium half");
    t.ok(&args_m);
    let used = used_of(cell_m);
    assert_eq!(used, format!("sac medium @ step {other}"));
    // Medium-expert's expert half: its rule is the final checkpoint (1500); the candidates are
    // the checkpoints after medium's (500 now), and a choice is the cell's input too.
    let far_me = calibrate_level("medium-expert", 1e9);
    assert_eq!(far_me["rule"]["step"].as_u64(), Some(1500), "{far_me}");
    let me: Vec<(u64, f64)> = far_me["candidates"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| (c["step"].as_u64().unwrap(), c["mean_return"].as_f64().unwrap()))
        .collect();
    assert_eq!(me.iter().map(|c| c.0).collect::<Vec<_>>(), vec![1000], "after medium, not the final one: {far_me}");
    let c = calibrate_level("medium-expert", me[0].1);
    assert_eq!(c["choice"]["step"].as_u64(), Some(1000), "{c}");
    let line = generate_target_line(&st);
    assert!(line.contains("will rerun") && line.contains("`behavior:medium-expert.json` added"), "{line}");
    t.ok(&args);
    let used = used_of(cell);
    assert!(used.starts_with("sac expert @ step 1000 + replay: "), "{used}");
    let back_me = calibrate_level("medium-expert", far_me["rule"]["mean_return"].as_f64().unwrap());
    assert!(back_me["choice"].is_null(), "{back_me}");
    assert!(!t.path(&format!("{run}/calibration/medium-expert.json")).exists());
    // The rule's own mean: it stands, the choice goes, and the cell is as before calibrating.
    let back = calibrate(far["rule"]["mean_return"].as_f64().unwrap());
    assert!(back["choice"].is_null() && back["candidates"].as_array().unwrap().is_empty(), "{back}");
    assert!(!t.path(&format!("{run}/calibration/medium.json")).exists());
    let line = generate_target_line(&st_m);
    assert!(line.contains("will rerun"), "the choice's stage output is not the rule's: {line}");

    // A continuation (issue 28 (d)): the same run trained on in a dir of its own (copied with
    // its state and resumed) gives medium-expert a later expert while this run's index, which
    // every level keys on, stays put. Its later checkpoints are the only candidates; the choice
    // names the run `../<name>`; the cell reads the continuation's actor file.
    let copy = |from: &str, to: &str| {
        let st = std::process::Command::new("cp").args(["-r", from, to]).current_dir(t.path("")).status().unwrap();
        assert!(st.success(), "cp -r {from} {to}");
    };
    t.ok(&args_m);
    std::fs::create_dir_all(t.path("cont")).unwrap();
    copy(run, "cont/hopper-original");
    t.ok(&train_args("2", "2500", "cont"));
    let cont = "data/behavior/hopper-original-continued";
    std::fs::rename(t.path("cont/hopper-original"), t.path(cont)).unwrap();
    let index_before = std::fs::read(t.path(&format!("{run}/behavior.json"))).unwrap();
    let calibrate_cont = |level: &str, cont: &str, target: f64| calibrate_with(level, target, &["--continued", cont]);
    let o = calibrate_cont("medium-expert", cont, 1e9);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let c: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let cands: Vec<(u64, &str)> = c["candidates"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| (c["step"].as_u64().unwrap(), c["run"].as_str().unwrap()))
        .collect();
    let name = "../hopper-original-continued";
    assert_eq!(cands, vec![(2000, name), (2500, name)], "only the continuation's later checkpoints: {c}");
    assert_eq!(c["choice"]["run"].as_str(), Some(name), "{c}");
    let chosen = c["choice"]["step"].as_u64().unwrap();
    assert_eq!(std::fs::read(t.path(&format!("{run}/behavior.json"))).unwrap(), index_before);
    let csv = std::fs::read_to_string(t.path(&format!("{run}/calibration/medium-expert-candidates.csv"))).unwrap();
    assert!(csv.starts_with("step,episodes,mean_return,run\n") && csv.contains(&format!(",{name}\n")), "{csv}");
    let line = generate_target_line(&st);
    assert!(line.contains("will rerun") && line.contains("medium-expert.json"), "{line}");
    t.ok(&args);
    let used = used_of(cell);
    assert!(used.starts_with(&format!("sac expert @ step {chosen} of the continued run {name} + replay: ")), "{used}");
    assert!(generate_target_line(&st_m).contains("up to date"), "hopper-medium does not read the continuation");
    // What is not a continuation is refused, by the calibration and by the cell, naming why.
    let ck = |dir: &str, step: u64| t.path(&format!("{dir}/checkpoints/step-{step:07}.safetensors"));
    let saved = std::fs::read(ck(cont, 1500)).unwrap();
    std::fs::copy(ck(cont, 1000), ck(cont, 1500)).unwrap();
    let o = calibrate_cont("medium-expert", cont, 1e9);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("does not continue the run") && err.contains("differ"), "{err}");
    let err = t.fails(&args);
    assert!(err.contains("does not continue the run"), "{err}");
    std::fs::write(ck(cont, 1500), saved).unwrap();
    for (level, dir, says) in [
        ("medium", cont, "--continued gives medium-expert"),
        ("medium-expert", run, "expected another run dir beside"),
        ("medium-expert", "cont", "expected another run dir beside"),
    ] {
        let o = calibrate_cont(level, dir, 1e9);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(says), "{level} {dir}: {err}");
    }
    assert!(generate_target_line(&st).contains("up to date"), "refusals leave the choice as it was");
    // A choice whose `run` is not a run dir beside this one is a config error naming the file.
    let me_file = t.path(&format!("{run}/calibration/medium-expert.json"));
    let good = std::fs::read_to_string(&me_file).unwrap();
    std::fs::write(&me_file, good.replace(name, "hopper-original-continued")).unwrap();
    let err = t.fails(&args);
    assert!(err.contains("medium-expert.json") && err.contains("expected `../<name>`"), "{err}");
    t.ok(&args_m);
    assert!(generate_target_line(&st_m).contains("up to date"), "other levels do not read medium-expert's choice");
}
