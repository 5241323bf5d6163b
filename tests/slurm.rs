//! The scale-out path under real Slurm: a single-node cluster on localhost (slurmctld, slurmd
//! and munged started by `tests/slurm/cluster.sh`, no systemd), the grid `cari study --slurm`
//! writes submitted with `sbatch`, watched with `squeue`/`scontrol`, its records compared with
//! those `cari study` writes for the same grid; then a running array task is cancelled with
//! `scancel`, the grid resubmitted, and the cancelled cell resumes from its checkpoint and ends
//! with the same bytes. Skipped, saying why, only where the daemons cannot start.

use crate::common;
use common::{TestEnv, root};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

struct Cluster {
    dir: tempfile::TempDir,
    conf: PathBuf,
}

impl Cluster {
    fn start() -> Result<Cluster, String> {
        let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
        let port = || std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port());
        let (a, b) = (port().map_err(|e| e.to_string())?, port().map_err(|e| e.to_string())?);
        let o = Command::new("bash")
            .arg(root().join("tests/slurm/cluster.sh"))
            .args(["start", dir.path().to_str().unwrap(), &a.to_string(), &b.to_string()])
            .output()
            .map_err(|e| e.to_string())?;
        let conf = dir.path().join("slurm.conf");
        let c = Cluster { dir, conf };
        if !o.status.success() {
            return Err(format!(
                "the Slurm daemons did not start (exit {:?}):\n{}",
                o.status.code(),
                String::from_utf8_lossy(&o.stderr)
            ));
        }
        Ok(c)
    }

    fn cmd(&self, prog: &str, args: &[&str], cwd: &Path) -> String {
        let o = Command::new(prog).args(args).current_dir(cwd).env("SLURM_CONF", &self.conf).output().unwrap();
        assert!(
            o.status.success(),
            "{prog} {args:?}: {}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout).trim().to_string()
    }

    /// Waits until job `id` has left the queue; returns its array tasks' states (`scontrol`).
    fn wait(&self, id: &str, cwd: &Path, limit: Duration) -> Vec<String> {
        let t0 = Instant::now();
        while !self.cmd("squeue", &["-h", "-j", id], cwd).is_empty() {
            assert!(t0.elapsed() < limit, "job {id} still queued after {limit:?}");
            std::thread::sleep(Duration::from_millis(200));
        }
        let show = self.cmd("scontrol", &["show", "job", "-o", id], cwd);
        show.lines()
            .filter_map(|l| l.split_whitespace().find_map(|w| w.strip_prefix("JobState=")).map(String::from))
            .collect()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash")
            .arg(root().join("tests/slurm/cluster.sh"))
            .args(["stop", self.dir.path().to_str().unwrap()])
            .status();
    }
}

