"""ASCII line decoding, the binary sample decoder and the sensor clock map."""

from __future__ import annotations

import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fcpd.drivers.config import AsciiFormatConfig
from fcpd.drivers.messages import SensorSample, encode_sensor_sample
from fcpd.drivers.sensor_decoders import AsciiLineDecoder, BinarySampleDecoder, RawSample
from fcpd.drivers.timemap import SensorClockMap

FUZZ = settings(derandomize=True, max_examples=200, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


def _ascii(**kw: object) -> AsciiLineDecoder:
    dec = AsciiLineDecoder(AsciiFormatConfig.model_validate(kw))
    dec._overlong = False  # as if a line end had been seen (not a reconnect)
    return dec


def test_ascii_fields_separator_and_counter() -> None:
    dec = _ascii(separator=",", value_field=1, counter_field=0)
    assert dec.feed(b"7,0.25\r\n8,-1.5e-1\n") == [RawSample(0.25, 7), RawSample(-0.15, 8)]
    ws = _ascii(separator="", value_field=1)
    assert ws.feed(b"F  0.125 N\n\n") == [RawSample(0.125)]
    assert ws.counters.bad_frames_n == 0  # a blank line is not bad


def test_ascii_bad_lines_are_counted_and_skipped() -> None:
    dec = _ascii(separator=",", value_field=1, counter_field=0)
    out = dec.feed(b"1,0.1\nhello\n2,nan\n3\n-4,0.2\n5,0.3\n")
    assert out == [RawSample(0.1, 1), RawSample(0.3, 5)]
    assert dec.counters.bad_frames_n == 4
    assert dec.counters.consecutive_bad_n == 0
    # What Python's float() and int() take but no sensor sends: digit separators,
    # words, an overflowing exponent, a fractional counter.
    out = dec.feed(b"1_0,0.1\n6,1_0\n7,inf\n8,1e999\n9.5,0.1\n10, 0.5 \n11,+.5e1\n")
    assert out == [RawSample(0.5, 10), RawSample(5.0, 11)]
    assert dec.counters.bad_frames_n == 4 + 5


def test_ascii_counter_wraps_at_its_modulo() -> None:
    dec = _ascii(separator=",", value_field=1, counter_field=0, counter_modulo=256)
    assert dec.feed(b"257,1.0\n")[0].counter == 1


def test_ascii_overlong_line_is_dropped_to_its_end() -> None:
    dec = _ascii(max_line_bytes=16)
    out = dec.feed(b"9" * 40) + dec.feed(b"9" * 40 + b"\n0.5\n")
    assert out == [RawSample(0.5)]
    assert dec.counters.bad_frames_n == 1
    assert len(dec._buf) == 0


def test_ascii_first_line_after_reset_is_dropped() -> None:
    # After a (re)connect the first line may be a tail: "...25\n" would read as 25 N.
    dec = AsciiLineDecoder(AsciiFormatConfig())
    dec.reset()
    assert dec.feed(b"25\n0.5\n") == [RawSample(0.5)]


@FUZZ
@given(st.lists(st.binary(max_size=100), max_size=20))
def test_fuzz_ascii_never_raises(chunks: list[bytes]) -> None:
    dec = _ascii(separator=",", value_field=1, counter_field=0, max_line_bytes=32)
    for chunk in chunks:
        dec.feed(chunk)
        assert len(dec._buf) <= 32


@FUZZ
@given(st.lists(st.tuples(st.binary(max_size=20).filter(lambda b: b"\n" not in b),
                          st.integers(0, 10**6), st.floats(-1e3, 1e3)), min_size=1,
                max_size=20))
def test_fuzz_ascii_good_lines_after_garbage_decode(
        items: list[tuple[bytes, int, float]]) -> None:
    dec = _ascii(separator=",", value_field=1, counter_field=0)
    wire = b"".join(g + b"\n" + f"{c},{v!r}\n".encode() for g, c, v in items)
    got = dec.feed(wire)
    expected = [RawSample(v, c) for _, c, v in items]
    it = iter(got)
    assert all(any(e == g for g in it) for e in expected)


def test_binary_decoder_counts_malformed_and_ignores_other_types() -> None:
    from fcpd.drivers.framing import encode_frame

    dec = BinarySampleDecoder()
    good = encode_sensor_sample(1, SensorSample(5, 10, 0.5))
    short = encode_frame(0x01, 2, b"\x00" * 5)  # right CRC, wrong size
    other = encode_frame(0x30, 3, b"xyz")
    assert dec.feed(short + other + good) == [RawSample(0.5, 5, 10)]
    assert dec.counters.bad_frames_n == 1
    assert dec.counters.consecutive_bad_n == 0  # good frames came after the bad one
    assert dec.counters.frames_n == 2  # well-formed frames of any type
    assert dec.ignored_frames_n == 1
    assert dec.feed(short) == []
    assert dec.counters.consecutive_bad_n == 1


@FUZZ
@given(st.binary(max_size=500))
def test_fuzz_binary_sample_decoder_never_raises(data: bytes) -> None:
    BinarySampleDecoder().feed(data)


def test_clock_map_follows_delay_floor_and_never_goes_back() -> None:
    rng = random.Random(3)
    cmap = SensorClockMap()
    true_offset = 100.0
    last = float("-inf")
    errors = []
    for i in range(5000):
        t_sensor_s = i * 1e-3
        # Transport delay 0.2 ms plus jitter, sometimes a 5 ms burst.
        delay = 2e-4 + rng.expovariate(1 / 3e-4) + (5e-3 if rng.random() < 0.01 else 0.0)
        arrival = t_sensor_s + true_offset + delay
        t = cmap.map(round(t_sensor_s * 1e6), arrival)
        assert t >= last
        assert t <= arrival
        last = t
        errors.append(t - (t_sensor_s + true_offset))
    # After the first second the mapped time is within 0.5 ms of the true sample time.
    assert max(abs(e) for e in errors[1000:]) < 5e-4


def test_clock_map_tracks_a_slow_sensor_clock_and_unwraps() -> None:
    cmap = SensorClockMap()
    start_us = 2**32 - 500_000  # wraps after 0.5 s
    for i in range(20_000):
        host = 10.0 + i * 1e-3
        sensor_us = (start_us + round(i * 1e3 * (1 - 200e-6))) % 2**32  # 200 ppm slow
        t = cmap.map(sensor_us, host + 1e-4)
    assert cmap.resets_n == 0
    assert t == pytest.approx(host, abs=1e-3)


@pytest.mark.parametrize("rate", [0.0, 0.99, 0.998, 0.9992])  # stopped to 800 ppm slow
def test_clock_map_keeps_up_with_a_stopped_or_much_too_slow_sensor_clock(rate: float) -> None:
    # A stopped clock (samples still coming) advanced the mapped time 5 ms in 10 s, and a
    # 1 % slow one (a ceramic resonator) fell behind 0.57 s a minute, without a word.
    cmap = SensorClockMap()
    for i in range(20_000):
        host = 10.0 + i * 1e-3
        t = cmap.map(round(i * 1e3 * rate), host + 1e-4)
    assert cmap.lag_resets_n > 0
    assert host - t < (cmap.rising_blocks_n + 1) * cmap.block_s
    if rate > 0:
        assert host - t < 0.02


@pytest.mark.parametrize("path", ["bursts", "tcp", "host_lag", "step", "load_cycle"])
def test_clock_map_does_not_move_for_latency_alone(path: str) -> None:
    # Late samples are not a slow clock. A first version moved the offset whenever a
    # whole block lagged the mapped time, and a review made it fire on a healthy sensor
    # behind a 30 +- 5 ms path with a lucky 3 ms sample every 5 s, and on a host lagging
    # 30 ms for 0.4 s every 3 s: timestamps jumped ahead, then stood still. A second one
    # (3 rising blocks) fired on a load cycle of 4 s.
    rng = random.Random(5)

    def latency_s(i: int) -> float:
        if path == "bursts":
            return 2e-4 + (0.08 if rng.random() < 0.3 else 0.0)
        if path == "tcp":
            return 0.003 if i % 5000 == 0 else 0.030 + rng.uniform(-0.005, 0.005)
        if path == "host_lag":
            return 0.031 if (i * 1e-3) % 3.0 < 0.4 else 0.001
        if path == "load_cycle":  # 10 ms more latency and back, every 4 s
            return 0.002 + 0.01 * abs((i * 1e-3 / 4.0) % 1.0 * 2.0 - 1.0)
        return 0.001 if i < 10_000 else 0.041  # a slower path from 10 s on, for good

    cmap = SensorClockMap()
    for i in range(20_000):
        t = cmap.map(i * 1000, 50.0 + i * 1e-3 + latency_s(i))
    assert cmap.lag_resets_n == 0
    taken_s = 50.0 + 19_999e-3  # the last sample's true time: the map stays within 10 ms
    assert taken_s <= t <= taken_s + 0.01


def test_clock_map_reanchors_when_the_sensor_restarts() -> None:
    cmap = SensorClockMap()
    for i in range(100):
        cmap.map(5_000_000 + i * 1000, 1.0 + i * 1e-3)
    t = cmap.map(1000, 1.2)  # clock went back: restarted sensor
    assert cmap.resets_n == 1
    assert t == pytest.approx(1.2)
