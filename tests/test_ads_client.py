"""fcpd's ADS client against fcpd's fake PLC over 127.0.0.1: operations and recovery."""

from __future__ import annotations

import asyncio
import struct

import pytest

from fcpd.drivers.ads import (
    AdsClient,
    AdsConnectionError,
    AdsSymbolNotFoundError,
    AdsTimeoutError,
    LinkState,
    TransmissionMode,
)
from fcpd.drivers.ads.ams import AdsState, AmsAddress, IndexGroup
from fcpd.drivers.ads.commands import SumItem
from fcpd.drivers.ads.fakeplc import MEMORY_GROUP
from fcpd.drivers.ads.notification import filetime_to_unix_s
from tests.ads_fixtures import (
    PC_NET_ID,
    PLC_NET_ID,
    fast_config,
    new_plc,
    plc_and_client,
    run,
    until,
)


def _lreal(b: bytes) -> float:
    return float(struct.unpack("<d", b)[0])


def test_device_info_state_handles_and_raw_reads() -> None:
    async def main() -> None:
        async with plc_and_client() as (plc, c):
            assert c.state == LinkState.CONNECTED
            assert str(c.device_info) == "fcpd fake PLC 3.1.4024"
            assert (await c.read_state()).ads_state == AdsState.RUN
            h = await c.get_handle("main.fspeed")  # TwinCAT names ignore case
            assert _lreal(await c.read_by_handle(h, 8)) == 12.5
            await c.write_by_handle(h, struct.pack("<d", -4.25))
            assert plc.get("MAIN.fSpeed") == -4.25
            await c.release_handle(h)
            with pytest.raises(AdsSymbolNotFoundError):
                await c.read_by_handle(h, 8)
            info = await c.read_symbol_info("MAIN.nLayer")
            assert (info.index_group, info.size, info.type_name) == (MEMORY_GROUP, 4, "DINT")
            raw = await c.read(info.index_group, info.index_offset, 4)
            assert struct.unpack("<i", raw)[0] == 3
            assert await c.read_symbol_version() == 1
            # The fake PLC saw fcpd's configured addresses on the wire.
            assert str(c.local) == f"{PC_NET_ID}:30000" and str(c.target) == f"{PLC_NET_ID}:851"
    run(main)


def test_sum_read_by_handle_and_by_address_with_a_failing_item() -> None:
    async def main() -> None:
        async with plc_and_client() as (plc, c):
            syms = [c.symbol("MAIN.fSpeed", 8), c.symbol("MAIN.nLayer", 4),
                    c.symbol("MAIN.bPrinting", 1)]
            speed, layer, printing = await c.sum_read_symbols(syms)
            assert (_lreal(speed), struct.unpack("<i", layer)[0], printing) == (12.5, 3, b"\x01")
            info = await c.read_symbol_info("MAIN.nLayer")
            out = await c.sum_read([SumItem(info.index_group, info.index_offset, 4),
                                    SumItem(IndexGroup.SYM_VALUE_BY_HANDLE, 0xDEAD, 4)])
            assert out[0] == struct.pack("<i", 3)
            assert isinstance(out[1], AdsSymbolNotFoundError)
            assert plc.counters.by_command[9] >= 3
    run(main)


def test_many_requests_in_flight_on_one_connection() -> None:
    async def main() -> None:
        import asyncio
        async with plc_and_client() as (plc, c):
            sym = c.symbol("MAIN.nLayer", 4)
            values = list(range(40))

            async def write_read(v: int) -> int:
                await c.write(MEMORY_GROUP, 100 + 4 * v, struct.pack("<i", v))
                return int(struct.unpack("<i", await c.read(MEMORY_GROUP, 100 + 4 * v, 4))[0])

            plc.memory.extend(bytes(400))
            got = await asyncio.gather(*(write_read(v) for v in values), c.read_symbol(sym))
            assert got[:-1] == values
            assert plc.counters.connections == 1  # one TCP connection for everything
    run(main)


def test_notifications_on_change_and_cyclic_with_filetime() -> None:
    async def main() -> None:
        import time
        async with plc_and_client() as (plc, c):
            seen: list[tuple[int, float]] = []
            ticks: list[bytes] = []
            sym = c.symbol("MAIN.fSpeed", 8)
            await c.subscribe(sym, TransmissionMode.ON_CHANGE, 0.005,
                              lambda ft, d: seen.append((ft, _lreal(d))))
            await c.subscribe(c.symbol("MAIN.nLayer", 4), TransmissionMode.CYCLIC, 0.01,
                              lambda ft, d: ticks.append(d))
            await until(lambda: len(seen) == 1, what="initial on-change value")
            for v in (1.0, 2.0, 3.0):
                plc.set("MAIN.fSpeed", v)
                await until(lambda: seen[-1][1] == v,  # noqa: B023 - awaited at once
                            what=f"value {v}")
            plc.set("MAIN.fSpeed", 3.0)  # unchanged: no notification
            await until(lambda: len(ticks) >= 5, what="cyclic samples")
            assert [v for _, v in seen] == [12.5, 1.0, 2.0, 3.0]
            assert abs(filetime_to_unix_s(seen[-1][0]) - time.time()) < 5.0
            assert set(ticks) == {struct.pack("<i", 3)}
            assert c.counters.unknown_notifications == 0
    run(main)


