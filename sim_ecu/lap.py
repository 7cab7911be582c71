"""Closed-loop lap simulation: planner → matcher → controllers → vehicle, at the controller rate.

One implementation serves a batch of θ (numpy, :data:`~sim_ecu.xp.VEC`) and a single car (Python
floats, :data:`~sim_ecu.xp.SCALAR`, ~10× faster at n = 1 and what the ECU steps in real time).

- Controller at 100 Hz; the plant integrated by classic RK4 over each controller period with δ
  and F_x held (zero-order hold, as on an ECU).
- Flying start: the car starts on the start line (mid first straight) exactly on the path, at the
  planned speed, so the lap measures tracking rather than launch.
- A lap ends *completed* when the matched arc length reaches one lap length, or *failed* as soon as
  the measured |e_y| exceeds ``fail_e_y`` (3 m) or the measured |e_ψ| exceeds ``fail_e_psi``
  (0.12 rad, why: :data:`~dbc.lap_contract.FAIL_E_PSI`) — the rule of
  :func:`dbc.lap_contract.limit_crossed`, the bridge's check too — or when the lap takes longer
  than ``max_time_factor`` × the planned lap time. A failed lap costs ``failure_cost`` (0.5 in
  the simulation studies).
- J comes from :func:`tuner.objective.cost_rows` (one lap, as ``cost_terms``) or ``cost_columns``
  (a batch of laps of many lengths) over the samples of the lap (k = 0 … N−1, taken at the start
  of each controller period), from the *measured* e_y, e_ψ (what the ECU streams) and the
  commanded δ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from dbc.lap_contract import FAIL_E_PSI, FAIL_E_Y, limit_crossed
from dbc.theta import validate_theta
from sim_ecu.controller import (
    ControllerConfig,
    LateralController,
    SpeedController,
    gains_from_theta,
)
from sim_ecu.matcher import ReferenceTable, curvature_at, match
from sim_ecu.planner import plan_speed
from sim_ecu.scenarios import NOISE_DAYS, NOMINAL, SIM_EFFECTS, PlantEffects, get_scenario
from sim_ecu.track import TrackSpec, default_track
from sim_ecu.vehicle import Drivetrain, VehicleParams, derivative_kernel
from sim_ecu.xp import SCALAR, VEC
from tuner.objective import (
    DEFAULT_WEIGHTS,
    SIM_FAILURE_COST,
    cost_columns,
    cost_rows,
    model_cost,
)

TRACE_KEYS = ("t", "s", "x", "y", "v", "e_y", "e_psi", "delta")


@dataclass(frozen=True)
class LapSetup:
    """Everything about a lap that is not the plant or θ: track, plan, controller settings."""

    track: TrackSpec = TrackSpec()
    #: the plan's share of the nominal grip: "near the friction limit" (the paper), chosen by
    #: measurement so that Tab. 1's perturbations give real fidelity gaps (README, "The tuning
    #: problem"); at 0.85 study3's optimum is within 0.004 of nominal's J*, at 0.90 the nominal
    #: car completes few laps
    grip_fraction: float = 0.88
    control: ControllerConfig = ControllerConfig()
    fail_e_y: float = FAIL_E_Y
    fail_e_psi: float = FAIL_E_PSI
    max_time_factor: float = 1.5

    def reference(self) -> ReferenceTable:
        return _reference(self.track, self.grip_fraction)

    def planned_lap_time(self) -> float:
        return _plan(self.track, self.grip_fraction).lap_time


_REF_CACHE: dict = {}


def _plan(spec: TrackSpec, grip: float):
    key = ("plan", spec, grip)
    if key not in _REF_CACHE:
        _REF_CACHE[key] = plan_speed(default_track(spec), NOMINAL, grip)
    return _REF_CACHE[key]


def _reference(spec: TrackSpec, grip: float) -> ReferenceTable:
    key = ("ref", spec, grip)
    if key not in _REF_CACHE:
        _REF_CACHE[key] = ReferenceTable.build(default_track(spec), _plan(spec, grip))
    return _REF_CACHE[key]


@lru_cache(maxsize=16)
def measurement_noise(effects: PlantEffects, n_steps: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Seeded first-order (AR(1)) noise on e_y and e_ψ with the configured std and correlation time.

    The same realisation for every θ of a batch: the noise belongs to the "day on the track", so
    a batch and single laps give identical results.
    """
    if effects.pos_noise == 0.0 and effects.heading_noise == 0.0:
        z = np.zeros(n_steps)
        z.flags.writeable = False
        return z, z
    rng = np.random.default_rng(effects.noise_seed)
    a = math.exp(-dt / effects.noise_tau)
    w = rng.standard_normal((2, n_steps)) * math.sqrt(1.0 - a * a)
    out = np.empty((2, n_steps))
    out[:, 0] = rng.standard_normal(2)
    for k in range(1, n_steps):
        out[:, k] = a * out[:, k - 1] + w[:, k]
    ny, npsi = out[0] * effects.pos_noise, out[1] * effects.heading_noise
    ny.flags.writeable = npsi.flags.writeable = False  # cached and shared: read-only
    return ny, npsi


