"""The relay controller: window 1 of ``[tuner] initial = "relay"``, a safe first experiment.

The output switches between bias + d and bias − d: up while the force is more than h below
F_r, down while it is more than h above, unchanged inside the band (hysteresis, so sensor
noise cannot make it chatter). The bias starts at the warm-up's last feed command and is
balanced during ``skip_s``: after each cycle it moves by ``BALANCE_GAIN`` × d × (t_high −
t_low) / (t_high + t_low), as Marlin's M303 does, so the relay spends as long high as low and the
force oscillates about F_r even when the warm-up had not settled; d is the largest
symmetric swing, min(bias, u_max − bias), times ``amplitude_fraction``, recomputed with the
bias. After ``skip_s`` both are held, and a :class:`fcpd.tuner.relay.CycleCounter`
measures the limit cycle online; :meth:`RelayController.result` turns it into the first
PID controller (fcpd.tuner.relay). The output is clamped to [0, u_max] and slew-limited
exactly as the PID's.
"""

from __future__ import annotations

from dataclasses import dataclass

from fcpd.config import ControlConfig, RelayConfig, TunerConfig
from fcpd.loop.gains import Gains
from fcpd.tuner.relay import CycleCounter, RelayEstimate, rule_gains

# The relay runs only if the warm-up brought the force this near F_r: from further below
# (a warm-up too short to find the feed level) it held the feed near 0 for the whole
# window while the head moved (warmup_s = 0.3 s: 0.15 mm³/s, force 0.023 N at F_r 0.3 N).
MIN_START_FORCE_FRACTION = 0.5
# How far one cycle's imbalance moves the bias, in units of d. Marlin's M303 moves it by
# the full imbalance (1), over a heater's few slow cycles; the extruder's relay makes ~60
# cycles in skip_s, and at 1 its bias wandered off (0.3 N: to half the feed level, Pu 173
# ms against 32). At 0.1 the relay after a 2 s warm-up measures what it does after 8 s
# (Pu 31.3-32.0 ms at 0.1-0.4 N; docs/tuner.md, "Relay autotune").
BALANCE_GAIN = 0.1


@dataclass(frozen=True, slots=True)
class RelayResult:
    """The outcome of a relay experiment: the gains to deploy next, and why."""

    gains: Gains
    estimate: RelayEstimate | None  # None: no usable limit cycle
    fallback: str | None  # why the warm-up gains are deployed instead, if they are
    bias_mm3_s: float
    amplitude_mm3_s: float
    hysteresis_n: float

    def as_dict(self) -> dict[str, object]:
        e = self.estimate
        return {
            "gains": self.gains.as_dict(), "fallback": self.fallback,
            "bias_mm3_s": self.bias_mm3_s, "amplitude_mm3_s": self.amplitude_mm3_s,
            "hysteresis_n": self.hysteresis_n,
            "cycles_n": e.cycles_n if e else None, "period_s": e.period_s if e else None,
            "amplitude_n": e.amplitude_n if e else None,
            "ultimate_gain": e.ultimate_gain if e else None,
        }


