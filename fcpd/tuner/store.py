"""The trial store: every finished window, kept across prints.

:class:`TrialStore` is the interface; :class:`SqliteTrialStore` (here, the default) and
``PostgresTrialStore`` (``fcpd.tuner.store_pg``, for a print farm) implement it with the
same schema, and :func:`open_trial_store` picks one from a path or a URL.

One row per window ("trial"): which print and printer, the context that decides whether an
earlier trial is relevant to a new print (material, nozzle, temperature, geometry), the
reference force, the gains, the raw and normalised cost, the status, the window's
statistics, the fcpd version and the times.

Durability: WAL mode and ``synchronous = FULL``, one transaction per window, so a crash
(even kill -9 or a power cut) loses at most the window in progress, and a reader never sees
half a write. Every method does blocking file I/O: call it off the event loop
(``asyncio.to_thread``).

The schema carries its version in ``PRAGMA user_version``; :data:`MIGRATIONS` brings an
older store up to date when it is opened.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import sqlite3
import threading
import time
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from fcpd.statedir import state_dir

TrialStatus = Literal["ok", "aborted", "partial"]
STATUSES = ("ok", "aborted", "partial")
# What add_many does with a trial whose (printer, print, window) is already stored:
# "error" refuses the whole batch (imports, a daemon's own writes); "skip" keeps the stored
# one, which makes a replay after a lost connection idempotent.
OnDuplicate = Literal["error", "skip"]

SCHEMA_VERSION = 2
MIGRATIONS: dict[int, str] = {
    1: """
    CREATE TABLE trials (
        id             INTEGER PRIMARY KEY AUTOINCREMENT,
        print_id       TEXT    NOT NULL,
        printer_id     TEXT    NOT NULL,
        window_index   INTEGER NOT NULL,
        material       TEXT    NOT NULL,
        nozzle_mm      REAL    NOT NULL,
        temperature_c  REAL    NOT NULL,
        geometry       TEXT    NOT NULL,
        reference_n    REAL    NOT NULL CHECK (reference_n > 0),
        kp REAL NOT NULL, ki REAL NOT NULL, kd REAL NOT NULL, kdd REAL NOT NULL,
        rmse_n         REAL,
        cost_norm      REAL,
        status         TEXT    NOT NULL CHECK (status IN ('ok', 'aborted', 'partial')),
        abort_reason   TEXT    NOT NULL DEFAULT '',
        stats_json     TEXT    NOT NULL DEFAULT '{}',
        fcpd_version   TEXT    NOT NULL,
        started_at     TEXT    NOT NULL,
        recorded_at    TEXT    NOT NULL,
        UNIQUE (print_id, window_index)
    );
    CREATE INDEX trials_context ON trials (material, nozzle_mm, geometry, reference_n);
    """,
    # Version 2: the key includes the printer, so two printers of a farm whose print ids
    # happen to agree (run folders named by the second and the label) do not collide.
    # SQLite cannot change a table constraint in place: rebuild the table, keeping ids and
    # the id counter (the copy alone set it to the highest id left, so ids of deleted
    # rows, as the outbox deletes, were given again; until 2026-12-20).
    2: """
    CREATE TABLE trials_v2 (
        id             INTEGER PRIMARY KEY AUTOINCREMENT,
        print_id       TEXT    NOT NULL,
        printer_id     TEXT    NOT NULL,
        window_index   INTEGER NOT NULL,
        material       TEXT    NOT NULL,
        nozzle_mm      REAL    NOT NULL,
        temperature_c  REAL    NOT NULL,
        geometry       TEXT    NOT NULL,
        reference_n    REAL    NOT NULL CHECK (reference_n > 0),
        kp REAL NOT NULL, ki REAL NOT NULL, kd REAL NOT NULL, kdd REAL NOT NULL,
        rmse_n         REAL,
        cost_norm      REAL,
        status         TEXT    NOT NULL CHECK (status IN ('ok', 'aborted', 'partial')),
        abort_reason   TEXT    NOT NULL DEFAULT '',
        stats_json     TEXT    NOT NULL DEFAULT '{}',
        fcpd_version   TEXT    NOT NULL,
        started_at     TEXT    NOT NULL,
        recorded_at    TEXT    NOT NULL,
        UNIQUE (printer_id, print_id, window_index)
    );
    INSERT INTO trials_v2 SELECT * FROM trials;
    DELETE FROM sqlite_sequence WHERE name = 'trials_v2';
    INSERT INTO sqlite_sequence (name, seq)
        SELECT 'trials_v2', seq FROM sqlite_sequence WHERE name = 'trials';
    DROP TABLE trials;
    ALTER TABLE trials_v2 RENAME TO trials;
    CREATE INDEX trials_context ON trials (material, nozzle_mm, geometry, reference_n);
    """,
}


class StoreError(Exception):
    """The store could not be opened or written, or an import file is invalid; the message
    says which file and, for imports, which record and field."""


class StoreUnavailableError(StoreError):
    """The store cannot be reached now (a database server down or unreachable); the same
    call may succeed later. Nothing of the failed call was stored."""


@dataclass(frozen=True)
class Trial:
    """One finished (or aborted) window, as stored."""

    print_id: str
    printer_id: str
    window_index: int
    material: str
    nozzle_mm: float
    temperature_c: float
    geometry: str
    reference_n: float
    kp: float
    ki: float
    kd: float
    kdd: float
    rmse_n: float | None
    status: TrialStatus
    fcpd_version: str
    started_at: str
    abort_reason: str = ""
    stats: dict[str, Any] = field(default_factory=dict)
    recorded_at: str = ""
    id: int | None = None

    @property
    def cost_norm(self) -> float | None:
        """RMSE / F_r: the cost transfer learning compares across references."""
        return None if self.rmse_n is None else self.rmse_n / self.reference_n


_COLUMNS = [f.name for f in fields(Trial) if f.name not in ("id", "stats")]


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


# The columns an INSERT writes, in order: the trial's fields, then the derived ones.
INSERT_COLUMNS = [*_COLUMNS, "cost_norm", "stats_json"]
_FINITE = ("nozzle_mm", "temperature_c", "reference_n", "kp", "ki", "kd", "kdd")


def trial_row(t: Trial) -> dict[str, Any]:
    """The stored form of a trial, checked: a :class:`ValueError` says what is wrong.

    Every backend stores exactly this, so SQLite and PostgreSQL hold the same values (a
    NaN would be NULL in SQLite but a number in PostgreSQL: it is refused for both).
    """
    for f in _FINITE:
        v = getattr(t, f)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"{f} must be a finite number (got {v!r})")
    if t.rmse_n is not None and not (math.isfinite(t.rmse_n) and t.rmse_n >= 0):
        raise ValueError(f"rmse_n must be a finite number >= 0 or None (got {t.rmse_n})")
    if not t.reference_n > 0:
        raise ValueError(f"reference_n must be a force > 0 N (got {t.reference_n!r})")
    if t.cost_norm is not None and not math.isfinite(t.cost_norm):
        # Finite each, but RMSE / F_r overflows (1e308 / 0.001): stored as cost_norm
        # Infinity, it made every later print with transfer refuse its prior and stop.
        raise ValueError(f"rmse_n / reference_n, the cost transfer compares, is not finite"
                         f" ({t.rmse_n!r} / {t.reference_n!r})")
    if t.status == "ok" and t.rmse_n is None:
        raise ValueError("an ok trial needs its rmse_n")
    if (isinstance(t.window_index, bool) or not isinstance(t.window_index, int)
            or not 1 <= t.window_index <= MAX_WINDOW_INDEX):
        raise ValueError(f"window_index: must be an integer from 1 to {MAX_WINDOW_INDEX}"
                         f" (got {t.window_index!r})")
    row = {c: getattr(t, c) for c in _COLUMNS}
    row["recorded_at"] = t.recorded_at or _now()
    row["cost_norm"] = t.cost_norm
    for c in (*_FINITE, "rmse_n", "cost_norm"):
        if row[c] is not None:
            # float, and -0.0 as 0.0: SQLite stores -0.0 as 0.0 and PostgreSQL keeps it,
            # so the two exports differed (until 2026-12-20).
            row[c] = float(row[c]) + 0.0
    for c, v in row.items():
        if isinstance(v, str):
            _check_text(c, v)
    _check_texts_in("stats", t.stats)
    try:
        row["stats_json"] = json.dumps(t.stats, allow_nan=False, default=str)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"stats: cannot be stored as JSON: {exc}") from None
    return row


# PostgreSQL's INTEGER: SQLite would take more, and the outbox must hold only what the
# primary store takes, or one trial would block the outbox for good.
MAX_WINDOW_INDEX = 2**31 - 1


def _check_text(field: str, v: str) -> None:
    """Text both backends store alike: PostgreSQL refuses NUL (in text, and in jsonb as
    ``\\u0000``), and a lone surrogate has no UTF-8 form."""
    if "\x00" in v:
        raise ValueError(f"{field}: contains a NUL character")
    try:
        v.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError(f"{field}: not valid Unicode (a lone surrogate)") from None


# How deep a trial's statistics may nest: the daemon's are 2 levels deep. Deeper ones
# (an import's) were stored, and then every export of the store died of a RecursionError.
MAX_STATS_DEPTH = 32


def _check_texts_in(field: str, v: Any, depth: int = 0) -> None:
    """:func:`_check_text` on every key and string inside a JSON-like value, which may
    nest at most :data:`MAX_STATS_DEPTH` levels."""
    if depth > MAX_STATS_DEPTH:
        raise ValueError(f"{field}: nested more than {MAX_STATS_DEPTH} levels deep")
    if isinstance(v, str):
        _check_text(field, v)
    elif isinstance(v, dict):
        for k, x in v.items():
            _check_texts_in(field, str(k), depth + 1)
            _check_texts_in(field, x, depth + 1)
    elif isinstance(v, list | tuple):
        for x in v:
            _check_texts_in(field, x, depth + 1)


def checked_rows(trials: Sequence[Trial], location: str) -> list[dict[str, Any]]:
    """:func:`trial_row` of each trial; the first bad one raises a :class:`StoreError`
    naming the store and the record (1-based)."""
    rows = []
    for n, t in enumerate(trials, start=1):
        try:
            rows.append(trial_row(t))
        except ValueError as exc:
            raise StoreError(f"{location}: record {n} ({t.print_id} window"
                             f" {t.window_index}): {exc}") from exc
    return rows


def duplicate_message(location: str, n: int, row: dict[str, Any]) -> str:
    """The one wording, for every backend, of a window that is already stored."""
    return (f"{location}: nothing stored: record {n} ({row['print_id']} window"
            f" {row['window_index']}): already in the store (same printer, print and"
            " window)")


# How long a store call waits for another process's write lock before it gives up.
_BUSY_TIMEOUT_S = 10.0

# Stored columns that hold numbers (may be NULL: rmse_n), the rest of _COLUMNS being text.
_NUMBER_COLUMNS = (*_FINITE, "rmse_n", "window_index")


def trial_from_row(r: Any) -> Trial:
    """A trial from a stored row (anything indexable by column name). A row another
    program changed so that a column holds the wrong kind of value (text in ``kp``) is a
    :class:`StoreError` naming it: `fcpd trials list` had crashed on it with a traceback,
    and a print's transfer prior with it."""
    values = {c: r[c] for c in _COLUMNS}
    changed = ": the store was changed by another program; correct or delete that row"
    for c, v in [*values.items(), ("stats_json", r["stats_json"])]:
        number = c in _NUMBER_COLUMNS
        ok = (v is None and c == "rmse_n") or (
            not isinstance(v, bool) and isinstance(v, int | float) if number
            else isinstance(v, str))
        if not ok:
            shown = repr(v)
            shown = shown if len(shown) <= 60 else shown[:57] + "..."  # a log line, not a dump
            raise StoreError(f"trial id {r['id']}: its {c} holds {shown}, not"
                             f" {'a number' if number else 'text'}{changed}")
        if isinstance(v, str) and not _is_utf8(v):
            # SQLite's bytes, decoded with surrogateescape by the store's text_factory.
            raise StoreError(f"trial id {r['id']}: its {c} is not valid UTF-8 text{changed}")
    try:
        stats = json.loads(r["stats_json"])
    except (TypeError, ValueError, RecursionError) as exc:
        # (RecursionError: JSON nested deeper than the parser's stack, which crashed the
        # outbox's flusher and then the print's stop; a review, 2026-12-21.)
        raise StoreError(f"trial id {r['id']}: its stats_json is not JSON ({exc}){changed}"
                         ) from None
    if not isinstance(stats, dict):
        # Valid JSON but no object ("null", "[1]"): every reader takes stats as a mapping.
        raise StoreError(f"trial id {r['id']}: its stats_json holds a JSON"
                         f" {type(stats).__name__}, not an object{changed}")
    return Trial(**values, stats=stats, id=int(r["id"]))


