//! HDF5 inputs: D4RL (v0 without `next_observations`, v2 with `infos/*` and `metadata/*`),
//! DARA source files (D4RL's flat keys) and Minari (`episode_i` groups with T+1 observations).
//!
//! Episode semantics, written down once (after d3rlpy's `EpisodeGenerator`): an episode ends at
//! `terminals | timeouts`; when both are set the terminal wins (timeout cleared). Files that
//! lack `next_observations` are rebuilt like `d4rl.qlearning_dataset` (`d4rl/__init__.py`):
//! next = obs[i+1], rows at a timeout are dropped because their successor belongs to the next
//! episode, and without a `timeouts` key a 1000-step counter marks the time limit. We keep a
//! row that is both terminal and timeout (terminal wins), where qlearning_dataset drops it.

use super::{Domain, StateMatrix, Transitions, check_finite, number_episodes};
use crate::error::{Error, Result};
use hdf5::types::TypeDescriptor;
use serde_json::{Map, Value, json};
use std::path::{Path, PathBuf};

/// D4RL's episode length (`max_episode_steps` of the gym MuJoCo envs).
pub const MAX_EPISODE_STEPS: u32 = 1000;

/// Which HDF5 layout an input uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InputFormat {
    /// Detect from the file's keys.
    Auto,
    /// D4RL flat keys (target dynamics).
    D4rl,
    /// DARA body-mass files: D4RL's flat keys, source dynamics.
    Dara,
    /// Minari `data/main_data.hdf5` with `episode_i` groups.
    Minari,
}

/// What the conversion did, for the log and the manifest.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ConvertReport {
    /// Layout used after detection.
    pub format: String,
    /// Rows in the input.
    pub rows_in: usize,
    /// Rows written.
    pub rows_out: usize,
    /// True when next observations were rebuilt from obs[i+1].
    pub rebuilt_next_observations: bool,
    /// Rows dropped at timeouts (rebuild mode) plus the file's last row.
    pub dropped_rows: usize,
    /// Rows flagged both terminal and timeout (timeout cleared).
    pub terminal_and_timeout: usize,
    /// Episode ends found without a flag (file end, obs discontinuity, 1000-step counter),
    /// marked as timeouts. D4RL issue #162: medium-replay timeouts are not always marked.
    pub repaired_timeouts: usize,
    /// Episodes in the output.
    pub episodes: usize,
}

/// A converted input: the table, D4RL `metadata/*` as JSON and the report.
#[derive(Debug)]
pub struct Converted {
    /// The transitions.
    pub table: Transitions,
    /// `metadata/*` scalars (arrays as dtype + shape).
    pub metadata: Value,
    /// What happened.
    pub report: ConvertReport,
}

fn h5err(file: &Path, e: impl std::fmt::Display) -> Error {
    Error::Hdf5 { file: file.to_path_buf(), msg: e.to_string() }
}

/// Resolves a Minari dataset directory to its `data/main_data.hdf5`.
pub fn resolve_input(path: &Path) -> PathBuf {
    if path.is_dir() {
        for c in ["data/main_data.hdf5", "main_data.hdf5"] {
            let p = path.join(c);
            if p.is_file() {
                return p;
            }
        }
    }
    path.to_path_buf()
}

/// Opens `path` as HDF5, turning the library's terse errors into one that names the file.
pub fn open(path: &Path) -> Result<hdf5::File> {
    if !path.exists() {
        return Err(Error::io(path, std::io::Error::new(std::io::ErrorKind::NotFound, "no such file")));
    }
    hdf5::File::open(path).map_err(|e| h5err(path, format!("{e} (is it an HDF5 file, complete and not truncated?)")))
}

fn dataset(file: &Path, g: &hdf5::Group, key: &str, expected: &str) -> Result<hdf5::Dataset> {
    if !g.link_exists(key) {
        return Err(Error::MissingKey { file: file.into(), key: key.into(), expected: expected.into() });
    }
    g.dataset(key).map_err(|e| h5err(file, format!("key `{key}`: {e}")))
}

fn shape_err(file: &Path, key: &str, found: Vec<usize>, expected: impl Into<String>) -> Error {
    Error::Shape { file: file.into(), key: key.into(), found, expected: expected.into() }
}

