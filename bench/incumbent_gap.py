"""How much of a method's windows to 10 % is search and how much is choosing the incumbent.

For every run of one method at one plant and reference in a peer-benchmark runs file, the
true expected cost (bench.truecost) of *every* controller it ran, not only of its
incumbents. Two curves per run then compare:

* the incumbent's true cost, as the peer benchmark scores it;
* the best true cost among the controllers run so far: what a method that always knew
  which of its tried controllers is best would report (an oracle incumbent).

The oracle's windows to 10 % is the search alone; the difference to the incumbent's is
the price of judging controllers by their noisy windows. Scored against the f* of the
scoring file (``--scored``, from ``python -m bench.peers --report``).

``--in-print`` adds a third curve, what a judge that knew each tried controller's cost in
this print exactly would pick: the tried controller with the lowest cost *in this print*,
the mean over 16 moments of the print's own sensor drift path (bench.truecost with
``print_seed``), known for the whole print ahead. It is scored, like the others, by the
true cost over other prints, and costs a second true-cost evaluation of every tried
controller.

    python -m bench.incumbent_gap --runs bench/results/final6.jsonl --reference 0.3
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench.peers import load
from bench.plants import plant_config
from bench.scoring import f_stars_of, median_windows, p90, windows_cell, windows_to
from bench.truecost import TrueCost
from fcpd.loop.gains import Gains

# The incumbent curves ``gap`` can score, in the order they are reported.
CURVES = ("incumbent", "oracle", "in_print")


def in_print_choice(own: np.ndarray) -> np.ndarray:
    """After each window, the index of the tried controller with the lowest ``own`` cost
    so far (the first of equals)."""
    idx = np.zeros(len(own), dtype=int)
    for w in range(1, len(own)):
        idx[w] = w if own[w] < own[idx[w - 1]] else idx[w - 1]
    return idx


def gap(records: list[dict[str, Any]], true_cost: Callable[[Gains], float],
        f_star: float,
        own_cost: Callable[[int], Callable[[Gains], float]] | None = None) -> dict[str, Any]:
    """Per-run curves (÷ f*) and the summary of both incumbents (``true_cost``: a
    :class:`bench.truecost.TrueCost`, or any cost of gains). ``own_cost(seed)``: the cost
    of gains in the print of that seed; with it, a third incumbent, ``in_print``, the
    tried controller cheapest by that cost."""
    runs = []
    for r in records:
        gains = [Gains(*w["gains"]) for w in r["windows"]]
        tried = np.array([true_cost(g) for g in gains]) / f_star
        inc = np.array([true_cost(Gains(*w["incumbent"])) for w in r["windows"]]) / f_star
        oracle = np.minimum.accumulate(tried)
        run: dict[str, Any] = {
            "seed": r["seed"], "tried": tried.tolist(), "incumbent": inc.tolist(),
            "w10_incumbent": windows_to(inc, 1.0, 0.10),
            "w10_oracle": windows_to(oracle, 1.0, 0.10),
            "regret60_incumbent": float(inc[-1] - 1),
            "regret60_oracle": float(oracle[-1] - 1)}
        if own_cost is not None:
            cost = own_cost(int(r["seed"]))
            own = np.array([cost(g) for g in gains]) / f_star
            chosen = tried[in_print_choice(own)]
            run.update({"own": own.tolist(), "in_print": chosen.tolist(),
                        "w10_in_print": windows_to(chosen, 1.0, 0.10),
                        "regret60_in_print": float(chosen[-1] - 1)})
        runs.append(run)
    names = [n for n in CURVES if f"w10_{n}" in runs[0]] if runs else []
    horizon = len(records[0]["windows"]) if records else 0
    summary = {k: {"median": (median_windows([r[k] for r in runs], horizon)
                              if k.startswith("w10_") else float(np.median([r[k] for r in runs]))),
                   "p90": p90([r[k] for r in runs])}
               for n in names for k in (f"w10_{n}", f"regret60_{n}")}
    return {"f_star": f_star, "summary": summary, "runs": runs}


# Where ``python -m bench.peers --report`` writes f* by default (beside its runs file).
PEERS_SCORED = Path("bench/results/peers-scored.json")


def f_star_of(scored: Path, plant: str, reference_n: float) -> float:
    """The f* of (``plant``, ``reference_n``) in a peer scoring file; LookupError, naming
    the file, when the file or that case is missing or the file is not a scoring file
    (:func:`bench.scoring.f_stars_of`)."""
    key = f"{plant}/{reference_n:g}"
    cases = f_stars_of(scored)
    if key not in cases:
        raise LookupError(f"{scored}: no f* for {key}")
    return cases[key]


def case_runs(runs: Path, scored: Path, method: str, plant: str,
              reference_n: float) -> tuple[list[dict[str, Any]], float]:
    """``method``'s runs at (``plant``, ``reference_n``) in a runs file, in file order, and
    that case's f* from a peer scoring file; a clear exit when either is missing."""
    records = [r for r in load(runs) if r["method"] == method
               and r["plant"] == plant and r["reference_n"] == reference_n]
    if not records:
        raise SystemExit(f"{runs}: no {method} runs on the {plant} plant at"
                         f" {reference_n:g} N")
    try:
        return records, f_star_of(scored, plant, reference_n)
    except LookupError as exc:
        raise SystemExit(str(exc)) from None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--scored", type=Path, default=PEERS_SCORED)
    ap.add_argument("--method", default="fcpd")
    ap.add_argument("--plant", default="default")
    ap.add_argument("--reference", type=float, default=0.3)
    ap.add_argument("--out", type=Path, help="also write the per-run curves here (JSON)")
    ap.add_argument("--in-print", action="store_true",
                    help="add the in-print oracle (the module docstring says what it is)")
    a = ap.parse_args()
    from threadpoolctl import threadpool_limits

    records, f_star = case_runs(a.runs, a.scored, a.method, a.plant, a.reference)
    key = f"{a.plant}/{a.reference:g}"
    cfg = plant_config(a.plant, a.reference)

    def own(seed: int) -> TrueCost:
        return TrueCost(cfg, a.reference, print_seed=seed)

    with threadpool_limits(1):
        res = gap(records, TrueCost(cfg, a.reference), f_star,
                  own if a.in_print else None)
    s, horizon = res["summary"], len(records[0]["windows"])
    print(f"{a.method}, {key} N, {len(records)} runs: windows to 10 %, median / P90")
    for name in (n for n in CURVES if f"w10_{n}" in s):
        w, g = s[f"w10_{name}"], s[f"regret60_{name}"]
        print(f"  {name:9s} {windows_cell(w['median'], horizon)} /"
              f" {windows_cell(w['p90'], horizon)}; regret at the last window"
              f" {100 * g['median']:.1f} % (P90 {100 * g['p90']:.1f} %)")
    if a.out:
        # The case and method let bench.paired pair these curves with another pass's.
        a.out.write_text(json.dumps({"case": key, "method": a.method, **res}))


if __name__ == "__main__":
    main()
