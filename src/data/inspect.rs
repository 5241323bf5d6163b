//! Summary statistics of a table or a directory of shards (`cari inspect`).

use super::hdf5io::{InputFormat, read_hdf5};
use super::parquet::{dataset_files, read_table};
use super::{Domain, Transitions};
use crate::error::Result;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

/// min / mean / max of a column, and its 0.1 % and 99.9 % quantiles: imagined rows can hold a
/// few values far outside the data (a reverse rollout drifting off), which the extremes show
/// and the quantiles tell apart from a shifted bulk.
#[derive(Debug, Clone, Serialize)]
pub struct Range {
    /// Smallest value.
    pub min: f64,
    /// 0.1 % quantile (linear between order statistics, as numpy's default).
    pub p0_1: f64,
    /// Mean value.
    pub mean: f64,
    /// 99.9 % quantile.
    pub p99_9: f64,
    /// Largest value.
    pub max: f64,
}

impl Range {
    fn of(mut v: Vec<f64>) -> Option<Range> {
        let n = v.len();
        if n == 0 {
            return None;
        }
        let (mut lo, mut hi, mut s) = (f64::INFINITY, f64::NEG_INFINITY, 0.0);
        for &x in &v {
            lo = lo.min(x);
            hi = hi.max(x);
            s += x;
        }
        let (p0_1, p99_9) = (quantile(&mut v, 0.001), quantile(&mut v, 0.999));
        Some(Range { min: lo, p0_1, mean: s / n as f64, p99_9, max: hi })
    }
}

/// The `q` quantile of `v` (non-empty), interpolated linearly between the two order statistics
/// around `q·(n − 1)`; reorders `v` (two selections, no full sort).
#[doc(hidden)]
pub fn quantile(v: &mut [f64], q: f64) -> f64 {
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (i, frac) = (pos.floor() as usize, pos - pos.floor());
    let (_, &mut a, rest) = v.select_nth_unstable_by(i, f64::total_cmp);
    // Exact order statistic: no interpolation (an infinite neighbour would make it NaN).
    if frac == 0.0 {
        return a;
    }
    // The next order statistic is the smallest value above the i-th.
    let b = rest.iter().copied().min_by(f64::total_cmp).unwrap_or(a);
    a + (b - a) * frac
}

/// What `cari inspect` reports.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Files read.
    pub files: usize,
    /// Rows in all files.
    pub rows: usize,
    /// Episodes (per file, summed).
    pub episodes: usize,
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Episode returns.
    pub returns: Option<Range>,
    /// Rows with `terminals`.
    pub terminals: usize,
    /// Rows with `timeouts`.
    pub timeouts: usize,
    /// Rows per domain.
    pub domains: BTreeMap<String, usize>,
    /// Rows per hive partition `source=...` (D_total directories).
    pub partitions: BTreeMap<String, usize>,
    /// Per column: min, quantiles, mean and max over all entries.
    pub columns: BTreeMap<String, Range>,
    /// Per observation dimension: the same.
    pub observation_dims: Vec<Range>,
}

fn add(cols: &mut BTreeMap<String, Vec<f64>>, name: &str, v: impl Iterator<Item = f64>) {
    cols.entry(name.into()).or_default().extend(v);
}

/// HDF5's 8-byte signature at offset 0 (the common case of a file without a user block).
fn is_hdf5(path: &Path) -> bool {
    let mut sig = [0u8; 8];
    std::fs::File::open(path).and_then(|mut f| std::io::Read::read_exact(&mut f, &mut sig)).is_ok()
        && sig == *b"\x89HDF\r\n\x1a\n"
}

