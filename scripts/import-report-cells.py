#!/usr/bin/env python3
"""Turn a committed `cari report` cells.csv into `results/` records marked `imported`.

One-off bridge for cells whose run dirs were lost before `cari study` wrote records (the
session-8 `local` cells, whose checkout went at the session boundary): the numbers are those
`cari report` wrote from the real runs, kept with where they come from. Imported records have no
chain of manifests, so nothing can check them; `cari study` takes them as done (delete one to
rerun its cell) and `cari report` counts them apart (`source` = imported in cells.csv).

    python3 scripts/import-report-cells.py docs/report-local/cells.csv local "<provenance>" [results]

Existing records are left alone: a real record always wins over an import.
"""
import csv
import json
import os
import sys


def main() -> None:
    src, profile, provenance = sys.argv[1:4]
    results = sys.argv[4] if len(sys.argv) > 4 else "results"
    wrote = kept = 0
    with open(src, newline="") as f:
        for row in csv.DictReader(f):
            if row["stale"] != "false":
                continue
            method_dir = row["method"] + (f"@{row['tag']}" if row["tag"] else "")
            seed = int(row["seed"])
            d = os.path.join(results, profile, row["variant"], f"seed{seed}", method_dir)
            if os.path.exists(os.path.join(d, "record.json")):
                kept += 1
                continue
            rec = {
                "record_version": 1,
                "profile": profile,
                "variant": row["variant"],
                "method_dir": method_dir,
                "seed": seed,
                "seed_dir": f"data/runs/{row['variant']}/{profile}/seed{seed}",
                "final_score": float(row["final_score"]),
                "last_score": float(row["last_score"]),
                "best_score": float(row["best_score"]),
                "wall_s": float(row["wall_s"]),
                "cpu_s": float(row["cpu_s"]),
                "recorded_by": "scripts/import-report-cells.py",
                "imported": f"{src}: {provenance}",
            }
            if row["final_episode_length"]:
                rec["final_length"] = float(row["final_episode_length"])
            os.makedirs(d, exist_ok=True)
            tmp = os.path.join(d, ".record.json.tmp")
            with open(tmp, "w") as out:
                json.dump(rec, out, indent=2)
                out.write("\n")
            os.replace(tmp, os.path.join(d, "record.json"))
            wrote += 1
    print(f"{src}: {wrote} records imported, {kept} left as they were -> {results}/{profile}/")


if __name__ == "__main__":
    main()
