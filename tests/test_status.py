"""The status endpoint over real loopback HTTP: endpoints, metrics, hostile clients."""

from __future__ import annotations

import asyncio
import json
import math
import time
from pathlib import Path
from typing import Any

import pytest
from prometheus_client.parser import text_string_to_metric_families

from fcpd.metrics import CONTENT_TYPE
from fcpd.status import StatusServer
from fcpd.status_cookie import CookieError, read_cookie
from tests.linkkit import wait_for
from tests.statuskit import (
    FakeDaemon,
    current_umask,
    daemon_snapshot,
    faulted_snapshot,
    http,
    parse_response,
    raw_request,
    serving,
)

Samples = dict[str, dict[tuple[tuple[str, str], ...], float]]


def parse_metrics(text: str) -> tuple[Samples, dict[str, str]]:
    """Sample name -> {sorted labels: value}, and family name -> type."""
    samples: Samples = {}
    types: dict[str, str] = {}
    for family in text_string_to_metric_families(text):
        types[family.name] = family.type
        for s in family.samples:
            samples.setdefault(s.name, {})[tuple(sorted(s.labels.items()))] = s.value
    return samples, types


def run(coro: Any) -> Any:
    return asyncio.run(coro)


def test_status_serves_the_daemons_snapshot_as_json() -> None:
    fake = FakeDaemon(daemon_snapshot())

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm) as (_, port):
            code, headers, body = await http(port, "GET", "/status?verbose=1")
            assert code == 200
            assert headers["content-type"] == "application/json"
            assert headers["connection"] == "close"
            assert json.loads(body) == fake.snap
            # HEAD: the same head, no body.
            code, headers, body = await http(port, "HEAD", "/status")
            assert (code, body) == (200, b"") and int(headers["content-length"]) > 100

    run(main())


def test_nan_in_the_snapshot_is_null_in_the_json() -> None:
    fake = FakeDaemon(faulted_snapshot())

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm) as (_, port):
            code, _, body = await http(port, "GET", "/status")
            assert code == 200
            status = json.loads(body)  # strict JSON: NaN would not be valid
            assert status["loop"]["period_mean_s"] is None
            assert status["fault"]["kind"] == "hard_force_limit"

    run(main())


def test_metrics_parse_back_to_the_snapshot_values() -> None:
    snap = daemon_snapshot()
    fake = FakeDaemon(snap)

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm) as (_, port):
            code, headers, body = await http(port, "GET", "/metrics")
            assert code == 200
            assert headers["content-type"] == CONTENT_TYPE
            samples, types = parse_metrics(body.decode())
            assert types["fcpd_loop_ticks"] == "counter"
            assert types["fcpd_gain"] == "gauge"
            assert samples["fcpd_state"] == {
                (("state", "armed"),): 1.0, (("state", "disarmed"),): 0.0,
                (("state", "faulted"),): 0.0}
            assert samples["fcpd_fault_active"] == {(): 0.0}
            one = {name: values[()] for name, values in samples.items() if () in values}
            assert one["fcpd_loop_ticks_total"] == snap["loop"]["ticks"]
            assert one["fcpd_loop_missed_cycles_total"] == snap["loop"]["missed_cycles"]
            assert one["fcpd_loop_period_mean_seconds"] == snap["loop"]["period_mean_s"]
            assert one["fcpd_loop_jitter_max_seconds"] == snap["loop"]["jitter_max_s"]
            assert one["fcpd_windows_completed_total"] == snap["window"]["completed"] == 2
            assert one["fcpd_windows_aborted_total"] == snap["window"]["aborted"]
            assert one["fcpd_windows_retried_total"] == snap["window"]["retried"] == 0
            assert one["fcpd_force_newtons"] == snap["force"]["last_n"]
            assert one["fcpd_reference_force_newtons"] == snap["reference_n"]
            assert one["fcpd_feed_mm3_per_second"] == snap["force"]["feed_mm3_s"]
            assert one["fcpd_oscillation_rms_newtons"] == snap["force"]["oscillation_rms_n"]
            assert one["fcpd_best_rmse_newtons"] == snap["best"]["rmse_n"]
            assert (one["fcpd_last_window_rmse_newtons"]
                    == snap["window"]["last_scored"]["rmse_n"])
            assert one["fcpd_tuner_observations"] == snap["tuner"]["observations"]
            for gain, value in snap["gains"].items():
                assert samples["fcpd_gain"][(("gain", gain),)] == value
            for gain, value in snap["best"]["gains"].items():
                assert samples["fcpd_best_gain"][(("gain", gain),)] == value
            for link in ("sensor", "feed", "motion"):
                assert samples["fcpd_link_up"][(("link", link),)] == 1.0
            assert samples["fcpd_link_bad_frames_in_row"] == {(("link", "sensor"),): 0.0}
            # Every fault kind has a series from the start, at 0.
            assert samples["fcpd_faults_total"][(("kind", "sensor_dropout"),)] == 0.0
            assert samples["fcpd_window_aborts_total"][(("reason", "oscillation"),)] == 0.0

    run(main())


