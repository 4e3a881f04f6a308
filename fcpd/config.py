"""Configuration: pydantic v2 models loaded from TOML.

Every section forbids unknown keys, every number carries its bounds, and every error names
the file, the section and the field (:class:`ConfigError`). The daemon only ever holds the
parsed models, never raw dictionaries.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, BinaryIO, Literal, Self

import tomli_w
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from fcpd.drivers.ads.config import as_tuple
from fcpd.drivers.config import LinkConfig, LinksConfig
from fcpd.drivers.messages import SENSOR_FRAME_BYTES, STATUS_FRAME_BYTES
from fcpd.drivers.url import SerialUrl

PositiveFloat = Annotated[float, Field(gt=0)]
GEOMETRY_MAX_CHARS = 100  # [context] geometry
# A TOML array is a list, which strict validation (parse_config) refuses for a tuple.
Interval = Annotated[tuple[float, float], BeforeValidator(as_tuple)]


class _Section(BaseModel):
    # allow_inf_nan=False: a NaN is "not a finite number", not "above the upper bound".
    # (Files and overrides are validated in strict mode: parse_config.)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _path_text(v: str, info: ValidationInfo) -> str:
    # No file name holds a NUL: check-config said OK, and the print then died of
    # "ValueError: embedded null byte" with a traceback (a review, 2026-12-21).
    if "\x00" in v:
        raise ValueError(f"{info.field_name}: a path cannot contain a NUL character")
    return v


class GainsConfig(_Section):
    """A gain set in the controller's units (see docs/controller.md); a gain left out is 0."""

    kp: float = Field(default=0.0, ge=0, le=1000, description="(mm³/s)/N")
    ki: float = Field(default=0.0, ge=0, le=1000, description="(mm³/s)/(N·s)")
    kd: float = Field(default=0.0, ge=0, le=1000, description="(mm³/s)/(N/ms)")
    kdd: float = Field(default=0.0, ge=0, le=1000, description="(mm³/s)/(N/ms)")


class ControlConfig(_Section):
    """The fixed-rate PID loop."""

    # 1 kHz matches an ADS1220-class sensor and leaves the 5-8 ms actuator+sensor delay
    # well resolved; 100 Hz is the slowest rate at which the corners are still controllable.
    rate_hz: float = Field(default=1000.0, ge=100.0, le=2000.0)
    reference_n: float = Field(default=0.3, gt=0.0, le=5.0)
    u_max_mm3_s: float = Field(default=12.0, gt=0.0, le=100.0)
    slew_mm3_s2: float = Field(default=5000.0, gt=0.0, le=1e6)
    fast_tau_s: float = Field(default=0.003, gt=0.0, le=1.0)
    slow_tau_s: float = Field(default=0.050, gt=0.0, le=10.0)
    # Kd and Kdd multiply the force derivative in N/ms, so that the paper's bounds
    # (0-100) span useful controllers: derivative in N/s times 1e-3.
    derivative_scale: float = Field(default=1e-3, gt=0.0, le=1.0)
    # SCHED_FIFO priority of the thread that runs the control ticks on real time; 0 keeps
    # the normal scheduler. Needs CAP_SYS_NICE; without it fcpd warns and runs normally.
    rt_priority: int = Field(default=0, ge=0, le=99)
    # At start and after a re-arm the reference rises from 0 to F_r over this time, so the
    # nozzle fills without the overshoot a step would give (measured with the manual
    # gains: a step start peaks at 3-5 x F_r). 0: a step.
    start_ramp_s: float = Field(default=1.0, ge=0.0, le=60.0)

    @model_validator(mode="after")
    def _slow_after_fast(self) -> Self:
        if self.slow_tau_s <= self.fast_tau_s:
            raise ValueError(
                f"slow_tau_s: must be longer than fast_tau_s ({self.fast_tau_s})"
                f" (got {self.slow_tau_s})"
            )
        return self


class WindowConfig(_Section):
    """How the print is cut into scored windows, one controller each."""

    duration_s: float = Field(default=10.0, ge=1.0, le=600.0)
    # The first second after a swap still carries the previous controller's state; scoring
    # it would blame the new gains for the old ones.
    settle_s: float = Field(default=1.0, ge=0.0, le=60.0)
    # The force rises from zero when a print starts; that transient is not the first
    # controller's fault, so the first window opens only after this warm-up.
    warmup_s: float = Field(default=2.0, ge=0.0, le=600.0)

    @model_validator(mode="after")
    def _settle_inside(self) -> Self:
        if self.settle_s >= self.duration_s:
            raise ValueError(
                f"settle_s: must be shorter than duration_s ({self.duration_s})"
                f" (got {self.settle_s})"
            )
        return self


class BoundsConfig(_Section):
    """Search box for each gain: [low, high]."""

    kp: Interval = (0.0, 50.0)
    ki: Interval = (0.0, 50.0)
    kd: Interval = (0.0, 100.0)
    kdd: Interval = (0.0, 100.0)

    # Per field, so that check-config names every bad bound, not only the first (until
    # 2026-12-21 one model check stopped at the first; found by review).
    @field_validator("kp", "ki", "kd", "kdd")
    @classmethod
    def _ordered(cls, bounds: tuple[float, float], info: ValidationInfo) -> tuple[float, float]:
        low, high = bounds
        if not 0.0 <= low < high:
            raise ValueError(f"{info.field_name}: need 0 <= low < high (got [{low}, {high}])")
        return bounds


