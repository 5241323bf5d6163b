"""`make bench`: cari beside the reference a user would otherwise pick, in the same run.

- convert: `cari convert` vs h5py + pyarrow on the same 1M-row gzip D4RL file (rows/s, peak RSS),
  and cari's peak RSS on a 2M-row file (goal < 1.5 GB).
- env: Hopper/Walker2d env steps per CPU-second, cari (1 and 2 threads) vs gymnasium 1.4.0 v4.
Prints a Markdown table (paste into BENCHMARKS.md) and writes benches/results.json.
Each measurement is the best of --repeat runs (interleaved), timed with os.wait4 (wall, CPU, peak RSS).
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
CARI = os.path.join(ROOT, "target/release/cari")
p = argparse.ArgumentParser()
p.add_argument("--repeat", type=int, default=3)
p.add_argument("--rows", type=int, default=1_000_000)
p.add_argument("--env-steps", type=int, default=50_000)
a = p.parse_args()


def run(cmd, env=None):
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    out = proc.stdout.read()
    err = proc.stderr.read()
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if status != 0:
        sys.exit(f"failed: {cmd}\n{err.decode()}")
    return {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "peak_rss_mb": ru.ru_maxrss / 1024, "stdout": out.decode()}


def best(runs, key="wall_s"):
    return min(runs, key=lambda r: r[key])


res = {"machine": os.uname().nodename, "nproc": os.cpu_count(), "date": time.strftime("%Y-%m-%d")}
tmp = tempfile.mkdtemp(prefix="cari-bench-")
h1 = os.path.join(tmp, "d1m.hdf5")
h2 = os.path.join(tmp, "d2m.hdf5")
print(f"generating {a.rows} and {2 * a.rows} rows in {tmp} ...", file=sys.stderr)
run([PY, os.path.join(ROOT, "benches/gen_d4rl.py"), h1, str(a.rows)])
run([PY, os.path.join(ROOT, "benches/gen_d4rl.py"), h2, str(2 * a.rows)])
conv = {"cari 1 thread": [], "cari 2 threads": [], "h5py + pyarrow": []}
for _ in range(a.repeat):
    conv["cari 1 thread"].append(run([CARI, "-q", "--threads", "1", "convert", h1, "--out", os.path.join(tmp, "c1.parquet")]))
    conv["cari 2 threads"].append(run([CARI, "-q", "--threads", "2", "convert", h1, "--out", os.path.join(tmp, "c2.parquet")]))
    conv["h5py + pyarrow"].append(run([PY, os.path.join(ROOT, "benches/py_convert.py"), h1, os.path.join(tmp, "p.parquet")]))
big = best([run([CARI, "-q", "convert", h2, "--out", os.path.join(tmp, "c2m.parquet")]) for _ in range(a.repeat)])
res["convert"] = {k: best(v) | {"rows_per_s": a.rows / best(v)["wall_s"]} for k, v in conv.items()}
res["convert_2m_cari"] = big | {"rows_per_s": 2 * a.rows / big["wall_s"]}
res["convert_sizes_mb"] = {k: os.path.getsize(os.path.join(tmp, f)) / 1e6 for k, f in [("cari", "c1.parquet"), ("pyarrow", "p.parquet")]}

envs = {}
for name, eps in [("hopper", a.env_steps // 20), ("walker2d", a.env_steps // 20)]:
    rows = {}
    for label, cmd in [
        ("cari 1 thread", [CARI, "-q", "--threads", "1", "evaluate", "--env", name, "--episodes", str(eps), "--json"]),
        ("cari 2 threads", [CARI, "-q", "--threads", "2", "evaluate", "--env", name, "--episodes", str(eps), "--json"]),
        ("gymnasium v4", [PY, os.path.join(ROOT, "benches/gym_steps.py"), name, str(a.env_steps)]),
    ]:
        runs = []
        for _ in range(a.repeat):
            r = run(cmd)
            j = json.loads(r["stdout"])
            steps = j.get("env_steps", j.get("steps"))
            cpu = j.get("cpu_s", r["cpu_s"])  # gymnasium: loop CPU only (no interpreter start)
            wall = j.get("wall_s", r["wall_s"])
            runs.append({"steps": steps, "steps_per_cpu_s": steps / cpu, "steps_per_wall_s": steps / wall})
        rows[label] = max(runs, key=lambda r: r["steps_per_wall_s"])
    envs[name] = rows
res["env"] = envs
json.dump(res, open(os.path.join(ROOT, "benches/results.json"), "w"), indent=2)

print(f"\n### convert: {a.rows:,} rows, gzip D4RL layout (hopper widths), best of {a.repeat}\n")
print("| converter | wall s | CPU s | rows/s | peak RSS MB |")
print("|---|---|---|---|---|")
for k, v in res["convert"].items():
    print(f"| {k} | {v['wall_s']:.2f} | {v['cpu_s']:.2f} | {v['rows_per_s'] / 1e6:.2f} M | {v['peak_rss_mb']:.0f} |")
b = res["convert_2m_cari"]
print(f"| cari, {2 * a.rows:,} rows | {b['wall_s']:.2f} | {b['cpu_s']:.2f} | {b['rows_per_s'] / 1e6:.2f} M | {b['peak_rss_mb']:.0f} |")
print(f"\nOutput sizes: cari {res['convert_sizes_mb']['cari']:.1f} MB, pyarrow {res['convert_sizes_mb']['pyarrow']:.1f} MB")
print(f"\n### env steps (uniform random actions, reset on termination), best of {a.repeat}\n")
print("| env | runner | steps/CPU-s | steps/wall-s |")
print("|---|---|---|---|")
for name, rows in envs.items():
    for k, v in rows.items():
        print(f"| {name} | {k} | {v['steps_per_cpu_s']:,.0f} | {v['steps_per_wall_s']:,.0f} |")
