"""The stage-2 session engine: the paper's loop on the car (Zhao et al., sec. V) as ask / tell over
one SQLite file (schema in :mod:`tuner.store`).

The loop: the LF data set from stage 1 is fixed; each iteration :meth:`Session.propose` fits the
multi-fidelity model (default AR1) on it plus the real laps so far and proposes θ; the operator
writes θ to the ECU, drives one lap, and :meth:`Session.tell` records the outcome. The first
proposal comes from the LF data alone (no HF data yet), later ones maximise LogEI on the HF
posterior (both inside the injected proposer, default :func:`tuner.propose.propose_next`).

Write before act, so that a killed console resumes with nothing lost:
- a proposal is committed as ``pending`` before :meth:`propose` returns it, i.e. before anyone
  writes it to the ECU; while it is pending, :meth:`propose` returns that same trial again (no
  duplicate proposals after a crash);
- :meth:`mark_running` is committed before the lap starts; a reopen after a crash turns every
  ``running`` trial into ``interrupted`` (the lap's outcome is unknown);
- a lap result is committed by :meth:`tell` before the next proposal can be made: at most one
  trial is open (``pending`` or ``running``) at a time — the car drives one lap at a time.

What the model sees (:meth:`training_data`): the LF set as stored, plus every ``completed`` trial
with its J and every ``failed`` trial with the configured failure cost (1.0 on the car). Trials
that are ``abandoned`` (external reason), ``interrupted`` (process died mid-lap) or ``invalid``
(telemetry lost frames, so J is not trustworthy) are kept and reported but NEVER fed to the model.

Baselines (:meth:`add_baseline`: the manually tuned θ, the best simulated θ) are evaluated but
never proposed, like Ax's attached trials. Their laps are real HF observations of the same cost
on the same car, so completed/failed baselines ARE training data — discarding a real lap would
waste the most expensive data there is. The paper reports them separately for comparison; the
``kind`` column keeps them apart for that.

Seeds: a proposal made with m HF observations in the model data gets ``config.seed + m + 1``
(trial m + 1's number when no lap was lost), so a session replayed from the same data proposes the
same θ, and a proposal after a lost lap (abandoned, interrupted, invalid: no new data) is that
lap's θ again rather than a re-roll of the acquisition optimiser's restarts.
"""

from __future__ import annotations

import csv
import json
import math
import sqlite3
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any, Self

import numpy as np

from dbc.envelope import Envelope
from tuner import store
from tuner.feasibility import feasibility_target
from tuner.objective import DEFAULT_WEIGHTS, check_weights, model_cost, weighted_cost
from tuner.proposal import Proposal, ProposalRequest
from tuner.session_records import (
    MANUAL_THETA,
    THETA_DIM,
    SessionConfig,
    Trial,
    as_theta,
    finite,
    json_text,
    now_iso,
    opt_float,
)
from tuner.store import SessionError

__all__ = [
    "MANUAL_THETA",
    "OUTCOMES",
    "THETA_DIM",
    "Session",
    "SessionConfig",
    "SessionError",
    "Trial",
]

#: Outcomes :meth:`Session.tell` accepts (``interrupted`` is only ever set by a reopen).
OUTCOMES = ("completed", "failed", "abandoned", "invalid")
OPEN_STATUSES = ("pending", "running")
_TERM_NAMES = ("e_y_rms", "e_psi_rms", "ddelta_rms")


Proposer = Callable[..., Proposal]


def _default_proposer(X_lf, Y_lf, X_hf, Y_hf, **kwargs) -> Proposal:
    """Lazy import so that ``import tuner.session`` never imports torch."""
    from tuner.propose import propose_next

    return propose_next(X_lf, Y_lf, X_hf, Y_hf, **kwargs)


_TRIAL_COLUMNS = [f.name for f in fields(Trial)]
#: CSV columns: θ spread over theta_1..theta_6, stats as a JSON string.
CSV_COLUMNS = (
    ["number", "kind", "status"]
    + [f"theta_{i + 1}" for i in range(THETA_DIM)]
    + [c for c in _TRIAL_COLUMNS if c not in ("number", "kind", "status", "theta", "created_at")]
)
CSV_COLUMNS.insert(CSV_COLUMNS.index("started_at"), "created_at")


