"""The PLC motion monitor over ADS against the fake PLC, and its config validation."""

from __future__ import annotations

import asyncio
import math
import struct
import threading
from typing import Any

import pytest
from pydantic import ValidationError

from fcpd.config import MotionConfig
from fcpd.drivers.ads import LinkState, PlcConfig, PlcMotionMonitor, fakeplc
from fcpd.drivers.ads.ams import Command, IndexGroup
from fcpd.drivers.ads.config import DEFAULT_STRUCT_FIELDS
from fcpd.drivers.ads.fakeplc import (
    FAULT_SYMBOL,
    FakePlc,
    install_motion_symbols,
    tower_motion_source,
)
from fcpd.drivers.ads.plctypes import StructLayout
from fcpd.hal.sim.motion import TowerMotion
from tests.ads_fixtures import FAST, PLC_NET_ID, run, until

LAYOUT = StructLayout(DEFAULT_STRUCT_FIELDS)
SYMBOLS_MOTION: dict[str, Any] = {
    "source": "symbols",
    "printing": {"name": "MAIN.bPrinting", "type": "BOOL"},
    "head_speed_mm_s": {"name": "MAIN.fHeadSpeed", "type": "LREAL", "scale": 1000.0},
    "x_mm": {"name": "MAIN.fPosX", "type": "LREAL"},
    "layer": {"name": "MAIN.nLayer", "type": "DINT"},
    "gcode_line": {"name": "MAIN.nGcodeLine", "type": "DINT"},
}


def _plc() -> tuple[FakePlc, dict[str, Any]]:
    plc = FakePlc(net_id=PLC_NET_ID)
    writers = install_motion_symbols(plc, LAYOUT)
    return plc, writers


def _monitor(port: int, motion: dict[str, Any], **over: Any) -> PlcMotionMonitor:
    return PlcMotionMonitor(PlcConfig(tcp_port=port, motion=motion, **{**FAST, **over}))


def _write_all(writers: dict[str, Any], values: dict[str, Any]) -> None:
    for w in writers.values():
        w(values)


@pytest.mark.parametrize("motion", [
    {"source": "struct", "update": "cyclic", "cycle_s": 0.005},
    {"source": "struct", "update": "on_change"},
    {"source": "struct", "update": "poll", "cycle_s": 0.005},
    {**SYMBOLS_MOTION, "update": "on_change"},
    {**SYMBOLS_MOTION, "update": "poll", "cycle_s": 0.005},
], ids=["struct-cyclic", "struct-on-change", "struct-poll", "symbols-on-change",
        "symbols-poll"])
def test_monitor_maps_plc_values_to_motion_state(motion: dict[str, Any]) -> None:
    async def main() -> None:
        plc, writers = _plc()
        port = await plc.start()
        mon = _monitor(port, motion)
        await mon.start()
        try:
            assert mon.stale() and mon.state().t_s == -math.inf  # nothing received yet
            # Symbols mode scales the PLC's m/s to mm/s; the struct carries mm/s.
            speed = 0.0425 if motion["source"] == "symbols" else 42.5
            _write_all(writers, {"printing": True, "head_speed_mm_s": speed, "x_mm": 3.5,
                                 "y_mm": 0.0, "layer": 7, "gcode_line": 1234})
            await until(lambda: mon.state().layer == 7 and mon.state().printing
                        and mon.snapshot().gcode_line == 1234, what="motion state")
            s = mon.state()
            assert s.head_speed_mm_s == pytest.approx(42.5) and s.x_mm == 3.5
            await until(lambda: not mon.stale(), what="fresh")
            snap = mon.snapshot()
            assert snap.link == LinkState.CONNECTED and snap.plc_running
            assert 0 <= snap.age_s < 0.1
        finally:
            await mon.close()
            await plc.stop()
    run(main)


