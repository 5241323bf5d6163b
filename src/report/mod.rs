//! The study report (DESIGN.md §9; issue 7): every finished cell's train manifest under
//! `<runs>/<env>-<level>/<profile>/seed<k>/<method>/train/` aggregated into Table 1 (mean ± std
//! over seeds of the final and the best normalized score, the paper's numbers beside ours),
//! learning-curve plots per variant, a bar chart of the table, the rollout-horizon ablation when
//! its runs exist, and the wall and CPU time of every cell and stage.

pub mod plot;

use crate::error::{Error, IoContext, Result};
use crate::pipeline::config::PAPER_TEXT;
use crate::pipeline::record::{self, MethodDir, Record, chain as upstream};
use crate::pipeline::{MANIFEST, Manifest};
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Column order of Table 1 (plain BCQ first, then the paper's order).
pub const METHODS: [&str; 7] = ["bcq", "dara", "bmil", "cabi", "romi", "fomi", "cari"];

/// Row order of Table 1.
pub const VARIANTS: [&str; 8] = [
    "hopper-random",
    "hopper-medium",
    "hopper-medium-expert",
    "hopper-medium-replay",
    "walker2d-random",
    "walker2d-medium",
    "walker2d-medium-expert",
    "walker2d-medium-replay",
];

/// The paper's Table 1 (normalized return, mean ± std over five seeds; DARA's from Liu et al.
/// 2022 without a std). Source: the CARI paper, Table 1 (`shared/paper`).
pub fn paper_score(variant: &str, method: &str) -> Option<(f64, Option<f64>)> {
    let row: [(f64, f64); 6] = match variant {
        "hopper-random" => [(2.3, 0.0), (13.1, 0.3), (24.2, 3.5), (9.7, f64::NAN), (27.3, 2.3), (12.7, 1.8)],
        "hopper-medium" => [(14.5, 0.1), (40.6, 2.7), (47.1, 5.2), (38.4, f64::NAN), (46.3, 0.9), (70.1, 8.7)],
        "hopper-medium-expert" => [(48.4, 1.2), (63.6, 3.5), (106.3, 1.4), (84.2, f64::NAN), (110.1, 0.5), (95.2, 6.3)],
        "hopper-medium-replay" => [(12.3, 0.1), (30.3, 1.1), (46.2, 3.4), (32.8, f64::NAN), (48.3, 1.9), (42.6, 5.8)],
        "walker2d-random" => [(1.4, 0.0), (0.9, 0.2), (12.4, 8.0), (4.8, f64::NAN), (9.9, 4.5), (5.4, 0.2)],
        "walker2d-medium" => [(37.0, 2.5), (80.5, 0.8), (87.0, 0.5), (52.3, f64::NAN), (87.5, 0.3), (87.2, 0.2)],
        "walker2d-medium-expert" => [(61.9, 3.8), (88.3, 0.3), (93.3, 0.3), (57.2, f64::NAN), (92.8, 0.6), (93.1, 0.3)],
        "walker2d-medium-replay" => [(10.0, 0.0), (62.6, 2.7), (84.1, 0.5), (15.1, f64::NAN), (85.9, 1.2), (84.3, 1.5)],
        _ => return None,
    };
    let k = match method {
        "bmil" => 0,
        "cabi" => 1,
        "romi" => 2,
        "dara" => 3,
        "cari" => 4,
        "fomi" => 5,
        _ => return None,
    };
    let (m, s) = row[k];
    Some((m, (!s.is_nan()).then_some(s)))
}

/// Kendall's τ-a between two score lists over the same items: +1 same ordering, −1 reversed,
/// ties count as neither. `None` below two items.
pub fn kendall_tau(a: &[f64], b: &[f64]) -> Option<f64> {
    let n = a.len().min(b.len());
    if n < 2 {
        return None;
    }
    let mut sum = 0.0;
    for i in 0..n {
        for j in i + 1..n {
            sum += ((a[i] - a[j]).signum() * (b[i] - b[j]).signum()) * f64::from(a[i] != a[j] && b[i] != b[j]);
        }
    }
    Some(sum / (n * (n - 1) / 2) as f64)
}

/// Time spent by one stage.
#[derive(Debug, Clone, Serialize)]
pub struct StageTime {
    /// Stage dir relative to the cell root (e.g. `mix`, `cari/imagine`).
    pub stage: String,
    /// Wall seconds.
    pub wall_s: f64,
    /// CPU seconds.
    pub cpu_s: f64,
    /// The machine that measured them (the manifest's `cpu`; `None` before it was recorded).
    pub machine: Option<String>,
}

impl StageTime {
    /// A finished stage's times and machine, as its manifest recorded them.
    fn of(stage: String, m: &Manifest) -> StageTime {
        StageTime { stage, wall_s: m.wall_s, cpu_s: m.cpu_s, machine: m.cpu.clone() }
    }
}

pub use crate::pipeline::record::LAST_EVALS;
use crate::pipeline::record::{curve_column, scores};

/// One finished cell (variant × method × seed).
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    /// `<env>-<level>`.
    pub variant: String,
    /// Method (the method dir without its preset and `@tag`).
    pub method: String,
    /// The fidelity preset it ran under (`paper-text`, `cdg`).
    pub fidelity: String,
    /// Run tag (`cari@h3` → `h3`), if any.
    pub tag: Option<String>,
    /// The learner, where the cell trained another than its method's own
    /// (`<method>/train-<learner>`); `None`: the method's own.
    pub learner: Option<String>,
    /// The learner that trained it (`bcq`, `bc`, `td3bc`, `iql`), own or not.
    pub algo: String,
    /// Seed.
    pub seed: u64,
    /// Final normalized score.
    pub final_score: f64,
    /// Best normalized score over the evaluations (optimistic, as CDG reports).
    pub best_score: f64,
    /// The best evaluation's checkpoint re-evaluated with fresh episodes, where the cell's
    /// config reports that way (`train.report = "best-reevaluated"`).
    pub reported_score: Option<f64>,
    /// Mean normalized score of the last [`LAST_EVALS`] evaluations: steadier than the final
    /// one, whose 20 episodes swing by tens of points between neighbouring evaluations.
    pub last_score: f64,
    /// Every stage the train stage depends on, with its time.
    pub stages: Vec<StageTime>,
    /// Learning curve (step, normalized score).
    pub curve: Vec<(u64, f64)>,
    /// Mean episode length at the last evaluation (NaN for cells trained before it was
    /// recorded): tells an agent that balances in place (1000 steps) from one that moves.
    pub final_length: f64,
    /// Why the cell is superseded, if it is: a stage of its chain read an input that has been
    /// rebuilt since (new target data, say). Such cells stay out of the table and the plots.
    pub stale: Option<String>,
    /// Where the numbers come from: the run dir, or a `results/` record of a cell whose run
    /// dir is not here (a fresh clone, another machine).
    pub source: Source,
    /// Its agent over a grid of dynamics (the robustness stage), when the cell has one.
    pub robustness: Vec<crate::data::parquet::RobustnessRow>,
    /// The generated target dataset it trained on (its `generate-target` stage), when it was
    /// generated rather than read from a file.
    pub dataset: Option<DatasetStat>,
}

/// A generated target dataset's size and quality, from its `generate-target` manifest.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DatasetStat {
    /// Rows.
    pub rows: u64,
    /// Episodes.
    pub episodes: u64,
    /// Mean episode return.
    pub return_mean: f64,
    /// What made it (`sac medium @ step 122000`).
    pub behavior_used: String,
}

