"""The benchmarks' stage-1 data sets: computed once per (scenario, seed), cached under
bench/results/lf/ and committed, so every benchmark on a seed starts from the same LF set."""

from __future__ import annotations

import sys

from hil_bridge.commands.bench.output import RESULTS


def lf_dataset(scenario: str, seed: int):
    """Stage 1 on ``scenario`` — computed once per (scenario, seed), cached under bench/results/lf/."""
    from hil_bridge.sim_objective import sim_objective
    from tuner.lf_dataset import LFDataset
    from tuner.stage1 import run_stage1

    path = RESULTS / "lf" / f"{scenario}_seed{seed}.json"
    if path.exists():
        return LFDataset.load(path)
    print(f"[bench] stage 1 on {scenario} (seed {seed}) …", file=sys.stderr, flush=True)
    lf = run_stage1(sim_objective(scenario), seed=seed, scenario=scenario)
    path.parent.mkdir(parents=True, exist_ok=True)
    lf.save(path)
    return lf
