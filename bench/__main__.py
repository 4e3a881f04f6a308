"""Run every benchmark and write BENCHMARKS.md.

    python -m bench                 # loop timing, tuner latency, simulation throughput
    python -m bench --reduction     # also the RMSE reduction over 10 seeds (≈ 8 min more)

Each section is printed as it finishes; BENCHMARKS.md is rewritten at the end.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

from bench import loop_timing, sim_throughput, tuner_latency
from fcpd import __version__

OUT = Path(__file__).resolve().parent.parent / "BENCHMARKS.md"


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--reduction", action="store_true")
    args = ap.parse_args()
    started = time.perf_counter()
    sections: list[tuple[str, str]] = []

    def add(title: str, body: str) -> None:
        sections.append((title, body))
        print(f"## {title}\n\n{body}\n", flush=True)
        write(sections, time.perf_counter() - started)  # a later failure keeps this one

    add("Simulation throughput (`python -m bench.sim_throughput`)", sim_throughput.table())
    add("Tuner latency and memory (`python -m bench.tuner_latency`)",
        tuner_latency.table(tuner_latency.run([20, 60, 200, 500], 10, "cold")))
    add("Control-loop timing (`python -m bench.loop_timing`)",
        loop_section(args.rounds, args.seconds))
    if args.reduction:
        add("RMSE reduction over seeds (`python -m bench.reduction --seeds 10`)",
            reduction_section())
    print(f"wrote {OUT}")


def write(sections: list[tuple[str, str]], elapsed_s: float) -> None:
    head = (
        "# Benchmarks\n\n"
        "Written by `python -m bench` (add `--reduction` for the RMSE-reduction table);"
        " every figure below comes from that one command.\n\n"
        f"- fcpd {__version__}, {datetime.now(UTC):%Y-%m-%d %H:%M} UTC\n"
        f"- {machine()}\n"
        f"- {elapsed_s:.0f} s so far\n\n"
        "This machine is shared and noisy: comparisons are side by side in one run, and"
        " the loop-timing figures are medians over interleaved rounds. What the figures"
        " mean and what was chosen because of them: docs/timing.md.\n"
    )
    body = "\n".join(f"\n## {t}\n\n{b}\n" for t, b in sections)
    OUT.write_text(head + body + kept_sections(), encoding="utf-8")


def kept_sections() -> str:
    """Sections other benchmarks write between markers (bench.peers, bench.transfer):
    too long to re-run with every `python -m bench`, so they are carried over."""
    if not OUT.exists():
        return ""
    text = OUT.read_text(encoding="utf-8")
    kept = re.findall(r"<!-- section:([\w-]+) -->.*?<!-- /section:\1 -->", text, re.S)
    blocks = [re.search(rf"<!-- section:{k} -->.*?<!-- /section:{k} -->", text, re.S)
              for k in kept]
    return "".join(f"\n{b.group(0)}\n" for b in blocks if b is not None)

if __name__ == "__main__":
    main()
