"""Reference side of the bit-exactness check: runs gymnasium 1.4.0 v4 Hopper/Walker2d with
explicit initial states and float64 actions, resetting to the next initial state on
termination or truncation, and saves inputs and results.

usage: gym_xcheck.py ENV OUTDIR [--steps T] [--mass BODY=FACTOR ...] [--seed S]
writes OUTDIR/init.npy [n, nq+nv], OUTDIR/actions.npy [T, act], OUTDIR/expected.npz
"""
import argparse
import os
import warnings

warnings.filterwarnings("ignore")
import gymnasium as gym
import numpy as np

p = argparse.ArgumentParser()
p.add_argument("env", choices=["hopper", "walker2d"])
p.add_argument("outdir")
p.add_argument("--steps", type=int, default=1500)
p.add_argument("--mass", action="append", default=[])
p.add_argument("--seed", type=int, default=0)
a = p.parse_args()
os.makedirs(a.outdir, exist_ok=True)
env = gym.make({"hopper": "Hopper-v4", "walker2d": "Walker2d-v4"}[a.env])
u = env.unwrapped
m = u.model
for spec in a.mass:
    body, f = spec.split("=")
    f = float(f)
    if body == "*":
        m.body_mass[1:] *= f
    else:
        m.body_mass[m.body(body).id] *= f
rng = np.random.default_rng(a.seed)
n_init = a.steps + 1
nq, nv = m.nq, m.nv
init = np.concatenate(
    [u.init_qpos + rng.uniform(-5e-3, 5e-3, size=(n_init, nq)), u.init_qvel + rng.uniform(-5e-3, 5e-3, size=(n_init, nv))], axis=1
)
acts = rng.uniform(-1, 1, size=(a.steps, env.action_space.shape[0]))  # float64
obs_l, rew_l, term_l, trunc_l, ep_l = [], [], [], [], []
ep = 0
env.reset(seed=a.seed)
u.set_state(init[0, :nq], init[0, nq:])
for t in range(a.steps):
    o, r, term, trunc, _ = env.step(acts[t])
    obs_l.append(o); rew_l.append(r); term_l.append(term); trunc_l.append(trunc); ep_l.append(ep)
    if term or trunc:
        ep += 1
        env.reset()
        u.set_state(init[ep, :nq], init[ep, nq:])
np.save(os.path.join(a.outdir, "init.npy"), init)
np.save(os.path.join(a.outdir, "actions.npy"), acts)
np.savez(os.path.join(a.outdir, "expected.npz"), observations=np.array(obs_l, np.float64), rewards=np.array(rew_l, np.float64),
         terminated=np.array(term_l), truncated=np.array(trunc_l), episode=np.array(ep_l, np.uint32))
print(f"episodes={ep} steps={a.steps}")
