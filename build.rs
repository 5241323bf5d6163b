//! Build script: adds an rpath to the MuJoCo library dir (mujoco-rs links libmujoco.so but adds
//! none, so without this the binary and tests fail to start; research/mujoco.md §2) and records
//! the git commit for manifests and Parquet footers (`-dirty` when the compiled files differ
//! from it).
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
    println!("cargo::rerun-if-changed=.git/HEAD");
    println!("cargo::rerun-if-changed=.git/refs/heads");
    // What is compiled in: an edit there reruns this script (the crate rebuilds anyway), so a
    // binary built from uncommitted code says so instead of naming the commit it started from.
    let compiled = ["src", "Cargo.toml", "Cargo.lock", "build.rs"];
    for p in compiled {
        println!("cargo::rerun-if-changed={p}");
    }
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let commit = git(&["rev-parse", "--short=12", "HEAD"]).unwrap_or_else(|| "unknown".into());
    let dirty = [&["status", "--porcelain", "--untracked-files=no", "--"][..], &compiled[..]].concat();
    let suffix = match git(&dirty) {
        Some(s) if !s.is_empty() => "-dirty",
        _ => "",
    };
    println!("cargo::rustc-env=CARI_GIT_COMMIT={commit}{suffix}");
}
