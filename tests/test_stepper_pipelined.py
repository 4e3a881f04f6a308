"""The stepper drive against an agent that answers every frame in order, some time after
it arrives: answers pipelined behind the FEEDs, as on serial or Wi-Fi at 1 kHz. One answer
that matched no frame (a duplicate, a stale one after a reconnect) used to empty the FIFO
of frames outstanding, and then every later answer missed too, for good: none took the
RESET, so a FAULT in an answer never disarmed, and round trips were no longer seen (found
by a review, 2026-12-21)."""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from fcpd.drivers.config import StepperLinkConfig
from fcpd.drivers.framing import FrameDecoder
from fcpd.drivers.messages import (
    AgentFault,
    AgentState,
    AgentStatus,
    FeedCommand,
    MsgType,
    encode_status,
    parse_feed,
)
from fcpd.drivers.stepper import StepperFeedDrive
from fcpd.hal.clock import MonotonicClock
from tests.linkkit import FAST, run, wait_for

AREA_MM2 = math.pi * (1.75 / 2) ** 2


class _PipelinedAgent:
    """A stand-in agent on loopback TCP: answers each FEED and HEARTBEAT ``delay_s``
    after it arrives (growing by ``growth`` s per s once set, up to ``max_delay_s``),
    in order, with the state the test sets, stamped when it answers."""

    def __init__(self) -> None:
        self.delay_s = 0.02
        self.growth, self.growth_t0, self.max_delay_s = 0.0, 0.0, 0.4
        self.state, self.faults = AgentState.STOPPED, AgentFault.NONE
        self.t0 = time.monotonic()
        self.writers: list[asyncio.StreamWriter] = []
        self.received: list[tuple[int, int, FeedCommand | None]] = []
        self.last: tuple[int, int] | None = None  # the last frame answered: SEQ, type
        self.on_connect: list[bytes] = []  # written 50 ms after the next connection
        self._n = 0

    def status(self, ack_seq: int, ack_type: int) -> bytes:
        self._n += 1
        uptime_ms = int((time.monotonic() - self.t0) * 1e3) + 1000
        return encode_status(self._n & 0xFF, AgentStatus(
            ack_seq, ack_type, self.state, self.faults, 20, 0.0, 0.0, 0, uptime_ms))

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
                     ) -> None:
        self.writers.append(writer)
        loop = asyncio.get_running_loop()
        for early in self.on_connect:
            loop.call_later(0.05, writer.write, early)
        self.on_connect = []
        writer.write(self.status(0, 0))
        decoder = FrameDecoder()

        def answer(seq: int, msg_type: int) -> None:
            if not writer.is_closing():
                self.last = (seq, msg_type)
                writer.write(self.status(seq, msg_type))

        while data := await reader.read(4096):
            for frame in decoder.feed(data):
                cmd = parse_feed(frame.payload) if frame.type == MsgType.FEED else None
                self.received.append((frame.seq, frame.type, cmd))
                delay_s = self.delay_s
                if self.growth:
                    delay_s = min(self.max_delay_s, delay_s + self.growth * (
                        time.monotonic() - self.growth_t0))
                loop.call_later(delay_s, answer, frame.seq, frame.type)

    async def start(self, ack_timeout_s: float = 0.25) -> StepperFeedDrive:
        self.server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        port = self.server.sockets[0].getsockname()[1]
        self.drive = StepperFeedDrive(StepperLinkConfig.model_validate(
            {"url": f"tcp://127.0.0.1:{port}", "steps_per_mm": 400.0, "deadman_ms": 20,
             "idle_timeout_s": 0, "heartbeat_s": 0.05, "ack_timeout_s": ack_timeout_s,
             **FAST}), MonotonicClock())
        self.drive.start()
        assert await self.drive.wait_ready(3.0)
        return self.drive

    async def close(self) -> None:
        await self.drive.close()
        self.server.close()
        await self.server.wait_closed()


async def _control(drive: StepperFeedDrive) -> None:
    while True:  # the control loop, about 1 kHz
        drive.send(AREA_MM2, 0.0)
        await asyncio.sleep(0.001)


