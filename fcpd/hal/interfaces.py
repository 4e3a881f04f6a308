"""The three hardware interfaces the control loop depends on.

Drivers (real links in :mod:`fcpd.drivers`, the simulated printer in :mod:`fcpd.hal.sim`)
implement these. The control loop is the only caller of :meth:`FeedDrive.send`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

from fcpd.hal.types import ForceSample, MotionState


class SensorClosedError(Exception):
    """Raised by :meth:`ForceSensor.read` when the sensor will deliver no more samples."""


class ForceSensor(ABC):
    """A stream of force samples at the sensor's own sample rate.

    The sensor's sample clock paces the control loop: each sample is one control tick.
    """

    @property
    @abstractmethod
    def period_s(self) -> float:
        """Nominal sample period in seconds."""

    @abstractmethod
    async def read(self) -> ForceSample:
        """Wait for and return the newest sample. Raises :class:`SensorClosedError` at end.

        A sample that arrived while the loop was busy and was overtaken by a newer one is
        dropped, not queued: the gap in ``seq`` tells the loop it missed cycles.
        """

    def push(self, callback: Callable[[ForceSample], None] | None) -> bool:
        """Optionally deliver every sample by calling ``callback`` directly from the thread
        or I/O callback that produced it, skipping the hand-over to the event loop (the
        lowest-latency path). ``None`` unsubscribes. Returns False when the sensor does not
        support it (the default); the loop then uses :meth:`read`.
        """
        return False

    async def close(self) -> None:  # noqa: B027 - optional hook, nothing to do by default
        """Release the link; safe to call twice."""

    @property
    def bad_frames_in_row(self) -> int:
        """Corrupt frames received since the last good one (0 for a sensor without
        framing). The guard faults when this reaches ``[guard] bad_frames_in_row``."""
        return 0

    @property
    def frozen_in_row(self) -> int:
        """Frames received since the last new sample that repeated its counter (0 for a
        sensor without one): such frames are dropped, so the guard sees no sample, and
        names that silence ``sensor_frozen`` rather than a dropout."""
        return 0

    @property
    def link_up(self) -> bool:
        """False while the link to the device is down (the guard faults on it)."""
        return True


class FeedDrive(ABC):
    """The filament drive, commanded in volumetric flow.

    ``send`` is synchronous and must never block: a driver queues or writes the command
    (an asyncio transport's ``write`` is non-blocking) and returns, so the control loop can
    issue it on the same tick, from whatever callback delivered the sample.
    """

    @abstractmethod
    def send(self, q_mm3_s: float, t_s: float) -> None:
        """Command a feed of ``q_mm3_s`` (mm³/s of filament) as of monotonic time ``t_s``."""

    def stop(self) -> None:
        """Command zero feed. Safe to call at any time and more than once."""
        self.send(0.0, float("nan"))

    @property
    def link_up(self) -> bool:
        """False while the link to the drive is down (the guard faults on it)."""
        return True

    @property
    def can_arm(self) -> bool:
        """Whether :meth:`arm` would find the drive ready (a re-arm's check). Unlike
        :attr:`link_up` it ignores that the drive disarmed itself: the arm clears that."""
        return self.link_up

    def arm(self) -> None:  # noqa: B027 - optional hook, nothing to do by default
        """Allow motion again. Called by the daemon at start (when the guard starts armed)
        and on an explicit re-arm, never by a driver on its own: a drive that disarmed
        itself (link lost, dead-man) stays stopped until then."""


class MotionMonitor(ABC):
    """Follows the motion system; :meth:`state` never blocks."""

    @abstractmethod
    def state(self) -> MotionState:
        """The latest known motion state; its ``t_s`` says how fresh it is (the guard
        faults when it is older than ``[guard] motion_timeout_s``)."""

    @property
    def link_up(self) -> bool:
        """False while the link to the motion system is down (the guard faults on it)."""
        return True

    def signal_fault(self, active: bool) -> None:  # noqa: B027 - optional hook
        """Tell the motion system that fcpd faulted (True) or was re-armed (False), e.g.
        so a PLC can pause the print. May be called from any thread; never blocks."""