/// Reads every file under `path` and summarises it: a Parquet file or directory of shards, or
/// one HDF5 input (D4RL, DARA or Minari layout, read as `cari convert` reads it) so a generated
/// or downloaded dataset can be checked before it is converted.
pub fn inspect(path: &Path) -> Result<Summary> {
    let files = dataset_files(path)?;
    let mut vals: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let mut returns = Vec::new();
    let mut s = Summary {
        files: files.len(),
        rows: 0,
        episodes: 0,
        obs_dim: 0,
        act_dim: 0,
        returns: None,
        terminals: 0,
        timeouts: 0,
        domains: BTreeMap::new(),
        partitions: BTreeMap::new(),
        columns: BTreeMap::new(),
        observation_dims: Vec::new(),
    };
    let mut per_dim: Vec<Vec<f64>> = Vec::new();
    for f in &files {
        let t: Transitions = if is_hdf5(f) { read_hdf5(f, InputFormat::Auto, None)?.table } else { read_table(f)? };
        s.rows += t.len();
        s.obs_dim = t.obs_dim;
        s.act_dim = t.act_dim;
        let rets = t.episode_returns();
        s.episodes += rets.len();
        returns.extend(rets);
        s.terminals += t.terminals.iter().filter(|x| **x).count();
        s.timeouts += t.timeouts.iter().filter(|x| **x).count();
        for d in [Domain::Source, Domain::Target] {
            let c = t.domain.iter().filter(|x| **x == d).count();
            if c > 0 {
                *s.domains.entry(d.as_str().into()).or_default() += c;
            }
        }
        let part = f.strip_prefix(path).ok().and_then(|r| {
            r.components()
                .find_map(|c| c.as_os_str().to_str().and_then(|s| s.strip_prefix("source=")).map(str::to_owned))
        });
        if let Some(p) = part {
            *s.partitions.entry(p).or_default() += t.len();
        }
        add(&mut vals, "observations", t.observations.iter().map(|x| *x as f64));
        add(&mut vals, "actions", t.actions.iter().map(|x| *x as f64));
        add(&mut vals, "next_observations", t.next_observations.iter().map(|x| *x as f64));
        add(&mut vals, "rewards", t.rewards.iter().map(|x| *x as f64));
        add(&mut vals, "step", t.step.iter().map(|x| *x as f64));
        if let Some(w) = &t.weight {
            add(&mut vals, "weight", w.iter().map(|x| *x as f64));
        }
        if let Some(h) = &t.horizon {
            add(&mut vals, "horizon", h.iter().map(|x| *x as f64));
        }
        per_dim.resize(t.obs_dim, Vec::new());
        for i in 0..t.len() {
            for (d, x) in t.obs(i).iter().enumerate() {
                per_dim[d].push(*x as f64);
            }
        }
    }
    s.returns = Range::of(returns);
    s.columns = vals.into_iter().filter_map(|(k, v)| Range::of(v).map(|r| (k, r))).collect();
    s.observation_dims = per_dim.into_iter().filter_map(Range::of).collect();
    Ok(s)
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "files      {}", self.files)?;
        writeln!(f, "rows       {}", self.rows)?;
        writeln!(f, "episodes   {}", self.episodes)?;
        writeln!(f, "obs_dim    {}   act_dim {}", self.obs_dim, self.act_dim)?;
        writeln!(f, "terminals  {}   timeouts {}", self.terminals, self.timeouts)?;
        if let Some(r) = &self.returns {
            writeln!(f, "returns    min {:.3}  mean {:.3}  max {:.3}", r.min, r.mean, r.max)?;
        }
        let dom: Vec<String> = self.domains.iter().map(|(k, v)| format!("{k}={v}")).collect();
        writeln!(f, "domains    {}", dom.join("  "))?;
        if !self.partitions.is_empty() {
            let p: Vec<String> = self.partitions.iter().map(|(k, v)| format!("source={k}: {v}")).collect();
            writeln!(f, "partitions {}", p.join("  "))?;
        }
        writeln!(f, "{:<18} {:>14} {:>14} {:>14} {:>14} {:>14}", "column", "min", "p0.1", "mean", "p99.9", "max")?;
        for (k, r) in &self.columns {
            writeln!(
                f,
                "{:<18} {:>14.5} {:>14.5} {:>14.5} {:>14.5} {:>14.5}",
                k, r.min, r.p0_1, r.mean, r.p99_9, r.max
            )?;
        }
        Ok(())
    }
}
