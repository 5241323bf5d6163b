"""Reads a cari Parquet file with Python polars and checks it against the arrays that
make_h5.py wrote. Prints a JSON summary; exits non-zero on any mismatch.

usage: check_parquet.py OUT.parquet REF.npz LAYOUT
"""
import json
import sys

import numpy as np
import polars as pl

path, ref, layout = sys.argv[1:4]
df = pl.read_parquet(path)
r = np.load(ref)
O = r["observations"].shape[1]
A = r["actions"].shape[1]
schema = {k: str(v) for k, v in df.schema.items()}
assert df.schema["observations"] == pl.Array(pl.Float32, O), schema
assert df.schema["next_observations"] == pl.Array(pl.Float32, O), schema
assert df.schema["actions"] == pl.Array(pl.Float32, A), schema
assert df.schema["rewards"] == pl.Float32, schema
assert df.schema["terminals"] == pl.Boolean and df.schema["timeouts"] == pl.Boolean, schema
assert df.schema["episode"] == pl.UInt32 and df.schema["step"] == pl.UInt32, schema
obs = df["observations"].to_numpy()
nxt = df["next_observations"].to_numpy()
act = df["actions"].to_numpy()
rew = df["rewards"].to_numpy()
term = df["terminals"].to_numpy()
tout = df["timeouts"].to_numpy()

def same(a, b, what):
    assert a.shape == b.shape, (what, a.shape, b.shape)
    assert a.dtype == b.dtype, (what, a.dtype, b.dtype)
    assert a.tobytes() == b.tobytes(), f"{what} differs bit-wise"

if layout in ("d4rl-v2", "dara", "minari"):
    same(obs, r["observations"], "observations")
    same(nxt, r["next_observations"], "next_observations")
    same(act, r["actions"], "actions")
    same(rew, r["rewards"], "rewards")
    same(term, r["terminals"], "terminals")
    assert (tout == (r["timeouts"] & ~r["terminals"])).all(), "timeouts"
else:
    # qlearning_dataset rebuild: next = obs[i+1]; rows at timeouts (and the last row) dropped.
    N = len(r["observations"])
    keep = []
    ep_step = 0
    has_t = layout == "d4rl-v0-timeouts"
    for i in range(N - 1):
        final = r["timeouts"][i] if has_t else ep_step == 999
        if r["terminals"][i]:
            keep.append(i); ep_step = 0; continue
        if final:
            ep_step = 0; continue
        keep.append(i); ep_step += 1
    keep = np.array(keep)
    same(obs, r["observations"][keep], "observations")
    same(nxt, r["observations"][keep + 1], "next_observations (rebuilt)")
    same(act, r["actions"][keep], "actions")
    same(rew, r["rewards"][keep], "rewards")
    same(term, r["terminals"][keep], "terminals")
if layout == "d4rl-v2":
    assert df.schema["qpos"] == pl.Array(pl.Float64, 6), schema
    same(df["qpos"].to_numpy(), r["qpos"].astype(np.float64), "qpos")
# Episodes: every episode ends with a flag; steps count from 0.
ends = term | tout
assert ends[-1], "last row must end an episode"
ep = df["episode"].to_numpy()
st = df["step"].to_numpy()
assert ep[0] == 0 and st[0] == 0
assert ((np.diff(ep.astype(np.int64)) == 1) == ends[:-1]).all(), "episode ids advance exactly at ends"
meta = pl.read_parquet_metadata(path)
assert "cari.provenance" in meta and "ARROW:schema" in meta, list(meta)
prov = json.loads(meta["cari.provenance"])
print(json.dumps({"rows": df.height, "episodes": int(ep[-1]) + 1, "schema": schema, "stage": prov["stage"],
                  "domain": df["domain"].unique().to_list()}))
