"""The stepper link end to end over loopback TCP and a pty: the PC driver against the real
agent with the simulated stepper; dead-man, faults, arming, limits, fuzzing."""

from __future__ import annotations

import asyncio
import itertools
import math
import re
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from structlog.testing import capture_logs

from fcpd.drivers.config import StepperLinkConfig
from fcpd.drivers.endpoint import PeerEndpoint, PtyEndpoint, TcpServerEndpoint
from fcpd.drivers.framing import FrameDecoder
from fcpd.drivers.messages import (
    AgentFault,
    AgentState,
    AgentStatus,
    FeedCommand,
    FeedFlags,
    MsgType,
    encode_feed,
    encode_status,
    parse_feed,
)
from fcpd.drivers.stepper import StepperEvent, StepperEventKind, StepperFeedDrive
from fcpd.hal.clock import MonotonicClock
from fcpd.stepper_agent.agent import AgentLimits, StepperAgent
from fcpd.stepper_agent.backends import SimulatedStepper
from tests.linkkit import FAST, run, wait_for

AREA_MM2 = math.pi * (1.75 / 2) ** 2


async def _pair(endpoint: PeerEndpoint | None = None, limits: AgentLimits | None = None,
                **cfg: object) -> tuple[StepperAgent, SimulatedStepper, StepperFeedDrive]:
    ep = endpoint or TcpServerEndpoint("127.0.0.1", 0)
    motor = SimulatedStepper()
    agent = StepperAgent(ep, motor, limits or AgentLimits(max_deadman_ms=200))
    await agent.start()
    data: dict[str, object] = {"url": ep.url, "steps_per_mm": 400.0, "deadman_ms": 20,
                               "idle_timeout_s": 0, **FAST}
    data.update(cfg)
    drive = StepperFeedDrive(StepperLinkConfig.model_validate(data), MonotonicClock())
    drive.start()
    assert await drive.wait_ready(3.0)
    return agent, motor, drive


async def _keep_sending(drive: StepperFeedDrive, q_mm3_s: float) -> None:
    """The PC's control loop: one command every 2 ms."""
    while True:
        drive.send(q_mm3_s, 0.0)
        await asyncio.sleep(0.002)


def _carries_reset(frame: bytes) -> bool:
    """Whether ``frame`` is a FEED with the RESET flag."""
    (decoded,) = FrameDecoder().feed(frame)
    cmd = parse_feed(decoded.payload) if decoded.type == MsgType.FEED else None
    return cmd is not None and FeedFlags.RESET in cmd.flags


async def _close(agent: StepperAgent, drive: StepperFeedDrive) -> None:
    await drive.close()
    await agent.close()


def test_commands_are_acked_converted_and_run() -> None:
    async def main() -> None:
        agent, motor, drive = await _pair()
        drive.send(AREA_MM2, 0.0)  # 1 mm/s of filament, but not armed yet
        await wait_for(lambda: agent.counters.feeds_n >= 1)
        assert agent.state is AgentState.STOPPED and motor.rate_steps_s == 0.0
        drive.arm()
        pc = asyncio.create_task(_keep_sending(drive, AREA_MM2))
        await wait_for(lambda: motor.rate_steps_s == 400.0, what="the ramped rate")
        await wait_for(lambda: drive.counters.acks_matched_n >= 10)
        assert drive.status is not None and drive.status.state is AgentState.RUNNING
        assert drive.status.target_steps_s == 400.0
        assert 0 < drive.counters.rtt_last_s < 0.1
        assert drive.counters.acks_unmatched_n == 0
        assert drive.link._read_size_n == 256 * 1024  # asyncio's TCP transport
        pc.cancel()
        drive.stop()
        await wait_for(lambda: agent.state is AgentState.STOPPED and motor.rate_steps_s == 0,
                       what=f"stop {agent.state} {agent.faults} {motor.rate_steps_s}")
        assert agent.faults == AgentFault.NONE  # a stop is not a fault
        await _close(agent, drive)

    run(main())


def test_deadman_stops_the_motor_within_its_time_and_needs_a_rearm() -> None:
    async def main() -> None:
        agent, motor, drive = await _pair(deadman_ms=20)
        events: list[StepperEvent] = []
        drive.add_listener(events.append)
        drive.arm()
        pc = asyncio.create_task(_keep_sending(drive, 2 * AREA_MM2))
        await wait_for(lambda: motor.rate_steps_s == 800.0)
        pc.cancel()
        # The PC goes quiet (a hung daemon): only heartbeats, which do not feed the dead-man.
        await asyncio.wait_for(agent.tripped.wait(), 1.0)
        stop_after_s = agent.stopped_s - agent.last_run_feed_s
        assert 0.020 <= stop_after_s < 0.020 + 0.030
        assert motor.rate_steps_s == 0.0 and motor.history[-1][1] == 0.0
        assert agent.faults & AgentFault.DEADMAN and agent.state is AgentState.FAULT
        await wait_for(lambda: not drive.armed, what="the driver to disarm on the fault")
        assert any(e.kind is StepperEventKind.AGENT_FAULT for e in events)
        # Named, not numbered: the operator read "agent fault 1".
        assert drive.self_disarmed == "agent fault DEADMAN", drive.self_disarmed
        assert drive.link_status()["agent_faults"] == "DEADMAN"
        # Commands resume without a re-arm: the motor stays stopped.
        for _ in range(5):
            drive.send(2 * AREA_MM2, 0.0)
            await asyncio.sleep(0.002)
        assert motor.rate_steps_s == 0.0 and agent.state is AgentState.FAULT
        drive.arm()  # the daemon's decision: RESET, then ENABLE
        drive.send(2 * AREA_MM2, 0.0)
        await wait_for(lambda: agent.state is AgentState.RUNNING)
        assert agent.faults == AgentFault.NONE
        await _close(agent, drive)

    run(main())


