//! Agents. BCQ (Fujimoto et al., 2019) trains on D_total = D_env ∪ D_model; SAC (Haarnoja et
//! al., 2018) only makes the behaviour policies that generate datasets.

pub mod bc;
pub mod bcq;
pub mod behavior;
pub mod dara;
pub mod sac;
