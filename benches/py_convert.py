"""The converter a user would otherwise write: h5py + pyarrow, same schema and settings as cari
(FixedSizeList<float32>, zstd(3), dictionary off, 256 Ki-row row groups)."""
import sys

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

inp, out = sys.argv[1:3]
with h5py.File(inp) as f:
    d = {k: f[k][:] for k in ["observations", "actions", "next_observations", "rewards", "terminals", "timeouts"]}
n = len(d["rewards"])
ends = d["terminals"] | d["timeouts"]
ep = np.concatenate([[0], np.cumsum(ends)[:-1]]).astype(np.uint32)
cols = {}
for k, v in d.items():
    cols[k] = pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1]) if v.ndim == 2 else pa.array(v)
cols["episode"] = pa.array(ep)
cols["domain"] = pa.array(["target"] * n)
pq.write_table(pa.table(cols), out, compression="zstd", compression_level=3, use_dictionary=["domain"], row_group_size=256 * 1024)
