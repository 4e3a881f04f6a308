"""bench/foreign.py: the plant unlike fcpd's, on which the outside review measured the
tuner's defaults against random search."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import foreign, methods
from bench.fastplant import WindowResult
from fcpd.config import TunerConfig
from fcpd.loop.gains import Gains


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


# The test extra installs scikit-optimize (tests/test_bench_methods.py); Optuna and
# bayesian-optimization come with the bench extra.
PEER_MODULES = {"optuna-tpe": "optuna", "skopt-gp": "skopt", "bayes-opt": "bayes_opt"}


@pytest.mark.parametrize("name", foreign.PEERS)
def test_the_peers_tune_the_plant_as_the_peer_benchmark_scripts_them(name: str) -> None:
    # Each peer starts on fcpd's first controller and reports the best window it saw;
    # a diverged window reaches it as DIVERGED_COST, so its model stays finite.
    pytest.importorskip(PEER_MODULES[name])
    first = TunerConfig().first_gains()
    curve = foreign.tune_peer("fresh", name, seed=1, windows_n=3)
    assert len(curve) == 3 and all(math.isfinite(c) and c > 0 for c in curve)
    assert curve[0] == pytest.approx(foreign.true_cost(
        (first.kp, first.ki, first.kd, first.kdd), "fresh"))


def test_the_benchmark_runs_a_peer(capsys: pytest.CaptureFixture[str]) -> None:
    assert foreign.main(["--modes", "carry", "--seeds", "1", "--windows", "3",
                         "--methods", "skopt-gp"]) == 0
    assert capsys.readouterr().out.startswith("carry skopt-gp: to 10 %")


def test_a_diverged_window_reaches_a_peer_as_the_capped_cost(
        monkeypatch: pytest.MonkeyPatch) -> None:
    told: list[float] = []
    real = methods.RandomSearch.tell

    def spy(self: methods.RandomSearch, gains: Gains, result: WindowResult) -> None:
        told.append(result.rmse_n)
        real(self, gains, result)

    monkeypatch.setattr(methods.RandomSearch, "tell", spy)
    monkeypatch.setattr(foreign, "PEERS", ("random",))
    monkeypatch.setattr(foreign, "run_window", lambda g, state, rng, mode: (math.inf, state))
    monkeypatch.setattr(foreign, "true_cost", lambda g, mode: 1.0)
    foreign.tune("carry", "random", seed=1, windows_n=2, overrides={})
    assert told == [foreign.DIVERGED_COST, foreign.DIVERGED_COST]


def test_the_summary_s_median_of_windows_is_past_the_horizon_when_its_upper_middle_is() -> None:
    # Two prints settled at window 1 and two never: the median was 2.5, a count no print
    # had; the project's tables show it as past the horizon (a review, 2026-12-21).
    runs = [[1.0] * 3, [1.0] * 3, [2.0] * 3, [2.0] * 3]
    assert foreign.summary(runs, 1.0, 3).startswith("to 10 %: median > 3, P90 > 3;")
