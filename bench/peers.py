"""Sample efficiency of fcpd's tuner against the optimisers a user could script instead.

Every method tunes the same simulated print (same plant, seed and reference): a sequential
ask/tell over W windows, each window deploying one controller on the running print, as the
daemon does. Runs go to a JSON-lines file (one line per plant, reference, seed and method;
existing lines are skipped, so a run can be resumed or extended); ``--report`` scores them
by *true expected* RMSE (bench/truecost.py) and writes the table to BENCHMARKS.md.

    python -m bench.peers --seeds 3 --references 0.2 0.3           # a small pass
    python -m bench.peers --seeds 20 --references 0.1 0.2 0.3 0.4  # the full pass
    python -m bench.peers --plant stiff --seeds 20 --references 0.3
    python -m bench.peers --report                                  # table + BENCHMARKS.md
    python -m bench.peers --report --f-star-from bench/results/peers-scored.json --runs F

Scores, per run (window w = 1..W; c_w = true cost of the incumbent after window w):
windows to 10 % = the first w from which c_w ≤ 1.1 f* holds through window W (W + 1 when it
never settles); the same at 5 %; regret at w = c_w / f* − 1; unstable share = windows whose
observed RMSE exceeds F_r / 2 (the force error is the size of the force itself).
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench import methods
from bench.benchmarks_md import ROOT, write_section
from bench.fastplant import self_check
from bench.plants import plant_config
from bench.scoring import band_cells, f_stars_of, percent_cell, windows_to
from bench.truecost import TrueCost
from fcpd.config import ConfigError, load_default_config
from fcpd.loop.gains import Gains

DEFAULT_RUNS = ROOT / "bench" / "results" / "peers.jsonl"
UNSTABLE_FRACTION_OF_REF = 0.5


def run_all(out: Path, plant: str, references: Sequence[float], seeds: Sequence[int],
            names: Sequence[str], windows: int,
            tuner_overrides: dict[str, Any] | None = None) -> None:
    """Run every (reference, seed, method) not yet in ``out``; append one line each.

    ``tuner_overrides`` (a benchmark's ``--set``) replace ``[tuner]`` keys of the config
    every method is built from, and are recorded in each run. One runs file holds one
    variant: ``out`` with runs of other overrides is refused (SystemExit), since the
    scores key runs by plant, reference, method and seed alone.
    """
    from threadpoolctl import threadpool_limits

    overrides = tuner_overrides or {}
    existing = load(out)
    other = sorted({json.dumps(r.get("tuner_overrides", {}), sort_keys=True)
                    for r in existing} - {json.dumps(overrides, sort_keys=True)})
    if other:
        raise SystemExit(f"{out} holds runs with other tuner overrides ({'; '.join(other)})"
                         f" than {json.dumps(overrides, sort_keys=True)}: give each variant"
                         " its own --runs file")
    done = {(r["plant"], r["reference_n"], r["seed"], r["method"]) for r in existing}
    out.parent.mkdir(parents=True, exist_ok=True)
    self_check(plant_config(plant, references[0]))
    with threadpool_limits(1), out.open("a", encoding="utf-8") as fh:
        # Seed-major, so a pass cut short still has every method on the seeds it did.
        for seed in seeds:
            for ref in references:
                cfg = plant_config(plant, ref)
                if overrides:
                    cfg = cfg.with_overrides({"tuner": overrides}, "--set")
                for name in names:
                    if (plant, ref, seed, name) in done:
                        continue
                    t = time.perf_counter()
                    rows = methods.run(methods.make(name, cfg, seed), cfg, seed, windows)
                    rec = {"plant": plant, "reference_n": ref, "seed": seed, "method": name,
                           "windows": rows, "wall_s": round(time.perf_counter() - t, 2)}
                    if overrides:
                        rec["tuner_overrides"] = overrides
                    fh.write(json.dumps(rec) + "\n")
                    fh.flush()
                    print(f"{plant} {ref:g} N seed {seed} {name}: {rec['wall_s']} s, best"
                          f" observed {min(r['rmse_n'] for r in rows):.4f} N", flush=True)


def checked_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """``--set KEY=JSON`` pairs as ``[tuner]`` overrides, checked against the config
    before any run starts: a malformed pair raises ValueError, an unknown key or a bad
    value ConfigError, each naming it."""
    overrides = methods.parse_overrides(pairs)
    if overrides:
        load_default_config().with_overrides({"tuner": overrides}, "--set")
    return overrides


def add_pass_arguments(ap: argparse.ArgumentParser, jobs_help: str) -> None:
    """The options a pass's command shares with bench.family: --report, --no-write,
    --jobs and --set."""
    ap.add_argument("--report", action="store_true", help="score the runs file and write")
    ap.add_argument("--no-write", action="store_true", help="with --report: print only")
    ap.add_argument("--jobs", type=int, default=1, help=jobs_help)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON",
                    help="[tuner] overrides for the runs, e.g. judge_gain_margin=0.1"
                         " (recorded in each run; one runs file per variant)")


def overrides_or_exit(ap: argparse.ArgumentParser, pairs: Sequence[str]) -> dict[str, Any]:
    """:func:`checked_overrides`, a bad pair or key ending the command as a usage error."""
    try:
        return checked_overrides(pairs)
    except (ValueError, ConfigError) as exc:
        ap.error(str(exc))


def load(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    with path.open(encoding="utf-8") as fh:
        return [json.loads(line) for line in fh if line.strip()]


def score(records: list[dict[str, Any]], refine_evals: int = 150,
          jobs: int = 1, f_stars: dict[str, float] | None = None) -> dict[str, Any]:
    """True-cost curves, f* and per-run scores for every (plant, reference), the
    (plant, reference) groups in ``jobs`` processes. ``f_stars`` ("plant/F_r" → N): score
    against these instead of estimating f* from the runs (runs of a few methods measured
    against the full table's f*); a case missing from it is an error naming the case."""
    groups: dict[tuple[str, float], list[dict[str, Any]]] = defaultdict(list)
    seen: set[tuple[str, float, str, int]] = set()
    for r in records:
        run_key = (r["plant"], r["reference_n"], r["method"], r["seed"])
        if run_key in seen:
            # Curves are keyed by method and seed: a second run would take the first's.
            raise SystemExit(f"{r['method']} seed {r['seed']} at {r['plant']}"
                             f" {r['reference_n']:g} N is in the runs twice (runs files"
                             " joined with an overlap?); keep one")
        seen.add(run_key)
        groups[(r["plant"], r["reference_n"])].append(r)
    items = sorted(groups.items())
    fixed: list[float | None] = []
    for (plant, ref), _ in items:
        key = f"{plant}/{ref:g}"
        if f_stars is not None and key not in f_stars:
            raise SystemExit(f"no f* for {key} in the given f* file (it has"
                             f" {', '.join(sorted(f_stars)) or 'none'})")
        fixed.append(None if f_stars is None else f_stars[key])
    if jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(jobs) as pool:
            parts = list(pool.map(_score_group, items, [refine_evals] * len(items), fixed))
    else:
        parts = [_score_group(item, refine_evals, f) for item, f in zip(items, fixed,
                                                                        strict=True)]
    return dict(parts)


def _score_group(item: tuple[tuple[str, float], list[dict[str, Any]]],
                 refine_evals: int, fixed_f_star: float | None = None
                 ) -> tuple[str, dict[str, Any]]:
    from threadpoolctl import threadpool_limits

    (plant, ref), recs = item
    with threadpool_limits(1):
        tc = TrueCost(plant_config(plant, ref), ref)
        curves = {}
        for r in recs:
            curves[(r["method"], r["seed"])] = np.array(
                [tc(Gains(*w["incumbent"])) for w in r["windows"]])
        g_star: list[float] | None
        if fixed_f_star is None:
            ranked = sorted(tc.cache.items(), key=lambda kv: kv[1])[:3]
            g_best, f_star = tc.refine([Gains(*k) for k, _ in ranked], refine_evals)
            g_star = list(g_best.as_tuple())
        else:
            f_star, g_star = fixed_f_star, None
            cheapest = min(tc.cache.values())
            if cheapest < f_star:
                # Scores are then below 0 % regret: say so rather than hide it.
                print(f"note: an incumbent of these runs costs {cheapest:.4f} N at {plant}"
                      f" {ref:g} N, below the given f* {f_star:.4f} N", flush=True)
        # The first controller of these runs: their --set overrides may name another.
        overrides = recs[0].get("tuner_overrides") or {}
        first_cfg = tc.cfg.with_overrides({"tuner": overrides}, "--set") if overrides else tc.cfg
        manual = tc(Gains(**first_cfg.tuner.first_gains().model_dump()))
        runs = []
        for r in recs:
            c = curves[(r["method"], r["seed"])]
            obs = np.array([w["rmse_n"] for w in r["windows"]])
            runs.append({
                "method": r["method"], "seed": r["seed"],
                "w10": windows_to(c, f_star, 0.10), "w5": windows_to(c, f_star, 0.05),
                "regret20": float(c[min(19, len(c) - 1)] / f_star - 1),
                "regret60": float(c[-1] / f_star - 1),
                "unstable": float(np.mean(obs > UNSTABLE_FRACTION_OF_REF * ref)),
                "curve": (c / f_star - 1).tolist(),
                "wall_s": r["wall_s"],
            })
        print(f"scored {plant} {ref:g} N: f* = {f_star:.4f} N"
              f" {'at ' + str(g_star) if g_star else '(given)'}"
              f" ({tc.evaluations} true-cost evaluations)", flush=True)
        return f"{plant}/{ref:g}", {"plant": plant, "reference_n": ref, "f_star": f_star,
                                    "g_star": g_star, "manual": manual,
                                    "true_evaluations": tc.evaluations, "runs": runs}


def table(scored: dict[str, Any]) -> str:
    lines = ["| plant | F_r | method | seeds | to 10 %: median | P90 | to 5 %: median | P90 |"
             " regret @20 | @60 | unstable | wall/run |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for g in scored.values():
        by: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for r in g["runs"]:
            by[r["method"]].append(r)
        for name in methods.METHODS:
            rs = by.get(name)
            if not rs:
                continue
            cells = [*band_cells(rs, len(rs[0]["curve"])),
                     percent_cell(float(np.mean([r["unstable"] for r in rs]))),
                     f"{np.mean([r['wall_s'] for r in rs]):.1f} s"]
            lines.append(f"| {g['plant']} | {g['reference_n']:g} | {name} | {len(rs)} | "
                         + " | ".join(cells) + " |")
    f_lines = ["", "| plant | F_r | f* (N) | at (Kp, Ki, Kd, Kdd) | manual controller (N) |",
               "|---|---|---|---|---|"]
    for g in scored.values():
        gs = ("(" + ", ".join(f"{v:.1f}" for v in g["g_star"]) + ")" if g["g_star"]
              else "given")
        f_lines.append(f"| {g['plant']} | {g['reference_n']:g} | {g['f_star']:.4f} | {gs} |"
                       f" {g['manual']:.4f} |")
    return "\n".join(lines + f_lines)


def plot(scored: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(scored)
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.4), squeeze=False)
    for ax, k in zip(axes[0], keys, strict=True):
        g = scored[k]
        by: dict[str, list[list[float]]] = defaultdict(list)
        for r in g["runs"]:
            by[r["method"]].append(r["curve"])
        for name in methods.METHODS:
            if name in by:
                med = np.median(np.array(by[name]), axis=0)
                ax.plot(np.arange(1, len(med) + 1), 100 * np.maximum(med, 1e-3), label=name,
                        lw=2.2 if name == "fcpd" else 1.2)
        ax.axhline(10, color="grey", ls=":", lw=1)
        ax.set_yscale("log")
        ax.set_title(f"{g['plant']} plant, F_r = {g['reference_n']:g} N")
        ax.set_xlabel("window")
    axes[0][0].set_ylabel("median regret of the incumbent (%)")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


SECTION = "peers"


def shown_path(path: Path) -> Path:
    """``path`` as BENCHMARKS.md names it: relative to the repository when inside it, else
    as given (a runs file kept elsewhere, such as a scratch directory)."""
    full = path.resolve()
    return full.relative_to(ROOT) if full.is_relative_to(ROOT) else path


RESCORED_SECTION = "peers-rescored"
RESCORED_TITLE = ("Re-runs scored against the peer table's f*"
                  " (`python -m bench.peers --f-star-from`)")


def report(runs: Path, write: bool, jobs: int = 1, f_star_from: Path | None = None) -> str:
    """Score ``runs``, print the table and (``write``) put it in BENCHMARKS.md; the scores
    go to ``peers-scored.json`` beside the runs. ``f_star_from`` (a scoring file such as
    bench/results/peers-scored.json): score against its f* instead of estimating it from
    these runs, so a few methods re-run at a later commit compare with the full table;
    the table then goes to a section of its own and leaves the peer table alone."""
    out = runs.parent / "peers-scored.json"
    f_stars = None
    if f_star_from is not None:
        if out.resolve() == f_star_from.resolve():
            raise SystemExit(f"{f_star_from}: the f* file would be overwritten by these"
                             " runs' scores (they go beside the runs file); keep the runs"
                             " in another directory")
        try:
            f_stars = f_stars_of(f_star_from)
        except LookupError as exc:
            raise SystemExit(str(exc)) from None
    scored = score(load(runs), jobs=jobs, f_stars=f_stars)
    out.write_text(json.dumps(scored), encoding="utf-8")
    body = table(scored)
    print(body)
    if write:
        seeds = sorted({r["seed"] for g in scored.values() for r in g["runs"]})
        where = shown_path(runs)
        bands = (" Windows to 10 % / 5 %: first window from which the incumbent's true"
                 " expected RMSE stays within that band of f* up to the last window (>W:"
                 " never settled); regret: incumbent's true cost / f* − 1 (median over"
                 " seeds); unstable: share of windows with RMSE > F_r / 2.")
        if f_star_from is not None:
            intro = (f"`python -m bench.peers --report --f-star-from"
                     f" {shown_path(f_star_from)} --runs {where}` (seeds"
                     f" {seeds[0]}–{seeds[-1]}): these runs scored against the f* of the"
                     f" peer table above, not against an f* of their own." + bands + "\n\n")
            write_section(RESCORED_SECTION, RESCORED_TITLE, intro + body)
            return body
        png = ROOT / "docs" / "img" / "peers.png"
        png.parent.mkdir(parents=True, exist_ok=True)
        plot(scored, png)
        intro = (
            f"`python -m bench.peers --report` over the runs in `{where}`"
            f" (seeds {seeds[0]}–{seeds[-1]}; methodology in docs/benchmarks.md)." + bands
            + " Plot: docs/img/peers.png.\n\n")
        write_section(SECTION, "Sample efficiency against peers (`python -m bench.peers`)",
                      intro + body)
    return body


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3, help="seeds 1..N")
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--references", type=float, nargs="+", default=[0.2, 0.3])
    ap.add_argument("--plant", default="default")
    ap.add_argument("--methods", nargs="+", default=list(methods.METHODS))
    ap.add_argument("--windows", type=int, default=60)
    ap.add_argument("--runs", type=Path, default=DEFAULT_RUNS)
    add_pass_arguments(ap, "with --report: score the (plant, reference) groups in N processes")
    ap.add_argument("--f-star-from", type=Path, metavar="SCORED",
                    help="with --report: score against this file's f* (such as"
                         " bench/results/peers-scored.json) instead of the runs' own")
    args = ap.parse_args()
    if args.f_star_from is not None and not args.report:
        ap.error("--f-star-from scores runs: it needs --report")
    if args.report:
        report(args.runs, not args.no_write, args.jobs, args.f_star_from)
        return
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    run_all(args.runs, args.plant, args.references, list(seeds), args.methods, args.windows,
            overrides_or_exit(ap, args.set))


if __name__ == "__main__":
    main()