impl DatasetStat {
    /// From a manifest, when it is a generate stage's.
    fn of(m: &Manifest) -> Option<DatasetStat> {
        let g = |k: &str| m.metrics.get(k);
        Some(DatasetStat {
            rows: g("rows")?.as_u64()?,
            episodes: g("episodes")?.as_u64()?,
            return_mean: g("return_mean")?.as_f64()?,
            behavior_used: g("behavior_used").and_then(|v| v.as_str()).unwrap_or_default().to_string(),
        })
    }
}

/// Where a [`Cell`] was read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// `<runs>/…/train/`.
    Run,
    /// `results/…/record.json` with its chain of manifests.
    Record,
    /// `results/…/record.json` imported without a chain (see `Record::imported`).
    Imported,
}

impl Cell {
    /// A cell from its record: the recorded numbers, the curve when the record has one.
    /// `external` memoises the hashes of inputs from outside the chain ([`Record::changed_input`]).
    pub fn from_record(dir: &Path, r: &Record, external: &mut BTreeMap<PathBuf, Option<String>>) -> Cell {
        let curve_text = std::fs::read_to_string(dir.join(record::CURVE)).unwrap_or_default();
        let stages = if r.chain.is_empty() {
            vec![StageTime { stage: "(all, imported)".into(), wall_s: r.wall_s, cpu_s: r.cpu_s, machine: None }]
        } else {
            r.chain.iter().map(|c| StageTime::of(c.dir.clone(), &c.manifest)).collect()
        };
        Cell {
            variant: r.variant.clone(),
            method: r.method().to_string(),
            fidelity: r.fidelity().to_string(),
            tag: r.tag().map(str::to_string),
            learner: r.learner.clone(),
            algo: r.algo().map_or_else(|| own_learner(r.method(), r.learner.as_deref()), str::to_string),
            seed: r.seed,
            final_score: r.final_score,
            best_score: r.best_score,
            reported_score: r.reported_score,
            last_score: r.last_score,
            stages,
            curve: curve_column(&curve_text, "normalized_score"),
            final_length: r.final_length.unwrap_or(f64::NAN),
            stale: r.changed_input(external),
            source: if r.chain.is_empty() { Source::Imported } else { Source::Record },
            robustness: crate::data::parquet::read_robustness(&dir.join(record::ROBUSTNESS)).unwrap_or_default(),
            dataset: r.chain.iter().find(|c| c.dir == "generate-target").and_then(|c| DatasetStat::of(&c.manifest)),
        }
    }
}

/// The learner of a cell whose train manifest is not at hand (an imported record): the named
/// one, else the method's own (BC for BMIL, BCQ for the others).
fn own_learner(method: &str, learner: Option<&str>) -> String {
    learner.unwrap_or(if method == "bmil" { "bc" } else { "bcq" }).to_string()
}

impl Cell {
    /// Wall seconds of all its stages.
    pub fn wall_s(&self) -> f64 {
        self.stages.iter().map(|s| s.wall_s).sum()
    }
    /// CPU seconds of all its stages.
    pub fn cpu_s(&self) -> f64 {
        self.stages.iter().map(|s| s.cpu_s).sum()
    }
    /// The machines its stages ran on, distinct and sorted, joined by ` + ` (a cell resumed on
    /// another machine, or whose shared stages ran elsewhere); empty when none was recorded.
    pub fn machines(&self) -> String {
        let set: BTreeSet<&str> = self.stages.iter().filter_map(|s| s.machine.as_deref()).collect();
        set.into_iter().collect::<Vec<_>>().join(" + ")
    }
    /// What makes two cells the same one, in report order: preset, variant, method, learner
    /// (as configured), tag, seed. A run dir's cell and a record of it share it.
    fn identity(&self) -> (&str, &str, &str, Option<&str>, Option<&str>, u64) {
        (&self.fidelity, &self.variant, &self.method, self.learner.as_deref(), self.tag.as_deref(), self.seed)
    }
    /// The columns that name the cell in `cells.csv` and `robustness.csv`:
    /// `fidelity,variant,method,learner,tag,seed`.
    fn csv_key(&self) -> String {
        let tag = self.tag.as_deref().unwrap_or_default();
        format!("{},{},{},{},{tag},{}", self.fidelity, self.variant, self.method, self.algo, self.seed)
    }
    /// Its score as the paper reports it: the re-evaluated best checkpoint where the cell's
    /// config asks for one, else the final evaluation.
    pub fn reported(&self) -> f64 {
        self.reported_score.unwrap_or(self.final_score)
    }
}

/// Every finished cell of `profile`: those under `runs`, then the `results/` records of the
/// cells that are not there (a fresh clone, another machine). A run dir that is here speaks for
/// its cell, superseded or not. Superseded cells are marked (`Cell::stale`): an input rebuilt
/// since, or, with `config_dir`, a stage that is not what the cell's config plans now (a
/// `--set` other than the study's, say a 250-step experiment in the cell's own dirs, or a
/// config edited since).
pub fn collect_all(runs: &Path, results: &Path, profile: &str, check: Option<PlanCheck>) -> Result<Vec<Cell>> {
    let recs = record::all(results, profile)?;
    let mut external = BTreeMap::new();
    let mut cells = if runs.is_dir() { collect(runs, profile, check)? } else { Vec::new() };
    for (dir, r) in &recs {
        let mut c = Cell::from_record(dir, r, &mut external);
        if !cells.iter().any(|x| x.identity() == c.identity()) {
            if c.stale.is_none()
                && let Some(pc) = check
            {
                c.stale = planned_now(pc, profile, &c, |cfg| record::verdict(r, cfg));
            }
            cells.push(c);
        }
    }
    // One order whatever each cell was read from, so a report regenerated on a fresh clone
    // (records only) lists its rows as the one made beside the run dirs did.
    cells.sort_by(|a, b| a.identity().cmp(&b.identity()));
    if cells.is_empty() {
        return Err(no_cells(runs, results, profile));
    }
    Ok(cells)
}

/// The seed a cell's `seed<k>` dir names, if it is one.
fn seed_of_dir(dir: &Path) -> Option<u64> {
    dir.file_name()?.to_str()?.strip_prefix("seed")?.parse().ok()
}

/// The profiles with cells in either place (records under `results/<profile>/`, seed dirs under
/// `runs/<variant>/<profile>/`, finished or not), sorted: what a user who mistyped `--profile` meant.
fn profiles_with_cells(runs: &Path, results: &Path) -> Vec<String> {
    let sub = crate::pipeline::subdirs;
    let name = |p: &PathBuf| p.file_name().and_then(|n| n.to_str()).map(str::to_string);
    let recorded = sub(results).into_iter().filter_map(|p| name(&p));
    let mut out: BTreeSet<String> = recorded.filter(|p| record::all(results, p).is_ok_and(|r| !r.is_empty())).collect();
    let has_seeds = |p: &PathBuf| sub(p).iter().any(|d| seed_of_dir(d).is_some());
    out.extend(sub(runs).iter().flat_map(|v| sub(v)).filter(has_seeds).filter_map(|p| name(&p)));
    out.into_iter().collect()
}

/// "No finished cells", naming where it looked and which profiles do have cells.
fn no_cells(runs: &Path, results: &Path, profile: &str) -> Error {
    let have = profiles_with_cells(runs, results);
    let have = if have.is_empty() {
        "none has any: run `cari study` or `make table` first".to_string()
    } else {
        format!("profiles with cells: {}", have.join(", "))
    };
    Error::Invalid(format!(
        "no finished cells for profile `{profile}` under {} or {} ({have})",
        results.display(),
        runs.display()
    ))
}

