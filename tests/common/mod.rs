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