class RelayConfig(_Section):
    """The relay autotune of ``initial = "relay"`` (docs/tuner.md, "Relay autotune")."""

    # The switching band around F_r, as a fraction of F_r, as Klipper's PID_CALIBRATE
    # switches a few degrees off; and at least min_hysteresis_n, above the sensor's noise
    # (3 mN RMS simulated): at 0.03 N the 5 % band alone was 1.5 mN, and noise made 611
    # "cycles" of 13 ms. At F_r >= 0.1 N the fraction is the larger.
    hysteresis_fraction: float = Field(default=0.05, gt=0.0, le=0.5)
    min_hysteresis_n: float = Field(default=0.005, ge=0.0, le=1.0)
    # The relay swing as a fraction of the largest symmetric one, min(bias, u_max - bias).
    # A full swing rejects the corners' flow changes best: its force peaked at 1.7-2.0 x F_r
    # on the simulated tower at 0.1-0.4 N, under the soft limit; a smaller swing did not
    # lower the peak, when it was measured with the manual warm-up (docs/tuner.md, "Relay
    # autotune").
    amplitude_fraction: float = Field(default=1.0, gt=0.0, le=1.0)
    # Ziegler-Nichols ("zn") or the gentler Tyreus-Luyben ("tl").
    rule: Literal["zn", "tl"] = "zn"
    # The first cycles are a transient: measure only after this much of the relay window.
    skip_s: float = Field(default=2.0, ge=0.0, le=600.0)
    # With initial = "relay" no manual gains are assumed: these gentle gains run the warm-up
    # (whose integral gives the relay its bias) and are the fallback when the relay finds
    # no controller. The paper's hand tuning (manual_gains, Kp = Ki = 50) is unstable on
    # stiffer plants and faulted there before the relay began; these warmed up and seeded
    # the default, stiff and soft plants at 0.3 N (docs/tuner.md, "Relay autotune").
    warmup_gains: GainsConfig = GainsConfig(kp=5.0, ki=10.0, kd=0.0, kdd=0.0)


# The paper's starting controller, a practitioner's aggressive hand tuning: what
# ``initial = "manual"`` runs when no ``manual_gains`` are given.
PAPER_HAND_TUNING = GainsConfig(kp=50.0, ki=50.0, kd=0.0, kdd=0.0)
# Kd and Kdd on a log scale above this fraction of their range (TunerConfig, SearchSpace).
DERIVATIVE_LOG_KNEE = 0.1


# TunerConfig.without_plant_assumptions: the settings measured on fcpd's plants that cost
# most on a plant unlike them (docs/tuner.md, "An independent plant"), turned off.
PLANT_ASSUMPTIONS_OFF: dict[str, Any] = {
    "derivative_log_knee": 0.0, "model_drift": False, "min_ki_fraction": 0.0,
    "integral_time_max_s": None, "incumbent_margin": 0.0,
}


