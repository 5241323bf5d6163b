//! `cari study`: the grid env variant × method × seed at a profile (and, where asked, × rollout
//! horizon and × learner: [`GroupCell`]). Every cell is a cached pipeline, so an interrupted
//! study resumes and a finished one costs nothing to rerun. Cells run as child `cari pipeline`
//! processes (so each stage's CPU time is its own), grouped by (variant, seed): a group runs
//! its cells in order, sharing the data and model stages, and
//! `jobs` cells run at once, each job in a group of its own while one is free (see [`Claims`]).
//! Each cell's log is appended to `<cell>/<method>/pipeline.log` (another learner's cell:
//! `pipeline-<learner>.log`, see [`log_name`]).

use super::config::{ConfigRequest, resolve};
use super::graph::{self, Task};
use super::record::{self, Verdict};
use super::{MANIFEST, Status, read_manifest, stages::resumed_epoch, stages::resumed_step};
use crate::error::{Error, Result};
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::Ordering;

/// What to run.
#[derive(Debug, Clone)]
pub struct StudyPlan {
    /// Env variants (`hopper-medium`, …).
    pub variants: Vec<String>,
    /// Methods, in run order within a group.
    pub methods: Vec<String>,
    /// Seeds.
    pub seeds: Vec<u64>,
    /// Profile.
    pub profile: String,
    /// Config dir.
    pub config_dir: PathBuf,
    /// `--set` overrides for every cell.
    pub overrides: Vec<String>,
    /// Groups run at once.
    pub jobs: usize,
    /// Threads per cell.
    pub threads: usize,
    /// Where finished cells are recorded (`results/`, see [`super::record`]); `None` records
    /// nothing and skips nothing on a record's account.
    pub results: Option<PathBuf>,
    /// Fidelity preset of every cell (`None`: paper-text, the base layers alone).
    pub fidelity: Option<String>,
    /// Learners every method's D_total is trained with (`--learners bcq,td3bc,iql`); empty:
    /// each method's own. A learner that is the method's own is its own cell.
    pub learners: Vec<String>,
    /// Rollout horizons every method imagines with (`--horizons 1,3,5`, the paper's Figure 5):
    /// each its own cell, tagged `h<N>`, sharing the group's data and model fits; empty: the
    /// method's configured horizon, untagged.
    pub horizons: Vec<usize>,
    /// `--plan --scale-from PROFILE`: cost the stages never measured at `profile` from the same
    /// stages measured at this one, scaled by the work each does ([`scale_measured`]), so a
    /// profile that has not run yet (`long`, `paper`) is costed from one that has.
    pub scale_from: Option<String>,
}

/// One cell of a (variant, seed) group: a method, the learner trained on its D_total and the
/// rollout horizon it imagines with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GroupCell<'a> {
    /// The method (`pipelines/methods/<method>.toml`).
    pub method: &'a str,
    /// Another learner than the method's own (`--learners`), trained in `train-<learner>/`.
    pub learner: Option<&'a str>,
    /// A horizon of `--horizons`: the cell's stages live in `<method>@h<N>/`.
    pub horizon: Option<usize>,
}

impl GroupCell<'_> {
    /// The `--set` overrides that make a method's cell this one: what [`StudyPlan::cell_config`]
    /// adds to the study's own, and what the child `cari pipeline` is given (the learner as
    /// `--learner`, the same key).
    pub fn overrides(&self) -> Vec<String> {
        let mut o: Vec<String> = self.learner.iter().map(|l| format!("train.learner={l:?}")).collect();
        o.extend(self.horizon_sets());
        o
    }

    /// The `--set`s of its horizon: `imagine.horizon` and the `run_tag` its dirs carry.
    fn horizon_sets(&self) -> Vec<String> {
        match (self.horizon, self.tag()) {
            (Some(h), Some(tag)) => vec![format!("imagine.horizon={h}"), format!("run_tag={tag:?}")],
            _ => Vec::new(),
        }
    }

    /// Its run tag, `h3` for a horizon's cell.
    fn tag(&self) -> Option<String> {
        self.horizon.map(|h| format!("h{h}"))
    }

    /// The method as a plan names the cell: `romi`, or `romi@h3` for a horizon's.
    pub fn label(&self) -> String {
        match self.tag() {
            Some(tag) => format!("{}@{tag}", self.method),
            None => self.method.to_string(),
        }
    }
}

impl StudyPlan {
    /// The resolved config of one cell.
    #[doc(hidden)]
    pub fn cell_config(&self, variant: &str, cell: &GroupCell, seed: u64) -> Result<super::config::PipelineConfig> {
        let mut overrides = self.overrides.clone();
        overrides.extend(cell.overrides());
        let req = ConfigRequest {
            dir: self.config_dir.clone(),
            env: variant.to_string(),
            profile: self.profile.clone(),
            method: cell.method.to_string(),
            seed,
            overrides,
            fidelity: self.fidelity.clone(),
        };
        Ok(resolve(&req)?.0)
    }

    /// The cells of one (variant, seed) group, in run order: each method, at each horizon of
    /// `--horizons` (or its own), with each learner of `--learners` (or its own alone).
    pub fn group_cells(&self) -> Vec<GroupCell<'_>> {
        let horizons: Vec<Option<usize>> =
            if self.horizons.is_empty() { vec![None] } else { self.horizons.iter().copied().map(Some).collect() };
        let learners: Vec<Option<&str>> = if self.learners.is_empty() {
            vec![None]
        } else {
            self.learners.iter().map(|l| Some(l.as_str())).collect()
        };
        let mut out = Vec::new();
        for m in &self.methods {
            for &horizon in &horizons {
                for &learner in &learners {
                    out.push(GroupCell { method: m, learner, horizon });
                }
            }
        }
        out
    }

    /// What a group's cells are made of, for messages: `methods x learners`, with
    /// `x horizons` between when `--horizons` is given.
    pub fn cells_shape(&self) -> &'static str {
        if self.horizons.is_empty() { "methods x learners" } else { "methods x horizons x learners" }
    }

    /// Refuses what the grid cannot run, before any cell starts: a learner the registry does
    /// not know (naming those it does), and with `--horizons` a method that imagines no
    /// rollouts, or a `--set` of the keys a horizon's cell sets itself.
    pub fn check(&self) -> Result<()> {
        for l in &self.learners {
            crate::agents::learner::registered(l)?;
        }
        if self.horizons.is_empty() {
            return Ok(());
        }
        for o in &self.overrides {
            let key = o.split('=').next().unwrap_or_default().trim();
            if key == "run_tag" || key.starts_with("imagine.horizon") {
                return Err(Error::Invalid(format!(
                    "--horizons sets `imagine.horizon` and `run_tag` of each cell itself; drop `--set {o}`"
                )));
            }
        }
        for v in &self.variants {
            for m in &self.methods {
                let cfg = self.cell_config(v, &GroupCell { method: m, learner: None, horizon: None }, 0)?;
                if cfg.imagine.is_none() {
                    return Err(Error::Invalid(format!(
                        "--horizons: method `{m}` imagines no rollouts (pipelines/methods/{m}.toml has no \
                         `[imagine]`), so it has no horizon to vary; give --methods of those that do \
                         (romi, cari, fomi, cabi, bmil)"
                    )));
                }
            }
        }
        Ok(())
    }

    /// The stage dir name of a cell's method (`cari`, `cari+cdg`, `cari+cdg@h3`), for its log
    /// when its config cannot be resolved.
    fn method_dir(&self, cell: &GroupCell) -> String {
        let tag = cell.tag().map(|t| format!("@{t}")).unwrap_or_default();
        format!("{}{}{tag}", cell.method, self.preset_suffix())
    }

    /// What the preset adds to a method's stage dir: `+cdg`, or nothing for paper-text.
    fn preset_suffix(&self) -> String {
        match self.fidelity.as_deref() {
            Some(f) if f != super::config::PAPER_TEXT => format!("+{f}"),
            _ => String::new(),
        }
    }

    /// The record standing in for a cell whose train stage is not in the runs dir: a current
    /// one, or one imported without a chain. With the train stage here the cell's pipeline
    /// decides (it is up to date in a fraction of a second, or it reruns what changed), and
    /// a stale record is replaced when the cell finishes.
    fn standing_record(&self, cfg: &super::config::PipelineConfig) -> Option<(PathBuf, Verdict)> {
        let results = self.results.as_ref()?;
        let (method_dir, train_dir) = (cfg.method_dir(), cfg.train_dir_name());
        if graph::cell_dir(cfg).join(&method_dir).join(&train_dir).join(MANIFEST).is_file() {
            return None;
        }
        let dir = record::record_dir(results, &self.profile, &cfg_variant(cfg), cfg.seed, &method_dir, &train_dir);
        let rec = record::read(&dir).ok()?;
        match record::verdict(&rec, cfg) {
            Ok(v @ (Verdict::Current | Verdict::Imported)) => Some((dir, v)),
            Ok(Verdict::Stale(why)) => {
                tracing::info!("{}: stale ({why}); the cell reruns", dir.display());
                None
            }
            Err(e) => {
                tracing::warn!("{}: cannot check it ({e}); the cell reruns", dir.display());
                None
            }
        }
    }
}

