"""Production guarantees: kill -9 loses at most the window in progress, wall-clock jumps
change nothing, and the systemd unit verifies."""

from __future__ import annotations

import ast
import asyncio
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fcpd.config import FcpdConfig
from fcpd.daemon import Daemon, Hal
from fcpd.hal.sim.printer import SimulatedPrinter

ROOT = Path(__file__).resolve().parent.parent


def test_kill_9_mid_print_loses_at_most_the_window_in_progress(tmp_path: Path) -> None:
    store = tmp_path / "trials.sqlite"
    cfg = tmp_path / "c.toml"
    # The paper's hand tuning first: window 1 is then a trial too (a relay's is not).
    cfg.write_text(f'[store]\npath = "{store}"\n[tuner]\ninitial = "manual"\n')
    proc = subprocess.Popen(
        [sys.executable, "-m", "fcpd", "--simulate", "--json", "--no-report", "--config",
         str(cfg), "--windows", "60", "--out", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.stderr is not None
    shown = 0
    deadline = time.monotonic() + 120
    # A window's line is printed after its trial was committed.
    while shown < 5 and time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        if line.startswith("window "):
            shown += 1
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert shown == 5
    with sqlite3.connect(store) as db:
        assert db.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        stored = db.execute("SELECT window_index FROM trials ORDER BY window_index").fetchall()
    indices = [i for (i,) in stored]
    # Every window shown is stored; at most one more (it finished between its commit and
    # its line) may be there too. Nothing else is lost or half-written.
    assert indices[:5] == [1, 2, 3, 4, 5]
    assert len(indices) in (5, 6)


def _run_short_print(cfg: FcpdConfig) -> list[tuple[float, float, str]]:
    async def main() -> list[tuple[float, float, str]]:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        result = await Daemon(cfg, hal, virtual_time=True, max_windows=3, seed=1).run()
        return [(r.rmse_n, r.t_end_s, str(r.gains)) for r in result.records]

    return asyncio.run(main())


def test_a_wall_clock_step_of_an_hour_changes_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0}})
    before = _run_short_print(cfg)
    real_time = time.time
    calls = {"n": 0}

    def jumping() -> float:
        # +1 h, then -1 h, alternately: a wall clock that NTP or an operator keeps moving.
        calls["n"] += 1
        return real_time() + (3600.0 if calls["n"] % 2 else -3600.0)

    monkeypatch.setattr(time, "time", jumping)
    after = _run_short_print(cfg)
    assert after == before


def test_control_code_never_reads_the_wall_clock() -> None:
    """Static check: the loop, the guard, the HAL, the drivers, the Pi's agent and the
    daemon use the clock object. (The drivers were not checked until 2026-12-21: a sensor
    driver stamping arrivals with time.time() passed every test; a review.) The fake PLC
    stamps its notifications with the wall clock, as TwinCAT does: a test peer."""
    banned = {("time", "time"), ("time", "time_ns"), ("datetime", "now"),
              ("datetime", "utcnow"), ("datetime", "today")}
    files = [*ROOT.joinpath("fcpd", "loop").glob("*.py"),
             *ROOT.joinpath("fcpd", "hal").rglob("*.py"), ROOT / "fcpd" / "daemon.py",
             *(f for f in ROOT.joinpath("fcpd", "drivers").rglob("*.py")
               if f.name != "fakeplc.py"),
             *ROOT.joinpath("fcpd", "stepper_agent").rglob("*.py")]
    found = []
    for f in files:
        for node in ast.walk(ast.parse(f.read_text())):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and (node.value.id, node.attr) in banned):
                found.append(f"{f.name}:{node.lineno}")
    assert len(files) > 10
    assert found == []


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze")
def test_the_systemd_unit_verifies(tmp_path: Path) -> None:
    unit = (ROOT / "configs" / "fcpd.service").read_text()
    fcpd = shutil.which("fcpd") or str(Path(sys.executable).with_name("fcpd"))
    # verify checks that ExecStart exists: point it at this environment's fcpd.
    local = tmp_path / "fcpd.service"
    local.write_text(unit.replace("/opt/fcpd/bin/fcpd", fcpd))
    out = subprocess.run(["systemd-analyze", "verify", str(local)], check=False,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "Type=notify" in unit and "WatchdogSec=" in unit and "Restart=on-failure" in unit
