"""Run folders: a start that ended before its print ran leaves none behind."""

from __future__ import annotations

import asyncio
import json
import sqlite3
from pathlib import Path
from typing import Any

import pytest
from structlog.testing import capture_logs

from fcpd.config import FcpdConfig, StoreConfig
from fcpd.daemon import Daemon, DaemonResult, Hal
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.loop.window import WindowRecord
from fcpd.recording import PrintRecorder
from fcpd.runfolder import RunFolder
from fcpd.simulate import summarise


def test_a_folder_holding_only_its_config_is_removed_and_one_with_windows_stays(
        tmp_path: Path) -> None:
    unused = RunFolder(tmp_path, "run-0.3N")
    unused.write_config(FcpdConfig())
    assert unused.remove_if_unused() and not unused.path.exists()
    used = RunFolder(tmp_path, "run-0.3N")
    used.write_config(FcpdConfig())
    used.windows_path.write_text("{}\n")
    assert not used.remove_if_unused()
    assert sorted(p.name for p in used.path.iterdir()) == ["config.toml", "windows.jsonl"]


def test_an_abandoned_recorder_closes_its_store_and_removes_its_folder(tmp_path: Path) -> None:
    cfg = FcpdConfig(store=StoreConfig(path=str(tmp_path / "t.sqlite")))

    async def main() -> Path:
        rec = await PrintRecorder.open(cfg, tmp_path / "runs", "run-0.3N", transfer=True)
        assert (rec.folder.path / "config.toml").exists()
        await rec.abandon()
        return rec.folder.path

    path = asyncio.run(main())
    assert not path.exists() and list((tmp_path / "runs").iterdir()) == []
    assert (tmp_path / "t.sqlite").exists()  # the store itself is kept


def test_a_config_that_cannot_be_written_leaves_no_folder(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def full_disk(self: RunFolder, cfg: FcpdConfig) -> None:
        (self.path / "config.toml").write_text("[control]\n")  # cut short
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(RunFolder, "write_config", full_disk)
    cfg = FcpdConfig(store=StoreConfig(enabled=False))
    with pytest.raises(OSError, match="No space left"):
        asyncio.run(PrintRecorder.open(cfg, tmp_path / "runs", "run-0.3N", transfer=False))
    assert list((tmp_path / "runs").iterdir()) == []


def test_a_full_disk_under_the_run_folder_does_not_stop_the_print(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A write error in the run folder escaped the window handler: the tuner's task crashed,
    # the extruder stopped, and the exit was a bare traceback with no summary. Like a
    # trial-store failure, it is now logged and noted, and the print goes on.
    appended: list[int] = []
    original = RunFolder.append_window

    def full_from_window_2(self: RunFolder, rec: WindowRecord, extra: dict[str, Any]) -> None:
        if rec.index >= 2:
            raise OSError(28, "No space left on device")
        appended.append(rec.index)
        original(self, rec, extra)

    def no_summary(self: RunFolder, summary: dict[str, Any]) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(RunFolder, "append_window", full_from_window_2)
    monkeypatch.setattr(RunFolder, "write_summary", no_summary)
    store_path = tmp_path / "t.sqlite"
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0},
                                       "store": {"path": str(store_path)}})

    async def main() -> tuple[PrintRecorder, dict[str, Any], DaemonResult]:
        rec = await PrintRecorder.open(cfg, tmp_path / "runs", "run-0.3N", transfer=False)
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        with capture_logs() as logs:
            result = await Daemon(cfg, hal, virtual_time=True, max_windows=4, seed=1,
                                  on_window=rec.on_window, on_record=rec.on_record).run()
            await rec.close()
            summary = summarise(result, cfg, 0.0)
            await rec.finish(summary)  # its own write fails too: logged, not raised
        errors = [e["event"] for e in logs if e["log_level"] == "error"]
        assert errors == ["run folder write failed; printing on"] * 3 + [
            "summary.json not written"]
        return rec, summary, result

    rec, summary, result = asyncio.run(main())
    assert result.faults == [] and len(result.records) == 4
    assert appended == [1]
    assert rec.windows_n == 4 and len(rec.folder_failures) == 3
    assert any("3 window(s) could not be written to this folder whole" in n
               for n in summary["notes"])
    with sqlite3.connect(store_path) as db:
        assert db.execute("SELECT count(*) FROM trials").fetchone() == (4,)


