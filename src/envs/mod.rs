//! MuJoCo Hopper (obs 11, act 3) and Walker2d (obs 17, act 6) with gymnasium-v4 = D4RL
//! semantics (DESIGN.md §6, research/mujoco.md §5): frame skip 4, obs = qpos[1:] ++
//! clip(qvel, ±10), reward = Δx/dt + 1 − 1e-3·Σa² (the +1 also on the terminating step, as v4),
//! actions clipped to [−1, 1] first (D4RL's `NormalizedBoxEnv`), reset noise U(±5e-3), and the
//! 1000-step limit as truncation. Verified bit-exact against gymnasium 1.4.0 by the tests.

pub mod dynamics;
pub mod eval;
pub mod replay;

pub use dynamics::{Dynamics, DynamicsGrid};

use crate::error::{Error, Result};
use crate::rng::Rng;
use mujoco_rs::prelude::*;
use std::sync::Arc;

/// The gymnasium 1.4.0 model files (MIT; `third_party/gymnasium-assets/LICENSE`), embedded so
/// the binary needs no asset path at run time. Unpacked from the wheel by `make setup`.
const HOPPER_XML: &str = include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/third_party/gymnasium-assets/hopper.xml"));
const WALKER2D_XML: &str =
    include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/third_party/gymnasium-assets/walker2d.xml"));

/// Frames per env step (gym v4).
pub const FRAME_SKIP: usize = 4;
/// Episode limit (gym TimeLimit, D4RL `max_episode_steps`).
pub const MAX_STEPS: u32 = 1000;

/// Observations carry the velocities clipped to ± this (gymnasium's v4 Hopper and Walker2d).
pub const VELOCITY_CLIP: f64 = 10.0;
/// Reset noise half-width (`reset_noise_scale`).
pub const RESET_NOISE: f64 = 5e-3;

/// Which robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvName {
    /// Hopper: obs 11, act 3.
    Hopper,
    /// Walker2d: obs 17, act 6.
    Walker2d,
}

impl EnvName {
    /// Parses "hopper" / "walker2d" (as in D4RL names).
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "hopper" => Ok(EnvName::Hopper),
            "walker2d" | "walker" => Ok(EnvName::Walker2d),
            other => Err(Error::Invalid(format!("unknown env `{other}` (expected hopper or walker2d)"))),
        }
    }
    /// Lower-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            EnvName::Hopper => "hopper",
            EnvName::Walker2d => "walker2d",
        }
    }
    /// Observation width.
    pub fn obs_dim(self) -> usize {
        match self {
            EnvName::Hopper => 11,
            EnvName::Walker2d => 17,
        }
    }
    /// Where the velocities start in an observation: `obs[k..]` is clip(qvel, ±[`VELOCITY_CLIP`]).
    pub fn velocity_start(self) -> usize {
        self.obs_dim() - self.qvel_dim()
    }
    /// Number of generalised velocities (nv): Hopper 6, Walker2d 9.
    fn qvel_dim(self) -> usize {
        match self {
            EnvName::Hopper => 6,
            EnvName::Walker2d => 9,
        }
    }
    /// Action width.
    pub fn act_dim(self) -> usize {
        match self {
            EnvName::Hopper => 3,
            EnvName::Walker2d => 6,
        }
    }
    /// D4RL reference returns (min = random, max = expert) from `d4rl/infos.py`.
    pub fn ref_scores(self) -> (f64, f64) {
        match self {
            EnvName::Hopper => (-20.272305, 3234.3),
            EnvName::Walker2d => (1.629008, 4592.3),
        }
    }
    /// D4RL normalized score, in percent: 100·(R − min)/(max − min).
    pub fn normalized_score(self, ret: f64) -> f64 {
        let (lo, hi) = self.ref_scores();
        100.0 * (ret - lo) / (hi - lo)
    }
    /// Whether a state is healthy, from qpos and *unclipped* qvel (Hopper's range test uses
    /// them; research/mujoco.md pitfall 10).
    pub fn is_healthy(self, qpos: &[f64], qvel: &[f64]) -> bool {
        let (z, angle) = (qpos[1], qpos[2]);
        match self {
            EnvName::Hopper => {
                let state_ok = qpos[2..].iter().chain(qvel).all(|x| *x > -100.0 && *x < 100.0);
                state_ok && z > 0.7 && z < f64::INFINITY && angle > -0.2 && angle < 0.2
            }
            EnvName::Walker2d => z > 0.8 && z < 2.0 && angle > -1.0 && angle < 1.0,
        }
    }
    /// The termination rule applied to an *observation* (model rollouts have no qvel beyond the
    /// clipped one): MOPO's static functions (`mopo/static/{hopper,walker2d}.py`).
    pub fn obs_is_healthy(self, obs: &[f32]) -> bool {
        let (z, angle) = (obs[0] as f64, obs[1] as f64);
        let finite = obs.iter().all(|x| x.is_finite());
        match self {
            EnvName::Hopper => finite && obs[1..].iter().all(|x| x.abs() < 100.0) && z > 0.7 && angle.abs() < 0.2,
            EnvName::Walker2d => finite && z > 0.8 && z < 2.0 && angle > -1.0 && angle < 1.0,
        }
    }
}

