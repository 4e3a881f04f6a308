"""The force sensor as the daemon sees it: delayed, filtered, sampled, noisy, drifting and
quantised. Draws its randomness from its own seeded generator, in blocks, to stay cheap."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from fcpd.config import SensorConfig

_BLOCK = 8192


class SensorModel:
    """Turns the true force, one value per sample period, into what the ADC reports."""

    def __init__(self, cfg: SensorConfig, period_s: float, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.period_s = period_s
        self._rng = rng
        n_delay = round(cfg.delay_s / period_s)
        self._delay: deque[float] = deque([0.0] * n_delay)
        self._alpha = 1.0 - math.exp(-period_s / cfg.adc_tau_s) if cfg.adc_tau_s > 0 else 1.0
        self._filtered = 0.0
        # Sample-and-hold: the ADC converts every `_hold_n` periods when slower than the loop.
        self._hold_n = (
            max(1, round(1.0 / (cfg.adc_rate_hz * period_s))) if cfg.adc_rate_hz > 0 else 1
        )
        self._held = 0.0
        self._count = 0
        # Random-walk zero drift: its std after 10 s is drift_per_window_n.
        self._drift_step_n = cfg.drift_per_window_n * math.sqrt(period_s / 10.0)
        self.drift_n = 0.0
        self._noise: list[float] = []
        self._walk: list[float] = []
        self._i = _BLOCK

    def _refill(self) -> None:
        self._noise = self._rng.standard_normal(_BLOCK).tolist()
        self._walk = self._rng.standard_normal(_BLOCK).tolist()
        self._i = 0

    def measure(self, true_force_n: float) -> float:
        """Feed one sample period of true force; return the reported force in N."""
        cfg = self.cfg
        if self._delay:
            self._delay.append(true_force_n)
            x = self._delay.popleft()
        else:
            x = true_force_n
        self._filtered += self._alpha * (x - self._filtered)
        if self._count % self._hold_n == 0:
            self._held = self._filtered
        self._count += 1
        if self._i >= _BLOCK:
            self._refill()
        i = self._i
        self._i = i + 1
        self.drift_n += self._drift_step_n * self._walk[i]
        y = self._held + self.drift_n + cfg.noise_rms_n * self._noise[i]
        if cfg.lsb_n > 0:
            y = round(y / cfg.lsb_n) * cfg.lsb_n
        return y
