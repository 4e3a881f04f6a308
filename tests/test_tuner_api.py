"""The tuner's Python API driven as an outside harness drives it: odd boxes, odd costs,
bad earlier prints and bad arguments (found by review, 2026-12-20)."""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Any

import numpy as np
import pytest

from fcpd.config import BoundsConfig, TunerConfig
from fcpd.loop.gains import Gains
from fcpd.tuner import PriorTrial, Tuner
from fcpd.tuner.space import SearchSpace


def bowl(space: SearchSpace, gains: Gains, scale: float = 1.0) -> float:
    x = space.to_unit(gains)
    return scale * 0.03 * (1.0 + 20.0 * float(np.sum((x - [0.45, 0.3, 0.2, 0.1]) ** 2)))


@pytest.mark.parametrize("bounds", [
    BoundsConfig(kdd=(0.0000004, 0.5)),          # a bound with more than 6 decimals
    BoundsConfig(kdd=(0.0, 100.0000006)),
    BoundsConfig(kp=(0.0, 2e-6), ki=(0.0, 2e-6), kd=(0.0, 1e-6), kdd=(0.0, 1e-6)),
])
def test_every_proposal_lies_inside_the_box_and_is_told(bounds: BoundsConfig) -> None:
    # from_unit rounded to 6 decimals: a proposal on a face rounded past its bound, tell
    # refused the tuner's own proposal, and in the daemon that stopped the extruder.
    tuner = Tuner(TunerConfig(bounds=bounds, min_ki_fraction=0.0, initial="random"), seed=1)
    kps = set()
    for _ in range(14):
        g = tuner.ask()
        assert tuner.space.outside(g) == []
        tuner.tell(g, bowl(tuner.space, g))
        kps.add(g.kp)
    assert len(kps) > 5  # a box in other units keeps its resolution


def test_a_diverged_first_window_is_capped_once_windows_complete_in_any_unit() -> None:
    # Told before any complete window, an aborted one got a fixed cost of 1: cheapest of
    # all in mN, where it then stayed the incumbent.
    picks = []
    for scale in (1.0, 1000.0):
        # The paper's start, as when this was written: from the gentle first controller
        # (initial = "auto") these ten windows end in a near-tie, where rounding sends the
        # refit in mN to other hyperparameters and the other of the two (docs/tuner.md).
        tuner = Tuner(TunerConfig(initial="manual"), seed=2)
        first = tuner.ask()
        tuner.tell(first, math.inf)
        assert tuner.best() is None  # no controller has run a whole window
        for _ in range(10):
            g = tuner.ask()
            tuner.tell(g, bowl(tuner.space, g, scale))
        best = tuner.best()
        assert best is not None and best.index != 0
        worst = max(bowl(tuner.space, g, scale) for g in tuner._gains[1:])
        assert tuner._costs[0] == pytest.approx(TunerConfig().abort_cost_factor * worst)
        picks.append(best.index)
    assert picks[0] == picks[1]


def test_an_aborted_controller_is_never_the_incumbent() -> None:
    # The incumbent prefers controllers that obey the integral rule; an aborted one that
    # obeys it used to beat a complete one that does not (the manual gains here).
    cfg = TunerConfig(manual_gains={"kp": 40.0, "ki": 5.0, "kd": 0.0, "kdd": 0.0})
    tuner = Tuner(cfg, seed=1)
    first = tuner.ask()
    assert not tuner.rule.ok(tuner.space.to_unit(first)[None])[0]
    tuner.tell(first, 0.05)
    for _ in range(2):
        tuner.tell_aborted(tuner.ask(), 0.3)
    for refit in (False, True):
        best = tuner.best(refit=refit)
        assert best is not None and best.index == 0, refit
    g = tuner.ask()  # a GP step judges the incumbent too
    tuner.tell(g, 0.2)
    best = tuner.best(refit=False)
    assert best is not None and best.index not in (1, 2)


def test_a_zero_cost_is_refused_with_the_log_cost() -> None:
    tuner = Tuner(TunerConfig(), seed=1)
    g = tuner.ask()
    with pytest.raises(ValueError, match="cost 0"):
        tuner.tell(g, 0.0)
    assert tuner.n_observations == 0
    linear = Tuner(TunerConfig(cost_model="linear"), seed=1)
    linear.tell(linear.ask(), 0.0)
    assert linear.n_observations == 1


