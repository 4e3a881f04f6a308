"""The PostgreSQL trial store against a real server: concurrent writers, migrations raced
at start-up, a writer killed mid-write, the database going down under a daemon, the CLI
and the config."""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import signal
import socket
import subprocess
import sys
import textwrap
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import parse_qsl, urlsplit, urlunsplit

import psycopg
import pytest

from fcpd.cli import main
from fcpd.config import ConfigError, parse_config
from fcpd.tuner.store import (
    SCHEMA_VERSION,
    SqliteTrialStore,
    StoreError,
    StoreUnavailableError,
    open_trial_store,
)
from fcpd.tuner.store_writer import TrialWriter
from tests.pg import TcpProxy, address, closed_port, with_address
from tests.test_store import trial

ROOT = Path(__file__).resolve().parent.parent

# A farm daemon in miniature: open the store (lazily, so the first write migrates), wait
# for the common start time, write M windows of its own print, one transaction each.
WRITER = textwrap.dedent("""
    import sys, time
    from fcpd.tuner.store import Trial, open_trial_store
    url, who, m, start_at = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    store = open_trial_store(url)
    while time.time() < start_at:
        time.sleep(0.001)
    for i in range(1, m + 1 if m else 10**9):
        store.add(Trial(print_id=who, printer_id="farm-" + who, window_index=i,
                        material="LCP", nozzle_mm=0.4, temperature_c=300.0,
                        geometry="tower", reference_n=0.3, kp=20.0 + i, ki=30.0, kd=1.0,
                        kdd=0.0, rmse_n=0.03, status="ok", fcpd_version="t",
                        started_at="2026-12-13T05:00:00+00:00",
                        stats={"pad": "x" * (20000 if not m else 10)}))
        print(i, flush=True)
    print("version", store.schema_version, flush=True)
""")


