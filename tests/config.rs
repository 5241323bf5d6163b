//! Nothing a user types may panic or run on nonsense: every numeric field of the merged config
//! schema (all methods, both robots, all profiles) and every numeric flag of every subcommand
//! is tried with 0, −1, a huge value, NaN/±inf and a wrong type, against the real binary. A
//! refused value exits 2 with a message naming the field or flag, and leaves no file behind.

use crate::common;
use cari::pipeline::config::{ConfigRequest, field_range, leaves, resolve};
use common::{TestEnv, bin, root};
use std::collections::BTreeMap;
use std::process::Command;

/// Fields where 0 means something (the seed, "all rows", "no imagined rows", "no penalty or
/// noise"): the test's own list, not read from the code under test.
const ZERO_OK: &[&str] = &[
    "seed",
    "budget.model_max_rows",
    "train.imagined_per_batch",
    "cabi.reward_penalty",
    "bmil.noise_scale",
    "dara.eta",
    "dara.noise_std",
    // TD3+BC with α = 0 is plain behaviour cloning, with no smoothing noise plain TD3's
    // target; IQL with β = 0 weighs every row alike (behaviour cloning again).
    "learner.td3bc.alpha",
    "learner.td3bc.policy_noise",
    "learner.td3bc.noise_clip",
    "learner.iql.temperature",
    // BCQ with φ = 0 acts with the VAE's decoded actions ranked by Q; λ = 0 takes the larger
    // twin Q in the target; a KL weight of 0 leaves a plain autoencoder.
    "learner.bcq.phi",
    "learner.bcq.lambda",
    "learner.bcq.vae_kl_weight",
];

fn names(dir: &str) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(root().join("pipelines").join(dir))
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().to_str()?.strip_suffix(".toml").map(String::from))
        .collect();
    v.sort();
    v
}

/// Every numeric leaf of the merged configs, with one (variant, profile, method) that has it.
fn numeric_fields() -> BTreeMap<String, (String, String, String, toml::Value)> {
    let mut out = BTreeMap::new();
    for method in names("methods") {
        for profile in names("profiles") {
            for (env, fidelity) in names("fidelity").iter().flat_map(|f| {
                ["hopper-medium", "walker2d-medium-replay", "hopper-medium-expert"].map(|e| (e, f.clone()))
            }) {
                let req = ConfigRequest {
                    dir: root().join("pipelines"),
                    env: env.into(),
                    profile: profile.clone(),
                    method: method.clone(),
                    seed: 0,
                    overrides: vec![],
                    fidelity: Some(fidelity.clone()),
                };
                let (_, t) = resolve(&req)
                    .unwrap_or_else(|e| panic!("shipped config {env}/{profile}/{method} ({fidelity}): {e}"));
                for (path, v) in leaves(&t) {
                    let number = |v: &toml::Value| matches!(v, toml::Value::Integer(_) | toml::Value::Float(_));
                    let list = matches!(&v, toml::Value::Array(a) if !a.is_empty() && a.iter().all(number));
                    if number(&v) || list {
                        out.entry(path).or_insert_with(|| (env.to_string(), profile.clone(), method.clone(), v));
                    }
                }
            }
        }
    }
    out
}

fn files_in(dir: &std::path::Path) -> Vec<String> {
    let mut v = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            if e.path().is_dir() {
                todo.push(e.path());
            }
            v.push(e.path().strip_prefix(dir).unwrap().display().to_string());
        }
    }
    v
}

