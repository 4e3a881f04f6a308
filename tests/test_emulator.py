"""The emulated printer behind real links, the fcpd-stepper console script, and the
pigpio backend's logic against a stand-in for pigpio."""

from __future__ import annotations

import asyncio
import re
import signal
import sys
import time
from pathlib import Path

import pytest

from fcpd.config import load_default_config
from fcpd.drivers.factory import open_feed_drive, open_force_sensor
from fcpd.drivers.messages import AgentState
from fcpd.emulate import start_emulator
from fcpd.hal.clock import MonotonicClock
from fcpd.stepper_agent.agent import AgentLimits
from fcpd.stepper_agent.gpio import PigpioStepper
from tests.linkkit import FAST, run


@pytest.mark.parametrize(("transport", "fmt"), [("tcp", "binary"), ("pty", "ascii")])
def test_emulated_plant_responds_to_commands_over_real_links(
        transport: str, fmt: str, tmp_path: Path) -> None:
    async def main() -> None:
        sim = load_default_config().sim
        emu = await start_emulator(sim, rate_hz=200.0, transport=transport,  # type: ignore[arg-type]
                                   sensor_format=fmt, pty_dir=tmp_path,  # type: ignore[arg-type]
                                   limits=AgentLimits(max_deadman_ms=200))
        clock = MonotonicClock()
        # Generous dead-man and dropout: this test is about the plant, not the jitter.
        sensor = open_force_sensor(emu.sensor_config(dropout_periods=50, **FAST), clock)
        feed = open_feed_drive(emu.stepper_config(deadman_ms=100, **FAST), clock)
        try:
            assert await sensor.wait_ready(3.0) and await feed.wait_ready(3.0)
            idle = [(await sensor.read()).force_n for _ in range(20)]
            assert max(idle) < 0.05  # nothing fed yet: no force
            feed.arm()
            forces: list[float] = []
            for _ in range(100):  # 0.5 s of a crude P controller towards 0.3 N
                s = await sensor.read()
                forces.append(s.force_n)
                feed.send(max(0.0, 2.0 + 20.0 * (0.3 - s.force_n)), s.t_s)
            assert max(forces[-20:]) > 0.15  # the force rose with the feed
            # The agent took the commands. (The last one's size is no check: on a loaded
            # host the crude loop lags, overshoots 0.4 N and commands ~0, seen 0.06.)
            assert emu.agent.counters.feeds_n >= 50
            assert feed.status is not None and feed.status.state is AgentState.RUNNING
            feed.stop()
            for _ in range(60):
                await sensor.read()
            assert emu.plant.q_cmd_mm3_s == 0.0
            assert (await sensor.read()).force_n < max(forces[-20:])  # it relaxes
            assert sensor.counters.bad_frames_n == 0
            assert emu.agent.counters.deadman_trips_n == 0
        finally:
            await sensor.close()
            await feed.close()
            await emu.close()

    run(main(), timeout_s=20.0)


def test_fcpd_stepper_console_script_serves_and_stops_on_sigterm() -> None:
    from fcpd.drivers.config import StepperLinkConfig
    from fcpd.drivers.stepper import StepperFeedDrive

    async def main() -> None:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "fcpd.stepper_agent", "tcp://127.0.0.1:0",
            "--backend", "sim", "--max-deadman-ms", "100",
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT)
        assert proc.stdout is not None
        url = ""
        while not url:
            line = (await asyncio.wait_for(proc.stdout.readline(), 10.0)).decode()
            assert line, "fcpd-stepper exited early"
            m = re.search(r"url=(tcp://127\.0\.0\.1:\d+)", line)
            url = m.group(1) if m and "serving" in line else ""
        drive = StepperFeedDrive(StepperLinkConfig(url=url, idle_timeout_s=0, **FAST),
                                 MonotonicClock())
        drive.start()
        assert await drive.wait_ready(5.0)
        assert drive.status is not None and drive.status.state is AgentState.STOPPED
        await drive.close()
        proc.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(proc.wait(), 10.0) == 0

    run(main(), timeout_s=30.0)


def test_fcpd_stepper_rejects_a_bad_url(capsys: pytest.CaptureFixture[str]) -> None:
    from fcpd.stepper_agent.cli import main

    assert main(["udp://x:1"]) == 2
    assert "unknown scheme 'udp'" in capsys.readouterr().err


