"""A window's trace as a model of the loop: the cost of any gains, predicted by replay.

A window's RMSE is one noisy number, but the window also recorded, at every control tick,
the force the sensor measured, the feed the PID commanded and the head's speed. From the
traces of every window so far this module identifies a linear ARX model of the plant

    y[k] = Σ a_i y[k−i] + Σ b_j u[k−j] + Σ c_j·φ(v[k−j]) + c_0 + r[k]

(y the measured force, u the feed command, v the head speed with φ(v) = (v, √v), r the
equation error: what the feed and the motion do not explain, the sensor's noise and
drift included), fitted on the ticks at which the force lay between 0 and 2 F_r (a wild
window's limit cycle, its force at several times F_r, is no linear plant's), and
predicts any gains' RMSE by running fcpd's PID — its clamp, slew limit and anti-windup
included — against the model with the *recorded* head speed and residual of a window.
Every candidate then meets the same disturbance (common random numbers), so candidates
are compared without the window-to-window noise that holds the GP's judgement back
(docs/tuner.md, "The window's trace as a model").

Nothing here knows fcpd's simulated plant: the model's orders and the basis φ are generic
choices, and the model is fitted to whatever the traces hold. It needs the traces, which
the daemon passes with each window (``Tuner.tell(..., trace=)``); a caller of the Python
API that passes none gets the GP tuner alone.

Plain numpy and scipy. A proposal ranks its 1024 candidates by the linear loop's error
spectrum (a matrix product) and replays only the best 64 tick by tick: a step is about
0.1 s at 30 windows, and it runs where the GP runs, off the event loop.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.signal import lfilter as _lfilter
from scipy.signal import lfiltic as _lfiltic

from fcpd.config import ControlConfig
from fcpd.tuner.integral import IntegralRule
from fcpd.tuner.space import SearchSpace

# Model orders: force lags (the plant's own dynamics), feed lags (the actuator and sensor
# delays, 5 + 2 + 1 ms on a typical extruder: 16 taps at 1 kHz cover them with room), head
# speed lags (the motion's effect through the same sensor path).
FORCE_LAGS, FEED_LAGS, SPEED_LAGS = 4, 16, 8
HISTORY = max(FORCE_LAGS, FEED_LAGS, SPEED_LAGS)
# The clamped replay holds each tick's force to [0, this × F_r] (the plant's own floor at
# 0; the cap keeps a controller gone unstable on the model finite, and large).
REPLAY_FORCE_CAP = 30.0
# The model is identified on the ticks at which the force and its lags lay within this
# share of F_r about F_r (0 < F < 2 F_r), where the plant is near the operating point the
# judge and the proposal care about. A wild controller's window (the hand tuning, the
# design points) is a limit cycle: the feed sits at its floor for 40-67 % of it and the
# force swings to 4-7 x F_r (0.14-2.1 N at 0.3 N, family-11 and the stiff plant), half its
# ticks above 2 F_r, where the stiffening spring and the outflow's power law are far from
# their slopes at F_r and no linear model holds (none went below 0.13 N: the lower edge
# is the band's mirror, not the filament going slack). Weighed fully, the four such
# windows of a print (each weighing about one, as a lone controller does) put the model's
# stability boundary short of the plant's (family-11, window 60: f*'s gains unstable on
# it; without those windows, their cost predicted within 3 %), and the incumbent was held
# below the optimal Kp. With the band, the stiff plant's prints (seeds 41-60) end 3.9 %
# above f* instead of 6.6 %, and both family-11 prints settle (docs/tuner.md, the "force
# band" row and its measurements).
IDENTIFY_FORCE_BAND = 1.0
# With fewer ticks in the band than this (0.2 s) over every window, there is no model to
# judge by: the step is the GP's. (A window taken whole below such a count, as first
# built, brought back the wildest windows' every tick just because they were wildest: a
# review.)
BAND_ROWS_MIN = 200
T = TypeVar("T")


@dataclass(frozen=True)
class LoopConstants:
    """What the replay needs to know of the PID: fcpd.loop.pid.DualDerivativePid's form,
    u = Kp·e + I − Kd·(s/T)·Δf − Kdd·(s'/T)·Δs, with f and s the measured force's two
    first-order filters (f += a_fast·(y − f), Δf that step; s likewise with a_slow), T the
    period, s the derivative scale (s' = ``slow_derivative_scale``, by default s), I
    integrating Ki·e·T, and u clamped to [u_min, u_max] and slew-limited. A PID whose
    derivatives are proportional to these steps maps onto it by its scales; an
    anti-windup that decides on the integral before the period's step (fcpd's decides
    after it) differs on the tick the command crosses a limit only."""

    period_s: float
    u_max_mm3_s: float
    du_max_mm3_s: float  # slew per period
    derivative_scale: float
    a_fast: float
    a_slow: float
    slow_derivative_scale: float | None = None  # None: derivative_scale
    u_min_mm3_s: float = 0.0

    @property
    def slow_scale(self) -> float:
        """The slow derivative's scale."""
        return (self.derivative_scale if self.slow_derivative_scale is None
                else self.slow_derivative_scale)

    @classmethod
    def of(cls, control: ControlConfig) -> LoopConstants:
        period_s = 1.0 / control.rate_hz
        return cls(period_s, control.u_max_mm3_s, control.slew_mm3_s2 * period_s,
                   control.derivative_scale,
                   1.0 - math.exp(-period_s / control.fast_tau_s),
                   1.0 - math.exp(-period_s / control.slow_tau_s))


@dataclass(frozen=True)
class WindowTrace:
    """One window, tick by tick: ``force_n`` the measured force, ``feed_mm3_s`` the command
    the controller sent after that sample, ``head_speed_mm_s`` the head's speed; the
    window is scored from tick ``score_from`` (its settle time) against ``reference_n``,
    by the PID of ``loop``."""

    force_n: np.ndarray
    feed_mm3_s: np.ndarray
    head_speed_mm_s: np.ndarray
    score_from: int
    reference_n: float
    loop: LoopConstants

    def __post_init__(self) -> None:
        # Coerced and checked here, so a bad trace is refused when told, naming what is
        # wrong (three 2-D traces were taken, and every later step failed in numpy).
        for name in ("force_n", "feed_mm3_s", "head_speed_mm_s"):
            try:
                a = np.asarray(getattr(self, name), dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"trace: {name} must be numbers, one per tick") from None
            if a.ndim != 1:
                raise ValueError(f"trace: {name} must be one value per tick (1-D), got"
                                 f" shape {a.shape}")
            object.__setattr__(self, name, a)
        if isinstance(self.score_from, bool) or not isinstance(self.score_from,
                                                                int | np.integer):
            raise ValueError(f"trace: score_from must be a tick index (an int), got"
                             f" {self.score_from!r}")
        if not isinstance(self.loop, LoopConstants):
            raise ValueError(f"trace: loop must be LoopConstants (LoopConstants.of(control)),"
                             f" got {type(self.loop).__name__}")
        if isinstance(self.reference_n, bool) or not isinstance(self.reference_n,
                                                                 int | float | np.floating):
            raise ValueError(f"trace: reference_n must be a force in N, got"
                             f" {self.reference_n!r}")
        n = len(self.force_n)
        if not len(self.feed_mm3_s) == len(self.head_speed_mm_s) == n:
            raise ValueError(f"trace: force, feed and head speed differ in length"
                             f" ({n}, {len(self.feed_mm3_s)}, {len(self.head_speed_mm_s)})")
        if not HISTORY <= self.score_from < n - HISTORY:
            raise ValueError(f"trace: score_from must be in [{HISTORY}, {n - HISTORY})"
                             f" for {n} ticks (got {self.score_from})")
        for name in ("force_n", "feed_mm3_s", "head_speed_mm_s"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"trace: {name} holds a value that is not finite")
        if not (math.isfinite(self.reference_n) and self.reference_n > 0):
            raise ValueError(f"trace: reference_n must be a force > 0 (got"
                             f" {self.reference_n!r})")

    @classmethod
    def of(cls, force_n: Sequence[float] | np.ndarray, feed_mm3_s: Sequence[float] | np.ndarray,
           head_speed_mm_s: Sequence[float] | np.ndarray, score_from: int,
           reference_n: float, control: ControlConfig) -> WindowTrace:
        """A trace of float64 copies of the three series, for the PID ``control``
        configures."""
        return cls(np.array(force_n, dtype=float), np.array(feed_mm3_s, dtype=float),
                   np.array(head_speed_mm_s, dtype=float), int(score_from),
                   float(reference_n), LoopConstants.of(control))


def lfilter(b: np.ndarray | list[float], a: np.ndarray | list[float],
            x: np.ndarray, zi: np.ndarray | None = None) -> np.ndarray:
    """scipy.signal.lfilter, typed (the output alone, also with an initial state)."""
    if zi is None:
        out: np.ndarray = _lfilter(b, a, x)
        return out
    filtered: np.ndarray = _lfilter(b, a, x, zi=zi)[0]
    return filtered


def lfiltic(b: np.ndarray | list[float], a: np.ndarray | list[float],
            y: np.ndarray | list[float], x: np.ndarray) -> np.ndarray:
    """scipy.signal.lfiltic, typed."""
    out: np.ndarray = _lfiltic(b, a, y, x)
    return out


def _speed_basis(v: np.ndarray) -> np.ndarray:
    v = np.maximum(v, 0.0)
    return np.stack([v, np.sqrt(v)], axis=1)


def regressors(trace: WindowTrace) -> tuple[np.ndarray, np.ndarray]:
    """The ARX regressor rows of ``trace`` (one per tick from :data:`HISTORY` on) and the
    force each row explains."""
    y, u = trace.force_n, trace.feed_mm3_s
    phi = _speed_basis(trace.head_speed_mm_s)
    n = len(y)
    k = np.arange(HISTORY, n)
    # Column blocks, newest lag first: y[k-1..k-NA], u[k-1..k-NB], phi[k..k-NV+1], 1.
    ylags = sliding_window_view(y, FORCE_LAGS)[k - FORCE_LAGS][:, ::-1]
    ulags = sliding_window_view(u, FEED_LAGS)[k - FEED_LAGS][:, ::-1]
    vlags = sliding_window_view(phi, SPEED_LAGS, axis=0)[k - SPEED_LAGS + 1]  # (m, 2, NV)
    vlags = vlags[:, :, ::-1].transpose(0, 2, 1).reshape(len(k), -1)
    X = np.hstack([ylags, ulags, vlags, np.ones((len(k), 1))])
    return X, y[HISTORY:]


def stable(char: np.ndarray) -> np.ndarray:
    """Whether each row of ``char``, a polynomial in q⁻¹ (leading coefficient first, not
    0), has all its roots inside the unit circle: the Schur–Cohn step-down (reflection
    coefficients below 1 in magnitude), vectorised over the rows."""
    a = np.atleast_2d(np.asarray(char, dtype=float))
    a = a / a[:, :1]
    ok = np.all(np.isfinite(a), axis=1)
    a = np.where(ok[:, None], a, 0.0)
    for n in range(a.shape[1] - 1, 0, -1):
        k = a[:, n]
        ok &= np.abs(k) < 1.0
        k = np.where(ok, k, 0.0)
        a = (a[:, :n] - k[:, None] * a[:, n:0:-1]) / (1.0 - k * k)[:, None]
    out: np.ndarray = ok
    return out


def loop_stable(char: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """:func:`stable` of each row's A·D + B·N, ``gains`` its (Kp, Ki, Kd, Kdd): with Ki = 0
    both D and N hold the factor (1 − q⁻¹), so the polynomial has a root at exactly 1
    that the disturbance never excites (D·w is differenced); it is divided out."""
    ok = stable(char)
    for i in np.flatnonzero(gains[:, 1] == 0.0):
        # In q⁻¹, leading coefficient first; np.polydiv wants the highest power first.
        quotient, _ = np.polydiv(char[i][::-1], np.array([-1.0, 1.0]))
        ok[i] = bool(stable(quotient[::-1][None, :])[0])
    return ok


@dataclass(frozen=True)
class ArxModel:
    """The identified coefficients (see the module's docstring)."""

    theta: np.ndarray
    # Each trace's disturbance and spectra under this model, by the trace's id and what
    # (the trace kept with them, so an id is not reused): a step scores several batches
    # on the same windows.
    _memo: dict[tuple[int, object], tuple[WindowTrace, Any]] = field(
        default_factory=dict, init=False, repr=False, compare=False)

    def _cached(self, trace: WindowTrace, what: object, make: Callable[[], T]) -> T:
        """``make()``, computed once per trace and ``what`` for this model."""
        hit = self._memo.get((id(trace), what))
        if hit is None or hit[0] is not trace:
            hit = (trace, make())
            self._memo[(id(trace), what)] = hit
        value: T = hit[1]
        return value

    def residual(self, trace: WindowTrace) -> np.ndarray:
        """The equation error of ``trace`` under this model, tick by tick from HISTORY."""
        X, y = regressors(trace)
        out: np.ndarray = y - X @ self.theta
        return out

    def replay_rmse(self, gains: np.ndarray, trace: WindowTrace) -> np.ndarray:
        """The force RMSE each row of ``gains`` (Kp, Ki, Kd, Kdd) would score over
        ``trace``'s scored part, run against this model with the trace's head speed and
        residual, from the trace's first :data:`HISTORY` ticks as they were recorded."""
        return self.replay_many([(gains, trace)])[0]

    def linear_rmse(self, gains: np.ndarray, trace: WindowTrace) -> np.ndarray:
        """The RMSE each row of ``gains`` would score over ``trace``'s scored part, as
        :meth:`replay_rmse` but with the loop linear (no clamp, slew or anti-windup) and
        settled on the disturbance's level over the unscored lead: one recursive
        filter per row (1024 rows in about half the clamped replay's time, and few rows
        in far less: the replay's cost is per tick, this one's per row; the proposal's
        screen, :meth:`spectral_rmse`, is cheaper still).

        With A(q)y = B(q)u + w and the PID as u = −(N(q)/D(q))·y about F_r (derivatives
        and integral on their filters; the integral makes the offset 0), the error is
        y − F_r = D·w / (A·D + B·N), linear in the gains through N. A row whose loop is
        unstable on the model (:func:`loop_stable`) scores infinite, also where its
        filter would grow too slowly to overflow within the window."""
        g = np.atleast_2d(np.asarray(gains, dtype=float))
        d_poly, base, per_gain = self._loop_polynomials(trace.loop)
        char = base + g @ per_gain  # each row's A·D + B·N
        w = self._disturbance(trace)
        # D's filter starts with a history of the disturbance's level, constant, so D·w is
        # 0 before it and the loop's filter starts at rest there: the loop settled on that
        # level. The level is w's mean over the unscored lead, not its first sample: that
        # one sample carries the sensor's noise, and a loop with a slow integral then
        # spent the window rejecting the difference as a step (0.1 N, seed 2: a 9 mN
        # first sample scored a Ki-5 controller 0.066 N, settled on the mean 0.0086 N).
        # (A lead-in of 2 s of the constant instead left a step's transient, up to 0.7 %
        # of a candidate's RMSE: a review, 2026-12-21.)
        # A trace scored from its first rows has no lead: a twentieth of it stands in.
        level = float(np.mean(w[:max(trace.score_from - HISTORY, len(w) // 20, 1)]))
        zi = lfiltic(d_poly, [1.0], [], np.full(len(d_poly) - 1, level))
        x = lfilter(d_poly, [1.0], w, zi)
        start = trace.score_from - HISTORY
        out = np.empty(len(g))
        with np.errstate(over="ignore", invalid="ignore"):
            for i, c in enumerate(char):
                e = lfilter([1.0], c, x)[start:]
                out[i] = math.sqrt(float(np.mean(e * e)))
        # A loop with a pole just outside the unit circle grows too slowly to show in
        # 10 s (a pole at 1.0004 scored 13 x the best, not infinite): unstable is infinite.
        out[~np.isfinite(out) | ~loop_stable(char, g)] = math.inf
        return out

    def _disturbance(self, trace: WindowTrace) -> np.ndarray:
        """w of :meth:`linear_rmse`: the part of each tick's force from HISTORY on that no
        controller changes (the motion's, the constant and the residual)."""
        def make() -> np.ndarray:
            theta = self.theta
            c = theta[FORCE_LAGS + FEED_LAGS:-1].reshape(SPEED_LAGS, 2)
            phi = _speed_basis(trace.head_speed_mm_s)
            n = len(phi)
            w = np.full(n - HISTORY, theta[-1])
            for j in range(SPEED_LAGS):
                w += phi[HISTORY - j:n - j] @ c[j]
            out: np.ndarray = w + self.residual(trace)
            return out

        return self._cached(trace, "disturbance", make)

    def _spectrum(self, trace: WindowTrace, bands: int) -> tuple[np.ndarray, np.ndarray,
                                                                 float]:
        """The scored part of D·w (:meth:`linear_rmse`) as power in ``bands`` bands of
        frequency (log-spaced, one DFT bin each at the low end), each band's power-weighted
        frequency (rad/tick) and w's slope (N per tick), which :meth:`spectral_rmse` takes
        out before the transform."""
        return self._cached(trace, ("spectrum", bands),
                            lambda: self._make_spectrum(trace, bands))

    def _make_spectrum(self, trace: WindowTrace, bands: int) -> tuple[np.ndarray, np.ndarray,
                                                                      float]:
        d_poly, _, _ = self._loop_polynomials(trace.loop)
        w = self._disturbance(trace)[trace.score_from - HISTORY:]
        n = len(w)
        t = np.arange(n, dtype=float)
        slope, intercept = np.polyfit(t, w, 1)
        spectrum = np.fft.rfft(w - (slope * t + intercept))
        omega = 2.0 * math.pi * np.arange(len(spectrum)) / n
        power = np.abs(np.polyval(d_poly[::-1], np.exp(-1j * omega)) * spectrum) ** 2
        power[1:] *= 2.0  # rfft's one side of two (the Nyquist bin, if any, is one)
        if n % 2 == 0:
            power[-1] /= 2.0
        power /= float(n) * n  # Parseval: mean square = the sum
        power[0] = 0.0  # the integral holds the mean error at 0
        edges = np.unique(np.geomspace(1, len(power), bands).round().astype(int))
        band = np.add.reduceat(power, np.concatenate([[0], edges[:-1]]))
        centre = np.add.reduceat(power * omega, np.concatenate([[0], edges[:-1]]))
        centre = centre / np.where(band > 0, band, 1.0)
        return band, centre, float(slope)

    def spectral_rmse(self, gains: np.ndarray, trace: WindowTrace,
                      bands: int = 512) -> np.ndarray:
        """:meth:`linear_rmse` approximated in the frequency domain, for a screen: the
        error's power is each band's power of D·w times |1/(A·D + B·N)|² at the band's
        frequency, plus the constant error w's slope leaves against the integral. One
        matrix product for every row (1024 rows in a few ms, against about 200 ms), within
        a few per cent of the time-domain RMSE for loops with an integral that settles
        within the window (the window's ends are taken as periodic; a slower integral,
        Ki below about 1, it overestimates, several-fold at 0.05); a loop unstable on the
        model is infinite, and rows with Ki = 0 are filtered (:meth:`linear_rmse`)."""
        g = np.atleast_2d(np.asarray(gains, dtype=float))
        _, base, per_gain = self._loop_polynomials(trace.loop)
        char = base + g @ per_gain
        band, centre, slope = self._spectrum(trace, bands)
        response = char @ np.exp(-1j * np.outer(np.arange(char.shape[1]), centre))
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            ms = (band / np.abs(response) ** 2).sum(axis=1)
            # D's (1 − q⁻¹) turns the slope into a constant, which the rest of D over
            # A·D + B·N passes at DC, a_fast·a_slow / C(1): the integral's lag behind drift.
            offset = slope * trace.loop.a_fast * trace.loop.a_slow / char.sum(axis=1)
            out: np.ndarray = np.sqrt(ms + offset * offset)
        out[~np.isfinite(out) | ~loop_stable(char, g)] = math.inf
        # Without an integral the mean error is not 0 and a drift is not followed: those
        # rows (Ki = 0, possible only with the integral rule off) are filtered instead.
        no_integral = np.flatnonzero(g[:, 1] == 0.0)
        if len(no_integral):
            out[no_integral] = self.linear_rmse(g[no_integral], trace)
        return out

    def _loop_polynomials(self, loop: LoopConstants) -> tuple[np.ndarray, np.ndarray,
                                                              np.ndarray]:
        """D (the PID's denominator), A·D and B·N's four per-gain parts, as coefficient
        arrays in q⁻¹ of one length (see :meth:`linear_rmse`)."""
        theta = self.theta
        a_poly = np.concatenate([[1.0], -theta[:FORCE_LAGS]])
        b_poly = np.concatenate([[0.0], theta[FORCE_LAGS:FORCE_LAGS + FEED_LAGS]])
        one = np.array([1.0, -1.0])
        fast = np.array([1.0, -(1.0 - loop.a_fast)])
        slow = np.array([1.0, -(1.0 - loop.a_slow)])
        d_poly = np.convolve(np.convolve(one, fast), slow)
        twice = np.convolve(one, one)
        parts = [d_poly, loop.period_s * np.convolve(fast, slow),
                 loop.derivative_scale / loop.period_s * loop.a_fast
                 * np.convolve(twice, slow),
                 loop.slow_scale / loop.period_s * loop.a_slow
                 * np.convolve(twice, fast)]
        size = len(b_poly) + len(d_poly) - 1

        def pad(c: np.ndarray) -> np.ndarray:
            out: np.ndarray = np.pad(c, (0, size - len(c)))
            return out

        base = pad(np.convolve(a_poly, d_poly))
        per_gain = np.stack([pad(np.convolve(b_poly, c)) for c in parts])  # (4, size)
        return d_poly, base, per_gain

    def replay_many(self, jobs: Sequence[tuple[np.ndarray, WindowTrace]]) -> list[np.ndarray]:
        """:meth:`replay_rmse` of several (gains, trace) pairs in one pass over the ticks
        (the per-tick cost is numpy's call overhead, so one pass of all rows costs about
        what one of them does). The traces must share the PID and F_r (one print's); a
        longer one is replayed over the shortest one's ticks."""
        if not jobs:
            return []
        loop, reference_n = jobs[0][1].loop, jobs[0][1].reference_n
        if any(t.loop != loop or t.reference_n != reference_n for _, t in jobs):
            raise ValueError("replay_many: the traces differ in their PID or F_r")
        rows = [np.atleast_2d(np.asarray(g, dtype=float)) for g, _ in jobs]
        g = np.vstack(rows)
        m = len(g)
        n = min(len(t.force_n) for _, t in jobs)
        if any(t.score_from >= n for _, t in jobs):
            # Nothing of it would be scored: it came out as an RMSE of 0 (a review).
            raise ValueError(f"replay_many: a trace is scored from a tick at or past the"
                             f" shortest trace's end ({n} ticks)")
        theta = self.theta
        a_rev = theta[:FORCE_LAGS][::-1].copy()
        b_rev = theta[FORCE_LAGS:FORCE_LAGS + FEED_LAGS][::-1].copy()
        # Each row's trace: its exogenous force, its first ticks, where it is scored.
        traces = list(dict.fromkeys(id(t) for _, t in jobs))
        by_id = {id(t): t for _, t in jobs}
        exo = np.empty((n, len(traces)))  # (n, T); the first HISTORY ticks are recorded
        for j, i in enumerate(traces):
            exo[HISTORY:, j] = self._disturbance(by_id[i])[:n - HISTORY]
        column = np.concatenate([np.full(len(r), traces.index(id(t)))
                                 for r, (_, t) in zip(rows, jobs, strict=True)])
        score_from = np.concatenate([np.full(len(r), t.score_from)
                                     for r, (_, t) in zip(rows, jobs, strict=True)])
        # A rolling buffer of the last HISTORY ticks (+ a block, shifted down when full):
        # the whole window for a thousand rows was 100 MB each for force and feed.
        block = 1024
        y = np.empty((HISTORY + block, m))
        u = np.empty((HISTORY + block, m))
        for j, i in enumerate(traces):
            cols = column == j
            t = by_id[i]
            y[:HISTORY, cols] = t.force_n[:HISTORY, None]
            u[:HISTORY, cols] = t.feed_mm3_s[:HISTORY, None]
        kp, ki_dt = g[:, 0], g[:, 1] * loop.period_s
        kd_s = loop.derivative_scale * g[:, 2] / loop.period_s
        kdd_s = loop.slow_scale * g[:, 3] / loop.period_s
        integral = u[HISTORY - 1].copy()
        u_prev = integral.copy()
        fast = y[HISTORY - 1].copy()
        slow = fast.copy()
        sum_e2 = np.zeros(m)
        cap = REPLAY_FORCE_CAP * reference_n
        u_min, u_max, du_max = loop.u_min_mm3_s, loop.u_max_mm3_s, loop.du_max_mm3_s
        first_scored = int(score_from.min())
        uniform = bool(np.all(score_from == first_scored))
        pos = HISTORY
        for k in range(HISTORY, n):
            if pos == HISTORY + block:
                y[:HISTORY] = y[block:]
                u[:HISTORY] = u[block:]
                pos = HISTORY
            f = exo[k, column] + a_rev @ y[pos - FORCE_LAGS:pos] + b_rev @ u[pos - FEED_LAGS:pos]
            np.clip(f, 0.0, cap, out=f)
            y[pos] = f
            d_fast = loop.a_fast * (f - fast)
            d_slow = loop.a_slow * (f - slow)
            fast += d_fast
            slow += d_slow
            e = reference_n - f
            pd = kp * e - (kd_s * d_fast + kdd_s * d_slow)
            candidate = integral + ki_dt * e
            raw = pd + candidate
            # fcpd.loop.pid's conditional integration, clamp and slew, row by row.
            integral = np.where((raw > u_max) & (e > 0), np.maximum(integral, u_max - pd),
                                np.where((raw < u_min) & (e < 0),
                                         np.minimum(integral, u_min - pd), candidate))
            cmd = np.clip(pd + integral, u_min, u_max)
            np.clip(cmd, u_prev - du_max, u_prev + du_max, out=cmd)
            u_prev = cmd
            u[pos] = cmd
            pos += 1
            if k >= first_scored:
                sum_e2 += e * e if uniform else np.where(k >= score_from, e * e, 0.0)
        rmse = np.sqrt(sum_e2 / (n - score_from))
        out, start = [], 0
        for r in rows:
            out.append(rmse[start:start + len(r)])
            start += len(r)
        return out


def in_band(trace: WindowTrace, X: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Which of ``trace``'s regressor rows (:func:`regressors`) lie in the force band:
    the force and each of its lags within IDENTIFY_FORCE_BAND × F_r of F_r."""
    r = trace.reference_n
    lim = IDENTIFY_FORCE_BAND * r
    ok: np.ndarray = (np.abs(y - r) < lim) & np.all(np.abs(X[:, :FORCE_LAGS] - r) < lim,
                                                    axis=1)
    return ok


def normal_equations(trace: WindowTrace) -> tuple[np.ndarray, np.ndarray]:
    """``trace``'s share of the least-squares problem, XᵀX and Xᵀy: the model of many
    windows is identified from these sums without holding every window's rows (60 windows
    at 1 kHz are 540 000 rows of 37 numbers). Only the rows :func:`in_band` count; the
    constant regressor makes the last diagonal entry their number (:func:`band_rows`)."""
    X, y = regressors(trace)
    ok = in_band(trace, X, y)
    X, y = X[ok], y[ok]
    return X.T @ X, X.T @ y


def band_rows(equations: Sequence[tuple[np.ndarray, np.ndarray]]) -> float:
    """How many regressor rows the summed ``equations`` hold (the constant column's
    square, summed over the rows: 1 each)."""
    return float(sum(e[0][-1, -1] for e in equations))


def identify(equations: Sequence[tuple[np.ndarray, np.ndarray]],
             weights: Sequence[float] | np.ndarray | None = None) -> ArxModel:
    """The model from the summed normal equations of some windows (columns scaled to
    unit diagonal first: the force lags are nearly collinear at 1 kHz), each window's
    weighted by ``weights`` (by default 1)."""
    if not equations:
        raise ValueError("identify: no traces")
    w = np.ones(len(equations)) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (len(equations),) or not np.all(np.isfinite(w) & (w > 0)):
        raise ValueError(f"identify: one weight > 0 per window's equations, got {w!r}")
    G = sum(wi * e[0] for wi, e in zip(w, equations, strict=True))
    h = sum(wi * e[1] for wi, e in zip(w, equations, strict=True))
    d = np.sqrt(np.diag(G))
    d[d == 0] = 1.0
    theta_scaled, *_ = np.linalg.lstsq(G / np.outer(d, d), h / d, rcond=1e-13)
    return ArxModel(theta_scaled / d)


def window_weights(keys: Sequence[int], tried_unit: np.ndarray, length: float,
                   among: Sequence[int] | None = None) -> np.ndarray:
    """Each window's weight in the identification, for the windows ``keys`` (observation
    indices; -1, the windows already summed away, weighs 1): one over the number of
    windows ``among`` (by default ``keys``; every window whose equations the model holds,
    summed away or not) whose controller (``tried_unit``'s row, in the unit cube) is near
    its own, counted with a Gaussian kernel of width ``length``, so that a cluster of
    windows at one controller weighs about as one window. ``length`` 0: every window
    weighs 1.

    Why: a window identifies the plant through how its controller differs from the
    others' (within one window, u is a fixed filter of y). Late in a print most windows
    ran controllers near the incumbent; weighed equally, they pulled the model towards
    what fits those controllers' data, and the incumbent drifted with it (the outside
    tester's extruder at 0.3 N, seed 1: 3 % above f* at window 21, 6-7 % from window 41,
    its Kd falling from 22 to 6 where f*'s is 30; re-judged at window 60 with these
    weights, 2.9 %: docs/tuner.md)."""
    w = np.ones(len(keys))
    own = [j for j, k in enumerate(keys) if k >= 0]
    if length <= 0.0 or not own:
        return w
    idx = [keys[j] for j in own]
    others = sorted({*idx, *(among or ())} - {-1})
    d2 = np.sum((tried_unit[idx][:, None, :] - tried_unit[others][None, :, :]) ** 2, axis=-1)
    # d2 / length / length: a length below 1e-162 squared is 0 (the config refuses such).
    w[own] = 1.0 / np.sum(np.exp(-0.5 * (d2 / length) / length), axis=1)
    return w


@dataclass(frozen=True)
class TraceSuggestion:
    """What one trace-model step produced (plain values: it crosses a process boundary)."""

    x: np.ndarray  # the proposal, in the unit cube
    incumbent_index: int  # which told observation the model judges best
    incumbent_log_cost: float  # its predicted ln RMSE over the judging windows (trace_judge)
    equations: dict[int, tuple[np.ndarray, np.ndarray]]  # computed here, for the cache
    pid: int


# How many windows judge the tried controllers: spread over the print so far, the latest
# included. Judged on the latest windows alone, the incumbent followed the moment's sensor
# drift: at 0.2 N (seed 2) it moved from 1.00 to 1.27 x f* while every latest window
# scored it best (docs/tuner.md). The proposal's search replays on SEARCH_WINDOWS of them.
JUDGE_WINDOWS = 4
SEARCH_WINDOWS = 2
# The proposal's candidates: this share around the incumbent (a Gaussian cloud of this
# std, in the unit cube), the rest uniform in the box.
LOCAL_SHARE, LOCAL_STD = 0.2, 0.05
ReplayMode = Literal["linear", "clamped"]
# The proposal's two stages: every candidate is ranked by the loop's error spectrum
# (ArxModel.spectral_rmse, in this many bands), and only the best SCREEN_KEEP are
# replayed, so the step costs what 64 replays do, not 1024. Over two development prints
# (0.1 and 0.3 N, seed 2, 57 steps each) the best of all 1024 replayed was among the
# screen's first 64 in 113 of 114 steps (docs/tuner.md).
SCREEN_BANDS, SCREEN_KEEP = 512, 64
# The judge screens the same way once more controllers were tried than this: each that
# the integral rule lets it pick is ranked by the screen over the judging windows (as the
# judge judges: its own left out, each window against its median), and only the best
# JUDGE_KEEP it finds stable (with the last incumbent and any with Ki below 1, which the
# screen overestimates) are replayed; the rest keep their screened scores, which only set
# each window's median level and are never picked. Late in a print the judge's replays
# were most of a step (one filter per tried controller and window: 480 of them at 120
# controllers).
JUDGE_KEEP = 32


# Only windows in which the loop stayed linear judge or search: the feed command at a
# limit (0 or the drive's maximum) or moving at the slew limit on at most this share of
# the scored ticks (1-4 % in the windows of calm controllers, the ripple's troughs). The
# linear replay is wrong where the clamp holds the loop: the paper's hand tuning at 0.2 N
# holds the feed at 0 for 47 % of its window; late in a 0.1 N print (seed 25) the
# sensor's drift left the loop at a feed near 0, clamped 34-89 % of each window, and the
# judge picked 1.36 x f* from those windows.
CLAMPED_SHARE_MAX = 0.1
# And of those, only windows whose own RMSE is within this factor of the best one's: a
# wild controller's window is one the linear model explains worst, and with it among the
# judging windows its 15 % spreads between controllers outweighed the 1-5 % of the others
# (0.2 N, seed 1: an incumbent at 1.13 x f* over one at 1.03; docs/tuner.md). The clamp
# test alone, without this one, let the windows of sluggish controllers judge, and the
# 0.1 N prints settled later (a median window 13.5 against 4, seeds 11-30).
JUDGE_COST_RATIO = 1.5


def window_rmse(trace: WindowTrace) -> float:
    """The RMSE the window scored (from its settle time on)."""
    e = trace.reference_n - trace.force_n[trace.score_from:]
    return math.sqrt(float(np.mean(e * e)))


def clamped_share(trace: WindowTrace) -> float:
    """The share of the window's scored ticks at which the feed command sat at its
    minimum (0 for fcpd's drive) or maximum, or moved by the slew limit: where the loop
    was not linear."""
    u = trace.feed_mm3_s[trace.score_from - 1:]
    loop = trace.loop
    tol = 1e-9 * max(loop.u_max_mm3_s, 1.0)
    held = (u[1:] <= loop.u_min_mm3_s + tol) | (u[1:] >= loop.u_max_mm3_s - tol) \
        | (np.abs(np.diff(u)) >= loop.du_max_mm3_s - tol)
    return float(np.mean(held))


def representative(rmse: Mapping[int, float], shares: Mapping[int, float]) -> list[int]:
    """The windows fit to judge by (by index, with their own RMSE and
    :func:`clamped_share`): of those at most CLAMPED_SHARE_MAX clamped (all, when none
    is), the ones within JUDGE_COST_RATIO of the best one's RMSE."""
    linear = [k for k in sorted(rmse) if shares[k] <= CLAMPED_SHARE_MAX] or sorted(rmse)
    best = min(rmse[k] for k in linear)
    return [k for k in linear if rmse[k] <= JUDGE_COST_RATIO * best]


def chosen_windows(rmse: Mapping[int, float], shares: Mapping[int, float],
                   ) -> tuple[list[int], list[int]]:
    """The windows that judge (JUDGE_WINDOWS) and those the search replays on
    (SEARCH_WINDOWS), of the traced windows whose RMSE ``rmse`` and clamped share
    ``shares`` give."""
    fit = representative(rmse, shares)
    return spread(fit, JUDGE_WINDOWS), spread(fit, SEARCH_WINDOWS)


def window_stats(traces: Mapping[int, WindowTrace]) -> tuple[dict[int, float],
                                                             dict[int, float]]:
    """Each trace's own RMSE and clamped share, the arguments of :func:`chosen_windows`."""
    return ({k: window_rmse(t) for k, t in traces.items()},
            {k: clamped_share(t) for k, t in traces.items()})


def spread(keys: Sequence[int], n: int) -> list[int]:
    """``n`` of the sorted ``keys`` spread evenly over them, the last always in."""
    keys = sorted(keys)
    if len(keys) <= n:
        return keys
    picks = np.linspace(0, len(keys) - 1, n).round().astype(int)
    return [keys[i] for i in dict.fromkeys(picks.tolist())]


def log_costs(model: ArxModel, gains: np.ndarray, traces: Sequence[WindowTrace],
              mode: ReplayMode) -> np.ndarray:
    """Each row's ln RMSE on each of ``traces`` (one row of the result per trace): by the
    linear loop or the clamped replay."""
    if mode == "clamped":
        runs = model.replay_many([(gains, t) for t in traces])
    else:
        runs = [model.linear_rmse(gains, t) for t in traces]
    with np.errstate(divide="ignore"):
        out: np.ndarray = np.log(np.array(runs))
    return out


def screen_log_costs(model: ArxModel, gains: np.ndarray,
                     traces: Sequence[WindowTrace]) -> np.ndarray:
    """Each row's ln RMSE on each of ``traces`` by the spectral screen
    (:meth:`ArxModel.spectral_rmse`; one row of the result per trace): what the proposal
    and the judge rank by before they replay."""
    with np.errstate(divide="ignore"):
        out: np.ndarray = np.log([model.spectral_rmse(gains, t, SCREEN_BANDS)
                                  for t in traces])
    return out


def trace_suggest(traces: dict[int, WindowTrace],
                  equations: dict[int, tuple[np.ndarray, np.ndarray]],
                  tried_unit: np.ndarray, judged: Sequence[int], space: SearchSpace,
                  rule: IntegralRule, n_candidates: int, seed: int,
                  centre: int | None = None, mode: ReplayMode = "linear",
                  windows: tuple[Sequence[int], Sequence[int]] | None = None,
                  density_length: float = 0.0, among: Sequence[int] | None = None,
                  ) -> TraceSuggestion:
    """One step of the trace model: identify it on every window's trace (``traces`` and
    the cached ``equations`` of some, by observation index), judge the tried controllers
    ``judged`` (indices into ``tried_unit``, unit-cube rows) on :data:`JUDGE_WINDOWS`
    windows spread over the print, and propose the candidate that scores best on
    :data:`SEARCH_WINDOWS` of them: uniform in the box, and a share around ``centre``
    (the last incumbent; by default the judge's). The proposal and the candidates obey
    the integral ``rule``. ``windows``: the judging and the search windows' indices
    (:func:`chosen_windows`; by default chosen from ``traces``, which must then hold
    every traced window; given, ``traces`` need hold only those and the windows whose
    equations are not in ``equations``). ``density_length`` and ``among``: the windows'
    weights in the identification (:func:`window_weights`)."""
    if windows is None:
        windows = chosen_windows(*window_stats(traces))
    j = trace_judge(traces, equations, tried_unit, judged, space, rule, mode, windows[0],
                    density_length, among, () if centre is None else (centre,))
    if not math.isfinite(j.incumbent_log_cost):
        # No model to judge by, so none to propose by: the caller lets the GP step.
        return TraceSuggestion(tried_unit[j.incumbent_index], j.incumbent_index,
                               j.incumbent_log_cost, j.equations, os.getpid())
    if centre is None or centre not in judged:
        centre = j.incumbent_index
    rng = np.random.default_rng(seed)
    n_local = int(LOCAL_SHARE * n_candidates)
    cand = rule.lift(np.vstack([
        rng.random((n_candidates - n_local, space.dim)),
        np.clip(tried_unit[centre] + LOCAL_STD * rng.standard_normal((n_local, space.dim)),
                0.0, 1.0)]))
    search = [traces[i] for i in windows[1]]
    gains = space.gains_of(cand)
    # The screen ranks every candidate; the replay scores the best of them (module note).
    screen = screen_log_costs(j.model, gains, search).mean(axis=0)
    keep = np.argsort(screen, kind="stable")[:SCREEN_KEEP]
    scores = log_costs(j.model, gains[keep], search, mode).mean(axis=0)
    best = int(keep[np.argmin(np.where(np.isfinite(scores), scores, np.inf))])
    return TraceSuggestion(cand[best], j.incumbent_index, j.incumbent_log_cost, j.equations,
                           os.getpid())


def _against_windows(logs: np.ndarray, own: np.ndarray) -> np.ndarray:
    """``logs`` (windows × rows, ln RMSE) as the judge compares them: each row without the
    window it ran itself (``own``), and each window's scores against its median row's,
    the windows' mean level added back (the prediction stays an RMSE); not centred when
    a window has fewer than two finite scores. One window: ``logs`` as they are."""
    if logs.shape[0] <= 1:
        return logs
    # A controller is not judged on its own window: replayed there it scores what it
    # scored (the residual carries the model's misfit), on the others what the model
    # predicts, and that edge made each newest controller the incumbent (at 0.2 N, seed
    # 1, the last one, 1.13 x f*, over one at 1.04: docs/tuner.md).
    logs = np.where(own, np.nan, logs)
    # The windows differ in difficulty (the drift, the layer's phase), and a controller
    # judged without its own window then gained by the difficulty of the window it
    # skipped: each latest incumbent at 0.1 N (seed 2) was one whose own window was the
    # hardest of the four, 1.11 x f* chosen over 1.02 x. So each window's scores count
    # against its median controller's.
    finite = np.where(np.isfinite(logs), logs, np.nan)
    # (A window with one finite score has that score as its median: centred, every
    # controller would score alike there, and two controllers judged on each other's
    # windows would tie, the first told winning. A review, 2026-12-21.)
    if np.all(np.sum(np.isfinite(finite), axis=1) >= 2):
        level = np.nanmedian(finite, axis=1)
        logs = logs - level[:, None] + np.mean(level)
    return logs


def _judged_log_costs(model: ArxModel, gains: np.ndarray, windows: Sequence[WindowTrace],
                      mode: ReplayMode, keep: Sequence[int],
                      eligible: np.ndarray | None = None,
                      own: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`log_costs` of the judged controllers (``gains``' rows) on ``windows``, and
    which rows were replayed: all of them, or with the linear loop and more than
    :data:`JUDGE_KEEP` rows, the screen's best among the ``eligible`` rows (those the
    judge may pick; by default all) that it finds stable, the rows ``keep`` and those
    with Ki < 1; the other rows carry their screened ln RMSE. ``own`` (windows × rows):
    where a row ran the window itself, left out of its rank, and each window's screen
    taken against its median row, as the judge judges."""
    every = np.ones(len(gains), dtype=bool)
    if mode != "linear" or len(gains) <= JUDGE_KEEP:
        return log_costs(model, gains, windows, mode), every
    screen = screen_log_costs(model, gains, windows)
    # Ranked as the judge judges (left out, a hard own window would lift a row).
    ranked = screen if own is None else _against_windows(screen, own)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        rank = np.where(np.all(np.isfinite(screen), axis=0), np.nanmean(ranked, axis=0),
                        np.inf)
    rank = np.where(np.isfinite(rank), rank, np.inf)
    if eligible is not None:
        rank[~eligible] = np.inf  # never picked: the replays go to those that may be
    replayed = np.zeros(len(gains), dtype=bool)
    best = np.argsort(rank, kind="stable")[:JUDGE_KEEP]
    # Only those the screen finds stable: with fewer, the stable sort filled the places
    # with rows in index order, replays of rows the judge could not pick (a review).
    replayed[best[np.isfinite(rank[best])]] = True
    replayed[list(keep)] = True
    replayed |= gains[:, 1] < 1.0
    logs = screen.copy()
    logs[:, replayed] = log_costs(model, gains[replayed], windows, mode)
    return logs, replayed


@dataclass(frozen=True)
class TraceJudgement:
    """The trace model's incumbent (see :func:`trace_judge`)."""

    model: ArxModel
    incumbent_index: int
    incumbent_log_cost: float
    equations: dict[int, tuple[np.ndarray, np.ndarray]]  # computed here, for the cache


def trace_judge(traces: dict[int, WindowTrace],
                equations: dict[int, tuple[np.ndarray, np.ndarray]],
                tried_unit: np.ndarray, judged: Sequence[int], space: SearchSpace,
                rule: IntegralRule, mode: ReplayMode = "linear",
                judging: Sequence[int] | None = None,
                density_length: float = 0.0,
                among: Sequence[int] | None = None,
                keep: Sequence[int] = ()) -> TraceJudgement:
    """Identify the model and judge the tried controllers ``judged`` by their predicted
    ln RMSE over :data:`JUDGE_WINDOWS` windows spread over the print: each controller
    without its own window, each window's scores against its median controller's and
    the windows' mean level added back (the mean ln RMSE itself when a window has fewer
    than two finite scores to centre on); the best that obeys ``rule`` (any, when none
    does). Its ``incumbent_log_cost`` is infinite when no controller scores finite, and
    its ``incumbent_index`` then means nothing (every caller falls back to the GP).
    The model is identified with each window weighted by :func:`window_weights`
    (``density_length``, ``among``). With more than :data:`JUDGE_KEEP` controllers the
    linear judge replays only the screen's best of those ``rule`` allows (ranked, as
    judged, without their own windows), ``keep`` (observation indices, the last
    incumbent) and any with Ki < 1; the rest only set the windows' levels and are never
    picked (:func:`_judged_log_costs`)."""
    if not judged:
        raise ValueError("trace_judge: no tried controller to judge")
    new = {i: normal_equations(t) for i, t in traces.items() if i not in equations}
    every = {**equations, **new}
    if band_rows(list(every.values())) < BAND_ROWS_MIN:
        # Every window so far swung wide of F_r: nothing to identify a linear model on.
        return TraceJudgement(ArxModel(np.zeros(len(next(iter(every.values()))[1]))),
                              judged[0], math.inf, new)
    model = identify(list(every.values()),
                     window_weights(list(every), tried_unit, density_length, among))
    keys = list(judging) if judging is not None else chosen_windows(
        *window_stats(traces))[0]
    judged = list(judged)
    ok = rule.ok(tried_unit[judged])
    own = np.array(keys)[:, None] == np.array(judged)[None, :]
    logs, replayed = _judged_log_costs(model, space.gains_of(tried_unit[judged]),
                                       [traces[i] for i in keys], mode,
                                       [judged.index(k) for k in keep if k in judged],
                                       ok if ok.any() else None, own)
    logs = _against_windows(logs, own)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        judge = np.nanmean(logs, axis=0)
    judge = np.where(np.isfinite(judge), judge, np.inf)  # never an unstable or empty one
    judge[~replayed] = np.inf  # screened out: a level, never a pick
    pick = int(np.argmin(np.where(ok, judge, np.inf))) if ok.any() else int(np.argmin(judge))
    return TraceJudgement(model, judged[pick], float(judge[pick]), new)
