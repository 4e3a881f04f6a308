"""AMS framing, ADS payloads and the notification stream: round trips and fuzzing."""

from __future__ import annotations

import contextlib
import struct
from collections.abc import Callable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fcpd.drivers.ads import commands as cmd
from fcpd.drivers.ads.ams import (
    STATE_REQUEST,
    STATE_RESPONSE,
    AmsAddress,
    AmsDecodeError,
    AmsFrame,
    AmsHeader,
    AmsStreamDecoder,
    Command,
    NetId,
    decode_frame,
    encode_frame,
)
from fcpd.drivers.ads.notification import (
    FILETIME_UNIX_EPOCH,
    NotificationSample,
    NotificationStamp,
    decode_notification_stream,
    encode_notification_stream,
    filetime_to_unix_s,
    unix_s_to_filetime,
)
from fcpd.drivers.ads.plctypes import StructLayout, decode_value, encode_value

# Derandomized: the same examples on every run, so a failure reproduces.
FUZZ = settings(derandomize=True, deadline=None, max_examples=100)

PLC = AmsAddress(NetId.parse("5.6.7.8.1.1"), 851)
PC = AmsAddress(NetId.parse("10.0.0.2.1.1"), 30000)

net_ids = st.tuples(*[st.integers(0, 255)] * 6).map(NetId)
addresses = st.builds(AmsAddress, net_ids, st.integers(0, 65535))
u32 = st.integers(0, 2**32 - 1)


def test_header_bytes_match_the_spec_layout() -> None:
    # ReadState request from 10.0.0.2.1.1:30000 to 5.6.7.8.1.1:851, invoke id 7.
    raw = encode_frame(PLC, PC, Command.READ_STATE, STATE_REQUEST, 7)
    assert raw.hex() == (
        "0000" "20000000"  # AMS/TCP: reserved, length 32
        "050607080101" "5303"  # target NetId, port 851
        "0a0000020101" "3075"  # source NetId, port 30000
        "0400" "0400"  # command 4, flags: request
        "00000000" "00000000" "07000000"  # data length, error code, invoke id
    )
    frame = decode_frame(raw)
    assert frame.header.target == PLC and frame.header.source == PC
    assert frame.header.invoke_id == 7 and not frame.header.is_response


@FUZZ
@given(addresses, addresses, st.sampled_from(list(Command)),
       st.sampled_from([STATE_REQUEST, STATE_RESPONSE]), u32, u32, st.binary(max_size=300))
def test_frame_round_trip(target: AmsAddress, source: AmsAddress, command: Command,
                          flags: int, invoke: int, error: int, data: bytes) -> None:
    raw = encode_frame(target, source, command, flags, invoke, data, error_code=error)
    frame = decode_frame(raw)
    assert frame.header == AmsHeader(target, source, command, flags, len(data), error, invoke)
    assert frame.data == data


@FUZZ
@given(st.binary(max_size=200))
def test_decode_frame_raises_only_its_error(raw: bytes) -> None:
    with contextlib.suppress(AmsDecodeError):
        decode_frame(raw)


@FUZZ
@given(st.binary(max_size=40))
def test_header_decode_raises_only_its_error(raw: bytes) -> None:
    with contextlib.suppress(AmsDecodeError):
        AmsHeader.decode(raw)


@FUZZ
@given(st.lists(st.binary(max_size=64), max_size=20))
def test_stream_decoder_never_raises_on_bytes(chunks: list[bytes]) -> None:
    d = AmsStreamDecoder()
    for c in chunks:
        d.feed(c)
    assert d.buffered <= sum(map(len, chunks))


def _frames(n: int) -> list[bytes]:
    return [encode_frame(PC, PLC, Command.READ, STATE_RESPONSE, i, bytes([i]) * i)
            for i in range(1, n + 1)]


def _feed_in_pieces(d: AmsStreamDecoder, wire: bytes, cuts: list[int]) -> list[AmsFrame]:
    """Every frame ``d`` decodes from ``wire`` fed in pieces of the ``cuts`` sizes, then
    the rest."""
    got = []
    pos = 0
    for c in cuts:
        got += d.feed(wire[pos:pos + c])
        pos += c
    return got + d.feed(wire[pos:])