/// Runs `cari args`, which should refuse at once: one that is still running after 20 s took a
/// bad value for a good one and is running the cell; it is killed and the test fails.
fn refused_quickly(t: &TestEnv, args: &[&str]) -> std::process::Output {
    let mut child = Command::new(bin())
        .args(args)
        .current_dir(t.dir.path())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed().as_secs() > 20 {
            child.kill().unwrap();
            panic!("cari {args:?} accepted the value and ran for 20 s");
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.wait_with_output().unwrap()
}

#[test]
fn every_numeric_config_field_refuses_nonsense_naming_it_and_writing_nothing() {
    let fields = numeric_fields();
    assert!(fields.len() >= 25, "the walk found only {} numeric fields: {:?}", fields.len(), fields.keys());
    for p in ["budget.train_steps", "evaluate.episodes", "cabi.top_k", "dara.hidden", "source.dynamics.body_mass.torso"]
    {
        assert!(fields.contains_key(p), "{p} not in the merged schema: {:?}", fields.keys());
    }
    let uncovered: Vec<&String> = fields.keys().filter(|p| field_range(p).is_none()).collect();
    assert!(uncovered.is_empty(), "numeric config fields without a range in FIELD_RANGES: {uncovered:?}");
    let cfg = root().join("pipelines");
    let mut tried = 0;
    for (path, (env, profile, method, v)) in &fields {
        let scalar: &[(&str, bool)] = &[
            ("0", ZERO_OK.contains(&path.as_str())),
            ("-1", false),
            ("1000000000000000000", path == "seed"),
            ("1e300", false),
            ("nan", false),
            ("inf", false),
            ("-inf", false),
            ("\"x\"", false),
            ("[1]", false),
        ];
        // Lists of widths: each element is checked, and a scalar is the wrong type.
        let list: &[(&str, bool)] = &[
            ("[0]", false),
            ("[256, -1]", false),
            ("[1000000000000000000]", false),
            ("[nan]", false),
            ("[]", false),
            ("[\"x\"]", false),
            ("256", false),
            ("[64, 64, 64]", true),
        ];
        let cases = if v.is_array() { list } else { scalar };
        for (value, ok) in cases {
            let t = TestEnv::new();
            let set = format!("{path}={value}");
            let args = [
                "pipeline",
                "--env",
                env,
                "--profile",
                profile,
                "--method",
                method,
                "--config-dir",
                cfg.to_str().unwrap(),
                "--set",
                &set,
            ];
            if *ok {
                // Accepted: `status` resolves the same config and runs nothing.
                let mut a = args.to_vec();
                a[0] = "status";
                t.ok(&a);
                continue;
            }
            tried += 1;
            let o = refused_quickly(&t, &args);
            let err = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(2), "--set {set} ({env}/{profile}/{method}): want exit 2, got\n{err}");
            assert!(err.contains(&format!("`{path}`")), "--set {set}: the message must name the field:\n{err}");
            assert!(!err.contains("panicked"), "--set {set}: {err}");
            let left = files_in(t.dir.path());
            assert!(left.is_empty(), "--set {set} left files behind: {left:?}");
        }
    }
    assert!(tried > 200, "only {tried} refusals tried");
}

#[test]
fn config_rules_across_fields_name_both() {
    let t = TestEnv::new();
    let cfg = root().join("pipelines");
    let base = ["pipeline", "--config-dir", cfg.to_str().unwrap(), "--set"];
    let mut a = base.to_vec();
    a.push("budget.eval_every=201");
    let err = t.fails(&a);
    assert!(err.contains("`budget.eval_every` and `budget.train_steps`") && err.contains("smoke.toml"), "{err}");
    let mut a = base.to_vec();
    a.extend(["data.target_rows=300", "--set", "mix.target_fraction=0.001"]);
    let err = t.fails(&a);
    assert!(err.contains("keeps no target row"), "{err}");
    // The ensemble's size is config: elites are chosen among the members, and a size of its
    // own is a fit of its own (a stage dir beside the default one).
    let mut a = base.to_vec();
    a.extend(["model.members=5", "--set", "model.elites=6"]);
    let err = t.fails(&a);
    assert!(err.contains("`model.elites` and `model.members`") && err.contains("need elites <= members"), "{err}");
    let mut a = base.to_vec();
    a.push("model.members=0");
    assert!(t.fails(&a).contains("`model.members`"));
    let mut a = base.to_vec();
    a.extend(["model.members=5", "--set", "model.elites=3"]);
    a[0] = "status";
    let out = t.ok(&a);
    assert!(out.contains("fit-model-reverse-context-w64-m5e3"), "{out}");
    // The data-range switch is read by the model-rollout methods only: CABI's own rollouts
    // would ignore it, so it is refused there by name; a negative margin is refused by range.
    let mut a = base.to_vec();
    a.extend(["imagine.data_range_margin=0.1", "--method", "cabi"]);
    let err = t.fails(&a);
    assert!(err.contains("`imagine.data_range_margin`") && err.contains("romi, cari, fomi"), "{err}");
    let mut a = base.to_vec();
    a.push("imagine.data_range_margin=-0.5");
    assert!(t.fails(&a).contains("`imagine.data_range_margin`"));
    let mut a = base.to_vec();
    a.extend(["imagine.data_range_margin=0.1", "--method", "romi"]);
    a[0] = "status";
    t.ok(&a);
    // A seed past what TOML holds is refused by name, not wrapped to a negative number.
    let err = t.fails(&["pipeline", "--config-dir", cfg.to_str().unwrap(), "--seed", "18446744073709551615"]);
    assert!(err.contains("--seed") && err.contains("`seed`"), "{err}");
    assert!(files_in(t.dir.path()).is_empty());
}

