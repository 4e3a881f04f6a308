"""Windows: one controller's deployment, scored by the force RMSE over its span.

A window starts when its gains are swapped in and lasts ``duration_s``. The first
``settle_s`` still carry the previous controller's state and are not scored. The record of a
finished window is the value the tuner learns from and the store keeps.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

from fcpd.loop.gains import Gains

# ok: complete; partial: cut short by a stop (kept, not scored); aborted: ended early by the
# safety guard (kept, scored with a capped cost by the tuner).
WindowStatus = Literal["ok", "partial", "aborted"]


@dataclass(frozen=True, slots=True)
class WindowRecord:
    """Everything measured while one gain set was deployed."""

    index: int
    gains: Gains
    reference_n: float
    status: WindowStatus
    t_start_s: float
    t_end_s: float
    settle_s: float
    samples_n: int  # scored samples
    missed_cycles_n: int
    rmse_n: float
    mean_error_n: float
    max_abs_error_n: float
    force_min_n: float
    force_max_n: float
    force_mean_n: float
    feed_mean_mm3_s: float
    head_speed_mean_mm_s: float
    printing_share: float
    layer_first: int
    layer_last: int
    # A relay autotune's experiment (``initial = "relay"``), not a PID: ``gains`` are all 0,
    # extra["relay"] holds what it measured, and the tuner is never told it.
    relay: bool = False
    extra: dict[str, Any] = field(default_factory=dict)
    # The window tick by tick, when the loop kept it for the tuner's trace model: force,
    # feed command and head speed, and the first scored tick. Not part of the record's
    # data (as_dict): the run folder's trace file is fcpd.trace's.
    trace: WindowSeries | None = field(default=None, compare=False, repr=False)

    @property
    def scored(self) -> bool:
        """A complete PID window with samples to score: the tuner learns from these only."""
        return self.status == "ok" and self.samples_n > 0 and not self.relay

    @property
    def told_to_tuner(self) -> bool:
        """Scored, or aborted by the guard (told with a capped cost): the windows the
        tuner's observation indices count. Never a relay window."""
        return not self.relay and (self.scored or self.status == "aborted")

    @property
    def cost(self) -> float:
        """The tuner's cost for this window: the force RMSE in N."""
        return self.rmse_n

    def as_dict(self) -> dict[str, Any]:
        """Plain data for JSON: NaN (a statistic of no samples) becomes None."""
        d = {k: (None if isinstance(v, float) and math.isnan(v) else v)
             for k, v in asdict(replace(self, trace=None)).items() if k != "trace"}
        d["gains"] = self.gains.as_dict()
        return d


@dataclass(frozen=True, slots=True)
class WindowSeries:
    """A window's samples in order, from its first tick: the measured force, the feed
    command sent after it and the head speed; ``score_from`` is the first scored one."""

    force_n: array[float]
    feed_mm3_s: array[float]
    head_speed_mm_s: array[float]
    score_from: int


class WindowAccumulator:
    """Running statistics of one window, updated once per control tick in O(1)."""

    def __init__(
        self, index: int, gains: Gains, reference_n: float, t_start_s: float,
        duration_s: float, settle_s: float, period_s: float, keep_series: bool = False,
    ) -> None:
        """``keep_series``: keep every tick's force, feed and head speed for the record's
        ``trace`` (the tuner's trace model); a window with a missed sample keeps none, as
        the series must be evenly spaced."""
        self.index = index
        self.gains = gains
        self.reference_n = reference_n
        self.t_start_s = t_start_s
        self.period_s = period_s
        # The window is the half-open span [t_start, t_start + duration): its samples are
        # t_start, t_start + period, ... Boundaries sit half a period early so that float
        # round-off in sample times never moves a sample across one.
        half = 0.5 * period_s
        self.t_last_s = t_start_s + duration_s - period_s - half
        self.t_score_s = t_start_s + settle_s - half
        self.settle_s = settle_s
        self._t_last_seen_s = t_start_s
        self.missed_cycles_n = 0
        self._n = 0
        self._sum_e = 0.0
        self._sum_e2 = 0.0
        self._max_abs_e = 0.0
        self._f_min = math.inf
        self._f_max = -math.inf
        self._sum_f = 0.0
        self._sum_u = 0.0
        self._sum_v = 0.0
        self._n_printing = 0
        self._layer_first = -1
        self._layer_last = -1
        self._series: tuple[array[float], array[float], array[float]] | None = (
            (array("d"), array("d"), array("d")) if keep_series else None)
        self._score_from = -1

    def add(
        self, t_s: float, force_n: float, feed_mm3_s: float, head_speed_mm_s: float,
        printing: bool, layer: int,
    ) -> None:
        self._t_last_seen_s = t_s
        series = self._series
        if series is not None:
            series[0].append(force_n)
            series[1].append(feed_mm3_s)
            series[2].append(head_speed_mm_s)
        if t_s < self.t_score_s:
            return
        if self._score_from < 0 and series is not None:
            self._score_from = len(series[0]) - 1
        e = self.reference_n - force_n
        self._n += 1
        self._sum_e += e
        self._sum_e2 += e * e
        ae = -e if e < 0 else e
        self._max_abs_e = max(self._max_abs_e, ae)
        self._f_min = min(self._f_min, force_n)
        self._f_max = max(self._f_max, force_n)
        self._sum_f += force_n
        self._sum_u += feed_mm3_s
        self._sum_v += head_speed_mm_s
        if printing:
            self._n_printing += 1
        if self._layer_first < 0:
            self._layer_first = layer
        self._layer_last = layer

    def done(self, t_s: float) -> bool:
        """True once the sample at ``t_s`` was the window's last."""
        return t_s >= self.t_last_s

    def finish(self, status: WindowStatus = "ok") -> WindowRecord:
        """The record of the window, ending one period after its last sample."""
        n = self._n or math.nan  # statistics of an empty window are NaN, not 0
        return WindowRecord(
            index=self.index,
            gains=self.gains,
            reference_n=self.reference_n,
            status=status,
            t_start_s=self.t_start_s,
            t_end_s=self._t_last_seen_s + self.period_s,
            settle_s=self.settle_s,
            samples_n=self._n,
            missed_cycles_n=self.missed_cycles_n,
            rmse_n=math.sqrt(self._sum_e2 / n),
            mean_error_n=self._sum_e / n,
            max_abs_error_n=self._max_abs_e,
            force_min_n=self._f_min if self._n else math.nan,
            force_max_n=self._f_max if self._n else math.nan,
            force_mean_n=self._sum_f / n,
            feed_mean_mm3_s=self._sum_u / n,
            head_speed_mean_mm_s=self._sum_v / n,
            printing_share=self._n_printing / n,
            layer_first=self._layer_first,
            layer_last=self._layer_last,
            trace=self._series_kept(),
        )

    @property
    def keeps_series(self) -> bool:
        """Whether this window keeps its series (``keep_series``)."""
        return self._series is not None

    def _series_kept(self) -> WindowSeries | None:
        series = self._series
        if series is None or self.missed_cycles_n or self._score_from < 0:
            return None
        return WindowSeries(*series, self._score_from)