@FUZZ
@given(st.lists(st.integers(1, 40), max_size=30))
def test_split_and_merged_frames_decode_in_order(cuts: list[int]) -> None:
    wire = b"".join(_frames(5))
    d = AmsStreamDecoder()
    got = _feed_in_pieces(d, wire, cuts)
    assert [f.header.invoke_id for f in got] == [1, 2, 3, 4, 5]
    assert all(f.data == bytes([f.header.invoke_id]) * f.header.invoke_id for f in got)
    assert d.bad_bytes == 0 and d.buffered == 0


# Garbage without zero bytes can never look like the start of a frame (reserved = 0), so
# the decoder must find the good frame right after it.
@FUZZ
@given(st.binary(min_size=1, max_size=200).map(lambda b: b.replace(b"\0", b"\x01")))
def test_good_frames_after_garbage_still_decode(garbage: bytes) -> None:
    good = _frames(2)
    d = AmsStreamDecoder()
    got = d.feed(good[0] + garbage + good[1])
    assert [f.header.invoke_id for f in got] == [1, 2]
    assert d.bad_bytes == len(garbage) and d.resyncs == 1


# Garbage with zeros in it (runs of them too), cut anywhere: the decoder jumps to the next
# place a frame could start (since 2026-12-20; it stepped one byte at a time), and must
# still find every good frame, in whatever pieces it arrives.
@FUZZ
@given(st.lists(st.sampled_from([b"\0", b"\0\0", b"\0" * 7, b"\x01", b"\x20", b"\xff"]),
                max_size=40).map(b"".join),
       st.lists(st.integers(1, 30), max_size=10))
def test_good_frames_after_garbage_with_zeros_decode_however_cut(
        garbage: bytes, cuts: list[int]) -> None:
    good = _frames(3)
    got = _feed_in_pieces(AmsStreamDecoder(), good[0] + garbage + good[1] + good[2], cuts)
    ids = [f.header.invoke_id for f in got]
    assert ids[0] == 1 and ids[-2:] == [2, 3], ids


def test_corrupt_length_is_skipped_and_counted() -> None:
    good = _frames(2)
    bad = bytearray(good[0])
    bad[2] = 0xFF  # TCP length no longer matches the AMS data length
    d = AmsStreamDecoder()
    got = d.feed(bytes(bad) + good[1])
    assert [f.header.invoke_id for f in got] == [2]
    assert d.bad_bytes == len(good[0])


