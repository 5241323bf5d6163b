"""gymnasium 1.4.0 v4 env steps per CPU-second with uniform float64 actions, resetting on
termination/truncation (the reference for cari's env bench). usage: gym_steps.py ENV STEPS"""
import json
import sys
import time
import warnings

warnings.filterwarnings("ignore")
import gymnasium as gym
import numpy as np

name, steps = sys.argv[1], int(sys.argv[2])
env = gym.make({"hopper": "Hopper-v4", "walker2d": "Walker2d-v4"}[name])
rng = np.random.default_rng(0)
env.reset(seed=0)
acts = rng.uniform(-1, 1, size=(steps, env.action_space.shape[0]))
c0, w0 = time.process_time(), time.perf_counter()
for t in range(steps):
    _, _, term, trunc, _ = env.step(acts[t])
    if term or trunc:
        env.reset()
cpu, wall = time.process_time() - c0, time.perf_counter() - w0
print(json.dumps({"steps": steps, "cpu_s": cpu, "wall_s": wall}))