/// What the report checks cells against: the `pipelines/` directory and the `--set` overrides
/// the cells ran with, `runs_dir` among them (a study passes its cells' own).
#[derive(Debug, Clone, Copy)]
pub struct PlanCheck<'a> {
    /// The `pipelines/` directory.
    pub config_dir: &'a Path,
    /// `KEY=VALUE` overrides every cell ran with.
    pub overrides: &'a [String],
}

impl PlanCheck<'_> {
    /// The config `cell` would be planned with now, as `cari study` resolves its cells
    /// (`StudyPlan::cell_config`, with the cell's own preset).
    fn config(&self, profile: &str, cell: &Cell) -> Result<crate::pipeline::config::PipelineConfig> {
        let mut overrides = self.overrides.to_vec();
        if let Some(l) = &cell.learner {
            overrides.push(format!("train.learner={l:?}"));
        }
        let req = crate::pipeline::config::ConfigRequest {
            dir: self.config_dir.to_path_buf(),
            env: cell.variant.clone(),
            profile: profile.to_string(),
            method: cell.method.clone(),
            seed: cell.seed,
            overrides,
            fidelity: (cell.fidelity != PAPER_TEXT).then(|| cell.fidelity.clone()),
        };
        Ok(crate::pipeline::config::resolve(&req)?.0)
    }
}

/// Why `cell` is not what its config plans now, if it is not (`verdict` compares). A cell
/// whose config cannot be resolved here (a method file this checkout lacks) is left as it is,
/// and said so in the log; so is a tagged one, whose tag stands for overrides its name does not
/// spell out.
fn planned_now(
    check: PlanCheck,
    profile: &str,
    cell: &Cell,
    verdict: impl FnOnce(&crate::pipeline::config::PipelineConfig) -> Result<record::Verdict>,
) -> Option<String> {
    if cell.tag.is_some() {
        return None;
    }
    let name = || format!("{}/{}+{}/seed{}", cell.variant, cell.method, cell.fidelity, cell.seed);
    let cfg = match check.config(profile, cell) {
        Ok(cfg) => cfg,
        Err(e) => {
            tracing::debug!("report: {}: not checked against its config ({e})", name());
            return None;
        }
    };
    match verdict(&cfg) {
        Ok(record::Verdict::Stale(why)) => Some(why),
        Ok(_) => None,
        Err(e) => {
            tracing::debug!("report: {}: not checked against its plan ({e})", name());
            None
        }
    }
}

/// Finds every finished cell of `profile` under `runs`, marking superseded ones (`Cell::stale`;
/// with `config_dir`, also those whose stages are not what their config plans now).
pub fn collect(runs: &Path, profile: &str, check: Option<PlanCheck>) -> Result<Vec<Cell>> {
    let mut cells = Vec::new();
    let mut external = BTreeMap::new();
    let rd = crate::pipeline::subdirs;
    if !runs.is_dir() {
        return Err(Error::Invalid(format!(
            "{}: no runs directory (run `cari study` or `make table` first)",
            runs.display()
        )));
    }
    for vdir in rd(runs) {
        let variant = vdir.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
        let pdir = vdir.join(profile);
        if !pdir.is_dir() {
            continue;
        }
        for sdir in rd(&pdir) {
            let Some(seed) = seed_of_dir(&sdir) else { continue };
            // The method's own learner in `<method>/train`, others in `<method>/train-<learner>`.
            let trains = rd(&sdir).into_iter().flat_map(|m| {
                rd(&m).into_iter().filter(|t| {
                    let n = t.file_name().and_then(|n| n.to_str()).unwrap_or_default();
                    (n == "train" || n.starts_with("train-")) && t.join(MANIFEST).is_file()
                })
            });
            for train in trains {
                let Some(mdir) = train.parent() else { continue };
                let train_name = train.file_name().and_then(|n| n.to_str()).unwrap_or_default();
                let learner = crate::pipeline::config::learner_of_train_dir(train_name).map(str::to_string);
                let name = MethodDir::parse(mdir.file_name().and_then(|n| n.to_str()).unwrap_or_default());
                let chain = upstream(&train)?;
                let curve_text = std::fs::read_to_string(train.join("curve.csv")).unwrap_or_default();
                let sc = scores(&chain[0].1, &curve_text);
                let stages = chain
                    .iter()
                    .map(|(d, m)| StageTime::of(d.strip_prefix(&sdir).unwrap_or(d).display().to_string(), m))
                    .collect();
                let algo = chain[0].1.config.get("algo").and_then(|a| a.as_str()).map(str::to_string);
                let mut cell = Cell {
                    variant: variant.clone(),
                    method: name.method.to_string(),
                    fidelity: name.fidelity.to_string(),
                    tag: name.tag.map(str::to_string),
                    algo: algo.unwrap_or_else(|| own_learner(name.method, learner.as_deref())),
                    learner,
                    seed,
                    final_score: sc.final_score,
                    best_score: sc.best_score,
                    reported_score: sc.reported_score,
                    last_score: sc.last_score,
                    stages,
                    curve: sc.curve,
                    final_length: sc.final_length,
                    stale: {
                        let refs: Vec<(PathBuf, &Manifest)> = chain.iter().map(|(d, m)| (d.clone(), m)).collect();
                        record::changed_input(&refs, &sdir, &mut external)
                    },
                    source: Source::Run,
                    robustness: record::current_robustness(&train, &chain[0].1)
                        .and_then(|p| crate::data::parquet::read_robustness(&p).ok())
                        .unwrap_or_default(),
                    dataset: chain
                        .iter()
                        .find(|(d, _)| d.strip_prefix(&sdir).is_ok_and(|r| r == Path::new("generate-target")))
                        .and_then(|(_, m)| DatasetStat::of(m)),
                };
                if cell.stale.is_none()
                    && let Some(pc) = check
                {
                    cell.stale = planned_now(pc, profile, &cell, |cfg| record::run_verdict(&chain, cfg));
                }
                cells.push(cell);
            }
        }
    }
    Ok(cells)
}

/// Mean and population standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    (m, (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt())
}

/// One row of `table1.csv`.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// Fidelity preset.
    pub fidelity: String,
    /// The learner of the row's section (`None`: each method's own).
    pub learner: Option<String>,
    /// The learner that trained the row's cells.
    pub algo: String,
    /// Variant.
    pub variant: String,
    /// Method.
    pub method: String,
    /// Seeds found.
    pub seeds: usize,
    /// Mean of the cells' score as the paper reports it ([`Cell::reported`]).
    pub reported_mean: f64,
    /// Its std.
    pub reported_std: f64,
    /// Whether that is the re-evaluated best checkpoint (every cell of the row has one) rather
    /// than the final evaluation.
    pub reported_best: bool,
    /// Final score mean.
    pub final_mean: f64,
    /// Final score std.
    pub final_std: f64,
    /// Best score mean.
    pub best_mean: f64,
    /// Best score std.
    pub best_std: f64,
    /// Mean of the cells' last-evaluations score ([`Cell::last_score`]).
    pub last_mean: f64,
    /// Its std.
    pub last_std: f64,
    /// Paper's mean (Table 1).
    pub paper_mean: Option<f64>,
    /// Paper's std.
    pub paper_std: Option<f64>,
    /// Mean wall seconds per cell (all its stages, shared ones included).
    pub wall_s: f64,
    /// Mean CPU seconds per cell.
    pub cpu_s: f64,
}

/// The fidelity presets of `cells` in report order: `cdg` (the default) first, `paper-text`
/// next, any other after them by name.
pub fn presets(cells: &[Cell]) -> Vec<String> {
    let rank = |f: &str| match f {
        "cdg" => 0,
        PAPER_TEXT => 1,
        _ => 2,
    };
    let mut v: Vec<String> = cells.iter().map(|c| c.fidelity.clone()).collect::<BTreeSet<_>>().into_iter().collect();
    v.sort_by(|a, b| rank(a).cmp(&rank(b)).then_with(|| a.cmp(b)));
    v
}

