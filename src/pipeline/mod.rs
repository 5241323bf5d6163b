//! The stage contract (DESIGN.md §5). A stage is a pure function of its inputs' content, the
//! config subset it reads, its implementation version and its seed. Its cache key is a blake3
//! hash of those. Outputs are written into a temp dir, `manifest.json` is written last, and the
//! dir is renamed into place: no manifest means not done, and a killed stage leaves nothing
//! behind that a later run could mistake for output. A lock file keeps two runs of the same
//! stage from racing. `status` explains, field by field, why a stage would rerun.
//!
//! A stage is up to date only while its outputs are still what its manifest recorded: every
//! status check compares each output's size and modification time with the manifest (a
//! changed time costs one hash of that file, so a `touch` or a copy is not a rebuild), and
//! with [`set_full_verify`] (`--verify`, `cari verify`) every output is hashed again. A
//! missing, truncated or edited output makes the stage [`Status::Damaged`]: it is rebuilt
//! before anything downstream reads it.

use crate::error::{Error, IoContext, Result};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Version of the manifest layout.
pub const MANIFEST_VERSION: u32 = 1;
/// File name of the completion marker.
pub const MANIFEST: &str = "manifest.json";

pub mod config;
pub mod graph;
pub mod record;
pub mod stages;
pub mod study;
pub mod task;
pub mod verify;

/// Git commit the binary was built from (recorded, not keyed: see `Stage::version`).
pub const GIT_COMMIT: &str = env!("CARI_GIT_COMMIT");

/// One input of a stage.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct InputRecord {
    /// Name the stage uses for it.
    pub label: String,
    /// Where it was read.
    pub path: PathBuf,
    /// Content hash: blake3 of a file, or the `output_hash` of a stage directory.
    pub hash: String,
}

/// One output file.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct OutputRecord {
    /// Path relative to the stage dir.
    pub path: String,
    /// Size in bytes.
    pub bytes: u64,
    /// blake3 of the content.
    pub blake3: String,
    /// Modification time when the stage finished (ns since the epoch): the cheap half of the
    /// output check. Machine-local, so records in `results/` leave it out; manifests written
    /// before it existed have none and are checked by size alone unless `--verify` is given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mtime_ns: Option<u64>,
}

static FULL_VERIFY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Hash every output again on each status check (`--verify`), instead of trusting an output
/// whose size and modification time match its manifest. A process-wide policy, like the thread
/// count: every stage a command touches is checked the same way.
pub fn set_full_verify(on: bool) {
    FULL_VERIFY.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// Whether [`set_full_verify`] is on.
pub fn full_verify() -> bool {
    FULL_VERIFY.load(std::sync::atomic::Ordering::Relaxed)
}

/// Modification time of a file's metadata in ns since the epoch.
pub fn mtime_ns(md: &std::fs::Metadata) -> Option<u64> {
    let t = md.modified().ok()?.duration_since(std::time::UNIX_EPOCH).ok()?;
    u64::try_from(t.as_nanos()).ok()
}

/// What is wrong with one output of a finished stage.
#[derive(Debug, Clone, PartialEq)]
pub struct Damage {
    /// Path relative to the stage dir.
    pub path: String,
    /// What was found.
    pub what: String,
}

impl std::fmt::Display for Damage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "output `{}` {}", self.path, self.what)
    }
}

/// Identity of a file's content for this process: (device, inode, size, mtime). A hard link
/// (`merge` links the mix and the imagined shards) has the same identity as its original, so
/// its bytes are hashed once per process.
type FileId = (u64, u64, u64, u64);

fn file_id(md: &std::fs::Metadata) -> Option<FileId> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        Some((md.dev(), md.ino(), md.len(), mtime_ns(md)?))
    }
    #[cfg(not(unix))]
    {
        let _ = md;
        None
    }
}

fn hash_cache() -> &'static std::sync::Mutex<std::collections::HashMap<FileId, String>> {
    static C: std::sync::OnceLock<std::sync::Mutex<std::collections::HashMap<FileId, String>>> =
        std::sync::OnceLock::new();
    C.get_or_init(Default::default)
}

