#!/bin/bash
# Issue 10's load test: the demo three times in a row with two busy processes loading both
# cores; writes bench/results/demo_under_load.json (laps lost = invalid or abandoned, per run).
# Usage: bench/demo_under_load.sh [OUT_DIR]   (about 10 min per run on a 2-core machine)
# The same job on other seeds and without load (issue 12's demo goals are measured faster, with
# the laps simulated in-process, by `hil-tune bench demo-goals`):
#   BUSY=0 SEEDS="0 1 2 3 4" RESULT=/tmp/demo_seeds.json bench/demo_under_load.sh
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-/tmp/demo-under-load}
busy=${BUSY:-2}
seeds=${SEEDS:-1 2 3}
result=${RESULT:-bench/results/demo_under_load.json}
mkdir -p "$out"
pids=()
for _ in $(seq 1 "$busy"); do python3 -c "while True: pass" & pids+=($!); done
trap 'kill ${pids[*]:-} 2>/dev/null || true' EXIT  # BUSY=0: no pids, kill's usage error
for i in $seeds; do
  rm -rf "$out/run$i"
  .venv/bin/hil-tune demo --out "$out/run$i" --seed "$i" > "$out/run$i.log" 2>&1
done
.venv/bin/python - "$out" "$busy" "$result" $seeds <<'PY'
import json, subprocess, sys
from pathlib import Path
out, busy, result, seeds = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4:]
j_star = json.loads(Path("bench/results/optima.json").read_text())["test-vehicle"]["cost"]
runs = []
for i in seeds:
    s = json.loads((out / f"run{i}" / "summary.json").read_text())
    runs.append({"seed": int(i), "laps": s["laps"], "failures": s["failures"],
                 "invalid_or_abandoned": s["invalid_or_abandoned"], "lost_laps": s["lost_laps"],
                 "best_cost": s["best"]["cost"] if s["best"] else None,
                 "best_over_j_star": s["best"]["cost"] / j_star if s["best"] else None,
                 "first_lap_better_than_both": s["first_lap_better_than_both"],
                 "wall_time_s": s["wall_time_s"]})
load = f"with {busy} busy processes on both cores" if busy else "on an otherwise idle machine"
commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                        text=True).stdout.strip()
res = {"benchmark": f"demo {load}, {len(runs)} runs in a row (seeds {' '.join(seeds)})",
       "command": "bench/demo_under_load.sh" if result.endswith("demo_under_load.json") else
                  f"BUSY={busy} SEEDS=\"{' '.join(seeds)}\" RESULT={result} bench/demo_under_load.sh",
       "busy_processes": busy, "test_vehicle_j_star": j_star, "runs": runs,
       "laps_lost_total": sum(r["invalid_or_abandoned"] for r in runs),
       "measured_at_commit": commit}
Path(result).write_text(json.dumps(res, indent=2) + "\n")
print(f"laps lost in {len(runs)} runs: {res['laps_lost_total']}")
PY