class ClosedLoop:
    """Cars on the track under the tracking controller, stepped one controller period at a time.

    ``theta`` is [n, 6] normalised; with ``scalar=True`` (n must be 1) the state is Python floats.
    Call :meth:`step` repeatedly: it returns the sample of the current period (measured e_y, e_ψ,
    the commanded δ, arc length, speed, position) and then advances the plant by one period.
    """

    def __init__(
        self,
        theta,
        params: VehicleParams,
        effects: PlantEffects = SIM_EFFECTS,
        setup: LapSetup = LapSetup(),
        scalar: bool | None = None,
    ) -> None:
        theta = validate_theta(theta)
        self.n = theta.shape[0]
        self.scalar = (self.n == 1) if scalar is None else scalar
        if self.scalar and self.n != 1:
            raise ValueError("the scalar path steps exactly one car")
        xp = self.xp = SCALAR if self.scalar else VEC
        self.params, self.effects, self.setup = params, effects, setup
        c = self.cfg = setup.control
        self.ref = setup.reference()
        self.max_steps = math.ceil(setup.planned_lap_time() * setup.max_time_factor / c.dt)
        ny, npsi = measurement_noise(effects, self.max_steps + 1, c.dt)
        self.noise_y = ny.tolist() if self.scalar else ny
        self.noise_psi = npsi.tolist() if self.scalar else npsi
        self._f = derivative_kernel(xp, params)
        self.drivetrain = Drivetrain(xp, params)
        self._actuator = effects.actuator_lag > 0.0 or effects.actuator_rate is not None
        self.k = 0
        # flying start on the path at the planned speed
        start = {k: float(v[0]) for k, v in self.ref.columns.items()}
        x0, y0, psi0, kappa0, v0 = (start[k] for k in ("x", "y", "psi", "kappa", "v"))
        one = 1.0 if self.scalar else np.ones(self.n)
        self.px, self.py, self.psi = x0 * one, y0 * one, psi0 * one
        self.vx, self.vy, self.w = v0 * one, 0.0 * one, v0 * kappa0 * one
        self.s = -v0 * c.dt * one  # so that the first match searches from s = 0
        gains = gains_from_theta(theta, c.dt, self.scalar)
        # every scenario is controlled with the nominal model: the controller never knows the plant
        self.lateral = LateralController(xp, gains, c, NOMINAL, kappa0, v0, one)
        self.speed = SpeedController(xp, c, NOMINAL, one)
        self.delta_act = self.lateral.delta_prev

    def step(self):
        """Sample k → ``(e_y, e_psi, delta, s, v, x, y)``, then integrate to k+1."""
        xp, c, k = self.xp, self.cfg, self.k
        s, e_y, e_psi, _, v_ref, a_ref = match(
            xp, self.ref, self.px, self.py, self.psi, self.s + self.vx * c.dt
        )
        e_y = e_y + self.noise_y[k]
        e_psi = e_psi + self.noise_psi[k]
        kappa_ff = curvature_at(xp, self.ref, s + self.vx * c.preview)
        delta = self.lateral.step(e_y, e_psi, kappa_ff, self.vx)
        tau = self.speed.step(self.vx, v_ref, a_ref)
        sample = (e_y, e_psi, delta, s, self.vx, self.px, self.py)
        self._advance(delta, self.drivetrain.force(tau, self.vx))
        self.s = s - self.vx * c.dt  # the next match searches from here + v·dt
        self.k = k + 1
        return sample

    def _advance(self, delta_cmd, Fx) -> None:
        xp, dt, eff = self.xp, self.cfg.dt, self.effects
        if self._actuator:
            target = self.delta_act + (delta_cmd - self.delta_act) * (dt / (eff.actuator_lag + dt))
            if eff.actuator_rate is not None:
                r = eff.actuator_rate * dt
                target = xp.clip(target, self.delta_act - r, self.delta_act + r)
            delta = target
        else:
            delta = delta_cmd
        self.delta_act = d = delta
        sd, cd = xp.sincos(d)
        fs, fc = Fx * sd, Fx * cd  # held over the period, like δ
        px, py, psi, vx, vy, w = self.px, self.py, self.psi, self.vx, self.vy, self.w
        h, f_ = 0.5 * dt, self._f
        k1 = f_(psi, vx, vy, w, d, sd, cd, fs, fc)
        k2 = f_(psi + h * k1[2], vx + h * k1[3], vy + h * k1[4], w + h * k1[5], d, sd, cd, fs, fc)
        k3 = f_(psi + h * k2[2], vx + h * k2[3], vy + h * k2[4], w + h * k2[5], d, sd, cd, fs, fc)
        k4 = f_(psi + dt * k3[2], vx + dt * k3[3], vy + dt * k3[4], w + dt * k3[5], d, sd, cd, fs,
                fc)
        f = dt / 6.0
        self.px = px + f * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
        self.py = py + f * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        self.psi = psi + f * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
        self.vx = vx + f * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
        self.vy = vy + f * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
        self.w = w + f * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5])

    def take(self, idx: np.ndarray) -> None:
        """Keep only the cars ``idx`` (batch compaction once some laps have ended)."""
        for name in ("px", "py", "psi", "vx", "vy", "w", "s", "delta_act"):
            setattr(self, name, getattr(self, name)[idx])
        self.lateral.take(idx)
        self.speed.take(idx)
        self.n = len(idx)


