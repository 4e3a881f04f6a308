"""Run every benchmark and write BENCHMARKS.md.

    python -m bench                 # loop timing, tuner latency, simulation throughput
    python -m bench --reduction     # also the RMSE reduction over 10 seeds (≈ 8 min more)

Each section is printed as it finishes and written to BENCHMARKS.md between its own markers
(bench.benchmarks_md), so a later failure keeps it, and the file's hand-written analysis and
the sections other benchmarks write (bench.peers, bench.transfer, bench.family) stay as
they were.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

from bench import loop_timing, sim_throughput, tuner_latency
from bench.benchmarks_md import BENCHMARKS_MD, write_section
from fcpd import __version__

OUT = BENCHMARKS_MD


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{os.cpu_count()} cores ({cpu}), Python {platform.python_version()},"
            f" {platform.system()} {platform.release()}")


def loop_section(rounds: int, seconds: float) -> str:
    gp = loop_timing.GpLoad()
    results = {}
    try:
        for rate in (500.0, 1000.0):
            for load in ("idle", "GP fit"):
                results[f"{rate:g} Hz/{load}"] = loop_timing.measure(
                    rate, seconds, rounds, gp if load == "GP fit" else None)
    finally:
        gp.close()
    return loop_timing.table(results, rounds, seconds)


def reduction_section() -> str:
    out = subprocess.run([sys.executable, "-m", "bench.reduction", "--seeds", "10"],
                         check=True, capture_output=True, text=True).stdout
    return "```\n" + out.split("\n\n")[-1].strip() + "\n```"


RUN_SECTION = "bench-run"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--reduction", action="store_true")
    args = ap.parse_args()
    started = time.perf_counter()
    done: list[str] = []

    def add(name: str, title: str, body: str) -> None:
        print(f"## {title}\n\n{body}\n", flush=True)
        done.append(name)
        write_run(done, time.perf_counter() - started, OUT)
        write_section(name, title, body, OUT)

    write_run(done, 0.0, OUT)
    add("sim-throughput", "Simulation throughput (`python -m bench.sim_throughput`)",
        sim_throughput.table())
    add("tuner-latency", "Tuner latency and memory (`python -m bench.tuner_latency`)",
        tuner_latency.table(tuner_latency.run([20, 60, 200, 500], 10, "cold")))
    add("loop-timing", "Control-loop timing (`python -m bench.loop_timing`)",
        loop_section(args.rounds, args.seconds))
    if args.reduction:
        add("reduction", "RMSE reduction over seeds (`python -m bench.reduction --seeds 10`)",
            reduction_section())
    print(f"wrote {OUT}")


def write_run(done: list[str], elapsed_s: float, path: Path) -> None:
    """The block that says which sections the last `python -m bench` wrote, when, and on
    what machine (the sections it did not reach keep an earlier run's figures)."""
    body = (f"- fcpd {__version__}, {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {elapsed_s:.0f} s\n"
            f"- {machine()}\n"
            f"- sections written: {', '.join(done) or 'none yet'}\n")
    write_section(RUN_SECTION, "The last `python -m bench` run", body, path)


if __name__ == "__main__":
    main()