def test_a_rearm_whose_fault_persists_disarms_again() -> None:
    # The agent re-latched the backend fault in the very FEED whose RESET cleared it and
    # never sent RUNNING; the drive compared with the previous status (FAULT) only, saw
    # no change and stayed armed, with link_up True, while the motor stood still.
    async def main() -> None:
        agent, motor, drive = await _pair(deadman_ms=50)
        events: list[StepperEvent] = []
        drive.add_listener(events.append)
        drive.arm()
        pc = asyncio.create_task(_keep_sending(drive, AREA_MM2))
        await wait_for(lambda: agent.state is AgentState.RUNNING)
        motor.fault_text = "driver overtemperature"  # and it stays hot
        await wait_for(lambda: not drive.armed, what="the first fault to disarm")
        stopped_at = len(motor.history)
        events.clear()
        drive.arm()
        await wait_for(lambda: not drive.armed, what="the persisting fault to disarm again")
        assert [e.kind for e in events] == [StepperEventKind.ARMED, StepperEventKind.DISARMED,
                                            StepperEventKind.AGENT_FAULT]
        assert not drive.link_up and "agent fault" in drive.self_disarmed
        assert motor.rate_steps_s == 0.0
        # The RESET did not clear BACKEND while the backend still reported it, so the
        # re-arm's ENABLE never reached the faulty backend (it had for one ramp step).
        assert [r for _t, r in motor.history[stopped_at:] if r != 0.0] == []
        assert agent.faults & AgentFault.BACKEND and agent.state is AgentState.FAULT
        pc.cancel()
        await _close(agent, drive)

    run(main())


def test_a_rearm_after_the_backend_recovers_runs_again() -> None:
    # The other side of keeping BACKEND through a RESET: once the backend no longer
    # reports its problem, the RESET clears the latch and the motor runs.
    async def main() -> None:
        agent, motor, drive = await _pair(deadman_ms=50)
        drive.arm()
        pc = asyncio.create_task(_keep_sending(drive, AREA_MM2))
        await wait_for(lambda: agent.state is AgentState.RUNNING)
        motor.fault_text = "driver overtemperature"
        await wait_for(lambda: not drive.armed, what="the fault to disarm")
        motor.fault_text = None  # it cooled down
        drive.arm()
        await wait_for(lambda: motor.rate_steps_s == 400.0, what="the motor to run again")
        assert drive.armed and agent.faults == AgentFault.NONE
        pc.cancel()
        await _close(agent, drive)

    run(main())


def test_a_lost_reset_frame_is_sent_again_with_the_next_feed() -> None:
    # RESET went out on one FEED only: lost on the way, the agent kept its fault while the
    # drive, seeing the FAULT status it had seen before the arm, stayed armed.
    async def main() -> None:
        agent, _motor, drive = await _pair(deadman_ms=20)
        drive.arm()
        pc = asyncio.create_task(_keep_sending(drive, AREA_MM2))
        await wait_for(lambda: agent.state is AgentState.RUNNING)
        pc.cancel()
        await asyncio.wait_for(agent.tripped.wait(), 1.0)  # a dead-man trip: latched
        await wait_for(lambda: not drive.armed)
        write = drive.link.write
        lost: list[bytes] = []

        def lose_the_first_reset(frame: bytes) -> bool:
            if not lost and _carries_reset(frame):
                lost.append(frame)
                return True  # "written", never delivered
            return write(frame)

        drive.link.write = lose_the_first_reset  # type: ignore[method-assign,assignment]
        drive.arm()
        pc = asyncio.create_task(_keep_sending(drive, AREA_MM2))
        await wait_for(lambda: agent.state is AgentState.RUNNING, 1.0, "the agent running")
        assert lost and drive.armed and agent.faults == AgentFault.NONE
        pc.cancel()
        await _close(agent, drive)

    run(main())


def _status(ack_seq: int, ack_type: int, state: AgentState,
            faults: AgentFault = AgentFault.NONE, uptime_ms: int = 0,
            deadman_ms: int = 20) -> AgentStatus:
    return AgentStatus(ack_seq, ack_type, state, faults, deadman_ms, 0.0, 0.0, 0, uptime_ms)