/// `source.shifts` (several source dynamics) is refused where it cannot mean one thing, naming
/// the key and writing nothing; accepted, its first entry is the source's dynamics and the
/// cell's mix-side stages carry its tag.
#[test]
fn several_source_dynamics_are_checked_before_anything_runs() {
    let t = TestEnv::new();
    let cfg = root().join("pipelines");
    let run = |cmd: &str, sets: &[&str]| {
        let mut a = vec![cmd, "--env", "hopper-medium", "--profile", "smoke", "--config-dir", cfg.to_str().unwrap()];
        for s in sets {
            a.extend(["--set", s]);
        }
        refused_quickly(&t, &a)
    };
    let two = "source.shifts=[{body_mass={torso=1.5}},{body_mass={torso=3.0}}]";
    for (sets, want) in [
        (vec!["target.shifts=[{body_mass={torso=1.5}}]"], "`target.shifts`: only the source side"),
        (vec!["source.shifts=[{body_mass={torso=1.5}}]"], "expected at least two dynamics"),
        (vec!["source.shifts=[{body_mass={torso=1.5}},{body_mass={torso=1.0}}]"], "`source.shifts[1]`: the original"),
        (vec!["source.shifts=[{body_mass={torso=1.5}},{body_mass={torso=1.5}}]"], "the same dynamics as shifts[0]"),
        (vec![two, "source.file=\"x.hdf5\""], "`source.file` = x.hdf5 names one"),
        (vec!["source.shifts=[{body_mass={torso=1.5}},{mass=2}]"], "unknown field `mass`"),
    ] {
        let o = run("pipeline", &sets);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{sets:?}: {err}");
        assert!(err.contains("--set "), "names where it was set: {err}");
    }
    assert!(files_in(t.dir.path()).is_empty());
    let behavior = format!("data.behavior_dir={:?}", root().join("data/behavior").display().to_string());
    let o = run("status", &[two, "data.behavior_fallback=\"target\"", &behavior]);
    let out = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{out}");
    for stage in [
        "generate-source-torso_mass_x1.5",
        "convert-source-torso_mass_x3",
        "mix@src-torso_mass_x1.5-torso_mass_x3",
        "fit-model-reverse-context-w64@src-torso_mass_x1.5-torso_mass_x3",
    ] {
        assert!(out.contains(stage), "{stage}: {out}");
    }
}

