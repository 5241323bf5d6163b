use cari::pipeline::graph::{self, Task};
use cari::pipeline::study::*;
use std::collections::HashMap;

fn m(cpu_s: f64, epochs: Option<f64>) -> Measured {
    Measured { cpu_s, epochs, step_share: None, refit: false, here: false }
}

/// As many groups as jobs: each job keeps to a group of its own, in method order (today's
/// schedule). One group and two jobs: the second job joins it instead of idling.
#[test]
fn jobs_take_a_free_group_first_then_join_a_busy_one() {
    let mut c = Claims::new(2, 3);
    assert_eq!((c.claim(), c.claim()), (Some((0, 0)), Some((1, 0))));
    c.release(0);
    assert_eq!(c.claim(), Some((0, 1)), "back to its own group, in order");
    // Both groups busy: a third job joins the first with cells left.
    assert_eq!(c.claim(), Some((0, 2)));
    assert_eq!(c.claim(), Some((1, 1)));
    c.release(1);
    assert_eq!(c.claim(), Some((1, 2)));
    assert_eq!(c.claim(), None, "every cell claimed");

    let mut one = Claims::new(1, 4);
    assert_eq!((one.claim(), one.claim()), (Some((0, 0)), Some((0, 1))), "one seed, two jobs: two cells at once");
    one.release(0);
    one.release(0);
    assert_eq!((one.claim(), one.claim(), one.claim()), (Some((0, 2)), Some((0, 3)), None));
    assert_eq!(Claims::new(0, 3).claim(), None);
    assert_eq!(Claims::new(2, 0).claim(), None);
    assert_eq!((log_name("train"), log_name("train-td3bc")), ("pipeline.log".into(), "pipeline-td3bc.log".into()));
}

#[test]
fn estimates_prefer_the_same_robot_then_any_robot_then_any_method() {
    let mut c: HashMap<(String, String), Vec<Measured>> = HashMap::new();
    let k = |r: &str, s: &str| (r.to_string(), s.to_string());
    c.insert(k("hopper", "fit-model-reverse-plain"), vec![m(100.0, Some(40.0)), m(300.0, Some(60.0)), m(200.0, None)]);
    c.insert(k("walker2d", "fit-model-reverse-plain"), vec![m(900.0, Some(100.0))]);
    c.insert(k("walker2d", "romi/train"), vec![m(50.0, None)]);
    let cpu = |m: &Measured| Some(m.cpu_s);
    assert_eq!(estimate(&c, "hopper", "fit-model-reverse-plain", cpu), Some(200.0));
    // Only the runs that have the field count: the median of 40 and 60 epochs is the upper one.
    assert_eq!(estimate(&c, "hopper", "fit-model-reverse-plain", |m| m.epochs), Some(60.0));
    assert_eq!(estimate(&c, "walker2d", "fit-model-reverse-plain", |m| m.epochs), Some(100.0));
    assert_eq!(estimate(&c, "hopper", "romi/train", cpu), Some(50.0), "another robot's");
    assert_eq!(estimate(&c, "hopper", "fomi/train", cpu), Some(50.0), "another method's train");
    assert_eq!(estimate(&c, "hopper", "mix", cpu), None, "never measured");
    assert_eq!(estimate(&c, "hopper", "fit-model-reverse-plain-first", cpu), Some(200.0), "the same rows");
    assert_eq!(estimate(&c, "hopper", "mix-first", cpu), None);
}