/// A compiled model (possibly shifted), shared by all envs and threads.
#[derive(Clone)]
pub struct EnvModel {
    /// Which robot.
    pub name: EnvName,
    /// The MuJoCo model, never mutated after construction.
    pub model: Arc<MjModel>,
    /// The shift applied.
    pub dynamics: Dynamics,
}

impl std::fmt::Debug for EnvModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EnvModel").field("name", &self.name).field("dynamics", &self.dynamics).finish()
    }
}

impl EnvModel {
    /// Loads the model and applies `dynamics` before the model is shared.
    pub fn new(name: EnvName, dynamics: &Dynamics) -> Result<Self> {
        let xml = match name {
            EnvName::Hopper => HOPPER_XML,
            EnvName::Walker2d => WALKER2D_XML,
        };
        let mut model =
            MjModel::from_xml_string(xml).map_err(|e| Error::Env(format!("loading {} model: {e}", name.as_str())))?;
        dynamics.apply(&mut model, name)?;
        Ok(EnvModel { name, model: Arc::new(model), dynamics: dynamics.clone() })
    }
    /// Position width (Hopper 6, Walker2d 9).
    pub fn nq(&self) -> usize {
        self.model.ffi().nq as usize
    }
    /// Velocity width.
    pub fn nv(&self) -> usize {
        self.model.ffi().nv as usize
    }
    /// Body names, world first.
    pub fn body_names(&self) -> Vec<String> {
        dynamics::body_names(&self.model)
    }
    /// Body masses, world first.
    pub fn body_masses(&self) -> Vec<f64> {
        self.model.body_mass().to_vec()
    }
    /// A fresh env on this model.
    pub fn make(&self, seed: u64) -> LocoEnv {
        LocoEnv::new(self, Rng::new(seed))
    }
}

/// What one step returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOut {
    /// Reward of the step.
    pub reward: f64,
    /// Unhealthy after the step.
    pub terminated: bool,
    /// Time limit reached.
    pub truncated: bool,
}

/// One running env: its own `MjData` on the shared model.
pub struct LocoEnv {
    /// Which robot.
    pub name: EnvName,
    data: MjData<Arc<MjModel>>,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    dt: f64,
    /// Steps since the last reset.
    pub elapsed: u32,
    /// The env's random stream (reset noise).
    pub rng: Rng,
    act: Vec<f64>,
    /// The dynamics' label, for the error a diverged simulation gives.
    dynamics: String,
}

impl LocoEnv {
    /// A new env; call `reset` or `reset_to` before stepping.
    pub fn new(model: &EnvModel, rng: Rng) -> Self {
        let data = MjData::new(model.model.clone());
        let init_qpos = data.qpos().to_vec();
        let init_qvel = data.qvel().to_vec();
        let dt = model.model.opt().timestep * FRAME_SKIP as f64;
        LocoEnv {
            name: model.name,
            data,
            init_qpos,
            init_qvel,
            dt,
            elapsed: 0,
            rng,
            act: vec![0.0; model.name.act_dim()],
            dynamics: model.dynamics.label(),
        }
    }

    /// Env step duration (0.008 s).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// gym's reset: `mj_resetData`, then qpos0 + U(±5e-3) and U(±5e-3) velocities, `mj_forward`.
    pub fn reset(&mut self) {
        let qpos: Vec<f64> = self.init_qpos.iter().map(|q| q + self.rng.range(-RESET_NOISE, RESET_NOISE)).collect();
        let qvel: Vec<f64> = self.init_qvel.iter().map(|q| q + self.rng.range(-RESET_NOISE, RESET_NOISE)).collect();
        self.reset_to(&qpos, &qvel);
    }

