"""The search space's map between gains and the unit cube, linear and log-scaled."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fcpd.config import BoundsConfig, TunerConfig
from fcpd.loop.gains import Gains
from fcpd.tuner.bo import Tuner
from fcpd.tuner.space import SearchSpace

BOUNDS = BoundsConfig()  # Kp, Ki in [0, 50]; Kd, Kdd in [0, 100]


def test_knee_zero_is_the_linear_map() -> None:
    space = SearchSpace(BOUNDS, 0.0)
    np.testing.assert_allclose(space.to_unit(Gains(25.0, 10.0, 50.0, 1.0)),
                               [0.5, 0.2, 0.5, 0.01])


def test_log_scale_moves_only_the_derivative_gains_and_keeps_the_ends() -> None:
    space = SearchSpace(BOUNDS, 0.1)
    x = space.to_unit(Gains(25.0, 10.0, 10.0, 10.0))
    np.testing.assert_allclose(x[:2], [0.5, 0.2])  # Kp, Ki: linear
    # 10 of 100 is the knee: ln(2) / ln(11) of the cube, not 0.1.
    np.testing.assert_allclose(x[2:], np.log(2.0) / np.log(11.0))
    np.testing.assert_allclose(space.to_unit(Gains(0.0, 0.0, 0.0, 0.0)), 0.0)
    np.testing.assert_allclose(space.to_unit(Gains(50.0, 50.0, 100.0, 100.0)), 1.0)


@pytest.mark.parametrize("knee", [0.0, 0.025, 0.1, 1.0])
def test_round_trip_and_order(knee: float) -> None:
    space = SearchSpace(BoundsConfig(kd=(2.0, 80.0)), knee)
    rng = np.random.default_rng(3)
    for x in rng.random((50, 4)):
        g = space.from_unit(x)
        np.testing.assert_allclose(space.to_unit(g), x, atol=1e-6)
    kd = [space.from_unit(np.array([0.5, 0.5, u, 0.5])).kd for u in np.linspace(0, 1, 11)]
    assert kd[0] == pytest.approx(2.0) and kd[-1] == pytest.approx(80.0)
    assert all(b > a for a, b in itertools.pairwise(kd))


def test_out_of_range_knee_is_refused_with_its_name() -> None:
    with pytest.raises(ValueError, match="derivative_log_knee"):
        SearchSpace(BOUNDS, -0.1)


def test_tuner_uses_the_configured_scale_for_its_design() -> None:
    """The Latin-hypercube design is spread on the log scale: with the knee at 10 % of the
    range, half of its derivative gains lie below about 23 (of 100) instead of 50."""
    kd_log: list[float] = []
    kd_lin: list[float] = []
    for seed in range(40):
        for knee, out in ((0.1, kd_log), (0.0, kd_lin)):
            tuner = Tuner(TunerConfig(derivative_log_knee=knee, n_initial=4), seed)
            out += [tuner.space.from_unit(x).kd for x in tuner._design[1:]]
    assert 18.0 < np.median(kd_log) < 28.0
    assert 42.0 < np.median(kd_lin) < 58.0


@pytest.mark.parametrize(("low", "span"), [(1e8, 0.5), (1000.0, 0.001), (0.0, 1e-6), (3.0, 0.5)])
def test_a_narrow_range_keeps_its_resolution_wherever_it_lies(low: float, span: float) -> None:
    # Rounded to 9 significant digits of the value, a range of 0.5 at 1e8 kept one value
    # and [1000, 1000.001] 100 (found by review); now 1e-9 of the range.
    space = SearchSpace(BoundsConfig(kp=(low, low + span)), 0.0)
    xs = np.random.default_rng(4).random((50, 4))
    kps = [space.from_unit(x).kp for x in xs]
    assert len(set(kps)) == 50
    assert all(low <= k <= low + span for k in kps)
    np.testing.assert_allclose([space.to_unit(Gains(k, 1, 1, 1))[0] for k in kps], xs[:, 0],
                               atol=1e-6)
