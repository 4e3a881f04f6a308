"""``fcpd status`` and ``fcpd rearm`` against a running StatusServer on loopback."""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from fcpd.status_cli import DEFAULT_URL, _where, add_status_commands, run_status_command
from fcpd.status_cookie import default_cookie_path
from tests.statuskit import FakeDaemon, daemon_snapshot, faulted_snapshot, serving


def parse(argv: list[str]) -> argparse.Namespace:
    """Through the same sub-parser the fcpd command line uses."""
    parser = argparse.ArgumentParser(prog="fcpd")
    add_status_commands(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


def cli(fake: FakeDaemon | None, argv: list[str], before: Callable[[int], None] | None = None,
        **server: Any) -> tuple[int, str, str]:
    """Run the command in a thread (it blocks on urllib) while the server runs here.
    ``{url}`` in argv is the live server's URL; ``before`` is called with its port before
    the command runs; ``server`` goes to the StatusServer."""

    async def main() -> tuple[int, str, str]:
        out, err = io.StringIO(), io.StringIO()
        if fake is None:
            code = await asyncio.to_thread(run_status_command, parse(argv), out, err)
            return code, out.getvalue(), err.getvalue()
        async with serving(fake.snapshot, fake.rearm, **server) as (_, port):
            if before is not None:
                before(port)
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
    assert "  window     #3 running; 2 completed, 0 aborted; last #2 ok" in out  # 0 retried


def test_status_of_a_faulted_daemon_says_what_to_do() -> None:
    code, out, _ = cli(FakeDaemon(faulted_snapshot()), ["status", "--url", "{url}"])
    assert code == 3
    lines = out.splitlines()
    assert lines[0].endswith("FAULTED (hard_force_limit), the extruder is stopped")
    assert "force 1.250 N over the hard limit" in lines[1]
    assert "clogged nozzle" in lines[2]
    assert "fcpd rearm" in lines[3]
    assert "sensor DOWN (reconnecting, reconnects_n 3, bad-frames n 17)" in out
    assert "hard_force_limit 2, sensor_dropout 1; window aborts oscillation 5" in out
    assert "period mean -" in out  # not known yet
    # No window runs while faulted ("#3 running" said one did).
    assert "  window     #3 next, none open; 2 completed, 4 aborted, 1 retried;" in out


def test_status_of_a_disarmed_daemon() -> None:
    snap = daemon_snapshot()
    snap["state"] = "disarmed"
    snap["best"] = None
    snap["window"].update(current=1, completed=0, last=None)  # before any window
    code, out, _ = cli(FakeDaemon(snap), ["status", "--url", "{url}"])
    assert code == 1
    assert "DISARMED" in out and "fcpd rearm" in out
    assert "best       none yet (no window scored)" in out


def test_a_window_not_judged_yet_is_not_called_unscored() -> None:
    # Between a window's end and the tuner's answer the snapshot has a last window that
    # scored but no best yet: the status said "none yet (no window scored)" beside it.
    snap = daemon_snapshot()
    snap["best"] = None
    last = snap["window"]["last"]
    _, out, _ = cli(FakeDaemon(snap), ["status", "--url", "{url}"])
    assert f"last #{last['index']} ok, RMSE {last['rmse_n']:.4f} N" in out
    assert f"best       not judged yet (window #{last['index']} has just ended)" in out
    assert "no window scored" not in out
    # A relay autotune's window is measured but is no PID trial.
    last.update(index=1, relay=True)
    _, out, _ = cli(FakeDaemon(snap), ["status", "--url", "{url}"])
    assert "best       none yet (window #1 was the relay autotune)" in out
    # ... and once later windows were partial: "1 completed" beside "no window scored"
    # read as a contradiction (a review, 2026-12-21).
    last.update(index=3, relay=False, status="partial")
    snap["window"].update(completed=1, relay_done=True, aborted=0)
    _, out, _ = cli(FakeDaemon(snap), ["status", "--url", "{url}"])
    assert ("best       none yet (no PID window scored: the relay autotune's is measured,"
            " not scored)") in out
    # A relay cut short (partial, not counted), then window #2 aborted: "1 completed" is
    # the aborted one (the first wording called it the relay's; a review of the fix).
    last.update(index=2, status="aborted")
    snap["window"].update(completed=1, relay_done=True, aborted=1)
    _, out, _ = cli(FakeDaemon(snap), ["status", "--url", "{url}"])
    assert ("best       none yet (no PID window scored: the relay autotune's is measured,"
            " not scored; aborted ones are never best)") in out


class _ClosedPipe(io.StringIO):
    def write(self, text: str) -> int:
        raise BrokenPipeError(32, "Broken pipe")


def test_status_into_a_closed_pipe_still_exits_with_the_state() -> None:
    # `fcpd status | head -5` ended in a BrokenPipeError traceback (a review).
    snap = faulted_snapshot()

    async def main() -> int:
        async with serving(FakeDaemon(snap).snapshot, FakeDaemon(snap).rearm) as (_, port):
            args = parse(["status", "--url", f"http://127.0.0.1:{port}"])
            return await asyncio.to_thread(run_status_command, args, _ClosedPipe(),
                                           io.StringIO())

    assert asyncio.run(main()) == 3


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


def test_rearm_reads_the_daemons_cookie(tmp_path: Path) -> None:
    # Found where the daemon writes it by default ($XDG_STATE_HOME, set per test).
    fake = FakeDaemon(faulted_snapshot())
    code, out, err = cli(fake, ["rearm", "--url", "{url}"], cookie_path=default_cookie_path)
    assert (code, out, err) == (0, "re-armed: fcpd is controlling again\n", "")
    # Named on the command line.
    fake = FakeDaemon(faulted_snapshot())
    cookie = tmp_path / "elsewhere.cookie"
    code, _, err = cli(fake, ["rearm", "--url", "{url}", "--cookie", str(cookie)],
                       cookie_path=cookie)
    assert (code, err, fake.rearm_calls) == (0, "", 1)
    # Not found: refused, and the message names where it looked and what to pass.
    fake = FakeDaemon(faulted_snapshot())
    ports: list[int] = []
    code, out, err = cli(fake, ["rearm", "--url", "{url}"], before=ports.append,
                         cookie_path=cookie)
    assert (code, out, fake.rearm_calls) == (1, "", 0)
    assert err.startswith(f"re-arm refused: re-arm needs the secret in {cookie}")
    assert (f"No re-arm cookie found at {default_cookie_path(ports[0])},"
            f" /var/lib/fcpd/status-{ports[0]}.cookie: pass --cookie FILE") in err
    # A file that is not the daemon's cookie (a stale copy is one kind): 403, refused.
    cookie.with_name("stale.cookie").write_text("ab" * 32 + "\n")
    code, _, err = cli(fake, ["rearm", "--url", "{url}", "--cookie",
                              str(cookie.with_name("stale.cookie"))], cookie_path=cookie)
    assert (code, fake.rearm_calls) == (1, 0)
    assert err == (f"re-arm refused: the secret sent is not the secret in {cookie} (a copy"
                   " from before the daemon restarted?)\n")


def test_rearm_never_goes_through_an_http_proxy(monkeypatch: pytest.MonkeyPatch) -> None:
    # urllib honours http_proxy even for 127.0.0.1: the cookie's secret went to the proxy
    # in clear text, and the proxy answered in fcpd's place.
    proxy = socket.socket()
    proxy.bind(("127.0.0.1", 0))
    proxy.listen()
    proxy.settimeout(0.2)
    for name in ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY"):
        monkeypatch.setenv(name, f"http://127.0.0.1:{proxy.getsockname()[1]}")
    monkeypatch.delenv("no_proxy", raising=False)
    monkeypatch.delenv("NO_PROXY", raising=False)
    fake = FakeDaemon(faulted_snapshot())
    try:
        code, out, err = cli(fake, ["rearm", "--url", "{url}"], cookie_path=default_cookie_path)
        assert (code, out, err, fake.rearm_calls) == (
            0, "re-armed: fcpd is controlling again\n", "", 1)
        assert cli(FakeDaemon(daemon_snapshot()), ["status", "--url", "{url}"])[0] == 0
        with pytest.raises(TimeoutError):
            proxy.accept()  # nobody called on the proxy
    finally:
        proxy.close()


def test_a_stale_cookie_of_this_user_does_not_hide_the_services(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A cookie left in this user's state directory (a killed `fcpd run` of one's own) was
    # sent, refused, and the service's in /var/lib/fcpd never tried.
    import fcpd.status_cookie as cookies

    service_dir = tmp_path / "var-lib-fcpd"
    monkeypatch.setattr(cookies, "SERVICE_STATE_DIR", service_dir)
    fake = FakeDaemon(faulted_snapshot())

    def stale(port: int) -> None:
        cookies.default_cookie_path(port).parent.mkdir(parents=True, exist_ok=True)
        cookies.default_cookie_path(port).write_text("ab" * 32 + "\n")

    code, out, err = cli(fake, ["rearm", "--url", "{url}"], before=stale,
                         cookie_path=lambda p: service_dir / cookies.cookie_name(p))
    assert (code, out, err, fake.rearm_calls) == (0, "re-armed: fcpd is controlling again\n",
                                                  "", 1)
    # A --cookie that is not there: said, refused, nothing sent (it was a traceback).
    missing = tmp_path / "nowhere.cookie"
    code, out, err = cli(fake, ["rearm", "--url", "{url}", "--cookie", str(missing)],
                         cookie_path=tmp_path / "c.cookie")
    assert (code, out, fake.rearm_calls) == (1, "", 1)
    assert f"no status cookie at {missing}" in err and "Traceback" not in err


def test_rearm_without_permission_to_read_the_cookie(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeDaemon(faulted_snapshot())
    cookie = tmp_path / "status.cookie"

    def deny(_: int) -> None:
        # chmod 0 would do as a user; tests may run as root, who reads it anyway.
        real = Path.read_text

        def read_text(self: Path, *args: Any, **kwargs: Any) -> str:
            if self == cookie:
                raise PermissionError(13, "Permission denied", str(self))
            return real(self, *args, **kwargs)

        monkeypatch.setattr(Path, "read_text", read_text)

    code, out, err = cli(fake, ["rearm", "--url", "{url}", "--cookie", str(cookie)],
                         before=deny, cookie_path=cookie)
    assert (code, out, fake.rearm_calls) == (1, "", 0)
    assert f"cannot read the status cookie {cookie}: permission denied" in err
    assert "sudo fcpd rearm" in err


def test_status_and_rearm_find_the_endpoint_and_cookie_in_the_config(tmp_path: Path) -> None:
    cfg = tmp_path / "fcpd.toml"
    cookie = tmp_path / "c" / "rearm.cookie"

    def write_config(port: int, extra: str = "") -> None:
        cfg.write_text(f'[status]\nenabled = true\nhost = "0.0.0.0"\nport = {port}\n'
                       f'cookie_path = "{cookie}"\n{extra}')

    fake = FakeDaemon(faulted_snapshot())
    code, out, _ = cli(fake, ["status", "--config", str(cfg)], before=write_config)
    assert code == 3 and "FAULTED" in out  # 0.0.0.0 is asked on 127.0.0.1
    code, _, err = cli(fake, ["rearm", "--config", str(cfg)], before=write_config,
                       cookie_path=cookie)
    assert (code, err, fake.rearm_calls) == (0, "", 1)
    # rearm_auth = "none": nothing to read, nothing sent.
    fake = FakeDaemon(faulted_snapshot())
    code, _, err = cli(fake, ["rearm", "--config", str(cfg)],
                       before=lambda p: write_config(p, 'rearm_auth = "none"\n'))
    assert (code, err, fake.rearm_calls) == (0, "", 1)
    # A config with an error: said, exit 2, nothing sent.
    cfg.write_text("[status]\nport = -1\n")
    for command in ("status", "rearm"):
        code, out, err = cli(None, [command, "--config", str(cfg)])
        assert (code, out) == (2, "")
        assert "[status] port" in err and str(cfg) in err


def _ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
    except OSError:
        return False
    return True


@pytest.mark.skipif(not _ipv6_loopback(), reason="no IPv6 loopback on this machine")
def test_a_config_listening_on_all_ipv6_addresses_is_asked_on_ipv6_loopback(
        tmp_path: Path) -> None:
    # "::" was asked on 127.0.0.1, where nothing listens (asyncio binds it IPv6-only).
    cfg = tmp_path / "fcpd.toml"
    fake = FakeDaemon(faulted_snapshot())

    def write_config(port: int) -> None:
        cfg.write_text(f'[status]\nenabled = true\nhost = "::"\nport = {port}\n')

    code, out, err = cli(fake, ["status", "--config", str(cfg)], host="::",
                         before=write_config)
    assert code == 3 and "FAULTED" in out, err


def test_url_without_scheme_and_default() -> None:
    assert _where(parse(["status"]))[0] == DEFAULT_URL == "http://127.0.0.1:8767"
    fake = FakeDaemon(daemon_snapshot())
    code, _, _ = cli(fake, ["status", "--url", "{url}/".replace("http://", "")])
    assert code == 0


@pytest.mark.parametrize(("url", "reason"), [
    ("http://[::1", "Invalid IPv6 URL"),
    ("http://127.0.0.1:99999", "Port out of range"),
    ("http://", "no host"),
    ("ftp://127.0.0.1:8767", "scheme 'ftp', not http or https"),
])
def test_a_malformed_url_is_said_to_be_malformed(url: str, reason: str) -> None:
    # rearm crashed with a ValueError traceback on 'http://[::1'; status said the daemon
    # "did not answer with a status", though nothing had been asked.
    for command in ("status", "rearm"):
        code, out, err = cli(None, [command, "--url", url])
        assert (code, out) == (2, "")
        assert err.startswith(f"fcpd: the status URL {url!r} is malformed ({reason}")
        assert "did not answer" not in err and "Is fcpd running" not in err


def test_every_fault_kind_has_advice() -> None:
    from fcpd.loop.guard import FaultKind
    from fcpd.status_cli import FAULT_ADVICE

    assert set(FAULT_ADVICE) == {str(k) for k in FaultKind}