def test_state_goes_stale_when_the_plc_falls_silent_and_recovers() -> None:
    async def main() -> None:
        plc, writers = _plc()
        port = await plc.start()
        mon = _monitor(port, {"update": "cyclic", "cycle_s": 0.005, "stale_after_s": 0.05})
        await mon.start()
        try:
            _write_all(writers, {"printing": True, "head_speed_mm_s": 10.0})
            await until(lambda: not mon.stale(), what="fresh data")
            plc.silent = True
            took = await until(mon.stale, what="stale")
            assert took < 0.1  # stale_after_s plus one cycle, well inside 200 ms
            assert mon.state().printing  # the last value is kept; staleness says it is old
            await until(lambda: mon.client.state != LinkState.CONNECTED, what="link lost")
            plc.silent = False
            await until(lambda: not mon.stale(), what="fresh again")
        finally:
            await mon.close()
            await plc.stop()
    run(main)


def test_on_change_mode_stays_fresh_through_heartbeats_without_changes() -> None:
    async def main() -> None:
        plc, writers = _plc()
        port = await plc.start()
        mon = _monitor(port, {"update": "on_change", "stale_after_s": 0.08})
        await mon.start()
        try:
            _write_all(writers, {"printing": True, "head_speed_mm_s": 10.0})
            await until(lambda: mon.samples_n >= 1)
            import asyncio
            await asyncio.sleep(0.3)  # nothing changes; heartbeats every 30 ms confirm
            assert not mon.stale() and mon.samples_n <= 2
        finally:
            await mon.close()
            await plc.stop()
    run(main)


def test_state_is_readable_from_another_thread() -> None:
    async def main() -> None:
        import asyncio
        plc, writers = _plc()
        port = await plc.start()
        mon = _monitor(port, {"update": "cyclic", "cycle_s": 0.002})
        await mon.start()
        try:
            _write_all(writers, {"printing": True, "head_speed_mm_s": 1.0})
            await until(lambda: mon.samples_n > 0)
            seen: list[float] = []

            def reader() -> None:
                for _ in range(2000):
                    seen.append(mon.state().head_speed_mm_s)

            t = threading.Thread(target=reader)
            t.start()
            for v in range(2, 30):
                _write_all(writers, {"printing": True, "head_speed_mm_s": float(v)})
                await asyncio.sleep(0.002)
            await asyncio.to_thread(t.join)
            assert all(1.0 <= v < 30 for v in seen)
        finally:
            await mon.close()
            await plc.stop()
    run(main)


def test_fault_flag_is_written_and_reasserted_after_a_plc_restart() -> None:
    async def main() -> None:
        plc, _writers = _plc()
        port = await plc.start()
        mon = _monitor(port, {"update": "on_change"}, fault={"symbol": FAULT_SYMBOL})
        await mon.start()
        try:
            await mon.client.wait_connected(2.0)
            threading.Thread(target=mon.signal_fault, args=(True,)).start()  # from a thread
            await until(lambda: plc.get(FAULT_SYMBOL) is True, what="fault flag set")
            await plc.restart()
            plc.set(FAULT_SYMBOL, False)  # the restarted PLC lost it
            await until(lambda: plc.get(FAULT_SYMBOL) is True, what="fault flag re-set")
            mon.signal_fault(False)  # re-arm: only an explicit clear writes FALSE
            await until(lambda: plc.get(FAULT_SYMBOL) is False, what="fault flag cleared")
            await plc.restart()
            await mon.client.wait_connected(2.0)
            plc.set(FAULT_SYMBOL, True)  # set by the PLC itself: a reconnect leaves it
            await plc.restart()
            await mon.client.wait_connected(2.0)
            assert plc.get(FAULT_SYMBOL) is True
        finally:
            await mon.close()
            await plc.stop()
    run(main)