class _ScriptedAgent:
    """A stand-in agent on loopback TCP whose STATUS frames the test writes by hand, in
    the order it wants (``writer``); the FEEDs the drive sends arrive on ``feeds``."""

    def __init__(self, server: asyncio.Server, drive: StepperFeedDrive,
                 writer: asyncio.StreamWriter,
                 feeds: asyncio.Queue[tuple[int, FeedCommand]]) -> None:
        self.server, self.drive, self.writer, self.feeds = server, drive, writer, feeds
        self._t0 = time.monotonic()

    def uptime_ms(self) -> int:
        """An uptime stamp for a STATUS sent now: the agent's clock, running with ours."""
        return int((time.monotonic() - self._t0) * 1e3) + 1000

    @classmethod
    async def start(cls, ack_timeout_s: float = 5.0, heartbeat_s: float = 1.0
                    ) -> _ScriptedAgent:
        feeds: asyncio.Queue[tuple[int, FeedCommand]] = asyncio.Queue()
        writers: list[asyncio.StreamWriter] = []

        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            writers.append(writer)
            writer.write(encode_status(0, _status(0, 0, AgentState.STOPPED)))
            decoder = FrameDecoder()
            while data := await reader.read(4096):
                for frame in decoder.feed(data):
                    cmd = parse_feed(frame.payload) if frame.type == MsgType.FEED else None
                    if cmd is not None:
                        feeds.put_nowait((frame.seq, cmd))

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        # Slow heartbeats: the test's FEEDs are the only frames in the script.
        drive = StepperFeedDrive(StepperLinkConfig.model_validate(
            {"url": f"tcp://127.0.0.1:{port}", "steps_per_mm": 400.0, "deadman_ms": 20,
             "idle_timeout_s": 0, "heartbeat_s": heartbeat_s, "ack_timeout_s": ack_timeout_s,
             **FAST}),
            MonotonicClock())
        drive.start()
        assert await drive.wait_ready(3.0)
        (writer,) = writers
        return cls(server, drive, writer, feeds)

    async def arm(self) -> int:
        """Arm the drive and let it send one FEED: that FEED carries RESET; its SEQ."""
        self.drive.arm()
        self.drive.send(AREA_MM2, 0.0)
        seq, cmd = await asyncio.wait_for(self.feeds.get(), 1.0)
        assert FeedFlags.RESET in cmd.flags
        return seq

    async def arm_answered(self) -> int:
        """:meth:`arm`, and the agent answers that RESET FEED at once, RUNNING; its SEQ."""
        seq = await self.arm()
        self.writer.write(encode_status(1, _status(seq, MsgType.FEED, AgentState.RUNNING,
                                                   uptime_ms=self.uptime_ms())))
        await wait_for(lambda: self.drive.counters.acks_matched_n >= 1,
                       what="the arm's answer")
        return seq

    async def close(self) -> None:
        await self.drive.close()
        self.server.close()
        await self.server.wait_closed()


def test_a_fault_latched_after_a_reset_is_seen_though_the_reset_answer_is_lost() -> None:
    # While RESET repeats after an arm, a FAULT counted only once a STATUS had answered a
    # RESET. With that STATUS lost (a corrupt frame on serial), the agent's unsolicited
    # FAULT for a fault latched just after the RESET was ignored, the next FEED's RESET
    # cleared it, and the drive never heard of it. A scripted agent on loopback TCP
    # plays exactly that order.
    async def main() -> None:
        sa = await _ScriptedAgent.start()
        drive, w, feeds = sa.drive, sa.writer, sa.feeds
        seq1 = await sa.arm()
        # The agent clears, runs, answers seq1 (that STATUS is lost), then its backend
        # fails: the unsolicited FAULT names seq1, the last frame it received.
        w.write(encode_status(1, _status(seq1, 0, AgentState.FAULT, AgentFault.BACKEND)))
        await wait_for(lambda: drive.status is not None
                       and drive.status.state is AgentState.FAULT, what="the FAULT status")
        drive.send(AREA_MM2, 0.0)  # a later FEED's RESET clears it, and the agent runs
        seq2, _cmd2 = await asyncio.wait_for(feeds.get(), 1.0)
        w.write(encode_status(2, _status(seq2, MsgType.FEED, AgentState.RUNNING)))
        await wait_for(lambda: drive.status is not None
                       and drive.status.state is AgentState.RUNNING, what="RUNNING")
        assert not drive.armed, "the fault latched after the RESET went unseen"
        assert "agent fault" in drive.self_disarmed
        await sa.close()

    run(main())


@pytest.mark.parametrize("between", ["heartbeat", "stop"])
def test_a_fault_named_after_a_later_frame_than_the_reset_is_seen_too(between: str) -> None:
    # The same lost answer, but the agent's last frame before the fault was a HEARTBEAT
    # (the control thread stalled past the dead-man while the event loop beat) or a stop
    # FEED, neither carrying RESET: the rule looked at RESET FEEDs only and missed it.
    async def main() -> None:
        sa = await _ScriptedAgent.start()
        drive, w, feeds = sa.drive, sa.writer, sa.feeds
        await sa.arm()  # the answer to that RESET FEED is lost
        if between == "heartbeat":
            drive._write_heartbeat()  # the heartbeat task's frame, sent at once
            last = drive._seq
        else:
            drive.stop()
            last, cmd = await asyncio.wait_for(feeds.get(), 1.0)
            assert FeedFlags.RESET not in cmd.flags
        w.write(encode_status(1, _status(last, 0, AgentState.FAULT, AgentFault.DEADMAN)))
        await wait_for(lambda: not drive.armed, what="the new fault to disarm")
        assert "agent fault" in drive.self_disarmed
        await sa.close()

    run(main())


