"""The benchmarks of the tuner and the bridge (registered under `hil-tune bench`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil_bridge.commands.bench import RESULTS, write_result
from hil_bridge.errors import UserError
from sim_ecu.argtypes import int_at_least

FIG6 = ("study1", "study2", "study3")
FIG7 = ("D+1%", "D+5%", "D+10%")


def register(bsub, common) -> None:
    lat = bsub.add_parser("latency", help="proposal latency: SFGP/AR1/NARGP vs plain BoTorch")
    lat.add_argument("--repeats", type=int_at_least(1), default=10,
                     help="proposals timed per setting (default 10)")
    common(lat, "latency.json", run_latency)

    reg = bsub.add_parser(
        "regret", help="simple regret vs HF evaluations (paper Fig. 6; --fig7 for Fig. 7)",
        description="LF = stage 1 on each perturbed study (cached under bench/results/lf/), "
        "HF = nominal simulation, J* from bench/results/optima.json.")
    reg.add_argument("--fig7", action="store_true",
                     help="LF from D+1%%, D+5%%, D+10%%, AR1GP-BO vs SFGP-BO → regret_d.json")
    reg.add_argument("--studies", help="comma-separated LF scenarios (default: study1-3)")
    reg.add_argument("--methods", default="ar1,nargp,sfgp")
    reg.add_argument("--trials", type=int_at_least(1), default=10, help="trials per method (default 10)")
    reg.add_argument("--n-init", type=int_at_least(1), default=2, help="random initial HF points per trial")
    reg.add_argument("--n-hf", type=int_at_least(1), default=20, help="HF evaluations per trial")
    reg.add_argument("--seed", type=int, default=0)
    reg.add_argument("--prior", choices=("auto", "paper"), default="auto",
                     help="the models' prior set: auto (default) or the paper's exact settings")
    reg.add_argument("--replot", action="store_true",
                     help="only redraw the PNGs from an existing --out JSON")
    common(reg, "regret.json", run_regret)

    br = bsub.add_parser("bridge", help="telemetry rate with zero loss, latency, abort latency")
    common(br, "bridge.json", run_bridge)


def run_bridge(args: argparse.Namespace) -> int:
    from hil_bridge.bench_bridge import run_bridge_bench

    res = run_bridge_bench()
    if not args.json:
        print(f"max rate with zero loss {res['max_rate_hz_zero_loss']:.0f} frames/s, latency p50 "
              f"{res['latency_p50_ms']:.3f} ms p99 {res['latency_p99_ms']:.3f} ms, abort "
              f"{res['abort_latency_ms']:.2f} ms")
    write_result(args, res)
    return 0


def run_latency(args: argparse.Namespace) -> int:
    from tuner.bench.latency import run_latency as latency

    res = latency(repeats=args.repeats)
    if not args.json:
        for n, r in res["results"].items():
            print(f"80 LF + {n:>2} HF: " + "  ".join(
                f"{m} {r[m]['median_s']:.3f}/{r[m]['p95_s']:.3f}s" for m in
                ("ar1", "nargp", "sfgp", "stgp_all")) + f"  ar1/stgp {r['ratio_to_stgp_all']['ar1']:.2f}")
    write_result(args, res)
    return 0


def lf_dataset(scenario: str, seed: int):
    """Stage 1 on ``scenario`` — computed once per (scenario, seed), cached under bench/results/lf/."""
    from hil_bridge.objectives import sim_objective
    from tuner.stage1 import LFDataset, run_stage1

    path = RESULTS / "lf" / f"{scenario}_seed{seed}.json"
    if path.exists():
        return LFDataset.load(path)
    print(f"[regret] stage 1 on {scenario} (seed {seed}) …", file=sys.stderr, flush=True)
    lf = run_stage1(sim_objective(scenario), seed=seed, scenario=scenario)
    path.parent.mkdir(parents=True, exist_ok=True)
    lf.save(path)
    return lf


def nominal_optimum() -> float:
    path = RESULTS / "optima.json"
    if not path.is_file():
        raise UserError(f"no {path} under {Path.cwd()}: run the benchmarks from the repository "
                        "root, or `hil-tune bench optima` first")
    try:
        return float(json.loads(path.read_text())["nominal"]["cost"])
    except (OSError, KeyError, ValueError):
        raise UserError(f"{path} has no nominal optimum: run `hil-tune bench optima` first") from None


def run_regret(args: argparse.Namespace) -> int:
    from hil_bridge.cliargs import check_scenario
    from hil_bridge.objectives import sim_cost
    from tuner.bench.regret import LABELS, METHODS, regret_study, summarise

    studies = ([check_scenario(s.strip()) for s in args.studies.split(",")] if args.studies
               else list(FIG7 if args.fig7 else FIG6))
    methods = ["ar1", "sfgp"] if args.fig7 and args.methods == "ar1,nargp,sfgp" else \
        [m.strip() for m in args.methods.split(",")]
    if any(m not in METHODS for m in methods):
        raise UserError(f"--methods: choose from {', '.join(METHODS)}")
    if args.fig7 and args.out == str(RESULTS / "regret.json"):
        args.out = str(RESULTS / "regret_d.json")
    if args.replot:
        try:
            result = json.loads(Path(args.out).read_text())
        except (OSError, ValueError) as exc:
            raise UserError(f"--replot: cannot read {args.out}: {exc}") from None
        for png in plot_regret_pngs(result, Path(args.out)):
            print(f"wrote {png}", file=sys.stderr)
        return 0
    j_star = nominal_optimum()
    hf = sim_cost("nominal")
    result: dict = {}
    shared_sfgp = None  # SFGP ignores LF data: one run serves every study
    timing: dict = {}
    for s in studies:
        lf = lf_dataset(s, args.seed)
        todo = [m for m in methods if not (m == "sfgp" and shared_sfgp is not None)]
        print(f"[regret] {s}: {', '.join(LABELS[m] for m in todo)} × {args.trials} trials",
              file=sys.stderr, flush=True)
        res = regret_study(hf, lf.theta, lf.cost, j_star, methods=todo, trials=args.trials,
                           n_init=args.n_init, n_hf=args.n_hf, seed=args.seed,
                           progress=lambda msg: print("  " + msg, file=sys.stderr, flush=True),
                           prior=args.prior)
        if "sfgp" in methods:
            shared_sfgp = res["sfgp"] if shared_sfgp is None else shared_sfgp
            res["sfgp"] = shared_sfgp
        timing[s] = res.pop("_proposal_seconds_median")
        result[s] = res
    meta = {"j_star_nominal": j_star, "proposal_seconds_median": timing, "trials": args.trials, "n_init": args.n_init,
            "n_hf": args.n_hf, "seed": args.seed, "prior": args.prior, "summary": {s: summarise(r) for s, r in result.items()},
            "command": "hil-tune bench regret" + (" --fig7" if args.fig7 else "")
            + (" --prior paper" if args.prior == "paper" else "")}
    pngs = plot_regret_pngs(result, Path(args.out))
    summary_path = Path(args.out).with_name(Path(args.out).stem + "_summary.json")
    summary_path.write_text(json.dumps(meta, indent=2) + "\n")
    if not args.json:
        for s, summ in meta["summary"].items():
            print(s + ": " + "  ".join(f"{LABELS[m]} med@5 {v['5']['median']:.2e} @10 {v['10']['median']:.2e}"
                                       for m, v in summ.items() if "10" in v))
    write_result(args, result)
    print(f"wrote {', '.join(map(str, pngs))} and {summary_path}", file=sys.stderr)
    return 0


def plot_regret_pngs(result: dict, out: Path) -> list[Path]:
    """All studies side by side (OUT.png) and one PNG per study (OUT_<study>.png)."""
    from hil_bridge.plots import plot_regret
    from tuner.bench.regret import LABELS

    title = "Simple regret, HF = nominal simulation (median, min–max over trials)"
    pngs = [out.with_suffix(".png")]
    plot_regret(result, pngs[0], title, LABELS)
    for study, runs in result.items():
        png = out.with_name(f"{out.stem}_{study.replace('%', 'pct').replace('+', '')}.png")
        plot_regret({study: runs}, png, f"LF: {study}", LABELS)
        pngs.append(png)
    return pngs
