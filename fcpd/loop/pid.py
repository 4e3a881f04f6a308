"""The dual-derivative PID of the paper, made concrete.

    u = Kp·e + I − s·Kd·d/dt LPF_fast(F_m) − s·Kdd·d/dt LPF_slow(F_m),  dI/dt = Ki·e

with e = F_r − F_m. Both derivatives act on the *measurement*, so changing the reference
gives no derivative kick. The integral is stored as the term ``I = ∫Ki·e dt`` rather than
``∫e``, so a gain swap leaves it continuous (bumpless). The output is clamped to
[0, u_max] (the drive does not pull filament back while printing) and slew-limited.
Anti-windup by conditional integration: while the output is saturated and the error would
push it further, the integral grows only up to the value that just reaches the limit.
"""

from __future__ import annotations

import math

from fcpd.config import ControlConfig
from fcpd.loop.gains import Gains


def over_periods(alpha: float, periods: int) -> float:
    """The factor of a one-period exponential filter step (``alpha``) over ``periods``
    periods at once: a gap in the samples is time, not one step."""
    return alpha if periods == 1 else 1.0 - (1.0 - alpha) ** periods


class DualDerivativePid:
    """Discrete PID with two filtered measurement derivatives, clamp, slew and anti-windup."""

    def __init__(self, cfg: ControlConfig, gains: Gains, period_s: float) -> None:
        self.u_max = cfg.u_max_mm3_s
        self.du_max = cfg.slew_mm3_s2 * period_s
        self.period_s = period_s
        self.scale = cfg.derivative_scale
        self.a_fast = 1.0 - math.exp(-period_s / cfg.fast_tau_s)
        self.a_slow = 1.0 - math.exp(-period_s / cfg.slow_tau_s)
        self.gains = gains
        self.integral = 0.0
        self.u = 0.0
        self._fast: float | None = None
        self._slow = 0.0
        self.d_fast_n_s = 0.0
        self.d_slow_n_s = 0.0

    def set_gains(self, gains: Gains) -> None:
        """Swap gains bumplessly: the integral term and the filter states carry over."""
        self.gains = gains

    def reset(self, u: float = 0.0) -> None:
        """Forget all state (after a stop), starting again from output ``u``."""
        self.integral = 0.0
        self.u = u
        self._fast = None

    def resume(self, integral: float, u: float) -> None:
        """Take over from another controller (the relay) bumplessly: the integral carries
        its feed level, the slew limit starts from its last command, and the derivative
        filters restart at rest on the next sample (no derivative kick)."""
        self.integral = integral
        self.u = u
        self._fast = None

    def step(self, reference_n: float, measured_n: float, periods: int = 1) -> float:
        """One control tick: return the new feed command in mm³/s.

        ``periods`` is the number of sample periods since the previous tick (more than 1
        after missed samples), so the filters, derivatives and integral use the real
        elapsed time.
        """
        # A repeated or backward sequence number is no time passed: one period, so the
        # clamp to [0, u_max] holds (0 divided by zero; -1 made the slew limit negative
        # and commanded a retract). The guard latches sensor_frozen for those anyway.
        periods = max(1, periods)
        g = self.gains
        prev_fast, prev_slow = self._fast, self._slow
        if prev_fast is None:  # first sample: start the filters at rest on it
            prev_fast = prev_slow = measured_n
        dt = self.period_s
        a_fast, a_slow = self.a_fast, self.a_slow
        if periods != 1:
            dt *= periods
            a_fast = over_periods(a_fast, periods)
            a_slow = over_periods(a_slow, periods)
        fast = prev_fast + a_fast * (measured_n - prev_fast)
        slow = prev_slow + a_slow * (measured_n - prev_slow)
        d_fast = (fast - prev_fast) / dt
        d_slow = (slow - prev_slow) / dt
        e = reference_n - measured_n
        pd = g.kp * e - self.scale * (g.kd * d_fast + g.kdd * d_slow)
        candidate_i = self.integral + g.ki * e * dt
        raw = pd + candidate_i
        if not math.isfinite(raw):
            # A sample no arithmetic can use (-1e306 N: 0 x inf in a derivative term) would
            # send a NaN command past the clamp and leave the integral at 1e304 (a review,
            # 2026-12-21). Nothing of it is kept: the state stays as it was and the feed
            # runs down to 0 within the slew limit. The guard faults on such a sample.
            return self._slew(0.0, periods)
        self._fast, self._slow = fast, slow
        self.d_fast_n_s, self.d_slow_n_s = d_fast, d_slow
        # Conditional integration: the integral may grow only as far as the output limit
        # (never past it, never back from where it already was), so it cannot wind up.
        if raw > self.u_max and e > 0:
            self.integral = max(self.integral, self.u_max - pd)
        elif raw < 0.0 and e < 0:
            self.integral = min(self.integral, -pd)
        else:
            self.integral = candidate_i
        raw = pd + self.integral
        return self._slew(min(max(raw, 0.0), self.u_max), periods)

    def _slew(self, u: float, periods: int) -> float:
        """Move the output towards ``u`` by at most the slew limit over ``periods``."""
        du = u - self.u
        du_max = self.du_max * periods
        if du > du_max:
            u = self.u + du_max
        elif du < -du_max:
            u = self.u - du_max
        self.u = u
        return u