/// A fidelity preset is a config layer (`--fidelity`), named in `cari status` with what it
/// changes; its cells have their own stage dirs (`<method>+cdg/`, `mix-first/`), and the
/// switches route the data as CDG does (rollout starts and BCQ's real rows from the full target).
#[test]
fn fidelity_presets_are_config_layers_with_their_own_identity() {
    let t = TestEnv::new();
    let cfg = root().join("pipelines");
    let status = |args: &[&str]| {
        let mut a = vec!["status", "--config-dir", cfg.to_str().unwrap()];
        a.extend_from_slice(args);
        t.ok(&a)
    };
    let line = |out: &str, stage: &str| {
        out.lines().find(|l| l.trim_start().starts_with(&format!("{stage} "))).unwrap_or("").to_string()
    };
    let me = status(&["--env", "walker2d-medium-expert", "--method", "cari", "--fidelity", "cdg"]);
    for want in [
        "fidelity cdg: the method's stages in cari+cdg/",
        "imagine.horizon.walker2d = 7 (paper-text: 5)",
        "imagine.terminal_step = true",
        "imagine.reverse_start = \"state\"",
        "mix.medium_expert = \"first\"",
        "train.bcq_real_data = \"target-full\" (paper-text: \"mix\")",
    ] {
        assert!(me.contains(want), "missing {want:?} in\n{me}");
    }
    assert!(line(&me, "mix-first").contains("convert-target, convert-source"), "{me}");
    assert!(line(&me, "fit-model-reverse-context-w64-first").contains("mix-first"), "{me}");
    assert!(line(&me, "imagine").contains("after convert-target,"), "rollouts start from the target set:\n{me}");
    assert!(line(&me, "train").contains("convert-target"), "{me}");
    // cdg is the default preset.
    assert_eq!(me, status(&["--env", "walker2d-medium-expert", "--method", "cari"]));
    // paper-text: the base layers alone, plain paths, the mix everywhere.
    let plain = status(&["--env", "walker2d-medium-expert", "--method", "cari", "--fidelity", "paper-text"]);
    assert!(!plain.contains("fidelity") && !plain.contains("-first"), "{plain}");
    assert!(line(&plain, "imagine").contains("after mix,"), "{plain}");
    // Outside medium-expert the mix is the same under both presets.
    let hm = status(&["--env", "hopper-medium", "--method", "romi", "--fidelity", "cdg"]);
    assert!(line(&hm, "mix").contains("convert-target") && !hm.contains("-first"), "{hm}");
    // CABI's learner is OfflineRL's BCQ under cdg: status names what it changes.
    let cabi = status(&["--env", "hopper-medium", "--method", "cabi", "--fidelity", "cdg", "--profile", "local"]);
    for want in [
        "cabi+cdg/",
        "learner.bcq.batch = 256 (paper-text: 100)",
        "learner.bcq.phi = 0.001 (paper-text: 0.05)",
        "learner.bcq.actor_hidden = [400, 400] (paper-text: unset)",
        "learner.bcq.vae_kl_weight = 2.0 (paper-text: unset)",
    ] {
        assert!(cabi.contains(want), "missing {want:?} in\n{cabi}");
    }
    // Its two ensembles are OfflineRL's, 100 epochs each, terminal rows kept: stages of their own.
    for want in [
        "model.recipe = \"offlinerl\" (paper-text: unset)",
        "model.epochs = 100 (paper-text: unset)",
        "model.exclude_terminals = false",
        "fit-model-forward-plain-w400-offlinerl-epochs100 ",
        "fit-model-reverse-plain-w400-offlinerl-epochs100 ",
    ] {
        assert!(cabi.contains(want), "missing {want:?} in\n{cabi}");
    }
    let plain =
        status(&["--env", "hopper-medium", "--method", "cabi", "--fidelity", "paper-text", "--profile", "local"]);
    assert!(plain.contains("fit-model-forward-plain-w400 ") && !plain.contains("offlinerl"), "{plain}");
    // OfflineRL's ensemble has no context head: CARI's model cannot take its recipe.
    let c = cfg.to_str().unwrap();
    let e = t.fails(&["status", "--config-dir", c, "--method", "cari", "--set", "model.recipe=\"offlinerl\""]);
    assert!(e.contains("`model.recipe` and `model.context`") && e.contains("no context head"), "{e}");
    let e = t.fails(&["status", "--config-dir", c, "--method", "cabi", "--set", "model.epochs=0"]);
    assert!(e.contains("model.epochs"), "{e}");
    // The smoke profile pins its narrow learners over the preset: the batch is CDG's, the widths smoke's.
    let smoke = status(&["--env", "hopper-medium", "--method", "cabi", "--fidelity", "cdg"]);
    assert!(smoke.contains("learner.bcq.batch = 256") && !smoke.contains("actor_hidden"), "{smoke}");
    // CDG's real-data ratio 0.7 is paper-text's CABI setting already (30 of every 100 rows).
    assert!(!cabi.contains("train.imagined_per_batch = "), "{cabi}");
    let e = t.fails(&["status", "--config-dir", cfg.to_str().unwrap(), "--fidelity", "cgd"]);
    assert!(e.contains("fidelity/cgd.toml") && e.contains("available: cdg, paper-text"), "{e}");
    let e = t.fails(&["status", "--config-dir", cfg.to_str().unwrap(), "--fidelity", "../methods/cari"]);
    assert!(e.contains("--fidelity") && e.contains("expected a preset name"), "{e}");
    // The preset names the cell's dirs, so it cannot be set around `--fidelity`.
    let e = t.fails(&["status", "--config-dir", cfg.to_str().unwrap(), "--set", "fidelity=\"cdg\""]);
    assert!(e.contains("--set fidelity=") && e.contains("set it with --fidelity"), "{e}");
    // A preset naming a method that does not exist is refused, naming the table and the file.
    let copy = t.path("cfg");
    for dir in ["", "envs", "profiles", "methods", "fidelity"] {
        std::fs::create_dir_all(copy.join(dir)).unwrap();
        for f in std::fs::read_dir(cfg.join(dir)).unwrap().flatten().filter(|f| f.path().is_file()) {
            std::fs::copy(f.path(), copy.join(dir).join(f.file_name())).unwrap();
        }
    }
    // A profile's `[pin]` keys win over the preset (CDG's CABI φ 0.001), and `--set` over them;
    // a pinned method section applies only to the methods that have it, and a non-table pin
    // is refused.
    let smoke = std::fs::read_to_string(copy.join("profiles/smoke.toml")).unwrap();
    let unpinned = &smoke[..smoke.find("\n[pin.").unwrap_or(smoke.len())];
    std::fs::write(copy.join("profiles/pinned.toml"), format!("{unpinned}\n[pin.learner.bcq]\nphi = 0.2\n")).unwrap();
    let resolved = |method: &str, sets: Vec<String>| {
        let req = ConfigRequest {
            dir: copy.clone(),
            env: "hopper-medium".into(),
            profile: "pinned".into(),
            method: method.into(),
            seed: 0,
            overrides: sets,
            fidelity: Some("cdg".into()),
        };
        resolve(&req).map(|c| c.0)
    };
    assert_eq!(resolved("cabi", vec![]).unwrap().bcq_config().phi, 0.2);
    assert_eq!(resolved("cabi", vec!["learner.bcq.phi=0.3".into()]).unwrap().bcq_config().phi, 0.3);
    std::fs::write(copy.join("profiles/pinned.toml"), format!("{unpinned}\n[pin.cabi]\ntop_k = 0.3\n")).unwrap();
    assert_eq!(resolved("cabi", vec![]).unwrap().cabi.unwrap().top_k, 0.3);
    assert!(resolved("romi", vec![]).unwrap().cabi.is_none(), "a pin gave ROMI a [cabi] section");
    std::fs::write(copy.join("profiles/pinned.toml"), format!("pin = 3\n{unpinned}")).unwrap();
    let e = resolved("romi", vec![]).unwrap_err().to_string();
    assert!(e.contains("pinned.toml") && e.contains("`pin`: expected a table"), "{e}");
    std::fs::write(copy.join("fidelity/typo.toml"), "[method.cary.imagine]\nstarts = \"target-full\"\n").unwrap();
    let e = t.fails(&["status", "--config-dir", copy.to_str().unwrap(), "--fidelity", "typo"]);
    assert!(e.contains("typo.toml") && e.contains("`[method.cary]`: no such method"), "{e}");
    // A method is its file's sections: a later layer tunes them but cannot add one, which would
    // make a ROMI cell CABI's (both directions fitted) under ROMI's name.
    let e =
        t.fails(&["pipeline", "--config-dir", cfg.to_str().unwrap(), "--method", "romi", "--set", "cabi.top_k=0.3"]);
    assert!(
        e.contains("--set cabi.top_k=0.3") && e.contains("method `romi`") && e.contains("use --method cabi"),
        "{e}"
    );
    std::fs::write(copy.join("fidelity/adds.toml"), "[method.bcq.imagine]\nhorizon = { hopper = 3, walker2d = 3 }\n")
        .unwrap();
    let e = t.fails(&["status", "--config-dir", copy.to_str().unwrap(), "--fidelity", "adds", "--method", "bcq"]);
    assert!(e.contains("adds.toml [method.bcq]") && e.contains("has no `[imagine]` section"), "{e}");
    // ... and a method file's sections must make one method: DARA imagines nothing.
    let dara = std::fs::read_to_string(copy.join("methods/dara.toml")).unwrap();
    std::fs::write(
        copy.join("methods/dara-model.toml"),
        format!("{dara}\n[model]\ndirection = \"reverse\"\ncontext = \"none\"\n"),
    )
    .unwrap();
    let e = t.fails(&["status", "--config-dir", copy.to_str().unwrap(), "--method", "dara-model"]);
    assert!(e.contains("dara-model.toml") && e.contains("`[dara]` relabels the mix and imagines nothing"), "{e}");
    assert!(!t.path("data").exists(), "status writes nothing");
}