/// A cell's name in logs and plans: `<variant>/<method dir>[/train-<learner>]/seed<k>`.
fn cell_name(variant: &str, method_dir: &str, train_dir: &str, seed: u64) -> String {
    if train_dir == "train" {
        format!("{variant}/{method_dir}/seed{seed}")
    } else {
        format!("{variant}/{method_dir}/{train_dir}/seed{seed}")
    }
}

/// `<env>-<level>` of a resolved cell.
fn cfg_variant(cfg: &super::config::PipelineConfig) -> String {
    format!("{}-{}", cfg.env.as_str(), cfg.level.as_str())
}

/// One cell's outcome.
#[derive(Debug, Clone)]
pub struct CellOutcome {
    /// `<variant>/<method>/seed<k>`.
    pub cell: String,
    /// Exit success.
    pub ok: bool,
    /// Wall seconds.
    pub wall_s: f64,
    /// Where its log went.
    pub log: PathBuf,
}

/// Runs the grid; returns every cell's outcome (failed cells do not stop the others).
pub fn run(plan: &StudyPlan, runs_dir: &Path) -> Result<Vec<CellOutcome>> {
    let exe =
        std::env::current_exe().map_err(|e| Error::Invalid(format!("study: cannot find the cari binary: {e}")))?;
    let groups: Vec<(String, u64)> =
        plan.seeds.iter().flat_map(|s| plan.variants.iter().map(move |v| (v.clone(), *s))).collect();
    let cells_per_group = plan.group_cells().len();
    let claims = Mutex::new(Claims::new(groups.len(), cells_per_group));
    let done = Mutex::new(Vec::new());
    // What is left, from the same costing as `--plan` (a few seconds of hashing): the one line
    // that tells a user of a multi-hour study how far it is. Its time, as f64 bits, is what the
    // costing after each cell is weighed against.
    let t = std::time::Instant::now();
    if let Some(l) = left(plan, runs_dir) {
        tracing::info!(
            "study: {} cells, {} up to date, ~{} of measured stages left (`--plan` lists them)",
            l.cells,
            l.up_to_date,
            core_time(l.cpu_s)
        );
    }
    let left_took = std::sync::atomic::AtomicU64::new(t.elapsed().as_secs_f64().to_bits());
    let total = groups.len() * cells_per_group;
    let pb = crate::progress::bar(total as u64, "study");
    std::thread::scope(|sc| {
        for _ in 0..plan.jobs.max(1) {
            sc.spawn(|| {
                let group_cells = plan.group_cells();
                loop {
                    let Some((g, c)) = claims.lock().expect("lock").claim() else { break };
                    let (variant, seed) = &groups[g];
                    let cell = group_cells[c];
                    let (m, learner) = (cell.method, cell.learner);
                    {
                        let cfg = plan.cell_config(variant, &cell, *seed).ok();
                        let method_dir = cfg.as_ref().map_or_else(|| plan.method_dir(&cell), |c| c.method_dir());
                        let train_dir =
                            cfg.as_ref().map_or_else(|| super::config::train_dir_of(learner), |c| c.train_dir_name());
                        let dir =
                            runs_dir.join(variant).join(&plan.profile).join(format!("seed{seed}")).join(&method_dir);
                        let log = dir.join(log_name(&train_dir));
                        let cell_name = cell_name(variant, &method_dir, &train_dir, *seed);
                        if let Some((rdir, v)) = cfg.as_ref().and_then(|c| plan.standing_record(c)) {
                            let mut d = done.lock().expect("lock");
                            let k = d.len() + 1;
                            let how = if v == Verdict::Imported { "imported, unchecked" } else { "current" };
                            tracing::info!(
                                "study: {cell_name} recorded in {} ({how}), skipped ({k}/{total})",
                                rdir.display()
                            );
                            pb.inc(1);
                            d.push(CellOutcome { cell: cell_name, ok: true, wall_s: 0.0, log });
                            drop(d);
                            claims.lock().expect("lock").release(g);
                            continue;
                        }
                        let _ = std::fs::create_dir_all(&dir);
                        let t0 = std::time::Instant::now();
                        let mut cmd = std::process::Command::new(&exe);
                        cmd.args(["--threads", &plan.threads.to_string(), "pipeline", "--env", variant, "--method", m])
                            .args(["--profile", &plan.profile, "--seed", &seed.to_string()])
                            .arg("--config-dir")
                            .arg(&plan.config_dir)
                            .env("NO_COLOR", "1");
                        if let Some(f) = &plan.fidelity {
                            cmd.args(["--fidelity", f]);
                        }
                        if let Some(l) = learner {
                            cmd.args(["--learner", l]);
                        }
                        for o in plan.overrides.iter().chain(&cell.horizon_sets()) {
                            cmd.args(["--set", o]);
                        }
                        die_with_parent(&mut cmd);
                        // Appended: an earlier attempt's log (the run that did the work) survives a
                        // rerun that finds everything cached.
                        let opened =
                            std::fs::OpenOptions::new().create(true).append(true).open(&log).and_then(|mut f| {
                                use std::io::Write;
                                writeln!(f, "---- cari study: {cell_name} (study pid {}) ----", std::process::id())?;
                                Ok(f)
                            });
                        let ok = match opened {
                            Ok(f) => {
                                let f2 = f.try_clone().expect("log handle");
                                cmd.stdout(f).stderr(f2).status().map(|s| s.success()).unwrap_or(false)
                            }
                            Err(_) => false,
                        };
                        let cell = cell_name;
                        let wall_s = t0.elapsed().as_secs_f64();
                        // The few kilobytes of the cell that outlive its run dir (`results/`).
                        let mut ok = ok;
                        if ok && let (Some(results), Some(cfg)) = (&plan.results, &cfg) {
                            let seed_dir = graph::cell_dir(cfg);
                            let (md, td) = (cfg.method_dir(), cfg.train_dir_name());
                            match record::write(results, &plan.profile, variant, *seed, &seed_dir, &md, &td) {
                                Ok(r) => tracing::debug!("study: {cell} recorded in {}", r.display()),
                                Err(e) => {
                                    tracing::error!("study: {cell} finished but its record failed: {e}");
                                    ok = false;
                                }
                            }
                        }
                        // What is left, costed before taking the lock (a few seconds of hashing on a
                        // big grid), and only after cells that took ten times that: a rerun of a
                        // finished study, whose cells take a fraction of a second, stays that fast.
                        let mut rest = String::new();
                        if wall_s >= 10.0 * f64::from_bits(left_took.load(Ordering::SeqCst)) {
                            let t = std::time::Instant::now();
                            if let Some(l) = left(plan, runs_dir) {
                                rest = format!("; ~{} of measured stages left", core_time(l.cpu_s));
                            }
                            left_took.store(t.elapsed().as_secs_f64().to_bits(), Ordering::SeqCst);
                        }
                        let mut d = done.lock().expect("lock");
                        let k = d.len() + 1;
                        if ok {
                            tracing::info!("study: {cell} done in {wall_s:.0} s ({k}/{total}{rest})");
                        } else {
                            tracing::error!(
                                "study: {cell} failed after {wall_s:.0} s ({k}/{total}; log: {})",
                                log.display()
                            );
                        }
                        pb.inc(1);
                        d.push(CellOutcome { cell, ok, wall_s, log });
                        drop(d);
                        claims.lock().expect("lock").release(g);
                    }
                }
            });
        }
    });
    pb.finish_and_clear();
    let mut out = done.into_inner().expect("lock");
    out.sort_by(|a, b| a.cell.cmp(&b.cell));
    Ok(out)
}