class TunerConfig(_Section):
    """Continuous Bayesian optimisation of the four gains."""

    enabled: bool = True
    # What the GP models: ln(RMSE) ("log") or the RMSE itself in N ("linear").
    cost_model: Literal["log", "linear"] = "log"
    # EI's ξ, in the units of the modelled cost: with "log", 1e-3 asks for a 0.1 %
    # improvement; with "linear", for 1 mN.
    xi: float = Field(default=1e-3, ge=0.0, le=1.0)
    # The first controller: manual_gains, a random point, or a relay autotune's result
    # ("relay": window 1 is a relay experiment, window 2 deploys what it measured).
    # "auto": manual_gains when they are given, else the relay. No gains known should not
    # mean the paper's aggressive hand tuning (PAPER_HAND_TUNING), which tripped the hard
    # force limit over the emulated links in 3 of 11 runs (docs/tuner.md). The daemon
    # resolves "auto" (FcpdConfig.first_controller); where no relay can run (a window
    # shorter than relay.skip_s, or a Tuner on its own) it starts on relay.warmup_gains.
    initial: Literal["auto", "manual", "random", "relay"] = "auto"
    # A known good controller for this printer; left out (None), "manual" runs the paper's
    # hand tuning and "auto" a relay autotune.
    manual_gains: GainsConfig | None = None
    # Space-filling windows after the first controller, before the GP takes over.
    n_initial: int = Field(default=4, ge=1, le=50)
    n_restarts: int = Field(default=2, ge=0, le=20)
    # Random restarts of the hyperparameter fit only while the tuner has at most this many
    # windows; later each fit starts from the previous one alone. The restarts were 80-90 %
    # of a suggest's time (docs/tuner.md), and with many points the warm start holds.
    restarts_until_n: int = Field(default=30, ge=0, le=100_000)
    n_candidates: int = Field(default=2048, ge=64, le=100_000)
    # Transfer learning: at most this many earlier trials (nearest in F_r first) go into the
    # GP, which keeps each proposal within its time budget.
    transfer_max_prior: int = Field(default=150, ge=1, le=5000)
    # How earlier prints' trials are weighed against this print's own windows (negative-
    # transfer guard, docs/tuner.md): "rank" (RGPE-style weight), "calibration" (drop a
    # prior that mispredicts this print's first windows) or "none".
    transfer_guard: Literal["rank", "calibration", "none"] = "rank"
    # Transfer learning: EI searches only within this distance (Euclidean, in the gains'
    # unit cube) of a controller some print ran. Outside what the earlier prints explored
    # the joint GP reverts to its average with its largest variance, which EI reads as
    # promise: without it 15-35 % of transfer windows went to the box's corners, and
    # windows more than 0.3 from any tried controller cost a median 2.5-6 x f*
    # (docs/tuner.md, "Trust region"). 0 searches the whole box.
    transfer_trust_radius: float = Field(default=0.2, ge=0.0, le=2.0)
    # Transfer learning: earlier prints' gains are carried to this reference by a common
    # scaling (F_r / F_earlier)^p, p chosen by the data (docs/tuner.md, "Gain scaling");
    # false is the paper's joint model, the gains as they ran.
    transfer_gain_scaling: bool = True
    # A window the safety guard aborts is scored as this many times the worst complete
    # window so far: clearly bad to the GP, but not so large that it flattens the model.
    abort_cost_factor: float = Field(default=1.5, ge=1.0, le=100.0)
    # Proposals, the incumbent and the zero-shot controller keep enough integral action
    # for a window to judge them: Ki >= max(min_ki_fraction x range, Kp / integral_time_
    # max_s). Within a print a weak-integral controller scores on the integral its
    # predecessors built, not on its own (docs/tuner.md). Both 0 search the whole box.
    min_ki_fraction: float = Field(default=0.1, ge=0.0, lt=1.0)
    # 0 (None in Python): no Kp-dependent floor. TOML has no null, so 0 is how a file says
    # it, and how a config made in Python with None is written back (it was left out and
    # read back as 2 s: a review, 2026-12-21).
    integral_time_max_s: float | None = Field(default=2.0, ge=0.0, le=3600.0)
    # Model a slow change shared by every controller (the sensor's zero drifting under a
    # fixed reference) as a separate function of time in the print, so it is not read as
    # a difference between controllers (docs/tuner.md). Cold start only.
    model_drift: bool = True
    # With model_drift: the gains' part of the model may change slowly over the print too
    # (the drift moves the stability edge, not only the cost level), and a controller is
    # judged by its expected cost over the print so far (docs/tuner.md).
    drift_interaction: bool = True
    # The share of GP steps that explore instead of maximising EI: a random point of the
    # (posterior mean, std) Pareto front (epsilon-PF, docs/tuner.md). Cold start only; 0
    # is pure EI, as in the paper.
    explore_probability: float = Field(default=0.15, ge=0.0, le=1.0)
    # With exploration on: a GP step whose EI point repeats a controller this print already
    # ran at least twice (within REPEAT_RADIUS, fcpd.tuner.bo) explores instead. Under
    # window noise EI re-measured one controller for the rest of the print (docs/tuner.md).
    explore_on_repeat: bool = True
    # The window's trace as a model of the loop (fcpd.tuner.tracemodel; docs/tuner.md):
    # once trace_model_after windows came with their force, feed and head-speed traces, a
    # cold start proposes and judges by replaying candidates on an ARX model identified
    # from every trace, instead of by GP + EI. Windows told without a trace (the Python
    # API without one) leave the GP tuner as it was.
    trace_model: bool = True
    trace_model_after: int = Field(default=3, ge=1, le=50)
    trace_model_candidates: int = Field(default=1024, ge=16, le=100_000)
    # "linear": candidates scored by the loop without its clamp and slew limit (a filter
    # per candidate); "clamped": by replaying fcpd's PID, clamp and slew included, on the
    # model (slower; docs/tuner.md compares them).
    trace_model_replay: Literal["linear", "clamped"] = "linear"
    # Each window's weight in the trace model's identification: one over the number of
    # windows whose controller is within about this distance of its own (a Gaussian
    # kernel in the unit cube), so a cluster of late windows near the incumbent weighs
    # about as one (fcpd.tuner.tracemodel.window_weights; docs/tuner.md). 0: equal weights.
    trace_model_density_length: float = Field(default=0.1, ge=0.0, le=10.0)

    @field_validator("trace_model_density_length")
    @classmethod
    def _density_length_usable(cls, v: float) -> float:
        # Far below the unit cube's scale every window would weigh 1 anyway, and below
        # about 1e-162 the kernel's width squared is 0 and every weight NaN (a review).
        if 0.0 < v < 1e-3:
            raise ValueError(f"must be 0 (equal weights) or at least 0.001, got {v}")
        return v
    # A tried controller replaces the incumbent only when the model judges it at least this
    # fraction cheaper. Near the optimum the judged means of many controllers differ by
    # less than a window's noise, and the incumbent changed hands among them (docs/tuner.md).
    incumbent_margin: float = Field(default=0.04, ge=0.0, lt=1.0)
    # Rank tried controllers by a copy of the model whose noise std is at least this (in
    # the modelled units; 0.1 = 10 % with the log cost): the incumbent settles sooner and
    # ends a little worse (docs/tuner.md, "Judge smoothing"). 0: the fitted model ranks.
    judge_noise_floor: float = Field(default=0.0, ge=0.0, le=1.0)
    # Rank tried controllers by their expected cost when the plant's gain is uncertain by
    # this fraction: the model's mean at the gains × (1 - m), 1 and 1 + m, weights 1/6,
    # 2/3, 1/6. Keeps a controller that is cheap only beside the stability edge from
    # winning; for a sensor that drifts much more than the simulated one (docs/tuner.md,
    # "Screens of 2026-12-18"). 0: off, the default.
    judge_gain_margin: float = Field(default=0.0, ge=0.0, le=0.5)
    # With drift_interaction, judge the incumbent by a second fit without the interaction
    # (EI still searches with it), so a moment of the drift that made every window cheap
    # is not credited to the controllers run then. Measured, and kept on: docs/tuner.md,
    # "Judge model".
    judge_drift_interaction: bool = True
    # A weak log-normal prior on the gains' length scales in the hyperparameter fit (MAP,
    # fcpd.tuner.gp): with a dozen windows the plain fit called whole gains irrelevant and
    # EI went to arbitrary corners (docs/tuner.md). Cold start only; false is plain ML.
    length_scale_prior: bool = True
    # Kd and Kdd are searched on a log scale above this fraction of their range
    # (fcpd.tuner.space): their small values, where the cost changes fastest, get as much
    # of the GP's cube as the large ones (docs/tuner.md). 0 is the linear scale.
    derivative_log_knee: float = Field(default=DERIVATIVE_LOG_KNEE, ge=0.0, le=10.0)
    bounds: BoundsConfig = BoundsConfig()
    relay: RelayConfig = RelayConfig()

    @field_validator("integral_time_max_s")
    @classmethod
    def _no_time_floor(cls, v: float | None) -> float | None:
        return None if v == 0 else v

    @model_validator(mode="after")
    def _manual_inside_bounds(self) -> Self:
        # The GP sees points of the box only; a first controller outside it would be
        # recorded at the wrong place. The relay falls back to its warm-up gains. ("random"
        # gives the Tuner a random first point; the daemon's warm-up on first_gains() is
        # checked in FcpdConfig, so a harness's box in other units still runs.)
        if self.initial != "random":
            self._check_in_box(self.first_gains())
        return self

    def _check_in_box(self, gains: GainsConfig, section: str = "") -> None:
        """Raise, naming the field they come from (under ``section``, e.g. "tuner."), when
        ``gains`` (``first_gains()``) lie outside the search box."""
        field = "relay.warmup_gains" if gains is self.relay.warmup_gains else "manual_gains"
        label = section + field
        for name in ("kp", "ki", "kd", "kdd"):
            low, high = getattr(self.bounds, name)
            value = getattr(gains, name)
            if not low <= value <= high:
                if field == "manual_gains" and self.manual_gains is None:
                    # None given: the paper's hand tuning stands in for them (the message
                    # named a field the user never set; a review, 2026-12-21).
                    raise ValueError(
                        f"{section}manual_gains is not given, so initial ="
                        f" \"{self.initial}\" starts on the paper's hand tuning (Kp = Ki ="
                        f" 50, Kd = Kdd = 0): {name} = {value} is outside bounds.{name}"
                        f" [{low}, {high}]; give manual_gains inside the box")
                why = (f" (initial = \"{self.initial}\" without manual_gains starts on these;"
                       " give manual_gains or warmup_gains inside the box)"
                       if self.initial in ("auto", "random") and self.manual_gains is None
                       else "")
                raise ValueError(
                    f"{label}: {name} = {value} is outside bounds.{name}"
                    f" [{low}, {high}]{why}"
                )

    @classmethod
    def without_plant_assumptions(cls, **fields: Any) -> TunerConfig:
        """The defaults with the four settings that encode what fcpd's own plants are like
        turned off (:data:`PLANT_ASSUMPTIONS_OFF`: the derivative gains' log scale, the
        drift model, the integral rule and the incumbent margin), and any ``fields`` given:
        for a harness whose plant is known to be unlike docs/plant-model.md's. On an
        independent plant they end among the peers instead of behind them, and on fcpd's
        own plant they settle 34-38 windows later (docs/tuner.md, "An independent
        plant")."""
        return cls(**{**PLANT_ASSUMPTIONS_OFF, **fields})

    def first_gains(self) -> GainsConfig:
        """The controller a print starts on before the tuner's first choice: the warm-up's,
        the recovery's until a window completes, and the cold start's first design point (a
        relay's fallback): ``manual_gains``, or ``relay.warmup_gains`` with ``initial =
        "relay"`` (no manual gains assumed), and with ``"auto"`` and ``"random"``
        ``manual_gains`` if given, else ``relay.warmup_gains``. (``"random"`` without them
        warmed up on the paper's aggressive hand tuning until 2026-12-21.)"""
        if self.initial == "relay" or (self.initial in ("auto", "random")
                                       and self.manual_gains is None):
            return self.relay.warmup_gains
        return self.hand_gains

    @property
    def hand_gains(self) -> GainsConfig:
        """``manual_gains``, or the paper's hand tuning when they are not given."""
        return self.manual_gains if self.manual_gains is not None else PAPER_HAND_TUNING

    @model_validator(mode="after")
    def _integral_rule_can_be_met(self) -> Self:
        # A box where the rule leaves no Ki at all would pin Ki at its bound unsearched.
        from fcpd.tuner.integral import IntegralRule  # numpy only, no GP stack

        b = self.bounds
        unmet = IntegralRule(b.kp[0], b.kp[1], b.ki[0], b.ki[1], self.min_ki_fraction,
                             self.integral_time_max_s).unmet()
        if unmet:
            raise ValueError(unmet)
        return self


