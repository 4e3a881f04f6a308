"""judge_gain_margin: the incumbent is judged by its expected cost over a spread of the
plant's gain, so a controller that is cheapest only beside a stability edge loses to a
slightly dearer one with room around it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from fcpd.config import TunerConfig
from fcpd.loop.gains import Gains
from fcpd.tuner.bo import MARGIN_WEIGHTS, GainMargin, Tuner, margin_mean
from fcpd.tuner.gp import fit_gp
from fcpd.tuner.space import SearchSpace


def _cost(kp: float) -> float:
    """Flat at 1.05 up to Kp 27, a dip to 1.0 at Kp 30, and a stability edge above it
    (3 at Kp 33 and beyond): the shape of the simulated plants' optimum."""
    if kp <= 27:
        return 1.05
    if kp <= 30:
        return 1.05 - 0.05 * (kp - 27) / 3
    return min(3.0, 1.0 + 2.0 * (kp - 30) / 3)


def _judged(margin: float) -> Gains:
    cfg = TunerConfig(model_drift=False, judge_gain_margin=margin)
    tuner = Tuner(cfg, seed=3)
    rng = np.random.default_rng(0)
    for kp in rng.permutation(np.arange(10.0, 41.0)):
        tuner.tell(Gains(float(kp), 25.0, 10.0, 10.0), _cost(float(kp)))
    best = tuner.best()
    assert best is not None
    return best.gains


def test_without_the_margin_the_edge_wins_and_with_it_the_flat_floor() -> None:
    edge = _judged(0.0)
    # Next to the dip's bottom, with its copy at × 1.1 well up the edge.
    assert 28.0 <= edge.kp <= 31.0 and _cost(edge.kp * 1.1) > 1.5
    safe = _judged(0.1)
    # Its copy at × 1.1 stays below the edge's start, and it costs at most 5 % more.
    assert safe.kp * 1.1 <= 30.5 and _cost(safe.kp) <= 1.0501


def test_the_margin_mean_is_the_weighted_cost_of_the_scaled_copies() -> None:
    space = SearchSpace(TunerConfig().bounds, 0.1)
    rng = np.random.default_rng(1)
    X = rng.uniform(0.0, 1.0, (12, 4))
    y = np.log(1.0 + X[:, 0] ** 2 + 0.3 * X[:, 2])
    model = fit_gp(X, y, seed=1, n_restarts=0, warm_theta=None)
    rows = X[:3]
    got = margin_mean(model, rows, 4, GainMargin(space, 0.2), model.predict_mean(rows), True)
    want = np.zeros(3)
    for factor, w in zip((0.8, 1.0, 1.2), MARGIN_WEIGHTS, strict=True):
        scaled = np.clip(space.scale_unit(rows, np.full(3, factor)), 0.0, 1.0)
        want += w * np.exp(model.predict_mean(scaled))
    np.testing.assert_allclose(got, np.log(want), rtol=1e-12)
    assert math.isclose(sum(MARGIN_WEIGHTS), 1.0)


@pytest.mark.parametrize("bad", [-0.1, 0.6])
def test_a_margin_outside_its_range_is_refused(bad: float) -> None:
    with pytest.raises(ValidationError, match="judge_gain_margin"):
        TunerConfig(judge_gain_margin=bad)