/// A cell's log in its method dir: `pipeline.log` for the method's own learner, and
/// `pipeline-<learner>.log` for another learner's cell (`train-td3bc`), which may run at the
/// same time as the method's own now that jobs share a group. (The Slurm script runs a group's
/// cells in sequence and logs them all to `pipeline.log`, each under a header line.)
pub fn log_name(train_dir: &str) -> String {
    match train_dir.strip_prefix("train-") {
        Some(learner) => format!("pipeline-{learner}.log"),
        None => "pipeline.log".into(),
    }
}

/// Which cell a free job runs next. Cells are (group, index in the group's method order); a
/// group's cells run in that order. A job takes the next cell of the first group that no job
/// is working in, so with as many groups as jobs each job works through a group of its own (the
/// group's cells in sequence, reusing its datasets and models as they are made); when every
/// group with cells left is busy — fewer (variant, seed) groups than jobs, e.g. a one-seed
/// study — it joins one, and the two cells share its stages through the stage locks (a cell
/// that needs a stage another is making waits for it and then finds it up to date).
#[derive(Debug)]
pub struct Claims {
    /// Per group: the index of its next unclaimed cell, and how many of its cells are running.
    groups: Vec<(usize, usize)>,
    cells_per_group: usize,
}

impl Claims {
    /// `groups` groups of `cells_per_group` cells each, none claimed.
    pub fn new(groups: usize, cells_per_group: usize) -> Self {
        Self { groups: vec![(0, 0); groups], cells_per_group }
    }

    /// The next cell to run, `None` when every cell is claimed.
    pub fn claim(&mut self) -> Option<(usize, usize)> {
        let open = |(next, _): &(usize, usize)| *next < self.cells_per_group;
        let g = self.groups.iter().position(|x| open(x) && x.1 == 0).or_else(|| self.groups.iter().position(open))?;
        let (next, running) = &mut self.groups[g];
        *next += 1;
        *running += 1;
        Some((g, *next - 1))
    }

    /// A claimed cell of group `g` has finished.
    pub fn release(&mut self, g: usize) {
        self.groups[g].1 = self.groups[g].1.saturating_sub(1);
    }
}

/// Stopping a study (Ctrl-C, `kill`) stops the cell it is running too, instead of leaving it
/// to finish as an orphan that still holds a core. The child gets SIGTERM when the thread that
/// started it exits; a killed stage leaves no output (stages write to a temp dir and rename).
fn die_with_parent(cmd: &mut std::process::Command) {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        // SAFETY: prctl is async-signal-safe and touches only the child's own attributes.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = cmd;
}