@dataclass
class LapResults:
    """Per-lap results of :func:`simulate_laps` (arrays of length n); traces on request."""

    cost: np.ndarray
    completed: np.ndarray
    e_y_rms: np.ndarray
    e_psi_rms: np.ndarray
    ddelta_rms: np.ndarray
    lap_time: np.ndarray
    # peaks over the lap's samples (a failed lap's include its failing sample)
    max_abs_e_y: np.ndarray
    max_abs_e_psi: np.ndarray
    n_samples: np.ndarray
    dt: float
    traces: list[dict[str, np.ndarray]] | None = None

    def row(self, i: int) -> dict:
        """Lap i as plain Python values (the CLI's JSON)."""
        return {
            "cost": float(self.cost[i]),
            "completed": bool(self.completed[i]),
            "e_y_rms": float(self.e_y_rms[i]),
            "e_psi_rms": float(self.e_psi_rms[i]),
            "ddelta_rms": float(self.ddelta_rms[i]),
            "lap_time": float(self.lap_time[i]),
            "max_abs_e_y": float(self.max_abs_e_y[i]),
            "max_abs_e_psi": float(self.max_abs_e_psi[i]),
            "n_samples": int(self.n_samples[i]),
        }

    def as_dict(self) -> dict[str, np.ndarray]:
        keys = ("cost", "completed", "e_y_rms", "e_psi_rms", "ddelta_rms", "lap_time",
                "max_abs_e_y", "max_abs_e_psi")
        return {k: getattr(self, k) for k in keys}


