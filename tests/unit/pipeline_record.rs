use cari::pipeline::Manifest;
use cari::pipeline::config::learner_of_train_dir;
use cari::pipeline::record::*;
use std::path::{Path, PathBuf};

#[test]
fn another_learners_record_lives_below_its_methods() {
    let r = Path::new("results");
    assert_eq!(
        record_dir(r, "local", "hopper-medium", 1, "romi+cdg", "train"),
        r.join("local/hopper-medium/seed1/romi+cdg")
    );
    assert_eq!(
        record_dir(r, "local", "hopper-medium", 1, "romi+cdg", "train-td3bc"),
        r.join("local/hopper-medium/seed1/romi+cdg/train-td3bc")
    );
    assert_eq!(learner_of_train_dir("train-iql"), Some("iql"));
    assert_eq!(learner_of_train_dir("train"), None);
}

/// Recording the method's own cell after another learner's keeps the latter's record (it
/// lives in a subdir), replaces the files it writes and drops the ones it no longer has.
#[test]
fn rewriting_a_record_keeps_the_other_learners_records_below_it() {
    let t = tempfile::tempdir().unwrap();
    let (own, td3bc) = (t.path().join("romi+cdg"), t.path().join("romi+cdg/train-td3bc"));
    write_dir(&td3bc, &[(RECORD, b"td3bc"), (CURVE, b"c")]).unwrap();
    write_dir(&own, &[(RECORD, b"old"), (CURVE, b"c"), (ROBUSTNESS, b"r")]).unwrap();
    write_dir(&own, &[(RECORD, b"new"), (CURVE, b"c2")]).unwrap();
    let read = |p: &Path| std::fs::read_to_string(p).unwrap();
    assert_eq!((read(&own.join(RECORD)), read(&own.join(CURVE))), ("new".into(), "c2".into()));
    assert!(!own.join(ROBUSTNESS).exists(), "a table the record no longer has goes");
    assert_eq!(read(&td3bc.join(RECORD)), "td3bc", "the other learner's record stays");
    let left: Vec<_> = std::fs::read_dir(&own).unwrap().flatten().map(|e| e.file_name()).collect();
    assert_eq!(left.len(), 3, "record, curve and the subdir, no temp files: {left:?}");
}
use cari::pipeline::{MANIFEST_VERSION, OutputRecord};
use serde_json::json;

fn manifest(stage: &str, output_hash: &str, files: &[(&str, &str)]) -> Manifest {
    Manifest {
        manifest_version: MANIFEST_VERSION,
        stage: stage.into(),
        key: format!("key-{stage}"),
        code_version: "test".into(),
        git_commit: "test".into(),
        seed: 0,
        inputs: vec![],
        config: json!({}),
        outputs: files
            .iter()
            .map(|(p, h)| OutputRecord { path: p.to_string(), bytes: 1, blake3: h.to_string(), mtime_ns: None })
            .collect(),
        output_hash: output_hash.into(),
        metrics: json!({}),
        wall_s: 1.0,
        cpu_s: 1.0,
        peak_rss_mib: 1.0,
        cpu: None,
    }
}

#[test]
fn a_method_dir_names_method_preset_and_tag() {
    let p = MethodDir::parse;
    assert_eq!(p("cari"), MethodDir { method: "cari", fidelity: "paper-text", tag: None });
    assert_eq!(p("cari+cdg"), MethodDir { method: "cari", fidelity: "cdg", tag: None });
    assert_eq!(p("romi@h3"), MethodDir { method: "romi", fidelity: "paper-text", tag: Some("h3") });
    assert_eq!(p("romi+cdg@h3"), MethodDir { method: "romi", fidelity: "cdg", tag: Some("h3") });
}

#[test]
fn chain_hashes_come_from_the_recorded_stage_that_made_the_path() {
    let seed_dir = PathBuf::from("data/runs/hopper-medium/local/seed0");
    let rec = Record {
        record_version: RECORD_VERSION,
        profile: "local".into(),
        variant: "hopper-medium".into(),
        method_dir: "cari@h3".into(),
        learner: None,
        seed: 0,
        seed_dir: seed_dir.clone(),
        final_score: 1.0,
        last_score: 1.0,
        best_score: 1.0,
        reported_score: None,
        final_length: None,
        wall_s: 2.0,
        cpu_s: 2.0,
        recorded_by: "test".into(),
        chain: vec![
            ChainStage { dir: "mix".into(), manifest: manifest("mix", "mixhash", &[("data.parquet", "filehash")]) },
            ChainStage { dir: "fit-model-reverse-context".into(), manifest: manifest("fit-model", "ctxhash", &[]) },
        ],
        imported: None,
    };
    assert_eq!((rec.method(), rec.tag()), ("cari", Some("h3")));
    let chain = rec.chain_under(&seed_dir);
    let h = |p: &str| made_by_chain(&chain, &seed_dir.join(p));
    assert_eq!(h("mix").as_deref(), Some("mixhash"), "a stage dir: its output hash");
    assert_eq!(h("mix/data.parquet").as_deref(), Some("filehash"), "a file in it: the file's hash");
    assert_eq!(h("mix/other.parquet"), None, "not one of its outputs");
    assert_eq!(h("fit-model-reverse"), None, "a name prefix is not a path prefix");
    assert_eq!(h("fit-model-reverse-context").as_deref(), Some("ctxhash"));
    assert_eq!(made_by_chain(&chain, Path::new("data/behavior/hopper-original")), None, "outside the cell");
    // A rerun that records the same cell from another commit keeps the committed file.
    let later = Record { recorded_by: "another commit".into(), ..rec.clone() };
    assert!(same_but_recorder(&rec, &later));
    assert!(!same_but_recorder(&rec, &Record { final_score: 2.0, ..later }));
    // What the file holds reads back as it was written.
    let back: Record = serde_json::from_str(&serde_json::to_string(&rec).unwrap()).unwrap();
    assert_eq!(back.chain.len(), 2);
    assert_eq!(back.chain[0].manifest.outputs, rec.chain[0].manifest.outputs);
}
