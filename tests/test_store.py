"""The trial store: round trips, crash safety, schema versions, export and import."""

from __future__ import annotations

import csv
import io
import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

import pytest

from fcpd.cli import main
from fcpd.config import FcpdConfig
from fcpd.daemon import Daemon, Hal, TaskCrashError
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.recording import PrintRecorder
from fcpd.tuner.scaling import EXPONENT_GRID
from fcpd.tuner.store import (
    SCHEMA_VERSION,
    SqliteTrialStore,
    StoreError,
    Trial,
    export_trials,
    parse_trials,
)
from tests.linkkit import wait_for


def trial(i: int, **kw: object) -> Trial:
    base = Trial(
        print_id="print-a", printer_id="printer-1", window_index=i, material="LCP",
        nozzle_mm=0.4, temperature_c=300.0, geometry="tower", reference_n=0.3,
        kp=20.0 + i, ki=30.0, kd=10.0, kdd=0.0, rmse_n=0.03 + 0.001 * i, status="ok",
        fcpd_version="0.1.0", started_at="2026-12-13T05:00:00+00:00",
        stats={"samples_n": 9000, "force_max_n": 0.41},
    )
    return replace(base, **kw)  # type: ignore[arg-type]


def one_window_transfer(tmp_path: Path, store: Path, extra_toml: str = "") -> list[str]:
    """The arguments of a one-window `fcpd --simulate --transfer` at 0.3 N on ``store``
    (short windows; ``extra_toml`` appended to its config)."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[store]\npath = "{store}"\n[window]\nduration_s = 2.0\nsettle_s = 0.5\n'
                   + extra_toml)
    return ["--simulate", "--out", str(tmp_path), "--config", str(cfg), "--reference",
            "0.3", "--windows", "1", "--transfer", "--no-report"]


def same(a: Trial, b: Trial) -> bool:
    return replace(a, id=None, recorded_at="") == replace(b, id=None, recorded_at="")


def test_round_trip_and_filters(tmp_path: Path) -> None:
    store = SqliteTrialStore(tmp_path / "t.sqlite")
    written = [trial(1), trial(2, material="PETG"), trial(3, status="partial", rmse_n=None)]
    ids = store.add_many(written)
    assert len(set(ids)) == 3
    back = store.trials()
    assert all(same(a, b) for a, b in zip(written, back, strict=True))
    assert [t.window_index for t in store.trials(material="LCP")] == [1, 3]
    assert back[0].cost_norm == pytest.approx(0.031 / 0.3)
    assert back[2].cost_norm is None
    store.close()
    store.close()  # twice is fine


def test_store_is_wal_with_a_schema_version(tmp_path: Path) -> None:
    store = SqliteTrialStore(tmp_path / "t.sqlite")
    assert store.schema_version == SCHEMA_VERSION
    mode = sqlite3.connect(tmp_path / "t.sqlite").execute("PRAGMA journal_mode").fetchone()
    assert mode[0] == "wal"
    store.close()


def test_a_newer_schema_is_refused_not_overwritten(tmp_path: Path) -> None:
    path = tmp_path / "future.sqlite"
    db = sqlite3.connect(path)
    db.execute("PRAGMA user_version = 99")
    db.close()
    with pytest.raises(StoreError, match="schema version 99 is newer"):
        SqliteTrialStore(path)


def test_duplicate_window_is_refused_and_nothing_of_the_batch_is_kept(tmp_path: Path) -> None:
    store = SqliteTrialStore(tmp_path / "t.sqlite")
    store.add(trial(1))
    with pytest.raises(StoreError, match=r"nothing stored: record 2 \(print-a window 1\)"):
        store.add_many([trial(2), trial(1)])
    assert [t.window_index for t in store.trials()] == [1]


WRITER = textwrap.dedent("""
    import sys
    from tests.test_store import trial
    from fcpd.tuner.store import SqliteTrialStore
    store = SqliteTrialStore(sys.argv[1])
    i = 0
    while True:
        i += 1
        store.add(trial(i, stats={"pad": "x" * 20000}))
        print(i, flush=True)
