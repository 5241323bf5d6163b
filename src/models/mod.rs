//! Learned models: the probabilistic dynamics ensemble (forward, reverse and CARI's
//! context-aware reverse model) and its training data.

pub mod bmil;
pub mod check;
pub mod cvae;
pub mod ensemble;
pub mod fit;

pub use ensemble::{Ensemble, EnsembleConfig};

use crate::error::{Error, Result};
use crate::nn::safetensors::{self, F32Tensor};
use std::collections::BTreeMap;
use std::path::Path;

/// A device a fit may run on ([`cvae::Cvae::train_on`], [`Ensemble::train_on`]): a GPU with
/// the backend, nothing without it.
#[cfg(feature = "gpu")]
pub type FitDevice = crate::nn::gpu::Gpu;
/// A device a fit may run on: a GPU with the backend, nothing without it.
#[cfg(not(feature = "gpu"))]
pub type FitDevice = std::convert::Infallible;

/// Where and how often a long fit ([`Ensemble::train`], [`cvae::Cvae::train`]) saves its state:
/// a killed fit resumes from the last save and ends with the same model as an uninterrupted one.
#[derive(Debug, Clone, Copy)]
pub struct Checkpointing<'a> {
    /// The state file (inside the stage's resume dir).
    pub file: &'a std::path::Path,
    /// Minimum seconds between two saves (0: after every epoch or step).
    pub every_s: f64,
}

/// Rows `idx` of a row-major `[n, w]` matrix, in `idx` order (training batches, splits).
pub(crate) fn gather_rows(x: &[f32], w: usize, idx: &[usize]) -> Vec<f32> {
    let mut v = Vec::with_capacity(idx.len() * w);
    for &i in idx {
        v.extend_from_slice(&x[i * w..(i + 1) * w]);
    }
    v
}

/// Writes a resumable training state: `tensors`, and `meta` as JSON under the `resume` header
/// key. Via a temp file and a rename, so a kill while saving leaves the previous state; then
/// records the stage's time so far beside it ([`crate::progress::checkpoint_saved`]). Shared by
/// every resumable stage (the fits here, training in `pipeline::stages`).
pub fn save_state(file: &Path, tensors: &BTreeMap<String, F32Tensor>, meta: &impl serde::Serialize) -> Result<()> {
    let dir = file.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let m: BTreeMap<String, String> = [("resume".to_string(), serde_json::to_string(meta).expect("json"))].into();
    let tmp = file.with_extension("tmp");
    safetensors::save(&tmp, tensors, &m)?;
    std::fs::rename(&tmp, file).map_err(|e| Error::io(file, e))?;
    crate::progress::checkpoint_saved(dir);
    Ok(())
}

/// Reads a state written by [`save_state`]: `take` restores the tensors, the `resume` metadata
/// is returned. Any failure says how to start the stage over (the state is only a shortcut).
pub fn load_state<R: serde::de::DeserializeOwned>(
    file: &Path,
    take: impl FnOnce(&BTreeMap<String, F32Tensor>) -> std::result::Result<(), String>,
) -> Result<R> {
    let read = || -> Result<R> {
        let (t, meta) = safetensors::load(file)?;
        let bad = |m: String| Error::Invalid(format!("{}: {m}", file.display()));
        take(&t).map_err(bad)?;
        serde_json::from_str(meta.get("resume").map_or("", String::as_str))
            .map_err(|e| bad(format!("resume metadata: {e}")))
    };
    read().map_err(|e| e.unreadable_state(file))
}
