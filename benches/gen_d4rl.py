"""Writes a D4RL-layout HDF5 file like D4RL's own (gzip, hopper widths) for the convert bench."""
import sys

import h5py
import numpy as np

out, n = sys.argv[1], int(sys.argv[2])
O, A = 11, 3
rng = np.random.default_rng(0)
obs = np.cumsum(rng.normal(0, 0.05, size=(n + 1, O)).astype(np.float32), axis=0, dtype=np.float32)
term = rng.random(n) < 0.002
tout = np.zeros(n, bool)
tout[999::1000] = True
kw = dict(compression="gzip")
with h5py.File(out, "w") as f:
    f.create_dataset("observations", data=obs[:-1], **kw)
    f.create_dataset("next_observations", data=obs[1:], **kw)
    f.create_dataset("actions", data=rng.uniform(-1, 1, size=(n, A)).astype(np.float32), **kw)
    f.create_dataset("rewards", data=rng.normal(size=n).astype(np.float32), **kw)
    f.create_dataset("terminals", data=term, **kw)
    f.create_dataset("timeouts", data=tout, **kw)
    f["metadata/algorithm"] = "SAC"
