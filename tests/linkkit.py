"""Helpers for the link tests: run a coroutine with a deadline, wait for a condition."""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

T = TypeVar("T")

# Quick back-off for tests that are not about the back-off itself.
FAST = {"backoff_initial_s": 0.01, "backoff_max_s": 0.05, "connect_timeout_s": 1.0}


def closed_port() -> int:
    """A port on 127.0.0.1 with nobody listening (bound once, then let go)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
    return port


def run(coro: Coroutine[Any, Any, T], timeout_s: float = 15.0) -> T:
    """Run ``coro`` on a fresh loop; fail (not hang) past ``timeout_s``."""

    async def bounded() -> T:
        return await asyncio.wait_for(coro, timeout_s)

    return asyncio.run(bounded())


async def wait_for(pred: Callable[[], bool], timeout_s: float = 3.0,
                   what: str = "condition") -> float:
    """Poll ``pred`` every millisecond; return the seconds it took, or fail."""
    t0 = time.perf_counter()
    while not pred():
        if time.perf_counter() - t0 > timeout_s:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.001)
    return time.perf_counter() - t0