/// blake3 of a file, remembered for this process by [`FileId`]: a stage's outputs are hashed
/// once whether they are checked as outputs, read as inputs or shared through hard links. An
/// edit changes the size or the mtime, so it is never served from the cache.
pub fn hash_file_cached(path: &Path) -> Result<String> {
    let md = std::fs::metadata(path).at(path)?;
    let Some(id) = file_id(&md) else { return hash_file(path) };
    if let Some(h) = hash_cache().lock().ok().and_then(|c| c.get(&id).cloned()) {
        return Ok(h);
    }
    let h = hash_file(path)?;
    if let Ok(mut c) = hash_cache().lock() {
        c.insert(id, h.clone());
    }
    Ok(h)
}

/// Checks a stage dir's outputs against its manifest. `full`: hash every file; otherwise only
/// those whose size matches but whose mtime does not (or was never recorded: size alone). Each
/// file is hashed at most once per process ([`hash_file_cached`]), so a hard link shared by
/// `merge` costs one read.
pub fn check_outputs(dir: &Path, m: &Manifest, full: bool) -> Vec<Damage> {
    m.outputs.iter().filter_map(|o| check_output(dir, o, full)).collect()
}

/// [`check_outputs`] for one recorded output.
pub fn check_output(dir: &Path, o: &OutputRecord, full: bool) -> Option<Damage> {
    let p = dir.join(&o.path);
    let damage = |what: String| Some(Damage { path: o.path.clone(), what });
    let md = match std::fs::metadata(&p) {
        Ok(md) if md.is_file() => md,
        Ok(_) => return damage("is no longer a file".into()),
        Err(_) => return damage("is missing".into()),
    };
    if md.len() != o.bytes {
        let how = if md.len() < o.bytes { "was truncated" } else { "grew" };
        return damage(format!("{how} since it was written ({} bytes, recorded {})", md.len(), o.bytes));
    }
    let touched = o.mtime_ns.is_some_and(|t| mtime_ns(&md) != Some(t));
    if !(full || touched) {
        return None;
    }
    match hash_file_cached(&p) {
        Ok(h) if h == o.blake3 => None,
        Ok(_) => damage("changed since it was written (its blake3 differs from the manifest's)".into()),
        Err(e) => damage(format!("cannot be read: {e}")),
    }
}

/// A stage's input that a finished stage wrote (its dir, or a file in it) must still be what
/// that stage recorded: a damaged one is refused, naming the stage to rerun, instead of being
/// read (`cari pipeline` rebuilds the upstream stage before it gets here).
fn refuse_damaged_input(input: &Path, stage_dir: &Path, m: &Manifest, only: Option<&str>) -> Result<()> {
    let damage: Vec<Damage> = m
        .outputs
        .iter()
        .filter(|o| only.is_none_or(|f| o.path == f))
        .filter_map(|o| check_output(stage_dir, o, full_verify()))
        .collect();
    if damage.is_empty() {
        return Ok(());
    }
    Err(Error::Invalid(format!(
        "{}: written by stage `{}` in {}, whose {} (rerun that stage: `cari pipeline` does so by itself)",
        input.display(),
        m.stage,
        stage_dir.display(),
        damage.iter().map(|d| d.to_string()).collect::<Vec<_>>().join("; ")
    )))
}

/// What a finished stage records. Written last; its presence marks the stage as done.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    /// Layout version of this file.
    pub manifest_version: u32,
    /// Stage name.
    pub stage: String,
    /// Cache key.
    pub key: String,
    /// `cari` version + stage implementation version (part of the key).
    pub code_version: String,
    /// Git commit of the binary (not part of the key).
    pub git_commit: String,
    /// Seed (part of the key).
    pub seed: u64,
    /// Inputs with their hashes.
    pub inputs: Vec<InputRecord>,
    /// The resolved config subset this stage reads.
    pub config: Value,
    /// Output files.
    pub outputs: Vec<OutputRecord>,
    /// blake3 over the outputs (names and hashes): what downstream stages key on.
    pub output_hash: String,
    /// Stage-specific numbers (rows, losses, scores, …).
    pub metrics: Value,
    /// Wall-clock seconds. A resumed stage counts its earlier attempts up to their last saved
    /// state ([`crate::progress::ELAPSED_FILE`]), so this is what the whole stage cost.
    pub wall_s: f64,
    /// CPU seconds of the process while the stage ran (all threads; earlier attempts too).
    pub cpu_s: f64,
    /// Peak resident memory of the process so far, MiB.
    pub peak_rss_mib: f64,
    /// The machine that ran the stage ([`host_cpu`]): its `wall_s` and `cpu_s` depend on it
    /// (cari's 1-core GEMM: 105 GFLOP/s on the AVX-512 EPYC, 77 on the AVX2 one), its outputs
    /// do not. Absent in manifests written before 2026-12-25.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpu: Option<String>,
}