def test_metrics_of_a_faulted_daemon_and_generic_link_counters() -> None:
    fake = FakeDaemon(faulted_snapshot())

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm) as (_, port):
            _, _, body = await http(port, "GET", "/metrics")
            samples, _ = parse_metrics(body.decode())
            assert samples["fcpd_state"][(("state", "faulted"),)] == 1.0
            assert samples["fcpd_state"][(("state", "armed"),)] == 0.0
            assert samples["fcpd_fault_active"] == {(): 1.0}
            assert samples["fcpd_faults_total"][(("kind", "hard_force_limit"),)] == 2.0
            assert samples["fcpd_faults_total"][(("kind", "sensor_dropout"),)] == 1.0
            assert samples["fcpd_window_aborts_total"][(("reason", "oscillation"),)] == 5.0
            assert samples["fcpd_windows_retried_total"][()] == 1.0
            assert samples["fcpd_link_up"][(("link", "sensor"),)] == 0.0
            assert samples["fcpd_link_reconnects_n"] == {(("link", "sensor"),): 3.0}
            assert samples["fcpd_link_bad_frames_n"] == {(("link", "sensor"),): 17.0}
            # Strings and None are not metrics; NaN is left out, not exported.
            assert not any(name.startswith(("fcpd_link_state", "fcpd_link_last_error"))
                           for name in samples)
            assert "fcpd_loop_period_mean_seconds" not in samples

    run(main())


def test_healthz_is_ok_until_a_fault() -> None:
    fake = FakeDaemon(faulted_snapshot())

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm) as (_, port):
            assert await http(port, "GET", "/healthz") == (
                503, {"content-type": "text/plain; charset=utf-8", "content-length": "26",
                      "cache-control": "no-store", "connection": "close"},
                b"faulted: hard_force_limit\n")
            code, _, body = await http(port, "POST", "/rearm")
            assert (code, json.loads(body)) == (200, {"armed": True})
            assert fake.rearm_calls == 1
            code, _, body = await http(port, "GET", "/healthz")
            assert (code, body) == (200, b"ok\n")

    run(main())


def test_a_refused_rearm_is_409_with_the_reason() -> None:
    fake = FakeDaemon(faulted_snapshot(), refuse="no force samples are arriving")

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm) as (_, port):
            code, headers, body = await http(port, "POST", "/rearm")
            assert code == 409 and headers["content-type"] == "application/json"
            assert json.loads(body) == {"armed": False,
                                        "reason": "no force samples are arriving"}
            _, _, body = await http(port, "GET", "/status")
            assert json.loads(body)["state"] == "faulted"

    run(main())