/// The same stage runs 1.4x longer on one EPYC kind than on the other: a median over this
/// machine kind's runs alone, when it has any at that step of the fallback.
#[test]
fn estimates_prefer_runs_on_this_machine_kind() {
    let mut c: HashMap<(String, String), Vec<Measured>> = HashMap::new();
    let k = |r: &str, s: &str| (r.to_string(), s.to_string());
    let here = |cpu_s: f64| Measured { here: true, ..m(cpu_s, None) };
    c.insert(k("hopper", "mix"), vec![m(10.0, None), m(11.0, None), here(30.0)]);
    c.insert(k("hopper", "cari/train"), vec![m(100.0, None), m(120.0, None)]);
    c.insert(k("walker2d", "cari/train"), vec![here(500.0)]);
    c.insert(k("walker2d", "romi/train"), vec![m(70.0, None), here(90.0), here(80.0)]);
    let cpu = |m: &Measured| Some(m.cpu_s);
    let at = |robot: &str, rel: &str| estimate_where(&c, robot, rel, &cpu);
    assert_eq!(at("hopper", "mix"), Some(Estimate { value: 30.0, here: true }), "two runs elsewhere, one here");
    // This robot's runs elsewhere come before another robot's here: a walker's train is no hopper's.
    assert_eq!(at("hopper", "cari/train"), Some(Estimate { value: 120.0, here: false }));
    assert_eq!(at("walker2d", "cari/train"), Some(Estimate { value: 500.0, here: true }));
    assert_eq!(at("walker2d", "fomi/train"), Some(Estimate { value: 90.0, here: true }), "any method's, here");
    assert_eq!(at("walker2d", "romi/train"), Some(Estimate { value: 90.0, here: true }));
    assert_eq!(estimate(&c, "hopper", "mix", cpu), Some(30.0));
}

/// `--scale-from`: a stage measured at `local` costed at `long` by its work (DESIGN.md's
/// profiles: 20k → 200k BCQ steps, 10 x 20 → 20 x 50 evaluation episodes, 200k → 800k
/// imagined rows, 20k → 100k CVAE steps, the same 200k-row datasets, epoch cap 100 → 1000).
#[test]
fn a_stage_measured_at_one_profile_is_scaled_to_another_by_its_work() {
    let cfg = |profile: &str| {
        let plan = StudyPlan {
            variants: vec![],
            methods: vec![],
            seeds: vec![],
            profile: profile.into(),
            config_dir: "pipelines".into(),
            overrides: vec![],
            jobs: 1,
            threads: 1,
            results: None,
            fidelity: None,
            learners: vec![],
            horizons: vec![],
            scale_from: None,
        };
        let c = plan
            .cell_config("walker2d-medium-replay", &GroupCell { method: "romi", learner: None, horizon: None }, 0)
            .unwrap();
        let dir = graph::cell_dir(&c);
        let tasks: HashMap<String, Task> = graph::plan(&c)
            .unwrap()
            .into_iter()
            .map(|p| (p.stage.dir.strip_prefix(&dir).unwrap().to_string_lossy().into_owned(), p.task))
            .collect();
        (c, tasks)
    };
    let ((local, lt), (long, gt), (paper, pt)) = (cfg("local"), cfg("long"), cfg("paper"));
    let at = |rel: &str, m: Measured| scale_measured(&gt[rel], &long, &lt[rel], &local, &m);
    let m = |cpu_s: f64, epochs: Option<f64>, step_share: Option<f64>| Measured { step_share, ..m(cpu_s, epochs) };
    // Steps x10 for three quarters of the time, evaluation episodes x5 for the rest.
    assert_eq!(at("romi/train", m(100.0, None, Some(0.75))), Some((875.0, false)));
    assert_eq!(at("romi/train", m(100.0, None, None)), Some((1000.0, false)), "no split: all steps");
    // The same rows; a fit that stopped early keeps its epochs, one at local's cap is a floor.
    assert_eq!(at("fit-model-reverse-plain", m(100.0, Some(17.0), None)), Some((100.0, false)));
    assert_eq!(at("fit-model-reverse-plain", m(100.0, Some(100.0), None)), Some((100.0, true)));
    assert_eq!(at("romi/imagine", m(10.0, None, None)), Some((40.0, false)));
    assert_eq!(at("fit-rollout-policy-reverse", m(10.0, None, None)), Some((50.0, false)));
    assert_eq!(at("generate-target", m(10.0, None, None)), Some((10.0, false)));
    // Different kinds do not scale into each other.
    assert_eq!(scale_measured(&gt["romi/train"], &long, &lt["mix"], &local, &m(1.0, None, None)), None);
    // local -> paper: D4RL v0's 100 930 rows of walker2d-medium-replay (0.505x local's 200k);
    // 1M steps (x50) and 200 x 100 episodes (x100).
    let to_paper = |rel: &str, m: Measured| scale_measured(&pt[rel], &paper, &lt[rel], &local, &m);
    let close = |got: Option<(f64, bool)>, want: f64| got.is_some_and(|(v, f)| (v - want).abs() < 1e-9 && !f);
    assert!(close(to_paper("generate-target", m(10.0, None, None)), 10.0 * 100_930.0 / 200_000.0));
    assert!(close(to_paper("fit-model-reverse-plain", m(10.0, Some(40.0), None)), 10.0 * 100_930.0 / 200_000.0));
    assert_eq!(to_paper("romi/train", m(10.0, None, Some(0.5))), Some((750.0, false)));
}

