"""docs/protocol.md agrees with the DBC and with the code it quotes.

The page is what an ECU engineer implements from, so its tables are machine-checked here against
cantools' view of ``dbc/hil_tuner.dbc`` in both directions: a DBC message, signal or value missing
from the page fails, a row on the page that the DBC does not have fails, any differing field fails.
Tables are recognised by their header row:

- ``| message | id (hex) | DLC | cycle (ms) | sender | receiver | E2E data id | …``: the messages;
- ``| <MESSAGE> | start bit | length | byte order | signed | scale | offset | min | max | unit``
  (then free columns): the signals of one message;
- ``| <MESSAGE>.<signal> | name | …``: the value table (enum choices) of one signal;
- ``| E2E parameter | value |``: counter, CRC algorithm and its parameters;
- ``| θ parameter | frame | min | max | unit | …``: the θ table the ECU accepts;
- ``| constant | value | unit | defined in |``: timing and contract constants, each read from the
  Python name in its last column (``module.Name``, or ``module.func(param)`` for a default);
- ``| example frame | id | data | signals |`` and ``| set CRC example | value |``: worked examples.

Other tables (e.g. the state/command matrix) are prose and not checked.
"""

from __future__ import annotations

import importlib
import inspect
import math
import random
import re
import zlib
from dataclasses import dataclass
from pathlib import Path

import pytest
from cantools.autosar.end_to_end import compute_profile2_crc

from dbc import e2e, set_crc
from dbc.database import COUNTER_MODULO, COUNTER_SIGNAL, CRC_SIGNAL, data_id, load_database
from dbc.param_set import PARAM_FRAMES
from dbc.theta import THETA_NAMES

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"

MESSAGE_COLUMNS = ["message", "id (hex)", "DLC", "cycle (ms)", "sender", "receiver", "E2E data id"]
SIGNAL_COLUMNS = [
    "start bit",
    "length",
    "byte order",
    "signed",
    "scale",
    "offset",
    "min",
    "max",
    "unit",
]
BYTE_ORDERS = {"Intel": "little_endian", "Motorola": "big_endian"}
YES_NO = {"yes": True, "no": False}
NO_UNIT = {"", "–", "-"}


@dataclass(frozen=True)
class Table:
    header: list[str]
    rows: list[list[str]]
    line: int  # 1-based line of the header in the doc

    def where(self, row: list[str] | None = None) -> str:
        if row is None:
            return f"docs/protocol.md:{self.line} table {self.header[0]!r}"
        return f"docs/protocol.md:{self.line + 2 + self.rows.index(row)} ({self.header[0]})"


def _cells(line: str) -> list[str]:
    inner = line.strip()
    inner = inner[1:-1] if inner.endswith("|") else inner[1:]
    cells = re.split(r"(?<!\\)\|", inner)
    return [c.replace("\\|", "|").strip().strip("`").strip() for c in cells]


def parse_tables(text: str) -> list[Table]:
    """Every markdown table outside fenced code blocks."""
    tables: list[Table] = []
    lines = text.splitlines()
    in_fence = False
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.lstrip().startswith("```"):
            in_fence = not in_fence
            i += 1
            continue
        is_table = (
            not in_fence
            and line.startswith("|")
            and i + 1 < len(lines)
            and re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", lines[i + 1].strip())
        )
        if not is_table:
            i += 1
            continue
        header, start = _cells(line), i + 1
        i += 2
        rows = []
        while i < len(lines) and lines[i].startswith("|"):
            rows.append(_cells(lines[i]))
            i += 1
        tables.append(Table(header, rows, start))
    return tables


