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

A sensor clock that runs slower than the slew follows (a ceramic resonator 0.5 % off), or
one that stopped while the samples still come, leaves the delay floor rising block after
block. When the floor (the smallest ``arrival - sensor time`` of a block of
``block_s`` and at least ``block_min_samples_n`` samples) has risen faster than the slew
(by ``floor_tolerance_s`` more) in ``rising_blocks_n`` blocks in a row, 4 s by default, the
offset moves up to it and ``lag_resets_n`` counts it. A clock slower than the slew by less
than the tolerance allows (about 200 ppm: 500 to 700 ppm slow) is not caught. A latency
step (a busier host, a slower network path) raises the floor once, not block after block,
a load that comes and goes within 4 s does not raise it for long enough, and a burst of
late samples does not raise it at all; a latency that keeps growing for 4 s (a buffer
filling) cannot be told from a slow clock, and is followed too. (Before, a stopped clock
advanced the mapped time by 5 ms in 10 s, and the control loop's warm-up, ramp and
windows, which run on sample time, stood still without a word. A first version moved the
offset whenever every sample of a block lagged the mapped time, and fired on a healthy
sensor behind a 30 ms network path; a second asked for 3 rising blocks of 0.5 ms, and fired
on a 4 s load cycle and missed clocks 500-1500 ppm slow.)
"""

from __future__ import annotations

_WRAP = 1 << 32
_HALF = 1 << 31


class SensorClockMap:
    """Maps wrapping sensor microseconds to daemon seconds; see the module docstring."""

    def __init__(self, slew: float = 500e-6, *, follow_slow_clock: bool = True,
                 block_s: float = 0.5, rising_blocks_n: int = 8,
                 floor_tolerance_s: float = 1e-4, block_min_samples_n: int = 20) -> None:
        """``follow_slow_clock`` False keeps the plain floor-and-slew map (for a clock
        whose lag is itself what is measured: the stepper agent's answers)."""
        self.slew = slew
        self.follow_slow_clock = follow_slow_clock
        self.block_s = block_s
        self.rising_blocks_n = rising_blocks_n
        self.floor_tolerance_s = floor_tolerance_s
        self.block_min_samples_n = block_min_samples_n
        self._block_samples_n = 0
        self.resets_n = 0
        self.lag_resets_n = 0
        self._block_start_s: float | None = None
        self._block_floor_s = float("inf")
        self._last_floor_s: float | None = None
        self._rising_n = 0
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
        self._last_floor_s = None
        self._rising_n = 0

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
                self._block_start_s, self._last_floor_s, self._rising_n = None, None, 0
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
        if self.follow_slow_clock:
            self._watch_floor(arrival_s, arrival_s - self._sensor_s)
        t = min(self._sensor_s + self._offset_s, arrival_s)  # min: float rounding
        t = max(t, self._last_out_s)
        self._last_out_s = t
        return t

    def _watch_floor(self, arrival_s: float, d_s: float) -> None:
        """Move the offset up when the delay floor keeps rising (module docstring)."""
        if self._block_start_s is None:
            self._block_start_s, self._block_floor_s, self._block_samples_n = arrival_s, d_s, 1
            return
        self._block_floor_s = min(self._block_floor_s, d_s)
        self._block_samples_n += 1
        span_s = arrival_s - self._block_start_s
        if span_s < self.block_s or self._block_samples_n < self.block_min_samples_n:
            return  # (a floor of a few samples is mostly their jitter)
        floor_s, last = self._block_floor_s, self._last_floor_s
        rising = last is not None and floor_s - last > self.slew * span_s + self.floor_tolerance_s
        self._rising_n = self._rising_n + 1 if rising else 0
        if self._rising_n >= self.rising_blocks_n and floor_s > self._offset_s:
            self._offset_s = floor_s
            self.lag_resets_n += 1
        self._last_floor_s = floor_s
        self._block_start_s, self._block_floor_s = arrival_s, float("inf")
        self._block_samples_n = 0
