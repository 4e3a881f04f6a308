"""Helpers for the status endpoint's tests: a real daemon's snapshot, a raw HTTP client."""

from __future__ import annotations

import asyncio
import copy
import functools
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fcpd.config import FcpdConfig
from fcpd.daemon import Daemon, Hal, WindowEvent
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.status import StatusServer


@functools.cache
def _daemon_snapshot() -> dict[str, Any]:
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0}})

    async def run() -> dict[str, Any]:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        taken: list[dict[str, Any]] = []

        async def on_window(ev: WindowEvent) -> None:
            # Taken while the daemon runs (after the run the loop is stopped and disarmed).
            if ev.record.index == 2:
                taken.append(daemon.snapshot())

        daemon = Daemon(cfg, hal, virtual_time=True, max_windows=3, seed=1,
                        on_window=on_window)
        await daemon.run()
        return taken[0]

    return asyncio.run(run())


def daemon_snapshot() -> dict[str, Any]:
    """The snapshot of a real daemon after two windows on the simulated printer (a copy)."""
    return copy.deepcopy(_daemon_snapshot())


def faulted_snapshot() -> dict[str, Any]:
    """The daemon's snapshot as it would be after a hard force trip, with a link driver's
    counters as a networked HAL reports them."""
    snap = daemon_snapshot()
    snap["state"] = "faulted"
    snap["fault"] = {"kind": "hard_force_limit", "message": "force 1.250 N over the hard"
                     " limit 1.200 N", "t_s": 12.5, "last_forces_n": [1.1, 1.25]}
    snap["faults_total"] = {"hard_force_limit": 2, "sensor_dropout": 1}
    # Five windows ended by the guard: four charged to their gains, one on its first
    # samples and run again.
    snap["aborts_total"] = {"oscillation": 5}
    snap["window"]["aborted"] = 4
    snap["window"]["retried"] = 1
    snap["window"]["open"] = False  # a fault closes the window
    snap["links"]["sensor"].update({"up": False, "reconnects_n": 3, "bad-frames n": 17,
                                    "state": "reconnecting", "last_error": None})
    snap["loop"]["period_mean_s"] = float("nan")  # not known yet: left out, not NaN
    return snap


def current_umask() -> int:
    """This process's umask, read without changing it (Linux)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("Umask:"):
            return int(line.split()[1], 8)
    raise AssertionError("no Umask in /proc/self/status")


class FakeDaemon:
    """What StatusServer needs from a daemon, with a snapshot and re-arm the test sets."""

    def __init__(self, snap: dict[str, Any], refuse: str | None = None) -> None:
        self.snap = snap
        self.refuse = refuse
        self.rearm_calls = 0
        self.snapshot_calls = 0

    def snapshot(self) -> dict[str, Any]:
        self.snapshot_calls += 1
        return copy.deepcopy(self.snap)

    def rearm(self) -> str | None:
        self.rearm_calls += 1
        if self.refuse is None:
            self.snap["state"], self.snap["fault"] = "armed", None
        return self.refuse


@asynccontextmanager
async def serving(
    snapshot: Callable[[], dict[str, Any]], rearm: Callable[[], str | None],
    host: str = "127.0.0.1", **kw: Any
) -> AsyncIterator[tuple[StatusServer, int]]:
    """A StatusServer on an ephemeral port of ``host`` (loopback), closed afterwards."""
    server = StatusServer(host, 0, snapshot, rearm, **kw)
    port = await server.start()
    try:
        yield server, port
    finally:
        await server.close()


async def raw_request(port: int, data: bytes, timeout_s: float = 5.0) -> bytes:
    """Send bytes to the server and read its whole answer (it closes the connection)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        writer.write(data)
        await writer.drain()
        async with asyncio.timeout(timeout_s):
            return await reader.read()
    finally:
        writer.close()
        await writer.wait_closed()


async def http(port: int, method: str, path: str, extra: str = ""
               ) -> tuple[int, dict[str, str], bytes]:
    """One HTTP/1.1 request (``extra``: more header lines, each ending in CRLF); the
    status code, headers (lower-case names) and body."""
    answer = await raw_request(
        port, f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 0\r\n"
        f"{extra}\r\n".encode())
    return parse_response(answer)


def parse_response(answer: bytes) -> tuple[int, dict[str, str], bytes]:
    head, _, body = answer.partition(b"\r\n\r\n")
    lines = head.decode("ascii").split("\r\n")
    version, code, _reason = lines[0].split(" ", 2)
    assert version == "HTTP/1.1"
    headers = {}
    for line in lines[1:]:
        name, _, value = line.partition(":")
        headers[name.strip().lower()] = value.strip()
    assert int(headers["content-length"]) == len(body) or body == b""
    return int(code), headers, body
