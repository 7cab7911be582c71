"""The A2L (ASAM MCD-2 MC) description of the ECU's calibration parameters, and a reader for it.

``hil_tuner.a2l`` ships beside the DBC. It is *generated* (:func:`render_a2l`) from the θ table
(names, units, limits: the controller's own ranges) and the memory map of :mod:`dbc.xcp`
(addresses, data types, the raw→physical conversion), so a calibration tool (CANape, INCA,
pyxcp scripts) and the bridge read the same facts. A test regenerates it and fails if the shipped
file differs; regenerate with ``python -m dbc.a2l`` after the θ table changes.

:func:`load_a2l` is a small reader for the subset this product needs (ASAP2 1.71 syntax:
``/begin``…``/end`` blocks, quoted strings, comments): every scalar ``CHARACTERISTIC`` (VALUE)
with its ``RECORD_LAYOUT`` data type and its ``COMPU_METHOD`` (IDENTICAL, LINEAR or RAT_FUNC in
its linear form), and the XCP-on-CAN identifiers of ``IF_DATA XCP``. The reader never imports the
θ table: any A2L with these blocks loads.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from dbc import xcp
from dbc.errors import HilTunerError

A2L_FILE = "hil_tuner.a2l"

#: A2L data types → (struct code, size).
DATA_TYPES = {
    "UBYTE": ("B", 1), "SBYTE": ("b", 1), "UWORD": ("H", 2), "SWORD": ("h", 2),
    "ULONG": ("I", 4), "SLONG": ("i", 4), "FLOAT32_IEEE": ("f", 4), "FLOAT64_IEEE": ("d", 8),
}


class A2lError(HilTunerError, ValueError):
    """The file is not an A2L this reader understands; the message says where."""


def a2l_path() -> Path:
    """Path of the shipped A2L (package data)."""
    return Path(str(resources.files("dbc").joinpath(A2L_FILE)))


@dataclass(frozen=True)
class Characteristic:
    """One scalar calibration parameter: physical = a · raw + b."""

    name: str
    description: str
    address: int
    data_type: str
    a: float
    b: float
    lower: float  # physical limits
    upper: float
    unit: str

    @property
    def size(self) -> int:
        return DATA_TYPES[self.data_type][1]

    def to_raw(self, phys: float) -> int | float:
        raw = (float(phys) - self.b) / self.a
        return raw if self.data_type.startswith("FLOAT") else round(raw)

    def to_phys(self, raw: float) -> float:
        return self.a * raw + self.b

    def encode(self, phys: float, byte_order: str = "<") -> bytes:
        return struct.pack(byte_order + DATA_TYPES[self.data_type][0], self.to_raw(phys))

    def decode(self, data: bytes, byte_order: str = "<") -> float:
        return self.to_phys(struct.unpack(byte_order + DATA_TYPES[self.data_type][0], data)[0])


@dataclass(frozen=True)
class A2lDescription:
    """What the bridge needs from an A2L: the characteristics and the XCP-on-CAN identifiers."""

    path: str
    characteristics: dict[str, Characteristic]
    can_id_master: int
    can_id_slave: int
    byte_order: str  # struct prefix: "<" (MSB_LAST, Intel) or ">"

    def __getitem__(self, name: str) -> Characteristic:
        try:
            return self.characteristics[name]
        except KeyError:
            raise A2lError(f"{self.path}: no CHARACTERISTIC {name!r}; has "
                           f"{', '.join(self.characteristics)}") from None

    def require(self, names: Iterable[str]) -> tuple[Characteristic, ...]:
        return tuple(self[n] for n in names)


# -- reading ------------------------------------------------------------------------------------

_TOKEN = re.compile(r'"(?:[^"\\]|\\.|"")*"|/\*.*?\*/|//[^\n]*|\S+', re.DOTALL)


def _tokens(text: str) -> list[str]:
    return [t for t in _TOKEN.findall(text) if not t.startswith(("/*", "//"))]


def _tree(tokens: list[str], path: str) -> list:
    """Nested blocks: a block is [keyword, *items]; items are tokens or blocks."""
    root: list = ["ROOT"]
    stack = [root]
    it = iter(tokens)
    for tok in it:
        if tok == "/begin":
            block = [next(it, "")]
            stack[-1].append(block)
            stack.append(block)
        elif tok == "/end":
            name = next(it, "")
            if len(stack) == 1 or stack[-1][0] != name:
                raise A2lError(f"{path}: '/end {name}' does not close '/begin {stack[-1][0]}'")
            stack.pop()
        else:
            stack[-1].append(tok)
    if len(stack) != 1:
        raise A2lError(f"{path}: '/begin {stack[-1][0]}' is never closed")
    return root


def _blocks(node: list, keyword: str) -> Iterable[list]:
    for item in node[1:]:
        if isinstance(item, list):
            if item[0] == keyword:
                yield item
            yield from _blocks(item, keyword)


def _words(block: list) -> list[str]:
    return [t for t in block[1:] if isinstance(t, str)]


def _unquote(tok: str) -> str:
    return tok[1:-1].replace('\\"', '"').replace('""', '"') if tok.startswith('"') else tok


def _number(tok: str, where: str) -> float:
    try:
        return float(int(tok, 0)) if tok.lower().startswith(("0x", "-0x")) else float(tok)
    except ValueError:
        raise A2lError(f"{where}: {tok!r} is not a number") from None


def _after(words: list[str], key: str, n: int) -> list[str] | None:
    if key in words:
        i = words.index(key)
        return words[i + 1:i + 1 + n]
    return None


def _compu(block: list, path: str) -> tuple[float, float, str]:
    w = _words(block)
    name, kind, unit = w[0], w[2], _unquote(w[4])
    where = f"{path}: COMPU_METHOD {name}"
    if kind == "IDENTICAL":
        return 1.0, 0.0, unit
    if kind == "LINEAR":
        coeffs = _after(w, "COEFFS_LINEAR", 2)
        if not coeffs or len(coeffs) != 2:
            raise A2lError(f"{where}: LINEAR without COEFFS_LINEAR a b")
        return _number(coeffs[0], where), _number(coeffs[1], where), unit
    if kind == "RAT_FUNC":  # int = (a x² + b x + c) / (d x² + e x + f); linear form only
        c = _after(w, "COEFFS", 6)
        if not c or len(c) != 6:
            raise A2lError(f"{where}: RAT_FUNC without COEFFS a b c d e f")
        ca, cb, cc, cd, ce, cf = (_number(x, where) for x in c)
        if ca or cd or ce or not cb:
            raise A2lError(f"{where}: only linear RAT_FUNC (a = d = e = 0) is supported")
        return cf / cb, -cc / cb, unit  # phys = (f·int − c) / b
    raise A2lError(f"{where}: conversion type {kind} is not supported")


def load_a2l(path: str | Path | None = None) -> A2lDescription:
    """Read an A2L file (the shipped one by default)."""
    p = Path(path) if path is not None else a2l_path()
    try:
        text = p.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise A2lError(f"{p}: cannot read ({exc.strerror or exc})") from None
    root = _tree(_tokens(text), str(p))
    if not list(_blocks(root, "MODULE")):
        raise A2lError(f"{p}: no MODULE block (not an A2L file?)")
    layouts = {}
    for b in _blocks(root, "RECORD_LAYOUT"):
        w = _words(b)
        fnc = _after(w, "FNC_VALUES", 2)
        if fnc and fnc[1] in DATA_TYPES:
            layouts[w[0]] = fnc[1]
    compus = {_words(b)[0]: _compu(b, str(p)) for b in _blocks(root, "COMPU_METHOD")}
    chars: dict[str, Characteristic] = {}
    for b in _blocks(root, "CHARACTERISTIC"):
        w = _words(b)
        if len(w) < 9 or w[2] != "VALUE":
            continue  # curves, maps, strings: not used here
        name, where = w[0], f"{p}: CHARACTERISTIC {w[0]}"
        if w[4] not in layouts:
            raise A2lError(f"{where}: unknown RECORD_LAYOUT {w[4]}")
        if w[6] == "NO_COMPU_METHOD":
            a, off, unit = 1.0, 0.0, ""
        elif w[6] in compus:
            a, off, unit = compus[w[6]]
        else:
            raise A2lError(f"{where}: unknown COMPU_METHOD {w[6]}")
        phys_unit = _after(w, "PHYS_UNIT", 1)
        chars[name] = Characteristic(
            name=name, description=_unquote(w[1]), address=int(_number(w[3], where)),
            data_type=layouts[w[4]], a=a, b=off, lower=_number(w[7], where),
            upper=_number(w[8], where), unit=_unquote(phys_unit[0]) if phys_unit else unit,
        )
    master = slave = None
    for b in _blocks(root, "XCP_ON_CAN"):
        w = _words(b)
        m, s = _after(w, "CAN_ID_MASTER", 1), _after(w, "CAN_ID_SLAVE", 1)
        if m and s:
            master, slave = int(_number(m[0], str(p))), int(_number(s[0], str(p)))
    if master is None or slave is None:
        raise A2lError(f"{p}: no IF_DATA XCP … XCP_ON_CAN with CAN_ID_MASTER / CAN_ID_SLAVE")
    order = ">"
    for b in _blocks(root, "MOD_COMMON"):
        bo = _after(_words(b), "BYTE_ORDER", 1)
        if bo:
            order = "<" if bo[0] in ("MSB_LAST", "LITTLE_ENDIAN") else ">"
    return A2lDescription(str(p), chars, master, slave, order)


# -- writing ------------------------------------------------------------------------------------

_ASCII = {"·": "*", "ψ": "psi", "θ": "theta", "δ": "delta", "–": "-", "—": "-"}


def _ascii(text: str) -> str:
    for k, v in _ASCII.items():
        text = text.replace(k, v)
    return text.encode("ascii", "replace").decode()


def render_a2l(theta_table: Sequence) -> str:
    """The A2L text for the θ table (rows with ``name, low, high, unit, meaning``) and the
    memory map of :mod:`dbc.xcp`."""
    from dbc.theta import THETA_NAMES

    names = tuple(t.name for t in theta_table)
    if names != THETA_NAMES:
        raise ValueError(f"θ table names {names} differ from the DBC's {THETA_NAMES}")
    out = [
        "/* hil-tuner: calibration parameters of the lateral controller ECU.",
        "   GENERATED by `python -m dbc.a2l` from the theta table and dbc/xcp.py - do not edit.",
        "   Write the six parameters, then cal_set_id (1..255) to apply them as one set. */",
        "ASAP2_VERSION 1 71",
        '/begin PROJECT hil_tuner "hil-tuner HIL bridge"',
        '  /begin HEADER "lateral trajectory-tracking controller"',
        '    VERSION "1"',
        "  /end HEADER",
        '  /begin MODULE ECU "lateral controller ECU (real car or sim_ecu)"',
        '    /begin MOD_COMMON ""',
        "      BYTE_ORDER MSB_LAST",
        "      ALIGNMENT_BYTE 1",
        "      ALIGNMENT_WORD 1",
        "      ALIGNMENT_LONG 1",
        "    /end MOD_COMMON",
        '    /begin MOD_PAR ""',
        (f'      /begin MEMORY_SEGMENT cal_ram "calibration RAM" DATA RAM INTERN '
        f"0x{xcp.CAL_BASE:08X} {xcp.CAL_SIZE} -1 -1 -1 -1 -1"),
        "      /end MEMORY_SEGMENT",
        "    /end MOD_PAR",
        "    /begin IF_DATA XCP",
        f"      /begin XCP_ON_CAN 0x{xcp.TRANSPORT_LAYER_VERSION << 8:04X}",
        f"        CAN_ID_MASTER 0x{xcp.CAN_ID_MASTER:X}",
        f"        CAN_ID_SLAVE 0x{xcp.CAN_ID_SLAVE:X}",
        "        BAUDRATE 500000",
        "      /end XCP_ON_CAN",
        "    /end IF_DATA",
        "    /begin RECORD_LAYOUT RL_ULONG",
        "      FNC_VALUES 1 ULONG COLUMN_DIR DIRECT",
        "    /end RECORD_LAYOUT",
        "    /begin RECORD_LAYOUT RL_UBYTE",
        "      FNC_VALUES 1 UBYTE COLUMN_DIR DIRECT",
        "    /end RECORD_LAYOUT",
    ]
    for t in theta_table:
        unit = _ascii(t.unit)
        out += [
            f'    /begin COMPU_METHOD CM_{t.name} "raw count to {unit}" LINEAR "%9.6" "{unit}"',
            f"      COEFFS_LINEAR {xcp.RAW_SCALE!r} 0",
            "    /end COMPU_METHOD",
        ]
    for t in theta_table:
        out += [
            f'    /begin CHARACTERISTIC {t.name} "{_ascii(t.meaning)}"',
            (f"      VALUE 0x{xcp.PARAM_ADDRESSES[t.name]:08X} RL_ULONG 0 CM_{t.name} "
            f"{float(t.low)!r} {float(t.high)!r}"),
            '      FORMAT "%9.6"',
            f'      PHYS_UNIT "{_ascii(t.unit)}"',
            "    /end CHARACTERISTIC",
        ]
    out += [
        (f'    /begin CHARACTERISTIC {xcp.SET_ID_NAME} "write 1..255: apply the parameters as '
        'this set id; read: set id in use (0 = built-in safe set)"'),
        f"      VALUE 0x{xcp.SET_ID_ADDRESS:08X} RL_UBYTE 0 NO_COMPU_METHOD 1 255",
        "    /end CHARACTERISTIC",
        '    /begin GROUP theta "the six tuned parameters of the lateral controller"',
        "      ROOT",
        "      /begin REF_CHARACTERISTIC " + " ".join(names) + " " + xcp.SET_ID_NAME,
        "      /end REF_CHARACTERISTIC",
        "    /end GROUP",
        "  /end MODULE",
        "/end PROJECT",
    ]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> None:  # python -m dbc.a2l: regenerate the shipped file
    import argparse

    from dbc.theta import THETA_TABLE

    argparse.ArgumentParser(
        prog="python -m dbc.a2l",
        description=f"Regenerate dbc/{A2L_FILE} from the θ table (run after changing it).",
    ).parse_args(argv)

    path = Path(__file__).with_name(A2L_FILE)
    path.write_text(render_a2l(THETA_TABLE), encoding="ascii")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
