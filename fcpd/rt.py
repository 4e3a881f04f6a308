"""Process settings for real-time control, applied when the daemon runs on the real clock."""

from __future__ import annotations

import gc
import os
import sys

# When another thread holds the GIL, the control thread waits at most this long for it
# (CPython's default is 5 ms, five periods at 1 kHz).
SWITCH_INTERVAL_S = 2e-4

# Timer slack of the thread that sleeps to the sample deadlines (the kernel's default is
# 50 µs; SCHED_FIFO threads get none).
TIMER_SLACK_NS = 1_000


# The switch interval before tune_for_realtime (a one-slot holder rather than a global
# statement); empty while untuned.
_saved: list[float] = []


def tune_for_realtime() -> None:
    """Freeze the objects that exist after start-up out of the garbage collector's reach
    (so a full collection stays short while the loop runs) and shorten the GIL's switch
    interval. Process-wide, cheap, and done once: objects made later are collected as
    usual. Neither changes results."""
    if _saved:
        return
    _saved.append(sys.getswitchinterval())
    gc.collect()
    gc.freeze()
    sys.setswitchinterval(SWITCH_INTERVAL_S)


def untune() -> None:
    """Undo :func:`tune_for_realtime` (benchmarks compare with and without)."""
    if not _saved:
        return
    gc.unfreeze()
    sys.setswitchinterval(_saved.pop())


def set_thread_fifo(priority: int) -> bool:
    """Give the calling thread SCHED_FIFO at ``priority`` (1-99); 0 leaves it alone.

    Needs CAP_SYS_NICE (root, or ``AmbientCapabilities=CAP_SYS_NICE`` /
    ``CPUSchedulingPolicy=fifo`` in a systemd unit). Returns whether it took effect.
    """
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError):
        return False
    return True


_PR_SET_TIMERSLACK = 29


def set_thread_timer_slack(slack_ns: int) -> bool:
    """Set the calling thread's timer slack (Linux; the default is 50 µs, by which the
    kernel may defer a sleeping thread's wake-up to batch timers). Needs no privilege."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(_PR_SET_TIMERSLACK, slack_ns, 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False