@pytest.fixture(scope="module")
def tables() -> list[Table]:
    return parse_tables(DOC.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def db():
    return load_database()


def _one(tables: list[Table], first: str) -> Table:
    found = [t for t in tables if t.header and t.header[0] == first]
    assert len(found) == 1, (
        f"docs/protocol.md needs exactly one table headed {first!r}, has {len(found)}"
    )
    return found[0]


def _signal_tables(tables: list[Table]) -> list[Table]:
    return [t for t in tables if t.header[1 : 1 + len(SIGNAL_COLUMNS)] == SIGNAL_COLUMNS]


def _value_tables(tables: list[Table]) -> list[Table]:
    return [
        t for t in tables if len(t.header) >= 2 and "." in t.header[0] and t.header[1] == "name"
    ]


def _num(cell: str) -> float:
    return float(cell.replace("−", "-").replace(" ", ""))


def _int(cell: str) -> int:
    cell = cell.strip()
    return int(cell, 16) if cell.lower().startswith("0x") else int(cell)


def _same(a: float | None, b: float | None) -> bool:
    if a is None or b is None:
        return a is b
    return math.isclose(float(a), float(b), rel_tol=1e-12, abs_tol=1e-15)


def _unit(cell: str) -> str | None:
    return None if cell in NO_UNIT else cell


def _report(problems: list[str]) -> None:
    if problems:
        pytest.fail(
            "docs/protocol.md disagrees with the DBC / code:\n  " + "\n  ".join(problems),
            pytrace=False,
        )


# -- messages -----------------------------------------------------------------------------


def test_message_table_matches_dbc(tables, db):
    table = _one(tables, "message")
    assert table.header[: len(MESSAGE_COLUMNS)] == MESSAGE_COLUMNS, table.where()
    problems = []
    seen: set[str] = set()
    for row in table.rows:
        name = row[0]
        if name in seen:
            problems.append(f"{table.where(row)}: {name} listed twice")
            continue
        seen.add(name)
        try:
            msg = db.get_message_by_name(name)
        except KeyError:
            problems.append(f"{table.where(row)}: message {name} is not in the DBC")
            continue
        id_cell, dlc, cycle, sender, receiver, did = row[1:7]
        if not re.fullmatch(r"0x[0-9A-F]{3}", id_cell) or int(id_cell, 16) != msg.frame_id:
            problems.append(f"{name}: id {id_cell!r}, DBC 0x{msg.frame_id:03X}")
        if _int(dlc) != msg.length:
            problems.append(f"{name}: DLC {dlc}, DBC {msg.length}")
        doc_cycle = None if cycle == "event" else _int(cycle)
        if doc_cycle != (msg.cycle_time or None):
            problems.append(f"{name}: cycle {cycle!r}, DBC {msg.cycle_time}")
        if sorted(s.strip() for s in sender.split(",")) != sorted(msg.senders):
            problems.append(f"{name}: sender {sender!r}, DBC {msg.senders}")
        if sorted(s.strip() for s in receiver.split(",")) != sorted(msg.receivers):
            problems.append(f"{name}: receiver {receiver!r}, DBC {sorted(msg.receivers)}")
        if _int(did) != data_id(msg):
            problems.append(f"{name}: E2E data id {did}, DBC {data_id(msg)}")
    for msg in db.messages:
        if msg.name not in seen:
            problems.append(
                f"DBC message {msg.name} (0x{msg.frame_id:03X}) missing from {table.where()}"
            )
    _report(problems)


# -- signals -------------------------------------------------------------------------------


def test_signal_tables_match_dbc(tables, db):
    problems = []
    documented: dict[str, Table] = {}
    for table in _signal_tables(tables):
        name = table.header[0]
        if name in documented:
            problems.append(f"{table.where()}: second signal table for {name}")
            continue
        documented[name] = table
        try:
            msg = db.get_message_by_name(name)
        except KeyError:
            problems.append(f"{table.where()}: signal table for {name}, not a DBC message")
            continue
        rows = {}
        for row in table.rows:
            if row[0] in rows:
                problems.append(f"{table.where(row)}: {name}.{row[0]} listed twice")
            rows[row[0]] = row
        dbc_signals = {s.name: s for s in msg.signals}
        for sig_name in sorted(set(dbc_signals) - set(rows)):
            problems.append(f"DBC signal {name}.{sig_name} missing from {table.where()}")
        for sig_name, row in rows.items():
            sig = dbc_signals.get(sig_name)
            if sig is None:
                problems.append(f"{table.where(row)}: {name}.{sig_name} is not in the DBC")
                continue
            start, length, order, signed, scale, offset, lo, hi, unit = row[1:10]
            checks = [
                ("start bit", _int(start) == sig.start, sig.start),
                ("length", _int(length) == sig.length, sig.length),
                ("byte order", BYTE_ORDERS.get(order) == sig.byte_order, sig.byte_order),
                ("signed", YES_NO.get(signed) == sig.is_signed, sig.is_signed),
                ("scale", _same(_num(scale), sig.scale), sig.scale),
                ("offset", _same(_num(offset), sig.offset), sig.offset),
                ("min", _same(_num(lo), sig.minimum), sig.minimum),
                ("max", _same(_num(hi), sig.maximum), sig.maximum),
                ("unit", _unit(unit) == (sig.unit or None), sig.unit),
            ]
            cells = dict(zip(SIGNAL_COLUMNS, row[1:10]))
            for column, ok, expected in checks:
                if not ok:
                    problems.append(
                        f"{table.where(row)}: {name}.{sig_name} {column} {cells[column]!r}, "
                        f"DBC {expected!r}"
                    )
    for msg in db.messages:
        if msg.name not in documented:
            problems.append(
                f"DBC message {msg.name} has no signal table "
                f"(header '| {msg.name} | start bit | …')"
            )
    _report(problems)


def test_value_tables_match_dbc(tables, db):
    problems = []
    documented: set[tuple[str, str]] = set()
    for table in _value_tables(tables):
        msg_name, _, sig_name = table.header[0].partition(".")
        key = (msg_name, sig_name)
        if key in documented:
            problems.append(f"{table.where()}: second value table for {table.header[0]}")
            continue
        documented.add(key)
        try:
            sig = db.get_message_by_name(msg_name).get_signal_by_name(sig_name)
        except KeyError:
            problems.append(f"{table.where()}: {table.header[0]} is not a DBC signal")
            continue
        dbc_choices = {int(v): str(n) for v, n in (sig.choices or {}).items()}
        if not dbc_choices:
            problems.append(f"{table.where()}: {table.header[0]} has no value table in the DBC")
            continue
        doc_choices: dict[int, str] = {}
        for row in table.rows:
            value = _int(row[0])
            if value in doc_choices:
                problems.append(f"{table.where(row)}: value {value} listed twice")
            doc_choices[value] = row[1]
        for value in sorted(set(dbc_choices) | set(doc_choices)):
            doc, dbc_name = doc_choices.get(value), dbc_choices.get(value)
            if doc != dbc_name:
                problems.append(
                    f"{table.where()}: value {value} is {doc!r} on the page, "
                    f"{dbc_name!r} in the DBC"
                )
    for msg in db.messages:
        for sig in msg.signals:
            if sig.choices and (msg.name, sig.name) not in documented:
                problems.append(
                    f"DBC value table of {msg.name}.{sig.name} missing "
                    f"(header '| {msg.name}.{sig.name} | name | …')"
                )
    _report(problems)


# -- E2E ------------------------------------------------------------------------------------


def _crc_from_doc(params: dict[str, str]):
    """A CRC function built only from the parameters the page states (MSB-first, unreflected)."""
    width = _int(params["CRC width"])
    poly, init, xor_out = (
        _int(params[k]) for k in ("CRC polynomial", "CRC initial value", "CRC final XOR")
    )
    assert params["CRC reflected"] == "no", "only unreflected CRCs are modelled here"
    top, mask = 1 << (width - 1), (1 << width) - 1

    def crc(data: bytes) -> int:
        reg = init
        for byte in data:
            reg ^= byte << (width - 8)
            for _ in range(8):
                reg = ((reg << 1) ^ poly) & mask if reg & top else (reg << 1) & mask
        return reg ^ xor_out

    return crc


E2E_KEYS = {
    "CRC signal",
    "CRC position",
    "counter signal",
    "counter position",
    "counter modulo",
    "CRC algorithm",
    "CRC width",
    "CRC polynomial",
    "CRC initial value",
    "CRC final XOR",
    "CRC reflected",
    "CRC check value",
}


def test_e2e_parameters_match_code_and_dbc(tables, db):
    table = _one(tables, "E2E parameter")
    params = {row[0]: row[1] for row in table.rows}
    assert set(params) == E2E_KEYS, (
        f"{table.where()}: unexpected {sorted(set(params) - E2E_KEYS)}, "
        f"missing {sorted(E2E_KEYS - set(params))}"
    )
    problems = []
    if params["CRC signal"] != CRC_SIGNAL:
        problems.append(f"CRC signal {params['CRC signal']!r}, code {CRC_SIGNAL!r}")
    if params["counter signal"] != COUNTER_SIGNAL:
        problems.append(f"counter signal {params['counter signal']!r}, code {COUNTER_SIGNAL!r}")
    if _int(params["counter modulo"]) != COUNTER_MODULO:
        problems.append(f"counter modulo {params['counter modulo']}, code {COUNTER_MODULO}")
    crc_byte = int(re.fullmatch(r"byte (\d+)", params["CRC position"]).group(1))
    lo, hi = (int(x) for x in re.match(r"bits (\d+)\.\.(\d+)", params["counter position"]).groups())
    width = _int(params["CRC width"])
    for msg in db.messages:
        crc_sig = msg.get_signal_by_name(CRC_SIGNAL)
        counter = msg.get_signal_by_name(COUNTER_SIGNAL)
        if (crc_sig.start, crc_sig.length) != (8 * crc_byte, width):
            problems.append(f"{msg.name}: {CRC_SIGNAL} at {crc_sig.start}|{crc_sig.length}")
        if (counter.start, counter.length) != (lo, hi - lo + 1):
            problems.append(f"{msg.name}: {COUNTER_SIGNAL} at {counter.start}|{counter.length}")
        if 2**counter.length != COUNTER_MODULO:
            problems.append(
                f"{msg.name}: a {counter.length}-bit counter cannot count modulo {COUNTER_MODULO}"
            )
    crc = _crc_from_doc(params)
    if crc(b"123456789") != _int(params["CRC check value"]):
        problems.append(f"CRC check value {params['CRC check value']} != {crc(b'123456789'):#04x}")
    # The documented algorithm (bytes 1..DLC-1, then the data id) is the one the codec and
    # cantools' profile-2 helper compute, for every message.
    rng = random.Random(9)
    for msg in db.messages:
        for _ in range(50):
            payload = bytes(rng.randrange(256) for _ in range(msg.length))
            doc_crc = crc(payload[1:] + bytes([data_id(msg)]))
            if (
                not doc_crc
                == e2e.crc(payload, data_id(msg))
                == compute_profile2_crc(payload, data_id(msg))
            ):
                problems.append(
                    f"{msg.name}: the documented CRC of {payload.hex()} is {doc_crc:#04x}, "
                    f"dbc.e2e gives {e2e.crc(payload, data_id(msg)):#04x}"
                )
                break
    _report(problems)


# -- θ table and constants ------------------------------------------------------------------------


def test_theta_table_matches_controller_and_frames(tables):
    from dbc.theta import THETA_TABLE

    table = _one(tables, "θ parameter")
    frame_of = {p: frame for frame, params in PARAM_FRAMES for p in params}
    problems = []
    names = [row[0] for row in table.rows]
    if names != list(THETA_NAMES):
        problems.append(f"{table.where()}: parameters {names}, code order {list(THETA_NAMES)}")
    spec = {t.name: t for t in THETA_TABLE}
    for row in table.rows:
        name, frame, lo, hi, unit = row[:5]
        t = spec.get(name)
        if t is None:
            problems.append(f"{table.where(row)}: {name} is not in THETA_TABLE")
            continue
        if frame != frame_of.get(name):
            problems.append(
                f"{table.where(row)}: {name} in {frame}, code sends it in {frame_of.get(name)}"
            )
        if not (_same(_num(lo), t.low) and _same(_num(hi), t.high)):
            problems.append(
                f"{table.where(row)}: {name} [{lo}, {hi}], THETA_TABLE [{t.low}, {t.high}]"
            )
        if unit != t.unit:
            problems.append(f"{table.where(row)}: {name} unit {unit!r}, THETA_TABLE {t.unit!r}")
    _report(problems)


def _import_attr(dotted: str) -> object:
    parts = dotted.split(".")
    for i in range(len(parts) - 1, 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(dotted)


def _resolve(source: str) -> float:
    """``module.NAME`` → its value; ``module.callable(param)`` → that parameter's default."""
    m = re.fullmatch(r"([\w.]+)\((\w+)\)", source)
    if m:
        return inspect.signature(_import_attr(m[1])).parameters[m[2]].default
    return _import_attr(source)


UNIT_FACTORS = {"ms": 1000.0, "s": 1.0, "m": 1.0, "rad": 1.0, "–": 1.0}


def test_constants_match_code(tables):
    table = _one(tables, "constant")
    assert table.header[:4] == ["constant", "value", "unit", "defined in"], table.where()
    problems = []
    for row in table.rows:
        what, value, unit, source = row[:4]
        if unit not in UNIT_FACTORS:
            problems.append(f"{table.where(row)}: unit {unit!r} not one of {sorted(UNIT_FACTORS)}")
            continue
        try:
            actual = _resolve(source)
        except (ImportError, AttributeError, KeyError) as exc:
            problems.append(
                f"{table.where(row)}: {what}: {source} does not resolve ({exc!r}); "
                "update the page where the constant now lives"
            )
            continue
        expected = float(actual) * UNIT_FACTORS[unit]
        if not _same(_num(value), expected):
            problems.append(f"{table.where(row)}: {what} = {value} {unit}, {source} = {actual!r}")
    _report(problems)


# -- worked examples -----------------------------------------------------------------------------


def _signal_values(cell: str) -> dict[str, float]:
    out = {}
    for item in filter(None, (p.strip() for p in cell.split(";"))):
        key, _, value = item.partition("=")
        out[key.strip()] = (
            float(_int(value))
            if re.fullmatch(r"-?(0x[0-9A-Fa-f]+|\d+)", value.strip())
            else _num(value)
        )
    return out


def test_example_frames_decode_as_documented(tables, db):
    table = _one(tables, "example frame")
    crc = _crc_from_doc({row[0]: row[1] for row in _one(tables, "E2E parameter").rows})
    problems = []
    for row in table.rows:
        name, id_cell, data_cell, signals_cell = row[:4]
        where = table.where(row)
        try:
            msg = db.get_message_by_name(name)
        except KeyError:
            problems.append(f"{where}: {name} is not in the DBC")
            continue
        data = bytes.fromhex(data_cell)
        if _int(id_cell) != msg.frame_id or len(data) != msg.length:
            problems.append(
                f"{where}: id {id_cell} / {len(data)} bytes, "
                f"DBC 0x{msg.frame_id:03X} / {msg.length}"
            )
            continue
        listed = _signal_values(signals_cell)
        names = {s.name for s in msg.signals}
        if set(listed) != names:
            problems.append(f"{where}: lists {sorted(listed)}, {name} has {sorted(names)}")
            continue
        try:
            decoded = msg.decode(data, decode_choices=False, scaling=True)
            encoded = msg.encode(listed, scaling=True, padding=False, strict=True)
        except Exception as exc:  # noqa: BLE001 - any cantools error is a disagreement here
            problems.append(f"{where}: the DBC cannot decode / encode this example: {exc!r}")
            continue
        for key, value in listed.items():
            if not _same(value, decoded[key]):
                problems.append(
                    f"{where}: {key} = {value:g} listed, frame decodes to {decoded[key]!r}"
                )
        if crc(data[1:] + bytes([data_id(msg)])) != data[0] or not e2e.crc_ok(data, data_id(msg)):
            problems.append(f"{where}: byte 0 is not the E2E CRC of the frame")
        if encoded != data:
            problems.append(
                f"{where}: encoding the listed values does not give {data_cell} (unused bits?)"
            )
    _report(problems)


def test_set_crc_example(tables):
    rows = {row[0]: row[1] for row in _one(tables, "set CRC example").rows}
    set_id = _int(rows["set_id"])
    theta = [_num(v) for v in rows["theta"].split(",")]
    data = bytes.fromhex(rows["bytes"])
    built = bytes([set_id]) + b"".join(round(v / 1e-6).to_bytes(3, "little") for v in theta)
    assert built == data, (
        f"the page's 19 bytes {data.hex(' ')} != {built.hex(' ')} (set_id, 3-byte LE raw)"
    )
    assert zlib.crc32(data) == _int(rows["set_crc"]), "set_crc is not zlib.crc32 of the bytes"
    assert set_crc(set_id, theta) == _int(rows["set_crc"]), "dbc.set_crc disagrees with the page"


def test_parser_sees_every_table_kind(tables):
    """Guard against a formatting change that silently hides tables from the checks above."""
    assert len(_signal_tables(tables)) == len(load_database().messages)
    assert _value_tables(tables)