/// Flags where 0 means something.
const FLAG_ZERO_OK: &[&str] = &[
    "--seed",
    "--max-rows",
    "--checkpoint-every-s",
    "--imagined-per-batch",
    "--max-trace",
    // CABI without its penalty (as `cabi.reward_penalty = 0`).
    "--reward-penalty",
    "--start-steps",
    "--eta",
    "--noise-std",
    "--noise-scale",
    // Keep imagined steps inside the data's own range, no wider.
    "--data-range-margin",
    "--stop-at-return",
    // A return to match: walker2d-random's episodes average 0.9 and go down to −16.
    "--target-return",
];

fn cari_check(args: &[&str]) -> (Option<i32>, String) {
    let d = tempfile::tempdir().unwrap();
    let o = Command::new(bin()).args(args).current_dir(d.path()).env("CARI_CHECK_ARGS", "1").output().unwrap();
    assert!(files_in(d.path()).is_empty(), "cari {args:?} wrote files");
    (o.status.code(), format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr)))
}

fn help(cmd: &[&str]) -> String {
    let mut a = cmd.to_vec();
    a.push("--help");
    cari_check(&a).1
}

/// Subcommands (nested ones as `env replay`), read from `--help` as a user finds them.
fn subcommands(prefix: &[&str]) -> Vec<Vec<String>> {
    let h = help(prefix);
    let mut out = Vec::new();
    let Some(list) = h.split("Commands:").nth(1) else { return vec![prefix.iter().map(|s| s.to_string()).collect()] };
    for line in list.lines().skip(1) {
        if !line.starts_with("  ") {
            break;
        }
        let name = line.split_whitespace().next().unwrap_or("");
        if name.is_empty() || name == "help" {
            continue;
        }
        let mut p: Vec<&str> = prefix.to_vec();
        p.push(name);
        out.extend(subcommands(&p));
    }
    out
}

