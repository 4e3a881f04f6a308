"""A decimated trace of what the control loop saw and did, recorded during the run.

The report plots the force of the initial and the best controller; those traces must be the
ones the print really went through, not a re-simulation. :class:`TraceRecorder` wraps the
HAL objects the loop is given, so the loop itself is untouched:

* the sensor wrapper remembers the newest sample (``read()`` and the push-mode callback);
* the feed wrapper, called right after the PID step of that sample, appends one row
  ``(t, force, reference, feed command, head speed)`` every ``1/rate_hz`` seconds.

Per tick this costs one attribute store and one comparison; a row (a tuple append, and one
``MotionMonitor.state()``) is taken only at the trace rate. ``list.append`` and the prefix
``del`` in :meth:`TraceRecorder.take_until` are atomic under the GIL, so the push-mode
sensor thread may append while the event loop takes finished windows.

Each window's rows go to ``traces/wNNNN.npz`` in the run folder (see :func:`write_window`).
"""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fcpd.fileio import replace_atomically
from fcpd.hal.interfaces import FeedDrive, ForceSensor, MotionMonitor
from fcpd.hal.types import ForceSample

# 200 Hz: a poorly tuned PID on the default plant rings at 30-45 Hz; 200 Hz draws that with
# 4-6 points per period (100 Hz aliased it into noise), at about 20 kB per 10 s window.
TRACE_RATE_HZ = 200.0
TRACE_COLUMNS = ("t_s", "force_n", "reference_n", "feed_mm3_s", "head_speed_mm_s")

Row = tuple[float, float, float, float, float]


class TraceRecorder:
    """Wraps a sensor, a feed drive and a motion monitor; keeps rows at ``rate_hz``."""

    def __init__(
        self, sensor: ForceSensor, feed: FeedDrive, motion: MotionMonitor,
        reference_n: float, rate_hz: float = TRACE_RATE_HZ,
    ) -> None:
        self.reference_n = reference_n
        self.interval_s = 1.0 / rate_hz
        self.rows: list[Row] = []
        self.last: ForceSample | None = None
        self.next_t_s = -float("inf")
        self._half_period_s = 0.5 * sensor.period_s
        self.motion = motion
        self.sensor = _TracedSensor(sensor, self)
        self.feed = _TracedFeed(feed, self)

    def record(self, q_mm3_s: float, t_s: float) -> None:
        """Append a row for the tick at ``t_s`` (the feed wrapper calls this)."""
        last = self.last
        if last is None:
            return
        # Half a sensor period early, so float rounding never pushes a row one tick late.
        self.next_t_s = t_s + self.interval_s - self._half_period_s
        speed = self.motion.state().head_speed_mm_s
        self.rows.append((t_s, last.force_n, self.reference_n, q_mm3_s, speed))

    def take_until(self, t_end_s: float) -> list[Row]:
        """Remove and return the rows up to and including ``t_end_s``."""
        rows = self.rows
        n = len(rows)  # rows appended after this snapshot stay for the next window
        k = 0
        while k < n and rows[k][0] <= t_end_s:
            k += 1
        taken = rows[:k]
        del rows[:k]
        return taken

    def take_all(self) -> list[Row]:
        """Remove and return every row kept so far."""
        return self.take_until(float("inf"))


class _TracedSensor(ForceSensor):
    def __init__(self, inner: ForceSensor, rec: TraceRecorder) -> None:
        self._inner = inner
        self._rec = rec

    @property
    def period_s(self) -> float:
        return self._inner.period_s

    async def read(self) -> ForceSample:
        sample = await self._inner.read()
        self._rec.last = sample
        return sample

    def push(self, callback: Callable[[ForceSample], None] | None) -> bool:
        if callback is None:
            return self._inner.push(None)
        rec = self._rec

        def traced(sample: ForceSample) -> None:
            rec.last = sample
            callback(sample)

        return self._inner.push(traced)

    async def close(self) -> None:
        await self._inner.close()


class _TracedFeed(FeedDrive):
    def __init__(self, inner: FeedDrive, rec: TraceRecorder) -> None:
        self._inner = inner
        self._rec = rec

    def send(self, q_mm3_s: float, t_s: float) -> None:
        self._inner.send(q_mm3_s, t_s)
        rec = self._rec
        if t_s >= rec.next_t_s:  # False for stop()'s NaN time
            rec.record(q_mm3_s, t_s)

    def stop(self) -> None:
        self._inner.stop()


def rows_to_arrays(rows: list[Row]) -> dict[str, np.ndarray]:
    """Stored columns: the first time in float64 (``t0_s``; monotonic clocks run to large
    values) and float32 offsets from it (``dt_s``, µs-exact over a window and a third the
    compressed size of float64 times); the rest in float32, finer than the sensor's LSB."""
    data = np.asarray(rows, dtype=np.float64).reshape(-1, len(TRACE_COLUMNS))
    t0 = float(data[0, 0]) if len(data) else 0.0
    out: dict[str, np.ndarray] = {"t0_s": np.array(t0, dtype=np.float64),
           "dt_s": (data[:, 0] - t0).astype(np.float32)}
    for i, name in enumerate(TRACE_COLUMNS[1:], start=1):
        out[name] = data[:, i].astype(np.float32)
    return out


def trace_path(run_dir: Path, window_index: int) -> Path:
    return run_dir / "traces" / f"w{window_index:04d}.npz"


def write_window(run_dir: Path, window_index: int, rows: list[Row]) -> Path:
    """Write one window's rows as a compressed ``.npz``; blocking, call off the event loop."""
    path = trace_path(run_dir, window_index)
    path.parent.mkdir(exist_ok=True)
    buf = io.BytesIO()
    arrays: dict[str, Any] = rows_to_arrays(rows)
    np.savez_compressed(buf, **arrays)
    replace_atomically(path, buf.getvalue())
    return path


def read_window(run_dir: Path, window_index: int) -> dict[str, np.ndarray] | None:
    """One window's trace columns, or None when the run has no trace for it."""
    path = trace_path(run_dir, window_index)
    if not path.is_file():
        return None
    with np.load(path) as z:
        out = {name: np.asarray(z[name]) for name in TRACE_COLUMNS[1:]}
        out["t_s"] = float(z["t0_s"]) + z["dt_s"].astype(np.float64)
    return out
