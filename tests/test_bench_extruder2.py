"""bench/extruder2.py: the outside tester's FFF extruder, on which the acceptance's
"independent plant" check compared the tuner with random search and Optuna."""

from __future__ import annotations

import dataclasses
import math

import pytest

from bench import extruder2

PAPER = (50.0, 50.0, 0.0, 0.0)  # the paper's hand tuning


def test_settled_is_the_first_window_from_which_the_regret_stays_in_the_band() -> None:
    assert extruder2.settled([1.0, 0.05, 0.2, 0.09, 0.0]) == 4
    assert extruder2.settled([0.0, 0.0]) == 1
    assert extruder2.settled([0.0, 0.5]) == 3  # never: one past the end
    assert extruder2.settled([0.0, math.inf]) == 3


@pytest.mark.parametrize("reference", [0.3, 0.2])
def test_the_hard_coded_optimum_costs_f_star(reference: float) -> None:
    f_star, gains = extruder2.F_STAR[reference]
    assert extruder2.true_cost(gains, reference) == pytest.approx(f_star, rel=1e-9)


def test_a_window_of_the_best_gains_costs_near_f_star_and_the_paper_s_many_times_more(
        ) -> None:
    f_star, best = extruder2.F_STAR[0.3]
    # The tester's score.py: the paper's hand tuning costs 17.65 × f* at 0.3 N.
    assert extruder2.true_cost(PAPER, 0.3) / f_star == pytest.approx(17.7, abs=0.5)
    # One window of a print (not the true cost's fixed windows) scatters about f*.
    good_rmse, good_div = extruder2.Print(3, 0.3).window(best)
    bad_rmse, bad_div = extruder2.Print(3, 0.3).window(PAPER)
    assert not good_div and not bad_div
    assert 0.5 * f_star < good_rmse < 1.5 * f_star
    assert bad_rmse > 10 * f_star


def test_the_same_seed_gives_the_same_windows() -> None:
    gains = [(5.0, 10.0, 0.0, 0.0), PAPER, (20.0, 40.0, 10.0, 30.0)]

    def costs(seed: int) -> list[tuple[float, bool, float]]:
        pr = extruder2.Print(seed, 0.3)
        out = []
        for g in gains:
            rmse, div = pr.window(g)
            out.append((rmse, div, pr.last_sat))
        return out

    assert costs(5) == costs(5)
    assert costs(5) != costs(6)
    assert extruder2.run_print("random", 0.3, 2, 3).rmse == \
        extruder2.run_print("random", 0.3, 2, 3).rmse


def test_a_window_on_the_feed_limits_counts_as_unstable() -> None:
    pr = extruder2.Print(1, 0.3)
    rmse, div = pr.window((50.0, 50.0, 100.0, 0.0))  # the box's corner: it rings
    assert not div and rmse > 10 * extruder2.F_STAR[0.3][0]
    assert pr.last_sat > extruder2.SAT_UNSTABLE


