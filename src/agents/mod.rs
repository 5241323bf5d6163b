//! Agents. BCQ (Fujimoto et al., 2019) trains on D_total = D_env ∪ D_model; SAC (Haarnoja et
//! al., 2018) only makes the behaviour policies that generate datasets.

pub mod bc;
pub mod bcq;
pub mod behavior;
pub mod dara;
pub mod sac;

/// One minibatch of transitions, row-major, as BCQ and SAC consume it: one type so the samplers
/// (dataset, replay ring) and the learners cannot disagree on the order of five slices.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    /// States, `rows × obs_dim`.
    pub s: Vec<f32>,
    /// Actions, `rows × act_dim`.
    pub a: Vec<f32>,
    /// Rewards.
    pub r: Vec<f32>,
    /// Next states, `rows × obs_dim`.
    pub s2: Vec<f32>,
    /// 0 where the transition ends in a terminal state (no bootstrap), else 1.
    pub not_done: Vec<f32>,
}

impl Batch {
    /// An empty batch with room for `rows` rows.
    pub fn with_capacity(rows: usize, obs_dim: usize, act_dim: usize) -> Self {
        Self {
            s: Vec::with_capacity(rows * obs_dim),
            a: Vec::with_capacity(rows * act_dim),
            r: Vec::with_capacity(rows),
            s2: Vec::with_capacity(rows * obs_dim),
            not_done: Vec::with_capacity(rows),
        }
    }

    /// Appends one row.
    pub fn push(&mut self, s: &[f32], a: &[f32], r: f32, s2: &[f32], not_done: f32) {
        self.s.extend_from_slice(s);
        self.a.extend_from_slice(a);
        self.r.push(r);
        self.s2.extend_from_slice(s2);
        self.not_done.push(not_done);
    }

    /// Rows in the batch.
    pub fn rows(&self) -> usize {
        self.r.len()
    }
}