/// blake3 of a file's bytes.
pub fn hash_file(path: &Path) -> Result<String> {
    let mut f = File::open(path).at(path)?;
    let mut h = blake3::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).at(path)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().to_hex().to_string())
}

/// Content hash of an input path: a stage dir's `output_hash`, a file's blake3, or for a plain
/// directory the hash over its files (sorted by relative path).
pub fn hash_input(path: &Path) -> Result<String> {
    if path.is_dir() {
        let m = path.join(MANIFEST);
        if m.is_file() {
            let m = read_manifest(&m)?;
            refuse_damaged_input(path, path, &m, None)?;
            return Ok(m.output_hash);
        }
        let mut files = Vec::new();
        collect_files(path, path, &mut files)?;
        let mut h = blake3::Hasher::new();
        for rel in files {
            h.update(rel.as_bytes());
            h.update(hash_file(&path.join(&rel))?.as_bytes());
        }
        return Ok(h.finalize().to_hex().to_string());
    }
    if !path.exists() {
        return Err(Error::io(path, std::io::Error::new(std::io::ErrorKind::NotFound, "input does not exist")));
    }
    if let (Some(dir), Some(name)) = (path.parent(), path.file_name().and_then(|n| n.to_str()))
        && let Ok(m) = read_manifest(&dir.join(MANIFEST))
        && m.outputs.iter().any(|o| o.path == name)
    {
        refuse_damaged_input(path, dir, &m, Some(name))?;
    }
    hash_file_cached(path)
}

/// The subdirectories of `dir`, sorted, leaving out hidden ones (a stage's or a record's
/// `.…tmp-PID` dir being written); none if `dir` cannot be read. How the study, the report and
/// the records walk `<runs>/<variant>/<profile>/seed<k>/…` and `results/`.
pub fn subdirs(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|r| {
            r.filter_map(|e| e.ok())
                .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
                .map(|e| e.path())
                .filter(|p| p.is_dir())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

fn collect_files(root: &Path, dir: &Path, out: &mut Vec<String>) -> Result<()> {
    let mut entries: Vec<_> = std::fs::read_dir(dir).at(dir)?.filter_map(|e| e.ok()).map(|e| e.path()).collect();
    entries.sort();
    for p in entries {
        let name = p.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        if name.starts_with('.') {
            continue;
        }
        if p.is_dir() {
            collect_files(root, &p, out)?;
        } else {
            out.push(p.strip_prefix(root).expect("under root").to_string_lossy().into_owned());
        }
    }
    Ok(())
}

/// Reads a manifest.
pub fn read_manifest(path: &Path) -> Result<Manifest> {
    let s = std::fs::read_to_string(path).at(path)?;
    serde_json::from_str(&s).map_err(|e| Error::Invalid(format!("{}: bad manifest: {e}", path.display())))
}

/// A stage to run: where, what it reads, what config it depends on.
#[derive(Debug, Clone)]
pub struct Stage {
    /// Stage name (also the dir name).
    pub name: String,
    /// Output directory.
    pub dir: PathBuf,
    /// Inputs (label, path).
    pub inputs: Vec<(String, PathBuf)>,
    /// The config subset the stage reads.
    pub config: Value,
    /// Seed.
    pub seed: u64,
    /// Implementation version of the stage. Part of the key: bump it when a code change
    /// changes the stage's output, so caches are invalidated on purpose and not on every commit.
    pub version: u32,
}

/// Whether a stage is done, and if not, why.
#[derive(Debug, Clone, PartialEq)]
pub enum Status {
    /// Output present with the same key.
    UpToDate,
    /// Never ran (no manifest).
    Missing,
    /// Ran with other inputs/config/code: the reasons, one per changed item.
    Changed(Vec<String>),
    /// An input does not exist yet (an upstream stage has to run first).
    Blocked(String),
    /// Ran with the same key, but an output is missing, truncated or edited since: rebuilt.
    Damaged(Vec<String>),
}

/// What `Stage::run` did.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// Skipped: up to date.
    Skipped,
    /// Ran, with the status that made it run.
    Ran(Status),
}

/// Flattens JSON to dotted keys, for field-level config diffs.
fn flatten(prefix: &str, v: &Value, out: &mut Map<String, Value>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                let p = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&p, x, out);
            }
        }
        other => {
            out.insert(prefix.to_string(), other.clone());
        }
    }
}

