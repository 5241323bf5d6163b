//! The cross-domain mix of CDG's `get_data` (`YanasGH/CDG: cari/utils/dataset_utils.py`):
//! keep the first ⌊N_target · fraction⌋ target rows (medium-expert: half of them from the
//! start and half from the end, the medium and expert parts), then append the whole source set.
//! The mix carries ROMI's return weight per row (`weight`) and `horizon = 0`.

use super::Transitions;
use crate::error::{Error, Result};
use std::path::Path;

/// What the mix kept, for the manifest.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MixReport {
    /// Target rows in the input.
    pub target_rows_in: usize,
    /// Target rows kept.
    pub target_rows: usize,
    /// Source rows (all of them).
    pub source_rows: usize,
    /// Whether the medium-expert rule (both ends) was applied.
    pub both_ends: bool,
}

/// Number of target rows kept: ⌊n · fraction⌋, computed so that 0.1 · 1000 is exactly 100.
pub fn kept_rows(n: usize, fraction: f64) -> usize {
    ((n as f64 * fraction) + 1e-9).floor() as usize
}

/// Builds the mix. `both_ends` selects the medium-expert rule. Episodes cut by the selection
/// get a timeout on their last kept row, so every episode in the output ends with a flag.
pub fn mix(
    target: &Transitions,
    source: &Transitions,
    fraction: f64,
    both_ends: bool,
    tpath: &Path,
    spath: &Path,
) -> Result<(Transitions, MixReport)> {
    if !(fraction > 0.0 && fraction <= 1.0) {
        return Err(Error::Invalid(format!("--target-fraction must be in (0, 1], got {fraction}")));
    }
    for (what, a, b) in
        [("observation width", target.obs_dim, source.obs_dim), ("action width", target.act_dim, source.act_dim)]
    {
        if a != b {
            return Err(Error::Mismatch {
                what: what.into(),
                a: tpath.into(),
                a_val: a.to_string(),
                b: spath.into(),
                b_val: b.to_string(),
            });
        }
    }
    let n = target.len();
    let num = kept_rows(n, fraction);
    let idx: Vec<usize> = if both_ends {
        let h = num / 2;
        (0..h).chain(n - h..n).collect()
    } else {
        (0..num).collect()
    };
    if idx.is_empty() {
        return Err(Error::Empty {
            file: tpath.into(), detail: format!(": ⌊{n} · {fraction}⌋ = 0 target rows kept")
        });
    }
    let mut t = target.select(&idx);
    // Close episodes cut by the selection (the last row of each kept block).
    let mut block_ends = vec![idx.len() - 1];
    if both_ends && num / 2 > 0 {
        block_ends.push(num / 2 - 1);
    }
    for e in block_ends {
        if !t.terminals[e] {
            t.timeouts[e] = true;
        }
    }
    let ends: Vec<bool> = t.terminals.iter().zip(&t.timeouts).map(|(a, b)| *a || *b).collect();
    t.episode = super::number_episodes(&ends).0;
    let rep = MixReport { target_rows_in: n, target_rows: t.len(), source_rows: source.len(), both_ends };
    t.append(source)?;
    // ROMI's return weights over the mixed trajectories, and horizon 0 (= real), so real and
    // imagined shards share one schema and `pl.scan_parquet(dir, hive_partitioning=True)` reads
    // D_total without options.
    t.weight = Some(t.return_weights());
    t.horizon = Some(vec![0; t.len()]);
    Ok((t, rep))
}