""")


def test_a_writer_killed_mid_write_leaves_a_readable_store(tmp_path: Path) -> None:
    path = tmp_path / "crash.sqlite"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)],
                            stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parent.parent)
    assert proc.stdout is not None
    committed = 0
    while committed < 40:
        committed = int(proc.stdout.readline())
    proc.send_signal(signal.SIGKILL)  # in the middle of the next writes
    proc.wait()
    store = SqliteTrialStore(path)
    trials = store.trials()
    # Every trial the writer saw committed is there; at most the one in flight is lost.
    assert len(trials) >= committed
    assert [t.window_index for t in trials] == list(range(1, len(trials) + 1))
    ok = sqlite3.connect(path).execute("PRAGMA integrity_check").fetchone()[0]
    assert ok == "ok"


@pytest.mark.parametrize("fmt", ["csv", "json"])
def test_export_then_import_gives_the_same_trials(tmp_path: Path, fmt: str) -> None:
    src = SqliteTrialStore(tmp_path / "a.sqlite")
    src.add_many([trial(1), trial(2, status="aborted", abort_reason="over-force"),
                  trial(3, status="partial", rmse_n=None)])
    text = export_trials(src.trials(), fmt)  # type: ignore[arg-type]
    dst = SqliteTrialStore(tmp_path / "b.sqlite")
    dst.add_many(parse_trials(text, f"export.{fmt}"))
    assert all(same(a, b) for a, b in zip(src.trials(), dst.trials(), strict=True))


def test_a_bad_import_names_record_and_field_and_stores_nothing(tmp_path: Path) -> None:
    good = json.loads(export_trials([trial(1), trial(2)], "json"))
    bad = dict(good[1], kp="fast", status="great")
    text = json.dumps([good[0], bad])
    with pytest.raises(StoreError) as info:
        parse_trials(text, "farm.json")
    msg = str(info.value)
    assert msg.startswith("farm.json: 1 invalid record(s), nothing imported")
    assert "record 2: kp: not a number ('fast')" in msg


def test_simulated_print_stores_one_trial_per_window(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    store_path = tmp_path / "trials.sqlite"
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[store]\npath = "{store_path}"\nprinter_id = "bench-1"\n'
                   '[context]\nmaterial = "PETG"\n[tuner]\ninitial = "manual"\n')
    assert main(["--simulate", "--config", str(cfg), "--windows", "3", "--json",
                 "--out", str(tmp_path)]) == 0
    summary = json.loads(capsys.readouterr().out)
    trials = SqliteTrialStore(store_path).trials()
    ok = [t for t in trials if t.status == "ok"]
    assert [t.window_index for t in ok] == [1, 2, 3]
    assert {t.material for t in trials} == {"PETG"}
    assert {t.printer_id for t in trials} == {"bench-1"}
    assert {t.print_id for t in trials} == {Path(summary["run_dir"]).name}
    assert ok[0].rmse_n == summary["initial_rmse_n"]


def test_an_aborted_window_is_stored_with_why(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    # The guard's reason used to be dropped on the way to the store (abort_reason '').
    store_path = tmp_path / "trials.sqlite"
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[store]\npath = "{store_path}"\n'
                   "[guard]\nsoft_limit_factor = 1.05\noscillation_rms_factor = 0.05\n"
                   # No settle time: an abort comes after some scored samples.
                   "[window]\nduration_s = 2.0\nsettle_s = 0.0\n")
    assert main(["--simulate", "--config", str(cfg), "--windows", "3", "--json",
                 "--no-report", "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    aborted = [t for t in SqliteTrialStore(store_path).trials() if t.status == "aborted"]
    assert aborted, "the tight guard aborts windows"
    assert all(t.abort_reason in ("soft_force_limit", "oscillation") for t in aborted)
    assert all(isinstance(t.stats.get("abort_force_n"), float) for t in aborted)
    # Its RMSE before the abort is not its cost: null, as docs/store.md says (an abort
    # after the settle time stored the part's RMSE until 2026-12-20).
    assert all(t.rmse_n is None for t in aborted)


def test_a_window_is_committed_before_the_tuner_fits_the_next(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # "kill -9 loses at most the window in progress": the finished window must be in the
    # store while the next proposal is being fitted, not only after it.
    from fcpd.tuner.bo import Tuner

    store_path = tmp_path / "trials.sqlite"
    seen: list[int] = []
    ask = Tuner.ask

    def counting_ask(self: Tuner) -> object:
        if store_path.exists():
            with sqlite3.connect(store_path) as db:
                seen.append(int(db.execute("SELECT count(*) FROM trials").fetchone()[0]))
        return ask(self)

    monkeypatch.setattr(Tuner, "ask", counting_ask)
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[store]\npath = "{store_path}"\n[tuner]\ninitial = "manual"\n')
    assert main(["--simulate", "--config", str(cfg), "--windows", "3", "--json",
                 "--no-report", "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    # The first ask picks window 1's gains; each later one follows a finished window.
    assert seen[-2:] == [1, 2]


def test_trials_cli_list_export_import(tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    a, b = tmp_path / "a.sqlite", tmp_path / "b.sqlite"
    SqliteTrialStore(a).add_many([trial(1), trial(2)])
    assert main(["trials", "--store", str(a), "list"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2 and "Kp=21.00" in out[0]
    export = tmp_path / "x.csv"
    assert main(["trials", "--store", str(a), "export", "--format", "csv", "-o",
                 str(export)]) == 0
    assert main(["trials", "--store", str(b), "import", str(export)]) == 0
    assert "imported 2 trial(s)" in capsys.readouterr().out
    broken = tmp_path / "broken.csv"
    broken.write_text(export.read_text().replace("tower", "tower", 1).replace(",ok,", ",fine,"))
    assert main(["trials", "--store", str(b), "import", str(broken)]) == 2
    assert "status: must be one of ok, aborted, partial" in capsys.readouterr().err
    assert len(SqliteTrialStore(b).trials()) == 2  # nothing more was added
    assert main(["trials", "--store", str(tmp_path / "none.sqlite"), "list"]) == 2


def test_trials_list_keeps_each_trial_on_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    store = tmp_path / "s.sqlite"
    SqliteTrialStore(store).add_many([trial(1, material="LCP\nblue"), trial(2)])
    assert main(["trials", "--store", str(store), "list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and "LCP\\nblue/tower" in lines[0]


def test_simulate_transfer_warm_starts_from_earlier_prints_in_the_store(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    store = tmp_path / "farm.sqlite"
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[store]\npath = "{store}"\n[window]\nduration_s = 2.0\nsettle_s = 0.5\n')
    common = ["--simulate", "--config", str(cfg), "--json", "--out", str(tmp_path)]
    for ref in ("0.2", "0.4"):
        assert main([*common, "--reference", ref, "--windows", "6"]) == 0
    capsys.readouterr()
    assert main([*common, "--reference", "0.3", "--windows", "2", "--transfer"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["transfer_prior_trials"] == 12
    assert s["transfer_prior_outside_box"] == 0
    assert s["transfer_references_n"] == [0.2, 0.4]
    # What the guard made of the earlier prints, and the search's trust region.
    assert s["transfer_guard"] == "rank"
    assert 0.0 <= s["transfer_prior_weight"] <= 1.0
    assert s["transfer_prior_dropped_at_window"] is None
    assert s["transfer_trust_radius"] == 0.2
    # The gain scaling's exponent is on the grid (fcpd.tuner.scaling).
    assert s["transfer_gain_exponent"] in EXPONENT_GRID
    # The first controller is the model's zero-shot choice, not the manual gains.
    assert s["initial_gains"] != {"kp": 50.0, "ki": 50.0, "kd": 0.0, "kdd": 0.0}
    # Every trial says it came from a simulation.
    assert {t.stats["source"] for t in SqliteTrialStore(store).trials()} == {"simulated"}


def test_a_printer_learns_from_real_prints_and_a_simulation_from_simulated_ones(
        tmp_path: Path) -> None:
    # A store a laptop's `fcpd --simulate` and the printer's `fcpd run` share: the
    # simulated plant's trials must not warm-start the real printer (found by review:
    # `fcpd run` took 15 trials of simulated prints as its prior, and said nothing).
    from fcpd.recording import prior_selection

    store = SqliteTrialStore(tmp_path / "t.sqlite")
    store.add_many([trial(1, stats={"source": "printer"}), trial(2, stats={"source": "printer"}),
                    trial(3, stats={"source": "simulated"}),
                    trial(4, stats={}),  # stored before sources were: counts for either
                    # ... unless its print id names a simulation (fcpd --simulate's folders)
                    trial(5, stats={}, print_id="20261219T080000Z-sim-0.3N-seed1")])
    cfg = FcpdConfig()
    used, left = prior_selection(store, cfg, "printer")
    assert [p.gains.kp for p in used] == [21.0, 22.0, 24.0] and left["other_source"] == 2
    used, left = prior_selection(store, cfg, "simulated")
    assert [p.gains.kp for p in used] == [23.0, 24.0, 25.0] and left["other_source"] == 2
    store.close()


def test_transfer_leaves_out_earlier_trials_outside_this_box_and_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    store = tmp_path / "farm.sqlite"
    wide, narrow = tmp_path / "wide.toml", tmp_path / "narrow.toml"
    common = f'[store]\npath = "{store}"\n[window]\nduration_s = 2.0\nsettle_s = 0.5\n'
    wide.write_text(common)
    # A printer whose box stops at Kp = 40: the earlier print's manual Kp = 50 lies outside.
    narrow.write_text(common + "[tuner.bounds]\nkp = [0.0, 40.0]\n"
                      "[tuner.manual_gains]\nkp = 40.0\nki = 40.0\nkd = 0.0\nkdd = 0.0\n")
    args = ["--simulate", "--json", "--out", str(tmp_path)]
    assert main([*args, "--config", str(wide), "--reference", "0.2", "--windows", "4"]) == 0
    capsys.readouterr()
    assert main([*args, "--config", str(narrow), "--reference", "0.3", "--windows", "1",
                 "--transfer"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["transfer_prior_outside_box"] >= 1
    assert s["transfer_prior_trials"] + s["transfer_prior_outside_box"] == 4
    assert s["transfer_references_n"] == ([0.2] if s["transfer_prior_trials"] else [])
    # The text summary says it too.
    assert main(["--simulate", "--out", str(tmp_path), "--config", str(narrow),
                 "--reference", "0.3", "--windows", "1", "--transfer"]) == 0
    assert "earlier trials left out: their gains lie outside [tuner.bounds]" in (
        capsys.readouterr().out)


def test_transfer_says_which_trials_of_this_context_it_left_out_and_why(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The summary named only trials outside the box: aborted ones, other temperatures
    # and the cap went unmentioned, and the warning said "no earlier trials" for a store
    # full of aborted ones.
    store = tmp_path / "farm.sqlite"
    SqliteTrialStore(store).add_many(
        [trial(i, reference_n=0.2, print_id="p2") for i in range(1, 5)]
        + [trial(i, reference_n=0.4, print_id="p4") for i in range(1, 4)]
        + [trial(i, reference_n=0.2, print_id="pa", status="aborted",
                 abort_reason="oscillation", rmse_n=None) for i in range(1, 3)]
        + [trial(i, reference_n=0.2, print_id="pt", temperature_c=310.0)
           for i in range(1, 4)]
        + [trial(i, reference_n=0.2, print_id="pp", stats={"source": "printer"})
           for i in range(1, 2)])
    args = one_window_transfer(tmp_path, store, "[tuner]\ntransfer_max_prior = 5\n")
    assert main([*args, "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["transfer_prior_left_out"] == {"not_ok": 2, "temperature": 3, "other_source": 1}
    assert s["transfer_prior_trials"] == 5 and s["transfer_prior_capped_from"] == 7
    assert main(args) == 0
    out = capsys.readouterr().out
    assert ("6 earlier trials of this context left out: 1 from a real printer,"
            " 2 aborted or partial, 3 at another temperature") in out
    # (This run's store also holds the first run's window, so the count is 8 now.)
    assert re.search(r"5 earlier trials \(F_r = [\d., ]+ N\), the nearest in F_r of 8"
                     r" \(transfer_max_prior\)", out)


def test_transfer_without_earlier_trials_tunes_as_usual(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[store]\npath = "{tmp_path / "empty.sqlite"}"\n'
                   '[tuner]\ninitial = "manual"\n')
    assert main(["--simulate", "--config", str(cfg), "--json", "--windows", "1",
                 "--transfer", "--out", str(tmp_path)]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["transfer_prior_trials"] == 0
    assert "transfer_guard" not in s
    assert s["initial_gains"] == {"kp": 50.0, "ki": 50.0, "kd": 0.0, "kdd": 0.0}


def test_transfer_that_finds_no_trial_of_its_context_says_so_and_names_what_is_there(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A material spelt "lcp" against the store's "LCP" gave a summary like a print without
    # --transfer: no Transfer line, and nothing recorded that transfer was asked for.
    store = tmp_path / "farm.sqlite"
    SqliteTrialStore(store).add_many(
        [trial(i, reference_n=0.2, print_id="p2") for i in range(1, 4)]
        + [trial(1, print_id="pg", material="PETG", nozzle_mm=0.6)])
    args = one_window_transfer(tmp_path, store, '[context]\nmaterial = "lcp"\n')
    assert main([*args, "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["transfer"] is True and s["transfer_prior_trials"] == 0
    assert s["transfer_context"]["material"] == "lcp"
    assert s["transfer_other_contexts"] == [
        {"material": "LCP", "nozzle_mm": 0.4, "geometry": "tower", "trials": 3},
        {"material": "PETG", "nozzle_mm": 0.6, "geometry": "tower", "trials": 1}]
    # The first run's window, under "lcp", is in the store now: the next run finds it.
    assert main([*args, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["transfer_prior_trials"] == 1
    args = one_window_transfer(tmp_path, store, '[context]\nmaterial = "pla"\n')
    assert main(args) == 0
    out = capsys.readouterr().out
    assert ("Transfer             no earlier trials of pla, 0.4 mm nozzle, tower: tuned"
            " without transfer (the context must match exactly, the material's case"
            " included)\n                     the store holds: LCP / 0.4 mm / tower: 3;"
            " lcp / 0.4 mm / tower: 2; PETG / 0.6 mm / tower: 1\n") in out
    # Without --transfer nothing of this is said.
    assert main(["--simulate", "--out", str(tmp_path), "--config", str(tmp_path / "c.toml"),
                 "--windows", "1", "--no-report", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["transfer"] is False and s["transfer_other_contexts"] == []


def test_transfer_with_the_store_off_reads_it_and_does_not_claim_to_store(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    store = tmp_path / "farm.sqlite"
    SqliteTrialStore(store).add_many([trial(i, reference_n=0.2) for i in range(1, 4)])
    args = one_window_transfer(tmp_path, store, "")
    (tmp_path / "c.toml").write_text((tmp_path / "c.toml").read_text().replace(
        "[store]\n", "[store]\nenabled = false\n"))
    assert main([*args, "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["transfer_prior_trials"] == 3
    assert s["store"] is None and s["transfer_store"] == str(store)
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "Trials stored in" not in out
    assert f"Trials read from     {store}  (for transfer; [store] enabled = false" in out
    assert len(SqliteTrialStore(store).trials()) == 3


def test_import_rejects_what_json_would_coerce(tmp_path: Path) -> None:
    good = json.loads(export_trials([trial(1)], "json"))[0]
    cases = {
        "kp": (True, "kp: not a number (True)"),
        "material": (None, "material: must be a non-empty string (got None)"),
        "window_index": (2.9, "window_index: not an integer (2.9)"),
        "stats": ([1], "stats: must be an object (got list)"),
        "rmse_n": (None, "rmse_n: an ok trial needs its RMSE"),
    }
    for fieldname, (value, message) in cases.items():
        with pytest.raises(StoreError, match=re.escape(message)):
            parse_trials(json.dumps([dict(good, **{fieldname: value})]), "x.json")
    no_rmse = {k: v for k, v in good.items() if k != "rmse_n"}
    with pytest.raises(StoreError, match="missing field"):
        parse_trials(json.dumps([no_rmse]), "x.json")
    with pytest.raises(StoreError, match="no trials found"):
        parse_trials("[]", "x.json")


def test_a_new_store_opened_by_several_processes_at_once_is_migrated_once(
    tmp_path: Path,
) -> None:
    path = tmp_path / "shared.sqlite"
    code = ("import sys; from fcpd.tuner.store import SqliteTrialStore;"
            " SqliteTrialStore(sys.argv[1])")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(path)],
                              stderr=subprocess.PIPE, text=True) for _ in range(4)]
    errors = [p.communicate()[1] for p in procs]
    assert all(p.returncode == 0 for p in procs), errors
    assert SqliteTrialStore(path).schema_version == SCHEMA_VERSION


def test_a_migration_committed_between_the_version_and_the_tables_is_not_seen_half(
    tmp_path: Path,
) -> None:
    # The version and the table list were read apart: another process's migration
    # committing between them showed version 0 with a trials table, "not an fcpd trial
    # store" (4 processes opening one new store, a slow CI host). The other process here
    # commits just as the table list is read.
    store = SqliteTrialStore(tmp_path / "own.sqlite")
    fresh = tmp_path / "fresh.sqlite"
    store._db.close()
    store._db = sqlite3.connect(fresh, isolation_level=None)
    store._db.execute("PRAGMA journal_mode = WAL")
    other = sqlite3.connect(fresh, isolation_level=None)
    committed: list[str] = []

    def between(statement: str) -> None:
        if "sqlite_master" in statement and not committed:
            committed.append(statement)
            other.execute("BEGIN IMMEDIATE")
            other.execute("CREATE TABLE trials (id INTEGER PRIMARY KEY)")
            other.execute("PRAGMA user_version = 1")
            other.execute("COMMIT")

    store._db.set_trace_callback(between)
    assert store._check_version() == 0  # the store as it was before the other's commit
    store._db.set_trace_callback(None)
    assert committed and store._check_version() == 1  # and as it is after
    other.close()
    store._db.close()


def test_the_switch_to_wal_is_retried_while_another_process_holds_the_file() -> None:
    # The switch failed at once with "database is locked" (the busy handler does not wait
    # there), so one of four processes opening a new store failed, now and then.
    from fcpd.tuner.store import wal_mode

    class Locked:
        def __init__(self, failures: int, message: str = "database is locked") -> None:
            self.failures, self.message, self.calls = failures, message, 0

        def execute(self, sql: str) -> None:
            self.calls += 1
            if self.calls <= self.failures:
                raise sqlite3.OperationalError(self.message)

    db = Locked(3)
    wal_mode(db)
    assert db.calls == 4
    with pytest.raises(sqlite3.OperationalError, match="locked"):
        wal_mode(Locked(10**6), timeout_s=0.05)
    with pytest.raises(sqlite3.OperationalError, match="disk I/O error"):
        wal_mode(Locked(1, "disk I/O error"))


def test_the_store_refuses_an_infinite_cost_and_an_ok_trial_without_one(tmp_path: Path) -> None:
    store = SqliteTrialStore(tmp_path / "t.sqlite")
    with pytest.raises(StoreError, match=r"record 1 .*rmse_n must be a finite"):
        store.add(trial(1, rmse_n=float("inf")))
    with pytest.raises(StoreError, match="an ok trial needs its rmse_n"):
        store.add(trial(1, rmse_n=None))
    assert store.trials() == []


def test_the_store_refuses_a_cost_whose_ratio_to_the_reference_is_not_finite(
        tmp_path: Path) -> None:
    # Finite each, but RMSE / F_r overflowed: stored with cost_norm Infinity, the trial
    # made every later print with transfer refuse its whole prior and stop (a review).
    store = SqliteTrialStore(tmp_path / "t.sqlite")
    store.add(trial(1))
    with pytest.raises(StoreError, match=r"record 1 .*rmse_n / reference_n.*not finite"):
        store.add(trial(2, rmse_n=1e308, reference_n=0.001))
    with pytest.raises(StoreError, match=r"record 1 .*reference_n must be a force > 0"):
        store.add(trial(2, reference_n=0.0))
    assert [t.window_index for t in store.trials()] == [1]


@pytest.mark.parametrize(("update", "reason"), [
    ("rmse_n = 1e308, reference_n = 1e-300, cost_norm = 9e999", "no_cost"),
    # SQLite keeps an Inf in a REAL column: the Tuner refused the whole prior for it, and
    # every print of that context, the service's included, stopped at start-up with a
    # traceback (a review, 2026-12-21).
    ("kd = 9e999", "bad_gains"),
])
def test_the_prior_leaves_out_a_stored_trial_the_tuner_cannot_use(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], update: str, reason: str) -> None:
    # A store written by another version or tool may hold one: the print goes on with the
    # rest of the prior instead of stopping.
    path = tmp_path / "farm.sqlite"
    SqliteTrialStore(path).add_many([trial(i, reference_n=0.2) for i in range(1, 4)])
    with sqlite3.connect(path) as db:
        db.execute(f"UPDATE trials SET {update} WHERE window_index = 2")
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[store]\npath = "{path}"\n[context]\nmaterial = "LCP"\n'
                   'geometry = "tower"\nnozzle_mm = 0.4\ntemperature_c = 300.0\n'
                   "[window]\nduration_s = 2.0\nsettle_s = 0.5\n")
    assert main(["--simulate", "--json", "--out", str(tmp_path), "--config", str(cfg),
                 "--reference", "0.3", "--windows", "1", "--transfer", "--no-report"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["transfer_prior_trials"] == 2
    assert s["transfer_prior_left_out"] == {reason: 1}


def test_a_store_this_user_cannot_write_stops_a_print_before_it_starts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    # SQLite opens a file it may not write read-only, without a word; the print then ran
    # to its end with every window failing to be stored (a review, 2026-12-21). The file
    # is opened as SQLite would open it for a user without write access (root writes any
    # file, so permissions cannot show it here).
    path = tmp_path / "trials.sqlite"
    SqliteTrialStore(path).add(trial(1))
    connect = sqlite3.connect

    def read_only(database: str, *args: Any, **kw: Any) -> sqlite3.Connection:
        if Path(database) == path:
            kw["uri"] = True
            return cast(sqlite3.Connection, connect(f"{path.as_uri()}?mode=ro", *args, **kw))
        return cast(sqlite3.Connection, connect(database, *args, **kw))

    monkeypatch.setattr(sqlite3, "connect", read_only)
    with pytest.raises(StoreError, match=r"cannot write the trial store \(attempt to write"
                       r" a readonly database\): give this user write access"):
        SqliteTrialStore(path)
    assert "cannot write the trial store" in _refused_print(tmp_path, path, capsys)
    monkeypatch.undo()
    assert [t.window_index for t in SqliteTrialStore(path).trials()] == [1]


def test_opening_a_store_does_not_wait_for_a_writer(tmp_path: Path) -> None:
    # The write check is skipped while another process holds the write lock: a daemon
    # starting during a long import starts at once, as before.
    path = tmp_path / "trials.sqlite"
    SqliteTrialStore(path).add(trial(1))
    with sqlite3.connect(path, isolation_level=None) as other:
        other.execute("BEGIN IMMEDIATE")
        t0 = time.monotonic()
        store = SqliteTrialStore(path)
        assert time.monotonic() - t0 < 2.0
        other.execute("ROLLBACK")
    store.add(trial(2))
    assert len(store.trials()) == 2


# -- bad input and damaged stores (found by review, 2026-12-20) -------------------------
def exported(tmp_path: Path, trials: list[Trial], fmt: str = "csv") -> Path:
    store = SqliteTrialStore(tmp_path / "src.sqlite")
    store.add_many(trials)
    out = tmp_path / f"x.{fmt}"
    assert main(["trials", "--store", str(store.path), "export", "--format", fmt,
                 "-o", str(out)]) == 0
    store.close()
    return out


def test_a_csv_cut_short_is_refused_naming_the_record(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = exported(tmp_path, [trial(1), trial(2)]).read_text(encoding="utf-8")
    # Cut inside record 2's started_at: the fields after it are missing altogether.
    cut = text[: text.rindex("2026-12-13T05:00:00") + 10]
    (tmp_path / "cut.csv").write_text(cut, encoding="utf-8")
    dest = tmp_path / "dest.sqlite"
    assert main(["trials", "--store", str(dest), "import", str(tmp_path / "cut.csv")]) == 2
    err = capsys.readouterr().err
    assert ("record 2: has 17 of the header's 20 fields (no abort_reason, recorded_at,"
            " stats): cut short?") in err
    assert SqliteTrialStore(dest).trials() == []


def test_a_long_row_a_json_object_and_a_repeated_window_are_named(tmp_path: Path) -> None:
    text = export_trials([trial(1), trial(2)], "csv")
    lines = text.splitlines()
    with pytest.raises(StoreError, match="record 1: has more fields than the header's 20"):
        parse_trials("\n".join([lines[0], lines[1] + ",x", lines[2]]) + "\n", "f.csv")
    one = json.dumps(json.loads(export_trials([trial(1)], "json"))[0], indent=2)
    with pytest.raises(StoreError, match=r"f\.json: expected a JSON list of trials, got one"):
        parse_trials(one, "f.json")
    twice = export_trials([trial(1), trial(2), replace(trial(1), kp=33.0)], "json")
    with pytest.raises(StoreError, match=r"record 3: the same window as record 1 \(print-a"
                                         r" window 1 of printer-1\)"):
        parse_trials(twice, "f.json")


def test_what_postgresql_would_refuse_is_refused_by_every_backend(tmp_path: Path) -> None:
    # A window index past PostgreSQL's INTEGER and a lone surrogate used to escape
    # add_many as OverflowError / UnicodeEncodeError with its transaction left open, so
    # the next good window could not be stored either; a NUL the outbox took blocked it.
    store = SqliteTrialStore(tmp_path / "t.sqlite")
    for bad, what in [(replace(trial(1), window_index=2**31), "window_index: must be"),
                      (replace(trial(1), window_index=0), "window_index: must be"),
                      (replace(trial(1), material="LCP\ud800"), "material: not valid Unicode"),
                      (replace(trial(1), geometry="tow\x00er"), "geometry: contains a NUL"),
                      (replace(trial(1), stats={"note": "a\x00"}), "stats: contains a NUL")]:
        with pytest.raises(StoreError, match=what):
            store.add_many([trial(5), bad])
        assert store.trials() == []
    store.add(trial(2))  # the store is not left locked or mid-transaction
    assert [t.window_index for t in store.trials()] == [2]
    with pytest.raises(StoreError, match=r"f.json: 1 invalid record\(s\)[\s\S]*record 1:"
                                         " window_index: must be"):
        parse_trials(export_trials([trial(1)], "json").replace('"window_index": 1',
                                                               '"window_index": 9e18'), "f.json")


def test_an_export_round_trips_big_stats_and_carriage_returns(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    t = trial(1, stats={"pad": "x" * 200_000}, status="aborted",
              abort_reason="line1\r\nline2\rend", rmse_n=None)
    for fmt in ("csv", "json"):
        dest = tmp_path / f"{fmt}.sqlite"
        assert main(["trials", "--store", str(dest), "import",
                     str(exported(tmp_path, [t], fmt))]) == 0
        back = SqliteTrialStore(dest).trials()
        assert len(back) == 1 and same(back[0], t), fmt
        (tmp_path / "src.sqlite").unlink()
    capsys.readouterr()


def test_a_bare_carriage_return_in_a_text_survives_a_csv_round_trip(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # csv quoted a field only for the "\n" of the row terminator, so a bare "\r" (no
    # "\n" beside it) went out unquoted and the import read it as the end of a row: the
    # store's own export did not import back (found by review).
    t = trial(1, material="LCP\rblend", status="aborted", abort_reason="guard\rtrip",
              rmse_n=None)
    src = exported(tmp_path, [t])
    dest = tmp_path / "back.sqlite"
    assert main(["trials", "--store", str(dest), "import", str(src)]) == 0
    back = SqliteTrialStore(dest).trials()
    assert len(back) == 1 and same(back[0], t)
    capsys.readouterr()


def test_a_key_given_twice_in_a_json_record_or_its_stats_is_refused() -> None:
    # json keeps the last of two values silently: Kp 7 was stored from
    # {"kp": 50, "kp": 7}; a CSV header naming a column twice was already refused.
    good = json.loads(export_trials([trial(1)], "json"))[0]
    whole = json.dumps([good])
    twice_kp = whole.replace('"kp": 21.0', '"kp": 50.0, "kp": 7.0')
    assert twice_kp != whole
    with pytest.raises(StoreError, match=re.escape("record 1: kp: given more than once")):
        parse_trials(twice_kp, "x.json")
    twice_stat = whole.replace('"force_max_n": 0.41', '"force_max_n": 9.0, "force_max_n": 0.5')
    assert twice_stat != whole
    with pytest.raises(StoreError, match=re.escape("stats.force_max_n: given more than once")):
        parse_trials(twice_stat, "x.json")
    # The same inside a CSV file's stats column.
    csv_text = export_trials([trial(1)], "csv").replace(
        '""force_max_n"": 0.41', '""force_max_n"": 9.0, ""force_max_n"": 0.5')
    with pytest.raises(StoreError, match=re.escape("stats.force_max_n: given more than once")):
        parse_trials(csv_text, "x.csv")
    # One of each is what the export wrote, and imports.
    assert len(parse_trials(whole, "x.json")) == 1


def test_blank_lines_before_a_csv_header_are_skipped() -> None:
    # The first blank line was taken for an empty header, and every record was then
    # refused with "has more fields than the header's 0".
    text = export_trials([trial(1), trial(2)], "csv")
    for lead in ("\n", "\r\n", "\n\n"):
        assert [t.window_index for t in parse_trials(lead + text, "x.csv")] == [1, 2]


def test_a_failed_import_leaves_no_store_behind(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dest = tmp_path / "new" / "trials.sqlite"
    assert main(["trials", "--store", str(dest), "import", str(tmp_path / "nope.csv")]) == 2
    assert "nope.csv: cannot read" in capsys.readouterr().err
    assert not dest.exists()
    (tmp_path / "latin1.csv").write_bytes(b"print_id\n\xe9\n")
    assert main(["trials", "--store", str(dest), "import", str(tmp_path / "latin1.csv")]) == 2
    assert "latin1.csv: not UTF-8 text" in capsys.readouterr().err
    assert not dest.exists()


def test_an_import_file_with_a_bad_record_leaves_no_store_behind(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The file was checked only once the store was open: a fresh state directory got an
    # empty trials.sqlite from an import that added nothing.
    from fcpd.tuner.store import default_store_path

    bad = tmp_path / "bad.json"
    bad.write_text(export_trials([replace(trial(1), kp=-1.0)], "json"))
    assert main(["trials", "import", str(bad)]) == 2
    assert "record 1: kp: must be >= 0" in capsys.readouterr().err
    assert not default_store_path().exists()


def test_trials_takes_the_store_after_the_action_too(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # `fcpd trials list --store X` failed with a bare "unrecognized arguments".
    path = tmp_path / "t.sqlite"
    SqliteTrialStore(path).add_many([trial(1), trial(2)])
    assert main(["trials", "list", "--store", str(path), "--last", "1"]) == 0
    captured = capsys.readouterr()
    assert len(captured.out.splitlines()) == 1 and str(path) in captured.err
    export = tmp_path / "x.json"
    assert main(["trials", "export", "--format", "json", "--store", str(path),
                 "-o", str(export)]) == 0
    dest = tmp_path / "dest.sqlite"
    assert main(["trials", "import", str(export), "--store", str(dest)]) == 0
    assert len(SqliteTrialStore(dest).trials()) == 2
    cfg = tmp_path / "fcpd.toml"
    cfg.write_text(f'[store]\npath = "{path}"\n')
    assert main(["trials", "list", "--config", str(cfg)]) == 0
    capsys.readouterr()
    # Named twice, once on each side of the action: refused, not silently one of them.
    with pytest.raises(SystemExit) as info:
        main(["trials", "--config", str(cfg), "list", "--store", str(dest)])
    assert info.value.code == 2
    assert "--store: not allowed with argument --config" in capsys.readouterr().err


def test_a_damaged_store_is_a_clear_error(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "t.sqlite"
    store = SqliteTrialStore(path)
    store.add_many([trial(i, stats={"pad": "x" * 3000}) for i in range(1, 200)])
    store.close()
    size = path.stat().st_size
    with path.open("r+b") as f:  # scribble over a data page near the end
        f.seek(size - 4096 * 3)
        f.write(b"\xff" * 4096)
    assert main(["trials", "--store", str(path), "list"]) == 2
    assert f"{path}: cannot read the trials" in capsys.readouterr().err


def _refused_print(tmp_path: Path, store: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """A one-window print on ``store`` that must stop before it starts (exit 2, no run
    folder, no traceback); what it said."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[store]\npath = "{store}"\n')
    runs = tmp_path / "runs"
    assert main(["--simulate", "--config", str(cfg), "--windows", "1", "--no-report",
                 "--out", str(runs)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert not runs.exists() or not any(runs.iterdir())
    return err


def test_a_store_that_cannot_be_opened_stops_a_print_before_it_starts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "trials.sqlite"
    with sqlite3.connect(path) as db:
        db.execute("PRAGMA user_version = 99")
    err = _refused_print(tmp_path, path, capsys)
    assert "fcpd: cannot open the trial store" in err and "schema version 99" in err


def test_trials_list_into_a_closed_pipe_is_quiet(tmp_path: Path) -> None:
    path = tmp_path / "t.sqlite"
    SqliteTrialStore(path).add_many([trial(i) for i in range(1, 3000)])
    proc = subprocess.run(f"{sys.executable} -m fcpd trials --store {path} list | head -1",
                          shell=True, capture_output=True, text=True, check=True)
    assert proc.stdout.count("\n") == 1
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr


def test_trials_finds_the_store_a_daemon_config_names(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    store = tmp_path / "farm" / "trials.sqlite"
    store.parent.mkdir()
    SqliteTrialStore(store).add_many([trial(1), trial(2)])
    cfg = tmp_path / "fcpd.toml"
    cfg.write_text(f'[store]\npath = "{store}"\n')
    assert main(["trials", "--config", str(cfg), "list"]) == 0
    captured = capsys.readouterr()
    assert len(captured.out.splitlines()) == 2 and str(store) in captured.err
    cfg.write_text("[store]\nbogus = 1\n")
    assert main(["trials", "--config", str(cfg), "list"]) == 2
    assert "bogus" in capsys.readouterr().err


async def recorded_daemon(cfg: FcpdConfig, tmp_path: Path, max_windows: int
                          ) -> tuple[PrintRecorder, SimulatedPrinter, Daemon]:
    """A daemon on virtual time whose windows go to a recorder (run folder and store)."""
    rec = await PrintRecorder.open(cfg, tmp_path / "runs", "x", transfer=False)
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
    daemon = Daemon(cfg, hal, virtual_time=True, max_windows=max_windows, seed=1,
                    on_window=rec.on_window, on_record=rec.on_record)
    return rec, printer, daemon


def test_a_crash_while_a_window_is_being_committed_still_commits_it_and_closes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # On virtual time the tuner task waits for the commit; a crash of another task then
    # cancelled it, the commit with it, and the recorder's close raised CancelledError
    # instead of closing the store.
    import asyncio
    import time

    path = tmp_path / "trials.sqlite"
    real_add = SqliteTrialStore.add

    def slow_add(self: SqliteTrialStore, t: Trial) -> int:
        time.sleep(0.3)
        return real_add(self, t)

    monkeypatch.setattr(SqliteTrialStore, "add", slow_add)
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 1.0, "settle_s": 0.2},
                                       "store": {"path": str(path)}})

    async def main() -> None:
        rec, printer, daemon = await recorded_daemon(cfg, tmp_path, max_windows=3)

        async def boom() -> None:
            while not rec._storing:  # noqa: ASYNC110 - a test polling internal state
                await asyncio.sleep(0)
            await asyncio.sleep(0.05)
            raise RuntimeError("status server died")

        daemon.add_task("boom", boom())
        with pytest.raises(TaskCrashError):
            await daemon.run()
        await rec.close()  # returns: the commit finished, the store closed
        printer.close()

    asyncio.run(main())
    assert len(SqliteTrialStore(path).trials()) == 1


