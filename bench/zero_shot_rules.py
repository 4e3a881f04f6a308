"""Which controller should the first window of a transfer print deploy?

For each of the paper's transfer cases and seed, the prior is the earlier prints of
``bench.transfer`` (fcpd's no-transfer runs in the runs file) and the GP is the one the
tuner's zero-shot call fitted to it (its hyperparameters, conditioned on the same rows).
The deployed true cost at the target (bench.truecost, over f* of the peers' scoring) is
then compared for:

* ``fcpd``: what ``Tuner.ask()`` deploys (the best posterior mean at the target among the
  tried controllers with integral action, then a short local step);
* ``mean``: that pick without the local step;
* ``ucb1`` / ``ucb2``: the tried controller with the lowest mean + 1 / 2 posterior std at
  the target (favouring controllers with evidence close to them);
* ``source``: each earlier print's own incumbent (best posterior mean at its own
  reference), the one the model expects best at the target.

It prints, per case and rule, the median cost / f* and the share of seeds within 10 %.

    python -m bench.zero_shot_rules --runs bench/results/transfer-base3.jsonl \
        [--scored bench/results/peers-scored.json]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bench.incumbent_gap import PEERS_SCORED, f_star_of
from bench.peers import DEFAULT_RUNS
from bench.plants import plant_config
from bench.transfer import CASES, _fcpd_runs, prior_of
from bench.truecost import TrueCost
from fcpd.loop.gains import Gains
from fcpd.tuner.bo import REFERENCE_SCALE_N, Tuner
from fcpd.tuner.gp import condition_theta

RULES = ("fcpd", "mean", "ucb1", "ucb2", "source")
DEFAULT_CASES = ("0.3 from 0.4", "0.3 from 0.2", "0.2 from 0.3+0.4", "0.3 from 0.2+0.4")


def picks(tuner: Tuner, sources: list[float], reference_n: float) -> dict[str, Gains]:
    """Each rule's first controller for a transfer tuner that has not been asked yet."""
    first = tuner.ask()
    X, y = tuner._data()
    # The zero-shot call's own model: its fitted hyperparameters, on the same rows.
    assert tuner._theta is not None
    model = condition_theta(X, y, tuner._theta)
    tried = np.unique(X[:, :-1], axis=0)
    tried = tried[tuner.rule.ok(tried)]

    def at(rows: np.ndarray, ref: float) -> tuple[np.ndarray, np.ndarray]:
        return model.predict(np.hstack([rows, np.full((len(rows), 1), ref / REFERENCE_SCALE_N)]))

    mu, sd = at(tried, reference_n)
    out = {"fcpd": first}
    for name, score in (("mean", mu), ("ucb1", mu + sd), ("ucb2", mu + 2 * sd)):
        out[name] = tuner.space.from_unit(tried[int(np.argmin(score))])
    best: tuple[float, np.ndarray] | None = None
    for ref in sources:
        own = X[np.isclose(X[:, -1], ref / REFERENCE_SCALE_N), :-1]
        own = np.unique(own[tuner.rule.ok(own)], axis=0)
        incumbent = own[int(np.argmin(at(own, ref)[0]))]
        expected = float(at(incumbent.reshape(1, -1), reference_n)[0][0])
        if best is None or expected < best[0]:
            best = (expected, incumbent)
    assert best is not None
    out["source"] = tuner.space.from_unit(best[1])
    return out


def main() -> None:
    from threadpoolctl import threadpool_limits

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, default=DEFAULT_RUNS)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--cases", nargs="+", default=list(DEFAULT_CASES))
    ap.add_argument("--scored", type=Path, default=PEERS_SCORED,
                    help="the peer scoring file f* comes from (python -m bench.peers --report)")
    args = ap.parse_args()
    try:
        f_stars = {case: f_star_of(args.scored, CASES[case][0], CASES[case][1])
                   for case in args.cases}
    except LookupError as exc:
        ap.error(f"--scored {exc}")
    base = _fcpd_runs(args.runs)
    print("| case | rule | first window / f*, median | within 10 % |")
    print("|---|---|---|---|")
    with threadpool_limits(1):
        for case in args.cases:
            plant, ref, sources, _ = CASES[case]
            cfg = plant_config(plant, ref)
            true_cost = TrueCost(cfg, ref)
            f_star = f_stars[case]
            costs: dict[str, list[float]] = {r: [] for r in RULES}
            for seed in range(1, args.seeds + 1):
                prior = [t for p, r in sources for t in prior_of(base[(p, r, seed)])]
                tuner = Tuner(cfg.tuner, seed, reference_n=ref, prior=prior)
                for rule, g in picks(tuner, [r for _, r in sources], ref).items():
                    costs[rule].append(true_cost(g) / f_star)
            for rule in RULES:
                c = np.array(costs[rule])
                print(f"| {case} | {rule} | {np.median(c):.3f} | {np.mean(c <= 1.1):.0%} |",
                      flush=True)


if __name__ == "__main__":
    main()