def test_rearm_needs_the_cookies_secret(tmp_path: Path) -> None:
    fake = FakeDaemon(faulted_snapshot())
    cookie = tmp_path / "state" / "status.cookie"  # its directory is made for it

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm, cookie_path=cookie) as (server, port):
            assert server.cookie_path == cookie
            assert cookie.stat().st_mode & 0o777 == 0o640 & ~current_umask()
            token = read_cookie(cookie)
            # No secret: 401 with the challenge, naming the file; nothing re-armed.
            code, headers, body = await http(port, "POST", "/rearm")
            assert (code, headers["www-authenticate"]) == (401, "Bearer")
            assert str(cookie) in body.decode() and "fcpd rearm" in body.decode()
            # A wrong one, another scheme, the secret with a byte more: 403 or 401.
            for header, want in ((f"Bearer {'0' * len(token)}", 403),
                                 (f"Bearer {token}0", 403), (f"Basic {token}", 403),
                                 ("Bearer", 403)):
                code, _, body = await http(port, "POST", "/rearm",
                                           f"Authorization: {header}\r\n")
                assert code == want, (header, code, body)
            assert fake.rearm_calls == 0 and server.unauthorised_n == 5
            # The reads need nothing.
            code, _, body = await http(port, "GET", "/status")
            assert code == 200 and json.loads(body)["state"] == "faulted"
            # The secret, in either case of the scheme's name: re-armed.
            code, _, body = await http(port, "POST", "/rearm",
                                       f"Authorization: bearer {token}\r\n")
            assert (code, json.loads(body)) == (200, {"armed": True})
            assert fake.rearm_calls == 1
        assert not cookie.exists()  # removed at close

    run(main())


def test_each_start_has_a_new_secret_and_a_stop_keeps_a_newer_one(tmp_path: Path) -> None:
    fake = FakeDaemon(faulted_snapshot())
    cookie = tmp_path / "status.cookie"

    async def main() -> None:
        first = StatusServer("127.0.0.1", 0, fake.snapshot, fake.rearm, cookie_path=cookie)
        first_port = await first.start()
        old = read_cookie(cookie)
        # A second server on a taken port fails before it writes: the cookie is kept.
        taken = StatusServer("127.0.0.1", first_port, fake.snapshot, fake.rearm,
                             cookie_path=cookie)
        with pytest.raises(OSError):
            await taken.start()
        assert read_cookie(cookie) == old
        await first.close()
        assert not cookie.exists()
        # A restart: the old secret is worth nothing.
        async with serving(fake.snapshot, fake.rearm, cookie_path=cookie) as (_, port):
            new = read_cookie(cookie)
            assert new != old
            code, _, _ = await http(port, "POST", "/rearm", f"Authorization: Bearer {old}\r\n")
            assert code == 403 and fake.rearm_calls == 0
            # A second daemon configured with the same file takes it over; when the
            # first stops, the second's secret stays.
            later = StatusServer("127.0.0.1", 0, fake.snapshot, fake.rearm,
                                 cookie_path=cookie)
            await later.start()
            newest = read_cookie(cookie)
            assert newest != new
        assert read_cookie(cookie) == newest
        await later.close()
        assert not cookie.exists()
        # The default names the file by the port bound (two daemons, two files).
        by_port = StatusServer("127.0.0.1", 0, fake.snapshot, fake.rearm,
                               cookie_path=lambda p: tmp_path / f"status-{p}.cookie")
        port = await by_port.start()
        assert by_port.cookie_path == tmp_path / f"status-{port}.cookie"
        assert read_cookie(by_port.cookie_path)
        await by_port.close()

    run(main())


def test_a_cookie_that_cannot_be_written_means_no_endpoint(tmp_path: Path) -> None:
    fake = FakeDaemon(faulted_snapshot())
    (tmp_path / "file").write_text("not a directory\n")

    async def main() -> None:
        server = StatusServer("127.0.0.1", 0, fake.snapshot, fake.rearm,
                              cookie_path=tmp_path / "file" / "status.cookie")
        with pytest.raises(CookieError, match=r"cannot write the status cookie .*file"):
            await server.start()
        assert server._server is None  # closed: it answers nothing

    run(main())
    # Not a cookie of ours: refused without echoing what the file holds.
    bad = tmp_path / "bad.cookie"
    bad.write_text("s3cret-of-something-else\n")
    with pytest.raises(CookieError, match="is not a status cookie") as exc:
        read_cookie(bad)
    assert "s3cret" not in str(exc.value)