def test_an_export_carries_the_normalised_cost_and_an_import_recomputes_it() -> None:
    # The issue asks for "raw and normalised cost"; the export had only the raw one.
    text = export_trials([trial(1), trial(2, status="partial", rmse_n=None)], "csv")
    rows = list(csv.DictReader(io.StringIO(text)))
    assert float(rows[0]["cost_norm"]) == pytest.approx(0.031 / 0.3) and rows[1]["cost_norm"] == ""
    records = json.loads(export_trials([trial(1)], "json"))
    records[0]["cost_norm"] = 99.0  # a hand-edited file: the store's own value wins
    back = parse_trials(json.dumps(records), "f.json")
    assert back[0].cost_norm == pytest.approx(0.031 / 0.3)


def test_a_commit_that_fails_blames_no_record(tmp_path: Path) -> None:
    # A failing COMMIT (disk full) was reported as the last record's fault.
    store = SqliteTrialStore(tmp_path / "t.sqlite")
    real = store._db

    class FailingCommit:
        def __getattr__(self, name: str) -> object:
            return getattr(real, name)

        def execute(self, sql: str, *args: object) -> sqlite3.Cursor:
            if sql == "COMMIT":
                raise sqlite3.OperationalError("database or disk is full")
            return real.execute(sql, *args)  # type: ignore[arg-type]

    store._db = FailingCommit()  # type: ignore[assignment]
    with pytest.raises(StoreError) as err:
        store.add_many([trial(1), trial(2)])
    assert "store busy or unwritable: database or disk is full" in str(err.value)
    assert "record 2" not in str(err.value)
    store._db = real
    assert store.trials() == []