impl Stage {
    /// `cari` version + stage version.
    pub fn code_version(&self) -> String {
        format!("{}/{}v{}", env!("CARGO_PKG_VERSION"), self.name, self.version)
    }

    /// Hashes the inputs (fails with `Blocked` semantics if one is missing).
    pub fn input_records(&self) -> Result<Vec<InputRecord>> {
        self.inputs
            .iter()
            .map(|(label, path)| Ok(InputRecord { label: label.clone(), path: path.clone(), hash: hash_input(path)? }))
            .collect()
    }

    /// The cache key for these input hashes.
    pub fn key(&self, inputs: &[InputRecord]) -> String {
        let mut h = blake3::Hasher::new();
        h.update(b"cari-stage\0");
        h.update(self.name.as_bytes());
        h.update(b"\0");
        h.update(self.code_version().as_bytes());
        h.update(b"\0");
        h.update(&self.seed.to_le_bytes());
        // serde_json::Map is a BTreeMap: the serialisation is canonical (sorted keys).
        h.update(self.config.to_string().as_bytes());
        let mut ins: Vec<&InputRecord> = inputs.iter().collect();
        ins.sort_by(|a, b| a.label.cmp(&b.label));
        for i in ins {
            h.update(b"\0");
            h.update(i.label.as_bytes());
            h.update(b"=");
            h.update(i.hash.as_bytes());
        }
        h.finalize().to_hex().to_string()
    }

    /// The existing manifest, if the stage ever finished.
    pub fn manifest(&self) -> Option<Manifest> {
        read_manifest(&self.dir.join(MANIFEST)).ok()
    }

    /// Up to date, or why not.
    pub fn status(&self) -> Status {
        for (label, p) in &self.inputs {
            if !p.exists() {
                return Status::Blocked(format!("input `{label}` ({}) does not exist yet", p.display()));
            }
        }
        let inputs = match self.input_records() {
            Ok(i) => i,
            Err(e) => return Status::Blocked(e.to_string()),
        };
        let Some(m) = self.manifest() else { return Status::Missing };
        if m.key != self.key(&inputs) {
            return Status::Changed(self.diff(&m, &inputs));
        }
        let damage = check_outputs(&self.dir, &m, full_verify());
        if damage.is_empty() {
            Status::UpToDate
        } else {
            Status::Damaged(damage.iter().map(|d| d.to_string()).collect())
        }
    }

    /// Human-readable reasons why `m` differs from the current stage.
    pub(crate) fn diff(&self, m: &Manifest, inputs: &[InputRecord]) -> Vec<String> {
        let mut why = Vec::new();
        if m.code_version != self.code_version() {
            why.push(format!("code version changed: {} -> {}", m.code_version, self.code_version()));
        }
        if m.seed != self.seed {
            why.push(format!("seed changed: {} -> {}", m.seed, self.seed));
        }
        let (mut a, mut b) = (Map::new(), Map::new());
        flatten("", &m.config, &mut a);
        flatten("", &self.config, &mut b);
        for (k, v) in &b {
            match a.get(k) {
                None => why.push(format!("config `{k}` added: {v}")),
                Some(old) if old != v => why.push(format!("config `{k}` changed: {old} -> {v}")),
                _ => {}
            }
        }
        for k in a.keys().filter(|k| !b.contains_key(*k)) {
            why.push(format!("config `{k}` removed"));
        }
        for i in inputs {
            match m.inputs.iter().find(|o| o.label == i.label) {
                None => why.push(format!("input `{}` added", i.label)),
                Some(o) if o.hash != i.hash => why.push(format!(
                    "input `{}` changed ({}): {} -> {}",
                    i.label,
                    i.path.display(),
                    &o.hash[..12.min(o.hash.len())],
                    &i.hash[..12.min(i.hash.len())]
                )),
                _ => {}
            }
        }
        for o in m.inputs.iter().filter(|o| !inputs.iter().any(|i| i.label == o.label)) {
            why.push(format!("input `{}` removed", o.label));
        }
        if why.is_empty() {
            why.push("cache key differs".into());
        }
        why
    }

