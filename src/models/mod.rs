//! Learned models: the probabilistic dynamics ensemble (forward, reverse and CARI's
//! context-aware reverse model) and its training data.

pub mod check;
pub mod cvae;
pub mod ensemble;
pub mod fit;

pub use ensemble::{Ensemble, EnsembleConfig};
