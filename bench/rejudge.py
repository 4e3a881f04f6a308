"""Re-judge recorded fcpd prints with other tuner settings, on exactly the same windows.

An incumbent rule (which tried controller the tuner reports as best) does not change what
a print runs when it leaves EI's reference alone, as ``incumbent_margin`` does. So instead
of re-running prints, this replays each recorded print: a tuner with the overrides is
driven as the peer benchmark drives fcpd (bench.methods.run, incumbent read after each
ask), but every window deploys the recorded gains and reports the recorded RMSE. The GP
therefore sees the same data as in the print, and only the judgement differs. With no
overrides the replay reproduces the recorded incumbents exactly (tested), which is the
check that the replay is the print.

Each incumbent is scored by its true expected cost (bench.truecost), against the f* of a
peer scoring file; the recorded incumbents are scored the same way, side by side.

    python -m bench.rejudge --runs bench/results/knee-40/runs.jsonl \\
        --scored bench/results/knee-40/peers-scored.json --reference 0.3 \\
        --set incumbent_margin=0.08
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from bench import methods
from bench.fastplant import WindowResult
from bench.incumbent_gap import PEERS_SCORED, case_runs
from bench.methods import FcpdMethod, parse_overrides
from bench.plants import plant_config
from bench.scoring import median_cell, p90, windows_cell, windows_to
from bench.truecost import TrueCost
from fcpd.config import FcpdConfig
from fcpd.loop.gains import Gains


class _Replay(FcpdMethod):
    """fcpd's tuner, each of whose windows deploys the recorded controller."""

    def __init__(self, cfg: FcpdConfig, seed: int, rows: list[dict[str, Any]],
                 overrides: dict[str, Any]) -> None:
        super().__init__(cfg, seed, tuner_overrides=overrides)
        self.rows = rows

    def ask(self) -> Gains:
        super().ask()  # fits the model and judges the incumbent; its proposal is dropped
        return Gains(*self.rows[self.tuner.n_observations]["gains"])


def replay_overrides(record: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """The tuner settings a replay of ``record`` runs with: the run's own (a runs file of a
    ``--set`` pass records them), then ``overrides`` (``--set``) on top. The replay used to
    start from the defaults alone, so a variant's runs did not replay as recorded."""
    return {**record.get("tuner_overrides", {}), **overrides}


def replay(record: dict[str, Any], cfg: FcpdConfig,
           overrides: dict[str, Any] | None = None) -> list[Gains]:
    """The incumbent after each window of ``record`` (a peer-benchmark fcpd run) for a
    tuner with ``overrides``, told exactly the recorded windows."""
    rows = record["windows"]
    method = _Replay(cfg, int(record["seed"]), rows, overrides or {})

    def window(_: Gains) -> WindowResult:
        r = rows[method.tuner.n_observations]
        return WindowResult(r["rmse_n"], r["max_abs_error_n"], math.nan, math.nan)

    out = methods.run(method, cfg, int(record["seed"]), len(rows), window)
    return [Gains(*r["incumbent"]) for r in out]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--scored", type=Path, default=PEERS_SCORED)
    ap.add_argument("--plant", default="default")
    ap.add_argument("--reference", type=float, default=0.3)
    ap.add_argument("--seeds", type=int, default=0, help="only the first N runs (0: all)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON",
                    help="tuner config overrides, e.g. incumbent_margin=0.08")
    ap.add_argument("--out", type=Path,
                    help="also write each print's two curves of true cost / f* here (JSON)")
    a = ap.parse_args()
    from threadpoolctl import threadpool_limits

    overrides = parse_overrides(a.set)
    records, f_star = case_runs(a.runs, a.scored, "fcpd", a.plant, a.reference)
    records.sort(key=lambda r: r["seed"])
    if a.seeds:
        records = records[: a.seeds]
    key = f"{a.plant}/{a.reference:g}"
    cfg = plant_config(a.plant, a.reference)
    with threadpool_limits(1):
        tc = TrueCost(cfg, a.reference)
        scores: dict[str, list[tuple[int, float]]] = {"recorded": [], "replayed": []}
        per_print: list[dict[str, Any]] = []
        for r in records:
            curves = {
                "recorded": [Gains(*w["incumbent"]) for w in r["windows"]],
                "replayed": replay(r, cfg, replay_overrides(r, overrides)),
            }
            per_print.append({"seed": r["seed"]})
            for name, incs in curves.items():
                c = np.array([tc(g) for g in incs]) / f_star
                scores[name].append((windows_to(c, 1.0, 0.10), float(c[-1] - 1.0)))
                per_print[-1][name] = c.tolist()
            print(f"seed {r['seed']}: windows to 10 % recorded {scores['recorded'][-1][0]},"
                  f" replayed {scores['replayed'][-1][0]}", flush=True)
    if a.out:
        a.out.write_text(json.dumps({"f_star": f_star, "overrides": overrides,
                                     "prints": per_print}))
    horizon = len(records[0]["windows"])
    print(f"{key} N, {len(records)} prints, overrides {overrides or 'none'}:")
    for name, s in scores.items():
        w = [v[0] for v in s]
        g = [v[1] for v in s]
        print(f"  {name:8s} windows to 10 % {median_cell(w, horizon)}"
              f" (P90 {windows_cell(p90(w), horizon)}); regret at the last window"
              f" {100 * float(np.median(g)):.1f} % (P90 {100 * p90(g):.1f} %)")


if __name__ == "__main__":
    main()