def test_a_fault_from_before_the_reset_does_not_disarm() -> None:
    # The other side of the rule: an unsolicited FAULT naming a frame sent before the arm
    # (no RESET on it) is the old fault, which the RESET on its way clears.
    async def main() -> None:
        sa = await _ScriptedAgent.start()
        drive, w, feeds = sa.drive, sa.writer, sa.feeds
        drive.send(0.0, 0.0)  # disarmed: no ENABLE, no RESET
        seq0, cmd0 = await asyncio.wait_for(feeds.get(), 1.0)
        assert cmd0.flags == FeedFlags(0)
        seq1 = await sa.arm()
        w.write(encode_status(1, _status(seq0, 0, AgentState.FAULT, AgentFault.DEADMAN)))
        w.write(encode_status(2, _status(seq1, MsgType.FEED, AgentState.RUNNING)))
        await wait_for(lambda: drive.status is not None
                       and drive.status.state is AgentState.RUNNING, what="RUNNING")
        assert drive.armed
        await sa.close()

    run(main())


def test_an_old_fault_answered_after_the_seq_wrapped_does_not_disarm() -> None:
    # The same rule across the 8-bit SEQ's wrap: the answer to a frame sent before the arm
    # arrives after 256 more, the last of which, written after the RESET, reused its SEQ.
    # Looked up by SEQ, the answer seemed to come from an agent that had taken the RESET,
    # and its old FAULT disarmed the drive; the FIFO of frames outstanding finds the frame.
    async def main() -> None:
        sa = await _ScriptedAgent.start()
        drive, w, feeds = sa.drive, sa.writer, sa.feeds
        drive.send(0.0, 0.0)  # disarmed: no ENABLE, no RESET
        seq0, _cmd0 = await asyncio.wait_for(feeds.get(), 1.0)
        reset_seq = await sa.arm()
        while drive._seq != seq0:  # the SEQ comes round to seq0 again, after the RESET
            drive.send(AREA_MM2, 0.0)
            await asyncio.wait_for(feeds.get(), 1.0)
        w.write(encode_status(1, _status(seq0, MsgType.FEED, AgentState.FAULT,
                                         AgentFault.DEADMAN, uptime_ms=sa.uptime_ms())))
        w.write(encode_status(2, _status(reset_seq, MsgType.FEED, AgentState.RUNNING,
                                         uptime_ms=sa.uptime_ms())))
        await wait_for(lambda: drive.status is not None
                       and drive.status.state is AgentState.RUNNING, what="RUNNING")
        assert drive.armed, drive.self_disarmed
        await sa.close()

    run(main())


@pytest.mark.parametrize("before_ms", [60_000, 25 * 86_400_000, (1 << 32) - 10])
def test_an_agent_restart_under_a_live_link_disarms(before_ms: int) -> None:
    # On a UART the link stays up while the agent restarts: the motor stopped meanwhile,
    # the PID went on integrating, and the fresh agent (no fault latched) obeyed the next
    # FEED without a RESET. Its uptime going back tells; the u32 wrap does not.
    async def main() -> None:
        sa = await _ScriptedAgent.start()
        drive, w = sa.drive, sa.writer
        seq1 = await sa.arm()
        w.write(encode_status(1, _status(seq1, MsgType.FEED, AgentState.RUNNING,
                                         uptime_ms=before_ms)))
        await wait_for(lambda: drive.status is not None
                       and drive.status.uptime_ms == before_ms, what="the first status")
        w.write(encode_status(2, _status(0, 0, AgentState.STOPPED, uptime_ms=5)))
        await wait_for(lambda: drive.status is not None and drive.status.uptime_ms == 5,
                       what="the fresh agent's status")
        if before_ms != (1 << 32) - 10:  # after 25 days too (taken for the wrap before)
            assert not drive.armed
            assert drive.self_disarmed == (f"the stepper agent restarted (uptime {before_ms}"
                                           " ms, then 5 ms)")
        else:
            assert drive.armed  # 49.7 days of uptime wrapped
        await sa.close()

    run(main())


def test_an_agent_that_caps_the_deadman_below_the_one_asked_is_named() -> None:
    # The agent's --max-deadman-ms has the last word; under the FEED period it showed only
    # as endless "agent fault DEADMAN".
    async def main() -> None:
        sa = await _ScriptedAgent.start()
        drive, w = sa.drive, sa.writer
        with capture_logs() as logs:
            seq1 = await sa.arm()
            w.write(encode_status(1, _status(seq1, MsgType.FEED, AgentState.RUNNING)))
            drive.send(AREA_MM2, 0.0)
            seq2, _ = await asyncio.wait_for(sa.feeds.get(), 1.0)
            w.write(encode_status(2, _status(seq2, MsgType.FEED, AgentState.RUNNING,
                                             deadman_ms=1)))
            drive.send(AREA_MM2, 0.0)
            seq3, _ = await asyncio.wait_for(sa.feeds.get(), 1.0)
            w.write(encode_status(3, _status(seq3, MsgType.FEED, AgentState.RUNNING,
                                             deadman_ms=1)))
            await wait_for(lambda: drive.counters.statuses_n >= 4, what="the statuses")
        capped = [e for e in logs if e["event"].startswith("the stepper agent caps")]
        assert len(capped) == 1  # once per connection
        assert (capped[0]["agent_deadman_ms"], capped[0]["deadman_ms"]) == (1, 20)
        await sa.close()

    run(main())