def test_a_fault_flag_write_the_plc_loses_is_retried_while_the_link_stays_up() -> None:
    # The writer gave up after one failed write and waited for a reconnect that never
    # came: heartbeats were answered, so the PLC was never told to pause.
    from fcpd.drivers.ads.ams import Command

    async def main() -> None:
        plc, _writers = _plc()
        port = await plc.start()
        real = plc._on_request
        dropped: list[int] = []

        def lose_first_write(conn: Any, frame: Any) -> None:
            if frame.header.command == Command.WRITE and not dropped:
                dropped.append(frame.header.invoke_id)  # one request lost on the way
                return
            real(conn, frame)

        plc._on_request = lose_first_write  # type: ignore[method-assign]
        mon = _monitor(port, {"update": "on_change"}, fault={"symbol": FAULT_SYMBOL},
                       request_timeout_s=0.1)
        await mon.start()
        try:
            await mon.client.wait_connected(2.0)
            mon.signal_fault(True)
            await until(lambda: plc.get(FAULT_SYMBOL) is True, what="fault flag set")
            assert dropped and mon.client.counters.reconnects == 0
        finally:
            await mon.close()
            await plc.stop()
    run(main)


def test_fake_plc_serves_tower_motion_on_the_wall_clock() -> None:
    async def main() -> None:
        plc, writers = _plc()
        tower = TowerMotion(MotionConfig())
        plc.serve_motion(tower_motion_source(tower), 0.002, writers)
        port = await plc.start()
        mon = _monitor(port, {"update": "cyclic", "cycle_s": 0.002})
        await mon.start()
        try:
            await until(lambda: mon.samples_n > 50, what="motion samples")
            # Sample for at least 0.6 s of wall clock: a side of the tower takes ~0.35 s, so
            # that spans a corner's braking and acceleration however late the sampling
            # starts. (200 ms once started at cruise on a loaded CI box and saw 5 speeds.)
            speeds = set()
            for _ in range(150):
                speeds.add(round(mon.state().head_speed_mm_s, 3))
                import asyncio
                await asyncio.sleep(0.004)
            assert len(speeds) > 5  # the head brakes and accelerates at a corner
            assert all(0 <= v <= tower.cfg.speed_mm_s for v in speeds)
            assert mon.state().printing
        finally:
            await mon.close()
            await plc.stop()
    run(main)


@pytest.mark.parametrize(("over", "field", "words"), [
    ({"target_net_id": "1.2.3"}, "target_net_id", "six numbers"),
    ({"local_net_id": "1.2.3.4.5.300"}, "local_net_id", "0-255"),
    ({"tcp_port": 0}, "tcp_port", "greater than or equal to 1"),
    ({"reconnect_initial_s": 0.5, "reconnect_max_s": 0.2}, "reconnect_max_s", "at least"),
    ({"heartbeat_interval_s": 0.001}, "heartbeat_interval_s", "0 (off) or at least"),
    ({"bogus": 1}, "bogus", "Extra inputs are not permitted"),
    ({"motion": {"struct_symbol": "MAIN..x"}}, "struct_symbol", "not a PLC symbol name"),
    ({"motion": {"struct_fields": [["layer", "DINT"]]}}, "struct_fields", "'printing'"),
    ({"motion": {"struct_fields": [["printing", "BOOL"], ["head_speed_mm_s", "FLOAT"]]}},
     "struct_fields", "Input should be"),
    ({"motion": {"source": "symbols"}}, "printing", "required when source = 'symbols'"),
    ({"motion": {"cycle_s": 0.2, "stale_after_s": 0.1}}, "stale_after_s", "longer than cycle_s"),
    ({"fault": {"symbol": "bad name"}}, "fault", "not a PLC symbol name"),
])
def test_bad_config_names_the_field(over: dict[str, Any], field: str, words: str) -> None:
    with pytest.raises(ValidationError) as info:
        PlcConfig(**over)
    text = str(info.value)
    assert field in text and words in text, text


def test_config_round_trips_through_toml_shaped_data() -> None:
    cfg = PlcConfig(host="10.0.0.5", target_net_id="10.0.0.5.1.1", local_net_id="10.0.0.2.1.1",
                    motion=SYMBOLS_MOTION, fault={"symbol": "MAIN.bFcpdFault"})
    again = PlcConfig.model_validate(cfg.model_dump())
    assert again == cfg and again.motion.head_speed_mm_s is not None
    assert again.motion.head_speed_mm_s.scale == 1000.0


