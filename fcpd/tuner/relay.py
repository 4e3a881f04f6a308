"""Relay autotune math: from a relay limit cycle to a first PID controller.

A relay (output bias ± d, switching with hysteresis h around F_r) drives the extruder into a
limit cycle. Its period is the ultimate period Pu, and the describing function of a relay
with hysteresis gives the ultimate gain from the force's half peak-to-peak amplitude a:

    Ku = 4·d / (π·sqrt(a² − h²))

A tuning rule then maps (Ku, Pu) to (Kp, Ti, Td); Kdd stays 0 (the rules know one
derivative), or the search box's lower bound for it. This is what Marlin's M303 and
Klipper's PID_CALIBRATE do for heaters. The daemon's relay controller (fcpd.loop.relay)
and the benchmark (bench/methods.py) both use this module, so they compute the same gains
from the same force samples.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

from fcpd.config import BoundsConfig
from fcpd.loop.gains import Gains
from fcpd.tuner.integral import IntegralRule

RelayRule = Literal["zn", "tl"]

# (Kp/Ku, Ti/Pu, Td/Pu): classic Ziegler-Nichols, and Tyreus-Luyben (less aggressive, more
# robust: smaller Kp, much longer integral time).
RELAY_RULES: dict[str, tuple[float, float, float]] = {
    "zn": (0.6, 0.5, 0.125),
    "tl": (1 / 2.2, 2.2, 1 / 6.3),
}

# Fewer complete cycles than this is no limit cycle to trust.
MIN_CYCLES = 3


@dataclass(frozen=True, slots=True)
class RelayEstimate:
    """What a relay experiment measured."""

    cycles_n: int
    period_s: float  # Pu: mean time between up-crossings of F_r
    amplitude_n: float  # a: mean half peak-to-peak force of a cycle
    ultimate_gain: float  # Ku, (mm³/s)/N


def ultimate_gain(relay_amp_mm3_s: float, osc_amp_n: float, hyst_n: float) -> float:
    """Ku of a relay with hysteresis (describing function); a ≤ h is clamped, not a crash."""
    return 4 * relay_amp_mm3_s / (math.pi * math.sqrt(max(osc_amp_n**2 - hyst_n**2, 1e-12)))


def rule_gains(ku: float, pu_s: float, rule: RelayRule, bounds: BoundsConfig,
               derivative_scale: float, *, min_ki_fraction: float = 0.0,
               integral_time_max_s: float | None = None) -> Gains:
    """(Kp, Ki, Kd, 0) of ``rule`` for (Ku, Pu), each clipped to its search bounds (Kdd
    too: a box whose Kdd starts above 0 gets its lower bound, where a hard 0 used to be
    refused by the tuner, which then threw the relay's window away while the summary
    reported its gains as deployed).

    Kd multiplies dF/dt in N/ms (``ControlConfig.derivative_scale``), so the rule's Kp·Td in
    (mm³/s)/(N/s) is divided by the scale. ``min_ki_fraction`` and ``integral_time_max_s``
    (the tuner's integral rule, fcpd.tuner.integral): Ki is raised to the rule's floor for
    this Kp, so the relay's controller is one the tuner could have proposed (at 0.01 N
    the relay gave Ki 4.88 where the default rule asks for 5).
    """
    kp_k, ti_k, td_k = RELAY_RULES[rule]
    kp = kp_k * ku
    ki = kp / (ti_k * pu_s)
    kd = kp * td_k * pu_s / derivative_scale

    def clip(v: float, name: str) -> float:
        lo, hi = getattr(bounds, name)
        return float(min(max(v, lo), hi))

    kp, ki = clip(kp, "kp"), clip(ki, "ki")
    if min_ki_fraction > 0 or integral_time_max_s is not None:
        (kp_lo, kp_hi), (ki_lo, ki_hi) = bounds.kp, bounds.ki
        integral = IntegralRule(kp_lo, kp_hi, ki_lo, ki_hi, min_ki_fraction,
                                integral_time_max_s)
        ki = max(ki, integral.ki_floor(kp))
    return Gains(kp, ki, clip(kd, "kd"), clip(0.0, "kdd"))


class CycleCounter:
    """Online measurement of a limit cycle around ``reference_n``, O(1) per sample.

    A cycle runs from one up-crossing to the next. With a hysteresis ``hyst_n`` (the
    relay's) an up-crossing is the force rising through F_r + h after it has been below
    F_r − h since the last one: where the relay switches, so sensor noise that crosses F_r
    back and forth inside the band counts nothing. (Without it, on the soft plant at 0.1 N
    the counter saw 563 crossings where the relay switched 224 times, measured a period of
    14 ms instead of 36 ms and an ultimate gain twice the true one.) With h = 0 an
    up-crossing is the previous sample below F_r and this one at or above it. A cycle
    starts at the sample before the crossing; its period and half peak-to-peak amplitude
    are averaged over the complete cycles.
    """

    def __init__(self, reference_n: float, hyst_n: float = 0.0) -> None:
        self.reference_n = reference_n
        self.hyst_n = max(hyst_n, 0.0)
        self.cycles_n = 0
        self._prev: tuple[float, float] | None = None  # (t_s, force_n)
        self._t_cycle_s: float | None = None  # start of the open cycle
        self._armed = False  # below F_r - h since the last up-crossing
        self._hi = -math.inf
        self._lo = math.inf
        self._sum_period_s = 0.0
        self._sum_amp_n = 0.0

    def add(self, t_s: float, force_n: float) -> None:
        prev = self._prev
        self._prev = (t_s, force_n)
        if prev is None:
            return
        t_prev, f_prev = prev
        if f_prev < self.reference_n - self.hyst_n:
            self._armed = True
        up = self.reference_n + self.hyst_n
        if self._armed and f_prev < up <= force_n:
            self._armed = False
            if self._t_cycle_s is not None:
                self.cycles_n += 1
                self._sum_period_s += t_prev - self._t_cycle_s
                self._sum_amp_n += 0.5 * (self._hi - self._lo)
            self._t_cycle_s = t_prev
            self._hi = self._lo = f_prev
        elif self._t_cycle_s is not None:
            self._hi = max(self._hi, f_prev)
            self._lo = min(self._lo, f_prev)

    def estimate(self, relay_amp_mm3_s: float, hyst_n: float) -> RelayEstimate | None:
        """Pu, a and Ku, or None with fewer than MIN_CYCLES complete cycles."""
        n = self.cycles_n
        if n < MIN_CYCLES:
            return None
        pu_s = self._sum_period_s / n
        a_n = self._sum_amp_n / n
        return RelayEstimate(n, pu_s, a_n, ultimate_gain(relay_amp_mm3_s, a_n, hyst_n))


def relay_estimate(trace_n: Iterable[float], period_s: float, reference_n: float,
                   relay_amp_mm3_s: float, hyst_n: float) -> RelayEstimate | None:
    """:class:`CycleCounter` over a recorded force trace sampled every ``period_s``."""
    counter = CycleCounter(reference_n, hyst_n)
    for k, f in enumerate(trace_n):
        counter.add(k * period_s, float(f))
    return counter.estimate(relay_amp_mm3_s, hyst_n)