    /// Where a long stage keeps its resumable state between attempts: beside the stage dir,
    /// named by the cache key, so a changed config or input never resumes a stale run.
    pub fn resume_dir(&self) -> Result<PathBuf> {
        let key = self.key(&self.input_records()?);
        let parent = self.dir.parent().unwrap_or(Path::new("."));
        let name = self.dir.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| self.name.clone());
        Ok(parent.join(format!(".{name}.resume-{}", &key[..16])))
    }

    /// [`Stage::run`] for long stages that checkpoint as they go: `work` also gets the
    /// [`Stage::resume_dir`] (derived only when the stage runs). The dir survives a failed or
    /// killed run, so the next attempt resumes, and is removed once the stage has succeeded.
    pub fn run_resumable(&self, force: bool, work: impl FnOnce(&Path, &Path) -> Result<Value>) -> Result<Outcome> {
        let mut resume = None;
        let carried = std::cell::Cell::new(crate::progress::Elapsed::default());
        let o = self.run_carrying(force, &carried, |tmp| {
            let r = self.resume_dir()?;
            let before = crate::progress::start_attempt(&r);
            if before.wall_s > 0.0 {
                tracing::info!(
                    stage = %self.name,
                    "earlier attempts spent {:.0} s wall, {:.0} s CPU up to their last saved state",
                    before.wall_s,
                    before.cpu_s
                );
            }
            carried.set(before);
            let v = work(tmp, &r);
            crate::progress::end_attempt();
            resume = Some(r);
            v
        })?;
        if let Some(r) = resume.filter(|r| r.exists()) {
            std::fs::remove_dir_all(&r).at(&r)?;
        }
        Ok(o)
    }

    /// Runs the stage unless it is up to date (or `force`). `work` writes its outputs into the
    /// temp dir it is given and returns the stage metrics.
    pub fn run(&self, force: bool, work: impl FnOnce(&Path) -> Result<Value>) -> Result<Outcome> {
        self.run_carrying(force, &std::cell::Cell::new(crate::progress::Elapsed::default()), work)
    }

    /// [`Stage::run`], adding `carried` (set by `work`: earlier attempts' time) to the manifest's.
    fn run_carrying(
        &self,
        force: bool,
        carried: &std::cell::Cell<crate::progress::Elapsed>,
        work: impl FnOnce(&Path) -> Result<Value>,
    ) -> Result<Outcome> {
        refuse_output_over_inputs(&self.name, &self.dir, &self.inputs)?;
        // `--out rev` has the parent "", which read_dir refuses: that is ".".
        let parent = match self.dir.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).at(&parent)?;
        let name = self.dir.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| self.name.clone());
        let lock_path = parent.join(format!(".{name}.lock"));
        let lock = File::options().create(true).truncate(false).write(true).open(&lock_path).at(&lock_path)?;
        if lock.try_lock().is_err() {
            tracing::info!(stage = %self.name, "another run holds {}; waiting", lock_path.display());
            lock.lock().at(&lock_path)?;
        }
        let status = self.status();
        if status == Status::UpToDate && !force {
            return Ok(Outcome::Skipped);
        }
        if let Status::Blocked(why) = &status {
            return Err(Error::Invalid(format!("stage `{}` cannot run: {why}", self.name)));
        }
        let inputs = self.input_records()?;
        let key = self.key(&inputs);
        crate::data::parquet::sweep_stale_temps(&self.dir);
        // We hold the stage's lock, so any other temp or swap dir of this stage was left by a
        // run that was killed (a fit is 30+ MB of half-written output): remove them.
        for prefix in [format!(".{name}.tmp-"), format!(".{name}.old-")] {
            for e in std::fs::read_dir(&parent).at(&parent)?.flatten() {
                if e.file_name().to_string_lossy().starts_with(&prefix) {
                    tracing::info!(stage = %self.name, "removing {} (left by an interrupted run)", e.path().display());
                    std::fs::remove_dir_all(e.path()).at(e.path())?;
                }
            }
        }
        let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
        std::fs::create_dir_all(&tmp).at(&tmp)?;
        let clock = crate::progress::Clock::start();
        let result = (|| -> Result<()> {
            let metrics = work(&tmp)?;
            let cfg = serde_json::to_string_pretty(&self.config).expect("json");
            std::fs::write(tmp.join("config.json"), cfg).at(tmp.join("config.json"))?;
            let mut files = Vec::new();
            collect_files(&tmp, &tmp, &mut files)?;
            let mut outputs = Vec::new();
            let mut oh = blake3::Hasher::new();
            for rel in files.iter().filter(|r| *r != MANIFEST && *r != "config.json") {
                let p = tmp.join(rel);
                let hash = hash_file(&p)?;
                oh.update(rel.as_bytes());
                oh.update(hash.as_bytes());
                // Renaming the temp dir into place keeps every file's mtime.
                let md = p.metadata().at(&p)?;
                outputs.push(OutputRecord {
                    path: rel.clone(),
                    bytes: md.len(),
                    blake3: hash,
                    mtime_ns: mtime_ns(&md),
                });
            }
            let spent = clock.since(carried.get());
            let m = Manifest {
                manifest_version: MANIFEST_VERSION,
                stage: self.name.clone(),
                key: key.clone(),
                code_version: self.code_version(),
                git_commit: GIT_COMMIT.into(),
                seed: self.seed,
                inputs: inputs.clone(),
                config: self.config.clone(),
                outputs,
                output_hash: oh.finalize().to_hex().to_string(),
                metrics,
                wall_s: spent.wall_s,
                cpu_s: spent.cpu_s,
                peak_rss_mib: peak_rss_mib(),
                cpu: Some(host_cpu()),
            };
            let mp = tmp.join(MANIFEST);
            let f = File::create(&mp).at(&mp)?;
            serde_json::to_writer_pretty(&f, &m).map_err(|e| Error::Invalid(e.to_string()))?;
            f.sync_all().at(&mp)?;
            // Swap in: old output aside, new in place, old removed.
            let old = parent.join(format!(".{name}.old-{}", std::process::id()));
            if self.dir.exists() {
                std::fs::rename(&self.dir, &old).at(&self.dir)?;
            }
            std::fs::rename(&tmp, &self.dir).at(&self.dir)?;
            if old.exists() {
                std::fs::remove_dir_all(&old).at(&old)?;
            }
            Ok(())
        })();
        if let Err(e) = result {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
        drop(lock);
        Ok(Outcome::Ran(status))
    }
}