/// Reads a `[rows, dim]` float matrix (any float/int type, converted to f32).
fn read_matrix(
    file: &Path,
    g: &hdf5::Group,
    key: &str,
    rows: Option<usize>,
    what: &str,
) -> Result<(Vec<f32>, usize, usize)> {
    let expected = match rows {
        Some(n) => format!("{what} [{n}, dim]"),
        None => format!("{what} [N, dim]"),
    };
    let ds = dataset(file, g, key, &expected)?;
    let shape = ds.shape();
    if shape.len() != 2 || shape[1] == 0 || rows.is_some_and(|n| shape[0] != n) {
        return Err(shape_err(file, key, shape, expected));
    }
    let v: Vec<f32> = ds.read_raw().map_err(|e| h5err(file, format!("key `{key}`: {e}")))?;
    Ok((v, shape[0], shape[1]))
}

fn read_matrix_f64(file: &Path, g: &hdf5::Group, key: &str, rows: usize) -> Result<StateMatrix> {
    let ds = dataset(file, g, key, &format!("float [{rows}, dim]"))?;
    let shape = ds.shape();
    if shape.len() != 2 || shape[0] != rows {
        return Err(shape_err(file, key, shape, format!("float [{rows}, dim]")));
    }
    let data: Vec<f64> = ds.read_raw().map_err(|e| h5err(file, format!("key `{key}`: {e}")))?;
    Ok(StateMatrix { dim: shape[1], data })
}

/// Reads a per-row vector: shape `[n]` or `[n, 1]`.
fn read_vector_f32(file: &Path, g: &hdf5::Group, key: &str, rows: usize) -> Result<Vec<f32>> {
    let ds = dataset(file, g, key, &format!("float [{rows}]"))?;
    let shape = ds.shape();
    let ok = (shape.len() == 1 && shape[0] == rows) || (shape.len() == 2 && shape[0] == rows && shape[1] == 1);
    if !ok {
        return Err(shape_err(file, key, shape, format!("float [{rows}] (or [{rows}, 1])")));
    }
    ds.read_raw().map_err(|e| h5err(file, format!("key `{key}`: {e}")))
}

/// Reads a per-row flag vector stored as bool (h5py's enum), integer or float.
fn read_flags(file: &Path, g: &hdf5::Group, key: &str, rows: usize) -> Result<Vec<bool>> {
    let ds = dataset(file, g, key, &format!("bool [{rows}]"))?;
    let shape = ds.shape();
    let ok = (shape.len() == 1 && shape[0] == rows) || (shape.len() == 2 && shape[0] == rows && shape[1] == 1);
    if !ok {
        return Err(shape_err(file, key, shape, format!("bool [{rows}] (or [{rows}, 1])")));
    }
    let td = ds.dtype().and_then(|t| t.to_descriptor()).map_err(|e| h5err(file, format!("key `{key}`: {e}")))?;
    match td {
        TypeDescriptor::Boolean => ds.read_raw::<bool>().map_err(|e| h5err(file, format!("key `{key}`: {e}"))),
        TypeDescriptor::Enum(_) => {
            // h5py writes bool as enum(int8) {FALSE: 0, TRUE: 1}; other enums: nonzero = true.
            let v: Vec<i8> = ds.read_raw().map_err(|e| h5err(file, format!("key `{key}`: {e}")))?;
            Ok(v.into_iter().map(|x| x != 0).collect())
        }
        TypeDescriptor::Float(_) | TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => {
            let v: Vec<f64> = ds.read_raw().map_err(|e| h5err(file, format!("key `{key}`: {e}")))?;
            Ok(v.into_iter().map(|x| x != 0.0).collect())
        }
        other => Err(shape_err(file, key, shape, format!("bool/int/float flags, found type {other}"))),
    }
}

/// `metadata/*` as a flat JSON object: scalars by value, arrays by dtype and shape.
fn read_metadata(g: &hdf5::Group, prefix: &str, out: &mut Map<String, Value>) {
    let Ok(names) = g.member_names() else { return };
    for n in names {
        let key = format!("{prefix}/{n}");
        if let Ok(sub) = g.group(&n) {
            read_metadata(&sub, &key, out);
            continue;
        }
        let Ok(ds) = g.dataset(&n) else { continue };
        let shape = ds.shape();
        let v = if shape.is_empty() {
            if let Ok(s) = ds.read_scalar::<hdf5::types::VarLenUnicode>() {
                json!(s.as_str())
            } else if let Ok(s) = ds.read_scalar::<hdf5::types::VarLenAscii>() {
                json!(s.as_str())
            } else if let Ok(x) = ds.read_scalar::<i64>() {
                json!(x)
            } else if let Ok(x) = ds.read_scalar::<f64>() {
                json!(x)
            } else {
                json!({"shape": shape})
            }
        } else {
            let dt = ds.dtype().and_then(|t| t.to_descriptor()).map(|d| d.to_string()).unwrap_or_default();
            json!({"dtype": dt, "shape": shape})
        };
        out.insert(key, v);
    }
}

