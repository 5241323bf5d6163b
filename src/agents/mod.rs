//! Offline RL agents. BCQ (Fujimoto et al., 2019) trains on D_total = D_env ∪ D_model.

pub mod bcq;