class _FakeSocket:
    def __init__(self) -> None:
        self.timeout_s: float | None = None

    def settimeout(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s


class _FakeSockLock:
    def __init__(self) -> None:
        self.s = _FakeSocket()


class _FakePi:
    """Records what the backend asks of pigpio."""

    def __init__(self, fail_on_pwm: bool = False, stall_s: float = 0.0,
                 timeout_on_pwm: bool = False) -> None:
        self.calls: list[tuple[object, ...]] = []
        self.fail_on_pwm = fail_on_pwm
        self.stall_s = stall_s  # a slow pigpiod: each nonzero PWM call takes this long
        self.timeout_on_pwm = timeout_on_pwm  # a stalled one: the socket times out
        self.sl = _FakeSockLock()

    def set_mode(self, pin: int, mode: int) -> None:
        self.calls.append(("mode", pin, mode))

    def write(self, pin: int, level: int) -> None:
        self.calls.append(("write", pin, level))

    def hardware_PWM(self, pin: int, freq: int, duty: int) -> None:  # noqa: N802 - pigpio's name
        if self.fail_on_pwm and freq:
            raise RuntimeError("GPIO 18 busy")
        if self.timeout_on_pwm and freq:
            raise TimeoutError("timed out")  # what socket.timeout is since Python 3.10
        if self.stall_s and freq:
            time.sleep(self.stall_s)
        self.calls.append(("pwm", pin, freq, duty))

    def stop(self) -> None:
        self.calls.append(("stop",))


def test_pigpio_backend_logic_against_a_stand_in() -> None:
    pi = _FakePi()
    motor = PigpioStepper(18, 23, 24, pi=pi)
    motor.apply(1000.4, 0.0)
    motor.apply(1000.2, 0.5)  # same whole frequency: no call
    motor.apply(-500.0, 1.0)  # reverse: direction before pulses
    motor.apply(0.3, 1.5)  # below 1 step/s: off
    motor.close()
    pwm = [c for c in pi.calls if c[0] == "pwm"]
    assert pwm == [("pwm", 18, 0, 0), ("pwm", 18, 1000, 500_000), ("pwm", 18, 500, 500_000),
                   ("pwm", 18, 0, 0), ("pwm", 18, 0, 0)]
    i_dir = pi.calls.index(("write", 23, 0))
    assert i_dir < pi.calls.index(("pwm", 18, 500, 500_000))
    assert motor.position_steps == 1000 * 1.0 - 500 * 0.5  # the integral of the rate
    assert ("write", 24, 1) in pi.calls  # enable released on close (active low)
    with pytest.raises(ValueError, match="no hardware PWM"):
        PigpioStepper(17, 23, pi=_FakePi())
    broken = PigpioStepper(18, 23, pi=_FakePi(fail_on_pwm=True))
    broken.apply(100.0, 0.0)
    assert broken.fault() is not None and "busy" in (broken.fault() or "")


@pytest.mark.parametrize("pigpiod", ["stalled", "slow"])
def test_a_pigpiod_that_does_not_answer_in_time_faults_the_backend_for_good(
        pigpiod: str) -> None:
    # pigpio's socket has no timeout: a stalled pigpiod held the agent's event loop (its
    # dead-man and its answers to the PC) for as long as it stalled.
    pi = (_FakePi(timeout_on_pwm=True) if pigpiod == "stalled"
          else _FakePi(stall_s=0.03))
    motor = PigpioStepper(18, 23, pi=pi, call_timeout_s=0.02)
    assert motor.timeout_set and pi.sl.s.timeout_s == 0.02
    motor.apply(1000.0, 0.0)
    assert "did not answer within 20 ms" in (motor.fault() or "")
    pi.timeout_on_pwm, pi.stall_s = False, 0.0  # pigpiod is back: too late
    pi.calls.clear()
    motor.apply(1000.0, 1.1)  # the agent re-armed, say: no pulses on a broken stream
    motor.apply(0.0, 1.2)
    # Only stopping is sent (a slow call may have started the pulses), once.
    assert [c for c in pi.calls if c[0] == "pwm"] == [("pwm", 18, 0, 0)]
    assert motor.fault() is not None


class _StalledPi(_FakePi):
    """A pigpiod that stopped answering: every PWM call times out, the stop too."""

    def hardware_PWM(self, pin: int, freq: int, duty: int) -> None:  # noqa: N802
        self.calls.append(("pwm", pin, freq, duty))
        raise TimeoutError("timed out")


def test_a_stalled_pigpiod_is_asked_to_stop_once_a_second_not_every_tick() -> None:
    # Each try blocks the agent's loop for the timeout: on every 1 ms tick, 50 ticks took
    # 1 s and the loop was 95 % blocked.
    pi = _StalledPi()
    motor = PigpioStepper(18, 23, 24, pi=pi, call_timeout_s=0.02)  # setup times out
    assert "did not answer" in (motor.fault() or "")
    pi.calls.clear()
    for k in range(1, 2001):  # 2 s of 1 ms agent ticks, the PC still asking for steps
        motor.apply(1000.0, k * 1e-3)
    assert pi.calls == [("pwm", 18, 0, 0)] * 2  # at 1 ms and at 1.001 s; never nonzero
    pi.calls.clear()
    motor.close()  # a failing stop still releases the enable line and pigpio
    assert pi.calls == [("pwm", 18, 0, 0), ("write", 24, 1), ("stop",)]


def test_the_emulated_plc_sends_positions_in_each_symbol_s_own_scale() -> None:
    # Per-field symbols: x_mm's scale was ignored, so with scale 1000 the monitor read
    # 50 000 mm for the plant's 50 mm (speeds were scaled, positions not).
    from types import SimpleNamespace

    from fcpd.drivers.ads import PlcConfig
    from fcpd.emulate.printer import _plc_motion_source
    from fcpd.hal.types import MotionState

    cfg = PlcConfig(motion={
        "source": "symbols", "update": "cyclic",
        "printing": {"name": "MAIN.bPrinting", "type": "BOOL"},
        "head_speed_mm_s": {"name": "MAIN.fHeadSpeed", "type": "LREAL", "scale": 1000.0},
        "x_mm": {"name": "MAIN.fPosX", "type": "LREAL", "scale": 1000.0},
        "y_mm": {"name": "MAIN.fPosY", "type": "LREAL", "scale": 10.0}})
    plant = SimpleNamespace(motion_state=lambda: MotionState(
        t_s=0.0, printing=True, head_speed_mm_s=20.0, x_mm=50.0, y_mm=30.0, layer=1))
    v = _plc_motion_source(plant, cfg)  # type: ignore[arg-type]
    # What the monitor reads back: the PLC's value times the symbol's scale.
    assert float(v["head_speed_mm_s"]) * 1000.0 == 20.0
    assert float(v["x_mm"]) * 1000.0 == 50.0 and float(v["y_mm"]) * 10.0 == 30.0