    /// Resets to an exact state (for replays and re-simulating dataset rows).
    pub fn reset_to(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        self.elapsed = 0;
    }

    /// The full integration state (`mj_getState(mjSTATE_INTEGRATION)`: time, qpos, qvel,
    /// warm-start accelerations, …) and the step counter, so a resumed run continues
    /// bit-for-bit where the saved one stopped (qpos/qvel alone would lose the solver's warm start).
    pub fn save_state(&self) -> Vec<f64> {
        let mut v = self.data.state(MjtState::mjSTATE_INTEGRATION as u32).to_vec();
        v.push(self.elapsed as f64);
        v
    }

    /// Restores a [`LocoEnv::save_state`] vector.
    pub fn load_state(&mut self, state: &[f64]) -> Result<()> {
        let (last, body) = state.split_last().ok_or_else(|| Error::Invalid("empty env state".into()))?;
        self.data
            .set_state(body, MjtState::mjSTATE_INTEGRATION as u32)
            .map_err(|e| Error::Invalid(format!("env state: {e}")))?;
        self.elapsed = *last as u32;
        Ok(())
    }

    /// Current simulator positions.
    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }
    /// Current simulator velocities (unclipped).
    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// Observation: qpos[1:] ++ clip(qvel, −10, 10).
    pub fn obs_into(&self, out: &mut [f64]) {
        let qp = self.data.qpos();
        let qv = self.data.qvel();
        let n = qp.len() - 1;
        out[..n].copy_from_slice(&qp[1..]);
        for (o, v) in out[n..].iter_mut().zip(qv) {
            *o = v.clamp(-VELOCITY_CLIP, VELOCITY_CLIP);
        }
    }

    /// Observation as a new vector.
    pub fn obs(&self) -> Vec<f64> {
        let mut o = vec![0.0; self.name.obs_dim()];
        self.obs_into(&mut o);
        o
    }

    /// How often MuJoCo has found this data's acceleration unusable (and reset it).
    fn unstable_count(&self) -> i32 {
        self.data.ffi().warning[mujoco_rs::mujoco_c::mjtWarning::mjWARN_BADQACC as usize].number
    }

    /// One env step. The action must be finite; it is clipped to [−1, 1] (D4RL's wrapper)
    /// before both the control and the control cost.
    pub fn step(&mut self, action: &[f64]) -> Result<StepOut> {
        if action.len() != self.act.len() {
            return Err(Error::Invalid(format!(
                "{}: action has {} values, expected {}",
                self.name.as_str(),
                action.len(),
                self.act.len()
            )));
        }
        if let Some(i) = action.iter().position(|a| !a.is_finite()) {
            return Err(Error::Invalid(format!(
                "{}: action[{i}] is {} (must be finite)",
                self.name.as_str(),
                action[i]
            )));
        }
        for (c, a) in self.act.iter_mut().zip(action) {
            *c = a.clamp(-1.0, 1.0);
        }
        let x0 = self.data.qpos()[0];
        self.data.ctrl_mut().copy_from_slice(&self.act);
        let unstable_before = self.unstable_count();
        for _ in 0..FRAME_SKIP {
            self.data.step();
        }
        // MuJoCo answers a NaN, infinite or huge acceleration by resetting the state and going
        // on; a dataset or a score would then hold rows of a simulation that jumped back to its
        // initial pose. Such dynamics (a body mass of 1e6) are refused instead.
        if self.unstable_count() != unstable_before {
            return Err(Error::Invalid(format!(
                "{} under dynamics `{}`: the simulation diverged at step {} (MuJoCo found a NaN, infinite \
                 or huge acceleration and reset the state); these dynamics cannot be simulated at this time \
                 step: check the `[dynamics]` values",
                self.name.as_str(),
                self.dynamics,
                self.elapsed + 1
            )));
        }
        let xv = (self.data.qpos()[0] - x0) / self.dt;
        let mut sq = 0.0;
        for a in &self.act {
            sq += a * a;
        }
        let ctrl_cost = 1e-3 * sq;
        let healthy = self.name.is_healthy(self.data.qpos(), self.data.qvel());
        // v4: healthy_reward = float(is_healthy or terminate_when_unhealthy) = 1 always.
        let reward = (1.0 * xv + 1.0) - ctrl_cost;
        self.elapsed += 1;
        Ok(StepOut { reward, terminated: !healthy, truncated: self.elapsed >= MAX_STEPS })
    }
}