def test_unknown_paths_and_wrong_methods() -> None:
    fake = FakeDaemon(daemon_snapshot())

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm) as (_, port):
            code, _, body = await http(port, "GET", "/nope")
            assert code == 404 and b"/status" in body
            code, headers, _ = await http(port, "GET", "/rearm")  # re-arm is never a GET
            assert (code, headers["allow"]) == (405, "POST")
            code, headers, _ = await http(port, "DELETE", "/metrics")
            assert (code, headers["allow"]) == (405, "GET, HEAD")
        assert fake.rearm_calls == 0

    run(main())


def test_a_web_page_can_neither_rearm_nor_read_it() -> None:
    # Loopback kept other machines out, not a page in a browser on this one: a no-cors
    # fetch POST (no preflight) re-armed the extruder, and a rebound DNS name could read
    # the status.
    fake = FakeDaemon(faulted_snapshot())

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm) as (server, port):
            page = [
                b"POST /rearm HTTP/1.1\r\nHost: 127.0.0.1:%d\r\nOrigin: https://evil.example"
                b"\r\nContent-Type: text/plain\r\nContent-Length: 0\r\n\r\n" % port,
                b"POST /rearm HTTP/1.1\r\nHost: 127.0.0.1:%d\r\nSec-Fetch-Site: cross-site"
                b"\r\n\r\n" % port,
                b"GET /status HTTP/1.1\r\nHost: evil.example:%d\r\n\r\n" % port,
                b"POST /rearm HTTP/1.1\r\nHost: rebound.example\r\n\r\n",
            ]
            for data in page:
                code, _, body = parse_response(await raw_request(port, data))
                assert code == 403, (data[:60], body)
            assert fake.rearm_calls == 0
            # What fcpd rearm, curl and Prometheus send still works, IPv6 and localhost too.
            for host in (b"127.0.0.1:%d" % port, b"localhost:%d" % port, b"[::1]:%d" % port,
                         b"localhost"):
                code, _, _ = parse_response(await raw_request(
                    port, b"GET /status HTTP/1.1\r\nHost: " + host + b"\r\n\r\n"))
                assert code == 200, host
            code, _, _ = await http(port, "POST", "/rearm")
            assert code == 200 and fake.rearm_calls == 1
            assert server.rejected_n == len(page)

    run(main())


def test_malformed_and_oversized_requests_get_an_answer_and_the_server_goes_on() -> None:
    fake = FakeDaemon(daemon_snapshot())

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm) as (server, port):
            cases = [
                (b"garbage\r\n\r\n", 400),
                (b"GET /status\r\n\r\n", 400),
                (b"GET /status HTTP/1.1\r\nno colon here\r\n\r\n", 400),
                (b"GET /status HTTP/1.1\r\nHost: \xff\xfe\r\n\r\n", 400),
                (b"GET /status HTTP/1.1\r\nContent-Length: -5\r\n\r\n", 400),
                (b"GET /status HTTP/1.1\r\nX-Big: " + b"a" * 20_000 + b"\r\n\r\n", 431),
                (b"POST /rearm HTTP/1.1\r\nContent-Length: 1000000\r\n\r\n", 413),
                # Past Python's 4300-digit int() limit: it escaped with no answer.
                (b"POST /rearm HTTP/1.1\r\nContent-Length: " + b"9" * 5000 + b"\r\n\r\n",
                 413),
                (b"POST /rearm HTTP/1.1\r\nContent-Length: " + b"0" * 4400 + b"2000\r\n\r\n",
                 413),
                (b"GET /nowhere HTTP/1.1\r\nContent-Length: 0000000000002\r\n\r\n{}", 404),
                (b"POST /rearm HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n", 501),
            ]
            for data, expected in cases:
                code, _, _ = parse_response(await raw_request(port, data))
                assert code == expected, data[:40]
            # A client that hangs up half-way through its request.
            _, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.write(b"GET /sta")
            await writer.drain()
            writer.close()
            await writer.wait_closed()
            # A small body on POST /rearm is read and ignored.
            answer = await raw_request(
                port, b"POST /rearm HTTP/1.1\r\nContent-Length: 2\r\n\r\n{}")
            assert parse_response(answer)[0] == 200
            assert fake.rearm_calls == 1  # the refused requests never re-armed
            code, _, body = await http(port, "GET", "/status")
            assert code == 200 and json.loads(body) == fake.snap
            assert server.rejected_n == sum(code != 404 for _, code in cases)

    run(main())