def test_a_crash_keeps_every_window_that_ended_in_the_store_and_the_run_folder(
        tmp_path: Path) -> None:
    # The windows the tuner task had not finished with when another task crashed (here the
    # fourth, queued while the third's proposal was fitted) were stored but never written
    # to the run folder, and the daemon's result was lost with the exception.
    import asyncio

    path = tmp_path / "trials.sqlite"
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 1.0, "settle_s": 0.2},
                                       "store": {"path": str(path)}})

    async def main() -> tuple[list[int], Path]:
        rec, printer, daemon = await recorded_daemon(cfg, tmp_path, max_windows=10)

        async def boom() -> None:
            stats = daemon.loop.stats
            while stats.windows_n < 3:  # noqa: ASYNC110 - a test polling the loop's counter
                await asyncio.sleep(0)
            ticks = stats.ticks_n
            while stats.ticks_n < ticks + 300:  # noqa: ASYNC110
                await asyncio.sleep(0)
            raise RuntimeError("status server died")

        daemon.add_task("boom", boom())
        with pytest.raises(TaskCrashError) as info:
            await daemon.run()
        await rec.close()
        printer.close()
        result = info.value.result
        assert result is not None
        return [r.index for r in result.records], rec.folder.path

    indices, folder = asyncio.run(main())
    assert len(indices) >= 4
    lines = (folder / "windows.jsonl").read_text().splitlines()
    assert [json.loads(line)["index"] for line in lines] == indices
    assert [t.window_index for t in SqliteTrialStore(path).trials()] == indices


