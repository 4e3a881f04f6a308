"""``fcpd status`` and ``fcpd rearm`` against a running StatusServer on loopback."""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import socket
from typing import Any

from fcpd.status_cli import add_status_commands, run_status_command
from tests.statuskit import FakeDaemon, daemon_snapshot, faulted_snapshot, serving


def parse(argv: list[str]) -> argparse.Namespace:
    """Through the same sub-parser the fcpd command line uses."""
    parser = argparse.ArgumentParser(prog="fcpd")
    add_status_commands(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


def cli(fake: FakeDaemon | None, argv: list[str]) -> tuple[int, str, str]:
    """Run the command in a thread (it blocks on urllib) while the server runs here.
    ``{url}`` in argv is the live server's URL."""

    async def main() -> tuple[int, str, str]:
        out, err = io.StringIO(), io.StringIO()
        if fake is None:
            code = await asyncio.to_thread(run_status_command, parse(argv), out, err)
            return code, out.getvalue(), err.getvalue()
        async with serving(fake.snapshot, fake.rearm) as (_, port):
            args = parse([a.replace("{url}", f"http://127.0.0.1:{port}") for a in argv])
            code = await asyncio.to_thread(run_status_command, args, out, err)
        return code, out.getvalue(), err.getvalue()

    result: tuple[int, str, str] = asyncio.run(main())
    return result


def test_status_of_an_armed_daemon() -> None:
    snap = daemon_snapshot()
    code, out, err = cli(FakeDaemon(snap), ["status", "--url", "{url}"])
    assert (code, err) == (0, "")
    assert "ARMED, controlling" in out
    best = snap["best"]
    assert f"Kp={best['gains']['kp']:.2f}" in out
    assert f"RMSE {best['rmse_n']:.4f} N (window {best['window']})" in out
    assert f"{snap['loop']['ticks']} ticks, 0 missed cycles" in out
    assert f"reference {snap['reference_n']:.3f} N" in out
    assert "sensor up; feed up; motion up" in out
    assert "faults     none; window aborts none" in out


def test_status_of_a_faulted_daemon_says_what_to_do() -> None:
    code, out, _ = cli(FakeDaemon(faulted_snapshot()), ["status", "--url", "{url}"])
    assert code == 3
    lines = out.splitlines()
    assert lines[0].endswith("FAULTED (hard_force_limit), the extruder is stopped")
    assert "force 1.250 N over the hard limit" in lines[1]
    assert "clogged nozzle" in lines[2]
    assert "fcpd rearm" in lines[3]
    assert "sensor DOWN (reconnecting, reconnects_n 3, bad-frames n 17)" in out
    assert "hard_force_limit 2, sensor_dropout 1; window aborts oscillation 4" in out
    assert "period mean -" in out  # not known yet


def test_status_of_a_disarmed_daemon() -> None:
    snap = daemon_snapshot()
    snap["state"] = "disarmed"
    snap["best"] = None
    code, out, _ = cli(FakeDaemon(snap), ["status", "--url", "{url}"])
    assert code == 1
    assert "DISARMED" in out and "fcpd rearm" in out and "none yet" in out


def test_status_json_is_the_snapshot() -> None:
    snap = faulted_snapshot()
    code, out, _ = cli(FakeDaemon(snap), ["status", "--url", "{url}", "--json"])
    assert code == 3
    expected: dict[str, Any] = json.loads(json.dumps(snap).replace("NaN", "null"))
    assert json.loads(out) == expected


def free_port() -> int:
    """A loopback port nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
    return port


def test_unreachable_daemon() -> None:
    url = f"http://127.0.0.1:{free_port()}"
    for command in ("status", "rearm"):
        code, out, err = cli(None, [command, "--url", url])
        assert (code, out) == (2, "")
        assert url in err and "Is fcpd running" in err and "[status] enabled" in err


def test_something_else_on_the_port_is_not_a_status() -> None:
    fake = FakeDaemon(daemon_snapshot())
    code, _, err = cli(fake, ["status", "--url", "{url}/nope"])  # 404 from the server
    assert code == 2 and "HTTP 404" in err


def test_rearm_accepted_and_refused() -> None:
    fake = FakeDaemon(faulted_snapshot())
    code, out, err = cli(fake, ["rearm", "--url", "{url}"])
    assert (code, out, err) == (0, "re-armed: fcpd is controlling again\n", "")
    assert fake.rearm_calls == 1 and fake.snap["state"] == "armed"

    fake = FakeDaemon(faulted_snapshot(), refuse="the force (0.900 N) is above the soft limit")
    code, out, err = cli(fake, ["rearm", "--url", "{url}"])
    assert (code, out) == (1, "")
    assert err == "re-arm refused: the force (0.900 N) is above the soft limit\n"
    assert fake.snap["state"] == "faulted"


def test_url_without_scheme_and_default() -> None:
    assert parse(["status"]).url == "http://127.0.0.1:8767"
    fake = FakeDaemon(daemon_snapshot())
    code, _, _ = cli(fake, ["status", "--url", "{url}/".replace("http://", "")])
    assert code == 0


def test_every_fault_kind_has_advice() -> None:
    from fcpd.loop.guard import FaultKind
    from fcpd.status_cli import FAULT_ADVICE

    assert set(FAULT_ADVICE) == {str(k) for k in FaultKind}
