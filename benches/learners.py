"""Learners beside d3rlpy 2.8.1 (issue 23 item 7): BCQ, TD3+BC and IQL on one generated target
dataset, cari's `train` against d3rlpy's `fit`, at 1 thread, the same steps and seeds.

- the dataset: `cari generate` with the committed hopper-original SAC run's medium policy (the
  D4RL hopper-medium protocol, 200k rows as PROFILE=local), converted to Parquet for cari; d3rlpy
  reads the same HDF5 file;
- speed: per learner, cari and d3rlpy one after the other (never two at once), --speed-steps
  steps at 1 thread, best of --repeat: steps/s of the training loop alone (sampling, update,
  logging; no evaluation);
- score: per learner and seed, cari (`--imagined-per-batch 0`: real rows only, evaluated once
  after the last step) and d3rlpy (benches/d3rlpy_train.py) for --steps steps at 1 thread each,
  --jobs runs at once (their steps/s are recorded but not the speed figure): the D4RL normalized
  score of the final policy over --episodes episodes in the original dynamics (cari: its own
  envs; d3rlpy: gymnasium's v4, which ours match bit for bit).

Every finished run is appended to data/bench/learners/runs.jsonl and skipped when the script is
run again with the same settings, so a cut run resumes. Prints a Markdown table; writes
benches/learners.json.
"""
import argparse
import concurrent.futures
import json
import os
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CARI = os.path.join(ROOT, "target/release/cari")
DPY = os.path.join(ROOT, ".venv-d3rlpy/bin/python")
p = argparse.ArgumentParser()
p.add_argument("--steps", type=int, default=20_000)
p.add_argument("--seeds", type=int, default=3)
p.add_argument("--episodes", type=int, default=10)
p.add_argument("--rows", type=int, default=200_000)
p.add_argument("--learners", default="bcq,td3bc,iql")
p.add_argument("--env", default="hopper", choices=["hopper", "walker2d"])
p.add_argument("--speed-steps", type=int, default=2000)
p.add_argument("--repeat", type=int, default=2)
p.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 1)))
a = p.parse_args()
if not os.path.exists(DPY):
    sys.exit("d3rlpy venv missing: run scripts/setup-d3rlpy.sh (make bench does)")

work = os.path.join(ROOT, "data/bench/learners")
os.makedirs(work, exist_ok=True)
h5 = os.path.join(work, f"{a.env}-medium-{a.rows}.hdf5")
pq = h5.replace(".hdf5", ".parquet")


def sh(cmd, env=None):
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if r.returncode != 0:
        sys.exit(f"failed ({r.returncode}): {' '.join(cmd)}\n{r.stderr[-4000:]}")
    return r.stdout


if not os.path.exists(pq):
    print(f"generating {a.rows} rows of {a.env}-medium ...", file=sys.stderr)
    sh([CARI, "-q", "generate", "--env", a.env, "--behavior", os.path.join(ROOT, f"data/behavior/{a.env}-original"),
        "--level", "medium", "--rows", str(a.rows), "--seed", "0", "--out", h5])
    sh([CARI, "-q", "convert", h5, "--out", pq])

log = os.path.join(work, "runs.jsonl")
done = {}
if os.path.exists(log):
    for line in open(log):
        r = json.loads(line)
        done[(r["impl"], r["algo"], r["seed"], r["steps"], r["episodes"], r["rows"], r["env"])] = r
one = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")


def cari_run(algo, seed, steps, episodes):
    out = os.path.join(work, f"cari-{algo}-s{seed}-{steps}")
    sh([CARI, "-q", "--threads", "1", "train", "--algo", algo, "--data", pq, "--env", a.env, "--steps", str(steps),
        "--eval-every", str(steps), "--eval-episodes", str(episodes), "--imagined-per-batch", "0",
        "--seed", str(seed), "--out", out, "--force"], env=one)
    m = json.load(open(os.path.join(out, "manifest.json")))["metrics"]
    return {"steps_per_s": m["train_steps_per_s"], "normalized_score": m["final_normalized_score"],
            "return_mean": m["final_return_mean"]}


