"""The tuner's integral-action rule and its drift-aware (time) model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fcpd.config import TunerConfig
from fcpd.loop.gains import Gains
from fcpd.tuner import Tuner
from fcpd.tuner.integral import IntegralRule

# The default box: Kp, Ki in [0, 50].
RULE = IntegralRule(0.0, 50.0, 0.0, 50.0, min_ki_fraction=0.1, integral_time_max_s=2.0)


def test_ki_floor_is_the_larger_of_the_range_share_and_kp_over_ti() -> None:
    # Kp = 30 needs Ki >= 30 / 2 s = 15 (0.3 of the range); Kp = 5 needs 2.5, below the
    # 10 % share (5); Kp = 50 needs 25.
    floor = RULE.ki_floor_unit(np.array([0.6, 0.1, 1.0]))
    assert floor == pytest.approx([0.3, 0.1, 0.5])
    X = np.array([[0.6, 0.29, 0.5, 0.5], [0.6, 0.31, 0.5, 0.5], [0.1, 0.09, 0.0, 0.0]])
    assert RULE.ok(X).tolist() == [False, True, False]
    lifted = RULE.lift(X)
    assert lifted[:, 1] == pytest.approx([0.3, 0.31, 0.1])
    # Only Ki moves.
    assert np.array_equal(lifted[:, [0, 2, 3]], X[:, [0, 2, 3]])


def test_without_a_ti_limit_only_the_range_share_applies() -> None:
    rule = IntegralRule(0.0, 50.0, 0.0, 50.0, min_ki_fraction=0.2, integral_time_max_s=None)
    assert rule.ki_floor_unit(np.array([1.0, 0.0])) == pytest.approx([0.2, 0.2])


def test_every_proposal_obeys_the_rule() -> None:
    cfg = TunerConfig(initial="random", n_initial=4)
    tuner = Tuner(cfg, seed=5)
    rng = np.random.default_rng(5)
    for _ in range(14):
        g = tuner.ask()
        # A cost that rewards weak integral action, as a running print does: the tuner
        # must still not go there.
        x = tuner.space.to_unit(g)
        cost = 0.03 * (1.0 + 4.0 * (x[0] - 0.6) ** 2 + x[1]) * math.exp(rng.normal(0, 0.02))
        assert g.ki >= max(5.0, g.kp / 2.0) - 1e-6, g
        tuner.tell(g, cost)
    best = tuner.best()
    assert best is not None and best.gains.ki >= max(5.0, best.gains.kp / 2.0) - 1e-6


def _level_shift_run(model_drift: bool) -> Gains:
    """Two controllers compared across a mid-print level shift of every cost.

    A (truly 0.030 N) runs throughout; B (truly 0.027 N, 10 % better) only after the shift,
    which makes every window 1.5x worse. B's windows are then all worse than A's early
    ones, so a model without time prefers A."""
    tuner = Tuner(TunerConfig(model_drift=model_drift), seed=0)
    a = Gains(kp=20.0, ki=30.0, kd=10.0, kdd=0.0)
    b = Gains(kp=30.0, ki=30.0, kd=40.0, kdd=50.0)
    rng = np.random.default_rng(0)
    for i in range(24):
        shift = 1.0 if i < 12 else 1.5
        g = a if (i < 12 or i % 2 == 0) else b
        true = 0.030 if g == a else 0.027
        tuner.tell(g, true * shift * math.exp(rng.normal(0, 0.02)))
    best = tuner.best()
    assert best is not None
    return best.gains


def test_a_drift_shared_by_all_controllers_is_not_read_as_a_difference_between_them() -> None:
    assert _level_shift_run(model_drift=True) == Gains(kp=30.0, ki=30.0, kd=40.0, kdd=50.0)
    # What the model predicts for it is its cost now, after the shift (0.027 x 1.5), not
    # the gains component alone.
    tuner = Tuner(TunerConfig(), seed=0)
    b = Gains(kp=30.0, ki=30.0, kd=40.0, kdd=50.0)
    rng = np.random.default_rng(0)
    for i in range(24):
        g = Gains(kp=20.0, ki=30.0, kd=10.0, kdd=0.0) if (i < 12 or i % 2 == 0) else b
        tuner.tell(g, (0.030 if g != b else 0.027) * (1.0 if i < 12 else 1.5)
                   * math.exp(rng.normal(0, 0.02)))
    best = tuner.best()
    assert best is not None and best.gains == b
    assert best.predicted_cost == pytest.approx(0.027 * 1.5, rel=0.1)
    # The control: without time in the model, the early controller wins on its luck.
    assert _level_shift_run(model_drift=False) == Gains(kp=20.0, ki=30.0, kd=10.0, kdd=0.0)


def test_the_pareto_front_keeps_exactly_the_non_dominated_points() -> None:
    from fcpd.tuner.acquisition import pareto_front

    mean = np.array([0.1, 0.2, 0.3, 0.15, 0.5, 0.1])
    std = np.array([0.1, 0.3, 0.2, 0.05, 0.9, 0.2])
    # 5 (0.1, 0.2) beats 0 (0.1, 0.1); 3 is beaten by 5; 2 by 1; 1 and 4 trade off.
    assert pareto_front(mean, std).tolist() == [5, 1, 4]
    rng = np.random.default_rng(0)
    m, s = rng.random(200), rng.random(200)
    front = set(pareto_front(m, s).tolist())
    for i in range(200):
        dominated = bool(np.any((m < m[i]) & (s > s[i])))
        assert (i in front) == (not dominated)


def test_the_drift_interaction_lets_the_gains_component_depend_on_time() -> None:
    from fcpd.tuner.gp import TIME_MIN_LENGTH_SCALE, make_kernel

    plain = make_kernel(5, time_aware=True).k1.k1.k2  # the gains component's Matern
    inter = make_kernel(5, time_aware=True, interaction=True).k1.k1.k2
    assert plain.length_scale_bounds[-1][0] >= 1e4  # time pinned: the component ignores it
    assert inter.length_scale_bounds[-1][0] == TIME_MIN_LENGTH_SCALE
    assert inter.length_scale[-1] < 10.0  # started where the likelihood has a slope


def test_with_the_interaction_a_controller_is_judged_over_the_print_so_far() -> None:
    from fcpd.tuner.bo import JUDGE_TIMES, mean_at
    from fcpd.tuner.gp import fit_gp

    rng = np.random.default_rng(5)
    X = np.column_stack([rng.random((30, 4)), np.arange(30) / 60.0])
    # The best Kp moves from 0.3 to 0.7 over the print.
    y = np.log(0.03 * (1 + 10 * (X[:, 0] - 0.3 - 0.4 * X[:, 4] / X[:, 4].max()) ** 2))
    model = fit_gp(X, y, 0, 1, None, time_aware=True, interaction=True)
    rows = np.column_stack([np.linspace(0, 1, 5), np.full((5, 3), 0.5), np.full(5, 0.0)])
    expected = np.mean([model.predict(np.column_stack([rows[:, :4], np.full(5, t)]))[0]
                        for t in np.linspace(0.0, 29 / 60.0, JUDGE_TIMES)], axis=0)
    assert mean_at(model, rows) == pytest.approx(expected)
    # Without the interaction the component ignores time: the plain posterior mean.
    additive = fit_gp(X, y, 0, 1, None, time_aware=True)
    assert mean_at(additive, rows) == pytest.approx(additive.predict(rows)[0])


# The first 30 windows of a print that got stuck (bench.noise_ceiling, seed 19, window noise
# σ = 0.05 on the default plant's true cost at 0.3 N): Kp, Ki, Kd, Kdd and the observed
# cost / 0.02836 N. From window 28 on it ran one controller, (12.4, 22, 84, 55), again and
# again while f* lies at (23.7, 12.5, 9.5, 0.1).
STUCK_PRINT = [
    (50.0, 50.0, 0.0, 0.0, 8.391), (0.2, 49.3, 55.4, 70.1, 4.376),
    (25.7, 25.8, 45.6, 22.4, 3.121), (13.8, 22.9, 91.5, 32.7, 1.442),
    (43.7, 21.8, 12.6, 78.3, 6.230), (13.2, 14.4, 100.0, 13.2, 1.434),
    (24.8, 17.9, 99.9, 91.4, 3.504), (10.4, 29.2, 100.0, 10.1, 1.453),
    (17.0, 23.7, 95.3, 19.5, 2.021), (11.3, 15.0, 91.8, 36.6, 1.435),
    (12.2, 24.1, 94.7, 20.0, 1.474), (11.2, 16.7, 100.0, 27.5, 1.508),
    (11.4, 14.6, 74.4, 4.3, 1.456), (11.5, 16.3, 72.5, 11.6, 1.411),
    (11.8, 18.8, 55.8, 26.0, 1.473), (11.6, 17.8, 66.1, 14.1, 1.436),
    (10.1, 24.5, 81.7, 0.4, 1.720), (12.0, 8.4, 66.3, 19.7, 1.330),
    (12.6, 6.3, 66.3, 25.1, 1.551), (12.1, 12.0, 65.4, 22.3, 1.345),
    (12.3, 15.6, 79.2, 23.6, 1.396), (12.3, 15.8, 79.2, 23.3, 1.393),
    (10.7, 8.5, 60.9, 25.4, 1.545), (12.2, 9.7, 67.2, 15.9, 1.512),
    (12.4, 19.0, 81.1, 25.8, 1.387), (12.6, 25.3, 87.1, 78.7, 1.302),
    (12.4, 25.6, 81.3, 83.5, 1.467), (12.4, 22.2, 84.2, 54.7, 1.405),
    (12.4, 22.0, 84.3, 54.2, 1.389), (12.4, 22.0, 84.5, 54.3, 1.425),
]


def test_a_step_that_would_re_measure_a_controller_run_twice_explores_instead() -> None:
    from fcpd.tuner.bo import REPEAT_RADIUS, TIME_SCALE_WINDOWS, repeats, suggest
    from fcpd.tuner.space import SearchSpace

    best = np.array([0.5, 0.4, 0.2, 0.1])
    assert repeats(best + 0.005, np.array([best, best + 0.01, [0.9, 0.9, 0.9, 0.9]]))
    assert not repeats(best, np.array([best, [0.9, 0.9, 0.9, 0.9]]))  # run once only
    assert not repeats(best + 0.05, np.array([best, best]))
    space = SearchSpace(TunerConfig().bounds, 0.0)
    X = np.array([space.to_unit(Gains(*r[:4])) for r in STUCK_PRINT])
    y = np.log([r[4] * 0.02836 for r in STUCK_PRINT])
    n = len(X)
    X_t = np.column_stack([X, np.arange(n) / TIME_SCALE_WINDOWS])  # the drift model's time
    now = np.array([n / TIME_SCALE_WINDOWS])

    def step(explore_on_repeat: bool) -> np.ndarray:
        return suggest(X_t, y, 1e-3, 2048, 0, 19 * 100_003 + n, None, now,
                       rule=RULE, time_aware=True, drift_interaction=True,
                       explore_probability=1e-9, length_scale_prior=True,
                       explore_on_repeat=explore_on_repeat).x

    # EI alone re-measures the controller the print has run twice already ...
    greedy = step(False)
    assert repeats(greedy, X)
    # ... and with the rule the window explores instead.
    explored = step(True)
    assert np.min(np.linalg.norm(X - explored, axis=1)) > REPEAT_RADIUS
    assert RULE.ok(explored.reshape(1, -1)).all()


def test_a_point_lifted_onto_the_floor_and_rounded_is_still_deployable() -> None:
    # from_unit rounds a gain to 6 decimals (1e-8 of a 0-50 range): the rule's tolerance of
    # 1e-9 then called such a point off the rule, and the judge passed over it (found with
    # the trace model, which lifts many candidates onto the floor).
    from fcpd.config import BoundsConfig
    from fcpd.tuner.space import SearchSpace

    space = SearchSpace(BoundsConfig())
    rule = IntegralRule(0.0, 50.0, 0.0, 50.0)
    lifted = rule.lift(np.array([[0.47169606, 0.0, 0.25, 0.23]]))[0]  # Kp 23.584803
    rounded = space.to_unit(space.from_unit(lifted))
    assert rounded[1] < rule.ki_floor_unit(np.array([rounded[0]]))[0]  # just below it
    assert rule.ok(rounded[None])[0]
