"""Compares `cari env replay` output (read with polars) with gymnasium's; prints the maxima,
exits non-zero unless observations and rewards are identical and all flags agree."""
import sys

import numpy as np
import polars as pl

out, expected = sys.argv[1:3]
d = pl.read_parquet(out)
e = np.load(expected)
obs = d["observations"].to_numpy()
assert obs.shape == e["observations"].shape, (obs.shape, e["observations"].shape)
dobs = np.abs(obs - e["observations"]).max()
drew = np.abs(d["rewards"].to_numpy() - e["rewards"]).max()
flags = int((d["terminated"].to_numpy() != e["terminated"]).sum() + (d["truncated"].to_numpy() != e["truncated"]).sum())
eps = int((d["episode"].to_numpy() != e["episode"]).sum())
ended = int(e["terminated"].sum() + e["truncated"].sum())
print(f"steps={len(obs)} ended={ended} max_dobs={dobs} max_drew={drew} flag_mismatch={flags} episode_mismatch={eps}")
assert dobs == 0 and drew == 0 and flags == 0 and eps == 0
assert ended > 5, "want terminations in the check"