def test_reconnect_after_plc_restart_re_registers_notifications() -> None:
    async def main() -> None:
        async with plc_and_client() as (plc, c):
            seen: list[float] = []
            sym = c.symbol("MAIN.fSpeed", 8)
            await c.subscribe(sym, TransmissionMode.ON_CHANGE, 0.005,
                              lambda ft, d: seen.append(_lreal(d)))
            await until(lambda: seen == [12.5])
            states: list[LinkState] = []
            c.add_state_listener(states.append)
            await plc.restart(downtime_s=0.05)
            took = await until(lambda: c.state == LinkState.CONNECTED and seen[-1:] == [12.5]
                               and len(seen) == 2, what="reconnect")
            assert states[:2] == [LinkState.DISCONNECTED, LinkState.CONNECTING]
            assert c.counters.reconnects == 1 and took < 2.0
            plc.set("MAIN.fSpeed", 7.0)  # a notification the restarted PLC only has anew
            await until(lambda: seen[-1] == 7.0, what="notification after restart")
            assert _lreal(await c.read_symbol(sym)) == 7.0
    run(main)


def test_symbol_version_change_re_acquires_handles_and_notifications() -> None:
    async def main() -> None:
        async with plc_and_client() as (plc, c):
            seen: list[float] = []
            sym = c.symbol("MAIN.fSpeed", 8)
            await c.subscribe(sym, TransmissionMode.ON_CHANGE, 0.005,
                              lambda ft, d: seen.append(_lreal(d)))
            await until(lambda: seen == [12.5])
            old = sym.handle
            plc.bump_symbol_version()  # online change: old handle answers 0x711
            await until(lambda: c.counters.reacquisitions == 1, what="re-acquisition")
            assert sym.handle != old and c.symbol_version == 2
            plc.set("MAIN.fSpeed", 5.0)
            await until(lambda: seen[-1] == 5.0, what="notification after online change")
            assert c.counters.symbol_version_changes == 1
    run(main)


def test_read_after_online_change_retries_with_a_new_handle() -> None:
    async def main() -> None:
        # No version watch: the 0x711 answer itself must trigger the re-acquisition.
        async with plc_and_client(symbol_version_poll_s=0) as (plc, c):
            sym = c.symbol("MAIN.nLayer", 4)
            await c.read_symbol(sym)
            plc.bump_symbol_version()
            plc.set("MAIN.nLayer", 9)
            assert struct.unpack("<i", await c.read_symbol(sym))[0] == 9
            assert c.counters.reacquisitions == 1
    run(main)


def test_heartbeat_loss_after_three_misses() -> None:
    async def main() -> None:
        async with plc_and_client() as (plc, c):
            plc.silent = True  # TCP stays up; the PLC answers nothing
            took = await until(lambda: c.state != LinkState.CONNECTED, what="heartbeat loss")
            assert c.counters.heartbeat_misses == 3 and c.counters.heartbeat_losses == 1
            # 3 misses of 30 ms each: 90-120 ms after the silence began, plus scheduling.
            assert 0.08 <= took <= 0.3
            assert "3 heartbeats" in (c.last_error or "")
            plc.silent = False
            await c.wait_connected(2.0)
            assert c.counters.reconnects == 1
    run(main)


def test_a_runtime_gone_behind_an_answering_router_is_not_in_run() -> None:
    # The router answers ReadState with 0x6 (no runtime on that port) once the PLC runtime
    # has stopped: alive, but the status kept the last answer's RUN.
    async def main() -> None:
        async with plc_and_client() as (plc, c):
            assert c.device_state is not None and c.device_state.ads_state == AdsState.RUN
            plc.address = AmsAddress(plc.address.net_id, plc.address.port + 1)
            await until(lambda: c.device_state is None, what="no device state")
            assert c.state == LinkState.CONNECTED  # an answer still proves the router
    run(main)


def test_symbol_not_found_message_names_the_symbol() -> None:
    async def main() -> None:
        async with plc_and_client() as (_plc, c):
            with pytest.raises(AdsSymbolNotFoundError,
                               match=r"symbol 'MAIN\.bNope' not found.*check the name"):
                await c.get_handle("MAIN.bNope")
            # A registered symbol with a wrong name leaves the link up and says why.
            bad = c.symbol("MAIN.typo", 4)
            with pytest.raises(AdsSymbolNotFoundError, match=r"MAIN\.typo"):
                await c.read_symbol(bad)
            assert c.state == LinkState.CONNECTED and bad.error is not None
    run(main)


