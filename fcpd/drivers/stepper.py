"""The PC side of the stepper link: :class:`FeedDrive` over serial or TCP to ``fcpd-stepper``.

Every :meth:`send` becomes one FEED frame (docs/protocols.md): the volumetric command is
converted to a signed step rate, ``steps/s = q / (π d²/4) · steps_per_mm``, clamped to
``max_steps_s``, and written without blocking. A HEARTBEAT goes out every ``heartbeat_s``.
The agent answers every frame with a STATUS (an ack carrying the frame's SEQ), from which
the driver keeps the agent's state, faults and the command round-trip time.

Arming. The driver starts **disarmed**: FEED frames then carry rate 0 and no ENABLE flag,
so the motor cannot move. :meth:`arm` (the daemon's decision) enables it; the first frame
after an arm also carries RESET, which clears faults the agent had latched. The driver
disarms itself when the link drops and when the agent reports a latched fault (dead-man,
link lost, backend), and stays disarmed after the link returns: a returning link is only
reported (``link.reconnected``, listeners), never re-armed by itself.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import NamedTuple

import structlog

from fcpd.drivers.config import StepperLinkConfig
from fcpd.drivers.framing import FrameDecoder
from fcpd.drivers.link import Link, LinkEvent, LinkState
from fcpd.drivers.messages import (
    AgentState,
    AgentStatus,
    FeedCommand,
    FeedFlags,
    MsgType,
    encode_feed,
    encode_heartbeat,
    parse_status,
)
from fcpd.drivers.timemap import SensorClockMap
from fcpd.hal.clock import Clock
from fcpd.hal.interfaces import FeedDrive

log = structlog.get_logger("fcpd.links")


class StepperEventKind(StrEnum):
    LINK = "link"  # the link changed state (see ``link_state``)
    ARMED = "armed"
    DISARMED = "disarmed"
    AGENT_FAULT = "agent_fault"  # the agent latched a fault (see ``status``)
    AGENT_SILENT = "agent_silent"  # no status for ack_timeout_s


@dataclass(frozen=True, slots=True)
class StepperEvent:
    kind: StepperEventKind
    link_state: LinkState
    status: AgentStatus | None
    reason: str = ""


@dataclass(slots=True)
class StepperCounters:
    feeds_n: int = 0
    heartbeats_n: int = 0
    statuses_n: int = 0
    acks_matched_n: int = 0
    acks_unmatched_n: int = 0  # answers to no frame outstanding (duplicates, stale ones)
    unsolicited_n: int = 0
    bad_status_n: int = 0  # right CRC, wrong payload
    rtt_last_s: float = math.nan
    rtt_max_s: float = 0.0
    rtt_samples: list[float] = field(default_factory=list)  # bounded, newest last


# How fast the map of the agent's uptime may follow the two clocks drifting apart: 1 %.
# (The sensor's 500 ppm is the kernel's own slew limit, but chrony slews faster through
# tick adjustments, and a real backlog grows far faster than 1 %: at 1 kHz over 115200 baud,
# 1.7 s a second.) A slower rise of lateness is not seen.
AGENT_CLOCK_SLEW = 0.01
_RTT_KEEP_N = 4096
# Frames kept outstanding for matching answers: 16 s at 2 kHz, over any ack_timeout_s.
_OUTSTANDING_MAX_N = 32768


class _Sent(NamedTuple):
    """A frame written and not yet answered."""

    seq: int
    msg_type: int
    sent_s: float  # time.perf_counter() when written
    arm_n: int  # the arm it was written in (0 before the first)
    after_reset: bool  # written after a FEED that carried that arm's RESET


class StepperFeedDrive(FeedDrive):
    """The stepper agent behind a :class:`Link`; build it with
    :func:`fcpd.drivers.factory.open_feed_drive`."""

    def __init__(self, cfg: StepperLinkConfig, clock: Clock) -> None:
        self.cfg = cfg
        self.clock = clock
        area_mm2 = math.pi * (cfg.filament_diameter_mm / 2.0) ** 2
        sign = -1.0 if cfg.invert_direction else 1.0
        self.steps_per_mm3 = sign * cfg.steps_per_mm / area_mm2
        self.decoder = FrameDecoder()
        self.link = Link(cfg, self._on_bytes, name="stepper", clock=clock)
        self.link.on_connect(self.decoder.reset)
        self.link.add_listener(self._on_link)
        self.counters = StepperCounters()
        self.status: AgentStatus | None = None
        self.status_t_s = math.nan
        self._armed = False
        self._reset_pending = False
        # Why the drive disarmed itself while armed ("" if it has not since the last arm):
        # the guard must hear of it, or the loop would go on commanding a stopped motor.
        self.self_disarmed = ""
        self._seq = 0
        # The newest frame of each SEQ was written after a FEED that carried this arm's
        # RESET: an unsolicited STATUS naming it as the last frame received comes from an
        # agent that has taken the RESET, the link being ordered. (An answer is looked up
        # in the FIFO of frames outstanding instead, which the SEQ's wrap cannot alias.)
        self._after_reset: list[bool] = [False] * 256
        self._reset_sent = False  # a FEED with RESET has gone out since the arm
        self._arm_n = 0  # arms so far: an answer to a frame of an earlier arm is not this one's
        self._listeners: list[Callable[[StepperEvent], None]] = []
        self._heartbeat: asyncio.Task[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread = 0
        self._silent = False
        self._told_deadman_cap = False  # warned that the agent caps our dead-man
        # The agent's uptime mapped onto our clock, to see how late its answers arrive.
        self._agent_clock = SensorClockMap(AGENT_CLOCK_SLEW, follow_slow_clock=False)
        # Every frame written and not yet answered, oldest first: answers come in order, so
        # the first entry with the answered SEQ and type is the frame answered, however far
        # the 8-bit SEQ has wrapped since (matching by SEQ alone saw at most 256 frames).
        self._outstanding: collections.deque[_Sent] = collections.deque(
            maxlen=_OUTSTANDING_MAX_N)
        self._status_waiters: list[asyncio.Event] = []
        self.last_rate_steps_s = 0.0

    # -- FeedDrive ----------------------------------------------------------------------
    def send(self, q_mm3_s: float, t_s: float) -> None:
        """Command ``q_mm3_s``; never blocks. Callable from any thread (another thread's
        call is handed to the event loop)."""
        if self._loop is not None and threading.get_ident() != self._loop_thread:
            self._loop.call_soon_threadsafe(self._send_feed, q_mm3_s)
            return
        self._send_feed(q_mm3_s)

    def stop(self) -> None:
        """Zero feed with ENABLE cleared: the agent brings the motor to rest and waits, with
        its dead-man off (not a fault). The arming is kept: a later :meth:`send` runs the
        motor again. Any thread, like :meth:`send`."""
        if self._loop is not None and threading.get_ident() != self._loop_thread:
            self._loop.call_soon_threadsafe(self._write_feed, 0.0, FeedFlags(0))
            return
        self._write_feed(0.0, FeedFlags(0))

    async def close(self) -> None:
        """Stop the motor (best effort), then close the link."""
        if self.link.connected:
            self._write_feed(0.0, FeedFlags(0))
        if self._heartbeat is not None:
            self._heartbeat.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._heartbeat
            self._heartbeat = None
        await self.link.close()

    # -- arming -------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self._armed

    def arm(self) -> None:
        """Let feed commands move the motor; the next frame clears the agent's latched
        faults. Only the daemon calls this, after it has decided the printer is safe."""
        if not self.link.connected:
            raise RuntimeError("cannot arm the stepper: its link is not connected")
        self._armed = True
        self._arm_n += 1
        self._reset_pending = True
        self._reset_sent = False
        self._after_reset = [False] * 256  # nothing of an earlier arm counts
        self.self_disarmed = ""
        self._emit(StepperEventKind.ARMED, "armed")

    def disarm(self, reason: str = "requested") -> None:
        """Stop the motor and refuse to move it until :meth:`arm`."""
        was = self._armed
        self._armed = False
        self._reset_pending = False
        if self.link.connected:
            self._write_feed(0.0, FeedFlags(0))
        if was:
            log.warning("stepper disarmed", reason=reason)
            self._emit(StepperEventKind.DISARMED, reason)

    def add_listener(self, listener: Callable[[StepperEvent], None]) -> None:
        """Called on link changes, arm/disarm, agent faults and silence (loop thread)."""
        self._listeners.append(listener)

    @property
    def link_up(self) -> bool:
        """The guard's view (see :class:`FeedDrive`): False while the link is down or the
        agent is silent, and from the moment the drive disarmed itself (link loss, agent
        fault, silence) until the next :meth:`arm`, so the guard faults even when the
        link came back before it looked."""
        return self.link.connected and not self._silent and not self.self_disarmed

    @property
    def can_arm(self) -> bool:
        """Connected and the agent answering, whatever disarmed the drive before: a re-arm
        checked :attr:`link_up`, which stays False after the drive disarmed itself until
        the arm that the refused re-arm never made, so no re-arm could succeed."""
        return self.link.connected and self.agent_answering

    def link_status(self) -> dict[str, float | int | str | bool]:
        """The link's and the agent's state and counters as plain data."""
        lc, c, st = self.link.counters, self.counters, self.status
        return {
            "state": self.link.state.value, "url": str(self.link.url),
            "last_error": self.link.last_error, "armed": self._armed,
            "self_disarmed": self.self_disarmed, "agent_answering": self.agent_answering,
            "agent_state": st.state.name.lower() if st is not None else "unknown",
            "agent_faults": st.faults.describe() if st is not None else "",
            "connects": lc.connects_n, "reconnects": lc.reconnects_n, "losses": lc.losses_n,
            "tx_bytes": lc.tx_bytes_n, "tx_dropped": lc.tx_dropped_n,
            "feeds": c.feeds_n, "heartbeats": c.heartbeats_n, "acks": c.acks_matched_n,
            "acks_unmatched": c.acks_unmatched_n,
            "bad_status": c.bad_status_n,
            "ack_rtt_last_ms": c.rtt_last_s * 1e3, "ack_rtt_max_ms": c.rtt_max_s * 1e3,
            "rate_steps_s": self.last_rate_steps_s,
        }

    @property
    def agent_answering(self) -> bool:
        """A status arrived within ``ack_timeout_s``."""
        return not self._silent and self.status is not None

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> None:
        """Start the link and the heartbeat (connects in the background)."""
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        self.link.start()
        if self._heartbeat is None:
            self._heartbeat = asyncio.create_task(self._beat(), name="fcpd-stepper-heartbeat")

    async def wait_ready(self, timeout_s: float) -> bool:
        """Wait until connected and the agent has answered; False on timeout, or at once
        when the link has failed (a config error, or ``give_up_after_n`` reached)."""
        answered = asyncio.Event()

        if self.link.connected and self.agent_answering:
            return True
        self._status_waiters.append(answered)
        try:
            async with asyncio.timeout(timeout_s):
                await answered.wait()
        except TimeoutError:
            return False
        finally:
            self._status_waiters.remove(answered)
        return self.link.connected and self.agent_answering

    # -- internals ----------------------------------------------------------------------
    def _emit(self, kind: StepperEventKind, reason: str = "") -> None:
        event = StepperEvent(kind, self.link.state, self.status, reason)
        for listener in list(self._listeners):
            try:
                listener(event)
            except Exception:
                log.exception("stepper listener failed")

    def _send_feed(self, q_mm3_s: float) -> None:
        if not self._armed or not math.isfinite(q_mm3_s):
            self._write_feed(0.0, FeedFlags(0))
            return
        rate = q_mm3_s * self.steps_per_mm3
        limit = self.cfg.max_steps_s
        rate = min(max(rate, -limit), limit)
        flags = FeedFlags.ENABLE
        if self._reset_pending:
            # On every FEED until a STATUS answers one that carried it: one frame lost on
            # the way would otherwise leave the agent faulted and this drive armed.
            flags |= FeedFlags.RESET
        self._write_feed(rate, flags)

    def _write(self, msg_type: MsgType, encode: Callable[[int], bytes],
               carries_reset: bool = False) -> bool:
        """Write the frame ``encode(seq)`` under the next SEQ, and keep it outstanding with
        what an answer to it is matched against: its type, send time, arm, and whether it
        follows this arm's RESET (a RESET FEED counts as following itself). Only a frame the
        link took is kept, and only a RESET it took marks later frames: a refused write had
        marked them for an agent that never saw the RESET, and left an entry in the FIFO
        that no answer would ever match. (On the event loop only, like every write.)"""
        seq = self._seq = (self._seq + 1) & 0xFF
        after_reset = self._reset_pending and (self._reset_sent or carries_reset)
        sent_s = time.perf_counter()
        written = self.link.write(encode(seq))
        self._after_reset[seq] = written and after_reset
        if written:
            if carries_reset:
                self._reset_sent = True
            self._outstanding.append(_Sent(seq, msg_type, sent_s, self._arm_n, after_reset))
        return written

    def _write_feed(self, rate_steps_s: float, flags: FeedFlags) -> None:
        cmd = FeedCommand(rate_steps_s, self.cfg.deadman_ms, flags)
        self.last_rate_steps_s = rate_steps_s
        if self._write(MsgType.FEED, lambda seq: encode_feed(seq, cmd),
                       carries_reset=FeedFlags.RESET in flags):
            self.counters.feeds_n += 1

    def _write_heartbeat(self) -> None:
        uptime_ms = int(self.clock.now_s() * 1e3)
        if self._write(MsgType.HEARTBEAT, lambda seq: encode_heartbeat(seq, uptime_ms)):
            self.counters.heartbeats_n += 1

    async def _beat(self) -> None:
        cfg = self.cfg
        while True:
            await asyncio.sleep(cfg.heartbeat_s)
            if not self.link.connected:
                continue
            age = self.clock.now_s() - self.status_t_s
            silent = not age <= cfg.ack_timeout_s  # NaN (never heard) counts as silent
            if silent:
                # What it was sent meanwhile will not be answered: kept, the first answer
                # after more than 256 of them matched a frame 256·k older (a bogus round
                # trip). Forgotten at every beat while it is silent (before this beat's
                # heartbeat, whose answer may come), so fewer than heartbeat_s of frames
                # wait when it answers again.
                self._outstanding.clear()
            self._write_heartbeat()
            if silent and not self._silent:
                self._silent = True
                if self._armed:
                    self.self_disarmed = "the stepper agent stopped answering"
                    self.disarm(self.self_disarmed)
                self._emit(StepperEventKind.AGENT_SILENT,
                           f"no status for {cfg.ack_timeout_s} s")
            elif not silent:
                self._silent = False

    def _on_link(self, event: LinkEvent) -> None:
        if event.state is not LinkState.CONNECTED:
            if self._armed:
                self._armed = False
                self._reset_pending = False
                self.self_disarmed = f"link {event.state.value}"
                log.warning("stepper disarmed", reason=f"link {event.state.value}")
                self._emit(StepperEventKind.DISARMED, f"link {event.state.value}")
            self.status = None
            self._silent = False
            self.status_t_s = math.nan
            self._told_deadman_cap = False  # the next agent may be another one
            self._agent_clock.restart()
            self._outstanding.clear()
        if event.state is LinkState.FAILED:
            for waiter in self._status_waiters:  # no answer will come: wait_ready says so
                waiter.set()
        self._emit(StepperEventKind.LINK, event.error)

    def _on_bytes(self, data: bytes) -> None:
        statuses = []
        for frame in self.decoder.feed(data):
            if frame.type != MsgType.STATUS:
                continue
            st = parse_status(frame.payload)
            if st is None:
                self.counters.bad_status_n += 1
                continue
            statuses.append(st)
        # Lateness is judged on the newest STATUS of a read only, and only of a read that
        # emptied the port: after a stall of this event loop the older ones waited in our
        # own buffer, not on the link, and a serial transport hands that backlog over 1 kB
        # at a time, whose newest frame is as old as the stall. Full reads for longer than
        # ack_timeout_s are judged too: a backlog that never drains (this loop reading
        # slower than the agent answers) had never been judged at all.
        link = self.link
        judge = not link.last_read_full or link.full_reads_for_s > self.cfg.ack_timeout_s
        for i, st in enumerate(statuses):
            self._on_status(st, judge_late=judge and i == len(statuses) - 1)

    def _answered(self, st: AgentStatus, now_s: float) -> tuple[_Sent | None, float]:
        """The frame the answer ``st`` answers, taken from the FIFO of frames outstanding
        with the frames before it (lost, or answered by a STATUS that was), and its round
        trip. Not found (a second answer to one frame, a stale answer, an unknown type):
        None and 0, and the FIFO is left as it was. Emptying it on a miss made the answers
        to the frames still on their way miss too, each emptying it again: with round trips
        longer than the FEED period, no answer matched again, so none took the RESET, no
        FAULT in an answer disarmed, and round trips were no longer seen."""
        outstanding = self._outstanding
        for i, sent in enumerate(outstanding):
            if sent.seq == st.ack_seq and sent.msg_type == st.ack_type:
                for _ in range(i + 1):
                    outstanding.popleft()
                return sent, now_s - sent.sent_s
        self.counters.acks_unmatched_n += 1
        return None, 0.0

    def _on_status(self, st: AgentStatus, judge_late: bool = True) -> None:
        c = self.counters
        c.statuses_n += 1
        now = time.perf_counter()
        answered: _Sent | None = None
        round_trip_s = 0.0
        if st.ack_type == 0:
            c.unsolicited_n += 1
        else:
            answered, round_trip_s = self._answered(st, now)
        answers = answered is not None
        if answered is not None:
            # The round trip of the frame answered, however often the SEQ wrapped while it
            # waited (per-SEQ send times, as before, gave the newest frame's and read short).
            c.acks_matched_n += 1
            c.rtt_last_s = round_trip_s
            c.rtt_max_s = max(c.rtt_max_s, round_trip_s)
            c.rtt_samples.append(round_trip_s)
            if len(c.rtt_samples) > _RTT_KEEP_N:
                del c.rtt_samples[: _RTT_KEEP_N // 2]
        # An answer to a frame written after the RESET, or an unsolicited STATUS whose
        # last frame received was one: the agent has taken the RESET, so its state counts.
        # Unsolicited FAULTs matter most: with the STATUS answering the RESET lost, the
        # next RESET would clear a fault latched since, unseen (a dead-man trip after a
        # heartbeat, say).
        took_reset = (answered.after_reset and answered.arm_n == self._arm_n
                      if answered is not None
                      else st.ack_type == 0 and self._after_reset[st.ack_seq])
        previous = self.status
        arrival_s = self.clock.now_s()
        # How late the answers come, two ways. The way back: this STATUS's uptime stamp,
        # mapped onto our clock as the sensor's is (the least-delayed answers set the
        # offset; it follows clocks drifting apart up to AGENT_CLOCK_SLEW), says when it
        # was sent. Both ways: the round trip of the frame it answers, matched in the FIFO
        # of frames outstanding, which sees a queue in front of the agent too (the agent
        # stamps a FEED when it handles it).
        back_s = arrival_s - self._agent_clock.map(
            (st.uptime_ms * 1000) & 0xFFFFFFFF, arrival_s)
        late_s = max(back_s, round_trip_s)
        if judge_late and self._armed and late_s > self.cfg.ack_timeout_s:
            # Answers that arrive, but late: a path too slow for the traffic (at 1 kHz the
            # STATUS frames alone are 31 kB/s; 115200 baud carries 11.5). Silence was
            # judged by when the last STATUS arrived, so a 0.5 s backlog passed as live.
            self.self_disarmed = (f"the stepper agent's answers come {late_s * 1e3:.0f} ms"
                                  f" late (ack_timeout_s {self.cfg.ack_timeout_s:g} s): is the"
                                  " link fast enough for the control rate?")
            self.disarm(self.self_disarmed)
            self._emit(StepperEventKind.AGENT_SILENT, self.self_disarmed)
        if self._armed and previous is not None and _restarted(
                previous.uptime_ms, st.uptime_ms, arrival_s - self.status_t_s):
            # The agent restarted under a link that stayed up (a UART): the motor stopped
            # meanwhile while the PID went on integrating, and the fresh agent would obey
            # the next FEED without a RESET. A restart is a fault the operator re-arms.
            self.self_disarmed = (f"the stepper agent restarted (uptime {previous.uptime_ms}"
                                  f" ms, then {st.uptime_ms} ms)")
            self.disarm(self.self_disarmed)
            self._emit(StepperEventKind.AGENT_FAULT, self.self_disarmed)
        self.status = st
        self.status_t_s = arrival_s
        self._silent = False
        for waiter in self._status_waiters:
            waiter.set()
        if took_reset and self._armed:
            self._reset_pending = False  # the agent has taken a RESET: its state counts now
        if (self._armed and not self._reset_pending and answers
                and st.ack_type == MsgType.FEED and st.state is AgentState.RUNNING
                and st.deadman_ms < self.cfg.deadman_ms and not self._told_deadman_cap):
            # The agent keeps the last word on its dead-man; a cap under the FEED period
            # showed only as an endless "agent fault DEADMAN". Judged only once this arm's
            # RESET is taken and the agent runs: before, an answer still carried the
            # previous client's dead-man.
            self._told_deadman_cap = True
            log.warning("the stepper agent caps the dead-man below the one asked",
                        agent_deadman_ms=st.deadman_ms, deadman_ms=self.cfg.deadman_ms,
                        hint="raise the agent's --max-deadman-ms, or lower [links.stepper]"
                        " deadman_ms; it must span at least two control periods")
        faulted = st.state is AgentState.FAULT
        # Armed, any FAULT disarms: a new fault, or one that a re-arm's RESET did not clear
        # (its cause persists). Compared with the previous status alone, the latter went
        # unnoticed, the drive staying armed while the agent held the motor.
        disarms = faulted and self._armed and not self._reset_pending
        if disarms or (faulted and (previous is None or previous.state is not AgentState.FAULT)):
            log.error("stepper agent fault", faults=st.faults.describe(), state=st.state.name)
            if disarms:
                self.self_disarmed = f"agent fault {st.faults.describe()}"
                self.disarm(self.self_disarmed)
            self._emit(StepperEventKind.AGENT_FAULT, st.faults.describe())


def _restarted(before_ms: int, now_ms: int, elapsed_s: float) -> bool:
    """Whether an agent's u32 uptime going from ``before_ms`` to ``now_ms`` in
    ``elapsed_s`` of our time is a restart, not the wrap after 49.7 days: a wrap moves it
    forward (mod 2³²) by about the time elapsed. (Telling them apart by the size of the
    step back missed a restart after more than 24.8 days of uptime.)"""
    if now_ms >= before_ms:
        return False
    forward_ms = (now_ms - before_ms) % (1 << 32)
    return bool(forward_ms > elapsed_s * 1e3 + 1000.0)