async def _mismatch(agent: _PipelinedAgent, drive: StepperFeedDrive, trigger: str) -> None:
    """One answer that matches no frame outstanding."""
    assert agent.last is not None
    if trigger == "duplicate":  # a second answer to one frame
        agent.writers[-1].write(agent.status(*agent.last))
    else:
        # A serial bridge (ser2net) in front of a UART agent: the TCP connection drops,
        # the agent never hears of it, and the answer it was sending comes on the next.
        agent.on_connect = [agent.status((agent.last[0] + 1) & 0xFF, MsgType.FEED)]
        agent.writers[-1].transport.abort()
        await wait_for(lambda: drive.link.counters.reconnects_n == 1, 3.0, "the reconnect")
        await wait_for(lambda: drive.agent_answering, 3.0, "answers")


@pytest.mark.parametrize("trigger", ["duplicate", "stale_after_reconnect"])
def test_an_unmatched_answer_leaves_later_answers_matched(trigger: str) -> None:
    async def main() -> None:
        agent = _PipelinedAgent()
        drive = await agent.start()
        pc = asyncio.create_task(_control(drive))
        # Polled, not slept for: a slow CI host matched 89 in a fixed 0.3 s. The second
        # poll waits for more answers than the assertion below needs (0.9 n > 50).
        await wait_for(lambda: drive.counters.acks_matched_n > 100, 5.0, "100 matched")
        await _mismatch(agent, drive, trigger)
        await asyncio.sleep(0.1)
        matched_n, statuses_n = drive.counters.acks_matched_n, drive.counters.statuses_n
        await wait_for(lambda: drive.counters.statuses_n - statuses_n >= 100, 5.0,
                       "100 answers after the mismatch")
        assert drive.counters.acks_unmatched_n >= 1
        new_statuses_n = drive.counters.statuses_n - statuses_n
        assert drive.counters.acks_matched_n - matched_n >= 0.9 * new_statuses_n > 50
        # A re-arm whose fault persists (the backend fails through the RESET): every
        # answer says FAULT, and the drive must disarm again.
        agent.state, agent.faults = AgentState.FAULT, AgentFault.BACKEND
        await asyncio.sleep(0.1)
        drive.arm()
        await wait_for(lambda: not drive.armed, 1.0, "the persisting fault to disarm")
        assert drive.self_disarmed == "agent fault BACKEND"
        pc.cancel()
        await agent.close()

    run(main())


def test_a_queue_in_front_of_the_agent_is_seen_after_an_unmatched_answer() -> None:
    async def main() -> None:
        agent = _PipelinedAgent()
        agent.state = AgentState.RUNNING
        drive = await agent.start(ack_timeout_s=0.2)
        pc = asyncio.create_task(_control(drive))
        await asyncio.sleep(0.1)
        drive.arm()
        await asyncio.sleep(0.3)
        assert drive.armed, drive.self_disarmed
        await _mismatch(agent, drive, "duplicate")
        await asyncio.sleep(0.05)
        # Each FEED now reaches the agent later than the one before, up to 0.4 s; its
        # stamps stay fresh, so only the round trip can see the queue.
        agent.growth_t0, agent.growth = time.monotonic(), 0.5
        await wait_for(lambda: not drive.armed, 2.5, "the queue to disarm")
        assert drive.self_disarmed.startswith("the stepper agent's answers come")
        assert drive.counters.rtt_max_s > 0.2
        pc.cancel()
        await agent.close()

    run(main())


def test_frames_the_link_refused_are_not_waited_for() -> None:
    # Frames written while the link could not take them used to stay in the FIFO: at
    # 1 kHz a connect of more than 256 ms left more than 256 of them, and answers then
    # matched an entry 256 frames back, giving round trips of 256 ms and more.
    async def main() -> None:
        agent = _PipelinedAgent()
        drive = await agent.start()
        write = drive.link.write
        drive.link.write = lambda frame: False  # type: ignore[method-assign,assignment]
        for _ in range(300):
            drive.send(AREA_MM2, 0.0)
        assert len(drive._outstanding) == 0
        drive.link.write = write  # type: ignore[method-assign]
        pc = asyncio.create_task(_control(drive))
        await wait_for(lambda: drive.counters.acks_matched_n > 100, 5.0, "100 matched")
        assert drive.counters.rtt_max_s < 0.15, drive.counters.rtt_max_s
        pc.cancel()
        await agent.close()

    run(main())