#[test]
fn every_numeric_flag_of_every_subcommand_refuses_nonsense_by_name() {
    let mut numeric = Vec::new();
    for cmd in subcommands(&[]) {
        let cmd: Vec<&str> = cmd.iter().map(String::as_str).collect();
        for line in help(&cmd).lines() {
            let w: Vec<&str> = line.split_whitespace().collect();
            let Some(i) = w.iter().position(|x| x.starts_with("--")) else { continue };
            let flag = w[i].trim_end_matches(',');
            if !w.get(i + 1).is_some_and(|v| v.starts_with('<')) || flag == "--help" {
                continue;
            }
            // A flag that refuses "x" as its value, and is no list of names, takes a number.
            let mut a = cmd.clone();
            a.extend([flag, "x"]);
            let (_, out) = cari_check(&a);
            if !out.contains(&format!("invalid value 'x' for '{flag}")) || out.contains("possible values") {
                continue;
            }
            numeric.push(format!("{} {flag}", cmd.join(" ")));
            for v in ["0", "-1", "1000000000000000000", "1e300", "nan", "inf", "-inf", "1.5x"] {
                let accepted = (v == "0" && FLAG_ZERO_OK.contains(&flag))
                    || (v == "1000000000000000000" && flag == "--seed")
                    || (v == "-1" && ["--stop-at-return", "--target-return"].contains(&flag));
                let mut a = cmd.clone();
                a.extend([flag, v]);
                let (code, out) = cari_check(&a);
                if accepted {
                    assert!(!out.contains(&format!("invalid value '{v}'")), "cari {a:?} refused a good value:\n{out}");
                    continue;
                }
                assert_eq!(code, Some(2), "cari {a:?}: want exit 2:\n{out}");
                assert!(out.contains(&format!("invalid value '{v}' for '{flag}")), "cari {a:?}: name the flag:\n{out}");
            }
        }
    }
    // The walk saw the stage commands' budgets (and so would see a new flag).
    for f in ["train --steps", "fit-model --members", "imagine --horizon", "mix --target-fraction", "study --seeds"] {
        assert!(numeric.iter().any(|n| n == f), "{f} not found among numeric flags: {numeric:?}");
    }
    assert!(numeric.len() >= 30, "{numeric:?}");
}

