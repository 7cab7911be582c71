"""Stage 1: Bayesian optimisation on the simulator builds the low-fidelity data set.

Design (Zhao et al., Sec. IV-A, plus the initial design the paper leaves implicit):
1. ``n_init`` points of a scrambled Sobol sequence (seeded), evaluated as one batch — IPV needs
   a fitted GP to start from, and Sobol fills [0,1]^d evenly for any n.
2. ``n_ipv`` sequential runs maximising the negative integrated posterior variance (learn the
   cost globally), SFGP surrogate, IPV integrated over a fixed Sobol set.
3. ``n_ei`` sequential runs of LogEI (default) or EI (find the good regions).
Total rows: n_init + n_ipv + n_ei. Every step is seeded from (seed, step), so one seed gives
one θ sequence. The objective is a plain callable (the tuner never imports the simulator).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from tuner.objective import DEFAULT_WEIGHTS, check_weights

FORMAT = "hil-tuner.lf-dataset"
FORMAT_VERSION = 1
ROW_KINDS = ("init", "ipv", "ei")
REQUIRED_KEYS = ("cost", "completed")

Objective = Callable[[np.ndarray], dict[str, np.ndarray]]
Progress = Callable[[int, int, dict[str, Any]], None]


class LFDatasetError(ValueError):
    """An LF data set file or an objective's output is not usable; the message says why."""


