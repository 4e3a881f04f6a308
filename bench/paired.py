"""Paired comparison of two scored passes of one method: is variant B better than A?

Two passes of fcpd that differ by one change run the same plants, references and seeds, so
they can be compared print by print instead of median against median. This reads two
``peers-scored.json`` files (written by ``python -m bench.peers --report``), rescores both
against a common f* (the lower of the two passes' estimates, which differ by a few tenths of
a percent because each pass searches f* from its own incumbents), and prints per (plant,
reference): medians and P90 of windows to 10 % and of regret at the last window, how many
prints B settles sooner / later than A, and a paired bootstrap interval of the change in the
median windows to 10 % (seeds resampled together, 4000 draws, seeded).

    python -m bench.peers --methods fcpd --seeds 40 --runs bench/results/a/runs.jsonl
    python -m bench.peers --report --no-write --runs bench/results/a/runs.jsonl
    (the same for b)
    python -m bench.paired bench/results/a/peers-scored.json bench/results/b/peers-scored.json

Either side may also be the per-run curves of ``python -m bench.incumbent_gap --out`` (one
plant and reference each), and either may join several files with commas (seeds 1–40 and
41–80 of one pass, say): ``python -m bench.paired base-1.json,base-41.json new-1.json,new-41.json``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.scoring import median_windows, p90, windows_cell, windows_to

BOOTSTRAP_DRAWS = 4000


def _scores(group: dict[str, Any], method: str, f_star: float) -> dict[int, tuple[int, float]]:
    """Per seed: (windows to 10 %, regret at the last window) against ``f_star``."""
    out = {}
    for r in group["runs"]:
        if r["method"] != method:
            continue
        # The stored curve is the regret against the pass's own f*.
        cost = (np.asarray(r["curve"]) + 1.0) * group["f_star"] / f_star
        out[int(r["seed"])] = (windows_to(cost, 1.0, 0.1), float(cost[-1] - 1.0))
    return out


def from_gap(curves: dict[str, Any], name: str) -> dict[str, Any]:
    """An ``incumbent_gap --out`` file as a scored pass of one group: its incumbent curve
    (cost ÷ f*) becomes the regret curve a peers-scored.json run carries. Files written
    before the case and method were recorded fall back to "incumbent_gap" and "fcpd"."""
    runs = [{"method": curves.get("method", "fcpd"), "seed": r["seed"],
             "curve": [c - 1.0 for c in r["incumbent"]]} for r in curves["runs"]]
    if not runs:
        raise ValueError(f"{name}: no runs")
    return {curves.get("case", "incumbent_gap"): {"f_star": curves["f_star"], "runs": runs}}


def load_pass(paths: Sequence[Path]) -> dict[str, Any]:
    """One pass from one or more files (peers-scored.json or ``incumbent_gap --out``),
    the groups of all merged. A group in two files must have the same f* and no seed of
    the same method twice; ValueError, naming the file, otherwise."""
    merged: dict[str, Any] = {}
    for path in paths:
        data = json.loads(path.read_text(encoding="utf-8"))
        groups = from_gap(data, str(path)) if "summary" in data else data
        for key, group in groups.items():
            if key not in merged:
                merged[key] = {"f_star": group["f_star"], "runs": list(group["runs"])}
                continue
            have = merged[key]
            if group["f_star"] != have["f_star"]:
                raise ValueError(f"{path}: f* of {key} is {group['f_star']:g},"
                                 f" {have['f_star']:g} in the files before it")
            seen = {(r["method"], r["seed"]) for r in have["runs"]}
            twice = sorted(r["seed"] for r in group["runs"] if (r["method"], r["seed"]) in seen)
            if twice:
                shown = ", ".join(map(str, twice[:5])) + (", ..." if len(twice) > 5 else "")
                raise ValueError(f"{path}: seeds {shown} of {key} are already in the files"
                                 " before it")
            have["runs"].extend(group["runs"])
    return merged


def _draw_medians(values: np.ndarray, horizon: int | None) -> np.ndarray:
    """The median of each row; with ``horizon``, by :func:`bench.scoring.median_windows`'s
    rule (horizon + 1 when the upper middle run never settled), as the tables show it."""
    med: np.ndarray = np.median(values, axis=1)
    if horizon is not None:
        upper = np.sort(values, axis=1)[:, values.shape[1] // 2]
        med = np.where(upper > horizon, float(horizon + 1), med)
    return med


def median_change_ci90(wa: np.ndarray, wb: np.ndarray, rng: np.random.Generator,
                       horizon: int | None = None) -> tuple[float, float]:
    """90 % bootstrap interval of median(wb) − median(wa), the seeds (the common index of
    ``wa`` and ``wb``) resampled together, ``BOOTSTRAP_DRAWS`` draws from ``rng``. With
    ``horizon`` (window counts, a never-settled run counted horizon + 1) each draw's median
    follows the tables' rule (until 2026-12-21 a plain median, which could fall between a
    count and the stand-in)."""
    draws = rng.integers(0, len(wa), (BOOTSTRAP_DRAWS, len(wa)))
    diff = _draw_medians(wb[draws], horizon) - _draw_medians(wa[draws], horizon)
    lo, hi = np.percentile(diff, [5, 95])
    return float(lo), float(hi)


def one_horizon(lengths: set[int], what: str) -> int:
    """The one number of windows of the runs compared; a ValueError naming ``what`` when
    they differ. A never-settled print counts horizon + 1, so counts of different horizons
    do not compare (a pass of 10 windows read as settling at 11 against one of 20)."""
    if len(lengths) != 1:
        raise ValueError(f"{what}: the passes' runs have different numbers of windows"
                         f" ({', '.join(map(str, sorted(lengths)))}): compare passes of"
                         " one length")
    return next(iter(lengths))


def compare(a: dict[str, Any], b: dict[str, Any], method_a: str, method_b: str,
            seed: int = 0) -> list[dict[str, Any]]:
    """One row per (plant, reference) the two scored passes share."""
    rng = np.random.default_rng(seed)
    rows = []
    for key, ga in a.items():
        if key not in b:
            continue
        gb = b[key]
        f_star = min(ga["f_star"], gb["f_star"])
        sa, sb = _scores(ga, method_a, f_star), _scores(gb, method_b, f_star)
        seeds = sorted(set(sa) & set(sb))
        if not seeds:
            continue
        wa = np.array([sa[s][0] for s in seeds])
        wb = np.array([sb[s][0] for s in seeds])
        ra = np.array([sa[s][1] for s in seeds])
        rb = np.array([sb[s][1] for s in seeds])
        horizon = one_horizon({len(r["curve"]) for g in (ga, gb) for r in g["runs"]}, key)
        lo, hi = median_change_ci90(wa, wb, rng, horizon)
        rows.append({
            "group": key, "seeds": len(seeds), "windows": horizon,
            "w10": (median_windows(wa, horizon), median_windows(wb, horizon)),
            "w10_p90": (p90(wa), p90(wb)),
            "regret": (float(np.median(ra)), float(np.median(rb))),
            "regret_p90": (p90(ra), p90(rb)),
            "sooner_later": (int(np.sum(wb < wa)), int(np.sum(wb > wa))),
            "regret_lower_higher": (int(np.sum(rb < ra)), int(np.sum(rb > ra))),
            "w10_diff_ci90": (lo, hi),
        })
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    """The comparison as a Markdown table (A / B in each cell)."""
    w = windows_cell
    lines = ["| plant, F_r | seeds | to 10 %, median A / B | P90 A / B | regret, median A / B"
             " | P90 A / B | prints B sooner / later | 90 % CI of B − A, median to 10 %"
             " | prints B lower / higher regret |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        n = r["windows"]
        lines.append(
            f"| {r['group'].replace('/', ', ')} N | {r['seeds']}"
            f" | {w(r['w10'][0], n)} / {w(r['w10'][1], n)}"
            f" | {w(r['w10_p90'][0], n)} / {w(r['w10_p90'][1], n)}"
            f" | {100 * r['regret'][0]:.1f} / {100 * r['regret'][1]:.1f} %"
            f" | {100 * r['regret_p90'][0]:.0f} / {100 * r['regret_p90'][1]:.0f} %"
            f" | {r['sooner_later'][0]} / {r['sooner_later'][1]}"
            f" | {r['w10_diff_ci90'][0]:+.0f} to {r['w10_diff_ci90'][1]:+.0f}"
            f" | {r['regret_lower_higher'][0]} / {r['regret_lower_higher'][1]} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="pass A (the baseline): peers-scored.json or incumbent_gap"
                    " --out files, several joined by commas")
    ap.add_argument("b", help="pass B (the variant), the same way")
    ap.add_argument("--method", default="fcpd", help="method compared in A (and B)")
    ap.add_argument("--method-b", default=None, help="method in B, if named differently")
    args = ap.parse_args()
    try:
        a, b = (load_pass([Path(p) for p in side.split(",")]) for side in (args.a, args.b))
    except (OSError, ValueError, KeyError) as exc:
        ap.error(f"cannot read a pass: {exc}")
    rows = compare(a, b, args.method, args.method_b or args.method)
    if not rows:
        ap.error("the two passes share no group with runs of the method")
    print(table(rows))


if __name__ == "__main__":
    main()
