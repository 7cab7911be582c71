"""`hil-tune bench regret`: simple regret vs HF evaluations (the paper's Fig. 6 and Fig. 7).

LF = stage 1 on each perturbed study (cached under bench/results/lf/), HF = the nominal
simulation, J* from bench/results/optima.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dbc.argtypes import int_at_least
from hil_bridge.commands.bench.lf_sets import lf_dataset
from hil_bridge.commands.bench.output import (
    add_output_args,
    optimum_cost,
    out_path,
    write_result,
)
from hil_bridge.errors import UserError

FIG6 = ("study1", "study2", "study3")
FIG7 = ("D+1%", "D+5%", "D+10%")
FIG6_METHODS, FIG7_METHODS = "ar1,nargp,sfgp,ar1_fa", "ar1,sfgp"
DEFAULTS = {"trials": 10, "n_init": 2, "n_hf": 20, "seed": 0, "prior": "auto"}


def register(bsub: argparse._SubParsersAction) -> None:
    reg = bsub.add_parser(
        "regret", help="simple regret vs HF evaluations (paper Fig. 6; --fig7 for Fig. 7)",
        description="LF = stage 1 on each perturbed study (cached under bench/results/lf/), "
        "HF = nominal simulation, J* from bench/results/optima.json.")
    reg.add_argument("--fig7", action="store_true",
                     help="LF from D+1%%, D+5%%, D+10%%, AR1GP-BO vs SFGP-BO → regret_d.json "
                     "(the defaults of --studies, --methods and --out; given ones are kept)")
    reg.add_argument("--studies", help="comma-separated LF scenarios (default: study1-3)")
    reg.add_argument("--methods", default=None,
                     help=f"comma-separated methods (default {FIG6_METHODS}; --fig7: {FIG7_METHODS})")
    reg.add_argument("--trials", type=int_at_least(1), default=DEFAULTS["trials"],
                     help="trials per method (default %(default)s)")
    reg.add_argument("--n-init", type=int_at_least(1), default=DEFAULTS["n_init"],
                     help="random initial HF points per trial (default %(default)s)")
    reg.add_argument("--n-hf", type=int_at_least(1), default=DEFAULTS["n_hf"],
                     help="HF evaluations per trial (default %(default)s)")
    reg.add_argument("--seed", type=int_at_least(0), default=DEFAULTS["seed"],
                     help="seed of stage 1 (the LF sets) and of the trials (default %(default)s)")
    reg.add_argument("--prior", choices=("auto", "paper"), default=DEFAULTS["prior"],
                     help="the models' prior set: auto (default) or the paper's exact settings")
    reg.add_argument("--replot", action="store_true",
                     help="only redraw the PNGs from an existing --out JSON")
    reg.add_argument("--update", action="store_true",
                     help="re-run only the given methods and studies, keep the other traces of "
                     "the existing --out (and its summary and failures) and redraw the PNGs")
    add_output_args(reg, "regret.json", run)


def _names(text: str, what: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise UserError(f"{what}: give at least one name")
    return names


def _command(args: argparse.Namespace, studies: list[str], methods: list[str]) -> str:
    """The command line that gives this result: every option that is not at its default."""
    parts = ["hil-tune bench regret"] + (["--fig7"] if args.fig7 else [])
    if args.studies is not None:
        parts.append(f"--studies {','.join(studies)}")
    if args.methods is not None:
        parts.append(f"--methods {','.join(methods)}")
    for name, default in DEFAULTS.items():
        if getattr(args, name) != default:
            parts.append(f"--{name.replace('_', '-')} {getattr(args, name)}")
    return " ".join(parts)


def run(args: argparse.Namespace) -> int:
    from hil_bridge.cliargs import check_scenario
    from hil_bridge.sim_objective import sim_objective
    from tuner.bench.regret import LABELS, METHODS, regret_study
    from tuner.feasibility import feasibility_target

    if args.fig7 and args.out is None:
        args.default_out = "regret_d.json"
    studies = ([check_scenario(s) for s in _names(args.studies, "--studies")]
               if args.studies is not None else list(FIG7 if args.fig7 else FIG6))
    methods = _names(args.methods if args.methods is not None
                     else FIG7_METHODS if args.fig7 else FIG6_METHODS, "--methods")
    if any(m not in METHODS for m in methods):
        raise UserError(f"--methods: choose from {', '.join(METHODS)}")
    out = out_path(args)
    if args.replot:
        try:
            result = json.loads(out.read_text())
        except (OSError, ValueError) as exc:
            raise UserError(f"--replot: cannot read {out}: {exc}") from None
        for png in plot_regret_pngs(result, out):
            print(f"wrote {png}", file=sys.stderr)
        return 0
    j_star = optimum_cost("nominal")
    kept = _kept_result(args, out, j_star) if args.update else None
    hf = sim_objective("nominal")
    result: dict = {}
    shared_sfgp = None  # SFGP ignores LF data: one run serves every study
    timing: dict = {}
    failures: dict = {}
    for s in studies:
        lf = lf_dataset(s, args.seed)
        todo = [m for m in methods if not (m == "sfgp" and shared_sfgp is not None)]
        print(f"[regret] {s}: {', '.join(LABELS[m] for m in todo)} × {args.trials} trials",
              file=sys.stderr, flush=True)
        G_lf = None
        if any(m.startswith("ar1_fa") for m in todo):
            if "max_abs_e_y" not in lf.terms:
                raise UserError(f"failure-aware methods: the LF set of {s} has no max_abs_e_y "
                                "(re-run stage 1)")
            # an LF set from before the peak |e_ψ| was recorded: the |e_y| share alone
            G_lf = feasibility_target(lf.terms["max_abs_e_y"], lf.completed,
                                      lf.terms.get("max_abs_e_psi"))
        res = regret_study(hf, lf.theta, lf.cost, j_star, methods=todo, trials=args.trials,
                           n_init=args.n_init, n_hf=args.n_hf, seed=args.seed,
                           progress=lambda msg: print("  " + msg, file=sys.stderr, flush=True),
                           prior=args.prior, G_lf=G_lf)
        failed = res.pop("_failures")
        if "sfgp" in methods:
            shared_sfgp = ((res["sfgp"], failed["sfgp"]) if shared_sfgp is None
                           else shared_sfgp)
            res["sfgp"], failed["sfgp"] = shared_sfgp
        timing[s] = res.pop("_proposal_seconds_median")
        result[s] = res
        failures[s] = failed
    meta = {"j_star_nominal": j_star, "proposal_seconds_median": timing, "trials": args.trials,
            "n_init": args.n_init, "n_hf": args.n_hf, "seed": args.seed, "prior": args.prior,
            "command": _command(args, studies, methods)}
    if kept is not None:
        result, meta, failures = _merge_update(kept, (result, meta, failures))
    meta.update(derived_summary(result, failures))
    pngs = plot_regret_pngs(result, out)
    summary_path, failures_path = result_files(out)
    summary_path.write_text(json.dumps(meta, indent=2) + "\n")
    failures_path.write_text(json.dumps(failures, indent=2) + "\n")
    if not args.json:
        for s, summ in meta["summary"].items():
            print(s + ": " + "  ".join(f"{LABELS[m]} med@5 {v['5']['median']:.2e} @10 {v['10']['median']:.2e}"
                                       for m, v in summ.items() if "10" in v))
    write_result(args, result)
    print(f"wrote {', '.join(map(str, pngs))}, {summary_path} and {failures_path}",
          file=sys.stderr)
    return 0


def result_files(out: Path) -> tuple[Path, Path]:
    """The summary and failed-proposal files that a result ``out`` has beside it."""
    return (out.with_name(out.stem + "_summary.json"),
            out.with_name("failures.json" if out.stem == "regret" else out.stem + "_failures.json"))


def read_result(out: Path) -> tuple[dict, dict, dict]:
    """A regret result's traces, summary and failed proposals, as ``run`` wrote them."""
    result, meta, failures = (json.loads(f.read_text()) for f in (out, *result_files(out)))
    return result, meta, failures