/// A Slurm array job for the study (DESIGN.md §12: scale-out goes through an existing engine):
/// one array task per (variant, seed) group, running the group's methods in order through the
/// same `cari pipeline` child commands as [`run`], so methods share data and model stages and
/// every cell stays cached (resubmitting reruns only what is missing); with `plan.results` each
/// finished cell leaves its record there too. `exe`, `workdir`, the runs dir and the results dir
/// must be on storage the nodes share.
pub fn slurm_script(plan: &StudyPlan, exe: &Path, workdir: &Path, runs_dir: &Path) -> String {
    let q = |s: &str| format!("'{}'", s.replace('\'', r"'\''"));
    let groups: Vec<String> =
        plan.seeds.iter().flat_map(|s| plan.variants.iter().map(move |v| q(&format!("{v} {s}")))).collect();
    // A cell: its method, the learner of `--learners` and the horizon of `--horizons`, `-` for
    // the method's own ("romi td3bc -", "cari - 3").
    let methods: Vec<String> = plan
        .group_cells()
        .into_iter()
        .map(|c| {
            let h = c.horizon.map_or_else(|| "-".to_string(), |h| h.to_string());
            q(&format!("{} {} {h}", c.method, c.learner.unwrap_or("-")))
        })
        .collect();
    let sets: String = plan.overrides.iter().map(|o| format!(" --set {}", q(o))).collect();
    let runs = q(&runs_dir.display().to_string());
    // Each task records its finished cells like the study does (`cari pipeline --results`).
    let record: String =
        plan.results.as_ref().map(|r| format!(" --results {}", q(&r.display().to_string()))).unwrap_or_default();
    let profile = q(&plan.profile);
    let fidelity = plan.fidelity.as_deref().map(|f| format!(" --fidelity {}", q(f))).unwrap_or_default();
    let method_suffix = q(&plan.preset_suffix());
    format!(
        r#"#!/bin/bash
#SBATCH --job-name=cari-{name}
#SBATCH --array=0-{last}
#SBATCH --cpus-per-task={threads}
#SBATCH --output={runs_raw}/slurm-%A_%a.out
# A task preempted or lost with its node is requeued; its cells resume where they stopped.
#SBATCH --requeue
#SBATCH --open-mode=append
# Written by `cari study --slurm`: {n} (variant, seed) groups x {m} cells ({shape}) at profile `{name}`.
# Submit with `sbatch <this file>` (add --partition/--time/--gres lines for your cluster above),
# then `cari report --profile {name}` once the tasks are done. Cells are cached: resubmitting
# after a failure or a time limit reruns only what is missing, and train stages resume.
set -uo pipefail
cd {workdir}
TASKS=({groups})
METHODS=({methods})
read -r VARIANT SEED <<< "${{TASKS[${{SLURM_ARRAY_TASK_ID:?run under sbatch or set SLURM_ARRAY_TASK_ID}}]}}"
status=0
for CELL in "${{METHODS[@]}}"; do
  read -r M L H <<< "$CELL"
  ARGS=()
  TAG=
  NAME="$M"
  if [ "$H" != - ]; then ARGS+=(--set "imagine.horizon=$H" --set "run_tag=\"h$H\""); TAG="@h$H"; NAME="$M$TAG"; fi
  if [ "$L" != - ]; then ARGS+=(--learner "$L"); NAME="$NAME/train-$L"; fi
  dir={runs}/"$VARIANT"/{profile}/seed"$SEED"/"$M"{method_suffix}"$TAG"
  mkdir -p "$dir"
  echo "---- slurm task ${{SLURM_ARRAY_TASK_ID}}: $VARIANT/$NAME/seed$SEED ----" >> "$dir/pipeline.log"
  if {exe} --threads {threads} pipeline --env "$VARIANT" --method "$M" --profile {profile} --seed "$SEED" ${{ARGS[@]+"${{ARGS[@]}}"}} --config-dir {config}{fidelity}{sets}{record} >> "$dir/pipeline.log" 2>&1; then
    echo "done: $VARIANT/$NAME/seed$SEED"
  else
    echo "failed: $VARIANT/$NAME/seed$SEED (log: $dir/pipeline.log)"; status=1
  fi
done
exit $status
"#,
        name = plan.profile,
        last = groups.len().saturating_sub(1),
        threads = plan.threads.max(1),
        runs_raw = runs_dir.display(),
        n = groups.len(),
        m = plan.group_cells().len(),
        shape = plan.cells_shape(),
        workdir = q(&workdir.display().to_string()),
        groups = groups.join(" "),
        methods = methods.join(" "),
        exe = q(&exe.display().to_string()),
        config = q(&plan.config_dir.display().to_string()),
    )
}

/// A stage that a study cell would run, and what it should cost.
#[derive(Debug, Clone)]
pub struct PendingStage {
    /// Stage dir relative to the seed dir: `mix`, `cari/train`.
    pub rel: String,
    /// Why it would run.
    pub why: String,
    /// CPU seconds it should take: the median of the same stage measured at this profile in any
    /// cell (same robot first, this machine kind's runs first), scaled by what an interrupted
    /// stage has left (a train or CVAE stage its steps, a fit the epochs the measured fits
    /// took). `None` when no cell has run it yet.
    pub est_cpu_s: Option<f64>,
    /// Set when `est_cpu_s` comes from another profile's measurements (`--scale-from`).
    pub scaled: Option<Scaled>,
    /// `est_cpu_s` comes from runs on other machines only: no manifest of the stage names this
    /// host's CPU ([`super::host_cpu`]; manifests before 2026-12-25 name none). Costs measured
    /// here are preferred, since the same stage takes 1.4x longer on one EPYC kind than the other.
    pub elsewhere: bool,
}

/// How a never-measured stage was costed from another profile (`--scale-from`).
#[derive(Debug, Clone, PartialEq)]
pub struct Scaled {
    /// The profile whose measurements were scaled.
    pub from: String,
    /// The measured fits stopped at their profile's epoch cap, below this one's: with early
    /// stopping this fit may run longer than the estimate (counted at the measured epochs).
    pub lower_bound: bool,
}

/// One cell of `cari study --plan`.
#[derive(Debug, Clone)]
pub struct CellPlan {
    /// `<variant>/<method>/seed<k>`.
    pub cell: String,
    /// What would run for it. A stage shared within a (variant, seed) group (data, models) is
    /// listed under the first method that needs it, as the study runs it once.
    pub pending: Vec<PendingStage>,
    /// The `results/` record that stands in for the cell, when one does (nothing pending).
    pub recorded: Option<PathBuf>,
    /// CPU seconds of the pending stages that were never measured, from the recorded cells of
    /// this variant and method (imported ones too, which lack their stages' manifests): their
    /// median whole-cell cost less what this cell's other stages took or should take. `None`
    /// without such stages or records.
    pub unmeasured_cpu_s: Option<f64>,
}

/// How far a study is, in one line's numbers.
#[derive(Debug, Clone, Copy)]
pub struct Left {
    /// Cells in the grid.
    pub cells: usize,
    /// Cells with nothing left to run.
    pub up_to_date: usize,
    /// CPU seconds of the stages left that have been measured somewhere ([`plan_cells`]).
    pub cpu_s: f64,
}