def _is_utf8(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _decode_text(data: bytes) -> str:
    """SQLite's text_factory: a TEXT value that is not UTF-8 (another program's row) keeps
    its bytes as surrogates, so :func:`trial_from_row` can name that row instead of the
    cursor failing the whole read ("Could not decode to UTF-8 column")."""
    return data.decode("utf-8", "surrogateescape")


def trials_from_rows(rows: Iterable[Any], unreadable: list[str] | None,
                     location: str) -> list[Trial]:
    """The trials of stored ``rows`` (:func:`trial_from_row`). A row that cannot be read
    raises a StoreError naming ``location`` (an outbox's row is not the primary store's),
    unless ``unreadable`` is a list: then the row is skipped and its message appended, so
    one row another program broke does not hide every other trial (a print's transfer
    prior reads the store this way)."""
    out: list[Trial] = []
    for r in rows:
        try:
            out.append(trial_from_row(r))
        except (StoreError, ValueError) as exc:
            if unreadable is None:
                raise StoreError(f"{location}: {exc}") from exc
            unreadable.append(str(exc))
    return out


class TrialStore(ABC):
    """Where trials are kept. Every method may block (disk or network): from the event
    loop, call it through ``asyncio.to_thread`` or use :class:`~fcpd.tuner.store_writer.
    TrialWriter`. Each ``add_many`` is one transaction, committed before it returns."""

    @property
    @abstractmethod
    def location(self) -> str:
        """Where the store is, for messages (a path, or a URL without its password)."""

    @property
    @abstractmethod
    def schema_version(self) -> int:
        """The schema version the store is at (:data:`SCHEMA_VERSION` once opened)."""

    @abstractmethod
    def add_many(self, trials: Sequence[Trial], *,
                 on_duplicate: OnDuplicate = "error") -> list[int]:
        """Store trials all-or-nothing and return the ids of those stored.

        On any error nothing of them is kept, and the error is a :class:`StoreError` naming
        the store and the record (1-based). With ``on_duplicate="skip"`` a trial whose
        printer, print and window are already stored is left out (and gets no id).
        """

    @abstractmethod
    def trials(
        self,
        *,
        material: str | None = None,
        nozzle_mm: float | None = None,
        geometry: str | None = None,
        print_id: str | None = None,
        status: str | None = None,
        limit: int | None = None,
        unreadable: list[str] | None = None,
    ) -> list[Trial]:
        """Trials in the order they were recorded, filtered by the given fields. A row
        that cannot be read (another program changed it) is a :class:`StoreError`; with
        ``unreadable`` a list, such rows are skipped and their messages appended to it."""

    @abstractmethod
    def contexts(self) -> list[StoredContext]:
        """How many trials each context (material, nozzle, geometry) holds, the fullest
        first, at most :data:`CONTEXTS_LISTED`: what a print that found none of its own
        can name (a material spelt "lcp" against the store's "LCP")."""

    @abstractmethod
    def close(self) -> None:
        """Close the connection; safe to call twice."""

    def insert_denied(self) -> str | None:
        """Why this store would refuse to insert a trial, when that can be known without
        writing one, else None (also when it cannot be asked now). SQLite's write access
        is checked when the store opens; :class:`PostgresTrialStore` asks the server."""
        return None

    def add(self, trial: Trial) -> int:
        """Store one trial in its own transaction; returns its id."""
        return self.add_many([trial])[0]

    def export(self, fmt: Literal["csv", "json"]) -> str:
        """Every trial as CSV or JSON (see :func:`export_trials`)."""
        return export_trials(self.trials(), fmt)

    def import_text(self, text: str, source: str) -> list[int]:
        """Add the trials of an export, all or nothing (see :func:`parse_trials`)."""
        return self.add_many(parse_trials(text, source))


def open_trial_store(where: str | Path, *, interactive: bool = False,
                     read_only: bool = False) -> TrialStore:
    """A PostgreSQL store for a ``postgresql://`` or ``postgres://`` URL, else SQLite
    (``interactive``: a person's command; see :class:`PostgresTrialStore`; ``read_only``:
    for reading only, nothing created or migrated)."""
    if is_postgres_url(str(where)):
        try:
            from fcpd.tuner.store_pg import PostgresTrialStore
        except ImportError as exc:
            raise StoreError("the PostgreSQL trial store needs psycopg 3: pip install"
                             " 'fcpd[postgres]'") from exc
        return PostgresTrialStore(str(where), interactive=interactive, read_only=read_only)
    return SqliteTrialStore(where, read_only=read_only)


def is_postgres_url(where: str) -> bool:
    """True for a PostgreSQL connection URL (``postgresql://...`` or ``postgres://...``)."""
    return where.startswith(("postgresql://", "postgres://"))


def default_store_path() -> Path:
    """``$XDG_STATE_HOME/fcpd/trials.sqlite`` (``~/.local/state/...``) for a user."""
    return state_dir() / "trials.sqlite"


@dataclass(frozen=True)
class StoredContext:
    """One context of :meth:`TrialStore.contexts` and its number of trials."""

    material: str
    nozzle_mm: float
    geometry: str
    trials: int


CONTEXTS_LISTED = 20
# Both backends run it; the ORDER BY makes the list the same on both.
CONTEXTS_SQL = ("SELECT material, nozzle_mm, geometry, COUNT(*) AS n FROM trials"
                " GROUP BY material, nozzle_mm, geometry"
                f" ORDER BY n DESC, material, nozzle_mm, geometry LIMIT {CONTEXTS_LISTED}")


def contexts_from_rows(rows: Iterable[Sequence[Any]]) -> list[StoredContext]:
    """:class:`StoredContext` of each row of :data:`CONTEXTS_SQL` (values as stored: a
    row another program changed is shown as it is, never refused here)."""
    return [StoredContext(str(m), float(nz), str(g), int(n)) for m, nz, g, n in rows]


def select_trials_sql(
    placeholder: str, *, limit: int | None, **filters: str | float | None
) -> tuple[str, list[str | float]]:
    """The SELECT both backends run for :meth:`TrialStore.trials`: one equality test per
    given filter, oldest first. ``placeholder`` is the driver's parameter mark."""
    where, args = [], []
    for col, value in filters.items():
        if value is not None:
            where.append(f"{col} = {placeholder}")
            args.append(value)
    sql = "SELECT * FROM trials"
    if where:
        sql += " WHERE " + " AND ".join(where)
    sql += " ORDER BY id"
    if limit is not None:
        sql += f" LIMIT {int(limit)}"
    return sql, args


def wal_mode(db: Any, timeout_s: float = _BUSY_TIMEOUT_S) -> None:
    """Put ``db`` (a sqlite3 connection) in WAL mode. The switch can fail at once with
    "database is locked" while another process is switching the same new file, without
    SQLite's busy handler waiting (seen in 3 of 12 runs of tests/test_store.py beside the
    PostgreSQL tests, four processes opening one new store): retried until
    ``timeout_s``, as the busy timeout would."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            db.execute("PRAGMA journal_mode = WAL")
            return
        except sqlite3.OperationalError as exc:
            if not ("locked" in str(exc) or "busy" in str(exc)) or (
                    time.monotonic() > deadline):
                raise
            time.sleep(0.01)


class SqliteTrialStore(TrialStore):
    """Trials in one SQLite file. Safe to share between processes on one machine.

    ``read_only`` (``fcpd trials list`` and ``export``): the file is opened with
    ``mode=ro``, so reading takes no write lock, waits for no writer and changes nothing;
    a store at an older version is read as it is. Otherwise an up-to-date store is opened
    without the write lock too; only a migration takes it.
    """

    def __init__(self, path: str | Path, *, read_only: bool = False) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self.read_only = read_only
        try:
            if read_only:
                # mode=ro: a missing file is an error, never a new empty store.
                uri = f"{self.path.resolve().as_uri()}?mode=ro"
                self._db = sqlite3.connect(uri, uri=True, timeout=_BUSY_TIMEOUT_S,
                                           isolation_level=None, check_same_thread=False)
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                # The daemon calls the store from worker threads (asyncio.to_thread), one
                # call at a time; the lock below keeps it that way even if callers overlap.
                self._db = sqlite3.connect(self.path, timeout=_BUSY_TIMEOUT_S, isolation_level=None,
                                           check_same_thread=False)
            self._db.row_factory = sqlite3.Row
            self._db.text_factory = _decode_text
            try:
                # Checked before anything is written: a store from a newer fcpd, or another
                # program's database, is refused untouched (until 2026-12-20 WAL mode was
                # set first, and any file got fcpd's tables).
                version = self._check_version()
                if not read_only:
                    wal_mode(self._db)
                    self._db.execute("PRAGMA synchronous = FULL")
                    if version < SCHEMA_VERSION:
                        self._migrate()
                    self._check_writable()
            except BaseException:
                self._db.close()
                raise
        except (OSError, sqlite3.Error) as exc:
            hint = ""
            folder = self.path.parent
            if (read_only and isinstance(exc, sqlite3.OperationalError)
                    and not os.access(folder, os.W_OK)
                    and not self.path.with_name(self.path.name + "-shm").exists()):
                # SQLite reads a WAL store through its -shm file, which it must create.
                hint = (f" (its folder {folder} is not writable, and reading a WAL store"
                        " needs its -shm file there: copy the store to a folder you may"
                        " write, or let this user write the folder)")
            elif not read_only and not self.path.exists():
                # A new store in a folder that cannot be made or written: "unable to open
                # database file" alone gave no reason (a review, 2026-12-21).
                hint = (" (the folder cannot be made or written by this user: check"
                        " XDG_STATE_HOME, or [store] path / --store, names a folder this"
                        " user may write)")
            raise StoreError(f"{self.path}: cannot open the trial store: {exc}{hint}"
                             ) from exc

    def _check_version(self) -> int:
        """The store's schema version; a StoreError for one newer than this fcpd's, or for
        a database of another program (no version, but tables of its own)."""
        # Both read in one transaction: read apart, another process's migration could
        # commit between them, and a store being created looked like another program's
        # database (version 0, a trials table: seen on a slow CI host, 2026-12-22).
        own = not self._db.in_transaction
        if own:
            self._db.execute("BEGIN")
        try:
            version = int(self._db.execute("PRAGMA user_version").fetchone()[0])
            tables = [r[0] for r in self._db.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table'"
                " AND name NOT LIKE 'sqlite_%' ORDER BY name")]
        finally:
            if own and self._db.in_transaction:
                self._db.execute("COMMIT")
        if version > SCHEMA_VERSION:
            raise StoreError(f"{self.path}: schema version {version} is newer than this"
                             f" fcpd understands ({SCHEMA_VERSION}); upgrade fcpd")
        if version == 0 and tables:
            raise StoreError(f"{self.path}: not an fcpd trial store (no schema version, and"
                             f" tables of its own: {', '.join(tables[:5])}); name another"
                             " file")
        if version == 0 and self.read_only:
            raise StoreError(f"{self.path}: not an fcpd trial store (an empty database)")
        if version > 0 and "trials" not in tables:
            raise StoreError(f"{self.path}: not an fcpd trial store (schema version"
                             f" {version}, but no trials table)")
        return version

    def _check_writable(self) -> None:
        """Raise if this process cannot write the store: a file or folder it may not write
        (made by `sudo fcpd trials import`, say), which SQLite opens read-only without a
        word. Until 2026-12-21 that was found only once the print ran, every window failing
        to be stored. A write of the schema version as it is, rolled back; skipped while
        another process holds the write lock (it is not waited for)."""
        db = self._db
        db.execute("PRAGMA busy_timeout = 0")  # restored to _BUSY_TIMEOUT_S below
        try:
            db.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:
            if "locked" in str(exc) or "busy" in str(exc):
                return  # a writer holds it now; the store is found as it is
            raise
        finally:
            db.execute(f"PRAGMA busy_timeout = {int(_BUSY_TIMEOUT_S * 1000)}")
        try:
            version = int(db.execute("PRAGMA user_version").fetchone()[0])
            db.execute(f"PRAGMA user_version = {version}")
        except sqlite3.OperationalError as exc:
            raise StoreError(f"{self.path}: cannot write the trial store ({exc}): give this"
                             " user write access to the file and its folder, or name"
                             " another store") from exc
        finally:
            if db.in_transaction:
                db.execute("ROLLBACK")

    def _migrate(self) -> None:
        # Under the write lock, and reading the version only once holding it, so several
        # daemons opening a new store at once migrate it exactly once.
        self._db.execute("BEGIN IMMEDIATE")
        try:
            version = self._check_version()
            for v in range(version + 1, SCHEMA_VERSION + 1):
                for statement in MIGRATIONS[v].split(";"):
                    if statement.strip():
                        self._db.execute(statement)
                self._db.execute(f"PRAGMA user_version = {v}")
            self._db.execute("COMMIT")
        except BaseException:
            if self._db.in_transaction:
                self._db.execute("ROLLBACK")
            raise

    @property
    def location(self) -> str:
        return str(self.path)

    @property
    def schema_version(self) -> int:
        return int(self._db.execute("PRAGMA user_version").fetchone()[0])

    def add_many(self, trials: Sequence[Trial], *,
                 on_duplicate: OnDuplicate = "error") -> list[int]:
        rows = checked_rows(trials, str(self.path))
        cols = INSERT_COLUMNS
        sql = (f"INSERT INTO trials ({', '.join(cols)}) "
               f"VALUES ({', '.join('?' for _ in cols)})")
        if on_duplicate == "skip":
            sql += " ON CONFLICT (printer_id, print_id, window_index) DO NOTHING"
        sql += " RETURNING id"
        ids: list[int] = []
        with self._lock:
            n = 0
            try:
                self._db.execute("BEGIN IMMEDIATE")
                for n, row in enumerate(rows, start=1):  # noqa: B007 - n names the failure
                    # fetchall: a RETURNING statement must run to its end before COMMIT.
                    got = self._db.execute(sql, [row[c] for c in cols]).fetchall()
                    ids.extend(int(r[0]) for r in got)
                n = 0  # a COMMIT that fails (disk full) is no record's fault
                self._db.execute("COMMIT")
            except BaseException as exc:
                # Whatever failed, the transaction must not stay open: it would hold the
                # write lock and refuse every later window.
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                if not isinstance(exc, sqlite3.Error):
                    raise
                if n and isinstance(exc, sqlite3.IntegrityError) and "UNIQUE" in str(exc):
                    raise StoreError(duplicate_message(str(self.path), n, rows[n - 1])) from exc
                where = (f"record {n} ({rows[n - 1]['print_id']} window"
                         f" {rows[n - 1]['window_index']})" if n else "store busy or unwritable")
                raise StoreError(f"{self.path}: nothing stored: {where}: {exc}") from exc
        return ids

    def delete(self, ids: Sequence[int]) -> None:
        """Remove the trials with these ids, in one transaction (the outbox of
        :class:`~fcpd.tuner.store_writer.TrialWriter` forgets what it has delivered)."""
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                self._db.executemany("DELETE FROM trials WHERE id = ?", [(i,) for i in ids])
                self._db.execute("COMMIT")
            except sqlite3.Error as exc:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise StoreError(f"{self.path}: nothing deleted: {exc}") from exc

    def outbox_batch(self, limit: int, after_id: int = 0
                     ) -> tuple[list[Trial], list[tuple[int, str]], int]:
        """The next ``limit`` rows after ``after_id``, oldest first, as the outbox of
        :class:`~fcpd.tuner.store_writer.TrialWriter` delivers them: the trials, the rows
        among them that cannot be read (another program broke them) as (id, message),
        and the last id read (``after_id`` when none), to go on from. The broken rows stay
        where they are, and the caller goes on past them."""
        with self._lock:
            try:
                rows = self._db.execute("SELECT * FROM trials WHERE id > ? ORDER BY id"
                                        " LIMIT ?", (after_id, int(limit))).fetchall()
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: cannot read the trials: {exc}") from exc
        good: list[Trial] = []
        broken: list[tuple[int, str]] = []
        for r in rows:
            row_id = int(r["id"])
            try:
                t = trial_from_row(r)  # its messages name the trial
            except (StoreError, ValueError) as exc:
                broken.append((row_id, f"{self.path}: {exc}"))
                continue
            try:
                trial_row(t)  # what the primary store would refuse (an edited kp = inf)
            except ValueError as exc:
                broken.append((row_id, f"{self.path}: trial id {row_id}: {exc}"))
                continue
            good.append(t)
        return good, broken, int(rows[-1]["id"]) if rows else after_id

    def count(self) -> int:
        """How many rows the store holds, readable or not."""
        with self._lock:
            try:
                return int(self._db.execute("SELECT count(*) FROM trials").fetchone()[0])
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: cannot read the trials: {exc}") from exc

    def trials(
        self,
        *,
        material: str | None = None,
        nozzle_mm: float | None = None,
        geometry: str | None = None,
        print_id: str | None = None,
        status: str | None = None,
        limit: int | None = None,
        unreadable: list[str] | None = None,
    ) -> list[Trial]:
        """Trials in the order they were recorded, filtered by the given fields (rows that
        cannot be read: :meth:`TrialStore.trials`)."""
        sql, args = select_trials_sql("?", material=material, nozzle_mm=nozzle_mm,
                                      geometry=geometry, print_id=print_id, status=status,
                                      limit=limit)
        with self._lock:
            try:
                return trials_from_rows(self._db.execute(sql, args), unreadable,
                                        str(self.path))
            except (sqlite3.Error, ValueError) as exc:
                raise StoreError(f"{self.path}: cannot read the trials: {exc}") from exc

    def contexts(self) -> list[StoredContext]:
        with self._lock:
            try:
                return contexts_from_rows(self._db.execute(CONTEXTS_SQL))
            except (sqlite3.Error, ValueError, TypeError) as exc:
                raise StoreError(f"{self.path}: cannot read the contexts: {exc}") from exc

    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None  # type: ignore[assignment]


# -- export and import ------------------------------------------------------------------
# cost_norm (RMSE / F_r, the cost transfer learning compares) is exported for whoever
# analyses the file; an import recomputes it from rmse_n and reference_n.
_AFTER_RMSE = _COLUMNS.index("rmse_n") + 1
EXPORT_FIELDS = [*_COLUMNS[:_AFTER_RMSE], "cost_norm", *_COLUMNS[_AFTER_RMSE:], "stats"]


def export_trials(trials: Iterable[Trial], fmt: Literal["csv", "json"]) -> str:
    """Trials as CSV (stats as a JSON column) or as a JSON list."""
    records = []
    for t in trials:
        d = {**asdict(t), "cost_norm": t.cost_norm}
        records.append({k: d[k] for k in EXPORT_FIELDS})
    if fmt == "json":
        return json.dumps(records, indent=2) + "\n"
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=EXPORT_FIELDS, lineterminator="\n")
    # With "\n" rows csv quotes a field only for the characters of that terminator, so a
    # bare "\r" in a text went out unquoted and the import read it as the end of a row
    # (found by review). A row with one has every text field quoted (quoting is per field
    # in CSV); every other row is written as before.
    quoted = csv.DictWriter(buf, fieldnames=EXPORT_FIELDS, lineterminator="\n",
                            quoting=csv.QUOTE_NONNUMERIC)
    writer.writeheader()
    for d in records:
        row = {**d, "stats": json.dumps(d["stats"]),
               "rmse_n": "" if d["rmse_n"] is None else d["rmse_n"],
               "cost_norm": "" if d["cost_norm"] is None else d["cost_norm"]}
        bare_cr = any(isinstance(v, str) and "\r" in v for v in row.values())
        (quoted if bare_cr else writer).writerow(row)
    return buf.getvalue()


_FLOATS = ("nozzle_mm", "temperature_c", "reference_n", "kp", "ki", "kd", "kdd")
_IMPORT_FIELDS = frozenset(EXPORT_FIELDS)
_STRINGS = ("print_id", "printer_id", "material", "geometry", "fcpd_version", "started_at")


# An export's stats column is one CSV field; csv's default limit (128 KiB) would refuse a
# file this store wrote.
CSV_FIELD_LIMIT = 64 * 1024 * 1024


def parse_trials(text: str, source: str) -> list[Trial]:
    """Parse an export (CSV or JSON, told apart by the first character). Every problem is
    reported as ``source: record N: field: what is wrong``; nothing is returned on error."""
    text = text.removeprefix("\ufeff")  # a byte-order mark from a spreadsheet export
    stripped = text.lstrip()
    header: list[str] | None = None  # a CSV file's
    if stripped.startswith(("[", "{")):
        try:
            records = json.loads(text, object_pairs_hook=_object)
        except (ValueError, RecursionError) as exc:
            # ValueError: JSONDecodeError, and an integer past Python's 4300 digits;
            # RecursionError: arrays nested past the parser's depth.
            what = "nested too deeply" if isinstance(exc, RecursionError) else exc
            raise StoreError(f"{source}: not valid JSON: {what}") from None
        if isinstance(records, dict):
            raise StoreError(f"{source}: expected a JSON list of trials, got one object"
                             " (an export is a list: [ {...}, ... ])")
        if not all(isinstance(r, dict) for r in records):
            raise StoreError(f"{source}: expected a JSON list of objects")
        if not records:
            raise StoreError(f"{source}: no trials found (an empty list)")
    else:
        csv.field_size_limit(max(csv.field_size_limit(), CSV_FIELD_LIMIT))
        # Blank lines before the header (an editor's, a concatenation's) are skipped: the
        # first one was taken for an empty header, and every row then had too many fields.
        body = text.lstrip("\r\n")
        skipped_n = len(text[: len(text) - len(body)].splitlines())  # for line numbers
        text = body
        # newline="": a quoted field keeps its own line breaks, \r included.
        reader = csv.DictReader(io.StringIO(text, newline=""))
        try:
            records = list(reader)
        except csv.Error as exc:
            # csv's count stops at the line before the one it failed in (a field over the
            # limit, its one error a file can still raise); the skipped lines come first.
            line = reader.line_num + 1 + skipped_n
            raise StoreError(f"{source}: not valid CSV (line {line}): {exc}") from exc
        if not records:
            raise StoreError(f"{source}: no trials found (expected CSV with a header or JSON)")
        header = list(reader.fieldnames or [])
        twice = sorted(c for c, n in Counter(header).items() if n > 1)
        if twice:
            # csv keeps the last of two same-named columns, silently.
            raise StoreError(f"{source}: the header names {', '.join(map(repr, twice))}"
                             " more than once; nothing imported")
        unknown = [c for c in dict.fromkeys(header) if c not in _IMPORT_FIELDS]
        if unknown:
            # Once for the file, not once per record; a nameless column is what a pandas
            # index (to_csv's default) or a trailing comma leaves.
            hint = (" (a nameless column: a pandas index, to_csv(index=False), or a"
                    " trailing comma)" if "" in unknown else "")
            raise StoreError(f"{source}: the header names column(s) this fcpd does not"
                             f" import: {', '.join(map(repr, unknown))}{hint}; it imports"
                             f" {', '.join(EXPORT_FIELDS)}; nothing imported")
    out, errors = [], []
    seen: dict[tuple[str, str, int], int] = {}
    for n, rec in enumerate(records, start=1):
        try:
            _check_once(rec)
            if header is not None:
                _check_csv_row(rec, len(header))
            t = _trial_from_record(rec)
            trial_row(t)  # what the store would refuse, named here by record
        except ValueError as exc:
            errors.append(f"  record {n}: {exc}")
            continue
        key = (t.printer_id, t.print_id, t.window_index)
        if key in seen:
            errors.append(f"  record {n}: the same window as record {seen[key]} ({t.print_id}"
                          f" window {t.window_index} of {t.printer_id})")
        seen.setdefault(key, n)
        out.append(t)
    if errors:
        raise StoreError(f"{source}: {len(errors)} invalid record(s), nothing imported\n"
                         + "\n".join(errors[:20]))
    return out


class _Object(dict[str, Any]):
    """A JSON object that named keys more than once (refused, never stored)."""

    twice: tuple[str, ...] = ()


def _object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    # json keeps the last value of a key given twice, silently; the import refuses it, as
    # it refuses a CSV header that names a column twice (found by review).
    obj = dict(pairs)
    if len(obj) == len(pairs):
        return obj  # a plain dict: what is stored
    marked = _Object(obj)
    marked.twice = tuple(k for k, n in Counter(k for k, _ in pairs).items() if n > 1)
    return marked


def _named_twice(value: Any, where: str = "", depth: int = 0) -> str | None:
    """The first key some object in ``value`` (parsed with :func:`_object`) names more
    than once, as "stats.key", or None. Looks no deeper than a trial may nest (a record,
    its stats, and :data:`MAX_STATS_DEPTH` levels in them), where the store's own check
    refuses the rest: unbounded, a file nested 1100 deep overflowed Python's stack on
    3.12+, whose json parses deeper than 3.11's (found by review)."""
    if depth > MAX_STATS_DEPTH + 2:
        return None
    if isinstance(value, _Object) and value.twice:
        return where + value.twice[0]
    if isinstance(value, dict):
        items: Iterable[tuple[str, Any]] = value.items()
    elif isinstance(value, list):
        items = ((f"[{i}]", v) for i, v in enumerate(value))
    else:
        return None
    for k, v in items:
        found = _named_twice(v, f"{where}{k}.", depth + 1)
        if found is not None:
            return found
    return None


def _check_once(value: Any, where: str = "") -> None:
    """Raise naming the first key some object in ``value`` gives more than once (a
    record, or a CSV record's stats parsed under ``where`` = "stats.")."""
    twice = _named_twice(value, where)
    if twice is not None:
        raise ValueError(f"{twice}: given more than once (which value is meant?)")


def _check_csv_row(rec: dict[Any, Any], fields_n: int) -> None:
    # csv gives a short row's missing fields None and a long row's extra ones the key
    # None: a row cut short (a truncated file) or shifted by a stray comma.
    if None in rec:
        raise ValueError(f"has more fields than the header's {fields_n}")
    missing = [k for k, v in rec.items() if v is None]
    if missing:
        raise ValueError(f"has {fields_n - len(missing)} of the header's {fields_n} fields"
                         f" (no {', '.join(missing)}): cut short?")


# A number written as text (every CSV field): decimal notation only. Python's float() and
# int() also take "1_0" (as 10), which an import stored as another number.
# (\d+(\.\d*)? and not \d+\.?\d*, which backtracks quadratically on a long digit run.)
_DECIMAL = re.compile(r"\s*[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?\s*")
_INTEGER = re.compile(r"\s*[+-]?\d+\s*")


def _number(f: str, v: Any) -> float:
    # JSON true/false and null are not numbers, even though Python would coerce them.
    if isinstance(v, bool) or v is None or isinstance(v, list | dict):
        raise ValueError(f"{f}: not a number ({v!r})")
    if isinstance(v, str) and not _DECIMAL.fullmatch(v):
        raise ValueError(f"{f}: not a number ({short_repr(v)})")
    try:
        x = float(v)
    except (TypeError, ValueError, OverflowError):
        # OverflowError: an integer too large for a float (JSON allows any number of digits)
        raise ValueError(f"{f}: not a number ({short_repr(v)})") from None
    if not math.isfinite(x):
        raise ValueError(f"{f}: not finite ({v!r})")
    return x


def short_repr(v: Any) -> str:
    """``repr(v)``, cut to a readable length (a 5000-digit number, say)."""
    text = repr(v)
    return text if len(text) <= 40 else f"{text[:30]}... ({len(text)} characters)"


def _text_or_empty(f: str, v: Any) -> str:
    if v is None:
        return ""
    if not isinstance(v, str):
        raise ValueError(f"{f}: must be a string (got {short_repr(v)})")
    return v


def _trial_from_record(rec: dict[str, Any]) -> Trial:
    required = (*_FLOATS, *_STRINGS, "window_index", "status", "rmse_n")
    missing = [f for f in required if f not in rec]
    if missing:
        raise ValueError(f"missing field(s): {', '.join(missing)}")
    # A field this fcpd does not know (a typo, or a newer fcpd's) would be dropped unseen.
    unknown = [str(f) for f in rec if f not in _IMPORT_FIELDS]
    if unknown:
        raise ValueError(f"unknown field(s): {', '.join(map(repr, unknown))} (this fcpd"
                         f" imports {', '.join(EXPORT_FIELDS)})")
    values: dict[str, Any] = {}
    for f in _FLOATS:
        values[f] = _number(f, rec[f])
    for f in ("kp", "ki", "kd", "kdd", "nozzle_mm"):
        if values[f] < 0:
            raise ValueError(f"{f}: must be >= 0 (got {values[f]})")
    if values["reference_n"] <= 0:
        raise ValueError(f"reference_n: must be > 0 (got {values['reference_n']})")
    for f in _STRINGS:
        if not isinstance(rec[f], str) or not rec[f].strip():
            raise ValueError(f"{f}: must be a non-empty string (got {rec[f]!r})")
        values[f] = rec[f]
    index = rec["window_index"]
    try:
        if (isinstance(index, bool) or (isinstance(index, float) and not index.is_integer())
                or (isinstance(index, str) and not _INTEGER.fullmatch(index))):
            raise ValueError
        values["window_index"] = int(index)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"window_index: not an integer ({short_repr(index)})") from None
    if rec["status"] not in STATUSES:
        raise ValueError(f"status: must be one of {', '.join(STATUSES)} (got {rec['status']!r})")
    values["status"] = rec["status"]
    rmse = rec["rmse_n"]
    if rmse in (None, ""):
        if values["status"] == "ok":
            raise ValueError("rmse_n: an ok trial needs its RMSE")
        values["rmse_n"] = None
    else:
        values["rmse_n"] = _number("rmse_n", rmse)
        if values["rmse_n"] < 0:
            raise ValueError(f"rmse_n: must be >= 0 (got {rmse!r})")
    stats = rec.get("stats")
    if stats is None or stats == "":
        stats = {}  # left out (a hand-made file): no statistics
    elif isinstance(stats, str):
        try:
            stats = json.loads(stats, object_pairs_hook=_object)
        except (ValueError, RecursionError):
            raise ValueError("stats: not valid JSON") from None
        _check_once(stats, "stats.")
    if not isinstance(stats, dict):
        raise ValueError(f"stats: must be an object (got {type(stats).__name__})")
    values["stats"] = stats
    values["abort_reason"] = _text_or_empty("abort_reason", rec.get("abort_reason"))
    values["recorded_at"] = _text_or_empty("recorded_at", rec.get("recorded_at"))
    return Trial(**values)
