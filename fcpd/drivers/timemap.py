"""Mapping a sensor's own clock onto the daemon's monotonic clock.

A sample cannot have been taken after it arrived, so for every sample
``host_arrival - sensor_time >= true offset``; the least-delayed samples come closest.
The estimate therefore

* drops at once to any smaller ``arrival - sensor_time`` it sees (the earlier estimate was
  provably too late), and
* rises only slowly (``slew`` seconds per second, default 500 ppm) towards larger ones,
  which follows a sensor crystal that runs slow without letting one late sample (USB
  batching, a busy PC) shift every timestamp.

Mapped times never go backwards and never lie after the arrival time. The sensor's
microsecond counter is a u32 that wraps every 71.6 minutes; it is unwrapped here. A jump
backwards (the sensor restarted) re-anchors the map.

A sensor clock that runs slower than the slew follows, or one that stopped while the
samples still come, leaves every mapped time further behind its arrival. When every
sample of a block of ``lag_block_s`` arrived more than ``max_lag_s`` after its mapped time,
no late sample explains it: the offset moves up by the smallest lag of the block, and
``lag_resets_n`` counts it. (Before, a stopped clock advanced the mapped time by 5 ms in
10 s, and the control loop's warm-up, ramp and windows, which run on sample time, stood
still without a word.)
"""

from __future__ import annotations

_WRAP = 1 << 32
_HALF = 1 << 31


class SensorClockMap:
    """Maps wrapping sensor microseconds to daemon seconds; see the module docstring."""

    def __init__(self, slew: float = 500e-6, max_lag_s: float = 0.02,
                 lag_block_s: float = 0.25) -> None:
        self.slew = slew
        self.max_lag_s = max_lag_s
        self.lag_block_s = lag_block_s
        self.resets_n = 0
        self.lag_resets_n = 0
        self._block_start_s: float | None = None
        self._block_min_lag_s = float("inf")
        self._last_us: int | None = None
        self._sensor_s = 0.0  # unwrapped sensor time
        self._offset_s = 0.0
        self._last_arrival_s = 0.0
        self._last_out_s = float("-inf")

    @property
    def offset_s(self) -> float:
        """Current estimate of daemon time minus sensor time."""
        return self._offset_s

    def restart(self) -> None:
        """Forget the sensor's clock (after a reconnect it may have restarted)."""
        self._last_us = None
        self._block_start_s = None

    def map(self, t_us: int, arrival_s: float) -> float:
        """Daemon time at which the sample stamped ``t_us`` was taken."""
        last = self._last_us
        if last is None:
            self._sensor_s = t_us * 1e-6
            self._offset_s = arrival_s - self._sensor_s
        else:
            delta = (t_us - last) % _WRAP
            if delta >= _HALF:  # backwards: the sensor restarted its clock
                self.resets_n += 1
                self._sensor_s = t_us * 1e-6
                self._offset_s = arrival_s - self._sensor_s
            else:
                self._sensor_s += delta * 1e-6
                d = arrival_s - self._sensor_s
                if d < self._offset_s:
                    self._offset_s = d
                else:
                    rise = self.slew * max(0.0, arrival_s - self._last_arrival_s)
                    self._offset_s = min(d, self._offset_s + rise)
        self._last_us = t_us
        self._last_arrival_s = arrival_s
        t = min(self._sensor_s + self._offset_s, arrival_s)  # min: float rounding
        self._watch_lag(arrival_s, arrival_s - t)
        t = max(t, self._last_out_s)
        self._last_out_s = t
        return t

    def _watch_lag(self, arrival_s: float, lag_s: float) -> None:
        """Move the offset up when a whole block of samples lagged (module docstring)."""
        if self._block_start_s is None:
            self._block_start_s, self._block_min_lag_s = arrival_s, lag_s
            return
        self._block_min_lag_s = min(self._block_min_lag_s, lag_s)
        if arrival_s - self._block_start_s < self.lag_block_s:
            return
        if self._block_min_lag_s > self.max_lag_s:
            self._offset_s += self._block_min_lag_s
            self.lag_resets_n += 1
        self._block_start_s, self._block_min_lag_s = arrival_s, float("inf")
