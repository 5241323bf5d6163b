use cari::pipeline::config::PAPER_TEXT;
use cari::pipeline::record::last_mean;
use cari::report::*;

fn cell(method: &str, seed: u64, final_score: f64) -> Cell {
    Cell {
        variant: "hopper-medium".into(),
        method: method.into(),
        fidelity: PAPER_TEXT.into(),
        tag: None,
        learner: None,
        algo: "bcq".into(),
        seed,
        final_score,
        best_score: final_score,
        reported_score: None,
        last_score: -final_score,
        stages: vec![],
        curve: vec![],
        final_length: f64::NAN,
        stale: None,
        source: Source::Run,
        robustness: vec![],
        dataset: None,
    }
}

#[test]
fn each_preset_gets_its_own_rows_and_headline() {
    let cdg = |method: &str, seed: u64, final_score: f64, reported: Option<f64>| Cell {
        fidelity: "cdg".into(),
        reported_score: reported,
        ..cell(method, seed, final_score)
    };
    let cells = vec![
        cell("romi", 0, 10.0),
        cell("romi", 1, 20.0),
        cdg("romi", 0, 30.0, Some(50.0)),
        cdg("romi", 1, 40.0, Some(70.0)),
        cdg("cabi", 0, 25.0, None),
    ];
    assert_eq!(presets(&cells), ["cdg", "paper-text"], "the default preset first");
    let rows = table(&cells);
    let row = |f: &str, m: &str| rows.iter().find(|r| r.fidelity == f && r.method == m).unwrap();
    assert_eq!(rows.len(), 3);
    assert_eq!((row("paper-text", "romi").reported_mean, row("paper-text", "romi").final_mean), (15.0, 15.0));
    assert!(!row("paper-text", "romi").reported_best);
    assert_eq!((row("cdg", "romi").reported_mean, row("cdg", "romi").final_mean), (60.0, 35.0));
    assert!(row("cdg", "romi").reported_best && !row("cdg", "cabi").reported_best);
    assert_eq!(row("cdg", "cabi").reported_mean, 25.0, "CABI reports its final policy");
    let out = tempfile::tempdir().unwrap();
    write(&cells, "smoke", out.path()).unwrap();
    let md = std::fs::read_to_string(out.path().join("table1.md")).unwrap();
    let (cdg_part, text_part) = md.split_once("## Preset `paper-text`").unwrap();
    assert!(cdg_part.contains("## Preset `cdg`") && cdg_part.contains("### As the paper reports (headline)"));
    assert!(cdg_part.contains("romi: its best evaluation's checkpoint re-evaluated"), "{cdg_part}");
    assert!(cdg_part.contains("cabi: its final evaluation") && cdg_part.contains("| 60.0 ± 10.0 (47.1 ± 5.2)"));
    assert!(!text_part.contains("### As the paper reports") && text_part.contains("the final score is the headline"));
    let csv = std::fs::read_to_string(out.path().join("table1.csv")).unwrap();
    assert!(
        csv.lines().any(|l| l.starts_with("cdg,hopper-medium,romi,bcq,2,60.0000,10.0000,best-reevaluated,35.0000"))
    );
    assert!(csv.lines().any(|l| l.starts_with("paper-text,hopper-medium,romi,bcq,2,15.0000,5.0000,final,15.0000")));
    let cells_csv = std::fs::read_to_string(out.path().join("cells.csv")).unwrap();
    assert!(cells_csv.lines().any(|l| l.starts_with("cdg,hopper-medium,romi,bcq,,1,70.0000,40.0000")), "{cells_csv}");
    assert!(cells_csv.lines().any(|l| l.starts_with("paper-text,hopper-medium,romi,bcq,,0,,10.0000")), "{cells_csv}");
}

#[test]
fn seeds_pair_up_where_both_methods_ran() {
    let mut cells = vec![cell("cari", 0, 5.0), cell("cari", 1, 1.0), cell("cari", 2, 7.0)];
    cells.extend([cell("romi", 0, 4.0), cell("romi", 2, 9.0), cell("romi", 3, 1.0)]);
    let mut tagged = cell("romi", 1, 0.0);
    tagged.tag = Some("h1".into());
    cells.push(tagged);
    assert_eq!(paired_seeds(&cells, "hopper-medium", "cari", "romi", |c| c.final_score), [(5.0, 4.0), (7.0, 9.0)]);
    assert_eq!(paired_seeds(&cells, "hopper-medium", "cari", "romi", |c| c.last_score), [(-5.0, -4.0), (-7.0, -9.0)]);
    assert!(paired_seeds(&cells, "walker2d-medium", "cari", "romi", |c| c.final_score).is_empty());
}