/// What a preset is, for the report's section heading.
fn preset_about(f: &str) -> String {
    match f {
        "cdg" => {
            "the protocol of the paper's code (YanasGH/CDG; `pipelines/fidelity/cdg.toml` cites each switch)".into()
        }
        PAPER_TEXT => "the setting as the paper's text describes it (`pipelines/fidelity/paper-text.toml`)".into(),
        _ => format!("`pipelines/fidelity/{f}.toml`"),
    }
}

/// The report's sections: (preset, learner) in preset order, each preset's own-learner
/// section first, then other learners by name.
pub fn sections(cells: &[Cell]) -> Vec<(String, Option<String>)> {
    let mut out = Vec::new();
    for f in presets(cells) {
        let learners: BTreeSet<Option<String>> =
            cells.iter().filter(|c| c.fidelity == f).map(|c| c.learner.clone()).collect();
        out.extend(learners.into_iter().map(|l| (f.clone(), l)));
    }
    out
}

/// Aggregates untagged cells into Table 1 rows (section, then the paper's variant and method
/// order).
pub fn table(cells: &[Cell]) -> Vec<Row> {
    let order = sections(cells);
    let mut groups: BTreeMap<(usize, usize, usize, String, String), Vec<&Cell>> = BTreeMap::new();
    for c in cells.iter().filter(|c| c.tag.is_none()) {
        let fi = order.iter().position(|(f, l)| *f == c.fidelity && *l == c.learner).unwrap_or(order.len());
        let vi = VARIANTS.iter().position(|v| *v == c.variant).unwrap_or(VARIANTS.len());
        let mi = METHODS.iter().position(|m| *m == c.method).unwrap_or(METHODS.len());
        groups.entry((fi, vi, mi, c.variant.clone(), c.method.clone())).or_default().push(c);
    }
    groups
        .into_iter()
        .map(|((_, _, _, variant, method), cs)| {
            let (rm, rs) = mean_std(&cs.iter().map(|c| c.reported()).collect::<Vec<_>>());
            let (fm, fs) = mean_std(&cs.iter().map(|c| c.final_score).collect::<Vec<_>>());
            let (bm, bs) = mean_std(&cs.iter().map(|c| c.best_score).collect::<Vec<_>>());
            let (lm, ls) = mean_std(&cs.iter().map(|c| c.last_score).collect::<Vec<_>>());
            let paper = paper_score(&variant, &method);
            Row {
                fidelity: cs[0].fidelity.clone(),
                learner: cs[0].learner.clone(),
                algo: cs[0].algo.clone(),
                seeds: cs.len(),
                reported_mean: rm,
                reported_std: rs,
                reported_best: cs.iter().all(|c| c.reported_score.is_some()),
                final_mean: fm,
                final_std: fs,
                best_mean: bm,
                best_std: bs,
                last_mean: lm,
                last_std: ls,
                paper_mean: paper.map(|p| p.0),
                paper_std: paper.and_then(|p| p.1),
                wall_s: cs.iter().map(|c| c.wall_s()).sum::<f64>() / cs.len() as f64,
                cpu_s: cs.iter().map(|c| c.cpu_s()).sum::<f64>() / cs.len() as f64,
                variant,
                method,
            }
        })
        .collect()
}

/// A table row's (mean, std) of one score: what one Table 1 section shows.
type RowScore = fn(&Row) -> (f64, f64);

/// A label, a row's score and a cell's score: what one ordering line ranks by.
type OrderingMetric = (String, fn(&Row) -> f64, fn(&Cell) -> f64);

/// (`score` of `a`'s cell, of `b`'s) for every seed where both methods have an untagged cell of
/// `variant`.
#[doc(hidden)]
pub fn paired_seeds(cells: &[Cell], variant: &str, a: &str, b: &str, score: fn(&Cell) -> f64) -> Vec<(f64, f64)> {
    let find = |m: &str, seed: u64| {
        cells.iter().find(|c| c.variant == variant && c.method == m && c.tag.is_none() && c.seed == seed)
    };
    let seeds: BTreeSet<u64> = cells.iter().filter(|c| c.variant == variant).map(|c| c.seed).collect();
    seeds.into_iter().filter_map(|s| Some((score(find(a, s)?), score(find(b, s)?)))).collect()
}

/// A CSV field, quoted (RFC 4180) when it holds a comma, a quote or a line break.
fn csv_field(v: &str) -> String {
    if v.contains([',', '"', '\n', '\r']) { format!("\"{}\"", v.replace('"', "\"\"")) } else { v.to_string() }
}

/// `mean ± std`, or the bare mean for one seed (a std of 0.0 over one run would read as "no spread").
fn fmt_ms(m: f64, s: f64, seeds: usize) -> String {
    if seeds < 2 { format!("{m:.1}") } else { format!("{m:.1} ± {s:.1}") }
}