def test_the_fault_flag_retry_waits_double_up_to_a_second_for_ever() -> None:
    from fcpd.drivers.ads.monitor import fault_retry_delay_s

    assert [fault_retry_delay_s(n) for n in (1, 2, 3, 4, 5)] == pytest.approx(
        [0.1, 0.2, 0.4, 0.8, 1.0])
    assert fault_retry_delay_s(2000) == 1.0  # 2 ** 1999 would overflow


def _busy(plc: FakePlc, what: str, index_group: int, n: int = 0) -> dict[str, int]:
    """Make the fake PLC answer the next ``busy["n"]`` reads or writes (``what``) of
    ``index_group`` with 0x708 (device busy); returns the counter to set."""
    busy = {"n": n}
    real = getattr(plc, what)

    def maybe_busy(ig: int, *args: Any) -> Any:
        if busy["n"] and ig == index_group:
            busy["n"] -= 1
            raise fakeplc._AdsFailError(0x708)
        return real(ig, *args)

    setattr(plc, what, maybe_busy)
    return busy


# -- a motion feed that dies while the link lives (review, 2026-12-20) ------------------
def test_a_motion_symbol_removed_by_a_download_goes_stale_then_comes_back() -> None:
    # on_change: answered heartbeats kept refreshing the state after a download removed
    # the struct (0x710 on re-acquire), so the guard's plc_lost never tripped.
    async def main() -> None:
        plc, writers = _plc()
        port = await plc.start()
        mon = _monitor(port, {"source": "struct", "update": "on_change",
                              "stale_after_s": 0.1})
        await mon.start()
        try:
            _write_all(writers, {"printing": True, "head_speed_mm_s": 42.0, "layer": 7})
            await until(lambda: mon.state().layer == 7 and not mon.stale(), what="fresh")
            removed = plc.symbols.pop("gvl_fcpd.stmotion")
            plc.bump_symbol_version()
            await until(mon.stale, timeout_s=1.0, what="stale after the removal")
            await asyncio.sleep(0.3)  # heartbeats go on; it must stay stale
            assert mon.stale() and mon.link_up
            assert mon.missing_symbols() and "GVL_Fcpd.stMotion" in mon.missing_symbols()[0]
            plc.symbols["gvl_fcpd.stmotion"] = removed  # the next download brings it back
            await until(lambda: not mon.stale(), timeout_s=2.0, what="restored and fresh")
            assert mon.missing_symbols() == []
        finally:
            await mon.close()
            await plc.stop()

    run(main)


def test_a_lost_handle_request_in_an_online_change_is_retried() -> None:
    # The new symbol version was stored before the re-acquisition, so after one lost
    # handle request nothing tried again: no handle, no samples, for good.
    async def main() -> None:
        plc, writers = _plc()
        port = await plc.start()
        real = plc._on_request
        lose = {"n": 0}

        def lossy(conn: Any, frame: Any) -> None:
            h = frame.header
            if (lose["n"] > 0 and h.command == Command.READ_WRITE
                    and struct.unpack_from("<I", frame.data, 0)[0]
                    == IndexGroup.SYM_HANDLE_BY_NAME):
                lose["n"] -= 1
                return  # never answered
            real(conn, frame)

        plc._on_request = lossy  # type: ignore[method-assign]
        mon = _monitor(port, {"source": "struct", "update": "cyclic", "cycle_s": 0.01,
                              "stale_after_s": 0.1})
        await mon.start()
        try:
            _write_all(writers, {"printing": True, "head_speed_mm_s": 10.0})
            await until(lambda: not mon.stale(), what="fresh")
            lose["n"] = 1
            plc.bump_symbol_version()
            await until(mon.stale, timeout_s=1.0, what="stale in the change")
            await until(lambda: not mon.stale(), timeout_s=3.0, what="fresh again")
            assert mon.client.symbol_version == plc.symbol_version and lose["n"] == 0
        finally:
            await mon.close()
            await plc.stop()

    run(main)