pub use crate::progress::cpu_seconds;

/// Peak resident set size of this process in MiB (VmHWM).
pub fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// This machine in a few words, for telling apart costs measured on different machines: the
/// CPU model (`/proc/cpuinfo`), the widest SIMD level the nn layer's GEMM uses on it
/// (`avx512f` where matrixmultiply picks its AVX-512 kernel, else `avx2+fma`) and the cores,
/// e.g. `AMD EPYC, avx512f, 2 cores`.
pub fn host_cpu() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .filter(|m| !m.is_empty())
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!("{model}, {}, {cores} cores", crate::nn::gemm::simd_level())
}

/// Refuses an output that would replace what a stage reads: `out` is one of `inputs`, a
/// directory holding one (a stage dir is replaced whole), or lies inside an input directory.
/// Before this, `cari convert d.hdf5 --out d.hdf5` turned the input into a stage dir and
/// `cari mix --target t.parquet … --out t.parquet` overwrote it.
pub fn refuse_output_over_inputs(stage: &str, out: &Path, inputs: &[(String, PathBuf)]) -> Result<()> {
    let o = resolved(out);
    for (label, p) in inputs {
        // A missing input is reported by the stage itself ("does not exist yet").
        let Ok(i) = p.canonicalize() else { continue };
        if i == o || i.starts_with(&o) || (i.is_dir() && o.starts_with(&i)) {
            return Err(Error::Invalid(format!(
                "stage `{stage}`: the output {} would overwrite its input `{label}` ({}); choose another output path",
                out.display(),
                p.display()
            )));
        }
    }
    Ok(())
}

/// `p` made absolute with links resolved as far as it exists (an output need not exist yet).
fn resolved(p: &Path) -> PathBuf {
    if let Ok(c) = p.canonicalize() {
        return c;
    }
    let parent = p.parent().filter(|x| !x.as_os_str().is_empty()).unwrap_or(Path::new("."));
    match (parent.canonicalize(), p.file_name()) {
        (Ok(pp), Some(n)) => pp.join(n),
        _ => std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf()),
    }
}