class PlantConfig(_Section):
    """Lumped extruder model ("compress, then flow out"); see docs/plant-model.md."""

    filament_diameter_mm: float = Field(default=1.75, gt=0, le=5)
    layer_height_mm: float = Field(default=0.05, gt=0, le=2)
    n: float = Field(default=0.40, gt=0, le=2)
    m: float = Field(default=1.05, ge=0, le=3)
    c_n: float = Field(default=0.23, gt=0, le=100)
    q_ref_mm3_s: float = Field(default=2.25, gt=0, le=100)
    f_fric_n: float = Field(default=0.02, ge=0, le=10)
    v_ref_mm_s: float = Field(default=100.0, gt=0, le=1000)
    v0_mm_s: float = Field(default=2.0, gt=0, le=100)
    k_ref_n_mm: float = Field(default=20.0, gt=0, le=10_000)
    f_ref_n: float = Field(default=0.25, gt=0, le=100)
    f_k0_n: float = Field(default=0.02, ge=0, le=100)
    gamma: float = Field(default=0.33, ge=0, le=3)
    # Slow viscoelastic compliance in series with the fast spring: the "slower filament
    # extrusion system" that the paper's second derivative exists for. 0 disables it.
    slow_compliance_mm3_n: float = Field(default=0.06, ge=0, le=100)
    slow_tau_s: float = Field(default=1.0, gt=0, le=100)
    substeps: int = Field(default=2, ge=1, le=16)


class ActuatorConfig(_Section):
    """The filament drive as the plant sees it."""

    u_max_mm3_s: float = Field(default=12.0, gt=0, le=100)
    slew_mm3_s2: float = Field(default=5000.0, gt=0, le=1e6)
    delay_s: float = Field(default=0.005, ge=0, le=0.5)
    ripple_tooth_frac: float = Field(default=0.02, ge=0, le=0.5)
    ripple_tooth_mm: float = Field(default=0.92, gt=0, le=100)
    ripple_ecc_frac: float = Field(default=0.03, ge=0, le=0.5)
    ripple_ecc_mm: float = Field(default=23.0, gt=0, le=1000)