/// What `cari study --plan` prints: one line per cell, then the totals a user plans sessions
/// with (writing to a `String` cannot fail).
pub fn plan_text(cells: &[CellPlan], plan: &StudyPlan) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let hours = |s: f64| s / 3600.0;
    let cost = core_time;
    let (mut total, mut unmeasured, mut runs) = (0.0, 0usize, 0usize);
    let (mut scaled, mut at_least) = (0usize, 0usize);
    // Stages costed at all, and those of them costed from other machines' runs only.
    let (mut costed_runs, mut elsewhere) = (0usize, 0usize);
    // The total again with each cell that has never-measured stages counted at least at what
    // its recorded siblings took whole.
    let (mut with_cells, mut fallback_cells) = (0.0, 0usize);
    let done = cells.iter().filter(|c| c.pending.is_empty()).count();
    let _ = writeln!(
        out,
        "study plan ({}, preset {}): {} variants x {} methods{}{} x {} seeds = {} cells, {done} up to date{}",
        plan.profile,
        plan.fidelity.as_deref().unwrap_or(super::config::PAPER_TEXT),
        plan.variants.len(),
        plan.methods.len(),
        match plan.horizons.len() {
            0 => String::new(),
            n => format!(" x {n} horizons"),
        },
        match plan.learners.len() {
            0 => String::new(),
            n => format!(" x {n} learners"),
        },
        plan.seeds.len(),
        cells.len(),
        match cells.iter().filter(|c| c.recorded.is_some()).count() {
            0 => String::new(),
            n => format!(" ({n} from records)"),
        }
    );
    for c in cells {
        if let Some(r) = &c.recorded {
            let _ = writeln!(out, "  {:<36} recorded in {}", c.cell, r.display());
            continue;
        }
        if c.pending.is_empty() {
            let _ = writeln!(out, "  {:<36} up to date", c.cell);
            continue;
        }
        let est: f64 = c.pending.iter().filter_map(|p| p.est_cpu_s).sum();
        // "no output yet" / "after <upstream>" is the common case; name only the reasons worth reading.
        let stages: Vec<String> = c
            .pending
            .iter()
            .map(|p| {
                let from = p
                    .scaled
                    .as_ref()
                    .map(|s| format!("{}scaled from `{}`", if s.lower_bound { "at least; " } else { "" }, s.from));
                let why = (p.why.starts_with("changed") || p.why.starts_with("resumes")).then_some(p.why.clone());
                match [why, from].into_iter().flatten().collect::<Vec<_>>() {
                    v if v.is_empty() => p.rel.clone(),
                    v => format!("{} ({})", p.rel, v.join("; ")),
                }
            })
            .collect();
        let never = c.pending.iter().filter(|p| p.est_cpu_s.is_none()).count();
        // Recorded siblings that took less whole than this cell's measured stages (other seeds
        // stop their fits earlier, or the stages were measured on another robot) say nothing
        // about the rest: "~0" would read as "free", so such a cell is not costed at all, in
        // its line or in the totals.
        let costed = c.unmeasured_cpu_s.filter(|u| *u >= UNCOSTED_BELOW_S);
        let stages_word = if never == 1 { "stage" } else { "stages" };
        let note = match (c.unmeasured_cpu_s, costed) {
            (_, Some(u)) => format!(" (+ ~{} for {never} never-measured {stages_word}, from recorded cells)", cost(u)),
            (Some(_), None) => {
                format!(" (+ ? for {never} never-measured {stages_word}: the recorded cells took no more whole)")
            }
            // No recorded sibling to cost them from: say so, or the line reads "~0", i.e. free.
            (None, None) if never > 0 => format!(" (+ ? for {never} never-measured {stages_word})"),
            (None, None) => String::new(),
        };
        let _ = writeln!(out, "  {:<36} ~{}{note}: {}", c.cell, cost(est), stages.join(", "));
        total += est;
        with_cells += est + costed.unwrap_or(0.0);
        fallback_cells += usize::from(costed.is_some());
        runs += c.pending.len();
        unmeasured += never;
        costed_runs += c.pending.len() - never;
        elsewhere += c.pending.iter().filter(|p| p.est_cpu_s.is_some() && p.elsewhere).count();
        scaled += c.pending.iter().filter(|p| p.scaled.is_some()).count();
        at_least += c.pending.iter().filter(|p| p.scaled.as_ref().is_some_and(|s| s.lower_bound)).count();
    }
    // A cell's threads are used by the BCQ steps (2 shards: 1.9x on 2 threads) and the
    // ensembles, less by evaluations and imagination: the wall time lies between CPU / cores
    // (every core busy) and CPU / jobs (one busy core per cell).
    let cores = (plan.jobs * plan.threads).max(1);
    let wall = |n: usize| hours(total) / n.max(1) as f64;
    let range = if cores > plan.jobs {
        format!("~{:.1}–{:.1} h", wall(cores), wall(plan.jobs))
    } else {
        format!("~{:.1} h", wall(cores))
    };
    let _ = writeln!(
        out,
        "left: {} cells, {runs} stage runs, ~{} (median CPU time of each stage measured at `{}`{}{}); \
         {range} wall at --jobs {} x {} threads (all {cores} cores busy … one busy core per cell)",
        cells.len() - done,
        cost(total),
        plan.profile,
        match (scaled, &plan.scale_from) {
            (0, _) | (_, None) => String::new(),
            (n, Some(f)) => format!(
                "; {n} costed from `{f}`'s, scaled by their work{}",
                if at_least > 0 {
                    format!(
                        ", {at_least} of them {} (fits that reached `{f}`'s epoch cap may run longer \
                         to early stopping)",
                        if at_least == 1 { "a lower bound" } else { "lower bounds" }
                    )
                } else {
                    String::new()
                }
            ),
        },
        if unmeasured > 0 { format!("; {unmeasured} never measured, not counted") } else { String::new() },
        plan.jobs,
        plan.threads
    );
    if elsewhere > 0 {
        let _ = writeln!(
            out,
            "      {elsewhere} of the {costed_runs} costed stage runs from other machines' runs only \
             (this one: {}; cari's 1-core GEMM runs 1.4x faster on one EPYC kind than on another)",
            super::host_cpu()
        );
    }
    if runs > 0 && unmeasured == runs && plan.scale_from.is_none() {
        // A profile nothing has run at (e.g. `long`) would otherwise read as costing nothing.
        let _ = writeln!(
            out,
            "      no stage has run at `{}` yet: `--plan --scale-from PROFILE` costs them from a profile \
             that has (e.g. `local`), scaled by their work",
            plan.profile
        );
    }
    if fallback_cells > 0 {
        let _ = writeln!(
            out,
            "      with the never-measured stages of {fallback_cells} {} costed from recorded cells: ~{} \
             (~{:.1} h wall at {} cells at once)",
            if fallback_cells == 1 { "cell" } else { "cells" },
            cost(with_cells),
            hours(with_cells) / plan.jobs.max(1) as f64,
            plan.jobs
        );
    }
    // A Slurm array (`--slurm`) runs each (variant, seed) group as one single-core task, its
    // cells in order: 100 cores take the total / 100, but no less than the largest group.
    let mut groups: HashMap<(&str, &str), f64> = HashMap::new();
    for c in cells.iter().filter(|c| !c.pending.is_empty()) {
        let (v, seed) = (c.cell.split('/').next().unwrap_or(""), c.cell.rsplit('/').next().unwrap_or(""));
        let est: f64 = c.pending.iter().filter_map(|p| p.est_cpu_s).sum();
        *groups.entry((v, seed)).or_default() +=
            est + c.unmeasured_cpu_s.filter(|u| *u >= UNCOSTED_BELOW_S).unwrap_or(0.0);
    }
    if let Some(largest) = groups.values().copied().max_by(f64::total_cmp).filter(|g| *g > 0.0) {
        let _ = writeln!(
            out,
            "      on 100 cores (`--slurm`: {} {}, one per (variant, seed) group, one core each): ~{:.1} h wall \
             ({} in all, the largest group {})",
            groups.len(),
            if groups.len() == 1 { "task" } else { "tasks" },
            (hours(with_cells) / 100.0).max(hours(largest)),
            cost(with_cells),
            cost(largest)
        );
    }
    out
}

/// Below this many CPU seconds, "recorded cells took X whole minus this cell's measured stages"
/// is noise (another seed stopped its fits earlier), not an estimate of the never-measured rest.
const UNCOSTED_BELOW_S: f64 = 60.0;

/// CPU seconds as a person plans with them: `40 core-s`, `12 core-min`, `3.4 core-h`.
pub fn core_time(s: f64) -> String {
    match s.max(0.0) {
        s if s < 90.0 => format!("{s:.0} core-s"),
        s if s < 5400.0 => format!("{:.0} core-min", s / 60.0),
        s => format!("{:.1} core-h", s / 3600.0),
    }
}

