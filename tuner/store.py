"""The SQLite file behind a stage-2 session: schema, versioning, connection and the owner lock.

Why SQLite: one file the operator can copy, readable while the console writes it (WAL), and every
commit durable before the next step acts on it (``synchronous=FULL``) — the session engine's
"write before act" rule is only as good as the commit it relies on.

Layout (schema version 3; columns added since version 1: :data:`ADDED_COLUMNS`):
- ``meta(key, value)``: ``app`` (identifies the file), ``schema_version``, ``created_at``,
  ``created_with`` (hil-tuner version), ``config`` (JSON), ``lf`` (JSON metadata of the LF set).
- ``lf_points``: the fixed low-fidelity data set, one row per stage-1 run.
- ``trials``: every stage-2 trial with its status, θ, J, terms, predictions, timestamps, note,
  MCAP log path and frame statistics.

One process owns a session for writing at a time: :func:`acquire_owner_lock` takes a BSD
``flock`` on the database file. The lock dies with its process, which is how a reopen tells a
crashed owner (lock free → ``running`` trials become ``interrupted``) from a live one (refused).
"""

from __future__ import annotations

import fcntl
import os
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from dbc.errors import HilTunerError

APP_ID = "hil-tuner-session"
SCHEMA_VERSION = 3
#: Columns added since schema 1, with their SQL type: a writable open adds them to an older file.
ADDED_COLUMNS: dict[int, tuple[tuple[str, str, str], ...]] = {
    2: (("trials", "max_abs_e_y", "REAL"), ("trials", "p_complete", "REAL")),
    3: (("trials", "max_abs_e_psi", "REAL"),),
}

STATUSES = ("pending", "running", "completed", "failed", "abandoned", "interrupted", "invalid")
KINDS = ("proposal", "baseline-manual", "baseline-sim", "imported")

_SCHEMA = f"""
CREATE TABLE meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE lf_points (
    idx         INTEGER PRIMARY KEY,
    theta       TEXT NOT NULL,          -- JSON list of floats in [0,1]
    cost        REAL NOT NULL,
    completed   INTEGER NOT NULL,
    acquisition TEXT,
    terms       TEXT NOT NULL           -- JSON object {{name: value}}
);
CREATE TABLE trials (
    number       INTEGER PRIMARY KEY,
    kind         TEXT NOT NULL CHECK (kind IN {KINDS!r}),
    theta        TEXT NOT NULL,         -- JSON list of floats in [0,1]
    status       TEXT NOT NULL CHECK (status IN {STATUSES!r}),
    cost         REAL,                  -- J as measured (also kept for failed/invalid laps if known)
    model_cost   REAL,                  -- what the model sees: J or the failure cost (NULL: not model data)
    e_y_rms      REAL,
    e_psi_rms    REAL,
    ddelta_rms   REAL,
    lap_time     REAL,
    max_abs_e_y  REAL,                  -- the lap's peak |e_y| in m (of a failed lap: at its end)
    max_abs_e_psi REAL,                 -- the lap's peak |e_psi| in rad (likewise)
    pred_mean    REAL,
    pred_std     REAL,
    acq_value    REAL,
    rho          REAL,
    p_complete   REAL,                  -- P(lap completes) predicted by a failure-aware proposal
    model_kind   TEXT,
    seed         INTEGER,
    fit_seconds  REAL,
    acq_seconds  REAL,
    created_at   TEXT NOT NULL,
    started_at   TEXT,
    finished_at  TEXT,
    note         TEXT,
    log_path     TEXT,
    stats        TEXT                   -- JSON object
);
"""


class SessionError(HilTunerError, ValueError):
    """A session file or call the user can fix (wrong file, newer schema, wrong order of calls)."""


def connect(path: Path) -> sqlite3.Connection:
    """Open ``path`` in autocommit mode; transactions are explicit (see :func:`transaction`)."""
    conn = sqlite3.connect(str(path), isolation_level=None, timeout=5.0)
    conn.row_factory = sqlite3.Row
    conn.execute("PRAGMA synchronous=FULL")
    conn.execute("PRAGMA foreign_keys=ON")
    return conn


