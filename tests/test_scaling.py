"""Gain scaling in transfer learning: earlier prints' controllers carried to a new F_r."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fcpd.config import BoundsConfig, TunerConfig
from fcpd.loop.gains import Gains
from fcpd.tuner.bo import REFERENCE_SCALE_N, PriorTrial, Tuner, prior_model
from fcpd.tuner.scaling import choose_exponent, scaled_rows
from fcpd.tuner.space import SearchSpace

KNEE = SearchSpace(BoundsConfig(), 0.1)
# The gains of the best controller at 0.2 N, in the default box.
BEST_02 = np.array([30.0, 20.0, 12.0, 2.0])


def best_at(reference_n: float, exponent: float) -> np.ndarray:
    """The optimum of the family at ``reference_n``: all four gains × (F_r / 0.2)^p."""
    out: np.ndarray = BEST_02 * (reference_n / 0.2) ** exponent
    return out


def cost(gains: Gains, reference_n: float, exponent: float) -> float:
    """RMSE / F_r of a bowl whose optimum moves with F_r by a common gain scaling."""
    x = KNEE.to_unit(gains)
    centre = KNEE.to_unit(Gains(*best_at(reference_n, exponent)))
    return 0.1 * (1.0 + 20.0 * float(np.sum((x - centre) ** 2)))


@pytest.mark.parametrize("knee", [0.0, 0.1])
def test_scale_unit_multiplies_every_gain(knee: float) -> None:
    space = SearchSpace(BoundsConfig(), knee)
    g = Gains(20.0, 10.0, 30.0, 4.0)
    x = space.to_unit(g)[None, :]
    assert np.allclose(space.scale_unit(x, np.array([1.0])), x)
    back = space.from_unit(space.scale_unit(x, np.array([0.8]))[0])
    assert np.allclose(back.as_tuple(), [16.0, 8.0, 24.0, 3.2], atol=1e-5)
    # Beyond the box the unit coordinate passes 1 instead of sticking to the face.
    assert space.scale_unit(space.to_unit(Gains(45, 10, 0, 0))[None, :],
                            np.array([1.2]))[0, 0] == pytest.approx(54 / 50)


def test_scaled_rows_moves_only_earlier_prints_at_other_references() -> None:
    rows = [(Gains(20, 10, 30, 4), 0.2), (Gains(20, 10, 30, 4), 0.3),
            (Gains(20, 10, 30, 4), 0.3)]
    X = np.array([np.append(KNEE.to_unit(g), f / REFERENCE_SCALE_N) for g, f in rows])
    now = 0.3 / REFERENCE_SCALE_N
    assert scaled_rows(X, 2, KNEE, 0.0, now) is X
    out = scaled_rows(X, 2, KNEE, -0.5, now)
    factor = 1.5 ** -0.5
    assert np.allclose(KNEE.from_unit(out[0, :4]).as_tuple(),
                       np.array([20, 10, 30, 4]) * factor, atol=1e-5)
    assert np.array_equal(out[1:], X[1:])  # the earlier print at 0.3 N, and the own row
    assert np.array_equal(out[:, 4], X[:, 4])  # the reference column itself stays


def _rows(trials: list[PriorTrial]) -> tuple[np.ndarray, np.ndarray]:
    X = np.array([np.append(KNEE.to_unit(t.gains), t.reference_n / REFERENCE_SCALE_N)
                  for t in trials])
    return X, np.log([t.cost_norm for t in trials])


def earlier_print(true_exponent: float, rng: np.random.Generator) -> list[PriorTrial]:
    """40 windows at 0.2 N spread about that reference's optimum, as a tuned print's
    later windows are."""
    trials = []
    for _ in range(40):
        g = Gains(*np.clip(BEST_02 * np.exp(rng.normal(0.0, 0.25, 4)), 0.0, [50, 50, 100, 100]))
        trials.append(PriorTrial(g, 0.2, cost(g, 0.2, true_exponent)
                                 * math.exp(rng.normal(0, 0.05))))
    return trials


def _exponent_after(true_exponent: float, own_factors: list[float]) -> float:
    """The exponent chosen after :func:`earlier_print` and own windows at 0.3 N at the
    0.2 N optimum × each of ``own_factors``."""
    rng = np.random.default_rng(3)
    trials = earlier_print(true_exponent, rng)
    for f in own_factors:
        g = Gains(*(BEST_02 * f))
        trials.append(PriorTrial(g, 0.3, cost(g, 0.3, true_exponent)
                                 * math.exp(rng.normal(0, 0.05))))
    X, y = _rows(trials)
    prior, _ = prior_model(X[:40], y[:40], seed=1, n_restarts=2, theta=None)
    exponent, scaled = choose_exponent(X, y, 40, KNEE, prior, 0.3 / REFERENCE_SCALE_N)
    assert np.array_equal(scaled, scaled_rows(X, 40, KNEE, exponent, 0.3 / REFERENCE_SCALE_N))
    return exponent


def test_the_exponent_follows_an_optimum_that_moves_by_a_common_scaling() -> None:
    # The optimum at 0.3 N is the 0.2 N one × 1.5^-0.75 = 0.74.
    p = _exponent_after(-0.75, [1.0, 0.85, 0.75])
    assert -1.0 <= p <= -0.5


def test_the_exponent_stays_0_where_the_optimum_does_not_move() -> None:
    assert _exponent_after(0.0, [1.0, 0.85, 1.15]) == 0.0


def test_no_own_window_keeps_the_exponent_at_0() -> None:
    assert _exponent_after(-0.75, []) == 0.0


def _print(scaling: bool, windows: int, exponent: float = -0.75) -> tuple[Tuner, list[float]]:
    """A print at 0.3 N after :func:`earlier_print` at 0.2 N; the true cost of each
    window's controller over the optimum's."""
    cfg = TunerConfig(model_drift=False, explore_probability=0.0, min_ki_fraction=0.0,
                      integral_time_max_s=None, transfer_gain_scaling=scaling)
    rng = np.random.default_rng(5)
    tuner = Tuner(cfg, seed=3, reference_n=0.3, prior=earlier_print(exponent, rng))
    ratios = []
    for _ in range(windows):
        g = tuner.ask()
        c = cost(g, 0.3, exponent)
        ratios.append(c / 0.1)
        tuner.tell(g, 0.3 * c * math.exp(rng.normal(0, 0.05)))
    return tuner, ratios


def test_a_print_at_a_new_reference_finds_the_moved_optimum_with_the_scaling() -> None:
    tuner, ratios = _print(scaling=True, windows=5)
    assert tuner.scale_exponent < 0.0
    _, plain = _print(scaling=False, windows=5)
    # The zero-shot window is the same (no own window yet to scale by); after it the
    # scaled model goes to the moved optimum, the plain one stays nearer the old one.
    assert ratios[0] == pytest.approx(plain[0])
    assert min(ratios[1:]) < min(plain[1:])
    assert min(ratios[1:]) < 1.2


def test_the_predictive_score_is_the_conditioned_gp_s_density() -> None:
    # The score computes the posterior by hand; scikit-learn's, through condition(), is
    # the reference.
    from scipy.stats import multivariate_normal

    from fcpd.tuner.gp import condition
    from fcpd.tuner.scaling import predictive_score

    rng = np.random.default_rng(4)
    X, y = _rows(earlier_print(-0.5, rng))
    prior, _ = prior_model(X, y, seed=1, n_restarts=0, theta=None)
    own = [Gains(*(BEST_02 * f)) for f in (1.0, 0.8)]
    X_own = np.array([np.append(KNEE.to_unit(g), 0.3 / REFERENCE_SCALE_N) for g in own])
    y_own = np.log([cost(g, 0.3, -0.5) for g in own])
    level = X.copy()
    level[:, -1] = X_own[0, -1]
    ref = condition(level, y, prior)
    mean, cov = ref.gp.predict(X_own, return_cov=True)
    cov = cov * ref.y_std**2 + 0.1**2 * (np.eye(2) + np.ones((2, 2)))
    expected = multivariate_normal(mean * ref.y_std + ref.y_mean, cov).logpdf(y_own)
    assert predictive_score(prior, X, y, X_own, y_own, 0.1) == pytest.approx(expected, rel=1e-9)


def test_the_summary_says_how_far_the_earlier_gains_were_carried() -> None:
    import io
    from pathlib import Path

    from fcpd.simulate import Display

    s = {"interrupted": False, "initial_rmse_n": None, "reference_n": 0.3, "windows": 0,
         "windows_planned": 2, "faults": [], "notes": [], "aborted_windows": 0,
         "report": None, "gcode": None, "transfer_prior_trials": 12,
         "transfer_references_n": [0.2, 0.4], "transfer_guard": "rank",
         "transfer_prior_weight": 0.5, "transfer_prior_dropped_at_window": None,
         "transfer_trust_radius": 0.2, "transfer_gain_exponent": -0.25}
    out = io.StringIO()
    Display(out, 2).summary(s, Path("run"))
    assert "gain scaling p = -0.25: earlier gains × 0.90 from 0.2 N, × 1.07 from 0.4 N" \
        in out.getvalue()
    out = io.StringIO()
    Display(out, 2).summary({**s, "transfer_gain_exponent": 0.0}, Path("run"))
    assert "gain scaling p = 0: earlier gains as they ran" in out.getvalue()