/// BCQ's settings come from `[learner.bcq]`: sfujim's by default (the train stage's key holds
/// none of the optional fields, so paper-text cells keep their keys), OfflineRL's for CABI
/// under cdg (batch 256 of which 77 imagined, as CDG's `int(256 x 0.7)` real rows leave), and a
/// `--set learner.bcq.*` reaches the learner.
#[test]
fn bcq_hyperparameters_are_config() {
    let cfg_at = |profile: &str, method: &str, fidelity: &str, overrides: Vec<String>| {
        resolve(&ConfigRequest {
            dir: root().join("pipelines"),
            env: "hopper-medium".into(),
            profile: profile.into(),
            method: method.into(),
            seed: 0,
            overrides,
            fidelity: Some(fidelity.into()),
        })
        .unwrap()
        .0
        .bcq_config()
    };
    let cfg = |method: &str, fidelity: &str, overrides: Vec<String>| cfg_at("local", method, fidelity, overrides);
    let d = cari::agents::bcq::BcqConfig::default();
    let romi = cfg("romi", "paper-text", vec![]);
    assert_eq!(romi, cari::agents::bcq::BcqConfig { weighted_real: true, ..d.clone() });
    let keys: Vec<String> = serde_json::to_value(&romi).unwrap().as_object().unwrap().keys().cloned().collect();
    assert_eq!(
        keys,
        [
            "act_samples",
            "batch",
            "gamma",
            "imagined_per_batch",
            "lambda",
            "lr",
            "phi",
            "target_samples",
            "tau",
            "weighted_real"
        ],
        "paper-text's train key must stay what it was"
    );
    assert_eq!(cfg("romi", "cdg", vec![]), romi, "cdg keeps sfujim's BCQ for ROMI");
    let plain = cfg("cabi", "paper-text", vec![]);
    assert_eq!((plain.batch, plain.imagined_per_batch, plain.phi), (100, 30, 0.05));
    let c = cfg("cabi", "cdg", vec![]);
    assert_eq!((c.batch, c.imagined_per_batch, c.phi, c.lr), (256, 77, 0.001, 1e-3));
    assert_eq!((c.actor_lr, c.critic_lr, c.vae_lr, c.vae_kl_weight), (Some(3e-4), Some(3e-4), Some(1e-3), Some(2.0)));
    assert_eq!((c.actor_hidden.as_deref(), c.critic_hidden.as_deref()), (Some(&[400, 400][..]), Some(&[400, 400][..])));
    assert!(!c.weighted_real, "CDG's CABI draws real rows uniformly (train_d4rl.py:37 weights=None)");
    let set = cfg("bcq", "cdg", vec!["learner.bcq.phi=0.1".into(), "learner.bcq.batch=50".into()]);
    assert_eq!((set.phi, set.batch, set.imagined_per_batch), (0.1, 50, 0), "plain BCQ has no imagined rows");
    // The networks are built as configured: the critics' and the actor's widths, and the VAE's
    // learning rate and KL weight.
    let agent = cari::agents::bcq::Bcq::new(c, 11, 3, 0);
    assert_eq!((agent.vae.cfg.lr, agent.vae.cfg.kl_weight, agent.vae.cfg.batch), (1e-3, 2.0, 256));
    let mut t = std::collections::BTreeMap::new();
    agent.put(&mut t);
    let shapes: Vec<(String, Vec<usize>)> = t
        .iter()
        .filter(|(k, _)| k.starts_with("q1.") || k.starts_with("actor."))
        .map(|(k, v)| (k.clone(), v.shape.clone()))
        .collect();
    assert!(shapes.iter().any(|(_, s)| s == &[400, 400]), "{shapes:?}");
    assert!(!shapes.iter().any(|(_, s)| s.contains(&300)), "sfujim's 300 is gone: {shapes:?}");
    // The smoke profile narrows every network, the VAE included, and decodes fewer actions.
    let smoke = cfg_at("smoke", "romi", "paper-text", vec![]);
    assert_eq!((smoke.vae_hidden, smoke.act_samples, smoke.target_samples), (Some(64), 10, 2));
    let agent = cari::agents::bcq::Bcq::new(smoke, 11, 3, 0);
    assert_eq!(agent.vae.cfg.hidden, 64);
    let mut t = std::collections::BTreeMap::new();
    agent.put(&mut t);
    let wide: Vec<_> = t.iter().filter(|(k, v)| !k.starts_with("adam.") && v.shape.iter().any(|d| *d > 64)).collect();
    assert!(wide.is_empty(), "every layer at most 64 wide: {:?}", wide.iter().map(|w| w.0).collect::<Vec<_>>());
}

