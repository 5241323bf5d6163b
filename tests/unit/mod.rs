//! Unit tests, one file per library module (`nn_dense` tests `cari::nn::dense`). They were the
//! library's `#[cfg(test)]` modules; here they share the integration binary, so `cargo test`
//! builds the library once rather than a second time as a test harness (`[lib] test = false`).
//! What they reach inside a module is `#[doc(hidden)] pub`: callable from here, not part of the
//! documented API. A new unit test goes here, not in `src/`: nothing would run it there.

/// The attempt clock (`cari::progress`) is one per process: the tests that start attempts take
/// turns, or one's `checkpoint_saved` finds the other's attempt running.
static ATTEMPT_CLOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn attempt_clock() -> std::sync::MutexGuard<'static, ()> {
    ATTEMPT_CLOCK.lock().unwrap_or_else(|e| e.into_inner())
}

mod agents_bc;
mod agents_bcq;
mod agents_iql;
mod agents_refit;
mod agents_sac;
mod agents_td3bc;
mod behavior;
mod data_generate;
mod data_inspect;
mod data_mix;
mod envs;
mod envs_dynamics;
mod imagine_bmil;
mod imagine_cabi;
mod imagine_dara;
mod models_bmil;
mod models_cvae;
mod models_ensemble;
mod nn_dense;
mod nn_gemm;
#[cfg(feature = "gpu")]
mod nn_gpu;
mod nn_mlp;
mod pipeline;
mod pipeline_record;
mod pipeline_study;
mod pipeline_task;
mod progress;
mod report;
mod rng;

/// `[lib] test = false` means a `#[test]` left in `src/` would compile away unseen.
#[test]
fn no_test_is_left_in_the_library() {
    fn walk(dir: &std::path::Path, found: &mut Vec<String>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(&path, found);
            } else if path.extension().is_some_and(|e| e == "rs") {
                let text = std::fs::read_to_string(&path).unwrap();
                if text.contains("#[cfg(test)]") || text.contains("#[test]") {
                    found.push(path.display().to_string());
                }
            }
        }
    }
    let mut found = Vec::new();
    walk(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src"), &mut found);
    assert!(found.is_empty(), "tests in src/ never run (`[lib] test = false`); move them to tests/unit/: {found:?}");
}
