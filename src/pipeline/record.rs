//! Results that outlive the run directory. A finished study cell's models and imagined data are
//! gigabytes and live under the git-ignored `data/runs/`; what the report needs of it is a few
//! kilobytes: its scores, its learning curve, and the manifests of the train stage and every
//! stage upstream of it (keys, input and output hashes, times). `cari study` writes those to
//! `results/<profile>/<variant>/seed<k>/<method>/` (`record.json` + `curve.csv`), a directory
//! meant to be committed, so a fresh clone reports, costs and skips the cells a multi-session
//! study has already run (the `local` grid is ≈ 35 core-hours).
//!
//! A record is *current* for a cell when every stage of its chain has the key the cell's stages
//! would have now: the same code versions, config, seed, and inputs, where an input made by a
//! stage of the chain is taken at its recorded output hash and any other input (behaviour
//! checkpoints, HDF5 files) is hashed as it is now. Stages are deterministic, so a current
//! record holds exactly what rerunning the cell would produce.

use super::config::{PipelineConfig, learner_of_train_dir, robustness_dir_of, train_dir_of};
use super::graph::{self, Task};
use super::{GIT_COMMIT, InputRecord, MANIFEST, Manifest, hash_input, read_manifest};
use crate::error::{Error, IoContext, Result};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// File name of a record.
pub const RECORD: &str = "record.json";
/// Layout version of `record.json`.
pub const RECORD_VERSION: u32 = 1;
/// The learning curve beside it (the train stage's `curve.csv`, byte for byte).
pub const CURVE: &str = "curve.csv";
/// The cell's robustness table beside it, when the cell has a current one.
pub const ROBUSTNESS: &str = "robustness.parquet";

/// The robustness table of the cell whose train stage is `train_dir` with manifest `train`
/// (`…/romi/train` → `…/romi/robustness/robustness.parquet`, `train-td3bc` →
/// `robustness-td3bc`), if its stage is done and read the agent this train stage wrote (so a
/// retrained agent's old table is not taken for the new one's).
pub fn current_robustness(train_dir: &Path, train: &Manifest) -> Option<PathBuf> {
    let dir = train_dir.parent()?.join(robustness_dir_of(train_dir.file_name()?.to_str()?));
    let m = read_manifest(&dir.join(MANIFEST)).ok()?;
    let agent = train.outputs.iter().find(|o| o.path == crate::agents::AGENT_FILE)?;
    let read = m.inputs.iter().find(|i| i.label == "agent")?;
    (read.hash == agent.blake3).then(|| dir.join(super::task::ROBUSTNESS_FILE))
}

/// One stage of a recorded chain.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChainStage {
    /// Stage dir relative to the seed dir: `mix`, `cari/train`.
    pub dir: String,
    /// Its manifest as it was when the cell finished.
    pub manifest: Manifest,
}

/// What a finished cell leaves in `results/`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Record {
    /// Layout version.
    pub record_version: u32,
    /// Profile (`local`).
    pub profile: String,
    /// `<env>-<level>`.
    pub variant: String,
    /// The method's dir in the cell: `cari`, `cari+cdg` under a fidelity preset, `cari@h3`
    /// for a tagged run (see [`MethodDir`]).
    pub method_dir: String,
    /// The learner, where the cell trained another than its method's own (`train.learner`,
    /// `cari study --learners`): its train stage is `<method_dir>/train-<learner>` and the
    /// record lives there too. Absent for the method's own learner.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learner: Option<String>,
    /// Seed.
    pub seed: u64,
    /// The cell's seed dir when it ran (`data/runs/hopper-medium/local/seed0`): the chain's
    /// manifests name their inputs by paths under it.
    pub seed_dir: PathBuf,
    /// Final normalized score (the train manifest's `final_normalized_score`).
    pub final_score: f64,
    /// Mean normalized score of the last [`LAST_EVALS`] evaluations.
    pub last_score: f64,
    /// Best normalized score over the evaluations.
    pub best_score: f64,
    /// The best evaluation's checkpoint re-evaluated with fresh episodes, for a cell whose
    /// config reports that way (`train.report = "best-reevaluated"`: CDG's ROMI, CARI, FOMI).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reported_score: Option<f64>,
    /// Mean episode length at the last evaluation, when the curve has it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_length: Option<f64>,
    /// Wall seconds of the chain's stages.
    pub wall_s: f64,
    /// CPU seconds of the chain's stages.
    pub cpu_s: f64,
    /// Git commit of the binary that wrote the record.
    pub recorded_by: String,
    /// The train stage first, then every stage upstream of it. Empty only for an imported
    /// record.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub chain: Vec<ChainStage>,
    /// Where an imported record's numbers come from, for results whose run directory was lost
    /// before records existed: such a record has no chain, so nothing can check it, and it says
    /// so wherever it is used.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imported: Option<String>,
}

