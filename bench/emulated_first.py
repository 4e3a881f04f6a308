"""The first windows of `fcpd run` over the emulated links (docs/emulate.md), with the
first controller `configs/emulated.toml` names and with the embedded default (the paper's
hand tuning), each run as a user runs it: `fcpd emulate` and `fcpd run` as two processes.

The agent's dead-man and the dropout guard are loosened as in the tests, so that a loaded
machine's scheduling does not end a run before its windows (docs/emulate.md, "Known
limits"); the soft limit and the hard limit stay as configured.

    python -m bench.emulated_first [--runs 3] [--windows 3]   # about 40 s a run
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
LOOSE = "\n[guard]\ndropout_periods = 200\noverrun_burst_cycles = 200\n"


def _config(first: str, tmp: Path) -> Path:
    text = (REPO / "configs" / "emulated.toml").read_text(encoding="utf-8")
    text = text.replace("deadman_ms = 10 ", "deadman_ms = 200")
    text = text.replace("port = 8767", "port = 0")  # any free port: a service may hold 8767
    if first == "manual":
        text = text.replace('initial = "relay"', 'initial = "manual"')
    path = tmp / f"{first}.toml"
    path.write_text(text + LOOSE + '\n[log]\nformat = "json"\n', encoding="utf-8")
    return path


def one_run(first: str, windows: int) -> tuple[list[dict[str, Any]], list[str]]:
    """The first ``windows`` windows of one run, as windows.jsonl records them, and the
    kinds of the faults the daemon latched meanwhile."""
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        cfg = _config(first, tmp)
        env = {**os.environ, "XDG_STATE_HOME": str(tmp / "state")}
        fcpd = [sys.executable, "-m", "fcpd"]
        with (tmp / "emulate.log").open("w") as emu_log, (tmp / "run.log").open("w") as log:
            emu = subprocess.Popen([*fcpd, "emulate", "--config", str(cfg)], env=env,
                                   stdout=emu_log, stderr=subprocess.STDOUT)
            time.sleep(3.0)  # the emulator listening
            run = subprocess.Popen([*fcpd, "run", "--config", str(cfg)], env=env,
                                   stdout=log, stderr=subprocess.STDOUT)
        rows: list[dict[str, Any]] = []
        try:
            deadline = time.monotonic() + 30.0 + 15.0 * windows
            while time.monotonic() < deadline and run.poll() is None:
                time.sleep(1.0)
                files = list((tmp / "state" / "fcpd" / "runs").glob("*/windows.jsonl"))
                if files:
                    lines = files[0].read_text().splitlines()
                    rows = [json.loads(line) for line in lines if line.strip()]
                    if len(rows) >= windows:
                        break
        finally:
            for proc in (run, emu):
                proc.send_signal(signal.SIGTERM)
                proc.wait(timeout=30)
        faults = []
        for line in (tmp / "run.log").read_text().splitlines():
            with contextlib.suppress(ValueError):
                event = json.loads(line)
                if str(event.get("event", "")).startswith("FAULT "):
                    faults.append(str(event.get("fault")))
        return rows[:windows], faults


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--windows", type=int, default=3)
    args = ap.parse_args()
    for first in ("manual", "relay"):
        for i in range(args.runs):
            rows, faults = one_run(first, args.windows)
            cells = [_cell(r) for r in rows]
            if faults:
                cells.append("FAULT " + ", ".join(faults))
            print(f"{first:6s} run {i + 1}: " + "; ".join(cells), flush=True)


def _cell(r: dict[str, Any]) -> str:
    text = f"#{r['index']} {r['status']}"
    if r.get("rmse_n") is not None:
        text += f" RMSE {r['rmse_n']:.3f} N peak {r['force_max_n']:.3f} N"
    else:
        text += " (ended before its settle time: nothing scored)"
    reason = r.get("extra", {}).get("abort_reason")
    return text + (f" ({reason})" if reason else "")


if __name__ == "__main__":
    main()
