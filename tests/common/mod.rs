//! Test harness (after ripgrep's `rgtest!` / fd's `TestEnv`): a temp dir, the real `cari`
//! binary, and the test venv's Python (h5py writes inputs, polars reads outputs).
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_cari"))
}

/// A `--learner-config` file for a narrow BCQ (the smoke profile's widths and sample counts),
/// for tests whose point is not sfujim's 750-750 VAE and 400-300 networks.
pub const NARROW_BCQ: &str =
    "act_samples = 10\ntarget_samples = 2\nvae_hidden = 64\nactor_hidden = [64, 64]\ncritic_hidden = [64, 64]\n";

pub fn python() -> PathBuf {
    let p = root().join(".venv/bin/python");
    assert!(p.exists(), "test venv missing: run `make setup` (or `make test`)");
    p
}

pub struct TestEnv {
    pub dir: tempfile::TempDir,
}

impl TestEnv {
    pub fn new() -> Self {
        TestEnv { dir: tempfile::tempdir().expect("tempdir") }
    }
    pub fn path(&self, rel: &str) -> PathBuf {
        self.dir.path().join(rel)
    }
    /// Runs `cari` with `args` in the temp dir.
    pub fn cari(&self, args: &[&str]) -> Output {
        Command::new(bin()).args(args).current_dir(self.dir.path()).env("NO_COLOR", "1").output().expect("run cari")
    }
    /// Runs `cari` and asserts success; returns stdout + stderr.
    pub fn ok(&self, args: &[&str]) -> String {
        let o = self.cari(args);
        let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        assert!(o.status.success(), "cari {args:?} failed:\n{text}");
        text
    }
    /// Runs `cari`, asserts failure; returns stderr.
    pub fn fails(&self, args: &[&str]) -> String {
        let o = self.cari(args);
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(
            !o.status.success(),
            "cari {args:?} should have failed; stdout:\n{}",
            String::from_utf8_lossy(&o.stdout)
        );
        err
    }
    /// Runs a script from tests/py with the venv's Python; asserts success; returns stdout.
    pub fn py(&self, script: &str, args: &[&str]) -> String {
        let o = Command::new(python())
            .arg(root().join("tests/py").join(script))
            .args(args)
            .current_dir(self.dir.path())
            .output()
            .expect("run python");
        assert!(
            o.status.success(),
            "python {script} {args:?} failed:\n{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout).to_string()
    }
    /// The resumable state a stage writing to `out` keeps beside it (`.<out>.resume-<key>/`).
    pub fn resume_state(&self, out: &str) -> Option<PathBuf> {
        std::fs::read_dir(self.dir.path())
            .unwrap()
            .filter_map(|e| e.ok())
            .find(|e| e.file_name().to_string_lossy().starts_with(&format!(".{out}.resume-")))
            .map(|e| e.path().join("state.safetensors"))
            .filter(|p| p.exists())
    }
    /// Starts `cari args` (writing to `out`) and SIGKILLs it once it has saved a resumable
    /// state; asserts that the state exists, that the run was cut short and left no output.
    pub fn kill_after_first_save(&self, args: &[&str], out: &str) {
        let mut child = Command::new(bin())
            .args(args)
            .current_dir(self.dir.path())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let t0 = std::time::Instant::now();
        let mut exited = false;
        while self.resume_state(out).is_none() && t0.elapsed().as_secs() < 120 {
            // A run that ends without saving would otherwise be waited on for the full limit.
            if child.try_wait().unwrap().is_some() {
                exited = true;
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        child.kill().unwrap();
        let status = child.wait().unwrap();
        assert!(
            !exited,
            "the run ended ({status}) before it saved a resumable state: it needs more work or a shorter period"
        );
        assert!(self.resume_state(out).is_some(), "no resumable state was saved");
        assert!(!status.success(), "the run finished before it was killed; the test needs a longer run");
        assert!(!self.path(out).join("manifest.json").exists(), "a killed run must leave no output");
    }
    /// Runs inline Python code.
    pub fn py_code(&self, code: &str) -> String {
        let o = Command::new(python()).arg("-c").arg(code).current_dir(self.dir.path()).output().expect("run python");
        assert!(
            o.status.success(),
            "python failed:\n{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout).to_string()
    }
}

/// Files in `dir` (names only), hidden ones included.
pub fn listing(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    v.sort();
    v
}