/// The parts of a method's stage dir name, `<method>[+<fidelity>][@<tag>]`
/// ([`PipelineConfig::method_dir`] writes it).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MethodDir<'a> {
    /// `cari`.
    pub method: &'a str,
    /// The fidelity preset: `paper-text` where the name has none.
    pub fidelity: &'a str,
    /// The run tag (`cari@h3` → `h3`).
    pub tag: Option<&'a str>,
}

impl<'a> MethodDir<'a> {
    /// Splits a method dir name.
    pub fn parse(name: &'a str) -> MethodDir<'a> {
        let (head, tag) = match name.split_once('@') {
            Some((h, t)) => (h, Some(t)),
            None => (name, None),
        };
        let (method, fidelity) = head.split_once('+').unwrap_or((head, super::config::PAPER_TEXT));
        MethodDir { method, fidelity, tag }
    }
}

impl Record {
    /// The train stage dir name of the cell: `train`, or `train-<learner>`.
    pub fn train_dir(&self) -> String {
        train_dir_of(self.learner.as_deref())
    }
    /// The learner that trained the cell (its train manifest's `algo`), where the chain has it.
    pub fn algo(&self) -> Option<&str> {
        self.chain.first()?.manifest.config.get("algo")?.as_str()
    }
    /// The method, without its preset or run tag.
    pub fn method(&self) -> &str {
        MethodDir::parse(&self.method_dir).method
    }
    /// The fidelity preset the cell ran under.
    pub fn fidelity(&self) -> &str {
        MethodDir::parse(&self.method_dir).fidelity
    }
    /// The run tag (`cari@h3` → `h3`), if any.
    pub fn tag(&self) -> Option<&str> {
        MethodDir::parse(&self.method_dir).tag
    }
}

/// Evaluations the `last_score` of a cell averages (the last three of ten at `local`).
pub const LAST_EVALS: usize = 3;

/// Mean of the last `LAST_EVALS` values of a curve (NaN if it is empty).
#[doc(hidden)]
pub fn last_mean(curve: &[(u64, f64)]) -> f64 {
    let tail = &curve[curve.len().saturating_sub(LAST_EVALS)..];
    if tail.is_empty() { f64::NAN } else { tail.iter().map(|x| x.1).sum::<f64>() / tail.len() as f64 }
}

/// What a finished cell scored, read off its train manifest and the text of its `curve.csv`:
/// the one reading that the report and the `results/` records share (here, with the record it
/// belongs to, so the pipeline never imports the report above it).
pub(crate) struct Scores {
    /// The manifest's `final_normalized_score`.
    pub final_score: f64,
    /// The manifest's `best_normalized_score`.
    pub best_score: f64,
    /// The manifest's `reported_normalized_score`, where the cell re-evaluated its best
    /// checkpoint.
    pub reported_score: Option<f64>,
    /// Mean of the last [`LAST_EVALS`] evaluations.
    pub last_score: f64,
    /// NaN when the curve has no `length_mean`.
    pub final_length: f64,
    /// (step, normalized score).
    pub curve: Vec<(u64, f64)>,
}

/// [`Scores`] of a train manifest and its curve (NaN where a number is missing).
pub(crate) fn scores(train: &Manifest, curve_text: &str) -> Scores {
    let num = |k: &str| train.metrics.get(k).and_then(|v| v.as_f64()).unwrap_or(f64::NAN);
    let curve = curve_column(curve_text, "normalized_score");
    Scores {
        final_score: num("final_normalized_score"),
        best_score: num("best_normalized_score"),
        reported_score: train.metrics.get("reported_normalized_score").and_then(|v| v.as_f64()),
        last_score: last_mean(&curve),
        final_length: curve_column(curve_text, "length_mean").last().map_or(f64::NAN, |x| x.1),
        curve,
    }
}

/// (step, value of `column`) for every row of a `curve.csv`'s text; empty if the column is absent.
pub(crate) fn curve_column(text: &str, column: &str) -> Vec<(u64, f64)> {
    let mut lines = text.lines();
    let Some(head) = lines.next() else { return vec![] };
    let Some(col) = head.split(',').position(|c| c == column) else { return vec![] };
    lines
        .filter_map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            Some((v.first()?.parse().ok()?, v.get(col)?.parse().ok()?))
        })
        .collect()
}