def simulate_laps(
    theta,
    params: VehicleParams = NOMINAL,
    *,
    effects: PlantEffects = SIM_EFFECTS,
    setup: LapSetup = LapSetup(),
    failure_cost: float = SIM_FAILURE_COST,
    weights: tuple[float, float, float] = DEFAULT_WEIGHTS,
    traces: bool = False,
    batch: int = 1024,
) -> LapResults:
    """One flying lap for every row of ``theta`` [n, 6] (normalised) on the plant ``params``, with
    the simulation's actuator and sensor model unless ``effects`` says otherwise (so
    ``simulate_laps(theta)`` is the nominal scenario).

    Batches run vectorised (``batch`` cars at a time); a single θ runs on the scalar path. The
    result is the same either way. A failed lap reports its RMS terms up to the failure but
    ``cost = failure_cost``.
    """
    theta = validate_theta(theta)
    n = theta.shape[0]
    parts = []
    for start in range(0, n, batch):
        parts.append(_run(theta[start : start + batch], params, effects, setup, failure_cost, weights, traces))
    out = LapResults(
        *(np.concatenate([getattr(p, k) for p in parts]) for k in (
            "cost", "completed", "e_y_rms", "e_psi_rms", "ddelta_rms", "lap_time", "max_abs_e_y",
            "max_abs_e_psi", "n_samples")),
        dt=setup.control.dt,
        traces=[t for p in parts for t in p.traces] if traces else None,
    )
    return out


def simulate_scenario(theta, scenario: str, *, days: int = NOISE_DAYS,
                      failure_cost: float = SIM_FAILURE_COST, **kwargs) -> LapResults:
    """A named scenario's cost of each θ: one lap on each of ``days`` noise days of its plant.

    J is the mean over the days, and θ counts as completed only if every day's lap completes
    (otherwise J = ``failure_cost``): the expected cost of a θ that survives the sensor noise,
    not one lucky realisation of it. With a single day the optima sit on feasible needles whose
    neighbours fail, and the integral gain runs to the top of any range (README, "The tuning
    problem"). Peaks are the worst day's, the other terms the days' means; traces are day 0's,
    which is the lap :class:`~sim_ecu.ecu.SimEcu` drives.
    """
    if days < 1:
        raise ValueError(f"days must be ≥ 1, got {days}")
    sc = get_scenario(scenario)
    laps = [simulate_laps(theta, sc.params, effects=sc.effects.on_day(d), failure_cost=failure_cost,
                          **kwargs) for d in range(days)]
    if days == 1:
        return laps[0]
    completed = np.logical_and.reduce([r.completed for r in laps])
    mean = {k: np.mean([getattr(r, k) for r in laps], axis=0)
            for k in ("e_y_rms", "e_psi_rms", "ddelta_rms", "lap_time")}
    return LapResults(
        cost=model_cost(np.mean([r.cost for r in laps], axis=0), completed, failure_cost),
        completed=completed,
        **mean,
        max_abs_e_y=np.max([r.max_abs_e_y for r in laps], axis=0),
        max_abs_e_psi=np.max([r.max_abs_e_psi for r in laps], axis=0),
        n_samples=laps[0].n_samples,
        dt=laps[0].dt,
        traces=laps[0].traces,
    )


def _run(theta, params, effects, setup, failure_cost, weights, want_traces) -> LapResults:
    rec_keys = TRACE_KEYS[1:] if want_traces else ("e_y", "e_psi", "delta")
    if theta.shape[0] == 1:
        out = _run_scalar(SingleLap(theta, params, effects, setup), rec_keys)
    else:
        out = _run_batch(ClosedLoop(theta, params, effects, setup), rec_keys)
    return _score(*out, setup.control.dt, failure_cost, weights, want_traces)


_COL = {"e_y": 0, "e_psi": 1, "delta": 2, "s": 3, "v": 4, "x": 5, "y": 6}  # step() sample order


def _end_of_lap(k: int, s_now, s_prev, L: float, dt: float):
    """Lap time when the matched arc length crossed L between samples k−1 and k."""
    frac = np.clip((L - s_prev) / np.maximum(s_now - s_prev, 1e-9), 0.0, 1.0)
    return (k - 1 + frac) * dt


