//! Agents. BCQ (Fujimoto et al., 2019) trains on D_total = D_env ∪ D_model; SAC (Haarnoja et
//! al., 2018) only makes the behaviour policies that generate datasets.

pub mod bc;
pub mod bcq;
pub mod behavior;
pub mod dara;
pub mod sac;

/// The file a train stage leaves its final agent in (beside `curve.csv`).
pub const AGENT_FILE: &str = "agent.safetensors";

/// A trained agent, as `train` saves it and `cari evaluate --agent` loads it.
pub enum Agent {
    /// BCQ (ROMI, CARI, FOMI, CABI, DARA and plain BCQ cells).
    Bcq(Box<bcq::Bcq>),
    /// Behaviour cloning (BMIL cells).
    Bc(bc::Bc),
}

impl Agent {
    /// Writes the acting part of the agent with what rebuilds it (algorithm, config, dims) in the
    /// safetensors metadata, so the file alone is enough to evaluate or roll out the policy.
    pub fn save(&self, path: &std::path::Path, obs_dim: usize, act_dim: usize, step: usize) -> crate::Result<()> {
        let mut t = std::collections::BTreeMap::new();
        let (algo, config) = match self {
            Agent::Bcq(a) => {
                a.put_policy(&mut t);
                ("bcq", serde_json::to_string(&a.cfg).expect("json"))
            }
            Agent::Bc(a) => {
                a.put_policy(&mut t);
                ("bc", serde_json::to_string(&a.cfg).expect("json"))
            }
        };
        let meta: std::collections::BTreeMap<String, String> = [
            ("algo", algo.to_string()),
            ("config", config),
            ("obs_dim", obs_dim.to_string()),
            ("act_dim", act_dim.to_string()),
            ("step", step.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        crate::nn::safetensors::save(path, &t, &meta)
    }

    /// Loads a file written by [`Agent::save`]; errors name the file and what is wrong with it.
    pub fn load(path: &std::path::Path) -> crate::Result<Self> {
        let (t, meta) = crate::nn::safetensors::load(path)?;
        let bad = |m: String| crate::Error::Invalid(format!("{}: not a cari agent file: {m}", path.display()));
        let get = |k: &str| meta.get(k).ok_or_else(|| bad(format!("metadata has no `{k}`")));
        let dim = |k: &str| get(k)?.parse::<usize>().map_err(|e| bad(format!("metadata `{k}`: {e}")));
        let (sd, ad) = (dim("obs_dim")?, dim("act_dim")?);
        let config = get("config")?;
        match get("algo")?.as_str() {
            "bcq" => {
                let cfg = serde_json::from_str(config).map_err(|e| bad(format!("bcq config: {e}")))?;
                let mut a = bcq::Bcq::new(cfg, sd, ad, 0);
                a.take_policy(&t).map_err(bad)?;
                Ok(Agent::Bcq(Box::new(a)))
            }
            "bc" => {
                let cfg = serde_json::from_str(config).map_err(|e| bad(format!("bc config: {e}")))?;
                let mut a = bc::Bc::new(cfg, sd, ad, 0);
                a.take_policy(&t).map_err(bad)?;
                Ok(Agent::Bc(a))
            }
            other => Err(bad(format!("unknown algo `{other}` (expected bcq or bc)"))),
        }
    }

    fn inner(&self) -> &dyn crate::envs::eval::Policy {
        match self {
            Agent::Bcq(a) => a.as_ref(),
            Agent::Bc(a) => a,
        }
    }
}

impl crate::envs::eval::Policy for Agent {
    fn act(&self, obs: &[f64], rng: &mut crate::rng::Rng, action: &mut [f64]) {
        self.inner().act(obs, rng, action)
    }
    fn act_many(&self, obs: &[Vec<f64>], rngs: &mut [&mut crate::rng::Rng], actions: &mut [Vec<f64>]) {
        self.inner().act_many(obs, rngs, actions)
    }
    fn name(&self) -> String {
        self.inner().name()
    }
}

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
