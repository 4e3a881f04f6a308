"""Transfer learning: windows to 10 % of f* with and without earlier prints (paper, Table II/III).

The earlier prints are fcpd's own no-transfer runs from the peer benchmark's runs file (the
same seed at the source references: every window of them, as the trial store would hold),
and so is the no-transfer baseline at the target. Each transfer run is a fresh print at
the target reference and seed, tuned by ``Tuner(..., prior=...)`` for W windows, scored by
true expected RMSE against the same f* as the peer benchmark (bench/results/
peers-scored.json, else computed here the same way).

Cases: the paper's three (0.3 N from 0.4 N, 0.3 N from 0.2 N, 0.2 N from 0.3 + 0.4 N), a
bracketed one (0.3 N from 0.2 + 0.4 N) and a misleading one: the stiff plant at 0.3 N
with a prior from the default plant at 0.2 + 0.4 N (bracketing, so nothing in the
references warns the tuner). ``--cases "soft 0.3 from 0.2" "soft 0.2 from 0.3"``: the two
extrapolations on the soft plant, which no default was chosen on; their runs file needs
fcpd's soft-plant prints at 0.2 and 0.3 N (``bench.peers --plant soft``).

    python -m bench.transfer --seeds 3 --guards rank calibration none
    python -m bench.transfer --seeds 20 --guards rank   # then --report
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench import methods
from bench.benchmarks_md import ROOT, write_section
from bench.incumbent_gap import f_star_of
from bench.paired import median_change_ci90, one_horizon
from bench.peers import DEFAULT_RUNS, load
from bench.plants import plant_config
from bench.scoring import median_windows, p90, windows_cell, windows_to
from bench.truecost import TrueCost
from fcpd.loop.gains import Gains
from fcpd.tuner.bo import PriorTrial

# name: (target plant, target F_r, [(source plant, source F_r)], kind)
CASES: dict[str, tuple[str, float, list[tuple[str, float]], str]] = {
    "0.3 from 0.4": ("default", 0.3, [("default", 0.4)], "extrapolating"),
    "0.3 from 0.2": ("default", 0.3, [("default", 0.2)], "extrapolating"),
    "0.2 from 0.3+0.4": ("default", 0.2, [("default", 0.3), ("default", 0.4)],
                         "extrapolating"),
    "0.3 from 0.2+0.4": ("default", 0.3, [("default", 0.2), ("default", 0.4)], "bracketed"),
    "stiff 0.3 from default 0.2+0.4": ("stiff", 0.3, [("default", 0.2), ("default", 0.4)],
                                       "misleading"),
    # On the soft plant, which no default was chosen on (bench/plants.py); not in the
    # default set, since its earlier prints are not in the peers table's runs file.
    "soft 0.3 from 0.2": ("soft", 0.3, [("soft", 0.2)], "extrapolating"),
    "soft 0.2 from 0.3": ("soft", 0.2, [("soft", 0.3)], "extrapolating"),
}
# The cases a run without --cases takes: the paper's three, bracketed and misleading.
DEFAULT_CASES = tuple(c for c in CASES if CASES[c][0] != "soft")
OPT_IN_CASES = tuple(c for c in CASES if c not in DEFAULT_CASES)
TRANSFER_RUNS = ROOT / "bench" / "results" / "transfer.jsonl"


def _fcpd_runs(runs: Path) -> dict[tuple[str, float, int], dict[str, Any]]:
    return {(r["plant"], r["reference_n"], r["seed"]): r for r in load(runs)
            if r["method"] == "fcpd"}


def prior_of(run: dict[str, Any]) -> list[PriorTrial]:
    ref = run["reference_n"]
    return [PriorTrial(Gains(*w["gains"]), ref, w["rmse_n"] / ref) for w in run["windows"]]


def run_cases(runs: Path, out: Path, seeds: list[int], guards: list[str], windows: int,
              cases: list[str], overrides: dict[str, Any] | None = None,
              prior_seed_offset: int = 0) -> None:
    """Run every (case, seed, guard) not yet in ``out``; ``overrides``: tuner config
    values for the transfer runs (the sources and the no-transfer baseline are what
    ``runs`` holds). Use a separate ``out`` per set of overrides.

    The earlier prints of seed s's transfer run are the source runs of seed s +
    ``prior_seed_offset``. With 0 (the default, and the published table) they share the
    new print's sensor noise, drift path and ripple phases, which a real store's earlier
    prints would not; an offset makes them other prints."""
    from threadpoolctl import threadpool_limits

    base = _fcpd_runs(runs)
    done = {(r["case"], r["seed"], r["guard"]) for r in load(out)}
    out.parent.mkdir(parents=True, exist_ok=True)
    with threadpool_limits(1), out.open("a", encoding="utf-8") as fh:
        for seed in seeds:
            for case in cases:
                plant, ref, sources, _ = CASES[case]
                src = [base.get((p, r, seed + prior_seed_offset)) for p, r in sources]
                if any(s is None for s in src):
                    print(f"{case} seed {seed}: no fcpd run at a source; skipped", flush=True)
                    continue
                prior = [t for s in src if s is not None for t in prior_of(s)]
                cfg = plant_config(plant, ref)
                for guard in guards:
                    if (case, seed, guard) in done:
                        continue
                    t = time.perf_counter()
                    m = methods.FcpdMethod(cfg, seed, prior=prior,
                                           tuner_overrides={**(overrides or {}),
                                                            "transfer_guard": guard})
                    rows = methods.run(m, cfg, seed, windows)
                    rec = {"case": case, "seed": seed, "guard": guard, "windows": rows,
                           "tuner_overrides": overrides or {},
                           "prior_seed_offset": prior_seed_offset,
                           "wall_s": round(time.perf_counter() - t, 2)}
                    fh.write(json.dumps(rec) + "\n")
                    fh.flush()
                    print(f"{case} seed {seed} guard {guard}: {rec['wall_s']} s, first window"
                          f" {rows[0]['rmse_n']:.4f} N", flush=True)


def report(runs: Path, out: Path, write: bool) -> str:
    base = _fcpd_runs(runs)
    recs = load(out)
    scored = runs.parent / "peers-scored.json"
    by_case: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in recs:
        by_case[r["case"]].append(r)
    lines = ["| case | kind | guard | seeds | to 10 %: median | P90 | no transfer: median |"
             " P90 | ratio of medians | first window / f* (median) | regret @W |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for case, rs in by_case.items():
        plant, ref, _, kind = CASES[case]
        tc = TrueCost(plant_config(plant, ref), ref)
        try:
            f_star: float | None = f_star_of(scored, plant, ref)
        except LookupError:
            f_star = None
        curves = {(r["seed"], r["guard"]): np.array([tc(Gains(*w["incumbent"]))
                                                     for w in r["windows"]]) for r in rs}
        horizon = len(rs[0]["windows"])
        seeds = sorted({r["seed"] for r in rs})
        cold = {s: np.array([tc(Gains(*w["incumbent"]))
                             for w in base[(plant, ref, s)]["windows"][:horizon]])
                for s in seeds if (plant, ref, s) in base}
        if f_star is None:  # no peer scoring: the best of what these runs found, refined
            ranked = sorted(tc.cache.items(), key=lambda kv: kv[1])[:3]
            f_star = tc.refine([Gains(*k) for k, _ in ranked])[1]
        f_star = min(f_star, *tc.cache.values())
        w_cold = [windows_to(c, f_star, 0.10) for c in cold.values()]
        for guard in sorted({r["guard"] for r in rs}):
            cs = [c for (s, g), c in curves.items() if g == guard]
            w = [windows_to(c, f_star, 0.10) for c in cs]
            first = [c[0] / f_star for c in cs]
            med, med_cold = median_windows(w, horizon), median_windows(w_cold, horizon)
            cell = windows_cell
            lines.append(
                f"| {case} | {kind} | {guard} | {len(cs)} | {cell(med, horizon)} |"
                f" {cell(p90(w), horizon)} | {cell(med_cold, horizon)} |"
                f" {cell(p90(w_cold), horizon)} | {med / med_cold:.2f} |"
                f" {np.median(first):.2f} |"
                f" {100 * np.median([c[-1] / f_star - 1 for c in cs]):.1f} % |")
    body = "\n".join(lines)
    print(body)
    if write:
        intro = (f"`python -m bench.transfer --report`: W = {horizon} windows per transfer run"
                 " (no-transfer figures use the same first W windows of the peer"
                 " benchmark's fcpd runs); windows to 10 %: first window from which the"
                 " incumbent's true expected RMSE stays within 10 % of f* through window W"
                 f" (>{horizon}: never; the ratio counts a never as {horizon + 1})."
                 " Methodology: docs/benchmarks.md.\n\n")
        write_section("transfer", "Transfer learning (`python -m bench.transfer`)",
                      intro + body)
    return body


def paired_windows(a: dict[int, int], b: dict[int, int], horizon: int) -> dict[str, Any]:
    """Windows to 10 % of two passes over the same seeds (seed → windows, horizon + 1 for a
    print that never settled): medians (:func:`bench.scoring.median_windows`), a 90 %
    bootstrap interval of the change in median, P90s, the share settled by window 3, and
    the seeds B settles sooner and later than A."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return {"seeds": 0}
    wa, wb = np.array([a[s] for s in seeds]), np.array([b[s] for s in seeds])
    return {"seeds": len(seeds),
            "median": (median_windows(wa, horizon), median_windows(wb, horizon)),
            "median_change_ci90": median_change_ci90(wa, wb, np.random.default_rng(0),
                                                     horizon),
            "p90": (p90(wa), p90(wb)),
            "within_3": (float(np.mean(wa <= 3)), float(np.mean(wb <= 3))),
            "sooner": int((wb < wa).sum()), "later": int((wb > wa).sum())}