def prior_at(reference_n: float, n: int = 12, seed: int = 0) -> list[PriorTrial]:
    rng = np.random.default_rng(seed)
    space = SearchSpace(BoundsConfig(), 0.0)
    out = []
    for _ in range(n):
        g = space.from_unit(rng.random(4))
        out.append(PriorTrial(g, reference_n, bowl(space, g) / reference_n))
    return out


@pytest.mark.parametrize(("bad", "what"), [
    ({"cost_norm": math.nan}, "prior trial 3: cost_norm must be a finite number > 0"),
    ({"cost_norm": math.inf}, "prior trial 3: cost_norm"),
    ({"cost_norm": 0.0}, "prior trial 3: cost_norm"),
    ({"reference_n": math.nan}, "prior trial 3: reference_n must be a finite force > 0"),
    ({"reference_n": 0.0}, "prior trial 3: reference_n"),
])
def test_a_bad_earlier_trial_is_named(bad: dict[str, float], what: str) -> None:
    prior = prior_at(0.2)
    t = prior[3]
    prior[3] = PriorTrial(t.gains, bad.get("reference_n", t.reference_n),
                          bad.get("cost_norm", t.cost_norm))
    with pytest.raises(ValueError, match=what):
        Tuner(TunerConfig(), seed=1, reference_n=0.3, prior=prior)


@pytest.mark.parametrize(("kwargs", "what"), [
    ({"reference_n": 0.0}, "reference_n must be a finite force > 0"),
    ({"reference_n": -0.3}, "reference_n must be a finite force > 0"),
    ({"reference_n": math.nan}, "reference_n must be a finite force > 0"),
    ({"seed": -1}, "seed must be an integer >= 0"),
])
def test_bad_arguments_are_named(kwargs: dict[str, float], what: str) -> None:
    args = {"seed": 1, **kwargs}
    with pytest.raises(ValueError, match=what):
        Tuner(TunerConfig(), **args)  # type: ignore[arg-type]


def test_references_above_5_n_keep_their_own_places() -> None:
    # F_r / 5 N was clipped at 1: 6, 8 and 10 N all looked like one reference.
    prior = prior_at(6.0) + prior_at(8.0, seed=1)
    tuner = Tuner(TunerConfig(), seed=1, reference_n=10.0, prior=prior)
    refs = sorted({round(float(x[-1]), 6) for x in tuner._prior_X})
    assert refs == [0.6, 0.8]
    assert tuner._context is not None and float(tuner._context[0]) == pytest.approx(1.0)
    small = Tuner(TunerConfig(), seed=1, reference_n=0.3, prior=prior_at(0.2))
    assert small._context is not None and float(small._context[0]) == pytest.approx(0.06)


def test_transfer_with_derivative_bounds_above_zero_runs() -> None:
    # scale_unit took ln of a negative below a bound above 0, and every ask then failed.
    bounds = BoundsConfig(kd=(20.0, 100.0), kdd=(20.0, 100.0))
    space = SearchSpace(bounds, TunerConfig().derivative_log_knee)
    rng = np.random.default_rng(3)
    prior = []
    for _ in range(15):
        g = space.from_unit(rng.random(4))
        prior.append(PriorTrial(g, 0.2, bowl(space, g) / 0.2))
    tuner = Tuner(TunerConfig(bounds=bounds, initial="random"), seed=1, reference_n=0.4,
                  prior=prior)
    for _ in range(8):
        g = tuner.ask()
        tuner.tell(g, bowl(space, g) * 2.0)
    x = np.random.default_rng(0).random((6, 4))
    assert np.isfinite(space.scale_unit(x, np.full(6, 0.3))).all()


def test_an_integral_rule_the_box_cannot_meet_is_an_error() -> None:
    box = BoundsConfig(kp=(100.0, 200.0), ki=(0.0, 20.0))
    with pytest.raises(ValueError, match=r"integral rule needs Ki >= .* = 50 .* upper bound 20"):
        TunerConfig(bounds=box, initial="random")  # so fcpd check-config says it too
    TunerConfig(bounds=box, initial="random", integral_time_max_s=None)
    # A space= narrower than the config's box is checked by the tuner itself.
    with pytest.raises(ValueError, match="integral rule needs Ki"):
        Tuner(TunerConfig(initial="random"), seed=1, space=SearchSpace(box, 0.0))