def test_a_silent_client_times_out_and_does_not_block_others() -> None:
    fake = FakeDaemon(daemon_snapshot())

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm, read_timeout_s=0.5) as (_, port):
            silent_reader, silent_writer = await asyncio.open_connection("127.0.0.1", port)
            t0 = time.monotonic()
            code, _, _ = await http(port, "GET", "/metrics")
            assert code == 200 and time.monotonic() - t0 < 0.4  # not behind the silent one
            async with asyncio.timeout(3.0):
                answer = await silent_reader.read()
            elapsed_s = time.monotonic() - t0
            assert parse_response(answer)[0] == 408
            assert 0.3 < elapsed_s < 2.0
            silent_writer.close()
            await silent_writer.wait_closed()

    run(main())


def test_connections_over_the_cap_are_refused_at_once() -> None:
    fake = FakeDaemon(daemon_snapshot())

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm, read_timeout_s=1.0,
                           max_connections=2) as (_, port):
            held = [await asyncio.open_connection("127.0.0.1", port) for _ in range(2)]
            await asyncio.sleep(0.05)  # let the server accept both
            code, _, _ = await http(port, "GET", "/status")
            assert code == 503
            for reader, writer in held:  # each is let go at its deadline
                async with asyncio.timeout(3.0):
                    assert parse_response(await reader.read())[0] == 408
                writer.close()
                await writer.wait_closed()
            code, _, _ = await http(port, "GET", "/status")
            assert code == 200

    run(main())


def test_refused_connections_hold_no_slot() -> None:
    # A client reconnecting in a loop while the cap is full: each refusal lingered 0.5 s
    # inside the cap, so slots freed by others went to the refusals and every legitimate
    # request was refused too.
    fake = FakeDaemon(daemon_snapshot())

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm, max_connections=2) as (_, port):
            held = [await asyncio.open_connection("127.0.0.1", port) for _ in range(2)]
            await asyncio.sleep(0.05)
            # Refused, and kept open (the server lingers on each for LINGER_S).
            refused = [await asyncio.open_connection("127.0.0.1", port) for _ in range(3)]
            for reader, _ in refused:
                assert (await reader.readuntil(b"\r\n")).startswith(b"HTTP/1.1 503")
            for _, writer in held:
                writer.close()
                await writer.wait_closed()
            await asyncio.sleep(0.05)  # the server sees the two hang up
            code, _, _ = await http(port, "GET", "/status")
            assert code == 200
            for _, writer in refused:
                writer.close()
                await writer.wait_closed()

    run(main())


def test_a_failing_snapshot_is_a_500_not_a_dead_server() -> None:
    calls = {"n": 0}

    def snapshot() -> dict[str, Any]:
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("boom")
        return daemon_snapshot()

    async def main() -> None:
        async with serving(snapshot, lambda: None) as (_, port):
            code, _, body = await http(port, "GET", "/status")
            assert code == 500 and b"boom" in body
            code, _, _ = await http(port, "GET", "/status")
            assert code == 200

    run(main())


