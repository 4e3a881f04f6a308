"""Fault injection for the simulated printer: the rows of docs/safety.md, on demand.

``fcpd --simulate --inject dropout@30`` makes the sensor fall silent 30 s (printer time)
into the print; ``--inject frozen@30+2`` repeats one sample for 2 s, ``plc@30`` freezes the
motion state (a lost PLC link), ``overrun@30`` makes the loop see a jump of sequence numbers,
as a loop that woke up late would. The wrappers sit between the simulated printer and the
daemon, so the daemon runs exactly the code it runs on a real machine.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from fcpd.hal.interfaces import ForceSensor, MotionMonitor
from fcpd.hal.types import ForceSample, MotionState
from fcpd.loop.guard import FIRST_SAMPLE_TIMEOUT_S

KINDS = ("dropout", "frozen", "plc", "overrun")
# Sequence numbers an injected overrun skips in one burst.
OVERRUN_BURST_N = 25

_SPEC = re.compile(r"^(?P<kind>[a-z]+)@(?P<at>\d+(\.\d*)?)(\+(?P<dur>\d+(\.\d*)?))?$")


class FaultSpecError(ValueError):
    """An ``--inject`` value that does not parse, or a fault that could never happen."""


@dataclass(frozen=True)
class InjectedFault:
    """``kind`` from ``at_s`` (printer time since the first sample) for ``duration_s``."""

    kind: str
    at_s: float
    duration_s: float = math.inf

    def active(self, t_s: float) -> bool:
        return self.at_s <= t_s < self.at_s + self.duration_s

    @property
    def spec(self) -> str:
        """The ``KIND@S[+D]`` text of this fault."""
        dur = f"+{self.duration_s:g}" if math.isfinite(self.duration_s) else ""
        return f"{self.kind}@{self.at_s:g}{dur}"

    @classmethod
    def parse(cls, text: str) -> InjectedFault:
        """Parse ``KIND@S[+D]``; raise :class:`FaultSpecError` for anything else, and for a
        zero duration (a fault active for no time never happens)."""
        m = _SPEC.match(text.strip())
        if m is None or m["kind"] not in KINDS:
            raise FaultSpecError(
                f"--inject {text!r}: expected KIND@SECONDS[+DURATION] with KIND one of"
                f" {', '.join(KINDS)} (e.g. dropout@30 or frozen@30+2)"
            )
        dur = float(m["dur"]) if m["dur"] else math.inf
        if dur == 0.0:
            raise FaultSpecError(
                f"--inject {text!r}: the duration must be > 0 s (a fault that lasts no"
                f" time never happens); leave +D out for one that lasts to the end")
        return cls(m["kind"], float(m["at"]), dur)


# The fault the guard latches for each injected kind.
GUARD_FAULT = {"dropout": "sensor_dropout", "frozen": "sensor_frozen", "plc": "plc_lost",
               "overrun": "loop_overrun"}


# How long after an injected fault's end the guard may still latch it: every detector
# latches while its fault is active (overrun at the jump, frozen at the repeated
# sequence number, dropout after 3.5 periods, plc after 0.2 s); this covers the
# watchdog's check interval only. (1.5 s, the first version, credited a short fault
# with a later one of its kind.)
SEEN_WITHIN_S = 0.05


def unseen(faults: Sequence[InjectedFault], latched: Sequence[tuple[str, float]],
           end_s: float | None) -> list[dict[str, str]]:
    """The injected faults the guard never latched, each with why, so a run meant to test
    the guard cannot pass by never testing it. ``latched``: the kind and time of each
    fault the run latched; ``end_s``: the print's last sample (None: no sample reached
    the loop); times in seconds from the first sample, as ``at_s``. An injection counts as
    seen only by a fault of its kind latched while it was active or within SEEN_WITHIN_S
    after (another injection of that kind, or the machine's own, is not it).

    A schedule cannot be judged before the run: real time's gain swaps and the guard's
    aborts lengthen a print, and a detector needs time after the fault starts; a first
    check of the start alone refused faults that did fire and let through ones that
    could not."""
    out = []
    for f in faults:
        until_s = f.at_s + f.duration_s + SEEN_WITHIN_S
        if any(kind == GUARD_FAULT[f.kind] and f.at_s <= t_s <= until_s
               for kind, t_s in latched):
            continue
        first = min(latched, key=lambda kt: kt[1]) if latched else None
        if first is not None and first[1] < f.at_s:
            why = f"the print ended on {first[0]} at {first[1]:.3f} s, before it started"
        elif f.kind == "overrun" and f.at_s <= 0:
            why = "a jump at the first sample is no gap: there is no sample before it"
        elif f.kind == "dropout" and f.at_s <= 0 and f.duration_s < FIRST_SAMPLE_TIMEOUT_S:
            why = (f"a sensor silent from the start is a dropout only after"
                   f" {FIRST_SAMPLE_TIMEOUT_S:g} s (the loop's start-up allowance)")
        elif end_s is None:
            why = "no force sample reached the loop"
        elif f.at_s >= end_s:
            why = f"it starts at {f.at_s:g} s; the print ended at {end_s:.3f} s"
        elif f.at_s + f.duration_s < end_s:
            why = (f"it was over at {f.at_s + f.duration_s:g} s, too short for the guard to"
                   " see")
        elif first is not None:
            why = (f"the print ended on {first[0]} at {first[1]:.3f} s,"
                   f" {first[1] - f.at_s:.3f} s after it started, before the guard saw it")
        else:
            why = (f"the print ended at {end_s:.3f} s, {end_s - f.at_s:.3f} s after it"
                   " started, before the guard saw it")
        out.append({"inject": f.spec, "why": why})
    return out


class FaultySensor(ForceSensor):
    """A sensor that misbehaves on schedule (dropout, frozen, overrun bursts)."""

    def __init__(self, inner: ForceSensor, faults: list[InjectedFault]) -> None:
        self.inner = inner
        self.faults = [f for f in faults if f.kind in ("dropout", "frozen", "overrun")]
        self.t0_s: float | None = None
        # The time of the first sample a fault withheld or spoilt (for tests and reports).
        self.onset_s: float | None = None
        self._frozen: ForceSample | None = None
        self._overran: set[InjectedFault] = set()
        self._seq_offset = 0

    @property
    def period_s(self) -> float:
        return self.inner.period_s

    def _filter(self, s: ForceSample) -> ForceSample | None:
        """The sample the daemon gets instead of ``s``: ``s``, a stale one, or none."""
        if self.t0_s is None:
            self.t0_s = s.t_s
        t = s.t_s - self.t0_s
        frozen = False
        for f in self.faults:
            if not f.active(t):
                continue
            if self.onset_s is None:
                self.onset_s = s.t_s
            if f.kind == "dropout":
                return None
            if f.kind == "frozen":
                frozen = True
            elif f.kind == "overrun" and f not in self._overran:
                # What a loop that woke up late sees: the newest sample, a run of sequence
                # numbers later (the samples in between were overtaken).
                self._overran.add(f)
                self._seq_offset += OVERRUN_BURST_N
        if frozen:
            if self._frozen is None:
                self._frozen = s
            return self._frozen
        self._frozen = None
        if self._seq_offset:
            s = dataclasses.replace(s, seq=s.seq + self._seq_offset)
        return s

    async def read(self) -> ForceSample:
        dropped = 0
        while True:
            s = self._filter(await self.inner.read())
            if s is not None:
                return s
            dropped += 1
            if dropped % 256 == 0:  # a long dropout on virtual time: let others run
                await asyncio.sleep(0)

    def push(self, callback: Callable[[ForceSample], None] | None) -> bool:
        if callback is None:
            return self.inner.push(None)

        def filtered(s: ForceSample) -> None:
            out = self._filter(s)
            if out is not None:
                callback(out)

        return self.inner.push(filtered)

    async def close(self) -> None:
        await self.inner.close()


class FaultyMotion(MotionMonitor):
    """A motion monitor whose state stops updating while a ``plc`` fault is active."""

    def __init__(self, inner: MotionMonitor, faults: list[InjectedFault],
                 t0: Callable[[], float | None]) -> None:
        self.inner = inner
        self.faults = [f for f in faults if f.kind == "plc"]
        self._t0 = t0
        self._last: MotionState | None = None

    def state(self) -> MotionState:
        s = self.inner.state()
        t0 = self._t0()
        if t0 is not None and self._last is not None and any(
            f.active(s.t_s - t0) for f in self.faults
        ):
            return self._last
        self._last = s
        return s