def test_the_version_watch_goes_on_after_an_error_answer() -> None:
    # One 0x708 answer to the version poll stopped the watch for the connection: a later
    # online change went unseen.
    async def main() -> None:
        plc, _writers = _plc()
        port = await plc.start()
        busy = _busy(plc, "_read", IndexGroup.SYM_VERSION)
        mon = _monitor(port, {"source": "struct", "update": "cyclic", "cycle_s": 0.01})
        await mon.start()
        try:
            await until(lambda: mon.samples_n > 0, what="samples")
            busy["n"] = 1
            await until(lambda: busy["n"] == 0, what="the error answer")
            plc.bump_symbol_version()
            await until(lambda: mon.client.counters.reacquisitions >= 1, what="re-acquired")
            assert mon.client.symbol_version == plc.symbol_version
        finally:
            await mon.close()
            await plc.stop()

    run(main)


def test_a_field_the_plc_does_not_serve_makes_the_state_stale_not_kept() -> None:
    # source = "symbols": a field whose symbol is missing (a typo at start, or removed by a
    # download) kept its last value, and the other fields' samples kept the state fresh.
    async def main() -> None:
        plc, writers = _plc()
        port = await plc.start()
        typo = {**SYMBOLS_MOTION, "update": "cyclic", "cycle_s": 0.01,
                "printing": {"name": "MAIN.bPrintng", "type": "BOOL"}}
        mon = _monitor(port, typo)
        await mon.start()
        try:
            _write_all(writers, {"printing": True, "head_speed_mm_s": 0.01, "layer": 3})
            await until(lambda: mon.state().layer == 3, what="the other fields")
            await asyncio.sleep(0.3)
            assert mon.stale(), "a state missing a field is never fresh"
            assert [m.split(" (")[0] for m in mon.missing_symbols()] == ["MAIN.bPrintng"]
        finally:
            await mon.close()
            await plc.stop()

    run(main)


def test_the_fault_flag_is_set_again_after_a_reconnect_whose_write_is_refused() -> None:
    # The connect hook wrote the flag once; one error answer (a PLC still starting) left
    # the restarted PLC without it while the monitor wanted it set.
    async def main() -> None:
        plc, _writers = _plc()
        port = await plc.start()
        busy = _busy(plc, "_write", IndexGroup.SYM_VALUE_BY_HANDLE)
        mon = _monitor(port, {"source": "struct", "update": "cyclic", "cycle_s": 0.01},
                       fault={"symbol": FAULT_SYMBOL})
        await mon.start()
        try:
            await mon.client.wait_connected(2.0)
            mon.signal_fault(True)
            await until(lambda: plc.get(FAULT_SYMBOL) is True, what="the flag")
            busy["n"] = 1
            await plc.restart()
            plc.set(FAULT_SYMBOL, False)  # the restarted PLC forgot it
            await until(lambda: busy["n"] == 0, what="the refused write")
            await until(lambda: plc.get(FAULT_SYMBOL) is True, timeout_s=2.0,
                        what="the flag set again")
        finally:
            await mon.close()
            await plc.stop()

    run(main)


