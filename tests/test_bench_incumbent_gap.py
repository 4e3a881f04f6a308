"""bench.incumbent_gap: the incumbent's curve against the best controller tried."""

from __future__ import annotations

from typing import Any

import pytest

from bench.incumbent_gap import gap
from fcpd.loop.gains import Gains


def _window(kp: float, incumbent_kp: float) -> dict[str, Any]:
    return {"gains": [kp, 10.0, 0.0, 0.0], "incumbent": [incumbent_kp, 10.0, 0.0, 0.0],
            "rmse_n": 0.0}


def test_the_oracle_knows_the_best_tried_controller_the_incumbent_did_not_pick() -> None:
    # True cost = Kp / 10 N, f* = 1 N: Kp 10 is optimal. The run tries Kp 30, 10, 20, 20
    # and keeps reporting Kp 30 until the last window.
    record = {"seed": 7, "windows": [_window(30, 30), _window(10, 30), _window(20, 30),
                                     _window(20, 10)]}
    res = gap([record], lambda g: g.kp / 10.0, f_star=1.0)
    run = res["runs"][0]
    assert run["tried"] == pytest.approx([3.0, 1.0, 2.0, 2.0])
    assert run["incumbent"] == pytest.approx([3.0, 3.0, 3.0, 1.0])
    # The oracle is within 10 % from window 2, the incumbent only in the last window.
    assert run["w10_oracle"] == 2 and run["w10_incumbent"] == 4
    assert run["regret60_oracle"] == pytest.approx(0.0)
    assert res["summary"]["w10_incumbent"]["median"] == 4


def test_a_run_that_never_tried_a_good_controller_scores_never_for_both() -> None:
    record = {"seed": 1, "windows": [_window(30, 30), _window(20, 20)]}
    run = gap([record], lambda g: g.kp / 10.0, f_star=1.0)["runs"][0]
    assert run["w10_oracle"] == run["w10_incumbent"] == 3  # horizon + 1: never
    assert Gains(20.0, 10.0, 0.0, 0.0).kp / 10.0 - 1 == pytest.approx(run["regret60_oracle"])


def test_the_in_print_oracle_picks_by_the_print_and_is_scored_by_other_prints() -> None:
    # True cost favours Kp 10; this print's own cost favours Kp 20 (its drift made the
    # more aggressive controller cheap here). The in-print oracle follows the print.
    record = {"seed": 3, "windows": [_window(30, 30), _window(10, 30), _window(20, 30)]}
    seeds: list[int] = []

    def own(seed: int) -> Any:
        seeds.append(seed)
        return lambda g: abs(g.kp - 20) / 10.0 + 1.0

    res = gap([record], lambda g: g.kp / 10.0, f_star=1.0, own_cost=own)
    run = res["runs"][0]
    assert seeds == [3]  # the print's own seed
    assert run["own"] == pytest.approx([2.0, 2.0, 1.0])
    # Windows 1-2: Kp 30 (first of equals), then Kp 20, scored by its true cost 2.
    assert run["in_print"] == pytest.approx([3.0, 3.0, 2.0])
    assert run["w10_in_print"] == 4 and run["regret60_in_print"] == pytest.approx(1.0)
    assert res["summary"]["w10_in_print"]["median"] == 4


def test_an_own_print_context_is_at_the_drift_of_that_print_whatever_ran_before() -> None:
    # The in-print oracle relies on it: the sensor drift path of a seed does not depend on
    # which controllers ran, so a context of print_seed sees the benchmarked print's drift.
    from bench.fastplant import S_DRIFT, Lane
    from bench.plants import plant_config
    from bench.truecost import TrueCost

    cfg = plant_config("default", 0.3)
    own = TrueCost(cfg, 0.3, n_contexts=2, print_windows=4, print_seed=5)
    lane = Lane(own.cfg, 5)
    lane.warmup()
    for g in (Gains(30, 40, 20, 0), Gains(10, 5, 60, 40), Gains(22, 15, 35, 0)):
        lane.window(g)  # the same 30 s as the second context's hold, other controllers
    base = own._bases[1]
    assert float(base.st[S_DRIFT]) != 0.0
    assert float(lane.st[S_DRIFT]) == pytest.approx(float(base.st[S_DRIFT]), abs=1e-12)
    other = TrueCost(cfg, 0.3, n_contexts=2, print_windows=4)  # other prints' contexts
    assert float(other._bases[1].st[S_DRIFT]) != pytest.approx(float(base.st[S_DRIFT]))