def test_a_window_retried_after_a_fault_is_stored_under_its_own_index(tmp_path: Path) -> None:
    # The retry of a window a dropout cut short reused the partial window's index, and the
    # store (one row per print and index) refused the scored retry.
    import asyncio

    from fcpd.hal.sim.faults import FaultySensor, InjectedFault

    path = tmp_path / "trials.sqlite"
    cfg = FcpdConfig().with_overrides({
        "window": {"duration_s": 1.0, "settle_s": 0.2, "warmup_s": 0.2},
        "store": {"path": str(path)}})

    async def main() -> PrintRecorder:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        sensor = FaultySensor(printer.sensor, [InjectedFault("dropout", 1.7, 0.3)])
        rec = await PrintRecorder.open(cfg, tmp_path / "runs", "x", transfer=False)
        daemon = Daemon(cfg, Hal(sensor, printer.feed, printer.motion, printer.clock),
                        virtual_time=True, max_windows=3, seed=1, on_window=rec.on_window,
                        on_record=rec.on_record, stop_on_fault=False)

        async def rearm_when_back() -> None:
            while not daemon.result.faults:  # noqa: ASYNC110 - polling the daemon
                await asyncio.sleep(0)
            while printer.clock.now_s() < 2.3:  # noqa: ASYNC110 - the sensor is back
                await asyncio.sleep(0)
            assert daemon.rearm() is None
            await asyncio.Event().wait()

        daemon.add_task("rearm", rearm_when_back())
        await daemon.run()
        await rec.close()
        return rec

    rec = asyncio.run(main())
    assert rec.store_failures == []
    rows = [(t.window_index, t.status) for t in SqliteTrialStore(path).trials()]
    assert rows == [(1, "ok"), (2, "partial"), (3, "ok"), (4, "ok")]


