"""The search space: a box of gains, scaled to the unit cube for the GP."""

from __future__ import annotations

import numpy as np

from fcpd.config import BoundsConfig
from fcpd.loop.gains import Gains

GAIN_NAMES = ("kp", "ki", "kd", "kdd")


class SearchSpace:
    """Maps gain sets to points of [0, 1]^4 and back."""

    def __init__(self, bounds: BoundsConfig) -> None:
        self.low = np.array([getattr(bounds, n)[0] for n in GAIN_NAMES], dtype=float)
        self.high = np.array([getattr(bounds, n)[1] for n in GAIN_NAMES], dtype=float)
        self.dim = len(GAIN_NAMES)

    def to_unit(self, gains: Gains) -> np.ndarray:
        x: np.ndarray = np.clip(
            (np.array(gains.as_tuple()) - self.low) / (self.high - self.low), 0.0, 1.0
        )
        return x

    def from_unit(self, x: np.ndarray) -> Gains:
        v = self.low + np.clip(x, 0.0, 1.0) * (self.high - self.low)
        return Gains(*(float(round(c, 6)) for c in v))
