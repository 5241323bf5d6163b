//! `cari verify`: every finished stage under a runs dir hashed against its manifest, and every
//! record under a results dir checked against the manifests it carries. A pipeline run checks
//! its own stages cheaply ([`super::check_outputs`]); this is the full sweep a user runs after
//! a disk scare, a copy between machines or before committing records.

use super::record::{self, CURVE, RECORD};
use super::{Damage, MANIFEST, check_outputs, read_manifest};
use std::collections::HashSet;
use std::path::{Path, PathBuf};

/// What [`verify_runs`] found.
#[derive(Debug, Default)]
pub struct RunsReport {
    /// Stage dirs checked.
    pub stages: usize,
    /// Output files checked (a hard link to a file already checked is not counted again).
    pub files: usize,
    /// Their bytes.
    pub bytes: u64,
    /// Outputs that are hard links to a file already checked (`merge` links the mix and the
    /// imagined shards), hashed once.
    pub shared: usize,
    /// Stage dirs whose manifest cannot be read (a killed run never leaves one, so this is damage).
    pub unreadable: Vec<(PathBuf, String)>,
    /// Damaged stages and what is wrong with each.
    pub damaged: Vec<(PathBuf, Vec<Damage>)>,
}

/// Every dir below `root` (itself included) that holds a file named `marker`, sorted; hidden
/// dirs (temp, resume and swap dirs of running stages) are left out.
fn dirs_holding(root: &Path, marker: &str) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut todo = vec![root.to_path_buf()];
    while let Some(d) = todo.pop() {
        if d.join(marker).is_file() {
            out.push(d.clone());
        }
        todo.extend(super::subdirs(&d));
    }
    out.sort();
    out
}

/// Every stage dir (a dir holding `manifest.json`) below `root`, sorted.
pub fn stage_dirs(root: &Path) -> Vec<PathBuf> {
    dirs_holding(root, MANIFEST)
}

/// Hashes every output of every stage under `root` against its manifest.
pub fn verify_runs(root: &Path) -> RunsReport {
    let mut r = RunsReport::default();
    let mut seen = HashSet::new();
    for dir in stage_dirs(root) {
        r.stages += 1;
        let m = match read_manifest(&dir.join(MANIFEST)) {
            Ok(m) => m,
            Err(e) => {
                r.unreadable.push((dir, e.to_string()));
                continue;
            }
        };
        for o in &m.outputs {
            let Ok(md) = std::fs::metadata(dir.join(&o.path)) else { continue };
            if !inode_is_new(&mut seen, &md) {
                r.shared += 1;
                continue;
            }
            r.files += 1;
            r.bytes += md.len();
        }
        // The hash cache serves a hard link's second sighting: its bytes are read once.
        let d = check_outputs(&dir, &m, true);
        if !d.is_empty() {
            r.damaged.push((dir, d));
        }
    }
    r
}

fn inode_is_new(seen: &mut HashSet<(u64, u64)>, md: &std::fs::Metadata) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        seen.insert((md.dev(), md.ino()))
    }
    #[cfg(not(unix))]
    {
        let _ = (seen, md);
        true
    }
}

/// What [`verify_records`] found.
#[derive(Debug, Default)]
pub struct RecordsReport {
    /// Records checked.
    pub records: usize,
    /// Records whose train stage's run dir is here and was compared with the record.
    pub compared: usize,
    /// Problems, one line each, naming the record.
    pub problems: Vec<String>,
}

/// Checks every `record.json` under `results`: it parses, its `curve.csv` is byte for byte the
/// curve its train manifest recorded, and where a stage of its chain is still in the run dir
/// with the same key, that stage holds the same output.
pub fn verify_records(results: &Path) -> RecordsReport {
    let mut r = RecordsReport::default();
    for dir in dirs_holding(results, RECORD) {
        r.records += 1;
        let rec = match record::read(&dir) {
            Ok(rec) => rec,
            Err(e) => {
                r.problems.push(e.to_string());
                continue;
            }
        };
        let Some(train) = rec.chain.first() else {
            // An imported record has no manifests to check against (it says so in the report).
            continue;
        };
        let curve = dir.join(CURVE);
        match train.manifest.outputs.iter().find(|o| o.path == CURVE) {
            None => r.problems.push(format!("{}: its train manifest records no {CURVE}", dir.display())),
            Some(o) => match super::hash_file(&curve) {
                Ok(h) if h == o.blake3 => {}
                Ok(h) => r.problems.push(format!(
                    "{}: differs from the curve its train stage wrote (blake3 {}…, recorded {}…)",
                    curve.display(),
                    &h[..12],
                    &o.blake3[..12.min(o.blake3.len())]
                )),
                Err(e) => r.problems.push(e.to_string()),
            },
        }
        let mut compared = false;
        for c in &rec.chain {
            let Ok(here) = read_manifest(&rec.seed_dir.join(&c.dir).join(MANIFEST)) else { continue };
            if here.key != c.manifest.key {
                continue; // rerun with other inputs since: a newer cell, not damage
            }
            compared |= c.dir == train.dir;
            if here.output_hash != c.manifest.output_hash {
                r.problems.push(format!(
                    "{}: stage `{}` has the recorded key but other output in {} (output_hash {}…, recorded {}…)",
                    dir.display(),
                    c.dir,
                    rec.seed_dir.join(&c.dir).display(),
                    &here.output_hash[..12.min(here.output_hash.len())],
                    &c.manifest.output_hash[..12.min(c.manifest.output_hash.len())]
                ));
            }
        }
        r.compared += usize::from(compared);
    }
    r
}