def test_a_tripped_window_re_primes_the_print_and_reaches_fcpd_as_inf(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from fcpd.loop.gains import Gains
    from fcpd.tuner.bo import Tuner

    told: list[float] = []
    real = Tuner.tell

    def spy(self: Tuner, gains: Gains, cost: float, trace: object = None) -> None:
        told.append(cost)
        real(self, gains, cost, trace)  # type: ignore[arg-type]

    monkeypatch.setattr(Tuner, "tell", spy)
    monkeypatch.setattr(extruder2, "run_window", lambda *a: (math.inf, True, 1.0))
    pr = extruder2.Print(1, 0.3)
    before = pr.state
    assert pr.window(PAPER) == (math.inf, True)
    assert pr.trips == 1 and pr.state is not before and pr.last_sat == 1.0
    rec = extruder2.run_print("fcpd", 0.3, 1, 2)
    assert told == [math.inf, math.inf] and rec.tripped == [True, True]
    s = extruder2.summarize("fcpd", [rec], extruder2.F_STAR[0.3][0])
    assert s.unstable_share == s.tripped_share == 1.0


@pytest.mark.parametrize("method", ["fcpd", "random"])
def test_a_short_run_completes_with_the_summary_s_fields(method: str) -> None:
    records = [extruder2.run_print(method, 0.3, seed, 5) for seed in (1, 2)]
    for rec in records:
        assert len(rec.rmse) == len(rec.gains) == len(rec.incumbent) == len(rec.sat) == 5
        assert all(0.0 <= g[i] <= extruder2.BOX_HIGH[i] for g in rec.gains for i in range(4))
        assert rec.incumbent[-1] is not None
    s = extruder2.summarize(method, records, extruder2.F_STAR[0.3][0])
    assert {f.name for f in dataclasses.fields(s)} == {
        "method", "seeds", "windows", "settle_median", "settle_p90", "regret_20_median",
        "regret_end_median", "regret_end_p90", "unstable_share", "tripped_share",
        "cpu_s_per_print"}
    assert (s.method, s.seeds, s.windows) == (method, 2, 5)
    assert 1 <= s.settle_median <= 6 and 1 <= s.settle_p90 <= 6
    assert s.regret_end_median >= 0 and s.regret_end_p90 >= 0  # f* is the optimum
    assert 0.0 <= s.tripped_share <= s.unstable_share <= 1.0
    assert extruder2.row(s).startswith(method)


def test_the_benchmark_prints_a_row_per_method(capsys: pytest.CaptureFixture[str]) -> None:
    assert extruder2.main(["--seeds", "1", "--windows", "2", "--methods", "random",
                           "fcpd", "--set", "model_drift=false"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("F_r = 0.3 N, f* = 0.00867 N")
    assert lines[1].split()[:3] == ["method", "seeds", "settle"] and "regret@2" in lines[1]
    assert lines[2].startswith("random ") and lines[3].startswith("fcpd model_drift=false ")
    assert extruder2.main(["--set", "nonsense=1"]) == 2
    assert extruder2.main(["--set", "model_drift=flase"]) == 2  # not JSON
    assert extruder2.main(["--reference", "0.25", "--methods", "random"]) == 2  # no f*


def test_optuna_tpe_tells_a_diverged_window_as_ln_10(monkeypatch: pytest.MonkeyPatch) -> None:
    optuna = pytest.importorskip("optuna")
    told: list[float] = []
    real = optuna.study.Study.tell

    def spy(self: object, trial: object, value: float, *args: object, **kw: object) -> object:
        told.append(value)
        return real(self, trial, value, *args, **kw)

    monkeypatch.setattr(optuna.study.Study, "tell", spy)
    rec = extruder2.run_print("optuna-tpe", 0.3, 1, 3)
    assert len(rec.rmse) == 3 and rec.incumbent[-1] is not None
    assert told == [math.log(c) if math.isfinite(c) else math.log(10.0) for c in rec.rmse]
    monkeypatch.setattr(extruder2, "run_window", lambda *a: (math.inf, True, 1.0))
    rec = extruder2.run_print("optuna-tpe", 0.3, 1, 2)
    assert rec.tripped == [True, True] and rec.incumbent == [None, None]
    assert told[-2:] == [math.log(10.0)] * 2


def test_the_summary_uses_the_project_s_p90_and_median_of_windows(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # The tester's score.py interpolated the P90 (0.81 here, between two prints) and took a
    # plain median of windows (2.5, between a settled print and a never-settled one); the
    # project's tables use numpy's "higher" P90 and show such a median as ">W" (a review).
    finals = [0.0] * 5 + [0.5, 0.6, 0.7, 0.8, 0.9]
    records = [extruder2.PrintRecord("fcpd", 0.3, seed, rmse=[0.01] * 3, sat=[0.0] * 3,
                                     tripped=[False] * 3, incumbent=[None] * 3)
               for seed in range(len(finals))]
    by_seed = {r.seed: [x] * 3 for r, x in zip(records, finals, strict=True)}
    monkeypatch.setattr(extruder2, "regrets", lambda rec, f_star: by_seed[rec.seed])
    s = extruder2.summarize("fcpd", records, 1.0)
    assert s.regret_end_p90 == pytest.approx(0.9)
    assert s.settle_median == 4 and extruder2.row(s).split()[2] == ">3"


def test_the_trace_model_describes_the_testers_controller_and_replays_its_windows() -> None:
    # Its derivatives differ in form from fcpd's (on the filter's updated state, per N /
    # 10 ms) and its feed may go to -2: LoopConstants carries both. The controller that
    # ran a window, replayed on the model of that print's windows, scores what it scored.
    import numpy as np

    from fcpd.tuner.tracemodel import identify, normal_equations

    pr = extruder2.Print(1, 0.3)
    windows = []
    for g in ((5.0, 10.0, 0.0, 0.0), (30.9, 50.0, 30.0, 0.0), (20.0, 30.0, 10.0, 5.0),
              (25.0, 40.0, 40.0, 10.0)):
        rmse, div = pr.window(g)
        assert not div
        windows.append((g, rmse, extruder2.window_trace(pr.last_trace, 0.3)))
    assert windows[0][2].loop.u_min_mm3_s == extruder2.U_MIN
    model = identify([normal_equations(t) for _, _, t in windows])
    for g, rmse, trace in windows:
        replayed = float(model.replay_rmse(np.array([g]), trace)[0])
        assert replayed == pytest.approx(rmse, rel=0.05)


def test_fcpd_told_the_testers_traces_tunes_by_the_trace_model() -> None:
    rec = extruder2.run_print("fcpd-trace", 0.3, 1, 6)
    assert all(math.isfinite(c) for c in rec.rmse)
    f_star = extruder2.F_STAR[0.3][0]
    inc = rec.incumbent[-1]
    assert inc is not None
    # The first controller (the relay's warm-up gains, Kp 5, Ki 10) costs 2.6 x f* here;
    # after six windows, three of them the trace model's, the incumbent is within 10 %
    # (the GP tuner told costs alone had 3.1 x f* then).
    assert rec.gains[0] == (5.0, 10.0, 0.0, 0.0)
    assert extruder2.cached_true_cost(rec.gains[0], 0.3) > 2 * f_star
    assert extruder2.cached_true_cost(inc, 0.3) < 1.1 * f_star


def test_the_testers_commands_are_fcpd_s_pid_form_under_loop_constants() -> None:
    # The mapping itself: fcpd's PID form (the replay's step, fcpd.tuner.tracemodel), run
    # with loop_constants() on the measured force the tester's PID saw, gives back every
    # command it sent (a window whose feed never reaches a limit, where the two
    # anti-windups, deciding on the integral before and after the period's step, agree).
    from dataclasses import replace

    import numpy as np

    from fcpd.tuner.tracemodel import LoopConstants

    pr = extruder2.Print(2, 0.3)
    pr.window((20.0, 30.0, 10.0, 5.0))
    state = pr.state.copy()
    kp, ki, kd, kdd = 25.0, 40.0, 40.0, 10.0
    pr.window((kp, ki, kd, kdd))
    assert pr.last_sat == 0.0
    f_meas, u_sent = pr.last_trace[:, 0], pr.last_trace[:, 1]

    def commands(loop: LoopConstants) -> np.ndarray:
        fast, slow = state[extruder2.S_LF], state[extruder2.S_LS]
        integral, u_prev = state[extruder2.S_I], state[extruder2.S_UPREV]
        out = np.empty(len(f_meas))
        for k, f in enumerate(f_meas):
            d_fast, d_slow = loop.a_fast * (f - fast), loop.a_slow * (f - slow)
            fast, slow = fast + d_fast, slow + d_slow
            e = 0.3 - f
            pd = kp * e - (loop.derivative_scale * kd * d_fast
                           + loop.slow_scale * kdd * d_slow) / loop.period_s
            integral += ki * loop.period_s * e
            u = min(max(pd + integral, loop.u_min_mm3_s), loop.u_max_mm3_s)
            u_prev = min(max(u, u_prev - loop.du_max_mm3_s), u_prev + loop.du_max_mm3_s)
            out[k] = u_prev
        return out

    loop = extruder2.loop_constants()
    assert np.max(np.abs(commands(loop) - u_sent)) < 1e-9
    # Either derivative's scale 10 % off, or fcpd's one scale for both, shows.
    for wrong in (replace(loop, derivative_scale=1.1 * loop.derivative_scale),
                  replace(loop, slow_derivative_scale=1.1 * loop.slow_scale),
                  replace(loop, slow_derivative_scale=None)):
        assert np.max(np.abs(commands(wrong) - u_sent)) > 1e-4


def test_a_diverged_window_reaches_the_trace_model_as_inf_without_a_trace(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from fcpd.tuner.bo import Tuner

    told: list[object] = []
    real = Tuner.tell

    def spy(self: Tuner, gains: object, cost: float, trace: object = None) -> None:
        told.append((cost, trace))
        real(self, gains, cost, trace)  # type: ignore[arg-type]

    monkeypatch.setattr(Tuner, "tell", spy)
    monkeypatch.setattr(extruder2, "run_window", lambda *a: (math.inf, True, 1.0))
    rec = extruder2.run_print("fcpd-trace", 0.3, 1, 2)
    assert rec.rmse == [math.inf, math.inf] and rec.tripped == [True, True]
    assert told == [(math.inf, None), (math.inf, None)]