def d3_run(algo, seed, steps, episodes):
    j = json.loads(sh([DPY, os.path.join(ROOT, "benches/d3rlpy_train.py"), "--data", h5, "--algo", algo, "--env", a.env,
                       "--steps", str(steps), "--seed", str(seed), "--episodes", str(episodes), "--threads", "1"],
                      env=one).strip().splitlines()[-1])
    return {k: j[k] for k in ("steps_per_s", "normalized_score", "return_mean", "length_mean", "d3rlpy", "torch")}


learners = a.learners.split(",")
IMPL = {"cari": cari_run, "d3rlpy": d3_run}

# Speed: alone on the machine, interleaved, best of --repeat.
speed = {}
for algo in learners:
    for rep in range(a.repeat):
        for impl, fn in IMPL.items():
            r = fn(algo, 0, a.speed_steps, 1)
            best = speed.setdefault((impl, algo), r)
            if r["steps_per_s"] > best["steps_per_s"]:
                speed[(impl, algo)] = r
            print(f"speed {impl} {algo}: {r['steps_per_s']:.1f} steps/s", file=sys.stderr)


def score_run(key):
    impl, algo, seed = key[:3]
    t0 = time.perf_counter()
    r = IMPL[impl](algo, seed, a.steps, a.episodes)
    r.update(impl=impl, algo=algo, seed=seed, steps=a.steps, episodes=a.episodes, rows=a.rows, env=a.env,
             wall_s=time.perf_counter() - t0, date=time.strftime("%Y-%m-%d %H:%M"))
    return key, r


todo = [(impl, algo, seed, a.steps, a.episodes, a.rows, a.env)
        for seed in range(a.seeds) for algo in learners for impl in IMPL]
todo = [k for k in todo if k not in done]
with concurrent.futures.ThreadPoolExecutor(max_workers=a.jobs) as pool:
    for key, r in pool.map(score_run, todo):
        print(f"{key[0]} {key[1]} seed {key[2]}: normalized {r['normalized_score']:.1f}", file=sys.stderr)
        with open(log, "a") as f:
            f.write(json.dumps(r) + "\n")
        done[key] = r

rows, md = {}, []
md.append(f"### learners beside d3rlpy: {a.env}-medium (generated, {a.rows:,} rows)\n")
md.append(f"Speed: {a.speed_steps:,} steps at 1 thread, one run at a time, best of {a.repeat}. Score: {a.steps:,} steps, "
          f"{a.seeds} seeds, the final policy over {a.episodes} episodes (D4RL normalized), {a.jobs} runs at once.\n")
md.append("| learner | cari steps/s | d3rlpy steps/s | cari / d3rlpy | cari score (per seed) | d3rlpy score (per seed) | cari mean ± sd | d3rlpy mean ± sd |")
md.append("|---|---|---|---|---|---|---|---|")
for algo in learners:
    c = [done[("cari", algo, s, a.steps, a.episodes, a.rows, a.env)] for s in range(a.seeds)]
    d = [done[("d3rlpy", algo, s, a.steps, a.episodes, a.rows, a.env)] for s in range(a.seeds)]
    cs, ds = speed[("cari", algo)]["steps_per_s"], speed[("d3rlpy", algo)]["steps_per_s"]
    cn, dn = [r["normalized_score"] for r in c], [r["normalized_score"] for r in d]
    sd = lambda xs: statistics.stdev(xs) if len(xs) > 1 else 0.0  # noqa: E731
    rows[algo] = {"cari": c, "d3rlpy": d, "speed": {"cari": cs, "d3rlpy": ds}, "speedup": cs / ds}
    md.append(f"| {algo} | {cs:.0f} | {ds:.0f} | {cs / ds:.2f}x | {' / '.join(f'{x:.1f}' for x in cn)} | "
              f"{' / '.join(f'{x:.1f}' for x in dn)} | {statistics.mean(cn):.1f} ± {sd(cn):.1f} | {statistics.mean(dn):.1f} ± {sd(dn):.1f} |")
versions = next((r for r in done.values() if r["impl"] == "d3rlpy"), {})
md.append(f"\nd3rlpy {versions.get('d3rlpy', '?')}, torch {versions.get('torch', '?')} (CPU). `.venv/bin/python benches/learners.py "
          f"--steps {a.steps} --seeds {a.seeds} --episodes {a.episodes} --speed-steps {a.speed_steps}` (a part of `make bench`).\n")
json.dump({"settings": vars(a), "learners": rows}, open(os.path.join(ROOT, "benches/learners.json"), "w"), indent=2)
print("\n".join(md))
