"""bench/foreign.py: the plant unlike fcpd's, on which the outside review measured the
tuner's defaults against random search."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import foreign


def test_settled_is_the_first_window_from_which_the_incumbent_stays_in_the_band() -> None:
    assert foreign.settled([2.0, 1.05, 1.2, 1.09, 1.0]) == 4
    assert foreign.settled([1.0, 1.0]) == 1
    assert foreign.settled([1.0, 1.5]) == 3  # never: one past the end


@pytest.mark.parametrize("mode", ["carry", "fresh"])
def test_the_plant_s_optimum_costs_about_its_f_star_and_an_unstable_controller_diverges(
        mode: str) -> None:
    f_star, gains = foreign.F_STAR[mode]
    assert foreign.true_cost(gains, mode, m=4) == pytest.approx(f_star, rel=0.1)
    # Kp at the top of the box with no derivative action is far past the stability edge.
    assert foreign.true_cost((50.0, 25.0, 5.0, 1.0), mode, m=2) > 5 * f_star
    cost, state = foreign.run_window((50.0, 50.0, 0.0, 0.0), None,
                                     np.random.default_rng(1), mode)
    assert cost > 5 * f_star and state.shape == (foreign.STATE_N,)
    assert math.isinf(cost) or np.all(np.isfinite(state))


def test_the_benchmark_prints_one_line_per_mode_and_method(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert foreign.main(["--modes", "fresh", "--seeds", "2", "--windows", "5"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in lines] == ["fresh fcpd", "fresh random"]
    assert all("regret at 5: median" in line for line in lines)
    assert foreign.main(["--set", "nonsense=1"]) == 2