class SensorConfig(_Section):
    """The force sensor: delay, ADC filter, sample-and-hold, noise, drift, quantisation."""

    delay_s: float = Field(default=0.002, ge=0, le=0.5)
    adc_tau_s: float = Field(default=0.001, ge=0, le=1)
    # 0: the ADC converts at the control rate (no extra sample-and-hold).
    adc_rate_hz: float = Field(default=0.0, ge=0, le=100_000)
    noise_rms_n: float = Field(default=0.003, ge=0, le=10)
    drift_per_10s_n: float = Field(default=0.005, ge=0, le=10)
    lsb_n: float = Field(default=0.0001, ge=0, le=1)


class MotionConfig(_Section):
    """The tower (a hollow square contour printed layer after layer), or a G-code file."""

    side_mm: float = Field(default=30.0, gt=0, le=1000)
    speed_mm_s: float = Field(default=100.0, gt=0, le=1000)
    accel_mm_s2: float = Field(default=2000.0, gt=0, le=100_000)
    corner_speed_mm_s: float = Field(default=5.0, ge=0, le=1000)
    seam_dwell_s: float = Field(default=0.020, ge=0, le=10)
    # A G-code file to print instead of the tower (docs/gcode.md); "" prints the tower.
    # Its moves use accel_mm_s2 (until an M204) and take a 90° corner at corner_speed_mm_s.
    gcode: str = Field(default="", max_length=4096)

    _paths = field_validator("gcode")(_path_text)

    @model_validator(mode="after")
    def _corner_below_speed(self) -> Self:
        if self.corner_speed_mm_s >= self.speed_mm_s:
            raise ValueError(
                f"corner_speed_mm_s: must be below speed_mm_s ({self.speed_mm_s})"
                f" (got {self.corner_speed_mm_s})"
            )
        return self


class SimConfig(_Section):
    """The simulated printer behind the simulated HAL."""

    seed: int = Field(default=1, ge=0, le=2**32 - 1)
    windows: int = Field(default=60, ge=1, le=100_000)
    realtime: bool = False
    plant: PlantConfig = PlantConfig()
    actuator: ActuatorConfig = ActuatorConfig()
    sensor: SensorConfig = SensorConfig()
    motion: MotionConfig = MotionConfig()


class RunConfig(_Section):
    """Where a run's records go, and what `fcpd run` drives."""

    # Empty: $XDG_STATE_HOME/fcpd/runs (~/.local/state/fcpd/runs; /var/lib/fcpd/runs for
    # the service, whose unit sets XDG_STATE_HOME=/var/lib).
    out_dir: str = ""
    # `fcpd run`: "links" drives the printer through [links]; "simulated" runs the
    # simulated printer ([sim]) on the real clock, to try the service without hardware.
    hal: Literal["links", "simulated"] = "links"
    # Warm-start each print from the store's earlier prints with the same context
    # ([context]: material, nozzle, geometry, temperature within 5 °C) and source (a
    # printer learns from real prints only, a simulated run from simulated ones); false:
    # every print starts cold. `fcpd --simulate` asks with --transfer instead.
    transfer: bool = True
    # The restart interlock (docs/safety.md): after a fault nobody re-armed, or an exit
    # without a clean stop (a crash, a kill, a hang, a power cut), the next `fcpd run`
    # starts faulted and waits for `fcpd rearm`. Off only on a bench with nothing to harm.
    interlock: bool = True
    # Empty: $XDG_STATE_HOME/fcpd/interlock.json (/var/lib/fcpd/interlock.json for the
    # service). One file per daemon: a second daemon on the same file refuses to start.
    interlock_path: str = ""

    _paths = field_validator("out_dir", "interlock_path")(_path_text)


def _storable_text(v: str, info: ValidationInfo) -> str:
    # The store's own check of a text (PostgreSQL refuses NUL): accepted here, such a text
    # ran the whole print, and then no window of it could be stored (found by review).
    from fcpd.tuner.store import _check_text  # the standard library only, no GP stack

    try:
        _check_text(str(info.field_name), v)
    except ValueError as exc:
        raise ValueError(f"{exc}, which the trial store cannot keep") from None
    return v


class StoreConfig(_Section):
    """The trial store: every window of every print, for later prints to learn from."""

    enabled: bool = True
    # Empty: $XDG_STATE_HOME/fcpd/trials.sqlite (~/.local/state/fcpd/trials.sqlite).
    path: str = ""
    # A PostgreSQL URL (postgresql://user@host:port/db) instead of the SQLite file, for a
    # farm; its password is best in ~/.pgpass, $PGPASSFILE or $PGPASSWORD (docs/store.md).
    url: str = ""
    # Where windows wait while the database is unreachable. Empty:
    # $XDG_STATE_HOME/fcpd/trials-outbox.sqlite.
    outbox_path: str = ""
    # Empty: this machine's host name.
    printer_id: str = ""

    _printer_id_storable = field_validator("printer_id")(_storable_text)
    _paths = field_validator("path", "outbox_path")(_path_text)

    @model_validator(mode="after")
    def _one_backend(self) -> Self:
        if self.url and not self.url.startswith(("postgresql://", "postgres://")):
            raise ValueError(f"url: must be a PostgreSQL URL starting with postgresql://"
                             f" (got {self.url.split('://')[0]!r}://...)")
        if self.url and self.path:
            raise ValueError("path and url: set one, path for SQLite or url for PostgreSQL")
        if self.outbox_path and not self.url:
            raise ValueError("outbox_path: only used with url (PostgreSQL)")
        return self


class ContextConfig(_Section):
    """What decides whether an earlier print's trials are relevant to this one."""

    material: str = Field(default="LCP", min_length=1, max_length=100)
    nozzle_mm: float = Field(default=0.4, gt=0, le=10)
    temperature_c: float = Field(default=300.0, ge=0, le=600)
    geometry: str = Field(default="tower", min_length=1, max_length=GEOMETRY_MAX_CHARS)

    _texts_storable = field_validator("material", "geometry")(_storable_text)


