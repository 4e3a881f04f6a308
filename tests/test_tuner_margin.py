"""The incumbent margin: a tried controller replaces the incumbent only when it is judged
clearly cheaper."""

from __future__ import annotations

import itertools
import math

import numpy as np

from fcpd.config import TunerConfig
from fcpd.tuner import Tuner
from fcpd.tuner.bo import keep_incumbent
from fcpd.tuner.integral import NO_RULE, IntegralRule

X = np.array([[0.5, 0.5, 0.1, 0.0], [0.4, 0.5, 0.2, 0.0], [0.6, 0.5, 0.1, 0.5]])
RULE = IntegralRule(0.0, 50.0, 0.0, 50.0, min_ki_fraction=0.1, integral_time_max_s=2.0)


def test_a_challenger_within_the_margin_does_not_take_over() -> None:
    # ln cost: row 1 is judged 1 % cheaper than the incumbent (row 0), row 2 3 %.
    mean = np.log(np.array([0.030, 0.030 * 0.99, 0.030 * 0.97]))
    assert keep_incumbent(mean, X, NO_RULE, 2, 0, 0.02, log_cost=True) == 2
    mean[2] = math.log(0.030 * 0.99)
    assert keep_incumbent(mean, X, NO_RULE, 2, 0, 0.02, log_cost=True) == 0
    # No margin, no previous incumbent, or the best is the previous one: the best.
    assert keep_incumbent(mean, X, NO_RULE, 2, 0, 0.0, log_cost=True) == 2
    assert keep_incumbent(mean, X, NO_RULE, 2, None, 0.02, log_cost=True) == 2
    assert keep_incumbent(mean, X, NO_RULE, 2, -1, 0.02, log_cost=True) == 2
    assert keep_incumbent(mean, X, NO_RULE, 0, 0, 0.02, log_cost=True) == 0


def test_the_margin_is_relative_on_a_linear_cost_too() -> None:
    mean = np.array([0.030, 0.0297, 0.0290])  # 1 % and 3.3 % cheaper
    assert keep_incumbent(mean, X, NO_RULE, 1, 0, 0.02, log_cost=False) == 0
    assert keep_incumbent(mean, X, NO_RULE, 2, 0, 0.02, log_cost=False) == 2


def test_a_deployable_controller_replaces_one_that_is_not() -> None:
    # Row 0 has Ki far below Kp / 2 s; row 1 obeys the rule. Even a hair cheaper wins.
    Xr = np.array([[0.8, 0.1, 0.1, 0.0], [0.4, 0.5, 0.2, 0.0]])
    mean = np.log(np.array([0.030, 0.0299]))
    assert not RULE.ok(Xr[:1])[0] and RULE.ok(Xr[1:])[0]
    assert keep_incumbent(mean, Xr, RULE, 1, 0, 0.02, log_cost=True) == 1


def _print(margin: float, seed: int = 4, windows: int = 20) -> list[int]:
    """The incumbent's index after each GP step of a print whose costs are a flat bowl
    (many controllers within a few percent of the best) plus 3 % window noise."""
    # One fit per step and fewer EI candidates: this tests the incumbent, not the search.
    tuner = Tuner(TunerConfig(initial="random", incumbent_margin=margin, model_drift=False,
                              explore_probability=0.0, n_restarts=0, n_candidates=256),
                  seed=seed)
    rng = np.random.default_rng(seed)
    seen: list[int] = []
    for _ in range(windows):
        g = tuner.ask()
        if tuner._incumbent is not None and tuner._incumbent >= 0:
            seen.append(tuner._incumbent)
        x = tuner.space.to_unit(g)
        cost = 0.03 * (1.0 + 0.3 * float(np.sum((x - 0.5) ** 2))) * math.exp(
            rng.normal(0.0, 0.03))
        tuner.tell(g, cost)
    return seen


def test_the_margin_changes_the_incumbent_less_often() -> None:
    def changes(seen: list[int]) -> int:
        return sum(a != b for a, b in itertools.pairwise(seen))

    free, kept = _print(0.0), _print(0.05)
    # The proposals are the same (EI's reference is the best judged mean either way) ...
    assert len(free) == len(kept) > 10
    # ... and the margin only holds an incumbent longer.
    assert changes(kept) < changes(free)


def _after_a_lucky_window(margin: float) -> tuple[int | None, int]:
    """Eight similar windows, a GP step, then one window 30x cheaper than the rest: the
    incumbent of that step and the one ``best()`` reports after it."""
    tuner = Tuner(TunerConfig(initial="random", incumbent_margin=margin, model_drift=False,
                              explore_probability=0.0), seed=1)
    for i in range(8):
        tuner.tell(tuner.ask(), 0.03 * (1.0 + 0.01 * i))
    g = tuner.ask()
    before = tuner._incumbent
    tuner.tell(g, 0.001)
    best = tuner.best()
    assert best is not None
    return before, best.index


def test_best_applies_the_margin_to_the_incumbent_of_the_last_step() -> None:
    # Without a margin the lucky controller takes over ...
    before, after = _after_a_lucky_window(0.0)
    assert before is not None and before != 8 and after == 8
    # ... but not against a 99.9 % margin: the previous incumbent stays.
    before, after = _after_a_lucky_window(0.999)
    assert before is not None and after == before != 8