def test_no_deadman_cap_is_reported_from_a_previous_clients_setting() -> None:
    # Answers to the stop FEEDs before this arm carry the previous client's dead-man (the
    # agent takes a new one only from an ENABLE FEED): a first version warned of a cap
    # against an agent that had none (review of the fix).
    async def main() -> None:
        agent, _motor, first = await _pair(deadman_ms=20)
        first.arm()
        sending = asyncio.create_task(_keep_sending(first, 1.0))
        await wait_for(lambda: agent.state is AgentState.RUNNING, 1.0, "the first client")
        sending.cancel()
        await first.close()
        second = StepperFeedDrive(StepperLinkConfig.model_validate(
            {"url": agent.endpoint.url, "steps_per_mm": 400.0, "deadman_ms": 40,
             "idle_timeout_s": 0, **FAST}), MonotonicClock())
        with capture_logs() as logs:
            second.start()
            assert await second.wait_ready(3.0)
            for _ in range(20):  # stop FEEDs, disarmed
                second.send(0.0, 0.0)
                await asyncio.sleep(0.002)
            second.arm()
            sending = asyncio.create_task(_keep_sending(second, 1.0))
            await wait_for(lambda: agent.state is AgentState.RUNNING and agent.deadman_ms == 40,
                           1.0, "the second client running")
            await asyncio.sleep(0.05)
            sending.cancel()
        assert not [e for e in logs if e["event"].startswith("the stepper agent caps")]
        await _close(agent, second)

    run(main())


@pytest.mark.parametrize("feeds_n", [1, 600])
def test_late_answers_disarm_like_silence(feeds_n: int) -> None:
    # A link too slow for the traffic: STATUS frames keep arriving, but each was sent long
    # before. Silence was judged by when the last STATUS arrived, so a 0.5 s backlog passed
    # as a live link. The lateness is read from the agent's uptime stamp, not from round
    # trips: with 600 FEEDs the 8-bit SEQ wraps, and a round trip matched the late answer
    # to a newer frame that had reused its SEQ (a review found the first version blind at
    # 1 kHz, the very case it was for).
    async def main() -> None:
        sa = await _ScriptedAgent.start(ack_timeout_s=0.2, heartbeat_s=0.1)
        drive, w = sa.drive, sa.writer
        uptime_ms = sa.uptime_ms
        seq = await sa.arm()
        for i in range(6):  # fresh answers: on time, and the drive not silent
            w.write(encode_status(10 + i, _status(seq, MsgType.FEED, AgentState.RUNNING,
                                                  uptime_ms=uptime_ms())))
            await asyncio.sleep(0.05)
        for k in range(feeds_n - 1):  # the SEQ wraps
            drive.send(AREA_MM2, 0.0)
            seq, _cmd = await asyncio.wait_for(sa.feeds.get(), 1.0)
            if k % 50 == 49:  # fresh news meanwhile: on a loaded host 600 sends outlast
                w.write(encode_status(30, _status(  # ack_timeout_s, and silence disarmed
                    seq, 0, AgentState.RUNNING, uptime_ms=uptime_ms())))
        assert drive.armed, drive.self_disarmed
        # From here a growing backlog: each answer was sent half as far back as it took to
        # arrive (the agent's stamps advance at half the speed they come in).
        t_switch, up_switch = time.monotonic(), uptime_ms()
        while drive.armed and time.monotonic() - t_switch < 3.0:
            stamp = up_switch + int((time.monotonic() - t_switch) * 500)
            w.write(encode_status(20, _status(seq, MsgType.FEED, AgentState.RUNNING,
                                              uptime_ms=stamp)))
            await asyncio.sleep(0.02)
        assert not drive.armed, "the backlog was never seen"
        late = re.fullmatch(r"the stepper agent's answers come (\d+) ms late"
                            r" \(ack_timeout_s 0\.2 s\): is the link fast enough for the"
                            r" control rate\?", drive.self_disarmed)
        assert late is not None and 200 <= int(late[1]) <= 300, drive.self_disarmed
        await sa.close()

    run(main())


