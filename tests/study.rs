//! The study harness end to end: `cari study` runs a small grid as child pipelines (a rerun
//! costs nothing), `cari report` writes Table 1 (read back with polars), the plots (real PNG
//! and SVG files) and the horizon ablation from cells tagged `h<N>`.

use crate::common;
use common::{TestEnv, root};

#[test]
fn study_then_report_with_tables_plots_and_the_horizon_ablation() {
    let t = TestEnv::new();
    let cfg = root().join("pipelines");
    let cfg = cfg.to_str().unwrap();
    let small =
        ["--set", "data.target_rows=3000", "--set", "data.source_rows=3000", "--set", "budget.imagine_rows=2000"];
    // A one-seed smoke study of `variants` x `methods` on the small data.
    let study = |variants: &'static str, methods: &'static str| {
        let mut a = vec!["study", "--profile", "smoke", "--seeds", "1", "--variants", variants, "--methods", methods];
        a.extend(["--jobs", "1", "--config-dir", cfg]);
        a.extend(small);
        a
    };
    let mut args = study("hopper-medium", "bcq,cari");
    // The cells below run the paper-text preset (plain dirs); the default, cdg, comes last.
    let mut args_cdg = args.clone();
    args.extend(["--fidelity", "paper-text"]);
    // `--plan` runs nothing and says what is left.
    let mut plan_args = args.clone();
    plan_args.push("--plan");
    let before = t.ok(&plan_args);
    assert!(before.contains("2 cells, 0 up to date") && before.contains("left: 2 cells"), "{before}");
    assert!(!t.path("data/runs/hopper-medium/smoke/seed0/mix").exists(), "--plan must not run a stage");
    let out = t.ok(&args);
    assert!(out.contains("study: 2 cells (0 failed)"), "{out}");
    assert!(out.contains("study: 2 cells, 0 up to date") && out.contains("done in"), "{out}");
    // Every finished cell says what is left: after the first, cari's train (costed from bcq's).
    assert!(out.contains("(1/2; ~") && out.contains("(2/2; ~0 core-s of measured stages left)"), "{out}");
    assert!(t.path("data/runs/hopper-medium/smoke/seed0/cari/pipeline.log").is_file());
    // `--scale-from`: a profile that has not run is costed from this one's measured stages,
    // each scaled by its work; only with `--plan`.
    let mut scaled = plan_args.clone();
    let p = scaled.iter().position(|a| *a == "smoke").unwrap();
    scaled[p] = "local";
    let unscaled = t.ok(&scaled);
    assert!(unscaled.contains("no stage has run at `local` yet: `--plan --scale-from PROFILE`"), "{unscaled}");
    scaled.extend(["--scale-from", "smoke"]);
    let s = t.ok(&scaled);
    assert!(!s.contains("no stage has run"), "{s}");
    assert!(s.contains("bcq/train (scaled from `smoke`)") && s.contains("costed from `smoke`'s"), "{s}");
    assert!(s.contains("on 100 cores (`--slurm`: 1 task, one per (variant, seed) group"), "{s}");
    assert!(!t.path("data/runs/hopper-medium/local").exists(), "--plan must not run a stage");
    let e = t.fails(&scaled.iter().copied().filter(|a| *a != "--plan").collect::<Vec<_>>());
    assert!(e.contains("--plan"), "{e}");
    // The ablation's cells: `--horizons` runs each method at every horizon, in `<method>@h<N>/`,
    // the second sharing the first's data and model fit; the plan says so before anything runs.
    let mut ab = study("walker2d-medium", "romi");
    ab.extend(["--horizons", "1,2,1", "--fidelity", "paper-text"]);
    let mut ab_plan = ab.clone();
    ab_plan.push("--plan");
    let p = t.ok(&ab_plan);
    assert!(p.contains("1 variants x 1 methods x 2 horizons x 1 seeds = 2 cells, 0 up to date"), "{p}");
    let line = |h: &str| p.lines().find(|l| l.contains(&format!("walker2d-medium/romi@{h}/seed0"))).unwrap_or("");
    assert!(line("h1").contains("fit-model-reverse-plain") && line("h1").contains("romi@h1/imagine"), "{p}");
    assert!(line("h2").contains("romi@h2/imagine") && !line("h2").contains("fit-model"), "shared fit: {p}");
    let bad = |extra: &[&str], methods: &str| {
        let mut a: Vec<&str> = ab_plan.iter().map(|x| if *x == "romi" { methods } else { x }).collect();
        a.extend(extra);
        t.fails(&a)
    };
    let e = bad(&[], "romi,bcq");
    assert!(e.contains("method `bcq` imagines no rollouts") && e.contains("pipelines/methods/bcq.toml"), "{e}");
    let e = bad(&["--set", "run_tag=\"x\""], "romi");
    assert!(e.contains("drop `--set run_tag=\"x\"`"), "{e}");
    let e = bad(&["--horizons", "0"], "romi");
    assert!(e.contains("--horizons"), "{e}");
    let o = t.ok(&ab);
    assert!(o.contains("study: 2 cells (0 failed)"), "{o}");
    assert!(t.path("data/runs/walker2d-medium/smoke/seed0/romi@h2/train/manifest.json").is_file());
    assert!(t.path("results/smoke/walker2d-medium/seed0/romi@h1/record.json").is_file(), "recorded as a study cell");
    let h2 = std::fs::read_to_string(t.path("data/runs/walker2d-medium/smoke/seed0/romi@h2/resolved-config.toml"));
    assert!(h2.as_deref().unwrap_or_default().contains("run_tag = \"h2\""), "{h2:?}");
    // As a Slurm array job: the task runs the same tagged cells (up to date here), logging to
    // their own dirs; an untagged romi cell would mean the horizon was not passed.
    ab.extend(["--slurm", "ablation.sbatch"]);
    assert!(t.ok(&ab).contains("1 array tasks ((variant, seed) groups) x 2 cells (methods x horizons x learners)"));
    let script = std::fs::read_to_string(t.path("ablation.sbatch")).unwrap();
    assert!(script.contains("METHODS=('romi - 1' 'romi - 2')"), "{script}");
    let o = std::process::Command::new("bash")
        .arg("ablation.sbatch")
        .current_dir(t.path(""))
        .env("SLURM_ARRAY_TASK_ID", "0")
        .output()
        .unwrap();
    let so = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && so.contains("done: walker2d-medium/romi@h2/seed0"), "{so}");
    let log = std::fs::read_to_string(t.path("data/runs/walker2d-medium/smoke/seed0/romi@h2/pipeline.log")).unwrap();
    let task_part = log.split("---- slurm task 0: walker2d-medium/romi@h2/seed0 ----").nth(1).unwrap_or_default();
    assert!(task_part.contains("nothing to do"), "the task found the study's cell: {log}");
    assert!(!t.path("data/runs/walker2d-medium/smoke/seed0/romi").exists(), "no untagged cell ran");
    // A second study run finds every stage up to date.
    let again = t.ok(&args);
    assert!(again.contains("study: 2 cells (0 failed)"), "{again}");
    let log = std::fs::read_to_string(t.path("data/runs/hopper-medium/smoke/seed0/cari/pipeline.log")).unwrap();
    assert!(log.contains("stages up to date, nothing to do"), "{log}");
    assert!(log.contains("train: running"), "the first run's log is kept:\n{log}");
    // With one more method: the done cells are up to date; romi's train is costed from the
    // measured train stages, its model fit from the ablation's (walker2d) fits.
    let mut more = plan_args.clone();
    let m = more.iter().position(|a| *a == "bcq,cari").unwrap();
    more[m] = "bcq,cari,romi";
    let after = t.ok(&more);
    assert!(after.contains("3 cells, 2 up to date") && after.contains("left: 1 cells"), "{after}");
    let romi = after.lines().find(|l| l.contains("hopper-medium/romi/seed0")).unwrap_or("");
    assert!(romi.contains("romi/train") && romi.contains("fit-model-reverse-plain-w64"), "{after}");
    assert!(!romi.contains("mix") && romi.contains(" core-s: "), "{after}");
    assert!(!after.contains("never measured"), "every stage has run somewhere in this study: {after}");

    // The same grid as a Slurm array job: task 1 (seed 1's group) runs here as sbatch would run
    // it, through the same cached pipeline cells; seed 0's cells stay untouched.
    let mut slurm = args.clone();
    let s = slurm.iter().position(|a| *a == "--seeds").unwrap();
    slurm[s + 1] = "2";
    let m = slurm.iter().position(|a| *a == "bcq,cari").unwrap();
    slurm[m] = "bcq";
    slurm.extend(["--slurm", "grid.sbatch"]);
    assert!(t.ok(&slurm).contains("2 array tasks"));
    let script = std::fs::read_to_string(t.path("grid.sbatch")).unwrap();
    assert!(script.contains("#SBATCH --array=0-1") && script.contains("'hopper-medium 1'"), "{script}");
    let task = |id: Option<&str>| {
        let mut c = std::process::Command::new("bash");
        c.arg("grid.sbatch").current_dir(t.path("")).env_remove("SLURM_ARRAY_TASK_ID");
        if let Some(id) = id {
            c.env("SLURM_ARRAY_TASK_ID", id);
        }
        c.output().unwrap()
    };
    assert!(!task(None).status.success(), "outside sbatch the script refuses to guess a task");
    let o = task(Some("1"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("done: hopper-medium/bcq/seed1"));
    assert!(t.path("data/runs/hopper-medium/smoke/seed1/bcq/train/manifest.json").is_file());

    // A mistyped profile names the ones that have cells, and writes nothing.
    let err = t.fails(&["report", "--profile", "smokey", "--out", "report-typo"]);
    assert!(
        err.contains("no finished cells for profile `smokey`") && err.contains("profiles with cells: smoke"),
        "{err}"
    );
    assert!(!t.path("report-typo").exists(), "no partial output");
    t.ok(&["report", "--profile", "smoke"]);
    let md = std::fs::read_to_string(t.path("report/table1.md")).unwrap();
    assert!(md.contains("| hopper-medium |") && md.contains("(46.3 ± 0.9)"), "paper's CARI number beside ours:\n{md}");
    assert!(!md.contains(" ± 0.0 (46.3"), "one seed has no spread to show:\n{md}");
    assert!(md.contains("Rollout-horizon ablation") && md.contains("walker2d-medium, final score"), "{md}");
    assert!(md.contains("| method | h=1 | h=2 |") && md.contains("`ablation-horizon-walker2d-medium.png|svg`"), "{md}");
    assert!(md.contains("| train |"), "per-stage time: {md}");
    // Each curve against the paper: cari's smoke cell (paper 46.3) ends far below half of it.
    let row = md.lines().find(|l| l.starts_with("| hopper-medium | cari | 0 | ")).unwrap_or_default();
    assert!(md.contains("### Learning curves against the paper") && row.contains("| 46.3 |"), "{md}");
    assert!(md.contains("the paper's claim CARI ≥ ROMI ≥ CABI > BMIL: cari ≥ romi: not run"), "{md}");
    assert!(
        md.contains("## Mean of the last 3 evaluations") && md.contains("  - mean of the last 3 evaluations: "),
        "{md}"
    );
    let q = t.py_code(
        "import polars as pl; d = pl.read_csv('report/table1.csv'); print(sorted(d['method'].to_list()), d['final_mean'].is_finite().all(), d['last_mean'].is_finite().all(), (d['wall_s'] > 0).all())",
    );
    assert!(q.contains("['bcq', 'cari'] True True True"), "{q}");
    for f in ["report/table1.png", "report/curves/hopper-medium.png", "report/ablation-horizon-walker2d-medium.png"] {
        let b = std::fs::read(t.path(f)).unwrap_or_default();
        assert!(b.starts_with(b"\x89PNG") && b.len() > 5000, "{f}: not a PNG with content ({} bytes)", b.len());
    }
    let svg = std::fs::read_to_string(t.path("report/curves/hopper-medium.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("cari") && svg.contains("bcq"), "legend names the methods");
    // One legend row per method, its paper value beside its seeds; one row says what the dashes are.
    let dashes =
        svg.matches("dashed: the paper&apos;s score").count() + svg.matches("dashed: the paper's score").count();
    assert!(svg.contains("; paper 46.3)") && !svg.contains("cari: paper") && dashes == 1, "compact legend: {svg}");

    // Records: the study left each cell's scores, curve and manifests in results/, and so did
    // the Slurm task (`cari pipeline --results`). Without the run dirs (a fresh clone), the report reads the
    // same numbers from them, the plan and the study count them as done, and a changed config
    // makes them stale.
    let rec = |m: &str| t.path(&format!("results/smoke/hopper-medium/seed0/{m}"));
    for m in ["bcq", "cari"] {
        assert!(rec(m).join("record.json").is_file() && rec(m).join("curve.csv").is_file(), "{m}");
    }
    let slurm_rec = t.path("results/smoke/hopper-medium/seed1/bcq/record.json");
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&slurm_rec).unwrap()).unwrap();
    assert!(r["seed"] == 1 && r["final_score"].is_number(), "the Slurm task's record: {r}");
    assert!(script.contains(" --results '/"), "tasks record by absolute path: {script}");
    std::fs::remove_dir_all(t.path("results/smoke/hopper-medium/seed1")).unwrap(); // an import stands in below
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rec("cari").join("record.json")).unwrap()).unwrap();
    let dirs: Vec<&str> =
        r["chain"].as_array().unwrap().iter().map(|c| c["manifest"]["stage"].as_str().unwrap()).collect();
    assert!(dirs[0] == "train" && dirs.contains(&"mix") && dirs.contains(&"imagine"), "{dirs:?}");
    let cells_of = |csv: &str| {
        t.py_code(&format!(
            "import polars as pl; d = pl.read_csv('{csv}').filter(pl.col('tag').is_null() & (pl.col('seed') == 0)).sort('method'); print(d.select('method', 'final_score', 'last_score', 'best_score', 'machine').rows(), d['source'].to_list())"
        ))
    };
    let from_runs = cells_of("report/cells.csv");
    // Every stage names the machine it ran on, so costs from two machine kinds stay apart; the
    // records keep it (compared below with the runs' rows).
    let machine = cari::pipeline::host_cpu();
    assert!(machine.ends_with(" cores") && machine.matches(", ").count() >= 2, "{machine}");
    assert!(from_runs.contains(&format!("'{machine}')")), "cells.csv names this machine ({machine}): {from_runs}");
    let order_of = |csv: &str| {
        t.py_code(&format!(
            "import polars as pl; print(pl.read_csv('{csv}').filter(pl.col('variant') == 'hopper-medium').select('fidelity', 'method', 'tag', 'seed').rows())"
        ))
    };
    let runs_order = order_of("report/cells.csv");
    // `cari verify` checks the records against the manifests they carry and the run dirs here.
    let v = t.ok(&["verify", "data/runs", "--results", "results"]);
    assert!(
        v.contains("all intact") && v.contains("records (4 compared with their run dir here): all consistent"),
        "{v}"
    );
    let curve = rec("bcq").join("curve.csv");
    let good = std::fs::read(&curve).unwrap();
    std::fs::write(&curve, [&good[..], b"9999,1,1,1,1,1,1,1,1\n"].concat()).unwrap();
    let o = t.cari(&["verify", "data/runs", "--results", "results"]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(!o.status.success() && out.contains("differs from the curve its train stage wrote"), "{out}");
    std::fs::write(&curve, good).unwrap();
    std::fs::rename(t.path("data/runs"), t.path("data/runs-away")).unwrap();
    let mut imp = std::fs::File::create(t.path("old-cells.csv")).unwrap();
    use std::io::Write;
    writeln!(imp, "variant,method,tag,seed,final_score,last_score,best_score,final_episode_length,wall_s,cpu_s,stale")
        .unwrap();
    writeln!(imp, "hopper-medium,bcq,,1,12.5,11.0,20.25,,30.0,29.0,false").unwrap();
    drop(imp);
    let script = root().join("scripts/import-report-cells.py");
    let o = std::process::Command::new("python3")
        .args([script.to_str().unwrap(), "old-cells.csv", "smoke", "a test's import"])
        .current_dir(t.path(""))
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stdout).contains("1 records imported"), "{o:?}");
    t.ok(&["report", "--profile", "smoke", "--out", "report-rec"]);
    let from_records = cells_of("report-rec/cells.csv");
    assert_eq!(
        from_runs.replace("'run', 'run'", "'record', 'record'"),
        from_records,
        "the records give the runs' numbers"
    );
    assert_eq!(runs_order, order_of("report-rec/cells.csv"), "one row order, whatever the cells were read from");
    // Mixed: seed 1 from its run dir, seed 0's cells from their records.
    let part = t.path("data/runs-part/hopper-medium/smoke");
    std::fs::create_dir_all(&part).unwrap();
    std::os::unix::fs::symlink(t.path("data/runs-away/hopper-medium/smoke/seed1"), part.join("seed1")).unwrap();
    t.ok(&["report", "--profile", "smoke", "--runs", "data/runs-part", "--out", "report-mixed"]);
    assert_eq!(runs_order, order_of("report-mixed/cells.csv"), "runs and records interleave in one order");
    std::fs::remove_dir_all(t.path("data/runs-part")).unwrap();
    let md = std::fs::read_to_string(t.path("report-rec/table1.md")).unwrap();
    assert!(md.contains("4 come from `results/` records") && md.contains("1 were imported"), "{md}");
    let plan = t.ok(&plan_args);
    assert!(plan.contains("2 cells, 2 up to date (2 from records)"), "{plan}");
    assert!(plan.contains("recorded in results/smoke/hopper-medium/seed0/bcq"), "{plan}");
    let again = t.ok(&args);
    assert!(again.contains("recorded in results/smoke/hopper-medium/seed0/cari (current), skipped"), "{again}");
    assert!(!t.path("data/runs/hopper-medium/smoke/seed0/cari").exists(), "a recorded cell runs nothing");
    let mut changed = plan_args.clone();
    changed.extend(["--set", "budget.train_steps=150"]);
    let plan = t.ok(&changed);
    assert!(plan.contains("2 cells, 0 up to date") && plan.contains("left: 2 cells"), "{plan}");
    let _ = std::fs::remove_dir_all(t.path("data/runs")); // nothing ran: nothing was made
    std::fs::remove_dir_all(t.path("results/smoke/hopper-medium/seed1")).unwrap();
    std::fs::rename(t.path("data/runs-away"), t.path("data/runs")).unwrap();

    // New target data for seed 0 (only the datasets are rebuilt): its two cells are now
    // superseded; the report lists them apart and keeps them out of the table.
    let mut remix =
        vec!["pipeline", "--env", "hopper-medium", "--method", "bcq", "--config-dir", cfg, "--until", "mix"];
    remix.extend(small);
    remix.extend(["--set", "data.target_rows=2900"]);
    t.ok(&remix);
    let out = t.ok(&["report", "--profile", "smoke"]);
    assert!(out.contains("(2 superseded)"), "{out}");
    let md = std::fs::read_to_string(t.path("report/table1.md")).unwrap();
    let section = md.split("## Superseded cells").nth(1).unwrap_or_default();
    assert!(
        section.contains("| hopper-medium | cari | paper-text | bcq | 0 |") && section.contains("older `real`"),
        "{md}"
    );
    let table = md.split("## Superseded cells").next().unwrap_or_default();
    assert!(table.contains("[n=1]") && !table.contains("(46.3 ± 0.9)"), "only bcq seed 1 is left:\n{md}");
    let q = t.py_code(
        "import polars as pl; d = pl.read_csv('report/cells.csv').filter(pl.col('tag').is_null()); print(sorted(zip(d['method'], d['seed'], d['stale'])), (d['final_episode_length'] >= 1).all())",
    );
    assert!(q.contains("[('bcq', 0, True), ('bcq', 1, False), ('cari', 0, True)] True"), "{q}");

    // The default preset, cdg, beside them: its cells keep their stages in `<method>+cdg/` and
    // their records apart, and the report gives each preset its section, headed by the score
    // as the paper reports it (CDG's CARI: the best checkpoint re-evaluated). The data stages
    // go back to the study's rows, so the paper-text cells are current again and shared.
    let m = args_cdg.iter().position(|a| *a == "bcq,cari").unwrap();
    args_cdg[m] = "cari";
    let mut plan_cdg = args_cdg.clone();
    plan_cdg.push("--plan");
    let plan = t.ok(&plan_cdg);
    assert!(plan.contains("(smoke, preset cdg): 1 variants x 1 methods x 1 seeds = 1 cells, 0 up to date"), "{plan}");
    let out = t.ok(&args_cdg);
    assert!(out.contains("study: 1 cells (0 failed)"), "{out}");
    assert!(t.path("data/runs/hopper-medium/smoke/seed0/cari+cdg/pipeline.log").is_file());
    let r: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(t.path("results/smoke/hopper-medium/seed0/cari+cdg/record.json")).unwrap(),
    )
    .unwrap();
    assert!(r["method_dir"] == "cari+cdg" && r["reported_score"].is_number(), "{r}");
    assert!(t.ok(&plan_cdg).contains("1 cells, 1 up to date"));
    let md = std::fs::read_to_string(t.path("report/table1.md")).unwrap();
    let (cdg_part, text_part) = md.split_once("## Preset `paper-text`").unwrap_or_default();
    assert!(cdg_part.contains("## Preset `cdg`") && cdg_part.contains("### As the paper reports (headline)"), "{md}");
    assert!(cdg_part.contains("cari: its best evaluation's checkpoint re-evaluated with fresh episodes"), "{md}");
    assert!(!text_part.contains("As the paper reports (headline)") && text_part.contains("| bcq | cari |"), "{md}");
    let q = t.py_code(
        "import polars as pl; c = pl.read_csv('report/cells.csv').filter(pl.col('tag').is_null()); t = pl.read_csv('report/table1.csv'); print(sorted(zip(c['fidelity'], c['method'], c['seed'], c['stale'], c['reported_score'].is_not_null())), sorted(zip(t['fidelity'], t['method'], t['reported_rule'])))",
    );
    assert!(
        q.contains(
            "[('cdg', 'cari', 0, False, True), ('paper-text', 'bcq', 0, False, False), ('paper-text', 'bcq', 1, False, False), ('paper-text', 'cari', 0, False, False)] [('cdg', 'cari', 'best-reevaluated'), ('paper-text', 'bcq', 'final'), ('paper-text', 'cari', 'final')]"
        ),
        "{q}"
    );
    for f in ["report/table1+cdg.png", "report/curves/hopper-medium+cdg.png", "report/curves/hopper-medium.png"] {
        let b = std::fs::read(t.path(f)).unwrap_or_default();
        assert!(b.starts_with(b"\x89PNG") && b.len() > 5000, "{f}: not a PNG with content ({} bytes)", b.len());
    }

    // Learners as a dimension: CARI's D_total trained with its own BCQ (the cell above, recorded)
    // and with TD3+BC, which trains in `cari+cdg/train-td3bc` on the same imagination, records
    // there and gets a Table 1 section of its own.
    let mut learners = args_cdg.clone();
    learners.extend(["--learners", "bcq,td3bc"]);
    let mut plan_l = learners.clone();
    plan_l.push("--plan");
    let plan = t.ok(&plan_l);
    assert!(plan.contains("1 variants x 1 methods x 2 learners x 1 seeds = 2 cells, 1 up to date"), "{plan}");
    let td3 = plan.lines().find(|l| l.contains("hopper-medium/cari/train-td3bc/seed0")).unwrap_or("");
    assert!(td3.contains("cari+cdg/train-td3bc") && !td3.contains("imagine"), "only its train stage runs: {plan}");
    assert!(td3.contains("(+ ? for 1 never-measured stage)"), "not costed as free: {plan}");
    let out = t.ok(&learners);
    assert!(out.contains("study: 2 cells (0 failed)"), "{out}");
    let rec_l = t.path("results/smoke/hopper-medium/seed0/cari+cdg/train-td3bc/record.json");
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&rec_l).unwrap()).unwrap();
    assert!(r["learner"] == "td3bc" && r["chain"][0]["dir"] == "cari+cdg/train-td3bc", "{r}");
    assert!(t.ok(&plan_l).contains("2 cells, 2 up to date"));
    let md = std::fs::read_to_string(t.path("report/table1.md")).unwrap();
    assert!(md.contains("## Preset `cdg`, learner `td3bc`: every method's data"), "{md}");
    let q = t.py_code(
        "import polars as pl; c = pl.read_csv('report/cells.csv').filter(pl.col('fidelity') == 'cdg'); t = pl.read_csv('report/table1.csv').filter(pl.col('fidelity') == 'cdg'); print(sorted(zip(c['method'], c['learner'])), sorted(zip(t['method'], t['learner'], t['seeds'])))",
    );
    assert!(q.contains("[('cari', 'bcq'), ('cari', 'td3bc')] [('cari', 'bcq', 1), ('cari', 'td3bc', 1)]"), "{q}");
    let b = std::fs::read(t.path("report/table1+cdg~td3bc.png")).unwrap_or_default();
    assert!(b.starts_with(b"\x89PNG"), "the learner's own plot");
    // On a cluster: one array task per group runs both cells.
    learners.extend(["--slurm", "learners.sbatch"]);
    assert!(t.ok(&learners).contains("x 2 cells (methods x learners)"));
    let script = std::fs::read_to_string(t.path("learners.sbatch")).unwrap();
    assert!(
        script.contains("METHODS=('cari bcq -' 'cari td3bc -')") && script.contains("--learner \"$L\""),
        "{script}"
    );
    let e = t.fails(&["study", "--learners", "sac"]);
    assert!(e.contains("invalid value 'sac' for '--learners"), "{e}");

    // Unseen dynamics: `--robustness` adds each cell's agent over the default grid of body
    // masses (a cached stage beside its train stage); records carry the table and the report
    // gives each section a robustness table, plots and `robustness.csv`.
    let n = learners.len();
    learners.truncate(n - 2); // drop --slurm FILE
    learners.push("--robustness");
    // One (variant, seed) group, two jobs: both cells run at once, sharing the group's stages.
    let j = learners.iter().position(|a| *a == "--jobs").unwrap() + 1;
    learners[j] = "2";
    let out = t.ok(&learners);
    assert!(out.contains("study: 2 cells (0 failed)") && out.contains("with 2 job(s)"), "{out}");
    for (stage, rec) in [("cari+cdg/robustness", "cari+cdg"), ("cari+cdg/robustness-td3bc", "cari+cdg/train-td3bc")] {
        assert!(
            t.path(&format!("data/runs/hopper-medium/smoke/seed0/{stage}/robustness.parquet")).is_file(),
            "{stage}"
        );
        assert!(t.path(&format!("results/smoke/hopper-medium/seed0/{rec}/robustness.parquet")).is_file(), "{rec}");
    }
    let md = std::fs::read_to_string(t.path("report/table1.md")).unwrap();
    assert_eq!(md.matches("### Robustness over unseen dynamics").count(), 2, "one per learner's section:\n{md}");
    assert!(md.contains("| hopper-medium | cari | 1 | "), "{md}");
    let q = t.py_code(
        "import polars as pl; d = pl.read_csv('report/robustness.csv'); print(d.height, sorted(set(d['learner'])), sorted(set(d['body'])))",
    );
    assert!(q.contains("44 ['bcq', 'td3bc'] ['all', 'original', 'thigh', 'torso']"), "{q}");
    let b = std::fs::read(t.path("report/robustness/hopper-medium-torso+cdg~td3bc.png")).unwrap_or_default();
    assert!(b.starts_with(b"\x89PNG"), "the learner's robustness plot");
    let again = t.ok(&learners);
    assert!(again.contains("study: 2 cells (0 failed)"), "{again}");
    // The learner's cell logs apart from the method's own (the two may run at once).
    let log =
        std::fs::read_to_string(t.path("data/runs/hopper-medium/smoke/seed0/cari+cdg/pipeline-td3bc.log")).unwrap();
    assert!(log.contains("robustness-td3bc: up to date, skipped"), "cached: {log}");
    let own = std::fs::read_to_string(t.path("data/runs/hopper-medium/smoke/seed0/cari+cdg/pipeline.log")).unwrap();
    assert!(!own.contains("robustness-td3bc"), "{own}");

    // A `--set` experiment in a cell's own dirs (CARI's cdg train cut to 150 steps) is not the
    // study's cell. `cari report`, checking each cell against its config and the overrides the
    // study ran with, keeps it out of the tables and says what differs.
    let mut rep = vec!["report", "--profile", "smoke", "--config-dir", cfg, "--out", "report-check"];
    rep.extend(small);
    let out = t.ok(&rep);
    assert!(out.contains("(0 superseded)"), "the study's own cells pass: {out}");
    let mut exp = vec!["pipeline", "--env", "hopper-medium", "--method", "cari", "--config-dir", cfg];
    exp.extend(small);
    exp.extend(["--set", "budget.train_steps=150"]);
    t.ok(&exp);
    let out = t.ok(&rep);
    assert!(out.contains("(1 superseded)"), "{out}");
    let md = std::fs::read_to_string(t.path("report-check/table1.md")).unwrap();
    let section = md.split("## Superseded cells").nth(1).unwrap_or_default();
    assert!(
        section.contains("| hopper-medium | cari | cdg | bcq | 0 |")
            && section.contains("`cari+cdg/train` ran with other settings: config `budget.steps` changed: 150 -> 200"),
        "{md}"
    );
}

