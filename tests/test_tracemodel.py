"""The trace model (fcpd.tuner.tracemodel): identification, replay, and the Tuner's use."""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
import pytest
from scipy.stats import spearmanr

from fcpd.config import FcpdConfig, TunerConfig
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.loop.gains import Gains
from fcpd.loop.pid import DualDerivativePid
from fcpd.tuner import tracemodel
from fcpd.tuner.bo import Tuner
from fcpd.tuner.space import SearchSpace
from fcpd.tuner.tracemodel import (
    FEED_LAGS,
    FORCE_LAGS,
    HISTORY,
    SPEED_LAGS,
    ArxModel,
    LoopConstants,
    WindowTrace,
    band_rows,
    clamped_share,
    identify,
    in_band,
    log_costs,
    normal_equations,
    regressors,
    representative,
    spread,
    stable,
    trace_judge,
    trace_suggest,
    window_stats,
    window_weights,
)

CFG = FcpdConfig().with_overrides({"control": {"reference_n": 0.3}, "sim": {"seed": 5}})


class Print:
    """fcpd's simulated printer and PID, window by window, recording each window's trace
    as the daemon would (the pure-Python plant: about 0.1 s a window)."""

    def __init__(self, cfg: FcpdConfig = CFG) -> None:
        self.cfg = cfg
        self.printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        self.period_s = self.printer.period_s
        self.pid = DualDerivativePid(cfg.control, Gains(5.0, 10.0, 0.0, 0.0), self.period_s)
        self.ref = cfg.control.reference_n
        for _ in range(round(cfg.window.warmup_s / self.period_s)):
            self._tick()

    def _tick(self) -> tuple[float, float, float]:
        s = self.printer._tick()
        u = self.pid.step(self.ref, s.force_n)
        self.printer.command_mm3_s = u
        return s.force_n, u, self.printer.motion.state().head_speed_mm_s

    def window(self, gains: Gains) -> tuple[float, WindowTrace]:
        self.pid.set_gains(gains)
        n = round(self.cfg.window.duration_s / self.period_s)
        rows = np.array([self._tick() for _ in range(n)])
        score_from = round(self.cfg.window.settle_s / self.period_s)
        rmse = float(np.sqrt(np.mean((self.ref - rows[score_from:, 0]) ** 2)))
        return rmse, WindowTrace.of(rows[:, 0], rows[:, 1], rows[:, 2], score_from,
                                    self.ref, self.cfg.control)

    def close(self) -> None:
        self.printer.close()


@pytest.fixture(scope="module")
def three_windows() -> list[tuple[Gains, float, WindowTrace]]:
    p = Print()
    out = []
    for g in (Gains(5.0, 10.0, 0.0, 0.0), Gains(15.0, 10.0, 10.0, 10.0),
              Gains(25.0, 15.0, 20.0, 0.0)):
        rmse, trace = p.window(g)
        out.append((g, rmse, trace))
    p.close()
    return out


def test_a_trace_that_cannot_be_replayed_is_refused_with_what_is_wrong() -> None:
    ok = np.zeros(100)
    ctl = CFG.control
    with pytest.raises(ValueError, match="differ in length"):
        WindowTrace.of(ok, ok[:99], ok, 50, 0.3, ctl)
    with pytest.raises(ValueError, match="score_from must be in"):
        WindowTrace.of(ok, ok, ok, 95, 0.3, ctl)
    bad = ok.copy()
    bad[3] = math.nan
    with pytest.raises(ValueError, match="feed_mm3_s holds a value that is not finite"):
        WindowTrace.of(ok, bad, ok, 50, 0.3, ctl)
    with pytest.raises(ValueError, match="reference_n must be a force > 0"):
        WindowTrace.of(ok, ok, ok, 50, 0.0, ctl)
    # Three 2-D traces were taken, and every later step failed inside numpy (a review).
    with pytest.raises(ValueError, match=r"force_n must be one value per tick \(1-D\)"):
        WindowTrace(np.zeros((100, 1)), ok, ok, 50, 0.3, LoopConstants.of(ctl))
    with pytest.raises(ValueError, match="score_from must be a tick index"):
        WindowTrace(ok, ok, ok, 50.5, 0.3, LoopConstants.of(ctl))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="loop must be LoopConstants"):
        WindowTrace(ok, ok, ok, 50, 0.3, None)  # type: ignore[arg-type]
    listed = WindowTrace(list(ok), ok, ok, 50, 0.3, LoopConstants.of(ctl))  # type: ignore[arg-type]
    assert isinstance(listed.force_n, np.ndarray) and listed.force_n.dtype == float


def test_the_regressors_are_the_lags_the_model_says() -> None:
    rng = np.random.default_rng(1)
    y, u, v = rng.random(60), rng.random(60), 100 * rng.random(60)
    X, target = regressors(WindowTrace.of(y, u, v, 30, 0.3, CFG.control))
    k = 40  # any tick
    row = X[k - HISTORY]
    expect = [*(y[k - i] for i in range(1, FORCE_LAGS + 1)),
              *(u[k - j] for j in range(1, FEED_LAGS + 1))]
    for j in range(SPEED_LAGS):
        expect += [v[k - j], math.sqrt(v[k - j])]
    assert np.allclose(row, [*expect, 1.0]) and target[k - HISTORY] == y[k]
    assert X.shape == (60 - HISTORY, FORCE_LAGS + FEED_LAGS + 2 * SPEED_LAGS + 1)