#[test]
fn the_plan_costs_never_measured_stages_from_recorded_cells_apart() {
    let plan = StudyPlan {
        variants: vec!["hopper-medium".into()],
        methods: vec!["cabi".into(), "bcq".into()],
        seeds: vec![1],
        profile: "local".into(),
        config_dir: "pipelines".into(),
        overrides: vec![],
        jobs: 2,
        threads: 1,
        results: None,
        fidelity: None,
        learners: vec![],
        horizons: vec![],
        scale_from: None,
    };
    let stage = |rel: &str, est: Option<f64>| PendingStage {
        rel: rel.into(),
        why: "no output yet".into(),
        est_cpu_s: est,
        scaled: None,
        elsewhere: false,
    };
    let cells = vec![
        CellPlan {
            cell: "hopper-medium/cabi/seed1".into(),
            pending: vec![stage("fit-model-forward-plain-w400", None), stage("cabi/train", Some(1800.0))],
            recorded: None,
            unmeasured_cpu_s: Some(5400.0),
        },
        CellPlan {
            cell: "hopper-medium/bcq/seed1".into(),
            pending: vec![stage("bcq/train", Some(1800.0))],
            recorded: None,
            unmeasured_cpu_s: None,
        },
    ];
    let mut cheaper = cells.clone();
    cheaper[0].unmeasured_cpu_s = Some(0.0);
    let text = plan_text(&cheaper, &plan);
    assert!(
        text.contains("~30 core-min (+ ? for 1 never-measured stage: the recorded cells took no more whole)"),
        "{text}"
    );
    // A "?" cell is not costed: no "costed from recorded cells" total counts it.
    assert!(!text.contains("costed from recorded cells"), "{text}");
    let mut mixed = cells.clone();
    mixed.push(CellPlan { cell: "hopper-medium/cabi/seed2".into(), ..cheaper[0].clone() });
    let text = plan_text(&mixed, &plan);
    assert!(
        text.contains("with the never-measured stages of 1 cell costed from recorded cells: ~3.0 core-h"),
        "{text}"
    );
    let text = plan_text(&cells, &plan);
    assert!(text.contains("~30 core-min (+ ~1.5 core-h for 1 never-measured stage, from recorded cells)"), "{text}");
    assert!(text.contains("left: 2 cells, 3 stage runs, ~60 core-min") && text.contains("1 never measured"), "{text}");
    assert!(text.contains("costed from recorded cells: ~2.5 core-h (~1.2 h wall at 2 cells at once)"), "{text}");
    assert!(!text.contains("other machines"), "every cost measured here: {text}");
    let mut away = cells.clone();
    away[1].pending[0].elsewhere = true;
    let text = plan_text(&away, &plan);
    assert!(text.contains("1 of the 2 costed stage runs from other machines' runs only (this one: "), "{text}");
}

/// walker2d-medium-replay's `long` BCQ train, resumed at step 180 000: 200 000 steps at 25.95
/// steps/s over every attempt (7 707 s), 8 491 s of wall time in all, 547 s in its last attempt.
#[test]
fn a_resumed_train_stage_shares_its_time_over_every_attempt() {
    let share = step_share(200_000.0, 25.95, 547.0, 8491.0).unwrap();
    assert!((share - 0.9077).abs() < 1e-3, "{share}");
    // Not resumed: the two wall times differ by the stage's setup only.
    assert_eq!(step_share(1000.0, 10.0, 200.0, 190.0), Some(0.5));
    assert_eq!(step_share(1000.0, 0.0, 200.0, 200.0), None);
}
