//! `cari study`: the grid env variant × method × seed at a profile. Every cell is a cached
//! pipeline, so an interrupted study resumes and a finished one costs nothing to rerun. Cells
//! run as child `cari pipeline` processes (so each stage's CPU time is its own), grouped by
//! (variant, seed): a group runs its methods in order, sharing the data and model stages, and
//! `jobs` groups run at once. Each cell's log goes to `<cell>/<method>/pipeline.log`.

use crate::error::{Error, Result};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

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
    let next = AtomicUsize::new(0);
    let done = Mutex::new(Vec::new());
    let total = groups.len() * plan.methods.len();
    let pb = crate::progress::bar(total as u64, "study");
    std::thread::scope(|sc| {
        for _ in 0..plan.jobs.max(1) {
            sc.spawn(|| {
                loop {
                    let g = next.fetch_add(1, Ordering::SeqCst);
                    let Some((variant, seed)) = groups.get(g) else { break };
                    for m in &plan.methods {
                        let dir = runs_dir.join(variant).join(&plan.profile).join(format!("seed{seed}")).join(m);
                        let _ = std::fs::create_dir_all(&dir);
                        let log = dir.join("pipeline.log");
                        let t0 = std::time::Instant::now();
                        let mut cmd = std::process::Command::new(&exe);
                        cmd.args(["--threads", &plan.threads.to_string(), "pipeline", "--env", variant, "--method", m])
                            .args(["--profile", &plan.profile, "--seed", &seed.to_string()])
                            .arg("--config-dir")
                            .arg(&plan.config_dir)
                            .env("NO_COLOR", "1");
                        for o in &plan.overrides {
                            cmd.args(["--set", o]);
                        }
                        let ok = match std::fs::File::create(&log) {
                            Ok(f) => {
                                let f2 = f.try_clone().expect("log handle");
                                cmd.stdout(f).stderr(f2).status().map(|s| s.success()).unwrap_or(false)
                            }
                            Err(_) => false,
                        };
                        let cell = format!("{variant}/{m}/seed{seed}");
                        let wall_s = t0.elapsed().as_secs_f64();
                        if ok {
                            tracing::info!("study: {cell} done in {wall_s:.0} s");
                        } else {
                            tracing::error!("study: {cell} failed after {wall_s:.0} s (log: {})", log.display());
                        }
                        pb.inc(1);
                        done.lock().expect("lock").push(CellOutcome { cell, ok, wall_s, log });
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
