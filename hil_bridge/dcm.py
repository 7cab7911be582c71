"""Calibration export as a DCM file (DAMOS "Konservierung" 2.0, the parameter text format CANape,
INCA and most calibration tools import), and a parser for the part this product writes.

Each θ parameter is one ``FESTWERT`` (scalar) block under its A2L name, with the A2L's long name
and unit and the *physical* value as the ECU applied it (quantised to the ECU's resolution, the
same on the DBC and the XCP path)::

    KONSERVIERUNG_FORMAT 2.0

    FESTWERT k_p
       LANGNAME "proportional gain on e_y"
       EINHEIT_W "rad/m"
       WERT 0.04
    END

Values are written with Python's shortest round-trip repr, so :func:`read_dcm` gives back the
exact floats. Comment lines start with ``*`` (DCM) or ``!``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from dbc.a2l import A2lDescription, load_a2l
from dbc.errors import HilTunerError
from dbc.theta import THETA_NAMES


class DcmError(HilTunerError, ValueError):
    """Not a DCM file this parser reads; the message says where."""


@dataclass(frozen=True)
class DcmValue:
    name: str
    value: float
    unit: str = ""
    description: str = ""


def _quote(text: str) -> str:
    return '"' + text.replace('"', "'") + '"'


def dcm_text(theta_physical: Sequence[float], *, a2l: A2lDescription | None = None,
             comments: Iterable[str] = ()) -> str:
    """The DCM text of one θ (physical values in θ order) with the A2L's names and units."""
    a2l = a2l or load_a2l()
    if len(theta_physical) != len(THETA_NAMES):
        raise ValueError(f"θ needs {len(THETA_NAMES)} values, got {len(theta_physical)}")
    lines = ["* DAMOS DCM parameter file written by hil-tuner"]
    lines += [f"* {c}" for c in comments]
    lines += ["", "KONSERVIERUNG_FORMAT 2.0", ""]
    for name, value in zip(THETA_NAMES, theta_physical):
        c = a2l[name]
        lines += [
            f"FESTWERT {c.name}",
            f"   LANGNAME {_quote(c.description)}",
            f"   EINHEIT_W {_quote(c.unit)}",
            f"   WERT {float(value)!r}",
            "END",
            "",
        ]
    return "\n".join(lines)


def write_dcm(path: str | Path, theta_physical: Sequence[float], **kwargs) -> Path:
    p = Path(path)
    p.write_text(dcm_text(theta_physical, **kwargs), encoding="latin-1", errors="replace")
    return p


_STRING = re.compile(r'"((?:[^"]|"")*)"')


def read_dcm(path: str | Path) -> dict[str, DcmValue]:
    """Every ``FESTWERT`` of a DCM file (name → value); other blocks are skipped."""
    p = Path(path)
    try:
        text = p.read_text(encoding="latin-1")
    except OSError as exc:
        raise DcmError(f"{p}: cannot read ({exc.strerror or exc})") from None
    values: dict[str, DcmValue] = {}
    block: list[str] | None = None
    current: dict[str, str] = {}
    seen_format = False
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith(("*", "!")):
            continue
        words = line.split(None, 1)
        key, rest = words[0], (words[1] if len(words) > 1 else "")
        if key == "KONSERVIERUNG_FORMAT":
            seen_format = True
        elif block is None:
            if key in ("FUNKTIONEN", "VARIANTENKODIERUNG", "MODULKOPF"):
                block = [key]
            elif key == "FESTWERT":
                block, current = [key, rest.strip()], {}
            elif key.isupper():
                block = [key]  # KENNLINIE, KENNFELD, …: skipped
            else:
                raise DcmError(f"{p}:{lineno}: unexpected {line!r}")
        elif key == "END":
            if block[0] == "FESTWERT":
                name = block[1]
                if "WERT" not in current:
                    raise DcmError(f"{p}:{lineno}: FESTWERT {name} has no WERT")
                try:
                    value = float(current["WERT"])
                except ValueError:
                    raise DcmError(f"{p}:{lineno}: FESTWERT {name}: WERT {current['WERT']!r} "
                                   "is not a number") from None
                values[name] = DcmValue(name, value, _unquote(current.get("EINHEIT_W", "")),
                                        _unquote(current.get("LANGNAME", "")))
            block = None
        elif block[0] == "FESTWERT":
            current[key] = rest.strip()
    if not seen_format:
        raise DcmError(f"{p}: no KONSERVIERUNG_FORMAT line (not a DCM file?)")
    if block is not None:
        raise DcmError(f"{p}: block {block[0]} is not closed by END")
    return values


def _unquote(text: str) -> str:
    m = _STRING.fullmatch(text.strip())
    return m.group(1).replace('""', '"') if m else text.strip()


def theta_from_dcm(values: Mapping[str, DcmValue]) -> tuple[float, ...]:
    """The physical θ (θ order) of a parsed DCM; DcmError if a parameter is missing."""
    missing = [n for n in THETA_NAMES if n not in values]
    if missing:
        raise DcmError(f"DCM lacks {', '.join(missing)}")
    return tuple(values[n].value for n in THETA_NAMES)