def test_the_integral_rule_follows_the_space_searched() -> None:
    space = SearchSpace(BoundsConfig(kp=(0.0, 10.0), ki=(0.0, 100.0)), 0.1)
    tuner = Tuner(TunerConfig(), seed=1, space=space)
    assert (tuner.rule.kp_high, tuner.rule.ki_high) == (10.0, 100.0)
    for _ in range(7):
        g = tuner.ask()
        assert g.ki >= g.kp / 2.0 - 1e-6
        tuner.tell(g, bowl(space, g))


def test_the_prior_cap_breaks_a_tie_in_f_r_by_age_not_by_float_error() -> None:
    # 0.2 and 0.4 N are equally near 0.3 N; the newest (the 0.4 N trials, last) must win.
    old, new = prior_at(0.2, n=10), prior_at(0.4, n=5, seed=1)
    tuner = Tuner(TunerConfig(transfer_max_prior=10), seed=1, reference_n=0.3,
                  prior=old + new)
    assert tuner.prior_references_n == [0.2, 0.4]
    assert tuner.prior_used == 10


def test_the_plant_agnostic_config_searches_the_whole_box_without_a_drift_model() -> None:
    cfg = TunerConfig.without_plant_assumptions(xi=0.01)
    assert cfg.xi == 0.01  # other fields as given
    tuner = Tuner(cfg, seed=1)
    assert not tuner.time_aware
    # Kd = 50 lies mid-axis on the linear scale (0.73 of it on the default log scale).
    mid = tuner.space.to_unit(Gains(25, 25, 50, 50))
    np.testing.assert_allclose(mid, [0.5, 0.5, 0.5, 0.5])
    # No integral rule: a controller without integral action may be proposed and judged.
    assert tuner.rule.ok(np.array([[1.0, 0.0, 0.5, 0.5]]))[0]
    assert cfg.incumbent_margin == 0.0
    default = Tuner(TunerConfig(), seed=1)
    assert default.time_aware and not default.rule.ok(np.array([[1.0, 0.0, 0.5, 0.5]]))[0]
    with pytest.raises(ValueError, match="xi"):
        TunerConfig.without_plant_assumptions(xi=-1.0)


@pytest.mark.parametrize("bad", ["0.2", np.array([0.2]), True, [0.2]])
def test_a_refused_abort_tells_nothing_and_leaves_the_next_window_alone(bad: object) -> None:
    # The provisional mark went in before the RMSE's check failed: the next window told
    # was then capped at 1.5 x its own cost, as if it had aborted (found by review).
    tuner = Tuner(TunerConfig(), seed=1)
    g = tuner.ask()
    with pytest.raises(TypeError, match="rmse_so_far_n must be a number"):
        tuner.tell_aborted(g, bad)  # type: ignore[arg-type]
    assert tuner.n_observations == 0
    tuner.tell(g, 0.05)
    tuner.tell(tuner.ask(), 0.04)
    assert tuner._costs == [0.05, 0.04]
    assert tuner.tell_aborted(tuner.ask(), np.float64(0.3)) == pytest.approx(1.5 * 0.05)
    # Any real number is an RMSE, as it is a cost for tell (a Fraction was refused when
    # the check listed types; found by review).
    first = Tuner(TunerConfig(), seed=1)
    rmse: Any = Fraction(1, 5)
    assert first.tell_aborted(first.ask(), rmse) == pytest.approx(0.2)


@pytest.mark.parametrize(("make", "what"), [
    (lambda: Tuner(TunerConfig(), 1, reference_n="0.3",  # type: ignore[arg-type]
                   prior=[PriorTrial(Gains(20, 20, 5, 5), 0.2, 0.1)]),
     "reference_n must be a finite force > 0"),
    (lambda: Tuner(TunerConfig(), 1, reference_n=0.3,
                   prior=[PriorTrial(Gains(20, 20, 5, 5), "0.2", 0.1)]),  # type: ignore[arg-type]
     "prior trial 0: gains, reference_n and cost_norm must be numbers"),
    (lambda: Tuner(TunerConfig(), 1, reference_n=0.3,
                   prior=[PriorTrial((20, 20, 5, 5), 0.2, 0.1)]),  # type: ignore[arg-type]
     r"prior trial 0: gains must be Gains\(kp, ki, kd, kdd\)"),
])
def test_arguments_of_the_wrong_type_are_named(make: Any, what: str) -> None:
    # They failed as a bare "must be real number, not str" or an AttributeError (review).
    with pytest.raises(ValueError, match=what):
        make()