/// [`plan_cells`] summed: what a user of a multi-hour study wants after every cell. `None` if
/// the grid's configs do not resolve (the study itself then says why).
pub fn left(plan: &StudyPlan, runs_dir: &Path) -> Option<Left> {
    let cells = plan_cells(plan, runs_dir).ok()?;
    Some(Left {
        cells: cells.len(),
        up_to_date: cells.iter().filter(|c| c.pending.is_empty()).count(),
        // Folded from +0 (an empty f64 sum is −0).
        cpu_s: cells.iter().flat_map(|c| &c.pending).filter_map(|p| p.est_cpu_s).fold(0.0, |a, b| a + b),
    })
}

/// What the study would still run, cell by cell, with measured costs: the plan of a study that
/// spans sessions (a `local` grid is ~20 core-hours), without running anything.
pub fn plan_cells(plan: &StudyPlan, runs_dir: &Path) -> Result<Vec<CellPlan>> {
    let host = super::host_cpu();
    let costs = measured_costs(runs_dir, plan.results.as_deref(), &plan.profile, &host);
    let from_costs = plan.scale_from.as_ref().map(|f| measured_costs(runs_dir, plan.results.as_deref(), f, &host));
    let mut cell_costs: HashMap<(String, String), Vec<f64>> = HashMap::new();
    if let Some(results) = &plan.results {
        for (_, r) in record::all(results, &plan.profile)? {
            if r.cpu_s > 0.0 {
                let cell = format!("{}/{}", r.method_dir, r.train_dir());
                cell_costs.entry((r.variant.clone(), cell)).or_default().push(r.cpu_s);
            }
        }
    }
    let cell_cost = |variant: &str, method_dir: &str| {
        let mut v = cell_costs.get(&(variant.to_string(), method_dir.to_string()))?.clone();
        v.sort_by(f64::total_cmp);
        Some(v[v.len() / 2])
    };
    let mut out = Vec::new();
    for seed in &plan.seeds {
        for variant in &plan.variants {
            let robot = robot_of(variant);
            let mut counted: HashSet<PathBuf> = HashSet::new();
            for cell in plan.group_cells() {
                let cfg = plan.cell_config(variant, &cell, *seed)?;
                let seed_dir = graph::cell_dir(&cfg);
                let name = cell_name(variant, &cell.label(), &cfg.train_dir_name(), *seed);
                // The same cell at `--scale-from`'s profile: its stages by dir, to scale from.
                let from = match &plan.scale_from {
                    Some(f) => {
                        let other = StudyPlan { profile: f.clone(), scale_from: None, ..plan.clone() };
                        let from_cfg = other.cell_config(variant, &cell, *seed)?;
                        let from_dir = graph::cell_dir(&from_cfg);
                        let tasks: HashMap<String, Task> = graph::plan(&from_cfg)?
                            .into_iter()
                            .map(|p| {
                                let rel = p.stage.dir.strip_prefix(&from_dir).unwrap_or(&p.stage.dir);
                                (rel.to_string_lossy().into_owned(), p.task)
                            })
                            .collect();
                        Some((f.clone(), from_cfg, tasks))
                    }
                    None => None,
                };
                if let Some((dir, _)) = plan.standing_record(&cfg) {
                    out.push(CellPlan { cell: name, pending: vec![], recorded: Some(dir), unmeasured_cpu_s: None });
                    continue;
                }
                let mut pending = Vec::new();
                // What the cell's stages cost that are done or costed (shared ones included,
                // as in a record's whole-cell cost).
                let mut known_cpu_s = 0.0;
                for (p, st, waits) in graph::status_planned(&cfg)? {
                    if st == Status::UpToDate && waits.is_empty() {
                        known_cpu_s += read_manifest(&p.stage.dir.join(MANIFEST)).map_or(0.0, |m| m.cpu_s);
                        continue;
                    }
                    if !counted.insert(p.stage.dir.clone()) {
                        continue;
                    }
                    let rel =
                        p.stage.dir.strip_prefix(&seed_dir).unwrap_or(&p.stage.dir).to_string_lossy().into_owned();
                    let mut why = match &st {
                        Status::UpToDate => format!("if the output of {} changes", waits.join(", ")),
                        Status::Missing => "no output yet".to_string(),
                        Status::Changed(w) => format!("changed: {}", w.first().map_or("", String::as_str)),
                        Status::Blocked(_) => format!("after {}", waits.join(", ")),
                        Status::Damaged(w) => format!("damaged: {}", w.first().map_or("", String::as_str)),
                    };
                    let refit = matches!(&p.task, Task::Train(super::task::TrainSpec::Bc { refit: Some(_), .. }));
                    let mut est = estimate_where(&costs, robot, &rel, &|m| (m.refit == refit).then_some(m.cpu_s));
                    let mut scaled = None;
                    if est.is_none()
                        && let (Some((f, from_cfg, tasks)), Some(fc)) = (&from, &from_costs)
                        && let Some(ft) = tasks.get(&rel)
                    {
                        let s = |m: &Measured| {
                            (m.refit == refit).then(|| scale_measured(&p.task, &cfg, ft, from_cfg, m)).flatten()
                        };
                        est = estimate_where(fc, robot, &rel, &|m| s(m).map(|x| x.0));
                        if est.is_some() {
                            let lower = estimate(fc, robot, &rel, |m| s(m).map(|x| f64::from(u8::from(x.1))));
                            scaled = Some(Scaled { from: f.clone(), lower_bound: lower.is_some_and(|b| b >= 0.5) });
                        }
                    }
                    let resume = if p.task.is_resumable() { p.stage.resume_dir().ok() } else { None };
                    // What earlier attempts spent is part of the stage's whole cost, as in a
                    // record's (`est` below is what is left); without it the CPU a resumed
                    // never-measured fit already spent would be planned as still to spend.
                    let spent = resume.as_deref().map_or(0.0, |d| crate::progress::spent_before(d).cpu_s);
                    known_cpu_s += spent;
                    // Stages with a fixed step count: say where they resume, and scale the estimate.
                    let steps = match &p.task {
                        Task::Train(t) => Some(t.budget().steps),
                        Task::FitRolloutPolicy(f) => Some(f.config.cvae.steps),
                        _ => None,
                    };
                    if let Some(total) = steps.map(|s| s.max(1))
                        && let Some(dir) = &resume
                        && let Some(step) = resumed_step(dir)
                    {
                        why = format!("resumes at step {step}/{total}");
                        if let Some(e) = &mut est {
                            e.value *= (1.0 - step as f64 / total as f64).max(0.0);
                        }
                    }
                    // A fit's length depends on early stopping: scale by the epochs the measured
                    // fits of this stage took (at least one more epoch is left).
                    if matches!(p.task, Task::FitModel(_) | Task::FitBmil(_))
                        && let Some(dir) = &resume
                        && let Some(epoch) = resumed_epoch(dir)
                    {
                        why = format!("resumes at epoch {epoch}");
                        if let Some(total) = estimate(&costs, robot, &rel, |m| m.epochs).filter(|t| *t >= 1.0) {
                            why = format!("resumes at epoch {epoch}, measured fits took {total:.0}");
                            if let Some(e) = &mut est {
                                e.value *= (total - epoch as f64).max(1.0) / total;
                            }
                        }
                    }
                    if spent > 0.0 && why.starts_with("resumes") {
                        why = format!("{why}; {} spent", core_time(spent));
                    }
                    // Never measured anywhere, but part done at a known share of a fixed amount
                    // of work (a train or CVAE stage's steps, a fixed-epoch fit's epochs): what
                    // is left at the rate it has run so far.
                    if est.is_none()
                        && spent > 0.0
                        && let Some((done, total)) = resume.as_deref().and_then(|d| share_done(&p.task, steps, d))
                    {
                        let left = spent * (total - done) as f64 / done as f64;
                        why = format!("{why}; ~{} left at its own rate", core_time(left));
                        // This checkout's own run: measured here.
                        est = Some(Estimate { value: left, here: true });
                    }
                    let (est_cpu_s, elsewhere) = (est.map(|e| e.value), est.is_some_and(|e| !e.here));
                    known_cpu_s += est_cpu_s.unwrap_or(0.0);
                    pending.push(PendingStage { rel, why, est_cpu_s, scaled, elsewhere });
                }
                let unmeasured_cpu_s = pending
                    .iter()
                    .any(|p| p.est_cpu_s.is_none())
                    .then(|| cell_cost(variant, &format!("{}/{}", cfg.method_dir(), cfg.train_dir_name())))
                    .flatten()
                    .map(|whole| (whole - known_cpu_s).max(0.0));
                out.push(CellPlan { cell: name, pending, recorded: None, unmeasured_cpu_s });
            }
        }
    }
    Ok(out)
}