def test_a_second_client_taking_over_stops_the_motor_at_once() -> None:
    # The agent dropped the first PC for the second but never heard that the first had
    # gone, so the motor ran on the first PC's last rate until the dead-man (up to 1 s).
    async def main() -> None:
        ep = TcpServerEndpoint("127.0.0.1", 0)
        motor = SimulatedStepper()
        agent = StepperAgent(ep, motor, AgentLimits(max_deadman_ms=1000))
        await agent.start()
        _r1, w1 = await asyncio.open_connection("127.0.0.1", ep.port)
        w1.write(encode_feed(1, FeedCommand(1000.0, 1000, FeedFlags.ENABLE | FeedFlags.RESET)))
        await w1.drain()
        await wait_for(lambda: agent.state is AgentState.RUNNING)
        _r2, w2 = await asyncio.open_connection("127.0.0.1", ep.port)  # a restarted fcpd
        await wait_for(lambda: agent.faults & AgentFault.LINK_LOST != 0, 0.2,
                       "LINK_LOST on the takeover, long before the 1 s dead-man")
        assert motor.rate_steps_s == 0.0 and agent.state is AgentState.FAULT
        w1.close()
        w2.close()
        await agent.close()

    run(main())


def test_link_reset_disarms_and_a_reconnect_does_not_rearm() -> None:
    async def main() -> None:
        ep = TcpServerEndpoint("127.0.0.1", 0)
        agent, motor, drive = await _pair(ep)
        drive.arm()
        drive.send(AREA_MM2, 0.0)
        await wait_for(lambda: agent.state is AgentState.RUNNING)
        ep.drop_peer(reset=True)
        # The agent stops at once on the lost peer; the PC disarms on its lost link.
        await wait_for(lambda: agent.faults & AgentFault.LINK_LOST != 0)
        assert motor.rate_steps_s == 0.0
        await wait_for(lambda: drive.link.counters.reconnects_n == 1, 2.0, "the reconnect")
        assert drive.link.reconnected and not drive.armed
        for _ in range(5):
            drive.send(AREA_MM2, 0.0)
            await asyncio.sleep(0.002)
        await wait_for(lambda: drive.status is not None)
        assert drive.status is not None and drive.status.state is AgentState.FAULT
        assert motor.rate_steps_s == 0.0
        await _close(agent, drive)

    run(main())


def test_agent_limits_rate_and_acceleration() -> None:
    async def main() -> None:
        limits = AgentLimits(max_rate_steps_s=1000.0, max_accel_steps_s2=20_000.0,
                             max_deadman_ms=200)
        agent, motor, drive = await _pair(limits=limits)
        drive.arm()
        pc = asyncio.create_task(_keep_sending(drive, 10 * AREA_MM2))  # 4000 steps/s asked
        await wait_for(lambda: motor.rate_steps_s == 1000.0)
        pc.cancel()
        assert drive.status is not None and drive.status.faults & AgentFault.RATE_LIMITED
        # Acceleration: no step between history points is steeper than the limit.
        hist = [(t, r) for t, r in motor.history if r > 0]
        slopes = [(r1 - r0) / (t1 - t0) for (t0, r0), (t1, r1) in itertools.pairwise(hist)
                  if t1 > t0]
        assert slopes and max(slopes) <= 20_000.0 * 1.001
        assert hist[-1][0] - hist[0][0] >= 1000.0 / 20_000.0 * 0.9  # took ≈ 50 ms
        await _close(agent, drive)

    run(main())


def test_bad_feed_latches_bad_command(tmp_path: Path) -> None:
    async def main() -> None:
        agent, motor, drive = await _pair(PtyEndpoint(tmp_path / "stepper.tty"))
        drive.link.write(encode_feed(1, FeedCommand(math.nan, 5, FeedFlags.ENABLE)))
        await asyncio.wait_for(agent.tripped.wait(), 1.0)
        assert agent.faults & AgentFault.BAD_COMMAND
        assert motor.rate_steps_s == 0.0
        await _close(agent, drive)

    run(main())


def test_deadman_over_a_pty_and_the_pc_side_conversion(tmp_path: Path) -> None:
    async def main() -> None:
        agent, motor, drive = await _pair(PtyEndpoint(tmp_path / "stepper.tty"),
                                          deadman_ms=10, invert_direction=True)
        drive.arm()
        pc = asyncio.create_task(_keep_sending(drive, AREA_MM2 / 2))
        await wait_for(lambda: motor.rate_steps_s == -200.0)  # inverted, 0.5 mm/s
        # What one read of the serial transport hands over at most, for the rule that a
        # full read (more bytes waiting) is not judged late; 0 would turn the rule off.
        assert drive.link._read_size_n == 1024
        pc.cancel()
        await asyncio.wait_for(agent.tripped.wait(), 1.0)
        assert agent.stopped_s - agent.last_run_feed_s < 0.010 + 0.030
        await _close(agent, drive)

    run(main())


class _NullEndpoint(PeerEndpoint):
    url = "null://"

    def __init__(self) -> None:
        super().__init__()
        self.sent: list[bytes] = []

    async def start(self) -> None:
        pass

    def write(self, data: bytes) -> bool:
        self.sent.append(data)
        return True

    async def close(self) -> None:
        pass


@settings(derandomize=True, max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=80), max_size=10))
def test_fuzz_agent_never_raises_on_bytes(chunks: list[bytes]) -> None:
    agent = StepperAgent(_NullEndpoint(), SimulatedStepper(keep_history=False))
    for chunk in chunks:
        agent._on_data(chunk)
    assert agent.actual_steps_s == 0.0  # random bytes never carry a valid enabled FEED