/// `CARI_LOG` is typed input too: a filter that does not parse stops the command before it
/// runs (it used to fall back to the default level in silence), and a good one is taken.
#[test]
fn a_log_filter_that_does_not_parse_is_refused_by_name() {
    let run = |filter: &str| {
        let d = tempfile::tempdir().unwrap();
        let o = Command::new(bin()).arg("devices").current_dir(d.path()).env("CARI_LOG", filter).output().unwrap();
        assert!(files_in(d.path()).is_empty(), "CARI_LOG={filter} wrote files");
        (o.status.code(), String::from_utf8_lossy(&o.stderr).into_owned())
    };
    let (code, err) = run("cari=loud");
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("CARI_LOG=\"cari=loud\"") && err.contains("expected directives such as"), "{err}");
    for good in ["warn", "cari::pipeline=debug,warn", "off"] {
        let (_, err) = run(good);
        assert!(!err.contains("CARI_LOG"), "CARI_LOG={good} refused: {err}");
    }
}

/// A per-robot field (`imagine.horizon`) takes one value for both robots, from `--set` or a
/// file, with the same resolved config as the table, its ranges still checked per robot; a
/// `--set` with an empty key part is refused by name.
#[test]
fn one_value_sets_a_per_robot_field_for_both_robots() {
    let req = |overrides: &[&str]| ConfigRequest {
        dir: root().join("pipelines"),
        env: "walker2d-medium-replay".into(),
        profile: "smoke".into(),
        method: "romi".into(),
        seed: 0,
        overrides: overrides.iter().map(|s| s.to_string()).collect(),
        fidelity: None,
    };
    let (one, one_t) = resolve(&req(&["imagine.horizon=3"])).unwrap();
    let (both, both_t) = resolve(&req(&["imagine.horizon.hopper=3", "imagine.horizon.walker2d=3"])).unwrap();
    assert_eq!(format!("{one:?}"), format!("{both:?}"));
    assert_eq!(one_t, both_t);
    assert_eq!(one_t["imagine"]["horizon"]["walker2d"].as_integer(), Some(3));
    // A later per-robot key still wins over the one value.
    let (mixed, _) = resolve(&req(&["imagine.horizon=3", "imagine.horizon.walker2d=7"])).unwrap();
    let h = mixed.imagine.as_ref().map(|i| (i.horizon.hopper, i.horizon.walker2d));
    assert_eq!(h, Some((3, 7)));
    let e = resolve(&req(&["imagine.horizon=0"])).unwrap_err().to_string();
    assert!(e.contains("imagine.horizon.hopper") && e.contains("from 1 to 1000"), "{e}");
    for bad in ["=3", "imagine..horizon=3", ".x=1"] {
        let e = resolve(&req(&[bad])).unwrap_err().to_string();
        assert!(e.contains(bad) && e.contains("non-empty parts"), "{bad}: {e}");
    }
}

/// `data.target_rows = "d4rl"` (the paper profile) sizes each variant's datasets as D4RL v0's,
/// source included; a profile with a number keeps it, and `--set data.target_rows=d4rl` asks
/// for D4RL's size anywhere.
#[test]
fn the_paper_profile_takes_each_variants_size_from_d4rl_v0() {
    let rows = |env: &str, profile: &str, overrides: &[&str]| {
        let (c, _) = resolve(&ConfigRequest {
            dir: root().join("pipelines"),
            env: env.into(),
            profile: profile.into(),
            method: "romi".into(),
            seed: 0,
            overrides: overrides.iter().map(|s| s.to_string()).collect(),
            fidelity: None,
        })
        .unwrap();
        (c.data.target_rows, c.data.source_rows)
    };
    // D4RL v0's rows (behavior::D4RL_V0), written out here as the test's own numbers.
    for (env, n) in [
        ("hopper-medium", 1_000_000),
        ("hopper-medium-replay", 200_919),
        ("walker2d-medium-replay", 100_930),
        ("hopper-medium-expert", 1_200_919),
        ("walker2d-medium-expert", 1_999_663),
        ("walker2d-random", 999_987),
    ] {
        assert_eq!(rows(env, "paper", &[]), (n, n), "{env}");
    }
    assert_eq!(rows("walker2d-medium-replay", "local", &[]), (200_000, 200_000));
    assert_eq!(rows("walker2d-medium-replay", "local", &["data.target_rows=d4rl"]), (100_930, 200_000));
    let e = resolve(&ConfigRequest {
        dir: root().join("pipelines"),
        env: "hopper-medium".into(),
        profile: "local".into(),
        method: "romi".into(),
        seed: 0,
        overrides: vec!["data.target_rows=d4r1".into()],
        fidelity: None,
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("data.target_rows") && e.contains("d4r1") && e.contains("or \"d4rl\""), "{e}");
}