/// Where the record of a cell lives: `<results>/<profile>/<variant>/seed<k>/<method_dir>`, and
/// below it `train-<learner>` for a cell of another learner than the method's own (`train_dir`
/// is the cell's train stage dir name, [`PipelineConfig::train_dir_name`]).
pub fn record_dir(
    results: &Path,
    profile: &str,
    variant: &str,
    seed: u64,
    method_dir: &str,
    train_dir: &str,
) -> PathBuf {
    let d = results.join(profile).join(variant).join(format!("seed{seed}")).join(method_dir);
    if train_dir == "train" { d } else { d.join(train_dir) }
}

/// The stage dir a path belongs to: the path itself or its parent, whichever has a manifest.
pub(crate) fn stage_dir_of(p: &Path) -> Option<PathBuf> {
    if p.join(MANIFEST).is_file() {
        return Some(p.to_path_buf());
    }
    let parent = p.parent()?;
    parent.join(MANIFEST).is_file().then(|| parent.to_path_buf())
}

/// The train stage and every stage upstream of it (following manifest inputs), train first.
pub fn chain(train_dir: &Path) -> Result<Vec<(PathBuf, Manifest)>> {
    let mut seen = BTreeSet::new();
    let mut todo = vec![train_dir.to_path_buf()];
    let mut out = Vec::new();
    while let Some(d) = todo.pop() {
        if !seen.insert(d.clone()) {
            continue;
        }
        let m = read_manifest(&d.join(MANIFEST))?;
        for i in &m.inputs {
            if let Some(s) = stage_dir_of(&i.path) {
                todo.push(s);
            }
        }
        out.push((d, m));
    }
    Ok(out)
}

