"""Transfer learning on a synthetic family of tasks whose optimum moves with F_r."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fcpd.config import TunerConfig
from fcpd.loop.gains import Gains
from fcpd.tuner.bo import REFERENCE_SCALE_N, PriorTrial, Tuner
from fcpd.tuner.space import SearchSpace

SPACE = SearchSpace(TunerConfig().bounds)


def centre(reference_n: float) -> np.ndarray:
    # The best Kp falls as F_r rises, as on the simulated plant.
    return np.array([0.7 - reference_n, 0.6, 0.3, 0.1])


def rmse(gains: Gains, reference_n: float, rng: np.random.Generator) -> float:
    x = SPACE.to_unit(gains)
    bowl = 1.0 + 20.0 * float(np.sum((x - centre(reference_n)) ** 2))
    return 0.1 * reference_n * bowl * math.exp(rng.normal(0, 0.02))


def true_rmse(gains: Gains, reference_n: float) -> float:
    x = SPACE.to_unit(gains)
    return 0.1 * reference_n * (1.0 + 20.0 * float(np.sum((x - centre(reference_n)) ** 2)))


def earlier_print(reference_n: float, windows: int, seed: int) -> list[PriorTrial]:
    tuner = Tuner(TunerConfig(), seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(windows):
        g = tuner.ask()
        cost = rmse(g, reference_n, rng)
        tuner.tell(g, cost)
        out.append(PriorTrial(g, reference_n, cost / reference_n))
    return out


@pytest.fixture(scope="module")
def bracketing_prior() -> list[PriorTrial]:
    return earlier_print(0.2, 20, seed=1) + earlier_print(0.4, 20, seed=2)


def test_first_window_at_a_bracketed_reference_is_already_good(
    bracketing_prior: list[PriorTrial],
) -> None:
    tuner = Tuner(TunerConfig(), seed=3, reference_n=0.3, prior=bracketing_prior)
    first = tuner.ask()  # zero-shot: best posterior mean at 0.3 N
    optimum = 0.1 * 0.3
    assert true_rmse(first, 0.3) < 1.1 * optimum
    # Without transfer the first window is the manual controller, far off.
    cold = Tuner(TunerConfig(), seed=3).ask()
    assert true_rmse(cold, 0.3) > 3 * optimum


def test_transfer_keeps_improving_with_own_windows(bracketing_prior: list[PriorTrial]) -> None:
    tuner = Tuner(TunerConfig(), seed=4, reference_n=0.3, prior=bracketing_prior)
    rng = np.random.default_rng(4)
    for _ in range(6):
        g = tuner.ask()
        tuner.tell(g, rmse(g, 0.3, rng))
    best = tuner.best()
    assert best is not None
    assert true_rmse(best.gains, 0.3) < 1.1 * 0.1 * 0.3
    assert best.predicted_cost == pytest.approx(true_rmse(best.gains, 0.3), rel=0.15)


def test_the_prior_pool_is_capped_nearest_reference_first() -> None:
    prior = [PriorTrial(Gains(10, 10, 10, 10), r, 0.2) for r in (0.1, 0.2, 0.4, 0.9) * 10]
    tuner = Tuner(TunerConfig(transfer_max_prior=20), seed=0, reference_n=0.35, prior=prior)
    assert tuner.prior_used == 20
    used = sorted({round(float(x[-1]) * REFERENCE_SCALE_N, 3) for x in tuner._prior_X})
    assert used == [0.2, 0.4]


def test_transfer_needs_the_current_reference() -> None:
    with pytest.raises(ValueError, match="reference_n"):
        Tuner(TunerConfig(), seed=0, prior=[PriorTrial(Gains(1, 1, 1, 1), 0.2, 0.1)])


def test_a_thin_prior_does_not_send_the_first_window_to_an_arbitrary_corner() -> None:
    tried = Gains(20.0, 30.0, 10.0, 0.0)
    for seed in (1, 2, 3):
        tuner = Tuner(TunerConfig(), seed=seed, reference_n=0.3,
                      prior=[PriorTrial(tried, 0.2, 0.15)])
        first = SPACE.to_unit(tuner.ask())
        assert np.max(np.abs(first - SPACE.to_unit(tried))) <= 0.15 + 1e-9
