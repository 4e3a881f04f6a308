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
    if first == "manual":
        text = text.replace('initial = "relay"', 'initial = "manual"')
    path = tmp / f"{first}.toml"
    path.write_text(text + LOOSE, encoding="utf-8")
    return path


def one_run(first: str, windows: int) -> list[dict[str, Any]]:
    """The first ``windows`` windows of one run, as windows.jsonl records them."""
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
        if len(rows) < windows:
            sys.stderr.write((tmp / "run.log").read_text()[-3000:])
        return rows[:windows]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--windows", type=int, default=3)
    args = ap.parse_args()
    for first in ("manual", "relay"):
        for i in range(args.runs):
            rows = one_run(first, args.windows)
            cells = [f"#{r['index']} {r['status']} RMSE {float(r.get('rmse_n') or 0):.3f} N"
                     f" peak {float(r.get('force_max_n') or 0):.3f} N" for r in rows]
            print(f"{first:6s} run {i + 1}: " + "; ".join(cells), flush=True)


if __name__ == "__main__":
    main()
