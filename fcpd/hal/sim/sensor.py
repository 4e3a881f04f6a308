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
        # Sample-and-hold: a slower ADC converts once per 1/adc_rate_hz; a phase accumulator
        # (in sample periods) keeps its average rate exact, with 12- and 13-sample gaps at
        # 80 Hz read at 1 kHz.
        self._conv_every = 1.0 / (cfg.adc_rate_hz * period_s) if cfg.adc_rate_hz > 0 else 1.0
        self._conv_phase = 0.0
        self._held = 0.0
        # Random-walk zero drift: its std after 10 s is drift_per_10s_n.
        self._drift_step_n = cfg.drift_per_10s_n * math.sqrt(period_s / 10.0)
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
        if self._i >= _BLOCK:
            self._refill()
        i = self._i
        self._i = i + 1
        self.drift_n += self._drift_step_n * self._walk[i]
        self._conv_phase -= 1.0
        if self._conv_phase > -1e-9:
            # Between conversions of a slower ADC the loop reads the last conversion again,
            # noise and all (as a controller polling an HX711's register would).
            return self._held
        self._conv_phase += self._conv_every
        y = self._filtered + self.drift_n + cfg.noise_rms_n * self._noise[i]
        if cfg.lsb_n > 0:
            y = round(y / cfg.lsb_n) * cfg.lsb_n
        self._held = y
        return y