def test_close_drops_connections_in_progress_and_frees_the_port() -> None:
    fake = FakeDaemon(daemon_snapshot())

    async def main() -> None:
        async with serving(fake.snapshot, fake.rearm, read_timeout_s=30.0) as (server, port):
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            await asyncio.sleep(0.05)
            t0 = time.monotonic()
            await server.close()
            assert time.monotonic() - t0 < 1.0  # did not wait out the 30 s deadline
            async with asyncio.timeout(2.0):
                await reader.read()  # closed by the server
            writer.close()
            await writer.wait_closed()
            await server.close()  # twice is fine
        try:
            await asyncio.open_connection("127.0.0.1", port)
        except OSError:
            pass
        else:
            raise AssertionError("the port still accepts connections")

    run(main())


def test_the_live_daemon_behind_the_server() -> None:
    """The real Daemon.snapshot and Daemon.rearm, as the lead wires them."""
    from fcpd.config import FcpdConfig
    from fcpd.daemon import Daemon, Hal
    from fcpd.hal.sim.printer import SimulatedPrinter

    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 1.0, "settle_s": 0.2,
                                                  "warmup_s": 0.1}})

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=True, max_windows=1, seed=3)
        async with serving(daemon.snapshot, daemon.rearm) as (_, port):
            await daemon.run()
            _, _, body = await http(port, "GET", "/metrics")
            samples, _ = parse_metrics(body.decode())
            assert samples["fcpd_windows_completed_total"] == {(): 1.0}
            assert samples["fcpd_loop_ticks_total"][()] == daemon.loop.stats.ticks_n > 0
            _, _, body = await http(port, "GET", "/status")
            status = json.loads(body)
            assert status["window"]["last"]["index"] == 1
            assert math.isclose(status["reference_n"], cfg.control.reference_n)

    run(main())


def test_start_logs_the_status_url_and_warns_beyond_loopback() -> None:
    from structlog.testing import capture_logs

    from fcpd.status import StatusServer, is_loopback

    fake = FakeDaemon(daemon_snapshot())

    async def main() -> None:
        with capture_logs() as logs:
            async with serving(fake.snapshot, fake.rearm) as (_, port):
                pass
        listening = [e for e in logs if e["event"] == "status endpoint listening"]
        assert [e["url"] for e in listening] == [f"http://127.0.0.1:{port}/status"]
        assert not [e for e in logs if e["log_level"] == "warning"]
        with capture_logs() as logs:
            server = StatusServer("0.0.0.0", 0, fake.snapshot, fake.rearm)
            await server.start()
            await server.close()
        assert logs[0]["log_level"] == "warning"
        assert "no authentication" in logs[0]["event"]

    run(main())
    assert is_loopback("localhost") and is_loopback("127.0.0.2") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("printer.local")


def test_a_rearm_while_the_cookie_is_being_written_is_refused(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The port is bound before the cookie is written (so a second daemon never overwrites
    # it); meanwhile "no token yet" read as "no authentication" and a re-arm went through.
    import fcpd.status as status_module
    from fcpd.status_cookie import write_cookie as real_write

    def slow_write(path: Path) -> str:
        time.sleep(0.5)
        return real_write(path)

    monkeypatch.setattr(status_module, "write_cookie", slow_write)
    fake = FakeDaemon(faulted_snapshot())

    async def main() -> None:
        server = StatusServer("127.0.0.1", 0, fake.snapshot, fake.rearm,
                              cookie_path=tmp_path / "status.cookie")
        starting = asyncio.create_task(server.start())
        await wait_for(lambda: server._server is not None, 2.0, "the port bound")
        assert server._server is not None
        port = int(server._server.sockets[0].getsockname()[1])
        code, _, body = await http(port, "POST", "/rearm")
        assert code == 503 and b"not written yet" in body and fake.rearm_calls == 0
        await starting
        assert server.cookie_path is not None
        code, _, _ = await http(port, "POST", "/rearm",
                                f"Authorization: Bearer {read_cookie(server.cookie_path)}\r\n")
        assert code == 200 and fake.rearm_calls == 1
        await server.close()

    run(main())