/// Writes `table1.md`, `table1.csv`, `cells.csv`, the plots and (when its runs exist) the
/// horizon ablation into `out`. Returns the rows.
/// Superseded cells (`Cell::stale`) are listed with their scores in their own section and in
/// `cells.csv`, and kept out of the table, the orderings and the plots.
pub fn write(all: &[Cell], profile: &str, out: &Path) -> Result<Vec<Row>> {
    let (fresh, stale): (Vec<Cell>, Vec<Cell>) = all.iter().cloned().partition(|c| c.stale.is_none());
    let cells = &fresh[..];
    let rows = table(cells);
    if rows.is_empty() && cells.iter().all(|c| c.tag.is_none()) {
        let why = if stale.is_empty() {
            String::new()
        } else {
            format!(" ({} cells found, all superseded by rebuilt upstream stages: rerun them)", stale.len())
        };
        return Err(Error::Invalid(format!("no finished cells for profile `{profile}`{why}")));
    }
    // After the check: a report that cannot be written leaves no empty dir behind.
    std::fs::create_dir_all(out).at(out)?;
    let mut md = String::new();
    let seeds: BTreeSet<u64> = cells.iter().map(|c| c.seed).collect();
    let _ = writeln!(md, "# Table 1 — profile `{profile}`\n");
    let _ = writeln!(
        md,
        "D4RL normalized score in the target (original) dynamics, mean ± std over seeds {:?}. Written by \
         `cari report`; numbers in parentheses are the paper's Table 1 (CARI paper; DARA's from Liu et al. 2022, \
         no std; the paper has no plain-BCQ column). A `{profile}` budget is far below the paper's (DESIGN.md §10), \
         so compare orderings, not values.\n",
        seeds
    );
    let sources = provenance_sentence(cells);
    if !sources.is_empty() {
        let _ = writeln!(md, "{sources}");
    }
    for (f, l) in sections(cells) {
        let of_f: Vec<Cell> = cells.iter().filter(|c| c.fidelity == f && c.learner == l).cloned().collect();
        let rows_f: Vec<Row> = rows.iter().filter(|r| r.fidelity == f && r.learner == l).cloned().collect();
        preset_section(&mut md, &f, l.as_deref(), &of_f, &rows_f, out)?;
    }
    if !stale.is_empty() {
        let _ = writeln!(
            md,
            "## Superseded cells (not in the tables)\n\nA stage of each of these read an input that was rebuilt \
             after it ran, or ran with settings other than what the cell's config plans now (a `--set` the \
             study does not pass, or a config file edited since), so its numbers are not this cell's; rerunning \
             the study (`cari study`, `make table`) replaces them.\n\n| variant | method | preset | learner | seed | final | best | why |\n\
             |---|---|---|---|---|---|---|---|"
        );
        for c in &stale {
            let m = c.tag.as_ref().map_or(c.method.clone(), |t| format!("{}@{t}", c.method));
            let why = c.stale.as_deref().unwrap_or_default();
            let _ = writeln!(
                md,
                "| {} | {m} | {} | {} | {} | {:.1} | {:.1} | {why} |",
                c.variant, c.fidelity, c.algo, c.seed, c.final_score, c.best_score
            );
        }
        let _ = writeln!(md);
    }
    datasets_section(&mut md, cells, out)?;
    let mut by_stage: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    let mut seen = BTreeSet::new();
    for c in cells {
        for s in &c.stages {
            // Shared stages appear in several cells: count each stage dir once.
            if seen.insert((c.variant.clone(), c.seed, s.stage.clone())) {
                let kind = s.stage.rsplit('/').next().unwrap_or(&s.stage).to_string();
                by_stage.entry(kind).or_default().push((s.wall_s, s.cpu_s));
            }
        }
    }
    let _ = writeln!(md, "## Time per stage kind (mean over every run of it, all presets)\n");
    let _ = writeln!(md, "| stage | runs | wall s | CPU s |\n|---|---|---|---|");
    let (mut tw, mut tc) = (0.0, 0.0);
    for (k, v) in &by_stage {
        let w = v.iter().map(|x| x.0).sum::<f64>();
        let c = v.iter().map(|x| x.1).sum::<f64>();
        tw += w;
        tc += c;
        let _ = writeln!(md, "| {k} | {} | {:.1} | {:.1} |", v.len(), w / v.len() as f64, c / v.len() as f64);
    }
    let _ = writeln!(md, "\nTotal over distinct stages: {tw:.0} s wall, {tc:.0} s CPU.");
    let p = out.join("table1.md");
    crate::data::parquet::atomic_write(&p, |tmp| std::fs::write(tmp, md.as_bytes()).at(tmp))?;
    let mut csv = String::from(
        "fidelity,variant,method,learner,seeds,reported_mean,reported_std,reported_rule,final_mean,final_std,last_mean,\
         last_std,best_mean,best_std,paper_mean,paper_std,wall_s,cpu_s\n",
    );
    let o = |x: Option<f64>| x.map_or(String::new(), |v| format!("{v}"));
    for r in &rows {
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{:.4},{:.4},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{},{},{:.1},{:.1}",
            r.fidelity,
            r.variant,
            r.method,
            r.algo,
            r.seeds,
            r.reported_mean,
            r.reported_std,
            if r.reported_best { "best-reevaluated" } else { "final" },
            r.final_mean,
            r.final_std,
            r.last_mean,
            r.last_std,
            r.best_mean,
            r.best_std,
            o(r.paper_mean),
            o(r.paper_std),
            r.wall_s,
            r.cpu_s
        );
    }
    let p = out.join("table1.csv");
    crate::data::parquet::atomic_write(&p, |tmp| std::fs::write(tmp, csv.as_bytes()).at(tmp))?;
    let mut cells_csv = String::from(
        "fidelity,variant,method,learner,tag,seed,reported_score,final_score,last_score,best_score,final_episode_length,\
         wall_s,cpu_s,stale,source,machine\n",
    );
    for c in all {
        let _ = writeln!(
            cells_csv,
            "{},{},{:.4},{:.4},{:.4},{},{:.1},{:.1},{},{},{}",
            c.csv_key(),
            c.reported_score.map_or(String::new(), |v| format!("{v:.4}")),
            c.final_score,
            c.last_score,
            c.best_score,
            if c.final_length.is_finite() { format!("{:.1}", c.final_length) } else { String::new() },
            c.wall_s(),
            c.cpu_s(),
            c.stale.is_some(),
            match c.source {
                Source::Run => "run",
                Source::Record => "record",
                Source::Imported => "imported",
            },
            csv_field(&c.machines())
        );
    }
    let p = out.join("cells.csv");
    crate::data::parquet::atomic_write(&p, |tmp| std::fs::write(tmp, cells_csv.as_bytes()).at(tmp))?;
    if all.iter().any(|c| !c.robustness.is_empty()) {
        let mut csv =
            String::from("fidelity,variant,method,learner,tag,seed,body,factor,dynamics,normalized_score,stale\n");
        for c in all {
            for r in &c.robustness {
                let _ = writeln!(
                    csv,
                    "{},{},{},{},{:.4},{}",
                    c.csv_key(),
                    r.body,
                    if r.factor.is_finite() { format!("{}", r.factor) } else { String::new() },
                    r.dynamics,
                    r.normalized_score,
                    c.stale.is_some()
                );
            }
        }
        let p = out.join("robustness.csv");
        crate::data::parquet::atomic_write(&p, |tmp| std::fs::write(tmp, csv.as_bytes()).at(tmp))?;
    }
    Ok(rows)
}

/// The generated target datasets beside D4RL v0's (`behavior::D4RL_V0`, issue 28): one row per
/// variant and seed in `datasets.csv`, and per variant in `table1.md` (mean over seeds).
fn datasets_section(md: &mut String, cells: &[Cell], out: &Path) -> Result<()> {
    let mut by: BTreeMap<(String, u64), &DatasetStat> = BTreeMap::new();
    for c in cells {
        if let Some(d) = &c.dataset {
            by.entry((c.variant.clone(), c.seed)).or_insert(d);
        }
    }
    if by.is_empty() {
        return Ok(());
    }
    let v0 = |variant: &str| {
        let (env, level) = variant.split_once('-')?;
        crate::behavior::d4rl_v0(crate::envs::EnvName::parse(env).ok()?, level)
    };
    let mut csv =
        String::from("variant,seed,rows,episodes,return_mean,behavior_used,d4rl_v0_rows,d4rl_v0_return_mean\n");
    for ((variant, seed), d) in &by {
        let (r, m) = v0(variant)
            .map_or((String::new(), String::new()), |x| (x.rows.to_string(), format!("{:.3}", x.mean_return)));
        let _ = writeln!(
            csv,
            "{variant},{seed},{},{},{:.3},{},{r},{m}",
            d.rows, d.episodes, d.return_mean, d.behavior_used
        );
    }
    let p = out.join("datasets.csv");
    crate::data::parquet::atomic_write(&p, |tmp| std::fs::write(tmp, csv.as_bytes()).at(tmp))?;
    let _ = writeln!(
        md,
        "## The target datasets beside D4RL v0's\n\nMean episode return of each generated target dataset (mean over \
         the seeds here; per seed in `datasets.csv`) against the D4RL v0 dataset CDG trains on \
         (`behavior::D4RL_V0`; `data/behavior/README.md` has the sources and the calibration).\n\n\
         | variant | seeds | rows | episodes | mean return | D4RL v0: rows, mean return | ours vs v0 | made by |\n\
         |---|---|---|---|---|---|---|---|"
    );
    let variants: BTreeSet<&String> = by.keys().map(|(v, _)| v).collect();
    for v in variants {
        let ds: Vec<&DatasetStat> = by.iter().filter(|((x, _), _)| x == v).map(|(_, d)| *d).collect();
        let mean = |f: fn(&DatasetStat) -> f64| mean_std(&ds.iter().map(|d| f(d)).collect::<Vec<_>>()).0;
        let (ret, eps, rows) = (mean(|d| d.return_mean), mean(|d| d.episodes as f64), mean(|d| d.rows as f64));
        let made: BTreeSet<&str> = ds.iter().map(|d| d.behavior_used.as_str()).collect();
        let (theirs, off) = v0(v).map_or(("—".to_string(), "—".to_string()), |x| {
            (
                format!("{}, {:.1}", x.rows, x.mean_return),
                format!("{:+.1} %", 100.0 * (ret - x.mean_return) / x.mean_return.abs()),
            )
        });
        let made = made.into_iter().collect::<Vec<_>>().join("; ");
        let _ = writeln!(md, "| {v} | {} | {rows:.0} | {eps:.0} | {ret:.1} | {theirs} | {off} | {made} |", ds.len());
    }
    let _ = writeln!(md);
    Ok(())
}