fn study_args(cfg: &str) -> Vec<String> {
    [
        "study",
        "--profile",
        "smoke",
        "--seeds",
        "2",
        "--variants",
        "hopper-medium",
        "--methods",
        "bcq",
        "--jobs",
        "1",
        "--fidelity",
        "paper-text",
        "--config-dir",
        cfg,
        "--set",
        "data.target_rows=3000",
        "--set",
        "data.source_rows=3000",
        // A checkpoint at every evaluation, ≈ 5 s apart: the train stage is cancelled between two.
        "--set",
        "budget.eval_every=50",
        "--set",
        "evaluate.episodes=2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

/// The saved state of a cell's unfinished train stage (`<cell>/.train.resume-<key>/`).
fn train_checkpoint(cell: &Path) -> Option<PathBuf> {
    std::fs::read_dir(cell)
        .ok()?
        .flatten()
        .find(|e| e.file_name().to_string_lossy().starts_with(".train.resume-"))
        .map(|e| e.path().join("state.safetensors"))
        .filter(|p| p.exists())
}

/// What a record says, without the times and the commit that differ between two runs.
fn record_identity(path: &Path) -> serde_json::Value {
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let chain: Vec<serde_json::Value> = r["chain"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| serde_json::json!([c["dir"], c["manifest"]["key"], c["manifest"]["output_hash"]]))
        .collect();
    serde_json::json!({
        "final": r["final_score"], "last": r["last_score"], "best": r["best_score"], "seed": r["seed"],
        "seed_dir": r["seed_dir"], "chain": chain,
    })
}

#[test]
fn the_study_grid_runs_under_real_slurm_and_a_cancelled_task_resumes_to_the_same_bytes() {
    let cluster = match Cluster::start() {
        Ok(c) => c,
        Err(why) => {
            eprintln!("SKIPPED the real-Slurm test: {why}");
            return;
        }
    };
    let cfg = root().join("pipelines");
    let args = study_args(cfg.to_str().unwrap());
    let a = |v: &[String]| v.iter().map(String::clone).collect::<Vec<_>>();

    // The reference: seed 0's cell as `cari study` runs it.
    let reference = TestEnv::new();
    let mut one = a(&args);
    one[4] = "1".into();
    let out = reference.ok(&one.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(out.contains("study: 1 cells (0 failed)"), "{out}");

    // The grid as a Slurm array job, one task per (variant, seed).
    let t = TestEnv::new();
    let mut s = a(&args);
    s.extend(["--slurm".into(), "grid.sbatch".into()]);
    assert!(t.ok(&s.iter().map(String::as_str).collect::<Vec<_>>()).contains("2 array tasks"));
    let wd = t.path("");
    let id = cluster.cmd("sbatch", &["--parsable", "grid.sbatch"], &wd);
    eprintln!("submitted job {id}: {}", cluster.cmd("squeue", &["-j", &id], &wd));

    // Cancel it once seed 0's train stage has saved a checkpoint.
    let cell = t.path("data/runs/hopper-medium/smoke/seed0/bcq");
    let t0 = Instant::now();
    while train_checkpoint(&cell).is_none() {
        assert!(t0.elapsed() < Duration::from_secs(300), "no checkpoint of seed 0's train stage after 300 s");
        std::thread::sleep(Duration::from_millis(20));
    }
    cluster.cmd("scancel", &[&id], &wd);
    let states = cluster.wait(&id, &wd, Duration::from_secs(60));
    eprintln!("after scancel: {states:?}");
    assert!(states.iter().any(|s| s == "CANCELLED"), "{states:?}");
    assert!(!cell.join("train/manifest.json").exists(), "the cancelled train stage must not be finished");
    assert!(train_checkpoint(&cell).is_some(), "the checkpoint outlives the cancelled task");

    // Resubmitted, the grid finishes: cached stages skipped, the train stage resumed.
    let id2 = cluster.cmd("sbatch", &["--parsable", "grid.sbatch"], &wd);
    let states = cluster.wait(&id2, &wd, Duration::from_secs(600));
    eprintln!("resubmitted job {id2}: {states:?}");
    assert!(states.len() == 2 && states.iter().all(|s| s == "COMPLETED"), "{states:?}");
    let log = std::fs::read_to_string(cell.join("pipeline.log")).unwrap();
    assert!(log.contains("train bcq: resuming at step"), "{log}");
    assert!(log.contains("mix: up to date, skipped"), "{log}");
    let out = std::fs::read_dir(&wd)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("slurm-"))
        .count();
    assert!(out == 0, "task output goes to the runs dir, not the work dir");

    // Records exactly as `cari study` writes them: the same scores, stage keys, output hashes
    // and curve bytes; the resumed agent is bit for bit the uninterrupted one.
    let rel = "results/smoke/hopper-medium/seed0/bcq";
    let (ours, theirs) = (t.path(rel), reference.path(rel));
    assert_eq!(record_identity(&ours.join("record.json")), record_identity(&theirs.join("record.json")));
    assert_eq!(std::fs::read(ours.join("curve.csv")).unwrap(), std::fs::read(theirs.join("curve.csv")).unwrap());
    let agent = "data/runs/hopper-medium/smoke/seed0/bcq/train/agent.safetensors";
    assert_eq!(std::fs::read(t.path(agent)).unwrap(), std::fs::read(reference.path(agent)).unwrap());
    assert!(t.path("results/smoke/hopper-medium/seed1/bcq/record.json").is_file());
    // The study takes both Slurm-run cells as its own: nothing left to run.
    let mut plan = a(&args);
    plan.push("--plan".into());
    let p = t.ok(&plan.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(p.contains("2 cells, 2 up to date"), "{p}");
    // And the report reads them as the study's.
    let rep = t.ok(&["report", "--profile", "smoke"]);
    assert!(rep.contains("report"), "{rep}");
    let md = std::fs::read_to_string(t.path("report/table1.md")).unwrap();
    assert!(md.contains("| hopper-medium |") && md.contains("[n=2]"), "{md}");
}