@pytest.mark.parametrize(("text", "why"), [
    ("1.2.3.4.5", "six numbers"), ("1.2.3.4.5.256", "0-255"), ("a.b.c.d.e.f", "six numbers"),
])
def test_net_id_errors_say_what_is_wrong(text: str, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        NetId.parse(text)


stamps_st = st.lists(st.builds(
    NotificationStamp, st.integers(0, 2**64 - 1),
    st.lists(st.builds(NotificationSample, u32, st.binary(max_size=40)), max_size=5)
    .map(tuple)), max_size=5)


@FUZZ
@given(stamps_st)
def test_notification_stream_round_trip(stamps: list[NotificationStamp]) -> None:
    assert decode_notification_stream(encode_notification_stream(stamps)) == stamps


@FUZZ
@given(st.binary(max_size=300))
def test_notification_decoder_raises_only_its_error(raw: bytes) -> None:
    with contextlib.suppress(AmsDecodeError):
        decode_notification_stream(raw)


@FUZZ
@given(stamps_st.filter(bool), st.data())
def test_truncated_notification_stream_is_an_error(stamps: list[NotificationStamp],
                                                   data: st.DataObject) -> None:
    raw = encode_notification_stream(stamps)
    cut = data.draw(st.integers(0, len(raw) - 1))
    # Cut the frame short but keep its length field honest about what is left, so the
    # counts inside are what must be caught.
    body = raw[4:cut] if cut >= 4 else b""
    with pytest.raises(AmsDecodeError):
        decode_notification_stream(struct.pack("<I", len(body)) + body if cut >= 8
                                   else raw[:cut])


def test_notification_bytes_match_the_spec_layout() -> None:
    raw = encode_notification_stream(
        [NotificationStamp(FILETIME_UNIX_EPOCH, (NotificationSample(9, b"\x2a\x00"),))])
    assert raw.hex() == (
        "1a000000" "01000000"  # length 26 (after this field), one stamp
        "00803ed5deb19d01" "01000000"  # FILETIME of 1970-01-01, one sample
        "09000000" "02000000" "2a00"  # handle 9, 2 bytes, data
    )


def test_filetime_conversion() -> None:
    assert filetime_to_unix_s(FILETIME_UNIX_EPOCH + 15_000_000) == 1.5
    assert unix_s_to_filetime(1.5) == FILETIME_UNIX_EPOCH + 15_000_000


DECODERS: list[Callable[[bytes], object]] = [
    cmd.decode_device_info, cmd.decode_read_state, cmd.decode_read_data,
    cmd.decode_symbol_info, cmd.decode_read_request, cmd.decode_write_request,
    cmd.decode_read_write_request, cmd.decode_add_notification_request,
    lambda b: cmd.decode_sum_items(3, b), lambda b: cmd.decode_u32(b, "x"),
    lambda b: cmd.decode_sum_read(b, [cmd.SumItem(1, 2, 3), cmd.SumItem(1, 2, 8)]),
]


@FUZZ
@given(st.binary(max_size=120), st.sampled_from(range(len(DECODERS))))
def test_payload_decoders_raise_only_decode_errors(raw: bytes, i: int) -> None:
    with contextlib.suppress(AmsDecodeError):
        DECODERS[i](raw)


def test_sum_read_layout_errors_first_then_data() -> None:
    items = [cmd.SumItem(0xF005, 1, 2), cmd.SumItem(0xF005, 2, 4), cmd.SumItem(0xF005, 3, 1)]
    count, read_len, write = cmd.sum_read_request(items)
    assert (count, read_len, len(write)) == (3, 12 + 7, 36)
    answer = struct.pack("<3I", 0, 0x710, 0) + b"\x01\x02" + b"\0\0\0\0" + b"\x09"
    assert cmd.decode_sum_read(answer, items) == [(0, b"\x01\x02"), (0x710, b""), (0, b"\x09")]
    with pytest.raises(ValueError, match="1-500"):
        cmd.sum_read_request([])


@FUZZ
@given(st.text(alphabet="ABCDEFGHIJ_.abc019", min_size=1, max_size=20),
       st.text(max_size=10).map(lambda s: s.encode("latin-1", "replace").decode("latin-1")),
       u32, u32, u32)
def test_symbol_info_round_trip(name: str, comment: str, ig: int, io: int, size: int) -> None:
    info = cmd.SymbolInfo(ig, io, size, 5, 8, name, "LREAL", comment)
    assert cmd.decode_symbol_info(cmd.encode_symbol_info(info)) == info


def test_device_info_round_trip_and_short_name() -> None:
    info = cmd.DeviceInfo(3, 1, 4024, "Plc30 App")
    assert cmd.decode_device_info(cmd.device_info_response(info)[4:]) == info
    # pyads's test server sends fewer than 16 name bytes.
    assert cmd.decode_device_info(b"\x01\x02\x03\x00TestServer\0").name == "TestServer"


def test_struct_layout_packs_without_padding() -> None:
    layout = StructLayout([("printing", "BOOL"), ("head_speed_mm_s", "LREAL"), ("_", "BYTE"),
                           ("layer", "DINT")])
    assert layout.size == 1 + 8 + 1 + 4
    raw = layout.encode({"printing": True, "head_speed_mm_s": 12.5, "layer": 3})
    assert layout.decode(raw) == {"printing": True, "head_speed_mm_s": 12.5, "layer": 3}
    with pytest.raises(ValueError, match="layout needs 14"):
        layout.decode(raw[:-1])
    with pytest.raises(ValueError, match="unknown PLC type"):
        StructLayout([("x", "FLOAT")])
    assert decode_value("INT", encode_value("INT", -2)) == -2