/// Writes the record of the finished cell whose train stage is `<seed_dir>/<method_dir>/<train_dir>`
/// (atomically: a temp dir renamed over the old record) and returns its dir.
pub fn write(
    results: &Path,
    profile: &str,
    variant: &str,
    seed: u64,
    seed_dir: &Path,
    method_dir: &str,
    train_dir: &str,
) -> Result<PathBuf> {
    let train = seed_dir.join(method_dir).join(train_dir);
    let stages = chain(&train)?;
    let curve_path = train.join(CURVE);
    let curve = std::fs::read_to_string(&curve_path).at(&curve_path)?;
    let sc = scores(&stages[0].1, &curve);
    let rec = Record {
        record_version: RECORD_VERSION,
        profile: profile.into(),
        variant: variant.into(),
        method_dir: method_dir.into(),
        learner: learner_of_train_dir(train_dir).map(str::to_string),
        seed,
        seed_dir: seed_dir.to_path_buf(),
        final_score: sc.final_score,
        last_score: sc.last_score,
        best_score: sc.best_score,
        reported_score: sc.reported_score,
        final_length: sc.final_length.is_finite().then_some(sc.final_length),
        wall_s: stages.iter().map(|(_, m)| m.wall_s).sum(),
        cpu_s: stages.iter().map(|(_, m)| m.cpu_s).sum(),
        recorded_by: GIT_COMMIT.into(),
        chain: stages
            .iter()
            .map(|(d, m)| {
                let mut manifest = m.clone();
                // Modification times belong to one machine's run dir, not to a committed record.
                for o in &mut manifest.outputs {
                    o.mtime_ns = None;
                }
                ChainStage { dir: d.strip_prefix(seed_dir).unwrap_or(d).to_string_lossy().into_owned(), manifest }
            })
            .collect(),
        imported: None,
    };
    let reported = rec.reported_score.unwrap_or(0.0);
    for (what, v) in
        [("final", rec.final_score), ("last", rec.last_score), ("best", rec.best_score), ("reported", reported)]
    {
        if !v.is_finite() {
            return Err(Error::Invalid(format!("{}: no finite {what} score to record ({v})", train.display())));
        }
    }
    let dir = record_dir(results, profile, variant, seed, method_dir, train_dir);
    let robustness = match current_robustness(&train, &stages[0].1) {
        Some(p) => Some(std::fs::read(&p).at(&p)?),
        None => None,
    };
    // A rerun of a finished cell (a study run again) records what is there already: keep the
    // file as it is rather than churn a committed record over `recorded_by` alone.
    if let Ok(old) = read(&dir)
        && same_but_recorder(&old, &rec)
        && std::fs::read_to_string(dir.join(CURVE)).is_ok_and(|c| c == curve)
        && std::fs::read(dir.join(ROBUSTNESS)).ok() == robustness
    {
        return Ok(dir);
    }
    let json = serde_json::to_string_pretty(&rec).map_err(|e| Error::Invalid(e.to_string()))?;
    let mut files: Vec<(&str, &[u8])> = vec![(RECORD, json.as_bytes()), (CURVE, curve.as_bytes())];
    if let Some(b) = &robustness {
        files.push((ROBUSTNESS, b));
    }
    write_dir(&dir, &files)?;
    Ok(dir)
}

/// Whether two records say the same but for the commit that wrote them.
#[doc(hidden)]
pub fn same_but_recorder(a: &Record, b: &Record) -> bool {
    let json = |r: &Record| serde_json::to_value(Record { recorded_by: String::new(), ..r.clone() }).ok();
    json(a).is_some() && json(a) == json(b)
}

/// Writes `files` into `dir`, each to a temp file renamed over its name (the first file, the
/// record itself, last, so a record in place has its curve beside it), then removes the other
/// plain files there (a table the cell no longer has). Subdirs stay: they are the records of
/// the cell's other learners (`cari+cdg/train-td3bc/` inside `cari+cdg/`), which replacing
/// the whole dir deleted whenever the method's own cell was recorded after them — and a study
/// whose jobs share a (variant, seed) group records them in either order.
#[doc(hidden)]
pub fn write_dir(dir: &Path, files: &[(&str, &[u8])]) -> Result<()> {
    std::fs::create_dir_all(dir).at(dir)?;
    for (f, bytes) in files.iter().rev() {
        let (p, tmp) = (dir.join(f), dir.join(format!(".{f}.tmp-{}", std::process::id())));
        std::fs::write(&tmp, bytes).at(&tmp)?;
        std::fs::rename(&tmp, &p).at(&p)?;
    }
    for e in std::fs::read_dir(dir).at(dir)?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let kept = name.starts_with('.') || files.iter().any(|(f, _)| *f == name);
        if !kept && e.file_type().is_ok_and(|t| t.is_file()) {
            let p = e.path();
            std::fs::remove_file(&p).at(p)?;
        }
    }
    Ok(())
}

