"""The low-fidelity data set: stage 1's output, a session's fixed LF data, a JSON file.

Torch-free (numpy only), so the session, the console and the command line can load, check and
show a data set without importing the models.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dbc.errors import HilTunerError
from tuner.objective import DEFAULT_WEIGHTS, check_weights

FORMAT = "hil-tuner.lf-dataset"
FORMAT_VERSION = 1
ROW_KINDS = ("init", "ipv", "ei")
#: Every field a file must have: a set without its scenario or weights cannot be checked against
#: the session that takes it.
REQUIRED_FIELDS = ("theta", "cost", "completed", "acquisition", "scenario", "weights")
#: Largest J a file may hold: J is a sum of RMS errors (about 0.01–2 here); a cost far beyond
#: that is a corrupt file, and it would overflow the model's standardisation.
MAX_COST = 1e3
class LFDatasetError(HilTunerError, ValueError):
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
        missing = [k for k in REQUIRED_FIELDS if k not in raw]
        if missing:
            raise bad(f"missing field {missing[0]!r}")
        theta_rows = raw["theta"]
        if not isinstance(theta_rows, list) or not all(isinstance(r, list) for r in theta_rows):
            raise bad("theta has the wrong type: a list of rows of numbers")
        theta = np.asarray([_numbers(r, "theta", bad) for r in theta_rows], dtype=np.float64)
        cost = np.asarray(_numbers(raw["cost"], "cost", bad), dtype=np.float64)
        completed_raw = raw["completed"]
        if not isinstance(completed_raw, list) or not all(isinstance(c, bool) for c in completed_raw):
            raise bad("completed must be a list of true/false")
        completed = np.asarray(completed_raw, dtype=bool)
        if not isinstance(raw["acquisition"], list):
            raise bad("acquisition must be a list")
        acquisition = [str(a) for a in raw["acquisition"]]
        terms_raw = raw.get("terms", {})
        if not isinstance(terms_raw, dict):
            raise bad("terms must be an object of lists")
        terms = {str(k): np.asarray(_numbers(v, f"term {k}", bad, allow_null=True),
                                    dtype=np.float64) for k, v in terms_raw.items()}
        n = cost.shape[0]
        if theta.ndim != 2 or theta.shape[0] != n or n < 1:
            raise bad("theta must be [n, d] and cost [n] with the same n >= 1")
        if not np.isfinite(theta).all():
            raise bad("theta must be finite numbers")
        if theta.min() < 0.0 or theta.max() > 1.0:
            raise bad("theta must be normalised to [0, 1]")
        if not np.isfinite(cost).all() or cost.min() < 0.0 or cost.max() > MAX_COST:
            raise bad(f"every cost must be a finite J in [0, {MAX_COST:g}] (J is a sum of RMS "
                      f"values; got {cost.min():g} … {cost.max():g})")
        if completed.shape != (n,) or len(acquisition) != n:
            raise bad("completed and acquisition must have one entry per run")
        if any(a not in ROW_KINDS for a in acquisition):
            raise bad(f"acquisition entries must be one of {ROW_KINDS}")
        if any(v.shape != (n,) for v in terms.values()):
            raise bad("every term must have one value per run")
        scenario = raw["scenario"]
        if not isinstance(scenario, str) or not scenario:
            raise bad(f"scenario must be the simulated plant's name, got {scenario!r}")
        seed = raw.get("seed")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
            raise bad(f"seed must be a non-negative integer or null, got {seed!r}")
        versions = raw.get("versions", {})
        if not isinstance(versions, dict):
            raise bad("versions must be an object")
        try:
            weights = check_weights(raw["weights"])
        except ValueError as exc:
            raise bad(str(exc)) from None
        return cls(
            theta=theta,
            cost=cost,
            completed=completed,
            terms=terms,
            scenario=scenario,
            seed=seed,
            acquisition=acquisition,
            versions={str(k): str(v) for k, v in versions.items()},
            weights=weights,
        )


def _numbers(values: Any, what: str, bad: Callable[[str], LFDatasetError], *,
             allow_null: bool = False) -> list[float]:
    """A JSON list of numbers (not strings, not booleans) as floats; null → NaN if allowed."""
    if not isinstance(values, list):
        raise bad(f"{what} has the wrong type: a list of numbers")
    out = []
    for v in values:
        if v is None and allow_null:
            out.append(math.nan)
        elif isinstance(v, bool) or not isinstance(v, int | float):
            raise bad(f"{what} has the wrong type: {v!r} is not a number")
        else:
            out.append(float(v))
    return out


def _finite_or_none(x: float) -> float | None:
    """JSON has no NaN/inf: a term that could not be computed (e.g. a failed lap) is null."""
    return float(x) if math.isfinite(x) else None