/// One section of `table1.md` (a preset, with each method's own learner or one learner for
/// all): the headline "as the paper reports", the final / last / best tables, the orderings
/// against the paper's claim, the cost per cell, and its plots (`curves/<variant><suffix>`,
/// `table1<suffix>`, `ablation-horizon-<variant><suffix>`; the suffix is `+<preset>` for presets other
/// than paper-text, whose plots keep plain names, then `~<learner>` for another learner).
fn preset_section(
    md: &mut String,
    preset: &str,
    learner: Option<&str>,
    cells: &[Cell],
    rows: &[Row],
    out: &Path,
) -> Result<()> {
    let mut suffix = if preset == PAPER_TEXT { String::new() } else { format!("+{preset}") };
    if let Some(l) = learner {
        suffix.push_str(&format!("~{l}"));
    }
    let methods: Vec<&str> = METHODS.iter().copied().filter(|m| rows.iter().any(|r| r.method == *m)).collect();
    let mut variants: Vec<String> = Vec::new();
    for r in rows {
        if !variants.contains(&r.variant) {
            variants.push(r.variant.clone());
        }
    }
    let get = |v: &str, m: &str| rows.iter().find(|r| r.variant == v && r.method == m);
    match learner {
        None => {
            let _ = writeln!(md, "## Preset `{preset}`: {}\n", preset_about(preset));
        }
        Some(l) => {
            let _ = writeln!(
                md,
                "## Preset `{preset}`, learner `{l}`: every method's data (D_total, or D_env for those without \
                 imagination) trained with {l} instead of the method's own learner; {}\n",
                preset_about(preset)
            );
        }
    }
    let any_best = rows.iter().any(|r| r.reported_best);
    let rule_of = |best: bool| {
        if best { "its best evaluation's checkpoint re-evaluated with fresh episodes" } else { "its final evaluation" }
    };
    let by_rule = |best: bool| -> Vec<&str> {
        methods.iter().copied().filter(|m| rows.iter().any(|r| r.method == *m && r.reported_best == best)).collect()
    };
    let dara = if methods.contains(&"dara") {
        " The paper's DARA column is copied from the DARA paper (Liu et al. 2022), not a run of CDG's code."
    } else {
        ""
    };
    let last_title = format!("Mean of the last {LAST_EVALS} evaluations (steadier than the final one)");
    let mut tables: Vec<(String, RowScore)> = Vec::new();
    if any_best {
        let rules: Vec<String> = [true, false]
            .into_iter()
            .filter(|b| !by_rule(*b).is_empty())
            .map(|b| format!("{}: {}", by_rule(b).join(", "), rule_of(b)))
            .collect();
        let _ =
            writeln!(md, "Headline, as the paper reports: each method by its own rule — {}.{dara}\n", rules.join("; "));
        tables.push(("As the paper reports (headline)".into(), |r| (r.reported_mean, r.reported_std)));
        tables.push(("Final score (last evaluation)".into(), |r| (r.final_mean, r.final_std)));
    } else {
        let _ = writeln!(
            md,
            "Headline, as the paper reports: under this preset every method reports {}, so the final score is the \
             headline.{dara}\n",
            rule_of(false)
        );
        tables.push(("Final score (last evaluation; the headline)".into(), |r| (r.final_mean, r.final_std)));
    }
    tables.push((last_title, |r| (r.last_mean, r.last_std)));
    tables.push(("Best score (max over evaluations; optimistic)".into(), |r| (r.best_mean, r.best_std)));
    for (title, of_row) in &tables {
        let _ = writeln!(md, "### {title}\n");
        let _ = writeln!(md, "| variant | {} |", methods.join(" | "));
        let _ = writeln!(md, "|---|{}", "---|".repeat(methods.len()));
        for v in &variants {
            let cells_md: Vec<String> = methods
                .iter()
                .map(|m| match get(v, m) {
                    Some(r) => {
                        let (m, sd) = of_row(r);
                        let ours = fmt_ms(m, sd, r.seeds);
                        let paper = match (r.paper_mean, r.paper_std) {
                            (Some(p), Some(s)) => format!(" ({p:.1} ± {s:.1})"),
                            (Some(p), None) => format!(" ({p:.1})"),
                            _ => String::new(),
                        };
                        format!("{ours}{paper} [n={}]", r.seeds)
                    }
                    None => "–".into(),
                })
                .collect();
            let _ = writeln!(md, "| {v} | {} |", cells_md.join(" | "));
        }
        let _ = writeln!(md);
    }
    // Orderings: the paper's claim CARI ≥ ROMI ≥ CABI > BMIL, per variant, on the headline
    // score, the final one and the steadier mean of the last evaluations.
    let _ = writeln!(md, "### Ordering per variant (highest first)\n");
    let mut metrics: Vec<OrderingMetric> = Vec::new();
    if any_best {
        metrics.push(("as the paper reports".into(), |r| r.reported_mean, |c| c.reported()));
    }
    metrics.push(("final score".into(), |r| r.final_mean, |c| c.final_score));
    metrics.push((format!("mean of the last {LAST_EVALS} evaluations"), |r| r.last_mean, |c| c.last_score));
    for v in &variants {
        let _ = writeln!(md, "- {v}");
        let mut paper: Vec<(&str, f64)> = methods
            .iter()
            .filter(|m| get(v, m).is_some())
            .filter_map(|m| paper_score(v, m).map(|p| (*m, p.0)))
            .collect();
        if paper.len() >= 2 {
            paper.sort_by(|a, b| b.1.total_cmp(&a.1));
            let ps: Vec<String> = paper.iter().map(|(m, p)| format!("{m} {p:.1}")).collect();
            let _ = writeln!(md, "  - paper: {}", ps.join(" > "));
        }
        for (label, of_row, of_cell) in &metrics {
            let mut ms: Vec<(&str, f64)> = methods.iter().filter_map(|m| get(v, m).map(|r| (*m, of_row(r)))).collect();
            ms.sort_by(|a, b| b.1.total_cmp(&a.1));
            let s: Vec<String> = ms.iter().map(|(m, x)| format!("{m} {x:.1}")).collect();
            let _ = writeln!(md, "  - {label}: {}", s.join(" > "));
            // The paper's ordering of the same methods, and how far ours agrees with it.
            let mut paper: Vec<(&str, f64, f64)> =
                ms.iter().filter_map(|(m, x)| paper_score(v, m).map(|(p, _)| (*m, p, *x))).collect();
            if paper.len() >= 2 {
                paper.sort_by(|a, b| b.1.total_cmp(&a.1));
                let ours: Vec<f64> = paper.iter().map(|x| x.2).collect();
                let theirs: Vec<f64> = paper.iter().map(|x| x.1).collect();
                let tau = kendall_tau(&ours, &theirs).map_or("n/a".into(), |t| format!("{t:+.2}"));
                let _ = writeln!(md, "    - Kendall τ with the paper over these {}: {tau}", paper.len());
            }
            let score = |m: &str| ms.iter().find(|x| x.0 == m).map(|x| x.1);
            let claim: Vec<String> = [("cari", "romi", "≥"), ("romi", "cabi", "≥"), ("cabi", "bmil", ">")]
                .iter()
                .map(|(a, b, op)| match (score(a), score(b)) {
                    (Some(x), Some(y)) => {
                        let holds = |x: f64, y: f64| if *op == ">" { x > y } else { x >= y };
                        // Seeds share their data and models, so the per-seed comparison is paired.
                        // One pair says more than the means only when a method has seeds
                        // outside it (three ROMI seeds against CABI's first).
                        let paired = paired_seeds(cells, v, a, b, *of_cell);
                        let seeds_of = |m: &str| get(v, m).map_or(0, |r| r.seeds);
                        let news = paired.len() >= 2 || seeds_of(a).max(seeds_of(b)) > paired.len();
                        let per_seed = if paired.is_empty() || !news {
                            String::new()
                        } else {
                            let k = paired.iter().filter(|(x, y)| holds(*x, *y)).count();
                            format!("; in {k} of {} seeds", paired.len())
                        };
                        format!("{a} {op} {b}: {} ({x:.1} vs {y:.1}{per_seed})", if holds(x, y) { "yes" } else { "no" })
                    }
                    _ => format!("{a} {op} {b}: not run"),
                })
                .collect();
            let _ = writeln!(md, "    - the paper's claim CARI ≥ ROMI ≥ CABI > BMIL: {}", claim.join("; "));
        }
    }
    let _ = writeln!(md);
    let _ =
        writeln!(md, "### Time and cost per cell (mean over seeds; all stages a cell needs, shared ones included)\n");
    let _ = writeln!(md, "| variant | method | wall s | CPU s |\n|---|---|---|---|");
    for r in rows {
        let _ = writeln!(md, "| {} | {} | {:.0} | {:.0} |", r.variant, r.method, r.wall_s, r.cpu_s);
    }
    curves_against_paper(md, cells, &variants, &methods);
    let _ = writeln!(
        md,
        "\nPlots: `curves/<variant>{suffix}.png|svg` (mean ± std band over seeds, the paper's score of each method \
         dashed), `table1{suffix}.png|svg` (the headline score).\n"
    );
    robustness_section(md, cells, &variants, &methods, out, &suffix)?;
    several_sources_section(md, cells);
    let ab = plot::ablation(cells, out, &suffix)?;
    if !ab.is_empty() {
        let _ = write!(md, "### Rollout-horizon ablation (paper Figure 5: walker2d-medium)\n\n{ab}");
    }
    plot::curves(cells, &variants, &methods, out, &suffix)?;
    plot::bars(rows, &variants, &methods, out, &suffix)?;
    Ok(())
}

