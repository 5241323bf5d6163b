//! `cari`: reverse model-based imagination for cross-domain offline RL.
//!
//! The pipeline (DESIGN.md §1): `data` (HDF5 → Parquet, the cross-domain mix) → `envs`
//! (MuJoCo Hopper/Walker2d, dynamics shifts, evaluation) → models, imagination and agents
//! (later issues) → `report`. Every stage goes through the contract in [`pipeline`].

pub mod agents;
pub mod behavior;
pub mod bench;
pub mod data;
pub mod envs;
pub mod error;
pub mod imagine;
pub mod models;
pub mod nn;
pub mod pipeline;
pub mod progress;
pub mod report;
pub mod rng;

pub use error::{Error, Result};