class LogConfig(_Section):
    level: Literal["debug", "info", "warning", "error"] = "info"
    # auto: human-readable on a TTY, JSON lines otherwise (journald, pipes, CI).
    format: Literal["auto", "json", "console"] = "auto"


class GuardConfig(_Section):
    """The safety guard: limits and detectors; see docs/safety.md for every fault row."""

    # Absolute force the machine must never see (hot end, sensor range, filament buckling).
    # Crossing it, or being about to within lookahead_s, stops the feed and latches a fault.
    hard_limit_n: float = Field(default=2.5, gt=0.0, le=100.0)
    # The hard trip fires early by the force's rise over this time, so that the force that
    # is already on its way (sensor and drive delays, a few ms) stays under the limit.
    lookahead_s: float = Field(default=0.01, ge=0.0, le=1.0)
    # A sample beyond +-this multiple of hard_limit_n is no force the extruder can see (a
    # scale or frame error: a decoded -1e306 N): a sensor fault, not the gains'.
    sensor_range_factor: float = Field(default=10.0, gt=1.0, le=1e6)
    # The drive, melt and sensor delay before a new controller's commands show in the
    # force: an abort (or a hard-limit fault) this soon after a window opens judges its
    # predecessor, so it is not charged to the new gains, which run again.
    dead_time_s: float = Field(default=0.01, ge=0.0, le=1.0)
    # Soft limit, as a multiple of F_r: a controller that pushes the force past it loses
    # its window (aborted, capped cost) and the last good gains come back. Measured peak of
    # the paper's manual controller: 2.7 x F_r; of a good one: 1.5 x F_r.
    soft_limit_factor: float = Field(default=3.5, gt=1.0, le=100.0)
    # Oscillation: RMS of the force about its 50 ms mean over oscillation_window_s, as a
    # multiple of F_r. The worst in the paper's box measured 0.71 x F_r (a limit cycle of
    # Kp = 50); 0 disables the detector.
    oscillation_rms_factor: float = Field(default=1.0, ge=0.0, le=100.0)
    oscillation_window_s: float = Field(default=0.25, gt=0.0, le=5.0)
    # Sensor dropout: no sample for this many periods (plus half a period of jitter).
    dropout_periods: int = Field(default=3, ge=1, le=1000)
    # Frozen sensor: this many identical values in a row; 0 disables.
    frozen_samples: int = Field(default=50, ge=0, le=100_000)
    # Corrupt frames in a row from the sensor link before it counts as failed.
    bad_frames_in_row: int = Field(default=20, ge=1, le=100_000)
    # Missed cycles in one gap that count as a loop overrun burst.
    overrun_burst_cycles: int = Field(default=10, ge=2, le=100_000)
    # Motion state older than this means the PLC link is lost. The watchdog checks it at
    # least every 20 ms, so the feed stops within this + 20 ms: 0.18 s keeps that within
    # the design's 200 ms (0.2 s stopped it 210 ms after the last update; a review).
    motion_timeout_s: float = Field(default=0.18, gt=0.0, le=60.0)
    # Start armed (extrude as soon as the loop runs) or wait for `fcpd rearm`.
    arm_on_start: bool = True


class StatusConfig(_Section):
    """The local status and metrics endpoint (HTTP on loopback)."""

    enabled: bool = False
    host: str = Field(default="127.0.0.1", min_length=1, max_length=255)
    port: int = Field(default=8767, ge=0, le=65535)
    # "cookie": POST /rearm needs the secret the daemon writes at each start to a file
    # only its user and group can read (`fcpd rearm` reads it); "none": anyone who can
    # reach the port may re-arm. The reads (status, metrics) need nothing either way.
    rearm_auth: Literal["cookie", "none"] = "cookie"
    # Empty: $XDG_STATE_HOME/fcpd/status-<port>.cookie (/var/lib/fcpd/... for the
    # service).
    cookie_path: str = ""

    _paths = field_validator("cookie_path")(_path_text)