def _sha(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_newer_store_and_another_program_s_database_are_refused_untouched(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # WAL mode was set before the version check (a newer store's header changed), and any
    # file, another program's database or an empty one, got fcpd's tables from a list.
    newer = tmp_path / "newer.sqlite"
    db = sqlite3.connect(newer)
    db.execute("CREATE TABLE trials (id INTEGER PRIMARY KEY, whatever TEXT)")
    db.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    db.commit()
    db.close()
    foreign = tmp_path / "notes.sqlite"
    db = sqlite3.connect(foreign)
    db.execute("CREATE TABLE notes (body TEXT)")
    db.execute("INSERT INTO notes VALUES ('keep me')")
    db.commit()
    db.close()
    empty = tmp_path / "empty.sqlite"
    empty.write_bytes(b"")
    before = {p: _sha(p) for p in (newer, foreign, empty)}
    with pytest.raises(StoreError, match="is newer than this fcpd understands"):
        SqliteTrialStore(newer)
    with pytest.raises(StoreError, match=r"not an fcpd trial store \(no schema version, and"
                                         r" tables of its own: notes\)"):
        SqliteTrialStore(foreign)
    for path in (newer, foreign, empty):
        assert main(["trials", "--store", str(path), "list"]) == 2
    err = capsys.readouterr().err
    assert "an empty database" in err and "tables of its own: notes" in err
    assert main(["trials", "--store", str(foreign), "export", "-o",
                 str(tmp_path / "x.csv")]) == 2
    assert {p: _sha(p) for p in before} == before
    assert sorted(q.name for q in tmp_path.iterdir()) == [
        "empty.sqlite", "newer.sqlite", "notes.sqlite"]  # no -wal, no export


def test_list_and_export_read_while_a_writer_holds_the_lock(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Opening always took the write lock, so a list (or a daemon's start) waited 10 s for a
    # long import and failed with "database is locked".
    import time

    path = tmp_path / "t.sqlite"
    SqliteTrialStore(path).add_many([trial(1), trial(2)])
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    holder.execute("DELETE FROM trials WHERE window_index = 2")  # not yet committed
    try:
        t0 = time.monotonic()
        assert main(["trials", "--store", str(path), "list"]) == 0
        assert main(["trials", "--store", str(path), "export", "--format", "json"]) == 0
        store = SqliteTrialStore(path)  # up to date: opened without the lock too
        assert len(store.trials()) == 2
        store.close()
        assert time.monotonic() - t0 < 3.0
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    out = capsys.readouterr()
    assert "2 trial(s) in" in out.err
    ro = SqliteTrialStore(path, read_only=True)
    with pytest.raises(StoreError, match="readonly"):
        ro.add(trial(3))
    ro.close()


def test_an_export_onto_the_store_itself_is_refused(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "t.sqlite"
    SqliteTrialStore(path).add_many([trial(1)])
    for target in (path, tmp_path / "t.sqlite-wal", tmp_path / "." / "t.sqlite"):
        assert main(["trials", "--store", str(path), "export", "-o", str(target)]) == 2
        assert "that is the trial store itself" in capsys.readouterr().err
    assert len(SqliteTrialStore(path).trials()) == 1  # it had become CSV text


def test_trials_migrate_brings_an_old_store_up_and_list_reads_it_as_it_is(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from fcpd.tuner.store import MIGRATIONS

    path = tmp_path / "v1.sqlite"
    db = sqlite3.connect(path, isolation_level=None)
    db.executescript(MIGRATIONS[1])
    row = SqliteTrialStore(tmp_path / "src.sqlite")
    for i in range(1, 6):
        r = trial(i)
        vals = {**{c: getattr(r, c) for c in ("print_id", "printer_id", "window_index",
                                              "material", "nozzle_mm", "temperature_c",
                                              "geometry", "reference_n", "kp", "ki", "kd",
                                              "kdd", "rmse_n", "status", "fcpd_version",
                                              "started_at")},
                "recorded_at": "2026-12-13T05:00:00+00:00"}
        db.execute(f"INSERT INTO trials ({', '.join(vals)}) VALUES"
                   f" ({', '.join('?' for _ in vals)})", list(vals.values()))
    row.close()
    # The newest rows gone, as the outbox deletes what it delivered.
    db.execute("DELETE FROM trials WHERE window_index > 3")
    db.execute("PRAGMA user_version = 1")
    db.close()
    assert main(["trials", "--store", str(path), "list"]) == 0
    assert "3 trial(s)" in capsys.readouterr().err
    assert sqlite3.connect(path).execute("PRAGMA user_version").fetchone()[0] == 1
    assert main(["trials", "--store", str(path), "migrate"]) == 0
    assert f"{path}: schema version {SCHEMA_VERSION}" in capsys.readouterr().out
    store = SqliteTrialStore(path)
    # The id counter survives the table's rebuild: ids of deleted rows are not given
    # again (the copy alone had reset it to 3, so this got id 4).
    assert store.add(trial(9)) == 6
    store.close()


def test_an_import_refuses_what_it_would_store_as_something_else(
        tmp_path: Path) -> None:
    good = json.loads(export_trials([trial(1)], "json"))[0]

    def refused(records: object, message: str, raw: str | None = None) -> None:
        text = raw if raw is not None else json.dumps(records)
        with pytest.raises(StoreError, match=re.escape(message)):
            parse_trials(text, "x.json")

    # Tracebacks (exit 1) before: OverflowError, the 4300-digit limit, RecursionError.
    refused(None, "kp: not a number (1000000000", raw=json.dumps([good]).replace(
        '"kp": 21.0', '"kp": 1' + "0" * 400))
    refused(None, "x.json: not valid JSON", raw=json.dumps([good]).replace(
        '"kp": 21.0', '"kp": 1' + "0" * 5000))
    refused(None, "x.json: not valid JSON: nested too deeply",
            raw=json.dumps([dict(good, stats={"a": 0})]).replace(
                '"a": 0', '"a": ' + "[" * 200_000 + "]" * 200_000))
    # Stored as something else before.
    refused([dict(good, abort_reason={"x": 1})], "abort_reason: must be a string")
    refused([dict(good, recorded_at=12345)], "recorded_at: must be a string")
    refused([dict(good, stats=[])], "stats: must be an object (got list)")
    refused([dict(good, humidity_pct=40)], "unknown field(s): 'humidity_pct'")
    # Statistics nested deeper than the store keeps (an export of the store then died of
    # a RecursionError).
    deep: object = 0
    for _ in range(40):
        deep = [deep]
    refused([dict(good, stats={"a": deep})], "stats: nested more than 32 levels deep")
    refused([dict(good, window_index="1_0")], "window_index: not an integer ('1_0')")
    refused([dict(good, kp="2_1")], "kp: not a number ('2_1')")
    # null stats and a missing one are "no statistics", as before.
    assert parse_trials(json.dumps([dict(good, stats=None)]), "x.json")[0].stats == {}
    # CSV: the same number rule, and a header that names a column twice.
    csv_text = export_trials([trial(1)], "csv")
    header, line = csv_text.splitlines()
    cols = header.split(",")
    values = next(csv.reader([line]))
    values[cols.index("window_index")] = "1_0"
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows([cols, values])
    with pytest.raises(StoreError, match=re.escape("window_index: not an integer ('1_0')")):
        parse_trials(buf.getvalue(), "x.csv")
    twice = header + ",kp\n" + line + ",99\n"
    with pytest.raises(StoreError, match="the header names 'kp' more than once"):
        parse_trials(twice, "x.csv")
    # A nameless column (pandas' index, a trailing comma) is named once, for the file.
    with pytest.raises(StoreError, match=re.escape(
            "x.csv: the header names column(s) this fcpd does not import: '' (a nameless"
            " column: a pandas index, to_csv(index=False)")):
        parse_trials("," + header + "\n0," + line + "\n", "x.csv")


def test_a_long_run_of_digits_is_refused_at_once() -> None:
    # The number pattern backtracked: 8000 digits and an "x" took 2.8 s per field.
    import time

    good = json.loads(export_trials([trial(1)], "json"))[0]
    t0 = time.perf_counter()
    with pytest.raises(StoreError, match=r"kp: not a number \('1111111111"):
        parse_trials(json.dumps([dict(good, kp="1" * 20000 + "x")]), "x.json")
    assert time.perf_counter() - t0 < 0.5



def _fcpd_limited(args: list[str], cwd: Path, limit_bytes: int,
                  stdout: int | None = None) -> subprocess.CompletedProcess[str]:
    """``fcpd ARGS`` in a process whose files may grow to ``limit_bytes`` (a full disk)."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run([sys.executable, "-m", "fcpd", *args], cwd=cwd, text=True,
                          stdout=stdout, stderr=subprocess.PIPE, preexec_fn=limit,
                          timeout=120, check=False)


def test_an_export_that_cannot_be_written_whole_says_so_and_keeps_the_last_one(
        tmp_path: Path) -> None:
    # To stdout a short write passed and the command said nothing, exit 0; with -o a full
    # disk left a cut file where a whole export had been (a review, 2026-12-21).
    store = tmp_path / "big.sqlite"
    SqliteTrialStore(store).add_many(
        [trial(i, stats={"pad": "x" * 2000}) for i in range(1, 200)])
    good = tmp_path / "good.json"
    assert main(["trials", "--store", str(store), "export", "--format", "json",
                 "-o", str(good)]) == 0
    whole = good.read_bytes()
    assert len(whole) > 300_000
    args = ["trials", "--store", str(store), "export", "--format", "json"]
    with (tmp_path / "cut.json").open("w") as out:
        r = _fcpd_limited(args, tmp_path, 100_000, stdout=out.fileno())
    assert r.returncode == 2 and "stdout: cannot write: File too large" in r.stderr
    r = _fcpd_limited([*args, "-o", str(good)], tmp_path, 100_000)
    assert r.returncode == 2 and f"{good}: cannot write: File too large" in r.stderr
    assert good.read_bytes() == whole
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")) == []


def test_an_export_onto_another_database_is_refused(tmp_path: Path) -> None:
    store, other = tmp_path / "a.sqlite", tmp_path / "b.sqlite"
    for path, i in ((store, 1), (other, 2)):
        s = SqliteTrialStore(path)
        s.add(trial(i))
        s.close()
    before = _sha(other)
    assert main(["trials", "--store", str(store), "export", "-o", str(other)]) == 2
    assert _sha(other) == before


def test_a_store_in_a_folder_nobody_may_write_is_explained(tmp_path: Path) -> None:
    # SQLite reads a WAL store through a -shm file it must create beside it; in a
    # read-only folder `fcpd trials list` said only "unable to open database file".
    folder = tmp_path / "ro"
    folder.mkdir()
    store = SqliteTrialStore(folder / "t.sqlite")
    store.add(trial(1))
    store.close()
    if os.geteuid() != 0:
        folder.chmod(0o555)
    elif subprocess.run(["chattr", "+i", str(folder)], capture_output=True,
                        check=False).returncode != 0:
        pytest.skip("root, and chattr +i is not available: no folder is read-only")
    try:
        with pytest.raises(StoreError, match=r"unable to open database file \(its folder"
                           r" .* is not writable, and reading a WAL store needs its -shm"):
            SqliteTrialStore(folder / "t.sqlite", read_only=True)
    finally:
        subprocess.run(["chattr", "-i", str(folder)], capture_output=True, check=False)
        folder.chmod(0o755)


def test_an_export_goes_through_symlinks_fifos_and_keeps_mode_and_owner(
        tmp_path: Path) -> None:
    # The whole-or-nothing rename (a review, 2026-12-21): it turned a symlink into a file
    # and left its target as it was, hung for ever on a FIFO (the SQLite check opened it
    # to read), and gave a 0666 file the umask's 0644.
    import threading

    store = tmp_path / "s.sqlite"
    SqliteTrialStore(store).add(trial(1))
    args = ["trials", "--store", str(store), "export", "-o"]
    target, link = tmp_path / "real.csv", tmp_path / "link.csv"
    target.write_text("old\n")
    link.symlink_to(target.name)
    assert main([*args, str(link)]) == 0
    assert link.is_symlink() and target.read_text().startswith("print_id,")
    kept = tmp_path / "kept.csv"
    kept.write_text("old\n")
    kept.chmod(0o666)
    owner = 65534 if os.geteuid() == 0 else os.getuid()  # root can keep another's owner
    os.chown(kept, owner, -1)
    assert main([*args, str(kept)]) == 0
    assert kept.stat().st_mode & 0o777 == 0o666 and kept.read_text().startswith("print_id,")
    assert kept.stat().st_uid == owner
    fifo = tmp_path / "ff"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()), daemon=True)
    reader.start()
    assert main([*args, str(fifo)]) == 0
    reader.join(10)
    assert got and got[0].startswith(b"print_id,")
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")) == []


def test_a_row_another_program_changed_is_named_not_a_traceback(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Text in a REAL column (SQLite keeps it): `fcpd trials list` crashed with "Unknown
    # format code 'f'", and a print's transfer prior would have with a TypeError (a review).
    path = tmp_path / "t.sqlite"
    SqliteTrialStore(path).add_many([trial(1), trial(2)])
    with sqlite3.connect(path) as db:
        db.execute("UPDATE trials SET kp = 'fifty' WHERE window_index = 2")
    assert main(["trials", "--store", str(path), "list"]) == 2
    err = capsys.readouterr().err
    assert "its kp holds 'fifty', not a number" in err and "Traceback" not in err
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[store]\npath = "{path}"\n[window]\nduration_s = 2.0\nsettle_s = 0.5\n')
    # The prior reads past that row: until 2026-12-21 it hid the good trial too, and the
    # print started cold with a summary that read like a warm start's (a review).
    assert main(["--simulate", "--json", "--out", str(tmp_path), "--config", str(cfg),
                 "--reference", "0.2", "--windows", "1", "--transfer", "--no-report"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["transfer_prior_trials"] == 1
    assert s["transfer_prior_left_out"] == {"unreadable": 1}
    assert s["transfer_prior_error"] is None
    assert main(["--simulate", "--out", str(tmp_path), "--config", str(cfg),
                 "--reference", "0.2", "--windows", "1", "--transfer", "--no-report"]) == 0
    out = capsys.readouterr().out
    assert "1 whose rows cannot be read" in out


def test_rows_broken_in_other_ways_are_left_out_of_the_prior_too(tmp_path: Path) -> None:
    # A stats_json that is JSON but no object stopped every print of its context with an
    # AttributeError; a text that is not UTF-8 failed SQLite's cursor, which hid every
    # trial of the store (a review of the first fix, 2026-12-21).
    from fcpd.config import FcpdConfig
    from fcpd.recording import prior_selection

    path = tmp_path / "farm.sqlite"
    SqliteTrialStore(path).add_many([trial(i) for i in range(1, 6)])
    with sqlite3.connect(path) as db:
        db.execute("UPDATE trials SET stats_json = 'null' WHERE window_index = 2")
        db.execute("UPDATE trials SET stats_json = '[1]' WHERE window_index = 3")
        db.execute("UPDATE trials SET fcpd_version = CAST(X'80FF' AS TEXT)"
                   " WHERE window_index = 4")
    store = SqliteTrialStore(path)
    with pytest.raises(StoreError) as info:
        store.trials()
    assert "trial id 2: its stats_json holds a JSON NoneType, not an object" in str(info.value)
    unreadable: list[str] = []
    assert [t.window_index for t in store.trials(unreadable=unreadable)] == [1, 5]
    assert "trial id 3: its stats_json holds a JSON list" in unreadable[1]
    assert "trial id 4: its fcpd_version is not valid UTF-8 text" in unreadable[2]
    used, left = prior_selection(store, FcpdConfig())
    assert len(used) == 2 and left["unreadable"] == 3


def test_a_long_bad_value_is_shortened_in_the_message(tmp_path: Path) -> None:
    path = tmp_path / "t.sqlite"
    SqliteTrialStore(path).add(trial(1))
    with sqlite3.connect(path) as db:
        db.execute("UPDATE trials SET kp = ?", ("x" * 100_000,))
    with pytest.raises(StoreError) as info:
        SqliteTrialStore(path).trials()
    assert len(str(info.value)) < 300 and "its kp holds 'xxx" in str(info.value)


def test_a_store_that_cannot_be_read_says_so_in_the_summary(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    # A prior that could not be read at all (a database down) left no trace in the
    # summary, and the log added "no usable earlier trials", which was not so.
    from fcpd import recording

    def unreadable(*_: object) -> None:
        raise StoreError("the server went away")

    monkeypatch.setattr(recording, "prior_selection", unreadable)
    args = one_window_transfer(tmp_path, tmp_path / "t.sqlite")
    assert main([*args, "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["transfer_prior_error"] == "the server went away"
    assert "no usable earlier trials" not in captured.err
    assert main(args) == 0
    assert ("earlier trials could not be read, tuned without transfer: the server went"
            " away") in capsys.readouterr().out


def test_ctrl_c_in_a_trials_command_is_said_plainly_and_adds_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Ctrl-C printed a traceback (found by review).
    from fcpd import trials_cli

    src = exported(tmp_path, [trial(1), trial(2)])
    dest = tmp_path / "dest.sqlite"
    SqliteTrialStore(dest).add_many([trial(9)])

    def interrupted(*_: object) -> list[Trial]:
        raise KeyboardInterrupt

    monkeypatch.setattr(trials_cli, "_read_import", interrupted)
    assert main(["trials", "--store", str(dest), "import", str(src)]) == 130
    err = capsys.readouterr().err
    assert err.startswith("fcpd trials import: interrupted (an import adds all its trials")
    assert "Traceback" not in err
    assert [t.window_index for t in SqliteTrialStore(dest).trials()] == [9]


def test_a_csv_error_names_the_file_s_line_blank_lines_before_the_header_included() -> None:
    # The line was one short, and after the skipped blank lines short by those too
    # (found by review).
    from fcpd.tuner.store import CSV_FIELD_LIMIT

    lines = export_trials([trial(1), trial(2)], "csv").splitlines(keepends=True)
    bad = "".join(lines[:2]) + "x" * (CSV_FIELD_LIMIT + 10) + "\n" + "".join(lines[2:])
    for lead, line in (("", 3), ("\n\n\n", 6)):
        with pytest.raises(StoreError, match=re.escape(f"not valid CSV (line {line}):")):
            parse_trials(lead + bad, "x.csv")


def test_the_duplicate_key_check_stops_where_the_depth_check_takes_over() -> None:
    # Unbounded, a file nested 1100 deep overflowed the stack on Python 3.12+, whose json
    # parses deeper than 3.11's, and the import died of a RecursionError (found by review).
    from fcpd.tuner.store import _named_twice

    deep: object = 1
    for _ in range(20_000):
        deep = [deep]
    assert _named_twice({"stats": {"deep": deep}}) is None
    good = json.loads(export_trials([trial(1)], "json"))[0]
    nested: object = 0
    for _ in range(40):
        nested = {"k": nested}
    with pytest.raises(StoreError, match="nested more than 32 levels deep"):
        parse_trials(json.dumps([dict(good, stats={"deep": nested})]), "x.json")


def test_a_simulation_that_fails_before_its_print_closes_its_records(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A failure between opening the records and the print (the daemon's construction)
    # left the writer and its background check unclosed and the run folder kept (a review).
    from fcpd import simulate
    from fcpd.tuner.store_writer import TrialWriter

    closed: list[bool] = []
    close = TrialWriter.close

    async def spy_close(self: TrialWriter) -> int:
        closed.append(True)
        return await close(self)

    def broken(*_: object, **__: object) -> None:
        raise RuntimeError("no daemon")

    monkeypatch.setattr(TrialWriter, "close", spy_close)
    monkeypatch.setattr(simulate, "Daemon", broken)
    args = one_window_transfer(tmp_path, tmp_path / "t.sqlite")
    with pytest.raises(RuntimeError, match="no daemon"):
        main(args)
    assert closed == [True]
    assert not [p for p in tmp_path.iterdir() if p.is_dir() and "-sim-" in p.name]


def test_a_broken_outbox_row_is_named_beside_the_trials_that_wait_for_the_store(
        tmp_path: Path) -> None:
    # With the farm's store down, a row another program broke is passed over and named;
    # the others wait. The note says which is which: it once said that the broken row
    # held every trial back, and before that, that the next start delivered them all.
    import asyncio

    from fcpd.runfolder import RunFolder
    from fcpd.tuner.store import StoreUnavailableError
    from fcpd.tuner.store_writer import TrialWriter

    class Down(SqliteTrialStore):
        def add_many(self, trials: Any, **kw: Any) -> list[int]:
            raise StoreUnavailableError("the farm's store is down")

    outbox = tmp_path / "outbox.sqlite"
    SqliteTrialStore(outbox).add_many([trial(1), trial(2), trial(3)])
    with sqlite3.connect(outbox) as db:
        db.execute("UPDATE trials SET stats_json = '[1]' WHERE window_index = 2")

    async def run() -> dict[str, Any]:
        writer = TrialWriter(Down(tmp_path / "primary.sqlite"), SqliteTrialStore(outbox),
                             retry_s=0.01, retry_max_s=0.05)
        await writer.start()  # it failed here when the first row was the broken one
        await asyncio.sleep(0.1)
        assert writer.pending and list(writer.unreadable) == [2]
        rec = PrintRecorder(FcpdConfig(), RunFolder(tmp_path / "runs", "x"), writer, [],
                            None, "simulated")
        await rec.close()
        summary: dict[str, Any] = {}
        await rec.finish(summary)
        return summary

    (note,) = asyncio.run(run())["notes"]
    assert note.startswith(f"2 trial(s) wait in the outbox {outbox} for the trial store to"
                           " come back; the next start delivers them; 1 row(s) of the"
                           f" outbox {outbox} cannot be read and stay there (first:")
    assert "trial id 2: its stats_json holds a JSON list" in note


@pytest.mark.parametrize("edit", [
    "kp = 9e999",                                   # Inf: readable, refused by the store
    "window_index = 0",
    "stats_json = '" + "[" * 100_000 + "]" * 100_000 + "'",  # a RecursionError in json
], ids=["kp-inf", "window-0", "deep-json"])
def test_an_outbox_row_the_store_would_refuse_is_passed_over_too(
        tmp_path: Path, edit: str) -> None:
    # Rows readable but invalid (an edited kp = inf) were refused by the primary with
    # their whole batch, for good; JSON nested too deep killed the flusher with a
    # RecursionError and then the stop (a review, 2026-12-21).
    import asyncio

    from fcpd.tuner.store_writer import TrialWriter

    outbox = tmp_path / "outbox.sqlite"
    SqliteTrialStore(outbox).add_many([trial(1), trial(2), trial(3)])
    with sqlite3.connect(outbox) as db:
        db.execute(f"UPDATE trials SET {edit} WHERE window_index = 2")
    primary_path = tmp_path / "primary.sqlite"

    async def run() -> tuple[int, TrialWriter]:
        writer = TrialWriter(SqliteTrialStore(primary_path), SqliteTrialStore(outbox),
                             retry_s=0.01, retry_max_s=0.05)
        await writer.start()
        await asyncio.sleep(0.2)
        assert not writer.pending
        return await writer.close(), writer

    left, writer = asyncio.run(run())
    assert left == 1 and len(writer.unreadable) == 1
    assert sorted(t.window_index for t in SqliteTrialStore(primary_path).trials()) == [1, 3]


class _Switched(SqliteTrialStore):
    """A primary store whose add_many raises ``error`` until ``failing`` is set False;
    ``refused_n`` counts the batches it refused."""

    def __init__(self, path: Path, error: Exception) -> None:
        super().__init__(path)
        self.error, self.failing, self.refused_n = error, True, 0

    def add_many(self, trials: Any, **kw: Any) -> list[int]:
        if self.failing:
            self.refused_n += 1
            raise self.error
        return super().add_many(trials, **kw)


def _outbox_through_a_recovery(tmp_path: Path, error: Exception, rows: int,
                               between: Callable[[Path], None] | None = None
                               ) -> tuple[list[int], int, dict[int, str], list[int]]:
    """An outbox of ``rows`` trials delivered by a writer whose store fails with
    ``error``, then (after ``between(outbox)``) is put right: the rows named unreadable
    while it failed, what close() returns, the rows named at the end, and the window
    indices the store holds."""
    import asyncio

    from fcpd.tuner.store_writer import TrialWriter

    outbox = tmp_path / "outbox.sqlite"
    if not outbox.exists():
        SqliteTrialStore(outbox).add_many([trial(i) for i in range(1, rows + 1)])
    primary = _Switched(tmp_path / "primary.sqlite", error)

    async def run() -> tuple[list[int], int, dict[int, str]]:
        writer = TrialWriter(primary, SqliteTrialStore(outbox), retry_s=0.01,
                             retry_max_s=0.05)
        await writer.start()
        # Polled, not slept for: fixed sleeps of 0.1 and 0.2 s failed on a slow CI host.
        await wait_for(lambda: primary.refused_n >= 2, 5.0, "two refused deliveries")
        assert writer.pending
        named = list(writer.unreadable)
        if between is not None:
            between(outbox)
        primary.failing = False  # the store is put right
        await wait_for(lambda: not writer.pending, 5.0, "the outbox delivered")
        return named, await writer.close(), dict(writer.unreadable)

    named, left, unreadable = asyncio.run(run())
    held = SqliteTrialStore(tmp_path / "primary.sqlite")
    return named, left, unreadable, sorted(t.window_index for t in held.trials())


def test_a_store_that_refuses_every_batch_for_a_while_gets_every_trial_afterwards(
        tmp_path: Path) -> None:
    # A first version went one by one through a refused batch and filed every good trial
    # as unreadable, for good, when the store refused everything (a trigger, a schema
    # changed under it): its note told the operator to delete good trials (a review).
    refusal = StoreError('nothing stored: column "stats_json" does not exist')
    assert _outbox_through_a_recovery(tmp_path, refusal, 5) == ([], 0, {}, [1, 2, 3, 4, 5])


def test_a_row_corrected_by_hand_during_the_print_is_delivered_and_not_named(
        tmp_path: Path) -> None:
    # It stayed "unreadable" in the note once named, inviting its deletion (a review).
    from fcpd.tuner.store import StoreUnavailableError

    outbox = tmp_path / "outbox.sqlite"
    SqliteTrialStore(outbox).add_many([trial(1), trial(2), trial(3)])
    with sqlite3.connect(outbox) as db:
        db.execute("UPDATE trials SET stats_json = '[1]' WHERE window_index = 2")

    def correct(path: Path) -> None:  # the operator corrects it while the store is down
        with sqlite3.connect(path) as db:
            db.execute("UPDATE trials SET stats_json = '{}' WHERE window_index = 2")

    assert _outbox_through_a_recovery(tmp_path, StoreUnavailableError("down"), 3,
                                      correct) == ([2], 0, {}, [1, 2, 3])


def test_the_stop_counts_the_outbox_as_it_is_not_as_this_run_saw_it(tmp_path: Path) -> None:
    # The note counted the unreadable rows this run had met: one behind an outage went
    # unsaid, and one deleted by hand during the run still counted (a review).
    import asyncio

    from fcpd.tuner.store import StoreUnavailableError
    from fcpd.tuner.store_writer import TrialWriter

    class Down(SqliteTrialStore):
        def add_many(self, trials: Any, **kw: Any) -> list[int]:
            raise StoreUnavailableError("down")

    outbox = tmp_path / "outbox.sqlite"
    SqliteTrialStore(outbox).add_many([trial(i) for i in range(1, 251)])
    with sqlite3.connect(outbox) as db:
        db.execute("UPDATE trials SET stats_json = '[1]' WHERE window_index IN (5, 240)")

    async def run() -> tuple[int, TrialWriter]:
        writer = TrialWriter(Down(tmp_path / "p.sqlite"), SqliteTrialStore(outbox),
                             retry_s=0.01, retry_max_s=0.05)
        await writer.start()
        await asyncio.sleep(0.1)  # the first batch failed: row 240 not met
        with sqlite3.connect(outbox) as db:  # the operator deletes row 5
            db.execute("DELETE FROM trials WHERE window_index = 5")
        return await writer.close(), writer

    left, writer = asyncio.run(run())
    assert left == 249
    assert list(writer.unreadable) == [240]