def seed_windows(recs: list[dict[str, Any]], case: str, true_cost: Callable[[Gains], float],
                 f_star: float) -> dict[int, int]:
    """Windows to 10 % of f* of each seed's print of ``case`` in one pass; a seed twice
    (two files of one pass that overlap) is a ValueError."""
    out: dict[int, int] = {}
    for r in (r for r in recs if r["case"] == case):
        if r["seed"] in out:
            raise ValueError(f"{case}: seed {r['seed']} twice in one pass")
        curve = np.array([true_cost(Gains(*x["incumbent"])) for x in r["windows"]])
        out[r["seed"]] = windows_to(curve, f_star, 0.10)
    return out


def compare(runs: Path, a: Path, b: Path) -> str:
    """Two transfer passes compared print by print, case by case, both against the peer
    table's f* (one f* for both, unlike ``report``, which lowers it to the cheapest
    controller one pass's prints tried). Each pass is an ``--out`` file, or several
    joined with commas (one pass's seed sets); a missing file is a ValueError."""
    scored = runs.parent / "peers-scored.json"
    parts = [[Path(p) for p in str(side).split(",")] for side in (a, b)]
    missing = [str(p) for side in parts for p in side if not p.is_file()]
    if missing:
        raise ValueError(f"no such file: {', '.join(missing)}")
    passes = [[r for p in side for r in load(p)] for side in parts]
    lines = ["| case | seeds | to 10 %: median A / B | 90 % CI of B − A | P90 A / B |"
             " by window 3 A / B | B sooner / later |", "|---|---|---|---|---|---|---|"]
    for case in [c for c in CASES
                 if all(any(r["case"] == c for r in recs) for recs in passes)]:
        plant, ref, _, _ = CASES[case]
        f_star = f_star_of(scored, plant, ref)  # LookupError names the file and the case
        tc = TrueCost(plant_config(plant, ref), ref)
        w = [seed_windows(recs, case, tc, f_star) for recs in passes]
        horizon = one_horizon({len(r["windows"]) for recs in passes for r in recs
                               if r["case"] == case}, case)
        c = paired_windows(w[0], w[1], horizon)
        if not c["seeds"]:
            continue
        lo, hi = c["median_change_ci90"]
        lines.append(f"| {case} | {c['seeds']} | {windows_cell(c['median'][0], horizon)} /"
                     f" {windows_cell(c['median'][1], horizon)} |"
                     f" {lo:+g} to {hi:+g} | {c['p90'][0]:g} / {c['p90'][1]:g} |"
                     f" {c['within_3'][0]:.0%} / {c['within_3'][1]:.0%} |"
                     f" {c['sooner']} / {c['later']} |")
    body = "\n".join(lines)
    print(body)
    return body


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--guards", nargs="+", default=["rank"])
    ap.add_argument("--cases", nargs="+", default=list(DEFAULT_CASES), choices=list(CASES),
                    metavar="CASE", help=f"default: {', '.join(DEFAULT_CASES)};"
                                         f" also: {', '.join(OPT_IN_CASES)}")
    ap.add_argument("--windows", type=int, default=30)
    ap.add_argument("--prior-seed-offset", type=int, default=0, metavar="K",
                    help="take seed s's earlier prints from the source runs of seed s + K"
                    " (0: the same seed, whose sensor noise and drift they share)")
    ap.add_argument("--runs", type=Path, default=DEFAULT_RUNS)
    ap.add_argument("--out", type=Path, default=TRANSFER_RUNS)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON",
                    help="tuner config overrides for the transfer runs, e.g."
                         " incumbent_margin=0 (give them their own --out)")
    ap.add_argument("--report", action="store_true")
    ap.add_argument("--compare", type=Path, metavar="OUT_B",
                    help="compare --out (A) with this pass (B) print by print, per case")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    if args.report:
        report(args.runs, args.out, not args.no_write)
        return
    if args.compare:
        try:
            compare(args.runs, args.out, args.compare)
        except LookupError as exc:
            ap.error(f"--runs: {exc}")
        except ValueError as exc:
            ap.error(f"--out / --compare: {exc}")
        return
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    overrides = methods.parse_overrides(args.set)
    run_cases(args.runs, args.out, seeds, args.guards, args.windows, args.cases, overrides,
              args.prior_seed_offset)


if __name__ == "__main__":
    main()
