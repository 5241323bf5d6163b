"""One d3rlpy 2.8.1 run for `benches/learners.py`: BCQ, TD3+BC or IQL on a D4RL-layout HDF5 file,
then an evaluation in gymnasium's v4 env (the original dynamics, as `cari train` evaluates).

Runs in .venv-d3rlpy (scripts/setup-d3rlpy.sh). The hyperparameters are set to cari's defaults
(pipelines/base.toml [learner.*]), which are the papers' own; where d3rlpy's default differs it is
named below. Prints one JSON object: steps/s of the training loop (d3rlpy's `fit` between its first
and last step callback: sampling, update and its per-step logging), the return and the D4RL
normalized score.
"""
import argparse
import json
import os
import sys
import tempfile
import time

p = argparse.ArgumentParser()
p.add_argument("--data", required=True, help="D4RL-layout HDF5 (observations, actions, rewards, terminals, timeouts)")
p.add_argument("--algo", required=True, choices=["bcq", "td3bc", "iql"])
p.add_argument("--env", required=True, choices=["hopper", "walker2d"])
p.add_argument("--steps", type=int, required=True)
p.add_argument("--seed", type=int, default=0)
p.add_argument("--episodes", type=int, default=10)
p.add_argument("--threads", type=int, default=1)
a = p.parse_args()

os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
import h5py  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(a.threads)
import d3rlpy  # noqa: E402
import gymnasium  # noqa: E402

# D4RL reference returns (d4rl/infos.py REF_MIN_SCORE / REF_MAX_SCORE), as src/envs/mod.rs.
REF = {"hopper": (-20.272305, 3234.3), "walker2d": (1.629008, 4592.3)}
GYM_ID = {"hopper": "Hopper-v4", "walker2d": "Walker2d-v4"}

with h5py.File(a.data, "r") as f:
    obs = f["observations"][:].astype(np.float32)
    act = f["actions"][:].astype(np.float32)
    rew = f["rewards"][:].astype(np.float32)
    term = f["terminals"][:].astype(np.float32)
    tout = f["timeouts"][:].astype(np.float32)
# d3rlpy ends an episode at a terminal or a timeout; our generated files mark the cut last
# episode as a timeout, so every row belongs to a finished episode.
dataset = d3rlpy.dataset.MDPDataset(obs, act, rew, term, timeouts=tout)
d3rlpy.seed(a.seed)
enc = d3rlpy.models.encoders.VectorEncoderFactory
if a.algo == "bcq":
    # sfujim/BCQ continuous_BCQ/BCQ.py: 400-300 actor and critics, 750-750 VAE, φ 0.05, λ 0.75,
    # Adam 1e-3, batch 100 (d3rlpy's defaults apart from the widths, 256-256 there). d3rlpy uses
    # one n_action_samples for the target and for acting; cari samples 10 for the target and
    # 100 when acting. 10 here, so both do the same work per update.
    algo = d3rlpy.algos.BCQConfig(
        actor_encoder_factory=enc([400, 300]),
        critic_encoder_factory=enc([400, 300]),
        imitator_encoder_factory=enc([750, 750]),
        batch_size=100,
        lam=0.75,
        action_flexibility=0.05,
        n_action_samples=10,
        beta=0.5,
    ).create(device="cpu:0")
elif a.algo == "td3bc":
    # sfujim/TD3_BC main.py: α 2.5, states normalised, noise 0.2 clipped at 0.5, actor every 2.
    algo = d3rlpy.algos.TD3PlusBCConfig(
        alpha=2.5,
        batch_size=256,
        update_actor_interval=2,
        target_smoothing_sigma=0.2,
        target_smoothing_clip=0.5,
        observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(),
    ).create(device="cpu:0")
else:
    # ikostrikov/implicit_q_learning: expectile 0.7, β 3.0, weights ≤ 100, the actor's cosine
    # schedule over the run, rewards × 1000 / (max − min episode return) (d3rlpy's
    # reproductions/offline/iql.py sets the same).
    algo = d3rlpy.algos.IQLConfig(
        expectile=0.7,
        weight_temp=3.0,
        max_weight=100.0,
        batch_size=256,
        actor_optim_factory=d3rlpy.optimizers.AdamFactory(
            lr_scheduler_factory=d3rlpy.optimizers.CosineAnnealingLRFactory(T_max=a.steps)
        ),
        reward_scaler=d3rlpy.preprocessing.ReturnBasedRewardScaler(multiplier=1000.0),
    ).create(device="cpu:0")

marks = []


def tick(_algo, _epoch, step):
    if step == 1 or step == a.steps:
        marks.append(time.perf_counter())


with tempfile.TemporaryDirectory() as logs:
    t0 = time.perf_counter()
    algo.fit(
        dataset,
        n_steps=a.steps,
        n_steps_per_epoch=min(a.steps, 10000),
        show_progress=False,
        logger_adapter=d3rlpy.logging.FileAdapterFactory(root_dir=logs),
        callback=tick,
    )
    fit_s = time.perf_counter() - t0
loop_s = marks[-1] - marks[0] if len(marks) == 2 else fit_s

env = gymnasium.make(GYM_ID[a.env])
returns, lengths = [], []
for i in range(a.episodes):
    o, _ = env.reset(seed=10_000 * (a.seed + 1) + i)
    done, ret, n = False, 0.0, 0
    while not done:
        o, r, terminated, truncated, _ = env.step(algo.predict(o[None].astype(np.float32))[0])
        ret, n, done = ret + float(r), n + 1, terminated or truncated
    returns.append(ret)
    lengths.append(n)
lo, hi = REF[a.env]
mean = float(np.mean(returns))
json.dump(
    {
        "algo": a.algo,
        "seed": a.seed,
        "steps": a.steps,
        "steps_per_s": (a.steps - 1) / max(loop_s, 1e-9),
        "fit_s": fit_s,
        "return_mean": mean,
        "length_mean": float(np.mean(lengths)),
        "normalized_score": 100.0 * (mean - lo) / (hi - lo),
        "torch": torch.__version__,
        "d3rlpy": d3rlpy.__version__,
    },
    sys.stdout,
)
print()