@dataclass
class LFDataset:
    """The stage-1 result: every simulated run, in order, with how it was chosen."""

    theta: np.ndarray  # [n, d] in [0,1]
    cost: np.ndarray  # [n]
    completed: np.ndarray  # [n] bool
    terms: dict[str, np.ndarray] = field(default_factory=dict)  # other per-run outputs, [n] each
    scenario: str | None = None
    seed: int | None = None
    acquisition: list[str] = field(default_factory=list)  # per row: "init" | "ipv" | "ei"
    versions: dict[str, str] = field(default_factory=dict)
    #: the J weights the costs were computed with (files older than this field: the defaults)
    weights: tuple[float, float, float] = DEFAULT_WEIGHTS

    def __len__(self) -> int:
        return int(self.theta.shape[0])

    def best(self) -> tuple[np.ndarray, float]:
        """θ and cost of the lowest-cost run."""
        i = int(np.argmin(self.cost))
        return self.theta[i].copy(), float(self.cost[i])

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "scenario": self.scenario,
            "seed": self.seed,
            "weights": list(self.weights),
            "versions": self.versions,
            "theta": self.theta.tolist(),
            "cost": self.cost.tolist(),
            "completed": self.completed.astype(bool).tolist(),
            "acquisition": list(self.acquisition),
            "terms": {k: [_finite_or_none(x) for x in v] for k, v in self.terms.items()},
        }

    def save(self, path: str | Path) -> None:
        """Write as JSON (written to a temporary file first, so a crash never leaves half a file)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=1))
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> LFDataset:
        """Read a file written by ``save``; LFDatasetError names the problem if it is malformed."""
        path = Path(path)
        try:
            raw = json.loads(path.read_text())
        except FileNotFoundError:
            raise LFDatasetError(f"LF data set {path} does not exist") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise LFDatasetError(f"LF data set {path} is not readable JSON: {exc}") from None
        return cls.from_json(raw, source=str(path))

    @classmethod
    def from_json(cls, raw: Any, source: str = "LF data set") -> LFDataset:
        def bad(why: str) -> LFDatasetError:
            return LFDatasetError(f"{source}: {why}")

        if not isinstance(raw, dict) or raw.get("format") != FORMAT:
            raise bad(f'not an LF data set (expected "format": "{FORMAT}")')
        if raw.get("format_version") != FORMAT_VERSION:
            raise bad(f"unsupported format_version {raw.get('format_version')!r}")
        try:
            theta = np.asarray(raw["theta"], dtype=np.float64)
            cost = np.asarray(raw["cost"], dtype=np.float64)
            completed = np.asarray(raw["completed"], dtype=bool)
            terms = {
                str(k): np.asarray([math.nan if x is None else x for x in v], dtype=np.float64)
                for k, v in raw.get("terms", {}).items()
            }
            acquisition = [str(a) for a in raw["acquisition"]]
        except KeyError as exc:
            raise bad(f"missing field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise bad(f"a field has the wrong type or shape ({exc})") from None
        n = cost.shape[0] if cost.ndim == 1 else -1
        if theta.ndim != 2 or theta.shape[0] != n or n < 1:
            raise bad("theta must be [n, d] and cost [n] with the same n >= 1")
        if not (np.isfinite(theta).all() and np.isfinite(cost).all()):
            raise bad("theta and cost must be finite numbers")
        if theta.min() < 0.0 or theta.max() > 1.0:
            raise bad("theta must be normalised to [0, 1]")
        if completed.shape != (n,) or len(acquisition) != n:
            raise bad("completed and acquisition must have one entry per run")
        if any(a not in ROW_KINDS for a in acquisition):
            raise bad(f"acquisition entries must be one of {ROW_KINDS}")
        if any(v.shape != (n,) for v in terms.values()):
            raise bad("every term must have one value per run")
        seed = raw.get("seed")
        try:
            weights = check_weights(raw.get("weights", DEFAULT_WEIGHTS))
        except ValueError as exc:
            raise bad(str(exc)) from None
        return cls(
            theta=theta,
            cost=cost,
            completed=completed,
            terms=terms,
            scenario=raw.get("scenario"),
            seed=None if seed is None else int(seed),
            acquisition=acquisition,
            versions={str(k): str(v) for k, v in raw.get("versions", {}).items()},
            weights=weights,
        )


def _finite_or_none(x: float) -> float | None:
    """JSON has no NaN/inf: a term that could not be computed (e.g. a failed lap) is null."""
    return float(x) if math.isfinite(x) else None


def library_versions() -> dict[str, str]:
    """Versions that decide the numbers of a run, recorded with the data set."""
    out = {}
    for dist in ("botorch", "gpytorch", "torch", "hil-tuner"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "unknown"
    return out


def _evaluate(objective: Objective, theta: np.ndarray) -> dict[str, np.ndarray]:
    """Call the objective and check what it returned (one value per θ row for every key)."""
    out = objective(theta)
    if not isinstance(out, dict):
        raise LFDatasetError(f"objective must return a dict of arrays, got {type(out).__name__}")
    missing = [k for k in REQUIRED_KEYS if k not in out]
    if missing:
        raise LFDatasetError(f"objective result lacks {', '.join(missing)}")
    arrays = {}
    for key, value in out.items():
        arr = np.asarray(value)
        if arr.ndim == 0:
            arr = arr.reshape(1)
        if arr.shape != (theta.shape[0],):
            raise LFDatasetError(
                f"objective returned {key!r} with shape {arr.shape} for {theta.shape[0]} runs"
            )
        arrays[key] = arr
    if not np.isfinite(arrays["cost"].astype(np.float64)).all():
        raise LFDatasetError("objective returned a non-finite cost (use the failure cost instead)")
    return arrays


def run_stage1(
    objective: Objective,
    *,
    d: int = 6,
    n_init: int = 8,
    n_ipv: int = 40,
    n_ei: int = 40,
    seed: int = 0,
    progress: Progress | None = None,
    scenario: str | None = None,
    weights: tuple[float, float, float] = DEFAULT_WEIGHTS,
    improvement: str = "logei",
) -> LFDataset:
    """Run stage 1 against ``objective(theta[n, d]) -> {"cost", "completed", ...}``.

    Keys beyond cost/completed (e.g. e_y_rms, e_psi_rms, ddelta_rms) are kept per run in
    ``terms`` (numeric ones only). ``progress(i, n_total, record)`` is called after each run.
    ``scenario`` and ``weights`` (those the objective scores J with) are recorded with the set: a
    session takes it only for the same scenario and weights, so that J means the same in both
    fidelities.
    """
    from scipy.stats import qmc

    from tuner.acquisition import improvement_acquisition, ipv_acquisition, optimize_acquisition
    from tuner.models.sfgp import fit_sfgp

    if n_init < 2:
        raise ValueError("stage 1 needs n_init >= 2 initial points to fit its first GP")
    if n_ipv < 0 or n_ei < 0:
        raise ValueError("n_ipv and n_ei must be >= 0")
    n_total = n_init + n_ipv + n_ei
    rows: list[dict[str, Any]] = []
    thetas: list[np.ndarray] = []

    def record(theta: np.ndarray, result: dict[str, np.ndarray], kind: str) -> None:
        earlier = set(rows[0]) - {"acquisition"} if rows else set(result)
        if set(result) != earlier:
            raise LFDatasetError(
                f"objective returned keys {sorted(result)}, earlier runs {sorted(earlier)}"
            )
        for i in range(theta.shape[0]):
            thetas.append(theta[i])
            row = {k: v[i].item() for k, v in result.items()}
            row["acquisition"] = kind
            rows.append(row)
            if progress is not None:
                progress(len(rows), n_total, {"theta": theta[i].tolist(), **row})

    with warnings.catch_warnings():  # scipy warns when n is not a power of 2; harmless here
        warnings.simplefilter("ignore", UserWarning)
        init = qmc.Sobol(d, scramble=True, seed=seed).random(n_init)
    record(init, _evaluate(objective, init), "init")

    ipv_seed = int(np.random.default_rng([seed, 1]).integers(2**31))
    for step in range(n_ipv + n_ei):
        step_seed = int(np.random.default_rng([seed, 2, step]).integers(2**31))
        X = np.asarray(thetas)
        Y = np.asarray([r["cost"] for r in rows], dtype=np.float64)
        # one start: ~80 runs of stage 1 must cost well under a minute, and the SFGP fit from
        # the prior modes is reliable on these space-filling designs
        model = fit_sfgp(X, Y, seed=step_seed, restarts=1)
        if step < n_ipv:
            kind, acqf = "ipv", ipv_acquisition(model, d, seed=ipv_seed)
            # IPV evaluations fantasise a model per candidate: fewer, well-spread raw samples
            theta, _ = optimize_acquisition(
                acqf, d, seed=step_seed, raw_samples=128, num_restarts=4
            )
        else:
            kind, acqf = "ei", improvement_acquisition(model, Y, improvement)
            theta, _ = optimize_acquisition(acqf, d, seed=step_seed)
        theta = theta.reshape(1, d)
        record(theta, _evaluate(objective, theta), kind)

    return _dataset(np.asarray(thetas), rows, scenario=scenario, seed=seed,
                    weights=check_weights(weights))


def _dataset(theta: np.ndarray, rows: list[dict[str, Any]], **meta: Any) -> LFDataset:
    keys = [k for k in rows[0] if k not in ("cost", "completed", "acquisition")]
    terms = {}
    for k in keys:
        try:
            terms[k] = np.asarray([r[k] for r in rows], dtype=np.float64)
        except (TypeError, ValueError):
            continue  # non-numeric extras (labels, reasons) are not part of the data set
    return LFDataset(
        theta=theta,
        cost=np.asarray([r["cost"] for r in rows], dtype=np.float64),
        completed=np.asarray([bool(r["completed"]) for r in rows]),
        terms=terms,
        acquisition=[r["acquisition"] for r in rows],
        versions=library_versions(),
        **meta,
    )
