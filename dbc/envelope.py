"""The safe envelope: per-parameter physical [min, max] that the bridge enforces on every write.

What may be written to a car is an operator-owned decision. The tuner searches only inside the
envelope (:meth:`Envelope.normalised_bounds`), and the bridge checks θ against it in
``EcuClient.write_params`` before a single frame is built, whatever the caller asks, so a bug in
the optimiser (or a hand-typed θ) can never reach the ECU outside the agreed bounds.

The default envelope is the contract's θ table (:data:`dbc.theta.THETA_TABLE`). An
envelope can only be *narrower*: it is given as a mapping ``{name: [min, max]}`` (physical units,
DBC signal names ``k_p, k_i, k_d, k_psi, t_d, t_out``), as JSON text of that mapping, or as the
command-line form ``k_p=0:0.05,t_d=0.01:0.2``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from dbc.errors import HilTunerError
from dbc.theta import THETA_TABLE, to_normalised


class EnvelopeError(HilTunerError, ValueError):
    """θ is outside the safe envelope (the message names parameter, value and bound)."""


class EnvelopeSpecError(HilTunerError, ValueError):
    """An envelope description cannot be used (unknown name, bad numbers, wider than allowed)."""


_NAMES: tuple[str, ...] = tuple(t.name for t in THETA_TABLE)
_TABLE: dict[str, tuple[float, float]] = {t.name: (t.low, t.high) for t in THETA_TABLE}
#: Slack for float rounding of to_physical (e.g. 0.005 + 0.295·1.0); far below DBC resolution.
_EPS = 1e-12


@dataclass(frozen=True)
class Envelope:
    """Physical bounds per parameter, in ``THETA_TABLE`` order (a bound is inclusive)."""

    bounds: tuple[tuple[float, float], ...] = tuple(_TABLE[n] for n in _NAMES)

    @property
    def names(self) -> tuple[str, ...]:
        return _NAMES

    def bound(self, name: str) -> tuple[float, float]:
        """[min, max] of one parameter."""
        return self.bounds[_NAMES.index(name)]

    def as_dict(self) -> dict[str, list[float]]:
        """``{name: [min, max]}`` (JSON form, accepted back by :meth:`from_mapping`)."""
        return {n: [lo, hi] for n, (lo, hi) in zip(_NAMES, self.bounds)}

    def normalised_bounds(self) -> np.ndarray:
        """[2, 6]: lower and upper bound per θ in the tuner's normalised coordinates (the box
        the optimiser searches, so that no proposal lies outside what may be written)."""
        b = np.array(self.bounds, dtype=float).T
        return np.clip(to_normalised(b), 0.0, 1.0)

    def check(self, theta_physical: Sequence[float]) -> None:
        """Raise :class:`EnvelopeError` for the first parameter outside its bound."""
        values = list(theta_physical)
        if len(values) != len(_NAMES):
            raise EnvelopeError(f"θ needs {len(_NAMES)} values ({', '.join(_NAMES)}), got {len(values)}")
        for name, value, (lo, hi) in zip(_NAMES, values, self.bounds):
            v = float(value)
            if not math.isfinite(v):
                raise EnvelopeError(f"{name} = {value!r} is not a finite number")
            if v < lo - _EPS or v > hi + _EPS:
                side = "below the minimum" if v < lo else "above the maximum"
                bound = lo if v < lo else hi
                raise EnvelopeError(
                    f"{name} = {v:g} is {side} {bound:g} of the safe envelope [{lo:g}, {hi:g}]; "
                    "nothing was sent"
                )

    # -- construction ---------------------------------------------------------------------

    @classmethod
    def from_mapping(cls, spec: Mapping[str, object]) -> Envelope:
        """Narrow the default envelope by ``{name: [min, max]}``; names not given keep theirs."""
        if not isinstance(spec, Mapping):
            raise EnvelopeSpecError("an envelope is a mapping {parameter: [min, max]}")
        unknown = sorted(set(spec) - set(_NAMES))
        if unknown:
            raise EnvelopeSpecError(
                f"unknown parameter(s) {', '.join(map(str, unknown))}; known: {', '.join(_NAMES)}"
            )
        bounds = dict(_TABLE)
        for name, pair in spec.items():
            bounds[name] = _checked_pair(name, pair)
        return cls(tuple(bounds[n] for n in _NAMES))

    @classmethod
    def parse(cls, text: str) -> Envelope:
        """From JSON (``{"k_p": [0, 0.05]}``) or the CLI form ``k_p=0:0.05,t_d=0.01:0.2``."""
        text = text.strip()
        if text.startswith("{"):
            try:
                spec = json.loads(text)
            except json.JSONDecodeError as exc:
                raise EnvelopeSpecError(f"envelope is not valid JSON: {exc.msg}") from None
            return cls.from_mapping(spec)
        spec: dict[str, object] = {}
        for item in filter(None, (p.strip() for p in text.split(","))):
            name, sep, rng = item.partition("=")
            lo, colon, hi = rng.partition(":")
            if not sep or not colon:
                raise EnvelopeSpecError(
                    f"envelope item {item!r} must look like name=min:max (e.g. k_p=0:0.05)"
                )
            spec[name.strip()] = [lo, hi]
        if not spec:
            raise EnvelopeSpecError("envelope is empty; give name=min:max items or JSON")
        return cls.from_mapping(spec)


def _checked_pair(name: str, pair: object) -> tuple[float, float]:
    if isinstance(pair, (str, bytes)) or not isinstance(pair, Sequence) or len(pair) != 2:
        raise EnvelopeSpecError(f"{name}: bound must be [min, max], got {pair!r}")
    try:
        lo, hi = (float(v) for v in pair)
    except (TypeError, ValueError):
        raise EnvelopeSpecError(f"{name}: bound must be two numbers, got {pair!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise EnvelopeSpecError(f"{name}: bound [{lo:g}, {hi:g}] needs finite min <= max")
    t_lo, t_hi = _TABLE[name]
    if lo < t_lo or hi > t_hi:
        raise EnvelopeSpecError(
            f"{name}: [{lo:g}, {hi:g}] is wider than the controller's range [{t_lo:g}, {t_hi:g}]; "
            "an envelope can only narrow it"
        )
    return lo, hi