/// How much of a fixed amount of work a resumable stage has done, as (done, total), when it is
/// under way: a train or CVAE stage's steps (`steps`: its total), a fixed-epoch model fit's
/// epochs. `None` for a fit that stops early (its total is not known before it ends).
fn share_done(task: &Task, steps: Option<usize>, resume_dir: &Path) -> Option<(usize, usize)> {
    let (done, total) = match task {
        Task::FitModel(f) if f.config.fixed_epochs => (resumed_epoch(resume_dir)?, f.config.max_epochs),
        Task::Train(_) | Task::FitRolloutPolicy(_) => (resumed_step(resume_dir)?, steps?),
        _ => return None,
    };
    (done > 0 && done < total).then_some((done, total))
}

/// `hopper` of `hopper-medium`: stage costs are shared between a robot's levels.
fn robot_of(variant: &str) -> &str {
    variant.split('-').next().unwrap_or(variant)
}

/// What one finished stage cost.
#[derive(Debug, Clone, Copy)]
#[doc(hidden)]
pub struct Measured {
    /// CPU seconds (all attempts).
    #[doc(hidden)]
    pub cpu_s: f64,
    /// Epochs, for model fits (their manifests' `epochs`).
    #[doc(hidden)]
    pub epochs: Option<f64>,
    /// Train stages: the share of the stage's time in gradient steps (the rest is
    /// evaluation), from its manifest's `steps` and `train_steps_per_s` over its whole wall time.
    #[doc(hidden)]
    pub step_share: Option<f64>,
    /// A BMIL train stage that refits every epoch (its config has `refit`): tens of times the
    /// work of one on drawn traces under the same name, so neither costs the other.
    #[doc(hidden)]
    pub refit: bool,
    /// Run on this machine kind: its manifest's `cpu` is this host's ([`super::host_cpu`]).
    #[doc(hidden)]
    pub here: bool,
}

/// A train stage's share of its wall time in gradient steps: `steps` at `steps_per_s` (over
/// every attempt's steps) against the whole stage's wall time: the larger of the manifest's
/// `wall_s` and the metric `wall_s_with_eval`. Both count earlier attempts now; trains written
/// before 2026-12-25 counted only the last attempt in the metric, so a resumed one read as all
/// steps and no evaluation.
#[doc(hidden)]
pub fn step_share(steps: f64, steps_per_s: f64, wall_s_with_eval: f64, wall_s: f64) -> Option<f64> {
    let wall = wall_s_with_eval.max(wall_s);
    (steps_per_s > 0.0 && wall > 0.0).then(|| (steps / steps_per_s / wall).clamp(0.0, 1.0))
}

/// Every finished stage at `profile`, by (robot, stage dir relative to its seed dir). Reads
/// `<runs>/<variant>/<profile>/seed*/{stage,method/stage}/manifest.json`, then the chains of the
/// `results/` records (each stage once: a stage in both counts by its key once), so a fresh
/// clone of a study that spans sessions costs what is left from what has run.
fn measured_costs(
    runs_dir: &Path,
    results: Option<&Path>,
    profile: &str,
    host: &str,
) -> HashMap<(String, String), Vec<Measured>> {
    let mut out: HashMap<(String, String), Vec<Measured>> = HashMap::new();
    let mut seen: HashSet<String> = HashSet::new();
    let mut add = |robot: &str, rel: String, m: &super::Manifest| {
        if seen.insert(m.key.clone()) {
            let epochs = m.metrics.get("epochs").and_then(|e| e.as_f64());
            let metric = |k: &str| m.metrics.get(k).and_then(|v| v.as_f64());
            let step_share = match (metric("steps"), metric("train_steps_per_s"), metric("wall_s_with_eval")) {
                (Some(n), Some(r), Some(w)) => step_share(n, r, w, m.wall_s),
                _ => None,
            };
            out.entry((robot.to_string(), rel)).or_default().push(Measured {
                cpu_s: m.cpu_s,
                epochs,
                step_share,
                refit: m.config.get("refit").is_some(),
                here: m.cpu.as_deref() == Some(host),
            });
        }
    };
    let dirs = super::subdirs;
    for variant in dirs(runs_dir) {
        let Some(robot) = variant.file_name().and_then(|n| n.to_str()).map(|v| robot_of(v).to_string()) else {
            continue;
        };
        for seed in dirs(&variant.join(profile)) {
            for d in dirs(&seed) {
                let subs = if d.join(MANIFEST).is_file() { vec![d] } else { dirs(&d) };
                for s in subs {
                    if let (Ok(m), Ok(rel)) = (read_manifest(&s.join(MANIFEST)), s.strip_prefix(&seed)) {
                        add(&robot, rel.to_string_lossy().into_owned(), &m);
                    }
                }
            }
        }
    }
    if let Some(results) = results {
        for (_, r) in record::all(results, profile).unwrap_or_default() {
            for c in &r.chain {
                add(robot_of(&r.variant), c.dir.clone(), &c.manifest);
            }
        }
    }
    out
}

