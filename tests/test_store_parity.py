"""SQLite/PostgreSQL parity: every test here runs on both backends, and one runs the same
script on both and compares everything it observed."""

from __future__ import annotations

import json
import math
import sqlite3
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import psycopg
import pytest

from fcpd.tuner import store_pg
from fcpd.tuner.store import (
    INSERT_COLUMNS,
    MIGRATIONS,
    SCHEMA_VERSION,
    StoreError,
    Trial,
    TrialStore,
    export_trials,
    open_trial_store,
    trial_row,
)
from tests.test_store import same, trial

BACKENDS = ["sqlite", "postgres"]


@pytest.fixture(params=BACKENDS)
def where(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """Where a fresh store of the backend lives: a new file, or a new PostgreSQL schema."""
    if request.param == "sqlite":
        return str(tmp_path / "t.sqlite")
    return str(request.getfixturevalue("pg_url"))


@pytest.fixture
def open_store(where: str) -> Iterator[Callable[[], TrialStore]]:
    stores: list[TrialStore] = []

    def make() -> TrialStore:
        stores.append(open_trial_store(where))
        return stores[-1]

    yield make
    for s in stores:
        s.close()


def raw(where: str, statements: list[tuple[str, list[Any]]]) -> None:
    """Run SQL past the store (to build old or odd databases); '?' placeholders."""
    if where.startswith("postgresql://"):
        with psycopg.connect(where, autocommit=True) as conn, conn.transaction():
            for sql, args in statements:
                conn.execute(sql.replace("?", "%s"), args)
    else:
        db = sqlite3.connect(where, isolation_level=None)
        for sql, args in statements:
            db.execute(sql, args)
        db.close()


def insert_sql(t: Trial) -> tuple[str, list[Any]]:
    row = trial_row(t)
    return (f"INSERT INTO trials ({', '.join(INSERT_COLUMNS)})"
            f" VALUES ({', '.join('?' for _ in INSERT_COLUMNS)})",
            [row[c] for c in INSERT_COLUMNS])


RICH_STATS: dict[str, Any] = {
    "samples_n": 9000, "force_max_n": 0.41, "tiny": 1e-300, "third": 1 / 3,
    "big_n": 2**53 + 1, "none": None, "flag": True, "tags": ["corner", "straight"],
    "nested": {"ü": "Kraft", "list": [1, 2.5, {"x": -0.0}]},
}


def varied() -> list[Trial]:
    return [
        trial(1, stats=RICH_STATS, recorded_at="2026-12-13T05:00:10.000+00:00"),
        trial(2, material="PETG", nozzle_mm=0.6, temperature_c=245.5, geometry="wall",
              reference_n=0.2, kp=0.0, ki=1e-9, kd=123.456789012345, kdd=7.0),
        trial(3, status="partial", rmse_n=None, stats={}),
        trial(4, status="aborted", abort_reason="over-force: 0.92 N > 0.9 N", rmse_n=0.5),
        trial(1, print_id="print-b", printer_id="printer-2", material="PETG"),
        trial(5, rmse_n=0.0),
    ]


def test_every_field_round_trips(open_store: Callable[[], TrialStore]) -> None:
    store = open_store()
    written = varied()
    ids = store.add_many(written)
    assert len(ids) == len(written) and ids == sorted(ids) and len(set(ids)) == len(ids)
    back = store.trials()
    assert [t.id for t in back] == ids
    for a, b in zip(written, back, strict=True):
        assert same(a, b), (a, b)
        assert b.recorded_at  # filled in when not given
    assert back[0].stats == RICH_STATS and back[0].recorded_at == written[0].recorded_at
    assert math.copysign(1.0, back[0].stats["nested"]["list"][2]["x"]) == -1.0
    assert back[1].kd == 123.456789012345 and back[1].ki == 1e-9
    assert back[2].rmse_n is None and back[2].cost_norm is None
    assert back[3].abort_reason == "over-force: 0.92 N > 0.9 N"
    assert back[5].cost_norm == 0.0
    # A second connection sees the same: it was committed, not just cached.
    assert [replace(t, id=None) for t in open_store().trials()] == [
        replace(t, id=None) for t in back]


def test_filters(open_store: Callable[[], TrialStore]) -> None:
    store = open_store()
    store.add_many(varied())

    def windows(**kw: Any) -> list[tuple[str, int]]:
        return [(t.print_id, t.window_index) for t in store.trials(**kw)]

    assert windows(material="PETG") == [("print-a", 2), ("print-b", 1)]
    assert windows(nozzle_mm=0.6) == [("print-a", 2)]
    assert windows(geometry="tower", status="ok") == [("print-a", 1), ("print-b", 1),
                                                      ("print-a", 5)]
    assert windows(print_id="print-b") == [("print-b", 1)]
    assert windows(status="aborted") == [("print-a", 4)]
    assert windows(limit=2) == [("print-a", 1), ("print-a", 2)]
    assert windows(material="ABS") == []


def test_nan_inf_and_missing_costs_are_refused_and_nothing_changes(
    open_store: Callable[[], TrialStore],
) -> None:
    store = open_store()
    store.add(trial(1))
    bad = [
        (trial(2, rmse_n=float("nan")), r"record 2 \(print-a window 2\): rmse_n must be a"),
        (trial(2, rmse_n=-0.1), "rmse_n must be a finite number >= 0"),
        (trial(2, kp=float("nan")), r"kp must be a finite number \(got nan\)"),
        (trial(2, reference_n=float("inf")), "reference_n must be a finite number"),
        (trial(2, stats={"x": float("nan")}), "Out of range float"),
        (trial(2, rmse_n=None), "an ok trial needs its rmse_n"),
        (trial(2, reference_n=-1.0), r"reference_n must be a force > 0 N \(got -1.0\)"),
        (trial(2, rmse_n=1e308, reference_n=1e-3), r"rmse_n / reference_n.*not finite"),
    ]
    for t, message in bad:
        with pytest.raises(StoreError, match=message):
            store.add_many([trial(3), t])
    with pytest.raises(StoreError, match="nothing stored"):  # the database's own check
        store.add(trial(2, status="bogus"))
    assert [t.window_index for t in store.trials()] == [1]


def test_duplicates_refused_or_skipped_and_the_key_includes_the_printer(
    open_store: Callable[[], TrialStore],
) -> None:
    store = open_store()
    store.add(trial(1))
    with pytest.raises(StoreError, match=r"nothing stored: record 2 \(print-a window 1\):"
                                         r" already in the store"):
        store.add_many([trial(2), trial(1, kp=99.0)])
    assert [t.window_index for t in store.trials()] == [1]
    ids = store.add_many([trial(1, kp=99.0), trial(2)], on_duplicate="skip")
    assert len(ids) == 1
    assert [(t.window_index, t.kp) for t in store.trials()] == [(1, 21.0), (2, 22.0)]
    # Another printer's print with the same id is another print.
    store.add(trial(1, printer_id="printer-2"))
    assert len(store.trials(print_id="print-a")) == 3


@pytest.mark.parametrize("fmt", ["csv", "json"])
def test_export_import_round_trip_and_a_bad_import_adds_nothing(
    open_store: Callable[[], TrialStore], fmt: str, tmp_path: Path,
) -> None:
    src = open_store()
    src.add_many(varied())
    text = src.export(fmt)  # type: ignore[arg-type]
    other = open_trial_store(tmp_path / "other.sqlite")
    assert len(other.import_text(text, f"x.{fmt}")) == len(varied())
    assert other.export(fmt) == text  # type: ignore[arg-type]
    other.close()
    # Importing an export of its own trials is refused whole: they are all there already.
    with pytest.raises(StoreError, match="already in the store"):
        src.import_text(text, f"x.{fmt}")
    broken = text.replace("over-force", "over-force", 1).replace('"ok"', '"great"', 1)
    if fmt == "csv":
        broken = text.replace(",ok,", ",great,", 1)
    fresh = open_trial_store(tmp_path / "fresh.sqlite")
    with pytest.raises(StoreError, match="status: must be one of"):
        fresh.import_text(broken, f"x.{fmt}")
    assert fresh.trials() == []
    fresh.close()
    assert len(src.trials()) == len(varied())


def test_schema_version_and_a_newer_schema_is_refused_untouched(where: str) -> None:
    store = open_trial_store(where)
    assert store.schema_version == SCHEMA_VERSION
    store.add(trial(1))
    store.close()
    if where.startswith("postgresql://"):
        raw(where, [("UPDATE schema_version SET version = 99", [])])
    else:
        raw(where, [("PRAGMA user_version = 99", [])])
    with pytest.raises(StoreError, match="schema version 99 is newer than this fcpd"):
        open_trial_store(where).trials()
    # Put back, the trial is still there.
    if where.startswith("postgresql://"):
        raw(where, [(f"UPDATE schema_version SET version = {SCHEMA_VERSION}", [])])
    else:
        raw(where, [(f"PRAGMA user_version = {SCHEMA_VERSION}", [])])
    again = open_trial_store(where)
    assert [t.window_index for t in again.trials()] == [1]
    again.close()


def v1_statements(where: str) -> list[tuple[str, list[Any]]]:
    """The DDL of schema version 1, as fcpd 0.1 wrote it."""
    pg = where.startswith("postgresql://")
    ddl = store_pg.MIGRATIONS[1] if pg else MIGRATIONS[1]
    out: list[tuple[str, list[Any]]] = [(s, []) for s in ddl.split(";") if s.strip()]
    if pg:
        out += [("CREATE TABLE schema_version (one BOOLEAN PRIMARY KEY DEFAULT TRUE"
                 " CHECK (one), version INTEGER NOT NULL)", []),
                ("INSERT INTO schema_version (version) VALUES (1)", [])]
    else:
        out.append(("PRAGMA user_version = 1", []))
    return out


def test_a_version_1_store_is_migrated_keeping_every_trial(where: str) -> None:
    old = [trial(1, stats=RICH_STATS), trial(2, status="partial", rmse_n=None)]
    raw(where, [*v1_statements(where), *(insert_sql(t) for t in old)])
    store = open_trial_store(where)
    back = store.trials()
    assert store.schema_version == SCHEMA_VERSION == 2
    assert all(same(a, b) for a, b in zip(old, back, strict=True))
    assert [t.id for t in back] == [1, 2]
    # Version 2's key: the same print id on another printer is now allowed ...
    assert len(store.add_many([trial(1, printer_id="printer-2")])) == 1
    # ... the same printer still is not, and new ids continue after the old ones.
    with pytest.raises(StoreError, match="already in the store"):
        store.add(trial(2))
    assert store.add(trial(3)) > 2
    store.close()


def observe(store: TrialStore) -> list[Any]:
    """Everything a caller can see from one fixed sequence of operations, with the
    store's own location and the ids (PostgreSQL sequences may leave gaps) taken out."""
    seen: list[Any] = []

    def attempt(fn: Callable[[], Any]) -> None:
        try:
            result = fn()
            seen.append(("ok", len(result) if isinstance(result, list) else result))
        except StoreError as exc:
            seen.append(("error", str(exc).replace(store.location, "<store>")))

    attempt(lambda: store.add_many(varied()))
    attempt(lambda: store.add(trial(1)))
    attempt(lambda: store.add(trial(9, kdd=float("nan"))))
    attempt(lambda: store.add_many([trial(7), trial(6), trial(7)]))
    attempt(lambda: store.add_many([trial(7), trial(1)], on_duplicate="skip"))
    attempt(lambda: store.import_text(export_trials([trial(8)], "csv"), "in.csv"))
    attempt(lambda: store.import_text('[{"kp": 1}]', "in.json"))
    attempt(lambda: store.schema_version)
    for kw in ({}, {"material": "PETG"}, {"status": "ok", "limit": 3}, {"nozzle_mm": 0.4}):
        seen.append([replace(t, id=None) for t in store.trials(**kw)])
    seen.append(json.loads(store.export("json")))
    seen.append(store.contexts())
    return seen


def test_the_same_operations_give_the_same_results_on_both(
    tmp_path: Path, pg_url: str, monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Fixed recording times, so the two runs can be compared field by field.
    monkeypatch.setattr("fcpd.tuner.store._now", lambda: "2026-12-13T06:00:00.000+00:00")
    lite, pg = open_trial_store(tmp_path / "p.sqlite"), open_trial_store(pg_url)
    a, b = observe(lite), observe(pg)
    lite.close()
    pg.close()
    assert a == b
    assert ("ok", 1) in a and any(s[0] == "error" for s in a if isinstance(s, tuple))


@pytest.mark.parametrize(("bad", "what"), [
    ({"window_index": 2**31}, "window_index: must be an integer from 1 to 2147483647"),
    ({"material": "LCP\x00"}, "material: contains a NUL character"),
    ({"stats": {"note": "a\x00"}}, "stats: contains a NUL character"),
    ({"geometry": "tower\ud800"}, "geometry: not valid Unicode"),
])
def test_both_backends_refuse_the_same_trials_and_stay_usable(
        open_store: Callable[[], TrialStore], bad: dict[str, Any], what: str) -> None:
    # What one backend takes and the other does not would block the outbox (SQLite in
    # front of PostgreSQL) for good; both refuse it, name it, and store nothing.
    store = open_store()
    with pytest.raises(StoreError, match=what):
        store.add_many([trial(1), replace(trial(2), **bad)])
    store.add(trial(3))
    assert [t.window_index for t in store.trials()] == [3]


def test_a_farm_store_upgraded_by_a_newer_fcpd_keeps_this_daemon_s_windows_in_the_outbox(
        pg_url: str, tmp_path: Path) -> None:
    # A newer schema was a plain StoreError, so every window of a daemon whose farm was
    # upgraded mid-print was lost to the store; it is unavailable, and the outbox keeps it.
    import asyncio

    from fcpd.tuner.store import SqliteTrialStore, StoreUnavailableError
    from fcpd.tuner.store_writer import TrialWriter

    owner = open_trial_store(pg_url)
    owner.add(trial(1))
    owner.close()
    raw(pg_url, [("UPDATE schema_version SET version = 99", [])])
    with pytest.raises(StoreUnavailableError, match="upgrade fcpd"):
        open_trial_store(pg_url).trials()

    async def main() -> str:
        writer = TrialWriter(open_trial_store(pg_url),
                             SqliteTrialStore(tmp_path / "outbox.sqlite"), retry_s=60.0)
        outcome = await writer.add(trial(2))
        await writer.close()
        return outcome

    assert asyncio.run(main()) == "queued"
    assert [t.window_index for t in SqliteTrialStore(tmp_path / "outbox.sqlite").trials()] == [2]


def test_minus_zero_comes_back_as_zero(open_store: Callable[[], TrialStore]) -> None:
    # SQLite gave 0.0 back for -0.0 and PostgreSQL -0.0, so their exports differed.
    store = open_store()
    store.add(trial(1, temperature_c=-0.0, kdd=-0.0, rmse_n=-0.0))
    (back,) = store.trials()
    signs = [math.copysign(1.0, v) for v in (back.temperature_c, back.kdd, back.rmse_n or 0.0)]
    assert signs == [1.0, 1.0, 1.0]
    assert "-0.0" not in store.export("csv") and "-0.0" not in store.export("json")