class LapSample(NamedTuple):
    """One controller sample of a lap, as the ECU streams it."""

    k: int
    e_y: float
    e_psi: float
    delta: float
    s: float
    v: float
    x: float
    y: float


class SingleLap:
    """One car's lap, sample by sample — what the ECU steps in real time, and what
    :func:`simulate_laps` runs for a single θ (so both end a lap by the same rules).

    :meth:`step` returns samples k = 0 … N−1 of the lap, plus the failing sample when the lap
    fails, then ``None``; afterwards ``outcome`` is ``"completed"`` or ``"failed"``,
    ``n_samples`` is N and ``lap_time`` is set. A failed lap's ``failed_on`` says why: the
    deviation limit crossed (``"e_y"`` or ``"e_psi"``, as :func:`~dbc.lap_contract.limit_crossed`
    names it) or ``"time"`` (the lap time limit).
    """

    def __init__(self, theta, params: VehicleParams, effects: PlantEffects = SIM_EFFECTS,
                 setup: LapSetup = LapSetup()) -> None:
        self.loop = ClosedLoop(np.atleast_2d(theta), params, effects, setup, scalar=True)
        self.length = self.loop.ref.length
        self.outcome: str | None = None
        self.failed_on: str | None = None
        self.n_samples = 0
        self.lap_time = float("nan")
        self._s_prev = 0.0
        self._fail_e_y, self._fail_e_psi = setup.fail_e_y, setup.fail_e_psi
        self._max_steps = self.loop.max_steps

    @property
    def progress(self) -> float:
        """Share of the lap driven so far, 0 … 1."""
        return min(max(self._s_prev / self.length, 0.0), 1.0)

    def step(self) -> LapSample | None:
        row = self.next_row()
        return None if row is None else _as_sample(LapSample, row)

    def next_row(self) -> tuple | None:
        """:meth:`step`'s sample as a plain tuple in :class:`LapSample` order (no object built)."""
        if self.outcome is not None:
            return None
        loop = self.loop
        k = loop.k
        e_y, e_psi, delta, s, v, x, y = loop.step()
        if s >= self.length:
            self.outcome, self.n_samples = "completed", k
            self.lap_time = float(_end_of_lap(k, s, self._s_prev, self.length, loop.cfg.dt))
            return None
        self._s_prev = s
        crossed = limit_crossed(e_y, e_psi, self._fail_e_y, self._fail_e_psi)
        if crossed is not None or k == self._max_steps:
            self.outcome, self.n_samples, self.lap_time = "failed", k, k * loop.cfg.dt
            self.failed_on = crossed or "time"
        return (k, e_y, e_psi, delta, s, v, x, y)


_as_sample = tuple.__new__  # tuple → LapSample without NamedTuple's Python-level __new__


def _run_scalar(lap: SingleLap, rec_keys):
    """One car on Python floats: the bookkeeping stays out of numpy too (it would dominate)."""
    rows = []
    while (row := lap.next_row()) is not None:
        rows.append(row)
    cols = [_COL[k] + 1 for k in rec_keys]  # LapSample has k first
    arr = np.array(rows, dtype=float).reshape(len(rows), len(LapSample._fields))
    rec = {key: arr[:, c, None] for key, c in zip(rec_keys, cols)}  # [step, 1]
    # the lap's samples, incl. a failing one
    max_e, max_psi = np.max(np.abs(arr[:, 1:3]), axis=0, initial=0.0)
    return (rec, np.array([lap.n_samples]), np.array([lap.outcome == "completed"]),
            np.array([lap.lap_time]), np.array([max_e]), np.array([max_psi]))