class Session:
    """A stage-2 session on one SQLite file. Create with :meth:`create`, resume with :meth:`open`.

    A session opened for writing owns the file (one writer process at a time); ``readonly=True``
    reads it while someone else runs it (for ``hil-tune session show``).
    """

    def __init__(
        self,
        path: Path,
        conn: sqlite3.Connection,
        config: SessionConfig,
        *,
        lock_fd: int | None,
        proposer: Proposer | None,
    ) -> None:
        self.path = path
        self.config = config
        self._conn: sqlite3.Connection | None = conn
        self._lock_fd = lock_fd
        self._proposer = proposer or _default_proposer

    # ---------------------------------------------------------------- opening and closing

    @classmethod
    def create(
        cls,
        path: str | Path,
        config: SessionConfig | None = None,
        *,
        proposer: Proposer | None = None,
    ) -> Session:
        """A new session file at ``path``; refuses to overwrite anything."""
        path = Path(path)
        config = config or SessionConfig()
        if path.exists():
            raise SessionError(f"{path} already exists; open it to resume, or choose a new file")
        if not path.parent.is_dir():
            raise SessionError(f"directory {path.parent} does not exist")
        lock_fd = store.acquire_owner_lock(path, create=True)
        conn = store.connect(path)
        try:
            store.initialise(
                conn,
                {
                    "created_at": now_iso(),
                    "created_with": _package_version(),
                    "config": config.to_json(),
                },
            )
        except BaseException:
            conn.close()
            store.release_owner_lock(lock_fd)
            path.unlink(missing_ok=True)
            raise
        return cls(path, conn, config, lock_fd=lock_fd, proposer=proposer)

    @classmethod
    def open(
        cls, path: str | Path, *, readonly: bool = False, proposer: Proposer | None = None
    ) -> Session:
        """Resume the session at ``path``. Unless ``readonly``, takes the writer lock and turns
        trials left ``running`` by a dead process into ``interrupted``."""
        path = Path(path)
        if not path.exists():
            raise SessionError(f"no such session file: {path}")
        if not path.is_file():
            raise SessionError(f"{path} is not a file")
        lock_fd = None if readonly else store.acquire_owner_lock(path)
        try:
            conn = store.connect(path)
        except sqlite3.DatabaseError as exc:
            if lock_fd is not None:
                store.release_owner_lock(lock_fd)
            raise SessionError(f"{path} is not a hil-tune session file ({exc})") from None
        try:
            meta = store.read_meta(conn, path)
            config = SessionConfig.from_json(meta["config"])
            if readonly:
                conn.execute("PRAGMA query_only=ON")
            else:
                store.upgrade(conn, meta)
                with store.transaction(conn):
                    conn.execute(
                        "UPDATE trials SET status='interrupted', finished_at=? WHERE status='running'",
                        (now_iso(),),
                    )
        except BaseException:
            conn.close()
            if lock_fd is not None:
                store.release_owner_lock(lock_fd)
            raise
        return cls(path, conn, config, lock_fd=lock_fd, proposer=proposer)

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._lock_fd is not None:
            store.release_owner_lock(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def readonly(self) -> bool:
        return self._lock_fd is None

    @property
    def _db(self) -> sqlite3.Connection:
        if self._conn is None:
            raise SessionError(f"session {self.path} is closed")
        return self._conn

    def _writable(self) -> sqlite3.Connection:
        if self.readonly:
            raise SessionError(f"session {self.path} was opened read-only")
        return self._db

    # ---------------------------------------------------------------- the LF data set

    def set_lf_data(self, lf: Any) -> None:
        """Store the stage-1 LF data set (a :class:`tuner.stage1.LFDataset`). Once: it is fixed
        afterwards; setting the identical data again is a no-op (a resumed demo may do that)."""
        conn = self._writable()
        theta = np.asarray(lf.theta, dtype=float)
        cost = np.asarray(lf.cost, dtype=float).reshape(-1)
        n = cost.size
        if theta.ndim != 2 or theta.shape != (n, THETA_DIM):
            raise SessionError(
                f"LF θ must be [n, {THETA_DIM}] with one row per cost, got {theta.shape}"
            )
        if n == 0:
            raise SessionError("the LF data set is empty")
        for i, row in enumerate(theta):
            as_theta(row, f"LF run {i}")
        if not np.all(np.isfinite(cost)):
            raise SessionError("LF costs must be finite (failed runs carry the failure cost)")
        completed = np.asarray(getattr(lf, "completed", np.ones(n, bool)), dtype=bool).reshape(-1)
        acq = [  # LFDataset's default is [] (not recorded)
            None if a is None else str(a) for a in (getattr(lf, "acquisition", None) or [None] * n)
        ]
        term_cols = {}
        for name, values in dict(getattr(lf, "terms", None) or {}).items():
            try:
                term_cols[str(name)] = np.asarray(values, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                raise SessionError(f"LF term {name!r} is not numeric") from None
        if completed.size != n or len(acq) != n or any(v.size != n for v in term_cols.values()):
            raise SessionError("LF data set columns have different lengths")

        existing = self._lf_arrays()
        if existing is not None:
            if np.array_equal(existing[0], theta) and np.array_equal(existing[1], cost):
                return
            raise SessionError(f"session {self.path} already holds a different LF data set")
        if self.config.scenario is not None and getattr(lf, "scenario", None) not in (
            None,
            self.config.scenario,
        ):
            raise SessionError(
                f"LF data set is for scenario {lf.scenario!r}, the session for {self.config.scenario!r}"
            )
        try:
            lf_weights = check_weights(getattr(lf, "weights", None) or DEFAULT_WEIGHTS)
        except ValueError as exc:
            raise SessionError(f"LF data set: {exc}") from None
        if lf_weights != self.config.weights:
            raise SessionError(
                f"LF data set was scored with weights {lf_weights}, the session uses "
                f"{tuple(self.config.weights)}: J must mean the same in both fidelities"
            )
        lf_meta = {
            "n": n,
            "scenario": getattr(lf, "scenario", None),
            "seed": getattr(lf, "seed", None),
            "weights": list(lf_weights),
            "versions": dict(getattr(lf, "versions", None) or {}),
            "set_at": now_iso(),
        }
        rows = [
            (
                i,
                json.dumps(theta[i].tolist()),
                float(cost[i]),
                int(completed[i]),
                acq[i],
                json_text(
                    {k: float(v[i]) for k, v in term_cols.items() if math.isfinite(v[i])},
                    "LF terms",
                ),
            )
            for i in range(n)
        ]
        with store.transaction(conn):
            conn.executemany("INSERT INTO lf_points VALUES (?, ?, ?, ?, ?, ?)", rows)
            store.set_meta(conn, "lf", json_text(lf_meta, "LF metadata"))

    def _lf_arrays(self) -> tuple[np.ndarray, np.ndarray] | None:
        rows = self._db.execute("SELECT theta, cost FROM lf_points ORDER BY idx").fetchall()
        if not rows:
            return None
        X = np.array([json.loads(r["theta"]) for r in rows], dtype=float)
        Y = np.array([r["cost"] for r in rows], dtype=float)
        return X, Y

    def lf_summary(self) -> dict[str, Any] | None:
        """n, best J and its θ, failures, scenario, seed, versions — None before LF data is set."""
        rows = self._db.execute(
            "SELECT theta, cost, completed FROM lf_points ORDER BY idx"
        ).fetchall()
        if not rows:
            return None
        meta = json.loads(self._db.execute("SELECT value FROM meta WHERE key='lf'").fetchone()[0])
        done = [r for r in rows if r["completed"]]
        best = min(done or rows, key=lambda r: r["cost"])
        return {
            **{k: meta.get(k) for k in ("scenario", "seed", "weights", "versions", "set_at")},
            "n": len(rows),
            "n_failed": len(rows) - len(done),
            "best_cost": best["cost"],
            "best_theta": json.loads(best["theta"]),
        }

    def lf_dataset(self) -> Any:
        """The stored LF set as a :class:`tuner.stage1.LFDataset` (None before it is set), e.g. for
        a resumed demo; terms not stored for a run (non-finite) come back as NaN."""
        points = self.lf_points()
        if not points:
            return None
        from tuner.stage1 import LFDataset

        meta = json.loads(self._db.execute("SELECT value FROM meta WHERE key='lf'").fetchone()[0])
        names = sorted({k for p in points for k in p["terms"]})
        return LFDataset(
            theta=np.array([p["theta"] for p in points], dtype=float),
            cost=np.array([p["cost"] for p in points], dtype=float),
            completed=np.array([p["completed"] for p in points], dtype=bool),
            terms={k: np.array([p["terms"].get(k, np.nan) for p in points]) for k in names},
            scenario=meta.get("scenario"),
            seed=meta.get("seed"),
            acquisition=[p["acquisition"] for p in points if p["acquisition"] is not None],
            versions=meta.get("versions") or {},
            weights=tuple(meta.get("weights") or self.config.weights),
        )

    def lf_points(self) -> list[dict[str, Any]]:
        rows = self._db.execute("SELECT * FROM lf_points ORDER BY idx").fetchall()
        return [
            {
                "idx": r["idx"],
                "theta": json.loads(r["theta"]),
                "cost": r["cost"],
                "completed": bool(r["completed"]),
                "acquisition": r["acquisition"],
                "terms": json.loads(r["terms"]),
            }
            for r in rows
        ]

    # ---------------------------------------------------------------- trials

    def trials(self) -> list[Trial]:
        rows = self._db.execute("SELECT * FROM trials ORDER BY number").fetchall()
        return [Trial.from_row(r) for r in rows]

    def trial(self, number: int) -> Trial:
        row = self._db.execute("SELECT * FROM trials WHERE number=?", (int(number),)).fetchone()
        if row is None:
            raise SessionError(f"session {self.path} has no trial {number}")
        return Trial.from_row(row)

    def _open_trial(self) -> Trial | None:
        row = self._db.execute(
            "SELECT * FROM trials WHERE status IN ('pending', 'running') ORDER BY number LIMIT 1"
        ).fetchone()
        return None if row is None else Trial.from_row(row)

    def _next_number(self) -> int:
        return int(
            self._db.execute("SELECT COALESCE(MAX(number), 0) + 1 FROM trials").fetchone()[0]
        )

    def _insert(self, conn: sqlite3.Connection, **values: Any) -> Trial:
        values.setdefault("created_at", now_iso())
        cols = ", ".join(values)
        marks = ", ".join("?" for _ in values)
        conn.execute(f"INSERT INTO trials ({cols}) VALUES ({marks})", tuple(values.values()))
        return self.trial(values["number"])

    def training_data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(X_lf [n,6], Y_lf [n], X_hf [m,6], Y_hf [m])``: exactly what the model is fitted on.

        HF rows are the completed trials (their J) and the failed ones (the failure cost), of any
        kind, in trial order; abandoned, interrupted and invalid trials are never included.
        """
        lf = self._lf_arrays()
        if lf is None:
            raise SessionError(f"session {self.path} has no LF data set yet (run stage 1 first)")
        rows = self._db.execute(
            "SELECT theta, model_cost FROM trials WHERE status IN ('completed', 'failed') "
            "ORDER BY number"
        ).fetchall()
        X_hf = np.array([json.loads(r["theta"]) for r in rows], dtype=float).reshape(-1, THETA_DIM)
        Y_hf = np.array([r["model_cost"] for r in rows], dtype=float)
        return lf[0], lf[1], X_hf, Y_hf

    def proposal_request(self) -> ProposalRequest:
        """What the next proposal is computed from: the training data, the model options, and
        the seed ``config.seed + m + 1`` for m HF observations (module docstring). :meth:`propose`
        calls the proposer with exactly this; a caller that precomputes the proposal elsewhere
        (the console's worker process) must use it too."""
        X_lf, Y_lf, X_hf, Y_hf = self.training_data()
        number = self._next_number()
        c = self.config
        feas: dict[str, Any] = {}
        if c.failure_handling == "aware":
            G_lf, G_hf = self.feasibility_data()
            feas = {"G_lf": G_lf, "G_hf": G_hf, "p_min": c.p_min}
        return ProposalRequest(number, X_lf, Y_lf, X_hf, Y_hf, kind=c.model_kind,
                               acquisition=c.acquisition, seed=c.seed + len(Y_hf) + 1,
                               bounds=self.search_bounds(), **feas)

    def search_bounds(self) -> np.ndarray | None:
        """The session's envelope as the optimiser's normalised box (None: the whole θ table)."""
        if not self.config.envelope:
            return None
        try:
            return Envelope.from_mapping(self.config.envelope).normalised_bounds()
        except ValueError as exc:
            raise SessionError(f"the session's envelope is unusable: {exc}") from None

    def feasibility_data(self) -> tuple[np.ndarray, np.ndarray]:
        """g = log(limit usage) of every LF point and of the HF rows of :meth:`training_data`,
        in the same order (what failure-aware proposals model, :mod:`tuner.feasibility`)."""
        lf = self._db.execute(
            "SELECT completed, terms FROM lf_points ORDER BY idx").fetchall()
        terms_lf = [json.loads(r["terms"]) for r in lf]
        hf = self._db.execute(
            "SELECT status, max_abs_e_y, max_abs_e_psi FROM trials "
            "WHERE status IN ('completed', 'failed') ORDER BY number"
        ).fetchall()
        return (feasibility_target([t.get("max_abs_e_y") for t in terms_lf],
                                   [bool(r["completed"]) for r in lf],
                                   [t.get("max_abs_e_psi") for t in terms_lf]),
                feasibility_target([r["max_abs_e_y"] for r in hf],
                                   [r["status"] == "completed" for r in hf],
                                   [r["max_abs_e_psi"] for r in hf]))

    def propose(self) -> Trial:
        """The next θ to drive, committed as ``pending`` before it is returned.

        Returns the existing pending proposal if there is one (e.g. after a crash). Refuses while
        another trial is open: its result must be told first.
        """
        conn = self._writable()
        open_trial = self._open_trial()
        if open_trial is not None:
            if open_trial.kind == "proposal" and open_trial.status == "pending":
                return open_trial
            raise SessionError(
                f"trial {open_trial.number} ({open_trial.kind}) is {open_trial.status}: "
                "tell its outcome (or abandon it) before the next proposal"
            )
        req = self.proposal_request()
        p = self._proposer(*req.data, **req.options)
        theta = as_theta(p.theta, "proposer returned")
        with store.transaction(conn):
            return self._insert(
                conn,
                number=req.number,
                kind="proposal",
                theta=json.dumps(list(theta)),
                status="pending",
                pred_mean=opt_float(p.mean),
                pred_std=opt_float(p.std),
                acq_value=opt_float(p.acq_value),
                rho=opt_float(p.rho),
                p_complete=opt_float(getattr(p, "p_complete", None)),
                model_kind=p.kind,
                seed=req.seed,
                fit_seconds=opt_float(p.fit_seconds),
                acq_seconds=opt_float(p.acq_seconds),
            )

    def add_baseline(self, kind: str, theta: Sequence[float] | None = None) -> Trial:
        """A trial that is evaluated but was never proposed, committed as ``pending``.

        ``kind`` is ``"baseline-manual"`` (θ defaults to the configured manual θ) or
        ``"baseline-sim"`` (θ defaults to the best completed run of the LF set). Adding the same
        baseline again while it is still pending returns it (idempotent across a crash).
        """
        conn = self._writable()
        if kind not in ("baseline-manual", "baseline-sim"):
            raise SessionError(
                f"baseline kind must be 'baseline-manual' or 'baseline-sim', got {kind!r}"
            )
        if theta is None:
            if kind == "baseline-manual":
                theta = self.config.manual_theta
            else:
                lf = self.lf_summary()
                if lf is None:
                    raise SessionError("no LF data set yet: the best simulated θ is not known")
                theta = lf["best_theta"]
        t = as_theta(theta, kind)
        open_trial = self._open_trial()
        if open_trial is not None:
            if open_trial.kind == kind and open_trial.status == "pending" and open_trial.theta == t:
                return open_trial
            raise SessionError(
                f"trial {open_trial.number} ({open_trial.kind}) is {open_trial.status}: "
                "tell its outcome (or abandon it) before adding a baseline"
            )
        with store.transaction(conn):
            return self._insert(
                conn,
                number=self._next_number(),
                kind=kind,
                theta=json.dumps(list(t)),
                status="pending",
            )

    def add_imported(self, theta: Sequence[float], log_path: str | Path) -> Trial:
        """A lap driven outside this session (replayed from its log), opened as ``running`` so
        that :meth:`tell` records its outcome. Its kind, ``imported``, keeps it apart from
        proposals and baselines; a completed or failed import is HF data like any real lap."""
        conn = self._writable()
        t = as_theta(theta, "imported θ")
        open_trial = self._open_trial()
        if open_trial is not None:
            raise SessionError(
                f"trial {open_trial.number} is {open_trial.status}: finish it before importing laps"
            )
        with store.transaction(conn):
            return self._insert(conn, number=self._next_number(), kind="imported",
                                theta=json.dumps(list(t)), status="running",
                                started_at=now_iso(), log_path=str(log_path))

    def mark_running(self, trial_no: int, log_path: str | Path | None = None) -> None:
        """Commit that the lap of a pending trial is starting (call before starting it)."""
        conn = self._writable()
        with store.transaction(conn):
            t = self.trial(trial_no)
            if t.status != "pending":
                raise SessionError(
                    f"trial {trial_no} is {t.status}, only a pending trial can start"
                )
            conn.execute(
                "UPDATE trials SET status='running', started_at=?, log_path=? WHERE number=?",
                (now_iso(), None if log_path is None else str(log_path), t.number),
            )

    def tell(
        self,
        trial_no: int,
        outcome: str,
        *,
        cost: float | None = None,
        terms: Any = None,
        lap_time: float | None = None,
        note: str | None = None,
        stats: Mapping[str, Any] | None = None,
        max_abs_e_y: float | None = None,
        max_abs_e_psi: float | None = None,
    ) -> Trial:
        """Record the outcome of an open trial (or settle an interrupted one, e.g. from its log).

        ``completed`` needs ``cost`` (J); if ``terms`` are given (a mapping or an object with
        ``e_y_rms, e_psi_rms, ddelta_rms``, e.g. :class:`tuner.objective.CostTerms`) J must equal
        the configured weights applied to them. ``failed`` feeds the configured failure cost to
        the model (a measured ``cost`` is kept for reference). ``abandoned`` needs a ``note`` with
        the reason. ``invalid`` marks a lap whose telemetry lost frames (pass ``stats``).
        ``max_abs_e_y`` and ``max_abs_e_psi`` are the lap's peak |e_y| (m) and |e_ψ| (rad): the
        share of the limits it used is what failure-aware proposals model.
        """
        conn = self._writable()
        if outcome not in OUTCOMES:
            raise SessionError(f"outcome must be one of {OUTCOMES}, got {outcome!r}")
        cost_v = None if cost is None else finite(cost, "cost")
        term_v = _terms(terms)
        lap_v = None if lap_time is None else finite(lap_time, "lap time")
        peak_v = None if max_abs_e_y is None else finite(max_abs_e_y, "peak |e_y|")
        if peak_v is not None and peak_v < 0:
            raise SessionError(f"peak |e_y| cannot be negative, got {peak_v}")
        peak_psi = None if max_abs_e_psi is None else finite(max_abs_e_psi, "peak |e_psi|")
        if peak_psi is not None and peak_psi < 0:
            raise SessionError(f"peak |e_psi| cannot be negative, got {peak_psi}")
        stats_json = None if stats is None else json_text(dict(stats), "frame statistics")
        if outcome == "completed":
            if cost_v is None:
                raise SessionError("a completed lap needs its cost J")
            if term_v is not None:
                expected = weighted_cost(*term_v, self.config.weights)
                if not math.isclose(expected, cost_v, rel_tol=1e-6, abs_tol=1e-9):
                    raise SessionError(
                        f"J={cost_v:.6g} does not match the session weights {self.config.weights} "
                        f"applied to the terms (gives {expected:.6g}); was J computed with other weights?"
                    )
            model_cost_v: float | None = model_cost(cost_v, True, self.config.failure_cost)
        elif outcome == "failed":
            model_cost_v = model_cost(math.nan, False, self.config.failure_cost)
        else:
            model_cost_v = None
        if outcome == "abandoned" and not (note and note.strip()):
            raise SessionError("abandoning a trial needs a note saying why")
        with store.transaction(conn):
            t = self.trial(trial_no)
            if t.status not in (*OPEN_STATUSES, "interrupted"):
                raise SessionError(f"trial {trial_no} is already {t.status}; its outcome is final")
            if t.status == "pending" and outcome != "abandoned":
                raise SessionError(
                    f"trial {trial_no} is pending: mark it running before its lap starts "
                    "(a pending trial can only be abandoned)"
                )
            conn.execute(
                "UPDATE trials SET status=?, cost=?, model_cost=?, e_y_rms=?, e_psi_rms=?, "
                "ddelta_rms=?, lap_time=?, max_abs_e_y=?, max_abs_e_psi=?, note=COALESCE(?, note), "
                "stats=COALESCE(?, stats), finished_at=? WHERE number=?",
                (
                    outcome,
                    cost_v,
                    model_cost_v,
                    *(term_v or (None, None, None)),
                    lap_v,
                    peak_v,
                    peak_psi,
                    note,
                    stats_json,
                    now_iso(),
                    t.number,
                ),
            )
        return self.trial(trial_no)

    def best(self) -> Trial | None:
        """The completed trial (any kind) with the lowest J."""
        row = self._db.execute(
            "SELECT * FROM trials WHERE status='completed' ORDER BY cost, number LIMIT 1"
        ).fetchone()
        return None if row is None else Trial.from_row(row)

    # ---------------------------------------------------------------- reports

    def summary(self) -> dict[str, Any]:
        """Everything ``hil-tune session show --json`` prints: config, LF summary, trials, best."""
        meta = store.read_meta(self._db, self.path)
        trials = self.trials()
        counts: dict[str, int] = {}
        for t in trials:
            counts[t.status] = counts.get(t.status, 0) + 1
        best = self.best()
        return {
            "path": str(self.path),
            "schema_version": int(meta["schema_version"]),
            "created_at": meta.get("created_at"),
            "created_with": meta.get("created_with"),
            "config": asdict(self.config),
            "lf": self.lf_summary(),
            "n_trials": len(trials),
            "status_counts": counts,
            "best": None if best is None else best.to_dict(),
            "trials": [t.to_dict() for t in trials],
        }

    def export_json(self, path: str | Path) -> None:
        """The summary plus every LF point, as one JSON document."""
        doc = {**self.summary(), "lf_points": self.lf_points()}
        _write_text(Path(path), json.dumps(doc, indent=2, allow_nan=False) + "\n")

    def export_csv(self, path: str | Path) -> None:
        """One row per trial (columns :data:`CSV_COLUMNS`; empty cell = no value)."""
        path = Path(path)
        lines: list[dict[str, Any]] = []
        for t in self.trials():
            d = t.to_dict()
            row = {k: v for k, v in d.items() if k != "theta"}
            row.update({f"theta_{i + 1}": v for i, v in enumerate(t.theta)})
            row["stats"] = None if t.stats is None else json.dumps(t.stats, sort_keys=True)
            lines.append({k: ("" if row[k] is None else row[k]) for k in CSV_COLUMNS})
        try:
            with path.open("w", newline="", encoding="utf-8") as fh:
                writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
                writer.writeheader()
                writer.writerows(lines)
        except OSError as exc:
            raise SessionError(f"cannot write {path}: {exc.strerror}") from None


def _terms(terms: Any) -> tuple[float, float, float] | None:
    if terms is None:
        return None
    if isinstance(terms, Mapping):
        missing = [k for k in _TERM_NAMES if k not in terms]
        if missing:
            raise SessionError(f"terms need {_TERM_NAMES}, missing {missing}")
        values = [terms[k] for k in _TERM_NAMES]
    else:
        try:
            values = [getattr(terms, k) for k in _TERM_NAMES]
        except AttributeError:
            raise SessionError(f"terms need {_TERM_NAMES}, got {terms!r}") from None
    return tuple(finite(v, n) for v, n in zip(values, _TERM_NAMES))  # type: ignore[return-value]


def _write_text(path: Path, text: str) -> None:
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise SessionError(f"cannot write {path}: {exc.strerror}") from None


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hil-tuner")
    except PackageNotFoundError:
        return "unknown"
