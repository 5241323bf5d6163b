"""Writes small HDF5 datasets in the layouts cari reads, with h5py (as D4RL/DARA/Minari do).

usage: make_h5.py LAYOUT OUT [--rows N] [--obs D] [--act A] [--seed S] [--bad KIND]
layouts: d4rl-v2 (all keys + infos/metadata, gzip), d4rl-v0 (no next_observations, no timeouts),
         d4rl-v0-timeouts (no next_observations, with timeouts), dara (flat keys, float32 terminals),
         minari (episode_i groups, T+1 observations)
--bad: missing-actions, rank-rewards, short-actions, nan-obs, empty
Also writes OUT.npz with the arrays as written (for bit-exact checks).
"""
import argparse

import h5py
import numpy as np

p = argparse.ArgumentParser()
p.add_argument("layout")
p.add_argument("out")
p.add_argument("--rows", type=int, default=3000)
p.add_argument("--obs", type=int, default=11)
p.add_argument("--act", type=int, default=3)
p.add_argument("--seed", type=int, default=0)
p.add_argument("--bad", default="")
p.add_argument("--episode-len", type=int, default=0, help="fixed episode length (0: random ends)")
a = p.parse_args()
rng = np.random.default_rng(a.seed)
N, O, A = a.rows, a.obs, a.act

# Episodes: random terminals, timeouts at 1000 steps (or fixed lengths).
terminals = np.zeros(N, bool)
timeouts = np.zeros(N, bool)
step = 0
for i in range(N):
    step += 1
    if a.episode_len:
        if step == a.episode_len:
            timeouts[i] = True
            step = 0
    elif step == 1000:
        timeouts[i] = True
        step = 0
    elif rng.random() < 0.004:
        terminals[i] = True
        step = 0
terminals[N - 1] = False
timeouts[N - 1] = True
obs_all = np.cumsum(rng.normal(0, 0.05, size=(N + 1, O)).astype(np.float32), axis=0, dtype=np.float32)
obs = obs_all[:-1].copy()
nxt = obs_all[1:].copy()
# Episode starts: next_obs of an episode's last row is not the next row's obs.
ends = np.where(terminals | timeouts)[0]
off = np.concatenate([[0], np.cumsum(terminals | timeouts)[:-1]]).astype(np.float32)[:, None]
obs += off
nxt += off
actions = rng.uniform(-1, 1, size=(N, A)).astype(np.float32)
rewards = rng.normal(1, 0.5, size=N).astype(np.float32)
qpos = rng.normal(size=(N, 6)).astype(np.float32)
qvel = rng.normal(size=(N, 6)).astype(np.float32)

if a.bad == "nan-obs":
    obs[7, 2] = np.nan
    nxt[6, 2] = np.nan
if a.bad == "empty":
    obs, nxt, actions, rewards, terminals, timeouts = obs[:0], nxt[:0], actions[:0], rewards[:0], terminals[:0], timeouts[:0]

kw = dict(compression="gzip")
with h5py.File(a.out, "w") as f:
    if a.layout == "minari":
        starts = np.concatenate([[0], ends[:-1] + 1])
        for k, (s, e) in enumerate(zip(starts, ends)):
            g = f.create_group(f"episode_{k}")
            g.attrs["id"] = k
            g.attrs["total_steps"] = int(e - s + 1)
            g["observations"] = np.concatenate([obs[s : e + 1], nxt[e : e + 1]])
            g["actions"] = actions[s : e + 1]
            g["rewards"] = rewards[s : e + 1].astype(np.float64)
            g["terminations"] = terminals[s : e + 1]
            g["truncations"] = timeouts[s : e + 1]
    else:
        f.create_dataset("observations", data=obs, **kw)
        if a.bad != "missing-actions":
            act_w = actions[:-1] if a.bad == "short-actions" else actions
            f.create_dataset("actions", data=act_w, **kw)
        if a.bad == "rank-rewards":
            f.create_dataset("rewards", data=np.stack([rewards, rewards], 1), **kw)
        else:
            f.create_dataset("rewards", data=rewards, **kw)
        if a.layout == "dara":
            f.create_dataset("terminals", data=terminals.astype(np.float32), **kw)
        else:
            f.create_dataset("terminals", data=terminals, **kw)
        if a.layout in ("d4rl-v2", "dara", "d4rl-v0-timeouts"):
            f.create_dataset("timeouts", data=timeouts, **kw)
        if a.layout in ("d4rl-v2", "dara"):
            f.create_dataset("next_observations", data=nxt, **kw)
        if a.layout == "d4rl-v2":
            f.create_dataset("infos/qpos", data=qpos, **kw)
            f.create_dataset("infos/qvel", data=qvel, **kw)
            f.create_dataset("infos/action_log_probs", data=rng.normal(size=N).astype(np.float32), **kw)
            f["metadata/algorithm"] = "SAC"
            f["metadata/iteration"] = np.int64(1000000)
            f.create_dataset("metadata/policy/fc0/weight", data=np.zeros((256, O), np.float32))
np.savez(a.out + ".npz", observations=obs, next_observations=nxt, actions=actions, rewards=rewards,
         terminals=terminals, timeouts=timeouts, qpos=qpos, qvel=qvel)