@pytest.mark.parametrize("bad", ["10", None, True])
def test_gains_that_are_not_numbers_are_refused_by_name(bad: object) -> None:
    tuner = Tuner(TunerConfig(), seed=1)
    with pytest.raises(TypeError, match="gains must be numbers"):
        tuner.tell(Gains(bad, 10.0, 0.0, 0.0), 0.1)  # type: ignore[arg-type]
    assert tuner.n_observations == 0
    tuner.tell(Gains(np.float32(5.0), 10, 0.0, 0.0), 0.1)  # type: ignore[arg-type]  # numpy: a number
    assert tuner.n_observations == 1


def test_small_gains_are_shown_not_rounded_to_zero() -> None:
    # print(tuner.ask()) in a box in other units showed "Kp=0.00 Ki=0.00 ..." (review).
    assert str(Gains(21.537, 0.0, 0.004743, 1e-7)) == "Kp=21.54 Ki=0.00 Kd=0.00474 Kdd=1e-07"


def test_the_next_proposal_is_asked_at_the_last_window_s_time() -> None:
    # Window k is stamped (k + 1) / 60 and the proposal after it asked at the same time:
    # the drift model's nowcast. Stamping k / 60 (one window past the data) was measured
    # to raise the regret (docs/tuner.md, "The drift also moves the stability edge").
    tuner = Tuner(TunerConfig(), seed=1)
    for k in range(3):
        tuner.tell(tuner.ask(), 0.05 + 0.01 * k)
        ctx = tuner._next_context()
        assert ctx is not None
        assert float(tuner._X[-1][-1]) == float(ctx[-1]) == (k + 1) / 60