fn detect(file: &Path, f: &hdf5::File) -> Result<InputFormat> {
    if f.link_exists("observations") {
        return Ok(InputFormat::D4rl);
    }
    let names = f.member_names().map_err(|e| h5err(file, e))?;
    if names.iter().any(|n| n.starts_with("episode_")) {
        return Ok(InputFormat::Minari);
    }
    Err(Error::MissingKey {
        file: file.into(),
        key: "observations".into(),
        expected: "a D4RL/DARA layout (flat `observations`, `actions`, …) or Minari `episode_i` groups".into(),
    })
}

/// Reads any supported HDF5 input. `domain` overrides the format's default (D4RL and Minari:
/// target; DARA: source).
/// The `domain` of a layout's rows when none is given: DARA's files hold source (shifted)
/// data, the others target data.
pub fn default_domain(format: InputFormat) -> Domain {
    if format == InputFormat::Dara { Domain::Source } else { Domain::Target }
}

/// The layout `auto` resolves to for this input (D4RL, DARA or Minari).
pub fn detect_format(path: &Path) -> Result<InputFormat> {
    let path = resolve_input(path);
    detect(&path, &open(&path)?)
}

pub fn read_hdf5(path: &Path, format: InputFormat, domain: Option<Domain>) -> Result<Converted> {
    let path = resolve_input(path);
    let f = open(&path)?;
    let fmt = match format {
        InputFormat::Auto => detect(&path, &f)?,
        other => other,
    };
    let mut conv = match fmt {
        InputFormat::Minari => read_minari(&path, &f)?,
        _ => read_flat(&path, &f)?,
    };
    let dom = domain.unwrap_or_else(|| default_domain(fmt));
    conv.table.domain = vec![dom; conv.table.len()];
    conv.report.format = format!("{fmt:?}").to_lowercase();
    conv.report.rows_out = conv.table.len();
    conv.report.episodes = conv.table.episode.last().map_or(0, |e| *e as usize + 1);
    if conv.table.is_empty() {
        return Err(Error::Empty {
            file: path.clone(),
            detail: format!(" after conversion; {} rows in", conv.report.rows_in),
        });
    }
    conv.table.validate(&path)?;
    Ok(conv)
}