def test_missing_route_times_out_with_a_message_naming_the_net_ids() -> None:
    async def main() -> None:
        # The PLC has a route only for another NetId: it ignores fcpd, as TwinCAT does.
        plc = new_plc(allowed_net_ids=["1.1.1.1.1.1"])
        port = await plc.start()
        c = AdsClient(fast_config(port, fail_after_attempts=2))
        await c.start()
        try:
            await until(lambda: c.state == LinkState.FAILED, what="failed state")
            msg = c.last_error or ""
            assert f"route on the PLC for local NetId {PC_NET_ID}" in msg
            assert f"target NetId {PLC_NET_ID} and port 851" in msg
            with pytest.raises(AdsConnectionError, match="not connected"):
                await c.read_state()
        finally:
            await c.close()
            await plc.stop()
    run(main)


def test_wrong_target_port_and_net_id_say_what_to_check() -> None:
    async def main() -> None:
        plc = new_plc()
        port = await plc.start()
        for over, expect in (({"target_port": 852}, "check target_port"),
                             ({"target_net_id": "5.6.7.9.1.1"}, "check target_net_id")):
            c = AdsClient(fast_config(port, **over))
            await c.start()
            try:
                await until(lambda: c.counters.connect_failures >= 1)  # noqa: B023
                assert expect in (c.last_error or ""), c.last_error
            finally:
                await c.close()
        await plc.stop()
    run(main)


def test_connection_refused_backs_off_and_connects_when_the_plc_appears() -> None:
    async def main() -> None:
        import socket
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()  # nothing listens here now
        c = AdsClient(fast_config(port))
        await c.start()
        try:
            await until(lambda: c.counters.connect_failures >= 3, what="failed connects")
            # The errno's meaning, as docs/ads.md's table says (asyncio's text said
            # "Connect call failed", until 2026-12-20).
            assert f"cannot connect to 127.0.0.1:{port}: Connection refused" in (c.last_error or "")
            assert c.state in (LinkState.DISCONNECTED, LinkState.CONNECTING)
            plc = new_plc(port=port)
            await plc.start()
            took = await until(lambda: c.state == LinkState.CONNECTED, what="connect")
            assert took < 0.5  # back-off capped at 0.1 s in this config
            assert c.counters.reconnects == 0 and c.counters.connects == 1
            await plc.stop()
        finally:
            await c.close()
    run(main)


def test_request_timeout_counts_and_names_the_request() -> None:
    async def main() -> None:
        async with plc_and_client(heartbeat_interval_s=0) as (plc, c):
            plc.silent = True
            with pytest.raises(AdsTimeoutError, match=r"^ReadDeviceInfo: no answer"):
                await c.read_device_info()
            assert c.counters.timeouts == 1
            assert c.state == LinkState.CONNECTED  # without heartbeat, one timeout is no loss
    run(main)


def test_no_net_id_is_derived_from_an_ipv6_address() -> None:
    # Reached over IPv6 without local_net_id, the ValueError of the derivation ended the
    # client's supervisor with its socket open, and close() raised it.
    from fcpd.drivers.ads.client import net_id_of_local_address

    assert str(net_id_of_local_address("10.0.0.7")) == "10.0.0.7.1.1"
    with pytest.raises(AdsConnectionError, match=r"set \[links\.plc\] local_net_id"):
        net_id_of_local_address("::1")


@pytest.mark.parametrize("known_version", [None, 7])
def test_a_version_poll_that_times_out_sends_nothing_more(known_version: int | None) -> None:
    # No answer is the heartbeat's business: the poll sends no restore requests on a link
    # that is timing out (a refactor had made a timeout fall through to them).
    async def main() -> None:
        client = AdsClient(fast_config(1, symbol_version_poll_s=0.01))
        conn = object()
        client._conn = conn  # type: ignore[assignment]
        client.symbol_version = known_version
        restores: list[int] = []

        async def no_answer() -> int:
            raise AdsTimeoutError("no answer")

        async def restore() -> None:
            restores.append(1)

        client.read_symbol_version = no_answer  # type: ignore[method-assign]
        client.missing = lambda: ["MAIN.x"]  # type: ignore[method-assign]
        client._restore_missing = restore  # type: ignore[method-assign]
        watch = asyncio.create_task(client._version_watch(conn))  # type: ignore[arg-type]
        await asyncio.sleep(0.1)
        client._conn = None
        await asyncio.wait_for(watch, 1.0)
        assert restores == []
    run(main)