def test_a_window_line_cut_by_a_full_disk_does_not_corrupt_the_next(tmp_path: Path) -> None:
    # The print goes on after a failed append now; the next line used to be written onto
    # the cut one, and `fcpd report` refused the whole run ("not JSON" in the middle).
    folder = RunFolder(tmp_path, "run-0.3N")
    folder.windows_path.write_text('{"index": 1}\n{"index": 2, "rmse')  # cut short
    record = _record_like()
    folder.append_window(record, {})
    lines = folder.windows_path.read_text().splitlines()
    assert [json.loads(line)["index"] for line in lines] == [1, record.index]
    # A file that is only a cut line, and a whole one, are handled too.
    folder.windows_path.write_text('{"ind')
    folder.append_window(record, {})
    assert [json.loads(line)["index"] for line in
            folder.windows_path.read_text().splitlines()] == [record.index]
    folder.append_window(record, {})
    assert len(folder.windows_path.read_text().splitlines()) == 2


def _record_like() -> WindowRecord:
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0}})

    async def main() -> WindowRecord:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        result = await Daemon(cfg, hal, virtual_time=True, max_windows=1, seed=1).run()
        return result.records[0]

    return asyncio.run(main())


def test_a_failed_window_write_keeps_its_trace_rows_out_of_the_next_window(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The rows were taken after the window's line was written: when that write failed they
    # stayed buffered, and went into the next window's trace file.
    from fcpd.cli import main
    from fcpd.trace import read_window

    original = RunFolder.append_window

    def fail_window_2(self: RunFolder, rec: WindowRecord, extra: dict[str, Any]) -> None:
        if rec.index == 2:
            raise OSError(28, "No space left on device")
        original(self, rec, extra)

    monkeypatch.setattr(RunFolder, "append_window", fail_window_2)
    cfg = tmp_path / "c.toml"
    cfg.write_text("[window]\nduration_s = 2.0\n[store]\nenabled = false\n")
    with capture_logs():
        assert main(["--simulate", "--config", str(cfg), "--windows", "4", "--no-report",
                     "--out", str(tmp_path / "runs")]) == 0
    (run_dir,) = (tmp_path / "runs").iterdir()
    rows = {i: len(w["t_s"]) for i in (1, 3, 4) if (w := read_window(run_dir, i)) is not None}
    assert set(rows) == {1, 3, 4}
    assert rows[3] <= 1.1 * rows[4], rows  # window 3 holds its own rows only


def test_a_print_on_a_disk_that_fills_leaves_whole_lines_and_no_temporary_files(
        tmp_path: Path) -> None:
    # windows.jsonl ended in a cut line, which `fcpd report` blamed on a kill; 0-byte
    # summary.tmp and traces/*.tmp stayed; and the note spoke of a trial store there was
    # none of (a review, 2026-12-21). A file limit of 6 kB stands in for a full disk.
    import json
    import os
    import resource
    import subprocess
    import sys

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (6000, 6000))

    (tmp_path / "c.toml").write_text("[store]\nenabled = false\n")
    r = subprocess.run([sys.executable, "-m", "fcpd", "--simulate", "--config", "c.toml",
                        "--windows", "10", "--no-report", "--json", "--out", "runs"],
                       cwd=tmp_path, text=True, capture_output=True, preexec_fn=limit,
                       env={**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")},
                       timeout=120, check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout)
    (run_dir,) = (tmp_path / "runs").iterdir()
    text = (run_dir / "windows.jsonl").read_text()
    assert text.endswith("\n") and 1 <= len(text.splitlines()) < 10  # the disk filled
    for line in text.splitlines():
        json.loads(line)
    assert [p.name for p in run_dir.rglob("*.tmp")] == []
    (note,) = [n for n in summary["notes"] if "could not be written" in n]
    assert "trial store" not in note