fn read_flat(file: &Path, f: &hdf5::File) -> Result<Converted> {
    let (obs, n, obs_dim) = read_matrix(file, f, "observations", None, "float")?;
    if n == 0 {
        return Err(Error::Empty { file: file.into(), detail: ": `observations` has 0 rows".into() });
    }
    let (act, _, act_dim) = read_matrix(file, f, "actions", Some(n), "float")?;
    let rew = read_vector_f32(file, f, "rewards", n)?;
    let term = read_flags(file, f, "terminals", n)?;
    let tout = if f.link_exists("timeouts") { Some(read_flags(file, f, "timeouts", n)?) } else { None };
    check_finite(file, "observations", &obs, obs_dim)?;
    check_finite(file, "actions", &act, act_dim)?;
    check_finite(file, "rewards", &rew, 1)?;
    let infos = if f.link_exists("infos") { f.group("infos").ok() } else { None };
    let qpos = match &infos {
        Some(g) if g.link_exists("qpos") => {
            Some(read_matrix_f64(file, g, "qpos", n).map_err(|e| rename_key(e, "infos/qpos"))?)
        }
        _ => None,
    };
    let qvel = match &infos {
        Some(g) if g.link_exists("qvel") => {
            Some(read_matrix_f64(file, g, "qvel", n).map_err(|e| rename_key(e, "infos/qvel"))?)
        }
        _ => None,
    };
    let mut meta = Map::new();
    if let Ok(g) = f.group("metadata") {
        read_metadata(&g, "metadata", &mut meta);
    }
    let mut rep = ConvertReport { rows_in: n, ..Default::default() };

    let mut t = Transitions { obs_dim, act_dim, ..Default::default() };
    if f.link_exists("next_observations") {
        let (next, _, nd) = read_matrix(file, f, "next_observations", Some(n), "float")?;
        if nd != obs_dim {
            return Err(shape_err(
                file,
                "next_observations",
                vec![n, nd],
                format!("float [{n}, {obs_dim}] like observations"),
            ));
        }
        check_finite(file, "next_observations", &next, obs_dim)?;
        let mut terminals = term;
        let mut timeouts = tout.clone().unwrap_or_else(|| vec![false; n]);
        let mut step = 0u32;
        for i in 0..n {
            if terminals[i] && timeouts[i] {
                timeouts[i] = false;
                rep.terminal_and_timeout += 1;
            }
            step += 1;
            let flagged = terminals[i] || timeouts[i];
            let unflagged_end = !flagged
                && (i + 1 == n
                    || (tout.is_none() && step >= MAX_EPISODE_STEPS)
                    || next[i * obs_dim..(i + 1) * obs_dim] != obs[(i + 1) * obs_dim..(i + 2) * obs_dim]);
            if unflagged_end {
                timeouts[i] = true;
                rep.repaired_timeouts += 1;
            }
            if terminals[i] || timeouts[i] {
                step = 0;
            }
        }
        terminals.truncate(n);
        t.observations = obs;
        t.next_observations = next;
        t.actions = act;
        t.rewards = rew;
        t.terminals = terminals;
        t.timeouts = timeouts;
        t.renumber_episodes();
        t.qpos = qpos;
        t.qvel = qvel;
    } else {
        // d4rl.qlearning_dataset semantics (see the module doc).
        rep.rebuilt_next_observations = true;
        let mut keep = Vec::with_capacity(n);
        let mut terminals = Vec::with_capacity(n);
        let mut timeouts: Vec<bool> = Vec::with_capacity(n);
        let mut ep_step = 0u32;
        for i in 0..n.saturating_sub(1) {
            let final_step = match &tout {
                Some(t) => t[i],
                None => ep_step == MAX_EPISODE_STEPS - 1,
            };
            if term[i] {
                if final_step {
                    rep.terminal_and_timeout += 1;
                }
                keep.push(i);
                terminals.push(true);
                timeouts.push(false);
                ep_step = 0;
                continue;
            }
            if final_step {
                // The kept row before a dropped timeout row ends its episode by truncation.
                if let Some(last) = timeouts.last_mut()
                    && !terminals.last().copied().unwrap_or(true)
                {
                    *last = true;
                }
                rep.dropped_rows += 1;
                ep_step = 0;
                continue;
            }
            keep.push(i);
            terminals.push(false);
            timeouts.push(false);
            ep_step += 1;
        }
        rep.dropped_rows += 1; // the last row has no successor
        if let (Some(last), Some(tl)) = (timeouts.last_mut(), terminals.last())
            && !*tl
            && !*last
        {
            *last = true;
            rep.repaired_timeouts += 1;
        }
        let m = keep.len();
        let mut o = Vec::with_capacity(m * obs_dim);
        let mut nx = Vec::with_capacity(m * obs_dim);
        let mut a = Vec::with_capacity(m * act_dim);
        let mut r = Vec::with_capacity(m);
        for &i in &keep {
            o.extend_from_slice(&obs[i * obs_dim..(i + 1) * obs_dim]);
            nx.extend_from_slice(&obs[(i + 1) * obs_dim..(i + 2) * obs_dim]);
            a.extend_from_slice(&act[i * act_dim..(i + 1) * act_dim]);
            r.push(rew[i]);
        }
        let pick = |m: Option<StateMatrix>| {
            m.map(|m| {
                let mut d = Vec::with_capacity(keep.len() * m.dim);
                for &i in &keep {
                    d.extend_from_slice(&m.data[i * m.dim..(i + 1) * m.dim]);
                }
                StateMatrix { dim: m.dim, data: d }
            })
        };
        t.observations = o;
        t.next_observations = nx;
        t.actions = a;
        t.rewards = r;
        t.terminals = terminals;
        t.timeouts = timeouts;
        t.renumber_episodes();
        t.qpos = pick(qpos);
        t.qvel = pick(qvel);
    }
    Ok(Converted { table: t, metadata: Value::Object(meta), report: rep })
}

