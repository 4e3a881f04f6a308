"""The relay controller: window 1 of ``[tuner] initial = "relay"``, a safe first experiment.

The output switches between bias + d and bias − d: up while the force is more than h below
F_r, down while it is more than h above, unchanged inside the band (hysteresis, so sensor
noise cannot make it chatter). The bias is the feed level the warm-up's PID integral found,
so the force oscillates about F_r; d is the largest symmetric swing, min(bias, u_max − bias),
times ``amplitude_fraction``. The output is clamped to [0, u_max] and slew-limited exactly as
the PID's. While it runs, a :class:`fcpd.tuner.relay.CycleCounter` measures the limit cycle
online (after ``skip_s``, the transient), and :meth:`RelayController.result` turns it into
the first PID controller (fcpd.tuner.relay). (A bias balanced to the feed level was
measured and not kept: docs/tuner.md, "Relay autotune".)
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
        """``bias_mm3_s``: the bias (the warm-up's integral); ``u_mm3_s``: the last
        command, where the slew limit starts; ``force_n``: the force when the relay starts
        (None: not checked)."""
        cfg: RelayConfig = tuner.relay
        self.cfg = cfg
        self.tuner = tuner
        self.control = control
        self.period_s = period_s
        self.u_max = control.u_max_mm3_s
        self.du_max = control.slew_mm3_s2 * period_s
        self.bias = min(max(bias_mm3_s, 0.0), self.u_max)
        self.amp = cfg.amplitude_fraction * min(self.bias, self.u_max - self.bias)
        self.hyst_n = max(cfg.hysteresis_fraction * reference_n, cfg.min_hysteresis_n)
        self.reference_n = reference_n
        self.start_force_n = force_n
        self.u = u_mm3_s  # the warm-up's last command: the slew limit starts from it
        self._sign = 1.0  # start pushing, as the bench's relay does
        self._elapsed_s = 0.0
        self.counter = CycleCounter(reference_n, self.hyst_n)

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

    def step(self, reference_n: float, measured_n: float, periods: int = 1) -> float:
        """One tick: the new feed command in mm³/s (``periods`` as for the PID)."""
        periods = max(1, periods)  # as the PID: a repeated sequence is no time passed
        self._elapsed_s += periods * self.period_s
        e = reference_n - measured_n
        if e > self.hyst_n:
            self._sign = 1.0
        elif e < -self.hyst_n:
            self._sign = -1.0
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
            self.control.derivative_scale, min_ki_fraction=self.tuner.min_ki_fraction,
            integral_time_max_s=self.tuner.integral_time_max_s)
        return RelayResult(gains, est, fallback, self.bias, self.amp, self.hyst_n)
