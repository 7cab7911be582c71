#!/bin/bash
# Issue 10's load test: the demo three times in a row with two busy processes loading both
# cores; writes bench/results/demo_under_load.json (laps lost = invalid or abandoned, per run).
# Usage: bench/demo_under_load.sh [OUT_DIR]   (about 10 min per run on a 2-core machine)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-/tmp/demo-under-load}
mkdir -p "$out"
python3 -c "while True: pass" & b1=$!
python3 -c "while True: pass" & b2=$!
trap 'kill $b1 $b2 2>/dev/null' EXIT
for i in 1 2 3; do
  rm -rf "$out/run$i"
  .venv/bin/hil-tune demo --out "$out/run$i" --seed "$i" > "$out/run$i.log" 2>&1
done
.venv/bin/python - "$out" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
runs = []
for i in (1, 2, 3):
    s = json.loads((out / f"run{i}" / "summary.json").read_text())
    runs.append({"seed": i, "laps": s["laps"], "failures": s["failures"],
                 "invalid_or_abandoned": s["invalid_or_abandoned"], "lost_laps": s["lost_laps"],
                 "best_cost": s["best"]["cost"] if s["best"] else None,
                 "first_lap_better_than_both": s["first_lap_better_than_both"],
                 "wall_time_s": s["wall_time_s"]})
res = {"benchmark": "demo with two busy processes on both cores, three runs in a row",
       "command": "bench/demo_under_load.sh", "busy_processes": 2, "runs": runs,
       "laps_lost_total": sum(r["invalid_or_abandoned"] for r in runs)}
Path("bench/results/demo_under_load.json").write_text(json.dumps(res, indent=2) + "\n")
print(f"laps lost in 3 runs: {res['laps_lost_total']}")
PY
