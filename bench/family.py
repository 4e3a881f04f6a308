"""fcpd's tuner and its peers on a family of random plants, not on fcpd's own plant.

Every figure of the peer table (bench.peers) comes from a handful of hand-made plants, and
fcpd's defaults were chosen on them. This asks how the tuner does on plants it was not
tuned on: ``family-1`` ... ``family-N`` (bench/plants.py) each draw every constant of the
plant (stiffness, melt, delays, ripple, noise, drift) at random within a plausible range.
Each plant is tuned by every method for W windows from the same seed, as in the peer
benchmark, and scored against that plant's own f* (the best true cost any method's
controllers reached, refined locally).

    python -m bench.family --plants 20 --runs bench/results/family/runs.jsonl
    python -m bench.family --report --runs bench/results/family/runs.jsonl

The report prints the methods' scores over the family (medians and P90s over the plants),
how many plants fcpd settles sooner and later than each peer, and one line per plant; it
writes them to BENCHMARKS.md unless ``--no-write``.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from bench import peers
from bench.benchmarks_md import ROOT, write_section
from bench.plants import FAMILY_PREFIX, plant_overrides
from bench.scoring import band_cells, median_cell, p90, percent_cell

DEFAULT_METHODS = ("fcpd", "random", "optuna-tpe", "skopt-gp", "bayes-opt")
SECTION = "family"
TITLE = "A family of random plants (`python -m bench.family`)"


def family_records(runs: Path) -> list[dict[str, Any]]:
    """The runs of ``runs`` on family plants."""
    return [r for r in peers.load(runs) if str(r["plant"]).startswith(FAMILY_PREFIX)]


def summary(scored: dict[str, Any]) -> str:
    """The methods' scores over every plant, and fcpd against each peer plant by plant."""
    by: dict[str, dict[tuple[str, float, int], dict[str, Any]]] = defaultdict(dict)
    horizon = 0
    for g in scored.values():
        for r in g["runs"]:
            # A runs file may hold a plant at two references: both are prints.
            by[r["method"]][(g["plant"], g["reference_n"], r["seed"])] = r
            horizon = len(r["curve"])
    lines = ["| method | prints | to 10 %: median | P90 | to 5 %: median | P90 |"
             " regret @20 | @60: median | P90 | unstable | fcpd sooner / later |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    mine = by.get("fcpd", {})
    for name, runs in by.items():
        rs = list(runs.values())
        pair = "—"
        if name != "fcpd" and mine:
            both = [k for k in runs if k in mine]
            sooner = sum(mine[k]["w10"] < runs[k]["w10"] for k in both)
            later = sum(mine[k]["w10"] > runs[k]["w10"] for k in both)
            pair = f"{sooner} / {later}"
        cells = [*band_cells(rs, horizon), percent_cell(p90([r["regret60"] for r in rs])),
                 percent_cell(float(np.mean([r["unstable"] for r in rs]))), pair]
        lines.append(f"| {name} | {len(rs)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_plant(scored: dict[str, Any]) -> str:
    """One line per plant: its main constants, f* and where, and each method's windows."""
    names = sorted({r["method"] for g in scored.values() for r in g["runs"]},
                   key=lambda n: (n != "fcpd", n))
    head = ("| plant | k_ref (N/mm) | C (N) | actuator delay (ms) | drift (mN/window) |"
            " noise (mN) | f* (N) | at (Kp, Ki, Kd, Kdd) | "
            + " | ".join(f"{n}: to 10 %" for n in names) + " |")
    lines = [head, "|" + "---|" * (8 + len(names))]
    groups = sorted(scored.values(),
                    key=lambda g: (int(g["plant"][len(FAMILY_PREFIX):]), g["reference_n"]))
    refs = Counter(g["plant"] for g in groups)
    for g in groups:
        sim = plant_overrides(g["plant"])["sim"]
        # A plant tuned at more than one reference gets a line per reference, named so.
        label = g["plant"] + (f" at {g['reference_n']:g} N" if refs[g["plant"]] > 1 else "")
        horizon = len(g["runs"][0]["curve"])
        cells = []
        for n in names:
            w = [r["w10"] for r in g["runs"] if r["method"] == n]
            cells.append(median_cell(w, horizon) if w else "")
        gs = ", ".join(f"{v:.1f}" for v in g["g_star"])
        lines.append(
            f"| {label} | {sim['plant']['k_ref_n_mm']:.1f} | {sim['plant']['c_n']:.2f} |"
            f" {1e3 * sim['actuator']['delay_s']:.1f} |"
            f" {1e3 * sim['sensor']['drift_per_10s_n']:.1f} |"
            f" {1e3 * sim['sensor']['noise_rms_n']:.1f} | {g['f_star']:.4f} | ({gs}) | "
            + " | ".join(cells) + " |")
    return "\n".join(lines)


def report(runs: Path, write: bool, jobs: int) -> str:
    """Score the family runs of ``runs``, print the tables and (``write``) put them in
    BENCHMARKS.md; the scores go to ``family-scored.json`` beside the runs."""
    records = family_records(runs)
    if not records:
        raise SystemExit(f"no family runs in {runs}: run python -m bench.family first")
    scored = peers.score(records, jobs=jobs)
    (runs.parent / "family-scored.json").write_text(json.dumps(scored), encoding="utf-8")
    refs = sorted({g["reference_n"] for g in scored.values()})
    seeds = sorted({r["seed"] for g in scored.values() for r in g["runs"]})
    body = (f"{len(scored)} plants at F_r = {', '.join(f'{r:g}' for r in refs)} N, seeds"
            f" {', '.join(map(str, seeds))}; each plant scored against its own f*.\n\n"
            + summary(scored) + "\n\n" + per_plant(scored))
    print(body)
    if write:
        where = peers.shown_path(runs)
        intro = (f"`python -m bench.family --report --runs {where}` (methodology in"
                 " docs/benchmarks.md). ")
        write_section(SECTION, TITLE, intro + body)
    return body


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", type=int, default=20, help="plants family-1 .. family-N")
    ap.add_argument("--first-plant", type=int, default=1)
    ap.add_argument("--reference", type=float, default=0.3, help="F_r (N) of every print")
    ap.add_argument("--seeds", type=int, default=1, help="seeds 1..N on every plant")
    ap.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS))
    ap.add_argument("--windows", type=int, default=60)
    ap.add_argument("--runs", type=Path,
                    default=ROOT / "bench" / "results" / "family" / "runs.jsonl")
    peers.add_pass_arguments(ap, "with --report: score the plants in N processes")
    a = ap.parse_args()
    if a.first_plant < 1 or a.plants < 1:
        ap.error("--first-plant and --plants must be at least 1")
    if a.report:
        report(a.runs, not a.no_write, a.jobs)
        return
    overrides = peers.overrides_or_exit(ap, a.set)
    for k in range(a.first_plant, a.first_plant + a.plants):
        peers.run_all(a.runs, f"{FAMILY_PREFIX}{k}", [a.reference],
                      list(range(1, a.seeds + 1)), a.methods, a.windows, overrides)


if __name__ == "__main__":
    main()