def test_a_feed_with_a_shorter_deadman_moves_the_pending_deadline_earlier() -> None:
    # The timer was only ever scheduled when none was pending: a FEED with 100 ms, then
    # one with 5 ms and silence, stopped the motor 100 ms later, not 5 ms.
    async def main() -> None:
        agent = StepperAgent(_NullEndpoint(), SimulatedStepper(),
                             AgentLimits(max_deadman_ms=200))
        await agent.start()
        enable = FeedFlags.ENABLE | FeedFlags.RESET
        agent._on_data(encode_feed(1, FeedCommand(1000.0, 100, enable)))
        await asyncio.sleep(0.002)
        agent._on_data(encode_feed(2, FeedCommand(1000.0, 5, FeedFlags.ENABLE)))
        assert agent.state is AgentState.RUNNING
        await asyncio.wait_for(agent.tripped.wait(), 1.0)
        assert agent.faults & AgentFault.DEADMAN
        stop_after_s = agent.stopped_s - agent.last_run_feed_s
        assert 0.005 <= stop_after_s < 0.005 + 0.030, stop_after_s
        await agent.close()

    run(main())


@pytest.mark.parametrize("queued_n", [1, 600])
def test_a_queue_in_front_of_the_agent_disarms_too(queued_n: int) -> None:
    # FEEDs that reach the agent late are stamped when it handles them, so its uptime
    # says nothing of that queue; the round trip does (a review found the uptime-only
    # version blind to it: 602 ms round trips, the drive armed). With 600 frames queued the
    # 8-bit SEQ has wrapped: matched by SEQ alone, the answer to the first went to the
    # newest frame that reused its SEQ, and the round trip looked short (a review of the
    # fix: blind above 1 kHz); the FIFO of frames outstanding finds the right one.
    async def main() -> None:
        sa = await _ScriptedAgent.start(ack_timeout_s=0.2, heartbeat_s=0.1)
        drive, w = sa.drive, sa.writer
        uptime_ms = sa.uptime_ms
        await sa.arm_answered()
        drive.send(AREA_MM2, 0.0)
        seq, _cmd = await asyncio.wait_for(sa.feeds.get(), 1.0)  # answered 0.4 s late
        # The control loop goes on sending meanwhile (queued_n - 1 more FEEDs, spread over
        # the wait, so that with 600 the first one's SEQ comes round again just before its
        # answer), and fresh unsolicited statuses keep the way back on time.
        per_step = (queued_n - 1) // 8
        for i in range(8):
            for _ in range(per_step):
                drive.send(AREA_MM2, 0.0)
            w.write(encode_status(2 + i, _status(seq, 0, AgentState.RUNNING,
                                                 uptime_ms=uptime_ms())))
            await asyncio.sleep(0.05)
        assert drive.armed
        # The agent handles that FEED only now, 0.4 s after it was sent, and answers at once.
        w.write(encode_status(20, _status(seq, MsgType.FEED, AgentState.RUNNING,
                                          uptime_ms=uptime_ms())))
        await wait_for(lambda: not drive.armed, what="the round trip to disarm")
        assert drive.self_disarmed.startswith("the stepper agent's answers come")
        # The operator's figure is that frame's round trip too: per-SEQ send times gave
        # the newest frame that reused its SEQ, a few ms old.
        assert 0.35 <= drive.counters.rtt_last_s <= drive.counters.rtt_max_s
        assert float(drive.link_status()["ack_rtt_last_ms"]) >= 350
        await sa.close()

    run(main())


def test_a_stall_of_the_daemons_own_loop_is_not_a_late_link() -> None:
    # Answers that waited in our own receive buffer while the event loop was busy arrive
    # in one read; the newest of them is fresh, and only it is judged.
    async def main() -> None:
        sa = await _ScriptedAgent.start(ack_timeout_s=0.2, heartbeat_s=0.1)
        drive, w = sa.drive, sa.writer
        t0 = time.monotonic()
        seq = await sa.arm()
        w.write(encode_status(1, _status(seq, MsgType.FEED, AgentState.RUNNING,
                                         uptime_ms=1000)))
        await wait_for(lambda: drive.status is not None and drive.status.uptime_ms == 1000,
                       what="the first answer")
        # The agent answered every 20 ms for 0.5 s while we did not read.
        batch = b"".join(
            encode_status(2 + k, _status(seq, MsgType.FEED, AgentState.RUNNING,
                                         uptime_ms=1000 + 20 * k + 1)) for k in range(25))
        time.sleep(0.5)  # noqa: ASYNC251 - the stall under test: this event loop runs nothing
        drive._on_bytes(batch)  # as one read after it
        assert drive.armed, drive.self_disarmed
        assert time.monotonic() - t0 >= 0.5
        await sa.close()

    run(main())