/// The paper's chain per seed: one shared seed is shown when a method has seeds outside it
/// (its mean is over more seeds than the pair), and not when both ran that seed alone.
#[test]
fn one_paired_seed_is_shown_when_a_method_has_more() {
    let cells = vec![cell("romi", 0, 50.0), cell("romi", 1, 30.0), cell("romi", 2, 70.0), cell("cabi", 1, 35.0)];
    let out = tempfile::tempdir().unwrap();
    write(&cells, "smoke", out.path()).unwrap();
    let md = std::fs::read_to_string(out.path().join("table1.md")).unwrap();
    assert!(md.contains("romi ≥ cabi: yes (50.0 vs 35.0; in 0 of 1 seeds)"), "{md}");
    let alone = vec![cell("romi", 1, 30.0), cell("cabi", 1, 35.0)];
    write(&alone, "smoke", out.path()).unwrap();
    let md = std::fs::read_to_string(out.path().join("table1.md")).unwrap();
    assert!(md.contains("romi ≥ cabi: no (30.0 vs 35.0);"), "{md}");
}

#[test]
fn the_provenance_sentence_counts_every_source_it_has() {
    let with = |source| Cell { source, ..cell("cari", 0, 1.0) };
    assert_eq!(provenance_sentence(&[with(Source::Run), with(Source::Run)]), "");
    let mixed = [with(Source::Run), with(Source::Imported), with(Source::Run), with(Source::Imported)];
    let s = provenance_sentence(&mixed);
    assert!(s.starts_with("Of these 4 cells, 2 were read from their run dirs here"), "{s}");
    assert!(s.contains(" and 2 were imported without manifests") && !s.contains("records"), "{s}");
    let all = [with(Source::Record), with(Source::Run), with(Source::Imported)];
    let s = provenance_sentence(&all);
    assert!(s.contains("1 were read from their run dirs here (every stage's manifest), 1 come from"), "{s}");
    assert!(s.contains("checked against the inputs here) and 1 were imported"), "{s}");
}

#[test]
fn last_mean_averages_the_tail_of_a_curve() {
    assert!(last_mean(&[]).is_nan());
    assert_eq!(last_mean(&[(1, 4.0)]), 4.0);
    assert_eq!(last_mean(&[(1, 100.0), (2, 1.0), (3, 2.0), (4, 6.0)]), 3.0);
}

#[test]
fn kendall_tau_counts_agreeing_pairs() {
    assert_eq!(kendall_tau(&[3.0, 2.0, 1.0], &[30.0, 20.0, 10.0]), Some(1.0));
    assert_eq!(kendall_tau(&[1.0, 2.0, 3.0], &[30.0, 20.0, 10.0]), Some(-1.0));
    // One of three pairs swapped: (2 - 1) / 3.
    let t = kendall_tau(&[3.0, 1.0, 2.0], &[30.0, 20.0, 10.0]).unwrap();
    assert!((t - 1.0 / 3.0).abs() < 1e-12, "{t}");
    // A tie counts as neither.
    assert_eq!(kendall_tau(&[1.0, 1.0], &[2.0, 1.0]), Some(0.0));
    assert_eq!(kendall_tau(&[1.0], &[1.0]), None);
}