/// The first evaluation step at which `curve` reaches `level`, if it does.
pub fn first_reaching(curve: &[(u64, f64)], level: f64) -> Option<u64> {
    curve.iter().find(|(_, v)| *v >= level).map(|(s, _)| *s)
}

/// Per cell with a curve and a paper score: where its curve ends and the first evaluation at
/// which it reaches half the paper's score, so a long run shows whether it heads there.
fn curves_against_paper(md: &mut String, cells: &[Cell], variants: &[String], methods: &[&str]) {
    let mut lines = Vec::new();
    for v in variants {
        for m in methods {
            let Some((paper, _)) = paper_score(v, m) else { continue };
            let mut of: Vec<&Cell> = cells
                .iter()
                .filter(|c| &c.variant == v && c.method == *m && c.tag.is_none() && !c.curve.is_empty())
                .collect();
            of.sort_by_key(|c| c.seed);
            for c in of {
                let (last_step, last) = *c.curve.last().expect("non-empty");
                let half = first_reaching(&c.curve, paper / 2.0)
                    .map_or_else(|| "not reached".to_string(), |s| format!("step {s}"));
                lines.push(format!(
                    "| {v} | {m} | {} | {last_step} | {last:.1} | {:.1} | {paper:.1} | {half} |",
                    c.seed, c.best_score
                ));
            }
        }
    }
    if lines.is_empty() {
        return;
    }
    let _ = writeln!(
        md,
        "\n### Learning curves against the paper\n\nEach cell's curve: its last evaluation, its best, the paper's \
         score and the first evaluation at which it reached half of it.\n\n| variant | method | seed | steps | last \
         evaluation | best | paper | half the paper's first reached |\n|---|---|---|---|---|---|---|---|"
    );
    for l in lines {
        let _ = writeln!(md, "{l}");
    }
}

/// The bodies of the default robustness grid, in report order.
const ROBUSTNESS_BODIES: [&str; 3] = ["torso", "thigh", "all"];

/// A section's robustness table (cells with a robustness stage): per variant and method, the
/// score in the training dynamics and, per body, the mean over the grid's other mass factors
/// (the area under the robustness curve divided by its width, on the grid's points) and the
/// worst point; then the plots.
fn robustness_section(
    md: &mut String,
    cells: &[Cell],
    variants: &[String],
    methods: &[&str],
    out: &Path,
    suffix: &str,
) -> Result<()> {
    let with: Vec<&Cell> = cells.iter().filter(|c| c.tag.is_none() && !c.robustness.is_empty()).collect();
    if with.is_empty() {
        // No table, but a source set's cells still get their plots.
        return plot::robustness(cells, variants, methods, out, suffix);
    }
    let _ = writeln!(
        md,
        "### Robustness over unseen dynamics (the agent over a grid of body masses; mean over seeds)\n\n\
         `x1` is the training target's dynamics; per body, *mean* is the score averaged over the grid's other \
         factors of that body's mass and *worst* its lowest point.\n"
    );
    let head: Vec<String> = ROBUSTNESS_BODIES.iter().map(|b| format!("{b} mean | {b} worst")).collect();
    let _ = writeln!(md, "| variant | method | seeds | x1 | {} |", head.join(" | "));
    let _ = writeln!(md, "|---|---|---|---|{}", "---|---|".repeat(ROBUSTNESS_BODIES.len()));
    for v in variants {
        for m in methods {
            let cs: Vec<&&Cell> = with.iter().filter(|c| &c.variant == v && c.method == *m).collect();
            if cs.is_empty() {
                continue;
            }
            // Per seed, then averaged: each seed's mean over the factors, and its worst point.
            let per_seed = |f: &dyn Fn(&Cell) -> Option<f64>| -> String {
                let xs: Vec<f64> = cs.iter().filter_map(|c| f(c)).collect();
                if xs.is_empty() { "–".into() } else { format!("{:.1}", mean_std(&xs).0) }
            };
            let at = |c: &Cell, body: &str| -> Vec<f64> {
                c.robustness.iter().filter(|r| r.body == body).map(|r| r.normalized_score).collect()
            };
            let orig = per_seed(&|c| at(c, "original").first().copied());
            let cols: Vec<String> = ROBUSTNESS_BODIES
                .iter()
                .map(|b| {
                    let mean = per_seed(&|c| {
                        let xs = at(c, b);
                        (!xs.is_empty()).then(|| mean_std(&xs).0)
                    });
                    let worst = per_seed(&|c| at(c, b).into_iter().reduce(f64::min));
                    format!("{mean} | {worst}")
                })
                .collect();
            let _ = writeln!(md, "| {v} | {m} | {} | {orig} | {} |", cs.len(), cols.join(" | "));
        }
    }
    let _ = writeln!(
        md,
        "\nPlots: `robustness/<variant>-<body>{suffix}.png|svg` (score against the mass factor, one line per \
         method); every point of every cell is in `robustness.csv`.\n"
    );
    plot::robustness(cells, variants, methods, out, suffix)
}