@contextmanager
def transaction(conn: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
    """``BEGIN IMMEDIATE`` … ``COMMIT``, rolled back on any exception."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        yield conn
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    conn.execute("COMMIT")


def initialise(conn: sqlite3.Connection, meta: dict[str, str]) -> None:
    """Create the schema in an empty database and write the ``meta`` rows, in one transaction."""
    mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
    if str(mode).lower() != "wal":
        raise SessionError(f"cannot use WAL journaling here (got {mode!r})")
    with transaction(conn):
        for statement in _SCHEMA.split(";"):
            if statement.strip():
                conn.execute(statement)
        rows = {"app": APP_ID, "schema_version": str(SCHEMA_VERSION), **meta}
        conn.executemany("INSERT INTO meta(key, value) VALUES (?, ?)", rows.items())


def read_meta(conn: sqlite3.Connection, path: Path) -> dict[str, str]:
    """All ``meta`` rows, after checking that this is a session file of a schema we can read."""
    try:
        rows = conn.execute("SELECT key, value FROM meta").fetchall()
    except sqlite3.DatabaseError as exc:  # not SQLite at all, or SQLite without our tables
        raise SessionError(f"{path} is not a hil-tune session file ({exc})") from None
    meta = {r["key"]: r["value"] for r in rows}
    if meta.get("app") != APP_ID:
        raise SessionError(f"{path} is not a hil-tune session file (no session marker)")
    try:
        version = int(meta.get("schema_version", ""))
    except ValueError:
        raise SessionError(
            f"{path}: unreadable schema version {meta.get('schema_version')!r}"
        ) from None
    if version > SCHEMA_VERSION:
        raise SessionError(
            f"{path} has session schema version {version}, newer than this hil-tuner supports "
            f"({SCHEMA_VERSION}); upgrade hil-tuner to open it"
        )
    if version < 1:
        raise SessionError(f"{path}: invalid schema version {version}")
    return meta


def upgrade(conn: sqlite3.Connection, meta: dict[str, str]) -> None:
    """Bring a file of an older schema to :data:`SCHEMA_VERSION` (columns added, in one
    transaction); older hil-tuners then refuse it as newer, which it is."""
    version = int(meta["schema_version"])
    if version >= SCHEMA_VERSION:
        return
    with transaction(conn):
        for v in range(version + 1, SCHEMA_VERSION + 1):
            for table, column, sql_type in ADDED_COLUMNS.get(v, ()):
                conn.execute(f"ALTER TABLE {table} ADD COLUMN {column} {sql_type}")
        set_meta(conn, "schema_version", str(SCHEMA_VERSION))
    meta["schema_version"] = str(SCHEMA_VERSION)


def set_meta(conn: sqlite3.Connection, key: str, value: str) -> None:
    conn.execute(
        "INSERT INTO meta(key, value) VALUES (?, ?) "
        "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
        (key, value),
    )


def acquire_owner_lock(path: Path, *, create: bool = False) -> int:
    """Take the single-writer lock on the session file; returns the fd to keep open.

    With ``create`` the file must not exist yet and is created empty (SQLite initialises an
    empty file as a new database). Raises :class:`SessionError` when another live process holds
    the session, or when ``create`` finds the file already there.
    """
    flags = os.O_RDWR | (os.O_CREAT | os.O_EXCL if create else 0)
    try:
        fd = os.open(path, flags, 0o644)
    except FileExistsError:
        raise SessionError(
            f"{path} already exists; open it to resume, or choose a new file"
        ) from None
    except OSError as exc:
        raise SessionError(f"cannot open {path}: {exc.strerror}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise SessionError(
            f"{path} is open in another process (a console or demo); close it first, "
            "or use `hil-tune session show` to read it"
        ) from None
    return fd


def release_owner_lock(fd: int) -> None:
    """Release the lock; call after the SQLite connection is closed (closing an fd of the file
    drops POSIX locks the process holds on it)."""
    try:
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
