"""The stepper agent: follows FEED commands, stops on its own when they stop.

Rules (docs/protocols.md, "Stepper link"):

* every valid FEED and HEARTBEAT frame is answered at once with a STATUS whose ``ack_seq``
  and ``ack_type`` name it; a state change the PC did not cause (a dead-man trip, a backend
  fault) is also sent unsolicited (``ack_type`` 0);
* a FEED with ENABLE runs the motor at its rate, clamped to ``max_rate_steps_s`` (flag
  RATE_LIMITED) and ramped at ``max_accel_steps_s2``; without ENABLE the motor ramps to rest
  (state STOPPED, no fault);
* **dead-man**: while running, each valid FEED sets a deadline ``min(deadman_ms of the
  command, max_deadman_ms)`` ahead; if it passes with no valid FEED, the motor stops at
  once (no ramp), DEADMAN is latched and the state is FAULT. Heartbeats do not feed it;
* the PC's link dropping while running also stops the motor at once (LINK_LOST); so does a
  backend fault (BACKEND) or a FEED with a non-finite rate or a zero dead-man
  (BAD_COMMAND). Latched faults hold the motor until a FEED carries RESET; BACKEND stays
  latched through a RESET while the backend still reports its problem.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from dataclasses import dataclass

import structlog

from fcpd.drivers.endpoint import PeerEndpoint
from fcpd.drivers.framing import Frame, FrameDecoder
from fcpd.drivers.messages import (
    LATCHED_FAULTS,
    AgentFault,
    AgentState,
    AgentStatus,
    FeedFlags,
    MsgType,
    encode_status,
    parse_feed,
    parse_heartbeat,
)
from fcpd.stepper_agent.backends import StepperBackend

log = structlog.get_logger("fcpd.stepper")


@dataclass(frozen=True, slots=True)
class AgentLimits:
    """What the agent will do whatever the PC asks."""

    max_rate_steps_s: float = 50_000.0
    # 1e6 steps/s² ≈ 2500 mm/s² of filament at 400 steps/mm.
    max_accel_steps_s2: float = 1_000_000.0
    # The PC's dead-man time is honoured up to this; a longer one is cut to it.
    max_deadman_ms: int = 50
    tick_s: float = 0.001  # ramp update period

    def __post_init__(self) -> None:
        if not (self.max_rate_steps_s > 0 and self.max_accel_steps_s2 > 0
                and 1 <= self.max_deadman_ms <= 65535 and 0 < self.tick_s <= 0.1):
            raise ValueError(f"invalid agent limits: {self}")


@dataclass(slots=True)
class AgentCounters:
    feeds_n: int = 0
    heartbeats_n: int = 0
    bad_commands_n: int = 0  # right CRC, wrong payload
    statuses_n: int = 0
    deadman_trips_n: int = 0
    peers_n: int = 0


class StepperAgent:
    """One endpoint, one backend. :meth:`start`, then the event loop runs it."""

    def __init__(self, endpoint: PeerEndpoint, backend: StepperBackend,
                 limits: AgentLimits | None = None) -> None:
        self.endpoint = endpoint
        self.backend = backend
        self.limits = limits or AgentLimits()
        self.decoder = FrameDecoder()
        self.counters = AgentCounters()
        self.state = AgentState.STOPPED
        self.faults = AgentFault.NONE
        self.target_steps_s = 0.0
        self.actual_steps_s = 0.0
        self.deadman_ms = self.limits.max_deadman_ms
        self._deadline_s = math.inf
        self.last_run_feed_s = math.nan  # agent time of the last FEED that ran the motor
        self.stopped_s = math.nan  # agent time of the last stop by a latched fault
        self._deadman_timer: asyncio.TimerHandle | None = None
        self._last_seq = 0
        self._seq = 0
        self._t_ramp_s = 0.0
        self._t0_s = 0.0
        self._ramp_task: asyncio.Task[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.tripped = asyncio.Event()  # set on every latched fault (tests, logs)
        endpoint.on_data = self._on_data
        endpoint.on_peer = self._on_peer

    # -- lifecycle ------------------------------------------------------------------------
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._t0_s = self._t_ramp_s = self._loop.time()
        self.backend.apply(0.0, self._t0_s)
        await self.endpoint.start()
        self._ramp_task = asyncio.create_task(self._ramp_forever(), name="fcpd-stepper-ramp")

    async def close(self) -> None:
        if self._ramp_task is not None:
            self._ramp_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._ramp_task
            self._ramp_task = None
        self._stop_now()
        if self._deadman_timer is not None:
            self._deadman_timer.cancel()
            self._deadman_timer = None
        await self.endpoint.close()
        self.backend.close()

    def _now(self) -> float:
        return self._loop.time() if self._loop is not None else time.monotonic()

    # -- incoming ------------------------------------------------------------------------
    def _on_data(self, data: bytes) -> None:
        for frame in self.decoder.feed(data):
            self._last_seq = frame.seq
            if frame.type == MsgType.FEED:
                self._on_feed(frame)
            elif frame.type == MsgType.HEARTBEAT:
                if parse_heartbeat(frame.payload) is None:
                    self.counters.bad_commands_n += 1
                    continue
                self.counters.heartbeats_n += 1
                self._send_status(frame.seq, frame.type)

    def _on_feed(self, frame: Frame) -> None:
        cmd = parse_feed(frame.payload)
        if cmd is None:
            self.counters.bad_commands_n += 1
            return
        self.counters.feeds_n += 1
        now = self._now()
        limits = self.limits
        if FeedFlags.RESET in cmd.flags and self.faults & LATCHED_FAULTS:
            # A backend that still reports its problem keeps BACKEND latched: clearing it
            # let this FEED's ENABLE reach the broken backend for one ramp step before it
            # re-latched (a generic pigpio error then sent one nonzero rate per RESET).
            problem = self.backend.fault()
            if problem is None:
                log.info("faults reset by the PC", faults=self.faults.describe())
                self.faults = AgentFault.NONE
                self.state = AgentState.STOPPED
            else:
                log.warning("reset refused: the backend still reports a fault",
                            faults=self.faults.describe(), problem=problem)
                self.faults = (self.faults & ~LATCHED_FAULTS) | AgentFault.BACKEND
                self.state = AgentState.FAULT
        if FeedFlags.ENABLE in cmd.flags and (
                not math.isfinite(cmd.rate_steps_s) or cmd.deadman_ms == 0):
            self._latch(AgentFault.BAD_COMMAND,
                        f"bad FEED: rate {cmd.rate_steps_s}, dead-man {cmd.deadman_ms} ms")
        elif self.faults & LATCHED_FAULTS:
            pass  # held until a RESET
        elif FeedFlags.ENABLE in cmd.flags:
            rate = cmd.rate_steps_s
            limited = abs(rate) > limits.max_rate_steps_s
            if limited:
                rate = math.copysign(limits.max_rate_steps_s, rate)
                self.faults |= AgentFault.RATE_LIMITED
            else:
                self.faults &= ~AgentFault.RATE_LIMITED
            self.target_steps_s = rate
            self.state = AgentState.RUNNING
            self.last_run_feed_s = now
            self.deadman_ms = min(cmd.deadman_ms, limits.max_deadman_ms)
            self._deadline_s = now + self.deadman_ms * 1e-3
            timer = self._deadman_timer
            # A FEED with a shorter dead-man than the timer pending moves the timer
            # earlier (it only ever moved later: 100 ms, then 5 ms, stopped after 100 ms).
            if self._loop is not None and (timer is None or timer.when() > self._deadline_s):
                if timer is not None:
                    timer.cancel()
                self._deadman_timer = self._loop.call_at(self._deadline_s, self._check_deadman)
        else:
            self.target_steps_s = 0.0
            self.state = AgentState.STOPPED
            self._deadline_s = math.inf
        self._ramp(now)
        self._send_status(frame.seq, frame.type)

    def _on_peer(self, connected: bool) -> None:
        if connected:
            self.counters.peers_n += 1
            log.info("PC connected", url=self.endpoint.url)
            return
        self.decoder.reset()
        if self.state is AgentState.RUNNING:
            self._latch(AgentFault.LINK_LOST, "the PC's link dropped while running")

    # -- safety ---------------------------------------------------------------------------
    def _check_deadman(self) -> None:
        self._deadman_timer = None
        if self.state is not AgentState.RUNNING:
            return
        now = self._now()
        if now >= self._deadline_s:
            self.counters.deadman_trips_n += 1
            self._latch(AgentFault.DEADMAN,
                        f"no valid FEED for {self.deadman_ms} ms while running")
        elif self._loop is not None:
            self._deadman_timer = self._loop.call_at(self._deadline_s, self._check_deadman)

    def _latch(self, fault: AgentFault, reason: str) -> None:
        self.faults |= fault
        self.state = AgentState.FAULT
        self._stop_now()
        # describe(): the name ("LINK_LOST"), as the other lines give it; str() of the flag
        # is its number in Python 3.11 (the log said "fault": "2"; a review).
        log.error("stepper stopped: fault latched", fault=fault.describe(), reason=reason)
        self.tripped.set()
        self._send_status(self._last_seq, 0)

    def _stop_now(self) -> None:
        self.stopped_s = self._now()
        self.target_steps_s = 0.0
        self.actual_steps_s = 0.0
        self._deadline_s = math.inf
        self.backend.apply(0.0, self._now())

    # -- motion ---------------------------------------------------------------------------
    def _ramp(self, now: float) -> None:
        dt = max(0.0, now - self._t_ramp_s)
        self._t_ramp_s = now
        target, actual = self.target_steps_s, self.actual_steps_s
        if actual != target:
            dv = self.limits.max_accel_steps_s2 * dt
            actual += min(max(target - actual, -dv), dv)
            self.actual_steps_s = actual
        # Every tick, changed or not: backends integrate position (and skip no-op writes).
        self.backend.apply(actual, now)
        problem = self.backend.fault()
        if problem is not None and not self.faults & AgentFault.BACKEND:
            self._latch(AgentFault.BACKEND, problem)

    async def _ramp_forever(self) -> None:
        tick = self.limits.tick_s
        while True:
            await asyncio.sleep(tick)
            self._ramp(self._now())

    # -- outgoing -------------------------------------------------------------------------
    def status(self, ack_seq: int, ack_type: int) -> AgentStatus:
        return AgentStatus(
            ack_seq=ack_seq, ack_type=ack_type, state=self.state, faults=self.faults,
            deadman_ms=self.deadman_ms, target_steps_s=self.target_steps_s,
            actual_steps_s=self.actual_steps_s,
            position_steps=self.backend.position_steps,
            uptime_ms=int((self._now() - self._t0_s) * 1e3),
        )

    def _send_status(self, ack_seq: int, ack_type: int) -> None:
        self._seq = (self._seq + 1) & 0xFF
        if self.endpoint.write(encode_status(self._seq, self.status(ack_seq, ack_type))):
            self.counters.statuses_n += 1