def test_an_idle_on_change_state_sampled_with_the_add_answer_becomes_fresh() -> None:
    # A first sample in the same read as the AddNotification answer (a PLC that sends it
    # at once, a busy loop) came before the notification was counted in place; with
    # nothing moving no other sample came, and the state stayed stale for good (start-up
    # then failed with "PLC link not ready").
    async def main() -> None:
        plc, writers = _plc()
        _write_all(writers, {"printing": False, "head_speed_mm_s": 0.0, "layer": 3})
        real = plc._add_note

        def add_note_and_send_at_once(conn: Any, frame: Any) -> Any:
            payload, after = real(conn, frame)
            if after is None:
                return payload, None
            note = plc._notes[max(plc._notes)]

            def now() -> None:
                conn.queue_change(note)
                conn._flush_changes()
            return payload, now

        plc._add_note = add_note_and_send_at_once  # type: ignore[method-assign]
        port = await plc.start()
        mon = _monitor(port, {"source": "struct", "update": "on_change", "cycle_s": 0.01,
                              "stale_after_s": 0.1})
        await mon.start()
        try:
            await until(lambda: not mon.stale(), timeout_s=1.0, what="fresh while idle")
            assert mon.samples_n == 1 and mon.state().layer == 3
        finally:
            await mon.close()
            await plc.stop()

    run(main)


def test_a_symbol_version_not_read_at_connect_is_read_later_and_watched() -> None:
    # One error answer to the connect's version read left the watch off for the whole
    # connection: a later online change went unseen, and heartbeats kept the dead on-change
    # feed fresh.
    async def main() -> None:
        plc, writers = _plc()
        _busy(plc, "_read", IndexGroup.SYM_VERSION, n=1)  # the connect's version read
        port = await plc.start()
        mon = _monitor(port, {"source": "struct", "update": "on_change",
                              "stale_after_s": 0.1})
        await mon.start()
        try:
            _write_all(writers, {"printing": True, "head_speed_mm_s": 5.0, "layer": 2})
            await until(lambda: not mon.stale(), what="fresh")
            await until(lambda: mon.client.symbol_version == plc.symbol_version,
                        what="the version read late")
            plc.bump_symbol_version()  # the online change drops the notification
            await asyncio.sleep(0.3)
            _write_all(writers, {"printing": True, "head_speed_mm_s": 9.0, "layer": 3})
            await until(lambda: mon.state().layer == 3, what="the new registration's sample")
        finally:
            await mon.close()
            await plc.stop()

    run(main)


def test_a_non_finite_field_sample_does_not_block_the_other_fields() -> None:
    # symbols mode: a NaN was kept in the field's value before the publish refused it, so
    # every later sample of the other fields was refused too, until that field changed.
    async def main() -> None:
        plc, writers = _plc()
        port = await plc.start()
        mon = _monitor(port, {**SYMBOLS_MOTION, "update": "on_change"})
        await mon.start()
        try:
            _write_all(writers, {"printing": True, "head_speed_mm_s": 0.01, "x_mm": 1.0,
                                 "layer": 1})
            await until(lambda: mon.state().layer == 1, what="first state")
            plc.set_raw("MAIN.fPosX", struct.pack("<d", math.nan))  # set() refuses NaN
            await until(lambda: mon.bad_samples_n >= 1, what="the NaN refused")
            _write_all(writers, {"layer": 2})
            await until(lambda: mon.state().layer == 2, what="the next field's sample")
            assert mon.state().x_mm == 1.0
        finally:
            await mon.close()
            await plc.stop()
        # The same for a REAL layer field (int(NaN) raised on every later sample).
        plc, writers = _plc()
        plc.add_symbol("MAIN.fLayer", "LREAL", 1.0)
        port = await plc.start()
        motion = {**SYMBOLS_MOTION, "update": "on_change",
                  "layer": {"name": "MAIN.fLayer", "type": "LREAL"}}
        mon = _monitor(port, motion)
        await mon.start()
        try:
            _write_all(writers, {"printing": True, "head_speed_mm_s": 0.01, "x_mm": 1.0})
            await until(lambda: mon.state().layer == 1, what="first state")
            plc.set_raw("MAIN.fLayer", struct.pack("<d", math.nan))
            await until(lambda: mon.bad_samples_n >= 1, what="the NaN layer refused")
            _write_all(writers, {"x_mm": 2.0})
            await until(lambda: mon.state().x_mm == 2.0, what="the next field's sample")
            assert mon.state().layer == 1
        finally:
            await mon.close()
            await plc.stop()

    run(main)