def _run_batch(loop: ClosedLoop, rec_keys):
    """Many cars on numpy; cars whose lap has ended are dropped from the arrays."""
    n, L, dt = loop.n, loop.ref.length, loop.cfg.dt
    fail, fail_psi = loop.setup.fail_e_y, loop.setup.fail_e_psi
    # [step, car]: written one row per step while the car runs; zeros elsewhere, which the
    # scoring's running sums pass over (np.empty's garbage could overflow there and warn)
    rec = {k: np.zeros((loop.max_steps + 1, n)) for k in rec_keys}
    n_samples = np.zeros(n, dtype=int)
    lap_time = np.full(n, np.nan)
    max_e, max_psi = np.zeros(n), np.zeros(n)
    completed = np.zeros(n, dtype=bool)
    ids = np.arange(n)  # cars still running, in the loop's order
    cols = slice(None)  # where their samples go: a slice while all run (5× cheaper), else ids
    s_prev = np.zeros(n)  # arc length at the previous sample, aligned with ids
    run_max = np.zeros(n)  # max |e_y| over the samples before this one, aligned with ids
    run_max_psi = np.zeros(n)  # max |e_ψ| likewise
    for k in range(loop.max_steps + 1):
        sample = loop.step()
        for key in rec_keys:
            rec[key][k, cols] = sample[_COL[key]]
        s_now, abs_e_y, abs_e_psi = sample[3], np.abs(sample[0]), np.abs(sample[1])
        done = s_now >= L
        # dbc.lap_contract.limit_crossed, for every car at once
        finished = done | (abs_e_y > fail) | (abs_e_psi > fail_psi)
        new_max = np.maximum(run_max, abs_e_y)
        new_max_psi = np.maximum(run_max_psi, abs_e_psi)
        if k == loop.max_steps:
            finished[:] = True
        if finished.any():
            fin = ids[finished]
            completed[ids[done]] = True
            n_samples[fin] = k  # samples 0 … k−1 belong to the lap
            lap_time[fin] = np.where(
                done[finished], _end_of_lap(k, s_now[finished], s_prev[finished], L, dt), k * dt
            )
            # a completed lap's max is over its samples; a failed one's includes the failing sample
            max_e[fin] = np.where(done[finished], run_max[finished], new_max[finished])
            max_psi[fin] = np.where(done[finished], run_max_psi[finished], new_max_psi[finished])
            keep = ~finished
            if not keep.any():
                break
            ids, s_now = ids[keep], s_now[keep]
            cols = ids
            new_max, new_max_psi = new_max[keep], new_max_psi[keep]
            loop.take(np.flatnonzero(keep))
        s_prev, run_max, run_max_psi = s_now, new_max, new_max_psi
    return rec, n_samples, completed, lap_time, max_e, max_psi


def _score(rec, n_samples, completed, lap_time, max_e, max_psi, dt, failure_cost, weights,
           want_traces) -> LapResults:
    """J and its terms for every car from the record [step, car]. Laps that share their length
    with another are scored all at once (:func:`~tuner.objective.cost_columns`, sums in time
    order); a lap alone in its length — every single car's — as one row
    (:func:`~tuner.objective.cost_rows`, as the bridge scores a lap; numpy sums a row pairwise).
    A lap of < 3 samples has none."""
    n = len(n_samples)
    keys = ("e_y", "e_psi", "delta")
    terms = np.full((4, n), np.nan)
    ends, counts = np.unique(n_samples, return_counts=True)
    if np.any(counts[ends >= 3] > 1):
        m = max(int(ends[-1]), 3)
        terms = np.stack(cost_columns(*(rec[k][:m] for k in keys), np.maximum(n_samples, 3), dt,
                                      weights))
    for m in ends[(counts == 1) & (ends >= 3)]:
        j = int(np.flatnonzero(n_samples == m)[0])
        rows = cost_rows(*(np.ascontiguousarray(rec[k][:m, j])[None] for k in keys), dt, weights)
        terms[:, j] = np.concatenate(rows)
    terms[:, n_samples < 3] = np.nan
    traces = None
    if want_traces:
        traces = []
        for i in range(n):
            m = n_samples[i]
            tr = {k: rec[k][:m, i].copy() for k in rec}
            tr["t"] = np.arange(m) * dt
            traces.append(tr)
    cost = model_cost(terms[0], completed, failure_cost)
    return LapResults(cost, completed, terms[1], terms[2], terms[3], lap_time, max_e, max_psi,
                      n_samples, dt, traces)