def test_the_gp_numerics_run_on_one_blas_thread_and_give_the_callers_setting_back(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # An outside harness's tuner ran BLAS on every core: 6-9 times the CPU on a loaded
    # machine, nothing gained (found by review).
    from threadpoolctl import threadpool_info, threadpool_limits

    from fcpd.tuner import bo

    def blas_threads() -> set[int]:
        return {int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"}

    seen: list[set[int]] = []
    fit = getattr(bo, "fit_gp")  # noqa: B009 - not re-exported by bo, only used there

    def recording_fit(*args: Any, **kwargs: Any) -> Any:
        seen.append(blas_threads())
        return fit(*args, **kwargs)

    monkeypatch.setattr(bo, "fit_gp", recording_fit)
    tuner = Tuner(TunerConfig(), seed=1)
    with threadpool_limits(limits=2, user_api="blas"):
        outside = blas_threads()
        for k in range(7):
            gains = tuner.ask()
            tuner.tell(gains, 0.02 + 0.01 * k)
        assert tuner.best() is not None
        assert blas_threads() == outside  # given back after each call
    assert outside == {2} and seen and all(s == {1} for s in seen), seen


def test_overlapping_tuner_calls_in_two_threads_give_the_caller_s_blas_setting_back() -> None:
    # A limit per call: when the first of two overlapping calls (ask_async's step in a
    # thread, best() on the caller's) ended first, it restored two threads under the
    # other, whose own end then left the process on one (found by review).
    import threading

    from threadpoolctl import threadpool_info

    from fcpd.tuner.gp import on_one_blas_thread

    def blas_threads() -> set[int]:
        return {int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"}

    # The process's own default (OpenBLAS may ignore a worker thread's change once the
    # main thread has set a count itself, so the test sets none: docs/tuner.md).
    before = blas_threads()
    if max(before, default=1) < 2:
        pytest.skip("BLAS runs one thread here already")
    a_in, b_in, a_out = threading.Event(), threading.Event(), threading.Event()
    seen: dict[str, set[int]] = {}

    @on_one_blas_thread
    def first() -> None:
        a_in.set()
        assert b_in.wait(5.0)

    @on_one_blas_thread
    def second() -> None:
        b_in.set()
        assert a_out.wait(5.0)
        seen["after the first left"] = blas_threads()

    def run_first() -> None:
        first()
        a_out.set()

    worker = threading.Thread(target=run_first)
    worker.start()
    assert a_in.wait(5.0)
    second()
    worker.join(5.0)
    assert seen["after the first left"] == {1}
    assert blas_threads() == before


# -- a review of the API as an outside tester, 2026-12-21 -------------------------------

def test_a_space_built_from_the_box_alone_searches_as_the_tuner_s_own() -> None:
    # SearchSpace defaulted to the linear map while the tuner's default is the log scale,
    # so space=SearchSpace(cfg.bounds) proposed differently (Kd 23.8 against 13.5 at the
    # sixth proposal).
    cfg = TunerConfig()
    own, given = Tuner(cfg, seed=7), Tuner(cfg, seed=7, space=SearchSpace(cfg.bounds))
    for i in range(8):
        a, b = own.ask(), given.ask()
        assert a == b, i
        own.tell(a, bowl(own.space, a))
        given.tell(b, bowl(own.space, b))


def test_gains_outside_a_given_space_name_that_space_not_the_config() -> None:
    tuner = Tuner(TunerConfig(), seed=1, space=SearchSpace(BoundsConfig(kp=(10.0, 40.0))))
    with pytest.raises(ValueError, match=r"kp = 45 outside \[10, 40\] \(widen the Tuner's"
                                         r" space= box"):
        tuner.tell(Gains(45.0, 30.0, 0.0, 0.0), 0.05)
    with pytest.raises(ValueError, match=r"widen \[tuner.bounds\]"):
        Tuner(TunerConfig(), seed=1).tell(Gains(60.0, 30.0, 0.0, 0.0), 0.05)


def test_a_cost_that_underflows_per_reference_is_named_as_such() -> None:
    tuner = Tuner(TunerConfig(), 1, reference_n=1e10,
                  prior=[PriorTrial(Gains(20.0, 20.0, 0.0, 0.0), 0.2, 0.1)])
    with pytest.raises(ValueError, match=r"divided by F_r \(10000000000.0 N\) underflows"):
        tuner.tell(tuner.ask(), 1e-320)
    assert tuner.n_observations == 0


@pytest.mark.parametrize(("cost", "message"), [
    (None, "cost must be a number, got None"),
    (10**400, r"cost 10+\.\.\. \(401 characters\) is too large"),
], ids=["None", "10**400"])
def test_a_cost_that_is_no_float_says_which(cost: Any, message: str) -> None:
    tuner = Tuner(TunerConfig(), seed=1)
    with pytest.raises(ValueError, match=message):
        tuner.tell(tuner.ask(), cost)


@pytest.mark.parametrize("rmse", [math.nan, -5.0])
def test_an_aborted_window_s_rmse_is_checked_as_a_cost_is(rmse: float) -> None:
    tuner = Tuner(TunerConfig(), seed=1)
    with pytest.raises(ValueError, match="rmse_so_far_n must be an RMSE >= 0"):
        tuner.tell_aborted(tuner.ask(), rmse)
    assert tuner.n_observations == 0
    with pytest.raises(ValueError, match=r"rmse_so_far_n 10+.* is too large for a float"):
        tuner.tell_aborted(tuner.ask(), 10**400)  # was a bare OverflowError (a review)
    # A diverged window's inf and a 0 are taken, with the stand-in cost.
    assert tuner.tell_aborted(tuner.ask(), math.inf) == 1.0
    assert tuner.tell_aborted(tuner.ask(), 0.0) == 1.0


def test_the_paper_s_hand_tuning_outside_the_box_is_named_not_manual_gains() -> None:
    with pytest.raises(ValueError, match=r"manual_gains is not given, so initial = \"manual\""
                                         r" starts on the paper's hand tuning"):
        TunerConfig(bounds=BoundsConfig(kp=(10.0, 40.0)), initial="manual")
    with pytest.raises(ValueError, match=r"manual_gains: kp = 45.0 is outside bounds.kp"):
        TunerConfig(bounds=BoundsConfig(kp=(10.0, 40.0)), initial="manual",
                    manual_gains={"kp": 45.0, "ki": 20.0, "kd": 0.0, "kdd": 0.0})