/// Reads the record in `dir`.
pub fn read(dir: &Path) -> Result<Record> {
    let p = dir.join(RECORD);
    let s = std::fs::read_to_string(&p).at(&p)?;
    let r: Record =
        serde_json::from_str(&s).map_err(|e| Error::Invalid(format!("{}: bad record: {e}", p.display())))?;
    if r.record_version != RECORD_VERSION {
        return Err(Error::Invalid(format!(
            "{}: record_version {} (this cari reads {RECORD_VERSION})",
            p.display(),
            r.record_version
        )));
    }
    Ok(r)
}

/// Every record of `profile` under `results` (none if the dir does not exist), sorted by path.
pub fn all(results: &Path, profile: &str) -> Result<Vec<(PathBuf, Record)>> {
    let sub = super::subdirs;
    let mut out = Vec::new();
    for v in sub(&results.join(profile)) {
        for s in sub(&v) {
            for m in sub(&s) {
                if m.join(RECORD).is_file() {
                    out.push((m.clone(), read(&m)?));
                }
                // Cells of other learners, below their method's (`train-<learner>/`).
                for l in sub(&m) {
                    let is_train = l.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("train-"));
                    if is_train && l.join(RECORD).is_file() {
                        out.push((l.clone(), read(&l)?));
                    }
                }
            }
        }
    }
    Ok(out)
}

/// How a record stands against the cell it records.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Every stage of its chain has the key it would have now.
    Current,
    /// Imported without a chain: taken as it is (its `imported` says from where).
    Imported,
    /// Why it no longer describes the cell.
    Stale(String),
}

/// The hash a stage of `chain` (stage dirs and their manifests) recorded for `path` if that
/// stage made it: its `output_hash` for the stage dir, an output file's blake3 for a file in it.
/// `None` for a path no stage of the chain made.
#[doc(hidden)]
pub fn made_by_chain(chain: &[(PathBuf, &Manifest)], path: &Path) -> Option<String> {
    chain.iter().find_map(|(dir, m)| {
        let rest = path.strip_prefix(dir).ok()?;
        if rest.as_os_str().is_empty() {
            return Some(m.output_hash.clone());
        }
        let rest = rest.to_str()?;
        m.outputs.iter().find(|o| o.path == rest).map(|o| o.blake3.clone())
    })
}

/// Why a finished cell's scores no longer describe its inputs: the first stage of `chain` (as
/// [`chain`] reads it from a run dir, or a record's) that read an input whose hash differs from
/// what the chain recorded for it, for an input a stage of the chain made, or from the file now
/// for any other (behaviour checkpoints, HDF5 files; hashed once per path in `external`, as
/// every cell shares them). `None` when every stage read what is there. What `cari report`
/// checks, without a config at hand.
pub(crate) fn changed_input(
    chain: &[(PathBuf, &Manifest)],
    seed_dir: &Path,
    external: &mut BTreeMap<PathBuf, Option<String>>,
) -> Option<String> {
    for (d, m) in chain {
        for i in &m.inputs {
            let now = made_by_chain(chain, &i.path)
                .or_else(|| external.entry(i.path.clone()).or_insert_with(|| hash_input(&i.path).ok()).clone());
            if now.as_deref() != Some(i.hash.as_str()) {
                let stage = d.strip_prefix(seed_dir).unwrap_or(d).display();
                return Some(format!("`{stage}` was built from an older `{}` ({})", i.label, i.path.display()));
            }
        }
    }
    None
}

impl Record {
    /// Its chain with each stage dir under `seed_dir` (the recorded one, or the cell's now).
    #[doc(hidden)]
    pub fn chain_under(&self, seed_dir: &Path) -> Vec<(PathBuf, &Manifest)> {
        self.chain.iter().map(|c| (seed_dir.join(&c.dir), &c.manifest)).collect()
    }

