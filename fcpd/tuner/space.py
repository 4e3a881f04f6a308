"""The search space: a box of gains, mapped to the unit cube for the GP.

Kp and Ki map linearly. Kd and Kdd may map on a logarithmic scale above a knee
(``derivative_log_knee``, a fraction of their range): a derivative gain's effect grows
with its size relative to the others, so its useful values span a decade or more, and on
a linear scale the small ones, where the cost changes fastest, get a sliver of the cube.
With knee k and x the linear position in [0, 1], the unit coordinate is
ln(1 + x / k) / ln(1 + 1 / k): about x / (k ln(1 + 1/k)) well below the knee, logarithmic
well above it. k = 0 is the linear map (docs/tuner.md, "Derivative scale").
"""

from __future__ import annotations

import math

import numpy as np

from fcpd.config import DERIVATIVE_LOG_KNEE, BoundsConfig
from fcpd.loop.gains import Gains

GAIN_NAMES = ("kp", "ki", "kd", "kdd")
DERIVATIVE_COLUMNS = (2, 3)
# A gain this far outside its bound (a fraction of its range) still counts as inside:
# gains that went through a text file or a database and back may differ by rounding.
BOUND_TOLERANCE = 1e-9


class SearchSpace:
    """Maps gain sets to points of [0, 1]^4 and back. ``derivative_log_knee`` defaults to
    the tuner's (``TunerConfig.derivative_log_knee``), so a ``space=`` built from a box
    alone searches as the Tuner's own would (until 2026-12-21 it defaulted to the linear
    map, 0, and such a Tuner proposed differently: a review)."""

    def __init__(self, bounds: BoundsConfig,
                 derivative_log_knee: float = DERIVATIVE_LOG_KNEE) -> None:
        if not 0.0 <= derivative_log_knee <= 10.0:
            raise ValueError(f"derivative_log_knee must be in [0, 10], got"
                             f" {derivative_log_knee!r}")
        self.low = np.array([getattr(bounds, n)[0] for n in GAIN_NAMES], dtype=float)
        self.high = np.array([getattr(bounds, n)[1] for n in GAIN_NAMES], dtype=float)
        self.dim = len(GAIN_NAMES)
        self._knee = derivative_log_knee
        self._log_columns = list(DERIVATIVE_COLUMNS) if derivative_log_knee > 0 else []
        self._span = (float(np.log1p(1.0 / derivative_log_knee)) if derivative_log_knee > 0
                      else 1.0)

    # The derivative columns' log map, on one point or on rows of points (last axis).
    def _warp(self, lin: np.ndarray) -> np.ndarray:
        out = np.array(lin, dtype=float)
        c = self._log_columns
        out[..., c] = np.log1p(out[..., c] / self._knee) / self._span
        return out

    def _unwarp(self, x: np.ndarray) -> np.ndarray:
        out = np.array(x, dtype=float)
        c = self._log_columns
        out[..., c] = self._knee * np.expm1(out[..., c] * self._span)
        return out

    def scale_unit(self, x: np.ndarray, factor: np.ndarray) -> np.ndarray:
        """The rows of ``x`` (points of the unit cube, one per row) with every gain
        multiplied by its row's ``factor``, mapped back to unit coordinates *without*
        clipping: a scaled controller may lie outside the box, and a GP input may too.
        Used to carry an earlier print's controllers to another reference
        (fcpd.tuner.scaling)."""
        gains = self.low + self._unwarp(x) * (self.high - self.low)
        scaled = (gains * np.asarray(factor, dtype=float)[:, None] - self.low) / (
            self.high - self.low)
        # Below a bound above 0 a scaled gain leaves the box, where the log map is not
        # defined (ln of a negative): continue it there along its slope at the bound.
        c = self._log_columns
        below = np.minimum(scaled[..., c], 0.0)
        scaled[..., c] -= below
        out = self._warp(scaled)
        if c:
            out[..., c] += below / (self._knee * self._span)
        return out

    def outside(self, gains: Gains) -> list[str]:
        """The gains of ``gains`` that are not finite or lie outside the box, each as
        "name = value outside [low, high]"; empty when every gain is inside."""
        out = []
        for name, v, lo, hi in zip(GAIN_NAMES, gains.as_tuple(), self.low, self.high,
                                   strict=True):
            slack = BOUND_TOLERANCE * (hi - lo)
            if not lo - slack <= v <= hi + slack:  # False for NaN too
                out.append(f"{name} = {v:.12g} outside [{lo:.12g}, {hi:.12g}]")
        return out

    def to_unit(self, gains: Gains) -> np.ndarray:
        """``gains`` as a point of [0, 1]^4. A gain outside the box lands on its face
        (callers that must not misplace a point check :meth:`outside` first)."""
        lin = np.clip((np.array(gains.as_tuple()) - self.low) / (self.high - self.low),
                      0.0, 1.0)
        x: np.ndarray = np.clip(self._warp(lin), 0.0, 1.0)
        return x

    def gains_of(self, X: np.ndarray) -> np.ndarray:
        """The gains (Kp, Ki, Kd, Kdd) at rows of unit-cube points, unrounded (clipped into
        the cube, as :meth:`from_unit`), as an array of rows."""
        lin = np.clip(self._unwarp(np.clip(np.asarray(X, dtype=float), 0.0, 1.0)), 0.0, 1.0)
        out: np.ndarray = self.low + lin * (self.high - self.low)
        return out

    def from_unit(self, x: np.ndarray) -> Gains:
        """The gains at a point of the unit cube (clipped into it), rounded for logs and
        files to 6 decimals, or for a gain whose range is under 1 (a box in other units,
        where 6 decimals would leave a few values) to 1e-9 of its range, and always
        inside the box: rounding never carries a gain past its bound, where
        :meth:`outside` (and so ``Tuner.tell``) would refuse it. (Until 2026-12-21 a
        narrow range was rounded to 9 significant digits of the value, which left one
        value for a range of 0.5 at 1e8; found by review.)"""
        lin = np.clip(self._unwarp(np.clip(np.asarray(x, dtype=float), 0.0, 1.0)), 0.0, 1.0)
        v = self.low + lin * (self.high - self.low)
        out = []
        for c, lo, hi in zip(v, self.low, self.high, strict=True):
            span = float(hi - lo)
            decimals = 6 if span >= 1.0 else math.ceil(9 - math.log10(span))
            r = float(round(float(c), decimals))
            out.append(min(max(r, float(lo)), float(hi)))
        return Gains(*out)
