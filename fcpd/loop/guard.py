"""The safety guard: checks every sample, watches for samples that do not come, latches faults.

Two kinds of outcome (docs/safety.md has the full table):

* an **abort** ends the current window early because its controller misbehaves (soft force
  limit, oscillation). The loop reverts to the last good gains and the tuner is told the
  window with a capped cost. Nothing is latched: tuning goes on.
* a **fault** means the machine is not safe to extrude: hard force limit, sensor dropout,
  frozen sensor, corrupt frames, a lost link or PLC, a loop overrun burst, a crashed task.
  The feed goes to zero, the fault is latched and logged once, and extrusion resumes only
  after an explicit :meth:`Guard.rearm`, which is refused while the cause persists.

The per-sample checks are O(1) and allocation-free (they run on every control tick, in
whatever thread delivered the sample). The dropout check cannot run on a sample, since the
point is that none arrives: :meth:`Guard.poll` is called by a watchdog (a thread on real
time, the virtual clock on simulated time).
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from fcpd.config import GuardConfig
from fcpd.loop.pid import over_periods


class GuardState(StrEnum):
    DISARMED = "disarmed"  # waiting for a first arm or a re-arm; feed held at zero
    ARMED = "armed"  # controlling
    FAULTED = "faulted"  # a latched fault; feed held at zero until re-armed


class FaultKind(StrEnum):
    HARD_FORCE_LIMIT = "hard_force_limit"
    SENSOR_DROPOUT = "sensor_dropout"
    SENSOR_FROZEN = "sensor_frozen"
    SENSOR_BAD_FRAMES = "sensor_bad_frames"
    LINK_LOST = "link_lost"
    PLC_LOST = "plc_lost"
    LOOP_OVERRUN = "loop_overrun"
    TASK_CRASHED = "task_crashed"
    # fcpd run started after a fault nobody re-armed, or after no clean stop (fcpd/interlock.py)
    RESTART_INTERLOCK = "restart_interlock"


# Faults a controller caused: its window is told to the tuner as aborted (capped cost).
# Any other fault is not the gains' doing, so its window is kept as partial, unscored.
GAIN_FAULTS = frozenset({FaultKind.HARD_FORCE_LIMIT})


class AbortReason(StrEnum):
    SOFT_FORCE_LIMIT = "soft_force_limit"
    OSCILLATION = "oscillation"


@dataclass(frozen=True)
class Fault:
    """A latched fault and the state needed to understand it."""

    kind: FaultKind
    message: str
    t_s: float
    details: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"kind": str(self.kind), "message": self.message, "t_s": self.t_s,
                **self.details}


FaultListener = Callable[[Fault], None]

# Samples kept for the explanation of a fault.
HISTORY_N = 20
# The oscillation detector's running mean: force deviations from it are what oscillates.
OSC_MEAN_TAU_S = 0.05
# The hard trip's force-slope filter: long enough to tame sensor noise, short against the
# drive and sensor delays the look-ahead covers.
SLOPE_TAU_S = 0.005
# Armed with no sample yet: how long until that silence is a dropout.
FIRST_SAMPLE_TIMEOUT_S = 1.0


def _cause_kind(fault: Fault | None) -> str | None:
    """The kind of fault behind ``fault``: the one a restart interlock carries over from
    before the restart (``previous_fault``), else its own."""
    if fault is None:
        return None
    previous = fault.details.get("previous_fault")
    if fault.kind is FaultKind.RESTART_INTERLOCK and isinstance(previous, dict):
        return str(previous.get("kind"))
    return str(fault.kind)


class Guard:
    """Limits, detectors and the fault latch for one control loop.

    ``check_sample`` runs once per tick before the controller; ``poll`` runs from a
    watchdog. Both may be called from different threads; the latch is lock-protected and
    the first fault wins (later ones are counted, not logged again).
    """

    def __init__(
        self, cfg: GuardConfig, reference_n: float, period_s: float,
        on_fault: FaultListener | None = None,
    ) -> None:
        self.cfg = cfg
        self.reference_n = reference_n
        self.period_s = period_s
        self.on_fault = on_fault
        self.soft_limit_n = cfg.soft_limit_factor * reference_n
        self.state = GuardState.ARMED if cfg.arm_on_start else GuardState.DISARMED
        self.fault: Fault | None = None
        self.faults_n: dict[str, int] = {}
        self.aborts_n: dict[str, int] = {}
        self.history: deque[tuple[float, float]] = deque(maxlen=HISTORY_N)
        self.last_arrival_s: float | None = None
        self._lock = threading.Lock()
        self._dropout_s = (cfg.dropout_periods + 0.5) * period_s
        self._first_poll_s: float | None = None  # armed, before any sample: since when
        self._a_mean = 1.0 - math.exp(-period_s / OSC_MEAN_TAU_S)
        # The variance filter's time constant is half the window, so a clear oscillation
        # is flagged well within one window length.
        self._a_var = 1.0 - math.exp(-period_s / (0.5 * cfg.oscillation_window_s))
        self._a_slope = 1.0 - math.exp(-period_s / SLOPE_TAU_S)
        self._osc_var_limit = (cfg.oscillation_rms_factor * reference_n) ** 2
        self._reset_filters()

    def _reset_filters(self) -> None:
        self._mean: float | None = None
        self._var = 0.0
        self._smooth: float | None = None
        self.slope_n_s = 0.0
        self._last_seq: int | None = None
        self._last_force: float | None = None
        self._same_n = 0

    @property
    def armed(self) -> bool:
        return self.state is GuardState.ARMED

    # -- per sample ----------------------------------------------------------------------
    def check_sample(  # noqa: PLR0911 - one return per check reads best here
        self, now_s: float, seq: int, force_n: float, peak_n: float = -math.inf
    ) -> AbortReason | None:
        """Check one sample; return why the window must end early, if it must.

        ``peak_n``: the largest force of the samples this one superseded
        (``ForceSample.peak_n``); the force limits apply to it too. A hard violation
        latches a fault instead (see :attr:`state`).
        """
        if not math.isfinite(force_n):
            # Every comparison below is False for NaN: it would pass every limit and
            # poison the PID's filters. A driver should never hand one over. (Tripped only
            # while armed: a faulted guard counted one more fault per such sample, and
            # while not armed nothing runs on it.)
            if self.state is GuardState.ARMED:
                self.trip(FaultKind.SENSOR_BAD_FRAMES, now_s,
                          f"a non-finite force ({force_n}) reached the loop (sequence"
                          f" {seq}): check the sensor's scale and frame format")
            return None
        cfg = self.cfg
        range_n = cfg.sensor_range_factor * cfg.hard_limit_n
        absurd = force_n if abs(force_n) > range_n else peak_n if peak_n > range_n else None
        if absurd is not None:
            # Finite but absurd (an ASCII line reading -1e306): the PID's derivative made a
            # NaN command of one, and the look-ahead then blamed the gains with a hard-limit
            # fault at 0.3 N (a review, 2026-12-21). No extruder force is this large; a
            # superseded sample's peak counts too. Tripped only while armed, as above.
            if self.state is GuardState.ARMED:
                self.trip(FaultKind.SENSOR_BAD_FRAMES, now_s,
                          f"a force of {absurd:.4g} N reached the loop (sequence {seq}),"
                          f" beyond what the sensor can measure (±{range_n:g} N ="
                          " sensor_range_factor × hard_limit_n): check the sensor's scale"
                          " and frame format", force_n=absurd)
            return None
        self.last_arrival_s = now_s
        self.history.append((now_s, force_n))

        # Frozen: a counter that does not advance, or a value that does not change.
        frozen = False
        if self._last_seq is not None and seq <= self._last_seq:
            frozen = True
        elif cfg.frozen_samples and force_n == self._last_force:
            self._same_n += 1
            frozen = self._same_n >= cfg.frozen_samples - 1
        else:
            self._same_n = 0
        gap = 0 if self._last_seq is None else seq - self._last_seq - 1
        self._last_seq = max(seq, self._last_seq or seq)
        self._last_force = force_n
        if self.state is not GuardState.ARMED:
            return None
        if frozen:
            self.trip(FaultKind.SENSOR_FROZEN, now_s,
                      f"the force sensor repeats itself (sequence {seq}, value"
                      f" {force_n:.4f} N): check the sensor and its link")
            return None
        if gap >= cfg.overrun_burst_cycles:
            self.trip(FaultKind.LOOP_OVERRUN, now_s,
                      f"{gap} control cycles missed in one burst: the loop could not keep"
                      f" up (machine overloaded?), or the sensor's samples arrive in"
                      f" batches (a serial adapter's latency timer)", missed_cycles=gap)
            return None

        # The filters below advance by the periods this sample covers: a gap (samples the
        # loop missed, or a link that batches them) is time, as for the PID. Per sample,
        # a 9-period gap read a 5 N/s ramp as 45 N/s and latched the hard limit early.
        periods = gap + 1 if gap > 0 else 1
        a_slope = over_periods(self._a_slope, periods)
        a_mean = over_periods(self._a_mean, periods)
        a_var = over_periods(self._a_var, periods)

        # Hard limit, early by the rise the delays will still bring.
        smooth = self._smooth
        if smooth is None:
            smooth = force_n
        new_smooth = smooth + a_slope * (force_n - smooth)
        self.slope_n_s = (new_smooth - smooth) / (periods * self.period_s)
        self._smooth = new_smooth
        rising_n = max(0.0, self.slope_n_s) * cfg.lookahead_s
        if peak_n >= cfg.hard_limit_n:
            self.trip(FaultKind.HARD_FORCE_LIMIT, now_s,
                      f"force {peak_n:.3f} N reached the hard limit {cfg.hard_limit_n:g} N"
                      " (in a sample the loop took together with a newer one)",
                      force_n=peak_n, slope_n_s=self.slope_n_s)
            return None
        if force_n + rising_n >= cfg.hard_limit_n:
            self.trip(FaultKind.HARD_FORCE_LIMIT, now_s,
                      f"force {force_n:.3f} N (rising {self.slope_n_s:.1f} N/s) reached the"
                      f" hard limit {cfg.hard_limit_n:g} N", force_n=force_n,
                      slope_n_s=self.slope_n_s)
            return None

        # Oscillation: running variance of the force about its running mean.
        mean = self._mean if self._mean is not None else force_n
        mean += a_mean * (force_n - mean)
        self._mean = mean
        d = force_n - mean
        self._var += a_var * (d * d - self._var)

        if max(force_n, peak_n) > self.soft_limit_n:
            return self._abort(AbortReason.SOFT_FORCE_LIMIT)
        if cfg.oscillation_rms_factor > 0 and self._var > self._osc_var_limit:
            return self._abort(AbortReason.OSCILLATION)
        return None

    def new_controller(self) -> None:
        """A window opens on new gains: its oscillation detector starts clean, as after an
        abort, so a predecessor's oscillation is not charged to it (the variance carried
        across the swap, and a soft abort in a window's first milliseconds blamed the new
        gains; until 2026-12-20)."""
        self._var = 0.0

    def _abort(self, reason: AbortReason) -> AbortReason:
        # The next controller starts with a clean detector, not this one's oscillation.
        self._var = 0.0
        return reason

    @property
    def oscillation_rms_n(self) -> float:
        """The detector's current estimate of the oscillation RMS."""
        return math.sqrt(self._var)

    # -- from the watchdog ---------------------------------------------------------------
    def poll(
        self, now_s: float, *, motion_t_s: float | None = None, bad_frames_in_row: int = 0,
        links_down: tuple[str, ...] = (), frozen_in_row: int = 0,
    ) -> None:
        """Faults that show as something *not* happening: no sample, no motion update, a
        link down, a run of corrupt frames, or of frames that repeat the last sample's
        counter (``frozen_in_row``, which the driver drops)."""
        if self.state is not GuardState.ARMED:
            return
        last = self.last_arrival_s
        if last is None:
            # No sample yet: the silence counts from the first check while armed, with a
            # start-up allowance (a loop may take a moment to its first sample). A sensor
            # silent from the start was never a dropout (nothing is commanded then, but
            # `--simulate --inject dropout@0` ran for ever; found by review 2026-12-20).
            if self._first_poll_s is None:
                self._first_poll_s = now_s
            silent_s = now_s - self._first_poll_s
            silent = silent_s > max(self._dropout_s, FIRST_SAMPLE_TIMEOUT_S)
        else:
            silent_s = now_s - last
            silent = silent_s > self._dropout_s
        if silent and "sensor" in links_down:
            # No samples because the sensor's link is down: say so, not "dropout" (an
            # unplugged sensor was reported as a dropout, the link check coming second).
            self.trip(FaultKind.LINK_LOST, now_s,
                      "link lost: sensor; extrusion stays stopped until re-armed",
                      links=list(links_down), silent_s=silent_s)
        elif silent and bad_frames_in_row >= max(2, int(silent_s / self.period_s) // 2):
            # Frames arrive but none is sound: the check below needs bad_frames_in_row of
            # them, which at one frame a period comes only after the dropout deadline, so
            # a corrupt stream was always reported as a dropout (found by review). At
            # least half a frame per silent period: one corrupt frame before a cable
            # is cut is still a dropout.
            self.trip(FaultKind.SENSOR_BAD_FRAMES, now_s,
                      f"no sound force sample for {silent_s / self.period_s:.1f} periods:"
                      f" {bad_frames_in_row} corrupt sensor frames in a row; check the baud"
                      " rate, the cable and the frame format", silent_s=silent_s)
        elif silent and frozen_in_row >= max(2, int(silent_s / self.period_s) // 2):
            # Frames arrive, but each repeats the last sample's counter: the sensor has
            # stopped sampling. The driver drops them, so this was reported as a dropout
            # over the links, where the simulation's frozen counter was sensor_frozen (a
            # review, 2026-12-21). At least half a frame per silent period, as above.
            self.trip(FaultKind.SENSOR_FROZEN, now_s,
                      f"the force sensor repeats itself: no new sample for"
                      f" {silent_s / self.period_s:.1f} periods, {frozen_in_row} frames in a"
                      " row with the same counter; check the sensor (its ADC or firmware"
                      " has stopped sampling)", silent_s=silent_s)
        elif silent:
            self.trip(FaultKind.SENSOR_DROPOUT, now_s,
                      f"no force sample reached the loop for {silent_s / self.period_s:.1f}"
                      f" periods ({1e3 * silent_s:.1f} ms): check the sensor and its"
                      " link (or a stalled, overloaded machine)",
                      silent_s=silent_s)
        elif bad_frames_in_row >= self.cfg.bad_frames_in_row:
            self.trip(FaultKind.SENSOR_BAD_FRAMES, now_s,
                      f"{bad_frames_in_row} corrupt sensor frames in a row: check the"
                      " baud rate, the cable and the frame format")
        elif links_down:
            self.trip(FaultKind.LINK_LOST, now_s,
                      f"link lost: {', '.join(links_down)}; extrusion stays stopped until"
                      " re-armed", links=list(links_down))
        elif motion_t_s is not None and now_s - motion_t_s > self.cfg.motion_timeout_s:
            self.trip(FaultKind.PLC_LOST, now_s,
                      f"no motion state from the PLC for {1e3 * (now_s - motion_t_s):.0f} ms"
                      " (check the ADS route and the PLC)", stale_s=now_s - motion_t_s)

    # -- the latch -----------------------------------------------------------------------
    def trip(self, kind: FaultKind, t_s: float, message: str, **details: Any) -> bool:
        """Latch a fault; True if this call latched it (the first since the last re-arm)."""
        with self._lock:
            self.faults_n[kind] = self.faults_n.get(kind, 0) + 1
            if self.state is GuardState.FAULTED:
                return False
            # A C-level copy first: another thread's tick may append meanwhile, and
            # iterating the deque itself then raised, leaving the fault unlatched.
            details["last_forces_n"] = [round(f, 5) for _, f in tuple(self.history)]
            self.fault = Fault(kind, message, t_s, details)
            self.state = GuardState.FAULTED
        if self.on_fault is not None:
            self.on_fault(self.fault)
        return True

    def restore(self, fault: Fault) -> None:
        """Start latched with ``fault`` (the restart interlock), before the loop runs: no
        listener is told here; the daemon reports it when it starts."""
        with self._lock:
            self.faults_n[fault.kind] = self.faults_n.get(fault.kind, 0) + 1
            self.fault = fault
            self.state = GuardState.FAULTED

    def disarm(self) -> None:
        """Armed to disarmed, when the loop stops on purpose; a latched fault stays latched
        (under the latch's lock: a trip from another thread may be landing)."""
        with self._lock:
            if self.state is GuardState.ARMED:
                self.state = GuardState.DISARMED

    def rearm(  # noqa: PLR0911 - one return per reason to refuse reads best here
        self, now_s: float, *, motion_t_s: float | None = None, bad_frames_in_row: int = 0,
    ) -> str | None:
        """Arm again after a fault (or the first time). Returns None on success, or why not.

        Refused while armed already (a re-arm would restart the controller mid-print), and
        while a cause persists: samples must be arriving, the force must be under the soft
        limit and changing, the frames sound and the PLC's motion state fresh (the checks
        :meth:`poll` and :meth:`check_sample` would trip on at once).
        """
        with self._lock:
            if self.state is GuardState.ARMED:
                return "already armed: nothing to re-arm"
            last = self.last_arrival_s
            if last is None or now_s - last > self._dropout_s:
                return "no force samples are arriving"
            recent = [f for _, f in tuple(self.history)]
            if recent and max(recent) > self.soft_limit_n:
                return (f"the force ({max(recent):.3f} N) is above the soft limit"
                        f" {self.soft_limit_n:.3f} N")
            cfg = self.cfg
            # Only after a frozen fault: a sensor that reads exactly constant at rest (the
            # extruder stopped by another fault) must not bar the re-arm for good. A
            # restart carries the fault inside its restart_interlock: the same check (a
            # restart re-armed on a still frozen sensor, found by review 2026-12-20).
            frozen_fault = _cause_kind(self.fault) == FaultKind.SENSOR_FROZEN
            if frozen_fault and cfg.frozen_samples and self._same_n >= cfg.frozen_samples - 1:
                return (f"the force sensor still repeats one value ({self._last_force} N)")
            if bad_frames_in_row >= cfg.bad_frames_in_row:
                return f"the sensor still sends corrupt frames ({bad_frames_in_row} in a row)"
            if motion_t_s is not None and now_s - motion_t_s > cfg.motion_timeout_s:
                return (f"no motion state from the PLC for {1e3 * (now_s - motion_t_s):.0f}"
                        " ms")
            self._reset_filters()
            self.fault = None
            self.state = GuardState.ARMED
        return None
