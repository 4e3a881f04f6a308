"""fcpd's frame: CRC, encoding, and the decoder under split, merged, corrupt and garbage
input, plus property-based fuzzing."""

from __future__ import annotations

import random
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fcpd.drivers.crc import CRC16_CHECK, crc16, crc16_bitwise
from fcpd.drivers.framing import MAX_LEN, OVERHEAD_N, Frame, FrameDecoder, encode_frame
from fcpd.drivers.messages import (
    AgentFault,
    AgentState,
    AgentStatus,
    FeedCommand,
    FeedFlags,
    SensorSample,
    encode_feed,
    encode_heartbeat,
    encode_sensor_sample,
    encode_status,
    parse_feed,
    parse_heartbeat,
    parse_sensor_sample,
    parse_status,
)

FUZZ = settings(derandomize=True, max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


def test_crc_check_value_and_reference_agree() -> None:
    assert crc16(b"123456789") == CRC16_CHECK == 0x29B1
    rng = random.Random(4)
    for _ in range(200):
        data = rng.randbytes(rng.randrange(0, 80))
        assert crc16(data) == crc16_bitwise(data)


def test_frame_residue_is_zero() -> None:
    # The CRC over covered bytes plus the big-endian CRC is 0: a firmware shortcut.
    frame = encode_frame(0x42, 7, b"\x01\x02\x03")
    assert crc16(frame[2:]) == 0


def test_documented_example_frames() -> None:
    # The hex frames printed in docs/protocols.md; if this fails, fix the doc too.
    sample = encode_sensor_sample(1, SensorSample(counter=1000, t_us=1_000_000, value=0.25))
    assert sample.hex(" ") == (
        "a5 5a 0e 01 01 e8 03 00 00 40 42 0f 00 00 00 80 3e b9 25")
    feed = encode_feed(2, FeedCommand(1234.5, 5, FeedFlags.ENABLE | FeedFlags.RESET))
    assert feed.hex(" ") == "a5 5a 0a 10 02 00 50 9a 44 05 00 03 00 57 8a"
    hb = encode_heartbeat(3, 123_456)
    assert hb.hex(" ") == "a5 5a 06 11 03 40 e2 01 00 72 e1"
    status = encode_status(9, AgentStatus(2, 0x10, AgentState.RUNNING, AgentFault.NONE, 5,
                                          1234.5, 1000.0, 4096, 60_000))
    assert status.hex(" ") == (
        "a5 5a 1a 20 09 02 10 01 00 00 00 05 00 00 50 9a 44 00 00 7a 44"
        " 00 10 00 00 60 ea 00 00 3c c3")
    doc = (Path(__file__).resolve().parent.parent / "docs" / "protocols.md").read_text()
    doc_hex = "".join(doc.split()).lower()
    for frame in (sample, feed, hb, status):
        # The documented CRC bytes, recomputed bit by bit as firmware would.
        assert crc16_bitwise(frame[2:-2]).to_bytes(2, "big") == frame[-2:]
        assert frame.hex() in doc_hex  # and the page shows exactly these bytes


def test_message_round_trips() -> None:
    s = SensorSample(2**32 - 1, 123, -1.5)
    assert parse_sensor_sample(encode_sensor_sample(0, s)[5:-2]) == s
    cmd = FeedCommand(-250.0, 7, FeedFlags.ENABLE)
    assert parse_feed(encode_feed(0, cmd)[5:-2]) == cmd
    assert parse_heartbeat(encode_heartbeat(0, 2**32 + 5)[5:-2]) == 5
    stat = AgentStatus(1, 0x11, AgentState.FAULT, AgentFault.DEADMAN | AgentFault.LINK_LOST,
                       5, 0.0, 0.0, -12, 99)
    assert parse_status(encode_status(0, stat)[5:-2]) == stat
    assert parse_status(b"\x00" * 3) is None
    assert parse_feed(b"") is None
    # A non-finite force value is malformed, not a sample.
    assert parse_sensor_sample(b"\x00" * 8 + b"\x00\x00\xc0\x7f") is None


def _frames(n: int, seed: int = 1) -> list[Frame]:
    rng = random.Random(seed)
    return [Frame(rng.randrange(256), i & 0xFF, rng.randbytes(rng.randrange(0, MAX_LEN - 1)))
            for i in range(n)]


def _wire(frames: list[Frame]) -> bytes:
    return b"".join(encode_frame(f.type, f.seq, f.payload) for f in frames)


def test_split_one_byte_at_a_time_and_merged() -> None:
    frames = _frames(50)
    wire = _wire(frames)
    dec = FrameDecoder()
    got: list[Frame] = []
    for b in wire:
        got += dec.feed(bytes([b]))
    assert got == frames
    dec2 = FrameDecoder()
    assert dec2.feed(wire) == frames  # all merged into one chunk
    assert dec.counters.bad_frames_n == dec2.counters.bad_frames_n == 0
    assert dec.counters.frames_n == 50


def test_corrupt_crc_is_counted_and_the_next_frame_decodes() -> None:
    frames = _frames(3)
    wire = bytearray(_wire(frames))
    first_len = OVERHEAD_N + len(frames[0].payload)
    wire[first_len - 1] ^= 0x01  # last CRC byte of the first frame
    dec = FrameDecoder()
    assert dec.feed(bytes(wire)) == frames[1:]
    assert dec.counters.bad_frames_n == 1
    assert dec.counters.consecutive_bad_n == 0  # a good frame came after
    assert dec.counters.resyncs_n >= 1


def test_consecutive_bad_frames_count_up_until_a_good_one() -> None:
    good = encode_frame(1, 1, b"ok")
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    dec = FrameDecoder()
    dec.feed(bytes(bad) * 4)
    assert dec.counters.consecutive_bad_n == 4
    assert dec.feed(good) == [Frame(1, 1, b"ok")]
    assert dec.counters.consecutive_bad_n == 0
    assert dec.counters.bad_frames_n == 4


def test_garbage_between_frames_and_a_false_sync() -> None:
    frames = _frames(4, seed=2)
    parts = [b"\x00\xff garbage \xa5", encode_frame(frames[0].type, frames[0].seq,
                                                    frames[0].payload),
             b"\xa5\x5a\xff", encode_frame(frames[1].type, frames[1].seq, frames[1].payload),
             b"\xa5\x5a\x05\x01", _wire(frames[2:])]
    dec = FrameDecoder()
    out = dec.feed(b"".join(parts)) + dec.feed(b"\x00" * (MAX_LEN + OVERHEAD_N))
    assert out == frames
    assert dec.counters.bad_frames_n >= 2
    assert dec.counters.discarded_bytes_n > 10


def test_memory_is_bounded_without_sync() -> None:
    dec = FrameDecoder()
    for _ in range(100):
        dec.feed(b"\x00" * 10_000)
    assert len(dec._buf) <= 1
    assert dec.counters.discarded_bytes_n == 1_000_000


@FUZZ
@given(st.lists(st.binary(max_size=200), max_size=20))
def test_fuzz_arbitrary_bytes_never_raise(chunks: list[bytes]) -> None:
    dec = FrameDecoder()
    for chunk in chunks:
        for frame in dec.feed(chunk):
            assert 0 <= frame.type <= 255 and len(frame.payload) <= MAX_LEN - 2
        assert len(dec._buf) <= MAX_LEN + OVERHEAD_N


def _is_subsequence(needles: list[Frame], haystack: list[Frame]) -> bool:
    it = iter(haystack)
    return all(any(n == h for h in it) for n in needles)


@FUZZ
@given(st.lists(st.tuples(st.binary(max_size=40), st.integers(0, 255), st.binary(max_size=30)),
                min_size=1, max_size=12),
       st.binary(max_size=40), st.integers(1, 64))
def test_fuzz_frames_in_garbage_are_all_recovered(
        items: list[tuple[bytes, int, bytes]], tail: bytes, chunk_n: int) -> None:
    frames = [Frame(t, i & 0xFF, p) for i, (_, t, p) in enumerate(items)]
    wire = b"".join(g + encode_frame(f.type, f.seq, f.payload)
                    for (g, _, _), f in zip(items, frames, strict=True))
    # Trailing traffic flushes a false sync that may still be waiting for its length.
    wire += tail + b"\x00" * (MAX_LEN + OVERHEAD_N)
    dec = FrameDecoder()
    got: list[Frame] = []
    for i in range(0, len(wire), chunk_n):
        got += dec.feed(wire[i:i + chunk_n])
    assert _is_subsequence(frames, got)


@FUZZ
@given(st.binary(max_size=64))
def test_fuzz_payload_parsers_never_raise(payload: bytes) -> None:
    for parse in (parse_sensor_sample, parse_feed, parse_heartbeat, parse_status):
        parse(payload)


def test_agent_faults_are_described_by_name() -> None:
    assert AgentFault.NONE.describe() == "none"
    assert (AgentFault.DEADMAN | AgentFault.RATE_LIMITED).describe() == "DEADMAN|RATE_LIMITED"
    # A bit a newer agent sets is still shown, not dropped.
    assert AgentFault(0x8002).describe() == "LINK_LOST|0x8000"