class RelayController:
    """Relay feedback with hysteresis around a bias; same ``step`` shape as the PID."""

    def __init__(self, control: ControlConfig, tuner: TunerConfig, period_s: float,
                 reference_n: float, bias_mm3_s: float, u_mm3_s: float,
                 force_n: float | None = None) -> None:
        """``bias_mm3_s``: where the bias starts (the warm-up's last command); ``u_mm3_s``:
        the last command, where the slew limit starts; ``force_n``: the force when the
        relay starts (None: not checked)."""
        cfg: RelayConfig = tuner.relay
        self.cfg = cfg
        self.tuner = tuner
        self.control = control
        self.period_s = period_s
        self.u_max = control.u_max_mm3_s
        self.du_max = control.slew_mm3_s2 * period_s
        self.bias = min(max(bias_mm3_s, 0.0), self.u_max)
        self.start_bias = self.bias
        self.amp = self._swing()
        self.hyst_n = max(cfg.hysteresis_fraction * reference_n, cfg.min_hysteresis_n)
        self.reference_n = reference_n
        self.start_force_n = force_n
        self.u = u_mm3_s  # the warm-up's last command: the slew limit starts from it
        self._sign = 1.0  # start pushing, as the bench's relay does
        self._elapsed_s = 0.0
        self._t_switch_s: float | None = None  # when the output last switched
        self._t_high_s: float | None = None  # how long the last high phase lasted
        self.balance_steps = 0
        self.counter = CycleCounter(reference_n, self.hyst_n)

    def _swing(self) -> float:
        return self.cfg.amplitude_fraction * min(self.bias, self.u_max - self.bias)

    def why_not(self) -> str | None:
        """Why this relay should not run (it would hold the feed near 0 for a window), or
        None."""
        if self.amp <= 0.0:
            return "no relay amplitude (the warm-up's feed level is at a limit)"
        f = self.start_force_n
        if f is not None and f < MIN_START_FORCE_FRACTION * self.reference_n:
            return (f"the warm-up left the force at {f:.4f} N, below"
                    f" {MIN_START_FORCE_FRACTION:g} x F_r = "
                    f"{MIN_START_FORCE_FRACTION * self.reference_n:.4f} N (warmup_s too"
                    " short to find the feed level?)")
        return None

    def _switched(self, new_sign: float) -> None:
        """The output flips to ``new_sign``: during ``skip_s``, balance the bias after each
        full cycle (a high phase, then a low one)."""
        t = self._elapsed_s
        last = self._t_switch_s
        self._t_switch_s = t
        if last is None:
            return
        if new_sign < 0:  # a high phase ended
            self._t_high_s = t - last
            return
        t_high, t_low = self._t_high_s, t - last  # a low phase ended: one full cycle
        if t_high is None or t > self.cfg.skip_s or t_high + t_low <= 0.0:
            return
        self.bias += BALANCE_GAIN * self.amp * (t_high - t_low) / (t_high + t_low)
        self.bias = min(max(self.bias, 0.0), self.u_max)
        self.amp = self._swing()
        self.balance_steps += 1

    def step(self, reference_n: float, measured_n: float, periods: int = 1) -> float:
        """One tick: the new feed command in mm³/s (``periods`` as for the PID)."""
        periods = max(1, periods)  # as the PID: a repeated sequence is no time passed
        self._elapsed_s += periods * self.period_s
        e = reference_n - measured_n
        sign = 1.0 if e > self.hyst_n else -1.0 if e < -self.hyst_n else self._sign
        if sign != self._sign:
            self._switched(sign)
        self._sign = sign
        u = min(max(self.bias + self._sign * self.amp, 0.0), self.u_max)
        du_max = self.du_max * periods
        u = min(max(u, self.u - du_max), self.u + du_max)
        self.u = u
        if self._elapsed_s > self.cfg.skip_s:
            self.counter.add(self._elapsed_s, measured_n)
        return u

    def result(self, manual: Gains, aborted: str | None = None) -> RelayResult:
        """The first PID controller this experiment gives, or ``manual`` when it gave none
        (``aborted``: why the experiment was cut short)."""
        est = None
        fallback: str | None = None
        why_not = self.why_not()
        if aborted:
            fallback = f"relay aborted: {aborted}"
        elif why_not is not None:
            fallback = why_not
        else:
            est = self.counter.estimate(self.amp, self.hyst_n)
            if est is None:
                fallback = (f"only {self.counter.cycles_n} relay cycle(s) after skip_s ="
                            f" {self.cfg.skip_s:g} s")
        gains = manual if est is None else rule_gains(
            est.ultimate_gain, est.period_s, self.cfg.rule, self.tuner.bounds,
            self.control.derivative_scale)
        return RelayResult(gains, est, fallback, self.bias, self.amp, self.hyst_n)
