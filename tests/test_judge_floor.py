"""Judge smoothing (``judge_noise_floor``): tried controllers ranked by a copy of the model
with more observation noise, which leans on a controller's neighbours more."""

from __future__ import annotations

import math

import numpy as np

from fcpd.config import TunerConfig
from fcpd.tuner import Tuner
from fcpd.tuner.gp import FittedGp, condition_theta, with_noise_floor


def _lucky_cluster() -> FittedGp:
    """A smooth bowl sampled with small noise, one point of a tight cluster 25 % luckier
    than its neighbours, and a model that believes its rows (length scales 0.3, noise std
    1 % of the targets' spread)."""
    rng = np.random.default_rng(3)
    X = rng.random((30, 2))
    X[-6:] = 0.6 + 0.02 * rng.standard_normal((6, 2))
    y = np.log(0.03 * (1.0 + np.sum((X - 0.5) ** 2, axis=1)))
    y += rng.normal(0.0, 0.01, len(y))
    y[-1] += math.log(0.75)
    return condition_theta(X, y, np.log([1.0, 0.3, 0.3, 1e-4]))


def test_the_floor_raises_only_the_noise() -> None:
    model = _lucky_cluster()
    smooth = with_noise_floor(model, 0.1)
    assert math.isclose(smooth.noise_std, 0.1, rel_tol=1e-9)
    assert np.allclose(smooth.theta[:-1], model.theta[:-1])  # all but the noise level
    # A floor below the fitted noise changes nothing.
    assert with_noise_floor(model, model.noise_std / 2) is model


def test_the_floor_ranks_a_lucky_window_by_its_neighbours() -> None:
    model = _lucky_cluster()
    X = model.gp.X_train_
    raw = model.predict_mean(X)
    smooth = with_noise_floor(model, 0.1).predict_mean(X)
    neighbours = slice(len(X) - 6, len(X) - 1)
    # The fitted model believes the lucky window more than the smoothed one does.
    gap_raw = float(np.mean(raw[neighbours]) - raw[-1])
    gap_smooth = float(np.mean(smooth[neighbours]) - smooth[-1])
    assert gap_raw > 0.1
    assert gap_smooth < gap_raw / 2


def _print(floor: float) -> tuple[list[tuple[float, float, float, float]], list[int]]:
    tuner = Tuner(TunerConfig(initial="random", judge_noise_floor=floor), seed=4)
    rng = np.random.default_rng(4)
    asked, seen = [], []
    for _ in range(16):
        g = tuner.ask()
        asked.append(g.as_tuple())
        best = tuner.best()
        seen.append(-1 if best is None else best.index)
        x = tuner.space.to_unit(g)
        tuner.tell(g, 0.03 * (1.0 + float(np.sum((x - 0.4) ** 2)))
                   * math.exp(rng.normal(0.0, 0.05)))
    return asked, seen


def test_the_floor_changes_the_incumbent_and_no_proposal() -> None:
    asked_free, seen_free = _print(0.0)
    asked_floor, seen_floor = _print(1.0)
    assert asked_floor == asked_free
    assert seen_floor != seen_free