/// Whether a robustness point's dynamics was among a multi-source cell's training dynamics:
/// the target's (`original`) or one named in its `src-<label>-<label>…` tag.
#[doc(hidden)]
pub fn trained_on(tag: &str, dynamics: &str) -> bool {
    dynamics == "original" || format!("{tag}-").contains(&format!("-{dynamics}-"))
}

/// The area under a piecewise-linear curve over its points' x range, divided by that width:
/// the curve's mean height, which an uneven grid does not tilt toward its denser end. One
/// point is its own value; none is `None`.
#[doc(hidden)]
pub fn area_per_width(points: &[(f64, f64)]) -> Option<f64> {
    let mut p = points.to_vec();
    p.sort_by(|a, b| a.0.total_cmp(&b.0));
    p.dedup_by(|a, b| a.0 == b.0);
    match p.as_slice() {
        [] => None,
        [(_, y)] => Some(*y),
        [first, .., last] => {
            let area: f64 = p.windows(2).map(|w| (w[1].0 - w[0].0) * (w[0].1 + w[1].1) / 2.0).sum();
            Some(area / (last.0 - first.0))
        }
    }
}

/// The held-out view of cells trained on several source dynamics (`source.shifts`, issue 27):
/// per source set, variant and method, the torso curve point by point (a `*` marks the
/// dynamics the cell trained on, the rest are held out), the whole curve's area divided by its
/// width (trapezoids over the grid's factors, so an uneven grid does not weight its dense end)
/// and the mean over the held-out points alone; both as mean ± std over seeds.
#[doc(hidden)]
pub fn several_sources_section(md: &mut String, cells: &[Cell]) {
    let with: Vec<&Cell> = cells
        .iter()
        .filter(|c| c.tag.as_deref().is_some_and(|t| t.starts_with("src-")) && !c.robustness.is_empty())
        .collect();
    if with.is_empty() {
        return;
    }
    let mut factors: Vec<f64> =
        with.iter().flat_map(|c| c.robustness.iter().filter(|r| r.body == "torso").map(|r| r.factor)).collect();
    factors.push(1.0);
    factors.sort_by(f64::total_cmp);
    factors.dedup();
    let mut tags: Vec<&str> = with.iter().filter_map(|c| c.tag.as_deref()).collect();
    tags.sort_unstable();
    tags.dedup();
    let _ = writeln!(
        md,
        "### Several source dynamics: held-out torso masses (mean over seeds)\n\n\
         Cells trained on the target's 10 % and several source shifts (`source.shifts`), scored over the \
         torso-mass grid. `*` marks a dynamics the cell trained on; every other point is held out. *curve* \
         is the area under the whole torso curve divided by its width (trapezoids over the factors), \
         *held-out* the mean over the unmarked points; both per seed, then mean ± std over seeds. Plots: \
         `robustness/<variant>-<body>@<sources>.png|svg`, the trained dynamics dashed.\n"
    );
    let head: Vec<String> = factors.iter().map(|f| format!("x{f}")).collect();
    let _ = writeln!(md, "| sources | variant | method | seeds | curve | held-out | {} |", head.join(" | "));
    let _ = writeln!(md, "|---|---|---|---|---|---|{}", "---|".repeat(factors.len()));
    let mut variants: Vec<&str> = with.iter().map(|c| c.variant.as_str()).collect();
    variants.sort_unstable();
    variants.dedup();
    // Report order for the study's methods, then any other.
    let mut methods: Vec<&str> = with.iter().map(|c| c.method.as_str()).collect();
    methods.sort_by_key(|m| (METHODS.iter().position(|x| x == m).unwrap_or(usize::MAX), *m));
    methods.dedup();
    for tag in &tags {
        for v in &variants {
            for m in &methods {
                let cs: Vec<&&Cell> = with
                    .iter()
                    .filter(|c| c.tag.as_deref() == Some(*tag) && c.variant == *v && c.method == *m)
                    .collect();
                if cs.is_empty() {
                    continue;
                }
                // (factor, dynamics label, score) of a cell's torso curve, the original point as x1.
                let curve = |c: &Cell| -> Vec<(f64, String, f64)> {
                    c.robustness
                        .iter()
                        .filter(|r| r.body == "torso" || r.body == "original")
                        .map(|r| {
                            (if r.body == "original" { 1.0 } else { r.factor }, r.dynamics.clone(), r.normalized_score)
                        })
                        .collect()
                };
                // A per-seed value over the cells' seeds: the bare mean for a point column,
                // mean ± std (`fmt_ms`) for the summaries.
                let over_seeds = |f: &dyn Fn(&Cell) -> Option<f64>, spread: bool| -> String {
                    let xs: Vec<f64> = cs.iter().filter_map(|c| f(c)).collect();
                    match (xs.is_empty(), mean_std(&xs)) {
                        (true, _) => "–".into(),
                        (false, (m, sd)) if spread => fmt_ms(m, sd, xs.len()),
                        (false, (m, _)) => format!("{m:.1}"),
                    }
                };
                let whole = over_seeds(
                    &|c| {
                        let xs: Vec<(f64, f64)> = curve(c).into_iter().map(|p| (p.0, p.2)).collect();
                        area_per_width(&xs)
                    },
                    true,
                );
                let held = over_seeds(
                    &|c| {
                        let xs: Vec<f64> =
                            curve(c).into_iter().filter(|p| !trained_on(tag, &p.1)).map(|p| p.2).collect();
                        (!xs.is_empty()).then(|| mean_std(&xs).0)
                    },
                    true,
                );
                let points: Vec<String> = factors
                    .iter()
                    .map(|f| {
                        let score = over_seeds(&|c| curve(c).into_iter().find(|p| p.0 == *f).map(|p| p.2), false);
                        let trained = cs.iter().any(|c| curve(c).iter().any(|p| p.0 == *f && trained_on(tag, &p.1)));
                        if trained { format!("{score}*") } else { score }
                    })
                    .collect();
                let sources = tag.trim_start_matches("src-");
                let _ = writeln!(
                    md,
                    "| {sources} | {v} | {m} | {} | {whole} | {held} | {} |",
                    cs.len(),
                    points.join(" | ")
                );
            }
        }
    }
    let _ = writeln!(md);
}

/// Where the table's cells were read, so a reader can tell checked numbers from imported ones:
/// e.g. "Of these 33 cells, 13 were read from their run dirs here, 20 were imported …". Empty
/// when every cell comes from a run dir (nothing to qualify).
#[doc(hidden)]
pub fn provenance_sentence(cells: &[Cell]) -> String {
    let from = |s: Source| cells.iter().filter(|c| c.source == s).count();
    let (run, recorded, imported) = (from(Source::Run), from(Source::Record), from(Source::Imported));
    if recorded + imported == 0 {
        return String::new();
    }
    let parts: Vec<String> = [
        (run, "were read from their run dirs here (every stage's manifest)"),
        (
            recorded,
            "come from `results/` records (run dir not here; scores, curve and the manifests of every stage, \
             checked against the inputs here)",
        ),
        (
            imported,
            "were imported without manifests, unchecked (their `record.json` says from where; `cells.csv` has a \
             `source` column)",
        ),
    ]
    .into_iter()
    .filter(|(n, _)| *n > 0)
    .map(|(n, what)| format!("{n} {what}"))
    .collect();
    let list = match parts.as_slice() {
        [a] => a.clone(),
        [a, b] => format!("{a} and {b}"),
        [a, b, c] => format!("{a}, {b} and {c}"),
        _ => unreachable!("at most three sources"),
    };
    format!("Of these {} cells, {list}.\n", cells.len())
}