/// The held-out table marks exactly the training dynamics (x1 is trained, x1.25 is not
/// just because `x1` prefixes it) and averages the unmarked points.
#[test]
fn several_sources_table_marks_the_training_dynamics() {
    let tag = "src-torso_mass_x1.5-torso_mass_x3";
    assert!(trained_on(tag, "original") && trained_on(tag, "torso_mass_x1.5") && trained_on(tag, "torso_mass_x3"));
    assert!(
        !trained_on(tag, "torso_mass_x1") && !trained_on(tag, "torso_mass_x2") && !trained_on(tag, "torso_mass_x0.75")
    );
    let row = |body: &str, factor: f64, dynamics: &str, s: f64| cari::data::parquet::RobustnessRow {
        body: body.into(),
        factor,
        dynamics: dynamics.into(),
        normalized_score: s,
    };
    let mut c = cell("romi", 0, 1.0);
    c.tag = Some(tag.into());
    c.robustness = vec![
        row("original", 1.0, "original", 50.0),
        row("torso", 1.5, "torso_mass_x1.5", 40.0),
        row("torso", 2.0, "torso_mass_x2", 30.0),
        row("torso", 3.0, "torso_mass_x3", 20.0),
    ];
    let mut md = String::new();
    several_sources_section(&mut md, std::slice::from_ref(&c));
    assert!(
        md.contains(
            "| torso_mass_x1.5-torso_mass_x3 | hopper-medium | romi | 1 | 32.5 | 30.0 | 50.0* | 40.0* | 30.0 | 20.0* |"
        ),
        "{md}"
    );
    // Two seeds: the summaries as mean ± std over seeds, the points as the mean.
    let mut c1 = c.clone();
    c1.seed = 1;
    c1.robustness.iter_mut().for_each(|r| r.normalized_score += 10.0);
    let mut md = String::new();
    several_sources_section(&mut md, &[c.clone(), c1]);
    assert!(md.contains("| romi | 2 | 37.5 ± 5.0 | 35.0 ± 5.0 | 55.0* | 45.0* | 35.0 | 25.0* |"), "{md}");
    // Trapezoids over x1..x3: (0.5·45 + 0.5·35 + 1·25) / 2 = 32.5, not the points' mean 35.
    assert_eq!(area_per_width(&[(3.0, 20.0), (1.0, 50.0), (1.5, 40.0), (2.0, 30.0)]), Some(32.5));
    assert_eq!(area_per_width(&[(1.0, 7.0)]), Some(7.0));
    assert_eq!(area_per_width(&[]), None);
    let mut md = String::new();
    several_sources_section(&mut md, &[cell("romi", 0, 1.0)]);
    assert!(md.is_empty(), "no multi-source cell, no section");
    // Each source set gets its own plot beside the one-source cells'.
    let dir = tempfile::tempdir().unwrap();
    let mut one = cell("romi", 0, 1.0);
    one.robustness = vec![row("original", 1.0, "original", 60.0), row("torso", 2.0, "torso_mass_x2", 10.0)];
    plot::robustness(&[c, one], &["hopper-medium".into()], &["romi"], dir.path(), "").unwrap();
    let png = |stem: &str| std::fs::read(dir.path().join("robustness").join(format!("{stem}.png")));
    if plot::font_ready() {
        assert!(png("hopper-medium-torso@src-torso_mass_x1.5-torso_mass_x3").unwrap().starts_with(b"\x89PNG"));
        assert!(png("hopper-medium-torso").unwrap().starts_with(b"\x89PNG"));
    } else {
        eprintln!("no TrueType font here: plots not checked");
    }
}

/// The generated target datasets go beside D4RL v0's: per seed in `datasets.csv` (a seed's
/// dataset once, whichever cells trained on it), per variant in `table1.md`, and no section
/// without them.
#[test]
fn the_datasets_are_reported_beside_d4rl_v0() {
    let ds = |ret: f64| DatasetStat {
        rows: 200_000,
        episodes: 560,
        return_mean: ret,
        behavior_used: "sac medium @ step 122000".into(),
    };
    let with = |method: &str, seed: u64, ret: f64| Cell { dataset: Some(ds(ret)), ..cell(method, seed, 10.0) };
    let cells = vec![with("romi", 0, 1000.0), with("cari", 0, 1000.0), with("romi", 1, 1100.0)];
    let out = tempfile::tempdir().unwrap();
    write(&cells, "smoke", out.path()).unwrap();
    let csv = std::fs::read_to_string(out.path().join("datasets.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "header + seeds 0 and 1: {csv}");
    assert!(csv.contains("hopper-medium,1,200000,560,1100.000,sac medium @ step 122000,1000000,1021.749"), "{csv}");
    let md = std::fs::read_to_string(out.path().join("table1.md")).unwrap();
    // (1000 + 1100) / 2 = 1050 against 1021.749: +2.8 %.
    assert!(md.contains("| hopper-medium | 2 | 200000 | 560 | 1050.0 | 1000000, 1021.7 | +2.8 % |"), "{md}");
    let none = tempfile::tempdir().unwrap();
    write(&[cell("romi", 0, 10.0)], "smoke", none.path()).unwrap();
    assert!(!none.path().join("datasets.csv").exists());
    assert!(!std::fs::read_to_string(none.path().join("table1.md")).unwrap().contains("D4RL v0's"));
}

#[test]
fn a_curve_reaches_a_level_at_its_first_evaluation_at_or_above_it() {
    let curve = [(2000, 10.0), (4000, 23.5), (6000, 20.0), (8000, 30.0)];
    assert_eq!(first_reaching(&curve, 23.5), Some(4000), "reaching counts, not only crossing");
    assert_eq!(first_reaching(&curve, 25.0), Some(8000), "the dip after 4000 does not undo it");
    assert_eq!(first_reaching(&curve, 5.0), Some(2000));
    assert_eq!(first_reaching(&curve, 30.1), None);
    assert_eq!(first_reaching(&[], 1.0), None);
}