class FcpdConfig(_Section):
    """The whole daemon configuration, one TOML file."""

    control: ControlConfig = ControlConfig()
    window: WindowConfig = WindowConfig()
    tuner: TunerConfig = TunerConfig()
    guard: GuardConfig = GuardConfig()
    status: StatusConfig = StatusConfig()
    # The real hardware for `fcpd run` (docs/protocols.md, docs/ads.md); unused by
    # `fcpd --simulate`.
    links: LinksConfig = LinksConfig()
    sim: SimConfig = SimConfig()
    run: RunConfig = RunConfig()
    store: StoreConfig = StoreConfig()
    context: ContextConfig = ContextConfig()
    log: LogConfig = LogConfig()

    @property
    def first_controller(self) -> Literal["manual", "random", "relay"]:
        """``[tuner] initial`` as the daemon runs it: ``"auto"`` is ``"manual"`` when
        ``manual_gains`` are given or the window is too short for the relay to measure
        (``relay.skip_s`` ≥ ``duration_s``; then on ``relay.warmup_gains``), else
        ``"relay"``."""
        tuner = self.tuner
        if tuner.initial != "auto":
            return tuner.initial
        if tuner.manual_gains is not None or tuner.relay.skip_s >= self.window.duration_s:
            return "manual"
        return "relay"

    def resolved(self) -> FcpdConfig:
        """This config with ``[tuner] initial = "auto"`` made explicit: what the daemon
        runs and a run folder records. Without manual gains and too short a window for
        the relay, that is ``"manual"`` on ``relay.warmup_gains``, written out."""
        tuner = self.tuner
        if tuner.initial != "auto":
            return self
        update: dict[str, Any] = {"initial": self.first_controller}
        if tuner.manual_gains is None and update["initial"] == "manual":
            update["manual_gains"] = tuner.relay.warmup_gains.model_dump()
        return self.with_overrides({"tuner": update}, "[tuner] initial = \"auto\"")

    def sensor_rate_mismatch(self) -> str | None:
        """Why ``fcpd run`` would refuse ``[links.sensor] rate_hz`` (it must equal
        ``[control] rate_hz``: the sensor paces the loop), or None. Said by ``fcpd
        check-config`` as a note (fcpd --simulate does not use the links), and raised by
        the link HAL at start-up."""
        sensor = self.links.sensor
        rate_hz = self.control.rate_hz
        if sensor is None or abs(sensor.rate_hz - rate_hz) <= 1e-6 * rate_hz:
            return None
        return (f"[links.sensor] rate_hz ({sensor.rate_hz:g}) differs from [control]"
                f" rate_hz ({rate_hz:g}): the sensor paces the loop, they must match")

    def advisories(self) -> list[str]:
        """Valid settings that probably do not do what was meant, one sentence each.

        ``fcpd check-config`` prints them as notes and the daemon logs them at warning
        when it starts; neither refuses the file (short test prints use them on purpose).
        """
        notes = []
        scored_from_s = self.window.warmup_s + self.window.settle_s
        ramp_s = self.control.start_ramp_s
        if scored_from_s < ramp_s:
            # The first window's score then includes the ramp, which no gain set causes.
            notes.append(
                f"[window] warmup_s + settle_s = {scored_from_s:g} s is shorter than"
                f" [control] start_ramp_s = {ramp_s:g} s: the first window (and the first"
                " after a re-arm) is scored while the reference still ramps up, and its"
                " cost blames the gains for the ramp")
        warmup_s = self.window.warmup_s
        if self.first_controller == "relay" and warmup_s < ramp_s:
            # The relay swings around the feed level the warm-up found; before the ramp
            # is over it has none (0 s: no feed at all), and window 1 quietly ran the
            # warm-up gains instead (a review, 2026-12-21; skipped at 0, 0.2 and 0.5 s,
            # run at 1 s on the simulated printer).
            notes.append(
                f"[window] warmup_s = {warmup_s:g} s is shorter than [control]"
                f" start_ramp_s = {ramp_s:g} s: the relay autotune has no settled feed"
                " level to swing around, is skipped, and window 1 runs the warm-up gains")
        notes += self._serial_links_too_slow()
        return notes

    def _serial_links_too_slow(self) -> list[str]:
        # A serial line carries baud / 10 bytes/s each way (8N1). The agent answers every
        # FEED (and heartbeat) with a 31-byte STATUS and a binary sensor sends a 19-byte
        # frame per sample: at the default 115200 baud and 1 kHz neither fits, and the
        # backlog grew unseen (review 2026-12-21). Said, not refused: a USB CDC-ACM device
        # (/dev/ttyACM*, native-USB boards) ignores the baud rate and carries far more, and
        # a first version that refused it broke such configs. ASCII lines have no fixed
        # size, so they are not checked.
        links, notes = self.links, []
        checks: list[tuple[str, LinkConfig | None, int, float]] = []
        if links.stepper is not None:
            checks.append(("stepper", links.stepper, STATUS_FRAME_BYTES,
                           self.control.rate_hz + 1.0 / links.stepper.heartbeat_s))
        if links.sensor is not None and links.sensor.format == "binary":
            checks.append(("sensor", links.sensor, SENSOR_FRAME_BYTES, links.sensor.rate_hz))
        for name, link, frame_bytes, per_s in checks:
            url = link.parsed_url if link is not None else None
            need = frame_bytes * 10 * per_s
            if isinstance(url, SerialUrl) and need > url.baudrate:
                notes.append(
                    f"[links.{name}] url: baudrate={url.baudrate} carries {url.baudrate // 10}"
                    f" bytes/s, and {per_s:g} frames/s of {frame_bytes} bytes need"
                    f" {need:g} baud: on a UART the answers fall behind (the stepper then"
                    " disarms: answers arrive late); raise the baud rate (e.g. 921600), or"
                    " ignore this for a USB CDC-ACM device, which ignores it")
        return notes

    @model_validator(mode="after")
    def _relay_skip_inside_window(self) -> Self:
        skip_s = self.tuner.relay.skip_s
        if self.tuner.initial == "relay" and skip_s >= self.window.duration_s:
            raise ValueError(
                f"tuner.relay.skip_s: must be shorter than [window] duration_s"
                f" ({self.window.duration_s}), or the relay measures nothing (got {skip_s})"
            )
        return self

    @model_validator(mode="after")
    def _deadman_spans_feeds(self) -> Self:
        # One FEED goes out per control period; a dead-man shorter than two of them trips
        # the agent between ordinary FEEDs, and the service could never extrude (100 Hz
        # with the 5 ms default was accepted; found by review 2026-12-20).
        stepper = self.links.stepper
        period_ms = 1e3 / self.control.rate_hz
        if stepper is not None and stepper.deadman_ms < 2 * period_ms:
            raise ValueError(
                f"links.stepper.deadman_ms: must span at least two control periods,"
                f" {2 * period_ms:g} ms at [control] rate_hz = {self.control.rate_hz:g}, or"
                f" the agent stops the motor between FEEDs; 5 periods"
                f" ({math.ceil(5 * period_ms)} ms) is the rule (got {stepper.deadman_ms})")
        return self

    @model_validator(mode="after")
    def _warmup_inside_the_box(self) -> Self:
        # With initial = "random" the daemon still warms up, and recovers until a window
        # completes, on first_gains(): unchecked until 2026-12-21, so manual gains far
        # outside the box ran on the machine (found by review).
        if self.tuner.initial == "random":
            self.tuner._check_in_box(self.tuner.first_gains(), "tuner.")
        return self

    @model_validator(mode="after")
    def _soft_below_hard(self) -> Self:
        soft_n = self.guard.soft_limit_factor * self.control.reference_n
        if soft_n >= self.guard.hard_limit_n:
            # The reference is what a user changes (--reference 1.0), and the message named
            # only the hard limit they never set (a review, 2026-12-21): say what to change.
            top_n = self.guard.hard_limit_n / self.guard.soft_limit_factor
            raise ValueError(
                f"guard.hard_limit_n: must be above the soft limit, soft_limit_factor x"
                f" [control] reference_n = {soft_n:g} N (got {self.guard.hard_limit_n}):"
                f" with these limits the reference must stay below {top_n:.3g} N; for a"
                " larger one raise [guard] hard_limit_n (to what the hot end and the sensor"
                " safely take) or lower [guard] soft_limit_factor"
            )
        return self

    def with_overrides(
        self, overrides: dict[str, dict[str, Any]], source: str = "command line"
    ) -> FcpdConfig:
        """Return a re-validated copy with ``{section: {field: value}}`` replaced."""
        data = self.model_dump()
        for section, fields in overrides.items():
            data[section].update(fields)
        try:
            return FcpdConfig.model_validate(data, strict=True)
        except ValidationError as exc:
            raise ConfigError(_format_errors(source, exc)) from exc