/// A stage's measured CPU time at one profile (`from`) scaled to another (`to`) by the work it
/// does, each stage kind by the counts its time grows with: generated rows; dataset rows (convert,
/// mix, merge); a fit's training rows times its epochs, the epochs taken as the measured fit's (early
/// stopping decides them; `true` when that fit stopped at its cap and `to`'s cap is higher, so the
/// figure is a lower bound); a CVAE's steps × batch; DARA's classifier steps; a check's rows ×
/// horizon; imagined rows (BMIL: traces from every row × their length); a train stage's gradient
/// steps for its measured step share and its evaluation episodes (every `eval_every` steps, and a
/// re-evaluation of the best checkpoint) for the rest, at the measured episode lengths; the
/// robustness grid's points × episodes. `None` when the two tasks are not the same kind.
#[doc(hidden)]
pub fn scale_measured(
    to: &Task,
    to_cfg: &super::config::PipelineConfig,
    from: &Task,
    from_cfg: &super::config::PipelineConfig,
    m: &Measured,
) -> Option<(f64, bool)> {
    use super::task::ImagineSpec;
    let ratio = |a: f64, b: f64| (a > 0.0 && b > 0.0).then(|| a / b);
    let parts = |c: &super::config::PipelineConfig| c.source.parts().len();
    let data_rows = |c: &super::config::PipelineConfig| (c.data.target_rows + c.data.source_rows * parts(c)) as f64;
    // A fit trains on the mix: the kept target rows and every source part (`max_rows` caps it).
    let fit_rows = |c: &super::config::PipelineConfig, cap: usize| {
        let n = (c.data.target_rows as f64 * c.mix.target_fraction).round() + (c.data.source_rows * parts(c)) as f64;
        if cap > 0 { n.min(cap as f64) } else { n }
    };
    let epochs = |to_cap: usize, from_cap: usize| match m.epochs {
        Some(e) if e > 0.0 => (e.min(to_cap as f64) / e, e >= from_cap as f64 && to_cap > from_cap),
        _ => (1.0, to_cap > from_cap),
    };
    let imagined = |s: &ImagineSpec, c: &super::config::PipelineConfig| match s {
        ImagineSpec::Model { imagine, .. } | ImagineSpec::Cabi { imagine, .. } => imagine.target_rows as f64,
        ImagineSpec::Bmil { horizon, .. } => fit_rows(c, 0) * *horizon as f64,
    };
    let episodes = |b: &crate::agents::train::TrainBudget| {
        (b.steps.div_ceil(b.eval_every.max(1)) * b.eval_episodes + b.reevaluate_best.unwrap_or(0)) as f64
    };
    let (r, lower) = match (to, from) {
        (Task::Generate(a), Task::Generate(b)) => (ratio(a.rows as f64, b.rows as f64)?, false),
        (Task::Convert(_), Task::Convert(_)) | (Task::Mix(_), Task::Mix(_)) | (Task::Merge, Task::Merge) => {
            (ratio(data_rows(to_cfg), data_rows(from_cfg))?, false)
        }
        (Task::FitModel(a), Task::FitModel(b)) => {
            let (e, lower) = epochs(a.config.max_epochs, b.config.max_epochs);
            (ratio(fit_rows(to_cfg, a.config.max_rows), fit_rows(from_cfg, b.config.max_rows))? * e, lower)
        }
        (Task::FitBmil(a), Task::FitBmil(b)) => {
            let (e, lower) = epochs(a.config.max_epochs, b.config.max_epochs);
            (ratio(fit_rows(to_cfg, 0), fit_rows(from_cfg, 0))? * e, lower)
        }
        (Task::FitRolloutPolicy(a), Task::FitRolloutPolicy(b)) => {
            let work = |f: &super::task::Fit<super::task::RolloutPolicySpec>| {
                (f.config.cvae.steps * f.config.cvae.batch) as f64
            };
            (ratio(work(a), work(b))?, false)
        }
        (Task::DaraReward(a), Task::DaraReward(b)) => (ratio(a.steps as f64, b.steps as f64)?, false),
        (Task::CheckModel(a), Task::CheckModel(b)) => {
            (ratio((a.rows * a.horizon.max(1)) as f64, (b.rows * b.horizon.max(1)) as f64)?, false)
        }
        (Task::Imagine(a), Task::Imagine(b)) => (ratio(imagined(a, to_cfg), imagined(b, from_cfg))?, false),
        (Task::Train(a), Task::Train(b)) => {
            let (a, b) = (a.budget(), b.budget());
            let steps = ratio(a.steps as f64, b.steps as f64)?;
            let evals = ratio(episodes(a), episodes(b))?;
            match m.step_share {
                Some(s) => (s * steps + (1.0 - s) * evals, false),
                // Without the split, all of it as steps: low if evaluation grows faster.
                None => (steps, evals > steps),
            }
        }
        (Task::Robustness(a), Task::Robustness(b)) => {
            (ratio((a.points.len() * a.episodes) as f64, (b.points.len() * b.episodes) as f64)?, false)
        }
        _ => return None,
    };
    Some((m.cpu_s * r, lower))
}

/// A median of measured runs, and whether it is of runs on this machine kind.
#[derive(Debug, Clone, Copy, PartialEq)]
#[doc(hidden)]
pub struct Estimate {
    #[doc(hidden)]
    pub value: f64,
    /// Taken over runs on this machine kind ([`Measured::here`]) only.
    #[doc(hidden)]
    pub here: bool,
}

/// The median of `field` over the measured runs of `rel`: this robot's, else any robot's, else
/// (for a method's stage such as `fomi/train`) the same stage of any method. At each of these
/// steps the runs on this machine kind are taken alone when there are any.
#[doc(hidden)]
pub fn estimate(
    costs: &HashMap<(String, String), Vec<Measured>>,
    robot: &str,
    rel: &str,
    field: impl Fn(&Measured) -> Option<f64>,
) -> Option<f64> {
    estimate_where(costs, robot, rel, &field).map(|e| e.value)
}

/// [`estimate`], saying whether the median is of this machine kind's runs.
#[doc(hidden)]
pub fn estimate_where(
    costs: &HashMap<(String, String), Vec<Measured>>,
    robot: &str,
    rel: &str,
    field: &dyn Fn(&Measured) -> Option<f64>,
) -> Option<Estimate> {
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let stage = Path::new(rel).file_name().and_then(|n| n.to_str()).unwrap_or(rel);
    let nested = Path::new(rel).components().count() > 1;
    let pick = |same_robot: bool, any_method: bool| -> Option<Estimate> {
        let runs: Vec<(bool, f64)> = costs
            .iter()
            .filter(|((r, k), _)| {
                (!same_robot || r == robot)
                    && (k == rel
                        || (any_method
                            && Path::new(k).components().count() > 1
                            && Path::new(k).file_name().and_then(|n| n.to_str()) == Some(stage)))
            })
            .flat_map(|(_, v)| v.iter().filter_map(|m| field(m).map(|x| (m.here, x))))
            .collect();
        let here = runs.iter().any(|r| r.0);
        let mut v: Vec<f64> = runs.iter().filter(|r| r.0 || !here).map(|r| r.1).collect();
        (!v.is_empty()).then(|| Estimate { value: median(&mut v), here })
    };
    pick(true, false)
        .or_else(|| pick(false, false))
        .or_else(|| if nested { pick(true, true).or_else(|| pick(false, true)) } else { None })
        // A medium-expert cell's first-half mix and what is fitted on it (`mix-first`,
        // `fit-model-…-first`: CDG's ROMI/CARI/FOMI) have the rows of the both-ends ones.
        .or_else(|| {
            rel.contains("-first").then(|| estimate_where(costs, robot, &rel.replace("-first", ""), field)).flatten()
        })
}