    /// [`changed_input`] for the recorded chain. `None` for an imported record, which has
    /// nothing to check.
    pub fn changed_input(&self, external: &mut BTreeMap<PathBuf, Option<String>>) -> Option<String> {
        changed_input(&self.chain_under(&self.seed_dir), &self.seed_dir, external)
    }
}

/// Checks a record against the cell `cfg` describes (see the module doc for what *current*
/// means). Hashes only the inputs from outside the chain; runs nothing.
pub fn verdict(rec: &Record, cfg: &PipelineConfig) -> Result<Verdict> {
    if rec.imported.is_some() && rec.chain.is_empty() {
        return Ok(Verdict::Imported);
    }
    let seed_dir = graph::cell_dir(cfg);
    let planned = graph::plan(cfg)?;
    let train = planned
        .iter()
        .find(|p| matches!(p.task, Task::Train(_)))
        .ok_or_else(|| Error::Invalid(format!("{}: the cell has no train stage", seed_dir.display())))?;
    let rel = |p: &Path| p.strip_prefix(&seed_dir).unwrap_or(p).to_string_lossy().into_owned();
    if rec.chain.first().map(|c| c.dir.as_str()) != Some(rel(&train.stage.dir).as_str()) {
        return Ok(Verdict::Stale(format!("it records `{}`, not this cell's train stage", rec.method_dir)));
    }
    let chain = rec.chain_under(&seed_dir);
    for c in &rec.chain {
        let Some(p) = planned.iter().find(|p| rel(&p.stage.dir) == c.dir) else {
            return Ok(Verdict::Stale(format!("stage `{}` is no longer part of the cell", c.dir)));
        };
        let mut inputs = Vec::new();
        for (label, path) in &p.stage.inputs {
            let hash = match made_by_chain(&chain, path) {
                Some(h) => h,
                None => match hash_input(path) {
                    Ok(h) => h,
                    Err(_) => {
                        return Ok(Verdict::Stale(format!(
                            "`{}` reads `{label}` ({}), which is neither recorded nor here",
                            c.dir,
                            path.display()
                        )));
                    }
                },
            };
            inputs.push(InputRecord { label: label.clone(), path: path.clone(), hash });
        }
        if p.stage.key(&inputs) != c.manifest.key {
            let why = p.stage.diff(&c.manifest, &inputs);
            return Ok(Verdict::Stale(format!("`{}`: {}", c.dir, why.join("; "))));
        }
    }
    Ok(Verdict::Current)
}

/// [`verdict`] for a cell read from its run dir (`chain`, as [`chain`] reads it): every stage
/// of the chain is one of the plan's, and its key is the one the planned stage gives the
/// inputs it read. The inputs are the manifest's own here (whether they are still there is
/// [`changed_input`]'s question), so what differs is the config, seed or code version: a
/// stage that ran with a `--set` the cell's study does not pass, or before a config changed.
pub fn run_verdict(chain: &[(PathBuf, Manifest)], cfg: &PipelineConfig) -> Result<Verdict> {
    let seed_dir = graph::cell_dir(cfg);
    let planned = graph::plan(cfg)?;
    for (dir, m) in chain {
        let rel = dir.strip_prefix(&seed_dir).unwrap_or(dir).display();
        let Some(p) = planned.iter().find(|p| p.stage.dir == *dir) else {
            return Ok(Verdict::Stale(format!("stage `{rel}` is not part of the cell as planned now")));
        };
        if p.stage.key(&m.inputs) != m.key {
            let why = p.stage.diff(m, &m.inputs);
            return Ok(Verdict::Stale(format!("`{rel}` ran with other settings: {}", why.join("; "))));
        }
    }
    Ok(Verdict::Current)
}