def test_the_normal_equations_identify_what_least_squares_on_the_band_rows_does(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    traces = [t for _, _, t in three_windows]
    rows = [(X[in_band(t, X, y)], y[in_band(t, X, y)])
            for t in traces for X, y in [regressors(t)]]
    X = np.vstack([r[0] for r in rows])
    y = np.concatenate([r[1] for r in rows])
    direct = ArxModel(np.linalg.lstsq(X, y, rcond=None)[0])
    summed = identify([normal_equations(t) for t in traces])
    g = np.array([[20.0, 20.0, 10.0, 0.0], [25.0, 15.0, 30.0, 0.0], [5.0, 10.0, 0.0, 0.0]])
    assert np.allclose(direct.replay_rmse(g, traces[-1]), summed.replay_rmse(g, traces[-1]),
                       rtol=1e-6)
    # The one-step fit explains the force to about the sensor's noise (3 mN simulated).
    assert 1e-3 < float(np.std(summed.residual(traces[-1]))) < 6e-3


def test_ticks_outside_the_force_band_are_left_out_of_the_identification(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    # A stretch at F = 0 and one at 2.5 F_r: their rows, and the rows whose force lags
    # reach into them, count for nothing; every other row counts.
    _, _, t = three_windows[0]
    force = t.force_n.copy()
    force[3000:3400] = 0.0
    force[6000:6200] = 2.5 * t.reference_n
    wild = WindowTrace(force, t.feed_mm3_s, t.head_speed_mm_s, t.score_from, t.reference_n,
                       t.loop)
    X, y = regressors(wild)
    ok = in_band(wild, X, y)
    r = t.reference_n
    expected = np.array([all(abs(force[k - j] - r) < r for j in range(FORCE_LAGS + 1))
                         for k in range(HISTORY, len(force))])
    assert np.array_equal(ok, expected)
    assert (~ok).sum() >= 400 + 4 + 200 + 4  # each stretch and the 4 rows after it
    G, h = normal_equations(wild)
    assert np.allclose(G, X[ok].T @ X[ok]) and np.allclose(h, X[ok].T @ y[ok])
    assert band_rows([(G, h)]) == ok.sum()


def test_a_print_with_no_tick_in_the_band_is_left_to_the_gp(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    # Every window far above F_r: no linear model to judge or propose by, so the step
    # declines (the Tuner then lets the GP step), rather than judging on a model of nothing.
    from fcpd.config import BoundsConfig
    from fcpd.tuner.integral import NO_RULE
    from fcpd.tuner.space import SearchSpace

    space = SearchSpace(BoundsConfig())
    wide = {i: WindowTrace(np.full_like(t.force_n, 3.0 * t.reference_n), t.feed_mm3_s,
                           t.head_speed_mm_s, t.score_from, t.reference_n, t.loop)
            for i, (_, _, t) in enumerate(three_windows)}
    unit = np.array([space.to_unit(g) for g, _, _ in three_windows])
    j = trace_judge(wide, {}, unit, [0, 1, 2], space, NO_RULE)
    assert j.incumbent_log_cost == math.inf and set(j.equations) == {0, 1, 2}
    s = trace_suggest(wide, {}, unit, [0, 1, 2], space, NO_RULE, 64, 1)
    assert s.incumbent_log_cost == math.inf
    # One window near F_r is enough.
    wide[1] = three_windows[1][2]
    assert math.isfinite(trace_judge(wide, {}, unit, [0, 1, 2], space,
                                     NO_RULE).incumbent_log_cost)


def test_replaying_the_controller_that_ran_gives_back_its_window(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    # The residual carries what the model does not explain, so the controller that made
    # the trace, replayed on it, scores (nearly) what it scored: only its state at the
    # switch is approximated.
    model = identify([normal_equations(t) for _, _, t in three_windows])
    for g, rmse, trace in three_windows:
        replayed = float(model.replay_rmse(np.array([g.as_tuple()]), trace)[0])
        assert replayed == pytest.approx(rmse, rel=0.02)


def test_the_model_ranks_controllers_as_the_printer_does(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    # Eight controllers from gentle to aggressive, each run for a window on the same
    # simulated print, against the model's prediction from the three windows before.
    model = identify([normal_equations(t) for _, _, t in three_windows])
    trials = [Gains(5, 10, 0, 0), Gains(10, 10, 5, 0), Gains(15, 15, 20, 0),
              Gains(22, 15, 35, 0), Gains(30, 20, 10, 0), Gains(40, 30, 0, 0),
              Gains(50, 50, 0, 0), Gains(20, 40, 80, 60)]
    p = Print()
    measured = [p.window(g)[0] for g in trials]
    p.close()
    predicted = log_costs(model, np.array([g.as_tuple() for g in trials]),
                          [t for _, _, t in three_windows], "clamped").mean(axis=0)
    rho = spearmanr(predicted, np.log(measured)).statistic
    assert rho > 0.8, (rho, measured, np.exp(predicted))


def test_a_tuner_told_traces_proposes_and_judges_by_the_trace_model() -> None:
    p = Print()
    tuner = Tuner(TunerConfig(initial="manual", manual_gains={"kp": 5.0, "ki": 10.0}), 3,
                  reference_n=0.3)
    told = []
    for w in range(6):
        g = tuner.ask()
        on = tuner.trace_model_on
        assert on == (w >= 3)  # after trace_model_after = 3 windows with their traces
        rmse, trace = p.window(g)
        tuner.tell(g, rmse, trace)
        told.append((g, rmse))
        if on:
            assert tuner.last_ei is None  # not a GP step
            assert not tuner.space.outside(g) and tuner.rule.ok(tuner.space.to_unit(g))
    p.close()
    best = tuner.best()
    assert best is not None and best.gains in [g for g, _ in told]
    assert best.gains == tuner.best(refit=False).gains  # type: ignore[union-attr]
    # The trace model's incumbent beats the hand-picked first controller, which ran 0.08 N.
    assert best.observed_cost < 0.5 * told[0][1]
    assert 0 < best.predicted_cost < 0.1


def test_the_trace_model_step_runs_in_a_worker_process_and_agrees_with_inline() -> None:
    p = Print()
    windows = []
    for g in (Gains(5.0, 10.0, 0.0, 0.0), Gains(15.0, 10.0, 10.0, 10.0),
              Gains(25.0, 15.0, 20.0, 0.0)):
        windows.append((g, *p.window(g)))
    p.close()

    def fresh() -> Tuner:
        t = Tuner(TunerConfig(), 9, reference_n=0.3)
        for g, rmse, trace in windows:
            t.tell(g, rmse, trace)
        return t

    import asyncio

    inline = fresh().ask()
    with ProcessPoolExecutor(1) as pool:
        remote = asyncio.run(fresh().ask_async(pool))
    assert inline == remote


def test_a_trace_of_the_wrong_type_is_refused_and_nothing_is_told() -> None:
    tuner = Tuner(TunerConfig(), 1)
    with pytest.raises(TypeError, match=r"trace must be a fcpd\.tuner\.tracemodel\.WindowTrace"):
        tuner.tell(Gains(5, 10, 0, 0), 0.05, np.zeros((10, 3)))  # type: ignore[arg-type]
    assert tuner.n_observations == 0


def test_without_traces_or_with_the_model_off_the_tuner_is_the_gp_tuner(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    plain, off = Tuner(TunerConfig(), 4), Tuner(TunerConfig(trace_model=False), 4)
    for g, rmse, trace in three_windows:
        plain.tell(g, rmse)
        off.tell(g, rmse, trace)
    assert not plain.trace_model_on and not off.trace_model_on
    assert plain.ask() == off.ask()


def every_controller_unstable(model: ArxModel, gains: np.ndarray,
                              windows: list[WindowTrace], mode: str) -> np.ndarray:
    """A stand-in for tracemodel.log_costs: every row unstable on every window."""
    return np.full((len(windows), len(gains)), np.inf)


def test_a_model_that_can_judge_no_tried_controller_leaves_the_step_to_the_gp(
        three_windows: list[tuple[Gains, float, WindowTrace]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Every tried controller unstable on the model (three wild windows, each a limit cycle
    # the clamp held): the trace model has nothing to rank them by.
    monkeypatch.setattr(tracemodel, "log_costs", every_controller_unstable)
    traced, plain = Tuner(TunerConfig(), 3, reference_n=0.3), Tuner(TunerConfig(), 3,
                                                                     reference_n=0.3)
    for g, rmse, trace in three_windows:
        traced.tell(g, rmse, trace)
        plain.tell(g, rmse)
    assert traced.trace_model_on
    assert traced.ask() == plain.ask()
    best, gp = traced.best(), plain.best()
    assert best is not None and gp is not None
    assert best.gains == gp.gains and best.predicted_cost == gp.predicted_cost
    assert math.isfinite(best.predicted_cost)
    assert traced.best(refit=False) == plain.best(refit=False)


def test_a_declined_trace_step_leaves_no_stale_step_record(
        three_windows: list[tuple[Gains, float, WindowTrace]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    # At window 4 the cold design still has a point to serve: a trace step that declines
    # hands the window to it, and what the window reports of its step (no expected
    # improvement, the step's process) must be this step's, not an earlier one's.
    monkeypatch.setattr(tracemodel, "log_costs", every_controller_unstable)
    tuner = Tuner(TunerConfig(), 3, reference_n=0.3)
    for g, rmse, trace in three_windows:
        tuner.tell(g, rmse, trace)
    tuner.last_ei, tuner.last_suggest_pid = 0.5, -1  # as an earlier step left them
    g = tuner.ask()
    assert g == tuner.space.from_unit(tuner._design[3])  # the design's next point
    assert tuner.last_ei is None
    assert tuner.last_suggest_pid == os.getpid()


def test_the_linear_loop_scores_as_the_clamped_replay_where_the_clamp_rests(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    model = identify([normal_equations(t) for _, _, t in three_windows])
    trace = three_windows[-1][2]
    calm = np.array([[20.0, 15.0, 10.0, 0.0], [23.0, 20.0, 30.0, 5.0], [15.0, 10.0, 10.0, 10.0]])
    assert np.allclose(model.linear_rmse(calm, trace), model.replay_rmse(calm, trace),
                       rtol=0.05)
    # A loop the linear model calls unstable scores infinite, never best.
    wild = np.array([[50.0, 50.0, 100.0, 100.0]])
    assert model.linear_rmse(wild, trace)[0] == math.inf


def test_the_stability_test_agrees_with_the_roots() -> None:
    rng = np.random.default_rng(7)
    # Polynomials in q⁻¹ with roots inside, on both sides of and just outside the circle.
    for _ in range(200):
        radii = rng.uniform(0.2, 1.05, 10)
        roots = radii * np.exp(1j * rng.uniform(0, np.pi, 10))
        poly = np.real(np.poly(np.concatenate([roots, roots.conj()])))  # z-polynomial
        assert stable(poly)[0] == bool(np.all(np.abs(np.roots(poly)) < 1.0))
    rows = np.array([[1.0, -1.9, 0.9025], [1.0, -2.0, 1.0], [2.0, -1.0, 0.0], [1.0, 0.0, 1.2]])
    assert stable(rows).tolist() == [True, False, True, False]
    assert stable(np.array([[1.0, np.nan, 0.5]])).tolist() == [False]


def test_the_linear_loop_is_infinite_exactly_where_the_model_loop_is_unstable(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    model = identify([normal_equations(t) for _, _, t in three_windows])
    trace = three_windows[-1][2]
    rng = np.random.default_rng(3)
    gains = rng.random((300, 4)) * np.array([50.0, 50.0, 100.0, 100.0])
    _, base, per_gain = model._loop_polynomials(trace.loop)
    radius = np.array([np.abs(np.roots(c)).max() for c in base + gains @ per_gain])
    assert ((radius > 1) & (radius < 1.01)).sum() >= 3  # some grow too slowly to overflow
    assert np.array_equal(np.isinf(model.linear_rmse(gains, trace)), radius >= 1.0)
    assert np.array_equal(np.isinf(model.spectral_rmse(gains, trace)), radius >= 1.0)


def test_the_linear_loop_settles_on_the_disturbance_level_not_on_one_noisy_sample(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    # A 10 mN spike in the first tick the model explains: the loop used to settle on that
    # one sample, and a slow integral then spent the window rejecting it as a step.
    model = identify([normal_equations(t) for _, _, t in three_windows])
    trace = three_windows[-1][2]
    force = trace.force_n.copy()
    force[HISTORY] += 0.01
    spiked = WindowTrace(force, trace.feed_mm3_s, trace.head_speed_mm_s, trace.score_from,
                         trace.reference_n, trace.loop)
    slow = np.array([[7.5, 5.0, 50.0, 20.0], [20.0, 5.0, 10.0, 0.0], [23.0, 20.0, 30.0, 5.0]])
    assert model.linear_rmse(slow, spiked) == pytest.approx(model.linear_rmse(slow, trace),
                                                           rel=0.02)


def test_the_spectral_screen_scores_as_the_linear_loop(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    model = identify([normal_equations(t) for _, _, t in three_windows])
    rng = np.random.default_rng(4)
    gains = rng.random((300, 4)) * np.array([50.0, 50.0, 100.0, 100.0])
    for _, _, trace in three_windows:
        exact, screen = model.linear_rmse(gains, trace), model.spectral_rmse(gains, trace)
        ok = np.isfinite(exact)
        error = np.abs(screen[ok] / exact[ok] - 1.0)
        assert np.median(error) < 0.02 and np.quantile(error, 0.9) < 0.1, np.quantile(
            error, [0.5, 0.9])
        # (It held 0.98 until the model was identified on the force band's ticks only;
        # one of these windows then gave 0.9796.)
        assert spearmanr(screen[ok], exact[ok]).statistic > 0.97


def test_the_screened_proposal_is_the_one_replaying_every_candidate_finds(
        three_windows: list[tuple[Gains, float, WindowTrace]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    tuner = Tuner(TunerConfig(), 2, reference_n=0.3)
    traces = {i: t for i, (_, _, t) in enumerate(three_windows)}
    tried = np.array([tuner.space.to_unit(g) for g, _, _ in three_windows])
    rule = tuner.rule

    def suggest() -> np.ndarray:
        return trace_suggest(traces, {}, tried, [0, 1, 2], tuner.space, rule, 1024, 11).x

    screened = suggest()
    monkeypatch.setattr(tracemodel, "SCREEN_KEEP", 1024)
    every = suggest()
    assert np.array_equal(screened, every)
    # And what it proposes beats every controller tried, on the model and the same windows.
    j = trace_judge(traces, {}, tried, [0, 1, 2], tuner.space, rule)
    rows = np.vstack([screened[None, :], tried])
    scores = log_costs(j.model, tuner.space.gains_of(rows), list(traces.values()),
                       "linear").mean(axis=0)
    assert scores[0] < scores[1:].min()


def test_two_controllers_judged_on_each_others_windows_do_not_tie(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    # Each window has one score left once its own controller's is out: nothing to centre
    # on, so the plain mean judges (centred, both tied and the first told won).
    from fcpd.config import BoundsConfig
    from fcpd.tuner.integral import NO_RULE
    from fcpd.tuner.space import SearchSpace

    space = SearchSpace(BoundsConfig())
    picks = []
    for order in ((1, 2), (2, 1)):
        traces = {i: three_windows[w][2] for i, w in enumerate(order)}
        unit = np.array([space.to_unit(three_windows[w][0]) for w in order])
        j = trace_judge(traces, {}, unit, [0, 1], space, NO_RULE, judging=[0, 1])
        picks.append(three_windows[order[j.incumbent_index]][0])
        # Its prediction is its own score on the other controller's window.
        other = traces[1 - j.incumbent_index]
        own_score = j.model.linear_rmse(space.gains_of(unit[[j.incumbent_index]]), other)
        assert j.incumbent_log_cost == pytest.approx(math.log(own_score[0]), rel=1e-12)
    assert picks[0] == picks[1] == Gains(15.0, 10.0, 10.0, 10.0)


def test_a_loop_without_integral_is_not_called_unstable_for_its_cancelled_root(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    # With Ki = 0, A·D + B·N has a root at exactly 1 that D·w never excites.
    model = identify([normal_equations(t) for _, _, t in three_windows])
    trace = three_windows[1][2]
    rows = np.array([[15.0, 0.0, 10.0, 10.0], [15.0, 1e-6, 10.0, 10.0]])
    linear = model.linear_rmse(rows, trace)
    assert np.all(np.isfinite(linear))
    assert linear[0] == pytest.approx(linear[1], rel=1e-3)
    assert model.spectral_rmse(rows[:1], trace)[0] == linear[0]  # filtered, not screened
    assert model.replay_rmse(rows[:1], trace)[0] == pytest.approx(linear[0], rel=0.05)


def test_windows_whose_feed_the_clamp_held_do_not_judge(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    trace = three_windows[1][2]
    n = len(trace.feed_mm3_s)
    assert clamped_share(trace) < 0.02  # a calm controller: the ripple's troughs alone
    feed = np.full(n, 3.0)
    feed[trace.score_from::5] = 0.0  # a fifth of the scored ticks at 0 feed
    held = WindowTrace(trace.force_n, feed, trace.head_speed_mm_s, trace.score_from,
                       trace.reference_n, trace.loop)
    assert clamped_share(held) == pytest.approx(0.2, abs=1e-3)
    # The paper's hand tuning (Kp = Ki = 50 at 0.3 N) holds the feed at 0 half the time.
    p = Print()
    wild = p.window(Gains(50.0, 50.0, 0.0, 0.0))[1]
    p.close()
    assert clamped_share(wild) > 0.3
    rmse = {0: 0.004, 1: 0.010, 2: 0.011}  # the clamped window the easiest, as late at 0.1 N
    assert representative(rmse, {0: clamped_share(wild), 1: 0.02, 2: 0.03}) == [1, 2]
    # When every window is held, all of them count (the model is poor then, but it is all).
    assert representative(rmse, {0: 0.5, 1: 0.4, 2: 0.3}) == [0]
    assert representative({0: 0.010, 1: 0.011}, {0: 0.5, 1: 0.4}) == [0, 1]


def test_the_judging_windows_are_spread_over_the_print_the_latest_in() -> None:
    assert spread([3, 1, 2], 4) == [1, 2, 3]
    assert spread(list(range(10)), 4) == [0, 3, 6, 9]
    assert spread(list(range(60)), 2) == [0, 59]


def test_a_controller_is_not_judged_on_its_own_window(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    # Replayed on its own window a controller scores what it scored; on the others what
    # the model predicts. With its own window in, the newest controller kept winning.
    from fcpd.config import BoundsConfig
    from fcpd.tuner.integral import NO_RULE
    from fcpd.tuner.space import SearchSpace
    from fcpd.tuner.tracemodel import trace_judge

    space = SearchSpace(BoundsConfig())
    traces = {i: t for i, (_, _, t) in enumerate(three_windows)}
    unit = np.array([space.to_unit(g) for g, _, _ in three_windows])
    j = trace_judge(traces, {}, unit, [0, 1, 2], space, NO_RULE)
    gains = space.gains_of(unit)
    # Window 0 (0.08 N, against 0.037 N for the others) is no window to judge by.
    assert representative(*window_stats(traces)) == [1, 2]
    logs = {k: np.log(j.model.linear_rmse(gains, traces[k])) for k in (1, 2)}
    # Each window's scores against its median controller's (of those judged there).
    level = {k: np.median([logs[k][i] for i in range(3) if i != k]) for k in (1, 2)}
    mean_level = np.mean(list(level.values()))
    expect = [np.mean([logs[k][i] - level[k] + mean_level for k in (1, 2) if k != i])
              for i in range(3)]
    assert j.incumbent_index == int(np.argmin(expect))
    assert j.incumbent_log_cost == pytest.approx(min(expect), rel=1e-12)


def test_a_controller_gains_nothing_by_the_difficulty_of_its_own_window(
        three_windows: list[tuple[Gains, float, WindowTrace]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Three windows judge; the first is twice as hard as the others for every controller.
    # Controller 0 ran it (so skips it) and is 10 % worse than controller 1 everywhere.
    from fcpd.config import BoundsConfig
    from fcpd.tuner.integral import NO_RULE
    from fcpd.tuner.space import SearchSpace

    space = SearchSpace(BoundsConfig())
    traces = {i: t for i, (_, _, t) in enumerate(three_windows)}
    unit = np.array([space.to_unit(g) for g, _, _ in three_windows])
    table = np.log(np.array([[0.022, 0.020, 0.040], [0.011, 0.010, 0.020],
                             [0.011, 0.010, 0.020]]))  # windows x controllers

    def log_costs(model: ArxModel, gains: np.ndarray, windows: list[WindowTrace],
                  mode: str) -> np.ndarray:
        out: np.ndarray = table[:len(windows), :len(gains)]
        return out

    monkeypatch.setattr(tracemodel, "log_costs", log_costs)
    j = trace_judge(traces, {}, unit, [0, 1, 2], space, NO_RULE, judging=[0, 1, 2])
    assert j.incumbent_index == 1
    # Its prediction stays an RMSE near what it scores over the three windows (0.0126 N
    # as a geometric mean), not one relative to the windows' levels.
    assert math.exp(j.incumbent_log_cost) == pytest.approx(0.0126, rel=0.1)


def test_a_long_print_keeps_a_bounded_number_of_traces_and_every_windows_equations(
        three_windows: list[tuple[Gains, float, WindowTrace]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    # A service is one endless print: its traces (240 kB a window) must not pile up.
    from fcpd.tuner import bo

    monkeypatch.setattr(bo, "TRACES_KEPT", 4)
    # Equal weights, so that the folded sums can be checked against every window's (the
    # weights are tested on their own below).
    tuner = Tuner(TunerConfig(trace_model_candidates=64, trace_model_density_length=0.0), 2,
                  reference_n=0.3)
    windows = three_windows * 3  # nine windows, the same three traces again
    for g, rmse, trace in windows:
        if tuner.trace_model_on:
            tuner.ask()  # reduces the traces told so far to their normal equations
        tuner.tell(g, rmse, trace)
    assert len(tuner._traces) <= 5 and min(tuner._traces) >= 4
    assert -1 in tuner._equations
    # The folded sums plus the kept windows' equations are every window's.
    kept = {i: normal_equations(t) for i, t in tuner._traces.items()
            if i not in tuner._equations}
    model = identify([*tuner._equations.values(), *kept.values()])
    every = identify([normal_equations(t) for _, _, t in windows])
    rows = np.array([[20.0, 15.0, 10.0, 0.0]])
    assert model.linear_rmse(rows, windows[-1][2]) == pytest.approx(
        every.linear_rmse(rows, windows[-1][2]), rel=1e-6)
    assert tuner.best() is not None


def test_windows_at_one_controller_weigh_in_the_model_as_one_window(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    # Late in a print most windows ran controllers near the incumbent; weighed equally they
    # outvoted the rest of the print in the identification (tracemodel.window_weights).
    (_, _, a), (_, _, b), _ = three_windows
    unit = np.array([[0.2, 0.2, 0.2, 0.2]] * 3 + [[0.8, 0.8, 0.8, 0.8]])
    keys = [0, 1, 2, 3]
    w = window_weights(keys, unit, 0.1)
    assert w == pytest.approx([1 / 3, 1 / 3, 1 / 3, 1.0], rel=1e-6)
    assert window_weights([-1, *keys], np.vstack([unit]), 0.0) == pytest.approx(np.ones(5))
    assert window_weights([-1, 0], unit, 0.1)[0] == 1.0  # the folded sum weighs 1
    eqs = [normal_equations(a)] * 3 + [normal_equations(b)]
    weighted = identify(eqs, w)
    once = identify([normal_equations(a), normal_equations(b)])
    assert weighted.theta == pytest.approx(once.theta, rel=1e-6, abs=1e-12)
    assert not np.allclose(identify(eqs).theta, once.theta, rtol=1e-3)  # the test can fail
    with pytest.raises(ValueError, match="one weight > 0"):
        identify(eqs, [1.0, 0.0, 1.0, 1.0])


def test_the_judge_identifies_with_the_windows_weighted_as_the_tuner_configures(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    from fcpd.config import BoundsConfig
    from fcpd.tuner.integral import NO_RULE
    from fcpd.tuner.space import SearchSpace

    space = SearchSpace(BoundsConfig())
    traces = {i: t for i, (_, _, t) in enumerate(three_windows)}
    unit = np.array([space.to_unit(g) for g, _, _ in three_windows])
    unit[1] = unit[0]  # two windows at one controller, as late in a print
    eqs = [normal_equations(t) for t in traces.values()]
    j = trace_judge(traces, {}, unit, [0, 1, 2], space, NO_RULE, density_length=0.1)
    w = window_weights([0, 1, 2], unit, 0.1)
    assert w[0] == pytest.approx(0.5, rel=1e-3) and w[1] == w[0]
    assert j.model.theta == pytest.approx(identify(eqs, w).theta, rel=1e-9, abs=1e-15)
    equal = trace_judge(traces, {}, unit, [0, 1, 2], space, NO_RULE)
    assert equal.model.theta == pytest.approx(identify(eqs).theta, rel=1e-9, abs=1e-15)
    # The Tuner passes its config's width to every step and judgement.
    tuner = Tuner(TunerConfig(), 3, reference_n=0.3)
    for g, rmse, trace in three_windows:
        tuner.tell(g, rmse, trace)
    assert TunerConfig().trace_model_density_length == 0.1
    assert tuner._trace_args()[-2:] == (0.1, [0, 1, 2])


def test_a_window_summed_away_keeps_the_weight_it_had_among_every_window_so_far(
        three_windows: list[tuple[Gains, float, WindowTrace]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    # A service's endless print: the windows summed away must not pile up weight at the
    # incumbent's controller without bound (counted among the kept windows only, each
    # added about 1/121 for ever: a review).
    from fcpd.tuner import bo

    monkeypatch.setattr(bo, "TRACES_KEPT", 4)
    tuner = Tuner(TunerConfig(trace_model_candidates=64), 2, reference_n=0.3)
    windows = three_windows * 3  # three controllers, each run three times
    for g, rmse, trace in windows:
        tuner.tell(g, rmse, trace)
    unit = np.array(tuner._X)[:, :tuner.space.dim]
    # Windows 0-4 were summed away, each as window t + 4 was told (TRACES_KEPT = 4).
    weights = [window_weights([k], unit, 0.1, list(range(k + 5)))[0] for k in range(5)]
    assert weights[0] < 0.6 and weights[3] < weights[0]  # 2, then 3 windows at its controller
    g_expected = sum(w * normal_equations(windows[k][2])[0] for k, w in enumerate(weights))
    assert tuner._equations[-1][0] == pytest.approx(g_expected, rel=1e-9)
    assert tuner.best() is not None


def test_a_kernel_too_narrow_to_compute_is_refused_by_the_config() -> None:
    with pytest.raises(ValueError, match=r"at least 0\.001"):
        TunerConfig(trace_model_density_length=1e-200)
    assert TunerConfig(trace_model_density_length=0.0).trace_model_density_length == 0.0


def _sixty_controllers(three_windows: list[tuple[Gains, float, WindowTrace]], seed: int
                      ) -> tuple[SearchSpace, dict[int, WindowTrace], np.ndarray]:
    """More tried controllers than the judge replays: the three windows' own and 57 more
    (Ki well above 1), with the box's search space and the traces by index."""
    from fcpd.config import BoundsConfig

    space = SearchSpace(BoundsConfig())
    traces = {i: t for i, (_, _, t) in enumerate(three_windows)}
    rng = np.random.default_rng(seed)
    unit = np.vstack([[space.to_unit(g) for g, _, _ in three_windows],
                      0.2 + 0.3 * rng.random((57, 4))])
    unit[3:, 1] = np.maximum(unit[3:, 1], 0.3)
    return space, traces, unit


def test_the_screened_judge_picks_what_replaying_every_controller_picks(
        three_windows: list[tuple[Gains, float, WindowTrace]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    from fcpd.tuner.integral import NO_RULE

    space, traces, unit = _sixty_controllers(three_windows, 4)
    judged = list(range(60))
    screened = trace_judge(traces, {}, unit, judged, space, NO_RULE)
    monkeypatch.setattr(tracemodel, "JUDGE_KEEP", 10 ** 6)
    full = trace_judge(traces, {}, unit, judged, space, NO_RULE)
    assert screened.incumbent_index == full.incumbent_index
    # (The screened-out rows set the windows' levels by the screen: a shift well under 1 %.)
    assert screened.incumbent_log_cost == pytest.approx(full.incumbent_log_cost, abs=0.01)
    # Where the integral rule allows only a controller the screen ranks low, that one is
    # replayed and picked, not passed over for the 32 the judge may not pick.
    from typing import cast

    from fcpd.tuner.integral import IntegralRule

    # The worst of the rows that judge no window of their own (rows 0-2 ran the three
    # windows): on all-infinite costs argmin says row 0, so a judging row proved nothing.
    worst = 3 + int(np.argmax(tracemodel._judged_log_costs(
        screened.model, space.gains_of(unit), list(traces.values()), "linear", [])[0].mean(
            axis=0)[3:]))

    class OnlyWorst:
        def ok(self, rows: np.ndarray) -> np.ndarray:
            mask: np.ndarray = np.arange(len(rows)) == worst
            return mask

    monkeypatch.setattr(tracemodel, "JUDGE_KEEP", 32)
    only = trace_judge(traces, {}, unit, judged, space, cast(IntegralRule, OnlyWorst()))
    assert only.incumbent_index == worst and math.isfinite(only.incumbent_log_cost)
    _, replayed = tracemodel._judged_log_costs(
        screened.model, space.gains_of(unit), list(traces.values()), "linear", [],
        np.arange(60) == worst)
    assert replayed[worst]
    # The last incumbent is replayed whatever the screen says of it.
    monkeypatch.setattr(tracemodel, "JUDGE_KEEP", 4)
    gains = space.gains_of(unit)
    _, replayed = tracemodel._judged_log_costs(screened.model, gains,
                                               list(traces.values()), "linear", [59])
    assert replayed[59] and replayed.sum() >= 4


def test_a_controller_the_judge_did_not_replay_is_never_picked(
        three_windows: list[tuple[Gains, float, WindowTrace]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Its screened score only sets its windows' levels: even one far better than any
    # replayed controller's is passed over.
    from fcpd.tuner.integral import NO_RULE

    space, traces, unit = _sixty_controllers(three_windows, 5)
    judge = tracemodel._judged_log_costs
    screened_out: list[int] = []

    def flattering(*args: Any, **kw: Any) -> tuple[np.ndarray, np.ndarray]:
        logs, replayed = judge(*args, **kw)
        row = int(np.flatnonzero(~replayed)[-1])
        screened_out.append(row)
        logs = logs.copy()
        logs[:, row] = -50.0  # a screened score better than anything replayed
        return logs, replayed

    monkeypatch.setattr(tracemodel, "_judged_log_costs", flattering)
    j = trace_judge(traces, {}, unit, list(range(60)), space, NO_RULE)
    assert screened_out and j.incumbent_index != screened_out[0]
    assert math.isfinite(j.incumbent_log_cost) and j.incumbent_log_cost > -10


def test_the_judge_replays_every_controller_with_almost_no_integral_action(
        three_windows: list[tuple[Gains, float, WindowTrace]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    # The screen overestimates Ki < 1 (the linear loop settled on the lead): those rows are
    # replayed, however the screen ranks them.
    from fcpd.config import BoundsConfig
    from fcpd.tuner.space import SearchSpace

    space = SearchSpace(BoundsConfig())
    windows = [t for _, _, t in three_windows]
    rng = np.random.default_rng(6)
    unit = 0.2 + 0.3 * rng.random((40, 4))
    low = [7, 23, 31]
    unit[low, 1] = 0.3 / 50.0  # Ki 0.3
    gains = space.gains_of(unit)
    model = identify([normal_equations(t) for t in windows])
    monkeypatch.setattr(tracemodel, "JUDGE_KEEP", 4)
    rank = tracemodel.screen_log_costs(model, gains, windows).mean(axis=0)
    top = set(np.argsort(rank, kind="stable")[:4].tolist())
    assert not set(low) <= top  # the screen alone would leave one of them out
    _, replayed = tracemodel._judged_log_costs(model, gains, windows, "linear", [])
    assert replayed[low].all() and replayed.sum() == len(top | set(low))


def test_the_judges_screen_ranks_each_controller_as_the_judge_judges_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Four windows, the first far harder (+1 in ln RMSE), 40 controllers; row 0 ran the
    # hard window. The screen's rank leaves a row's own window out and takes each window
    # against its median row: row 0 then ranks by its quality alone, neither lifted for
    # skipping the hard window nor sunk by what it scored on its own.
    n = 40
    quality = np.linspace(0.0, 0.39, n)  # row j's true ln-cost offset; rows 1-4 the best
    level = np.array([1.0, 0.0, 0.1, 0.05])
    gains = np.tile([20.0, 20.0, 10.0, 0.0], (n, 1))
    own = np.zeros((4, n), dtype=bool)
    own[0, 0] = True
    monkeypatch.setattr(tracemodel, "JUDGE_KEEP", 4)
    monkeypatch.setattr(tracemodel, "log_costs",
                        lambda model, g, windows, mode: np.zeros((len(windows), len(g))))

    def replayed_with(row0_quality: float, own_extra: float) -> np.ndarray:
        q = quality.copy()
        q[0] = row0_quality
        screen = level[:, None] + q[None, :]
        screen[0, 0] += own_extra  # what row 0 scored on its own window
        monkeypatch.setattr(tracemodel, "screen_log_costs", lambda *a: screen)
        _, replayed = tracemodel._judged_log_costs(
            None, gains, [None] * 4, "linear", [], None, own)  # type: ignore[arg-type,list-item]
        return replayed

    # Just worse than the best four: not replayed (uncentred, skipping the hard window
    # would have lifted it into them).
    assert not replayed_with(quality[4] + 0.005, 0.0)[0]
    # Among the best, though its own window went badly: replayed (ranked with its own
    # window, it would have sunk out of them).
    assert replayed_with(0.0, 2.0)[0]
    # Rows the screen calls unstable do not fill the replays' empty places.
    unstable = level[:, None] + quality[None, :]
    unstable[:, 2:] = np.inf
    monkeypatch.setattr(tracemodel, "screen_log_costs", lambda *a: unstable)
    _, replayed = tracemodel._judged_log_costs(
        None, gains, [None] * 4, "linear", [], None, own)  # type: ignore[arg-type,list-item]
    assert replayed.tolist() == [True, True] + [False] * (n - 2)


def test_a_replay_with_nothing_to_score_is_refused(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    model = identify([normal_equations(t) for _, _, t in three_windows])
    long, = [t for _, _, t in three_windows[:1]]
    n = len(long.force_n)
    short = WindowTrace(long.force_n[:n // 2], long.feed_mm3_s[:n // 2],
                        long.head_speed_mm_s[:n // 2], 100, 0.3, long.loop)
    late = WindowTrace(long.force_n, long.feed_mm3_s, long.head_speed_mm_s, n - 100, 0.3,
                       long.loop)
    with pytest.raises(ValueError, match="scored from a tick at or past the shortest"):
        model.replay_many([(np.array([[20.0, 15.0, 10.0, 0.0]]), t) for t in (short, late)])


def test_traces_no_step_will_use_are_not_kept(
        three_windows: list[tuple[Gains, float, WindowTrace]]) -> None:
    off = Tuner(TunerConfig(trace_model=False), 1)
    for g, rmse, trace in three_windows:
        off.tell(g, rmse, trace)
    assert off._traces == {} and off.n_observations == 3
