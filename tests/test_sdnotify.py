"""sd_notify against a real Unix datagram socket, as systemd provides it."""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from fcpd.sdnotify import Notifier
from tests.realtime import REALTIME_GUARD


def listener(path: str) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    return sock


def read_while(sock: socket.socket, run: Callable[[], object]) -> list[str]:
    """The messages ``sock`` receives while ``run()`` runs, read by a thread as they come:
    a Unix datagram socket queues only ~10 of them."""
    messages: list[str] = []
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            try:
                messages.append(sock.recv(4096).decode())
            except TimeoutError:
                continue

    reader = threading.Thread(target=read)
    reader.start()
    try:
        run()
    finally:
        done.set()
        reader.join()
    return messages


def test_messages_reach_a_real_notify_socket(tmp_path: Path) -> None:
    path = str(tmp_path / "notify")
    sock = listener(path)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "3000000"})
    assert n.enabled and n.watchdog_s == 3.0
    assert n.ready("tuning window 1")
    assert sock.recv(4096) == b"READY=1\nSTATUS=tuning window 1"
    assert n.status("window 2/60, best 0.031 N")
    assert sock.recv(4096) == b"STATUS=window 2/60, best 0.031 N"
    assert n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    n.close()
    sock.close()


def test_a_watchdog_meant_for_another_process_is_not_pinged(tmp_path: Path) -> None:
    # sd_watchdog_enabled(3): WATCHDOG_PID names the process the watchdog is for; a child
    # that inherited it (fcpd under a wrapper script) must not ping in its place.
    path = str(tmp_path / "notify")
    sock = listener(path)
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "3000000"}
    other = Notifier({**env, "WATCHDOG_PID": str(os.getppid())})
    assert other.watchdog_s is None and not other.watchdog()
    assert other.ready()  # the rest of the protocol is still ours to speak
    assert sock.recv(4096) == b"READY=1"
    garbled = Notifier({**env, "WATCHDOG_PID": "12x"})
    assert garbled.watchdog_s is None and not garbled.watchdog()
    ours = Notifier({**env, "WATCHDOG_PID": str(os.getpid())})
    assert ours.watchdog_s == 3.0 and ours.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    for n in (other, garbled, ours):
        n.close()
    sock.close()


def test_abstract_namespace_socket() -> None:
    name = "fcpd-test-notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    n = Notifier({"NOTIFY_SOCKET": "@" + name})
    assert n.ready()
    assert sock.recv(4096) == b"READY=1"
    sock.close()


def test_outside_systemd_every_call_is_a_no_op(tmp_path: Path) -> None:
    n = Notifier({})
    assert not n.enabled and n.watchdog_s is None
    assert not n.ready() and not n.watchdog()
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert not gone.watchdog()  # lost, never raised


def test_the_daemon_notifies_ready_status_watchdog_and_stopping(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import asyncio

    from fcpd.config import FcpdConfig
    from fcpd.daemon import Daemon, Hal
    from fcpd.hal.sim.printer import SimulatedPrinter

    path = str(tmp_path / "notify")
    sock = listener(path)
    sock.settimeout(0.01)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # ping every 0.1 s while healthy
    cfg = FcpdConfig().with_overrides({
        "window": {"duration_s": 1.0, "settle_s": 0.1, "warmup_s": 0.1},
        "tuner": {"enabled": False}, "sim": {"realtime": True},
        "guard": REALTIME_GUARD,  # the real clock on a CI box that may be loaded
    })

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz, realtime=True)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        try:
            await Daemon(cfg, hal, virtual_time=False, max_windows=2, seed=1).run()
        finally:
            printer.close()

    def run_then_settle() -> None:
        asyncio.run(main())
        time.sleep(0.1)  # the last messages arrive

    messages = read_while(sock, run_then_settle)
    assert messages[0].startswith("READY=1")
    assert messages.count("WATCHDOG=1") >= 10  # ~2.2 s of healthy control at 0.1 s
    assert sum(m.startswith("STATUS=window") for m in messages) == 2
    assert messages[-1] == "STOPPING=1"


def test_no_ready_and_no_watchdog_ping_while_the_loop_does_not_tick(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import asyncio

    from fcpd.config import FcpdConfig
    from fcpd.daemon import Daemon, Hal
    from fcpd.hal.interfaces import ForceSensor
    from fcpd.hal.sim.printer import SimulatedPrinter
    from fcpd.hal.types import ForceSample

    class StalledSensor(ForceSensor):
        period_s = 1e-3

        async def read(self) -> ForceSample:
            await asyncio.Event().wait()
            raise AssertionError

    path = str(tmp_path / "notify")
    sock = listener(path)
    sock.settimeout(0.01)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "100000")
    cfg = FcpdConfig().with_overrides({"tuner": {"enabled": False}})

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        daemon = Daemon(cfg, Hal(StalledSensor(), printer.feed, printer.motion, printer.clock),
                        virtual_time=False, max_windows=2, seed=1)
        task = asyncio.create_task(daemon.run())
        await asyncio.sleep(0.5)  # five watchdog intervals
        daemon.request_stop()
        await task

    asyncio.run(main())
    messages = []
    while True:
        try:
            messages.append(sock.recv(4096).decode())
        except TimeoutError:
            break
    assert messages == ["STOPPING=1"]


def test_a_faulted_daemon_keeps_pinging_the_watchdog(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Pings followed the ticks only, so a sensor lost in service mode stopped them;
    # systemd then restarted fcpd, and the new process came up armed with the fault gone.
    import asyncio

    from fcpd.config import FcpdConfig
    from fcpd.daemon import Daemon, Hal
    from fcpd.hal.interfaces import ForceSensor
    from fcpd.hal.sim.printer import SimulatedPrinter
    from fcpd.hal.types import ForceSample
    from fcpd.loop.guard import FaultKind

    class LostSensor(ForceSensor):
        """Samples for 0.3 s, then none: the sensor unplugged."""

        period_s = 1e-3

        def __init__(self, inner: ForceSensor) -> None:
            self.inner = inner
            self.until_s = time.monotonic() + 0.3

        async def read(self) -> ForceSample:
            if time.monotonic() > self.until_s:
                await asyncio.Event().wait()
            return await self.inner.read()

    path = str(tmp_path / "notify")
    sock = listener(path)
    sock.settimeout(0.01)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "100000")  # a ping due every 0.05 s
    cfg = FcpdConfig().with_overrides({"tuner": {"enabled": False}, "sim": {"realtime": True},
                                       "guard": REALTIME_GUARD})
    kinds: list[FaultKind] = []

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz, realtime=True)
        printer.push_enabled = False
        hal = Hal(LostSensor(printer.sensor), printer.feed, printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=False, max_windows=None, seed=1,
                        stop_on_fault=False)
        task = asyncio.create_task(daemon.run())
        try:
            await asyncio.sleep(1.2)
            kinds.extend(f.kind for f in daemon.result.faults)
            daemon.request_stop()
            await task
        finally:
            printer.close()

    messages = read_while(sock, lambda: asyncio.run(main()))
    assert kinds == [FaultKind.SENSOR_DROPOUT]
    faulted_at = next(i for i, m in enumerate(messages) if m.startswith("STATUS=FAULT"))
    # ~0.7 s faulted at one ping per 0.05 s: the pings went on.
    assert messages[faulted_at:].count("WATCHDOG=1") >= 6, messages