fn rename_key(e: Error, full: &str) -> Error {
    match e {
        Error::MissingKey { file, expected, .. } => Error::MissingKey { file, key: full.into(), expected },
        Error::Shape { file, found, expected, .. } => Error::Shape { file, key: full.into(), found, expected },
        other => other,
    }
}

fn read_minari(file: &Path, f: &hdf5::File) -> Result<Converted> {
    let mut eps: Vec<(u64, String)> = f
        .member_names()
        .map_err(|e| h5err(file, e))?
        .into_iter()
        .filter_map(|n| n.strip_prefix("episode_").and_then(|s| s.parse::<u64>().ok()).map(|i| (i, n.clone())))
        .collect();
    eps.sort();
    if eps.is_empty() {
        return Err(Error::Empty { file: file.into(), detail: ": no `episode_i` groups".into() });
    }
    let mut t = Transitions::default();
    let mut rep = ConvertReport::default();
    for (e, (_, name)) in eps.iter().enumerate() {
        let g = f.group(name).map_err(|x| h5err(file, format!("group `{name}`: {x}")))?;
        let k = |s: &str| format!("{name}/{s}");
        let (obs, n1, obs_dim) =
            read_matrix(file, &g, "observations", None, "float").map_err(|x| rename_key(x, &k("observations")))?;
        if n1 < 2 {
            continue;
        }
        let n = n1 - 1;
        let (act, _, act_dim) = read_matrix(file, &g, "actions", Some(n), "float (T rows; observations has T+1)")
            .map_err(|x| rename_key(x, &k("actions")))?;
        let rew = read_vector_f32(file, &g, "rewards", n).map_err(|x| rename_key(x, &k("rewards")))?;
        let term = read_flags(file, &g, "terminations", n).map_err(|x| rename_key(x, &k("terminations")))?;
        let mut trunc = read_flags(file, &g, "truncations", n).map_err(|x| rename_key(x, &k("truncations")))?;
        if t.obs_dim != 0 && (t.obs_dim != obs_dim || t.act_dim != act_dim) {
            return Err(shape_err(
                file,
                &k("observations"),
                vec![n1, obs_dim],
                format!("[T+1, {}] like the first episode", t.obs_dim),
            ));
        }
        check_finite(file, &k("observations"), &obs, obs_dim)?;
        check_finite(file, &k("actions"), &act, act_dim)?;
        check_finite(file, &k("rewards"), &rew, 1)?;
        t.obs_dim = obs_dim;
        t.act_dim = act_dim;
        rep.rows_in += n;
        for i in 0..n {
            if term[i] && trunc[i] {
                trunc[i] = false;
                rep.terminal_and_timeout += 1;
            }
        }
        if !term[n - 1] && !trunc[n - 1] {
            trunc[n - 1] = true;
            rep.repaired_timeouts += 1;
        }
        // Rows after an early terminal/truncation inside one group would be a broken file.
        if let Some(p) = (0..n - 1).find(|&i| term[i] || trunc[i]) {
            return Err(Error::Invalid(format!(
                "{}: `{name}` ends at step {p} but has {n} steps (expected one episode per group)",
                file.display()
            )));
        }
        t.observations.extend_from_slice(&obs[..n * obs_dim]);
        t.next_observations.extend_from_slice(&obs[obs_dim..]);
        t.actions.extend_from_slice(&act);
        t.rewards.extend_from_slice(&rew);
        t.terminals.extend_from_slice(&term);
        t.timeouts.extend_from_slice(&trunc);
        t.episode.extend(std::iter::repeat_n(e as u32, n));
        t.step.extend(0..n as u32);
    }
    // Renumber densely (skipped empty episodes).
    let ends: Vec<bool> = t.terminals.iter().zip(&t.timeouts).map(|(a, b)| *a || *b).collect();
    let (ep, _) = number_episodes(&ends);
    t.episode = ep;
    let mut meta = Map::new();
    if let Some(dir) = file.parent()
        && let Ok(s) = std::fs::read_to_string(dir.join("metadata.json"))
        && let Ok(v) = serde_json::from_str::<Value>(&s)
    {
        meta.insert("minari".into(), v);
    }
    Ok(Converted { table: t, metadata: Value::Object(meta), report: rep })
}
