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
