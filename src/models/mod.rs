//! Learned models: the probabilistic dynamics ensemble (forward, reverse and CARI's
//! context-aware reverse model) and its training data.

pub mod check;
pub mod cvae;
pub mod ensemble;
pub mod fit;

pub use ensemble::{Ensemble, EnsembleConfig};

/// Where and how often a long fit ([`Ensemble::train`], [`cvae::Cvae::train`]) saves its state:
/// a killed fit resumes from the last save and ends with the same model as an uninterrupted one.
#[derive(Debug, Clone, Copy)]
pub struct Checkpointing<'a> {
    /// The state file (inside the stage's resume dir).
    pub file: &'a std::path::Path,
    /// Minimum seconds between two saves (0: after every epoch or step).
    pub every_s: f64,
}