class ConfigError(Exception):
    """A configuration file could not be read or is invalid; the message names the file,
    the section and the field of every problem."""


DEFAULT_CONFIG_NAME = "simulate.toml"


def _format_errors(source: str, err: ValidationError) -> str:
    """One line per problem: ``[section] field: what is wrong (got value)``."""
    lines = [f"{source}: {err.error_count()} error(s) in configuration"]
    for e in err.errors():
        loc = [str(p) for p in e["loc"]]
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "value_error":
            # A check across fields, raised by the section; its message starts "field: ".
            section_loc, (field, _, msg) = loc, msg.partition(": ")
            if section_loc and section_loc[-1] == field:  # a field's own check
                section_loc = section_loc[:-1]
            if not section_loc and "." in field:  # a check across sections names its own
                *section_loc, field = field.split(".")
        else:
            # A list element (bounds = [low, high]) is shown as field[i].
            while len(loc) > 1 and loc[-1].isdigit():
                loc = [*loc[:-2], f"{loc[-2]}[{loc[-1]}]"]
            section_loc, field = loc[:-1], loc[-1]
        section = ".".join(section_loc) or "top level"
        if e["type"] == "extra_forbidden":
            lines.append(f"  [{section}] {field}: unknown key (check the spelling)")
            continue
        value = e.get("input")
        quiet = isinstance(value, dict) or e["type"] == "value_error"
        shown = "" if quiet else f" (got {value!r})"
        lines.append(f"  [{section}] {field}: {msg}{shown}")
    return "\n".join(lines)


def parse_config(text: str, source: str) -> FcpdConfig:
    """Parse TOML text into a validated config; ``source`` names it in errors."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from exc
    try:
        # Strict: TOML has real booleans and numbers, so `frozen_samples = true` or `port =
        # "8767"` is a mistake to name, not a value to convert (lax mode read true as 1 and
        # faulted sensor_frozen at once, false as 0 and turned a detector off: a review,
        # 2026-12-21). An integer is still taken for a float. (The models themselves stay
        # lax for Python callers, who may pass a dict for a section.)
        return FcpdConfig.model_validate(raw, strict=True)
    except ValidationError as exc:
        raise ConfigError(_format_errors(source, exc)) from exc


# A config is a few KiB; past this a path names something else (a log, a device).
MAX_CONFIG_BYTES = 1 << 20


def load_config(path: str | Path) -> FcpdConfig:
    """Load and validate a TOML config file (a pipe too: ``--config <(...)``)."""
    p = Path(path)
    try:
        f = p.open("rb")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from exc
    with f:
        return read_config(f, str(p))


def read_config(f: BinaryIO, source: str) -> FcpdConfig:
    """Read, cap at MAX_CONFIG_BYTES and parse an open config file; ``source`` names it."""
    try:
        data = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{source}: cannot read: {exc.strerror}") from exc
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{source}: over {MAX_CONFIG_BYTES // 1024} KiB: is it a config"
                          " file?")
    return parse_config_bytes(data, source)


def parse_config_bytes(data: bytes, source: str) -> FcpdConfig:
    """:func:`parse_config` for the bytes of a file, which must be UTF-8."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{source}: not UTF-8 text (byte {exc.start}): is it a TOML"
                          " file?") from exc
    return parse_config(text, source)


def default_config_text() -> str:
    """The embedded ``configs/simulate.toml``, as shipped in the package."""
    packaged = resources.files("fcpd") / "_configs" / DEFAULT_CONFIG_NAME
    if packaged.is_file():
        return packaged.read_text(encoding="utf-8")
    # Editable installs and source checkouts read the file from the repository itself.
    repo_copy = Path(__file__).resolve().parent.parent / "configs" / DEFAULT_CONFIG_NAME
    return repo_copy.read_text(encoding="utf-8")


def load_default_config() -> FcpdConfig:
    """The embedded default configuration for ``fcpd --simulate``."""
    return parse_config(default_config_text(), f"<embedded {DEFAULT_CONFIG_NAME}>")


def dump_config(cfg: FcpdConfig) -> str:
    """Serialise a config back to TOML (what a run folder stores as ``config.toml``), with
    ``initial = "auto"`` resolved, so the file reruns the same first controller."""
    # TOML has no null: an unset optional section (a link not configured, manual gains
    # not given) is left out, which reads back as the same None.
    data = cfg.resolved().model_dump(mode="json", exclude_none=True)
    if cfg.tuner.integral_time_max_s is None:
        data["tuner"]["integral_time_max_s"] = 0.0  # None's TOML spelling (TunerConfig)
    return tomli_w.dumps(data)