def test_a_stall_read_back_in_serial_sized_chunks_is_not_a_late_link() -> None:
    # The same stall, with the backlog handed over as a serial transport reads it, 1 kB at
    # a time (serial_asyncio_fast): the newest STATUS of a full read is as old as the
    # stall, and judging it disarmed the drive, "answers come 465 ms late" (a review).
    # Only a read that emptied the port is judged.
    async def main() -> None:
        sa = await _ScriptedAgent.start(ack_timeout_s=0.2, heartbeat_s=0.1)
        drive, w, link = sa.drive, sa.writer, sa.drive.link
        seq = await sa.arm()
        w.write(encode_status(1, _status(seq, MsgType.FEED, AgentState.RUNNING,
                                         uptime_ms=1000)))
        await wait_for(lambda: drive.status is not None and drive.status.uptime_ms == 1000,
                       what="the first answer")
        # 0.5 s of answers at 1 kHz (15.5 kB), the last one fresh.
        batch = b"".join(
            encode_status(2 + k, _status(seq, MsgType.FEED, AgentState.RUNNING,
                                         uptime_ms=1000 + k + 1)) for k in range(500))
        link._read_size_n = 1024  # as a serial transport reads
        time.sleep(0.5)  # noqa: ASYNC251 - the stall under test: this event loop runs nothing
        proto = link._proto
        assert proto is not None
        for i in range(0, len(batch), 1024):
            link._received(proto, batch[i:i + 1024])
        assert drive.armed, drive.self_disarmed
        # A backlog the link itself holds still shows in the short read that ends it.
        stale = encode_status(9, _status(seq, MsgType.FEED, AgentState.RUNNING,
                                         uptime_ms=1000 + 500))
        time.sleep(0.5)  # noqa: ASYNC251 - the answer above was sent 0.5 s before this read
        link._received(proto, stale)
        assert not drive.armed
        assert drive.self_disarmed.startswith("the stepper agent's answers come")
        await sa.close()

    run(main())


def test_an_answer_to_an_earlier_arms_reset_does_not_count_for_this_one() -> None:
    # Disarmed and armed again within one round trip: the answer to the first arm's RESET
    # FEED was taken for the second's, RESET stopped going out, and the second arm's RESET
    # being lost, a fault the agent latched in between disarmed it (a review).
    async def main() -> None:
        sa = await _ScriptedAgent.start()
        drive, w, feeds = sa.drive, sa.writer, sa.feeds
        first_reset = await sa.arm()
        drive.disarm("the operator's stop")
        stop_seq, _ = await asyncio.wait_for(feeds.get(), 1.0)
        await sa.arm()  # this RESET is lost: never answered
        w.write(encode_status(1, _status(first_reset, MsgType.FEED, AgentState.RUNNING,
                                         uptime_ms=sa.uptime_ms())))
        w.write(encode_status(2, _status(stop_seq, MsgType.FEED, AgentState.FAULT,
                                         AgentFault.DEADMAN, uptime_ms=sa.uptime_ms())))
        await wait_for(lambda: drive.counters.acks_matched_n >= 2, what="both answers")
        await asyncio.sleep(0.02)
        assert drive.armed, drive.self_disarmed
        drive.send(AREA_MM2, 0.0)  # the next FEED carries this arm's RESET again
        _seq, cmd = await asyncio.wait_for(feeds.get(), 1.0)
        assert FeedFlags.RESET in cmd.flags
        await sa.close()

    run(main())


def test_a_backlog_that_never_drains_is_judged_late_all_the_same() -> None:
    # Judging only reads that emptied the port left a backlog the event loop never drains
    # unjudged: every read full, its newest answer ever older, 1.4 s late with the drive
    # armed (a review of the rule). Full reads for longer than ack_timeout_s count.
    async def main() -> None:
        sa = await _ScriptedAgent.start(ack_timeout_s=0.2, heartbeat_s=0.1)
        drive, link = sa.drive, sa.drive.link
        seq = await sa.arm_answered()
        link._read_size_n = 1024  # as a serial transport reads
        proto = link._proto
        assert proto is not None
        backlog, n, t0 = bytearray(), 2, time.monotonic()
        while drive.armed and time.monotonic() - t0 < 3.0:
            for _ in range(60):  # the agent answers 1.9 kB per 30 ms; we read 1 kB of it
                backlog += encode_status(n & 0xFF, _status(
                    seq, MsgType.FEED, AgentState.RUNNING, uptime_ms=sa.uptime_ms()))
                n += 1
            link._received(proto, bytes(backlog[:1024]))
            del backlog[:1024]
            await asyncio.sleep(0.03)
        assert not drive.armed, "a backlog that never drained was never judged"
        assert drive.self_disarmed.startswith("the stepper agent's answers come")
        assert time.monotonic() - t0 < 1.5
        await sa.close()

    run(main())


def test_frames_sent_to_a_silent_agent_are_not_waited_for() -> None:
    # With the link up and the agent silent, the frames sent meanwhile stayed outstanding,
    # and the first answer after more than 256 of them matched one 256·k frames older.
    async def main() -> None:
        sa = await _ScriptedAgent.start(ack_timeout_s=0.2, heartbeat_s=0.05)
        drive = sa.drive
        await wait_for(lambda: not drive.agent_answering, 2.0, "the agent to fall silent")
        assert len(drive._outstanding) <= 2  # at most the heartbeats since
        await sa.close()

    run(main())