def derived_summary(result: dict, failures: dict) -> dict:
    """The summary's fields that follow from the traces and failures: medians and totals."""
    from tuner.bench.regret import summarise

    return {"summary": {s: summarise(r) for s, r in result.items()},
            "failed_proposals_total": {s: {m: int(sum(v)) for m, v in f.items()}
                                       for s, f in failures.items()}}


def _kept_result(args: argparse.Namespace, out: Path, j_star: float) -> tuple[dict, dict, dict]:
    """``--update``: the existing result, summary and failures, checked before any work to be of
    the same protocol, so that the traces kept and the traces re-run stand in one figure."""
    try:
        result, meta, failures = read_result(out)
    except (OSError, ValueError) as exc:
        raise UserError(f"--update: cannot read the existing result: {exc}") from None
    for key in ("trials", "n_init", "n_hf", "seed", "prior"):
        if meta.get(key) != getattr(args, key):
            raise UserError(f"--update: {out} was made with --{key.replace('_', '-')} "
                            f"{meta.get(key)}, not {getattr(args, key)}")
    if meta.get("j_star_nominal") != j_star:
        raise UserError(f"--update: {out} was scored against J* = {meta.get('j_star_nominal')}, "
                        f"optima.json now has {j_star}: re-run every method")
    return result, meta, failures


def _merge_update(kept: tuple[dict, dict, dict], new: tuple[dict, dict, dict]
                 ) -> tuple[dict, dict, dict]:
    """(result, summary, failures) of ``--update``: the re-run traces replace their own, the
    others stay; the summary keeps the first run's command and lists the updates after it.
    The caller recomputes the summary's medians and totals from the merged result."""
    old_result, old_meta, old_failures = kept
    new_result, new_meta, new_failures = new
    for old, fresh in ((old_result, new_result), (old_failures, new_failures),
                       (old_meta["proposal_seconds_median"], new_meta["proposal_seconds_median"])):
        for study, per_method in fresh.items():
            old.setdefault(study, {}).update(per_method)
    meta = {**new_meta, "proposal_seconds_median": old_meta["proposal_seconds_median"],
            "command": old_meta["command"],
            "updates": old_meta.get("updates", []) + [new_meta["command"] + " --update"]}
    return old_result, meta, old_failures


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