def writers(url: str, n: int, m: int) -> list[subprocess.Popen[str]]:
    start_at = time.time() + 1.5  # every process has imported and is waiting by then
    return [subprocess.Popen([sys.executable, "-c", WRITER, url, f"p{k}", str(m),
                              str(start_at)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, cwd=ROOT) for k in range(n)]


def test_concurrent_writers_on_a_new_database_lose_and_duplicate_nothing(pg_url: str) -> None:
    n, m = 4, 40
    procs = writers(pg_url, n, m)
    outs = [p.communicate(timeout=60) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    # Four processes raced to migrate the empty schema: each found version 2, none failed.
    assert all(o[0].splitlines()[-1] == f"version {SCHEMA_VERSION}" for o in outs)
    with psycopg.connect(pg_url) as conn:
        rows = conn.execute("SELECT print_id, window_index FROM trials").fetchall()
        versions = conn.execute("SELECT version FROM schema_version").fetchall()
    assert len(rows) == n * m and len(set(rows)) == n * m
    assert sorted(rows) == sorted((f"p{k}", i) for k in range(n) for i in range(1, m + 1))
    assert versions == [(SCHEMA_VERSION,)]


def test_migrations_raced_at_start_up_run_once(pg_url: str) -> None:
    code = ("import sys; from fcpd.tuner.store import open_trial_store;"
            " print(open_trial_store(sys.argv[1]).schema_version)")
    procs = [subprocess.Popen([sys.executable, "-c", code, pg_url], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, cwd=ROOT) for _ in range(4)]
    outs = [p.communicate(timeout=60) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    assert {o[0].strip() for o in outs} == {str(SCHEMA_VERSION)}
    with psycopg.connect(pg_url) as conn:
        tables = conn.execute("SELECT table_name FROM information_schema.tables"
                              " WHERE table_schema = current_schema()"
                              " ORDER BY table_name").fetchall()
    assert tables == [("schema_version",), ("trials",)]


def test_a_writer_killed_mid_write_loses_no_committed_trial(pg_url: str) -> None:
    proc = writers(pg_url, 1, 0)[0]  # m = 0: write until killed
    assert proc.stdout is not None
    committed = 0
    while committed < 40:
        committed = int(proc.stdout.readline())
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # The writer ran on while the line above was read: what it reported since is still in
    # the pipe (a last line may be cut short by the kill, hence max).
    reported = max([committed] + [int(x) for x in proc.stdout.read().split() if x.isdigit()])
    trials = open_trial_store(pg_url).trials()
    # Every reported commit survived; at most one more commit had not been reported yet.
    assert reported <= len(trials) <= reported + 1
    assert [t.window_index for t in trials] == list(range(1, len(trials) + 1))


def test_a_store_that_cannot_connect_says_so_and_opening_does_not_connect() -> None:
    store = open_trial_store(f"postgresql://fcpd@127.0.0.1:{closed_port()}/x")
    assert store.location.endswith("/x")
    with pytest.raises(StoreUnavailableError, match=r"cannot connect: .*refused"):
        store.trials()
    with pytest.raises(StoreError, match="not a valid PostgreSQL URL"):
        open_trial_store("postgresql://[bad")


def test_the_password_never_appears_in_messages(pg_url: str) -> None:
    # A URL with a password in it, whichever way the test server authenticates.
    url = with_address(pg_url, "127.0.0.1", address(pg_url)[1])
    parts = urlsplit(url)
    password = parts.password or "s3cret-never-shown"
    url = url.replace(f"{parts.username}:{parts.password}@" if parts.password
                      else f"{parts.username}@", f"{parts.username}:{password}@", 1)
    store = open_trial_store(url)
    schema = dict(parse_qsl(parts.query))["options"].split("=", 1)[1]
    # With the schema the options choose: two stores of one database told apart.
    assert store.location == (f"postgresql://{parts.username}@127.0.0.1:{parts.port}/"
                              f"{parts.path.lstrip('/')} (schema {schema})")
    assert password not in store.location
    down = open_trial_store(with_address(url, "127.0.0.1", closed_port()))
    with pytest.raises(StoreUnavailableError) as info:
        down.add(trial(1))
    assert password not in str(info.value)
    store.close()


# -- the database going down under a daemon ------------------------------------------------
async def _wait_delivered(writer: TrialWriter, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while writer.pending:
        assert time.monotonic() < deadline, "the outbox was never delivered"
        await asyncio.sleep(0.02)


def test_the_database_going_down_and_back_loses_and_duplicates_nothing(
    pg_url: str, pg_server_url: str, tmp_path: Path,
) -> None:
    proxy = TcpProxy(address(pg_server_url))
    url = with_address(pg_url, "127.0.0.1", proxy.port)

    async def run() -> list[str]:
        writer = TrialWriter(open_trial_store(url), SqliteTrialStore(tmp_path / "out.sqlite"),
                             retry_s=0.05, retry_max_s=0.2)
        await writer.start()
        outcomes: list[str] = [await writer.add(trial(1))]
        proxy.cut()  # the open connection dies and new ones are refused
        outcomes += [await writer.add(trial(i)) for i in range(2, 6)]
        assert writer.pending
        await asyncio.sleep(0.3)  # a few failed retries
        proxy.restore()
        await _wait_delivered(writer)
        outcomes.append(await writer.add(trial(6)))
        assert await writer.close() == 0
        return outcomes

    try:
        outcomes = asyncio.run(run())
    finally:
        proxy.close()
    assert outcomes == ["stored", *["queued"] * 4, "stored"]
    stored = open_trial_store(pg_url).trials()
    assert [t.window_index for t in stored] == [1, 2, 3, 4, 5, 6]
    assert SqliteTrialStore(tmp_path / "out.sqlite").trials() == []


def test_a_hung_server_does_not_block_the_event_loop(tmp_path: Path, pg_url: str) -> None:
    # A server that accepts the connection and never answers: libpq waits connect_timeout.
    hang = socket.socket()
    hang.bind(("127.0.0.1", 0))
    hang.listen(8)
    url = with_address(pg_url, "127.0.0.1", hang.getsockname()[1]) + "&connect_timeout=1"

    async def run() -> tuple[float, float, str]:
        writer = TrialWriter(open_trial_store(url), SqliteTrialStore(tmp_path / "out.sqlite"),
                             retry_s=5.0)
        gaps: list[float] = []

        async def tick() -> None:
            last = time.monotonic()
            while True:
                await asyncio.sleep(0.005)
                now = time.monotonic()
                gaps.append(now - last)
                last = now

        ticker = asyncio.create_task(tick())
        t0 = time.monotonic()
        outcome = await writer.add(trial(1))
        took_s = time.monotonic() - t0
        ticker.cancel()
        await writer.close()
        return took_s, max(gaps), outcome

    try:
        took_s, gap_s, outcome = asyncio.run(run())
    finally:
        hang.close()
    assert outcome == "queued"
    assert took_s >= 0.9  # the add really waited for the server ...
    assert gap_s < 0.3  # ... and the loop kept running meanwhile
    assert len(SqliteTrialStore(tmp_path / "out.sqlite").trials()) == 1


def test_a_restarted_daemon_delivers_the_outbox_once(pg_url: str, tmp_path: Path) -> None:
    outbox = tmp_path / "out.sqlite"
    down = f"postgresql://fcpd@127.0.0.1:{closed_port()}/x"

    async def during_outage() -> None:
        writer = TrialWriter(open_trial_store(down), SqliteTrialStore(outbox), retry_s=10.0)
        assert [await writer.add(trial(i)) for i in (1, 2, 3)] == ["queued"] * 3
        # No close: as if killed; the outbox is committed per window.

    asyncio.run(during_outage())
    # Window 2 reached the database before the connection dropped (its commit was not
    # acknowledged), so the outbox holds it too: delivery must not duplicate it.
    open_trial_store(pg_url).add(trial(2))

    async def after() -> None:
        writer = TrialWriter(open_trial_store(pg_url), SqliteTrialStore(outbox), retry_s=0.05)
        await writer.start()
        await _wait_delivered(writer)
        assert await writer.close() == 0

    asyncio.run(after())
    assert [t.window_index for t in open_trial_store(pg_url).trials()] == [2, 1, 3]


def test_simulate_with_the_database_down_then_back(
    pg_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    outbox = tmp_path / "outbox.sqlite"

    def run(url: str) -> dict[str, object]:
        cfg = tmp_path / "c.toml"
        cfg.write_text(f'[store]\nurl = "{url}"\noutbox_path = "{outbox}"\n'
                       '[window]\nduration_s = 2.0\nsettle_s = 0.5\n')
        assert main(["--simulate", "--config", str(cfg), "--windows", "2", "--json",
                     "--out", str(tmp_path)]) == 0
        summary: dict[str, object] = json.loads(capsys.readouterr().out)
        return summary

    down = run(f"postgresql://fcpd@127.0.0.1:{closed_port()}/x")
    assert any("2 trial(s) wait in the outbox" in n for n in down["notes"])  # type: ignore[attr-defined]
    assert len(SqliteTrialStore(outbox).trials()) == 2
    up = run(pg_url)
    assert up["store"] == open_trial_store(pg_url).location
    stored = open_trial_store(pg_url).trials()
    assert sorted((t.print_id, t.window_index) for t in stored) == sorted(
        (Path(str(s["run_dir"])).name, i) for s in (down, up) for i in (1, 2))
    assert SqliteTrialStore(outbox).trials() == []


# -- CLI and config ---------------------------------------------------------------------
def test_trials_cli_on_postgres(pg_url: str, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "a.sqlite"
    SqliteTrialStore(src).add_many([trial(1), trial(2)])
    export = tmp_path / "x.json"
    assert main(["trials", "--store", str(src), "export", "--format", "json", "-o",
                 str(export)]) == 0
    assert main(["trials", "--store", pg_url, "import", str(export)]) == 0
    assert "imported 2 trial(s) into postgresql://" in capsys.readouterr().out
    assert main(["trials", "--store", pg_url, "list", "--last", "1"]) == 0
    out = capsys.readouterr()
    assert "w2" in out.out and "Kp=22.00" in out.out and "1 trial(s) in postgresql" in out.err
    assert main(["trials", "--store", pg_url, "export", "--format", "json"]) == 0
    assert capsys.readouterr().out == export.read_text()
    assert main(["trials", "--store", pg_url, "import", str(export)]) == 2
    assert "already in the store" in capsys.readouterr().err
    down = f"postgresql://fcpd@127.0.0.1:{closed_port()}/x"
    assert main(["trials", "--store", down, "list"]) == 2
    assert "cannot connect" in capsys.readouterr().err


def test_store_config_validation() -> None:
    cfg = parse_config('[store]\nurl = "postgresql://fcpd@db.farm:5432/fcpd"\n', "c.toml")
    assert cfg.store.url.startswith("postgresql://")
    cases = {
        '[store]\nurl = "mysql://fcpd:secret@db/fcpd"\n':
            "[store] url: must be a PostgreSQL URL starting with postgresql:// (got 'mysql'",
        '[store]\nurl = "postgresql://db/x"\npath = "/tmp/t.sqlite"\n':
            "[store] path and url: set one",
        '[store]\noutbox_path = "/tmp/o.sqlite"\n': "[store] outbox_path: only used with url",
    }
    for text, message in cases.items():
        with pytest.raises(ConfigError) as info:
            parse_config(text, "c.toml")
        assert message in str(info.value)
        assert "secret" not in str(info.value)


@contextlib.contextmanager
def read_insert_role(pg_url: str, tables: str = "SELECT, INSERT") -> Iterator[str]:
    """A login role that may only read and insert in the test's schema (a farm printer's,
    docs/store.md), or do what ``tables`` grants on its tables; yields its URL and drops
    the role afterwards."""
    role = f"fcpd_app_{uuid.uuid4().hex[:8]}"
    password = uuid.uuid4().hex
    schema = dict(parse_qsl(urlsplit(pg_url).query))["options"].split("=", 1)[1]
    with psycopg.connect(pg_url, autocommit=True) as conn:
        try:
            conn.execute(f"CREATE ROLE {role} LOGIN PASSWORD '{password}'")
        except psycopg.errors.InsufficientPrivilege:
            pytest.skip("the test server's role may not create roles (.ci/postgres-start's"
                        " may)")
        conn.execute(f"GRANT USAGE ON SCHEMA {schema} TO {role}")
        conn.execute(f"GRANT {tables} ON ALL TABLES IN SCHEMA {schema} TO {role}")
        conn.execute(f"GRANT USAGE ON ALL SEQUENCES IN SCHEMA {schema} TO {role}")
    parts = urlsplit(pg_url)
    try:
        yield urlunsplit(parts._replace(
            netloc=f"{role}:{password}@{parts.hostname}:{parts.port}"))
    finally:
        with psycopg.connect(pg_url, autocommit=True) as conn:
            conn.execute(f"REVOKE ALL ON ALL TABLES IN SCHEMA {schema} FROM {role}")
            conn.execute(f"REVOKE ALL ON ALL SEQUENCES IN SCHEMA {schema} FROM {role}")
            conn.execute(f"REVOKE ALL ON SCHEMA {schema} FROM {role}")
            conn.execute(f"DROP ROLE {role}")


def test_a_role_that_may_only_read_and_insert_runs_a_migrated_store(pg_url: str) -> None:
    # A farm's daemons need not own the schema: once it is migrated, opening the store
    # runs no DDL and writes no schema_version (it used to run CREATE TABLE IF NOT EXISTS
    # and an upsert on every connection, which such a role may not).
    owner = open_trial_store(pg_url)
    assert owner.trials() == []  # connects, so the owner migrates the schema
    owner.close()
    with read_insert_role(pg_url) as app_url:
        store = open_trial_store(app_url)
        assert store.add_many([trial(1), trial(2)])
        assert [t.window_index for t in store.trials()] == [1, 2]
        assert store.schema_version == SCHEMA_VERSION
        store.close()


def test_a_server_that_blocks_fails_the_write_as_unavailable_in_seconds(
        pg_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    # Without a lock or statement timeout a write waited as long as another session held
    # its lock: the writer's thread, and a service's stop, with it.
    from fcpd.tuner import store_pg

    monkeypatch.setattr(store_pg, "_SERVER_DEFAULTS",
                        {"statement_timeout": "5000", "lock_timeout": "300"})
    store = open_trial_store(pg_url)  # the URL's own options (search_path) are kept
    store.add(trial(1))
    with psycopg.connect(pg_url) as blocker:
        blocker.execute("LOCK TABLE trials IN ACCESS EXCLUSIVE MODE")
        started = time.monotonic()
        with pytest.raises(StoreUnavailableError, match="lock timeout"):
            store.add(trial(2))
        assert time.monotonic() - started < 5.0
    store.add(trial(2))  # reconnects once the lock is gone
    assert [t.window_index for t in store.trials()] == [1, 2]
    store.close()


def test_fcpd_s_server_timeouts_join_the_url_s_own_options(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from fcpd.tuner.store_pg import PostgresTrialStore

    def options(url: str, **kw: bool) -> str:
        return str(psycopg.conninfo.conninfo_to_dict(
            PostgresTrialStore(url, **kw)._conninfo).get("options", ""))

    monkeypatch.delenv("PGOPTIONS", raising=False)
    base = "postgresql://fcpd@127.0.0.1:5/db"
    # deadlock_timeout is not lock_timeout (a substring test took it for one).
    got = options(base + "?options=-c%20deadlock_timeout%3D2000")
    assert "lock_timeout=10000" in got and "deadlock_timeout=2000" in got
    assert "lock_timeout=10000" not in options(base + "?options=-c%20lock_timeout%3D5")
    assert "statement_timeout" not in options(base, interactive=True)
    monkeypatch.setenv("PGOPTIONS", "-c search_path=farm")
    assert "search_path=farm" in options(base)  # libpq's variable is kept, not replaced


def test_a_role_that_may_not_migrate_an_older_schema_queues_rather_than_loses(
        pg_url: str, capsys: pytest.CaptureFixture[str]) -> None:
    # A farm upgraded before its owner migrated: the printers' role may only read and
    # insert, and its first write raised a plain StoreError (the window neither stored nor
    # kept in the outbox). It is unavailable now, and names the command that migrates.
    from fcpd.tuner.store_pg import MIGRATIONS

    with psycopg.connect(pg_url, autocommit=True) as conn:
        conn.execute(MIGRATIONS[1].split(";")[0])
        conn.execute("CREATE TABLE schema_version (one BOOLEAN PRIMARY KEY DEFAULT TRUE"
                     " CHECK (one), version INTEGER NOT NULL)")
        conn.execute("INSERT INTO schema_version (version) VALUES (1)")
    with read_insert_role(pg_url) as app_url:
        store = open_trial_store(app_url)
        with pytest.raises(StoreUnavailableError,
                           match=r"schema version 1, older than this fcpd's \(2\), and this"
                                 r" role may not create or migrate it .*trials --store"
                                 r" '(.*)' migrate") as info:
            store.add(trial(1))
        store.close()
        # Reading needs no migration: list reads the old schema as it is.
        assert main(["trials", "--store", app_url, "list"]) == 0
        assert "0 trial(s)" in capsys.readouterr().err
        # The hint, followed as it says (the owner's name filled in), migrates this
        # schema: it kept the URL's options (without them it migrated a new store in
        # public, and this one stayed at version 1).
        hint = re.search(r"--store '([^']+)' migrate", str(info.value))
        assert hint is not None and "OWNER@" in hint.group(1)
        owner = urlsplit(pg_url)
        who = (owner.username or "") + (f":{owner.password}" if owner.password else "")
        assert main(["trials", "--store", hint.group(1).replace("OWNER", who, 1),
                     "migrate"]) == 0
        assert f"schema version {SCHEMA_VERSION}" in capsys.readouterr().out
        store = open_trial_store(app_url)
        assert store.add(trial(1))
        store.close()


def test_a_role_that_may_not_insert_keeps_the_windows_in_the_outbox(
        pg_url: str, tmp_path: Path) -> None:
    # Granted SELECT only: every window used to fail as bad data, kept by neither store.
    # It is unavailable now, with the grant that mends it, and delivered once granted.
    owner = open_trial_store(pg_url)
    assert owner.schema_version == SCHEMA_VERSION  # its owner's connection migrates it
    owner.close()
    with read_insert_role(pg_url, tables="SELECT") as app_url:
        store = open_trial_store(app_url)
        with pytest.raises(StoreUnavailableError,
                           match=r"this role may not insert trials .*GRANT INSERT ON trials"):
            store.add(trial(1))
        store.close()
        outbox = tmp_path / "outbox.sqlite"

        async def denied() -> None:
            writer = TrialWriter(open_trial_store(app_url), SqliteTrialStore(outbox),
                                 retry_s=10.0)
            await writer.start()
            assert writer.store.insert_denied() is None  # no connection open: not asked
            assert await asyncio.to_thread(writer.store.trials) == []  # the prior's read
            writer.check_insert()
            assert [await writer.add(trial(i)) for i in (1, 2)] == ["queued"] * 2
            await writer.close()

        from structlog.testing import capture_logs

        with capture_logs() as logs:
            asyncio.run(denied())
        # Said when the writer starts, not only at the first window (until 2026-12-21).
        (said,) = [e for e in logs if e["event"].startswith("the trial store will refuse")]
        assert said["log_level"] == "warning" and "GRANT INSERT ON trials" in said["error"]
        assert "wait in the outbox" in said["event"]
        assert [t.window_index for t in SqliteTrialStore(outbox).trials()] == [1, 2]
        role = urlsplit(app_url).username
        schema = dict(parse_qsl(urlsplit(pg_url).query))["options"].split("=", 1)[1]
        with psycopg.connect(pg_url, autocommit=True) as conn:
            # The grant the message names, and no other: the id column is an identity,
            # whose sequence needs none (docs/store.md).
            conn.execute(f"REVOKE ALL ON ALL SEQUENCES IN SCHEMA {schema} FROM {role}")
            conn.execute(f"GRANT INSERT ON trials TO {role}")

        async def granted() -> None:
            writer = TrialWriter(open_trial_store(app_url), SqliteTrialStore(outbox),
                                 retry_s=0.05)
            await writer.start()
            await _wait_delivered(writer)
            writer.check_insert()
            assert await writer.close() == 0

        with capture_logs() as logs:
            asyncio.run(granted())
        assert not [e for e in logs if e["event"].startswith("the trial store will refuse")]
    assert [t.window_index for t in open_trial_store(pg_url).trials()] == [1, 2]


def test_a_nan_temperature_is_no_match_for_the_prior(pg_url: str) -> None:
    # PostgreSQL holds a NaN in double precision (SQLite makes it NULL, an unreadable row):
    # abs(NaN - T) > tol is false, so such a trial entered every print's prior (a review).
    from fcpd.config import FcpdConfig
    from fcpd.recording import prior_selection

    store = open_trial_store(pg_url)
    store.add_many([trial(1), trial(2), trial(3)])
    with psycopg.connect(pg_url, autocommit=True) as conn:
        conn.execute("UPDATE trials SET temperature_c = 'NaN' WHERE window_index = 2")
    used, left = prior_selection(store, FcpdConfig())
    assert len(used) == 2 and left["temperature"] == 1
    store.close()


def test_insert_granted_column_by_column_is_no_refusal(pg_url: str) -> None:
    # has_table_privilege sees table grants only: a role granted INSERT on each column the
    # store writes was warned at every start, and told to make a broader grant (a review).
    from fcpd.tuner.store import INSERT_COLUMNS

    owner = open_trial_store(pg_url)
    assert owner.schema_version == SCHEMA_VERSION
    owner.close()
    with read_insert_role(pg_url, tables="SELECT") as app_url:
        role = urlsplit(app_url).username
        with psycopg.connect(pg_url, autocommit=True) as conn:
            conn.execute(f"GRANT INSERT ({', '.join(INSERT_COLUMNS)}) ON trials TO {role}")
        store = open_trial_store(app_url)
        assert store.trials() == []
        assert store.insert_denied() is None
        assert store.add(trial(1))
        store.close()


def test_an_outbox_row_another_program_broke_holds_nothing_back_and_stays(
        pg_url: str, tmp_path: Path) -> None:
    # close() re-read the outbox through the broken row, raised, and left both stores
    # open; then the row held back every later trial until fixed by hand (reviews,
    # 2026-12-21). Now the others are delivered past it, and it stays, named once.
    import sqlite3

    outbox = tmp_path / "outbox.sqlite"
    SqliteTrialStore(outbox).add_many([trial(i) for i in range(1, 6)])
    with sqlite3.connect(outbox) as db:
        db.execute("UPDATE trials SET stats_json = '[1]' WHERE window_index = 2")

    async def run() -> tuple[int, TrialWriter]:
        writer = TrialWriter(open_trial_store(pg_url), SqliteTrialStore(outbox),
                             retry_s=0.01, retry_max_s=0.05)
        await writer.start()
        await asyncio.sleep(0.3)  # the flusher delivers past the broken row
        assert not writer.pending
        assert await writer.add(trial(6)) == "stored"  # straight to the farm's store
        return await writer.close(), writer

    from structlog.testing import capture_logs

    with capture_logs() as logs:
        left, writer = asyncio.run(run())
    assert left == 1
    assert writer.outbox is not None and writer.outbox._db is None  # closed
    primary = open_trial_store(pg_url)
    assert sorted(t.window_index for t in primary.trials()) == [1, 3, 4, 5, 6]
    primary.close()
    (named,) = [e for e in logs if e["event"].startswith("an outbox row cannot be read")]
    assert named["outbox"] == str(outbox)
    assert f"{outbox}: trial id 2: its stats_json holds a JSON list" in named["error"]
    (kept,) = [e for e in logs if e["event"] == "trials left in the outbox for the next start"]
    assert kept["unreadable"] == 1 and "trial id 2" in kept["first_unreadable"]
    with sqlite3.connect(outbox) as db:
        assert db.execute("SELECT window_index FROM trials").fetchall() == [(2,)]


def test_an_outbox_whose_first_row_is_broken_no_longer_stops_the_start(
        pg_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The writer's start read the outbox's first row and raised: every start of that
    # printer failed (exit 2), until someone fixed the row (reviews, 2026-12-21).
    import sqlite3

    outbox = tmp_path / "outbox.sqlite"
    SqliteTrialStore(outbox).add(trial(1))
    with sqlite3.connect(outbox) as db:
        db.execute("UPDATE trials SET stats_json = 'null'")
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[store]\nurl = "{pg_url}"\noutbox_path = "{outbox}"\n'
                   "[window]\nduration_s = 2.0\nsettle_s = 0.5\n")
    runs = tmp_path / "runs"
    assert main(["--simulate", "--json", "--out", str(runs), "--config", str(cfg),
                 "--windows", "1", "--no-report"]) == 0
    captured = capsys.readouterr()
    notes = json.loads(captured.out)["notes"]
    (note,) = [n for n in notes if "outbox" in n]
    assert note.startswith(f"1 row(s) of the outbox {outbox} cannot be read and stay there")
    assert "its stats_json holds a JSON NoneType" in note and "wait" not in note