/// `--plan` on a cell whose train stage was cut short and has not finished anywhere: the stage
/// is costed at its own rate so far (its CPU time over the steps it did, times the steps left),
/// not left out of the total as never measured.
#[test]
fn a_cut_short_stage_never_measured_is_costed_at_its_own_rate() {
    let t = TestEnv::new();
    let cfg = root().join("pipelines");
    let cfg = cfg.to_str().unwrap();
    let sets = [
        "--set",
        "data.target_rows=3000",
        "--set",
        "data.source_rows=3000",
        "--set",
        "budget.train_steps=3000",
        "--set",
        "budget.eval_every=100",
        "--set",
        "evaluate.episodes=1",
    ];
    let mut run = vec!["pipeline", "--env", "hopper-medium", "--method", "bcq", "--config-dir", cfg];
    run.extend(["--fidelity", "paper-text"]);
    run.extend(sets);
    let mut child = std::process::Command::new(common::bin())
        .args(&run)
        .current_dir(t.path(""))
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let cell = t.path("data/runs/hopper-medium/smoke/seed0/bcq");
    let saved = || {
        std::fs::read_dir(&cell).into_iter().flatten().flatten().any(|e| {
            e.file_name().to_string_lossy().starts_with(".train.resume-") && e.path().join("elapsed.json").is_file()
        })
    };
    let t0 = std::time::Instant::now();
    while !saved() && child.try_wait().unwrap().is_none() && t0.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    child.kill().unwrap();
    let status = child.wait().unwrap();
    assert!(saved() && !status.success(), "the train stage must be cut after its first checkpoint ({status})");
    let mut plan = vec!["study", "--profile", "smoke", "--seeds", "1", "--variants", "hopper-medium", "--methods"];
    plan.extend(["bcq", "--config-dir", cfg, "--fidelity", "paper-text", "--plan"]);
    plan.extend(sets);
    let p = t.ok(&plan);
    let line = p.lines().find(|l| l.contains("hopper-medium/bcq/seed0")).unwrap_or_default();
    assert!(line.contains("bcq/train (resumes at step ") && line.contains("/3000; "), "{p}");
    assert!(line.contains(" spent; ~") && line.contains(" left at its own rate)"), "{p}");
    assert!(!p.contains("never measured"), "the cut stage is costed: {p}");
}
