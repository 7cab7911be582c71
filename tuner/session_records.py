"""The records a stage-2 session stores: its configuration and its trials, with the validation
that keeps wrong data out of the session file (θ outside [0,1]^6, NaN costs, unknown model kinds).

Kept apart from the engine (:mod:`tuner.session`) so readers of a session — the CLI, the console —
can use these types without the engine's ask/tell logic.
"""

from __future__ import annotations

import json
import math
import sqlite3
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from datetime import UTC, datetime
from typing import Any

import numpy as np

from dbc.theta import SAFE_THETA_NORMALISED, THETA_TABLE
from tuner.feasibility import DEFAULT_P_MIN, check_p_min
from tuner.objective import CAR_FAILURE_COST, DEFAULT_WEIGHTS, check_weights
from tuner.store import SessionError

THETA_DIM = len(THETA_TABLE)
#: The default manual baseline: the ECU's built-in safe set, a conservative manual tuning.
MANUAL_THETA: tuple[float, ...] = SAFE_THETA_NORMALISED
MODEL_KINDS = ("sfgp", "ar1", "nargp")
ACQUISITIONS = ("logei", "ei")
FAILURE_HANDLING = ("aware", "fixed")


def now_iso() -> str:
    """UTC timestamp, ISO 8601 with milliseconds: sortable as text and unambiguous in exports."""
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def as_theta(theta: Any, what: str) -> tuple[float, ...]:
    """θ as a tuple of THETA_DIM finite floats in [0, 1], or a clear error."""
    try:
        arr = np.asarray(theta, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise SessionError(f"{what}: θ must be {THETA_DIM} numbers, got {theta!r}") from None
    if arr.size != THETA_DIM:
        raise SessionError(f"{what}: θ must have {THETA_DIM} entries, got {arr.size}")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0.0) or np.any(arr > 1.0):
        raise SessionError(f"{what}: θ must be normalised to [0, 1], got {arr.tolist()}")
    return tuple(float(v) for v in arr)


def finite(value: Any, what: str) -> float:
    """``value`` as a finite float; NaN or ∞ would poison the GP fit, so they are refused."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SessionError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise SessionError(f"{what} must be finite, got {v}")
    return v


def opt_float(value: Any) -> float | None:
    """float, keeping None (a prediction the proposer did not make)."""
    return None if value is None else float(value)


def json_text(obj: Any, what: str) -> str:
    """Strict JSON (no NaN, which other JSON readers reject), or a clear error naming ``what``."""
    try:
        return json.dumps(obj, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise SessionError(
            f"{what} must be JSON-serialisable with finite numbers ({exc})"
        ) from None


@dataclass(frozen=True)
class SessionConfig:
    """What a session is run with; fixed when the session is created.

    ``envelope`` is the safe envelope exactly as the operator gave it (e.g.
    ``{"normalised": {"lower": [...], "upper": [...]}}`` or physical bounds per parameter); the
    bridge enforces it on every θ it writes, the session stores it so a session file says what
    it was run under.
    """

    scenario: str | None = None
    envelope: dict[str, Any] | None = None
    weights: tuple[float, float, float] = DEFAULT_WEIGHTS
    failure_cost: float = CAR_FAILURE_COST
    manual_theta: tuple[float, ...] = MANUAL_THETA
    model_kind: str = "ar1"
    acquisition: str = "logei"
    seed: int = 0
    #: "aware": failure-aware proposals (:mod:`tuner.feasibility`), "fixed": the paper's fixed
    #: failure cost only. Sessions from before the option existed read back as "fixed".
    failure_handling: str = "aware"
    p_min: float = DEFAULT_P_MIN

    def __post_init__(self) -> None:
        try:
            w = check_weights(self.weights, "cost weights")
        except ValueError as exc:
            raise SessionError(str(exc)) from None
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "failure_cost", finite(self.failure_cost, "failure cost"))
        object.__setattr__(self, "manual_theta", as_theta(self.manual_theta, "manual baseline"))
        if self.model_kind not in MODEL_KINDS:
            raise SessionError(f"model kind must be one of {MODEL_KINDS}, got {self.model_kind!r}")
        if self.acquisition not in ACQUISITIONS:
            raise SessionError(
                f"acquisition must be one of {ACQUISITIONS}, got {self.acquisition!r}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise SessionError(f"seed must be an integer, got {self.seed!r}")
        if self.failure_handling not in FAILURE_HANDLING:
            raise SessionError(f"failure handling must be one of {FAILURE_HANDLING}, "
                               f"got {self.failure_handling!r}")
        try:
            object.__setattr__(self, "p_min", check_p_min(self.p_min))
        except ValueError as exc:
            raise SessionError(str(exc)) from None
        if self.envelope is not None:
            if not isinstance(self.envelope, Mapping):
                raise SessionError("envelope must be a mapping (JSON object)")
            json_text(dict(self.envelope), "envelope")

    def to_json(self) -> str:
        return json_text(asdict(self), "session config")

    @classmethod
    def from_json(cls, text: str) -> SessionConfig:
        data = json.loads(text)
        known = {f.name for f in fields(cls)}
        data = {k: v for k, v in data.items() if k in known}
        data.setdefault("failure_handling", "fixed")  # what a session had before the option
        for key in ("weights", "manual_theta"):
            if key in data:
                data[key] = tuple(data[key])
        return cls(**data)


@dataclass(frozen=True)
class Trial:
    """One stage-2 trial as stored. ``theta`` is normalised to [0, 1]^6.

    ``cost`` is J as measured (may be present for failed or invalid laps, for reference);
    ``model_cost`` is what the model is given (J capped by :func:`tuner.objective.model_cost`, or the failure cost), None if not model data.
    """

    number: int
    kind: str
    theta: tuple[float, ...]
    status: str
    created_at: str
    cost: float | None = None
    model_cost: float | None = None
    e_y_rms: float | None = None
    e_psi_rms: float | None = None
    ddelta_rms: float | None = None
    lap_time: float | None = None
    max_abs_e_y: float | None = None
    max_abs_e_psi: float | None = None
    pred_mean: float | None = None
    pred_std: float | None = None
    acq_value: float | None = None
    rho: float | None = None
    p_complete: float | None = None
    model_kind: str | None = None
    seed: int | None = None
    fit_seconds: float | None = None
    acq_seconds: float | None = None
    started_at: str | None = None
    finished_at: str | None = None
    note: str | None = None
    log_path: str | None = None
    stats: dict[str, Any] | None = field(default=None, hash=False)

    @classmethod
    def from_row(cls, row: sqlite3.Row) -> Trial:
        data = dict(row)
        data["theta"] = tuple(json.loads(data["theta"]))
        data["stats"] = json.loads(data["stats"]) if data["stats"] is not None else None
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["theta"] = list(self.theta)
        return d
