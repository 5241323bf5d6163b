"""`make bench`: cari beside the reference a user would otherwise pick, in the same run.

- convert: `cari convert` vs h5py + pyarrow on the same 1M-row gzip D4RL file (rows/s, peak RSS),
  and cari's peak RSS on a 2M-row file (goal < 1.5 GB).
- env: Hopper/Walker2d env steps per CPU-second, cari (1 and 2 threads) vs gymnasium 1.4.0 v4.
- nn: training steps/s of an MLP, ROMI's 7-member ensemble and BCQ's CVAE, cari vs PyTorch CPU
  (1 and 2 threads), and the fraction of the machine's float32 GEMM rate each reaches.
- learners: BCQ, TD3+BC and IQL, cari vs d3rlpy 2.8.1 on one generated hopper-medium dataset:
  training steps/s at 1 thread and the normalized score after the same steps, 3 seeds each
  (benches/learners.py; the longest section, about an hour on 2 cores; it resumes).
Prints Markdown tables (paste into BENCHMARKS.md) and writes benches/results.json.
Measurements are interleaved (cari, reference, cari, ...) and the best of --repeat is kept.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PY = os.path.join(ROOT, ".venv/bin/python")
BPY = os.path.join(ROOT, ".venv-bench/bin/python")
CARI = os.path.join(ROOT, "target/release/cari")
p = argparse.ArgumentParser()
p.add_argument("--repeat", type=int, default=3)
p.add_argument("--rows", type=int, default=1_000_000)
p.add_argument("--env-steps", type=int, default=50_000)
p.add_argument("--only", default="convert,env,nn,learners", help="comma-separated sections")
p.add_argument("--learner-steps", type=int, default=20_000, help="learners: gradient steps per run")
p.add_argument("--learner-seeds", type=int, default=3, help="learners: seeds per learner and library")
a = p.parse_args()
sections = set(a.only.split(","))


def run(cmd, threads=None):
    t0 = time.perf_counter()
    env = None
    if threads is not None:
        # numpy's BLAS ignores torch.set_num_threads: pin every pool, so a 1-thread row is one core.
        env = dict(os.environ, OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    out, err = proc.communicate()
    _, status, ru = os.wait4(proc.pid, 0) if proc.returncode is None else (0, proc.returncode, None)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"failed: {cmd}\n{err.decode()}")
    return {"wall_s": wall, "stdout": out.decode()}


def run_rusage(cmd):
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out = proc.stdout.read()
    err = proc.stderr.read()
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if status != 0:
        sys.exit(f"failed: {cmd}\n{err.decode()}")
    return {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "peak_rss_mb": ru.ru_maxrss / 1024, "stdout": out.decode()}


res = {"nproc": os.cpu_count(), "date": time.strftime("%Y-%m-%d %H:%M")}
md = []

if "convert" in sections:
    tmp = tempfile.mkdtemp(prefix="cari-bench-")
    h1, h2 = os.path.join(tmp, "d1m.hdf5"), os.path.join(tmp, "d2m.hdf5")
    print(f"generating {a.rows} and {2 * a.rows} rows in {tmp} ...", file=sys.stderr)
    run([PY, os.path.join(ROOT, "benches/gen_d4rl.py"), h1, str(a.rows)])
    run([PY, os.path.join(ROOT, "benches/gen_d4rl.py"), h2, str(2 * a.rows)])
    conv = {"cari 1 thread": [], "cari 2 threads": [], "h5py + pyarrow (whole command)": []}
    for _ in range(a.repeat):
        conv["cari 1 thread"].append(run_rusage([CARI, "-q", "--threads", "1", "convert", h1, "--out", os.path.join(tmp, "c1.parquet")]))
        conv["cari 2 threads"].append(run_rusage([CARI, "-q", "--threads", "2", "convert", h1, "--out", os.path.join(tmp, "c2.parquet")]))
        conv["h5py + pyarrow (whole command)"].append(run_rusage([PY, os.path.join(ROOT, "benches/py_convert.py"), h1, os.path.join(tmp, "p.parquet")]))
    imp = min(run_rusage([PY, "-c", "import h5py, numpy, pyarrow, pyarrow.parquet"])["wall_s"] for _ in range(a.repeat))
    big = min((run_rusage([CARI, "-q", "convert", h2, "--out", os.path.join(tmp, "c2m.parquet")]) for _ in range(a.repeat)), key=lambda r: r["wall_s"])
    res["convert"] = {k: min(v, key=lambda r: r["wall_s"]) for k, v in conv.items()}
    res["convert_2m_cari"] = big
    res["python_import_s"] = imp
    md.append(f"### convert: {a.rows:,} rows, gzip D4RL layout (hopper widths), best of {a.repeat}\n")
    md.append("| converter | wall s | CPU s | rows/s | peak RSS MB |\n|---|---|---|---|---|")
    for k, v in res["convert"].items():
        md.append(f"| {k} | {v['wall_s']:.2f} | {v['cpu_s']:.2f} | {a.rows / v['wall_s'] / 1e6:.2f} M | {v['peak_rss_mb']:.0f} |")
    md.append(f"| cari, {2 * a.rows:,} rows | {big['wall_s']:.2f} | {big['cpu_s']:.2f} | {2 * a.rows / big['wall_s'] / 1e6:.2f} M | {big['peak_rss_mb']:.0f} |")
    md.append(f"\nPython interpreter start + imports alone: {imp:.2f} s (included in the h5py + pyarrow row).")
    md.append(f"Output sizes: cari {os.path.getsize(os.path.join(tmp, 'c1.parquet')) / 1e6:.1f} MB, pyarrow {os.path.getsize(os.path.join(tmp, 'p.parquet')) / 1e6:.1f} MB\n")

if "env" in sections:
    envs = {}
    for name in ["hopper", "walker2d"]:
        eps = a.env_steps // 20
        rows = {}
        cmds = [
            ("cari 1 thread", [CARI, "-q", "--threads", "1", "evaluate", "--env", name, "--episodes", str(eps), "--json"], True),
            ("cari 2 threads", [CARI, "-q", "--threads", "2", "evaluate", "--env", name, "--episodes", str(eps), "--json"], True),
            ("gymnasium v4", [PY, os.path.join(ROOT, "benches/gym_steps.py"), name, str(a.env_steps)], False),
        ]
        runs = {k: [] for k, _, _ in cmds}
        for _ in range(a.repeat):
            for label, cmd, is_cari in cmds:
                r = run_rusage(cmd)
                j = json.loads(r["stdout"])
                steps = j["env_steps"] if is_cari else j["steps"]
                cpu = r["cpu_s"] if is_cari else j["cpu_s"]
                wall = r["wall_s"] if is_cari else j["wall_s"]
                runs[label].append({"steps": steps, "steps_per_cpu_s": steps / cpu, "steps_per_wall_s": steps / wall})
        envs[name] = {k: max(v, key=lambda r: r["steps_per_wall_s"]) for k, v in runs.items()}
    res["env"] = envs
    md.append(f"### env steps (uniform random actions, reset on termination), best of {a.repeat}\n")
    md.append("| env | runner | steps/CPU-s | steps/wall-s |\n|---|---|---|---|")
    for name, rows in envs.items():
        for k, v in rows.items():
            md.append(f"| {name} | {k} | {v['steps_per_cpu_s']:,.0f} | {v['steps_per_wall_s']:,.0f} |")
    md.append("\ncari's figures include process start and model compile; gymnasium's are the step loop only.\n")

if "nn" in sections:
    if not os.path.exists(BPY):
        sys.exit("bench venv missing: run scripts/setup-bench.sh (make bench does)")
    steps = {"gemm": 30, "mlp": 300, "ensemble": 100, "ensemble400": 40, "cvae": 150, "bcq": 60, "sac": 300, "td3bc": 300, "iql": 300}
    nn = {}
    for w, n in steps.items():
        for t in (1, 2):
            best = {}
            for _ in range(a.repeat):
                for impl, cmd in [("cari", [CARI, "-q", "--threads", str(t), "bench-nn", w, "--steps", str(n)]),
                                  ("torch", [BPY, os.path.join(ROOT, "benches/torch_nn.py"), w, str(n), str(t)])]:
                    j = json.loads(run(cmd, threads=t if impl == "torch" else None)["stdout"].strip().splitlines()[-1])
                    if impl not in best or j["steps_per_s"] > best[impl]["steps_per_s"]:
                        best[impl] = j
            nn[f"{w}/{t}"] = best
    res["nn"] = nn
    # The reference rate: the best single-core GEMM any of them reaches in this run (issue 29's
    # "1-core GEMM rate"), so a workload's percentage says how close it gets to the machine.
    peak = max(nn["gemm/1"]["torch"].get("numpy_gflops", 0), nn["gemm/1"]["torch"]["gflops"], nn["gemm/1"]["cari"]["gflops"])
    res["gemm_peak_gflops"] = peak
    flags = open("/proc/cpuinfo").read().split("flags")[1].split("\n")[0].split()
    res["cpu_simd_flags"] = sorted(f for f in flags if f.startswith(("avx", "fma")))
    md.append(f"### nn training steps/s (forward + backward + Adam), best of {a.repeat}\n")
    md.append(f"1-core float32 GEMM rate ([1000x750]x[750x750], best of numpy/torch/cari on 1 thread): **{peak:.0f} GFLOP/s**; the percentages refer to it (2-thread rows can exceed 100%).")
    md.append(f"CPU SIMD flags: {' '.join(res['cpu_simd_flags'])}.\n")
    md.append("| workload | threads | cari steps/s | PyTorch steps/s | cari / PyTorch | cari GFLOP/s (% of peak) | PyTorch GFLOP/s (% of peak) |\n|---|---|---|---|---|---|---|")
    names = {"gemm": "GEMM 1000x750x750", "mlp": "MLP 14-256-256-256-11 ReLU, batch 256", "ensemble": "ROMI ensemble 7 x (4x200 swish), Gaussian NLL, batch 256", "ensemble400": "CABI ensemble 7 x (4x400 swish), Gaussian NLL, batch 256", "cvae": "BCQ CVAE 750-750 (walker2d), batch 100", "bcq": "BCQ step (walker2d), batch 100", "sac": "SAC update (hopper), batch 256", "td3bc": "TD3+BC update (hopper), batch 256", "iql": "IQL update (hopper), batch 256"}
    for w in steps:
        for t in (1, 2):
            c, q = nn[f"{w}/{t}"]["cari"], nn[f"{w}/{t}"]["torch"]
            qg = q["gflops"] if q.get("gflops") is not None else c["gflops"] * q["steps_per_s"] / c["steps_per_s"]
            md.append(f"| {names[w]} | {t} | {c['steps_per_s']:.1f} | {q['steps_per_s']:.1f} | {c['steps_per_s'] / q['steps_per_s']:.2f}x | {c['gflops']:.0f} ({100 * c['gflops'] / peak:.0f}%) | {qg:.0f} ({100 * qg / peak:.0f}%) |")
    md.append("")

if "learners" in sections:
    out = run([PY, os.path.join(ROOT, "benches/learners.py"), "--steps", str(a.learner_steps), "--seeds", str(a.learner_seeds)])
    res["learners"] = json.load(open(os.path.join(ROOT, "benches/learners.json")))["learners"]
    md.append(out["stdout"])

json.dump(res, open(os.path.join(ROOT, "benches/results.json"), "w"), indent=2)
print("\n".join(md))
